//! `c_risk` of rover-frame trajectories over a [`RiskMap`]: the implementation of
//! [`RiskConstraint`] that the guidance sampler consumes.
//!
//! A trajectory is `N_u` waypoints `p_1..p_N` in the rover frame at planning time; the
//! segments are `p_0 p_1, ..., p_{N-1} p_N` with `p_0` the origin. Each segment is sampled
//! at `m = max(1, ceil(L / h))` equal steps, `h = res / 2` ([`RiskMap::sample_spacing`];
//! a segment longer than `1.5 n res` has an end outside the map and is `+inf` in the exact
//! version, and the smooth version caps `m` at `ceil(1.5 n res / h)`),
//! giving points `q = (1 - t) p_{k-1} + t p_k`, `t = j / m`, `j = 1..=m` (and `j = 0` for
//! the first segment, i.e. the origin itself), mapped to the world with the planning pose.
//! (The code maps each segment's ends to grid coordinates and interpolates there: the same
//! points up to rounding. [`crate::testing::plain_c_risk`] samples this definition
//! literally, and the tests hold `c_risk` to its values bit for bit.)
//!
//! - exact: `c_risk(u) = max_q D(cell(q)) - gamma`, `D` the footprint-dilated CVaR map
//!   (nearest cell). By the dilation bound (see [`super::risk_map`]) this is at least the
//!   CVaR of every cell whose centre lies in the footprint swept along the trajectory,
//!   minus gamma. Any point outside the map, any non-finite waypoint or map value gives
//!   `+inf`.
//! - decisions: `c_risk_or_unsafe` stops at the first sample above gamma (far samples
//!   first) and has `c_risk`'s value when safe; `c_risk_bound` decides the same way but
//!   passes a segment without visiting its samples when the blocks of
//!   [`RiskMap::block_max`] under it are within gamma (its value is then an upper bound).
//! - smooth: `c_smooth(u) = tau ln sum_q exp(B(q) / tau) - gamma`, `B` the bilinear
//!   interpolation of `D` between cell centres ([`RiskMap::dilated_bilinear`], values
//!   capped at [`super::risk_map::SMOOTH_CAP`], with a penalty of
//!   [`super::risk_map::OUTSIDE_SLOPE`] per metre beyond the map). The log-sum-exp lies in
//!   `[max_q B, max_q B + tau ln N]` (`N` samples). Default temperature
//!   `tau = DEFAULT_TEMPERATURE = 0.02` (cost units): with 8 segments of 16 samples
//!   (`N = 129`) the soft maximum exceeds the hard one by at most `0.02 ln 129 = 0.097`.
//!   The smooth version samples each segment at `max(SMOOTH_MIN_STEPS, m)` steps (16:
//!   constant, hence continuous in the waypoints, for segments up to 0.8 m at 0.1 m
//!   cells; longer segments change their count in steps).
//!   Gradient: `dc/dp_k = sum_q w_q dB/dq * dq/dp_k`, `w_q` the softmax weights,
//!   `dq/dp_k = t` for the segment ending at `p_k`, `1 - t` for the one starting there,
//!   rotated from world to rover frame (`dB/dq_rover = R(yaw)^T dB/dq_world`).

use crate::constraint::RiskConstraint;
use vehicle::Pose2;

use super::risk_map::{BLOCK, RiskMap};

/// Fewest samples per segment in the smooth surrogate: the sample count is
/// `max(SMOOTH_MIN_STEPS, ceil(L / h))`, constant (so the surrogate is continuous in the
/// waypoints) for segments up to `SMOOTH_MIN_STEPS * h` = 0.8 m at 0.1 m cells.
pub const SMOOTH_MIN_STEPS: usize = 16;

/// Default soft-maximum temperature (cost units).
pub const DEFAULT_TEMPERATURE: f32 = 0.02;

/// A risk constraint for trajectories planned from `pose` over `map` with threshold gamma.
#[derive(Debug, Clone, Copy)]
pub struct TrajectoryRisk<'a> {
    map: &'a RiskMap,
    pose: Pose2,
    gamma: f32,
    temperature: f32,
    sin: f64,
    cos: f64,
}

impl<'a> TrajectoryRisk<'a> {
    /// `pose`: the rover's world pose at planning time; `gamma`: the risk threshold.
    pub fn new(map: &'a RiskMap, pose: Pose2, gamma: f32) -> Self {
        let (sin, cos) = pose.yaw.sin_cos();
        Self {
            map,
            pose,
            gamma,
            temperature: DEFAULT_TEMPERATURE,
            sin,
            cos,
        }
    }

    /// Sets the soft-maximum temperature (values `<= 0` or non-finite keep the default).
    pub fn with_temperature(mut self, tau: f32) -> Self {
        if tau.is_finite() && tau > 0.0 {
            self.temperature = tau;
        }
        self
    }

    /// The risk map.
    pub fn map(&self) -> &RiskMap {
        self.map
    }

    /// Planning pose.
    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// Threshold gamma.
    pub fn gamma(&self) -> f32 {
        self.gamma
    }

    /// Soft-maximum temperature.
    pub fn temperature(&self) -> f32 {
        self.temperature
    }

    fn world_point(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.pose.x + self.cos * p[0] - self.sin * p[1],
            self.pose.y + self.sin * p[0] + self.cos * p[1],
        ]
    }

    /// Length of the segment `a -> b` (rover frame), metres.
    fn length(a: [f64; 2], b: [f64; 2]) -> f64 {
        (b[0] - a[0]).hypot(b[1] - a[1])
    }

    /// Sample steps of a segment, `max(1, ceil(L / h))`, capped at `max_steps` (a segment
    /// longer than `1.5 n res` cannot have both ends in the map).
    fn steps(&self, a: [f64; 2], b: [f64; 2]) -> usize {
        self.steps_of_length(Self::length(a, b))
    }

    /// [`Self::steps`] of a segment of length `len`.
    fn steps_of_length(&self, len: f64) -> usize {
        let h = self.map.sample_spacing();
        let q = len / h;
        if !q.is_finite() {
            return 1;
        }
        let s = crate::num::ceil(q);
        if s >= 1.0 {
            (s as usize).min(self.max_steps())
        } else {
            1
        }
    }

    /// `ceil(1.5 n res / h)`: more steps than any segment inside the map needs.
    fn max_steps(&self) -> usize {
        let span = 1.5 * self.map.cells() as f64 * self.map.resolution();
        (crate::num::ceil(span / self.map.sample_spacing()) as usize).max(1)
    }

    /// Whether a segment of length `len` is too long to lie in the map (then it has an
    /// end outside).
    fn too_long(&self, len: f64) -> bool {
        let span = 1.5 * self.map.cells() as f64 * self.map.resolution();
        len.is_nan() || len > span
    }

    /// A rover-frame point in grid coordinates: cells from the map's corner, so that the
    /// point lies in cell `(floor(g0), floor(g1))` (as [`RiskMap::cell_of`] finds it).
    #[inline]
    fn grid_point(&self, p: [f64; 2]) -> [f64; 2] {
        let w = self.world_point(p);
        let c = self.map.corner();
        let res = self.map.resolution();
        [(w[0] - c[0]) / res, (w[1] - c[1]) / res]
    }

    /// A segment end: the rover-frame point and its grid point, computed once for the
    /// two segments that share it.
    fn end(&self, p: [f64; 2]) -> End {
        End {
            p,
            g: self.grid_point(p),
        }
    }

    /// The dilated CVaR at grid point `g` (`+inf` outside the map or non-finite).
    #[inline]
    fn value_at_grid(&self, g: [f64; 2]) -> f32 {
        if !(g[0].is_finite() && g[1].is_finite()) {
            return f32::INFINITY;
        }
        let (fx, fy) = (crate::num::floor(g[0]), crate::num::floor(g[1]));
        let n = self.map.cells();
        if fx >= 0.0 && fy >= 0.0 && fx < n as f64 && fy < n as f64 {
            self.map.dilated()[fx as usize + n * fy as usize]
        } else {
            f32::INFINITY
        }
    }

    /// The dilated CVaR at the point `t` of a segment from grid point `g0` to `g1`
    /// (`t = j / m` for sample `j` of `m`): the one formula every order of visiting the
    /// samples uses, so that each sample has the same value whichever way it is reached.
    /// The ends are mapped to the grid once per segment and the samples interpolated
    /// there (no division per sample); the points are those of the module's definition
    /// up to rounding.
    #[inline]
    fn sample_at(&self, g0: [f64; 2], g1: [f64; 2], t: f64) -> f32 {
        self.value_at_grid([g0[0] + t * (g1[0] - g0[0]), g0[1] + t * (g1[1] - g0[1])])
    }

    /// Largest dilated CVaR over segment `a -> b` (rover frame), including `a` if
    /// `with_start`; `+inf` if any sample is outside the map or non-finite.
    fn segment_max(&self, a: End, b: End, with_start: bool) -> f32 {
        self.segment_max_until(a, b, with_start, f32::INFINITY)
    }

    /// [`Self::segment_max`], stopping at the first sample above `limit` (then it
    /// returns that sample's value, which is above `limit`).
    fn segment_max_until(&self, a: End, b: End, with_start: bool, limit: f32) -> f32 {
        let len = Self::length(a.p, b.p);
        if self.too_long(len) {
            return f32::INFINITY;
        }
        let m = self.steps_of_length(len);
        let (g0, g1) = (a.g, b.g);
        let mut best = f32::NEG_INFINITY;
        let j0 = if with_start { 0 } else { 1 };
        for j in j0..=m {
            let d = self.sample_at(g0, g1, j as f64 / m as f64);
            if d.is_nan() {
                return f32::INFINITY;
            }
            best = best.max(d);
            if best > limit {
                return best;
            }
        }
        best
    }

    /// `max` over the segments of `waypoints` (from the origin) of their largest
    /// dilated CVaR, stopping once it exceeds `limit`; `None` for a non-finite waypoint
    /// (reached before stopping). With `limit = +inf` this is the exact maximum; with a
    /// finite one the result is the same whenever it is at most `limit`.
    fn max_until(&self, waypoints: &[[f32; 2]], limit: f32) -> Option<f32> {
        if waypoints.is_empty() {
            let origin = self.end([0.0, 0.0]);
            return Some(self.segment_max_until(origin, origin, true, limit));
        }
        let mut prev = self.end([0.0, 0.0]);
        let mut m = f32::NEG_INFINITY;
        for (k, p) in waypoints.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return None;
            }
            let p = self.end([p[0] as f64, p[1] as f64]);
            m = m.max(self.segment_max_until(prev, p, k == 0, limit));
            if m > limit {
                return Some(m);
            }
            prev = p;
        }
        Some(m)
    }

    /// The largest [`RiskMap::block_max`] over the blocks that the box of grid points `g0`
    /// and `g1` touches (widened by [`BOX_MARGIN`]): at least the value of every sample of
    /// the segment between them. `None` when the box leaves the map (then the samples
    /// decide).
    #[inline]
    fn block_bound(&self, g0: [f64; 2], g1: [f64; 2]) -> Option<f32> {
        let n = self.map.cells() as f64;
        let lo = [g0[0].min(g1[0]) - BOX_MARGIN, g0[1].min(g1[1]) - BOX_MARGIN];
        let hi = [g0[0].max(g1[0]) + BOX_MARGIN, g0[1].max(g1[1]) + BOX_MARGIN];
        // Also false for NaN.
        if !(lo[0] >= 0.0 && lo[1] >= 0.0 && hi[0] < n && hi[1] < n) {
            return None;
        }
        let block = |v: f64| crate::num::floor(v) as usize / BLOCK;
        let (bx0, bx1) = (block(lo[0]), block(hi[0]));
        let (by0, by1) = (block(lo[1]), block(hi[1]));
        let nb = self.map.blocks_per_side();
        let blocks = self.map.block_max();
        let mut b = f32::NEG_INFINITY;
        for by in by0..=by1 {
            for &v in &blocks[nb * by + bx0..=nb * by + bx1] {
                b = b.max(v);
            }
        }
        Some(b)
    }

    /// Safety decision with the far samples first: the same samples as
    /// [`Self::max_until`] (the same formula, [`Self::sample_at`]), visited in another
    /// order, stopping at the first above `limit`. First the end of every segment, the
    /// last waypoint first (an unsafe proposal usually runs into its hazard ahead), and
    /// the origin; then the inside of each segment, the last segment first. When the
    /// trajectory is within `limit` every sample is visited, so the maximum is
    /// [`Self::max_until`]'s exactly; otherwise the value returned is above `limit`, as
    /// there. `None` for a non-finite waypoint. Trajectories of more than
    /// [`FAR_FIRST_MAX`] waypoints go in order.
    ///
    /// The ends need no segment length: sample `m` of `m` is at `t = 1` and sample 0 at
    /// `t = 0` whatever `m` is. A segment's length (and its step count) is computed only
    /// when its inside is visited, that is once every end is inside the map and within
    /// `limit`; two points inside the map are at most `sqrt(2) n res` apart, so no such
    /// segment is "too long" (checked all the same).
    ///
    /// With `exact` false (a decision only), a segment whose samples all lie in blocks of
    /// [`RiskMap::block_max`] within `limit` is not visited: it contributes the blocks'
    /// bound instead of its samples' maximum. The decision is the same (every sample is
    /// at most its block's maximum); a value within `limit` is then an upper bound of the
    /// exact one.
    fn max_until_far_first(&self, waypoints: &[[f32; 2]], limit: f32, exact: bool) -> Option<f32> {
        let k = waypoints.len();
        if k == 0 || k > FAR_FIRST_MAX {
            return self.max_until(waypoints, limit);
        }
        let mut ends = [self.end([0.0, 0.0]); FAR_FIRST_MAX + 1];
        for (e, p) in ends[1..].iter_mut().zip(waypoints) {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return None;
            }
            *e = self.end([p[0] as f64, p[1] as f64]);
        }
        let ends = &ends[..=k];
        let mut best = f32::NEG_INFINITY;
        let mut see = |d: f32| {
            best = best.max(if d.is_nan() { f32::INFINITY } else { d });
            best > limit
        };
        for s in ends.windows(2).rev() {
            if see(self.sample_at(s[0].g, s[1].g, 1.0)) {
                return Some(best);
            }
        }
        if see(self.sample_at(ends[0].g, ends[1].g, 0.0)) {
            return Some(best);
        }
        // Every end is inside the map here (outside is +inf, above any finite limit).
        for s in ends.windows(2).rev() {
            if !exact
                && let Some(b) = self.block_bound(s[0].g, s[1].g)
                && b <= limit
            {
                // Every sample of the segment is within `b`, so within `limit` (`see` is
                // false: `best` stays within it).
                see(b);
                continue;
            }
            let len = Self::length(s[0].p, s[1].p);
            if self.too_long(len) {
                return Some(f32::INFINITY);
            }
            let m = self.steps_of_length(len);
            for j in 1..m {
                if see(self.sample_at(s[0].g, s[1].g, j as f64 / m as f64)) {
                    return Some(best);
                }
            }
        }
        Some(best)
    }

    /// `c_risk_or_unsafe` (`exact`) or `c_risk_bound`: the far-first decision at gamma.
    fn decide(&self, waypoints: &[[f32; 2]], exact: bool) -> f32 {
        if !self.gamma.is_finite() {
            return f32::INFINITY;
        }
        let Some(m) = self.max_until_far_first(waypoints, self.gamma, exact) else {
            return f32::INFINITY;
        };
        let c = m - self.gamma;
        if c.is_finite() { c } else { f32::INFINITY }
    }
}

/// Margin, in cells, by which [`TrajectoryRisk::block_bound`] widens a segment's box: a
/// sample `g0 + t (g1 - g0)` may lie a few ulps outside the box of its ends, and a cell
/// more is harmless (the bound only grows).
const BOX_MARGIN: f64 = 1e-6;

/// A segment end in the rover frame (`p`) and in grid coordinates (`g`).
#[derive(Debug, Clone, Copy)]
struct End {
    p: [f64; 2],
    g: [f64; 2],
}

/// Most waypoints [`TrajectoryRisk::max_until_far_first`] reorders (the policy's horizon
/// is 8).
const FAR_FIRST_MAX: usize = 32;

impl RiskConstraint for TrajectoryRisk<'_> {
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32 {
        if !self.gamma.is_finite() {
            return f32::INFINITY;
        }
        let Some(m) = self.max_until(waypoints, f32::INFINITY) else {
            return f32::INFINITY;
        };
        let c = m - self.gamma;
        if c.is_finite() { c } else { f32::INFINITY }
    }

    fn c_risk_or_unsafe(&self, waypoints: &[[f32; 2]]) -> f32 {
        // Stop at the first sample above gamma, looking far first: the trajectory is
        // unsafe whatever follows. Below it every sample was seen, so the value is
        // `c_risk`'s.
        self.decide(waypoints, true)
    }

    fn c_risk_bound(&self, waypoints: &[[f32; 2]]) -> f32 {
        // As `c_risk_or_unsafe`, but a segment inside blocks within gamma is not visited.
        self.decide(waypoints, false)
    }

    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        for g in grad.iter_mut() {
            *g = [0.0, 0.0];
        }
        if !self.gamma.is_finite()
            || waypoints
                .iter()
                .any(|p| !(p[0].is_finite() && p[1].is_finite()))
        {
            return f32::INFINITY;
        }
        let tau = self.temperature as f64;
        // Samples: (value, d value / d q in the rover frame, segment k, t).
        let mut samples: Vec<(f64, [f64; 2], usize, f64)> = Vec::new();
        let mut prev = [0.0f64, 0.0];
        let pts: Vec<[f64; 2]> = if waypoints.is_empty() {
            vec![[0.0, 0.0]]
        } else {
            waypoints
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64])
                .collect()
        };
        for (k, &p) in pts.iter().enumerate() {
            let m = self.steps(prev, p).max(SMOOTH_MIN_STEPS);
            let j0 = if k == 0 { 0 } else { 1 };
            for j in j0..=m {
                let t = j as f64 / m as f64;
                let q = [
                    prev[0] + t * (p[0] - prev[0]),
                    prev[1] + t * (p[1] - prev[1]),
                ];
                let w = self.world_point(q);
                let (v, gw) = self.map.dilated_bilinear(w[0], w[1]);
                let (gx, gy) = (gw[0] as f64, gw[1] as f64);
                // World gradient -> rover frame: R^T g.
                let gl = [
                    self.cos * gx + self.sin * gy,
                    -self.sin * gx + self.cos * gy,
                ];
                samples.push((v as f64, gl, k, t));
            }
            prev = p;
        }
        let vmax = samples
            .iter()
            .map(|s| s.0)
            .fold(f64::NEG_INFINITY, f64::max);
        if !vmax.is_finite() {
            return f32::INFINITY;
        }
        let mut z = 0.0;
        for s in &samples {
            z += ((s.0 - vmax) / tau).exp();
        }
        let value = vmax + tau * z.ln() - self.gamma as f64;
        if !waypoints.is_empty() {
            let mut acc = vec![[0.0f64; 2]; pts.len()];
            for &(v, gl, k, t) in &samples {
                let wq = ((v - vmax) / tau).exp() / z;
                acc[k][0] += wq * t * gl[0];
                acc[k][1] += wq * t * gl[1];
                if k > 0 {
                    acc[k - 1][0] += wq * (1.0 - t) * gl[0];
                    acc[k - 1][1] += wq * (1.0 - t) * gl[1];
                }
            }
            for (g, a) in grad.iter_mut().zip(&acc) {
                *g = [a[0] as f32, a[1] as f32];
            }
        }
        if value.is_finite() {
            value as f32
        } else {
            f32::INFINITY
        }
    }

    fn first_unsafe(&self, waypoints: &[[f32; 2]]) -> Option<usize> {
        if !self.gamma.is_finite() {
            return Some(0);
        }
        let mut prev = self.end([0.0, 0.0]);
        for (k, p) in waypoints.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Some(k);
            }
            let p = self.end([p[0] as f64, p[1] as f64]);
            let c = self.segment_max(prev, p, k == 0) - self.gamma;
            if c.is_nan() || c > 0.0 {
                return Some(k);
            }
            prev = p;
        }
        None
    }
}
