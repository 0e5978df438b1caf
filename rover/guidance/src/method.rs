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

/// A guidance setting that cannot be used: the message of the one check of guidance
/// settings ([`shared::protocol::check_projection`], [`shared::protocol::check_eta`]), which
/// the rover's command gate applies too.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{0}")]
pub struct GuidanceConfigError(pub String);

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

    /// Checks the setting for a diffusion schedule of `steps` training steps (the
    /// thresholds count in them), with the bounds of the command gate
    /// ([`shared::protocol::check_projection`]). Non-finite numbers are always refused.
    pub fn validate(&self, steps: usize) -> Result<(), GuidanceConfigError> {
        use shared::protocol::{Thresholds, check_eta, check_projection};
        match *self {
            Self::None | Self::Filter => Ok(()),
            Self::Classifier { eta } => check_eta(f64::from(eta)),
            Self::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => check_projection(
                Thresholds {
                    t1: t1 as u64,
                    t2: t2 as u64,
                    steps: steps as u64,
                },
                f64::from(a),
                max_rejections,
                max_projection_iters,
            ),
        }
        .map_err(GuidanceConfigError)
    }
}

/// The planner's form of the guidance settings commanded over the wire
/// ([`shared::protocol::GuidanceSettings`], checked by the command gate); converted and
/// checked again for the shipped model's [`shared::protocol::DIFFUSION_STEPS`] (the
/// sampler checks it once more against its schedule).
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
        m.validate(shared::protocol::DIFFUSION_STEPS as usize)?;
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
        assert!(GuidanceMethod::projection_default().validate(10).is_ok());
        assert!(GuidanceMethod::Classifier { eta: 0.0 }.validate(10).is_ok());
        for eta in [f32::NAN, f32::INFINITY, -1.0, 2.0e6] {
            let e = GuidanceMethod::Classifier { eta }.validate(10).unwrap_err();
            assert!(e.to_string().contains("eta"), "{e}");
        }
        let p = |t1, t2, a, r, i| GuidanceMethod::Projection {
            t1,
            t2,
            a,
            max_rejections: r,
            max_projection_iters: i,
        };
        for (m, field) in [
            (p(3, 6, f32::NAN, 20, 30), "step a"),
            (p(3, 6, 0.0, 20, 30), "step a"),
            (p(3, 6, 1.5, 20, 30), "step a"),
            (p(7, 6, 0.3, 20, 30), "t1 <= t2"),
            (p(3, 11, 0.3, 20, 30), "t2 <= 10"),
            (p(3, 6, 0.3, 20, 0), "max_projection_iters"),
            (p(3, 6, 0.3, 20_000, 30), "max_rejections"),
        ] {
            let e = m.validate(10).unwrap_err().to_string();
            assert!(e.contains(field), "{m:?}: {e}");
        }
        assert!(p(0, 0, 1.0, 0, 1).validate(10).is_ok());
        // The thresholds count in the schedule's steps: t2 = 30 is fine for T = 50.
        assert!(p(10, 30, 0.3, 20, 30).validate(50).is_ok());
    }

    #[test]
    fn the_planner_and_the_command_gate_accept_the_same_settings() {
        use shared::protocol::{DIFFUSION_STEPS, GuidanceSettings};
        let t = DIFFUSION_STEPS;
        for t1 in [0, 3, t, t + 1] {
            for t2 in [0, 6, t, t + 1] {
                for a in [f64::NAN, -0.1, 0.0, 0.3, 1.0, 1.5] {
                    for r in [0, 20, 1000, 1001] {
                        for i in [0, 1, 30, 1000, 1001] {
                            let wire = GuidanceSettings::Projection {
                                t1,
                                t2,
                                a,
                                max_rejections: r,
                                max_projection_iters: i,
                            };
                            let gate = wire.validate().is_ok();
                            let planner = GuidanceMethod::try_from(&wire).is_ok();
                            assert_eq!(gate, planner, "{wire:?}");
                        }
                    }
                }
            }
        }
        for eta in [f64::NAN, -1.0, 0.0, 2.0, 1.0e6, 1.1e6] {
            let wire = GuidanceSettings::Classifier { eta };
            assert_eq!(
                wire.validate().is_ok(),
                GuidanceMethod::try_from(&wire).is_ok(),
                "{wire:?}"
            );
        }
    }
}
