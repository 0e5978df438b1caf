//! The paper's 1-D example (Fig. 3) re-created: sampling dynamics of a bimodal 1-D
//! policy with an unsafe interval, for no guidance, classifier guidance at several eta
//! and projection (Algorithm 1). Writes one PNG per method into `--out`.
//!
//! `cargo run --release -p pictures --bin guidance-1d -- --out DIR`

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Parser;
use guidance::GuidanceMethod;
use guidance::example_1d::{Example1d, Occupancy, Run1d};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

/// Re-creates the paper's 1-D example (Fig. 3) as PNG pictures.
#[derive(Debug, Parser)]
struct Args {
    /// Directory for the pictures (created if missing).
    #[arg(long, default_value = "logs/guidance-1d")]
    out: PathBuf,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Sample paths drawn per picture (all samples count in the statistics).
    #[arg(long, default_value_t = 80)]
    drawn: usize,
    /// Font file for the labels.
    #[arg(
        long,
        default_value = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf"
    )]
    font: PathBuf,
}

const Y_RANGE: (f32, f32) = (-2.0, 2.0);

fn main() -> Result<()> {
    let args = Args::parse();
    let font = std::fs::read(&args.font).with_context(|| {
        format!(
            "reading the font {} (Debian/Ubuntu: apt-get install fonts-dejavu-core, or pass --font)",
            args.font.display()
        )
    })?;
    register_font(
        "sans-serif",
        FontStyle::Normal,
        Box::leak(font.into_boxed_slice()),
    )
    .map_err(|_| anyhow::anyhow!("{} is not a usable font file", args.font.display()))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the output directory {}", args.out.display()))?;

    let ex = Example1d::default();
    let runs: Vec<(&str, &str, GuidanceMethod)> = vec![
        ("none", "no guidance", GuidanceMethod::None),
        (
            "classifier-eta0.2",
            "classifier, eta = 0.2",
            GuidanceMethod::Classifier { eta: 0.2 },
        ),
        (
            "classifier-eta1",
            "classifier, eta = 1",
            GuidanceMethod::Classifier { eta: 1.0 },
        ),
        (
            "classifier-eta10",
            "classifier, eta = 10",
            GuidanceMethod::Classifier { eta: 10.0 },
        ),
        ("projection", "projection, t2 = 10, t1 = 3", ex.projection()),
        (
            "projection-t2-30",
            "projection, t2 = 30, t1 = 15",
            ex.projection_planner_fractions(),
        ),
    ];
    for (file, title, method) in runs {
        let run = ex.run(&method, args.seed)?;
        let occ = ex.occupancy(&run);
        let path = args.out.join(format!("guidance-1d-{file}.png"));
        draw(&path, &ex, &run, &occ, title, args.drawn)
            .with_context(|| format!("drawing {}", path.display()))?;
        println!(
            "{:<20} unsafe {:5.1}%  left mode {:5.1}%  right mode (safe part) {:5.1}%  -> {}",
            file,
            100.0 * occ.unsafe_fraction,
            100.0 * occ.left_mode,
            100.0 * occ.right_mode,
            path.display()
        );
    }
    Ok(())
}

/// An opaque colour between `c` (`f = 1`) and white (`f = 0`): opaque lines keep the
/// PNG small (blended ones make every pixel a new colour).
fn lighten(c: RGBColor, f: f32) -> RGBColor {
    let m = |v: u8| (255.0 - f * (255.0 - f32::from(v))).round() as u8;
    RGBColor(m(c.0), m(c.1), m(c.2))
}

fn colour(ex: &Example1d, x: f32) -> RGBColor {
    if ex.unsafe_interval.contains(x) {
        RGBColor(200, 30, 30)
    } else if x < ex.unsafe_interval.lo {
        RGBColor(30, 80, 200)
    } else {
        RGBColor(20, 150, 60)
    }
}

const SIZE: (u32, u32) = (960, 360);

/// Renders into memory, then writes the PNG with the `png` crate at high compression.
fn draw(
    path: &Path,
    ex: &Example1d,
    run: &Run1d,
    occ: &Occupancy,
    title: &str,
    drawn: usize,
) -> Result<()> {
    let mut buf = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    render(&mut buf, ex, run, occ, title, drawn)?;
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    // 6 levels per channel (a 216-colour palette): keeps the committed pictures small.
    let level = |v: u8| (u16::from(v) * 5 + 127) / 255;
    let indexed: Vec<u8> = buf
        .chunks_exact(3)
        .map(|p| (level(p[0]) * 36 + level(p[1]) * 6 + level(p[2])) as u8)
        .collect();
    let palette: Vec<u8> = (0..216u16)
        .flat_map(|i| [i / 36, (i / 6) % 6, i % 6].map(|l| (l * 51) as u8))
        .collect();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), SIZE.0, SIZE.1);
    enc.set_color(png::ColorType::Indexed);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_palette(palette);
    enc.set_compression(png::Compression::High);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&indexed)?;
    writer.finish()?;
    Ok(())
}

fn render(
    buf: &mut [u8],
    ex: &Example1d,
    run: &Run1d,
    occ: &Occupancy,
    title: &str,
    drawn: usize,
) -> Result<()> {
    let root = BitMapBackend::with_buffer(buf, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(760);
    let steps = run.x.len().saturating_sub(1) as f32;
    let caption = format!(
        "{title}: unsafe {:.0}%, left mode {:.0}%, right mode {:.0}%",
        100.0 * occ.unsafe_fraction,
        100.0 * occ.left_mode,
        100.0 * occ.right_mode
    );
    let mut chart = ChartBuilder::on(&left)
        .caption(caption, ("sans-serif", 17))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(44)
        .build_cartesian_2d(0f32..steps, Y_RANGE.0..Y_RANGE.1)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("denoising step (noise at 0, sample at T)")
        .y_desc("rover position x (m)")
        .label_style(("sans-serif", 13))
        .draw()?;
    let band = |c: &RGBColor| {
        Rectangle::new(
            [(0.0, ex.unsafe_interval.lo), (steps, ex.unsafe_interval.hi)],
            c.mix(0.18).filled(),
        )
    };
    chart.draw_series(std::iter::once(band(&RED)))?;
    let n = run.final_x.len();
    let stride = (n / drawn.max(1)).max(1);
    // Every stride-th sample, plus up to 20 of those that end unsafe (drawn last).
    let mut picked: Vec<usize> = (0..n).step_by(stride).collect();
    picked.extend(
        (0..n)
            .filter(|&i| i % stride != 0 && ex.unsafe_interval.contains(run.final_x[i]))
            .take(20),
    );
    for i in picked {
        let c = colour(ex, run.final_x[i]);
        let pts = run
            .x
            .iter()
            .enumerate()
            .map(|(s, xs)| (s as f32, xs[i].clamp(Y_RANGE.0, Y_RANGE.1)));
        chart.draw_series(LineSeries::new(pts, lighten(c, 0.45)))?;
    }
    for (_, m, _) in ex.modes {
        chart.draw_series(DashedLineSeries::new(
            [(0.0, m), (steps, m)],
            6,
            4,
            BLACK.mix(0.5).into(),
        ))?;
    }

    // Histogram of the final positions.
    let bins = 80usize;
    let width = (Y_RANGE.1 - Y_RANGE.0) / bins as f32;
    let mut counts = vec![0usize; bins];
    for x in &run.final_x {
        if x.is_finite() && *x >= Y_RANGE.0 && *x < Y_RANGE.1 {
            counts[((x - Y_RANGE.0) / width) as usize] += 1;
        }
    }
    let max = counts.iter().copied().max().unwrap_or(1).max(1) as f32 / n.max(1) as f32;
    let mut hist = ChartBuilder::on(&right)
        .caption("final samples", ("sans-serif", 15))
        .margin(8)
        .x_label_area_size(34)
        .y_label_area_size(10)
        .build_cartesian_2d(0f32..max * 1.1, Y_RANGE.0..Y_RANGE.1)?;
    hist.configure_mesh()
        .disable_mesh()
        .x_labels(3)
        .y_labels(0)
        .label_style(("sans-serif", 12))
        .draw()?;
    hist.draw_series(std::iter::once(Rectangle::new(
        [
            (0.0, ex.unsafe_interval.lo),
            (max * 1.1, ex.unsafe_interval.hi),
        ],
        RED.mix(0.18).filled(),
    )))?;
    hist.draw_series(counts.iter().enumerate().map(|(b, &c)| {
        let y0 = Y_RANGE.0 + b as f32 * width;
        let col = colour(ex, y0 + 0.5 * width);
        Rectangle::new(
            [(0.0, y0), (c as f32 / n.max(1) as f32, y0 + width)],
            col.filled(),
        )
    }))?;
    root.present()?;
    Ok(())
}
