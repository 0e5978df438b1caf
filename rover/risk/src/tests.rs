//! Tests of the risk map and `c_risk` on synthetic elevation maps and sensed worlds.
#![allow(clippy::unwrap_used)]

use parry2d::math::{Isometry, Point};
use parry2d::query::PointQuery;
use parry2d::shape::Capsule;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::constraint::RiskConstraint;
use crate::elevation_map::{CellBelief, ElevationMap, ElevationMapConfig};
use crate::risk_map::BLOCK;
use vehicle::Pose2;

use crate::testing::{map_from, plain_c_risk, straight};

fn risk(m: &ElevationMap) -> RiskMap {
    RiskMap::from_elevation(m, RiskParams::default()).unwrap()
}

#[test]
fn flat_known_map_is_safe() {
    let m = map_from(|_, _| Some(0.0));
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    let c = t.c_risk(&straight(2.4));
    assert!(c <= 0.0, "c_risk {c}");
    assert!(t.start_is_safe());
    assert_eq!(t.first_unsafe(&straight(2.4)), None);
    // The safe set covers the interior of the map.
    let safe = r.safe_set(0.5);
    assert!(safe.iter().filter(|&&s| s).count() > 8000);
}

#[test]
fn tilted_plane_below_capability_is_safe_and_above_is_not() {
    // 10 deg is half the wheeled rover's 20 deg limit: slope term 0.5.
    let gentle = map_from(|x, _| Some(x * 10f64.to_radians().tan()));
    let r = risk(&gentle);
    let c = TrajectoryRisk::new(&r, Pose2::default(), 0.8).c_risk(&straight(2.0));
    assert!(c <= 0.0, "gentle slope c_risk {c}");
    let steep = map_from(|x, _| Some(x * 30f64.to_radians().tan()));
    let r = risk(&steep);
    let c = TrajectoryRisk::new(&r, Pose2::default(), 0.8).c_risk(&straight(2.0));
    assert!(c > 0.0, "steep slope c_risk {c}");
}

#[test]
fn step_above_capability_is_unsafe_and_small_step_is_safe() {
    // Wheeled rover: 0.10 m step. A 0.3 m step at x = 1.5 m.
    let m = map_from(|x, _| Some(if x > 1.5 { 0.3 } else { 0.0 }));
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    let c = t.c_risk(&straight(2.4));
    assert!(c > 1.0, "c_risk {c}");
    // Truncation: the first unsafe waypoint is before the step (footprint reaches it).
    let k = t.first_unsafe(&straight(2.4)).unwrap();
    assert!((1..=5).contains(&k), "first unsafe {k}");
    // Driving away from the step is safe.
    let away: Vec<[f32; 2]> = straight(2.4).iter().map(|p| [-p[0], p[1]]).collect();
    assert!(t.c_risk(&away) <= 0.0);
    // The same trajectory seen from a rotated pose facing the step from the other side.
    let t2 = TrajectoryRisk::new(&r, Pose2::new(3.0, 0.0, std::f64::consts::PI), 0.5);
    assert!(t2.c_risk(&straight(2.4)) > 1.0);
    // A 2 cm step is within capability.
    let m = map_from(|x, _| Some(if x > 1.5 { 0.02 } else { 0.0 }));
    let r = risk(&m);
    let c = TrajectoryRisk::new(&r, Pose2::default(), 0.7).c_risk(&straight(2.4));
    assert!(c <= 0.0, "small step c_risk {c}");
}

#[test]
fn narrow_hole_is_a_negative_obstacle() {
    // A 0.2 m wide, 0.5 m deep trench across the path at x = 1.5 m.
    let m = map_from(|x, _| Some(if (1.5..1.7).contains(&x) { -0.5 } else { 0.0 }));
    let r = risk(&m);
    let c = TrajectoryRisk::new(&r, Pose2::default(), 0.5).c_risk(&straight(2.4));
    assert!(c > 1.0, "c_risk {c}");
}

#[test]
fn unknown_cells_are_never_safe_at_low_gamma() {
    let m = map_from(|_, _| None);
    for alpha in [1e-6, 0.1, 0.5, 0.9, 0.99, 1.0] {
        let r = RiskMap::from_elevation(
            &m,
            RiskParams {
                alpha,
                ..Default::default()
            },
        )
        .unwrap();
        assert!(r.unknown_cvar() >= 1.0);
        for gamma in [0.0, 0.5, 0.99] {
            let t = TrajectoryRisk::new(&r, Pose2::default(), gamma);
            assert!(
                t.c_risk(&straight(1.0)) > 0.0,
                "alpha {alpha} gamma {gamma}"
            );
            assert!(!t.start_is_safe());
        }
        assert!(r.safe_set(0.99).iter().all(|&s| !s));
    }
    // A small unknown patch on the path of an otherwise flat known map.
    let m = map_from(|x, y| {
        if (1.0..1.2).contains(&x) && y.abs() < 0.1 {
            None
        } else {
            Some(0.0)
        }
    });
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    assert!(t.c_risk(&straight(2.0)) > 0.0);
    let aside: Vec<[f32; 2]> = straight(2.0).iter().map(|p| [p[0], 1.5]).collect();
    // The sideways route starts with a lateral move; it avoids the patch.
    assert!(t.c_risk(&aside[1..]) <= 0.0 || t.c_risk(&aside) <= 0.0);
}

#[test]
fn non_finite_inputs_and_outside_points_give_infinity() {
    let m = map_from(|_, _| Some(0.0));
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    let mut g = vec![[0.0f32; 2]; 3];
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let u = [[0.5, 0.0], [1.0, bad], [1.5, 0.0]];
        assert_eq!(t.c_risk(&u), f32::INFINITY);
        assert_eq!(t.c_risk_smooth(&u, &mut g), f32::INFINITY);
        assert_eq!(t.first_unsafe(&u), Some(1));
    }
    // Leaving the 10 m map (it ends 5 m ahead).
    assert_eq!(t.c_risk(&[[3.0, 0.0], [6.0, 0.0]]), f32::INFINITY);
    assert_eq!(t.first_unsafe(&[[3.0, 0.0], [6.0, 0.0]]), Some(1));
    let tn = TrajectoryRisk::new(&r, Pose2::default(), f32::NAN);
    assert_eq!(tn.c_risk(&straight(1.0)), f32::INFINITY);
    // A cell with an enormous variance on the path is unsafe.
    let mut m2 = map_from(|_, _| Some(0.0));
    let (ix, iy) = m2.cell_of(1.0, 0.0).unwrap();
    m2.set_cell(
        ix,
        iy,
        Some(CellBelief {
            mean: 0.0,
            variance: f32::MAX,
        }),
    );
    let r2 = risk(&m2);
    let c = TrajectoryRisk::new(&r2, Pose2::default(), 0.5).c_risk(&straight(2.0));
    assert!(c > 0.0, "{c}");
}

/// A rough random map with unknown patches, to exercise the sweep bound.
fn rough_map(seed: u64) -> ElevationMap {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut m = ElevationMap::new(ElevationMapConfig::default(), 0.0, 0.0).unwrap();
    for iy in 0..100 {
        for ix in 0..100 {
            let c = m.cell_center(ix, iy);
            let base = 0.1 * (c[0] * 1.3).sin() * (c[1] * 0.7).cos();
            let bump: f64 = rng.random_range(-0.03..0.03);
            let known = rng.random_range(0.0..1.0) > 0.03;
            let var: f32 = rng.random_range(1e-5..1e-3);
            m.set_cell(
                ix,
                iy,
                known.then_some(CellBelief {
                    mean: (base + bump) as f32,
                    variance: var,
                }),
            );
        }
    }
    m
}

#[test]
fn swept_capsule_cells_are_bounded_by_c_risk() {
    let m = rough_map(11);
    let r = risk(&m);
    let radius = r.params().cost.capability.footprint_radius;
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let gamma = 0.3f32;
    for trial in 0..40 {
        let pose = Pose2::new(
            rng.random_range(-0.5..0.5),
            rng.random_range(-0.5..0.5),
            rng.random_range(-3.1..3.1),
        );
        let mut u = Vec::new();
        let mut p = [0.0f32, 0.0];
        for _ in 0..8 {
            p = [
                p[0] + rng.random_range(-0.1..0.5),
                p[1] + rng.random_range(-0.3..0.3),
            ];
            u.push(p);
        }
        let t = TrajectoryRisk::new(&r, pose, gamma);
        let c = t.c_risk(&u);
        assert!(c.is_finite());
        let mut prev = [0.0f64, 0.0];
        for w in &u {
            let a = pose.to_world(prev);
            let b = pose.to_world([w[0] as f64, w[1] as f64]);
            let cap = Capsule::new(
                Point::new(a[0] as f32, a[1] as f32),
                Point::new(b[0] as f32, b[1] as f32),
                radius as f32,
            );
            for iy in 0..100 {
                for ix in 0..100 {
                    let cc = r.cell_center(ix, iy);
                    let pt = Point::new(cc[0] as f32, cc[1] as f32);
                    if cap.contains_point(&Isometry::identity(), &pt) {
                        let v = r.cvar()[ix + 100 * iy];
                        assert!(
                            v <= c + gamma + 1e-5,
                            "trial {trial}: cell {cc:?} cvar {v} > c_risk + gamma {}",
                            c + gamma
                        );
                    }
                }
            }
            prev = [w[0] as f64, w[1] as f64];
        }
    }
}

#[test]
fn smooth_gradient_matches_finite_differences() {
    let m = rough_map(21);
    let r = risk(&m);
    let pose = Pose2::new(0.2, -0.1, 0.4);
    let t = TrajectoryRisk::new(&r, pose, 0.3).with_temperature(0.1);
    let u: Vec<[f32; 2]> = vec![
        [0.31, 0.02],
        [0.63, 0.07],
        [0.94, 0.15],
        [1.22, 0.26],
        [1.53, 0.33],
        [1.81, 0.47],
        [2.12, 0.52],
        [2.41, 0.64],
    ];
    let mut g = vec![[0.0f32; 2]; u.len()];
    let c0 = t.c_risk_smooth(&u, &mut g);
    assert!(c0.is_finite());
    // Soft maximum sits above the hard maximum of the samples, within tau ln N.
    let eps = 1e-3f32;
    let mut gd = vec![[0.0f32; 2]; u.len()];
    let mut worst = 0.0f32;
    let mut norm = 0.0f32;
    for k in 0..u.len() {
        for d in 0..2 {
            let mut up = u.clone();
            up[k][d] += eps;
            let mut dn = u.clone();
            dn[k][d] -= eps;
            let fd = (t.c_risk_smooth(&up, &mut gd) - t.c_risk_smooth(&dn, &mut gd)) / (2.0 * eps);
            worst = worst.max((fd - g[k][d]).abs());
            norm = norm.max(g[k][d].abs());
        }
    }
    assert!(norm > 0.01, "gradient vanished: {norm}");
    assert!(
        worst < 0.05 * norm.max(1.0),
        "max |fd - analytic| = {worst} (|g|max {norm})"
    );
}

#[test]
fn smooth_value_tracks_the_exact_one() {
    let m = map_from(|x, _| Some(if x > 1.5 { 0.3 } else { 0.0 }));
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    let mut g = vec![[0.0f32; 2]; 8];
    let u = straight(2.4);
    let cs = t.c_risk_smooth(&u, &mut g);
    let c = t.c_risk(&u);
    assert!(
        cs > 0.0 && (cs - c).abs() < 0.5 * c.abs().max(1.0),
        "{cs} vs {c}"
    );
    // On a flat map the gradient vanishes.
    let flat = map_from(|_, _| Some(0.0));
    let rf = risk(&flat);
    let tf = TrajectoryRisk::new(&rf, Pose2::default(), 0.5);
    let cs = tf.c_risk_smooth(&u, &mut g);
    assert!(cs < 0.0, "{cs}");
    assert!(g.iter().all(|v| v[0].abs() < 1e-4 && v[1].abs() < 1e-4));
    // Leaving the map: the gradient points back.
    let out = [[4.0f32, 0.0], [4.9, 0.0], [5.6, 0.0]];
    let mut g = vec![[0.0f32; 2]; 3];
    let cs = tf.c_risk_smooth(&out, &mut g);
    assert!(cs.is_finite() && g[2][0] > 0.0, "{cs} {g:?}");
}

#[test]
fn dilation_covers_the_footprint_disc() {
    // One hot cell: the dilated map is hot exactly within R_d of it.
    let m = map_from(|x, y| {
        Some(if (x - 0.05).abs() < 0.01 && (y - 0.05).abs() < 0.01 {
            1.0
        } else {
            0.0
        })
    });
    let r = risk(&m);
    let (hx, hy) = r.cell_of(0.05, 0.05).unwrap();
    let hot = r.cvar()[hx + 100 * hy];
    let rd = r.dilation_radius();
    for iy in 30..70 {
        for ix in 30..70 {
            let c = r.cell_center(ix, iy);
            let d = (c[0] - 0.05).hypot(c[1] - 0.05);
            let v = r.dilated()[ix + 100 * iy];
            if d <= rd - 1e-6 {
                assert!(v >= hot, "cell at distance {d} not covered");
            }
        }
    }
}

#[test]
fn isolated_gaps_are_filled_but_unknown_blocks_stay_unknown() {
    // Every 7th cell unknown (sensor-pattern gaps) plus a 3 x 3 unknown block.
    let m = map_from(|x, y| {
        let gi = (x / 0.1).floor() as i64;
        let gj = (y / 0.1).floor() as i64;
        let block = (1.0..1.3).contains(&x) && (1.0..1.3).contains(&y);
        if block || (gi + 3 * gj).rem_euclid(7) == 0 {
            None
        } else {
            Some(0.0)
        }
    });
    let r = risk(&m);
    let t = TrajectoryRisk::new(&r, Pose2::default(), 0.5);
    assert!(
        t.c_risk(&straight(2.0)) <= 0.0,
        "{}",
        t.c_risk(&straight(2.0))
    );
    let (bx, by) = r.cell_of(1.15, 1.15).unwrap();
    assert!(r.height_var()[bx + 100 * by].is_infinite());
    assert!(r.cvar_at(1.15, 1.15) >= r.unknown_cvar());
    // Disabled: the gaps stay unknown and the path is unsafe.
    let r9 = RiskMap::from_elevation(
        &m,
        RiskParams {
            gap_fill_neighbours: 9,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(TrajectoryRisk::new(&r9, Pose2::default(), 0.5).c_risk(&straight(2.0)) > 0.0);
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    fn any_coord() -> impl Strategy<Value = f32> {
        prop_oneof![
            8 => -6.0f32..6.0,
            1 => any::<f32>(),
            1 => Just(f32::NAN),
            1 => prop_oneof![Just(f32::INFINITY), Just(f32::NEG_INFINITY), Just(1e30f32)],
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]

        /// Arbitrary input never panics, non-finite input is `+inf`, the smooth version
        /// returns a finite value or `+inf`, and `first_unsafe` agrees with the trait's
        /// definition on prefixes.
        #[test]
        fn c_risk_is_total_and_consistent(
            pts in proptest::collection::vec((any_coord(), any_coord()), 0..10),
            yaw in -4.0f64..4.0,
            gamma in 0.0f32..2.0,
        ) {
            let m = rough_map(5);
            let r = risk(&m);
            let t = TrajectoryRisk::new(&r, Pose2::new(0.3, -0.2, yaw), gamma);
            let u: Vec<[f32; 2]> = pts.iter().map(|&(x, y)| [x, y]).collect();
            let c = t.c_risk(&u);
            prop_assert!(!c.is_nan());
            if u.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
                prop_assert_eq!(c, f32::INFINITY);
            }
            let mut g = vec![[0.0f32; 2]; u.len()];
            let cs = t.c_risk_smooth(&u, &mut g);
            prop_assert!(!cs.is_nan());
            prop_assert!(g.iter().all(|v| v[0].is_finite() && v[1].is_finite()));
            let by_prefix = (0..u.len()).find(|&i| {
                let c = t.c_risk(&u[..=i]);
                c.is_nan() || c > 0.0
            });
            prop_assert_eq!(t.first_unsafe(&u), by_prefix);
            decides_like_c_risk(&t, &u, c)?;
            let plain = plain_c_risk(&r, t.pose(), gamma, &u);
            prop_assert_eq!(c.to_bits(), plain.to_bits(), "c_risk {} but the definition {}", c, plain);
        }

        /// The planner's `c_risk` (grid coordinates, far samples first in the deciding
        /// form) is the definition sampled literally (`testing::plain_c_risk`), bit for
        /// bit, and `c_risk_or_unsafe` and `first_unsafe` decide as it does: trajectories
        /// shaped like the policy's (up to 12 steps of up to 0.5 m, turning), from poses
        /// inside and outside the map, at thresholds that make both outcomes common.
        #[test]
        fn c_risk_is_the_definitions_value(
            steps in proptest::collection::vec((0.0f32..0.5, -0.6f32..0.6), 1..12),
            x in -6.0f64..6.0,
            y in -6.0f64..6.0,
            yaw in -4.0f64..4.0,
            gamma in 0.0f32..1.5,
            scrambled in any::<bool>(),
        ) {
            let m = rough_map(5);
            let mut r = risk(&m);
            if scrambled {
                // A value of its own in every cell: a sample missed or looked up in the
                // wrong cell changes the maximum.
                let mut h = 0x9e37_79b9_7f4a_7c15u64;
                for v in r.dilated_mut() {
                    h ^= h << 13;
                    h ^= h >> 7;
                    h ^= h << 17;
                    // Mostly low (so that many trajectories are safe and visited
                    // whole), 1 cell in 16 high.
                    let u = (h >> 40) as f32 / (1u64 << 24) as f32;
                    *v = if h & 15 == 0 { 1.0 + 0.5 * u } else { 0.4 * u };
                }
            }
            let pose = Pose2::new(x, y, yaw);
            let t = TrajectoryRisk::new(&r, pose, gamma);
            let (mut p, mut h) = ([0.0f32, 0.0], 0.0f32);
            let u: Vec<[f32; 2]> = steps
                .iter()
                .map(|&(len, turn)| {
                    h += turn;
                    p = [p[0] + len * h.cos(), p[1] + len * h.sin()];
                    p
                })
                .collect();
            let c = t.c_risk(&u);
            let plain = plain_c_risk(&r, pose, gamma, &u);
            prop_assert_eq!(c.to_bits(), plain.to_bits(), "c_risk {} but the definition {}", c, plain);
            decides_like_c_risk(&t, &u, c)?;
            let by_prefix = (0..u.len()).find(|&i| plain_c_risk(&r, pose, gamma, &u[..=i]) > 0.0);
            prop_assert_eq!(t.first_unsafe(&u), by_prefix);
        }

        /// The early-stopping form used by the projection's loops decides exactly as
        /// `c_risk` does and has its value whenever the trajectory is safe (trajectories
        /// inside the map, so both outcomes occur).
        #[test]
        fn c_risk_or_unsafe_decides_as_c_risk(
            pts in proptest::collection::vec((-1.5f32..1.5, -1.5f32..1.5), 0..10),
            yaw in -4.0f64..4.0,
            gamma in 0.0f32..1.5,
        ) {
            let m = rough_map(5);
            let r = risk(&m);
            let t = TrajectoryRisk::new(&r, Pose2::new(0.3, -0.2, yaw), gamma);
            let u: Vec<[f32; 2]> = pts.iter().map(|&(x, y)| [x, y]).collect();
            decides_like_c_risk(&t, &u, t.c_risk(&u))?;
        }
    }

    fn decides_like_c_risk(
        t: &TrajectoryRisk<'_>,
        u: &[[f32; 2]],
        c: f32,
    ) -> Result<(), proptest::test_runner::TestCaseError> {
        let d = t.c_risk_or_unsafe(u);
        let b = t.c_risk_bound(u);
        if c <= 0.0 {
            prop_assert_eq!(d, c);
            prop_assert!(b <= 0.0 && b >= c, "c_risk {} but c_risk_bound {}", c, b);
        } else {
            prop_assert!(d > 0.0, "c_risk {} but c_risk_or_unsafe {}", c, d);
            prop_assert!(b > 0.0, "c_risk {} but c_risk_bound {}", c, b);
        }
        Ok(())
    }

    /// The block maxima bound every cell of their block, and follow the dilated map when
    /// keep-out zones write into it after they were first used.
    #[test]
    fn block_maxima_bound_their_cells_and_follow_keep_out_zones() {
        let m = rough_map(7);
        let mut r = risk(&m);
        let n = r.cells();
        let nb = r.blocks_per_side();
        let check = |r: &RiskMap| {
            let blocks = r.block_max();
            for iy in 0..n {
                for ix in 0..n {
                    let v = r.dilated()[ix + n * iy];
                    let b = blocks[ix / BLOCK + nb * (iy / BLOCK)];
                    assert!(
                        b >= v || v.is_nan() && b == f32::INFINITY,
                        "cell ({ix}, {iy})"
                    );
                }
            }
            for (i, &b) in blocks.iter().enumerate() {
                let (bx, by) = (i % nb, i / nb);
                let max = (by * BLOCK..((by + 1) * BLOCK).min(n))
                    .flat_map(|iy| (bx * BLOCK..((bx + 1) * BLOCK).min(n)).map(move |ix| (ix, iy)))
                    .map(|(ix, iy)| r.dilated()[ix + n * iy])
                    .fold(f32::NEG_INFINITY, f32::max);
                assert_eq!(b, max, "block ({bx}, {by})");
            }
        };
        check(&r);
        // A trajectory straight ahead is safe at a generous gamma, decided from the blocks.
        let u = straight(2.0);
        let t = TrajectoryRisk::new(&r, Pose2::default(), 1.5);
        assert!(t.c_risk(&u) <= 0.0);
        assert!(t.c_risk_bound(&u) <= 0.0);
        // A keep-out zone across it: the blocks are recomputed, the decision follows.
        let zone = [[0.9, -0.3], [1.1, -0.3], [1.1, 0.3], [0.9, 0.3]];
        assert!(r.apply_keep_out([&zone[..]]) > 0);
        check(&r);
        let t = TrajectoryRisk::new(&r, Pose2::default(), 1.5);
        assert!(t.c_risk(&u) > 0.0);
        assert!(t.c_risk_bound(&u) > 0.0);
    }
}

/// Terrain with every factor in play: gentle and steep planes (slopes up to 60 degrees),
/// steps, holes, noise from millimetres to decimetres, unknown patches and variances
/// from 1e-6 to 1.
fn mixed_terrain(seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = 100;
    let tilt = rng.random_range(0.0f64..1.7);
    let dir = rng.random_range(0.0f64..std::f64::consts::TAU);
    let noise = 10f64.powf(rng.random_range(-3.0..-1.0));
    let unknown = rng.random_range(0.0..0.3);
    let (mut mean, mut var) = (vec![0f32; n * n], vec![0f32; n * n]);
    for iy in 0..n {
        for ix in 0..n {
            let (x, y) = (ix as f64 * 0.1, iy as f64 * 0.1);
            // Slope changes across the map, so each map has flat, gentle and steep parts.
            let s = tilt * (x / 10.0);
            let mut z = s * (x * dir.cos() + y * dir.sin()) + noise * rng.random_range(-1.0..1.0);
            if (ix / 13 + iy / 17) % 5 == 0 {
                z += 0.15; // step edges
            }
            if (ix % 23 == 7) && (iy % 19 == 5) {
                z -= 0.4; // a hole
            }
            let i = ix + n * iy;
            mean[i] = z as f32;
            var[i] = if rng.random_range(0.0..1.0) < unknown {
                f32::INFINITY
            } else {
                10f32.powf(rng.random_range(-6.0..0.0))
            };
        }
    }
    (mean, var)
}

#[test]
fn the_slope_bound_shortcut_is_bit_for_bit_the_plain_cost() {
    use crate::cost::{CostLayers, CostScratch, HeightLayers, compute_cost_with};
    let mut cells = 0usize;
    let mut slope_worst = 0usize;
    for seed in 0..40u64 {
        let (mean, var) = mixed_terrain(seed);
        let heights = HeightLayers {
            res: 0.1,
            n: 100,
            mean: &mean,
            var: &var,
        };
        let mut model = CostModel::default();
        if seed % 4 == 1 {
            model.capability = RoverCapability::legged();
        }
        if seed % 5 == 2 {
            model.weights.slope = 2.5;
            model.weights.step = 0.0;
        }
        for alpha in [0.01, 0.5, 0.9, 0.99, 1.0] {
            let kappa = gaussian_cvar_factor(alpha).unwrap();
            let (mut fast, mut plain) = (CostLayers::default(), CostLayers::default());
            let mut scratch = CostScratch::default();
            compute_cost_with::<true>(&model, heights, kappa, &mut scratch, &mut fast);
            compute_cost_with::<false>(&model, heights, kappa, &mut scratch, &mut plain);
            for i in 0..mean.len() {
                assert_eq!(
                    (fast.mean[i].to_bits(), fast.std[i].to_bits()),
                    (plain.mean[i].to_bits(), plain.std[i].to_bits()),
                    "seed {seed} alpha {alpha} cell {i}: {} {} vs {} {}",
                    fast.mean[i],
                    fast.std[i],
                    plain.mean[i],
                    plain.std[i]
                );
            }
            // How often the slope is the worst factor, to show both paths are exercised:
            // the plain cost with the slope weighted zero differs exactly there.
            let mut no_slope = model;
            no_slope.weights.slope = 0.0;
            let mut other = CostLayers::default();
            compute_cost_with::<false>(&no_slope, heights, kappa, &mut scratch, &mut other);
            cells += mean.len();
            slope_worst += (0..mean.len())
                .filter(|&i| other.mean[i] != plain.mean[i] || other.std[i] != plain.std[i])
                .count();
        }
    }
    // Both paths in substantial numbers: the slope decides in some cells, not in most.
    let share = slope_worst as f64 / cells as f64;
    assert!(
        (0.02..0.8).contains(&share),
        "slope worst in {share:.3} of cells"
    );
}
