//! `ground rehearse SCENARIO`: starts the link and the rover as their own processes on
//! loopback, runs the scenario's operations timeline from the ground, stops everything
//! by itself, and writes `report.json` and `report.md` into the run directory.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::Serialize;
use shared::clock::MissionClock;
use shared::protocol::{Command as Cmd, GoalImage, LinkStatus, MissionKeys, RoverMode};
use shared::scenario::{GoalSpec, LoadedScenario, OpsAction, Scenario};

use crate::station::{CommandRecord, Station};

/// Options of a rehearsal.
#[derive(Debug, Clone)]
pub struct RehearseOptions {
    pub scenario: PathBuf,
    /// Run directory; default `logs/<scenario>-<unix time>`.
    pub out: Option<PathBuf>,
    /// Override of the scenario's time scale.
    pub time_scale: Option<f64>,
    /// Stop at the scenario's duration even when everything settled earlier.
    pub full_duration: bool,
    /// Lock-step with this seed (see `ground rehearse --lockstep`); `None`: wall-paced.
    pub lockstep: Option<u64>,
}

/// Mission seconds per lock-step tick: the rover's control cycle.
pub const LOCKSTEP_TICK_S: f64 = 0.25;
/// Wall time a lock-step tick may take before the rehearsal gives up on the processes.
pub const LOCKSTEP_TICK_TIMEOUT: Duration = Duration::from_secs(120);

/// The rehearsal report (`report.json`).
#[derive(Debug, Serialize)]
pub struct Report {
    pub scenario: String,
    pub mission: String,
    pub time_scale: f64,
    /// `"lockstep"` (seeded, reproducible) or `"wall"` (paced by the wall clock).
    pub clock_mode: String,
    pub seed: Option<u64>,
    pub duration_mission_s: f64,
    pub ended_because: String,
    pub commands: Vec<CommandRecord>,
    pub summary: Summary,
    pub link: Option<LinkStatus>,
    pub rover_final: Option<RoverFinal>,
    pub events: Vec<EventLine>,
    /// Every arrival the rover declared, against where the ground said the goal is (its
    /// survey flag; see [`declared_arrivals`]).
    pub arrivals: Vec<DeclaredArrival>,
    /// For each command that changes what the rover does (risk settings, keep-out
    /// zones, goals), what the ground predicted from the newest planner state it had
    /// when it sent the command, and what the rover then did.
    pub predictions: Vec<CommandPrediction>,
    /// Every wall-clock figure of the run, under one key (remove it to compare two
    /// lock-step runs byte for byte).
    pub wall: WallFigures,
}

/// How far from the goal a declared arrival may be and still count as an arrival, metres:
/// the evaluation's goal tolerance (`[trials] goal_tolerance_m`'s default).
pub const ARRIVAL_TOLERANCE_M: f64 = 1.0;

/// An arrival the rover declared (its `GoalReached` event), checked on the ground: where
/// the rover was (the position in the event, else the telemetry generated nearest to it)
/// against where the goal is (the pose the ground sent with the goal image,
/// `GoalImage::at`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeclaredArrival {
    /// Mission time of the event.
    pub t: f64,
    pub label: String,
    pub rover_at: Option<[f64; 2]>,
    pub goal_at: Option<[f64; 2]>,
    pub distance_m: Option<f64>,
    /// `distance_m <= ARRIVAL_TOLERANCE_M`; `None` when either position is unknown.
    pub within_tolerance: Option<bool>,
}

/// The rover's declared arrivals, each against the newest goal of that label the ground
/// sent before it (in a route or as a single goal).
pub fn declared_arrivals(st: &Station) -> Vec<DeclaredArrival> {
    use shared::protocol::{Command as Cmd, EventKind};
    let mut out = Vec::new();
    for (t, e) in &st.heard.events {
        if e.kind != EventKind::GoalReached {
            continue;
        }
        // The rover's event reads "goal 'LABEL' (k of n) reached: ...".
        let label = e
            .detail
            .strip_prefix("goal '")
            .and_then(|r| r.rsplit_once("' ("))
            .map(|(l, _)| l.to_string())
            .unwrap_or_default();
        let goal_at = st
            .commands
            .iter()
            .filter(|c| c.sent <= *t)
            .rev()
            .find_map(|c| match &c.command {
                Some(Cmd::Route { goals }) => goals.iter().find(|g| g.label == label).map(|g| g.at),
                Some(Cmd::Goal { goal }) if goal.label == label => Some(goal.at),
                _ => None,
            })
            .flatten();
        // Where the rover was: the position the event gives ("... (at x X m, y Y m)"),
        // else the telemetry generated nearest to it.
        let rover_at = event_position(&e.detail).or_else(|| {
            st.heard
                .telemetry_gen
                .iter()
                .zip(&st.heard.telemetry)
                .min_by(|(a, _), (b, _)| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
                .map(|(_, tm)| [tm.pose.x, tm.pose.y])
        });
        let distance_m = rover_at
            .zip(goal_at)
            .map(|(r, g)| (r[0] - g[0]).hypot(r[1] - g[1]));
        out.push(DeclaredArrival {
            t: *t,
            label,
            rover_at,
            goal_at,
            distance_m,
            within_tolerance: distance_m.map(|d| d <= ARRIVAL_TOLERANCE_M),
        });
    }
    out
}

/// The rover's position in a `GoalReached` event's text, "... (at x X m, y Y m)".
fn event_position(detail: &str) -> Option<[f64; 2]> {
    let (_, rest) = detail.rsplit_once("(at x ")?;
    let (x, rest) = rest.split_once(" m, y ")?;
    let (y, _) = rest.split_once(" m)")?;
    let p = [x.trim().parse().ok()?, y.trim().parse().ok()?];
    p.iter().all(|v: &f64| v.is_finite()).then_some(p)
}

/// What the ground predicted a command would do, and what happened.
#[derive(Debug, Clone, Serialize)]
pub struct CommandPrediction {
    pub index: usize,
    pub description: String,
    /// Mission time of the planner state predicted from, and its age when the command
    /// was sent.
    pub state_t: f64,
    pub state_age_s: f64,
    /// The predicted outcome (arrived, safe_stop, out_of_map, horizon, error), its
    /// explanation and span (mission seconds from the state).
    pub outcome: String,
    pub detail: String,
    pub predicted_s: f64,
    pub predicted_max_risk: Option<f32>,
    /// The rover's events from the command's application to the end of the predicted
    /// span after it (goal reached, safety stop, escape), or what is missing.
    pub observed: String,
}

/// Wall-clock figures of a rehearsal.
#[derive(Debug, Serialize)]
pub struct WallFigures {
    /// Wall seconds from the start of the timeline to the end.
    pub duration_s: f64,
    /// Unix time of the start, seconds.
    pub started_unix_s: f64,
    /// Resident memory of the link and the rover over the run (sampled once a second).
    pub rss: Vec<RssFigure>,
}

#[derive(Debug, Serialize)]
pub struct Summary {
    pub sent: usize,
    pub delivered: usize,
    pub accepted: usize,
    pub rejected: usize,
    pub rejected_as_expected: usize,
    pub expired: usize,
    pub refused_by_link: usize,
    pub applied: usize,
    pub unsettled: usize,
    pub mean_one_way_delay_s: Option<f64>,
    pub max_one_way_delay_s: Option<f64>,
    pub telemetry_received: usize,
    /// Telemetry messages that arrived after a newer one (the report uses the newest
    /// generated, not the last arrived).
    #[serde(default)]
    pub telemetry_out_of_order: u64,
    pub downlink_duplicates_dropped: u64,
    pub goals_reached: usize,
    pub safety_failures: usize,
    /// Length of the rover's track in its telemetry (poses in cycle order), metres: a
    /// lower bound on what it drove (telemetry is thinned).
    #[serde(default)]
    pub driven_m: f64,
}

#[derive(Debug, Serialize)]
pub struct RoverFinal {
    pub mode: RoverMode,
    pub gamma: f64,
    pub alpha: f64,
    pub method: String,
    pub goal: Option<String>,
    pub accepted: u64,
    pub rejected: u64,
    pub journal_records: u64,
}

#[derive(Debug, Serialize)]
pub struct EventLine {
    pub t: f64,
    pub kind: String,
    pub detail: String,
}

/// The link and rover processes of a rehearsal; stopped (TERM, then KILL) when dropped.
pub struct Children(pub Vec<(String, Child)>, pub RssLog);

/// Resident memory (`VmRSS`) of the child processes, sampled about once per wall second.
#[derive(Debug, Default)]
pub struct RssLog {
    last: Option<Instant>,
    samples: Vec<(String, u64)>,
}

/// Memory of one process over the run, KiB.
#[derive(Debug, Clone, Serialize)]
pub struct RssFigure {
    pub process: String,
    pub samples: usize,
    pub start_kib: u64,
    pub p50_kib: u64,
    pub max_kib: u64,
}

impl RssLog {
    /// Samples every child's RSS if a second has passed since the last sample.
    pub fn sample(&mut self, children: &[(String, Child)]) {
        if self
            .last
            .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
        {
            return;
        }
        self.last = Some(Instant::now());
        for (name, c) in children {
            let status = std::fs::read_to_string(format!("/proc/{}/status", c.id()));
            let kib = status.ok().and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("VmRSS:"))
                    .and_then(|l| l.split_whitespace().nth(1))
                    .and_then(|v| v.parse().ok())
            });
            if let Some(k) = kib {
                self.samples.push((name.clone(), k));
            }
        }
    }

    /// Start, median and maximum per process.
    pub fn figures(&self) -> Vec<RssFigure> {
        let mut names: Vec<&String> = self.samples.iter().map(|(n, _)| n).collect();
        names.dedup();
        names.sort();
        names.dedup();
        names
            .into_iter()
            .map(|n| {
                let v: Vec<u64> = self
                    .samples
                    .iter()
                    .filter(|(m, _)| m == n)
                    .map(|(_, k)| *k)
                    .collect();
                let mut sorted = v.clone();
                sorted.sort_unstable();
                RssFigure {
                    process: n.clone(),
                    samples: v.len(),
                    start_kib: v.first().copied().unwrap_or(0),
                    p50_kib: sorted.get(sorted.len() / 2).copied().unwrap_or(0),
                    max_kib: sorted.last().copied().unwrap_or(0),
                }
            })
            .collect()
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, c) in &mut self.0 {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
        }
        let deadline = Instant::now() + Duration::from_secs(5);
        for (name, c) in &mut self.0 {
            loop {
                match c.try_wait() {
                    Ok(Some(_)) => break,
                    Ok(None) if Instant::now() < deadline => {
                        std::thread::sleep(Duration::from_millis(20))
                    }
                    _ => {
                        tracing::warn!("{name} did not stop in time; killing it");
                        let _ = c.kill();
                        let _ = c.wait();
                        break;
                    }
                }
            }
        }
    }
}

/// Finds a sibling binary (same directory as this executable), e.g. `rover`, `link`.
pub fn sibling_binary(name: &str) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the ground executable")?;
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    let p = dir.join(name);
    if p.exists() {
        return Ok(p);
    }
    bail!(
        "cannot find the `{name}` binary next to {} (build the workspace: cargo build --release)",
        exe.display()
    )
}

pub(crate) fn spawn(name: &str, args: &[String], log: &Path) -> anyhow::Result<Child> {
    let bin = sibling_binary(name)?;
    let f = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    let f2 = f.try_clone()?;
    Command::new(&bin)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::from(f))
        .stderr(Stdio::from(f2))
        .spawn()
        .with_context(|| format!("starting {}", bin.display()))
}

/// Loads (or renders from the scenario's world) the goal image of a timeline goal.
pub fn goal_image(
    sc: &LoadedScenario,
    world: Option<&sim::World>,
    g: &GoalSpec,
) -> anyhow::Result<GoalImage> {
    match (&g.image, &g.pose) {
        (Some(img), _) => {
            let p = sc.resolve(img);
            let png = std::fs::read(&p)
                .with_context(|| format!("goal '{}': reading {}", g.label, p.display()))?;
            shared::protocol::validate::png_size(&png)
                .map_err(|e| anyhow::anyhow!("goal '{}': {}: {e}", g.label, p.display()))?;
            Ok(GoalImage {
                label: g.label.clone(),
                png,
                at: None,
            })
        }
        (None, Some(p)) => {
            let Some(w) = world else {
                bail!(
                    "goal '{}': a goal given by pose needs the scenario's [terrain] and [rover] sections",
                    g.label
                )
            };
            let pose = vehicle::frame::Pose2::new(p[0], p[1], p[2]);
            let state = w.settle(pose).ok_or_else(|| {
                anyhow::anyhow!("goal '{}': pose {p:?} is off the terrain", g.label)
            })?;
            let flags: Vec<_> = g.flag.iter().map(|f| w.goal_flag(*f)).collect();
            let png = w
                .render(&state, &flags)
                .encode_png()
                .map_err(|e| anyhow::anyhow!("goal '{}': {e}", g.label))?;
            Ok(GoalImage {
                label: g.label.clone(),
                png,
                // The goal is the survey flag the view shows, as in the evaluation's
                // trials (the view is taken before the flag, facing it) and the training
                // drives (which end at the flag); a view without a flag is arrived at
                // where it was taken.
                at: Some(g.flag.unwrap_or([p[0], p[1]])),
            })
        }
        (None, None) => bail!("goal '{}': no image", g.label),
    }
}

thread_local! {
    /// What this thread's progress lines start with (a fleet rehearsal's rover name).
    static PROGRESS_PREFIX: std::cell::RefCell<String> = const { std::cell::RefCell::new(String::new()) };
}

/// Starts this thread's progress lines with `prefix` (one thread per rover of a fleet).
pub fn set_progress_prefix(prefix: &str) {
    PROGRESS_PREFIX.with(|p| *p.borrow_mut() = prefix.to_string());
}

fn progress(clock: &MissionClock, msg: &str) {
    PROGRESS_PREFIX.with(|p| {
        println!("[mission t = {:>9.1} s] {}{msg}", clock.now(), p.borrow());
    });
    let _ = std::io::stdout().flush();
}

/// A timeline entry: (at, lifetime, command, injection).
pub type Action = (
    f64,
    f64,
    Option<Cmd>,
    Option<shared::scenario::operations::Injection>,
);

/// A rehearsal whose link and rover are up and whose station hears the link.
pub struct Started {
    pub children: Children,
    pub station: Station,
    pub clock: MissionClock,
    pub run_dir: PathBuf,
    pub mission: String,
    pub scenario: Scenario,
    pub actions: Vec<Action>,
    pub time_scale: f64,
    pub duration: f64,
    pub wall0: Instant,
    pub world: Option<sim::World>,
    pub ground_endpoint: String,
    /// Lock-step seed (`None`: wall-paced).
    pub lockstep: Option<u64>,
}

/// What `ground gui --run DIR` needs to join a running rehearsal (`run.json`).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct RunInfo {
    pub mission: String,
    /// The rover's name in the mission (absent in run.json files of older versions).
    #[serde(default = "default_rover")]
    pub rover: String,
    /// The link's ground-side endpoint.
    pub ground_endpoint: String,
    pub clock: MissionClock,
    /// The ground's key file (`ground.keys`), for a console joining the run.
    pub key_file: PathBuf,
    pub scenario: PathBuf,
}

fn default_rover() -> String {
    shared::protocol::keys::DEFAULT_ROVER.to_string()
}

/// Runs a rehearsal and returns the report (also written to the run directory).
pub fn run(opts: &RehearseOptions) -> anyhow::Result<(Report, PathBuf)> {
    let mut r = start(opts)?;
    let ended_because = run_timeline(&mut r, opts)?;
    finish(r, ended_because)
}

/// Starts the link and the rover and connects the station; waits for the link.
pub fn start(opts: &RehearseOptions) -> anyhow::Result<Started> {
    start_in(opts, None)
}

/// What a fleet rehearsal ([`crate::fleet`]) gives each of its rovers: the one link
/// (already started), the one clock, and the rover's own name, keys and directory.
pub struct FleetPart {
    pub rover: String,
    pub clock: MissionClock,
    pub time_scale: f64,
    pub duration: f64,
    pub mission: String,
    /// The rover's own directory in the fleet's run directory.
    pub run_dir: PathBuf,
    /// The link's ground-side and rover-side ports.
    pub ports: (u16, u16),
    pub keys: MissionKeys,
    pub key_paths: shared::protocol::KeyPaths,
    /// Further arguments of its rover process (its share of the fleet's link).
    pub rover_args: Vec<String>,
}

/// [`start`], or with `part` one rover of a fleet: then the link is the fleet's (not
/// started here) and the clock, duration, mission, keys and ports are the fleet's.
pub fn start_in(opts: &RehearseOptions, part: Option<FleetPart>) -> anyhow::Result<Started> {
    let sc = Scenario::load(&opts.scenario)?;
    if let Some(seed) = opts.lockstep {
        shared::protocol::MessageId::seed_all(shared::protocol::mix_seed(
            seed,
            shared::protocol::SEED_GROUND,
        ));
    }
    let profile = sc.link_profile()?;
    let s = &sc.scenario;
    let time_scale = match &part {
        Some(p) => p.time_scale,
        None => opts
            .time_scale
            .or(s.clock.as_ref().map(|c| c.time_scale))
            .unwrap_or(1.0),
    };
    let mission_start = match &part {
        Some(p) => p.clock.mission_start_s,
        None => s.clock.as_ref().map(|c| c.mission_start_s).unwrap_or(0.0),
    };
    if opts.lockstep.is_some() {
        shared::clock::lockstep::set(mission_start);
    }
    let duration = match &part {
        Some(p) => p.duration,
        None => s.rehearsal.as_ref().map(|r| r.duration_s).unwrap_or(3600.0),
    };
    let world = match (&s.terrain, &s.rover) {
        (Some(_), Some(_)) => Some(
            sim::World::from_scenario(s)
                .map_err(|e| anyhow::anyhow!("{}: {e}", opts.scenario.display()))?,
        ),
        _ => None,
    };
    // Check the timeline before starting anything. The mission's orbital knowledge
    // (the scenario's keep-out zones) goes first, with the first operation.
    let mut actions = Vec::new();
    if !s.keep_out.is_empty() {
        let first = s
            .operations
            .iter()
            .map(|o| o.at_s)
            .fold(f64::INFINITY, f64::min);
        actions.push((
            if first.is_finite() { first } else { 0.0 },
            shared::scenario::operations::DEFAULT_COMMAND_LIFETIME_S,
            Some(Cmd::KeepOut {
                zones: s.keep_out.clone(),
            }),
            None,
        ));
    }
    for (i, op) in s.operations.iter().enumerate() {
        let a = op
            .action()
            .map_err(|e| anyhow::anyhow!("operations[{i}]: {e}"))?;
        let cmd = match a {
            OpsAction::Goal(g) => Some(Cmd::Goal {
                goal: goal_image(&sc, world.as_ref(), g)?,
            }),
            OpsAction::Route(r) => Some(Cmd::Route {
                goals: r
                    .iter()
                    .map(|g| goal_image(&sc, world.as_ref(), g))
                    .collect::<Result<_, _>>()?,
            }),
            OpsAction::Risk(settings) => Some(Cmd::RiskSettings { settings }),
            OpsAction::Mode(mode) => Some(Cmd::Mode { mode }),
            OpsAction::KeepOut(zones) => Some(Cmd::KeepOut {
                zones: zones.to_vec(),
            }),
            OpsAction::Prediction(period_s) => Some(Cmd::PredictionState { period_s }),
            OpsAction::Inject(_) => None,
        };
        actions.push((op.at_s, op.lifetime(), cmd, op.inject));
    }
    actions.sort_by(|a, b| a.0.total_cmp(&b.0));

    let run_dir = match (&part, &opts.out) {
        (Some(p), _) => p.run_dir.clone(),
        (None, Some(d)) => d.clone(),
        (None, None) => PathBuf::from("logs").join(format!(
            "{}-{}",
            s.name,
            shared::clock::unix_ms_now() / 1000
        )),
    };
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let in_fleet = part.is_some();
    let mut extra_rover_args = Vec::new();
    let (mission_keys, key_paths, (g_port, r_port), clock, mission, rover) = match part {
        Some(p) => {
            extra_rover_args = p.rover_args;
            (p.keys, p.key_paths, p.ports, p.clock, p.mission, p.rover)
        }
        None => {
            // Keys per association: each process gets only its own key file.
            let mission_keys = MissionKeys::generate();
            let key_paths = mission_keys
                .write(&run_dir)
                .context("writing the mission's key files")?;
            let ports = (transport::free_local_port()?, transport::free_local_port()?);
            let clock =
                MissionClock::starting_in(Duration::from_secs(2), mission_start, time_scale)?;
            (
                mission_keys,
                key_paths,
                ports,
                clock,
                s.mission(),
                s.rover_name(),
            )
        }
    };
    let key = mission_keys.ground();
    let key_file = key_paths.ground.clone();
    let keys = shared::protocol::keys::Keys::for_rover(&mission, &rover)
        .map_err(|e| anyhow::anyhow!("{}: {e}", opts.scenario.display()))?;
    let profile_path = sc.resolve(
        &s.link
            .as_ref()
            .map(|l| l.profile.clone())
            .unwrap_or_default(),
    );
    if !in_fleet {
        println!(
            "rehearsal '{}': link profile '{}', time scale {time_scale}x, duration {duration} s mission; run dir {}",
            s.name,
            profile.name,
            run_dir.display()
        );
    }
    let mut common = vec![
        "--mission".to_string(),
        mission.clone(),
        "--rover".into(),
        rover.clone(),
    ];
    common.extend(clock.to_args());
    let mut link_args = vec![
        "--profile".to_string(),
        profile_path.display().to_string(),
        "--ground-listen".into(),
        format!("tcp/127.0.0.1:{g_port}"),
        "--rover-listen".into(),
        format!("tcp/127.0.0.1:{r_port}"),
        "--status-out".into(),
        run_dir.join("link-status.json").display().to_string(),
        "--key-file".into(),
        key_paths.link.display().to_string(),
        "--state-dir".into(),
        run_dir.join("link-state").display().to_string(),
    ];
    if let Some(seed) = opts.lockstep {
        common.extend(["--lockstep".to_string(), "--seed".into(), seed.to_string()]);
    }
    link_args.extend(common.clone());
    if opts.lockstep.is_some() {
        // A reproducible run keeps every cycle's inputs and decision.
        common.extend(["--flight-decimation".to_string(), "1".into()]);
    }
    let start = s.rover.as_ref().map(|r| r.start).unwrap_or([0.0, 0.0, 0.0]);
    let mut rover_args = vec![
        "--connect".to_string(),
        format!("tcp/127.0.0.1:{r_port}"),
        "--state-dir".into(),
        run_dir.join("rover-state").display().to_string(),
        "--key-file".into(),
        key_paths.rover.display().to_string(),
        "--start-pose".into(),
        format!("{},{},{}", start[0], start[1], start[2]),
    ];
    if world.is_some() {
        // The rover drives the scenario's world with its autonomy.
        rover_args.push("--scenario".into());
        rover_args.push(opts.scenario.display().to_string());
    }
    rover_args.extend(common);
    rover_args.extend(extra_rover_args);
    let mut children = Children(Vec::new(), RssLog::default());
    if !in_fleet {
        children.0.push((
            "link".into(),
            spawn("link", &link_args, &run_dir.join("link.log"))?,
        ));
    }
    children.0.push((
        "rover".into(),
        spawn("rover", &rover_args, &run_dir.join("rover.log"))?,
    ));

    let session = transport::open_session(&transport::Endpoints {
        connect: vec![format!("tcp/127.0.0.1:{g_port}")],
        ..Default::default()
    })?;
    let mut st = Station::new(session, &keys, key, clock)?;
    // The scripted operations timeline sends every command of a rehearsal.
    st.operator = "timeline".into();
    st.record_to(&run_dir.join("recording.mcap"))?;
    let terrain = world.as_ref().map(|w| crate::rrd::TerrainImage {
        nx: w.terrain.nx(),
        ny: w.terrain.ny(),
        resolution: w.terrain.resolution(),
        rgb: w.terrain.colors(),
    });
    st.record_rrd_to(crate::rrd::RrdRecorder::create(
        &run_dir.join("recording.rrd"),
        terrain,
    )?);
    let ground_endpoint = format!("tcp/127.0.0.1:{g_port}");
    let info = RunInfo {
        mission: mission.clone(),
        rover: rover.clone(),
        ground_endpoint: ground_endpoint.clone(),
        clock,
        key_file: key_file.clone(),
        scenario: opts.scenario.clone(),
    };
    std::fs::write(
        run_dir.join("run.json"),
        serde_json::to_string_pretty(&info)?,
    )
    .context("writing run.json")?;
    let wall0 = Instant::now();
    // Wait for the link's first status before the timeline starts (in lock-step the
    // first tick's answer is the handshake).
    while opts.lockstep.is_none() && !st.link_heard() {
        st.poll();
        if wall0.elapsed() > Duration::from_secs(20) {
            bail!(
                "the link did not come up within 20 s (see {})",
                run_dir.join("link.log").display()
            );
        }
        for (name, c) in &mut children.0 {
            if let Ok(Some(status)) = c.try_wait() {
                bail!(
                    "{name} exited early ({status}); see {}",
                    run_dir.join(format!("{name}.log")).display()
                );
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    progress(&clock, "link is up");
    Ok(Started {
        children,
        station: st,
        clock,
        run_dir,
        mission,
        scenario: s.clone(),
        actions,
        time_scale,
        duration,
        wall0,
        world,
        ground_endpoint,
        lockstep: opts.lockstep,
    })
}

/// Runs the scripted operations timeline; returns why it ended.
pub fn run_timeline(r: &mut Started, opts: &RehearseOptions) -> anyhow::Result<String> {
    let lock = match r.lockstep {
        Some(_) => Some(Ticker::new(&r.station)?),
        None => None,
    };
    let t0 = shared::clock::lockstep::now().unwrap_or(0.0);
    // Tick 0 is the handshake: nothing is sent before the link and the rover answer it.
    let mut k: u64 = 0;
    if let Some(t) = &lock {
        t.tick(0, t0, &mut r.children, &r.run_dir)?;
        k = 1;
    }
    let clock = r.clock;
    let duration = r.duration;
    let run_dir = r.run_dir.clone();
    let actions = &r.actions;
    let st = &mut r.station;
    let children = &mut r.children;
    progress(&clock, "running the operations timeline");
    let mut next = 0usize;
    let mut reported: Vec<String> = Vec::new();
    let ended_because;
    loop {
        if lock.is_some() {
            shared::clock::lockstep::set(t0 + k as f64 * LOCKSTEP_TICK_S);
        }
        let now = clock.now();
        while next < actions.len() && actions[next].0 <= now {
            let (_, life, cmd, inj) = &actions[next];
            let idx = match (cmd, inj) {
                (Some(c), _) => st.send_command(c.clone(), *life),
                (None, Some(i)) => st.send_injection(*i, *life),
                _ => usize::MAX,
            };
            if let Some(c) = st.commands.get(idx) {
                progress(
                    &clock,
                    &format!("sent #{idx} (seq {}): {}", c.seq, c.description),
                );
            }
            next += 1;
        }
        if let Some(t) = &lock {
            t.tick(k, now, children, &run_dir)?;
            k += 1;
        }
        st.poll();
        children.1.sample(&children.0);
        reported.resize(st.commands.len(), String::new());
        for c in &st.commands {
            let stage = c.stage().to_string();
            if reported[c.index] != stage {
                let extra = match (stage.as_str(), c.one_way_delay_s, &c.reason, &c.link_detail) {
                    ("accepted", Some(d), _, _) => format!(" (one-way delay {d:.1} s)"),
                    ("rejected", _, Some(r), _) => format!(": {r}"),
                    ("refused", _, _, Some(r)) => format!(": {r}"),
                    ("in flight", _, _, _) => c
                        .eta
                        .map(|e| format!(" (eta t = {e:.1} s)"))
                        .unwrap_or_default(),
                    _ => String::new(),
                };
                progress(&clock, &format!("#{} {}{extra}", c.index, stage));
                reported[c.index] = stage;
            }
        }
        for (name, c) in &mut children.0 {
            if let Ok(Some(status)) = c.try_wait() {
                bail!(
                    "{name} exited during the rehearsal ({status}); see {}",
                    run_dir.join(format!("{name}.log")).display()
                );
            }
        }
        if now >= duration {
            ended_because = format!("reached the scenario duration ({duration} s)");
            break;
        }
        let all_sent = next == actions.len();
        let autonomy_done = r.world.is_none() || autonomy_at_rest(&st.heard);
        if !opts.full_duration
            && all_sent
            && autonomy_done
            && st.commands.iter().all(CommandRecord::settled)
        {
            // One more heartbeat of telemetry, then stop.
            if let Some(t) = &lock {
                let end = now + 15.0;
                loop {
                    let tk = t0 + k as f64 * LOCKSTEP_TICK_S;
                    if tk > end {
                        break;
                    }
                    shared::clock::lockstep::set(tk);
                    t.tick(k, tk, children, &run_dir)?;
                    k += 1;
                    st.poll();
                }
            } else {
                let hb_wait = clock.wall_span(15.0).min(Duration::from_secs(5));
                let until = Instant::now() + hb_wait;
                while Instant::now() < until {
                    st.poll();
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
            ended_because = if r.world.is_some() {
                "every command settled and the rover is at rest".into()
            } else {
                "every command settled".into()
            };
            break;
        }
        if lock.is_none() {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(ended_because)
}

/// The rehearsal's side of the lock-step clock: publishes each tick on the ground
/// network (after the commands sent at that time, on the same session) and waits for
/// the link's answer, which comes after the link and the rover have done everything due
/// at that time and published what it made.
struct Ticker {
    tick: zenoh::pubsub::Publisher<'static>,
    tock: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
}

impl Ticker {
    fn new(st: &Station) -> anyhow::Result<Self> {
        use zenoh::Wait;
        let keys = st.keys().clone();
        let tick = st
            .session()
            .declare_publisher(keys.lockstep_tick.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        let tock = st
            .session()
            .declare_subscriber(keys.lockstep_tock.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
        Ok(Self { tick, tock })
    }

    /// Publishes tick `k` at mission time `t` and waits for its answer (publishing it
    /// again every 200 ms: at start-up the link may not listen yet).
    fn tick(&self, k: u64, t: f64, children: &mut Children, run_dir: &Path) -> anyhow::Result<()> {
        use zenoh::Wait;
        let started = Instant::now();
        loop {
            let _ = self
                .tick
                .put(shared::clock::lockstep::encode(k, t).to_vec())
                .wait();
            let until = Instant::now() + Duration::from_millis(200);
            while Instant::now() < until {
                if let Ok(Some(s)) = self.tock.recv_timeout(Duration::from_millis(20))
                    && shared::clock::lockstep::decode(&s.payload().to_bytes())
                        .is_some_and(|(kk, _)| kk == k)
                {
                    return Ok(());
                }
            }
            for (name, c) in &mut children.0 {
                if let Ok(Some(status)) = c.try_wait() {
                    bail!(
                        "{name} exited during the rehearsal ({status}); see {}",
                        run_dir.join(format!("{name}.log")).display()
                    );
                }
            }
            if started.elapsed() > LOCKSTEP_TICK_TIMEOUT {
                bail!(
                    "lock-step tick {k} (t = {t} s) was not answered within {} s; see {} and {}",
                    LOCKSTEP_TICK_TIMEOUT.as_secs(),
                    run_dir.join("link.log").display(),
                    run_dir.join("rover.log").display()
                );
            }
        }
    }
}

/// The rover has stopped driving since the last command took effect: its latest
/// telemetry, generated after the last `command_applied` event, shows a mode other
/// than driving (route complete, safe-stopped, paused).
fn autonomy_at_rest(heard: &crate::station::Heard) -> bool {
    use shared::protocol::{EventKind, PayloadKind, RoverMode};
    let applied_t = heard
        .events
        .iter()
        .filter(|(_, e)| e.kind == EventKind::CommandApplied)
        .map(|(t, _)| *t)
        .fold(f64::NEG_INFINITY, f64::max);
    let tel_t = heard
        .arrivals
        .iter()
        .rev()
        .find(|a| a.1 == PayloadKind::Telemetry)
        .map(|a| a.2);
    match (tel_t, heard.telemetry.last()) {
        (Some(t), Some(tel)) => t > applied_t && tel.mode != RoverMode::Driving,
        _ => false,
    }
}

/// Stops the processes, writes the report and closes the recordings.
pub fn finish(r: Started, ended_because: String) -> anyhow::Result<(Report, PathBuf)> {
    let Started {
        children,
        mut station,
        clock,
        run_dir,
        mission,
        scenario,
        time_scale,
        wall0,
        lockstep,
        ..
    } = r;
    let (report, dir) = finish_station(
        &mut station,
        children,
        &clock,
        &run_dir,
        &mission,
        &scenario,
        time_scale,
        wall0,
        ended_because,
        lockstep,
    )?;
    station.close();
    Ok((report, dir))
}

/// Stops the processes, writes the report and closes the station's recordings.
#[allow(clippy::too_many_arguments)]
pub fn finish_station(
    st: &mut Station,
    children: Children,
    clock: &MissionClock,
    run_dir: &Path,
    mission: &str,
    s: &Scenario,
    time_scale: f64,
    wall0: Instant,
    ended_because: String,
    lockstep: Option<u64>,
) -> anyhow::Result<(Report, PathBuf)> {
    let t_end = clock.now();
    progress(clock, &format!("rehearsal ends: {ended_because}"));
    let rss = children.1.figures();
    drop(children);
    // The rover's onboard flight recording, next to the ground's recordings.
    let flight = run_dir.join("rover-state").join("rover-flight.mcap");
    if flight.is_file() {
        match std::fs::copy(&flight, run_dir.join("rover-flight.mcap")) {
            Ok(_) => println!(
                "flight recording: {}",
                run_dir.join("rover-flight.mcap").display()
            ),
            Err(e) => eprintln!("ground: cannot copy {}: {e}", flight.display()),
        }
    }
    let link_final: Option<LinkStatus> = std::fs::read_to_string(run_dir.join("link-status.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .or_else(|| st.heard.link_status.clone());
    let mut report = build_report(
        s,
        mission,
        time_scale,
        t_end,
        WallFigures {
            duration_s: wall0.elapsed().as_secs_f64(),
            started_unix_s: shared::clock::unix_ms_now_f64() / 1e3 - wall0.elapsed().as_secs_f64(),
            rss,
        },
        ended_because,
        st,
        link_final,
        lockstep,
    );
    report.predictions = predict_commands(s, st);
    std::fs::write(
        run_dir.join("report.json"),
        serde_json::to_string_pretty(&report)?,
    )?;
    std::fs::write(run_dir.join("report.md"), report_markdown(&report))?;
    if s.terrain.is_some() && s.rover.is_some() {
        match traverse_picture(s, st, run_dir) {
            Ok(p) => println!("traverse: {}", p.display()),
            Err(e) => eprintln!("ground: no traverse picture: {e:#}"),
        }
    }
    let n = st.finish_recording()?;
    println!(
        "recording: {} ({n} messages)",
        run_dir.join("recording.mcap").display()
    );
    let n = st.finish_rrd()?;
    println!(
        "rerun recording: {} ({n} messages)",
        run_dir.join("recording.rrd").display()
    );
    println!("report: {}", run_dir.join("report.md").display());
    Ok((report, run_dir.to_path_buf()))
}

/// `traverse.png`: the world, the rover's track from its telemetry, the scenario's
/// goals (filled once the rover reported them reached), a cross where the simulator
/// saw a safety failure.
fn traverse_picture(s: &Scenario, st: &Station, run_dir: &Path) -> anyhow::Result<PathBuf> {
    use shared::protocol::EventKind;
    let world = sim::World::from_scenario(s).map_err(|e| anyhow::anyhow!("{e}"))?;
    // In the rover's cycle order: the link may deliver out of order.
    let mut by_cycle: Vec<(u64, [f64; 2])> = st
        .heard
        .telemetry
        .iter()
        .map(|t| (t.cycle, [t.pose.x, t.pose.y]))
        .collect();
    by_cycle.sort_by_key(|c| c.0);
    let track: Vec<[f64; 2]> = by_cycle.into_iter().map(|c| c.1).collect();
    let reached = st
        .heard
        .events
        .iter()
        .filter(|(_, e)| e.kind == EventKind::GoalReached)
        .count();
    let mut goals = Vec::new();
    for op in &s.operations {
        let specs: Vec<&shared::scenario::GoalSpec> = match op.action() {
            Ok(OpsAction::Goal(g)) => vec![g],
            Ok(OpsAction::Route(r)) => r.iter().collect(),
            _ => Vec::new(),
        };
        for g in specs {
            if let Some(p) = g.flag.or(g.pose.map(|p| [p[0], p[1]])) {
                goals.push(p);
            }
        }
    }
    let goals: Vec<([f64; 2], bool)> = goals
        .into_iter()
        .enumerate()
        .map(|(i, g)| (g, i < reached))
        .collect();
    let failure = st
        .heard
        .events
        .iter()
        .any(|(_, e)| e.kind == EventKind::SimSafetyFailure)
        .then(|| track.last().copied())
        .flatten();
    let caption = vec![
        format!(
            "{}: rover track from {} telemetry messages (blue), goals (magenta, filled = reached: {reached})",
            s.name,
            track.len()
        ),
        "thick red: dangerous hazards; red cross: simulator safety failure".to_string(),
    ];
    pictures::register_font().map_err(|e| anyhow::anyhow!(e))?;
    let img = pictures::traverse(&world, &track, &goals, failure, &caption)
        .map_err(|e| anyhow::anyhow!(e))?;
    let path = run_dir.join("traverse.png");
    let png = img.encode_png().map_err(|e| anyhow::anyhow!("{e}"))?;
    std::fs::write(&path, png).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    s: &Scenario,
    mission: &str,
    time_scale: f64,
    t_end: f64,
    wall: WallFigures,
    ended_because: String,
    st: &Station,
    link: Option<LinkStatus>,
    lockstep: Option<u64>,
) -> Report {
    let cs = &st.commands;
    let delays: Vec<f64> = cs.iter().filter_map(|c| c.one_way_delay_s).collect();
    let rover_final = st.heard.telemetry.last().map(|t| RoverFinal {
        mode: t.mode,
        gamma: t.settings.gamma,
        alpha: t.settings.alpha,
        method: t.settings.guidance.name().into(),
        goal: t.goal.as_ref().map(|g| g.label.clone()),
        accepted: t.health.accepted,
        rejected: t.health.rejected,
        journal_records: t.health.journal_records,
    });
    let count_events = |k: shared::protocol::EventKind| {
        st.heard.events.iter().filter(|(_, e)| e.kind == k).count()
    };
    let summary = Summary {
        sent: cs.len(),
        delivered: cs.iter().filter(|c| c.received.is_some()).count(),
        accepted: cs
            .iter()
            .filter(|c| c.status.as_deref() == Some("accepted"))
            .count(),
        rejected: cs
            .iter()
            .filter(|c| c.status.as_deref() == Some("rejected"))
            .count(),
        rejected_as_expected: cs
            .iter()
            .filter(|c| {
                c.expect_rejection.is_some()
                    && (c.rejection_code == c.expect_rejection
                        || c.link_outcome.as_deref() == Some("refused"))
            })
            .count(),
        expired: cs
            .iter()
            .filter(|c| c.link_outcome.as_deref() == Some("expired"))
            .count(),
        refused_by_link: cs
            .iter()
            .filter(|c| c.link_outcome.as_deref() == Some("refused"))
            .count(),
        applied: cs.iter().filter(|c| c.applied.is_some()).count(),
        unsettled: cs.iter().filter(|c| !c.settled()).count(),
        mean_one_way_delay_s: (!delays.is_empty())
            .then(|| delays.iter().sum::<f64>() / delays.len() as f64),
        max_one_way_delay_s: delays.iter().copied().reduce(f64::max),
        telemetry_received: st.heard.telemetry.len(),
        telemetry_out_of_order: st.heard.telemetry_out_of_order,
        downlink_duplicates_dropped: st.heard.downlink_duplicates,
        goals_reached: count_events(shared::protocol::EventKind::GoalReached),
        safety_failures: count_events(shared::protocol::EventKind::SimSafetyFailure),
        driven_m: {
            let mut track: Vec<(u64, f64, f64)> = st
                .heard
                .telemetry
                .iter()
                .map(|t| (t.cycle, t.pose.x, t.pose.y))
                .collect();
            track.sort_by_key(|p| p.0);
            track
                .windows(2)
                .map(|w| (w[1].1 - w[0].1).hypot(w[1].2 - w[0].2))
                .sum()
        },
    };
    Report {
        scenario: s.name.clone(),
        mission: mission.into(),
        time_scale,
        clock_mode: if lockstep.is_some() {
            "lockstep"
        } else {
            "wall"
        }
        .into(),
        seed: lockstep,
        duration_mission_s: t_end,
        ended_because,
        commands: cs.clone(),
        summary,
        link,
        rover_final,
        events: st
            .heard
            .events
            .iter()
            .map(|(t, e)| EventLine {
                t: *t,
                kind: format!("{:?}", e.kind),
                detail: e.detail.clone(),
            })
            .collect(),
        arrivals: declared_arrivals(st),
        predictions: Vec::new(),
        wall,
    }
}

/// Horizon of the report's predictions, mission seconds.
const REPORT_HORIZON_S: f64 = 60.0;

/// The report's predictions (see [`Report::predictions`]); empty without planner states.
fn predict_commands(s: &Scenario, st: &Station) -> Vec<CommandPrediction> {
    use autonomy::prediction::{Draft, PredictionSnapshot};
    use shared::protocol::EventKind;
    let states = &st.heard.planner_states;
    if states.is_empty() {
        return Vec::new();
    }
    let rover = s
        .rover
        .clone()
        .unwrap_or_else(crate::predict::default_rover);
    let model = match autonomy::mission::default_model_dir() {
        Ok(m) => m,
        Err(e) => {
            eprintln!("ground: no predictions in the report: {e}");
            return Vec::new();
        }
    };
    let mut predictor: Option<crate::predict::Predictor> = None;
    let mut out = Vec::new();
    for c in &st.commands {
        let draft = match &c.command {
            Some(Cmd::RiskSettings { settings }) => Draft {
                settings: Some(settings.clone()),
                ..Draft::default()
            },
            Some(Cmd::KeepOut { zones }) => Draft {
                keep_out: Some(zones.clone()),
                ..Draft::default()
            },
            Some(Cmd::Goal { goal }) => match vehicle::Image::decode_png(&goal.png) {
                Ok(image) => Draft {
                    goal: Some(Some(autonomy::Goal {
                        id: u64::MAX - c.index as u64,
                        image,
                        // A goal command is a new route.
                        route: u64::MAX - c.index as u64,
                    })),
                    goal_at: goal.at,
                    ..Draft::default()
                },
                Err(_) => continue,
            },
            _ => continue,
        };
        let Some((_, msg)) = states.iter().rev().find(|(rx, _)| *rx <= c.sent) else {
            continue;
        };
        let snap = match PredictionSnapshot::decode(msg) {
            Ok(s) => s,
            Err(e) => {
                eprintln!("ground: planner state of cycle {}: {e}", msg.cycle);
                continue;
            }
        };
        let p = match &mut predictor {
            Some(p) => p,
            None => match crate::predict::Predictor::new(
                &model,
                &msg.model_digest,
                &snap,
                rover.clone(),
            ) {
                Ok(p) => predictor.insert(p),
                Err(e) => {
                    eprintln!("ground: no predictions in the report: {e:#}");
                    return out;
                }
            },
        };
        let ro = p.rollout(&snap, &draft, REPORT_HORIZON_S);
        let observed = match c.applied {
            None => "not applied".to_string(),
            Some(a) => {
                let until = a + ro.duration_s().max(30.0);
                let seen: Vec<String> = st
                    .heard
                    .events
                    .iter()
                    .filter(|(t, e)| {
                        *t >= a
                            && *t <= until
                            && matches!(
                                e.kind,
                                EventKind::GoalReached | EventKind::SafetyStop | EventKind::Escape
                            )
                    })
                    .map(|(t, e)| format!("{:?} at t = {t:.1}", e.kind))
                    .collect();
                if seen.is_empty() {
                    format!(
                        "applied at t = {a:.1}; no arrival, safety stop or escape by t = {until:.1}"
                    )
                } else {
                    format!("applied at t = {a:.1}; {}", seen.join(", "))
                }
            }
        };
        out.push(CommandPrediction {
            index: c.index,
            description: c.description.clone(),
            state_t: msg.t,
            state_age_s: c.sent - msg.t,
            outcome: ro.outcome.as_str().to_string(),
            detail: ro.detail.clone(),
            predicted_s: ro.duration_s(),
            predicted_max_risk: ro.max_risk(),
            observed,
        });
    }
    out
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "-".into())
}

/// The markdown form of the report.
pub fn report_markdown(r: &Report) -> String {
    let mut m = String::new();
    let s = &r.summary;
    m += &format!("# Rehearsal report: {}\n\n", r.scenario);
    m += &format!(
        "Mission `{}`, time scale {}x: {:.1} s of mission time in {:.1} s of wall time; ended because {}.\n\n",
        r.mission, r.time_scale, r.duration_mission_s, r.wall.duration_s, r.ended_because
    );
    if !r.wall.rss.is_empty() {
        let parts: Vec<String> = r
            .wall
            .rss
            .iter()
            .map(|f| {
                format!(
                    "{} {:.1} MiB at start, median {:.1}, max {:.1} ({} samples)",
                    f.process,
                    f.start_kib as f64 / 1024.0,
                    f.p50_kib as f64 / 1024.0,
                    f.max_kib as f64 / 1024.0,
                    f.samples
                )
            })
            .collect();
        m += &format!(
            "Memory (resident set, sampled once a wall second): {}.\n\n",
            parts.join("; ")
        );
    }
    m += "## Summary\n\n| sent | delivered | accepted | rejected (as expected) | expired | refused by link | applied | unsettled | mean one-way delay (s) | max (s) |\n|---|---|---|---|---|---|---|---|---|---|\n";
    m += &format!(
        "| {} | {} | {} | {} ({}) | {} | {} | {} | {} | {} | {} |\n\n",
        s.sent,
        s.delivered,
        s.accepted,
        s.rejected,
        s.rejected_as_expected,
        s.expired,
        s.refused_by_link,
        s.applied,
        s.unsettled,
        opt(s.mean_one_way_delay_s),
        opt(s.max_one_way_delay_s)
    );
    let far = r
        .arrivals
        .iter()
        .filter(|a| a.within_tolerance == Some(false))
        .count();
    let far_note = if far > 0 {
        format!(
            " ({far} of them declared more than {ARRIVAL_TOLERANCE_M} m from the goal: see \"Arrivals declared\")"
        )
    } else {
        String::new()
    };
    m += &format!(
        "Goals reached (declared by the rover): {}{far_note}. Safety failures (simulator ground truth): {}. Telemetry messages received: {}; downlink duplicates dropped: {}.\n\n",
        s.goals_reached, s.safety_failures, s.telemetry_received, s.downlink_duplicates_dropped
    );
    m += "## Commands (mission times, seconds)\n\n| # | seq | command | by | sent | queued at link | radiated | attempts | received by rover | one-way delay | answer | applied | note |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
    for c in &r.commands {
        let note = c
            .reason
            .clone()
            .or(c.link_detail.clone())
            .or(c.link_outcome.clone())
            .unwrap_or_default();
        m += &format!(
            "| {} | {} | {} | {} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            c.index,
            c.seq,
            c.description,
            c.operator.as_deref().unwrap_or("-"),
            c.sent,
            opt(c.custody),
            opt(c.radiated),
            c.attempts,
            opt(c.received),
            opt(c.one_way_delay_s),
            c.status
                .clone()
                .or(c.link_outcome.clone())
                .unwrap_or_else(|| "-".into()),
            opt(c.applied),
            note.replace('|', "/")
        );
    }
    m += "\n## Predicted and observed stage times\n\nPredicted when sent, from the contact plans and light times (`shared::link::stages`: radiated at the next uplink contact, at the rover one light time later, the answer at the first downlink contact after that plus its light time). Late: observed minus predicted.\n\n| # | command | radiated: predicted / observed | at the rover: predicted / observed (late) | answer on the ground: predicted / observed (late) |\n|---|---|---|---|---|\n";
    let late = |obs: Option<f64>, pred: Option<f64>| match (obs, pred) {
        (Some(o), Some(p)) => format!("{:.1} / {o:.1} ({:+.1})", p, o - p),
        (None, Some(p)) => format!("{p:.1} / -"),
        (Some(o), None) => format!("- / {o:.1}"),
        (None, None) => "-".into(),
    };
    for c in &r.commands {
        let p = c.predicted.unwrap_or_default();
        m += &format!(
            "| {} | {} | {} | {} | {} |\n",
            c.index,
            c.description,
            late(c.radiated, p.radiated),
            late(c.received, p.at_rover),
            late(c.answered, p.answered)
        );
    }
    if !r.predictions.is_empty() {
        m += &format!(
            "\n## What the ground predicted each command would do\n\nThe rover's planner on the ground (`ground::predict`), from the newest planner state the ground had when it sent the command, with the command in force, rolled forward {REPORT_HORIZON_S:.0} s in the world model of the downlinked map; then what the rover did after applying it.\n\n| # | command | state (t, age when sent) | predicted | predicted max risk | observed |\n|---|---|---|---|---|---|\n"
        );
        for p in &r.predictions {
            m += &format!(
                "| {} | {} | t = {:.1} ({:.1} s old) | {} after {:.1} s: {} | {} | {} |\n",
                p.index,
                p.description,
                p.state_t,
                p.state_age_s,
                p.outcome,
                p.predicted_s,
                p.detail.replace('|', "/"),
                p.predicted_max_risk
                    .map_or_else(|| "-".into(), |r| format!("{r:.3}")),
                p.observed.replace('|', "/")
            );
        }
    }
    let superseded: Vec<String> = r
        .commands
        .iter()
        .filter(|c| c.rejection_code.as_deref() == Some("superseded"))
        .map(|c| format!("#{} ({})", c.index, c.description))
        .collect();
    if !superseded.is_empty() {
        m += &format!(
            "\n**Superseded**: {} arrived after a newer command of the same kind and were not applied (the newer one is in force): {}.\n",
            superseded.len(),
            superseded.join(", ")
        );
    }
    if let Some(l) = &r.link {
        m += "\n## Link\n\n| direction | offered | accepted | refused | evicted | unanswered | radiated | lost | duplicated | delivered | retransmitted | expired | acknowledged | bytes radiated |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n";
        for d in [&l.uplink, &l.downlink] {
            let c = &d.counters;
            m += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                d.direction,
                c.offered,
                c.accepted,
                c.refused,
                c.evicted,
                c.unanswered,
                c.radiated,
                c.lost,
                c.duplicated,
                c.delivered,
                c.retransmitted,
                c.expired,
                c.acked,
                c.bytes_radiated
            );
        }
        for d in [&l.uplink, &l.downlink] {
            for x in &d.dropped {
                m += &format!(
                    "\n- {}: {} {} bundles made between t = {:.1} and {:.1} s were dropped undelivered (evicted from a full queue, or expired).",
                    d.direction,
                    x.count,
                    shared::protocol::Priority::try_from(x.priority).map_or("?", |p| p.name()),
                    x.first_t,
                    x.last_t
                );
            }
        }
        m += "\n";
    }
    if let Some(f) = &r.rover_final {
        m += &format!(
            "\n## Rover at the end (newest telemetry generated; {} arrived after a newer one)\n\nMode {:?}; gamma {}, alpha {}, method {}; goal {}; journal {} records ({} accepted, {} rejected).\n",
            r.summary.telemetry_out_of_order,
            f.mode,
            f.gamma,
            f.alpha,
            f.method,
            f.goal.clone().unwrap_or_else(|| "none".into()),
            f.journal_records,
            f.accepted,
            f.rejected
        );
    }
    if !r.arrivals.is_empty() {
        m += &format!(
            "\n## Arrivals declared\n\nEach `GoalReached` of the rover against where the ground said that goal is (its survey flag, or where a view without a flag was taken; the rover's position as its event gives it). Within {ARRIVAL_TOLERANCE_M} m (the evaluation's goal tolerance) it is an arrival; further away, the rover declared a goal it had not reached (a false arrival, as the evaluation counts them).\n\n| t (s) | goal | rover at | goal at | distance (m) | verdict |\n|---|---|---|---|---|---|\n"
        );
        let xy = |p: Option<[f64; 2]>| {
            p.map_or_else(|| "-".into(), |p| format!("({:.2}, {:.2})", p[0], p[1]))
        };
        for a in &r.arrivals {
            m += &format!(
                "| {:.1} | {} | {} | {} | {} | {} |\n",
                a.t,
                a.label,
                xy(a.rover_at),
                xy(a.goal_at),
                a.distance_m
                    .map_or_else(|| "-".into(), |d| format!("{d:.2}")),
                match a.within_tolerance {
                    Some(true) => "arrived",
                    Some(false) => "**false arrival**",
                    None => "no goal position sent",
                }
            );
        }
    }
    m += "\n## Events from the rover\n\n";
    for e in &r.events {
        m += &format!("- t = {:.1} s, {}: {}\n", e.t, e.kind, e.detail);
    }
    m
}

#[cfg(test)]
mod arrival_tests {
    use super::event_position;

    #[test]
    fn the_position_of_a_goal_reached_event_is_read_back() {
        let d = "goal 'home' (3 of 3) reached: the policy's distance estimate is 5.8 steps (at x 13.42 m, y -5.24 m)";
        assert_eq!(event_position(d), Some([13.42, -5.24]));
        assert_eq!(event_position("goal 'a' reached"), None);
        assert_eq!(event_position("(at x nan m, y 1 m)"), None);
        assert_eq!(event_position("(at x 1 m, y two m)"), None);
    }
}
