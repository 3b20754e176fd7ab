//! Decoding wire frames (RGB8, PNG, JPEG) into RGB images, with errors that
//! name the offending field.

use image::RgbImage;
use worldfly_proto::v1::{Frame, FrameEncoding};

use crate::error::PlanError;

/// Decode one frame. `field` is its path in the request (e.g. `frames[2]`),
/// used in error messages. `max_side` bounds width and height before any
/// allocation, so a hostile header cannot make the server allocate gigabytes.
pub fn decode_frame(frame: &Frame, field: &str, max_side: u32) -> Result<RgbImage, PlanError> {
    let (w, h) = (frame.width, frame.height);
    if w == 0 || h == 0 {
        return Err(PlanError::invalid(format!("{field}.width/height"), format!("must be positive, got {w}x{h}")));
    }
    if w > max_side || h > max_side {
        return Err(PlanError::invalid(
            format!("{field}.width/height"),
            format!("{w}x{h} exceeds the maximum side of {max_side} pixels"),
        ));
    }
    let encoding = FrameEncoding::try_from(frame.encoding)
        .map_err(|_| PlanError::invalid(format!("{field}.encoding"), format!("unknown value {}", frame.encoding)))?;
    let image = match encoding {
        FrameEncoding::Unspecified => {
            return Err(PlanError::invalid(
                format!("{field}.encoding"),
                "FRAME_ENCODING_UNSPECIFIED: say RGB8, PNG or JPEG",
            ))
        }
        FrameEncoding::Rgb8 => {
            let expected = w as usize * h as usize * 3;
            if frame.data.len() != expected {
                return Err(PlanError::invalid(
                    format!("{field}.data"),
                    format!("RGB8 {w}x{h} needs exactly {expected} bytes, got {}", frame.data.len()),
                ));
            }
            // Length checked just above, so this cannot fail.
            RgbImage::from_raw(w, h, frame.data.clone())
                .ok_or_else(|| PlanError::invalid(format!("{field}.data"), "buffer does not match width/height"))?
        }
        FrameEncoding::Png | FrameEncoding::Jpeg => {
            let format = if encoding == FrameEncoding::Png { image::ImageFormat::Png } else { image::ImageFormat::Jpeg };
            let name = if encoding == FrameEncoding::Png { "PNG" } else { "JPEG" };
            let mut reader = image::ImageReader::with_format(std::io::Cursor::new(&frame.data), format);
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(max_side);
            limits.max_image_height = Some(max_side);
            limits.max_alloc = Some(u64::from(max_side) * u64::from(max_side) * 4 + (1 << 20));
            reader.limits(limits);
            let decoded = reader
                .decode()
                .map_err(|e| PlanError::invalid(format!("{field}.data"), format!("undecodable {name}: {e}")))?;
            if decoded.width() != w || decoded.height() != h {
                return Err(PlanError::invalid(
                    format!("{field}.width/height"),
                    format!("say {w}x{h} but the {name} is {}x{}", decoded.width(), decoded.height()),
                ));
            }
            decoded.into_rgb8()
        }
    };
    Ok(image)
}

/// Encode an RGB image as PNG bytes (for imagined future frames).
pub fn encode_png(image: &RgbImage) -> Result<Vec<u8>, image::ImageError> {
    let mut out = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb_frame(w: u32, h: u32, len: usize) -> Frame {
        Frame { width: w, height: h, encoding: FrameEncoding::Rgb8 as i32, data: vec![7; len] }
    }

    fn field_of(e: PlanError) -> String {
        match e {
            PlanError::InvalidArgument { field, .. } => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn rgb8_decodes_and_checks_length() {
        let img = decode_frame(&rgb_frame(4, 2, 24), "frames[0]", 64).unwrap();
        assert_eq!(img.dimensions(), (4, 2));
        assert_eq!(field_of(decode_frame(&rgb_frame(4, 2, 23), "frames[0]", 64).unwrap_err()), "frames[0].data");
    }

    #[test]
    fn sizes_and_encodings_are_checked() {
        assert_eq!(field_of(decode_frame(&rgb_frame(0, 2, 0), "frames[1]", 64).unwrap_err()), "frames[1].width/height");
        assert_eq!(field_of(decode_frame(&rgb_frame(65, 2, 390), "frames[1]", 64).unwrap_err()), "frames[1].width/height");
        let mut f = rgb_frame(4, 2, 24);
        f.encoding = 0;
        assert_eq!(field_of(decode_frame(&f, "frames[2]", 64).unwrap_err()), "frames[2].encoding");
        f.encoding = 99;
        assert_eq!(field_of(decode_frame(&f, "frames[2]", 64).unwrap_err()), "frames[2].encoding");
    }

    #[test]
    fn png_round_trips_and_garbage_is_rejected() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8 * 40, y as u8 * 80, 9]));
        let png = encode_png(&img).unwrap();
        let frame = Frame { width: 5, height: 3, encoding: FrameEncoding::Png as i32, data: png.clone() };
        assert_eq!(decode_frame(&frame, "frames[0]", 64).unwrap(), img);
        let wrong_size = Frame { width: 6, ..frame.clone() };
        assert_eq!(field_of(decode_frame(&wrong_size, "frames[0]", 64).unwrap_err()), "frames[0].width/height");
        let garbage = Frame { data: vec![1, 2, 3], ..frame };
        assert_eq!(field_of(decode_frame(&garbage, "frames[0]", 64).unwrap_err()), "frames[0].data");
        let jpeg_garbage = Frame { width: 5, height: 3, encoding: FrameEncoding::Jpeg as i32, data: png };
        assert_eq!(field_of(decode_frame(&jpeg_garbage, "frames[0]", 64).unwrap_err()), "frames[0].data");
    }
}
