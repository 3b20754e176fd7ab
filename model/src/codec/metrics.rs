//! Image-reconstruction metrics: PSNR and SSIM, as the paper reports for
//! imagined future frames (PSNR 14.33 dB, SSIM 0.342).
//!
//! Both take images in `[0, 1]` (peak value 1), shaped `[B, C, H, W]` (or
//! `[C, H, W]` for one image), compute the metric **per image** and return the
//! mean over the batch, which is how per-frame evaluation tables (and
//! scikit-image / torchmetrics with `reduction="elementwise_mean"` over
//! per-image scores) are usually built.

use candle_core::{bail, DType, Result, Tensor, D};

/// Highest PSNR reported, in dB, for an image identical to its reference
/// (MSE = 0). A finite cap keeps batch means and JSON reports finite.
pub const PSNR_CAP_DB: f32 = 100.0;

/// Brings `a` and `b` to matching `[B, C, H, W]` f32 tensors.
fn as_batch_pair(a: &Tensor, b: &Tensor, what: &str) -> Result<(Tensor, Tensor)> {
    if a.dims() != b.dims() {
        bail!("{what}: shapes differ: {:?} vs {:?}", a.dims(), b.dims())
    }
    let lift = |t: &Tensor| -> Result<Tensor> {
        let t = t.to_dtype(DType::F32)?;
        match t.rank() {
            3 => t.unsqueeze(0),
            4 => Ok(t),
            r => bail!("{what}: expected [B, C, H, W] or [C, H, W], got rank {r}"),
        }
    };
    Ok((lift(a)?, lift(b)?))
}

/// Peak signal-to-noise ratio in dB for images in `[0, 1]`:
/// `10 log10(1 / MSE)` per image, averaged over the batch. Identical images
/// score [`PSNR_CAP_DB`].
pub fn psnr(a: &Tensor, b: &Tensor) -> Result<f32> {
    let (a, b) = as_batch_pair(a, b, "psnr")?;
    let mse_per_image: Vec<f32> = (a - b)?.sqr()?.flatten_from(1)?.mean(D::Minus1)?.to_vec1()?;
    if mse_per_image.is_empty() {
        bail!("psnr: empty batch")
    }
    let total: f32 = mse_per_image
        .iter()
        .map(|&mse| {
            if mse <= 0.0 {
                PSNR_CAP_DB
            } else {
                (-10.0 * mse.log10()).min(PSNR_CAP_DB)
            }
        })
        .sum();
    Ok(total / mse_per_image.len() as f32)
}

/// Side of the Gaussian SSIM window (Wang et al. 2004).
const SSIM_WINDOW: usize = 11;
/// Standard deviation of the Gaussian SSIM window, in pixels.
const SSIM_SIGMA: f64 = 1.5;
/// `(K1 * L)^2` with `K1 = 0.01`, dynamic range `L = 1`.
const SSIM_C1: f64 = 0.01 * 0.01;
/// `(K2 * L)^2` with `K2 = 0.03`, dynamic range `L = 1`.
const SSIM_C2: f64 = 0.03 * 0.03;

/// Structural similarity for images in `[0, 1]`, the Wang et al. (2004)
/// definition used by scikit-image's `structural_similarity(...,
/// gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
/// data_range=1, channel_axis=0)`: an 11x11 Gaussian window (sigma 1.5) slid
/// over every position where it fits ("valid"), computed on **each colour
/// channel separately**, averaged over channels and positions per image, then
/// over the batch. Images smaller than 11 pixels use the largest odd window
/// that fits.
pub fn ssim(a: &Tensor, b: &Tensor) -> Result<f32> {
    let (a, b) = as_batch_pair(a, b, "ssim")?;
    let (_, c, h, w) = a.dims4()?;
    let mut win = SSIM_WINDOW.min(h).min(w);
    if win % 2 == 0 {
        win -= 1;
    }
    if win == 0 {
        bail!("ssim: image {h}x{w} is too small")
    }
    let half = (win / 2) as f64;
    let g: Vec<f64> = (0..win)
        .map(|i| {
            let x = i as f64 - half;
            (-x * x / (2.0 * SSIM_SIGMA * SSIM_SIGMA)).exp()
        })
        .collect();
    let g_sum: f64 = g.iter().sum();
    let mut k = Vec::with_capacity(c * win * win);
    for _ in 0..c {
        for gy in &g {
            for gx in &g {
                k.push((gy * gx / (g_sum * g_sum)) as f32);
            }
        }
    }
    let kernel = Tensor::from_vec(k, (c, 1, win, win), a.device())?;
    let blur = |t: &Tensor| t.conv2d(&kernel, 0, 1, 1, c);
    let mu_a = blur(&a)?;
    let mu_b = blur(&b)?;
    let mu_aa = mu_a.sqr()?;
    let mu_bb = mu_b.sqr()?;
    let mu_ab = (&mu_a * &mu_b)?;
    let var_a = (blur(&a.sqr()?)? - &mu_aa)?;
    let var_b = (blur(&b.sqr()?)? - &mu_bb)?;
    let cov_ab = (blur(&(&a * &b)?)? - &mu_ab)?;
    let numerator = (((mu_ab * 2.0)? + SSIM_C1)? * ((cov_ab * 2.0)? + SSIM_C2)?)?;
    let denominator = (((mu_aa + mu_bb)? + SSIM_C1)? * ((var_a + var_b)? + SSIM_C2)?)?;
    let map = (numerator / denominator)?;
    map.flatten_from(1)?.mean(D::Minus1)?.mean_all()?.to_scalar::<f32>()
}
