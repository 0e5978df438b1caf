//! The split noise predictor against `noise_pred.onnx`, paired: a cycle's noise prediction
//! (the latent set, then the 10 denoising calls of a vanilla sampling run) with the split
//! (the FiLM parameters of the 10 steps from one `noise_cond.onnx` call, then
//! `noise_body.onnx` per step) and with the plain path (`noise_pred.onnx` per step),
//! alternated cycle by cycle on the same inputs with a new latent each cycle, so that both
//! see the machine in the same state. Prints each path's median cycle and the median and
//! quartiles of the per-cycle ratio split / plain, at N = 8 and N = 50 (one thread, the
//! shipped `rover/models/base`). Both paths give the same numbers bit for bit
//! (`the_split_noise_predictor_gives_noise_pred_onnx_noise`).
//!
//! Run: `cargo bench -p evaluation --bench noise_split` (about 15 s).

use std::path::Path;

use guidance::diffusion::NoisePredictor;
use policy::Policy;

const CYCLES: usize = 400;
/// Cycles left out at the start (ONNX Runtime's first runs, caches).
const WARM: usize = 20;

fn load(split: bool) -> Policy {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../rover/models/base");
    let mut p = Policy::load(&dir).unwrap_or_else(|e| panic!("noise_split bench: {e}"));
    if split && !p.split_noise() {
        panic!(
            "noise_split bench: {} has no split noise predictor",
            dir.display()
        );
    }
    p.set_split_noise(split);
    p
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((q * v.len() as f64) as usize).min(v.len() - 1)]
}

fn main() {
    let mut paths = [load(true), load(false)];
    let d = paths[0].meta().config.latent_dim;
    let steps = paths[0].noise_predictor().schedule().steps();
    let dim = paths[0].noise_predictor().action_space().dim();
    println!(
        "split / plain noise prediction per cycle ({steps} steps), paired, {} cycles after {WARM}, one thread, ms",
        CYCLES - WARM
    );
    println!("| N | split median | plain median | split / plain: median (quartiles) |");
    println!("|---|---|---|---|");
    for n in [8usize, 50] {
        let x: Vec<f32> = (0..n * dim)
            .map(|i| ((i * 7919) % 200) as f32 / 100.0 - 1.0)
            .collect();
        let mut out = vec![0.0; n * dim];
        let mut times = [Vec::new(), Vec::new()];
        let mut ratio = Vec::new();
        for c in 0..CYCLES {
            let z: Vec<f32> = (0..d)
                .map(|i| (((i + c) * 31) % 17) as f32 / 8.0 - 1.0)
                .collect();
            let mut t = [0.0f64; 2];
            for (j, p) in paths.iter_mut().enumerate() {
                let np = p.noise_predictor();
                let t0 = std::time::Instant::now();
                let r = np.set_latent(&z).and_then(|()| {
                    (0..steps)
                        .rev()
                        .try_for_each(|k| np.predict_noise(&x, n, k, &mut out))
                });
                t[j] = t0.elapsed().as_secs_f64() * 1e3;
                if let Err(e) = r {
                    panic!("noise_split bench: {e}");
                }
                std::hint::black_box(&out);
            }
            if c >= WARM {
                times[0].push(t[0]);
                times[1].push(t[1]);
                ratio.push(t[0] / t[1]);
            }
        }
        println!(
            "| {n} | {:.3} | {:.3} | {:.3} ({:.3}-{:.3}) |",
            quantile(&times[0], 0.5),
            quantile(&times[1], 0.5),
            quantile(&ratio, 0.5),
            quantile(&ratio, 0.25),
            quantile(&ratio, 0.75)
        );
    }
}
