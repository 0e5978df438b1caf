//! System 1 benchmark: the shipped ONNX policy (`rover/models/base`) through ort, one
//! intra-op thread (one core).
//!
//! - `encoder_per_cycle`: one planning cycle's latent (4 context frames + goal, 64 x 64,
//!   from 96 x 96 camera images: resampling included), the context sliding by one new
//!   frame per call as in a drive: `split` (the split encoder: one new frame's token, the
//!   head) and `plain` (`encoder.onnx` on the whole context);
//! - `noise_step`: one denoising step (one batched noise-predictor call, one condition row
//!   shared by the samples, as the planner calls it) for N = 1, 8, 50 and 200 samples: with
//!   the split noise predictor (`noise_body.onnx`; the condition rows of the latent's steps
//!   come from one earlier `noise_cond.onnx` call, outside the clock). Its throughput is in
//!   executed multiply-accumulates per second (`model.json`'s
//!   `noise_pred_graph.macs_per_call`, counted by `optimize_onnx.py --count-macs`: the
//!   per-sample MACs, and the condition path's where the call runs it);
//! - `denoise_10_steps`: a cycle's noise prediction as the planner runs it: the latent
//!   set, then the 10 noise-predictor calls of a whole vanilla sampling run (the split
//!   against `noise_pred.onnx`, paired: `cargo bench -p evaluation --bench noise_split`);
//! - `warm_up`: `Policy::warm_up` at N = 8 on a freshly loaded policy and on one that ran
//!   before (the first-run work the rover's start-up warm-up takes out of the first cycle);
//! - `fma_peak`: one core's fp32 multiply-accumulate peak, measured: 16 independent chains
//!   of fused multiply-adds in the widest vectors the processor has (AVX-512, else
//!   AVX2 + FMA, else scalar), so that `noise_step`'s throughput over `fma_peak`'s is the
//!   model's share of the peak;
//! - `ort_node_floor`: ONNX Runtime's cost per graph node, on a chain of as many `Add`
//!   nodes as `noise_pred.onnx` has nodes, each a row broadcast on the (N, 128)
//!   activations of one call: every node a kind that costs more than most of the
//!   graph's, so more than the graph's own elementwise nodes cost (`elementwise_floor`
//!   measures those);
//! - `elementwise_floor`: the noise body's own elementwise nodes (its 311 Mul, Add, Div,
//!   Clip, Exp and Pow nodes with their shapes and broadcasts, chained by width, no GEMM;
//!   `benches/data/elementwise_floor.onnx`, written by `tools/elementwise_floor_onnx.py`)
//!   at N = 1, 8, 50 and 200: what ONNX Runtime spends on them in a call, so that
//!   `noise_step` minus it is what the GEMMs and the rest take, and the MACs at
//!   `fma_peak` plus it bound the share of the peak a call can reach.
//!
//! The multiply-accumulate counts per call are printed first.
//!
//! Run: `cargo bench -p evaluation --bench policy`.

// `fma_peak` calls a function compiled for AVX-512 or AVX2 + FMA, after checking at run
// time that the processor has them: that call is the only unsafe code, and only here.
#![allow(unsafe_code)]

use std::hint::black_box;
use std::path::Path;

use guidance::diffusion::NoisePredictor;
use policy::Policy;
use vehicle::Image;

fn main() {
    let p = policy();
    if let Some(g) = executed_macs(&p) {
        println!(
            "noise_pred.onnx executes {} MACs per sample and {} per call for the shared \
             condition: {:.2} M at N=1, {:.2} M at N=8, {:.2} M at N=50, {:.2} M at N=200; \
             fma_peak uses {}",
            g.per_sample,
            g.shared,
            g.call(1) as f64 / 1e6,
            g.call(8) as f64 / 1e6,
            g.call(50) as f64 / 1e6,
            g.call(200) as f64 / 1e6,
            fma::isa()
        );
    }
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

/// One cycle's encoding: the context slides by one new frame per call, as in a drive,
/// so the split encoder computes one frame's token and reuses the others.
#[divan::bench(args = ["split", "plain"])]
fn encoder_per_cycle(bencher: divan::Bencher, path: &str) {
    let mut p = policy();
    p.set_split_encoder(path == "split");
    let c = p.meta().config.context;
    let mut ctx: std::collections::VecDeque<Image> = (0..c as u8).map(camera_image).collect();
    let mut next = c as u8;
    let goal = camera_image(200);
    bencher.bench_local(|| {
        ctx.pop_front();
        ctx.push_back(camera_image(next));
        next = next.wrapping_add(1) % 199;
        let frames: Vec<Image> = ctx.iter().cloned().collect();
        match p.encode(black_box(&frames), Some(black_box(&goal))) {
            Ok(z) => z,
            Err(e) => panic!("{e}"),
        }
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

fn executed_macs(p: &Policy) -> Option<policy::GraphMacs> {
    p.meta()
        .noise_pred_graph
        .as_ref()
        .and_then(|g| g.macs_per_call)
}

/// `Policy::warm_up` at N = 8 (every model of a cycle once, on zeros): on a freshly loaded
/// policy (`fresh`: ONNX Runtime's first runs, the load outside the clock) and on one that
/// has run before (`again`); the difference is the first-run work a warm-up takes out of
/// the first planning cycle.
#[divan::bench(args = ["fresh", "again"], sample_count = 20)]
fn warm_up(bencher: divan::Bencher, state: &str) {
    let warmed = |fresh: bool| {
        let mut p = policy();
        if !fresh {
            for _ in 0..3 {
                if let Err(e) = p.warm_up(8) {
                    panic!("{e}");
                }
            }
        }
        p
    };
    bencher
        .with_inputs(|| warmed(state == "fresh"))
        .bench_local_values(|mut p| {
            if let Err(e) = p.warm_up(8) {
                panic!("{e}");
            }
            p
        });
}

#[divan::bench(args = [1, 8, 50, 200])]
fn noise_step(bencher: divan::Bencher, n: usize) {
    let mut p = policy();
    let split = p.split_noise();
    let bencher = match executed_macs(&p) {
        // The split's body does not run the condition path.
        Some(g) if split => bencher.counter(divan::counter::ItemsCount::new(g.call(n) - g.shared)),
        Some(g) => bencher.counter(divan::counter::ItemsCount::new(g.call(n))),
        None => bencher,
    };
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
    // The condition rows, before the clock.
    if let Err(e) = np.predict_noise(&x, n, 5, &mut out) {
        panic!("{e}");
    }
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
    let dim = np.action_space().dim();
    let steps = np.schedule().steps();
    let x: Vec<f32> = (0..n * dim)
        .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
        .collect();
    let mut out = vec![0.0; n * dim];
    bencher.bench_local(|| {
        if let Err(e) = np.set_latent(black_box(&z)) {
            panic!("{e}");
        }
        for k in (0..steps).rev() {
            if let Err(e) = np.predict_noise(black_box(&x), n, k, &mut out) {
                panic!("{e}");
            }
        }
    });
}

/// Multiply-accumulates of one `fma_peak` call (16.8 M: about 0.2 ms at 100 GMAC/s).
const PEAK_MACS: u64 = 1 << 24;

#[divan::bench(args = [1, 8, 50, 200])]
fn ort_node_floor(bencher: divan::Bencher, n: usize) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/data/add_chain.onnx");
    let mut m = match policy::OnnxModel::load(&path, 1, &["x", "y"], &["out"]) {
        Ok(m) => m,
        Err(e) => panic!("{e}"),
    };
    let x: Vec<f32> = (0..n * 128).map(|i| (i % 17) as f32 * 0.01).collect();
    let y = vec![1e-3f32; 128];
    let mut out = vec![0.0; n * 128];
    bencher.bench_local(|| {
        if let Err(e) = m.run(
            &[
                ("x", &[n, 128], black_box(&x)),
                ("y", &[1, 128], black_box(&y)),
            ],
            "out",
            &mut out,
        ) {
            panic!("{e}");
        }
    });
}

#[divan::bench(args = [1, 8, 50, 200])]
fn elementwise_floor(bencher: divan::Bencher, n: usize) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/data/elementwise_floor.onnx");
    let names = ["x128", "x64", "x8", "r128", "r64", "r8"];
    let mut m = match policy::OnnxModel::load(&path, 1, &names, &["out"]) {
        Ok(m) => m,
        Err(e) => panic!("{e}"),
    };
    // Values in [0.5, 1.5): the chains' divisions and exponentials stay finite.
    let x = |w: usize| -> Vec<f32> { (0..n * w).map(|i| 0.5 + (i % 17) as f32 / 17.0).collect() };
    let (x128, x64, x8) = (x(128), x(64), x(8));
    let (r128, r64, r8) = (vec![1e-3f32; 128], vec![1e-3f32; 64], vec![1e-3f32; 8]);
    let mut out = vec![0.0; n * 200];
    bencher.bench_local(|| {
        if let Err(e) = m.run(
            &[
                ("x128", &[n, 128], black_box(&x128)),
                ("x64", &[n, 64], black_box(&x64)),
                ("x8", &[n, 8], black_box(&x8)),
                ("r128", &[1, 128], black_box(&r128)),
                ("r64", &[1, 64], black_box(&r64)),
                ("r8", &[1, 8], black_box(&r8)),
            ],
            "out",
            &mut out,
        ) {
            panic!("{e}");
        }
    });
}

#[divan::bench]
fn fma_peak(bencher: divan::Bencher) {
    bencher
        .counter(divan::counter::ItemsCount::new(PEAK_MACS))
        .bench_local(|| fma::run(black_box(PEAK_MACS), black_box(0.5)));
}

/// One core's fp32 FMA peak: independent chains of `acc = acc * b + a` (b < 1, so nothing
/// overflows), 16 of them to cover the FMA latency on two pipes.
mod fma {
    pub fn isa() -> &'static str {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return "AVX-512 (16 fp32 lanes)";
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return "AVX2 + FMA (8 fp32 lanes)";
            }
        }
        "scalar mul_add"
    }

    /// Runs `macs` multiply-accumulates (a multiple of 256) and returns a value that
    /// depends on all of them.
    pub fn run(macs: u64, a: f32) -> f32 {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the processor has AVX-512F (checked just above).
                return unsafe { avx512(macs / 256, a) };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: the processor has AVX2 and FMA (checked just above).
                return unsafe { avx2(macs / 128, a) };
            }
        }
        scalar(macs / 16, a)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    fn avx512(iters: u64, a: f32) -> f32 {
        use std::arch::x86_64::*;
        let va = _mm512_set1_ps(a);
        let vb = _mm512_set1_ps(0.999_9);
        let mut acc = [_mm512_set1_ps(0.0); 16];
        for _ in 0..iters {
            for r in acc.iter_mut() {
                *r = _mm512_fmadd_ps(*r, vb, va);
            }
        }
        let mut s = _mm512_set1_ps(0.0);
        for r in acc {
            s = _mm512_add_ps(s, r);
        }
        _mm512_reduce_add_ps(s)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn avx2(iters: u64, a: f32) -> f32 {
        use std::arch::x86_64::*;
        let va = _mm256_set1_ps(a);
        let vb = _mm256_set1_ps(0.999_9);
        let mut acc = [_mm256_set1_ps(0.0); 16];
        for _ in 0..iters {
            for r in acc.iter_mut() {
                *r = _mm256_fmadd_ps(*r, vb, va);
            }
        }
        let mut out = [0.0f32; 8];
        let mut s = _mm256_set1_ps(0.0);
        for r in acc {
            s = _mm256_add_ps(s, r);
        }
        // SAFETY: `out` holds the 8 floats an unaligned 256-bit store writes.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
        out.iter().sum()
    }

    fn scalar(iters: u64, a: f32) -> f32 {
        let mut acc = [0.0f32; 16];
        for _ in 0..iters {
            for r in acc.iter_mut() {
                *r = r.mul_add(0.999_9, a);
            }
        }
        acc.iter().sum()
    }
}
