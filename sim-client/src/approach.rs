//! Slow approaches: training demonstrations that fly the last metres before
//! each turn and before the stop in 3 m steps (`sim-client datagen
//! --slow-approach M`; not the paper's, which uses the benchmark expert's
//! actions as they are).
//!
//! Why: the closed-loop failure analysis (trainer/README.md, "Street-aligned
//! demonstrations at 192k, and where flights leave the route") found that
//! flights leave the route mostly at a turn not taken or begun late, and
//! that the onset step ("this is the junction, turn now") is what a
//! three-frame policy gets wrong. The expert reaches about three in four
//! of its turns with a 9 m move, so a policy that misses the onset by one
//! step is 9 m past the junction centre, and one that is one step early 9
//! m short of it; and the expert's frames skip from 9 m before the centre
//! to the centre. Slowed, a step late or early costs 3 m, and the training
//! data has three frames of each approach where it had one. The same holds
//! before the Stop ("flying past the goal": a policy that overshoots by 9 m
//! can leave the 12 m success radius).
//!
//! The rule: for every turn (TurnLeft30 / TurnRight30) and the Stop, the
//! forward moves right before it (Forward3m / 6m / 9m, walking back from
//! the turn) are replaced, whole moves at a time, by as many Forward3m
//! moves as they fly, until at least `metres` are converted or the run of
//! forward moves ends (a lateral move, another turn, the start). The
//! flight's geometry does not change: each replaced move becomes 3 m moves
//! along the same line, so the slowed demonstration passes through every
//! pose of the original (plus the intermediate ones), flies the same
//! metres and ends at the same pose up to float rounding.
//! [`slowed_demonstration`] replays it to check that, and an episode whose
//! slowed replay would collide or miss the goal keeps its demonstration as
//! it was (counted, never silently).

use rayon::prelude::*;
use worldfly_proto::action::Primitive;

use crate::episodes::{Episode, MapContext, Split};
use crate::expert::dist3;
use crate::splits::Benchmark;
use crate::uav::StepOutcome;

/// Largest accepted `--slow-approach`, metres: longer than any street
/// block, so a larger value is a unit error.
pub const MAX_SLOW_APPROACH_M: f64 = 200.0;

/// Checks `datagen --slow-approach` before anything is generated: a finite
/// number of metres in `[0, MAX_SLOW_APPROACH_M]` (0 = off), and above 0
/// only for the train split (the test splits' demonstrations are the
/// benchmark's).
pub fn check_slow_approach(metres: f64, split: Split) -> Result<(), String> {
    if !(metres.is_finite() && (0.0..=MAX_SLOW_APPROACH_M).contains(&metres)) {
        return Err(format!(
            "invalid --slow-approach {metres}: must be a number of metres in [0, {MAX_SLOW_APPROACH_M}] (0 = the expert's own moves)"
        ));
    }
    if metres > 0.0 && split != Split::Train {
        return Err(format!(
            "--slow-approach applies to the train split only: the {split} split's demonstrations are the benchmark's"
        ));
    }
    Ok(())
}

/// Metres a forward primitive flies (`None` for every other primitive).
fn forward_metres(a: Primitive) -> Option<usize> {
    match a {
        Primitive::Forward3m => Some(3),
        Primitive::Forward6m => Some(6),
        Primitive::Forward9m => Some(9),
        _ => None,
    }
}

/// Whether an approach to `a` is slowed: a turn or the Stop.
fn is_decision(a: Primitive) -> bool {
    matches!(a, Primitive::TurnLeft30 | Primitive::TurnRight30 | Primitive::Stop)
}

/// `actions` with the forward moves before every turn and the Stop flown in
/// 3 m steps over at least `metres` (see the [module docs](self)); `metres
/// <= 0` returns them unchanged.
pub fn slow_approach(actions: &[Primitive], metres: f64) -> Vec<Primitive> {
    // How many 3 m moves replace each action; 0 keeps it as it is.
    let mut split_into = vec![0usize; actions.len()];
    if metres > 0.0 {
        for (i, &a) in actions.iter().enumerate() {
            if !is_decision(a) {
                continue;
            }
            let mut converted = 0.0;
            for j in (0..i).rev() {
                let Some(m) = forward_metres(actions[j]) else { break };
                if converted >= metres {
                    break;
                }
                split_into[j] = m / 3;
                converted += m as f64;
            }
        }
    }
    let mut out = Vec::with_capacity(actions.len());
    for (&a, &n) in actions.iter().zip(&split_into) {
        if n == 0 {
            out.push(a);
        } else {
            out.extend(std::iter::repeat_n(Primitive::Forward3m, n));
        }
    }
    out
}

/// The positions a demonstration visits from `e.start` (the start first),
/// or why it cannot be flown: a collision, or a move after the Stop.
fn replay_positions(ctx: &MapContext, e: &Episode, actions: &[Primitive]) -> Result<Vec<[f64; 3]>, String> {
    let kin = ctx.kinematics();
    let (mut pose, mut positions) = (e.start, vec![e.start.position]);
    for (k, &a) in actions.iter().enumerate() {
        match kin.step(pose, a) {
            StepOutcome::Moved(p) => {
                pose = p;
                positions.push(p.position);
            }
            StepOutcome::Stopped if k + 1 == actions.len() => {}
            StepOutcome::Stopped => return Err(format!("step {k}: Stop before the end")),
            StepOutcome::Collided => return Err(format!("step {k}: {a} collides")),
        }
    }
    Ok(positions)
}

/// Largest gap, metres, between where the slowed and the original flight
/// end that still counts as the same pose (float rounding of 3 + 3 + 3
/// against 9 is about 1e-14 m).
const SAME_END_M: f64 = 1e-6;

/// `e` with its demonstration slowed over `metres` (see the
/// [module docs](self)), checked by replaying both flights on `ctx`: the
/// slowed one must fly without collision and end where the original does.
/// `Err` says why not (the caller keeps the original).
pub fn slowed_demonstration(ctx: &MapContext, e: &Episode, metres: f64) -> Result<Episode, String> {
    let actions = slow_approach(&e.expert_actions, metres);
    check_same_flight(ctx, e, &actions)?;
    Ok(Episode { expert_actions: actions, ..e.clone() })
}

/// Checks that `slowed` replaces `e`'s demonstration faithfully: both fly
/// from `e.start` without collision and end at the same pose.
fn check_same_flight(ctx: &MapContext, e: &Episode, slowed: &[Primitive]) -> Result<(), String> {
    let original = replay_positions(ctx, e, &e.expert_actions).map_err(|why| format!("the original demonstration: {why}"))?;
    let slowed = replay_positions(ctx, e, slowed).map_err(|why| format!("the slowed demonstration: {why}"))?;
    let (a, b) = (original[original.len() - 1], slowed[slowed.len() - 1]);
    if dist3(a, b) > SAME_END_M {
        return Err(format!("the slowed demonstration ends {:.3e} m from the original's end", dist3(a, b)));
    }
    Ok(())
}

/// What [`slow_approaches`] did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SlowingSummary {
    /// Episodes whose demonstration changed.
    pub slowed: usize,
    /// Actions added over all episodes (each is one more training frame).
    pub added_actions: usize,
    /// Episodes kept as they were because the slowed replay failed: id and why.
    pub kept: Vec<(String, String)>,
}

/// Every episode's demonstration slowed over `metres` where the replay
/// check passes, in order, and what changed. Deterministic, in parallel.
pub fn slow_approaches(bench: &Benchmark, episodes: Vec<Episode>, metres: f64) -> (Vec<Episode>, SlowingSummary) {
    let results: Vec<(Episode, Result<usize, String>)> = episodes
        .into_par_iter()
        .map(|e| {
            let slowed = match bench.context(&e.map) {
                Some(ctx) => slowed_demonstration(ctx, &e, metres),
                None => Err(format!("no map named {:?}", e.map)),
            };
            match slowed {
                Ok(s) => {
                    let added = s.expert_actions.len() - e.expert_actions.len();
                    (s, Ok(added))
                }
                Err(why) => (e, Err(why)),
            }
        })
        .collect();
    let mut summary = SlowingSummary::default();
    let mut out = Vec::with_capacity(results.len());
    for (e, r) in results {
        match r {
            Ok(0) => {}
            Ok(added) => {
                summary.slowed += 1;
                summary.added_actions += added;
            }
            Err(why) => summary.kept.push((e.id.clone(), why)),
        }
        out.push(e);
    }
    (out, summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use Primitive::{Forward3m as F3, Forward6m as F6, Forward9m as F9, Left3m as L3, Stop, TurnLeft30 as TL, TurnRight30 as TR};

    #[test]
    fn the_moves_before_each_turn_and_the_stop_become_3_m_steps() {
        let actions = [TR, TR, TR, F9, F9, F9, F6, TL, TL, TL, F9, F9, Stop];
        assert_eq!(
            slow_approach(&actions, 9.0),
            // The start turn has no approach; before the left turn the 6 m
            // move is not enough, so the 9 m one before it is split too
            // (15 m); before the Stop one 9 m move is.
            vec![TR, TR, TR, F9, F9, F3, F3, F3, F3, F3, TL, TL, TL, F9, F3, F3, F3, Stop]
        );
        // Converting stops where the run of forward moves does: a lateral move.
        assert_eq!(slow_approach(&[F9, L3, F6, TL], 9.0), vec![F9, L3, F3, F3, TL]);
        // Off, and nothing to slow.
        assert_eq!(slow_approach(&actions, 0.0), actions.to_vec());
        assert_eq!(slow_approach(&[TL, TL, Stop], 9.0), vec![TL, TL, Stop]);
        // A longer approach takes whole moves until it is covered.
        assert_eq!(slow_approach(&[F9, F9, F9, Stop], 12.0), vec![F9, F3, F3, F3, F3, F3, F3, Stop]);
    }

    #[test]
    fn the_slow_approach_is_checked_by_name() {
        assert_eq!(check_slow_approach(0.0, Split::Easy), Ok(()));
        assert_eq!(check_slow_approach(9.0, Split::Train), Ok(()));
        for bad in [-1.0, f64::NAN, f64::INFINITY, 1000.0] {
            let err = check_slow_approach(bad, Split::Train).unwrap_err();
            assert!(err.contains("--slow-approach") && err.contains("metres"), "{err}");
        }
        let err = check_slow_approach(9.0, Split::Hard).unwrap_err();
        assert!(err.contains("train split only") && err.contains("hard"), "{err}");
    }

    #[test]
    fn slowed_demonstrations_fly_the_same_route_in_finer_steps() {
        let b = crate::splits::two_map_test_benchmark("slow");
        let eps = b.generate(Split::Train, 0, 4).unwrap();
        let (slowed, summary) = slow_approaches(&b, eps.clone(), 9.0);
        assert!(summary.kept.is_empty(), "{:?}", summary.kept);
        assert_eq!(slowed.len(), eps.len());
        assert!(summary.slowed > 0, "no demonstration changed");
        let mut added = 0;
        for (s, e) in slowed.iter().zip(&eps) {
            let ctx = b.context(&e.map).unwrap();
            assert_eq!((&s.id, &s.start, &s.goal, &s.instruction, s.expert_length), (&e.id, &e.start, &e.goal, &e.instruction, e.expert_length));
            let before = replay_positions(ctx, e, &e.expert_actions).unwrap();
            let after = replay_positions(ctx, s, &s.expert_actions).unwrap();
            // Every pose of the original is visited, in order, and the metres are the same.
            let mut k = 0;
            for p in &before {
                while k < after.len() && dist3(after[k], *p) > 1e-6 {
                    k += 1;
                }
                assert!(k < after.len(), "{}: the slowed flight misses the original's pose {p:?}", e.id);
            }
            let metres = |ps: &[[f64; 3]]| ps.windows(2).map(|w| dist3(w[0], w[1])).sum::<f64>();
            assert!((metres(&before) - metres(&after)).abs() < 1e-6);
            // The move right before every turn and the Stop is a 3 m one (or no forward move at all).
            for w in s.expert_actions.windows(2) {
                if is_decision(w[1]) && forward_metres(w[0]).is_some() {
                    assert_eq!(w[0], F3, "{}: {:?}", e.id, s.expert_actions);
                }
            }
            added += s.expert_actions.len() - e.expert_actions.len();
        }
        assert_eq!(added, summary.added_actions);
    }

    #[test]
    fn a_demonstration_that_fails_its_replay_is_kept_and_reported() {
        let b = crate::splits::two_map_test_benchmark("slow-refuse");
        let mut e = b.generate(Split::Train, 0, 1).unwrap().remove(0);
        let ctx = b.context(&e.map).unwrap();
        // A demonstration that cannot be flown as given (a Stop before its
        // end) is refused by name, and kept as it was and reported by id.
        e.expert_actions.insert(0, Stop);
        let err = slowed_demonstration(ctx, &e, 9.0).unwrap_err();
        assert!(err.contains("the original demonstration") && err.contains("Stop before the end"), "{err}");
        let (kept, summary) = slow_approaches(&b, vec![e.clone()], 9.0);
        // A slowed flight that ends elsewhere (one 3 m move dropped) or
        // cannot be flown (a Stop first) is refused, naming the slowed one.
        let good = b.generate(Split::Train, 0, 1).unwrap().remove(0);
        let mut short = slow_approach(&good.expert_actions, 9.0);
        let k = short.iter().position(|&a| a == F3).expect("a slowed move");
        short.remove(k);
        let err = check_same_flight(ctx, &good, &short).unwrap_err();
        assert!(err.contains("the slowed demonstration ends") && err.contains("from the original's end"), "{err}");
        let stops_early = [vec![Stop], slow_approach(&good.expert_actions, 9.0)].concat();
        let err = check_same_flight(ctx, &good, &stops_early).unwrap_err();
        assert!(err.contains("the slowed demonstration: step 0: Stop before the end"), "{err}");
        assert_eq!(check_same_flight(ctx, &good, &slow_approach(&good.expert_actions, 9.0)), Ok(()));
        assert_eq!(kept, vec![e.clone()]);
        assert_eq!(summary.kept.len(), 1);
        assert_eq!(summary.kept[0].0, e.id);
    }
}
