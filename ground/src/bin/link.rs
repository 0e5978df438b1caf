//! The deep-space link simulator process. See `link --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use ground::link_process::{LinkConfig, run};
use rover::net::Endpoints;
use shared::clock::MissionClock;
use shared::protocol::MissionKey;
use shared::scenario::LinkProfile;

/// Store-and-forward link between the ground network and the rover network: contact
/// windows, light time, loss, duplication, reordering, rate, priorities, lifetimes.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Link profile file (scenarios/links/*.toml).
    #[arg(long)]
    profile: PathBuf,
    /// Endpoint the ground side listens on, e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    ground_listen: Vec<String>,
    /// Endpoint the ground side connects to (e.g. a zenohd router on the ground network).
    #[arg(long)]
    ground_connect: Vec<String>,
    /// Zenoh configuration file of the ground side.
    #[arg(long)]
    ground_zenoh_config: Option<PathBuf>,
    /// Endpoint the rover side listens on, e.g. tcp/127.0.0.1:7448.
    #[arg(long)]
    rover_listen: Vec<String>,
    #[arg(long)]
    rover_connect: Vec<String>,
    #[arg(long)]
    rover_zenoh_config: Option<PathBuf>,
    /// Mission key file (64 hex digits), to sign the link's own reports.
    #[arg(long)]
    key_file: PathBuf,
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_MISSION)]
    mission: String,
    #[arg(long)]
    clock_epoch_ms: Option<i64>,
    #[arg(long, default_value_t = 0.0)]
    mission_start: f64,
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Status publication period, wall milliseconds.
    #[arg(long, default_value_t = 500)]
    status_period_ms: u64,
    /// Write the final link status (counters) to this JSON file on exit.
    #[arg(long)]
    status_out: Option<PathBuf>,
}

fn main() {
    rover::logging::init("info,zenoh=warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("link: error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let profile = LinkProfile::load(&a.profile)?;
    let key = MissionKey::load(&a.key_file)?;
    let clock = MissionClock::new(
        a.clock_epoch_ms.unwrap_or_else(shared::clock::unix_ms_now),
        a.mission_start,
        a.time_scale,
    )?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    run(
        LinkConfig {
            ground: Endpoints {
                listen: a.ground_listen,
                connect: a.ground_connect,
                config_file: a.ground_zenoh_config,
            },
            rover: Endpoints {
                listen: a.rover_listen,
                connect: a.rover_connect,
                config_file: a.rover_zenoh_config,
            },
            profile,
            mission: a.mission,
            key,
            clock,
            status_period: Duration::from_millis(a.status_period_ms.max(10)),
            status_out: a.status_out,
        },
        stop,
    )?;
    Ok(())
}
