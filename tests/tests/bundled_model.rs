//! The committed default model (`models/worldfly-small`) is complete and
//! servable: the server loads it from the default path, Info describes it, and
//! a Plan on simulator-sized frames returns a chunk and imagined frames.
//! Catches a partial commit, a stale config or a format change that the
//! bundled weights no longer match.

use std::path::Path;

use worldfly_proto::v1::{FrameEncoding, InfoRequest, Odometry, PlanOptions, PlanRequest};
use worldfly_tests::{client, rgb8_frames, start_server};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bundled_model_loads_and_plans() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(worldfly_server::DEFAULT_MODEL_DIR);
    assert!(dir.join("config.json").is_file(), "bundled model missing at {}", dir.display());
    let server = start_server(&dir, |_| {}).await;
    let mut c = client(server.grpc_addr).await;

    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.preset.as_str(), info.variant.as_str()), ("small", "worldfly"));
    assert_eq!((info.history_length, info.chunk_length), (3, 4));
    assert_eq!((info.image_width, info.image_height), (64, 64));
    assert_eq!(info.default_denoising_steps, 10);
    assert!(info.supports_future_frames);

    let request = PlanRequest {
        instruction: "Fly along the street and turn left at the second intersection, then stop at the tower.".into(),
        frames: rgb8_frames(224, 224, 3),
        options: Some(PlanOptions { denoising_steps: Some(4), return_future_frames: true, seed: Some(3) }),
        episode_id: "bundled".into(),
        step: 0,
        odometry: None,
    };
    // A model trained with --odometry-conditioning needs the distance flown and
    // yaw turned; config.json and Info must agree on whether it does.
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let wants_odometry = config["odometry_conditioning"].as_bool().unwrap_or(false);
    assert_eq!(info.odometry_conditioning, wants_odometry, "Info disagrees with config.json");
    let request = if wants_odometry {
        let refused = c.plan(request.clone()).await.expect_err("a Plan without odometry is refused");
        assert_eq!(refused.code(), tonic::Code::InvalidArgument);
        assert!(refused.message().starts_with("odometry"), "{}", refused.message());
        PlanRequest { odometry: Some(Odometry { distance_m: 0.0, turned_deg: 0.0, leg_distance_m: None }), ..request }
    } else {
        request
    };
    let resp = c.plan(request).await.unwrap().into_inner();
    assert_eq!(resp.actions.len(), 4);
    assert!(resp.actions.iter().all(|a| a.vector.len() == 8 && a.vector.iter().all(|x| x.is_finite())));
    assert_eq!(resp.future_frames.len(), 4);
    assert!(resp.future_frames.iter().all(|f| f.encoding() == FrameEncoding::Png && (f.width, f.height) == (64, 64)));
    server.shutdown();
    server.wait().await.unwrap();
}
