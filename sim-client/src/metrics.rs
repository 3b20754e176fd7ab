//! Navigation metrics, each a small unit with one definition (habitat-lab style).
//!
//! Definitions follow `shared/reference/benchmark-conventions.md`: let `g` be the
//! goal, `p_0..p_T` the visited positions (collision-free ones only: on a
//! collision the UAV stays at the last safe position), `P` the agent's path
//! length, `L` the expert's path length and `r` the success radius.
//!
//! - NE = |p_T - g| (3D Euclidean)
//! - success S = [episode not ended by collision] * [|p_T - g| < r]. The paper
//!   counts an episode as a success when its final position is within r; a
//!   collision is a failure by our convention (the paper's simulator ignored them).
//! - OSR = [min_i |p_i - g| < r]
//! - SPL = S * L / max(L, P) (habitat's clamped form, so it never exceeds 1)
//! - goal progress = |p_0 - g| - |p_T - g| (metres gained towards the goal;
//!   negative when the episode ends farther away than it started). Not in the
//!   paper: with SR near 0, NE alone cannot tell a policy that heads the right
//!   way and stops short from one that flies off, and this can.
//!
//! Each per-episode unit is a pure function, so it can be tested against a
//! hand-computed case; [`Summary`] aggregates recorded episodes.

use serde::{Deserialize, Serialize};

use crate::imagination::QualityMean;
use crate::uncertainty::RunIntervals;

/// Success radius of the WorldFly paper (OpenFly and AerialVLN use 20 m).
pub const DEFAULT_SUCCESS_RADIUS: f64 = 12.0;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndedBy {
    /// The policy chose Stop.
    Stop,
    /// The policy's vector matched no row of the action table; executed as Stop,
    /// recorded separately so it is never a silent stop.
    InvalidAction,
    /// The motion segment came within the safety margin of a building or the ground.
    Collision,
    /// The step cap was reached.
    MaxSteps,
}

impl EndedBy {
    /// All reasons, in the order reports list them.
    pub const ALL: [EndedBy; 4] = [EndedBy::Stop, EndedBy::InvalidAction, EndedBy::Collision, EndedBy::MaxSteps];

    /// The snake_case name used in JSON files.
    pub fn name(self) -> &'static str {
        match self {
            EndedBy::Stop => "stop",
            EndedBy::InvalidAction => "invalid_action",
            EndedBy::Collision => "collision",
            EndedBy::MaxSteps => "max_steps",
        }
    }
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// NE: distance from the final position to the goal. An empty trajectory has no
/// final position; it is reported as infinitely far (never happens in the loop,
/// which always records the start).
pub fn navigation_error(positions: &[[f64; 3]], goal: [f64; 3]) -> f64 {
    positions.last().map_or(f64::INFINITY, |p| distance(*p, goal))
}

/// S: final position strictly inside the radius and the episode not ended by a collision.
pub fn success(positions: &[[f64; 3]], goal: [f64; 3], ended_by: EndedBy, radius: f64) -> bool {
    ended_by != EndedBy::Collision && navigation_error(positions, goal) < radius
}

/// OSR's per-episode term: some visited position was strictly inside the radius.
pub fn oracle_success(positions: &[[f64; 3]], goal: [f64; 3], radius: f64) -> bool {
    positions.iter().any(|p| distance(*p, goal) < radius)
}

/// Goal progress: how much closer to the goal the final position is than the
/// start (metres, negative when farther). 0 for an empty trajectory.
pub fn goal_progress(positions: &[[f64; 3]], goal: [f64; 3]) -> f64 {
    match (positions.first(), positions.last()) {
        (Some(start), Some(end)) => distance(*start, goal) - distance(*end, goal),
        _ => 0.0,
    }
}

/// P: sum of the distances between consecutive visited positions (turns add nothing).
pub fn path_length(positions: &[[f64; 3]]) -> f64 {
    positions.windows(2).map(|w| distance(w[0], w[1])).sum()
}

/// SPL's per-episode term, clamped: S * L / max(L, P). With L <= 0 (a goal at the
/// start) a success scores 1.
pub fn spl(success: bool, expert_length: f64, agent_length: f64) -> f64 {
    if !success {
        return 0.0;
    }
    let denominator = expert_length.max(agent_length);
    if denominator <= 0.0 {
        1.0
    } else {
        (expert_length.max(0.0) / denominator).clamp(0.0, 1.0)
    }
}

/// Consecutive duplicates removed (turns add a position without moving).
fn distinct_points(ps: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let mut out: Vec<[f64; 3]> = Vec::with_capacity(ps.len());
    for p in ps {
        if out.last() != Some(p) {
            out.push(*p);
        }
    }
    out
}

/// nDTW (VLN-CE): exp(-DTW(agent, reference) / (|reference| * r)), with DTW the
/// dynamic-time-warping sum of 3D distances; consecutive duplicate points are
/// dropped first. 1 for a path that retraces the reference, towards 0 as it
/// strays. `None` for an empty path or reference.
pub fn ndtw(agent: &[[f64; 3]], reference: &[[f64; 3]], radius: f64) -> Option<f64> {
    let (a, r) = (distinct_points(agent), distinct_points(reference));
    if a.is_empty() || r.is_empty() || radius <= 0.0 {
        return None;
    }
    let mut prev = vec![f64::INFINITY; r.len() + 1];
    prev[0] = 0.0;
    let mut cur = vec![f64::INFINITY; r.len() + 1];
    for p in &a {
        cur[0] = f64::INFINITY;
        for (j, q) in r.iter().enumerate() {
            let best = prev[j].min(prev[j + 1]).min(cur[j]);
            cur[j + 1] = distance(*p, *q) + best;
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    Some((-prev[r.len()] / (r.len() as f64 * radius)).exp())
}

/// How far a recorded goal or expert length may lie from another record's
/// (or a regenerated episode's) and still be the same episode. Episodes are
/// regenerated bit for bit, so this only absorbs printing round-off.
pub const SAME_EPISODE_TOLERANCE_M: f64 = 1e-6;

/// Two episodes under one id that are not the same episode: ids are
/// `easy-0003` whatever the `--seed`, so runs with another seed reuse them.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeDifference {
    /// `goal` or `expert_length`, the first that differs.
    pub field: &'static str,
    /// This record's value.
    pub recorded: String,
    /// The other episode's value.
    pub other: String,
}

/// One finished episode, as written to a line of `episodes.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Episode id within its split.
    pub id: String,
    pub success: bool,
    /// Oracle success (some visited position inside the radius).
    pub oracle_success: bool,
    /// NE in metres (3D).
    pub ne: f64,
    pub spl: f64,
    /// Actions executed, the final Stop included.
    pub steps: usize,
    /// P, metres.
    pub path_length: f64,
    /// L, metres (the A* expert's path length).
    pub expert_length: f64,
    pub ended_by: EndedBy,
    pub goal: [f64; 3],
    /// Visited collision-free positions, the start first.
    pub positions: Vec<[f64; 3]>,
    /// Yaw (radians) at each of `positions`, so the visited poses can be
    /// replayed (`sim-client takeover` forks the expert from them). Absent
    /// in files written before 19 Dec.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub yaws: Vec<f64>,
    /// nDTW against the expert's path, when the reference was given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ndtw: Option<f64>,
    /// Quality of the imagined future frames over the episode
    /// (`--imagination-metrics`): means over its compared frames, as the
    /// paper's video-quality table aggregates per trajectory. Absent in older
    /// files and other runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imagination: Option<QualityMean>,
}

/// The episodes' imagination [`QualityMean`]s averaged over the trajectories that
/// carry at least one compared frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImaginationSummary {
    pub psnr: f64,
    pub ssim: f64,
    /// Trajectories with at least one compared frame.
    pub episodes: usize,
    /// Imagined frames compared in all.
    pub frames: usize,
}

/// The model behind a `server:<model_id>` policy, as its server's Info
/// described it (run metadata: it cannot be recomputed from `episodes.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub model_id: String,
    pub model_sha256: String,
    pub preset: String,
    pub variant: String,
    pub device: String,
    pub server_version: String,
    /// Euler steps the run asked for (the server's default when not given).
    pub denoising_steps: u32,
    /// The server's action noise scale (sampler temperature; 1 = the
    /// paper's sampler). Runs recorded before it existed read as 1.
    #[serde(default = "unit_noise_scale")]
    pub action_noise_scale: f64,
    /// `[cache m, decay alpha]` when `--action-voting` executed the chunks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_voting: Option<(usize, f64)>,
    /// Sampled chunks per step when `--consensus N` (N > 1) picked the
    /// executed one ([`crate::consensus`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub consensus: Option<usize>,
}

/// The flags besides the split, `--seed`, the success radius and the
/// model's sampling ([`ModelInfo`]) that change a run's results, recorded
/// in `summary.json` so that `--resume` and `compare` can refuse to mix
/// runs made otherwise. Each is recorded by the runs it applies to (the
/// policy seed by the random and server policies, which read it) and is
/// absent from summaries written before it was: an absent one is not
/// compared, since nothing says what that run used.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// `--max-steps`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<usize>,
    /// `--policy-seed` (random and server policies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_seed: Option<u64>,
    /// `--imagination-metrics` (server policies).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imagination_metrics: Option<bool>,
    /// Where the instructions the policy read came from (server policies):
    /// `templates`, or `llm MODEL at ENDPOINT` (`--llm-endpoint`, `--llm-model`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub instructions: Option<String>,
    /// `--expert-start` ([`crate::eval::EvalConfig::expert_start`]). Unlike
    /// the others an absent value is known: runs before the flag existed
    /// flew their own start, so absent is `false` and is compared.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub expert_start: bool,
}

/// One setting two runs recorded differently: the flag, this side's value, the other's.
#[derive(Debug, Clone, PartialEq)]
pub struct SettingDifference {
    pub flag: &'static str,
    pub recorded: String,
    pub other: String,
}

impl RunSettings {
    pub fn is_empty(&self) -> bool {
        *self == RunSettings::default()
    }

    /// The settings recorded by both `self` and `other` that differ.
    pub fn differences(&self, other: &RunSettings) -> Vec<SettingDifference> {
        fn differ<T: PartialEq + std::fmt::Display>(flag: &'static str, a: &Option<T>, b: &Option<T>) -> Option<SettingDifference> {
            match (a, b) {
                (Some(a), Some(b)) if a != b => Some(SettingDifference { flag, recorded: a.to_string(), other: b.to_string() }),
                _ => None,
            }
        }
        [
            differ("--max-steps", &self.max_steps, &other.max_steps),
            differ("--policy-seed", &self.policy_seed, &other.policy_seed),
            differ("--imagination-metrics", &self.imagination_metrics, &other.imagination_metrics),
            differ("--llm-endpoint / --llm-model", &self.instructions, &other.instructions),
            differ("--expert-start", &Some(self.expert_start), &Some(other.expert_start)),
        ]
        .into_iter()
        .flatten()
        .collect()
    }
}

/// `", action noise scale 0.5"` when the sampler's temperature is not the
/// paper's 1, else nothing.
pub fn noise_scale_note(scale: f64) -> String {
    if scale == 1.0 {
        String::new()
    } else {
        format!(", action noise scale {scale}")
    }
}

fn unit_noise_scale() -> f64 {
    1.0
}

impl EpisodeRecord {
    /// Whether this record was flown on the episode with `goal` and
    /// `expert_length` (an [`Episode`](crate::episodes::Episode)'s, or
    /// another record's of the same id): `None` when it was, else the first
    /// field that differs.
    pub fn episode_difference(&self, goal: [f64; 3], expert_length: f64) -> Option<EpisodeDifference> {
        if (0..3).any(|k| (self.goal[k] - goal[k]).abs() > SAME_EPISODE_TOLERANCE_M) {
            return Some(EpisodeDifference { field: "goal", recorded: format!("{:?}", self.goal), other: format!("{goal:?}") });
        }
        if (self.expert_length - expert_length).abs() > SAME_EPISODE_TOLERANCE_M {
            return Some(EpisodeDifference {
                field: "expert_length",
                recorded: format!("{}", self.expert_length),
                other: format!("{expert_length}"),
            });
        }
        None
    }

    /// Score a finished trajectory with every per-episode unit.
    pub fn score(
        id: impl Into<String>,
        positions: Vec<[f64; 3]>,
        goal: [f64; 3],
        expert_length: f64,
        ended_by: EndedBy,
        steps: usize,
        radius: f64,
    ) -> Self {
        let ok = success(&positions, goal, ended_by, radius);
        let p = path_length(&positions);
        EpisodeRecord {
            id: id.into(),
            success: ok,
            oracle_success: oracle_success(&positions, goal, radius),
            ne: navigation_error(&positions, goal),
            spl: spl(ok, expert_length, p),
            steps,
            path_length: p,
            expert_length,
            ended_by,
            goal,
            positions,
            yaws: Vec::new(),
            ndtw: None,
            imagination: None,
        }
    }

    /// Add the yaw of every visited position (same length as `positions`).
    pub fn with_yaws(mut self, yaws: Vec<f64>) -> Self {
        debug_assert_eq!(yaws.len(), self.positions.len());
        self.yaws = yaws;
        self
    }

    /// Add nDTW against the expert's positions.
    pub fn with_ndtw(mut self, reference: &[[f64; 3]], radius: f64) -> Self {
        self.ndtw = ndtw(&self.positions, reference, radius);
        self
    }
}

/// Counts of episodes per end reason; every reason is always present.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct EndedByCounts {
    pub stop: usize,
    pub invalid_action: usize,
    pub collision: usize,
    pub max_steps: usize,
}

impl EndedByCounts {
    fn add(&mut self, reason: EndedBy) {
        match reason {
            EndedBy::Stop => self.stop += 1,
            EndedBy::InvalidAction => self.invalid_action += 1,
            EndedBy::Collision => self.collision += 1,
            EndedBy::MaxSteps => self.max_steps += 1,
        }
    }
}

/// Mean NE / SR / SPL of a group of episodes (one length third).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroupMetrics {
    pub episodes: usize,
    pub ne: f64,
    pub sr: f64,
    pub spl: f64,
}

impl GroupMetrics {
    fn of(records: &[&EpisodeRecord]) -> Self {
        let n = records.len();
        GroupMetrics {
            episodes: n,
            ne: mean(records.iter().map(|r| r.ne)),
            sr: mean(records.iter().map(|r| f64::from(u8::from(r.success)))),
            spl: mean(records.iter().map(|r| r.spl)),
        }
    }
}

/// The paper's path-length analysis: thirds by expert length.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ByLength {
    pub short: GroupMetrics,
    pub medium: GroupMetrics,
    pub long: GroupMetrics,
}

/// Mean of the values; 0 for none (a summary of zero episodes reports zeros, not NaN,
/// so that the JSON stays valid).
pub(crate) fn mean(values: impl IntoIterator<Item = f64>) -> f64 {
    let (sum, n) = values.into_iter().fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        0.0
    } else {
        sum / n as f64
    }
}

/// Split records into short / medium / long thirds by expert length (ties by id,
/// so the split is deterministic). Sizes are n/3, n/3 and the rest.
pub fn length_thirds(records: &[EpisodeRecord]) -> [Vec<&EpisodeRecord>; 3] {
    let mut sorted: Vec<&EpisodeRecord> = records.iter().collect();
    sorted.sort_by(|a, b| a.expert_length.total_cmp(&b.expert_length).then_with(|| a.id.cmp(&b.id)));
    let third = sorted.len() / 3;
    let long = sorted.split_off(2 * third);
    let medium = sorted.split_off(third);
    [sorted, medium, long]
}

/// `summary.json`: the aggregate over all recorded episodes. Rates are fractions in [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub split: String,
    /// `--seed` of the episode set (0, the canonical benchmark, in summaries
    /// written before 22 Dec, when every logged run used it; `compare` also
    /// checks the episodes' goals, so one that did not is still refused).
    #[serde(default)]
    pub episode_seed: u64,
    pub policy: String,
    pub episodes: usize,
    pub success_radius: f64,
    pub ne: f64,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub collision_rate: f64,
    pub mean_steps: f64,
    pub mean_path_length: f64,
    /// Mean [`goal_progress`] in metres (computed from the records'
    /// positions, so older `episodes.jsonl` files give it too; summaries
    /// written before the field existed read as 0).
    #[serde(default)]
    pub goal_progress: f64,
    /// Fraction of episodes whose final position is strictly closer to the
    /// goal than their start.
    #[serde(default)]
    pub closer_rate: f64,
    /// Mean nDTW over the episodes that carry one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ndtw: Option<f64>,
    pub ended_by: EndedByCounts,
    pub by_length: ByLength,
    /// Imagined-frame quality, over the episodes that carry a score.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imagination: Option<ImaginationSummary>,
    /// The served model, for `server:` policies.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelInfo>,
    /// The other settings that change the results (absent from summaries
    /// written before 27 Dec: then nothing of it is compared).
    #[serde(default, skip_serializing_if = "RunSettings::is_empty")]
    pub settings: RunSettings,
    /// 95 % intervals of NE / SR / OSR / SPL ([`crate::uncertainty`]);
    /// absent for zero episodes and in summaries written before 21 Dec, night.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intervals: Option<RunIntervals>,
}

impl Summary {
    /// Aggregate recorded episodes, with the 95 % intervals: the summary of a
    /// finished run. The result does not depend on the order of `records`
    /// (concurrent runs finish episodes out of order): floating-point sums are
    /// taken in episode-id order.
    pub fn from_records(split: &str, policy: &str, success_radius: f64, records: &[EpisodeRecord]) -> Self {
        Summary { intervals: RunIntervals::of(records), ..Summary::in_progress(split, policy, success_radius, records) }
    }

    /// [`Summary::from_records`] without the intervals: the summary an
    /// evaluation rewrites after every episode. The intervals bootstrap over
    /// all episodes so far, so recomputing them after each one would make a
    /// run quadratic in its episodes; they are computed once, at the end.
    pub fn in_progress(split: &str, policy: &str, success_radius: f64, records: &[EpisodeRecord]) -> Self {
        let [short, medium, long] = length_thirds(records);
        let mut records: Vec<&EpisodeRecord> = records.iter().collect();
        records.sort_by(|a, b| a.id.cmp(&b.id));
        let mut ended_by = EndedByCounts::default();
        for r in &records {
            ended_by.add(r.ended_by);
        }
        let rate = |f: fn(&EpisodeRecord) -> bool| mean(records.iter().map(|r| f64::from(u8::from(f(r)))));
        Summary {
            split: split.to_string(),
            episode_seed: crate::splits::CANONICAL_SEED,
            policy: policy.to_string(),
            episodes: records.len(),
            success_radius,
            ne: mean(records.iter().map(|r| r.ne)),
            sr: rate(|r| r.success),
            osr: rate(|r| r.oracle_success),
            spl: mean(records.iter().map(|r| r.spl)),
            collision_rate: rate(|r| r.ended_by == EndedBy::Collision),
            mean_steps: mean(records.iter().map(|r| r.steps as f64)),
            mean_path_length: mean(records.iter().map(|r| r.path_length)),
            goal_progress: mean(records.iter().map(|r| goal_progress(&r.positions, r.goal))),
            closer_rate: rate(|r| goal_progress(&r.positions, r.goal) > 0.0),
            ndtw: {
                let v: Vec<f64> = records.iter().filter_map(|r| r.ndtw).collect();
                (!v.is_empty()).then(|| mean(v.into_iter()))
            },
            ended_by,
            by_length: ByLength {
                short: GroupMetrics::of(&short),
                medium: GroupMetrics::of(&medium),
                long: GroupMetrics::of(&long),
            },
            imagination: {
                let v: Vec<&QualityMean> = records.iter().filter_map(|r| r.imagination.as_ref()).filter(|i| i.frames > 0).collect();
                (!v.is_empty()).then(|| ImaginationSummary {
                    psnr: mean(v.iter().map(|i| i.psnr_db)),
                    ssim: mean(v.iter().map(|i| i.ssim)),
                    episodes: v.len(),
                    frames: v.iter().map(|i| i.frames).sum(),
                })
            },
            model: None,
            settings: RunSettings::default(),
            intervals: None,
        }
    }

    /// A table in the layout of the paper's Table 1 (NE in metres, rates in percent),
    /// followed by the path-length breakdown.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let seed = match self.episode_seed {
            crate::splits::CANONICAL_SEED => String::new(),
            other => format!(" (episode seed {other})"),
        };
        s.push_str(&format!(
            "split {}{seed} | policy {} | {} episodes | success radius {} m\n",
            self.split, self.policy, self.episodes, self.success_radius
        ));
        if self.settings.expert_start {
            s.push_str("--expert-start: the A* expert flew each start turn (a diagnosis, not the benchmark)\n");
        }
        s.push_str("  NE (m)   SR (%)  OSR (%)  SPL (%)  Coll (%)  Steps\n");
        s.push_str(&format!(
            "{:8.2} {:8.1} {:8.1} {:8.2} {:9.1} {:6.1}\n",
            self.ne,
            100.0 * self.sr,
            100.0 * self.osr,
            100.0 * self.spl,
            100.0 * self.collision_rate,
            self.mean_steps
        ));
        if let Some(i) = &self.intervals {
            s.push_str(&i.line());
        }
        s.push_str(&format!(
            "ended by: stop {}, invalid_action {}, collision {}, max_steps {}\n",
            self.ended_by.stop, self.ended_by.invalid_action, self.ended_by.collision, self.ended_by.max_steps
        ));
        s.push_str(&format!(
            "goal progress {:+.1} m (start distance minus NE); {:.1} % of episodes end closer to the goal than they started\n",
            self.goal_progress,
            100.0 * self.closer_rate
        ));
        if let Some(n) = self.ndtw {
            s.push_str(&format!("nDTW (%) {:.1}\n", 100.0 * n));
        }
        if let Some(i) = &self.imagination {
            s.push_str(&format!(
                "imagination: PSNR {:.2} dB, SSIM {:.4} (per-trajectory means over {} episodes, {} frames)\n",
                i.psnr, i.ssim, i.episodes, i.frames
            ));
        }
        if let Some(m) = &self.model {
            s.push_str(&format!(
                "model {} ({} {}, {}, server {}, {} denoising steps{}{}{})\n",
                m.model_id,
                m.preset,
                m.variant,
                m.device,
                m.server_version,
                m.denoising_steps,
                noise_scale_note(m.action_noise_scale),
                m.action_voting.map(|(c, d)| format!(", action voting m={c} alpha={d}")).unwrap_or_default(),
                m.consensus.map(|n| format!(", consensus of {n} samples")).unwrap_or_default()
            ));
        }
        s.push_str("length   episodes   NE (m)   SR (%)  SPL (%)\n");
        for (name, g) in [("short", &self.by_length.short), ("medium", &self.by_length.medium), ("long", &self.by_length.long)] {
            s.push_str(&format!("{:<8} {:8} {:8.2} {:8.1} {:8.2}\n", name, g.episodes, g.ne, 100.0 * g.sr, 100.0 * g.spl));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: [f64; 3] = [10.0, 0.0, 10.0];

    #[test]
    fn model_info_from_before_the_noise_scale_field_reads_as_the_papers_sampler() {
        let old = r#"{"model_id":"m","model_sha256":"ab","preset":"small","variant":"worldfly","device":"cpu","server_version":"0.1.0","denoising_steps":10}"#;
        let m: ModelInfo = serde_json::from_str(old).unwrap();
        assert_eq!(m.action_noise_scale, 1.0);
        assert_eq!(noise_scale_note(m.action_noise_scale), "");
        assert_eq!(noise_scale_note(0.5), ", action noise scale 0.5");
    }

    #[test]
    fn navigation_error_is_3d() {
        // Final position 3 m east and 4 m up of the goal's ground projection offset.
        let ps = [[0.0, 0.0, 10.0], [13.0, 0.0, 14.0]];
        assert!((navigation_error(&ps, G) - 5.0).abs() < 1e-12);
        assert_eq!(navigation_error(&[], G), f64::INFINITY);
    }

    #[test]
    fn success_is_strictly_inside_and_not_a_collision() {
        let inside = [[0.0, 0.0, 10.0], [10.0, 11.9, 10.0]];
        let on_edge = [[0.0, 0.0, 10.0], [10.0, 12.0, 10.0]];
        assert!(success(&inside, G, EndedBy::Stop, 12.0));
        assert!(success(&inside, G, EndedBy::MaxSteps, 12.0), "the paper scores the final position");
        assert!(success(&inside, G, EndedBy::InvalidAction, 12.0), "an invalid vector executes Stop");
        assert!(!success(&inside, G, EndedBy::Collision, 12.0));
        assert!(!success(&on_edge, G, EndedBy::Stop, 12.0));
        assert!(success(&on_edge, G, EndedBy::Stop, 20.0), "the radius is a parameter");
    }

    #[test]
    fn oracle_success_looks_at_every_position() {
        let passed_by = [[0.0, 0.0, 10.0], [10.0, 1.0, 10.0], [40.0, 0.0, 10.0]];
        assert!(oracle_success(&passed_by, G, 12.0));
        assert!(!success(&passed_by, G, EndedBy::Stop, 12.0));
        assert!(!oracle_success(&[[40.0, 0.0, 10.0]], G, 12.0));
    }

    #[test]
    fn path_length_sums_segments() {
        let ps = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 0.0, 0.0], [3.0, 4.0, 0.0]];
        assert!((path_length(&ps) - 7.0).abs() < 1e-12);
        assert_eq!(path_length(&ps[..1]), 0.0);
    }

    #[test]
    fn spl_is_clamped_and_zero_on_failure() {
        assert_eq!(spl(false, 50.0, 50.0), 0.0);
        assert!((spl(true, 50.0, 100.0) - 0.5).abs() < 1e-12);
        // A path shorter than the expert's (e.g. stopping early inside the radius)
        // would give L/P > 1 in OpenFly's form; the clamped form gives 1.
        assert_eq!(spl(true, 50.0, 30.0), 1.0);
        assert_eq!(spl(true, 0.0, 0.0), 1.0);
    }

    #[test]
    fn stop_at_step_zero() {
        // Stop before moving: one position, one step (the Stop), path length 0.
        let far = EpisodeRecord::score("a", vec![[-20.0, 0.0, 10.0]], G, 60.0, EndedBy::Stop, 1, 12.0);
        assert!(!far.success);
        assert!((far.ne - 30.0).abs() < 1e-12);
        assert_eq!(far.spl, 0.0);
        assert_eq!(far.path_length, 0.0);
        // Goal within the radius of the start: success with P = 0 < L, SPL clamps to 1.
        let near = EpisodeRecord::score("b", vec![[5.0, 0.0, 10.0]], G, 6.0, EndedBy::Stop, 1, 12.0);
        assert!(near.success);
        assert_eq!(near.spl, 1.0);
    }

    #[test]
    fn collision_scores_from_last_safe_position() {
        let r = EpisodeRecord::score("c", vec![[0.0, 0.0, 10.0], [9.0, 0.0, 10.0]], G, 9.0, EndedBy::Collision, 2, 12.0);
        assert!(!r.success);
        assert!(r.oracle_success);
        assert!((r.ne - 1.0).abs() < 1e-12);
        assert_eq!(r.spl, 0.0);
    }

    fn rec(id: &str, expert_length: f64, success: bool, ended_by: EndedBy) -> EpisodeRecord {
        let end = if success { [10.0, 0.0, 10.0] } else { [40.0, 0.0, 10.0] };
        EpisodeRecord::score(id, vec![[10.0, 0.0, 40.0], end], G, expert_length, ended_by, 4, 12.0)
    }

    #[test]
    fn ndtw_hand_computed() {
        let reference = [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0]];
        assert_eq!(ndtw(&reference, &reference, 12.0), Some(1.0));
        // Duplicates (turns in place) do not change it.
        let with_turns = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0], [6.0, 0.0, 0.0]];
        assert_eq!(ndtw(&with_turns, &reference, 12.0), Some(1.0));
        // Shifted 4 m sideways: every match costs 4, DTW = 3 * 4 = 12, nDTW = exp(-12 / 36).
        let shifted: Vec<[f64; 3]> = reference.iter().map(|p| [p[0], 4.0, 0.0]).collect();
        let got = ndtw(&shifted, &reference, 12.0).unwrap();
        assert!((got - (-12.0f64 / 36.0).exp()).abs() < 1e-12, "{got}");
        // Stopping at the start: DTW = 0 + 3 + 6 = 9.
        let got = ndtw(&reference[..1], &reference, 12.0).unwrap();
        assert!((got - (-9.0f64 / 36.0).exp()).abs() < 1e-12, "{got}");
        assert_eq!(ndtw(&[], &reference, 12.0), None);
    }

    #[test]
    fn summary_hand_computed() {
        let records = vec![
            rec("e0", 30.0, true, EndedBy::Stop),        // P = 30 = L, SPL 1
            rec("e1", 100.0, false, EndedBy::Collision), // NE 30
            rec("e2", 50.0, false, EndedBy::MaxSteps),   // NE 30
            rec("e3", 15.0, true, EndedBy::InvalidAction), // P = 30 > L = 15: SPL 0.5
        ];
        let s = Summary::from_records("easy", "test", 12.0, &records);
        assert_eq!(s.episodes, 4);
        assert!((s.sr - 0.5).abs() < 1e-12);
        assert!((s.osr - 0.5).abs() < 1e-12);
        assert!((s.spl - 0.375).abs() < 1e-12);
        assert!((s.ne - 15.0).abs() < 1e-12);
        assert!((s.collision_rate - 0.25).abs() < 1e-12);
        assert_eq!(s.ended_by, EndedByCounts { stop: 1, invalid_action: 1, collision: 1, max_steps: 1 });
        // Thirds of 4: 1 short (e3, L=15), 1 medium (e0, L=30), 2 long (e2, e1).
        assert_eq!(s.by_length.short.episodes, 1);
        assert_eq!(s.by_length.short.spl, 0.5);
        assert_eq!(s.by_length.medium.sr, 1.0);
        assert_eq!(s.by_length.long.episodes, 2);
        assert_eq!(s.by_length.long.sr, 0.0);
        // Every start is 30 m from the goal: the successes gain 30 m, the failures end 30 m away (0).
        assert!((s.goal_progress - 15.0).abs() < 1e-12);
        assert!((s.closer_rate - 0.5).abs() < 1e-12);
        assert!(s.table().contains("SR (%)"));
        assert!(s.table().contains("goal progress +15.0 m"), "{}", s.table());
        // Every headline number comes with its 95 % interval, which holds it.
        let i = s.intervals.as_ref().expect("intervals of a non-empty run");
        assert_eq!(i.sr, crate::uncertainty::wilson_interval(2, 4));
        assert!(i.sr.contains(s.sr) && i.osr.contains(s.osr) && i.spl.contains(s.spl) && i.ne.contains(s.ne), "{i:?}");
        assert!(i.ne.lo >= 0.0 && i.ne.hi <= 30.0, "NE values are 0 or 30: {i:?}");
        assert!(s.table().contains("95 % intervals: NE "), "{}", s.table());
    }

    #[test]
    fn the_in_progress_summary_is_the_full_one_without_the_intervals() {
        let records = [rec("e1", 30.0, false, EndedBy::Collision), rec("e0", 0.0, true, EndedBy::Stop), rec("e2", 5.0, true, EndedBy::Stop)];
        let running = Summary::in_progress("easy", "p", 12.0, &records);
        let full = Summary::from_records("easy", "p", 12.0, &records);
        assert_eq!(running.intervals, None);
        assert!(full.intervals.is_some());
        assert_eq!(Summary { intervals: full.intervals.clone(), ..running }, full);
    }

    #[test]
    fn goal_progress_is_signed() {
        // 30 m from the goal at the start; 5 m after flying towards it, 50 m after flying away.
        let towards = [[10.0, 0.0, 40.0], [10.0, 0.0, 15.0]];
        let away = [[10.0, 0.0, 40.0], [10.0, 0.0, 60.0]];
        assert!((goal_progress(&towards, G) - 25.0).abs() < 1e-12);
        assert!((goal_progress(&away, G) + 20.0).abs() < 1e-12);
        assert_eq!(goal_progress(&towards[..1], G), 0.0, "staying put gains nothing");
        assert_eq!(goal_progress(&[], G), 0.0);
        let records = [
            EpisodeRecord::score("a", towards.to_vec(), G, 30.0, EndedBy::Stop, 2, 12.0),
            EpisodeRecord::score("b", away.to_vec(), G, 30.0, EndedBy::Collision, 2, 12.0),
            EpisodeRecord::score("c", towards[..1].to_vec(), G, 30.0, EndedBy::Stop, 1, 12.0),
        ];
        let s = Summary::from_records("easy", "p", 12.0, &records);
        assert!((s.goal_progress - 5.0 / 3.0).abs() < 1e-12);
        assert!((s.closer_rate - 1.0 / 3.0).abs() < 1e-12, "staying put is not closer");
    }

    #[test]
    fn summaries_written_before_goal_progress_still_read() {
        let s = Summary::from_records("easy", "p", 12.0, &[rec("e0", 30.0, true, EndedBy::Stop)]);
        let mut v = serde_json::to_value(&s).unwrap();
        let obj = v.as_object_mut().unwrap();
        obj.remove("goal_progress");
        obj.remove("closer_rate");
        obj.remove("intervals");
        obj.remove("episode_seed");
        let old: Summary = serde_json::from_value(v).unwrap();
        assert_eq!(old.episode_seed, crate::splits::CANONICAL_SEED);
        assert_eq!(old.goal_progress, 0.0);
        assert_eq!(old.closer_rate, 0.0);
        assert_eq!(old.intervals, None);
        assert!(!old.table().contains("95 %"), "no interval line without intervals");
    }

    #[test]
    fn the_summary_does_not_depend_on_the_order_episodes_finished_in() {
        // Values whose float sums differ with the order of addition.
        let mut records: Vec<EpisodeRecord> = (0..7)
            .map(|k| {
                let mut r = rec(&format!("e{k}"), 10.0 + k as f64 * 7.3, k % 2 == 0, EndedBy::Stop);
                r.ne = 0.1 + 1e-7 * k as f64 + 1e3 * (k % 3) as f64;
                r.spl = 1.0 / (k + 3) as f64;
                r
            })
            .collect();
        let a = Summary::from_records("easy", "p", 12.0, &records);
        records.reverse();
        records.swap(1, 4);
        let b = Summary::from_records("easy", "p", 12.0, &records);
        assert_eq!(serde_json::to_string(&a).unwrap(), serde_json::to_string(&b).unwrap());
    }

    #[test]
    fn old_records_without_imagination_still_load_and_summaries_average_per_trajectory() {
        let mut r = rec("e0", 30.0, true, EndedBy::Stop);
        let line = serde_json::to_string(&r).unwrap();
        assert!(!line.contains("imagination"));
        let back: EpisodeRecord = serde_json::from_str(&line).unwrap();
        assert_eq!(back.imagination, None);
        r.imagination = Some(QualityMean { frames: 3, psnr_db: 12.0, ssim: 0.5 });
        let mut other = rec("e1", 30.0, true, EndedBy::Stop);
        other.imagination = Some(QualityMean { frames: 1, psnr_db: 20.0, ssim: 0.1 });
        let none = rec("e2", 30.0, true, EndedBy::Stop);
        let s = Summary::from_records("easy", "p", 12.0, &[r, other, none]);
        assert_eq!(s.imagination, Some(ImaginationSummary { psnr: 16.0, ssim: 0.3, episodes: 2, frames: 4 }));
        assert!(s.table().contains("PSNR 16.00 dB"));
    }

    #[test]
    fn empty_summary_is_all_zero() {
        let s = Summary::from_records("hard", "random", 12.0, &[]);
        assert_eq!(s.episodes, 0);
        assert_eq!(s.sr, 0.0);
        assert_eq!(s.intervals, None, "no interval from no episodes");
        assert!(serde_json::to_string(&s).is_ok());
    }
}
