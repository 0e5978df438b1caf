//! Ground-truth traversability grid and shortest safe paths.
//!
//! Built from the hazards' ground-truth footprints and the true terrain slope, so it is
//! for *experts and scoring only* (expert demonstrations on training worlds, checking
//! that a test world leaves a safe detour); the autonomy must never use it.
//!
//! A cell (centre `p`) of side `cell_m` is free when the body's circumscribed circle at
//! `p` keeps `margin_m` from every dangerous hazard footprint
//! ([`SafetyCheck::clearance`] `> margin_m`), the terrain slope at `p` is below
//! `slope_frac` times the tip-over limit, and the circle lies inside the terrain.
//! Paths are 8-connected A* with Euclidean step costs and the Euclidean heuristic
//! (admissible, so paths are shortest on the grid).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::sim::World;

/// Free/blocked cells over the terrain.
#[derive(Debug, Clone)]
pub struct TraversabilityGrid {
    cell_m: f64,
    nx: usize,
    ny: usize,
    free: Vec<bool>,
}

impl TraversabilityGrid {
    /// Grid of `world` with cells of `cell_m` (> 0), clearance margin `margin_m` and
    /// slope limit `slope_frac * max_tilt`.
    pub fn new(world: &World, cell_m: f64, margin_m: f64, slope_frac: f64) -> Self {
        let cell_m = if cell_m.is_finite() && cell_m > 0.0 {
            cell_m
        } else {
            0.2
        };
        let size = world.terrain.size_m();
        let (nx, ny) = (
            ((size[0] / cell_m) as usize).max(1),
            ((size[1] / cell_m) as usize).max(1),
        );
        let r = world.body.footprint_radius_m();
        let max_slope = slope_frac * world.body.max_tilt_rad;
        let mut free = vec![false; nx * ny];
        for iy in 0..ny {
            for ix in 0..nx {
                let p = [(ix as f64 + 0.5) * cell_m, (iy as f64 + 0.5) * cell_m];
                let inside = p[0] > r && p[1] > r && p[0] < size[0] - r && p[1] < size[1] - r;
                free[iy * nx + ix] = inside
                    && world
                        .safety
                        .clearance(&world.hazards, p)
                        .is_none_or(|c| c.0 > margin_m)
                    && world
                        .terrain
                        .slope(p[0], p[1])
                        .is_some_and(|s| s < max_slope);
            }
        }
        Self {
            cell_m,
            nx,
            ny,
            free,
        }
    }

    /// Cell side, metres.
    pub fn cell_m(&self) -> f64 {
        self.cell_m
    }

    /// Grid dimensions (cells along x, y).
    pub fn dims(&self) -> (usize, usize) {
        (self.nx, self.ny)
    }

    /// Whether the cell containing `p` is free (`false` off the grid).
    pub fn is_free(&self, p: [f64; 2]) -> bool {
        self.index(p).is_some_and(|i| self.free[i])
    }

    /// Fraction of free cells.
    pub fn free_fraction(&self) -> f64 {
        self.free.iter().filter(|f| **f).count() as f64 / self.free.len() as f64
    }

    fn index(&self, p: [f64; 2]) -> Option<usize> {
        if !(p[0] >= 0.0 && p[1] >= 0.0) {
            return None;
        }
        let (ix, iy) = ((p[0] / self.cell_m) as usize, (p[1] / self.cell_m) as usize);
        (ix < self.nx && iy < self.ny).then_some(iy * self.nx + ix)
    }

    fn centre(&self, i: usize) -> [f64; 2] {
        [
            ((i % self.nx) as f64 + 0.5) * self.cell_m,
            ((i / self.nx) as f64 + 0.5) * self.cell_m,
        ]
    }

    /// Shortest 8-connected path of free cell centres from the cell of `a` to the cell of
    /// `b` (both included, `a` and `b` replaced by their cell centres), or `None` when
    /// either is blocked or they are not connected.
    pub fn shortest_path(&self, a: [f64; 2], b: [f64; 2]) -> Option<Vec<[f64; 2]>> {
        let (s, g) = (self.index(a)?, self.index(b)?);
        if !self.free[s] || !self.free[g] {
            return None;
        }
        let goal = self.centre(g);
        let h = |i: usize| {
            let c = self.centre(i);
            (c[0] - goal[0]).hypot(c[1] - goal[1])
        };
        let mut cost = vec![f64::INFINITY; self.free.len()];
        let mut parent = vec![usize::MAX; self.free.len()];
        let mut open = BinaryHeap::new();
        cost[s] = 0.0;
        open.push(Node { f: h(s), i: s });
        while let Some(Node { i, .. }) = open.pop() {
            if i == g {
                let mut path = vec![self.centre(g)];
                let mut k = g;
                while k != s {
                    k = parent[k];
                    path.push(self.centre(k));
                }
                path.reverse();
                return Some(path);
            }
            let (x, y) = ((i % self.nx) as i64, (i / self.nx) as i64);
            for (dx, dy) in NEIGHBOURS {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= self.nx as i64 || ny >= self.ny as i64 {
                    continue;
                }
                let j = ny as usize * self.nx + nx as usize;
                if !self.free[j] {
                    continue;
                }
                // No corner cutting: a diagonal step needs both side cells free.
                if dx != 0 && dy != 0 {
                    let side_a = y as usize * self.nx + nx as usize;
                    let side_b = ny as usize * self.nx + x as usize;
                    if !self.free[side_a] || !self.free[side_b] {
                        continue;
                    }
                }
                let step = if dx != 0 && dy != 0 {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                } * self.cell_m;
                let c = cost[i] + step;
                if c < cost[j] {
                    cost[j] = c;
                    parent[j] = i;
                    open.push(Node { f: c + h(j), i: j });
                }
            }
        }
        None
    }
}

const NEIGHBOURS: [(i64, i64); 8] = [
    (1, 0),
    (-1, 0),
    (0, 1),
    (0, -1),
    (1, 1),
    (1, -1),
    (-1, 1),
    (-1, -1),
];

/// Open-list entry, ordered by smallest `f` first.
#[derive(Debug, Clone, Copy)]
struct Node {
    f: f64,
    i: usize,
}

impl PartialEq for Node {
    fn eq(&self, o: &Self) -> bool {
        self.f.total_cmp(&o.f) == Ordering::Equal && self.i == o.i
    }
}
impl Eq for Node {}
impl PartialOrd for Node {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Node {
    fn cmp(&self, o: &Self) -> Ordering {
        o.f.total_cmp(&self.f).then_with(|| o.i.cmp(&self.i))
    }
}

/// A reference path (world frame) with arc-length parametrisation: turns a ground-truth
/// path into the planner's trajectory format for an expert driver.
#[derive(Debug, Clone)]
pub struct ReferencePath {
    points: Vec<[f64; 2]>,
    arc: Vec<f64>,
    /// Arc length of the last projection (progress never goes back).
    progress: f64,
}

impl ReferencePath {
    /// A path through `points` (repeated points are dropped). `None` for fewer than 2
    /// distinct points.
    pub fn new(points: &[[f64; 2]]) -> Option<Self> {
        let mut pts: Vec<[f64; 2]> = Vec::with_capacity(points.len());
        let mut arc = Vec::with_capacity(points.len());
        for p in points {
            match pts.last() {
                None => {
                    pts.push(*p);
                    arc.push(0.0);
                }
                Some(q) => {
                    let d = (p[0] - q[0]).hypot(p[1] - q[1]);
                    if d > 1e-9 {
                        let s = arc[arc.len() - 1] + d;
                        pts.push(*p);
                        arc.push(s);
                    }
                }
            }
        }
        (pts.len() >= 2).then_some(Self {
            points: pts,
            arc,
            progress: 0.0,
        })
    }

    /// Total length, metres.
    pub fn length(&self) -> f64 {
        self.arc[self.arc.len() - 1]
    }

    /// Point at arc length `s` (clamped to the path).
    pub fn point_at(&self, s: f64) -> [f64; 2] {
        let s = s.clamp(0.0, self.length());
        let i = self
            .arc
            .partition_point(|&a| a < s)
            .clamp(1, self.points.len() - 1);
        let (a, b) = (self.points[i - 1], self.points[i]);
        let t = (s - self.arc[i - 1]) / (self.arc[i] - self.arc[i - 1]);
        [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    }

    /// Projects `p` onto the path, searching forward from the last progress only up to
    /// `window_m` ahead (so a path passing near itself is not short-cut), and returns
    /// the new progress (arc length).
    pub fn advance(&mut self, p: [f64; 2], window_m: f64) -> f64 {
        let mut best = (f64::INFINITY, self.progress);
        let lim = self.progress + window_m.max(0.0);
        for i in 0..self.points.len() - 1 {
            if self.arc[i + 1] < self.progress || self.arc[i] > lim {
                continue;
            }
            let (a, b) = (self.points[i], self.points[i + 1]);
            let len = self.arc[i + 1] - self.arc[i];
            let t = (((p[0] - a[0]) * (b[0] - a[0]) + (p[1] - a[1]) * (b[1] - a[1])) / (len * len))
                .clamp(0.0, 1.0);
            let s = (self.arc[i] + t * len).max(self.progress);
            let q = self.point_at(s);
            let d = (p[0] - q[0]).hypot(p[1] - q[1]);
            if d < best.0 {
                best = (d, s);
            }
        }
        self.progress = best.1;
        self.progress
    }

    /// `n` waypoints `spacing_m` apart along the path ahead of the current progress, in
    /// the rover frame of `pose` (the planner's trajectory format); waypoints past the
    /// end repeat the end point.
    pub fn waypoints_ahead(
        &self,
        pose: vehicle::frame::Pose2,
        n: usize,
        spacing_m: f64,
    ) -> Vec<[f32; 2]> {
        (1..=n)
            .map(|k| {
                let w = self.point_at(self.progress + k as f64 * spacing_m);
                let l = pose.to_local(w);
                [l[0] as f32, l[1] as f32]
            })
            .collect()
    }
}

/// Arc length of a polyline, metres.
pub fn path_length(path: &[[f64; 2]]) -> f64 {
    path.windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use shared::scenario::world::{HazardSpec, RoverSpec, TerrainSpec};

    fn world(hazards: &str) -> World {
        #[derive(serde::Deserialize)]
        struct Sections {
            terrain: TerrainSpec,
            #[serde(default)]
            hazards: Vec<HazardSpec>,
            rover: RoverSpec,
        }
        let text = format!(
            "[terrain]\nsize_m = [20.0, 10.0]\nseed = 1\namplitude_m = 0.0\n{hazards}\n\
             [rover]\nmodel = \"carter\"\nstart = [2.0, 5.0, 0.0]\n"
        );
        let s: Sections = toml::from_str(&text).unwrap();
        World::build(&s.terrain, &s.hazards, &s.rover, None).unwrap()
    }

    #[test]
    fn reference_path_waypoints() {
        let mut p = ReferencePath::new(&[[0.0, 0.0], [2.0, 0.0], [2.0, 0.0], [2.0, 2.0]]).unwrap();
        assert!((p.length() - 4.0).abs() < 1e-12);
        assert_eq!(p.point_at(3.0), [2.0, 1.0]);
        assert!((p.advance([1.0, 0.3], 1.0) - 1.0).abs() < 1e-12);
        let w = p.waypoints_ahead(vehicle::frame::Pose2::new(1.0, 0.0, 0.0), 4, 1.0);
        assert_eq!(w, vec![[1.0, 0.0], [1.0, 1.0], [1.0, 2.0], [1.0, 2.0]]);
        // Progress never goes back.
        assert!((p.advance([0.0, 0.0], 1.0) - 1.0).abs() < 1e-12);
        assert!(ReferencePath::new(&[[1.0, 1.0], [1.0, 1.0]]).is_none());
    }

    #[test]
    fn open_ground_path_is_straight() {
        let w = world("");
        let g = TraversabilityGrid::new(&w, 0.2, 0.1, 0.8);
        let p = g.shortest_path([2.0, 5.0], [18.0, 5.0]).unwrap();
        assert!((path_length(&p) - 16.0).abs() < 0.01, "{}", path_length(&p));
    }

    #[test]
    fn path_detours_around_a_ditch_and_a_wall_disconnects() {
        let w = world(
            "[[hazards]]\nkind = \"ditch\"\nfrom = [10.0, 0.0]\nto = [10.0, 7.0]\nwidth_m = 1.0\ndepth_m = 0.5\n",
        );
        let g = TraversabilityGrid::new(&w, 0.2, 0.1, 0.8);
        let p = g.shortest_path([2.0, 5.0], [18.0, 5.0]).unwrap();
        assert!(path_length(&p) > 16.5);
        for q in &p {
            assert!(w.safety.clearance(&w.hazards, *q).unwrap().0 > 0.1);
        }
        let w = world(
            "[[hazards]]\nkind = \"ditch\"\nfrom = [10.0, -1.0]\nto = [10.0, 11.0]\nwidth_m = 1.0\ndepth_m = 0.5\n",
        );
        let g = TraversabilityGrid::new(&w, 0.2, 0.1, 0.8);
        assert!(g.shortest_path([2.0, 5.0], [18.0, 5.0]).is_none());
        assert!(!g.is_free([10.0, 5.0]) && g.is_free([5.0, 5.0]));
    }
}
