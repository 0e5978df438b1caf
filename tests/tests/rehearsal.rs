//! `ground rehearse` end to end: three processes, the scripted timeline, the report.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use system_tests::{bin, temp_dir};

#[test]
fn short_rehearsal_writes_a_report_with_every_command_settled() {
    let dir = temp_dir("rehearsal");
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let scenario = format!("{root}/tests/fixtures/quick-rehearsal.toml");
    let out = dir.join("run");
    let o = Command::new(bin("ground"))
        .args(["rehearse", &scenario, "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "ground rehearse failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("rehearsal ends: every command settled and the rover is at rest"),
        "{stdout}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let s = &report["summary"];
    // The scenario's keep-out zone, then the timeline's four commands and two faults.
    assert_eq!(s["sent"], 6);
    assert_eq!(s["accepted"], 4);
    assert_eq!(s["applied"], 4);
    // The forged one is refused by the link (its hop tag does not verify), the
    // out-of-range one by the rover.
    assert_eq!(s["rejected"], 1);
    assert_eq!(s["refused_by_link"], 1);
    assert_eq!(s["rejected_as_expected"], 2);
    assert_eq!(s["unsettled"], 0);
    let d = s["mean_one_way_delay_s"].as_f64().unwrap();
    assert!((1.3..2.5).contains(&d), "mean one-way delay {d}");
    // Every command's stages are in the report.
    for c in report["commands"].as_array().unwrap() {
        let stages: &[&str] = if c["link_outcome"] == "refused" {
            &["sent"]
        } else {
            &["sent", "custody", "radiated", "received", "answered"]
        };
        for &stage in stages {
            assert!(
                c[stage].is_number(),
                "command {} lacks {stage}: {c}",
                c["index"]
            );
        }
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| # | seq | command |") && md.contains("hop tag does not verify"));
    assert_eq!(report["rover_final"]["gamma"], 0.6);
    // The rover drove to its goal by itself (its own arrival decision), without a
    // ground-truth safety failure.
    assert_eq!(s["goals_reached"], 1, "{}", report["events"]);
    assert_eq!(s["safety_failures"], 0);
    // The traverse picture is a real PNG of the world's size class.
    let png = std::fs::read(out.join("traverse.png")).unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(png));
    let info = dec.read_info().unwrap();
    assert!(info.info().width >= 400 && info.info().height >= 300);
    // The MCAP recording, read back by the Python `mcap` library: every message decodes.
    let v = system_tests::check_mcap(&out.join("recording.mcap"));
    assert_eq!(
        v["channels"]["/rover/pose"]["schema"],
        "foxglove.PoseInFrame"
    );
    assert_eq!(v["channels"]["/events"]["schema"], "foxglove.Log");
    assert_eq!(
        v["counts"]["/wire/uplink"], 6,
        "every command sent is recorded: {v}"
    );
    assert_eq!(v["command_types"]["keep_out"], 1, "the keep-out zones: {v}");
    // Who sent each: the scripted timeline (in the recording and the report).
    let ops = v["operations"].as_array().unwrap();
    assert_eq!(ops.len(), 6, "{v}");
    assert!(
        ops.iter().all(|o| o[0] == "sent" && o[1] == "timeline"),
        "{v}"
    );
    assert!(
        md.contains("| timeline |"),
        "the report says who sent each command"
    );
    assert!(v["envelope_kinds"]["ack"].as_u64().unwrap() >= 6, "{v}");
    assert!(v["counts"]["/rover/pose"].as_u64().unwrap() >= 1, "{v}");
    // The rerun recording, checked by `rerun rrd verify` of the PyPI rerun-sdk (same minor
    // version as the Rust SDK).
    let rrd = out.join("recording.rrd");
    assert!(
        std::fs::metadata(&rrd).unwrap().len() > 1000,
        "the .rrd is (nearly) empty"
    );
    let o = Command::new(format!("{root}/.venv/bin/rerun"))
        .args(["rrd", "verify"])
        .arg(&rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "rerun rrd verify failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    // And it holds the map, the track and the events.
    let o = Command::new(format!("{root}/.venv/bin/rerun"))
        .args(["rrd", "stats"])
        .arg(&rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    let stats = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "rerun rrd stats failed: {stats}");
    // The keep-out zones are in it.
    let o = Command::new(format!("{root}/.venv/bin/rerun"))
        .args(["rrd", "print"])
        .arg(&rrd)
        .env("RERUN_ANALYTICS", "0")
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && printed.contains("/map/keep_out"),
        "the .rrd has no keep-out zones: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    // run.json lets a console join the rehearsal while it runs.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert!(
        info["ground_endpoint"]
            .as_str()
            .unwrap()
            .starts_with("tcp/127.0.0.1:")
    );
}
