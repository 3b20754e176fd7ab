//! Imagination quality: PSNR and SSIM of an imagined future frame against the
//! frame the simulator renders after executing the predicted actions (the
//! paper's video-quality table: PSNR 14.33 dB, SSIM 0.342).
//!
//! The definitions are the ones of the trainer's validation metrics
//! (`worldfly_model::codec::{psnr, ssim}`), so trainer and sim-client numbers
//! are comparable; they are re-implemented here on 8-bit images because the
//! simulator must not depend on the model crate:
//!
//! - **PSNR** `10 log10(255^2 / MSE)`, the MSE taken over every pixel and all
//!   three RGB channels (peak 255 on 8-bit values is the same number as peak 1
//!   on values divided by 255). Identical images (MSE 0) score
//!   [`PSNR_CAP_DB`] = 100 dB, and no score exceeds it, so means and JSON stay finite.
//! - **SSIM** Wang et al. (2004) with an 11x11 Gaussian window (sigma 1.5),
//!   `K1 = 0.01`, `K2 = 0.03`, dynamic range `L = 255`, population
//!   (biased) variances, the window slid over every position where it fits
//!   ("valid", no padding), computed on **each RGB channel separately** and
//!   averaged over channels and positions: scikit-image's
//!   `structural_similarity(gaussian_weights=True, sigma=1.5,
//!   use_sample_covariance=False, data_range=255, channel_axis=-1)` except for
//!   its border crop. Images smaller than 11 pixels use the largest odd window
//!   that fits.
//!
//! The rendered frame is resized to the imagined frame's size with image's
//! Triangle filter (the rule of `worldfly_model::preprocess::resize_to_model`,
//! which shrinks the simulator's frames to the model's input size) when the
//! sizes differ.

use image::imageops::FilterType;
use image::RgbImage;
use serde::{Deserialize, Serialize};

/// PSNR of identical images, and the highest PSNR ever reported, in dB (the
/// trainer's `PSNR_CAP_DB`).
pub const PSNR_CAP_DB: f64 = 100.0;

/// Side of the Gaussian SSIM window.
const SSIM_WINDOW: usize = 11;
/// Standard deviation of the Gaussian SSIM window, in pixels.
const SSIM_SIGMA: f64 = 1.5;
/// `(K1 L)^2` with `K1 = 0.01`, `L = 255`.
const SSIM_C1: f64 = (0.01 * 255.0) * (0.01 * 255.0);
/// `(K2 L)^2` with `K2 = 0.03`, `L = 255`.
const SSIM_C2: f64 = (0.03 * 255.0) * (0.03 * 255.0);

/// Why two frames could not be compared.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CompareError {
    #[error("imagination quality: the {which} frame is empty ({width}x{height})")]
    Empty { which: &'static str, width: u32, height: u32 },
}

/// `(PSNR dB, SSIM)` of `imagined` against `rendered` (see the module docs).
/// An empty frame has no score: both numbers are NaN (use [`try_compare`] to
/// get the reason instead).
pub fn compare(imagined: &RgbImage, rendered: &RgbImage) -> (f64, f64) {
    try_compare(imagined, rendered).unwrap_or((f64::NAN, f64::NAN))
}

/// Like [`compare`], with an error naming the empty frame.
pub fn try_compare(imagined: &RgbImage, rendered: &RgbImage) -> Result<(f64, f64), CompareError> {
    for (which, img) in [("imagined", imagined), ("rendered", rendered)] {
        if img.width() == 0 || img.height() == 0 {
            return Err(CompareError::Empty { which, width: img.width(), height: img.height() });
        }
    }
    let resized;
    let reference = if rendered.dimensions() == imagined.dimensions() {
        rendered
    } else {
        resized = image::imageops::resize(rendered, imagined.width(), imagined.height(), FilterType::Triangle);
        &resized
    };
    Ok((psnr(imagined, reference), ssim(imagined, reference)))
}

/// PSNR of two images of the same size (callers go through [`try_compare`]).
fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
    let sum: f64 = a.as_raw().iter().zip(b.as_raw()).map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2)).sum();
    let mse = sum / a.as_raw().len() as f64;
    if mse <= 0.0 {
        PSNR_CAP_DB
    } else {
        (10.0 * (255.0 * 255.0 / mse).log10()).min(PSNR_CAP_DB)
    }
}

/// The normalised 1-D Gaussian of a `win`-tap window.
fn gaussian(win: usize) -> Vec<f64> {
    let half = (win / 2) as f64;
    let g: Vec<f64> = (0..win).map(|i| (-(i as f64 - half).powi(2) / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp()).collect();
    let sum: f64 = g.iter().sum();
    g.into_iter().map(|v| v / sum).collect()
}

/// Gaussian-weighted means over every window position that fits ("valid"),
/// separably (the 2-D window is the outer product of `g` with itself).
/// Returns a `(w - win + 1) x (h - win + 1)` row-major plane.
fn blur_valid(plane: &[f64], w: usize, h: usize, g: &[f64]) -> Vec<f64> {
    let win = g.len();
    let (ow, oh) = (w + 1 - win, h + 1 - win);
    let mut rows = vec![0.0; ow * h];
    for y in 0..h {
        let line = &plane[y * w..(y + 1) * w];
        for x in 0..ow {
            rows[y * ow + x] = g.iter().zip(&line[x..x + win]).map(|(gi, v)| gi * v).sum();
        }
    }
    let mut out = vec![0.0; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            out[y * ow + x] = g.iter().enumerate().map(|(i, gi)| gi * rows[(y + i) * ow + x]).sum();
        }
    }
    out
}

/// SSIM of two non-empty images of the same size (callers go through [`try_compare`]).
fn ssim(a: &RgbImage, b: &RgbImage) -> f64 {
    let (w, h) = (a.width() as usize, a.height() as usize);
    let mut win = SSIM_WINDOW.min(w).min(h);
    if win % 2 == 0 {
        win -= 1;
    }
    let g = gaussian(win);
    let mut total = 0.0;
    for c in 0..3 {
        let x: Vec<f64> = a.as_raw().iter().skip(c).step_by(3).map(|&v| f64::from(v)).collect();
        let y: Vec<f64> = b.as_raw().iter().skip(c).step_by(3).map(|&v| f64::from(v)).collect();
        let product = |p: &[f64], q: &[f64]| -> Vec<f64> { p.iter().zip(q).map(|(u, v)| u * v).collect() };
        let mu_x = blur_valid(&x, w, h, &g);
        let mu_y = blur_valid(&y, w, h, &g);
        let e_xx = blur_valid(&product(&x, &x), w, h, &g);
        let e_yy = blur_valid(&product(&y, &y), w, h, &g);
        let e_xy = blur_valid(&product(&x, &y), w, h, &g);
        let mut sum = 0.0;
        for i in 0..mu_x.len() {
            let (mx, my) = (mu_x[i], mu_y[i]);
            let var_x = e_xx[i] - mx * mx;
            let var_y = e_yy[i] - my * my;
            let cov = e_xy[i] - mx * my;
            sum += ((2.0 * mx * my + SSIM_C1) * (2.0 * cov + SSIM_C2))
                / ((mx * mx + my * my + SSIM_C1) * (var_x + var_y + SSIM_C2));
        }
        total += sum / mu_x.len() as f64;
    }
    total / 3.0
}

/// Mean imagination quality over a set of imagined frames (one trajectory, or a
/// whole run): the paper's video-quality table reports per-trajectory means.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct QualityMean {
    /// Frames scored.
    pub frames: usize,
    /// Mean PSNR in dB (0 when no frame was scored).
    pub psnr_db: f64,
    /// Mean SSIM (0 when no frame was scored).
    pub ssim: f64,
}

impl QualityMean {
    /// The mean of `(psnr, ssim)` pairs as [`compare`] returns them; NaN pairs
    /// (empty frames) are left out.
    pub fn of(scores: &[(f64, f64)]) -> QualityMean {
        let valid: Vec<&(f64, f64)> = scores.iter().filter(|(p, s)| p.is_finite() && s.is_finite()).collect();
        if valid.is_empty() {
            return QualityMean::default();
        }
        let n = valid.len() as f64;
        QualityMean {
            frames: valid.len(),
            psnr_db: valid.iter().map(|(p, _)| p).sum::<f64>() / n,
            ssim: valid.iter().map(|(_, s)| s).sum::<f64>() / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn noise(w: u32, h: u32, seed: u32) -> RgbImage {
        // A small LCG: deterministic texture without a dependency.
        let mut s = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        RgbImage::from_fn(w, h, |_, _| {
            let mut px = [0u8; 3];
            for v in &mut px {
                s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                *v = (s >> 24) as u8;
            }
            Rgb(px)
        })
    }

    #[test]
    fn identical_images_score_the_cap_and_one() {
        let a = noise(20, 16, 1);
        let (p, s) = compare(&a, &a);
        assert_eq!(p, PSNR_CAP_DB);
        assert!((s - 1.0).abs() < 1e-12, "{s}");
    }

    #[test]
    fn psnr_matches_hand_computed_values() {
        // Off by one grey level everywhere: MSE 1, PSNR 20 log10(255) = 48.1308 dB.
        let a = RgbImage::from_pixel(12, 12, Rgb([100, 100, 100]));
        let b = RgbImage::from_pixel(12, 12, Rgb([101, 101, 101]));
        assert!((compare(&a, &b).0 - 48.130_803_608_679_1).abs() < 1e-9);
        // Black against white: MSE 255^2, PSNR 0 dB.
        let black = RgbImage::from_pixel(12, 12, Rgb([0, 0, 0]));
        let white = RgbImage::from_pixel(12, 12, Rgb([255, 255, 255]));
        assert!(compare(&black, &white).0.abs() < 1e-12);
        // One channel off by 30 on every pixel: MSE 900 / 3 = 300, PSNR 10 log10(65025 / 300).
        let red = RgbImage::from_pixel(12, 12, Rgb([130, 100, 100]));
        assert!((compare(&red, &a).0 - 10.0 * (65025.0f64 / 300.0).log10()).abs() < 1e-9);
    }

    #[test]
    fn ssim_of_flat_images_is_the_luminance_term() {
        // No variance: SSIM = (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1).
        let black = RgbImage::from_pixel(12, 12, Rgb([0, 0, 0]));
        let white = RgbImage::from_pixel(12, 12, Rgb([255, 255, 255]));
        let expected = SSIM_C1 / (255.0 * 255.0 + SSIM_C1);
        assert!((compare(&black, &white).1 - expected).abs() < 1e-12);
        let a = RgbImage::from_pixel(12, 12, Rgb([100, 100, 100]));
        let b = RgbImage::from_pixel(12, 12, Rgb([120, 120, 120]));
        let expected = (2.0 * 100.0 * 120.0 + SSIM_C1) / (100.0f64 * 100.0 + 120.0 * 120.0 + SSIM_C1);
        assert!((compare(&a, &b).1 - expected).abs() < 1e-12);
    }

    #[test]
    fn inverted_structure_has_negative_ssim() {
        let check = RgbImage::from_fn(16, 16, |x, y| if (x + y) % 2 == 0 { Rgb([0, 0, 0]) } else { Rgb([255, 255, 255]) });
        let inverted = RgbImage::from_fn(16, 16, |x, y| if (x + y) % 2 == 1 { Rgb([0, 0, 0]) } else { Rgb([255, 255, 255]) });
        let (_, s) = compare(&check, &inverted);
        assert!(s < -0.9, "{s}");
    }

    /// The textbook definition, one window at a time, no separable filtering.
    fn brute_force_ssim(a: &RgbImage, b: &RgbImage) -> f64 {
        let (w, h) = (a.width() as usize, a.height() as usize);
        let win = 11;
        let g = gaussian(win);
        let mut total = 0.0;
        for c in 0..3 {
            let mut sum = 0.0;
            let mut n = 0.0;
            for oy in 0..=h - win {
                for ox in 0..=w - win {
                    let (mut mx, mut my, mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                    for j in 0..win {
                        for i in 0..win {
                            let wgt = g[i] * g[j];
                            let x = f64::from(a.get_pixel((ox + i) as u32, (oy + j) as u32)[c]);
                            let y = f64::from(b.get_pixel((ox + i) as u32, (oy + j) as u32)[c]);
                            mx += wgt * x;
                            my += wgt * y;
                            xx += wgt * x * x;
                            yy += wgt * y * y;
                            xy += wgt * x * y;
                        }
                    }
                    let (vx, vy, cv) = (xx - mx * mx, yy - my * my, xy - mx * my);
                    sum += ((2.0 * mx * my + SSIM_C1) * (2.0 * cv + SSIM_C2))
                        / ((mx * mx + my * my + SSIM_C1) * (vx + vy + SSIM_C2));
                    n += 1.0;
                }
            }
            total += sum / n;
        }
        total / 3.0
    }

    #[test]
    fn separable_ssim_equals_the_windowed_definition_and_is_symmetric() {
        let a = noise(17, 14, 3);
        let b = noise(17, 14, 4);
        let (_, s) = compare(&a, &b);
        assert!((s - brute_force_ssim(&a, &b)).abs() < 1e-10);
        assert!((s - compare(&b, &a).1).abs() < 1e-12);
        // Mildly perturbed texture scores between the unrelated pair and 1.
        let mut c = a.clone();
        for p in c.pixels_mut() {
            p[0] = p[0].saturating_add(10);
        }
        let (pc, sc) = compare(&a, &c);
        assert!(sc > s && sc < 1.0, "{sc} vs {s}");
        assert!(pc > compare(&a, &b).0);
    }

    #[test]
    fn the_rendered_frame_is_resized_to_the_imagined_size() {
        let small = RgbImage::from_pixel(8, 6, Rgb([40, 80, 120]));
        let big = RgbImage::from_pixel(32, 24, Rgb([40, 80, 120]));
        let (p, s) = compare(&small, &big);
        assert_eq!(p, PSNR_CAP_DB);
        assert!((s - 1.0).abs() < 1e-12);
        // A 6-pixel-high image uses a 5-pixel window and still scores.
        let (_, s) = compare(&noise(8, 6, 1), &noise(8, 6, 2));
        assert!(s.is_finite() && s < 1.0);
    }

    #[test]
    fn empty_frames_have_no_score_and_are_left_out_of_means() {
        let empty = RgbImage::new(0, 5);
        let a = noise(12, 12, 1);
        assert_eq!(try_compare(&empty, &a), Err(CompareError::Empty { which: "imagined", width: 0, height: 5 }));
        assert!(matches!(try_compare(&a, &RgbImage::new(3, 0)), Err(CompareError::Empty { which: "rendered", .. })));
        let (p, s) = compare(&a, &empty);
        assert!(p.is_nan() && s.is_nan());
        let m = QualityMean::of(&[(10.0, 0.2), (f64::NAN, f64::NAN), (20.0, 0.4)]);
        assert_eq!(m.frames, 2);
        assert!((m.psnr_db - 15.0).abs() < 1e-12 && (m.ssim - 0.3).abs() < 1e-12);
        assert_eq!(QualityMean::of(&[]), QualityMean::default());
    }
}
