//! Generates expert drives for System 1 training.
//!
//! ```text
//! cargo run --release -p expert --bin gen-drives -- \
//!     --scenario scenarios/train-rocks.toml --scenario scenarios/train-rough.toml \
//!     --drives 400 --seed 1 --out data/drives
//! ```
//!
//! Drive `i` runs in scenario `i mod S` (S scenarios, in the order given) with the
//! random stream `(seed, first_index + i)`; drives run in parallel (rayon) and the result
//! does not depend on the thread count. Format: `expert::dataset` and
//! `rover/training/README.md`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Parser;
use rayon::prelude::*;

use expert::dataset::{Index, write_drive};
use expert::{ExpertConfig, run_drive_to};

#[derive(Parser, Debug)]
#[command(about = "Expert drives (camera frames, poses, waypoint labels) for System 1 training")]
struct Args {
    /// Scenario files to drive in (repeat the flag).
    #[arg(long = "scenario", required = true)]
    scenarios: Vec<PathBuf>,
    /// Number of drives in all.
    #[arg(long, default_value_t = 100)]
    drives: u64,
    /// Data seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Index of the first drive (to extend a data set with new drives).
    #[arg(long, default_value_t = 0)]
    first_index: u64,
    /// End each drive only when the goal is within this many metres (at most the
    /// world's goal tolerance; default: the tolerance). Drives that go on to the flag
    /// label a distance head that counts to the goal itself
    /// (`rover/training/dist_head.py`).
    #[arg(long)]
    end_within: Option<f64>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

fn main() -> Result<()> {
    let args = Args::parse();
    if args.drives == 0 {
        bail!("--drives must be at least 1");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (worlds, names): (Vec<_>, Vec<_>) =
        expert::load_drive_worlds(&args.scenarios, &ExpertConfig::default())?
            .into_iter()
            .map(|(w, e, n)| ((w, e), n))
            .unzip();
    let started = std::time::Instant::now();
    let results: Vec<Result<Option<expert::dataset::DriveEntry>>> = (0..args.drives)
        .into_par_iter()
        .map(|i| {
            let k = (i % worlds.len() as u64) as usize;
            let (w, expert) = &worlds[k];
            let index = args.first_index + i;
            let Some(drive) = run_drive_to(w, expert, args.seed, index, args.end_within)
                .with_context(|| format!("drive {index} in {}", names[k]))?
            else {
                return Ok(None);
            };
            let e = write_drive(&args.out, index, &names[k], &drive)?;
            Ok(Some(e))
        })
        .collect();
    let entries = results.into_iter().collect::<Result<Vec<_>>>()?;
    let (mut index, no_path) = Index::of_drives(args.seed, names, entries);
    index.end_within_m = args.end_within;
    index.write(&args.out)?;
    let written: Vec<_> = index.drives.iter().filter(|d| d.written).collect();
    let frames: usize = written.iter().map(|d| d.frames).sum();
    println!(
        "{} drives: {} written ({frames} frames), {} failed or timed out, {no_path} without a path; {:.1} s",
        args.drives,
        written.len(),
        index.drives.len() - written.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
