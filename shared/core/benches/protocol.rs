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
            at: None,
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

/// Cost of the link model's poll with `n` bundles queued during an outage (no I/O).
#[divan::bench(args = [100, 1000])]
fn link_model_poll_with_queue(b: Bencher, n: usize) {
    use shared::link::{Contact, ContactPlan, Direction, DirectionConfig, LinkModel, Offer};
    let plan = ContactPlan::new(vec![Contact {
        start: 1.0e6,
        end: 2.0e6,
        rate_bps: 1e6,
        light_time_s: 600.0,
    }])
    .unwrap_or_default();
    let cfg = |seed| DirectionConfig {
        plan: plan.clone(),
        loss: 0.0,
        duplicate: 0.0,
        reorder: 0.0,
        reorder_max_s: 0.0,
        queue_bundles: 100_000,
        queue_bytes: 1 << 30,
        seed,
        burst: None,
    };
    let mut m = LinkModel::new(cfg(1), cfg(2));
    for _ in 0..n {
        let o = Offer {
            id: MessageId::random(),
            priority: Priority::Telemetry,
            created: 0.0,
            expires_at: 1.0e9,
            bytes: vec![0; 500],
        };
        m.offer(Direction::Downlink, o, 0.0);
    }
    let mut t = 0.0;
    b.bench_local(|| {
        t += 0.01;
        black_box(m.poll(t))
    });
}
