//! Pictures of an evaluation (plotters, PNG):
//!
//! - `trajectories-SCENARIO.png`: the scenario's terrain (top-down colours), hazard
//!   footprints (dangerous ones thick), and the driven paths of each table method over
//!   its first trials (one colour per method; a red cross where a safety failure ended
//!   the drive, a white dot where the goal was reached), starts and goals;
//! - `gs-sf-SCENARIO.png`: Safety Failure and Goal Success per method with Wilson 95 %
//!   intervals;
//! - `sweep-PARAM.png`: SF and GS against the swept parameter, one line per scenario,
//!   with Wilson 95 % intervals.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use super::{Arm, Cell, Report, ScenarioRun, Sweep, wilson};
use pictures::{MapCanvas, draw_hazards};
use vehicle::Image;

/// Font registered as "sans-serif".
pub use pictures::FONT_PATH;
const TERRAIN_PX: f64 = 900.0;

type PicResult<T> = Result<T, String>;

fn font() -> PicResult<()> {
    pictures::register_font()
}

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("drawing: {e:?}")
}

/// Colour of the `i`-th method.
pub fn method_color(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(230, 25, 75),
        RGBColor(255, 225, 25),
        RGBColor(0, 130, 200),
        RGBColor(245, 130, 48),
        RGBColor(60, 220, 75),
        RGBColor(145, 30, 180),
        RGBColor(70, 240, 240),
        RGBColor(240, 50, 230),
    ];
    C[i % C.len()]
}

/// Writes every picture; returns their paths.
pub fn write_all(report: &Report, worlds: &[ScenarioRun], out: &Path) -> PicResult<Vec<PathBuf>> {
    font()?;
    let mut files = Vec::new();
    for w in worlds {
        let p = out.join(format!("trajectories-{}.png", w.name));
        let img = trajectories(report, w)?;
        let bytes = img.encode_png().map_err(|e| e.to_string())?;
        std::fs::write(&p, bytes).map_err(|e| format!("{}: {e}", p.display()))?;
        files.push(p);
        let p = out.join(format!("gs-sf-{}.png", w.name));
        let cells: Vec<&Cell> = report
            .table_arms()
            .into_iter()
            .filter_map(|a| report.cell(a, &w.name))
            .collect();
        if !cells.is_empty() {
            bars(&p, &w.name, &cells)?;
            files.push(p);
        }
    }
    for sw in &report.sweeps {
        let p = out.join(format!("sweep-{}.png", sw.param.name()));
        sweep(&p, report, sw)?;
        files.push(p);
    }
    Ok(files)
}

/// Top-down terrain with the drives of the table methods.
pub fn trajectories(report: &Report, w: &ScenarioRun) -> PicResult<Image> {
    let world = &w.world;
    let legend_h = 24 * (report.table_arms().len() as u32 + 2) + 8;
    let mut canvas = MapCanvas::new(world, TERRAIN_PX, legend_h);
    let (w_px, h_total) = canvas.size();
    let h_px = canvas.map_h;
    let m = canvas.px_per_m();
    let map = canvas.mapper();
    let px = move |p: [f64; 2]| map.px(p);
    {
        let root =
            BitMapBackend::with_buffer(&mut canvas.img.rgb, (w_px, h_total)).into_drawing_area();
        draw_hazards(&root, &px, m, world)?;
        let shown: Vec<_> = w.trials.iter().take(report.draw_trials).collect();
        for plan in &shown {
            let tr = &plan.trial;
            root.draw(&Circle::new(
                px([tr.start.x, tr.start.y]),
                4,
                RGBColor(40, 90, 255).filled(),
            ))
            .map_err(err)?;
            root.draw(&Circle::new(
                px([tr.goal.x, tr.goal.y]),
                (tr.goal_tolerance_m * m) as i32,
                ShapeStyle {
                    color: RGBColor(235, 30, 200).to_rgba(),
                    filled: false,
                    stroke_width: 2,
                },
            ))
            .map_err(err)?;
        }
        let font = ("sans-serif", 16).into_font();
        for (ai, arm) in report.table_arms().into_iter().enumerate() {
            let color = method_color(ai);
            let label = arm.label();
            for plan in &shown {
                let Some(r) = report.records.iter().find(|r| {
                    r.arm == label && r.scenario == w.name && r.trial == plan.trial.index
                }) else {
                    continue;
                };
                let pts: Vec<(i32, i32)> = r
                    .poses
                    .iter()
                    .map(|p| px([f64::from(p[0]), f64::from(p[1])]))
                    .collect();
                root.draw(&PathElement::new(pts.clone(), color.stroke_width(2)))
                    .map_err(err)?;
                if let Some(&end) = pts.last() {
                    if r.safety_failure {
                        root.draw(&Cross::new(end, 7, RGBColor(255, 0, 0).stroke_width(3)))
                            .map_err(err)?;
                    } else if r.goal_success {
                        root.draw(&Circle::new(end, 5, WHITE.filled()))
                            .map_err(err)?;
                    }
                }
            }
            let y = h_px as i32 + 8 + 24 * ai as i32;
            root.draw(&PathElement::new(
                vec![(10, y + 8), (50, y + 8)],
                color.stroke_width(4),
            ))
            .map_err(err)?;
            root.draw(&Text::new(arm.paper_label(), (60, y), font.clone()))
                .map_err(err)?;
        }
        let y = h_px as i32 + 8 + 24 * report.table_arms().len() as i32;
        for (i, line) in [
            format!(
                "{}: first {} trials per method; red cross = safety failure,",
                w.name,
                shown.len()
            ),
            "white dot = goal success; blue = start, magenta = goal tolerance; \
             thick red = dangerous hazard"
                .to_string(),
        ]
        .into_iter()
        .enumerate()
        {
            root.draw(&Text::new(
                line,
                (10, y + 16 * i as i32),
                ("sans-serif", 13).into_font(),
            ))
            .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(canvas.img)
}

/// GS and SF bars with Wilson intervals for one scenario.
/// The three outcomes a picture shows: title, and a cell's percentage with its Wilson
/// interval (fractions).
type Outcome = fn(&Cell) -> (f64, (f64, f64));
const OUTCOMES: [(&str, Outcome); 3] = [
    ("Safety Failure (%) ↓", |c| (c.sf_pct(), c.sf_ci)),
    ("Goal Success (%) ↑", |c| (c.gs_pct(), c.gs_ci)),
    ("stalled (%)", |c| {
        let k = c.stalled();
        (100.0 * f64::from(k) / f64::from(c.n.max(1)), wilson(k, c.n))
    }),
];

/// An arm's label without its gamma (the pictures' arms share it; the tables say it).
fn short_label(a: &Arm) -> String {
    let l = a.label();
    let Some((name, params)) = l.strip_suffix(')').and_then(|l| l.split_once('(')) else {
        return l;
    };
    let kept: Vec<&str> = params
        .split(',')
        .filter(|p| !p.starts_with("gamma="))
        .collect();
    if kept.is_empty() {
        name.to_string()
    } else {
        format!("{name}({})", kept.join(","))
    }
}

pub fn bars(path: &Path, scenario: &str, cells: &[&Cell]) -> PicResult<()> {
    // Bars are numbered; the legend below names them (labels are too long for the axis).
    let legend_rows = cells.len().div_ceil(3) as u32;
    let root = BitMapBackend::new(path, (1650, 500 + 22 * legend_rows + 16)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (top, bottom) = root.split_vertically(500);
    let panels = top.split_evenly((1, 3));
    for (i, c) in cells.iter().enumerate() {
        let (col, row) = (
            (i as u32 / legend_rows) as i32,
            (i as u32 % legend_rows) as i32,
        );
        bottom
            .draw(&Text::new(
                format!("{}: {}", i + 1, short_label(&c.arm)),
                (60 + 540 * col, 6 + 22 * row),
                ("sans-serif", 15).into_font(),
            ))
            .map_err(err)?;
    }
    let n_note = match cells.first().map(|c| c.n) {
        Some(n) if cells.iter().all(|c| c.n == n) => format!(", n = {n}"),
        _ => String::new(),
    };
    for (area, (title, outcome)) in panels.iter().zip(OUTCOMES) {
        let n = cells.len();
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{scenario}: {title}{n_note}"), ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(45)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0f64..100f64)
            .map_err(err)?;
        let labels: Vec<String> = (1..=n).map(|i| i.to_string()).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|x| {
                let i = x.round();
                if (x - i).abs() < 1e-6 && i >= 0.0 {
                    labels.get(i as usize).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc("% of trials (Wilson 95 %)")
            .draw()
            .map_err(err)?;
        for (i, c) in cells.iter().enumerate() {
            let x = i as f64;
            let (v, ci) = outcome(c);
            chart
                .draw_series([Rectangle::new(
                    [(x - 0.35, 0.0), (x + 0.35, v)],
                    method_color(i).filled(),
                )])
                .map_err(err)?;
            let (lo, hi) = (100.0 * ci.0, 100.0 * ci.1);
            chart
                .draw_series([
                    PathElement::new(vec![(x, lo), (x, hi)], BLACK.stroke_width(2)),
                    PathElement::new(vec![(x - 0.12, lo), (x + 0.12, lo)], BLACK.stroke_width(2)),
                    PathElement::new(vec![(x - 0.12, hi), (x + 0.12, hi)], BLACK.stroke_width(2)),
                ])
                .map_err(err)?;
            chart
                .draw_series([Text::new(
                    if n_note.is_empty() {
                        format!("{v:.0}% (n={})", c.n)
                    } else {
                        format!("{v:.0}%")
                    },
                    (x - 0.3, (hi + 3.0).min(96.0)),
                    ("sans-serif", 13).into_font(),
                )])
                .map_err(err)?;
        }
    }
    root.present().map_err(err)
}

/// SF, GS and stalled against the swept parameter.
pub fn sweep(path: &Path, report: &Report, sw: &Sweep) -> PicResult<()> {
    let arms = report.sweep_arms(sw);
    let xs: Vec<f64> = arms.iter().map(|(v, _)| f64::from(*v)).collect();
    let (lo, hi) = xs
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let pad = ((hi - lo) * 0.08).max(0.05);
    let (x0, x1) = if lo.is_finite() {
        (lo - pad, hi + pad)
    } else {
        (0.0, 1.0)
    };
    let root = BitMapBackend::new(path, (1650, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let panels = root.split_evenly((1, 3));
    for (area, (title, outcome)) in panels.iter().zip(OUTCOMES) {
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "{} against {}: {title}",
                    sw.param.method().name(),
                    sw.param.name()
                ),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(45)
            .build_cartesian_2d(x0..x1, 0f64..100f64)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(sw.param.name())
            .y_desc("% of trials (Wilson 95 %)")
            .draw()
            .map_err(err)?;
        for (si, sc) in report.scenarios.iter().enumerate() {
            let color = method_color(si + 2);
            let pts: Vec<(f64, f64, f64, f64)> = arms
                .iter()
                .filter_map(|(v, a)| report.cell(a, sc).map(|c| (f64::from(*v), c)))
                .map(|(x, c)| {
                    let (v, ci) = outcome(c);
                    (x, v, 100.0 * ci.0, 100.0 * ci.1)
                })
                .collect();
            chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|p| (p.0, p.1)),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(sc.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                });
            for p in &pts {
                let dx = (x1 - x0) * 0.01 * (si as f64 - 1.0);
                chart
                    .draw_series([
                        PathElement::new(
                            vec![(p.0 + dx, p.2), (p.0 + dx, p.3)],
                            color.stroke_width(1),
                        ),
                        PathElement::new(vec![(p.0, p.1)], color.stroke_width(1)),
                    ])
                    .map_err(err)?;
                chart
                    .draw_series([Circle::new((p.0, p.1), 4, color.filled())])
                    .map_err(err)?;
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)
}
