//! Synthetic risk constraints for tests, benchmarks and examples.
//!
//! These are simple, exactly known stand-ins for System 2 (the real one is
//! [`risk`]): forbidden discs, half-planes, an interval of the x axis (the 1-D
//! example) and a grid risk map with a disc footprint. Each follows the
//! [`RiskConstraint`] contract: the trajectory is swept from the origin through every
//! waypoint, `<= 0` is safe, non-finite input or values give `+inf`.

use rand::Rng;

use risk::constraint::RiskConstraint;

/// Temperature (metres, or risk units for the grid) of the soft maximum of the smooth
/// surrogates: `smax(x) = tau * ln(sum exp(x_i / tau))`.
pub const SOFTMAX_TEMPERATURE: f32 = 0.05;

fn finite(waypoints: &[[f32; 2]]) -> bool {
    waypoints
        .iter()
        .all(|p| p[0].is_finite() && p[1].is_finite())
}

/// Soft maximum of `values` with temperature `tau`, and its weights (softmax) in `w`.
fn soft_max(values: &[f32], tau: f32, w: &mut Vec<f32>) -> f32 {
    let m = values.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    w.clear();
    let mut z = 0.0;
    for v in values {
        let e = ((v - m) / tau).exp();
        w.push(e);
        z += e;
    }
    for x in w.iter_mut() {
        *x /= z;
    }
    m + tau * z.ln()
}

/// Closest point parameter of `c` on segment `a -> b` and the distance.
fn segment_distance(a: [f32; 2], b: [f32; 2], c: [f32; 2]) -> (f32, [f32; 2], f32) {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let s = if len2 > 0.0 {
        (((c[0] - a[0]) * ab[0] + (c[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + s * ab[0], a[1] + s * ab[1]];
    let d = ((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2)).sqrt();
    (s, q, d)
}

/// Forbidden discs: the swept disc footprint (radius `footprint`) must not overlap any
/// disc. `c_risk = max(-1, max_{segment, disc} (r_j + footprint - dist(segment, c_j)))`
/// in metres of penetration (floored at -1 m so that a map without discs stays finite).
#[derive(Debug, Clone, PartialEq)]
pub struct DiscObstacles {
    /// `(centre, radius)` of each forbidden disc, metres, rover frame.
    pub discs: Vec<([f32; 2], f32)>,
    /// Footprint radius of the rover, metres.
    pub footprint: f32,
}

/// Floor of [`DiscObstacles`]' and [`HalfPlanes`]' values.
pub const VALUE_FLOOR: f32 = -1.0;

impl RiskConstraint for DiscObstacles {
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32 {
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let mut c = VALUE_FLOOR;
        let mut prev = [0.0f32; 2];
        for p in waypoints.iter().copied() {
            for (centre, r) in &self.discs {
                let (_, _, d) = segment_distance(prev, p, *centre);
                c = c.max(r + self.footprint - d);
            }
            prev = p;
        }
        if waypoints.is_empty() {
            for (centre, r) in &self.discs {
                c = c.max(r + self.footprint - (centre[0].hypot(centre[1])));
            }
        }
        c
    }

    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        grad.fill([0.0; 2]);
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        // Terms: (value, segment index, s, unit vector (q - c)/d).
        let mut values = vec![VALUE_FLOOR];
        let mut terms = vec![None];
        let mut prev = [0.0f32; 2];
        for (i, p) in waypoints.iter().copied().enumerate() {
            for (centre, r) in &self.discs {
                let (s, q, d) = segment_distance(prev, p, *centre);
                let dir = if d > 1e-9 {
                    [(q[0] - centre[0]) / d, (q[1] - centre[1]) / d]
                } else {
                    [0.0; 2]
                };
                values.push(r + self.footprint - d);
                terms.push(Some((i, s, dir)));
            }
            prev = p;
        }
        let mut w = Vec::new();
        let v = soft_max(&values, SOFTMAX_TEMPERATURE, &mut w);
        for (wt, term) in w.iter().zip(&terms) {
            if let Some((i, s, dir)) = term {
                // d(value)/d(end) = -s dir; d(value)/d(start) = -(1-s) dir.
                grad[*i][0] -= wt * s * dir[0];
                grad[*i][1] -= wt * s * dir[1];
                if *i > 0 {
                    grad[i - 1][0] -= wt * (1.0 - s) * dir[0];
                    grad[i - 1][1] -= wt * (1.0 - s) * dir[1];
                }
            }
        }
        v
    }
}

/// Forbidden half-planes `{p : n . p > b}` (n a unit normal), swept with a disc
/// footprint: `c_risk = max(-1, max_{vertex, plane} (n . p - b + footprint))` over the
/// origin and the waypoints (a linear function is largest at a polyline's vertices).
#[derive(Debug, Clone, PartialEq)]
pub struct HalfPlanes {
    /// `(unit normal, offset b)` of each plane.
    pub planes: Vec<([f32; 2], f32)>,
    /// Footprint radius, metres.
    pub footprint: f32,
}

impl RiskConstraint for HalfPlanes {
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32 {
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let mut c = VALUE_FLOOR;
        for (n, b) in &self.planes {
            c = c.max(self.footprint - b);
            for p in waypoints {
                c = c.max(n[0] * p[0] + n[1] * p[1] - b + self.footprint);
            }
        }
        c
    }

    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        grad.fill([0.0; 2]);
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let mut values = vec![VALUE_FLOOR];
        let mut terms = vec![None];
        for (n, b) in &self.planes {
            values.push(self.footprint - b);
            terms.push(None);
            for (i, p) in waypoints.iter().enumerate() {
                values.push(n[0] * p[0] + n[1] * p[1] - b + self.footprint);
                terms.push(Some((i, *n)));
            }
        }
        let mut w = Vec::new();
        let v = soft_max(&values, SOFTMAX_TEMPERATURE, &mut w);
        for (wt, term) in w.iter().zip(&terms) {
            if let Some((i, n)) = term {
                grad[*i][0] += wt * n[0];
                grad[*i][1] += wt * n[1];
            }
        }
        v
    }
}

/// The 1-D example's constraint: waypoint x coordinates must stay out of the open
/// interval `(lo, hi)`; y is ignored and nothing is swept (the 1-D rover "is" at x).
///
/// `c_risk = max(-1, max_h min(x_h - lo, hi - x_h))` (positive inside the interval).
/// Smooth surrogate (classifier guidance): a Gaussian bump of risk centred on the
/// interval, `c_s(x) = exp(-(x - m)^2 / (2 s^2)) - exp(-h^2 / (2 s^2))` with
/// `m = (lo + hi)/2`, `h = (hi - lo)/2` and `s = smooth_width` (so `c_s = 0` exactly at
/// the edges), taken at the waypoint with the largest bump.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnsafeInterval {
    /// Lower end, metres.
    pub lo: f32,
    /// Upper end, metres.
    pub hi: f32,
    /// Width `s` of the smooth surrogate's bump, metres (> 0).
    pub smooth_width: f32,
}

impl UnsafeInterval {
    /// Whether `x` is inside the unsafe interval (`c > 0`).
    pub fn contains(&self, x: f32) -> bool {
        !x.is_finite() || (x > self.lo && x < self.hi)
    }
}

impl RiskConstraint for UnsafeInterval {
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32 {
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        waypoints
            .iter()
            .map(|p| (p[0] - self.lo).min(self.hi - p[0]))
            .fold(VALUE_FLOOR, f32::max)
    }

    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        grad.fill([0.0; 2]);
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let m = 0.5 * (self.lo + self.hi);
        let h = 0.5 * (self.hi - self.lo);
        let w = self.smooth_width;
        let edge = (-0.5 * (h / w).powi(2)).exp();
        let mut best = (f32::NEG_INFINITY, 0usize, 0.0f32);
        for (i, p) in waypoints.iter().enumerate() {
            let z = (p[0] - m) / w;
            let bump = (-0.5 * z * z).exp();
            if bump > best.0 {
                best = (bump, i, -z / w * bump);
            }
        }
        if waypoints.is_empty() {
            return -edge;
        }
        grad[best.1][0] = best.2;
        best.0 - edge
    }
}

/// A grid risk map (a synthetic stand-in for System 2's CVaR map) with a disc footprint.
///
/// Cell `(ix, iy)` covers `[x0 + ix*res, x0 + (ix+1)*res) x [y0 + iy*res, ...)`. At
/// construction the map is dilated by the footprint: `D(cell) = max` of the cell values
/// whose centres lie within `footprint` of the cell's centre. Then
/// `c_risk = max over points along the swept path of D(cell of point) - gamma`, the
/// points spaced at most `res / 4` along each segment (from the origin), endpoints
/// included; a point off the map has unknown risk, `+inf`. NaN cell values count as
/// `+inf` (unknown). The smooth surrogate is the soft maximum (temperature
/// [`SOFTMAX_TEMPERATURE`]) of a bilinear interpolation of `D` blurred by a Gaussian of
/// `blur` cells, over the same points.
#[derive(Debug, Clone, PartialEq)]
pub struct GridRiskMap {
    width: usize,
    height: usize,
    res: f32,
    origin: [f32; 2],
    dilated: Vec<f32>,
    smooth: Vec<f32>,
    /// Risk threshold `gamma`.
    pub gamma: f32,
}

impl GridRiskMap {
    /// A map of `width x height` cells (`values` row-major, y rows), resolution `res`
    /// metres, lower-left corner at `origin`, footprint radius and threshold `gamma`,
    /// smooth surrogate blurred by `blur` cells (>= 0).
    ///
    /// Panics only on programming errors (`values.len() != width * height`, zero size):
    /// this is a test utility.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        width: usize,
        height: usize,
        res: f32,
        origin: [f32; 2],
        values: &[f32],
        footprint: f32,
        gamma: f32,
        blur: f32,
    ) -> Self {
        assert!(width > 0 && height > 0 && values.len() == width * height && res > 0.0);
        let clean: Vec<f32> = values
            .iter()
            .map(|v| if v.is_nan() { f32::INFINITY } else { *v })
            .collect();
        let reach = (footprint / res).floor() as isize;
        let mut dilated = vec![f32::NEG_INFINITY; width * height];
        for iy in 0..height as isize {
            for ix in 0..width as isize {
                let mut m = f32::NEG_INFINITY;
                for dy in -reach..=reach {
                    for dx in -reach..=reach {
                        let (x, y) = (ix + dx, iy + dy);
                        if x < 0 || y < 0 || x >= width as isize || y >= height as isize {
                            continue;
                        }
                        let dist = ((dx * dx + dy * dy) as f32).sqrt() * res;
                        if dist <= footprint {
                            m = m.max(clean[y as usize * width + x as usize]);
                        }
                    }
                }
                dilated[iy as usize * width + ix as usize] = m;
            }
        }
        let smooth = blur_map(&dilated, width, height, blur);
        Self {
            width,
            height,
            res,
            origin,
            dilated,
            smooth,
            gamma,
        }
    }

    /// A random map for property tests: `width x height` cells of `res` metres centred on
    /// the rover, background risk in `[0, 0.3)`, up to `max_blobs` round obstacles of risk
    /// in `[0.6, 1.5)`, a few NaN (unknown) cells if `unknown`, random `gamma` in
    /// `[0.3, 0.9)` and footprint in `[0.05, 0.3)` m.
    pub fn random<R: Rng + ?Sized>(
        rng: &mut R,
        width: usize,
        height: usize,
        res: f32,
        max_blobs: usize,
        unknown: bool,
    ) -> Self {
        let origin = [-(width as f32) * res / 2.0, -(height as f32) * res / 2.0];
        let mut values: Vec<f32> = (0..width * height)
            .map(|_| rng.random_range(0.0..0.3))
            .collect();
        let blobs = rng.random_range(0..=max_blobs);
        for _ in 0..blobs {
            let cx = rng.random_range(origin[0]..-origin[0]);
            let cy = rng.random_range(origin[1]..-origin[1]);
            let r = rng.random_range(0.05..0.6f32);
            let v = rng.random_range(0.6..1.5f32);
            for iy in 0..height {
                for ix in 0..width {
                    let x = origin[0] + (ix as f32 + 0.5) * res;
                    let y = origin[1] + (iy as f32 + 0.5) * res;
                    if (x - cx).hypot(y - cy) <= r {
                        values[iy * width + ix] = v;
                    }
                }
            }
        }
        if unknown {
            for _ in 0..rng.random_range(1..6) {
                let i = rng.random_range(0..width * height);
                values[i] = f32::NAN;
            }
        }
        let footprint = rng.random_range(0.05..0.3f32);
        let gamma = rng.random_range(0.3..0.9f32);
        Self::new(width, height, res, origin, &values, footprint, gamma, 2.0)
    }

    /// Dilated risk at a point (`+inf` off the map).
    pub fn dilated_at(&self, p: [f32; 2]) -> f32 {
        let fx = (p[0] - self.origin[0]) / self.res;
        let fy = (p[1] - self.origin[1]) / self.res;
        if !(fx >= 0.0 && fy >= 0.0) {
            return f32::INFINITY;
        }
        let (ix, iy) = (fx as usize, fy as usize);
        if ix >= self.width || iy >= self.height {
            return f32::INFINITY;
        }
        self.dilated[iy * self.width + ix]
    }

    /// Points along the swept path (origin first), spaced at most `res / 4`, each with
    /// (segment index, fraction along the segment).
    fn path_points(&self, waypoints: &[[f32; 2]], mut f: impl FnMut([f32; 2], usize, f32)) {
        let mut prev = [0.0f32; 2];
        f(prev, usize::MAX, 0.0);
        for (i, p) in waypoints.iter().copied().enumerate() {
            let len = (p[0] - prev[0]).hypot(p[1] - prev[1]);
            let n = ((len / (0.25 * self.res)).ceil() as usize).clamp(1, 100_000);
            for j in 1..=n {
                let s = j as f32 / n as f32;
                f(
                    [
                        prev[0] + s * (p[0] - prev[0]),
                        prev[1] + s * (p[1] - prev[1]),
                    ],
                    i,
                    s,
                );
            }
            prev = p;
        }
    }

    /// Bilinear value and gradient of the smooth map at `p` (clamped to the map).
    fn smooth_at(&self, p: [f32; 2]) -> (f32, [f32; 2]) {
        let fx = ((p[0] - self.origin[0]) / self.res - 0.5).clamp(0.0, (self.width - 1) as f32);
        let fy = ((p[1] - self.origin[1]) / self.res - 0.5).clamp(0.0, (self.height - 1) as f32);
        let (x0, y0) = (fx.floor() as usize, fy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(self.width - 1), (y0 + 1).min(self.height - 1));
        let (tx, ty) = (fx - x0 as f32, fy - y0 as f32);
        let g = |x: usize, y: usize| self.smooth[y * self.width + x];
        let (a, b, c, d) = (g(x0, y0), g(x1, y0), g(x0, y1), g(x1, y1));
        let v =
            a * (1.0 - tx) * (1.0 - ty) + b * tx * (1.0 - ty) + c * (1.0 - tx) * ty + d * tx * ty;
        let dx = ((b - a) * (1.0 - ty) + (d - c) * ty) / self.res;
        let dy = ((c - a) * (1.0 - tx) + (d - b) * tx) / self.res;
        (v, [dx, dy])
    }
}

/// Gaussian blur (separable, sigma in cells, radius 3 sigma) of a map; infinite cells are
/// capped at 10 for the blur (the smooth surrogate is only a guide).
fn blur_map(values: &[f32], width: usize, height: usize, sigma: f32) -> Vec<f32> {
    let capped: Vec<f32> = values
        .iter()
        .map(|v| if v.is_finite() { *v } else { 10.0 })
        .collect();
    if sigma <= 0.0 {
        return capped;
    }
    let r = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-r..=r)
        .map(|i| (-0.5 * (i as f32 / sigma).powi(2)).exp())
        .collect();
    let pass = |src: &[f32], horizontal: bool| {
        let mut dst = vec![0.0f32; src.len()];
        for y in 0..height as isize {
            for x in 0..width as isize {
                let (mut acc, mut wsum) = (0.0, 0.0);
                for (k, w) in kernel.iter().enumerate() {
                    let o = k as isize - r;
                    let (xx, yy) = if horizontal { (x + o, y) } else { (x, y + o) };
                    if xx < 0 || yy < 0 || xx >= width as isize || yy >= height as isize {
                        continue;
                    }
                    acc += w * src[yy as usize * width + xx as usize];
                    wsum += w;
                }
                dst[y as usize * width + x as usize] = acc / wsum;
            }
        }
        dst
    };
    let h = pass(&capped, true);
    pass(&h, false)
}

impl RiskConstraint for GridRiskMap {
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32 {
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let mut m = f32::NEG_INFINITY;
        self.path_points(waypoints, |p, _, _| m = m.max(self.dilated_at(p)));
        let c = m - self.gamma;
        if c.is_nan() { f32::INFINITY } else { c }
    }

    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        grad.fill([0.0; 2]);
        if !finite(waypoints) {
            return f32::INFINITY;
        }
        let mut values = Vec::new();
        let mut terms = Vec::new();
        self.path_points(waypoints, |p, i, s| {
            let (v, g) = self.smooth_at(p);
            values.push(v);
            terms.push((i, s, g));
        });
        let mut w = Vec::new();
        let v = soft_max(&values, SOFTMAX_TEMPERATURE, &mut w);
        for (wt, (i, s, g)) in w.iter().zip(&terms) {
            if *i == usize::MAX {
                continue;
            }
            grad[*i][0] += wt * s * g[0];
            grad[*i][1] += wt * s * g[1];
            if *i > 0 {
                grad[i - 1][0] += wt * (1.0 - s) * g[0];
                grad[i - 1][1] += wt * (1.0 - s) * g[1];
            }
        }
        v - self.gamma
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn fd_check(c: &dyn RiskConstraint, wp: &[[f32; 2]], tol: f32) {
        let mut g = vec![[0.0; 2]; wp.len()];
        c.c_risk_smooth(wp, &mut g);
        for i in 0..wp.len() {
            for a in 0..2 {
                let h = 1e-3;
                let mut p = wp.to_vec();
                let mut m = wp.to_vec();
                p[i][a] += h;
                m[i][a] -= h;
                let mut scratch = vec![[0.0; 2]; wp.len()];
                let fd = (c.c_risk_smooth(&p, &mut scratch) - c.c_risk_smooth(&m, &mut scratch))
                    / (2.0 * h);
                assert!(
                    (fd - g[i][a]).abs() < tol,
                    "wp {i} axis {a}: fd {fd} vs {}",
                    g[i][a]
                );
            }
        }
    }

    #[test]
    fn disc_obstacles_values_and_gradient() {
        let c = DiscObstacles {
            discs: vec![([1.0, 0.0], 0.2), ([0.5, 0.8], 0.3)],
            footprint: 0.1,
        };
        assert!(c.start_is_safe());
        // Straight through the first disc.
        assert!((c.c_risk(&[[2.0, 0.0]]) - 0.3).abs() < 1e-6);
        // Passing beside it at y = -0.5: safe.
        assert!(c.c_risk(&[[1.0, -0.5], [2.0, -0.5]]) < 0.0);
        assert_eq!(c.first_unsafe(&[[0.5, -0.5], [1.0, 0.0]]), Some(1));
        assert_eq!(c.c_risk(&[[f32::NAN, 0.0]]), f32::INFINITY);
        fd_check(&c, &[[0.6, 0.1], [1.1, 0.25], [1.5, 0.5]], 2e-2);
    }

    #[test]
    fn half_planes_and_interval() {
        let c = HalfPlanes {
            planes: vec![([1.0, 0.0], 1.0)],
            footprint: 0.1,
        };
        assert!(c.start_is_safe());
        assert!(c.c_risk(&[[0.5, 0.0], [0.95, 2.0]]) > 0.0);
        assert!(c.c_risk(&[[0.5, 0.0], [0.85, 2.0]]) <= 0.0);
        fd_check(&c, &[[0.5, 0.0], [0.9, 0.3]], 2e-2);
        let i = UnsafeInterval {
            lo: 0.2,
            hi: 0.5,
            smooth_width: 0.2,
        };
        assert!(i.start_is_safe());
        assert!(i.c_risk(&[[0.3, 0.0]]) > 0.0 && i.c_risk(&[[0.6, 0.0]]) <= 0.0);
        fd_check(&i, &[[0.3, 0.0]], 1e-2);
        let mut g = [[0.0; 2]];
        // The surrogate pushes away from the centre: gradient points inwards... i.e.
        // increasing x increases risk left of the centre.
        i.c_risk_smooth(&[[0.25, 0.0]], &mut g);
        assert!(g[0][0] > 0.0);
    }

    #[test]
    fn grid_map_sweeps_and_treats_unknown_as_unsafe() {
        let (w, h, res) = (20, 20, 0.1);
        let mut v = vec![0.0f32; w * h];
        // Obstacle cell at x in [0.5, 0.6), y in [0.0, 0.1) (origin at -1, -1).
        v[10 * w + 15] = 1.0;
        let map = GridRiskMap::new(w, h, res, [-1.0, -1.0], &v, 0.0, 0.5, 1.0);
        assert!(map.start_is_safe());
        // The waypoint beyond the obstacle: the segment sweeps through it.
        assert!(map.c_risk(&[[0.8, 0.05]]) > 0.0);
        assert!(map.c_risk(&[[0.8, 0.5]]) <= 0.0);
        // Off the map.
        assert_eq!(map.c_risk(&[[1.5, 0.0]]), f32::INFINITY);
        let mut v2 = vec![0.0f32; w * h];
        v2[10 * w + 12] = f32::NAN;
        let map2 = GridRiskMap::new(w, h, res, [-1.0, -1.0], &v2, 0.0, 0.5, 1.0);
        assert!(map2.c_risk(&[[0.8, 0.05]]).is_infinite());
        // Footprint dilation reaches the obstacle from 0.2 m away.
        let map3 = GridRiskMap::new(w, h, res, [-1.0, -1.0], &v, 0.2, 0.5, 1.0);
        assert!(map3.c_risk(&[[0.55, 0.25]]) > 0.0);
        assert!(map.c_risk(&[[0.55, 0.25]]) <= 0.0);
        fd_check(&map3, &[[0.3, 0.1], [0.5, 0.2]], 0.1);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let r = GridRiskMap::random(&mut rng, 30, 30, 0.1, 5, true);
        assert!(r.c_risk(&[[0.0, 0.0]]).is_finite() || !r.start_is_safe());
    }
}
