//! One trial of one arm, cycle by cycle: what the executive saw and decided (guidance work,
//! safe fractions, rejections and projections, stops, exploration, escapes, selection),
//! as CSV, with a summary line. The same arm definition and closed-loop driver as
//! `rover-eval`, so a trace is the drive the evaluation scored (`docs/evaluation.md`).
//!
//! ```text
//! cargo run --release -p evaluation --bin rover-trace -- scenarios/validation/val-carter.toml \
//!     --method projection --trial 3 --out logs/trace-projection-3.csv
//! ```

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use evaluation::{
    Arm, DeployRule, EvalOptions, MethodKind, Mismatch, ModelSet, drive_observed_with,
    load_scenario, trial_seed,
};
use policy::Policy;

#[derive(Parser, Debug)]
#[command(about = "Trace one trial of one arm cycle by cycle (CSV)")]
struct Args {
    /// Scenario file.
    scenario: PathBuf,
    /// vanilla, finetuned, filter, classifier or projection.
    #[arg(long, default_value = "projection")]
    method: String,
    /// Trial index.
    #[arg(long, default_value_t = 0)]
    trial: u32,
    /// Evaluation seed (as `rover-eval --seed`).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 50)]
    samples: usize,
    #[arg(long, default_value_t = 0.5)]
    gamma: f32,
    #[arg(long, default_value_t = 1.0)]
    eta: f32,
    /// Deploy rule: matched, nomad, no-recovery or no-pass.
    #[arg(long, default_value = "matched")]
    rule: String,
    /// Mismatch: none, odometry, tilt, noise or limits.
    #[arg(long, default_value = "none")]
    mismatch: String,
    #[arg(long, default_value = "rover/models/v3-base-s0")]
    base_model: PathBuf,
    #[arg(long, default_value = "rover/models/v4-finetuned-dagger-s0")]
    finetuned_model: PathBuf,
    /// Mission-time limit, seconds (default: the scenario's).
    #[arg(long)]
    time_limit: Option<f64>,
    /// The arrival rule's threshold on the distance head's estimate, steps of 0.25 s, as
    /// `rover-eval --arrival-steps` (default: the one the traced arm's model carries in
    /// its model.json, else the executive's).
    #[arg(long)]
    arrival_steps: Option<f32>,
    /// Output CSV (default: standard output).
    #[arg(long)]
    out: Option<PathBuf>,
}

const HEADER: &str = "cycle,t_s,est_x,est_y,est_yaw,true_x,true_y,true_goal_m,distance_est_steps,gamma_in_force,risk_here,escape,exploring,chosen,safe_fraction_before,safe_fraction_after,stationary_safe,rejections,previous_projections,small_action_projections,truncated,budget_exhausted,safe_stop,reach_m,executed_risk,cycle_ms";

fn main() {
    transport::logging::init("warn");
    if let Err(e) = real_main(Args::parse()) {
        eprintln!("rover-trace: error: {e:#}");
        std::process::exit(2);
    }
}

fn real_main(a: Args) -> anyhow::Result<()> {
    let kind = MethodKind::parse(&a.method)?;
    let arm = Arm {
        rule: DeployRule::parse(&a.rule)?,
        mismatch: Mismatch::parse(&a.mismatch)?,
        ..Arm::new(kind, a.gamma, a.eta)
    };
    let mut opts = EvalOptions {
        scenarios: vec![a.scenario.clone()],
        methods: vec![kind],
        sweeps: Vec::new(),
        trials: 1,
        first_trial: a.trial,
        seed: a.seed,
        samples: a.samples,
        gamma: a.gamma,
        eta: a.eta,
        threads: 1,
        time_limit_s: a.time_limit,
        models: vec![ModelSet {
            base: a.base_model.clone(),
            finetuned: a.finetuned_model.clone(),
        }],
        rules: vec![arm.rule],
        mismatches: vec![arm.mismatch],
        out: PathBuf::new(),
        draw_trials: 0,
        progress: false,
        resume: false,
        report_only: false,
        // The risk settings' defaults, as `rover-eval` takes them.
        escape_gamma: shared::protocol::RiskSettings::default()
            .escape_gamma
            .map(|g| g as f32),
        stop_after_s: shared::protocol::RiskSettings::default().stop_after_s,
        arrival_steps: autonomy::ExecutiveConfig::default().arrival_steps,
    };
    // The traced arm's model alone decides the default threshold (the other model of the
    // pair is not driven).
    let dir = opts.model_dir(&arm)?.to_path_buf();
    opts.arrival_steps = match a.arrival_steps {
        Some(v) => v,
        None => evaluation::models_arrival_steps([dir.as_path()])?,
    };
    opts.validate()?;
    let sc = load_scenario(&a.scenario, a.trial, 1, a.time_limit)?;
    let trial = sc.trials[0].trial;
    let policy = Policy::load(&dir).with_context(|| format!("loading {}", dir.display()))?;
    let cfg = arm.executive_config(&opts, trial_seed(a.seed, trial.index));
    // Rows are written as the drive goes (nothing held in memory); the output is opened
    // first, so an unwritable path fails before the drive.
    let mut out: Box<dyn Write> = match &a.out {
        Some(p) => {
            if let Some(parent) = p.parent()
                && !parent.as_os_str().is_empty()
            {
                std::fs::create_dir_all(parent)
                    .with_context(|| format!("creating {}", parent.display()))?;
            }
            let f = std::fs::File::create(p).with_context(|| format!("writing {}", p.display()))?;
            Box::new(std::io::BufWriter::new(f))
        }
        None => Box::new(std::io::BufWriter::new(std::io::stdout().lock())),
    };
    writeln!(out, "{HEADER}")?;
    let mut write_error: Option<std::io::Error> = None;
    let (mut stops, mut exploring, mut escapes, mut rejections, mut projections) =
        (0u32, 0u32, 0u32, 0u64, 0u64);
    let g = [trial.goal.x, trial.goal.y];
    let d = drive_observed_with(
        sc.world.clone(),
        &trial,
        policy,
        cfg,
        arm.mismatch,
        |c, st, _, vehicle| {
            let r = &st.report;
            let s = &r.stats;
            let t = vehicle.sim.pose();
            stops += u32::from(r.safe_stop.is_some());
            exploring += u32::from(r.exploring);
            escapes += u32::from(r.escape);
            rejections += s.rejections as u64;
            projections += (s.previous_projections + s.small_action_projections) as u64;
            let reach = r.executed.last().map_or(0.0, |e| e[0].hypot(e[1]));
            if write_error.is_some() {
                return;
            }
            if let Err(e) = writeln!(
                out,
                "{c},{:.2},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{},{:.4},{:.4},{},{},{},{:.3},{:.3},{},{},{},{},{},{},{},{:.3},{},{:.2}",
                vehicle.sim.time_s(),
                r.pose.x,
                r.pose.y,
                r.pose.yaw,
                t.x,
                t.y,
                (t.x - g[0]).hypot(t.y - g[1]),
                r.distance.map_or_else(String::new, |v| format!("{v:.2}")),
                r.gamma_in_force,
                r.risk_here,
                u8::from(r.escape),
                u8::from(r.exploring),
                r.chosen.map_or_else(String::new, |i| i.to_string()),
                s.safe_fraction_before,
                s.safe_fraction_after,
                u8::from(s.stationary_safe),
                s.rejections,
                s.previous_projections,
                s.small_action_projections,
                s.truncated,
                s.budget_exhausted,
                u8::from(r.safe_stop.is_some()),
                reach,
                r.executed_risk
                    .map_or_else(String::new, |v| format!("{v:.4}")),
                r.total_ms()
            ) {
                write_error = Some(e);
            }
        },
    )?;
    if let Some(e) = write_error {
        return Err(e).context("writing the trace");
    }
    out.flush().context("writing the trace")?;
    let o = &d.outcome;
    let n = o.cycles.max(1);
    eprintln!(
        "{} {} trial {}: {} in {:.1} s, {} cycles; safe stops {} ({:.0} %), exploring {} ({:.0} %), escapes {}, latched {}; rejections {:.1} / cycle, projection iterations {:.1} / cycle; path {:.1} m, {:.2} m from the goal",
        arm.label(),
        sc.name,
        trial.index,
        if o.goal_success {
            "goal success".to_string()
        } else if let Some(f) = &o.safety_failure {
            format!("safety failure ({f})")
        } else if o.declared_arrival {
            "false arrival".to_string()
        } else {
            "stalled".to_string()
        },
        o.time_s,
        o.cycles,
        stops,
        100.0 * f64::from(stops) / f64::from(n),
        exploring,
        100.0 * f64::from(exploring) / f64::from(n),
        escapes,
        d.latched,
        rejections as f64 / f64::from(n),
        projections as f64 / f64::from(n),
        o.path_m,
        o.final_distance_to_goal_m
    );
    Ok(())
}
