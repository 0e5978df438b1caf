//! The rover process with its autonomy (a simulated world, System 1 through ONNX
//! Runtime, System 2, guided sampling) behind the real link, commanded over Zenoh.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;
use std::time::Duration;

use shared::protocol::{Command, EventKind, GoalImage, ModeCommand, RoverMode};
use system_tests::{Mission, simple_profile, wait_for};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(name)
}

/// The goal image of trial 0 of a fixture world (rendered from the goal pose, flag in view).
fn goal_of(world: &str) -> GoalImage {
    let w = sim::World::load(&fixture(world)).unwrap();
    let trial = w.trial(0).unwrap();
    let img = w.goal_image(&trial).unwrap();
    GoalImage {
        label: "flag".into(),
        png: img.encode_png().unwrap(),
        at: None,
    }
}

fn rover_args(world: &str) -> Vec<String> {
    vec![
        "--scenario".into(),
        fixture(world).display().to_string(),
        "--telemetry-period-s".into(),
        "0.5".into(),
    ]
}

fn moved(st: &ground::station::Station, from: [f64; 2]) -> f64 {
    st.heard
        .telemetry
        .last()
        .map_or(0.0, |t| (t.pose.x - from[0]).hypot(t.pose.y - from[1]))
}

/// Starts a mission on open ground over a link that is always up, sends the fixture's
/// goal and `start`, and waits until both are applied and the rover has driven
/// `metres` from its start (2, 6).
fn drive_off(name: &str, args: Vec<String>, metres: f64) -> (Mission, ground::station::Station) {
    let m = Mission::start_with(
        name,
        &simple_profile((0.0, 1e9), (0.0, 1e9), 0.2, 0.0, 0.0),
        2.0,
        args,
    );
    let mut st = m.station();
    let g = st.send_command(
        Command::Goal {
            goal: goal_of("drive-open.toml"),
        },
        3600.0,
    );
    let s = st.send_command(
        Command::Mode {
            mode: ModeCommand::Start,
        },
        3600.0,
    );
    // Every command answer arrives (accepted, then applied).
    assert!(
        wait_for(&mut st, Duration::from_secs(60), |s2| s2.commands[g]
            .applied
            .is_some()
            && s2.commands[s].applied.is_some()),
        "goal and start never applied; see {}",
        m.dir.display()
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(60), |s2| moved(s2, [2.0, 6.0])
            > metres),
        "the rover did not drive; last telemetry {:?}; see {}",
        st.heard.telemetry.last().map(|t| (t.mode, t.pose)),
        m.dir.display()
    );
    (m, st)
}

#[test]
fn restarted_rover_resumes_its_journaled_goal_where_it_stood() {
    // It drives: the pose moves at least 1 m from the start.
    let (mut m, mut st) = drive_off("autonomy_restart", rover_args("drive-open.toml"), 1.0);
    let before = st.heard.telemetry.last().unwrap().pose;
    m.kill_rover();
    let n_before = st.heard.telemetry.len();
    m.start_rover();
    // After the restart: telemetry from the new process (uptime restarts), with the
    // journaled goal, still driving, from where it stood (not from the start).
    assert!(
        wait_for(&mut st, Duration::from_secs(60), |s2| s2.heard.telemetry
            [n_before.min(s2.heard.telemetry.len())..]
            .iter()
            .any(|t| t.health.uptime_s < 30.0 && !t.executed.is_empty())),
        "no planning telemetry after the restart; see {}",
        m.dir.display()
    );
    let t = st.heard.telemetry[n_before..]
        .iter()
        .find(|t| !t.executed.is_empty())
        .unwrap();
    assert_eq!(t.mode, RoverMode::Driving);
    assert_eq!(t.goal.as_ref().map(|g| g.label.as_str()), Some("flag"));
    let jump = (t.pose.x - before.x).hypot(t.pose.y - before.y);
    assert!(
        jump < 1.0,
        "restarted at ({:.2}, {:.2}), it stood at ({:.2}, {:.2})",
        t.pose.x,
        t.pose.y,
        before.x,
        before.y
    );
    assert!(
        st.heard
            .events
            .iter()
            .any(|(_, e)| e.kind == EventKind::Started && e.detail.contains("restarted")),
        "no restart event"
    );
}

#[test]
fn a_rover_on_a_tight_downlink_budget_thins_what_it_sends_and_keeps_every_answer() {
    let mut args = rover_args("drive-open.toml");
    args.extend(
        ["--downlink-budget-bps", "4000", "--bulk-period-s", "2"]
            .iter()
            .map(|s| s.to_string()),
    );
    let (_m, st) = drive_off("autonomy_budget", args, 1.5);
    let driving: Vec<_> = st
        .heard
        .telemetry
        .iter()
        .filter(|t| !t.executed.is_empty())
        .collect();
    assert!(!driving.is_empty(), "no planning telemetry");
    // 4000 bit/s cannot carry 2 telemetry messages a second with their sampled
    // trajectories: they are thinned, and the rover says so in its health.
    assert!(
        driving.iter().any(|t| t.samples.is_empty()),
        "no telemetry was thinned"
    );
    let last = st.heard.telemetry.last().unwrap();
    assert!(last.health.thinned > 0, "{:?}", last.health);
    // Bulk has 30 % of the 4000 bit/s: of a camera frame and a risk map every 2 s,
    // (almost) none came.
    let bulk = st
        .heard
        .arrivals
        .iter()
        .filter(|a| a.3 == shared::protocol::Priority::Bulk)
        .count();
    let span = last.health.uptime_s;
    assert!(
        (bulk as f64) < 0.1 * span,
        "{bulk} bulk messages in {span:.0} s of uptime"
    );
    assert!(
        st.heard
            .events
            .iter()
            .any(|(_, e)| e.kind == EventKind::Started),
        "the start event was dropped"
    );
}

/// Sends `settings`, the fixture's goal and `start` to a rover on `world`.
fn start_on(
    name: &str,
    world: &str,
    settings: shared::protocol::RiskSettings,
) -> (Mission, ground::station::Station) {
    let m = Mission::start_with(
        name,
        &simple_profile((0.0, 1e9), (0.0, 1e9), 0.2, 0.0, 0.0),
        2.0,
        rover_args(world),
    );
    let mut st = m.station();
    let cmds = [
        Command::RiskSettings { settings },
        Command::Goal {
            goal: goal_of(world),
        },
        Command::Mode {
            mode: ModeCommand::Start,
        },
    ];
    for c in cmds {
        st.send_command(c, 3600.0);
    }
    (m, st)
}

#[test]
fn an_escape_shows_in_telemetry_and_events_and_without_the_policy_the_rover_stands() {
    // Beside the ditch the rover's own spot is above gamma 0.05.
    // The first scans leave the map around the rover unknown (its own spot then is
    // above the escape ceiling too); no latched stop, so that it keeps trying while the
    // map fills in.
    let mut s = shared::protocol::RiskSettings {
        gamma: 0.05,
        samples: 16,
        stop_after_s: None,
        ..Default::default()
    };
    let (m, mut st) = start_on("autonomy_escape", "drive-ditch-edge.toml", s.clone());
    assert!(
        wait_for(&mut st, Duration::from_secs(90), |s2| s2
            .heard
            .telemetry
            .iter()
            .any(|t| t.escape)),
        "no escape in telemetry; see {}",
        m.dir.display()
    );
    let t = st.heard.telemetry.iter().find(|t| t.escape).unwrap();
    assert_eq!(t.settings.gamma, 0.05);
    assert!(
        t.gamma_in_force > 0.05 && t.gamma_in_force <= 0.9,
        "raised gamma in force within the escape ceiling: {}",
        t.gamma_in_force
    );
    if let Some(r) = t.executed_risk {
        assert!(r <= t.gamma_in_force, "{r} > {}", t.gamma_in_force);
    }
    // Outside escapes the telemetry's gamma in force is the commanded gamma.
    for t in st
        .heard
        .telemetry
        .iter()
        .filter(|t| !t.escape && t.risk.is_some())
    {
        assert_eq!(t.gamma_in_force, 0.05);
    }
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s2| s2
            .heard
            .events
            .iter()
            .any(
                |(_, e)| e.kind == EventKind::Escape && e.detail.contains("above gamma 0.050")
            )),
        "no escape event; events {:?}",
        st.heard.events
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s2| s2
            .heard
            .telemetry
            .last()
            .is_some_and(|t| t.health.escape_cycles > 0)),
        "escape cycles counted in health"
    );
    drop(m);
    // Without an escape policy the same rover stands still and says why.
    s.escape_gamma = None;
    let (m, mut st) = start_on("autonomy_no_escape", "drive-ditch-edge.toml", s);
    assert!(
        wait_for(&mut st, Duration::from_secs(90), |s2| s2
            .heard
            .events
            .iter()
            .any(|(_, e)| e.kind == EventKind::SafetyStop
                && e.detail.contains("the escape policy does not allow it"))),
        "no safety-stop event naming the escape policy; events {:?}; see {}",
        st.heard.events,
        m.dir.display()
    );
    assert!(st.heard.telemetry.iter().all(|t| !t.escape));
    assert!(
        moved(&st, [3.83, 3.0]) < 0.2,
        "it stood: moved {:.2} m",
        moved(&st, [3.83, 3.0])
    );
}

#[test]
fn cycles_that_miss_their_deadline_stand_and_are_counted_in_health() {
    let mut args = rover_args("drive-open.toml");
    args.extend(["--deadline-ms".into(), "0.001".into()]);
    let m = Mission::start_with(
        "autonomy_deadline",
        &simple_profile((0.0, 1e9), (0.0, 1e9), 0.2, 0.0, 0.0),
        2.0,
        args,
    );
    let mut st = m.station();
    st.send_command(
        Command::Goal {
            goal: goal_of("drive-open.toml"),
        },
        3600.0,
    );
    st.send_command(
        Command::Mode {
            mode: ModeCommand::Start,
        },
        3600.0,
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(60), |s| s
            .heard
            .telemetry
            .last()
            .is_some_and(|t| t.health.deadline_misses >= 8)),
        "no missed deadlines in health; see {}",
        m.dir.display()
    );
    let t = st.heard.telemetry.last().unwrap();
    assert!(t.health.cycle_ms.p50 > 0.0 && t.health.cycle_ms.p99 >= t.health.cycle_ms.p50);
    assert!(t.health.cycle_ms.max >= t.health.cycle_ms.p99);
    assert!(moved(&st, [2.0, 6.0]) < 0.1, "the rover stood");
    assert!(
        st.heard
            .events
            .iter()
            .any(|(_, e)| e.kind == EventKind::Overrun && e.detail.contains("past its deadline")),
        "{:?}",
        st.heard.events
    );
}

/// A rover given a model whose distance head carries its own arrival threshold (the v5
/// heads, which count to the goal itself) hands that threshold to its executive, and says
/// which threshold it drives with when its autonomy is ready; the shipped default keeps
/// the executive's.
#[test]
fn the_rover_takes_its_arrival_threshold_from_the_model() {
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rover/models");
    let v5 = models.join("v5-base-s0");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(v5.join("model.json")).unwrap()).unwrap();
    let own = meta["arrival_steps"]
        .as_f64()
        .expect("v5 carries its threshold");
    for (name, model, want) in [
        (
            "autonomy_model_threshold",
            Some(v5.clone()),
            format!("(arrival at {own} steps, the model's own)"),
        ),
        (
            "autonomy_default_threshold",
            None,
            format!(
                "(arrival at {} steps, the executive's default)",
                autonomy::ExecutiveConfig::default().arrival_steps
            ),
        ),
    ] {
        let mut args = rover_args("drive-open.toml");
        if let Some(m) = &model {
            args.extend(["--model".into(), m.display().to_string()]);
        }
        let m = Mission::start_with(
            name,
            &simple_profile((0.0, 1e9), (0.0, 1e9), 0.2, 0.0, 0.0),
            2.0,
            args,
        );
        let log = m.dir.join("rover.log");
        let t0 = std::time::Instant::now();
        let mut text = String::new();
        while t0.elapsed() < Duration::from_secs(60) {
            text = std::fs::read_to_string(&log).unwrap_or_default();
            if text.contains("autonomy ready") {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let ready = text
            .lines()
            .find(|l| l.contains("autonomy ready"))
            .unwrap_or_else(|| panic!("{name}: no 'autonomy ready' in {}:\n{text}", log.display()));
        assert!(ready.contains(&want), "{name}: {ready}");
    }
}
