//! Camera render benchmark (and one simulation cycle): one 96 x 96 (and 64 x 64, 160 x 120) frame of a 40 m x 30 m
//! test-like world (fBm terrain, a crater, a ditch, a rock field, a goal flag), one core.
//!
//! Run: `cargo bench -p rover --bench camera`.

use std::hint::black_box;

use shared::scenario::world::{HazardSpec, RoverSpec, TerrainSpec};
use sim::World;
use sim::camera::{Camera, CameraConfig, Image};
use vehicle::frame::Pose2;

fn main() {
    divan::main();
}

fn world() -> World {
    #[derive(serde::Deserialize)]
    struct Sections {
        terrain: TerrainSpec,
        hazards: Vec<HazardSpec>,
        rover: RoverSpec,
    }
    let text = r#"
[terrain]
size_m = [40.0, 30.0]
seed = 11
[[hazards]]
kind = "crater"
at = [20.0, 15.0]
radius_m = 2.5
depth_m = 0.8
[[hazards]]
kind = "ditch"
from = [26.0, 5.0]
to = [27.0, 25.0]
width_m = 1.2
depth_m = 0.6
[[hazards]]
kind = "rock-field"
region = [8.0, 5.0, 18.0, 25.0]
count = 40
radius_m = [0.15, 0.5]
height_m = [0.1, 0.5]
seed = 4
[rover]
model = "carter"
start = [3.0, 15.0, 0.0]
"#;
    let s: Sections = match toml::from_str(text) {
        Ok(s) => s,
        Err(e) => panic!("bench world: {e}"),
    };
    match World::build(&s.terrain, &s.hazards, &s.rover, None) {
        Ok(w) => w,
        Err(e) => panic!("bench world: {e}"),
    }
}

#[divan::bench(args = [(64, 64), (96, 96), (160, 120)])]
fn render(bencher: divan::Bencher, size: (u32, u32)) {
    let w = world();
    let cam = Camera::new(CameraConfig {
        width: size.0,
        height: size.1,
        ..CameraConfig::default()
    });
    let state = match w.settle(Pose2::new(3.0, 15.0, 0.1)) {
        Some(s) => s,
        None => panic!("start off the terrain"),
    };
    let pose = w.camera_pose(&state);
    let flags = [w.goal_flag([35.0, 15.0])];
    let mut img = Image::new(size.0, size.1);
    let mut depth = Vec::new();
    bencher.bench_local(|| {
        cam.render_into(
            black_box(&w.terrain),
            &flags,
            black_box(&pose),
            &mut img,
            &mut depth,
        );
        black_box(&img);
    });
}

/// Render including allocation of the image and depth buffer (what `Sim::camera_image`
/// does).
#[divan::bench]
fn render_alloc_96(bencher: divan::Bencher) {
    let w = world();
    let state = match w.settle(Pose2::new(3.0, 15.0, 0.1)) {
        Some(s) => s,
        None => panic!("start off the terrain"),
    };
    bencher.bench_local(|| black_box(w.render(black_box(&state), &[])));
}

/// One 0.25 s planning cycle of the simulation (25 kinematic substeps with the safety
/// check and clearance, 3 controller ticks), for comparison with the render cost.
#[divan::bench]
fn sim_step_cycle(bencher: divan::Bencher) {
    let w = std::sync::Arc::new(world());
    let wps: Vec<[f32; 2]> = (1..=8).map(|i| [i as f32 * 0.3, 0.02 * i as f32]).collect();
    bencher
        .with_inputs(|| {
            match sim::Sim::new(std::sync::Arc::clone(&w), Pose2::new(3.0, 15.0, 0.0)) {
                Ok(s) => s,
                Err(e) => panic!("bench sim: {e}"),
            }
        })
        .bench_local_values(|mut sim| black_box(sim.step(&wps, 0.25)));
}
