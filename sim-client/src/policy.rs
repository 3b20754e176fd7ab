//! Policies: what decides the next action chunk, given the instruction and frames.
//!
//! The evaluation protocol (paper, Experiments) is the same for every policy: the
//! policy sees the instruction and the last 3 first-person frames (the first one
//! repeated at the start), returns a chunk of K actions, and the evaluator executes
//! only the first. [`Policy`] is that contract. The built-in reference policies are
//! [`ExpertPolicy`] (replays the A* demonstration) and [`RandomPolicy`] (uniform
//! over the 10 primitives, as the paper's Random row). The server policy of
//! issue 7 implements the same trait (or drives [`crate::eval::EpisodeRunner`]
//! step by step from an async task, which needs no trait at all).

use std::sync::Arc;

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use worldfly_proto::action::{Primitive, ACTION_DIM};

use crate::episodes::{stream_seed, Episode};
use crate::pose::Pose;

/// Frames of history the policy sees (L_h in the paper).
pub const HISTORY_FRAMES: usize = 3;
/// Actions per predicted chunk (K in the paper).
pub const CHUNK_LEN: usize = 4;

/// What the policy sees at one step.
pub struct Observation<'a> {
    /// The episode (policies other than the expert should read only `instruction` and `id`).
    pub episode: &'a Episode,
    pub instruction: &'a str,
    /// The last [`HISTORY_FRAMES`] frames, oldest first; empty when the policy said
    /// it needs none ([`Policy::needs_frames`]).
    pub frames: &'a [Arc<RgbImage>],
    /// Steps executed so far (0 at the start).
    pub step: usize,
    /// The true pose (for diagnostics and privileged baselines).
    pub pose: Pose,
}

/// A predicted chunk, either as decoded primitives or as raw 8-dim vectors (which
/// the evaluator decodes with the paper's floor-and-match rule).
#[derive(Debug, Clone, PartialEq)]
pub enum ActionChunk {
    Primitives(Vec<Primitive>),
    Vectors(Vec<[f32; ACTION_DIM]>),
}

impl ActionChunk {
    pub fn is_empty(&self) -> bool {
        match self {
            ActionChunk::Primitives(v) => v.is_empty(),
            ActionChunk::Vectors(v) => v.is_empty(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy {policy}: {message}")]
    Failed { policy: String, message: String },
}

/// Decides action chunks. `Send` so a policy can live on a worker thread or a
/// tokio blocking task.
pub trait Policy: Send {
    /// Name recorded in `summary.json`.
    fn name(&self) -> &str;
    /// Whether the evaluator must render frames for this policy (rendering is the
    /// expensive part of a step; the reference policies need none).
    fn needs_frames(&self) -> bool {
        true
    }
    /// Called once before the first step of each episode.
    fn reset(&mut self, episode: &Episode) -> Result<(), PolicyError>;
    /// The next chunk.
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionChunk, PolicyError>;
}

/// Replays the episode's A* demonstration: the chunk at step t is actions t..t+K.
#[derive(Debug, Default)]
pub struct ExpertPolicy {
    actions: Vec<Primitive>,
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &str {
        "expert"
    }
    fn needs_frames(&self) -> bool {
        false
    }
    fn reset(&mut self, episode: &Episode) -> Result<(), PolicyError> {
        self.actions = episode.expert_actions.clone();
        Ok(())
    }
    fn act(&mut self, obs: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
        let t = obs.step.min(self.actions.len());
        let mut chunk: Vec<Primitive> = self.actions[t..(t + CHUNK_LEN).min(self.actions.len())].to_vec();
        // Past the end of the demonstration: Stop (never reached in replay).
        chunk.resize(CHUNK_LEN, Primitive::Stop);
        Ok(ActionChunk::Primitives(chunk))
    }
}

/// Uniform over the 10 primitives at every step, seeded per episode so a run is
/// reproducible and resumable.
#[derive(Debug)]
pub struct RandomPolicy {
    seed: u64,
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        RandomPolicy { seed, rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

/// A stable 64-bit hash of an episode id, for per-episode seeds.
pub fn id_hash(id: &str) -> u64 {
    // FNV-1a: stable across platforms and Rust versions (unlike DefaultHasher).
    id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

impl Policy for RandomPolicy {
    fn name(&self) -> &str {
        "random"
    }
    fn needs_frames(&self) -> bool {
        false
    }
    fn reset(&mut self, episode: &Episode) -> Result<(), PolicyError> {
        self.rng = ChaCha8Rng::seed_from_u64(stream_seed(self.seed, 0x72616e64, id_hash(&episode.id)));
        Ok(())
    }
    fn act(&mut self, _obs: &Observation<'_>) -> Result<ActionChunk, PolicyError> {
        let chunk = (0..CHUNK_LEN).map(|_| Primitive::ALL[self.rng.random_range(0..Primitive::ALL.len())]).collect();
        Ok(ActionChunk::Primitives(chunk))
    }
}
