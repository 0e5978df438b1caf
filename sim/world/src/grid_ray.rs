//! Exact first crossings of rays with a bilinear height grid.
//!
//! Along a horizontal line `p(d) = o + d u` (`u` a unit vector, `d` the horizontal
//! distance), a height grid that is bilinear between its samples is, inside each grid
//! cell, a quadratic in `d`. A ray rising `t` metres per horizontal metre from height
//! `z0` is a line in `d`. So the ray's first crossing with the surface is the first root
//! of a quadratic in the first cell where it has one, found by walking the cells the line
//! crosses (a 2-D DDA) instead of sampling the ray at fixed steps and bisecting.
//!
//! The beams of one azimuth of a level sensor share the line `u` and differ only in `t`.
//! A shallower beam is above a steeper one everywhere past the origin, so it cannot cross
//! the ground before it: with the beams sorted by `t`, one walk along the line finds every
//! beam's first crossing (each beam's search starts where the previous one crossed).
//! Cost: one step per grid cell on the line, plus one quadratic per beam, with no
//! refinement and no step that could miss a thin feature.

/// A height field that is a regular grid, bilinear between samples: sample `(ix, iy)`
/// at `(ix * resolution, iy * resolution)`, row-major `heights[iy * nx + ix]`, covering
/// `[0, (nx-1) res] x [0, (ny-1) res]` (as [`crate::Terrain`]).
#[derive(Debug, Clone, Copy)]
pub struct GridView<'a> {
    pub nx: usize,
    pub ny: usize,
    pub resolution: f64,
    pub heights: &'a [f32],
}

impl GridView<'_> {
    /// Whether the view is usable: at least 2 x 2 samples, `heights` of `nx * ny`, a
    /// positive finite resolution.
    fn is_valid(&self) -> bool {
        self.nx >= 2
            && self.ny >= 2
            && self.nx.checked_mul(self.ny) == Some(self.heights.len())
            && self.resolution.is_finite()
            && self.resolution > 0.0
    }
}

/// One beam of a fan along a horizontal line: its rise per metre of horizontal distance
/// (`tan` of its elevation) and the horizontal distance up to which a crossing counts
/// (the range limit times the cosine of the elevation).
#[derive(Debug, Clone, Copy)]
pub(crate) struct FanBeam {
    pub tan: f64,
    pub d_limit: f64,
}

/// First crossings of a fan of beams from `o` along the horizontal unit direction `u`
/// with the grid, walking at most `d_max` metres. `beams` must be sorted by `tan`,
/// ascending. `out[k]` is the horizontal distance at which beam `k` first is at or below
/// the surface, `None` if that is beyond its `d_limit`, beyond `d_max`, or past the
/// grid's edge (the surface ends there, as [`crate::HeightField::height`] does). The
/// origin must be above the surface (the caller checks).
pub(crate) fn cross_fan(
    grid: &GridView,
    o: [f64; 3],
    u: [f64; 2],
    d_max: f64,
    beams: &[FanBeam],
    out: &mut [Option<f64>],
) {
    debug_assert!(beams.windows(2).all(|w| w[0].tan <= w[1].tan));
    out.iter_mut().for_each(|h| *h = None);
    if !grid.is_valid() || beams.is_empty() {
        return;
    }
    let (nx, ny) = (grid.nx, grid.ny);
    let inv = 1.0 / grid.resolution;
    let (gx0, gy0) = (o[0] * inv, o[1] * inv);
    let inside = |g: f64, n: usize| g >= 0.0 && g <= (n - 1) as f64;
    if !(inside(gx0, nx) && inside(gy0, ny)) {
        return;
    }
    // Grid units per metre along the line, and the cell step's direction.
    let (bx, by) = (u[0] * inv, u[1] * inv);
    let (sx, sy): (isize, isize) = (if bx > 0.0 { 1 } else { -1 }, if by > 0.0 { 1 } else { -1 });
    let (last_x, last_y) = ((nx - 2) as isize, (ny - 2) as isize);
    let mut ix = (gx0 as usize).min(nx - 2) as isize;
    let mut iy = (gy0 as usize).min(ny - 2) as isize;
    // Horizontal distance at which the line meets the next grid line in x (in y), and
    // between two grid lines (infinite along a grid line).
    let first = |i: isize, g0: f64, b: f64| {
        if b > 0.0 {
            ((i + 1) as f64 - g0) / b
        } else if b < 0.0 {
            (i as f64 - g0) / b
        } else {
            f64::INFINITY
        }
    };
    let (mut tx, mut ty) = (first(ix, gx0, bx), first(iy, gy0, by));
    let (dtx, dty) = (1.0 / bx.abs(), 1.0 / by.abs());
    let mut k = 0usize;
    let mut d0 = 0.0f64;
    while k < beams.len() && d0 < d_max {
        let d1 = tx.min(ty).min(d_max).max(d0);
        // In the grid: 0 <= ix <= nx - 2, 0 <= iy <= ny - 2 (checked when stepping).
        let i = iy as usize * nx + ix as usize;
        let h00 = f64::from(grid.heights[i]);
        let h10 = f64::from(grid.heights[i + 1]);
        let h01 = f64::from(grid.heights[i + nx]);
        let h11 = f64::from(grid.heights[i + nx + 1]);
        // h = A + B fx + C fy + D fx fy, with fx = fx0 + bx tau, fy = fy0 + by tau.
        let (fx0, fy0) = (gx0 + d0 * bx - ix as f64, gy0 + d0 * by - iy as f64);
        let (b, c, dd) = (h10 - h00, h01 - h00, h00 - h10 - h01 + h11);
        let c0 = h00 + b * fx0 + c * fy0 + dd * fx0 * fy0;
        let c1 = b * bx + c * by + dd * (fx0 * by + bx * fy0);
        let c2 = dd * bx * by;
        let len = d1 - d0;
        let mut lo = 0.0;
        while k < beams.len() {
            let t = beams[k].tan;
            let Some(tau) = first_nonneg(c2, c1 - t, c0 - o[2] - t * d0, lo, len) else {
                break;
            };
            let d = d0 + tau;
            out[k] = (d <= beams[k].d_limit).then_some(d);
            lo = tau;
            k += 1;
        }
        if d1 >= d_max {
            break;
        }
        // Step to the next cell, without branching on which grid line comes first (the
        // processor cannot predict it); both at a corner.
        let (step_x, step_y) = (tx <= ty, ty <= tx);
        ix += if step_x { sx } else { 0 };
        iy += if step_y { sy } else { 0 };
        tx += if step_x { dtx } else { 0.0 };
        ty += if step_y { dty } else { 0.0 };
        if (ix < 0) | (iy < 0) | (ix > last_x) | (iy > last_y) {
            break; // the line leaves the grid
        }
        d0 = d1;
    }
}

/// The smallest `tau` in `[lo, len]` with `q2 tau^2 + q1 tau + q0 >= 0`, if any.
#[inline(always)]
fn first_nonneg(q2: f64, q1: f64, q0: f64, lo: f64, len: f64) -> Option<f64> {
    let f = |x: f64| (q2 * x + q1) * x + q0;
    if f(lo) >= 0.0 {
        return Some(lo);
    }
    // Negative at `lo`: is it non-negative anywhere in (lo, len]? At the end, or, for a
    // concave quadratic, at its vertex: the slope positive at `lo` and negative at `len`
    // puts the vertex inside, and there `f = -(q1^2 - 4 q2 q0) / (4 q2)`, so it is
    // non-negative when the discriminant is (no division on the way: this runs for
    // every cell a beam passes over).
    // `&` and `|`, not `&&` and `||`: the sign of q2 is a coin toss from cell to cell, a
    // branch on it is mispredicted half the time, and every operand is cheap.
    let at_end = f(len) >= 0.0;
    let at_vertex = (q2 < 0.0)
        & (2.0 * q2 * lo + q1 > 0.0)
        & (2.0 * q2 * len + q1 < 0.0)
        & (q1 * q1 - 4.0 * q2 * q0 >= 0.0);
    if !(at_end | at_vertex) {
        return None;
    }
    let vertex = (q2 < 0.0).then(|| -q1 / (2.0 * q2));
    // It crosses zero upwards in (lo, end], end = len or the vertex: the first root
    // after lo. Roots by the cancellation-free formula.
    let end = if at_end { len } else { vertex.unwrap_or(len) };
    let root = if q2 == 0.0 {
        -q0 / q1
    } else {
        let disc = (q1 * q1 - 4.0 * q2 * q0).max(0.0);
        let q = -0.5 * (q1 + disc.sqrt().copysign(q1));
        let r1 = q / q2;
        let r2 = if q != 0.0 { q0 / q } else { r1 };
        let (a, b) = if r1 <= r2 { (r1, r2) } else { (r2, r1) };
        if a > lo { a } else { b }
    };
    // Rounding can put the root a hair outside the bracket; the bracket is exact.
    Some(if root.is_finite() {
        root.clamp(lo, end)
    } else {
        end
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn bilinear(g: &GridView, x: f64, y: f64) -> Option<f64> {
        let (gx, gy) = (x / g.resolution, y / g.resolution);
        if !(gx >= 0.0 && gy >= 0.0 && gx <= (g.nx - 1) as f64 && gy <= (g.ny - 1) as f64) {
            return None;
        }
        let ix = (gx as usize).min(g.nx - 2);
        let iy = (gy as usize).min(g.ny - 2);
        let (fx, fy) = (gx - ix as f64, gy - iy as f64);
        let h = |i: usize, j: usize| f64::from(g.heights[j * g.nx + i]);
        Some(
            (h(ix, iy) * (1.0 - fx) + h(ix + 1, iy) * fx) * (1.0 - fy)
                + (h(ix, iy + 1) * (1.0 - fx) + h(ix + 1, iy + 1) * fx) * fy,
        )
    }

    #[test]
    fn quadratic_first_root_in_a_bracket() {
        // x^2 - 3x + 2 = (x-1)(x-2): non-negative from 0 to 1, then from 2 on.
        assert_eq!(first_nonneg(1.0, -3.0, 2.0, 0.0, 5.0), Some(0.0));
        assert!((first_nonneg(1.0, -3.0, 2.0, 1.5, 5.0).unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(first_nonneg(1.0, -3.0, 2.0, 1.2, 1.8), None);
        // -(x-1)(x-2): a hump between 1 and 2, inside a bracket whose ends are negative.
        assert!((first_nonneg(-1.0, 3.0, -2.0, 0.0, 3.0).unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(first_nonneg(-1.0, 3.0, -2.0, 2.5, 3.0), None);
        // Linear.
        assert!((first_nonneg(0.0, 2.0, -1.0, 0.0, 1.0).unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(first_nonneg(0.0, -2.0, -1.0, 0.0, 1.0), None);
    }

    /// On a random rough grid, every crossing found lies on the surface, and densely
    /// sampling every beam (0.5 mm steps) finds no point below the surface before it;
    /// a beam with no crossing is above the surface all along its reach.
    #[test]
    fn fan_crossings_are_the_first_surface_points_of_each_beam() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (nx, ny) = (61, 41);
        let heights: Vec<f32> = (0..nx * ny)
            .map(|_| rng.random_range(-0.3f32..0.3))
            .collect();
        let g = GridView {
            nx,
            ny,
            resolution: 0.1,
            heights: &heights,
        };
        let (mut hits, mut misses) = (0, 0);
        for _ in 0..300 {
            let (x, y) = (rng.random_range(0.0..6.0), rng.random_range(0.0..4.0));
            let o = [
                x,
                y,
                bilinear(&g, x, y).unwrap() + rng.random_range(0.05..0.9),
            ];
            let az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let u = [az.cos(), az.sin()];
            let mut tans: Vec<f64> = (0..12).map(|_| rng.random_range(-3.0..0.3)).collect();
            tans.sort_by(f64::total_cmp);
            let beams: Vec<FanBeam> = tans
                .iter()
                .map(|&tan| FanBeam { tan, d_limit: 3.0 })
                .collect();
            let mut out = vec![Some(-1.0); beams.len()];
            cross_fan(&g, o, u, 3.0, &beams, &mut out);
            for (b, got) in beams.iter().zip(&out) {
                let at = |d: f64| {
                    bilinear(&g, o[0] + d * u[0], o[1] + d * u[1]).map(|h| o[2] + b.tan * d - h)
                };
                let reach = got.unwrap_or(b.d_limit);
                let mut d = 0.0;
                while d < reach - 1e-6 {
                    match at(d) {
                        Some(above) => assert!(above > -1e-9, "below ground at {d} < {reach}"),
                        None => break,
                    }
                    d += 5e-4;
                }
                if let Some(d) = got {
                    assert!(at(*d).unwrap().abs() < 1e-9, "not on the surface");
                    hits += 1;
                } else {
                    misses += 1;
                }
            }
        }
        assert!(hits > 1000 && misses > 100, "{hits} hits, {misses} misses");
    }

    #[test]
    fn the_walk_stops_at_the_grid_edge() {
        let heights = vec![0.0f32; 4];
        let g = GridView {
            nx: 2,
            ny: 2,
            resolution: 1.0,
            heights: &heights,
        };
        // From (0.5, 0.5) at 1 m height, a beam falling 1 m per metre lands at 1 m: past
        // the edge at 0.5 m, so it is not seen; one falling 4 m per metre lands at 0.25.
        let beams = [
            FanBeam {
                tan: -4.0,
                d_limit: 5.0,
            },
            FanBeam {
                tan: -1.0,
                d_limit: 5.0,
            },
        ];
        let mut out = [None; 2];
        cross_fan(&g, [0.5, 0.5, 1.0], [1.0, 0.0], 5.0, &beams, &mut out);
        assert!((out[0].unwrap() - 0.25).abs() < 1e-12);
        assert_eq!(out[1], None);
        // Off the grid at the origin: nothing.
        cross_fan(&g, [1.5, 0.5, 1.0], [1.0, 0.0], 5.0, &beams, &mut out);
        assert_eq!(out, [None, None]);
    }
}
