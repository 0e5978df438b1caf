//! Synthetic elevation maps for tests and benchmarks (here and in the crates that test
//! System 2 on sensed worlds).

use crate::elevation_map::{CellBelief, ElevationMap, ElevationMapConfig};
use crate::risk_map::RiskMap;
use vehicle::Pose2;

/// Height variance of a synthetic known cell, m^2: (5 mm)^2.
pub const SYNTHETIC_VARIANCE: f32 = 2.5e-5;

/// A default-sized map centred at the origin, filled from a height function (`None`:
/// unknown), every known cell with [`SYNTHETIC_VARIANCE`].
pub fn map_from(f: impl Fn(f64, f64) -> Option<f64>) -> ElevationMap {
    let mut m = match ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0) {
        Ok(m) => m,
        Err(e) => unreachable!("the default map configuration is valid: {e}"),
    };
    for iy in 0..m.cells() {
        for ix in 0..m.cells() {
            let c = m.cell_center(ix, iy);
            let b = f(c[0], c[1]).map(|z| CellBelief {
                mean: z as f32,
                variance: SYNTHETIC_VARIANCE,
            });
            m.set_cell(ix, iy, b);
        }
    }
    m
}

/// 8 waypoints straight ahead, evenly spaced to `len` metres.
pub fn straight(len: f64) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|k| [(len * k as f64 / 8.0) as f32, 0.0])
        .collect()
}

/// `c_risk` sampled literally as [`crate::trajectory`]'s module documentation defines it:
/// each segment at `m = max(1, ceil(L / h))` points `(1 - t) p_{k-1} + t p_k` in the
/// rover frame (`t = j / m`; the origin once), each mapped to the world with `pose` and
/// looked up with [`RiskMap::dilated_at`]; `+inf` for a non-finite waypoint, a point
/// outside the map or a segment longer than `1.5 n res`. The planner's
/// [`crate::trajectory::TrajectoryRisk`] computes the same samples another way (in grid
/// coordinates, far samples first); tests hold it to this one.
pub fn plain_c_risk(map: &RiskMap, pose: Pose2, gamma: f32, waypoints: &[[f32; 2]]) -> f32 {
    let (sin, cos) = pose.yaw.sin_cos();
    let h = map.sample_spacing();
    let span = 1.5 * map.cells() as f64 * map.resolution();
    let mut best = f32::NEG_INFINITY;
    let mut prev = [0.0f64, 0.0];
    let origin = [[0.0f32, 0.0]];
    let pts = if waypoints.is_empty() {
        &origin[..]
    } else {
        waypoints
    };
    for (k, p) in pts.iter().enumerate() {
        if !(p[0].is_finite() && p[1].is_finite()) {
            return f32::INFINITY;
        }
        let p = [p[0] as f64, p[1] as f64];
        let len = (p[0] - prev[0]).hypot(p[1] - prev[1]);
        if len > span {
            return f32::INFINITY;
        }
        let m = ((len / h).ceil() as usize).max(1);
        for j in usize::from(k > 0)..=m {
            let t = j as f64 / m as f64;
            let q = [
                prev[0] + t * (p[0] - prev[0]),
                prev[1] + t * (p[1] - prev[1]),
            ];
            let w = [
                pose.x + cos * q[0] - sin * q[1],
                pose.y + sin * q[0] + cos * q[1],
            ];
            let d = map.dilated_at(w[0], w[1]);
            if d.is_nan() {
                return f32::INFINITY;
            }
            best = best.max(d);
        }
        prev = p;
    }
    let c = best - gamma;
    if c.is_finite() { c } else { f32::INFINITY }
}
