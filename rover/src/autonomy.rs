//! The rover's autonomy inside the rover process: the simulated vehicle (world, body,
//! camera, range sensor) and the [`Executive`] run on the accepted command state, one
//! control cycle at a time, and turn each cycle into telemetry, bulk data and events.
//!
//! What the autonomy decides by itself (a subgoal reached, a safe stop) is returned as
//! [`AutonomyChange`]s for the caller to journal, so a restarted rover resumes where it
//! was. Arrival is the policy's own decision (its temporal-distance head); the
//! simulator's ground truth only raises `sim_safety_failure` events (rehearsal only).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use shared::protocol::{
    CameraFrame, ComputeTimes, Event, EventKind, GoalImage, GoalProgress, GuidanceStats, Pose,
    RiskMapImage, RiskSummary, RoverMode, Telemetry,
};

use crate::commanding::CommandState;
use crate::executive::{CYCLE_S, CycleReport, Executive, ExecutiveConfig};
use crate::frame::Pose2;
use crate::journal::AutonomyChange;
use crate::policy::Policy;
use crate::risk::RoverCapability;
use crate::sensors::camera::Image;
use crate::world::sim::{Sim, World};

/// Escape warnings are at least this many cycles apart (a minute at 4 Hz).
pub const ESCAPE_WARNING_CYCLES: u32 = 240;

/// Settings of the autonomy in the rover process.
#[derive(Debug, Clone)]
pub struct AutonomyConfig {
    /// Scenario with the world the simulated rover drives in.
    pub scenario: PathBuf,
    /// Model directory (`encoder.onnx`, `noise_pred.onnx`, `dist.onnx`, `model.json`).
    pub model: PathBuf,
    /// Start pose; `None`: the scenario's `[rover] start`.
    pub start: Option<[f64; 3]>,
    /// Most sampled trajectories per telemetry message (the N samples are thinned evenly).
    pub downlinked_samples: usize,
    /// Consecutive cycles without a safe trajectory before the rover safe-stops itself
    /// (until then it stands still and keeps planning).
    pub safe_stop_cycles: u32,
    pub seed: u64,
    /// File where the simulated world keeps the rover's pose across rover restarts
    /// (the vehicle does not jump back to its start when its software restarts).
    pub world_state: Option<PathBuf>,
}

impl AutonomyConfig {
    pub fn new(scenario: PathBuf, model: PathBuf) -> Self {
        Self {
            scenario,
            model,
            start: None,
            downlinked_samples: 8,
            safe_stop_cycles: 40,
            seed: 1,
            world_state: None,
        }
    }
}

/// What one cycle produced.
#[derive(Debug, Default)]
pub struct CycleOutput {
    pub events: Vec<Event>,
    pub changes: Vec<AutonomyChange>,
    /// The cycle planned (mode driving, a goal or exploration).
    pub planned: bool,
}

/// The simulated rover and its executive.
pub struct Autonomy {
    cfg: AutonomyConfig,
    world: Arc<World>,
    sim: Sim,
    exec: Executive,
    /// The current goal: its PNG as commanded and the decoded image.
    goal: Option<(Vec<u8>, Image)>,
    no_safe: u32,
    /// Cycles since the last escape warning (`None`: never warned), and escape cycles
    /// since then.
    escape_warned: Option<u32>,
    escapes: u32,
    failed: bool,
    last: Option<CycleReport>,
    last_settings: Option<shared::protocol::RiskSettings>,
    cycle: u64,
}

/// Errors of the autonomy's setup.
#[derive(Debug, thiserror::Error)]
pub enum AutonomyError {
    #[error("scenario {path}: {reason}")]
    Scenario { path: String, reason: String },
    #[error("{0}")]
    Executive(#[from] crate::executive::ExecutiveError),
    #[error("System 1 model {path}: {reason}")]
    Model { path: String, reason: String },
}

impl Autonomy {
    /// Loads the world and the model and places the rover at its start.
    pub fn new(cfg: AutonomyConfig) -> Result<Self, AutonomyError> {
        let scen = |reason: String| AutonomyError::Scenario {
            path: cfg.scenario.display().to_string(),
            reason,
        };
        let loaded =
            shared::scenario::Scenario::load(&cfg.scenario).map_err(|e| scen(e.to_string()))?;
        let world =
            Arc::new(World::from_scenario(&loaded.scenario).map_err(|e| scen(format!("{e:#}")))?);
        let kept = cfg.world_state.as_deref().and_then(read_pose);
        let start = match (kept, cfg.start) {
            (Some(p), _) => {
                tracing::info!(
                    "the simulated rover stands where it was before the restart: ({:.2}, {:.2}, {:.2})",
                    p.x,
                    p.y,
                    p.yaw
                );
                p
            }
            (None, Some(s)) => Pose2::new(s[0], s[1], s[2]),
            (None, None) => world.start,
        };
        let mut sim = Sim::new(world.clone(), start).map_err(|e| scen(format!("{e:#}")))?;
        // The survey flags of the scenario's goals stand in the world (the goal images
        // show them), so the camera sees them too.
        let mut flags = Vec::new();
        for op in &loaded.scenario.operations {
            let goals: Vec<&shared::scenario::operations::GoalSpec> = match op.action() {
                Ok(shared::scenario::operations::OpsAction::Goal(g)) => vec![g],
                Ok(shared::scenario::operations::OpsAction::Route(r)) => r.iter().collect(),
                _ => Vec::new(),
            };
            flags.extend(
                goals
                    .iter()
                    .filter_map(|g| g.flag)
                    .map(|f| world.goal_flag(f)),
            );
        }
        sim.set_flags(flags);
        let policy = load_policy(&cfg.model)?;
        let exec = Executive::new(
            policy,
            RoverCapability::from_body(&world.body),
            start,
            ExecutiveConfig {
                seed: cfg.seed,
                ..ExecutiveConfig::default()
            },
        )?;
        Ok(Self {
            cfg,
            world,
            sim,
            exec,
            goal: None,
            no_safe: 0,
            escape_warned: None,
            escapes: 0,
            failed: false,
            last: None,
            last_settings: None,
            cycle: 0,
        })
    }

    /// The simulated rover's pose.
    pub fn pose(&self) -> Pose2 {
        self.sim.pose()
    }

    /// One control cycle on the accepted state (commands applied this cycle included).
    pub fn cycle(&mut self, state: &CommandState) -> CycleOutput {
        self.cycle += 1;
        let mut out = CycleOutput::default();
        if self.last_settings.as_ref() != Some(&state.settings) {
            // The gate validated the settings; an error here is a planner limit.
            if let Err(e) = self.exec.set_settings(&state.settings) {
                out.events.push(event(
                    EventKind::Warning,
                    format!("risk settings not usable by the planner, previous ones kept: {e}"),
                ));
            }
            self.last_settings = Some(state.settings.clone());
        }
        if state.mode != RoverMode::Driving || self.failed {
            self.last = None;
            return out;
        }
        let goal = match state.current_goal() {
            Some(g) => match self.goal_image(g) {
                Ok(img) => Some(img),
                Err(e) => {
                    out.changes.push(AutonomyChange::SafeStopped {
                        reason: format!("goal '{}' cannot be used: {e}", g.label),
                    });
                    out.events.push(event(
                        EventKind::SafetyStop,
                        format!("goal '{}' cannot be used: {e}", g.label),
                    ));
                    return out;
                }
            },
            None if state.route.is_empty() => None,
            // Route complete: nothing to do (the mode is idle then).
            None => return out,
        };
        let camera = self.sim.camera_image();
        let pose = self.sim.pose();
        let rep = match self
            .exec
            .cycle(&self.world.terrain, pose, camera, goal.as_ref())
        {
            Ok(r) => r,
            Err(e) => {
                let reason = format!("autonomy cycle failed: {e}");
                out.changes.push(AutonomyChange::SafeStopped {
                    reason: reason.clone(),
                });
                out.events.push(event(EventKind::SafetyStop, reason));
                return out;
            }
        };
        out.planned = true;
        if rep.arrived {
            let label = state
                .current_goal()
                .map(|g| g.label.clone())
                .unwrap_or_default();
            out.changes.push(AutonomyChange::SubgoalReached {
                route_index: state.route_index,
            });
            let d = rep.distance.unwrap_or(f32::NAN);
            out.events.push(event(
                EventKind::GoalReached,
                format!(
                    "goal '{label}' ({} of {}) reached: the policy's distance estimate is {d:.1} steps (at x {:.2} m, y {:.2} m)",
                    state.route_index + 1,
                    state.route.len(),
                    pose.x,
                    pose.y
                ),
            ));
            if state.route_index + 1 >= state.route.len() {
                out.events.push(event(
                    EventKind::RouteComplete,
                    format!("route of {} goal(s) complete", state.route.len()),
                ));
            }
            self.goal = None;
            self.exec.reset_goal();
            self.last = Some(rep);
            return out;
        }
        // Escapes: a warning at the first one and then at most one a minute, with the
        // number of escape cycles since the last warning (events are never dropped, so
        // they must not flood the downlink).
        if let Some(c) = self.escape_warned.as_mut() {
            *c = c.saturating_add(1);
        }
        if let Some(g) = rep.escape_gamma {
            self.escapes += 1;
            if self
                .escape_warned
                .is_none_or(|c| c >= ESCAPE_WARNING_CYCLES)
            {
                out.events.push(event(
                    EventKind::Warning,
                    format!(
                        "the map puts the rover's own footprint above gamma {:.2} (risk {g:.2}); \
                         escaping: moving only where it is no riskier than standing \
                         ({} escape cycle(s) since the last such warning)",
                        self.exec.cfg.gamma, self.escapes
                    ),
                ));
                self.escape_warned = Some(0);
                self.escapes = 0;
            }
        }
        if let Some(reason) = &rep.safe_stop {
            self.no_safe += 1;
            if self.no_safe == 1 {
                out.events.push(event(
                    EventKind::SafetyStop,
                    format!("standing still: {reason}"),
                ));
            }
            if self.no_safe == self.cfg.safe_stop_cycles {
                let reason = format!(
                    "{reason} for {} consecutive cycles ({:.0} s); safe-stopped until resumed",
                    self.no_safe,
                    f64::from(self.no_safe) * CYCLE_S
                );
                out.changes.push(AutonomyChange::SafeStopped {
                    reason: reason.clone(),
                });
                out.events.push(event(EventKind::SafetyStop, reason));
                self.no_safe = 0;
            }
        } else {
            self.no_safe = 0;
        }
        let step = self.sim.step(&rep.executed, CYCLE_S);
        if let Some(f) = step.failure {
            self.failed = true;
            let reason = format!(
                "simulator ground truth: {:?}{} at x {:.2} m, y {:.2} m (value {:.3}, limit {:.3})",
                f.kind,
                f.hazard_kind
                    .map(|k| format!(" ({k:?})"))
                    .unwrap_or_default(),
                f.position[0],
                f.position[1],
                f.value,
                f.limit
            );
            out.events
                .push(event(EventKind::SimSafetyFailure, reason.clone()));
            out.changes.push(AutonomyChange::SafeStopped {
                reason: reason.clone(),
            });
        }
        self.last = Some(rep);
        if let Some(path) = &self.cfg.world_state {
            write_pose(path, self.sim.pose());
        }
        out
    }

    /// Telemetry of the last cycle.
    pub fn telemetry(&self, state: &CommandState, cycle: u64) -> Telemetry {
        let st = self.sim.state();
        let pose = Pose {
            x: st.pose.x,
            y: st.pose.y,
            z: st.z,
            yaw: st.pose.yaw,
            pitch: st.pitch,
            roll: st.roll,
        };
        let to_world = |p: Pose2, w: &[[f32; 2]]| -> Vec<[f32; 2]> {
            w.iter()
                .map(|q| {
                    let v = p.to_world([f64::from(q[0]), f64::from(q[1])]);
                    [v[0] as f32, v[1] as f32]
                })
                .collect()
        };
        let (executed, samples, guidance, compute, distance, c_exec) = match &self.last {
            Some(r) => {
                let n = r.samples.len();
                let k = self.cfg.downlinked_samples.min(n);
                let samples = (0..k)
                    .map(|i| to_world(r.pose, &r.samples[i * n / k.max(1)]))
                    .collect();
                let s = &r.stats;
                let guidance = GuidanceStats {
                    method: s.method.to_string(),
                    rejections: s.rejections as u32,
                    projections: (s.previous_projections + s.small_action_projections) as u32,
                    fallbacks: s.fallbacks.total() as u32,
                    safe_fraction: s.safe_fraction_after,
                };
                let compute = ComputeTimes {
                    sense_ms: r.sense_ms,
                    map_ms: 0.0,
                    risk_ms: r.risk_ms,
                    encode_ms: r.encode_ms,
                    sample_ms: r.sample_ms,
                    total_ms: r.sense_ms + r.risk_ms + r.encode_ms + r.sample_ms,
                };
                (
                    to_world(r.pose, &r.executed),
                    samples,
                    Some(guidance),
                    compute,
                    r.distance,
                    r.executed_c_risk,
                )
            }
            None => (
                Vec::new(),
                Vec::new(),
                None,
                ComputeTimes::default(),
                None,
                f32::NAN,
            ),
        };
        let risk = self.last.as_ref().map(|_| self.risk_summary(c_exec));
        Telemetry {
            cycle,
            mode: state.mode,
            pose,
            velocity: [st.v as f32, st.omega as f32],
            executed,
            samples,
            guidance,
            risk,
            compute,
            health: Default::default(),
            goal: state.current_goal().map(|g| GoalProgress {
                index: state.route_index as u32,
                count: state.route.len() as u32,
                label: g.label.clone(),
                predicted_distance: distance,
            }),
            settings: state.settings.clone(),
        }
    }

    fn risk_summary(&self, executed_c_risk: f32) -> RiskSummary {
        let m = self.exec.risk_map();
        let gamma = self.exec.cfg.gamma;
        let var = m.height_var();
        let cells = var.len().max(1) as f32;
        let known = var.iter().filter(|v| v.is_finite()).count() as f32;
        let safe = m.cvar().iter().filter(|&&c| c <= gamma).count() as f32;
        let max_cvar = m
            .cvar()
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .fold(0.0f32, f32::max);
        RiskSummary {
            alpha: self.exec.cfg.alpha as f32,
            gamma,
            known_fraction: known / cells,
            safe_fraction: safe / cells,
            max_cvar,
            executed_c_risk,
        }
    }

    /// The current risk map, CVaR quantised to a byte per cell (bulk data).
    pub fn risk_image(&self, cycle: u64) -> Option<RiskMapImage> {
        self.last.as_ref()?;
        let m = self.exec.risk_map();
        let n = m.cells();
        if n == 0 {
            return None;
        }
        let var = m.height_var();
        let cvar = m.cvar();
        let cvar_max = cvar
            .iter()
            .copied()
            .filter(|c| c.is_finite())
            .fold(0.0f32, f32::max)
            .max(1e-6);
        let cvar_q = cvar
            .iter()
            .zip(var)
            .map(|(&c, v)| {
                if !v.is_finite() || !c.is_finite() {
                    255
                } else {
                    (c.max(0.0) / cvar_max * 254.0).round().min(254.0) as u8
                }
            })
            .collect();
        let c0 = m.cell_center(0, 0);
        Some(RiskMapImage {
            cycle,
            origin: c0,
            resolution: m.resolution(),
            width: n as u32,
            height: n as u32,
            alpha: self.exec.cfg.alpha as f32,
            cvar_q,
            cvar_max,
        })
    }

    /// The current camera frame as PNG (bulk data).
    pub fn camera_frame(&self, cycle: u64) -> Option<CameraFrame> {
        let png = self.sim.camera_image().encode_png().ok()?;
        Some(CameraFrame { cycle, png })
    }

    fn goal_image(&mut self, g: &GoalImage) -> Result<Image, String> {
        if let Some((png, img)) = &self.goal
            && *png == g.png
        {
            return Ok(img.clone());
        }
        let img = Image::decode_png(&g.png)?;
        self.exec.reset_goal();
        self.goal = Some((g.png.clone(), img.clone()));
        Ok(img)
    }
}

fn event(kind: EventKind, detail: String) -> Event {
    Event {
        kind,
        detail,
        command_id: None,
    }
}

/// The kept pose, if the file exists and holds one (a bad file is ignored with a warning:
/// it only belongs to the simulated world).
fn read_pose(path: &Path) -> Option<Pose2> {
    let text = std::fs::read_to_string(path).ok()?;
    match serde_json::from_str::<[f64; 3]>(&text) {
        Ok(p) if p.iter().all(|v| v.is_finite()) => Some(Pose2::new(p[0], p[1], p[2])),
        _ => {
            tracing::warn!("ignoring {}: not a pose [x, y, yaw]", path.display());
            None
        }
    }
}

fn write_pose(path: &Path, p: Pose2) {
    let tmp = path.with_extension("tmp");
    let text = format!("[{}, {}, {}]", p.x, p.y, p.yaw);
    if std::fs::write(&tmp, text)
        .and_then(|()| std::fs::rename(&tmp, path))
        .is_err()
    {
        tracing::warn!("cannot keep the simulated pose in {}", path.display());
    }
}

fn load_policy(dir: &Path) -> Result<Policy, AutonomyError> {
    Policy::load(dir).map_err(|e| AutonomyError::Model {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })
}
