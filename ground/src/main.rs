//! The ground station. See `ground --help`.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use ground::rehearse::{RehearseOptions, run};

/// Ground segment of the risk-guided diffusion rover.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    command: Sub,
}

#[derive(Subcommand, Debug)]
enum Sub {
    /// Run a whole mission on loopback: link, rover and the scripted ground timeline.
    Rehearse {
        /// Scenario file (scenarios/*.toml).
        scenario: PathBuf,
        /// Run directory (default logs/<scenario>-<unix time>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Mission seconds per wall second (overrides the scenario's [clock]).
        #[arg(long)]
        time_scale: Option<f64>,
        /// Run to the scenario's duration even when every command settled earlier.
        #[arg(long)]
        full_duration: bool,
    },
}

fn main() {
    rover::logging::init("warn");
    let args = Args::parse();
    let result = match args.command {
        Sub::Rehearse {
            scenario,
            out,
            time_scale,
            full_duration,
        } => run(&RehearseOptions {
            scenario,
            out,
            time_scale,
            full_duration,
        })
        .map(|(r, _)| {
            if r.summary.unsettled > 0 {
                eprintln!(
                    "ground: {} command(s) did not settle; see the report",
                    r.summary.unsettled
                );
            }
        }),
    };
    if let Err(e) = result {
        eprintln!("ground: error: {e:#}");
        std::process::exit(1);
    }
}
