//! `ground predict RECORDING.mcap --out DIR`: the ground's prediction on a recorded
//! mission, for each planner state the rover downlinked.
//!
//! For every state (or the last `--states` of them):
//! 1. the state's cycle re-planned with the rover's own settings, compared with the
//!    decision the rover made (identical bit for bit, or the first field that differs);
//! 2. the next `--horizon-s` of driving predicted with the rover's settings, compared with
//!    what the rover then did (its downlinked poses at the same mission times);
//! 3. a gamma sweep: the same prediction for each gamma of `--gammas`.
//!
//! Writes `DIR/prediction.csv` (one row per state and gamma, with a `gamma` column),
//! `DIR/check.csv` (per state: identical?, position errors, outcomes), `DIR/gamma.png`
//! (progress, risk and safe stops against gamma for the last state) and
//! `DIR/summary.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use autonomy::prediction::{Draft, PredictionSnapshot};
use autonomy::recorder::Decision;
use plotters::prelude::*;
use shared::protocol::{Envelope, EventKind, Payload, PredictionState};
use shared::scenario::Scenario;
use shared::scenario::world::RoverSpec;

use crate::predict::{Outcome, Predictor, Rollout};

/// Default gammas of the sweep.
pub const DEFAULT_GAMMAS: [f64; 8] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0];

/// Options of `ground predict` (its command line).
#[derive(Debug, Clone, clap::Args)]
pub struct PredictOptions {
    /// The MCAP file written by the ground (logs/<run>/recording.mcap), or with
    /// --flight-every the rover's flight recording.
    pub recording: PathBuf,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// System 1 model directory (default: the shipped model); must be the rover's.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Scenario for the rover body (default: the run.json beside the recording).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Gammas of the sweep, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = DEFAULT_GAMMAS)]
    pub gammas: Vec<f64>,
    /// Mission seconds predicted from each state.
    #[arg(long, default_value_t = crate::predict::DEFAULT_HORIZON_S)]
    pub horizon_s: f64,
    /// Predict from the last this many states only (0: all) of those in the span.
    #[arg(long, default_value_t = 0)]
    pub states: usize,
    /// Only states from this mission time on, seconds.
    #[arg(long)]
    pub from_t: Option<f64>,
    /// Only states up to this mission time, seconds.
    #[arg(long)]
    pub to_t: Option<f64>,
    /// RECORDING is the rover's flight recording (logs/<run>/rover-flight.mcap):
    /// predict from every K-th recorded cycle in the span.
    #[arg(long, value_name = "K")]
    pub flight_every: Option<usize>,
}

/// What the rover did, from the recording: downlinked poses and events by mission time.
#[derive(Debug, Default)]
pub struct Observed {
    /// (mission time, x, y), sorted.
    pub poses: Vec<(f64, f64, f64)>,
    /// (mission time, kind).
    pub events: Vec<(f64, EventKind)>,
}

impl Observed {
    /// The rover's downlinked position at mission time `t` (linear between telemetry).
    pub fn at(&self, t: f64) -> Option<[f64; 2]> {
        let i = self.poses.partition_point(|p| p.0 < t);
        let b = self.poses.get(i)?;
        if i == 0 {
            return (b.0 - t <= 1.0).then_some([b.1, b.2]);
        }
        let a = self.poses[i - 1];
        if b.0 - a.0 > 30.0 {
            return None;
        }
        let w = if b.0 > a.0 {
            (t - a.0) / (b.0 - a.0)
        } else {
            0.0
        };
        Some([a.1 + w * (b.1 - a.1), a.2 + w * (b.2 - a.2)])
    }
}

/// The planner states and what the rover did, read from a ground recording.
pub fn read_recording(path: &Path) -> anyhow::Result<(Vec<PredictionState>, Observed)> {
    let buf =
        std::fs::read(path).with_context(|| format!("opening recording {}", path.display()))?;
    let name = path.display();
    let stream =
        mcap::MessageStream::new_with_options(&buf, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|e| anyhow::anyhow!("{name} is not an MCAP file: {e}"))?;
    let mut states = Vec::new();
    let mut obs = Observed::default();
    let mut seen = std::collections::HashSet::new();
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) if !states.is_empty() || !obs.poses.is_empty() => {
                tracing::warn!("{name} ends early ({e}); using what it holds");
                break;
            }
            Err(e) => bail!("{name} is not an MCAP file (or is damaged from the start): {e}"),
        };
        if m.channel.topic != "/wire/downlink" {
            continue;
        }
        let Ok(env) = Envelope::decode_unverified(&m.data) else {
            continue;
        };
        if !seen.insert(env.id) {
            continue;
        }
        match Payload::decode_body(env.kind, &env.body) {
            Ok(Payload::PredictionState(p)) => states.push(p),
            Ok(Payload::Telemetry(t)) => obs.poses.push((env.t, t.pose.x, t.pose.y)),
            Ok(Payload::Event(e)) => obs.events.push((env.t, e.kind)),
            _ => {}
        }
    }
    states.sort_by(|a, b| a.t.total_cmp(&b.t));
    obs.poses.sort_by(|a, b| a.0.total_cmp(&b.0));
    obs.events.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok((states, obs))
}

/// The planner states of a rover flight recording (`rover-flight.mcap`): one per
/// `every`-th recorded cycle whose mission time is in `[from, to]`, at most
/// [`MAX_FLIGHT_STATES`]; the observed poses and arrivals and latched stops are the
/// recording's own.
pub fn read_flight_recording(
    path: &Path,
    model: &Path,
    every: usize,
    from: Option<f64>,
    to: Option<f64>,
) -> anyhow::Result<(Vec<PredictionState>, Observed)> {
    let log = autonomy::recorder::FlightLog::read(path)?;
    let digest = autonomy::recorder::model_digest(model);
    if digest != log.header.model_digest {
        bail!(
            "{} was recorded with model {}..., {} holds {}...: pass the rover's model (--model)",
            path.display(),
            &log.header.model_digest[..12.min(log.header.model_digest.len())],
            model.display(),
            &digest[..12.min(digest.len())]
        );
    }
    let policy = autonomy::mission::load_policy(model)?;
    let mut exec = autonomy::Executive::new(
        policy,
        log.header.capability,
        log.header.start,
        log.header.config.clone(),
    )?;
    let mut obs = Observed::default();
    let mut states = Vec::new();
    let in_span = |t: f64| from.is_none_or(|f| t >= f) && to.is_none_or(|e| t <= e);
    for (k, rec) in log.records.iter().enumerate() {
        let t = rec.inputs.t;
        let p = rec.inputs.pose.pose;
        obs.poses.push((t, p.x, p.y));
        if rec.decision.arrived {
            obs.events.push((t, EventKind::GoalReached));
        }
        if rec.decision.latch.is_some() {
            obs.events.push((t, EventKind::SafetyStop));
        }
        if k % every.max(1) == 0 && in_span(t) && states.len() < MAX_FLIGHT_STATES {
            let snap = autonomy::prediction::snapshot_of_record(&mut exec, &log.header, rec)?;
            states.push(snap.to_message(&log.header.model_digest));
        }
    }
    Ok((states, obs))
}

/// Most planner states taken from one flight recording.
pub const MAX_FLIGHT_STATES: usize = 1000;

/// The rover body of the run: `--scenario`, else the scenario in `run.json` beside the
/// recording.
fn rover_spec(opts: &PredictOptions) -> anyhow::Result<RoverSpec> {
    let path = match &opts.scenario {
        Some(p) => p.clone(),
        None => {
            let run = opts
                .recording
                .parent()
                .map(|d| d.join("run.json"))
                .filter(|p| p.is_file())
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "no run.json beside {}: pass --scenario (for the rover body)",
                        opts.recording.display()
                    )
                })?;
            let text = std::fs::read_to_string(&run)
                .with_context(|| format!("reading {}", run.display()))?;
            let info: crate::rehearse::RunInfo = serde_json::from_str(&text)
                .with_context(|| format!("{} is not a rehearsal's run.json", run.display()))?;
            info.scenario
        }
    };
    let sc = Scenario::load(&path)?.scenario;
    sc.rover
        .ok_or_else(|| anyhow::anyhow!("{}: the scenario has no [rover] section", path.display()))
}

/// Per state: how the prediction compared with the rover.
#[derive(Debug, Clone)]
pub struct Check {
    pub cycle: u64,
    pub t: f64,
    /// `None`: the prediction of the cycle is the rover's decision bit for bit.
    pub difference: Option<String>,
    pub rollout: Rollout,
    /// Predicted minus observed position error at +10 s, +30 s, +60 s and at the
    /// rollout's end, metres (`None` where either is missing).
    pub errors: [Option<f64>; 4],
    /// How far the rover really moved in the 10 s after the state (the error of
    /// predicting that it stands still), metres.
    pub moved_10s_m: Option<f64>,
    /// The rover reported an arrival / a safe stop within the rollout's span.
    pub observed_arrival: bool,
    pub observed_safe_stop: bool,
}

/// The figures of a `ground predict` run.
#[derive(Debug, Clone)]
pub struct PredictSummary {
    pub states: usize,
    pub identical: usize,
    pub checks: Vec<Check>,
    /// (state cycle, gamma, rollout).
    pub sweep: Vec<(u64, f64, Rollout)>,
    pub out: PathBuf,
}

/// Runs `ground predict` (see the module documentation).
pub fn run(opts: &PredictOptions) -> anyhow::Result<PredictSummary> {
    if !(opts.horizon_s.is_finite() && opts.horizon_s > 0.0) {
        bail!(
            "--horizon-s must be a positive number of seconds, got {}",
            opts.horizon_s
        );
    }
    if opts.gammas.is_empty() || opts.gammas.len() > 64 {
        bail!("--gammas: give 1 to 64 values");
    }
    for g in &opts.gammas {
        if !(g.is_finite() && *g >= 0.0 && *g <= shared::protocol::validate::MAX_GAMMA) {
            bail!(
                "--gammas: {g} is outside [0, {}]",
                shared::protocol::validate::MAX_GAMMA
            );
        }
    }
    let model = match &opts.model {
        Some(m) => m.clone(),
        None => policy_dir()?,
    };
    let (mut states, obs) = match opts.flight_every {
        Some(k) => read_flight_recording(&opts.recording, &model, k, opts.from_t, opts.to_t)?,
        None => read_recording(&opts.recording)?,
    };
    let recorded = states.len();
    states.retain(|s| opts.from_t.is_none_or(|f| s.t >= f) && opts.to_t.is_none_or(|t| s.t <= t));
    if states.is_empty() && recorded > 0 {
        bail!(
            "{} holds {recorded} planner state(s), none in the span {:?}..{:?} s",
            opts.recording.display(),
            opts.from_t,
            opts.to_t
        );
    }
    if states.is_empty() {
        bail!(
            "{} holds no planner state: ask the rover for one (a `prediction` entry in the scenario's operations, the console's Predict panel, or rover --prediction-period-s)",
            opts.recording.display()
        );
    }
    let rover = rover_spec(opts)?;
    std::fs::create_dir_all(&opts.out)
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let skip = if opts.states == 0 {
        0
    } else {
        states.len().saturating_sub(opts.states)
    };
    // The states in parallel: each thread its own planner (one model session each).
    let todo = &states[skip..];
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, 8)
        .min(todo.len().max(1));
    let chunk = todo.len().div_ceil(threads);
    let parts: Vec<anyhow::Result<Vec<StateResult>>> = std::thread::scope(|scope| {
        let handles: Vec<_> = todo
            .chunks(chunk.max(1))
            .map(|part| {
                let (model, rover, obs) = (&model, &rover, &obs);
                scope.spawn(move || predict_states(part, model, rover, obs, opts))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a prediction thread panicked")))
            })
            .collect()
    });
    let mut checks = Vec::new();
    let mut sweep = Vec::new();
    for part in parts {
        for (check, rows) in part? {
            checks.push(check);
            sweep.extend(rows);
        }
    }
    let summary = PredictSummary {
        states: checks.len(),
        identical: checks.iter().filter(|c| c.difference.is_none()).count(),
        checks,
        sweep,
        out: opts.out.clone(),
    };
    write_outputs(&summary, opts)?;
    Ok(summary)
}

const CYCLE_MIN: f64 = autonomy::executive::CYCLE_S;

/// One state's check and sweep rows.
type StateResult = (Check, Vec<(u64, f64, Rollout)>);

/// Predicts from each state of `part` with one planner.
fn predict_states(
    part: &[PredictionState],
    model: &Path,
    rover: &RoverSpec,
    obs: &Observed,
    opts: &PredictOptions,
) -> anyhow::Result<Vec<StateResult>> {
    let mut predictor: Option<Predictor> = None;
    let mut out = Vec::new();
    for msg in part {
        let snap = PredictionSnapshot::decode(msg)?;
        let p = match &mut predictor {
            Some(p) => p,
            None => predictor.insert(Predictor::new(
                model,
                &msg.model_digest,
                &snap,
                rover.clone(),
            )?),
        };
        // The rollout's first cycle is the state's cycle re-planned.
        let rollout = p.rollout(&snap, &Draft::default(), opts.horizon_s);
        let first = rollout.first.as_ref().ok_or_else(|| {
            anyhow::anyhow!("planner state of cycle {}: {}", msg.cycle, rollout.detail)
        })?;
        let difference = if snap.deadline_missed {
            Some("the rover's cycle overran its deadline (it stood)".to_string())
        } else {
            Decision::of(first)
                .first_difference(&snap.decision)
                .map(str::to_string)
        };
        let t0 = snap.plan.inputs.t;
        let err_at = |dt: f64| -> Option<f64> {
            let c = rollout
                .cycles
                .iter()
                .find(|c| c.t >= t0 + dt - 1e-9)
                .filter(|_| rollout.duration_s() >= dt)?;
            let o = obs.at(c.t)?;
            Some((c.pose.x - o[0]).hypot(c.pose.y - o[1]))
        };
        let end_err = rollout.cycles.last().and_then(|c| {
            let o = obs.at(c.t)?;
            Some((c.pose.x - o[0]).hypot(c.pose.y - o[1]))
        });
        let t_end = t0 + rollout.duration_s().max(CYCLE_MIN);
        let within = |k: EventKind| {
            obs.events
                .iter()
                .any(|(t, e)| *e == k && *t >= t0 && *t <= t_end)
        };
        let check = Check {
            cycle: msg.cycle,
            t: msg.t,
            difference,
            errors: [err_at(10.0), err_at(30.0), err_at(60.0), end_err],
            moved_10s_m: obs
                .at(t0)
                .zip(obs.at(t0 + 10.0))
                .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1])),
            observed_arrival: within(EventKind::GoalReached),
            observed_safe_stop: within(EventKind::SafetyStop),
            rollout,
        };
        let rows = p
            .sweep(&snap, &Draft::default(), &opts.gammas, opts.horizon_s)
            .into_iter()
            .map(|(g, r)| (msg.cycle, g, r))
            .collect();
        out.push((check, rows));
    }
    Ok(out)
}

fn policy_dir() -> anyhow::Result<PathBuf> {
    autonomy::mission::default_model_dir().map_err(|e| anyhow::anyhow!("{e}"))
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(String::new, |v| format!("{v:.digits$}"))
}

fn write_outputs(s: &PredictSummary, opts: &PredictOptions) -> anyhow::Result<()> {
    let mut csv = String::from(
        "state_cycle,state_t,gamma,outcome,predicted_s,driven_m,progress_m,goal_distance_end_m,max_executed_risk,escape_cycles,safe_stop_cycles,detail\n",
    );
    for (cycle, g, r) in &s.sweep {
        let _ = writeln!(
            csv,
            "{cycle},{:.2},{g},{},{:.2},{:.3},{},{},{},{},{},\"{}\"",
            r.t0,
            r.outcome.as_str(),
            r.duration_s(),
            r.driven_m,
            fmt_opt(r.progress_m(), 3),
            fmt_opt(r.goal_distance.map(|d| d[1]), 3),
            fmt_opt(r.max_risk().map(f64::from), 4),
            r.escape_cycles(),
            r.safe_stop_cycles(),
            r.detail.replace('"', "'")
        );
    }
    std::fs::write(opts.out.join("prediction.csv"), csv).context("writing prediction.csv")?;
    let mut check = String::from(
        "state_cycle,state_t,identical,first_difference,outcome,predicted_s,err_10s_m,err_30s_m,err_60s_m,err_end_m,rover_moved_10s_m,observed_arrival,observed_safe_stop\n",
    );
    for c in &s.checks {
        let _ = writeln!(
            check,
            "{},{:.2},{},{},{},{:.2},{},{},{},{},{},{},{}",
            c.cycle,
            c.t,
            c.difference.is_none(),
            c.difference.as_deref().unwrap_or(""),
            c.rollout.outcome.as_str(),
            c.rollout.duration_s(),
            fmt_opt(c.errors[0], 3),
            fmt_opt(c.errors[1], 3),
            fmt_opt(c.errors[2], 3),
            fmt_opt(c.errors[3], 3),
            fmt_opt(c.moved_10s_m, 3),
            c.observed_arrival,
            c.observed_safe_stop
        );
    }
    std::fs::write(opts.out.join("check.csv"), check).context("writing check.csv")?;
    if let Some(last) = s.checks.last() {
        let rows: Vec<&(u64, f64, Rollout)> =
            s.sweep.iter().filter(|r| r.0 == last.cycle).collect();
        plot_gamma(&opts.out.join("gamma.png"), last.cycle, last.t, &rows)?;
    }
    let mut md = String::new();
    let _ = writeln!(md, "# Prediction on {}\n", opts.recording.display());
    let _ = writeln!(
        md,
        "{} planner state(s); the ground's re-planned cycle is the rover's decision bit for bit in {} of them. Horizon {:.0} s.\n",
        s.states, s.identical, opts.horizon_s
    );
    let median = |mut v: Vec<f64>| -> Option<f64> {
        v.sort_by(f64::total_cmp);
        (!v.is_empty()).then(|| v[v.len() / 2])
    };
    for (k, dt) in [(0usize, 10), (1, 30)] {
        let e: Vec<f64> = s.checks.iter().filter_map(|c| c.errors[k]).collect();
        let n = e.len();
        let max = e.iter().copied().fold(f64::NAN, f64::max);
        if let Some(m) = median(e) {
            let _ = writeln!(
                md,
                "Position error {dt} s after the state: median {m:.2} m, max {max:.2} m over {n} states."
            );
        }
    }
    if let Some(m) = median(s.checks.iter().filter_map(|c| c.moved_10s_m).collect()) {
        let _ = writeln!(
            md,
            "The rover itself moved a median {m:.2} m in those 10 s (the error of predicting that it stands still).\n"
        );
    }
    let _ = writeln!(
        md,
        "| state (cycle, t) | identical | predicted outcome | predicted s | error +10 s | +30 s | +60 s | end | rover arrived | rover stopped |\n|---|---|---|---|---|---|---|---|---|---|"
    );
    for c in &s.checks {
        let _ = writeln!(
            md,
            "| {} at {:.0} s | {} | {} | {:.1} | {} | {} | {} | {} | {} | {} |",
            c.cycle,
            c.t,
            if c.difference.is_none() { "yes" } else { "no" },
            c.rollout.outcome.as_str(),
            c.rollout.duration_s(),
            fmt_opt(c.errors[0], 2),
            fmt_opt(c.errors[1], 2),
            fmt_opt(c.errors[2], 2),
            fmt_opt(c.errors[3], 2),
            c.observed_arrival,
            c.observed_safe_stop
        );
    }
    let mut by_gamma: BTreeMap<String, Vec<&Rollout>> = BTreeMap::new();
    for (_, g, r) in &s.sweep {
        by_gamma.entry(format!("{g:.3}")).or_default().push(r);
    }
    let _ = writeln!(
        md,
        "\n## Gamma sweep (over the states)\n\n| gamma | arrived | safe stop | out of map | horizon | error | mean progress m | max executed risk |\n|---|---|---|---|---|---|---|---|"
    );
    for (g, rs) in &by_gamma {
        let count = |o: Outcome| rs.iter().filter(|r| r.outcome == o).count();
        let prog: Vec<f64> = rs.iter().filter_map(|r| r.progress_m()).collect();
        let mean = (!prog.is_empty()).then(|| prog.iter().sum::<f64>() / prog.len() as f64);
        let risk = rs.iter().filter_map(|r| r.max_risk()).reduce(f32::max);
        let _ = writeln!(
            md,
            "| {g} | {} | {} | {} | {} | {} | {} | {} |",
            count(Outcome::Arrived),
            count(Outcome::SafeStop),
            count(Outcome::OutOfMap),
            count(Outcome::Horizon),
            count(Outcome::Error),
            fmt_opt(mean, 2),
            fmt_opt(risk.map(f64::from), 3)
        );
    }
    std::fs::write(opts.out.join("summary.md"), md).context("writing summary.md")?;
    Ok(())
}

/// Progress toward the goal (or distance driven), the largest executed risk and the
/// cycles without a safe trajectory, against gamma.
fn plot_gamma(
    path: &Path,
    cycle: u64,
    t: f64,
    rows: &[&(u64, f64, Rollout)],
) -> anyhow::Result<()> {
    pictures::traverse::register_font().map_err(|e| anyhow::anyhow!("font: {e}"))?;
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let gmax = rows.iter().map(|r| r.1).fold(0.1, f64::max) * 1.05;
    let prog = |r: &Rollout| r.progress_m().unwrap_or(r.driven_m);
    let pmax = rows.iter().map(|r| prog(&r.2)).fold(0.5, f64::max).max(0.5) * 1.1;
    let pmin = rows.iter().map(|r| prog(&r.2)).fold(0.0, f64::min) * 1.1;
    let areas = root.split_evenly((2, 1));
    let mut top = ChartBuilder::on(&areas[0])
        .caption(
            format!("prediction from cycle {cycle} (t = {t:.0} s): progress toward the goal, m"),
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..gmax, pmin..pmax)
        .map_err(|e| err(&e))?;
    top.configure_mesh()
        .x_desc("gamma")
        .draw()
        .map_err(|e| err(&e))?;
    top.draw_series(LineSeries::new(
        rows.iter().map(|r| (r.1, prog(&r.2))),
        &BLUE,
    ))
    .map_err(|e| err(&e))?;
    top.draw_series(rows.iter().map(|r| {
        let c = match r.2.outcome {
            Outcome::Arrived => GREEN,
            Outcome::SafeStop => RED,
            Outcome::Error => BLACK,
            _ => BLUE,
        };
        Circle::new((r.1, prog(&r.2)), 5, c.filled())
    }))
    .map_err(|e| err(&e))?;
    let rmax = rows
        .iter()
        .filter_map(|r| r.2.max_risk())
        .fold(0.1f32, f32::max) as f64
        * 1.1;
    let smax = rows
        .iter()
        .map(|r| r.2.safe_stop_cycles() as f64 * autonomy::executive::CYCLE_S)
        .fold(1.0, f64::max)
        * 1.1;
    let mut bottom = ChartBuilder::on(&areas[1])
        .caption(
            "largest executed risk (blue) and seconds standing without a safe trajectory (red, right)",
            ("sans-serif", 16),
        )
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .right_y_label_area_size(50)
        .build_cartesian_2d(0.0..gmax, 0.0..rmax)
        .map_err(|e| err(&e))?
        .set_secondary_coord(0.0..gmax, 0.0..smax);
    bottom
        .configure_mesh()
        .x_desc("gamma")
        .draw()
        .map_err(|e| err(&e))?;
    bottom
        .configure_secondary_axes()
        .draw()
        .map_err(|e| err(&e))?;
    bottom
        .draw_series(LineSeries::new(
            rows.iter()
                .filter_map(|r| r.2.max_risk().map(|m| (r.1, f64::from(m)))),
            &BLUE,
        ))
        .map_err(|e| err(&e))?;
    bottom
        .draw_series(LineSeries::new([(0.0, 0.0), (gmax, gmax)], &BLACK.mix(0.3)))
        .map_err(|e| err(&e))?;
    bottom
        .draw_secondary_series(LineSeries::new(
            rows.iter().map(|r| {
                (
                    r.1,
                    r.2.safe_stop_cycles() as f64 * autonomy::executive::CYCLE_S,
                )
            }),
            &RED,
        ))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
