//! Top-down pictures of a world: terrain colours, hazard footprints (dangerous ones
//! thick red), and whatever the caller draws on top in world coordinates (tracks,
//! goals). Used for the rehearsal's traverse picture and the evaluation's trajectories.

use std::sync::OnceLock;

use plotters::prelude::*;

use sim::Region;
use sim::World;
use vehicle::Image;

/// Font registered as "sans-serif" for picture text.
pub const FONT_PATH: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Registers [`FONT_PATH`] as "sans-serif" once (an error says how to install it).
pub fn register_font() -> Result<(), String> {
    static OK: OnceLock<Result<(), String>> = OnceLock::new();
    OK.get_or_init(|| {
        let bytes = std::fs::read(FONT_PATH).map_err(|e| {
            format!("{FONT_PATH}: {e} (Debian/Ubuntu: apt-get install fonts-dejavu-core)")
        })?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{FONT_PATH} is not a usable font"))
    })
    .clone()
}

/// A picture of the terrain at an integer number of pixels per cell, with white space
/// below it for legends.
pub struct MapCanvas {
    pub img: Image,
    scale: f64,
    ny: usize,
    res: f64,
    /// Height of the terrain part, pixels.
    pub map_h: u32,
}

impl MapCanvas {
    /// Terrain scaled to at most about `max_px` on its longer side, plus `legend_h`
    /// white pixel rows.
    pub fn new(world: &World, max_px: f64, legend_h: u32) -> Self {
        let t = &world.terrain;
        let scale = (max_px / t.nx().max(t.ny()) as f64).floor().max(1.0);
        let (w_px, h_px) = (
            (t.nx() as f64 * scale) as u32,
            (t.ny() as f64 * scale) as u32,
        );
        let mut img = Image::new(w_px, h_px + legend_h);
        let k = scale as usize;
        let colors = t.colors();
        for row in 0..h_px as usize {
            let iy = t.ny() - 1 - row / k;
            for col in 0..w_px as usize {
                img.set_pixel(col as u32, row as u32, colors[iy * t.nx() + col / k]);
            }
        }
        for row in h_px..h_px + legend_h {
            for col in 0..w_px {
                img.set_pixel(col, row, [255, 255, 255]);
            }
        }
        Self {
            img,
            scale,
            ny: t.ny(),
            res: t.resolution(),
            map_h: h_px,
        }
    }

    /// Pixel of a world point (metres).
    pub fn px(&self, p: [f64; 2]) -> (i32, i32) {
        self.mapper().px(p)
    }

    /// The world-to-pixel mapping alone (to use while the image is borrowed).
    pub fn mapper(&self) -> PxMap {
        PxMap {
            scale: self.scale,
            ny: self.ny as f64,
            res: self.res,
        }
    }

    /// Pixels per metre.
    pub fn px_per_m(&self) -> f64 {
        self.scale / self.res
    }

    /// Size in pixels.
    pub fn size(&self) -> (u32, u32) {
        (self.img.width, self.img.height)
    }
}

/// World metres to picture pixels of a [`MapCanvas`].
#[derive(Debug, Clone, Copy)]
pub struct PxMap {
    scale: f64,
    ny: f64,
    res: f64,
}

impl PxMap {
    pub fn px(&self, p: [f64; 2]) -> (i32, i32) {
        let c = p[0] / self.res * self.scale + 0.5 * self.scale;
        let r = (self.ny - 0.5 - p[1] / self.res) * self.scale;
        (c as i32, r as i32)
    }
}

/// Draws every hazard footprint of `world` (dangerous ones thick red, others thin brown).
pub fn draw_hazards<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    canvas_px: &dyn Fn([f64; 2]) -> (i32, i32),
    px_per_m: f64,
    world: &World,
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| format!("{e:?}");
    for hz in &world.hazards {
        let dangerous = world.safety.is_dangerous(hz);
        let style = ShapeStyle {
            color: if dangerous {
                RGBColor(200, 0, 0).to_rgba()
            } else {
                RGBColor(90, 60, 40).to_rgba()
            },
            filled: false,
            stroke_width: if dangerous { 3 } else { 1 },
        };
        match hz.footprint() {
            Region::Disc { c, r } => {
                root.draw(&Circle::new(
                    canvas_px(c),
                    (r * px_per_m).max(1.0) as i32,
                    style,
                ))
                .map_err(err)?;
            }
            Region::Rect(q) => {
                root.draw(&Rectangle::new(
                    [canvas_px([q[0], q[3]]), canvas_px([q[2], q[1]])],
                    style,
                ))
                .map_err(err)?;
            }
            Region::Capsule { a, b, r } => {
                let ang = (b[1] - a[1]).atan2(b[0] - a[0]);
                let mut pts = Vec::new();
                for (c, off) in [(b, 0.0), (a, std::f64::consts::PI)] {
                    for i in 0..=16 {
                        let th = ang + std::f64::consts::FRAC_PI_2
                            - off
                            - i as f64 / 16.0 * std::f64::consts::PI;
                        pts.push(canvas_px([c[0] + r * th.cos(), c[1] + r * th.sin()]));
                    }
                }
                if let Some(&f) = pts.first() {
                    pts.push(f);
                }
                root.draw(&PathElement::new(pts, style)).map_err(err)?;
            }
        }
    }
    Ok(())
}

/// The traverse of one drive: terrain, hazards, the track (blue), goals (magenta rings,
/// filled when reached), the start (blue dot), a safety failure (red cross), and
/// `caption` lines below. Text needs the "sans-serif" font registered.
pub fn traverse(
    world: &World,
    track: &[[f64; 2]],
    goals: &[([f64; 2], bool)],
    failure: Option<[f64; 2]>,
    caption: &[String],
) -> Result<Image, String> {
    let mut canvas = MapCanvas::new(world, 900.0, 18 * caption.len() as u32 + 12);
    let size = canvas.size();
    let map_h = canvas.map_h as i32;
    let m = canvas.px_per_m();
    let pts: Vec<(i32, i32)> = track.iter().map(|p| canvas.px(*p)).collect();
    let goal_px: Vec<((i32, i32), bool)> = goals.iter().map(|(g, r)| (canvas.px(*g), *r)).collect();
    let fail_px = failure.map(|f| canvas.px(f));
    let map = canvas.mapper();
    let to_px = move |p: [f64; 2]| map.px(p);
    {
        let root = BitMapBackend::with_buffer(&mut canvas.img.rgb, size).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        draw_hazards(&root, &to_px, m, world)?;
        if pts.len() > 1 {
            root.draw(&PathElement::new(
                pts.clone(),
                RGBColor(30, 80, 255).stroke_width(3),
            ))
            .map_err(err)?;
        }
        if let Some(&s) = pts.first() {
            root.draw(&Circle::new(s, 5, RGBColor(30, 80, 255).filled()))
                .map_err(err)?;
        }
        for (g, reached) in goal_px {
            let style = ShapeStyle {
                color: RGBColor(235, 30, 200).to_rgba(),
                filled: reached,
                stroke_width: 3,
            };
            root.draw(&Circle::new(g, (0.8 * m).max(4.0) as i32, style))
                .map_err(err)?;
        }
        if let Some(f) = fail_px {
            root.draw(&Cross::new(f, 8, RGBColor(255, 0, 0).stroke_width(3)))
                .map_err(err)?;
        }
        for (i, line) in caption.iter().enumerate() {
            root.draw(&Text::new(
                line.clone(),
                (10, map_h + 6 + 18 * i as i32),
                ("sans-serif", 14).into_font(),
            ))
            .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    Ok(canvas.img)
}
