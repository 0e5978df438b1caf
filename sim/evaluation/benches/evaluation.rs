//! Evaluation-loop benchmark (issue 6, item 7): the closed loop of `rover-eval` with the
//! N = 50 projection planner on `mars-sim`, one core (ort with one intra-op thread).
//!
//! - `loop_10s`: [`evaluation::drive`] of trial 0 for 10 s of mission time
//!   (40 cycles at 4 Hz): simulated seconds per wall second per core = 10 s / time;
//! - `planner_cycle`: one executive cycle (sense, map, risk, encode, N = 50 projection
//!   sampling, select) from trial 0's start;
//! - `worst_case_cycle`: one cycle at the largest settings the protocol accepts (the
//!   bounded cycle of `docs/risk.md`);
//! - `simulator_cycle`: the simulator's share of a cycle: camera render plus tracking a
//!   straight 1 m trajectory for 0.25 s.
//!
//! Before divan's table it prints one measured 20 s drive split into planner and
//! simulator time (the model loaded before the clock starts, as an evaluation worker
//! keeps its models between drives; the load's time beside it), and the process's peak
//! RSS (`VmHWM`) after the benchmarks.
//!
//! Run: `cargo bench -p rover --bench evaluation`.

use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use autonomy::executive::{CYCLE_S, Executive, ExecutiveConfig};
use evaluation::{drive, peak_rss_kib, trial_seed};
use guidance::GuidanceMethod;
use policy::Policy;
use sim::{Sim, Trial, World};

const N: usize = 50;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn world() -> Arc<World> {
    match World::load(&root().join("scenarios/mars-sim.toml")) {
        Ok(w) => Arc::new(w),
        Err(e) => panic!("evaluation bench: {e}"),
    }
}

fn trial(w: &World, limit_s: f64) -> Trial {
    match w.trial(0) {
        Ok(mut t) => {
            t.time_limit_s = limit_s;
            t
        }
        Err(e) => panic!("evaluation bench: {e}"),
    }
}

fn policy() -> Policy {
    match Policy::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rover/models/base")) {
        Ok(p) => p,
        Err(e) => panic!("evaluation bench: {e}"),
    }
}

fn cfg() -> ExecutiveConfig {
    ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        samples: N,
        seed: trial_seed(1, 0),
        ..Default::default()
    }
}

fn main() {
    let w = world();
    let t = trial(&w, 20.0);
    // The model is loaded before the clock starts, as `rover-eval`'s workers keep theirs
    // from one drive to the next; the load is printed on its own.
    let load = std::time::Instant::now();
    let p = policy();
    let load_s = load.elapsed().as_secs_f64();
    let start = std::time::Instant::now();
    match drive(w.clone(), &t, p, cfg()) {
        Ok(d) => {
            let wall = start.elapsed().as_secs_f64();
            println!(
                "mars-sim trial 0, projection N={N}, {:.1} s mission in {:.2} s wall (one core, \
                 the model loaded before, in {load_s:.3} s): \
                 {:.2} simulated s per wall s ({:.2} with the load); planner {:.3} s ({:.1} \
                 ms/cycle: sense {:.1}, risk {:.1}, encode {:.1}, sample {:.1}), simulator \
                 {:.3} s ({:.1} ms/cycle), {} cycles",
                d.outcome.time_s,
                wall,
                d.outcome.time_s / wall,
                d.outcome.time_s / (wall + load_s),
                d.planner_s,
                1e3 * d.planner_s / f64::from(d.outcome.cycles),
                d.stage_ms[0],
                d.stage_ms[1],
                d.stage_ms[2],
                d.stage_ms[3],
                d.sim_s,
                1e3 * d.sim_s / f64::from(d.outcome.cycles),
                d.outcome.cycles
            );
        }
        Err(e) => panic!("evaluation bench: {e}"),
    }
    let (mut exec, inputs) = worst_case();
    match exec.cycle(&inputs) {
        Ok(r) => println!(
            "worst case (N = 256, projection t1 = t2 = 0, 1000/1000 loop bounds, gamma 0): \
             {:.0} ms (sense {:.1}, risk {:.1}, encode {:.1}, sample {:.1}); {} risk evaluations \
             (budget {} + N(K + H)), {} samples sent to the stationary fallback by the budget",
            r.total_ms(),
            r.sense_ms,
            r.risk_ms,
            r.encode_ms,
            r.sample_ms,
            r.stats.risk_evaluations,
            guidance::RISK_EVALUATION_BUDGET,
            r.stats.budget_exhausted
        ),
        Err(e) => panic!("evaluation bench: {e}"),
    }
    divan::main();
    println!(
        "peak RSS (VmHWM) of the benchmark process: {} MiB",
        peak_rss_kib().map_or_else(|| "unknown".into(), |k| format!("{:.1}", k as f64 / 1024.0))
    );
}

#[divan::bench(sample_count = 3, sample_size = 1)]
fn loop_10s(bencher: divan::Bencher) {
    let w = world();
    let t = trial(&w, 10.0);
    bencher
        .with_inputs(policy)
        .bench_values(|p| black_box(drive(w.clone(), &t, p, cfg()).map(|d| d.outcome.cycles)));
}

#[divan::bench(sample_count = 20, sample_size = 1)]
fn planner_cycle(bencher: divan::Bencher) {
    // One cycle's sensor readings (as the driver takes them), planned on again and again.
    let (mut exec, inputs) = cycle_setup(cfg());
    bencher.bench_local(|| black_box(exec.cycle(&inputs).map(|r| r.executed.len())));
}

/// An executive with `cfg` at trial 0's start and its first cycle's inputs.
fn cycle_setup(cfg: ExecutiveConfig) -> (Executive, autonomy::executive::CycleInputs) {
    let w = world();
    let t = trial(&w, 10.0);
    let mut vehicle = match evaluation::trial_vehicle(w.clone(), &t, 1) {
        Ok(v) => v,
        Err(e) => panic!("evaluation bench: {e}"),
    };
    let image = match w.goal_image(&t) {
        Ok(g) => g,
        Err(e) => panic!("evaluation bench: {e}"),
    };
    let exec = match Executive::new(policy(), vehicle.capability(), t.start, cfg) {
        Ok(e) => e,
        Err(e) => panic!("evaluation bench: {e}"),
    };
    let goal = autonomy::executive::Goal {
        id: 1,
        image,
        route: 1,
    };
    match autonomy::driver::sense(
        &mut vehicle,
        &vehicle::ManualClock::default(),
        Some(goal),
        None,
        &[],
    ) {
        Ok(i) => (exec, i),
        Err(e) => panic!("evaluation bench: {e}"),
    }
}

/// The worst case the protocol accepts (`docs/risk.md`, "A bounded cycle"): N = 256,
/// projection with every step in the rejection regime (t1 = t2 = 0) and the loop bounds
/// at their maximum (1000 rejections, 1000 projection iterations), gamma 0 so that every
/// proposal is unsafe: the loops run until the call's risk evaluation budget is spent.
fn worst_case() -> (Executive, autonomy::executive::CycleInputs) {
    cycle_setup(ExecutiveConfig {
        method: GuidanceMethod::Projection {
            t1: 0,
            t2: 0,
            a: 0.3,
            max_rejections: 1000,
            max_projection_iters: 1000,
        },
        gamma: 0.0,
        samples: 256,
        ..cfg()
    })
}

#[divan::bench(sample_count = 5, sample_size = 1)]
fn worst_case_cycle(bencher: divan::Bencher) {
    let (mut exec, inputs) = worst_case();
    bencher.bench_local(|| black_box(exec.cycle(&inputs).map(|r| r.executed.len())));
}

#[divan::bench(sample_count = 50, sample_size = 1)]
fn simulator_cycle(bencher: divan::Bencher) {
    let w = world();
    let t = trial(&w, 10.0);
    let sim = match Sim::for_trial(w.clone(), &t) {
        Ok(s) => s,
        Err(e) => panic!("evaluation bench: {e}"),
    };
    let path: Vec<[f32; 2]> = (1..=8).map(|i| [0.125 * i as f32, 0.0]).collect();
    bencher
        .with_inputs(|| sim.clone())
        .bench_local_values(|mut s| {
            let img = s.camera_image();
            s.step(&path, CYCLE_S);
            black_box((img.rgb.len(), s.pose()))
        });
}
