//! Closed-loop cycle time by stage (issue 15, item 1): what a cycle costs in the drive,
//! not in one easy planning call.
//!
//! For each guidance method at N = 8 (the hardware setting) and N = 50, drives trial 0 of
//! each test world (`mars-sim`, `mars-yard-easy`, `mars-yard-hard`) for up to 30 s of
//! mission time with the shipped ONNX model (ort, one intra-op thread) through the one
//! closed-loop driver, and prints per stage (sense, risk, encode, sample, select) and for
//! the whole cycle the median, the 99th percentile (nearest rank) and the maximum over
//! every cycle of the three drives. The methods drive different paths, so their cycles
//! are not the same states; `rover-eval`'s `trials.csv` has the same figures per trial.
//!
//! Run: `cargo bench -p evaluation --bench closed_loop` (about three minutes).
//! `RGD_BENCH_MODEL=DIR` drives with the model in DIR instead of `rover/models/base` (to
//! compare two versions of a model on the same machine, one run after the other).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use autonomy::executive::{ExecutiveConfig, STAGES};
use evaluation::{drive_observed, trial_seed};
use guidance::GuidanceMethod;
use policy::Policy;
use sim::World;

const WORLDS: [&str; 3] = ["mars-sim", "mars-yard-easy", "mars-yard-hard"];
const LIMIT_S: f64 = 30.0;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn methods() -> [(&'static str, GuidanceMethod); 4] {
    [
        ("none", GuidanceMethod::None),
        ("classifier", GuidanceMethod::Classifier { eta: 1.0 }),
        ("filter", GuidanceMethod::Filter),
        ("projection", GuidanceMethod::projection_default()),
    ]
}

fn pct(mut v: Vec<f32>) -> [f32; 3] {
    let c = {
        v.retain(|x| x.is_finite());
        autonomy::mission::cycle_times(v.into_iter())
    };
    [c.p50, c.p99, c.max]
}

fn main() {
    let worlds: Vec<Arc<World>> = WORLDS
        .iter()
        .map(
            |w| match World::load(&root().join(format!("scenarios/{w}.toml"))) {
                Ok(w) => Arc::new(w),
                Err(e) => panic!("closed-loop bench: {e}"),
            },
        )
        .collect();
    println!(
        "closed-loop cycle time by stage, ms: p50 / p99 / max over every cycle of trial 0 of {} ({LIMIT_S} s limit each), one thread",
        WORLDS.join(", ")
    );
    println!("| method | N | cycles | {} | cycle |", STAGES.join(" | "));
    println!("|---|---|---|{}---|", "---|".repeat(STAGES.len()));
    for n in [8usize, 50] {
        for (name, method) in methods() {
            let mut stages: [Vec<f32>; 5] = Default::default();
            let mut cycle = Vec::new();
            for w in &worlds {
                let mut t = match w.trial(0) {
                    Ok(t) => t,
                    Err(e) => panic!("closed-loop bench: {e}"),
                };
                t.time_limit_s = LIMIT_S;
                let dir = std::env::var("RGD_BENCH_MODEL")
                    .map(PathBuf::from)
                    .unwrap_or_else(|_| root().join("rover/models/base"));
                let policy = match Policy::load(&dir) {
                    Ok(p) => p,
                    Err(e) => panic!("closed-loop bench: {e}"),
                };
                let cfg = ExecutiveConfig {
                    method,
                    samples: n,
                    seed: trial_seed(1, 0),
                    ..Default::default()
                };
                let r = drive_observed(w.clone(), &t, policy, cfg, |_, st, _, _| {
                    for (v, ms) in stages.iter_mut().zip(st.report.stage_ms()) {
                        v.push(ms);
                    }
                    cycle.push(st.report.total_ms());
                });
                if let Err(e) = r {
                    panic!("closed-loop bench: {e}");
                }
            }
            let cells: Vec<String> = stages
                .into_iter()
                .map(|v| {
                    let [a, b, c] = pct(v);
                    format!("{a:.2} / {b:.2} / {c:.2}")
                })
                .collect();
            let n_cycles = cycle.len();
            let [a, b, c] = pct(cycle);
            println!(
                "| {name} | {n} | {n_cycles} | {} | {a:.2} / {b:.2} / {c:.2} |",
                cells.join(" | ")
            );
        }
    }
}
