//! Synthetic elevation maps for tests and benchmarks (here and in the crates that test
//! System 2 on sensed worlds).

use crate::elevation_map::{CellBelief, ElevationMap, ElevationMapConfig};

/// Height variance of a synthetic known cell, m^2: (5 mm)^2.
pub const SYNTHETIC_VARIANCE: f32 = 2.5e-5;

/// A default-sized map centred at the origin, filled from a height function (`None`:
/// unknown), every known cell with [`SYNTHETIC_VARIANCE`].
pub fn map_from(f: impl Fn(f64, f64) -> Option<f64>) -> ElevationMap {
    let mut m = match ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0) {
        Ok(m) => m,
        Err(e) => unreachable!("the default map configuration is valid: {e}"),
    };
    for iy in 0..m.cells() {
        for ix in 0..m.cells() {
            let c = m.cell_center(ix, iy);
            let b = f(c[0], c[1]).map(|z| CellBelief {
                mean: z as f32,
                variance: SYNTHETIC_VARIANCE,
            });
            m.set_cell(ix, iy, b);
        }
    }
    m
}

/// 8 waypoints straight ahead, evenly spaced to `len` metres.
pub fn straight(len: f64) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|k| [(len * k as f64 / 8.0) as f32, 0.0])
        .collect()
}
