//! Range sensor: a fan of rays ray-marched through a [`HeightField`], as a spinning lidar
//! or a depth camera would see the terrain, feeding the egocentric [`ElevationMap`].
//!
//! # Geometry
//! The sensor sits `mount_height` above the ground under the rover, level in
//! [`RangeSensor::scan`]; [`RangeSensor::scan_attitude`]
//! applies a body attitude (yaw, pitch, roll) for callers that have one. Rays:
//! - azimuths: `azimuth_rays` directions evenly spread over the horizontal field of view
//!   `fov` centred on the rover heading (`fov = 2 pi`: a full ring);
//! - elevations: *ground rings* pointing down so that on flat ground they land at ranges
//!   `min_range, min_range + ring_spacing, ...` up to `max_range` (elevation
//!   `-atan(mount_height / d)`), plus `upward_beams` beams from 0 up to `max_up_angle`
//!   (evenly spread) that see tall obstacles.
//!
//! # Ray casting
//! On a grid field ([`HeightField::grid`]: the simulator's [`crate::Terrain`]) each ray's
//! first crossing with the bilinear surface is exact: a walk over the grid cells under
//! the ray, a quadratic per cell ([`crate::grid_ray`]; a level scan walks once per
//! azimuth for all its beams). On any other field each ray is marched from the sensor at
//! steps of `march_step` metres and the first sample below the surface is refined by 8
//! bisection steps. A ray that reaches `max_range`, or leaves the world (the height
//! field returns `None`), returns nothing; a hit closer than `min_range` is discarded
//! (blind zone). Cells that no ray reaches stay unknown in
//! the map: behind a wall or a ridge, and inside a pit seen from afar (its near part is
//! shadowed by its rim) - never filled in as flat.
//!
//! # Noise model
//! The range along the ray is perturbed by Gaussian noise of standard deviation
//! `sigma(r) = sigma0 + sigma2 r^2` (defaults 5 mm and 2 mm/m^2: 7 mm at 1 m, 55 mm at
//! 5 m), from a caller-supplied seeded generator. The height measurement given to the
//! map gets variance `sigma_z^2 = sigma(r)^2 (sin^2(e) + cos^2(e) tan^2(noise_slope))`,
//! `e` the ray elevation: the range error has a vertical part `|sin e| sigma(r)` and a
//! horizontal part `|cos e| sigma(r)`, which on ground sloped up to `noise_slope`
//! (default 25 deg, the wheeled rover's tip-over limit: steeper ground is unsafe anyway)
//! moves the measured height by at most `tan(noise_slope)` times as much. On flat ground
//! this over-states the actual height error, which is `|sin e| sigma(r)`.

use rand::Rng;
use rand_distr::StandardNormal;
use thiserror::Error;

use super::HeightField;
use crate::grid_ray::{FanBeam, cross_fan};
use risk::elevation_map::{ElevationMap, HeightMeasurement};
use vehicle::frame::Pose2;

/// Errors of the range sensor.
#[derive(Debug, Error, PartialEq)]
pub enum RangeError {
    #[error("range sensor setting `{field}` is invalid: {reason}")]
    InvalidConfig {
        field: &'static str,
        reason: &'static str,
    },
    #[error("the rover at ({x}, {y}) is outside the world (no ground height)")]
    OutsideWorld { x: f64, y: f64 },
    #[error("sensor origin or heading is not finite")]
    NonFinitePose,
}

/// Bisection steps that refine a ray's first ground crossing.
const REFINE_STEPS: usize = 8;

/// A ray's first ground crossing being refined: beam index within its azimuth, world
/// direction, the bracket `[lo, hi]` along the ray, and whether it still counts (the
/// ray is below ground at `hi` and every sample so far was on the terrain).
#[derive(Debug, Clone, Copy)]
struct Bracket {
    beam: usize,
    dir: [f64; 3],
    lo: f64,
    hi: f64,
    live: bool,
}

/// Range-sensor settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeSensorConfig {
    /// Sensor height above the ground under the rover, metres. Default 0.8.
    pub mount_height: f64,
    /// Blind zone: hits closer than this are discarded, metres. Default 0.3.
    pub min_range: f64,
    /// Largest range, metres. Default 5.5.
    pub max_range: f64,
    /// Horizontal field of view, radians, centred on the heading. Default `2 pi`.
    pub fov: f64,
    /// Number of azimuths over the field of view. Default 360.
    pub azimuth_rays: usize,
    /// Flat-ground spacing of the downward rings, metres. Default 0.15.
    pub ring_spacing: f64,
    /// Number of beams from horizontal upwards. Default 3.
    pub upward_beams: usize,
    /// Highest upward beam elevation, radians. Default 10 deg.
    pub max_up_angle: f64,
    /// Ray-marching step, metres (keep at or below half a map cell). Default 0.05.
    pub march_step: f64,
    /// Constant part of the range noise standard deviation, metres. Default 0.005.
    pub sigma0: f64,
    /// Quadratic part of the range noise standard deviation, 1/metre. Default 0.002.
    pub sigma2: f64,
    /// Steepest ground slope assumed when turning horizontal range error into height
    /// variance, radians. Default 25 deg.
    pub noise_slope: f64,
    /// The actual range noise over the `sigma(r)` each return reports (and the map fuses
    /// with). Default 1: the sensor is what it says. Above 1: a model mismatch.
    #[serde(default = "unit_scale")]
    pub noise_scale: f64,
    /// Added to every measured range, metres. Default 0. Not 0: a biased sensor, which
    /// the map does not know about.
    #[serde(default)]
    pub range_bias_m: f64,
}

fn unit_scale() -> f64 {
    1.0
}

impl Default for RangeSensorConfig {
    fn default() -> Self {
        Self {
            mount_height: 0.8,
            min_range: 0.3,
            max_range: 5.5,
            fov: std::f64::consts::TAU,
            azimuth_rays: 360,
            ring_spacing: 0.15,
            upward_beams: 3,
            max_up_angle: 10f64.to_radians(),
            march_step: 0.05,
            sigma0: 0.005,
            sigma2: 0.002,
            noise_slope: 25f64.to_radians(),
            noise_scale: 1.0,
            range_bias_m: 0.0,
        }
    }
}

impl RangeSensorConfig {
    /// Checks every field; names the first bad one.
    pub fn validate(&self) -> Result<(), RangeError> {
        let bad = |field, reason| Err(RangeError::InvalidConfig { field, reason });
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.mount_height) {
            return bad("mount_height", "must be finite and > 0");
        }
        if !(self.min_range.is_finite() && self.min_range >= 0.0) {
            return bad("min_range", "must be finite and >= 0");
        }
        if !(pos(self.max_range) && self.max_range > self.min_range) {
            return bad("max_range", "must be finite and > min_range");
        }
        if !(pos(self.fov) && self.fov <= std::f64::consts::TAU) {
            return bad("fov", "must be in (0, 2 pi]");
        }
        if self.azimuth_rays == 0 || self.azimuth_rays > 100_000 {
            return bad("azimuth_rays", "must be in 1..=100000");
        }
        if !pos(self.ring_spacing) {
            return bad("ring_spacing", "must be finite and > 0");
        }
        if self.upward_beams > 1000 {
            return bad("upward_beams", "must be at most 1000");
        }
        if !(self.max_up_angle.is_finite()
            && self.max_up_angle >= 0.0
            && self.max_up_angle < std::f64::consts::FRAC_PI_2)
        {
            return bad("max_up_angle", "must be in [0, pi/2)");
        }
        if !(pos(self.march_step) && self.march_step <= self.max_range) {
            return bad("march_step", "must be finite, > 0 and <= max_range");
        }
        if !(self.sigma0.is_finite() && self.sigma0 >= 0.0) {
            return bad("sigma0", "must be finite and >= 0");
        }
        if !(self.sigma2.is_finite() && self.sigma2 >= 0.0) {
            return bad("sigma2", "must be finite and >= 0");
        }
        if !(self.noise_slope.is_finite()
            && self.noise_slope >= 0.0
            && self.noise_slope < std::f64::consts::FRAC_PI_2)
        {
            return bad("noise_slope", "must be in [0, pi/2)");
        }
        if !(self.noise_scale.is_finite() && (0.0..=100.0).contains(&self.noise_scale)) {
            return bad("noise_scale", "must be in [0, 100]");
        }
        if !(self.range_bias_m.is_finite() && self.range_bias_m.abs() <= self.max_range) {
            return bad(
                "range_bias_m",
                "must be finite and at most max_range in size",
            );
        }
        if (self.max_range - self.min_range) / self.ring_spacing > 100_000.0 {
            return bad("ring_spacing", "gives more than 100000 rings");
        }
        Ok(())
    }
}

/// One return: the measured point (world frame), its measured range, the range noise
/// standard deviation `sigma(r)` it was drawn with, and the height standard deviation
/// `sigma_z` given to the map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangePoint {
    pub point: [f64; 3],
    pub range: f64,
    pub sigma: f64,
    pub sigma_z: f64,
}

/// One scan: the sensor origin (world frame) and the returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub origin: [f64; 3],
    pub yaw: f64,
    pub points: Vec<RangePoint>,
}

impl Scan {
    /// The returns as height measurements for [`ElevationMap::fuse`]: variance `sigma_z^2`.
    pub fn measurements(&self) -> impl Iterator<Item = HeightMeasurement> + '_ {
        self.points.iter().map(|p| HeightMeasurement {
            x: p.point[0],
            y: p.point[1],
            z: p.point[2],
            variance: p.sigma_z * p.sigma_z,
        })
    }

    /// Fuses the scan into `map`; returns how many returns fell inside the map.
    pub fn fuse_into(&self, map: &mut ElevationMap) -> usize {
        self.measurements().filter(|m| map.fuse(m)).count()
    }
}

/// The range sensor: its settings and ray directions (sensor frame: x forward, y left,
/// z up).
#[derive(Debug, Clone)]
pub struct RangeSensor {
    cfg: RangeSensorConfig,
    /// Unit directions in the sensor frame.
    rays: Vec<[f64; 3]>,
    /// The level fan of one azimuth on a grid (the same for every azimuth): each beam's
    /// rise per horizontal metre and reach, in beam order.
    fan: Vec<FanBeam>,
    /// Cosine of each beam's elevation, in beam order.
    fan_cos: Vec<f64>,
}

impl RangeSensor {
    /// A sensor with validated settings.
    pub fn new(cfg: RangeSensorConfig) -> Result<Self, RangeError> {
        cfg.validate()?;
        let mut elevations = Vec::new();
        let mut d = cfg.min_range.max(cfg.ring_spacing);
        while d <= cfg.max_range {
            elevations.push(-(cfg.mount_height / d).atan());
            d += cfg.ring_spacing;
        }
        for k in 0..cfg.upward_beams {
            let t = if cfg.upward_beams > 1 {
                k as f64 / (cfg.upward_beams - 1) as f64
            } else {
                0.0
            };
            elevations.push(t * cfg.max_up_angle);
        }
        let full = (cfg.fov - std::f64::consts::TAU).abs() < 1e-9;
        let na = cfg.azimuth_rays;
        let mut rays = Vec::with_capacity(na * elevations.len());
        for a in 0..na {
            let az = if full {
                a as f64 / na as f64 * std::f64::consts::TAU
            } else if na > 1 {
                -0.5 * cfg.fov + cfg.fov * a as f64 / (na - 1) as f64
            } else {
                0.0
            };
            let (sa, ca) = az.sin_cos();
            for &el in &elevations {
                let (se, ce) = f64::sin_cos(el);
                rays.push([ce * ca, ce * sa, se]);
            }
        }
        let fan = elevations
            .iter()
            .map(|&el: &f64| FanBeam {
                tan: el.tan(),
                d_limit: cfg.max_range * el.cos(),
            })
            .collect();
        let fan_cos = elevations.iter().map(|el| el.cos()).collect();
        Ok(Self {
            cfg,
            rays,
            fan,
            fan_cos,
        })
    }

    /// Settings.
    pub fn config(&self) -> &RangeSensorConfig {
        &self.cfg
    }

    /// Number of rays per scan.
    pub fn ray_count(&self) -> usize {
        self.rays.len()
    }

    /// The measured range of a true `range` with noise standard deviation `sigma` and a
    /// standard normal draw `noise` (with [`RangeSensorConfig::noise_scale`] and
    /// [`RangeSensorConfig::range_bias_m`]; at their defaults `range + sigma * noise`
    /// exactly), never negative.
    fn measured(&self, range: f64, sigma: f64, noise: f64) -> f64 {
        (range + self.cfg.range_bias_m + self.cfg.noise_scale * sigma * noise).max(0.0)
    }

    /// Range noise standard deviation `sigma(r) = sigma0 + sigma2 r^2`.
    pub fn sigma(&self, r: f64) -> f64 {
        self.cfg.sigma0 + self.cfg.sigma2 * r * r
    }

    /// Scans from the rover pose: the sensor is `mount_height` above the ground under the
    /// rover, level, facing the rover heading.
    pub fn scan<H, R>(&self, field: &H, pose: Pose2, rng: &mut R) -> Result<Scan, RangeError>
    where
        H: HeightField + ?Sized,
        R: Rng + ?Sized,
    {
        if !(pose.x.is_finite() && pose.y.is_finite() && pose.yaw.is_finite()) {
            return Err(RangeError::NonFinitePose);
        }
        let ground = field
            .height(pose.x, pose.y)
            .filter(|h| h.is_finite())
            .ok_or(RangeError::OutsideWorld {
                x: pose.x,
                y: pose.y,
            })?;
        self.scan_from(
            field,
            [pose.x, pose.y, ground + self.cfg.mount_height],
            pose.yaw,
            rng,
        )
    }

    /// Scans from an explicit world origin and heading (level sensor).
    pub fn scan_from<H, R>(
        &self,
        field: &H,
        origin: [f64; 3],
        yaw: f64,
        rng: &mut R,
    ) -> Result<Scan, RangeError>
    where
        H: HeightField + ?Sized,
        R: Rng + ?Sized,
    {
        self.scan_level(field, origin, yaw, rng)
    }

    /// Level scan, marched once per azimuth for all its beams ("horizon" march): along
    /// an azimuth, a beam of elevation `e` first meets the ground at the first horizontal
    /// distance `d` where `tan e <= (h(d) - z0) / d`. The beams still in flight at `d` are
    /// exactly those with `tan e` above the running maximum of that ratio, so with the
    /// beams sorted by elevation one pass over `d` (steps of `march_step`) finds every
    /// first crossing; each is then refined by bisection along its own ray, as
    /// [`RangeSensor::scan_attitude`] does. Cost: O(steps + beams) per azimuth instead of
    /// O(steps x beams). Points come out in the same order, with the same noise draws.
    fn scan_level<H, R>(
        &self,
        field: &H,
        origin: [f64; 3],
        yaw: f64,
        rng: &mut R,
    ) -> Result<Scan, RangeError>
    where
        H: HeightField + ?Sized,
        R: Rng + ?Sized,
    {
        if !(origin.iter().all(|v| v.is_finite()) && yaw.is_finite()) {
            return Err(RangeError::NonFinitePose);
        }
        let (sy, cy) = yaw.sin_cos();
        let t2 = self.cfg.noise_slope.tan().powi(2);
        let mut points = Vec::with_capacity(self.rays.len());
        let inside = field
            .height(origin[0], origin[1])
            .is_none_or(|h| origin[2] <= h);
        if inside {
            return Ok(Scan {
                origin,
                yaw,
                points,
            });
        }
        let beams = self.beams_per_azimuth();
        let step = self.cfg.march_step;
        let max = self.cfg.max_range;
        let grid = field.grid();
        let mut hits: Vec<Option<f64>> = vec![None; beams];
        let mut brackets: Vec<Bracket> = Vec::with_capacity(beams);
        for chunk in self.rays.chunks(beams) {
            // World direction of each beam of this azimuth.
            let dir = |r: &[f64; 3]| [cy * r[0] - sy * r[1], sy * r[0] + cy * r[1], r[2]];
            let h0 = dir(&chunk[0]);
            let horiz = (h0[0] * h0[0] + h0[1] * h0[1]).sqrt();
            let (ux, uy) = if horiz > 0.0 {
                (h0[0] / horiz, h0[1] / horiz)
            } else {
                (1.0, 0.0)
            };
            if let Some(grid) = &grid {
                // Exact crossings, all beams of the azimuth in one walk.
                cross_fan(grid, origin, [ux, uy], max, &self.fan, &mut hits);
                for (h, ce) in hits.iter_mut().zip(&self.fan_cos) {
                    *h = h.map(|d| d / ce).filter(|&r| r >= self.cfg.min_range);
                }
                self.push_returns(chunk, &hits, origin, &dir, t2, rng, &mut points);
                continue;
            }
            hits.iter_mut().for_each(|h| *h = None);
            brackets.clear();
            let mut next = 0usize; // first beam not yet hit
            let mut d_prev = 0.0;
            let mut d = step;
            let d_max = max; // no beam reaches further horizontally than max_range
            while next < beams && d_prev < d_max {
                let dn = d.min(d_max);
                let Some(h) = field.height(origin[0] + dn * ux, origin[1] + dn * uy) else {
                    break;
                };
                let g = (h - origin[2]) / dn;
                while next < beams {
                    let r = &chunk[next];
                    let ce = (r[0] * r[0] + r[1] * r[1]).sqrt();
                    let tan_e = r[2] / ce;
                    if tan_e > g {
                        break;
                    }
                    // Beam `next` crosses the ground between d_prev and dn (horizontal).
                    let wd = dir(r);
                    let (s_lo, s_hi) = (d_prev / ce, dn / ce);
                    if s_lo < max {
                        brackets.push(Bracket {
                            beam: next,
                            dir: wd,
                            lo: s_lo,
                            hi: s_hi.min(max),
                            live: true,
                        });
                    }
                    next += 1;
                }
                d_prev = dn;
                d += step;
            }
            self.refine_all(field, origin, &mut brackets, &mut hits);
            self.push_returns(chunk, &hits, origin, &dir, t2, rng, &mut points);
        }
        Ok(Scan {
            origin,
            yaw,
            points,
        })
    }

    /// The returns of one azimuth's beams (`hits`: true ranges), with their noise, in
    /// beam order.
    #[allow(clippy::too_many_arguments)]
    fn push_returns<R: Rng + ?Sized>(
        &self,
        chunk: &[[f64; 3]],
        hits: &[Option<f64>],
        origin: [f64; 3],
        dir: &impl Fn(&[f64; 3]) -> [f64; 3],
        t2: f64,
        rng: &mut R,
        points: &mut Vec<RangePoint>,
    ) {
        for (r, hit) in chunk.iter().zip(hits) {
            let Some(range) = *hit else { continue };
            points.push(self.point(origin, dir(r), range, t2, rng));
        }
    }

    /// One return along the world direction `d` at the true `range`: the noise draw,
    /// the measured point and its standard deviations.
    fn point<R: Rng + ?Sized>(
        &self,
        origin: [f64; 3],
        d: [f64; 3],
        range: f64,
        t2: f64,
        rng: &mut R,
    ) -> RangePoint {
        let sigma = self.sigma(range);
        let s2 = d[2] * d[2];
        let sigma_z = sigma * (s2 + (1.0 - s2) * t2).sqrt();
        let rm = self.measured(range, sigma, rng.sample(StandardNormal));
        RangePoint {
            point: [
                origin[0] + rm * d[0],
                origin[1] + rm * d[1],
                origin[2] + rm * d[2],
            ],
            range: rm,
            sigma,
            sigma_z,
        }
    }

    /// Beams (elevations) per azimuth.
    fn beams_per_azimuth(&self) -> usize {
        self.rays.len() / self.cfg.azimuth_rays.max(1)
    }

    /// [`RangeSensor::refine`] of every bracket of one azimuth, the brackets
    /// interleaved step by step: the same operations on each bracket in the same order
    /// (so the same ranges, bit for bit), but independent of each other within a step,
    /// so the processor overlaps them instead of waiting on one bisection's chain of
    /// dependent lookups and unpredictable branches.
    fn refine_all<H: HeightField + ?Sized>(
        &self,
        field: &H,
        o: [f64; 3],
        brackets: &mut [Bracket],
        hits: &mut [Option<f64>],
    ) {
        let below = |d: [f64; 3], s: f64| -> Option<bool> {
            let h = field.height(o[0] + s * d[0], o[1] + s * d[1])?;
            Some(o[2] + s * d[2] <= h)
        };
        for b in brackets.iter_mut() {
            b.live = below(b.dir, b.hi) == Some(true);
        }
        for _ in 0..REFINE_STEPS {
            for b in brackets.iter_mut() {
                let mid = 0.5 * (b.lo + b.hi);
                match below(b.dir, mid) {
                    Some(under) => {
                        b.hi = if under { mid } else { b.hi };
                        b.lo = if under { b.lo } else { mid };
                    }
                    None => b.live = false,
                }
            }
        }
        for b in brackets.iter() {
            let r = 0.5 * (b.lo + b.hi);
            hits[b.beam] = (b.live && r >= self.cfg.min_range).then_some(r);
        }
    }

    /// Bisection of the first ground crossing of the ray `o + s d` in `[lo, hi]`, where
    /// `hi` is below the ground (or at the range limit); `None` when it is not below
    /// ground at `hi`, off the terrain, or closer than `min_range`.
    fn refine<H: HeightField + ?Sized>(
        &self,
        field: &H,
        o: [f64; 3],
        d: [f64; 3],
        lo: f64,
        hi: f64,
    ) -> Option<f64> {
        let below = |s: f64| -> Option<bool> {
            let h = field.height(o[0] + s * d[0], o[1] + s * d[1])?;
            Some(o[2] + s * d[2] <= h)
        };
        if !below(hi)? {
            return None;
        }
        let (mut lo, mut hi) = (lo, hi);
        for _ in 0..REFINE_STEPS {
            let mid = 0.5 * (lo + hi);
            if below(mid)? {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let r = 0.5 * (lo + hi);
        (r >= self.cfg.min_range).then_some(r)
    }

    /// Scans from a world origin with the body attitude `[yaw, pitch, roll]` (radians;
    /// pitch positive nose up, roll positive left side up, as the world's `BodyState`).
    /// Sensor-frame rays are rotated by `Rz(yaw) Ry(-pitch) Rx(roll)`.
    pub fn scan_attitude<H, R>(
        &self,
        field: &H,
        origin: [f64; 3],
        attitude: [f64; 3],
        rng: &mut R,
    ) -> Result<Scan, RangeError>
    where
        H: HeightField + ?Sized,
        R: Rng + ?Sized,
    {
        if !(origin.iter().all(|v| v.is_finite()) && attitude.iter().all(|v| v.is_finite())) {
            return Err(RangeError::NonFinitePose);
        }
        let [yaw, pitch, roll] = attitude;
        let (sy, cy) = yaw.sin_cos();
        let (sp, cp) = (-pitch).sin_cos();
        let (sr, cr) = roll.sin_cos();
        let t2 = self.cfg.noise_slope.tan().powi(2);
        let mut points = Vec::with_capacity(self.rays.len());
        let grid = field.grid();
        let above = field
            .height(origin[0], origin[1])
            .is_some_and(|h| origin[2] > h);
        for r in &self.rays {
            // Rx(roll), then Ry(-pitch), then Rz(yaw).
            let a = [r[0], cr * r[1] - sr * r[2], sr * r[1] + cr * r[2]];
            let b = [cp * a[0] + sp * a[2], a[1], -sp * a[0] + cp * a[2]];
            let d = [cy * b[0] - sy * b[1], sy * b[0] + cy * b[1], b[2]];
            if let Some(range) = self.ray_range(field, grid.as_ref(), above, origin, d) {
                points.push(self.point(origin, d, range, t2, rng));
            }
        }
        Ok(Scan {
            origin,
            yaw,
            points,
        })
    }

    /// True range of the first surface crossing along the unit direction `d` from `o`, if
    /// within range: exact on a grid ([`cross_fan`] with one beam; `above`: the origin is
    /// above the surface), marched otherwise, and for a vertical ray.
    fn ray_range<H: HeightField + ?Sized>(
        &self,
        field: &H,
        grid: Option<&crate::grid_ray::GridView>,
        above: bool,
        o: [f64; 3],
        d: [f64; 3],
    ) -> Option<f64> {
        let horiz = (d[0] * d[0] + d[1] * d[1]).sqrt();
        match grid {
            Some(grid) if horiz > 1e-9 => {
                if !above {
                    return None;
                }
                let beam = [FanBeam {
                    tan: d[2] / horiz,
                    d_limit: self.cfg.max_range * horiz,
                }];
                let mut hit = [None];
                let u = [d[0] / horiz, d[1] / horiz];
                cross_fan(grid, o, u, self.cfg.max_range, &beam, &mut hit);
                hit[0]
                    .map(|dh| dh / horiz)
                    .filter(|&r| r >= self.cfg.min_range)
            }
            _ => self.march(field, o, d),
        }
    }

    /// True range of the first surface crossing along `d` from `o`, if within range.
    fn march<H: HeightField + ?Sized>(&self, field: &H, o: [f64; 3], d: [f64; 3]) -> Option<f64> {
        let below = |s: f64| -> Option<bool> {
            let h = field.height(o[0] + s * d[0], o[1] + s * d[1])?;
            Some(o[2] + s * d[2] <= h)
        };
        let step = self.cfg.march_step;
        let max = self.cfg.max_range;
        if below(0.0)? {
            return None; // sensor inside the ground
        }
        let mut prev = 0.0;
        let mut s = step;
        loop {
            let s_now = s.min(max);
            if below(s_now)? {
                return self.refine(field, o, d, prev, s_now);
            }
            if s_now >= max {
                return None;
            }
            prev = s_now;
            s += step;
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use risk::elevation_map::ElevationMapConfig;

    struct Flat;
    impl HeightField for Flat {
        fn height(&self, _x: f64, _y: f64) -> Option<f64> {
            Some(0.0)
        }
    }

    /// A wall `x in [2.0, 2.2]`, `|y| < 1.5`, 1.5 m tall, on flat ground.
    struct Wall;
    impl HeightField for Wall {
        fn height(&self, x: f64, y: f64) -> Option<f64> {
            Some(if (2.0..=2.2).contains(&x) && y.abs() < 1.5 {
                1.5
            } else {
                0.0
            })
        }
    }

    /// A 1 m deep pit `x in [3, 4]`, `|y| < 1`, on flat ground.
    struct Pit;
    impl HeightField for Pit {
        fn height(&self, x: f64, y: f64) -> Option<f64> {
            Some(if (3.0..=4.0).contains(&x) && y.abs() < 1.0 {
                -1.0
            } else {
                0.0
            })
        }
    }

    fn small_sensor() -> RangeSensor {
        RangeSensor::new(RangeSensorConfig {
            azimuth_rays: 240,
            ring_spacing: 0.1,
            ..Default::default()
        })
        .unwrap()
    }

    fn map_after<H: HeightField>(field: &H, seed: u64) -> ElevationMap {
        let s = small_sensor();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let scan = s.scan(field, Pose2::new(0.0, 0.0, 0.0), &mut rng).unwrap();
        let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
        assert!(scan.fuse_into(&mut map) > 1000);
        map
    }

    #[test]
    fn flat_ground_returns_lie_on_the_ground_within_range() {
        let s = small_sensor();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let scan = s.scan(&Flat, Pose2::new(1.0, 2.0, 0.3), &mut rng).unwrap();
        assert!(!scan.points.is_empty());
        for p in &scan.points {
            assert!(p.point[2].abs() < 5.0 * p.sigma + 1e-3, "{p:?}");
            assert!(p.range <= 5.5 + 5.0 * p.sigma && p.range >= 0.3 - 5.0 * p.sigma);
        }
    }

    #[test]
    fn noise_grows_with_range() {
        let s = small_sensor();
        assert!((s.sigma(1.0) - 0.007).abs() < 1e-12);
        assert!((s.sigma(5.0) - 0.055).abs() < 1e-12);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let scan = s.scan(&Flat, Pose2::default(), &mut rng).unwrap();
        // Range residual: measured range minus the true range to flat ground along the
        // measured direction (h / -d_z).
        let (mut near, mut far) = (Vec::new(), Vec::new());
        for p in &scan.points {
            let d = [
                p.point[0] - scan.origin[0],
                p.point[1] - scan.origin[1],
                p.point[2] - scan.origin[2],
            ];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            let truth = 0.8 / (-d[2] / len);
            let res = len - truth;
            if truth < 1.5 {
                near.push(res);
            } else if truth > 4.0 {
                far.push(res);
            }
        }
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!(near.len() > 500 && far.len() > 500);
        let (rn, rf) = (rms(&near), rms(&far));
        assert!(rf > 3.0 * rn, "near {rn} far {rf}");
        assert!(rf > 0.03 && rf < 0.07, "far {rf}");
    }

    #[test]
    fn seeded_scans_are_deterministic() {
        let s = small_sensor();
        let a = s
            .scan(&Wall, Pose2::default(), &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        let b = s
            .scan(&Wall, Pose2::default(), &mut ChaCha8Rng::seed_from_u64(9))
            .unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn occlusion_leaves_cells_behind_a_wall_unknown() {
        let map = map_after(&Wall, 3);
        // In front of the wall: known and flat.
        let front = map.at(1.5, 0.05).unwrap();
        assert!(front.mean.abs() < 0.05);
        // The wall face is seen and high.
        let face = map.at(2.05, 0.05).unwrap();
        assert!(face.mean > 0.5, "{face:?}");
        // Behind the wall (shadow region): every cell unknown, never flat.
        for ix in 0..100 {
            for iy in 0..100 {
                let c = map.cell_center(ix, iy);
                if c[0] > 2.5 && c[0] < 4.5 && c[1].abs() < 0.5 {
                    assert!(!map.is_known(ix, iy), "cell at {c:?} known");
                }
            }
        }
        // Beside the wall, the ground is mostly seen.
        let (mut beside, mut seen) = (0, 0);
        for ix in 0..100 {
            for iy in 0..100 {
                let c = map.cell_center(ix, iy);
                if (2.5..3.5).contains(&c[0]) && (2.0..3.0).contains(&c[1]) {
                    beside += 1;
                    seen += usize::from(map.is_known(ix, iy));
                }
            }
        }
        assert!(seen * 2 > beside, "{seen} of {beside} seen beside the wall");
    }

    #[test]
    fn a_pit_seen_from_afar_is_mostly_unknown() {
        let map = map_after(&Pit, 4);
        let (mut inside, mut known, mut flat) = (0, 0, 0);
        for ix in 0..100 {
            for iy in 0..100 {
                let c = map.cell_center(ix, iy);
                // Interior, one cell away from the rims (noise along grazing rays moves
                // rim and far-wall returns by a few centimetres).
                if (3.1..=3.9).contains(&c[0]) && c[1].abs() < 0.9 {
                    inside += 1;
                    if let Some(b) = map.cell(ix, iy) {
                        known += 1;
                        if b.mean.abs() < 0.1 {
                            flat += 1;
                        }
                    }
                }
            }
        }
        assert!(inside > 50);
        assert!(
            (known as f64) < 0.5 * inside as f64,
            "{known} of {inside} known"
        );
        assert_eq!(flat, 0, "pit cells reported near ground level");
    }

    #[test]
    fn fusion_over_scans_reduces_variance() {
        let s = small_sensor();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut map = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
        let total_var = |m: &ElevationMap| {
            let mut sum = 0.0;
            let mut cnt = 0;
            for ix in 60..80 {
                for iy in 45..55 {
                    if let Some(b) = m.cell(ix, iy) {
                        sum += b.variance as f64;
                        cnt += 1;
                    }
                }
            }
            (sum / cnt as f64, cnt)
        };
        s.scan(&Flat, Pose2::default(), &mut rng)
            .unwrap()
            .fuse_into(&mut map);
        let (v1, c1) = total_var(&map);
        for _ in 0..3 {
            s.scan(&Flat, Pose2::default(), &mut rng)
                .unwrap()
                .fuse_into(&mut map);
        }
        let (v4, c4) = total_var(&map);
        assert!(c4 >= c1 && c1 > 50);
        assert!(v4 < 0.4 * v1, "{v1} -> {v4}");
    }

    #[test]
    fn interleaved_refinement_is_the_plain_bisection_bit_for_bit() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/mars-sim.toml");
        let world = crate::sim::World::load(std::path::Path::new(path)).unwrap();
        let s = RangeSensor::new(RangeSensorConfig::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut found, mut missed) = (0, 0);
        for _ in 0..200 {
            let (x, y) = (rng.random_range(1.0..39.0), rng.random_range(1.0..29.0));
            let o = [x, y, world.terrain.height(x, y).unwrap() + 0.8];
            // A fan of brackets, some crossing the ground and some not.
            let mut brackets: Vec<Bracket> = (0..40)
                .map(|beam| {
                    let az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    let el: f64 = rng.random_range(-1.2..0.1);
                    let dir = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
                    let lo = rng.random_range(0.0..5.0);
                    Bracket {
                        beam,
                        dir,
                        lo,
                        hi: lo + rng.random_range(0.01..0.5),
                        live: true,
                    }
                })
                .collect();
            let want: Vec<Option<f64>> = brackets
                .iter()
                .map(|b| s.refine(&world.terrain, o, b.dir, b.lo, b.hi))
                .collect();
            let mut got = vec![Some(-1.0); brackets.len()];
            s.refine_all(&world.terrain, o, &mut brackets, &mut got);
            for (w, g) in want.iter().zip(&got) {
                assert_eq!(w.map(f64::to_bits), g.map(f64::to_bits));
                if w.is_some() {
                    found += 1;
                } else {
                    missed += 1;
                }
            }
        }
        assert!(found > 500 && missed > 500, "{found} hits, {missed} misses");
    }

    /// The terrain seen only through `height`: the sensor marches and bisects.
    struct HeightOnly<'a>(&'a crate::Terrain);
    impl HeightField for HeightOnly<'_> {
        fn height(&self, x: f64, y: f64) -> Option<f64> {
            self.0.height_at(x, y)
        }
    }

    /// Exact crossings against the march and bisection, ray by ray, over full scans at
    /// three poses on mars-sim (ditch, crater, rocks): the same ranges within the
    /// bisection's resolution (0.05 m / 2^8, 0.2 mm) except where the 5 cm march stepped
    /// over a crossing, which exact crossing does not.
    #[test]
    fn exact_crossings_are_the_bisection_within_its_resolution() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/mars-sim.toml");
        let world = crate::sim::World::load(std::path::Path::new(path)).unwrap();
        let s = RangeSensor::new(RangeSensorConfig::default()).unwrap();
        let grid = world.terrain.grid().unwrap();
        let marched = HeightOnly(&world.terrain);
        let (mut same, mut close, mut differ, mut both_none) = (0, 0, 0, 0);
        for (x, y, yaw) in [(17.5, 5.0, 0.0), (10.0, 15.0, 1.0), (30.0, 20.0, -2.0)] {
            let o = [x, y, world.terrain.height_at(x, y).unwrap() + 0.8];
            let (sy, cy) = f64::sin_cos(yaw);
            for r in &s.rays {
                let d = [cy * r[0] - sy * r[1], sy * r[0] + cy * r[1], r[2]];
                let exact = s.ray_range(&world.terrain, Some(&grid), true, o, d);
                let bisected = s.march(&marched, o, d);
                match (exact, bisected) {
                    (Some(a), Some(b)) if (a - b).abs() < 2.5e-4 => same += 1,
                    (Some(a), Some(b)) if (a - b).abs() < 1e-2 => close += 1,
                    (None, None) => both_none += 1,
                    _ => differ += 1,
                }
            }
        }
        let all = (same + close + differ + both_none) as f64;
        assert!(
            same as f64 > 0.99 * (all - both_none as f64),
            "{same} {close} {differ}"
        );
        assert!(
            (differ as f64) < 0.002 * all,
            "{same} {close} {differ} of {all}"
        );
        assert!(
            both_none > 100,
            "the scans see past some edges: {both_none}"
        );
    }

    #[test]
    fn level_fast_path_matches_the_general_march_on_rough_terrain() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/mars-sim.toml");
        let world = crate::sim::World::load(std::path::Path::new(path)).unwrap();
        let s = RangeSensor::new(RangeSensorConfig::default()).unwrap();
        for (x, y, yaw) in [(17.5, 5.0, 0.0), (10.0, 15.0, 1.0), (30.0, 20.0, -2.0)] {
            let ground = world.terrain.height(x, y).unwrap();
            let o = [x, y, ground + 0.8];
            let fast = s
                .scan_from(&world.terrain, o, yaw, &mut ChaCha8Rng::seed_from_u64(1))
                .unwrap();
            let slow = s
                .scan_attitude(
                    &world.terrain,
                    o,
                    [yaw, 0.0, 0.0],
                    &mut ChaCha8Rng::seed_from_u64(1),
                )
                .unwrap();
            let (nf, ns) = (fast.points.len() as f64, slow.points.len() as f64);
            assert!((nf - ns).abs() <= 0.01 * ns, "{nf} vs {ns} returns");
        }
    }

    #[test]
    fn attitude_tilts_the_rays() {
        let s = small_sensor();
        let o = [0.0, 0.0, 0.8];
        let level = s
            .scan_attitude(&Flat, o, [0.0; 3], &mut ChaCha8Rng::seed_from_u64(8))
            .unwrap();
        let same = s
            .scan_from(&Flat, o, 0.0, &mut ChaCha8Rng::seed_from_u64(8))
            .unwrap();
        // The level fast path (one horizon march per azimuth) finds the same returns as
        // the general per-ray march, to within the bisection's resolution.
        assert_eq!(level.points.len(), same.points.len());
        for (a, b) in level.points.iter().zip(&same.points) {
            let d = (0..3)
                .map(|i| (a.point[i] - b.point[i]).abs())
                .fold(0.0, f64::max);
            assert!(d < 2e-3, "{a:?} vs {b:?}");
        }
        // Nose up by 10 deg: fewer ground returns ahead (x > 0) than behind.
        let up = s
            .scan_attitude(
                &Flat,
                o,
                [0.0, 10f64.to_radians(), 0.0],
                &mut ChaCha8Rng::seed_from_u64(8),
            )
            .unwrap();
        let ahead = up.points.iter().filter(|p| p.point[0] > 0.5).count();
        let behind = up.points.iter().filter(|p| p.point[0] < -0.5).count();
        assert!(ahead * 10 < behind * 9, "ahead {ahead} behind {behind}");
        // Left side up by 10 deg: fewer returns on the left (y > 0).
        let rl = s
            .scan_attitude(
                &Flat,
                o,
                [0.0, 0.0, 10f64.to_radians()],
                &mut ChaCha8Rng::seed_from_u64(8),
            )
            .unwrap();
        let left = rl.points.iter().filter(|p| p.point[1] > 0.5).count();
        let right = rl.points.iter().filter(|p| p.point[1] < -0.5).count();
        assert!(left * 10 < right * 9, "left {left} right {right}");
    }

    #[test]
    fn bad_settings_and_poses_are_errors() {
        let e = RangeSensor::new(RangeSensorConfig {
            max_range: 0.1,
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("max_range"), "{e}");
        struct Nowhere;
        impl HeightField for Nowhere {
            fn height(&self, _: f64, _: f64) -> Option<f64> {
                None
            }
        }
        let s = small_sensor();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(matches!(
            s.scan(&Nowhere, Pose2::default(), &mut rng),
            Err(RangeError::OutsideWorld { .. })
        ));
        assert_eq!(
            s.scan(&Flat, Pose2::new(f64::NAN, 0.0, 0.0), &mut rng),
            Err(RangeError::NonFinitePose)
        );
    }
}
