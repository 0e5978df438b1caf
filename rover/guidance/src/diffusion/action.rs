//! The action space of System 1: `H` waypoints as normalised 2-D deltas.
//!
//! A sample `u` is `H x 2` numbers, row-major (`u[2h]` = x, `u[2h+1]` = y of waypoint
//! `h`). The model works on normalised deltas
//!
//! ```text
//! u_h = delta_h / scale          (per axis, delta_h = p_h - p_{h-1}, p_{-1} = 0)
//! p_h = sum_{j<=h} scale * u_j   (rover frame at planning time, metres, x forward, y left)
//! ```
//!
//! Deviation from NoMaD, on purpose: NoMaD normalises deltas affinely (min-max to
//! `[-1, 1]`), so its `u = 0` is the middle of the training range, not "stand still".
//! This crate uses a *symmetric linear* normalisation (no offset), so `u = 0` is exactly
//! the stationary action and Algorithm 1's small-action projection `u <- (1-a) u`
//! shrinks every delta (and so every waypoint) by the same factor towards the start.
//! The model this crate ships must be trained with the same normalisation.
//!
//! Gradients: for a function `c(p_0..p_{H-1})` of the waypoints, the chain rule through
//! the cumulative sum gives `dc/du_j = scale * sum_{h>=j} dc/dp_h` (the transpose of the
//! Jacobian `dp/du`, a reverse cumulative sum): [`ActionSpace::pullback`].

use thiserror::Error;

/// NoMaD's horizon: 8 waypoints.
pub const NOMAD_HORIZON: usize = 8;

/// Largest horizon accepted (a sanity bound on settings).
pub const MAX_HORIZON: usize = 256;

/// Errors building an action space.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ActionSpaceError {
    /// Horizon zero or above [`MAX_HORIZON`].
    #[error("horizon must be in 1..={MAX_HORIZON} waypoints, got {0}")]
    Horizon(usize),
    /// A scale that is not finite and positive.
    #[error("normalisation scale must be finite and > 0 metres per unit, got {0:?}")]
    Scale([f32; 2]),
}

/// `H` waypoints, normalised deltas with a per-axis scale in metres per unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionSpace {
    horizon: usize,
    scale: [f32; 2],
}

impl ActionSpace {
    /// An action space of `horizon` waypoints, `u = delta / scale` per axis.
    pub fn new(horizon: usize, scale: [f32; 2]) -> Result<Self, ActionSpaceError> {
        if horizon == 0 || horizon > MAX_HORIZON {
            return Err(ActionSpaceError::Horizon(horizon));
        }
        if !scale.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(ActionSpaceError::Scale(scale));
        }
        Ok(Self { horizon, scale })
    }

    /// Number of waypoints `H`.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Metres per normalised unit, per axis.
    pub fn scale(&self) -> [f32; 2] {
        self.scale
    }

    /// Numbers per sample, `2 H`.
    pub fn dim(&self) -> usize {
        2 * self.horizon
    }

    /// Waypoints (metres) of one normalised sample `u` (length `2 H`), written to `out`
    /// (length `H`): the cumulative sum of the scaled deltas.
    pub fn waypoints_into(&self, u: &[f32], out: &mut [[f32; 2]]) {
        let mut p = [0.0f32; 2];
        for (o, d) in out.iter_mut().zip(u.chunks_exact(2)) {
            p[0] += self.scale[0] * d[0];
            p[1] += self.scale[1] * d[1];
            *o = p;
        }
    }

    /// Waypoints of one normalised sample, as a new vector.
    pub fn waypoints(&self, u: &[f32]) -> Vec<[f32; 2]> {
        let mut out = vec![[0.0; 2]; self.horizon];
        self.waypoints_into(u, &mut out);
        out
    }

    /// The normalised sample of `H` waypoints (inverse of [`ActionSpace::waypoints`]).
    pub fn normalise(&self, waypoints: &[[f32; 2]], u: &mut [f32]) {
        let mut prev = [0.0f32; 2];
        for (d, p) in u.chunks_exact_mut(2).zip(waypoints) {
            d[0] = (p[0] - prev[0]) / self.scale[0];
            d[1] = (p[1] - prev[1]) / self.scale[1];
            prev = *p;
        }
    }

    /// Chain rule from waypoint space to normalised space: given `dc/dp_h`, writes
    /// `dc/du_j = scale * sum_{h>=j} dc/dp_h` into `grad_u` (length `2 H`).
    pub fn pullback(&self, grad_waypoints: &[[f32; 2]], grad_u: &mut [f32]) {
        let mut acc = [0.0f32; 2];
        for (g, d) in grad_waypoints.iter().zip(grad_u.chunks_exact_mut(2)).rev() {
            acc[0] += g[0];
            acc[1] += g[1];
            d[0] = self.scale[0] * acc[0];
            d[1] = self.scale[1] * acc[1];
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn zero_is_stationary_and_shrinking_scales_waypoints() {
        let a = ActionSpace::new(4, [0.2, 0.1]).unwrap();
        assert!(a.waypoints(&[0.0; 8]).iter().all(|p| *p == [0.0, 0.0]));
        let u = [1.0, 0.5, -0.3, 0.2, 0.7, -1.0, 0.1, 0.1];
        let p = a.waypoints(&u);
        let shrunk: Vec<f32> = u.iter().map(|x| 0.7 * x).collect();
        let q = a.waypoints(&shrunk);
        for (p, q) in p.iter().zip(&q) {
            assert!((0.7 * p[0] - q[0]).abs() < 1e-6 && (0.7 * p[1] - q[1]).abs() < 1e-6);
        }
        assert!((p[0][0] - 0.2).abs() < 1e-6 && (p[1][0] - 0.14).abs() < 1e-6);
        let mut back = [0.0; 8];
        a.normalise(&p, &mut back);
        for (x, y) in back.iter().zip(&u) {
            assert!((x - y).abs() < 1e-5);
        }
    }

    #[test]
    fn pullback_matches_finite_differences() {
        let a = ActionSpace::new(5, [0.3, 0.25]).unwrap();
        // c(p) = sum_h w_h . p_h + 0.5 |p_4|^2
        let w = [
            [0.1, -0.2],
            [0.3, 0.0],
            [-0.5, 0.4],
            [0.2, 0.2],
            [1.0, -1.0],
        ];
        let c = |u: &[f32]| {
            let p = a.waypoints(u);
            let lin: f32 = p
                .iter()
                .zip(&w)
                .map(|(p, w)| p[0] * w[0] + p[1] * w[1])
                .sum();
            lin + 0.5 * (p[4][0] * p[4][0] + p[4][1] * p[4][1])
        };
        let u = [0.5, -0.1, 0.2, 0.3, -0.4, 0.9, 0.0, 0.1, 0.6, -0.6];
        let p = a.waypoints(&u);
        let mut gp = w;
        gp[4][0] += p[4][0];
        gp[4][1] += p[4][1];
        let mut gu = [0.0; 10];
        a.pullback(&gp, &mut gu);
        for i in 0..10 {
            let mut up = u;
            let mut um = u;
            up[i] += 1e-3;
            um[i] -= 1e-3;
            let fd = (c(&up) - c(&um)) / 2e-3;
            assert!(
                (fd - gu[i]).abs() < 1e-3,
                "component {i}: {fd} vs {}",
                gu[i]
            );
        }
    }

    #[test]
    fn bad_settings_are_errors() {
        assert_eq!(
            ActionSpace::new(0, [1.0, 1.0]),
            Err(ActionSpaceError::Horizon(0))
        );
        assert!(ActionSpace::new(8, [0.0, 1.0]).is_err());
        assert!(ActionSpace::new(8, [f32::NAN, 1.0]).is_err());
        assert!(ActionSpace::new(8, [1.0, f32::INFINITY]).is_err());
    }
}
