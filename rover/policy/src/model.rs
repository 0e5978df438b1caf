//! The three ONNX models of one shipped policy and the noise predictor behind the
//! sampler's [`NoisePredictor`] trait.
//!
//! A model directory (`rover/models/<name>/`) holds `encoder.onnx`, `noise_pred.onnx`,
//! `dist.onnx` and `model.json` (written by `rover/training/train.py export`), whose
//! `config` must agree with this crate's sampler: squared-cosine schedule (offset 0.008,
//! max beta 0.999, clip_sample 1), the action space (horizon, symmetric scale). Inputs
//! and outputs (batch dimension dynamic, `float32`):
//!
//! | model | inputs | output |
//! |---|---|---|
//! | encoder | `obs (B, C, 3, S, S)` pixels 0..255, oldest frame first; `goal (B, 3, S, S)`; `goal_mask (B)` 1 = masked | `latent (B, D)` |
//! | noise_pred | `sample (N, H, 2)` normalised deltas; `timestep (N)` scheduler step `k`; `latent (N, D)` | `eps (N, H, 2)` |
//! | dist | `latent (B, D)` | `distance (B)` steps of 0.25 s |
//!
//! Where `model.json` has `encoder_split` (`rover/training/split_encoder.py`), the
//! directory also holds the encoder cut in two, which the policy uses instead of
//! `encoder.onnx` so that each camera frame is encoded once, not once per cycle it stays
//! in the context:
//!
//! | model | inputs | output |
//! |---|---|---|
//! | frame_enc | `frames (F, 3, S, S)` pixels 0..255 | `tokens (F, D)` |
//! | encoder_head | `tokens (B, C, D)`, oldest first; `last (B, 3, S, S)` the newest frame; `goal (B, 3, S, S)`; `goal_mask (B)` | `latent (B, D)` |

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::value::TensorRef;
use serde::Deserialize;

use super::PolicyError;
use super::image::resize_area;
use super::runtime;
use guidance::diffusion::{ActionSpace, NoisePredictor, NoiseSchedule};
use vehicle::Image;

/// Constants of `model.json`'s `config` that inference depends on.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ModelConfig {
    pub image_size: u32,
    pub context: usize,
    pub horizon: usize,
    pub scale_m: f32,
    pub steps: usize,
    pub cosine_offset: f64,
    pub max_beta: f64,
    pub clip_sample: f64,
    pub latent_dim: usize,
}

/// Multiply-accumulates per sample of one call, as counted by the exporter.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct Macs {
    pub encoder: u64,
    pub noise_pred_step: u64,
    pub dist: u64,
}

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ModelMeta {
    pub format: String,
    pub name: String,
    pub config: ModelConfig,
    pub macs_per_sample: Macs,
    /// How `noise_pred.onnx` was rewritten (absent: the plain export).
    #[serde(default)]
    pub noise_pred_graph: Option<NoisePredGraph>,
    /// The encoder split into `frame_enc.onnx` and `encoder_head.onnx` (absent: only
    /// `encoder.onnx`).
    #[serde(default)]
    pub encoder_split: Option<EncoderSplit>,
    /// `noise_pred.onnx` split into `noise_cond.onnx` and `noise_body.onnx` (absent: only
    /// `noise_pred.onnx`).
    #[serde(default)]
    pub noise_split: Option<NoiseSplitMeta>,
    /// The arrival threshold (steps) chosen for this model's distance head on the
    /// validation worlds, for heads whose label differs from recipe v3's (absent: the
    /// executive's default, chosen for the v3 heads). The rover and `rover-eval` use it
    /// unless told otherwise.
    #[serde(default)]
    pub arrival_steps: Option<f32>,
}

/// Largest arrival threshold accepted, steps: the distance head's labels are capped at
/// 20 (`max_goal_distance`), so a larger threshold would declare arrival everywhere.
pub const MAX_ARRIVAL_STEPS: f32 = 20.0;

/// Checks an arrival threshold against [`MAX_ARRIVAL_STEPS`]; `what` names it in the error.
pub fn check_arrival_steps(what: &str, v: f32) -> Result<(), String> {
    if v.is_finite() && (0.0..=MAX_ARRIVAL_STEPS).contains(&v) {
        Ok(())
    } else {
        Err(format!(
            "{what} must be a number of steps in [0, {MAX_ARRIVAL_STEPS}], got {v}"
        ))
    }
}

/// `model.json`'s `encoder_split`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct EncoderSplit {
    /// `rover/training/split_encoder.py vN`.
    pub split_by: String,
    /// Largest difference of the split's latent from `encoder.onnx`'s on the fixtures and
    /// random inputs, as checked when it was written.
    pub max_abs_err_vs_encoder: f64,
}

/// Largest `noise_split.film_width` accepted: it sizes the condition rows the policy keeps
/// (steps x width numbers; the shipped models have 2,560).
pub const MAX_FILM_WIDTH: usize = 1 << 16;

/// `model.json`'s `noise_split` (`rover/training/split_condition.py`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct NoiseSplitMeta {
    /// `rover/training/split_condition.py vN`.
    pub split_by: String,
    /// Numbers of FiLM parameters per condition row (`noise_cond.onnx`'s output width).
    pub film_width: usize,
    /// Calls on which the split's eps was checked identical to `noise_pred.onnx`'s.
    pub identical_calls_checked: usize,
}

/// `model.json`'s `noise_pred_graph`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct NoisePredGraph {
    /// `rover/training/optimize_onnx.py vN`.
    pub rewritten_by: String,
    /// Multiply-accumulates the rewritten graph executes per call (counted by
    /// `optimize_onnx.py --count-macs`; absent in older model directories).
    #[serde(default)]
    pub macs_per_call: Option<GraphMacs>,
}

/// `noise_pred_graph.macs_per_call`: a call with `n` samples and one shared condition row
/// executes `n * per_sample + shared` multiply-accumulates (the zeros of the rewritten
/// graph's conv matrices included: they are executed).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
pub struct GraphMacs {
    pub per_sample: u64,
    pub shared: u64,
}

impl GraphMacs {
    /// Executed MACs of one call with `n` samples sharing one condition row.
    pub fn call(&self, n: usize) -> u64 {
        self.per_sample * n as u64 + self.shared
    }
}

impl ModelMeta {
    /// Whether `noise_pred.onnx` takes one condition row shared by every sample
    /// (optimize_onnx.py v2 and later).
    pub fn shared_condition(&self) -> bool {
        self.noise_pred_graph.as_ref().is_some_and(|g| {
            g.rewritten_by
                .rsplit_once(" v")
                .and_then(|(_, v)| v.parse::<u32>().ok())
                .is_some_and(|v| v >= 2)
        })
    }
}

impl ModelMeta {
    /// Reads and checks `dir/model.json`.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        let path = dir.join("model.json");
        let bad = |reason: String| PolicyError::Meta {
            path: path.display().to_string(),
            reason,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        let meta: ModelMeta = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        if meta.format != "rgd-policy-v1" {
            return Err(bad(format!(
                "format {:?}, expected \"rgd-policy-v1\"",
                meta.format
            )));
        }
        let c = &meta.config;
        if (c.cosine_offset - guidance::diffusion::schedule::COSINE_OFFSET).abs() > 1e-12
            || (c.max_beta - guidance::diffusion::schedule::MAX_BETA).abs() > 1e-12
            || (c.clip_sample - 1.0).abs() > 1e-12
        {
            return Err(bad(format!(
                "schedule constants (offset {}, max beta {}, clip {}) differ from the \
                 sampler's squaredcos_cap_v2 (0.008, 0.999, 1)",
                c.cosine_offset, c.max_beta, c.clip_sample
            )));
        }
        if c.image_size == 0 || c.context == 0 || c.latent_dim == 0 {
            return Err(bad("image_size, context and latent_dim must be > 0".into()));
        }
        if let Some(v) = meta.arrival_steps {
            check_arrival_steps("arrival_steps", v).map_err(bad)?;
        }
        if let Some(split) = &meta.noise_split
            && !(1..=MAX_FILM_WIDTH).contains(&split.film_width)
        {
            return Err(bad(format!(
                "noise_split.film_width must be in [1, {MAX_FILM_WIDTH}], got {}",
                split.film_width
            )));
        }
        Ok(meta)
    }
}

/// One ONNX session with its file name (for errors).
#[derive(Debug)]
pub struct OnnxModel {
    session: Session,
    path: PathBuf,
}

impl OnnxModel {
    /// Loads `path` with `threads` intra-op threads and checks its input and output names.
    pub fn load(
        path: &Path,
        threads: usize,
        inputs: &[&str],
        outputs: &[&str],
    ) -> Result<Self, PolicyError> {
        let env = runtime::environment()?;
        let load = |reason: String| PolicyError::Load {
            path: path.display().to_string(),
            reason,
        };
        if !path.is_file() {
            return Err(load("no such file".into()));
        }
        let session = Session::builder(env)
            .map_err(|e| load(e.to_string()))?
            .with_intra_threads(threads.max(1))
            .map_err(|e| load(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| load(e.to_string()))?
            .commit_from_file(path)
            .map_err(|e| load(e.to_string()))?;
        let names: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
        let outs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
        if names != inputs || outs != outputs {
            return Err(load(format!(
                "inputs {names:?} -> outputs {outs:?}, expected {inputs:?} -> {outputs:?}"
            )));
        }
        Ok(Self {
            session,
            path: path.to_path_buf(),
        })
    }

    /// Runs with `f32` inputs `(name, shape, data)` and copies the single output into
    /// `out` (whose length must match).
    pub fn run(
        &mut self,
        inputs: &[(&str, &[usize], &[f32])],
        output: &str,
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let err = |reason: String| PolicyError::Run {
            model: name.clone(),
            reason,
        };
        let mut values = Vec::with_capacity(inputs.len());
        for (n, shape, data) in inputs {
            let t = TensorRef::from_array_view((shape.to_vec(), *data))
                .map_err(|e| err(format!("input {n}: {e}")))?;
            values.push((
                std::borrow::Cow::Borrowed(*n),
                ort::session::SessionInputValue::from(t),
            ));
        }
        let outputs = self.session.run(values).map_err(|e| err(e.to_string()))?;
        let v = outputs
            .get(output)
            .ok_or_else(|| err(format!("no output {output}")))?;
        let (_, data) = v
            .try_extract_tensor::<f32>()
            .map_err(|e| err(format!("output {output}: {e}")))?;
        if data.len() != out.len() {
            return Err(err(format!(
                "output {output} has {} numbers, expected {}",
                data.len(),
                out.len()
            )));
        }
        out.copy_from_slice(data);
        Ok(())
    }
}

/// The ONNX noise predictor `eps_theta(u, k | z)` with its conditioning latent.
#[derive(Debug)]
pub struct OnnxNoisePredictor {
    model: OnnxModel,
    schedule: NoiseSchedule,
    space: ActionSpace,
    latent_dim: usize,
    latent: Vec<f32>,
    batch_latent: Vec<f32>,
    timesteps: Vec<f32>,
    /// The graph broadcasts one condition row over the samples (`model.json`'s
    /// `noise_pred_graph.rewritten_by` is optimize_onnx.py v2 or later).
    shared_condition: bool,
    /// The condition graph and the body, where the directory has them.
    split: Option<NoiseSplit>,
    /// Whether [`NoisePredictor::predict_noise`] uses the split (where there is one).
    use_split: bool,
}

/// `noise_pred.onnx` as its condition path (`noise_cond.onnx`: step and latent -> FiLM
/// parameters) and the rest (`noise_body.onnx`: samples and FiLM parameters -> eps), with
/// the FiLM parameters of every step of the current latent, computed in one call the first
/// time a step is asked for after [`OnnxNoisePredictor::set_latent`]. A row of that call is
/// the row a call of its own computes (checked bit for bit by `split_condition.py` when it
/// wrote the pair, and by `the_split_noise_predictor_makes_the_same_decisions`), so the
/// planner's samples do not depend on the split.
#[derive(Debug)]
struct NoiseSplit {
    cond: OnnxModel,
    body: OnnxModel,
    width: usize,
    /// `steps x width` FiLM parameters of the current latent, step-major; empty until a
    /// step is asked for.
    table: Vec<f32>,
}

impl OnnxNoisePredictor {
    /// Sets the latent (length `latent_dim`) that conditions every following prediction.
    pub fn set_latent(&mut self, latent: &[f32]) -> Result<(), PolicyError> {
        if latent.len() != self.latent_dim {
            return Err(PolicyError::Shape(format!(
                "latent has {} numbers, the model takes {}",
                latent.len(),
                self.latent_dim
            )));
        }
        self.latent.clear();
        self.latent.extend_from_slice(latent);
        if let Some(split) = self.split.as_mut() {
            split.table.clear();
        }
        Ok(())
    }

    /// Noise of `n` samples with per-sample timesteps and latents (`latents`: `n x D`).
    pub fn predict_raw(
        &mut self,
        x: &[f32],
        timesteps: &[f32],
        latents: &[f32],
        n: usize,
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        let (h, d) = (self.space.horizon(), self.latent_dim);
        if x.len() != n * h * 2
            || out.len() != n * h * 2
            || timesteps.len() != n
            || latents.len() != n * d
        {
            return Err(PolicyError::Shape(format!(
                "noise prediction of {n} samples needs x and out of {} numbers, {n} timesteps, \
                 {} latent numbers; got {}, {}, {}, {}",
                n * h * 2,
                n * d,
                x.len(),
                out.len(),
                timesteps.len(),
                latents.len()
            )));
        }
        if n == 0 {
            return Ok(());
        }
        self.model.run(
            &[
                ("sample", &[n, h, 2], x),
                ("timestep", &[n], timesteps),
                ("latent", &[n, d], latents),
            ],
            "eps",
            out,
        )
    }
}

impl NoisePredictor for OnnxNoisePredictor {
    type Error = PolicyError;

    fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn action_space(&self) -> &ActionSpace {
        &self.space
    }

    /// The latent set by [`OnnxNoisePredictor::set_latent`] is given to every sample.
    fn predict_noise(
        &mut self,
        x: &[f32],
        n: usize,
        k: usize,
        out: &mut [f32],
    ) -> Result<(), PolicyError> {
        if self.latent.len() != self.latent_dim {
            return Err(PolicyError::Shape(
                "no latent set (call set_latent first)".into(),
            ));
        }
        if k >= self.schedule.steps() {
            return Err(PolicyError::Shape(format!(
                "timestep {k} outside the model's 0..{}",
                self.schedule.steps()
            )));
        }
        if !self.shared_condition {
            // A graph that takes a condition per sample (an older rewrite or the plain
            // export): repeat it.
            let mut lat = std::mem::take(&mut self.batch_latent);
            let mut ts = std::mem::take(&mut self.timesteps);
            lat.clear();
            for _ in 0..n {
                lat.extend_from_slice(&self.latent);
            }
            ts.clear();
            ts.resize(n, k as f32);
            let r = self.predict_raw(x, &ts, &lat, n, out);
            self.batch_latent = lat;
            self.timesteps = ts;
            return r;
        }
        let h = self.space.horizon();
        if x.len() != n * h * 2 || out.len() != n * h * 2 {
            return Err(PolicyError::Shape(format!(
                "noise prediction of {n} samples needs x and out of {} numbers; got {}, {}",
                n * h * 2,
                x.len(),
                out.len()
            )));
        }
        if n == 0 {
            return Ok(());
        }
        // Every sample shares the step and the latent: one condition row, broadcast by
        // the graph over the samples (optimize_onnx.py v2, item 6), so the condition
        // path runs once per step, not once per sample.
        let d = self.latent_dim;
        if self.use_split
            && let Some(split) = self.split.as_mut()
        {
            // With the split, once per latent for all the steps.
            let steps = self.schedule.steps();
            let w = split.width;
            if split.table.len() != steps * w {
                let ts: Vec<f32> = (0..steps).map(|k| k as f32).collect();
                let mut lat = std::mem::take(&mut self.batch_latent);
                lat.clear();
                for _ in 0..steps {
                    lat.extend_from_slice(&self.latent);
                }
                split.table.resize(steps * w, 0.0);
                let r = split.cond.run(
                    &[("timestep", &[steps], &ts), ("latent", &[steps, d], &lat)],
                    "film",
                    &mut split.table,
                );
                self.batch_latent = lat;
                if let Err(e) = r {
                    split.table.clear();
                    return Err(e);
                }
            }
            return split.body.run(
                &[
                    ("sample", &[n, h, 2], x),
                    ("film", &[1, w], &split.table[k * w..(k + 1) * w]),
                ],
                "eps",
                out,
            );
        }
        self.model.run(
            &[
                ("sample", &[n, h, 2], x),
                ("timestep", &[1], &[k as f32]),
                ("latent", &[1, d], &self.latent),
            ],
            "eps",
            out,
        )
    }
}

/// A shipped System 1 policy: encoder, noise predictor, distance head.
#[derive(Debug)]
pub struct Policy {
    meta: ModelMeta,
    encoder: OnnxModel,
    /// The split encoder, where the directory has one.
    split: Option<SplitEncoder>,
    /// Whether [`Policy::encode`] uses the split encoder (where there is one).
    use_split: bool,
    dist: OnnxModel,
    noise: OnnxNoisePredictor,
}

/// Camera frames whose tokens the split encoder keeps, per context frame: a frame stays
/// in the context for `C` cycles, so `C` entries would do; twice that leaves room for a
/// caller that alternates between two contexts.
const FRAME_CACHE_PER_CONTEXT: usize = 2;

/// System 1's encoder as a per-frame encoder and a head, with the tokens of the frames
/// seen last. A frame's token depends on that frame alone and is always computed alone
/// (a batch of one), so a kept token is the one that would be computed again: the latent
/// does not depend on what was kept.
#[derive(Debug)]
struct SplitEncoder {
    frame: OnnxModel,
    head: OnnxModel,
    /// (frame, its planes, its token), oldest first; at most `FRAME_CACHE_PER_CONTEXT * C`.
    kept: VecDeque<(Image, Vec<f32>, Vec<f32>)>,
    /// The last goal image and its planes.
    goal: Option<(Image, Vec<f32>)>,
}

impl SplitEncoder {
    fn encode(
        &mut self,
        cfg: &ModelConfig,
        context: &[Image],
        goal: Option<&Image>,
    ) -> Result<Vec<f32>, PolicyError> {
        let (c, d, s) = (cfg.context, cfg.latent_dim, cfg.image_size);
        let su = s as usize;
        let mut tokens = Vec::with_capacity(c * d);
        let mut last = 0;
        for img in context {
            if let Some(k) = self.kept.iter().position(|(i, _, _)| i == img) {
                tokens.extend_from_slice(&self.kept[k].2);
                last = k;
                continue;
            }
            let mut p = Vec::with_capacity(3 * su * su);
            planes(img, s, &mut p);
            let mut t = vec![0.0; d];
            self.frame
                .run(&[("frames", &[1, 3, su, su], &p)], "tokens", &mut t)?;
            tokens.extend_from_slice(&t);
            if self.kept.len() >= FRAME_CACHE_PER_CONTEXT * c {
                self.kept.pop_front();
            }
            self.kept.push_back((img.clone(), p, t));
            last = self.kept.len() - 1;
        }
        // `last`: the newest context frame's entry (just found or just kept; the frames
        // before it in this call cannot have pushed it out, there are at most C of them).
        let last = &self.kept[last].1;
        let g = match goal {
            Some(img) => {
                if self.goal.as_ref().is_none_or(|(i, _)| i != img) {
                    let mut p = Vec::with_capacity(3 * su * su);
                    planes(img, s, &mut p);
                    self.goal = Some((img.clone(), p));
                }
                self.goal.as_ref().map_or(last, |(_, p)| p)
            }
            None => last,
        };
        let mask = [if goal.is_some() { 0.0 } else { 1.0 }];
        let mut out = vec![0.0; d];
        self.head.run(
            &[
                ("tokens", &[1, c, d], &tokens),
                ("last", &[1, 3, su, su], last),
                ("goal", &[1, 3, su, su], g),
                ("goal_mask", &[1], &mask),
            ],
            "latent",
            &mut out,
        )?;
        Ok(out)
    }
}

/// Converts a camera image to the model's `(3, S, S)` planes, pixels 0..255, appended to
/// `out` (area-resampled to `S x S` first).
fn planes(img: &Image, s: u32, out: &mut Vec<f32>) {
    let img = resize_area(img, s, s);
    let n = (s * s) as usize;
    let base = out.len();
    out.resize(base + 3 * n, 0.0);
    for (i, p) in img.rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[base + c * n + i] = f32::from(p[c]);
        }
    }
}

impl Policy {
    /// Loads `dir/{encoder,noise_pred,dist}.onnx` and `dir/model.json`, one intra-op
    /// thread per model.
    pub fn load(dir: &Path) -> Result<Self, PolicyError> {
        Self::load_with_threads(dir, 1)
    }

    /// As [`Policy::load`] with `threads` intra-op threads.
    pub fn load_with_threads(dir: &Path, threads: usize) -> Result<Self, PolicyError> {
        let meta = ModelMeta::load(dir)?;
        let c = &meta.config;
        let schedule =
            NoiseSchedule::squaredcos_cap_v2(c.steps).map_err(|e| PolicyError::Meta {
                path: dir.join("model.json").display().to_string(),
                reason: e.to_string(),
            })?;
        let space =
            ActionSpace::new(c.horizon, [c.scale_m, c.scale_m]).map_err(|e| PolicyError::Meta {
                path: dir.join("model.json").display().to_string(),
                reason: e.to_string(),
            })?;
        let encoder = OnnxModel::load(
            &dir.join("encoder.onnx"),
            threads,
            &["obs", "goal", "goal_mask"],
            &["latent"],
        )?;
        let noise = OnnxModel::load(
            &dir.join("noise_pred.onnx"),
            threads,
            &["sample", "timestep", "latent"],
            &["eps"],
        )?;
        let dist = OnnxModel::load(&dir.join("dist.onnx"), threads, &["latent"], &["distance"])?;
        let split = match meta.encoder_split {
            Some(_) => Some(SplitEncoder {
                frame: OnnxModel::load(
                    &dir.join("frame_enc.onnx"),
                    threads,
                    &["frames"],
                    &["tokens"],
                )?,
                head: OnnxModel::load(
                    &dir.join("encoder_head.onnx"),
                    threads,
                    &["tokens", "last", "goal", "goal_mask"],
                    &["latent"],
                )?,
                kept: VecDeque::new(),
                goal: None,
            }),
            None => None,
        };
        let noise_split = match &meta.noise_split {
            Some(m) if meta.shared_condition() => Some(NoiseSplit {
                cond: OnnxModel::load(
                    &dir.join("noise_cond.onnx"),
                    threads,
                    &["timestep", "latent"],
                    &["film"],
                )?,
                body: OnnxModel::load(
                    &dir.join("noise_body.onnx"),
                    threads,
                    &["sample", "film"],
                    &["eps"],
                )?,
                width: m.film_width,
                table: Vec::new(),
            }),
            Some(_) => {
                return Err(PolicyError::Meta {
                    path: dir.join("model.json").display().to_string(),
                    reason: "noise_split needs a noise_pred.onnx rewritten by optimize_onnx.py \
                             v2 or later (one shared condition row)"
                        .into(),
                });
            }
            None => None,
        };
        let latent_dim = c.latent_dim;
        let shared_condition = meta.shared_condition();
        Ok(Self {
            meta,
            encoder,
            use_split: split.is_some(),
            split,
            dist,
            noise: OnnxNoisePredictor {
                model: noise,
                schedule,
                space,
                latent_dim,
                latent: Vec::new(),
                batch_latent: Vec::new(),
                timesteps: Vec::new(),
                shared_condition,
                use_split: noise_split.is_some(),
                split: noise_split,
            },
        })
    }

    /// `model.json`.
    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// The noise predictor (for the sampler), conditioned by its latent.
    pub fn noise_predictor(&mut self) -> &mut OnnxNoisePredictor {
        &mut self.noise
    }

    /// Whether the noise predictor passes one condition row shared by every sample (the
    /// default for a v2 graph) or repeats it per sample (the plain path, to check the
    /// faster one against). A graph older than v2 always repeats it.
    pub fn set_shared_condition(&mut self, shared: bool) {
        self.noise.shared_condition = shared && self.meta.shared_condition();
    }

    /// Whether [`Policy::encode`] runs the split encoder, keeping each frame's token
    /// (the default where the model directory has one), or `encoder.onnx` on the whole
    /// context every cycle (the plain path, to check the faster one against).
    pub fn set_split_encoder(&mut self, split: bool) {
        self.use_split = split && self.split.is_some();
    }

    /// Whether [`Policy::encode`] runs the split encoder.
    pub fn split_encoder(&self) -> bool {
        self.use_split
    }

    /// Whether the noise predictor runs the split graphs, the FiLM parameters of a
    /// cycle's steps computed once (the default where the model directory has them), or
    /// `noise_pred.onnx` every step (the plain path, to check the faster one against).
    pub fn set_split_noise(&mut self, split: bool) {
        self.noise.use_split = split && self.noise.split.is_some();
    }

    /// Whether the noise predictor runs the split graphs.
    pub fn split_noise(&self) -> bool {
        self.noise.use_split
    }

    /// Converts camera images to the model's `(3, S, S)` planes, pixels 0..255, appended
    /// to `out` (each image area-resampled to `S x S` first).
    pub fn push_planes(&self, img: &Image, out: &mut Vec<f32>) {
        planes(img, self.meta.config.image_size, out);
    }

    /// Latents of a batch given as model planes: `obs` `B x C x 3 x S x S`, `goal`
    /// `B x 3 x S x S`, `goal_mask` `B` (1 = goal masked, exploration mode).
    pub fn encode_raw(
        &mut self,
        obs: &[f32],
        goal: &[f32],
        goal_mask: &[f32],
    ) -> Result<Vec<f32>, PolicyError> {
        let c = &self.meta.config;
        let s = c.image_size as usize;
        let b = goal_mask.len();
        if obs.len() != b * c.context * 3 * s * s || goal.len() != b * 3 * s * s || b == 0 {
            return Err(PolicyError::Shape(format!(
                "encoder batch of {b}: obs needs {} numbers, goal {}; got {}, {}",
                b * c.context * 3 * s * s,
                b * 3 * s * s,
                obs.len(),
                goal.len()
            )));
        }
        let mut out = vec![0.0; b * c.latent_dim];
        self.encoder.run(
            &[
                ("obs", &[b, c.context, 3, s, s], obs),
                ("goal", &[b, 3, s, s], goal),
                ("goal_mask", &[b], goal_mask),
            ],
            "latent",
            &mut out,
        )?;
        Ok(out)
    }

    /// The latent of one planning cycle: `context` holds the last `C` camera images,
    /// oldest first (any size: they are area-resampled), `goal` the goal image or `None`
    /// for exploration mode (the goal is masked; the current frame fills its slot).
    pub fn encode(
        &mut self,
        context: &[Image],
        goal: Option<&Image>,
    ) -> Result<Vec<f32>, PolicyError> {
        let c = self.meta.config.context;
        if context.len() != c {
            return Err(PolicyError::Shape(format!(
                "the model takes {c} context frames, got {}",
                context.len()
            )));
        }
        if self.use_split
            && let Some(split) = self.split.as_mut()
        {
            return split.encode(&self.meta.config, context, goal);
        }
        let mut obs = Vec::new();
        for img in context {
            self.push_planes(img, &mut obs);
        }
        let mut g = Vec::new();
        self.push_planes(goal.unwrap_or(&context[c - 1]), &mut g);
        let mask = [if goal.is_some() { 0.0 } else { 1.0 }];
        self.encode_raw(&obs, &g, &mask)
    }

    /// Runs every model the planning cycle runs once, on zeros, at the shapes a cycle of
    /// `samples` samples gives them (the split encoder or the whole one, whichever
    /// [`Policy::encode`] uses; the temporal distance of one latent; the noise predictor
    /// at batch `samples`, split or not as it runs), so that ONNX Runtime's first-run work
    /// (its memory plan and buffers for those shapes) is done before the first cycle
    /// instead of in it.
    ///
    /// Nothing the cycle depends on changes: the runs bypass the split encoder's kept
    /// frames and the noise predictor's latent and condition rows, and ONNX Runtime's
    /// results do not depend on earlier runs (the evaluation's
    /// `a_warmed_up_executive_drives_as_a_cold_one`).
    pub fn warm_up(&mut self, samples: usize) -> Result<(), PolicyError> {
        let c = &self.meta.config;
        let (ctx, d, s) = (c.context, c.latent_dim, c.image_size as usize);
        let h = self.noise.space.horizon();
        let mut latent = vec![0.0; d];
        let image = vec![0.0; 3 * s * s];
        match self.split.as_mut() {
            Some(split) if self.use_split => {
                split
                    .frame
                    .run(&[("frames", &[1, 3, s, s], &image)], "tokens", &mut latent)?;
                split.head.run(
                    &[
                        ("tokens", &[1, ctx, d], &vec![0.0; ctx * d]),
                        ("last", &[1, 3, s, s], &image),
                        ("goal", &[1, 3, s, s], &image),
                        ("goal_mask", &[1], &[0.0]),
                    ],
                    "latent",
                    &mut latent,
                )?;
            }
            _ => {
                self.encoder.run(
                    &[
                        ("obs", &[1, ctx, 3, s, s], &vec![0.0; ctx * 3 * s * s]),
                        ("goal", &[1, 3, s, s], &image),
                        ("goal_mask", &[1], &[0.0]),
                    ],
                    "latent",
                    &mut latent,
                )?;
            }
        }
        self.dist
            .run(&[("latent", &[1, d], &latent)], "distance", &mut [0.0])?;
        let noise = &mut self.noise;
        if samples > 0
            && noise.use_split
            && noise.shared_condition
            && let Some(split) = noise.split.as_mut()
        {
            let (n, t, w) = (samples, noise.schedule.steps(), split.width);
            let mut film = vec![0.0; t * w];
            split.cond.run(
                &[
                    ("timestep", &[t], &vec![0.0; t]),
                    ("latent", &[t, d], &vec![0.0; t * d]),
                ],
                "film",
                &mut film,
            )?;
            split.body.run(
                &[
                    ("sample", &[n, h, 2], &vec![0.0; n * h * 2]),
                    ("film", &[1, w], &film[..w]),
                ],
                "eps",
                &mut vec![0.0; n * h * 2],
            )?;
        } else if samples > 0 {
            let n = samples;
            let cond = if self.noise.shared_condition { 1 } else { n };
            let mut out = vec![0.0; n * h * 2];
            self.noise.model.run(
                &[
                    ("sample", &[n, h, 2], &vec![0.0; n * h * 2]),
                    ("timestep", &[cond], &vec![0.0; cond]),
                    ("latent", &[cond, d], &vec![0.0; cond * d]),
                ],
                "eps",
                &mut out,
            )?;
        }
        Ok(())
    }

    /// Temporal distance (steps of 0.25 s) of a batch of latents (`B x D`).
    pub fn distance(&mut self, latents: &[f32]) -> Result<Vec<f32>, PolicyError> {
        let d = self.meta.config.latent_dim;
        if latents.is_empty() || !latents.len().is_multiple_of(d) {
            return Err(PolicyError::Shape(format!(
                "latents must be a non-empty multiple of {d} numbers, got {}",
                latents.len()
            )));
        }
        let b = latents.len() / d;
        let mut out = vec![0.0; b];
        self.dist
            .run(&[("latent", &[b, d], latents)], "distance", &mut out)?;
        Ok(out)
    }
}
