//! Learner drives for finetuning System 1: the model drives unguided (the evaluation's
//! vanilla arm), the expert labels every state it visits (`evaluation::dagger`). Writes
//! the `gen-drives` format (`expert::dataset`), so `train.py` reads it like any other
//! data directory.
//!
//! ```text
//! cargo run --release -p evaluation --bin rover-dagger -- \
//!     --scenario scenarios/finetune/ft-carter-1.toml --model rover/models/v3-base-s0 \
//!     --drives 200 --seed 3 --out /work/data/dagger-s0
//! ```
//!
//! Drive `i` runs in scenario `i mod S` with the random stream `(seed, first_index + i)`
//! (the start and goal of `gen-drives`' drive of the same index); drives run in parallel
//! (rayon, one model per drive) and the result does not depend on the thread count.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Parser;
use rayon::prelude::*;

use evaluation::dagger::{DaggerOptions, learner_drive};
use expert::ExpertConfig;
use expert::dataset::{DriveEntry, Index, write_learner_drive};
use policy::Policy;

#[derive(Parser, Debug)]
#[command(about = "System 1 drives, labelled by the expert (DAgger), for finetuning")]
struct Args {
    /// Scenario files to drive in (repeat the flag); never a test world.
    #[arg(long = "scenario", required = true)]
    scenarios: Vec<PathBuf>,
    /// The model that drives.
    #[arg(long)]
    model: PathBuf,
    /// Number of drives in all.
    #[arg(long, default_value_t = 100)]
    drives: u64,
    /// Data seed (starts, goals, the expert's paths and the sampler's seeds).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Index of the first drive.
    #[arg(long, default_value_t = 0)]
    first_index: u64,
    /// Samples N per cycle.
    #[arg(long, default_value_t = 50)]
    samples: usize,
    /// Worker threads (default: available cores).
    #[arg(long)]
    threads: Option<usize>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

fn main() {
    transport::logging::init("warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("rover-dagger: error: {e:#}");
        std::process::exit(2);
    }
}

fn real_main(args: Args) -> Result<()> {
    if args.drives == 0 {
        bail!("--drives must be at least 1");
    }
    if args.samples == 0 || args.samples > guidance::MAX_SAMPLES {
        bail!(
            "--samples must be in 1..={}, got {}",
            guidance::MAX_SAMPLES,
            args.samples
        );
    }
    Policy::load(&args.model).with_context(|| format!("model {}", args.model.display()))?;
    let mut worlds = Vec::new();
    let mut names = Vec::new();
    for (w, expert, name) in expert::load_drive_worlds(&args.scenarios, &ExpertConfig::default())? {
        // Re-planning from where the rover stands takes the shortest way (no via-point).
        let relabel = expert.without_via();
        worlds.push((w, expert, relabel));
        names.push(name);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let opts = DaggerOptions::vanilla(args.samples, args.seed);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    let started = std::time::Instant::now();
    let results: Vec<Result<Option<DriveEntry>>> = pool.install(|| {
        (0..args.drives)
            .collect::<Vec<u64>>()
            .into_par_iter()
            .with_max_len(1)
            .map(|i| {
                let k = (i % worlds.len() as u64) as usize;
                let (w, expert, relabel) = &worlds[k];
                let index = args.first_index + i;
                let policy = Policy::load(&args.model)
                    .with_context(|| format!("model {}", args.model.display()))?;
                let Some(drive) =
                    learner_drive(w, expert, relabel, policy, args.seed, index, &opts)
                        .with_context(|| format!("drive {index} in {}", names[k]))?
                else {
                    return Ok(None);
                };
                Ok(Some(write_learner_drive(
                    &args.out, index, &names[k], &drive,
                )?))
            })
            .collect()
    });
    let entries = results.into_iter().collect::<Result<Vec<_>>>()?;
    let (index, no_path) = Index::of_drives(args.seed, names, entries);
    index.write(&args.out)?;
    let frames: usize = index
        .drives
        .iter()
        .filter(|d| d.written)
        .map(|d| d.frames)
        .sum();
    let reached = index.drives.iter().filter(|d| d.reached).count();
    let failed = index.drives.iter().filter(|d| d.failure.is_some()).count();
    println!(
        "{} drives: {} written ({frames} frames), {reached} reached the goal, {failed} failed, {no_path} without a path; {:.1} s",
        args.drives,
        index.drives.iter().filter(|d| d.written).count(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
