//! With 30% loss and 30% duplication in both directions, every command the link took
//! is delivered, accepted and applied exactly once.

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
    let all_applied = wait_for(&mut st, Duration::from_secs(60), |s| {
        s.commands.iter().all(|c| c.applied.is_some())
    });
    assert!(
        all_applied,
        "unapplied: {:?}",
        st.commands
            .iter()
            .filter(|c| c.applied.is_none())
            .map(|c| c.seq)
            .collect::<Vec<_>>()
    );
    assert!(
        st.commands
            .iter()
            .all(|c| c.status.as_deref() == Some("accepted")),
        "answers: {:?}; acks heard: {:?}",
        st.commands
            .iter()
            .map(|c| (c.seq, c.status.clone(), c.reason.clone()))
            .collect::<Vec<_>>(),
        st.heard.acks.iter().map(|a| &a.status).collect::<Vec<_>>()
    );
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
    assert_eq!((accepted, applied), (n, n));
}
