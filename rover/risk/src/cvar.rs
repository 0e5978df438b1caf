//! Conditional value at risk (the paper's eq. 3):
//! `CVaR_alpha(R) = inf_z E[z + (R - z)_+ / (1 - alpha)]`, `alpha in (0, 1]`,
//! the mean of the worst `(1 - alpha)` tail of the cost `R`.
//!
//! - [`gaussian_cvar`]: closed form for `R ~ N(mu, s^2)`:
//!   `CVaR_alpha = mu + s * phi(Phi^-1(alpha)) / (1 - alpha)`, with `phi`, `Phi` the
//!   standard normal density and distribution function (`Phi^-1` from statrs).
//!   `alpha = 1` is the worst case: `+inf` when `s > 0`, `mu` when `s = 0`.
//!   As `alpha -> 0` it tends to the mean `mu`.
//! - [`sample_cvar`]: the Rockafellar-Uryasev estimator on samples: with `z` the
//!   empirical `alpha`-quantile (value at risk),
//!   `CVaR = z + sum_i (r_i - z)_+ / ((1 - alpha) n)`; `alpha = 1` gives the sample maximum.

use statrs::function::erf::erfc_inv;
use thiserror::Error;

/// Errors of the CVaR functions.
#[derive(Debug, Error, PartialEq)]
pub enum CvarError {
    #[error("risk level alpha = {0} is outside (0, 1]")]
    AlphaOutOfRange(f64),
    #[error("no samples to estimate CVaR from")]
    NoSamples,
    #[error("sample {index} is not finite ({value})")]
    NonFiniteSample { index: usize, value: f64 },
}

/// Checks `alpha in (0, 1]`.
pub fn check_alpha(alpha: f64) -> Result<(), CvarError> {
    if alpha > 0.0 && alpha <= 1.0 {
        Ok(())
    } else {
        Err(CvarError::AlphaOutOfRange(alpha))
    }
}

/// Standard normal quantile `Phi^-1(p) = -sqrt(2) erfc^-1(2 p)`, `p in (0, 1)`.
pub fn normal_quantile(p: f64) -> f64 {
    -std::f64::consts::SQRT_2 * erfc_inv(2.0 * p)
}

/// Standard normal density `phi(x) = exp(-x^2 / 2) / sqrt(2 pi)`.
pub fn normal_pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// The Gaussian CVaR factor `kappa(alpha) = phi(Phi^-1(alpha)) / (1 - alpha)`, so that
/// `CVaR_alpha(N(mu, s^2)) = mu + s kappa(alpha)`. `kappa(1) = +inf`; `kappa` is
/// increasing in alpha and tends to 0 as alpha -> 0. Known values: `kappa(0.5) = 0.7979`,
/// `kappa(0.9) = 1.7550`, `kappa(0.99) = 2.6652`.
pub fn gaussian_cvar_factor(alpha: f64) -> Result<f64, CvarError> {
    check_alpha(alpha)?;
    if alpha == 1.0 {
        return Ok(f64::INFINITY);
    }
    let tail = 1.0 - alpha;
    // Upper-tail quantile computed from the tail mass directly (no cancellation near 1):
    // Phi^-1(alpha) = sqrt(2) erfc^-1(2 (1 - alpha)).
    let q = std::f64::consts::SQRT_2 * erfc_inv(2.0 * tail);
    Ok(normal_pdf(q) / tail)
}

/// Closed-form CVaR of a Gaussian cost `N(mu, s^2)` (`s = std_dev >= 0`).
/// At `alpha = 1`: `+inf` if `s > 0`, else `mu`.
pub fn gaussian_cvar(mu: f64, std_dev: f64, alpha: f64) -> Result<f64, CvarError> {
    let k = gaussian_cvar_factor(alpha)?;
    if std_dev == 0.0 {
        return Ok(mu);
    }
    Ok(mu + std_dev.abs() * k)
}

/// Rockafellar-Uryasev CVaR estimate from samples (any distribution). Sorts a copy.
/// With `n` samples sorted ascending and `z = r_(ceil(alpha n))` (1-based; the empirical
/// alpha-quantile), returns `z + sum (r_i - z)_+ / ((1 - alpha) n)`; at `alpha = 1` the
/// maximum.
pub fn sample_cvar(samples: &[f64], alpha: f64) -> Result<f64, CvarError> {
    check_alpha(alpha)?;
    if samples.is_empty() {
        return Err(CvarError::NoSamples);
    }
    if let Some((index, &value)) = samples.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(CvarError::NonFiniteSample { index, value });
    }
    let mut s = samples.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if alpha == 1.0 {
        return Ok(s[n - 1]);
    }
    let k = ((alpha * n as f64).ceil() as usize).clamp(1, n);
    let z = s[k - 1];
    let excess: f64 = s[k..].iter().map(|r| r - z).sum();
    Ok(z + excess / ((1.0 - alpha) * n as f64))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn known_standard_normal_values() {
        // phi(0)/0.5 = 0.79788; alpha 0.9: phi(1.28155)/0.1 = 1.75498;
        // alpha 0.99: phi(2.32635)/0.01 = 2.66521.
        for (alpha, want) in [(0.5, 0.797_885), (0.9, 1.754_983), (0.99, 2.665_214)] {
            let got = gaussian_cvar(0.0, 1.0, alpha).unwrap();
            assert!((got - want).abs() < 1e-5, "alpha {alpha}: {got} vs {want}");
        }
        assert!((normal_quantile(0.975) - 1.959_964).abs() < 1e-5);
    }

    #[test]
    fn closed_form_matches_rockafellar_uryasev_sampling() {
        // 200k samples of N(0.3, 0.2^2); the estimator's standard error at alpha 0.99 is
        // about s * sqrt(var of the tail / (n (1-alpha))) ~ 0.2 * 0.45 / sqrt(2000) ~ 0.002;
        // tolerance 0.01 (about 5 standard errors), 0.005 for alpha <= 0.9.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let d = Normal::new(0.3, 0.2).unwrap();
        let xs: Vec<f64> = (0..200_000).map(|_| d.sample(&mut rng)).collect();
        for (alpha, tol) in [(0.1, 0.005), (0.5, 0.005), (0.9, 0.005), (0.99, 0.01)] {
            let exact = gaussian_cvar(0.3, 0.2, alpha).unwrap();
            let est = sample_cvar(&xs, alpha).unwrap();
            assert!((exact - est).abs() < tol, "alpha {alpha}: {exact} vs {est}");
        }
        let max = xs.iter().cloned().fold(f64::MIN, f64::max);
        assert_eq!(sample_cvar(&xs, 1.0).unwrap(), max);
    }

    #[test]
    fn monotone_non_decreasing_in_alpha() {
        let xs: Vec<f64> = (0..1000).map(|i| ((i * 37) % 101) as f64 * 0.01).collect();
        let mut prev_g = f64::NEG_INFINITY;
        let mut prev_s = f64::NEG_INFINITY;
        for k in 1..=1000 {
            let a = k as f64 / 1000.0;
            let g = gaussian_cvar(0.2, 0.1, a).unwrap();
            let s = sample_cvar(&xs, a).unwrap();
            assert!(g >= prev_g - 1e-12, "gaussian not monotone at {a}");
            assert!(s >= prev_s - 1e-12, "sample not monotone at {a}");
            prev_g = g;
            prev_s = s;
        }
        assert_eq!(prev_g, f64::INFINITY);
    }

    #[test]
    fn limits_and_errors() {
        assert_eq!(gaussian_cvar(0.5, 0.0, 1.0).unwrap(), 0.5);
        assert_eq!(gaussian_cvar(0.5, 0.1, 1.0).unwrap(), f64::INFINITY);
        assert!((gaussian_cvar(0.5, 0.1, 1e-9).unwrap() - 0.5).abs() < 1e-6);
        let near_one = gaussian_cvar_factor(1.0 - 1e-12).unwrap();
        assert!(near_one.is_finite() && near_one > 7.0, "{near_one}");
        assert_eq!(
            gaussian_cvar(0.0, 1.0, 0.0),
            Err(CvarError::AlphaOutOfRange(0.0))
        );
        assert!(gaussian_cvar(0.0, 1.0, 1.5).is_err());
        assert!(gaussian_cvar(0.0, 1.0, f64::NAN).is_err());
        assert_eq!(sample_cvar(&[], 0.5), Err(CvarError::NoSamples));
        assert!(matches!(
            sample_cvar(&[1.0, f64::NAN], 0.5),
            Err(CvarError::NonFiniteSample { index: 1, .. })
        ));
    }
}
