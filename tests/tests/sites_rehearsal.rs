//! The shipped two-site rehearsal (`ground rehearse scenarios/two-sites.toml`): the
//! rover's timeline goes through the main site's command server, the backup site takes
//! the uplink authority and commands, and a later command of the main site is fenced;
//! both sites' archives end up the same.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use system_tests::{bin, temp_dir};

#[test]
fn the_two_site_rehearsal_hands_the_uplink_over_and_fences_the_old_site() {
    let out = temp_dir("sites-rehearsal");
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/two-sites.toml");
    let o = std::process::Command::new(bin("ground"))
        .arg("rehearse")
        .arg(&scenario)
        .arg("--out")
        .arg(&out)
        .output()
        .expect("running ground rehearse");
    assert!(
        o.status.success(),
        "the two-site rehearsal failed:\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sites.json")).unwrap()).unwrap();
    let sites = r["sites"].as_array().unwrap();
    let (main, backup) = (&sites[0], &sites[1]);
    assert_eq!(main["site"], "main");
    assert_eq!(backup["site"], "backup");
    assert_eq!(backup["authority"]["operator"], "carol");
    assert!(main["authority"].is_null());
    // The timeline's commands before the takeover: alice's at the main site, applied
    // (the start held by the policy and approved by bob).
    let mreq = main["requests"].as_array().unwrap();
    assert_eq!(mreq.len(), 5, "{main}");
    for q in &mreq[..4] {
        assert_eq!(q["operator"], "alice", "{q}");
        assert!(q["record"]["applied"].is_number(), "not applied: {q}");
    }
    assert!(
        mreq.iter()
            .any(|q| q["decision"]["operator"] == "bob" && q["decision"]["approved"] == true),
        "the held start was approved by bob: {main}"
    );
    // The main site's command after the takeover: refused as stale, never applied.
    let late = &mreq[4];
    assert_eq!(late["record"]["rejection_code"], "stale", "{late}");
    assert!(late["record"]["applied"].is_null(), "{late}");
    // The backup's command, with a sequence past the main site's by the jump: applied.
    let breq = backup["requests"].as_array().unwrap();
    assert_eq!(breq.len(), 1, "{backup}");
    assert_eq!(breq[0]["operator"], "carol");
    assert!(breq[0]["record"]["applied"].is_number(), "{}", breq[0]);
    assert!(
        breq[0]["seq"].as_u64().unwrap() > late["seq"].as_u64().unwrap() + 1024,
        "the backup's sequence is past the main site's window"
    );
    // The backup's gamma is in force at the end (the rover's side, from the listening
    // station's report).
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(rep["rover_final"]["gamma"], 0.45, "{}", rep["rover_final"]);
    // Both archives hold the same bundles.
    assert!(r["archive_main"].as_u64().unwrap() > 10, "{r}");
    assert_eq!(r["archive_main"], r["archive_backup"], "{r}");
    assert_eq!(r["only_main"], 0);
    assert_eq!(r["only_backup"], 0);
    let md = std::fs::read_to_string(out.join("sites.md")).unwrap();
    assert!(
        md.contains("| stale |") && md.contains("carol took the uplink authority"),
        "{md}"
    );
}
