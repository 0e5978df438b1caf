//! The console's prediction: the rover's planner (`crate::predict`) run on the latest
//! downlinked planner state, in a worker thread so the window stays live. A job predicts
//! one draft (the first cycle's candidates and executed trajectory, and the rollout) and,
//! when asked, a gamma sweep; the result is a [`PredictionView`] the map and the Predict
//! panel draw.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, Sender, TryRecvError, channel};

use autonomy::prediction::{Draft, PredictionSnapshot};
use autonomy::recorder::Decision;
use shared::protocol::PredictionState;
use shared::scenario::world::RoverSpec;

use crate::console::state::RiskGrid;
use crate::predict::{Outcome, Predictor};

/// Gammas of the console's sweep.
pub const SWEEP_GAMMAS: [f64; 8] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0];

/// One prediction job.
#[derive(Debug, Clone)]
pub struct Job {
    pub state: PredictionState,
    pub draft: Draft,
    /// What the draft is, for people.
    pub label: String,
    pub sweep: bool,
    pub horizon_s: f64,
}

/// One gamma of a sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepRow {
    pub gamma: f64,
    pub outcome: Outcome,
    /// Progress toward the goal's position (or distance driven when it is unknown), m.
    pub progress_m: f64,
    pub max_risk: Option<f32>,
    /// Seconds standing without a safe trajectory.
    pub stopped_s: f64,
    pub escape_cycles: usize,
}

/// What the console shows of a prediction (world frame).
#[derive(Debug, Clone)]
pub struct PredictionView {
    pub label: String,
    pub state_cycle: u64,
    pub state_t: f64,
    /// The first cycle: candidates (with their verdicts) and the executed trajectory.
    pub candidates: Vec<(Vec<[f32; 2]>, bool)>,
    pub executed: Vec<[f32; 2]>,
    /// The predicted body path over the rollout.
    pub path: Vec<[f32; 2]>,
    pub outcome: Outcome,
    pub detail: String,
    pub duration_s: f64,
    pub max_risk: Option<f32>,
    pub escape_cycles: usize,
    /// With an empty draft: whether the first cycle is the rover's decision bit for bit.
    pub identical: Option<bool>,
    /// The first cycle's risk map (the draft's keep-out zones in it): its safe set.
    pub risk: Option<RiskGrid>,
    pub sweep: Vec<SweepRow>,
}

/// The worker thread and its channels.
pub struct PredictWorker {
    jobs: Sender<Job>,
    results: Receiver<Result<PredictionView, String>>,
    pub busy: bool,
}

impl PredictWorker {
    /// Starts the worker; it loads the model at its first job (`model`: default the
    /// shipped one) and drives `rover`'s body in the world model.
    pub fn start(model: Option<PathBuf>, rover: RoverSpec) -> Self {
        let (jobs, job_rx) = channel::<Job>();
        let (res_tx, results) = channel();
        std::thread::Builder::new()
            .name("predict".into())
            .spawn(move || worker(job_rx, res_tx, model, rover))
            .map_or_else(
                |e| tracing::warn!("prediction worker did not start: {e}"),
                |_| (),
            );
        Self {
            jobs,
            results,
            busy: false,
        }
    }

    /// Queues a job (one at a time: refused while busy).
    pub fn submit(&mut self, job: Job) -> Result<(), String> {
        if self.busy {
            return Err("a prediction is running".into());
        }
        self.jobs
            .send(job)
            .map_err(|_| "the prediction worker stopped".to_string())?;
        self.busy = true;
        Ok(())
    }

    /// The finished job's result, if one finished.
    pub fn poll(&mut self) -> Option<Result<PredictionView, String>> {
        match self.results.try_recv() {
            Ok(r) => {
                self.busy = false;
                Some(r)
            }
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) if self.busy => {
                self.busy = false;
                Some(Err("the prediction worker stopped".into()))
            }
            Err(TryRecvError::Disconnected) => None,
        }
    }
}

fn worker(
    jobs: Receiver<Job>,
    results: Sender<Result<PredictionView, String>>,
    model: Option<PathBuf>,
    rover: RoverSpec,
) {
    let mut predictor: Option<Predictor> = None;
    while let Ok(job) = jobs.recv() {
        let r = run_job(&job, &mut predictor, model.as_ref(), &rover);
        if results.send(r.map_err(|e| format!("{e:#}"))).is_err() {
            return;
        }
    }
}

fn run_job(
    job: &Job,
    predictor: &mut Option<Predictor>,
    model: Option<&PathBuf>,
    rover: &RoverSpec,
) -> anyhow::Result<PredictionView> {
    let snap = PredictionSnapshot::decode(&job.state)?;
    let p = match predictor {
        Some(p) => p,
        None => {
            let dir = match model {
                Some(m) => m.clone(),
                None => autonomy::mission::default_model_dir()?,
            };
            predictor.insert(Predictor::new(
                &dir,
                &job.state.model_digest,
                &snap,
                rover.clone(),
            )?)
        }
    };
    let ro = p.rollout(&snap, &job.draft, job.horizon_s);
    let first = ro
        .first
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("{}", ro.detail))?;
    let pose = first.pose;
    let world = |w: &[[f32; 2]]| -> Vec<[f32; 2]> {
        w.iter()
            .map(|q| {
                let v = pose.to_world([f64::from(q[0]), f64::from(q[1])]);
                [v[0] as f32, v[1] as f32]
            })
            .collect()
    };
    let identical = job.draft.is_empty().then(|| {
        Decision::of(first)
            .first_difference(&snap.decision)
            .is_none()
    });
    let sweep = if job.sweep {
        p.sweep(&snap, &job.draft, &SWEEP_GAMMAS, job.horizon_s)
            .into_iter()
            .map(|(gamma, r)| SweepRow {
                gamma,
                outcome: r.outcome,
                progress_m: r.progress_m().unwrap_or(r.driven_m),
                max_risk: r.max_risk(),
                stopped_s: r.safe_stop_cycles() as f64 * autonomy::executive::CYCLE_S,
                escape_cycles: r.escape_cycles(),
            })
            .collect()
    } else {
        Vec::new()
    };
    Ok(PredictionView {
        label: job.label.clone(),
        state_cycle: snap.cycle,
        state_t: snap.plan.inputs.t,
        candidates: first
            .candidates
            .iter()
            .map(|c| (world(&c.waypoints), c.safe))
            .collect(),
        executed: world(&first.executed),
        path: ro
            .cycles
            .iter()
            .map(|c| [c.pose.x as f32, c.pose.y as f32])
            .collect(),
        outcome: ro.outcome,
        detail: ro.detail.clone(),
        duration_s: ro.duration_s(),
        max_risk: ro.max_risk(),
        escape_cycles: ro.escape_cycles(),
        identical,
        risk: ro
            .first_risk
            .as_ref()
            .and_then(|m| RiskGrid::from_image(snap.plan.inputs.t, snap.plan.inputs.t, m).ok()),
        sweep,
    })
}
