//! Link profiles (`scenarios/links/*.toml`): contact plans and impairments per direction.
//!
//! ```toml
//! name = "mars-relay"
//! description = "..."
//! seed = 7                      # seeds loss, duplication and reordering
//! queue_bundles = 2000          # per direction
//! queue_bytes = 20_000_000
//!
//! [uplink]                      # ground -> rover
//! loss = 0.0                    # probability per transmission
//! duplicate = 0.0
//! reorder = 0.0                 # probability of an extra U(0, reorder_max_s) delay
//! reorder_max_s = 0.0
//! contacts = [ { start = 0, end = 3600, rate_bps = 8000, light_time_s = 600 } ]
//! # or, for regular passes:
//! # periodic = { first_start = 0, period_s = 7200, duration_s = 3600, count = 10, rate_bps = 8000, light_time_s = 600, light_time_drift_s = 5 }
//!
//! [uplink.burst]                # optional: Gilbert-Elliott burst loss instead of `loss`
//! p = 0.02                      # good -> bad, per transmission
//! r = 0.25                      # bad -> good (a burst lasts 1/r transmissions on average)
//! loss_bad = 0.9                # loss in the bad state (default 1.0)
//! # loss_good = 0.0             # loss in the good state (default: the direction's `loss`)
//!
//! [downlink]                    # rover -> ground, same keys
//! ```

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{ScenarioError, parse_toml};
use crate::link::{Contact, ContactPlan, DirectionConfig, GilbertElliott};

/// Regularly repeating contact windows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PeriodicContacts {
    pub first_start: f64,
    pub period_s: f64,
    pub duration_s: f64,
    pub count: u32,
    pub rate_bps: f64,
    pub light_time_s: f64,
    /// Change of light time from one window to the next, seconds.
    #[serde(default)]
    pub light_time_drift_s: f64,
}

/// One direction of a link profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DirectionSpec {
    #[serde(default)]
    pub loss: f64,
    #[serde(default)]
    pub duplicate: f64,
    #[serde(default)]
    pub reorder: f64,
    #[serde(default)]
    pub reorder_max_s: f64,
    #[serde(default)]
    pub contacts: Vec<Contact>,
    #[serde(default)]
    pub periodic: Option<PeriodicContacts>,
    /// Burst loss (replaces the independent `loss`).
    #[serde(default)]
    pub burst: Option<BurstSpec>,
}

/// Gilbert-Elliott burst loss of a direction (`[uplink.burst]`), like netem's
/// `loss gemodel p r 1-h 1-k`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BurstSpec {
    /// Good -> bad transition probability per transmission.
    pub p: f64,
    /// Bad -> good transition probability per transmission.
    pub r: f64,
    /// Loss probability in the good state; the direction's `loss` when absent.
    #[serde(default)]
    pub loss_good: Option<f64>,
    /// Loss probability in the bad state.
    #[serde(default = "one")]
    pub loss_bad: f64,
}

fn one() -> f64 {
    1.0
}

/// A link profile file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkProfile {
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub seed: u64,
    pub queue_bundles: usize,
    pub queue_bytes: usize,
    pub uplink: DirectionSpec,
    pub downlink: DirectionSpec,
}

/// A probability that may be 1 (a state that always loses).
fn probability_closed(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(format!("{name} must be in [0, 1], got {v}"))
    }
}

fn probability(name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && (0.0..1.0).contains(&v) {
        Ok(())
    } else {
        Err(format!("{name} must be in [0, 1), got {v}"))
    }
}

impl DirectionSpec {
    /// The contact plan: explicit windows plus the periodic ones, sorted.
    pub fn plan(&self) -> Result<ContactPlan, String> {
        let mut all = self.contacts.clone();
        if let Some(p) = &self.periodic {
            if !(p.period_s > 0.0 && p.duration_s > 0.0 && p.duration_s <= p.period_s) {
                return Err(format!(
                    "periodic: need 0 < duration_s <= period_s, got duration_s={} period_s={}",
                    p.duration_s, p.period_s
                ));
            }
            for k in 0..p.count {
                let start = p.first_start + k as f64 * p.period_s;
                all.push(Contact {
                    start,
                    end: start + p.duration_s,
                    rate_bps: p.rate_bps,
                    light_time_s: p.light_time_s + k as f64 * p.light_time_drift_s,
                });
            }
        }
        all.sort_by(|a, b| a.start.total_cmp(&b.start));
        ContactPlan::new(all).map_err(|e| e.to_string())
    }

    fn validate(&self) -> Result<(), String> {
        probability("loss", self.loss)?;
        probability("duplicate", self.duplicate)?;
        probability("reorder", self.reorder)?;
        if !(self.reorder_max_s.is_finite() && self.reorder_max_s >= 0.0) {
            return Err(format!(
                "reorder_max_s must be >= 0, got {}",
                self.reorder_max_s
            ));
        }
        if let Some(b) = &self.burst {
            probability_closed("burst.p", b.p)?;
            probability_closed("burst.r", b.r)?;
            probability_closed("burst.loss_bad", b.loss_bad)?;
            if let Some(g) = b.loss_good {
                probability("burst.loss_good", g)?;
            }
            if b.p > 0.0 && b.r <= 0.0 {
                return Err(format!(
                    "burst.r must be > 0 when burst.p > 0 (the bad state would never end), got r={}",
                    b.r
                ));
            }
        }
        let plan = self.plan()?;
        if plan.contacts.is_empty() {
            return Err("no contacts: give `contacts = [...]` or `periodic = {...}`".into());
        }
        Ok(())
    }
}

impl LinkProfile {
    pub fn from_toml_named(text: &str, path: &str) -> Result<LinkProfile, ScenarioError> {
        let p: LinkProfile = parse_toml(text, path)?;
        let invalid = |message: String| ScenarioError::Invalid {
            path: path.to_string(),
            message,
        };
        p.uplink
            .validate()
            .map_err(|e| invalid(format!("uplink: {e}")))?;
        p.downlink
            .validate()
            .map_err(|e| invalid(format!("downlink: {e}")))?;
        if p.queue_bundles == 0 || p.queue_bytes == 0 {
            return Err(invalid("queue_bundles and queue_bytes must be > 0".into()));
        }
        Ok(p)
    }

    pub fn load(path: &Path) -> Result<LinkProfile, ScenarioError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ScenarioError::Read {
            path: p.clone(),
            source,
        })?;
        Self::from_toml_named(&text, &p)
    }

    /// Model configuration of both directions (uplink, downlink).
    pub fn configs(&self) -> Result<(DirectionConfig, DirectionConfig), String> {
        let mk = |d: &DirectionSpec, salt: u64| -> Result<DirectionConfig, String> {
            Ok(DirectionConfig {
                plan: d.plan()?,
                loss: d.loss,
                duplicate: d.duplicate,
                reorder: d.reorder,
                reorder_max_s: d.reorder_max_s,
                queue_bundles: self.queue_bundles,
                queue_bytes: self.queue_bytes,
                seed: self
                    .seed
                    .wrapping_mul(0x9E37_79B9_7F4A_7C15)
                    .wrapping_add(salt),
                burst: d.burst.map(|b| GilbertElliott {
                    p: b.p,
                    r: b.r,
                    loss_good: b.loss_good.unwrap_or(d.loss),
                    loss_bad: b.loss_bad,
                }),
            })
        };
        Ok((mk(&self.uplink, 1)?, mk(&self.downlink, 2)?))
    }

    /// The share of rover `index` of `n` rovers that one link (one relay) serves: the
    /// link's sharing rule. Every rover sees every contact window, with its light time,
    /// at `1/n` of the window's data rate, and gets `1/n` of each queue (bundles and
    /// bytes, at least one bundle); its impairments draw from a seed of its own (rover 0
    /// keeps the profile's, so a one-rover link is exactly [`LinkProfile::configs`]).
    ///
    /// A fixed equal split, as a relay that gives each asset a fixed slice of every pass:
    /// one rover's flood of telemetry can never delay another rover's commands or fill
    /// its queue. The price is that a share a rover leaves unused is not lent to the
    /// others.
    pub fn configs_shared(
        &self,
        index: usize,
        n: usize,
    ) -> Result<(DirectionConfig, DirectionConfig), String> {
        if n == 0 || index >= n {
            return Err(format!("rover {index} of {n}: no such share"));
        }
        let (mut up, mut down) = self.configs()?;
        if n == 1 {
            return Ok((up, down));
        }
        for d in [&mut up, &mut down] {
            for c in &mut d.plan.contacts {
                c.rate_bps /= n as f64;
            }
            d.queue_bundles = (d.queue_bundles / n).max(1);
            d.queue_bytes = (d.queue_bytes / n).max(1);
            if index > 0 {
                d.seed = crate::protocol::mix_seed(d.seed, index as u64);
            }
        }
        Ok((up, down))
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const P: &str = r#"
name = "p"
seed = 3
queue_bundles = 10
queue_bytes = 100000
[uplink]
loss = 0.1
contacts = [ { start = 0, end = 100, rate_bps = 1000, light_time_s = 5 } ]
[downlink]
periodic = { first_start = 0, period_s = 100, duration_s = 50, count = 3, rate_bps = 1000, light_time_s = 5, light_time_drift_s = 1 }
"#;

    #[test]
    fn rovers_share_each_window_equally_and_rover_0_keeps_the_profile() {
        let p = LinkProfile::from_toml_named(P, "p.toml").unwrap();
        assert_eq!(p.configs_shared(0, 1).unwrap(), p.configs().unwrap());
        let (u, d) = p.configs().unwrap();
        let (u0, d0) = p.configs_shared(0, 3).unwrap();
        let (u2, d2) = p.configs_shared(2, 3).unwrap();
        for (shared, whole) in [(&u0, &u), (&d0, &d), (&u2, &u), (&d2, &d)] {
            assert_eq!(shared.plan.contacts.len(), whole.plan.contacts.len());
            for (c, w) in shared.plan.contacts.iter().zip(&whole.plan.contacts) {
                assert!((c.rate_bps * 3.0 - w.rate_bps).abs() < 1e-9);
                assert_eq!(
                    (c.start, c.end, c.light_time_s),
                    (w.start, w.end, w.light_time_s)
                );
            }
            assert_eq!((shared.queue_bundles, shared.queue_bytes), (3, 33333));
        }
        assert_eq!((u0.seed, d0.seed), (u.seed, d.seed));
        assert_ne!(u2.seed, u.seed);
        assert_ne!(d2.seed, d.seed);
        assert!(p.configs_shared(3, 3).is_err());
        assert!(p.configs_shared(0, 0).is_err());
    }

    #[test]
    fn periodic_contacts_expand_with_drift() {
        let p = LinkProfile::from_toml_named(P, "p.toml").unwrap();
        let plan = p.downlink.plan().unwrap();
        assert_eq!(plan.contacts.len(), 3);
        assert_eq!(plan.contacts[2].light_time_s, 7.0);
    }

    #[test]
    fn bad_probability_is_named() {
        let e = LinkProfile::from_toml_named(&P.replace("loss = 0.1", "loss = 1.5"), "p.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("uplink: loss must be in [0, 1)"), "{e}");
    }

    #[test]
    fn burst_loss_is_parsed_with_defaults() {
        let text = format!("{P}[uplink.burst]\np = 0.02\nr = 0.25\nloss_bad = 0.9\n");
        // `[uplink.burst]` after `[downlink]` is still the uplink's table.
        let p = LinkProfile::from_toml_named(&text, "p.toml").unwrap();
        let (up, down) = p.configs().unwrap();
        let b = up.burst.unwrap();
        assert_eq!((b.p, b.r, b.loss_bad), (0.02, 0.25, 0.9));
        assert_eq!(b.loss_good, 0.1, "defaults to the direction's loss");
        assert_eq!(down.burst, None);
        let p = LinkProfile::from_toml_named(
            &format!("{P}[downlink.burst]\np = 0.1\nr = 0.5\nloss_good = 0.01\n"),
            "p.toml",
        )
        .unwrap();
        let b = p.configs().unwrap().1.burst.unwrap();
        assert_eq!((b.loss_good, b.loss_bad), (0.01, 1.0));
    }

    #[test]
    fn bad_burst_loss_is_named() {
        for (extra, want) in [
            (
                "p = 1.5\nr = 0.2",
                "uplink: burst.p must be in [0, 1], got 1.5",
            ),
            (
                "p = 0.1\nr = -0.1",
                "uplink: burst.r must be in [0, 1], got -0.1",
            ),
            (
                "p = 0.1\nr = 0.2\nloss_bad = nan",
                "uplink: burst.loss_bad must be in [0, 1]",
            ),
            (
                "p = 0.1\nr = 0.2\nloss_good = 1.0",
                "uplink: burst.loss_good must be in [0, 1)",
            ),
            (
                "p = 0.1\nr = 0",
                "uplink: burst.r must be > 0 when burst.p > 0",
            ),
        ] {
            let text = format!("{P}[uplink.burst]\n{extra}\n");
            let e = LinkProfile::from_toml_named(&text, "p.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains(want), "{extra}: {e}");
        }
        let e = LinkProfile::from_toml_named(
            &format!("{P}[uplink.burst]\np = 0.1\nr = 0.2\nh = 1\n"),
            "p.toml",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains('h'), "{e}");
    }
}
