//! Range checks on command values. A command that fails is rejected with the reason.

use super::envelope::ProtocolError;
use super::payload::{
    Command, GoalImage, GuidanceSettings, KeepOutZone, MIN_PREDICTION_PERIOD_S, RiskSettings,
};

/// Most keep-out zones in force at once.
pub const MAX_KEEP_OUT_ZONES: usize = 16;
/// Most vertices of a keep-out polygon.
pub const MAX_ZONE_VERTICES: usize = 64;
/// Largest coordinate of a keep-out vertex, metres.
pub const MAX_ZONE_COORD_M: f64 = 1.0e6;

/// Checks a set of keep-out zones: count, unique names, polygons (3..=64 finite
/// vertices, a simple polygon with an area), finite expiry.
pub fn validate_zones(zones: &[KeepOutZone]) -> Result<(), ProtocolError> {
    if zones.len() > MAX_KEEP_OUT_ZONES {
        return Err(out_of_range(format!(
            "{} keep-out zones, at most {MAX_KEEP_OUT_ZONES}",
            zones.len()
        )));
    }
    for (i, z) in zones.iter().enumerate() {
        z.validate()?;
        if zones[..i].iter().any(|o| o.name == z.name) {
            return Err(out_of_range(format!(
                "keep-out zone name '{}' is used twice",
                z.name
            )));
        }
    }
    Ok(())
}

impl KeepOutZone {
    pub fn validate(&self) -> Result<(), ProtocolError> {
        let name = &self.name;
        if name.is_empty() || name.len() > MAX_LABEL_BYTES {
            return Err(out_of_range(format!(
                "keep-out zone name must be 1..={MAX_LABEL_BYTES} bytes, got {}",
                name.len()
            )));
        }
        let n = self.polygon.len();
        if !(3..=MAX_ZONE_VERTICES).contains(&n) {
            return Err(out_of_range(format!(
                "keep-out zone '{name}' has {n} vertices, needs 3..={MAX_ZONE_VERTICES}"
            )));
        }
        if let Some(p) = self.polygon.iter().find(|p| {
            !p.iter()
                .all(|v| v.is_finite() && v.abs() <= MAX_ZONE_COORD_M)
        }) {
            return Err(out_of_range(format!(
                "keep-out zone '{name}': vertex {p:?} must be finite and within {MAX_ZONE_COORD_M} m"
            )));
        }
        let v = &self.polygon;
        // Simple: no two non-adjacent edges cross.
        let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
            (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
        };
        for i in 0..n {
            for j in i + 1..n {
                if j == i + 1 || (i == 0 && j == n - 1) {
                    continue;
                }
                let (a, b) = (v[i], v[(i + 1) % n]);
                let (c, d) = (v[j], v[(j + 1) % n]);
                let (d1, d2) = (cross(a, b, c), cross(a, b, d));
                let (d3, d4) = (cross(c, d, a), cross(c, d, b));
                if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
                    return Err(out_of_range(format!(
                        "keep-out zone '{name}': edges {i} and {j} cross (the polygon must be simple)"
                    )));
                }
            }
        }
        let area2: f64 = (0..n)
            .map(|i| {
                let (a, b) = (v[i], v[(i + 1) % n]);
                a[0] * b[1] - b[0] * a[1]
            })
            .sum();
        if area2.abs() < 2.0e-4 {
            return Err(out_of_range(format!(
                "keep-out zone '{name}' has no area (its vertices are in a line or repeated)"
            )));
        }
        if let Some(e) = self.expires_at
            && !e.is_finite()
        {
            return Err(out_of_range(format!(
                "keep-out zone '{name}': expires_at must be a finite mission time, got {e}"
            )));
        }
        Ok(())
    }
}

/// Largest goal image side, pixels.
pub const MAX_GOAL_IMAGE_SIDE: u32 = 1024;
/// Most goals in one route.
pub const MAX_ROUTE_GOALS: usize = 32;
/// Longest goal label, bytes.
pub const MAX_LABEL_BYTES: usize = 64;
/// Largest gamma accepted (CVaR of the normalised cost is far below this).
pub const MAX_GAMMA: f64 = 100.0;
/// Longest patience before a latched safe stop, seconds (a week).
pub const MAX_STOP_AFTER_S: f64 = 7.0 * 86_400.0;
/// Number of diffusion steps of the shipped model; projection's t1, t2 must not exceed it.
pub const DIFFUSION_STEPS: u32 = 10;

fn out_of_range(msg: String) -> ProtocolError {
    ProtocolError::OutOfRange(msg)
}

impl Command {
    /// Checks every value; the error names the field and the allowed range.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        match self {
            Command::Goal { goal } => goal.validate(),
            Command::Route { goals } => {
                if goals.is_empty() {
                    return Err(out_of_range("route must hold at least one goal".into()));
                }
                if goals.len() > MAX_ROUTE_GOALS {
                    return Err(out_of_range(format!(
                        "route holds {} goals, at most {MAX_ROUTE_GOALS}",
                        goals.len()
                    )));
                }
                for (i, g) in goals.iter().enumerate() {
                    g.validate()
                        .map_err(|e| out_of_range(format!("route goal {i}: {e}")))?;
                }
                Ok(())
            }
            Command::RiskSettings { settings } => settings.validate(),
            Command::Mode { .. } => Ok(()),
            Command::KeepOut { zones } => validate_zones(zones),
            Command::PredictionState { period_s: None } => Ok(()),
            Command::PredictionState { period_s: Some(p) } => {
                if p.is_finite() && (MIN_PREDICTION_PERIOD_S..=MAX_STOP_AFTER_S).contains(p) {
                    Ok(())
                } else {
                    Err(out_of_range(format!(
                        "prediction_state period_s must be in [{MIN_PREDICTION_PERIOD_S}, {MAX_STOP_AFTER_S}] s, got {p}"
                    )))
                }
            }
        }
    }
}

impl GoalImage {
    pub fn validate(&self) -> Result<(), ProtocolError> {
        if let Some(p) = self.at
            && !p
                .iter()
                .all(|v| v.is_finite() && v.abs() <= MAX_ZONE_COORD_M)
        {
            return Err(out_of_range(format!(
                "goal '{}': position {p:?} must be finite and within {MAX_ZONE_COORD_M} m",
                self.label
            )));
        }
        if self.label.len() > MAX_LABEL_BYTES {
            return Err(out_of_range(format!(
                "goal label is {} bytes, at most {MAX_LABEL_BYTES}",
                self.label.len()
            )));
        }
        let (w, h) = png_size(&self.png)
            .map_err(|e| out_of_range(format!("goal image '{}': {e}", self.label)))?;
        if w == 0 || h == 0 || w > MAX_GOAL_IMAGE_SIDE || h > MAX_GOAL_IMAGE_SIDE {
            return Err(out_of_range(format!(
                "goal image '{}' is {w}x{h}, sides must be 1..={MAX_GOAL_IMAGE_SIDE}",
                self.label
            )));
        }
        Ok(())
    }
}

/// Width and height of a PNG, after checking it is 8-bit RGB or RGBA with sides of at
/// most [`MAX_GOAL_IMAGE_SIDE`] and that the whole image decodes (every chunk's CRC and
/// the compressed image data, not only the header: a corrupt goal image accepted here
/// would safe-stop the rover when it is used).
pub fn png_size(bytes: &[u8]) -> Result<(u32, u32), String> {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    // The decoder never needs more than one goal image's worth of memory.
    let side = MAX_GOAL_IMAGE_SIDE as usize;
    decoder.set_limits(png::Limits {
        bytes: side * side * 4 + (1 << 16),
    });
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("not a PNG image: {e}"))?;
    let info = reader.info();
    let ok_color = matches!(info.color_type, png::ColorType::Rgb | png::ColorType::Rgba);
    if !ok_color || info.bit_depth != png::BitDepth::Eight {
        return Err(format!(
            "PNG must be 8-bit RGB or RGBA, got {:?} {:?}",
            info.color_type, info.bit_depth
        ));
    }
    let (w, h) = (info.width, info.height);
    if w == 0 || h == 0 || w > MAX_GOAL_IMAGE_SIDE || h > MAX_GOAL_IMAGE_SIDE {
        return Err(format!(
            "image is {w}x{h}, sides must be 1..={MAX_GOAL_IMAGE_SIDE}"
        ));
    }
    let mut buf = vec![
        0u8;
        reader
            .output_buffer_size()
            .unwrap_or(usize::MAX)
            .min(side * side * 4)
    ];
    reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG image data does not decode: {e}"))?;
    reader
        .finish()
        .map_err(|e| format!("PNG does not end properly: {e}"))?;
    Ok((w, h))
}

impl RiskSettings {
    pub fn validate(&self) -> Result<(), ProtocolError> {
        if !self.gamma.is_finite() {
            return Err(out_of_range(format!(
                "gamma must be a finite number, got {}",
                self.gamma
            )));
        }
        if !(0.0..=MAX_GAMMA).contains(&self.gamma) {
            return Err(out_of_range(format!(
                "gamma must be in [0, {MAX_GAMMA}], got {}",
                self.gamma
            )));
        }
        if !(self.alpha.is_finite() && self.alpha > 0.0 && self.alpha <= 1.0) {
            return Err(out_of_range(format!(
                "alpha must be in (0, 1], got {}",
                self.alpha
            )));
        }
        if let Some(e) = self.escape_gamma
            && !(e.is_finite() && e >= self.gamma && e <= MAX_GAMMA)
        {
            return Err(out_of_range(format!(
                "escape_gamma must be a finite number in [gamma, {MAX_GAMMA}] = [{}, {MAX_GAMMA}] (or absent: never escape), got {e}",
                self.gamma
            )));
        }
        if let Some(s) = self.stop_after_s
            && !(s.is_finite() && (0.0..=MAX_STOP_AFTER_S).contains(&s))
        {
            return Err(out_of_range(format!(
                "stop_after_s must be a finite number of seconds in [0, {MAX_STOP_AFTER_S}] (or absent: never latch), got {s}"
            )));
        }
        if !(1..=256).contains(&self.samples) {
            return Err(out_of_range(format!(
                "samples (N) must be in 1..=256, got {}",
                self.samples
            )));
        }
        self.guidance.validate()
    }
}

impl GuidanceSettings {
    /// Checks the setting against [`check_eta`] and [`check_projection`] with the shipped
    /// model's [`DIFFUSION_STEPS`]: the bounds the planner applies too.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        match *self {
            GuidanceSettings::None | GuidanceSettings::Filter => Ok(()),
            GuidanceSettings::Classifier { eta } => check_eta(eta).map_err(out_of_range),
            GuidanceSettings::Projection {
                t1,
                t2,
                a,
                max_rejections,
                max_projection_iters,
            } => check_projection(
                Thresholds {
                    t1: u64::from(t1),
                    t2: u64::from(t2),
                    steps: u64::from(DIFFUSION_STEPS),
                },
                a,
                max_rejections,
                max_projection_iters,
            )
            .map_err(out_of_range),
        }
    }
}

/// Largest classifier guidance weight `eta`.
pub const MAX_ETA: f64 = 1.0e6;
/// Most redraws of `w` per sample and step (projection's rejection sampling).
pub const MAX_REJECTIONS: u32 = 1000;
/// Most iterations per projection kind, sample and step.
pub const MAX_PROJECTION_ITERS: u32 = 1000;

/// Projection's thresholds and the length of the diffusion schedule they refer to.
#[derive(Debug, Clone, Copy)]
pub struct Thresholds {
    pub t1: u64,
    pub t2: u64,
    /// The schedule's number of training steps `T`: `t1 <= t2 <= T`.
    pub steps: u64,
}

/// The one check of the classifier's weight, used by the command gate and the planner:
/// finite and in `[0, MAX_ETA]`.
pub fn check_eta(eta: f64) -> Result<(), String> {
    if eta.is_finite() && (0.0..=MAX_ETA).contains(&eta) {
        Ok(())
    } else {
        Err(format!(
            "classifier eta must be finite and in [0, {MAX_ETA}], got {eta}"
        ))
    }
}

/// The one check of projection's setting, used by the command gate (with the shipped
/// model's [`DIFFUSION_STEPS`]) and by the planner (with its schedule's length):
/// `0 <= t1 <= t2 <= T`, the step `a` finite and in `(0, 1]`, at most [`MAX_REJECTIONS`]
/// redraws (0: fall back at once) and 1 to [`MAX_PROJECTION_ITERS`] iterations.
pub fn check_projection(
    t: Thresholds,
    a: f64,
    max_rejections: u32,
    max_projection_iters: u32,
) -> Result<(), String> {
    let Thresholds { t1, t2, steps } = t;
    if t1 > t2 || t2 > steps {
        return Err(format!(
            "projection needs 0 <= t1 <= t2 <= {steps} (the diffusion steps), got t1={t1} t2={t2}"
        ));
    }
    if !(a.is_finite() && a > 0.0 && a <= 1.0) {
        return Err(format!(
            "projection step a must be finite and in (0, 1], got {a}"
        ));
    }
    if max_rejections > MAX_REJECTIONS {
        return Err(format!(
            "projection max_rejections must be in 0..={MAX_REJECTIONS}, got {max_rejections}"
        ));
    }
    if !(1..=MAX_PROJECTION_ITERS).contains(&max_projection_iters) {
        return Err(format!(
            "projection max_projection_iters must be in 1..={MAX_PROJECTION_ITERS}, got {max_projection_iters}"
        ));
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn settings() -> RiskSettings {
        RiskSettings::default()
    }

    #[test]
    fn defaults_are_valid() {
        settings().validate().unwrap();
    }

    #[test]
    fn non_finite_gamma_and_bad_alpha_are_named() {
        let mut s = settings();
        s.gamma = f64::NAN;
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("gamma must be a finite number")
        );
        let mut s = settings();
        s.alpha = 0.0;
        assert!(
            s.validate()
                .unwrap_err()
                .to_string()
                .contains("alpha must be in (0, 1]")
        );
        s.alpha = 1.5;
        assert!(s.validate().is_err());
        s.alpha = 1.0;
        s.validate().unwrap();
    }

    #[test]
    fn the_escape_ceiling_is_at_least_gamma_and_patience_is_bounded() {
        let mut s = settings();
        s.gamma = 0.5;
        s.escape_gamma = Some(0.4);
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("escape_gamma must be"), "{e}");
        s.escape_gamma = Some(f64::NAN);
        assert!(s.validate().is_err());
        s.escape_gamma = None;
        s.validate().unwrap();
        s.escape_gamma = Some(0.5);
        s.validate().unwrap();
        s.stop_after_s = Some(-1.0);
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("stop_after_s must be"), "{e}");
        s.stop_after_s = Some(f64::INFINITY);
        assert!(s.validate().is_err());
        s.stop_after_s = None;
        s.validate().unwrap();
    }

    #[test]
    fn settings_without_the_escape_fields_take_the_documented_defaults() {
        let mut old = Vec::new();
        #[derive(serde::Serialize)]
        struct Old {
            gamma: f64,
            alpha: f64,
            guidance: GuidanceSettings,
            samples: u32,
        }
        ciborium::into_writer(
            &Old {
                gamma: 0.3,
                alpha: 0.9,
                guidance: GuidanceSettings::Filter,
                samples: 8,
            },
            &mut old,
        )
        .unwrap();
        let s: RiskSettings = ciborium::from_reader(&old[..]).unwrap();
        assert_eq!(
            s.escape_gamma,
            Some(super::super::payload::DEFAULT_ESCAPE_GAMMA)
        );
        assert_eq!(
            s.stop_after_s,
            Some(super::super::payload::DEFAULT_STOP_AFTER_S)
        );
    }

    #[test]
    fn projection_bounds_are_checked() {
        let mut s = settings();
        s.guidance = GuidanceSettings::Projection {
            t1: 7,
            t2: 3,
            a: 0.3,
            max_rejections: 10,
            max_projection_iters: 10,
        };
        assert!(s.validate().unwrap_err().to_string().contains("t1 <= t2"));
        let proj = |t1, t2, a, max_rejections, max_projection_iters| GuidanceSettings::Projection {
            t1,
            t2,
            a,
            max_rejections,
            max_projection_iters,
        };
        for (g, field) in [
            (proj(1, 11, 0.3, 10, 10), "t1 <= t2 <= 10"),
            (proj(1, 3, 1.5, 10, 10), "step a"),
            (proj(1, 3, 0.0, 10, 10), "step a"),
            (proj(1, 3, f64::NAN, 10, 10), "step a"),
            (proj(1, 3, 0.3, 1001, 10), "max_rejections"),
            (proj(1, 3, 0.3, 10, 0), "max_projection_iters"),
            (proj(1, 3, 0.3, 10, 1001), "max_projection_iters"),
        ] {
            s.guidance = g;
            let e = s.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        // The edges are accepted: a full step, no redraws, the last diffusion step.
        s.guidance = proj(0, 10, 1.0, 0, 1000);
        s.validate().unwrap();
        s.guidance = GuidanceSettings::Classifier { eta: f64::INFINITY };
        assert!(s.validate().is_err());
    }

    fn zone(name: &str, polygon: Vec<[f64; 2]>) -> KeepOutZone {
        KeepOutZone {
            name: name.into(),
            polygon,
            expires_at: None,
        }
    }

    #[test]
    fn keep_out_zones_are_checked_and_named() {
        let square = vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        validate_zones(&[zone("sand", square.clone())]).unwrap();
        let e = validate_zones(&[zone("a", square.clone()), zone("a", square.clone())])
            .unwrap_err()
            .to_string();
        assert!(e.contains("used twice"), "{e}");
        let bow = vec![[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]];
        let e = validate_zones(&[zone("bow", bow)]).unwrap_err().to_string();
        assert!(e.contains("cross"), "{e}");
        let line = vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]];
        let e = validate_zones(&[zone("line", line)])
            .unwrap_err()
            .to_string();
        assert!(e.contains("no area"), "{e}");
        let e = validate_zones(&[zone("two", vec![[0.0, 0.0], [1.0, 1.0]])])
            .unwrap_err()
            .to_string();
        assert!(e.contains("3..=64"), "{e}");
        let e = validate_zones(&[zone("nan", vec![[0.0, 0.0], [1.0, f64::NAN], [1.0, 1.0]])])
            .unwrap_err()
            .to_string();
        assert!(e.contains("finite"), "{e}");
        let e = validate_zones(&[zone("", square.clone())])
            .unwrap_err()
            .to_string();
        assert!(e.contains("name must be"), "{e}");
        let many: Vec<_> = (0..17)
            .map(|i| zone(&format!("z{i}"), square.clone()))
            .collect();
        assert!(validate_zones(&many).is_err());
        let mut z = zone("t", square);
        z.expires_at = Some(f64::INFINITY);
        assert!(z.validate().is_err());
    }

    #[test]
    fn zone_expiry() {
        let mut z = zone("sq", vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]);
        assert!(z.active(1e9));
        z.expires_at = Some(10.0);
        assert!(z.active(9.9) && !z.active(10.0));
    }

    #[test]
    fn goal_image_must_be_png() {
        let g = GoalImage {
            label: "g".into(),
            png: b"not a png".to_vec(),
            at: None,
        };
        assert!(g.validate().unwrap_err().to_string().contains("not a PNG"));
    }

    /// A PNG whose header is fine but whose image data is damaged is refused (a header
    /// check alone accepted it, and the rover safe-stopped when it used the goal).
    #[test]
    fn goal_image_must_decode_completely() {
        let (w, h) = (16u32, 12u32);
        let mut png_bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut png_bytes, w, h);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut wr = enc.write_header().unwrap();
            let data: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
            wr.write_image_data(&data).unwrap();
        }
        let good = GoalImage {
            label: "g".into(),
            png: png_bytes.clone(),
            at: None,
        };
        assert!(good.validate().is_ok());
        // Flip one byte inside the IDAT chunk's data.
        let idat = png_bytes.windows(4).position(|x| x == b"IDAT").unwrap();
        let mut bad = png_bytes.clone();
        bad[idat + 8] ^= 0x55;
        let e = GoalImage {
            label: "g".into(),
            png: bad,
            at: None,
        }
        .validate()
        .unwrap_err()
        .to_string();
        assert!(e.contains("goal image 'g'"), "{e}");
        // Cut short: the image data ends early.
        let cut = png_bytes[..idat + 10].to_vec();
        assert!(
            GoalImage {
                label: "g".into(),
                png: cut,
                at: None,
            }
            .validate()
            .is_err()
        );
    }
}
