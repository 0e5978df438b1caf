//! Replayed, stale, malformed-payload and out-of-range commands are refused with their
//! reasons; forged, unparseable, unknown-version and oversized bundles (nothing the
//! ground made) cost the rover no journal write and no answer; the rover keeps running
//! and keeps accepting good commands. The bad bundles are injected straight onto the
//! rover's network (an intruder there), so that they reach the rover whatever the link
//! would make of them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use sha2::{Digest, Sha256};
use shared::protocol::{
    AckStatus, Command, Envelope, Header, Keyring, MessageId, MissionKey, ModeCommand, Payload,
    Priority, RiskSettings, Sender,
};
use system_tests::{Mission, simple_profile, wait_for};
use zenoh::Wait;

fn seal(key: &Keyring, seq: u64, c: Command) -> Vec<u8> {
    let h = Header {
        id: MessageId::random(),
        seq,
        sender: Sender::Ground,
        t: 0.0,
        prio: Priority::Command,
        life: 1e6,
    };
    Envelope::seal_for_link(h, &Payload::Command(c), key)
}

fn digest(b: &[u8]) -> String {
    hex::encode(&Sha256::digest(b)[..8])
}

#[test]
fn bad_commands_are_rejected_with_reasons_and_the_rover_keeps_running() {
    let mut m = Mission::start(
        "refusals",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let mut st = m.station();
    let intruder = m.rover_network_session();
    // Only once the rover's subscriber is known here: a put before that reaches nobody,
    // and under load the rover can take seconds to start (a lost "accepted" made the
    // replay case the accepted one, and the test waited for an answer that never came).
    let up = m.rover_network_publisher(&intruder, &st.keys().uplink);
    let key = m.keys.ground();
    let start = Command::Mode {
        mode: ModeCommand::Start,
    };
    let good = seal(&key, 5000, start.clone());
    let mut nan = RiskSettings::default();
    nan.gamma = f64::NAN;
    let mut alpha = RiskSettings::default();
    alpha.alpha = 1.5;
    let mut v99 = Envelope::decode_unverified(&seal(&key, 5001, start.clone())).unwrap();
    v99.v = 99;
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("accepted", good.clone()),
        (
            "bad_tag",
            seal(
                &Keyring {
                    command: MissionKey::generate(),
                    hop: key.hop.clone(),
                },
                5002,
                start.clone(),
            ),
        ),
        (
            "replay",
            seal(
                &key,
                5000,
                Command::Mode {
                    mode: ModeCommand::Pause,
                },
            ),
        ),
        ("stale", seal(&key, 3, start.clone())),
        ("malformed", b"\x00\x01 this is not an envelope".to_vec()),
        ("unknown_version", v99.encode()),
        (
            "out_of_range",
            seal(&key, 5003, Command::RiskSettings { settings: nan }),
        ),
        (
            "out_of_range",
            seal(&key, 5004, Command::RiskSettings { settings: alpha }),
        ),
        (
            "oversized",
            vec![0xa0; shared::protocol::MAX_ENVELOPE_BYTES + 1],
        ),
    ];
    for (k, (_, bytes)) in cases.iter().enumerate() {
        up.put(bytes.clone()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        if k == 0 {
            // A copy of the good one: the rover offers its first answer again (same
            // bundle id, so the ground hears it once) instead of a new `duplicate`.
            up.put(good.clone()).wait().unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    // Unauthenticated: no answer, no journal write.
    let silent = ["bad_tag", "malformed", "unknown_version", "oversized"];
    let (silent_bytes, cases): (Vec<_>, Vec<_>) =
        cases.into_iter().partition(|(e, _)| silent.contains(e));
    let n = cases.len();
    assert!(wait_for(&mut st, Duration::from_secs(20), |s| s
        .heard
        .acks
        .iter()
        .filter(|a| !matches!(a.status, AckStatus::Applied))
        .count()
        >= n));
    for (expect, bytes) in &cases {
        let d = digest(bytes);
        let a = st.heard.acks.iter().find(|a| {
            a.digest == d
                && !matches!(a.status, AckStatus::Applied)
                && !(matches!(a.status, AckStatus::Accepted) && *expect == "duplicate")
        });
        let a = a.unwrap_or_else(|| panic!("no answer for {expect}"));
        match (&a.status, *expect) {
            (AckStatus::Accepted, "accepted") => {}
            (AckStatus::Duplicate { original }, "duplicate") => assert_eq!(original, "accepted"),
            (AckStatus::Rejected { code, reason }, e) => {
                assert_eq!(code, e, "{reason}");
                assert!(!reason.is_empty());
            }
            (s, e) => panic!("expected {e}, got {s:?}"),
        }
    }
    // Still running, and a good command is still accepted and applied.
    assert!(m.rover_alive(), "the rover died; see {}", m.dir.display());
    let good2 = seal(
        &key,
        5010,
        Command::Mode {
            mode: ModeCommand::Pause,
        },
    );
    up.put(good2.clone()).wait().unwrap();
    let d = digest(&good2);
    let dg = digest(&good);
    assert_eq!(
        st.heard
            .acks
            .iter()
            .filter(|a| a.digest == dg)
            .map(|a| a.status.clone())
            .collect::<Vec<_>>(),
        vec![AckStatus::Accepted],
        "the copy made a second answer"
    );
    // None of the silent ones was answered.
    for (e, bytes) in &silent_bytes {
        let dd = digest(bytes);
        assert!(
            !st.heard.acks.iter().any(|a| a.digest == dd),
            "{e} was answered"
        );
    }
    assert!(wait_for(&mut st, Duration::from_secs(10), |s| s
        .heard
        .acks
        .iter()
        .any(|a| a.digest == d && a.status == AckStatus::Accepted)));
    let last = wait_for(&mut st, Duration::from_secs(10), |s| {
        s.heard.telemetry.last().is_some_and(|t| {
            t.health.accepted == 2
                && t.health.rejected == 4
                && t.health.unauthenticated == silent.len() as u64
        })
    });
    assert!(
        last,
        "health: {:?}",
        st.heard.telemetry.last().map(|t| t.health.clone())
    );
}
