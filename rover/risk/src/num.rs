//! `floor` and `ceil` without a library call.
//!
//! On baseline x86-64 (no SSE4.1 `roundsd`) `f64::floor` and `f64::ceil` compile to calls
//! into libm, and the grid lookups of `c_risk` make millions of them per planning cycle
//! near hazards (8 % of a range scan's time, for example). These give the same value as
//! `f64::floor` / `f64::ceil` for every finite `x` with `|x| < 2^63` (every value that
//! can index a grid); beyond that they return a value of the right sign that is still
//! outside every grid, and NaN gives 0 (callers check finiteness first).

/// `x.floor()` for `|x| < 2^63`.
#[inline]
pub fn floor(x: f64) -> f64 {
    // `as i64` truncates towards zero (exact below 2^63; saturating beyond).
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// `x.ceil()` for `|x| < 2^63`.
#[inline]
pub fn ceil(x: f64) -> f64 {
    -floor(-x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_as_the_library_on_grid_values() {
        let mut x = -1.0e6f64;
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut checked = 0;
        while checked < 200_000 {
            // A mix of random values, integers and their neighbours.
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let r = (rng >> 11) as f64 / (1u64 << 53) as f64;
            x = match checked % 4 {
                0 => (r - 0.5) * 2.0e6,
                1 => ((r - 0.5) * 2000.0).round(),
                2 => f64::from_bits((((r - 0.5) * 2000.0).round()).to_bits() + 1),
                _ => -x,
            };
            assert_eq!(floor(x), x.floor(), "{x}");
            assert_eq!(ceil(x), x.ceil(), "{x}");
            checked += 1;
        }
        // Beyond 2^63: the right sign, and far outside any grid.
        for x in [1e19, 1e300, f64::INFINITY] {
            assert!(floor(x) > 1e18 && ceil(x) > 1e18, "{x}");
            assert!(floor(-x) < -1e18 && ceil(-x) < -1e18, "{x}");
        }
        for x in [
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            4.5e15,
            -4.5e15,
            123.999_999,
        ] {
            assert_eq!(floor(x), x.floor(), "{x}");
            assert_eq!(ceil(x), x.ceil(), "{x}");
        }
    }
}
