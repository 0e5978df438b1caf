//! Renders the rover's egocentric elevation map and System 2's risk maps to PNG.
//!
//! ```text
//! cargo run --release -p pictures --bin risk-pictures -- scenarios/mars-sim.toml --at 17.5,5,0 --out logs/pictures
//! cargo run --release -p pictures --bin risk-pictures -- --out logs/pictures   # synthetic scene
//! ```
//!
//! The rover stands at `--at x,y,yaw` (default: the scenario's first trial start, or the
//! origin of the synthetic scene), takes `--scans` range scans (`sim::vehicle::perceive`),
//! and the risk map is computed with the capability of the scenario's body. Writes
//! `risk-maps.png`: eight panels of the 10 m x 10 m map (north up, rover = white arrow):
//! elevation mean, elevation standard deviation, cost mean, CVaR_alpha, footprint-dilated
//! CVaR, and the safe set (`CVaR <= gamma`, eq. 4) at three gammas (green safe, red
//! unsafe, dark grey unknown cells). Prints a summary (known fraction, CVaR quantiles,
//! safe fractions).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Parser;
use plotters::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use risk::constraint::RiskConstraint;
use risk::elevation_map::{ElevationMap, ElevationMapConfig};
use risk::{CostModel, RiskMap, RiskParams, RoverCapability, TrajectoryRisk};
use sim::HeightField;
use sim::World;
use sim::range::{RangeSensor, RangeSensorConfig};
use vehicle::Image;
use vehicle::frame::Pose2;

#[derive(Parser, Debug)]
#[command(about = "Render the elevation map and CVaR risk maps around the rover to PNG")]
struct Args {
    /// Scenario file (TOML); without it a built-in synthetic scene is used.
    scenario: Option<PathBuf>,
    /// Rover pose `x,y,yaw` (metres, radians).
    #[arg(long, value_parser = parse_pose)]
    at: Option<Pose2>,
    /// Output directory (created if missing).
    #[arg(long, default_value = "logs/pictures")]
    out: PathBuf,
    /// Number of range scans fused before the risk map is computed.
    #[arg(long, default_value_t = 3)]
    scans: usize,
    /// CVaR level alpha.
    #[arg(long, default_value_t = 0.9)]
    alpha: f64,
    /// Three gammas for the safe-set panels.
    #[arg(long, value_delimiter = ',', default_values_t = [0.3, 0.5, 0.8])]
    gammas: Vec<f32>,
    /// Seed of the range noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn parse_pose(s: &str) -> std::result::Result<Pose2, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("pose `{s}`: {e}"))?;
    match v.as_slice() {
        [x, y, yaw] if v.iter().all(|c| c.is_finite()) => Ok(Pose2::new(*x, *y, *yaw)),
        _ => Err(format!("pose `{s}`: expected three finite numbers x,y,yaw")),
    }
}

/// Built-in scene: rolling ground, a 0.4 m rock, a 0.3 m wall segment and a 0.8 m deep
/// pit ahead of the origin.
struct Synthetic;

impl HeightField for Synthetic {
    fn height(&self, x: f64, y: f64) -> Option<f64> {
        let mut z = 0.08 * (0.5 * x).sin() * (0.4 * y).cos();
        let d = (x - 2.0).hypot(y - 1.2);
        if d < 0.35 {
            z += 0.4;
        }
        if (3.0..3.3).contains(&x) && (-2.5..-0.5).contains(&y) {
            z += 0.3;
        }
        if (x - 2.5).hypot(y + 3.5) < 0.8 || ((1.5..2.3).contains(&x) && (-0.2..0.5).contains(&y)) {
            z -= 0.8;
        }
        Some(z)
    }
}

const CELL_PX: u32 = 3;
const TITLE_PX: u32 = 22;
const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
const UNKNOWN: [u8; 3] = [45, 45, 55];

fn main() -> Result<()> {
    let args = Args::parse();
    if args.gammas.len() != 3 {
        bail!("--gammas: expected three values, got {}", args.gammas.len());
    }
    if !(args.alpha > 0.0 && args.alpha <= 1.0) {
        bail!("--alpha: must be in (0, 1], got {}", args.alpha);
    }
    let text = register_font();
    let (field, capability, pose, name): (Box<dyn HeightField>, RoverCapability, Pose2, String) =
        match &args.scenario {
            Some(path) => {
                let world = World::load(path)?;
                let pose = match args.at {
                    Some(p) => p,
                    None => world.trials()?.first().map_or(world.start, |t| t.start),
                };
                let cap = sim::capability_of(&world.body);
                let name = path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                (Box::new(world.terrain), cap, pose, name)
            }
            None => (
                Box::new(Synthetic),
                RoverCapability::wheeled(),
                args.at.unwrap_or_default(),
                "synthetic".to_string(),
            ),
        };
    let sensor = RangeSensor::new(RangeSensorConfig::default())?;
    let mut map = ElevationMap::new(ElevationMapConfig::default(), pose.x, pose.y)?;
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    for _ in 0..args.scans.max(1) {
        sim::vehicle::perceive(
            &sensor,
            field.as_ref(),
            pose,
            &mut rng,
            &mut map,
            0.25,
            0.0,
            capability.footprint_radius,
        )
        .map_err(anyhow::Error::msg)?;
    }
    let params = RiskParams {
        alpha: args.alpha,
        cost: CostModel {
            capability,
            ..Default::default()
        },
        ..Default::default()
    };
    let risk = RiskMap::from_elevation(&map, params)?;
    let img = render(&risk, pose, &args.gammas, &name, text)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let path = args.out.join("risk-maps.png");
    write_png(&path, &img)?;
    summary(&risk, &args.gammas);
    // Largest dilated CVaR along straight 8-waypoint trajectories (c_risk + gamma).
    for (label, yaw) in [
        ("ahead", 0.0f32),
        ("left", std::f32::consts::FRAC_PI_2),
        ("back", std::f32::consts::PI),
    ] {
        for len in [1.2f32, 2.4] {
            let u: Vec<[f32; 2]> = (1..=8)
                .map(|k| {
                    let d = len * k as f32 / 8.0;
                    [d * yaw.cos(), d * yaw.sin()]
                })
                .collect();
            let c = TrajectoryRisk::new(&risk, pose, 0.0).c_risk(&u);
            println!("straight {label} {len} m: max dilated CVaR {c:.3}");
        }
    }
    println!("wrote {}", path.display());
    Ok(())
}

fn summary(risk: &RiskMap, gammas: &[f32]) {
    let var = risk.height_var();
    let n = var.len().max(1);
    let known = var.iter().filter(|v| v.is_finite()).count();
    let mut cv: Vec<f32> = risk.cvar().to_vec();
    cv.sort_by(f32::total_cmp);
    let q = |p: f64| {
        cv.get(((cv.len().max(1) - 1) as f64 * p) as usize)
            .copied()
            .unwrap_or(f32::NAN)
    };
    println!(
        "known cells {known}/{n} ({:.1} %); unknown CVaR {:.3}; CVaR quantiles 10/50/90 %: {:.3} {:.3} {:.3}",
        100.0 * known as f64 / n as f64,
        risk.unknown_cvar(),
        q(0.1),
        q(0.5),
        q(0.9)
    );
    for g in gammas {
        let safe = risk.cvar().iter().filter(|&&c| c <= *g).count();
        println!(
            "gamma {g}: safe cells {:.1} %",
            100.0 * safe as f64 / n as f64
        );
    }
}

/// Colour ramp (dark blue -> teal -> yellow), `t` in [0, 1].
fn ramp(t: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        1.0
    };
    let x = t * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let c = |k: usize| (STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f) as u8;
    [c(0), c(1), c(2)]
}

/// Risk ramp: green (0) -> yellow -> red (>= `hi`).
fn risk_ramp(v: f32, hi: f32) -> [u8; 3] {
    let t = if v.is_finite() {
        (v / hi).clamp(0.0, 1.0)
    } else {
        1.0
    };
    if t < 0.5 {
        let f = t / 0.5;
        [(40.0 + 215.0 * f) as u8, 190, 60]
    } else {
        let f = (t - 0.5) / 0.5;
        [255, (190.0 * (1.0 - f)) as u8, 60]
    }
}

struct Panel {
    title: String,
    pixels: Vec<[u8; 3]>,
}

fn render(risk: &RiskMap, pose: Pose2, gammas: &[f32], name: &str, text: bool) -> Result<Image> {
    let n = risk.cells();
    let var = risk.height_var();
    let mean = risk.height_mean();
    let known = |i: usize| var[i].is_finite();
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (&m, v) in mean.iter().zip(var) {
        if v.is_finite() {
            lo = lo.min(m);
            hi = hi.max(m);
        }
    }
    let span = ((hi - lo) as f64).max(1e-3);
    let mut panels = Vec::new();
    panels.push(Panel {
        title: format!("height {lo:.2}..{hi:.2} m"),
        pixels: (0..n * n)
            .map(|i| {
                if known(i) {
                    ramp((mean[i] - lo) as f64 / span)
                } else {
                    UNKNOWN
                }
            })
            .collect(),
    });
    panels.push(Panel {
        title: "height sd 0..10 cm".into(),
        pixels: (0..n * n)
            .map(|i| {
                if known(i) {
                    ramp((var[i] as f64).sqrt() / 0.10)
                } else {
                    UNKNOWN
                }
            })
            .collect(),
    });
    let cm = risk.cost_mean();
    panels.push(Panel {
        title: "cost mean 0..1.5".into(),
        pixels: (0..n * n)
            .map(|i| {
                if known(i) {
                    risk_ramp(cm[i], 1.5)
                } else {
                    UNKNOWN
                }
            })
            .collect(),
    });
    let cv = risk.cvar();
    panels.push(Panel {
        title: format!("CVaR a={:.2} 0..1.5", risk.alpha()),
        pixels: (0..n * n)
            .map(|i| {
                if known(i) {
                    risk_ramp(cv[i], 1.5)
                } else {
                    UNKNOWN
                }
            })
            .collect(),
    });
    let dv = risk.dilated();
    panels.push(Panel {
        title: format!("dilated CVaR R={:.2} m", risk.dilation_radius()),
        pixels: (0..n * n).map(|i| risk_ramp(dv[i], 1.5)).collect(),
    });
    for &g in gammas {
        panels.push(Panel {
            title: format!("safe set gamma={g}"),
            pixels: (0..n * n)
                .map(|i| {
                    if !known(i) {
                        UNKNOWN
                    } else if cv[i] <= g {
                        [40, 190, 70]
                    } else {
                        [220, 50, 40]
                    }
                })
                .collect(),
        });
    }
    let side = n as u32 * CELL_PX;
    let cols = 4u32;
    let rows = panels.len().div_ceil(cols as usize) as u32;
    let head = if text { 26 } else { 0 };
    let w = cols * side + (cols + 1) * 4;
    let h = head + rows * (side + TITLE_PX) + (rows + 1) * 4;
    let mut img = Image::new(w, h);
    let origin = |k: usize| -> (u32, u32) {
        let c = k as u32 % cols;
        let r = k as u32 / cols;
        (
            4 + c * (side + 4),
            head + 4 + r * (side + TITLE_PX + 4) + TITLE_PX,
        )
    };
    for (k, p) in panels.iter().enumerate() {
        let (ox, oy) = origin(k);
        for iy in 0..n {
            for ix in 0..n {
                let c = p.pixels[ix + n * iy];
                let row = (n - 1 - iy) as u32; // north up
                for dy in 0..CELL_PX {
                    for dx in 0..CELL_PX {
                        img.set_pixel(ox + ix as u32 * CELL_PX + dx, oy + row * CELL_PX + dy, c);
                    }
                }
            }
        }
    }
    // Rover arrow and titles.
    let corner = risk.corner();
    let res = risk.resolution();
    let to_px = |k: usize, p: [f64; 2]| -> (i32, i32) {
        let (ox, oy) = origin(k);
        let u = (p[0] - corner[0]) / res * CELL_PX as f64;
        let v = (n as f64 - (p[1] - corner[1]) / res) * CELL_PX as f64;
        (ox as i32 + u as i32, oy as i32 + v as i32)
    };
    {
        let root = BitMapBackend::with_buffer(&mut img.rgb, (w, h)).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing: {e:?}");
        for (k, p) in panels.iter().enumerate() {
            let a = to_px(k, [pose.x, pose.y]);
            let b = to_px(k, pose.to_world([0.6, 0.0]));
            root.draw(&PathElement::new(vec![a, b], WHITE.stroke_width(2)))
                .map_err(err)?;
            root.draw(&Circle::new(a, 3, WHITE.filled())).map_err(err)?;
            if text {
                let (ox, oy) = origin(k);
                root.draw(&Text::new(
                    p.title.clone(),
                    (ox as i32, oy as i32 - TITLE_PX as i32 + 3),
                    ("sans-serif", 15).into_font().color(&WHITE),
                ))
                .map_err(err)?;
            }
        }
        if text {
            root.draw(&Text::new(
                format!(
                    "{name}: rover at ({:.1}, {:.1}), {:.0} deg; 10 m x 10 m at {res} m; dark grey = unknown",
                    pose.x,
                    pose.y,
                    pose.yaw.to_degrees()
                ),
                (6, 5),
                ("sans-serif", 16).into_font().color(&WHITE),
            ))
            .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(img)
}

/// Registers DejaVu Sans as "sans-serif" for plotters; `false` (no text) when missing.
fn register_font() -> bool {
    match std::fs::read(FONT_PATH) {
        Ok(bytes) => {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        }
        Err(e) => {
            eprintln!("warning: {FONT_PATH}: {e}; pictures will have no text");
            false
        }
    }
}

fn write_png(path: &Path, img: &Image) -> Result<()> {
    let bytes = img.encode_png()?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
