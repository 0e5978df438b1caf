//! The sensor, actuator and clock interfaces of the autonomy, and the data they carry.
//!
//! # Frames
//! - **World frame**: x east, y north, z up, metres (the frame of the pose estimate and
//!   of the autonomy's map).
//! - **Rover frame**: x forward, y left, origin at the rover's reference point on the
//!   ground; trajectories are rover-frame waypoints at planning time.
//! - **Sensor frame** of the range sensor: origin at the sensor, `mount_height` above the
//!   rover's reference point; axes those of the rover frame tilted by the sensor's
//!   attitude. A return's world position is
//!   `[x, y, z + mount_height] + Rz(yaw) Ry(-pitch) Rx(roll) p`, with `x, y, z, yaw` from the
//!   pose estimate and `pitch, roll` the scan's attitude (pitch positive nose up, roll
//!   positive left side up).

use serde::{Deserialize, Serialize};

use crate::frame::Pose2;
use crate::image::Image;

/// Errors of a sensor read or an actuator command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SensorError {
    /// The sensor gives nothing usable now (off the world, inside the ground, a fault).
    #[error("{sensor}: {reason}")]
    Unavailable {
        sensor: &'static str,
        reason: String,
    },
}

/// The vehicle's own estimate of where it is, with its uncertainty.
///
/// In simulation this is the true pose plus the simulated odometry drift (zero drift is
/// a setting, not a shortcut through the simulator's truth); on hardware it is the
/// state estimator's output.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseEstimate {
    /// Planar pose in the world frame.
    pub pose: Pose2,
    /// Height of the ground under the rover's reference point, metres (world z).
    pub z: f64,
    /// Body pitch (positive nose up) and roll (positive left side up), radians.
    pub pitch: f64,
    pub roll: f64,
    /// One-sigma position and heading uncertainty, metres and radians.
    pub sigma_xy: f64,
    pub sigma_yaw: f64,
    /// Forward speed (m/s) and yaw rate (rad/s) from odometry.
    pub velocity: [f64; 2],
}

impl PoseEstimate {
    /// An exact, level estimate at `pose` on ground of height `z`.
    pub fn exact(pose: Pose2, z: f64) -> Self {
        Self {
            pose,
            z,
            pitch: 0.0,
            roll: 0.0,
            sigma_xy: 0.0,
            sigma_yaw: 0.0,
            velocity: [0.0, 0.0],
        }
    }

    /// Whether every field is finite and the uncertainties are not negative.
    pub fn is_valid(&self) -> bool {
        [
            self.pose.x,
            self.pose.y,
            self.pose.yaw,
            self.z,
            self.pitch,
            self.roll,
            self.velocity[0],
            self.velocity[1],
        ]
        .iter()
        .all(|v| v.is_finite())
            && self.sigma_xy >= 0.0
            && self.sigma_yaw >= 0.0
    }
}

/// One range return in the sensor frame (single precision, as a range sensor reports:
/// 0.5 micrometre resolution at 5 m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RangeReturn {
    /// Measured point, sensor frame, metres.
    pub point: [f32; 3],
    /// One-sigma range noise of this return (the sensor's noise model), metres.
    pub sigma: f32,
}

/// One scan of the range sensor.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct RangeScan {
    /// Height of the sensor origin above the rover's reference point, metres.
    pub mount_height: f64,
    /// The sensor frame's pitch and roll against the local level, radians (the body's
    /// attitude for a body-fixed sensor; zero for a levelled one).
    pub pitch: f64,
    pub roll: f64,
    /// Serialised packed: 16 bytes a return (x, y, z, sigma as little-endian `f32`).
    #[serde(with = "packed_returns")]
    pub returns: Vec<RangeReturn>,
}

/// Range returns as one byte string (16 bytes a return) instead of a list of maps.
mod packed_returns {
    use serde::{Deserialize, Deserializer, Serializer};

    use super::RangeReturn;

    pub fn serialize<S: Serializer>(v: &[RangeReturn], s: S) -> Result<S::Ok, S::Error> {
        let mut b = Vec::with_capacity(v.len() * 16);
        for r in v {
            for x in [r.point[0], r.point[1], r.point[2], r.sigma] {
                b.extend_from_slice(&x.to_le_bytes());
            }
        }
        s.serialize_bytes(&b)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<RangeReturn>, D::Error> {
        let b: serde_bytes::ByteBuf = Deserialize::deserialize(d)?;
        if !b.len().is_multiple_of(16) {
            return Err(serde::de::Error::custom(format!(
                "packed range returns: {} bytes is not a multiple of 16",
                b.len()
            )));
        }
        Ok(b.chunks_exact(16)
            .map(|c| {
                let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
                RangeReturn {
                    point: [f(0), f(4), f(8)],
                    sigma: f(12),
                }
            })
            .collect())
    }
}

/// What the autonomy reads from the vehicle each cycle.
pub trait Sensors {
    /// The vehicle's pose estimate.
    fn pose_estimate(&mut self) -> Result<PoseEstimate, SensorError>;
    /// The latest camera frame (egocentric RGB).
    fn camera_frame(&mut self) -> Result<Image, SensorError>;
    /// The latest range scan.
    fn range_scan(&mut self) -> Result<RangeScan, SensorError>;
}

/// What the autonomy commands.
pub trait Actuators {
    /// Tracks `trajectory` (rover-frame waypoints at planning time; a single `[0, 0]`
    /// waypoint is "stand still") for `duration_s` mission seconds. On a simulator this
    /// advances the simulated world by that long; on hardware it hands the trajectory to
    /// the tracking controller and returns at once.
    fn track(&mut self, trajectory: &[[f32; 2]], duration_s: f64) -> Result<(), SensorError>;
}

/// Mission time as the autonomy sees it, seconds.
pub trait Clock {
    fn now_s(&self) -> f64;
}

/// A clock that moves only when told (lock-step runs, tests, replays).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ManualClock {
    pub t: f64,
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        self.t
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn range_returns_pack_exactly_and_bad_packings_are_refused() {
        let scan = RangeScan {
            mount_height: 0.8,
            pitch: 0.01,
            roll: -0.02,
            returns: vec![
                RangeReturn {
                    point: [1.5, -0.25, -0.8],
                    sigma: 0.009,
                },
                RangeReturn {
                    point: [f32::MIN_POSITIVE, 3.0e-7, 5.5],
                    sigma: 0.0,
                },
            ],
        };
        let json = serde_json::to_string(&scan).unwrap();
        let back: RangeScan = serde_json::from_str(&json).unwrap();
        assert_eq!(back, scan);
        let bad = json.replace("\"returns\":[", "\"returns\":[1,2,3,");
        let e = serde_json::from_str::<RangeScan>(&bad)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a multiple of 16"), "{e}");
    }
}
