//! Predicted stage times of a command from the contact plans and light times (what the
//! console and the rehearsal report show beside what happened, and what they flag as
//! overdue).
//!
//! The prediction assumes an empty link (a command goes first: commands have the highest
//! priority) and no loss:
//! - **radiated** at the first uplink contact open at or after it was sent;
//! - **at the rover** one light time (of that contact) later;
//! - **answered**: the rover answers at once; the answer is radiated at the first
//!   downlink contact open at or after that and is on the ground one downlink light time
//!   later. The `applied` answer follows one planning cycle later (its own downlink
//!   contact and light time).

use serde::Serialize;

use crate::protocol::ContactWindowInfo;

/// A planning cycle at the rover, seconds (the time from receipt to application).
const APPLY_S: f64 = 0.25;

/// The predicted mission times of a command's stages (`None`: no contact in the plan).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, serde::Deserialize)]
pub struct StagePrediction {
    pub radiated: Option<f64>,
    pub at_rover: Option<f64>,
    pub answered: Option<f64>,
    pub applied_known: Option<f64>,
}

/// The start of the first contact open at or after `t`, and its light time.
pub fn next_open(contacts: &[ContactWindowInfo], t: f64) -> Option<(f64, f64)> {
    contacts
        .iter()
        .filter(|c| c.end > t && c.start.is_finite() && c.light_time_s.is_finite())
        .map(|c| (c.start.max(t), c.light_time_s))
        .min_by(|a, b| a.0.total_cmp(&b.0))
}

/// The predicted stages of a command sent at `sent` (see the module documentation).
pub fn predict(
    uplink: &[ContactWindowInfo],
    downlink: &[ContactWindowInfo],
    sent: f64,
) -> StagePrediction {
    let Some((radiated, up_lt)) = next_open(uplink, sent) else {
        return StagePrediction::default();
    };
    let at_rover = radiated + up_lt;
    let down = |t: f64| next_open(downlink, t).map(|(s, lt)| s + lt);
    StagePrediction {
        radiated: Some(radiated),
        at_rover: Some(at_rover),
        answered: down(at_rover),
        applied_known: down(at_rover + APPLY_S),
    }
}

/// Slack before a stage counts as overdue: 5 s plus 10 % of the predicted wait.
pub fn overdue_after(predicted: f64, from: f64) -> f64 {
    predicted + 5.0 + 0.1 * (predicted - from).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(start: f64, end: f64, lt: f64) -> ContactWindowInfo {
        ContactWindowInfo {
            start,
            end,
            rate_bps: 1000.0,
            light_time_s: lt,
        }
    }

    #[test]
    fn a_command_sent_in_a_pass_is_answered_at_the_next_downlink_pass() {
        // Mars relay: 20-min passes every 2 h, 8 min light time. Sent 15 min into the
        // first pass: it arrives at 23 min, after the pass ended (20 min), so its
        // answer waits for the next pass at 120 min and lands at 128 min.
        let up = [c(0.0, 1200.0, 480.0), c(7200.0, 8400.0, 480.0)];
        let p = predict(&up, &up, 900.0);
        assert_eq!(p.radiated, Some(900.0));
        assert_eq!(p.at_rover, Some(1380.0));
        assert_eq!(p.answered, Some(7680.0));
        // Sent in the outage: radiated at the next pass.
        let q = predict(&up, &up, 3000.0);
        assert_eq!(q.radiated, Some(7200.0));
        assert_eq!(q.at_rover, Some(7680.0));
        assert_eq!(q.answered, Some(7680.0 + 480.0));
        // No contact left: nothing predicted.
        assert_eq!(predict(&up, &up, 9000.0), StagePrediction::default());
    }

    #[test]
    fn overdue_has_slack_that_grows_with_the_wait() {
        assert_eq!(overdue_after(100.0, 100.0), 105.0);
        assert_eq!(overdue_after(580.0, 100.0), 633.0);
    }
}
