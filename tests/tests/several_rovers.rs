//! Several rovers behind one link: each rover has its own key expressions, keys,
//! journal and telemetry; the link gives each an equal share of every window's rate;
//! one rover's ground cannot command another rover.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use shared::protocol::{
    AckStatus, Command, Envelope, Header, MessageId, Payload, Priority, Sender,
};
use system_tests::{Fleet, wait_for};
use zenoh::Wait;

fn gamma(g: f64) -> Command {
    let mut s = shared::protocol::RiskSettings::default();
    s.gamma = g;
    Command::RiskSettings { settings: s }
}

/// The profile's rate (both directions): 100 kbit/s.
const RATE: f64 = 100_000.0;

/// One window each way for the whole test, 0.5 s light time, no impairments.
fn relay(seed: u64) -> String {
    format!(
        r#"name = "shared-relay"
seed = {seed}
queue_bundles = 1000
queue_bytes = 10000000
[uplink]
contacts = [ {{ start = -1000000, end = 1000000000, rate_bps = {RATE}, light_time_s = 0.5 }} ]
[downlink]
contacts = [ {{ start = -1000000, end = 1000000000, rate_bps = {RATE}, light_time_s = 0.5 }} ]
"#
    )
}

#[test]
fn two_rovers_share_one_link_and_are_commanded_apart() {
    let profile = relay(5);
    let f = Fleet::start("several_rovers", &profile, 10.0, &["alpha", "beta"]);
    let mut a = f.station(0);
    let mut b = f.station(1);
    // Each station hears its own share of the link: half the rate.
    for st in [&mut a, &mut b] {
        assert!(wait_for(st, Duration::from_secs(10), |s| s
            .heard
            .link_status
            .is_some()));
        let ls = st.heard.link_status.clone().unwrap();
        assert_eq!(ls.uplink.rate_bps, RATE / 2.0, "{:?}", ls.uplink);
        assert_eq!(ls.downlink.rate_bps, RATE / 2.0);
    }
    // Each ground commands its own rover.
    let ia = a.send_command(gamma(0.31), 3600.0);
    let ib = b.send_command(gamma(0.47), 3600.0);
    assert!(
        wait_for(&mut a, Duration::from_secs(30), |s| s.commands[ia]
            .applied
            .is_some()),
        "alpha's command was not applied; see {}",
        f.dir.display()
    );
    assert!(
        wait_for(&mut b, Duration::from_secs(30), |s| s.commands[ib]
            .applied
            .is_some()),
        "beta's command was not applied; see {}",
        f.dir.display()
    );
    // Each rover's telemetry reaches only its own station, with its own gamma.
    let gamma_heard = |st: &mut ground::station::Station, g: f32| {
        wait_for(st, Duration::from_secs(30), |s| {
            s.heard
                .telemetry
                .last()
                .is_some_and(|t| (t.gamma_in_force - g).abs() < 1e-6)
        })
    };
    assert!(
        gamma_heard(&mut a, 0.31),
        "alpha's telemetry does not show its gamma"
    );
    assert!(
        gamma_heard(&mut b, 0.47),
        "beta's telemetry does not show its gamma"
    );
    assert!(
        a.heard
            .telemetry
            .iter()
            .all(|t| (t.gamma_in_force - 0.47).abs() > 1e-6),
        "alpha's station heard beta's telemetry"
    );
    assert!(
        !a.heard
            .acks
            .iter()
            .any(|x| x.command_id == MessageId::parse_hex(&b.commands[ib].id)),
        "alpha's station heard beta's answer"
    );
    // Alpha's keys on beta's uplink: the link refuses it (beta's hop key does not
    // verify it) and beta's rover never sees it.
    let key = f.keys[0].ground();
    let h = Header {
        id: MessageId::random(),
        seq: a.next_seq(),
        sender: Sender::Ground,
        t: f.clock.now(),
        prio: Priority::Command,
        life: 3600.0,
    };
    let forged = Envelope::seal_for_link(h, &Payload::Command(gamma(0.9)), &key);
    let refused_before = b
        .heard
        .link_status
        .as_ref()
        .map(|l| l.uplink.counters.refused)
        .unwrap_or(0);
    let intruder = transport::open_session(&transport::Endpoints {
        connect: vec![format!("tcp/127.0.0.1:{}", f.ground_port)],
        ..Default::default()
    })
    .unwrap();
    let p = intruder
        .declare_publisher(f.key_exprs(1).uplink)
        .wait()
        .unwrap();
    system_tests::wait_matched(&p, Duration::from_secs(10), &f.dir);
    p.put(forged).wait().unwrap();
    assert!(
        wait_for(&mut b, Duration::from_secs(20), |s| s
            .heard
            .link_status
            .as_ref()
            .is_some_and(|l| l.uplink.counters.refused > refused_before)),
        "the link did not refuse alpha's bundle on beta's uplink; see {}",
        f.dir.display()
    );
    // Beta still runs its own gamma, and answered nothing it did not get from its ground.
    std::thread::sleep(Duration::from_secs(2));
    b.poll();
    assert!(
        b.heard
            .telemetry
            .iter()
            .all(|t| (t.gamma_in_force - 0.9).abs() > 1e-6)
    );
    assert!(b.heard.acks.iter().all(|x| {
        x.command_id == MessageId::parse_hex(&b.commands[ib].id)
            && matches!(x.status, AckStatus::Accepted | AckStatus::Applied)
    }));
    // Each rover journals its own commands, in its own state directory.
    for r in ["alpha", "beta"] {
        let j = f.dir.join(r).join("rover-state").join("journal.bin");
        assert!(j.is_file(), "{} has no journal", r);
    }
    // The link keeps custody per rover.
    for r in ["alpha", "beta"] {
        assert!(
            f.dir.join("link-state").join(r).is_dir(),
            "no custody directory for {r}"
        );
    }
}

/// One console over both rovers: the top bar switches between them, each keeps its own
/// state, and a command sent from the form goes to the rover shown.
#[test]
fn one_console_switches_between_two_rovers() {
    use egui_kittest::Harness;
    use egui_kittest::kittest::Queryable;
    use ground::console::{ConsoleApp, ConsoleState, LiveBackend, OtherRover};
    use std::time::Instant;

    let profile = relay(6);
    let f = Fleet::start("fleet_console", &profile, 10.0, &["alpha", "beta"]);
    let mut a = f.station(0);
    let mut b = f.station(1);
    let ia = a.send_command(gamma(0.31), 3600.0);
    let ib = b.send_command(gamma(0.47), 3600.0);
    assert!(wait_for(&mut a, Duration::from_secs(30), |s| s.commands
        [ia]
        .applied
        .is_some()));
    assert!(wait_for(&mut b, Duration::from_secs(30), |s| s.commands
        [ib]
        .applied
        .is_some()));
    let rover = |name: &str, st| OtherRover {
        name: name.into(),
        state: ConsoleState::new(),
        backend: Box::new(LiveBackend::new(st, format!("live: {name}"))),
    };
    let app = ConsoleApp::fleet(vec![rover("alpha", a), rover("beta", b)]).unwrap();
    let mut h = Harness::builder()
        .with_size(egui::Vec2::new(1600.0, 1000.0))
        .build_ui_state(|ui, app: &mut ConsoleApp| app.frame(ui), app);
    let shown_gamma = |app: &ConsoleApp| app.state.latest.as_ref().map(|l| l.2.gamma_in_force);
    let run_until =
        |h: &mut Harness<'_, ConsoleApp>, what: &str, cond: &dyn Fn(&ConsoleApp) -> bool| {
            let t0 = Instant::now();
            loop {
                h.run_steps(8);
                if cond(h.state()) {
                    return;
                }
                assert!(
                    t0.elapsed() < Duration::from_secs(30),
                    "the console never showed {what}; see {}",
                    f.dir.display()
                );
                std::thread::sleep(Duration::from_millis(50));
            }
        };
    // Alpha first, with its own gamma; beta's telemetry arrives in the background.
    run_until(&mut h, "alpha's telemetry", &|app| {
        shown_gamma(app) == Some(0.31)
    });
    run_until(&mut h, "beta's telemetry in the background", &|app| {
        app.others[0].state.latest.is_some()
    });
    assert_eq!(h.state().rover.as_deref(), Some("alpha"));
    // Switch to beta in the top bar.
    h.get_by_label_contains("rover beta").click();
    h.run_steps(8);
    assert_eq!(h.state().rover.as_deref(), Some("beta"));
    assert_eq!(
        shown_gamma(h.state()),
        Some(0.47),
        "the console shows beta's state"
    );
    assert_eq!(h.state().others[0].name, "alpha");
    // A command from the form goes to beta only.
    h.get_by_label("gamma").focus();
    h.run_steps(8);
    h.get_by_label("gamma").set_text_value_accesskit("0.52");
    h.run_steps(8);
    h.get_by_label("Send risk settings").click();
    h.run_steps(8);
    run_until(&mut h, "beta applying the console's gamma", &|app| {
        shown_gamma(app) == Some(0.52)
    });
    let alpha_gamma = h.state().others[0]
        .state
        .latest
        .as_ref()
        .map(|l| l.2.gamma_in_force);
    assert_eq!(alpha_gamma, Some(0.31), "alpha keeps its own gamma");
    // And back to alpha.
    h.get_by_label_contains("rover alpha").click();
    h.run_steps(8);
    assert_eq!(h.state().rover.as_deref(), Some("alpha"));
    assert_eq!(shown_gamma(h.state()), Some(0.31));
}
