//! System 1 policy over ONNX Runtime.
//!
//! - [`image`]: the model's input frames (area resampling to 64 x 64).

pub mod image;
