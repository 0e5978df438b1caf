//! The DDPM noise schedule (`squaredcos_cap_v2`) and the reverse (denoising) step.
//!
//! Indexing follows the reference implementation, diffusers' `DDPMScheduler`
//! (`src/diffusers/schedulers/scheduling_ddpm.py`): the scheduler timestep `k` runs
//! `T-1, T-2, ..., 0`; the model is called with `k`; the step at `k` maps the sample
//! `x_k` to `x_{k-1}`, and the sample after the step at `k = 0` is the clean sample.
//! Algorithm 1 of the paper counts diffusion time `t = k + 1` (`t = T` is pure noise,
//! the step at `t` produces `u^{t-1}`, `u^0` is returned); [`crate`] uses the
//! paper's `t` for its thresholds `t1`, `t2`.
//!
//! Formulas (all in `f64`, stored as `f64`; the step itself runs in `f32`):
//! - `f(s) = cos^2(((s/T) + 0.008) / 1.008 * pi/2)` (the continuous cosine schedule),
//! - `beta_k = min(1 - f(k+1) / f(k), 0.999)` for `k = 0..T`,
//! - `alpha_k = 1 - beta_k`, `alpha_bar_k = prod_{j<=k} alpha_j` (diffusers'
//!   `alphas_cumprod`), `alpha_bar_{-1} = 1`,
//! - posterior variance `sigma_k^2 = beta_k (1 - alpha_bar_{k-1}) / (1 - alpha_bar_k)`
//!   (DDPM eq. 7, diffusers' `fixed_small`), no noise added at `k = 0`.
//!
//! The step with `clip_sample` (NoMaD trains and deploys with it):
//! ```text
//! x0   = clip((x_k - sqrt(1 - abar_k) eps) / sqrt(abar_k), -1, 1)
//! mean = sqrt(abar_{k-1}) beta_k / (1 - abar_k) * x0
//!      + sqrt(alpha_k) (1 - abar_{k-1}) / (1 - abar_k) * x_k
//! x_{k-1} = mean + sigma_k w,   w ~ N(0, I)
//! ```
//! Without clipping this is exactly the paper's Algorithm 1, line 5:
//! `x_{k-1} = (x_k - beta_k / sqrt(1 - abar_k) eps) / sqrt(alpha_k) + sigma_k w`.

use thiserror::Error;

/// Largest `beta` of the `squaredcos_cap_v2` schedule (diffusers' `max_beta`).
pub const MAX_BETA: f64 = 0.999;

/// Offset `s` of the cosine schedule (Nichol & Dhariwal 2021, eq. 17): `0.008`.
pub const COSINE_OFFSET: f64 = 0.008;

/// Number of training (and inference) diffusion steps of NoMaD's scheduler: 10.
pub const NOMAD_TRAIN_STEPS: usize = 10;

/// Largest number of diffusion steps this crate accepts (a sanity bound on settings).
pub const MAX_STEPS: usize = 10_000;

/// Errors building a schedule.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScheduleError {
    /// The number of steps is zero or larger than [`MAX_STEPS`].
    #[error("number of diffusion steps must be in 1..={MAX_STEPS}, got {0}")]
    Steps(usize),
    /// A strided sampler was asked for more denoising steps than the model was trained
    /// with, or for none.
    #[error("denoising steps must be in 1..={trained} (the model's training steps), got {got}")]
    Denoising {
        /// The steps asked for.
        got: usize,
        /// The model's training steps `T`.
        trained: usize,
    },
    /// The clip range is not finite and positive.
    #[error("clip_sample range must be finite and > 0, got {0}")]
    ClipRange(f32),
}

/// Coefficients of one reverse step at scheduler timestep `k` (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCoefficients {
    /// `sqrt(abar_k)`.
    pub sqrt_alpha_bar: f32,
    /// `sqrt(1 - abar_k)`.
    pub sqrt_one_minus_alpha_bar: f32,
    /// Coefficient of the clean-sample estimate: `sqrt(abar_{k-1}) beta_k / (1 - abar_k)`.
    pub x0_coeff: f32,
    /// Coefficient of the current sample: `sqrt(alpha_k) (1 - abar_{k-1}) / (1 - abar_k)`.
    pub sample_coeff: f32,
    /// Standard deviation of the added noise, `sigma_k` (0 at `k = 0`).
    pub sigma: f32,
    /// Clip range of the clean-sample estimate (`None`: no clipping).
    pub clip: Option<f32>,
}

impl StepCoefficients {
    /// Posterior mean of one coordinate: the step without its noise term.
    #[inline]
    pub fn mean(&self, x: f32, eps: f32) -> f32 {
        let mut x0 = (x - self.sqrt_one_minus_alpha_bar * eps) / self.sqrt_alpha_bar;
        if let Some(c) = self.clip {
            // `clamp` would pass NaN through; so does this (NaN stays NaN = unsafe).
            x0 = x0.clamp(-c, c);
        }
        self.x0_coeff * x0 + self.sample_coeff * x
    }

    /// Posterior means of a whole sample (`x`, `eps` and `out` of equal length).
    pub fn mean_into(&self, x: &[f32], eps: &[f32], out: &mut [f32]) {
        for ((o, &xi), &ei) in out.iter_mut().zip(x).zip(eps) {
            *o = self.mean(xi, ei);
        }
    }
}

/// A discrete DDPM noise schedule.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    betas: Vec<f64>,
    alphas: Vec<f64>,
    alpha_bars: Vec<f64>,
    clip_sample: Option<f32>,
}

impl NoiseSchedule {
    /// The `squaredcos_cap_v2` schedule with `steps` steps and `clip_sample` in `[-1, 1]`
    /// (diffusers' defaults `clip_sample=True`, `clip_sample_range=1.0`, as NoMaD uses).
    pub fn squaredcos_cap_v2(steps: usize) -> Result<Self, ScheduleError> {
        if steps == 0 || steps > MAX_STEPS {
            return Err(ScheduleError::Steps(steps));
        }
        let abar = |s: f64| {
            let v =
                ((s + COSINE_OFFSET) / (1.0 + COSINE_OFFSET) * std::f64::consts::FRAC_PI_2).cos();
            v * v
        };
        let n = steps as f64;
        let betas: Vec<f64> = (0..steps)
            .map(|i| (1.0 - abar((i + 1) as f64 / n) / abar(i as f64 / n)).min(MAX_BETA))
            .collect();
        Ok(Self::from_betas(betas, Some(1.0)))
    }

    fn from_betas(betas: Vec<f64>, clip_sample: Option<f32>) -> Self {
        let alphas: Vec<f64> = betas.iter().map(|b| 1.0 - b).collect();
        let mut acc = 1.0;
        let alpha_bars = alphas
            .iter()
            .map(|a| {
                acc *= a;
                acc
            })
            .collect();
        Self {
            betas,
            alphas,
            alpha_bars,
            clip_sample,
        }
    }

    /// The same schedule with another clip range for the clean-sample estimate
    /// (`None` turns clipping off).
    pub fn with_clip_sample(mut self, clip: Option<f32>) -> Result<Self, ScheduleError> {
        if let Some(c) = clip
            && !(c.is_finite() && c > 0.0)
        {
            return Err(ScheduleError::ClipRange(c));
        }
        self.clip_sample = clip;
        Ok(self)
    }

    /// Number of diffusion steps `T`.
    pub fn steps(&self) -> usize {
        self.betas.len()
    }

    /// Clip range of the clean-sample estimate.
    pub fn clip_sample(&self) -> Option<f32> {
        self.clip_sample
    }

    /// `beta_k`, `k < T`.
    pub fn beta(&self, k: usize) -> f64 {
        self.betas[k]
    }

    /// All betas, `k = 0..T`.
    pub fn betas(&self) -> &[f64] {
        &self.betas
    }

    /// `alpha_k = 1 - beta_k`.
    pub fn alpha(&self, k: usize) -> f64 {
        self.alphas[k]
    }

    /// `abar_k = prod_{j<=k} alpha_j` (diffusers' `alphas_cumprod[k]`).
    pub fn alpha_bar(&self, k: usize) -> f64 {
        self.alpha_bars[k]
    }

    /// `abar_{k-1}`, with `abar_{-1} = 1`.
    pub fn alpha_bar_prev(&self, k: usize) -> f64 {
        if k == 0 { 1.0 } else { self.alpha_bars[k - 1] }
    }

    /// Posterior variance `sigma_k^2 = beta_k (1 - abar_{k-1}) / (1 - abar_k)`.
    pub fn posterior_variance(&self, k: usize) -> f64 {
        self.betas[k] * (1.0 - self.alpha_bar_prev(k)) / (1.0 - self.alpha_bars[k])
    }

    /// Coefficients of the reverse step at scheduler timestep `k < T`.
    pub fn step_coefficients(&self, k: usize) -> StepCoefficients {
        let abar = self.alpha_bars[k];
        let abar_prev = self.alpha_bar_prev(k);
        let beta = self.betas[k];
        let sigma = if k == 0 {
            0.0
        } else {
            self.posterior_variance(k).max(0.0).sqrt()
        };
        StepCoefficients {
            sqrt_alpha_bar: abar.sqrt() as f32,
            sqrt_one_minus_alpha_bar: (1.0 - abar).sqrt() as f32,
            x0_coeff: (abar_prev.sqrt() * beta / (1.0 - abar)) as f32,
            sample_coeff: (self.alphas[k].sqrt() * (1.0 - abar_prev) / (1.0 - abar)) as f32,
            sigma: sigma as f32,
            clip: self.clip_sample,
        }
    }

    /// The scheduler timesteps of a sampler with `steps <= T` denoising steps, first to
    /// last: "trailing" spacing (Lin et al. 2024, "Common diffusion noise schedules and
    /// sample steps are flawed", table 2; diffusers' `timestep_spacing="trailing"`),
    /// `k_i = round(T - i T / S) - 1` for `i = 0..S`. The first step is always `T - 1`
    /// (the sampler starts from pure noise, as the model was trained), and `S = T` gives
    /// `T-1, ..., 0`, the plain DDPM sampler.
    pub fn timesteps(&self, steps: usize) -> Result<Vec<usize>, ScheduleError> {
        let t = self.steps();
        if steps == 0 || steps > t {
            return Err(ScheduleError::Denoising {
                got: steps,
                trained: t,
            });
        }
        let ratio = t as f64 / steps as f64;
        let mut ks: Vec<usize> = (0..steps)
            .map(|i| ((t as f64 - i as f64 * ratio).round() as usize).saturating_sub(1))
            .collect();
        ks.dedup();
        Ok(ks)
    }

    /// Coefficients of a reverse step from timestep `k` to `prev` (`None`: to the clean
    /// sample), for a strided sampler ([`NoiseSchedule::timesteps`]). It is the DDPM
    /// posterior `q(x_prev | x_k, x0)` of the jump, that is the DDIM step with `eta = 1`
    /// (Song et al. 2021, eq. 16):
    /// `beta' = 1 - abar_k / abar_prev`, `alpha' = 1 - beta'`,
    /// `mean = sqrt(abar_prev) beta' / (1 - abar_k) x0 + sqrt(alpha') (1 - abar_prev) /
    /// (1 - abar_k) x_k`, `sigma^2 = beta' (1 - abar_prev) / (1 - abar_k)`.
    /// With `prev = k - 1` it is [`NoiseSchedule::step_coefficients`] exactly (the same
    /// numbers, bit for bit).
    pub fn step_coefficients_to(&self, k: usize, prev: Option<usize>) -> StepCoefficients {
        if prev == k.checked_sub(1) {
            return self.step_coefficients(k);
        }
        let abar = self.alpha_bars[k];
        let abar_prev = prev.map_or(1.0, |p| self.alpha_bars[p]);
        let beta = 1.0 - abar / abar_prev;
        let alpha = 1.0 - beta;
        let var = beta * (1.0 - abar_prev) / (1.0 - abar);
        StepCoefficients {
            sqrt_alpha_bar: abar.sqrt() as f32,
            sqrt_one_minus_alpha_bar: (1.0 - abar).sqrt() as f32,
            x0_coeff: (abar_prev.sqrt() * beta / (1.0 - abar)) as f32,
            sample_coeff: (alpha.sqrt() * (1.0 - abar_prev) / (1.0 - abar)) as f32,
            sigma: if prev.is_none() {
                0.0
            } else {
                var.max(0.0).sqrt() as f32
            },
            clip: self.clip_sample,
        }
    }

    /// One full reverse step of a sample: `out = mean(x, eps) + sigma_k * w`.
    pub fn step(&self, k: usize, x: &[f32], eps: &[f32], w: &[f32], out: &mut [f32]) {
        let c = self.step_coefficients(k);
        for (((o, &xi), &ei), &wi) in out.iter_mut().zip(x).zip(eps).zip(w) {
            *o = c.mean(xi, ei) + c.sigma * wi;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Betas of diffusers' `DDPMScheduler(num_train_timesteps=10,
    /// beta_schedule="squaredcos_cap_v2")`, i.e. of `betas_for_alpha_bar(10)` in
    /// `src/diffusers/schedulers/scheduling_ddpm.py`, computed independently with
    /// Python 3's `math` module (a line-by-line transcription of that function) and
    /// rounded to 8 decimals.
    const DIFFUSERS_BETAS_T10: [f64; 10] = [
        0.02790726, 0.07549364, 0.12439599, 0.17718953, 0.23728153, 0.30988344, 0.40400314,
        0.53699818, 0.74382937, 0.99900000,
    ];
    /// `alphas_cumprod` of the same scheduler (same source, 8 decimals).
    const DIFFUSERS_ALPHA_BARS_T10: [f64; 10] = [
        0.97209274, 0.89870592, 0.78691051, 0.64747821, 0.49384359, 0.34080964, 0.20312147,
        0.09404561, 0.02409172, 0.00002409,
    ];
    /// Posterior variances `beta_t (1 - abar_{t-1}) / (1 - abar_t)` (same source).
    const DIFFUSERS_POSTERIOR_VAR_T10: [f64; 10] = [
        0.0, 0.02079905, 0.05913279, 0.10710608, 0.16525901, 0.23794263, 0.33419771, 0.47234422,
        0.69051108, 0.97495586,
    ];

    #[test]
    fn betas_match_diffusers_to_6_decimals() {
        let s = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        assert_eq!(s.steps(), 10);
        for k in 0..10 {
            assert!(
                (s.beta(k) - DIFFUSERS_BETAS_T10[k]).abs() < 1e-6,
                "beta_{k}"
            );
            assert!(
                (s.alpha_bar(k) - DIFFUSERS_ALPHA_BARS_T10[k]).abs() < 1e-6,
                "abar_{k}"
            );
            assert!(
                (s.posterior_variance(k) - DIFFUSERS_POSTERIOR_VAR_T10[k]).abs() < 1e-6,
                "sigma^2_{k}"
            );
        }
        // The last beta is capped.
        assert_eq!(s.beta(9), MAX_BETA);
    }

    #[test]
    fn schedule_follows_its_formula_for_other_lengths() {
        for steps in [1usize, 2, 7, 10, 50, 100] {
            let s = NoiseSchedule::squaredcos_cap_v2(steps).unwrap();
            let f = |x: f64| {
                ((x + 0.008) / 1.008 * std::f64::consts::PI / 2.0)
                    .cos()
                    .powi(2)
            };
            let mut acc = 1.0;
            for k in 0..steps {
                let t = steps as f64;
                let b = (1.0 - f((k + 1) as f64 / t) / f(k as f64 / t)).min(0.999);
                assert!((s.beta(k) - b).abs() < 1e-12);
                acc *= 1.0 - b;
                assert!((s.alpha_bar(k) - acc).abs() < 1e-12);
                assert!(s.beta(k) > 0.0 && s.beta(k) <= 0.999);
            }
            // Decreasing alpha_bar.
            for k in 1..steps {
                assert!(s.alpha_bar(k) < s.alpha_bar(k - 1));
            }
        }
    }

    #[test]
    fn bad_settings_are_errors() {
        assert_eq!(
            NoiseSchedule::squaredcos_cap_v2(0),
            Err(ScheduleError::Steps(0))
        );
        assert!(NoiseSchedule::squaredcos_cap_v2(MAX_STEPS + 1).is_err());
        let s = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        assert!(s.clone().with_clip_sample(Some(f32::NAN)).is_err());
        assert!(s.clone().with_clip_sample(Some(0.0)).is_err());
        assert!(s.with_clip_sample(None).is_ok());
    }

    #[test]
    fn unclipped_step_is_algorithm_1_line_5() {
        let s = NoiseSchedule::squaredcos_cap_v2(10)
            .unwrap()
            .with_clip_sample(None)
            .unwrap();
        for k in 0..10 {
            let (x, eps, w) = (0.3f32, -0.7f32, 0.4f32);
            let mut out = [0.0f32];
            s.step(k, &[x], &[eps], &[w], &mut out);
            let (b, a, ab) = (s.beta(k), s.alpha(k), s.alpha_bar(k));
            let sigma = if k == 0 {
                0.0
            } else {
                s.posterior_variance(k).sqrt()
            };
            let want =
                (x as f64 - b / (1.0 - ab).sqrt() * eps as f64) / a.sqrt() + sigma * w as f64;
            assert!(
                (out[0] as f64 - want).abs() < 1e-4,
                "k={k}: {} vs {want}",
                out[0]
            );
        }
    }

    #[test]
    fn clipped_step_clips_the_clean_estimate() {
        let s = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        let c = s.step_coefficients(9);
        // A large eps makes x0 far below -1; the mean then uses x0 = -1.
        let m = c.mean(0.0, 5.0);
        let want = -c.x0_coeff;
        assert!((m - want).abs() < 1e-6);
        // At k = 0 the clean estimate is the output (no noise, x0 coefficient 1).
        let c0 = s.step_coefficients(0);
        assert_eq!(c0.sigma, 0.0);
        assert!((c0.x0_coeff - 1.0).abs() < 1e-6 && c0.sample_coeff.abs() < 1e-6);
        // NaN propagates (never becomes a safe finite value).
        assert!(c.mean(f32::NAN, 0.0).is_nan());
    }

    #[test]
    fn strided_timesteps_are_trailing_and_start_from_pure_noise() {
        let s = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        assert_eq!(s.timesteps(10).unwrap(), (0..10).rev().collect::<Vec<_>>());
        assert_eq!(s.timesteps(5).unwrap(), vec![9, 7, 5, 3, 1]);
        assert_eq!(s.timesteps(3).unwrap(), vec![9, 6, 2]);
        assert_eq!(s.timesteps(2).unwrap(), vec![9, 4]);
        assert_eq!(s.timesteps(1).unwrap(), vec![9]);
        assert_eq!(
            s.timesteps(11),
            Err(ScheduleError::Denoising {
                got: 11,
                trained: 10
            })
        );
        assert!(s.timesteps(0).is_err());
    }

    #[test]
    fn a_strided_step_is_ddim_with_eta_one() {
        let s = NoiseSchedule::squaredcos_cap_v2(10)
            .unwrap()
            .with_clip_sample(None)
            .unwrap();
        // Adjacent steps: the plain DDPM coefficients, bit for bit.
        for k in 0..10 {
            assert_eq!(
                s.step_coefficients_to(k, k.checked_sub(1)),
                s.step_coefficients(k)
            );
        }
        // A jump: DDIM's update (Song et al. 2021, eq. 12) with
        // sigma = eta sqrt((1 - abar_prev) / (1 - abar)) sqrt(1 - abar / abar_prev), eta = 1,
        // written independently of the posterior form used by the sampler.
        for (k, prev) in [
            (9usize, Some(6usize)),
            (6, Some(2)),
            (9, Some(4)),
            (4, None),
        ] {
            let c = s.step_coefficients_to(k, prev);
            let abar = s.alpha_bar(k);
            let abar_prev = prev.map_or(1.0, |p| s.alpha_bar(p));
            let sigma = ((1.0 - abar_prev) / (1.0 - abar)).sqrt() * (1.0 - abar / abar_prev).sqrt();
            assert!(
                (c.sigma as f64 - sigma).abs() < 1e-6,
                "sigma at {k}->{prev:?}"
            );
            for (x, eps) in [(0.3f64, -0.7f64), (-1.2, 0.4), (0.05, 1.9)] {
                let x0 = (x - (1.0 - abar).sqrt() * eps) / abar.sqrt();
                let ddim =
                    abar_prev.sqrt() * x0 + (1.0 - abar_prev - sigma * sigma).max(0.0).sqrt() * eps;
                let got = c.mean(x as f32, eps as f32) as f64;
                // An f32 step against an f64 reference: relative tolerance.
                assert!(
                    (got - ddim).abs() < 1e-5 * ddim.abs().max(1.0),
                    "{k}->{prev:?}: {got} against {ddim}"
                );
            }
        }
        // The last jump lands on the clean estimate, without noise.
        let last = s.step_coefficients_to(2, None);
        assert_eq!(last.sigma, 0.0);
        assert!((last.x0_coeff - 1.0).abs() < 1e-6 && last.sample_coeff.abs() < 1e-6);
    }
}
