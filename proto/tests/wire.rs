//! Wire-level tests of the generated messages.

use prost::Message;
use worldfly_proto::v1::{Frame, FrameEncoding, PlanOptions, PlanRequest};

#[test]
fn plan_request_with_three_rgb8_frames_round_trips_through_prost() {
    let (w, h) = (224u32, 224u32);
    let frames: Vec<Frame> = (0..3u8)
        .map(|i| Frame {
            width: w,
            height: h,
            encoding: FrameEncoding::Rgb8 as i32,
            data: (0..(w * h * 3)).map(|j| (j as u8).wrapping_add(i * 7)).collect(),
        })
        .collect();
    let request = PlanRequest {
        instruction: "Fly forward to the red tower, then turn left at the second intersection.".into(),
        frames,
        options: Some(PlanOptions { denoising_steps: Some(10), return_future_frames: true, seed: Some(42) }),
        episode_id: "easy-0007".into(),
        step: 3,
        odometry: Some(worldfly_proto::v1::Odometry { distance_m: 27.0, turned_deg: 90.0, leg_distance_m: Some(9.0) }),
    };
    let bytes = request.encode_to_vec();
    assert!(bytes.len() > 3 * 224 * 224 * 3, "frames are carried raw");
    let decoded = PlanRequest::decode(bytes.as_slice()).unwrap();
    assert_eq!(decoded, request);
    assert_eq!(decoded.frames.len(), 3);
    assert_eq!(decoded.frames[2].encoding(), FrameEncoding::Rgb8);
    assert_eq!(decoded.frames[1].data.len(), (w * h * 3) as usize);
    assert_eq!(decoded.options.unwrap().denoising_steps, Some(10));
}

#[test]
fn unset_optional_fields_stay_unset() {
    let request = PlanRequest { options: Some(PlanOptions::default()), ..Default::default() };
    let decoded = PlanRequest::decode(request.encode_to_vec().as_slice()).unwrap();
    let options = decoded.options.unwrap();
    assert_eq!(options.denoising_steps, None);
    assert_eq!(options.seed, None);
}

#[test]
fn file_descriptor_set_names_the_planner_service() {
    let set = prost_types_free_check(worldfly_proto::FILE_DESCRIPTOR_SET);
    assert!(set, "descriptor set should mention worldfly.v1.Planner");
}

/// The descriptor set is a protobuf message; its strings appear verbatim.
fn prost_types_free_check(bytes: &[u8]) -> bool {
    let needle = b"Planner";
    !bytes.is_empty() && bytes.windows(needle.len()).any(|w| w == needle)
}
