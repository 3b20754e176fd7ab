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

/// Give candle's CPU matmul an explicit thread count: with
/// `RAYON_NUM_THREADS` unset it re-derives the count (parsing /proc/cpuinfo)
/// on every call. Call it at the top of `main`, before any thread exists,
/// because it sets an environment variable. A value the user set is kept.
pub fn pin_cpu_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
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
