//! The real server on an ephemeral port, a tiny random-weight model, and a
//! real tonic client: the Plan contract, every validation error, limits,
//! auth, health transitions and metrics.

use std::time::Duration;

use tonic::{Code, Request};
use worldfly_proto::v1::{Frame, FrameEncoding, InfoRequest, Odometry, PlanOptions, PlanRequest};
use worldfly_tests::{client, health_status, rgb8_frames, start_server, tiny_model_dir, ServingStatus};

fn request(frames: Vec<Frame>) -> PlanRequest {
    PlanRequest {
        instruction: "Fly forward past the red tower and turn left at the second intersection.".into(),
        frames,
        options: Some(PlanOptions { denoising_steps: Some(2), return_future_frames: false, seed: Some(1) }),
        episode_id: "test-episode".into(),
        step: 0,
        odometry: None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plan_returns_a_chunk_and_decodable_future_frames() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.history_length, info.chunk_length), (3, 4));
    assert_eq!(info.action_space.len(), 10);
    assert_eq!(info.model_sha256.len(), 64);

    let mut r = request(rgb8_frames(40, 30, 3));
    r.options.as_mut().unwrap().return_future_frames = true;
    let resp = c.plan(r.clone()).await.unwrap().into_inner();
    assert_eq!(resp.actions.len(), 4);
    for a in &resp.actions {
        assert_eq!(a.vector.len(), 8);
        let decoded = worldfly_proto::decode_action(&a.vector);
        assert_eq!(decoded.valid, a.valid);
        assert_eq!(decoded.primitive as i32, a.primitive);
    }
    assert_eq!(resp.future_frames.len(), 4);
    for f in &resp.future_frames {
        assert_eq!(f.encoding(), FrameEncoding::Png);
        let img = image::load_from_memory_with_format(&f.data, image::ImageFormat::Png).unwrap();
        assert_eq!((img.width(), img.height()), (info.image_width, info.image_height));
        assert_eq!((f.width, f.height), (info.image_width, info.image_height));
    }
    let timing = resp.timing.unwrap();
    assert!(timing.total_ms > 0.0 && timing.denoise_ms > 0.0 && timing.batch_size >= 1);
    // The batch's compute covers this request's own stages and fits in its total.
    let own = timing.text_ms + timing.encode_ms + timing.denoise_ms + timing.decode_ms;
    assert!(timing.batch_compute_ms >= own, "batch compute {} < own stages {own}", timing.batch_compute_ms);
    assert!(timing.queue_ms + timing.batch_compute_ms <= timing.total_ms, "{timing:?}");
    assert_eq!(resp.denoising_steps, 2);
    assert_eq!(resp.seed, 1);

    // Same seed, same answer; PNG input gives the same plan as RGB8 input.
    let again = c.plan(r.clone()).await.unwrap().into_inner();
    assert_eq!(again.actions, resp.actions);
    let png_frames = r
        .frames
        .iter()
        .map(|f| {
            let img = image::RgbImage::from_raw(f.width, f.height, f.data.clone()).unwrap();
            let mut png = Vec::new();
            img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
            Frame { encoding: FrameEncoding::Png as i32, data: png, ..f.clone() }
        })
        .collect();
    let from_png = c.plan(PlanRequest { frames: png_frames, ..r }).await.unwrap().into_inner();
    assert_eq!(from_png.actions, resp.actions);
    server.shutdown();
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_is_invalid_argument_naming_the_field_and_the_server_keeps_serving() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    let good = request(rgb8_frames(32, 32, 3));

    let mut cases: Vec<(&str, PlanRequest)> = Vec::new();
    cases.push(("frames", PlanRequest { frames: rgb8_frames(32, 32, 2), ..good.clone() }));
    cases.push(("frames", PlanRequest { frames: rgb8_frames(32, 32, 4), ..good.clone() }));
    let mut r = good.clone();
    r.frames[0].width = 0;
    cases.push(("frames[0].width/height", r));
    let mut r = good.clone();
    r.frames[1] = Frame { width: 100_000, height: 32, encoding: FrameEncoding::Rgb8 as i32, data: vec![] };
    cases.push(("frames[1].width/height", r));
    let mut r = good.clone();
    r.frames[2].data.truncate(10);
    cases.push(("frames[2].data", r));
    let mut r = good.clone();
    r.frames[2] = rgb8_frames(16, 16, 1).remove(0);
    cases.push(("frames[2].width/height", r));
    let mut r = good.clone();
    r.frames[0] = Frame { width: 32, height: 32, encoding: FrameEncoding::Png as i32, data: vec![0x89, 1, 2, 3] };
    cases.push(("frames[0].data", r));
    let mut r = good.clone();
    r.frames[0] = Frame { width: 32, height: 32, encoding: FrameEncoding::Jpeg as i32, data: vec![0xff, 0xd8, 0] };
    cases.push(("frames[0].data", r));
    let mut r = good.clone();
    r.frames[1].encoding = FrameEncoding::Unspecified as i32;
    cases.push(("frames[1].encoding", r));
    cases.push(("instruction", PlanRequest { instruction: String::new(), ..good.clone() }));
    cases.push(("instruction", PlanRequest { instruction: "a".repeat(9000), ..good.clone() }));
    for steps in [0, 100_000] {
        let mut r = good.clone();
        r.options.as_mut().unwrap().denoising_steps = Some(steps);
        cases.push(("options.denoising_steps", r));
    }
    // Odometry is optional for this model, but what is sent must be sane.
    cases.push(("odometry.distance_m", PlanRequest { odometry: Some(Odometry { distance_m: f32::NAN, turned_deg: 0.0, leg_distance_m: None }), ..good.clone() }));
    cases.push(("odometry.turned_deg", PlanRequest { odometry: Some(Odometry { distance_m: 3.0, turned_deg: -30.0, leg_distance_m: None }), ..good.clone() }));
    for (field, r) in cases {
        let status = c.plan(r).await.expect_err(field);
        assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
        assert!(status.message().starts_with(&format!("{field}:")), "expected field {field} in {:?}", status.message());
        // The server still answers the next valid request.
        let ok = c.plan(good.clone()).await.unwrap().into_inner();
        assert_eq!(ok.actions.len(), 4);
    }

    // Longer than the model's token limit: truncated, and the response says so.
    let long = PlanRequest { instruction: "turn left at the red tower then ".repeat(60), ..good.clone() };
    let resp = c.plan(long).await.unwrap().into_inner();
    assert!(resp.instruction_truncated);
    let short = c.plan(good).await.unwrap().into_inner();
    assert!(!short.instruction_truncated);
    assert!(resp.instruction_tokens > short.instruction_tokens);
    server.shutdown();
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_is_resource_exhausted_at_once_and_deadlines_are_honoured() {
    let model = tiny_model_dir();
    // One model worker: a second one would serve the short-deadline request
    // while the first is busy.
    let server = start_server(model.path(), |a| {
        a.max_queue = 1;
        a.max_batch_size = 1;
        a.batch_wait_ms = 0;
        a.max_denoising_steps = 1000;
        a.model_workers = 1;
    })
    .await;
    let c = client(server.grpc_addr).await;
    let mut slow = request(rgb8_frames(32, 32, 3));
    slow.options.as_mut().unwrap().denoising_steps = Some(200);
    let mut calls = Vec::new();
    for i in 0..6 {
        let mut c = c.clone();
        let mut r = slow.clone();
        r.step = i;
        calls.push(tokio::spawn(async move { c.plan(r).await }));
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut codes = Vec::new();
    for call in calls {
        codes.push(match call.await.unwrap() {
            Ok(_) => Code::Ok,
            Err(s) => s.code(),
        });
    }
    assert!(codes.contains(&Code::ResourceExhausted), "{codes:?}");
    assert!(codes.contains(&Code::Ok), "{codes:?}");

    // Keep the model busy, then send a request with a short deadline.
    let mut busy_client = c.clone();
    let busy = tokio::spawn({
        let mut r = slow.clone();
        // Long enough (about 1 s even on an idle machine) to outlast the short deadline.
        r.options.as_mut().unwrap().denoising_steps = Some(1000);
        async move { busy_client.plan(r).await }
    });
    tokio::time::sleep(Duration::from_millis(20)).await;
    let mut short = Request::new(request(rgb8_frames(32, 32, 3)));
    short.set_timeout(Duration::from_millis(250));
    let status = c.clone().plan(short).await.unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    busy.await.unwrap().unwrap();
    server.shutdown();
    server.wait().await.unwrap();
}

/// A Plan its client gives up on is still counted, as CANCELLED, and a flag
/// value the server cannot run with fails `start` before anything is bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancelled_plan_is_counted_and_bad_flags_fail_before_binding() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |a| a.max_denoising_steps = 1000).await;
    let mut c = client(server.grpc_addr).await;
    let mut slow = request(rgb8_frames(32, 32, 3));
    slow.options.as_mut().unwrap().denoising_steps = Some(1000);
    // Dropping the call's future resets its stream; the server drops the handler.
    let given_up = tokio::time::timeout(Duration::from_millis(100), c.plan(slow)).await;
    assert!(given_up.is_err(), "a 1000-step plan of the tiny model takes longer than 100 ms");
    let mut body = String::new();
    for _ in 0..50 {
        body = worldfly_tests::http_get(server.metrics_addr, "/metrics").await;
        if body.contains("worldfly_requests_total{code=\"Cancelled\"}") {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(body.contains("worldfly_requests_total{code=\"Cancelled\"}"), "/metrics:\n{body}");
    server.shutdown();
    server.wait().await.unwrap();

    let mut args = worldfly_server::ServerArgs::for_model(model.path());
    args.addr = "127.0.0.1:0".parse().unwrap();
    args.metrics_addr = "127.0.0.1:0".parse().unwrap();
    args.dtype = "bf16".into();
    let refused = worldfly_server::start(args).await.err().expect("--dtype bf16 is refused by start");
    assert!(refused.to_string().starts_with("--dtype bf16"), "{refused}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn api_key_is_required_but_health_stays_open() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |a| a.api_key = Some("s3cret-key".into())).await;
    let mut c = client(server.grpc_addr).await;
    let status = c.info(InfoRequest {}).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    let mut wrong = Request::new(InfoRequest {});
    wrong.metadata_mut().insert("authorization", "Bearer s3cret-kez".parse().unwrap());
    assert_eq!(c.info(wrong).await.unwrap_err().code(), Code::Unauthenticated);
    let mut right = Request::new(request(rgb8_frames(32, 32, 3)));
    right.metadata_mut().insert("authorization", "Bearer s3cret-key".parse().unwrap());
    assert_eq!(c.plan(right).await.unwrap().into_inner().actions.len(), 4);
    assert_eq!(health_status(server.grpc_addr).await.unwrap(), ServingStatus::Serving);
    server.shutdown();
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_flips_at_shutdown_and_in_flight_plans_finish() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |a| a.shutdown_grace = 0.5).await;
    let addr = server.grpc_addr;
    assert_eq!(health_status(addr).await.unwrap(), ServingStatus::Serving);
    let mut c = client(addr).await;
    let mut slow = request(rgb8_frames(32, 32, 3));
    slow.options.as_mut().unwrap().denoising_steps = Some(100);
    let in_flight = tokio::spawn(async move { c.plan(slow).await });
    tokio::time::sleep(Duration::from_millis(20)).await;
    server.shutdown();
    tokio::time::sleep(Duration::from_millis(100)).await;
    // During the grace period the health service says NOT_SERVING, and
    // `/metrics` still answers, so Prometheus sees the server go.
    assert_eq!(health_status(addr).await.unwrap(), ServingStatus::NotServing);
    let body = worldfly_tests::http_get(server.metrics_addr, "/metrics").await;
    assert!(body.contains("worldfly_serving 0"), "/metrics during the drain:\n{body}");
    let resp = in_flight.await.unwrap().expect("the in-flight plan finishes during the drain");
    assert_eq!(resp.into_inner().actions.len(), 4);
    server.wait().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_endpoint_shows_the_latency_histograms() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    for step in 0..3 {
        let mut r = request(rgb8_frames(32, 32, 3));
        r.step = step;
        c.plan(r).await.unwrap();
    }
    let body = worldfly_tests::http_get(server.metrics_addr, "/metrics").await;
    for name in [
        "worldfly_plan_duration_seconds_bucket",
        "worldfly_plan_duration_seconds_count",
        "worldfly_denoise_duration_seconds_bucket",
        "worldfly_queue_duration_seconds_bucket",
        "worldfly_batch_size_bucket",
        "worldfly_requests_total{code=\"Ok\"}",
        "worldfly_cache_hits_total",
        "worldfly_model_info",
    ] {
        assert!(body.contains(name), "/metrics lacks {name}:\n{body}");
    }
    server.shutdown();
    server.wait().await.unwrap();
}

/// `--action-noise-scale` overrides the model config, Info reports it, and
/// at 0 an action-only model's plan no longer depends on the seed (its only
/// noise is the action noise); a negative value is refused at load with the
/// flag's name.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn action_noise_scale_flag_is_reported_and_applied() {
    let model = worldfly_tests::tiny_model_dir_with(worldfly_model::Variant::ActionOnly);
    let default = start_server(model.path(), |_| {}).await;
    let mut c = client(default.grpc_addr).await;
    assert_eq!(c.info(InfoRequest {}).await.unwrap().into_inner().action_noise_scale, Some(1.0));
    let seeded = |seed| {
        let mut r = request(rgb8_frames(40, 30, 3));
        r.options.as_mut().unwrap().seed = Some(seed);
        r
    };
    let a = c.plan(seeded(1)).await.unwrap().into_inner();
    let b = c.plan(seeded(2)).await.unwrap().into_inner();
    assert_ne!(a.actions, b.actions, "at scale 1 the seed must matter");
    // An action-only model imagines no frames: asking for them is an error, not an empty list.
    let mut wants_frames = seeded(1);
    wants_frames.options.as_mut().unwrap().return_future_frames = true;
    let status = c.plan(wants_frames).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with("options.return_future_frames:"), "{}", status.message());
    default.shutdown();
    default.wait().await.unwrap();

    let cold = start_server(model.path(), |a| a.action_noise_scale = Some(0.0)).await;
    let mut c = client(cold.grpc_addr).await;
    assert_eq!(c.info(InfoRequest {}).await.unwrap().into_inner().action_noise_scale, Some(0.0));
    let a = c.plan(seeded(1)).await.unwrap().into_inner();
    let b = c.plan(seeded(2)).await.unwrap().into_inner();
    assert_eq!(a.actions, b.actions, "at scale 0 the plan is the deterministic flow from zero noise");
    cold.shutdown();
    cold.wait().await.unwrap();

    let mut args = worldfly_server::ServerArgs::for_model(model.path());
    args.addr = "127.0.0.1:0".parse().unwrap();
    args.metrics_addr = "127.0.0.1:0".parse().unwrap();
    args.action_noise_scale = Some(-1.0);
    let server = worldfly_server::start(args).await.expect("binds");
    let err = server.ready().await.unwrap_err().to_string();
    assert!(err.contains("--action-noise-scale") && err.contains(">= 0"), "{err}");
}

/// A model trained with `odometry_conditioning` says so in Info, refuses a
/// Plan without odometry (naming the field), and plans by the odometry sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_odometry_model_requires_odometry_and_answers_by_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = worldfly_model::WorldFlyConfig { odometry_conditioning: true, ..worldfly_model::WorldFlyConfig::tiny() };
    worldfly_model::plan::WorldFly::write_untrained(dir.path(), cfg, 7).unwrap();
    let server = start_server(dir.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    assert!(c.info(InfoRequest {}).await.unwrap().into_inner().odometry_conditioning);
    let bare = request(rgb8_frames(32, 32, 3));
    let status = c.plan(bare.clone()).await.expect_err("no odometry");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with("odometry:"), "{:?}", status.message());
    let flown = |distance_m| PlanRequest { odometry: Some(Odometry { distance_m, turned_deg: 90.0, leg_distance_m: None }), ..bare.clone() };
    let near = c.plan(flown(10.0)).await.unwrap().into_inner();
    let far = c.plan(flown(160.0)).await.unwrap().into_inner();
    assert_eq!(near.actions.len(), 4);
    assert_ne!(near.actions, far.actions, "the odometry must reach the plan");
    assert_eq!(c.plan(flown(10.0)).await.unwrap().into_inner().actions, near.actions);
    // A model without the option reports false.
    let plain = tiny_model_dir();
    let server = start_server(plain.path(), |_| {}).await;
    assert!(!client(server.grpc_addr).await.info(InfoRequest {}).await.unwrap().into_inner().odometry_conditioning);
}

/// A model trained with `odometry_leg` says so in Info, refuses odometry
/// without the leg distance (naming the field), and plans by the leg sent.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_leg_odometry_model_requires_the_leg_distance_and_answers_by_it() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = worldfly_model::WorldFlyConfig { odometry_conditioning: true, odometry_leg: true, ..worldfly_model::WorldFlyConfig::tiny() };
    worldfly_model::plan::WorldFly::write_untrained(dir.path(), cfg, 7).unwrap();
    let server = start_server(dir.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert!(info.odometry_conditioning && info.odometry_leg, "{info:?}");
    let bare = request(rgb8_frames(32, 32, 3));
    let on_leg = |leg_distance_m| PlanRequest { odometry: Some(Odometry { distance_m: 120.0, turned_deg: 90.0, leg_distance_m }), ..bare.clone() };
    let status = c.plan(on_leg(None)).await.expect_err("no leg distance");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().starts_with("odometry.leg_distance_m:"), "{:?}", status.message());
    let status = c.plan(on_leg(Some(130.0))).await.expect_err("a leg longer than the path");
    assert!(status.message().starts_with("odometry.leg_distance_m:"), "{:?}", status.message());
    let turned = c.plan(on_leg(Some(0.0))).await.unwrap().into_inner();
    let along = c.plan(on_leg(Some(60.0))).await.unwrap().into_inner();
    assert_ne!(turned.actions, along.actions, "the leg distance must reach the plan");
}

/// Info reports the message cap; the default cap admits 3 raw RGB8 frames
/// at the default --max-frame-side (2048), and a message over a smaller cap
/// fails with OUT_OF_RANGE.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_message_cap_admits_raw_frames_at_the_largest_side() {
    let model = tiny_model_dir();
    let server = start_server(model.path(), |_| {}).await;
    let mut c = client(server.grpc_addr).await;
    let info = c.info(InfoRequest {}).await.unwrap().into_inner();
    assert_eq!((info.max_message_bytes, info.max_frame_side), (40 << 20, 2048), "{info:?}");
    let side = info.max_frame_side;
    let resp = c.plan(request(rgb8_frames(side, side, 3))).await.expect("3 raw frames at the largest side are served");
    assert_eq!(resp.into_inner().actions.len(), 4);

    let capped = start_server(model.path(), |a| a.max_message_mib = 1).await;
    let mut c = client(capped.grpc_addr).await;
    assert_eq!(c.info(InfoRequest {}).await.unwrap().into_inner().max_message_bytes, 1 << 20);
    let status = c.plan(request(rgb8_frames(600, 600, 3))).await.expect_err("3 MiB over a 1 MiB cap");
    assert_eq!(status.code(), Code::OutOfRange, "{status:?}");
}
