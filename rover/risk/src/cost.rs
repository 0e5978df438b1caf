//! Per-cell traversability cost as a Gaussian random variable, from a 2.5D elevation map
//! with a height mean `z` and variance `v` per cell (after STEP, Dixit et al. 2023, which
//! builds the cost from step, slope, roughness and negative obstacles of the belief map).
//!
//! All terms are normalised by the rover's capability ([`RoverCapability`]): a term of
//! 1.0 means "at the limit of what the rover can do". Windows (square, clipped to the
//! map, only known cells enter the sums; `res` is the cell side):
//! - plane window: half-width `k_p = max(1, round(plane_window / res))` cells,
//!   `(2 k_p + 1)^2` cells (default `plane_window` 0.3 m: 7 x 7 cells); the terms are
//!   local properties of the ground at the cell, the body's extent enters later through
//!   the footprint dilation of the risk map (so it is not counted twice);
//! - step window: the 8 neighbours of the cell.
//!
//! For a known cell `i` whose plane window has `W` known cells (centred coordinates `x`,
//! `y` in cells, mean window variance `vbar = sum v / W`) and a least-squares plane
//! `z = a + b x + c y`:
//! - **step**: the largest height jump to a known 8-neighbour,
//!   `h = max_{j in N8(i), known} |z_j - z_i|`, term `t_step = h / step_height`, variance
//!   `(v_i + v_j*) / step_height^2` (`j*` the maximising neighbour). On a uniform slope
//!   `theta` this is `sqrt 2 res tan(theta)` (diagonal neighbour), below the slope term
//!   for the default capabilities, so with the max-combination below a slope is judged by
//!   the slope term;
//! - **slope**: gradient `g = sqrt(b^2 + c^2) / res` (m/m), angle `theta = atan(g)`,
//!   `t_slope = theta / max_slope`. The fitted coefficients have covariance
//!   `vbar (X^T X)^-1` (exact for equal variances; `vbar` otherwise); the variance of the
//!   gradient magnitude is bounded by the trace, `var_g = (var_b + var_c) / res^2`, and
//!   `var_theta = var_g / (1 + g^2)^2` (delta method), so `var(t_slope) = var_theta / max_slope^2`;
//! - **roughness**: RMS plane residual `rho = sqrt(RSS / W)`, `t_rough = rho / max_roughness`,
//!   `var(rho) = (rho^2 vbar + vbar^2 / 2) / (W max(rho^2, vbar))` (delta method on
//!   `rho^2` with noise variance `vbar`), divided by `max_roughness^2`. Noise is not
//!   subtracted from `rho` (noise looks like roughness: conservative);
//! - **negative obstacle**: depth of the cell below the fitted plane at its centre,
//!   `d = max(0, plane_i - z_i)`, `t_neg = d / step_height` (a wheel or foot that drops
//!   more than the step height cannot climb out), variance `(v_i + vbar / W) / step_height^2`.
//!
//! **Combination** (the worst factor): each term `k` is Gaussian `N(w_k t_k, (w_k s_k)^2)`
//! (weights default 1); the cell's cost is the term with the largest CVaR at the map's
//! level, `k* = argmax_k w_k (t_k + kappa(alpha) s_k)`, so that the cell's CVaR is
//! `max_k CVaR_alpha(term_k)`: a cell is in the safe set iff every factor is. (At
//! `alpha = 1`, `kappa = inf`, the term with the largest standard deviation.) Each term is
//! 1.0 at the rover's limit, so the cost reads as "fraction of capability used by the
//! worst factor". A sum would count one edge several times: a step edge also tilts the
//! local plane (slope) and leaves a residual (roughness).
//!
//! **Unknown**: a cell is *unknown-cost* if it is unknown itself, or its plane window has
//! fewer than `max(6, min_known_fraction * (2 k_p + 1)^2)` known cells, or the plane fit is
//! degenerate. Its cost is `N(unknown_mean, unknown_std^2)` (defaults 1.0 and 0.5): since
//! CVaR >= mean, an unknown cell has CVaR >= 1 at every alpha, so it is never in the safe
//! set for gamma < 1.

use super::RiskError;

/// What the rover body can traverse. Plain data so the world's body profiles map onto it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoverCapability {
    /// Largest step (height difference between adjacent cells) it can climb, metres.
    pub step_height: f64,
    /// Largest ground slope it can hold without tipping or sliding, radians.
    pub max_slope: f64,
    /// Radius of the disc that bounds the body footprint, metres.
    pub footprint_radius: f64,
    /// RMS ground roughness (plane residual over the footprint) it tolerates, metres.
    pub max_roughness: f64,
}

impl RoverCapability {
    /// A Carter-like wheeled rover (as the simulator's `carter` body): 0.10 m step, 25 deg
    /// slope, 0.430 m footprint radius (half the diagonal of 0.7 m x 0.5 m), 0.05 m RMS
    /// roughness.
    pub fn wheeled() -> Self {
        Self {
            step_height: 0.10,
            max_slope: 25f64.to_radians(),
            footprint_radius: 0.5 * 0.7f64.hypot(0.5),
            max_roughness: 0.05,
        }
    }

    /// A Spot-like legged rover (as the simulator's `spot` body): 0.30 m step, 35 deg slope,
    /// 0.604 m footprint radius (half the diagonal of 1.1 m x 0.5 m), 0.15 m RMS roughness.
    pub fn legged() -> Self {
        Self {
            step_height: 0.30,
            max_slope: 35f64.to_radians(),
            footprint_radius: 0.5 * 1.1f64.hypot(0.5),
            max_roughness: 0.15,
        }
    }

    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), RiskError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.step_height) {
            return Err(RiskError::invalid("capability.step_height", "must be > 0"));
        }
        if !(pos(self.max_slope) && self.max_slope < std::f64::consts::FRAC_PI_2) {
            return Err(RiskError::invalid(
                "capability.max_slope",
                "must be in (0, pi/2) radians",
            ));
        }
        if !pos(self.footprint_radius) {
            return Err(RiskError::invalid(
                "capability.footprint_radius",
                "must be > 0",
            ));
        }
        if !pos(self.max_roughness) {
            return Err(RiskError::invalid(
                "capability.max_roughness",
                "must be > 0",
            ));
        }
        Ok(())
    }
}

impl Default for RoverCapability {
    fn default() -> Self {
        Self::wheeled()
    }
}

/// Weights of the cost terms (default 1 each).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostWeights {
    pub step: f64,
    pub slope: f64,
    pub roughness: f64,
    pub negative: f64,
}

impl Default for CostWeights {
    fn default() -> Self {
        Self {
            step: 1.0,
            slope: 1.0,
            roughness: 1.0,
            negative: 1.0,
        }
    }
}

/// Settings of the cost model.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostModel {
    pub capability: RoverCapability,
    pub weights: CostWeights,
    /// Mean cost of an unknown cell. Default 1.0.
    pub unknown_mean: f64,
    /// Standard deviation of the cost of an unknown cell. Default 0.5.
    pub unknown_std: f64,
    /// Fraction of the plane window that must be known. Default 0.5.
    pub min_known_fraction: f64,
    /// Half-width of the local plane window (slope, roughness, drop), metres. Default
    /// 0.3 (7 x 7 cells at 0.1 m). The terms are local properties of the terrain at a
    /// cell; the body's extent enters through the footprint dilation of the risk map.
    pub plane_window: f64,
}

impl Default for CostModel {
    fn default() -> Self {
        Self {
            capability: RoverCapability::default(),
            weights: CostWeights::default(),
            unknown_mean: 1.0,
            unknown_std: 0.5,
            min_known_fraction: 0.5,
            plane_window: 0.3,
        }
    }
}

impl CostModel {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), RiskError> {
        self.capability.validate()?;
        let w = &self.weights;
        for (name, v) in [
            ("weights.step", w.step),
            ("weights.slope", w.slope),
            ("weights.roughness", w.roughness),
            ("weights.negative", w.negative),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(RiskError::invalid(name, "must be finite and >= 0"));
            }
        }
        if !(self.unknown_mean.is_finite() && self.unknown_mean >= 0.0) {
            return Err(RiskError::invalid(
                "unknown_mean",
                "must be finite and >= 0",
            ));
        }
        if !(self.unknown_std.is_finite() && self.unknown_std >= 0.0) {
            return Err(RiskError::invalid("unknown_std", "must be finite and >= 0"));
        }
        if !(self.min_known_fraction.is_finite()
            && self.min_known_fraction > 0.0
            && self.min_known_fraction <= 1.0)
        {
            return Err(RiskError::invalid(
                "min_known_fraction",
                "must be in (0, 1]",
            ));
        }
        if !(self.plane_window.is_finite() && self.plane_window > 0.0 && self.plane_window <= 5.0) {
            return Err(RiskError::invalid(
                "plane_window",
                "must be in (0, 5] metres",
            ));
        }
        Ok(())
    }

    /// Plane-window half-width in cells for cell side `res`.
    pub fn plane_half_width(&self, res: f64) -> usize {
        ((self.plane_window / res).round() as usize).max(1)
    }
}

/// Number of summed quantities per summed-area-table entry:
/// w, wx, wy, wxx, wyy, wxy, wz, wxz, wyz, wzz, wv.
const NS: usize = 11;

/// Reusable buffers of the cost computation.
#[derive(Debug, Clone, Default)]
pub(crate) struct CostScratch {
    sat: Vec<[f64; NS]>,
}

/// Per-cell Gaussian cost: mean and standard deviation, row-major `ix + n iy`.
#[derive(Debug, Clone, Default)]
pub struct CostLayers {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

/// A view of an `n x n` height grid: cell side `res`, row-major means and variances
/// (`+inf` = unknown).
#[derive(Debug, Clone, Copy)]
pub(crate) struct HeightLayers<'a> {
    pub res: f64,
    pub n: usize,
    pub mean: &'a [f32],
    pub var: &'a [f32],
}

/// The term with the largest `mu + kappa s` (at `kappa = inf`: the largest `s`, then the
/// largest `mu`).
fn worst_term(terms: &[(f64, f64)], kappa: f64) -> (f64, f64) {
    let key = |t: &(f64, f64)| {
        if kappa.is_finite() {
            (t.0 + kappa * t.1, 0.0)
        } else {
            (t.1, t.0)
        }
    };
    let mut best = terms[0];
    for t in &terms[1..] {
        if key(t) > key(&best) {
            best = *t;
        }
    }
    best
}

/// Computes the Gaussian cost (mean, standard deviation) of every cell of an `n x n`
/// grid (row-major, `index = ix + n iy`) of height means and variances (`+inf` =
/// unknown). Writes `out` (resized to `n * n`).
pub(crate) fn compute_cost(
    model: &CostModel,
    heights: HeightLayers<'_>,
    kappa: f64,
    scratch: &mut CostScratch,
    out: &mut CostLayers,
) {
    compute_cost_with::<true>(model, heights, kappa, scratch, out);
}

/// [`compute_cost`], with (`BOUND_SLOPE`) or without the shortcut that leaves out the
/// slope's `hypot` and `atan` (a third of the map's update) in every cell where a bound
/// of the slope term's CVaR shows it cannot be the worst factor.
///
/// The shortcut is exact, bit for bit: `worst_term` returns the slope term only if its
/// key beats the step's and is not beaten by the roughness's or the negative obstacle's
/// (it comes second, ties keep the earlier term), and in every other case it returns
/// what it returns for the other three terms alone. The bound replaces `theta =
/// atan(g)` by `g_ub >= g >= atan(g)`, `1 / (1 + g^2)` by 1 and `var_g` by an upper
/// bound from one division, with `g_ub` from `sqrt(b^2 + c^2)` widened by 1e-12 relative
/// (libm's `hypot` is within an ulp of it; the roundings of the plain path are a few
/// ulps) and 1e-140 absolute (underflow), `var_g`'s by 1e-12 and 1e-300; every later
/// operation is monotone (weights, `kappa`, `1 / max_slope` are non-negative), so the
/// bound's key is at least the slope's own. Cells where the slope may win, or any
/// quantity is not finite, or `kappa` is infinite, take the plain path.
/// `the_slope_bound_shortcut_is_bit_for_bit_the_plain_cost` holds the two to each other.
pub(crate) fn compute_cost_with<const BOUND_SLOPE: bool>(
    model: &CostModel,
    heights: HeightLayers<'_>,
    kappa: f64,
    scratch: &mut CostScratch,
    out: &mut CostLayers,
) {
    let HeightLayers { res, n, mean, var } = heights;
    let cost_mean = &mut out.mean;
    let cost_std = &mut out.std;
    let nn = n * n;
    cost_mean.clear();
    cost_mean.resize(nn, model.unknown_mean as f32);
    cost_std.clear();
    cost_std.resize(nn, model.unknown_std as f32);
    if mean.len() < nn || var.len() < nn {
        return;
    }
    // Reference height (first known cell) keeps the sums well conditioned.
    let Some(zref) = (0..nn)
        .find(|&i| var[i].is_finite())
        .map(|i| mean[i] as f64)
    else {
        return;
    };
    // Summed-area table of the known cells' moments, (n+1) x (n+1).
    let w1 = n + 1;
    let sat = &mut scratch.sat;
    sat.clear();
    sat.resize(w1 * w1, [0.0; NS]);
    let half = (n / 2) as f64;
    for iy in 0..n {
        let mut row = [0.0f64; NS];
        let y = iy as f64 - half;
        for ix in 0..n {
            let i = ix + n * iy;
            let v = var[i];
            if v.is_finite() {
                let x = ix as f64 - half;
                let z = mean[i] as f64 - zref;
                let e = [
                    1.0,
                    x,
                    y,
                    x * x,
                    y * y,
                    x * y,
                    z,
                    x * z,
                    y * z,
                    z * z,
                    v as f64,
                ];
                for (r, e) in row.iter_mut().zip(e) {
                    *r += e;
                }
            }
            let above = sat[(ix + 1) + w1 * iy];
            let out = &mut sat[(ix + 1) + w1 * (iy + 1)];
            for ((o, a), r) in out.iter_mut().zip(above).zip(row) {
                *o = a + r;
            }
        }
    }
    let cap = &model.capability;
    let wts = &model.weights;
    let kp = model.plane_half_width(res);
    let window_area = ((2 * kp + 1) * (2 * kp + 1)) as f64;
    let min_known = (model.min_known_fraction * window_area).max(6.0);
    let inv_step = 1.0 / cap.step_height;
    let inv_slope = 1.0 / cap.max_slope;
    let inv_rough = 1.0 / cap.max_roughness;
    // `1 / res` and `1 / res^2` rounded up (for the slope bound only).
    let inv_res_up = (1.0 / res) * (1.0 + 1e-12);
    let inv_res2_up = (1.0 / (res * res)) * (1.0 + 1e-12);
    for iy in 0..n {
        let y0 = iy.saturating_sub(kp);
        let y1 = (iy + kp).min(n - 1);
        for ix in 0..n {
            let i = ix + n * iy;
            let vi = var[i];
            if !vi.is_finite() {
                continue;
            }
            let x0 = ix.saturating_sub(kp);
            let x1 = (ix + kp).min(n - 1);
            let a = &sat[(x1 + 1) + w1 * (y1 + 1)];
            let b = &sat[x0 + w1 * (y1 + 1)];
            let c = &sat[(x1 + 1) + w1 * y0];
            let d = &sat[x0 + w1 * y0];
            let s: [f64; NS] = std::array::from_fn(|k| a[k] - b[k] - c[k] + d[k]);
            let w = s[0];
            if w < min_known {
                continue;
            }
            let mx = s[1] / w;
            let my = s[2] / w;
            let mz = s[6] / w;
            let sxx = s[3] - w * mx * mx;
            let syy = s[4] - w * my * my;
            let sxy = s[5] - w * mx * my;
            let sxz = s[7] - w * mx * mz;
            let syz = s[8] - w * my * mz;
            let szz = s[9] - w * mz * mz;
            let det = sxx * syy - sxy * sxy;
            if !(sxx > 0.0 && syy > 0.0 && det > 1e-9 * sxx * syy) {
                continue;
            }
            let pb = (syy * sxz - sxy * syz) / det;
            let pc = (sxx * syz - sxy * sxz) / det;
            let vbar = (s[10] / w).max(0.0);
            // Roughness.
            let rss = (szz - pb * sxz - pc * syz).max(0.0);
            let rho2 = rss / w;
            let rho = rho2.sqrt();
            let var_rho = (rho2 * vbar + 0.5 * vbar * vbar) / (w * rho2.max(vbar).max(1e-12));
            let t_rough = rho * inv_rough;
            let s_rough = var_rho.sqrt() * inv_rough;
            // Negative obstacle: depth below the plane at the cell centre.
            let xi = ix as f64 - half;
            let yi = iy as f64 - half;
            let zi = mean[i] as f64 - zref;
            let plane_i = mz + pb * (xi - mx) + pc * (yi - my);
            let depth = (plane_i - zi).max(0.0);
            let t_neg = depth * inv_step;
            let s_neg = (vi as f64 + vbar / w).sqrt() * inv_step;
            // Step: largest difference to a known 8-neighbour.
            let mut h = 0.0f64;
            let mut vh = vi as f64;
            let ny0 = iy.saturating_sub(1);
            let ny1 = (iy + 1).min(n - 1);
            let nx0 = ix.saturating_sub(1);
            let nx1 = (ix + 1).min(n - 1);
            let zi32 = mean[i];
            for jy in ny0..=ny1 {
                for jx in nx0..=nx1 {
                    let j = jx + n * jy;
                    let vj = var[j];
                    if j != i && vj.is_finite() {
                        let dh = (mean[j] - zi32).abs() as f64;
                        if dh > h {
                            h = dh;
                            vh = vi as f64 + vj as f64;
                        }
                    }
                }
            }
            let t_step = h * inv_step;
            let s_step = vh.sqrt() * inv_step;
            let step = (wts.step * t_step, wts.step * s_step);
            let rough = (wts.roughness * t_rough, wts.roughness * s_rough);
            let neg = (wts.negative * t_neg, wts.negative * s_neg);
            // Slope: exact unless a bound shows it cannot be the worst factor.
            let slope_term = |g: f64| {
                let var_b = vbar * syy / det;
                let var_c = vbar * sxx / det;
                let var_g = (var_b + var_c) / (res * res);
                let theta = g.atan();
                let dtheta = 1.0 / (1.0 + g * g);
                let t_slope = theta * inv_slope;
                let s_slope = (var_g.sqrt() * dtheta) * inv_slope;
                (wts.slope * t_slope, wts.slope * s_slope)
            };
            let bounded_out = BOUND_SLOPE && kappa.is_finite() && kappa >= 0.0 && {
                let hyp = (pb * pb + pc * pc).sqrt();
                hyp.is_finite() && hyp < 1e100 && {
                    // Bounds by multiplications (the divider is what the cell loop waits
                    // on): `1 / (1 + g^2) <= 1`, and `var_g`'s three divisions become one.
                    let g_ub = (hyp * (1.0 + 1e-12) + 1e-140) * inv_res_up;
                    let theta_ub = (g_ub * (1.0 + 1e-12)).min(1.570_796_326_794_897_6);
                    let var_g_ub =
                        (vbar * (syy + sxx)) * (1.0 / det) * (1.0 + 1e-12) * inv_res2_up + 1e-300;
                    let t_ub = theta_ub * inv_slope;
                    let s_ub = var_g_ub.sqrt() * inv_slope;
                    let key = |t: (f64, f64)| t.0 + kappa * t.1;
                    let k_ub = key((wts.slope * t_ub, wts.slope * s_ub));
                    k_ub <= key(step) || key(rough) > k_ub || key(neg) > k_ub
                }
            };
            // The worst factor: largest weighted CVaR (mu + kappa s).
            let (mu, sd) = if bounded_out {
                worst_term(&[step, rough, neg], kappa)
            } else {
                worst_term(&[step, slope_term(pb.hypot(pc) / res), rough, neg], kappa)
            };
            cost_mean[i] = mu as f32;
            cost_std[i] = sd as f32;
        }
    }
}
