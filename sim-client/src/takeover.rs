//! Takeover episodes: the policy flies, then the A* expert takes over.
//!
//! Behaviour cloning trains only on the expert's own states; a policy that
//! errs once is somewhere the expert never was (facing a wall, past the
//! turn, stopped short) and has never seen what to do there. In closed loop
//! that shows: the same policy that is right on 50 % of expert states ends a
//! quarter of its episodes on off-table vectors and another quarter in a
//! wall. The remedy of DAgger (Ross et al., 2011) and DART is to label the
//! states the *policy* visits with the expert's actions. Here the expert is
//! an A* planner that can start anywhere, so the labels are exact.
//!
//! One takeover episode per fork: the policy's recorded rollout up to visited
//! step `k` (its frames become the history of the first training samples),
//! then the expert's plan from that pose to the goal. The trainer samples
//! only steps `t >= k` (`expert_from` in the exported index), so every
//! sample's actions and future frames are the expert's, exactly the paper's
//! sample definition, while the history of the first samples shows how the
//! policy got there. Not in the paper (its Table 1 trains on expert
//! trajectories only); `--extra-data` of the trainer makes it opt-in.
//!
//! Forks per rollout: always its last collision-free pose (where the policy
//! stopped short, emitted an off-table vector or was about to fly into a
//! wall: the most informative state), plus `forks - 1` other visited steps
//! drawn from the episode's own seeded stream (step 0 only when nothing else
//! is left: from there the takeover is the original demonstration).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use worldfly_proto::action::Primitive;

use std::path::{Path, PathBuf};

use crate::datagen::{export_from, DatagenError};
use crate::episodes::{stream_seed, Episode, MapContext, Split};
use crate::corridor::RouteCorridor;
use crate::expert::{plan_steered, DistanceField, ExpertParams, PlanError, Steering};
use crate::metrics::EpisodeRecord;
use crate::policy::id_hash;
use crate::pose::Pose;
use crate::render::CameraParams;
use crate::splits::Benchmark;
use crate::uav::apply;

/// A policy prefix followed by an expert plan, as an [`Episode`] whose
/// `expert_actions` replay the whole flight from `start`.
#[derive(Debug, Clone, PartialEq)]
pub struct TakeoverEpisode {
    pub episode: Episode,
    /// Index of the first action that is the expert's (the fork step).
    pub expert_from: usize,
    /// Whether the policy's own action at the fork (when known) was the
    /// expert's first action there: the on-policy agreement at fork states.
    pub policy_agreed: Option<bool>,
}

#[derive(Debug, thiserror::Error)]
pub enum TakeoverError {
    #[error("rollout {episode}: {yaws} yaws for {positions} positions (a record written before 19 Dec has none; rerun the rollouts)")]
    MissingYaws { episode: String, positions: usize, yaws: usize },
    #[error("rollout {episode}: no primitive moves visited pose {step} to pose {next}")]
    NotAPrimitive { episode: String, step: usize, next: usize },
    #[error("rollout {id} is not episode {episode}")]
    WrongEpisode { id: String, episode: String },
    #[error("rollout {id}: no such train episode (rollouts of another split or --seed?)")]
    UnknownEpisode { id: String },
    #[error("episode {episode}: no map named {map:?}")]
    UnknownMap { episode: String, map: String },
    #[error("the takeover expert: {0}")]
    Expert(String),
    #[error(transparent)]
    Export(#[from] DatagenError),
}

/// The primitive that takes `from` to `to` by pure kinematics, if any.
pub fn primitive_between(from: Pose, to: Pose) -> Option<Primitive> {
    let close = |a: Pose, b: Pose| {
        let d = (0..3).map(|i| (a.position[i] - b.position[i]).abs()).fold(0.0, f64::max);
        let dy = (a.yaw - b.yaw).rem_euclid(std::f64::consts::TAU);
        d < 1e-6 && dy.min(std::f64::consts::TAU - dy) < 1e-6
    };
    Primitive::ALL.into_iter().filter(|&p| p != Primitive::Stop).find(|&p| close(apply(from, p), to))
}

/// The visited poses of a rollout record.
pub fn visited_poses(record: &EpisodeRecord) -> Result<Vec<Pose>, TakeoverError> {
    if record.yaws.len() != record.positions.len() {
        return Err(TakeoverError::MissingYaws { episode: record.id.clone(), positions: record.positions.len(), yaws: record.yaws.len() });
    }
    Ok(record.positions.iter().zip(&record.yaws).map(|(&p, &y)| Pose { position: p, yaw: y }).collect())
}

/// The fork steps of a rollout with `visited` poses: the last one, then up to
/// `forks - 1` others (step 0 last), in increasing order.
pub fn fork_steps(visited: usize, forks: usize, seed: u64, episode_id: &str) -> Vec<usize> {
    if visited == 0 || forks == 0 {
        return Vec::new();
    }
    let last = visited - 1;
    let mut others: Vec<usize> = (1..last).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x7461_6b65, id_hash(episode_id))); // "take"
    others.shuffle(&mut rng);
    if last > 0 {
        others.push(0);
    }
    let mut steps: Vec<usize> = std::iter::once(last).chain(others.into_iter().take(forks - 1)).collect();
    steps.sort_unstable();
    steps
}

/// The expert that takes over at a fork.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TakeoverExpert {
    /// Its planning costs (the benchmark's, or a street-aligned one).
    pub params: ExpertParams,
    /// Cost per metre flown outside the corridor around the episode's
    /// demonstration (see [`crate::corridor`]): above 1 the expert returns
    /// to the instructed route and follows it; 1 plans the shortest flight
    /// to the goal, whatever streets that takes.
    pub off_route_cost: f64,
}

impl TakeoverExpert {
    /// The shortest-flight expert with `params` (no corridor).
    pub fn goal_seeking(params: ExpertParams) -> Self {
        TakeoverExpert { params, off_route_cost: 1.0 }
    }
}

/// The takeover episodes of one rollout of `episode` (see the module docs);
/// `episode`'s demonstration is the instructed route that the expert's
/// corridor follows. Forks from which the expert finds no route are skipped
/// (returned as the second value, with the planner's reason).
pub fn takeovers(
    ctx: &MapContext,
    expert: &TakeoverExpert,
    episode: &Episode,
    record: &EpisodeRecord,
    forks: usize,
    seed: u64,
) -> Result<(Vec<TakeoverEpisode>, Vec<(usize, PlanError)>), TakeoverError> {
    if record.id != episode.id {
        return Err(TakeoverError::WrongEpisode { id: record.id.clone(), episode: episode.id.clone() });
    }
    let poses = visited_poses(record)?;
    // The policy's actions between visited poses (turns included: a turn
    // changes only the yaw, so every executed move left its own pose).
    let mut prefix = Vec::with_capacity(poses.len());
    for (k, w) in poses.windows(2).enumerate() {
        prefix.push(primitive_between(w[0], w[1]).ok_or_else(|| TakeoverError::NotAPrimitive { episode: record.id.clone(), step: k, next: k + 1 })?);
    }
    let kin = ctx.kinematics();
    let field = DistanceField::to_goal(&ctx.free, [episode.goal[0], episode.goal[1]]);
    let corridor = (expert.off_route_cost != 1.0)
        .then(|| RouteCorridor::new(episode.expert_poses().iter().map(|p| p.position), expert.off_route_cost))
        .transpose()
        .map_err(TakeoverError::Expert)?;
    let steering = Steering { axis_yaw: episode.start.yaw, corridor: corridor.as_ref() };
    let (mut out, mut failed) = (Vec::new(), Vec::new());
    for k in fork_steps(poses.len(), forks, seed, &episode.id) {
        let demo = match plan_steered(&kin, poses[k], episode.goal, Some(&field), &expert.params, &steering) {
            Ok(p) => p,
            Err(e) => {
                failed.push((k, e));
                continue;
            }
        };
        let policy_agreed = prefix.get(k).map(|&a| Some(a) == demo.actions.first().copied());
        let mut actions = prefix[..k].to_vec();
        actions.extend_from_slice(&demo.actions);
        let mut e = episode.clone();
        e.id = format!("{}-t{k:03}", episode.id);
        e.expert_actions = actions;
        e.expert_length = demo.length;
        out.push(TakeoverEpisode { episode: e, expert_from: k, policy_agreed });
    }
    Ok((out, failed))
}

/// What [`export_takeovers`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct TakeoverReport {
    pub index: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    /// Steps from `expert_from` on: what the trainer samples.
    pub samples: usize,
    /// Forks from which the expert found no route (skipped).
    pub unplanned: usize,
    /// Forks before a rollout's last pose (the policy's next action is known)...
    pub forks_with_policy_action: usize,
    /// ... and how many of those the policy got right.
    pub policy_agreed: usize,
}

/// The takeover episodes of every rollout in `records` (rollouts of
/// `episodes`, the train split, whose demonstrations are the instructed
/// routes), the forks planned by `expert`, written under `dir` like `datagen`
/// (`train.json` with `expert_from`, one PNG per step), in episode order
/// whatever order the rollouts finished in.
#[allow(clippy::too_many_arguments)]
pub fn export_takeovers(
    bench: &Benchmark,
    expert: &TakeoverExpert,
    episodes: &[Episode],
    records: &[EpisodeRecord],
    forks: usize,
    seed: u64,
    dir: &Path,
    camera: &CameraParams,
    on_rollout: &(dyn Fn() + Sync),
) -> Result<TakeoverReport, TakeoverError> {
    let by_id: std::collections::HashMap<&str, &Episode> = episodes.iter().map(|e| (e.id.as_str(), e)).collect();
    let mut made: Vec<TakeoverEpisode> = Vec::new();
    let (mut unplanned, mut known, mut agreed) = (0, 0, 0);
    for r in records {
        let episode = by_id.get(r.id.as_str()).ok_or_else(|| TakeoverError::UnknownEpisode { id: r.id.clone() })?;
        let ctx = bench.context(&episode.map).ok_or_else(|| TakeoverError::UnknownMap { episode: episode.id.clone(), map: episode.map.clone() })?;
        let (forked, failed) = takeovers(ctx, expert, episode, r, forks, seed)?;
        unplanned += failed.len();
        for t in &forked {
            if let Some(a) = t.policy_agreed {
                known += 1;
                agreed += usize::from(a);
            }
        }
        made.extend(forked);
        on_rollout();
    }
    let written = write_forked(bench, made, dir, camera)?;
    Ok(TakeoverReport {
        index: written.index,
        episodes: written.episodes,
        frames: written.frames,
        samples: written.samples,
        unplanned,
        forks_with_policy_action: known,
        policy_agreed: agreed,
    })
}

/// What [`write_forked`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ForkedDataset {
    pub index: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    /// Steps from `expert_from` on: what the trainer samples.
    pub samples: usize,
}

/// Write forked episodes (takeovers, or [`crate::perturb`]'s) under `dir`
/// like `datagen` (`train.json` with `expert_from`, one PNG per step), in
/// episode-id order whatever order they were made in.
pub fn write_forked(bench: &Benchmark, mut made: Vec<TakeoverEpisode>, dir: &Path, camera: &CameraParams) -> Result<ForkedDataset, DatagenError> {
    made.sort_by(|a, b| a.episode.id.cmp(&b.episode.id));
    let expert_from: Vec<usize> = made.iter().map(|t| t.expert_from).collect();
    let made: Vec<Episode> = made.into_iter().map(|t| t.episode).collect();
    let index = export_from(bench, Split::Train, &made, &expert_from, dir, camera, &|| {})?;
    Ok(ForkedDataset {
        index,
        episodes: made.len(),
        frames: made.iter().map(|e| e.expert_actions.len()).sum(),
        samples: made.iter().zip(&expert_from).map(|(e, k)| e.expert_actions.len() - k).sum(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Split;
    use crate::eval::{run_episode, EvalConfig};
    use crate::policy::RandomPolicy;

    #[test]
    fn fork_steps_keep_the_last_pose_and_are_seeded() {
        assert_eq!(fork_steps(0, 3, 1, "a"), Vec::<usize>::new());
        assert_eq!(fork_steps(1, 3, 1, "a"), vec![0]);
        assert_eq!(fork_steps(2, 3, 1, "a"), vec![0, 1], "step 0 only when nothing else is left");
        let s = fork_steps(20, 3, 1, "a");
        assert_eq!(s.len(), 3);
        assert_eq!(*s.last().unwrap(), 19);
        assert!(s.windows(2).all(|w| w[0] < w[1]) && s[0] >= 1, "{s:?}");
        assert_eq!(s, fork_steps(20, 3, 1, "a"));
        assert!((0..8).any(|seed| fork_steps(20, 3, seed, "a") != s), "the seed matters");
    }

    /// Rollouts recorded out of order: the dataset is in episode order, its
    /// index carries `expert_from`, every step has its frame; an unknown
    /// rollout is refused by id.
    #[test]
    fn export_writes_a_dataset_in_episode_order() {
        let b = crate::splits::two_map_test_benchmark("x");
        let episodes = b.generate(Split::Hard, 0, 3).unwrap();
        let mut records: Vec<EpisodeRecord> = episodes
            .iter()
            .enumerate()
            .map(|(i, e)| run_episode(&mut RandomPolicy::new(i as u64 + 11), e, b.context(&e.map).unwrap().kinematics(), None, EvalConfig::default()).unwrap())
            .collect();
        records.reverse();
        let dir = tempfile::tempdir().unwrap();
        let cam = CameraParams { width: 16, height: 16, hfov_deg: 90.0 };
        let r = export_takeovers(&b, &TakeoverExpert::goal_seeking(b.expert), &episodes, &records, 2, 5, dir.path(), &cam, &|| {}).unwrap();
        let index: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&r.index).unwrap()).unwrap();
        assert_eq!(index.len(), r.episodes);
        assert!(r.episodes >= 3, "{r:?}");
        let ids: Vec<&str> = index.iter().map(|e| e["id"].as_str().unwrap()).collect();
        let mut sorted = ids.clone();
        sorted.sort();
        assert_eq!(ids, sorted);
        let mut frames = 0;
        for e in &index {
            let n = e["action"].as_array().unwrap().len();
            let k = e["expert_from"].as_u64().unwrap_or(0) as usize;
            assert!(k < n);
            let folder = dir.path().join(e["image_path"].as_str().unwrap());
            assert_eq!(std::fs::read_dir(&folder).unwrap().count(), n, "one frame per step");
            frames += n;
        }
        assert_eq!(frames, r.frames);
        assert!(index.iter().any(|e| e["expert_from"].as_u64().unwrap_or(0) > 0), "some fork is past the start");
        let mut stray = records[0].clone();
        stray.id = "hard-99999".into();
        let err = export_takeovers(&b, &TakeoverExpert::goal_seeking(b.expert), &episodes, &[stray], 2, 5, dir.path(), &cam, &|| {}).unwrap_err();
        assert!(err.to_string().contains("hard-99999"), "{err}");
    }

    #[test]
    fn primitive_between_inverts_every_move() {
        let p = Pose { position: [10.0, -4.0, 9.0], yaw: 3.0 };
        for a in Primitive::ALL.into_iter().filter(|&a| a != Primitive::Stop) {
            assert_eq!(primitive_between(p, apply(p, a)), Some(a), "{a:?}");
        }
        assert_eq!(primitive_between(p, Pose { position: [11.0, -4.0, 9.0], yaw: 3.0 }), None);
    }

    /// Random rollouts on a small benchmark: every takeover replays the
    /// policy's poses up to the fork, then flies the expert's plan to the goal.
    #[test]
    fn takeovers_replay_the_rollout_then_reach_the_goal() {
        let b = crate::splits::two_map_test_benchmark("t");
        let episodes = b.generate(Split::Hard, 0, 3).unwrap();
        let mut made = 0;
        for (i, episode) in episodes.iter().enumerate() {
            let ctx = b.context(&episode.map).unwrap();
            let mut policy = RandomPolicy::new(i as u64 + 3);
            let record = run_episode(&mut policy, episode, ctx.kinematics(), None, EvalConfig::default()).unwrap();
            let visited = visited_poses(&record).unwrap();
            let (tk, failed) = takeovers(ctx, &TakeoverExpert::goal_seeking(b.expert), episode, &record, 3, 9).unwrap();
            assert_eq!(tk.len() + failed.len(), fork_steps(visited.len(), 3, 9, &episode.id).len());
            for t in &tk {
                let k = t.expert_from;
                let poses = t.episode.expert_poses();
                assert_eq!(poses[..=k], visited[..=k], "{}: the prefix is the policy's flight", t.episode.id);
                let d = t.episode.demonstration_end_distance(episode.goal);
                assert!(d <= b.expert.goal_tolerance + 1e-9, "{}: ends {d} m from the goal", t.episode.id);
                assert_eq!(t.episode.expert_actions.last(), Some(&Primitive::Stop));
                assert_eq!(t.episode.instruction, episode.instruction);
                assert!(t.episode.id.starts_with(&episode.id));
                made += 1;
            }
            if !failed.iter().any(|(k, _)| *k == visited.len() - 1) {
                assert_eq!(tk.last().map(|t| t.expert_from), Some(visited.len() - 1), "the last pose is always a fork");
            }
        }
        assert!(made >= 3, "{made}");
        // A record without yaws (older files) is refused by name.
        let ctx = b.context(&episodes[0].map).unwrap();
        let mut record = run_episode(&mut RandomPolicy::new(1), &episodes[0], ctx.kinematics(), None, EvalConfig::default()).unwrap();
        record.yaws.clear();
        let err = takeovers(ctx, &TakeoverExpert::goal_seeking(b.expert), &episodes[0], &record, 2, 0).unwrap_err();
        assert!(err.to_string().contains("yaws"), "{err}");
    }

    /// With the street-aligned expert (`--off-axis-cost 2`) the forks keep
    /// the policy's flight and reach the goal, and their expert part flies
    /// fewer metres off the episode's street axes than the benchmark
    /// expert's from the same forks.
    #[test]
    fn aligned_takeovers_keep_to_the_episode_s_street_axes() {
        let b = crate::splits::two_map_test_benchmark("t");
        let episodes = b.generate(Split::Hard, 0, 6).unwrap();
        let aligned = TakeoverExpert::goal_seeking(ExpertParams { off_axis_cost: 2.0, ..b.expert });
        let (mut off_shortest, mut off_aligned, mut forks) = (0.0, 0.0, 0);
        for (i, episode) in episodes.iter().enumerate() {
            let ctx = b.context(&episode.map).unwrap();
            let kin = ctx.kinematics();
            let record = run_episode(&mut RandomPolicy::new(i as u64 + 3), episode, kin, None, EvalConfig::default()).unwrap();
            let (shortest, _) = takeovers(ctx, &TakeoverExpert::goal_seeking(b.expert), episode, &record, 3, 9).unwrap();
            let (straight, _) = takeovers(ctx, &aligned, episode, &record, 3, 9).unwrap();
            for (s, a) in shortest.iter().zip(&straight) {
                assert_eq!(s.expert_from, a.expert_from, "the same forks");
                let k = a.expert_from;
                assert_eq!(a.episode.expert_actions[..k], s.episode.expert_actions[..k], "the policy's prefix is kept");
                let from = a.episode.expert_poses()[k];
                let d = a.episode.demonstration_end_distance(episode.goal);
                assert!(d <= b.expert.goal_tolerance + 1e-9, "{}: ends {d} m from the goal", a.episode.id);
                let axis = episode.start.yaw;
                off_shortest += crate::expert::off_axis_metres_from(&kin, from, axis, &s.episode.expert_actions[k..]).0;
                off_aligned += crate::expert::off_axis_metres_from(&kin, from, axis, &a.episode.expert_actions[k..]).0;
                forks += 1;
            }
        }
        assert!(forks >= 6, "{forks}");
        assert!(off_aligned < 0.5 * off_shortest, "aligned {off_aligned} m, shortest {off_shortest} m off the street axes");
    }

    /// With a route corridor (`--off-route-cost`) the expert flies back to
    /// the episode's demonstrated route from wherever the policy went and,
    /// once back, stays on it; every takeover still replays the policy's
    /// flight and reaches the goal (that the corridor picks the instructed
    /// route over a shorter one: `expert::tests`).
    #[test]
    fn route_following_takeovers_return_to_the_instructed_route() {
        let b = crate::splits::two_map_test_benchmark("r");
        let episodes = b.generate(Split::Hard, 0, 8).unwrap();
        let shortest = TakeoverExpert::goal_seeking(b.expert);
        let following = TakeoverExpert { params: b.expert, off_route_cost: 3.0 };
        let (mut off_forks, mut changed, mut out_shortest, mut out_following) = (0, 0, 0.0, 0.0);
        for (i, episode) in episodes.iter().enumerate() {
            let ctx = b.context(&episode.map).unwrap();
            let record = run_episode(&mut RandomPolicy::new(i as u64 + 21), episode, ctx.kinematics(), None, EvalConfig::default()).unwrap();
            let route = RouteCorridor::new(episode.expert_poses().iter().map(|p| p.position), 3.0).unwrap();
            let (a, _) = takeovers(ctx, &shortest, episode, &record, 3, 9).unwrap();
            let (f, _) = takeovers(ctx, &following, episode, &record, 3, 9).unwrap();
            // Steps of the expert's part before it is back within the corridor.
            let steps_out = |t: &TakeoverEpisode| {
                let poses = t.episode.expert_poses();
                poses[t.expert_from..].iter().take_while(|p| route.distance(p.position) > crate::corridor::ROUTE_RADIUS_M).count()
            };
            for (s, t) in a.iter().zip(&f) {
                assert_eq!(s.expert_from, t.expert_from, "the same forks");
                let k = t.expert_from;
                assert_eq!(t.episode.expert_actions[..k], s.episode.expert_actions[..k], "the policy's prefix is kept");
                let poses = t.episode.expert_poses();
                let d = t.episode.demonstration_end_distance(episode.goal);
                assert!(d <= b.expert.goal_tolerance + 1e-9, "{}: ends {d} m from the goal", t.episode.id);
                let back = steps_out(t);
                let after: Vec<f64> = poses[k + back..].iter().map(|p| route.distance(p.position)).collect();
                assert!(
                    after.iter().all(|&d| d <= crate::corridor::ROUTE_RADIUS_M + 3.0),
                    "{}: leaves the route again after rejoining it: {after:?}",
                    t.episode.id
                );
                off_forks += usize::from(route.distance(poses[k].position) > crate::corridor::ROUTE_RADIUS_M);
                changed += usize::from(s.episode.expert_actions != t.episode.expert_actions);
                out_shortest += metres_outside(&route, &s.episode.expert_poses()[k..]);
                out_following += metres_outside(&route, &poses[k..]);
            }
        }
        assert!(off_forks >= 3, "only {off_forks} forks off the route");
        // The corridor is in use: some forks are labelled otherwise, and
        // over all of them fewer metres are flown outside the route.
        assert!(changed >= 1, "no fork's plan changed with the corridor");
        assert!(out_following < out_shortest, "metres outside the route: following {out_following}, shortest {out_shortest}");
    }

    /// Metres flown between consecutive `poses` whose end lies outside the corridor.
    fn metres_outside(route: &RouteCorridor, poses: &[Pose]) -> f64 {
        poses
            .windows(2)
            .filter(|w| route.distance(w[1].position) > crate::corridor::ROUTE_RADIUS_M)
            .map(|w| (0..3).map(|j| (w[1].position[j] - w[0].position[j]).powi(2)).sum::<f64>().sqrt())
            .sum()
    }

    /// A corridor cost below 1 would make the planner's heuristic overestimate: refused by name.
    #[test]
    fn an_off_route_cost_below_one_is_refused() {
        let b = crate::splits::two_map_test_benchmark("r");
        let episode = &b.generate(Split::Hard, 0, 1).unwrap()[0];
        let ctx = b.context(&episode.map).unwrap();
        let record = run_episode(&mut RandomPolicy::new(2), episode, ctx.kinematics(), None, EvalConfig::default()).unwrap();
        let err = takeovers(ctx, &TakeoverExpert { params: b.expert, off_route_cost: 0.5 }, episode, &record, 2, 0).unwrap_err();
        assert!(err.to_string().contains("--off-route-cost 0.5"), "{err}");
    }
}
