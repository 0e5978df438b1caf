//! The rover can be configured with a Zenoh configuration file instead of endpoints on
//! the command line (distributed use), and a bad file is a clear error.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::Duration;

use shared::protocol::{Command as Cmd, ModeCommand};
use system_tests::{Mission, bin, simple_profile, temp_dir, wait_for};

#[test]
fn rover_runs_from_a_zenoh_config_file() {
    let mut m = Mission::start(
        "zenoh_config",
        &simple_profile((-1e6, 1e9), (-1e6, 1e9), 0.5, 0.0, 0.0),
        10.0,
    );
    // Restart the rover with a JSON5 configuration file naming the link's rover side.
    m.kill_rover();
    let cfg = m.dir.join("rover-zenoh.json5");
    std::fs::write(
        &cfg,
        format!(
            "{{ mode: \"peer\", scouting: {{ multicast: {{ enabled: false }} }}, connect: {{ endpoints: [\"tcp/127.0.0.1:{}\"] }} }}",
            m.rover_port
        ),
    )
    .unwrap();
    m.rover_zenoh_config = Some(cfg);
    m.start_rover();
    let mut st = m.station();
    let i = st.send_command(
        Cmd::Mode {
            mode: ModeCommand::Start,
        },
        3600.0,
    );
    assert!(
        wait_for(&mut st, Duration::from_secs(15), |s| s.commands[i]
            .applied
            .is_some()),
        "see {}",
        m.dir.display()
    );
}

#[test]
fn bad_zenoh_config_file_is_a_clear_error() {
    let dir = temp_dir("bad_zenoh_config");
    let key = shared::protocol::MissionKeys::generate()
        .write(&dir)
        .unwrap()
        .rover;
    let cfg = dir.join("z.json5");
    std::fs::write(&cfg, "{ this is not json5").unwrap();
    let o = Command::new(bin("rover"))
        .args(["--zenoh-config"])
        .arg(&cfg)
        .arg("--key-file")
        .arg(&key)
        .arg("--state-dir")
        .arg(dir.join("s"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("zenoh configuration") && err.contains("z.json5"),
        "{err}"
    );
}
