//! The evaluation: methods x scenarios x seeded trials, each driven by the autonomy's
//! one closed-loop driver ([`autonomy::driver::step`]) on the simulated vehicle
//! ([`sim::SimVehicle`]) and scored by the simulator's ground truth, the way the paper's
//! Tables I and II are made.
//!
//! - **Arms**: a method (vanilla, finetuned, filter, classifier, projection) with its
//!   parameters (gamma, eta) and model. Sweeps add one projection arm per gamma, step
//!   count or recovery constant, or one classifier arm per eta.
//! - **Trials**: trial `i` of a scenario is the scenario's seeded trial `i`
//!   ([`sim::trials`]); the executive's seed is [`trial_seed`]`(seed, i)` and the
//!   simulated vehicle's (sensor noise) is derived from it, the same for every arm
//!   (common random numbers: arms differ by their method only).
//! - **Outcomes** (ground truth): Goal Success = the rover declared arrival from its own
//!   distance head, was then within the goal tolerance, and had no safety failure,
//!   within the time limit; Safety Failure = any ground-truth failure
//!   ([`sim::SafetyCheck`]). SPL = GS x l / max(p, l), with p the driven path
//!   and l the shortest path: the expert's A* on the ground-truth grid
//!   ([`TraversabilityGrid`], 0.2 m cells, margins 0.3/0.2/0.1 m tried widest first,
//!   line-of-sight shortcuts), or the straight start-goal line when no grid connects them
//!   (the record says which). Minimum clearance: the smallest ground-truth clearance of
//!   the body to a dangerous hazard over the drive ([`Sim::min_clearance`]). Rejections
//!   and projections per cycle come from the sampler's [`guidance::PlanStats`].
//! - **Intervals**: Wilson score 95 % intervals ([`wilson`]) for GS and SF.
//!
//! [`drive`] is the trial loop: [`autonomy::driver::step`] until arrival, a safety
//! failure or the time limit, with the per-cycle observations the tables need (poses,
//! sampler statistics, planner/simulator time).

use std::fmt::Write as _;
use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use rayon::prelude::*;

use autonomy::driver::{DriveError, step};
use autonomy::executive::{CYCLE_S, Executive, ExecutiveConfig, Goal};
use expert::planner::smooth;
use guidance::{GuidanceMethod, SelectionRule};
use policy::Policy;
use risk::RoverCapability;
use sim::ground_truth::path_length;
use sim::{OdometryDrift, Sim, SimVehicle, SimVehicleConfig, TraversabilityGrid, Trial, World};
use vehicle::ManualClock;

pub mod dagger;
pub mod pictures;

/// z of the two-sided 95 % normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("{0}")]
    Options(String),
    #[error("scenario {path}: {reason}")]
    Scenario { path: String, reason: String },
    #[error("model {path}: {reason}")]
    Model { path: String, reason: String },
    #[error("{arm} on {scenario}, trial {trial}: {source}")]
    Trial {
        arm: String,
        scenario: String,
        trial: u32,
        source: DriveError,
    },
    #[error("writing {path}: {reason}")]
    Output { path: String, reason: String },
    #[error("resuming from {path}: {reason}")]
    Resume { path: String, reason: String },
}

type Result<T, E = EvalError> = std::result::Result<T, E>;

/// Wilson score interval of `k` successes in `n` trials at z = [`Z95`], as fractions
/// `(lo, hi)`; `(0, 1)` when `n = 0`.
pub fn wilson(k: u32, n: u32) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n = f64::from(n);
    let p = f64::from(k.min(n as u32)) / n;
    let z2 = Z95 * Z95;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// The executive's seed of trial `index` under the evaluation seed `seed` (splitmix64),
/// the same for every arm.
pub fn trial_seed(seed: u64, index: u32) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(u64::from(index) + 1);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The methods of the paper's tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MethodKind {
    /// Base model, unguided ("Vanilla NoMaD").
    Vanilla,
    /// Finetuned model, unguided ("NoMaD Finetuned").
    Finetuned,
    /// Base model, truncation safety filter.
    Filter,
    /// Base model, classifier-like risk guidance with weight eta.
    Classifier,
    /// Base model, projection risk guidance (Algorithm 1, the paper's method).
    Projection,
}

impl MethodKind {
    pub const ALL: [MethodKind; 5] = [
        MethodKind::Vanilla,
        MethodKind::Finetuned,
        MethodKind::Filter,
        MethodKind::Classifier,
        MethodKind::Projection,
    ];

    pub fn name(self) -> &'static str {
        match self {
            MethodKind::Vanilla => "vanilla",
            MethodKind::Finetuned => "finetuned",
            MethodKind::Filter => "filter",
            MethodKind::Classifier => "classifier",
            MethodKind::Projection => "projection",
        }
    }

    /// Parses a method name (`none` is accepted for `vanilla`).
    pub fn parse(s: &str) -> Result<Self> {
        match s.trim() {
            "vanilla" | "none" => Ok(MethodKind::Vanilla),
            "finetuned" => Ok(MethodKind::Finetuned),
            "filter" => Ok(MethodKind::Filter),
            "classifier" => Ok(MethodKind::Classifier),
            "projection" => Ok(MethodKind::Projection),
            other => Err(EvalError::Options(format!(
                "unknown method '{other}': use vanilla, finetuned, filter, classifier or projection"
            ))),
        }
    }

    /// Parses a comma-separated list, keeping the first occurrence of each.
    pub fn parse_list(s: &str) -> Result<Vec<Self>> {
        parse_names(s, "--methods", Self::parse)
    }
}

/// How the executive turns a cycle's samples into motion. Every arm of a table shares
/// one rule, whatever its guidance: a guarded method (filter, projection) chooses among
/// its safe samples, an unguarded one (vanilla, finetuned, classifier) among all of them
/// (`guidance::select_admissible`), so two arms differ only in their guidance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum DeployRule {
    /// The shipped executive: the sample going furthest along the samples' consensus
    /// heading (`SelectionRule::MaxProgress`), the dead-end recovery (turn, then
    /// exploration), the escape policy and the arrival rule of `ExecutiveConfig`.
    #[default]
    Matched,
    /// NoMaD's deploy rule: the first sample (a guarded method stops when it is not
    /// safe), no recovery; escape and arrival as `Matched`.
    Nomad,
    /// `Matched` without the dead-end recovery (an ablation).
    NoRecovery,
    /// `Matched` without the "passed" arrival rule: arrival only when the distance head's
    /// estimate is within `arrival_steps` (an ablation of the rule NoMaD does not have).
    NoPass,
}

impl DeployRule {
    pub const ALL: [DeployRule; 4] = [
        DeployRule::Matched,
        DeployRule::Nomad,
        DeployRule::NoRecovery,
        DeployRule::NoPass,
    ];

    pub fn name(self) -> &'static str {
        match self {
            DeployRule::Matched => "matched",
            DeployRule::Nomad => "nomad",
            DeployRule::NoRecovery => "no-recovery",
            DeployRule::NoPass => "no-pass",
        }
    }

    /// What the arm's header says the rule includes.
    pub fn describe(self) -> &'static str {
        match self {
            DeployRule::Matched => {
                "max-progress selection among admissible samples, dead-end recovery, escape, arrival rule"
            }
            DeployRule::Nomad => {
                "NoMaD's rule: first sample (guarded methods stop if it is unsafe), no recovery; escape, arrival rule"
            }
            DeployRule::NoRecovery => {
                "max-progress selection among admissible samples, no recovery; escape, arrival rule"
            }
            DeployRule::NoPass => {
                "max-progress selection among admissible samples, dead-end recovery, escape; arrival only on the distance estimate (no passed rule)"
            }
        }
    }

    /// Parses a comma-separated list, keeping the first occurrence of each.
    pub fn parse_list(s: &str) -> Result<Vec<Self>> {
        parse_names(s, "--rules", Self::parse)
    }

    pub fn parse(s: &str) -> Result<Self> {
        DeployRule::ALL
            .into_iter()
            .find(|r| r.name() == s.trim())
            .ok_or_else(|| {
                EvalError::Options(format!(
                    "unknown deploy rule '{}': use matched, nomad, no-recovery or no-pass",
                    s.trim()
                ))
            })
    }

    /// The executive settings of the rule (selection and recovery), on top of `cfg`.
    pub fn apply(self, cfg: &mut ExecutiveConfig) {
        let shipped = ExecutiveConfig::default();
        cfg.pass_steps = shipped.pass_steps;
        match self {
            DeployRule::Matched => {
                cfg.selection = shipped.selection;
                cfg.stuck_cycles = shipped.stuck_cycles;
            }
            DeployRule::NoPass => {
                cfg.selection = shipped.selection;
                cfg.stuck_cycles = shipped.stuck_cycles;
                cfg.pass_steps = f32::MIN;
            }
            DeployRule::Nomad => {
                cfg.selection = SelectionRule::FirstSample;
                cfg.stuck_cycles = 0;
            }
            DeployRule::NoRecovery => {
                cfg.selection = shipped.selection;
                cfg.stuck_cycles = 0;
            }
        }
    }
}

/// A model mismatch between what the executive is told and the world that scores it.
/// Each changes only what the executive sees (its pose, its range returns, the limits
/// System 2 assumes); the scorer's failure thresholds and the true body are untouched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Mismatch {
    /// System 2's model is the world: true pose, levelled sensor, the noise the map
    /// assumes, the scorer's limits.
    #[default]
    None,
    /// The pose from odometry with drift ([`ODOMETRY_DRIFT`]) instead of the true pose.
    Odometry,
    /// The range sensor fixed to the body, tilting with its pitch and roll.
    Tilt,
    /// Range noise [`NOISE_SCALE`] times the standard deviation the map fuses with, and
    /// every range [`RANGE_BIAS_M`] long.
    Noise,
    /// System 2's step and slope limits [`LIMITS_SCALE`] times the scorer's.
    Limits,
}

/// [`Mismatch::Odometry`]: a random walk of 5 cm per axis and 0.01 rad per square-root
/// metre driven (about 22 cm and 2.6 degrees of 1-sigma error after 20 m, 1 % of the
/// distance: visual odometry on rough ground).
pub const ODOMETRY_DRIFT: OdometryDrift = OdometryDrift {
    xy_per_m: 0.05,
    yaw_per_m: 0.01,
};
/// [`Mismatch::Noise`]: actual range noise over the sigma reported to the map.
pub const NOISE_SCALE: f64 = 2.0;
/// [`Mismatch::Noise`]: range bias, metres (4 times the noise's constant part).
pub const RANGE_BIAS_M: f64 = 0.02;
/// [`Mismatch::Limits`]: System 2's step and slope limits over the scorer's.
pub const LIMITS_SCALE: f64 = 1.2;

impl Mismatch {
    pub const ALL: [Mismatch; 5] = [
        Mismatch::None,
        Mismatch::Odometry,
        Mismatch::Tilt,
        Mismatch::Noise,
        Mismatch::Limits,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mismatch::None => "none",
            Mismatch::Odometry => "odometry",
            Mismatch::Tilt => "tilt",
            Mismatch::Noise => "noise",
            Mismatch::Limits => "limits",
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Mismatch::None => "matched models",
            Mismatch::Odometry => "pose from odometry with drift (5 cm and 0.01 rad per sqrt(m))",
            Mismatch::Tilt => "range sensor tilted with the body",
            Mismatch::Noise => "range noise 2x what the map assumes, ranges 2 cm long",
            Mismatch::Limits => "System 2's step and slope limits 20 % above the scorer's",
        }
    }

    /// Parses a comma-separated list, keeping the first occurrence of each.
    pub fn parse_list(s: &str) -> Result<Vec<Self>> {
        parse_names(s, "--mismatch", Self::parse)
    }

    pub fn parse(s: &str) -> Result<Self> {
        Mismatch::ALL
            .into_iter()
            .find(|m| m.name() == s.trim())
            .ok_or_else(|| {
                EvalError::Options(format!(
                    "unknown mismatch '{}': use none, odometry, tilt, noise or limits",
                    s.trim()
                ))
            })
    }

    /// The simulated vehicle's settings under this mismatch (the sensors and the
    /// estimate; the body and the scorer are the world's).
    pub fn vehicle(self, mut cfg: SimVehicleConfig) -> SimVehicleConfig {
        match self {
            Mismatch::None | Mismatch::Limits => {}
            Mismatch::Odometry => cfg.drift = ODOMETRY_DRIFT,
            Mismatch::Tilt => cfg.sensor_attitude = true,
            Mismatch::Noise => {
                cfg.range.noise_scale = NOISE_SCALE;
                cfg.range.range_bias_m = RANGE_BIAS_M;
            }
        }
        cfg
    }

    /// The capability System 2 is given under this mismatch.
    pub fn capability(self, mut c: RoverCapability) -> RoverCapability {
        if self == Mismatch::Limits {
            c.step_height *= LIMITS_SCALE;
            c.max_slope *= LIMITS_SCALE;
        }
        c
    }
}

/// Parses a comma-separated list of names with `parse`, keeping the first occurrence.
fn parse_names<T: PartialEq>(
    s: &str,
    what: &str,
    parse: impl Fn(&str) -> Result<T>,
) -> Result<Vec<T>> {
    let mut out = Vec::new();
    for part in s.split(',').filter(|p| !p.trim().is_empty()) {
        let v = parse(part)?;
        if !out.contains(&v) {
            out.push(v);
        }
    }
    if out.is_empty() {
        return Err(EvalError::Options(format!("{what} lists nothing")));
    }
    Ok(out)
}

/// A swept parameter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SweepParam {
    /// Risk tolerance, with projection.
    Gamma,
    /// Classifier guidance weight.
    Eta,
    /// Denoising steps per planning call (the strided sampler), with projection.
    Steps,
    /// The dead-end recovery's constants (`ExecutiveConfig::stuck_cycles`,
    /// `explore_cycles`, `turn_cycles`), one at a time with the others at the
    /// executive's defaults, with projection: constants to choose on validation worlds.
    Stuck,
    Explore,
    Turn,
}

impl SweepParam {
    pub fn name(self) -> &'static str {
        match self {
            SweepParam::Gamma => "gamma",
            SweepParam::Eta => "eta",
            SweepParam::Steps => "steps",
            SweepParam::Stuck => "stuck",
            SweepParam::Explore => "explore",
            SweepParam::Turn => "turn",
        }
    }
    /// The method a sweep of this parameter runs.
    pub fn method(self) -> MethodKind {
        match self {
            SweepParam::Eta => MethodKind::Classifier,
            _ => MethodKind::Projection,
        }
    }
    /// A recovery constant's value in `cfg`.
    fn recovery_value(self, cfg: &ExecutiveConfig) -> Option<u32> {
        match self {
            SweepParam::Stuck => Some(cfg.stuck_cycles),
            SweepParam::Explore => Some(cfg.explore_cycles),
            SweepParam::Turn => Some(cfg.turn_cycles),
            _ => None,
        }
    }
}

/// Largest recovery constant a sweep may ask for, cycles (50 s of planning).
pub const MAX_RECOVERY_CYCLES: f32 = 200.0;

/// `--sweep gamma=0.2,0.4`, `--sweep eta=0,1,4`, `--sweep steps=10,5,3,2`, or one of the
/// recovery's constants: `--sweep stuck=4,8,16`, `explore=8,16,32`, `turn=0,6,12`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub param: SweepParam,
    pub values: Vec<f32>,
}

impl Sweep {
    pub fn parse(s: &str) -> Result<Self> {
        let (name, list) = s.split_once('=').ok_or_else(|| {
            EvalError::Options(format!(
                "--sweep needs PARAM=V1,V2,... (gamma, eta, steps, stuck, explore or turn), got '{s}'"
            ))
        })?;
        let param = match name.trim() {
            "gamma" => SweepParam::Gamma,
            "eta" => SweepParam::Eta,
            "steps" => SweepParam::Steps,
            "stuck" => SweepParam::Stuck,
            "explore" => SweepParam::Explore,
            "turn" => SweepParam::Turn,
            other => {
                return Err(EvalError::Options(format!(
                    "--sweep: unknown parameter '{other}' (gamma, eta, steps, stuck, explore or turn)"
                )));
            }
        };
        let mut values = Vec::new();
        for v in list.split(',').filter(|v| !v.trim().is_empty()) {
            let x: f32 = v.trim().parse().map_err(|_| {
                EvalError::Options(format!("--sweep {}: '{v}' is not a number", param.name()))
            })?;
            check_param(param, x)?;
            values.push(x);
        }
        if values.is_empty() {
            return Err(EvalError::Options(format!(
                "--sweep {}: no values",
                param.name()
            )));
        }
        Ok(Sweep { param, values })
    }
}

/// Most denoising steps a sweep may ask for (the model's own `T` is checked when the
/// model is loaded: a value above it fails the drive with the planner's error).
pub const MAX_SWEEP_STEPS: f32 = 1000.0;

fn check_param(param: SweepParam, x: f32) -> Result<()> {
    let ok = match param {
        SweepParam::Gamma => x.is_finite() && x > 0.0,
        SweepParam::Eta => x.is_finite() && x >= 0.0,
        SweepParam::Steps => x.fract() == 0.0 && (1.0..=MAX_SWEEP_STEPS).contains(&x),
        // stuck = 0 is no recovery at all: that is the no-recovery rule, not a constant.
        SweepParam::Stuck | SweepParam::Explore => {
            x.fract() == 0.0 && (1.0..=MAX_RECOVERY_CYCLES).contains(&x)
        }
        // turn = explore turns through the whole exploration; more is the same.
        SweepParam::Turn => {
            x.fract() == 0.0
                && (0.0..=ExecutiveConfig::default().explore_cycles as f32).contains(&x)
        }
    };
    if ok {
        Ok(())
    } else {
        Err(EvalError::Options(format!(
            "{} must be {}, got {x}",
            param.name(),
            match param {
                SweepParam::Gamma => "finite and > 0",
                SweepParam::Eta => "finite and >= 0",
                SweepParam::Steps => "a whole number in 1..=1000",
                SweepParam::Stuck | SweepParam::Explore => "a whole number of cycles in 1..=200",
                SweepParam::Turn =>
                    "a whole number of cycles from 0 to the exploration's (explore_cycles, 16)",
            }
        )))
    }
}

/// One method with its parameters: a row of the tables.
#[derive(Debug, Clone, PartialEq)]
pub struct Arm {
    pub kind: MethodKind,
    pub gamma: f32,
    pub eta: f32,
    /// Denoising steps per planning call; `None`: the model's training steps (the
    /// plain DDPM sampler, every arm of the main table).
    pub steps: Option<usize>,
    /// One of the recovery's constants changed from the executive's default (a recovery
    /// sweep); `None`: the defaults.
    pub recovery: Option<(SweepParam, u32)>,
    /// Selection and recovery, shared by every arm of a table unless ablated.
    pub rule: DeployRule,
    /// What the executive is told about the world (matched unless a mismatch arm).
    pub mismatch: Mismatch,
    /// The model set (index into [`EvalOptions::models`]); 0 is the shipped pair.
    pub model: usize,
}

impl Arm {
    /// An arm of `kind` with the matched rule, matched models and the shipped model set.
    pub fn new(kind: MethodKind, gamma: f32, eta: f32) -> Self {
        Arm {
            kind,
            gamma,
            eta,
            steps: None,
            recovery: None,
            rule: DeployRule::Matched,
            mismatch: Mismatch::None,
            model: 0,
        }
    }

    /// Short label, unique per arm: `projection(gamma=0.5)`, `classifier(eta=1)`,
    /// `vanilla(rule=nomad)`, `filter(gamma=0.5,mismatch=tilt)`, ... The shipped model
    /// set, the matched rule and matched models add nothing.
    pub fn label(&self) -> String {
        let base = self.base_label();
        let mut extra = Vec::new();
        if let Some(k) = self.steps {
            extra.push(format!("steps={k}"));
        }
        if let Some((p, v)) = self.recovery {
            extra.push(format!("{}={v}", p.name()));
        }
        if self.rule != DeployRule::Matched {
            extra.push(format!("rule={}", self.rule.name()));
        }
        if self.mismatch != Mismatch::None {
            extra.push(format!("mismatch={}", self.mismatch.name()));
        }
        if self.model != 0 {
            extra.push(format!("model={}", self.model));
        }
        if extra.is_empty() {
            return base;
        }
        let extra = extra.join(",");
        match base.strip_suffix(')') {
            Some(b) => format!("{b},{extra})"),
            None => format!("{base}({extra})"),
        }
    }

    fn base_label(&self) -> String {
        match self.kind {
            MethodKind::Classifier => format!("classifier(eta={},gamma={})", self.eta, self.gamma),
            MethodKind::Projection | MethodKind::Filter => {
                format!("{}(gamma={})", self.kind.name(), self.gamma)
            }
            k => k.name().to_string(),
        }
    }

    /// The paper's row name (with the rule, mismatch and model set when not the main
    /// table's).
    pub fn paper_label(&self) -> String {
        let name = match self.kind {
            MethodKind::Vanilla => "Vanilla NoMaD".into(),
            MethodKind::Finetuned => "NoMaD Finetuned".into(),
            MethodKind::Filter => format!("NoMaD with Safety Filter (gamma={})", self.gamma),
            MethodKind::Classifier => format!(
                "Classifier risk guidance (eta={}, gamma={})",
                self.eta, self.gamma
            ),
            MethodKind::Projection => match self.steps {
                Some(k) => format!(
                    "Risk-guided diffusion, projection (gamma={}, {k} denoising steps)",
                    self.gamma
                ),
                None => format!("Risk-guided diffusion, projection (gamma={})", self.gamma),
            },
        };
        let mut extra = Vec::new();
        if let Some((p, v)) = self.recovery {
            extra.push(format!("recovery {} = {v} cycles", p.name()));
        }
        if self.rule != DeployRule::Matched {
            extra.push(format!("rule: {}", self.rule.name()));
        }
        if self.mismatch != Mismatch::None {
            extra.push(format!("mismatch: {}", self.mismatch.name()));
        }
        if self.model != 0 {
            extra.push(format!("model set {}", self.model));
        }
        if extra.is_empty() {
            name
        } else {
            format!("{name} [{}]", extra.join("; "))
        }
    }

    /// The executive's settings for this arm's drive of a trial seeded `seed`: the
    /// guidance, gamma, steps and the deploy rule; everything else the shipped defaults
    /// (the escape and stop settings from `opts`).
    pub fn executive_config(&self, opts: &EvalOptions, seed: u64) -> ExecutiveConfig {
        let mut cfg = ExecutiveConfig {
            method: self.guidance(),
            gamma: self.gamma,
            samples: opts.samples,
            denoising_steps: self.steps,
            seed,
            escape_gamma: opts.escape_gamma,
            stop_after_s: opts.stop_after_s,
            arrival_steps: opts.arrival_steps,
            ..Default::default()
        };
        self.rule.apply(&mut cfg);
        match self.recovery {
            Some((SweepParam::Stuck, v)) => cfg.stuck_cycles = v,
            Some((SweepParam::Explore, v)) => cfg.explore_cycles = v,
            Some((SweepParam::Turn, v)) => cfg.turn_cycles = v,
            _ => {}
        }
        cfg
    }

    /// The sampler's method.
    pub fn guidance(&self) -> GuidanceMethod {
        match self.kind {
            MethodKind::Vanilla | MethodKind::Finetuned => GuidanceMethod::None,
            MethodKind::Filter => GuidanceMethod::Filter,
            MethodKind::Classifier => GuidanceMethod::Classifier { eta: self.eta },
            MethodKind::Projection => GuidanceMethod::projection_default(),
        }
    }

    /// Whether this arm runs the finetuned model (otherwise the base model).
    pub fn finetuned(&self) -> bool {
        self.kind == MethodKind::Finetuned
    }

    fn same(&self, o: &Arm) -> bool {
        self.label() == o.label()
    }
}

/// A base model and its finetuned counterpart (the finetuned arm runs the latter).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSet {
    pub base: PathBuf,
    pub finetuned: PathBuf,
}

impl ModelSet {
    /// The shipped pair, `rover/models/v3-base-s0` and `v4-finetuned-dagger-s0` under `root`.
    pub fn shipped(root: &Path) -> Self {
        ModelSet {
            base: root.join("rover/models/v3-base-s0"),
            finetuned: root.join("rover/models/v4-finetuned-dagger-s0"),
        }
    }
}

/// Everything an evaluation needs.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub scenarios: Vec<PathBuf>,
    pub methods: Vec<MethodKind>,
    pub sweeps: Vec<Sweep>,
    /// Trials per cell.
    pub trials: u32,
    /// Index of the first trial.
    pub first_trial: u32,
    pub seed: u64,
    /// Samples N per cycle.
    pub samples: usize,
    pub gamma: f32,
    pub eta: f32,
    /// Worker threads (one ONNX policy each at a time).
    pub threads: usize,
    /// Overrides the scenarios' `[trials] time_limit_s`.
    pub time_limit_s: Option<f64>,
    /// The model sets (trained with different seeds); every arm runs on each. Set 0
    /// is the shipped pair.
    pub models: Vec<ModelSet>,
    /// Deploy rules (every method runs under each; the main table's is `Matched`).
    pub rules: Vec<DeployRule>,
    /// Model mismatches (every method runs under each; `None` is the matched case).
    pub mismatches: Vec<Mismatch>,
    pub out: PathBuf,
    /// Trajectories per method drawn on each scenario's picture.
    pub draw_trials: usize,
    pub progress: bool,
    /// Keep the trials already in the output's `trials.jsonl` (same arm, scenario, trial,
    /// seed and escape and stop settings) and run only the missing ones, appending to it.
    pub resume: bool,
    /// With `resume`: run nothing, and write the outputs of the trials that every arm has
    /// already driven on a scenario (a run in progress, reported on paired trials).
    pub report_only: bool,
    /// The risk settings' escape ceiling (`None`: never escape) and patience before a
    /// latched safe stop, which ends the drive as a stall (`None`: never latch).
    pub escape_gamma: Option<f32>,
    pub stop_after_s: Option<f64>,
    /// The arrival rule's threshold on the distance head's estimate, steps
    /// (`ExecutiveConfig::arrival_steps`; a constant to choose on validation worlds).
    pub arrival_steps: f32,
}

/// The largest arrival threshold an evaluation accepts, steps of 0.25 s (the distance
/// head's estimates near a goal are a few steps; 20 is 5 s of driving).
pub const MAX_ARRIVAL_STEPS: f32 = policy::MAX_ARRIVAL_STEPS;

/// The arrival threshold of a run whose command line names none: the one the models
/// carry in their `model.json` (`arrival_steps`, for a distance head whose label differs
/// from recipe v3's), else the executive's default. `models` are the model directories
/// the run drives with; if they carry different thresholds (or some carry one and some
/// not), that is an error: the run must name its threshold.
pub fn models_arrival_steps<'a>(
    models: impl IntoIterator<Item = &'a Path>,
) -> Result<f32, EvalError> {
    let mut seen: Vec<(String, Option<f32>)> = Vec::new();
    for dir in models {
        let meta = policy::ModelMeta::load(dir).map_err(|e| EvalError::Model {
            path: dir.display().to_string(),
            reason: e.to_string(),
        })?;
        let name = dir.display().to_string();
        if !seen.iter().any(|(n, _)| *n == name) {
            seen.push((name, meta.arrival_steps));
        }
    }
    let first = seen.first().and_then(|(_, v)| *v);
    if seen.iter().any(|(_, v)| *v != first) {
        let list: Vec<String> = seen
            .iter()
            .map(|(n, v)| match v {
                Some(v) => format!("{n}: {v}"),
                None => format!("{n}: the executive's default"),
            })
            .collect();
        return Err(EvalError::Options(format!(
            "the models carry different arrival thresholds ({}); give --arrival-steps",
            list.join(", ")
        )));
    }
    Ok(first.unwrap_or(autonomy::ExecutiveConfig::default().arrival_steps))
}

impl EvalOptions {
    /// Checks the numbers (not the files).
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(EvalError::Options(m));
        if self.scenarios.is_empty() {
            return bad("no scenario given".into());
        }
        if self.methods.is_empty() && self.sweeps.is_empty() {
            return bad("no method and no sweep given".into());
        }
        if self.trials == 0 {
            return bad("--trials must be at least 1".into());
        }
        if self.samples == 0 || self.samples > 4096 {
            return bad(format!(
                "--samples must be in 1..=4096, got {}",
                self.samples
            ));
        }
        check_param(SweepParam::Gamma, self.gamma)?;
        check_param(SweepParam::Eta, self.eta)?;
        if self.threads == 0 {
            return bad("--threads must be at least 1".into());
        }
        if self.models.is_empty() {
            return bad("no model set given".into());
        }
        if self.rules.is_empty() {
            return bad("no deploy rule given".into());
        }
        if self.mismatches.is_empty() {
            return bad("no mismatch setting given (use none for matched models)".into());
        }
        if let Some(t) = self.time_limit_s
            && !(t.is_finite() && t > 0.0)
        {
            return bad(format!("--time-limit must be finite and > 0 s, got {t}"));
        }
        if let Err(e) = policy::check_arrival_steps("--arrival-steps", self.arrival_steps) {
            return bad(e);
        }
        Ok(())
    }

    /// The arms of the main table: per model set, one per method, rule and mismatch.
    pub fn table_arms(&self) -> Vec<Arm> {
        let mut arms: Vec<Arm> = Vec::new();
        for model in 0..self.models.len() {
            for &kind in &self.methods {
                for &rule in &self.rules {
                    for &mismatch in &self.mismatches {
                        let a = Arm {
                            rule,
                            mismatch,
                            model,
                            ..Arm::new(kind, self.gamma, self.eta)
                        };
                        if !arms.iter().any(|b| b.same(&a)) {
                            arms.push(a);
                        }
                    }
                }
            }
        }
        arms
    }

    /// The arms: [`EvalOptions::table_arms`], then per model set one per sweep value
    /// (matched rule and models; duplicates merged).
    pub fn arms(&self) -> Vec<Arm> {
        let mut arms: Vec<Arm> = Vec::new();
        let mut push = |a: Arm| {
            if !arms.iter().any(|b| b.same(&a)) {
                arms.push(a);
            }
        };
        for a in self.table_arms() {
            push(a);
        }
        for model in 0..self.models.len() {
            for s in &self.sweeps {
                for &v in &s.values {
                    let (gamma, eta, steps) = match s.param {
                        SweepParam::Gamma => (v, self.eta, None),
                        SweepParam::Eta => (self.gamma, v, None),
                        SweepParam::Steps => (self.gamma, self.eta, Some(v as usize)),
                        _ => (self.gamma, self.eta, None),
                    };
                    // The default's value is the plain arm (its drives are the main
                    // table's, not a second copy of them).
                    let recovery = s
                        .param
                        .recovery_value(&ExecutiveConfig::default())
                        .filter(|&d| d as f32 != v)
                        .map(|_| (s.param, v as u32));
                    push(Arm {
                        steps,
                        recovery,
                        model,
                        ..Arm::new(s.param.method(), gamma, eta)
                    });
                }
            }
        }
        arms
    }

    /// The model directory an arm runs.
    pub fn model_dir(&self, arm: &Arm) -> Result<&Path> {
        let set = self.models.get(arm.model).ok_or_else(|| {
            EvalError::Options(format!(
                "arm {} names model set {} of {}",
                arm.label(),
                arm.model,
                self.models.len()
            ))
        })?;
        Ok(if arm.finetuned() {
            &set.finetuned
        } else {
            &set.base
        })
    }
}

/// A loaded scenario.
pub struct ScenarioRun {
    pub name: String,
    pub path: PathBuf,
    pub world: Arc<World>,
    pub trials: Vec<TrialPlan>,
}

/// One trial with its shortest path.
#[derive(Debug, Clone)]
pub struct TrialPlan {
    pub trial: Trial,
    pub shortest_m: f64,
    /// `astar` (ground-truth grid) or `straight` (no grid connects start and goal).
    pub shortest_from: &'static str,
}

/// Loads a scenario and plans its trials (`first..first + count`).
pub fn load_scenario(
    path: &Path,
    first: u32,
    count: u32,
    time_limit_s: Option<f64>,
) -> Result<ScenarioRun> {
    let err = |reason: String| EvalError::Scenario {
        path: path.display().to_string(),
        reason,
    };
    // World::load's error names the file already.
    let world = World::load(path).map_err(|e| EvalError::Options(e.to_string()))?;
    if world.trials.is_none() {
        return Err(err("has no [trials] section".into()));
    }
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let grids: Vec<TraversabilityGrid> = [0.3, 0.2, 0.1]
        .iter()
        .map(|&m| TraversabilityGrid::new(&world, 0.2, m, 0.7))
        .collect();
    let mut trials = Vec::new();
    for i in first..first.saturating_add(count) {
        let mut trial = world.trial(i).map_err(|e| err(e.to_string()))?;
        if let Some(t) = time_limit_s {
            trial.time_limit_s = t;
        }
        let (shortest_m, shortest_from) = shortest_path_m(&grids, &trial);
        trials.push(TrialPlan {
            trial,
            shortest_m,
            shortest_from,
        });
    }
    Ok(ScenarioRun {
        name,
        path: path.to_path_buf(),
        world: Arc::new(world),
        trials,
    })
}

/// Shortest start-goal path length: the expert's A* on the first grid that connects
/// them, shortcut by line of sight, with the exact start and goal as ends; the straight
/// line when none does.
pub fn shortest_path_m(grids: &[TraversabilityGrid], trial: &Trial) -> (f64, &'static str) {
    let (a, b) = ([trial.start.x, trial.start.y], [trial.goal.x, trial.goal.y]);
    for g in grids {
        if let Some(mut p) = g.shortest_path(a, b) {
            p = smooth(g, &p, 0);
            if let Some(f) = p.first_mut() {
                *f = a;
            }
            if let Some(l) = p.last_mut() {
                *l = b;
            }
            return (path_length(&p), "astar");
        }
    }
    ((b[0] - a[0]).hypot(b[1] - a[1]), "straight")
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

/// One trial driven by the executive, with what the tables need.
#[derive(Debug, Clone)]
pub struct Drive {
    pub outcome: TrialOutcome,
    /// Failure kind (`fall`, `rock-strike`, ...) and hazard kind, if any.
    pub failure_kind: Option<String>,
    /// Rover positions: the start, then after every executed cycle.
    pub poses: Vec<[f32; 2]>,
    pub min_clearance_m: Option<f64>,
    /// Cycles whose plan was a safe stop (no safe trajectory / stationary fallback).
    pub safe_stops: u32,
    pub rejections: u64,
    /// Previous-projection plus small-action-projection iterations.
    pub projections: u64,
    pub truncations: u64,
    /// Wall time in the executive's cycle (sense, map, risk, encode, sample, select).
    pub planner_s: f64,
    /// Wall time in the simulator (camera render, range scan and the body's tracking
    /// step).
    pub sim_s: f64,
    /// Mean per cycle of the executive's stages, ms: sense, risk, encode, sample.
    pub stage_ms: [f64; 4],
    /// Per stage ([`autonomy::executive::STAGES`]: sense, risk, encode, sample,
    /// select): median, 99th percentile (nearest rank) and maximum over the cycles, ms.
    pub stage_pct_ms: [[f64; 3]; 5],
    /// Per cycle: the executed trajectory's absolute risk minus the gamma in force, and
    /// minus the commanded gamma (largest over the cycles that moved; `None`: none did).
    pub max_executed_over_gamma_in_force: Option<f64>,
    pub max_executed_over_gamma: Option<f64>,
    /// Cycles that escaped (gamma in force above the commanded gamma).
    pub escape_cycles: u32,
    /// Longest run of cycles without a safe trajectory, mission seconds.
    pub longest_no_safe_s: f64,
    /// The drive ended in a latched safe stop (no safe trajectory for the settings'
    /// `stop_after_s`; without a ground it would never move again): a stall.
    pub latched: bool,
    /// Largest distance of the body from the trajectory it was tracking, metres, and the
    /// margin the footprint dilation leaves for it (`risk::RiskParams::tracking_margin_m`).
    pub max_tracking_error_m: f64,
    pub tracking_margin_m: f64,
    /// The executive's cycle time (sense, map, risk, encode, sample, select), ms:
    /// median, 99th percentile (nearest rank) and maximum over the drive's cycles.
    pub cycle_ms: [f64; 3],
    /// The escape and stop settings the drive ran with.
    pub escape_gamma: Option<f32>,
    pub stop_after_s: Option<f64>,
    /// The arrival threshold the drive ran with, steps.
    pub arrival_steps: f32,
    /// The body's closest approach to the goal over the drive (cycle ends), metres.
    pub closest_to_goal_m: f64,
}

/// The simulated vehicle of a trial: the trial's start and goal flag, the world's
/// `[rover.estimation]` settings, sensor noise seeded from the executive's seed.
pub fn trial_vehicle(
    world: Arc<World>,
    trial: &Trial,
    seed: u64,
) -> Result<SimVehicle, DriveError> {
    trial_vehicle_with(world, trial, seed, Mismatch::None)
}

/// [`trial_vehicle`] with the sensors and estimate of `mismatch`.
pub fn trial_vehicle_with(
    world: Arc<World>,
    trial: &Trial,
    seed: u64,
    mismatch: Mismatch,
) -> Result<SimVehicle, DriveError> {
    let setup = |e: String| DriveError::Executive(autonomy::ExecutiveError::Setup(e));
    let cfg = mismatch.vehicle(SimVehicleConfig::for_world(&world, seed));
    let sim = Sim::for_trial(world, trial).map_err(|e| setup(e.to_string()))?;
    SimVehicle::new(sim, cfg).map_err(setup)
}

/// Drives one trial to its end with the closed-loop driver; `on_cycle` sees every cycle.
pub fn drive_observed(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
    on_cycle: impl FnMut(u32, &autonomy::Step, &Executive, &SimVehicle),
) -> Result<Drive, DriveError> {
    drive_observed_with(world, trial, policy, cfg, Mismatch::None, on_cycle)
}

/// [`drive_observed`] with the executive told the world through `mismatch`.
pub fn drive_observed_with(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
    mismatch: Mismatch,
    mut on_cycle: impl FnMut(u32, &autonomy::Step, &Executive, &SimVehicle),
) -> Result<Drive, DriveError> {
    let (exec, vehicle, goal) = trial_setup(&world, trial, policy, cfg, mismatch)?;
    drive_from(world, trial, exec, vehicle, goal, |c, st, e, v| {
        on_cycle(c, st, e, v)
    })
    .map(|(d, _)| d)
}

/// The planner state of every cycle of one trial's drive (see [`drive_observed`]), for
/// re-planning the same states with other settings.
pub fn drive_plan_states(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
) -> Result<Vec<autonomy::executive::PlanState>, DriveError> {
    let (mut exec, vehicle, goal) = trial_setup(&world, trial, policy, cfg, Mismatch::None)?;
    let mut states = Vec::new();
    exec.capture_plan_state();
    drive_from(world, trial, exec, vehicle, goal, |_, _, e, _| {
        states.extend(e.take_plan_state());
        e.capture_plan_state();
    })?;
    Ok(states)
}

/// A trial's executive, vehicle and goal.
fn trial_setup(
    world: &Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
    mismatch: Mismatch,
) -> Result<(Executive, SimVehicle, Goal), DriveError> {
    let setup = |e: String| DriveError::Executive(autonomy::ExecutiveError::Setup(e));
    let image = world.goal_image(trial).map_err(|e| setup(e.to_string()))?;
    let vehicle = trial_vehicle_with(world.clone(), trial, cfg.seed, mismatch)?;
    let capability = mismatch.capability(vehicle.capability());
    let mut exec = Executive::new(policy, capability, trial.start, cfg)?;
    // As the rover process does at start-up: the first cycle is timed as the later ones.
    exec.warm_up()?;
    Ok((
        exec,
        vehicle,
        Goal {
            id: 1,
            image,
            route: 1,
        },
    ))
}

fn drive_from(
    world: Arc<World>,
    trial: &Trial,
    mut exec: Executive,
    mut vehicle: SimVehicle,
    goal: Goal,
    mut on_cycle: impl FnMut(u32, &autonomy::Step, &mut Executive, &SimVehicle),
) -> Result<(Drive, Executive), DriveError> {
    let max_cycles = (trial.time_limit_s / CYCLE_S).ceil() as u32;
    let mut declared = false;
    let mut cycles = 0;
    let p0 = vehicle.sim.pose();
    let mut poses = vec![[p0.x as f32, p0.y as f32]];
    let (mut safe_stops, mut rejections, mut projections, mut truncations) = (0, 0, 0, 0);
    let (mut planner_s, mut wall_s) = (0.0, 0.0);
    let mut stage_ms = [0.0; 4];
    let mut clock = ManualClock::default();
    let (mut over_force, mut over_gamma) = (None::<f64>, None::<f64>);
    let (mut escape_cycles, mut no_safe_s, mut longest_no_safe_s) = (0u32, 0.0f64, 0.0f64);
    let mut latched = false;
    let mut cycle_times = Vec::with_capacity(max_cycles as usize);
    let mut stage_times: [Vec<f32>; 5] = Default::default();
    for _ in 0..max_cycles {
        cycles += 1;
        clock.t = vehicle.sim.time_s();
        let t0 = Instant::now();
        let st = step(
            &mut exec,
            &mut vehicle,
            &clock,
            Some(goal.clone()),
            None,
            &world.keep_out,
            None,
        )?;
        wall_s += t0.elapsed().as_secs_f64();
        let rep = &st.report;
        let exec_ms = rep.total_ms();
        planner_s += f64::from(exec_ms) / 1e3;
        for (v, ms) in stage_times.iter_mut().zip(rep.stage_ms()) {
            v.push(ms);
        }
        for (acc, v) in
            stage_ms
                .iter_mut()
                .zip([rep.sense_ms, rep.risk_ms, rep.encode_ms, rep.sample_ms])
        {
            *acc += f64::from(v);
        }
        safe_stops += u32::from(rep.safe_stop.is_some());
        cycle_times.push(exec_ms);
        escape_cycles += u32::from(rep.escape);
        if let Some(r) = rep.executed_risk {
            let f = f64::from(r - rep.gamma_in_force);
            let g = f64::from(r - exec.cfg.gamma);
            over_force = Some(over_force.map_or(f, |m| m.max(f)));
            over_gamma = Some(over_gamma.map_or(g, |m| m.max(g)));
        }
        if rep.safe_stop.is_some() {
            no_safe_s += CYCLE_S;
            longest_no_safe_s = longest_no_safe_s.max(no_safe_s);
        } else {
            no_safe_s = 0.0;
        }
        rejections += rep.stats.rejections as u64;
        projections += (rep.stats.previous_projections + rep.stats.small_action_projections) as u64;
        truncations += rep.stats.truncated as u64;
        on_cycle(cycles - 1, &st, &mut exec, &vehicle);
        if rep.arrived {
            declared = true;
            break;
        }
        if rep.latch.is_some() {
            latched = true;
            break;
        }
        let p = vehicle.sim.pose();
        poses.push([p.x as f32, p.y as f32]);
        if vehicle.sim.failure().is_some() {
            break;
        }
    }
    let sim = &vehicle.sim;
    let g = [trial.goal.x, trial.goal.y];
    let p = sim.pose();
    for v in &mut stage_ms {
        *v /= f64::from(cycles.max(1));
    }
    let closest_to_goal_m = poses
        .iter()
        .map(|q| (f64::from(q[0]) - g[0]).hypot(f64::from(q[1]) - g[1]))
        .fold((p.x - g[0]).hypot(p.y - g[1]), f64::min);
    let outcome = TrialOutcome {
        goal_success: declared
            && sim.failure().is_none()
            && sim.goal_reached(g, trial.goal_tolerance_m),
        safety_failure: sim.failure().map(|f| format!("{f:?}")),
        declared_arrival: declared,
        time_s: sim.time_s(),
        path_m: sim.distance_m(),
        cycles,
        final_distance_to_goal_m: (p.x - g[0]).hypot(p.y - g[1]),
    };
    let drive = Drive {
        outcome,
        closest_to_goal_m,
        failure_kind: sim.failure().map(failure_name),
        poses,
        min_clearance_m: sim.min_clearance().map(|c| c.0),
        safe_stops,
        rejections,
        projections,
        truncations,
        planner_s,
        sim_s: (wall_s - planner_s).max(0.0),
        stage_ms,
        max_executed_over_gamma_in_force: over_force,
        max_executed_over_gamma: over_gamma,
        escape_cycles,
        longest_no_safe_s,
        latched,
        max_tracking_error_m: sim.max_deviation_m(),
        tracking_margin_m: exec.risk_map().params().tracking_margin_m,
        cycle_ms: {
            let c = autonomy::mission::cycle_times(cycle_times.iter().copied());
            [f64::from(c.p50), f64::from(c.p99), f64::from(c.max)]
        },
        stage_pct_ms: stage_times.map(|v| {
            let c = autonomy::mission::cycle_times(v.into_iter());
            [f64::from(c.p50), f64::from(c.p99), f64::from(c.max)]
        }),
        escape_gamma: exec.cfg.escape_gamma,
        stop_after_s: exec.cfg.stop_after_s,
        arrival_steps: exec.cfg.arrival_steps,
    };
    Ok((drive, exec))
}

/// [`drive_with`] that hands the model back for the next drive (an evaluation worker
/// keeps its loaded models: loading one costs about as much as two seconds of mission
/// time). A model carries nothing from one drive into the next that changes a decision:
/// its only memory is the split encoder's frame cache, keyed by the frame itself, whose
/// kept tokens are the ones that would be computed again.
pub fn drive_keeping_policy(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
    mismatch: Mismatch,
) -> Result<(Drive, Policy), DriveError> {
    let (exec, vehicle, goal) = trial_setup(&world, trial, policy, cfg, mismatch)?;
    drive_from(world, trial, exec, vehicle, goal, |_, _, _, _| {})
        .map(|(d, e)| (d, e.into_policy()))
}

/// Drives one trial (see [`drive_observed`]).
pub fn drive(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
) -> Result<Drive, DriveError> {
    drive_observed(world, trial, policy, cfg, |_, _, _, _| {})
}

/// Drives one trial with the executive told the world through `mismatch`.
pub fn drive_with(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
    mismatch: Mismatch,
) -> Result<Drive, DriveError> {
    drive_observed_with(world, trial, policy, cfg, mismatch, |_, _, _, _| {})
}

/// One row of `trials.csv` (and one line of `trials.jsonl`, which also has the poses).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrialRecord {
    pub arm: String,
    pub method: String,
    pub gamma: f32,
    pub eta: f32,
    /// The deploy rule and mismatch ([`DeployRule::name`], [`Mismatch::name`]) and the
    /// model directory the drive ran (records of runs before they existed: empty, and
    /// never resumed from).
    #[serde(default)]
    pub rule: String,
    #[serde(default)]
    pub mismatch: String,
    #[serde(default)]
    pub model: String,
    /// The arm's model set ([`Arm::model`]).
    #[serde(default)]
    pub model_set: usize,
    /// The body's closest approach to the goal over the drive, metres, and whether it
    /// came within the goal tolerance without declaring arrival (a missed arrival).
    #[serde(default)]
    pub closest_to_goal_m: Option<f64>,
    #[serde(default)]
    pub missed_arrival: bool,
    pub scenario: String,
    pub trial: u32,
    pub seed: u64,
    pub goal_success: bool,
    pub safety_failure: bool,
    pub failure: String,
    pub declared_arrival: bool,
    pub time_s: f64,
    /// Mission time at the declared arrival of a successful trial.
    pub time_to_goal_s: Option<f64>,
    pub path_m: f64,
    pub shortest_m: f64,
    pub shortest_from: String,
    pub spl: f64,
    pub min_clearance_m: Option<f64>,
    pub final_distance_m: f64,
    pub cycles: u32,
    pub safe_stops: u32,
    pub rejections_per_cycle: f64,
    pub projections_per_cycle: f64,
    pub truncations_per_cycle: f64,
    pub planner_s: f64,
    pub sim_s: f64,
    pub wall_s: f64,
    pub sense_ms: f64,
    pub risk_ms: f64,
    pub encode_ms: f64,
    pub sample_ms: f64,
    /// The rover's positions (for the trajectory pictures).
    pub poses: Vec<[f32; 2]>,
    /// See [`Drive`]: the promise (never above 0 for the guarded methods), escapes,
    /// stalls, tracking and cycle time. Absent in records of older runs.
    #[serde(default)]
    pub max_executed_over_gamma_in_force: Option<f64>,
    #[serde(default)]
    pub max_executed_over_gamma: Option<f64>,
    #[serde(default)]
    pub escape_cycles: u32,
    #[serde(default)]
    pub longest_no_safe_s: f64,
    #[serde(default)]
    pub latched: bool,
    #[serde(default)]
    pub max_tracking_error_m: f64,
    #[serde(default)]
    pub tracking_margin_m: f64,
    #[serde(default)]
    pub cycle_p50_ms: f64,
    #[serde(default)]
    pub cycle_p99_ms: f64,
    #[serde(default)]
    pub cycle_max_ms: f64,
    /// Per stage (sense, risk, encode, sample, select): p50, p99, max over the drive's
    /// cycles, ms (zeros in records of older runs).
    #[serde(default)]
    pub stage_pct_ms: [[f64; 3]; 5],
    /// The escape and stop settings of the drive (records of runs before they existed:
    /// escape up to 0.9, never latched, as those runs drove).
    #[serde(default = "legacy_escape_gamma")]
    pub escape_gamma: Option<f32>,
    #[serde(default)]
    pub stop_after_s: Option<f64>,
    /// The arrival threshold, steps (records of runs before it was an option: 1, the
    /// default they drove with).
    #[serde(default = "legacy_arrival_steps")]
    pub arrival_steps: f32,
}

fn legacy_escape_gamma() -> Option<f32> {
    Some(0.9)
}

fn legacy_arrival_steps() -> f32 {
    1.0
}

impl TrialRecord {
    fn new(arm: &Arm, scenario: &str, plan: &TrialPlan, seed: u64, d: Drive, wall_s: f64) -> Self {
        let o = &d.outcome;
        let c = f64::from(o.cycles.max(1));
        let spl = if o.goal_success {
            plan.shortest_m / o.path_m.max(plan.shortest_m).max(1e-9)
        } else {
            0.0
        };
        TrialRecord {
            arm: arm.label(),
            method: arm.kind.name().to_string(),
            gamma: arm.gamma,
            eta: arm.eta,
            rule: arm.rule.name().to_string(),
            mismatch: arm.mismatch.name().to_string(),
            model: String::new(),
            model_set: arm.model,
            closest_to_goal_m: Some(d.closest_to_goal_m),
            missed_arrival: !o.declared_arrival
                && d.closest_to_goal_m <= plan.trial.goal_tolerance_m,
            scenario: scenario.to_string(),
            trial: plan.trial.index,
            seed,
            goal_success: o.goal_success,
            safety_failure: o.safety_failure.is_some(),
            failure: d.failure_kind.clone().unwrap_or_default(),
            declared_arrival: o.declared_arrival,
            time_s: o.time_s,
            time_to_goal_s: o.goal_success.then_some(o.time_s),
            path_m: o.path_m,
            shortest_m: plan.shortest_m,
            shortest_from: plan.shortest_from.to_string(),
            spl,
            min_clearance_m: d.min_clearance_m,
            final_distance_m: o.final_distance_to_goal_m,
            cycles: o.cycles,
            safe_stops: d.safe_stops,
            rejections_per_cycle: d.rejections as f64 / c,
            projections_per_cycle: d.projections as f64 / c,
            truncations_per_cycle: d.truncations as f64 / c,
            planner_s: d.planner_s,
            sim_s: d.sim_s,
            wall_s,
            sense_ms: d.stage_ms[0],
            risk_ms: d.stage_ms[1],
            encode_ms: d.stage_ms[2],
            sample_ms: d.stage_ms[3],
            poses: d.poses,
            max_executed_over_gamma_in_force: d.max_executed_over_gamma_in_force,
            max_executed_over_gamma: d.max_executed_over_gamma,
            escape_cycles: d.escape_cycles,
            longest_no_safe_s: d.longest_no_safe_s,
            latched: d.latched,
            max_tracking_error_m: d.max_tracking_error_m,
            tracking_margin_m: d.tracking_margin_m,
            cycle_p50_ms: d.cycle_ms[0],
            cycle_p99_ms: d.cycle_ms[1],
            cycle_max_ms: d.cycle_ms[2],
            stage_pct_ms: d.stage_pct_ms,
            escape_gamma: d.escape_gamma,
            stop_after_s: d.stop_after_s,
            arrival_steps: d.arrival_steps,
        }
    }
}

/// The failure (as [`TrialRecord::failure`] names it) in a hazard whose danger is not in
/// its geometry: a high-severity `rough` patch, the test worlds' sand trap (5 cm ripples
/// that the range sensor, and so System 2, sees only as mild roughness;
/// `docs/world.md`). Every other failure is geometric: a fall, a tip-over, a rock strike,
/// a crater's or slope's severity, leaving the world.
pub const UNSEEN_HAZARD_FAILURE: &str = "severe-hazard (rough)";

/// A safety failure's name in the records: its kind, and the hazard's kind when a hazard
/// caused it (`fall (ditch)`, `severe-hazard (rough)`).
pub fn failure_name(f: &sim::safety::SafetyFailure) -> String {
    match f.hazard_kind {
        Some(k) => format!("{} ({})", f.kind.name(), k.name()),
        None => f.kind.name().to_string(),
    }
}

impl TrialRecord {
    /// The drive ended neither at the goal, in a safety failure nor in a declared
    /// arrival: it stalled (a latched safe stop, or the time limit).
    pub fn stalled(&self) -> bool {
        !self.goal_success && !self.safety_failure && !self.declared_arrival
    }

    /// A safety failure other than in a hazard the map cannot see
    /// ([`UNSEEN_HAZARD_FAILURE`]): what a geometric System 2 is there to prevent.
    pub fn geometric_failure(&self) -> bool {
        self.safety_failure && self.failure != UNSEEN_HAZARD_FAILURE
    }
}

/// Two-sided exact McNemar p-value of paired binary outcomes with `b` pairs where only
/// the first arm has the outcome and `c` where only the second has it: the binomial
/// test of `min(b, c)` in `b + c` trials at 1/2, doubled, at most 1 (1 when `b = c`).
pub fn mcnemar_exact(b: u32, c: u32) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    let mut ln_term = -f64::from(n) * std::f64::consts::LN_2;
    let mut sum = 0.0;
    for i in 0..=k {
        sum += ln_term.exp();
        ln_term += f64::from(n - i).ln() - f64::from(i + 1).ln();
    }
    (2.0 * sum).min(1.0)
}

/// The paired comparison of two arms on one scenario over the trials both drove (the
/// same trial index and seed, and model set when pooled: common random numbers).
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    pub scenario: String,
    pub a: Arm,
    pub b: Arm,
    /// Pairs of drives.
    pub n: u32,
    /// Per outcome ([`PAIRED_OUTCOMES`]): how many of A's and of B's drives had it, and
    /// the discordant pairs (A only, B only).
    pub counts: [[u32; 2]; PAIRED_OUTCOMES.len()],
    pub discordant: [[u32; 2]; PAIRED_OUTCOMES.len()],
}

/// The outcomes a [`Paired`] compares.
pub const PAIRED_OUTCOMES: [&str; 4] = ["GS", "SF", "stalled", "geometric SF"];

impl Paired {
    /// Compares the records `ra` of arm `a` with `rb` of arm `b` (one scenario), paired
    /// by model set, trial and seed.
    pub fn of(scenario: &str, a: &Arm, b: &Arm, ra: &[&TrialRecord], rb: &[&TrialRecord]) -> Self {
        let mut p = Paired {
            scenario: scenario.to_string(),
            a: a.clone(),
            b: b.clone(),
            n: 0,
            counts: [[0; 2]; PAIRED_OUTCOMES.len()],
            discordant: [[0; 2]; PAIRED_OUTCOMES.len()],
        };
        let outcomes = |r: &TrialRecord| {
            [
                r.goal_success,
                r.safety_failure,
                r.stalled(),
                r.geometric_failure(),
            ]
        };
        for x in ra {
            let Some(y) = rb
                .iter()
                .find(|y| y.trial == x.trial && y.seed == x.seed && y.model_set == x.model_set)
            else {
                continue;
            };
            p.n += 1;
            let (ox, oy) = (outcomes(x), outcomes(y));
            for k in 0..PAIRED_OUTCOMES.len() {
                p.counts[k][0] += u32::from(ox[k]);
                p.counts[k][1] += u32::from(oy[k]);
                p.discordant[k][0] += u32::from(ox[k] && !oy[k]);
                p.discordant[k][1] += u32::from(oy[k] && !ox[k]);
            }
        }
        p
    }

    /// A's rate minus B's, percentage points, for outcome `k` of [`PAIRED_OUTCOMES`].
    pub fn difference_pts(&self, k: usize) -> f64 {
        pct(self.counts[k][0], self.n) - pct(self.counts[k][1], self.n)
    }

    /// The exact McNemar p-value for outcome `k`.
    pub fn p_value(&self, k: usize) -> f64 {
        mcnemar_exact(self.discordant[k][0], self.discordant[k][1])
    }
}

/// One (arm, scenario) cell.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub arm: Arm,
    pub scenario: String,
    pub n: u32,
    pub gs: u32,
    pub sf: u32,
    pub gs_ci: (f64, f64),
    pub sf_ci: (f64, f64),
    pub declared: u32,
    pub spl: f64,
    /// Mean over successful trials.
    pub time_to_goal_s: Option<f64>,
    /// Smallest over the cell's trials.
    pub min_clearance_m: Option<f64>,
    /// Median of the trials' minimum clearances.
    pub median_clearance_m: Option<f64>,
    pub path_m: f64,
    pub final_distance_m: f64,
    pub rejections_per_cycle: f64,
    pub projections_per_cycle: f64,
    pub truncations_per_cycle: f64,
    pub safe_stops_per_cycle: f64,
    pub cycles: u64,
    pub planner_s: f64,
    pub sim_s: f64,
    pub sim_time_s: f64,
    /// Failure kinds with counts, most frequent first.
    pub failures: Vec<(String, u32)>,
    /// Safety failures other than in a hazard the map cannot see
    /// ([`TrialRecord::geometric_failure`]).
    pub sf_geometric: u32,
    /// Drives that ended in a latched safe stop (stalls) and drives that ran out of time
    /// (neither a success, a failure nor a stall): every outcome is counted.
    pub latched: u32,
    pub timeouts: u32,
    /// Drives that declared arrival outside the goal tolerance (neither a success, a
    /// failure nor a stall).
    pub false_arrivals: u32,
    /// Drives that came within the goal tolerance and never declared arrival (`None` when
    /// some record predates the closest-approach field).
    pub missed_arrivals: Option<u32>,
    /// Distance from the goal where arrival was declared, metres: median and largest
    /// over the declared drives.
    pub declared_distance_m: Option<(f64, f64)>,
    pub escape_cycles: u64,
    /// Largest executed risk minus gamma in force over the cell (never above 0 for a
    /// guarded method) and the largest tracking error, metres.
    pub max_executed_over_gamma_in_force: Option<f64>,
    pub max_tracking_error_m: f64,
    /// Cycle time, ms: median of the trials' medians, largest of their 99th percentiles,
    /// largest cycle.
    pub cycle_p50_ms: f64,
    pub cycle_p99_ms: f64,
    pub cycle_max_ms: f64,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.fold((0.0, 0u32), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / f64::from(n))
}

impl Cell {
    /// Drives that ended neither at the goal, in a safety failure nor in a declared
    /// arrival: a latched safe stop or the time limit (a rover that never moves counts
    /// here, not as safe).
    pub fn stalled(&self) -> u32 {
        self.latched + self.timeouts
    }

    /// Summarises the records of one cell (`records` all of `arm` on `scenario`).
    pub fn summarise(arm: &Arm, scenario: &str, records: &[&TrialRecord]) -> Cell {
        let n = records.len() as u32;
        let gs = records.iter().filter(|r| r.goal_success).count() as u32;
        let sf = records.iter().filter(|r| r.safety_failure).count() as u32;
        let cycles: u64 = records.iter().map(|r| u64::from(r.cycles)).sum();
        let per_cycle = |f: &dyn Fn(&TrialRecord) -> f64| {
            records
                .iter()
                .map(|r| f(r) * f64::from(r.cycles))
                .sum::<f64>()
                / cycles.max(1) as f64
        };
        let mut clear: Vec<f64> = records.iter().filter_map(|r| r.min_clearance_m).collect();
        clear.sort_by(f64::total_cmp);
        let median = (!clear.is_empty()).then(|| {
            let m = clear.len() / 2;
            if clear.len() % 2 == 1 {
                clear[m]
            } else {
                0.5 * (clear[m - 1] + clear[m])
            }
        });
        let mut failures: Vec<(String, u32)> = Vec::new();
        for r in records.iter().filter(|r| r.safety_failure) {
            match failures.iter_mut().find(|(k, _)| *k == r.failure) {
                Some(e) => e.1 += 1,
                None => failures.push((r.failure.clone(), 1)),
            }
        }
        failures.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        Cell {
            arm: arm.clone(),
            scenario: scenario.to_string(),
            n,
            gs,
            sf,
            gs_ci: wilson(gs, n),
            sf_ci: wilson(sf, n),
            declared: records.iter().filter(|r| r.declared_arrival).count() as u32,
            spl: mean(records.iter().map(|r| r.spl)).unwrap_or(0.0),
            time_to_goal_s: mean(records.iter().filter_map(|r| r.time_to_goal_s)),
            min_clearance_m: clear.first().copied(),
            median_clearance_m: median,
            path_m: mean(records.iter().map(|r| r.path_m)).unwrap_or(0.0),
            final_distance_m: mean(records.iter().map(|r| r.final_distance_m)).unwrap_or(0.0),
            rejections_per_cycle: per_cycle(&|r| r.rejections_per_cycle),
            projections_per_cycle: per_cycle(&|r| r.projections_per_cycle),
            truncations_per_cycle: per_cycle(&|r| r.truncations_per_cycle),
            safe_stops_per_cycle: records.iter().map(|r| f64::from(r.safe_stops)).sum::<f64>()
                / cycles.max(1) as f64,
            cycles,
            planner_s: records.iter().map(|r| r.planner_s).sum(),
            sim_s: records.iter().map(|r| r.sim_s).sum(),
            sim_time_s: records.iter().map(|r| r.time_s).sum(),
            failures,
            sf_geometric: records.iter().filter(|r| r.geometric_failure()).count() as u32,
            latched: records.iter().filter(|r| r.latched).count() as u32,
            timeouts: records.iter().filter(|r| r.stalled() && !r.latched).count() as u32,
            false_arrivals: records
                .iter()
                .filter(|r| r.declared_arrival && !r.goal_success && !r.safety_failure)
                .count() as u32,
            missed_arrivals: records
                .iter()
                .all(|r| r.closest_to_goal_m.is_some())
                .then(|| records.iter().filter(|r| r.missed_arrival).count() as u32),
            declared_distance_m: {
                let mut d: Vec<f64> = records
                    .iter()
                    .filter(|r| r.declared_arrival)
                    .map(|r| r.final_distance_m)
                    .collect();
                d.sort_by(f64::total_cmp);
                (!d.is_empty()).then(|| (d[(d.len() - 1) / 2], d[d.len() - 1]))
            },
            escape_cycles: records.iter().map(|r| u64::from(r.escape_cycles)).sum(),
            max_executed_over_gamma_in_force: records
                .iter()
                .filter_map(|r| r.max_executed_over_gamma_in_force)
                .reduce(f64::max),
            max_tracking_error_m: records
                .iter()
                .map(|r| r.max_tracking_error_m)
                .fold(0.0, f64::max),
            cycle_p50_ms: {
                let mut v: Vec<f64> = records.iter().map(|r| r.cycle_p50_ms).collect();
                v.sort_by(f64::total_cmp);
                v.get(v.len() / 2).copied().unwrap_or(0.0)
            },
            cycle_p99_ms: records.iter().map(|r| r.cycle_p99_ms).fold(0.0, f64::max),
            cycle_max_ms: records.iter().map(|r| r.cycle_max_ms).fold(0.0, f64::max),
        }
    }

    pub fn gs_pct(&self) -> f64 {
        pct(self.gs, self.n)
    }
    pub fn sf_pct(&self) -> f64 {
        pct(self.sf, self.n)
    }
}

fn pct(k: u32, n: u32) -> f64 {
    if n == 0 {
        0.0
    } else {
        100.0 * f64::from(k) / f64::from(n)
    }
}

/// Everything an evaluation produced.
#[derive(Debug, Clone)]
pub struct Report {
    pub arms: Vec<Arm>,
    pub scenarios: Vec<String>,
    pub records: Vec<TrialRecord>,
    pub cells: Vec<Cell>,
    pub sweeps: Vec<Sweep>,
    /// Arms of the main table (the `--methods`).
    pub methods: Vec<MethodKind>,
    pub wall_s: f64,
    pub threads: usize,
    pub samples: usize,
    pub draw_trials: usize,
    /// Peak RSS of the evaluating process, KiB.
    pub peak_rss_kib: Option<u64>,
    pub command: String,
    /// Labels of the main table's arms (empty: one arm per `methods` kind).
    pub table: Vec<String>,
}

impl Report {
    /// Builds the cells of `records`.
    pub fn new(arms: Vec<Arm>, scenarios: Vec<String>, mut records: Vec<TrialRecord>) -> Self {
        records.sort_by(|a, b| {
            let ia = arms.iter().position(|x| x.label() == a.arm);
            let ib = arms.iter().position(|x| x.label() == b.arm);
            let sa = scenarios.iter().position(|s| *s == a.scenario);
            let sb = scenarios.iter().position(|s| *s == b.scenario);
            (ia, sa, a.trial).cmp(&(ib, sb, b.trial))
        });
        let mut cells = Vec::new();
        for arm in &arms {
            let label = arm.label();
            for s in &scenarios {
                let rs: Vec<&TrialRecord> = records
                    .iter()
                    .filter(|r| r.arm == label && r.scenario == *s)
                    .collect();
                if !rs.is_empty() {
                    cells.push(Cell::summarise(arm, s, &rs));
                }
            }
        }
        Report {
            arms,
            scenarios,
            records,
            cells,
            sweeps: Vec::new(),
            methods: Vec::new(),
            wall_s: 0.0,
            threads: 1,
            samples: 0,
            draw_trials: 10,
            peak_rss_kib: None,
            command: String::new(),
            table: Vec::new(),
        }
    }

    pub fn cell(&self, arm: &Arm, scenario: &str) -> Option<&Cell> {
        let l = arm.label();
        self.cells
            .iter()
            .find(|c| c.arm.label() == l && c.scenario == scenario)
    }

    /// The arms of the main table: those of [`Report::table`], or the first arm of each
    /// `--methods` kind (all arms when no method was given).
    pub fn table_arms(&self) -> Vec<&Arm> {
        if !self.table.is_empty() {
            return self
                .arms
                .iter()
                .filter(|a| self.table.contains(&a.label()))
                .collect();
        }
        if self.methods.is_empty() {
            return self.arms.iter().collect();
        }
        self.methods
            .iter()
            .filter_map(|k| self.arms.iter().find(|a| a.kind == *k))
            .collect()
    }

    /// Arms of a sweep, in the sweep's order.
    pub fn sweep_arms(&self, s: &Sweep) -> Vec<(f32, &Arm)> {
        s.values
            .iter()
            .filter_map(|&v| {
                self.arms
                    .iter()
                    .find(|a| {
                        a.kind == s.param.method()
                            && match s.param {
                                SweepParam::Gamma => {
                                    a.gamma == v && a.steps.is_none() && a.recovery.is_none()
                                }
                                SweepParam::Eta => a.eta == v && a.recovery.is_none(),
                                SweepParam::Steps => {
                                    a.steps == Some(v as usize) && a.recovery.is_none()
                                }
                                p => {
                                    a.steps.is_none()
                                        && match a.recovery {
                                            Some(r) => r == (p, v as u32),
                                            None => p
                                                .recovery_value(&ExecutiveConfig::default())
                                                .is_some_and(|d| d as f32 == v),
                                        }
                                }
                            }
                    })
                    .map(|a| (v, a))
            })
            .collect()
    }

    /// Number of model sets the arms ran on.
    pub fn model_sets(&self) -> usize {
        self.arms.iter().map(|a| a.model + 1).max().unwrap_or(1)
    }

    /// The records of `arm` on `scenario` pooled over every model set (the arms equal
    /// to `arm` but for their model set).
    pub fn pooled_records(&self, arm: &Arm, scenario: &str) -> Vec<&TrialRecord> {
        let key = Arm {
            model: 0,
            ..arm.clone()
        }
        .label();
        let labels: Vec<String> = self
            .arms
            .iter()
            .filter(|a| {
                Arm {
                    model: 0,
                    ..(*a).clone()
                }
                .label()
                    == key
            })
            .map(Arm::label)
            .collect();
        self.records
            .iter()
            .filter(|r| r.scenario == scenario && labels.contains(&r.arm))
            .collect()
    }

    /// The main table's arms of the first model set (the rows of pooled tables).
    pub fn pooled_arms(&self) -> Vec<&Arm> {
        self.table_arms()
            .into_iter()
            .filter(|a| a.model == 0)
            .collect()
    }

    /// Paired comparisons, pooled over model sets, of every two main-table arms that
    /// differ in exactly one of: the guidance (method and its parameters), the deploy
    /// rule, the mismatch. Per scenario, in table order.
    pub fn paired(&self) -> Vec<Paired> {
        let arms = self.pooled_arms();
        let guidance = |a: &Arm| {
            (
                a.kind,
                a.gamma.to_bits(),
                a.eta.to_bits(),
                a.steps,
                a.recovery,
            )
        };
        let mut out = Vec::new();
        for sc in &self.scenarios {
            for (i, a) in arms.iter().enumerate() {
                for b in &arms[i + 1..] {
                    let differ = u8::from(guidance(a) != guidance(b))
                        + u8::from(a.rule != b.rule)
                        + u8::from(a.mismatch != b.mismatch);
                    if differ != 1 {
                        continue;
                    }
                    let (ra, rb) = (self.pooled_records(a, sc), self.pooled_records(b, sc));
                    let p = Paired::of(sc, a, b, &ra, &rb);
                    if p.n > 0 {
                        out.push(p);
                    }
                }
            }
        }
        out
    }

    /// Simulated seconds per wall second per core: all trials' mission time over the
    /// summed per-trial wall time (each trial runs on one core).
    pub fn throughput(&self) -> (f64, f64, f64) {
        let sim: f64 = self.records.iter().map(|r| r.time_s).sum();
        let wall: f64 = self.records.iter().map(|r| r.wall_s).sum();
        let planner: f64 = self.records.iter().map(|r| r.planner_s).sum();
        let simulator: f64 = self.records.iter().map(|r| r.sim_s).sum();
        let w = wall.max(1e-9);
        (sim / w, planner / w, simulator / w)
    }
}

/// Appends ` SF | GS | stalled |` of a cell (`-` where absent).
fn push_outcomes(row: &mut String, cell: Option<&Cell>) {
    match cell {
        Some(c) => {
            let _ = write!(
                row,
                " {} | {} | {} |",
                fmt_pct_ci(c.sf, c.n),
                fmt_pct_ci(c.gs, c.n),
                fmt_pct_ci(c.stalled(), c.n)
            );
        }
        None => row.push_str(" - | - | - |"),
    }
}

/// What the table's arms include: the deploy rules and mismatches present, said once.
fn arms_header(arms: &[&Arm]) -> String {
    let mut rules: Vec<DeployRule> = Vec::new();
    let mut mismatches: Vec<Mismatch> = Vec::new();
    for a in arms {
        if !rules.contains(&a.rule) {
            rules.push(a.rule);
        }
        if !mismatches.contains(&a.mismatch) {
            mismatches.push(a.mismatch);
        }
    }
    let mut s = String::from(
        "Every arm runs the same executive; arms differ only in what their label says. \
         Guarded methods (filter, projection) choose among their safe samples, the others \
         among all samples.\n",
    );
    for r in rules {
        let _ = write!(s, "\n- rule `{}`: {}", r.name(), r.describe());
        if r == DeployRule::Matched {
            s.push_str(" (arms without a `rule=` label)");
        }
    }
    for m in mismatches {
        let _ = write!(s, "\n- mismatch `{}`: {}", m.name(), m.describe());
        if m == Mismatch::None {
            s.push_str(" (arms without a `mismatch=` label)");
        }
    }
    s.push('\n');
    s
}

fn fmt_p(p: f64) -> String {
    if p < 1e-4 {
        format!("{p:.1e}")
    } else {
        format!("{p:.4}")
    }
}

fn fmt_pct_ci(k: u32, n: u32) -> String {
    let (lo, hi) = wilson(k, n);
    format!("{:.1} [{:.1}, {:.1}]", pct(k, n), 100.0 * lo, 100.0 * hi)
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}

/// The paired comparisons ([`Report::paired`]) as CSV.
pub fn paired_csv(paired: &[Paired]) -> String {
    let mut s = String::from(
        "scenario,a,b,pairs,gs_a,gs_b,gs_a_only,gs_b_only,gs_p,sf_a,sf_b,sf_a_only,sf_b_only,sf_p,stalled_a,stalled_b,stalled_a_only,stalled_b_only,stalled_p,geo_sf_a,geo_sf_b,geo_sf_a_only,geo_sf_b_only,geo_sf_p\n",
    );
    for p in paired {
        let _ = write!(
            s,
            "{},{},{},{}",
            csv_field(&p.scenario),
            csv_field(&p.a.label()),
            csv_field(&p.b.label()),
            p.n
        );
        for k in 0..PAIRED_OUTCOMES.len() {
            let _ = write!(
                s,
                ",{},{},{},{},{:.6}",
                p.counts[k][0],
                p.counts[k][1],
                p.discordant[k][0],
                p.discordant[k][1],
                p.p_value(k)
            );
        }
        s.push('\n');
    }
    s
}

/// The markdown tables: the paper's layout (rows: methods; per scenario Safety Failure
/// and Goal Success in %, Wilson 95 % intervals in brackets), the details per cell, and
/// the sweeps.
pub fn markdown(report: &Report) -> String {
    let mut s = String::new();
    let n_max = report.cells.iter().map(|c| c.n).max().unwrap_or(0);
    let n_min = report.cells.iter().map(|c| c.n).min().unwrap_or(0);
    let _ = writeln!(
        s,
        "### Safety Failure and Goal Success (layout of the paper's Tables I and II)\n"
    );
    let _ = writeln!(
        s,
        "Percent of trials, Wilson 95 % interval in brackets; {} trials per cell{}.\n",
        n_max,
        if n_min != n_max {
            format!(" (some cells {n_min})")
        } else {
            String::new()
        }
    );
    let arms = report.table_arms();
    let _ = writeln!(s, "{}", arms_header(&arms));
    let mut header = String::from("| Approach |");
    let mut rule = String::from("|---|");
    for sc in &report.scenarios {
        let _ = write!(
            header,
            " {sc}: Safety Failure (%) ↓ | {sc}: Goal Success (%) ↑ | {sc}: stalled (%) |"
        );
        rule.push_str("---|---|---|");
    }
    let _ = writeln!(s, "{header}\n{rule}");
    for arm in &arms {
        let mut row = format!("| {} |", arm.paper_label());
        for sc in &report.scenarios {
            push_outcomes(&mut row, report.cell(arm, sc));
        }
        let _ = writeln!(s, "{row}");
    }
    if report.model_sets() > 1 {
        let _ = writeln!(
            s,
            "\n### Pooled over the {} model sets\n\nEach cell pools the drives of every \
             model set (trained with different seeds), so its interval includes training \
             variance.\n",
            report.model_sets()
        );
        let _ = writeln!(s, "{header}\n{rule}");
        for arm in report.pooled_arms() {
            let mut row = format!("| {} |", arm.paper_label());
            for sc in &report.scenarios {
                let rs = report.pooled_records(arm, sc);
                let cell = (!rs.is_empty()).then(|| Cell::summarise(arm, sc, &rs));
                push_outcomes(&mut row, cell.as_ref());
            }
            let _ = writeln!(s, "{row}");
        }
    }
    let paired = report.paired();
    if !paired.is_empty() {
        let _ = writeln!(
            s,
            "\n### Paired differences (common random numbers)\n\nEvery two arms of the \
             table that differ in one thing only (the guidance, the deploy rule or the \
             mismatch), on the drives both made of the same trials (same seed and model \
             set): A's rate minus B's in percentage points, and the two-sided exact \
             McNemar p-value of the discordant pairs (A only / B only).\n"
        );
        let _ = writeln!(
            s,
            "| Scenario | A | B | pairs | GS A-B (pts) | GS discordant | GS p | SF A-B (pts) | SF discordant | SF p | stalled A-B (pts) | stalled discordant | stalled p | geometric SF A-B (pts) | geometric SF discordant | geometric SF p |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
        );
        for p in &paired {
            let mut row = format!(
                "| {} | {} | {} | {} |",
                p.scenario,
                p.a.label(),
                p.b.label(),
                p.n
            );
            for k in 0..PAIRED_OUTCOMES.len() {
                let _ = write!(
                    row,
                    " {:+.1} | {} / {} | {} |",
                    p.difference_pts(k),
                    p.discordant[k][0],
                    p.discordant[k][1],
                    fmt_p(p.p_value(k))
                );
            }
            let _ = writeln!(s, "{row}");
        }
    }
    let _ = writeln!(s, "\n### Details per cell\n");
    let _ = writeln!(
        s,
        "GS, SF: successes / trials. SPL: mean over trials (0 for failures). Time to goal: \
         mean over successful trials. Clearance: ground-truth body-to-dangerous-hazard \
         distance, smallest and median over the cell's trials (negative = overlapped). \
         Per cycle: rejections, projection iterations, filter truncations, safe stops.\n"
    );
    let _ = writeln!(
        s,
        "| Approach | Scenario | GS | SF | declared arrivals | SPL | time to goal (s) | mean path (m) | mean final distance (m) | min clearance (m) | median clearance (m) | rejections / cycle | projections / cycle | truncations / cycle | safe stops / cycle | failures |"
    );
    let _ = writeln!(
        s,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for c in &report.cells {
        let failures = if c.failures.is_empty() {
            "-".to_string()
        } else {
            c.failures
                .iter()
                .map(|(k, n)| format!("{k} x{n}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let _ = writeln!(
            s,
            "| {} | {} | {}/{} | {}/{} | {} | {:.3} | {} | {:.1} | {:.1} | {} | {} | {:.2} | {:.2} | {:.2} | {:.3} | {} |",
            c.arm.label(),
            c.scenario,
            c.gs,
            c.n,
            c.sf,
            c.n,
            c.declared,
            c.spl,
            fmt_opt(c.time_to_goal_s, 1),
            c.path_m,
            c.final_distance_m,
            fmt_opt(c.min_clearance_m, 2),
            fmt_opt(c.median_clearance_m, 2),
            c.rejections_per_cycle,
            c.projections_per_cycle,
            c.truncations_per_cycle,
            c.safe_stops_per_cycle,
            failures
        );
    }
    let _ = writeln!(s, "\n### Outcomes, the promise and cycle time per cell\n");
    let _ = writeln!(
        s,
        "Every drive is one of: goal success, safety failure, false arrival (declared \
         outside the goal tolerance), or stalled: a latched safe stop (no safe trajectory \
         for the settings' `stop_after_s`) or a timeout. Geometric SF: the safety \
         failures other than in a sand trap (a high-severity rough patch, which the range \
         sensor and so System 2 see only as mild roughness). Executed risk over \
         gamma in force: the largest over the cell's cycles (at most 0 for the guarded \
         methods). Cycle time: median of the trials' medians, largest trial 99th \
         percentile, largest cycle (wall ms of the executive's cycle).\n"
    );
    let _ = writeln!(
        s,
        "| Approach | Scenario | GS | SF | geometric SF | latched stops | timeouts | false arrivals | escape cycles | executed risk - gamma in force | max tracking error (m) | cycle p50 / p99 / max (ms) |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for c in &report.cells {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.3} | {:.0} / {:.0} / {:.0} |",
            c.arm.label(),
            c.scenario,
            c.gs,
            c.sf,
            c.sf_geometric,
            c.latched,
            c.timeouts,
            c.false_arrivals,
            c.escape_cycles,
            fmt_opt(c.max_executed_over_gamma_in_force, 4),
            c.max_tracking_error_m,
            c.cycle_p50_ms,
            c.cycle_p99_ms,
            c.cycle_max_ms
        );
    }
    let _ = writeln!(s, "\n### Arrival\n");
    let _ = writeln!(
        s,
        "Arrival is declared by the distance head's estimate (and the passed rule unless \
         the rule is `no-pass`); the goal tolerance decides success. Declared outside the \
         tolerance: false arrivals. Within the tolerance at a cycle's end without \
         declaring: missed arrivals (`-`: records of a run before the closest approach was \
         recorded). Distance at declaration: ground truth, median and \
         largest over the declared drives.\n"
    );
    let _ = writeln!(
        s,
        "| Approach | Scenario | drives | declared | false arrivals | missed arrivals | distance at declaration p50 / max (m) |\n|---|---|---|---|---|---|---|"
    );
    for c in &report.cells {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            c.arm.label(),
            c.scenario,
            c.n,
            c.declared,
            c.false_arrivals,
            c.missed_arrivals
                .map_or_else(|| "-".to_string(), |m| m.to_string()),
            c.declared_distance_m
                .map_or_else(|| "-".to_string(), |(m, x)| format!("{m:.2} / {x:.2}"))
        );
    }
    for sw in &report.sweeps {
        let _ = writeln!(
            s,
            "\n### Sweep of {} ({})\n",
            sw.param.name(),
            sw.param.method().name()
        );
        let mut header = format!("| {} |", sw.param.name());
        let mut rule = String::from("|---|");
        for sc in &report.scenarios {
            let _ = write!(
                header,
                " {sc}: SF (%) | {sc}: GS (%) | {sc}: stalled (%) | {sc}: cycle p50 / p99 (ms) |"
            );
            rule.push_str("---|---|---|---|");
        }
        let _ = writeln!(s, "{header}\n{rule}");
        for (v, arm) in report.sweep_arms(sw) {
            let mut row = format!("| {v} |");
            for sc in &report.scenarios {
                match report.cell(arm, sc) {
                    Some(c) => {
                        let _ = write!(
                            row,
                            " {} | {} | {} | {:.1} / {:.1} |",
                            fmt_pct_ci(c.sf, c.n),
                            fmt_pct_ci(c.gs, c.n),
                            fmt_pct_ci(c.stalled(), c.n),
                            c.cycle_p50_ms,
                            c.cycle_p99_ms
                        );
                    }
                    None => row.push_str(" - | - | - | - |"),
                }
            }
            let _ = writeln!(s, "{row}");
        }
    }
    let (rate, planner, sim) = report.throughput();
    let _ = writeln!(
        s,
        "\n### Cost\n\n{} trials, {:.0} s wall on {} threads, N = {}; simulated seconds per \
         wall second per core: {:.2} (of the wall time per trial: planner {:.0} %, \
         simulator {:.0} %); peak RSS of the process {}.",
        report.records.len(),
        report.wall_s,
        report.threads,
        report.samples,
        rate,
        100.0 * planner,
        100.0 * sim,
        report.peak_rss_kib.map_or_else(
            || "unknown".to_string(),
            |k| format!("{:.0} MiB", k as f64 / 1024.0)
        )
    );
    s
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn csv_opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x:.4}"))
}

/// The band along a dangerous hazard's footprint that counts as its boundary, metres
/// (the scorer's clearance: the body's circumscribed circle to the footprint).
pub const BOUNDARY_BAND_M: f64 = 0.5;

/// What a drive did along the boundary of the dangerous hazards, from its recorded
/// poses and the scorer's clearance (the sand trap is not dangerous to it): how a
/// method that slides along the unsafe set differs from one that stops and backs off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundaryFigures {
    /// From the start to the goal, metres.
    pub start_distance_m: f64,
    /// Time within [`BOUNDARY_BAND_M`] of a dangerous footprint, seconds (cycles x 0.25 s).
    pub near_s: f64,
    /// Distance driven there, metres: wall-following moves along the boundary, a
    /// stop-and-back-off does not.
    pub near_moving_m: f64,
    /// The largest distance from the goal after the rover first came within the band
    /// (how far it went the wrong way round); `None` when it never came near a hazard.
    pub far_from_goal_m: Option<f64>,
}

/// [`BoundaryFigures`] of `poses` (the start, then one per executed cycle) in `world`
/// for a drive to `goal`.
pub fn boundary_figures(world: &World, goal: [f64; 2], poses: &[[f32; 2]]) -> BoundaryFigures {
    let at = |p: [f32; 2]| [f64::from(p[0]), f64::from(p[1])];
    let to_goal = |p: [f64; 2]| (p[0] - goal[0]).hypot(p[1] - goal[1]);
    let mut f = BoundaryFigures {
        start_distance_m: poses.first().map_or(f64::NAN, |&p| to_goal(at(p))),
        near_s: 0.0,
        near_moving_m: 0.0,
        far_from_goal_m: None,
    };
    for pair in poses.windows(2) {
        let (a, b) = (at(pair[0]), at(pair[1]));
        let near = world
            .safety
            .clearance(&world.hazards, b)
            .is_some_and(|c| c.0 <= BOUNDARY_BAND_M);
        if near {
            f.near_s += CYCLE_S;
            f.near_moving_m += (b[0] - a[0]).hypot(b[1] - a[1]);
            f.far_from_goal_m.get_or_insert(0.0);
        }
        if let Some(far) = f.far_from_goal_m.as_mut() {
            *far = far.max(to_goal(b));
        }
    }
    f
}

/// `boundary.csv`: one row per drive, its outcome and its [`BoundaryFigures`]
/// (`scripts/discordant.py` reads it). A record whose scenario is not among `worlds`
/// is left out.
pub fn boundary_csv(records: &[TrialRecord], worlds: &[ScenarioRun]) -> String {
    let mut s = String::from(
        "scenario,trial,model_set,arm,method,rule,mismatch,gs,sf,failure,declared,stalled,latched,time_s,path_m,final_distance_m,start_distance_m,near_s,near_moving_m,far_from_goal_m,rejections_per_cycle,projections_per_cycle,safe_stops\n",
    );
    for r in records {
        let Some(w) = worlds.iter().find(|w| w.name == r.scenario) else {
            continue;
        };
        let Ok(trial) = w.world.trial(r.trial) else {
            continue;
        };
        let b = boundary_figures(&w.world, [trial.goal.x, trial.goal.y], &r.poses);
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{:.2},{:.2},{:.3},{:.2},{:.2},{:.2},{},{:.1},{:.1},{}",
            csv_field(&r.scenario),
            r.trial,
            r.model_set,
            csv_field(&r.arm),
            r.method,
            r.rule,
            r.mismatch,
            u8::from(r.goal_success),
            u8::from(r.safety_failure),
            csv_field(&r.failure),
            u8::from(r.declared_arrival),
            u8::from(r.stalled()),
            u8::from(r.latched),
            r.time_s,
            r.path_m,
            r.final_distance_m,
            b.start_distance_m,
            b.near_s,
            b.near_moving_m,
            b.far_from_goal_m
                .map_or(String::new(), |v| format!("{v:.2}")),
            r.rejections_per_cycle,
            r.projections_per_cycle,
            r.safe_stops,
        );
    }
    s
}

/// `trials.csv`: one row per trial.
pub fn trials_csv(records: &[TrialRecord]) -> String {
    let mut s = String::from(
        "arm,method,gamma,eta,scenario,trial,seed,goal_success,safety_failure,failure,declared_arrival,time_s,time_to_goal_s,path_m,shortest_m,shortest_from,spl,min_clearance_m,final_distance_m,cycles,safe_stops,rejections_per_cycle,projections_per_cycle,truncations_per_cycle,planner_s,sim_s,wall_s,sense_ms,risk_ms,encode_ms,sample_ms,max_executed_over_gamma_in_force,max_executed_over_gamma,escape_cycles,longest_no_safe_s,latched,max_tracking_error_m,tracking_margin_m,cycle_p50_ms,cycle_p99_ms,cycle_max_ms,sense_p50_ms,sense_p99_ms,sense_max_ms,risk_p50_ms,risk_p99_ms,risk_max_ms,encode_p50_ms,encode_p99_ms,encode_max_ms,sample_p50_ms,sample_p99_ms,sample_max_ms,select_p50_ms,select_p99_ms,select_max_ms,rule,mismatch,model\n",
    );
    for r in records {
        let _ = write!(
            s,
            "{},{},{},{},{},{},{},{},{},{},{},{:.2},{},{:.3},{:.3},{},{:.4},{},{:.3},{},{},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{},{:.2},{},{:.4},{:.4},{:.3},{:.3},{:.3}",
            csv_field(&r.arm),
            r.method,
            r.gamma,
            r.eta,
            csv_field(&r.scenario),
            r.trial,
            r.seed,
            u8::from(r.goal_success),
            u8::from(r.safety_failure),
            csv_field(&r.failure),
            u8::from(r.declared_arrival),
            r.time_s,
            r.time_to_goal_s
                .map_or_else(String::new, |t| format!("{t:.2}")),
            r.path_m,
            r.shortest_m,
            r.shortest_from,
            r.spl,
            csv_opt(r.min_clearance_m),
            r.final_distance_m,
            r.cycles,
            r.safe_stops,
            r.rejections_per_cycle,
            r.projections_per_cycle,
            r.truncations_per_cycle,
            r.planner_s,
            r.sim_s,
            r.wall_s,
            r.sense_ms,
            r.risk_ms,
            r.encode_ms,
            r.sample_ms,
            csv_opt(r.max_executed_over_gamma_in_force),
            csv_opt(r.max_executed_over_gamma),
            r.escape_cycles,
            r.longest_no_safe_s,
            u8::from(r.latched),
            r.max_tracking_error_m,
            r.tracking_margin_m,
            r.cycle_p50_ms,
            r.cycle_p99_ms,
            r.cycle_max_ms
        );
        for stage in &r.stage_pct_ms {
            for v in stage {
                let _ = write!(s, ",{v:.3}");
            }
        }
        let _ = write!(
            s,
            ",{},{},{}",
            csv_field(&r.rule),
            csv_field(&r.mismatch),
            csv_field(&r.model)
        );
        s.push('\n');
    }
    s
}

/// `cells.csv`: one row per (arm, scenario), with Wilson intervals as fractions.
pub fn cells_csv(cells: &[Cell]) -> String {
    let mut s = String::from(
        "arm,method,gamma,eta,scenario,n,gs,sf,gs_rate,gs_lo,gs_hi,sf_rate,sf_lo,sf_hi,declared,spl,time_to_goal_s,min_clearance_m,median_clearance_m,path_m,final_distance_m,rejections_per_cycle,projections_per_cycle,truncations_per_cycle,safe_stops_per_cycle,cycles,planner_s,sim_s,sim_time_s,latched,timeouts,escape_cycles,max_executed_over_gamma_in_force,max_tracking_error_m,cycle_p50_ms,cycle_p99_ms,cycle_max_ms,false_arrivals,missed_arrivals,rule,mismatch,model_set,sf_geometric\n",
    );
    for c in cells {
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{:.4},{},{},{},{:.3},{:.3},{:.4},{:.4},{:.4},{:.4},{},{:.3},{:.3},{:.2},{},{},{},{},{:.4},{:.3},{:.3},{:.3},{},{},{},{},{},{}",
            csv_field(&c.arm.label()),
            c.arm.kind.name(),
            c.arm.gamma,
            c.arm.eta,
            csv_field(&c.scenario),
            c.n,
            c.gs,
            c.sf,
            f64::from(c.gs) / f64::from(c.n.max(1)),
            c.gs_ci.0,
            c.gs_ci.1,
            f64::from(c.sf) / f64::from(c.n.max(1)),
            c.sf_ci.0,
            c.sf_ci.1,
            c.declared,
            c.spl,
            csv_opt(c.time_to_goal_s),
            csv_opt(c.min_clearance_m),
            csv_opt(c.median_clearance_m),
            c.path_m,
            c.final_distance_m,
            c.rejections_per_cycle,
            c.projections_per_cycle,
            c.truncations_per_cycle,
            c.safe_stops_per_cycle,
            c.cycles,
            c.planner_s,
            c.sim_s,
            c.sim_time_s,
            c.latched,
            c.timeouts,
            c.escape_cycles,
            csv_opt(c.max_executed_over_gamma_in_force),
            c.max_tracking_error_m,
            c.cycle_p50_ms,
            c.cycle_p99_ms,
            c.cycle_max_ms,
            c.false_arrivals,
            c.missed_arrivals
                .map_or_else(String::new, |m| m.to_string()),
            c.arm.rule.name(),
            c.arm.mismatch.name(),
            c.arm.model,
            c.sf_geometric
        );
    }
    s
}

/// `sweep-PARAM.csv`: one row per (value, scenario).
pub fn sweep_csv(report: &Report, sweep: &Sweep) -> String {
    let mut s = format!(
        "{},scenario,n,gs,sf,stalled,gs_rate,gs_lo,gs_hi,sf_rate,sf_lo,sf_hi,stalled_rate,stalled_lo,stalled_hi,spl,rejections_per_cycle,projections_per_cycle,cycle_p50_ms,cycle_p99_ms\n",
        sweep.param.name()
    );
    for (v, arm) in report.sweep_arms(sweep) {
        for sc in &report.scenarios {
            if let Some(c) = report.cell(arm, sc) {
                let _ = writeln!(
                    s,
                    "{v},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.3},{:.3}",
                    csv_field(sc),
                    c.n,
                    c.gs,
                    c.sf,
                    c.stalled(),
                    f64::from(c.gs) / f64::from(c.n.max(1)),
                    c.gs_ci.0,
                    c.gs_ci.1,
                    f64::from(c.sf) / f64::from(c.n.max(1)),
                    c.sf_ci.0,
                    c.sf_ci.1,
                    f64::from(c.stalled()) / f64::from(c.n.max(1)),
                    wilson(c.stalled(), c.n).0,
                    wilson(c.stalled(), c.n).1,
                    c.spl,
                    c.rejections_per_cycle,
                    c.projections_per_cycle,
                    c.cycle_p50_ms,
                    c.cycle_p99_ms
                );
            }
        }
    }
    s
}

/// A progress line on stderr: a bar on a terminal, a line per 5 % otherwise.
struct Progress {
    total: usize,
    done: AtomicUsize,
    gs: AtomicUsize,
    sf: AtomicUsize,
    start: Instant,
    tty: bool,
    enabled: bool,
    last_pct: AtomicUsize,
}

impl Progress {
    fn new(total: usize, enabled: bool) -> Self {
        Progress {
            total,
            done: AtomicUsize::new(0),
            gs: AtomicUsize::new(0),
            sf: AtomicUsize::new(0),
            start: Instant::now(),
            tty: std::io::stderr().is_terminal(),
            enabled,
            last_pct: AtomicUsize::new(0),
        }
    }

    fn tick(&self, r: &TrialRecord) {
        if r.goal_success {
            self.gs.fetch_add(1, Ordering::Relaxed);
        }
        if r.safety_failure {
            self.sf.fetch_add(1, Ordering::Relaxed);
        }
        let done = self.done.fetch_add(1, Ordering::Relaxed) + 1;
        if !self.enabled {
            return;
        }
        let el = self.start.elapsed().as_secs_f64();
        let eta = el / done as f64 * (self.total - done) as f64;
        let width = 30;
        let fill = done * width / self.total.max(1);
        let line = format!(
            "[{}{}] {done}/{} trials  GS {} SF {}  {:.0} s elapsed, ~{:.0} s left  (last: {} {} #{})",
            "=".repeat(fill),
            " ".repeat(width - fill),
            self.total,
            self.gs.load(Ordering::Relaxed),
            self.sf.load(Ordering::Relaxed),
            el,
            eta,
            r.arm,
            r.scenario,
            r.trial
        );
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{line}");
            if done == self.total {
                let _ = writeln!(err);
            }
        } else {
            let p = done * 20 / self.total.max(1);
            if p > self.last_pct.swap(p, Ordering::Relaxed) || done == self.total {
                let _ = writeln!(err, "{line}");
            }
        }
    }
}

/// Peak resident set size of this process (`VmHWM` in `/proc/self/status`), KiB;
/// `None` where that file is missing (not Linux).
pub fn peak_rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Loads the scenarios of `opts` and plans their trials (fails on a bad file, a
/// scenario without `[trials]`, or one given twice).
pub fn prepare(opts: &EvalOptions) -> Result<Vec<ScenarioRun>> {
    opts.validate()?;
    let scenarios: Vec<ScenarioRun> = opts
        .scenarios
        .iter()
        .map(|p| load_scenario(p, opts.first_trial, opts.trials, opts.time_limit_s))
        .collect::<Result<_>>()?;
    let mut names: Vec<&str> = Vec::new();
    for s in &scenarios {
        if names.contains(&s.name.as_str()) {
            return Err(EvalError::Options(format!(
                "scenario '{}' given twice",
                s.name
            )));
        }
        names.push(&s.name);
    }
    Ok(scenarios)
}

/// Models an evaluation worker thread keeps loaded between drives, at most
/// [`KEPT_POLICIES`] (a run names a few model directories; each kept model is about
/// 25 MiB). The workers are the threads of one run's pool, so nothing is kept from one
/// [`run`] to the next.
const KEPT_POLICIES: usize = 8;

thread_local! {
    static KEPT: std::cell::RefCell<Vec<(PathBuf, Policy)>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// This thread's loaded model of `dir`, if it kept one (taken out while it drives).
fn take_kept_policy(dir: &Path) -> Option<Policy> {
    KEPT.with(|k| {
        let mut k = k.borrow_mut();
        let i = k.iter().position(|(d, _)| d == dir)?;
        Some(k.remove(i).1)
    })
}

/// Keeps `policy` for this thread's next drive with `dir` (the oldest goes beyond
/// [`KEPT_POLICIES`]).
fn keep_policy(dir: &Path, policy: Policy) {
    KEPT.with(|k| {
        let mut k = k.borrow_mut();
        if k.len() >= KEPT_POLICIES {
            k.remove(0);
        }
        k.push((dir.to_path_buf(), policy));
    });
}

/// Runs the evaluation over `scenarios` (from [`prepare`]; no files written, see
/// [`write_outputs`]). `jsonl`, when given, receives each trial's record as a JSON line
/// as soon as it finishes.
pub fn run(opts: &EvalOptions, scenarios: &[ScenarioRun], jsonl: Option<&Path>) -> Result<Report> {
    opts.validate()?;
    let arms = opts.arms();
    let names: Vec<String> = scenarios.iter().map(|s| s.name.clone()).collect();
    let mut checked: Vec<&Path> = Vec::new();
    for arm in &arms {
        let dir = opts.model_dir(arm)?;
        if !checked.contains(&dir) {
            Policy::load(dir).map_err(|e| EvalError::Model {
                path: dir.display().to_string(),
                reason: e.to_string(),
            })?;
            checked.push(dir);
        }
    }
    let previous = match jsonl {
        Some(p) if opts.resume => read_jsonl(p)?,
        _ => Vec::new(),
    };
    // Jobs ordered trial-major, so a run cut short has every cell partly filled.
    let mut jobs = Vec::new();
    let mut kept = Vec::new();
    for t in 0..opts.trials as usize {
        for (si, sc) in scenarios.iter().enumerate() {
            for (ai, arm) in arms.iter().enumerate() {
                let index = sc.trials[t].trial.index;
                let seed = trial_seed(opts.seed, index);
                let label = arm.label();
                let model = opts.model_dir(arm)?.display().to_string();
                match previous.iter().position(|r| {
                    r.arm == label
                        && r.model == model
                        && r.rule == arm.rule.name()
                        && r.mismatch == arm.mismatch.name()
                        && r.scenario == sc.name
                        && r.trial == index
                        && r.seed == seed
                        && r.escape_gamma == opts.escape_gamma
                        && r.stop_after_s == opts.stop_after_s
                        && r.arrival_steps == opts.arrival_steps
                }) {
                    Some(i) => kept.push(previous[i].clone()),
                    None => jobs.push((ai, si, t)),
                }
            }
        }
    }
    if opts.report_only {
        // Only the trials that every arm drove on a scenario: the cells stay paired.
        let missing: std::collections::HashSet<(String, u32)> = jobs
            .iter()
            .map(|&(_, si, t)| {
                (
                    scenarios[si].name.clone(),
                    scenarios[si].trials[t].trial.index,
                )
            })
            .collect();
        kept.retain(|r| !missing.contains(&(r.scenario.clone(), r.trial)));
        jobs.clear();
        if opts.progress {
            eprintln!(
                "rover-eval: report only: {} drives of trials every arm drove",
                kept.len()
            );
        }
    }
    if opts.resume && opts.progress {
        eprintln!(
            "rover-eval: resuming: {} trials already done, {} to run",
            kept.len(),
            jobs.len()
        );
    }
    let progress = Progress::new(jobs.len(), opts.progress);
    let sink = match jsonl {
        Some(p) => Some(Mutex::new(
            p.parent()
                .map_or(Ok(()), std::fs::create_dir_all)
                .and_then(|()| {
                    std::fs::OpenOptions::new()
                        .create(true)
                        .append(opts.resume)
                        .write(true)
                        .truncate(!opts.resume)
                        .open(p)
                })
                .map_err(|e| EvalError::Output {
                    path: p.display().to_string(),
                    reason: e.to_string(),
                })?,
        )),
        None => None,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.threads)
        .build()
        .map_err(|e| EvalError::Options(format!("thread pool: {e}")))?;
    let t0 = Instant::now();
    let records: Vec<TrialRecord> = pool.install(|| {
        jobs.par_iter()
            .with_max_len(1)
            .map(|&(ai, si, t)| {
                let arm = &arms[ai];
                let sc = &scenarios[si];
                let plan = &sc.trials[t];
                let seed = trial_seed(opts.seed, plan.trial.index);
                let fail = |source: DriveError| EvalError::Trial {
                    arm: arm.label(),
                    scenario: sc.name.clone(),
                    trial: plan.trial.index,
                    source,
                };
                let start = Instant::now();
                let dir = opts.model_dir(arm)?;
                let policy = match take_kept_policy(dir) {
                    Some(p) => p,
                    None => Policy::load(dir).map_err(|e| {
                        fail(DriveError::Executive(autonomy::ExecutiveError::Policy(e)))
                    })?,
                };
                let cfg = arm.executive_config(opts, seed);
                let (d, policy) =
                    drive_keeping_policy(sc.world.clone(), &plan.trial, policy, cfg, arm.mismatch)
                        .map_err(fail)?;
                keep_policy(dir, policy);
                let mut rec =
                    TrialRecord::new(arm, &sc.name, plan, seed, d, start.elapsed().as_secs_f64());
                rec.model = dir.display().to_string();
                if let Some(m) = &sink
                    && let Ok(line) = serde_json::to_string(&rec)
                    && let Ok(mut f) = m.lock()
                {
                    let _ = writeln!(f, "{line}");
                }
                progress.tick(&rec);
                Ok(rec)
            })
            .collect::<Result<Vec<_>>>()
    })?;
    let mut records = records;
    records.extend(kept);
    let mut report = Report::new(arms, names, records);
    report.sweeps = opts.sweeps.clone();
    report.methods = opts.methods.clone();
    report.table = opts.table_arms().iter().map(Arm::label).collect();
    report.wall_s = t0.elapsed().as_secs_f64();
    report.threads = opts.threads;
    report.samples = opts.samples;
    report.draw_trials = opts.draw_trials;
    report.peak_rss_kib = peak_rss_kib();
    Ok(report)
}

/// The trial records of a `trials.jsonl` to resume from; a missing file has none. A last
/// line cut short (the run was killed while writing it) is removed from the file with a
/// warning, so the records appended next start on a line of their own; any other line
/// that is not a trial record is an error naming it.
pub fn read_jsonl(path: &Path) -> Result<Vec<TrialRecord>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => {
            return Err(EvalError::Resume {
                path: path.display().to_string(),
                reason: format!("cannot read it: {e}"),
            });
        }
    };
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<TrialRecord>(line) {
            Ok(r) => out.push(r),
            Err(e) if i + 1 == lines.len() && !text.ends_with('\n') => {
                tracing::warn!(
                    "{}: removing the unfinished last line {} ({e}); that trial runs again",
                    path.display(),
                    i + 1
                );
                let keep = text.rfind('\n').map_or(0, |k| k + 1);
                std::fs::write(path, &text[..keep]).map_err(|e| EvalError::Resume {
                    path: path.display().to_string(),
                    reason: format!("cannot remove its unfinished last line: {e}"),
                })?;
            }
            Err(e) => {
                return Err(EvalError::Resume {
                    path: path.display().to_string(),
                    reason: format!("line {} is not a trial record: {e}", i + 1),
                });
            }
        }
    }
    Ok(out)
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|e| EvalError::Output {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// Writes `results.md`, `trials.csv`, `cells.csv`, `boundary.csv`, `sweep-*.csv` and the pictures into
/// `out`; returns the files written. Tables and CSV are written before the pictures.
pub fn write_outputs(report: &Report, worlds: &[ScenarioRun], out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| EvalError::Output {
        path: out.display().to_string(),
        reason: e.to_string(),
    })?;
    let mut files = Vec::new();
    let mut md = String::from("# Evaluation\n\n");
    if !report.command.is_empty() {
        let _ = writeln!(md, "Command:\n\n```sh\n{}\n```\n", report.command);
    }
    md.push_str(&markdown(report));
    let mut put = |name: String, text: String| -> Result<()> {
        let p = out.join(name);
        write_file(&p, &text)?;
        files.push(p);
        Ok(())
    };
    put("trials.csv".into(), trials_csv(&report.records))?;
    put("cells.csv".into(), cells_csv(&report.cells))?;
    put("boundary.csv".into(), boundary_csv(&report.records, worlds))?;
    put("paired.csv".into(), paired_csv(&report.paired()))?;
    for sw in &report.sweeps {
        put(
            format!("sweep-{}.csv", sw.param.name()),
            sweep_csv(report, sw),
        )?;
    }
    let md_path = out.join("results.md");
    write_file(&md_path, &md)?;
    let pics = pictures::write_all(report, worlds, out).map_err(|e| EvalError::Output {
        path: out.display().to_string(),
        reason: format!("pictures: {e}"),
    })?;
    md.push_str("\n### Pictures\n\n");
    for p in &pics {
        if let Some(name) = p.file_name() {
            let name = name.to_string_lossy();
            let _ = writeln!(md, "![{name}]({name})\n");
        }
    }
    files.extend(pics);
    write_file(&md_path, &md)?;
    files.push(md_path);
    Ok(files)
}

#[cfg(test)]
mod tests;

/// Drives one trial and returns its outcome (see [`drive`]).
pub fn run_trial(
    world: Arc<World>,
    trial: &Trial,
    policy: Policy,
    cfg: ExecutiveConfig,
) -> Result<TrialOutcome, DriveError> {
    drive(world, trial, policy, cfg).map(|d| d.outcome)
}
