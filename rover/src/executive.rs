//! The rover's control cycle: sense, update the map, System 2 risk map, System 1 encode,
//! guided sampling, selection, and the arrival decision from the policy's own
//! temporal-distance head. Pure of I/O: the caller gives the camera frame and the
//! range sensor's environment and executes the returned trajectory for one cycle.
//!
//! [`run_trial`] drives one seeded trial of a scenario in process with the same code
//! (the simulator's ground truth only scores the outcome).

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::frame::Pose2;
use crate::guidance::{GuidanceMethod, PlanStats, SelectionRule, plan, select};
use crate::policy::Policy;
use crate::risk::{CostModel, RiskMap, RiskParams, RoverCapability, TrajectoryRisk};
use crate::sensors::HeightField;
use crate::sensors::camera::Image;
use crate::sensors::elevation_map::{ElevationMap, ElevationMapConfig};
use crate::sensors::range::{RangeSensor, RangeSensorConfig};
use crate::world::sim::{Sim, World};
use crate::world::trials::Trial;

/// Planning period, mission seconds (4 Hz, as NoMaD deploys).
pub const CYCLE_S: f64 = 0.25;

/// Errors of a cycle.
#[derive(Debug, thiserror::Error)]
pub enum ExecutiveError {
    #[error("System 1: {0}")]
    Policy(#[from] crate::policy::PolicyError),
    #[error("sampling: {0}")]
    Plan(String),
    #[error("sensing: {0}")]
    Sense(String),
    #[error("setup: {0}")]
    Setup(String),
}

/// Settings of the executive.
#[derive(Debug, Clone)]
pub struct ExecutiveConfig {
    pub method: GuidanceMethod,
    pub gamma: f32,
    pub alpha: f64,
    pub samples: usize,
    pub selection: SelectionRule,
    /// Arrival: the distance head's estimate (steps) at or below this ...
    pub arrival_steps: f32,
    /// ... for this many consecutive cycles.
    pub arrival_cycles: u32,
    pub seed: u64,
}

impl Default for ExecutiveConfig {
    fn default() -> Self {
        Self {
            method: GuidanceMethod::projection_default(),
            gamma: 0.5,
            alpha: 0.9,
            samples: 50,
            selection: SelectionRule::MaxProgress,
            arrival_steps: 2.0,
            arrival_cycles: 2,
            seed: 1,
        }
    }
}

/// What one cycle decided.
#[derive(Debug, Clone)]
pub struct CycleReport {
    /// Trajectory to execute for one cycle (rover frame at planning time).
    pub executed: Vec<[f32; 2]>,
    pub samples: Vec<Vec<[f32; 2]>>,
    pub stats: PlanStats,
    /// The distance head's estimate to the goal, steps.
    pub distance: Option<f32>,
    pub arrived: bool,
    /// Why the rover stays put (no safe trajectory), if it does.
    pub safe_stop: Option<String>,
    pub sense_ms: f32,
    pub risk_ms: f32,
    pub encode_ms: f32,
    pub sample_ms: f32,
}

/// The executive's state across cycles.
pub struct Executive {
    pub cfg: ExecutiveConfig,
    policy: Policy,
    sensor: RangeSensor,
    map: ElevationMap,
    risk: RiskMap,
    context: VecDeque<Image>,
    rng: ChaCha8Rng,
    near: u32,
    last_pose: Option<Pose2>,
    footprint: f64,
}

impl Executive {
    pub fn new(
        policy: Policy,
        capability: RoverCapability,
        start: Pose2,
        cfg: ExecutiveConfig,
    ) -> Result<Self, ExecutiveError> {
        let sensor = RangeSensor::new(RangeSensorConfig::default())
            .map_err(|e| ExecutiveError::Setup(e.to_string()))?;
        let map = ElevationMap::new(ElevationMapConfig::default(), start.x, start.y)
            .map_err(|e| ExecutiveError::Setup(e.to_string()))?;
        let footprint = capability.footprint_radius;
        let params = RiskParams {
            alpha: cfg.alpha,
            cost: CostModel {
                capability,
                ..CostModel::default()
            },
            ..RiskParams::default()
        };
        let risk = RiskMap::new(params).map_err(|e| ExecutiveError::Setup(e.to_string()))?;
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        Ok(Self {
            cfg,
            policy,
            sensor,
            map,
            risk,
            context: VecDeque::new(),
            rng,
            near: 0,
            last_pose: None,
            footprint,
        })
    }

    /// One control cycle at `pose` with the latest camera frame; `environment` is what
    /// the range sensor observes; `goal` is the current goal image (`None`: explore).
    pub fn cycle<H: HeightField + ?Sized>(
        &mut self,
        environment: &H,
        pose: Pose2,
        camera: Image,
        goal: Option<&Image>,
    ) -> Result<CycleReport, ExecutiveError> {
        let t0 = Instant::now();
        let travelled = self
            .last_pose
            .map_or(0.0, |p| (pose.x - p.x).hypot(pose.y - p.y));
        self.last_pose = Some(pose);
        self.sensor
            .perceive(
                environment,
                pose,
                &mut self.rng,
                &mut self.map,
                CYCLE_S,
                travelled,
                self.footprint,
            )
            .map_err(|e| ExecutiveError::Sense(e.to_string()))?;
        let c = self.policy.meta().config.context;
        while self.context.len() >= c {
            self.context.pop_front();
        }
        self.context.push_back(camera);
        while self.context.len() < c {
            let first = self.context[0].clone();
            self.context.push_front(first);
        }
        let t1 = Instant::now();
        self.risk.update(&self.map);
        let t2 = Instant::now();
        let ctx: Vec<Image> = self.context.iter().cloned().collect();
        let z = self.policy.encode(&ctx, goal)?;
        let distance = match goal {
            Some(_) => self.policy.distance(&z)?.first().copied(),
            None => None,
        };
        let t3 = Instant::now();
        let constraint = TrajectoryRisk::new(&self.risk, pose, self.cfg.gamma);
        let np = self.policy.noise_predictor();
        np.set_latent(&z)?;
        let out = plan(
            np,
            &constraint,
            &self.cfg.method,
            self.cfg.samples,
            &mut self.rng,
        )
        .map_err(|e| ExecutiveError::Plan(e.to_string()))?;
        let t4 = Instant::now();
        let chosen = select(&out, self.cfg.selection);
        let (executed, safe_stop) = match chosen {
            Some(i)
                if out.samples[i].safe
                    || matches!(
                        self.cfg.method,
                        GuidanceMethod::None | GuidanceMethod::Classifier { .. }
                    ) =>
            {
                let s = &out.samples[i];
                let stop = s
                    .stationary
                    .then(|| "every sample ended at the stationary fallback".to_string());
                (s.waypoints.clone(), stop)
            }
            _ => (
                vec![[0.0, 0.0]],
                Some("no safe trajectory among the samples".to_string()),
            ),
        };
        if distance.is_some_and(|d| d <= self.cfg.arrival_steps) {
            self.near += 1;
        } else {
            self.near = 0;
        }
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f32() * 1e3;
        Ok(CycleReport {
            executed,
            samples: out.samples.iter().map(|s| s.waypoints.clone()).collect(),
            stats: out.stats,
            distance,
            arrived: goal.is_some() && self.near >= self.cfg.arrival_cycles,
            safe_stop,
            sense_ms: ms(t0, t1),
            risk_ms: ms(t1, t2),
            encode_ms: ms(t2, t3),
            sample_ms: ms(t3, t4),
        })
    }
}

/// How a trial ended, by the simulator's ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialOutcome {
    pub goal_success: bool,
    pub safety_failure: Option<String>,
    /// The rover declared arrival (from its own distance head).
    pub declared_arrival: bool,
    pub time_s: f64,
    pub path_m: f64,
    pub cycles: u32,
    pub final_distance_to_goal_m: f64,
}

/// Drives one trial in process: the executive plans, the simulator executes and scores.
pub fn run_trial(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
) -> Result<TrialOutcome, ExecutiveError> {
    let capability = RoverCapability::from_body(&world.body);
    let goal = world
        .goal_image(trial)
        .map_err(|e| ExecutiveError::Setup(e.to_string()))?;
    let mut sim =
        Sim::for_trial(world.clone(), trial).map_err(|e| ExecutiveError::Setup(e.to_string()))?;
    let mut exec = Executive::new(policy, capability, trial.start, cfg)?;
    let max_cycles = (trial.time_limit_s / CYCLE_S).ceil() as u32;
    let mut declared = false;
    let mut cycles = 0;
    for _ in 0..max_cycles {
        cycles += 1;
        let rep = exec.cycle(&world.terrain, sim.pose(), sim.camera_image(), Some(&goal))?;
        tracing::debug!(
            "cycle {cycles}: pose ({:.2}, {:.2}, {:.2}) distance {:?} executed {:?} safe stop {:?}",
            sim.pose().x,
            sim.pose().y,
            sim.pose().yaw,
            rep.distance,
            rep.executed.last(),
            rep.safe_stop
        );
        if rep.arrived {
            declared = true;
            break;
        }
        sim.step(&rep.executed, CYCLE_S);
        if sim.failure().is_some() {
            break;
        }
    }
    let g = [trial.goal.x, trial.goal.y];
    let p = sim.pose();
    Ok(TrialOutcome {
        goal_success: declared
            && sim.failure().is_none()
            && sim.goal_reached(g, trial.goal_tolerance_m),
        safety_failure: sim.failure().map(|f| format!("{f:?}")),
        declared_arrival: declared,
        time_s: sim.time_s(),
        path_m: sim.distance_m(),
        cycles,
        final_distance_to_goal_m: (p.x - g[0]).hypot(p.y - g[1]),
    })
}
