//! One expert drive: sampling its start and goal, driving it with the rover's own
//! controller, and recording what the policy learns from.
//!
//! Sampling (ChaCha8 seeded with the data seed, stream = drive index, so each drive is
//! independent of the others and of the thread that runs it): a start in the world's
//! `[trials] start_region` and a goal in its `goal_region`, swapped with probability
//! 1/2 (so drives go both ways), both free on the expert's widest grid and at least
//! `min_distance_m` apart (at most [`MAX_DRAWS`] draws); start yaw = bearing to the
//! goal + `U[-yaw_jitter, yaw_jitter]`; the goal-image pose is `goal_image_backoff_m`
//! before the goal facing it, as the world's trials.
//!
//! Driving: a render-only survey flag stands at the goal. Every planning cycle
//! ([`CYCLE_S`] = 0.25 s, 4 Hz) the expert projects the rover onto its smoothed path
//! ([`ReferencePath::advance`], 1 m search window), takes [`HORIZON`] = 8 waypoints
//! [`SPACING_M`] = 0.3 m apart ahead on it in the rover frame, and hands them to
//! [`Sim::step`] (the PD tracker at 9 Hz, kinematics at 100 Hz, safety check). Each
//! cycle records, *before* the step: the model frame of the camera image
//! ([`policy::image::model_frame`]), the pose, the 8 waypoints (the action label)
//! and, after the step, the last command `(v, omega)`. The drive ends when the goal is
//! within the tolerance (or, with [`run_drive_to`], within a closer radius: drives that
//! go on to the flag, for a distance head that counts to the goal itself), at a safety
//! failure, or at the time limit.

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use super::planner::{Expert, ExpertPath};
use policy::image::model_frame;
use sim::camera::Image;
use sim::ground_truth::ReferencePath;
use sim::{Sim, World};
use vehicle::frame::{Pose2, wrap_angle};

/// Planning cycle, seconds (4 Hz, NoMaD's deploy rate).
pub const CYCLE_S: f64 = 0.25;
/// Waypoints per action.
pub const HORIZON: usize = 8;
/// Spacing of the expert's waypoints along its path, metres.
pub const SPACING_M: f64 = 0.3;
/// Projection window of the reference path, metres.
pub const ADVANCE_WINDOW_M: f64 = 1.0;
/// Largest number of start/goal draws.
pub const MAX_DRAWS: usize = 10_000;

/// Errors of one drive.
#[derive(Debug, Error)]
pub enum DriveError {
    /// The world has no `[trials]` section to draw starts and goals from.
    #[error("the world has no [trials] section (start and goal regions are needed)")]
    NoTrials,
    /// No free start/goal pair was found.
    #[error("no free start/goal pair at least {0} m apart in {MAX_DRAWS} draws")]
    NoPair(f64),
    /// The end radius is not a positive number of metres.
    #[error("the end radius must be a positive number of metres, got {0}")]
    EndWithin(f64),
    /// The world refused the start.
    #[error("world: {0}")]
    World(#[from] sim::WorldError),
}

/// Where one drive goes.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSpec {
    pub start: Pose2,
    pub goal: [f64; 2],
    pub goal_image_pose: Pose2,
    pub goal_tolerance_m: f64,
    pub time_limit_s: f64,
}

/// A recorded drive.
#[derive(Debug, Clone)]
pub struct Drive {
    pub spec: DriveSpec,
    /// The planned path.
    pub path: ExpertPath,
    /// Model frames, one per cycle.
    pub frames: Vec<Image>,
    /// Poses `(x, y, yaw)` at each frame.
    pub poses: Vec<[f32; 3]>,
    /// The expert's waypoints (rover frame at the frame's pose), the action labels.
    pub waypoints: Vec<[[f32; 2]; HORIZON]>,
    /// Command `(v m/s, omega rad/s)` the controller gave last in the cycle.
    pub commands: Vec<[f32; 2]>,
    /// Model frame of the goal image (from `goal_image_pose`, flag at the goal).
    pub goal_image: Image,
    /// Whether the goal was reached without a safety failure.
    pub reached: bool,
    /// The safety failure, if any (as text).
    pub failure: Option<String>,
    /// Path length driven, metres.
    pub distance_m: f64,
}

/// The random stream of drive `index` under `seed`.
pub fn drive_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index);
    rng
}

/// Draws a start and goal (see the module docs).
pub fn sample_spec<R: Rng + ?Sized>(
    world: &World,
    expert: &Expert,
    rng: &mut R,
) -> Result<DriveSpec, DriveError> {
    let spec = world.trials.as_ref().ok_or(DriveError::NoTrials)?;
    let draw = |r: [f64; 4], rng: &mut R| {
        [
            r[0] + (r[2] - r[0]) * rng.random::<f64>(),
            r[1] + (r[3] - r[1]) * rng.random::<f64>(),
        ]
    };
    for _ in 0..MAX_DRAWS {
        let mut s = draw(spec.start_region, rng);
        let mut g = draw(spec.goal_region, rng);
        if rng.random::<bool>() {
            std::mem::swap(&mut s, &mut g);
        }
        let d = (g[0] - s[0]).hypot(g[1] - s[1]);
        if d < spec.min_distance_m || !expert.is_free(s) || !expert.is_free(g) {
            continue;
        }
        let bearing = (g[1] - s[1]).atan2(g[0] - s[0]);
        let jitter = spec.yaw_jitter_deg.to_radians() * (2.0 * rng.random::<f64>() - 1.0);
        let back = spec.goal_image_backoff_m.min(d);
        return Ok(DriveSpec {
            start: Pose2::new(s[0], s[1], wrap_angle(bearing + jitter)),
            goal: g,
            goal_image_pose: Pose2::new(
                g[0] - back * bearing.cos(),
                g[1] - back * bearing.sin(),
                bearing,
            ),
            goal_tolerance_m: spec.goal_tolerance_m,
            time_limit_s: spec.time_limit_s,
        });
    }
    Err(DriveError::NoPair(spec.min_distance_m))
}

/// Samples, plans and drives one drive; `Ok(None)` when the expert finds no path.
pub fn run_drive(
    world: &Arc<World>,
    expert: &Expert,
    seed: u64,
    index: u64,
) -> Result<Option<Drive>, DriveError> {
    run_drive_to(world, expert, seed, index, None)
}

/// As [`run_drive`], but the drive ends only when the goal is within `end_within_m`
/// (at most the world's tolerance; `None`: the tolerance). The start, goal and path are
/// those of [`run_drive`] (the same random stream); only the end differs, so the frames
/// are those of [`run_drive`] followed by the ones inside the tolerance.
pub fn run_drive_to(
    world: &Arc<World>,
    expert: &Expert,
    seed: u64,
    index: u64,
    end_within_m: Option<f64>,
) -> Result<Option<Drive>, DriveError> {
    let mut rng = drive_rng(seed, index);
    let mut spec = sample_spec(world, expert, &mut rng)?;
    if let Some(r) = end_within_m {
        if !(r.is_finite() && r > 0.0) {
            return Err(DriveError::EndWithin(r));
        }
        spec.goal_tolerance_m = spec.goal_tolerance_m.min(r);
    }
    let start = [spec.start.x, spec.start.y];
    let Some(path) = expert.plan(start, spec.goal, &mut rng) else {
        return Ok(None);
    };
    let Some(mut reference) = ReferencePath::new(&path.points) else {
        return Ok(None);
    };
    let flag = world.goal_flag(spec.goal);
    let goal_state = world
        .settle(spec.goal_image_pose)
        .ok_or(sim::WorldError::OffTerrain {
            x: spec.goal_image_pose.x,
            y: spec.goal_image_pose.y,
        })?;
    let goal_image = model_frame(&world.render(&goal_state, &[flag]));
    let mut sim = Sim::new(Arc::clone(world), spec.start)?;
    sim.set_flags(vec![flag]);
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
    while sim.time_s() < spec.time_limit_s {
        if sim.goal_reached(spec.goal, spec.goal_tolerance_m) {
            drive.reached = true;
            break;
        }
        let pose = sim.pose();
        reference.advance([pose.x, pose.y], ADVANCE_WINDOW_M);
        let wps = reference.waypoints_ahead(pose, HORIZON, SPACING_M);
        let mut label = [[0f32; 2]; HORIZON];
        label.copy_from_slice(&wps);
        drive.frames.push(model_frame(&sim.camera_image()));
        drive
            .poses
            .push([pose.x as f32, pose.y as f32, pose.yaw as f32]);
        drive.waypoints.push(label);
        let report = sim.step(&wps, CYCLE_S);
        drive.commands.push([
            report.last_command.v as f32,
            report.last_command.omega as f32,
        ]);
        if let Some(f) = report.failure {
            drive.failure = Some(f.to_string());
            break;
        }
    }
    drive.distance_m = sim.distance_m();
    Ok(Some(drive))
}
