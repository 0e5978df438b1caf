//! The operator console (eframe/egui): map, goal library, risk controls with the safe-set
//! preview, command queue, link panel, plots, event log and camera, over a live ground
//! station or a recording being replayed.
//!
//! [`state::ConsoleState`] holds everything shown and all derived views (tested without
//! a window); [`app::ConsoleApp`] draws it; [`backend::Backend`] is where data comes from
//! and commands go ([`backend::LiveBackend`] on the ground network,
//! [`backend::ReplayBackend`] for an MCAP recording).

pub mod app;
pub mod assets;
pub mod backend;
pub mod prediction;
pub mod server_backend;
pub mod state;

pub use app::{ConsoleApp, OtherRover, ScreenshotPlan, run_native};
pub use backend::{Backend, LiveBackend, ReplayBackend};
pub use server_backend::ServerBackend;
pub use state::ConsoleState;

/// Builds the console's initial state: the scenario's terrain and goals and any goal
/// directories. Problems with individual goal files are reported in the event log.
pub fn initial_state(
    scenario: Option<&std::path::Path>,
    goal_dirs: &[std::path::PathBuf],
) -> anyhow::Result<ConsoleState> {
    let mut st = ConsoleState::new();
    if let Some(p) = scenario {
        let a = assets::load_scenario(p)?;
        st.terrain = a.terrain;
        st.goals.extend(a.goals);
        st.keep_out.zones = a.keep_out;
        st.rover = shared::scenario::Scenario::load(p)?.scenario.rover;
        st.note(format!("scenario '{}' loaded from {}", a.name, p.display()));
    }
    for d in goal_dirs {
        let (goals, problems) = assets::load_goal_dir(d)?;
        for g in goals {
            if !st.goals.iter().any(|e| e.label == g.label) {
                st.goals.push(g);
            }
        }
        for p in problems {
            let now = st.now;
            st.note_error(now, format!("goal image skipped: {p}"));
        }
    }
    Ok(st)
}

/// How the live console joins a mission.
#[derive(Debug, Clone, Default)]
pub struct Join {
    /// A rehearsal's run directory (its `run.json`).
    pub run: Option<std::path::PathBuf>,
    pub connect: Option<String>,
    pub mission: Option<String>,
    pub rover: Option<String>,
    pub key_file: Option<std::path::PathBuf>,
    pub clock: Option<shared::clock::MissionClock>,
}

/// The newest `logs/*/run.json` (a rehearsal that may be running).
pub fn newest_run(logs: &std::path::Path) -> Option<std::path::PathBuf> {
    let mut best: Option<(std::time::SystemTime, std::path::PathBuf)> = None;
    for e in std::fs::read_dir(logs).ok()?.flatten() {
        let p = e.path().join("run.json");
        if let Ok(m) = std::fs::metadata(&p).and_then(|m| m.modified())
            && best.as_ref().is_none_or(|(t, _)| m > *t)
        {
            best = Some((m, e.path()));
        }
    }
    best.map(|(_, p)| p)
}

/// The rovers of a fleet rehearsal's run directory (no `run.json` of its own, one
/// sub-directory with a `run.json` per rover), by name; `None` for anything else.
pub fn fleet_runs(dir: &std::path::Path) -> Option<Vec<(String, std::path::PathBuf)>> {
    if dir.join("run.json").is_file() {
        return None;
    }
    let mut rovers: Vec<(String, std::path::PathBuf)> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("run.json").is_file())
        .filter_map(|p| Some((p.file_name()?.to_str()?.to_string(), p)))
        .collect();
    rovers.sort();
    (!rovers.is_empty()).then_some(rovers)
}

/// Connects a station as `join` says; returns it with a title line and the scenario the
/// run used (if known).
pub fn join_live(
    join: &Join,
) -> anyhow::Result<(crate::station::Station, String, Option<std::path::PathBuf>)> {
    use anyhow::Context;
    let (mission, rover, endpoint, key_file, clock, scenario) = match &join.run {
        Some(dir) => {
            let p = dir.join("run.json");
            let text = std::fs::read_to_string(&p).with_context(|| {
                format!(
                    "reading {} (is it a rehearsal's run directory?)",
                    p.display()
                )
            })?;
            let info: crate::rehearse::RunInfo = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a run description", p.display()))?;
            (
                join.mission.clone().unwrap_or(info.mission),
                join.rover.clone().unwrap_or(info.rover),
                join.connect.clone().unwrap_or(info.ground_endpoint),
                join.key_file.clone().unwrap_or(info.key_file),
                join.clock.unwrap_or(info.clock),
                Some(info.scenario),
            )
        }
        None => {
            let need = |v: Option<String>, flag: &str| {
                v.ok_or_else(|| anyhow::anyhow!("joining without --run needs {flag}"))
            };
            (
                need(join.mission.clone(), "--mission")?,
                join.rover
                    .clone()
                    .unwrap_or_else(|| shared::protocol::keys::DEFAULT_ROVER.to_string()),
                need(join.connect.clone(), "--connect")?,
                join.key_file
                    .clone()
                    .ok_or_else(|| anyhow::anyhow!("joining without --run needs --key-file"))?,
                join.clock.ok_or_else(|| {
                    anyhow::anyhow!(
                        "joining without --run needs the mission clock (--clock-epoch-ms, --mission-start, --time-scale)"
                    )
                })?,
                None,
            )
        }
    };
    let key = shared::protocol::Keyring::load(&key_file)
        .map_err(|e| anyhow::anyhow!("ground key file: {e}"))?;
    let session = transport::open_session(&transport::Endpoints {
        connect: vec![endpoint.clone()],
        ..Default::default()
    })?;
    let keys = shared::protocol::keys::Keys::for_rover(&mission, &rover)?;
    let st = crate::station::Station::new(session, &keys, key, clock)?;
    Ok((st, format!("live: {} via {endpoint}", keys.root), scenario))
}

/// `ground rehearse SCENARIO --gui`: starts the rehearsal's link and rover and opens the
/// console on it instead of running the script; closing the console ends the rehearsal
/// and writes its report and recordings.
pub fn rehearse_gui(
    opts: &crate::rehearse::RehearseOptions,
    goal_dirs: &[std::path::PathBuf],
    screenshot: Option<ScreenshotPlan>,
    size: [f32; 2],
) -> anyhow::Result<Option<(bool, String)>> {
    let mut st = initial_state(Some(&opts.scenario), goal_dirs)?;
    let r = crate::rehearse::start(opts)?;
    let crate::rehearse::Started {
        children,
        station,
        clock,
        run_dir,
        mission,
        scenario,
        time_scale,
        wall0,
        ground_endpoint,
        ..
    } = r;
    st.note(format!(
        "rehearsal running: link and rover up; run directory {}",
        run_dir.display()
    ));
    let label = format!("live rehearsal: mission {mission} via {ground_endpoint}");
    let backend = LiveBackend::new(station, label).on_close(Box::new(move |s| {
        if let Err(e) = crate::rehearse::finish_station(
            s,
            children,
            &clock,
            &run_dir,
            &mission,
            &scenario,
            time_scale,
            wall0,
            "the operator closed the console".into(),
            None,
        ) {
            eprintln!("ground: error: {e:#}");
        }
    }));
    let mut app = ConsoleApp::new(st, Box::new(backend));
    app.screenshot = screenshot;
    run_native(app, "RGD console (rehearsal)", size)
}
