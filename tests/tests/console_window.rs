//! The operator console in a real window: an X server (Xvfb), the glow (OpenGL, Mesa)
//! backend, a screenshot taken by the console itself (`ViewportCommand::Screenshot`) and
//! checked against what an operator would see: the window has the size asked for, it is
//! not blank, the map shows the scenario's terrain colours, and panels are drawn around it.
//! Xvfb and Mesa come from `scripts/setup`.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use system_tests::{bin, temp_dir};

const W: u32 = 1280;
const H: u32 = 800;

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// Runs `ground ARGS --screenshot OUT` under xvfb-run; returns the screenshot (RGBA).
fn screenshot(args: &[&str], out: &Path) -> (u32, u32, Vec<u8>) {
    let xvfb = which("xvfb-run").expect("xvfb-run is missing: run scripts/setup");
    let mut child = Command::new(xvfb)
        .args(["-a", "-s", "-screen 0 1600x1000x24"])
        .arg(bin("ground"))
        .args(args)
        .arg("--size")
        .arg(format!("{W}x{H}"))
        .arg("--screenshot")
        .arg(out)
        .arg("--screenshot-after-s")
        .arg("1.5")
        // Software OpenGL in the virtual X server.
        .env("LIBGL_ALWAYS_SOFTWARE", "1")
        .env("RUST_LOG", "warn")
        .current_dir(root())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let o = child.wait_with_output().unwrap();
            panic!(
                "the console did not take its screenshot and exit within 90 s:\n{}\n{}",
                String::from_utf8_lossy(&o.stdout),
                String::from_utf8_lossy(&o.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let o = child.wait_with_output().unwrap();
    assert!(
        status.success(),
        "ground {args:?} failed ({status}):\n{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(out).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size().unwrap()];
    let info = r.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgba);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn which(name: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join(name))
            .find(|f| f.exists())
    })
}

fn px(img: &[u8], w: u32, x: u32, y: u32) -> [u8; 3] {
    let k = ((y * w + x) * 4) as usize;
    [img[k], img[k + 1], img[k + 2]]
}

/// Mean terrain colour of mars-sim and how many screenshot pixels of a region are close
/// to some terrain colour.
fn terrain_palette() -> Vec<[u8; 3]> {
    let sc = shared::scenario::Scenario::load(&root().join("scenarios/mars-sim.toml")).unwrap();
    let w = sim::World::from_scenario(&sc.scenario).unwrap();
    // A coarse palette: every 97th cell.
    w.terrain.colors().iter().step_by(97).copied().collect()
}

fn near(a: [u8; 3], b: [u8; 3], tol: i32) -> bool {
    (0..3).all(|i| (a[i] as i32 - b[i] as i32).abs() <= tol)
}

#[test]
fn console_window_shows_the_terrain_and_its_panels() {
    let dir = temp_dir("console-window");
    let out = dir.join("console.png");
    let (w, h, img) = screenshot(
        &[
            "gui",
            "--offline",
            "--scenario",
            "scenarios/mars-sim.toml",
            "--goals",
            "tests/fixtures",
        ],
        &out,
    );
    // The window has the size asked for (pixels per point 1 in Xvfb).
    assert_eq!((w, h), (W, H), "screenshot size");
    // Not blank: many distinct colours.
    let mut colours = std::collections::HashSet::new();
    for y in (0..h).step_by(3) {
        for x in (0..w).step_by(3) {
            colours.insert(px(&img, w, x, y));
        }
    }
    assert!(
        colours.len() > 500,
        "only {} distinct colours",
        colours.len()
    );
    // The map (central panel) shows the terrain: most pixels of a box in the middle of the
    // window are close to a terrain colour of the scenario.
    let palette = terrain_palette();
    let (cx, cy) = (w / 2, h * 2 / 5);
    let mut close = 0;
    let mut total = 0;
    for y in (cy - 60..cy + 60).step_by(4) {
        for x in (cx - 80..cx + 80).step_by(4) {
            total += 1;
            let p = px(&img, w, x, y);
            if palette.iter().any(|&c| near(p, c, 12)) {
                close += 1;
            }
        }
    }
    assert!(
        close * 10 >= total * 7,
        "map area: only {close}/{total} pixels look like the terrain ({})",
        out.display()
    );
    // Panels around the map are drawn in the UI's own neutral greys, not terrain: the
    // risk settings in the left panel (below the goal thumbnails) and the command queue.
    let grey_share = |x0: u32, x1: u32, y0: u32, y1: u32| {
        let (mut grey, mut n) = (0, 0);
        for y in (y0..y1).step_by(5) {
            for x in (x0..x1).step_by(5) {
                let p = px(&img, w, x, y);
                let spread = p.iter().max().unwrap() - p.iter().min().unwrap();
                n += 1;
                if spread <= 6 {
                    grey += 1;
                }
            }
        }
        grey as f64 / n as f64
    };
    let left = grey_share(5, 250, 260, 560);
    assert!(left > 0.9, "left panel: only {left:.2} of it is UI grey");
    let bottom = grey_share(360, 900, h - 120, h - 5);
    assert!(
        bottom > 0.9,
        "queue panel: only {bottom:.2} of it is UI grey"
    );
    let map = grey_share(cx - 80, cx + 80, cy - 60, cy + 60);
    assert!(map < 0.1, "map: {map:.2} of it is grey, not terrain");
    // Keep it for people to look at.
    eprintln!("screenshot: {}", out.display());
}

#[test]
fn replay_of_a_rehearsal_recording_opens_in_a_window() {
    let dir = temp_dir("console-replay");
    let run = dir.join("run");
    let o = Command::new(bin("ground"))
        .args(["rehearse", "tests/fixtures/quick-rehearsal.toml", "--out"])
        .arg(&run)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "rehearsal failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let out = dir.join("replay.png");
    let mcap = run.join("recording.mcap");
    let (w, h, img) = screenshot(&["replay", mcap.to_str().unwrap()], &out);
    assert_eq!((w, h), (W, H));
    let mut colours = std::collections::HashSet::new();
    for y in (0..h).step_by(3) {
        for x in (0..w).step_by(3) {
            colours.insert(px(&img, w, x, y));
        }
    }
    assert!(
        colours.len() > 50,
        "only {} distinct colours",
        colours.len()
    );
    // A damaged recording is refused with a clear message, not a crash.
    let bad = dir.join("bad.mcap");
    std::fs::write(&bad, b"not an mcap file at all").unwrap();
    let o = Command::new(bin("ground"))
        .args(["replay"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("is not an MCAP file"), "{err}");
}

#[test]
fn rehearse_gui_opens_the_console_on_the_live_rehearsal() {
    let dir = temp_dir("console-live");
    let run = dir.join("run");
    let out = dir.join("live.png");
    let (w, h, _) = screenshot(
        &[
            "rehearse",
            "tests/fixtures/quick-rehearsal.toml",
            "--gui",
            "--out",
            run.to_str().unwrap(),
        ],
        &out,
    );
    assert_eq!((w, h), (W, H));
    // Closing the console ends the rehearsal: link and rover stopped, report and
    // recordings written, with the console (not the script) as the operator.
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("report.json")).unwrap()).unwrap();
    let why = report["ended_because"].as_str().unwrap_or_default();
    assert!(why.contains("operator closed the console"), "{why}");
    assert_eq!(
        report["summary"]["sent"], 0,
        "the script must not run under --gui"
    );
    assert!(run.join("recording.mcap").is_file() && run.join("recording.rrd").is_file());
}
