//! The risk map: per-cell CVaR of the traversability cost, the safe set for a threshold
//! gamma (the paper's eq. 4), and the footprint-dilated CVaR map used to sweep the rover
//! footprint along trajectories.
//!
//! - `cvar_i = mu_i + s_i kappa(alpha)`, `kappa(alpha) = phi(Phi^-1(alpha)) / (1 - alpha)`
//!   (closed form of eq. 3 for the Gaussian cost of [`super::cost`]). Non-finite values
//!   are replaced by `+inf` (unsafe).
//! - safe set: `{ i : cvar_i <= gamma }` (eq. 4, per cell).
//! - dilation: `D_i = max_{o in F} cvar_{i + o}`, `F` the cell offsets `o` whose vector
//!   `o * res` lies in a parry [`Ball`] of radius `R_d = footprint_radius + m_t + res (1/4
//!   + 1/sqrt 2)`, `m_t` the tracking margin ([`RiskParams::tracking_margin_m`]); cells
//!   outside the map count as unknown (`unknown_cvar`). The margin makes the sweep
//!   conservative: a point `q` sampled on a segment at spacing `<= res / 2` is within
//!   `res / 4` of any point `p` of the segment near it, and `q` is within `res / sqrt 2`
//!   of the centre of its own cell `g`; the body's centre `b` is within `m_t` of the
//!   segment; so every cell centre `c` with `|c - b| <= footprint_radius` has
//!   `|c - g| <= R_d` and `cvar_c <= D_g`. Hence the maximum of `D` over the samples
//!   bounds the CVaR of every cell whose centre lies in the footprint swept by a body
//!   that tracks the segment to within `m_t`.
//! - The dilation is a separable, incremental max filter: the disc is a stack of
//!   horizontal spans (one per row offset `dy`, half-width `w(dy)` decided by parry's
//!   `contains_local_point`); each distinct span width is one van Herk / Gil-Werman
//!   running-max pass over the rows (3 comparisons per cell whatever the width), and the
//!   rows are then combined with a max over `dy`.

use std::sync::OnceLock;

use parry2d::math::Point;
use parry2d::query::PointQuery;
use parry2d::shape::Ball;

use super::RiskError;
use super::cost::{CostLayers, CostModel, CostScratch, HeightLayers, compute_cost};
use super::cvar::gaussian_cvar_factor;
use crate::elevation_map::ElevationMap;

/// Settings of the risk map.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskParams {
    /// CVaR risk level, `alpha in (0, 1]`. Default 0.9.
    pub alpha: f64,
    /// Cost model (capability, weights, unknown-cell cost).
    pub cost: CostModel,
    /// Gap filling: an unknown cell with at least this many known 8-neighbours is filled
    /// from them before the cost is computed (see [`fill_gaps`]). Default 6; 9 disables.
    pub gap_fill_neighbours: usize,
    /// How far the body may stray from the trajectory it tracks, metres: added to the
    /// dilation radius, so that the bound holds for the body's tracked path, not only
    /// for the planned one. Default [`DEFAULT_TRACKING_MARGIN_M`].
    #[serde(default = "default_tracking_margin")]
    pub tracking_margin_m: f64,
}

/// Default tracking margin, metres: above the largest distance (0.133 m) between the
/// simulated body and its planned trajectory over the validation worlds' drives
/// (`docs/risk.md`, "Tracking margin").
pub const DEFAULT_TRACKING_MARGIN_M: f64 = 0.15;

fn default_tracking_margin() -> f64 {
    DEFAULT_TRACKING_MARGIN_M
}

impl Default for RiskParams {
    fn default() -> Self {
        Self {
            alpha: 0.9,
            cost: CostModel::default(),
            gap_fill_neighbours: 6,
            tracking_margin_m: DEFAULT_TRACKING_MARGIN_M,
        }
    }
}

impl RiskParams {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), RiskError> {
        if !(self.alpha > 0.0 && self.alpha <= 1.0) {
            return Err(RiskError::invalid("alpha", "must be in (0, 1]"));
        }
        if !(self.tracking_margin_m.is_finite() && (0.0..=1.0).contains(&self.tracking_margin_m)) {
            return Err(RiskError::invalid(
                "tracking_margin_m",
                "must be a finite number of metres in [0, 1]",
            ));
        }
        if self.gap_fill_neighbours == 0 {
            return Err(RiskError::invalid(
                "gap_fill_neighbours",
                "must be in 1..=9 (9 disables gap filling)",
            ));
        }
        self.cost.validate()
    }
}

/// The disc footprint as horizontal spans: `spans[dy + k] = Some(w)` when row offset `dy`
/// has cells `-w..=w` inside the disc.
#[derive(Debug, Clone, PartialEq)]
struct DiscSpans {
    radius: f64,
    k: usize,
    spans: Vec<Option<usize>>,
    widths: Vec<usize>,
}

impl DiscSpans {
    fn new(radius: f64, res: f64) -> Self {
        let ball = Ball::new(radius as f32);
        let k = (radius / res).ceil() as usize;
        let ki = k as i64;
        let mut spans = Vec::with_capacity(2 * k + 1);
        for dy in -ki..=ki {
            let mut w = None;
            for dx in 0..=ki {
                let p = Point::new((dx as f64 * res) as f32, (dy as f64 * res) as f32);
                if ball.contains_local_point(&p) {
                    w = Some(dx as usize);
                }
            }
            spans.push(w);
        }
        let mut widths: Vec<usize> = spans.iter().flatten().copied().collect();
        widths.sort_unstable();
        widths.dedup();
        Self {
            radius,
            k,
            spans,
            widths,
        }
    }
}

/// Side of the blocks of [`RiskMap::block_max`], cells (0.4 m at 0.1 m cells).
pub const BLOCK: usize = 4;

/// Per-cell CVaR map, safe set and footprint-dilated CVaR. See the module documentation.
#[derive(Debug, Clone)]
pub struct RiskMap {
    params: RiskParams,
    kappa: f64,
    unknown_cvar: f32,
    n: usize,
    res: f64,
    corner: [f64; 2],
    height_mean: Vec<f32>,
    height_var: Vec<f32>,
    cost: CostLayers,
    cvar: Vec<f32>,
    dilated: Vec<f32>,
    disc: Option<DiscSpans>,
    scratch: CostScratch,
    fill: Vec<(usize, f32, f32)>,
    hmax: Vec<Vec<f32>>,
    levels: Vec<Vec<f32>>,
    /// [`RiskMap::block_max`], computed on first use after the dilated map last changed.
    blocks: OnceLock<Vec<f32>>,
}

impl RiskMap {
    /// An empty risk map (no cells) with validated settings; call [`RiskMap::update`].
    pub fn new(params: RiskParams) -> Result<Self, RiskError> {
        params.validate()?;
        let kappa = gaussian_cvar_factor(params.alpha)?;
        let c = &params.cost;
        let unknown_cvar = cvar_of(c.unknown_mean, c.unknown_std, kappa);
        Ok(Self {
            params,
            kappa,
            unknown_cvar,
            n: 0,
            res: 0.0,
            corner: [0.0, 0.0],
            height_mean: Vec::new(),
            height_var: Vec::new(),
            cost: CostLayers::default(),
            cvar: Vec::new(),
            dilated: Vec::new(),
            disc: None,
            scratch: CostScratch::default(),
            fill: Vec::new(),
            hmax: Vec::new(),
            levels: Vec::new(),
            blocks: OnceLock::new(),
        })
    }

    /// A risk map of `map`.
    pub fn from_elevation(map: &ElevationMap, params: RiskParams) -> Result<Self, RiskError> {
        let mut r = Self::new(params)?;
        r.update(map);
        Ok(r)
    }

    /// Recomputes cost, CVaR and the dilated map from the elevation map (buffers reused).
    pub fn update(&mut self, map: &ElevationMap) {
        let n = map.cells();
        let res = map.resolution();
        self.corner = map.corner();
        if self.n != n || self.res != res || self.disc.is_none() {
            self.n = n;
            self.res = res;
            let radius = self.params.cost.capability.footprint_radius
                + self.params.tracking_margin_m
                + res * (0.25 + std::f64::consts::FRAC_1_SQRT_2);
            self.disc = Some(DiscSpans::new(radius, res));
        }
        map.copy_window(&mut self.height_mean, &mut self.height_var);
        fill_gaps(
            n,
            self.params.gap_fill_neighbours,
            &mut self.height_mean,
            &mut self.height_var,
            &mut self.fill,
        );
        compute_cost(
            &self.params.cost,
            HeightLayers {
                res,
                n,
                mean: &self.height_mean,
                var: &self.height_var,
            },
            self.kappa,
            &mut self.scratch,
            &mut self.cost,
        );
        let kappa = self.kappa;
        self.cvar.clear();
        self.cvar.extend(
            self.cost
                .mean
                .iter()
                .zip(&self.cost.std)
                .map(|(&m, &s)| cvar_of(m as f64, s as f64, kappa)),
        );
        self.dilate();
    }

    fn dilate(&mut self) {
        self.blocks = OnceLock::new();
        let n = self.n;
        let Some(disc) = &self.disc else {
            return;
        };
        let pad = self.unknown_cvar;
        // One horizontal running max per distinct span width.
        self.hmax.resize(disc.widths.len(), Vec::new());
        row_window_maxima(
            &self.cvar,
            n,
            &disc.widths,
            pad,
            &mut self.hmax,
            &mut self.levels,
        );
        self.dilated.clear();
        self.dilated.resize(n * n, f32::NEG_INFINITY);
        let k = disc.k as i64;
        for y in 0..n {
            let out = &mut self.dilated[n * y..n * (y + 1)];
            for (idx, span) in disc.spans.iter().enumerate() {
                let Some(w) = span else { continue };
                let sy = y as i64 + idx as i64 - k;
                if sy < 0 || sy >= n as i64 {
                    for o in out.iter_mut() {
                        *o = o.max(pad);
                    }
                    continue;
                }
                let Ok(wi) = disc.widths.binary_search(w) else {
                    continue;
                };
                let sy = sy as usize;
                let src = &self.hmax[wi][n * sy..n * (sy + 1)];
                for (o, &s) in out.iter_mut().zip(src) {
                    *o = o.max(s);
                }
            }
        }
    }

    /// Settings.
    pub fn params(&self) -> &RiskParams {
        &self.params
    }

    /// CVaR level alpha.
    pub fn alpha(&self) -> f64 {
        self.params.alpha
    }

    /// `kappa(alpha)`, the Gaussian CVaR factor.
    pub fn kappa(&self) -> f64 {
        self.kappa
    }

    /// CVaR of an unknown cell (also used for cells outside the map in the dilation).
    pub fn unknown_cvar(&self) -> f32 {
        self.unknown_cvar
    }

    /// Cells per side.
    pub fn cells(&self) -> usize {
        self.n
    }

    /// Cell side, metres.
    pub fn resolution(&self) -> f64 {
        self.res
    }

    /// World coordinates of the lower-left corner of cell (0, 0).
    pub fn corner(&self) -> [f64; 2] {
        self.corner
    }

    /// Radius of the dilation disc `R_d`, metres.
    pub fn dilation_radius(&self) -> f64 {
        self.disc.as_ref().map_or(0.0, |d| d.radius)
    }

    /// Largest sample spacing along segments that keeps the sweep bound: `res / 2`.
    pub fn sample_spacing(&self) -> f64 {
        0.5 * self.res
    }

    /// Cell containing a world point, `None` outside or non-finite.
    pub fn cell_of(&self, x: f64, y: f64) -> Option<(usize, usize)> {
        if !(x.is_finite() && y.is_finite()) || self.n == 0 {
            return None;
        }
        let fx = crate::num::floor((x - self.corner[0]) / self.res);
        let fy = crate::num::floor((y - self.corner[1]) / self.res);
        let n = self.n as f64;
        if fx >= 0.0 && fy >= 0.0 && fx < n && fy < n {
            Some((fx as usize, fy as usize))
        } else {
            None
        }
    }

    /// World coordinates of the centre of cell `(ix, iy)`.
    pub fn cell_center(&self, ix: usize, iy: usize) -> [f64; 2] {
        [
            self.corner[0] + (ix as f64 + 0.5) * self.res,
            self.corner[1] + (iy as f64 + 0.5) * self.res,
        ]
    }

    /// Height means of the map window after gap filling (row-major `ix + n iy`;
    /// meaningless where unknown).
    pub fn height_mean(&self) -> &[f32] {
        &self.height_mean
    }

    /// Height variances after gap filling (`+inf` = unknown).
    pub fn height_var(&self) -> &[f32] {
        &self.height_var
    }

    /// Cost mean per cell.
    pub fn cost_mean(&self) -> &[f32] {
        &self.cost.mean
    }

    /// Cost standard deviation per cell.
    pub fn cost_std(&self) -> &[f32] {
        &self.cost.std
    }

    /// CVaR per cell.
    pub fn cvar(&self) -> &[f32] {
        &self.cvar
    }

    /// Footprint-dilated CVaR per cell.
    pub fn dilated(&self) -> &[f32] {
        &self.dilated
    }

    /// The dilated map for writing (keep-out zones); the block maxima are recomputed on
    /// their next use.
    pub(crate) fn dilated_mut(&mut self) -> &mut [f32] {
        self.blocks = OnceLock::new();
        &mut self.dilated
    }

    /// Blocks per side of [`Self::block_max`]: `ceil(n / BLOCK)`.
    pub fn blocks_per_side(&self) -> usize {
        self.n.div_ceil(BLOCK)
    }

    /// The largest dilated value in each [`BLOCK`] x [`BLOCK`] block of cells (row-major,
    /// [`Self::blocks_per_side`] per side; the last row and column of blocks may be
    /// narrower), a NaN counting as `+inf`: an upper bound on every cell of the block, so
    /// that a trajectory whose samples all lie in blocks within gamma is within gamma
    /// without looking at its samples. Computed on first use after the dilated map last
    /// changed ([`Self::update`], keep-out zones).
    pub fn block_max(&self) -> &[f32] {
        self.blocks.get_or_init(|| {
            let n = self.n;
            let nb = self.blocks_per_side();
            let mut out = vec![f32::NEG_INFINITY; nb * nb];
            for y in 0..n {
                let row = &self.dilated[n * y..n * (y + 1)];
                let out_row = &mut out[nb * (y / BLOCK)..nb * (y / BLOCK + 1)];
                for (o, chunk) in out_row.iter_mut().zip(row.chunks(BLOCK)) {
                    for &v in chunk {
                        *o = o.max(if v.is_nan() { f32::INFINITY } else { v });
                    }
                }
            }
            out
        })
    }

    /// CVaR at a world point; `+inf` outside the map.
    pub fn cvar_at(&self, x: f64, y: f64) -> f32 {
        self.cell_of(x, y)
            .map_or(f32::INFINITY, |(ix, iy)| self.cvar[ix + self.n * iy])
    }

    /// Dilated CVaR at a world point (nearest cell); `+inf` outside the map.
    pub fn dilated_at(&self, x: f64, y: f64) -> f32 {
        self.cell_of(x, y)
            .map_or(f32::INFINITY, |(ix, iy)| self.dilated[ix + self.n * iy])
    }

    /// The safe set of eq. 4 per cell: `cvar_i <= gamma` (row-major).
    pub fn safe_set(&self, gamma: f32) -> Vec<bool> {
        self.cvar.iter().map(|&c| c <= gamma).collect()
    }

    /// Where the rover may stand at tolerance `gamma`: the cells whose footprint-dilated
    /// CVaR is within it ([`safe_set`] on [`Self::dilated`]; the rover's decisions and
    /// the console's preview both use it).
    pub fn footprint_safe_set(&self, gamma: f32) -> Vec<bool> {
        safe_set(&self.dilated, gamma)
    }

    /// Bilinear interpolation of the dilated map between cell centres at a world point,
    /// and its gradient (per metre). Beyond the outermost cell centres the point is
    /// clamped to them and `OUTSIDE_SLOPE * distance` is added (gradient pointing away
    /// from the map), so that guidance pulls trajectories back in. Non-finite input:
    /// `(+inf, [0, 0])`.
    pub fn dilated_bilinear(&self, x: f64, y: f64) -> (f32, [f32; 2]) {
        if !(x.is_finite() && y.is_finite()) || self.n == 0 {
            return (f32::INFINITY, [0.0, 0.0]);
        }
        let n = self.n;
        let hi = (n - 1) as f64;
        let u = (x - self.corner[0]) / self.res - 0.5;
        let v = (y - self.corner[1]) / self.res - 0.5;
        let uc = u.clamp(0.0, hi);
        let vc = v.clamp(0.0, hi);
        // uc, vc >= 0: truncation is floor.
        let i0 = (uc as usize).min(n.saturating_sub(2));
        let j0 = (vc as usize).min(n.saturating_sub(2));
        let i1 = (i0 + 1).min(n - 1);
        let j1 = (j0 + 1).min(n - 1);
        let fx = uc - i0 as f64;
        let fy = vc - j0 as f64;
        let d = |i: usize, j: usize| (self.dilated[i + n * j] as f64).min(SMOOTH_CAP);
        let d00 = d(i0, j0);
        let d10 = d(i1, j0);
        let d01 = d(i0, j1);
        let d11 = d(i1, j1);
        let val = (1.0 - fx) * (1.0 - fy) * d00
            + fx * (1.0 - fy) * d10
            + (1.0 - fx) * fy * d01
            + fx * fy * d11;
        let mut gx = ((1.0 - fy) * (d10 - d00) + fy * (d11 - d01)) / self.res;
        let mut gy = ((1.0 - fx) * (d01 - d00) + fx * (d11 - d10)) / self.res;
        // Outside penalty.
        let ox = (u - uc) * self.res;
        let oy = (v - vc) * self.res;
        let dist = ox.hypot(oy);
        let mut out = val;
        if dist > 0.0 {
            out += OUTSIDE_SLOPE * dist;
            if u != uc {
                gx = OUTSIDE_SLOPE * ox / dist;
            }
            if v != vc {
                gy = OUTSIDE_SLOPE * oy / dist;
            }
        }
        (out as f32, [gx as f32, gy as f32])
    }
}

/// Whether a footprint-dilated CVaR value is within tolerance `gamma`: finite and at most
/// gamma. This is the one test of safety: the exact `c_risk` of a trajectory is the
/// largest dilated value along it minus gamma, safe iff `<= 0`, which for finite values
/// is this comparison (`a - b <= 0` iff `a <= b` in IEEE arithmetic).
#[inline]
pub fn within(dilated: f32, gamma: f32) -> bool {
    dilated.is_finite() && dilated <= gamma
}

/// The safe set of a footprint-dilated CVaR map at tolerance `gamma`: the cells where
/// the rover's centre may be ([`within`]). Used by the rover (its telemetry's safe
/// fraction) and by the console (its gamma preview), on the same values.
pub fn safe_set(dilated: &[f32], gamma: f32) -> Vec<bool> {
    dilated.iter().map(|&d| within(d, gamma)).collect()
}

/// Cap on dilated values in the smooth surrogate (keeps the soft maximum finite at
/// `alpha = 1` or on non-finite cells; such cells are `+inf` in the exact `c_risk`).
pub const SMOOTH_CAP: f64 = 1.0e3;

/// Slope of the penalty added by [`RiskMap::dilated_bilinear`] beyond the map, cost per metre.
pub const OUTSIDE_SLOPE: f64 = 1.0;

/// Interpolation variance added to a filled gap, m^2: (5 mm)^2 (the spread of the
/// neighbour heights is added separately, so slopes and edges raise it further).
pub const GAP_FILL_VARIANCE: f32 = 2.5e-5;

/// Fills isolated gaps of the sensor pattern (cells between rays) so that they do not
/// read as unknown: an unknown cell with at least `min_known` known 8-neighbours (`j`)
/// gets mean `mean_j z_j` and variance `max_j v_j + var_j z_j + GAP_FILL_VARIANCE`
/// (the largest neighbour variance, plus the spread of the neighbour heights, plus an
/// interpolation term). One pass over the original known mask, so gaps never grow into
/// unknown regions: a pit or a shadow seen from afar is a block of unknown cells whose
/// border cells have at most 5 known neighbours, and stays unknown at the default 6.
pub fn fill_gaps(
    n: usize,
    min_known: usize,
    mean: &mut [f32],
    var: &mut [f32],
    fill: &mut Vec<(usize, f32, f32)>,
) {
    fill.clear();
    if min_known > 8 || mean.len() < n * n || var.len() < n * n {
        return;
    }
    for iy in 0..n {
        for ix in 0..n {
            let i = ix + n * iy;
            if var[i].is_finite() {
                continue;
            }
            let (mut k, mut sz, mut szz, mut vmax) = (0usize, 0.0f64, 0.0f64, 0.0f32);
            for jy in iy.saturating_sub(1)..=(iy + 1).min(n - 1) {
                for jx in ix.saturating_sub(1)..=(ix + 1).min(n - 1) {
                    let j = jx + n * jy;
                    if j != i && var[j].is_finite() {
                        k += 1;
                        let z = mean[j] as f64;
                        sz += z;
                        szz += z * z;
                        vmax = vmax.max(var[j]);
                    }
                }
            }
            if k >= min_known {
                let m = sz / k as f64;
                let spread = (szz / k as f64 - m * m).max(0.0);
                fill.push((i, m as f32, vmax + spread as f32 + GAP_FILL_VARIANCE));
            }
        }
    }
    for &(i, m, v) in fill.iter() {
        mean[i] = m;
        var[i] = v;
    }
}

/// `mu + s kappa`, with `s = 0` giving `mu` even when `kappa = inf`; non-finite -> `+inf`.
fn cvar_of(mu: f64, s: f64, kappa: f64) -> f32 {
    let c = if s == 0.0 { mu } else { mu + s * kappa };
    if c.is_nan() { f32::INFINITY } else { c as f32 }
}

/// Centred running maxima of every row of the `n x n` map `src` (row-major; outside the
/// map the value is `pad`): `out[j][x + n y]` is the largest value of row `y` from
/// `x - widths[j]` to `x + widths[j]`.
///
/// By doubling (a sparse table per row): level `i` holds the maxima of `2^i` consecutive
/// values of the padded rows, each level one elementwise max of the one below with
/// itself shifted, and a window of `2 w + 1` values is the max of two level-`i` entries
/// (`2^i` the largest power of two in it) that cover it. Every pass is a plain loop over
/// contiguous values that the compiler vectorises; the van Herk / Gil-Werman scheme this
/// replaced ran a dependent chain per row (a third of the map's update). The values are
/// CVaRs (never NaN: `cvar_of`), for which a maximum does not depend on the order it is
/// taken in, so both give the same map bit for bit
/// (`row_window_maxima_match_brute_force`).
fn row_window_maxima(
    src: &[f32],
    n: usize,
    widths: &[usize],
    pad: f32,
    out: &mut [Vec<f32>],
    levels: &mut Vec<Vec<f32>>,
) {
    let k = widths.iter().copied().max().unwrap_or(0);
    let stride = n + 2 * k;
    let len = stride * n;
    // The largest window is 2k + 1 values: levels up to its largest power of two.
    let top = (usize::BITS - 1 - (2 * k + 1).leading_zeros()) as usize;
    levels.resize(top + 1, Vec::new());
    let base = &mut levels[0];
    base.clear();
    base.resize(len, pad);
    for y in 0..n {
        base[stride * y + k..stride * y + k + n].copy_from_slice(&src[n * y..n * (y + 1)]);
    }
    for i in 1..=top {
        let (lower, upper) = levels.split_at_mut(i);
        let below = &lower[i - 1];
        let level = &mut upper[0];
        let half = 1 << (i - 1);
        level.clear();
        level.extend_from_slice(below);
        for (l, &b) in level[..len - half].iter_mut().zip(&below[half..]) {
            *l = l.max(b);
        }
    }
    for (o, &w) in out.iter_mut().zip(widths) {
        let i = (usize::BITS - 1 - (2 * w + 1).leading_zeros()) as usize;
        let p = 1usize << i;
        let level = &levels[i];
        o.clear();
        o.resize(n * n, 0.0);
        for y in 0..n {
            // Row y's window for x starts at padded index k + x - w.
            let start = stride * y + k - w;
            let left = &level[start..start + n];
            let right = &level[start + 2 * w + 1 - p..start + 2 * w + 1 - p + n];
            for ((o, &a), &b) in o[n * y..n * (y + 1)].iter_mut().zip(left).zip(right) {
                *o = a.max(b);
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn row_window_maxima_match_brute_force() {
        let mut levels = Vec::new();
        for (n, seed) in [(1usize, 1u64), (7, 2), (37, 3), (100, 4)] {
            // Values with ties, infinities and zeros, as CVaR maps have.
            let src: Vec<f32> = (0..n * n)
                .map(|i| {
                    let h = (i as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15 ^ seed);
                    match h % 11 {
                        0 => f32::INFINITY,
                        1 => 0.0,
                        2 => 1.5,
                        _ => (h % 1000) as f32 / 997.0,
                    }
                })
                .collect();
            let widths = [0usize, 1, 2, 3, 4, 5, 6, 9];
            let mut out = vec![Vec::new(); widths.len()];
            row_window_maxima(&src, n, &widths, 1.877, &mut out, &mut levels);
            for (o, &w) in out.iter().zip(&widths) {
                for y in 0..n {
                    for x in 0..n {
                        let mut want = f32::NEG_INFINITY;
                        for t in x as i64 - w as i64..=x as i64 + w as i64 {
                            let v = if t < 0 || t >= n as i64 {
                                1.877
                            } else {
                                src[t as usize + n * y]
                            };
                            want = want.max(v);
                        }
                        let got = o[x + n * y];
                        assert_eq!(got.to_bits(), want.to_bits(), "n {n} w {w} x {x} y {y}");
                    }
                }
            }
        }
    }

    #[test]
    fn disc_spans_are_a_disc() {
        let d = DiscSpans::new(0.5, 0.1);
        assert_eq!(d.k, 5);
        assert_eq!(d.spans[5], Some(5));
        assert_eq!(d.spans[0], Some(0));
        assert_eq!(d.spans[10], Some(0));
        assert_eq!(d.spans[5 + 3], Some(4));
    }
}
