//! A rover killed (SIGKILL) and restarted keeps its accepted commands.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use shared::protocol::{Command, EventKind, GoalImage, ModeCommand, RiskSettings, RoverMode};
use system_tests::{Mission, simple_profile, wait_for};

#[test]
fn killed_rover_restarts_with_its_accepted_commands() {
    let mut m = Mission::start(
        "restart",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 1.0);
    let mut s = RiskSettings::default();
    s.gamma = 0.123;
    let png = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/fixtures/goal-flag.png"
    ))
    .unwrap();
    let cmds = [
        Command::RiskSettings { settings: s },
        Command::Goal {
            goal: GoalImage {
                label: "flag-red".into(),
                png,
                at: None,
            },
        },
        Command::Mode {
            mode: ModeCommand::Start,
        },
    ];
    for c in cmds {
        st.send_command(c, 3600.0);
    }
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s
        .commands
        .iter()
        .all(|c| c.applied.is_some())));
    m.kill_rover();
    let before = st.heard.telemetry.len();
    m.start_rover();
    let restarted = wait_for(&mut st, Duration::from_secs(20), |s| {
        s.heard
            .events
            .iter()
            .any(|(_, e)| e.kind == EventKind::Started && e.detail.contains("restarted"))
            && s.heard.telemetry.len() > before + 1
    });
    assert!(
        restarted,
        "no telemetry after the restart; see {}",
        m.dir.display()
    );
    let t = st.heard.telemetry.last().unwrap();
    assert_eq!(t.settings.gamma, 0.123);
    assert_eq!(t.goal.as_ref().map(|g| g.label.as_str()), Some("flag-red"));
    assert_eq!(t.mode, RoverMode::Driving);
    assert_eq!(t.health.accepted, 3);
    // A command sent after the restart continues the sequence and is accepted.
    let i = st.send_command(
        Command::Mode {
            mode: ModeCommand::Pause,
        },
        3600.0,
    );
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s.commands
        [i]
        .applied
        .is_some()));
    assert_eq!(st.commands[i].status.as_deref(), Some("accepted"));
    // A restarted ground (a new station, no state kept) is not mistaken for a replay.
    st.close();
    std::thread::sleep(Duration::from_millis(5));
    let mut st2 = m.station();
    let j = st2.send_command(
        Command::Mode {
            mode: ModeCommand::Resume,
        },
        3600.0,
    );
    assert!(wait_for(&mut st2, Duration::from_secs(15), |s| s.commands
        [j]
        .status
        .is_some()));
    assert_eq!(
        st2.commands[j].status.as_deref(),
        Some("accepted"),
        "{:?}",
        st2.commands[j].reason
    );
}
