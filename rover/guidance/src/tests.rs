//! Tests of the guided sampler: contract, guarantee, classifier failure, selection, 1-D.
#![allow(clippy::unwrap_used)]

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::example_1d::Example1d;
use super::testing::{DiscObstacles, GridRiskMap, HalfPlanes};
use super::*;
use crate::diffusion::{
    ActionSpace, MixtureError, MixturePredictor, NoisePredictor, NoiseSchedule,
};
use risk::constraint::RiskConstraint;

const SCALE: f32 = 0.25;

fn space() -> ActionSpace {
    ActionSpace::new(8, [SCALE, SCALE]).unwrap()
}

/// A straight-line trajectory of 8 waypoints to `end`.
fn line(end: [f32; 2]) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|i| [end[0] * i as f32 / 8.0, end[1] * i as f32 / 8.0])
        .collect()
}

/// A curved trajectory: forward to `x`, bending sideways to `y` quadratically.
fn bend(x: f32, y: f32) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|i| {
            let s = i as f32 / 8.0;
            [x * s, y * s * s]
        })
        .collect()
}

/// A detour: forward to `x`, swinging out sideways by `y` half-way and back.
fn detour(x: f32, y: f32) -> Vec<[f32; 2]> {
    (1..=8)
        .map(|i| {
            let s = i as f32 / 8.0;
            [x * s, y * (std::f32::consts::PI * s).sin()]
        })
        .collect()
}

/// Three modes: straight ahead 1.8 m (weight 0.5), around left and right (0.25 each,
/// swinging out 0.8 m, clear of [`obstacle_ahead`]).
fn three_modes() -> MixturePredictor {
    MixturePredictor::from_trajectories(
        NoiseSchedule::squaredcos_cap_v2(10).unwrap(),
        space(),
        &[
            (0.5, line([1.8, 0.0]), 0.15),
            (0.25, detour(1.8, 0.8), 0.15),
            (0.25, detour(1.8, -0.8), 0.15),
        ],
    )
    .unwrap()
}

/// An obstacle straight ahead at 1 m.
fn obstacle_ahead() -> DiscObstacles {
    DiscObstacles {
        discs: vec![([1.0, 0.0], 0.25)],
        footprint: 0.15,
    }
}

/// Counts model calls and can fail or return NaN.
struct Instrumented {
    inner: MixturePredictor,
    calls: usize,
    fail_at: Option<usize>,
    nan_at: Option<usize>,
}

#[derive(Debug, thiserror::Error)]
enum TestError {
    #[error("injected failure")]
    Injected,
    #[error(transparent)]
    Mixture(#[from] MixtureError),
}

impl NoisePredictor for Instrumented {
    type Error = TestError;
    fn schedule(&self) -> &NoiseSchedule {
        self.inner.schedule()
    }
    fn action_space(&self) -> &ActionSpace {
        self.inner.action_space()
    }
    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), TestError> {
        self.calls += 1;
        if self.fail_at == Some(k) {
            return Err(TestError::Injected);
        }
        self.inner.predict_noise(x, n, k, out)?;
        if self.nan_at == Some(k) {
            out.fill(f32::NAN);
        }
        Ok(())
    }
}

fn instrumented() -> Instrumented {
    Instrumented {
        inner: three_modes(),
        calls: 0,
        fail_at: None,
        nan_at: None,
    }
}

fn methods() -> [GuidanceMethod; 4] {
    [
        GuidanceMethod::None,
        GuidanceMethod::Classifier { eta: 1.0 },
        GuidanceMethod::Filter,
        GuidanceMethod::projection_default(),
    ]
}

#[test]
fn deterministic_given_the_seed_and_one_model_call_per_step() {
    let c = obstacle_ahead();
    for m in methods() {
        let mut p = instrumented();
        let a = plan(&mut p, &c, &m, 16, &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        assert_eq!(
            p.calls,
            10,
            "{}: one batched call per step, rejections re-use eps",
            m.name()
        );
        assert_eq!(a.stats.model_calls, 10);
        let b = plan(&mut p, &c, &m, 16, &mut ChaCha8Rng::seed_from_u64(7)).unwrap();
        assert_eq!(a.samples, b.samples, "{}", m.name());
        let mut sa = a.stats.clone();
        let mut sb = b.stats.clone();
        sa.time = StageTimes::default();
        sb.time = StageTimes::default();
        assert_eq!(sa, sb);
        let d = plan(&mut p, &c, &m, 16, &mut ChaCha8Rng::seed_from_u64(8)).unwrap();
        assert_ne!(a.samples, d.samples);
        assert_eq!(a.samples.len(), 16);
        assert!(a.stats.time.total >= a.stats.time.model);
    }
}

#[test]
fn projection_intervenes_here_and_counts_it() {
    let c = obstacle_ahead();
    let mut p = three_modes();
    let out = plan(
        &mut p,
        &c,
        &GuidanceMethod::projection_default(),
        50,
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    let s = &out.stats;
    assert!(s.unsafe_proposals > 0, "{s:?}");
    assert!(s.rejections + s.previous_projections + s.small_action_projections > 0);
    assert_eq!(s.safe_fraction_after, 1.0);
    assert!(s.safe_fraction_before < 1.0);
    assert!(s.risk_evaluations >= 50 * 10);
    assert!(
        out.samples
            .iter()
            .all(|x| x.safe && c.c_risk(&x.waypoints) <= 0.0)
    );
    // Vanilla on the same case goes through the obstacle with about half its samples.
    let v = plan(
        &mut p,
        &c,
        &GuidanceMethod::None,
        50,
        &mut ChaCha8Rng::seed_from_u64(1),
    )
    .unwrap();
    assert!(v.stats.safe_fraction_after < 0.8, "{:?}", v.stats);
}

#[test]
fn predictor_errors_propagate() {
    let c = obstacle_ahead();
    for m in methods() {
        let mut p = instrumented();
        p.fail_at = Some(4);
        let e = plan(&mut p, &c, &m, 4, &mut ChaCha8Rng::seed_from_u64(1)).unwrap_err();
        assert!(matches!(e, PlanError::Predictor { k: 4, .. }), "{e}");
        assert!(e.to_string().contains("injected failure"));
    }
}

#[test]
fn bad_settings_are_errors() {
    let c = obstacle_ahead();
    let mut p = three_modes();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    assert!(matches!(
        plan(&mut p, &c, &GuidanceMethod::None, 0, &mut rng),
        Err(PlanError::Samples(0))
    ));
    assert!(matches!(
        plan(
            &mut p,
            &c,
            &GuidanceMethod::Classifier { eta: f32::NAN },
            4,
            &mut rng
        ),
        Err(PlanError::Config(_))
    ));
}

#[test]
fn nonfinite_model_output_is_never_safe() {
    let c = obstacle_ahead();
    for k in [9usize, 5, 0] {
        for m in methods() {
            let mut p = instrumented();
            p.nan_at = Some(k);
            let out = plan(&mut p, &c, &m, 8, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
            assert!(out.stats.nonfinite_predictions >= 8);
            for s in &out.samples {
                let finite = s
                    .waypoints
                    .iter()
                    .all(|p| p[0].is_finite() && p[1].is_finite());
                // Whatever is returned as safe is finite and truly safe.
                if s.safe {
                    assert!(finite && c.c_risk(&s.waypoints) <= 0.0);
                }
                match m {
                    GuidanceMethod::None | GuidanceMethod::Classifier { .. } => assert!(!s.safe),
                    GuidanceMethod::Filter => assert!(s.safe && s.stationary),
                    GuidanceMethod::Projection { .. } => assert!(s.safe),
                }
            }
            if matches!(m, GuidanceMethod::Projection { .. }) {
                assert_eq!(out.stats.fallbacks.nonfinite_to_stationary, 8);
            }
        }
    }
}

/// A constraint whose value is NaN away from the origin: NaN must count as unsafe.
struct NanAway;
impl RiskConstraint for NanAway {
    fn c_risk(&self, w: &[[f32; 2]]) -> f32 {
        if w.iter().all(|p| p[0] == 0.0 && p[1] == 0.0) {
            -1.0
        } else {
            f32::NAN
        }
    }
    fn c_risk_smooth(&self, w: &[[f32; 2]], g: &mut [[f32; 2]]) -> f32 {
        g.fill([f32::NAN; 2]);
        self.c_risk(w)
    }
}

#[test]
fn nan_risk_is_unsafe_and_every_loop_is_bounded() {
    let mut p = three_modes();
    let (r, i) = (5u32, 7u32);
    let m = GuidanceMethod::Projection {
        t1: 3,
        t2: 6,
        a: 0.3,
        max_rejections: r,
        max_projection_iters: i,
    };
    let out = plan(&mut p, &NanAway, &m, 6, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    assert!(out.samples.iter().all(|s| s.stationary && s.safe));
    let f = out.stats.fallbacks;
    // Every step of every sample falls back to standing still.
    assert_eq!(f.small_action_to_stationary, 6 * 10);
    // Rejection for t = 10..7 (4 steps), previous projection for t > 3 (7 steps).
    assert_eq!(f.rejection_to_previous, 6 * 4);
    assert_eq!(f.previous_to_small_action, 6 * 7);
    assert_eq!(out.stats.rejections, 6 * 4 * r as usize);
    assert_eq!(out.stats.previous_projections, 6 * 7 * i as usize);
    assert_eq!(out.stats.small_action_projections, 6 * 10 * i as usize);
    // The bound on work: 1 + r + 2 i evaluations per sample and step, plus the start.
    assert!(out.stats.risk_evaluations <= 1 + 6 * 10 * (1 + r as usize + 2 * i as usize));
    for m in [
        GuidanceMethod::None,
        GuidanceMethod::Classifier { eta: 3.0 },
    ] {
        let out = plan(&mut p, &NanAway, &m, 6, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        assert!(
            out.samples
                .iter()
                .all(|s| !s.safe && s.c_risk == f32::INFINITY)
        );
        assert_eq!(out.stats.safe_fraction_after, 0.0);
    }
    let out = plan(
        &mut p,
        &NanAway,
        &GuidanceMethod::Filter,
        6,
        &mut ChaCha8Rng::seed_from_u64(3),
    )
    .unwrap();
    assert!(
        out.samples
            .iter()
            .all(|s| s.stationary && s.safe && s.waypoints == vec![[0.0, 0.0]])
    );
}

/// A random analytic System 1: 1-3 modes ending within 2.5 m.
fn random_predictor(rng: &mut ChaCha8Rng) -> MixturePredictor {
    let k = rng.random_range(1..=3);
    let modes: Vec<(f64, Vec<[f32; 2]>, f32)> = (0..k)
        .map(|_| {
            let x = rng.random_range(-0.5..2.5f32);
            let y = rng.random_range(-1.5..1.5f32);
            (
                rng.random_range(0.2..1.0f64),
                bend(x, y),
                rng.random_range(0.05..0.6f32),
            )
        })
        .collect();
    MixturePredictor::from_trajectories(
        NoiseSchedule::squaredcos_cap_v2(10).unwrap(),
        space(),
        &modes,
    )
    .unwrap()
}

fn random_constraint(rng: &mut ChaCha8Rng) -> Box<dyn RiskConstraint> {
    match rng.random_range(0..10) {
        0..=6 => {
            let unknown = rng.random_bool(0.3);
            Box::new(GridRiskMap::random(rng, 40, 40, 0.1, 8, unknown))
        }
        7 | 8 => {
            let n = rng.random_range(0..6);
            let discs = (0..n)
                .map(|_| {
                    (
                        [
                            rng.random_range(-2.0..2.5f32),
                            rng.random_range(-2.0..2.0f32),
                        ],
                        rng.random_range(0.05..0.8f32),
                    )
                })
                .collect();
            Box::new(DiscObstacles {
                discs,
                footprint: rng.random_range(0.0..0.3),
            })
        }
        _ => {
            let n = rng.random_range(1..4);
            let planes = (0..n)
                .map(|_| {
                    let a: f32 = rng.random_range(0.0..std::f32::consts::TAU);
                    ([a.cos(), a.sin()], rng.random_range(-0.2..1.5f32))
                })
                .collect();
            Box::new(HalfPlanes {
                planes,
                footprint: rng.random_range(0.0..0.2),
            })
        }
    }
}

fn random_projection(rng: &mut ChaCha8Rng) -> GuidanceMethod {
    if rng.random_bool(0.5) {
        return GuidanceMethod::projection_default();
    }
    let t2 = rng.random_range(0..=10);
    GuidanceMethod::Projection {
        t1: rng.random_range(0..=t2),
        t2,
        a: rng.random_range(0.05..=1.0),
        max_rejections: rng.random_range(0..25),
        max_projection_iters: rng.random_range(1..40),
    }
}

/// The guarantee: over 10,000 random maps, thresholds gamma, projection settings and
/// seeds, whenever the start is safe every trajectory that `projection` and `filter`
/// return has `c_risk <= 0`, checked here independently of the sampler's own flags.
#[test]
fn guarantee_projection_and_filter_are_always_safe_10k() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x5afe);
    let (mut cases, mut skipped, mut projected, mut cut) = (0usize, 0usize, 0usize, 0usize);
    while cases < 10_000 {
        let constraint = random_constraint(&mut rng);
        if !constraint.start_is_safe() {
            skipped += 1;
            continue;
        }
        cases += 1;
        let mut predictor = random_predictor(&mut rng);
        let seed = rng.random::<u64>();
        let n = rng.random_range(1..=4);
        let m = random_projection(&mut rng);
        let out = plan(
            &mut predictor,
            constraint.as_ref(),
            &m,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        assert!(out.stats.stationary_safe);
        for s in &out.samples {
            let c = constraint.c_risk(&s.waypoints);
            assert!(
                c <= 0.0 && s.safe,
                "projection case {cases} {m:?}: c_risk {c}, {s:?}"
            );
            assert_eq!(s.waypoints.len(), 8);
        }
        projected += usize::from(out.stats.unsafe_proposals > 0);
        let out = plan(
            &mut predictor,
            constraint.as_ref(),
            &GuidanceMethod::Filter,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        for s in &out.samples {
            let c = constraint.c_risk(&s.waypoints);
            assert!(c <= 0.0 && s.safe, "filter case {cases}: c_risk {c}, {s:?}");
        }
        cut += usize::from(out.stats.truncated > 0);
    }
    // The cases must exercise the mechanisms, not be trivially safe.
    assert!(
        projected > 3000 && cut > 3000,
        "projected {projected}, cut {cut}, skipped {skipped}"
    );
    assert!(skipped < cases, "too many unsafe starts: {skipped}");
}

#[test]
fn classifier_with_low_eta_violates_the_constraint() {
    let c = obstacle_ahead();
    let mut p = three_modes();
    let mut unsafe_low = 0usize;
    let mut unsafe_high = 0usize;
    for seed in 0..10 {
        let low = plan(
            &mut p,
            &c,
            &GuidanceMethod::Classifier { eta: 0.05 },
            50,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        unsafe_low += low.samples.iter().filter(|s| !s.safe).count();
        let high = plan(
            &mut p,
            &c,
            &GuidanceMethod::Classifier { eta: 5.0 },
            50,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        unsafe_high += high.samples.iter().filter(|s| !s.safe).count();
    }
    // Low eta: many of the 500 samples still drive into the obstacle.
    assert!(unsafe_low > 100, "unsafe with eta 0.05: {unsafe_low}");
    // More guidance helps (but guarantees nothing).
    assert!(unsafe_high < unsafe_low, "{unsafe_high} vs {unsafe_low}");
}

/// Selection measured: with projection and the filter, NoMaD's first sample is often a
/// stub (shrunk or cut at the obstacle); `MaxProgress` picks a sample that went around.
#[test]
fn max_progress_selection_beats_first_sample() {
    let c = obstacle_ahead();
    let mut p = three_modes();
    for m in [GuidanceMethod::projection_default(), GuidanceMethod::Filter] {
        let (mut first, mut best, mut first_stub, mut best_stub) = (0.0f32, 0.0f32, 0usize, 0usize);
        let (mut first_safe, mut first_safe_stub) = (0.0f32, 0usize);
        let seeds = 100;
        for seed in 0..seeds {
            let out = plan(&mut p, &c, &m, 8, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
            let fwd = |i: Option<usize>| {
                i.map_or(0.0, |i| {
                    out.samples[i].waypoints.last().map_or(0.0, |w| w[0])
                })
            };
            let f = fwd(select(&out, SelectionRule::FirstSample));
            let b = fwd(select(&out, SelectionRule::MaxProgress));
            assert!(out.samples[select(&out, SelectionRule::MaxProgress).unwrap()].safe);
            let fs = fwd(select(&out, SelectionRule::FirstSafe));
            first_safe += fs;
            first_safe_stub += usize::from(fs < 0.9);
            first += f;
            best += b;
            first_stub += usize::from(f < 0.9);
            best_stub += usize::from(b < 0.9);
        }
        let (first, best) = (first / seeds as f32, best / seeds as f32);
        let first_safe = first_safe / seeds as f32;
        println!(
            "selection {}: mean forward progress first_sample {first:.3} m, first_safe \
             {first_safe:.3} m, max_progress {best:.3} m; stopped before the obstacle (< 0.9 m) \
             {first_stub}/{seeds}, {first_safe_stub}/{seeds}, {best_stub}/{seeds}",
            m.name()
        );
        assert!(best > first + 0.5, "{}: {best} vs {first}", m.name());
        assert!(
            2 * best_stub < first_stub,
            "{}: {best_stub} vs {first_stub}",
            m.name()
        );
    }
}

#[test]
fn selection_rules_on_a_hand_made_output() {
    let mk = |end: [f32; 2], safe: bool| Sample {
        waypoints: line(end),
        c_risk: if safe { -1.0 } else { 1.0 },
        safe,
        interventions: 0,
        stationary: false,
    };
    let out = PlanOutput {
        samples: vec![
            mk([3.0, 0.0], false),
            mk([0.2, 0.0], true),
            mk([1.5, 0.3], true),
            mk([1.5, -0.3], true),
        ],
        stats: PlanStats::default(),
    };
    assert_eq!(select(&out, SelectionRule::FirstSample), Some(0));
    assert_eq!(select(&out, SelectionRule::FirstSafe), Some(1));
    // Ties go to the lowest index.
    assert_eq!(select(&out, SelectionRule::MaxProgress), Some(2));
    let none = PlanOutput {
        samples: vec![mk([1.0, 0.0], false)],
        stats: PlanStats::default(),
    };
    assert_eq!(select(&none, SelectionRule::MaxProgress), None);
    assert_eq!(select(&none, SelectionRule::FirstSafe), None);
    let rule: SelectionRule = serde_json::from_str(r#"{"rule":"max_progress"}"#).unwrap();
    assert_eq!(rule, SelectionRule::MaxProgress);
    assert!(serde_json::from_str::<SelectionRule>(r#"{"rule":"best"}"#).is_err());
}

/// The paper's Fig. 3, numerically.
#[test]
fn one_d_example_shows_the_papers_three_facts() {
    let ex = Example1d::default();
    let vanilla = ex.occupancy(&ex.run(&GuidanceMethod::None, 1).unwrap());
    let low = ex.occupancy(&ex.run(&GuidanceMethod::Classifier { eta: 0.2 }, 1).unwrap());
    let high = ex.occupancy(
        &ex.run(&GuidanceMethod::Classifier { eta: 10.0 }, 1)
            .unwrap(),
    );
    let proj = ex.occupancy(&ex.run(&ex.projection(), 1).unwrap());
    println!(
        "1-D: vanilla {vanilla:?}\n     eta 0.2 {low:?}\n     eta 10 {high:?}\n     projection {proj:?}"
    );
    // Vanilla puts mass in the unsafe interval; both modes present.
    assert!(vanilla.unsafe_fraction > 0.1);
    // Low eta: the constraint is violated.
    assert!(low.unsafe_fraction > 0.02, "{low:?}");
    // High eta: a valid mode is removed (the right mode's safe part collapses).
    assert!(
        vanilla.right_mode > 0.3 && high.right_mode < 0.03,
        "{high:?}"
    );
    // Projection: nothing unsafe, both modes kept.
    assert_eq!(proj.unsafe_fraction, 0.0);
    assert!(proj.left_mode > 0.4 && proj.right_mode > 0.2, "{proj:?}");
    // Every returned sample of the projection is safe, checked on the final positions.
    let run = ex.run(&ex.projection(), 2).unwrap();
    assert!(run.final_x.iter().all(|x| !ex.unsafe_interval.contains(*x)));
}

/// FNV-1a digest of every returned waypoint's bits, per method.
fn digest(out: &PlanOutput) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for s in &out.samples {
        for p in &s.waypoints {
            for v in p {
                for b in v.to_bits().to_le_bytes() {
                    h ^= u64::from(b);
                    h = h.wrapping_mul(0x0100_0000_01b3);
                }
            }
        }
    }
    h
}

/// Determinism golden: a digest of the trajectories of a fixed case for each method.
/// A change in behaviour (schedule, step, noise order, projection, truncation) changes
/// it; update the constants only for an intended change and say why in the commit.
#[test]
fn determinism_golden() {
    let c = obstacle_ahead();
    let mut p = three_modes();
    let got: Vec<u64> = methods()
        .iter()
        .map(|m| digest(&plan(&mut p, &c, m, 8, &mut ChaCha8Rng::seed_from_u64(42)).unwrap()))
        .collect();
    println!("golden digests: {got:#018x?}");
    assert_eq!(got, GOLDEN);
}

const GOLDEN: [u64; 4] = [
    0xb507_5cc6_1ca8_4cff,
    0x8e3b_6184_54ed_0ac3,
    0xb7d7_400e_ffed_f86d,
    0xb507_b85c_618c_e15b,
];

/// An elevation map of `cfg` with 1-7 random rocks and pits (and, in 30 % of maps, 2 % of
/// the cells unknown).
fn rocks_and_pits(
    rng: &mut ChaCha8Rng,
    cfg: risk::elevation_map::ElevationMapConfig,
) -> risk::ElevationMap {
    use risk::elevation_map::{CellBelief, ElevationMap};
    let mut m = ElevationMap::new(cfg, 0.0, 0.0).unwrap();
    let rocks: Vec<([f64; 2], f64, f64)> = (0..rng.random_range(1..8))
        .map(|_| {
            let c = [rng.random_range(-2.8..2.8), rng.random_range(-2.8..2.8)];
            (c, rng.random_range(0.1..0.6), rng.random_range(-0.4..0.5))
        })
        .collect();
    let unknown = rng.random_bool(0.3);
    for iy in 0..m.cells() {
        for ix in 0..m.cells() {
            let p = m.cell_center(ix, iy);
            if unknown && rng.random_bool(0.02) {
                m.set_cell(ix, iy, None);
                continue;
            }
            let z = rocks
                .iter()
                .filter(|(c, r, _)| (p[0] - c[0]).hypot(p[1] - c[1]) <= *r)
                .map(|(_, _, h)| *h)
                .fold(0.0, |a: f64, h| if h.abs() > a.abs() { h } else { a });
            m.set_cell(
                ix,
                iy,
                Some(CellBelief {
                    mean: z as f32,
                    variance: 2.5e-5,
                }),
            );
        }
    }
    m
}

/// The guarantee with the real System 2 ([`risk::TrajectoryRisk`] on elevation
/// maps with random rocks and pits): every trajectory returned by projection and the
/// filter is safe whenever the start is.
#[test]
fn guarantee_holds_with_the_real_system_2() {
    use risk::elevation_map::ElevationMapConfig;
    use risk::{RiskMap, RiskParams, TrajectoryRisk};
    use vehicle::frame::Pose2;
    let mut rng = ChaCha8Rng::seed_from_u64(0x52);
    let cfg = ElevationMapConfig {
        cells: 60,
        ..ElevationMapConfig::default()
    };
    let (mut cases, mut skipped, mut projected) = (0usize, 0usize, 0usize);
    let mut risk = RiskMap::new(RiskParams::default()).unwrap();
    while cases < 150 {
        let m = rocks_and_pits(&mut rng, cfg);
        risk.update(&m);
        let gamma = rng.random_range(0.2..0.9f32);
        let yaw = rng.random_range(-3.0..3.0);
        let c = TrajectoryRisk::new(&risk, Pose2::new(0.0, 0.0, yaw), gamma);
        if !c.start_is_safe() {
            skipped += 1;
            continue;
        }
        cases += 1;
        let mut predictor = random_predictor(&mut rng);
        let seed = rng.random::<u64>();
        let n = rng.random_range(1..=6);
        let m = random_projection(&mut rng);
        let out = plan(
            &mut predictor,
            &c,
            &m,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        for s in &out.samples {
            assert!(
                c.c_risk(&s.waypoints) <= 0.0 && s.safe,
                "projection {m:?}: {s:?}"
            );
        }
        projected += usize::from(out.stats.unsafe_proposals > 0);
        let out = plan(
            &mut predictor,
            &c,
            &GuidanceMethod::Filter,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        )
        .unwrap();
        for s in &out.samples {
            assert!(c.c_risk(&s.waypoints) <= 0.0 && s.safe, "filter: {s:?}");
        }
    }
    assert!(projected > 30, "projected {projected}, skipped {skipped}");
}

/// `TrajectoryRisk` without its block decision: every method but `c_risk_bound`, which
/// falls back to the trait's default (the exact early-stopping decision).
struct WithoutBlocks<'a>(&'a risk::TrajectoryRisk<'a>);

impl RiskConstraint for WithoutBlocks<'_> {
    fn c_risk(&self, w: &[[f32; 2]]) -> f32 {
        self.0.c_risk(w)
    }
    fn c_risk_or_unsafe(&self, w: &[[f32; 2]]) -> f32 {
        self.0.c_risk_or_unsafe(w)
    }
    fn c_risk_smooth(&self, w: &[[f32; 2]], grad: &mut [[f32; 2]]) -> f32 {
        self.0.c_risk_smooth(w, grad)
    }
    fn first_unsafe(&self, w: &[[f32; 2]]) -> Option<usize> {
        self.0.first_unsafe(w)
    }
}

/// Projection with the block decision of its intermediate steps (`c_risk_bound`) plans
/// exactly what it plans with the exact decision everywhere: the same samples bit for
/// bit, the same values, the same interventions and the same work, on maps with random
/// rocks and pits at the planner's own size (100 x 100 cells) and at random settings.
#[test]
fn the_block_decision_plans_the_same_samples() {
    use risk::elevation_map::ElevationMapConfig;
    use risk::{RiskMap, RiskParams, TrajectoryRisk};
    use vehicle::frame::Pose2;
    let mut rng = ChaCha8Rng::seed_from_u64(0xb10c);
    let mut risk = RiskMap::new(RiskParams::default()).unwrap();
    let (mut cases, mut intervened) = (0usize, 0usize);
    while cases < 120 {
        let m = rocks_and_pits(&mut rng, ElevationMapConfig::default());
        risk.update(&m);
        let gamma = rng.random_range(0.2..0.9f32);
        let pose = Pose2::new(
            rng.random_range(-1.0..1.0),
            0.0,
            rng.random_range(-3.0..3.0),
        );
        let c = TrajectoryRisk::new(&risk, pose, gamma);
        if !c.start_is_safe() {
            continue;
        }
        cases += 1;
        let mut predictor = random_predictor(&mut rng);
        let seed = rng.random::<u64>();
        let n = rng.random_range(1..=12);
        let method = random_projection(&mut rng);
        let fast = plan(
            &mut predictor,
            &c,
            &method,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        );
        let exact = WithoutBlocks(&c);
        let plain = plan(
            &mut predictor,
            &exact,
            &method,
            n,
            &mut ChaCha8Rng::seed_from_u64(seed),
        );
        let (fast, plain) = (fast.unwrap(), plain.unwrap());
        assert_eq!(fast.samples.len(), plain.samples.len());
        for (a, b) in fast.samples.iter().zip(&plain.samples) {
            let bits = |s: &Sample| {
                s.waypoints
                    .iter()
                    .flat_map(|p| [p[0].to_bits(), p[1].to_bits()])
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(a), bits(b), "{method:?}");
            assert_eq!(a.c_risk.to_bits(), b.c_risk.to_bits());
            assert_eq!(
                (a.safe, a.interventions, a.stationary),
                (b.safe, b.interventions, b.stationary)
            );
        }
        let work = |s: &PlanStats| {
            (
                s.unsafe_proposals,
                s.rejections,
                s.previous_projections,
                s.small_action_projections,
                s.risk_evaluations,
                s.budget_exhausted,
            )
        };
        assert_eq!(work(&fast.stats), work(&plain.stats));
        intervened += usize::from(fast.stats.unsafe_proposals > 0);
    }
    assert!(intervened > 30, "intervened {intervened}");
}
/// The same three facts at the planner's own `T = 10` with its default thresholds
/// (`t2 = 6`, `t1 = 3`).
#[test]
fn one_d_example_facts_hold_at_the_planners_t10() {
    let ex = Example1d {
        steps: 10,
        ..Example1d::default()
    };
    let occ = |m: GuidanceMethod| ex.occupancy(&ex.run(&m, 1).unwrap());
    let vanilla = occ(GuidanceMethod::None);
    let low = occ(GuidanceMethod::Classifier { eta: 0.2 });
    let high = occ(GuidanceMethod::Classifier { eta: 10.0 });
    let proj = occ(GuidanceMethod::projection_default());
    println!(
        "T=10: vanilla {vanilla:?}\n      eta 0.2 {low:?}\n      eta 10 {high:?}\n      projection {proj:?}"
    );
    assert!(low.unsafe_fraction > 0.02, "{low:?}");
    assert!(
        vanilla.right_mode > 0.3 && high.right_mode < 0.03,
        "{high:?}"
    );
    assert_eq!(proj.unsafe_fraction, 0.0);
    assert!(proj.left_mode > 0.4 && proj.right_mode > 0.15, "{proj:?}");
}

mod settings {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(128))]

        /// Any projection setting is either refused by `validate()` or gives a plan whose
        /// work is within the documented bound and whose samples are safe.
        #[test]
        fn projection_settings_are_refused_or_bounded(
            t1 in 0usize..14,
            t2 in 0usize..14,
            a_bits in any::<u32>(),
            a_plain in 0.0f32..1.5,
            use_bits in any::<bool>(),
            r in 0u32..1_100,
            i in 0u32..1_100,
            seed in any::<u64>(),
        ) {
            let a = if use_bits { f32::from_bits(a_bits) } else { a_plain };
            let m = GuidanceMethod::Projection { t1, t2, a, max_rejections: r, max_projection_iters: i };
            let valid = m.validate(10).is_ok();
            prop_assert_eq!(
                valid,
                a.is_finite() && a > 0.0 && a <= 1.0 && t1 <= t2 && t2 <= 10
                    && r <= 1000 && (1..=1000).contains(&i)
            );
            let c = obstacle_ahead();
            let mut p = three_modes();
            let out = plan(&mut p, &c, &m, 2, &mut ChaCha8Rng::seed_from_u64(seed));
            if valid {
                let out = out.unwrap();
                prop_assert!(out.samples.iter().all(|s| s.safe && c.c_risk(&s.waypoints) <= 0.0));
                let bound = 1 + 2 * 10 * (1 + r as usize + 2 * i as usize);
                prop_assert!(out.stats.risk_evaluations <= bound);
            } else {
                prop_assert!(matches!(out, Err(PlanError::Config(_))));
            }
        }

        /// Any classifier weight is refused unless finite and in [0, 1e6].
        #[test]
        fn classifier_eta_is_refused_unless_finite(bits in any::<u32>()) {
            let eta = f32::from_bits(bits);
            let ok = GuidanceMethod::Classifier { eta }.validate(10).is_ok();
            prop_assert_eq!(ok, eta.is_finite() && (0.0..=1.0e6).contains(&eta));
        }
    }
}

#[test]
fn fewer_denoising_steps_call_the_model_once_per_step_and_keep_the_guarantee() {
    let c = obstacle_ahead();
    for m in methods() {
        // All T steps: the plain sampler, exactly.
        let mut p = instrumented();
        let full = plan(&mut p, &c, &m, 16, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        let same = plan_steps(&mut p, &c, &m, 16, 10, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
        assert_eq!(full.samples, same.samples, "{}", m.name());
        for steps in [5usize, 3, 2, 1] {
            let mut p = instrumented();
            let out =
                plan_steps(&mut p, &c, &m, 16, steps, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
            assert_eq!(p.calls, steps, "{}: one model call per step", m.name());
            assert_eq!(out.stats.steps, steps);
            assert_ne!(out.samples, full.samples, "{} at {steps} steps", m.name());
        }
        for bad in [0usize, 11] {
            let err = plan_steps(&mut p, &c, &m, 4, bad, &mut ChaCha8Rng::seed_from_u64(3))
                .unwrap_err()
                .to_string();
            assert!(err.contains("denoising steps must be in 1..=10"), "{err}");
        }
    }
    // Projection's guarantee does not depend on the number of steps.
    let mut rng = ChaCha8Rng::seed_from_u64(0x57e9);
    let mut cases = 0;
    while cases < 2_000 {
        let constraint = random_constraint(&mut rng);
        if !constraint.start_is_safe() {
            continue;
        }
        cases += 1;
        let mut predictor = random_predictor(&mut rng);
        let steps = [5usize, 3, 2, 1][cases % 4];
        let m = random_projection(&mut rng);
        let out = plan_steps(
            &mut predictor,
            constraint.as_ref(),
            &m,
            3,
            steps,
            &mut ChaCha8Rng::seed_from_u64(rng.random()),
        )
        .unwrap();
        for s in &out.samples {
            let c = constraint.c_risk(&s.waypoints);
            assert!(
                c <= 0.0 && s.safe,
                "case {cases}, {steps} steps: c_risk {c}"
            );
        }
    }
}
