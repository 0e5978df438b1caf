//! The planner's state for the ground's prediction: what a cycle planned from (its
//! [`PlanState`]: the executive's state after sensing, and the planning inputs), the
//! executive's configuration and the rover's capability, and the decision the rover made
//! from it. The rover downlinks it as a [`shared::protocol::PredictionState`]; the ground
//! decodes it with [`PredictionSnapshot::decode`] and re-runs the cycle with
//! [`predict_cycle`], with the rover's own settings (the result is the rover's decision,
//! bit for bit) or with a draft command's (what the rover would do with it).

use serde::{Deserialize, Serialize};

use risk::RoverCapability;
use shared::protocol::{KeepOutZone, PredictionState, RiskSettings};

use crate::executive::{CycleReport, Executive, ExecutiveConfig, ExecutiveError, Goal, PlanState};
use crate::recorder::{CycleRecord, Decision, FlightHeader};

/// Format name of [`PredictionSnapshot`] in [`PredictionState::format`].
pub const PREDICTION_FORMAT: &str = "rgd-prediction-v1";

/// Errors decoding a prediction state.
#[derive(Debug, thiserror::Error)]
pub enum PredictionError {
    #[error(
        "prediction state of cycle {cycle}: format '{got}', this ground reads '{PREDICTION_FORMAT}'"
    )]
    Format { cycle: u64, got: String },
    #[error("{0}")]
    Protocol(#[from] shared::protocol::ProtocolError),
    #[error("prediction state of cycle {cycle}: {detail}")]
    Decode { cycle: u64, detail: String },
}

/// What the rover downlinks for the ground's prediction (see the module documentation).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PredictionSnapshot {
    /// The rover's cycle number.
    pub cycle: u64,
    pub config: ExecutiveConfig,
    pub capability: RoverCapability,
    pub plan: PlanState,
    /// What the rover decided from `plan`.
    pub decision: Decision,
    /// The cycle overran its deadline: the rover stood instead of executing `decision`.
    pub deadline_missed: bool,
    /// The current goal's label and, when the ground gave it, its world position.
    pub goal_label: Option<String>,
    pub goal_at: Option<[f64; 2]>,
}

impl PredictionSnapshot {
    /// The downlink message: CBOR, raw-deflate compressed.
    pub fn to_message(&self, model_digest: &str) -> PredictionState {
        let mut cbor = Vec::new();
        if ciborium::into_writer(self, &mut cbor).is_err() {
            cbor.clear();
        }
        PredictionState {
            cycle: self.cycle,
            t: self.plan.inputs.t,
            format: PREDICTION_FORMAT.to_string(),
            model_digest: model_digest.to_string(),
            state: miniz_oxide::deflate::compress_to_vec(&cbor, 6),
        }
    }

    /// Decodes a downlinked message (bounded inflation, strict format).
    pub fn decode(msg: &PredictionState) -> Result<Self, PredictionError> {
        if msg.format != PREDICTION_FORMAT {
            return Err(PredictionError::Format {
                cycle: msg.cycle,
                got: msg.format.chars().take(64).collect(),
            });
        }
        let raw = msg.inflated()?;
        ciborium::from_reader(raw.as_slice()).map_err(|e| PredictionError::Decode {
            cycle: msg.cycle,
            detail: e.to_string(),
        })
    }
}

/// A draft command to predict with: what differs from the rover's state in force.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Draft {
    pub settings: Option<RiskSettings>,
    /// The keep-out zones the draft would put in force (replacing the rover's).
    pub keep_out: Option<Vec<KeepOutZone>>,
    /// A new goal (`Some(None)`: explore).
    pub goal: Option<Option<Goal>>,
    /// Where the new goal is, when the ground knows it (its `at`).
    pub goal_at: Option<[f64; 2]>,
}

impl Draft {
    /// Whether the draft changes nothing.
    pub fn is_empty(&self) -> bool {
        self.settings.is_none() && self.keep_out.is_none() && self.goal.is_none()
    }
}

/// Re-runs the planning of `plan`'s cycle on `exec` (same model and configuration as the
/// rover's) with `draft` applied; an empty draft reproduces the rover's decision. A draft
/// setting the planner cannot use is an error.
pub fn predict_cycle(
    exec: &mut Executive,
    plan: &PlanState,
    draft: &Draft,
) -> Result<CycleReport, ExecutiveError> {
    if draft.is_empty() {
        return exec.plan_from(plan);
    }
    exec.restore(plan.state.clone())?;
    let mut inputs = plan.inputs.clone();
    if let Some(st) = &draft.settings
        && let Some(e) = exec.take_settings(st)
    {
        return Err(ExecutiveError::Setup(e));
    }
    if let Some(z) = &draft.keep_out {
        inputs.keep_out = z.clone();
    }
    if let Some(g) = &draft.goal {
        inputs.goal = g.clone();
        exec.take_goal(inputs.goal.as_ref());
    }
    exec.plan(&inputs)
}

/// The planner state of a flight-recorder cycle: the recorded state before the cycle,
/// sensed on the recorded inputs (on `exec`, which must have the recording's model and
/// configuration), with the recorded decision. What the rover would have downlinked for
/// that cycle (the goal's position is not recorded).
pub fn snapshot_of_record(
    exec: &mut Executive,
    header: &FlightHeader,
    rec: &CycleRecord,
) -> Result<PredictionSnapshot, ExecutiveError> {
    exec.restore(rec.state.clone())?;
    let inputs = exec.sense(&rec.inputs)?;
    Ok(PredictionSnapshot {
        cycle: rec.cycle,
        config: header.config.clone(),
        capability: header.capability,
        plan: PlanState {
            state: exec.state(),
            inputs,
        },
        decision: rec.decision.clone(),
        deadline_missed: false,
        goal_label: None,
        goal_at: None,
    })
}
