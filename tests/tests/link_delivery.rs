//! Delivery through the real link process: light time, outages, priorities, lifetimes.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use shared::protocol::{Command, ModeCommand, PayloadKind, Priority};
use system_tests::{Mission, simple_profile, wait_for};

/// Tolerance on the measured one-way delay, mission seconds. At 20x a mission second is
/// 50 ms of wall time; the real Zenoh hops on loopback and the link's 2 ms poll add a
/// few of those milliseconds.
const DELAY_TOLERANCE_S: f64 = 1.0;

#[test]
fn command_during_contact_arrives_after_the_light_time() {
    let lt = 20.0;
    let m = Mission::start(
        "light_time",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), lt, 0.0, 0.0),
        20.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 1.0);
    let i = st.send_command(
        Command::Mode {
            mode: ModeCommand::Start,
        },
        3600.0,
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s| s.commands[i]
            .status
            .is_some()),
        "no answer"
    );
    let c = &st.commands[i];
    assert_eq!(c.status.as_deref(), Some("accepted"));
    let d = c.one_way_delay_s.unwrap();
    assert!(
        d >= lt - 0.05 && d <= lt + DELAY_TOLERANCE_S,
        "one-way delay {d} s, light time {lt} s"
    );
    // The answer comes back one more light time later.
    let rtt = c.answered.unwrap() - c.sent;
    assert!(
        rtt >= 2.0 * lt - 0.1 && rtt <= 2.0 * lt + 2.0 * DELAY_TOLERANCE_S,
        "round trip {rtt}"
    );
}

#[test]
fn outage_holds_commands_until_the_next_contact_and_commands_go_before_telemetry() {
    // Uplink opens at t = 30 s, downlink at t = 60 s; light time 2 s.
    let m = Mission::start(
        "outage",
        &simple_profile((30.0, 1e9), (60.0, 1e9), 2.0, 0.0, 0.0),
        20.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 5.0);
    let i = st.send_command(
        Command::Mode {
            mode: ModeCommand::Start,
        },
        3600.0,
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(20), |s| s.commands[i]
            .applied
            .is_some()),
        "command never applied"
    );
    let c = &st.commands[i];
    let received = c.received.unwrap();
    assert!(
        (32.0..=32.0 + DELAY_TOLERANCE_S).contains(&received),
        "received at {received}, contact opens at 30 + 2 s light time"
    );
    // Wait until the heartbeats queued during the outage have come down too.
    let heartbeats = |s: &ground::station::Station| {
        s.heard
            .arrivals
            .iter()
            .filter(|a| a.2 < 60.0 && a.3 == Priority::Telemetry)
            .count()
    };
    assert!(
        wait_for(&mut st, Duration::from_secs(10), |s| heartbeats(s) >= 5),
        "heartbeats queued during the outage"
    );
    // Nothing came down before the downlink contact opened (+ light time).
    let first = st.heard.arrivals.first().unwrap().0;
    assert!(first >= 62.0 - 0.1, "first downlink at {first}");
    // Of what queued during the outage, every command answer precedes every telemetry message.
    let queued: Vec<_> = st.heard.arrivals.iter().filter(|a| a.2 < 60.0).collect();
    let last_ack = queued
        .iter()
        .rposition(|a| a.1 == PayloadKind::Ack)
        .unwrap();
    let first_tel = queued
        .iter()
        .position(|a| a.1 == PayloadKind::Telemetry)
        .unwrap();
    assert!(
        last_ack < first_tel,
        "order: {:?}",
        queued.iter().map(|a| (a.1, a.3)).collect::<Vec<_>>()
    );
    // The telemetry stored through the outage comes down in the order it was made.
    let gen_times: Vec<f64> = queued
        .iter()
        .filter(|a| a.1 == PayloadKind::Telemetry)
        .map(|a| a.2)
        .collect();
    assert!(
        gen_times.windows(2).all(|w| w[0] < w[1]),
        "telemetry out of order: {gen_times:?}"
    );
}

#[test]
fn expired_bundle_is_reported_and_never_delivered() {
    let m = Mission::start(
        "expiry",
        &simple_profile((60.0, 1e9), (-1e6, 1e9), 1.0, 0.0, 0.0),
        20.0,
    );
    let mut st = m.station();
    m.wait_until(&mut st, 1.0);
    let i = st.send_command(
        Command::Mode {
            mode: ModeCommand::Start,
        },
        20.0,
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(10), |s| s.commands[i]
            .link_outcome
            .is_some()),
        "no expiry report"
    );
    assert_eq!(st.commands[i].link_outcome.as_deref(), Some("expired"));
    // Past the contact opening plus light time and two heartbeats: still never delivered.
    m.wait_until(&mut st, 75.0);
    assert!(st.commands[i].status.is_none());
    let t = st.heard.telemetry.last().expect("telemetry");
    assert_eq!(t.health.accepted, 0);
}
