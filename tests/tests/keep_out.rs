//! Keep-out zones over the real processes: a keep-out command is accepted, applied and
//! shown in telemetry; a goal inside a zone is refused with a reason that names it; a
//! zone expires when its time comes; the zones survive a rover SIGKILL and restart.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use shared::protocol::{Command, GoalImage, KeepOutZone};
use system_tests::{Mission, simple_profile, wait_for};

fn square(name: &str, x: f64, y: f64, expires_at: Option<f64>) -> KeepOutZone {
    KeepOutZone {
        name: name.into(),
        polygon: vec![[x, y], [x + 2.0, y], [x + 2.0, y + 2.0], [x, y + 2.0]],
        expires_at,
    }
}

#[test]
fn keep_out_zones_refuse_goals_inside_expire_and_survive_a_restart() {
    let mut m = Mission::start(
        "keep_out",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 1.0);
    let now = st.clock.now();
    let zones = vec![
        square("sand trap", 10.0, 10.0, None),
        square("dust devil", 20.0, 0.0, Some(now + 40.0)),
    ];
    let k = st.send_command(Command::KeepOut { zones }, 3600.0);
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s.commands
        [k]
        .applied
        .is_some()));
    let png = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/fixtures/goal-flag.png"
    ))
    .unwrap();
    let goal = |at: [f64; 2]| Command::Goal {
        goal: GoalImage {
            label: "flag".into(),
            png: png.clone(),
            at: Some(at),
        },
    };
    let inside = st.send_command(goal([11.0, 11.5]), 3600.0);
    let outside = st.send_command(goal([15.0, 11.5]), 3600.0);
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s.commands
        [inside]
        .status
        .is_some()
        && s.commands[outside].status.is_some()));
    let c = &st.commands[inside];
    assert_eq!(c.status.as_deref(), Some("rejected"), "{c:?}");
    assert_eq!(c.rejection_code.as_deref(), Some("goal_in_keep_out"));
    let reason = c.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("sand trap") && reason.contains("(11.00, 11.50)"),
        "{reason}"
    );
    assert_eq!(st.commands[outside].status.as_deref(), Some("accepted"));
    let names = |s: &ground::station::Station| {
        s.heard
            .telemetry
            .last()
            .map(|t| t.keep_out.clone())
            .unwrap_or_default()
    };
    assert!(
        wait_for(&mut st, Duration::from_secs(10), |s| names(s)
            == ["sand trap", "dust devil"]),
        "{:?}",
        names(&st)
    );
    // The dust devil's zone expires 40 mission seconds after it was sent.
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s| names(s)
            == ["sand trap"]),
        "{:?}",
        names(&st)
    );
    m.kill_rover();
    let before = st.heard.telemetry.len();
    m.start_rover();
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s| s
            .heard
            .telemetry
            .len()
            > before + 1),
        "no telemetry after the restart; see {}",
        m.dir.display()
    );
    assert_eq!(names(&st), ["sand trap"], "the zone survives the restart");
    // After the restart a goal inside is still refused.
    let again = st.send_command(goal([10.5, 10.5]), 3600.0);
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s.commands
        [again]
        .status
        .is_some()));
    assert_eq!(
        st.commands[again].rejection_code.as_deref(),
        Some("goal_in_keep_out")
    );
}
