//! The shipped two-rover rehearsal (`ground rehearse scenarios/two-rovers.toml`): one
//! link serves both rovers, each rover runs its own timeline with its own keys, and both
//! drive.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use system_tests::{bin, temp_dir};

fn scenarios() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios")
}

#[test]
fn the_two_rover_rehearsal_drives_both_rovers_over_one_link() {
    let out = temp_dir("fleet-rehearsal");
    let o = std::process::Command::new(bin("ground"))
        .arg("rehearse")
        .arg(scenarios().join("two-rovers.toml"))
        .arg("--out")
        .arg(&out)
        .output()
        .expect("running ground rehearse");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "the fleet rehearsal failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let rovers = report["rovers"].as_array().unwrap();
    let names: Vec<&str> = rovers.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["alpha", "beta"]);
    for r in rovers {
        let name = r["name"].as_str().unwrap();
        let s = &r["summary"];
        // risk settings, route, start (and alpha's prediction request) applied; nothing
        // left unsettled but what waits for the relay's next pass.
        let own: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(name).join("report.json")).unwrap(),
        )
        .unwrap();
        let waiting = own["commands"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| system_tests::awaits_next_pass(c))
            .count() as u64;
        assert!(s["applied"].as_u64().unwrap() + waiting >= 3, "{name}: {s}");
        assert!(s["unsettled"].as_u64().unwrap() <= waiting, "{name}: {s}");
        if s["unsettled"].as_u64().unwrap() > 0 {
            let l = &r["link"];
            let lost = l["uplink"]["counters"]["lost"].as_u64().unwrap()
                + l["downlink"]["counters"]["lost"].as_u64().unwrap();
            assert!(
                lost > 0,
                "{name}: unanswered commands on a link that lost nothing: {l}"
            );
        }
        assert!(
            s["telemetry_received"].as_u64().unwrap() >= 5,
            "{name}: {s}"
        );
        // Its own run directory with its own report and keys.
        let dir = out.join(name);
        assert!(dir.join("report.md").is_file(), "{name}: no report.md");
        assert!(dir.join("ground.keys").is_file(), "{name}: no keys");
        let own: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap())
                .unwrap();
        // Every injected fault was refused, with its reason (by the rover, or by the
        // link for a bad tag), except one whose bundle was lost and whose retransmission
        // (a round trip later) or answer waits for the relay's next pass.
        let faults: Vec<&serde_json::Value> = own["commands"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|c| !c["expect_rejection"].is_null())
            .collect();
        assert!(!faults.is_empty(), "{name}: no fault injected");
        let answered = faults
            .iter()
            .filter(|c| !system_tests::awaits_next_pass(c))
            .count() as u64;
        assert_eq!(
            s["rejected_as_expected"].as_u64().unwrap(),
            answered,
            "{name}: {s}"
        );
        // It drove: the track in its telemetry is at least half a metre long (unless its route
        // or start command waits for the relay's next pass). How far a wall-clock
        // rehearsal gets depends on the machine (each control cycle moves the rover one
        // cycle's worth, and a slower machine runs fewer cycles in the hour; on an
        // unseen world the drive may also safe-stop early), so the distance is not held
        // to more; a rover that stopped says why, in an event the ground received.
        let held_back = own["commands"].as_array().unwrap().iter().any(|c| {
            let d = c["description"].as_str().unwrap_or("");
            (d == "mode start" || d.starts_with("route")) && system_tests::awaits_next_pass(c)
        });
        assert!(
            held_back || s["driven_m"].as_f64().unwrap() >= 0.5,
            "{name} did not drive: {s}\nat the end: {}\nevents: {}",
            own["rover_final"],
            own["events"]
        );
        if own["rover_final"]["mode"] == "safe_stopped" {
            let why = own["events"]
                .as_array()
                .unwrap()
                .iter()
                .any(|e| e["kind"] == "SafetyStop" || e["kind"] == "SimSafetyFailure");
            assert!(
                why,
                "{name} safe-stopped without a reason on the ground: {own}"
            );
        }
        // Its share of the link: half the relay's rate in every window (mars-relay:
        // 8000 bit/s up, 64000 down), and it carried this rover's traffic.
        let link = &r["link"];
        assert_eq!(
            link["uplink"]["contacts"][0]["rate_bps"].as_f64(),
            Some(4000.0),
            "{name}: {link}"
        );
        assert_eq!(
            link["downlink"]["contacts"][0]["rate_bps"].as_f64(),
            Some(32000.0)
        );
        assert!(
            link["uplink"]["counters"]["delivered"].as_u64().unwrap() >= 3,
            "{name}: {link}"
        );
        assert!(link["downlink"]["counters"]["delivered"].as_u64().unwrap() >= 5);
    }
    // The two rovers' keys differ: one rover's ground cannot command the other.
    let a = std::fs::read_to_string(out.join("alpha").join("ground.keys")).unwrap();
    let b = std::fs::read_to_string(out.join("beta").join("ground.keys")).unwrap();
    assert_ne!(a, b);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("| alpha |") && md.contains("| beta |"), "{md}");
    assert!(
        md.contains("| 4000 |") && md.contains("| 32000 |"),
        "each rover's share of the rate: {md}"
    );
}
