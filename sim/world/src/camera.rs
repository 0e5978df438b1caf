//! Egocentric RGB camera: a pinhole camera rendering a height field with a colour map.
//!
//! Rendering is voxel-space column ray casting ("Comanche" style): for each image column
//! a ray is marched over the ground plane in steps of forward depth `z` (from
//! [`NEAR_M`], step `max(MIN_STEP_M, REL_STEP * z)`, up to `max_range_m`); each sample's
//! surface height `h` projects to the image row
//!
//! `row = horizon + (z_cam - h) * f / z`,  `horizon = H/2 + f * tan(pitch)`,
//!
//! with `f = (W/2) / tan(hfov/2)` the focal length in pixels (square pixels, so the
//! vertical field of view follows from the aspect ratio). A y-buffer per column draws
//! front to back, each sample filling the rows between its row and the highest row drawn
//! so far. Pitch is a vertical image shift (the usual voxel-space approximation, exact at
//! the image centre); camera roll is not rendered. Colours are blended into the fog
//! colour by `exp(-z / fog_m)`; rows above the terrain get a vertical sky gradient.
//!
//! Goal markers: survey flags ([`Flag`]) are drawn after the terrain with a per-pixel
//! depth test: a white pole and a coloured banner at its top. They are *render only*:
//! they are not in the height field, so the range sensor never sees them. Their pole
//! is drawn at least 1 pixel wide and the banner at least 2 x 2 pixels, so a flag is
//! visible at any distance within `max_range_m` (a beacon a learned policy can steer
//! toward); the banner is fogged over [`BANNER_FOG_FACTOR`] times the fog distance so its
//! colour stays distinct from the sky.

use shared::scenario::world::CameraSpec;
pub use vehicle::Image;

/// Nearest rendered depth, metres.
pub const NEAR_M: f32 = 0.2;
/// Smallest march step, metres.
pub const MIN_STEP_M: f32 = 0.04;
/// March step as a fraction of the depth (about one pixel's footprint at 96 px, 90 deg).
pub const REL_STEP: f32 = 0.012;
/// Sky colour at the horizon (also the fog colour) and at the zenith, sRGB.
pub const SKY_HORIZON: [u8; 3] = [222, 186, 146];
pub const SKY_ZENITH: [u8; 3] = [140, 104, 88];
/// The banner of a survey flag is fogged over this many times the fog distance (a bright,
/// retro-reflective beacon that stays distinct from the sky far away).
pub const BANNER_FOG_FACTOR: f64 = 2.0;
/// Pole colour of a survey flag.
pub const POLE_RGB: [u8; 3] = [245, 245, 240];

/// A surface the camera can render: height (metres) and colour at a world point.
pub trait ColorSurface {
    /// Height and colour at `(x, y)`; `None` where there is no surface.
    fn sample(&self, x: f32, y: f32) -> Option<(f32, [u8; 3])>;
}

/// Camera errors.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("{field}: {reason}")]
    InvalidConfig { field: String, reason: String },
}

/// Camera intrinsics and render settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Horizontal field of view, radians.
    pub hfov_rad: f64,
    /// Mount pitch relative to the body, radians, positive up.
    pub mount_pitch_rad: f64,
    /// Farthest rendered depth, metres.
    pub max_range_m: f64,
    /// Fog distance (63 % fog), metres.
    pub fog_m: f64,
}

impl Default for CameraConfig {
    /// 96 x 96, 90 deg, pitched 12 deg down, 40 m range, 35 m fog (as [`CameraSpec`]'s
    /// defaults).
    fn default() -> Self {
        Self {
            width: 96,
            height: 96,
            hfov_rad: 90f64.to_radians(),
            mount_pitch_rad: (-12f64).to_radians(),
            max_range_m: 40.0,
            fog_m: 35.0,
        }
    }
}

impl CameraConfig {
    /// From `[rover.camera]`, checked.
    pub fn from_spec(spec: &CameraSpec) -> Result<Self, CameraError> {
        let bad = |field: &str, reason: String| CameraError::InvalidConfig {
            field: format!("rover.camera.{field}"),
            reason,
        };
        for (name, v) in [("width", spec.width), ("height", spec.height)] {
            if !(8..=2048).contains(&v) {
                return Err(bad(name, format!("must be in 8..=2048 pixels, got {v}")));
            }
        }
        if !(spec.hfov_deg > 10.0 && spec.hfov_deg < 170.0) {
            return Err(bad(
                "hfov_deg",
                format!("must be in (10, 170), got {}", spec.hfov_deg),
            ));
        }
        if spec.pitch_deg.is_nan() || spec.pitch_deg.abs() >= 60.0 {
            return Err(bad(
                "pitch_deg",
                format!("must be in (-60, 60), got {}", spec.pitch_deg),
            ));
        }
        if !(spec.max_range_m > 1.0 && spec.max_range_m <= 1000.0) {
            return Err(bad(
                "max_range_m",
                format!("must be in (1, 1000], got {}", spec.max_range_m),
            ));
        }
        if !(spec.fog_m > 0.0 && spec.fog_m.is_finite()) {
            return Err(bad(
                "fog_m",
                format!("must be a finite number > 0, got {}", spec.fog_m),
            ));
        }
        Ok(Self {
            width: spec.width,
            height: spec.height,
            hfov_rad: spec.hfov_deg.to_radians(),
            mount_pitch_rad: spec.pitch_deg.to_radians(),
            max_range_m: spec.max_range_m,
            fog_m: spec.fog_m,
        })
    }

    /// Focal length, pixels: `(W/2) / tan(hfov/2)`.
    pub fn focal_px(&self) -> f64 {
        0.5 * f64::from(self.width) / (0.5 * self.hfov_rad).tan()
    }
}

/// Where the camera is: optical centre (world frame, metres), yaw (rad, CCW from +x)
/// and pitch (rad, positive up; body pitch plus mount pitch).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraPose {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
    pub pitch: f64,
}

/// A render-only survey flag (goal marker).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Flag {
    /// Base of the pole, world frame, metres.
    pub x: f64,
    pub y: f64,
    pub base_z: f64,
    /// Pole height, metres.
    pub height_m: f64,
    /// Pole radius, metres.
    pub pole_radius_m: f64,
    /// Banner width and height, metres (the banner hangs at the pole's top, to the right).
    pub banner_m: [f64; 2],
    /// Banner colour.
    pub rgb: [u8; 3],
}

impl Flag {
    /// The standard goal flag: 1.5 m pole of 3 cm radius, 0.5 m x 0.35 m magenta banner
    /// (a colour absent from the regolith palette).
    pub fn survey(x: f64, y: f64, base_z: f64) -> Self {
        Self {
            x,
            y,
            base_z,
            height_m: 1.5,
            pole_radius_m: 0.03,
            banner_m: [0.5, 0.35],
            rgb: [235, 30, 200],
        }
    }
}

/// The pixels of one column a march step draws: rows `rows` (top first) at depth `z`.
struct Span {
    col: usize,
    rows: std::ops::Range<i32>,
    z: f32,
}

/// A surface colour seen through `z` metres of fog (`inv_fog` per metre, fog colour `fog`).
fn fog_mix(color: [u8; 3], z: f32, inv_fog: f32, fog: [f32; 3]) -> [u8; 3] {
    let vis = (-z * inv_fog).exp();
    let mut px = [0u8; 3];
    for k in 0..3 {
        px[k] = (f32::from(color[k]) * vis + fog[k] * (1.0 - vis)) as u8;
    }
    px
}

/// Paints `span` of a `w`-pixel-wide image with `px`, and its depths.
fn paint(rgb: &mut [u8], depth: &mut [f32], w: usize, span: Span, px: [u8; 3]) {
    for r in span.rows {
        let i = r as usize * w + span.col;
        rgb[3 * i..3 * i + 3].copy_from_slice(&px);
        depth[i] = span.z;
    }
}

/// The camera.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
    /// The column march's depths, nearest first: the same for every column and frame.
    zs: Vec<f32>,
}

impl Camera {
    pub fn new(cfg: CameraConfig) -> Self {
        let max_z = cfg.max_range_m as f32;
        let mut zs = Vec::new();
        let mut z = NEAR_M;
        while z < max_z {
            zs.push(z);
            z += MIN_STEP_M.max(REL_STEP * z);
        }
        Self { cfg, zs }
    }

    pub fn config(&self) -> &CameraConfig {
        &self.cfg
    }

    /// Renders `surface` with `flags` from `pose`.
    pub fn render<S: ColorSurface + ?Sized>(
        &self,
        surface: &S,
        flags: &[Flag],
        pose: &CameraPose,
    ) -> Image {
        let mut img = Image::new(self.cfg.width, self.cfg.height);
        let mut depth = Vec::new();
        self.render_into(surface, flags, pose, &mut img, &mut depth);
        img
    }

    /// Image column and row (continuous, pixel centres at `+0.5`) where world point `p`
    /// projects, or `None` behind the near plane.
    pub fn project(&self, pose: &CameraPose, p: [f64; 3]) -> Option<[f64; 2]> {
        let f = self.cfg.focal_px();
        let (s, c) = pose.yaw.sin_cos();
        let (dx, dy) = (p[0] - pose.x, p[1] - pose.y);
        let fwd = c * dx + s * dy;
        let left = -s * dx + c * dy;
        if fwd < f64::from(NEAR_M) {
            return None;
        }
        let horizon = 0.5 * f64::from(self.cfg.height) + f * pose.pitch.tan();
        Some([
            0.5 * f64::from(self.cfg.width) - left * f / fwd,
            horizon + (pose.z - p[2]) * f / fwd,
        ])
    }

    /// Renders into `img` (resized if needed), using `depth` as the depth buffer
    /// (forward depth per pixel, metres; `f32::INFINITY` for sky).
    pub fn render_into<S: ColorSurface + ?Sized>(
        &self,
        surface: &S,
        flags: &[Flag],
        pose: &CameraPose,
        img: &mut Image,
        depth: &mut Vec<f32>,
    ) {
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        if img.width as usize != w || img.height as usize != h {
            *img = Image::new(self.cfg.width, self.cfg.height);
        }
        depth.clear();
        depth.resize(w * h, f32::INFINITY);
        let f = self.cfg.focal_px() as f32;
        let horizon = 0.5 * h as f32 + f * (pose.pitch as f32).tan();
        let (s, c) = (pose.yaw as f32).sin_cos();
        let (cx, cy, cz) = (pose.x as f32, pose.y as f32, pose.z as f32);
        let inv_fog = 1.0 / self.cfg.fog_m as f32;
        let fog = SKY_HORIZON.map(f32::from);
        let sky: Vec<[u8; 3]> = (0..h)
            .map(|row| {
                let t = ((horizon - row as f32) / (0.6 * h as f32)).clamp(0.0, 1.0);
                let mut out = [0u8; 3];
                for k in 0..3 {
                    let v = f32::from(SKY_HORIZON[k]) * (1.0 - t) + f32::from(SKY_ZENITH[k]) * t;
                    out[k] = v.round() as u8;
                }
                out
            })
            .collect();
        let rgb = &mut img.rgb;
        // Per chunk of steps: first every step's surface sample and its top row (loads
        // that do not wait on one another), then the occlusion walk over them (the
        // branches on the samples no longer stall the loads). The same steps in the same
        // order as a one-pass march: the walk stops where the column is full, and a
        // sample has no effect but its value.
        const CHUNK: usize = 64;
        let mut tops = [(f32::INFINITY, [0u8; 3]); CHUNK];
        for col in 0..w {
            // Ray direction per unit forward depth: forward + right * u, u = offset / f.
            let u = (col as f32 + 0.5 - 0.5 * w as f32) / f;
            let (dx, dy) = (c + s * u, s - c * u);
            let mut ybuf = h as i32;
            'column: for chunk in self.zs.chunks(CHUNK) {
                for (t, &z) in tops.iter_mut().zip(chunk) {
                    *t = match surface.sample(cx + dx * z, cy + dy * z) {
                        Some((hz, color)) => {
                            let row = horizon + (cz - hz) * f / z;
                            // `risk::num::ceil`: the same value without a libm call.
                            ((risk::num::ceil(f64::from(row)) as f32).max(0.0), color)
                        }
                        // No surface: never drawn.
                        None => (f32::INFINITY, [0; 3]),
                    };
                }
                for (&(top, color), &z) in tops.iter().zip(chunk) {
                    if ybuf <= 0 {
                        break 'column;
                    }
                    if top < ybuf as f32 {
                        let span = Span {
                            col,
                            rows: top as i32..ybuf,
                            z,
                        };
                        paint(rgb, depth, w, span, fog_mix(color, z, inv_fog, fog));
                        ybuf = top as i32;
                    }
                }
            }
            for (r, sky_px) in sky.iter().enumerate().take(ybuf.max(0) as usize) {
                let i = r * w + col;
                rgb[3 * i..3 * i + 3].copy_from_slice(sky_px);
            }
        }
        for flag in flags {
            self.draw_flag(flag, pose, img, depth);
        }
    }

    fn draw_flag(&self, flag: &Flag, pose: &CameraPose, img: &mut Image, depth: &[f32]) {
        let (s, c) = pose.yaw.sin_cos();
        let (dx, dy) = (flag.x - pose.x, flag.y - pose.y);
        let fwd = c * dx + s * dy;
        if fwd < f64::from(NEAR_M) || fwd > self.cfg.max_range_m {
            return;
        }
        let Some([col, bottom]) = self.project(pose, [flag.x, flag.y, flag.base_z]) else {
            return;
        };
        let top = bottom - flag.height_m * self.cfg.focal_px() / fwd;
        let scale = self.cfg.focal_px() / fwd;
        let half = (flag.pole_radius_m * scale).max(0.5);
        let fogged = |c: [u8; 3], fog_m: f64| {
            let vis = (-fwd / fog_m).exp();
            let mut o = [0u8; 3];
            for k in 0..3 {
                o[k] = (f64::from(c[k]) * vis + f64::from(SKY_HORIZON[k]) * (1.0 - vis)) as u8;
            }
            o
        };
        let zf = fwd as f32;
        let (w, h) = (self.cfg.width as i64, self.cfg.height as i64);
        let mut fill = |x0: f64, x1: f64, y0: f64, y1: f64, color: [u8; 3]| {
            let (cx0, cx1) = ((x0.floor() as i64).max(0), (x1.ceil() as i64).min(w));
            let (ry0, ry1) = ((y0.floor() as i64).max(0), (y1.ceil() as i64).min(h));
            for r in ry0..ry1 {
                for cc in cx0..cx1 {
                    let i = (r * w + cc) as usize;
                    if zf < depth[i] {
                        img.rgb[3 * i..3 * i + 3].copy_from_slice(&color);
                    }
                }
            }
        };
        fill(
            col - half,
            col + half,
            top,
            bottom,
            fogged(POLE_RGB, self.cfg.fog_m),
        );
        let bw = (flag.banner_m[0] * scale).max(2.0);
        let bh = (flag.banner_m[1] * scale).max(2.0);
        fill(
            col,
            col + bw,
            top,
            top + bh,
            fogged(flag.rgb, BANNER_FOG_FACTOR * self.cfg.fog_m),
        );
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Flat plane z = 0 of uniform colour, with an optional box "rock" (dark).
    struct Plane {
        rock: Option<([f32; 2], f32, f32)>,
    }

    impl ColorSurface for Plane {
        fn sample(&self, x: f32, y: f32) -> Option<(f32, [u8; 3])> {
            if let Some((c, r, hgt)) = self.rock
                && (x - c[0]).abs() < r
                && (y - c[1]).abs() < r
            {
                return Some((hgt, [40, 40, 40]));
            }
            Some((0.0, [180, 120, 80]))
        }
    }

    fn pose() -> CameraPose {
        CameraPose {
            x: 0.0,
            y: 0.0,
            z: 0.5,
            yaw: 0.0,
            pitch: 0.0,
        }
    }

    /// Hills, a wall and a hole: heights from -1 to 3 m, no surface where `x` is in
    /// (14, 15), so that columns fill up early (the wall), late or never.
    struct Hills;

    impl ColorSurface for Hills {
        fn sample(&self, x: f32, y: f32) -> Option<(f32, [u8; 3])> {
            if (14.0..15.0).contains(&x) {
                return None;
            }
            let wall = if (6.0..6.5).contains(&x) && y > 0.0 {
                3.0
            } else {
                0.0
            };
            let h = 0.6 * (0.7 * x).sin() * (0.45 * y).cos() + 0.3 * (2.1 * y + x).sin() + wall;
            let c = ((x * 13.0 + y * 7.0).rem_euclid(97.0)) as u8;
            Some((h, [100 + c, 80 + c / 2, 60]))
        }
    }

    /// The one-pass column march the chunked one replaced: sample, project, draw if above
    /// what is drawn, step; stop when the column is full.
    fn render_one_pass<S: ColorSurface>(
        cam: &Camera,
        surface: &S,
        pose: &CameraPose,
    ) -> (Image, Vec<f32>) {
        let cfg = &cam.cfg;
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let mut img = Image::new(cfg.width, cfg.height);
        let mut depth = vec![f32::INFINITY; w * h];
        let f = cfg.focal_px() as f32;
        let horizon = 0.5 * h as f32 + f * (pose.pitch as f32).tan();
        let (s, c) = (pose.yaw as f32).sin_cos();
        let (cx, cy, cz) = (pose.x as f32, pose.y as f32, pose.z as f32);
        let (max_z, inv_fog) = (cfg.max_range_m as f32, 1.0 / cfg.fog_m as f32);
        let fog = SKY_HORIZON.map(f32::from);
        for col in 0..w {
            let u = (col as f32 + 0.5 - 0.5 * w as f32) / f;
            let (dx, dy) = (c + s * u, s - c * u);
            let mut ybuf = h as i32;
            let mut z = NEAR_M;
            while z < max_z && ybuf > 0 {
                if let Some((hz, color)) = surface.sample(cx + dx * z, cy + dy * z) {
                    let row = horizon + (cz - hz) * f / z;
                    let top = (f64::from(row).ceil() as f32).max(0.0);
                    if top < ybuf as f32 {
                        let span = Span {
                            col,
                            rows: top as i32..ybuf,
                            z,
                        };
                        paint(
                            &mut img.rgb,
                            &mut depth,
                            w,
                            span,
                            fog_mix(color, z, inv_fog, fog),
                        );
                        ybuf = top as i32;
                    }
                }
                z += MIN_STEP_M.max(REL_STEP * z);
            }
        }
        (img, depth)
    }

    #[test]
    fn the_chunked_march_draws_what_a_one_pass_march_draws() {
        for (wd, ht) in [(96, 96), (64, 64), (160, 120)] {
            let cam = Camera::new(CameraConfig {
                width: wd,
                height: ht,
                ..CameraConfig::default()
            });
            for k in 0..24 {
                let a = f64::from(k);
                let pose = CameraPose {
                    x: 0.5 * a - 2.0,
                    y: (0.7 * a).sin() * 3.0,
                    z: 0.3 + 0.25 * (a % 5.0),
                    yaw: 0.55 * a,
                    pitch: 0.12 * (a % 7.0) - 0.35,
                };
                let (want, want_depth) = render_one_pass(&cam, &Hills, &pose);
                let mut got = Image::new(1, 1);
                let mut depth = Vec::new();
                cam.render_into(&Hills, &[], &pose, &mut got, &mut depth);
                // Sky rows are painted after the march in both; compare the ground.
                for (i, (&d, &e)) in depth.iter().zip(&want_depth).enumerate() {
                    assert!(
                        d == e || (d.is_infinite() && e.is_infinite()),
                        "{wd}x{ht} pose {k} pixel {i}: depth {d} != {e}"
                    );
                    if e.is_finite() {
                        assert_eq!(
                            got.rgb[3 * i..3 * i + 3],
                            want.rgb[3 * i..3 * i + 3],
                            "{wd}x{ht} pose {k} pixel {i}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn horizon_splits_sky_and_ground() {
        let cam = Camera::new(CameraConfig::default());
        let img = cam.render(&Plane { rock: None }, &[], &pose());
        // Top row is sky (zenith side), bottom row is ground.
        let top = img.pixel(48, 0);
        let bottom = img.pixel(48, 95);
        assert!(top[0] < SKY_HORIZON[0], "{top:?}");
        assert!((i32::from(bottom[0]) - 180).abs() < 10, "{bottom:?}");
        // Just above the horizon is sky; row 60 is ground.
        assert_ne!(img.pixel(48, 40), img.pixel(48, 60));
    }

    #[test]
    fn rock_in_front_changes_the_centre() {
        let cam = Camera::new(CameraConfig::default());
        let clear = cam.render(&Plane { rock: None }, &[], &pose());
        let rock = cam.render(
            &Plane {
                rock: Some(([3.0, 0.0], 0.3, 0.4)),
            },
            &[],
            &pose(),
        );
        // The rock top at 0.4 m (camera 0.5 m) projects just below the horizon.
        let row = cam.project(&pose(), [2.7, 0.0, 0.4]).unwrap()[1] as u32;
        let px = rock.pixel(48, row + 1);
        assert!(px[0] < 80, "rock pixel {px:?}");
        assert_ne!(clear.pixel(48, row + 1), px);
        // Far to the side is unchanged.
        assert_eq!(clear.pixel(5, row + 1), rock.pixel(5, row + 1));
    }

    #[test]
    fn flag_appears_at_the_expected_column() {
        let cam = Camera::new(CameraConfig::default());
        let pose = pose();
        // 10 m ahead, 5 m to the left: 45 deg half-fov, so column 48 - 5/10 * 48 = 24.
        let flag = Flag::survey(10.0, 5.0, 0.0);
        let img = cam.render(&Plane { rock: None }, &[flag], &pose);
        let [col, bottom] = cam.project(&pose, [10.0, 5.0, 0.0]).unwrap();
        assert!((col - 24.0).abs() < 1e-9);
        let mid_row = (bottom - 0.5 * 1.5 * cam.config().focal_px() / 10.0) as u32;
        // The pole's colour blended toward the fog colour by exp(-10 / 35).
        let vis = (-10.0f64 / 35.0).exp();
        let mut expected = [0u8; 3];
        for k in 0..3 {
            expected[k] =
                (f64::from(POLE_RGB[k]) * vis + f64::from(SKY_HORIZON[k]) * (1.0 - vis)) as u8;
        }
        assert_eq!(img.pixel(col as u32, mid_row), expected);
        // A far flag (35 m) is still visible: some magenta-ish pixel exists.
        let far = Flag::survey(35.0, 0.0, 0.0);
        let img = cam.render(&Plane { rock: None }, &[far], &pose);
        let magenta = (0..96)
            .flat_map(|y| (0..96).map(move |x| (x, y)))
            .any(|(x, y)| {
                let p = img.pixel(x, y);
                p[2] > p[1] + 40
            });
        assert!(magenta, "far flag not visible");
        // Behind the camera: nothing drawn.
        let behind = Flag::survey(-5.0, 0.0, 0.0);
        let a = cam.render(&Plane { rock: None }, &[behind], &pose);
        let b = cam.render(&Plane { rock: None }, &[], &pose);
        assert_eq!(a, b);
    }

    #[test]
    fn flag_is_occluded_by_a_nearer_rock() {
        let cam = Camera::new(CameraConfig::default());
        let flag = Flag::survey(10.0, 0.0, 0.0);
        let surf = Plane {
            rock: Some(([2.0, 0.0], 0.5, 2.0)),
        };
        let img = cam.render(&surf, &[flag], &pose());
        let [col, bottom] = cam.project(&pose(), [10.0, 0.0, 0.0]).unwrap();
        let p = img.pixel(col as u32, bottom as u32 - 2);
        assert!(p[0] < 80, "rock should hide the pole: {p:?}");
    }

    #[test]
    fn png_round_trip_header() {
        let img = Image::new(4, 3);
        let png = img.encode_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
        assert_eq!(img.upscaled(2).width, 8);
    }

    #[test]
    fn bad_config_names_the_field() {
        let spec = CameraSpec {
            hfov_deg: 200.0,
            ..CameraSpec::default()
        };
        let e = CameraConfig::from_spec(&spec).unwrap_err().to_string();
        assert!(e.contains("rover.camera.hfov_deg"), "{e}");
    }
}
