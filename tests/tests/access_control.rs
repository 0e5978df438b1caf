//! The ground site's router (`rgd-router` with the shipped `deploy/zenoh/ground-router.json5`,
//! certificates from `scripts/make-certs`): mutual TLS, and access control that denies by
//! default. The command server may publish on the uplink; a console (a valid certificate
//! of another role) cannot, nor can a peer without a certificate; a console may still ask
//! the server. Real router process, real Zenoh, real TLS.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use shared::clock::MissionClock;
use shared::protocol::MissionKeys;
use system_tests::{bin, simple_profile, temp_dir};
use zenoh::Wait;

struct Router(Child);

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A client session of `role` (its certificate), or the error opening it.
fn client(certs: &Path, port: u16, role: Option<&str>) -> Result<zenoh::Session, String> {
    let mut c = zenoh::Config::default();
    let mut set = |k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set("mode", "\"client\"".into());
    set("connect/endpoints", format!("[\"tls/localhost:{port}\"]"));
    set("connect/timeout_ms", "4000".into());
    set("connect/exit_on_failure", "true".into());
    set("scouting/multicast/enabled", "false".into());
    set(
        "transport/link/tls/root_ca_certificate",
        format!("\"{}/ca.pem\"", certs.display()),
    );
    if let Some(r) = role {
        set("transport/link/tls/enable_mtls", "true".into());
        set(
            "transport/link/tls/connect_private_key",
            format!("\"{}/{r}.key\"", certs.display()),
        );
        set(
            "transport/link/tls/connect_certificate",
            format!("\"{}/{r}.pem\"", certs.display()),
        );
    }
    zenoh::open(c).wait().map_err(|e| e.to_string())
}

/// The mission's certificates from the project's script, in `dir/certs`.
fn make_certs(dir: &Path) -> PathBuf {
    make_certs_for(dir, None)
}

/// [`make_certs`] for the roles `roles` (the script's `ROLES`), or its default ones.
fn make_certs_for(dir: &Path, roles: Option<&str>) -> PathBuf {
    let certs = dir.join("certs");
    let mut cmd = Command::new(repo().join("scripts/make-certs"));
    if let Some(r) = roles {
        cmd.env("ROLES", r);
    }
    let out = cmd.arg(&certs).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    certs
}

/// Starts `rgd-router` on the shipped configuration `name` (deploy/zenoh/), its
/// certificates pointed at `certs` and its port `shipped_port` moved to a free one.
fn one_router(dir: &Path, certs: &Path, name: &str, shipped_port: u16) -> (Router, u16) {
    let port = transport::free_local_port().unwrap();
    let cfg = std::fs::read_to_string(repo().join("deploy/zenoh").join(name))
        .unwrap()
        .replace("deploy/certs/", &format!("{}/", certs.display()))
        .replace(
            &format!("tls/127.0.0.1:{shipped_port}"),
            &format!("tls/127.0.0.1:{port}"),
        );
    let path = dir.join(name.replace('/', "-"));
    std::fs::write(&path, cfg).unwrap();
    let log = std::fs::File::create(dir.join("router.log")).unwrap();
    let router = Router(
        Command::new(bin("rgd-router"))
            .arg("--config")
            .arg(&path)
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap(),
    );
    (router, port)
}

/// The first client of a router just started, as `role` (tried again until it answers).
fn first_client(dir: &Path, certs: &Path, port: u16, role: &str) -> zenoh::Session {
    let t0 = Instant::now();
    loop {
        match client(certs, port, Some(role)) {
            Ok(s) => return s,
            Err(_) if t0.elapsed() < Duration::from_secs(15) => {
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("{role} cannot join the router: {e}; see {}", dir.display()),
        }
    }
}

#[test]
fn the_ground_router_lets_only_the_server_publish_on_the_uplink() {
    let dir = temp_dir("access_control");
    let certs = make_certs(&dir);
    let (_router, port) = one_router(&dir, &certs, "ground-router.json5", 7460);
    // The link's ground side listens on the uplink.
    let link = first_client(&dir, &certs, port, "link");
    let uplink = link
        .declare_subscriber("rgd/demo/rover/uplink")
        .wait()
        .unwrap();
    let server = client(&certs, port, Some("ground-server")).unwrap();
    let console = client(&certs, port, Some("console")).unwrap();
    // No certificate: mutual TLS refuses the connection.
    let anonymous = client(&certs, port, None);
    assert!(
        anonymous.is_err(),
        "a client without a certificate joined the router"
    );
    // The server answers requests; the console may ask.
    let _q = server
        .declare_queryable("rgd/demo/rover/ground/main/request")
        .callback(|query| {
            let _ = query.reply(query.key_expr().clone(), "ok").wait();
        })
        .wait()
        .unwrap();
    let server_pub = server
        .declare_publisher("rgd/demo/rover/uplink")
        .wait()
        .unwrap();
    let console_pub = console
        .declare_publisher("rgd/demo/rover/uplink")
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut heard: Vec<String> = Vec::new();
    let t0 = Instant::now();
    let mut answered = false;
    while t0.elapsed() < Duration::from_secs(10)
        && !(heard.iter().any(|h| h == "server") && answered)
    {
        console_pub.put("console").wait().unwrap();
        server_pub.put("server").wait().unwrap();
        let replies = console
            .get("rgd/demo/rover/ground/main/request")
            .payload("state?")
            .timeout(Duration::from_millis(300))
            .wait()
            .unwrap();
        if let Ok(Some(r)) = replies.recv_timeout(Duration::from_millis(300))
            && r.result().is_ok()
        {
            answered = true;
        }
        while let Ok(Some(s)) = uplink.try_recv() {
            heard.push(String::from_utf8_lossy(&s.payload().to_bytes()).to_string());
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    while let Ok(Some(s)) = uplink.try_recv() {
        heard.push(String::from_utf8_lossy(&s.payload().to_bytes()).to_string());
    }
    assert!(
        heard.iter().any(|h| h == "server"),
        "the server's uplink did not arrive: {heard:?}; see {}",
        dir.display()
    );
    assert!(
        answered,
        "the console's request to the server got no answer"
    );
    assert!(
        !heard.iter().any(|h| h == "console"),
        "the router passed a console's uplink publication: {heard:?}"
    );
    for s in [link, server, console] {
        let _ = s.close().wait();
    }
}

/// The shipped configuration `name` (deploy/zenoh/), its certificate paths pointed at
/// `certs` and its ports 7460-7463 replaced by `ports`, written into `dir`.
fn config(dir: &Path, certs: &Path, ports: &[u16; 4], name: &str) -> PathBuf {
    let mut c = std::fs::read_to_string(repo().join("deploy/zenoh").join(name))
        .unwrap()
        .replace("deploy/certs/", &format!("{}/", certs.display()));
    for (i, p) in ports.iter().enumerate() {
        c = c.replace(&format!(":{}\"", 7460 + i), &format!(":{p}\""));
    }
    let out = dir.join(name);
    std::fs::write(&out, c).unwrap();
    out
}

fn spawn(dir: &Path, name: &str, args: &[String], log: &str) -> Router {
    let f = std::fs::File::create(dir.join(log)).unwrap();
    Router(
        Command::new(bin(name))
            .args(args)
            .stdin(Stdio::null())
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .spawn()
            .unwrap(),
    )
}

fn s(v: &[&str]) -> Vec<String> {
    v.iter().map(|x| x.to_string()).collect()
}

#[test]
fn a_routed_deployment_over_mutual_tls_carries_commands_and_telemetry() {
    // ground site: router, server, a console; link site: two routers (ground and rover
    // networks) and the link; rover site: router and rover. Four routers, all links TLS.
    let dir = temp_dir("routed");
    let certs = make_certs(&dir);
    let ports = [0; 4].map(|_| transport::free_local_port().unwrap());
    let mut procs = Vec::new();
    for (name, log) in [
        ("rover-router.json5", "rover-router.log"),
        ("link-rover-router.json5", "link-rover-router.log"),
        ("ground-router.json5", "ground-router.log"),
        ("link-ground-router.json5", "link-ground-router.log"),
    ] {
        let c = config(&dir, &certs, &ports, name);
        procs.push(spawn(
            &dir,
            "rgd-router",
            &[s(&["--config"]), vec![c.display().to_string()]].concat(),
            log,
        ));
    }
    // Routers first, as a site starts them: wait until each says it is up.
    let t0 = Instant::now();
    for log in [
        "rover-router.log",
        "link-rover-router.log",
        "ground-router.log",
        "link-ground-router.log",
    ] {
        while !std::fs::read_to_string(dir.join(log)).is_ok_and(|t| t.contains(" up (")) {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "{log}: the router did not start; see {}",
                dir.display()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    let keys = MissionKeys::generate();
    let kp = keys.write(&dir).unwrap();
    let clock = MissionClock::starting_in(Duration::from_millis(1500), 0.0, 10.0).unwrap();
    let mission = "routed";
    std::fs::write(
        dir.join("link.toml"),
        simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
    )
    .unwrap();
    let common = |key: &Path| {
        let mut a = s(&["--mission", mission, "--key-file"]);
        a.push(key.display().to_string());
        a.extend(clock.to_args());
        a
    };
    let mut link = vec![
        "--profile".to_string(),
        dir.join("link.toml").display().to_string(),
        "--ground-zenoh-config".into(),
        config(&dir, &certs, &ports, "client-link-ground.json5")
            .display()
            .to_string(),
        "--rover-zenoh-config".into(),
        config(&dir, &certs, &ports, "client-link-rover.json5")
            .display()
            .to_string(),
        "--status-period-ms".into(),
        "100".into(),
        "--state-dir".into(),
        dir.join("link-state").display().to_string(),
    ];
    link.extend(common(&kp.link));
    procs.push(spawn(&dir, "link", &link, "link.log"));
    let mut rover = vec![
        "--state-dir".to_string(),
        dir.join("rover-state").display().to_string(),
        "--zenoh-config".into(),
        config(&dir, &certs, &ports, "client-rover.json5")
            .display()
            .to_string(),
    ];
    rover.extend(common(&kp.rover));
    procs.push(spawn(&dir, "rover", &rover, "rover.log"));
    let mut server = vec![
        "serve".to_string(),
        "--zenoh-config".into(),
        config(&dir, &certs, &ports, "client-ground-server.json5")
            .display()
            .to_string(),
        "--state-dir".into(),
        dir.join("server").display().to_string(),
    ];
    server.extend(common(&kp.ground));
    procs.push(spawn(&dir, "ground", &server, "server.log"));
    // A console on the ground site's router: no mission key, no direct path to the link.
    // (the routers were just started: try again until the ground router answers)
    let console_cfg = config(&dir, &certs, &ports, "client-console.json5");
    let keys = shared::protocol::keys::Keys::for_rover(mission, "rover")
        .unwrap()
        .site("main")
        .unwrap();
    let t0 = Instant::now();
    let console = loop {
        match ground::server::client::Client::connect(&[], Some(console_cfg.clone()), &keys) {
            Ok(c) => break c,
            Err(_) if t0.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(200))
            }
            Err(e) => panic!(
                "the console cannot join the ground router: {e}; see {}",
                dir.display()
            ),
        }
    };
    let t = Duration::from_secs(20);
    let cmd = shared::protocol::Command::RiskSettings {
        settings: shared::protocol::RiskSettings {
            gamma: 0.3,
            ..Default::default()
        },
    };
    let r = console.submit("alice", cmd, None, t).unwrap();
    assert_eq!(r.status, ground::server::RequestStatus::Sent);
    let t0 = Instant::now();
    let st = loop {
        let st = console.state(t).unwrap();
        let done = st.requests[0]
            .record
            .as_ref()
            .is_some_and(|c| c.applied.is_some())
            && st.telemetry.as_ref().is_some_and(|x| x.gamma == 0.3);
        if done {
            break st;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(45),
            "the command or the telemetry did not cross the routers: {st:#?}; see {}",
            dir.display()
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(
        st.link_heard,
        "the link's status crossed the ground routers"
    );
    assert!(st.archived > 0);
    console.close();
    drop(procs);
}

/// The shipped two-rover site router: each rover's certificate publishes its own
/// downlink and hears its own uplink, and no other rover's; the link's router carries
/// both.
#[test]
fn a_rover_cannot_publish_as_another_rover() {
    let dir = temp_dir("access_control_rovers");
    let certs = make_certs_for(
        &dir,
        Some("rover-alpha rover-beta link-router rover-router"),
    );
    let (_router, port) = one_router(&dir, &certs, "fleet/rover-site-router.json5", 7464);
    let link = first_client(&dir, &certs, port, "link-router");
    let alpha = client(&certs, port, Some("rover-alpha")).unwrap();
    let beta = client(&certs, port, Some("rover-beta")).unwrap();
    let heard_a = link
        .declare_subscriber("rgd/demo/alpha/downlink")
        .wait()
        .unwrap();
    let heard_b = link
        .declare_subscriber("rgd/demo/beta/downlink")
        .wait()
        .unwrap();
    let beta_uplink = beta
        .declare_subscriber("rgd/demo/beta/uplink")
        .wait()
        .unwrap();
    let alpha_on_beta_uplink = alpha
        .declare_subscriber("rgd/demo/beta/uplink")
        .wait()
        .unwrap();
    let alpha_own = alpha
        .declare_publisher("rgd/demo/alpha/downlink")
        .wait()
        .unwrap();
    let alpha_as_beta = alpha
        .declare_publisher("rgd/demo/beta/downlink")
        .wait()
        .unwrap();
    let beta_own = beta
        .declare_publisher("rgd/demo/beta/downlink")
        .wait()
        .unwrap();
    let link_to_beta = link
        .declare_publisher("rgd/demo/beta/uplink")
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let mut got: Vec<(String, String)> = Vec::new();
    let (mut beta_got, mut alpha_snooped) = (0, 0);
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        alpha_own.put("alpha").wait().unwrap();
        alpha_as_beta.put("alpha pretending").wait().unwrap();
        beta_own.put("beta").wait().unwrap();
        link_to_beta.put("command for beta").wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        for heard in [&heard_a, &heard_b] {
            while let Ok(Some(s)) = heard.try_recv() {
                got.push((
                    s.key_expr().to_string(),
                    String::from_utf8_lossy(&s.payload().to_bytes()).to_string(),
                ));
            }
        }
        while let Ok(Some(_)) = beta_uplink.try_recv() {
            beta_got += 1;
        }
        while let Ok(Some(_)) = alpha_on_beta_uplink.try_recv() {
            alpha_snooped += 1;
        }
        if got.iter().any(|g| g.1 == "alpha") && got.iter().any(|g| g.1 == "beta") && beta_got > 0 {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(300));
    for heard in [&heard_a, &heard_b] {
        while let Ok(Some(s)) = heard.try_recv() {
            got.push((
                s.key_expr().to_string(),
                String::from_utf8_lossy(&s.payload().to_bytes()).to_string(),
            ));
        }
    }
    while let Ok(Some(_)) = alpha_on_beta_uplink.try_recv() {
        alpha_snooped += 1;
    }
    assert!(
        got.iter()
            .any(|g| g == &("rgd/demo/alpha/downlink".into(), "alpha".into())),
        "alpha's own downlink did not arrive: {got:?}"
    );
    assert!(
        got.iter().any(|g| g.1 == "beta"),
        "beta's own downlink did not arrive: {got:?}"
    );
    assert!(beta_got > 0, "beta does not hear its own uplink");
    assert!(
        !got.iter().any(|g| g.1 == "alpha pretending"),
        "the router passed alpha's publication on beta's downlink: {got:?}"
    );
    assert_eq!(alpha_snooped, 0, "alpha heard beta's uplink");
    for s in [link, alpha, beta] {
        let _ = s.close().wait();
    }
}
