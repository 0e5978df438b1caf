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
        (
            vec!["--sweep", "stuck=0"],
            "stuck must be a whole number of cycles in 1..=200",
        ),
        (vec!["--sweep", "wander=3"], "unknown parameter 'wander'"),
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

/// `rover-dagger` as a user runs it: System 1 drives a finetuning world, every frame is
/// labelled with the expert's waypoints from where the rover stands (0.3 m apart, starting
/// near the rover), drives are written whatever their outcome, and bad settings are
/// clear errors.
#[test]
fn rover_dagger_writes_learner_drives_labelled_by_the_expert() {
    let out = temp_dir("dagger-cli");
    let o = Command::new(bin("rover-dagger"))
        .current_dir(root())
        .args([
            "--scenario",
            "scenarios/finetune/ft-carter-1.toml",
            "--model",
            "rover/models/v3-base-s0",
            "--drives",
            "2",
            "--samples",
            "8",
            "--seed",
            "5",
            "--threads",
            "1",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.starts_with("2 drives: 2 written"), "{stdout}");
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["format"], "rgd-drives-v1");
    let drives = index["drives"].as_array().unwrap();
    assert_eq!(drives.len(), 2);
    for d in drives {
        assert_eq!(d["driver"], "policy", "{d}");
        assert_eq!(d["written"], true, "{d}");
        let frames = d["frames"].as_u64().unwrap() as usize;
        assert!(frames > 0, "{d}");
        let dir = out.join(d["dir"].as_str().unwrap());
        let wp: expert::npy::Array<f32> = expert::npy::read(&dir.join("waypoints.npy")).unwrap();
        assert_eq!(wp.shape, vec![frames, 8, 2]);
        let poses: expert::npy::Array<f32> = expert::npy::read(&dir.join("poses.npy")).unwrap();
        assert_eq!(poses.shape, vec![frames, 3]);
        let (mut spaced, mut steps) = (0usize, 0usize);
        for (t, label) in wp.data.chunks_exact(16).enumerate() {
            let p: Vec<[f32; 2]> = label.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
            // The first waypoint is at most the replanning distance plus one spacing away.
            let first = p[0][0].hypot(p[0][1]);
            assert!(
                first <= 0.5 + 0.3 + 1e-3,
                "frame {t}: first waypoint {first} m away"
            );
            for w in p.windows(2) {
                let step = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
                assert!(step <= 0.3 + 1e-3, "frame {t}: waypoints {step} m apart");
                // The expert's path spacing (a chord of 0.3 m of arc), or its end repeated.
                spaced += usize::from(!(1e-6..=0.25).contains(&step));
                steps += 1;
            }
        }
        assert!(
            spaced * 100 >= steps * 98,
            "{spaced} of {steps} steps at the path's spacing"
        );
    }
    // Bad settings.
    let bad = |args: &[&str], want: &str| {
        let o = Command::new(bin("rover-dagger"))
            .current_dir(root())
            .args(args)
            .arg("--out")
            .arg(out.join("bad"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    };
    let ft = "scenarios/finetune/ft-carter-1.toml";
    bad(
        &[
            "--scenario",
            ft,
            "--model",
            "rover/models/v3-base-s0",
            "--drives",
            "0",
        ],
        "--drives must be at least 1",
    );
    bad(
        &["--scenario", ft, "--model", "/nonexistent-model"],
        "model /nonexistent-model",
    );
    bad(
        &[
            "--scenario",
            "tests/fixtures/goal-flag.png",
            "--model",
            "rover/models/v3-base-s0",
        ],
        "loading tests/fixtures/goal-flag.png",
    );
}

/// A model whose distance head carries its own arrival threshold (`model.json`'s
/// `arrival_steps`: the v5 heads, which count to the goal itself) is driven with it when
/// the command line names none, as the drive's record says; model sets that carry
/// different thresholds make the run name one.
#[test]
fn rover_eval_drives_a_model_with_its_own_arrival_threshold() {
    let out = temp_dir("eval-model-arrival");
    let run = |models: &[&str], extra: &[&str]| {
        let mut c = Command::new(bin("rover-eval"));
        c.current_dir(root()).args([
            "scenarios/validation/val-spot-easy.toml",
            "--methods",
            "projection",
            "--trials",
            "1",
            "--samples",
            "8",
            "--time-limit",
            "3",
            "--threads",
            "1",
            "--quiet",
            "--draw-trials",
            "0",
        ]);
        for m in models {
            c.args([
                "--base-model",
                m,
                "--finetuned-model",
                "rover/models/v4-finetuned-dagger-s0",
            ]);
        }
        c.args(extra)
            .arg("--out")
            .arg(out.join(models.len().to_string()));
        c.output().unwrap()
    };
    let v5 = "rover/models/v5-base-s0";
    let want: f64 = serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(root() + "/" + v5 + "/model.json").unwrap(),
    )
    .unwrap()["arrival_steps"]
        .as_f64()
        .expect("the v5 head carries its threshold");
    let o = run(&[v5], &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rec: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(out.join("1").join("trials.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert_eq!(rec["arrival_steps"].as_f64(), Some(want), "{rec}");
    assert_ne!(want, 0.75);
    // v3 (the executive's default) beside v5: the run must say which threshold.
    let o = run(&["rover/models/v3-base-s0", v5], &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("different arrival thresholds") && err.contains("give --arrival-steps"),
        "{err}"
    );
    let o = run(
        &["rover/models/v3-base-s0", v5],
        &["--arrival-steps", "1.5"],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The tables of `docs/results.md` are what the scripts make of the committed records, and
/// a script given the wrong file says which file and what it lacks (no traceback).
#[test]
fn the_published_tables_are_the_scripts_output_of_the_committed_records() {
    let docs = std::fs::read_to_string(root() + "/docs/results.md").unwrap();
    let script = |args: &[&str]| {
        Command::new("python3")
            .current_dir(root())
            .args(args)
            .output()
            .unwrap()
    };
    for args in [
        vec![
            "scripts/pooled-table.py",
            "docs/results/test-v3-102/trials.csv",
        ],
        vec![
            "scripts/sweep-table.py",
            "docs/results/test-gamma/sweep-gamma.csv",
        ],
        vec![
            "scripts/sweep-table.py",
            "docs/results/test-eta-50/sweep-eta.csv",
        ],
        vec![
            "scripts/mismatch-table.py",
            "docs/results/test-mismatch/trials.csv",
        ],
        vec![
            "scripts/mismatch-table.py",
            "docs/results/test-mismatch-pooled/trials.csv",
        ],
        vec![
            "scripts/machine-table.py",
            "docs/results/test-v3-102/trials.csv",
            "docs/results/repro-avx2/trials.csv",
        ],
        vec![
            "scripts/pooled-table.py",
            "docs/results/test-ablations-pooled/nomad/trials.csv",
            "--rule",
            "nomad",
        ],
        vec![
            "scripts/paired-table.py",
            "docs/results/test-ablations-pooled/nomad/paired.csv",
            "vanilla:vanilla",
            "finetuned:finetuned",
            "classifier:classifier",
            "filter:filter",
            "projection:projection",
        ],
        vec![
            "scripts/pooled-table.py",
            "docs/results/test-ablations-pooled/projection-rules/trials.csv",
            "--rule",
            "no-pass",
            "--per-set",
        ],
        vec![
            "scripts/paired-table.py",
            "docs/results/test-ablations-pooled/projection-rules/paired.csv",
        ],
        // The v5 heads at their threshold against the v3 heads, on the validation worlds.
        vec![
            "tools/compare_models.py",
            "docs/results/val-v5/v5-s0-arr-3.5.jsonl.gz,docs/results/val-v5/v5-s1-arr-3.5.jsonl.gz,docs/results/val-v5/v5-s2-arr-3.5.jsonl.gz",
            "docs/results/val-v5/v3-s0-arr-0.75.jsonl.gz",
            "docs/results/val-v5/v3-s1-arr-0.75.jsonl.gz",
            "docs/results/val-v5/v3-s2-arr-0.75.jsonl.gz",
        ],
        // ... and on the test worlds, against the published v3 drives.
        vec![
            "tools/compare_models.py",
            "docs/results/test-v5/trials.jsonl.gz",
            "docs/results/test-final/trials.jsonl.gz",
            "docs/results/test-ablations/trials.jsonl.gz",
            "docs/results/test-ablations-pooled/trials.jsonl.gz",
        ],
    ] {
        let o = script(&args);
        assert!(
            o.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let out = String::from_utf8_lossy(&o.stdout);
        let rows: Vec<&str> = out
            .lines()
            .filter(|l| {
                l.starts_with("| ")
                    && !l.starts_with("| method")
                    && !l.starts_with("| world")
                    && !l.contains("|---")
            })
            .collect();
        let least = if args[0] == "tools/compare_models.py" {
            4
        } else {
            5
        };
        assert!(rows.len() >= least, "{args:?}: {out}");
        for r in rows {
            assert!(
                docs.contains(r),
                "{args:?}: row not in docs/results.md: {r}"
            );
        }
    }
    for (args, want) in [
        (
            vec![
                "scripts/pooled-table.py",
                "docs/results/test-v3-102/cells.csv",
            ],
            "docs/results/test-v3-102/cells.csv: not the CSV this script reads (no column model",
        ),
        (
            vec![
                "scripts/sweep-table.py",
                "docs/results/no-such-run/sweep-gamma.csv",
            ],
            "docs/results/no-such-run/sweep-gamma.csv: cannot be read",
        ),
    ] {
        let o = script(&args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        assert!(!stderr.contains("Traceback"), "{args:?}: {stderr}");
    }
}

/// A record without its wall-clock fields (the times of the planner, the simulator and the
/// cycles), as `scripts/same-records.py` compares them.
fn decisions(line: &str) -> (String, serde_json::Value) {
    let mut v: serde_json::Value = serde_json::from_str(line).unwrap();
    let m = v.as_object_mut().unwrap();
    m.retain(|k, _| !matches!(k.as_str(), "planner_s" | "sim_s" | "wall_s") && !k.ends_with("_ms"));
    let key = format!("{} {} {}", m["arm"], m["scenario"], m["trial"]);
    (key, v)
}

/// An evaluation worker keeps its loaded model from one drive to the next (issue 15:
/// loading one cost about two seconds of mission time per drive). A drive with a kept
/// model must be the drive a freshly loaded model makes.
#[test]
fn a_model_kept_between_drives_drives_as_a_freshly_loaded_one() {
    let eval = |first: u32, trials: u32, out: &std::path::Path| {
        let args = format!(
            "scenarios/validation/val-spot-easy.toml --methods vanilla,projection \
             --first-trial {first} --trials {trials} --time-limit 4 --samples 8 --threads 1 \
             --quiet --out"
        );
        let o = Command::new(bin("rover-eval"))
            .current_dir(root())
            .args(args.split_whitespace())
            .arg(out)
            .output()
            .expect("running rover-eval");
        assert!(
            o.status.success(),
            "rover-eval failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        let jsonl = std::fs::read_to_string(out.join("trials.jsonl")).unwrap();
        jsonl.lines().map(decisions).collect::<Vec<_>>()
    };
    // One worker drives trials 0-2 with each arm's model, kept after its first drive.
    let kept = eval(0, 3, &temp_dir("eval-kept"));
    assert_eq!(kept.len(), 6);
    // Each trial alone: every drive with a model loaded for it.
    let mut fresh = std::collections::BTreeMap::new();
    for t in 0..3 {
        fresh.extend(eval(t, 1, &temp_dir(&format!("eval-fresh-{t}"))));
    }
    assert_eq!(fresh.len(), 6);
    for (key, rec) in &kept {
        assert_eq!(
            Some(rec),
            fresh.get(key),
            "{key}: kept model drove differently"
        );
    }
    // The drives are not all alike (the check compares something).
    let poses: std::collections::BTreeSet<String> =
        kept.iter().map(|(_, r)| r["poses"].to_string()).collect();
    assert!(poses.len() >= 3, "{poses:?}");
}
