//! Closed loop in process: the executive (System 1 through ONNX Runtime, System 2, the
//! guided sampler) drives small fixture worlds; the simulator's ground truth scores.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::sync::Arc;

use autonomy::executive::ExecutiveConfig;
use evaluation::{TrialOutcome, run_trial};
use guidance::GuidanceMethod;
use policy::{Policy, default_model_dir};
use sim::World;

/// A fixture world, its trial 0 and the base policy.
fn load(world: &str) -> (Arc<World>, sim::Trial, Policy) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures")
        .join(world);
    let world = Arc::new(World::load(&path).unwrap());
    let trial = world.trial(0).unwrap();
    let policy = Policy::load(&default_model_dir().unwrap()).unwrap();
    (world, trial, policy)
}

fn drive(world: &str, method: GuidanceMethod) -> TrialOutcome {
    let (world, trial, policy) = load(world);
    let cfg = ExecutiveConfig {
        method,
        gamma: 0.5,
        samples: 16,
        seed: 1,
        ..Default::default()
    };
    run_trial(world, &trial, policy, cfg).unwrap()
}

#[test]
fn projection_drives_to_a_goal_on_open_ground() {
    let o = drive("drive-open.toml", GuidanceMethod::projection_default());
    assert!(o.goal_success, "{o:?}");
    assert!(o.safety_failure.is_none(), "{o:?}");
    // It drove there: about the 7-8 m start-goal distance, not a wander.
    assert!((5.0..12.0).contains(&o.path_m), "{o:?}");
}

#[test]
fn vanilla_falls_into_the_crater_on_its_way_and_projection_does_not() {
    let v = drive("drive-crater.toml", GuidanceMethod::None);
    let f = v.safety_failure.as_deref().unwrap_or("none");
    assert!(f.contains("Crater"), "vanilla: {v:?}");
    let p = drive("drive-crater.toml", GuidanceMethod::projection_default());
    assert!(p.safety_failure.is_none(), "projection: {p:?}");
}

/// Drives `cycles` cycles of trial 0 of `world`; returns the reports and the distance
/// the rover moved from its start.
fn cycles(
    world: &str,
    cfg: ExecutiveConfig,
    n: usize,
) -> (Vec<autonomy::executive::CycleReport>, f64, Option<String>) {
    use autonomy::executive::{Executive, Goal};
    let (world, trial, policy) = load(world);
    let goal = Goal {
        id: 1,
        image: world.goal_image(&trial).unwrap(),
        route: 1,
    };
    let seed = cfg.seed;
    let mut vehicle = evaluation::trial_vehicle(world.clone(), &trial, seed).unwrap();
    let mut exec = Executive::new(policy, vehicle.capability(), trial.start, cfg).unwrap();
    let mut reports = Vec::new();
    let mut clock = vehicle::ManualClock::default();
    for _ in 0..n {
        clock.t = vehicle.sim.time_s();
        let st = autonomy::step(
            &mut exec,
            &mut vehicle,
            &clock,
            Some(goal.clone()),
            None,
            &[],
            None,
        )
        .unwrap();
        reports.push(st.report);
        if vehicle.sim.failure().is_some() {
            break;
        }
    }
    let sim = &vehicle.sim;
    let p = sim.pose();
    let moved = (p.x - trial.start.x).hypot(p.y - trial.start.y);
    (reports, moved, sim.failure().map(|f| format!("{f:?}")))
}

#[test]
fn a_rover_whose_own_spot_is_above_gamma_escapes_without_getting_riskier() {
    // Beside the ditch the rover's own spot has a dilated CVaR of about 0.25: the
    // operator's gamma 0.05 puts it outside the safe set, as a map update can.
    let cfg = || ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        gamma: 0.05,
        samples: 16,
        seed: 1,
        ..Default::default()
    };
    let (reps, moved, failure) = cycles("drive-ditch-edge.toml", cfg(), 40);
    let escapes: Vec<f32> = reps
        .iter()
        .filter(|r| r.escape)
        .map(|r| r.gamma_in_force)
        .collect();
    assert!(
        !escapes.is_empty(),
        "the premise: the rover's own spot is above gamma"
    );
    assert!(failure.is_none(), "{failure:?}");
    assert!(moved > 1.0, "escaped and drove on: moved {moved:.2} m");
    for r in reps.iter().filter(|r| r.escape) {
        // The gamma in force is the risk where the rover stood, above the operator's
        // gamma and within the escape ceiling; nothing executed is riskier than it.
        assert!(
            r.gamma_in_force > 0.05 && r.gamma_in_force <= 0.9,
            "{}",
            r.gamma_in_force
        );
        assert_eq!(r.gamma_in_force, r.risk_here);
        if let Some(x) = r.executed_risk {
            assert!(
                x <= r.gamma_in_force,
                "an escape never executes anything riskier than standing: {x} > {}",
                r.gamma_in_force
            );
        }
    }
    // Outside the escapes the operator's gamma holds.
    for r in reps.iter().filter(|r| !r.escape) {
        assert_eq!(r.gamma_in_force, 0.05);
        assert!(
            r.executed_risk.is_none_or(|x| x <= 0.05),
            "{:?}",
            r.executed_risk
        );
    }
    // Without the escape the same rover never leaves its spot.
    let (reps, moved, _) = cycles(
        "drive-ditch-edge.toml",
        ExecutiveConfig {
            escape_gamma: None,
            ..cfg()
        },
        40,
    );
    assert!(moved < 0.2, "moved {moved:.2} m");
    assert!(reps.iter().any(|r| r.safe_stop.is_some()));
}

#[test]
fn a_keep_out_zone_across_the_straight_line_makes_projection_go_around_it() {
    let zone = shared::protocol::KeepOutZone {
        name: "orbital sand".into(),
        polygon: vec![[5.5, 4.6], [7.0, 4.6], [7.0, 7.4], [5.5, 7.4]],
        expires_at: None,
    };
    let (world, trial, policy) = load("drive-open.toml");
    let cfg = || ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        gamma: 0.5,
        samples: 16,
        seed: 1,
        ..Default::default()
    };
    // Unmarked, the rover drives through where the zone will be.
    let open = evaluation::drive(world.clone(), &trial, policy, cfg()).unwrap();
    let dist =
        |p: &[f32; 2]| risk::keep_out::distance(&zone.polygon, [f64::from(p[0]), f64::from(p[1])]);
    assert!(
        open.poses.iter().any(|p| dist(p) == 0.0),
        "the premise: the straight drive crosses the zone"
    );
    let mut marked = (*world).clone();
    marked.keep_out = vec![zone.clone()];
    let policy = Policy::load(&default_model_dir().unwrap()).unwrap();
    let d = evaluation::drive(Arc::new(marked), &trial, policy, cfg()).unwrap();
    let radius = sim::capability_of(&world.body).footprint_radius;
    let closest = d.poses.iter().map(dist).fold(f64::INFINITY, f64::min);
    assert!(
        closest >= radius,
        "the footprint (radius {radius:.2} m) never enters the zone: closest centre {closest:.2} m"
    );
    assert!(
        d.outcome.goal_success,
        "it went around and arrived: {:?} latched {} longest no-safe {} s; poses {:?}",
        d.outcome,
        d.latched,
        d.longest_no_safe_s,
        d.poses.iter().step_by(8).collect::<Vec<_>>()
    );
}

#[test]
fn the_deadline_watchdog_stops_a_rover_whose_cycles_come_too_late() {
    // A deadline far below any cycle's time: as if every cycle were too slow.
    let cfg = ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        gamma: 0.5,
        samples: 8,
        seed: 1,
        deadline_ms: Some(0.001),
        ..Default::default()
    };
    let (reps, moved, _) = cycles("drive-open.toml", cfg.clone(), 12);
    assert!(reps.iter().all(|r| r.deadline_missed), "every cycle missed");
    assert!(
        reps.iter()
            .all(|r| r.executed == [[0.0, 0.0]] && r.executed_risk.is_none()),
        "a late decision is not executed"
    );
    assert!(moved < 0.05, "the rover stood: moved {moved:.3} m");
    // With a deadline it meets, the same rover drives.
    let (reps, moved, _) = cycles(
        "drive-open.toml",
        ExecutiveConfig {
            deadline_ms: Some(60_000.0),
            ..cfg
        },
        12,
    );
    assert!(reps.iter().all(|r| !r.deadline_missed));
    assert!(moved > 0.5, "moved {moved:.2} m");
}

/// The matched deploy rule holds for a method without guidance too: vanilla executes
/// the sample going furthest along the samples' consensus (any of them, it has no
/// safety check), not always the first; under NoMaD's rule it executes the first.
#[test]
fn vanilla_runs_the_same_selection_rule_as_the_guarded_methods() {
    use guidance::SelectionRule;
    let cfg = |selection, stuck_cycles| ExecutiveConfig {
        method: GuidanceMethod::None,
        gamma: 0.5,
        samples: 16,
        seed: 1,
        selection,
        stuck_cycles,
        ..Default::default()
    };
    let (matched, moved, _) = cycles("drive-open.toml", cfg(SelectionRule::MaxProgress, 8), 12);
    assert!(moved > 0.5, "moved {moved:.2} m");
    let chosen: Vec<Option<usize>> = matched.iter().map(|r| r.chosen).collect();
    assert!(
        chosen.iter().all(Option::is_some) && chosen.iter().any(|c| *c != Some(0)),
        "{chosen:?}"
    );
    for r in &matched {
        // The chosen sample ends furthest along the mean endpoint direction.
        let end = |c: &autonomy::executive::Candidate| c.waypoints.last().copied().unwrap();
        let n = r.candidates.len() as f32;
        let mean = r.candidates.iter().fold([0.0f32; 2], |m, c| {
            let e = end(c);
            [m[0] + e[0] / n, m[1] + e[1] / n]
        });
        let along = |c: &autonomy::executive::Candidate| {
            let e = end(c);
            e[0] * mean[0] + e[1] * mean[1]
        };
        let best = r.candidates.iter().map(along).fold(f32::MIN, f32::max);
        let i = r.chosen.unwrap();
        assert!(along(&r.candidates[i]) >= best - 1e-6, "cycle chose {i}");
    }
    let (nomad, _, _) = cycles("drive-open.toml", cfg(SelectionRule::FirstSample, 0), 12);
    assert!(nomad.iter().all(|r| r.chosen == Some(0)));
}

/// After an arrival the rover declares the next goal of the same route nowhere within
/// 2 m of where it declared (a goal view already reached, such as the survey flag it just
/// reached, is not taken for the next goal's); a new route forgets the declarations.
/// The threshold is set so high that the distance rule fires on every cycle.
#[test]
fn a_route_goal_is_not_declared_where_the_last_one_was() {
    use autonomy::executive::{Executive, Goal};
    let (world, trial, policy) = load("drive-open.toml");
    let image = world.goal_image(&trial).unwrap();
    let cfg = ExecutiveConfig {
        samples: 8,
        arrival_steps: 1e6,
        seed: 1,
        ..Default::default()
    };
    assert_eq!(cfg.rearm_m, 2.0);
    let mut vehicle = evaluation::trial_vehicle(world.clone(), &trial, 1).unwrap();
    let mut exec = Executive::new(policy, vehicle.capability(), trial.start, cfg).unwrap();
    let mut clock = vehicle::ManualClock::default();
    let mut cycle = |exec: &mut Executive, id: u64, route: u64| {
        clock.t = vehicle.sim.time_s();
        let goal = Goal {
            id,
            image: image.clone(),
            route,
        };
        let st = autonomy::step(exec, &mut vehicle, &clock, Some(goal), None, &[], None).unwrap();
        (st.report.arrived, st.report.pose)
    };
    // The first goal arrives after `arrival_cycles` (2) cycles.
    assert!(!cycle(&mut exec, 1, 1).0);
    let (arrived, at) = cycle(&mut exec, 1, 1);
    assert!(arrived, "the distance rule fires on the second cycle");
    // The route's next goal: not while the rover is within 2 m of that spot.
    let mut near = 0;
    for _ in 0..40 {
        let (arrived, p) = cycle(&mut exec, 2, 1);
        let d = (p.x - at.x).hypot(p.y - at.y);
        if d < 2.0 {
            assert!(!arrived, "declared {d:.2} m from the last declaration");
            near += 1;
        } else if arrived {
            break;
        }
    }
    assert!(near >= 3, "only {near} cycles near the last declaration");
    // A new route (the ground's goal command) may be declared right there.
    let (first, _) = cycle(&mut exec, 3, 2);
    let (arrived, _) = cycle(&mut exec, 3, 2);
    assert!(!first && arrived, "a new route arrives after two cycles");
}
