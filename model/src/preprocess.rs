//! Input preprocessing shared by everything that feeds the model, so that
//! training frames and served frames go through exactly the same pixels.

use image::{imageops::FilterType, RgbImage};

/// Resize a frame to the model's resolution with a triangle (bilinear)
/// filter. The server applies it to every request frame and the trainer to
/// every dataset frame; a frame already at the size is returned unchanged.
pub fn resize_to_model(image: RgbImage, width: u32, height: u32) -> RgbImage {
    if image.dimensions() == (width, height) {
        image
    } else {
        image::imageops::resize(&image, width, height, FilterType::Triangle)
    }
}

/// Threads per CPU matmul when nobody says otherwise: one. Measured on the
/// 2-core machine (`worldfly-model bench --preset small`, 15 Dec): a small
/// denoising step at batch 1 takes 29 ms with one thread and 84-112 ms with
/// two (gemm's thread hand-off costs more than it saves at these shapes),
/// and a trainer step is ~1.4x faster with one; a second core then serves
/// the runtime, a second trainer or the simulator. Raise it for the `paper`
/// preset's large matrices.
pub const DEFAULT_MATMUL_THREADS: usize = 1;

/// `RAYON_NUM_THREADS` if set to a positive number, else
/// [`DEFAULT_MATMUL_THREADS`].
pub fn matmul_threads_from_env() -> usize {
    std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse().ok()).filter(|&n| n > 0).unwrap_or(DEFAULT_MATMUL_THREADS)
}

/// Give candle's CPU matmul (and rayon's global pool) `n` threads by setting
/// `RAYON_NUM_THREADS`, which candle reads on every matmul (and, unset,
/// re-derives from /proc/cpuinfo each time). Call it at the top of `main`,
/// before any other thread exists, because it sets an environment variable.
pub fn pin_cpu_threads(n: usize) {
    std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resizes_only_when_needed() {
        let img = RgbImage::from_fn(8, 6, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 7]));
        assert_eq!(resize_to_model(img.clone(), 8, 6), img);
        let small = resize_to_model(img.clone(), 4, 3);
        assert_eq!(small.dimensions(), (4, 3));
        assert_eq!(small, image::imageops::resize(&img, 4, 3, FilterType::Triangle));
    }
}
