//! One frame of the operator console with an hour of 4 Hz telemetry loaded (14 400
//! messages), the mars-sim terrain, a 100 x 100 risk map, 50 sampled trajectories and 40
//! commands in the queue: the UI build (`Context::run_ui`, headless) and the UI build plus
//! tessellation (what the CPU does per frame before the GPU draws). 30 fps needs < 33 ms.
//!
//! `cargo bench -p ground --bench console_frame`

#![allow(clippy::unwrap_used, clippy::expect_used)]

use ground::console::state::{ConsoleState, RiskGrid};
use ground::console::{Backend, ConsoleApp};
use ground::station::CommandRecord;
use shared::protocol::{
    Command, ComputeTimes, ContactWindowInfo, DirectionStatus, Health, LinkCounters, LinkStatus,
    Pose, QueueDepth, RiskMapImage, RiskSettings, RiskSummary, RoverMode, Telemetry,
};

fn main() {
    divan::main();
}

struct Still(f64);

impl Backend for Still {
    fn describe(&self) -> String {
        "bench".into()
    }
    fn now(&self) -> f64 {
        self.0
    }
    fn poll(&mut self, st: &mut ConsoleState) {
        st.now = self.0;
    }
    fn send(&mut self, _c: Command) -> Result<usize, String> {
        Err("bench".into())
    }
}

fn telemetry(i: u64) -> Telemetry {
    let t = i as f64 * 0.25;
    let (x, y) = (4.0 + 30.0 * (t / 3600.0), 15.0 + 6.0 * (t / 300.0).sin());
    Telemetry {
        cycle: i,
        mode: RoverMode::Driving,
        pose: Pose {
            x,
            y,
            yaw: 0.3,
            ..Default::default()
        },
        velocity: [0.2 + 0.05 * (t / 10.0).sin() as f32, 0.0],
        executed: (0..8)
            .map(|k| [x as f32 + 0.25 * k as f32, y as f32])
            .collect(),
        samples: (0..50)
            .map(|n| {
                (0..8)
                    .map(|k| {
                        [
                            x as f32 + 0.25 * k as f32,
                            y as f32 + 0.02 * (n as f32 - 25.0) * k as f32,
                        ]
                    })
                    .collect()
            })
            .collect(),
        guidance: None,
        risk: Some(RiskSummary {
            max_cvar: 1.2,
            safe_fraction: 0.7,
            ..Default::default()
        }),
        compute: ComputeTimes {
            total_ms: 60.0 + 10.0 * (t / 7.0).cos() as f32,
            ..Default::default()
        },
        health: Health::default(),
        goal: None,
        settings: RiskSettings::default(),
        gamma_in_force: 0.5,
        executed_risk: Some(0.3 + 0.1 * (t / 30.0).sin() as f32),
        escape: false,
        keep_out: Vec::new(),
    }
}

fn dir(name: &str) -> DirectionStatus {
    DirectionStatus {
        direction: name.into(),
        in_contact: true,
        light_time_s: 480.0,
        rate_bps: 2000.0,
        next_contact: Some([3000.0, 4200.0]),
        contacts: (0..40)
            .map(|k| ContactWindowInfo {
                start: k as f64 * 7200.0,
                end: k as f64 * 7200.0 + 1200.0,
                rate_bps: 2000.0,
                light_time_s: 480.0,
            })
            .collect(),
        queue: [QueueDepth::default(); 4],
        awaiting_ack: 1,
        counters: LinkCounters::default(),
        dropped: Vec::new(),
    }
}

fn loaded_app() -> ConsoleApp {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let scenario = std::path::PathBuf::from(format!("{root}/scenarios/mars-sim.toml"));
    let mut st = ground::console::initial_state(Some(&scenario), &[]).unwrap();
    for i in 0..14_400u64 {
        let tel = telemetry(i);
        let t = i as f64 * 0.25;
        if i + 1 == 14_400 {
            st.ingest_telemetry(t, t + 480.0, &tel);
        } else {
            st.telemetry
                .push(ground::console::state::TelemetrySample::of(
                    t,
                    t + 480.0,
                    &tel,
                ));
        }
    }
    let m = RiskMapImage {
        cycle: 14_399,
        origin: [30.0, 10.0],
        resolution: 0.1,
        width: 100,
        height: 100,
        alpha: 0.9,
        cvar_q: (0..10_000).map(|k| ((k * 37) % 256) as u8).collect(),
        cvar_max: 1.5,
        dilated_deflate: Vec::new(),
    };
    st.risk = Some(RiskGrid::from_image(3599.0, 4079.0, &m).unwrap());
    st.set_link(
        4079.0,
        LinkStatus {
            uplink: dir("uplink"),
            downlink: dir("downlink"),
            started_at: 0.0,
        },
    );
    st.commands = (0..40)
        .map(|i| CommandRecord {
            index: i,
            description: format!("goal 'g{i}'"),
            sent: i as f64 * 60.0,
            custody: Some(i as f64 * 60.0 + 1.0),
            received: Some(i as f64 * 60.0 + 481.0),
            status: Some("accepted".into()),
            applied: Some(i as f64 * 60.0 + 482.0),
            ..Default::default()
        })
        .collect();
    for i in 0..2000 {
        st.note(format!("event {i}"));
    }
    st.form.gamma = "0.7".into();
    ConsoleApp::new(st, Box::new(Still(4080.0)))
}

fn input() -> egui::RawInput {
    egui::RawInput {
        screen_rect: Some(egui::Rect::from_min_size(
            egui::Pos2::ZERO,
            egui::vec2(1600.0, 1000.0),
        )),
        ..Default::default()
    }
}

#[divan::bench(sample_count = 60)]
fn ui_build_hour_of_telemetry(b: divan::Bencher) {
    let ctx = egui::Context::default();
    let mut app = loaded_app();
    // Warm up: textures, fonts, layout caches.
    for _ in 0..3 {
        let _ = ctx.run_ui(input(), |ui| app.frame(ui));
    }
    b.bench_local(|| {
        let out = ctx.run_ui(input(), |ui| app.frame(ui));
        divan::black_box(out.shapes.len())
    });
}

#[divan::bench(sample_count = 60)]
fn ui_build_and_tessellate_hour_of_telemetry(b: divan::Bencher) {
    let ctx = egui::Context::default();
    let mut app = loaded_app();
    for _ in 0..3 {
        let _ = ctx.run_ui(input(), |ui| app.frame(ui));
    }
    b.bench_local(|| {
        let out = ctx.run_ui(input(), |ui| app.frame(ui));
        let prims = ctx.tessellate(out.shapes, out.pixels_per_point);
        divan::black_box(prims.len())
    });
}
