//! The rover process. See `rover --help`.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use clap::Parser;
use rover::process::{DEFAULT_BUDGET_FRACTION, Onboard, RoverConfig, run};
use shared::clock::MissionClock;
use transport::Endpoints;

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
    /// The rover's key file (`rover.keys`: `command`, shared with the ground end to end,
    /// and `hop`, shared with the link).
    #[arg(long)]
    key_file: PathBuf,
    /// Directory of the command journal (created if missing).
    #[arg(long)]
    state_dir: PathBuf,
    /// Mission name (key expressions rgd/<mission>/<rover>/...).
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_MISSION)]
    mission: String,
    /// This rover's name in the mission (several rovers may share one link).
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_ROVER)]
    rover: String,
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
    /// System 1 model directory (default: rover/models/v3-base-s0 next to the sources or the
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
    /// Period of the planner-state downlink while driving (for the ground's prediction),
    /// mission seconds; without it, only on request (a `prediction_state` command). Bulk
    /// data: sent within the downlink budget's bulk share.
    #[arg(long)]
    prediction_period_s: Option<f64>,
    /// Seed of the rover's sampling (and of the simulated vehicle's sensor noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Flight recorder: record every K-th control cycle into STATE_DIR/rover-flight.mcap
    /// (an earlier recording there is kept as rover-flight-N.mcap); 0: no recording.
    #[arg(long, default_value_t = autonomy::recorder::DEFAULT_DECIMATION)]
    flight_decimation: u32,
    /// Flight recorder size bound, bytes: recording stops (with a warning) before the
    /// file would pass it.
    #[arg(long, default_value_t = autonomy::recorder::DEFAULT_MAX_BYTES)]
    flight_max_bytes: u64,
    /// Lock-step: mission time advances only with the rehearsal's ticks (passed on by
    /// the link); no wall-clock pacing; message ids from a generator seeded by --seed.
    #[arg(long)]
    lockstep: bool,
    /// Deadline of a control cycle's computation, wall milliseconds: a cycle that takes
    /// longer executes nothing new (the rover stands; counted in health, an `overrun`
    /// event). 0: none. Not applied in lock-step, whose decisions must not depend on the
    /// machine's speed.
    #[arg(long, default_value_t = autonomy::executive::DEFAULT_DEADLINE_MS)]
    deadline_ms: f32,
    /// Downlink budget, bits per mission second: bulk data goes first, then telemetry is
    /// thinned, so that what the rover generates fits what the link carries (events and
    /// command answers always go). Default: half the mean downlink rate of the contact
    /// plan of the scenario's `[link]` profile; none without one. 0: no budget.
    #[arg(long)]
    downlink_budget_bps: Option<f64>,
    /// The link profile the default downlink budget is computed from, instead of the
    /// scenario's (a fleet rehearsal's relay).
    #[arg(long)]
    link_profile: Option<PathBuf>,
    /// This rover's share of the link is 1/N of its rate (N rovers share one relay):
    /// the default downlink budget is divided by N.
    #[arg(long, default_value_t = 1)]
    link_share: u32,
}

/// `rover replay`: re-runs the autonomy on a flight recording.
#[derive(Parser, Debug)]
#[command(name = "rover replay")]
struct ReplayArgs {
    /// Compare every recorded decision with the re-run's; exit 1 at the first that
    /// differs, naming its cycle.
    #[arg(long)]
    verify: bool,
    /// The flight recording (rover-flight.mcap).
    file: PathBuf,
    /// System 1 model directory (default: the one the recording names).
    #[arg(long)]
    model: Option<PathBuf>,
}

fn main() {
    transport::logging::init("info,zenoh=warn");
    if std::env::args().nth(1).as_deref() == Some("replay") {
        let args = ReplayArgs::parse_from(std::env::args().skip(1));
        std::process::exit(replay_main(args));
    }
    let args = Args::parse();
    if let Err(e) = real_main(args) {
        eprintln!("rover: error: {e:#}");
        std::process::exit(1);
    }
}

fn replay_main(a: ReplayArgs) -> i32 {
    if !a.verify {
        eprintln!("rover replay: say --verify (the only replay there is)");
        return 2;
    }
    match rover::replay::verify_file(&a.file, a.model) {
        Ok(s) => match s.first_difference {
            None => {
                println!(
                    "{}: {} recorded cycles re-run, every decision identical",
                    a.file.display(),
                    s.records
                );
                0
            }
            Some((cycle, what)) => {
                println!(
                    "{}: cycle {cycle} differs ({what}); {} recorded cycles",
                    a.file.display(),
                    s.records
                );
                1
            }
        },
        Err(e) => {
            eprintln!("rover replay: error: {e:#}");
            2
        }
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
    if a.scenario.is_some() && (a.cycle_hz - 4.0).abs() > 1e-9 {
        anyhow::bail!(
            "--cycle-hz must be 4 with --scenario (the executive plans at 4 Hz), got {}",
            a.cycle_hz
        );
    }
    let onboard = match &a.scenario {
        Some(s) => Some(onboard(&a, s, start_pose)?),
        None => None,
    };
    if !(1..=16).contains(&a.link_share) {
        anyhow::bail!("--link-share must be 1 to 16 rovers, got {}", a.link_share);
    }
    let downlink_budget_bps = match (a.downlink_budget_bps, &a.link_profile, &a.scenario) {
        (Some(b), _, _) if !(b.is_finite() && b >= 0.0) => {
            anyhow::bail!("--downlink-budget-bps must be finite and >= 0, got {b}")
        }
        (Some(b), _, _) => (b > 0.0).then_some(b),
        (None, Some(p), _) => {
            let profile = shared::scenario::LinkProfile::load(p)?;
            profile_budget(&profile, &format!("--link-profile {}", p.display()))?
        }
        (None, None, Some(path)) => scenario_budget(path)?,
        (None, None, None) => None,
    }
    .map(|b| b / f64::from(a.link_share));
    if a.lockstep {
        shared::clock::lockstep::set(a.mission_start);
        shared::protocol::MessageId::seed_all(shared::protocol::mix_seed(
            a.seed,
            shared::protocol::SEED_ROVER,
        ));
    }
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
            rover: a.rover,
            clock,
            cycle_hz: a.cycle_hz,
            heartbeat_s: a.heartbeat_s,
            start_pose: start_pose.unwrap_or([0.0, 0.0, 0.0]),
            telemetry_period_s: a.telemetry_period_s,
            bulk_period_s: a.bulk_period_s,
            downlink_budget_bps,
            lockstep: a.lockstep,
        },
        onboard,
        stop,
    )
}

/// The autonomy and the simulated vehicle of `scenario`.
#[cfg(feature = "sim")]
fn onboard(
    a: &Args,
    scenario: &std::path::Path,
    start: Option<[f64; 3]>,
) -> anyhow::Result<Onboard> {
    use autonomy::executive::{Executive, ExecutiveConfig};
    use autonomy::recorder::{FLIGHT_FILE, FlightHeader, FlightRecorder, model_digest};
    use autonomy::{Autonomy, AutonomyConfig};
    use vehicle::Sensors;
    let t0 = std::time::Instant::now();
    std::fs::create_dir_all(&a.state_dir)
        .with_context(|| format!("creating {}", a.state_dir.display()))?;
    let model = match &a.model {
        Some(m) => m.clone(),
        None => policy::default_model_dir()?,
    };
    let mut rover = rover::simulated::SimulatedRover::new(
        scenario,
        start,
        a.seed,
        Some(a.state_dir.join("sim-pose.json")),
    )?;
    let pose = rover.pose_estimate()?;
    let capability = rover.vehicle.capability();
    if !(a.deadline_ms.is_finite() && a.deadline_ms >= 0.0) {
        anyhow::bail!(
            "--deadline-ms must be a finite number of milliseconds >= 0, got {}",
            a.deadline_ms
        );
    }
    let config = ExecutiveConfig {
        seed: a.seed,
        deadline_ms: (a.deadline_ms > 0.0 && !a.lockstep).then_some(a.deadline_ms),
        ..ExecutiveConfig::default()
    };
    if let Some(p) = a.prediction_period_s
        && !(p.is_finite() && p >= shared::protocol::MIN_PREDICTION_PERIOD_S)
    {
        anyhow::bail!(
            "--prediction-period-s must be a number of mission seconds >= {}, got {p}",
            shared::protocol::MIN_PREDICTION_PERIOD_S
        );
    }
    let policy = autonomy::mission::load_policy(&model)?;
    // A distance head with its own label carries its own arrival threshold.
    let own_threshold = policy.meta().arrival_steps;
    let mut config = config;
    if let Some(v) = own_threshold {
        config.arrival_steps = v;
    }
    let arrival_steps = config.arrival_steps;
    let mut exec = Executive::new(policy, capability, pose.pose, config.clone())?;
    // ONNX Runtime's first-run work at start-up, not in the first planning cycle.
    exec.warm_up()?;
    let mut au = Autonomy::new(
        AutonomyConfig {
            downlinked_samples: a.downlinked_samples,
            prediction_period_s: a.prediction_period_s,
            model_digest: model_digest(&model),
        },
        exec,
        pose,
    );
    if a.flight_decimation > 0 {
        let path = a.state_dir.join(FLIGHT_FILE);
        keep_earlier_recording(&path)?;
        let header = FlightHeader {
            config,
            capability,
            start: pose.pose,
            model_digest: model_digest(&model),
            model: std::fs::canonicalize(&model).unwrap_or(model.clone()),
            decimation: a.flight_decimation,
        };
        au = au.with_recorder(FlightRecorder::create(&path, &header, a.flight_max_bytes)?);
    }
    let p = pose.pose;
    tracing::info!(
        "autonomy ready in {:.1} s: world {}, model {} (arrival at {} steps, {}), start ({:.2}, {:.2}, {:.2})",
        t0.elapsed().as_secs_f64(),
        scenario.display(),
        model.display(),
        arrival_steps,
        if own_threshold.is_some() {
            "the model's own"
        } else {
            "the executive's default"
        },
        p.x,
        p.y,
        p.yaw
    );
    Ok(Onboard {
        autonomy: au,
        vehicle: Box::new(rover),
    })
}

#[cfg(not(feature = "sim"))]
fn onboard(_: &Args, _: &std::path::Path, _: Option<[f64; 3]>) -> anyhow::Result<Onboard> {
    anyhow::bail!(
        "--scenario needs the simulated vehicle: this rover was built without the `sim` feature"
    )
}

/// Renames an existing flight recording at `path` to the first free `NAME-N.mcap`.
#[cfg(feature = "sim")]
fn keep_earlier_recording(path: &std::path::Path) -> anyhow::Result<()> {
    if !path.exists() {
        return Ok(());
    }
    for n in 1..10_000 {
        let to = path.with_file_name(format!("rover-flight-{n}.mcap"));
        if !to.exists() {
            std::fs::rename(path, &to)
                .with_context(|| format!("keeping {} as {}", path.display(), to.display()))?;
            return Ok(());
        }
    }
    anyhow::bail!("{}: too many earlier flight recordings", path.display())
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
    profile_budget(&profile, &format!("--scenario {}", path.display()))
}

/// [`DEFAULT_BUDGET_FRACTION`] of a link profile's mean downlink rate.
fn profile_budget(
    profile: &shared::scenario::LinkProfile,
    what: &str,
) -> anyhow::Result<Option<f64>> {
    let plan = profile
        .downlink
        .plan()
        .map_err(|e| anyhow::anyhow!("{what}: downlink: {e}"))?;
    Ok(plan.mean_rate_bps().map(|r| DEFAULT_BUDGET_FRACTION * r))
}
