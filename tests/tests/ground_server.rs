//! The ground command server (`ground serve`) with its clients: two client sessions (the
//! consoles' side of the protocol, headless) and the scripted operations (`ground ops`,
//! a separate process) share one queue and one uplink sequence; a killed and restarted
//! server continues the sequence and keeps the history and the telemetry archive; a
//! hazardous command waits for a second operator. Real processes, real Zenoh, the real
//! rover answering.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Child, Command as Proc, Stdio};
use std::time::{Duration, Instant};

use ground::server::client::Client;
use ground::server::{RequestStatus, RequestView, ServerState};
use shared::protocol::{Command, ModeCommand, RiskSettings};
use system_tests::{Mission, bin, simple_profile};

const T: Duration = Duration::from_secs(20);

struct Server {
    child: Child,
    port: u16,
}

impl Server {
    /// Stops the server as an operator would (SIGTERM): it closes its recording.
    fn stop(mut self) {
        let _ = Proc::new("kill")
            .arg("-TERM")
            .arg(self.child.id().to_string())
            .status();
        let t0 = Instant::now();
        while matches!(self.child.try_wait(), Ok(None)) {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "the server did not stop on SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start_server(m: &Mission, port: u16) -> Server {
    start_site(m, port, "main", &[], &[])
}

/// `ground serve` as ground site `site` (state in `server` for `main`, else
/// `server-<site>`), filling its archive from the sites `peers`, connected to the other
/// servers listening on `servers` too (besides the link).
fn start_site(m: &Mission, port: u16, site: &str, peers: &[&str], servers: &[u16]) -> Server {
    let dir = if site == "main" {
        m.dir.join("server")
    } else {
        m.dir.join(format!("server-{site}"))
    };
    std::fs::write(
        m.dir.join("policy.toml"),
        "operators = [\"alice\", \"bob\", \"carol\"]\ngamma_limit = 0.7\n",
    )
    .unwrap();
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(m.dir.join(format!("server-{site}.log")))
        .unwrap();
    let mut a: Vec<String> = vec![
        "serve".into(),
        "--mission".into(),
        m.name.clone(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{}", m.ground_port),
        "--listen".into(),
        format!("tcp/127.0.0.1:{port}"),
        "--key-file".into(),
        m.key_paths.ground.display().to_string(),
        "--state-dir".into(),
        dir.display().to_string(),
        "--policy".into(),
        m.dir.join("policy.toml").display().to_string(),
        "--site".into(),
        site.into(),
    ];
    for p in peers {
        a.extend(["--peer-site".to_string(), p.to_string()]);
    }
    for p in servers {
        a.extend(["--connect".to_string(), format!("tcp/127.0.0.1:{p}")]);
    }
    a.extend(m.clock.to_args());
    let child = Proc::new(bin("ground"))
        .args(a)
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap();
    Server { child, port }
}

fn client(m: &Mission, s: &Server) -> Client {
    client_of(m, s, "main")
}

fn client_of(m: &Mission, s: &Server, site: &str) -> Client {
    Client::connect(
        &[format!("tcp/127.0.0.1:{}", s.port)],
        None,
        &m.key_exprs().site(site).unwrap(),
    )
    .unwrap()
}

/// `ground ops` as a separate process; its JSON answer, or its error text.
fn ops(m: &Mission, s: &Server, args: &[&str]) -> Result<serde_json::Value, String> {
    let mut a: Vec<String> = vec![
        "ops".into(),
        "--connect".into(),
        format!("tcp/127.0.0.1:{}", s.port),
        "--mission".into(),
        m.name.clone(),
    ];
    a.extend(args.iter().map(|s| s.to_string()));
    let out = Proc::new(bin("ground")).args(a).output().unwrap();
    if out.status.success() {
        Ok(serde_json::from_slice(&out.stdout).unwrap())
    } else {
        Err(String::from_utf8_lossy(&out.stderr).to_string())
    }
}

fn wait_state(c: &Client, what: &str, mut cond: impl FnMut(&ServerState) -> bool) -> ServerState {
    let t0 = Instant::now();
    loop {
        let s = c.state(T).unwrap();
        if cond(&s) {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(40),
            "timed out waiting for {what}: {s:#?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn gamma(g: f64) -> Command {
    Command::RiskSettings {
        settings: RiskSettings {
            gamma: g,
            ..RiskSettings::default()
        },
    }
}

/// Every radiated command has settled (applied, or answered with a refusal).
fn applied(s: &ServerState) -> bool {
    s.requests
        .iter()
        .all(|r| r.status != RequestStatus::Sent || r.record.as_ref().is_some_and(|c| c.settled()))
}

#[test]
fn consoles_and_operations_share_one_queue_and_a_restarted_server_continues() {
    let m = Mission::start(
        "ground_server_queue",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let port = transport::free_local_port().unwrap();
    let mut srv = start_server(&m, port);
    let (a, b) = (client(&m, &srv), client(&m, &srv));
    // Two consoles submit at the same time, the scripted operations beside them.
    let t0 = std::thread::scope(|sc| {
        let ha = sc.spawn(|| {
            (0..3)
                .map(|i| {
                    a.submit("alice", gamma(0.2 + 0.01 * i as f64), None, T)
                        .unwrap()
                })
                .collect::<Vec<RequestView>>()
        });
        let hb = sc.spawn(|| {
            (0..3)
                .map(|i| {
                    b.submit("bob", gamma(0.3 + 0.01 * i as f64), None, T)
                        .unwrap()
                })
                .collect::<Vec<RequestView>>()
        });
        let scripted = ops(
            &m,
            &srv,
            &["submit", "--operator", "carol", "--mode", "pause"],
        )
        .unwrap();
        assert_eq!(scripted["operator"], "carol");
        (ha.join().unwrap(), hb.join().unwrap())
    });
    for r in t0.0.iter().chain(t0.1.iter()) {
        assert_eq!(r.status, RequestStatus::Sent, "{r:?}");
        assert!(r.hazard.is_none());
    }
    let s = wait_state(&a, "seven commands applied", |s| {
        s.requests.len() == 7 && applied(s)
    });
    let mut seqs: Vec<u64> = s.requests.iter().map(|r| r.seq.unwrap()).collect();
    seqs.sort_unstable();
    assert!(
        seqs.windows(2).all(|w| w[1] == w[0] + 1),
        "one sequence, no gaps or collisions: {seqs:?}"
    );
    // Each is in effect exactly once: accepted and applied, or (a risk setting the link
    // delivered after a newer one) refused as superseded; never refused for its sequence
    // number. The gamma in force is the newest one's.
    for r in &s.requests {
        let rec = r.record.as_ref().unwrap();
        match rec.status.as_deref() {
            Some("accepted") => assert!(rec.applied.is_some(), "{r:?}"),
            Some("rejected") => {
                assert_eq!(rec.rejection_code.as_deref(), Some("superseded"), "{r:?}")
            }
            other => panic!("request {} ended {other:?}", r.id),
        }
    }
    let newest = s
        .requests
        .iter()
        .filter(|r| r.description.starts_with("risk settings"))
        .max_by_key(|r| r.seq)
        .unwrap();
    let g: f64 = newest.description["risk settings gamma=".len()..]
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    wait_state(&a, "the newest gamma in force", |s| {
        s.telemetry.as_ref().is_some_and(|t| t.gamma == g)
    });
    let mut who: Vec<&str> = s.requests.iter().map(|r| r.operator.as_str()).collect();
    who.sort_unstable();
    assert_eq!(
        who,
        ["alice", "alice", "alice", "bob", "bob", "bob", "carol"]
    );
    // Both consoles see the same queue, stages and senders.
    let sb = b.state(T).unwrap();
    let brief = |s: &ServerState| {
        s.requests
            .iter()
            .map(|r| (r.id, r.operator.clone(), r.seq, r.stage.clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(brief(&s), brief(&sb));
    let archived_before = s.archived;
    assert!(archived_before > 0, "the server archives the downlink");

    // Kill the server (no chance to clean up), wait past the old one-second restart
    // hazard, start it again: the sequence continues, the history is kept. First let
    // more than the recorder's flush interval pass since the last command was sent: its
    // promise is the recording up to about a second before the kill.
    std::thread::sleep(ground::recording::FLUSH_EVERY + Duration::from_millis(500));
    srv.child.kill().unwrap();
    srv.child.wait().unwrap();
    a.close();
    b.close();
    // The killed server's recording reads with the standard reader up to the kill: every
    // command it sent (all more than the flush interval before the kill) is in it.
    let cut = system_tests::check_mcap_cut_short(&m.dir.join("server").join("recording-1.mcap"));
    let sent = cut["operations"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|o| o[0] == "sent")
        .count();
    assert_eq!(sent, 7, "the seven commands sent are recorded: {cut}");
    assert!(
        cut["counts"]["/wire/uplink"].as_u64().unwrap_or(0) >= 7,
        "the uplink is recorded: {cut}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    srv = start_server(&m, port);
    let c = client(&m, &srv);
    let r = c.submit("alice", gamma(0.25), None, T).unwrap();
    assert_eq!(
        r.seq,
        Some(seqs[6] + 1),
        "the restarted server continues the sequence"
    );
    let s = wait_state(&c, "the eighth command applied", |s| {
        s.requests.len() == 8 && applied(s)
    });
    assert_eq!(s.starts, 2);
    assert_eq!(
        brief(&s)[..7],
        brief(&sb)[..7],
        "the history survives the restart"
    );
    assert_eq!(
        s.requests[7].record.as_ref().unwrap().status.as_deref(),
        Some("accepted")
    );
    let tel = wait_state(&c, "telemetry with the new gamma", |s| {
        s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.25) && s.archived > archived_before
    });
    assert!(tel.archived > archived_before);
    // The archive on disk reads back: distinct bundles from both runs.
    let (recs, damaged) = ground::server::read_archive(&m.dir.join("server")).unwrap();
    assert_eq!(damaged, 0);
    let ids: std::collections::HashSet<_> = recs
        .iter()
        .map(|r| {
            shared::protocol::Envelope::decode_unverified(&r.bytes)
                .unwrap()
                .id
        })
        .collect();
    assert_eq!(ids.len(), recs.len(), "no bundle archived twice");
    c.close();
}

#[test]
fn a_hazardous_command_waits_for_a_second_operator() {
    let m = Mission::start(
        "ground_server_hazard",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let port = transport::free_local_port().unwrap();
    let srv = start_server(&m, port);
    let a = client(&m, &srv);
    let first = a.submit("alice", gamma(0.4), None, T).unwrap();
    assert_eq!(first.status, RequestStatus::Sent);
    wait_state(&a, "telemetry with gamma 0.4", |s| {
        applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.4)
    });
    let risky = a.submit("alice", gamma(0.9), None, T).unwrap();
    assert_eq!(risky.status, RequestStatus::AwaitingApproval);
    assert!(
        risky
            .hazard
            .as_deref()
            .unwrap()
            .contains("gamma 0.9 above the mission's limit 0.7"),
        "{risky:?}"
    );
    assert_eq!(risky.seq, None, "not signed, not radiated");
    // Its submitter cannot approve it, nor can someone who is not an operator.
    let e = a.approve("alice", risky.id, T).unwrap_err().to_string();
    assert!(e.contains("needs a second operator"), "{e}");
    let e = ops(
        &m,
        &srv,
        &["approve", "--operator", "mallory", &risky.id.to_string()],
    )
    .unwrap_err();
    assert!(e.contains("not one of the mission's operators"), "{e}");
    // Still waiting, and the rover still runs gamma 0.4 (three mission seconds later).
    let later = a.state(T).unwrap().telemetry.unwrap().t + 3.0;
    let s = wait_state(&a, "telemetry three seconds on", |s| {
        s.telemetry.as_ref().is_some_and(|t| t.t >= later)
    });
    assert_eq!(s.telemetry.as_ref().unwrap().gamma, 0.4);
    assert_eq!(s.requests[1].status, RequestStatus::AwaitingApproval);
    // A second operator approves it: radiated once, applied.
    let ok = ops(
        &m,
        &srv,
        &["approve", "--operator", "bob", &risky.id.to_string()],
    )
    .unwrap();
    assert_eq!(ok["status"], "sent");
    assert_eq!(ok["decision"]["operator"], "bob");
    let s = wait_state(&a, "the approved gamma in force", |s| {
        applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.9)
    });
    assert_eq!(s.requests[1].seq, Some(first.seq.unwrap() + 1));
    // A cancelled hazardous request is never radiated.
    let escape = Command::RiskSettings {
        settings: RiskSettings {
            gamma: 0.5,
            escape_gamma: Some(0.97),
            ..RiskSettings::default()
        },
    };
    let r = a.submit("alice", escape, None, T).unwrap();
    assert!(r.hazard.as_deref().unwrap().contains("escape ceiling 0.97"));
    let c = a.cancel("carol", r.id, T).unwrap();
    assert_eq!(c.status, RequestStatus::Cancelled);
    let e = a.approve("bob", r.id, T).unwrap_err().to_string();
    assert!(
        e.contains("does not await approval (it is cancelled)"),
        "{e}"
    );
    // A pause is never held back, whatever the rover does.
    let p = a
        .submit(
            "carol",
            Command::Mode {
                mode: ModeCommand::Pause,
            },
            None,
            T,
        )
        .unwrap();
    assert_eq!(p.status, RequestStatus::Sent);
    assert_eq!(
        p.seq,
        Some(first.seq.unwrap() + 2),
        "the cancelled one used no number"
    );
    // Bad requests get a reason, and nothing is queued for them.
    let e = ops(&m, &srv, &["submit", "--operator", "bob", "--gamma", "1.5"]).unwrap_err();
    assert!(e.contains("command refused") && e.contains("gamma"), "{e}");
    let n = a.state(T).unwrap().total_requests;
    assert_eq!(n, 4);
    a.close();
    // The server's recording says who did what, read back by the Python `mcap` library.
    srv.stop();
    let v = system_tests::check_mcap(&m.dir.join("server").join("recording-1.mcap"));
    let ops: Vec<(String, String, Option<u64>)> = v["operations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| {
            assert_eq!(o[3], "main", "{o}");
            (
                o[0].as_str().unwrap().to_string(),
                o[1].as_str().unwrap().to_string(),
                o[2].as_u64(),
            )
        })
        .collect();
    let has = |op: &str, who: &str, req: Option<u64>| {
        ops.iter()
            .any(|(o, w, r)| o == op && w == who && (req.is_none() || *r == req))
    };
    assert!(has("submitted", "alice", Some(risky.id)), "{ops:?}");
    assert!(has("approved", "bob", Some(risky.id)), "{ops:?}");
    assert!(has("cancelled", "carol", None), "{ops:?}");
    assert!(
        has("sent", "alice", None) && has("sent", "carol", None),
        "{ops:?}"
    );
    assert!(
        !has("sent", "bob", None),
        "bob approved, he sent nothing: {ops:?}"
    );
}

#[test]
fn a_console_on_the_server_shows_the_shared_queue_and_approves() {
    use egui_kittest::Harness;
    use egui_kittest::kittest::Queryable;
    use ground::console::{ConsoleApp, ConsoleState, ServerBackend};
    let m = Mission::start(
        "ground_server_console",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let port = transport::free_local_port().unwrap();
    let srv = start_server(&m, port);
    let ep = format!("tcp/127.0.0.1:{port}");
    // The scripted operations, as alice, ask for a hazardous gamma.
    let risky = ops(
        &m,
        &srv,
        &["submit", "--operator", "alice", "--gamma", "0.85"],
    )
    .unwrap();
    assert_eq!(risky["status"], "awaiting_approval");
    let id = risky["id"].as_u64().unwrap();
    // The server has archived some telemetry before the console joins.
    let c0 = client(&m, &srv);
    let before = wait_state(&c0, "telemetry archived before the console joins", |s| {
        s.telemetry.is_some()
    })
    .telemetry
    .unwrap()
    .t;
    c0.close();
    // Bob's console joins the server (no mission key: the server signs).
    let backend =
        ServerBackend::join(&[ep], None, &m.key_exprs().site("main").unwrap(), "bob").unwrap();
    let app = ConsoleApp::new(ConsoleState::new(), Box::new(backend));
    let mut h = Harness::builder()
        .with_size(egui::Vec2::new(1600.0, 1000.0))
        .build_ui_state(|ui, app: &mut ConsoleApp| app.frame(ui), app);
    let approve = format!("approve {id}");
    let run_until = |h: &mut Harness<'_, ConsoleApp>,
                     what: &str,
                     cond: &dyn Fn(&Harness<'_, ConsoleApp>) -> bool| {
        let t0 = Instant::now();
        loop {
            h.run();
            if cond(h) {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "the console never showed {what}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    run_until(&mut h, "the request awaiting approval", &|h| {
        h.query_by_label(&approve).is_some()
    });
    assert!(
        h.query_all_by_label_contains("gamma 0.85 above the mission's limit 0.7")
            .next()
            .is_some()
    );
    // The rover's telemetry reaches the console through the server's feed, and what was
    // archived before it joined through the archive, each sample once.
    run_until(&mut h, "telemetry", &|h| h.state().state.latest.is_some());
    // (That sample was archived, and so left the live feed, before the console joined.)
    run_until(&mut h, "the telemetry from before it joined", &|h| {
        h.state().state.telemetry.iter().any(|s| s.t <= before)
    });
    let ts: Vec<f64> = h.state().state.telemetry.iter().map(|s| s.t).collect();
    let mut dedup = ts.clone();
    dedup.dedup();
    assert_eq!(
        ts.len(),
        dedup.len(),
        "a telemetry sample shown twice: {ts:?}"
    );
    // Bob approves it with a click: the server radiates it, the rover applies it.
    h.get_by_label(&approve).click();
    h.run();
    assert!(
        h.query_all_by_label_contains(&format!("request {id} approved by bob"))
            .next()
            .is_some(),
        "the console notes the approval"
    );
    let c = client(&m, &srv);
    let s = wait_state(&c, "the approved command applied", |s| {
        applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.85)
    });
    let r = &s.requests[0];
    assert_eq!(
        r.decision.as_ref().map(|d| d.operator.as_str()),
        Some("bob")
    );
    assert_eq!(r.status, RequestStatus::Sent);
    // The console's queue shows who sent it and who approved it.
    run_until(&mut h, "the approved command in the queue", &|h| {
        h.query_all_by_label_contains("alice: risk settings gamma=0.85")
            .next()
            .is_some()
            && h.query_all_by_label_contains("approved by bob")
                .next()
                .is_some()
    });
    assert!(h.query_by_label(&approve).is_none(), "no longer waiting");
    // Bob sends risk settings from the console's form: the server queues them as his,
    // and every client sees them.
    h.get_by_label("gamma").focus();
    h.run();
    h.get_by_label("gamma").set_text_value_accesskit("0.6");
    h.run();
    h.get_by_label("Send risk settings").click();
    h.run();
    let s = wait_state(&c, "bob's risk settings applied", |s| {
        s.requests.len() == 2 && applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.6)
    });
    assert_eq!(s.requests[1].operator, "bob");
    assert_eq!(s.requests[1].seq, Some(s.requests[0].seq.unwrap() + 1));
    run_until(&mut h, "bob's command in the queue", &|h| {
        h.query_all_by_label_contains("bob: risk settings gamma=0.6")
            .next()
            .is_some()
    });
    c.close();
}

/// `ground serve` with `policy` as its policy file; its stderr (it must fail).
fn serve_with_policy(dir: &std::path::Path, policy: &str) -> String {
    std::fs::write(dir.join("policy.toml"), policy).unwrap();
    let o = Proc::new(bin("ground"))
        .args(["serve", "--state-dir"])
        .arg(dir.join("s"))
        .args([
            "--key-file",
            "/nonexistent",
            "--clock-epoch-ms",
            "0",
            "--policy",
        ])
        .arg(dir.join("policy.toml"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    String::from_utf8_lossy(&o.stderr).to_string()
}

#[test]
fn a_bad_policy_or_request_is_refused_with_what_is_wrong() {
    let dir = system_tests::temp_dir("ground_server_bad");
    let e = serve_with_policy(&dir, "gama_limit = 0.5\n");
    assert!(e.contains("gama_limit"), "{e}");
    let e = serve_with_policy(&dir, "gamma_limit = 1.5\n");
    assert!(e.contains("gamma_limit must be in [0, 1], got 1.5"), "{e}");
    // ground ops: a command option it cannot read, and no server to ask.
    let o = Proc::new(bin("ground"))
        .args([
            "ops",
            "--connect",
            "tcp/127.0.0.1:1",
            "submit",
            "--operator",
            "alice",
            "--mode",
            "fly",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("--mode 'fly'"), "{e}");
    let o = Proc::new(bin("ground"))
        .args([
            "ops",
            "--connect",
            "tcp/127.0.0.1:1",
            "--timeout-s",
            "1",
            "state",
        ])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("no ground server answered"), "{e}");
}

/// The ids of the bundles in a server's archive.
fn archive_ids(dir: &std::path::Path) -> std::collections::HashSet<shared::protocol::MessageId> {
    if !dir.join("archive.bin").exists() {
        return Default::default();
    }
    ground::server::read_archive(dir)
        .unwrap()
        .0
        .iter()
        .filter_map(|r| shared::protocol::Envelope::decode_unverified(&r.bytes).ok())
        .map(|e| e.id)
        .collect()
}

/// A backup ground site started late fills its archive from the main site's, takes the
/// uplink authority, and from its first command on the rover refuses the main site's
/// as older than its anti-replay window: every command in effect once, both archives
/// complete.
#[test]
fn a_backup_site_fills_its_archive_and_takes_over_the_uplink() {
    let m = Mission::start(
        "ground_backup_site",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let main = start_site(
        &m,
        transport::free_local_port().unwrap(),
        "main",
        &["backup"],
        &[],
    );
    let cm = client_of(&m, &main, "main");
    cm.submit("alice", gamma(0.3), None, T).unwrap();
    wait_state(&cm, "the main site's gamma applied", |s| {
        applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.3)
    });
    // The backup site starts later: it heard none of that from the link.
    let backup = start_site(
        &m,
        transport::free_local_port().unwrap(),
        "backup",
        &["main"],
        &[main.port],
    );
    let cb = client_of(&m, &backup, "backup");
    let (dm, db) = (m.dir.join("server"), m.dir.join("server-backup"));
    let t0 = Instant::now();
    loop {
        let (a, b) = (archive_ids(&dm), archive_ids(&db));
        if !a.is_empty() && a.is_subset(&b) {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the backup's archive ({} bundles) did not fill from main's ({}); see {}",
            b.len(),
            a.len(),
            m.dir.display()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let s = cb.state(T).unwrap();
    assert_eq!(s.site, "backup");
    assert!(
        s.peers.iter().any(|(p, n)| p == "main" && *n > 0),
        "{:?}",
        s.peers
    );
    // It knows the rover's state from main's archive: the gamma main commanded.
    assert_eq!(s.telemetry.as_ref().map(|t| t.gamma), Some(0.3));
    // Carol takes the uplink authority at the backup site.
    let main_next = cm.state(T).unwrap().next_seq;
    let s = cb.takeover("carol", T).unwrap();
    let auth = s.authority.clone().unwrap();
    assert_eq!(auth.operator, "carol");
    assert!(
        s.next_seq >= main_next + ground::server::TAKEOVER_JUMP,
        "{} vs {main_next}",
        s.next_seq
    );
    cb.submit("carol", gamma(0.45), None, T).unwrap();
    wait_state(&cb, "the backup's gamma applied", |s| {
        applied(s) && s.telemetry.as_ref().is_some_and(|t| t.gamma == 0.45)
    });
    // The main site, still up, sends one more: fenced, refused as stale, never applied.
    let r = cm.submit("alice", gamma(0.6), None, T).unwrap();
    let s = wait_state(&cm, "the main site's late command answered", |s| {
        s.requests
            .iter()
            .find(|q| q.id == r.id)
            .and_then(|q| q.record.as_ref())
            .is_some_and(|c| c.settled())
    });
    let rec = s
        .requests
        .iter()
        .find(|q| q.id == r.id)
        .unwrap()
        .record
        .clone()
        .unwrap();
    assert_eq!(rec.rejection_code.as_deref(), Some("stale"), "{rec:?}");
    assert!(rec.applied.is_none());
    std::thread::sleep(Duration::from_secs(1));
    assert_eq!(
        cb.state(T).unwrap().telemetry.map(|t| t.gamma),
        Some(0.45),
        "the rover keeps the backup's gamma"
    );
    // Both archives end up complete: each holds every bundle the other has.
    let t0 = Instant::now();
    loop {
        let (a, b) = (archive_ids(&dm), archive_ids(&db));
        if a == b {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the archives differ: {} only at main, {} only at the backup",
            a.difference(&b).count(),
            b.difference(&a).count()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    // A takeover is journaled: restarted, the backup keeps its authority and sequence.
    let next = cb.state(T).unwrap().next_seq;
    cb.close();
    drop(backup);
    let backup = start_site(
        &m,
        transport::free_local_port().unwrap(),
        "backup",
        &["main"],
        &[main.port],
    );
    let cb = client_of(&m, &backup, "backup");
    let s = cb.state(T).unwrap();
    assert_eq!(s.authority.map(|a| a.operator), Some("carol".to_string()));
    assert!(s.next_seq >= next);
    cb.close();
    cm.close();
}
