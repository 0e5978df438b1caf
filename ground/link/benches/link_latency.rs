//! The link's added latency beyond the scheduled delivery time.
//!
//! Starts the real `link` binary with a profile of zero light time, continuous contact,
//! no impairments and a rate of 1 Gbit/s, so that the scheduled delivery time of a
//! bundle is the instant it is offered. One iteration offers a fresh command envelope
//! on the ground network and waits until the link delivers it on the rover network: the
//! time measured is the latency the link process adds (two Zenoh hops on loopback, the
//! wake-up of its loop by the arrival, its screening, custody journal and
//! store-and-forward logic). After divan's samples it times 1000 more round trips and
//! prints their p50, p99 and maximum.
//!
//! `cargo build --release --bins && cargo bench -p ground --bench link_latency`

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use divan::Bencher;
use shared::clock::MissionClock;
use shared::protocol::keys::Keys;
use shared::protocol::{
    Envelope, Header, HopAck, MessageId, MissionKeys, ModeCommand, Payload, Priority, Sender,
};
use zenoh::Wait;

fn main() {
    divan::main();
}

const PROFILE: &str = r#"name = "bench"
seed = 1
queue_bundles = 100000
queue_bytes = 1000000000
[uplink]
contacts = [ { start = -1e9, end = 1e12, rate_bps = 1e9, light_time_s = 0 } ]
[downlink]
contacts = [ { start = -1e9, end = 1e12, rate_bps = 1e9, light_time_s = 0 } ]
"#;

struct Link(Child);
impl Drop for Link {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[divan::bench(sample_count = 200, sample_size = 1)]
fn link_added_latency_zero_light_time(b: Bencher) {
    let exe = std::env::current_exe().unwrap();
    let link_bin = exe.parent().and_then(Path::parent).unwrap().join("link");
    assert!(
        link_bin.exists(),
        "build the binaries first: cargo build --release --bins"
    );
    let dir = std::env::temp_dir().join(format!("rgd-bench-link-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mission_keys = MissionKeys::generate();
    let paths = mission_keys.write(&dir).unwrap();
    let ground_keys = mission_keys.ground();
    let rover_hop = mission_keys.rover_link.clone();
    std::fs::write(dir.join("p.toml"), PROFILE).unwrap();
    let g = transport::free_local_port().unwrap();
    let r = transport::free_local_port().unwrap();
    let clock = MissionClock::starting_in(Duration::ZERO, 0.0, 1.0).unwrap();
    let mut args: Vec<String> = vec![
        "--profile".into(),
        dir.join("p.toml").display().to_string(),
        "--ground-listen".into(),
        format!("tcp/127.0.0.1:{g}"),
        "--rover-listen".into(),
        format!("tcp/127.0.0.1:{r}"),
        "--key-file".into(),
        paths.link.display().to_string(),
        "--mission".into(),
        "bench".into(),
    ];
    args.extend(clock.to_args());
    // With RGD_BENCH_CUSTODY=1 the link journals custody (one fsync per accepted offer).
    if std::env::var("RGD_BENCH_CUSTODY").is_ok_and(|v| v == "1") {
        args.extend([
            "--state-dir".into(),
            dir.join("state").display().to_string(),
        ]);
    }
    let _link = Link(
        Command::new(link_bin)
            .args(args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let keys = Keys::for_rover("bench", shared::protocol::keys::DEFAULT_ROVER).unwrap();
    let ep = |p: u16| transport::Endpoints {
        connect: vec![format!("tcp/127.0.0.1:{p}")],
        ..Default::default()
    };
    let ground = transport::open_session(&ep(g)).unwrap();
    let rover_s = transport::open_session(&ep(r)).unwrap();
    let up = ground
        .declare_publisher(keys.uplink.clone())
        .wait()
        .unwrap();
    let rx = rover_s
        .declare_subscriber(keys.uplink.clone())
        .wait()
        .unwrap();
    let hop = rover_s
        .declare_publisher(keys.hop_ack_uplink.clone())
        .wait()
        .unwrap();
    let mut seq = 0u64;
    let mut make = || {
        seq += 1;
        let id = MessageId::random();
        let h = Header {
            id,
            seq,
            sender: Sender::Ground,
            t: clock.now(),
            prio: Priority::Command,
            life: 3600.0,
        };
        (
            id,
            Envelope::seal_for_link(
                h,
                &Payload::Command(shared::protocol::Command::Mode {
                    mode: ModeCommand::Start,
                }),
                &ground_keys,
            ),
        )
    };
    // Warm up until the link delivers.
    let (wid, wbytes) = make();
    'warm: for _ in 0..200 {
        up.put(wbytes.clone()).wait().unwrap();
        while let Ok(Some(s)) = rx.recv_timeout(Duration::from_millis(50)) {
            if Envelope::decode_unverified(&s.payload().to_bytes()).is_ok_and(|e| e.id == wid) {
                break 'warm;
            }
        }
    }
    let round_trip = |id: MessageId, bytes: Vec<u8>| {
        up.put(bytes).wait().unwrap();
        loop {
            let s = rx
                .recv_timeout(Duration::from_secs(5))
                .unwrap()
                .expect("delivery within 5 s");
            let env = Envelope::decode_unverified(&s.payload().to_bytes()).unwrap();
            if env.id == id {
                let h = Header {
                    id: MessageId::random(),
                    seq: 0,
                    sender: Sender::Rover,
                    t: 0.0,
                    prio: Priority::Command,
                    life: 60.0,
                };
                hop.put(Envelope::seal(
                    h,
                    &Payload::HopAck(HopAck { ids: vec![id] }),
                    &rover_hop,
                ))
                .wait()
                .unwrap();
                break;
            }
        }
    };
    b.with_inputs(&mut make)
        .bench_local_values(|(id, bytes)| round_trip(id, bytes));
    // Percentiles, which divan does not print: 1000 more round trips, timed one by one.
    let mut ms: Vec<f64> = (0..1000)
        .map(|_| {
            let (id, bytes) = make();
            let t0 = std::time::Instant::now();
            round_trip(id, bytes);
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let q = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    eprintln!(
        "link added latency over {} round trips: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        ms.len(),
        q(0.5),
        q(0.99),
        q(1.0)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
