//! Reproducible rehearsals: two lock-step rehearsals of the same scenario and seed give
//! the same report (apart from its wall-clock figures) and the same per-cycle decisions;
//! the rover's flight recording replays to the same decisions, and one altered input
//! makes the replay fail at that cycle.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use autonomy::recorder::{FlightLog, FlightRecorder};
use system_tests::{bin, rehearse_lockstep, temp_dir};

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// Runs a lock-step rehearsal of the quick fixture into `out`; returns its report text.
fn rehearse(out: &Path, seed: u64) -> String {
    let scenario = root().join("tests/fixtures/quick-rehearsal.toml");
    rehearse_lockstep(&scenario, out, &["--seed", &seed.to_string()]);
    std::fs::read_to_string(out.join("report.json")).unwrap()
}

/// The report without its `"wall"` key, re-serialised.
fn without_wall(text: &str) -> String {
    let mut v: serde_json::Value = serde_json::from_str(text).unwrap();
    let wall = v.as_object_mut().unwrap().remove("wall");
    assert!(
        wall.is_some(),
        "the report keeps its wall-clock figures under \"wall\""
    );
    serde_json::to_string_pretty(&v).unwrap()
}

fn replay(file: &Path) -> (bool, String) {
    let o = Command::new(bin("rover"))
        .arg("replay")
        .arg("--verify")
        .arg(file)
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
fn two_lockstep_rehearsals_agree_and_the_flight_recording_replays() {
    let dir = temp_dir("lockstep");
    let (a, b) = (dir.join("a"), dir.join("b"));
    let ra = rehearse(&a, 7);
    let rb = rehearse(&b, 7);
    let report: serde_json::Value = serde_json::from_str(&ra).unwrap();
    assert_eq!(report["clock_mode"], "lockstep");
    assert_eq!(report["summary"]["unsettled"], 0, "{ra}");
    assert_eq!(
        report["summary"]["goals_reached"], 1,
        "{}",
        report["events"]
    );
    assert_eq!(
        without_wall(&ra),
        without_wall(&rb),
        "two lock-step rehearsals with the same seed gave different reports"
    );

    // Identical per-cycle decisions (and inputs) in the two flight recordings.
    let fa = FlightLog::read(&a.join("rover-flight.mcap")).unwrap();
    let fb = FlightLog::read(&b.join("rover-flight.mcap")).unwrap();
    assert!(fa.truncated.is_none() && fb.truncated.is_none());
    assert!(
        fa.records.len() > 20,
        "{} cycles recorded",
        fa.records.len()
    );
    assert_eq!(fa.records.len(), fb.records.len());
    for (x, y) in fa.records.iter().zip(&fb.records) {
        assert_eq!(x.cycle, y.cycle);
        assert!(
            x.decision == y.decision && x.inputs == y.inputs,
            "cycle {} differs between the two runs",
            x.cycle
        );
    }

    // The recording replays to the same decisions.
    let (ok, text) = replay(&a.join("rover-flight.mcap"));
    assert!(ok, "replay --verify failed: {text}");
    assert!(text.contains("every decision identical"), "{text}");

    // One altered input (the pose estimate of one cycle, 5 cm to the side) fails the
    // replay at that cycle.
    let k = fa.records.len() / 2;
    let altered = dir.join("altered.mcap");
    {
        let mut w = FlightRecorder::create(&altered, &fa.header, u64::MAX).unwrap();
        for (i, rec) in fa.records.iter().enumerate() {
            let mut rec = rec.clone();
            if i == k {
                rec.inputs.pose.pose.y += 0.05;
            }
            w.write(&rec).unwrap();
        }
        w.finish().unwrap();
    }
    let (ok, text) = replay(&altered);
    assert!(!ok, "an altered recording verified: {text}");
    let want = format!("cycle {} differs", fa.records[k].cycle);
    assert!(text.contains(&want), "expected '{want}' in: {text}");
}

#[test]
fn replay_refuses_what_is_not_a_flight_recording() {
    let dir = temp_dir("replay-bad");
    let f = dir.join("x.mcap");
    std::fs::write(&f, b"not an mcap file").unwrap();
    let (ok, text) = replay(&f);
    assert!(!ok);
    assert!(text.contains("not a flight recording"), "{text}");
    let (ok, text) = replay(&dir.join("missing.mcap"));
    assert!(!ok);
    assert!(text.contains("missing.mcap"), "{text}");
}
