//! Envelope encode (seal) and decode (open) cost.
//!
//! `cargo bench -p shared --bench protocol`

use divan::{Bencher, black_box};
use shared::protocol::envelope::Header;
use shared::protocol::{
    Command, Envelope, GoalImage, MessageId, MissionKey, ModeCommand, Payload, Priority, Sender,
};

fn main() {
    divan::main();
}

fn header() -> Header {
    Header {
        id: MessageId::random(),
        seq: 1,
        sender: Sender::Ground,
        t: 0.0,
        prio: Priority::Command,
        life: 100.0,
    }
}

fn goal_payload(bytes: usize) -> Payload {
    Payload::Command(Command::Goal {
        goal: GoalImage {
            label: "g".into(),
            png: vec![7u8; bytes],
        },
    })
}

#[divan::bench]
fn seal_mode_command(b: Bencher) {
    let key = MissionKey::generate();
    let p = Payload::Command(Command::Mode {
        mode: ModeCommand::Start,
    });
    b.bench(|| Envelope::seal(black_box(header()), black_box(&p), &key));
}

#[divan::bench]
fn open_mode_command(b: Bencher) {
    let key = MissionKey::generate();
    let bytes = Envelope::seal(
        header(),
        &Payload::Command(Command::Mode {
            mode: ModeCommand::Start,
        }),
        &key,
    );
    b.bench(|| Envelope::open(black_box(&bytes), &key));
}

#[divan::bench(args = [1_000, 30_000])]
fn seal_goal_image(b: Bencher, n: usize) {
    let key = MissionKey::generate();
    let p = goal_payload(n);
    b.bench(|| Envelope::seal(black_box(header()), black_box(&p), &key));
}

#[divan::bench(args = [1_000, 30_000])]
fn decode_unverified_goal_image(b: Bencher, n: usize) {
    let key = MissionKey::generate();
    let bytes = Envelope::seal(header(), &goal_payload(n), &key);
    b.bench(|| Envelope::decode_unverified(black_box(&bytes)));
}
