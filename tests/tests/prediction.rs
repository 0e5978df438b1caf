//! The ground's prediction on a real lock-step rehearsal (the real link, rover and ground
//! binaries; the rover downlinks its planner state every 10 s): the ground's re-planned
//! cycle is the rover's decision bit for bit (and the flight recorder's); a draft
//! keep-out zone changes the prediction; `ground predict` writes its CSV and plot; the
//! console's Predict panel, driven headless on the recording, shows the predicted
//! trajectory and the gamma sweep.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use autonomy::prediction::{Draft, PredictionSnapshot};
use autonomy::recorder::{Decision, FlightLog};
use egui_kittest::Harness;
use egui_kittest::kittest::Queryable;
use ground::console::{ConsoleApp, ReplayBackend};
use ground::predict::Predictor;
use ground::predict_report::read_recording;
use shared::protocol::KeepOutZone;
use system_tests::{bin, rehearse_lockstep, temp_dir};

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

fn scenario() -> PathBuf {
    root().join("tests/fixtures/predict-rehearsal.toml")
}

/// The rehearsal's run directory (one rehearsal for every test of this file).
fn run_dir() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = temp_dir("prediction");
        rehearse_lockstep(&scenario(), &out, &["--full-duration"]);
        out
    })
}

fn rover_spec() -> shared::scenario::world::RoverSpec {
    shared::scenario::Scenario::load(&scenario())
        .unwrap()
        .scenario
        .rover
        .unwrap()
}

fn model() -> PathBuf {
    autonomy::mission::default_model_dir().unwrap()
}

#[test]
fn the_grounds_prediction_of_a_recorded_cycle_is_the_rovers_decision_bit_for_bit() {
    let (states, obs) = read_recording(&run_dir().join("recording.mcap")).unwrap();
    assert!(
        states.len() >= 2,
        "the rover downlinked its planner state at least twice, got {}",
        states.len()
    );
    assert!(!obs.poses.is_empty(), "telemetry was recorded");
    // The flight recorder (every cycle in lock-step) holds the same decisions.
    let log = FlightLog::read(&run_dir().join("rover-flight.mcap")).unwrap();
    let first = PredictionSnapshot::decode(&states[0]).unwrap();
    let mut p = Predictor::new(&model(), &states[0].model_digest, &first, rover_spec()).unwrap();
    for msg in &states {
        let snap = PredictionSnapshot::decode(msg).unwrap();
        assert!(!snap.deadline_missed, "no deadline in lock-step");
        let rec = log
            .records
            .iter()
            .find(|r| r.inputs.t == snap.plan.inputs.t)
            .expect("the flight recording holds the state's cycle");
        assert_eq!(
            rec.decision.first_difference(&snap.decision),
            None,
            "the downlinked decision is the recorded one (cycle {})",
            snap.cycle
        );
        let mine = Decision::of(&p.cycle(&snap, &Draft::default()).unwrap());
        assert_eq!(
            mine.first_difference(&snap.decision),
            None,
            "the ground's cycle {} differs from the rover's",
            snap.cycle
        );
        assert!(!mine.candidates.is_empty());
    }
}

#[test]
fn a_draft_keep_out_zone_changes_the_prediction() {
    let (states, _) = read_recording(&run_dir().join("recording.mcap")).unwrap();
    // A state where the rover drives (its executed trajectory leaves its spot).
    let (msg, snap) = states
        .iter()
        .map(|m| (m, PredictionSnapshot::decode(m).unwrap()))
        .find(|(_, s)| {
            s.decision
                .executed
                .last()
                .is_some_and(|e| e[0].hypot(e[1]) > 0.3)
        })
        .expect("a planner state of a driving cycle");
    let mut p = Predictor::new(&model(), &msg.model_digest, &snap, rover_spec()).unwrap();
    let base = p.cycle(&snap, &Draft::default()).unwrap();
    // A zone over the end of the rover's executed trajectory (not over the rover).
    let pose = base.pose;
    let end = base.executed.last().unwrap();
    let w = pose.to_world([f64::from(end[0]), f64::from(end[1])]);
    let h = 0.6;
    let zone = KeepOutZone {
        name: "draft".into(),
        polygon: vec![
            [w[0] - h, w[1] - h],
            [w[0] + h, w[1] - h],
            [w[0] + h, w[1] + h],
            [w[0] - h, w[1] + h],
        ],
        expires_at: None,
    };
    let inside = |q: [f64; 2]| (q[0] - w[0]).abs() < h && (q[1] - w[1]).abs() < h;
    assert!(!inside([pose.x, pose.y]), "the zone is clear of the rover");
    let draft = Draft {
        keep_out: Some(vec![zone]),
        ..Draft::default()
    };
    let with = p.cycle(&snap, &draft).unwrap();
    assert_ne!(
        Decision::of(&with).first_difference(&Decision::of(&base)),
        None,
        "the draft zone changes the decision"
    );
    let enters = with
        .executed
        .iter()
        .any(|q| inside(pose.to_world([f64::from(q[0]), f64::from(q[1])])));
    assert!(
        !enters,
        "the predicted trajectory keeps out of the draft zone: {:?}",
        with.executed
    );
    // The rollout with the zone never drives into it either, and its first risk map
    // (the console's predicted safe set) has the zone outside the safe set.
    let ro = p.rollout(&snap, &draft, 20.0);
    assert!(!ro.cycles.is_empty());
    let img = ro.first_risk.as_ref().expect("the first cycle's risk map");
    let dil = img.dilated().unwrap().expect("its dilated layer");
    let cell = |x: f64, y: f64| {
        let i = ((x - img.origin[0]) / img.resolution).round() as usize;
        let j = ((y - img.origin[1]) / img.resolution).round() as usize;
        dil[j * img.width as usize + i]
    };
    let gamma = with.gamma_in_force;
    assert!(
        !risk::within(cell(w[0], w[1]), gamma),
        "the zone's centre is outside the predicted safe set: {}",
        cell(w[0], w[1])
    );
    for c in &ro.cycles {
        assert!(
            !inside([c.pose.x, c.pose.y]),
            "the predicted body enters the zone at t = {}: ({:.2}, {:.2})",
            c.t,
            c.pose.x,
            c.pose.y
        );
    }
    // A draft the planner cannot use is an error, not a prediction.
    let mut bad = snap.plan.state.settings.clone().unwrap_or_default();
    bad.samples = 0;
    let err = p
        .cycle(
            &snap,
            &Draft {
                settings: Some(bad),
                ..Draft::default()
            },
        )
        .unwrap_err();
    assert!(err.to_string().contains("N must be at least 1"), "{err}");
}

/// Runs `ground predict FILE ARGS --out OUT`: whether it succeeded, and its output.
fn ground_predict(file: &Path, args: &[&str], out: &Path) -> (bool, String) {
    let o = Command::new(bin("ground"))
        .arg("predict")
        .arg(file)
        .args(args)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    (o.status.success(), text)
}

#[test]
fn ground_predict_on_a_recorded_rehearsal_writes_its_csv_and_plot() {
    let out = temp_dir("predict-out");
    let (ok, text) = ground_predict(
        &run_dir().join("recording.mcap"),
        &["--gammas", "0.2,0.6", "--horizon-s", "20"],
        &out,
    );
    assert!(ok, "ground predict failed: {text}");
    let csv = std::fs::read_to_string(out.join("prediction.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let g = header
        .iter()
        .position(|h| *h == "gamma")
        .expect("a gamma column");
    let gammas: Vec<f64> = lines
        .map(|l| l.split(',').nth(g).unwrap().parse().unwrap())
        .collect();
    assert!(!gammas.is_empty());
    assert_eq!(
        gammas.iter().filter(|v| **v == 0.2).count(),
        gammas.iter().filter(|v| **v == 0.6).count(),
        "one row per state and gamma"
    );
    assert!(gammas.iter().all(|v| *v == 0.2 || *v == 0.6));
    let check = std::fs::read_to_string(out.join("check.csv")).unwrap();
    let rows: Vec<&str> = check.lines().skip(1).collect();
    assert_eq!(rows.len(), gammas.len() / 2);
    assert!(
        rows.iter().all(|r| r.split(',').nth(2) == Some("true")),
        "every state's cycle re-planned identically:\n{check}"
    );
    assert!(text.contains("bit for bit"), "{text}");
    let png = std::fs::read(out.join("gamma.png")).unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(png));
    let info = dec.read_info().unwrap();
    assert_eq!(info.info().width, 900);
    assert!(
        std::fs::read_to_string(out.join("summary.md"))
            .unwrap()
            .contains("| gamma |")
    );
}

#[test]
fn ground_predict_refuses_bad_input_with_a_clear_error() {
    let dir = temp_dir("predict-bad");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file").unwrap();
    let run = |args: &[&str], file: &Path| {
        let (ok, text) = ground_predict(file, args, &dir.join("out"));
        assert!(!ok, "ground predict accepted {args:?}: {text}");
        text
    };
    assert!(run(&[], &junk).contains("not an MCAP file"));
    let rec = run_dir().join("recording.mcap");
    assert!(run(&["--gammas", "0.2,nan"], &rec).contains("--gammas"));
    assert!(run(&["--horizon-s=-1"], &rec).contains("--horizon-s"));
    assert!(run(&["--from-t", "1e6"], &rec).contains("none in the span"));
    // A recording without planner states says how to get one.
    let quick = temp_dir("predict-none");
    rehearse_lockstep(
        &root().join("tests/fixtures/quick-rehearsal.toml"),
        &quick,
        &[],
    );
    let e = run(&[], &quick.join("recording.mcap"));
    assert!(e.contains("holds no planner state"), "{e}");
}

/// Runs the harness until the prediction finishes (bounded).
fn wait_prediction(h: &mut Harness<'_, ConsoleApp>) {
    let t0 = Instant::now();
    h.step();
    while h.state().predicting() {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "the prediction did not finish"
        );
        std::thread::sleep(Duration::from_millis(50));
        h.step();
    }
    h.run();
}

#[test]
fn the_consoles_predict_panel_shows_the_predicted_trajectory_and_the_gamma_plot() {
    let replay = ReplayBackend::open(&run_dir().join("recording.mcap")).unwrap();
    let st = ground::console::initial_state(Some(&scenario()), &[]).unwrap();
    let mut app = ConsoleApp::new(st, Box::new(replay));
    app.state.predict.horizon_s = 10.0;
    let mut h = Harness::builder()
        .with_size(egui::Vec2::new(1600.0, 1400.0))
        .build_ui_state(|ui, app: &mut ConsoleApp| app.frame(ui), app);
    h.run();
    assert!(
        h.state().state.planner_state.is_some(),
        "the replay delivers the planner states"
    );
    assert!(
        h.query_by_label_contains("planner state of cycle")
            .is_some()
    );
    // The rover's own settings: the first cycle is the rover's decision.
    h.state_mut().state.predict.draft_settings = false;
    h.get_by_label("Predict").click();
    wait_prediction(&mut h);
    let v = h.state().state.prediction.clone().expect("a prediction");
    assert_eq!(v.identical, Some(true), "{v:?}");
    assert!(v.risk.is_some(), "the predicted safe set");
    // The map can show the predicted safe set instead of the downlinked one.
    h.get_by_label("predicted safe set").click();
    h.run();
    assert!(h.state().state.map.show_predicted_risk);
    assert!(v.executed.len() >= 2 && !v.candidates.is_empty() && !v.path.is_empty());
    assert!(
        h.query_by_label_contains("prediction (the rover's settings in force)")
            .is_some()
    );
    assert!(
        h.query_by_label_contains("identical to the rover's decision")
            .is_some()
    );
    // A gamma sweep with the draft settings of the form.
    h.state_mut().state.predict.draft_settings = true;
    h.state_mut().state.form.gamma = "0.3".into();
    // Lay the panel out with the draft before clicking: a click lands where the last
    // frame drew the button.
    h.run();
    h.get_by_label("Gamma sweep").click();
    wait_prediction(&mut h);
    let v = h.state().state.prediction.clone().expect("a sweep");
    assert_eq!(
        v.sweep.len(),
        ground::console::prediction::SWEEP_GAMMAS.len()
    );
    assert!(v.label.contains("gamma 0.3"), "{}", v.label);
    assert!(h.query_by_label_contains("gamma 0.10: ").is_some());
    assert!(h.query_by_label_contains("gamma 1.00: ").is_some());
    // A draft goal: the library's goal, predicted instead of the rover's.
    {
        let st = &mut h.state_mut().state;
        st.predict.draft_settings = false;
        st.predict.draft_goal = true;
        st.selected_goal = Some(0);
    }
    let label = h.state().state.goals[0].label.clone();
    h.run();
    h.get_by_label("Predict").click();
    wait_prediction(&mut h);
    let v = h
        .state()
        .state
        .prediction
        .clone()
        .expect("a goal prediction");
    assert_eq!(v.label, format!("draft: goal '{label}'"));
    assert_eq!(v.identical, None, "a draft is not compared with the rover");
    assert!(!v.path.is_empty());
}

#[test]
fn the_rehearsal_report_says_what_the_ground_predicted_and_what_happened() {
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir().join("report.json")).unwrap())
            .unwrap();
    // The risk settings sent at t = 40 s, after a planner state reached the ground.
    let preds = report["predictions"].as_array().unwrap();
    let p = preds
        .iter()
        .find(|p| {
            p["description"]
                .as_str()
                .unwrap()
                .starts_with("risk settings gamma=0.5")
        })
        .expect("a prediction for the risk settings sent with a planner state on the ground");
    assert!(p["state_age_s"].as_f64().unwrap() > 0.0);
    assert!(
        ["arrived", "safe_stop", "out_of_map", "horizon"].contains(&p["outcome"].as_str().unwrap()),
        "{p}"
    );
    assert!(
        p["observed"]
            .as_str()
            .unwrap()
            .starts_with("applied at t = ")
    );
    // Every command has its predicted stage times once the link was heard; observed
    // arrivals are not earlier than predicted minus the link's jitter.
    for c in report["commands"].as_array().unwrap().iter().skip(1) {
        let pred = &c["predicted"];
        let at = pred["at_rover"].as_f64().expect("a predicted arrival");
        let got = c["received"].as_f64().expect("received");
        assert!(
            (got - at).abs() < 5.0,
            "command {}: received {got}, predicted {at}",
            c["index"]
        );
    }
    // Every arrival the rover declared is checked against where the ground said the goal
    // is (its flag).
    let arrivals = report["arrivals"].as_array().unwrap();
    assert_eq!(
        arrivals.len() as u64,
        report["summary"]["goals_reached"].as_u64().unwrap()
    );
    assert!(!arrivals.is_empty(), "the drive declared goals");
    // The route's goals and their survey flags (tests/fixtures/predict-rehearsal.toml): the
    // goal is the flag the view shows, as in the evaluation's trials.
    let flags = [
        ("flag-west", [8.0, 6.0]),
        ("flag-east", [14.0, 5.0]),
        ("home", [2.0, 7.0]),
    ];
    for a in arrivals {
        let label = a["label"].as_str().unwrap();
        let flag = flags.iter().find(|f| f.0 == label).map(|f| f.1);
        assert!(flag.is_some(), "{a}");
        let r = a["rover_at"].as_array().unwrap();
        let g = a["goal_at"].as_array().unwrap();
        let at = [g[0].as_f64().unwrap(), g[1].as_f64().unwrap()];
        assert_eq!(Some(at), flag, "{a}");
        let d = (r[0].as_f64().unwrap() - g[0].as_f64().unwrap())
            .hypot(r[1].as_f64().unwrap() - g[1].as_f64().unwrap());
        assert!((a["distance_m"].as_f64().unwrap() - d).abs() < 1e-9, "{a}");
        assert_eq!(a["within_tolerance"].as_bool().unwrap(), d <= 1.0, "{a}");
    }
    // After one declaration the rover declares no other until it has moved 2 m away
    // (`ExecutiveConfig::rearm_m`): the goal view just reached is not taken for the next.
    for w in arrivals.windows(2) {
        let (p, q) = (
            w[0]["rover_at"].as_array().unwrap(),
            w[1]["rover_at"].as_array().unwrap(),
        );
        let apart = (p[0].as_f64().unwrap() - q[0].as_f64().unwrap())
            .hypot(p[1].as_f64().unwrap() - q[1].as_f64().unwrap());
        assert!(
            apart >= 2.0 - 0.01,
            "two declarations {apart:.2} m apart: {w:?}"
        );
    }
    let md = std::fs::read_to_string(run_dir().join("report.md")).unwrap();
    assert!(md.contains("## Arrivals declared"));
    assert!(md.contains("## Predicted and observed stage times"));
    assert!(md.contains("## What the ground predicted each command would do"));
}

#[test]
fn ground_predict_reads_a_span_of_the_rovers_flight_recording() {
    let out = temp_dir("predict-flight");
    let (ok, text) = ground_predict(
        &run_dir().join("rover-flight.mcap"),
        &[
            "--flight-every",
            "40",
            "--from-t",
            "10",
            "--to-t",
            "40",
            "--gammas",
            "0.4",
            "--horizon-s",
            "5",
        ],
        &out,
    );
    assert!(ok, "ground predict --flight-every failed: {text}");
    let check = std::fs::read_to_string(out.join("check.csv")).unwrap();
    let rows: Vec<&str> = check.lines().skip(1).collect();
    assert!(!rows.is_empty(), "states from the span");
    for r in &rows {
        let f: Vec<&str> = r.split(',').collect();
        let t: f64 = f[1].parse().unwrap();
        assert!((10.0..=40.0).contains(&t), "state at {t} outside the span");
        assert_eq!(f[2], "true", "re-planned identically: {r}");
    }
}
