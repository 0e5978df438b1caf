//! Start and goal sets for randomized trials.
//!
//! Trial `i` uses a ChaCha8 generator seeded with `[trials] seed` on stream `i`, so each
//! trial is reproducible on its own and adding trials never changes earlier ones. It
//! draws a start point uniformly in `start_region` and a goal point uniformly in
//! `goal_region` until (at most [`MAX_DRAWS`] draws):
//!
//! - both are on the terrain, at least the body's footprint radius plus 0.5 m from its
//!   edge, and at least `clearance_m` plus the footprint radius from every hazard
//!   footprint (of any severity);
//! - the start-goal distance is at least `min_distance_m`.
//!
//! Start yaw: the bearing from start to goal plus a uniform jitter in
//! `+-yaw_jitter_deg`. Goal pose: the goal point facing along the start->goal bearing.
//! Goal image pose: `goal_image_backoff_m` before the goal on the start->goal line, facing
//! the goal, so the goal image shows the goal's survey flag ahead (the camera at the
//! goal itself would stand on the flag).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared::scenario::world::TrialsSpec;

use super::body::BodyProfile;
use super::hazards::Hazard;
use super::terrain::Terrain;
use super::{Result, WorldError, check_non_negative, check_positive, check_region, invalid};
use vehicle::frame::Pose2;

/// Draws per trial before giving up.
pub const MAX_DRAWS: usize = 10_000;

/// One randomized trial.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Trial {
    pub index: u32,
    /// Start pose of the rover.
    pub start: Pose2,
    /// Goal pose (its point is what `goal_reached` measures against).
    pub goal: Pose2,
    /// Pose the goal image is rendered from.
    pub goal_image_pose: Pose2,
    /// Reached when the rover's reference point is within this of the goal, metres.
    pub goal_tolerance_m: f64,
    /// Mission-time limit, seconds.
    pub time_limit_s: f64,
}

impl Trial {
    /// Straight-line start-goal distance, metres.
    pub fn distance_m(&self) -> f64 {
        (self.goal.x - self.start.x).hypot(self.goal.y - self.start.y)
    }
}

/// Checks a `[trials]` section.
pub fn validate(spec: &TrialsSpec) -> Result<()> {
    check_region("trials.start_region", spec.start_region)?;
    check_region("trials.goal_region", spec.goal_region)?;
    check_non_negative("trials.min_distance_m", spec.min_distance_m)?;
    check_positive("trials.goal_tolerance_m", spec.goal_tolerance_m)?;
    check_non_negative("trials.goal_image_backoff_m", spec.goal_image_backoff_m)?;
    check_non_negative("trials.yaw_jitter_deg", spec.yaw_jitter_deg)?;
    check_non_negative("trials.clearance_m", spec.clearance_m)?;
    check_positive("trials.time_limit_s", spec.time_limit_s)?;
    if spec.yaw_jitter_deg > 180.0 {
        return Err(invalid(
            "trials.yaw_jitter_deg",
            format!("must be at most 180, got {}", spec.yaw_jitter_deg),
        ));
    }
    Ok(())
}

/// Trial `index` of `spec` in this world.
pub fn trial(
    spec: &TrialsSpec,
    terrain: &Terrain,
    hazards: &[Hazard],
    body: &BodyProfile,
    index: u32,
) -> Result<Trial> {
    validate(spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    rng.set_stream(u64::from(index));
    let radius = body.footprint_radius_m();
    let size = terrain.size_m();
    let margin = radius + 0.5;
    let ok = |p: [f64; 2]| {
        p[0] >= margin
            && p[1] >= margin
            && p[0] <= size[0] - margin
            && p[1] <= size[1] - margin
            && hazards
                .iter()
                .all(|h| h.footprint().signed_distance(p) >= spec.clearance_m + radius)
    };
    let draw = |rng: &mut ChaCha8Rng, r: [f64; 4]| {
        [rng.random_range(r[0]..r[2]), rng.random_range(r[1]..r[3])]
    };
    for _ in 0..MAX_DRAWS {
        let s = draw(&mut rng, spec.start_region);
        let g = draw(&mut rng, spec.goal_region);
        let jitter = spec.yaw_jitter_deg.to_radians() * (2.0 * rng.random::<f64>() - 1.0);
        let d = (g[0] - s[0]).hypot(g[1] - s[1]);
        if d < spec.min_distance_m.max(1e-6) || !ok(s) || !ok(g) {
            continue;
        }
        let bearing = (g[1] - s[1]).atan2(g[0] - s[0]);
        let back = spec.goal_image_backoff_m.min(d);
        let img = [g[0] - back * bearing.cos(), g[1] - back * bearing.sin()];
        return Ok(Trial {
            index,
            start: Pose2::new(s[0], s[1], vehicle::frame::wrap_angle(bearing + jitter)),
            goal: Pose2::new(g[0], g[1], bearing),
            goal_image_pose: Pose2::new(img[0], img[1], bearing),
            goal_tolerance_m: spec.goal_tolerance_m,
            time_limit_s: spec.time_limit_s,
        });
    }
    Err(WorldError::Trials(format!(
        "trial {index}: no start/goal pair in start_region {:?} / goal_region {:?} satisfies \
         min_distance_m = {} and clearance_m = {} after {MAX_DRAWS} draws",
        spec.start_region, spec.goal_region, spec.min_distance_m, spec.clearance_m
    )))
}

/// All `spec.count` trials.
pub fn trials(
    spec: &TrialsSpec,
    terrain: &Terrain,
    hazards: &[Hazard],
    body: &BodyProfile,
) -> Result<Vec<Trial>> {
    (0..spec.count)
        .map(|i| trial(spec, terrain, hazards, body, i))
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::hazards::expand;
    use shared::scenario::world::HazardSpec;

    fn spec() -> TrialsSpec {
        toml::from_str(
            "count = 20\nseed = 3\nstart_region = [1.0, 1.0, 5.0, 9.0]\ngoal_region = [15.0, 1.0, 19.0, 9.0]\n",
        )
        .unwrap()
    }

    #[test]
    fn trials_are_reproducible_and_respect_constraints() {
        let t = Terrain::flat([20.0, 10.0], 0.1, [100; 3]).unwrap();
        let hz = expand(
            &[HazardSpec::Crater {
                at: [17.0, 5.0],
                radius_m: 1.5,
                depth_m: 0.5,
                rim_height_m: None,
                severity: None,
            }],
            [20.0, 10.0],
        )
        .unwrap();
        let body = BodyProfile::carter();
        let a = trials(&spec(), &t, &hz, &body).unwrap();
        let b = trials(&spec(), &t, &hz, &body).unwrap();
        assert_eq!(a, b);
        let five = trial(&spec(), &t, &hz, &body, 5).unwrap();
        assert_eq!(five, a[5], "a trial does not depend on the others");
        for tr in &a {
            assert!(tr.distance_m() >= 6.0);
            let gd = hz[0].footprint().signed_distance([tr.goal.x, tr.goal.y]);
            assert!(gd >= 1.0 + body.footprint_radius_m());
            let bearing = (tr.goal.y - tr.start.y).atan2(tr.goal.x - tr.start.x);
            assert!(
                vehicle::frame::wrap_angle(tr.start.yaw - bearing).abs()
                    <= 20f64.to_radians() + 1e-9
            );
            let back = (tr.goal.x - tr.goal_image_pose.x).hypot(tr.goal.y - tr.goal_image_pose.y);
            assert!((back - 2.0).abs() < 1e-9);
        }
        assert_ne!(a[0].start, a[1].start);
    }

    #[test]
    fn impossible_trials_fail_clearly() {
        let t = Terrain::flat([20.0, 10.0], 0.1, [100; 3]).unwrap();
        let mut s = spec();
        s.min_distance_m = 100.0;
        let e = trials(&s, &t, &[], &BodyProfile::carter())
            .unwrap_err()
            .to_string();
        assert!(e.contains("min_distance_m"), "{e}");
        let mut s = spec();
        s.goal_region = [5.0, 5.0, 4.0, 6.0];
        let e = trials(&s, &t, &[], &BodyProfile::carter())
            .unwrap_err()
            .to_string();
        assert!(e.contains("trials.goal_region"), "{e}");
    }
}
