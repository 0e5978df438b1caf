//! Renders a scenario to PNG files a person can look at.
//!
//! ```text
//! cargo run --release -p pictures --bin rover-pictures -- scenarios/mars-sim.toml --out logs/pictures
//! ```
//!
//! Writes into `--out`:
//! - `terrain.png`: top-down colour map with hazard footprints outlined by kind (legend),
//!   start and goal regions, the first trials' starts (blue, with heading), goals
//!   (magenta), straight start-goal lines (white) and ground-truth shortest safe paths
//!   (green, `world::ground_truth`);
//! - `camera-start.png`: the camera view from trial 0's start (or `[rover] start`),
//!   with the goal flag, scaled up 4x;
//! - `camera-hazard-NN.png`: camera views 3 m before each crater, ditch, slope and
//!   rough patch (up to 8), facing it from the `[rover] start` side, scaled up 4x;
//! - `goal-NN.png`: goal images of the first `--goals` trials, scaled up 4x.
//!
//! One function per picture (`picture_*`), each returning an [`Image`]; add new pictures
//! (maps, risk) as further functions and list them in `main`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Parser;
use plotters::prelude::*;
use sim::{HazardKind, Region, TraversabilityGrid, Trial, World};
use vehicle::Image;
use vehicle::frame::Pose2;

#[derive(Parser, Debug)]
#[command(about = "Render a scenario's terrain, hazards, trials and camera views to PNG")]
struct Args {
    /// Scenario file (TOML).
    scenario: PathBuf,
    /// Output directory (created if missing).
    #[arg(long, default_value = "logs/pictures")]
    out: PathBuf,
    /// How many trials to draw on the terrain picture.
    #[arg(long, default_value_t = 12)]
    trials: usize,
    /// How many goal images to write.
    #[arg(long, default_value_t = 4)]
    goals: usize,
}

/// Upscale factor of camera pictures.
const CAMERA_SCALE: u32 = 4;
/// Longest side of the terrain picture, pixels (at least one pixel per cell).
const TERRAIN_PX: f64 = 900.0;
const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

fn main() -> Result<()> {
    let args = Args::parse();
    let text_ok = register_font();
    let world = Arc::new(World::load(&args.scenario)?);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let trials = world.trials()?;
    let shown: Vec<Trial> = trials.iter().take(args.trials).copied().collect();

    let name = args
        .scenario
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    write_png(
        &args.out.join("terrain.png"),
        &picture_terrain(&world, &shown, &name, text_ok)?,
    )?;
    write_png(
        &args.out.join("camera-start.png"),
        &picture_camera_start(&world, trials.first())?.upscaled(CAMERA_SCALE),
    )?;
    for (i, img) in picture_hazard_views(&world)?.into_iter().enumerate() {
        write_png(
            &args.out.join(format!("camera-hazard-{i:02}.png")),
            &img.upscaled(CAMERA_SCALE),
        )?;
    }
    for t in trials.iter().take(args.goals) {
        let img = world.goal_image(t)?.upscaled(CAMERA_SCALE);
        write_png(&args.out.join(format!("goal-{:02}.png", t.index)), &img)?;
    }
    println!(
        "wrote {} ({} hazards, {} trials, {} goal images)",
        args.out.display(),
        world.hazards.len(),
        trials.len(),
        trials.len().min(args.goals)
    );
    Ok(())
}

/// Registers DejaVu Sans as "sans-serif" for plotters; `false` (no text) when missing.
fn register_font() -> bool {
    match std::fs::read(FONT_PATH) {
        Ok(bytes) => {
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
        }
        Err(e) => {
            eprintln!(
                "warning: {FONT_PATH}: {e}; pictures will have no text (apt-get install fonts-dejavu-core)"
            );
            false
        }
    }
}

fn write_png(path: &Path, img: &Image) -> Result<()> {
    let bytes = img.encode_png()?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Outline colour of a hazard kind on the terrain picture.
fn kind_color(kind: HazardKind) -> RGBColor {
    match kind {
        HazardKind::Rock => RGBColor(255, 40, 40),
        HazardKind::Crater => RGBColor(255, 150, 0),
        HazardKind::Ditch => RGBColor(255, 240, 0),
        HazardKind::Slope => RGBColor(0, 230, 255),
        HazardKind::Rough => RGBColor(60, 220, 60),
    }
}

/// Top-down picture: terrain colours, hazard footprints by kind, start/goal regions and
/// the given trials.
fn picture_terrain(world: &World, trials: &[Trial], title: &str, text: bool) -> Result<Image> {
    let t = &world.terrain;
    let scale = (TERRAIN_PX / t.nx().max(t.ny()) as f64).floor().max(1.0);
    let w = (t.nx() as f64 * scale) as u32;
    let h = (t.ny() as f64 * scale) as u32;
    let mut img = Image::new(w, h);
    let k = scale as usize;
    for row in 0..h as usize {
        let iy = t.ny() - 1 - row / k;
        for col in 0..w as usize {
            let ix = col / k;
            img.set_pixel(col as u32, row as u32, t.colors()[iy * t.nx() + ix]);
        }
    }
    let px = |p: [f64; 2]| -> (i32, i32) {
        let c = p[0] / t.resolution() * scale + 0.5 * scale;
        let r = (t.ny() as f64 - 0.5 - p[1] / t.resolution()) * scale;
        (c as i32, r as i32)
    };
    let m = scale / t.resolution(); // pixels per metre
    {
        let root = BitMapBackend::with_buffer(&mut img.rgb, (w, h)).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| anyhow::anyhow!("drawing: {e:?}");
        for hz in &world.hazards {
            let style = ShapeStyle {
                color: kind_color(hz.kind).to_rgba(),
                filled: false,
                stroke_width: if hz.severity >= world.safety.severity_threshold {
                    3
                } else {
                    1
                },
            };
            match hz.footprint() {
                Region::Disc { c, r } => {
                    root.draw(&Circle::new(px(c), (r * m).max(1.0) as i32, style))
                        .map_err(err)?;
                }
                Region::Rect(q) => {
                    root.draw(&Rectangle::new([px([q[0], q[3]]), px([q[2], q[1]])], style))
                        .map_err(err)?;
                }
                Region::Capsule { a, b, r } => {
                    let ang = (b[1] - a[1]).atan2(b[0] - a[0]);
                    let mut pts = Vec::new();
                    for i in 0..=16 {
                        let t = ang + std::f64::consts::FRAC_PI_2
                            - i as f64 / 16.0 * std::f64::consts::PI;
                        pts.push(px([b[0] + r * t.cos(), b[1] + r * t.sin()]));
                    }
                    for i in 0..=16 {
                        let t = ang
                            - std::f64::consts::FRAC_PI_2
                            - i as f64 / 16.0 * std::f64::consts::PI;
                        pts.push(px([a[0] + r * t.cos(), a[1] + r * t.sin()]));
                    }
                    pts.push(pts[0]);
                    root.draw(&PathElement::new(pts, style)).map_err(err)?;
                }
            }
        }
        if let Some(spec) = &world.trials {
            for (r, color) in [
                (spec.start_region, RGBColor(80, 140, 255)),
                (spec.goal_region, RGBColor(235, 30, 200)),
            ] {
                let style = ShapeStyle {
                    color: color.to_rgba(),
                    filled: false,
                    stroke_width: 2,
                };
                root.draw(&Rectangle::new([px([r[0], r[3]]), px([r[2], r[1]])], style))
                    .map_err(err)?;
            }
        }
        let grid = TraversabilityGrid::new(world, 0.2, 0.1, 0.8);
        for tr in trials {
            let s = [tr.start.x, tr.start.y];
            let g = [tr.goal.x, tr.goal.y];
            root.draw(&PathElement::new(
                vec![px(s), px(g)],
                WHITE.mix(0.5).stroke_width(1),
            ))
            .map_err(err)?;
            if let Some(path) = grid.shortest_path(s, g) {
                let pts: Vec<(i32, i32)> = path.iter().map(|p| px(*p)).collect();
                root.draw(&PathElement::new(
                    pts,
                    RGBColor(120, 255, 160).mix(0.8).stroke_width(1),
                ))
                .map_err(err)?;
            }
            root.draw(&Circle::new(px(s), 5, RGBColor(80, 140, 255).filled()))
                .map_err(err)?;
            let head = Pose2::new(tr.start.x, tr.start.y, tr.start.yaw).to_world([1.0, 0.0]);
            root.draw(&PathElement::new(
                vec![px(s), px(head)],
                RGBColor(80, 140, 255).stroke_width(2),
            ))
            .map_err(err)?;
            root.draw(&Circle::new(px(g), 5, RGBColor(235, 30, 200).filled()))
                .map_err(err)?;
        }
        if text {
            let font = ("sans-serif", 14).into_font().color(&WHITE);
            let size = t.size_m();
            root.draw(&Rectangle::new(
                [(0, 0), (w as i32, 26)],
                BLACK.mix(0.55).filled(),
            ))
            .map_err(err)?;
            root.draw(&Rectangle::new(
                [(0, 26), (96, 126)],
                BLACK.mix(0.55).filled(),
            ))
            .map_err(err)?;
            root.draw(&Rectangle::new(
                [(0, h as i32 - 22), (w as i32, h as i32)],
                BLACK.mix(0.55).filled(),
            ))
            .map_err(err)?;
            root.draw(&Text::new(
                format!(
                    "{title}: {:.0} m x {:.0} m, {} hazards, {:?}",
                    size[0],
                    size[1],
                    world.hazards.len(),
                    world.body.model
                ),
                (8, 6),
                font.clone(),
            ))
            .map_err(err)?;
            let kinds = [
                HazardKind::Rock,
                HazardKind::Crater,
                HazardKind::Ditch,
                HazardKind::Slope,
                HazardKind::Rough,
            ];
            for (i, kind) in kinds.iter().enumerate() {
                let y = 28 + 20 * i as i32;
                root.draw(&Rectangle::new(
                    [(8, y), (22, y + 14)],
                    kind_color(*kind).filled(),
                ))
                .map_err(err)?;
                root.draw(&Text::new(kind.name(), (28, y), font.clone()))
                    .map_err(err)?;
            }
            let y = h as i32 - 19;
            root.draw(&Text::new(
                "thick: severity >= threshold, blue: starts, magenta: goals, green: safe path",
                (8, y),
                font,
            ))
            .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(img)
}

/// Camera view from a trial's start with its goal flag (or from `[rover] start` without
/// trials, no flag).
fn picture_camera_start(world: &World, trial: Option<&Trial>) -> Result<Image> {
    let (pose, flags) = match trial {
        Some(t) => (t.start, vec![world.goal_flag([t.goal.x, t.goal.y])]),
        None => (world.start, Vec::new()),
    };
    let state = world.settle(pose).ok_or_else(|| {
        anyhow::anyhow!(
            "start pose ({:.2}, {:.2}) is off the terrain",
            pose.x,
            pose.y
        )
    })?;
    Ok(world.render(&state, &flags))
}

/// Camera views of the non-rock hazards (up to 8): from 3 m before the footprint's edge,
/// on the line from `[rover] start` to the hazard, facing it.
fn picture_hazard_views(world: &World) -> Result<Vec<Image>> {
    let mut out = Vec::new();
    for h in world
        .hazards
        .iter()
        .filter(|h| h.kind != HazardKind::Rock)
        .take(8)
    {
        let b = h.footprint().bounds();
        let c = [0.5 * (b[0] + b[2]), 0.5 * (b[1] + b[3])];
        // Step back from the centre toward the start until 3 m outside the footprint.
        let d = [world.start.x - c[0], world.start.y - c[1]];
        let n = d[0].hypot(d[1]).max(1e-9);
        let u = [d[0] / n, d[1] / n];
        let mut s = 0.0;
        while s < n
            && h.footprint()
                .signed_distance([c[0] + s * u[0], c[1] + s * u[1]])
                < 3.0
        {
            s += 0.05;
        }
        let pose = Pose2::new(c[0] + s * u[0], c[1] + s * u[1], (-u[1]).atan2(-u[0]));
        if let Some(state) = world.settle(pose) {
            out.push(world.render(&state, &[]));
        }
    }
    Ok(out)
}
