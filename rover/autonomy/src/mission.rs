//! The mission layer of the rover process: the accepted command state (mode, goal or
//! route, risk settings) driven through the closed-loop [`driver`](crate::driver), one
//! control cycle at a time, turned into telemetry, bulk data and events.
//!
//! What the autonomy decides by itself (a subgoal reached, a safe stop) is returned as
//! [`AutonomyChange`]s for the caller to journal, so a restarted rover resumes where it
//! was. Arrival is the policy's own decision (its temporal-distance head). The vehicle is
//! whatever implements [`Vehicle`]: the simulator in a rehearsal, hardware in flight.

use std::path::Path;

use shared::protocol::{
    CameraFrame, ComputeTimes, Event, EventKind, GoalImage, GoalProgress, GuidanceStats, Pose,
    RiskMapImage, RiskSummary, RoverMode, Telemetry,
};
use vehicle::{Clock, Image, Pose2, PoseEstimate};

use crate::commanding::CommandState;
use crate::driver::{DriveError, Step, Vehicle, step};
use crate::executive::{CYCLE_S, Executive, Goal};
use crate::journal::AutonomyChange;
use crate::recorder::FlightRecorder;
use policy::Policy;

/// Escape warnings are at least this many cycles apart (a minute at 4 Hz).
pub const ESCAPE_WARNING_CYCLES: u32 = 240;

/// Settings of the autonomy in the rover process.
#[derive(Debug, Clone)]
pub struct AutonomyConfig {
    /// Most sampled trajectories per telemetry message (the N samples are thinned evenly).
    pub downlinked_samples: usize,
    /// Consecutive cycles without a safe trajectory before the rover safe-stops itself
    /// (until then it stands still and keeps planning).
    pub safe_stop_cycles: u32,
}

impl Default for AutonomyConfig {
    fn default() -> Self {
        Self {
            downlinked_samples: 8,
            safe_stop_cycles: 40,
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

/// The executive on the accepted command state.
pub struct Autonomy {
    cfg: AutonomyConfig,
    exec: Executive,
    /// The current goal: its PNG as commanded, the decoded image and its id.
    goal: Option<(Vec<u8>, Goal)>,
    next_goal_id: u64,
    no_safe: u32,
    /// Cycles since the last escape warning (`None`: never warned), and escape cycles
    /// since then.
    escape_warned: Option<u32>,
    escapes: u32,
    halted: bool,
    /// The latest pose estimate (read every cycle, driving or not).
    pose: PoseEstimate,
    last: Option<Step>,
    cycle: u64,
    recorder: Option<FlightRecorder>,
}

/// Errors of the autonomy's setup.
#[derive(Debug, thiserror::Error)]
pub enum AutonomyError {
    #[error("{0}")]
    Executive(#[from] crate::executive::ExecutiveError),
    #[error("System 1 model {path}: {reason}")]
    Model { path: String, reason: String },
}

impl Autonomy {
    /// The autonomy with `exec`, the vehicle first at `pose`.
    pub fn new(cfg: AutonomyConfig, exec: Executive, pose: PoseEstimate) -> Self {
        Self {
            pose,
            cfg,
            exec,
            goal: None,
            next_goal_id: 0,
            no_safe: 0,
            escape_warned: None,
            escapes: 0,
            halted: false,
            last: None,
            cycle: 0,
            recorder: None,
        }
    }

    /// Records every cycle (decimated as the recorder says) into `recorder`.
    pub fn with_recorder(mut self, recorder: FlightRecorder) -> Self {
        self.recorder = Some(recorder);
        self
    }

    /// The flight recorder, if any (to finish it at shutdown).
    pub fn recorder_mut(&mut self) -> Option<&mut FlightRecorder> {
        self.recorder.as_mut()
    }

    /// The executive.
    pub fn executive(&self) -> &Executive {
        &self.exec
    }

    /// Stops driving for good (the vehicle reported a fault it cannot drive through,
    /// e.g. the simulator's ground-truth safety failure in a rehearsal).
    pub fn halt(&mut self) {
        self.halted = true;
    }

    /// One control cycle on the accepted state (commands applied this cycle included).
    pub fn cycle<V: Vehicle + ?Sized>(
        &mut self,
        state: &CommandState,
        vehicle: &mut V,
        clock: &dyn Clock,
    ) -> CycleOutput {
        self.cycle += 1;
        let mut out = CycleOutput::default();
        match vehicle.pose_estimate() {
            Ok(p) => self.pose = p,
            Err(e) => tracing::warn!("no pose estimate this cycle: {e}"),
        }
        if state.mode != RoverMode::Driving || self.halted {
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
        let stepped = step(
            &mut self.exec,
            vehicle,
            clock,
            goal,
            Some(state.settings.clone()),
            self.recorder.as_mut(),
        );
        let st = match stepped {
            Ok(r) => r,
            Err(DriveError::Recorder(e)) => {
                // The cycle ran and the vehicle was commanded: keep driving without it.
                tracing::warn!("flight recorder stopped: {e}");
                self.recorder = None;
                return out;
            }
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
        let rep = &st.report;
        let pose = rep.pose;
        // The gate validated the settings; an error here is a planner limit.
        if let Some(e) = &rep.settings_error {
            out.events.push(event(
                EventKind::Warning,
                format!("risk settings not usable by the planner, previous ones kept: {e}"),
            ));
        }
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
            self.last = Some(st);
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
        self.last = Some(st);
        out
    }

    /// Telemetry of the last cycle.
    pub fn telemetry(&self, state: &CommandState, cycle: u64) -> Telemetry {
        let p = match &self.last {
            Some(s) => &s.inputs.pose,
            None => &self.pose,
        };
        let pose = Pose {
            x: p.pose.x,
            y: p.pose.y,
            z: p.z,
            yaw: p.pose.yaw,
            pitch: p.pitch,
            roll: p.roll,
        };
        let velocity = [p.velocity[0] as f32, p.velocity[1] as f32];
        let to_world = |p: Pose2, w: &[[f32; 2]]| -> Vec<[f32; 2]> {
            w.iter()
                .map(|q| {
                    let v = p.to_world([f64::from(q[0]), f64::from(q[1])]);
                    [v[0] as f32, v[1] as f32]
                })
                .collect()
        };
        let (executed, samples, guidance, compute, distance, c_exec) = match &self.last {
            Some(Step { report: r, .. }) => {
                let n = r.candidates.len();
                let k = self.cfg.downlinked_samples.min(n);
                let samples = (0..k)
                    .map(|i| to_world(r.pose, &r.candidates[i * n / k.max(1)].waypoints))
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
            velocity,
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
        let png = self.last.as_ref()?.inputs.camera.encode_png().ok()?;
        Some(CameraFrame { cycle, png })
    }

    /// The goal of the cycle; a new id whenever the commanded image changes.
    fn goal_image(&mut self, g: &GoalImage) -> Result<Goal, String> {
        if let Some((png, goal)) = &self.goal
            && *png == g.png
        {
            return Ok(goal.clone());
        }
        let image = Image::decode_png(&g.png)?;
        self.next_goal_id += 1;
        let goal = Goal {
            id: self.next_goal_id,
            image,
        };
        self.goal = Some((g.png.clone(), goal.clone()));
        Ok(goal)
    }
}

fn event(kind: EventKind, detail: String) -> Event {
    Event {
        kind,
        detail,
        command_id: None,
    }
}

/// Loads the System 1 model of `dir`.
pub fn load_policy(dir: &Path) -> Result<Policy, AutonomyError> {
    Policy::load(dir).map_err(|e| AutonomyError::Model {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })
}
