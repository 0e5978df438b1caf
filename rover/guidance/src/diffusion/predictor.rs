//! The noise predictor seam: System 1's `eps_theta(u^t, t | z)`.

use super::{ActionSpace, NoiseSchedule};

/// A batched epsilon-prediction model.
///
/// The conditioning (the latent `z` of the context and goal images, the goal mask) is
/// held by the implementation: set it before planning, the sampler only passes noisy
/// samples and timesteps.
///
/// Contract:
/// - `x` holds `n` samples of [`ActionSpace::dim`] numbers each (`n x H x 2`, row-major,
///   normalised deltas), `out` has the same length and receives `eps` in the same layout;
/// - `k` is the scheduler timestep (`T-1` down to `0`, the value the model was trained
///   with, see [`super::schedule`]);
/// - failures are returned as errors (the sampler propagates them, it never panics);
/// - the sampler treats any non-finite number written to `out` as an unusable
///   prediction: the sample is rejected or marked unsafe, never taken as safe.
pub trait NoisePredictor {
    /// The model's error type.
    type Error: std::error::Error + Send + Sync + 'static;

    /// The schedule the model was trained with.
    fn schedule(&self) -> &NoiseSchedule;

    /// The action space (horizon, normalisation) the model was trained with.
    fn action_space(&self) -> &ActionSpace;

    /// Predicts the noise of `n` samples at scheduler timestep `k`, in one batched call.
    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), Self::Error>;
}

impl<P: NoisePredictor + ?Sized> NoisePredictor for &mut P {
    type Error = P::Error;
    fn schedule(&self) -> &NoiseSchedule {
        (**self).schedule()
    }
    fn action_space(&self) -> &ActionSpace {
        (**self).action_space()
    }
    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), Self::Error> {
        (**self).predict_noise(x, n, k, out)
    }
}
