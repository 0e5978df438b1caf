//! The mission's command policy: who may operate, and which commands are hazardous (they
//! wait for a second operator's approval before they are radiated). Pure over plain data.

use serde::{Deserialize, Serialize};
use shared::protocol::{Command, ModeCommand, RoverMode};

/// Longest operator name, bytes.
pub const MAX_OPERATOR_LEN: usize = 32;
/// Most operators a policy may name.
pub const MAX_OPERATORS: usize = 64;

/// A mission's command policy (`ground serve --policy FILE`, TOML).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Policy {
    /// Operators allowed to submit, approve and cancel; empty: any well-formed name.
    pub operators: Vec<String>,
    /// Risk settings with gamma above this are hazardous.
    pub gamma_limit: f64,
    /// Risk settings whose escape ceiling is above this are hazardous (`None` for
    /// "never escape" is never hazardous: it is the stricter setting).
    pub escape_limit: f64,
    /// A keep-out set that drops a zone in force is hazardous.
    pub keep_out_clear: bool,
    /// `start` or `resume` while the rover is driving or safe-stopped (or its mode is not
    /// known yet) is hazardous. `pause` and `safe_stop` never are: making the rover
    /// safer must not wait for a second operator.
    pub mode_change: bool,
}

impl Default for Policy {
    fn default() -> Self {
        Self {
            operators: Vec::new(),
            gamma_limit: 0.7,
            escape_limit: shared::protocol::DEFAULT_ESCAPE_GAMMA,
            keep_out_clear: true,
            mode_change: true,
        }
    }
}

/// Errors in a policy or an operator name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    #[error(
        "operator name '{0}' must be 1-{MAX_OPERATOR_LEN} characters of a-z, 0-9, '.', '-' or '_'"
    )]
    BadName(String),
    #[error("operator '{0}' is not one of the mission's operators")]
    Unknown(String),
    #[error("policy: {0}")]
    Bad(String),
}

/// Checks an operator's name (the form only).
pub fn check_name(name: &str) -> Result<(), PolicyError> {
    let ok = !name.is_empty()
        && name.len() <= MAX_OPERATOR_LEN
        && name.chars().all(|c| {
            c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_' || c == '.'
        });
    if ok {
        Ok(())
    } else {
        Err(PolicyError::BadName(name.to_string()))
    }
}

impl Policy {
    /// Reads and checks a policy file.
    pub fn load(path: &std::path::Path) -> Result<Self, PolicyError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| PolicyError::Bad(format!("{}: {e}", path.display())))?;
        let p: Policy = toml::from_str(&text)
            .map_err(|e| PolicyError::Bad(format!("{}: {e}", path.display())))?;
        p.validate()?;
        Ok(p)
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), PolicyError> {
        if self.operators.len() > MAX_OPERATORS {
            return Err(PolicyError::Bad(format!(
                "{} operators, at most {MAX_OPERATORS}",
                self.operators.len()
            )));
        }
        for o in &self.operators {
            check_name(o)?;
        }
        for (name, v) in [
            ("gamma_limit", self.gamma_limit),
            ("escape_limit", self.escape_limit),
        ] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(PolicyError::Bad(format!(
                    "{name} must be in [0, 1], got {v}"
                )));
            }
        }
        Ok(())
    }

    /// Checks that `name` may operate.
    pub fn check_operator(&self, name: &str) -> Result<(), PolicyError> {
        check_name(name)?;
        if !self.operators.is_empty() && !self.operators.iter().any(|o| o == name) {
            return Err(PolicyError::Unknown(name.to_string()));
        }
        Ok(())
    }

    /// Why `cmd` is hazardous in `ctx`, or `None` when it may be radiated at once.
    pub fn hazard(&self, cmd: &Command, ctx: &Context) -> Option<String> {
        match cmd {
            Command::RiskSettings { settings } => {
                let mut why = Vec::new();
                if settings.gamma > self.gamma_limit {
                    why.push(format!(
                        "gamma {} above the mission's limit {}",
                        settings.gamma, self.gamma_limit
                    ));
                }
                if let Some(e) = settings.escape_gamma
                    && e > self.escape_limit
                {
                    why.push(format!(
                        "escape ceiling {e} above the mission's limit {}",
                        self.escape_limit
                    ));
                }
                (!why.is_empty()).then(|| why.join("; "))
            }
            Command::KeepOut { zones } if self.keep_out_clear => {
                let dropped: Vec<&str> = ctx
                    .keep_out_in_force
                    .iter()
                    .filter(|n| !zones.iter().any(|z| &z.name == *n))
                    .map(String::as_str)
                    .collect();
                (!dropped.is_empty())
                    .then(|| format!("clears keep-out zone(s) {}", dropped.join(", ")))
            }
            Command::Mode {
                mode: m @ (ModeCommand::Start | ModeCommand::Resume),
            } if self.mode_change => {
                let name = if matches!(m, ModeCommand::Start) {
                    "start"
                } else {
                    "resume"
                };
                match ctx.rover_mode {
                    None => Some(format!("{name} while the rover's mode is not known yet")),
                    Some(RoverMode::Driving) => Some(format!("{name} while the rover is driving")),
                    Some(RoverMode::SafeStopped) => {
                        Some(format!("{name} while the rover is safe-stopped"))
                    }
                    Some(RoverMode::Idle | RoverMode::Paused) => None,
                }
            }
            _ => None,
        }
    }
}

/// What the server knows of the rover when it classifies a command.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Context {
    /// The mode in the newest telemetry.
    pub rover_mode: Option<RoverMode>,
    /// Keep-out zones in force: those in the newest telemetry and those of the last
    /// keep-out command the server radiated.
    pub keep_out_in_force: Vec<String>,
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use shared::protocol::{KeepOutZone, RiskSettings};

    fn risk(gamma: f64, escape: Option<f64>) -> Command {
        Command::RiskSettings {
            settings: RiskSettings {
                gamma,
                escape_gamma: escape,
                ..RiskSettings::default()
            },
        }
    }

    #[test]
    fn hazards_are_what_the_mission_says() {
        let p = Policy::default();
        let idle = Context {
            rover_mode: Some(RoverMode::Idle),
            keep_out_in_force: vec!["crater".into(), "ditch".into()],
        };
        assert_eq!(p.hazard(&risk(0.5, Some(0.9)), &idle), None);
        assert_eq!(p.hazard(&risk(0.5, None), &idle), None);
        assert!(
            p.hazard(&risk(0.8, Some(0.9)), &idle)
                .unwrap()
                .contains("gamma 0.8")
        );
        assert!(
            p.hazard(&risk(0.5, Some(0.95)), &idle)
                .unwrap()
                .contains("escape")
        );
        let zone = |n: &str| KeepOutZone {
            name: n.into(),
            polygon: vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]],
            expires_at: None,
        };
        let keep = Command::KeepOut {
            zones: vec![zone("crater"), zone("ditch"), zone("new")],
        };
        assert_eq!(p.hazard(&keep, &idle), None);
        let drop = Command::KeepOut {
            zones: vec![zone("crater")],
        };
        assert_eq!(
            p.hazard(&drop, &idle).as_deref(),
            Some("clears keep-out zone(s) ditch")
        );
        let start = Command::Mode {
            mode: ModeCommand::Start,
        };
        let pause = Command::Mode {
            mode: ModeCommand::Pause,
        };
        assert_eq!(p.hazard(&start, &idle), None);
        let driving = Context {
            rover_mode: Some(RoverMode::Driving),
            ..idle.clone()
        };
        assert!(p.hazard(&start, &driving).unwrap().contains("driving"));
        assert!(
            p.hazard(&start, &Context::default())
                .unwrap()
                .contains("not known")
        );
        assert_eq!(p.hazard(&pause, &driving), None);
        let lax = Policy {
            mode_change: false,
            keep_out_clear: false,
            ..Policy::default()
        };
        assert_eq!(lax.hazard(&start, &driving), None);
        assert_eq!(lax.hazard(&drop, &idle), None);
    }

    #[test]
    fn bad_policies_and_names_are_refused_with_a_reason() {
        assert!(check_name("alice").is_ok());
        for bad in ["", "Alice", "a b", &"x".repeat(33)] {
            assert!(
                matches!(check_name(bad), Err(PolicyError::BadName(_))),
                "{bad}"
            );
        }
        let p = Policy {
            operators: vec!["alice".into()],
            ..Policy::default()
        };
        assert!(p.check_operator("alice").is_ok());
        assert_eq!(
            p.check_operator("mallory").unwrap_err().to_string(),
            "operator 'mallory' is not one of the mission's operators"
        );
        let bad = Policy {
            gamma_limit: 1.5,
            ..Policy::default()
        };
        assert!(
            bad.validate()
                .unwrap_err()
                .to_string()
                .contains("gamma_limit")
        );
        let err: Result<Policy, _> = toml::from_str("gama_limit = 0.5");
        assert!(err.unwrap_err().to_string().contains("gama_limit"));
    }
}
