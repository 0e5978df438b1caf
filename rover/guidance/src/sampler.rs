//! The guided DDPM sampler: one planning call, `N` samples, `K` batched model calls.

use std::time::{Duration, Instant};

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;
use thiserror::Error;

use super::method::{GuidanceConfigError, GuidanceMethod};
use super::stats::PlanStats;
use crate::diffusion::{ActionSpace, NoisePredictor, StepCoefficients};
use risk::constraint::RiskConstraint;

/// Largest number of samples per call (a sanity bound on settings).
pub const MAX_SAMPLES: usize = 4096;

/// Risk evaluations one planning call may spend in projection's loops (rejections and
/// projection iterations), over all samples and steps. Once spent, a sample whose
/// proposal is unsafe falls back to the stationary action at once (counted in
/// [`PlanStats::budget_exhausted`]). The loops stop once the call has made
/// `RISK_EVALUATION_BUDGET + N K + 1` evaluations; the first proposals (`N K`, always
/// evaluated) and the filter's truncation (`N (H + 1)`) come on top, so a call makes at
/// most `RISK_EVALUATION_BUDGET + 2 N K + N (H + 1) + 1` whatever the settings' loop
/// bounds (27,425 at N = 256, K = 10, H = 8); see
/// `docs/risk.md`, "A bounded cycle". The main evaluation's projection cycles spent at
/// most about 6,300 (`docs/results.md`).
pub const RISK_EVALUATION_BUDGET: usize = 20_000;

/// Errors of a planning call.
#[derive(Debug, Error)]
pub enum PlanError {
    /// The guidance setting is invalid.
    #[error("invalid guidance setting: {0}")]
    Config(#[from] GuidanceConfigError),
    /// `n_samples` is zero or above [`MAX_SAMPLES`].
    #[error("number of samples must be in 1..={MAX_SAMPLES}, got {0}")]
    Samples(usize),
    /// The denoising steps are not in `1..=T`.
    #[error("{0}")]
    Steps(#[from] crate::diffusion::ScheduleError),
    /// The noise predictor failed at scheduler timestep `k`.
    #[error("noise predictor failed at timestep {k}: {source}")]
    Predictor {
        /// The scheduler timestep of the failed call.
        k: usize,
        /// The predictor's error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

/// One returned trajectory (serialisable for telemetry; a non-finite `c_risk` becomes
/// `null` in JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sample {
    /// Waypoints in the rover frame at planning time (metres). `H` of them, except for
    /// the filter, which returns the safe prefix (at least one waypoint; a trajectory
    /// whose first waypoint is unsafe becomes `[[0, 0]]`, standing still).
    pub waypoints: Vec<[f32; 2]>,
    /// `c_risk` of `waypoints` (non-finite values are reported as `+inf`).
    pub c_risk: f32,
    /// `c_risk` finite and `<= 0`.
    pub safe: bool,
    /// Steps at which guidance changed this sample (projection), or 1 if the filter cut it.
    pub interventions: u32,
    /// The sample ended as the stationary fallback `u = 0` (projection) or the filter cut
    /// it to `[[0, 0]]`.
    pub stationary: bool,
}

/// The result of one planning call.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlanOutput {
    /// The `N` trajectories, in sampling order.
    pub samples: Vec<Sample>,
    /// What the call did.
    pub stats: PlanStats,
}

/// The sampling chain of a traced call: the normalised samples (`N x 2H`, row-major) at
/// every diffusion time, `chain[0]` = `u^T` (the initial noise) ... `chain[T]` = `u^0`.
/// For the filter the chain is the unguided one (truncation happens afterwards).
pub type Chain = Vec<Vec<f32>>;

/// `c` counts as safe only if it is finite and `<= 0`.
#[inline]
pub fn is_safe(c: f32) -> bool {
    c.is_finite() && c <= 0.0
}

/// Risk evaluations with counting, timing and the non-finite rule.
struct RiskProbe<'a> {
    constraint: &'a dyn RiskConstraint,
    space: ActionSpace,
    waypoints: Vec<[f32; 2]>,
    grad: Vec<[f32; 2]>,
    evaluations: usize,
    gradients: usize,
    /// Evaluations at which projection's loops stop (see [`RISK_EVALUATION_BUDGET`]).
    budget: usize,
}

impl<'a> RiskProbe<'a> {
    /// The loops' share of the budget is spent.
    fn spent(&self) -> bool {
        self.evaluations + self.gradients >= self.budget
    }

    fn new(constraint: &'a dyn RiskConstraint, space: ActionSpace) -> Self {
        let h = space.horizon();
        Self {
            constraint,
            space,
            waypoints: vec![[0.0; 2]; h],
            grad: vec![[0.0; 2]; h],
            evaluations: 0,
            gradients: 0,
            budget: usize::MAX,
        }
    }

    /// `c_risk` of waypoints; `+inf` for non-finite input or output.
    fn c_waypoints(&mut self, waypoints: &[[f32; 2]]) -> f32 {
        if !waypoints
            .iter()
            .all(|p| p[0].is_finite() && p[1].is_finite())
        {
            return f32::INFINITY;
        }
        let c = self.constraint.c_risk(waypoints);
        self.evaluations += 1;
        if c.is_nan() { f32::INFINITY } else { c }
    }

    /// For deciding safety of a normalised sample. With `exact`, `c_risk` when safe and
    /// some positive value otherwise ([`RiskConstraint::c_risk_or_unsafe`]); without, the
    /// same decision with possibly an upper bound of `c_risk` as the value when safe
    /// ([`RiskConstraint::c_risk_bound`]).
    fn c_decide(&mut self, u: &[f32], exact: bool) -> f32 {
        let mut wp = std::mem::take(&mut self.waypoints);
        self.space.waypoints_into(u, &mut wp);
        let c = if wp.iter().all(|p| p[0].is_finite() && p[1].is_finite()) {
            let c = if exact {
                self.constraint.c_risk_or_unsafe(&wp)
            } else {
                self.constraint.c_risk_bound(&wp)
            };
            self.evaluations += 1;
            if c.is_nan() { f32::INFINITY } else { c }
        } else {
            f32::INFINITY
        };
        self.waypoints = wp;
        c
    }

    /// `c_risk` of a normalised sample.
    fn c(&mut self, u: &[f32]) -> f32 {
        let mut wp = std::mem::take(&mut self.waypoints);
        self.space.waypoints_into(u, &mut wp);
        let c = self.c_waypoints(&wp);
        self.waypoints = wp;
        c
    }

    /// `grad_u c_smooth(u)` into `grad_u`; returns false if anything was non-finite
    /// (then `grad_u` is filled with NaN so the sample is marked unsafe downstream).
    fn gradient(&mut self, u: &[f32], grad_u: &mut [f32]) -> bool {
        self.space.waypoints_into(u, &mut self.waypoints);
        if !self
            .waypoints
            .iter()
            .all(|p| p[0].is_finite() && p[1].is_finite())
        {
            grad_u.fill(f32::NAN);
            return false;
        }
        self.grad.fill([0.0; 2]);
        let v = self
            .constraint
            .c_risk_smooth(&self.waypoints, &mut self.grad);
        self.gradients += 1;
        self.space.pullback(&self.grad, grad_u);
        if v.is_nan() || !grad_u.iter().all(|g| g.is_finite()) {
            grad_u.fill(f32::NAN);
            return false;
        }
        true
    }

    fn first_unsafe(&mut self, waypoints: &[[f32; 2]]) -> Option<usize> {
        let r = self.constraint.first_unsafe(waypoints);
        self.evaluations += 1;
        r
    }
}

/// Algorithm 1's settings, unpacked.
#[derive(Debug, Clone, Copy)]
struct Projection {
    t1: usize,
    t2: usize,
    a: f32,
    max_rejections: u32,
    max_projection_iters: u32,
}

/// Plans `n_samples` trajectories with `method`, seeded by `rng`.
///
/// One batched `predict_noise` call per denoising step for all samples; the result
/// depends only on the inputs and the state of `rng` (time is measured, never used).
pub fn plan<P, R>(
    predictor: &mut P,
    constraint: &dyn RiskConstraint,
    method: &GuidanceMethod,
    n_samples: usize,
    rng: &mut R,
) -> Result<PlanOutput, PlanError>
where
    P: NoisePredictor + ?Sized,
    R: Rng + ?Sized,
{
    run(predictor, constraint, method, n_samples, None, rng, None)
}

/// [`plan`] with `steps` denoising steps instead of the model's `T` (a strided sampler,
/// [`crate::diffusion::NoiseSchedule::timesteps`]; each step is the DDPM posterior of
/// its jump, DDIM with `eta = 1`). `steps = T` is [`plan`] exactly. Algorithm 1's
/// thresholds `t1`, `t2` keep counting the model's diffusion time `t = k + 1`, so a
/// regime covers the same noise levels whatever the number of steps.
pub fn plan_steps<P, R>(
    predictor: &mut P,
    constraint: &dyn RiskConstraint,
    method: &GuidanceMethod,
    n_samples: usize,
    steps: usize,
    rng: &mut R,
) -> Result<PlanOutput, PlanError>
where
    P: NoisePredictor + ?Sized,
    R: Rng + ?Sized,
{
    run(
        predictor,
        constraint,
        method,
        n_samples,
        Some(steps),
        rng,
        None,
    )
}

/// [`plan`], also returning the whole sampling chain (for pictures and analysis).
pub fn plan_traced<P, R>(
    predictor: &mut P,
    constraint: &dyn RiskConstraint,
    method: &GuidanceMethod,
    n_samples: usize,
    rng: &mut R,
) -> Result<(PlanOutput, Chain), PlanError>
where
    P: NoisePredictor + ?Sized,
    R: Rng + ?Sized,
{
    let mut chain = Vec::new();
    let out = run(
        predictor,
        constraint,
        method,
        n_samples,
        None,
        rng,
        Some(&mut chain),
    )?;
    Ok((out, chain))
}

fn normal<R: Rng + ?Sized>(rng: &mut R) -> f32 {
    StandardNormal.sample(rng)
}

fn run<P, R>(
    predictor: &mut P,
    constraint: &dyn RiskConstraint,
    method: &GuidanceMethod,
    n: usize,
    denoising: Option<usize>,
    rng: &mut R,
    mut chain: Option<&mut Chain>,
) -> Result<PlanOutput, PlanError>
where
    P: NoisePredictor + ?Sized,
    R: Rng + ?Sized,
{
    let start = Instant::now();
    let schedule = predictor.schedule().clone();
    method.validate(schedule.steps())?;
    if n == 0 || n > MAX_SAMPLES {
        return Err(PlanError::Samples(n));
    }
    let space = *predictor.action_space();
    let timesteps = schedule.timesteps(denoising.unwrap_or(schedule.steps()))?;
    let steps = timesteps.len();
    let d = space.dim();

    let mut stats = PlanStats {
        method: method.name(),
        n_samples: n,
        steps,
        ..PlanStats::default()
    };
    let mut risk = RiskProbe::new(constraint, space);
    // The first proposals (N K) are always evaluated; the loops get the budget on top.
    risk.budget = RISK_EVALUATION_BUDGET + n * steps + 1;
    let zeros = vec![0.0f32; d];
    let stationary_c = risk.c(&zeros);
    stats.stationary_safe = is_safe(stationary_c);

    let projection = match *method {
        GuidanceMethod::Projection {
            t1,
            t2,
            a,
            max_rejections,
            max_projection_iters,
        } => Some(Projection {
            t1,
            t2,
            a,
            max_rejections,
            max_projection_iters,
        }),
        _ => None,
    };
    let eta = match *method {
        GuidanceMethod::Classifier { eta } => Some(eta),
        _ => None,
    };

    let mut u: Vec<f32> = (0..n * d).map(|_| normal(rng)).collect();
    let mut eps = vec![0.0f32; n * d];
    let mut next = vec![0.0f32; n * d];
    let mut mean = vec![0.0f32; d];
    let mut grad_u = vec![0.0f32; d];
    let mut last_c = vec![f32::INFINITY; n];
    let mut interventions = vec![0u32; n];
    let mut stationary = vec![false; n];
    let mut model_time = Duration::ZERO;
    if let Some(ch) = chain.as_deref_mut() {
        ch.push(u.clone());
    }

    for (step, &k) in timesteps.iter().enumerate() {
        let t = k + 1; // Algorithm 1's diffusion time.
        let t0 = Instant::now();
        let r = predictor.predict_noise(&u, n, k, &mut eps);
        model_time += t0.elapsed();
        stats.model_calls += 1;
        r.map_err(|e| PlanError::Predictor {
            k,
            source: Box::new(e),
        })?;

        let coeffs = schedule.step_coefficients_to(k, timesteps.get(step + 1).copied());
        let last_step = step + 1 == steps;
        for i in 0..n {
            let ui = &u[i * d..(i + 1) * d];
            let ei = &mut eps[i * d..(i + 1) * d];
            let finite_eps = ei.iter().all(|e| e.is_finite());
            if !finite_eps {
                stats.nonfinite_predictions += 1;
            }
            if let Some(eta) = eta
                && finite_eps
                && eta > 0.0
            {
                if !risk.gradient(ui, &mut grad_u) {
                    stats.nonfinite_gradients += 1;
                }
                for (e, g) in ei.iter_mut().zip(&grad_u) {
                    *e += eta * g;
                }
            }
            coeffs.mean_into(ui, ei, &mut mean);
            let out = &mut next[i * d..(i + 1) * d];
            match projection {
                None => {
                    for (o, m) in out.iter_mut().zip(&mean) {
                        let w = if coeffs.sigma > 0.0 { normal(rng) } else { 0.0 };
                        *o = m + coeffs.sigma * w;
                    }
                }
                Some(p) => {
                    let finite = finite_eps && mean.iter().all(|m| m.is_finite());
                    let step = StepInput {
                        t,
                        coeffs: &coeffs,
                        u_prev: ui,
                        mean: &mean,
                        finite,
                        exact: last_step,
                    };
                    let outcome = project(&p, &step, out, &mut risk, rng, &mut stats, stationary_c);
                    last_c[i] = outcome.c;
                    if outcome.intervened {
                        interventions[i] += 1;
                    }
                    stationary[i] = outcome.stationary;
                }
            }
        }
        std::mem::swap(&mut u, &mut next);
        if let Some(ch) = chain.as_deref_mut() {
            ch.push(u.clone());
        }
    }

    // Final trajectories.
    let mut samples = Vec::with_capacity(n);
    let mut safe_before = 0usize;
    for i in 0..n {
        let ui = &u[i * d..(i + 1) * d];
        let waypoints = space.waypoints(ui);
        let sample = match method {
            GuidanceMethod::Projection { .. } => {
                if interventions[i] == 0 {
                    safe_before += 1;
                }
                Sample {
                    waypoints,
                    c_risk: last_c[i],
                    safe: is_safe(last_c[i]),
                    interventions: interventions[i],
                    stationary: stationary[i],
                }
            }
            GuidanceMethod::Filter => {
                let f = truncate(&waypoints, &mut risk);
                if !f.cut {
                    safe_before += 1;
                } else {
                    stats.truncated += 1;
                }
                Sample {
                    waypoints: f.waypoints,
                    c_risk: f.c,
                    safe: is_safe(f.c),
                    interventions: u32::from(f.cut),
                    stationary: f.stationary,
                }
            }
            GuidanceMethod::None | GuidanceMethod::Classifier { .. } => {
                let c = risk.c_waypoints(&waypoints);
                if is_safe(c) {
                    safe_before += 1;
                }
                Sample {
                    waypoints,
                    c_risk: c,
                    safe: is_safe(c),
                    interventions: 0,
                    stationary: false,
                }
            }
        };
        samples.push(sample);
    }
    let safe_after = samples.iter().filter(|s| s.safe).count();
    stats.safe_fraction_before = safe_before as f32 / n as f32;
    stats.safe_fraction_after = safe_after as f32 / n as f32;
    stats.risk_evaluations = risk.evaluations;
    stats.gradient_evaluations = risk.gradients;
    let total = start.elapsed();
    stats.time.model = model_time;
    stats.time.total = total;
    stats.time.guidance = total.saturating_sub(model_time);
    Ok(PlanOutput { samples, stats })
}

/// What one sample brings to Algorithm 1 at diffusion time `t`.
struct StepInput<'a> {
    t: usize,
    coeffs: &'a StepCoefficients,
    /// `u^t`, the current sample (the "previous" sample of the projection).
    u_prev: &'a [f32],
    /// Posterior mean from `u^t` and the model's `eps` (computed once, re-used for
    /// every redraw of `w`: no extra model calls).
    mean: &'a [f32],
    /// Whether `eps` and `mean` are finite.
    finite: bool,
    /// Whether the value of the accepted sample is needed (the last step: it becomes the
    /// sample's `c_risk`); before it only the decision counts.
    exact: bool,
}

struct Outcome {
    c: f32,
    intervened: bool,
    stationary: bool,
}

#[derive(Clone, Copy)]
enum Regime {
    Rejection,
    Previous,
    SmallAction,
}

/// Algorithm 1 for one sample: writes `u^{t-1}` into `out`.
///
/// The first proposal is `mean + sigma w`. If unsafe, the regime of `t` acts, each loop
/// bounded; a loop that hits its bound hands over to the next regime, and the last one
/// to the stationary action `u = 0`.
fn project<R: Rng + ?Sized>(
    p: &Projection,
    s: &StepInput<'_>,
    out: &mut [f32],
    risk: &mut RiskProbe<'_>,
    rng: &mut R,
    stats: &mut PlanStats,
    stationary_c: f32,
) -> Outcome {
    let sigma = s.coeffs.sigma;
    let draw = |out: &mut [f32], rng: &mut R| {
        for (o, m) in out.iter_mut().zip(s.mean) {
            let w = if sigma > 0.0 { normal(rng) } else { 0.0 };
            *o = m + sigma * w;
        }
    };
    let stationary = |out: &mut [f32]| {
        out.fill(0.0);
        Outcome {
            c: stationary_c,
            intervened: true,
            stationary: true,
        }
    };
    if !s.finite {
        stats.fallbacks.nonfinite_to_stationary += 1;
        return stationary(out);
    }
    draw(out, rng);
    let c = risk.c_decide(out, s.exact);
    if is_safe(c) {
        return Outcome {
            c,
            intervened: false,
            stationary: false,
        };
    }
    stats.unsafe_proposals += 1;
    let mut regime = if s.t > p.t2 {
        Regime::Rejection
    } else if s.t > p.t1 {
        Regime::Previous
    } else {
        Regime::SmallAction
    };
    let done = |c: f32| Outcome {
        c,
        intervened: true,
        stationary: false,
    };
    loop {
        if risk.spent() {
            stats.budget_exhausted += 1;
            return stationary(out);
        }
        match regime {
            Regime::Rejection => {
                // Redrawing w is pointless when the step adds no noise.
                if sigma > 0.0 {
                    for _ in 0..p.max_rejections {
                        if risk.spent() {
                            stats.budget_exhausted += 1;
                            return stationary(out);
                        }
                        draw(out, rng);
                        stats.rejections += 1;
                        let c = risk.c_decide(out, s.exact);
                        if is_safe(c) {
                            return done(c);
                        }
                    }
                }
                stats.fallbacks.rejection_to_previous += 1;
                regime = Regime::Previous;
            }
            Regime::Previous => {
                for _ in 0..p.max_projection_iters {
                    if risk.spent() {
                        stats.budget_exhausted += 1;
                        return stationary(out);
                    }
                    for (o, up) in out.iter_mut().zip(s.u_prev) {
                        *o = (1.0 - p.a) * *o + p.a * up;
                    }
                    stats.previous_projections += 1;
                    let c = risk.c_decide(out, s.exact);
                    if is_safe(c) {
                        return done(c);
                    }
                }
                stats.fallbacks.previous_to_small_action += 1;
                regime = Regime::SmallAction;
            }
            Regime::SmallAction => {
                for _ in 0..p.max_projection_iters {
                    if risk.spent() {
                        stats.budget_exhausted += 1;
                        return stationary(out);
                    }
                    for o in out.iter_mut() {
                        *o *= 1.0 - p.a;
                    }
                    stats.small_action_projections += 1;
                    let c = risk.c_decide(out, s.exact);
                    if is_safe(c) {
                        return done(c);
                    }
                }
                stats.fallbacks.small_action_to_stationary += 1;
                return stationary(out);
            }
        }
    }
}

struct Truncated {
    waypoints: Vec<[f32; 2]>,
    c: f32,
    cut: bool,
    stationary: bool,
}

/// The safety filter: the prefix before the first unsafe (or non-finite) waypoint.
///
/// The prefix given by `first_unsafe` is checked again with `c_risk` and shortened
/// further until it is safe (so the guarantee does not depend on `first_unsafe` being
/// consistent with `c_risk`); an empty prefix becomes `[[0, 0]]` (standing still).
fn truncate(waypoints: &[[f32; 2]], risk: &mut RiskProbe<'_>) -> Truncated {
    let finite = waypoints
        .iter()
        .take_while(|p| p[0].is_finite() && p[1].is_finite())
        .count();
    let mut k = if finite > 0 {
        risk.first_unsafe(&waypoints[..finite])
            .map_or(finite, |i| i.min(finite))
    } else {
        0
    };
    let full = waypoints.len();
    while k > 0 {
        let c = risk.c_waypoints(&waypoints[..k]);
        if is_safe(c) {
            return Truncated {
                waypoints: waypoints[..k].to_vec(),
                c,
                cut: k < full,
                stationary: false,
            };
        }
        k -= 1;
    }
    let origin = [[0.0f32, 0.0]];
    let c = risk.c_waypoints(&origin);
    Truncated {
        waypoints: origin.to_vec(),
        c,
        cut: true,
        stationary: true,
    }
}
