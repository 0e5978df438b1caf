//! The console driven like an operator would, headless (egui_kittest): pick a goal image,
//! set gamma, press send, see the command in the queue with its ETA; a rejected command
//! shows its reason; bad settings are refused with a message naming the field.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::{Arc, Mutex};

use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use ground::console::state::{ConsoleState, GoalEntry, RiskGrid};
use ground::console::{Backend, ConsoleApp};
use ground::station::CommandRecord;
use shared::protocol::{
    AckStatus, Command, CommandAck, ContactWindowInfo, DirectionStatus, LinkCounters, LinkStatus,
    QueueDepth, RiskMapImage,
};

/// A backend that queues commands like a station would, at a fixed mission time, with an
/// uplink in contact and a 480 s light time. Tests answer commands through `sent`.
struct FakeBackend {
    now: f64,
    sent: Arc<Mutex<Vec<(Command, CommandRecord)>>>,
}

impl Backend for FakeBackend {
    fn describe(&self) -> String {
        "test backend".into()
    }
    fn now(&self) -> f64 {
        self.now
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        st.now = self.now;
        st.commands = self
            .sent
            .lock()
            .unwrap()
            .iter()
            .map(|c| c.1.clone())
            .collect();
    }
    fn send(&mut self, c: Command) -> Result<usize, String> {
        c.validate().map_err(|e| e.to_string())?;
        let mut s = self.sent.lock().unwrap();
        let index = s.len();
        let rec = CommandRecord {
            index,
            id: format!("{index:032x}"),
            seq: 100 + index as u64,
            description: c.describe(),
            sent: self.now,
            custody: Some(self.now),
            ..Default::default()
        };
        s.push((c, rec));
        Ok(index)
    }
}

fn direction(name: &str) -> DirectionStatus {
    DirectionStatus {
        direction: name.into(),
        in_contact: true,
        light_time_s: 480.0,
        rate_bps: 2000.0,
        next_contact: Some([0.0, 1200.0]),
        contacts: vec![ContactWindowInfo {
            start: 0.0,
            end: 1200.0,
            rate_bps: 2000.0,
            light_time_s: 480.0,
        }],
        queue: [QueueDepth::default(); 4],
        awaiting_ack: 0,
        counters: LinkCounters::default(),
        dropped: Vec::new(),
    }
}

fn goal_png() -> Vec<u8> {
    std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../tests/fixtures/goal-flag.png"
    ))
    .unwrap()
}

/// A 10 x 10 risk map whose CVaR rises from 0 (left) to 1 (right), known everywhere.
fn ramp_map() -> RiskGrid {
    let m = RiskMapImage {
        cycle: 7,
        origin: [0.0, 0.0],
        resolution: 0.5,
        width: 10,
        height: 10,
        alpha: 0.9,
        cvar_q: (0..100).map(|k| ((k % 10) * 254 / 9) as u8).collect(),
        cvar_max: 1.0,
        // The dilated layer the preview's safe set is computed on.
        dilated_deflate: RiskMapImage::encode_dilated(
            &(0..100).map(|k| (k % 10) as f32 / 9.0).collect::<Vec<_>>(),
        ),
    };
    RiskGrid::from_image(40.0, 45.0, &m).unwrap()
}

type Sent = Arc<Mutex<Vec<(Command, CommandRecord)>>>;

fn harness() -> (Harness<'static, ConsoleApp>, Sent) {
    let mut st = ConsoleState::new();
    st.goals.push(GoalEntry {
        label: "flag".into(),
        png: goal_png(),
        pose: Some([10.0, 5.0]),
        source: "tests/fixtures/goal-flag.png".into(),
    });
    st.goals.push(GoalEntry {
        label: "ridge".into(),
        png: goal_png(),
        pose: None,
        source: "tests/fixtures/goal-flag.png".into(),
    });
    st.set_link(
        49.0,
        LinkStatus {
            uplink: direction("uplink"),
            downlink: direction("downlink"),
            started_at: 0.0,
        },
    );
    st.risk = Some(ramp_map());
    let sent: Sent = Arc::new(Mutex::new(Vec::new()));
    let backend = FakeBackend {
        now: 50.0,
        sent: sent.clone(),
    };
    let app = ConsoleApp::new(st, Box::new(backend));
    let h = Harness::builder()
        .with_size(egui::Vec2::new(1600.0, 1000.0))
        .build_ui_state(|ui, app: &mut ConsoleApp| app.frame(ui), app);
    (h, sent)
}

fn set_field(h: &mut Harness<'_, ConsoleApp>, label: &str, value: &str) {
    h.get_by_label(label).focus();
    h.run();
    h.get_by_label(label).set_text_value_accesskit(value);
    h.run();
    assert_eq!(h.state().state.form_value(label), value, "field {label}");
}

trait FormValue {
    fn form_value(&self, label: &str) -> String;
}

impl FormValue for ConsoleState {
    fn form_value(&self, label: &str) -> String {
        match label {
            "gamma" => self.form.gamma.clone(),
            "alpha" => self.form.alpha.clone(),
            "escape gamma" => self.form.escape_gamma.clone(),
            "stop after s" => self.form.stop_after_s.clone(),
            "zone name" => self.keep_out.name.clone(),
            "vertices x, y; ..." => self.keep_out.vertices.clone(),
            "expires at t (s)" => self.keep_out.expires_at.clone(),
            _ => String::new(),
        }
    }
}

#[test]
fn pick_a_goal_set_gamma_send_and_see_both_in_the_queue_with_eta() {
    let (mut h, sent) = harness();
    h.run();
    assert!(h.query_by_label_contains("no commands sent").is_some());
    // Pick the goal image in the library, send it.
    h.get_by_label("flag").click();
    h.run();
    assert_eq!(h.state().state.selected_goal, Some(0));
    h.get_by_label("Send goal").click();
    h.run();
    // Set gamma and send the risk settings.
    set_field(&mut h, "gamma", "0.6");
    h.get_by_label("Send risk settings").click();
    h.run();
    let s = sent.lock().unwrap().clone();
    assert_eq!(s.len(), 2, "two commands sent");
    assert!(matches!(&s[0].0, Command::Goal { goal } if goal.label == "flag"));
    match &s[1].0 {
        Command::RiskSettings { settings } => assert_eq!(settings.gamma, 0.6),
        c => panic!("expected risk settings, got {c:?}"),
    }
    // The queue shows both, with their stage and the ETA from the light time
    // (now 50 s + 480 s light time, uplink in contact).
    assert!(h.query_by_label("goal 'flag'").is_some());
    assert!(
        h.query_by_label(
            "risk settings gamma=0.6 alpha=0.9 method=projection N=50 escape=up to 0.9 stop_after=10 s"
        )
        .is_some(),
        "the queue row of the risk settings"
    );
    assert_eq!(h.query_all_by_label("queued at link").count(), 2);
    assert_eq!(
        h.query_all_by_label_contains("ETA t = 530.0 (in 8.0 min)")
            .count(),
        2
    );
    // And when each answer can be on the ground: at the rover at 530 s, the downlink in
    // contact, one more light time.
    assert_eq!(
        h.query_all_by_label_contains("expected t = 1010.0 (in 16.0 min)")
            .count(),
        2
    );
    // The link radiates the goal: the ETA becomes the link's.
    sent.lock().unwrap()[0].1.on_link_event(
        52.0,
        &shared::protocol::BundleEvent::Radiated {
            attempt: 1,
            eta: 532.5,
        },
    );
    h.run();
    assert!(h.query_by_label("in flight").is_some());
    assert!(h.query_by_label_contains("ETA t = 532.5").is_some());
}

#[test]
fn a_rejected_command_shows_its_reason() {
    let (mut h, sent) = harness();
    h.run();
    h.get_by_label("Start").click();
    h.run();
    assert_eq!(sent.lock().unwrap().len(), 1);
    let ack = CommandAck {
        command_id: None,
        command_seq: Some(100),
        digest: "00".into(),
        status: AckStatus::Rejected {
            code: "replay".into(),
            reason: "sequence number 100 was already used".into(),
        },
        t: 530.2,
    };
    sent.lock().unwrap()[0].1.on_answer(1010.0, &ack);
    h.run();
    assert!(h.query_by_label("rejected").is_some(), "stage shown");
    assert!(
        h.query_by_label_contains("rejected (replay): sequence number 100 was already used")
            .is_some(),
        "reason shown"
    );
    assert!(h.query_by_label_contains("received t = 530.2").is_some());
}

#[test]
fn bad_settings_are_refused_with_the_field_named_and_nothing_is_sent() {
    let (mut h, sent) = harness();
    h.run();
    set_field(&mut h, "gamma", "abc");
    assert!(
        h.query_by_label_contains("preview: gamma is not a number")
            .is_some()
    );
    h.get_by_label("Send risk settings").click();
    h.run();
    assert!(sent.lock().unwrap().is_empty());
    // In the status line and in the event log.
    assert_eq!(
        h.query_all_by_label_contains("not sent: gamma: 'abc' is not a number")
            .count(),
        2
    );
    set_field(&mut h, "gamma", "0.3");
    set_field(&mut h, "alpha", "2");
    h.get_by_label("Send risk settings").click();
    h.run();
    assert!(sent.lock().unwrap().is_empty());
    assert!(
        h.query_all_by_label_contains("alpha must be in (0, 1]")
            .count()
            >= 1
    );
    // Sending a goal without picking one says so.
    h.get_by_label("Send goal").click();
    h.run();
    assert!(
        h.query_all_by_label_contains("pick a goal image in the library first")
            .count()
            >= 1
    );
}

#[test]
fn the_preview_shows_how_the_safe_set_changes_with_gamma() {
    let (mut h, _) = harness();
    h.run();
    // Rover gamma 0.5 (default): columns 0..=4 of the ramp are safe (CVaR <= 0.5).
    set_field(&mut h, "gamma", "0.5");
    assert!(
        h.query_by_label_contains(
            "safe set 50 % at rover gamma 0.5 -> 50 % at gamma 0.5 (+0 cells)"
        )
        .is_some()
    );
    set_field(&mut h, "gamma", "0.8");
    assert!(
        h.query_by_label_contains("-> 80 % at gamma 0.8 (+30 cells)")
            .is_some()
    );
    set_field(&mut h, "gamma", "0.12");
    assert!(
        h.query_by_label_contains("-> 20 % at gamma 0.12 (-30 cells)")
            .is_some()
    );
}

#[test]
fn a_route_is_built_in_order_and_sent() {
    let (mut h, sent) = harness();
    h.run();
    h.get_by_label("ridge").click();
    h.run();
    h.get_by_label("+ route").click();
    h.run();
    h.get_by_label("flag").click();
    h.run();
    h.get_by_label("+ route").click();
    h.run();
    assert!(h.query_by_label_contains("route: ridge -> flag").is_some());
    h.get_by_label("Send route").click();
    h.run();
    let s = sent.lock().unwrap();
    match &s[0].0 {
        Command::Route { goals } => {
            let l: Vec<&str> = goals.iter().map(|g| g.label.as_str()).collect();
            assert_eq!(l, ["ridge", "flag"]);
        }
        c => panic!("expected a route, got {c:?}"),
    }
}

#[test]
fn the_operator_names_draws_sends_and_clears_keep_out_zones() {
    let (mut h, sent) = harness();
    h.run();
    set_field(&mut h, "zone name", "sand trap");
    set_field(&mut h, "vertices x, y; ...", "10, 10; 12, 10; 12, 12");
    // A click on the map while drawing adds a vertex where the operator clicked.
    h.get_by_label("draw on map").click();
    h.run();
    assert!(h.state().state.keep_out.drawing);
    h.state_mut().state.keep_out.push_point([10.0, 12.0]);
    set_field(&mut h, "expires at t (s)", "900");
    h.get_by_label("Add zone").click();
    h.run();
    assert_eq!(h.state().state.keep_out.zones.len(), 1);
    assert!(
        h.query_by_label_contains("sand trap (4 vertices, until t = 900 s)")
            .is_some()
    );
    // A zone with a typo is refused with the reason, nothing added.
    set_field(&mut h, "zone name", "bad");
    set_field(&mut h, "vertices x, y; ...", "1, 1; 2; 3, 3");
    h.get_by_label("Add zone").click();
    h.run();
    assert_eq!(h.state().state.keep_out.zones.len(), 1);
    assert!(
        h.query_all_by_label_contains("keep-out vertices must be")
            .count()
            >= 1
    );
    h.get_by_label("Send keep-out zones").click();
    h.run();
    h.get_by_label("Clear all zones").click();
    h.run();
    let s = sent.lock().unwrap().clone();
    assert_eq!(s.len(), 2);
    match &s[0].0 {
        Command::KeepOut { zones } => {
            assert_eq!(zones.len(), 1);
            assert_eq!(zones[0].name, "sand trap");
            assert_eq!(
                zones[0].polygon,
                vec![[10.0, 10.0], [12.0, 10.0], [12.0, 12.0], [10.0, 12.0]]
            );
            assert_eq!(zones[0].expires_at, Some(900.0));
        }
        c => panic!("expected keep-out zones, got {c:?}"),
    }
    assert!(matches!(&s[1].0, Command::KeepOut { zones } if zones.is_empty()));
    assert!(h.query_by_label("keep-out zones cleared").is_some());
}

#[test]
fn the_top_bar_shows_the_gamma_in_force_and_an_escape_as_a_warning() {
    let (mut h, _) = harness();
    h.run();
    let mut t = shared::protocol::Telemetry {
        cycle: 3,
        mode: shared::protocol::RoverMode::Driving,
        pose: Default::default(),
        velocity: [0.4, 0.0],
        executed: vec![[0.0, 0.0], [1.0, 0.0]],
        samples: Vec::new(),
        guidance: None,
        risk: None,
        compute: Default::default(),
        health: Default::default(),
        goal: None,
        settings: Default::default(),
        gamma_in_force: 0.05,
        executed_risk: None,
        escape: false,
        keep_out: Vec::new(),
    };
    t.settings.gamma = 0.05;
    t.gamma_in_force = 0.25;
    t.executed_risk = Some(0.21);
    t.escape = true;
    t.health.escape_cycles = 7;
    h.state_mut().state.ingest_telemetry(60.0, 61.0, &t);
    h.run();
    assert!(
        h.query_by_label_contains("gamma commanded 0.050, in force 0.250; executed risk 0.210")
            .is_some()
    );
    assert!(
        h.query_by_label_contains(
            "ESCAPE: holding gamma 0.250 above the commanded 0.050 (7 escape cycles so far)"
        )
        .is_some()
    );
}
