//! The seam between System 2 (risk maps) and the diffusion sampler (guidance).
//!
//! A trajectory is a sequence of `N_u` waypoints in the rover frame at the time of
//! planning: metres, x forward, y left, the rover itself at the origin (the origin is
//! *not* one of the waypoints). `c_risk(u) <= 0` iff the trajectory is in the safe set
//! (the paper's eq. 4 with the swept footprint): the largest CVaR along the waypoints
//! and the segments between them (starting from the origin), minus gamma.

/// A risk constraint on rover-frame trajectories.
///
/// Implementations must treat any non-finite input or internal value as unsafe:
/// `c_risk` then returns `f32::INFINITY`, never a value `<= 0`.
pub trait RiskConstraint {
    /// Exact (non-smooth) constraint value: `max CVaR along the swept trajectory - gamma`.
    /// `<= 0` means safe.
    fn c_risk(&self, waypoints: &[[f32; 2]]) -> f32;

    /// For deciding safety only: equal to [`RiskConstraint::c_risk`] when that is
    /// `<= 0`; otherwise some value `> 0` (an implementation may stop at the first unsafe
    /// part of the trajectory). The default is `c_risk`.
    fn c_risk_or_unsafe(&self, waypoints: &[[f32; 2]]) -> f32 {
        self.c_risk(waypoints)
    }

    /// For deciding safety only, where the value itself is not used: `<= 0` exactly when
    /// [`RiskConstraint::c_risk`] is (the same decision), but when safe it may be any upper
    /// bound of `c_risk` that is `<= 0`, and when unsafe some value `> 0`. An
    /// implementation may decide a trajectory from bounds over regions of the map without
    /// visiting its samples. The default is [`RiskConstraint::c_risk_or_unsafe`].
    fn c_risk_bound(&self, waypoints: &[[f32; 2]]) -> f32 {
        self.c_risk_or_unsafe(waypoints)
    }

    /// Differentiable surrogate of `c_risk` (smooth interpolation, soft maximum) for
    /// classifier guidance. Writes d(c_smooth)/d(waypoint_i) into `grad` (same length as
    /// `waypoints`) and returns the smooth value.
    fn c_risk_smooth(&self, waypoints: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32;

    /// Index of the first waypoint whose segment (from the previous waypoint, or from
    /// the origin for index 0) is unsafe; `None` if the whole trajectory is safe.
    /// Used by the safety filter to truncate a trajectory before its first unsafe
    /// waypoint. The default evaluates growing prefixes with [`RiskConstraint::c_risk`].
    fn first_unsafe(&self, waypoints: &[[f32; 2]]) -> Option<usize> {
        (0..waypoints.len()).find(|&i| {
            let c = self.c_risk(&waypoints[..=i]);
            c.is_nan() || c > 0.0
        })
    }

    /// Whether standing still at the origin is safe (the rover starts in the safe set).
    fn start_is_safe(&self) -> bool {
        let c = self.c_risk(&[[0.0, 0.0]]);
        c.is_finite() && c <= 0.0
    }
}
