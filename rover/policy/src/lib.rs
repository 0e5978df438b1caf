//! System 1: the NoMaD-style diffusion policy, run through ONNX Runtime (ort).
//!
//! - [`image`]: the model's input frames (area resampling to 64 x 64).
//! - [`runtime`]: finding the ONNX Runtime library of the PyPI wheel and the process's
//!   single ort environment.
//! - [`model`]: [`Policy`] (encoder, distance head) and [`OnnxNoisePredictor`], the
//!   noise predictor behind [`guidance::diffusion::NoisePredictor`].
//!
//! Models, their card and how they were trained: `rover/models/MODEL_CARD.md`,
//! `rover/training/README.md`.

pub mod image;
pub mod model;
pub mod runtime;

pub use model::{
    GraphMacs, MAX_ARRIVAL_STEPS, ModelConfig, ModelMeta, OnnxModel, OnnxNoisePredictor, Policy,
    check_arrival_steps,
};

use thiserror::Error;

/// Errors of the policy.
#[derive(Debug, Clone, Error)]
pub enum PolicyError {
    /// The ONNX Runtime library is missing or unusable (the message says how to fix it).
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// A model file is missing or cannot be loaded.
    #[error("model {path}: {reason}")]
    Load { path: String, reason: String },
    /// `model.json` is missing, malformed or disagrees with the sampler.
    #[error("model description {path}: {reason}")]
    Meta { path: String, reason: String },
    /// A model run failed.
    #[error("running {model}: {reason}")]
    Run { model: String, reason: String },
    /// Inputs of the wrong size.
    #[error("shape: {0}")]
    Shape(String),
}

/// The shipped base model's directory: `$RGD_MODEL_DIR` when set, else
/// `rover/models/v3-base-s0` of the source tree this binary was built from, else
/// `rover/models/v3-base-s0` under the working directory (the model set 0 of recipe v3,
/// whose arrival threshold was chosen on the validation worlds; `docs/results.md`).
pub fn default_model_dir() -> Result<std::path::PathBuf, PolicyError> {
    if let Some(d) = std::env::var_os("RGD_MODEL_DIR") {
        return Ok(d.into());
    }
    let candidates = [
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/v3-base-s0"),
        std::path::PathBuf::from("rover/models/v3-base-s0"),
    ];
    candidates
        .iter()
        .find(|c| c.join("model.json").is_file())
        .cloned()
        .ok_or_else(|| PolicyError::Load {
            path: candidates[0].display().to_string(),
            reason: "no shipped model found; pass --model DIR or set RGD_MODEL_DIR".into(),
        })
}
