//! The shipped two-site rehearsals: `scenarios/two-sites.toml` (one rover) and
//! `scenarios/two-sites-two-rovers.toml` (two rovers on one relay, two sites each). Each
//! rover's timeline goes through its main site's command server, the backup site takes
//! the uplink authority and commands, and a later command of the main site is fenced;
//! both sites' archives end up the same.
//!
//! The relay loses 2 % of transmissions; a command whose transmission (or whose answer's)
//! was lost is sent again about a round trip later, and then waits in the link for the
//! next pass, after the rehearsal's end (`system_tests::awaits_next_pass`). Such a
//! command is allowed to be unanswered; none may have another outcome than its own.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use system_tests::{awaits_next_pass, temp_dir};

fn rehearse(scenario: &str, out: &Path) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(scenario);
    system_tests::rehearse(&path, out, &[]);
}

/// Checks one rover's two sites (`dir/sites.json`, `dir/report.json`); `main_timeline` is
/// how many of the main site's requests are the rover's timeline (the last one is the
/// main site's late command).
fn check_sites(dir: &Path, main_timeline: usize) {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("sites.json")).unwrap()).unwrap();
    let sites = r["sites"].as_array().unwrap();
    let (main, backup) = (&sites[0], &sites[1]);
    assert_eq!(main["site"], "main");
    assert_eq!(backup["site"], "backup");
    assert_eq!(backup["authority"]["operator"], "carol");
    assert!(main["authority"].is_null());
    // The timeline's commands before the takeover: alice's at the main site, applied
    // (the start held by the policy and approved by bob).
    let mreq = main["requests"].as_array().unwrap();
    assert_eq!(mreq.len(), main_timeline + 1, "{main}");
    for q in &mreq[..main_timeline] {
        assert_eq!(q["operator"], "alice", "{q}");
        let rec = &q["record"];
        assert!(
            rec["applied"].is_number() || awaits_next_pass(rec),
            "neither applied nor waiting: {q}"
        );
    }
    assert!(
        mreq.iter()
            .any(|q| q["decision"]["operator"] == "bob" && q["decision"]["approved"] == true),
        "the held start was approved by bob: {main}"
    );
    // The main site's command after the takeover: never applied; refused as stale once
    // answered.
    let late = &mreq[main_timeline]["record"];
    assert!(
        late["applied"].is_null(),
        "the fenced command was applied: {late}"
    );
    assert!(
        late["rejection_code"] == "stale" || late["status"].is_null(),
        "{late}"
    );
    // The backup's command, numbered past the main site's window: applied.
    let breq = backup["requests"].as_array().unwrap();
    assert_eq!(breq.len(), 1, "{backup}");
    assert_eq!(breq[0]["operator"], "carol");
    let b = &breq[0]["record"];
    assert!(b["applied"].is_number() || awaits_next_pass(b), "{b}");
    assert!(
        breq[0]["seq"].as_u64().unwrap() > mreq[main_timeline]["seq"].as_u64().unwrap() + 1024,
        "the backup's sequence is past the main site's window"
    );
    if b["applied"].is_number() {
        // The backup's gamma in force at the end (the listening station's report).
        let rep: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap())
                .unwrap();
        assert_eq!(rep["rover_final"]["gamma"], 0.45, "{}", rep["rover_final"]);
    }
    // Both archives hold the same bundles.
    assert!(r["archive_main"].as_u64().unwrap() > 10, "{r}");
    assert_eq!(r["archive_main"], r["archive_backup"], "{r}");
    assert_eq!(r["only_main"], 0);
    assert_eq!(r["only_backup"], 0);
    let md = std::fs::read_to_string(dir.join("sites.md")).unwrap();
    assert!(md.contains("carol took the uplink authority"), "{md}");
}

#[test]
fn the_two_site_rehearsal_hands_the_uplink_over_and_fences_the_old_site() {
    let out = temp_dir("sites-rehearsal");
    rehearse("two-sites.toml", &out);
    check_sites(&out, 4);
}

#[test]
fn two_rovers_with_two_sites_each_hand_over_and_fence() {
    let out = temp_dir("sites-fleet-rehearsal");
    rehearse("two-sites-two-rovers.toml", &out);
    // alpha runs mars-sim's timeline (4 commands), beta fleet/beta.toml's (3).
    check_sites(&out.join("alpha"), 4);
    check_sites(&out.join("beta"), 3);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    for r in report["rovers"].as_array().unwrap() {
        assert!(r["sites"]["archive_main"].as_u64().unwrap() > 10, "{r}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("alpha's two sites") && md.contains("beta's two sites"),
        "{md}"
    );
}
