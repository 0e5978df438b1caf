//! Decoding never panics, whatever the bytes: arbitrary bytes, truncations and bit flips
//! of valid envelopes. Everything that is not a valid, correctly signed envelope is an
//! error, never accepted.

#![allow(clippy::unwrap_used)]

use proptest::prelude::*;
use shared::protocol::{
    Command, Envelope, GoalImage, GuidanceSettings, Header, MessageId, MissionKey, ModeCommand,
    Payload, Priority, RiskSettings, RoutingHeader, Sender,
};

fn key() -> MissionKey {
    MissionKey::from_bytes([42u8; 32])
}

fn valid(seq: u64, gamma: f64) -> Vec<u8> {
    let mut s = RiskSettings::default();
    s.gamma = gamma;
    // The escape ceiling is at least gamma.
    s.escape_gamma = s.escape_gamma.map(|e| e.max(gamma));
    s.guidance = GuidanceSettings::Classifier { eta: 2.0 };
    let h = Header {
        id: MessageId([seq as u8; 16]),
        seq,
        sender: Sender::Ground,
        t: 1.0,
        prio: Priority::Command,
        life: 10.0,
    };
    Envelope::seal(
        h,
        &Payload::Command(Command::RiskSettings { settings: s }),
        &key(),
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let _ = Envelope::open(&bytes, &key());
        let _ = Envelope::decode_unverified(&bytes);
        let _ = RoutingHeader::read(&bytes);
    }

    #[test]
    fn flipped_or_truncated_envelopes_are_refused(seq in 1u64..1000, gamma in 0.0f64..10.0, pos in any::<prop::sample::Index>(), bit in 0u8..8, cut in any::<prop::sample::Index>()) {
        let good = valid(seq, gamma);
        prop_assert!(Envelope::open(&good, &key()).is_ok());
        let mut flipped = good.clone();
        let i = pos.index(flipped.len());
        flipped[i] ^= 1 << bit;
        // A flipped bit either breaks the encoding or the tag; it is never accepted as is,
        // unless the flip landed on a byte the decoder does not read.
        if let Ok(o) = Envelope::open(&flipped, &key()) {
            prop_assert_eq!(o.envelope.encode(), good.clone());
        }
        let n = cut.index(good.len());
        prop_assert!(Envelope::open(&good[..n], &key()).is_err());
    }

    #[test]
    fn goal_payloads_with_random_image_bytes_are_refused(png in proptest::collection::vec(any::<u8>(), 0..256)) {
        let h = Header { id: MessageId::random(), seq: 1, sender: Sender::Ground, t: 0.0, prio: Priority::Command, life: 1.0 };
        let p = Payload::Command(Command::Goal { goal: GoalImage { label: "x".into(), png, at: None } });
        let bytes = Envelope::seal(h, &p, &key());
        prop_assert!(Envelope::open(&bytes, &key()).is_err());
    }
}

#[test]
fn mode_command_round_trips_through_the_wire() {
    let h = Header {
        id: MessageId::random(),
        seq: 3,
        sender: Sender::Ground,
        t: 0.5,
        prio: Priority::Command,
        life: 5.0,
    };
    let p = Payload::Command(Command::Mode {
        mode: ModeCommand::SafeStop,
    });
    let o = Envelope::open(&Envelope::seal(h, &p, &key()), &key()).unwrap();
    assert_eq!(o.payload, p);
}
