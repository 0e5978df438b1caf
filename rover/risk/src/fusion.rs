//! Map fusion: one range scan (returns in the sensor frame, with the sensor's attitude)
//! placed in the world with the vehicle's pose estimate and fused into the
//! [`ElevationMap`].
//!
//! Per cycle ([`fuse_scan`]): process noise for the time and distance since the last
//! cycle ([`ElevationMap::predict`]), recentre on the rover, fuse every return, then give
//! the still-unknown cells under the rover (within the footprint radius; the sensor
//! cannot see them) a prior at the ground height of the pose estimate
//! ([`ElevationMap::prior_footprint`]).
//!
//! # Height variance of a return
//! A return with range noise `sigma` (the sensor's model, given per return) whose world
//! direction has vertical component `d_z` gets height variance
//! `sigma^2 (d_z^2 + (1 - d_z^2) tan^2(noise_slope))`: the range error has a vertical part
//! `|d_z| sigma` and a horizontal part `sqrt(1 - d_z^2) sigma`, which on ground sloped up
//! to `noise_slope` (default 25 deg, the wheeled rover's tip-over limit: steeper ground
//! is unsafe anyway) moves the measured height by at most `tan(noise_slope)` times as
//! much. The pose estimate's own uncertainty is not added (the map is egocentric and
//! recentred every cycle).

use vehicle::{PoseEstimate, RangeScan};

use crate::RiskError;
use crate::elevation_map::{ElevationMap, HeightMeasurement};

/// Variance of the ground prior under the rover (added to the residual variance of the
/// plane it is extrapolated from), m^2: (5 mm)^2.
pub const FOOTPRINT_PRIOR_VARIANCE: f64 = 2.5e-5;

/// Settings of the fusion.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FusionConfig {
    /// Steepest ground slope assumed when turning horizontal range error into height
    /// variance, radians. Default 25 deg.
    pub noise_slope: f64,
    /// Variance of the footprint prior, m^2. Default [`FOOTPRINT_PRIOR_VARIANCE`].
    pub footprint_prior_variance: f64,
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            noise_slope: 25f64.to_radians(),
            footprint_prior_variance: FOOTPRINT_PRIOR_VARIANCE,
        }
    }
}

impl FusionConfig {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), RiskError> {
        if !(self.noise_slope.is_finite()
            && self.noise_slope >= 0.0
            && self.noise_slope < std::f64::consts::FRAC_PI_2)
        {
            return Err(RiskError::invalid(
                "fusion.noise_slope",
                "must be in [0, pi/2)",
            ));
        }
        if !(self.footprint_prior_variance.is_finite() && self.footprint_prior_variance > 0.0) {
            return Err(RiskError::invalid(
                "fusion.footprint_prior_variance",
                "must be finite and > 0",
            ));
        }
        Ok(())
    }
}

/// World position and height variance of each return of `scan` seen from `pose`.
pub fn measurements<'a>(
    cfg: &FusionConfig,
    pose: &PoseEstimate,
    scan: &'a RangeScan,
) -> impl Iterator<Item = HeightMeasurement> + 'a {
    let origin = [pose.pose.x, pose.pose.y, pose.z + scan.mount_height];
    let (sy, cy) = pose.pose.yaw.sin_cos();
    let (sp, cp) = (-scan.pitch).sin_cos();
    let (sr, cr) = scan.roll.sin_cos();
    let level = scan.pitch == 0.0 && scan.roll == 0.0;
    let t2 = cfg.noise_slope.tan().powi(2);
    scan.returns.iter().filter_map(move |r| {
        let p = r.point.map(f64::from);
        let sigma = f64::from(r.sigma);
        // Rx(roll), then Ry(-pitch), then Rz(yaw).
        let b = if level {
            p
        } else {
            let a = [p[0], cr * p[1] - sr * p[2], sr * p[1] + cr * p[2]];
            [cp * a[0] + sp * a[2], a[1], -sp * a[0] + cp * a[2]]
        };
        let w = [cy * b[0] - sy * b[1], sy * b[0] + cy * b[1], b[2]];
        let range = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if !(range.is_finite() && sigma.is_finite() && sigma >= 0.0) {
            return None;
        }
        let s2 = if range > 0.0 {
            (w[2] / range).powi(2)
        } else {
            1.0
        };
        let sigma_z = sigma * (s2 + (1.0 - s2) * t2).sqrt();
        Some(HeightMeasurement {
            x: origin[0] + w[0],
            y: origin[1] + w[1],
            z: origin[2] + w[2],
            variance: sigma_z * sigma_z,
        })
    })
}

/// One perception cycle into `map` (see the module documentation): `dt_s` seconds and
/// `travelled_m` metres since the last cycle. Returns the number of returns fused.
/// Non-finite returns are skipped; an invalid pose estimate fuses nothing and is an error.
pub fn fuse_scan(
    map: &mut ElevationMap,
    cfg: &FusionConfig,
    pose: &PoseEstimate,
    scan: &RangeScan,
    dt_s: f64,
    travelled_m: f64,
    footprint_radius: f64,
) -> Result<usize, RiskError> {
    if !pose.is_valid() {
        return Err(RiskError::invalid(
            "pose estimate",
            "must be finite with non-negative uncertainties",
        ));
    }
    if !(scan.mount_height.is_finite() && scan.pitch.is_finite() && scan.roll.is_finite()) {
        return Err(RiskError::invalid(
            "range scan",
            "mount height and attitude must be finite",
        ));
    }
    map.predict(dt_s, travelled_m);
    map.recenter(pose.pose.x, pose.pose.y);
    let fused = measurements(cfg, pose, scan)
        .filter(|m| map.fuse(m))
        .count();
    map.prior_footprint(
        pose.pose.x,
        pose.pose.y,
        footprint_radius,
        pose.z,
        cfg.footprint_prior_variance,
    );
    Ok(fused)
}
