//! The rover process. See `rover --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use clap::Parser;
use rover::net::Endpoints;
use rover::process::{RoverConfig, run};
use shared::clock::MissionClock;

/// Rover autonomy process: receives commands over Zenoh (through the link), checks and
/// journals them, and downlinks acknowledgements, events and telemetry.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Zenoh endpoint to connect to (the link's rover side), e.g. tcp/127.0.0.1:7448.
    #[arg(long)]
    connect: Vec<String>,
    /// Zenoh endpoint to listen on.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh configuration file (JSON5) for distributed use.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Mission key file (64 hex digits).
    #[arg(long)]
    key_file: PathBuf,
    /// Directory of the command journal (created if missing).
    #[arg(long)]
    state_dir: PathBuf,
    /// Mission name (key expressions rgd/<mission>/...).
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_MISSION)]
    mission: String,
    /// Mission clock epoch, Unix milliseconds (default: now).
    #[arg(long)]
    clock_epoch_ms: Option<i64>,
    /// Mission time at the epoch, seconds.
    #[arg(long, default_value_t = 0.0)]
    mission_start: f64,
    /// Mission seconds per wall second.
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Control cycle rate, Hz of mission time.
    #[arg(long, default_value_t = 4.0)]
    cycle_hz: f64,
    /// Heartbeat telemetry period, mission seconds.
    #[arg(long, default_value_t = 10.0)]
    heartbeat_s: f64,
    /// Start pose x,y,yaw reported in telemetry.
    #[arg(long, value_delimiter = ',', default_value = "0,0,0")]
    start_pose: Vec<f64>,
}

fn main() {
    rover::logging::init("info,zenoh=warn");
    let args = Args::parse();
    if let Err(e) = real_main(args) {
        eprintln!("rover: error: {e:#}");
        std::process::exit(1);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    if !(a.cycle_hz.is_finite() && a.cycle_hz > 0.0 && a.cycle_hz <= 100.0) {
        anyhow::bail!("--cycle-hz must be in (0, 100], got {}", a.cycle_hz);
    }
    if !(a.heartbeat_s.is_finite() && a.heartbeat_s > 0.0) {
        anyhow::bail!("--heartbeat-s must be > 0, got {}", a.heartbeat_s);
    }
    let start_pose: [f64; 3] = a.start_pose.as_slice().try_into().map_err(|_| {
        anyhow::anyhow!(
            "--start-pose needs x,y,yaw, got {} numbers",
            a.start_pose.len()
        )
    })?;
    let epoch = a.clock_epoch_ms.unwrap_or_else(shared::clock::unix_ms_now);
    let clock = MissionClock::new(epoch, a.mission_start, a.time_scale)?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))?;
    run(
        RoverConfig {
            endpoints: Endpoints {
                listen: a.listen,
                connect: a.connect,
                config_file: a.zenoh_config,
            },
            key_file: a.key_file,
            state_dir: a.state_dir,
            mission: a.mission,
            clock,
            cycle_hz: a.cycle_hz,
            heartbeat_s: a.heartbeat_s,
            start_pose,
        },
        stop,
    )
}
