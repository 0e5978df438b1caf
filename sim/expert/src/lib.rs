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

pub use drive::{
    CYCLE_S, Drive, DriveError, DriveSpec, HORIZON, SPACING_M, run_drive, run_drive_to,
};
pub use planner::{Expert, ExpertConfig, ExpertPath};

/// The worlds drives are made in: each scenario file loaded (it must have a `[trials]`
/// section, whose regions the starts and goals are drawn from), with its expert and its
/// name (the file stem), in the order given.
pub fn load_drive_worlds(
    paths: &[std::path::PathBuf],
    cfg: &ExpertConfig,
) -> anyhow::Result<Vec<(std::sync::Arc<sim::World>, Expert, String)>> {
    use anyhow::Context;
    paths
        .iter()
        .map(|path| {
            let w =
                sim::World::load(path).with_context(|| format!("loading {}", path.display()))?;
            if w.trials.is_none() {
                anyhow::bail!(
                    "{}: no [trials] section (start/goal regions needed)",
                    path.display()
                );
            }
            let expert = Expert::new(&w, cfg.clone());
            let name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| path.display().to_string());
            Ok((std::sync::Arc::new(w), expert, name))
        })
        .collect()
}

#[cfg(test)]
mod tests;
