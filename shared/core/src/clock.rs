//! The mission clock shared by all processes.
//!
//! Mission time is seconds on the mission's own time line. Every process derives it from
//! the same three numbers, passed on its command line by whoever starts it:
//!
//! ```text
//! mission_time(wall) = mission_start_s + (wall - epoch) * time_scale
//! ```
//!
//! `epoch` is a Unix time (milliseconds) shared by all processes, `time_scale` is how
//! many mission seconds pass per wall second. At `time_scale = 100` a 50-minute one-way
//! light time takes 30 wall seconds; at `time_scale = 2000` a two-day outage takes under
//! 90 wall seconds. Every message carries its generation time on this clock.
//!
//! # Lock-step
//! In a lock-step rehearsal (`ground rehearse --lockstep`) no process reads the wall
//! clock for mission time: the rehearsal advances a simulated clock tick by tick
//! ([`lockstep`]), each process sets its [`lockstep::set`] time from the tick it
//! receives, and [`MissionClock::now`] returns that time. A slow cycle takes as long as
//! it takes; simulated time waits for it.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// Largest time scale accepted (mission seconds per wall second).
pub const MAX_TIME_SCALE: f64 = 1.0e5;

/// Errors in clock parameters.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ClockError {
    #[error("time_scale must be a finite number in (0, {MAX_TIME_SCALE}], got {0}")]
    BadScale(f64),
    #[error("mission_start_s must be finite, got {0}")]
    BadStart(f64),
}

/// The mission clock: a shared epoch, the mission time at the epoch, and a time scale.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MissionClock {
    /// Wall-clock instant at which mission time equals `mission_start_s`, Unix ms.
    pub epoch_unix_ms: i64,
    /// Mission time at the epoch, seconds.
    pub mission_start_s: f64,
    /// Mission seconds per wall second.
    pub time_scale: f64,
}

impl MissionClock {
    /// A clock with the given epoch, start and scale.
    pub fn new(
        epoch_unix_ms: i64,
        mission_start_s: f64,
        time_scale: f64,
    ) -> Result<Self, ClockError> {
        if !(time_scale.is_finite() && time_scale > 0.0 && time_scale <= MAX_TIME_SCALE) {
            return Err(ClockError::BadScale(time_scale));
        }
        if !mission_start_s.is_finite() {
            return Err(ClockError::BadStart(mission_start_s));
        }
        Ok(Self {
            epoch_unix_ms,
            mission_start_s,
            time_scale,
        })
    }

    /// A clock whose epoch is `delay` from now.
    pub fn starting_in(
        delay: Duration,
        mission_start_s: f64,
        time_scale: f64,
    ) -> Result<Self, ClockError> {
        let epoch = unix_ms_now() + delay.as_millis() as i64;
        Self::new(epoch, mission_start_s, time_scale)
    }

    /// Mission time at a wall-clock instant given in Unix milliseconds (fractional).
    pub fn mission_at_unix_ms(&self, unix_ms: f64) -> f64 {
        self.mission_start_s + (unix_ms - self.epoch_unix_ms as f64) / 1000.0 * self.time_scale
    }

    /// Mission time now, seconds (the lock-step time when [`lockstep`] is on).
    pub fn now(&self) -> f64 {
        match lockstep::now() {
            Some(t) => t,
            None => self.mission_at_unix_ms(unix_ms_now_f64()),
        }
    }

    /// Wall-clock time from now until the mission clock reads `mission_t`
    /// (zero if it already has).
    pub fn wall_until(&self, mission_t: f64) -> Duration {
        let dt = (mission_t - self.now()) / self.time_scale;
        if dt.is_finite() && dt > 0.0 {
            Duration::from_secs_f64(dt.min(1.0e6))
        } else {
            Duration::ZERO
        }
    }

    /// Converts a mission-time span to the wall-clock span it takes.
    pub fn wall_span(&self, mission_s: f64) -> Duration {
        let w = mission_s / self.time_scale;
        if w.is_finite() && w > 0.0 {
            Duration::from_secs_f64(w.min(1.0e6))
        } else {
            Duration::ZERO
        }
    }

    /// Command-line form understood by every process (`--clock-epoch-ms E --mission-start S --time-scale X`).
    pub fn to_args(&self) -> Vec<String> {
        vec![
            "--clock-epoch-ms".into(),
            self.epoch_unix_ms.to_string(),
            "--mission-start".into(),
            format!("{}", self.mission_start_s),
            "--time-scale".into(),
            format!("{}", self.time_scale),
        ]
    }
}

/// Unix time now in whole milliseconds.
pub fn unix_ms_now() -> i64 {
    unix_ms_now_f64() as i64
}

/// Unix time now in milliseconds with sub-millisecond precision.
pub fn unix_ms_now_f64() -> f64 {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_secs_f64() * 1000.0,
        Err(_) => 0.0,
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn scale_maps_wall_to_mission_time() {
        let c = MissionClock::new(1_000_000, 50.0, 100.0).unwrap();
        assert_eq!(c.mission_at_unix_ms(1_000_000.0), 50.0);
        assert!((c.mission_at_unix_ms(1_001_500.0) - 200.0).abs() < 1e-9);
        // A 50-minute light time takes 30 wall seconds at scale 100.
        assert_eq!(c.wall_span(3000.0), Duration::from_secs(30));
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(MissionClock::new(0, 0.0, 0.0).is_err());
        assert!(MissionClock::new(0, 0.0, f64::NAN).is_err());
        assert!(MissionClock::new(0, f64::INFINITY, 1.0).is_err());
        assert!(MissionClock::new(0, 0.0, 1.0e9).is_err());
    }

    #[test]
    fn now_advances_at_the_scale() {
        let c = MissionClock::starting_in(Duration::ZERO, 0.0, 1000.0).unwrap();
        let a = c.now();
        std::thread::sleep(Duration::from_millis(20));
        let b = c.now();
        assert!(b - a >= 15.0, "{a} -> {b}");
    }
}

/// The process's lock-step time: off until [`lockstep::set`] is first called; from then
/// on [`MissionClock::now`] returns the last time set. One simulated clock per process,
/// advanced only by the rehearsal's ticks.
pub mod lockstep {
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

    static ON: AtomicBool = AtomicBool::new(false);
    static T: AtomicU64 = AtomicU64::new(0);

    /// Sets the mission time (and turns lock-step on).
    pub fn set(t: f64) {
        T.store(t.to_bits(), Ordering::SeqCst);
        ON.store(true, Ordering::SeqCst);
    }

    /// The lock-step time, if lock-step is on.
    pub fn now() -> Option<f64> {
        ON.load(Ordering::SeqCst)
            .then(|| f64::from_bits(T.load(Ordering::SeqCst)))
    }

    /// Whether this process runs in lock-step.
    pub fn is_on() -> bool {
        ON.load(Ordering::SeqCst)
    }

    /// A tick or its acknowledgement: tick number and mission time (16 bytes, little
    /// endian: `u64` then `f64`).
    pub fn encode(k: u64, t: f64) -> [u8; 16] {
        let mut b = [0u8; 16];
        b[..8].copy_from_slice(&k.to_le_bytes());
        b[8..].copy_from_slice(&t.to_le_bytes());
        b
    }

    /// Decodes [`encode`]'s bytes; `None` for anything else.
    pub fn decode(b: &[u8]) -> Option<(u64, f64)> {
        let k = u64::from_le_bytes(b.get(..8)?.try_into().ok()?);
        let t = f64::from_le_bytes(b.get(8..16)?.try_into().ok()?);
        (b.len() == 16 && t.is_finite()).then_some((k, t))
    }
}
