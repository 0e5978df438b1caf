//! Waypoint-tracking PD controller (NoMaD deploys a PD controller at about 9 Hz).
//!
//! Input: a trajectory of waypoints in the rover frame at planning time (the format of
//! [`risk::constraint`]: metres, x forward, y left, the rover at the origin, which is
//! not a waypoint). The tracker stores it in the world frame as a polyline starting at
//! the planning position, then at each control tick (9 Hz):
//!
//! 1. projects the current position onto the polyline (never moving backwards along it)
//!    at arc length `s`, and takes the carrot point at arc length `s + lookahead_m`
//!    (clamped to the last waypoint); `remaining` is the arc length from `s` to the end;
//! 2. heading error `e = atan2(y_c, x_c)` of the carrot in the current rover frame;
//! 3. `omega = k_heading * e + k_heading_d * (e - e_prev) * rate_hz`;
//! 4. `v = min(k_speed * remaining, max_speed) * max(0, cos e)`, and `v = 0` when
//!    `|e| > turn_in_place_rad` (turn on the spot first) or `remaining < stop_m`
//!    (then `omega = 0` too: the trajectory is done).
//!
//! The body clamps `v`, `omega` to its limits and applies its acceleration limits.

use vehicle::frame::Pose2;

/// A velocity command: forward speed m/s, turn rate rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Command {
    pub v: f64,
    pub omega: f64,
}

/// Controller gains and rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerConfig {
    /// Control rate, Hz. Default 9 (NoMaD's deploy).
    pub rate_hz: f64,
    /// Carrot distance along the trajectory, metres. Default 0.4.
    pub lookahead_m: f64,
    /// Proportional heading gain, 1/s. Default 2.0 (a 0.5 s heading time constant).
    pub k_heading: f64,
    /// Derivative heading gain, s * (1/s) = dimensionless. Default 0.1.
    pub k_heading_d: f64,
    /// Speed gain on the remaining arc length, 1/s. Default 1.5.
    pub k_speed: f64,
    /// Heading error above which the rover turns in place, radians. Default 1.0.
    pub turn_in_place_rad: f64,
    /// Remaining arc length below which the rover stops, metres. Default 0.03.
    pub stop_m: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            rate_hz: 9.0,
            lookahead_m: 0.4,
            k_heading: 2.0,
            k_heading_d: 0.1,
            k_speed: 1.5,
            turn_in_place_rad: 1.0,
            stop_m: 0.03,
        }
    }
}

/// Tracks one trajectory at a time.
#[derive(Debug, Clone)]
pub struct WaypointTracker {
    cfg: ControllerConfig,
    /// World-frame polyline, starting at the planning position.
    path: Vec<[f64; 2]>,
    /// Cumulative arc length at each vertex.
    arc: Vec<f64>,
    /// Segment index of the last projection (progress never goes back).
    seg: usize,
    prev_error: Option<f64>,
}

impl WaypointTracker {
    pub fn new(cfg: ControllerConfig) -> Self {
        Self {
            cfg,
            path: Vec::new(),
            arc: Vec::new(),
            seg: 0,
            prev_error: None,
        }
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// Starts tracking `waypoints` (rover frame of `planning_pose`). Non-finite
    /// waypoints end the trajectory at the last finite one.
    pub fn set_trajectory(&mut self, planning_pose: Pose2, waypoints: &[[f32; 2]]) {
        self.path.clear();
        self.arc.clear();
        self.path.push([planning_pose.x, planning_pose.y]);
        self.arc.push(0.0);
        for w in waypoints {
            if !(w[0].is_finite() && w[1].is_finite()) {
                break;
            }
            let p = planning_pose.to_world([f64::from(w[0]), f64::from(w[1])]);
            let last = self.path[self.path.len() - 1];
            let d = (p[0] - last[0]).hypot(p[1] - last[1]);
            if d > 1e-9 {
                let s = self.arc[self.arc.len() - 1] + d;
                self.path.push(p);
                self.arc.push(s);
            }
        }
        self.seg = 0;
    }

    /// Total arc length of the current trajectory, metres.
    pub fn length(&self) -> f64 {
        self.arc.last().copied().unwrap_or(0.0)
    }

    /// Command at the current pose (one control tick).
    pub fn command(&mut self, pose: Pose2, max_speed: f64) -> Command {
        if self.path.len() < 2 {
            self.prev_error = None;
            return Command::default();
        }
        let p = [pose.x, pose.y];
        // Project onto segments from the current one forward; keep the closest.
        let mut best = (f64::INFINITY, self.seg, 0.0);
        for i in self.seg..self.path.len() - 1 {
            let (a, b) = (self.path[i], self.path[i + 1]);
            let ab = [b[0] - a[0], b[1] - a[1]];
            let len = self.arc[i + 1] - self.arc[i];
            let t = (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / (len * len)).clamp(0.0, 1.0);
            let q = [a[0] + t * ab[0], a[1] + t * ab[1]];
            let d = (p[0] - q[0]).hypot(p[1] - q[1]);
            if d < best.0 - 1e-9 {
                best = (d, i, self.arc[i] + t * len);
            }
        }
        self.seg = best.1;
        let s = best.2;
        let total = self.length();
        let remaining = total - s;
        if remaining < self.cfg.stop_m {
            self.prev_error = None;
            return Command::default();
        }
        let carrot = self.point_at((s + self.cfg.lookahead_m).min(total));
        let local = pose.to_local(carrot);
        let e = local[1].atan2(local[0]);
        let de = self
            .prev_error
            .map_or(0.0, |prev| (e - prev) * self.cfg.rate_hz);
        self.prev_error = Some(e);
        let omega = self.cfg.k_heading * e + self.cfg.k_heading_d * de;
        let v = if e.abs() > self.cfg.turn_in_place_rad {
            0.0
        } else {
            (self.cfg.k_speed * remaining).min(max_speed) * e.cos().max(0.0)
        };
        Command { v, omega }
    }

    /// Point at arc length `s` along the polyline.
    fn point_at(&self, s: f64) -> [f64; 2] {
        let n = self.path.len();
        for i in 0..n - 1 {
            if s <= self.arc[i + 1] {
                let t = (s - self.arc[i]) / (self.arc[i + 1] - self.arc[i]);
                let (a, b) = (self.path[i], self.path[i + 1]);
                return [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            }
        }
        self.path[n - 1]
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::body::{BodyProfile, BodyState, integrate};
    use crate::terrain::Terrain;

    /// Drives the carter along a world-frame path with receding-horizon replanning every
    /// 0.25 s (the path re-expressed in the rover frame, as the planner would) and
    /// returns the largest distance from the path and the final pose.
    fn drive(path: &[[f64; 2]], seconds: f64) -> (f64, Pose2) {
        let body = BodyProfile::carter();
        let terrain = Terrain::flat([30.0, 30.0], 0.1, [100; 3]).unwrap();
        let mut s = BodyState {
            pose: Pose2::new(path[0][0], path[0][1], 0.0),
            ..Default::default()
        };
        let mut tracker = WaypointTracker::new(ControllerConfig::default());
        let dt = 0.01;
        let mut worst: f64 = 0.0;
        let mut cmd = Command::default();
        let steps = (seconds / dt) as usize;
        for k in 0..steps {
            if k % 25 == 0 {
                // The rest of the path: vertices after the one nearest to the rover.
                let near = (0..path.len())
                    .min_by(|&a, &b| {
                        let da = (path[a][0] - s.pose.x).hypot(path[a][1] - s.pose.y);
                        let db = (path[b][0] - s.pose.x).hypot(path[b][1] - s.pose.y);
                        da.total_cmp(&db)
                    })
                    .unwrap();
                let local: Vec<[f32; 2]> = path[(near + 1).min(path.len() - 1)..]
                    .iter()
                    .map(|p| {
                        let l = s.pose.to_local(*p);
                        [l[0] as f32, l[1] as f32]
                    })
                    .collect();
                tracker.set_trajectory(s.pose, &local);
            }
            if (k as f64 * dt * 9.0).fract() < 9.0 * dt {
                cmd = tracker.command(s.pose, body.max_speed_mps);
            }
            s = integrate(&body, &terrain, &s, cmd.v, cmd.omega, dt).unwrap();
            let d = path
                .windows(2)
                .map(|w| crate::hazards::segment_distance([s.pose.x, s.pose.y], w[0], w[1]))
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(d);
        }
        (worst, s.pose)
    }

    #[test]
    fn tracks_a_straight_line() {
        let path: Vec<[f64; 2]> = (0..=10).map(|i| [2.0 + i as f64, 5.0]).collect();
        let (worst, end) = drive(&path, 25.0);
        assert!(worst < 0.02, "deviation {worst}");
        assert!((end.x - 12.0).abs() < 0.05, "end {end:?}");
    }

    #[test]
    fn tracks_a_curve() {
        // Quarter circle of radius 4 m around (2, 9), from (2, 5) heading +x to (6, 9).
        let path: Vec<[f64; 2]> = (0..=20)
            .map(|i| {
                let a =
                    -std::f64::consts::FRAC_PI_2 + i as f64 / 20.0 * std::f64::consts::FRAC_PI_2;
                [2.0 + 4.0 * a.cos(), 9.0 + 4.0 * a.sin()]
            })
            .collect();
        let (worst, end) = drive(&path, 25.0);
        assert!(worst < 0.1, "deviation {worst}");
        assert!((end.x - 6.0).hypot(end.y - 9.0) < 0.1, "end {end:?}");
    }

    #[test]
    fn empty_trajectory_stops() {
        let mut t = WaypointTracker::new(ControllerConfig::default());
        t.set_trajectory(Pose2::default(), &[]);
        assert_eq!(t.command(Pose2::default(), 0.5), Command::default());
        t.set_trajectory(Pose2::default(), &[[f32::NAN, 0.0]]);
        assert_eq!(t.command(Pose2::default(), 0.5), Command::default());
    }

    #[test]
    fn waypoint_behind_turns_in_place() {
        let mut t = WaypointTracker::new(ControllerConfig::default());
        t.set_trajectory(Pose2::default(), &[[-1.0, 0.1]]);
        let c = t.command(Pose2::default(), 0.5);
        assert_eq!(c.v, 0.0);
        assert!(c.omega > 1.0);
    }
}
