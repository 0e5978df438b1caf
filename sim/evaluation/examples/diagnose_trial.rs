//! Prints one trial's cycles (pose, safe fraction, reach, safe stop, exploring) and, at
//! one cycle, the risk map around the rover, for diagnosing the executive (the CSV trace
//! of any arm is `rover-trace`): `cargo run --release -p evaluation --example diagnose_trial --
//! scenarios/mars-sim.toml projection 0`.
use std::path::Path;

use autonomy::executive::ExecutiveConfig;
use evaluation::{MethodKind, load_scenario};
use policy::Policy;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .map_or("scenarios/mars-sim.toml", |s| s.as_str());
    let method = MethodKind::parse(args.get(2).map_or("projection", |s| s.as_str()))?;
    let index: u32 = args.get(3).map_or(Ok(0), |s| s.parse())?;
    let every: u32 = args.get(4).map_or(Ok(4), |s| s.parse())?;
    let dump: u32 = args.get(5).map_or(Ok(u32::MAX), |s| s.parse())?;
    let sc = load_scenario(Path::new(path), index, 1, None)?;
    let trial = &sc.trials[0].trial;
    let world = sc.world.clone();
    let dir = if method == MethodKind::Finetuned {
        "rover/models/v4-finetuned-dagger-s0"
    } else {
        "rover/models/v3-base-s0"
    };
    let policy = Policy::load(Path::new(dir))?;
    let arm = evaluation::Arm::new(method, 0.5, 1.0);
    let cfg = ExecutiveConfig {
        method: arm.guidance(),
        gamma: arm.gamma,
        seed: evaluation::trial_seed(1, trial.index),
        ..Default::default()
    };
    println!("start {:?} goal {:?}", trial.start, trial.goal);
    // The evaluation's own trial loop (the one closed-loop driver), observed per cycle.
    let d = evaluation::drive_observed(world, trial, policy, cfg, |c, st, exec, vehicle| {
        let rep = &st.report;
        let reach = rep.executed.last().map_or(0.0, |e| e[0].hypot(e[1]));
        let nstat = rep
            .samples()
            .filter(|s| s.iter().all(|p| p[0] == 0.0 && p[1] == 0.0))
            .count();
        // The pose the cycle planned from (the vehicle has moved on since).
        let p = rep.pose;
        if c % every == 0 || rep.arrived {
            println!(
                "{c:4} pose ({:6.2},{:6.2},{:5.2}) d={:5.1} safe {:.2}->{:.2} stat_safe {} zero {:2} reach {:.2} expl {} esc {:?} stop {:?} rej {} prev {} small {}",
                p.x,
                p.y,
                p.yaw,
                rep.distance.unwrap_or(f32::NAN),
                rep.stats.safe_fraction_before,
                rep.stats.safe_fraction_after,
                rep.stats.stationary_safe,
                nstat,
                reach,
                rep.exploring,
                rep.escape.then_some(rep.gamma_in_force),
                rep.safe_stop,
                rep.stats.rejections,
                rep.stats.previous_projections,
                rep.stats.small_action_projections
            );
        }
        if c == dump {
            let m = exec.risk_map();
            let level = |v: f32| {
                if v <= 0.5 {
                    '.'
                } else if v <= 1.0 {
                    '+'
                } else {
                    '#'
                }
            };
            let n = m.cells();
            println!(
                "dilated risk around the rover (x right, y up, 0.1 m; '.' <= 0.5 < '+' <= 1 < '#', R rover):"
            );
            grid(p, |x, y| level(m.dilated_at(x, y)));
            println!("cell CVaR ('u' unknown height, same levels):");
            grid(p, |x, y| match m.cell_of(x, y) {
                None => ' ',
                Some((ix, iy)) if !m.height_var()[iy * n + ix].is_finite() => 'u',
                Some((ix, iy)) => level(m.cvar()[iy * n + ix]),
            });
            for s in rep.samples().take(5) {
                println!("sample {s:?}");
            }
        }
        if rep.arrived {
            println!("arrived");
        }
        if let Some(f) = vehicle.sim.failure() {
            println!("failure {f:?}");
        }
    })?;
    println!(
        "end: goal success {}, declared arrival {}, {} cycles, {:.2} m from the goal",
        d.outcome.goal_success,
        d.outcome.declared_arrival,
        d.outcome.cycles,
        d.outcome.final_distance_to_goal_m
    );
    Ok(())
}

/// Prints a 5 m x 5 m grid around the rover at 0.1 m, one character per point.
fn grid(p: vehicle::frame::Pose2, f: impl Fn(f64, f64) -> char) {
    for j in (-25..=25).rev() {
        let row: String = (-25..=25)
            .map(|i| {
                if i == 0 && j == 0 {
                    'R'
                } else {
                    f(p.x + 0.1 * f64::from(i), p.y + 0.1 * f64::from(j))
                }
            })
            .collect();
        println!("{row}");
    }
}
