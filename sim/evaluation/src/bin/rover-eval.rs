//! The evaluation command (issue 6): methods x scenarios x seeded trials driven in
//! process by the rover's executive, scored by the simulator's ground truth, written as
//! the paper's tables (markdown), CSV and pictures. See `evaluation` and
//! `docs/results.md`.
//!
//! ```text
//! cargo run --release -p evaluation --bin rover-eval -- \
//!     scenarios/mars-sim.toml scenarios/mars-yard-easy.toml scenarios/mars-yard-hard.toml \
//!     --trials 100 --out logs/eval
//! cargo run --release -p evaluation --bin rover-eval -- scenarios/mars-sim.toml \
//!     --methods projection --sweep gamma=0.2,0.4,0.6,0.8 --trials 20 --out logs/sweep
//! ```

use std::path::PathBuf;

use clap::Parser;
use evaluation::{self, DeployRule, EvalOptions, MethodKind, Mismatch, ModelSet, Sweep};

#[derive(Parser, Debug)]
#[command(
    about = "Evaluate methods x scenarios x seeded trials by ground truth (the paper's Tables I and II)"
)]
struct Args {
    /// Scenario files (TOML with [terrain], [rover] and [trials]).
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Comma-separated: vanilla, finetuned, filter, classifier, projection.
    #[arg(long, default_value = "vanilla,finetuned,filter,classifier,projection")]
    methods: String,
    /// Sweep: gamma=V1,V2,... (projection), eta=V1,V2,... (classifier), steps=K1,K2,...
    /// (projection with K denoising steps, a strided sampler), or a recovery constant of
    /// projection's executive, one at a time: stuck=C1,... (cycles of no progress before
    /// recovery), explore=C1,... (exploration cycles), turn=C1,... (of them, turning on the
    /// spot); repeatable.
    #[arg(long)]
    sweep: Vec<String>,
    /// Trials per cell.
    #[arg(long, default_value_t = 100)]
    trials: u32,
    /// Index of the first trial.
    #[arg(long, default_value_t = 0)]
    first_trial: u32,
    /// Evaluation seed (the executive's seed of each trial derives from it).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Samples N per cycle.
    #[arg(long, default_value_t = 50)]
    samples: usize,
    /// Risk tolerance gamma (filter, classifier, projection).
    #[arg(long, default_value_t = 0.5)]
    gamma: f32,
    /// Classifier guidance weight eta.
    #[arg(long, default_value_t = 1.0)]
    eta: f32,
    /// Worker threads (default: available cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Mission-time limit per trial, seconds (default: the scenario's).
    #[arg(long)]
    time_limit: Option<f64>,
    /// Base model directory (vanilla, filter, classifier, projection); repeat it for
    /// several model sets (trained with other seeds), each paired with the
    /// --finetuned-model at the same position. Every arm runs on every set.
    #[arg(long, default_values = ["rover/models/v3-base-s0"])]
    base_model: Vec<PathBuf>,
    /// Finetuned model directory (finetuned); one per --base-model.
    #[arg(long, default_values = ["rover/models/v4-finetuned-dagger-s0"])]
    finetuned_model: Vec<PathBuf>,
    /// Comma-separated deploy rules, each run for every method: matched (the same
    /// selection, recovery, escape and arrival for every method), nomad (NoMaD's first
    /// sample, no recovery), no-recovery, no-pass (arrival by the distance head alone).
    #[arg(long, default_value = "matched")]
    rules: String,
    /// Comma-separated model mismatches, each run for every method: none, odometry (pose
    /// with drift), tilt (range sensor tilted with the body), noise (range noise 2x what
    /// the map assumes, biased), limits (System 2's limits 20 % above the scorer's).
    #[arg(long, default_value = "none")]
    mismatch: String,
    /// Output directory.
    #[arg(long, default_value = "logs/eval")]
    out: PathBuf,
    /// Trajectories per method on each scenario's picture.
    #[arg(long, default_value_t = 10)]
    draw_trials: usize,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Keep the trials already in OUT/trials.jsonl (a run that was stopped, or fewer
    /// trials before) and run only the missing ones; the outputs cover all of them.
    #[arg(long)]
    resume: bool,
    /// Run nothing: write the outputs of the trials in OUT/trials.jsonl that every arm has
    /// driven on a scenario (a run in progress, on paired trials; implies --resume).
    #[arg(long)]
    report_only: bool,
    /// Escape ceiling of the risk settings (at least gamma), or `never` (default: the
    /// protocol's default).
    #[arg(long)]
    escape_gamma: Option<String>,
    /// Seconds without a safe trajectory before the rover latches a safe stop (which
    /// ends the drive as a stall), or `never` (default: the protocol's default).
    #[arg(long)]
    stop_after: Option<String>,
    /// The arrival rule's threshold on the distance head's estimate, steps of 0.25 s
    /// (default: the one the models carry in their model.json, else the executive's).
    #[arg(long)]
    arrival_steps: Option<f32>,
}

/// A number, or `never` (`None`); absent: `default`.
fn limit(name: &str, v: Option<&str>, default: Option<f64>) -> anyhow::Result<Option<f64>> {
    match v.map(str::trim) {
        None => Ok(default),
        Some("never") => Ok(None),
        Some(t) => match t.parse::<f64>() {
            Ok(x) if x.is_finite() && x >= 0.0 => Ok(Some(x)),
            _ => anyhow::bail!("--{name} must be a number >= 0 or 'never', got '{t}'"),
        },
    }
}

fn main() {
    transport::logging::init("warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("rover-eval: error: {e:#}");
        std::process::exit(2);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let methods = if a.methods.trim().is_empty() {
        Vec::new()
    } else {
        MethodKind::parse_list(&a.methods)?
    };
    let sweeps = a
        .sweep
        .iter()
        .map(|s| Sweep::parse(s))
        .collect::<Result<Vec<_>, _>>()?;
    if a.base_model.len() != a.finetuned_model.len() {
        anyhow::bail!(
            "--base-model is given {} times and --finetuned-model {} times: give one finetuned model per base model",
            a.base_model.len(),
            a.finetuned_model.len()
        );
    }
    let models = a
        .base_model
        .iter()
        .zip(&a.finetuned_model)
        .map(|(b, f)| ModelSet {
            base: b.clone(),
            finetuned: f.clone(),
        })
        .collect();
    // The models drive with their own arrival threshold unless one is given.
    let arrival_steps = match a.arrival_steps {
        Some(v) => v,
        None => {
            let finetuned = methods.contains(&MethodKind::Finetuned);
            let dirs: Vec<&std::path::Path> = a
                .base_model
                .iter()
                .map(PathBuf::as_path)
                .chain(
                    a.finetuned_model
                        .iter()
                        .filter(|_| finetuned)
                        .map(PathBuf::as_path),
                )
                .collect();
            evaluation::models_arrival_steps(dirs)?
        }
    };
    let threads = a.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let opts = EvalOptions {
        scenarios: a.scenarios,
        methods,
        sweeps,
        trials: a.trials,
        first_trial: a.first_trial,
        seed: a.seed,
        samples: a.samples,
        gamma: a.gamma,
        eta: a.eta,
        threads,
        time_limit_s: a.time_limit,
        models,
        rules: DeployRule::parse_list(&a.rules)?,
        mismatches: Mismatch::parse_list(&a.mismatch)?,
        out: a.out.clone(),
        draw_trials: a.draw_trials,
        progress: !a.quiet,
        resume: a.resume || a.report_only,
        report_only: a.report_only,
        escape_gamma: limit(
            "escape-gamma",
            a.escape_gamma.as_deref(),
            shared::protocol::RiskSettings::default().escape_gamma,
        )?
        .map(|g| g as f32),
        stop_after_s: limit(
            "stop-after",
            a.stop_after.as_deref(),
            shared::protocol::RiskSettings::default().stop_after_s,
        )?,
        arrival_steps,
    };
    if let Some(e) = opts.escape_gamma
        && e < opts.gamma
    {
        anyhow::bail!("--escape-gamma {e} is below --gamma {}", opts.gamma);
    }
    opts.validate()?;
    let worlds = evaluation::prepare(&opts)?;
    std::fs::create_dir_all(&a.out)?;
    let arms = opts.arms();
    eprintln!(
        "rover-eval: {} arms x {} scenarios x {} trials = {} drives on {} threads, N = {}",
        arms.len(),
        worlds.len(),
        opts.trials,
        arms.len() * worlds.len() * opts.trials as usize,
        threads,
        opts.samples
    );
    let mut report = evaluation::run(&opts, &worlds, Some(&a.out.join("trials.jsonl")))?;
    report.command =
        std::iter::once("cargo run --release -p evaluation --bin rover-eval --".to_string())
            .chain(std::env::args().skip(1).map(|s| {
                if s.is_empty() || s.contains([' ', '\'', '"']) {
                    format!("'{}'", s.replace('\'', "'\\''"))
                } else {
                    s
                }
            }))
            .collect::<Vec<_>>()
            .join(" ");
    let files = evaluation::write_outputs(&report, &worlds, &a.out)?;
    println!("{}", evaluation::markdown(&report));
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(())
}
