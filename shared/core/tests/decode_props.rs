//! Decoding never panics, whatever the bytes: arbitrary bytes, truncations and bit flips
//! of valid envelopes. Everything that is not a valid, correctly signed envelope is an
//! error, never accepted.

#![allow(clippy::unwrap_used, clippy::expect_used)]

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

/// The decoder takes exactly one canonical item: trailing bytes after the envelope or
/// after its body, and byte-string map keys (a flipped bit in a key's major type), are
/// refused with the reason (issue 12, item 8).
#[test]
fn trailing_bytes_and_byte_string_keys_are_refused() {
    let good = valid(7, 0.4);
    Envelope::open(&good, &key()).unwrap();
    let mut trailing = good.clone();
    trailing.extend_from_slice(&[0x00, 0x01]);
    let e = Envelope::open(&trailing, &key()).unwrap_err().to_string();
    assert!(e.contains("2 trailing bytes"), "{e}");
    // The key "v" (text, 0x61 0x76) as a byte string (0x41 0x76).
    let i = good
        .windows(2)
        .position(|w| w == [0x61, b'v'])
        .expect("the envelope has a text key v");
    let mut bytekey = good.clone();
    bytekey[i] = 0x41;
    let e = Envelope::open(&bytekey, &key()).unwrap_err().to_string();
    assert!(e.contains("map keys must be text"), "{e}");
    // A body with a trailing byte, sealed with the right key: refused as a payload.
    let env = Envelope::decode_unverified(&good).unwrap();
    let mut body = env.body.clone();
    body.push(0xf6);
    let h = shared::protocol::Header {
        id: env.id,
        seq: env.seq,
        sender: env.sender,
        t: env.t,
        prio: env.prio,
        life: env.life,
    };
    let resealed = Envelope::seal_body(h, env.kind, body, &key());
    let e = Envelope::open(&resealed, &key()).unwrap_err().to_string();
    assert!(e.contains("1 trailing bytes"), "{e}");
}
