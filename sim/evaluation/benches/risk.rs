//! System 2 benchmarks (divan): `cargo bench -p rover --bench risk`.
//!
//! - `risk_map_update`: cost + CVaR + footprint dilation of a 10 m x 10 m map at 0.1 m
//!   (100 x 100 cells), about 85 % known (target: under 3 ms on one core);
//! - `c_risk_50x8`: exact `c_risk` of 50 trajectories of 8 waypoints;
//! - `c_risk_smooth_50x8`: smooth `c_risk` with its gradient for the same 50;
//! - `first_unsafe_50x8`: the safety filter's truncation index for the same 50;
//! - `range_scan_and_fuse`: one default range-sensor scan (ray marching through an
//!   analytic height field) fused into the elevation map;
//! - `range_scan_mars_sim`: the same through the `mars-sim` scenario's terrain, facing
//!   its ditch from (17.5, 5): exact crossings with the bilinear grid;
//! - `range_scan_mars_sim_marched`: the same terrain seen only through
//!   `HeightField::height`, so the sensor marches and bisects as for any field;
//! - `range_scan_attitude_mars_sim`: the same scan with a body attitude (the mismatch
//!   arm's tilted sensor: one walk per ray instead of one per azimuth);
//! - `perceive_and_update_mars_sim`: one full perception + System 2 cycle there
//!   (`RangeSensor::perceive` and `RiskMap::update`).
//!
//! The scene is synthetic and deterministic (seeded), so the figures are comparable
//! across runs; docs/risk.md records them.

#![allow(clippy::unwrap_used)] // benchmark setup on constants

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use risk::constraint::RiskConstraint;
use risk::elevation_map::{CellBelief, ElevationMap, ElevationMapConfig};
use risk::{RiskMap, RiskParams, TrajectoryRisk};
use sim::HeightField;
use sim::World;
use sim::range::{RangeSensor, RangeSensorConfig};
use vehicle::frame::Pose2;

fn main() {
    divan::main();
}

/// Rolling ground with rocks and a crater.
struct Scene;

impl HeightField for Scene {
    fn height(&self, x: f64, y: f64) -> Option<f64> {
        let mut z = 0.15 * (0.6 * x).sin() * (0.4 * y).cos() + 0.05 * (2.1 * x + 1.3 * y).sin();
        for (cx, cy, r, h) in [
            (2.0, 0.5, 0.3, 0.35),
            (3.5, -1.2, 0.4, 0.5),
            (-2.0, 2.0, 0.25, 0.2),
        ] {
            let d = (x - cx).hypot(y - cy);
            if d < r {
                z += h * (1.0 - (d / r).powi(2));
            }
        }
        let d = (x - 1.0).hypot(y + 3.0);
        if d < 1.0 {
            z -= 0.6 * (1.0 - d * d);
        }
        Some(z)
    }
}

/// A 100 x 100 map of the scene, 15 % of cells unknown, variance 1e-4..1e-3 m^2.
fn scene_map() -> ElevationMap {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut m = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
    for iy in 0..m.cells() {
        for ix in 0..m.cells() {
            let c = m.cell_center(ix, iy);
            let known = rng.random_range(0.0..1.0) > 0.15;
            let z = Scene.height(c[0], c[1]).unwrap_or(0.0);
            let b = known.then(|| CellBelief {
                mean: z as f32,
                variance: rng.random_range(1e-4..1e-3),
            });
            m.set_cell(ix, iy, b);
        }
    }
    m
}

/// 50 trajectories of 8 waypoints fanning out ahead (0.3 m steps, random curvature).
fn trajectories() -> Vec<Vec<[f32; 2]>> {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    (0..50)
        .map(|_| {
            let turn: f32 = rng.random_range(-0.25..0.25);
            let mut h = 0.0f32;
            let mut p = [0.0f32, 0.0];
            (0..8)
                .map(|_| {
                    h += turn;
                    p = [p[0] + 0.3 * h.cos(), p[1] + 0.3 * h.sin()];
                    p
                })
                .collect()
        })
        .collect()
}

#[divan::bench]
fn risk_map_update(bencher: divan::Bencher) {
    let map = scene_map();
    let mut risk = RiskMap::from_elevation(&map, RiskParams::default()).unwrap();
    bencher.bench_local(|| risk.update(divan::black_box(&map)));
}

#[divan::bench]
fn c_risk_50x8(bencher: divan::Bencher) {
    let map = scene_map();
    let risk = RiskMap::from_elevation(&map, RiskParams::default()).unwrap();
    let t = TrajectoryRisk::new(&risk, Pose2::new(0.1, -0.2, 0.3), 0.5);
    let us = trajectories();
    bencher.bench_local(|| {
        let mut s = 0.0f32;
        for u in &us {
            s += t.c_risk(divan::black_box(u)).min(1e6);
        }
        s
    });
}

#[divan::bench]
fn c_risk_smooth_50x8(bencher: divan::Bencher) {
    let map = scene_map();
    let risk = RiskMap::from_elevation(&map, RiskParams::default()).unwrap();
    let t = TrajectoryRisk::new(&risk, Pose2::new(0.1, -0.2, 0.3), 0.5);
    let us = trajectories();
    let mut grad = vec![[0.0f32; 2]; 8];
    bencher.bench_local(|| {
        let mut s = 0.0f32;
        for u in &us {
            s += t.c_risk_smooth(divan::black_box(u), &mut grad);
        }
        s
    });
}

#[divan::bench]
fn first_unsafe_50x8(bencher: divan::Bencher) {
    let map = scene_map();
    let risk = RiskMap::from_elevation(&map, RiskParams::default()).unwrap();
    let t = TrajectoryRisk::new(&risk, Pose2::new(0.1, -0.2, 0.3), 0.5);
    let us = trajectories();
    bencher.bench_local(|| {
        us.iter()
            .map(|u| t.first_unsafe(divan::black_box(u)).unwrap_or(8))
            .sum::<usize>()
    });
}

#[divan::bench(sample_count = 20)]
fn range_scan_and_fuse(bencher: divan::Bencher) {
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    bencher.bench_local(|| {
        let scan = sensor.scan(&Scene, Pose2::default(), &mut rng).unwrap();
        scan.fuse_into(&mut map)
    });
}

fn mars_sim() -> World {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/mars-sim.toml");
    World::load(std::path::Path::new(path)).unwrap()
}

#[divan::bench(sample_count = 20)]
fn range_scan_mars_sim(bencher: divan::Bencher) {
    let world = mars_sim();
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let pose = Pose2::new(17.5, 5.0, 0.0);
    bencher.bench_local(|| {
        sensor
            .scan(&world.terrain, pose, &mut rng)
            .unwrap()
            .points
            .len()
    });
}

/// The terrain without its grid: only `height`, as an analytic field would be.
struct HeightOnly<'a>(&'a sim::Terrain);

impl HeightField for HeightOnly<'_> {
    fn height(&self, x: f64, y: f64) -> Option<f64> {
        self.0.height_at(x, y)
    }
}

#[divan::bench(sample_count = 20)]
fn range_scan_mars_sim_marched(bencher: divan::Bencher) {
    let world = mars_sim();
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let pose = Pose2::new(17.5, 5.0, 0.0);
    let field = HeightOnly(&world.terrain);
    bencher.bench_local(|| sensor.scan(&field, pose, &mut rng).unwrap().points.len());
}

#[divan::bench(sample_count = 20)]
fn range_scan_attitude_mars_sim(bencher: divan::Bencher) {
    let world = mars_sim();
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let ground = world.terrain.height_at(17.5, 5.0).unwrap();
    let origin = [17.5, 5.0, ground + 0.8];
    bencher.bench_local(|| {
        sensor
            .scan_attitude(&world.terrain, origin, [0.0, 0.05, -0.03], &mut rng)
            .unwrap()
            .points
            .len()
    });
}

#[divan::bench(sample_count = 20)]
fn perceive_and_update_mars_sim(bencher: divan::Bencher) {
    let world = mars_sim();
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pose = Pose2::new(17.5, 5.0, 0.0);
    let mut map = ElevationMap::new(ElevationMapConfig::default(), pose.x, pose.y).unwrap();
    let mut risk = RiskMap::new(RiskParams::default()).unwrap();
    bencher.bench_local(|| {
        sim::vehicle::perceive(
            &sensor,
            &world.terrain,
            pose,
            &mut rng,
            &mut map,
            0.25,
            0.0,
            0.43,
        )
        .unwrap();
        risk.update(&map);
        risk.unknown_cvar()
    });
}
