//! Wire frames (`v1::Frame`: RGB8, PNG or JPEG) to and from RGB images. The
//! server decodes request frames with it and encodes imagined frames; the
//! sim-client encodes its camera frames and decodes the imagined ones, so both
//! sides read the format the same way.
//!
//! Errors name the offending field (`frames[2].data`, ...), because a client
//! needs to know which part of its request was wrong.

use image::RgbImage;

use crate::v1::{Frame, FrameEncoding};

/// A frame that could not be decoded: `field` is its path with the member at
/// fault (e.g. `frames[2].width/height`), `problem` says what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {problem}")]
pub struct FrameError {
    pub field: String,
    pub problem: String,
}

fn err(field: &str, member: &str, problem: impl Into<String>) -> FrameError {
    FrameError { field: format!("{field}.{member}"), problem: problem.into() }
}

/// Decode one frame. `field` is its path in the message (e.g. `frames[2]`),
/// used in error messages. `max_side` bounds width and height before any
/// allocation, so a hostile header cannot make the decoder allocate gigabytes.
pub fn decode_frame(frame: &Frame, field: &str, max_side: u32) -> Result<RgbImage, FrameError> {
    let (w, h) = (frame.width, frame.height);
    if w == 0 || h == 0 {
        return Err(err(field, "width/height", format!("must be positive, got {w}x{h}")));
    }
    if w > max_side || h > max_side {
        return Err(err(field, "width/height", format!("{w}x{h} exceeds the maximum side of {max_side} pixels")));
    }
    let encoding = FrameEncoding::try_from(frame.encoding)
        .map_err(|_| err(field, "encoding", format!("unknown value {}", frame.encoding)))?;
    let image = match encoding {
        FrameEncoding::Unspecified => {
            return Err(err(field, "encoding", "FRAME_ENCODING_UNSPECIFIED: say RGB8, PNG or JPEG"));
        }
        FrameEncoding::Rgb8 => {
            let expected = w as usize * h as usize * 3;
            if frame.data.len() != expected {
                return Err(err(
                    field,
                    "data",
                    format!("RGB8 {w}x{h} needs exactly {expected} bytes, got {}", frame.data.len()),
                ));
            }
            // Length checked just above, so this cannot fail.
            RgbImage::from_raw(w, h, frame.data.clone())
                .ok_or_else(|| err(field, "data", "buffer does not match width/height"))?
        }
        FrameEncoding::Png | FrameEncoding::Jpeg => {
            let (format, name) = if encoding == FrameEncoding::Png {
                (image::ImageFormat::Png, "PNG")
            } else {
                (image::ImageFormat::Jpeg, "JPEG")
            };
            let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&frame.data), format);
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(max_side);
            limits.max_image_height = Some(max_side);
            // Room for the largest colour type a PNG may carry (16-bit RGBA,
            // 8 bytes a pixel) at the largest accepted size, so that every
            // colour type is accepted up to `max_side` as the proto says.
            limits.max_alloc = Some(u64::from(max_side) * u64::from(max_side) * 8 + (1 << 20));
            reader.limits(limits);
            let decoded = reader.decode().map_err(|e| err(field, "data", format!("undecodable {name}: {e}")))?;
            if decoded.width() != w || decoded.height() != h {
                return Err(err(
                    field,
                    "width/height",
                    format!("say {w}x{h} but the {name} is {}x{}", decoded.width(), decoded.height()),
                ));
            }
            decoded.into_rgb8()
        }
    };
    Ok(image)
}

/// An RGB image as an uncompressed RGB8 frame.
pub fn rgb8_frame(image: &RgbImage) -> Frame {
    Frame { width: image.width(), height: image.height(), encoding: FrameEncoding::Rgb8 as i32, data: image.as_raw().clone() }
}

/// Encode an RGB image as PNG bytes (e.g. imagined future frames).
pub fn encode_png(image: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

/// An RGB image as a PNG frame.
pub fn png_frame(image: &RgbImage) -> Result<Frame, image::ImageError> {
    Ok(Frame { width: image.width(), height: image.height(), encoding: FrameEncoding::Png as i32, data: encode_png(image)? })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb_frame(w: u32, h: u32, len: usize) -> Frame {
        Frame { width: w, height: h, encoding: FrameEncoding::Rgb8 as i32, data: vec![7; len] }
    }

    fn field_of(r: Result<RgbImage, FrameError>) -> String {
        r.unwrap_err().field
    }

    #[test]
    fn rgb8_decodes_and_checks_length() {
        let img = RgbImage::from_fn(4, 2, |x, y| image::Rgb([x as u8 * 40, y as u8 * 80, 9]));
        assert_eq!(decode_frame(&rgb8_frame(&img), "frames[0]", 64).unwrap(), img);
        assert_eq!(field_of(decode_frame(&rgb_frame(4, 2, 23), "frames[0]", 64)), "frames[0].data");
    }

    #[test]
    fn sizes_and_encodings_are_checked() {
        assert_eq!(field_of(decode_frame(&rgb_frame(0, 2, 0), "frames[1]", 64)), "frames[1].width/height");
        assert_eq!(field_of(decode_frame(&rgb_frame(65, 2, 390), "frames[1]", 64)), "frames[1].width/height");
        let mut f = rgb_frame(4, 2, 24);
        f.encoding = 0;
        assert_eq!(field_of(decode_frame(&f, "frames[2]", 64)), "frames[2].encoding");
        f.encoding = 99;
        assert_eq!(field_of(decode_frame(&f, "frames[2]", 64)), "frames[2].encoding");
    }

    #[test]
    fn png_round_trips_and_garbage_is_rejected() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 80, 9]));
        let frame = png_frame(&img).unwrap();
        assert_eq!(decode_frame(&frame, "frames[0]", 64).unwrap(), img);
        let wrong_size = Frame { width: 6, ..frame.clone() };
        let e = decode_frame(&wrong_size, "frames[0]", 64).unwrap_err();
        assert_eq!(e.field, "frames[0].width/height");
        assert!(e.problem.contains("say 6x3"), "{e}");
        let garbage = Frame { data: vec![1, 2, 3], ..frame.clone() };
        assert_eq!(field_of(decode_frame(&garbage, "frames[0]", 64)), "frames[0].data");
        let jpeg_garbage = Frame { encoding: FrameEncoding::Jpeg as i32, ..frame };
        assert_eq!(field_of(decode_frame(&jpeg_garbage, "frames[0]", 64)), "frames[0].data");
    }

    #[test]
    fn a_16_bit_rgba_png_is_accepted_up_to_the_largest_side() {
        // 600 x 600 x 8 bytes needs more than 4 bytes a pixel plus 1 MiB.
        let side = 600;
        let img = image::ImageBuffer::<image::Rgba<u16>, Vec<u16>>::from_fn(side, side, |x, y| {
            image::Rgba([(x * 100) as u16, (y * 100) as u16, 4096, u16::MAX])
        });
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let frame = Frame { width: side, height: side, encoding: FrameEncoding::Png as i32, data: png };
        let rgb = decode_frame(&frame, "frames[0]", side).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(rgb.dimensions(), (side, side));
        assert_eq!(rgb.get_pixel(1, 0).0, [0, 0, 16], "16-bit channels scaled to 8 bits (4096 / 257 = 16)");
    }
}
