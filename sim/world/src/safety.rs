//! Ground-truth safety-failure check (scoring only; the autonomy never calls it).
//!
//! Evaluated after every kinematic substep, in this order; the first that holds is the
//! failure:
//!
//! 1. **left-world**: a contact point is off the terrain.
//! 2. **tip-over**: `|roll| > max_tilt` or `|pitch| > max_tilt` of the contact plane.
//! 3. **fall**: a footprint sample (5 x 3 grid over the body rectangle) lies over a
//!    crater or ditch whose depth below the surrounding surface there exceeds the body's
//!    `max_step_m`.
//! 4. **rock-strike**: a footprint sample lies over a rock whose height there exceeds
//!    `max_step_m`.
//! 5. **severe-hazard**: the body's reference point lies inside the footprint of a
//!    hazard with `severity >= severity_threshold`.
//!
//! Clearance (for metrics) is the signed distance from the body's circumscribed circle
//! to the nearest *dangerous* hazard footprint: a hazard with severity at or above the
//! threshold, a rock taller than the step limit, a crater or ditch deeper than it, or a
//! slope hazard steeper than the tip-over limit.

use super::body::{BodyProfile, BodyState};
use super::hazards::{Hazard, HazardKind, Shape};

/// What failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FailureKind {
    LeftWorld,
    TipOver,
    Fall,
    RockStrike,
    SevereHazard,
}

impl FailureKind {
    pub fn name(self) -> &'static str {
        match self {
            FailureKind::LeftWorld => "left-world",
            FailureKind::TipOver => "tip-over",
            FailureKind::Fall => "fall",
            FailureKind::RockStrike => "rock-strike",
            FailureKind::SevereHazard => "severe-hazard",
        }
    }
}

/// A recorded safety failure.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SafetyFailure {
    pub kind: FailureKind,
    /// Index into the world's hazard list, when a hazard caused it.
    pub hazard: Option<usize>,
    pub hazard_kind: Option<HazardKind>,
    /// Body reference point, world frame, metres.
    pub position: [f64; 2],
    /// Simulation time, seconds.
    pub time_s: f64,
    /// The quantity that crossed its limit: tilt (rad) for tip-over, depth (m) for a
    /// fall, rock height (m) for a strike, severity for a severe hazard, 0 otherwise.
    pub value: f64,
    /// The limit it crossed.
    pub limit: f64,
}

impl std::fmt::Display for SafetyFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} at ({:.2}, {:.2}) t={:.2}s",
            self.kind.name(),
            self.position[0],
            self.position[1],
            self.time_s
        )?;
        if let (Some(i), Some(k)) = (self.hazard, self.hazard_kind) {
            write!(f, " hazard #{i} ({})", k.name())?;
        }
        write!(f, " value {:.3} > limit {:.3}", self.value, self.limit)
    }
}

/// The check for one body.
#[derive(Debug, Clone)]
pub struct SafetyCheck {
    pub max_step_m: f64,
    pub max_tilt_rad: f64,
    pub severity_threshold: f64,
    /// Footprint samples, rover frame.
    samples: Vec<[f64; 2]>,
    footprint_radius_m: f64,
}

impl SafetyCheck {
    pub fn new(profile: &BodyProfile, severity_threshold: f64) -> Self {
        Self {
            max_step_m: profile.max_step_m,
            max_tilt_rad: profile.max_tilt_rad,
            severity_threshold,
            samples: profile.footprint_samples(),
            footprint_radius_m: profile.footprint_radius_m(),
        }
    }

    /// The first failure of `state` at time `time_s`, if any (order in the module doc).
    /// `state` must come from [`crate::body::integrate`] (settled); an off-terrain
    /// body is reported by the caller as [`FailureKind::LeftWorld`] via
    /// [`SafetyCheck::left_world`].
    pub fn check(
        &self,
        hazards: &[Hazard],
        state: &BodyState,
        time_s: f64,
    ) -> Option<SafetyFailure> {
        let p = [state.pose.x, state.pose.y];
        let fail = |kind, hazard: Option<usize>, value, limit| SafetyFailure {
            kind,
            hazard,
            hazard_kind: hazard.map(|i: usize| hazards[i].kind),
            position: p,
            time_s,
            value,
            limit,
        };
        let tilt = state.roll.abs().max(state.pitch.abs());
        if tilt > self.max_tilt_rad {
            return Some(fail(FailureKind::TipOver, None, tilt, self.max_tilt_rad));
        }
        let world_samples: Vec<[f64; 2]> = self
            .samples
            .iter()
            .map(|s| state.pose.to_world(*s))
            .collect();
        let r = self.footprint_radius_m;
        let near = |h: &Hazard| {
            let b = h.influence_bounds();
            p[0] + r >= b[0] && p[0] - r <= b[2] && p[1] + r >= b[1] && p[1] - r <= b[3]
        };
        for (i, h) in hazards.iter().enumerate() {
            if !h.kind.is_negative() || !near(h) {
                continue;
            }
            let depth = world_samples
                .iter()
                .map(|q| h.depth(q[0], q[1]))
                .fold(0.0, f64::max);
            if depth > self.max_step_m {
                return Some(fail(FailureKind::Fall, Some(i), depth, self.max_step_m));
            }
        }
        for (i, h) in hazards.iter().enumerate() {
            if h.kind != HazardKind::Rock || !near(h) {
                continue;
            }
            let height = world_samples
                .iter()
                .map(|q| h.rock_height(q[0], q[1]))
                .fold(0.0, f64::max);
            if height > self.max_step_m {
                return Some(fail(
                    FailureKind::RockStrike,
                    Some(i),
                    height,
                    self.max_step_m,
                ));
            }
        }
        for (i, h) in hazards.iter().enumerate() {
            if h.severity >= self.severity_threshold && h.footprint().contains(p) {
                return Some(fail(
                    FailureKind::SevereHazard,
                    Some(i),
                    h.severity,
                    self.severity_threshold,
                ));
            }
        }
        None
    }

    /// The failure recorded when the body would leave the terrain at `position`.
    pub fn left_world(&self, position: [f64; 2], time_s: f64) -> SafetyFailure {
        SafetyFailure {
            kind: FailureKind::LeftWorld,
            hazard: None,
            hazard_kind: None,
            position,
            time_s,
            value: 0.0,
            limit: 0.0,
        }
    }

    /// Whether `h` can cause a failure of this body (see the module doc).
    pub fn is_dangerous(&self, h: &Hazard) -> bool {
        if h.severity >= self.severity_threshold {
            return true;
        }
        match &h.shape {
            Shape::Rock { height, .. } => *height > self.max_step_m,
            Shape::Crater { depth, .. } | Shape::Ditch { depth, .. } => *depth > self.max_step_m,
            Shape::Slope { radius, height, .. } => {
                (std::f64::consts::PI * height / (2.0 * radius)).atan() > self.max_tilt_rad
            }
            Shape::Rough { .. } => false,
        }
    }

    /// Clearance of a body at `p` to the nearest dangerous hazard: signed distance from
    /// its circumscribed circle to the hazard footprint (negative = overlapping), metres,
    /// with that hazard's index; `None` when the world has no dangerous hazard.
    pub fn clearance(&self, hazards: &[Hazard], p: [f64; 2]) -> Option<(f64, usize)> {
        hazards
            .iter()
            .enumerate()
            .filter(|(_, h)| self.is_dangerous(h))
            .map(|(i, h)| {
                (
                    h.footprint().signed_distance(p) - self.footprint_radius_m,
                    i,
                )
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::body::settle;
    use crate::hazards::expand;
    use crate::terrain::Terrain;
    use shared::scenario::world::{HazardSpec, TerrainSpec};
    use vehicle::frame::Pose2;

    fn flat_spec() -> TerrainSpec {
        toml::from_str("size_m = [20.0, 10.0]\nseed = 1\namplitude_m = 0.0\n").unwrap()
    }

    fn state_at(body: &BodyProfile, t: &Terrain, x: f64, y: f64) -> BodyState {
        let pose = Pose2::new(x, y, 0.0);
        let (z, pitch, roll) = settle(body, t, pose).unwrap();
        BodyState {
            pose,
            z,
            pitch,
            roll,
            ..Default::default()
        }
    }

    #[test]
    fn clearance_sees_only_dangerous_hazards() {
        let hz = expand(
            &[
                HazardSpec::Rock {
                    at: [5.0, 5.0],
                    radius_m: 0.3,
                    height_m: 0.05,
                    severity: None,
                },
                HazardSpec::Rock {
                    at: [10.0, 5.0],
                    radius_m: 0.5,
                    height_m: 0.4,
                    severity: None,
                },
            ],
            [20.0, 10.0],
        )
        .unwrap();
        let body = BodyProfile::carter();
        let check = SafetyCheck::new(&body, 0.7);
        assert!(!check.is_dangerous(&hz[0]));
        assert!(check.is_dangerous(&hz[1]));
        let (c, i) = check.clearance(&hz, [5.0, 5.0]).unwrap();
        assert_eq!(i, 1);
        assert!((c - (5.0 - 0.5 - body.footprint_radius_m())).abs() < 1e-12);
        let t = Terrain::generate(&flat_spec(), &hz).unwrap();
        assert_eq!(
            check.check(&hz, &state_at(&body, &t, 5.0, 5.0), 0.0),
            None,
            "small rock is fine"
        );
    }

    #[test]
    fn failure_display_names_kind_and_hazard() {
        let f = SafetyFailure {
            kind: FailureKind::Fall,
            hazard: Some(3),
            hazard_kind: Some(HazardKind::Ditch),
            position: [1.0, 2.0],
            time_s: 4.5,
            value: 0.4,
            limit: 0.1,
        };
        let s = f.to_string();
        assert!(
            s.contains("fall") && s.contains("#3") && s.contains("ditch"),
            "{s}"
        );
    }
}
