//! Custody that is custody: the released binaries under faults and hostile input.
//!
//! - the link killed (SIGKILL) with commands in its custody, during an uplink outage,
//!   and restarted: every command is delivered and applied exactly once, and one whose
//!   lifetime ended while the link was down is reported `expired` to the ground;
//! - the rover's disk full (a tmpfs the test mounts; root only), then the rover killed:
//!   no command is lost or applied twice, none older overrides a newer one, and the
//!   rover ends with the gamma sent last;
//! - a flood of forged and malformed envelopes on both networks: the link's and the
//!   rover's memory stay bounded, the rover's journal does not grow, and a valid
//!   command afterwards is answered promptly.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::{Duration, Instant};

use shared::protocol::{
    Command, Envelope, Header, Keyring, MessageId, MissionKey, ModeCommand, Payload, Priority,
    RiskSettings, Sender,
};
use system_tests::{Mission, simple_profile, wait_for};
use zenoh::Wait;

fn gamma(g: f64) -> Command {
    let mut s = RiskSettings::default();
    s.gamma = g;
    Command::RiskSettings { settings: s }
}

/// Accepted-command records in the rover's journal, per command id.
fn journal_accepted(dir: &Path) -> std::collections::HashMap<MessageId, usize> {
    let (_, recs, _) = autonomy::journal::Journal::open(dir).unwrap();
    let mut n = std::collections::HashMap::new();
    for r in recs {
        if let autonomy::journal::Record::Accepted { envelope, .. } = r {
            let e = Envelope::decode_unverified(&envelope).unwrap();
            *n.entry(e.id).or_insert(0) += 1;
        }
    }
    n
}

#[test]
fn a_killed_link_loses_nothing_it_had_in_custody() {
    // The uplink opens at mission time 40 s (time scale 10: 4 s of wall time after the
    // start): commands wait in the link's custody until then.
    let mut m = Mission::start(
        "custody_link_kill",
        &simple_profile((40.0, 1e9), (-1e6, 1e9), 1.0, 0.0, 0.0),
        10.0,
    );
    let mut st = m.station();
    let mut sent = Vec::new();
    for k in 0..12 {
        sent.push(st.send_command(gamma(0.05 + 0.01 * k as f64), 3600.0));
    }
    // One that expires while the link is down.
    let short = st.send_command(gamma(0.5), 15.0);
    let all = sent.iter().copied().chain([short]).collect::<Vec<_>>();
    assert!(
        wait_for(&mut st, Duration::from_secs(10), |s| all
            .iter()
            .all(|&i| s.commands[i].custody.is_some())),
        "custody not accepted; see {}",
        m.dir.display()
    );
    assert!(m.clock.now() < 30.0, "too slow to test the outage");
    m.kill_link();
    // Down until after the short command's lifetime ended (mission time ~25 s).
    while m.clock.now() < 28.0 {
        std::thread::sleep(Duration::from_millis(20));
    }
    m.start_link();
    let done = wait_for(&mut st, Duration::from_secs(30), |s| {
        sent.iter().all(|&i| s.commands[i].applied.is_some())
            && s.commands[short].link_outcome.as_deref() == Some("expired")
    });
    assert!(
        done,
        "not every command in custody was applied, or the expiry was not reported: {:?}; see {}",
        all.iter()
            .map(|&i| (st.commands[i].stage(), st.commands[i].link_outcome.clone()))
            .collect::<Vec<_>>(),
        m.dir.display()
    );
    // Exactly once in effect, in order: the last gamma sent is the one in force.
    let acc = journal_accepted(&m.dir.join("rover-state"));
    for &i in &sent {
        assert_eq!(
            acc.get(&MessageId::parse_hex(&st.commands[i].id).unwrap()),
            Some(&1)
        );
    }
    assert!(!acc.contains_key(&MessageId::parse_hex(&st.commands[short].id).unwrap()));
    let last = wait_for(&mut st, Duration::from_secs(10), |s| {
        s.heard
            .telemetry
            .last()
            .is_some_and(|t| (t.settings.gamma - 0.16).abs() < 1e-9)
    });
    assert!(last, "the rover does not hold the last gamma sent");
}

/// Mounts a tmpfs of `kib` KiB at `dir` (root only); `None` where that is not possible.
fn mount_small_disk(dir: &Path, kib: u32) -> Option<Unmount> {
    std::fs::create_dir_all(dir).ok()?;
    let ok = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", &format!("size={kib}k"), "tmpfs"])
        .arg(dir)
        .status()
        .ok()?
        .success();
    ok.then(|| Unmount(dir.to_path_buf()))
}

struct Unmount(std::path::PathBuf);
impl Drop for Unmount {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

/// Fills the file system of `dir` (a filler file); returns its path.
fn fill(dir: &Path) -> std::path::PathBuf {
    use std::io::Write;
    let p = dir.join("filler");
    let mut f = std::fs::File::create(&p).unwrap();
    let block = vec![0u8; 4096];
    while f.write_all(&block).is_ok() {}
    let _ = f.sync_all();
    p
}

#[test]
fn a_full_disk_and_a_killed_rover_lose_no_command() {
    let probe = std::env::temp_dir().join(format!("rgd-mount-probe-{}", std::process::id()));
    let Some(probe_mount) = mount_small_disk(&probe, 64) else {
        eprintln!(
            "SKIPPED a_full_disk_and_a_killed_rover_lose_no_command: mounting a tmpfs needs root"
        );
        return;
    };
    drop(probe_mount);
    let mut m = Mission::start(
        "custody_full_disk",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.1, 0.05),
        10.0,
    );
    let mut st = m.station();
    let state = m.dir.join("rover-state");
    // Restart the rover on a small disk of its own.
    m.kill_rover();
    let _ = std::fs::remove_dir_all(&state);
    let _disk = mount_small_disk(&state, 2048).expect("tmpfs");
    m.start_rover();
    let first = st.send_command(gamma(0.11), 3600.0);
    assert!(wait_for(&mut st, Duration::from_secs(20), |s| s.commands
        [first]
        .applied
        .is_some()));
    // The disk fills up: commands are neither journaled nor answered, and stay with
    // the link.
    let filler = fill(&state);
    // The journal file's last page may still have room for a few records: send until
    // one goes unanswered (the disk is really full for the rover then).
    let mut during = Vec::new();
    let mut withheld = None;
    for k in 0..60 {
        let i = st.send_command(gamma(0.20 + 0.001 * k as f64), 3600.0);
        during.push(i);
        if !wait_for(&mut st, Duration::from_millis(1500), |s| {
            s.commands[i].status.is_some()
        }) {
            withheld = Some(i);
            break;
        }
    }
    let withheld = withheld.expect("the full disk never stopped the rover journaling");
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(3) {
        st.poll();
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(
        st.commands[withheld].status.is_none(),
        "answered without a journal write"
    );
    assert!(m.rover_alive(), "a full disk killed the rover");
    // Space again: the link's retransmissions are journaled and applied.
    std::fs::remove_file(&filler).unwrap();
    assert!(
        wait_for(&mut st, Duration::from_secs(30), |s| during
            .iter()
            .all(|&i| s.commands[i].applied.is_some()
                || s.commands[i].rejection_code.as_deref()
                    == Some("superseded"))),
        "commands sent while the disk was full were lost: {:?}; see {}",
        during
            .iter()
            .map(|&i| st.commands[i].stage())
            .collect::<Vec<_>>(),
        m.dir.display()
    );
    // Killed between more commands, restarted.
    let mut after = Vec::new();
    for k in 0..3 {
        after.push(st.send_command(gamma(0.30 + 0.01 * k as f64), 3600.0));
    }
    std::thread::sleep(Duration::from_millis(150));
    m.kill_rover();
    m.start_rover();
    assert!(
        wait_for(&mut st, Duration::from_secs(30), |s| after
            .iter()
            .all(|&i| s.commands[i].applied.is_some()
                || s.commands[i].rejection_code.as_deref()
                    == Some("superseded"))),
        "commands lost across the rover's restart; see {}",
        m.dir.display()
    );
    let acc = journal_accepted(&state);
    for &i in during.iter().chain(&after).chain([&first]) {
        let n = acc
            .get(&MessageId::parse_hex(&st.commands[i].id).unwrap())
            .copied()
            .unwrap_or(0);
        // A command may be refused as superseded (a newer one of its kind overtook it
        // on the lossy link); none is accepted twice.
        assert!(n <= 1, "accepted {n} times");
        if st.commands[i].status.as_deref() == Some("rejected") {
            assert_eq!(st.commands[i].rejection_code.as_deref(), Some("superseded"));
        }
    }
    let last = wait_for(&mut st, Duration::from_secs(15), |s| {
        s.heard
            .telemetry
            .last()
            .is_some_and(|t| (t.settings.gamma - 0.32).abs() < 1e-9)
    });
    assert!(last, "the rover does not hold the last gamma sent");
}

fn rss_kib(pid: u32) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_flood_of_forged_envelopes_is_bounded_and_a_valid_command_is_still_answered() {
    let m = Mission::start(
        "custody_flood",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.2, 0.0, 0.0),
        10.0,
    );
    let mut st = m.station();
    let ok = st.send_command(
        Command::Mode {
            mode: ModeCommand::Pause,
        },
        3600.0,
    );
    assert!(wait_for(&mut st, Duration::from_secs(15), |s| s.commands
        [ok]
        .applied
        .is_some()));
    let link_pid = m.link.as_ref().unwrap().id();
    let rover_pid = m.rover.as_ref().unwrap().id();
    let journal = m.dir.join("rover-state").join("journal.bin");
    let journal_before = std::fs::metadata(&journal).unwrap().len();
    let (link0, rover0) = (rss_kib(link_pid), rss_kib(rover_pid));
    // Forgers on both networks: wrong keys, right keys on the wrong hop, garbage.
    let ground_net = transport::open_session(&transport::Endpoints {
        connect: vec![format!("tcp/127.0.0.1:{}", m.ground_port)],
        ..Default::default()
    })
    .unwrap();
    let rover_net = m.rover_network_session();
    let keys = st.keys().clone();
    // Blocking publishers: every envelope of the flood is really sent (the default
    // drops what the network does not take at once).
    let publisher = |s: &zenoh::Session, k: &str| {
        s.declare_publisher(k.to_string())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap()
    };
    let g_up = publisher(&ground_net, &keys.uplink);
    let r_up = publisher(&rover_net, &keys.uplink);
    let r_down = publisher(&rover_net, &keys.downlink);
    let forged = Keyring {
        command: MissionKey::generate(),
        hop: MissionKey::generate(),
    };
    let sent_at = Instant::now();
    let mut n = 0u64;
    for k in 0..21_000u64 {
        let h = Header {
            id: MessageId::random(),
            seq: 10_000 + k,
            sender: Sender::Ground,
            t: m.clock.now(),
            prio: Priority::Command,
            life: 3600.0,
        };
        let bytes = match k % 4 {
            0 => Envelope::seal_for_link(h, &Payload::Command(gamma(0.9)), &forged),
            1 => {
                let mut b = Envelope::seal_for_link(h, &Payload::Command(gamma(0.9)), &forged);
                b.extend_from_slice(b"trailing");
                b
            }
            2 => format!("not cbor {k}").into_bytes(),
            _ => {
                let mut b = Envelope::seal_for_link(h, &Payload::Command(gamma(0.9)), &forged);
                let n = b.len();
                b[n / 2] ^= 0xff;
                b
            }
        };
        match k % 3 {
            0 => g_up.put(bytes).wait().unwrap(),
            1 => r_up.put(bytes).wait().unwrap(),
            _ => r_down.put(bytes).wait().unwrap(),
        }
        n += 1;
        if k % 500 == 0 {
            st.poll();
        }
    }
    let flood_s = sent_at.elapsed().as_secs_f64();
    // A valid command right after the flood is answered promptly.
    let t = Instant::now();
    let good = st.send_command(gamma(0.21), 3600.0);
    assert!(
        wait_for(&mut st, Duration::from_secs(15), |s| s.commands[good]
            .status
            .as_deref()
            == Some("accepted")),
        "no answer to a valid command after the flood; see {}",
        m.dir.display()
    );
    let answer_s = t.elapsed().as_secs_f64();
    let (link1, rover1) = (rss_kib(link_pid), rss_kib(rover_pid));
    let journal_after = std::fs::metadata(&journal).unwrap().len();
    eprintln!(
        "flood: {n} envelopes in {flood_s:.1} s; valid command answered {answer_s:.2} s after; RSS link {link0} -> {link1} KiB, rover {rover0} -> {rover1} KiB; journal {journal_before} -> {journal_after} bytes"
    );
    assert!(answer_s < 5.0, "answered only after {answer_s:.1} s");
    assert!(
        link1 < link0 + 64 * 1024,
        "link RSS grew from {link0} to {link1} KiB"
    );
    assert!(
        rover1 < rover0 + 64 * 1024,
        "rover RSS grew from {rover0} to {rover1} KiB"
    );
    // The good command's own records only: no rejection records for the flood.
    assert!(
        journal_after < journal_before + 4096,
        "the journal grew from {journal_before} to {journal_after} bytes"
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(15), |s| s
            .heard
            .telemetry
            .last()
            .is_some_and(|t| t.health.unauthenticated > 0)),
        "the rover does not count what it dropped"
    );
    let health = st.heard.telemetry.last().map(|t| t.health.clone()).unwrap();
    assert_eq!(health.rejected, 0, "{health:?}");
    // The flood really arrived: the link refused or counted what it got on the ground
    // side, the rover dropped what it got directly.
    let l = st.heard.link_status.clone().unwrap();
    eprintln!(
        "flood: rover dropped {} unauthenticated; link ground side refused {}, unanswered {}, inbound dropped {}",
        health.unauthenticated,
        l.uplink.counters.refused,
        l.uplink.counters.unanswered,
        l.uplink.counters.inbound_dropped
    );
    assert!(
        l.uplink.counters.refused
            + l.uplink.counters.unanswered
            + l.uplink.counters.inbound_dropped
            >= 6000,
        "{:?}",
        l.uplink.counters
    );
}
