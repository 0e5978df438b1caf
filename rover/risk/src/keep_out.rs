//! Keep-out zones in System 2: polygons in the world frame (from orbital imagery) that
//! the rover's footprint may not enter.
//!
//! A zone is applied to the footprint-dilated CVaR map ([`RiskMap::apply_keep_out`]):
//! every cell whose centre lies within the dilation radius `R_d` of the polygon (inside
//! it, or at distance `d <= R_d` from an edge) gets at least
//! `KEEP_OUT_RISK + (R_d - d)`, above every gamma the protocol accepts, so no trajectory
//! through it is safe. The value grows towards the zone, so that a rover whose own cell
//! is marked (it can stand within `R_d` of the zone by the margins of the sampling, a
//! cell's width) may retreat: the executive then holds it to the value where it stands
//! ("keep-out retreat", reported as an escape), which only lets it move away. By the dilation bound of [`crate::risk_map`], a trajectory whose
//! samples all lie in cells farther than `R_d` from the polygon keeps every point of its
//! swept footprint (radius `footprint_radius <= R_d - res (1/4 + 1/sqrt 2)`) out of it:
//! a footprint point `x` in the polygon within `footprint_radius` of a swept point `p`,
//! with the sample `q` (within `res / 4` of `p`) in cell `g` (centre within
//! `res / sqrt 2` of `q`), has `|x - g| <= R_d`, so `g` would have been marked.

use crate::risk_map::RiskMap;

/// Dilated value of a cell at the dilation radius from a keep-out zone; cells nearer
/// get more (see the module documentation). Above every accepted gamma (at most 100).
pub const KEEP_OUT_RISK: f32 = 1.0e3;

/// Whether a dilated value comes from a keep-out zone.
pub fn is_keep_out(dilated: f32) -> bool {
    dilated.is_finite() && dilated >= KEEP_OUT_RISK
}

/// Whether `p` lies inside the polygon `v` (even-odd rule; the last vertex joins the
/// first).
pub fn contains(v: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut inside = false;
    let mut j = v.len().wrapping_sub(1);
    for i in 0..v.len() {
        let (a, b) = (v[i], v[j]);
        if (a[1] > p[1]) != (b[1] > p[1])
            && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
        {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// Distance from `p` to the polygon `v`: 0 inside, else to the nearest edge, metres
/// (`+inf` for an empty polygon).
pub fn distance(v: &[[f64; 2]], p: [f64; 2]) -> f64 {
    if contains(v, p) {
        return 0.0;
    }
    (0..v.len())
        .map(|i| segment_distance(v[i], v[(i + 1) % v.len()], p))
        .fold(f64::INFINITY, f64::min)
}

/// Distance from `p` to the segment `a b` (to `a` when the segment is a point).
pub fn segment_distance(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

impl RiskMap {
    /// Marks every cell within the dilation radius of one of `zones` (polygons, world
    /// frame) as never safe (at least [`KEEP_OUT_RISK`] in the dilated map); see the
    /// module documentation.
    /// Call after each [`RiskMap::update`]. Returns the number of cells marked.
    pub fn apply_keep_out<'z>(&mut self, zones: impl IntoIterator<Item = &'z [[f64; 2]]>) -> usize {
        let n = self.cells();
        let res = self.resolution();
        let r = self.dilation_radius();
        let mut marked = 0;
        for poly in zones {
            if poly.len() < 3 || !poly.iter().all(|p| p[0].is_finite() && p[1].is_finite()) {
                continue;
            }
            let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
            for p in poly {
                x0 = x0.min(p[0]);
                y0 = y0.min(p[1]);
                x1 = x1.max(p[0]);
                y1 = y1.max(p[1]);
            }
            let c0 = self.cell_center(0, 0);
            let index = |v: f64, o: f64| ((v - o) / res).floor();
            let clamp = |v: f64| v.clamp(0.0, n as f64 - 1.0) as usize;
            let (ix0, ix1) = (index(x0 - r, c0[0]), index(x1 + r, c0[0]) + 1.0);
            let (iy0, iy1) = (index(y0 - r, c0[1]), index(y1 + r, c0[1]) + 1.0);
            if ix1 < 0.0 || iy1 < 0.0 || ix0 > n as f64 - 1.0 || iy0 > n as f64 - 1.0 {
                continue;
            }
            for iy in clamp(iy0)..=clamp(iy1) {
                for ix in clamp(ix0)..=clamp(ix1) {
                    let c = self.cell_center(ix, iy);
                    let dist = distance(poly, c);
                    if dist <= r {
                        let v = KEEP_OUT_RISK + (r - dist) as f32;
                        let d = &mut self.dilated_mut()[ix + n * iy];
                        if !is_keep_out(*d) {
                            marked += 1;
                        }
                        // NaN-safe max: +inf (unknown, off the map) stays.
                        if d.is_nan() || *d < v {
                            *d = v;
                        }
                    }
                }
            }
        }
        marked
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::constraint::RiskConstraint;
    use crate::testing::{map_from, straight};
    use crate::{RiskParams, TrajectoryRisk};
    use vehicle::Pose2;

    #[test]
    fn a_zone_is_never_safe_to_the_dilation_radius_and_safe_beyond() {
        let m = map_from(|_, _| Some(0.0));
        let mut r = RiskMap::from_elevation(&m, RiskParams::default()).unwrap();
        let zone = [[1.0, -0.5], [1.5, -0.5], [1.5, 0.5], [1.0, 0.5]];
        // Straight through it, at any gamma: unsafe; before it, and beside it: safe.
        let through = straight(2.4);
        assert!(TrajectoryRisk::new(&r, Pose2::default(), 0.5).c_risk(&through) <= 0.0);
        let marked = r.apply_keep_out([zone.as_slice()]);
        assert!(marked > 0);
        // Up to the largest gamma the protocol accepts.
        for gamma in [0.5, 10.0, 100.0] {
            let c = TrajectoryRisk::new(&r, Pose2::default(), gamma).c_risk(&through);
            assert!(!c.is_finite() || c > 0.0, "gamma {gamma}: {c}");
        }
        let rd = r.dilation_radius();
        let short = straight(1.0 - rd - 0.06);
        assert!(TrajectoryRisk::new(&r, Pose2::default(), 0.5).c_risk(&short) <= 0.0);
        let beside = Pose2::new(0.0, 0.5 + rd + 0.06, 0.0);
        assert!(TrajectoryRisk::new(&r, beside, 0.5).c_risk(&through) <= 0.0);
        // Every marked cell is within R_d of the zone, every cell within R_d is marked.
        for iy in 0..r.cells() {
            for ix in 0..r.cells() {
                let c = r.cell_center(ix, iy);
                let d = r.dilated()[ix + r.cells() * iy];
                assert_eq!(is_keep_out(d), distance(&zone, c) <= rd, "cell {c:?}");
            }
        }
    }

    #[test]
    fn geometry() {
        let sq = [[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        assert!(contains(&sq, [1.0, 1.0]));
        assert!(!contains(&sq, [3.0, 1.0]));
        assert_eq!(distance(&sq, [1.0, 1.0]), 0.0);
        assert!((distance(&sq, [3.0, 1.0]) - 1.0).abs() < 1e-12);
        assert!((distance(&sq, [3.0, 3.0]) - 2f64.sqrt()).abs() < 1e-12);
        // A concave polygon: the notch is outside.
        let u = [
            [0.0, 0.0],
            [3.0, 0.0],
            [3.0, 3.0],
            [2.0, 3.0],
            [2.0, 1.0],
            [1.0, 1.0],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        assert!(!contains(&u, [1.5, 2.0]));
        assert!(contains(&u, [0.5, 2.0]));
    }
}
