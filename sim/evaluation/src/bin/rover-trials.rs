//! Drives seeded trials of a scenario in process with the rover's executive and prints
//! each outcome by the simulator's ground truth (the seed of the evaluation command).
//!
//! `cargo run --release -p evaluation --bin rover-trials -- scenarios/mars-sim.toml --method projection --trials 0..5`

use std::path::PathBuf;
use std::sync::Arc;

use autonomy::executive::ExecutiveConfig;
use clap::Parser;
use evaluation::run_trial;
use guidance::GuidanceMethod;
use policy::Policy;
use sim::World;

#[derive(Parser, Debug)]
struct Args {
    scenario: PathBuf,
    /// none | classifier | filter | projection
    #[arg(long, default_value = "projection")]
    method: String,
    #[arg(long, default_value_t = 1.0)]
    eta: f32,
    #[arg(long, default_value_t = 0.5)]
    gamma: f32,
    #[arg(long, default_value_t = 50)]
    samples: usize,
    /// First and one-past-last trial index, e.g. 0..5.
    #[arg(long, default_value = "0..3")]
    trials: String,
    /// Model directory.
    #[arg(long, default_value = "rover/models/v3-base-s0")]
    model: PathBuf,
}

fn main() {
    transport::logging::init("warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("rover-trials: error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let method = match a.method.as_str() {
        "none" | "vanilla" => GuidanceMethod::None,
        "filter" => GuidanceMethod::Filter,
        "classifier" => GuidanceMethod::Classifier { eta: a.eta },
        "projection" => GuidanceMethod::projection_default(),
        m => anyhow::bail!("--method must be none, classifier, filter or projection, got '{m}'"),
    };
    let (lo, hi) = a
        .trials
        .split_once("..")
        .and_then(|(l, h)| Some((l.parse::<u32>().ok()?, h.parse::<u32>().ok()?)))
        .ok_or_else(|| anyhow::anyhow!("--trials needs FIRST..END, got '{}'", a.trials))?;
    let world = Arc::new(World::load(&a.scenario)?);
    for i in lo..hi {
        let trial = world.trial(i)?;
        let policy = Policy::load(&a.model)?;
        let cfg = ExecutiveConfig {
            method,
            gamma: a.gamma,
            samples: a.samples,
            seed: u64::from(i) + 1,
            ..Default::default()
        };
        let t0 = std::time::Instant::now();
        let o = run_trial(world.clone(), &trial, policy, cfg)?;
        println!(
            "trial {i}: GS {} SF {} declared {} t {:.1} s path {:.1} m final distance {:.2} m cycles {} ({:.1} s wall) {}",
            o.goal_success,
            o.safety_failure.is_some(),
            o.declared_arrival,
            o.time_s,
            o.path_m,
            o.final_distance_to_goal_m,
            o.cycles,
            t0.elapsed().as_secs_f64(),
            o.safety_failure.unwrap_or_default()
        );
    }
    Ok(())
}
