//! Episodes: a start pose near an intersection, a goal near the end of a street
//! reached through at least one turn, the expert's demonstration and an instruction.
//!
//! Sampling one candidate (paper, Data Collection; issue 3 item 6):
//! 1. pick an intersection; the UAV starts within a few metres of its centre at
//!    flight altitude, looking down one of its branches (the "approach" branch);
//! 2. route on the street graph from the intersection, leaving by any *other*
//!    branch (so the first manoeuvre is a turn at the intersection), to a street
//!    end or junction 60-270 m away; the goal lies a few metres before that end;
//! 3. plan the A* demonstration; drop the candidate if planning fails, the route
//!    is shorter than 60 m or longer than 300 m, needs more than 80 steps, or
//!    turns less than 60 degrees in total.
//!
//! Every candidate draws from its own ChaCha stream keyed by (seed, split,
//! candidate index), so generation can run in parallel and stays deterministic.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use worldfly_proto::action::Primitive;

use crate::city::CityMap;
use crate::expert::{flight_free_space, plan, DistanceField, ExpertParams, ExpertPlan, PlanError};
use crate::graph::{point_along, GraphParams, StreetGraph};
use crate::instructions;
use crate::pose::Pose;
use crate::skeleton::Grid;
use crate::spatial::CityIndex;
use crate::uav::{apply, Kinematics, DEFAULT_SAFETY_MARGIN};

/// The benchmark splits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training episodes at the 63 training intersections.
    Train,
    /// TEST-EASY: 100 episodes at training intersections, disjoint from `train`.
    Easy,
    /// TEST-HARD: 100 episodes at the 14 intersections of the held-out map.
    Hard,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Easy => "easy",
            Split::Hard => "hard",
        }
    }
    fn tag(self) -> u64 {
        match self {
            Split::Train => 0x7472_6169_6e00,
            Split::Easy => 0x6561_7379_0000,
            Split::Hard => 0x6861_7264_0000,
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One navigation task with its demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// `"{split}-{index:05}"`, unique within the split.
    pub id: String,
    pub split: Split,
    /// Name of the map ([`CityMap::name`]).
    pub map: String,
    /// Global id of the start intersection (see [`crate::splits::Intersection`]).
    pub intersection: usize,
    /// Index of the sampling candidate this episode came from (its RNG stream),
    /// so it can be regenerated exactly.
    #[serde(default)]
    pub candidate: u64,
    pub start: Pose,
    pub goal: [f64; 3],
    pub instruction: String,
    /// The route phrases the instruction was joined from (for LLM merging).
    #[serde(default)]
    pub instruction_phrases: Vec<String>,
    /// The A* demonstration, ending with Stop.
    pub expert_actions: Vec<Primitive>,
    /// L of SPL, metres.
    pub expert_length: f64,
}

impl Episode {
    /// The expert's actions before its first forward move: the turn (and
    /// any side steps) at the start intersection that sets the heading of
    /// the first leg. The whole demonstration when it never flies forward.
    pub fn start_turn(&self) -> &[Primitive] {
        let k = self
            .expert_actions
            .iter()
            .position(|&a| matches!(a, Primitive::Forward3m | Primitive::Forward6m | Primitive::Forward9m))
            .unwrap_or(self.expert_actions.len());
        &self.expert_actions[..k]
    }

    /// Poses before each expert action (`[0]` is the start), by pure kinematics:
    /// the demonstration was collision-checked when it was planned.
    pub fn expert_poses(&self) -> Vec<Pose> {
        let mut poses = Vec::with_capacity(self.expert_actions.len());
        let mut p = self.start;
        for &a in &self.expert_actions {
            poses.push(p);
            p = apply(p, a);
        }
        poses
    }

    /// Metres from where the demonstration ends (the last pose after the
    /// last action) to `goal` (a test aid for the generators of new
    /// demonstrations: takeover, perturb).
    #[cfg(test)]
    pub(crate) fn demonstration_end_distance(&self, goal: [f64; 3]) -> f64 {
        let last = match (self.expert_poses().last(), self.expert_actions.last()) {
            (Some(&p), Some(&a)) => apply(p, a),
            _ => self.start,
        };
        crate::expert::dist3(last.position, goal)
    }
}

/// Sampling limits (metres, steps).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplingParams {
    pub min_route: f64,
    pub max_route: f64,
    pub max_expert_steps: usize,
    /// Flight altitude range.
    pub altitude: [f64; 2],
    /// Start offset from the intersection centre, at most.
    pub start_jitter: f64,
    /// Goal distance before the street end, range.
    pub goal_before_end: [f64; 2],
    /// Minimum total heading change of the demonstration, degrees.
    pub min_turn_degrees: f64,
}

impl Default for SamplingParams {
    fn default() -> Self {
        SamplingParams {
            min_route: 60.0,
            max_route: 300.0,
            max_expert_steps: 80,
            // Buildings are at least 9 m tall: at 8-10 m every street is a canyon.
            altitude: [8.0, 10.0],
            start_jitter: 4.0,
            goal_before_end: [4.0, 15.0],
            min_turn_degrees: 60.0,
        }
    }
}

/// Everything derived from one map that sampling, evaluation and instructions need.
pub struct MapContext {
    pub map: CityMap,
    pub index: CityIndex,
    pub graph: StreetGraph,
    /// Free space at the top of the flight band (for the expert's heuristic).
    pub free: Grid,
}

impl MapContext {
    pub fn new(map: CityMap, sampling: &SamplingParams) -> Self {
        let index = CityIndex::new(&map);
        let graph = StreetGraph::from_map(&map, &GraphParams::default());
        let free = flight_free_space(&index, map.bounds.min, map.bounds.max, sampling.altitude[1], DEFAULT_SAFETY_MARGIN, 2.0);
        MapContext { map, index, graph, free }
    }

    pub fn kinematics(&self) -> Kinematics<'_> {
        Kinematics::new(&self.index, DEFAULT_SAFETY_MARGIN)
    }

    /// The expert's demonstration from `start` to `goal` on this map, with
    /// the geodesic heuristic for that goal. For one route per goal; callers
    /// that plan many routes to one goal (takeover, perturb) build the
    /// `DistanceField` once and call `expert::plan` themselves.
    pub fn plan_demonstration(&self, start: Pose, goal: [f64; 3], params: &ExpertParams) -> Result<ExpertPlan, PlanError> {
        let field = DistanceField::to_goal(&self.free, [goal[0], goal[1]]);
        plan(&self.kinematics(), start, goal, Some(&field), params)
    }
}

/// A 64-bit mix (splitmix64): independent streams from (seed, split, index).
pub fn stream_seed(seed: u64, tag: u64, index: u64) -> u64 {
    let mut z = seed ^ tag.rotate_left(17) ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Where an expert route went, for the instruction generator.
pub struct RouteSketch<'a> {
    pub ctx: &'a MapContext,
    pub plan: &'a ExpertPlan,
    pub goal: [f64; 3],
    /// Graph nodes of the route, the start intersection first.
    pub nodes: Vec<usize>,
}

/// Try to build candidate `index` of `split` at the given intersection node.
/// Returns `None` when the candidate is filtered out.
#[allow(clippy::too_many_arguments)]
pub fn sample_candidate(
    ctx: &MapContext,
    split: Split,
    seed: u64,
    index: u64,
    intersection_id: usize,
    node: usize,
    sampling: &SamplingParams,
    expert: &ExpertParams,
) -> Option<(Episode, ExpertPlan)> {
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, split.tag(), index));
    let g = &ctx.graph;
    let n = g.nodes.get(node)?;
    if n.edges.len() < 3 {
        return None;
    }
    let approach = n.edges[rng.random_range(0..n.edges.len())];
    let dir = g.branch_direction(node, approach, 20.0);
    let yaw = dir[1].atan2(dir[0]);
    let altitude = rng.random_range(sampling.altitude[0]..=sampling.altitude[1]);
    let r = sampling.start_jitter * rng.random_range(0.0f64..1.0).sqrt();
    let a = rng.random_range(0.0..std::f64::consts::TAU);
    let start_pos = [n.position[0] + r * a.cos(), n.position[1] + r * a.sin(), altitude];
    let start = Pose::new(start_pos, yaw);
    // Keep a little more than the margin at the start, so the first moves are free.
    if ctx.index.segment_collides(start_pos, start_pos, DEFAULT_SAFETY_MARGIN + 1.0) {
        return None;
    }

    // Route on the graph, leaving by another branch than the one we look down.
    let dist = g.dijkstra(node, |e| e != approach);
    let targets: Vec<usize> = (0..g.nodes.len())
        .filter(|&m| m != node && dist[m].0 >= sampling.min_route && dist[m].0 <= sampling.max_route - 30.0)
        .collect();
    if targets.is_empty() {
        return None;
    }
    let target = targets[rng.random_range(0..targets.len())];
    let mut route = vec![target];
    let mut last_edge = None;
    let mut cur = target;
    while let Some((prev, e)) = dist[cur].1 {
        if last_edge.is_none() {
            last_edge = Some(e);
        }
        route.push(prev);
        cur = prev;
    }
    route.reverse();
    let last_edge = last_edge?;
    let poly = g.edges[last_edge].polyline_from(target);
    let len = g.edges[last_edge].length;
    let before = rng.random_range(sampling.goal_before_end[0]..=sampling.goal_before_end[1]).min(len / 2.0);
    let p = point_along(&poly, before);
    let goal = [p[0], p[1], altitude];
    if ctx.index.segment_collides(goal, goal, DEFAULT_SAFETY_MARGIN + 1.0) {
        return None;
    }

    let plan = ctx.plan_demonstration(start, goal, expert).ok()?;
    let turns = plan.actions.iter().filter(|a| matches!(a, Primitive::TurnLeft30 | Primitive::TurnRight30)).count();
    if plan.length < sampling.min_route
        || plan.length > sampling.max_route
        || plan.actions.len() > sampling.max_expert_steps
        || (turns as f64) * 30.0 < sampling.min_turn_degrees
    {
        return None;
    }
    let sketch = RouteSketch { ctx, plan: &plan, goal, nodes: route };
    let (instruction, instruction_phrases) = instructions::generate(&sketch, &mut rng);
    let episode = Episode {
        id: format!("{}-{:05}", split.name(), index),
        split,
        map: ctx.map.name.clone(),
        intersection: intersection_id,
        candidate: index,
        start,
        goal,
        instruction,
        instruction_phrases,
        expert_actions: plan.actions.clone(),
        expert_length: plan.length,
    };
    Some((episode, plan))
}
