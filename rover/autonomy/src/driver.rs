//! The closed-loop driver: one sense-plan-act cycle of the [`Executive`] on a
//! [`Vehicle`].
//!
//! [`step`] reads the vehicle's sensors (pose estimate, camera frame, range scan) and the
//! clock, runs one executive cycle, hands the cycle to the flight recorder when one is
//! given, and tracks the executed trajectory for one cycle period (on a simulator that
//! advances the simulated world; on hardware it hands the trajectory to the tracking
//! controller). After an arrival the vehicle is not commanded (it stands); a cycle that
//! overran its deadline ([`crate::executive::ExecutiveConfig::deadline_ms`]) makes it
//! stand too. This is the
//! only such loop: the rover process, the evaluation, the closed-loop tests, the benches
//! and the diagnosis example all call it.

use vehicle::{Actuators, Clock, SensorError, Sensors};

use crate::executive::{CYCLE_S, CycleInputs, CycleReport, Executive, ExecutiveError, Goal};
use crate::recorder::FlightRecorder;

/// A vehicle: sensors and actuators.
pub trait Vehicle: Sensors + Actuators {}
impl<T: Sensors + Actuators + ?Sized> Vehicle for T {}

/// Errors of one closed-loop cycle.
#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    #[error("sensing: {0}")]
    Sensor(SensorError),
    #[error("{0}")]
    Executive(#[from] ExecutiveError),
    #[error("actuation: {0}")]
    Actuator(SensorError),
    #[error("flight recorder: {0}")]
    Recorder(String),
}

/// One cycle: what the autonomy was given and what it decided.
#[derive(Debug, Clone)]
pub struct Step {
    pub inputs: CycleInputs,
    pub report: CycleReport,
}

/// Reads the vehicle's sensors into a cycle's inputs.
pub fn sense<V: Sensors + ?Sized>(
    vehicle: &mut V,
    clock: &dyn Clock,
    goal: Option<Goal>,
    settings: Option<shared::protocol::RiskSettings>,
    keep_out: &[shared::protocol::KeepOutZone],
) -> Result<CycleInputs, DriveError> {
    let pose = vehicle.pose_estimate().map_err(DriveError::Sensor)?;
    let camera = vehicle.camera_frame().map_err(DriveError::Sensor)?;
    let scan = vehicle.range_scan().map_err(DriveError::Sensor)?;
    Ok(CycleInputs {
        t: clock.now_s(),
        pose,
        camera,
        scan,
        goal,
        settings,
        keep_out: keep_out.to_vec(),
    })
}

/// One sense-plan-act cycle (see the module documentation).
pub fn step<V: Vehicle + ?Sized>(
    exec: &mut Executive,
    vehicle: &mut V,
    clock: &dyn Clock,
    goal: Option<Goal>,
    settings: Option<shared::protocol::RiskSettings>,
    keep_out: &[shared::protocol::KeepOutZone],
    recorder: Option<&mut FlightRecorder>,
) -> Result<Step, DriveError> {
    let inputs = sense(vehicle, clock, goal, settings, keep_out)?;
    let before = recorder.as_ref().filter(|r| r.due()).map(|_| exec.state());
    let mut report = exec.cycle(&inputs)?;
    if let Some(r) = recorder {
        r.cycle(before, &inputs, &report)
            .map_err(|e| DriveError::Recorder(e.to_string()))?;
    }
    // The deadline: a decision that came too late is not executed (the vehicle stands;
    // the recorder keeps the decision the planner made, which a replay reproduces).
    if exec.cfg.deadline_ms.is_some_and(|d| report.total_ms() > d) {
        report.deadline_missed = true;
        report.executed = vec![[0.0, 0.0]];
        report.executed_risk = None;
        report.chosen = None;
    }
    if !report.arrived {
        vehicle
            .track(&report.executed, CYCLE_S)
            .map_err(DriveError::Actuator)?;
    }
    Ok(Step { inputs, report })
}
