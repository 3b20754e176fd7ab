//! The A* expert: the demonstration for every episode, and the L of SPL.
//!
//! Search space: the lattice of poses reachable from the start pose with the
//! primitives (headings are the start yaw plus multiples of 30 degrees). Edges:
//! the motion primitives, each collision-checked with the same [`Kinematics`] the
//! evaluation uses, so a replayed demonstration can never collide. Cost: metres
//! flown, plus a small per-action tie-break, so turns (0 m) are counted and, among
//! equally long routes, the one with fewer actions wins (one 9 m step rather than
//! three 3 m steps). The search stops at the first pose within the goal tolerance
//! and appends Stop.
//!
//! Positions on the lattice are not on a grid (30 degree headings give irrational
//! offsets), so duplicates are detected per (1 m cell, altitude level, heading);
//! the positions themselves stay exact, which keeps replay bit-identical.
//!
//! Speed comes from the heuristic: the geodesic distance to the goal through the
//! free space at flight altitude ([`DistanceField`]), computed by Dijkstra on a
//! 2 m raster, which leads the search around street corners instead of flooding
//! every street whose straight-line distance looks promising. It is discounted
//! slightly (raster paths are a few percent longer than straight ones), so the
//! search stays near-optimal.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use worldfly_proto::action::Primitive;

use crate::pose::Pose;
use crate::skeleton::Grid;
use crate::corridor::RouteCorridor;
use crate::uav::{apply, CollisionWorld, Kinematics, StepOutcome};

/// Planner settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ExpertParams {
    /// The expert stops at the first pose this close (3D) to the goal. Well inside
    /// the 12 m success radius, so a replay always succeeds.
    pub goal_tolerance: f64,
    /// Duplicate-detection cell size in the ground plane, metres.
    pub cell: f64,
    /// Cost added per action (metres); breaks ties towards fewer actions (one 9 m
    /// step over three 3 m steps) and counts turns, which fly no distance.
    pub tie_break: f64,
    /// Planning cost per metre of sideways (and vertical) flight relative to
    /// forward flight. Above 1 so the demonstration looks where it flies: a
    /// sideways move is as long as a forward one, and without a penalty the
    /// search happily crabs 100 m along a street with the camera on a wall.
    /// The reported length stays the true metres flown.
    pub sideways_cost: f64,
    /// Planning cost per metre flown at a heading off the start street's
    /// axes (not a multiple of 90 degrees from the start yaw, which looks
    /// down a street; the city's streets run roughly north-south and
    /// east-west). 1, the benchmark's expert: the shortest route, which cuts
    /// corners diagonally (about 30 % of the forward moves of the train split
    /// are flown 30 or 60 degrees off the street, and its start turns are 60
    /// degrees for a left turn and 150 for a U-turn), so where it turns
    /// depends on metres the 64 x 64 view can hardly show. Above 1: a
    /// demonstration that turns onto the street's axis before it flies, for
    /// training data only (`sim-client datagen --off-axis-cost`); the test
    /// splits' L of SPL always comes from 1. Must be at least 1 (the
    /// heuristic stays a lower bound). The reported length stays the true
    /// metres flown. Absent from serialised settings when 1, so the split
    /// caches' fingerprints are unchanged.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub off_axis_cost: f64,
    /// Give up after this many expansions (the episode is then discarded).
    pub max_expansions: usize,
    /// Whether Up/Down are edges. Episodes keep start and goal at one altitude;
    /// vertical moves could then only overfly low buildings, which would turn the
    /// canyon benchmark into a roof-top one, so they are off by default.
    pub allow_vertical: bool,
    /// Weight on the heuristic (weighted A*, f = g + w h). 1 is plain A*; a little
    /// above 1 cuts the expansions along wide streets by an order of magnitude,
    /// at a bounded (and in practice tiny) cost in route length.
    pub heuristic_weight: f64,
    /// Altitude band for vertical moves, metres (used when `allow_vertical`).
    pub min_altitude: f64,
    pub max_altitude: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        ExpertParams {
            goal_tolerance: 3.0,
            cell: 1.0,
            tie_break: 0.1,
            sideways_cost: 1.5,
            off_axis_cost: 1.0,
            max_expansions: 400_000,
            allow_vertical: false,
            heuristic_weight: 1.2,
            min_altitude: 3.0,
            max_altitude: 60.0,
        }
    }
}

/// Whether a lattice heading is off the start street's axes: not a
/// multiple of 90 degrees from the start yaw (lattice headings are the start
/// yaw plus k x 30 degrees). What [`ExpertParams::off_axis_cost`] charges.
pub fn off_axis(start_yaw: f64, yaw: f64) -> bool {
    ((yaw - start_yaw) / (std::f64::consts::PI / 6.0)).round().rem_euclid(3.0) != 0.0
}

fn one() -> f64 {
    1.0
}

fn is_one(v: &f64) -> bool {
    *v == 1.0
}

/// A demonstration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertPlan {
    /// The primitives, ending with Stop.
    pub actions: Vec<Primitive>,
    /// Pose before each action (so `poses[0]` is the start, `poses.len() == actions.len()`).
    pub poses: Vec<Pose>,
    /// Metres flown (the L of SPL).
    pub length: f64,
    /// Search statistics.
    pub expansions: usize,
    pub planning_ms: f64,
}

/// Why no demonstration was found.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("the start pose {0:?} is already in collision")]
    StartInCollision([f64; 3]),
    #[error("no collision-free route to the goal {goal:?} within {expansions} expansions")]
    NoRoute { goal: [f64; 3], expansions: usize },
}

/// Free cells of the flight level: `true` where a UAV at `altitude` keeps the
/// clearance. Checked at cell centres with a margin reduced by half a cell
/// diagonal, so the raster errs on the free side (the field stays a lower bound).
pub fn flight_free_space(world: &dyn CollisionWorld, min: [f64; 2], max: [f64; 2], altitude: f64, margin: f64, resolution: f64) -> Grid {
    let mut g = Grid::empty(min, max, resolution);
    let m = (margin - resolution * std::f64::consts::FRAC_1_SQRT_2).max(0.0);
    for j in 0..g.height {
        for i in 0..g.width {
            let c = g.center(i, j);
            let p = [c[0], c[1], altitude];
            let free = !world.segment_collides(p, p, m);
            g.set(i, j, free);
        }
    }
    g
}

/// Geodesic distance to one goal through a free-space raster (16-neighbour
/// Dijkstra: errors of a few percent against straight lines).
#[derive(Debug, Clone)]
pub struct DistanceField {
    grid: Grid,
    dist: Vec<f32>,
}

impl DistanceField {
    pub fn to_goal(free: &Grid, goal: [f64; 2]) -> Self {
        let (w, h) = (free.width, free.height);
        let mut dist = vec![f32::INFINITY; w * h];
        let mut heap = BinaryHeap::new();
        // Seed the goal cell (even if the raster thinks it occupied).
        if let Some((i, j)) = free.cell_of(goal) {
            let c = free.center(i, j);
            let d0 = ((c[0] - goal[0]).powi(2) + (c[1] - goal[1]).powi(2)).sqrt() as f32;
            dist[j * w + i] = d0;
            heap.push(HeapItem(d0 as f64, j * w + i));
        }
        const STEPS: [(i64, i64); 16] = [
            (1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1),
            (2, 1), (2, -1), (-2, 1), (-2, -1), (1, 2), (1, -2), (-1, 2), (-1, -2),
        ];
        let r = free.resolution;
        while let Some(HeapItem(d, k)) = heap.pop() {
            if d as f32 > dist[k] {
                continue;
            }
            let (i, j) = ((k % w) as i64, (k / w) as i64);
            for (di, dj) in STEPS {
                let (ni, nj) = (i + di, j + dj);
                if !free.get_signed(ni, nj) {
                    continue;
                }
                // Knight moves also need the two cells they cut through.
                if di.abs() == 2 && !(free.get_signed(i + di / 2, j) && free.get_signed(i + di / 2, j + dj)) {
                    continue;
                }
                if dj.abs() == 2 && !(free.get_signed(i, j + dj / 2) && free.get_signed(i + di, j + dj / 2)) {
                    continue;
                }
                if di.abs() == 1 && dj.abs() == 1 && !(free.get_signed(i + di, j) || free.get_signed(i, j + dj)) {
                    continue;
                }
                let nd = d + r * ((di * di + dj * dj) as f64).sqrt();
                let nk = nj as usize * w + ni as usize;
                if (nd as f32) < dist[nk] {
                    dist[nk] = nd as f32;
                    heap.push(HeapItem(nd, nk));
                }
            }
        }
        DistanceField { grid: free.clone(), dist }
    }

    /// Geodesic distance estimate from a point (infinite in unreachable cells,
    /// `None` outside the raster).
    pub fn at(&self, p: [f64; 2]) -> Option<f64> {
        self.grid.cell_of(p).map(|(i, j)| self.dist[j * self.grid.width + i] as f64)
    }
}

#[derive(PartialEq)]
struct HeapItem(f64, usize);
impl Eq for HeapItem {}
impl PartialOrd for HeapItem {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for HeapItem {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then_with(|| o.1.cmp(&self.1))
    }
}

/// Euclidean distance between two points, metres.
pub(crate) fn dist3(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Discount on the raster distance: 16-neighbour paths overestimate straight
/// lines by up to ~2.7%, and the goal cell is up to a cell away.
const FIELD_DISCOUNT: f64 = 0.98;

struct SearchNode {
    pose: Pose,
    parent: u32,
    action: Primitive,
    g: f64,
    length: f64,
}

/// Plan a demonstration from `start` to `goal`. `field` (optional) is the
/// geodesic heuristic for this goal at the flight altitude. The street axes
/// that [`ExpertParams::off_axis_cost`] charges against are the start yaw's.
pub fn plan(
    kin: &Kinematics<'_>,
    start: Pose,
    goal: [f64; 3],
    field: Option<&DistanceField>,
    params: &ExpertParams,
) -> Result<ExpertPlan, PlanError> {
    plan_steered(kin, start, goal, field, params, &Steering::from_start(start))
}

/// What steers an expert that takes over mid-flight (takeover and perturbed
/// episodes), besides its cost parameters.
#[derive(Debug, Clone, Copy)]
pub struct Steering<'a> {
    /// The street axes: flight at a heading off `axis_yaw` plus multiples of
    /// 90 degrees costs [`ExpertParams::off_axis_cost`] per metre. From a
    /// pose whose yaw may itself be off the streets, the episode's start yaw,
    /// which looks down a street; with the benchmark's cost of 1 the axes
    /// change nothing.
    pub axis_yaw: f64,
    /// The instructed route to return to and follow (see
    /// [`crate::corridor`]); `None` plans the shortest flight to the goal.
    pub corridor: Option<&'a RouteCorridor>,
}

impl Steering<'_> {
    /// A demonstration's own steering: the start's axes, no corridor.
    pub fn from_start(start: Pose) -> Self {
        Steering { axis_yaw: start.yaw, corridor: None }
    }
}

/// [`plan`] steered by `steering` (the street axes given, and optionally a
/// corridor around the instructed route whose outside costs more per metre).
pub fn plan_steered(
    kin: &Kinematics<'_>,
    start: Pose,
    goal: [f64; 3],
    field: Option<&DistanceField>,
    params: &ExpertParams,
    steering: &Steering<'_>,
) -> Result<ExpertPlan, PlanError> {
    let axis_yaw = steering.axis_yaw;
    let t0 = Instant::now();
    if kin.motion_collides(start.position, start.position) {
        return Err(PlanError::StartInCollision(start.position));
    }
    let tol = params.goal_tolerance;
    let heuristic = |p: [f64; 3]| -> f64 {
        let straight = dist3(p, goal) - tol;
        let geodesic = field
            .and_then(|f| f.at([p[0], p[1]]).map(|d| FIELD_DISCOUNT * d - tol - 2.0 * f.grid.resolution))
            .unwrap_or(0.0);
        straight.max(geodesic).max(0.0)
    };
    let step_heading = std::f64::consts::PI / 6.0;
    let key = |pose: &Pose| -> (i64, i64, i64, i64) {
        let h = ((pose.yaw - start.yaw) / step_heading).round() as i64;
        (
            (pose.position[0] / params.cell).floor() as i64,
            (pose.position[1] / params.cell).floor() as i64,
            (pose.position[2] / 3.0).round() as i64,
            h.rem_euclid(12),
        )
    };
    let mut edges: Vec<Primitive> = vec![
        Primitive::Forward9m,
        Primitive::Forward6m,
        Primitive::Forward3m,
        Primitive::TurnLeft30,
        Primitive::TurnRight30,
        Primitive::Left3m,
        Primitive::Right3m,
    ];
    if params.allow_vertical {
        edges.push(Primitive::Up3m);
        edges.push(Primitive::Down3m);
    }

    let mut nodes: Vec<SearchNode> = vec![SearchNode { pose: start, parent: u32::MAX, action: Primitive::Stop, g: 0.0, length: 0.0 }];
    let mut best: HashMap<(i64, i64, i64, i64), f64> = HashMap::new();
    best.insert(key(&start), 0.0);
    let mut open = BinaryHeap::new();
    open.push(HeapItem(params.heuristic_weight * heuristic(start.position), 0));
    let mut expansions = 0usize;
    while let Some(HeapItem(_, k)) = open.pop() {
        let (pose, g) = (nodes[k].pose, nodes[k].g);
        if best.get(&key(&pose)).is_some_and(|&b| g > b) {
            continue;
        }
        if dist3(pose.position, goal) <= tol {
            return Ok(reconstruct(&nodes, k, expansions, t0));
        }
        expansions += 1;
        if expansions > params.max_expansions {
            break;
        }
        for &a in &edges {
            let next = match a {
                Primitive::TurnLeft30 | Primitive::TurnRight30 => apply(pose, a),
                _ => {
                    let cand = apply(pose, a);
                    if params.allow_vertical && (cand.position[2] < params.min_altitude || cand.position[2] > params.max_altitude) {
                        continue;
                    }
                    match kin.step(pose, a) {
                        StepOutcome::Moved(p) => p,
                        _ => continue,
                    }
                }
            };
            let step_len = dist3(pose.position, next.position);
            let sideways = match a {
                Primitive::Left3m | Primitive::Right3m | Primitive::Up3m | Primitive::Down3m => params.sideways_cost,
                _ => 1.0,
            };
            let factor = if off_axis(axis_yaw, pose.yaw) { sideways * params.off_axis_cost } else { sideways };
            let factor = factor * steering.corridor.map_or(1.0, |c| c.factor(next.position));
            let ng = g + factor * step_len + params.tie_break;
            let kk = key(&next);
            if best.get(&kk).is_some_and(|&b| b <= ng) {
                continue;
            }
            best.insert(kk, ng);
            nodes.push(SearchNode { pose: next, parent: k as u32, action: a, g: ng, length: nodes[k].length + step_len });
            open.push(HeapItem(ng + params.heuristic_weight * heuristic(next.position), nodes.len() - 1));
        }
    }
    Err(PlanError::NoRoute { goal, expansions })
}

fn reconstruct(nodes: &[SearchNode], goal_node: usize, expansions: usize, t0: Instant) -> ExpertPlan {
    let mut actions = vec![Primitive::Stop];
    let mut poses = vec![nodes[goal_node].pose];
    let mut k = goal_node;
    while nodes[k].parent != u32::MAX {
        actions.push(nodes[k].action);
        k = nodes[k].parent as usize;
        poses.push(nodes[k].pose);
    }
    actions.reverse();
    poses.reverse();
    ExpertPlan {
        actions,
        poses,
        length: nodes[goal_node].length,
        expansions,
        planning_ms: t0.elapsed().as_secs_f64() * 1e3,
    }
}

/// Metres a plan flies at a heading off the start's axes, and in all,
/// replayed from `start` (a test aid: the expert's and the replanning tests
/// measure how well a demonstration keeps to the streets).
#[cfg(test)]
pub(crate) fn off_axis_metres(kin: &Kinematics<'_>, start: Pose, actions: &[Primitive]) -> (f64, f64) {
    off_axis_metres_from(kin, start, start.yaw, actions)
}

/// [`off_axis_metres`] against the axes of `axis_yaw` (a test aid).
#[cfg(test)]
pub(crate) fn off_axis_metres_from(kin: &Kinematics<'_>, start: Pose, axis_yaw: f64, actions: &[Primitive]) -> (f64, f64) {
    let (mut pose, mut off, mut all) = (start, 0.0, 0.0);
    for &a in actions {
        if let StepOutcome::Moved(p) = kin.step(pose, a) {
            let d = dist3(pose.position, p.position);
            all += d;
            if off_axis(axis_yaw, pose.yaw) {
                off += d;
            }
            pose = p;
        }
    }
    (off, all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::path_length;
    use crate::uav::testworld::Boxes;

    /// An L-shaped canyon: a street east along y = 0, then north along x = 60.
    /// Solid blocks fill everything else in the 100 x 100 m area.
    fn l_canyon() -> Boxes {
        Boxes(vec![
            [-20.0, 8.0, 52.0, 100.0, 40.0],   // north-west block, above the east street
            [-20.0, -30.0, 120.0, -8.0, 40.0], // south of the east street
            [68.0, -8.0, 120.0, 100.0, 40.0],  // east of the north street
        ])
    }

    /// The geodesic field of `goal` in the L-shaped canyon at 10 m.
    fn l_canyon_field(world: &Boxes, goal: [f64; 3]) -> DistanceField {
        let free = flight_free_space(world, [-20.0, -30.0], [120.0, 100.0], 10.0, 1.0, 2.0);
        DistanceField::to_goal(&free, [goal[0], goal[1]])
    }

    fn replay(kin: &Kinematics<'_>, start: Pose, actions: &[Primitive]) -> Vec<[f64; 3]> {
        let mut pose = start;
        let mut ps = vec![pose.position];
        for &a in actions {
            match kin.step(pose, a) {
                StepOutcome::Moved(p) => {
                    pose = p;
                    ps.push(p.position);
                }
                StepOutcome::Stopped => break,
                StepOutcome::Collided => panic!("replay collided at {a}"),
            }
        }
        ps
    }

    #[test]
    fn plans_around_a_corner_and_replays_without_collision() {
        let world = l_canyon();
        let kin = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        let goal = [60.0, 80.0, 10.0];
        let field = l_canyon_field(&world, goal);
        // Plain A* (weight 1) for the optimality claims below.
        let exact = ExpertParams { heuristic_weight: 1.0, ..ExpertParams::default() };
        let plan = plan(&kin, start, goal, Some(&field), &exact).unwrap();
        assert_eq!(plan.actions.last(), Some(&Primitive::Stop));
        assert_eq!(plan.poses.len(), plan.actions.len());
        let ps = replay(&kin, start, &plan.actions);
        let end = *ps.last().unwrap();
        assert!(dist3(end, goal) <= 3.0, "{end:?}");
        assert!((path_length(&ps) - plan.length).abs() < 1e-9);
        // The shortest route is about 60 + 80 = 140 m along the L (minus the
        // tolerance, plus a little lattice slack).
        assert!(plan.length > 125.0 && plan.length < 150.0, "{}", plan.length);
        // It turns left (north) by 90 degrees in total.
        let left = plan.actions.iter().filter(|a| **a == Primitive::TurnLeft30).count() as i64;
        let right = plan.actions.iter().filter(|a| **a == Primitive::TurnRight30).count() as i64;
        assert_eq!(left - right, 3);
        // Long straight stretches use the 9 m step.
        assert!(plan.actions.iter().filter(|a| **a == Primitive::Forward9m).count() >= 10);
    }

    #[test]
    fn an_off_axis_cost_turns_onto_the_street_before_flying() {
        let world = l_canyon();
        let kin = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        let goal = [60.0, 80.0, 10.0];
        let field = l_canyon_field(&world, goal);
        let shortest = plan(&kin, start, goal, Some(&field), &ExpertParams::default()).unwrap();
        let aligned_params = ExpertParams { off_axis_cost: 3.0, ..ExpertParams::default() };
        let aligned = plan(&kin, start, goal, Some(&field), &aligned_params).unwrap();
        // The shortest route cuts the corner diagonally; the aligned one
        // flies (almost) only along the two streets and is a little longer.
        let (cut, straight) = (off_axis_metres(&kin, start, &shortest.actions).0, off_axis_metres(&kin, start, &aligned.actions).0);
        assert!(cut >= 9.0, "the shortest route flies {cut} m off the axes");
        assert!(straight < cut / 3.0, "aligned: {straight} m off the axes, shortest: {cut} m");
        assert!(aligned.length >= shortest.length - 1e-9, "{} < {}", aligned.length, shortest.length);
        let ps = replay(&kin, start, &aligned.actions);
        assert!(dist3(*ps.last().unwrap(), goal) <= 3.0);
        assert!((path_length(&ps) - aligned.length).abs() < 1e-9, "the length is the true metres flown");
        // The benchmark's setting is not serialised, so split caches keep their fingerprints.
        let json = serde_json::to_value(ExpertParams::default()).unwrap();
        assert!(json.get("off_axis_cost").is_none(), "{json}");
        let back: ExpertParams = serde_json::from_value(json).unwrap();
        assert_eq!(back, ExpertParams::default());
        assert_eq!(serde_json::to_value(aligned_params).unwrap()["off_axis_cost"], 3.0);
    }

    /// An expert taking over from a pose yawed 30 degrees off the street
    /// keeps to the street's axes when given them; charged against its own
    /// (wrong) yaw it flies the streets as if they were off-axis.
    #[test]
    fn the_off_axis_cost_is_charged_against_the_given_street_axes() {
        let world = l_canyon();
        let kin = Kinematics::new(&world, 1.0);
        let skewed = Pose::new([0.0, 0.0, 10.0], std::f64::consts::PI / 6.0);
        let goal = [60.0, 80.0, 10.0];
        let field = l_canyon_field(&world, goal);
        let aligned = ExpertParams { off_axis_cost: 3.0, ..ExpertParams::default() };
        let streets = Steering { axis_yaw: 0.0, corridor: None };
        let on_streets = plan_steered(&kin, skewed, goal, Some(&field), &aligned, &streets).unwrap();
        let on_own_yaw = plan(&kin, skewed, goal, Some(&field), &aligned).unwrap();
        let (off_streets, all) = off_axis_metres_from(&kin, skewed, 0.0, &on_streets.actions);
        let (off_own, _) = off_axis_metres_from(&kin, skewed, 0.0, &on_own_yaw.actions);
        assert!(off_streets <= 0.1 * all, "{off_streets} of {all} m off the streets' axes");
        assert!(off_own > off_streets + 9.0, "against its own yaw: {off_own} m off the streets, against the streets': {off_streets} m");
        let ps = replay(&kin, skewed, &on_streets.actions);
        assert!(dist3(*ps.last().unwrap(), goal) <= 3.0);
        // At the benchmark's cost of 1 the axes change nothing.
        let d = ExpertParams::default();
        assert_eq!(plan_steered(&kin, skewed, goal, Some(&field), &d, &streets).unwrap().actions, plan(&kin, skewed, goal, Some(&field), &d).unwrap().actions);
    }

    /// A ring of streets around one block: from the south-west corner to the
    /// middle of the east street the shortest flight goes east then north
    /// (140 m); the route along the west and north streets (220 m) is only
    /// taken when a corridor around it makes leaving it dear.
    #[test]
    fn a_route_corridor_keeps_the_plan_on_the_instructed_route() {
        let world = Boxes(vec![
            [8.0, 8.0, 92.0, 72.0, 40.0],       // the block
            [-40.0, -40.0, 160.0, -8.0, 40.0],  // south of the south street
            [-40.0, 88.0, 160.0, 140.0, 40.0],  // north of the north street
            [-40.0, -8.0, -8.0, 88.0, 40.0],    // west of the west street
            [108.0, -8.0, 160.0, 88.0, 40.0],   // east of the east street
        ]);
        let kin = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        let goal = [100.0, 40.0, 10.0];
        let free = flight_free_space(&world, [-20.0, -20.0], [120.0, 100.0], 10.0, 1.0, 2.0);
        let field = DistanceField::to_goal(&free, [goal[0], goal[1]]);
        let params = ExpertParams::default();
        let reached_north = |actions: &[Primitive]| replay(&kin, start, actions).iter().map(|p| p[1]).fold(f64::MIN, f64::max);
        let shortest = plan(&kin, start, goal, Some(&field), &params).unwrap();
        assert!(reached_north(&shortest.actions) < 50.0, "the shortest flight takes the south and east streets");
        let route = RouteCorridor::new([[0.0, 0.0, 10.0], [0.0, 80.0, 10.0], [100.0, 80.0, 10.0], [100.0, 40.0, 10.0]], 3.0).unwrap();
        let steering = Steering { axis_yaw: 0.0, corridor: Some(&route) };
        let following = plan_steered(&kin, start, goal, Some(&field), &params, &steering).unwrap();
        let ps = replay(&kin, start, &following.actions);
        assert!(reached_north(&following.actions) > 70.0, "the corridor's route takes the north street");
        assert!(ps.iter().all(|&p| route.distance(p) <= crate::corridor::ROUTE_RADIUS_M), "it never leaves the corridor");
        assert!(dist3(*ps.last().unwrap(), goal) <= 3.0);
        assert!(following.length > shortest.length + 50.0, "{} vs {}", following.length, shortest.length);
        // Cost 1: the corridor changes nothing.
        let free_route = RouteCorridor::new([[0.0, 0.0, 10.0], [0.0, 80.0, 10.0], [100.0, 80.0, 10.0], [100.0, 40.0, 10.0]], 1.0).unwrap();
        let unsteered = plan_steered(&kin, start, goal, Some(&field), &params, &Steering { axis_yaw: 0.0, corridor: Some(&free_route) }).unwrap();
        assert_eq!(unsteered.actions, shortest.actions);
    }

    #[test]
    fn without_the_field_it_still_finds_the_route() {
        let world = l_canyon();
        let kin = Kinematics::new(&world, 1.0);
        let start = Pose::new([0.0, 0.0, 10.0], 0.0);
        let goal = [60.0, 40.0, 10.0];
        let plan = plan(&kin, start, goal, None, &ExpertParams::default()).unwrap();
        let ps = replay(&kin, start, &plan.actions);
        assert!(dist3(*ps.last().unwrap(), goal) <= 3.0);
    }

    #[test]
    fn an_enclosed_goal_is_reported() {
        let world = Boxes(vec![[20.0, -10.0, 30.0, 10.0, 40.0]]);
        let kin = Kinematics::new(&world, 1.0);
        let params = ExpertParams { max_expansions: 2_000, ..ExpertParams::default() };
        let err = plan(&kin, Pose::new([0.0, 0.0, 10.0], 0.0), [25.0, 0.0, 10.0], None, &params).unwrap_err();
        assert!(matches!(err, PlanError::NoRoute { .. }), "{err}");
        let err = plan(&kin, Pose::new([25.0, 0.0, 10.0], 0.0), [0.0, 0.0, 10.0], None, &params).unwrap_err();
        assert!(matches!(err, PlanError::StartInCollision(_)));
    }
}
