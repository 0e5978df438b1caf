//! Image preprocessing shared by the driving data and the policy: area resampling of
//! the rover's camera image to the model's input size.
//!
//! The model sees `MODEL_IMAGE_SIZE x MODEL_IMAGE_SIZE` (64 x 64) RGB images, made from
//! the camera image (96 x 96 by default) by area averaging: output pixel `(i, j)` is the
//! mean of the input over the rectangle `[i sx, (i+1) sx) x [j sy, (j+1) sy)`,
//! `sx = W_in / W_out`, each input pixel weighted by its overlap, rounded to the nearest
//! integer. The same function makes the training frames (the expert drives) and the
//! frames the rover feeds the model, so training and deployment see identical pixels.
//! Pixel values stay in 0..=255; the exported encoder normalises them itself
//! (`x / 127.5 - 1`).

use vehicle::Image;

/// Side of the model's square input images, pixels.
pub const MODEL_IMAGE_SIZE: u32 = 64;

/// Overlap weights of a 1-D area resampling from `n_in` to `n_out` samples: for each
/// output sample, `(first input index, weights)`, weights summing to 1.
fn weights(n_in: u32, n_out: u32) -> Vec<(usize, Vec<f32>)> {
    let s = f64::from(n_in) / f64::from(n_out);
    (0..n_out)
        .map(|o| {
            let (a, b) = (f64::from(o) * s, f64::from(o + 1) * s);
            let first = a.floor() as usize;
            let last = (b.ceil() as usize).min(n_in as usize);
            let w: Vec<f32> = (first..last)
                .map(|i| {
                    let (l, r) = (i as f64, i as f64 + 1.0);
                    ((r.min(b) - l.max(a)).max(0.0) / s) as f32
                })
                .collect();
            (first, w)
        })
        .collect()
}

/// `img` resampled to `width x height` by area averaging (identity when the size is
/// already right). A zero target size gives an empty image.
pub fn resize_area(img: &Image, width: u32, height: u32) -> Image {
    if img.width == width && img.height == height {
        return img.clone();
    }
    let mut out = Image::new(width, height);
    if width == 0 || height == 0 || img.width == 0 || img.height == 0 {
        return out;
    }
    let wx = weights(img.width, width);
    let wy = weights(img.height, height);
    let iw = img.width as usize;
    // Horizontal pass into f32 rows, then vertical.
    let mut tmp = vec![0f32; img.height as usize * width as usize * 3];
    for y in 0..img.height as usize {
        for (ox, (first, w)) in wx.iter().enumerate() {
            let mut acc = [0f32; 3];
            for (k, wk) in w.iter().enumerate() {
                let i = (y * iw + first + k) * 3;
                for (a, &v) in acc.iter_mut().zip(&img.rgb[i..i + 3]) {
                    *a += wk * f32::from(v);
                }
            }
            let o = (y * width as usize + ox) * 3;
            tmp[o..o + 3].copy_from_slice(&acc);
        }
    }
    for (oy, (first, w)) in wy.iter().enumerate() {
        for ox in 0..width as usize {
            let mut acc = [0f32; 3];
            for (k, wk) in w.iter().enumerate() {
                let i = ((first + k) * width as usize + ox) * 3;
                for (a, &v) in acc.iter_mut().zip(&tmp[i..i + 3]) {
                    *a += wk * v;
                }
            }
            let o = (oy * width as usize + ox) * 3;
            for (px, a) in out.rgb[o..o + 3].iter_mut().zip(acc) {
                *px = a.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// The model's input frame of a camera image: resized to
/// [`MODEL_IMAGE_SIZE`] squared.
pub fn model_frame(img: &Image) -> Image {
    resize_area(img, MODEL_IMAGE_SIZE, MODEL_IMAGE_SIZE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resampling_preserves_means_and_constants() {
        let mut img = Image::new(96, 96);
        for y in 0..96 {
            for x in 0..96 {
                img.set_pixel(x, y, [200, (x * 2) as u8, (y % 2 * 100) as u8]);
            }
        }
        let out = resize_area(&img, 64, 64);
        assert_eq!(
            (out.width, out.height, out.rgb.len()),
            (64, 64, 64 * 64 * 3)
        );
        // A constant channel stays constant.
        assert!(out.rgb.chunks_exact(3).all(|p| p[0] == 200));
        // The mean of a ramp is preserved (up to rounding).
        let mean_in: f64 = img
            .rgb
            .chunks_exact(3)
            .map(|p| f64::from(p[1]))
            .sum::<f64>()
            / 9216.0;
        let mean_out: f64 = out
            .rgb
            .chunks_exact(3)
            .map(|p| f64::from(p[1]))
            .sum::<f64>()
            / 4096.0;
        assert!((mean_in - mean_out).abs() < 0.6, "{mean_in} vs {mean_out}");
        // Alternating rows 0/100 with 1.5 rows per output: outputs are 33 or 67.
        assert!(
            out.rgb
                .chunks_exact(3)
                .all(|p| p[2] == 33 || p[2] == 67 || p[2] == 50)
        );
        // Same size is the identity.
        assert_eq!(resize_area(&img, 96, 96), img);
    }
}
