//! Hazards: analytic height perturbations with a ground-truth severity and footprint.
//!
//! Each hazard adds `height_delta(x, y)` metres to the terrain (see [`Hazard`] for the
//! profiles), tints the colour map so the camera can see it, and has a footprint
//! [`Region`] and a `severity` in [0, 1]. Footprint and severity are ground truth: only
//! the safety check ([`crate::safety`]) and the scoring read them. The autonomy
//! sees hazards only through the sensors.

use noise::{NoiseFn, Perlin};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared::scenario::world::HazardSpec;

use super::{Result, check_non_negative, check_positive, check_region, invalid};

/// What kind of hazard a [`Hazard`] is (a rock field expands into [`HazardKind::Rock`]s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HazardKind {
    /// Positive obstacle (boulder).
    Rock,
    /// Negative obstacle: bowl with a raised rim.
    Crater,
    /// Negative obstacle: long narrow trench.
    Ditch,
    /// Steep mound whose flanks exceed a body's tip-over slope.
    Slope,
    /// High-frequency bumps.
    Rough,
}

impl HazardKind {
    /// Default ground-truth severity of this kind (used when a spec gives none).
    pub fn default_severity(self) -> f64 {
        match self {
            HazardKind::Rock => 0.5,
            HazardKind::Crater => 0.9,
            HazardKind::Ditch => 0.9,
            HazardKind::Slope => 0.8,
            HazardKind::Rough => 0.2,
        }
    }

    /// Lower-case name as in scenario files.
    pub fn name(self) -> &'static str {
        match self {
            HazardKind::Rock => "rock",
            HazardKind::Crater => "crater",
            HazardKind::Ditch => "ditch",
            HazardKind::Slope => "slope",
            HazardKind::Rough => "rough",
        }
    }

    /// Whether the hazard lowers the surface (craters, ditches).
    pub fn is_negative(self) -> bool {
        matches!(self, HazardKind::Crater | HazardKind::Ditch)
    }
}

/// A planar region of the world, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Region {
    /// Disc of radius `r` around `c`.
    Disc { c: [f64; 2], r: f64 },
    /// Points within `r` of the segment `a`-`b`.
    Capsule { a: [f64; 2], b: [f64; 2], r: f64 },
    /// Axis-aligned rectangle `[x_min, y_min, x_max, y_max]`.
    Rect([f64; 4]),
}

impl Region {
    /// Signed distance from `p` to the region boundary: negative inside, metres.
    pub fn signed_distance(&self, p: [f64; 2]) -> f64 {
        match *self {
            Region::Disc { c, r } => dist(p, c) - r,
            Region::Capsule { a, b, r } => segment_distance(p, a, b) - r,
            Region::Rect(q) => {
                let cx = 0.5 * (q[0] + q[2]);
                let cy = 0.5 * (q[1] + q[3]);
                let hx = 0.5 * (q[2] - q[0]);
                let hy = 0.5 * (q[3] - q[1]);
                let dx = (p[0] - cx).abs() - hx;
                let dy = (p[1] - cy).abs() - hy;
                let outside = (dx.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt();
                outside + dx.max(dy).min(0.0)
            }
        }
    }

    /// Whether `p` lies inside (or on) the region.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        self.signed_distance(p) <= 0.0
    }

    /// Axis-aligned bounds `[x_min, y_min, x_max, y_max]`.
    pub fn bounds(&self) -> [f64; 4] {
        match *self {
            Region::Disc { c, r } => [c[0] - r, c[1] - r, c[0] + r, c[1] + r],
            Region::Capsule { a, b, r } => [
                a[0].min(b[0]) - r,
                a[1].min(b[1]) - r,
                a[0].max(b[0]) + r,
                a[1].max(b[1]) + r,
            ],
            Region::Rect(q) => q,
        }
    }

    /// Whether the segment `p`-`q` passes through the region (sampled every 5 cm).
    pub fn intersects_segment(&self, p: [f64; 2], q: [f64; 2], inflate: f64) -> bool {
        let n = ((dist(p, q) / 0.05).ceil() as usize).max(1);
        (0..=n).any(|i| {
            let t = i as f64 / n as f64;
            let s = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
            self.signed_distance(s) <= inflate
        })
    }
}

/// Geometry of one hazard (the analytic height profile).
#[derive(Debug, Clone)]
pub enum Shape {
    /// Ellipsoidal cap: `dz = h * sqrt(1 - (r/R)^2)` for `r < R`.
    Rock {
        c: [f64; 2],
        radius: f64,
        height: f64,
    },
    /// Parabolic bowl plus Gaussian rim:
    /// `dz = -d * max(0, 1 - (r/R)^2) + rim * exp(-((r - R) / (0.3 R))^2)`.
    Crater {
        c: [f64; 2],
        radius: f64,
        depth: f64,
        rim: f64,
    },
    /// Flat-floored trench along `a`-`b`, half-width `w/2`, walls a quarter of the width
    /// each with a raised-cosine profile: with `s` the distance to the segment and
    /// `e = w/4`, `dz = -d` for `s < w/2 - e`, `-d * (1 + cos(pi (s - w/2 + e) / e)) / 2`
    /// for `w/2 - e <= s < w/2`, 0 beyond.
    Ditch {
        a: [f64; 2],
        b: [f64; 2],
        width: f64,
        depth: f64,
    },
    /// Raised-cosine mound: `dz = h * (1 + cos(pi r / R)) / 2` for `r < R`; steepest
    /// slope `pi h / (2 R)` at `r = R/2`.
    Slope {
        c: [f64; 2],
        radius: f64,
        height: f64,
    },
    /// Perlin bumps `dz = a * perlin(x / l, y / l) * fade`, with `fade` a smoothstep from
    /// 0 at the rectangle's edge to 1 at 0.5 m inside it.
    Rough {
        region: [f64; 4],
        amplitude: f64,
        wavelength: f64,
        noise: Box<Perlin>,
    },
}

/// One hazard of a world.
#[derive(Debug, Clone)]
pub struct Hazard {
    /// Kind.
    pub kind: HazardKind,
    /// Ground-truth severity in [0, 1] (scoring only).
    pub severity: f64,
    /// Index of the `[[hazards]]` entry it came from.
    pub spec_index: usize,
    /// Height profile.
    pub shape: Shape,
}

/// Width of the fade at a rough patch's edge, metres.
const ROUGH_FADE_M: f64 = 0.5;
/// Crater rim Gaussian width as a fraction of the crater radius.
const RIM_WIDTH_FRAC: f64 = 0.3;
/// Slope-hazard footprint radius as a fraction of the mound radius.
const SLOPE_FOOTPRINT_FRAC: f64 = 5.0 / 6.0;
/// Default crater rim height as a fraction of the depth.
const RIM_HEIGHT_FRAC: f64 = 0.2;

impl Hazard {
    /// Height added to the terrain at `(x, y)`, metres.
    pub fn height_delta(&self, x: f64, y: f64) -> f64 {
        let p = [x, y];
        match &self.shape {
            Shape::Rock { c, radius, height } => {
                let q = dist(p, *c) / radius;
                if q < 1.0 {
                    height * (1.0 - q * q).sqrt()
                } else {
                    0.0
                }
            }
            Shape::Crater {
                c,
                radius,
                depth,
                rim,
            } => {
                let r = dist(p, *c);
                let q = r / radius;
                let bowl = -depth * (1.0 - q * q).max(0.0);
                let w = RIM_WIDTH_FRAC * radius;
                let rim_dz = rim * (-((r - radius) / w).powi(2)).exp();
                bowl + rim_dz
            }
            Shape::Ditch { a, b, width, depth } => {
                let s = segment_distance(p, *a, *b);
                let half = 0.5 * width;
                let e = 0.25 * width;
                if s < half - e {
                    -depth
                } else if s < half {
                    -depth * 0.5 * (1.0 + (std::f64::consts::PI * (s - half + e) / e).cos())
                } else {
                    0.0
                }
            }
            Shape::Slope { c, radius, height } => {
                let q = dist(p, *c) / radius;
                if q < 1.0 {
                    height * 0.5 * (1.0 + (std::f64::consts::PI * q).cos())
                } else {
                    0.0
                }
            }
            Shape::Rough {
                region,
                amplitude,
                wavelength,
                noise,
            } => {
                let inside = -Region::Rect(*region).signed_distance(p);
                if inside <= 0.0 {
                    return 0.0;
                }
                let t = (inside / ROUGH_FADE_M).min(1.0);
                let fade = t * t * (3.0 - 2.0 * t);
                amplitude * noise.get([x / wavelength, y / wavelength]) * fade
            }
        }
    }

    /// Depth below the surrounding surface at `(x, y)` for negative hazards (0 elsewhere
    /// and for positive hazards), metres.
    pub fn depth(&self, x: f64, y: f64) -> f64 {
        if self.kind.is_negative() {
            (-self.height_delta(x, y)).max(0.0)
        } else {
            0.0
        }
    }

    /// Rise above the surrounding surface at `(x, y)` for rocks (0 for other kinds), metres.
    pub fn rock_height(&self, x: f64, y: f64) -> f64 {
        if self.kind == HazardKind::Rock {
            self.height_delta(x, y).max(0.0)
        } else {
            0.0
        }
    }

    /// The hazard's ground-truth footprint (used by the safety check and scoring only):
    /// rock, crater: disc of the hazard radius; slope: disc of 5/6 of its radius (where
    /// the flank's slope, `sin(pi r / R)` times the maximum, is at least half the
    /// maximum; the gentle outer skirt is not part of the hazard); ditch: capsule of half
    /// the width; rough: its rectangle.
    pub fn footprint(&self) -> Region {
        match &self.shape {
            Shape::Rock { c, radius, .. } => Region::Disc { c: *c, r: *radius },
            Shape::Slope { c, radius, .. } => Region::Disc {
                c: *c,
                r: SLOPE_FOOTPRINT_FRAC * radius,
            },
            Shape::Crater { c, radius, .. } => Region::Disc { c: *c, r: *radius },
            Shape::Ditch { a, b, width, .. } => Region::Capsule {
                a: *a,
                b: *b,
                r: 0.5 * width,
            },
            Shape::Rough { region, .. } => Region::Rect(*region),
        }
    }

    /// Bounds of the region where `height_delta` is non-zero (a crater's rim reaches
    /// `R + 3 * 0.3 R`), `[x_min, y_min, x_max, y_max]`.
    pub fn influence_bounds(&self) -> [f64; 4] {
        match &self.shape {
            Shape::Crater { c, radius, .. } => {
                let r = radius * (1.0 + 3.0 * RIM_WIDTH_FRAC);
                [c[0] - r, c[1] - r, c[0] + r, c[1] + r]
            }
            Shape::Slope { c, radius, .. } => {
                [c[0] - radius, c[1] - radius, c[0] + radius, c[1] + radius]
            }
            _ => self.footprint().bounds(),
        }
    }

    /// Largest absolute height change the hazard makes (rock/slope height, crater or
    /// ditch depth, rough amplitude), metres.
    pub fn magnitude(&self) -> f64 {
        match &self.shape {
            Shape::Rock { height, .. } | Shape::Slope { height, .. } => *height,
            Shape::Crater { depth, .. } | Shape::Ditch { depth, .. } => *depth,
            Shape::Rough { amplitude, .. } => *amplitude,
        }
    }

    /// Colour tint at `(x, y)`: target sRGB colour and blend weight in [0, 1], or `None`
    /// where the hazard does not tint. Rocks are dark basalt, crater floors and ditch
    /// floors shadowed dark brown with light ejecta on crater rims, slopes pale layered
    /// sediment, rough patches dark gravel speckle.
    pub fn tint(&self, x: f64, y: f64) -> Option<([f32; 3], f32)> {
        let p = [x, y];
        match &self.shape {
            Shape::Rock { c, radius, .. } => {
                (dist(p, *c) < *radius).then_some(([62.0, 56.0, 54.0], 0.9))
            }
            Shape::Crater { c, radius, .. } => {
                let q = dist(p, *c) / radius;
                if q < 1.0 {
                    Some(([70.0, 44.0, 32.0], (0.45 + 0.45 * (1.0 - q * q)) as f32))
                } else if q < 1.6 {
                    Some(([226.0, 186.0, 150.0], (0.5 * (1.6 - q) / 0.6) as f32))
                } else {
                    None
                }
            }
            Shape::Ditch { a, b, width, .. } => {
                let s = segment_distance(p, *a, *b);
                (s < 0.5 * width).then(|| {
                    let w = 0.55 + 0.35 * (1.0 - s / (0.5 * width));
                    ([66.0, 42.0, 30.0], w as f32)
                })
            }
            Shape::Slope { c, radius, .. } => {
                let r = dist(p, *c);
                (r < *radius).then(|| {
                    // Banded sediment: stripes of 0.4 m in height-like rings.
                    let band = (0.5 + 0.5 * (r * std::f64::consts::TAU / 0.8).cos()) as f32;
                    ([232.0, 196.0, 150.0], 0.35 + 0.25 * band)
                })
            }
            Shape::Rough { region, noise, .. } => Region::Rect(*region).contains(p).then(|| {
                let n = noise.get([x * 3.1 + 17.0, y * 3.1 - 5.0]).abs() as f32;
                ([96.0, 70.0, 56.0], (0.25 + 0.6 * n).min(1.0))
            }),
        }
    }
}

/// Turns the `[[hazards]]` entries into hazards, expanding rock fields with their seeds
/// (ChaCha8; a rock is redrawn, up to 200 times, while it overlaps a placed one).
/// `size_m` is the terrain size, used to check that every hazard touches the terrain.
pub fn expand(specs: &[HazardSpec], size_m: [f64; 2]) -> Result<Vec<Hazard>> {
    let mut out: Vec<Hazard> = Vec::new();
    for (i, spec) in specs.iter().enumerate() {
        let f = |name: &str| format!("hazards[{i}].{name}");
        let severity = |s: Option<f64>, kind: HazardKind| -> Result<f64> {
            let v = s.unwrap_or(kind.default_severity());
            if (0.0..=1.0).contains(&v) {
                Ok(v)
            } else {
                Err(invalid(
                    f("severity"),
                    format!("must be in [0, 1], got {v}"),
                ))
            }
        };
        let check_point = |name: &str, p: [f64; 2]| -> Result<()> {
            if p.iter().all(|v| v.is_finite()) {
                Ok(())
            } else {
                Err(invalid(f(name), format!("must be finite, got {p:?}")))
            }
        };
        let start = out.len();
        match spec {
            HazardSpec::Rock {
                at,
                radius_m,
                height_m,
                severity: s,
            } => {
                check_point("at", *at)?;
                check_positive(&f("radius_m"), *radius_m)?;
                check_positive(&f("height_m"), *height_m)?;
                out.push(Hazard {
                    kind: HazardKind::Rock,
                    severity: severity(*s, HazardKind::Rock)?,
                    spec_index: i,
                    shape: Shape::Rock {
                        c: *at,
                        radius: *radius_m,
                        height: *height_m,
                    },
                });
            }
            HazardSpec::RockField {
                region,
                count,
                radius_m,
                height_m,
                seed,
                severity: s,
            } => {
                check_region(&f("region"), *region)?;
                check_range(&f("radius_m"), *radius_m)?;
                check_range(&f("height_m"), *height_m)?;
                if *count > 10_000 {
                    return Err(invalid(f("count"), format!("at most 10000, got {count}")));
                }
                let sev = severity(*s, HazardKind::Rock)?;
                let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                let mut placed: Vec<([f64; 2], f64)> = Vec::new();
                for _ in 0..*count {
                    let mut accepted = None;
                    for _ in 0..200 {
                        let r = uniform(&mut rng, radius_m[0], radius_m[1]);
                        let h = uniform(&mut rng, height_m[0], height_m[1]);
                        let c = [
                            uniform(&mut rng, region[0], region[2]),
                            uniform(&mut rng, region[1], region[3]),
                        ];
                        if placed.iter().all(|(pc, pr)| dist(*pc, c) > pr + r + 0.05) {
                            accepted = Some((c, r, h));
                            break;
                        }
                    }
                    let Some((c, r, h)) = accepted else {
                        return Err(invalid(
                            f("count"),
                            format!(
                                "cannot place {count} non-overlapping rocks in {region:?} (placed {})",
                                placed.len()
                            ),
                        ));
                    };
                    placed.push((c, r));
                    out.push(Hazard {
                        kind: HazardKind::Rock,
                        severity: sev,
                        spec_index: i,
                        shape: Shape::Rock {
                            c,
                            radius: r,
                            height: h,
                        },
                    });
                }
            }
            HazardSpec::Crater {
                at,
                radius_m,
                depth_m,
                rim_height_m,
                severity: s,
            } => {
                check_point("at", *at)?;
                check_positive(&f("radius_m"), *radius_m)?;
                check_positive(&f("depth_m"), *depth_m)?;
                let rim = rim_height_m.unwrap_or(RIM_HEIGHT_FRAC * depth_m);
                check_non_negative(&f("rim_height_m"), rim)?;
                out.push(Hazard {
                    kind: HazardKind::Crater,
                    severity: severity(*s, HazardKind::Crater)?,
                    spec_index: i,
                    shape: Shape::Crater {
                        c: *at,
                        radius: *radius_m,
                        depth: *depth_m,
                        rim,
                    },
                });
            }
            HazardSpec::Ditch {
                from,
                to,
                width_m,
                depth_m,
                severity: s,
            } => {
                check_point("from", *from)?;
                check_point("to", *to)?;
                check_positive(&f("width_m"), *width_m)?;
                check_positive(&f("depth_m"), *depth_m)?;
                out.push(Hazard {
                    kind: HazardKind::Ditch,
                    severity: severity(*s, HazardKind::Ditch)?,
                    spec_index: i,
                    shape: Shape::Ditch {
                        a: *from,
                        b: *to,
                        width: *width_m,
                        depth: *depth_m,
                    },
                });
            }
            HazardSpec::Slope {
                at,
                radius_m,
                height_m,
                severity: s,
            } => {
                check_point("at", *at)?;
                check_positive(&f("radius_m"), *radius_m)?;
                check_positive(&f("height_m"), *height_m)?;
                out.push(Hazard {
                    kind: HazardKind::Slope,
                    severity: severity(*s, HazardKind::Slope)?,
                    spec_index: i,
                    shape: Shape::Slope {
                        c: *at,
                        radius: *radius_m,
                        height: *height_m,
                    },
                });
            }
            HazardSpec::Rough {
                region,
                amplitude_m,
                wavelength_m,
                seed,
                severity: s,
            } => {
                check_region(&f("region"), *region)?;
                check_positive(&f("amplitude_m"), *amplitude_m)?;
                check_positive(&f("wavelength_m"), *wavelength_m)?;
                out.push(Hazard {
                    kind: HazardKind::Rough,
                    severity: severity(*s, HazardKind::Rough)?,
                    spec_index: i,
                    shape: Shape::Rough {
                        region: *region,
                        amplitude: *amplitude_m,
                        wavelength: *wavelength_m,
                        noise: Box::new(Perlin::new(fold_seed(*seed))),
                    },
                });
            }
        }
        for h in &out[start..] {
            let b = h.influence_bounds();
            if b[2] < 0.0 || b[3] < 0.0 || b[0] > size_m[0] || b[1] > size_m[1] {
                return Err(invalid(
                    format!("hazards[{i}]"),
                    format!(
                        "lies entirely outside the terrain [0, {}] x [0, {}]",
                        size_m[0], size_m[1]
                    ),
                ));
            }
        }
    }
    Ok(out)
}

fn check_range(field: &str, r: [f64; 2]) -> Result<()> {
    if r.iter().all(|v| v.is_finite()) && r[0] > 0.0 && r[1] >= r[0] {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("must be [min, max] with 0 < min <= max, got {r:?}"),
        ))
    }
}

fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

/// Folds a 64-bit seed into the 32-bit seed the noise crate takes (xor of the halves).
pub fn fold_seed(seed: u64) -> u32 {
    ((seed >> 32) ^ (seed & 0xffff_ffff)) as u32
}

/// Euclidean distance between two points.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Distance from `p` to the segment `a`-`b`.
pub fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist(p, [a[0] + t * ab[0], a[1] + t * ab[1]])
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn profiles_have_documented_extremes() {
        let specs = vec![
            HazardSpec::Rock {
                at: [5.0, 5.0],
                radius_m: 0.5,
                height_m: 0.3,
                severity: None,
            },
            HazardSpec::Crater {
                at: [10.0, 5.0],
                radius_m: 1.5,
                depth_m: 0.6,
                rim_height_m: None,
                severity: None,
            },
            HazardSpec::Ditch {
                from: [2.0, 10.0],
                to: [8.0, 10.0],
                width_m: 1.0,
                depth_m: 0.5,
                severity: None,
            },
            HazardSpec::Slope {
                at: [15.0, 15.0],
                radius_m: 3.0,
                height_m: 1.5,
                severity: None,
            },
        ];
        let h = expand(&specs, [20.0, 20.0]).unwrap();
        assert!((h[0].height_delta(5.0, 5.0) - 0.3).abs() < 1e-12);
        assert_eq!(h[0].height_delta(5.6, 5.0), 0.0);
        assert!((h[1].depth(10.0, 5.0) - 0.6).abs() < 1e-3);
        assert!(
            (h[1].height_delta(11.5, 5.0) - 0.12).abs() < 1e-9,
            "rim = 0.2 depth"
        );
        assert!((h[2].depth(5.0, 10.2) - 0.5).abs() < 1e-12);
        assert_eq!(h[2].depth(5.0, 10.6), 0.0);
        assert!((h[3].height_delta(15.0, 15.0) - 1.5).abs() < 1e-12);
        assert_eq!(h[1].severity, 0.9);
        assert_eq!(h[3].kind, HazardKind::Slope);
    }

    #[test]
    fn rock_field_is_seeded_and_non_overlapping() {
        let spec = HazardSpec::RockField {
            region: [0.0, 0.0, 10.0, 10.0],
            count: 20,
            radius_m: [0.2, 0.4],
            height_m: [0.1, 0.3],
            seed: 9,
            severity: None,
        };
        let a = expand(std::slice::from_ref(&spec), [10.0, 10.0]).unwrap();
        let b = expand(std::slice::from_ref(&spec), [10.0, 10.0]).unwrap();
        assert_eq!(a.len(), 20);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(format!("{:?}", x.shape), format!("{:?}", y.shape));
        }
        for (i, x) in a.iter().enumerate() {
            for y in &a[i + 1..] {
                let (
                    Shape::Rock {
                        c: c1, radius: r1, ..
                    },
                    Shape::Rock {
                        c: c2, radius: r2, ..
                    },
                ) = (&x.shape, &y.shape)
                else {
                    panic!("rock field made a non-rock");
                };
                assert!(dist(*c1, *c2) > r1 + r2);
            }
        }
    }

    #[test]
    fn bad_hazard_names_the_field() {
        let spec = HazardSpec::Crater {
            at: [1.0, 1.0],
            radius_m: -1.0,
            depth_m: 0.5,
            rim_height_m: None,
            severity: None,
        };
        let err = expand(&[spec], [10.0, 10.0]).unwrap_err().to_string();
        assert!(err.contains("hazards[0].radius_m"), "{err}");
        let spec = HazardSpec::Rock {
            at: [1.0, 1.0],
            radius_m: 0.5,
            height_m: 0.5,
            severity: Some(1.5),
        };
        let err = expand(&[spec], [10.0, 10.0]).unwrap_err().to_string();
        assert!(err.contains("hazards[0].severity"), "{err}");
    }

    #[test]
    fn region_signed_distance() {
        let r = Region::Rect([0.0, 0.0, 2.0, 1.0]);
        assert!((r.signed_distance([1.0, 0.5]) + 0.5).abs() < 1e-12);
        assert!((r.signed_distance([3.0, 0.5]) - 1.0).abs() < 1e-12);
        let c = Region::Capsule {
            a: [0.0, 0.0],
            b: [4.0, 0.0],
            r: 0.5,
        };
        assert!((c.signed_distance([2.0, 1.5]) - 1.0).abs() < 1e-12);
        assert!(c.intersects_segment([2.0, -3.0], [2.0, 3.0], 0.0));
        assert!(!c.intersects_segment([6.0, -3.0], [6.0, 3.0], 0.0));
    }
}
