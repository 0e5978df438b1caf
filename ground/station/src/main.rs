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
        /// Join the rehearsal whose run directory this is (its run.json).
        #[arg(long)]
        run: Option<PathBuf>,
        /// The link's ground-side endpoint, e.g. tcp/127.0.0.1:7447.
        #[arg(long)]
        connect: Option<String>,
        #[arg(long)]
        mission: Option<String>,
        /// The ground's key file (`ground.keys`: `command` and `hop`).
        #[arg(long)]
        key_file: Option<PathBuf>,
        /// Mission clock epoch, Unix ms (with --mission-start and --time-scale).
        #[arg(long)]
        clock_epoch_ms: Option<i64>,
        #[arg(long, default_value_t = 0.0)]
        mission_start: f64,
        #[arg(long, default_value_t = 1.0)]
        time_scale: f64,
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
    /// Open a recording (logs/<run>/recording.mcap) in the console, with a time slider.
    Replay {
        /// The MCAP file written by the ground.
        file: PathBuf,
        #[command(flatten)]
        window: WindowArgs,
    },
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
            run,
            connect,
            mission,
            key_file,
            clock_epoch_ms,
            mission_start,
            time_scale,
            offline,
            window,
        }) => {
            let clock = match clock_epoch_ms {
                Some(e) => Some(
                    shared::clock::MissionClock::new(e, mission_start, time_scale)
                        .map_err(|e| anyhow::anyhow!("mission clock: {e}"))?,
                ),
                None => None,
            };
            (
                Join {
                    run,
                    connect,
                    mission,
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
        }) => run(&RehearseOptions {
            scenario,
            out,
            time_scale,
            full_duration,
            lockstep: lockstep.then(|| seed.unwrap_or(1)),
        })
        .map(|(r, _)| {
            if r.summary.unsettled > 0 {
                eprintln!(
                    "ground: {} command(s) did not settle; see the report",
                    r.summary.unsettled
                );
            }
        }),
        Some(Sub::Predict(opts)) => ground::predict_report::run(&opts)
        .map(|s| {
            println!(
                "{} planner state(s): the ground's cycle is the rover's decision bit for bit in {}; outputs in {}",
                s.states,
                s.identical,
                s.out.display()
            );
        }),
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
