//! The ground station. See `ground --help`.

use std::path::PathBuf;

use clap::{Args as ClapArgs, Parser, Subcommand};
use ground::console::{self, ConsoleApp, Join, ScreenshotPlan};
use ground::rehearse::{RehearseOptions, run};

/// Ground segment of the risk-guided diffusion rover. Without a subcommand it opens the
/// operator console (`ground gui`).
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    command: Option<Sub>,
}

/// Options of every console window.
#[derive(ClapArgs, Debug, Clone, Default)]
struct WindowArgs {
    /// Scenario whose terrain and goal images the console shows.
    #[arg(long)]
    scenario: Option<PathBuf>,
    /// A directory of goal images (PNG) for the goal library (repeatable).
    #[arg(long = "goals")]
    goals: Vec<PathBuf>,
    /// Window size in points, WIDTHxHEIGHT.
    #[arg(long, default_value = "1600x1000")]
    size: String,
    /// Take a screenshot of the window into this PNG file, then close (tests, figures).
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// Wall seconds to wait before the screenshot.
    #[arg(long, default_value_t = 1.0)]
    screenshot_after_s: f64,
}

#[derive(Subcommand, Debug)]
enum Sub {
    /// Run a whole mission on loopback: link, rover and the scripted ground timeline.
    Rehearse {
        /// Scenario file (scenarios/*.toml), or a fleet file (a `[fleet]` of several
        /// rovers on one link, e.g. scenarios/two-rovers.toml).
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
        /// Lock-step: the link, the rover and the ground advance on a simulated clock that
        /// the rehearsal drives (no wall-clock pacing; a slow cycle takes as long as it
        /// takes), every random source seeded from the scenario and --seed: two runs give
        /// the same report (apart from its "wall" figures) and the same decisions.
        #[arg(long, conflicts_with_all = ["gui", "time_scale"])]
        lockstep: bool,
        /// Seed of the rehearsal's random sources (with --lockstep; default 1).
        #[arg(long, requires = "lockstep")]
        seed: Option<u64>,
        /// Open the operator console on the live rehearsal instead of running the script.
        #[arg(long)]
        gui: bool,
        #[command(flatten)]
        window: WindowArgs,
    },
    /// The operator console on a live mission (default: the newest rehearsal in logs/).
    Gui {
        /// Join the rehearsal whose run directory this is (its run.json; a fleet
        /// rehearsal's directory: every rover, switched in the top bar).
        #[arg(long)]
        run: Option<PathBuf>,
        /// Join a ground command server (its --listen endpoint) instead of the link: the
        /// server signs and radiates, every console sees its queue (needs --operator).
        /// Repeatable with one --rover each: one console over several rovers' servers.
        #[arg(long, conflicts_with_all = ["run", "connect", "key_file"])]
        server: Vec<String>,
        /// The operator this console acts as (with --server).
        #[arg(long, requires = "server")]
        operator: Option<String>,
        /// A Zenoh configuration file for the console's session (with --server).
        #[arg(long, requires = "server")]
        zenoh_config: Option<PathBuf>,
        /// The link's ground-side endpoint, e.g. tcp/127.0.0.1:7447.
        #[arg(long)]
        connect: Option<String>,
        #[arg(long)]
        mission: Option<String>,
        /// The rover to command (default: the run's, or `rover`); with several --server,
        /// one per server, in the same order.
        #[arg(long)]
        rover: Vec<String>,
        /// The ground site whose server to join (with --server).
        #[arg(long, default_value = shared::protocol::keys::DEFAULT_SITE)]
        site: String,
        /// The ground's key file (`ground.keys`: `command` and `hop`).
        #[arg(long)]
        key_file: Option<PathBuf>,
        #[command(flatten)]
        clock: ClockArgs,
        /// Do not join anything: show the scenario and goals only.
        #[arg(long)]
        offline: bool,
        #[command(flatten)]
        window: WindowArgs,
    },
    /// Predict from the planner states in a recording: each state's cycle re-planned and
    /// compared with the rover's decision, the next minutes predicted and compared with
    /// what the rover did, and a gamma sweep (prediction.csv, check.csv, gamma.png,
    /// summary.md in --out).
    Predict(ground::predict_report::PredictOptions),
    /// The ground command server of one site: holds the mission's command queue, the
    /// uplink sequence (journaled), every command's stages and the telemetry archive;
    /// consoles and scripted operations are its clients (`ground ops`). Prints what it
    /// restored from its journal as one JSON line, then serves until Ctrl-C.
    Serve(ServeArgs),
    /// A client of a ground command server: submit, approve, cancel, or show its state.
    /// Prints the server's answer as JSON.
    Ops(OpsArgs),
    /// Open a recording (logs/<run>/recording.mcap) in the console, with a time slider.
    Replay {
        /// The MCAP file written by the ground.
        file: PathBuf,
        #[command(flatten)]
        window: WindowArgs,
    },
}

/// Mission clock options.
#[derive(ClapArgs, Debug, Clone)]
struct ClockArgs {
    /// Mission clock epoch, Unix ms (with --mission-start and --time-scale).
    #[arg(long)]
    clock_epoch_ms: Option<i64>,
    #[arg(long, default_value_t = 0.0)]
    mission_start: f64,
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
}

impl ClockArgs {
    /// The clock these options give (`None` without --clock-epoch-ms).
    fn mission_clock(&self) -> anyhow::Result<Option<shared::clock::MissionClock>> {
        self.clock_epoch_ms
            .map(|e| {
                shared::clock::MissionClock::new(e, self.mission_start, self.time_scale)
                    .map_err(|e| anyhow::anyhow!("mission clock: {e}"))
            })
            .transpose()
    }
}

#[derive(ClapArgs, Debug)]
struct ServeArgs {
    /// Take mission, link endpoint, key file and clock from a rehearsal's run directory
    /// (its run.json); the flags below override it.
    #[arg(long)]
    run: Option<PathBuf>,
    #[arg(long)]
    mission: Option<String>,
    /// The rover this server commands (default: the run's, or `rover`). One server per
    /// rover: each has its own queue, sequence, journal and archive.
    #[arg(long)]
    rover: Option<String>,
    /// This ground site's name (default `main`): its request, state and feed keys are
    /// `rgd/<mission>/<rover>/ground/<site>/...`. A backup site runs its own server
    /// under another name.
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_SITE)]
    site: String,
    /// Another ground site of the mission whose archive fills this one's (what this
    /// site missed, during a partition or before it started); repeatable.
    #[arg(long)]
    peer_site: Vec<String>,
    /// The link's ground-side endpoint (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Where clients (consoles, `ground ops`) connect, e.g. tcp/127.0.0.1:7460
    /// (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// A Zenoh configuration file (JSON5) for the server's session.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// The ground's key file (`ground.keys`).
    #[arg(long)]
    key_file: Option<PathBuf>,
    /// The server's state directory (journal `server.bin`, archive `archive.bin`).
    #[arg(long)]
    state_dir: PathBuf,
    /// The mission's command policy (TOML: operators, gamma_limit, escape_limit,
    /// keep_out_clear, mode_change); default: any operator, gamma above 0.7, escape
    /// ceiling above 0.9, dropping a keep-out zone, start or resume while driving or
    /// safe-stopped are hazardous.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// First uplink sequence number of a fresh journal (default: the Unix time in ms).
    #[arg(long)]
    first_seq: Option<u64>,
    #[command(flatten)]
    clock: ClockArgs,
}

#[derive(ClapArgs, Debug)]
struct OpsArgs {
    /// The server's endpoint (its --listen), repeatable.
    #[arg(long)]
    connect: Vec<String>,
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_MISSION)]
    mission: String,
    /// The rover whose server to ask.
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_ROVER)]
    rover: String,
    /// The ground site whose server to ask.
    #[arg(long, default_value = shared::protocol::keys::DEFAULT_SITE)]
    site: String,
    /// Seconds to wait for the server's answer.
    #[arg(long, default_value_t = 10.0)]
    timeout_s: f64,
    #[command(subcommand)]
    op: Op,
}

#[derive(Subcommand, Debug)]
enum Op {
    /// Queue a command (exactly one of the command options).
    Submit(SubmitArgs),
    /// Approve a hazardous request (a second operator: not its submitter).
    Approve {
        #[arg(long)]
        operator: String,
        request: u64,
    },
    /// Withdraw a request awaiting approval.
    Cancel {
        #[arg(long)]
        operator: String,
        request: u64,
    },
    /// The server's queue, stages and the newest telemetry.
    State,
    /// Take the uplink authority for this site (a backup site taking over): its
    /// sequence jumps past every number it knows of, so that after its first command the
    /// rover refuses the old site's as older than its anti-replay window.
    Takeover {
        #[arg(long)]
        operator: String,
    },
}

#[derive(ClapArgs, Debug)]
#[command(group(clap::ArgGroup::new("what").required(true).args(["mode", "gamma", "goal", "keep_out", "clear_keep_out", "command_json"])))]
struct SubmitArgs {
    #[arg(long)]
    operator: String,
    /// start | pause | safe-stop | resume
    #[arg(long)]
    mode: Option<String>,
    /// Risk settings: the protocol's defaults with this gamma (and --escape-gamma).
    #[arg(long)]
    gamma: Option<f64>,
    /// Escape ceiling with --gamma, or `never`.
    #[arg(long, requires = "gamma")]
    escape_gamma: Option<String>,
    /// A goal image (PNG) ...
    #[arg(long)]
    goal: Option<PathBuf>,
    /// ... and its label (default: the file's stem).
    #[arg(long, requires = "goal")]
    label: Option<String>,
    /// Keep-out zones: a JSON file holding a list of {name, polygon, expires_at}.
    #[arg(long)]
    keep_out: Option<PathBuf>,
    /// Clear every keep-out zone.
    #[arg(long)]
    clear_keep_out: bool,
    /// Any command as JSON (the protocol's `Command`, tagged by `type`).
    #[arg(long)]
    command_json: Option<String>,
    /// The bundle's lifetime, mission seconds (default one day).
    #[arg(long)]
    life_s: Option<f64>,
}

fn submitted_command(a: &SubmitArgs) -> anyhow::Result<shared::protocol::Command> {
    use anyhow::Context;
    use shared::protocol::{Command, GoalImage, ModeCommand, RiskSettings};
    if let Some(m) = &a.mode {
        let mode = match m.as_str() {
            "start" => ModeCommand::Start,
            "pause" => ModeCommand::Pause,
            "safe-stop" | "safe_stop" => ModeCommand::SafeStop,
            "resume" => ModeCommand::Resume,
            other => anyhow::bail!("--mode '{other}': expected start, pause, safe-stop or resume"),
        };
        return Ok(Command::Mode { mode });
    }
    if let Some(g) = a.gamma {
        let escape_gamma = match a.escape_gamma.as_deref() {
            None => shared::protocol::RiskSettings::default().escape_gamma,
            Some("never") => None,
            Some(v) => Some(
                v.parse::<f64>()
                    .map_err(|_| anyhow::anyhow!("--escape-gamma '{v}': a number or `never`"))?,
            ),
        };
        return Ok(Command::RiskSettings {
            settings: RiskSettings {
                gamma: g,
                escape_gamma,
                ..RiskSettings::default()
            },
        });
    }
    if let Some(p) = &a.goal {
        let png = std::fs::read(p).with_context(|| format!("--goal {}", p.display()))?;
        let label = a.label.clone().unwrap_or_else(|| {
            p.file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| "goal".into())
        });
        return Ok(Command::Goal {
            goal: GoalImage {
                label,
                png,
                at: None,
            },
        });
    }
    if let Some(p) = &a.keep_out {
        let text =
            std::fs::read_to_string(p).with_context(|| format!("--keep-out {}", p.display()))?;
        let zones = serde_json::from_str(&text)
            .with_context(|| format!("--keep-out {}: not a JSON list of zones", p.display()))?;
        return Ok(Command::KeepOut { zones });
    }
    if a.clear_keep_out {
        return Ok(Command::KeepOut { zones: Vec::new() });
    }
    if let Some(j) = &a.command_json {
        return serde_json::from_str(j).context("--command-json: not a command");
    }
    anyhow::bail!(
        "say what to submit (--mode, --gamma, --goal, --keep-out, --clear-keep-out or --command-json)"
    )
}

fn serve(a: ServeArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let info: Option<ground::rehearse::RunInfo> = match &a.run {
        Some(dir) => {
            let p = dir.join("run.json");
            let text =
                std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
            Some(
                serde_json::from_str(&text)
                    .with_context(|| format!("{} is not a run description", p.display()))?,
            )
        }
        None => None,
    };
    let mission = a
        .mission
        .or_else(|| info.as_ref().map(|i| i.mission.clone()))
        .unwrap_or_else(|| shared::protocol::keys::DEFAULT_MISSION.to_string());
    let rover = a
        .rover
        .or_else(|| info.as_ref().map(|i| i.rover.clone()))
        .unwrap_or_else(|| shared::protocol::keys::DEFAULT_ROVER.to_string());
    let connect = if a.connect.is_empty() {
        info.as_ref()
            .map(|i| vec![i.ground_endpoint.clone()])
            .unwrap_or_default()
    } else {
        a.connect
    };
    let key_file = a
        .key_file
        .or_else(|| info.as_ref().map(|i| i.key_file.clone()))
        .ok_or_else(|| anyhow::anyhow!("ground serve needs --key-file (or --run)"))?;
    let clock = match (a.clock.mission_clock()?, &info) {
        (Some(c), _) => c,
        (None, Some(i)) => i.clock,
        (None, None) => anyhow::bail!(
            "ground serve needs the mission clock (--clock-epoch-ms, --mission-start, --time-scale) or --run"
        ),
    };
    let policy = match &a.policy {
        Some(p) => ground::server::policy::Policy::load(p)?,
        None => ground::server::policy::Policy::default(),
    };
    let opts = ground::server::ServeOptions {
        mission,
        rover,
        site: a.site,
        peers: a.peer_site,
        connect,
        listen: a.listen,
        zenoh_config: a.zenoh_config,
        key_file,
        state_dir: a.state_dir,
        policy,
        clock,
        first_seq: a.first_seq,
    };
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::Relaxed))?;
    ground::server::serve(&opts, &stop)
}

fn ops(a: OpsArgs) -> anyhow::Result<()> {
    use std::time::Duration;
    if !(a.timeout_s.is_finite() && a.timeout_s > 0.0 && a.timeout_s <= 3600.0) {
        anyhow::bail!("--timeout-s must be in (0, 3600], got {}", a.timeout_s);
    }
    if a.connect.is_empty() && a.zenoh_config.is_none() {
        anyhow::bail!("ground ops needs the server's endpoint (--connect) or --zenoh-config");
    }
    let t = Duration::from_secs_f64(a.timeout_s);
    let keys = shared::protocol::keys::Keys::for_rover(&a.mission, &a.rover)?.site(&a.site)?;
    let c = ground::server::client::Client::connect(&a.connect, a.zenoh_config.clone(), &keys)?;
    let out = match &a.op {
        Op::Submit(s) => {
            let command = submitted_command(s)?;
            serde_json::to_string_pretty(&c.submit(&s.operator, command, s.life_s, t)?)?
        }
        Op::Approve { operator, request } => {
            serde_json::to_string_pretty(&c.approve(operator, *request, t)?)?
        }
        Op::Cancel { operator, request } => {
            serde_json::to_string_pretty(&c.cancel(operator, *request, t)?)?
        }
        Op::State => serde_json::to_string_pretty(&c.state(t)?)?,
        Op::Takeover { operator } => serde_json::to_string_pretty(&c.takeover(operator, t)?)?,
    };
    println!("{out}");
    c.close();
    Ok(())
}

fn parse_size(s: &str) -> anyhow::Result<[f32; 2]> {
    let bad = || anyhow::anyhow!("--size: '{s}' is not WIDTHxHEIGHT (e.g. 1600x1000)");
    let (w, h) = s.split_once('x').ok_or_else(bad)?;
    let w: f32 = w.trim().parse().map_err(|_| bad())?;
    let h: f32 = h.trim().parse().map_err(|_| bad())?;
    if !(200.0..=8000.0).contains(&w) || !(200.0..=8000.0).contains(&h) {
        anyhow::bail!("--size: {w}x{h} is outside 200..=8000 points per side");
    }
    Ok([w, h])
}

fn plan(w: &WindowArgs) -> Option<ScreenshotPlan> {
    w.screenshot.clone().map(|path| ScreenshotPlan {
        path,
        after_frames: 3,
        after_s: w.screenshot_after_s,
    })
}

fn report_shot(r: Option<(bool, String)>, wanted: bool) -> anyhow::Result<()> {
    match r {
        Some((false, e)) => anyhow::bail!("{e}"),
        None if wanted => anyhow::bail!("the window closed before the screenshot was taken"),
        _ => Ok(()),
    }
}

fn gui(sub: Option<Sub>) -> anyhow::Result<()> {
    let (join, offline, w) = match sub {
        Some(Sub::Gui {
            server,
            operator,
            zenoh_config,
            mission,
            rover,
            site,
            window,
            ..
        }) if !server.is_empty() => {
            let operator =
                operator.ok_or_else(|| anyhow::anyhow!("--server needs --operator NAME"))?;
            let mission =
                mission.unwrap_or_else(|| shared::protocol::keys::DEFAULT_MISSION.to_string());
            let rovers = match (server.len(), rover.len()) {
                (1, 0) => vec![shared::protocol::keys::DEFAULT_ROVER.to_string()],
                (s, r) if s == r => rover,
                (s, r) => anyhow::bail!(
                    "{s} --server but {r} --rover: name one rover per server, in the same order"
                ),
            };
            let size = parse_size(&window.size)?;
            let mut others = Vec::new();
            for (ep, name) in server.iter().zip(&rovers) {
                let keys = shared::protocol::keys::Keys::for_rover(&mission, name)?.site(&site)?;
                let backend = console::ServerBackend::join(
                    std::slice::from_ref(ep),
                    zenoh_config.clone(),
                    &keys,
                    &operator,
                )?;
                others.push(console::OtherRover {
                    name: name.clone(),
                    state: console::initial_state(window.scenario.as_deref(), &window.goals)?,
                    backend: Box::new(backend),
                });
            }
            let mut app = if others.len() == 1 {
                let o = others.remove(0);
                ConsoleApp::new(o.state, o.backend)
            } else {
                ConsoleApp::fleet(others)?
            };
            app.screenshot = plan(&window);
            let r = console::run_native(app, "RGD operator console (ground server)", size)?;
            return report_shot(r, window.screenshot.is_some());
        }
        Some(Sub::Gui {
            run,
            connect,
            mission,
            rover,
            key_file,
            clock,
            offline,
            window,
            ..
        }) => {
            let clock = clock.mission_clock()?;
            if rover.len() > 1 {
                anyhow::bail!(
                    "several --rover need one --server each (or --run on a fleet rehearsal's directory)"
                );
            }
            (
                Join {
                    run,
                    connect,
                    mission,
                    rover: rover.into_iter().next(),
                    key_file,
                    clock,
                },
                offline,
                window,
            )
        }
        _ => (Join::default(), false, WindowArgs::default()),
    };
    let size = parse_size(if w.size.is_empty() {
        "1600x1000"
    } else {
        &w.size
    })?;
    let mut join = join;
    if !offline && join.run.is_none() && join.connect.is_none() {
        join.run = console::newest_run(std::path::Path::new("logs"));
    }
    // A fleet rehearsal's run directory: one console over every rover, switched in the
    // top bar.
    if let Some(dir) = join.run.clone()
        && !offline
        && let Some(rovers) = console::fleet_runs(&dir)
    {
        let mut others = Vec::new();
        for (name, rdir) in rovers {
            let j = console::Join {
                run: Some(rdir),
                ..Default::default()
            };
            let (station, label, scenario) = console::join_live(&j)?;
            let sc = w.scenario.clone().or(scenario);
            others.push(console::OtherRover {
                name,
                state: console::initial_state(sc.as_deref(), &w.goals)?,
                backend: Box::new(console::LiveBackend::new(station, label)),
            });
        }
        let mut app = ConsoleApp::fleet(others)?;
        app.screenshot = plan(&w);
        let r = console::run_native(app, "RGD operator console (fleet)", size)?;
        return report_shot(r, w.screenshot.is_some());
    }
    let joined = if offline || (join.run.is_none() && join.connect.is_none()) {
        None
    } else {
        Some(console::join_live(&join)?)
    };
    let scenario = w
        .scenario
        .clone()
        .or_else(|| joined.as_ref().and_then(|j| j.2.clone()));
    let st = console::initial_state(scenario.as_deref(), &w.goals)?;
    let backend: Box<dyn console::Backend> = match joined {
        Some((station, label, _)) => Box::new(console::LiveBackend::new(station, label)),
        None => Box::new(console::backend::OfflineBackend::new(if offline {
            "--offline".to_string()
        } else {
            "no rehearsal found in logs/; use --run DIR or --connect".to_string()
        })),
    };
    let mut app = ConsoleApp::new(st, backend);
    app.screenshot = plan(&w);
    let r = console::run_native(app, "RGD operator console", size)?;
    report_shot(r, w.screenshot.is_some())
}

fn main() {
    transport::logging::init("warn");
    let args = Args::parse();
    let result = match args.command {
        Some(Sub::Rehearse {
            scenario,
            out,
            time_scale,
            full_duration,
            gui: true,
            window,
            ..
        }) => parse_size(&window.size).and_then(|size| {
            if ground::fleet::is_fleet(&scenario) {
                anyhow::bail!(
                    "{} is a fleet file: `ground rehearse` runs it without --gui; join one rover's console with `ground gui --run RUN_DIR/<rover>`",
                    scenario.display()
                );
            }
            let opts = RehearseOptions {
                scenario,
                out,
                time_scale,
                full_duration,
                lockstep: None,
            };
            let r = console::rehearse_gui(&opts, &window.goals, plan(&window), size)?;
            report_shot(r, window.screenshot.is_some())
        }),
        Some(Sub::Rehearse {
            scenario,
            out,
            time_scale,
            full_duration,
            gui: false,
            lockstep,
            seed,
            ..
        }) => {
            let opts = RehearseOptions {
                scenario: scenario.clone(),
                out,
                time_scale,
                full_duration,
                lockstep: lockstep.then(|| seed.unwrap_or(1)),
            };
            // One rover, a fleet of rovers on one link, or two ground sites.
            let unsettled = if ground::sites::is_sites(&scenario) {
                ground::sites::run(&scenario, &opts).map(|_| 0)
            } else if ground::fleet::is_fleet(&scenario) {
                ground::fleet::run(&scenario, &opts)
                    .map(|(r, _)| r.rovers.iter().map(|v| v.summary.unsettled).sum())
            } else {
                run(&opts).map(|(r, _)| r.summary.unsettled)
            };
            unsettled.map(|n| {
                if n > 0 {
                    eprintln!("ground: {n} command(s) did not settle; see the report");
                }
            })
        }
        Some(Sub::Predict(opts)) => ground::predict_report::run(&opts)
        .map(|s| {
            println!(
                "{} planner state(s): the ground's cycle is the rover's decision bit for bit in {}; outputs in {}",
                s.states,
                s.identical,
                s.out.display()
            );
        }),
        Some(Sub::Serve(a)) => serve(a),
        Some(Sub::Ops(a)) => ops(a),
        Some(Sub::Replay { file, window }) => (|| {
            let size = parse_size(&window.size)?;
            let replay = console::ReplayBackend::open(&file)?;
            let mut st = console::initial_state(window.scenario.as_deref(), &window.goals)?;
            st.note(format!(
                "replaying {} ({} messages)",
                file.display(),
                replay.len()
            ));
            let mut app = ConsoleApp::new(st, Box::new(replay));
            app.screenshot = plan(&window);
            let r = console::run_native(app, "RGD console (replay)", size)?;
            report_shot(r, window.screenshot.is_some())
        })(),
        other => gui(other),
    };
    if let Err(e) = result {
        eprintln!("ground: error: {e:#}");
        std::process::exit(1);
    }
}
