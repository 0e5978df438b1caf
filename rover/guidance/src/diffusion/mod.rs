//! System 1's sampling machinery: the DDPM schedule, the action space and the
//! noise-predictor seam.
//!
//! - [`schedule`]: the `squaredcos_cap_v2` schedule and the reverse step with
//!   `clip_sample` (epsilon prediction), as diffusers' `DDPMScheduler` that NoMaD uses.
//! - [`action`]: `H` waypoints as symmetric-normalised 2-D deltas (`u = 0` is standing
//!   still), waypoints by cumulative sum, and the chain rule back to normalised space.
//! - [`predictor`]: [`NoisePredictor`], the batched `eps_theta(u, k | z)` interface the
//!   ONNX model and analytic models implement.
//! - [`mixture`]: [`MixturePredictor`], the exact `eps` of a Gaussian-mixture target.
//!
//! The guided sampler itself (vanilla, classifier, filter, projection) is
//! [`crate`].

pub mod action;
pub mod mixture;
pub mod predictor;
pub mod schedule;

pub use action::{ActionSpace, ActionSpaceError, NOMAD_HORIZON};
pub use mixture::{MixtureComponent, MixtureError, MixturePredictor};
pub use predictor::NoisePredictor;
pub use schedule::{NOMAD_TRAIN_STEPS, NoiseSchedule, ScheduleError, StepCoefficients};
