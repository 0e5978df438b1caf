//! An analytic noise predictor: the exact `eps` of a Gaussian-mixture target.
//!
//! Target over normalised samples `u` in `R^D`:
//! `p_0(u) = sum_j pi_j N(u; mu_j, diag(s_j^2))`. Forward noising
//! `u_k = sqrt(abar_k) u_0 + sqrt(1 - abar_k) eps` keeps it a mixture,
//! `p_k(u) = sum_j pi_j N(u; sqrt(abar_k) mu_j, diag(v_jk))`, `v_jk = abar_k s_j^2 + 1 - abar_k`,
//! whose score is `grad log p_k(u) = -sum_j r_j(u) (u - sqrt(abar_k) mu_j) / v_jk`
//! (`r_j` the posterior responsibilities). The minimiser of the training loss
//! `E ||eps - eps_theta(u_k, k)||^2` is `E[eps | u_k] = -sqrt(1 - abar_k) grad log p_k(u_k)`:
//!
//! ```text
//! eps(u, k) = sqrt(1 - abar_k) * sum_j r_j(u) (u - sqrt(abar_k) mu_j) / v_jk
//! r_j(u) ∝ pi_j prod_d v_jkd^{-1/2} exp(-(u_d - sqrt(abar_k) mu_jd)^2 / (2 v_jkd))
//! ```
//!
//! so [`MixturePredictor`] is a "perfectly trained" System 1 for tests, benchmarks and
//! the 1-D example, with the same interface as the ONNX model.

use thiserror::Error;

use super::{ActionSpace, NoisePredictor, NoiseSchedule};

/// Errors of the analytic predictor (construction or a call with bad buffers).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MixtureError {
    /// No components.
    #[error("a mixture needs at least one component")]
    Empty,
    /// A component whose mean or std has the wrong length.
    #[error("component {index}: mean and std must have {dim} numbers, got {mean} and {std}")]
    Dimension {
        index: usize,
        dim: usize,
        mean: usize,
        std: usize,
    },
    /// A weight that is not finite and positive, or a mean/std that is not finite
    /// (std must also be >= 0).
    #[error("component {index}: {what} must be finite{extra}")]
    Value {
        index: usize,
        what: &'static str,
        extra: &'static str,
    },
    /// Buffers whose length is not `n * dim`.
    #[error("buffers must hold {expected} numbers ({n} samples x {dim}), got x={x}, out={out}")]
    Buffer {
        expected: usize,
        n: usize,
        dim: usize,
        x: usize,
        out: usize,
    },
    /// A timestep outside the schedule.
    #[error("timestep {k} outside the schedule of {steps} steps")]
    Timestep { k: usize, steps: usize },
}

/// One Gaussian component with diagonal covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct MixtureComponent {
    /// Mixture weight `pi_j` (> 0; weights are normalised by their sum).
    pub weight: f64,
    /// Mean `mu_j`, `D` numbers (normalised units).
    pub mean: Vec<f32>,
    /// Standard deviation per coordinate `s_j`, `D` numbers (>= 0).
    pub std: Vec<f32>,
}

/// The exact epsilon of a Gaussian mixture under a DDPM schedule.
#[derive(Debug, Clone)]
pub struct MixturePredictor {
    schedule: NoiseSchedule,
    action_space: ActionSpace,
    components: Vec<MixtureComponent>,
    log_weights: Vec<f64>,
    /// Scratch: per component log density / responsibilities.
    scratch: Vec<f64>,
}

impl MixturePredictor {
    /// A predictor of the mixture `components` over samples of `action_space`.
    pub fn new(
        schedule: NoiseSchedule,
        action_space: ActionSpace,
        components: Vec<MixtureComponent>,
    ) -> Result<Self, MixtureError> {
        if components.is_empty() {
            return Err(MixtureError::Empty);
        }
        let dim = action_space.dim();
        for (index, c) in components.iter().enumerate() {
            if c.mean.len() != dim || c.std.len() != dim {
                return Err(MixtureError::Dimension {
                    index,
                    dim,
                    mean: c.mean.len(),
                    std: c.std.len(),
                });
            }
            if !(c.weight.is_finite() && c.weight > 0.0) {
                return Err(MixtureError::Value {
                    index,
                    what: "weight",
                    extra: " and > 0",
                });
            }
            if !c.mean.iter().all(|m| m.is_finite()) {
                return Err(MixtureError::Value {
                    index,
                    what: "mean",
                    extra: "",
                });
            }
            if !c.std.iter().all(|s| s.is_finite() && *s >= 0.0) {
                return Err(MixtureError::Value {
                    index,
                    what: "std",
                    extra: " and >= 0",
                });
            }
        }
        let total: f64 = components.iter().map(|c| c.weight).sum();
        let log_weights = components.iter().map(|c| (c.weight / total).ln()).collect();
        let scratch = vec![0.0; components.len()];
        Ok(Self {
            schedule,
            action_space,
            components,
            log_weights,
            scratch,
        })
    }

    /// A mixture whose component means are given as waypoint trajectories in metres
    /// (normalised through `action_space`), each with an isotropic std in normalised
    /// units: `(weight, waypoints, std)`.
    pub fn from_trajectories(
        schedule: NoiseSchedule,
        action_space: ActionSpace,
        modes: &[(f64, Vec<[f32; 2]>, f32)],
    ) -> Result<Self, MixtureError> {
        let dim = action_space.dim();
        let mut components = Vec::with_capacity(modes.len());
        for (index, (weight, waypoints, std)) in modes.iter().enumerate() {
            if waypoints.len() != action_space.horizon() {
                return Err(MixtureError::Dimension {
                    index,
                    dim,
                    mean: 2 * waypoints.len(),
                    std: dim,
                });
            }
            let mut mean = vec![0.0; dim];
            action_space.normalise(waypoints, &mut mean);
            components.push(MixtureComponent {
                weight: *weight,
                mean,
                std: vec![*std; dim],
            });
        }
        Self::new(schedule, action_space, components)
    }

    /// The mixture's components.
    pub fn components(&self) -> &[MixtureComponent] {
        &self.components
    }

    /// Exact `eps` of one sample `u` at scheduler timestep `k`, written to `out`.
    fn eps_one(&mut self, u: &[f32], k: usize, out: &mut [f32]) {
        let abar = self.schedule.alpha_bar(k);
        let sa = abar.sqrt();
        let s1 = (1.0 - abar).sqrt();
        // Log densities (up to the common constant).
        for (j, c) in self.components.iter().enumerate() {
            let mut l = self.log_weights[j];
            for ((&x, &m), &s) in u.iter().zip(&c.mean).zip(&c.std) {
                let v = abar * f64::from(s) * f64::from(s) + 1.0 - abar;
                let d = f64::from(x) - sa * f64::from(m);
                l -= 0.5 * (d * d / v + v.ln());
            }
            self.scratch[j] = l;
        }
        let max = self
            .scratch
            .iter()
            .copied()
            .fold(f64::NEG_INFINITY, f64::max);
        let mut z = 0.0;
        for l in &mut self.scratch {
            *l = (*l - max).exp();
            z += *l;
        }
        for (d, o) in out.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (j, c) in self.components.iter().enumerate() {
                let s = f64::from(c.std[d]);
                let v = abar * s * s + 1.0 - abar;
                acc += self.scratch[j] * (f64::from(u[d]) - sa * f64::from(c.mean[d])) / v;
            }
            *o = (s1 * acc / z) as f32;
        }
    }
}

impl NoisePredictor for MixturePredictor {
    type Error = MixtureError;

    fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn action_space(&self) -> &ActionSpace {
        &self.action_space
    }

    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), MixtureError> {
        let dim = self.action_space.dim();
        let expected = n * dim;
        if x.len() != expected || out.len() != expected {
            return Err(MixtureError::Buffer {
                expected,
                n,
                dim,
                x: x.len(),
                out: out.len(),
            });
        }
        if k >= self.schedule.steps() {
            return Err(MixtureError::Timestep {
                k,
                steps: self.schedule.steps(),
            });
        }
        for (u, o) in x.chunks_exact(dim).zip(out.chunks_exact_mut(dim)) {
            self.eps_one(u, k, o);
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn space(h: usize) -> ActionSpace {
        ActionSpace::new(h, [1.0, 1.0]).unwrap()
    }

    #[test]
    fn eps_is_minus_scaled_score_by_finite_differences() {
        let sched = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        let comps = vec![
            MixtureComponent {
                weight: 1.0,
                mean: vec![0.5, -0.2],
                std: vec![0.1, 0.3],
            },
            MixtureComponent {
                weight: 2.0,
                mean: vec![-0.4, 0.6],
                std: vec![0.2, 0.2],
            },
        ];
        let mut p = MixturePredictor::new(sched.clone(), space(1), comps.clone()).unwrap();
        let logp = |u: [f64; 2], k: usize| {
            let ab = sched.alpha_bar(k);
            let mut tot = 0.0;
            for c in &comps {
                let mut d = c.weight / 3.0;
                for i in 0..2 {
                    let v = ab * (c.std[i] as f64).powi(2) + 1.0 - ab;
                    let m = ab.sqrt() * c.mean[i] as f64;
                    d *= (-(u[i] - m).powi(2) / (2.0 * v)).exp()
                        / (2.0 * std::f64::consts::PI * v).sqrt();
                }
                tot += d;
            }
            tot.ln()
        };
        for k in 0..10 {
            let u = [0.1f32, 0.2f32];
            let mut eps = [0.0f32; 2];
            p.predict_noise(&u, 1, k, &mut eps).unwrap();
            for i in 0..2 {
                let h = 1e-5;
                let mut up = [u[0] as f64, u[1] as f64];
                let mut um = up;
                up[i] += h;
                um[i] -= h;
                let score = (logp(up, k) - logp(um, k)) / (2.0 * h);
                let want = -(1.0 - sched.alpha_bar(k)).sqrt() * score;
                assert!(
                    (eps[i] as f64 - want).abs() < 1e-3,
                    "k={k} i={i}: {} vs {want}",
                    eps[i]
                );
            }
        }
    }

    #[test]
    fn ddpm_with_exact_eps_reproduces_a_gaussian_target() {
        // Single component: the reverse chain with the exact eps lands near N(mu, s^2)
        // when the steps are fine (T = 100). With T = 10 the ancestral sampler
        // under-disperses a narrow target (the last step returns E[x0 | x1], whose std
        // is about 0.1 here): a property of 10-step DDPM, not of the predictor.
        let steps = 100;
        let sched = NoiseSchedule::squaredcos_cap_v2(steps).unwrap();
        let comps = vec![MixtureComponent {
            weight: 1.0,
            mean: vec![0.4, -0.3],
            std: vec![0.15, 0.15],
        }];
        let mut p = MixturePredictor::new(sched.clone(), space(1), comps).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = 4000;
        let mut x: Vec<f32> = (0..2 * n)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        let mut eps = vec![0.0; 2 * n];
        let mut next = vec![0.0; 2 * n];
        for k in (0..steps).rev() {
            p.predict_noise(&x, n, k, &mut eps).unwrap();
            let w: Vec<f32> = (0..2 * n)
                .map(|_| StandardNormal.sample(&mut rng))
                .collect();
            sched.step(k, &x, &eps, &w, &mut next);
            std::mem::swap(&mut x, &mut next);
        }
        for (d, (mu, s)) in [(0.4f32, 0.15f32), (-0.3, 0.15)].iter().enumerate() {
            let vals: Vec<f32> = x.iter().skip(d).step_by(2).copied().collect();
            let mean = vals.iter().sum::<f32>() / n as f32;
            let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n as f32;
            assert!((mean - mu).abs() < 0.02, "mean {mean} vs {mu}");
            assert!((var.sqrt() - s).abs() < 0.015, "std {} vs {s}", var.sqrt());
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let sched = NoiseSchedule::squaredcos_cap_v2(10).unwrap();
        assert_eq!(
            MixturePredictor::new(sched.clone(), space(1), vec![]).err(),
            Some(MixtureError::Empty)
        );
        let bad = vec![MixtureComponent {
            weight: f64::NAN,
            mean: vec![0.0; 2],
            std: vec![1.0; 2],
        }];
        assert!(MixturePredictor::new(sched.clone(), space(1), bad).is_err());
        let bad = vec![MixtureComponent {
            weight: 1.0,
            mean: vec![0.0; 3],
            std: vec![1.0; 2],
        }];
        assert!(MixturePredictor::new(sched.clone(), space(1), bad).is_err());
        let ok = vec![MixtureComponent {
            weight: 1.0,
            mean: vec![0.0; 2],
            std: vec![1.0; 2],
        }];
        let mut p = MixturePredictor::new(sched, space(1), ok).unwrap();
        let mut out = [0.0; 2];
        assert!(p.predict_noise(&[0.0; 4], 1, 0, &mut out).is_err());
        assert!(p.predict_noise(&[0.0; 2], 1, 10, &mut out).is_err());
    }
}
