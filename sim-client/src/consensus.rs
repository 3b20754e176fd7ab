//! Sampling consensus: several sampled chunks per step, the most frequent
//! first action executed.
//!
//! A flow-matching policy *samples* its chunk: with the paper's sampler the
//! first action is a draw from what the policy believes the expert would do
//! here, including the expert's per-step uncertainty (forward 3, 6 or 9 m;
//! when exactly to start a turn) and the policy's own errors, some of which
//! decode to no primitive at all (an off-table vector ends the episode).
//! With `--consensus N` the evaluator asks for `N` chunks at every step, each
//! with its own sampler seed, and executes the chunk whose first action is
//! the most frequent valid one among the `N`: an estimate of the mode of the
//! policy's action distribution instead of one draw from it. Not in the
//! paper (its executor is the temporal voting of [`crate::voting`], which
//! combines chunks across steps; the two compose: consensus picks the chunk of
//! each step, voting then combines the picked chunks).
//!
//! # The exact rule
//!
//! - Sample `j` (0-based) is planned with seed [`sample_seed`]`(s, j)`, where
//!   `s` is the step's usual seed; sample 0 uses `s` itself, so `N = 1` is the
//!   protocol without consensus, bit for bit.
//! - Each sample's first vector is decoded with the paper's floor-and-match
//!   rule; invalid ones cast no vote.
//! - The primitive with the most votes wins; among tied primitives the one
//!   drawn first (lowest `j`) wins. The executed chunk is the first sample whose
//!   first action is the winner (its later actions feed temporal voting).
//! - When no sample's first action is valid, sample 0 is executed, which ends
//!   the episode as `invalid_action` exactly as without consensus.
//!
//! The cost is `N` Plan calls per step (the server batches concurrent ones).

use worldfly_proto::action::{decode_action, NUM_PRIMITIVES};

use crate::episodes::stream_seed;

/// Largest `--consensus` accepted (each sample is a full Plan call).
pub const MAX_SAMPLES: usize = 64;

/// Stream tag of the per-sample seeds ("cons").
const TAG: u64 = 0x636f_6e73;

/// Why `--consensus` was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConsensusError {
    #[error("--consensus: the number of samples per step must be between 1 and {MAX_SAMPLES} (1 = no consensus), got {0}")]
    OutOfRange(usize),
}

/// Checks a `--consensus` value.
pub fn check_samples(samples: usize) -> Result<usize, ConsensusError> {
    if (1..=MAX_SAMPLES).contains(&samples) {
        Ok(samples)
    } else {
        Err(ConsensusError::OutOfRange(samples))
    }
}

/// The sampler seed of sample `j` of a step whose usual seed is `step_seed`.
pub fn sample_seed(step_seed: u64, j: usize) -> u64 {
    if j == 0 {
        step_seed
    } else {
        stream_seed(step_seed, TAG, j as u64)
    }
}

/// Index of the sample to execute, given each sample's chunk (first vector
/// first). See the [module docs](self) for the rule; an empty slice gives 0.
pub fn choose<V: AsRef<[f32]>>(first_vectors: &[V]) -> usize {
    let decoded: Vec<Option<usize>> = first_vectors
        .iter()
        .map(|v| {
            let d = decode_action(v.as_ref());
            d.valid.then_some(d.primitive as usize)
        })
        .collect();
    let mut votes = [0usize; NUM_PRIMITIVES];
    for p in decoded.iter().flatten() {
        votes[*p] += 1;
    }
    // Scanning in sample order and replacing only on strictly more votes keeps
    // the earliest-drawn primitive among tied ones.
    let mut best: Option<(usize, usize)> = None; // (votes, sample index)
    for (j, p) in decoded.iter().enumerate() {
        if let Some(p) = p {
            if best.is_none_or(|(v, _)| votes[*p] > v) {
                best = Some((votes[*p], j));
            }
        }
    }
    best.map_or(0, |(_, j)| j)
}

#[cfg(test)]
mod tests {
    use worldfly_proto::action::Primitive;

    use super::*;

    fn v(p: Primitive) -> Vec<f32> {
        p.centred_vector().to_vec()
    }

    const INVALID: [f32; 8] = [9.5; 8];

    #[test]
    fn the_most_frequent_valid_first_action_wins() {
        let samples = [v(Primitive::Stop), v(Primitive::TurnLeft30), INVALID.to_vec(), v(Primitive::TurnLeft30)];
        assert_eq!(choose(&samples), 1);
        // Invalid vectors never win, even when they are the majority.
        let samples = [INVALID.to_vec(), INVALID.to_vec(), v(Primitive::Forward9m)];
        assert_eq!(choose(&samples), 2);
    }

    #[test]
    fn ties_go_to_the_earliest_drawn_and_all_invalid_executes_sample_zero() {
        let samples = [v(Primitive::Forward3m), v(Primitive::Forward6m), v(Primitive::Forward6m), v(Primitive::Forward3m)];
        assert_eq!(choose(&samples), 0);
        let samples = [INVALID.to_vec(), v(Primitive::Forward6m), v(Primitive::Stop)];
        assert_eq!(choose(&samples), 1);
        assert_eq!(choose(&[INVALID.to_vec(), INVALID.to_vec()]), 0);
        assert_eq!(choose::<Vec<f32>>(&[]), 0);
    }

    #[test]
    fn sample_zero_keeps_the_step_seed_and_the_others_differ() {
        assert_eq!(sample_seed(42, 0), 42);
        let seeds: std::collections::HashSet<u64> = (0..16).map(|j| sample_seed(42, j)).collect();
        assert_eq!(seeds.len(), 16);
        assert_eq!(sample_seed(42, 3), sample_seed(42, 3));
    }

    #[test]
    fn sample_counts_out_of_range_are_refused_by_name() {
        assert_eq!(check_samples(1), Ok(1));
        assert_eq!(check_samples(MAX_SAMPLES), Ok(MAX_SAMPLES));
        let e = check_samples(0).unwrap_err().to_string();
        assert!(e.contains("--consensus") && e.contains("got 0"), "{e}");
        assert!(check_samples(MAX_SAMPLES + 1).is_err());
    }
}
