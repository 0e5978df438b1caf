//! The rover's control cycle: map fusion of the range scan, System 2 risk map, System 1
//! encode, guided sampling, selection, and the arrival decision from the policy's own
//! temporal-distance head.
//!
//! Pure over plain data: [`Executive::cycle`] takes what the vehicle's sensors gave this
//! cycle ([`CycleInputs`]: pose estimate, camera frame, range scan, goal, settings in
//! force) and returns its decision ([`CycleReport`]); the caller tracks the executed
//! trajectory for one cycle. The decision is a function of the executive's state and the
//! inputs only (the wall-clock stage times in the report are measurements, not inputs),
//! so a recorded cycle replays to the same decision ([`crate::recorder`]).

use std::collections::VecDeque;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use guidance::diffusion::NoisePredictor;
use guidance::{GuidanceMethod, PlanStats, SelectionRule, plan_steps, select_admissible};
use policy::Policy;
use risk::constraint::RiskConstraint;
use risk::elevation_map::{ElevationMap, ElevationMapConfig};
use risk::fusion::{FusionConfig, fuse_scan};
use risk::{CostModel, RiskMap, RiskParams, RoverCapability, TrajectoryRisk};
use vehicle::{Image, Pose2, PoseEstimate, RangeScan};

/// Planning period, mission seconds (4 Hz, as NoMaD deploys).
pub const CYCLE_S: f64 = 0.25;

/// Errors of a cycle.
#[derive(Debug, thiserror::Error)]
pub enum ExecutiveError {
    #[error("System 1: {0}")]
    Policy(#[from] policy::PolicyError),
    #[error("sampling: {0}")]
    Plan(String),
    #[error("sensing: {0}")]
    Sense(String),
    #[error("setup: {0}")]
    Setup(String),
}

/// Settings of the executive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecutiveConfig {
    pub method: GuidanceMethod,
    pub gamma: f32,
    pub alpha: f64,
    pub samples: usize,
    /// Denoising steps per planning call (a strided sampler, `guidance::plan_steps`);
    /// `None`: the model's training steps `T`, the plain DDPM sampler.
    #[serde(default)]
    pub denoising_steps: Option<usize>,
    /// The rule that picks the executed sample, the same for every method: a guarded
    /// method ([`GuidanceMethod::guarded`]) picks among its safe samples, an unguarded
    /// one among all of them. NoMaD's deploy rule is [`SelectionRule::FirstSample`] with
    /// `stuck_cycles = 0` (no recovery).
    pub selection: SelectionRule,
    /// Arrival: the distance head's estimate (steps) at or below this (0.75, chosen for
    /// the recipe-v3 heads on the validation worlds; `docs/results.md`, "The distance head
    /// trained on deploy goals") ...
    pub arrival_steps: f32,
    /// ... for this many consecutive cycles; or, once the estimate came within
    /// `pass_steps`, it has grown by `pass_rise_steps` for as many cycles (the rover
    /// passed its closest approach to the goal). `pass_steps = f32::MIN` disables the
    /// "passed" rule.
    pub arrival_cycles: u32,
    pub pass_steps: f32,
    pub pass_rise_steps: f32,
    /// The rover declares no arrival within this distance (metres) of a place where it
    /// declared one on the same route (the last [`MAX_DECLARATIONS`]): two goals
    /// closer than twice the goal tolerance are one place, and a goal view already reached
    /// is not taken for the next goal's (in the simulator the survey flag just reached
    /// looks like the next goal's flag; `docs/results.md`, "The Quick start's second
    /// leg"). A route that returns to a goal it declared cannot declare it again.
    #[serde(default = "default_rearm_m")]
    pub rearm_m: f64,
    /// Recovery from a dead end: after `stuck_cycles` consecutive cycles whose executed
    /// trajectory ends less than `stuck_length_m` from the rover, sample the next
    /// `explore_cycles` cycles in exploration mode (goal masked: NoMaD's undirected
    /// mode, whose samples spread wider) and execute the safe sample that ends furthest
    /// away. `stuck_cycles = 0` disables it.
    pub stuck_cycles: u32,
    pub stuck_length_m: f32,
    pub explore_cycles: u32,
    /// Of the exploration cycles, the first ones turn on the spot instead.
    pub turn_cycles: u32,
    /// Escape policy: when the map has changed under the rover so that its own footprint
    /// is above gamma (standing still is not in the safe set, the premise of Algorithm
    /// 1's guarantee), the cycle plans with the gamma in force raised to the risk where
    /// the rover stands, i.e. it may move only where it is no riskier than standing
    /// there, as long as that risk is at most this ceiling (dilated CVaR, at least
    /// gamma). Above it, or with `None`, the rover stands still.
    pub escape_gamma: Option<f32>,
    /// Seconds without a safe trajectory before the cycle asks for a latched safe stop
    /// ([`CycleReport::latch`]); `None`: never.
    pub stop_after_s: Option<f64>,
    /// Deadline of a cycle's computation, wall milliseconds: a cycle that takes longer
    /// executes nothing new (the vehicle stands, [`CycleReport::deadline_missed`]).
    /// `None`: no deadline (the evaluation and lock-step runs, whose decisions must not
    /// depend on the machine's speed). Applied by [`crate::driver::step`].
    pub deadline_ms: Option<f32>,
    pub seed: u64,
}

/// The rover process's deadline per cycle in real time, wall milliseconds: 80 % of the
/// 250 ms planning period (see `docs/risk.md`, "A bounded cycle").
pub const DEFAULT_DEADLINE_MS: f32 = 200.0;

impl Default for ExecutiveConfig {
    fn default() -> Self {
        Self {
            method: GuidanceMethod::projection_default(),
            gamma: 0.5,
            alpha: 0.9,
            samples: 50,
            denoising_steps: None,
            selection: SelectionRule::MaxProgress,
            arrival_steps: 0.75,
            arrival_cycles: 2,
            pass_steps: 4.0,
            pass_rise_steps: 3.0,
            rearm_m: default_rearm_m(),
            stuck_cycles: 8,
            stuck_length_m: 0.3,
            explore_cycles: 16,
            turn_cycles: 6,
            escape_gamma: Some(shared::protocol::DEFAULT_ESCAPE_GAMMA as f32),
            stop_after_s: Some(shared::protocol::DEFAULT_STOP_AFTER_S),
            deadline_ms: None,
            seed: 1,
        }
    }
}

/// The declarations [`ExecutiveConfig::rearm_m`] keeps (the oldest is forgotten).
pub const MAX_DECLARATIONS: usize = 64;

/// [`ExecutiveConfig::rearm_m`]: twice the evaluation's goal tolerance of 1 m.
fn default_rearm_m() -> f64 {
    2.0
}

/// The goal of a cycle: an id that changes when the goal does (the executive then
/// forgets its arrival state) and the goal image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub id: u64,
    pub image: Image,
    /// The ground's goal or route command it belongs to: a new one forgets where
    /// arrivals were declared ([`ExecutiveConfig::rearm_m`]).
    #[serde(default)]
    pub route: u64,
}

/// Everything one cycle decides from besides the executive's own state: what the
/// vehicle's sensors gave, the goal and the settings in force. This is what the flight
/// recorder keeps per cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CycleInputs {
    /// Mission time of the cycle, seconds.
    pub t: f64,
    pub pose: PoseEstimate,
    pub camera: Image,
    pub scan: RangeScan,
    /// `None`: explore (goal masked).
    pub goal: Option<Goal>,
    /// The operator's risk settings in force (applied when they differ from the last
    /// cycle's).
    pub settings: Option<shared::protocol::RiskSettings>,
    /// The commanded keep-out zones (those active at `t` apply: never safe).
    #[serde(default)]
    pub keep_out: Vec<shared::protocol::KeepOutZone>,
}

/// What the planning half of a cycle ([`Executive::plan`]) takes besides the
/// executive's state: the sensing half's output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanInputs {
    /// Mission time of the cycle, seconds.
    pub t: f64,
    /// The pose estimate the cycle plans from.
    pub pose: Pose2,
    /// Seconds since the previous cycle.
    pub dt: f64,
    pub goal: Option<Goal>,
    pub keep_out: Vec<shared::protocol::KeepOutZone>,
    /// Risk settings the sensing half could not apply.
    pub settings_error: Option<String>,
}

/// A cycle after its sensing: the executive's state (the map with this cycle's scan
/// fused, the camera context with this cycle's frame, the settings in force, the
/// generator) and the planning inputs. What the ground needs to re-run the cycle's
/// planning exactly ([`Executive::plan_from`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanState {
    pub state: ExecutiveState,
    pub inputs: PlanInputs,
}

/// One candidate trajectory of a cycle and System 2's verdict on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub waypoints: Vec<[f32; 2]>,
    /// `c_risk` on the cycle's map at the tolerance the cycle planned with.
    pub c_risk: f32,
    pub safe: bool,
    /// The sampler's stationary fallback.
    pub stationary: bool,
}

/// The cycle's stages, as timed in [`CycleReport`]: sense (settings, goal, range-scan
/// fusion, camera context), risk (System 2's map), encode (System 1's observation
/// encoding), sample (guided diffusion: the noise predictor and the guidance), select
/// (selection, recovery, arrival).
pub const STAGES: [&str; 5] = ["sense", "risk", "encode", "sample", "select"];

/// What one cycle decided.
#[derive(Debug, Clone)]
pub struct CycleReport {
    /// Trajectory to execute for one cycle (rover frame at planning time).
    pub executed: Vec<[f32; 2]>,
    /// Every candidate with its risk and verdict.
    pub candidates: Vec<Candidate>,
    /// The candidate executed (`None`: a turn on the spot or standing still).
    pub chosen: Option<usize>,
    pub stats: PlanStats,
    /// The distance head's estimate to the goal, steps.
    pub distance: Option<f32>,
    pub arrived: bool,
    /// The tolerance the executed trajectory was held to: the commanded gamma, or in an
    /// escape the risk where the rover stood (see [`ExecutiveConfig::escape_gamma`]).
    pub gamma_in_force: f32,
    /// Absolute risk of the executed trajectory: the largest footprint-dilated CVaR along
    /// it on this cycle's map (a turn on the spot: the risk where the rover stands).
    /// `None` when the rover stands still. For the guarded methods (filter, projection)
    /// it is at most `gamma_in_force`; the unguarded baselines execute their chosen sample
    /// whatever its risk.
    pub executed_risk: Option<f32>,
    /// Pose the cycle planned from (the executed trajectory is in its frame).
    pub pose: Pose2,
    /// The cycle sampled in exploration mode to leave a dead end.
    pub exploring: bool,
    /// The cycle escaped: `gamma_in_force` is the risk where the rover stood, above the
    /// commanded gamma (within the escape policy's ceiling, or, for a rover standing in a
    /// keep-out zone's margin, a retreat: `risk_here` at least
    /// [`risk::keep_out::KEEP_OUT_RISK`]).
    pub escape: bool,
    /// The risk where the rover stood at planning time (dilated CVaR of its spot).
    pub risk_here: f32,
    /// Why the rover stays put (no safe trajectory), if it does.
    pub safe_stop: Option<String>,
    /// The rover has had no safe trajectory for `stop_after_s`: the caller latches a
    /// safe stop that only the ground lifts (the reason says why).
    pub latch: Option<String>,
    /// Risk settings that could not be applied this cycle (the previous ones were kept).
    pub settings_error: Option<String>,
    /// The cycle overran [`ExecutiveConfig::deadline_ms`]: the vehicle stood instead of
    /// executing the decision (set by [`crate::driver::step`]; `executed` is then
    /// `[[0, 0]]` and `executed_risk` `None`).
    pub deadline_missed: bool,
    pub sense_ms: f32,
    pub risk_ms: f32,
    pub encode_ms: f32,
    pub sample_ms: f32,
    /// Selection, recovery and the arrival decision after sampling, ms.
    pub select_ms: f32,
}

impl CycleReport {
    /// Wall time of the cycle's computation (sense, risk, encode, sample, select), ms.
    pub fn total_ms(&self) -> f32 {
        self.sense_ms + self.risk_ms + self.encode_ms + self.sample_ms + self.select_ms
    }

    /// The stages' wall times, ms, in the order of [`STAGES`].
    pub fn stage_ms(&self) -> [f32; 5] {
        [
            self.sense_ms,
            self.risk_ms,
            self.encode_ms,
            self.sample_ms,
            self.select_ms,
        ]
    }

    /// The sampled trajectories' waypoints.
    pub fn samples(&self) -> impl Iterator<Item = &Vec<[f32; 2]>> {
        self.candidates.iter().map(|c| &c.waypoints)
    }
}

/// The executive's state across cycles, apart from the model (plain data: the flight
/// recorder keeps it, and a replay restores it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExecutiveState {
    pub map: ElevationMap,
    pub context: VecDeque<Image>,
    /// The sampler's generator: seed, stream and word position (ChaCha8).
    pub rng_seed: [u8; 32],
    pub rng_stream: u64,
    pub rng_word_pos: u128,
    pub near: u32,
    pub closest: f32,
    pub receding: u32,
    pub stuck: u32,
    pub exploring: u32,
    pub turn_left: bool,
    pub last_pose: Option<Pose2>,
    pub last_t: Option<f64>,
    pub goal_id: Option<u64>,
    /// Where arrivals were declared on the current route ([`ExecutiveConfig::rearm_m`]).
    #[serde(default)]
    pub declared: VecDeque<(f64, f64)>,
    #[serde(default)]
    pub route: Option<u64>,
    pub settings: Option<shared::protocol::RiskSettings>,
    pub gamma: f32,
    pub alpha: f64,
    pub samples: usize,
    #[serde(default)]
    pub denoising_steps: Option<usize>,
    pub method: GuidanceMethod,
    #[serde(default)]
    pub escape_gamma: Option<f32>,
    #[serde(default)]
    pub stop_after_s: Option<f64>,
    /// Seconds since the last cycle with a safe trajectory.
    #[serde(default)]
    pub no_safe_s: f64,
}

/// What [`Executive::problem`] gives: the problem one planning call solves, besides the
/// map ([`Executive::risk_map`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanningProblem {
    /// System 1's latent the noise predictor is conditioned on.
    pub latent: Vec<f32>,
    /// The planning pose (the trajectories' frame).
    pub pose: Pose2,
    /// The gamma the constraint uses (the commanded one, or the escape policy's).
    pub gamma_in_force: f32,
}

/// The first part of a planning half-cycle ([`Executive::prepare`]).
struct Problem {
    latent: Vec<f32>,
    pose: Pose2,
    distance: Option<f32>,
    exploring: bool,
    escape: bool,
    /// The dilated CVaR where the rover stands.
    risk_here: f32,
    gamma_in_force: f32,
    /// When System 2's update ended and the encoding began.
    encoded_at: Instant,
}

/// The executive's state across cycles.
pub struct Executive {
    pub cfg: ExecutiveConfig,
    policy: Policy,
    fusion: FusionConfig,
    map: ElevationMap,
    risk: RiskMap,
    context: VecDeque<Image>,
    rng: ChaCha8Rng,
    near: u32,
    closest: f32,
    receding: u32,
    stuck: u32,
    exploring: u32,
    turn_left: bool,
    last_pose: Option<Pose2>,
    last_t: Option<f64>,
    goal_id: Option<u64>,
    /// Where arrivals were declared on the current route (at most [`MAX_DECLARATIONS`]).
    declared: VecDeque<(f64, f64)>,
    route: Option<u64>,
    settings: Option<shared::protocol::RiskSettings>,
    no_safe_s: f64,
    footprint: f64,
    /// Capture the next cycle's [`PlanState`] ([`Executive::capture_plan_state`]).
    capture: bool,
    captured: Option<PlanState>,
}

impl Executive {
    pub fn new(
        policy: Policy,
        capability: RoverCapability,
        start: Pose2,
        cfg: ExecutiveConfig,
    ) -> Result<Self, ExecutiveError> {
        let fusion = FusionConfig::default();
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
            fusion,
            map,
            risk,
            context: VecDeque::new(),
            rng,
            near: 0,
            closest: f32::INFINITY,
            receding: 0,
            stuck: 0,
            exploring: 0,
            turn_left: true,
            last_pose: None,
            last_t: None,
            goal_id: None,
            declared: VecDeque::new(),
            route: None,
            settings: None,
            no_safe_s: 0.0,
            footprint,
            capture: false,
            captured: None,
        })
    }

    /// Runs the model once at the configured N ([`Policy::warm_up`]), so that ONNX
    /// Runtime's first-run work (about 1 ms at N = 8: `Policy::warm_up` takes a median
    /// 1.72 ms on a freshly loaded policy and 0.64 ms on one that ran before,
    /// `cargo bench -p evaluation --bench policy -- warm_up`) is done before the first
    /// cycle: a process that drives calls it at start-up. It
    /// changes no decision (`a_warmed_up_executive_drives_as_a_cold_one`); a caller that
    /// plans once gains nothing by it.
    pub fn warm_up(&mut self) -> Result<(), ExecutiveError> {
        self.policy.warm_up(self.cfg.samples)?;
        Ok(())
    }

    /// The state a replay needs to re-run the next cycle.
    pub fn state(&self) -> ExecutiveState {
        ExecutiveState {
            map: self.map.clone(),
            context: self.context.clone(),
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos(),
            near: self.near,
            closest: self.closest,
            receding: self.receding,
            stuck: self.stuck,
            exploring: self.exploring,
            turn_left: self.turn_left,
            last_pose: self.last_pose,
            last_t: self.last_t,
            goal_id: self.goal_id,
            declared: self.declared.clone(),
            route: self.route,
            settings: self.settings.clone(),
            gamma: self.cfg.gamma,
            alpha: self.cfg.alpha,
            samples: self.cfg.samples,
            denoising_steps: self.cfg.denoising_steps,
            method: self.cfg.method,
            escape_gamma: self.cfg.escape_gamma,
            stop_after_s: self.cfg.stop_after_s,
            no_safe_s: self.no_safe_s,
        }
    }

    /// Restores a state taken with [`Executive::state`] (same model and configuration).
    pub fn restore(&mut self, st: ExecutiveState) -> Result<(), ExecutiveError> {
        if st.alpha != self.cfg.alpha {
            let mut params = *self.risk.params();
            params.alpha = st.alpha;
            self.risk = RiskMap::new(params).map_err(|e| ExecutiveError::Setup(e.to_string()))?;
        }
        self.map = st.map;
        self.context = st.context;
        let mut rng = ChaCha8Rng::from_seed(st.rng_seed);
        rng.set_stream(st.rng_stream);
        rng.set_word_pos(st.rng_word_pos);
        self.rng = rng;
        self.near = st.near;
        self.closest = st.closest;
        self.receding = st.receding;
        self.stuck = st.stuck;
        self.exploring = st.exploring;
        self.turn_left = st.turn_left;
        self.last_pose = st.last_pose;
        self.last_t = st.last_t;
        self.goal_id = st.goal_id;
        self.declared = st.declared;
        self.route = st.route;
        self.settings = st.settings;
        self.cfg.gamma = st.gamma;
        self.cfg.alpha = st.alpha;
        self.cfg.samples = st.samples;
        self.cfg.denoising_steps = st.denoising_steps;
        self.cfg.method = st.method;
        self.cfg.escape_gamma = st.escape_gamma;
        self.cfg.stop_after_s = st.stop_after_s;
        self.no_safe_s = st.no_safe_s;
        Ok(())
    }

    /// Takes the operator's risk settings (gamma, alpha, method and its parameters, N);
    /// they hold from the next cycle. A setting the planner cannot use is an error and
    /// changes nothing.
    pub fn set_settings(
        &mut self,
        settings: &shared::protocol::RiskSettings,
    ) -> Result<(), ExecutiveError> {
        let method = GuidanceMethod::try_from(&settings.guidance)
            .map_err(|e| ExecutiveError::Setup(e.to_string()))?;
        let gamma = settings.gamma as f32;
        if !gamma.is_finite() {
            return Err(ExecutiveError::Setup(format!(
                "gamma must be finite, got {}",
                settings.gamma
            )));
        }
        if settings.samples == 0 {
            return Err(ExecutiveError::Setup("N must be at least 1".into()));
        }
        let escape_gamma = settings.escape_gamma.map(|e| e as f32);
        if escape_gamma.is_some_and(|e| !(e.is_finite() && e >= gamma)) {
            return Err(ExecutiveError::Setup(format!(
                "escape_gamma must be finite and at least gamma {gamma}, got {:?}",
                settings.escape_gamma
            )));
        }
        if settings.alpha != self.cfg.alpha {
            let mut params = *self.risk.params();
            params.alpha = settings.alpha;
            self.risk = RiskMap::new(params).map_err(|e| ExecutiveError::Setup(e.to_string()))?;
            self.cfg.alpha = settings.alpha;
        }
        self.cfg.method = method;
        self.cfg.gamma = gamma;
        self.cfg.samples = settings.samples as usize;
        self.cfg.escape_gamma = escape_gamma;
        self.cfg.stop_after_s = settings.stop_after_s;
        Ok(())
    }

    /// Takes the settings in force when they differ from the last ones taken (applied
    /// from this cycle); returns why the planner cannot use them (the previous ones are
    /// kept then).
    pub fn take_settings(&mut self, st: &shared::protocol::RiskSettings) -> Option<String> {
        if self.settings.as_ref() == Some(st) {
            return None;
        }
        let error = self.set_settings(st).err().map(|e| e.to_string());
        self.settings = Some(st.clone());
        error
    }

    /// Takes the goal: a new goal forgets the arrival state; a new route (or none)
    /// forgets where arrivals were declared.
    pub fn take_goal(&mut self, goal: Option<&Goal>) {
        let goal_id = goal.map(|g| g.id);
        if goal_id != self.goal_id {
            self.reset_goal();
            self.goal_id = goal_id;
        }
        let route = goal.map(|g| g.route);
        if route != self.route {
            self.declared.clear();
            self.route = route;
        }
    }

    /// The rover capability the risk map was built for.
    pub fn capability(&self) -> RoverCapability {
        self.risk.params().cost.capability
    }

    /// The model back (to drive another executive with it).
    pub fn into_policy(self) -> Policy {
        self.policy
    }

    /// The risk map of the last cycle.
    pub fn risk_map(&self) -> &RiskMap {
        &self.risk
    }

    /// The elevation map of the last cycle.
    pub fn elevation_map(&self) -> &ElevationMap {
        &self.map
    }

    /// Forgets the arrival state (a new goal, or after arriving).
    pub fn reset_goal(&mut self) {
        self.near = 0;
        self.closest = f32::INFINITY;
        self.receding = 0;
    }

    /// One control cycle on `inputs` (see [`CycleInputs`]): [`Executive::sense`], then
    /// [`Executive::plan`].
    pub fn cycle(&mut self, inputs: &CycleInputs) -> Result<CycleReport, ExecutiveError> {
        let t0 = Instant::now();
        let plan_inputs = self.sense(inputs)?;
        let sense_ms = t0.elapsed().as_secs_f32() * 1e3;
        if self.capture {
            self.captured = Some(PlanState {
                state: self.state(),
                inputs: plan_inputs.clone(),
            });
        }
        let mut report = self.plan(&plan_inputs)?;
        report.sense_ms = sense_ms;
        Ok(report)
    }

    /// Asks for the [`PlanState`] of the next cycle (for the ground's prediction); take it
    /// with [`Executive::take_plan_state`] after the cycle.
    pub fn capture_plan_state(&mut self) {
        self.capture = true;
    }

    /// The [`PlanState`] captured by the last cycle, if one was asked for.
    pub fn take_plan_state(&mut self) -> Option<PlanState> {
        let s = self.captured.take();
        if s.is_some() {
            self.capture = false;
        }
        s
    }

    /// Re-runs the planning half of a cycle from a captured [`PlanState`]: restores its
    /// state and plans on its inputs. With the same model and configuration the report's
    /// decision is the one the captured cycle made, bit for bit.
    pub fn plan_from(&mut self, ps: &PlanState) -> Result<CycleReport, ExecutiveError> {
        self.restore(ps.state.clone())?;
        self.plan(&ps.inputs)
    }

    /// The sensing half of a cycle: takes new risk settings and goal, fuses the range
    /// scan into the map, adds the camera frame to the context. Returns what the planning
    /// half needs besides the executive's state.
    pub fn sense(&mut self, inputs: &CycleInputs) -> Result<PlanInputs, ExecutiveError> {
        let settings_error = inputs
            .settings
            .as_ref()
            .and_then(|st| self.take_settings(st));
        self.take_goal(inputs.goal.as_ref());
        let pose = inputs.pose.pose;
        let travelled = self
            .last_pose
            .map_or(0.0, |p| (pose.x - p.x).hypot(pose.y - p.y));
        let dt = self
            .last_t
            .map(|t| inputs.t - t)
            .filter(|d| d.is_finite() && *d > 0.0)
            .unwrap_or(CYCLE_S);
        self.last_pose = Some(pose);
        self.last_t = Some(inputs.t);
        fuse_scan(
            &mut self.map,
            &self.fusion,
            &inputs.pose,
            &inputs.scan,
            dt,
            travelled,
            self.footprint,
        )
        .map_err(|e| ExecutiveError::Sense(e.to_string()))?;
        let c = self.policy.meta().config.context;
        while self.context.len() >= c {
            self.context.pop_front();
        }
        self.context.push_back(inputs.camera.clone());
        while self.context.len() < c {
            let first = self.context[0].clone();
            self.context.push_front(first);
        }
        Ok(PlanInputs {
            t: inputs.t,
            pose,
            dt,
            goal: inputs.goal.clone(),
            keep_out: inputs.keep_out.clone(),
            settings_error,
        })
    }

    /// The planning half of a cycle, on the state [`Executive::sense`] left: the risk
    /// map, System 1's encoding, guided sampling, selection, arrival. A function of the
    /// executive's state and `inputs` only.
    /// The planning problem of a cycle: System 2's map (in [`Executive::risk_map`]
    /// afterwards), System 1's latent, and the gamma in force. The first part of
    /// [`Executive::plan`], and what a reference implementation of the sampler needs to
    /// plan the same problem (`plan-states`).
    fn prepare(&mut self, inputs: &PlanInputs) -> Result<Problem, ExecutiveError> {
        let goal = inputs.goal.as_ref().map(|g| &g.image);
        let pose = inputs.pose;
        self.risk.update(&self.map);
        self.risk.apply_keep_out(
            inputs
                .keep_out
                .iter()
                .filter(|z| z.active(inputs.t))
                .map(|z| z.polygon.as_slice()),
        );
        let encoded_at = Instant::now();
        let ctx: Vec<Image> = self.context.iter().cloned().collect();
        let z = self.policy.encode(&ctx, goal)?;
        let distance = match goal {
            Some(_) => self.policy.distance(&z)?.first().copied(),
            None => None,
        };
        let exploring = self.exploring > 0 && goal.is_some();
        let z = if exploring {
            self.exploring -= 1;
            self.policy.encode(&ctx, None)?
        } else {
            z
        };
        // The risk where the rover stands (its footprint's dilated CVaR), absolute.
        let risk_here = TrajectoryRisk::new(&self.risk, pose, 0.0).c_risk(&[[0.0, 0.0]]);
        // A rover standing in a keep-out zone's margin may always retreat (the marked
        // values grow towards the zone, so it can only move away; see risk::keep_out).
        let retreat = risk::keep_out::is_keep_out(risk_here);
        let escape = risk_here.is_finite()
            && risk_here > self.cfg.gamma
            && (retreat || self.cfg.escape_gamma.is_some_and(|e| risk_here <= e));
        let gamma_in_force = if escape { risk_here } else { self.cfg.gamma };
        Ok(Problem {
            latent: z,
            pose,
            distance,
            exploring,
            escape,
            risk_here,
            gamma_in_force,
            encoded_at,
        })
    }

    /// The planning problem of a captured [`PlanState`] (restored first): the latent the
    /// sampler is conditioned on, the planning pose and the gamma in force; the map is
    /// [`Executive::risk_map`] afterwards. For timing the sampler against a reference
    /// implementation on the same problems.
    pub fn problem(&mut self, ps: &PlanState) -> Result<PlanningProblem, ExecutiveError> {
        self.restore(ps.state.clone())?;
        let p = self.prepare(&ps.inputs)?;
        Ok(PlanningProblem {
            latent: p.latent,
            pose: p.pose,
            gamma_in_force: p.gamma_in_force,
        })
    }

    pub fn plan(&mut self, inputs: &PlanInputs) -> Result<CycleReport, ExecutiveError> {
        let settings_error = inputs.settings_error.clone();
        let pose = inputs.pose;
        let dt = inputs.dt;
        let t1 = Instant::now();
        let Problem {
            latent: z,
            distance,
            exploring,
            escape,
            risk_here,
            gamma_in_force,
            encoded_at: t2,
            ..
        } = self.prepare(inputs)?;
        let goal = inputs.goal.as_ref();
        let t3 = Instant::now();
        let constraint = TrajectoryRisk::new(&self.risk, pose, gamma_in_force);
        let np = self.policy.noise_predictor();
        np.set_latent(&z)?;
        let steps = self.cfg.denoising_steps.unwrap_or(np.schedule().steps());
        let out = plan_steps(
            np,
            &constraint,
            &self.cfg.method,
            self.cfg.samples,
            steps,
            &mut self.rng,
        )
        .map_err(|e| ExecutiveError::Plan(e.to_string()))?;
        let t4 = Instant::now();
        // Every method runs the same selection rule and the same recovery; a method
        // without a guarantee (no guidance, classifier) admits every sample where a
        // guarded one (filter, projection) admits only its safe samples. NoMaD's own
        // deploy rule is `selection = FirstSample` with `stuck_cycles = 0`.
        let unguarded = !self.cfg.method.guarded();
        let admissible = |s: &guidance::Sample| s.safe || unguarded;
        let chosen = if exploring {
            furthest_admissible(&out, admissible)
        } else {
            select_admissible(&out, self.cfg.selection, admissible)
        };
        // Recovery, first part: turn on the spot towards the side with more safe
        // ground (when that turn is itself safe), so the camera and the policy see
        // another way; then exploration-mode samples.
        let turning = exploring
            && self.exploring + 1 > self.cfg.explore_cycles.saturating_sub(self.cfg.turn_cycles);
        if turning && self.exploring + 1 == self.cfg.explore_cycles {
            self.turn_left = safe_side_is_left(&self.risk, pose, gamma_in_force);
        }
        // The turn's waypoint lies 84 degrees off the heading, beyond the tracker's
        // turn-in-place threshold (1 rad), so the body turns on the spot for the whole
        // cycle: a rotation of the (disc) footprint sweeps no new ground, so the turn is
        // exactly as risky as standing still (it is not checked as the 0.5 m translation
        // its waypoint would be, which in a pocket between hazards is always unsafe).
        let turn = [[0.05f32, if self.turn_left { 0.5 } else { -0.5 }]];
        let turn_risk = if turning {
            constraint.c_risk(&[[0.0, 0.0]])
        } else {
            f32::INFINITY
        };
        let (executed, safe_stop, chosen_index) = match chosen {
            _ if turning && (unguarded || guidance::is_safe(turn_risk)) => {
                (turn.to_vec(), None, None)
            }
            Some(i) if out.samples[i].safe || unguarded => {
                let s = &out.samples[i];
                let stop = s
                    .stationary
                    .then(|| "every sample ended at the stationary fallback".to_string());
                (s.waypoints.clone(), stop, Some(i))
            }
            _ => (
                vec![[0.0, 0.0]],
                Some("no safe trajectory among the samples".to_string()),
                None,
            ),
        };
        // The executed trajectory's absolute risk, re-computed on this cycle's map with
        // the exact sweep; a guarded method never executes above the gamma in force
        // (the sampler's verdict said so; this makes it a property of the decision).
        let executed_risk = if safe_stop.is_some() {
            None
        } else if turning && chosen_index.is_none() {
            Some(risk_here)
        } else {
            Some(TrajectoryRisk::new(&self.risk, pose, 0.0).c_risk(&executed))
        };
        let (executed, safe_stop, executed_risk, chosen_index) = match executed_risk {
            Some(r) if !unguarded && (r.is_nan() || r > gamma_in_force) => (
                vec![[0.0, 0.0]],
                Some(format!(
                    "the chosen trajectory's risk {r} is above the gamma in force {gamma_in_force}"
                )),
                None,
                None,
            ),
            r => (executed, safe_stop, r, chosen_index),
        };
        // Patience: how long the rover has gone without a safe trajectory; past
        // `stop_after_s` it asks for a latched safe stop (and starts counting afresh).
        let mut latch = None;
        if let Some(reason) = &safe_stop {
            self.no_safe_s += dt;
            if let Some(limit) = self.cfg.stop_after_s
                && self.no_safe_s >= limit
            {
                latch = Some(format!(
                    "{reason} for {:.1} s (the risk settings' stop_after_s is {limit} s); safe-stopped until the ground resumes",
                    self.no_safe_s
                ));
                self.no_safe_s = 0.0;
            }
        } else {
            self.no_safe_s = 0.0;
        }
        let reach = executed.last().map_or(0.0, |e| e[0].hypot(e[1]));
        if self.cfg.stuck_cycles > 0 && !exploring && reach < self.cfg.stuck_length_m {
            self.stuck += 1;
            if self.stuck >= self.cfg.stuck_cycles {
                self.stuck = 0;
                self.exploring = self.cfg.explore_cycles;
            }
        } else if reach >= self.cfg.stuck_length_m {
            self.stuck = 0;
        }
        // Passing the goal: the estimate came within `pass_steps` and has since grown
        // by `pass_rise_steps` (the rover drove by the goal without seeing the goal view).
        if let Some(d) = distance.filter(|d| d.is_finite()) {
            self.closest = self.closest.min(d);
            if self.closest <= self.cfg.pass_steps && d >= self.closest + self.cfg.pass_rise_steps {
                self.receding += 1;
            } else {
                self.receding = 0;
            }
        }
        if distance.is_some_and(|d| d <= self.cfg.arrival_steps) {
            self.near += 1;
        } else {
            self.near = 0;
        }
        // Within `rearm_m` of a place where it declared an arrival, the estimates the
        // rover reads (of a goal view already reached) count for neither rule.
        let declared_here = self
            .declared
            .iter()
            .any(|&(x, y)| (pose.x - x).hypot(pose.y - y) < self.cfg.rearm_m);
        if declared_here {
            self.reset_goal();
        }
        let arrived = goal.is_some()
            && !declared_here
            && (self.near >= self.cfg.arrival_cycles || self.receding >= self.cfg.arrival_cycles);
        if arrived {
            self.reset_goal();
            if self.declared.len() >= MAX_DECLARATIONS {
                self.declared.pop_front();
            }
            self.declared.push_back((pose.x, pose.y));
        }
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f32() * 1e3;
        Ok(CycleReport {
            executed,
            candidates: out
                .samples
                .iter()
                .map(|s| Candidate {
                    waypoints: s.waypoints.clone(),
                    c_risk: s.c_risk,
                    safe: s.safe,
                    stationary: s.stationary,
                })
                .collect(),
            chosen: chosen_index,
            stats: out.stats,
            distance,
            arrived,
            gamma_in_force,
            executed_risk,
            pose,
            exploring,
            escape,
            risk_here,
            safe_stop,
            latch,
            settings_error,
            deadline_missed: false,
            sense_ms: 0.0,
            risk_ms: ms(t1, t2),
            encode_ms: ms(t2, t3),
            sample_ms: ms(t3, t4),
            select_ms: ms(t4, Instant::now()),
        })
    }
}

/// Whether the left half-disc (up to 3 m) around the rover holds at least as many safe
/// points of the dilated risk map as the right one.
fn safe_side_is_left(risk: &RiskMap, pose: Pose2, gamma: f32) -> bool {
    let mut left = 0i32;
    let mut right = 0i32;
    for k in 1..=6 {
        let r = 0.5 * f64::from(k);
        for j in 1..=8 {
            let a = f64::from(j) * std::f64::consts::FRAC_PI_2 / 8.0;
            for (side, count) in [(1.0, &mut left), (-1.0, &mut right)] {
                let p = pose.to_world([r * a.cos(), side * r * a.sin()]);
                if risk.dilated_at(p[0], p[1]) <= gamma {
                    *count += 1;
                }
            }
        }
    }
    left >= right
}

/// The safe sample whose last waypoint is furthest from the rover (exploration).
fn furthest_admissible(
    out: &guidance::PlanOutput,
    admissible: impl Fn(&guidance::Sample) -> bool,
) -> Option<usize> {
    let mut best: Option<(usize, f32)> = None;
    for (i, s) in out.samples.iter().enumerate() {
        let Some(e) = s.waypoints.last() else {
            continue;
        };
        let d = e[0].hypot(e[1]);
        if admissible(s) && d.is_finite() && best.is_none_or(|(_, b)| d > b) {
            best = Some((i, d));
        }
    }
    best.map(|(i, _)| i)
}
