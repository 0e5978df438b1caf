//! Terrain: a regular heightmap grid with a per-cell colour map.
//!
//! Grid layout: `nx * ny` samples, row-major (`index = iy * nx + ix`), sample `(ix, iy)`
//! at world point `(ix * resolution, iy * resolution)`. The grid's origin is the world
//! origin and it covers `[0, (nx-1) res] x [0, (ny-1) res]`; heights are metres (f32),
//! colours sRGB. Between samples the height is bilinear.
//!
//! Generation ([`Terrain::generate`]): `z = amplitude * fbm(x, y) + tilt . (x, y)`, with
//! `fbm` Perlin fBm from the `noise` crate (first-octave frequency `1 / wavelength`,
//! `octaves`, `persistence`, `lacunarity`, normalised by the crate to about [-1, 1]),
//! plus the sum of every hazard's `height_delta`. The colour map is the regolith colour
//! modulated by albedo noise, blended toward each hazard's tint, and shaded with a fixed
//! sun (see [`SUN_DIR`]), so relief and hazards show in the camera.

use noise::{Fbm, MultiFractal, NoiseFn, Perlin};
use shared::scenario::world::TerrainSpec;

use super::hazards::{Hazard, fold_seed};
use super::{Result, check_finite, check_positive, invalid};
use crate::HeightField;
use crate::camera::ColorSurface;

/// Unit vector toward the sun used to shade the colour map: azimuth 135 deg (north-west),
/// elevation 40 deg.
pub const SUN_DIR: [f64; 3] = [-0.541_675, 0.541_675, 0.642_788];
/// Shading = `SHADE_AMBIENT + (1 - SHADE_AMBIENT) * (n . sun) / sun_z`, clamped to
/// `[SHADE_MIN, SHADE_MAX]`: flat ground has shade 1.
const SHADE_AMBIENT: f64 = 0.35;
const SHADE_MIN: f64 = 0.3;
const SHADE_MAX: f64 = 1.3;
/// Albedo noise: relative amplitude 8 % at 6 m wavelength and 8 % at 0.7 m, plus a
/// per-cell speckle uniform in +-`ALBEDO_SPECKLE` (a hash of the cell index and seed), so
/// the ground has texture at every scale the camera resolves.
const ALBEDO_COARSE: (f64, f64) = (0.08, 6.0);
const ALBEDO_FINE: (f64, f64) = (0.08, 0.7);
const ALBEDO_SPECKLE: f64 = 0.05;
/// Largest grid, cells (16 M samples, 64 MB of heights).
const MAX_CELLS: usize = 16 * 1024 * 1024;

/// A heightmap with a colour map.
#[derive(Debug, Clone)]
pub struct Terrain {
    nx: usize,
    ny: usize,
    resolution: f64,
    heights: Vec<f32>,
    colors: Vec<[u8; 3]>,
}

impl Terrain {
    /// Generates the terrain of `spec` with `hazards` stamped in.
    pub fn generate(spec: &TerrainSpec, hazards: &[Hazard]) -> Result<Self> {
        validate(spec)?;
        let res = spec.resolution_m;
        let nx = (spec.size_m[0] / res).round() as usize + 1;
        let ny = (spec.size_m[1] / res).round() as usize + 1;
        let seed = fold_seed(spec.seed);
        let fbm = Fbm::<Perlin>::new(seed)
            .set_octaves(spec.octaves as usize)
            .set_frequency(1.0 / spec.wavelength_m)
            .set_persistence(spec.persistence)
            .set_lacunarity(spec.lacunarity);
        let mut heights = vec![0.0f32; nx * ny];
        for iy in 0..ny {
            let y = iy as f64 * res;
            for ix in 0..nx {
                let x = ix as f64 * res;
                let z = spec.amplitude_m * fbm.get([x, y]) + spec.tilt[0] * x + spec.tilt[1] * y;
                heights[iy * nx + ix] = z as f32;
            }
        }
        for h in hazards {
            let [x0, y0, x1, y1] = h.influence_bounds();
            let (ix0, ix1) = cell_range(x0, x1, res, nx);
            let (iy0, iy1) = cell_range(y0, y1, res, ny);
            for iy in iy0..iy1 {
                for ix in ix0..ix1 {
                    let dz = h.height_delta(ix as f64 * res, iy as f64 * res);
                    heights[iy * nx + ix] += dz as f32;
                }
            }
        }
        let mut terrain = Self {
            nx,
            ny,
            resolution: res,
            heights,
            colors: vec![spec.regolith_rgb; nx * ny],
        };
        terrain.paint(spec, hazards);
        Ok(terrain)
    }

    /// A flat terrain at height 0 of the given size, coloured `rgb` (tests, benches).
    pub fn flat(size_m: [f64; 2], resolution: f64, rgb: [u8; 3]) -> Result<Self> {
        check_positive("terrain.resolution_m", resolution)?;
        let nx = (size_m[0] / resolution).round() as usize + 1;
        let ny = (size_m[1] / resolution).round() as usize + 1;
        Self::from_parts(nx, ny, resolution, vec![0.0; nx * ny], vec![rgb; nx * ny])
    }

    /// A terrain from raw arrays (row-major, `nx * ny` each).
    pub fn from_parts(
        nx: usize,
        ny: usize,
        resolution: f64,
        heights: Vec<f32>,
        colors: Vec<[u8; 3]>,
    ) -> Result<Self> {
        check_positive("terrain.resolution_m", resolution)?;
        if nx < 2 || ny < 2 || nx.saturating_mul(ny) > MAX_CELLS {
            return Err(invalid(
                "terrain.size_m",
                format!("grid of {nx} x {ny} samples: need at least 2 x 2 and at most {MAX_CELLS}"),
            ));
        }
        if heights.len() != nx * ny || colors.len() != nx * ny {
            return Err(invalid(
                "terrain",
                format!(
                    "{} heights and {} colours for a {nx} x {ny} grid",
                    heights.len(),
                    colors.len()
                ),
            ));
        }
        if heights.iter().any(|h| !h.is_finite()) {
            return Err(invalid("terrain", "non-finite height"));
        }
        Ok(Self {
            nx,
            ny,
            resolution,
            heights,
            colors,
        })
    }

    /// Number of samples along x.
    pub fn nx(&self) -> usize {
        self.nx
    }
    /// Number of samples along y.
    pub fn ny(&self) -> usize {
        self.ny
    }
    /// Sample spacing, metres.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }
    /// Extent `[(nx-1) res, (ny-1) res]`, metres.
    pub fn size_m(&self) -> [f64; 2] {
        [
            (self.nx - 1) as f64 * self.resolution,
            (self.ny - 1) as f64 * self.resolution,
        ]
    }
    /// Heights, row-major, metres.
    pub fn heights(&self) -> &[f32] {
        &self.heights
    }
    /// Colours, row-major, sRGB.
    pub fn colors(&self) -> &[[u8; 3]] {
        &self.colors
    }

    /// Whether `(x, y)` lies on the terrain.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let s = self.size_m();
        x >= 0.0 && y >= 0.0 && x <= s[0] && y <= s[1]
    }

    /// Bilinear height at `(x, y)`, metres; `None` off the terrain.
    #[inline]
    pub fn height_at(&self, x: f64, y: f64) -> Option<f64> {
        if !self.contains(x, y) {
            return None;
        }
        let gx = x / self.resolution;
        let gy = y / self.resolution;
        // gx, gy >= 0 (checked by `contains`): truncation is floor, without the libm
        // call that `f64::floor` is on baseline x86-64.
        let ix = (gx as usize).min(self.nx - 2);
        let iy = (gy as usize).min(self.ny - 2);
        let fx = gx - ix as f64;
        let fy = gy - iy as f64;
        let i = iy * self.nx + ix;
        let h00 = f64::from(self.heights[i]);
        let h10 = f64::from(self.heights[i + 1]);
        let h01 = f64::from(self.heights[i + self.nx]);
        let h11 = f64::from(self.heights[i + self.nx + 1]);
        Some((h00 * (1.0 - fx) + h10 * fx) * (1.0 - fy) + (h01 * (1.0 - fx) + h11 * fx) * fy)
    }

    /// Surface gradient `(dz/dx, dz/dy)` at `(x, y)`: central difference of the bilinear
    /// surface over one cell each way (one-sided at the edge); `None` off the terrain.
    pub fn gradient(&self, x: f64, y: f64) -> Option<[f64; 2]> {
        if !self.contains(x, y) {
            return None;
        }
        let s = self.size_m();
        let h = self.resolution;
        let (xa, xb) = ((x - h).max(0.0), (x + h).min(s[0]));
        let (ya, yb) = ((y - h).max(0.0), (y + h).min(s[1]));
        let gx = (self.height_at(xb, y)? - self.height_at(xa, y)?) / (xb - xa);
        let gy = (self.height_at(x, yb)? - self.height_at(x, ya)?) / (yb - ya);
        Some([gx, gy])
    }

    /// Unit upward surface normal at `(x, y)`.
    pub fn normal(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        let [gx, gy] = self.gradient(x, y)?;
        let n = (gx * gx + gy * gy + 1.0).sqrt();
        Some([-gx / n, -gy / n, 1.0 / n])
    }

    /// Slope angle at `(x, y)`: `atan(|gradient|)`, radians.
    pub fn slope(&self, x: f64, y: f64) -> Option<f64> {
        let [gx, gy] = self.gradient(x, y)?;
        Some((gx * gx + gy * gy).sqrt().atan())
    }

    /// Colour of the cell nearest to `(x, y)`.
    pub fn color_at(&self, x: f64, y: f64) -> Option<[u8; 3]> {
        self.nearest_index(x, y).map(|i| self.colors[i])
    }

    fn nearest_index(&self, x: f64, y: f64) -> Option<usize> {
        if !self.contains(x, y) {
            return None;
        }
        let ix = ((x / self.resolution) + 0.5) as usize;
        let iy = ((y / self.resolution) + 0.5) as usize;
        Some(iy.min(self.ny - 1) * self.nx + ix.min(self.nx - 1))
    }

    /// FNV-1a 64-bit digest of the heights (f32 bits, little endian) and colours: a
    /// determinism golden.
    pub fn digest(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |b: u8| {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        };
        for v in &self.heights {
            for b in v.to_bits().to_le_bytes() {
                eat(b);
            }
        }
        for c in &self.colors {
            for b in c {
                eat(*b);
            }
        }
        h
    }

    /// Colours the grid: albedo noise, hazard tints, sun shading.
    fn paint(&mut self, spec: &TerrainSpec, hazards: &[Hazard]) {
        let coarse = Perlin::new(fold_seed(spec.seed.wrapping_add(0x9e37_79b9)));
        let fine = Perlin::new(fold_seed(spec.seed.wrapping_add(0x7f4a_7c15)));
        let res = self.resolution;
        let base = spec.regolith_rgb.map(f32::from);
        let mut rgb = vec![base; self.nx * self.ny];
        for iy in 0..self.ny {
            for ix in 0..self.nx {
                let (x, y) = (ix as f64 * res, iy as f64 * res);
                let speckle = hash_unit(spec.seed, (iy * self.nx + ix) as u64) * 2.0 - 1.0;
                let a = 1.0
                    + ALBEDO_COARSE.0 * coarse.get([x / ALBEDO_COARSE.1, y / ALBEDO_COARSE.1])
                    + ALBEDO_FINE.0 * fine.get([x / ALBEDO_FINE.1, y / ALBEDO_FINE.1])
                    + ALBEDO_SPECKLE * speckle;
                rgb[iy * self.nx + ix] = base.map(|c| c * a as f32);
            }
        }
        for h in hazards {
            let [x0, y0, x1, y1] = h.influence_bounds();
            let (ix0, ix1) = cell_range(x0, x1, res, self.nx);
            let (iy0, iy1) = cell_range(y0, y1, res, self.ny);
            for iy in iy0..iy1 {
                for ix in ix0..ix1 {
                    if let Some((tint, w)) = h.tint(ix as f64 * res, iy as f64 * res) {
                        let c = &mut rgb[iy * self.nx + ix];
                        for k in 0..3 {
                            c[k] = c[k] * (1.0 - w) + tint[k] * w;
                        }
                    }
                }
            }
        }
        for iy in 0..self.ny {
            for ix in 0..self.nx {
                let i = iy * self.nx + ix;
                let shade = self.shade(ix, iy) as f32;
                self.colors[i] = rgb[i].map(|c| (c * shade).round().clamp(0.0, 255.0) as u8);
            }
        }
    }

    /// Lambert shade of sample `(ix, iy)` from the grid's central differences.
    fn shade(&self, ix: usize, iy: usize) -> f64 {
        let h = |i: usize, j: usize| f64::from(self.heights[j * self.nx + i]);
        let (xa, xb) = (ix.saturating_sub(1), (ix + 1).min(self.nx - 1));
        let (ya, yb) = (iy.saturating_sub(1), (iy + 1).min(self.ny - 1));
        let gx = (h(xb, iy) - h(xa, iy)) / ((xb - xa) as f64 * self.resolution);
        let gy = (h(ix, yb) - h(ix, ya)) / ((yb - ya) as f64 * self.resolution);
        let n = (gx * gx + gy * gy + 1.0).sqrt();
        let ndots = (-gx * SUN_DIR[0] - gy * SUN_DIR[1] + SUN_DIR[2]) / n;
        (SHADE_AMBIENT + (1.0 - SHADE_AMBIENT) * ndots.max(0.0) / SUN_DIR[2])
            .clamp(SHADE_MIN, SHADE_MAX)
    }
}

impl HeightField for Terrain {
    #[inline]
    fn height(&self, x: f64, y: f64) -> Option<f64> {
        self.height_at(x, y)
    }

    fn grid(&self) -> Option<crate::grid_ray::GridView<'_>> {
        Some(crate::grid_ray::GridView {
            nx: self.nx,
            ny: self.ny,
            resolution: self.resolution,
            heights: &self.heights,
        })
    }
}

/// Rendering surface: nearest sample; beyond the terrain's edge the edge samples extend
/// outward (so the camera sees a continuous plain, not sky, past the world's border).
/// Only the camera uses this; the range sensor sees [`HeightField`], which ends at the edge.
impl ColorSurface for Terrain {
    #[inline]
    fn sample(&self, x: f32, y: f32) -> Option<(f32, [u8; 3])> {
        let inv = 1.0 / self.resolution as f32;
        let gx = x * inv + 0.5;
        let gy = y * inv + 0.5;
        if !(gx.is_finite() && gy.is_finite()) {
            return None;
        }
        // `as usize` saturates negative values to 0.
        let ix = (gx as usize).min(self.nx - 1);
        let iy = (gy as usize).min(self.ny - 1);
        let i = iy * self.nx + ix;
        Some((self.heights[i], self.colors[i]))
    }
}

/// A uniform number in [0, 1) from `(seed, i)` (SplitMix64 finaliser).
fn hash_unit(seed: u64, i: u64) -> f64 {
    let mut z = seed ^ i.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Half-open range of sample indices whose coordinates fall in `[lo, hi]`.
fn cell_range(lo: f64, hi: f64, res: f64, n: usize) -> (usize, usize) {
    let a = (lo / res).ceil().max(0.0) as usize;
    let b = ((hi / res).floor() + 1.0).max(0.0) as usize;
    (a.min(n), b.min(n))
}

fn validate(spec: &TerrainSpec) -> Result<()> {
    check_positive("terrain.size_m[0]", spec.size_m[0])?;
    check_positive("terrain.size_m[1]", spec.size_m[1])?;
    check_positive("terrain.resolution_m", spec.resolution_m)?;
    for k in 0..2 {
        if spec.size_m[k] < 2.0 * spec.resolution_m {
            return Err(invalid(
                format!("terrain.size_m[{k}]"),
                format!(
                    "must be at least two cells ({} m), got {}",
                    2.0 * spec.resolution_m,
                    spec.size_m[k]
                ),
            ));
        }
    }
    let cells =
        (spec.size_m[0] / spec.resolution_m + 1.0) * (spec.size_m[1] / spec.resolution_m + 1.0);
    if cells > MAX_CELLS as f64 {
        return Err(invalid(
            "terrain.resolution_m",
            format!("grid of {cells:.0} samples exceeds the limit of {MAX_CELLS}"),
        ));
    }
    if !(spec.amplitude_m.is_finite() && spec.amplitude_m >= 0.0) {
        return Err(invalid(
            "terrain.amplitude_m",
            format!("must be a finite number >= 0, got {}", spec.amplitude_m),
        ));
    }
    check_positive("terrain.wavelength_m", spec.wavelength_m)?;
    if !(1..=12).contains(&spec.octaves) {
        return Err(invalid(
            "terrain.octaves",
            format!("must be in 1..=12, got {}", spec.octaves),
        ));
    }
    if !(spec.persistence > 0.0 && spec.persistence < 1.0) {
        return Err(invalid(
            "terrain.persistence",
            format!("must be in (0, 1), got {}", spec.persistence),
        ));
    }
    if !(spec.lacunarity > 1.0 && spec.lacunarity.is_finite()) {
        return Err(invalid(
            "terrain.lacunarity",
            format!("must be a finite number > 1, got {}", spec.lacunarity),
        ));
    }
    check_finite("terrain.tilt[0]", spec.tilt[0])?;
    check_finite("terrain.tilt[1]", spec.tilt[1])?;
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::hazards::expand;
    use shared::scenario::world::HazardSpec;

    pub(crate) fn spec(seed: u64) -> TerrainSpec {
        toml::from_str(&format!("size_m = [20.0, 16.0]\nseed = {seed}\n")).unwrap()
    }

    #[test]
    fn grid_layout_and_bilinear() {
        let heights: Vec<f32> = (0..12).map(|i| i as f32).collect();
        let t = Terrain::from_parts(4, 3, 0.5, heights, vec![[0; 3]; 12]).unwrap();
        assert_eq!(t.size_m(), [1.5, 1.0]);
        // sample (ix=1, iy=2) is index 9 at (0.5, 1.0)
        assert_eq!(t.height_at(0.5, 1.0), Some(9.0));
        // halfway between index 0 and 1, and between rows: (0 + 1 + 4 + 5) / 4
        assert!((t.height_at(0.25, 0.25).unwrap() - 2.5).abs() < 1e-12);
        assert_eq!(t.height_at(-0.01, 0.0), None);
        assert_eq!(t.height_at(1.6, 0.0), None);
        let g = t.gradient(0.7, 0.5).unwrap();
        assert!(
            (g[0] - 2.0).abs() < 1e-9 && (g[1] - 8.0).abs() < 1e-9,
            "{g:?}"
        );
    }

    #[test]
    fn tilt_gives_its_slope() {
        let mut s = spec(3);
        s.amplitude_m = 0.0;
        s.tilt = [0.2, 0.0];
        let t = Terrain::generate(&s, &[]).unwrap();
        let slope = t.slope(10.0, 8.0).unwrap();
        assert!((slope - 0.2f64.atan()).abs() < 1e-5, "{slope}");
        let n = t.normal(10.0, 8.0).unwrap();
        assert!(n[0] < 0.0 && n[2] > 0.9);
    }

    /// Determinism golden: changing the generator, hazard profiles or colour model
    /// changes this digest; update it deliberately.
    #[test]
    fn terrain_digest_golden() {
        let hazards = expand(
            &[
                HazardSpec::Rock {
                    at: [5.0, 5.0],
                    radius_m: 0.4,
                    height_m: 0.3,
                    severity: None,
                },
                HazardSpec::Crater {
                    at: [12.0, 8.0],
                    radius_m: 2.0,
                    depth_m: 0.6,
                    rim_height_m: None,
                    severity: None,
                },
                HazardSpec::Rough {
                    region: [1.0, 10.0, 6.0, 14.0],
                    amplitude_m: 0.05,
                    wavelength_m: 0.4,
                    seed: 5,
                    severity: None,
                },
            ],
            [20.0, 16.0],
        )
        .unwrap();
        let a = Terrain::generate(&spec(42), &hazards).unwrap();
        let b = Terrain::generate(&spec(42), &hazards).unwrap();
        let c = Terrain::generate(&spec(43), &hazards).unwrap();
        assert_eq!(a.digest(), b.digest());
        assert_ne!(a.digest(), c.digest());
        assert_eq!(
            a.digest(),
            GOLDEN_DIGEST,
            "terrain digest changed: {:#018x}",
            a.digest()
        );
    }

    const GOLDEN_DIGEST: u64 = 0x3c09_ea29_8b68_d091;

    #[test]
    fn hazards_stamp_heights_and_colours() {
        let hazards = expand(
            &[HazardSpec::Rock {
                at: [5.0, 5.0],
                radius_m: 0.4,
                height_m: 0.3,
                severity: None,
            }],
            [20.0, 16.0],
        )
        .unwrap();
        let mut s = spec(1);
        s.amplitude_m = 0.0;
        let t = Terrain::generate(&s, &hazards).unwrap();
        assert!((t.height_at(5.0, 5.0).unwrap() - 0.3).abs() < 1e-6);
        let rock = t.color_at(5.0, 5.0).unwrap();
        let ground = t.color_at(10.0, 10.0).unwrap();
        let lum = |c: [u8; 3]| c.iter().map(|&v| u32::from(v)).sum::<u32>();
        assert!(
            lum(rock) < lum(ground) / 2,
            "rock {rock:?} ground {ground:?}"
        );
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Any spec values give a terrain or a named error, never a panic or a
        /// non-finite height.
        #[test]
        fn arbitrary_specs_never_panic(
            sx in -5.0f64..12.0, sy in -5.0f64..12.0, res in -0.1f64..0.6,
            amp in -1.0f64..3.0, wl in -1.0f64..30.0, oct in 0u32..14,
            pers in -0.5f64..1.5, lac in 0.5f64..4.0, tx in -1.0f64..1.0,
        ) {
            let mut s = spec(7);
            s.size_m = [sx, sy];
            s.resolution_m = res;
            s.amplitude_m = amp;
            s.wavelength_m = wl;
            s.octaves = oct;
            s.persistence = pers;
            s.lacunarity = lac;
            s.tilt = [tx, 0.0];
            match Terrain::generate(&s, &[]) {
                Ok(t) => proptest::prop_assert!(t.heights().iter().all(|h| h.is_finite())),
                Err(e) => proptest::prop_assert!(e.to_string().starts_with("terrain."), "{}", e),
            }
        }
    }

    #[test]
    fn bad_terrain_names_the_field() {
        let mut s = spec(1);
        s.octaves = 0;
        let e = Terrain::generate(&s, &[]).unwrap_err().to_string();
        assert!(e.contains("terrain.octaves"), "{e}");
        let mut s = spec(1);
        s.resolution_m = 0.0;
        let e = Terrain::generate(&s, &[]).unwrap_err().to_string();
        assert!(e.contains("terrain.resolution_m"), "{e}");
    }
}
