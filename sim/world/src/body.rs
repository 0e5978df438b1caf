//! Rover bodies: profiles ("carter" wheeled, "spot" legged) and kinematics on the surface.
//!
//! Kinematics: a unicycle `x' = v cos(yaw)`, `y' = v sin(yaw)`, `yaw' = omega`, integrated
//! with the midpoint yaw over a fixed substep; commands are clamped to the speed and
//! turn-rate limits and then rate-limited by the acceleration limits. The body then
//! settles on the surface: a least-squares plane `z = a + b u + c w` through the heights
//! under its contact points (wheels or feet; `u` forward, `w` left in the rover frame)
//! gives `z = a` at the reference point, pitch `atan(b)` (positive nose up) and roll
//! `atan(c)` (positive left side up).

use shared::scenario::world::{BodyModel, RoverSpec};

use super::terrain::Terrain;
use super::{Result, check_positive, invalid};
use vehicle::frame::{Pose2, wrap_angle};

/// How the body moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Locomotion {
    /// Wheeled differential drive.
    Wheeled,
    /// Legged.
    Legged,
}

/// Parameters of one rover body. Lengths metres, speeds m/s and rad/s, angles radians.
#[derive(Debug, Clone, PartialEq)]
pub struct BodyProfile {
    /// Which model this profile started from.
    pub model: BodyModel,
    pub locomotion: Locomotion,
    /// Body length (x) and width (y).
    pub length_m: f64,
    pub width_m: f64,
    /// Forward speed limit (the body does not drive backwards, as NoMaD's deploy).
    pub max_speed_mps: f64,
    /// Turn-rate limit.
    pub max_turn_rate_rps: f64,
    /// Forward acceleration limit.
    pub max_accel_mps2: f64,
    /// Turn acceleration limit.
    pub max_turn_accel_rps2: f64,
    /// Largest step up (rock) or down (crater, ditch) the body negotiates.
    pub max_step_m: f64,
    /// Tip-over limit on |roll| and |pitch|.
    pub max_tilt_rad: f64,
    /// Camera height above the contact plane at the reference point.
    pub camera_height_m: f64,
    /// Contact points (wheels, feet) as fractions of half length/half width: the four
    /// points `(+-f_x L/2, +-f_y W/2)`.
    pub contact_frac: [f64; 2],
}

impl BodyProfile {
    /// NVIDIA Carter-like wheeled rover: 0.7 m x 0.5 m, 0.5 m/s, 1 rad/s, 1 m/s^2,
    /// 2 rad/s^2, step 0.10 m, tip-over 25 deg, camera 0.5 m; wheels at the body's corners
    /// (`contact_frac = [0.8, 1.0]`).
    pub fn carter() -> Self {
        Self {
            model: BodyModel::Carter,
            locomotion: Locomotion::Wheeled,
            length_m: 0.7,
            width_m: 0.5,
            max_speed_mps: 0.5,
            max_turn_rate_rps: 1.0,
            max_accel_mps2: 1.0,
            max_turn_accel_rps2: 2.0,
            max_step_m: 0.10,
            max_tilt_rad: 25f64.to_radians(),
            camera_height_m: 0.5,
            contact_frac: [0.8, 1.0],
        }
    }

    /// Boston Dynamics Spot-like legged rover: 1.1 m x 0.5 m, 0.6 m/s, 1 rad/s, 1 m/s^2,
    /// 2 rad/s^2, step 0.30 m, tip-over 35 deg, camera 0.6 m; feet under the hips
    /// (`contact_frac = [0.8, 0.8]`).
    pub fn spot() -> Self {
        Self {
            model: BodyModel::Spot,
            locomotion: Locomotion::Legged,
            length_m: 1.1,
            width_m: 0.5,
            max_speed_mps: 0.6,
            max_turn_rate_rps: 1.0,
            max_accel_mps2: 1.0,
            max_turn_accel_rps2: 2.0,
            max_step_m: 0.30,
            max_tilt_rad: 35f64.to_radians(),
            camera_height_m: 0.6,
            contact_frac: [0.8, 0.8],
        }
    }

    /// The profile of `spec.model` with the spec's overrides applied and checked.
    pub fn from_spec(spec: &RoverSpec) -> Result<Self> {
        let mut p = match spec.model {
            BodyModel::Carter => Self::carter(),
            BodyModel::Spot => Self::spot(),
        };
        let set = |field: &str, v: Option<f64>, target: &mut f64| -> Result<()> {
            if let Some(v) = v {
                check_positive(&format!("rover.{field}"), v)?;
                *target = v;
            }
            Ok(())
        };
        set("length_m", spec.length_m, &mut p.length_m)?;
        set("width_m", spec.width_m, &mut p.width_m)?;
        set("max_speed_mps", spec.max_speed_mps, &mut p.max_speed_mps)?;
        set(
            "max_turn_rate_rps",
            spec.max_turn_rate_rps,
            &mut p.max_turn_rate_rps,
        )?;
        set("max_accel_mps2", spec.max_accel_mps2, &mut p.max_accel_mps2)?;
        set("max_step_m", spec.max_step_m, &mut p.max_step_m)?;
        set(
            "camera_height_m",
            spec.camera_height_m,
            &mut p.camera_height_m,
        )?;
        if let Some(deg) = spec.max_tilt_deg {
            if !(deg > 0.0 && deg < 90.0) {
                return Err(invalid(
                    "rover.max_tilt_deg",
                    format!("must be in (0, 90), got {deg}"),
                ));
            }
            p.max_tilt_rad = deg.to_radians();
        }
        Ok(p)
    }

    /// Radius of the circle circumscribing the body rectangle, metres.
    pub fn footprint_radius_m(&self) -> f64 {
        0.5 * self.length_m.hypot(self.width_m)
    }

    /// The four contact points in the rover frame (front-left, front-right, rear-left,
    /// rear-right).
    pub fn contact_points(&self) -> [[f64; 2]; 4] {
        let u = 0.5 * self.length_m * self.contact_frac[0];
        let w = 0.5 * self.width_m * self.contact_frac[1];
        [[u, w], [u, -w], [-u, w], [-u, -w]]
    }

    /// Points sampling the body rectangle in the rover frame: a 5 x 3 grid over length and
    /// width (corners, edge midpoints and interior) used by the safety check.
    pub fn footprint_samples(&self) -> Vec<[f64; 2]> {
        let mut out = Vec::with_capacity(15);
        for i in 0..5 {
            let u = self.length_m * (i as f64 / 4.0 - 0.5);
            for j in 0..3 {
                let w = self.width_m * (j as f64 / 2.0 - 0.5);
                out.push([u, w]);
            }
        }
        out
    }
}

/// The body's state on the terrain.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BodyState {
    /// Planar pose of the reference point (body centre).
    pub pose: Pose2,
    /// Height of the contact plane at the reference point, metres.
    pub z: f64,
    /// Pitch, radians, positive nose up.
    pub pitch: f64,
    /// Roll, radians, positive left side up.
    pub roll: f64,
    /// Forward speed, m/s.
    pub v: f64,
    /// Turn rate, rad/s.
    pub omega: f64,
}

/// Contact plane under the body at `pose`: `(z, pitch, roll)`, or `None` when a contact
/// point is off the terrain.
pub fn settle(profile: &BodyProfile, terrain: &Terrain, pose: Pose2) -> Option<(f64, f64, f64)> {
    let pts = profile.contact_points();
    let mut hs = [0.0; 4];
    for (h, p) in hs.iter_mut().zip(pts.iter()) {
        let w = pose.to_world(*p);
        *h = terrain.height_at(w[0], w[1])?;
    }
    Some(fit_plane(&pts, &hs))
}

/// Least-squares plane `z = a + b u + c w` through `(u_i, w_i, h_i)`: returns
/// `(a at u = w = 0, atan(b), atan(c))`. Solved from the centred 2 x 2 normal equations.
pub fn fit_plane(pts: &[[f64; 2]], hs: &[f64]) -> (f64, f64, f64) {
    let n = pts.len().min(hs.len()) as f64;
    if n == 0.0 {
        return (0.0, 0.0, 0.0);
    }
    let mu = pts.iter().map(|p| p[0]).sum::<f64>() / n;
    let mw = pts.iter().map(|p| p[1]).sum::<f64>() / n;
    let mh = hs.iter().sum::<f64>() / n;
    let (mut suu, mut sww, mut suw, mut suh, mut swh) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (p, h) in pts.iter().zip(hs) {
        let (du, dw, dh) = (p[0] - mu, p[1] - mw, h - mh);
        suu += du * du;
        sww += dw * dw;
        suw += du * dw;
        suh += du * dh;
        swh += dw * dh;
    }
    let det = suu * sww - suw * suw;
    let (b, c) = if det.abs() > 1e-12 {
        ((suh * sww - swh * suw) / det, (swh * suu - suh * suw) / det)
    } else {
        (0.0, 0.0)
    };
    let a = mh - b * mu - c * mw;
    (a, b.atan(), c.atan())
}

/// Advances `state` by `dt` seconds under the command `(v_cmd, omega_cmd)`: clamp to
/// `[0, max_speed]` and `[-max_turn_rate, max_turn_rate]`, move `v` and `omega` toward the
/// command by at most `max_accel dt` and `max_turn_accel dt`, integrate the unicycle with
/// the midpoint yaw, then settle on the surface. Returns `None` (state unchanged) when the
/// new pose has a contact point off the terrain.
pub fn integrate(
    profile: &BodyProfile,
    terrain: &Terrain,
    state: &BodyState,
    v_cmd: f64,
    omega_cmd: f64,
    dt: f64,
) -> Option<BodyState> {
    let v_target = if v_cmd.is_finite() {
        v_cmd.clamp(0.0, profile.max_speed_mps)
    } else {
        0.0
    };
    let w_target = if omega_cmd.is_finite() {
        omega_cmd.clamp(-profile.max_turn_rate_rps, profile.max_turn_rate_rps)
    } else {
        0.0
    };
    let dv = profile.max_accel_mps2 * dt;
    let dw = profile.max_turn_accel_rps2 * dt;
    let v = state.v + (v_target - state.v).clamp(-dv, dv);
    let omega = state.omega + (w_target - state.omega).clamp(-dw, dw);
    let yaw_mid = state.pose.yaw + 0.5 * omega * dt;
    let pose = Pose2::new(
        state.pose.x + v * yaw_mid.cos() * dt,
        state.pose.y + v * yaw_mid.sin() * dt,
        wrap_angle(state.pose.yaw + omega * dt),
    );
    let (z, pitch, roll) = settle(profile, terrain, pose)?;
    Some(BodyState {
        pose,
        z,
        pitch,
        roll,
        v,
        omega,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn plane_fit_recovers_pitch_and_roll() {
        let p = BodyProfile::carter();
        let pts = p.contact_points();
        // z = 1 + 0.2 u + (-0.1) w
        let hs: Vec<f64> = pts.iter().map(|q| 1.0 + 0.2 * q[0] - 0.1 * q[1]).collect();
        let (a, pitch, roll) = fit_plane(&pts, &hs);
        assert!((a - 1.0).abs() < 1e-12);
        assert!((pitch - 0.2f64.atan()).abs() < 1e-12);
        assert!((roll + 0.1f64.atan()).abs() < 1e-12);
    }

    #[test]
    fn limits_are_respected() {
        let p = BodyProfile::carter();
        let t = Terrain::flat([10.0, 10.0], 0.1, [100; 3]).unwrap();
        let mut s = BodyState {
            pose: Pose2::new(2.0, 5.0, 0.0),
            ..Default::default()
        };
        let dt = 0.01;
        // Acceleration limit: after 0.1 s at most 0.1 m/s.
        for _ in 0..10 {
            s = integrate(&p, &t, &s, 10.0, 10.0, dt).unwrap();
        }
        assert!((s.v - 0.1).abs() < 1e-9, "{}", s.v);
        assert!((s.omega - 0.2).abs() < 1e-9, "{}", s.omega);
        for _ in 0..200 {
            s = integrate(&p, &t, &s, 10.0, -10.0, dt).unwrap();
        }
        assert!((s.v - p.max_speed_mps).abs() < 1e-9);
        assert!((s.omega + p.max_turn_rate_rps).abs() < 1e-9);
        // No reverse.
        for _ in 0..200 {
            s = integrate(&p, &t, &s, -1.0, 0.0, dt).unwrap();
        }
        assert_eq!(s.v, 0.0);
    }

    #[test]
    fn straight_drive_covers_v_t() {
        let p = BodyProfile::spot();
        let t = Terrain::flat([10.0, 10.0], 0.1, [100; 3]).unwrap();
        let mut s = BodyState {
            pose: Pose2::new(2.0, 5.0, 0.0),
            v: p.max_speed_mps,
            ..Default::default()
        };
        for _ in 0..500 {
            s = integrate(&p, &t, &s, 1.0, 0.0, 0.01).unwrap();
        }
        assert!((s.pose.x - 5.0).abs() < 1e-9 && (s.pose.y - 5.0).abs() < 1e-12);
    }

    #[test]
    fn overrides_apply_and_bad_ones_name_the_field() {
        let spec: RoverSpec = toml::from_str(
            "model = \"spot\"\nstart = [1.0, 2.0, 0.0]\nmax_step_m = 0.2\nmax_tilt_deg = 30.0\n",
        )
        .unwrap();
        let p = BodyProfile::from_spec(&spec).unwrap();
        assert_eq!(p.max_step_m, 0.2);
        assert!((p.max_tilt_rad - 30f64.to_radians()).abs() < 1e-12);
        assert_eq!(p.length_m, 1.1);
        let mut bad = spec.clone();
        bad.max_speed_mps = Some(-1.0);
        let e = BodyProfile::from_spec(&bad).unwrap_err().to_string();
        assert!(e.contains("rover.max_speed_mps"), "{e}");
    }
}
