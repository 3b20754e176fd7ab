//! The `worldfly.v1.Planner` gRPC service: Plan and Info.

use std::{
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc, OnceLock,
    },
    time::{Duration, Instant},
};

use tonic::{Request, Response, Status};
use tracing::Instrument;
use worldfly_proto::{
    action::decode_action,
    frame::png_frame,
    v1::{
        planner_server::Planner, Action, ActionPrimitive, Frame, InfoRequest, InfoResponse, PlanRequest,
        PlanResponse, Timing,
    },
};

use crate::{
    batcher::{Batcher, PlanResult},
    error::PlanError,
    metrics::{self as m, ms},
    validate::{self, validate, Limits},
};

/// What the service needs once the model is loaded.
struct Ready {
    batcher: Batcher,
    limits: Arc<Limits>,
    info: InfoResponse,
}

/// Shared between the service and the lifecycle code in `lib.rs`: empty while
/// the model loads (calls get UNAVAILABLE), set once, and marked draining at
/// shutdown (new calls get UNAVAILABLE, in-flight ones finish).
#[derive(Default)]
pub struct ReadyState {
    ready: OnceLock<Ready>,
    draining: AtomicBool,
}

impl ReadyState {
    /// Publish the loaded model.
    pub fn set(&self, batcher: Batcher, limits: Limits, info: InfoResponse) {
        let _ = self.ready.set(Ready { batcher, limits: Arc::new(limits), info });
    }

    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    /// Stop the model thread once nothing more will be submitted.
    pub fn close(&self) {
        if let Some(r) = self.ready.get() {
            r.batcher.close();
        }
    }

    fn get(&self) -> Result<&Ready, PlanError> {
        if self.draining.load(Ordering::SeqCst) {
            return Err(PlanError::Unavailable("server is shutting down".into()));
        }
        self.ready.get().ok_or_else(|| PlanError::Unavailable("model is still loading".into()))
    }
}

pub struct PlannerService {
    state: Arc<ReadyState>,
}

impl PlannerService {
    pub fn new(state: Arc<ReadyState>) -> Self {
        PlannerService { state }
    }

    async fn plan_inner(&self, request: PlanRequest, received: Instant, deadline: Option<Instant>) -> Result<PlanResponse, PlanError> {
        let ready = self.state.get()?;
        let _admitted = ready.batcher.admit()?;
        let limits = ready.limits.clone();
        // PNG/JPEG decoding and resizing are CPU work: keep them off the runtime's workers.
        let job = tokio::task::spawn_blocking(move || validate(request, &limits))
            .await
            .map_err(|e| PlanError::Internal(format!("validation task failed: {e}")))??;
        let denoising_steps = job.denoising_steps;
        let seed = job.seed;
        let want_frames = job.return_future_frames;
        let rx = ready.batcher.submit(job, deadline)?;
        let reply = match deadline {
            Some(d) => tokio::time::timeout_at(d.into(), rx)
                .await
                .map_err(|_| PlanError::DeadlineExceeded { waited_ms: ms(received.elapsed()) })?,
            None => rx.await,
        }
        .map_err(|_| PlanError::Unavailable("model thread stopped".into()))?;
        let result = reply.result?;
        let PlanResult { actions, future_frames, text_ms, encode_ms, denoise_ms, decode_ms, instruction_truncated, instruction_tokens } =
            result;
        let future_frames = if want_frames {
            tokio::task::spawn_blocking(move || {
                future_frames
                    .iter()
                    .map(|img| png_frame(img).map_err(|e| PlanError::Internal(format!("PNG encoding: {e}"))))
                    .collect::<Result<Vec<Frame>, PlanError>>()
            })
            .await
            .map_err(|e| PlanError::Internal(format!("PNG task failed: {e}")))??
        } else {
            Vec::new()
        };
        let actions: Vec<Action> = actions
            .iter()
            .map(|v| {
                let decoded = decode_action(v);
                if !decoded.valid {
                    metrics::counter!(m::INVALID_ACTIONS_TOTAL).increment(1);
                }
                Action { vector: v.to_vec(), primitive: ActionPrimitive::from(decoded.primitive) as i32, valid: decoded.valid }
            })
            .collect();
        for (name, value) in [
            (m::TEXT_ENCODE_DURATION, text_ms),
            (m::FRAME_ENCODE_DURATION, encode_ms),
            (m::FRAME_DECODE_DURATION, decode_ms),
        ] {
            metrics::histogram!(name).record(value / 1e3);
        }
        metrics::histogram!(m::DENOISE_DURATION).record(denoise_ms / 1e3);
        Ok(PlanResponse {
            actions,
            future_frames,
            timing: Some(Timing {
                queue_ms: reply.queue_ms,
                text_ms,
                encode_ms,
                denoise_ms,
                decode_ms,
                total_ms: ms(received.elapsed()),
                batch_size: reply.batch_size as u32,
                batch_compute_ms: reply.batch_compute_ms,
            }),
            model_id: ready.info.model_id.clone(),
            instruction_truncated,
            instruction_tokens,
            denoising_steps,
            seed,
        })
    }
}

#[tonic::async_trait]
impl Planner for PlannerService {
    async fn plan(&self, request: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let received = Instant::now();
        let deadline = grpc_deadline(&request, received);
        let request = request.into_inner();
        // The id goes into every log line of this call: only a valid one
        // (validation refuses the request otherwise).
        let logged_id = if validate::episode_id_problem(&request.episode_id).is_none() { request.episode_id.as_str() } else { "<invalid>" };
        let span = tracing::info_span!("plan", episode_id = %logged_id, step = request.step);
        let mut outcome = RecordOnDrop { received, code: tonic::Code::Cancelled };
        let result = self.plan_inner(request, received, deadline).instrument(span.clone()).await;
        let elapsed = received.elapsed();
        let code = match &result {
            Ok(_) => tonic::Code::Ok,
            Err(e) => e.code(),
        };
        outcome.code = code;
        drop(outcome);
        span.in_scope(|| match &result {
            Ok(r) => tracing::info!(total_ms = ms(elapsed), batch = r.timing.as_ref().map(|t| t.batch_size), "plan ok"),
            Err(e) => tracing::warn!(code = ?code, error = %e, "plan failed"),
        });
        result.map(Response::new).map_err(Status::from)
    }

    async fn info(&self, _request: Request<InfoRequest>) -> Result<Response<InfoResponse>, Status> {
        let result = self.state.get().map(|r| r.info.clone());
        let code = result.as_ref().map_or_else(|e| e.code(), |_| tonic::Code::Ok);
        metrics::counter!(m::REQUESTS_TOTAL, "code" => format!("{code:?}")).increment(1);
        result.map(Response::new).map_err(Status::from)
    }
}

/// Records a Plan's status code and latency once it ends. A call whose
/// client cancels (RST_STREAM, a disconnect) is dropped by the transport
/// mid-await and never reaches the recording code after it, so the drop
/// records it as CANCELLED: `worldfly_plan_duration_seconds` then covers
/// every Plan that reached the service.
struct RecordOnDrop {
    received: Instant,
    /// CANCELLED until the call sets its own code.
    code: tonic::Code,
}

impl Drop for RecordOnDrop {
    fn drop(&mut self) {
        metrics::counter!(m::REQUESTS_TOTAL, "code" => format!("{:?}", self.code)).increment(1);
        metrics::histogram!(m::PLAN_DURATION).record(self.received.elapsed().as_secs_f64());
    }
}

/// The request's deadline from its `grpc-timeout` header, moved early by a
/// fifth of the timeout (2 to 50 ms) so that our DEADLINE_EXCEEDED reaches the
/// client before its own timer fires: tonic clients enforce the timeout
/// locally and would report a bare CANCELLED instead. A job that has not
/// started by then could not have finished in time anyway.
fn grpc_deadline<T>(request: &Request<T>, received: Instant) -> Option<Instant> {
    let value = request.metadata().get("grpc-timeout")?.to_str().ok()?;
    let timeout = parse_grpc_timeout(value)?;
    let margin = (timeout / 5).clamp(Duration::from_millis(2), Duration::from_millis(50));
    Some(received + timeout.saturating_sub(margin))
}

/// Parse the gRPC wire format of a timeout: up to 8 digits and a unit letter.
fn parse_grpc_timeout(value: &str) -> Option<Duration> {
    if value.len() < 2 || value.len() > 9 {
        return None;
    }
    let (digits, unit) = value.split_at(value.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}


#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse() {
        assert_eq!(parse_grpc_timeout("100m"), Some(Duration::from_millis(100)));
        assert_eq!(parse_grpc_timeout("2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout("5000u"), Some(Duration::from_micros(5000)));
        assert_eq!(parse_grpc_timeout("1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout("m"), None);
        assert_eq!(parse_grpc_timeout("12x"), None);
        assert_eq!(parse_grpc_timeout("123456789S"), None);
    }
}
