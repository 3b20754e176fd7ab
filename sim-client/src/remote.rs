//! The gRPC client of `--policy server`: one or more `worldfly.v1.Planner`
//! servers sharing the load, the API key, per-call deadlines and retries.
//!
//! Error policy (issue 7): UNAVAILABLE, RESOURCE_EXHAUSTED and connection
//! errors are transient (a server restarting, a full queue) and retried with
//! exponential backoff up to a limit; every other code (INVALID_ARGUMENT above
//! all) means the request or the server is wrong, and retrying would only hide
//! it, so it fails at once with the server's message.
//!
//! Load sharing: each episode leases the server with the fewest episodes in
//! flight (ties: the first listed), so several servers split a run evenly and
//! one episode stays on one server (its frame and instruction caches stay
//! warm). On a transient error the next attempt moves to the next server.
//!
//! Admission: a server refuses a Plan with RESOURCE_EXHAUSTED once
//! `max_queue` requests wait for its model, so this client keeps at most
//! `max_queue` (from the server's Info) of its own Plans in flight to each
//! server and queues the rest itself. Without the bound, `--concurrency 8
//! --consensus 16` sent 128 Plans at once to a server with a queue of 64
//! and turned most of them into retries that could run out. The bound does
//! not count the batches being computed: between two batches every Plan in
//! flight may be waiting (a bound of `max_queue + max_batch_size` still
//! drew refusals). A server shared with other clients can still be full:
//! that stays a retry.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use tonic::metadata::{Ascii, MetadataValue};
use tonic::transport::{Channel, Endpoint};
use tokio::sync::Semaphore;
use tonic::{Code, Request, Status};
use worldfly_proto::v1::planner_client::PlannerClient;
use worldfly_proto::v1::{InfoRequest, InfoResponse, PlanRequest, PlanResponse};

/// Largest message either way: 3 RGB8 224x224 frames are 450 KiB and 4 PNG
/// future frames far less, so 64 MiB leaves room for larger cameras without
/// ever hitting tonic's 4 MiB default by surprise.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Exponential backoff: attempt `k` (0-based) of a retry waits
/// `min(initial * 2^k, max)`; after `limit` retries the call gives up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    pub limit: u32,
    pub initial: Duration,
    pub max: Duration,
}

impl Default for RetryPolicy {
    /// About 30 s of patience in all (0.25 + 0.5 + ... + 8 + 8 + 8 s): enough
    /// for a server to restart and load a model, short enough to notice one
    /// that is gone.
    fn default() -> Self {
        RetryPolicy { limit: 8, initial: Duration::from_millis(250), max: Duration::from_secs(8) }
    }
}

impl RetryPolicy {
    /// The wait before retry number `retry` (0 for the first retry).
    pub fn delay(&self, retry: u32) -> Duration {
        // 2^31 overflows nothing in f64 and is capped right after.
        let factor = 2f64.powi(retry.min(31) as i32);
        Duration::from_secs_f64((self.initial.as_secs_f64() * factor).min(self.max.as_secs_f64()))
    }

    /// Total time spent waiting when every retry fails.
    pub fn total_wait(&self) -> Duration {
        (0..self.limit).map(|k| self.delay(k)).sum()
    }
}

/// Whether a failed call is worth retrying: UNAVAILABLE, RESOURCE_EXHAUSTED,
/// or any status caused by a connection error (an I/O or transport error in
/// its source chain, e.g. a connection reset while the server restarts).
pub fn is_transient(status: &Status) -> bool {
    if matches!(status.code(), Code::Unavailable | Code::ResourceExhausted) {
        return true;
    }
    let mut source = std::error::Error::source(status);
    while let Some(e) = source {
        if e.is::<std::io::Error>() || e.is::<tonic::transport::Error>() {
            return true;
        }
        source = e.source();
    }
    false
}

#[derive(Debug, thiserror::Error)]
pub enum RemoteError {
    #[error("--server {url:?}: {reason}")]
    BadUrl { url: String, reason: String },
    #[error("--api-key: {0}")]
    BadApiKey(String),
    #[error(
        "server {server}: {rpc} still failing after {attempts} attempts over {waited:.1} s \
         (last error {code:?}: {message}); the server stays unavailable. Finished episodes are \
         written; start the server again and rerun with --resume"
    )]
    GaveUp { server: String, rpc: &'static str, attempts: u32, waited: f64, code: Code, message: String },
    #[error("server {server}: {rpc} failed with {code:?}: {message}{hint}")]
    Failed { server: String, rpc: &'static str, code: Code, message: String, hint: &'static str },
    #[error("server {server}: {problem}")]
    Incompatible { server: String, problem: String },
}

fn hint(code: Code) -> &'static str {
    match code {
        Code::InvalidArgument => " (not retried: the request is wrong; please report this as a bug)",
        Code::Unauthenticated => " (check --api-key / WORLDFLY_API_KEY)",
        Code::OutOfRange => " (not retried: a message over a size limit, the server's --max-message-mib (its Info's max_message_bytes) or this client's 64 MiB)",
        Code::DeadlineExceeded => " (the server was too slow for --plan-timeout; raise it or lower --concurrency)",
        _ => " (not retried: only UNAVAILABLE, RESOURCE_EXHAUSTED and connection errors are)",
    }
}

struct Server {
    url: String,
    client: PlannerClient<Channel>,
    /// Episodes currently leased to this server.
    active: AtomicUsize,
    /// This client's Plans in flight to the server, bounded by what it admits
    /// (set from its Info by [`ServerPool::info_all`]; unbounded before).
    in_flight: OnceLock<Semaphore>,
}

/// How many Plans a server admits at once without refusing any, whatever
/// its workers are doing: its `max_queue` (all of them may be waiting between
/// two batches). `None` when the Info does not say (a server older than the
/// field).
pub fn admitted_plans(info: &InfoResponse) -> Option<usize> {
    (info.max_queue > 0).then_some(info.max_queue as usize)
}

/// The servers of one run. Cheap to share by reference between worker threads.
pub struct ServerPool {
    servers: Vec<Server>,
    authorization: Option<MetadataValue<Ascii>>,
    retry: RetryPolicy,
    timeout: Duration,
}

/// An episode's hold on one server of the pool (released on drop).
pub struct Lease<'p> {
    pool: &'p ServerPool,
    index: usize,
}

impl Lease<'_> {
    pub fn url(&self) -> &str {
        &self.pool.servers[self.index].url
    }

}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        self.pool.servers[self.index].active.fetch_sub(1, Ordering::Relaxed);
    }
}

impl ServerPool {
    /// Channels to every URL. They connect lazily (and reconnect by
    /// themselves), so a server that is still starting is a retry, not an
    /// error. Must be called inside a tokio runtime.
    pub fn new(urls: &[String], api_key: Option<&str>, retry: RetryPolicy, timeout: Duration) -> Result<Self, RemoteError> {
        if urls.is_empty() {
            return Err(RemoteError::BadUrl { url: String::new(), reason: "no server given".into() });
        }
        let mut servers = Vec::with_capacity(urls.len());
        for url in urls {
            let url = url.trim().to_string();
            if !url.starts_with("http://") {
                return Err(RemoteError::BadUrl { url, reason: "expected a plaintext http://HOST:PORT URL".into() });
            }
            let endpoint = Endpoint::from_shared(url.clone())
                .map_err(|e| RemoteError::BadUrl { url: url.clone(), reason: e.to_string() })?
                .connect_timeout(Duration::from_secs(5))
                .tcp_nodelay(true);
            let client = PlannerClient::new(endpoint.connect_lazy())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES);
            servers.push(Server { url, client, active: AtomicUsize::new(0), in_flight: OnceLock::new() });
        }
        let authorization = match api_key.filter(|k| !k.is_empty()) {
            None => None,
            Some(k) => Some(
                format!("Bearer {k}")
                    .parse::<MetadataValue<Ascii>>()
                    .map_err(|_| RemoteError::BadApiKey("must be printable ASCII".into()))?,
            ),
        };
        Ok(ServerPool { servers, authorization, retry, timeout })
    }

    pub fn urls(&self) -> Vec<&str> {
        self.servers.iter().map(|s| s.url.as_str()).collect()
    }

    /// Lease the least busy server for one episode.
    pub fn lease(&self) -> Lease<'_> {
        let index = (0..self.servers.len()).min_by_key(|&i| self.servers[i].active.load(Ordering::Relaxed)).unwrap_or(0);
        self.servers[index].active.fetch_add(1, Ordering::Relaxed);
        Lease { pool: self, index }
    }

    fn request<T>(&self, message: T) -> Request<T> {
        let mut r = Request::new(message);
        r.set_timeout(self.timeout);
        if let Some(a) = &self.authorization {
            r.metadata_mut().insert("authorization", a.clone());
        }
        r
    }

    /// Info of every server (retried like Plan: a server may still be
    /// loading). Also bounds this client's Plans in flight to each server by
    /// what its Info says it admits ([`admitted_plans`]).
    pub async fn info_all(&self) -> Result<Vec<(String, InfoResponse)>, RemoteError> {
        let mut out = Vec::with_capacity(self.servers.len());
        for first in 0..self.servers.len() {
            let mut index = first;
            let info = self
                .with_retries("Info", &mut index, false, |i| {
                    let mut c = self.servers[i].client.clone();
                    let r = self.request(InfoRequest {});
                    async move { c.info(r).await }
                })
                .await?;
            if let Some(n) = admitted_plans(&info) {
                // The first Info's bound stays: a server restarted mid-run
                // with a smaller --max-queue turns the excess back into retries.
                let _ = self.servers[first].in_flight.set(Semaphore::new(n.min(Semaphore::MAX_PERMITS)));
            }
            out.push((self.servers[first].url.clone(), info));
        }
        Ok(out)
    }

    /// Plans on the leased server, all at once so that the server can batch
    /// them (`--consensus N` sends the N samples of a step this way). Each is
    /// retried, moving to the next server of the pool after each transient
    /// error; the first that fails for good fails the call and the others
    /// are dropped. Responses come in request order. If retries moved a
    /// request to another server, the lease follows the first one that moved.
    pub async fn plan_all(&self, lease: &mut Lease<'_>, requests: &[PlanRequest]) -> Result<Vec<PlanResponse>, RemoteError> {
        let leased = lease.index;
        let calls = requests.iter().map(|request| async move {
            let mut index = leased;
            let response = self
                .with_retries("Plan", &mut index, true, |i| {
                    let server = &self.servers[i];
                    let mut c = server.client.clone();
                    let r = self.request(request.clone());
                    async move {
                        // The permit is held for the call only (never across
                        // calls), so waiting for one cannot deadlock. The
                        // semaphore is never closed (acquire cannot fail).
                        let _permit = match server.in_flight.get() {
                            Some(s) => s.acquire().await.ok(),
                            None => None,
                        };
                        c.plan(r).await
                    }
                })
                .await?;
            Ok::<_, RemoteError>((response, index))
        });
        let answered = futures_util::future::try_join_all(calls).await?;
        if let Some(&(_, index)) = answered.iter().find(|(_, index)| *index != leased) {
            self.servers[leased].active.fetch_sub(1, Ordering::Relaxed);
            self.servers[index].active.fetch_add(1, Ordering::Relaxed);
            lease.index = index;
        }
        Ok(answered.into_iter().map(|(response, _)| response).collect())
    }

    /// Run `call(server index)` until it succeeds, fails for good, or the
    /// retries run out; with `rotate`, each retry goes to the next server.
    async fn with_retries<T, F, Fut>(&self, rpc: &'static str, index: &mut usize, rotate: bool, mut call: F) -> Result<T, RemoteError>
    where
        F: FnMut(usize) -> Fut,
        Fut: std::future::Future<Output = Result<tonic::Response<T>, Status>>,
    {
        let start = Instant::now();
        let mut retry = 0u32;
        loop {
            let server = &self.servers[*index].url;
            match call(*index).await {
                Ok(resp) => return Ok(resp.into_inner()),
                Err(status) if is_transient(&status) && retry < self.retry.limit => {
                    if retry == 0 {
                        // Said once per call, so a restarting server is visible without flooding.
                        eprintln!(
                            "server {server}: {rpc} failed with {:?} ({}); retrying with backoff (at most {} times)",
                            status.code(),
                            status.message(),
                            self.retry.limit
                        );
                    }
                    tokio::time::sleep(self.retry.delay(retry)).await;
                    retry += 1;
                    if rotate {
                        *index = (*index + 1) % self.servers.len();
                    }
                }
                Err(status) if is_transient(&status) => {
                    return Err(RemoteError::GaveUp {
                        server: server.clone(),
                        rpc,
                        attempts: retry + 1,
                        waited: start.elapsed().as_secs_f64(),
                        code: status.code(),
                        message: status.message().to_string(),
                    })
                }
                Err(status) => {
                    return Err(RemoteError::Failed {
                        server: server.clone(),
                        rpc,
                        code: status.code(),
                        message: status.message().to_string(),
                        hint: hint(status.code()),
                    })
                }
            }
        }
    }
}

/// What the evaluation needs from a server, checked against its Info before
/// the first episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Requirements {
    /// The simulator's history (L_h).
    pub history_length: u32,
    /// The simulator's chunk (K).
    pub chunk_length: u32,
    pub future_frames: bool,
    pub denoising_steps: Option<u32>,
}

/// Refuse a server whose model does not fit the simulator's protocol.
pub fn check_info(server: &str, info: &InfoResponse, need: &Requirements) -> Result<(), RemoteError> {
    let bad = |problem: String| Err(RemoteError::Incompatible { server: server.to_string(), problem });
    if info.history_length != need.history_length {
        return bad(format!(
            "Info.history_length is {} but the simulator sends the last {} frames; serve a model with L_h = {}",
            info.history_length, need.history_length, need.history_length
        ));
    }
    if info.chunk_length != need.chunk_length {
        return bad(format!(
            "Info.chunk_length is {} but the simulator's protocol uses chunks of {} actions; serve a model with K = {}",
            info.chunk_length, need.chunk_length, need.chunk_length
        ));
    }
    if need.future_frames && !info.supports_future_frames {
        return bad(format!(
            "model {} ({}) returns no future frames, so --imagination-metrics cannot be computed",
            info.model_id, info.variant
        ));
    }
    if let Some(s) = need.denoising_steps {
        if s == 0 || s > info.max_denoising_steps {
            return bad(format!("--denoising-steps {s} is outside the server's range 1..={}", info.max_denoising_steps));
        }
    }
    Ok(())
}

/// Several servers must serve the very same model with the same sampling
/// settings, or the run would mix policies (and its summary, which records
/// the first server's Info, would describe only some of its episodes). Info
/// fields that shape a plan are compared; limits, the device and the
/// server version are not.
pub fn check_same_model(infos: &[(String, InfoResponse)]) -> Result<(), RemoteError> {
    let Some((first_url, first)) = infos.first() else { return Ok(()) };
    for (url, info) in &infos[1..] {
        if info.model_sha256 != first.model_sha256 {
            return Err(RemoteError::Incompatible {
                server: url.clone(),
                problem: format!(
                    "serves model {} (sha256 {}) but {first_url} serves {} (sha256 {}); all --server URLs must serve the same model",
                    info.model_id, info.model_sha256, first.model_id, first.model_sha256
                ),
            });
        }
        let noise = |i: &InfoResponse| action_noise_scale(i).to_string();
        let fields: [(&str, String, String); 10] = [
            ("variant", info.variant.clone(), first.variant.clone()),
            ("preset", info.preset.clone(), first.preset.clone()),
            ("default_denoising_steps", info.default_denoising_steps.to_string(), first.default_denoising_steps.to_string()),
            ("action_noise_scale", noise(info), noise(first)),
            ("image_width x image_height", format!("{}x{}", info.image_width, info.image_height), format!("{}x{}", first.image_width, first.image_height)),
            ("frame_codec", info.frame_codec.clone(), first.frame_codec.clone()),
            ("max_instruction_tokens", info.max_instruction_tokens.to_string(), first.max_instruction_tokens.to_string()),
            ("odometry_conditioning", info.odometry_conditioning.to_string(), first.odometry_conditioning.to_string()),
            ("odometry_leg", info.odometry_leg.to_string(), first.odometry_leg.to_string()),
            ("action_space", format!("{:?}", info.action_space), format!("{:?}", first.action_space)),
        ];
        if let Some((field, this, there)) = fields.into_iter().find(|(_, a, b)| a != b) {
            let differs = match field {
                "action_space" => format!("Info.action_space is another table than {first_url}'s"),
                _ => format!("Info.{field} is {this} but {first_url} has {there}"),
            };
            return Err(RemoteError::Incompatible {
                server: url.clone(),
                problem: format!("{differs}; all --server URLs must serve the same model with the same settings"),
            });
        }
    }
    Ok(())
}

/// The action noise scale `info`'s server samples at: servers older than
/// the field leave it out, and they sampled at 1.
pub fn action_noise_scale(info: &InfoResponse) -> f64 {
    info.action_noise_scale.unwrap_or(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_is_capped() {
        let p = RetryPolicy { limit: 6, initial: Duration::from_millis(100), max: Duration::from_millis(1000) };
        let d: Vec<u128> = (0..6).map(|k| p.delay(k).as_millis()).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1000, 1000]);
        assert_eq!(p.total_wait(), Duration::from_millis(3500));
        // Huge retry numbers stay at the cap (no overflow).
        assert_eq!(p.delay(u32::MAX), Duration::from_millis(1000));
        assert_eq!(RetryPolicy { limit: 0, ..p }.total_wait(), Duration::ZERO);
    }

    #[test]
    fn a_server_admits_its_queue() {
        let mut i = InfoResponse { max_queue: 64, max_batch_size: 8, ..Default::default() };
        assert_eq!(admitted_plans(&i), Some(64));
        i.max_queue = 0;
        assert_eq!(admitted_plans(&i), None, "an Info without the field sets no bound");
    }

    #[test]
    fn only_unavailable_exhausted_and_connection_errors_are_transient() {
        assert!(is_transient(&Status::unavailable("down")));
        assert!(is_transient(&Status::resource_exhausted("queue full")));
        for s in [Status::invalid_argument("frames: 2"), Status::internal("x"), Status::unauthenticated("k"), Status::deadline_exceeded("t")] {
            assert!(!is_transient(&s), "{s:?}");
        }
        let reset = Status::from_error(Box::new(std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset")));
        assert!(is_transient(&reset), "{reset:?}");
    }

    fn info(history: u32, chunk: u32) -> InfoResponse {
        InfoResponse {
            model_id: "m".into(),
            model_sha256: "a".repeat(64),
            history_length: history,
            chunk_length: chunk,
            max_denoising_steps: 50,
            supports_future_frames: true,
            variant: "worldfly".into(),
            ..InfoResponse::default()
        }
    }

    const NEED: Requirements = Requirements { history_length: 3, chunk_length: 4, future_frames: false, denoising_steps: None };

    #[test]
    fn info_mismatch_is_refused_naming_the_field() {
        assert!(check_info("s", &info(3, 4), &NEED).is_ok());
        let e = check_info("s", &info(2, 4), &NEED).unwrap_err().to_string();
        assert!(e.contains("Info.history_length is 2") && e.contains("last 3 frames"), "{e}");
        let e = check_info("s", &info(3, 8), &NEED).unwrap_err().to_string();
        assert!(e.contains("Info.chunk_length is 8"), "{e}");
        let mut no_frames = info(3, 4);
        no_frames.supports_future_frames = false;
        assert!(check_info("s", &no_frames, &NEED).is_ok());
        let e = check_info("s", &no_frames, &Requirements { future_frames: true, ..NEED }).unwrap_err().to_string();
        assert!(e.contains("--imagination-metrics"), "{e}");
        for steps in [0, 51] {
            let e = check_info("s", &info(3, 4), &Requirements { denoising_steps: Some(steps), ..NEED }).unwrap_err().to_string();
            assert!(e.contains("--denoising-steps"), "{e}");
        }
        let mut other = info(3, 4);
        other.model_sha256 = "b".repeat(64);
        assert!(check_same_model(&[("a".into(), info(3, 4)), ("b".into(), info(3, 4))]).is_ok());
        let e = check_same_model(&[("a".into(), info(3, 4)), ("b".into(), other)]).unwrap_err().to_string();
        assert!(e.contains("same model"), "{e}");
    }

    /// Servers of one model that would sample otherwise are refused too,
    /// naming the server and the Info field.
    #[test]
    fn servers_with_other_sampling_settings_are_refused_naming_the_field() {
        let base = || InfoResponse { default_denoising_steps: 10, action_noise_scale: Some(1.0), ..info(3, 4) };
        // A server older than the noise scale field sampled at 1.
        assert!(check_same_model(&[("a".into(), base()), ("b".into(), InfoResponse { action_noise_scale: None, ..base() })]).is_ok());
        // The device and server version may differ.
        let elsewhere = InfoResponse { device: "cuda:1".into(), server_version: "0.2.0".into(), ..base() };
        assert!(check_same_model(&[("a".into(), base()), ("b".into(), elsewhere)]).is_ok());
        let cases: [(InfoResponse, &str); 5] = [
            (InfoResponse { action_noise_scale: Some(0.5), ..base() }, "Info.action_noise_scale is 0.5 but http://a has 1"),
            (InfoResponse { default_denoising_steps: 4, ..base() }, "Info.default_denoising_steps is 4 but http://a has 10"),
            (InfoResponse { variant: "action-only".into(), ..base() }, "Info.variant is action-only but http://a has worldfly"),
            (InfoResponse { odometry_conditioning: true, ..base() }, "Info.odometry_conditioning is true"),
            (InfoResponse { action_space: vec![Default::default()], ..base() }, "Info.action_space is another table"),
        ];
        for (other, want) in cases {
            let e = check_same_model(&[("http://a".into(), base()), ("http://b".into(), other)]).unwrap_err().to_string();
            assert!(e.starts_with("server http://b: ") && e.contains(want), "{e}");
        }
    }

    #[tokio::test]
    async fn urls_and_keys_are_checked() {
        let p = RetryPolicy::default();
        let t = Duration::from_secs(1);
        assert!(matches!(ServerPool::new(&[], None, p, t), Err(RemoteError::BadUrl { .. })));
        assert!(matches!(ServerPool::new(&["127.0.0.1:50051".into()], None, p, t), Err(RemoteError::BadUrl { .. })));
        assert!(matches!(ServerPool::new(&["http://127.0.0.1:1".into()], Some("bad\nkey"), p, t), Err(RemoteError::BadApiKey(_))));
        let pool = ServerPool::new(&["http://127.0.0.1:1".into(), "http://127.0.0.1:2".into()], Some("k"), p, t).unwrap();
        // Least busy first: two leases land on different servers.
        let a = pool.lease();
        let b = pool.lease();
        assert_ne!(a.url(), b.url());
        drop(a);
        assert_eq!(pool.lease().url(), "http://127.0.0.1:1");
    }
}
