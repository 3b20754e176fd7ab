//! Temporal action voting: the paper's executor for predicted action chunks
//! (inference hyper-parameters: action cache `m = 4`, decay `alpha = 0.2`).
//!
//! Without voting the evaluator executes the first action of the chunk
//! predicted at the current step. With voting, [`ActionVoter`] keeps the chunks
//! predicted at the last `m` steps (the current one included), aligns each to
//! the current step and executes the action with the highest total weight.
//!
//! # The exact rule
//!
//! At step `t` the cache holds the chunks `c_t, c_{t-1}, ..., c_{t-m+1}` (fewer
//! at the start of an episode). The chunk predicted `k` steps ago (`k = 0` is
//! the current one) was predicted for steps `t-k, t-k+1, ...`, so its element
//! `k` is its prediction for step `t`; it casts that one vote with weight
//! `exp(-alpha * k)`. A chunk shorter than `k + 1` elements casts no vote.
//!
//! - **Invalid entries** (`None`: a vector that decodes to no primitive) cast
//!   no vote; the other chunks still decide. When no valid vote exists at all
//!   [`ActionVoter::vote`] returns `None`, and the caller ends the episode as
//!   `invalid_action`, exactly like an invalid first action without voting.
//! - **Ties**: weights are compared with a relative tolerance of `1e-9` (sums of
//!   exponentials that are mathematically equal can differ in the last bit);
//!   among tied actions the one voted by the **newest** chunk (smallest `k`)
//!   wins, because the newest chunk was predicted from the most recent frames.
//! - `m = 1` is the protocol without voting: execute the first action.
//! - The cache does not look at what was actually executed: every chunk keeps
//!   voting for its own predictions, as in the paper's formulation.
//!
//! Call [`ActionVoter::reset`] at the start of every episode.
//!
//! # What the decay changes at `m = 4`
//!
//! With four votes the weights only matter where they overturn a count. A
//! single newest vote (weight 1) loses to two older ones unless `alpha` is
//! at least 0.2812, the root of `e^(-2 alpha) + e^(-3 alpha) = 1` (the two
//! oldest); every two-against-two tie goes to the pair holding the newest
//! vote whatever `alpha` is. So every `alpha` below 0.2812, the paper's 0.2
//! included, decides exactly as a plain majority of the valid votes with
//! ties to the newest; and at `alpha = 1` the newest valid vote always wins
//! (the three older ones weigh at most 0.553), which is no voting at all
//! except where the newest chunk is invalid for this step. Checked over
//! every combination of votes by
//! `tests::below_0_2812_the_decay_is_a_majority_vote_and_at_1_the_newest_wins`.

use std::collections::VecDeque;

use worldfly_proto::action::{decode_action, Primitive, NUM_PRIMITIVES};

use crate::policy::ActionChunk;

/// The paper's action-cache size `m`.
pub const PAPER_CACHE_SIZE: usize = 4;
/// The paper's decay rate `alpha` of the voting weights.
pub const PAPER_DECAY: f64 = 0.2;

/// Relative tolerance under which two total weights count as a tie.
const TIE_TOLERANCE: f64 = 1e-9;

/// Why voting parameters were refused by [`ActionVoter::try_new`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VotingError {
    #[error("action voting: cache_size must be at least 1 (1 = no voting), got 0")]
    ZeroCache,
    #[error("action voting: decay must be finite and >= 0, got {0}")]
    BadDecay(f64),
}

/// The temporal-voting executor. See the [module docs](self) for the rule.
#[derive(Debug, Clone)]
pub struct ActionVoter {
    cache_size: usize,
    decay: f64,
    /// Newest chunk first; at most `cache_size` chunks.
    cache: VecDeque<Vec<Option<Primitive>>>,
}

impl Default for ActionVoter {
    /// The paper's settings, `m = 4`, `alpha = 0.2`.
    fn default() -> Self {
        ActionVoter::new(PAPER_CACHE_SIZE, PAPER_DECAY)
    }
}

impl ActionVoter {
    /// A voter keeping the chunks of the last `cache_size` steps, a chunk from
    /// `k` steps ago weighing `exp(-decay * k)`.
    ///
    /// Never panics: `cache_size = 0` is taken as 1 (no voting) and a decay that
    /// is negative or not finite as 0 (equal weights). Use [`ActionVoter::try_new`]
    /// to refuse such values instead (e.g. when they come from the command line).
    pub fn new(cache_size: usize, decay: f64) -> Self {
        let decay = if decay.is_finite() && decay >= 0.0 { decay } else { 0.0 };
        ActionVoter { cache_size: cache_size.max(1), decay, cache: VecDeque::with_capacity(cache_size.max(1)) }
    }

    /// Like [`ActionVoter::new`], but refuses `cache_size = 0` and a negative or
    /// non-finite decay.
    pub fn try_new(cache_size: usize, decay: f64) -> Result<Self, VotingError> {
        if cache_size == 0 {
            return Err(VotingError::ZeroCache);
        }
        if !(decay.is_finite() && decay >= 0.0) {
            return Err(VotingError::BadDecay(decay));
        }
        Ok(ActionVoter::new(cache_size, decay))
    }

    pub fn cache_size(&self) -> usize {
        self.cache_size
    }
    pub fn decay(&self) -> f64 {
        self.decay
    }

    /// Forget every cached chunk (call at the start of each episode).
    pub fn reset(&mut self) {
        self.cache.clear();
    }

    /// Push the chunk predicted at the current step (`None` entries are invalid
    /// vectors) and return the action to execute now, or `None` when no cached
    /// chunk casts a valid vote for this step.
    pub fn vote(&mut self, chunk: &[Option<Primitive>]) -> Option<Primitive> {
        if self.cache.len() == self.cache_size {
            self.cache.pop_back();
        }
        self.cache.push_front(chunk.to_vec());
        let tally = self.tally();
        let best = tally.iter().filter_map(|t| t.map(|(w, _)| w)).fold(f64::NEG_INFINITY, f64::max);
        if best == f64::NEG_INFINITY {
            return None;
        }
        let tol = TIE_TOLERANCE * best.abs();
        Primitive::ALL
            .iter()
            .zip(tally)
            .filter_map(|(&p, t)| t.and_then(|(w, newest)| (w >= best - tol).then_some((newest, p))))
            .min_by_key(|&(newest, _)| newest)
            .map(|(_, p)| p)
    }

    /// Decode raw 8-dim vectors with the paper's floor-and-match rule
    /// ([`decode_action`]) and [`vote`](Self::vote) on them.
    pub fn vote_vectors<V: AsRef<[f32]>>(&mut self, chunk: &[V]) -> Option<Primitive> {
        let decoded: Vec<Option<Primitive>> = chunk
            .iter()
            .map(|v| {
                let d = decode_action(v.as_ref());
                d.valid.then_some(d.primitive)
            })
            .collect();
        self.vote(&decoded)
    }

    /// [`vote`](Self::vote) on a policy's [`ActionChunk`] of either kind.
    pub fn vote_chunk(&mut self, chunk: &ActionChunk) -> Option<Primitive> {
        match chunk {
            ActionChunk::Primitives(v) => {
                let wrapped: Vec<Option<Primitive>> = v.iter().copied().map(Some).collect();
                self.vote(&wrapped)
            }
            ActionChunk::Vectors(v) => self.vote_vectors(v),
        }
    }

    /// Per primitive (table order): `Some((total weight, smallest k voting for
    /// it))`, `None` when nobody voted for it.
    fn tally(&self) -> [Option<(f64, usize)>; NUM_PRIMITIVES] {
        let mut tally = [None; NUM_PRIMITIVES];
        for (k, chunk) in self.cache.iter().enumerate() {
            let Some(Some(p)) = chunk.get(k) else { continue };
            let w = (-self.decay * k as f64).exp();
            let slot: &mut Option<(f64, usize)> = &mut tally[p.index()];
            *slot = Some(match *slot {
                // k grows along the loop, so the first vote seen is the newest.
                Some((total, newest)) => (total + w, newest),
                None => (w, k),
            });
        }
        tally
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use Primitive::*;

    fn some(v: &[Primitive]) -> Vec<Option<Primitive>> {
        v.iter().copied().map(Some).collect()
    }

    /// The action a voter with `decay` executes at the fourth step when the
    /// chunk from `k` steps ago votes `votes[k]` for it.
    fn fourth_step_vote(decay: f64, votes: [Option<Primitive>; 4]) -> Option<Primitive> {
        let mut v = ActionVoter::new(4, decay);
        let mut last = None;
        for step in 0..4 {
            let k = 3 - step;
            let mut chunk = vec![Some(Stop); 4];
            chunk[k] = votes[k];
            last = v.vote(&chunk);
        }
        last
    }

    #[test]
    fn below_0_2812_the_decay_is_a_majority_vote_and_at_1_the_newest_wins() {
        let options = [None, Some(Forward9m), Some(TurnLeft30), Some(TurnRight30)];
        let majority = |votes: [Option<Primitive>; 4]| -> Option<Primitive> {
            let count = |p: Primitive| votes.iter().filter(|v| **v == Some(p)).count();
            let best = votes.iter().flatten().map(|&p| count(p)).max()?;
            votes.iter().flatten().copied().find(|&p| count(p) == best)
        };
        let (mut all, mut overturned_above) = (0, 0);
        for i in 0..4usize.pow(4) {
            let votes = [0, 1, 2, 3].map(|k| options[(i / 4usize.pow(k)) % 4]);
            all += 1;
            for decay in [0.0, 0.2, 0.28] {
                assert_eq!(fourth_step_vote(decay, votes), majority(votes), "alpha {decay}, votes {votes:?}");
            }
            if fourth_step_vote(0.29, votes) != majority(votes) {
                overturned_above += 1;
            }
            assert_eq!(fourth_step_vote(1.0, votes), votes.iter().flatten().next().copied(), "alpha 1, votes {votes:?}");
        }
        assert_eq!(all, 256);
        assert!(overturned_above > 0, "at alpha 0.29 one newest vote beats the two oldest");
    }

    #[test]
    fn a_cache_of_one_executes_the_first_action() {
        let mut v = ActionVoter::new(1, 0.2);
        assert_eq!(v.vote(&some(&[Forward3m, TurnLeft30, TurnLeft30, TurnLeft30])), Some(Forward3m));
        assert_eq!(v.vote(&some(&[Up3m, Forward3m, Forward3m, Forward3m])), Some(Up3m));
        assert_eq!(v.vote(&[None, Some(Forward3m)]), None, "an invalid first action is not rescued");
    }

    #[test]
    fn aligned_votes_are_weighted_by_age() {
        // m = 4, alpha = 0.2. Chunks predicted at steps 0..3; at step 3:
        // c3[0] = Forward3m  weight 1
        // c2[1] = TurnLeft30 weight e^-0.2 = 0.8187
        // c1[2] = TurnLeft30 weight e^-0.4 = 0.6703  -> TurnLeft30 total 1.4891
        // c0[3] = Forward3m  weight e^-0.6 = 0.5488  -> Forward3m total 1.5488
        let mut v = ActionVoter::new(4, 0.2);
        assert_eq!(v.vote(&some(&[Stop, Stop, Stop, Forward3m])), Some(Stop));
        assert_eq!(v.vote(&some(&[Up3m, Stop, TurnLeft30, Up3m])), Some(Up3m), "1 vs e^-0.2");
        // Two older votes beat one new one: Stop e^-0.2 + e^-0.4 = 1.4891 > Up3m 1.
        assert_eq!(v.vote(&some(&[Up3m, TurnLeft30, Up3m, Up3m])), Some(Stop));
        assert_eq!(v.vote(&some(&[Forward3m, Down3m, Down3m, Down3m])), Some(Forward3m));
        // Same as above but the oldest chunk disagrees: TurnLeft30 1.4891 beats Forward3m 1.
        let mut v = ActionVoter::new(4, 0.2);
        v.vote(&some(&[Stop, Stop, Stop, Right3m]));
        v.vote(&some(&[Up3m, Stop, TurnLeft30, Up3m]));
        v.vote(&some(&[Up3m, TurnLeft30, Up3m, Up3m]));
        assert_eq!(v.vote(&some(&[Forward3m, Down3m, Down3m, Down3m])), Some(TurnLeft30));
        // With a steep decay the newest chunk always wins: e^-2 + e^-4 + e^-6 < 1.
        let mut v = ActionVoter::new(4, 2.0);
        v.vote(&some(&[Stop, Stop, Stop, TurnLeft30]));
        v.vote(&some(&[Up3m, Stop, TurnLeft30, Up3m]));
        v.vote(&some(&[Up3m, TurnLeft30, Up3m, Up3m]));
        assert_eq!(v.vote(&some(&[Forward3m, Down3m, Down3m, Down3m])), Some(Forward3m));
    }

    #[test]
    fn chunks_older_than_the_cache_and_short_chunks_cast_no_vote() {
        let mut v = ActionVoter::new(2, 0.0);
        // c0 says Left3m for steps 1, 2 and 3; with m = 2 it votes only at step 1.
        v.vote(&some(&[Stop, Left3m, Left3m, Left3m]));
        // Step 1: c1[0] = Up3m (k 0), c0[1] = Left3m (k 1), equal weights -> newest wins.
        assert_eq!(v.vote(&some(&[Up3m, Right3m])), Some(Up3m));
        // Step 2: c2[0] = Down3m (k 0) against c1[1] = Right3m (k 1): a tie, newest wins.
        assert_eq!(v.vote(&some(&[Down3m])), Some(Down3m));
        // Step 3: c3[0] = Forward6m; c2 is one element long and has nothing for step 3;
        // c0's Left3m for step 3 is out of the cache.
        assert_eq!(v.vote(&some(&[Forward6m])), Some(Forward6m));
    }

    #[test]
    fn ties_go_to_the_newest_chunk() {
        // alpha = 0: every vote weighs 1.
        let mut v = ActionVoter::new(3, 0.0);
        v.vote(&some(&[Stop, Stop, Right3m]));
        v.vote(&some(&[Stop, Left3m, Stop]));
        // Step 2: Forward3m (k 0) 1, Left3m (k 1) 1, Right3m (k 2) 1 -> Forward3m.
        assert_eq!(v.vote(&some(&[Forward3m])), Some(Forward3m));
        // A two-against-one majority beats the newest chunk.
        let mut v = ActionVoter::new(3, 0.0);
        v.vote(&some(&[Stop, Stop, Left3m]));
        v.vote(&some(&[Stop, Left3m, Stop]));
        assert_eq!(v.vote(&some(&[Forward3m])), Some(Left3m));
        // A tie between two older actions (the current chunk is invalid) goes to
        // the newer of them: Left3m from k 1 against Right3m from k 2.
        let mut v = ActionVoter::new(3, 0.0);
        v.vote(&some(&[Stop, Stop, Right3m]));
        v.vote(&some(&[Stop, Left3m, Stop]));
        assert_eq!(v.vote(&[None]), Some(Left3m));
    }

    #[test]
    fn invalid_entries_cast_no_vote_and_all_invalid_is_none() {
        let mut v = ActionVoter::new(4, 0.2);
        assert_eq!(v.vote(&[None, Some(Forward3m)]), None, "nothing else to fall back on at step 0");
        // Step 1: c1[0] invalid, c0[1] = Forward3m -> executed.
        assert_eq!(v.vote(&[None, None]), Some(Forward3m));
        // Step 2: c2[0] invalid, c1[1] invalid, c0 has no element 2 -> None.
        assert_eq!(v.vote(&[None, None, None]), None);
        assert_eq!(v.vote(&[]), None, "an empty chunk casts no vote either");
        let mut v = ActionVoter::new(4, 0.2);
        assert_eq!(v.vote_vectors(&[vec![0.0f32; 8], vec![f32::NAN; 8]]), None);
    }

    #[test]
    fn reset_forgets_the_cache() {
        let mut v = ActionVoter::new(4, 0.0);
        v.vote(&some(&[Stop, Left3m, Left3m, Left3m]));
        v.vote(&some(&[Stop, Left3m, Left3m, Left3m]));
        v.reset();
        assert_eq!(v.vote(&some(&[Forward3m, Up3m])), Some(Forward3m));
        assert_eq!(v.vote(&[None]), Some(Up3m), "only the chunk pushed after the reset votes");
    }

    #[test]
    fn vectors_and_chunks_decode_like_the_evaluator() {
        let mut v = ActionVoter::new(4, 0.2);
        let fwd = Forward3m.centred_vector();
        let left = TurnLeft30.vector();
        assert_eq!(v.vote_vectors(&[fwd.to_vec(), left.to_vec()]), Some(Forward3m));
        assert_eq!(v.vote_chunk(&ActionChunk::Vectors(vec![[0.0; 8]])), Some(TurnLeft30));
        assert_eq!(v.vote_chunk(&ActionChunk::Primitives(vec![Up3m])), Some(Up3m));
    }

    #[test]
    fn bad_parameters_are_refused_or_sanitised() {
        assert_eq!(ActionVoter::try_new(0, 0.2).unwrap_err(), VotingError::ZeroCache);
        assert!(matches!(ActionVoter::try_new(4, f64::NAN), Err(VotingError::BadDecay(_))));
        assert!(matches!(ActionVoter::try_new(4, -1.0), Err(VotingError::BadDecay(_))));
        let v = ActionVoter::new(0, f64::INFINITY);
        assert_eq!((v.cache_size(), v.decay()), (1, 0.0));
        let d = ActionVoter::default();
        assert_eq!((d.cache_size(), d.decay()), (PAPER_CACHE_SIZE, PAPER_DECAY));
    }
}
