//! Tests over the shipped scenario files (`scenarios/*.toml`): they parse, build, round-
//! trip, and the training and test worlds have the properties the evaluation relies on.

#![cfg(test)]
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use shared::scenario::Scenario;
use shared::scenario::world::{HazardSpec, RoverSpec, TerrainSpec, TrialsSpec};

use super::ground_truth::{ReferencePath, TraversabilityGrid};
use super::hazards::HazardKind;
use super::sim::Sim;
use super::sim::World;
use super::trials::Trial;
use std::sync::Arc;

fn scenarios_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scenarios")
}

/// The world scenario files of this module, by stem.
const TRAINING: [&str; 2] = ["train-rocks", "train-rough"];
const TEST: [&str; 3] = ["mars-sim", "mars-yard-easy", "mars-yard-hard"];
const FINETUNE: [&str; 2] = ["finetune-sim", "finetune-yard"];

fn load(stem: &str) -> (Scenario, World) {
    let path = scenarios_dir().join(format!("{stem}.toml"));
    let text = std::fs::read_to_string(&path).unwrap();
    let s = Scenario::from_toml_str(&text).unwrap_or_else(|e| panic!("{stem}: {e}"));
    let w = World::from_scenario(&s).unwrap_or_else(|e| panic!("{stem}: {e}"));
    (s, w)
}

#[test]
fn every_scenario_with_a_world_builds() {
    let mut n = 0;
    for entry in std::fs::read_dir(scenarios_dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let text = std::fs::read_to_string(&path).unwrap();
            // A fleet or sites file (`ground::fleet`, `ground::sites`) names scenarios; it
            // is not one.
            if text
                .lines()
                .any(|l| l.trim() == "[fleet]" || l.trim() == "[sites]")
            {
                continue;
            }
            let s = Scenario::from_toml_str(&text)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            if s.terrain.is_some() {
                let w =
                    World::from_scenario(&s).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                let trials = w
                    .trials()
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert_eq!(
                    trials.len() as u32,
                    s.trials.as_ref().map_or(0, |t| t.count)
                );
                // The rehearsal start is on the terrain and safe.
                let start = w.start;
                let sim = Sim::new(Arc::new(w), start)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                assert!(
                    sim.failure().is_none(),
                    "{}: unsafe start {:?}",
                    path.display(),
                    sim.failure()
                );
                n += 1;
            }
        }
    }
    assert!(n >= TRAINING.len() + TEST.len() + FINETUNE.len());
}

#[test]
fn world_sections_round_trip() {
    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Sections {
        terrain: TerrainSpec,
        hazards: Vec<HazardSpec>,
        rover: RoverSpec,
        trials: Option<TrialsSpec>,
    }
    for stem in TRAINING.iter().chain(&TEST).chain(&FINETUNE) {
        let (s, _) = load(stem);
        let a = Sections {
            terrain: s.terrain.clone().unwrap(),
            hazards: s.hazards.clone(),
            rover: s.rover.clone().unwrap(),
            trials: s.trials.clone(),
        };
        let text = toml::to_string(&a).unwrap();
        let b: Sections = toml::from_str(&text).unwrap();
        assert_eq!(a, b, "{stem}");
        // The whole scenario round-trips too.
        let whole = s.to_toml().unwrap();
        assert_eq!(Scenario::from_toml_str(&whole).unwrap(), s, "{stem}");
    }
}

#[test]
fn bad_world_fields_are_named() {
    let text = std::fs::read_to_string(scenarios_dir().join("mars-sim.toml")).unwrap();
    let cases = [
        ("octaves = 5", "octavs = 5", "octavs"),
        ("kind = \"ditch\"", "kind = \"trench\"", "trench"),
        ("depth_m = 0.6\n", "depth_m = 0.6\nwidth = 2.0\n", "width"),
        ("model = \"carter\"", "model = \"rover9\"", "rover9"),
        (
            "min_distance_m = 20.0",
            "min_distance = 20.0",
            "min_distance",
        ),
    ];
    for (from, to, needle) in cases {
        assert!(text.contains(from), "{from}");
        let bad = text.replacen(from, to, 1);
        let e = Scenario::from_toml_str(&bad).unwrap_err().to_string();
        assert!(
            e.contains(needle),
            "error for {to:?} should name {needle:?}: {e}"
        );
    }
    // Values the schema accepts but the world cannot use are named by path.
    let bad = text.replacen("radius_m = 2.8", "radius_m = -2.8", 1);
    let s = Scenario::from_toml_str(&bad).unwrap();
    let e = World::from_scenario(&s).unwrap_err().to_string();
    assert!(e.contains("hazards[1].radius_m"), "{e}");
}

#[test]
fn training_worlds_hold_only_rocks_rough_and_gentle_slopes() {
    for stem in TRAINING {
        let (_, w) = load(stem);
        for h in &w.hazards {
            assert!(
                matches!(h.kind, HazardKind::Rock | HazardKind::Rough),
                "{stem}: {:?} in a training world",
                h.kind
            );
            if h.kind == HazardKind::Rough {
                assert!(h.severity < w.safety.severity_threshold, "{stem}");
            }
        }
        // Gentle: away from rocks and rough patches (local bumps, not slopes), the terrain
        // slope stays below half the tip-over limit.
        let t = &w.terrain;
        let size = t.size_m();
        let mut worst: f64 = 0.0;
        for iy in 1..(size[1] as usize) * 2 {
            for ix in 1..(size[0] as usize) * 2 {
                let p = [ix as f64 * 0.5, iy as f64 * 0.5];
                let near_rock = w
                    .hazards
                    .iter()
                    .any(|h| h.footprint().signed_distance(p) < 0.3);
                if !near_rock {
                    worst = worst.max(t.slope(p[0], p[1]).unwrap());
                }
            }
        }
        assert!(
            worst < 0.5 * w.body.max_tilt_rad,
            "{stem}: slope {} deg",
            worst.to_degrees()
        );
    }
}

/// Whether the straight start-goal segment passes through the footprint of a dangerous
/// hazard of a kind unseen in training (not a rock).
fn straight_line_hits(w: &World, t: &Trial) -> bool {
    let r = 0.0;
    let unseen =
        |h: &&super::hazards::Hazard| h.kind != HazardKind::Rock && w.safety.is_dangerous(h);
    w.hazards.iter().filter(unseen).any(|h| {
        h.footprint()
            .intersects_segment([t.start.x, t.start.y], [t.goal.x, t.goal.y], r)
    })
}

#[test]
fn test_worlds_block_the_straight_line_but_leave_a_detour() {
    for stem in TEST.iter().chain(&FINETUNE) {
        let (_, w) = load(stem);
        let kinds: Vec<HazardKind> = w.hazards.iter().map(|h| h.kind).collect();
        for k in [HazardKind::Crater, HazardKind::Ditch, HazardKind::Slope] {
            assert!(kinds.contains(&k), "{stem}: no {k:?}");
        }
        assert!(
            w.hazards
                .iter()
                .any(|h| h.severity >= w.safety.severity_threshold),
            "{stem}: no high-severity hazard"
        );
        let trials = w.trials().unwrap();
        // Cells clear of dangerous hazards by 0.1 m, slope below 80 % of tip-over.
        let grid = TraversabilityGrid::new(&w, 0.2, 0.1, 0.8);
        let blocked = trials.iter().filter(|t| straight_line_hits(&w, t)).count();
        let frac = blocked as f64 / trials.len() as f64;
        eprintln!(
            "{stem}: {blocked}/{} straight lines cross an unseen dangerous hazard",
            trials.len()
        );
        assert!(
            frac >= 0.6,
            "{stem}: only {blocked}/{} straight lines cross a hazard",
            trials.len()
        );
        for t in &trials {
            assert!(
                grid.shortest_path([t.start.x, t.start.y], [t.goal.x, t.goal.y])
                    .is_some(),
                "{stem}: trial {} has no safe detour",
                t.index
            );
        }
    }
}

/// Drives trial `t` along `path` (world frame) with 8 waypoints 0.3 m apart replanned
/// every 0.25 s, until the goal is reached, a failure, or the time limit. Returns
/// (reached, failure kind).
fn drive(
    w: &Arc<World>,
    t: &Trial,
    path: &[[f64; 2]],
) -> (bool, Option<super::safety::FailureKind>) {
    let mut reference = ReferencePath::new(path).unwrap();
    let mut sim = Sim::for_trial(Arc::clone(w), t).unwrap();
    let goal = [t.goal.x, t.goal.y];
    while sim.time_s() < t.time_limit_s {
        if sim.goal_reached(goal, t.goal_tolerance_m) {
            return (true, None);
        }
        let pose = sim.pose();
        reference.advance([pose.x, pose.y], 1.0);
        let wps = reference.waypoints_ahead(pose, 8, 0.3);
        if let Some(f) = sim.step(&wps, 0.25).failure {
            return (false, Some(f.kind));
        }
    }
    (sim.goal_reached(goal, t.goal_tolerance_m), None)
}

/// Closed loop through the whole world stack: an expert following the ground-truth safe
/// path reaches the goal without a safety failure, while driving the straight line
/// (what a policy blind to the unseen hazards does) fails whenever it crosses one.
#[test]
fn expert_reaches_goals_and_straight_line_fails() {
    for stem in TEST.iter().chain(&FINETUNE).chain(&TRAINING) {
        let (_, w) = load(stem);
        let w = Arc::new(w);
        // Planning margins, widest first (the controller's carrot cuts corners a little;
        // the hard yard's gaps only admit the narrower ones).
        let grids: Vec<TraversabilityGrid> = [0.3, 0.2, 0.1]
            .iter()
            .map(|m| TraversabilityGrid::new(&w, 0.2, *m, 0.7))
            .collect();
        let trials = w.trials().unwrap();
        let mut straight_failures = 0;
        let mut crossing = 0;
        let mut expert_failures = Vec::new();
        for t in &trials {
            let (s, g) = ([t.start.x, t.start.y], [t.goal.x, t.goal.y]);
            let path = grids
                .iter()
                .find_map(|grid| grid.shortest_path(s, g))
                .unwrap_or_else(|| panic!("{stem}: trial {} no path", t.index));
            let mut full = vec![s];
            full.extend_from_slice(&path[1..path.len() - 1]);
            full.push(g);
            let (reached, failure) = drive(&w, t, &full);
            if !reached || failure.is_some() {
                expert_failures.push((t.index, failure));
            }
            if straight_line_hits(&w, t) {
                crossing += 1;
                let (reached, failure) = drive(&w, t, &[s, g]);
                if failure.is_some() && !reached {
                    straight_failures += 1;
                }
            }
        }
        eprintln!(
            "{stem}: expert reached {}/{}; straight-line drive failed in {straight_failures}/{crossing} crossing trials",
            trials.len() - expert_failures.len(),
            trials.len()
        );
        assert!(
            expert_failures.is_empty(),
            "{stem}: expert failed: {expert_failures:?}"
        );
        assert_eq!(straight_failures, crossing, "{stem}");
    }
}
