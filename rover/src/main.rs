//! The rover process. See `rover --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::Parser;
use rover::autonomy::AutonomyConfig;
use rover::net::Endpoints;
use rover::process::{DEFAULT_BUDGET_FRACTION, RoverConfig, run};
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
    /// Start pose x,y,yaw (default: the scenario's `[rover] start`, else 0,0,0).
    #[arg(long, value_delimiter = ',')]
    start_pose: Option<Vec<f64>>,
    /// Scenario whose world the simulated rover drives in; without it the rover only
    /// handles commands and sends heartbeats.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// System 1 model directory (default: rover/models/base next to the sources or the
    /// executable, or $RGD_MODEL_DIR).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Telemetry period while driving, mission seconds.
    #[arg(long, default_value_t = 1.0)]
    telemetry_period_s: f64,
    /// Camera frame and risk map period while driving, mission seconds.
    #[arg(long, default_value_t = 10.0)]
    bulk_period_s: f64,
    /// Sampled trajectories per telemetry message (of the N planned).
    #[arg(long, default_value_t = 8)]
    downlinked_samples: usize,
    /// Seed of the rover's sensor noise and sampling.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Downlink budget, bits per mission second: bulk data goes first, then telemetry is
    /// thinned, so that what the rover generates fits what the link carries (events and
    /// command answers always go). Default: half the mean downlink rate of the contact
    /// plan of the scenario's `[link]` profile; none without one. 0: no budget.
    #[arg(long)]
    downlink_budget_bps: Option<f64>,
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
    for (name, v) in [
        ("--telemetry-period-s", a.telemetry_period_s),
        ("--bulk-period-s", a.bulk_period_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            anyhow::bail!("{name} must be > 0, got {v}");
        }
    }
    let start_pose: Option<[f64; 3]> =
        match &a.start_pose {
            Some(p) => Some(p.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!("--start-pose needs x,y,yaw, got {} numbers", p.len())
            })?),
            None => None,
        };
    let autonomy = match &a.scenario {
        Some(s) => {
            if (a.cycle_hz - 4.0).abs() > 1e-9 {
                anyhow::bail!(
                    "--cycle-hz must be 4 with --scenario (the executive plans at 4 Hz), got {}",
                    a.cycle_hz
                );
            }
            let model = match &a.model {
                Some(m) => m.clone(),
                None => rover::policy::default_model_dir()?,
            };
            let mut cfg = AutonomyConfig::new(s.clone(), model);
            cfg.start = start_pose;
            cfg.downlinked_samples = a.downlinked_samples;
            cfg.seed = a.seed;
            Some(cfg)
        }
        None => None,
    };
    let downlink_budget_bps = match (a.downlink_budget_bps, &a.scenario) {
        (Some(b), _) if !(b.is_finite() && b >= 0.0) => {
            anyhow::bail!("--downlink-budget-bps must be finite and >= 0, got {b}")
        }
        (Some(b), _) => (b > 0.0).then_some(b),
        (None, Some(path)) => scenario_budget(path)?,
        (None, None) => None,
    };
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
            start_pose: start_pose.unwrap_or([0.0, 0.0, 0.0]),
            autonomy,
            telemetry_period_s: a.telemetry_period_s,
            bulk_period_s: a.bulk_period_s,
            downlink_budget_bps,
        },
        stop,
    )
}

/// The default downlink budget of a scenario: [`DEFAULT_BUDGET_FRACTION`] of its
/// downlink's mean rate, when it names a link profile.
fn scenario_budget(path: &std::path::Path) -> anyhow::Result<Option<f64>> {
    let loaded = shared::scenario::Scenario::load(path)?;
    if loaded.scenario.link.is_none() {
        return Ok(None);
    }
    let profile = loaded
        .link_profile()
        .with_context(|| format!("--scenario {}: its [link] profile", path.display()))?;
    let plan = profile
        .downlink
        .plan()
        .map_err(|e| anyhow::anyhow!("--scenario {}: downlink: {e}", path.display()))?;
    Ok(plan.mean_rate_bps().map(|r| DEFAULT_BUDGET_FRACTION * r))
}
