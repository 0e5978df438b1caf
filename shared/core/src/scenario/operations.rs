//! The scripted operations timeline: `[[operations]]` entries, each one command sent by
//! the ground at a mission time.
//!
//! Exactly one action key per entry:
//!
//! ```toml
//! [[operations]]
//! at_s = 0.0                      # mission time of sending (seconds)
//! lifetime_s = 7200               # optional bundle lifetime (default 86400)
//! risk = { gamma = 0.4, alpha = 0.9, method = "projection", t1 = 3, t2 = 6, a = 0.3 }
//!
//! [[operations]]
//! at_s = 10.0
//! goal = { label = "flag-red", image = "goals/flag-red.png" }     # PNG relative to the scenario
//!
//! [[operations]]
//! at_s = 20.0
//! route = [ { label = "wp1", pose = [5.0, 2.0, 0.0], flag = [7.0, 2.0] }, { label = "wp2", image = "goals/wp2.png" } ]
//!
//! [[operations]]
//! at_s = 30.0
//! mode = "start"                  # start | pause | safe_stop | resume
//!
//! [[operations]]
//! at_s = 40.0
//! inject = "bad_tag"              # rehearse a fault: bad_tag | replay | malformed | unknown_version | oversized | out_of_range
//! ```
//!
//! A goal given by `pose = [x, y, yaw]` has its image rendered from the scenario's world
//! at that pose by the ground before sending.

use serde::{Deserialize, Serialize};

use crate::protocol::{GuidanceSettings, KeepOutZone, ModeCommand, RiskSettings};

/// Default lifetime of a commanded bundle, mission seconds (one day).
pub const DEFAULT_COMMAND_LIFETIME_S: f64 = 86_400.0;

/// A goal in the timeline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalSpec {
    pub label: String,
    /// PNG file, relative to the scenario file.
    #[serde(default)]
    pub image: Option<String>,
    /// Pose (x, y, yaw) whose camera view is the goal image.
    #[serde(default)]
    pub pose: Option<[f64; 3]>,
    /// With `pose`: a survey flag planted at this point (x, y) shows in the image.
    #[serde(default)]
    pub flag: Option<[f64; 2]>,
}

/// Risk settings in the timeline; unspecified parameters take the defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RiskSpec {
    pub gamma: f64,
    pub alpha: f64,
    /// none | classifier | filter | projection
    #[serde(default = "default_method")]
    pub method: String,
    #[serde(default)]
    pub eta: Option<f64>,
    #[serde(default)]
    pub t1: Option<u32>,
    #[serde(default)]
    pub t2: Option<u32>,
    #[serde(default)]
    pub a: Option<f64>,
    #[serde(default)]
    pub max_rejections: Option<u32>,
    #[serde(default)]
    pub max_projection_iters: Option<u32>,
    #[serde(default)]
    pub samples: Option<u32>,
    /// Escape ceiling (at least gamma), or `"never"`; absent: the default (or gamma, when
    /// gamma is above the default).
    #[serde(default)]
    pub escape_gamma: Option<Limit>,
    /// Seconds before a latched safe stop, or `"never"`; absent: the default.
    #[serde(default)]
    pub stop_after_s: Option<Limit>,
}

/// A number, or the word `never` (TOML has no null).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum Limit {
    Value(f64),
    Word(String),
}

impl Limit {
    /// `Some(value)`, or `None` for `never`; another word is an error naming `field`.
    pub fn resolve(&self, field: &str) -> Result<Option<f64>, String> {
        match self {
            Limit::Value(v) => Ok(Some(*v)),
            Limit::Word(w) if w == "never" => Ok(None),
            Limit::Word(w) => Err(format!(
                "{field} must be a number or \"never\", got \"{w}\""
            )),
        }
    }
}

fn default_method() -> String {
    "projection".into()
}

/// Deliberate faults a rehearsal can inject to exercise the rover's refusals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Injection {
    /// A command signed with the wrong key.
    BadTag,
    /// An exact copy of the previous command (same id and sequence number).
    Replay,
    /// Bytes that are not an envelope.
    Malformed,
    /// An envelope of an unknown schema version.
    UnknownVersion,
    /// An envelope larger than the limit.
    Oversized,
    /// A correctly signed command with gamma = NaN.
    OutOfRange,
}

/// One timeline entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OpsEntry {
    pub at_s: f64,
    #[serde(default)]
    pub lifetime_s: Option<f64>,
    #[serde(default)]
    pub goal: Option<GoalSpec>,
    #[serde(default)]
    pub route: Option<Vec<GoalSpec>>,
    #[serde(default)]
    pub risk: Option<RiskSpec>,
    #[serde(default)]
    pub mode: Option<ModeCommand>,
    #[serde(default)]
    pub inject: Option<Injection>,
    /// Replace the keep-out zones (an empty list clears them).
    #[serde(default)]
    pub keep_out: Option<Vec<KeepOutZone>>,
    /// Ask for the planner state (for the ground's prediction): `{}` once, `{ period_s =
    /// 60 }` now and every 60 mission seconds while driving.
    #[serde(default)]
    pub prediction: Option<PredictionSpec>,
}

/// `prediction = { period_s = ... }` of a timeline entry.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictionSpec {
    #[serde(default)]
    pub period_s: Option<f64>,
}

/// The action of an entry.
#[derive(Debug, Clone, PartialEq)]
pub enum OpsAction<'a> {
    Goal(&'a GoalSpec),
    Route(&'a [GoalSpec]),
    Risk(RiskSettings),
    Mode(ModeCommand),
    Inject(Injection),
    KeepOut(&'a [KeepOutZone]),
    /// The `prediction_state` command with this period.
    Prediction(Option<f64>),
}

impl GoalSpec {
    fn validate(&self) -> Result<(), String> {
        match (&self.image, &self.pose) {
            (Some(_), None) => Ok(()),
            (None, Some(p)) if p.iter().all(|v| v.is_finite()) => Ok(()),
            (None, Some(_)) => Err(format!("goal '{}': pose must be finite", self.label)),
            _ => Err(format!(
                "goal '{}': give exactly one of `image` or `pose`",
                self.label
            )),
        }
    }
}

impl RiskSpec {
    /// The commanded settings, defaults filled in, checked.
    pub fn to_settings(&self) -> Result<RiskSettings, String> {
        let d = RiskSettings::default();
        let (dt1, dt2, da, drej, dit) = match d.guidance {
            GuidanceSettings::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => (t1, t2, a, max_rejections, max_projection_iters),
            _ => (3, 6, 0.3, 20, 30),
        };
        let guidance = match self.method.as_str() {
            "none" | "vanilla" => GuidanceSettings::None,
            "filter" => GuidanceSettings::Filter,
            "classifier" => GuidanceSettings::Classifier {
                eta: self.eta.unwrap_or(1.0),
            },
            "projection" => GuidanceSettings::Projection {
                t1: self.t1.unwrap_or(dt1),
                t2: self.t2.unwrap_or(dt2),
                a: self.a.unwrap_or(da),
                max_rejections: self.max_rejections.unwrap_or(drej),
                max_projection_iters: self.max_projection_iters.unwrap_or(dit),
            },
            other => {
                return Err(format!(
                    "method must be none, classifier, filter or projection, got '{other}'"
                ));
            }
        };
        let s = RiskSettings {
            gamma: self.gamma,
            alpha: self.alpha,
            guidance,
            samples: self.samples.unwrap_or(d.samples),
            // Absent: the default ceiling, or gamma itself when gamma is above it (an
            // escape ceiling at gamma never escapes).
            escape_gamma: match &self.escape_gamma {
                Some(l) => l.resolve("escape_gamma")?,
                None => d.escape_gamma.map(|e| e.max(self.gamma)),
            },
            stop_after_s: match &self.stop_after_s {
                Some(l) => l.resolve("stop_after_s")?,
                None => d.stop_after_s,
            },
        };
        s.validate().map_err(|e| e.to_string())?;
        Ok(s)
    }
}

impl OpsEntry {
    /// The single action of this entry.
    pub fn action(&self) -> Result<OpsAction<'_>, String> {
        let n = [
            self.goal.is_some(),
            self.route.is_some(),
            self.risk.is_some(),
            self.mode.is_some(),
            self.inject.is_some(),
            self.keep_out.is_some(),
            self.prediction.is_some(),
        ]
        .iter()
        .filter(|b| **b)
        .count();
        if n != 1 {
            return Err(format!(
                "needs exactly one of goal, route, risk, mode, inject, keep_out, prediction; has {n}"
            ));
        }
        if let Some(g) = &self.goal {
            g.validate()?;
            return Ok(OpsAction::Goal(g));
        }
        if let Some(r) = &self.route {
            if r.is_empty() {
                return Err("route: needs at least one goal".into());
            }
            for g in r {
                g.validate()?;
            }
            return Ok(OpsAction::Route(r));
        }
        if let Some(r) = &self.risk {
            return Ok(OpsAction::Risk(
                r.to_settings().map_err(|e| format!("risk: {e}"))?,
            ));
        }
        if let Some(m) = self.mode {
            return Ok(OpsAction::Mode(m));
        }
        if let Some(z) = &self.keep_out {
            crate::protocol::validate_zones(z).map_err(|e| format!("keep_out: {e}"))?;
            return Ok(OpsAction::KeepOut(z));
        }
        if let Some(p) = self.prediction {
            let c = crate::protocol::Command::PredictionState {
                period_s: p.period_s,
            };
            c.validate().map_err(|e| format!("prediction: {e}"))?;
            return Ok(OpsAction::Prediction(p.period_s));
        }
        match self.inject {
            Some(i) => Ok(OpsAction::Inject(i)),
            None => Err("no action".into()),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if !self.at_s.is_finite() {
            return Err(format!("at_s must be finite, got {}", self.at_s));
        }
        if let Some(l) = self.lifetime_s
            && !(l.is_finite() && l > 0.0)
        {
            return Err(format!("lifetime_s must be > 0, got {l}"));
        }
        self.action().map(|_| ())
    }

    pub fn lifetime(&self) -> f64 {
        self.lifetime_s.unwrap_or(DEFAULT_COMMAND_LIFETIME_S)
    }
}
