//! Tests of the ONNX policy against the Python onnxruntime fixtures shipped with each
//! model. They need the ONNX Runtime library of the PyPI wheel (`scripts/setup`
//! installs it into `.venv`; CI has it).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use expert::npy;
use guidance::diffusion::NoisePredictor;
use guidance::testing::DiscObstacles;
use guidance::{GuidanceMethod, plan};
use policy::*;
use vehicle::Image;

/// Shipped models with fixtures.
const MODELS: [&str; 17] = [
    "base",
    "finetuned",
    "base-s1",
    "base-s2",
    "finetuned-v2-s1",
    "v3-base-s0",
    "v3-base-s1",
    "v3-base-s2",
    "v3-finetuned-s0",
    "v3-finetuned-s1",
    "v3-finetuned-s2",
    "v4-finetuned-dagger-s0",
    "v4-finetuned-dagger-s1",
    "v4-finetuned-dagger-s2",
    "v5-base-s0",
    "v5-base-s1",
    "v5-base-s2",
];

/// Largest accepted |Rust - Python| difference: absolute 1e-4 plus 1e-4 relative to the
/// value (both run the same ONNX Runtime CPU kernels, so differences are float rounding
/// of thread/partitioning order; measured below 1e-5).
fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-4 + 1e-4 * b.abs()
}

fn model_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../rover/models")
        .join(name)
}

fn models() -> Vec<&'static str> {
    MODELS
        .iter()
        .copied()
        .filter(|m| model_dir(m).join("model.json").is_file())
        .collect()
}

fn f32s(name: &str, key: &str) -> npy::Array<f32> {
    npy::read(&model_dir(name).join("fixtures").join(format!("{key}.npy"))).unwrap()
}

fn u8s_as_f32(name: &str, key: &str) -> (Vec<usize>, Vec<f32>) {
    let a: npy::Array<u8> =
        npy::read(&model_dir(name).join("fixtures").join(format!("{key}.npy"))).unwrap();
    (a.shape, a.data.iter().map(|&x| f32::from(x)).collect())
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let worst = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("{what}: max |Rust - reference| = {worst:e}");
    assert!(
        got.iter().zip(want).all(|(a, b)| close(*a, *b)),
        "{what}: max |diff| {worst}"
    );
}

#[test]
fn the_base_model_is_shipped() {
    assert!(models().contains(&"base"), "rover/models/base is missing");
}

#[test]
fn outputs_match_python_onnxruntime_fixtures() {
    for m in models() {
        let mut p = Policy::load(&model_dir(m)).unwrap();
        let (shape, obs) = u8s_as_f32(m, "obs");
        let (_, goal) = u8s_as_f32(m, "goal");
        let mask = f32s(m, "goal_mask").data;
        assert_eq!(shape[0], mask.len());
        let latent = p.encode_raw(&obs, &goal, &mask).unwrap();
        assert_close(&format!("{m} encoder"), &latent, &f32s(m, "latent").data);
        // The split encoder (each frame's token kept, as the planner encodes) on the same
        // frames, given as camera images of the model's size, one sample at a time.
        if p.split_encoder() {
            let c = shape[1];
            let plane = 3 * shape[3] * shape[4];
            let image = |planes: &[f32]| {
                let n = shape[3] * shape[4];
                let mut img = Image::new(shape[4] as u32, shape[3] as u32);
                for i in 0..n {
                    for ch in 0..3 {
                        img.rgb[3 * i + ch] = planes[ch * n + i] as u8;
                    }
                }
                img
            };
            let mut split = Vec::new();
            for (b, &masked) in mask.iter().enumerate() {
                let ctx: Vec<Image> = (0..c)
                    .map(|k| image(&obs[(b * c + k) * plane..(b * c + k + 1) * plane]))
                    .collect();
                let g = image(&goal[b * plane..(b + 1) * plane]);
                let goal = (masked == 0.0).then_some(&g);
                split.extend(p.encode(&ctx, goal).unwrap());
            }
            assert_close(
                &format!("{m} split encoder"),
                &split,
                &f32s(m, "latent").data,
            );
        }
        let dist = p.distance(&f32s(m, "latent").data).unwrap();
        assert_close(&format!("{m} dist"), &dist, &f32s(m, "distance").data);
        let x = f32s(m, "sample");
        let n = x.shape[0];
        let mut eps = vec![0.0; x.data.len()];
        p.noise_predictor()
            .predict_raw(
                &x.data,
                &f32s(m, "timestep").data,
                &f32s(m, "noise_latent").data,
                n,
                &mut eps,
            )
            .unwrap();
        assert_close(&format!("{m} noise_pred"), &eps, &f32s(m, "eps").data);
    }
}

/// The planner's path (one condition row shared by every sample, broadcast in the graph)
/// gives the noise of the per-sample path with the condition repeated, for both models.
#[test]
fn a_shared_condition_gives_the_per_sample_noise() {
    for m in models() {
        let mut p = Policy::load(&model_dir(m)).unwrap();
        assert!(
            p.meta().shared_condition(),
            "{m}: noise_pred.onnx is not the v2 rewrite"
        );
        let latent = f32s(m, "latent");
        let d = latent.shape[1];
        let np = p.noise_predictor();
        np.set_latent(&latent.data[..d]).unwrap();
        let h2 = np.action_space().dim();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for n in [1usize, 8, 50, 200] {
            let x: Vec<f32> = (0..n * h2)
                .map(|_| {
                    rand_distr::Distribution::<f32>::sample(&rand_distr::StandardNormal, &mut rng)
                })
                .collect();
            for k in [0usize, 4, 9] {
                let mut shared = vec![0.0; n * h2];
                np.predict_noise(&x, n, k, &mut shared).unwrap();
                let mut per = vec![0.0; n * h2];
                let lat: Vec<f32> = (0..n).flat_map(|_| latent.data[..d].to_vec()).collect();
                np.predict_raw(&x, &vec![k as f32; n], &lat, n, &mut per)
                    .unwrap();
                assert_close(
                    &format!("{m} N={n} k={k} shared vs per sample"),
                    &shared,
                    &per,
                );
            }
        }
    }
}

/// Where a model has the split noise predictor (`noise_cond.onnx` + `noise_body.onnx`),
/// it gives exactly `noise_pred.onnx`'s noise, bit for bit: every step of two latents in
/// the sampler's order (the FiLM parameters of all the steps come from one call), at the
/// batch sizes the planner and the benches use.
#[test]
fn the_split_noise_predictor_gives_noise_pred_onnx_noise() {
    let split: Vec<_> = models()
        .into_iter()
        .filter(|m| model_dir(m).join("noise_body.onnx").is_file())
        .collect();
    assert!(split.contains(&"base"), "the base model has the split");
    for m in split {
        let mut fast = Policy::load(&model_dir(m)).unwrap();
        assert!(
            fast.split_noise(),
            "{m}: model.json does not name the split"
        );
        let mut plain = Policy::load(&model_dir(m)).unwrap();
        plain.set_split_noise(false);
        let latent = f32s(m, "latent");
        let d = latent.shape[1];
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for z in latent.data.chunks_exact(d).take(2) {
            let (a, b) = (fast.noise_predictor(), plain.noise_predictor());
            a.set_latent(z).unwrap();
            b.set_latent(z).unwrap();
            let h2 = a.action_space().dim();
            for k in (0..a.schedule().steps()).rev() {
                for n in [1usize, 8, 50, 200] {
                    let x: Vec<f32> = (0..n * h2)
                        .map(|_| {
                            rand_distr::Distribution::<f32>::sample(
                                &rand_distr::StandardNormal,
                                &mut rng,
                            )
                        })
                        .collect();
                    let (mut ea, mut eb) = (vec![0.0; n * h2], vec![0.0; n * h2]);
                    a.predict_noise(&x, n, k, &mut ea).unwrap();
                    b.predict_noise(&x, n, k, &mut eb).unwrap();
                    assert!(ea == eb, "{m} N={n} k={k}: the split's noise differs");
                }
            }
        }
    }
}

#[test]
fn dynamic_batch_gives_the_same_per_sample_noise() {
    let m = "base";
    let mut p = Policy::load(&model_dir(m)).unwrap();
    let latent = f32s(m, "latent");
    let d = latent.shape[1];
    let np = p.noise_predictor();
    np.set_latent(&latent.data[..d]).unwrap();
    let h2 = np.action_space().dim();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let x50: Vec<f32> = (0..50 * h2)
        .map(|_| rand_distr::Distribution::<f32>::sample(&rand_distr::StandardNormal, &mut rng))
        .collect();
    let mut out50 = vec![0.0; 50 * h2];
    np.predict_noise(&x50, 50, 7, &mut out50).unwrap();
    for n in [1usize, 8] {
        let mut out = vec![0.0; n * h2];
        np.predict_noise(&x50[..n * h2], n, 7, &mut out).unwrap();
        assert_close(&format!("N={n} vs N=50"), &out, &out50[..n * h2]);
    }
    assert!(out50.iter().all(|v| v.is_finite()));
    // Wrong sizes and timesteps are errors, not panics.
    let mut short = vec![0.0; 3];
    assert!(matches!(
        np.predict_noise(&x50[..h2], 1, 7, &mut short),
        Err(PolicyError::Shape(_))
    ));
    assert!(
        np.predict_noise(&x50[..h2], 1, 10, &mut out50[..h2])
            .is_err()
    );
}

#[test]
fn goal_masking_changes_the_latent_and_hides_the_goal() {
    let m = "base";
    let mut p = Policy::load(&model_dir(m)).unwrap();
    let c = p.meta().config.clone();
    let plane = 3 * (c.image_size * c.image_size) as usize;
    let (_, obs) = u8s_as_f32(m, "obs");
    let (_, goal) = u8s_as_f32(m, "goal");
    let obs0 = &obs[..c.context * plane];
    let goal0 = &goal[..plane];
    let with_goal = p.encode_raw(obs0, goal0, &[0.0]).unwrap();
    let masked = p.encode_raw(obs0, goal0, &[1.0]).unwrap();
    let diff: f32 = with_goal
        .iter()
        .zip(&masked)
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(
        diff > 1e-2 * c.latent_dim as f32,
        "masking changed the latent by only {diff}"
    );
    // Masked: another goal image gives the same latent.
    let other: Vec<f32> = goal0.iter().map(|v| 255.0 - v).collect();
    let masked_other = p.encode_raw(obs0, &other, &[1.0]).unwrap();
    assert_close("masked latent vs goal", &masked_other, &masked);
    let unmasked_other = p.encode_raw(obs0, &other, &[0.0]).unwrap();
    let d2: f32 = unmasked_other
        .iter()
        .zip(&with_goal)
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(d2 > 1e-3, "the unmasked latent ignores the goal");
    // The noise prediction changes with the mask too.
    let np = p.noise_predictor();
    let x = vec![0.3f32; np.action_space().dim()];
    let (mut e1, mut e2) = (vec![0.0; x.len()], vec![0.0; x.len()]);
    np.set_latent(&with_goal).unwrap();
    np.predict_noise(&x, 1, 5, &mut e1).unwrap();
    np.set_latent(&masked).unwrap();
    np.predict_noise(&x, 1, 5, &mut e2).unwrap();
    assert!(e1.iter().zip(&e2).any(|(a, b)| (a - b).abs() > 1e-4));
}

#[test]
fn camera_images_encode_and_the_sampler_runs_the_onnx_model() {
    let m = "base";
    let mut p = Policy::load(&model_dir(m)).unwrap();
    let c = p.meta().config.clone();
    // A 96 x 96 camera image of a shipped training world.
    let w = sim::World::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/train-rocks.toml"),
    )
    .unwrap();
    let t = w.trial(0).unwrap();
    let img = w.render(
        &w.settle(t.start).unwrap(),
        &[w.goal_flag([t.goal.x, t.goal.y])],
    );
    let goal = w.goal_image(&t).unwrap();
    let ctx = vec![img.clone(); c.context];
    let z = p.encode(&ctx, Some(&goal)).unwrap();
    assert_eq!(z.len(), c.latent_dim);
    assert!(matches!(
        p.encode(&ctx[..1], None),
        Err(PolicyError::Shape(_))
    ));
    let np = p.noise_predictor();
    np.set_latent(&z).unwrap();
    let free = DiscObstacles {
        discs: vec![],
        footprint: 0.3,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let out = plan(np, &free, &GuidanceMethod::None, 8, &mut rng).unwrap();
    assert_eq!(out.samples.len(), 8);
    for s in &out.samples {
        assert_eq!(s.waypoints.len(), c.horizon);
        assert!(s.waypoints.iter().flatten().all(|v| v.is_finite()));
        // Within the clip range: at most H * scale * sqrt(2) from the start.
        let last = s.waypoints[c.horizon - 1];
        assert!(last[0].hypot(last[1]) <= c.horizon as f32 * c.scale_m * 1.5);
    }
}

#[test]
fn missing_or_corrupt_model_files_are_clear_errors() {
    let dir = std::env::temp_dir().join(format!("rgd-policy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // No model.json.
    let e = Policy::load(&dir).unwrap_err();
    assert!(matches!(e, PolicyError::Meta { .. }), "{e}");
    assert!(e.to_string().contains("model.json"), "{e}");
    // model.json but no ONNX files.
    std::fs::copy(model_dir("base").join("model.json"), dir.join("model.json")).unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Load { path, reason } if path.ends_with("encoder.onnx") && reason.contains("no such file")),
        "{e}"
    );
    // A corrupt encoder.
    std::fs::write(dir.join("encoder.onnx"), b"this is not an onnx model").unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Load { path, .. } if path.ends_with("encoder.onnx")),
        "{e}"
    );
    // A truncated noise predictor (valid encoder).
    std::fs::copy(
        model_dir("base").join("encoder.onnx"),
        dir.join("encoder.onnx"),
    )
    .unwrap();
    let bytes = std::fs::read(model_dir("base").join("noise_pred.onnx")).unwrap();
    std::fs::write(dir.join("noise_pred.onnx"), &bytes[..bytes.len() / 3]).unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Load { path, .. } if path.ends_with("noise_pred.onnx")),
        "{e}"
    );
    // The wrong model in a slot: names are checked.
    std::fs::copy(
        model_dir("base").join("dist.onnx"),
        dir.join("noise_pred.onnx"),
    )
    .unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(e.to_string().contains("expected"), "{e}");
    // model.json names a split encoder that is not there.
    for f in ["noise_pred.onnx", "dist.onnx"] {
        std::fs::copy(model_dir("base").join(f), dir.join(f)).unwrap();
    }
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Load { path, reason } if path.ends_with("frame_enc.onnx") && reason.contains("no such file")),
        "{e}"
    );
    // model.json names a split noise predictor that is not there.
    for f in ["frame_enc.onnx", "encoder_head.onnx"] {
        std::fs::copy(model_dir("base").join(f), dir.join(f)).unwrap();
    }
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Load { path, reason } if path.ends_with("noise_cond.onnx") && reason.contains("no such file")),
        "{e}"
    );
    // A model.json that disagrees with the sampler's schedule.
    let text = std::fs::read_to_string(model_dir("base").join("model.json")).unwrap();
    std::fs::write(
        dir.join("model.json"),
        text.replace("\"max_beta\": 0.999", "\"max_beta\": 0.5"),
    )
    .unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(e.to_string().contains("schedule"), "{e}");
    // A split noise predictor whose condition width would size an absurd buffer.
    std::fs::write(
        dir.join("model.json"),
        text.replace("\"film_width\": 2560", "\"film_width\": 100000000000"),
    )
    .unwrap();
    let e = Policy::load(&dir).unwrap_err();
    assert!(
        matches!(&e, PolicyError::Meta { reason, .. } if reason.contains("film_width")),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_runtime_library_is_found_and_recognised() {
    let lib = runtime::find_library().unwrap();
    assert!(
        lib.to_string_lossy().contains("onnxruntime"),
        "{}",
        lib.display()
    );
    runtime::environment().unwrap();
    assert!(runtime::loaded_library().is_some());
    let dir = std::env::temp_dir().join(format!("rgd-ort-lib-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    assert_eq!(runtime::library_in(&dir), None);
    std::fs::write(dir.join("libonnxruntime_providers_shared.so"), b"x").unwrap();
    assert_eq!(runtime::library_in(&dir), None);
    std::fs::write(dir.join("libonnxruntime.so.1.31.1"), b"x").unwrap();
    assert_eq!(
        runtime::library_in(&dir),
        Some(dir.join("libonnxruntime.so.1.31.1"))
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
