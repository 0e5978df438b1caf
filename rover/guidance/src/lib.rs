//! Risk-guided sampling: System 1 (a diffusion policy behind
//! [`crate::diffusion::NoisePredictor`]) combined with System 2 (a
//! [`risk::constraint::RiskConstraint`]) in one of four ways ([`GuidanceMethod`]):
//!
//! - `none`: plain DDPM sampling;
//! - `classifier`: `eps = eps_theta + eta * grad_u c_smooth(u)` (eq. 6), the gradient of
//!   the smooth surrogate taken in waypoint space and chained back to normalised space
//!   ([`crate::diffusion::ActionSpace::pullback`]). Sign: the DDPM step subtracts `eps`
//!   (`x0 = (u - sqrt(1-abar) eps)/sqrt(abar)`), so adding `+eta grad c` moves the sample
//!   *down* the risk gradient, away from risk. No guarantee;
//! - `filter`: unguided sampling, then each trajectory is truncated before its first
//!   unsafe waypoint (returned shorter, never padded); guaranteed safe when the start is;
//! - `projection`: Algorithm 1 with bounded loops and fallbacks ending in the stationary
//!   action `u = 0`; guaranteed safe when standing still is safe.
//!
//! [`plan`] returns the `N` trajectories with their `c_risk` and per-call statistics
//! ([`PlanStats`]); [`select`] picks the one to execute ([`SelectionRule`]).
//! [`testing`] holds synthetic constraints, [`example_1d`] the paper's 1-D example.
//! Everything is pure: no I/O, the result depends only on the inputs and the seed.
//! See `docs/guidance.md` for the formulas, the guarantee and measurements.

pub mod diffusion;
pub mod example_1d;
pub mod method;
pub mod sampler;
pub mod selection;
pub mod stats;
pub mod testing;

pub use method::{GuidanceConfigError, GuidanceMethod};
pub use sampler::{
    Chain, MAX_SAMPLES, PlanError, PlanOutput, RISK_EVALUATION_BUDGET, Sample, is_safe, plan,
    plan_steps, plan_traced,
};
pub use selection::{SelectionRule, select, select_admissible};
pub use stats::{Fallbacks, PlanStats, StageTimes};

#[cfg(test)]
mod tests;
