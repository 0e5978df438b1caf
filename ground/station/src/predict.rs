//! The ground's prediction of what the rover will do: the rover's own planner code
//! (`autonomy`), on the planner state the rover downlinked
//! ([`PredictionSnapshot`]), with the same model.
//!
//! - [`Predictor::cycle`]: the snapshot's cycle re-planned, with the rover's settings (the
//!   rover's decision, bit for bit) or a draft command's.
//! - [`Predictor::rollout`]: the next minutes of driving, rolled forward in the ground's
//!   copy of the rover's world model: the downlinked elevation map (no simulator truth).
//!   Each cycle the executive sees a camera frame rendered from that map (and the goal's
//!   survey flag where the goal's position is known) and range returns at the map's known
//!   cells (the map is all the ground knows: nothing is invented where it is unknown);
//!   the body follows the executed trajectory with the simulator's
//!   tracking controller on the map's surface. It ends at arrival (the policy's own
//!   decision), a latched safe stop, when the rover leaves the downlinked map's known
//!   cells, or at the horizon.
//! - [`Predictor::sweep`]: the rollout for each gamma of a list (counterfactual tuning).

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, bail};
use autonomy::executive::{CYCLE_S, CycleReport, Executive};
use autonomy::prediction::{Draft, PredictionSnapshot, predict_cycle};
use autonomy::{CycleInputs, Goal};
use risk::elevation_map::ElevationMap;
use shared::protocol::{KeepOutZone, RiskSettings};
use shared::scenario::world::RoverSpec;
use sim::{BodyProfile, SafetyCheck, Sim, Terrain, World};
use vehicle::{
    Actuators, Clock, Image, Pose2, PoseEstimate, RangeReturn, RangeScan, SensorError, Sensors,
};

/// Most cycles of one rollout (bounds the work of a request): 10 minutes of driving.
pub const MAX_ROLLOUT_CYCLES: usize = 2400;
/// Default horizon of a rollout, mission seconds.
pub const DEFAULT_HORIZON_S: f64 = 120.0;

/// The body the world model drives when the ground has no scenario: the default Carter.
pub fn default_rover() -> RoverSpec {
    RoverSpec {
        model: shared::scenario::world::BodyModel::Carter,
        start: [0.0, 0.0, 0.0],
        length_m: None,
        width_m: None,
        max_speed_mps: None,
        max_turn_rate_rps: None,
        max_accel_mps2: None,
        max_step_m: None,
        max_tilt_deg: None,
        camera_height_m: None,
        severity_threshold: 0.7,
        camera: Default::default(),
        estimation: Default::default(),
    }
}

/// How a rollout ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The policy decided it arrived.
    Arrived,
    /// No safe trajectory for `stop_after_s`: a latched safe stop.
    SafeStop,
    /// The rover left the known part of the downlinked map: beyond it the ground knows
    /// nothing.
    OutOfMap,
    /// The horizon came first.
    Horizon,
    /// The planner refused (a draft setting it cannot use) or failed.
    Error,
}

impl Outcome {
    pub fn as_str(&self) -> &'static str {
        match self {
            Outcome::Arrived => "arrived",
            Outcome::SafeStop => "safe_stop",
            Outcome::OutOfMap => "out_of_map",
            Outcome::Horizon => "horizon",
            Outcome::Error => "error",
        }
    }
}

/// One predicted cycle, world frame.
#[derive(Debug, Clone)]
pub struct PredictedCycle {
    pub t: f64,
    pub pose: Pose2,
    pub executed: Vec<[f64; 2]>,
    pub executed_risk: Option<f32>,
    pub gamma_in_force: f32,
    pub escape: bool,
    pub safe_stop: bool,
    pub distance: Option<f32>,
}

/// A predicted drive.
#[derive(Debug, Clone)]
pub struct Rollout {
    /// The first cycle's full decision (candidates, chosen, executed), rover frame.
    pub first: Option<CycleReport>,
    /// The first cycle's risk map (with the draft's keep-out zones), as downlinked maps
    /// are: its safe set is the one the first cycle planned in.
    pub first_risk: Option<shared::protocol::RiskMapImage>,
    pub cycles: Vec<PredictedCycle>,
    pub outcome: Outcome,
    /// Why it ended, for people.
    pub detail: String,
    /// Mission time of the state it started from.
    pub t0: f64,
    /// Metres driven (body path).
    pub driven_m: f64,
    /// Distance to the goal's position at the start and at the end, when known.
    pub goal_distance: Option<[f64; 2]>,
}

impl Rollout {
    /// Largest executed risk.
    pub fn max_risk(&self) -> Option<f32> {
        self.cycles
            .iter()
            .filter_map(|c| c.executed_risk)
            .reduce(f32::max)
    }
    pub fn escape_cycles(&self) -> usize {
        self.cycles.iter().filter(|c| c.escape).count()
    }
    pub fn safe_stop_cycles(&self) -> usize {
        self.cycles.iter().filter(|c| c.safe_stop).count()
    }
    /// Progress toward the goal's position (start minus end distance), metres.
    pub fn progress_m(&self) -> Option<f64> {
        self.goal_distance.map(|[a, b]| a - b)
    }
    /// Mission seconds predicted.
    pub fn duration_s(&self) -> f64 {
        self.cycles.len() as f64 * CYCLE_S
    }
}

/// The rover's planner on the ground.
pub struct Predictor {
    exec: Executive,
    rover: RoverSpec,
    digest: String,
}

impl Predictor {
    /// The planner for `snap` with the model in `model_dir`, which must be the rover's
    /// (`digest`, from the downlinked message). `rover` is the body the world model
    /// drives (the scenario's `[rover]`).
    pub fn new(
        model_dir: &Path,
        digest: &str,
        snap: &PredictionSnapshot,
        rover: RoverSpec,
    ) -> anyhow::Result<Self> {
        let ours = autonomy::recorder::model_digest(model_dir);
        if !digest.is_empty() && ours != digest {
            bail!(
                "the rover plans with model {}..., {} holds {}...: predict with the rover's model (--model)",
                &digest[..12.min(digest.len())],
                model_dir.display(),
                &ours[..12.min(ours.len())]
            );
        }
        let policy = autonomy::mission::load_policy(model_dir)?;
        let mut cfg = snap.config.clone();
        cfg.deadline_ms = None;
        let exec = Executive::new(policy, snap.capability, snap.plan.inputs.pose, cfg)?;
        Ok(Self {
            exec,
            rover,
            digest: ours,
        })
    }

    /// The model's digest.
    pub fn digest(&self) -> &str {
        &self.digest
    }

    /// The snapshot's cycle re-planned with `draft` (an empty draft: the rover's own
    /// decision). The executive's configuration is the snapshot's.
    pub fn cycle(
        &mut self,
        snap: &PredictionSnapshot,
        draft: &Draft,
    ) -> anyhow::Result<CycleReport> {
        self.exec.cfg = snap.config.clone();
        self.exec.cfg.deadline_ms = None;
        Ok(predict_cycle(&mut self.exec, &snap.plan, draft)?)
    }

    /// The next `horizon_s` of driving from `snap` with `draft` (see the module
    /// documentation).
    pub fn rollout(&mut self, snap: &PredictionSnapshot, draft: &Draft, horizon_s: f64) -> Rollout {
        let t0 = snap.plan.inputs.t;
        let known = &snap.plan.state.map;
        let goal_at = match &draft.goal {
            Some(_) => draft.goal_at,
            None => snap.goal_at,
        };
        let mut ro = Rollout {
            first: None,
            first_risk: None,
            cycles: Vec::new(),
            outcome: Outcome::Horizon,
            detail: String::new(),
            t0,
            driven_m: 0.0,
            goal_distance: None,
        };
        let start = snap.plan.inputs.pose;
        let dist = |p: Pose2| goal_at.map(|g| (g[0] - p.x).hypot(g[1] - p.y));
        let first = match self.cycle(snap, draft) {
            Ok(r) => r,
            Err(e) => {
                ro.outcome = Outcome::Error;
                ro.detail = format!("{e:#}");
                return ro;
            }
        };
        ro.first_risk = autonomy::mission::risk_image(self.exec.risk_map(), snap.cycle);
        let world = match world_model(known, &self.rover) {
            Ok(w) => Arc::new(w),
            Err(e) => {
                ro.outcome = Outcome::Error;
                ro.detail = format!("world model: {e:#}");
                ro.first = Some(first);
                return ro;
            }
        };
        let sim = match Sim::new(world.clone(), start) {
            Ok(s) => s,
            Err(e) => {
                ro.outcome = Outcome::Error;
                ro.detail = format!("world model: the rover's pose is off the map: {e}");
                ro.first = Some(first);
                return ro;
            }
        };
        let mut v = ModelVehicle {
            sim,
            known: known.clone(),
        };
        // The goal's survey flag where the goal was taken (measured: the 10 s position
        // error is smaller with it than without; docs/prediction.md).
        if let Some(g) = goal_at {
            v.sim.set_flags(vec![world.goal_flag(g)]);
        }
        let settings: Option<RiskSettings> = draft
            .settings
            .clone()
            .or_else(|| snap.plan.state.settings.clone());
        let keep_out: Vec<KeepOutZone> = draft
            .keep_out
            .clone()
            .unwrap_or_else(|| snap.plan.inputs.keep_out.clone());
        let goal: Option<Goal> = draft
            .goal
            .clone()
            .unwrap_or_else(|| snap.plan.inputs.goal.clone());
        // How far from a waypoint the risk looks: the footprint and the tracking margin.
        let reach = snap.capability.footprint_radius + risk::risk_map::DEFAULT_TRACKING_MARGIN_M;
        let cycles = ((horizon_s / CYCLE_S).ceil() as usize).clamp(1, MAX_ROLLOUT_CYCLES);
        let mut report = first.clone();
        ro.first = Some(first);
        let mut t = t0;
        for k in 0..cycles {
            if k > 0 {
                let clock = FixedClock(t);
                let inputs = match sense(&mut v, &clock, goal.clone(), settings.clone(), &keep_out)
                {
                    Ok(i) => i,
                    Err(e) => {
                        ro.outcome = Outcome::Error;
                        ro.detail = format!("world model: {e}");
                        break;
                    }
                };
                report = match self.exec.cycle(&inputs) {
                    Ok(r) => r,
                    Err(e) => {
                        ro.outcome = Outcome::Error;
                        ro.detail = format!("planner: {e}");
                        break;
                    }
                };
            }
            let p = report.pose;
            ro.cycles.push(PredictedCycle {
                t,
                pose: p,
                executed: report
                    .executed
                    .iter()
                    .map(|q| p.to_world([f64::from(q[0]), f64::from(q[1])]))
                    .collect(),
                executed_risk: report.executed_risk,
                gamma_in_force: report.gamma_in_force,
                escape: report.escape,
                safe_stop: report.safe_stop.is_some(),
                distance: report.distance,
            });
            if report.arrived {
                ro.outcome = Outcome::Arrived;
                ro.detail = format!(
                    "the policy decides it arrived after {:.1} s (distance estimate {:.1} steps)",
                    t - t0,
                    report.distance.unwrap_or(f32::NAN)
                );
                break;
            }
            // Standing because the candidates run into what the ground does not know:
            // the prediction ends there (the rover itself would be seeing new ground).
            if report.safe_stop.is_some() {
                let unknown = report
                    .candidates
                    .iter()
                    .filter(|c| {
                        c.waypoints.iter().any(|q| {
                            let w = p.to_world([f64::from(q[0]), f64::from(q[1])]);
                            near_unknown(known, w, reach)
                        })
                    })
                    .count();
                if unknown > 0 {
                    ro.outcome = Outcome::OutOfMap;
                    ro.detail = format!(
                        "after {:.1} s the rover stands at the edge of the known map: {unknown} of {} candidates come within its footprint of cells the downlinked map does not know",
                        t - t0,
                        report.candidates.len()
                    );
                    break;
                }
            }
            if let Some(l) = &report.latch {
                ro.outcome = Outcome::SafeStop;
                ro.detail = format!("after {:.1} s: {l}", t - t0);
                break;
            }
            let before = v.sim.pose();
            if let Err(e) = v.track(&report.executed, CYCLE_S) {
                ro.outcome = Outcome::Error;
                ro.detail = format!("world model: {e}");
                break;
            }
            t += CYCLE_S;
            let now = v.sim.pose();
            ro.driven_m += (now.x - before.x).hypot(now.y - before.y);
            let inside = known
                .cell_of(now.x, now.y)
                .is_some_and(|(i, j)| known.is_known(i, j));
            if !inside {
                ro.outcome = Outcome::OutOfMap;
                ro.detail = format!(
                    "after {:.1} s the rover reaches ({:.2}, {:.2}), beyond the known part of the downlinked map",
                    t - t0,
                    now.x,
                    now.y
                );
                break;
            }
        }
        if ro.outcome == Outcome::Horizon {
            ro.detail = format!("still driving at the horizon of {horizon_s:.0} s");
        }
        let end = v.sim.pose();
        ro.goal_distance = dist(start).zip(dist(end)).map(|(a, b)| [a, b]);
        ro
    }

    /// The rollout for every gamma of `gammas` (the draft's other settings, else the
    /// rover's, kept).
    pub fn sweep(
        &mut self,
        snap: &PredictionSnapshot,
        draft: &Draft,
        gammas: &[f64],
        horizon_s: f64,
    ) -> Vec<(f64, Rollout)> {
        let base = draft
            .settings
            .clone()
            .or_else(|| snap.plan.state.settings.clone())
            .unwrap_or_default();
        gammas
            .iter()
            .map(|&g| {
                let mut d = draft.clone();
                d.settings = Some(RiskSettings {
                    gamma: g,
                    escape_gamma: base.escape_gamma.map(|e| e.max(g)),
                    ..base.clone()
                });
                (g, self.rollout(snap, &d, horizon_s))
            })
            .collect()
    }
}

/// Whether a cell within `r` of the world point `w` is unknown in `map` (or outside it).
fn near_unknown(map: &ElevationMap, w: [f64; 2], r: f64) -> bool {
    let res = map.resolution();
    let k = (r / res).ceil() as i64;
    for dj in -k..=k {
        for di in -k..=k {
            let (dx, dy) = (di as f64 * res, dj as f64 * res);
            if dx.hypot(dy) > r {
                continue;
            }
            let known = map
                .cell_of(w[0] + dx, w[1] + dy)
                .is_some_and(|(i, j)| map.is_known(i, j));
            if !known {
                return true;
            }
        }
    }
    false
}

/// The driver's sensing, on the world model (the one closed-loop driver's `sense`).
fn sense(
    v: &mut ModelVehicle,
    clock: &FixedClock,
    goal: Option<Goal>,
    settings: Option<RiskSettings>,
    keep_out: &[KeepOutZone],
) -> Result<CycleInputs, autonomy::DriveError> {
    autonomy::driver::sense(v, clock, goal, settings, keep_out)
}

struct FixedClock(f64);
impl Clock for FixedClock {
    fn now_s(&self) -> f64 {
        self.0
    }
}

/// The rover in the ground's world model: exact pose on the map's surface, camera frames
/// rendered from the map, range returns from the map's known cells.
struct ModelVehicle {
    sim: Sim,
    known: ElevationMap,
}

/// The world model's range sensor: mount height, blind zone and range (the simulated
/// sensor's defaults) and the least noise it reports, metres.
const MODEL_MOUNT_M: f64 = 0.8;
const MODEL_MIN_RANGE_M: f64 = 0.3;
const MODEL_MAX_RANGE_M: f64 = 5.5;
const MODEL_MIN_SIGMA_M: f32 = 0.005;

impl Sensors for ModelVehicle {
    fn pose_estimate(&mut self) -> Result<PoseEstimate, SensorError> {
        let st = self.sim.state();
        Ok(PoseEstimate {
            pose: st.pose,
            z: st.z,
            pitch: st.pitch,
            roll: st.roll,
            sigma_xy: 0.0,
            sigma_yaw: 0.0,
            velocity: [st.v, st.omega],
        })
    }
    fn camera_frame(&mut self) -> Result<Image, SensorError> {
        Ok(self.sim.camera_image())
    }
    /// Returns at the known cells of the downlinked map within the sensor's range (their
    /// mean height, their standard deviation as the noise): the rollout's map stays the
    /// ground's knowledge, neither forgotten nor invented.
    fn range_scan(&mut self) -> Result<RangeScan, SensorError> {
        let st = *self.sim.state();
        let origin = [st.pose.x, st.pose.y, st.z + MODEL_MOUNT_M];
        let (sy, cy) = st.pose.yaw.sin_cos();
        let n = self.known.cells();
        let mut returns = Vec::new();
        for j in 0..n {
            for i in 0..n {
                let Some(c) = self.known.cell(i, j) else {
                    continue;
                };
                let [x, y] = self.known.cell_center(i, j);
                let w = [x - origin[0], y - origin[1], f64::from(c.mean) - origin[2]];
                let d = w[0].hypot(w[1]);
                if !(MODEL_MIN_RANGE_M..=MODEL_MAX_RANGE_M).contains(&d) {
                    continue;
                }
                returns.push(RangeReturn {
                    point: [
                        (cy * w[0] + sy * w[1]) as f32,
                        (-sy * w[0] + cy * w[1]) as f32,
                        w[2] as f32,
                    ],
                    sigma: c.variance.max(0.0).sqrt().max(MODEL_MIN_SIGMA_M),
                });
            }
        }
        Ok(RangeScan {
            mount_height: MODEL_MOUNT_M,
            pitch: 0.0,
            roll: 0.0,
            returns,
        })
    }
}

impl Actuators for ModelVehicle {
    fn track(&mut self, trajectory: &[[f32; 2]], duration_s: f64) -> Result<(), SensorError> {
        self.sim.step(trajectory, duration_s);
        Ok(())
    }
}

/// Colour of the world model's surface (the scenario default regolith), shaded by slope.
const SURFACE_RGB: [f64; 3] = [176.0, 124.0, 86.0];

/// The world model as a simulator world: the known cells' mean heights (unknown cells
/// at the known cells' mean height), coloured regolith shaded by slope; `rover` is the
/// body. (Texturing it with the rover's last camera frame was tried and predicted no
/// better: docs/prediction.md.)
pub fn world_model(map: &ElevationMap, rover: &RoverSpec) -> anyhow::Result<World> {
    let res = map.resolution();
    let n = map.cells();
    let corner = map.corner();
    let (mut sum, mut count) = (0.0f64, 0usize);
    for j in 0..n {
        for i in 0..n {
            if let Some(c) = map.cell(i, j) {
                sum += f64::from(c.mean);
                count += 1;
            }
        }
    }
    if count == 0 {
        bail!("the downlinked map has no known cell");
    }
    let fill = (sum / count as f64) as f32;
    // The terrain spans world [0, max]; the map's window from its corner.
    let nx = ((corner[0] + n as f64 * res) / res).ceil().max(2.0) as usize + 1;
    let ny = ((corner[1] + n as f64 * res) / res).ceil().max(2.0) as usize + 1;
    let mut heights = vec![fill; nx * ny];
    for iy in 0..ny {
        for ix in 0..nx {
            let (x, y) = (ix as f64 * res, iy as f64 * res);
            if let Some(c) = map.at(x, y) {
                heights[iy * nx + ix] = c.mean;
            }
        }
    }
    let mut colors = vec![[0u8; 3]; nx * ny];
    for iy in 0..ny {
        for ix in 0..nx {
            let h = |i: usize, j: usize| f64::from(heights[j.min(ny - 1) * nx + i.min(nx - 1)]);
            let gx = (h(ix + 1, iy) - h(ix.saturating_sub(1), iy)) / (2.0 * res);
            let gy = (h(ix, iy + 1) - h(ix, iy.saturating_sub(1))) / (2.0 * res);
            // Lambert shading with light from the south-west, 45 degrees up.
            let nrm = (1.0 + gx * gx + gy * gy).sqrt();
            let shade = ((0.5 * gx + 0.5 * gy + 0.707) / nrm / 0.707).clamp(0.35, 1.2);
            colors[iy * nx + ix] = SURFACE_RGB.map(|c| (c * shade).clamp(0.0, 255.0) as u8);
        }
    }
    let terrain =
        Terrain::from_parts(nx, ny, res, heights.clone(), colors.clone()).context("world model")?;
    let body = BodyProfile::from_spec(rover).context("the rover body")?;
    let cam = sim::camera::CameraConfig::from_spec(&rover.camera)
        .map_err(|e| anyhow::anyhow!("the rover camera: {e}"))?;
    let safety = SafetyCheck::new(&body, rover.severity_threshold);
    let world = World {
        terrain,
        hazards: Vec::new(),
        body,
        camera: sim::camera::Camera::new(cam),
        safety,
        trials: None,
        start: Pose2::new(rover.start[0], rover.start[1], rover.start[2]),
        estimation: Default::default(),
        keep_out: Vec::new(),
    };
    Ok(world)
}
