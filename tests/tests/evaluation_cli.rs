//! `rover-eval` with deploy rules, mismatches and several model sets, and `rover-trace`,
//! as a user runs them (issue 14): the arms the table promises, the paired comparisons,
//! clear errors for bad settings, and a per-cycle trace of the drive the evaluation scored.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use system_tests::{bin, temp_dir};

fn root() -> String {
    env!("CARGO_MANIFEST_DIR").to_string() + "/.."
}

#[test]
fn rover_eval_runs_rules_mismatches_and_model_sets_and_pairs_them() {
    let out = temp_dir("eval-cli");
    let o = Command::new(bin("rover-eval"))
        .current_dir(root())
        .args([
            "scenarios/validation/val-spot-easy.toml",
            "--methods",
            "vanilla,projection",
            "--rules",
            "matched,nomad",
            "--mismatch",
            "none,tilt",
            "--base-model",
            "rover/models/base",
            "--finetuned-model",
            "rover/models/finetuned",
            "--base-model",
            "rover/models/base",
            "--finetuned-model",
            "rover/models/finetuned",
            "--trials",
            "1",
            "--time-limit",
            "2",
            "--samples",
            "8",
            "--threads",
            "2",
            "--quiet",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("running rover-eval");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "rover-eval failed:\n{stderr}");
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    // 2 methods x 2 rules x 2 mismatches x 2 model sets.
    let jsonl = std::fs::read_to_string(out.join("trials.jsonl")).unwrap();
    assert_eq!(jsonl.lines().count(), 16, "{jsonl}");
    for label in [
        "vanilla(rule=nomad,mismatch=tilt)",
        "projection(gamma=0.5,mismatch=tilt,model=1)",
    ] {
        assert!(md.contains(label), "{label} missing:\n{md}");
    }
    // The header says what the rules and mismatches include; model sets are pooled.
    assert!(md.contains("- rule `nomad`: NoMaD's rule"), "{md}");
    assert!(
        md.contains("- mismatch `tilt`: range sensor tilted"),
        "{md}"
    );
    assert!(md.contains("### Pooled over the 2 model sets"), "{md}");
    // Pairs differ in one thing: guidance (vanilla / projection), rule, or mismatch, and
    // pool both model sets (2 pairs each).
    let paired = std::fs::read_to_string(out.join("paired.csv")).unwrap();
    let rows: Vec<&str> = paired.lines().skip(1).collect();
    // Per (rule, mismatch) 1 guidance pair = 4; per (method, mismatch) 1 rule pair = 4;
    // per (method, rule) 1 mismatch pair = 4.
    assert_eq!(rows.len(), 12, "{paired}");
    for r in &rows {
        assert_eq!(fields(r)[3], "2", "two pairs per row: {r}");
    }
}

/// The fields of a CSV line (quoted fields may hold commas).
fn fields(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    for ch in line.chars() {
        match ch {
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

#[test]
fn rover_eval_refuses_bad_rules_mismatches_and_unpaired_models() {
    for (args, want) in [
        (
            vec!["--rules", "first-sample"],
            "unknown deploy rule 'first-sample'",
        ),
        (vec!["--mismatch", "wobble"], "unknown mismatch 'wobble'"),
        (
            vec!["--base-model", "a", "--base-model", "b"],
            "--base-model is given 2 times and --finetuned-model 1 times",
        ),
        (vec!["--rules", ","], "--rules lists nothing"),
    ] {
        let o = Command::new(bin("rover-eval"))
            .current_dir(root())
            .arg("scenarios/validation/val-spot-easy.toml")
            .args(&args)
            .args(["--trials", "1", "--quiet", "--out"])
            .arg(temp_dir("eval-cli-bad"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
    }
}

#[test]
fn rover_trace_writes_every_cycle_of_the_scored_drive() {
    let out = temp_dir("trace").join("trace.csv");
    let o = Command::new(bin("rover-trace"))
        .current_dir(root())
        .args([
            "scenarios/validation/val-spot-easy.toml",
            "--method",
            "filter",
            "--trial",
            "2",
            "--samples",
            "8",
            "--time-limit",
            "3",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("running rover-trace");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "rover-trace failed:\n{stderr}");
    let csv = std::fs::read_to_string(&out).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    // 3 s at 4 Hz, every row complete.
    assert_eq!(rows.len(), 12, "{csv}");
    for r in &rows {
        assert_eq!(r.len(), header.len(), "{r:?}");
    }
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    // The filter's executed trajectories stay within the gamma in force.
    for r in &rows {
        if let Ok(x) = r[col("executed_risk")].parse::<f32>() {
            let g: f32 = r[col("gamma_in_force")].parse().unwrap();
            assert!(x <= g, "{r:?}");
        }
    }
    assert!(
        stderr.contains("filter(gamma=0.5) val-spot-easy trial 2:") && stderr.contains("12 cycles"),
        "{stderr}"
    );
    let bad = Command::new(bin("rover-trace"))
        .current_dir(root())
        .args(["scenarios/validation/val-spot-easy.toml", "--rule", "best"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown deploy rule 'best'"));
}
