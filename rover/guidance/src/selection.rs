//! Choosing the one trajectory to execute among the `N` samples.

use serde::{Deserialize, Serialize};

use super::sampler::{PlanOutput, Sample};

/// Below this length (metres) the mean endpoint gives no direction and
/// [`SelectionRule::MaxProgress`] falls back to the distance from the start.
pub const MIN_DIRECTION_LENGTH: f32 = 0.01;

/// A rule that picks the trajectory to execute.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum SelectionRule {
    /// NoMaD's rule: the first sample, whatever it is (the caller must still check
    /// [`super::Sample::safe`]).
    FirstSample,
    /// The first sample with `c_risk <= 0`.
    FirstSafe,
    /// Among the safe samples, the one whose last waypoint goes furthest along the mean
    /// direction of all `N` endpoints (the policy's consensus heading, which for an image
    /// goal is the only goal direction the planner knows); if the mean endpoint is
    /// shorter than [`MIN_DIRECTION_LENGTH`], the one ending furthest from the start.
    /// Ties go to the lowest index. Why: projection shrinks unsafe samples towards the
    /// start and the filter cuts them short, so the first sample is often a stub (or
    /// the stationary fallback) while other samples found a safe way forward.
    #[default]
    MaxProgress,
}

/// The index of the trajectory to execute, or `None` when the rule finds none (no
/// samples, or no safe sample for the rules that need one: the rover should stop).
pub fn select(output: &PlanOutput, rule: SelectionRule) -> Option<usize> {
    select_admissible(output, rule, |s| s.safe)
}

/// [`select`] with the rule's "safe" replaced by `admissible`. A method without a safety
/// check (no guidance, classifier guidance) admits every sample, so the same rule picks
/// among all of them as it picks among the safe ones of a guarded method: the rule is
/// then the same for every method and only the guidance differs.
pub fn select_admissible(
    output: &PlanOutput,
    rule: SelectionRule,
    admissible: impl Fn(&Sample) -> bool,
) -> Option<usize> {
    let samples = &output.samples;
    match rule {
        SelectionRule::FirstSample => (!samples.is_empty()).then_some(0),
        SelectionRule::FirstSafe => samples.iter().position(&admissible),
        SelectionRule::MaxProgress => {
            let end = |w: &[[f32; 2]]| w.last().copied().unwrap_or([0.0, 0.0]);
            let n = samples.len().max(1) as f32;
            let mut mean = [0.0f32; 2];
            for s in samples {
                let e = end(&s.waypoints);
                if e[0].is_finite() && e[1].is_finite() {
                    mean[0] += e[0] / n;
                    mean[1] += e[1] / n;
                }
            }
            let len = mean[0].hypot(mean[1]);
            let progress = |e: [f32; 2]| {
                if len >= MIN_DIRECTION_LENGTH {
                    (e[0] * mean[0] + e[1] * mean[1]) / len
                } else {
                    e[0].hypot(e[1])
                }
            };
            let mut best: Option<(usize, f32)> = None;
            for (i, s) in samples.iter().enumerate() {
                if !admissible(s) {
                    continue;
                }
                let p = progress(end(&s.waypoints));
                if !p.is_finite() {
                    continue;
                }
                if best.is_none_or(|(_, b)| p > b) {
                    best = Some((i, p));
                }
            }
            best.map(|(i, _)| i)
        }
    }
}
