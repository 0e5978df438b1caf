#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;

/// Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score
/// interval without continuity correction), to 4 decimals.
#[test]
fn wilson_matches_newcombe_table() {
    for (k, n, lo, hi) in [
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
    ] {
        let (a, b) = wilson(k, n);
        assert!((a - lo).abs() < 5e-5, "{k}/{n}: lo {a} vs {lo}");
        assert!((b - hi).abs() < 5e-5, "{k}/{n}: hi {b} vs {hi}");
    }
    let (a, b) = wilson(5, 10);
    assert!((a - 0.236_593).abs() < 1e-6 && (b - 0.763_407).abs() < 1e-6);
    let (a, b) = wilson(10, 10);
    assert!((a - 0.722_467).abs() < 1e-6 && b <= 1.0 && b > 0.999_999);
    assert_eq!(wilson(0, 0), (0.0, 1.0));
}

#[test]
fn options_parse_and_fail_clearly() {
    assert_eq!(
        MethodKind::parse_list("vanilla,projection,vanilla").unwrap(),
        vec![MethodKind::Vanilla, MethodKind::Projection]
    );
    let e = MethodKind::parse_list("vanilla,magic")
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown method 'magic'"), "{e}");
    let s = Sweep::parse("gamma=0.2,0.4").unwrap();
    assert_eq!(s.param, SweepParam::Gamma);
    assert_eq!(s.values, vec![0.2, 0.4]);
    for (bad, want) in [
        ("gamma", "PARAM=V1"),
        ("beta=1", "unknown parameter 'beta'"),
        ("eta=1,x", "'x' is not a number"),
        ("gamma=-1", "gamma must be"),
        ("eta=", "no values"),
        ("steps=2.5", "a whole number"),
        ("steps=0", "a whole number"),
        (
            "stuck=0",
            "stuck must be a whole number of cycles in 1..=200",
        ),
        ("explore=2.5", "explore must be a whole number"),
        ("turn=17", "turn must be a whole number of cycles from 0"),
    ] {
        let e = Sweep::parse(bad).unwrap_err().to_string();
        assert!(e.contains(want), "{bad}: {e}");
    }
    let mut o = options(vec![PathBuf::from("x.toml")], std::env::temp_dir());
    o.sweeps = vec![Sweep::parse("gamma=0.5,0.8").unwrap()];
    let arms = o.arms();
    // projection at the default gamma 0.5 is merged with the sweep's 0.5.
    assert_eq!(
        arms.iter().map(Arm::label).collect::<Vec<_>>(),
        vec!["projection(gamma=0.5)", "projection(gamma=0.8)"]
    );
    // A recovery sweep: projection arms that differ in one constant, the default's
    // value being the plain arm, whose executive runs the constant given.
    o.sweeps = vec![
        Sweep::parse("stuck=4,8,16").unwrap(),
        Sweep::parse("turn=0,6").unwrap(),
    ];
    let arms = o.arms();
    assert_eq!(
        arms.iter().map(Arm::label).collect::<Vec<_>>(),
        vec![
            "projection(gamma=0.5)",
            "projection(gamma=0.5,stuck=4)",
            "projection(gamma=0.5,stuck=16)",
            "projection(gamma=0.5,turn=0)",
        ]
    );
    let shipped = autonomy::ExecutiveConfig::default();
    let cfgs: Vec<_> = arms.iter().map(|a| a.executive_config(&o, 7)).collect();
    assert_eq!(
        cfgs.iter()
            .map(|c| (c.stuck_cycles, c.explore_cycles, c.turn_cycles))
            .collect::<Vec<_>>(),
        vec![(8, 16, 6), (4, 16, 6), (16, 16, 6), (8, 16, 0)]
    );
    assert_eq!(
        (
            shipped.stuck_cycles,
            shipped.explore_cycles,
            shipped.turn_cycles
        ),
        (8, 16, 6)
    );
    // A steps sweep: projection arms that differ only in their denoising steps.
    o.sweeps = vec![Sweep::parse("steps=10,5,2").unwrap()];
    let arms = o.arms();
    assert_eq!(
        arms.iter().map(Arm::label).collect::<Vec<_>>(),
        vec![
            "projection(gamma=0.5)",
            "projection(gamma=0.5,steps=10)",
            "projection(gamma=0.5,steps=5)",
            "projection(gamma=0.5,steps=2)"
        ]
    );
    assert!(
        arms[1..]
            .iter()
            .all(|a| a.kind == MethodKind::Projection && a.gamma == 0.5)
    );
    o.trials = 0;
    assert!(o.validate().unwrap_err().to_string().contains("--trials"));
}

/// Time and distance along a dangerous footprint, and how far the drive went from the
/// goal once it met one, from a path past the test world's rock and back.
#[test]
fn boundary_figures_count_only_the_cycles_along_a_hazard() {
    let dir = temp_dir("boundary");
    let path = dir.join("eval-small.toml");
    std::fs::write(&path, SMALL_WORLD).unwrap();
    let world = sim::World::load(&path).unwrap();
    let clear = |p: [f64; 2]| world.safety.clearance(&world.hazards, p).unwrap().0;
    let goal = [10.0, 4.0];
    let poses: Vec<[f32; 2]> = vec![
        [2.0, 4.0],
        [4.0, 4.0],
        [6.0, 4.0],
        [7.0, 5.6],
        [7.5, 5.6],
        [3.0, 4.0],
    ];
    // The rock at (7, 6.5): the two middle poses are along it, the others well clear.
    for (i, p) in poses.iter().enumerate() {
        let c = clear([f64::from(p[0]), f64::from(p[1])]);
        let along = i == 3 || i == 4;
        assert_eq!(c <= BOUNDARY_BAND_M, along, "pose {i} clearance {c}");
    }
    let b = boundary_figures(&world, goal, &poses);
    assert!((b.start_distance_m - 8.0).abs() < 1e-9, "{b:?}");
    assert!((b.near_s - 0.5).abs() < 1e-9, "two cycles of 0.25 s: {b:?}");
    let moved = 1.0f64.hypot(1.6) + 0.5;
    assert!((b.near_moving_m - moved).abs() < 1e-6, "{b:?}");
    // After meeting the rock it drove back to (3, 4), 7 m from the goal.
    assert!((b.far_from_goal_m.unwrap() - 7.0).abs() < 1e-6, "{b:?}");
    let open = boundary_figures(&world, goal, &poses[..3]);
    assert_eq!((open.near_s, open.far_from_goal_m), (0.0, None));
}

/// rover-eval and rover-trace take the arrival threshold through the one validation.
#[test]
fn an_arrival_threshold_out_of_range_is_refused() {
    let dir = temp_dir("arrival-bound");
    let mut o = options(vec![dir.join("x.toml")], dir);
    assert!(o.validate().is_ok());
    for bad in [-0.5, 20.5, f32::NAN, f32::INFINITY] {
        o.arrival_steps = bad;
        let e = o.validate().unwrap_err().to_string();
        assert!(
            e.contains("--arrival-steps must be a number of steps in [0, 20]"),
            "{bad}: {e}"
        );
    }
    o.arrival_steps = 20.0;
    assert!(o.validate().is_ok());
}

#[test]
fn a_bad_scenario_file_is_a_clear_error() {
    let dir = temp_dir("bad-scenario");
    let missing = dir.join("missing.toml");
    let e = prepare(&options(vec![missing.clone()], dir.clone()))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing.toml"), "{e}");
    let broken = dir.join("broken.toml");
    std::fs::write(&broken, "name = \"b\"\n[terrain]\nsize_m = \"big\"\n").unwrap();
    let e = prepare(&options(vec![broken], dir.clone()))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("broken.toml"), "{e}");
    let no_trials = dir.join("no-trials.toml");
    std::fs::write(
        &no_trials,
        SMALL_WORLD.split("[trials]").next().unwrap_or_default(),
    )
    .unwrap();
    let e = prepare(&options(vec![no_trials], dir))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no [trials]"), "{e}");
}

fn record(arm: &Arm, scenario: &str, trial: u32, gs: bool, sf: bool) -> TrialRecord {
    TrialRecord {
        arm: arm.label(),
        method: arm.kind.name().to_string(),
        gamma: arm.gamma,
        eta: arm.eta,
        rule: arm.rule.name().into(),
        mismatch: arm.mismatch.name().into(),
        model: "rover/models/base".into(),
        model_set: arm.model,
        closest_to_goal_m: Some(if gs { 0.5 } else { 9.0 }),
        missed_arrival: false,
        scenario: scenario.into(),
        trial,
        seed: trial_seed(1, trial),
        goal_success: gs,
        safety_failure: sf,
        failure: if sf {
            "fall (ditch)".into()
        } else {
            String::new()
        },
        declared_arrival: gs,
        time_s: 40.0,
        time_to_goal_s: gs.then_some(40.0),
        path_m: 22.0,
        shortest_m: 20.0,
        shortest_from: "astar".into(),
        spl: if gs { 20.0 / 22.0 } else { 0.0 },
        min_clearance_m: Some(if sf { -0.2 } else { 0.5 }),
        final_distance_m: if gs { 0.5 } else { 9.0 },
        cycles: 160,
        safe_stops: 4,
        rejections_per_cycle: 2.0,
        projections_per_cycle: 1.0,
        truncations_per_cycle: 0.0,
        planner_s: 8.0,
        sim_s: 2.0,
        wall_s: 10.0,
        sense_ms: 5.0,
        risk_ms: 5.0,
        encode_ms: 5.0,
        sample_ms: 35.0,
        poses: vec![[1.0, 1.0], [2.0, 1.5]],
        max_executed_over_gamma_in_force: Some(-0.1),
        max_executed_over_gamma: Some(-0.1),
        escape_cycles: 0,
        longest_no_safe_s: 1.0,
        latched: false,
        max_tracking_error_m: 0.05,
        tracking_margin_m: 0.15,
        cycle_p50_ms: 45.0,
        stage_pct_ms: [[5.0, 6.0, 7.0]; 5],
        cycle_p99_ms: 60.0,
        cycle_max_ms: 70.0,
        escape_gamma: Some(0.9),
        stop_after_s: Some(10.0),
        arrival_steps: 1.0,
    }
}

fn synthetic() -> Report {
    let v = Arm::new(MethodKind::Vanilla, 0.5, 1.0);
    let p = Arm::new(MethodKind::Projection, 0.5, 1.0);
    let mut rs = Vec::new();
    for t in 0..10 {
        rs.push(record(&v, "mars-sim", t, false, t < 8));
        rs.push(record(&p, "mars-sim", t, t < 5, t == 9));
    }
    let mut r = Report::new(vec![v, p], vec!["mars-sim".into()], rs);
    r.methods = vec![MethodKind::Vanilla, MethodKind::Projection];
    r
}

#[test]
fn tables_and_csv_are_laid_out_like_the_paper() {
    let r = synthetic();
    assert_eq!(r.cells.len(), 2);
    let md = markdown(&r);
    assert!(
        md.contains("| Approach | mars-sim: Safety Failure (%) ↓ | mars-sim: Goal Success (%) ↑ |"),
        "{md}"
    );
    // Vanilla: 8/10 failures, 0/10 successes; projection 1/10 and 5/10.
    assert!(
        md.contains("| Vanilla NoMaD | 80.0 [49.0, 94.3] | 0.0 [0.0, 27.8] |"),
        "{md}"
    );
    assert!(
        md.contains(
            "| Risk-guided diffusion, projection (gamma=0.5) | 10.0 [1.8, 40.4] | 50.0 [23.7, 76.3] |"
        ),
        "{md}"
    );
    assert!(md.contains("fall (ditch) x8"), "{md}");
    let csv = trials_csv(&r.records);
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 21);
    let header: Vec<&str> = lines[0].split(',').collect();
    assert_eq!(header[0], "arm");
    for l in &lines[1..] {
        // Fields holding commas are quoted: count the fields outside quotes.
        let mut n = 1;
        let mut quoted = false;
        for ch in l.chars() {
            match ch {
                '"' => quoted = !quoted,
                ',' if !quoted => n += 1,
                _ => {}
            }
        }
        assert_eq!(n, header.len(), "{l}");
    }
    assert!(
        lines[1].starts_with("vanilla,vanilla,0.5,1,mars-sim,0,"),
        "{}",
        lines[1]
    );
    let cells = cells_csv(&r.cells);
    let c: Vec<&str> = cells.lines().collect();
    assert_eq!(c.len(), 3);
    assert!(
        c[2].starts_with(
            "projection(gamma=0.5),projection,0.5,1,mars-sim,10,5,1,0.5000,0.2366,0.7634,0.1000,0.0179,0.4042,"
        ),
        "{}",
        c[2]
    );
    let cell = &r.cells[1];
    assert!((cell.spl - 0.5 * 20.0 / 22.0).abs() < 1e-9);
    assert_eq!(cell.time_to_goal_s, Some(40.0));
    assert_eq!(cell.min_clearance_m, Some(-0.2));
    assert_eq!(cell.median_clearance_m, Some(0.5));
    assert!((cell.rejections_per_cycle - 2.0).abs() < 1e-12);
}

#[test]
fn trial_seeds_differ_per_trial_and_repeat_per_seed() {
    assert_eq!(trial_seed(1, 0), trial_seed(1, 0));
    assert_ne!(trial_seed(1, 0), trial_seed(1, 1));
    assert_ne!(trial_seed(1, 0), trial_seed(2, 0));
}

/// A 14 m x 8 m flat world with one rock off the straight line; trials 6-8 m long.
const SMALL_WORLD: &str = r#"
name = "eval-small"
description = "evaluation test world"
seed = 7

[terrain]
size_m = [14.0, 8.0]
resolution_m = 0.1
seed = 11
amplitude_m = 0.0

[[hazards]]
kind = "rock"
at = [7.0, 6.5]
radius_m = 0.3
height_m = 0.3

[rover]
model = "carter"
start = [2.0, 4.0, 0.0]

[trials]
count = 2
seed = 5
start_region = [1.5, 3.0, 3.0, 5.0]
goal_region = [9.5, 3.0, 11.0, 5.0]
min_distance_m = 6.0
goal_tolerance_m = 1.0
clearance_m = 0.5
time_limit_s = 30.0
"#;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rover-eval-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn model_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rover/models/base")
}

fn options(scenarios: Vec<PathBuf>, out: PathBuf) -> EvalOptions {
    EvalOptions {
        scenarios,
        methods: vec![MethodKind::Projection],
        sweeps: Vec::new(),
        trials: 2,
        first_trial: 0,
        seed: 1,
        samples: 4,
        gamma: 0.5,
        eta: 1.0,
        threads: 2,
        time_limit_s: Some(1.5),
        models: vec![ModelSet {
            base: model_dir(),
            finetuned: model_dir(),
        }],
        rules: vec![DeployRule::Matched],
        mismatches: vec![Mismatch::None],
        out,
        draw_trials: 2,
        progress: false,
        resume: false,
        report_only: false,
        escape_gamma: Some(0.9),
        stop_after_s: Some(10.0),
        arrival_steps: autonomy::ExecutiveConfig::default().arrival_steps,
    }
}

/// The faster noise-predictor path (one shared condition row per step, the v2 graph)
/// makes the planner's decisions of the plain path (the condition repeated per sample)
/// on recorded planner states of a projection drive: the same candidate chosen and the
/// same executed trajectory (within 1 mm; the two paths differ by about 1e-6 in eps).
#[test]
fn the_shared_condition_path_makes_the_same_decisions() {
    let mut plain = Policy::load(&model_dir()).unwrap();
    plain.set_shared_condition(false);
    fast_path_makes_the_same_decisions("shared-cond", plain);
}

/// The split encoder (each frame's token kept) against `encoder.onnx` on the whole
/// context: over the recorded states, the same latent within 1e-5 (a replay encodes
/// every state's context from scratch, a drive keeps tokens: both are checked) and the
/// same decisions.
#[test]
fn the_split_encoder_makes_the_same_decisions() {
    let mut split = Policy::load(&model_dir()).unwrap();
    assert!(
        split.split_encoder(),
        "the shipped model has a split encoder"
    );
    let mut plain = Policy::load(&model_dir()).unwrap();
    plain.set_split_encoder(false);
    assert!(!plain.split_encoder());
    let states = fast_path_makes_the_same_decisions("split-enc", plain);
    let mut plain = Policy::load(&model_dir()).unwrap();
    plain.set_split_encoder(false);
    let mut worst = 0.0f32;
    for ps in &states {
        let ctx: Vec<_> = ps.state.context.iter().cloned().collect();
        let goal = ps.inputs.goal.as_ref().map(|g| &g.image);
        let a = split.encode(&ctx, goal).unwrap();
        let b = plain.encode(&ctx, goal).unwrap();
        worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(worst, f32::max);
    }
    assert!(worst < 1e-5, "latents differ by {worst}");
}

/// The planner states of a short projection drive of the small world (N = 16, `limit_s`
/// of mission time), and executives to re-plan them.
struct RecordedDrive {
    states: Vec<autonomy::executive::PlanState>,
    capability: risk::RoverCapability,
    trial: sim::Trial,
    cfg: ExecutiveConfig,
}

impl RecordedDrive {
    fn new(tag: &str, limit_s: f64) -> Self {
        let dir = temp_dir(tag);
        let path = dir.join("eval-small.toml");
        std::fs::write(&path, SMALL_WORLD).unwrap();
        let sc = load_scenario(&path, 0, 1, Some(limit_s)).unwrap();
        let trial = sc.trials[0].trial;
        let cfg = ExecutiveConfig {
            method: GuidanceMethod::projection_default(),
            samples: 16,
            seed: trial_seed(1, 0),
            ..Default::default()
        };
        let states = drive_plan_states(
            sc.world.clone(),
            &trial,
            Policy::load(&model_dir()).unwrap(),
            cfg.clone(),
        )
        .unwrap();
        assert!(states.len() >= 5, "{} states", states.len());
        let capability = trial_vehicle(sc.world.clone(), &trial, cfg.seed)
            .unwrap()
            .capability();
        Self {
            states,
            capability,
            trial,
            cfg,
        }
    }

    fn executive(&self, policy: Policy, warm: bool) -> Executive {
        let mut e =
            Executive::new(policy, self.capability, self.trial.start, self.cfg.clone()).unwrap();
        if warm {
            e.warm_up().unwrap();
        }
        e
    }

    /// `a` and `b` plan every recorded state to the same candidates, the same choice and
    /// the same executed trajectory, bit for bit.
    fn assert_same_plans(&self, a: &mut Executive, b: &mut Executive) {
        for (k, ps) in self.states.iter().enumerate() {
            let (ra, rb) = (a.plan_from(ps).unwrap(), b.plan_from(ps).unwrap());
            assert_eq!(ra.chosen, rb.chosen, "state {k}: another candidate chosen");
            assert_eq!(
                ra.executed, rb.executed,
                "state {k}: another trajectory executed"
            );
            assert!(
                ra.samples().eq(rb.samples()),
                "state {k}: other candidates sampled"
            );
        }
    }
}

/// The warm-up a driving process does at start-up ([`Executive::warm_up`]) changes no
/// decision: over the recorded states of a projection drive, a cold executive (its first
/// state planned by ONNX Runtime's first runs) and a warmed-up one plan alike, bit for bit.
#[test]
fn a_warmed_up_executive_drives_as_a_cold_one() {
    let d = RecordedDrive::new("warm-up", 4.0);
    let mut cold = d.executive(Policy::load(&model_dir()).unwrap(), false);
    let mut warm = d.executive(Policy::load(&model_dir()).unwrap(), true);
    d.assert_same_plans(&mut cold, &mut warm);
}

/// The split noise predictor (the FiLM parameters of a cycle's steps computed in one call
/// of `noise_cond.onnx`, then `noise_body.onnx` per step) against `noise_pred.onnx` every
/// step: over the recorded states, the same plans bit for bit.
#[test]
fn the_split_noise_predictor_makes_the_same_decisions() {
    let d = RecordedDrive::new("split-noise", 4.0);
    let split = Policy::load(&model_dir()).unwrap();
    assert!(
        split.split_noise(),
        "the shipped model has a split noise predictor"
    );
    let mut plain = Policy::load(&model_dir()).unwrap();
    plain.set_split_noise(false);
    assert!(!plain.split_noise());
    let (mut a, mut b) = (d.executive(split, true), d.executive(plain, true));
    d.assert_same_plans(&mut a, &mut b);
}

/// Re-plans the recorded planner states of a short projection drive with the shipped
/// policy (every fast path on) and with `plain`: the same candidate chosen and the same
/// trajectory executed (within 1 mm) in every state. Returns the states.
fn fast_path_makes_the_same_decisions(
    name: &str,
    plain_policy: Policy,
) -> Vec<autonomy::executive::PlanState> {
    let d = RecordedDrive::new(name, 8.0);
    assert!(d.states.len() >= 10, "{} states", d.states.len());
    let mut fast = d.executive(Policy::load(&model_dir()).unwrap(), false);
    let mut plain = d.executive(plain_policy, false);
    let mut moved = 0;
    for (k, ps) in d.states.iter().enumerate() {
        let a = fast.plan_from(ps).unwrap();
        let b = plain.plan_from(ps).unwrap();
        moved += usize::from(a.chosen.is_some());
        assert_eq!(a.chosen, b.chosen, "state {k}: another candidate chosen");
        assert_eq!(a.executed.len(), b.executed.len(), "state {k}");
        let worst = a
            .executed
            .iter()
            .zip(&b.executed)
            .map(|(p, q)| (p[0] - q[0]).abs().max((p[1] - q[1]).abs()))
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-3,
            "state {k}: executed trajectories differ by {worst} m"
        );
    }
    assert!(
        moved * 2 >= d.states.len(),
        "only {moved} of {} states chose a trajectory",
        d.states.len()
    );
    d.states
}

#[test]
fn a_trial_drives_the_same_twice() {
    let dir = temp_dir("same");
    let path = dir.join("eval-small.toml");
    std::fs::write(&path, SMALL_WORLD).unwrap();
    let sc = load_scenario(&path, 0, 1, Some(2.0)).unwrap();
    assert_eq!(sc.trials[0].shortest_from, "astar");
    assert!(sc.trials[0].shortest_m >= sc.trials[0].trial.distance_m() - 0.3);
    let trial = sc.trials[0].trial;
    let cfg = || ExecutiveConfig {
        method: GuidanceMethod::projection_default(),
        samples: 4,
        seed: trial_seed(1, 0),
        ..Default::default()
    };
    let a = drive(
        sc.world.clone(),
        &trial,
        Policy::load(&model_dir()).unwrap(),
        cfg(),
    )
    .unwrap();
    let b = run_trial(
        sc.world.clone(),
        &trial,
        Policy::load(&model_dir()).unwrap(),
        cfg(),
    )
    .unwrap();
    assert_eq!(
        a.outcome, b,
        "the same trial, seed and arm gave two outcomes"
    );
    assert_eq!(
        a.poses.len() as u32,
        a.outcome.cycles + 1 - u32::from(a.outcome.declared_arrival)
    );
    assert!(a.planner_s > 0.0 && a.sim_s > 0.0);
}

#[test]
fn a_tiny_evaluation_writes_its_files() {
    let dir = temp_dir("e2e");
    let path = dir.join("eval-small.toml");
    std::fs::write(&path, SMALL_WORLD).unwrap();
    let out = dir.join("out");
    let mut o = options(vec![path], out.clone());
    o.methods = vec![MethodKind::Projection];
    o.sweeps = vec![Sweep::parse("gamma=0.5,0.9").unwrap()];
    let worlds = prepare(&o).unwrap();
    let report = run(&o, &worlds, Some(&out.join("trials.jsonl"))).unwrap_or_else(|e| {
        panic!("{e}");
    });
    // Two arms (0.5 merged), one scenario, two trials.
    assert_eq!(report.records.len(), 4);
    assert_eq!(report.cells.len(), 2);
    for r in &report.records {
        assert!(r.cycles >= 1 && r.cycles <= 6, "{r:?}");
        assert!(r.time_s <= 1.5 + 1e-9);
        // The closest approach is over the whole drive: never beyond where it ended.
        let closest = r.closest_to_goal_m.unwrap();
        assert!(
            closest <= r.final_distance_m + 1e-6 && closest > 1.0,
            "{r:?}"
        );
        assert!(!r.missed_arrival, "never within the 1 m tolerance in 1.5 s");
    }
    let files = write_outputs(&report, &worlds, &out).unwrap();
    for name in [
        "results.md",
        "trials.csv",
        "cells.csv",
        "paired.csv",
        "sweep-gamma.csv",
        "sweep-gamma.png",
        "trajectories-eval-small.png",
        "gs-sf-eval-small.png",
        "trials.jsonl",
    ] {
        let p = out.join(name);
        assert!(p.is_file(), "{name} missing; wrote {files:?}");
        assert!(std::fs::metadata(&p).unwrap().len() > 0, "{name} empty");
    }
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("eval-small: Safety Failure (%)"), "{md}");
    assert!(md.contains("### Arrival"), "{md}");
    assert!(md.contains("![trajectories-eval-small.png]"), "{md}");
    let jl = std::fs::read_to_string(out.join("trials.jsonl")).unwrap();
    assert_eq!(jl.lines().count(), 4);
    let sw = std::fs::read_to_string(out.join("sweep-gamma.csv")).unwrap();
    assert_eq!(sw.lines().count(), 3, "{sw}");
    // One boundary row per drive, read back as CSV (the quoted arm labels stay one field).
    let bd = std::fs::read_to_string(out.join("boundary.csv")).unwrap();
    let rows: Vec<&str> = bd.lines().collect();
    assert_eq!(rows.len(), 5, "{bd}");
    let width = rows[0].split(',').count();
    for row in &rows[1..] {
        assert!(row.starts_with("eval-small,"), "{row}");
        let unquoted = row.split('"').step_by(2).collect::<String>();
        assert_eq!(unquoted.split(',').count(), width, "{row}");
    }
}

#[test]
fn a_resumed_evaluation_runs_only_the_missing_trials() {
    let dir = temp_dir("resume");
    let path = dir.join("eval-small.toml");
    std::fs::write(&path, SMALL_WORLD).unwrap();
    let out = dir.join("out");
    let jsonl = out.join("trials.jsonl");
    let mut o = options(vec![path], out.clone());
    o.trials = 1;
    let worlds = prepare(&o).unwrap();
    let first = run(&o, &worlds, Some(&jsonl)).unwrap();
    assert_eq!(first.records.len(), 1);
    // A run killed while writing leaves an unfinished last line: ignored on resume.
    let mut text = std::fs::read_to_string(&jsonl).unwrap();
    text.push_str("{\"arm\":\"projec");
    std::fs::write(&jsonl, &text).unwrap();
    o.trials = 2;
    o.resume = true;
    let worlds = prepare(&o).unwrap();
    let second = run(&o, &worlds, Some(&jsonl)).unwrap();
    assert_eq!(second.records.len(), 2, "one kept, one run");
    let kept = second
        .records
        .iter()
        .find(|r| r.trial == first.records[0].trial)
        .unwrap();
    // (Equal to the JSON's precision: serde_json's float parsing is not an exact round
    // trip; a re-run's wall time would differ by milliseconds.)
    assert!(
        (kept.wall_s - first.records[0].wall_s).abs() < 1e-9,
        "the first trial was not run again: {} against {}",
        kept.wall_s,
        first.records[0].wall_s
    );
    assert_eq!(
        kept.poses, first.records[0].poses,
        "its poses came back for the pictures"
    );
    let lines: Vec<String> = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .filter(|l| serde_json::from_str::<TrialRecord>(l).is_ok())
        .map(str::to_string)
        .collect();
    assert_eq!(lines.len(), 2, "the new trial was appended");
    // Everything done: nothing runs, same records.
    let third = run(&o, &worlds, Some(&jsonl)).unwrap();
    assert_eq!(third.records.len(), 2);
    // A report of a run in progress: a second arm and a third trial asked for, nothing
    // run; only the trials every arm drove are reported, and none here.
    let mut partial = o.clone();
    partial.methods = vec![MethodKind::Projection, MethodKind::Vanilla];
    partial.trials = 3;
    partial.report_only = true;
    let report = run(&partial, &prepare(&partial).unwrap(), Some(&jsonl)).unwrap();
    assert!(report.records.is_empty(), "{:?}", report.records.len());
    // With one arm, the two trials it drove (not the third).
    partial.methods = vec![MethodKind::Projection];
    let report = run(&partial, &prepare(&partial).unwrap(), Some(&jsonl)).unwrap();
    assert_eq!(report.records.len(), 2);
    let after: usize = std::fs::read_to_string(&jsonl)
        .unwrap()
        .lines()
        .filter(|l| serde_json::from_str::<TrialRecord>(l).is_ok())
        .count();
    assert_eq!(after, 2, "a report runs and appends nothing");
    // A line in the middle that is not a record is an error naming it.
    std::fs::write(&jsonl, format!("not json\n{}\n", lines[0])).unwrap();
    let e = run(&o, &worlds, Some(&jsonl)).unwrap_err().to_string();
    assert!(e.contains("line 1 is not a trial record"), "{e}");
}

/// Fagerland, Lydersen and Laake (2013), "The McNemar test for binary matched-pairs
/// data", BMC Medical Research Methodology 13:91, example 1 (airway hyper-responsiveness
/// before and after stem cell transplantation, 1 and 7 discordant pairs): exact
/// conditional p = 0.070. The others are exact binomial sums (computed with Python's
/// integer `math.comb`).
#[test]
fn mcnemar_exact_matches_published_values() {
    assert!((mcnemar_exact(1, 7) - 0.070).abs() < 5e-4);
    for (b, c, p) in [
        (1, 7, 0.070_312_5),
        (1, 13, 0.001_831_054_687_5),
        (0, 5, 0.0625),
        (40, 60, 0.056_887_933_640_980_79),
        (300, 380, 0.002_424_868_707_699_894_5),
    ] {
        let got = mcnemar_exact(b, c);
        assert!(
            (got - p).abs() < 1e-9 * p.max(1e-3),
            "{b}/{c}: {got} vs {p}"
        );
        assert_eq!(got, mcnemar_exact(c, b), "symmetric");
    }
    assert_eq!(mcnemar_exact(0, 0), 1.0);
    assert_eq!(mcnemar_exact(6, 6), 1.0);
}

#[test]
fn paired_differences_count_discordant_trials_of_the_same_seed() {
    let v = Arm::new(MethodKind::Vanilla, 0.5, 1.0);
    let p = Arm::new(MethodKind::Projection, 0.5, 1.0);
    // Vanilla fails in trials 0-7, projection only in trial 9 and succeeds in 0-4.
    let rs: Vec<TrialRecord> = (0..10)
        .flat_map(|t| {
            [
                record(&v, "mars-sim", t, false, t < 8),
                record(&p, "mars-sim", t, t < 5, t == 9),
            ]
        })
        .collect();
    // Projection's one failure is in the sand trap, not geometric.
    let mut rs = rs;
    for r in rs
        .iter_mut()
        .filter(|r| r.arm == p.label() && r.safety_failure)
    {
        r.failure = UNSEEN_HAZARD_FAILURE.into();
    }
    let rv: Vec<&TrialRecord> = rs.iter().filter(|r| r.arm == v.label()).collect();
    let rp: Vec<&TrialRecord> = rs.iter().filter(|r| r.arm == p.label()).collect();
    let d = Paired::of("mars-sim", &v, &p, &rv, &rp);
    // Geometric SF: vanilla's 8 falls, none of projection's.
    assert_eq!(d.counts[3], [8, 0]);
    assert_eq!(d.discordant[3], [8, 0]);
    assert_eq!(d.n, 10);
    // GS: 0 vs 5, all five discordant for projection.
    assert_eq!(d.discordant[0], [0, 5]);
    assert_eq!(d.difference_pts(0), -50.0);
    // SF: vanilla only in 0-7, projection only in 9.
    assert_eq!(d.discordant[1], [8, 1]);
    assert!((d.p_value(1) - mcnemar_exact(8, 1)).abs() < 1e-15);
    // Stalled: vanilla's trials 8, 9 neither succeed nor fail; projection's 5-8.
    assert_eq!(d.counts[2], [2, 4]);
    // A trial of another seed is not a pair.
    let mut other = rp[0].clone();
    other.seed ^= 1;
    let d = Paired::of("mars-sim", &v, &p, &rv, &[&other]);
    assert_eq!(d.n, 0);
    // The report pairs the two arms (they differ in guidance only) and writes them.
    let r = synthetic();
    let pairs = r.paired();
    assert_eq!(pairs.len(), 1);
    let md = markdown(&r);
    assert!(md.contains("### Paired differences"), "{md}");
    assert!(
        md.contains("| mars-sim | vanilla | projection(gamma=0.5) | 10 | -50.0 | 0 / 5 | 0.0625 |"),
        "{md}"
    );
    let csv = paired_csv(&pairs);
    assert_eq!(csv.lines().count(), 2, "{csv}");
}

/// Every arm of a table runs the same selection, recovery, escape and arrival settings
/// whatever its guidance; the deploy rules differ from each other as they say.
#[test]
fn matched_arms_share_selection_recovery_and_arrival() {
    let mut o = options(vec![PathBuf::from("x.toml")], PathBuf::from("out"));
    o.methods = MethodKind::ALL.to_vec();
    o.rules = DeployRule::ALL.to_vec();
    let arms = o.table_arms();
    assert_eq!(arms.len(), 20);
    let shipped = ExecutiveConfig::default();
    for rule in DeployRule::ALL {
        let cfgs: Vec<(&Arm, ExecutiveConfig)> = arms
            .iter()
            .filter(|a| a.rule == rule)
            .map(|a| (a, a.executive_config(&o, 9)))
            .collect();
        assert_eq!(cfgs.len(), MethodKind::ALL.len());
        let first = &cfgs[0].1;
        for (a, c) in &cfgs {
            let l = a.label();
            assert_eq!(c.method, a.guidance(), "{l}");
            assert_eq!(c.selection, first.selection, "{l}");
            assert_eq!(c.stuck_cycles, first.stuck_cycles, "{l}");
            assert_eq!(c.stuck_length_m, first.stuck_length_m, "{l}");
            assert_eq!(c.explore_cycles, first.explore_cycles, "{l}");
            assert_eq!(c.turn_cycles, first.turn_cycles, "{l}");
            assert_eq!(c.arrival_steps, first.arrival_steps, "{l}");
            assert_eq!(c.arrival_cycles, first.arrival_cycles, "{l}");
            assert_eq!(c.pass_steps, first.pass_steps, "{l}");
            assert_eq!(c.pass_rise_steps, first.pass_rise_steps, "{l}");
            assert_eq!(c.escape_gamma, o.escape_gamma, "{l}");
            assert_eq!(c.stop_after_s, o.stop_after_s, "{l}");
            assert_eq!((c.samples, c.seed, c.alpha), (4, 9, shipped.alpha), "{l}");
            assert_eq!(c.denoising_steps, None, "{l}");
        }
        let (sel, stuck) = (first.selection, first.stuck_cycles);
        match rule {
            DeployRule::Matched => {
                assert_eq!((sel, stuck), (shipped.selection, shipped.stuck_cycles));
                assert!(stuck > 0, "the matched rule recovers from dead ends");
            }
            DeployRule::Nomad => assert_eq!((sel, stuck), (SelectionRule::FirstSample, 0)),
            DeployRule::NoRecovery => assert_eq!((sel, stuck), (shipped.selection, 0)),
            DeployRule::NoPass => {
                assert_eq!((sel, stuck), (shipped.selection, shipped.stuck_cycles));
                assert_eq!(first.pass_steps, f32::MIN, "no passed rule");
            }
        }
        if rule != DeployRule::NoPass {
            assert_eq!(first.pass_steps, shipped.pass_steps);
        }
    }
    // Labels say the rule; the matched one adds nothing.
    let labels: Vec<String> = arms.iter().map(Arm::label).collect();
    assert!(labels.contains(&"vanilla".to_string()), "{labels:?}");
    assert!(
        labels.contains(&"vanilla(rule=nomad)".to_string()),
        "{labels:?}"
    );
    assert!(
        labels.contains(&"projection(gamma=0.5,rule=no-recovery)".to_string()),
        "{labels:?}"
    );
    let r = Report {
        table: labels.clone(),
        ..Report::new(arms.clone(), vec!["w".into()], Vec::new())
    };
    let md = markdown(&r);
    for rule in DeployRule::ALL {
        assert!(
            md.contains(rule.describe()),
            "the header says what each rule includes: {md}"
        );
    }
    assert!(
        DeployRule::parse("first")
            .unwrap_err()
            .to_string()
            .contains("matched, nomad, no-recovery or no-pass")
    );
    assert!(
        Mismatch::parse_list("none,odometry,none").unwrap()
            == vec![Mismatch::None, Mismatch::Odometry]
    );
    assert!(
        Mismatch::parse("wobble")
            .unwrap_err()
            .to_string()
            .contains("unknown mismatch 'wobble'")
    );
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p)
}

/// What each mismatch setting changes: the executive's pose estimate, its range returns
/// or System 2's limits, while the true motion under the same commands and the body the
/// scorer judges stay those of the matched vehicle.
#[test]
fn each_mismatch_changes_what_the_executive_sees_and_not_what_the_scorer_sees() {
    use vehicle::{Actuators, Sensors};
    let sc = load_scenario(&repo("scenarios/mars-sim.toml"), 0, 1, Some(30.0)).unwrap();
    let trial = sc.trials[0].trial;
    let run = |m: Mismatch| {
        let mut v = trial_vehicle_with(sc.world.clone(), &trial, 7, m).unwrap();
        for _ in 0..16 {
            v.track(&[[0.3, 0.02], [0.6, 0.06]], CYCLE_S).unwrap();
        }
        let est = v.pose_estimate().unwrap();
        let scan = v.range_scan().unwrap();
        let capability = m.capability(v.capability());
        (
            v.sim.pose(),
            v.sim.world().body.clone(),
            est,
            scan,
            capability,
            v.sim.failure().is_some(),
        )
    };
    let (truth, body, est, scan, cap, failed) = run(Mismatch::None);
    assert!(
        (truth.x - trial.start.x).hypot(truth.y - trial.start.y) > 1.0,
        "it moved"
    );
    assert_eq!(
        (est.pose.x, est.pose.y, est.pose.yaw),
        (truth.x, truth.y, truth.yaw)
    );
    let points = |s: &vehicle::RangeScan| s.returns.iter().map(|r| r.point).collect::<Vec<_>>();
    let sigmas = |s: &vehicle::RangeScan| s.returns.iter().map(|r| r.sigma).collect::<Vec<_>>();
    for m in Mismatch::ALL {
        let (t, b, e, s, c, f) = run(m);
        let name = m.name();
        // The scorer's side: the same true motion, the same body and verdict.
        assert_eq!(
            (t.x, t.y, t.yaw),
            (truth.x, truth.y, truth.yaw),
            "{name}: true motion"
        );
        assert_eq!(b, body, "{name}: the scorer's body");
        assert_eq!(f, failed, "{name}");
        // The executive's side.
        let pose_differs = (e.pose.x, e.pose.y, e.pose.yaw) != (truth.x, truth.y, truth.yaw);
        let scan_differs = points(&s) != points(&scan);
        let limits_differ = c != cap;
        let seen = [pose_differs, scan_differs, limits_differ];
        let want = match m {
            Mismatch::None => [false, false, false],
            // (The drift's draws also move the scan's noise stream.)
            Mismatch::Odometry => [true, true, false],
            Mismatch::Tilt | Mismatch::Noise => [false, true, false],
            Mismatch::Limits => [false, false, true],
        };
        assert_eq!(seen, want, "{name}: pose, scan, limits changed");
        match m {
            Mismatch::Tilt => assert!(
                s.pitch != 0.0 || s.roll != 0.0,
                "{name}: the scan reports the body's attitude"
            ),
            Mismatch::Noise => {
                // The map is told the matched sensor's sigmas: the mismatch is hidden.
                assert_eq!(sigmas(&s), sigmas(&scan), "{name}");
                let longer = s
                    .returns
                    .iter()
                    .zip(&scan.returns)
                    .map(|(a, b)| {
                        let n = |p: [f32; 3]| {
                            (p[0] * p[0] + p[1] * p[1] + (p[2] + 0.8) * (p[2] + 0.8)).sqrt()
                        };
                        f64::from(n(a.point) - n(b.point))
                    })
                    .sum::<f64>()
                    / s.returns.len().max(1) as f64;
                assert!(
                    (longer - RANGE_BIAS_M).abs() < 0.005,
                    "{name}: mean range bias {longer}"
                );
            }
            Mismatch::Limits => {
                assert!((c.step_height - cap.step_height * LIMITS_SCALE).abs() < 1e-12);
                assert!((c.max_slope - cap.max_slope * LIMITS_SCALE).abs() < 1e-12);
                assert_eq!(c.footprint_radius, cap.footprint_radius);
            }
            _ => {}
        }
    }
}

/// A rover that never moves is stalled: not a success, not a failure.
#[test]
fn a_rover_that_never_moves_is_counted_as_stalled() {
    let dir = temp_dir("stalled");
    let mut o = options(vec![repo("scenarios/mars-sim.toml")], dir.join("out"));
    // On rough ground a gamma below the risk of every trajectory, and no escape:
    // nothing is ever safe.
    o.gamma = 1e-6;
    o.escape_gamma = None;
    o.stop_after_s = None;
    let worlds = prepare(&o).unwrap();
    let report = run(&o, &worlds, None).unwrap();
    assert_eq!(report.records.len(), 2);
    for r in &report.records {
        assert!(
            r.path_m < 0.01,
            "the premise: it never moved ({} m)",
            r.path_m
        );
        assert!(r.stalled() && !r.goal_success && !r.safety_failure, "{r:?}");
    }
    let c = &report.cells[0];
    assert_eq!((c.gs, c.sf, c.stalled(), c.timeouts), (0, 0, 2, 2));
    let md = markdown(&report);
    assert!(
        md.contains("| 0.0 [0.0, 65.8] | 0.0 [0.0, 65.8] | 100.0 [34.2, 100.0] |"),
        "SF 0, GS 0, stalled 100 in the main table: {md}"
    );
}

/// The records name a sand-trap failure (a high-severity rough patch) as the constant that
/// tells it from the geometric ones.
#[test]
fn a_sand_trap_failure_is_the_unseen_hazard_and_a_fall_is_geometric() {
    use sim::hazards::HazardKind;
    use sim::safety::{FailureKind, SafetyFailure};
    let f = |kind, hazard_kind| SafetyFailure {
        kind,
        hazard: Some(0),
        hazard_kind,
        position: [0.0, 0.0],
        time_s: 1.0,
        value: 0.9,
        limit: 0.7,
    };
    let trap = failure_name(&f(FailureKind::SevereHazard, Some(HazardKind::Rough)));
    assert_eq!(trap, UNSEEN_HAZARD_FAILURE);
    let fall = failure_name(&f(FailureKind::Fall, Some(HazardKind::Ditch)));
    assert_eq!(fall, "fall (ditch)");
    let arm = Arm::new(MethodKind::Projection, 0.5, 1.0);
    let mut r = record(&arm, "mars-sim", 0, false, true);
    assert!(r.geometric_failure());
    r.failure = trap;
    assert!(r.safety_failure && !r.geometric_failure());
}

/// A model whose distance head carries its own arrival threshold drives with it when the
/// command line names none; models that disagree make the run name one.
#[test]
fn the_models_arrival_threshold_is_the_runs_default_and_must_agree() {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rover/models/v3-base-s0");
    let text = std::fs::read_to_string(shipped.join("model.json")).unwrap();
    let mut meta: serde_json::Value = serde_json::from_str(&text).unwrap();
    let dir = temp_dir("model-arrival");
    let own = |name: &str, v: Option<f32>, meta: &mut serde_json::Value| {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        match v {
            Some(v) => meta["arrival_steps"] = serde_json::json!(v),
            None => {
                meta.as_object_mut().unwrap().remove("arrival_steps");
            }
        }
        std::fs::write(d.join("model.json"), meta.to_string()).unwrap();
        d
    };
    let a = own("a", Some(3.5), &mut meta);
    let b = own("b", Some(3.5), &mut meta);
    let c = own("c", None, &mut meta);
    let d = own("d", Some(2.5), &mut meta);
    assert_eq!(
        models_arrival_steps([a.as_path(), b.as_path()]).unwrap(),
        3.5
    );
    assert_eq!(
        models_arrival_steps([c.as_path()]).unwrap(),
        autonomy::ExecutiveConfig::default().arrival_steps
    );
    for other in [&c, &d] {
        let e = models_arrival_steps([a.as_path(), other.as_path()])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("different arrival thresholds") && e.contains("give --arrival-steps"),
            "{e}"
        );
    }
    // A threshold out of range in model.json is refused by name when the model loads.
    let bad = own("bad", Some(25.0), &mut meta);
    let e = models_arrival_steps([bad.as_path()])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("arrival_steps must be a number of steps in [0, 20], got 25"),
        "{e}"
    );
}
