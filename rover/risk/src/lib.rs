//! System 2: physics-based risk of traversal on an egocentric 2.5D elevation map.
//!
//! - [`elevation_map`]: the rolling 2.5D map (mean and variance per cell);
//! - [`fusion`]: range returns (sensor frame, with the sensor's attitude) placed with the
//!   pose estimate and fused into the map, with process noise and the footprint prior;
//! - [`keep_out`]: keep-out zones applied to the dilated map as never safe;
//! - [`constraint`]: the seam to the sampler ([`constraint::RiskConstraint`]).
//!
//! The reference is STEP (Dixit, Fan, Otsu, Dey, Agha-Mohammadi, Burdick, "STEP:
//! Stochastic traversability evaluation and planning for risk-aware off-road navigation;
//! results from the DARPA Subterranean Challenge", arXiv:2303.01614, 2023), as used by the
//! risk-guided diffusion paper (its eqs. 3-4):
//! - [`cost`]: per-cell traversability cost as a Gaussian random variable from the map's
//!   height mean and variance (step, slope, roughness, negative obstacles, unknown cells),
//!   normalised by a [`RoverCapability`];
//! - [`cvar`]: CVaR_alpha (eq. 3), closed form for a Gaussian and a sample estimator;
//! - [`risk_map`]: per-cell CVaR, the safe set `CVaR <= gamma` (eq. 4) and the
//!   footprint-dilated CVaR map;
//! - [`trajectory`]: `c_risk(u)` of rover-frame trajectories, exact and smooth with its
//!   gradient, as a [`crate::constraint::RiskConstraint`].
//!
//! Every formula and constant is in the module docs and in `docs/risk.md`.

pub mod constraint;
pub mod cost;
pub mod cvar;
pub mod elevation_map;
pub mod fusion;
pub mod keep_out;
pub mod num;
pub mod risk_map;
pub mod testing;
pub mod trajectory;

#[cfg(test)]
mod tests;

pub use cost::{CostModel, CostWeights, RoverCapability};
pub use cvar::{CvarError, gaussian_cvar, gaussian_cvar_factor, sample_cvar};
pub use elevation_map::{ElevationMap, ElevationMapConfig};
pub use fusion::{FusionConfig, fuse_scan};
pub use risk_map::{RiskMap, RiskParams, safe_set, within};
pub use trajectory::{DEFAULT_TEMPERATURE, TrajectoryRisk};

use thiserror::Error;

/// Errors of System 2.
#[derive(Debug, Error, PartialEq)]
pub enum RiskError {
    #[error("risk setting `{field}` is invalid: {reason}")]
    InvalidSetting {
        field: &'static str,
        reason: &'static str,
    },
    #[error(transparent)]
    Cvar(#[from] CvarError),
}

impl RiskError {
    pub(crate) fn invalid(field: &'static str, reason: &'static str) -> Self {
        Self::InvalidSetting { field, reason }
    }
}
