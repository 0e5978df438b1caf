//! [`SimVehicle`]: the simulated rover behind the autonomy's interfaces.
//!
//! - **Pose estimate**: the body's true pose plus odometry drift ([`OdometryDrift`], the
//!   scenario's `[rover.estimation]`): after each cycle that drove `d` metres, the
//!   position error takes a Gaussian step of `xy_per_m * sqrt(d)` metres per axis and the
//!   heading error one of `yaw_per_m * sqrt(d)` radians (a random walk whose variance
//!   grows with the distance driven; both 0 by default: a setting, not a shortcut). The height is the terrain under the estimated position's
//!   true counterpart (what a state estimator on the ground would report); pitch and roll
//!   are the body's attitude (an IMU measures them well).
//! - **Range scan**: the [`RangeSensor`] marched through the true terrain from the true
//!   pose, its returns expressed in the sensor frame. The sensor is levelled (a gimballed
//!   sensor, the default) or body-fixed (`sensor_attitude = true`: its rays tilt with the
//!   body's pitch and roll, and the scan reports that attitude).
//! - **Camera**: the camera rendered at the true body state.
//! - **Actuators**: [`Sim::step`] for the cycle's duration; a ground-truth safety failure
//!   is kept for the host to report ([`SimVehicle::take_failure`]).
//!
//! The sensor noise and the drift have their own seeded generator, so the autonomy's
//! sampler stream does not depend on how many rays returned.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use risk::RoverCapability;
use vehicle::{
    Actuators, Image, Pose2, PoseEstimate, RangeReturn, RangeScan, SensorError, Sensors, wrap_angle,
};

use crate::body::BodyProfile;
use crate::range::{RangeSensor, RangeSensorConfig, Scan};
use crate::safety::SafetyFailure;
use crate::sim::{Sim, World};

/// The capability System 2 assumes for a simulated body: step = `max_step_m`, slope =
/// `max_tilt_rad`, footprint radius = half the body diagonal, roughness = `max_step_m / 2`
/// (an RMS residual of half a step means steps of about that size all over the
/// footprint).
pub fn capability_of(body: &BodyProfile) -> RoverCapability {
    RoverCapability {
        step_height: body.max_step_m,
        max_slope: body.max_tilt_rad,
        footprint_radius: body.footprint_radius_m(),
        max_roughness: 0.5 * body.max_step_m,
    }
}

/// Odometry drift of the pose estimate, per metre driven (1 sigma).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OdometryDrift {
    pub xy_per_m: f64,
    pub yaw_per_m: f64,
}

/// Settings of the simulated vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimVehicleConfig {
    pub range: RangeSensorConfig,
    pub drift: OdometryDrift,
    /// The range sensor tilts with the body (`false`: levelled).
    pub sensor_attitude: bool,
    /// Seed of the sensor noise and the drift.
    pub seed: u64,
}

impl SimVehicleConfig {
    /// The settings of a world's `[rover.estimation]` section, with the default range
    /// sensor and `seed`.
    pub fn for_world(world: &World, seed: u64) -> Self {
        let e = world.estimation;
        Self {
            range: RangeSensorConfig::default(),
            drift: OdometryDrift {
                xy_per_m: e.drift_xy_per_m,
                yaw_per_m: e.drift_yaw_per_m,
            },
            sensor_attitude: e.sensor_attitude,
            seed,
        }
    }
}

impl Default for SimVehicleConfig {
    fn default() -> Self {
        Self {
            range: RangeSensorConfig::default(),
            drift: OdometryDrift::default(),
            sensor_attitude: false,
            seed: 1,
        }
    }
}

/// The simulated rover: a [`Sim`] with its sensors.
pub struct SimVehicle {
    pub sim: Sim,
    cfg: SimVehicleConfig,
    sensor: RangeSensor,
    rng: ChaCha8Rng,
    /// Estimate minus truth: position (world frame) and heading.
    error: [f64; 3],
    last_true: Pose2,
    failure: Option<SafetyFailure>,
}

impl SimVehicle {
    pub fn new(sim: Sim, cfg: SimVehicleConfig) -> Result<Self, String> {
        let sensor = RangeSensor::new(cfg.range).map_err(|e| e.to_string())?;
        let last_true = sim.pose();
        Ok(Self {
            sim,
            cfg,
            sensor,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5eed_5e75_0000_0001),
            error: [0.0; 3],
            last_true,
            failure: None,
        })
    }

    /// The world it drives in.
    pub fn world(&self) -> &Arc<World> {
        self.sim.world()
    }

    /// Its range sensor (settings and rays).
    pub fn range_sensor(&self) -> &RangeSensor {
        &self.sensor
    }

    /// The capability System 2 should assume for this body.
    pub fn capability(&self) -> RoverCapability {
        capability_of(&self.sim.world().body)
    }

    /// A ground-truth safety failure that happened since the last call (scoring and
    /// rehearsal events only; the autonomy never sees it).
    pub fn take_failure(&mut self) -> Option<SafetyFailure> {
        self.failure.take()
    }

    fn estimate(&self) -> PoseEstimate {
        let st = self.sim.state();
        let p = st.pose;
        let d = self.sim.distance_m();
        PoseEstimate {
            pose: Pose2::new(
                p.x + self.error[0],
                p.y + self.error[1],
                wrap_angle(p.yaw + self.error[2]),
            ),
            z: self.sim.world().terrain.height_at(p.x, p.y).unwrap_or(st.z),
            pitch: st.pitch,
            roll: st.roll,
            sigma_xy: self.cfg.drift.xy_per_m * d.sqrt(),
            sigma_yaw: self.cfg.drift.yaw_per_m * d.sqrt(),
            velocity: [st.v, st.omega],
        }
    }
}

/// A world-frame scan from `origin` with body attitude `[yaw, pitch, roll]` expressed in
/// the sensor frame (the inverse of the autonomy's fusion transform).
pub fn to_sensor_frame(scan: &Scan, mount_height: f64, attitude: [f64; 3]) -> RangeScan {
    let [yaw, pitch, roll] = attitude;
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = (-pitch).sin_cos();
    let (sr, cr) = roll.sin_cos();
    let returns = scan
        .points
        .iter()
        .map(|r| {
            let w = [
                r.point[0] - scan.origin[0],
                r.point[1] - scan.origin[1],
                r.point[2] - scan.origin[2],
            ];
            // Rz(yaw)^T, then Ry(-pitch)^T, then Rx(roll)^T.
            let b = [cy * w[0] + sy * w[1], -sy * w[0] + cy * w[1], w[2]];
            let a = [cp * b[0] - sp * b[2], b[1], sp * b[0] + cp * b[2]];
            let p = [a[0], cr * a[1] + sr * a[2], -sr * a[1] + cr * a[2]];
            RangeReturn {
                point: [p[0] as f32, p[1] as f32, p[2] as f32],
                sigma: r.sigma as f32,
            }
        })
        .collect();
    RangeScan {
        mount_height,
        pitch,
        roll,
        returns,
    }
}

impl Sensors for SimVehicle {
    fn pose_estimate(&mut self) -> Result<PoseEstimate, SensorError> {
        Ok(self.estimate())
    }

    fn camera_frame(&mut self) -> Result<Image, SensorError> {
        Ok(self.sim.camera_image())
    }

    fn range_scan(&mut self) -> Result<RangeScan, SensorError> {
        let st = *self.sim.state();
        let unavailable = |e: String| SensorError::Unavailable {
            sensor: "range sensor",
            reason: e,
        };
        let mount = self.cfg.range.mount_height;
        let terrain = &self.sim.world().terrain;
        if self.cfg.sensor_attitude {
            let ground = terrain
                .height_at(st.pose.x, st.pose.y)
                .ok_or_else(|| unavailable("the rover is outside the world".into()))?;
            let origin = [st.pose.x, st.pose.y, ground + mount];
            let attitude = [st.pose.yaw, st.pitch, st.roll];
            let scan = self
                .sensor
                .scan_attitude(terrain, origin, attitude, &mut self.rng)
                .map_err(|e| unavailable(e.to_string()))?;
            Ok(to_sensor_frame(&scan, mount, attitude))
        } else {
            let scan = self
                .sensor
                .scan(terrain, st.pose, &mut self.rng)
                .map_err(|e| unavailable(e.to_string()))?;
            Ok(to_sensor_frame(&scan, mount, [st.pose.yaw, 0.0, 0.0]))
        }
    }
}

impl Actuators for SimVehicle {
    fn track(&mut self, trajectory: &[[f32; 2]], duration_s: f64) -> Result<(), SensorError> {
        let step = self.sim.step(trajectory, duration_s);
        if step.failure.is_some() {
            self.failure = step.failure;
        }
        let p = self.sim.pose();
        let moved = (p.x - self.last_true.x).hypot(p.y - self.last_true.y);
        self.last_true = p;
        let d = self.cfg.drift;
        if moved > 0.0 && (d.xy_per_m > 0.0 || d.yaw_per_m > 0.0) {
            let s = moved.sqrt();
            let nx: f64 = self.rng.sample(StandardNormal);
            let ny: f64 = self.rng.sample(StandardNormal);
            let nyaw: f64 = self.rng.sample(StandardNormal);
            self.error[0] += d.xy_per_m * s * nx;
            self.error[1] += d.xy_per_m * s * ny;
            self.error[2] += d.yaw_per_m * s * nyaw;
        }
        Ok(())
    }
}

/// A level scan of `field` from `pose` fused into `map` by System 2's fusion, as the
/// autonomy does each cycle with an exact pose estimate (for tools and tests that build
/// maps without the whole vehicle). Returns the number of returns fused.
#[allow(clippy::too_many_arguments)]
pub fn perceive<H: crate::HeightField + ?Sized, R: Rng + ?Sized>(
    sensor: &RangeSensor,
    field: &H,
    pose: Pose2,
    rng: &mut R,
    map: &mut risk::ElevationMap,
    dt_s: f64,
    travelled_m: f64,
    footprint_radius: f64,
) -> Result<usize, String> {
    let scan = sensor.scan(field, pose, rng).map_err(|e| e.to_string())?;
    let ground = scan.origin[2] - sensor.config().mount_height;
    let rs = to_sensor_frame(&scan, sensor.config().mount_height, [pose.yaw, 0.0, 0.0]);
    risk::fuse_scan(
        map,
        &risk::FusionConfig::default(),
        &PoseEstimate::exact(pose, ground),
        &rs,
        dt_s,
        travelled_m,
        footprint_radius,
    )
    .map_err(|e| e.to_string())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use shared::scenario::world::{BodyModel, RoverSpec, TerrainSpec};

    fn world(estimation: shared::scenario::world::EstimationSpec) -> Arc<World> {
        let terrain: TerrainSpec =
            toml::from_str("size_m = [30.0, 12.0]\nseed = 3\namplitude_m = 0.05\n").unwrap();
        let mut rover: RoverSpec =
            toml::from_str("model = \"carter\"\nstart = [3.0, 6.0, 0.0]\n").unwrap();
        assert_eq!(rover.model, BodyModel::Carter);
        rover.estimation = estimation;
        Arc::new(World::build(&terrain, &[], &rover, None).unwrap())
    }

    /// Drives 40 cycles straight ahead; returns the final estimate and truth.
    fn drive(v: &mut SimVehicle) -> (PoseEstimate, Pose2) {
        let path: Vec<[f32; 2]> = (1..=8).map(|i| [0.15 * i as f32, 0.0]).collect();
        for _ in 0..40 {
            v.track(&path, 0.25).unwrap();
        }
        (v.pose_estimate().unwrap(), v.sim.pose())
    }

    #[test]
    fn zero_drift_is_exact_and_drift_moves_the_estimate_off_the_truth() {
        let exact = world(Default::default());
        let mut v = SimVehicle::new(
            Sim::new(exact.clone(), exact.start).unwrap(),
            SimVehicleConfig::for_world(&exact, 1),
        )
        .unwrap();
        let (e, t) = drive(&mut v);
        assert!(t.x > exact.start.x + 3.0, "the body drove: {t:?}");
        assert_eq!((e.pose.x, e.pose.y, e.pose.yaw), (t.x, t.y, t.yaw));
        assert_eq!((e.sigma_xy, e.sigma_yaw), (0.0, 0.0));

        let drifting = world(shared::scenario::world::EstimationSpec {
            drift_xy_per_m: 0.05,
            drift_yaw_per_m: 0.02,
            sensor_attitude: false,
        });
        let mut v = SimVehicle::new(
            Sim::new(drifting.clone(), drifting.start).unwrap(),
            SimVehicleConfig::for_world(&drifting, 1),
        )
        .unwrap();
        let (e, t) = drive(&mut v);
        let err = (e.pose.x - t.x).hypot(e.pose.y - t.y);
        assert!(err > 1e-3, "a drifting estimate stays off the truth: {err}");
        assert!(err < 1.0, "within reason for 0.05 m per sqrt(m): {err}");
        assert!(e.sigma_xy > 0.05 && e.sigma_yaw > 0.0, "{e:?}");
    }

    #[test]
    fn a_body_fixed_sensor_reports_the_body_attitude() {
        let w = world(shared::scenario::world::EstimationSpec {
            sensor_attitude: true,
            ..Default::default()
        });
        let mut v = SimVehicle::new(
            Sim::new(w.clone(), w.start).unwrap(),
            SimVehicleConfig::for_world(&w, 1),
        )
        .unwrap();
        let st = *v.sim.state();
        let scan = v.range_scan().unwrap();
        assert_eq!((scan.pitch, scan.roll), (st.pitch, st.roll));
        assert!(scan.returns.len() > 1000);
        let level = world(Default::default());
        let mut v = SimVehicle::new(
            Sim::new(level.clone(), level.start).unwrap(),
            SimVehicleConfig::for_world(&level, 1),
        )
        .unwrap();
        let scan = v.range_scan().unwrap();
        assert_eq!((scan.pitch, scan.roll), (0.0, 0.0));
    }
}
