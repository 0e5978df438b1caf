//! Real network faults between the ground site and the link site: two Linux network
//! namespaces joined by a veth pair with `tc netem` delay, jitter and loss, and a
//! partition (the pair taken down) in the middle of the mission. The ground command
//! server and its client run in the ground namespace; the link and the rover in the link
//! namespace. Every command submitted (also during the partition) is in effect exactly
//! once, and the server's archive ends up with every bundle the rover sent (its downlink
//! sequence numbers without a gap). The namespaces have no route anywhere else, so
//! nothing can be sent outside them. Root only (and `ip`): skipped with a message
//! otherwise; where the kernel has no netem qdisc it runs without delay and loss and
//! says so. Set up and torn down by the test itself.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use shared::clock::MissionClock;
use shared::protocol::MissionKeys;
use system_tests::{bin, simple_profile, temp_dir};

fn run(args: &[&str]) -> Result<(), String> {
    let o = Command::new(args[0])
        .args(&args[1..])
        .output()
        .map_err(|e| format!("{}: {e}", args[0]))?;
    if o.status.success() {
        Ok(())
    } else {
        Err(format!(
            "{}: {}",
            args.join(" "),
            String::from_utf8_lossy(&o.stderr).trim()
        ))
    }
}

fn output(args: &[&str]) -> String {
    let o = Command::new(args[0]).args(&args[1..]).output().unwrap();
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// Two namespaces and the veth pair between them; removed on drop.
struct Net {
    ground: String,
    link: String,
    veth_g: String,
}

impl Net {
    fn create(tag: &str, subnet: u8) -> Result<Net, String> {
        let n = Net {
            ground: format!("rgd{tag}g"),
            link: format!("rgd{tag}l"),
            veth_g: format!("rgd{tag}vg"),
        };
        let veth_l = format!("rgd{tag}vl");
        let (g, l) = (n.ground.as_str(), n.link.as_str());
        let ga = format!("10.231.{subnet}.1/30");
        let la = format!("10.231.{subnet}.2/30");
        run(&["ip", "netns", "add", g])?;
        run(&["ip", "netns", "add", l])?;
        run(&[
            "ip", "link", "add", &n.veth_g, "type", "veth", "peer", "name", &veth_l,
        ])?;
        run(&["ip", "link", "set", &n.veth_g, "netns", g])?;
        run(&["ip", "link", "set", &veth_l, "netns", l])?;
        for (ns, dev, addr) in [
            (g, n.veth_g.as_str(), ga.as_str()),
            (l, veth_l.as_str(), la.as_str()),
        ] {
            run(&["ip", "-n", ns, "addr", "add", addr, "dev", dev])?;
            run(&["ip", "-n", ns, "link", "set", dev, "up"])?;
            run(&["ip", "-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(n)
    }

    /// 40 ms +- 20 ms each way and 3 % loss (TCP retransmits; Zenoh sees stalls) on both
    /// ends of the pair; the error when the kernel has no netem.
    fn impair(&self) -> Result<(), String> {
        let veth_l = self.veth_g.replace("vg", "vl");
        for (ns, dev) in [(&self.ground, &self.veth_g), (&self.link, &veth_l)] {
            run(&[
                "ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem",
                "delay", "40ms", "20ms", "loss", "3%",
            ])?;
        }
        Ok(())
    }

    fn partition(&self, down: bool) {
        run(&[
            "ip",
            "-n",
            &self.ground,
            "link",
            "set",
            &self.veth_g,
            if down { "down" } else { "up" },
        ])
        .unwrap();
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        let _ = run(&["ip", "netns", "del", &self.ground]);
        let _ = run(&["ip", "netns", "del", &self.link]);
    }
}

struct Procs(Vec<Child>);

impl Drop for Procs {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn spawn_in(ns: &str, dir: &Path, name: &str, args: &[String], log: &str) -> Child {
    let f = std::fs::File::create(dir.join(log)).unwrap();
    Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(bin(name))
        .args(args)
        .stdin(Stdio::null())
        .stdout(f.try_clone().unwrap())
        .stderr(f)
        .spawn()
        .unwrap()
}

fn ops(ns: &str, mission: &str, args: &[&str]) -> Result<serde_json::Value, String> {
    let o = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(bin("ground"))
        .args([
            "ops",
            "--connect",
            "tcp/127.0.0.1:7470",
            "--mission",
            mission,
        ])
        .args(["--timeout-s", "20"])
        .args(args)
        .output()
        .unwrap();
    if o.status.success() {
        serde_json::from_slice(&o.stdout).map_err(|e| e.to_string())
    } else {
        Err(String::from_utf8_lossy(&o.stderr).to_string())
    }
}

#[test]
fn commands_and_the_archive_survive_delay_loss_and_a_partition() {
    let tag = format!("{}", std::process::id() % 10_000);
    let net = match Net::create(&tag, (std::process::id() % 200) as u8 + 20) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("skipped: the netem test needs root, network namespaces and tc netem ({e})");
            return;
        }
    };
    // Where the kernel has no netem (some containers), the namespaces, the pair and the
    // partition still run, and the test says what it could not impose.
    match net.impair() {
        Ok(()) => eprintln!("netem: 40 ms +- 20 ms, 3 % loss each way"),
        Err(e) => eprintln!("NOT IMPAIRED: no tc netem in this kernel ({e}); partition only"),
    }
    // Nothing can leave the namespaces: no default route, only the pair and loopback.
    for ns in [&net.ground, &net.link] {
        let routes = output(&["ip", "-n", ns, "route"]);
        assert!(
            !routes.contains("default"),
            "{ns} has a default route: {routes}"
        );
    }
    let dir = temp_dir("netem");
    let keys = MissionKeys::generate();
    let kp = keys.write(&dir).unwrap();
    let clock = MissionClock::starting_in(Duration::from_millis(1500), 0.0, 10.0).unwrap();
    let mission = "netem";
    std::fs::write(
        dir.join("link.toml"),
        simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
    )
    .unwrap();
    let common = |key: &Path| {
        let mut a: Vec<String> = vec!["--mission".into(), mission.into(), "--key-file".into()];
        a.push(key.display().to_string());
        a.extend(clock.to_args());
        a
    };
    let subnet = (std::process::id() % 200) as u8 + 20;
    let link_addr = format!("tcp/10.231.{subnet}.2:7447");
    let mut link: Vec<String> = vec![
        "--profile".into(),
        dir.join("link.toml").display().to_string(),
        "--ground-listen".into(),
        link_addr.clone(),
        "--rover-listen".into(),
        "tcp/127.0.0.1:7448".into(),
        "--status-period-ms".into(),
        "200".into(),
        "--state-dir".into(),
        dir.join("link-state").display().to_string(),
    ];
    link.extend(common(&kp.link));
    let mut rover: Vec<String> = vec![
        "--connect".into(),
        "tcp/127.0.0.1:7448".into(),
        "--heartbeat-s".into(),
        "2".into(),
        "--state-dir".into(),
        dir.join("rover-state").display().to_string(),
    ];
    rover.extend(common(&kp.rover));
    let mut server: Vec<String> = vec![
        "serve".into(),
        "--connect".into(),
        link_addr,
        "--listen".into(),
        "tcp/127.0.0.1:7470".into(),
        "--state-dir".into(),
        dir.join("server").display().to_string(),
    ];
    server.extend(common(&kp.ground));
    let _procs = Procs(vec![
        spawn_in(&net.link, &dir, "link", &link, "link.log"),
        spawn_in(&net.link, &dir, "rover", &rover, "rover.log"),
        spawn_in(&net.ground, &dir, "ground", &server, "server.log"),
    ]);
    let gamma = |g: f64| {
        ops(
            &net.ground,
            mission,
            &["submit", "--operator", "alice", "--gamma", &g.to_string()],
        )
        .unwrap()
    };
    for i in 0..3 {
        gamma(0.21 + 0.01 * i as f64);
    }
    std::thread::sleep(Duration::from_secs(2));
    // The sites lose each other for 4 s (40 mission seconds); the operator keeps working.
    net.partition(true);
    for i in 3..6 {
        gamma(0.21 + 0.01 * i as f64);
    }
    std::thread::sleep(Duration::from_secs(4));
    net.partition(false);
    let healed_t = clock.now();
    let t0 = Instant::now();
    let state = loop {
        let s = ops(&net.ground, mission, &["state"]);
        if let Ok(s) = &s {
            let reqs = s["requests"].as_array().unwrap();
            let settled = reqs.len() == 6
                && reqs.iter().all(|r| {
                    let st = r["record"]["status"].as_str();
                    st == Some("rejected") || r["record"]["applied"].is_number()
                });
            if settled && s["telemetry"]["gamma"].as_f64() == Some(0.26) {
                break s.clone();
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the commands did not all settle after the partition: {s:?}; see {}",
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    // In effect once each: accepted and applied, or refused as superseded by a newer one
    // (never for its sequence number); the newest is in force.
    for r in state["requests"].as_array().unwrap() {
        let rec = &r["record"];
        match rec["status"].as_str() {
            Some("accepted") => assert!(rec["applied"].is_number(), "{r}"),
            Some("rejected") => assert_eq!(rec["rejection_code"], "superseded", "{r}"),
            other => panic!("request {} ended {other:?}", r["id"]),
        }
    }
    // The partition was real: what was submitted during it reached the link only after.
    for r in &state["requests"].as_array().unwrap()[3..] {
        let custody = r["record"]["custody"].as_f64().unwrap();
        assert!(
            custody >= healed_t - 1.0,
            "request {} was in the link's custody at t = {custody}, before the partition ended at {healed_t}",
            r["id"]
        );
    }
    // The archive: every bundle the rover numbered, up to the newest heard, no gap.
    std::thread::sleep(Duration::from_secs(3));
    let (recs, damaged) = ground::server::read_archive(&dir.join("server")).unwrap();
    assert_eq!(damaged, 0);
    let mut seqs: Vec<u64> = recs
        .iter()
        .filter_map(|r| shared::protocol::Envelope::decode_unverified(&r.bytes).ok())
        .filter(|e| e.sender == shared::protocol::Sender::Rover)
        .map(|e| e.seq)
        .collect();
    seqs.sort_unstable();
    let n = seqs.len();
    seqs.dedup();
    assert_eq!(n, seqs.len(), "a bundle archived twice");
    assert!(n > 10, "only {n} bundles archived");
    let gaps: Vec<(u64, u64)> = seqs
        .windows(2)
        .filter(|w| w[1] != w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(
        gaps.is_empty() && seqs[0] <= 1,
        "the archive misses bundles: first {}, gaps {gaps:?}; see {}",
        seqs[0],
        dir.display()
    );
}
