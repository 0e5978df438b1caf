//! The privileged expert planner: A* on the ground-truth traversability grid, a random
//! via-point for multimodality, and line-of-sight + Chaikin smoothing.
//!
//! Ground truth ([`TraversabilityGrid`]): a 0.2 m cell is free when the body's
//! circumscribed circle keeps `margin` from every dangerous hazard footprint and the
//! true slope is below `slope_frac` (0.7) of the tip-over limit. Grids with margins
//! 0.3, 0.2 and 0.1 m are tried widest first (narrow gaps only admit the smaller ones),
//! as in the world's closed-loop expert test.
//!
//! Randomisation (so that drives pass obstacles on both sides, which gives the diffusion
//! policy multimodal demonstrations): with probability `via_probability` the path goes
//! through a via-point `m + side * d * n`, with `m` the point at fraction
//! `f ~ U[0.3, 0.7]` of the start-goal line, `n` its left normal, `side = +-1` with equal
//! probability and `d ~ U[via_offset_m]`; up to 10 draws, the first one on a free cell
//! is used. The path is `A*(start, via) + A*(via, goal)`.
//!
//! Smoothing: greedy line-of-sight shortcuts (from each kept point, the farthest later
//! point whose straight segment stays on free cells, checked every `cell/4`), then
//! `chaikin_iterations` rounds of Chaikin corner cutting (each segment `a b` becomes
//! `3/4 a + 1/4 b`, `1/4 a + 3/4 b`, endpoints kept), a round being kept only when all of
//! its segments stay on free cells.

use rand::Rng;

use sim::World;
use sim::ground_truth::TraversabilityGrid;

/// Settings of the expert planner.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Grid cell, metres.
    pub cell_m: f64,
    /// Clearance margins tried, widest first, metres.
    pub margins_m: Vec<f64>,
    /// Slope limit as a fraction of the tip-over limit.
    pub slope_frac: f64,
    /// Probability of routing through a random via-point.
    pub via_probability: f64,
    /// Range of the via-point's lateral offset, metres.
    pub via_offset_m: [f64; 2],
    /// Chaikin rounds after the shortcut pass.
    pub chaikin_iterations: usize,
}

impl Default for ExpertConfig {
    /// 0.2 m cells, margins 0.3/0.2/0.1 m, slope below 70 % of tip-over, via-point with
    /// probability 0.7 at 1..5 m lateral offset, 2 Chaikin rounds.
    fn default() -> Self {
        Self {
            cell_m: 0.2,
            margins_m: vec![0.3, 0.2, 0.1],
            slope_frac: 0.7,
            via_probability: 0.7,
            via_offset_m: [1.0, 5.0],
            chaikin_iterations: 2,
        }
    }
}

/// A planned expert path (world frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertPath {
    /// Smoothed polyline from the start to the goal (both included exactly).
    pub points: Vec<[f64; 2]>,
    /// The via-point used, if any.
    pub via: Option<[f64; 2]>,
    /// The side of the start-goal line the via-point was on (+1 left, -1 right, 0 none).
    pub side: i8,
    /// Margin of the grid that produced the path, metres.
    pub margin_m: f64,
}

/// The expert: ground-truth grids of one world.
#[derive(Debug, Clone)]
pub struct Expert {
    cfg: ExpertConfig,
    grids: Vec<(f64, TraversabilityGrid)>,
}

impl Expert {
    /// Builds the grids of `world` (one per margin).
    pub fn new(world: &World, cfg: ExpertConfig) -> Self {
        let grids = cfg
            .margins_m
            .iter()
            .map(|&m| {
                (
                    m,
                    TraversabilityGrid::new(world, cfg.cell_m, m, cfg.slope_frac),
                )
            })
            .collect();
        Self { cfg, grids }
    }

    /// Settings.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    /// Whether `p` is free on the widest-margin grid (a good start or goal).
    pub fn is_free(&self, p: [f64; 2]) -> bool {
        self.grids.first().is_some_and(|(_, g)| g.is_free(p))
    }

    /// The same expert (the same grids, not rebuilt) planning without a via-point: the
    /// shortest way.
    pub fn without_via(&self) -> Expert {
        let mut e = self.clone();
        e.cfg.via_probability = 0.0;
        e
    }

    /// The nearest point to `p` within `max_m` that is free on the narrowest grid (rings
    /// of one cell, 16 directions per ring), `p` itself when it is free.
    pub fn nearest_free(&self, p: [f64; 2], max_m: f64) -> Option<[f64; 2]> {
        let (_, grid) = self.grids.last()?;
        if grid.is_free(p) {
            return Some(p);
        }
        let step = grid.cell_m();
        let rings = (max_m / step).ceil() as usize;
        (1..=rings).find_map(|k| {
            let r = k as f64 * step;
            (0..16).find_map(|j| {
                let a = f64::from(j) * std::f64::consts::TAU / 16.0;
                let q = [p[0] + r * a.cos(), p[1] + r * a.sin()];
                grid.is_free(q).then_some(q)
            })
        })
    }

    /// Plans a randomised, smoothed path from `start` to `goal`; `None` when no grid
    /// connects them.
    pub fn plan<R: Rng + ?Sized>(
        &self,
        start: [f64; 2],
        goal: [f64; 2],
        rng: &mut R,
    ) -> Option<ExpertPath> {
        let want_via = rng.random::<f64>() < self.cfg.via_probability;
        // Draw the via-point candidates once, so every grid sees the same randomness.
        let (dx, dy) = (goal[0] - start[0], goal[1] - start[1]);
        let len = dx.hypot(dy).max(1e-9);
        let normal = [-dy / len, dx / len];
        let side: i8 = if rng.random::<bool>() { 1 } else { -1 };
        let [lo, hi] = self.cfg.via_offset_m;
        let candidates: Vec<[f64; 2]> = (0..10)
            .map(|_| {
                let f = rng.random_range(0.3..0.7);
                let d = lo + (hi - lo).max(0.0) * rng.random::<f64>();
                let s = f64::from(side) * d;
                [
                    start[0] + f * dx + s * normal[0],
                    start[1] + f * dy + s * normal[1],
                ]
            })
            .collect();
        for (margin, grid) in &self.grids {
            let via = if want_via {
                candidates.iter().copied().find(|v| grid.is_free(*v))
            } else {
                None
            };
            let raw = match via {
                Some(v) => {
                    let mut a = grid.shortest_path(start, v)?;
                    let b = grid.shortest_path(v, goal)?;
                    a.extend_from_slice(&b[1..]);
                    Some(a)
                }
                None => grid.shortest_path(start, goal),
            };
            let Some(raw) = raw else { continue };
            // Exact endpoints instead of their cell centres.
            let mut pts = vec![start];
            if raw.len() > 2 {
                pts.extend_from_slice(&raw[1..raw.len() - 1]);
            }
            pts.push(goal);
            let points = smooth(grid, &pts, self.cfg.chaikin_iterations);
            return Some(ExpertPath {
                points,
                via,
                side: if via.is_some() { side } else { 0 },
                margin_m: *margin,
            });
        }
        None
    }
}

/// Whether the straight segment `a b` stays on free cells (checked every `cell/4`).
pub fn segment_free(grid: &TraversabilityGrid, a: [f64; 2], b: [f64; 2]) -> bool {
    let d = (b[0] - a[0]).hypot(b[1] - a[1]);
    let n = (d / (grid.cell_m() / 4.0)).ceil().max(1.0) as usize;
    (0..=n).all(|i| {
        let t = i as f64 / n as f64;
        grid.is_free([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])])
    })
}

/// Line-of-sight shortcuts then Chaikin rounds (see the module docs).
pub fn smooth(
    grid: &TraversabilityGrid,
    pts: &[[f64; 2]],
    chaikin_iterations: usize,
) -> Vec<[f64; 2]> {
    if pts.len() < 3 {
        return pts.to_vec();
    }
    let mut out = vec![pts[0]];
    let mut i = 0;
    while i < pts.len() - 1 {
        let mut j = pts.len() - 1;
        while j > i + 1 && !segment_free(grid, pts[i], pts[j]) {
            j -= 1;
        }
        out.push(pts[j]);
        i = j;
    }
    for _ in 0..chaikin_iterations {
        if out.len() < 3 {
            break;
        }
        let mut next = vec![out[0]];
        for w in out.windows(2) {
            let (a, b) = (w[0], w[1]);
            next.push([0.75 * a[0] + 0.25 * b[0], 0.75 * a[1] + 0.25 * b[1]]);
            next.push([0.25 * a[0] + 0.75 * b[0], 0.25 * a[1] + 0.75 * b[1]]);
        }
        next.push(out[out.len() - 1]);
        if next.windows(2).all(|w| segment_free(grid, w[0], w[1])) {
            out = next;
        } else {
            break;
        }
    }
    out
}
