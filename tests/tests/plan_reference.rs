//! The plain NumPy + ONNX Runtime reference of the sampler (`tools/reference_sampler.py`)
//! reproduces the Rust planner's exact c_risk and the model's output on recorded
//! problems, and `plan-reference` times both and writes its table (issue 15, item 3).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use system_tests::{bin, temp_dir};

#[test]
fn the_reference_sampler_plans_the_same_problems_as_the_rover() {
    let root = env!("CARGO_MANIFEST_DIR").to_string() + "/..";
    let python = format!("{root}/.venv/bin/python");
    assert!(
        std::path::Path::new(&python).exists(),
        "{python} missing: run scripts/setup"
    );
    let out = temp_dir("plan-reference");
    let o = Command::new(bin("plan-reference"))
        .current_dir(&root)
        .arg("scenarios/mars-yard-hard.toml")
        .arg("--out")
        .arg(&out)
        .args([
            "--seconds",
            "4",
            "--every",
            "3",
            "--n",
            "1,8",
            "--rounds",
            "1",
        ])
        .arg("--python")
        .arg(&python)
        .output()
        .expect("running plan-reference");
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.success(),
        "plan-reference failed:\n{stdout}\n{stderr}"
    );
    // The check ran on the recorded problems and passed.
    assert!(
        stdout.contains("reference_sampler: c_risk of") && stdout.contains("within"),
        "{stdout}"
    );
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    for row in [
        "| none | 1 |",
        "| none | 8 |",
        "| projection | 1 |",
        "| projection | 8 |",
    ] {
        assert!(table.contains(row), "{row} missing:\n{table}");
    }
    // Both implementations planned every problem.
    let times: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("times.json")).unwrap()).unwrap();
    let problems = serde_json::from_slice::<Vec<serde_json::Value>>(
        &std::fs::read(out.join("problems.json")).unwrap(),
    )
    .unwrap()
    .len();
    assert!(problems >= 3, "{problems} problems");
    for side in ["rust", "reference"] {
        for per_n in times[side].as_array().unwrap() {
            for t in per_n.as_array().unwrap() {
                assert_eq!(t["total_ms"].as_array().unwrap().len(), problems, "{side}");
            }
        }
    }
    // A reference that computes another c_risk is caught by the check.
    let mut check: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("check.json")).unwrap()).unwrap();
    let c = check["c_risk"][0]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .find(|v| v.is_number())
        .expect("a finite c_risk in the check");
    *c = serde_json::json!(c.as_f64().unwrap() + 0.01);
    std::fs::write(out.join("check.json"), serde_json::to_vec(&check).unwrap()).unwrap();
    let o = Command::new(&python)
        .arg(format!("{root}/tools/reference_sampler.py"))
        .arg(&out)
        .arg("--check")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("c_risk differs"),
        "{err}"
    );
}
