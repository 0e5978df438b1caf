//! `rover replay --verify FILE.mcap`: re-runs the autonomy on a flight recording's inputs
//! and compares every recorded decision.

use std::path::{Path, PathBuf};

use autonomy::executive::Executive;
use autonomy::recorder::{FlightLog, ReplaySummary, model_digest, verify};

/// Verifies `file` with the model in `model` (default: the directory the recording
/// names). Errors when the file or the model cannot be used.
pub fn verify_file(file: &Path, model: Option<PathBuf>) -> anyhow::Result<ReplaySummary> {
    let log = FlightLog::read(file)?;
    if let Some(why) = &log.truncated {
        tracing::warn!(
            "{} ends early ({why}); verifying the {} complete records",
            file.display(),
            log.records.len()
        );
    }
    let h = &log.header;
    let model = model.unwrap_or_else(|| h.model.clone());
    let digest = model_digest(&model);
    if digest != h.model_digest {
        anyhow::bail!(
            "the model in {} is not the one the recording was made with (SHA-256 {} against {}); pass --model DIR",
            model.display(),
            &digest[..12.min(digest.len())],
            &h.model_digest[..12.min(h.model_digest.len())]
        );
    }
    let policy = autonomy::mission::load_policy(&model)?;
    let mut exec = Executive::new(policy, h.capability, h.start, h.config.clone())?;
    Ok(verify(&mut exec, &log)?)
}
