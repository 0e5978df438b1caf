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

/// Network namespaces and veth pairs between them; removed on drop. Pair `k` joins
/// namespaces `a` and `b` with addresses `10.(231 + k).<subnet>.1` (at `a`) and `.2`.
struct Net {
    names: Vec<String>,
    /// (namespace a, device a, namespace b, device b).
    pairs: Vec<(String, String, String, String)>,
}

impl Net {
    /// Namespaces `rgd<tag><suffix>` and the pairs `(a, b)` (indices into `suffixes`).
    fn create(
        tag: &str,
        subnet: u8,
        suffixes: &[&str],
        pairs: &[(usize, usize)],
    ) -> Result<Net, String> {
        let mut n = Net {
            names: Vec::new(),
            pairs: Vec::new(),
        };
        for s in suffixes {
            let name = format!("rgd{tag}{s}");
            run(&["ip", "netns", "add", &name])?;
            run(&["ip", "-n", &name, "link", "set", "lo", "up"])?;
            n.names.push(name);
        }
        for (k, &(a, b)) in pairs.iter().enumerate() {
            let (na, nb) = (n.names[a].clone(), n.names[b].clone());
            let (da, db) = (format!("rgd{tag}v{k}a"), format!("rgd{tag}v{k}b"));
            run(&[
                "ip", "link", "add", &da, "type", "veth", "peer", "name", &db,
            ])?;
            run(&["ip", "link", "set", &da, "netns", &na])?;
            run(&["ip", "link", "set", &db, "netns", &nb])?;
            for (ns, dev, host) in [(&na, &da, 1), (&nb, &db, 2)] {
                let addr = format!("{}/30", addr(k, subnet, host));
                run(&["ip", "-n", ns, "addr", "add", &addr, "dev", dev])?;
                run(&["ip", "-n", ns, "link", "set", dev, "up"])?;
            }
            n.pairs.push((na, da, nb, db));
        }
        Ok(n)
    }

    /// 40 ms +- 20 ms each way and 3 % loss (TCP retransmits; Zenoh sees stalls) on both
    /// ends of every pair; the error when the kernel has no netem.
    fn impair(&self) -> Result<(), String> {
        for (na, da, nb, db) in &self.pairs {
            for (ns, dev) in [(na, da), (nb, db)] {
                run(&[
                    "ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem",
                    "delay", "40ms", "20ms", "loss", "3%",
                ])?;
            }
        }
        Ok(())
    }

    /// Takes pair `k` down (a partition) or up again.
    fn partition(&self, k: usize, down: bool) {
        let (na, da, _, _) = &self.pairs[k];
        run(&[
            "ip",
            "-n",
            na,
            "link",
            "set",
            da,
            if down { "down" } else { "up" },
        ])
        .unwrap();
    }

    /// No namespace has a route anywhere but its pairs and loopback.
    fn assert_closed(&self) {
        for ns in &self.names {
            let routes = output(&["ip", "-n", ns, "route"]);
            assert!(
                !routes.contains("default"),
                "{ns} has a default route: {routes}"
            );
        }
    }
}

/// The address of end `host` (1: a, 2: b) of pair `k`.
fn addr(k: usize, subnet: u8, host: u8) -> String {
    format!("10.{}.{subnet}.{host}", 231 + k)
}

impl Drop for Net {
    fn drop(&mut self) {
        for ns in &self.names {
            let _ = run(&["ip", "netns", "del", ns]);
        }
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
    ops_at(ns, mission, "main", args)
}

/// `ground ops` in namespace `ns`, on site `site`'s server there (port 7470).
fn ops_at(ns: &str, mission: &str, site: &str, args: &[&str]) -> Result<serde_json::Value, String> {
    let o = Command::new("ip")
        .args(["netns", "exec", ns])
        .arg(bin("ground"))
        .args([
            "ops",
            "--connect",
            "tcp/127.0.0.1:7470",
            "--mission",
            mission,
            "--site",
            site,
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
    let subnet = (std::process::id() % 200) as u8 + 20;
    let net = match Net::create(&tag, subnet, &["g", "l"], &[(0, 1)]) {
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
    net.assert_closed();
    let (ground_ns, link_ns) = (net.names[0].clone(), net.names[1].clone());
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
    let link_addr = format!("tcp/{}:7447", addr(0, subnet, 2));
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
        spawn_in(&link_ns, &dir, "link", &link, "link.log"),
        spawn_in(&link_ns, &dir, "rover", &rover, "rover.log"),
        spawn_in(&ground_ns, &dir, "ground", &server, "server.log"),
    ]);
    let gamma = |g: f64| {
        ops(
            &ground_ns,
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
    net.partition(0, true);
    for i in 3..6 {
        gamma(0.21 + 0.01 * i as f64);
    }
    std::thread::sleep(Duration::from_secs(4));
    net.partition(0, false);
    let healed_t = clock.now();
    let t0 = Instant::now();
    let state = loop {
        let s = ops(&ground_ns, mission, &["state"]);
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
    // When every link report on a bundle was missed, the rover's answer is the first word
    // of it, and the rover received it no earlier than the link took custody.
    for r in &state["requests"].as_array().unwrap()[3..] {
        let rec = &r["record"];
        let (what, t) = match rec["custody"].as_f64() {
            Some(t) => ("in the link's custody", t),
            None => (
                "received by the rover (no link report heard)",
                rec["received"].as_f64().unwrap_or_else(|| {
                    panic!(
                        "request {} has neither custody nor a receive time: {r}",
                        r["id"]
                    )
                }),
            ),
        };
        assert!(
            t >= healed_t - 1.0,
            "request {} was {what} at t = {t}, before the partition ended at {healed_t}",
            r["id"]
        );
    }
    // The archive: every bundle the rover numbered, up to the newest heard, no gap.
    std::thread::sleep(Duration::from_secs(3));
    assert_complete(&dir.join("server"), &dir);
}

/// The rover's downlink sequence numbers in a server's archive, sorted (duplicates
/// kept, so that a bundle archived twice shows).
fn rover_seqs(server_dir: &Path) -> Vec<u64> {
    let (recs, damaged) = ground::server::read_archive(server_dir).unwrap();
    assert_eq!(damaged, 0);
    let mut seqs: Vec<u64> = recs
        .iter()
        .filter_map(|r| shared::protocol::Envelope::decode_unverified(&r.bytes).ok())
        .filter(|e| e.sender == shared::protocol::Sender::Rover)
        .map(|e| e.seq)
        .collect();
    seqs.sort_unstable();
    seqs
}

/// Every bundle the rover numbered, from its first up to the newest archived, once.
fn assert_complete(server_dir: &Path, dir: &Path) {
    let mut seqs = rover_seqs(server_dir);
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
        "{}: the archive misses bundles: first {}, gaps {gaps:?}; see {}",
        server_dir.display(),
        seqs[0],
        dir.display()
    );
}

/// A main and a backup ground site in namespaces of their own, each with its own path to
/// the link's namespace and a path between the sites. The main site loses the link and
/// the backup (a partition around it) while its operator keeps submitting; the backup
/// takes the uplink authority and commands; the partition heals. Every command is in
/// effect at most once: the main site's before the partition applied (or superseded by a
/// newer one), the backup's applied, the main site's during the partition refused as
/// stale (fenced by the takeover) and never applied. Both archives end up holding every
/// bundle the rover numbered, and the same ones.
#[test]
fn two_ground_sites_survive_a_partition_and_a_takeover() {
    let tag = format!("{}s", std::process::id() % 10_000);
    let subnet = (std::process::id() % 200) as u8 + 21;
    // 0: main ground - link, 1: backup ground - link, 2: main ground - backup ground.
    let net = match Net::create(&tag, subnet, &["g", "b", "l"], &[(0, 2), (1, 2), (0, 1)]) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("skipped: the netem test needs root, network namespaces and tc netem ({e})");
            return;
        }
    };
    match net.impair() {
        Ok(()) => eprintln!("netem: 40 ms +- 20 ms, 3 % loss each way on all three pairs"),
        Err(e) => eprintln!("NOT IMPAIRED: no tc netem in this kernel ({e}); partition only"),
    }
    net.assert_closed();
    let (main_ns, backup_ns, link_ns) = (
        net.names[0].clone(),
        net.names[1].clone(),
        net.names[2].clone(),
    );
    let dir = temp_dir("netem-sites");
    let keys = MissionKeys::generate();
    let kp = keys.write(&dir).unwrap();
    let clock = MissionClock::starting_in(Duration::from_millis(1500), 0.0, 10.0).unwrap();
    let mission = "netem-sites";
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
    let (link_main, link_backup) = (
        format!("tcp/{}:7447", addr(0, subnet, 2)),
        format!("tcp/{}:7447", addr(1, subnet, 2)),
    );
    let main_wan = format!("tcp/{}:7471", addr(2, subnet, 1));
    let mut link: Vec<String> = vec![
        "--profile".into(),
        dir.join("link.toml").display().to_string(),
        "--ground-listen".into(),
        link_main.clone(),
        "--ground-listen".into(),
        link_backup.clone(),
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
    let server = |site: &str, peer: &str, connect: &[&str], listen: &[&str]| {
        let mut a: Vec<String> = vec![
            "serve".into(),
            "--site".into(),
            site.into(),
            "--peer-site".into(),
            peer.into(),
            "--state-dir".into(),
            dir.join(format!("server-{site}")).display().to_string(),
        ];
        for c in connect {
            a.extend(["--connect".to_string(), c.to_string()]);
        }
        for l in listen {
            a.extend(["--listen".to_string(), l.to_string()]);
        }
        a.extend(common(&kp.ground));
        a
    };
    let main = server(
        "main",
        "backup",
        &[&link_main],
        &["tcp/127.0.0.1:7470", &main_wan],
    );
    let backup = server(
        "backup",
        "main",
        &[&link_backup, &main_wan],
        &["tcp/127.0.0.1:7470"],
    );
    let _procs = Procs(vec![
        spawn_in(&link_ns, &dir, "link", &link, "link.log"),
        spawn_in(&link_ns, &dir, "rover", &rover, "rover.log"),
        spawn_in(&main_ns, &dir, "ground", &main, "server-main.log"),
        spawn_in(&backup_ns, &dir, "ground", &backup, "server-backup.log"),
    ]);
    let gamma = |ns: &str, site: &str, op: &str, g: f64| {
        ops_at(
            ns,
            mission,
            site,
            &["submit", "--operator", op, "--gamma", &g.to_string()],
        )
        .unwrap()
    };
    let settled = |s: &serde_json::Value, n: usize| {
        let reqs = s["requests"].as_array().unwrap();
        reqs.len() == n
            && reqs.iter().all(|r| {
                let st = r["record"]["status"].as_str();
                st == Some("rejected") || r["record"]["applied"].is_number()
            })
    };
    let wait = |ns: &str, site: &str, what: &str, cond: &dyn Fn(&serde_json::Value) -> bool| {
        let t0 = Instant::now();
        loop {
            let s = ops_at(ns, mission, site, &["state"]);
            if let Ok(s) = &s
                && cond(s)
            {
                return s.clone();
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "{what}: {s:?}; see {}",
                dir.display()
            );
            std::thread::sleep(Duration::from_millis(500));
        }
    };
    for i in 0..3 {
        gamma(&main_ns, "main", "alice", 0.21 + 0.01 * i as f64);
    }
    wait(
        &main_ns,
        "main",
        "the main site's first commands settled",
        &|s| settled(s, 3) && s["telemetry"]["gamma"].as_f64() == Some(0.23),
    );
    // The main site loses the link and the backup; its operator goes on submitting.
    net.partition(0, true);
    net.partition(2, true);
    for g in [0.31, 0.32] {
        gamma(&main_ns, "main", "alice", g);
    }
    // The backup site takes the uplink authority and commands.
    ops_at(
        &backup_ns,
        mission,
        "backup",
        &["takeover", "--operator", "carol"],
    )
    .unwrap();
    for g in [0.41, 0.42] {
        gamma(&backup_ns, "backup", "carol", g);
    }
    let b = wait(
        &backup_ns,
        "backup",
        "the backup's commands settled",
        &|s| settled(s, 2) && s["telemetry"]["gamma"].as_f64() == Some(0.42),
    );
    std::thread::sleep(Duration::from_secs(2));
    net.partition(0, false);
    net.partition(2, false);
    // The main site's partition-time commands now reach the rover: fenced.
    let m = wait(
        &main_ns,
        "main",
        "the main site's commands settled after the partition",
        &|s| settled(s, 5),
    );
    let reqs = m["requests"].as_array().unwrap();
    for r in &reqs[..3] {
        let rec = &r["record"];
        match rec["status"].as_str() {
            Some("accepted") => assert!(rec["applied"].is_number(), "{r}"),
            Some("rejected") => assert_eq!(rec["rejection_code"], "superseded", "{r}"),
            other => panic!("main's request {} ended {other:?}", r["id"]),
        }
    }
    for r in &reqs[3..] {
        let rec = &r["record"];
        assert_eq!(
            rec["rejection_code"], "stale",
            "fenced by the takeover: {r}"
        );
        assert!(!rec["applied"].is_number(), "{r}");
    }
    for r in b["requests"].as_array().unwrap() {
        let rec = &r["record"];
        match rec["status"].as_str() {
            Some("accepted") => assert!(rec["applied"].is_number(), "{r}"),
            Some("rejected") => assert_eq!(rec["rejection_code"], "superseded", "{r}"),
            other => panic!("backup's request {} ended {other:?}", r["id"]),
        }
    }
    let s = ops_at(&backup_ns, mission, "backup", &["state"]).unwrap();
    assert_eq!(
        s["telemetry"]["gamma"].as_f64(),
        Some(0.42),
        "the backup's gamma in force"
    );
    assert_eq!(s["authority"]["operator"], "carol");
    // Both archives complete, and the same.
    let (dm, db) = (dir.join("server-main"), dir.join("server-backup"));
    let t0 = Instant::now();
    while rover_seqs(&dm) != rover_seqs(&db) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the two sites' archives did not converge ({} and {} rover bundles); see {}",
            rover_seqs(&dm).len(),
            rover_seqs(&db).len(),
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    assert_complete(&dm, &dir);
    assert_complete(&db, &dir);
}
