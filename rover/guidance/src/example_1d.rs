//! The paper's 1-D example (Fig. 3): a rover on a line, a bimodal policy, an unsafe
//! interval, and what each guidance method does to the sampling dynamics.
//!
//! Set-up ([`Example1d::default`]): the rover's position `x` (metres, start at 0) is a
//! one-waypoint trajectory (`H = 1`, scale 1 m per unit, y fixed by a narrow mode at 0
//! and ignored by the constraint). System 1's distribution is the mixture
//! `0.5 N(-0.5, 0.15^2) + 0.5 N(0.6, 0.15^2)`; the interval `(0.2, 0.5)` is unsafe, so
//! the right mode is partly unsafe (its safe part is `x >= 0.5`) while the left mode is
//! entirely safe. The analytic score of the noised mixture is exact at every diffusion
//! time ([`crate::diffusion::MixturePredictor`]). The sampler is the planner's own
//! ([`super::plan_traced`]); only the number of diffusion steps is larger (`T = 50`,
//! squared-cosine schedule, clip_sample) so that the dynamics are visible. The smooth
//! surrogate for classifier guidance is a Gaussian bump of width 0.3 m on the interval
//! ([`UnsafeInterval`]). Projection uses `t2 = 10`, `t1 = 3` of 50
//! ([`Example1d::projection`]); the planner's fractions (30 and 15 of 50) trap samples
//! on the near side of the interval and thin out the right mode, which the example
//! also shows ([`Example1d::projection_planner_fractions`]).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::testing::UnsafeInterval;
use super::{GuidanceMethod, PlanError, plan_traced};
use crate::diffusion::{
    ActionSpace, MixtureComponent, MixtureError, MixturePredictor, NoiseSchedule,
};

/// The example's configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Example1d {
    /// Diffusion steps `T`.
    pub steps: usize,
    /// `(weight, mean, std)` of the two modes (metres).
    pub modes: [(f64, f32, f32); 2],
    /// The unsafe interval.
    pub unsafe_interval: UnsafeInterval,
    /// Samples per run.
    pub n_samples: usize,
}

impl Default for Example1d {
    fn default() -> Self {
        Self {
            steps: 50,
            modes: [(0.5, -0.5, 0.15), (0.5, 0.6, 0.15)],
            unsafe_interval: UnsafeInterval {
                lo: 0.2,
                hi: 0.5,
                smooth_width: 0.3,
            },
            n_samples: 1000,
        }
    }
}

/// Std of the (ignored) y coordinate.
const Y_STD: f32 = 0.05;

/// Errors of the example.
#[derive(Debug, thiserror::Error)]
pub enum Example1dError {
    /// Bad schedule or action space settings.
    #[error("bad example settings: {0}")]
    Settings(String),
    /// Bad mixture.
    #[error(transparent)]
    Mixture(#[from] MixtureError),
    /// The planner failed.
    #[error(transparent)]
    Plan(#[from] PlanError),
}

/// One run: positions of every sample at every diffusion time.
#[derive(Debug, Clone, PartialEq)]
pub struct Run1d {
    /// `x[s][i]`: position of sample `i` after `s` steps (`s = 0` is the initial noise,
    /// `s = T` the returned sample).
    pub x: Vec<Vec<f32>>,
    /// Final positions as returned by the planner (after the filter's truncation, if any).
    pub final_x: Vec<f32>,
}

/// Where the final samples ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occupancy {
    /// Fraction inside the unsafe interval (or non-finite).
    pub unsafe_fraction: f32,
    /// Fraction within two stds of the left mode.
    pub left_mode: f32,
    /// Fraction within two stds of the right mode and outside the unsafe interval (the
    /// right mode's safe part).
    pub right_mode: f32,
}

impl Example1d {
    /// The projection setting of the example: Algorithm 1 with `t2 = T/5` (10 of 50),
    /// `t1 = 3 T/50` (3 of 50), `a = 0.3` and the default bounds. A longer rejection phase
    /// than the planner's fractions: see [`Example1d::projection_planner_fractions`] and
    /// `docs/guidance.md` for why.
    pub fn projection(&self) -> GuidanceMethod {
        self.projection_with(self.steps / 5, (3 * self.steps) / 50)
    }

    /// Algorithm 1 with the planner's fractions of `T`: `t2 = 0.6 T`, `t1 = 0.3 T`
    /// (6 and 3 of 10; 30 and 15 of 50).
    pub fn projection_planner_fractions(&self) -> GuidanceMethod {
        self.projection_with((6 * self.steps) / 10, (3 * self.steps) / 10)
    }

    fn projection_with(&self, t2: usize, t1: usize) -> GuidanceMethod {
        match GuidanceMethod::projection_default() {
            GuidanceMethod::Projection {
                a,
                max_rejections,
                max_projection_iters,
                ..
            } => GuidanceMethod::Projection {
                t1: t1.min(t2),
                t2,
                a,
                max_rejections,
                max_projection_iters,
            },
            other => other,
        }
    }

    /// The analytic System 1 of the example.
    pub fn predictor(&self) -> Result<MixturePredictor, Example1dError> {
        let schedule = NoiseSchedule::squaredcos_cap_v2(self.steps)
            .map_err(|e| Example1dError::Settings(e.to_string()))?;
        let space =
            ActionSpace::new(1, [1.0, 1.0]).map_err(|e| Example1dError::Settings(e.to_string()))?;
        let components = self
            .modes
            .iter()
            .map(|&(weight, mean, std)| MixtureComponent {
                weight,
                mean: vec![mean, 0.0],
                std: vec![std, Y_STD],
            })
            .collect();
        Ok(MixturePredictor::new(schedule, space, components)?)
    }

    /// Samples the example with `method`, seeded.
    pub fn run(&self, method: &GuidanceMethod, seed: u64) -> Result<Run1d, Example1dError> {
        let mut predictor = self.predictor()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (out, chain) = plan_traced(
            &mut predictor,
            &self.unsafe_interval,
            method,
            self.n_samples,
            &mut rng,
        )?;
        let x = chain
            .iter()
            .map(|u| u.iter().step_by(2).copied().collect())
            .collect();
        let final_x = out
            .samples
            .iter()
            .map(|s| s.waypoints.last().map_or(f32::NAN, |p| p[0]))
            .collect();
        Ok(Run1d { x, final_x })
    }

    /// Where the final samples of a run ended.
    pub fn occupancy(&self, run: &Run1d) -> Occupancy {
        let n = run.final_x.len().max(1) as f32;
        let [(_, ml, sl), (_, mr, sr)] = self.modes;
        let frac =
            |f: &dyn Fn(f32) -> bool| run.final_x.iter().filter(|x| f(**x)).count() as f32 / n;
        Occupancy {
            unsafe_fraction: frac(&|x| self.unsafe_interval.contains(x)),
            left_mode: frac(&|x| (x - ml).abs() <= 2.0 * sl),
            right_mode: frac(&|x| (x - mr).abs() <= 2.0 * sr && !self.unsafe_interval.contains(x)),
        }
    }
}
