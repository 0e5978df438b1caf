//! System 2 on sensed worlds: the simulated range sensor's scans, fused by the
//! autonomy's fusion, give the risk the rover plans with (moved here from the risk crate,
//! which knows no simulator).
#![allow(clippy::unwrap_used)]

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use risk::constraint::RiskConstraint;
use risk::elevation_map::{ElevationMap, ElevationMapConfig};
use risk::{CostModel, RiskMap, RiskParams, RoverCapability, TrajectoryRisk};
use sim::range::{RangeSensor, RangeSensorConfig};
use sim::vehicle::perceive;
use sim::{BodyProfile, HeightField, capability_of};
use vehicle::Pose2;

use risk::testing::{map_from, straight};

fn risk(m: &ElevationMap) -> RiskMap {
    RiskMap::from_elevation(m, RiskParams::default()).unwrap()
}

#[test]
fn perceive_follows_the_rover_and_knows_the_ground_under_it() {
    let sensor = RangeSensor::new(RangeSensorConfig {
        azimuth_rays: 240,
        ring_spacing: 0.1,
        ..Default::default()
    })
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
    perceive(
        &sensor,
        &Flat,
        Pose2::default(),
        &mut rng,
        &mut map,
        0.25,
        0.0,
        0.45,
    )
    .unwrap();
    assert!(map.at(0.0, 0.0).is_some());
    let before = map.known_count();
    // Drive 2 m east: the map recentres, keeps the overlap and sees new ground.
    perceive(
        &sensor,
        &Flat,
        Pose2::new(2.0, 0.0, 0.0),
        &mut rng,
        &mut map,
        0.25,
        2.0,
        0.45,
    )
    .unwrap();
    assert_eq!(map.cell_of(2.01, 0.01), Some((50, 50)));
    assert!(map.at(2.0, 0.0).is_some());
    assert!(map.at(6.5, 0.0).is_some());
    assert!(map.known_count() >= before / 2);
}

struct Flat;
impl HeightField for Flat {
    fn height(&self, _: f64, _: f64) -> Option<f64> {
        Some(0.0)
    }
}

struct WallWorld;
impl HeightField for WallWorld {
    fn height(&self, x: f64, y: f64) -> Option<f64> {
        Some(if (2.0..=2.2).contains(&x) && y.abs() < 1.5 {
            1.5
        } else {
            0.0
        })
    }
}

#[test]
fn sensed_world_flat_path_is_safe_and_wall_and_shadow_are_not() {
    let sensor = RangeSensor::new(RangeSensorConfig {
        azimuth_rays: 240,
        ring_spacing: 0.1,
        ..Default::default()
    })
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
    for _ in 0..3 {
        sensor
            .scan(&WallWorld, Pose2::default(), &mut rng)
            .unwrap()
            .fuse_into(&mut map);
    }
    map.fuse_footprint(0.0, 0.0, 0.5, 0.0, 1e-4);
    let r = risk(&map);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.7);
    assert!(t.start_is_safe());
    // Sideways (y), along open flat ground seen at short range.
    let side: Vec<[f32; 2]> = (1..=8).map(|k| [0.0, 0.15 * k as f32]).collect();
    let c = t.c_risk(&side);
    assert!(c <= 0.0, "flat sensed path c_risk {c}");
    // Into the wall.
    assert!(t.c_risk(&straight(2.4)) > 0.0);
    // The shadow behind the wall is unknown.
    let cv = r.cvar_at(3.5, 0.0);
    assert!(cv >= r.unknown_cvar() - 1e-6, "shadow cvar {cv}");
}

#[test]
fn capability_follows_the_body_profiles() {
    let c = capability_of(&BodyProfile::carter());
    let w = RoverCapability::wheeled();
    assert!((c.footprint_radius - w.footprint_radius).abs() < 1e-12);
    assert_eq!((c.step_height, c.max_slope), (w.step_height, w.max_slope));
    let s = capability_of(&BodyProfile::spot());
    let l = RoverCapability::legged();
    assert!((s.footprint_radius - l.footprint_radius).abs() < 1e-12);
    assert_eq!((s.step_height, s.max_slope), (l.step_height, l.max_slope));
    // The legged rover takes a 0.15 m step the wheeled one cannot.
    let m = map_from(|x, _| Some(if x > 1.5 { 0.15 } else { 0.0 }));
    let legged = RiskParams {
        cost: CostModel {
            capability: s,
            ..Default::default()
        },
        ..Default::default()
    };
    let rl = RiskMap::from_elevation(&m, legged).unwrap();
    let rw = risk(&m);
    let u = straight(2.4);
    let cw = TrajectoryRisk::new(&rw, Pose2::default(), 0.8).c_risk(&u);
    let cl = TrajectoryRisk::new(&rl, Pose2::default(), 0.8).c_risk(&u);
    assert!(cw > 0.0 && cl <= 0.0, "wheeled {cw} legged {cl}");
}

/// Digest of `risk_maps_are_deterministic`'s maps (x86_64 Linux, this commit's model).
// Changed on 2026-12-16 from 0xca0d_6ee3_a7bc_f47c when the returns started to travel in
// the sensor frame in single precision (placement within 2e-6 m of the simulator's, see
// `sensor_frame_returns_fuse_where_the_simulator_measured_them`), and again from
// 0x2121_ccd9_6964_f37e when the dilation radius gained the 0.15 m tracking margin
// (risk::RiskParams::tracking_margin_m).
const GOLDEN_DIGEST: u64 = 0xdeab_a74e_8769_2fe9;

#[test]
fn risk_maps_are_deterministic() {
    let sensor = RangeSensor::new(RangeSensorConfig {
        azimuth_rays: 120,
        ..Default::default()
    })
    .unwrap();
    let run = || {
        let mut rng = ChaCha8Rng::seed_from_u64(77);
        let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
        for k in 0..2 {
            let pose = Pose2::new(0.3 * k as f64, 0.0, 0.1);
            perceive(
                &sensor, &WallWorld, pose, &mut rng, &mut map, 0.25, 0.3, 0.43,
            )
            .unwrap();
        }
        let r = risk(&map);
        (r.cvar().to_vec(), r.dilated().to_vec())
    };
    let (a, b) = (run(), run());
    // Golden digest (FNV-1a over the CVaR map rounded to 1e-4): a change in the sensor,
    // the fusion, the cost model or the dilation shows here. Update it deliberately.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in a.0.iter().chain(&a.1) {
        let q = if v.is_finite() {
            (*v as f64 * 1e4).round() as i64
        } else {
            i64::MAX
        };
        for byte in q.to_le_bytes() {
            h ^= byte as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    eprintln!("risk map digest {h:#018x}");
    assert_eq!(h, GOLDEN_DIGEST, "risk map digest changed: {h:#018x}");
    assert_eq!(a.0.len(), 10_000);
    assert!(
        a.0.iter()
            .zip(&b.0)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );
    assert!(
        a.1.iter()
            .zip(&b.1)
            .all(|(x, y)| x.to_bits() == y.to_bits())
    );
}

/// The interface's round trip: the simulator's world-frame returns, expressed in the
/// sensor frame (tilted body included) and placed back by the autonomy's fusion with an
/// exact pose estimate, land where the simulator measured them (to single precision),
/// with the height variance of the simulator's own noise model.
#[test]
fn sensor_frame_returns_fuse_where_the_simulator_measured_them() {
    use risk::fusion::{FusionConfig, measurements};
    use sim::vehicle::to_sensor_frame;
    use vehicle::PoseEstimate;
    let sensor = RangeSensor::new(RangeSensorConfig::default()).unwrap();
    let cfg = *sensor.config();
    for (attitude, level) in [([0.7, 0.0, 0.0], true), ([0.7, 0.12, -0.08], false)] {
        let origin = [1.0, -2.0, 0.8];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let scan = if level {
            sensor
                .scan_from(&WallWorld, origin, attitude[0], &mut rng)
                .unwrap()
        } else {
            sensor
                .scan_attitude(&WallWorld, origin, attitude, &mut rng)
                .unwrap()
        };
        assert!(scan.points.len() > 1000);
        let rs = to_sensor_frame(&scan, cfg.mount_height, attitude);
        let mut pose = PoseEstimate::exact(Pose2::new(1.0, -2.0, attitude[0]), 0.0);
        pose.pitch = attitude[1];
        pose.roll = attitude[2];
        let fused: Vec<_> = measurements(&FusionConfig::default(), &pose, &rs).collect();
        assert_eq!(fused.len(), scan.points.len());
        for (m, p) in fused.iter().zip(&scan.points) {
            let d = (m.x - p.point[0])
                .abs()
                .max((m.y - p.point[1]).abs())
                .max((m.z - p.point[2]).abs());
            assert!(d < 2e-6, "return placed {d} m from where it was measured");
            let rel = (m.variance.sqrt() - p.sigma_z).abs() / p.sigma_z.max(1e-9);
            assert!(
                rel < 1e-4,
                "height sigma {} against {}",
                m.variance.sqrt(),
                p.sigma_z
            );
        }
    }
}
