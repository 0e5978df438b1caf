//! Egocentric rolling 2.5D elevation map: a world-axis-aligned grid centred on the rover
//! (in the manner of ETH's `elevation_mapping` / `grid_map`), holding per cell a height
//! mean and variance, or *unknown*.
//!
//! # Geometry
//! World cell index of a point: `(gi, gj) = (floor(x / res), floor(y / res))`. The map
//! window covers the world cells `origin_i .. origin_i + n` by `origin_j .. origin_j + n`;
//! window-local cell `(ix, iy)` is world cell `(origin_i + ix, origin_j + iy)`, whose centre
//! is at `((origin_i + ix + 0.5) res, (origin_j + iy + 0.5) res)`. After
//! [`ElevationMap::recenter`] the rover's cell is window cell `(n/2, n/2)`.
//!
//! # Storage (rolling, no copy on recentring)
//! A world cell is stored at `(gi mod n, gj mod n)` (Euclidean remainder), so moving the
//! window only clears the rows/columns that left it; the cells still inside keep their
//! slots. A window move by `n` or more cells clears everything.
//!
//! # Unknown cells
//! A cell is unknown iff its variance is `+inf` (its mean is then meaningless, kept 0).
//! Unseen cells are unknown, never flat.
//!
//! # Fusion (1-D Kalman filter per cell)
//! A measurement `z` with variance `r` of a cell with mean `m`, variance `v`:
//! - unknown cell: `m <- z`, `v <- r`;
//! - Mahalanobis distance `d = |z - m| / sqrt(v + r)`. If `d <= mahalanobis_gate`:
//!   `k = v / (v + r)`, `m <- m + k (z - m)`, `v <- (1 - k) v = v r / (v + r)`;
//! - if `d > mahalanobis_gate` and `z > m`: the cell holds something higher than
//!   believed (a rock top seen after its foot); keep the higher: `m <- z`, `v <- r`;
//! - if `d > mahalanobis_gate` and `z < m`: ignore the lower value but add
//!   `multi_height_noise` to `v` (several heights in one cell; lowers confidence).
//!
//! The variance never drops below `min_variance`.
//!
//! # Process noise
//! [`ElevationMap::predict`] models pose drift: `v <- v + q_time dt + q_motion d` for
//! every known cell (`dt` seconds elapsed, `d` metres driven) while the rover moves. A
//! rover at rest does not drift (a zero-velocity update holds its pose), so a cycle with
//! `d = 0` adds nothing: otherwise the cells the sensor cannot see from where the rover
//! stands (beside and behind it) would grow riskier by waiting, until its own spot left
//! the safe set and it could never move again. A cell whose variance exceeds
//! `max_variance` becomes unknown again (forgotten).

use thiserror::Error;

/// Errors from elevation-map construction.
#[derive(Debug, Error, PartialEq)]
pub enum ElevationMapError {
    #[error("elevation map setting `{field}` is invalid: {reason}")]
    InvalidConfig {
        field: &'static str,
        reason: &'static str,
    },
}

/// Elevation-map settings. Defaults: 10 m x 10 m at 0.1 m (100 x 100 cells).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ElevationMapConfig {
    /// Cells per side `n` (the map is `n x n`). Default 100.
    pub cells: usize,
    /// Cell side `res`, metres. Default 0.1.
    pub resolution: f64,
    /// Floor on a cell's variance, m^2. Default 1e-6 (1 mm standard deviation).
    pub min_variance: f64,
    /// Variance above which a cell is forgotten (becomes unknown), m^2. Default 0.25
    /// (0.5 m standard deviation).
    pub max_variance: f64,
    /// Variance growth per second of elapsed time, m^2/s. Default 1e-5.
    pub q_time: f64,
    /// Variance growth per metre driven (odometry drift), m^2/m. Default 1e-4
    /// (1 cm standard deviation after 1 m).
    pub q_motion: f64,
    /// Mahalanobis gate of the fusion (standard deviations). Default 4.
    pub mahalanobis_gate: f64,
    /// Variance added when a lower outlier is ignored, m^2. Default 1e-4.
    pub multi_height_noise: f64,
}

impl Default for ElevationMapConfig {
    fn default() -> Self {
        Self {
            cells: 100,
            resolution: 0.1,
            min_variance: 1e-6,
            max_variance: 0.25,
            q_time: 1e-5,
            q_motion: 1e-4,
            mahalanobis_gate: 4.0,
            multi_height_noise: 1e-4,
        }
    }
}

impl ElevationMapConfig {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), ElevationMapError> {
        let bad = |field, reason| Err(ElevationMapError::InvalidConfig { field, reason });
        if self.cells < 3 || self.cells > 4096 {
            return bad("cells", "must be in 3..=4096");
        }
        if !(self.resolution.is_finite() && self.resolution > 0.0) {
            return bad("resolution", "must be finite and > 0");
        }
        if !(self.min_variance.is_finite() && self.min_variance > 0.0) {
            return bad("min_variance", "must be finite and > 0");
        }
        if !(self.max_variance.is_finite() && self.max_variance > self.min_variance) {
            return bad("max_variance", "must be finite and > min_variance");
        }
        if !(self.q_time.is_finite() && self.q_time >= 0.0) {
            return bad("q_time", "must be finite and >= 0");
        }
        if !(self.q_motion.is_finite() && self.q_motion >= 0.0) {
            return bad("q_motion", "must be finite and >= 0");
        }
        if !(self.mahalanobis_gate.is_finite() && self.mahalanobis_gate > 0.0) {
            return bad("mahalanobis_gate", "must be finite and > 0");
        }
        if !(self.multi_height_noise.is_finite() && self.multi_height_noise >= 0.0) {
            return bad("multi_height_noise", "must be finite and >= 0");
        }
        Ok(())
    }
}

/// Width of the ring of measured cells around the footprint that
/// [`ElevationMap::prior_footprint`] fits its plane to, metres.
pub const PRIOR_RING: f64 = 0.3;

/// One height measurement in the world frame: position (m), height (m), variance (m^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightMeasurement {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub variance: f64,
}

/// A known cell's belief.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellBelief {
    /// Height mean, metres (world z).
    pub mean: f32,
    /// Height variance, m^2.
    pub variance: f32,
}

/// The egocentric rolling elevation map. See the module documentation.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ElevationMap {
    cfg: ElevationMapConfig,
    /// World cell index of window cell (0, 0).
    origin: [i64; 2],
    /// Ring-buffer storage, `n * n`, slot `(gi mod n) + n (gj mod n)`.
    mean: Vec<f32>,
    /// Variance, `+inf` for unknown.
    var: Vec<f32>,
}

impl ElevationMap {
    /// An all-unknown map centred on the world point `(x, y)`.
    pub fn new(cfg: ElevationMapConfig, x: f64, y: f64) -> Result<Self, ElevationMapError> {
        cfg.validate()?;
        if !(x.is_finite() && y.is_finite()) {
            return Err(ElevationMapError::InvalidConfig {
                field: "centre",
                reason: "must be finite",
            });
        }
        let n = cfg.cells;
        let mut map = Self {
            cfg,
            origin: [0, 0],
            mean: vec![0.0; n * n],
            var: vec![f32::INFINITY; n * n],
        };
        map.origin = map.origin_for(x, y);
        Ok(map)
    }

    /// Settings.
    pub fn config(&self) -> &ElevationMapConfig {
        &self.cfg
    }

    /// Cells per side.
    pub fn cells(&self) -> usize {
        self.cfg.cells
    }

    /// Cell side, metres.
    pub fn resolution(&self) -> f64 {
        self.cfg.resolution
    }

    /// World cell index of window cell (0, 0).
    pub fn origin_cell(&self) -> [i64; 2] {
        self.origin
    }

    /// World coordinates of the window's lower-left corner (min x, min y).
    pub fn corner(&self) -> [f64; 2] {
        [
            self.origin[0] as f64 * self.cfg.resolution,
            self.origin[1] as f64 * self.cfg.resolution,
        ]
    }

    /// World coordinates of the window centre.
    pub fn center(&self) -> [f64; 2] {
        let half = 0.5 * self.cfg.cells as f64 * self.cfg.resolution;
        let c = self.corner();
        [c[0] + half, c[1] + half]
    }

    fn world_cell(&self, x: f64, y: f64) -> [i64; 2] {
        [
            crate::num::floor(x / self.cfg.resolution) as i64,
            crate::num::floor(y / self.cfg.resolution) as i64,
        ]
    }

    fn origin_for(&self, x: f64, y: f64) -> [i64; 2] {
        let g = self.world_cell(x, y);
        let half = (self.cfg.cells / 2) as i64;
        [g[0] - half, g[1] - half]
    }

    /// Window cell containing the world point, `None` outside the window or non-finite.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        if !(x.is_finite() && y.is_finite()) {
            return None;
        }
        let g = self.world_cell(x, y);
        let ix = g[0] - self.origin[0];
        let iy = g[1] - self.origin[1];
        let n = self.cfg.cells as i64;
        if (0..n).contains(&ix) && (0..n).contains(&iy) {
            Some((ix as usize, iy as usize))
        } else {
            None
        }
    }

    /// World coordinates of the centre of window cell `(ix, iy)`.
    pub fn cell_center(&self, ix: usize, iy: usize) -> [f64; 2] {
        let r = self.cfg.resolution;
        [
            (self.origin[0] + ix as i64) as f64 * r + 0.5 * r,
            (self.origin[1] + iy as i64) as f64 * r + 0.5 * r,
        ]
    }

    fn slot(&self, ix: usize, iy: usize) -> usize {
        let n = self.cfg.cells as i64;
        let si = (self.origin[0] + ix as i64).rem_euclid(n) as usize;
        let sj = (self.origin[1] + iy as i64).rem_euclid(n) as usize;
        si + self.cfg.cells * sj
    }

    /// Belief of window cell `(ix, iy)`; `None` if unknown or outside the window.
    pub fn cell(&self, ix: usize, iy: usize) -> Option<CellBelief> {
        if ix >= self.cfg.cells || iy >= self.cfg.cells {
            return None;
        }
        let s = self.slot(ix, iy);
        let v = self.var[s];
        v.is_finite().then(|| CellBelief {
            mean: self.mean[s],
            variance: v,
        })
    }

    /// Belief at a world point; `None` if unknown or outside.
    pub fn at(&self, x: f64, y: f64) -> Option<CellBelief> {
        let (ix, iy) = self.cell_of(x, y)?;
        self.cell(ix, iy)
    }

    /// Whether window cell `(ix, iy)` is known.
    pub fn is_known(&self, ix: usize, iy: usize) -> bool {
        self.cell(ix, iy).is_some()
    }

    /// Number of known cells.
    pub fn known_count(&self) -> usize {
        self.var.iter().filter(|v| v.is_finite()).count()
    }

    /// Overwrites window cell `(ix, iy)` (synthetic maps, tests, proprioceptive priors).
    /// `None` makes it unknown. Out-of-window indices and non-finite or non-positive
    /// variances are ignored (a non-positive variance is raised to `min_variance`).
    pub fn set_cell(&mut self, ix: usize, iy: usize, belief: Option<CellBelief>) {
        if ix >= self.cfg.cells || iy >= self.cfg.cells {
            return;
        }
        let s = self.slot(ix, iy);
        match belief {
            Some(b) if b.mean.is_finite() && b.variance.is_finite() => {
                self.mean[s] = b.mean;
                self.var[s] = b.variance.max(self.cfg.min_variance as f32);
            }
            Some(_) => {}
            None => {
                self.mean[s] = 0.0;
                self.var[s] = f32::INFINITY;
            }
        }
    }

    /// Makes every cell unknown.
    pub fn clear(&mut self) {
        self.mean.fill(0.0);
        self.var.fill(f32::INFINITY);
    }

    /// Moves the window so that the world point `(x, y)` is in window cell `(n/2, n/2)`.
    /// Cells still inside the window keep their belief (no copy); the rows and columns
    /// that left the window are cleared to unknown.
    pub fn recenter(&mut self, x: f64, y: f64) {
        if !(x.is_finite() && y.is_finite()) {
            return;
        }
        let new = self.origin_for(x, y);
        let n = self.cfg.cells as i64;
        let d = [new[0] - self.origin[0], new[1] - self.origin[1]];
        if d == [0, 0] {
            return;
        }
        if d[0].abs() >= n || d[1].abs() >= n {
            self.clear();
            self.origin = new;
            return;
        }
        let nn = self.cfg.cells;
        // Columns (world gi) that leave: old range minus new range.
        let (lo, hi) = if d[0] > 0 {
            (self.origin[0], self.origin[0] + d[0])
        } else {
            (new[0] + n, self.origin[0] + n)
        };
        for gi in lo..hi {
            let si = gi.rem_euclid(n) as usize;
            for sj in 0..nn {
                self.mean[si + nn * sj] = 0.0;
                self.var[si + nn * sj] = f32::INFINITY;
            }
        }
        let (lo, hi) = if d[1] > 0 {
            (self.origin[1], self.origin[1] + d[1])
        } else {
            (new[1] + n, self.origin[1] + n)
        };
        for gj in lo..hi {
            let sj = gj.rem_euclid(n) as usize;
            self.mean[nn * sj..nn * (sj + 1)].fill(0.0);
            self.var[nn * sj..nn * (sj + 1)].fill(f32::INFINITY);
        }
        self.origin = new;
    }

    /// Process noise: `v <- v + q_time dt + q_motion travelled` for known cells while
    /// the rover moves (`travelled > 0`; at rest nothing is added); cells whose variance
    /// exceeds `max_variance` become unknown. Negative or non-finite inputs count as 0.
    pub fn predict(&mut self, dt_s: f64, travelled_m: f64) {
        let dt = if dt_s.is_finite() { dt_s.max(0.0) } else { 0.0 };
        let d = if travelled_m.is_finite() {
            travelled_m.max(0.0)
        } else {
            0.0
        };
        if d <= 0.0 {
            return;
        }
        let q = (self.cfg.q_time * dt + self.cfg.q_motion * d) as f32;
        let vmax = self.cfg.max_variance as f32;
        for (v, m) in self.var.iter_mut().zip(self.mean.iter_mut()) {
            if v.is_finite() {
                *v += q;
                if *v > vmax {
                    *v = f32::INFINITY;
                    *m = 0.0;
                }
            }
        }
    }

    /// Fuses one measurement (see the module documentation). Returns whether it fell in
    /// the window and was finite.
    pub fn fuse(&mut self, m: &HeightMeasurement) -> bool {
        if !(m.z.is_finite() && m.variance.is_finite() && m.variance >= 0.0) {
            return false;
        }
        let Some((ix, iy)) = self.cell_of(m.x, m.y) else {
            return false;
        };
        let s = self.slot(ix, iy);
        let r = m.variance.max(self.cfg.min_variance);
        let v = self.var[s] as f64;
        let mean = self.mean[s] as f64;
        let (new_m, new_v) = if !v.is_finite() {
            (m.z, r)
        } else {
            let innov = m.z - mean;
            let s2 = v + r;
            if innov * innov <= self.cfg.mahalanobis_gate * self.cfg.mahalanobis_gate * s2 {
                let k = v / s2;
                (mean + k * innov, v * r / s2)
            } else if innov > 0.0 {
                (m.z, r)
            } else {
                (mean, v + self.cfg.multi_height_noise)
            }
        };
        let new_v = new_v.max(self.cfg.min_variance);
        if new_v > self.cfg.max_variance {
            self.mean[s] = 0.0;
            self.var[s] = f32::INFINITY;
        } else {
            self.mean[s] = new_m as f32;
            self.var[s] = new_v as f32;
        }
        true
    }

    /// Fuses many measurements in order; returns how many fell in the window.
    pub fn fuse_all(&mut self, ms: &[HeightMeasurement]) -> usize {
        ms.iter().filter(|m| self.fuse(m)).count()
    }

    /// Fuses a proprioceptive prior for the ground under the rover: every window cell whose
    /// centre is within `radius` of `(x, y)` gets a measurement `height` with `variance`.
    /// (The range sensor cannot see under the rover; the wheels/feet know that ground.)
    pub fn fuse_footprint(&mut self, x: f64, y: f64, radius: f64, height: f64, variance: f64) {
        if !(x.is_finite() && y.is_finite() && radius.is_finite() && radius >= 0.0) {
            return;
        }
        let r = self.cfg.resolution;
        let k = (radius / r).ceil() as i64 + 1;
        let g = self.world_cell(x, y);
        for dj in -k..=k {
            for di in -k..=k {
                let cx = (g[0] + di) as f64 * r + 0.5 * r;
                let cy = (g[1] + dj) as f64 * r + 0.5 * r;
                if (cx - x).hypot(cy - y) <= radius {
                    self.fuse(&HeightMeasurement {
                        x: cx,
                        y: cy,
                        z: height,
                        variance,
                    });
                }
            }
        }
    }

    /// A prior for the still-unknown cells under the rover (within `radius` of `(x, y)`),
    /// which the range sensor cannot see; measured cells are never overridden.
    ///
    /// The prior is the least-squares plane through the known cells within
    /// `radius + PRIOR_RING` of `(x, y)` (the ground the sensor sees around the rover),
    /// if there are at least 6 of them spread in both axes: each unknown footprint cell
    /// gets the plane's height at its centre and variance `variance + RSS / (W - 3)` (the
    /// fit's residual variance). Otherwise every unknown footprint cell gets `height` and
    /// `variance`. A plane, not one height, so that sloped ground is not flattened into a
    /// step at the footprint's edge.
    pub fn prior_footprint(&mut self, x: f64, y: f64, radius: f64, height: f64, variance: f64) {
        if !(x.is_finite()
            && y.is_finite()
            && radius.is_finite()
            && radius >= 0.0
            && height.is_finite()
            && variance.is_finite()
            && variance >= 0.0)
        {
            return;
        }
        let r = self.cfg.resolution;
        let outer = radius + PRIOR_RING;
        let k = (outer / r).ceil() as i64 + 1;
        let g = self.world_cell(x, y);
        // Plane fit z = a + b dx + c dy over known cells within `outer`.
        let mut s = [0.0f64; 9]; // w, x, y, xx, yy, xy, z, xz, yz
        let mut szz = 0.0;
        let mut targets = Vec::new();
        for dj in -k..=k {
            for di in -k..=k {
                let cx = (g[0] + di) as f64 * r + 0.5 * r;
                let cy = (g[1] + dj) as f64 * r + 0.5 * r;
                let d = (cx - x).hypot(cy - y);
                let Some((ix, iy)) = self.cell_of(cx, cy) else {
                    continue;
                };
                match self.cell(ix, iy) {
                    Some(b) if d <= outer => {
                        let (u, v, z) = (cx - x, cy - y, b.mean as f64);
                        for (acc, e) in
                            s.iter_mut()
                                .zip([1.0, u, v, u * u, v * v, u * v, z, u * z, v * z])
                        {
                            *acc += e;
                        }
                        szz += z * z;
                    }
                    None if d <= radius => targets.push((ix, iy, cx - x, cy - y)),
                    _ => {}
                }
            }
        }
        let w = s[0];
        let plane = if w >= 6.0 {
            let (mx, my, mz) = (s[1] / w, s[2] / w, s[6] / w);
            let sxx = s[3] - w * mx * mx;
            let syy = s[4] - w * my * my;
            let sxy = s[5] - w * mx * my;
            let sxz = s[7] - w * mx * mz;
            let syz = s[8] - w * my * mz;
            let det = sxx * syy - sxy * sxy;
            if sxx > 0.0 && syy > 0.0 && det > 1e-6 * sxx * syy {
                let b = (syy * sxz - sxy * syz) / det;
                let c = (sxx * syz - sxy * sxz) / det;
                let rss = (szz - w * mz * mz - b * sxz - c * syz).max(0.0);
                Some((mx, my, mz, b, c, rss / (w - 3.0)))
            } else {
                None
            }
        } else {
            None
        };
        for (ix, iy, u, v) in targets {
            let (z, var) = match plane {
                Some((mx, my, mz, b, c, rv)) => (mz + b * (u - mx) + c * (v - my), variance + rv),
                None => (height, variance),
            };
            self.set_cell(
                ix,
                iy,
                Some(CellBelief {
                    mean: z as f32,
                    variance: var as f32,
                }),
            );
        }
    }

    /// Copies the window into contiguous row-major layers (`index = ix + n iy`): heights
    /// and variances (`+inf` = unknown). The buffers are resized to `n * n`.
    pub fn copy_window(&self, mean: &mut Vec<f32>, var: &mut Vec<f32>) {
        let n = self.cfg.cells;
        mean.resize(n * n, 0.0);
        var.resize(n * n, f32::INFINITY);
        let nn = n as i64;
        // Column wrap point: window column ix maps to slot (origin_i + ix) mod n.
        let s0 = self.origin[0].rem_euclid(nn) as usize;
        let first = n - s0; // window columns 0..first map to slots s0..n
        for iy in 0..n {
            let sj = (self.origin[1] + iy as i64).rem_euclid(nn) as usize;
            let src = n * sj;
            let dst = n * iy;
            mean[dst..dst + first].copy_from_slice(&self.mean[src + s0..src + n]);
            mean[dst + first..dst + n].copy_from_slice(&self.mean[src..src + s0]);
            var[dst..dst + first].copy_from_slice(&self.var[src + s0..src + n]);
            var[dst + first..dst + n].copy_from_slice(&self.var[src..src + s0]);
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn map() -> ElevationMap {
        ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap()
    }

    #[test]
    fn starts_unknown_and_centred() {
        let m = map();
        assert_eq!(m.known_count(), 0);
        assert_eq!(m.cell_of(0.01, 0.01), Some((50, 50)));
        let c = m.cell_center(50, 50);
        assert!((c[0] - 0.05).abs() < 1e-12 && (c[1] - 0.05).abs() < 1e-12);
        assert_eq!(m.cell_of(5.01, 0.0), None);
        assert_eq!(m.cell_of(f64::NAN, 0.0), None);
    }

    #[test]
    fn bad_config_names_field() {
        let cfg = ElevationMapConfig {
            resolution: -1.0,
            ..Default::default()
        };
        let e = ElevationMap::new(cfg, 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("resolution"), "{e}");
    }

    #[test]
    fn fusion_reduces_variance_and_averages() {
        let mut m = map();
        let meas = |z| HeightMeasurement {
            x: 1.03,
            y: -0.52,
            z,
            variance: 0.01,
        };
        assert!(m.fuse(&meas(0.10)));
        let b1 = m.at(1.03, -0.52).unwrap();
        assert!((b1.variance - 0.01).abs() < 1e-7);
        assert!(m.fuse(&meas(0.20)));
        let b2 = m.at(1.03, -0.52).unwrap();
        assert!((b2.variance - 0.005).abs() < 1e-7, "{b2:?}");
        assert!((b2.mean - 0.15).abs() < 1e-6);
        for _ in 0..8 {
            m.fuse(&meas(0.15));
        }
        let b3 = m.at(1.03, -0.52).unwrap();
        assert!((b3.variance - 0.001).abs() < 1e-6, "{b3:?}");
    }

    #[test]
    fn higher_outlier_replaces_lower_is_ignored() {
        let mut m = map();
        let meas = |z| HeightMeasurement {
            x: 0.0,
            y: 0.0,
            z,
            variance: 1e-4,
        };
        m.fuse(&meas(0.0));
        m.fuse(&meas(0.5));
        assert!((m.at(0.0, 0.0).unwrap().mean - 0.5).abs() < 1e-6);
        m.fuse(&meas(0.0));
        let b = m.at(0.0, 0.0).unwrap();
        assert!((b.mean - 0.5).abs() < 1e-6);
        assert!(b.variance > 1e-4);
    }

    #[test]
    fn recenter_keeps_overlap_and_clears_the_rest() {
        let mut m = map();
        // Known cells at world (1.05, 0.05) and (-4.95, 0.05).
        for x in [1.05, -4.95] {
            m.fuse(&HeightMeasurement {
                x,
                y: 0.05,
                z: 0.3,
                variance: 1e-3,
            });
        }
        assert_eq!(m.known_count(), 2);
        m.recenter(1.0, 0.0);
        assert_eq!(m.known_count(), 1);
        assert!((m.at(1.05, 0.05).unwrap().mean - 0.3).abs() < 1e-6);
        assert_eq!(m.at(-4.95, 0.05), None);
        assert_eq!(m.cell_of(1.01, 0.01), Some((50, 50)));
        // Newly entered cells are unknown even though their slots were reused.
        let mut mean = Vec::new();
        let mut var = Vec::new();
        m.copy_window(&mut mean, &mut var);
        let (ix, iy) = m.cell_of(1.05, 0.05).unwrap();
        assert!((mean[ix + 100 * iy] - 0.3).abs() < 1e-6);
        assert_eq!(var.iter().filter(|v| v.is_finite()).count(), 1);
        // Negative move and a jump beyond the window.
        m.recenter(-3.0, -2.0);
        assert!(m.at(1.05, 0.05).is_some());
        m.recenter(50.0, 0.0);
        assert_eq!(m.known_count(), 0);
    }

    #[test]
    fn copy_window_matches_cell_accessor_after_shifts() {
        let mut m = map();
        for k in 0..200 {
            let x = -4.9 + 0.049 * k as f64;
            let y = 4.9 - 0.031 * k as f64;
            m.fuse(&HeightMeasurement {
                x,
                y,
                z: k as f64 * 0.01,
                variance: 1e-3,
            });
        }
        m.recenter(2.37, -1.41);
        m.recenter(0.73, -3.02);
        let mut mean = Vec::new();
        let mut var = Vec::new();
        m.copy_window(&mut mean, &mut var);
        for iy in 0..100 {
            for ix in 0..100 {
                let i = ix + 100 * iy;
                match m.cell(ix, iy) {
                    Some(b) => {
                        assert_eq!(b.mean, mean[i]);
                        assert_eq!(b.variance, var[i]);
                    }
                    None => assert!(var[i].is_infinite()),
                }
            }
        }
        assert!(m.known_count() > 0);
    }

    #[test]
    fn process_noise_grows_variance_and_forgets() {
        let mut m = map();
        m.fuse(&HeightMeasurement {
            x: 0.0,
            y: 0.0,
            z: 0.1,
            variance: 1e-3,
        });
        m.predict(1.0, 2.0);
        let v = m.at(0.0, 0.0).unwrap().variance as f64;
        assert!((v - (1e-3 + 1e-5 + 2e-4)).abs() < 1e-7, "{v}");
        // At rest (nothing driven) time adds no drift.
        m.predict(1000.0, 0.0);
        assert_eq!(m.at(0.0, 0.0).unwrap().variance as f64, v);
        m.predict(0.0, 5000.0);
        assert_eq!(m.at(0.0, 0.0), None);
    }

    #[test]
    fn footprint_prior_marks_cells_under_rover() {
        let mut m = map();
        m.fuse_footprint(0.0, 0.0, 0.3, 0.0, 1e-4);
        assert!(m.at(0.0, 0.0).is_some());
        assert!(m.at(0.2, 0.0).is_some());
        assert!(m.at(0.5, 0.0).is_none());
        // The prior variant leaves measured cells alone.
        let mut m = map();
        m.fuse(&HeightMeasurement {
            x: 0.15,
            y: 0.05,
            z: 0.07,
            variance: 1e-4,
        });
        m.prior_footprint(0.0, 0.0, 0.3, 0.0, 4e-4);
        assert!((m.at(0.15, 0.05).unwrap().mean - 0.07).abs() < 1e-6);
        assert!((m.at(0.05, 0.05).unwrap().variance - 4e-4).abs() < 1e-9);
        // With measured ground around the footprint, the prior follows its plane.
        let mut m = map();
        for iy in 0..100 {
            for ix in 0..100 {
                let c = m.cell_center(ix, iy);
                let d = c[0].hypot(c[1]);
                if d > 0.35 && d < 0.7 {
                    m.fuse(&HeightMeasurement {
                        x: c[0],
                        y: c[1],
                        z: 1.0 + 0.2 * c[0] - 0.1 * c[1],
                        variance: 1e-6,
                    });
                }
            }
        }
        m.prior_footprint(0.0, 0.0, 0.35, 5.0, 2.5e-5);
        let b = m.at(0.25, -0.15).unwrap();
        let want = 1.0 + 0.2 * 0.25 + 0.1 * 0.15;
        assert!((b.mean as f64 - want).abs() < 1e-3, "{b:?} vs {want}");
        assert!(b.variance < 3e-5);
    }
}
