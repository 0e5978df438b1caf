//! Learner drives labelled by the expert, for finetuning System 1 (one iteration of
//! DAgger, Ross, Gordon and Bagnell 2011; issue 14, item 5).
//!
//! The expert's own drives (`gen-drives`) never go wrong, so the model never sees the
//! states that lead into a hazard nor what gets it out. Here System 1 drives, as the
//! evaluation's vanilla arm does (unguided, the matched rule, N samples), and at every
//! cycle the expert labels the state the rover is in: the waypoints ahead on its path
//! from where the rover stands, re-planned on the ground-truth grid (without a
//! via-point: the `relabel` expert) whenever the rover is more than
//! [`DaggerOptions::replan_m`] off it. Where the rover stands inside the expert's
//! clearance margin of a hazard, the path starts with a straight step to the nearest free
//! cell within [`ESCAPE_SEARCH_M`] (the way out). Starts and goals are drawn as in
//! `gen-drives` (the same generator per drive index), so the drives are a function of the
//! world, the seed, the index and the model. A drive ends at the goal, at a safety
//! failure, at the time limit, at a latched safe stop, or where the expert finds no path
//! (no label there); a declared arrival away from the goal does
//! not end it. It is written whatever its outcome
//! ([`expert::dataset::write_learner_drive`]).

use std::sync::Arc;

use autonomy::driver::{DriveError, step};
use autonomy::executive::{CYCLE_S, ExecutiveConfig};
use expert::drive::{ADVANCE_WINDOW_M, HORIZON, SPACING_M, drive_rng, sample_spec};
use expert::{Drive, Expert};
use guidance::GuidanceMethod;
use policy::Policy;
use policy::image::model_frame;
use sim::ground_truth::ReferencePath;
use sim::{Trial, World};
use vehicle::ManualClock;
use vehicle::frame::{Pose2, wrap_angle};

use super::{Mismatch, trial_setup};

/// How far from the rover the expert looks for a free cell to lead it out of a hazard's
/// margin, metres.
pub const ESCAPE_SEARCH_M: f64 = 1.5;

/// Settings of the learner drives.
#[derive(Debug, Clone)]
pub struct DaggerOptions {
    /// The executive that drives (unguided: the vanilla arm's).
    pub cfg: ExecutiveConfig,
    /// The expert re-plans from the rover's spot once the rover is this far (metres) from
    /// the expert's path.
    pub replan_m: f64,
}

impl DaggerOptions {
    /// The vanilla arm's executive with `samples` samples and sampling seed `seed`.
    pub fn vanilla(samples: usize, seed: u64) -> Self {
        Self {
            cfg: ExecutiveConfig {
                method: GuidanceMethod::None,
                samples,
                seed,
                ..Default::default()
            },
            replan_m: 0.5,
        }
    }
}

/// Errors of one learner drive.
#[derive(Debug, thiserror::Error)]
pub enum DaggerError {
    #[error("{0}")]
    Spec(#[from] expert::DriveError),
    #[error("{0}")]
    Drive(#[from] DriveError),
    #[error("world: {0}")]
    World(String),
}

/// Drive `index` of `seed` in `world`, System 1 driving and the expert labelling;
/// `Ok(None)` when the expert finds no path from the start.
pub fn learner_drive(
    world: &Arc<World>,
    expert: &Expert,
    relabel: &Expert,
    policy: Policy,
    seed: u64,
    index: u64,
    opts: &DaggerOptions,
) -> Result<Option<Drive>, DaggerError> {
    let mut rng = drive_rng(seed, index);
    let spec = sample_spec(world, expert, &mut rng)?;
    let start = [spec.start.x, spec.start.y];
    let Some(path) = expert.plan(start, spec.goal, &mut rng) else {
        return Ok(None);
    };
    let Some(mut reference) = ReferencePath::new(&path.points) else {
        return Ok(None);
    };
    let bearing = (spec.goal[1] - start[1]).atan2(spec.goal[0] - start[0]);
    let trial = Trial {
        index: u32::try_from(index).unwrap_or(u32::MAX),
        start: spec.start,
        goal: Pose2::new(spec.goal[0], spec.goal[1], wrap_angle(bearing)),
        goal_image_pose: spec.goal_image_pose,
        goal_tolerance_m: spec.goal_tolerance_m,
        time_limit_s: spec.time_limit_s,
    };
    let goal_image = model_frame(
        &world
            .goal_image(&trial)
            .map_err(|e| DaggerError::World(e.to_string()))?,
    );
    let mut cfg = opts.cfg.clone();
    cfg.seed = opts.cfg.seed ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    let (mut exec, mut vehicle, goal) = trial_setup(world, &trial, policy, cfg, Mismatch::None)?;
    let mut drive = Drive {
        spec: spec.clone(),
        path,
        frames: Vec::new(),
        poses: Vec::new(),
        waypoints: Vec::new(),
        commands: Vec::new(),
        goal_image,
        reached: false,
        failure: None,
        distance_m: 0.0,
    };
    let mut clock = ManualClock::default();
    let max_cycles = (spec.time_limit_s / CYCLE_S).ceil() as usize + 1;
    for _ in 0..max_cycles {
        if vehicle.sim.time_s() >= spec.time_limit_s {
            break;
        }
        if vehicle.sim.goal_reached(spec.goal, spec.goal_tolerance_m) {
            drive.reached = true;
            break;
        }
        let pose = vehicle.sim.pose();
        let here = [pose.x, pose.y];
        let s = reference.advance(here, ADVANCE_WINDOW_M);
        let on = reference.point_at(s);
        if (on[0] - here[0]).hypot(on[1] - here[1]) > opts.replan_m {
            let path = relabel
                .nearest_free(here, ESCAPE_SEARCH_M)
                .and_then(|from| {
                    let p = relabel.plan(from, spec.goal, &mut rng)?;
                    let mut points = vec![here];
                    points.extend(p.points);
                    ReferencePath::new(&points)
                });
            match path {
                Some(r) => reference = r,
                // No path from anywhere near: no label, the drive ends.
                None => {
                    tracing::debug!("drive {index}: no expert path from {here:?}");
                    break;
                }
            }
            reference.advance(here, ADVANCE_WINDOW_M);
        }
        let wps = reference.waypoints_ahead(pose, HORIZON, SPACING_M);
        let mut label = [[0f32; 2]; HORIZON];
        label.copy_from_slice(&wps);
        drive.frames.push(model_frame(&vehicle.sim.camera_image()));
        drive
            .poses
            .push([pose.x as f32, pose.y as f32, pose.yaw as f32]);
        drive.waypoints.push(label);
        clock.t = vehicle.sim.time_s();
        let t0 = vehicle.sim.time_s();
        let st = step(
            &mut exec,
            &mut vehicle,
            &clock,
            Some(goal.clone()),
            None,
            &[],
            None,
        )?;
        let after = vehicle.sim.pose();
        let dt = (vehicle.sim.time_s() - t0).max(1e-9);
        drive.commands.push([
            ((after.x - pose.x).hypot(after.y - pose.y) / dt) as f32,
            (wrap_angle(after.yaw - pose.yaw) / dt) as f32,
        ]);
        if let Some(f) = vehicle.sim.failure() {
            drive.failure = Some(super::failure_name(f));
            break;
        }
        if let Some(l) = &st.report.latch {
            tracing::debug!("drive {index}: {l}");
            break;
        }
    }
    drive.distance_m = vehicle.sim.distance_m();
    Ok(Some(drive))
}
