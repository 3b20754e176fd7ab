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

/// `n` RGB8 frames (`n * height * width * 3` bytes, row-major, interleaved)
/// as a `[n, 3, height, width]` f32 tensor in [0, 1] on `device`: the
/// layout and scaling every frame codec takes, for served and training frames.
pub fn rgb8_to_tensor(bytes: &[u8], n: usize, height: usize, width: usize, device: &candle_core::Device) -> candle_core::Result<candle_core::Tensor> {
    let data: Vec<f32> = bytes.iter().map(|&b| f32::from(b) / 255.0).collect();
    candle_core::Tensor::from_vec(data, (n, height, width, 3), &candle_core::Device::Cpu)?
        .permute((0, 3, 1, 2))?
        .contiguous()?
        .to_device(device)
}

/// Matmul threads the server (and `plan-bench`, which measures it) uses
/// unless told otherwise; see [`pin_cpu_threads`] for the measurements.
pub const SERVING_MATMUL_THREADS: usize = 1;

/// `RAYON_NUM_THREADS` if set to a number (0 = all cores), else `default`.
pub fn matmul_threads_from_env(default: usize) -> usize {
    std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Give candle's CPU matmul (and rayon's global pool) `n` threads, 0 meaning
/// one per available core, by setting `RAYON_NUM_THREADS`, which candle reads
/// on every matmul (and, unset, re-derives from /proc/cpuinfo each time).
/// Call it at the top of `main`, before any other thread exists, because it
/// sets an environment variable.
///
/// Measured on the idle 2-core machine (15 Dec), after the denoiser dropped
/// candle's fused softmax / layer-norm kernels: one thread serves the small
/// preset faster (`plan-bench small 10 6`: 1 client p50 310-325 ms with 1
/// thread vs ~500 ms with 2; 8 clients 3.6-3.9 vs 3.5 plans/s) and leaves the
/// other core to the runtime (frame decoding) and, in the main job, to
/// sim-client's renderer; training is faster with one too (a small training
/// step of 8: 1.2 s vs 1.5 s, and two trainers side by side each get a core).
/// At this model's shapes (a few hundred rows of width 128-768) the gemm
/// hand-off costs more than the second core gives; larger batches or models
/// on bigger CPUs may differ: measure with `RAYON_NUM_THREADS=N plan-bench`.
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
