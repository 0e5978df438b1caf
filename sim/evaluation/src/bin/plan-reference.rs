//! The Rust planner against a plain NumPy + ONNX Runtime reference of the same sampler
//! (issue 15, item 3), on the same recorded planning problems, in the same run.
//!
//! 1. Drives projection (N = 50) on trial 0 of each scenario for `--seconds` of mission
//!    time and keeps every `--every`-th cycle's planning problem
//!    ([`autonomy::executive::Executive::problem`]: System 1's latent, the planning pose,
//!    the gamma in force, System 2's footprint-dilated CVaR map).
//! 2. Writes them to `--out` for `tools/reference_sampler.py` (`problems.json`,
//!    `map-NNN.f32`).
//! 3. For `--rounds` rounds, times one planning call per problem at each N, first with
//!    the Rust planner (`guidance::plan`, the rover's code), then with the reference (a
//!    subprocess, `--python`), so that the two alternate on the same machine state.
//! 4. Prints a markdown table per method: per call p50 and p99 of the whole call and of
//!    the model part, the share outside the model, and Rust / reference.
//!
//! `cargo run --release -p evaluation --bin plan-reference -- scenarios/mars-sim.toml
//! scenarios/mars-yard-hard.toml --out logs/plan-reference` (about four minutes).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use autonomy::executive::{Executive, ExecutiveConfig};
use clap::Parser;
use evaluation::{drive_plan_states, trial_seed};
use guidance::{GuidanceMethod, plan};
use policy::Policy;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use risk::trajectory::TrajectoryRisk;
use serde::{Deserialize, Serialize};
use sim::World;

#[derive(Parser, Debug)]
struct Args {
    /// Scenario files (trial 0 of each is driven).
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Output directory (problems, timings, table).
    #[arg(long)]
    out: PathBuf,
    /// Mission seconds driven per scenario.
    #[arg(long, default_value_t = 30.0)]
    seconds: f64,
    /// Keep every k-th cycle's problem.
    #[arg(long, default_value_t = 4)]
    every: usize,
    /// Samples per call, comma-separated.
    #[arg(long, default_value = "1,8,50,200")]
    n: String,
    /// Methods, comma-separated: none, projection.
    #[arg(long, default_value = "none,projection")]
    methods: String,
    /// Rounds (each round times every problem at every N with both implementations).
    #[arg(long, default_value_t = 2)]
    rounds: usize,
    /// Model directory.
    #[arg(long, default_value = "rover/models/v3-base-s0")]
    model: PathBuf,
    /// The Python with NumPy and onnxruntime (the project's `.venv`).
    #[arg(long, default_value = ".venv/bin/python")]
    python: PathBuf,
    /// The reference implementation.
    #[arg(long, default_value = "tools/reference_sampler.py")]
    reference: PathBuf,
}

/// One problem as the reference reads it (`problems.json`).
#[derive(Debug, Serialize, Deserialize)]
struct ProblemFile {
    scenario: String,
    cycle: usize,
    pose: [f64; 3],
    gamma: f32,
    latent: Vec<f32>,
    /// `map-NNN.f32`: the dilated CVaR map, `cells x cells` little-endian f32, row-major
    /// (index `ix + cells * iy`).
    map: String,
}

#[derive(Debug, Serialize)]
struct Meta {
    cells: usize,
    resolution: f64,
    sample_spacing: f64,
    /// World coordinates of each problem's map corner are in `corners` (the map rolls).
    corners: Vec<[f64; 2]>,
    horizon: usize,
    scale: [f32; 2],
    steps: usize,
    model: PathBuf,
    projection: GuidanceMethod,
}

/// `check.json`: per problem, normalised samples and Rust's exact `c_risk` of each
/// (`None`: infinite); four samples `x` at timestep 9 and Rust's `eps` for them, on the
/// first problem's latent.
#[derive(Debug, Default, Serialize)]
struct Check {
    u: Vec<Vec<Vec<f32>>>,
    c_risk: Vec<Vec<Option<f32>>>,
    x: Vec<f32>,
    eps_k9: Vec<f32>,
}

/// Per-call times of one (implementation, method, N): what both sides report.
#[derive(Debug, Default, Clone, Serialize, Deserialize)]
struct Times {
    total_ms: Vec<f64>,
    model_ms: Vec<f64>,
    safe_fraction: Vec<f64>,
}

fn main() {
    transport::logging::init("warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("plan-reference: error: {e:#}");
        std::process::exit(1);
    }
}

fn method(name: &str) -> anyhow::Result<GuidanceMethod> {
    match name {
        "none" => Ok(GuidanceMethod::None),
        "projection" => Ok(GuidanceMethod::projection_default()),
        m => bail!("--methods: '{m}' is not none or projection (the reference has those two)"),
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let ns: Vec<usize> =
        a.n.split(',')
            .map(|s| {
                s.trim()
                    .parse::<usize>()
                    .ok()
                    .filter(|n| (1..=guidance::MAX_SAMPLES).contains(n))
                    .with_context(|| format!("--n: '{s}' is not a number of samples in 1..=4096"))
            })
            .collect::<anyhow::Result<_>>()?;
    let methods: Vec<(String, GuidanceMethod)> = a
        .methods
        .split(',')
        .map(|m| Ok((m.trim().to_string(), method(m.trim())?)))
        .collect::<anyhow::Result<_>>()?;
    if a.every == 0 || a.rounds == 0 || !(a.seconds.is_finite() && a.seconds > 0.0) {
        bail!("--every and --rounds must be at least 1 and --seconds finite and > 0");
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;

    // 1. The problems.
    let mut problems = Vec::new(); // (file entry, risk map, pose)
    for path in &a.scenarios {
        let world = Arc::new(World::load(path)?);
        let name = path.file_stem().map_or_else(
            || path.display().to_string(),
            |s| s.to_string_lossy().into_owned(),
        );
        let mut trial = world.trial(0)?;
        trial.time_limit_s = a.seconds;
        let cfg = ExecutiveConfig {
            method: GuidanceMethod::projection_default(),
            samples: 50,
            seed: trial_seed(1, 0),
            ..Default::default()
        };
        let states = drive_plan_states(world.clone(), &trial, Policy::load(&a.model)?, cfg)?;
        let mut exec = Executive::new(
            Policy::load(&a.model)?,
            sim::capability_of(&world.body),
            trial.start,
            ExecutiveConfig::default(),
        )?;
        for (cycle, ps) in states.iter().enumerate().step_by(a.every) {
            let p = exec.problem(ps)?;
            let map = exec.risk_map().clone();
            let file = format!("map-{:03}.f32", problems.len());
            let bytes: Vec<u8> = map.dilated().iter().flat_map(|v| v.to_le_bytes()).collect();
            std::fs::write(a.out.join(&file), bytes)?;
            problems.push((
                ProblemFile {
                    scenario: name.clone(),
                    cycle,
                    pose: [p.pose.x, p.pose.y, p.pose.yaw],
                    gamma: p.gamma_in_force,
                    latent: p.latent,
                    map: file,
                },
                map,
            ));
        }
        eprintln!(
            "{name}: {} cycles, {} problems kept",
            states.len(),
            problems.len()
        );
    }
    let Some((_, first)) = problems.first() else {
        bail!("no planning problem was recorded");
    };
    let mut policy = Policy::load_with_threads(&a.model, 1)?;
    let np = policy.noise_predictor();
    let space = *guidance::diffusion::NoisePredictor::action_space(np);
    let meta = Meta {
        cells: first.cells(),
        resolution: first.resolution(),
        sample_spacing: first.sample_spacing(),
        corners: problems.iter().map(|(_, m)| m.corner()).collect(),
        horizon: space.horizon(),
        scale: space.scale(),
        steps: guidance::diffusion::NoisePredictor::schedule(np).steps(),
        model: std::fs::canonicalize(&a.model)
            .with_context(|| format!("model directory {}", a.model.display()))?,
        projection: GuidanceMethod::projection_default(),
    };
    std::fs::write(a.out.join("meta.json"), serde_json::to_vec_pretty(&meta)?)?;
    let files: Vec<&ProblemFile> = problems.iter().map(|(f, _)| f).collect();
    std::fs::write(a.out.join("problems.json"), serde_json::to_vec(&files)?)?;

    // What the reference must reproduce before its times mean anything: Rust's exact
    // c_risk of random trajectories on every problem, and Rust's noise prediction of a
    // few samples on the first (`reference_sampler.py --check`).
    let mut check = Check::default();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for (p, map) in &problems {
        let pose = vehicle::Pose2::new(p.pose[0], p.pose[1], p.pose[2]);
        let c = TrajectoryRisk::new(map, pose, p.gamma);
        let us: Vec<Vec<f32>> = (0..20)
            .map(|_| {
                (0..space.dim())
                    .map(|_| {
                        rand_distr::Distribution::<f32>::sample(
                            &rand_distr::StandardNormal,
                            &mut rng,
                        )
                    })
                    .collect()
            })
            .collect();
        let cs = us
            .iter()
            .map(|u| {
                let v = risk::constraint::RiskConstraint::c_risk(&c, &space.waypoints(u));
                v.is_finite().then_some(v)
            })
            .collect();
        check.u.push(us);
        check.c_risk.push(cs);
    }
    {
        let np = policy.noise_predictor();
        np.set_latent(&problems[0].0.latent)?;
        let n = 4;
        check.x = (0..n * space.dim())
            .map(|i| ((i as f32) * 0.37).sin())
            .collect();
        let mut eps = vec![0.0; check.x.len()];
        guidance::diffusion::NoisePredictor::predict_noise(np, &check.x, n, 9, &mut eps)?;
        check.eps_k9 = eps;
    }
    std::fs::write(a.out.join("check.json"), serde_json::to_vec(&check)?)?;
    let status = Command::new(&a.python)
        .arg(&a.reference)
        .arg(&a.out)
        .arg("--check")
        .status()
        .with_context(|| format!("running {}", a.python.display()))?;
    if !status.success() {
        bail!("the reference does not reproduce the Rust planner's c_risk and model ({status})");
    }

    // 2. Interleaved timing.
    let mut rust: Vec<Vec<Times>> = vec![vec![Times::default(); ns.len()]; methods.len()];
    let mut reference = rust.clone();
    for round in 0..a.rounds {
        for (mi, (name, m)) in methods.iter().enumerate() {
            for (ni, &n) in ns.iter().enumerate() {
                let t = &mut rust[mi][ni];
                for (k, (p, map)) in problems.iter().enumerate() {
                    let np = policy.noise_predictor();
                    np.set_latent(&p.latent)?;
                    let pose = vehicle::Pose2::new(p.pose[0], p.pose[1], p.pose[2]);
                    let c = TrajectoryRisk::new(map, pose, p.gamma);
                    let mut rng = ChaCha8Rng::seed_from_u64((round * 1000 + k) as u64);
                    let start = Instant::now();
                    let out = plan(np, &c, m, n, &mut rng)?;
                    let total = start.elapsed().as_secs_f64() * 1e3;
                    t.total_ms.push(total);
                    t.model_ms.push(out.stats.time.model.as_secs_f64() * 1e3);
                    t.safe_fraction
                        .push(f64::from(out.stats.safe_fraction_after));
                }
                let json = a.out.join(format!("reference-{name}-{n}-{round}.json"));
                let status = Command::new(&a.python)
                    .arg(&a.reference)
                    .arg(&a.out)
                    .args(["--method", name, "--n", &n.to_string(), "--seed"])
                    .arg(round.to_string())
                    .arg("--json")
                    .arg(&json)
                    .status()
                    .with_context(|| format!("running {}", a.python.display()))?;
                if !status.success() {
                    bail!("the reference failed ({status}) at {name}, N = {n}");
                }
                let r: Times = serde_json::from_slice(&std::fs::read(&json)?)
                    .with_context(|| format!("reading {}", json.display()))?;
                let rt = &mut reference[mi][ni];
                rt.total_ms.extend(r.total_ms);
                rt.model_ms.extend(r.model_ms);
                rt.safe_fraction.extend(r.safe_fraction);
                eprintln!("round {round}: {name} N = {n} done");
            }
        }
    }

    // 3. The table.
    let mut md = format!(
        "Per planning call, ms, over {} problems x {} rounds (trial 0 of {}, every {}-th \
         cycle of {} s of projection driving), one thread each, K = {} steps.\n\n",
        problems.len(),
        a.rounds,
        a.scenarios
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        a.every,
        a.seconds,
        meta.steps
    );
    md.push_str(
        "| method | N | Rust p50 / p99 | Rust model p50 | Rust outside the model (p50 of per-call share) | reference p50 / p99 | reference model p50 | Rust / reference (p50) | safe after, Rust / reference |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for (mi, (name, _)) in methods.iter().enumerate() {
        for (ni, &n) in ns.iter().enumerate() {
            let (r, p) = (&rust[mi][ni], &reference[mi][ni]);
            let share: Vec<f64> = r
                .total_ms
                .iter()
                .zip(&r.model_ms)
                .map(|(t, m)| 100.0 * (t - m) / t.max(1e-9))
                .collect();
            md.push_str(&format!(
                "| {name} | {n} | {:.2} / {:.2} | {:.2} | {:.1} % | {:.2} / {:.2} | {:.2} | {:.2} | {:.3} / {:.3} |\n",
                pct(&r.total_ms, 0.5),
                pct(&r.total_ms, 0.99),
                pct(&r.model_ms, 0.5),
                pct(&share, 0.5),
                pct(&p.total_ms, 0.5),
                pct(&p.total_ms, 0.99),
                pct(&p.model_ms, 0.5),
                pct(&r.total_ms, 0.5) / pct(&p.total_ms, 0.5).max(1e-9),
                mean(&r.safe_fraction),
                mean(&p.safe_fraction),
            ));
        }
    }
    std::fs::write(a.out.join("table.md"), &md)?;
    let all = serde_json::json!({ "rust": rust, "reference": reference, "n": ns,
        "methods": methods.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>() });
    std::fs::write(a.out.join("times.json"), serde_json::to_vec(&all)?)?;
    let mut stdout = std::io::stdout();
    stdout.write_all(md.as_bytes())?;
    eprintln!("wrote {}", Path::new(&a.out).join("table.md").display());
    Ok(())
}

/// Nearest-rank percentile.
fn pct(v: &[f64], q: f64) -> f64 {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}
