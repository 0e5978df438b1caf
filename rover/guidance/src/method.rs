//! The guidance setting: how System 2 is combined with System 1 (one of four).

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Default `t2` of the projection: rejection sampling for `t > 6` (of `T = 10`).
pub const DEFAULT_T2: usize = 6;
/// Default `t1`: previous projection for `3 < t <= 6`, small-action projection for `t <= 3`.
pub const DEFAULT_T1: usize = 3;
/// Default projection step `a` (called `alpha` in Algorithm 1): `0.3`.
pub const DEFAULT_A: f32 = 0.3;
/// Default bound on redraws of `w` per sample and step: 20.
pub const DEFAULT_MAX_REJECTIONS: u32 = 20;
/// Default bound on projection iterations per sample, step and kind: 30
/// (`0.7^30 = 2.3e-5`: the projected sample is then within 2.3e-5 of its target).
pub const DEFAULT_MAX_PROJECTION_ITERS: u32 = 30;
/// Largest accepted `t1`, `t2` (a sanity bound; `t >= T` simply never happens).
pub const MAX_THRESHOLD: usize = 10_000;
/// Largest accepted iteration bound (keeps a plan's worst case bounded in time).
pub const MAX_ITERATION_BOUND: u32 = 10_000;
/// Largest accepted classifier weight `eta`.
pub const MAX_ETA: f32 = 1.0e6;

/// How the sampler combines System 1 (diffusion policy) with System 2 (risk).
///
/// Serialised with a `method` tag, e.g. `{"method":"classifier","eta":2.0}`,
/// `{"method":"projection"}` (defaults) or
/// `{"method":"projection","t1":3,"t2":6,"a":0.3,"max_rejections":20,"max_projection_iters":30}`.
/// Unknown fields are refused.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "method", rename_all = "snake_case", deny_unknown_fields)]
pub enum GuidanceMethod {
    /// Plain DDPM sampling ("vanilla NoMaD").
    None,
    /// Classifier-like risk guidance (eq. 6): `eps = eps_theta + eta * grad_u c_smooth(u)`.
    Classifier {
        /// Guidance weight `eta >= 0` (normalised units of eps per unit of risk gradient).
        eta: f32,
    },
    /// Unguided sampling, then each trajectory is truncated before its first unsafe
    /// waypoint (the paper's appendix baseline).
    Filter,
    /// Algorithm 1: rejection sampling (`t > t2`), previous projection (`t1 < t <= t2`),
    /// small-action projection (`t <= t1`), bounded, with fallbacks.
    Projection {
        /// Below or at this diffusion time: small-action projection.
        #[serde(default = "default_t1")]
        t1: usize,
        /// Above this diffusion time: rejection sampling.
        #[serde(default = "default_t2")]
        t2: usize,
        /// Projection step `a` in `(0, 1]`.
        #[serde(default = "default_a")]
        a: f32,
        /// Redraws of `w` per sample and step before falling back.
        #[serde(default = "default_max_rejections")]
        max_rejections: u32,
        /// Iterations per projection kind, sample and step before falling back.
        #[serde(default = "default_max_projection_iters")]
        max_projection_iters: u32,
    },
}

fn default_t1() -> usize {
    DEFAULT_T1
}
fn default_t2() -> usize {
    DEFAULT_T2
}
fn default_a() -> f32 {
    DEFAULT_A
}
fn default_max_rejections() -> u32 {
    DEFAULT_MAX_REJECTIONS
}
fn default_max_projection_iters() -> u32 {
    DEFAULT_MAX_PROJECTION_ITERS
}

/// A guidance setting that cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GuidanceConfigError {
    /// `eta` not finite, negative or above [`MAX_ETA`].
    #[error("classifier eta must be finite and in [0, {MAX_ETA}], got {0}")]
    Eta(f32),
    /// `a` not finite or outside `(0, 1]`.
    #[error("projection step a must be finite and in (0, 1], got {0}")]
    ProjectionStep(f32),
    /// `t1 > t2`.
    #[error("projection thresholds need t1 <= t2, got t1={t1}, t2={t2}")]
    ThresholdOrder { t1: usize, t2: usize },
    /// A threshold above [`MAX_THRESHOLD`].
    #[error("projection threshold {name}={value} above {MAX_THRESHOLD}")]
    Threshold { name: &'static str, value: usize },
    /// An iteration bound above [`MAX_ITERATION_BOUND`] (or zero projection iterations).
    #[error("{name} must be in {min}..={MAX_ITERATION_BOUND}, got {value}")]
    Bound {
        name: &'static str,
        min: u32,
        value: u32,
    },
}

impl Default for GuidanceMethod {
    /// The paper's method: [`GuidanceMethod::projection_default`].
    fn default() -> Self {
        Self::projection_default()
    }
}

impl GuidanceMethod {
    /// Projection with the documented defaults (`t1 = 3`, `t2 = 6`, `a = 0.3`,
    /// 20 rejections, 30 projection iterations).
    pub const fn projection_default() -> Self {
        Self::Projection {
            t1: DEFAULT_T1,
            t2: DEFAULT_T2,
            a: DEFAULT_A,
            max_rejections: DEFAULT_MAX_REJECTIONS,
            max_projection_iters: DEFAULT_MAX_PROJECTION_ITERS,
        }
    }

    /// Whether the method guarantees `c_risk <= gamma` for what it marks safe (the filter
    /// and projection). Without guidance and with classifier guidance nothing is
    /// guaranteed: the executive admits every sample (see
    /// [`crate::selection::select_admissible`]).
    pub fn guarded(&self) -> bool {
        matches!(self, Self::Filter | Self::Projection { .. })
    }

    /// The setting's name as in its serialised tag.
    pub fn name(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Classifier { .. } => "classifier",
            Self::Filter => "filter",
            Self::Projection { .. } => "projection",
        }
    }

    /// Checks the setting. Non-finite numbers are always refused.
    pub fn validate(&self) -> Result<(), GuidanceConfigError> {
        match *self {
            Self::None | Self::Filter => Ok(()),
            Self::Classifier { eta } => {
                if eta.is_finite() && (0.0..=MAX_ETA).contains(&eta) {
                    Ok(())
                } else {
                    Err(GuidanceConfigError::Eta(eta))
                }
            }
            Self::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => {
                if !(a.is_finite() && a > 0.0 && a <= 1.0) {
                    return Err(GuidanceConfigError::ProjectionStep(a));
                }
                for (name, value) in [("t1", t1), ("t2", t2)] {
                    if value > MAX_THRESHOLD {
                        return Err(GuidanceConfigError::Threshold { name, value });
                    }
                }
                if t1 > t2 {
                    return Err(GuidanceConfigError::ThresholdOrder { t1, t2 });
                }
                if max_rejections > MAX_ITERATION_BOUND {
                    return Err(GuidanceConfigError::Bound {
                        name: "max_rejections",
                        min: 0,
                        value: max_rejections,
                    });
                }
                if max_projection_iters == 0 || max_projection_iters > MAX_ITERATION_BOUND {
                    return Err(GuidanceConfigError::Bound {
                        name: "max_projection_iters",
                        min: 1,
                        value: max_projection_iters,
                    });
                }
                Ok(())
            }
        }
    }
}

/// The planner's form of the guidance settings commanded over the wire
/// ([`shared::protocol::GuidanceSettings`], checked by the command gate); converted and
/// checked again against the planner's own bounds.
impl TryFrom<&shared::protocol::GuidanceSettings> for GuidanceMethod {
    type Error = GuidanceConfigError;

    fn try_from(g: &shared::protocol::GuidanceSettings) -> Result<Self, Self::Error> {
        use shared::protocol::GuidanceSettings as G;
        let m = match *g {
            G::None => GuidanceMethod::None,
            G::Filter => GuidanceMethod::Filter,
            G::Classifier { eta } => GuidanceMethod::Classifier { eta: eta as f32 },
            G::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => GuidanceMethod::Projection {
                t1: t1 as usize,
                t2: t2 as usize,
                a: a as f32,
                max_rejections,
                max_projection_iters,
            },
        };
        m.validate()?;
        Ok(m)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn wire_settings_convert_to_the_planner_method() {
        let wire = shared::protocol::RiskSettings::default().guidance;
        let m = GuidanceMethod::try_from(&wire).unwrap();
        assert_eq!(
            m,
            GuidanceMethod::Projection {
                t1: 3,
                t2: 6,
                a: 0.3,
                max_rejections: 20,
                max_projection_iters: 30
            }
        );
        let bad = shared::protocol::GuidanceSettings::Classifier { eta: f64::NAN };
        assert!(GuidanceMethod::try_from(&bad).is_err());
    }

    #[test]
    fn parses_every_method_with_defaults() {
        let m: GuidanceMethod = serde_json::from_str(r#"{"method":"none"}"#).unwrap();
        assert_eq!(m, GuidanceMethod::None);
        let m: GuidanceMethod = serde_json::from_str(r#"{"method":"filter"}"#).unwrap();
        assert_eq!(m, GuidanceMethod::Filter);
        let m: GuidanceMethod =
            serde_json::from_str(r#"{"method":"classifier","eta":2.5}"#).unwrap();
        assert_eq!(m, GuidanceMethod::Classifier { eta: 2.5 });
        let m: GuidanceMethod = serde_json::from_str(r#"{"method":"projection"}"#).unwrap();
        assert_eq!(m, GuidanceMethod::projection_default());
        let m: GuidanceMethod =
            serde_json::from_str(r#"{"method":"projection","t1":2,"a":0.5}"#).unwrap();
        assert_eq!(
            m,
            GuidanceMethod::Projection {
                t1: 2,
                t2: 6,
                a: 0.5,
                max_rejections: 20,
                max_projection_iters: 30
            }
        );
        for m in [
            GuidanceMethod::None,
            GuidanceMethod::Filter,
            GuidanceMethod::projection_default(),
        ] {
            let s = serde_json::to_string(&m).unwrap();
            assert_eq!(serde_json::from_str::<GuidanceMethod>(&s).unwrap(), m);
            assert!(s.contains(m.name()));
        }
    }

    #[test]
    fn refuses_unknown_fields_and_methods() {
        assert!(
            serde_json::from_str::<GuidanceMethod>(r#"{"method":"classifier","eta":1,"x":1}"#)
                .is_err()
        );
        assert!(
            serde_json::from_str::<GuidanceMethod>(r#"{"method":"projection","alpha":0.3}"#)
                .is_err()
        );
        assert!(serde_json::from_str::<GuidanceMethod>(r#"{"method":"magic"}"#).is_err());
        assert!(serde_json::from_str::<GuidanceMethod>(r#"{"method":"classifier"}"#).is_err());
        assert!(serde_json::from_str::<GuidanceMethod>(r#"{"eta":1}"#).is_err());
    }

    #[test]
    fn validate_refuses_bad_values() {
        assert!(GuidanceMethod::projection_default().validate().is_ok());
        assert!(GuidanceMethod::Classifier { eta: 0.0 }.validate().is_ok());
        for eta in [f32::NAN, f32::INFINITY, -1.0, 2.0e6] {
            let e = GuidanceMethod::Classifier { eta }.validate().unwrap_err();
            assert!(e.to_string().contains("eta"), "{e}");
        }
        let p = |t1, t2, a, r, i| GuidanceMethod::Projection {
            t1,
            t2,
            a,
            max_rejections: r,
            max_projection_iters: i,
        };
        assert!(matches!(
            p(3, 6, f32::NAN, 20, 30).validate(),
            Err(GuidanceConfigError::ProjectionStep(_))
        ));
        assert!(matches!(
            p(3, 6, 0.0, 20, 30).validate(),
            Err(GuidanceConfigError::ProjectionStep(_))
        ));
        assert!(matches!(
            p(3, 6, 1.5, 20, 30).validate(),
            Err(GuidanceConfigError::ProjectionStep(_))
        ));
        assert!(matches!(
            p(7, 6, 0.3, 20, 30).validate(),
            Err(GuidanceConfigError::ThresholdOrder { .. })
        ));
        assert!(matches!(
            p(3, 20_000, 0.3, 20, 30).validate(),
            Err(GuidanceConfigError::Threshold { .. })
        ));
        assert!(matches!(
            p(3, 6, 0.3, 20, 0).validate(),
            Err(GuidanceConfigError::Bound { .. })
        ));
        assert!(matches!(
            p(3, 6, 0.3, 20_000, 30).validate(),
            Err(GuidanceConfigError::Bound { .. })
        ));
        assert!(p(0, 0, 1.0, 0, 1).validate().is_ok());
    }
}
