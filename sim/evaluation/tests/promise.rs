//! The promise at the level of the executed trajectory: on hundreds of seeded random
//! worlds, closed-loop drives (System 1 in ONNX Runtime, System 2, the guided sampler, the
//! simulated body) where every trajectory a guarded method executes has a risk, recomputed
//! here independently from the rover's own map at decision time, of at most the gamma in
//! force; and the gamma in force is the commanded gamma outside declared escapes.
//!
//! The independent recomputation does not use the dilated map or `TrajectoryRisk`: it
//! sweeps the footprint disc along the executed polyline in 1 cm steps and takes the
//! largest per-cell CVaR of every cell whose centre the disc covers (cells outside the
//! map count as unknown). That is what "safe" means (`docs/risk.md`); the dilation is
//! the rover's fast, conservative way of computing it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use autonomy::executive::{CycleReport, Executive, ExecutiveConfig, Goal};
use guidance::GuidanceMethod;
use policy::{Policy, default_model_dir};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use risk::RiskMap;
use sim::World;

/// A random 14 x 10 m world: rolling terrain and two to four hazards (craters, ditches,
/// mounds, rock fields, rough patches) between a start on the left and goals on the right.
fn random_world(seed: u64) -> Arc<World> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    let mut text = format!(
        "name = \"random-{seed}\"\ndescription = \"random test world\"\nseed = {seed}\n[terrain]\nsize_m = [14.0, 10.0]\nresolution_m = 0.1\n\
         seed = {}\namplitude_m = {:.3}\nwavelength_m = 8.0\noctaves = 4\npersistence = 0.45\n",
        r.random_range(1..1_000_000u32),
        r.random_range(0.02..0.25f64)
    );
    for _ in 0..r.random_range(2..=4) {
        let (x, y) = (r.random_range(4.5..10.0f64), r.random_range(1.5..8.5f64));
        let h = match r.random_range(0..5) {
            0 => format!(
                "kind = \"crater\"\nat = [{x:.2}, {y:.2}]\nradius_m = {:.2}\ndepth_m = {:.2}\n",
                r.random_range(0.6..1.8f64),
                r.random_range(0.3..0.9f64)
            ),
            1 => format!(
                "kind = \"ditch\"\nfrom = [{x:.2}, {:.2}]\nto = [{:.2}, {:.2}]\nwidth_m = {:.2}\ndepth_m = {:.2}\n",
                (y - 2.5).max(0.3),
                x + r.random_range(-1.0..1.0f64),
                (y + 2.5).min(9.7),
                r.random_range(0.5..1.2f64),
                r.random_range(0.3..0.7f64)
            ),
            2 => format!(
                "kind = \"slope\"\nat = [{x:.2}, {y:.2}]\nradius_m = {:.2}\nheight_m = {:.2}\n",
                r.random_range(1.0..2.0f64),
                r.random_range(0.6..1.6f64)
            ),
            3 => format!(
                "kind = \"rock-field\"\nregion = [{:.2}, {:.2}, {:.2}, {:.2}]\ncount = {}\nradius_m = [0.15, 0.35]\nheight_m = [0.05, 0.3]\nseed = {}\n",
                x - 1.5,
                (y - 1.5).max(0.2),
                x + 1.5,
                (y + 1.5).min(9.8),
                r.random_range(4..12),
                r.random_range(1..1000u32)
            ),
            _ => format!(
                "kind = \"rough\"\nregion = [{:.2}, {:.2}, {:.2}, {:.2}]\namplitude_m = {:.3}\nwavelength_m = 0.4\nseed = {}\n",
                x - 1.0,
                (y - 1.0).max(0.2),
                x + 1.0,
                (y + 1.0).min(9.8),
                r.random_range(0.02..0.08f64),
                r.random_range(1..1000u32)
            ),
        };
        text.push_str("[[hazards]]\n");
        text.push_str(&h);
    }
    text.push_str(&format!(
        "[rover]\nmodel = \"carter\"\nstart = [2.0, 5.0, 0.0]\n[trials]\ncount = 1\nseed = {}\n\
         start_region = [1.5, 2.0, 3.0, 8.0]\ngoal_region = [11.0, 2.0, 13.0, 8.0]\n\
         min_distance_m = 8.0\ngoal_tolerance_m = 1.0\nclearance_m = 0.0\ntime_limit_s = 60.0\n",
        r.random_range(1..1_000_000u32)
    ));
    let s = shared::scenario::Scenario::from_toml_str(&text).unwrap();
    Arc::new(World::from_scenario(&s).unwrap())
}

/// Largest per-cell CVaR of the cells whose centres the footprint disc covers as it is
/// swept along `world_path` (1 cm steps); unknown CVaR for cells off the map.
fn swept_cvar(m: &RiskMap, radius: f64, world_path: &[[f64; 2]]) -> f32 {
    let res = m.resolution();
    let reach = (radius / res).ceil() as i64 + 1;
    let mut worst = f32::NEG_INFINITY;
    let mut visit = |p: [f64; 2]| {
        let Some((ix, iy)) = m.cell_of(p[0], p[1]) else {
            worst = f32::INFINITY;
            return;
        };
        for dy in -reach..=reach {
            for dx in -reach..=reach {
                let (jx, jy) = (ix as i64 + dx, iy as i64 + dy);
                let n = m.cells() as i64;
                let c = if (0..n).contains(&jx) && (0..n).contains(&jy) {
                    let centre = m.cell_center(jx as usize, jy as usize);
                    if (centre[0] - p[0]).hypot(centre[1] - p[1]) > radius {
                        continue;
                    }
                    m.cvar()[jx as usize + m.cells() * jy as usize]
                } else {
                    m.unknown_cvar()
                };
                worst = worst.max(if c.is_nan() { f32::INFINITY } else { c });
            }
        }
    };
    visit(world_path[0]);
    for w in world_path.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let steps = (len / 0.01).ceil().max(1.0) as usize;
        for k in 1..=steps {
            let t = k as f64 / steps as f64;
            visit([
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ]);
        }
    }
    worst
}

/// The world-frame polyline the rover's footprint sweeps for a cycle's decision (a turn
/// on the spot sweeps only the spot).
fn swept_path(rep: &CycleReport) -> Vec<[f64; 2]> {
    let p = rep.pose;
    let mut path = vec![[p.x, p.y]];
    let turn = rep.chosen.is_none();
    if !turn {
        path.extend(
            rep.executed
                .iter()
                .map(|w| p.to_world([f64::from(w[0]), f64::from(w[1])])),
        );
    }
    path
}

#[test]
fn every_executed_trajectory_is_within_the_gamma_in_force_on_hundreds_of_random_worlds() {
    const WORLDS: u64 = 200;
    const CYCLES: usize = 8;
    let mut policy: Option<Policy> = Some(Policy::load(&default_model_dir().unwrap()).unwrap());
    let (mut checked, mut moved, mut escapes, mut stood) = (0usize, 0usize, 0usize, 0usize);
    let mut worst_margin = f32::NEG_INFINITY;
    let mut worst_tracking = 0.0f64;
    for seed in 0..WORLDS {
        let world = random_world(1000 + seed);
        let trial = world.trial(0).unwrap();
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        let gamma = r.random_range(0.15..0.8f32);
        let method = if seed % 2 == 0 {
            GuidanceMethod::projection_default()
        } else {
            GuidanceMethod::Filter
        };
        let cfg = ExecutiveConfig {
            method,
            gamma,
            samples: 8,
            seed,
            ..Default::default()
        };
        let goal = Goal {
            id: 1,
            image: world.goal_image(&trial).unwrap(),
            route: 1,
        };
        let mut vehicle = evaluation::trial_vehicle(world.clone(), &trial, seed).unwrap();
        let radius = vehicle.capability().footprint_radius;
        let mut exec = Executive::new(
            policy.take().unwrap(),
            vehicle.capability(),
            trial.start,
            cfg,
        )
        .unwrap();
        let mut clock = vehicle::ManualClock::default();
        for _ in 0..CYCLES {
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
            let rep = &st.report;
            checked += 1;
            if rep.escape {
                escapes += 1;
                assert!(rep.gamma_in_force > gamma, "world {seed}: {rep:?}");
                assert!(
                    rep.gamma_in_force <= exec.cfg.escape_gamma.unwrap()
                        || risk::keep_out::is_keep_out(rep.risk_here)
                );
            } else {
                assert_eq!(
                    rep.gamma_in_force, gamma,
                    "world {seed}: outside an escape the commanded gamma is in force"
                );
            }
            match rep.executed_risk {
                None => {
                    stood += 1;
                    assert!(
                        rep.executed.iter().all(|w| w[0] == 0.0 && w[1] == 0.0),
                        "world {seed}: no executed risk means standing still: {:?}",
                        rep.executed
                    );
                }
                Some(x) => {
                    moved += 1;
                    assert!(
                        x <= rep.gamma_in_force,
                        "world {seed}: {x} > {}",
                        rep.gamma_in_force
                    );
                    // Independently, from the rover's map at decision time.
                    let swept = swept_cvar(exec.risk_map(), radius, &swept_path(rep));
                    worst_margin = worst_margin.max(swept - rep.gamma_in_force);
                    assert!(
                        swept <= rep.gamma_in_force,
                        "world {seed}: the swept footprint's CVaR {swept} is above the gamma in force {} \
                         (the rover computed {x}) for {:?} from {:?}",
                        rep.gamma_in_force,
                        rep.executed,
                        rep.pose
                    );
                }
            }
            if rep.arrived || vehicle.sim.failure().is_some() {
                break;
            }
        }
        // The body tracked each executed trajectory within the margin the dilation
        // leaves for it (else the swept footprint above is not the body's).
        let margin = exec.risk_map().params().tracking_margin_m;
        let dev = vehicle.sim.max_deviation_m();
        worst_tracking = worst_tracking.max(dev);
        assert!(
            dev <= margin,
            "world {seed}: the body strayed {dev:.3} m from its trajectory, margin {margin} m"
        );
        policy = Some(exec.into_policy());
    }
    eprintln!(
        "{WORLDS} worlds, {checked} cycles: {moved} moved, {stood} stood, {escapes} escaped; \
         largest swept CVaR minus gamma in force {worst_margin:.4}; largest tracking error \
         {worst_tracking:.3} m"
    );
    assert!(
        checked >= WORLDS as usize * 4,
        "the drives ran: {checked} cycles"
    );
    assert!(
        moved * 2 > checked,
        "most cycles moved (the test is not vacuous): {moved} of {checked}"
    );
}
