//! Contact plans: when a direction of the link can transmit, at what rate, and with
//! what one-way light time.
//!
//! As in ION's contact plans (`a contact` + `a range` lines), a window is defined at the
//! transmitting side: a bundle whose transmission starts and ends inside a window is
//! received one light time after its transmission ends, even when that is after the
//! window closes.

use serde::{Deserialize, Serialize};

/// One contact window.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Contact {
    /// Start, mission seconds.
    pub start: f64,
    /// End, mission seconds (exclusive).
    pub end: f64,
    /// Data rate while the window is open, bits per second.
    pub rate_bps: f64,
    /// One-way light time during this window, seconds.
    pub light_time_s: f64,
}

/// Errors in a contact plan.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ContactPlanError {
    #[error("contact {index}: {detail}")]
    Bad { index: usize, detail: String },
    #[error("contacts {a} and {b} overlap; windows must be sorted by start and disjoint")]
    Overlap { a: usize, b: usize },
}

/// A sorted list of disjoint contact windows.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(transparent)]
pub struct ContactPlan {
    pub contacts: Vec<Contact>,
}

impl ContactPlan {
    /// Checks every window and their order.
    pub fn new(contacts: Vec<Contact>) -> Result<Self, ContactPlanError> {
        for (index, c) in contacts.iter().enumerate() {
            let bad = |detail: String| ContactPlanError::Bad { index, detail };
            if !(c.start.is_finite() && c.end.is_finite()) || c.end <= c.start {
                return Err(bad(format!(
                    "needs finite start < end, got start={} end={}",
                    c.start, c.end
                )));
            }
            if !(c.rate_bps.is_finite() && c.rate_bps > 0.0) {
                return Err(bad(format!("rate_bps must be > 0, got {}", c.rate_bps)));
            }
            if !(c.light_time_s.is_finite() && c.light_time_s >= 0.0) {
                return Err(bad(format!(
                    "light_time_s must be >= 0, got {}",
                    c.light_time_s
                )));
            }
        }
        for i in 1..contacts.len() {
            if contacts[i].start < contacts[i - 1].end {
                return Err(ContactPlanError::Overlap { a: i - 1, b: i });
            }
        }
        Ok(Self { contacts })
    }

    /// The window open at `t`, if any.
    pub fn at(&self, t: f64) -> Option<&Contact> {
        // Windows are sorted: binary search on start.
        let i = self.contacts.partition_point(|c| c.start <= t);
        if i == 0 {
            return None;
        }
        let c = &self.contacts[i - 1];
        (t < c.end).then_some(c)
    }

    /// The window open at `t`, or else the next one to open after `t`.
    pub fn current_or_next(&self, t: f64) -> Option<&Contact> {
        self.at(t)
            .or_else(|| self.contacts.iter().find(|c| c.start > t))
    }

    /// Average data rate over the plan, bits per second: all the windows' bits over the
    /// span from the first window's start to the last one's end (for a periodic plan,
    /// rate times duty cycle). `None` for an empty plan.
    pub fn mean_rate_bps(&self) -> Option<f64> {
        let first = self.contacts.first()?;
        let last = self.contacts.last()?;
        let bits: f64 = self
            .contacts
            .iter()
            .map(|c| c.rate_bps * (c.end - c.start))
            .sum();
        let span = last.end - first.start;
        (span > 0.0 && bits.is_finite()).then(|| bits / span)
    }

    /// Earliest time >= `t` at which a transmission of `bits` can start and finish inside
    /// one window, with that window.
    pub fn earliest_fit(&self, t: f64, bits: f64) -> Option<(f64, &Contact)> {
        let i0 = self.contacts.partition_point(|c| c.end <= t);
        self.contacts[i0..].iter().find_map(|c| {
            let s = t.max(c.start);
            (s + bits / c.rate_bps <= c.end).then_some((s, c))
        })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn mean_rate_is_rate_times_duty_cycle() {
        let p = ContactPlan::new(vec![c(0.0, 100.0, 1.0), c(400.0, 500.0, 1.0)]).unwrap();
        // 2 x 100 s at 1000 bit/s over 500 s.
        assert!((p.mean_rate_bps().unwrap() - 400.0).abs() < 1e-9);
        assert_eq!(ContactPlan::default().mean_rate_bps(), None);
    }

    fn c(start: f64, end: f64, lt: f64) -> Contact {
        Contact {
            start,
            end,
            rate_bps: 1000.0,
            light_time_s: lt,
        }
    }

    #[test]
    fn finds_open_and_next_windows() {
        let p = ContactPlan::new(vec![c(0.0, 10.0, 1.0), c(20.0, 30.0, 2.0)]).unwrap();
        assert_eq!(p.at(5.0).unwrap().light_time_s, 1.0);
        assert!(p.at(15.0).is_none());
        assert_eq!(p.current_or_next(15.0).unwrap().start, 20.0);
        assert!(p.at(30.0).is_none());
        // 8000 bits at 1 kbit/s take 8 s: does not fit in what is left of window 1.
        let (s, w) = p.earliest_fit(5.0, 8000.0).unwrap();
        assert_eq!((s, w.start), (20.0, 20.0));
    }

    #[test]
    fn bad_plans_are_refused_with_the_index() {
        let e = ContactPlan::new(vec![c(0.0, 10.0, 1.0), c(5.0, 12.0, 1.0)]).unwrap_err();
        assert_eq!(e, ContactPlanError::Overlap { a: 0, b: 1 });
        let e = ContactPlan::new(vec![c(3.0, 1.0, 1.0)]).unwrap_err();
        assert!(e.to_string().starts_with("contact 0:"));
    }
}
