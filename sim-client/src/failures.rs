//! Where a run's episodes fail: the heading a policy takes at the start, and
//! where it leaves the expert's route.
//!
//! SR, NE and the ended-by counts say how often a policy fails, not where.
//! Two questions locate most failures on this benchmark:
//!
//! - **The start heading.** Every episode starts at an intersection looking
//!   down one branch; the instruction names the branch to take ("make a
//!   right turn ... onto Alder Street"), but not by how many 30-degree turns
//!   (streets meet at any angle, so a right turn is mostly 60 or 90 degrees),
//!   which only the view shows. [`start_heading_error`] compares the
//!   policy's heading when it first flies forward with the expert's, in
//!   30-degree turns.
//! - **Where the route is left.** [`departure`] finds the first visited
//!   position more than [`ROUTE_CORRIDOR_M`] (two side steps) from the
//!   expert's path in the ground plane and names what the expert did there:
//!   the start turn or a later turn (one within [`TURN_RADIUS_M`]), the end
//!   of the route, or a straight.
//!
//! Both are drawn from a run's records and its regenerated split, so they
//! apply to every run folder, old ones included (`sim-client report --run
//! DIR` adds the [`FailureBreakdown`] to `DIR/report/report.md` and writes
//! it as `DIR/report/failures.json`).

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;

use serde::Serialize;
use worldfly_proto::action::Primitive;

use crate::episodes::Episode;
use crate::metrics::{EndedBy, EpisodeRecord};

/// Half-width of the corridor around the expert's path (ground plane) that
/// counts as "on the route": two 3 m side steps.
pub const ROUTE_CORRIDOR_M: f64 = 6.0;
/// A departure this close (ground plane) to where the expert turned is "at
/// that turn": a heading 30 degrees off leaves the corridor within 12 m of
/// the turn, a missed 90-degree turn within 6 m past it.
pub const TURN_RADIUS_M: f64 = 15.0;
/// Expert poses from the end of its route within which a departure counts as
/// "past the route's end" (the last leg's final moves and the Stop).
const ROUTE_END_POSES: usize = 2;
/// A step that moves at least this far along the heading it started with,
/// without turning, is a forward move (the shortest one is 3 m; side and
/// vertical steps move 0 m along the heading).
const FORWARD_MIN_M: f64 = 2.0;

/// Where an episode left the expert's route, or that it did not.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Departure {
    /// A success (whatever its path).
    Finished,
    /// A failure that never left the corridor: it stopped short, collided on
    /// the route, or passed the goal without stopping there.
    StayedOnRoute,
    /// Left where the expert was turning at the start intersection.
    AtStartTurn,
    /// Left where the expert was turning at a later junction.
    AtLaterTurn,
    /// Left where the expert flew straight on.
    OnStraight,
    /// Left within the last poses of the route (flew past the goal's street end).
    PastRouteEnd,
}

impl Departure {
    pub const ALL: [Departure; 6] =
        [Departure::Finished, Departure::StayedOnRoute, Departure::AtStartTurn, Departure::AtLaterTurn, Departure::OnStraight, Departure::PastRouteEnd];

    /// What a report's table calls it.
    pub fn label(self) -> &'static str {
        match self {
            Departure::Finished => "finished (success)",
            Departure::StayedOnRoute => "failed on the route (stopped short, collided, or passed the goal)",
            Departure::AtStartTurn => "left the route at the start turn",
            Departure::AtLaterTurn => "left the route at a later turn",
            Departure::OnStraight => "left the route on a straight",
            Departure::PastRouteEnd => "left the route past its end",
        }
    }
}

fn is_turn(a: Primitive) -> bool {
    matches!(a, Primitive::TurnLeft30 | Primitive::TurnRight30)
}

/// Angle wrapped into [-pi, pi).
fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// The policy's heading minus the expert's when each first flies forward, in
/// 30-degree turns (positive: the policy is turned further left). `None` when
/// the record has no yaws (files written before 19 Dec) or the policy never
/// flew forward.
pub fn start_heading_error(record: &EpisodeRecord, episode: &Episode) -> Option<i32> {
    // The expert's first forward move follows its start turn (none: it never flies forward).
    let k = episode.start_turn().len();
    if k == episode.expert_actions.len() {
        return None;
    }
    let expert_yaw = episode.expert_poses()[k].yaw;
    if record.yaws.len() != record.positions.len() {
        return None;
    }
    let m = (1..record.positions.len()).find(|&m| {
        let (a, b, yaw) = (record.positions[m - 1], record.positions[m], record.yaws[m - 1]);
        let along = (b[0] - a[0]) * yaw.cos() + (b[1] - a[1]) * yaw.sin();
        wrap(record.yaws[m] - yaw).abs() < 1e-6 && along >= FORWARD_MIN_M
    })?;
    Some((wrap(record.yaws[m - 1] - expert_yaw).to_degrees() / 30.0).round() as i32)
}

/// Distance in the ground plane from `p` to the segment `a`-`b`.
fn segment_distance(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 == 0.0 { 0.0 } else { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// Where `record` left the expert's route of `episode` ([`Departure`]).
pub fn departure(record: &EpisodeRecord, episode: &Episode) -> Departure {
    if record.success {
        return Departure::Finished;
    }
    let poses = episode.expert_poses();
    let mut path: Vec<[f64; 3]> = poses.iter().map(|p| p.position).collect();
    path.push(episode.goal);
    let route_distance = |p: [f64; 3]| path.windows(2).map(|w| segment_distance(p, w[0], w[1])).fold(f64::INFINITY, f64::min);
    let Some(off) = record.positions.iter().position(|&p| route_distance(p) > ROUTE_CORRIDOR_M) else {
        return Departure::StayedOnRoute;
    };
    // The expert's pose nearest the last position still on the route.
    let last = record.positions[off.saturating_sub(1)];
    let ground = |a: [f64; 3], b: [f64; 3]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let j = (0..poses.len()).min_by(|&a, &b| ground(poses[a].position, last).total_cmp(&ground(poses[b].position, last))).unwrap_or(0);
    let actions = &episode.expert_actions;
    if j + ROUTE_END_POSES >= actions.len() {
        return Departure::PastRouteEnd;
    }
    // The expert turn nearest the departure, if it is near enough to be the
    // one missed (turning in place, the expert's turns of one junction share
    // a position; the first of equals is kept, so ties go to the earlier).
    let first_forward = episode.start_turn().len();
    let nearest_turn = (0..poses.len())
        .filter(|&k| is_turn(actions[k]))
        .map(|k| (k, ground(poses[k].position, last)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    match nearest_turn {
        Some((k, d)) if d <= TURN_RADIUS_M && k < first_forward => Departure::AtStartTurn,
        Some((_, d)) if d <= TURN_RADIUS_M => Departure::AtLaterTurn,
        _ => Departure::OnStraight,
    }
}

/// Episodes and successes of one group.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Tally {
    pub episodes: usize,
    pub successes: usize,
    /// Of the episodes, those that ended in a collision.
    pub collisions: usize,
}

impl Tally {
    fn add(&mut self, r: &EpisodeRecord) {
        self.episodes += 1;
        self.successes += usize::from(r.success);
        self.collisions += usize::from(r.ended_by == EndedBy::Collision);
    }

    /// SR of the group, or `None` when it is empty.
    pub fn sr(&self) -> Option<f64> {
        (self.episodes > 0).then(|| self.successes as f64 / self.episodes as f64)
    }
}

/// A run's failures located ([`start_heading_error`], [`departure`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FailureBreakdown {
    pub episodes: usize,
    /// Episodes whose first forward move had the expert's heading.
    pub start_heading_right: Tally,
    /// Episodes whose first forward move had another heading.
    pub start_heading_wrong: Tally,
    /// Episodes that never flew forward, or whose record has no yaws.
    pub start_heading_unknown: Tally,
    /// Start heading error in 30-degree turns (positive: further left) -> episodes.
    pub start_heading_errors: BTreeMap<i32, usize>,
    /// Where the route was left -> episodes (successes are `finished`).
    pub departures: BTreeMap<Departure, Tally>,
}

impl FailureBreakdown {
    /// The breakdown of `records`, each looked up by id in `episodes` (the
    /// caller has checked they match, as the report does; a record whose
    /// episode is missing is left out).
    pub fn of(records: &[EpisodeRecord], episodes: &[Episode]) -> Self {
        let by_id: HashMap<&str, &Episode> = episodes.iter().map(|e| (e.id.as_str(), e)).collect();
        let mut b = FailureBreakdown::default();
        for r in records {
            let Some(&e) = by_id.get(r.id.as_str()) else { continue };
            b.episodes += 1;
            let error = start_heading_error(r, e);
            if let Some(err) = error {
                *b.start_heading_errors.entry(err).or_default() += 1;
            }
            match error {
                Some(0) => b.start_heading_right.add(r),
                Some(_) => b.start_heading_wrong.add(r),
                None => b.start_heading_unknown.add(r),
            }
            b.departures.entry(departure(r, e)).or_default().add(r);
        }
        b
    }

    /// The report's section (markdown).
    pub fn markdown(&self) -> String {
        let pct = |n: usize| if self.episodes == 0 { 0.0 } else { 100.0 * n as f64 / self.episodes as f64 };
        let sr = |t: &Tally| t.sr().map_or("-".to_string(), |s| format!("{:.1}", 100.0 * s));
        let mut s = String::new();
        s.push_str("## Where the episodes fail\n\n");
        s.push_str("The heading at the policy's first forward move against the expert's (the start turn's size is read from the view, not the words):\n\n");
        s.push_str("| start heading | episodes | share (%) | SR (%) | collisions |\n|---|---:|---:|---:|---:|\n");
        for (name, t) in [
            ("the expert's", &self.start_heading_right),
            ("another", &self.start_heading_wrong),
            ("unknown (never flew forward, or no yaws recorded)", &self.start_heading_unknown),
        ] {
            let _ = writeln!(s, "| {name} | {} | {:.1} | {} | {} |", t.episodes, pct(t.episodes), sr(t), t.collisions);
        }
        let errors: Vec<String> = self.start_heading_errors.iter().map(|(e, n)| format!("{e:+}: {n}")).collect();
        let _ = writeln!(s, "\nStart heading error in 30-degree turns (+ = further left), episodes: {}.\n", errors.join(", "));
        let _ = writeln!(s, "Where each episode left the expert's route (a {ROUTE_CORRIDOR_M} m corridor in the ground plane):\n");
        s.push_str("| where | episodes | share (%) | collisions |\n|---|---:|---:|---:|\n");
        for d in Departure::ALL {
            let t = self.departures.get(&d).copied().unwrap_or_default();
            let _ = writeln!(s, "| {} | {} | {:.1} | {} |", d.label(), t.episodes, pct(t.episodes), t.collisions);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Split;
    use crate::pose::Pose;
    use crate::uav::apply;

    /// A record of flying `actions` from the episode's start by pure
    /// kinematics (no collision check), ending as `ended_by`.
    fn flown(e: &Episode, actions: &[Primitive], success: bool, ended_by: EndedBy) -> EpisodeRecord {
        let mut p: Pose = e.start;
        let (mut positions, mut yaws) = (vec![p.position], vec![p.yaw]);
        for &a in actions {
            if a == Primitive::Stop {
                break;
            }
            p = apply(p, a);
            positions.push(p.position);
            yaws.push(p.yaw);
        }
        EpisodeRecord {
            id: e.id.clone(),
            success,
            oracle_success: success,
            ne: 0.0,
            spl: 0.0,
            steps: actions.len(),
            path_length: 0.0,
            expert_length: e.expert_length,
            ended_by,
            goal: e.goal,
            positions,
            yaws,
            ndtw: None,
            imagination: None,
        }
    }

    fn first_forward(e: &Episode) -> usize {
        let k = e.start_turn().len();
        assert!(k < e.expert_actions.len(), "{} never flies forward", e.id);
        k
    }

    #[test]
    fn the_expert_has_the_expert_heading_and_finishes() {
        let b = crate::splits::two_map_test_benchmark("f");
        let eps = b.generate(Split::Hard, 0, 4).unwrap();
        let records: Vec<EpisodeRecord> = eps.iter().map(|e| flown(e, &e.expert_actions, true, EndedBy::Stop)).collect();
        for (r, e) in records.iter().zip(&eps) {
            assert_eq!(start_heading_error(r, e), Some(0), "{}", e.id);
            assert_eq!(departure(r, e), Departure::Finished);
        }
        // The same flight scored as a failure never left the route.
        let failed = EpisodeRecord { success: false, ..records[0].clone() };
        assert_eq!(departure(&failed, &eps[0]), Departure::StayedOnRoute);
        let b = FailureBreakdown::of(&records, &eps);
        assert_eq!((b.episodes, b.start_heading_right.episodes, b.start_heading_right.successes), (4, 4, 4));
        assert_eq!(b.start_heading_errors, BTreeMap::from([(0, 4)]));
        assert_eq!(b.departures[&Departure::Finished].episodes, 4);
        // A record without an episode in the split is left out.
        assert_eq!(FailureBreakdown::of(&records, &eps[1..]).episodes, 3);
    }

    #[test]
    fn an_extra_start_turn_is_a_heading_error_and_leaves_the_route() {
        let b = crate::splits::two_map_test_benchmark("f");
        let eps = b.generate(Split::Hard, 0, 8).unwrap();
        let e = eps.iter().find(|e| e.expert_actions[..first_forward(e)].iter().any(|&a| is_turn(a))).expect("an episode that starts with a turn");
        let k = first_forward(e);
        for (extra, want) in [(Primitive::TurnLeft30, 1), (Primitive::TurnRight30, -1)] {
            let mut actions = e.expert_actions[..k].to_vec();
            actions.extend([extra, extra]);
            actions.extend([Primitive::Forward9m; 8]);
            let r = flown(e, &actions, false, EndedBy::Stop);
            assert_eq!(start_heading_error(&r, e), Some(2 * want), "two extra turns");
            assert_eq!(departure(&r, e), Departure::AtStartTurn, "60 degrees off leaves the corridor within 7 m");
            let b = FailureBreakdown::of(std::slice::from_ref(&r), &eps);
            assert_eq!((b.start_heading_wrong.episodes, b.start_heading_wrong.successes), (1, 0));
            assert_eq!(b.start_heading_errors, BTreeMap::from([(2 * want, 1)]));
        }
        // Turning away at once leaves the route where the expert was turning.
        let mut actions = vec![Primitive::TurnLeft30; 3];
        actions.extend([Primitive::Forward9m; 6]);
        let r = flown(e, &actions, false, EndedBy::Collision);
        assert_eq!(departure(&r, e), Departure::AtStartTurn);
        let b = FailureBreakdown::of(std::slice::from_ref(&r), &eps);
        assert_eq!(b.departures[&Departure::AtStartTurn], Tally { episodes: 1, successes: 0, collisions: 1 });
        // Standing still: no forward move, so no start heading, and a failure on the route.
        let still = flown(e, &[Primitive::Stop], false, EndedBy::Stop);
        assert_eq!(start_heading_error(&still, e), None);
        assert_eq!(departure(&still, e), Departure::StayedOnRoute);
        // Records written before 19 Dec carry no yaws.
        let old = EpisodeRecord { yaws: Vec::new(), ..flown(e, &e.expert_actions, true, EndedBy::Stop) };
        assert_eq!(start_heading_error(&old, e), None);
    }

    #[test]
    fn flying_on_past_the_goal_or_past_a_junction_is_located() {
        let b = crate::splits::two_map_test_benchmark("f");
        let eps = b.generate(Split::Hard, 0, 8).unwrap();
        // Past the end: the expert's whole flight, then straight on.
        let e = &eps[0];
        let mut actions: Vec<Primitive> = e.expert_actions.iter().copied().filter(|&a| a != Primitive::Stop).collect();
        actions.extend([Primitive::Forward9m; 6]);
        assert_eq!(departure(&flown(e, &actions, false, EndedBy::Stop), e), Departure::PastRouteEnd);
        // A missed later turn: the expert's flight up to a turn after its
        // first forward move (far enough from the end), then straight on.
        let (e, t) = eps
            .iter()
            .find_map(|e| {
                let k = first_forward(e);
                let t = (k..e.expert_actions.len()).find(|&i| is_turn(e.expert_actions[i]))?;
                (t + 6 < e.expert_actions.len()).then_some((e, t))
            })
            .expect("an episode with a later turn");
        let mut actions = e.expert_actions[..t].to_vec();
        actions.extend([Primitive::Forward9m; 6]);
        let r = flown(e, &actions, false, EndedBy::Stop);
        assert_eq!(start_heading_error(&r, e), Some(0));
        assert_eq!(departure(&r, e), Departure::AtLaterTurn);
        let md = FailureBreakdown::of(&[r], &eps).markdown();
        assert!(md.contains("| left the route at a later turn | 1 | 100.0 | 0 |"), "{md}");
        assert!(md.contains("| the expert's | 1 | 100.0 | 0.0 | 0 |"), "{md}");
    }

    #[test]
    fn the_breakdown_serialises_with_named_keys() {
        let mut b = FailureBreakdown { episodes: 1, ..Default::default() };
        b.departures.insert(Departure::AtStartTurn, Tally { episodes: 1, successes: 0, collisions: 1 });
        b.start_heading_errors.insert(-2, 1);
        let v: serde_json::Value = serde_json::to_value(&b).unwrap();
        assert_eq!(v["departures"]["at_start_turn"]["collisions"], 1);
        assert_eq!(v["start_heading_errors"]["-2"], 1);
    }
}
