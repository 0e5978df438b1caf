//! Per-call statistics of a guided planning call.

use std::time::Duration;

use serde::Serialize;

/// How often a bounded loop gave up and handed the sample to the next, more
/// conservative regime (rejection -> previous projection -> small-action projection ->
/// stationary action).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Fallbacks {
    /// Rejection sampling hit `max_rejections` (or the step adds no noise).
    pub rejection_to_previous: usize,
    /// Previous projection hit `max_projection_iters`.
    pub previous_to_small_action: usize,
    /// Small-action projection hit `max_projection_iters`: the sample became `u = 0`.
    pub small_action_to_stationary: usize,
    /// The model's prediction (or the step) was not finite: the sample became `u = 0`.
    pub nonfinite_to_stationary: usize,
}

impl Fallbacks {
    /// All fallbacks together.
    pub fn total(&self) -> usize {
        self.rejection_to_previous
            + self.previous_to_small_action
            + self.small_action_to_stationary
            + self.nonfinite_to_stationary
    }
}

/// Wall-clock time per stage (measured with `std::time::Instant` around the stages
/// only; the plan's result does not depend on it).
///
/// The risk evaluations are not timed one by one: a pair of clock reads costs about
/// 60 ns on the project's machine (`Instant::now` twice), and near hazards projection
/// makes thousands of evaluations per call, most of them cheap block-maximum bounds
/// (0.4 ms of clock reads at 6,000). Their time is in `guidance`, their count in
/// [`PlanStats::risk_evaluations`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct StageTimes {
    /// Inside [`crate::diffusion::NoisePredictor::predict_noise`].
    pub model: Duration,
    /// Everything else: risk evaluations, steps, noise, projections, truncation,
    /// bookkeeping.
    pub guidance: Duration,
    /// The whole call.
    pub total: Duration,
}

/// What one planning call did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PlanStats {
    /// The method's name (`none`, `classifier`, `filter`, `projection`).
    pub method: &'static str,
    /// Samples `N`.
    pub n_samples: usize,
    /// Denoising steps `K` (the schedule's `T`).
    pub steps: usize,
    /// Batched model calls (one per step).
    pub model_calls: usize,
    /// Calls of `c_risk` (and of `first_unsafe`, counted once each).
    pub risk_evaluations: usize,
    /// Calls of `c_risk_smooth` (classifier guidance).
    pub gradient_evaluations: usize,
    /// (sample, step) pairs whose predicted noise held a non-finite number.
    pub nonfinite_predictions: usize,
    /// (sample, step) pairs whose risk gradient held a non-finite number (classifier).
    pub nonfinite_gradients: usize,
    /// Projection: (sample, step) pairs whose first proposal was unsafe.
    pub unsafe_proposals: usize,
    /// Projection: redraws of the noise `w` (Algorithm 1, line 4).
    pub rejections: usize,
    /// Projection: iterations of `u <- (1-a) u + a u_prev` (line 8).
    pub previous_projections: usize,
    /// Projection: iterations of `u <- (1-a) u` (line 12).
    pub small_action_projections: usize,
    /// Projection: fallbacks of each kind.
    pub fallbacks: Fallbacks,
    /// Filter: trajectories that were cut short.
    pub truncated: usize,
    /// Projection: samples sent to the stationary fallback because the call's risk
    /// evaluation budget ([`crate::sampler::RISK_EVALUATION_BUDGET`]) was spent.
    pub budget_exhausted: usize,
    /// Fraction of samples that were safe before the method's safety mechanism acted:
    /// `none`/`classifier`: the returned samples; `filter`: the unguided samples before
    /// truncation; `projection`: samples whose every proposal was safe (never projected).
    pub safe_fraction_before: f32,
    /// Fraction of returned trajectories with `c_risk <= 0` (finite).
    pub safe_fraction_after: f32,
    /// Whether standing still (`u = 0`) is safe on this map: the premise of the guarantee.
    pub stationary_safe: bool,
    /// Time per stage.
    pub time: StageTimes,
}
