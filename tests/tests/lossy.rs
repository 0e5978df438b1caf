//! With 30% loss and 30% duplication in both directions, every command the link took
//! is delivered and answered; each is accepted and applied at most once, none older
//! overrides a newer one (a copy overtaken by a newer command of its kind is refused as
//! `superseded`), and the rover ends with the gamma sent last.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use autonomy::journal::{Journal, Record};
use shared::protocol::{Command, RiskSettings};
use system_tests::{Mission, simple_profile, wait_for};

#[test]
fn lossy_duplicating_link_applies_each_command_once() {
    let m = Mission::start(
        "lossy",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 1.0, 0.3, 0.3),
        10.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 1.0);
    let n = 20;
    for k in 0..n {
        let mut s = RiskSettings::default();
        s.gamma = 0.1 + 0.01 * k as f64;
        st.send_command(Command::RiskSettings { settings: s }, 3600.0);
    }
    let settled = |c: &ground::station::CommandRecord| {
        c.applied.is_some() || c.rejection_code.as_deref() == Some("superseded")
    };
    let all_settled = wait_for(&mut st, Duration::from_secs(60), |s| {
        s.commands.iter().all(settled)
    });
    assert!(
        all_settled,
        "unsettled: {:?}",
        st.commands
            .iter()
            .filter(|c| !settled(c))
            .map(|c| (c.seq, c.stage(), c.status.clone()))
            .collect::<Vec<_>>()
    );
    let superseded = st.commands.iter().filter(|c| c.applied.is_none()).count();
    eprintln!("{superseded} of {n} commands superseded by a newer one on the lossy link");
    // The last one sent is never superseded, and it is the one in force.
    assert!(st.commands[n - 1].applied.is_some());
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s
        .heard
        .telemetry
        .last()
        .is_some_and(|t| (t.settings.gamma
            - (0.1 + 0.01 * (n - 1) as f64))
            .abs()
            < 1e-9)));
    // The wire really was lossy and duplicating, and the link repaired it.
    assert!(wait_for(&mut st, Duration::from_secs(10), |s| s
        .heard
        .link_status
        .as_ref()
        .is_some_and(|l| l.uplink.counters.lost > 0)));
    let l = st.heard.link_status.clone().unwrap();
    assert!(
        l.uplink.counters.retransmitted > 0,
        "{:?}",
        l.uplink.counters
    );
    assert!(l.uplink.counters.duplicated > 0 || l.downlink.counters.duplicated > 0);
    // The rover's journal holds each command accepted once and applied once.
    drop(st);
    let (_, recs, _) = Journal::open(&m.dir.join("rover-state")).unwrap();
    let accepted = recs
        .iter()
        .filter(|r| matches!(r, Record::Accepted { .. }))
        .count();
    let applied = recs
        .iter()
        .filter(|r| matches!(r, Record::Applied { .. }))
        .count();
    assert_eq!((accepted, applied), (n - superseded, n - superseded));
}
