//! Rate limiting of log lines and reports that outside input can cause (refused
//! bundles, forged envelopes): a flood must not grow a log file or a report stream
//! without bound, and what was held back is still counted.

use std::time::{Duration, Instant};

/// At most `burst` events per `period` pass; the rest are counted.
#[derive(Debug, Clone)]
pub struct Throttle {
    period: Duration,
    burst: u32,
    window_start: Option<Instant>,
    in_window: u32,
    held_back: u64,
}

impl Throttle {
    pub fn new(burst: u32, period: Duration) -> Self {
        Self {
            period,
            burst,
            window_start: None,
            in_window: 0,
            held_back: 0,
        }
    }

    /// Whether this event may be logged (or reported) now. `Some(n)`: yes, and `n`
    /// events were held back since the last one that passed; `None`: held back.
    pub fn allow(&mut self) -> Option<u64> {
        self.allow_at(Instant::now())
    }

    pub fn allow_at(&mut self, now: Instant) -> Option<u64> {
        let fresh = self
            .window_start
            .is_none_or(|s| now.duration_since(s) >= self.period);
        if fresh {
            self.window_start = Some(now);
            self.in_window = 0;
        }
        if self.in_window < self.burst {
            self.in_window += 1;
            Some(std::mem::take(&mut self.held_back))
        } else {
            self.held_back += 1;
            None
        }
    }
}

impl Default for Throttle {
    /// Ten per ten seconds.
    fn default() -> Self {
        Self::new(10, Duration::from_secs(10))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_a_burst_then_counts_until_the_next_period() {
        let mut t = Throttle::new(3, Duration::from_secs(1));
        let t0 = Instant::now();
        let passed: Vec<_> = (0..10).map(|_| t.allow_at(t0)).collect();
        assert_eq!(passed.iter().filter(|p| p.is_some()).count(), 3);
        assert_eq!(t.allow_at(t0 + Duration::from_millis(1500)), Some(7));
    }
}
