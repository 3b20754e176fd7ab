//! Turning a wire `PlanRequest` into a [`PlanJob`] the model thread can run,
//! or an INVALID_ARGUMENT that names the field.

use image::RgbImage;
use sha2::{Digest, Sha256};
use worldfly_model::preprocess::resize_to_model;
use worldfly_proto::v1::PlanRequest;
use worldfly_proto::Odometry;

use worldfly_proto::frame::decode_frame;

use crate::error::PlanError;

/// What a request may ask for, from the model config and the server flags.
#[derive(Debug, Clone)]
pub struct Limits {
    /// L_h: frames a request must carry.
    pub history_length: usize,
    /// Largest accepted width or height of a frame.
    pub max_frame_side: u32,
    /// Largest instruction in UTF-8 bytes (a byte cap before tokenising; the
    /// token cap of the model truncates after).
    pub max_instruction_bytes: usize,
    pub default_denoising_steps: u32,
    pub max_denoising_steps: u32,
    /// The model's internal resolution; frames of other sizes are resized.
    pub model_width: u32,
    pub model_height: u32,
    /// The model reads odometry (`odometry_conditioning`): requests must carry it.
    pub odometry_required: bool,
    /// The model reads the leg distance too (`odometry_leg`): the odometry
    /// must carry `leg_distance_m`.
    pub odometry_leg_required: bool,
    /// The model has a world-model branch and can return imagined frames.
    pub supports_future_frames: bool,
}

/// Longest accepted `episode_id`, bytes.
pub const MAX_EPISODE_ID_BYTES: usize = 256;

/// What is wrong with an episode id, if anything: it is written into every
/// log line of its call, so a huge one would bloat the logs and a newline
/// could forge log lines.
pub fn episode_id_problem(id: &str) -> Option<String> {
    if id.len() > MAX_EPISODE_ID_BYTES {
        return Some(format!("{} bytes exceeds the limit of {MAX_EPISODE_ID_BYTES} bytes", id.len()));
    }
    id.chars().find(|c| c.is_control()).map(|c| format!("must not contain control characters (found {c:?})"))
}

/// A validated request, frames decoded and resized to the model's resolution.
#[derive(Debug, Clone)]
pub struct PlanJob {
    pub instruction: String,
    /// Exactly `history_length` frames, oldest first, at the model's resolution.
    pub frames: Vec<RgbImage>,
    pub denoising_steps: u32,
    pub seed: u64,
    pub return_future_frames: bool,
    pub episode_id: String,
    pub step: u32,
    /// The request's odometry, range-checked (None when it sent none).
    pub odometry: Option<Odometry>,
}

/// The sampler seed used when a request gives none: a hash of the episode id
/// and step, so replaying an episode reproduces its plans.
pub fn default_seed(episode_id: &str, step: u32) -> u64 {
    let mut h = Sha256::new();
    h.update(episode_id.as_bytes());
    h.update([0u8]);
    h.update(step.to_le_bytes());
    let digest = h.finalize();
    let mut bytes = [0u8; 8];
    bytes.copy_from_slice(&digest[..8]);
    u64::from_le_bytes(bytes)
}

pub fn validate(request: PlanRequest, limits: &Limits) -> Result<PlanJob, PlanError> {
    let instruction = request.instruction.trim();
    if instruction.is_empty() {
        return Err(PlanError::invalid("instruction", "must not be empty"));
    }
    if request.instruction.len() > limits.max_instruction_bytes {
        return Err(PlanError::invalid(
            "instruction",
            format!("{} bytes exceeds the limit of {} bytes", request.instruction.len(), limits.max_instruction_bytes),
        ));
    }
    if request.frames.len() != limits.history_length {
        return Err(PlanError::invalid(
            "frames",
            format!(
                "expected exactly {} frames (oldest first; repeat the first frame at the start of an episode), got {}",
                limits.history_length,
                request.frames.len()
            ),
        ));
    }
    if let Some(problem) = episode_id_problem(&request.episode_id) {
        return Err(PlanError::invalid("episode_id", problem));
    }
    let options = request.options.unwrap_or_default();
    if options.return_future_frames && !limits.supports_future_frames {
        return Err(PlanError::invalid(
            "options.return_future_frames",
            "this model has no world-model branch and imagines no frames (InfoResponse.supports_future_frames is false)",
        ));
    }
    let denoising_steps = options.denoising_steps.unwrap_or(limits.default_denoising_steps);
    if denoising_steps == 0 || denoising_steps > limits.max_denoising_steps {
        return Err(PlanError::invalid(
            "options.denoising_steps",
            format!("must be in 1..={}, got {denoising_steps}", limits.max_denoising_steps),
        ));
    }
    let mut frames = Vec::with_capacity(request.frames.len());
    let first_size = (request.frames[0].width, request.frames[0].height);
    for (i, frame) in request.frames.iter().enumerate() {
        let field = format!("frames[{i}]");
        if (frame.width, frame.height) != first_size {
            return Err(PlanError::invalid(
                format!("{field}.width/height"),
                format!(
                    "all frames must have the same size: frames[0] is {}x{}, {field} is {}x{}",
                    first_size.0, first_size.1, frame.width, frame.height
                ),
            ));
        }
        let image = decode_frame(frame, &field, limits.max_frame_side)?;
        frames.push(resize_to_model(image, limits.model_width, limits.model_height));
    }
    let odometry = match &request.odometry {
        Some(o) => Some(Odometry::from_wire(o, "odometry").map_err(|e| PlanError::invalid(e.field, e.problem))?),
        None if limits.odometry_required => {
            return Err(PlanError::invalid(
                "odometry",
                "required: the model was trained with odometry_conditioning (InfoResponse.odometry_conditioning); send the distance flown and yaw turned since the episode started",
            ))
        }
        None => None,
    };
    if limits.odometry_leg_required && odometry.is_some_and(|o| o.leg_distance_m.is_none()) {
        return Err(PlanError::invalid(
            "odometry.leg_distance_m",
            "required: the model was trained with odometry_leg (InfoResponse.odometry_leg); send the distance flown since the yaw last changed",
        ));
    }
    let seed = options.seed.unwrap_or_else(|| default_seed(&request.episode_id, request.step));
    Ok(PlanJob {
        instruction: instruction.to_string(),
        frames,
        denoising_steps,
        seed,
        return_future_frames: options.return_future_frames,
        episode_id: request.episode_id,
        step: request.step,
        odometry,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use worldfly_proto::v1::{self, Frame, FrameEncoding, PlanOptions};

    fn limits() -> Limits {
        Limits {
            history_length: 3,
            max_frame_side: 1024,
            max_instruction_bytes: 100,
            default_denoising_steps: 10,
            max_denoising_steps: 100,
            model_width: 8,
            model_height: 8,
            odometry_required: false,
            odometry_leg_required: false,
            supports_future_frames: true,
        }
    }

    fn frame(w: u32, h: u32) -> Frame {
        Frame { width: w, height: h, encoding: FrameEncoding::Rgb8 as i32, data: vec![100; (w * h * 3) as usize] }
    }

    fn request() -> PlanRequest {
        PlanRequest {
            instruction: "fly to the red tower".into(),
            frames: vec![frame(16, 16), frame(16, 16), frame(16, 16)],
            options: None,
            episode_id: "ep".into(),
            step: 2,
            odometry: None,
        }
    }

    fn field(r: PlanRequest) -> String {
        match validate(r, &limits()) {
            Err(PlanError::InvalidArgument { field, .. }) => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn a_valid_request_is_resized_and_gets_defaults() {
        let job = validate(request(), &limits()).unwrap();
        assert_eq!(job.frames.len(), 3);
        assert_eq!(job.frames[0].dimensions(), (8, 8));
        assert_eq!(job.denoising_steps, 10);
        assert_eq!(job.seed, default_seed("ep", 2));
        assert_ne!(default_seed("ep", 2), default_seed("ep", 3));
    }

    #[test]
    fn each_bad_input_names_its_field() {
        assert_eq!(field(PlanRequest { instruction: "  ".into(), ..request() }), "instruction");
        assert_eq!(field(PlanRequest { instruction: "x".repeat(101), ..request() }), "instruction");
        assert_eq!(field(PlanRequest { frames: vec![frame(16, 16)], ..request() }), "frames");
        let mut r = request();
        r.frames[2] = frame(16, 8);
        assert_eq!(field(r), "frames[2].width/height");
        for steps in [0, 101] {
            let r = PlanRequest {
                options: Some(PlanOptions { denoising_steps: Some(steps), ..Default::default() }),
                ..request()
            };
            assert_eq!(field(r), "options.denoising_steps");
        }
        let mut r = request();
        r.frames[1].data.pop();
        assert_eq!(field(r), "frames[1].data");
        assert_eq!(field(PlanRequest { episode_id: "e".repeat(MAX_EPISODE_ID_BYTES + 1), ..request() }), "episode_id");
        assert_eq!(field(PlanRequest { episode_id: "ep\nINFO forged line".into(), ..request() }), "episode_id");
        assert!(validate(PlanRequest { episode_id: "e".repeat(MAX_EPISODE_ID_BYTES), ..request() }, &limits()).is_ok());
        let frames_wanted = Some(PlanOptions { return_future_frames: true, ..Default::default() });
        assert!(validate(PlanRequest { options: frames_wanted.clone(), ..request() }, &limits()).is_ok());
        let action_only = Limits { supports_future_frames: false, ..limits() };
        match validate(PlanRequest { options: frames_wanted, ..request() }, &action_only) {
            Err(PlanError::InvalidArgument { field, .. }) => assert_eq!(field, "options.return_future_frames"),
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
        let odometry = |distance_m| Some(v1::Odometry { distance_m, turned_deg: 30.0, leg_distance_m: None });
        assert_eq!(field(PlanRequest { odometry: odometry(-3.0), ..request() }), "odometry.distance_m");
    }

    #[test]
    fn odometry_is_required_only_by_a_model_trained_with_it() {
        let needs = Limits { odometry_required: true, ..limits() };
        match validate(request(), &needs) {
            Err(PlanError::InvalidArgument { field, .. }) => assert_eq!(field, "odometry"),
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
        let with = PlanRequest { odometry: Some(v1::Odometry { distance_m: 42.0, turned_deg: 90.0, leg_distance_m: None }), ..request() };
        assert_eq!(
            validate(with.clone(), &needs).unwrap().odometry,
            Some(Odometry { distance_m: 42.0, turned_deg: 90.0, leg_distance_m: None })
        );
        assert_eq!(validate(request(), &limits()).unwrap().odometry, None);
    }

    #[test]
    fn the_leg_distance_is_required_only_by_a_model_trained_with_it() {
        let needs = Limits { odometry_required: true, odometry_leg_required: true, ..limits() };
        let odometry = |leg_distance_m| Some(v1::Odometry { distance_m: 42.0, turned_deg: 90.0, leg_distance_m });
        match validate(PlanRequest { odometry: odometry(None), ..request() }, &needs) {
            Err(PlanError::InvalidArgument { field, .. }) => assert_eq!(field, "odometry.leg_distance_m"),
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
        let job = validate(PlanRequest { odometry: odometry(Some(12.0)), ..request() }, &needs).unwrap();
        assert_eq!(job.odometry.and_then(|o| o.leg_distance_m), Some(12.0));
        // A model without the leg ignores a sent one.
        let plain = Limits { odometry_required: true, ..limits() };
        assert!(validate(PlanRequest { odometry: odometry(Some(12.0)), ..request() }, &plain).is_ok());
    }
}
