//! System 1 benchmark: the shipped ONNX policy (`rover/models/base`) through ort, one
//! intra-op thread (one core).
//!
//! - `encoder_per_cycle`: one planning cycle's latent (4 context frames + goal, 64 x 64,
//!   from 96 x 96 camera images: resampling included);
//! - `noise_step`: one denoising step (one batched noise-predictor call) for N = 8 and
//!   N = 50 samples;
//! - `denoise_10_steps`: the 10 noise-predictor calls of a whole vanilla sampling run.
//!
//! The multiply-accumulate counts per call (from `model.json`, counted by the exporter)
//! are printed first, so the times can be set against one core's peak.
//!
//! Run: `cargo bench -p rover --bench policy`.

use std::hint::black_box;
use std::path::Path;

use guidance::diffusion::NoisePredictor;
use policy::Policy;
use vehicle::Image;

fn main() {
    let p = policy();
    let m = p.meta().macs_per_sample;
    println!(
        "model {}: MACs per call: encoder {:.1} M (1 cycle), noise step {:.3} M per sample \
         = {:.2} M for N=8, {:.1} M for N=50; 10 steps x 50 samples = {:.0} M; dist {:.3} M",
        p.meta().name,
        m.encoder as f64 / 1e6,
        m.noise_pred_step as f64 / 1e6,
        8.0 * m.noise_pred_step as f64 / 1e6,
        50.0 * m.noise_pred_step as f64 / 1e6,
        500.0 * m.noise_pred_step as f64 / 1e6,
        m.dist as f64 / 1e6
    );
    divan::main();
}

fn policy() -> Policy {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rover/models/base");
    match Policy::load(&dir) {
        Ok(p) => p,
        Err(e) => panic!("policy bench: {e}"),
    }
}

fn camera_image(seed: u8) -> Image {
    let mut img = Image::new(96, 96);
    for (i, v) in img.rgb.iter_mut().enumerate() {
        *v = (i as u8).wrapping_mul(31).wrapping_add(seed);
    }
    img
}

#[divan::bench]
fn encoder_per_cycle(bencher: divan::Bencher) {
    let mut p = policy();
    let ctx: Vec<Image> = (0..p.meta().config.context as u8)
        .map(camera_image)
        .collect();
    let goal = camera_image(200);
    bencher.bench_local(|| match p.encode(black_box(&ctx), Some(black_box(&goal))) {
        Ok(z) => z,
        Err(e) => panic!("{e}"),
    });
}

fn latent(p: &mut Policy) -> Vec<f32> {
    let ctx: Vec<Image> = (0..p.meta().config.context as u8)
        .map(camera_image)
        .collect();
    match p.encode(&ctx, Some(&camera_image(9))) {
        Ok(z) => z,
        Err(e) => panic!("{e}"),
    }
}

#[divan::bench(args = [8, 50])]
fn noise_step(bencher: divan::Bencher, n: usize) {
    let mut p = policy();
    let z = latent(&mut p);
    let np = p.noise_predictor();
    if let Err(e) = np.set_latent(&z) {
        panic!("{e}");
    }
    let dim = np.action_space().dim();
    let x: Vec<f32> = (0..n * dim)
        .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
        .collect();
    let mut out = vec![0.0; n * dim];
    bencher.bench_local(|| {
        if let Err(e) = np.predict_noise(black_box(&x), n, 5, &mut out) {
            panic!("{e}");
        }
    });
}

#[divan::bench(args = [8, 50])]
fn denoise_10_steps(bencher: divan::Bencher, n: usize) {
    let mut p = policy();
    let z = latent(&mut p);
    let np = p.noise_predictor();
    if let Err(e) = np.set_latent(&z) {
        panic!("{e}");
    }
    let dim = np.action_space().dim();
    let steps = np.schedule().steps();
    let x: Vec<f32> = (0..n * dim)
        .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
        .collect();
    let mut out = vec![0.0; n * dim];
    bencher.bench_local(|| {
        for k in (0..steps).rev() {
            if let Err(e) = np.predict_noise(black_box(&x), n, k, &mut out) {
                panic!("{e}");
            }
        }
    });
}
