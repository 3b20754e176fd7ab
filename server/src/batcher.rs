//! The bounded request queue and the dedicated model thread that drains it in
//! batches.
//!
//! Handlers `submit` validated jobs; the queue is bounded, and a full queue is
//! answered at once with RESOURCE_EXHAUSTED rather than letting latency grow
//! without limit. Each model worker is an OS thread (never a runtime worker)
//! owning one [`Backend`]; it loops: take the oldest job, wait at most
//! `batch_wait` (counted from that job's arrival) for company with the same
//! denoising step count, up to `max_batch_size`, drop jobs whose client went
//! away or whose deadline passed, run the batch, reply through each job's
//! oneshot channel. Several workers (`--model-workers`, Triton's "instance
//! group") drain the same queue, so on a CPU whose matmuls use one core each,
//! two batches compute at once.

use std::{
    collections::VecDeque,
    panic::AssertUnwindSafe,
    sync::{Arc, Condvar, Mutex, MutexGuard},
    thread::JoinHandle,
    time::{Duration, Instant},
};

use image::RgbImage;
use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore};

use crate::metrics::{self as m, ms};
use crate::{error::PlanError, validate::PlanJob};

/// The model, as the batcher sees it.
pub trait Backend: Send + 'static {
    /// Plans for jobs that share one denoising step count, in order. A failure
    /// of one job must not fail the others where that can be avoided.
    fn run_batch(&mut self, jobs: &[PlanJob]) -> Vec<Result<PlanResult, PlanError>>;
}

/// What the model computed for one job.
#[derive(Debug, Clone, Default)]
pub struct PlanResult {
    /// K continuous 8-dim action vectors, un-normalised.
    pub actions: Vec<[f32; 8]>,
    /// K imagined future frames, if the job asked for them.
    pub future_frames: Vec<RgbImage>,
    pub text_ms: f64,
    pub encode_ms: f64,
    pub denoise_ms: f64,
    pub decode_ms: f64,
    pub instruction_truncated: bool,
    pub instruction_tokens: u32,
}

/// The answer to one submitted job.
#[derive(Debug)]
pub struct Reply {
    pub result: Result<PlanResult, PlanError>,
    /// From submission until its batch started computing.
    pub queue_ms: f64,
    /// Jobs computed together with this one (including it).
    pub batch_size: usize,
    /// Wall time of the backend computing the whole batch (0 if dropped before compute).
    pub batch_compute_ms: f64,
}

#[derive(Debug, Clone)]
pub struct BatchConfig {
    pub max_batch_size: usize,
    pub max_queue: usize,
    pub batch_wait: Duration,
}

struct Pending {
    job: PlanJob,
    enqueued: Instant,
    deadline: Option<Instant>,
    reply: oneshot::Sender<Reply>,
}

/// Why a queued job is not computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DropReason {
    /// Its deadline passed (the client gets DEADLINE_EXCEEDED if it still listens).
    Deadline,
    /// The client cancelled or disconnected.
    ClientGone,
}

impl DropReason {
    fn label(self) -> &'static str {
        match self {
            DropReason::Deadline => "deadline",
            DropReason::ClientGone => "client_gone",
        }
    }
}

impl Pending {
    /// Whether this job should be dropped at `now` rather than computed. The
    /// deadline is tested first: the service's own timer fires at the same
    /// deadline and drops the receiver, so testing `is_closed` first would
    /// count nearly every expired job as `client_gone`.
    fn drop_reason(&self, now: Instant) -> Option<DropReason> {
        if self.deadline.is_some_and(|d| now >= d) {
            Some(DropReason::Deadline)
        } else if self.reply.is_closed() {
            Some(DropReason::ClientGone)
        } else {
            None
        }
    }

    /// Drop this job: count it, and tell a client still listening why.
    fn drop_for(self, reason: DropReason, now: Instant) {
        metrics::counter!(m::DROPPED_TOTAL, "reason" => reason.label()).increment(1);
        if reason == DropReason::Deadline {
            let waited_ms = ms(now - self.enqueued);
            let _ = self.reply.send(Reply {
                result: Err(PlanError::DeadlineExceeded { waited_ms }),
                queue_ms: waited_ms,
                batch_size: 0,
                batch_compute_ms: 0.0,
            });
        }
    }
}

/// Remove the jobs of `queue` that would be dropped at `now`, so that they
/// neither hold queue slots (a full queue of abandoned jobs would refuse
/// every retry) nor count as company for a batch.
fn purge_dead(queue: &mut VecDeque<Pending>, now: Instant) {
    if queue.iter().all(|p| p.drop_reason(now).is_none()) {
        return;
    }
    let mut live = VecDeque::with_capacity(queue.len());
    for p in queue.drain(..) {
        match p.drop_reason(now) {
            Some(reason) => p.drop_for(reason, now),
            None => live.push_back(p),
        }
    }
    *queue = live;
}

struct State {
    queue: VecDeque<Pending>,
    closed: bool,
}

struct Shared {
    state: Mutex<State>,
    wake: Condvar,
    config: BatchConfig,
}

impl Shared {
    /// A poisoned lock only means a panic happened while it was held; the queue
    /// itself is still consistent (every mutation is a single push/remove).
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Handle used by request handlers. Cheap to clone.
#[derive(Clone)]
pub struct Batcher {
    shared: Arc<Shared>,
    /// Plans admitted and not yet answered: the queue's capacity plus what
    /// the model workers compute at once. Taken ([`Batcher::admit`]) before
    /// a request's frames are decoded, so that a flood of large requests is
    /// refused before it costs decoding memory and CPU (the queue bound in
    /// [`Batcher::submit`] applies only after decoding).
    admission: Arc<Semaphore>,
}

impl Batcher {
    /// Start one model thread per backend (at least one), all draining the
    /// same queue.
    pub fn start<B: Backend>(backends: Vec<B>, config: BatchConfig) -> std::io::Result<(Batcher, Vec<JoinHandle<()>>)> {
        if backends.is_empty() {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "the batcher needs at least one model worker"));
        }
        let config = BatchConfig { max_batch_size: config.max_batch_size.max(1), ..config };
        let shared = Arc::new(Shared {
            state: Mutex::new(State { queue: VecDeque::new(), closed: false }),
            wake: Condvar::new(),
            config,
        });
        let in_flight = shared.config.max_queue.saturating_add(shared.config.max_batch_size.saturating_mul(backends.len()));
        let admission = Arc::new(Semaphore::new(in_flight));
        let mut handles = Vec::with_capacity(backends.len());
        for (i, backend) in backends.into_iter().enumerate() {
            let worker_shared = shared.clone();
            handles.push(
                std::thread::Builder::new()
                    .name(format!("worldfly-model-{i}"))
                    .spawn(move || run_worker(worker_shared, backend))?,
            );
        }
        Ok((Batcher { shared, admission }, handles))
    }

    /// Admit one Plan until the returned permit is dropped; `QueueFull`
    /// when as many are in flight as the queue and the workers hold.
    pub fn admit(&self) -> Result<OwnedSemaphorePermit, PlanError> {
        self.admission.clone().try_acquire_owned().map_err(|_| PlanError::QueueFull { capacity: self.shared.config.max_queue })
    }

    /// Queue a job. Fails at once with `QueueFull` when `max_queue` jobs are
    /// waiting, and with `Unavailable` once the batcher is closed.
    pub fn submit(&self, job: PlanJob, deadline: Option<Instant>) -> Result<oneshot::Receiver<Reply>, PlanError> {
        let (tx, rx) = oneshot::channel();
        let mut state = self.shared.lock();
        if state.closed {
            return Err(PlanError::Unavailable("server is shutting down".into()));
        }
        if state.queue.len() >= self.shared.config.max_queue {
            purge_dead(&mut state.queue, Instant::now());
        }
        if state.queue.len() >= self.shared.config.max_queue {
            return Err(PlanError::QueueFull { capacity: self.shared.config.max_queue });
        }
        state.queue.push_back(Pending { job, enqueued: Instant::now(), deadline, reply: tx });
        metrics::gauge!(m::QUEUE_DEPTH).set(state.queue.len() as f64);
        drop(state);
        self.shared.wake.notify_all();
        Ok(rx)
    }

    /// Refuse new jobs; the model thread finishes the queued ones and exits.
    pub fn close(&self) {
        self.shared.lock().closed = true;
        self.shared.wake.notify_all();
    }

    pub fn queue_depth(&self) -> usize {
        self.shared.lock().queue.len()
    }

    pub fn config(&self) -> &BatchConfig {
        &self.shared.config
    }
}

/// Block until a batch is ready; `None` once closed and drained.
fn next_batch(shared: &Shared) -> Option<Vec<Pending>> {
    let config = &shared.config;
    let mut state = shared.lock();
    loop {
        // Dead jobs first, so the batch takes its step count and its wait
        // from a live job (the oldest one alive now).
        purge_dead(&mut state.queue, Instant::now());
        if let Some(first) = state.queue.front() {
            let steps = first.job.denoising_steps;
            let wait_until = first.enqueued + config.batch_wait;
            loop {
                purge_dead(&mut state.queue, Instant::now());
                if state.queue.is_empty() {
                    break;
                }
                let company = state.queue.iter().filter(|p| p.job.denoising_steps == steps).count();
                let now = Instant::now();
                if company >= config.max_batch_size || state.closed || now >= wait_until {
                    break;
                }
                state = shared.wake.wait_timeout(state, wait_until - now).unwrap_or_else(|p| p.into_inner()).0;
            }
            let mut batch = Vec::with_capacity(config.max_batch_size);
            let mut rest = VecDeque::with_capacity(state.queue.len());
            for p in state.queue.drain(..) {
                if batch.len() < config.max_batch_size && p.job.denoising_steps == steps {
                    batch.push(p);
                } else {
                    rest.push_back(p);
                }
            }
            state.queue = rest;
            metrics::gauge!(m::QUEUE_DEPTH).set(state.queue.len() as f64);
            if batch.is_empty() {
                // Another worker took these jobs while this one waited.
                continue;
            }
            return Some(batch);
        }
        if state.closed {
            return None;
        }
        state = shared.wake.wait(state).unwrap_or_else(|p| p.into_inner());
    }
}

fn run_worker<B: Backend>(shared: Arc<Shared>, mut backend: B) {
    while let Some(batch) = next_batch(&shared) {
        let started = Instant::now();
        let mut live = Vec::with_capacity(batch.len());
        for p in batch {
            // Don't spend compute on a job nobody waits for or that is late.
            match p.drop_reason(started) {
                Some(reason) => p.drop_for(reason, started),
                None => live.push(p),
            }
        }
        if live.is_empty() {
            continue;
        }
        let jobs: Vec<PlanJob> = live.iter().map(|p| p.job.clone()).collect();
        let batch_size = jobs.len();
        metrics::histogram!(m::BATCH_SIZE).record(batch_size as f64);
        let compute_started = Instant::now();
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| backend.run_batch(&jobs)));
        let batch_compute_ms = ms(compute_started.elapsed());
        let mut results = match outcome {
            Ok(results) if results.len() == batch_size => results,
            Ok(results) => {
                let msg = format!("backend returned {} results for {batch_size} jobs", results.len());
                vec![Err(PlanError::Internal(msg)); batch_size]
            }
            Err(_) => {
                tracing::error!(batch_size, "model panicked; failing this batch only");
                vec![Err(PlanError::Internal("model panicked on this batch".into())); batch_size]
            }
        };
        for (p, result) in live.into_iter().zip(results.drain(..)) {
            let queue_ms = ms(started - p.enqueued);
            metrics::histogram!(m::QUEUE_DURATION).record(queue_ms / 1e3);
            let _ = p.reply.send(Reply { result, queue_ms, batch_size, batch_compute_ms });
        }
    }
    tracing::info!(thread = std::thread::current().name().unwrap_or("?"), "model thread: queue closed and drained, exiting");
}

#[cfg(test)]
mod tests {
    //! The batcher's own logic, with a trivial backend that records the batches
    //! it is given. The real model backend is exercised by the integration tests.
    use super::*;
    use std::sync::mpsc;

    struct Recording {
        batches: mpsc::Sender<Vec<u32>>,
        delay: Duration,
    }

    impl Backend for Recording {
        fn run_batch(&mut self, jobs: &[PlanJob]) -> Vec<Result<PlanResult, PlanError>> {
            std::thread::sleep(self.delay);
            let _ = self.batches.send(jobs.iter().map(|j| j.step).collect());
            jobs.iter()
                .map(|j| if j.step == 666 { panic!("boom") } else { Ok(PlanResult { instruction_tokens: j.step, ..Default::default() }) })
                .collect()
        }
    }

    fn job(step: u32, steps: u32) -> PlanJob {
        PlanJob {
            instruction: "go".into(),
            frames: vec![],
            denoising_steps: steps,
            seed: 0,
            return_future_frames: false,
            episode_id: "e".into(),
            step,
            odometry: None,
        }
    }

    fn start(max_batch: usize, max_queue: usize, wait_ms: u64, delay_ms: u64) -> (Batcher, mpsc::Receiver<Vec<u32>>) {
        let (tx, rx) = mpsc::channel();
        let (b, _h) = Batcher::start(
            vec![Recording { batches: tx, delay: Duration::from_millis(delay_ms) }],
            BatchConfig { max_batch_size: max_batch, max_queue, batch_wait: Duration::from_millis(wait_ms) },
        )
        .unwrap();
        (b, rx)
    }

    /// Blocks in every batch until the test lets it go, after telling the test
    /// it started: two batches in flight at once prove two workers compute
    /// concurrently, with no timing assumption.
    struct Gate {
        started: mpsc::Sender<u32>,
        go: Arc<Mutex<mpsc::Receiver<()>>>,
    }

    impl Backend for Gate {
        fn run_batch(&mut self, jobs: &[PlanJob]) -> Vec<Result<PlanResult, PlanError>> {
            let _ = self.started.send(jobs[0].step);
            let _ = self.go.lock().unwrap().recv_timeout(Duration::from_secs(10));
            jobs.iter().map(|_| Ok(PlanResult::default())).collect()
        }
    }

    #[tokio::test]
    async fn two_workers_compute_two_batches_at_once() {
        let (started_tx, started) = mpsc::channel();
        let (go_tx, go_rx) = mpsc::channel();
        let go = Arc::new(Mutex::new(go_rx));
        let gates = (0..2).map(|_| Gate { started: started_tx.clone(), go: go.clone() }).collect();
        let config = BatchConfig { max_batch_size: 1, max_queue: 8, batch_wait: Duration::ZERO };
        let (b, handles) = Batcher::start(gates, config).unwrap();
        assert_eq!(handles.len(), 2);
        let r1 = b.submit(job(1, 1), None).unwrap();
        let r2 = b.submit(job(2, 1), None).unwrap();
        // Both batches start before either is let go.
        let mut seen = vec![started.recv_timeout(Duration::from_secs(10)).unwrap(), started.recv_timeout(Duration::from_secs(10)).unwrap()];
        seen.sort();
        assert_eq!(seen, vec![1, 2]);
        go_tx.send(()).unwrap();
        go_tx.send(()).unwrap();
        r1.await.unwrap().result.unwrap();
        r2.await.unwrap().result.unwrap();
        assert!(Batcher::start(Vec::<Gate>::new(), b.config().clone()).is_err());
    }

    #[tokio::test]
    async fn concurrent_jobs_with_the_same_steps_are_batched() {
        let (b, batches) = start(4, 16, 200, 0);
        let rxs: Vec<_> = (0..4).map(|i| b.submit(job(i, 10), None).unwrap()).collect();
        for (i, rx) in rxs.into_iter().enumerate() {
            let reply = rx.await.unwrap();
            assert_eq!(reply.batch_size, 4);
            assert_eq!(reply.result.unwrap().instruction_tokens, i as u32);
        }
        assert_eq!(batches.recv().unwrap(), vec![0, 1, 2, 3]);
    }

    #[tokio::test]
    async fn different_step_counts_are_never_mixed() {
        let (b, batches) = start(8, 16, 50, 0);
        let r1 = b.submit(job(1, 10), None).unwrap();
        let r2 = b.submit(job(2, 20), None).unwrap();
        let r3 = b.submit(job(3, 10), None).unwrap();
        for r in [r1, r2, r3] {
            r.await.unwrap().result.unwrap();
        }
        assert_eq!(batches.recv().unwrap(), vec![1, 3]);
        assert_eq!(batches.recv().unwrap(), vec![2]);
    }

    #[tokio::test]
    async fn a_full_queue_fails_fast() {
        let (b, _batches) = start(1, 2, 0, 300);
        let first = b.submit(job(0, 1), None).unwrap();
        // Let the worker take the first job, then fill the queue.
        tokio::time::sleep(Duration::from_millis(50)).await;
        let _a = b.submit(job(1, 1), None).unwrap();
        let _c = b.submit(job(2, 1), None).unwrap();
        assert_eq!(b.submit(job(3, 1), None).unwrap_err(), PlanError::QueueFull { capacity: 2 });
        first.await.unwrap().result.unwrap();
    }

    #[tokio::test]
    async fn expired_and_abandoned_jobs_are_dropped_before_compute() {
        let (b, batches) = start(1, 8, 0, 100);
        let busy = b.submit(job(0, 1), None).unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let expired = b.submit(job(1, 1), Some(Instant::now() + Duration::from_millis(10))).unwrap();
        drop(b.submit(job(2, 1), None).unwrap()); // the client went away
        let kept = b.submit(job(3, 1), None).unwrap();
        busy.await.unwrap().result.unwrap();
        assert!(matches!(expired.await.unwrap().result, Err(PlanError::DeadlineExceeded { .. })));
        kept.await.unwrap().result.unwrap();
        assert_eq!(batches.recv().unwrap(), vec![0]);
        assert_eq!(batches.recv().unwrap(), vec![3], "jobs 1 and 2 never reached the model");
    }

    #[test]
    fn a_late_job_counts_as_late_even_when_its_client_already_left() {
        let (reply, rx) = oneshot::channel();
        let now = Instant::now();
        let p = Pending { job: job(1, 1), enqueued: now, deadline: Some(now), reply };
        drop(rx); // the service's timer fired at the deadline and dropped the receiver
        assert_eq!(p.drop_reason(now), Some(DropReason::Deadline));
        let (reply, rx) = oneshot::channel();
        let p = Pending { job: job(2, 1), enqueued: now, deadline: Some(now + Duration::from_secs(60)), reply };
        drop(rx);
        assert_eq!(p.drop_reason(now), Some(DropReason::ClientGone));
    }

    #[test]
    fn purging_keeps_the_live_jobs_in_arrival_order() {
        // The oldest live job sets the next batch's step count and wait, so a
        // purge must not reorder what it keeps.
        let now = Instant::now();
        let mut queue = VecDeque::new();
        let mut listening = Vec::new();
        for step in 0..6u32 {
            let (reply, rx) = oneshot::channel();
            let deadline = if step % 3 == 1 { Some(now) } else { None }; // 1 and 4 are late
            queue.push_back(Pending { job: job(step, 1 + step % 2), enqueued: now, deadline, reply });
            if step == 2 {
                drop(rx); // 2's client went away
            } else {
                listening.push((step, rx));
            }
        }
        purge_dead(&mut queue, now);
        assert_eq!(queue.iter().map(|p| p.job.step).collect::<Vec<_>>(), vec![0, 3, 5]);
        for (step, rx) in &mut listening {
            match (*step, rx.try_recv()) {
                (1 | 4, Ok(reply)) => assert!(matches!(reply.result, Err(PlanError::DeadlineExceeded { .. })), "job {step}"),
                (0 | 3 | 5, Err(oneshot::error::TryRecvError::Empty)) => {}
                (step, got) => panic!("job {step}: {got:?}"),
            }
        }
        purge_dead(&mut queue, now); // nothing dead: the queue is left as it is
        assert_eq!(queue.iter().map(|p| p.job.step).collect::<Vec<_>>(), vec![0, 3, 5]);
    }

    #[tokio::test]
    async fn abandoned_and_late_jobs_free_their_queue_slots() {
        let (b, batches) = start(1, 1, 0, 300);
        let busy = b.submit(job(0, 1), None).unwrap();
        tokio::time::sleep(Duration::from_millis(50)).await; // the worker took job 0
        drop(b.submit(job(1, 1), None).unwrap()); // its client went away
        // All while job 0 computes (300 ms): each submit finds the queue full
        // of a job that will never be computed, which makes room.
        let late = b.submit(job(2, 1), Some(Instant::now())).unwrap_or_else(|e| panic!("job 2: {e}"));
        let kept = b.submit(job(3, 1), None).unwrap_or_else(|e| panic!("job 3: {e}"));
        assert_eq!(b.submit(job(4, 1), None).unwrap_err(), PlanError::QueueFull { capacity: 1 }, "a live job holds the slot");
        assert!(matches!(late.await.unwrap().result, Err(PlanError::DeadlineExceeded { .. })));
        busy.await.unwrap().result.unwrap();
        kept.await.unwrap().result.unwrap();
        assert_eq!(batches.recv().unwrap(), vec![0]);
        assert_eq!(batches.recv().unwrap(), vec![3]);
    }

    #[tokio::test]
    async fn a_panicking_batch_fails_alone_and_the_thread_survives() {
        let (b, _batches) = start(1, 8, 0, 0);
        let bad = b.submit(job(666, 1), None).unwrap();
        assert!(matches!(bad.await.unwrap().result, Err(PlanError::Internal(_))));
        let good = b.submit(job(7, 1), None).unwrap();
        assert_eq!(good.await.unwrap().result.unwrap().instruction_tokens, 7);
    }

    #[tokio::test]
    async fn close_drains_then_refuses() {
        let (b, _batches) = start(2, 8, 0, 20);
        let pending = b.submit(job(1, 1), None).unwrap();
        b.close();
        assert!(matches!(b.submit(job(2, 1), None), Err(PlanError::Unavailable(_))));
        pending.await.unwrap().result.unwrap();
    }
}
