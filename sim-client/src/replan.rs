//! Demonstrations replanned with other expert settings, for training data.
//!
//! A split's episodes (start, goal, instruction) are the benchmark's; only
//! the A* demonstration is planned again with other [`ExpertParams`], e.g.
//! an `off_axis_cost` above 1 that turns onto the street before flying
//! instead of cutting corners (`sim-client datagen --off-axis-cost`). The
//! instruction, written from the benchmark expert's demonstration, is kept:
//! to the same goal the replanned flight mostly takes the same streets and
//! turns at the same junctions, only whole turns instead of cut corners (on
//! the first 1,200 train episodes with cost 2 the two flights are at most
//! 11.9 m apart in the median episode, but more than 30 m somewhere in
//! 6.8 % of them, where it may have taken another street than the words
//! say). `expert_length` becomes the new demonstration's metres. The test
//! splits are never replanned: their demonstrations are the L of SPL.

use rayon::prelude::*;

use crate::episodes::{Episode, Split};
use crate::expert::{ExpertParams, PlanError};
use crate::splits::Benchmark;

/// An episode the expert could not plan again (it is left out).
#[derive(Debug, Clone, PartialEq)]
pub struct Unplanned {
    pub id: String,
    /// The planner's error, or a map the benchmark does not have.
    pub reason: String,
}

/// Checks `datagen --off-axis-cost` before anything is generated: a finite
/// cost of at least 1 (the heuristic must stay a lower bound), and above 1
/// only for the train split (the test splits' demonstrations are the L of
/// SPL).
pub fn check_off_axis_cost(cost: f64, split: Split) -> Result<(), String> {
    if !(cost.is_finite() && cost >= 1.0) {
        return Err(format!(
            "invalid --off-axis-cost {cost}: must be a finite number of at least 1 (a planning cost per metre; 1 is the benchmark's expert)"
        ));
    }
    if cost != 1.0 && split != Split::Train {
        return Err(format!(
            "--off-axis-cost applies to the train split only: the {split} split's demonstrations are the benchmark's (the L of SPL)"
        ));
    }
    Ok(())
}

/// The episodes with their demonstrations replanned under `params`, in
/// order, and the ones that got none. Deterministic (the planner is), in
/// parallel across episodes.
pub fn replan_demonstrations(bench: &Benchmark, episodes: &[Episode], params: &ExpertParams) -> (Vec<Episode>, Vec<Unplanned>) {
    let results: Vec<Result<Episode, Unplanned>> = episodes
        .par_iter()
        .map(|e| {
            let unplanned = |reason: String| Unplanned { id: e.id.clone(), reason };
            let ctx = bench.context(&e.map).ok_or_else(|| unplanned(format!("no map named {:?}", e.map)))?;
            let demo = ctx.plan_demonstration(e.start, e.goal, params).map_err(|err: PlanError| unplanned(err.to_string()))?;
            Ok(Episode { expert_actions: demo.actions, expert_length: demo.length, ..e.clone() })
        })
        .collect();
    let (mut kept, mut dropped) = (Vec::new(), Vec::new());
    for r in results {
        match r {
            Ok(e) => kept.push(e),
            Err(u) => dropped.push(u),
        }
    }
    (kept, dropped)
}

#[cfg(test)]
mod tests {
    use super::*;
    use worldfly_proto::action::Primitive;

    /// Metres flown at a heading off the start's axes, and in all.
    fn off_axis_metres(bench: &Benchmark, e: &Episode) -> (f64, f64) {
        crate::expert::off_axis_metres(&bench.context(&e.map).unwrap().kinematics(), e.start, &e.expert_actions)
    }

    #[test]
    fn the_off_axis_cost_is_checked_by_name() {
        assert_eq!(check_off_axis_cost(1.0, Split::Easy), Ok(()));
        assert_eq!(check_off_axis_cost(2.0, Split::Train), Ok(()));
        for bad in [0.5, f64::NAN, f64::INFINITY] {
            let err = check_off_axis_cost(bad, Split::Train).unwrap_err();
            assert!(err.contains("--off-axis-cost") && err.contains("at least 1"), "{err}");
        }
        let err = check_off_axis_cost(2.0, Split::Hard).unwrap_err();
        assert!(err.contains("train split only") && err.contains("hard"), "{err}");
    }

    #[test]
    fn replanned_demonstrations_keep_the_episode_and_fly_along_the_streets() {
        let b = crate::splits::two_map_test_benchmark("r");
        let eps = b.generate(Split::Train, 0, 4).unwrap();
        // The benchmark's own settings give the benchmark's demonstrations back.
        let (same, none) = replan_demonstrations(&b, &eps, &b.expert);
        assert!(none.is_empty());
        assert_eq!(same, eps);
        let params = ExpertParams { off_axis_cost: 2.0, ..b.expert };
        let (aligned, unplanned) = replan_demonstrations(&b, &eps, &params);
        assert_eq!(aligned.len() + unplanned.len(), eps.len());
        assert!(aligned.len() >= eps.len() - 1, "{unplanned:?}");
        let (mut off_before, mut off_after, mut all_after) = (0.0, 0.0, 0.0);
        for a in &aligned {
            let e = eps.iter().find(|e| e.id == a.id).unwrap();
            assert_eq!((&a.start, &a.goal, &a.instruction), (&e.start, &e.goal, &e.instruction));
            assert_eq!(a.expert_actions.last(), Some(&Primitive::Stop));
            off_before += off_axis_metres(&b, e).0;
            let (off, all) = off_axis_metres(&b, a);
            off_after += off;
            all_after += all;
        }
        assert!(off_after < off_before / 2.0, "off-axis forward metres {off_before} -> {off_after}");
        assert!(off_after < 0.1 * all_after, "{off_after} of {all_after} m still off the axes");
    }
}
