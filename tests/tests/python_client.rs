//! A client in another language, written from docs/protocol.md alone, talks to the real
//! link and rover: its signed command is accepted and applied, its forged one refused by
//! the link (the hop tag does not verify) and never reaches the rover.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

use system_tests::{Mission, simple_profile};

#[test]
fn python_client_from_the_protocol_document_is_understood() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let python = format!("{root}/.venv/bin/python");
    assert!(
        std::path::Path::new(&python).exists(),
        "{python} missing: run scripts/setup"
    );
    let m = Mission::start(
        "python_client",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    let o = Command::new(&python)
        .arg(format!("{root}/tests/python/client_from_doc.py"))
        .arg(format!("tcp/127.0.0.1:{}", m.ground_port))
        .arg(&m.name)
        .arg(&m.key_paths.ground)
        .arg(m.clock.epoch_unix_ms.to_string())
        .arg(m.clock.time_scale.to_string())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "client failed: {out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(out.trim().lines().last().unwrap()).unwrap();
    let good: Vec<&str> = v["good"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["status"].as_str().unwrap())
        .collect();
    assert!(
        good.contains(&"accepted") && good.contains(&"applied"),
        "{v}"
    );
    assert_eq!(v["bad"][0]["event"], "refused", "{v}");
    assert!(
        v["bad"][0]["reason"]
            .as_str()
            .is_some_and(|r| r.contains("hop tag")),
        "{v}"
    );
    assert_eq!(v["bad_answers"], serde_json::json!([]), "{v}");
}
