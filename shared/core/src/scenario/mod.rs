//! Scenario files (TOML): everything one rehearsal or evaluation needs.
//!
//! ```toml
//! name = "mars-sim"                 # also the default mission name
//! description = "one line"
//! seed = 42                         # master seed of the run
//!
//! [clock]                           # mission clock for rehearsals
//! time_scale = 20.0                 # mission seconds per wall second
//! mission_start_s = 0.0             # mission time at the rehearsal's epoch
//!
//! [link]
//! profile = "links/mars-relay.toml" # link profile file, relative to this file
//!
//! [rehearsal]
//! duration_s = 900.0                # mission seconds after which the rehearsal stops
//!
//! [terrain] ... [[hazards]] ... [rover] ... [trials] ...   # see docs/world.md
//!
//! [[operations]]                    # the scripted operations timeline
//! at_s = 0.0                        # mission time of sending
//! risk = { gamma = 0.4, alpha = 0.9, method = "projection" }
//! ```
//!
//! Every section uses `deny_unknown_fields`: a misspelt key is an error that names it.

pub mod link_profile;
pub mod operations;
pub mod world;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use link_profile::{DirectionSpec, LinkProfile};
pub use operations::{GoalSpec, OpsAction, OpsEntry, RiskSpec};

/// Errors loading a scenario or a link profile.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("cannot read {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {message}")]
    Invalid { path: String, message: String },
}

/// `[clock]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClockSpec {
    pub time_scale: f64,
    #[serde(default)]
    pub mission_start_s: f64,
}

/// `[link]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkSection {
    /// Path of the link profile, relative to the scenario file.
    pub profile: String,
}

/// `[rehearsal]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RehearsalSpec {
    /// Mission seconds after the epoch at which the rehearsal ends.
    pub duration_s: f64,
    /// Mission name (key expressions); default: the scenario name.
    #[serde(default)]
    pub mission: Option<String>,
    /// The rover's name in the mission (key expressions `rgd/<mission>/<rover>/...`);
    /// default `rover`.
    #[serde(default)]
    pub rover: Option<String>,
}

/// A scenario file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub description: String,
    pub seed: u64,
    pub clock: Option<ClockSpec>,
    pub link: Option<LinkSection>,
    pub rehearsal: Option<RehearsalSpec>,
    pub terrain: Option<world::TerrainSpec>,
    #[serde(default)]
    pub hazards: Vec<world::HazardSpec>,
    pub rover: Option<world::RoverSpec>,
    pub trials: Option<world::TrialsSpec>,
    #[serde(default)]
    pub operations: Vec<OpsEntry>,
    /// The mission's orbital knowledge: keep-out zones known before the drive. A
    /// rehearsal's ground sends them first (a keep-out command); the evaluation applies
    /// them to every trial.
    #[serde(default)]
    pub keep_out: Vec<crate::protocol::KeepOutZone>,
}

/// A scenario with the directory it was loaded from (relative paths resolve there).
#[derive(Debug, Clone)]
pub struct LoadedScenario {
    pub scenario: Scenario,
    pub path: PathBuf,
    pub dir: PathBuf,
}

pub(crate) fn parse_toml<T: for<'de> Deserialize<'de>>(
    text: &str,
    path: &str,
) -> Result<T, ScenarioError> {
    toml::from_str(text).map_err(|e| ScenarioError::Parse {
        path: path.to_string(),
        message: e.to_string(),
    })
}

impl Scenario {
    /// Parses scenario text; `path` is used in error messages only.
    pub fn from_toml_str(text: &str) -> Result<Scenario, ScenarioError> {
        Self::from_toml_named(text, "<scenario>")
    }

    pub fn from_toml_named(text: &str, path: &str) -> Result<Scenario, ScenarioError> {
        let s: Scenario = parse_toml(text, path)?;
        s.validate().map_err(|message| ScenarioError::Invalid {
            path: path.to_string(),
            message,
        })?;
        Ok(s)
    }

    /// Reads and checks a scenario file.
    pub fn load(path: &Path) -> Result<LoadedScenario, ScenarioError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: p.clone(),
            source,
        })?;
        let scenario = Self::from_toml_named(&text, &p)?;
        let dir = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        Ok(LoadedScenario {
            scenario,
            path: path.to_path_buf(),
            dir,
        })
    }

    /// Serialises back to TOML.
    pub fn to_toml(&self) -> Result<String, String> {
        toml::to_string(self).map_err(|e| e.to_string())
    }

    fn validate(&self) -> Result<(), String> {
        if self.name.is_empty() {
            return Err("name: must not be empty".into());
        }
        if let Some(c) = &self.clock {
            crate::clock::MissionClock::new(0, c.mission_start_s, c.time_scale)
                .map_err(|e| format!("clock: {e}"))?;
        }
        if let Some(r) = &self.rehearsal
            && !(r.duration_s.is_finite() && r.duration_s > 0.0)
        {
            return Err(format!(
                "rehearsal.duration_s: must be > 0, got {}",
                r.duration_s
            ));
        }
        crate::protocol::validate_zones(&self.keep_out).map_err(|e| format!("keep_out: {e}"))?;
        for (i, op) in self.operations.iter().enumerate() {
            op.validate()
                .map_err(|e| format!("operations[{i}] (at_s = {}): {e}", op.at_s))?;
        }
        Ok(())
    }

    /// Mission name for key expressions.
    pub fn mission(&self) -> String {
        self.rehearsal
            .as_ref()
            .and_then(|r| r.mission.clone())
            .unwrap_or_else(|| self.name.clone())
    }

    /// The rover's name in the mission (`[rehearsal] rover`, default `rover`).
    pub fn rover_name(&self) -> String {
        self.rehearsal
            .as_ref()
            .and_then(|r| r.rover.clone())
            .unwrap_or_else(|| crate::protocol::keys::DEFAULT_ROVER.to_string())
    }
}

impl LoadedScenario {
    /// Resolves a path given in the scenario relative to the scenario's directory.
    pub fn resolve(&self, rel: &str) -> PathBuf {
        let p = Path::new(rel);
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.dir.join(p)
        }
    }

    /// Loads the link profile named in `[link]`.
    pub fn link_profile(&self) -> Result<LinkProfile, ScenarioError> {
        let sec = self
            .scenario
            .link
            .as_ref()
            .ok_or_else(|| ScenarioError::Invalid {
                path: self.path.display().to_string(),
                message:
                    "link: a [link] section with `profile = \"...\"` is needed for a rehearsal"
                        .into(),
            })?;
        LinkProfile::load(&self.resolve(&sec.profile))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
name = "t"
description = "test"
seed = 1
[clock]
time_scale = 10.0
[[operations]]
at_s = 1.0
mode = "start"
[[operations]]
at_s = 2.0
risk = { gamma = 0.3, alpha = 0.95, method = "classifier", eta = 2.0 }
"#;

    #[test]
    fn parses_and_round_trips() {
        let s = Scenario::from_toml_str(MINIMAL).unwrap();
        assert_eq!(s.operations.len(), 2);
        let back = Scenario::from_toml_str(&s.to_toml().unwrap()).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn unknown_key_is_named() {
        let bad = MINIMAL.replace("time_scale", "timescale");
        let e = Scenario::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("timescale"), "{e}");
    }

    #[test]
    fn bad_operation_is_located() {
        let bad = MINIMAL.replace("alpha = 0.95", "alpha = 1.5");
        let e = Scenario::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("operations[1]") && e.contains("alpha"), "{e}");
    }
}
