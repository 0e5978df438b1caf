//! Closed-loop cycle time by stage (issue 15, item 1): what a cycle costs in the drive,
//! not in one easy planning call.
//!
//! For each guidance method at N = 8 (the hardware setting) and N = 50, drives trial 0 of
//! each test world (`mars-sim`, `mars-yard-easy`, `mars-yard-hard`) for up to 30 s of
//! mission time with the shipped ONNX model (ort, one intra-op thread) through the one
//! closed-loop driver, and prints per stage (sense, risk, encode, sample, select) and for
//! the whole cycle the median, the 99th percentile (nearest rank) and the maximum over
//! every cycle of the three drives. Beside them, **scan**: the simulator's range scan
//! (13,320 rays, outside the executive), timed again after each cycle from the rover's
//! pose with the vehicle's own sensor, and **sense + scan**: sensing and map fusion
//! together, issue 15's 1.5 ms target. The methods drive different paths, so their cycles
//! are not the same states; `rover-eval`'s `trials.csv` has the same figures per trial.
//!
//! Then, on the **same states**: the planner states of every cycle of the projection
//! drives (N = 50) are replayed with each method (`Executive::plan_from`, the method and
//! N set in the state), the methods interleaved state by state, and the sample stage's
//! p50 / p99 / max is printed with each method's ratio to the unguided one: for the first
//! pass, and for each state's fastest of three passes (the tail over states without the
//! machine's passing stalls, which at N = 50 move a p99 by more than guidance does). A
//! pass goes over every state before the next begins, so a state's three runs are about
//! a third of the comparison apart, longer than this VM's slow stretches (seconds to
//! minutes; runs back to back would share one). Below each table, the correlation over
//! states of the unguided sample stage between the first two passes: near 1 when some
//! states cost more than others, near 0 or below when the slow cycles are where the
//! machine was slow.
//!
//! Before the first table and after the last, a **machine probe** (the median of 200
//! noise-predictor calls at N = 8) says what state the machine was in: on a VM whose
//! model calls change by up to 2x between quarter hours, compare runs with similar probes.
//!
//! Run: `cargo bench -p evaluation --bench closed_loop` (about four minutes).
//! `RGD_BENCH_MODEL=DIR` drives with the model in DIR instead of `rover/models/base` (to
//! compare two versions of a model on the same machine, one run after the other).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use autonomy::executive::{Executive, ExecutiveConfig, PlanState, STAGES};
use evaluation::{drive_observed, trial_seed};
use guidance::GuidanceMethod;
use policy::Policy;
use rand::SeedableRng;
use sim::World;

const WORLDS: [&str; 3] = ["mars-sim", "mars-yard-easy", "mars-yard-hard"];
const LIMIT_S: f64 = 30.0;
/// Passes over the recorded states in the same-states comparison.
const REPEATS: usize = 3;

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

fn model_dir() -> PathBuf {
    std::env::var("RGD_BENCH_MODEL")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("rover/models/base"))
}

fn load_policy() -> Policy {
    match Policy::load(&model_dir()) {
        Ok(p) => p,
        Err(e) => panic!("closed-loop bench: {e}"),
    }
}

/// The planner state of every cycle of a projection drive of trial 0 of `w`.
fn recorded_states(w: &Arc<World>, n: usize) -> Vec<PlanState> {
    let mut t = w
        .trial(0)
        .unwrap_or_else(|e| panic!("closed-loop bench: {e}"));
    t.time_limit_s = LIMIT_S;
    let cfg = ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        samples: n,
        seed: trial_seed(1, 0),
        ..Default::default()
    };
    evaluation::drive_plan_states(w.clone(), &t, load_policy(), cfg)
        .unwrap_or_else(|e| panic!("closed-loop bench: {e}"))
}

/// The sample stage of each method on the same recorded states, interleaved.
fn same_states(worlds: &[Arc<World>]) {
    for n in [8usize, 50] {
        let states: Vec<PlanState> = worlds.iter().flat_map(|w| recorded_states(w, n)).collect();
        let (capability, start) = {
            let w = &worlds[0];
            let t = w
                .trial(0)
                .unwrap_or_else(|e| panic!("closed-loop bench: {e}"));
            match evaluation::trial_vehicle(w.clone(), &t, 1) {
                Ok(v) => (v.capability(), t.start),
                Err(e) => panic!("closed-loop bench: {e}"),
            }
        };
        let mut execs: Vec<(&str, GuidanceMethod, Executive)> = methods()
            .into_iter()
            .map(|(name, m)| {
                let e = Executive::new(
                    load_policy(),
                    capability,
                    start,
                    ExecutiveConfig {
                        method: m,
                        samples: n,
                        ..Default::default()
                    },
                )
                .unwrap_or_else(|e| panic!("closed-loop bench: {e}"));
                (name, m, e)
            })
            .collect();
        // REPEATS passes over every state, the methods in turn on each: the first pass's
        // times (as a drive meets them) and each state's fastest of the passes (what the
        // state costs, without the machine's slow stretches).
        // times[pass][method][state]
        let mut times = vec![vec![vec![0.0f32; states.len()]; execs.len()]; REPEATS];
        for pass_times in &mut times {
            for (si, ps) in states.iter().enumerate() {
                for (k, (_, m, e)) in execs.iter_mut().enumerate() {
                    let mut p = ps.clone();
                    p.state.method = *m;
                    p.state.samples = n;
                    match e.plan_from(&p) {
                        Ok(r) => pass_times[k][si] = r.sample_ms,
                        Err(err) => panic!("closed-loop bench: {err}"),
                    }
                }
            }
        }
        let first: Vec<Vec<f32>> = times[0].clone();
        let fastest: Vec<Vec<f32>> = (0..execs.len())
            .map(|k| {
                (0..states.len())
                    .map(|si| times.iter().map(|t| t[k][si]).fold(f32::INFINITY, f32::min))
                    .collect()
            })
            .collect();
        let r = correlation(&times[0][0], &times[1][0]);
        println!(
            "same states, N = {n}: the planner states of {} cycles of the projection drives, {REPEATS} passes over all the states, each method in turn on each; sample stage, ms: first pass | each state's fastest pass",
            states.len()
        );
        println!(
            "| method | first: p50 / p99 / max | p50 / unguided | p99 / unguided | fastest: p50 / p99 / max | p50 / unguided | p99 / unguided |"
        );
        println!("|---|---|---|---|---|---|---|");
        let (b1, b2) = (pct(first[0].clone()), pct(fastest[0].clone()));
        for (((name, _, _), v), w) in execs.iter().zip(first).zip(fastest) {
            let [a, b, c] = pct(v);
            let [d, e, f] = pct(w);
            println!(
                "| {name} | {a:.2} / {b:.2} / {c:.2} | {:.2} | {:.2} | {d:.2} / {e:.2} / {f:.2} | {:.2} | {:.2} |",
                a / b1[0],
                b / b1[1],
                d / b2[0],
                e / b2[1]
            );
        }
        println!(
            "unguided sample stage, per state, pass 1 against pass 2: correlation {r:.2} (near 1: some states cost more; near 0 or below: the slow cycles are the machine's)"
        );
    }
}

/// Pearson's correlation of two equally long series.
fn correlation(a: &[f32], b: &[f32]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let mean = |v: &[f32]| v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.iter().zip(b) {
        let (dx, dy) = (f64::from(x) - ma, f64::from(y) - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    sab / (saa * sbb).sqrt()
}

/// The machine's state: the median of 200 noise-predictor calls at N = 8 (one condition
/// row, the model's own inputs fixed), ms. Printed at the start and the end of a run, so
/// that a table from a machine in a slower state can be told apart (this VM's model calls
/// change by up to 2x from one quarter hour to the next).
fn machine_probe() -> f64 {
    use guidance::diffusion::NoisePredictor;
    let mut p = load_policy();
    let d = p.meta().config.latent_dim;
    let np = p.noise_predictor();
    let n = 8;
    let dim = np.action_space().dim();
    let x: Vec<f32> = (0..n * dim).map(|i| (i % 7) as f32 * 0.25 - 0.75).collect();
    let mut out = vec![0.0; n * dim];
    if let Err(e) = np.set_latent(&vec![0.1; d]) {
        panic!("closed-loop bench: {e}");
    }
    let mut t: Vec<f64> = (0..220)
        .map(|_| {
            let t0 = std::time::Instant::now();
            if let Err(e) = np.predict_noise(&x, n, 5, &mut out) {
                panic!("closed-loop bench: {e}");
            }
            t0.elapsed().as_secs_f64() * 1e3
        })
        .skip(20)
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn main() {
    let probe = machine_probe();
    println!("machine probe at the start: one noise-predictor call at N = 8, median {probe:.3} ms");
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
    println!(
        "| method | N | cycles | {} | cycle | scan | sense + scan |",
        STAGES.join(" | ")
    );
    println!("|---|---|---|{}---|---|---|", "---|".repeat(STAGES.len()));
    for n in [8usize, 50] {
        for (name, method) in methods() {
            let mut stages: [Vec<f32>; 5] = Default::default();
            let mut cycle = Vec::new();
            let (mut scan, mut sensing) = (Vec::new(), Vec::new());
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
            for w in &worlds {
                let mut t = match w.trial(0) {
                    Ok(t) => t,
                    Err(e) => panic!("closed-loop bench: {e}"),
                };
                t.time_limit_s = LIMIT_S;
                let policy = load_policy();
                let cfg = ExecutiveConfig {
                    method,
                    samples: n,
                    seed: trial_seed(1, 0),
                    ..Default::default()
                };
                let r = drive_observed(w.clone(), &t, policy, cfg, |_, st, _, v| {
                    for (v, ms) in stages.iter_mut().zip(st.report.stage_ms()) {
                        v.push(ms);
                    }
                    cycle.push(st.report.total_ms());
                    let t0 = std::time::Instant::now();
                    let pose = v.sim.state().pose;
                    let s = v.range_sensor().scan(&v.world().terrain, pose, &mut rng);
                    let ms = t0.elapsed().as_secs_f32() * 1e3;
                    std::hint::black_box(s.map(|s| s.points.len()).unwrap_or(0));
                    scan.push(ms);
                    sensing.push(ms + st.report.stage_ms()[0]);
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
            let [d, e, f] = pct(scan);
            let [g, h, i] = pct(sensing);
            println!(
                "| {name} | {n} | {n_cycles} | {} | {a:.2} / {b:.2} / {c:.2} | {d:.2} / {e:.2} / {f:.2} | {g:.2} / {h:.2} / {i:.2} |",
                cells.join(" | ")
            );
        }
    }
    same_states(&worlds);
    let probe = machine_probe();
    println!("machine probe at the end: one noise-predictor call at N = 8, median {probe:.3} ms");
}
