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

/// `RAYON_NUM_THREADS` if set to a positive number, else 0 (all cores).
pub fn matmul_threads_from_env() -> usize {
    std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(0)
}

/// Give candle's CPU matmul (and rayon's global pool) `n` threads, 0 meaning
/// one per available core, by setting `RAYON_NUM_THREADS`, which candle reads
/// on every matmul (and, unset, re-derives from /proc/cpuinfo each time).
/// Call it at the top of `main`, before any other thread exists, because it
/// sets an environment variable.
///
/// Measured on the idle 2-core machine (15 Dec): serving is faster with both
/// cores (`plan-bench small 10 6`: 1 client p50 476 ms with 2 threads vs
/// 537 ms with 1; 8 clients 3.66 vs 2.82 plans/s), training with one (a
/// small training step of 8: 1.2 s vs 1.5 s, and two trainers side by side
/// each get a core), and on a loaded machine one thread avoids waiting on a
/// descheduled gemm worker.
pub fn pin_cpu_threads(n: usize) {
    let n = if n == 0 { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) } else { n };
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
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
