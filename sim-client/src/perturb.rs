//! Perturbed demonstrations (DART-style): the expert errs on purpose, then
//! recovers.
//!
//! Behaviour cloning on the expert's states leaves a policy helpless once it
//! is one step off them. [`crate::takeover`] fixes that with the policy's own
//! rollouts (DAgger: needs a served policy and its rollouts). DART (Laskey et
//! al., 2017) gets recovery states without any policy: noise is injected into
//! the *expert's* execution and the expert labels the states it then reaches.
//! Here the expert is an A* planner that can start anywhere, so the labels are
//! exact, as for takeovers.
//!
//! One perturbed episode per fork: the demonstration up to step `k`, then `m`
//! random collision-free primitives of the expert's own move set
//! (`1 <= m <= max_perturbation`; the first one is never the expert's action
//! at `k`; never Stop, nor Up / Down while the expert keeps one altitude), then the
//! expert's plan from the perturbed pose to the goal. `expert_from = k + m`,
//! so the trainer samples only the recovery and what follows (every sample's
//! actions and future frames are the expert's, the paper's sample
//! definition), while the history of the first samples shows the
//! perturbation. The fork steps `k` are drawn without replacement from the
//! demonstration's poses (Stop's pose included: a perturbation there teaches
//! coming back to a goal flown past), seeded per episode. Not in the paper;
//! `trainer --extra-data` makes it opt-in.

use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use worldfly_proto::action::Primitive;

use crate::episodes::{stream_seed, Episode, MapContext};
use crate::expert::{plan_steered, DistanceField, ExpertParams, PlanError, Steering};
use crate::policy::id_hash;
use crate::takeover::TakeoverEpisode;
use crate::uav::StepOutcome;

/// How much to perturb each demonstration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerturbParams {
    /// Perturbed episodes per demonstration (distinct fork steps; fewer when
    /// the demonstration has fewer poses).
    pub forks: usize,
    /// Most random primitives in a row at one fork (each fork draws 1..=this).
    pub max_perturbation: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum PerturbError {
    #[error("--forks must be at least 1")]
    NoForks,
    #[error("--max-perturbation must be at least 1")]
    NoPerturbation,
}

impl PerturbParams {
    pub fn check(self) -> Result<Self, PerturbError> {
        if self.forks == 0 {
            return Err(PerturbError::NoForks);
        }
        if self.max_perturbation == 0 {
            return Err(PerturbError::NoPerturbation);
        }
        Ok(self)
    }
}

/// Why one fork gave no episode (the others are still made).
#[derive(Debug)]
pub enum SkippedFork {
    /// Every moving primitive collides there (a perturbation is impossible).
    Boxed { step: usize },
    /// The expert found no route from the perturbed pose.
    Unplanned { step: usize, reason: PlanError },
}

/// The perturbed episodes of `episode` (see the module docs), in fork order,
/// and the forks that gave none.
pub fn perturbed_episodes(
    ctx: &MapContext,
    expert: &ExpertParams,
    episode: &Episode,
    params: PerturbParams,
    seed: u64,
) -> (Vec<TakeoverEpisode>, Vec<SkippedFork>) {
    let poses = episode.expert_poses();
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, 0x6461_7274, id_hash(&episode.id))); // "dart"
    let mut steps: Vec<usize> = (0..poses.len()).collect();
    steps.shuffle(&mut rng);
    steps.truncate(params.forks);
    steps.sort_unstable();
    let kin = ctx.kinematics();
    let field = DistanceField::to_goal(&ctx.free, [episode.goal[0], episode.goal[1]]);
    // The expert's own moves: with `allow_vertical` off (the benchmark's
    // default) it flies at one altitude, and from 3 m above or below it no
    // route reaches the goal's tolerance (the search then spends its whole
    // expansion budget for nothing).
    let vertical = |p: Primitive| matches!(p, Primitive::Up3m | Primitive::Down3m);
    let moves: Vec<Primitive> =
        Primitive::ALL.into_iter().filter(|&p| p != Primitive::Stop && (expert.allow_vertical || !vertical(p))).collect();
    let (mut out, mut skipped) = (Vec::new(), Vec::new());
    'forks: for k in steps {
        let m = rng.random_range(1..=params.max_perturbation);
        let mut pose = poses[k];
        let mut actions = episode.expert_actions[..k].to_vec();
        for i in 0..m {
            let allowed: Vec<(Primitive, crate::pose::Pose)> = moves
                .iter()
                .filter(|&&p| i > 0 || p != episode.expert_actions[k])
                .filter_map(|&p| match kin.step(pose, p) {
                    StepOutcome::Moved(next) => Some((p, next)),
                    _ => None,
                })
                .collect();
            let Some(&(p, next)) = allowed.choose(&mut rng) else {
                skipped.push(SkippedFork::Boxed { step: k });
                continue 'forks;
            };
            actions.push(p);
            pose = next;
        }
        let steering = Steering { axis_yaw: episode.start.yaw, corridor: None };
        let demo = match plan_steered(&kin, pose, episode.goal, Some(&field), expert, &steering) {
            Ok(d) => d,
            Err(reason) => {
                skipped.push(SkippedFork::Unplanned { step: k, reason });
                continue;
            }
        };
        let expert_from = actions.len();
        actions.extend_from_slice(&demo.actions);
        let mut e = episode.clone();
        e.id = format!("{}-p{k:03}", episode.id);
        e.expert_actions = actions;
        e.expert_length = demo.length;
        out.push(TakeoverEpisode { episode: e, expert_from, policy_agreed: None });
    }
    (out, skipped)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Split;

    /// Every perturbed episode replays the demonstration up to its fork, then
    /// 1..=M collision-free moves (the first not the expert's), then reaches
    /// the goal with the expert's Stop; the forks are distinct, seeded, and
    /// the seed matters.
    #[test]
    fn perturbed_episodes_leave_the_demonstration_and_come_back() {
        let b = crate::splits::two_map_test_benchmark("p");
        let episodes = b.generate(Split::Hard, 0, 4).unwrap();
        let params = PerturbParams { forks: 3, max_perturbation: 2 };
        let (mut made, mut unplanned) = (0, 0);
        let mut lengths = std::collections::BTreeSet::new();
        for episode in &episodes {
            let ctx = b.context(&episode.map).unwrap();
            let kin = ctx.kinematics();
            let (eps, skipped) = perturbed_episodes(ctx, &b.expert, episode, params, 7);
            unplanned += skipped.iter().filter(|s| matches!(s, SkippedFork::Unplanned { .. })).count();
            assert_eq!(eps.len() + skipped.len(), params.forks.min(episode.expert_actions.len()));
            let demo = episode.expert_poses();
            let mut forks = Vec::new();
            for t in &eps {
                let k: usize = t.episode.id.rsplit("-p").next().unwrap().parse().unwrap();
                forks.push(k);
                let m = t.expert_from - k;
                assert!((1..=2).contains(&m), "{}: {m} perturbations", t.episode.id);
                lengths.insert(m);
                assert_eq!(t.episode.expert_actions[..k], episode.expert_actions[..k]);
                assert_ne!(t.episode.expert_actions[k], episode.expert_actions[k], "the first perturbation is not the expert's action");
                let poses = t.episode.expert_poses();
                assert_eq!(poses[..=k], demo[..=k]);
                for (i, w) in poses.windows(2).enumerate() {
                    let a = t.episode.expert_actions[i];
                    assert!(a != Primitive::Stop, "Stop only at the end");
                    assert!(!matches!(a, Primitive::Up3m | Primitive::Down3m), "{}: a vertical move, which the expert cannot undo", t.episode.id);
                    assert!(matches!(kin.step(w[0], a), StepOutcome::Moved(_)), "{}: step {i} collides", t.episode.id);
                }
                let d = t.episode.demonstration_end_distance(episode.goal);
                assert!(d <= b.expert.goal_tolerance + 1e-9, "{}: ends {d} m from the goal", t.episode.id);
                assert_eq!(t.episode.expert_actions.last(), Some(&Primitive::Stop));
                assert_eq!(t.episode.instruction, episode.instruction);
                made += 1;
            }
            assert!(forks.windows(2).all(|w| w[0] < w[1]), "distinct forks in order: {forks:?}");
            let (again, _) = perturbed_episodes(ctx, &b.expert, episode, params, 7);
            assert_eq!(again, eps, "seeded");
        }
        assert!(made >= 6, "{made}");
        assert_eq!(unplanned, 0, "the expert recovers from every perturbation of its own move set");
        assert_eq!(lengths.len(), 2, "both perturbation lengths occur: {lengths:?}");
        // Written like a takeover set: the trainer's `expert_from` per episode.
        let e = &episodes[0];
        let ctx = b.context(&e.map).unwrap();
        let (eps, _) = perturbed_episodes(ctx, &b.expert, e, params, 7);
        let dir = tempfile::tempdir().unwrap();
        let cam = crate::render::CameraParams { width: 16, height: 16, hfov_deg: 90.0 };
        let written = crate::takeover::write_forked(&b, eps.clone(), dir.path(), &cam).unwrap();
        let index: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&written.index).unwrap()).unwrap();
        for (entry, t) in index.iter().zip(&eps) {
            assert_eq!(entry["id"], t.episode.id.as_str());
            assert_eq!(entry["expert_from"].as_u64(), Some(t.expert_from as u64));
        }
        assert_eq!(written.samples, eps.iter().map(|t| t.episode.expert_actions.len() - t.expert_from).sum::<usize>());
        let s7 = perturbed_episodes(ctx, &b.expert, e, params, 7).0;
        assert!((8..16).any(|s| perturbed_episodes(ctx, &b.expert, e, params, s).0 != s7), "the seed matters");
    }

    /// With the street-aligned expert on its own (replanned)
    /// demonstrations, the recoveries fly fewer metres off the episode's
    /// street axes than the benchmark expert's from the same demonstrations
    /// would have to: the axes are the episode's, not the perturbed pose's.
    #[test]
    fn aligned_recoveries_keep_to_the_episode_s_street_axes() {
        let b = crate::splits::two_map_test_benchmark("p");
        let aligned = ExpertParams { off_axis_cost: 2.0, ..b.expert };
        let episodes = crate::replan::replan_demonstrations(&b, &b.generate(Split::Hard, 0, 4).unwrap(), &aligned).0;
        let params = PerturbParams { forks: 3, max_perturbation: 2 };
        let (mut off_shortest, mut off_aligned, mut made) = (0.0, 0.0, 0);
        for episode in &episodes {
            let ctx = b.context(&episode.map).unwrap();
            let kin = ctx.kinematics();
            let (s, _) = perturbed_episodes(ctx, &b.expert, episode, params, 7);
            let (a, _) = perturbed_episodes(ctx, &aligned, episode, params, 7);
            for (s, a) in s.iter().zip(&a) {
                assert_eq!(s.expert_from, a.expert_from, "the same perturbations");
                let k = a.expert_from;
                assert_eq!(a.episode.expert_actions[..k], s.episode.expert_actions[..k]);
                let from = a.episode.expert_poses()[k];
                off_shortest += crate::expert::off_axis_metres_from(&kin, from, episode.start.yaw, &s.episode.expert_actions[k..]).0;
                off_aligned += crate::expert::off_axis_metres_from(&kin, from, episode.start.yaw, &a.episode.expert_actions[k..]).0;
                made += 1;
            }
        }
        assert!(made >= 6, "{made}");
        assert!(off_aligned < 0.5 * off_shortest, "aligned {off_aligned} m, shortest {off_shortest} m off the street axes");
    }

    #[test]
    fn zero_forks_or_perturbations_are_refused_by_name() {
        let e = PerturbParams { forks: 0, max_perturbation: 1 }.check().unwrap_err();
        assert!(e.to_string().contains("--forks"), "{e}");
        let e = PerturbParams { forks: 1, max_perturbation: 0 }.check().unwrap_err();
        assert!(e.to_string().contains("--max-perturbation"), "{e}");
    }
}
