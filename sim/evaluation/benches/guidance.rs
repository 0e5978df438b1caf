//! One full guided planning call (N = 8 and 50 samples, K = 10 steps) per guidance
//! method, with the analytic System 1 ([`MixturePredictor`]) on two risk constraints of
//! a 10 m x 10 m map at 0.1 m (100 x 100 cells) with rocks in the way:
//! - `synthetic`: [`GridRiskMap`] (a footprint-dilated risk grid, gamma 0.5);
//! - `system2`: the real System 2 ([`TrajectoryRisk`] over a [`RiskMap`] built from an
//!   elevation map with the same rocks, gamma 0.5).
//!
//! Before divan runs, `main` prints the median time of each method and the ratio
//! projection / vanilla (the target: at most 1.3x).
//!
//! `cargo bench -p rover --bench guidance`
//!
//! Then the same with the shipped ONNX System 1 (`rover/models/base` through ort, one
//! intra-op thread), conditioned on a real camera context and goal image rendered in
//! `mars-sim`, on the System 2 map: sampling alone, and encoder + sampling (a whole
//! planning call of a cycle); ratio projection / vanilla printed. Targets (issue): N = 50
//! full call at most 25 ms, projection at most 1.3x vanilla.

use std::time::{Duration, Instant};

use guidance::diffusion::{ActionSpace, MixturePredictor, NoisePredictor, NoiseSchedule};
use guidance::testing::GridRiskMap;
use guidance::{GuidanceMethod, plan};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use risk::constraint::RiskConstraint;
use risk::elevation_map::{CellBelief, ElevationMap, ElevationMapConfig};
use risk::{RiskMap, RiskParams, TrajectoryRisk};
use vehicle::frame::Pose2;

const CELLS: usize = 100;
const RES: f32 = 0.1;
const GAMMA: f32 = 0.5;
/// Rocks: (centre, radius), metres, rover frame; 0.4 m high in the elevation map. The
/// first blocks the straight mode; the detours clear it by more than 1.2 m (System 2's
/// dilated risk reaches about 1 m beyond a rock's edge: the 0.43 m footprint, its 0.3 m
/// plane window and the slope of the rock's flanks).
const ROCKS: [([f32; 2], f32); 4] = [
    ([1.6, 0.0], 0.25),
    ([3.6, 2.6], 0.3),
    ([3.2, -2.8], 0.3),
    ([-1.0, 1.5], 0.4),
];
/// Footprint radius of the synthetic map, as System 2's default rover (metres).
const FOOTPRINT: f32 = 0.43;
/// Lateral swing of the detour modes, metres.
const DETOUR: f32 = 1.5;
const ROCK_HEIGHT: f32 = 0.4;

fn rock_at(x: f32, y: f32) -> bool {
    ROCKS.iter().any(|(c, r)| (x - c[0]).hypot(y - c[1]) <= *r)
}

fn synthetic_map() -> GridRiskMap {
    let origin = [-(CELLS as f32) * RES / 2.0; 2];
    let mut values = vec![0.1f32; CELLS * CELLS];
    for iy in 0..CELLS {
        for ix in 0..CELLS {
            let x = origin[0] + (ix as f32 + 0.5) * RES;
            let y = origin[1] + (iy as f32 + 0.5) * RES;
            if rock_at(x, y) {
                values[iy * CELLS + ix] = 1.0;
            }
        }
    }
    GridRiskMap::new(CELLS, CELLS, RES, origin, &values, FOOTPRINT, GAMMA, 2.0)
}

fn system2_map() -> RiskMap {
    let mut m = match ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0) {
        Ok(m) => m,
        Err(e) => panic!("elevation map: {e}"),
    };
    for iy in 0..m.cells() {
        for ix in 0..m.cells() {
            let c = m.cell_center(ix, iy);
            let z = if rock_at(c[0] as f32, c[1] as f32) {
                ROCK_HEIGHT
            } else {
                0.0
            };
            m.set_cell(
                ix,
                iy,
                Some(CellBelief {
                    mean: z,
                    variance: 2.5e-5,
                }),
            );
        }
    }
    match RiskMap::from_elevation(&m, RiskParams::default()) {
        Ok(r) => r,
        Err(e) => panic!("risk map: {e}"),
    }
}

/// A detour: forward to `x`, swinging out sideways by `y` half-way and back.
fn detour(x: f32, y: f32) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|i| {
            let s = i as f32 / 8.0;
            [x * s, y * (std::f32::consts::PI * s).sin()]
        })
        .collect()
}

/// The analytic System 1: 3.2 m straight through the first rock (0.5), or around it
/// swinging out 1.5 m (0.25 each); 0.6 m per normalised unit.
fn predictor() -> MixturePredictor {
    let space = ActionSpace::new(8, [0.6, 0.6]);
    let schedule = NoiseSchedule::squaredcos_cap_v2(10);
    match (space, schedule) {
        (Ok(space), Ok(schedule)) => {
            match MixturePredictor::from_trajectories(
                schedule,
                space,
                &[
                    (0.5, detour(3.2, 0.0), 0.15),
                    (0.25, detour(3.2, DETOUR), 0.15),
                    (0.25, detour(3.2, -DETOUR), 0.15),
                ],
            ) {
                Ok(p) => p,
                Err(e) => panic!("predictor: {e}"),
            }
        }
        _ => panic!("bad schedule or action space"),
    }
}

fn methods() -> [(&'static str, GuidanceMethod); 4] {
    [
        ("none", GuidanceMethod::None),
        ("classifier", GuidanceMethod::Classifier { eta: 1.0 }),
        ("filter", GuidanceMethod::Filter),
        ("projection", GuidanceMethod::projection_default()),
    ]
}

fn one_call(
    p: &mut MixturePredictor,
    c: &dyn RiskConstraint,
    m: &GuidanceMethod,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> usize {
    match plan(p, c, m, n, rng) {
        Ok(out) => out.samples.len(),
        Err(e) => panic!("plan: {e}"),
    }
}

/// Median wall time (microseconds) of `reps` calls, mean risk evaluations and safe
/// fraction; prints the mean interventions of a projection.
fn median_us(c: &dyn RiskConstraint, m: &GuidanceMethod, n: usize, reps: usize) -> (f64, f64, f64) {
    median_us_with(c, m, n, reps, Duration::ZERO)
}

/// The analytic System 1 plus a busy wait per batched call, standing in for the cost
/// of the shipped network (the budget: 25 ms per 10-step call, 2.5 ms a step).
struct Slowed {
    inner: MixturePredictor,
    delay: Duration,
}

impl NoisePredictor for Slowed {
    type Error = <MixturePredictor as NoisePredictor>::Error;
    fn schedule(&self) -> &NoiseSchedule {
        self.inner.schedule()
    }
    fn action_space(&self) -> &ActionSpace {
        self.inner.action_space()
    }
    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), Self::Error> {
        let t0 = Instant::now();
        let r = self.inner.predict_noise(x, n, k, out);
        while t0.elapsed() < self.delay {
            std::hint::spin_loop();
        }
        r
    }
}

fn median_us_with(
    c: &dyn RiskConstraint,
    m: &GuidanceMethod,
    n: usize,
    reps: usize,
    delay: Duration,
) -> (f64, f64, f64) {
    let mut p = Slowed {
        inner: predictor(),
        delay,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut times = Vec::with_capacity(reps);
    let (mut evals, mut safe) = (0usize, 0.0f64);
    let mut acc = [0.0f64; 8];
    for _ in 0..reps {
        let t0 = Instant::now();
        let out = match plan(&mut p, c, m, n, &mut rng) {
            Ok(o) => o,
            Err(e) => panic!("plan: {e}"),
        };
        times.push(t0.elapsed().as_secs_f64() * 1e6);
        evals += out.stats.risk_evaluations;
        safe += f64::from(out.stats.safe_fraction_after);
        let s = &out.stats;
        acc[0] += s.unsafe_proposals as f64;
        acc[1] += s.rejections as f64;
        acc[2] += s.previous_projections as f64;
        acc[3] += s.small_action_projections as f64;
        acc[4] += s.fallbacks.rejection_to_previous as f64;
        acc[5] += s.fallbacks.previous_to_small_action as f64;
        acc[6] += s.fallbacks.small_action_to_stationary as f64;
        acc[7] += s.time.guidance.as_secs_f64() * 1e6;
    }
    if matches!(m, GuidanceMethod::Projection { .. }) {
        let r = reps as f64;
        println!(
            "    per call: unsafe proposals {:.1}, rejections {:.1}, previous projections {:.1}, \
             small-action projections {:.1}; fallbacks rejection->previous {:.1}, \
             previous->small {:.1}, small->stationary {:.1}; guidance time (risk evaluations included) {:.0} us",
            acc[0] / r,
            acc[1] / r,
            acc[2] / r,
            acc[3] / r,
            acc[4] / r,
            acc[5] / r,
            acc[6] / r,
            acc[7] / r
        );
    }
    times.sort_by(f64::total_cmp);
    (
        times[reps / 2],
        evals as f64 / reps as f64,
        safe / reps as f64,
    )
}

fn summary() {
    let synthetic = synthetic_map();
    let real = system2_map();
    let real = TrajectoryRisk::new(&real, Pose2::default(), GAMMA);
    for (name, c) in [
        ("synthetic", &synthetic as &dyn RiskConstraint),
        ("system2", &real),
    ] {
        let straight = detour(3.2, 0.0);
        let left = detour(3.2, DETOUR);
        println!(
            "{name}: start safe {}, c_risk straight {:.3} (first unsafe waypoint {:?}), \
             left detour {:.3} (first unsafe {:?})",
            c.start_is_safe(),
            c.c_risk(&straight),
            c.first_unsafe(&straight),
            c.c_risk(&left),
            c.first_unsafe(&left)
        );
    }
    let maps: [(&str, &dyn RiskConstraint); 2] = [("synthetic", &synthetic), ("system2", &real)];
    println!("median of 200 calls, K = 10, analytic System 1 (3-mode mixture), one thread");
    println!(
        "{:<10} {:>3} {:<11} {:>10} {:>10} {:>9}",
        "map", "N", "method", "median_us", "risk_evals", "safe"
    );
    for (name, c) in maps {
        for n in [8usize, 50] {
            let mut vanilla = f64::NAN;
            for (mname, m) in methods() {
                let (t, evals, safe) = median_us(c, &m, n, 200);
                if mname == "none" {
                    vanilla = t;
                }
                println!("{name:<10} {n:>3} {mname:<11} {t:>10.1} {evals:>10.1} {safe:>9.3}");
                if mname == "projection" {
                    println!(
                        "{name:<10} {n:>3} ratio projection/vanilla = {:.2}",
                        t / vanilla
                    );
                }
            }
        }
    }
    let delay = Duration::from_micros(2500);
    println!("with a model cost of 2.5 ms per batched step (busy wait), median of 30 calls:");
    for (name, c) in maps {
        for n in [8usize, 50] {
            let (v, _, _) = median_us_with(c, &GuidanceMethod::None, n, 30, delay);
            let (p, _, _) = median_us_with(c, &GuidanceMethod::projection_default(), n, 30, delay);
            println!(
                "{name:<10} {n:>3} none {:.2} ms, projection {:.2} ms, ratio projection/vanilla = {:.3}",
                v / 1e3,
                p / 1e3,
                p / v
            );
        }
    }
}

/// The shipped ONNX model on the System 2 map: median of `reps` planning calls per
/// method for N = 8 and 50, sampling alone and with the cycle's encoder call.
fn onnx_summary(reps: usize) {
    use policy::Policy;
    use sim::World;
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut policy = Policy::load(&root.join("../../rover/models/base"))
        .unwrap_or_else(|e| panic!("policy: {e}"));
    let world = World::load(&root.join("../../scenarios/mars-sim.toml"))
        .unwrap_or_else(|e| panic!("world: {e}"));
    let trial = world.trial(0).unwrap_or_else(|e| panic!("trial: {e}"));
    let state = world
        .settle(trial.start)
        .unwrap_or_else(|| panic!("start off the terrain"));
    let flag = world.goal_flag([trial.goal.x, trial.goal.y]);
    let frame = world.render(&state, &[flag]);
    let goal = world
        .goal_image(&trial)
        .unwrap_or_else(|e| panic!("goal image: {e}"));
    let context = vec![frame; policy.meta().config.context];
    let real = system2_map();
    let real = TrajectoryRisk::new(&real, Pose2::default(), GAMMA);
    println!(
        "ONNX System 1 ({}), System 2 map, K = {}, one thread, median of {reps} calls",
        policy.meta().name,
        policy.meta().config.steps
    );
    println!(
        "{:>3} {:<11} {:>12} {:>18} {:>9}",
        "N", "method", "sampling_ms", "encode+sampling_ms", "safe"
    );
    for n in [8usize, 50] {
        let mut vanilla = f64::NAN;
        for (mname, m) in methods() {
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let (mut ts, mut tf, mut safe) = (Vec::new(), Vec::new(), 0.0f64);
            for _ in 0..reps {
                let t0 = Instant::now();
                let z = policy
                    .encode(&context, Some(&goal))
                    .unwrap_or_else(|e| panic!("encode: {e}"));
                let np = policy.noise_predictor();
                np.set_latent(&z).unwrap_or_else(|e| panic!("latent: {e}"));
                let t1 = Instant::now();
                let out = plan(np, &real, &m, n, &mut rng).unwrap_or_else(|e| panic!("plan: {e}"));
                let t2 = Instant::now();
                ts.push((t2 - t1).as_secs_f64() * 1e3);
                tf.push((t2 - t0).as_secs_f64() * 1e3);
                safe += f64::from(out.stats.safe_fraction_after);
            }
            ts.sort_by(f64::total_cmp);
            tf.sort_by(f64::total_cmp);
            let (s_ms, f_ms) = (ts[reps / 2], tf[reps / 2]);
            if mname == "none" {
                vanilla = s_ms;
            }
            println!(
                "{n:>3} {mname:<11} {s_ms:>12.2} {f_ms:>18.2} {:>9.3}",
                safe / reps as f64
            );
            if mname == "projection" {
                println!(
                    "{n:>3} ratio projection/vanilla (sampling) = {:.2}",
                    s_ms / vanilla
                );
            }
        }
    }
}

fn main() {
    summary();
    onnx_summary(30);
    divan::main();
}

fn bench_method(bencher: divan::Bencher, c: &dyn RiskConstraint, method: usize, n: usize) {
    let m = methods()[method].1;
    let mut p = predictor();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    bencher.bench_local(|| one_call(&mut p, c, &m, n, &mut rng));
}

mod synthetic {
    use super::*;

    #[divan::bench(args = [8, 50])]
    fn none(b: divan::Bencher, n: usize) {
        bench_method(b, &synthetic_map(), 0, n);
    }
    #[divan::bench(args = [8, 50])]
    fn classifier(b: divan::Bencher, n: usize) {
        bench_method(b, &synthetic_map(), 1, n);
    }
    #[divan::bench(args = [8, 50])]
    fn filter(b: divan::Bencher, n: usize) {
        bench_method(b, &synthetic_map(), 2, n);
    }
    #[divan::bench(args = [8, 50])]
    fn projection(b: divan::Bencher, n: usize) {
        bench_method(b, &synthetic_map(), 3, n);
    }
}

mod system2 {
    use super::*;

    fn run(b: divan::Bencher, method: usize, n: usize) {
        let map = system2_map();
        let c = TrajectoryRisk::new(&map, Pose2::default(), GAMMA);
        bench_method(b, &c, method, n);
    }

    #[divan::bench(args = [8, 50])]
    fn none(b: divan::Bencher, n: usize) {
        run(b, 0, n);
    }
    #[divan::bench(args = [8, 50])]
    fn classifier(b: divan::Bencher, n: usize) {
        run(b, 1, n);
    }
    #[divan::bench(args = [8, 50])]
    fn filter(b: divan::Bencher, n: usize) {
        run(b, 2, n);
    }
    #[divan::bench(args = [8, 50])]
    fn projection(b: divan::Bencher, n: usize) {
        run(b, 3, n);
    }
}
