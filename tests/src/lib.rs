//! Test harness: starts the real `link` and `rover` binaries on loopback ports of their
//! own, and a real ground [`Station`] in the test process, so tests talk real Zenoh
//! through the real link. Every wait is bounded.
//!
//! The binaries are looked up next to the test executable's directory
//! (`target/release/`); build them first (`cargo build --release`, as `scripts/test`
//! does).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ground::station::Station;
use shared::clock::MissionClock;
use shared::protocol::{KeyPaths, MissionKeys};
use zenoh::Wait;

/// Path of a workspace binary (`rover`, `link`, `ground`) built in the same profile.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/release/deps/<test> -> target/release/<name>
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target directory");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "binary {} is missing: run `cargo build --release` first",
        p.display()
    );
    p
}

/// Runs `ground rehearse SCENARIO --lockstep ARGS --out OUT` and asserts it succeeded.
pub fn rehearse_lockstep(scenario: &Path, out: &Path, args: &[&str]) {
    let mut a = vec!["--lockstep"];
    a.extend_from_slice(args);
    rehearse(scenario, out, &a);
}

/// Runs `ground rehearse SCENARIO ARGS --out OUT` and asserts it succeeded.
pub fn rehearse(scenario: &Path, out: &Path, args: &[&str]) {
    let o = std::process::Command::new(bin("ground"))
        .arg("rehearse")
        .arg(scenario)
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .expect("running ground rehearse");
    assert!(
        o.status.success(),
        "ground rehearse {} {args:?} failed:\n{}\n{}",
        scenario.display(),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Starts binary `name` with `args`, its output appended to `dir/log`.
pub fn spawn_logged(dir: &Path, name: &str, args: Vec<String>, log: &str) -> Child {
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join(log))
        .unwrap();
    let f2 = f.try_clone().unwrap();
    Command::new(bin(name))
        .args(args)
        .stdin(Stdio::null())
        .stdout(f)
        .stderr(f2)
        .spawn()
        .unwrap()
}

/// Several rovers of one mission behind one link process (`link --rover A ... --rover
/// B ...`), each rover with its own keys, state directory and station.
pub struct Fleet {
    pub dir: PathBuf,
    pub name: String,
    pub rovers: Vec<String>,
    /// Each rover's keys (in the order of `rovers`).
    pub keys: Vec<MissionKeys>,
    pub clock: MissionClock,
    pub ground_port: u16,
    pub rover_port: u16,
    pub children: Vec<Child>,
}

impl Fleet {
    /// Writes `profile`, starts one link serving `rovers` and one rover process each.
    pub fn start(test: &str, profile: &str, time_scale: f64, rovers: &[&str]) -> Fleet {
        let dir = temp_dir(test);
        std::fs::write(dir.join("link.toml"), profile).unwrap();
        let clock =
            MissionClock::starting_in(Duration::from_millis(1500), 0.0, time_scale).unwrap();
        let name = test.replace('_', "-");
        let (ground_port, rover_port) = (
            transport::free_local_port().unwrap(),
            transport::free_local_port().unwrap(),
        );
        let mut common = vec!["--mission".to_string(), name.clone()];
        common.extend(clock.to_args());
        let mut link = vec![
            "--profile".to_string(),
            dir.join("link.toml").display().to_string(),
            "--ground-listen".into(),
            format!("tcp/127.0.0.1:{ground_port}"),
            "--rover-listen".into(),
            format!("tcp/127.0.0.1:{rover_port}"),
            "--status-period-ms".into(),
            "100".into(),
            "--state-dir".into(),
            dir.join("link-state").display().to_string(),
        ];
        link.extend(common.clone());
        let mut keys = Vec::new();
        let mut paths = Vec::new();
        for r in rovers {
            let d = dir.join(r);
            std::fs::create_dir_all(&d).unwrap();
            let k = MissionKeys::generate();
            let p = k.write(&d).unwrap();
            link.extend([
                "--rover".to_string(),
                r.to_string(),
                "--key-file".into(),
                p.link.display().to_string(),
            ]);
            keys.push(k);
            paths.push(p);
        }
        let mut children = vec![spawn_logged(&dir, "link", link, "link.log")];
        for (r, p) in rovers.iter().zip(&paths) {
            let mut a = vec![
                "--rover".to_string(),
                r.to_string(),
                "--connect".into(),
                format!("tcp/127.0.0.1:{rover_port}"),
                "--state-dir".into(),
                dir.join(r).join("rover-state").display().to_string(),
                "--key-file".into(),
                p.rover.display().to_string(),
                "--heartbeat-s".into(),
                "5".into(),
            ];
            a.extend(common.clone());
            children.push(spawn_logged(&dir, "rover", a, &format!("{r}.log")));
        }
        Fleet {
            dir,
            name,
            rovers: rovers.iter().map(|r| r.to_string()).collect(),
            keys,
            clock,
            ground_port,
            rover_port,
            children,
        }
    }

    /// The key expressions of rover `i`.
    pub fn key_exprs(&self, i: usize) -> shared::protocol::keys::Keys {
        shared::protocol::keys::Keys::for_rover(&self.name, &self.rovers[i]).unwrap()
    }

    /// A station of rover `i` on the ground network, once the link is heard.
    pub fn station(&self, i: usize) -> Station {
        let session = transport::open_session(&transport::Endpoints {
            connect: vec![format!("tcp/127.0.0.1:{}", self.ground_port)],
            ..Default::default()
        })
        .unwrap();
        let mut st = Station::new(
            session,
            &self.key_exprs(i),
            self.keys[i].ground(),
            self.clock,
        )
        .unwrap();
        assert!(
            wait_for(&mut st, Duration::from_secs(15), |s| s.link_heard()),
            "link not heard by {}'s station; see {}",
            self.rovers[i],
            self.dir.display()
        );
        st
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        for c in &mut self.children {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Reads an MCAP recording back with the Python `mcap` library
/// (`tests/python/check_mcap.py`: every channel's encoding and schema, every message
/// decoded) and returns its JSON summary; panics with the checker's error.
pub fn check_mcap(path: &Path) -> serde_json::Value {
    run_check_mcap(path, &[])
}

/// Reads the MCAP recording of a ground process that was killed (no summary) with the
/// standard `mcap` reader, linearly, up to where it stops (`check_mcap.py --cut-short`):
/// counts per topic, the `/ground/operations` records, and how reading stopped.
pub fn check_mcap_cut_short(path: &Path) -> serde_json::Value {
    run_check_mcap(path, &["--cut-short"])
}

fn run_check_mcap(path: &Path, args: &[&str]) -> serde_json::Value {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let o = Command::new(root.join(".venv/bin/python"))
        .arg(root.join("tests/python/check_mcap.py"))
        .arg(path)
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "MCAP check {args:?} of {} failed: {}",
        path.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Whether a command record (as in a report's JSON) may be waiting for the relay's next
/// pass: radiated and not answered. On the 2 %-loss relay a lost transmission, of the
/// command or of the rover's answer, is sent again about a round trip (960 s) later, late
/// in or after the 1200 s pass, and then waits in the link for the pass at 7200 s, after a
/// one-hour rehearsal's end. Callers check that their link lost something.
pub fn awaits_next_pass(c: &serde_json::Value) -> bool {
    c["attempts"].as_u64().unwrap_or(0) >= 1 && c["applied"].is_null() && c["status"].is_null()
}

/// A fresh temporary directory for one test.
pub fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "rgd-test-{name}-{}-{}",
        std::process::id(),
        shared::clock::unix_ms_now()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Link and rover processes of one test, with a ground station.
pub struct Mission {
    pub dir: PathBuf,
    pub name: String,
    /// Every key of the mission; each process gets only its own file of `key_paths`.
    pub keys: MissionKeys,
    pub key_paths: KeyPaths,
    pub clock: MissionClock,
    pub ground_port: u16,
    pub rover_port: u16,
    pub link: Option<Child>,
    pub rover: Option<Child>,
    pub heartbeat_s: f64,
    /// When set, the rover gets this Zenoh configuration file instead of `--connect`.
    pub rover_zenoh_config: Option<PathBuf>,
    /// Further rover arguments (e.g. `--scenario` for the autonomy).
    pub rover_args: Vec<String>,
}

impl Mission {
    /// Writes `profile` (link profile TOML), starts the link and the rover.
    /// Mission time 0 is 1.5 s of wall time after this call.
    pub fn start(test: &str, profile: &str, time_scale: f64) -> Mission {
        Self::start_with(test, profile, time_scale, Vec::new())
    }

    /// As [`Mission::start`], with further rover arguments.
    pub fn start_with(
        test: &str,
        profile: &str,
        time_scale: f64,
        rover_args: Vec<String>,
    ) -> Mission {
        let dir = temp_dir(test);
        let keys = MissionKeys::generate();
        let key_paths = keys.write(&dir).unwrap();
        std::fs::write(dir.join("link.toml"), profile).unwrap();
        let clock =
            MissionClock::starting_in(Duration::from_millis(1500), 0.0, time_scale).unwrap();
        let mut m = Mission {
            dir,
            name: test.replace('_', "-"),
            keys,
            key_paths,
            clock,
            ground_port: transport::free_local_port().unwrap(),
            rover_port: transport::free_local_port().unwrap(),
            link: None,
            rover: None,
            heartbeat_s: 5.0,
            rover_zenoh_config: None,
            rover_args,
        };
        m.start_link();
        m.start_rover();
        m
    }

    fn common(&self, key_file: &Path) -> Vec<String> {
        let mut a = vec![
            "--mission".to_string(),
            self.name.clone(),
            "--key-file".into(),
            key_file.display().to_string(),
        ];
        a.extend(self.clock.to_args());
        a
    }

    fn spawn(&self, name: &str, args: Vec<String>, log: &str) -> Child {
        spawn_logged(&self.dir, name, args, log)
    }

    pub fn start_link(&mut self) {
        let mut a = vec![
            "--profile".to_string(),
            self.dir.join("link.toml").display().to_string(),
            "--ground-listen".into(),
            format!("tcp/127.0.0.1:{}", self.ground_port),
            "--rover-listen".into(),
            format!("tcp/127.0.0.1:{}", self.rover_port),
            "--status-period-ms".into(),
            "100".into(),
            "--state-dir".into(),
            self.dir.join("link-state").display().to_string(),
        ];
        a.extend(self.common(&self.key_paths.link));
        self.link = Some(self.spawn("link", a, "link.log"));
    }

    pub fn start_rover(&mut self) {
        let endpoint = match &self.rover_zenoh_config {
            Some(p) => vec!["--zenoh-config".to_string(), p.display().to_string()],
            None => vec![
                "--connect".to_string(),
                format!("tcp/127.0.0.1:{}", self.rover_port),
            ],
        };
        let mut a = vec![
            "--state-dir".to_string(),
            self.dir.join("rover-state").display().to_string(),
            "--heartbeat-s".into(),
            self.heartbeat_s.to_string(),
        ];
        a.extend(endpoint);
        a.extend(self.rover_args.iter().cloned());
        a.extend(self.common(&self.key_paths.rover));
        self.rover = Some(self.spawn("rover", a, "rover.log"));
    }

    /// Kills the link with SIGKILL (no chance to clean up) and waits for it.
    pub fn kill_link(&mut self) {
        if let Some(mut c) = self.link.take() {
            c.kill().unwrap();
            c.wait().unwrap();
        }
    }

    /// Kills the rover with SIGKILL (no chance to clean up) and waits for it.
    pub fn kill_rover(&mut self) {
        if let Some(mut c) = self.rover.take() {
            c.kill().unwrap();
            c.wait().unwrap();
        }
    }

    /// Whether the rover process is still running.
    pub fn rover_alive(&mut self) -> bool {
        self.rover
            .as_mut()
            .is_some_and(|c| matches!(c.try_wait(), Ok(None)))
    }

    /// The Zenoh key expressions of this mission's (one, default-named) rover.
    pub fn key_exprs(&self) -> shared::protocol::keys::Keys {
        shared::protocol::keys::Keys::for_rover(&self.name, shared::protocol::keys::DEFAULT_ROVER)
            .unwrap()
    }

    /// A ground station connected to the link's ground side, once the link is heard.
    pub fn station(&self) -> Station {
        let session = transport::open_session(&transport::Endpoints {
            connect: vec![format!("tcp/127.0.0.1:{}", self.ground_port)],
            ..Default::default()
        })
        .unwrap();
        let mut st =
            Station::new(session, &self.key_exprs(), self.keys.ground(), self.clock).unwrap();
        assert!(
            wait_for(&mut st, Duration::from_secs(15), |s| s.link_heard()),
            "link not heard; see {}",
            self.dir.display()
        );
        st
    }

    /// A blocking publisher on the rover's network for `key`, returned once the rover's
    /// subscriber on it is known to this session (a put before that reaches nobody).
    /// Panics if no subscriber appears within 20 s (the rover did not start).
    pub fn rover_network_publisher(
        &self,
        session: &zenoh::Session,
        key: &str,
    ) -> zenoh::pubsub::Publisher<'static> {
        let p = session
            .declare_publisher(key.to_string())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .unwrap();
        wait_matched(&p, Duration::from_secs(20), &self.dir);
        p
    }

    /// A session on the rover's network (an intruder, or a local test client).
    pub fn rover_network_session(&self) -> zenoh::Session {
        transport::open_session(&transport::Endpoints {
            connect: vec![format!("tcp/127.0.0.1:{}", self.rover_port)],
            ..Default::default()
        })
        .unwrap()
    }

    /// Waits (wall time) until the mission clock reads `t`.
    pub fn wait_until(&self, st: &mut Station, t: f64) {
        while self.clock.now() < t {
            st.poll();
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

impl Drop for Mission {
    fn drop(&mut self) {
        for c in [self.rover.take(), self.link.take()].into_iter().flatten() {
            let mut c = c;
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Waits (bounded) until `p` has at least one matching subscriber; panics naming the
/// test directory (with the processes' logs) if none appears.
pub fn wait_matched(p: &zenoh::pubsub::Publisher<'_>, timeout: Duration, dir: &Path) {
    let until = Instant::now() + timeout;
    loop {
        if p.matching_status().wait().is_ok_and(|m| m.matching()) {
            return;
        }
        assert!(
            Instant::now() < until,
            "no subscriber on {} within {timeout:?}; see {}",
            p.key_expr(),
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Polls the station until `cond` holds or `timeout` passes; returns whether it held.
pub fn wait_for(
    st: &mut Station,
    timeout: Duration,
    mut cond: impl FnMut(&Station) -> bool,
) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        st.poll();
        if cond(st) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    st.poll();
    cond(st)
}

/// A link profile with one window per direction and no impairments.
pub fn simple_profile(
    up: (f64, f64),
    down: (f64, f64),
    light_time_s: f64,
    loss: f64,
    duplicate: f64,
) -> String {
    format!(
        r#"name = "test"
seed = 99
queue_bundles = 10000
queue_bytes = 100000000
[uplink]
loss = {loss}
duplicate = {duplicate}
contacts = [ {{ start = {}, end = {}, rate_bps = 1000000, light_time_s = {light_time_s} }} ]
[downlink]
loss = {loss}
duplicate = {duplicate}
contacts = [ {{ start = {}, end = {}, rate_bps = 1000000, light_time_s = {light_time_s} }} ]
"#,
        up.0, up.1, down.0, down.1
    )
}

/// Command answer status name of record `i` ("accepted", "rejected", ...).
pub fn status(st: &Station, i: usize) -> Option<String> {
    st.commands[i].status.clone()
}
