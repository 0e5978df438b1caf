//! The on-disk format of the driving data (what `gen-drives` writes and
//! `rover/training/train.py` reads).
//!
//! ```text
//! OUT/index.json              format, constants, scenarios, one entry per drive
//! OUT/drive_NNNNN/images.npy      (T, 64, 64, 3) uint8   model frames, RGB, row-major
//! OUT/drive_NNNNN/poses.npy       (T, 3) float32         x m, y m, yaw rad (world frame)
//! OUT/drive_NNNNN/waypoints.npy   (T, 8, 2) float32      expert waypoints, rover frame, m
//! OUT/drive_NNNNN/commands.npy    (T, 2) float32         v m/s, omega rad/s
//! OUT/drive_NNNNN/goal_image.npy  (64, 64, 3) uint8      frame from the goal-image pose
//! ```
//!
//! Frame `t` was taken at `t * 0.25 s`. Of the expert's drives (`"driver": "expert"`) only
//! those that reached their goal without a safety failure are written (the index lists
//! the others with `"written": false`). Learner drives (`"driver": "policy"`, written by
//! `rover-dagger`: System 1 drives, the expert labels) are written whatever their
//! outcome, up to the failure or the time limit: the states before a failure, labelled
//! with the expert's way out, are what they are for. Their `commands.npy` holds the
//! body's mean velocity over each cycle `(v m/s, omega rad/s)`, not a command.

use std::path::Path;

use serde::Serialize;
use thiserror::Error;

use super::drive::{CYCLE_S, Drive, HORIZON, SPACING_M};
use super::npy::{self, NpyError};
use policy::image::MODEL_IMAGE_SIZE;

/// Format tag in `index.json`.
pub const FORMAT: &str = "rgd-drives-v1";

/// Errors writing the data.
#[derive(Debug, Error)]
pub enum DatasetError {
    #[error(transparent)]
    Npy(#[from] NpyError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("index: {0}")]
    Json(#[from] serde_json::Error),
}

/// One drive's entry in `index.json`.
#[derive(Debug, Clone, Serialize)]
pub struct DriveEntry {
    pub index: u64,
    pub scenario: String,
    /// Sub-directory (`drive_NNNNN`), written or not.
    pub dir: String,
    pub written: bool,
    pub frames: usize,
    pub reached: bool,
    pub failure: Option<String>,
    pub start: [f64; 3],
    pub goal: [f64; 2],
    pub via: Option<[f64; 2]>,
    pub side: i8,
    pub margin_m: f64,
    pub distance_m: f64,
    /// Who drove: `expert` (`gen-drives`) or `policy` (`rover-dagger`).
    pub driver: &'static str,
}

/// `index.json`.
#[derive(Debug, Clone, Serialize)]
pub struct Index {
    pub format: &'static str,
    pub seed: u64,
    pub image_size: u32,
    pub horizon: usize,
    pub spacing_m: f64,
    pub cycle_s: f64,
    pub scenarios: Vec<String>,
    /// The radius at which each drive ended (`gen-drives --end-within`); absent: the
    /// world's goal tolerance.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub end_within_m: Option<f64>,
    pub drives: Vec<DriveEntry>,
}

impl Index {
    /// An empty index with the format constants.
    pub fn new(seed: u64, scenarios: Vec<String>) -> Self {
        Self {
            format: FORMAT,
            seed,
            image_size: MODEL_IMAGE_SIZE,
            horizon: HORIZON,
            spacing_m: SPACING_M,
            cycle_s: CYCLE_S,
            scenarios,
            end_within_m: None,
            drives: Vec::new(),
        }
    }

    /// The index of the drives `entries` gives (`None`: a drive without a path, not
    /// listed), and how many had no path.
    pub fn of_drives(
        seed: u64,
        scenarios: Vec<String>,
        entries: impl IntoIterator<Item = Option<DriveEntry>>,
    ) -> (Self, usize) {
        let mut index = Self::new(seed, scenarios);
        let mut no_path = 0;
        for e in entries {
            match e {
                Some(e) => index.drives.push(e),
                None => no_path += 1,
            }
        }
        (index, no_path)
    }

    /// Writes `index.json` into `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), DatasetError> {
        let path = dir.join("index.json");
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(&path, text).map_err(|source| DatasetError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

/// The sub-directory name of drive `index`.
pub fn drive_dir(index: u64) -> String {
    format!("drive_{index:05}")
}

/// Writes one expert drive's arrays into `out/drive_NNNNN/` (when it reached its goal
/// without a failure) and returns its index entry.
pub fn write_drive(
    out: &Path,
    index: u64,
    scenario: &str,
    drive: &Drive,
) -> Result<DriveEntry, DatasetError> {
    let written = drive.reached && drive.failure.is_none();
    write_arrays(out, index, scenario, drive, written, "expert")
}

/// Writes one learner drive (System 1 drove, the expert labelled) whatever its outcome,
/// when it has a frame, and returns its index entry.
pub fn write_learner_drive(
    out: &Path,
    index: u64,
    scenario: &str,
    drive: &Drive,
) -> Result<DriveEntry, DatasetError> {
    let written = !drive.frames.is_empty();
    write_arrays(out, index, scenario, drive, written, "policy")
}

fn write_arrays(
    out: &Path,
    index: u64,
    scenario: &str,
    drive: &Drive,
    written: bool,
    driver: &'static str,
) -> Result<DriveEntry, DatasetError> {
    let name = drive_dir(index);
    if written {
        let dir = out.join(&name);
        std::fs::create_dir_all(&dir).map_err(|source| DatasetError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        let t = drive.frames.len();
        let s = MODEL_IMAGE_SIZE as usize;
        let images: Vec<u8> = drive
            .frames
            .iter()
            .flat_map(|f| f.rgb.iter().copied())
            .collect();
        npy::write(&dir.join("images.npy"), &[t, s, s, 3], &images)?;
        let poses: Vec<f32> = drive.poses.iter().flatten().copied().collect();
        npy::write(&dir.join("poses.npy"), &[t, 3], &poses)?;
        let wps: Vec<f32> = drive
            .waypoints
            .iter()
            .flatten()
            .flatten()
            .copied()
            .collect();
        npy::write(&dir.join("waypoints.npy"), &[t, HORIZON, 2], &wps)?;
        let cmds: Vec<f32> = drive.commands.iter().flatten().copied().collect();
        npy::write(&dir.join("commands.npy"), &[t, 2], &cmds)?;
        npy::write(
            &dir.join("goal_image.npy"),
            &[s, s, 3],
            &drive.goal_image.rgb,
        )?;
    }
    Ok(DriveEntry {
        index,
        scenario: scenario.to_string(),
        dir: name,
        written,
        frames: drive.frames.len(),
        reached: drive.reached,
        failure: drive.failure.clone(),
        start: [drive.spec.start.x, drive.spec.start.y, drive.spec.start.yaw],
        goal: drive.spec.goal,
        via: drive.path.via,
        side: drive.path.side,
        margin_m: drive.path.margin_m,
        distance_m: drive.distance_m,
        driver,
    })
}
