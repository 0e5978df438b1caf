//! The privileged expert and the driving data System 1 is trained on.
//!
//! - [`planner`]: [`Expert`], A* on the ground-truth traversability grid
//!   ([`sim::ground_truth`]) through a random via-point, with line-of-sight and
//!   Chaikin smoothing.
//! - [`drive`]: one drive, sampled and driven by the rover's own waypoint controller in
//!   [`sim::Sim`], recording model frames, poses, waypoint labels and commands.
//! - [`dataset`]: the on-disk format (`index.json` + `.npy` arrays per drive).
//! - [`npy`]: NumPy `.npy` reading and writing.
//!
//! The expert reads ground truth (hazard footprints, true slopes): it is for making
//! training data only, never for the autonomy. See `rover/training/README.md`.

pub mod dataset;
pub mod drive;
pub mod npy;
pub mod planner;

pub use drive::{CYCLE_S, Drive, DriveError, DriveSpec, HORIZON, SPACING_M, run_drive};
pub use planner::{Expert, ExpertConfig, ExpertPath};

#[cfg(test)]
mod tests;
