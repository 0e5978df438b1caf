//! The mission layer of the rover process: the accepted command state (mode, goal or
//! route, risk settings) driven through the closed-loop [`driver`](crate::driver), one
//! control cycle at a time, turned into telemetry, bulk data and events.
//!
//! What the autonomy decides by itself (a subgoal reached, a safe stop) is returned as
//! [`AutonomyChange`]s for the caller to journal, so a restarted rover resumes where it
//! was. Arrival is the policy's own decision (its temporal-distance head). The vehicle is
//! whatever implements [`Vehicle`]: the simulator in a rehearsal, hardware in flight.

use std::collections::VecDeque;
use std::path::Path;

use shared::protocol::{
    CYCLE_TIME_WINDOW, CameraFrame, ComputeTimes, CycleTimes, Event, EventKind, GoalImage,
    GoalProgress, GuidanceStats, Pose, PredictionState, RiskMapImage, RiskSummary, RoverMode,
    Telemetry,
};
use vehicle::{Clock, Image, Pose2, PoseEstimate};

use crate::commanding::CommandState;
use crate::driver::{DriveError, Step, Vehicle, step};
use crate::executive::{Executive, Goal};
use crate::journal::AutonomyChange;
use crate::prediction::PredictionSnapshot;
use crate::recorder::{Decision, FlightRecorder};
use policy::Policy;

/// Settings of the autonomy in the rover process.
#[derive(Debug, Clone)]
pub struct AutonomyConfig {
    /// Most sampled trajectories per telemetry message (the N samples are thinned evenly).
    pub downlinked_samples: usize,
    /// Period of the planner-state downlink ([`PredictionState`]) while driving, mission
    /// seconds, unless a `prediction_state` command set one; `None`: on request only.
    pub prediction_period_s: Option<f64>,
    /// SHA-256 of the model files ([`crate::recorder::model_digest`]), sent with the
    /// planner state so the ground plans with the same model.
    pub model_digest: String,
}

/// After a planner state did not fit the downlink budget, the next try is this many
/// mission seconds later.
pub const PREDICTION_RETRY_S: f64 = 10.0;

impl Default for AutonomyConfig {
    fn default() -> Self {
        Self {
            downlinked_samples: 8,
            prediction_period_s: None,
            model_digest: String::new(),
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
    /// The last planning cycle had no safe trajectory / escaped (episodes start an event).
    no_safe: bool,
    escaping: bool,
    /// Escape cycles since the process started.
    escape_cycles: u64,
    /// Cycles that missed their deadline since the process started; the last one did.
    deadline_misses: u64,
    missed: bool,
    /// Wall time of the last [`CYCLE_TIME_WINDOW`] planning cycles, ms.
    cycle_ms: VecDeque<f32>,
    halted: bool,
    /// The latest pose estimate (read every cycle, driving or not).
    pose: PoseEstimate,
    last: Option<Step>,
    cycle: u64,
    recorder: Option<FlightRecorder>,
    /// Planner-state requests served (compared with the command state's count), when
    /// the last one was sent, when to try again after one did not fit, and the one of
    /// the last cycle waiting for the downlink.
    prediction_served: u64,
    prediction_sent_t: f64,
    prediction_retry_t: f64,
    prediction: Option<PredictionState>,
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
            no_safe: false,
            escaping: false,
            escape_cycles: 0,
            deadline_misses: 0,
            missed: false,
            cycle_ms: VecDeque::with_capacity(CYCLE_TIME_WINDOW),
            halted: false,
            last: None,
            cycle: 0,
            recorder: None,
            prediction_served: 0,
            prediction_sent_t: f64::NEG_INFINITY,
            prediction_retry_t: f64::NEG_INFINITY,
            prediction: None,
        }
    }

    /// Whether a planner state is due at mission time `now`: a request not yet served,
    /// or the period (the commanded one, else the configured one) has passed.
    fn prediction_due(&self, state: &CommandState, now: f64) -> bool {
        if now < self.prediction_retry_t {
            return false;
        }
        state.prediction_requests > self.prediction_served
            || state
                .prediction_period_s
                .or(self.cfg.prediction_period_s)
                .is_some_and(|p| now - self.prediction_sent_t >= p)
    }

    /// A planner state is asked for and not yet sent (it waits for the downlink budget).
    pub fn prediction_waiting(&self) -> bool {
        self.prediction_retry_t > self.prediction_sent_t
    }

    /// The planner state captured by the last cycle, for the downlink (once).
    pub fn take_prediction(&mut self) -> Option<PredictionState> {
        self.prediction.take()
    }

    /// The host says whether the planner state it took went out: sent, the request is
    /// served and the period starts again; not sent (the budget), it is tried again
    /// [`PREDICTION_RETRY_S`] later with a fresh state.
    pub fn prediction_sent(&mut self, state: &CommandState, sent: bool, now: f64) {
        if sent {
            self.prediction_served = state.prediction_requests;
            self.prediction_sent_t = now;
            self.prediction_retry_t = f64::NEG_INFINITY;
        } else {
            self.prediction_retry_t = now + PREDICTION_RETRY_S;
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
            Some(g) => match self.goal_image(g, state.route_epoch) {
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
        if self.prediction_due(state, clock.now_s()) {
            self.exec.capture_plan_state();
        }
        let stepped = step(
            &mut self.exec,
            vehicle,
            clock,
            goal,
            Some(state.settings.clone()),
            &state.keep_out,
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
        if let Some(plan) = self.exec.take_plan_state() {
            let snap = PredictionSnapshot {
                cycle: self.cycle,
                config: self.exec.cfg.clone(),
                capability: self.exec.capability(),
                plan,
                decision: Decision::of(&st.report),
                deadline_missed: st.report.deadline_missed,
                goal_label: state.current_goal().map(|g| g.label.clone()),
                goal_at: state.current_goal().and_then(|g| g.at),
            };
            self.prediction = Some(snap.to_message(&self.cfg.model_digest));
        }
        let rep = &st.report;
        let pose = rep.pose;
        if self.cycle_ms.len() >= CYCLE_TIME_WINDOW {
            self.cycle_ms.pop_front();
        }
        self.cycle_ms.push_back(rep.total_ms());
        if rep.deadline_missed {
            self.deadline_misses += 1;
            if !self.missed {
                out.events.push(event(
                    EventKind::Overrun,
                    format!(
                        "cycle took {:.1} ms, past its deadline of {:.0} ms: the rover stood instead of executing it ({} missed deadlines so far)",
                        rep.total_ms(),
                        self.exec.cfg.deadline_ms.unwrap_or(f32::NAN),
                        self.deadline_misses
                    ),
                ));
            }
        }
        self.missed = rep.deadline_missed;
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
        // An escape episode starts with an event (with the risk where the rover stood);
        // every escape cycle is counted in health and flagged in telemetry.
        if rep.escape {
            self.escape_cycles += 1;
            if !self.escaping && risk::keep_out::is_keep_out(rep.risk_here) {
                out.events.push(event(
                    EventKind::Escape,
                    format!(
                        "keep-out retreat: the rover stands within the margin of a keep-out zone \
                         (at x {:.2} m, y {:.2} m); it may only move away from the zone",
                        pose.x, pose.y
                    ),
                ));
            } else if !self.escaping {
                let ceiling = self.exec.cfg.escape_gamma.unwrap_or(f32::NAN);
                out.events.push(event(
                    EventKind::Escape,
                    format!(
                        "escaping: the map puts the rover's own footprint at risk {:.3}, above gamma {:.3} (at x {:.2} m, y {:.2} m); the escape policy (escape_gamma {ceiling:.3}) lets it move only where it is no riskier than that: gamma in force {:.3}",
                        rep.risk_here, self.exec.cfg.gamma, pose.x, pose.y, rep.gamma_in_force
                    ),
                ));
            }
        }
        self.escaping = rep.escape;
        if let Some(reason) = &rep.safe_stop {
            if !self.no_safe {
                let why = if rep.risk_here > self.exec.cfg.gamma && !rep.escape {
                    format!(
                        "; the rover's own spot is at risk {:.3}, above gamma {:.3}, and the escape policy does not allow it ({})",
                        rep.risk_here,
                        self.exec.cfg.gamma,
                        self.exec.cfg.escape_gamma.map_or_else(
                            || "escape_gamma none".to_string(),
                            |e| format!("escape_gamma {e:.3}")
                        )
                    )
                } else {
                    String::new()
                };
                out.events.push(event(
                    EventKind::SafetyStop,
                    format!("standing still: {reason}{why}"),
                ));
            }
            self.no_safe = true;
        } else {
            self.no_safe = false;
        }
        if let Some(reason) = &rep.latch {
            out.changes.push(AutonomyChange::SafeStopped {
                reason: reason.clone(),
            });
            out.events
                .push(event(EventKind::SafetyStop, reason.clone()));
            self.no_safe = false;
        }
        self.last = Some(st);
        out
    }

    /// Telemetry of the last cycle, at mission time `now` (which keep-out zones are in
    /// force).
    pub fn telemetry(&self, state: &CommandState, cycle: u64, now: f64) -> Telemetry {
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
        let (executed, samples, guidance, compute, distance) = match &self.last {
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
                    total_ms: r.total_ms(),
                };
                (
                    to_world(r.pose, &r.executed),
                    samples,
                    Some(guidance),
                    compute,
                    r.distance,
                )
            }
            None => (Vec::new(), Vec::new(), None, ComputeTimes::default(), None),
        };
        let risk = self.last.as_ref().map(|_| self.risk_summary());
        let rep = self.last.as_ref().map(|s| &s.report);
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
            gamma_in_force: rep.map_or(state.settings.gamma as f32, |r| r.gamma_in_force),
            executed_risk: rep.and_then(|r| r.executed_risk),
            escape: rep.is_some_and(|r| r.escape),
            keep_out: state.keep_out_names(now),
        }
    }

    /// Escape cycles since the process started (health).
    pub fn escape_cycles(&self) -> u64 {
        self.escape_cycles
    }

    /// Cycles that missed their deadline since the process started (health).
    pub fn deadline_misses(&self) -> u64 {
        self.deadline_misses
    }

    /// Median, 99th percentile and maximum of the recent planning cycles' wall time.
    pub fn cycle_times(&self) -> CycleTimes {
        cycle_times(self.cycle_ms.iter().copied())
    }

    fn risk_summary(&self) -> RiskSummary {
        let m = self.exec.risk_map();
        let gamma = self.exec.cfg.gamma;
        let var = m.height_var();
        let cells = var.len().max(1) as f32;
        let known = var.iter().filter(|v| v.is_finite()).count() as f32;
        let safe = m
            .footprint_safe_set(gamma)
            .into_iter()
            .filter(|&s| s)
            .count() as f32;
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
        }
    }

    /// The current risk map (bulk data, see [`risk_image`]).
    pub fn risk_image(&self, cycle: u64) -> Option<RiskMapImage> {
        self.last.as_ref()?;
        risk_image(self.exec.risk_map(), cycle)
    }

    /// The current camera frame as PNG (bulk data).
    pub fn camera_frame(&self, cycle: u64) -> Option<CameraFrame> {
        let png = self.last.as_ref()?.inputs.camera.encode_png().ok()?;
        Some(CameraFrame { cycle, png })
    }

    /// The goal of the cycle on route `route` (the command state's `route_epoch`); a new
    /// id whenever the commanded image changes.
    fn goal_image(&mut self, g: &GoalImage, route: u64) -> Result<Goal, String> {
        if let Some((png, goal)) = &mut self.goal
            && *png == g.png
        {
            goal.route = route;
            return Ok(goal.clone());
        }
        let image = Image::decode_png(&g.png)?;
        self.next_goal_id += 1;
        let goal = Goal {
            id: self.next_goal_id,
            image,
            route,
        };
        self.goal = Some((g.png.clone(), goal.clone()));
        Ok(goal)
    }
}

/// A risk map as downlinked: per-cell CVaR quantised to a byte (for display) and the
/// footprint-dilated CVaR lossless (for the safe set, so that the console's preview is
/// the rover's own; see [`RiskMapImage::dilated`]). `None` for an empty map.
pub fn risk_image(m: &risk::RiskMap, cycle: u64) -> Option<RiskMapImage> {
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
    Some(RiskMapImage {
        cycle,
        origin: m.cell_center(0, 0),
        resolution: m.resolution(),
        width: n as u32,
        height: n as u32,
        alpha: m.alpha() as f32,
        cvar_q,
        cvar_max,
        dilated_deflate: RiskMapImage::encode_dilated(m.dilated()),
    })
}

fn event(kind: EventKind, detail: String) -> Event {
    Event {
        kind,
        detail,
        command_id: None,
    }
}

/// The shipped System 1 model's directory (or `$RGD_MODEL_DIR`).
pub fn default_model_dir() -> Result<std::path::PathBuf, AutonomyError> {
    policy::default_model_dir().map_err(|e| AutonomyError::Model {
        path: String::new(),
        reason: e.to_string(),
    })
}

/// Loads the System 1 model in `dir`.
pub fn load_policy(dir: &Path) -> Result<Policy, AutonomyError> {
    Policy::load(dir).map_err(|e| AutonomyError::Model {
        path: dir.display().to_string(),
        reason: e.to_string(),
    })
}

/// Median, 99th percentile (nearest rank) and maximum of cycle times, ms (zeros when
/// empty; non-finite times are left out).
pub fn cycle_times(ms: impl Iterator<Item = f32>) -> CycleTimes {
    let mut v: Vec<f32> = ms.filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return CycleTimes::default();
    }
    v.sort_by(f32::total_cmp);
    let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    CycleTimes {
        p50: rank(0.5),
        p99: rank(0.99),
        max: v[v.len() - 1],
    }
}

#[cfg(test)]
mod tests {
    use super::cycle_times;

    #[test]
    fn cycle_time_percentiles_are_nearest_rank() {
        let c = cycle_times((1..=200).map(|i| i as f32));
        assert_eq!((c.p50, c.p99, c.max), (100.0, 198.0, 200.0));
        let c = cycle_times([3.0, f32::NAN, 1.0].into_iter());
        assert_eq!((c.p50, c.p99, c.max), (1.0, 3.0, 3.0));
        assert_eq!(cycle_times(std::iter::empty()).max, 0.0);
    }
}
