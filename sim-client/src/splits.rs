//! The benchmark: maps, the intersection partition, and the three splits.
//!
//! Partition (fixed, independent of `--seed`): 63 intersections on the training
//! maps serve `train` and `easy`; 14 intersections on the held-out map serve
//! `hard` and never appear in `train`. Intersections are the junction nodes of
//! each map's extracted street graph; the partition draws them with a fixed seed,
//! spread round-robin over the training maps.
//!
//! Episodes: candidate `i` of a split starts at the split's intersection
//! `i mod n` (so every intersection is used evenly) and draws the rest from its
//! own stream (see [`crate::episodes::sample_candidate`]); the split is the first
//! accepted candidates in index order. Candidates are sampled in parallel batches
//! and the result does not depend on the thread count. `easy` is drawn first;
//! `train` rejects any candidate whose start and goal both lie within 3 m of an
//! `easy` episode's, so the two are disjoint for every seed. `easy` of a
//! non-canonical seed also rejects the canonical `train` split's routes, so
//! it is a further held-out set for models trained on that split.
//!
//! Splits are deterministic, so a [`Benchmark::cache_dir`] keeps them between
//! runs; the splits generated on the way to another (the ones it is kept
//! disjoint from) are kept there too.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::city::CityMap;
use crate::episodes::{sample_candidate, Episode, MapContext, SamplingParams, Split};
use crate::expert::ExpertParams;

/// The seed of the canonical benchmark.
pub const CANONICAL_SEED: u64 = 0;
/// Paper numbers.
pub const TRAIN_INTERSECTIONS: usize = 63;
pub const HARD_INTERSECTIONS: usize = 14;
pub const TRAIN_EPISODES: usize = 4200;
pub const TEST_EPISODES: usize = 100;
/// Seed of the intersection partition (never changes with `--seed`).
const PARTITION_SEED: u64 = 0x5EED_0063_0014;
/// Train episodes closer than this (start and goal) to an easy one are rejected.
const DISJOINT_RADIUS: f64 = 3.0;

/// A benchmark intersection.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Intersection {
    /// Global id, stable for the canonical maps.
    pub id: usize,
    pub map: String,
    /// Index into [`Benchmark::contexts`].
    pub map_index: usize,
    /// Node in that map's street graph.
    pub node: usize,
    pub position: [f64; 2],
    pub branches: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum SplitError {
    #[error("map {map}: only {found} usable intersections, the benchmark needs {needed}")]
    NotEnoughIntersections { map: String, found: usize, needed: usize },
    #[error("no map named {0:?} among the benchmark maps")]
    UnknownMap(String),
    #[error("split {split}: only {got} of {wanted} episodes after {tried} candidates (filters too strict for these maps?)")]
    CouldNotFill { split: Split, wanted: usize, got: usize, tried: usize },
}

/// How far generating a split has come, for a progress bar. While a split's
/// exclusions are generated first (another seed's TEST-EASY needs the
/// canonical train split), `split` and `seed` name that other split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GenerationProgress {
    pub split: Split,
    pub seed: u64,
    pub accepted: usize,
    pub count: usize,
}

/// Called after each batch of candidates.
pub type ProgressFn<'a> = &'a (dyn Fn(GenerationProgress) + Sync);

/// Maps with their derived data, and the intersection partition.
pub struct Benchmark {
    pub contexts: Vec<MapContext>,
    pub intersections: Vec<Intersection>,
    /// Ids (into `intersections`) serving `train` and `easy`.
    pub train_intersections: Vec<usize>,
    /// Ids serving `hard`.
    pub hard_intersections: Vec<usize>,
    pub sampling: SamplingParams,
    pub expert: ExpertParams,
    /// Size of the `easy` split that `train` is kept disjoint from.
    pub easy_episodes: usize,
    /// Size of the canonical `train` split that other seeds' `easy` splits
    /// are kept disjoint from.
    pub train_episodes: usize,
    /// Where generated splits are kept between runs (see
    /// [`Benchmark::generate_with_progress`]); `None` generates every time.
    /// Splits generated on the way to another (the ones a split is kept
    /// disjoint from) go through it too.
    pub cache_dir: Option<std::path::PathBuf>,
}

impl Benchmark {
    /// The canonical benchmark on the generator's canonical maps.
    pub fn canonical() -> Result<Self, SplitError> {
        let maps = crate::citygen::benchmark_maps();
        Self::from_maps(maps, crate::citygen::HARD_MAP_NAME, TRAIN_INTERSECTIONS, HARD_INTERSECTIONS)
    }

    /// Build from any maps: `hard_map` is held out; the others are training maps.
    pub fn from_maps(maps: Vec<CityMap>, hard_map: &str, n_train: usize, n_hard: usize) -> Result<Self, SplitError> {
        let sampling = SamplingParams::default();
        if !maps.iter().any(|m| m.name == hard_map) {
            return Err(SplitError::UnknownMap(hard_map.to_string()));
        }
        let contexts: Vec<MapContext> = maps.into_par_iter().map(|m| MapContext::new(m, &sampling)).collect();
        let mut intersections = Vec::new();
        let mut per_map: Vec<Vec<usize>> = Vec::new();
        for (mi, ctx) in contexts.iter().enumerate() {
            let mut ids = Vec::new();
            for n in ctx.graph.junctions() {
                let node = &ctx.graph.nodes[n];
                let p = [node.position[0], node.position[1], sampling.altitude[1]];
                // Usable: free at flight altitude with room to spare.
                if ctx.index.segment_collides(p, p, 3.0) {
                    continue;
                }
                ids.push(intersections.len());
                intersections.push(Intersection {
                    id: intersections.len(),
                    map: ctx.map.name.clone(),
                    map_index: mi,
                    node: n,
                    position: node.position,
                    branches: node.degree(),
                });
            }
            per_map.push(ids);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(PARTITION_SEED);
        for ids in &mut per_map {
            ids.shuffle(&mut rng);
        }
        let hard_index = contexts.iter().position(|c| c.map.name == hard_map).ok_or_else(|| SplitError::UnknownMap(hard_map.into()))?;
        let hard_pool = &per_map[hard_index];
        if hard_pool.len() < n_hard {
            return Err(SplitError::NotEnoughIntersections { map: hard_map.into(), found: hard_pool.len(), needed: n_hard });
        }
        let hard_intersections: Vec<usize> = hard_pool[..n_hard].to_vec();
        // Round-robin over the training maps.
        let train_pools: Vec<&Vec<usize>> = (0..contexts.len()).filter(|&i| i != hard_index).map(|i| &per_map[i]).collect();
        let available: usize = train_pools.iter().map(|p| p.len()).sum();
        if available < n_train {
            let names: Vec<&str> = contexts.iter().filter(|c| c.map.name != hard_map).map(|c| c.map.name.as_str()).collect();
            return Err(SplitError::NotEnoughIntersections { map: names.join("+"), found: available, needed: n_train });
        }
        let mut train_intersections = Vec::with_capacity(n_train);
        let mut round = 0;
        while train_intersections.len() < n_train {
            for pool in &train_pools {
                if train_intersections.len() < n_train && round < pool.len() {
                    train_intersections.push(pool[round]);
                }
            }
            round += 1;
        }
        Ok(Benchmark {
            contexts,
            intersections,
            train_intersections,
            hard_intersections,
            sampling,
            expert: ExpertParams::default(),
            easy_episodes: TEST_EPISODES,
            train_episodes: TRAIN_EPISODES,
            cache_dir: None,
        })
    }

    /// The intersections a split draws from.
    pub fn split_intersections(&self, split: Split) -> &[usize] {
        match split {
            Split::Train | Split::Easy => &self.train_intersections,
            Split::Hard => &self.hard_intersections,
        }
    }

    /// The context of a map by name.
    pub fn context(&self, map: &str) -> Option<&MapContext> {
        self.contexts.iter().find(|c| c.map.name == map)
    }

    /// Default episode count of a split.
    pub fn default_count(split: Split) -> usize {
        match split {
            Split::Train => TRAIN_EPISODES,
            Split::Easy | Split::Hard => TEST_EPISODES,
        }
    }

    /// Generate `count` episodes of `split` with `seed`.
    pub fn generate(&self, split: Split, seed: u64, count: usize) -> Result<Vec<Episode>, SplitError> {
        self.generate_with_progress(split, seed, count, &|_| {})
    }

    /// As [`Benchmark::generate`], calling `progress` after each batch (of
    /// this split and of the splits generated on the way). With a
    /// [`Benchmark::cache_dir`], the result is kept there and read back next
    /// time, after a spot check that it is what this code would generate.
    pub fn generate_with_progress(
        &self,
        split: Split,
        seed: u64,
        count: usize,
        progress: ProgressFn<'_>,
    ) -> Result<Vec<Episode>, SplitError> {
        match &self.cache_dir {
            Some(dir) => self.generate_cached(split, seed, count, dir, progress),
            None => self.generate_uncached(split, seed, count, progress),
        }
    }

    /// Generate the split itself; the splits it is kept disjoint from come
    /// through [`Benchmark::generate_with_progress`], so from the cache when
    /// there is one (another seed's TEST-EASY needs the canonical train
    /// split, minutes to plan, and a train split needs its seed's TEST-EASY).
    fn generate_uncached(
        &self,
        split: Split,
        seed: u64,
        count: usize,
        progress: ProgressFn<'_>,
    ) -> Result<Vec<Episode>, SplitError> {
        let exclude = match split {
            // Each seed's train split leaves out that seed's TEST-EASY routes.
            Split::Train => self.generate_with_progress(Split::Easy, seed, self.easy_episodes, progress)?,
            // TEST-EASY of another seed is a fresh set of held-out routes for
            // models trained on the canonical train split, which shares its
            // intersections: it leaves that split's routes out too (without
            // this, 23 of seed 1's 100 coincided with training routes).
            Split::Easy if seed != CANONICAL_SEED => {
                self.generate_with_progress(Split::Train, CANONICAL_SEED, self.train_episodes, progress)?
            }
            Split::Easy | Split::Hard => Vec::new(),
        };
        self.generate_excluding(split, seed, count, &exclude, progress)
    }

    fn generate_excluding(
        &self,
        split: Split,
        seed: u64,
        count: usize,
        exclude: &[Episode],
        progress: ProgressFn<'_>,
    ) -> Result<Vec<Episode>, SplitError> {
        let pool = self.split_intersections(split);
        let max_candidates = count.saturating_mul(20).max(200);
        let batch = 64usize;
        let mut out: Vec<Episode> = Vec::with_capacity(count);
        let mut next = 0usize;
        while out.len() < count && next < max_candidates {
            let range = next..(next + batch).min(max_candidates);
            next = range.end;
            let found: Vec<Option<Episode>> = range
                .into_par_iter()
                .map(|i| {
                    let inter = &self.intersections[pool[i % pool.len()]];
                    let ctx = &self.contexts[inter.map_index];
                    sample_candidate(ctx, split, seed, i as u64, inter.id, inter.node, &self.sampling, &self.expert)
                        .map(|(e, _)| e)
                        .filter(|e| !exclude.iter().any(|x| too_close(x, e)))
                })
                .collect();
            for e in found.into_iter().flatten() {
                if out.len() < count {
                    out.push(e);
                }
            }
            progress(GenerationProgress { split, seed, accepted: out.len(), count });
        }
        if out.len() < count {
            return Err(SplitError::CouldNotFill { split, wanted: count, got: out.len(), tried: next });
        }
        for (k, e) in out.iter_mut().enumerate() {
            e.id = format!("{}-{:04}", split.name(), k);
        }
        Ok(out)
    }
}

/// Bump when the meaning of cached episodes changes in a way the spot check
/// below cannot see.
const CACHE_VERSION: u32 = 3;

/// A split cache file: the episodes and a checksum over them, so an episode
/// changed anywhere in the file (the spot check regenerates only the first
/// and last) is detected and the split regenerated.
#[derive(serde::Serialize, serde::Deserialize)]
struct CachedSplit<'a> {
    /// [`episodes_checksum`] of `episodes`.
    checksum: String,
    episodes: std::borrow::Cow<'a, [Episode]>,
}

/// FNV-1a over the episodes' JSON (exact: the crate's serde_json round-trips
/// floats), as 16 hex digits. Guards against an edited or damaged file, not
/// against a forger.
fn episodes_checksum(episodes: &[Episode]) -> Option<String> {
    serde_json::to_string(episodes).ok().map(|json| format!("{:016x}", fnv1a(json.as_bytes())))
}

fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3))
}

impl Benchmark {
    /// Generate through the split cache in `cache_dir` (the full `train`
    /// split takes minutes to plan). The file name carries a fingerprint of
    /// the maps, the sampling and expert settings, the split, seed and count;
    /// on load, the checksum over every episode is checked (an edited or
    /// damaged file), and the first and last episodes are regenerated from
    /// their candidate streams and compared (a cache written by different
    /// generator code), so either is replaced rather than used. Cache I/O
    /// problems never fail generation (they are logged).
    fn generate_cached(
        &self,
        split: Split,
        seed: u64,
        count: usize,
        cache_dir: &std::path::Path,
        progress: ProgressFn<'_>,
    ) -> Result<Vec<Episode>, SplitError> {
        let maps: Vec<(String, u64, usize, usize)> =
            self.contexts.iter().map(|c| (c.map.name.clone(), c.map.seed, c.map.buildings.len(), c.map.streets.len())).collect();
        let key = serde_json::json!({
            "version": CACHE_VERSION,
            "crate": env!("CARGO_PKG_VERSION"),
            "maps": maps,
            "sampling": self.sampling,
            "expert": self.expert,
            "easy_episodes": self.easy_episodes,
            "train_episodes": self.train_episodes,
            "train": self.train_intersections,
            "hard": self.hard_intersections,
        });
        let fingerprint = fnv1a(key.to_string().as_bytes());
        let path = cache_dir.join(format!("{}-seed{}-n{}-{:016x}.json", split.name(), seed, count, fingerprint));
        if let Ok(text) = std::fs::read_to_string(&path) {
            match serde_json::from_str::<CachedSplit>(&text) {
                Ok(c) if c.episodes.len() == count
                    && episodes_checksum(&c.episodes).as_deref() == Some(c.checksum.as_str())
                    && self.spot_check(&c.episodes, seed) =>
                {
                    progress(GenerationProgress { split, seed, accepted: count, count });
                    return Ok(c.episodes.into_owned());
                }
                _ => tracing::warn!(path = %path.display(), "split cache is stale or unreadable; regenerating"),
            }
        }
        let eps = self.generate_uncached(split, seed, count, progress)?;
        let write = || -> std::io::Result<()> {
            std::fs::create_dir_all(cache_dir)?;
            let tmp = path.with_extension("json.tmp");
            let checksum = episodes_checksum(&eps).ok_or_else(|| std::io::Error::other("episodes do not serialise"))?;
            let file = CachedSplit { checksum, episodes: std::borrow::Cow::Borrowed(&eps) };
            std::fs::write(&tmp, serde_json::to_string(&file).map_err(std::io::Error::other)?)?;
            std::fs::rename(&tmp, &path)
        };
        if let Err(e) = write() {
            tracing::warn!(path = %path.display(), error = %e, "could not write the split cache");
        }
        Ok(eps)
    }

    /// Regenerate the first and last episodes from their candidate streams.
    fn spot_check(&self, eps: &[Episode], seed: u64) -> bool {
        let check = |e: &Episode| -> bool {
            let Some(inter) = self.intersections.get(e.intersection) else { return false };
            let Some(ctx) = self.contexts.get(inter.map_index) else { return false };
            match sample_candidate(ctx, e.split, seed, e.candidate, inter.id, inter.node, &self.sampling, &self.expert) {
                Some((mut fresh, _)) => {
                    fresh.id = e.id.clone();
                    fresh == *e
                }
                None => false,
            }
        };
        match (eps.first(), eps.last()) {
            (Some(a), Some(b)) => check(a) && check(b),
            _ => true,
        }
    }
}

fn too_close(a: &Episode, b: &Episode) -> bool {
    let d = |p: [f64; 3], q: [f64; 3]| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
    a.map == b.map && d(a.start.position, b.start.position) < DISJOINT_RADIUS && d(a.goal, b.goal) < DISJOINT_RADIUS
}

/// True if the two episode sets share an episode (start and goal within 3 m on one map).
pub fn overlapping(a: &[Episode], b: &[Episode]) -> bool {
    a.iter().any(|x| b.iter().any(|y| too_close(x, y)))
}

/// A two-map benchmark (`{prefix}-a` for training, `{prefix}-hard` held out,
/// 300 m square, routes up to 120 m) for module tests that need a few real
/// episodes quickly (datagen, report).
#[cfg(test)]
pub(crate) fn two_map_test_benchmark(prefix: &str) -> Benchmark {
    use crate::citygen::{generate, CityParams};
    let p = CityParams { size: [300.0, 300.0], landmarks: 2, ..CityParams::default() };
    let hard = format!("{prefix}-hard");
    let maps = vec![generate(&format!("{prefix}-a"), 21, &p), generate(&hard, 22, &p)];
    let mut b = Benchmark::from_maps(maps, &hard, 2, 2).unwrap();
    b.sampling.max_route = 120.0;
    b
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::citygen::{generate, CityParams};
    use crate::eval::{run_episode, EvalConfig};
    use crate::metrics::EndedBy;
    use crate::policy::ExpertPolicy;

    /// Three small maps (two training, one held out): fast enough for a debug test.
    fn small_benchmark() -> Benchmark {
        let p = CityParams { size: [320.0, 320.0], landmarks: 2, ..CityParams::default() };
        let maps = vec![generate("t-a", 11, &p), generate("t-b", 12, &p), generate("t-hard", 13, &p)];
        let mut b = Benchmark::from_maps(maps, "t-hard", 8, 4).unwrap();
        // Shorter routes keep the debug-build test fast; the limits still apply.
        b.sampling.max_route = 150.0;
        b.easy_episodes = 6;
        b.train_episodes = 40;
        b
    }

    #[test]
    fn the_canonical_partition_has_the_paper_counts() {
        let b = Benchmark::canonical().unwrap();
        assert_eq!(b.train_intersections.len(), TRAIN_INTERSECTIONS);
        assert_eq!(b.hard_intersections.len(), HARD_INTERSECTIONS);
        let hard_map = crate::citygen::HARD_MAP_NAME;
        assert!(b.train_intersections.iter().all(|&i| b.intersections[i].map != hard_map));
        assert!(b.hard_intersections.iter().all(|&i| b.intersections[i].map == hard_map));
        // Every training map contributes (round-robin), and ids are unique.
        for name in crate::citygen::TRAIN_MAP_NAMES {
            assert!(b.train_intersections.iter().filter(|&&i| b.intersections[i].map == name).count() >= 20, "{name}");
        }
        let mut ids = b.train_intersections.clone();
        ids.extend(&b.hard_intersections);
        ids.sort();
        ids.dedup();
        assert_eq!(ids.len(), TRAIN_INTERSECTIONS + HARD_INTERSECTIONS);
    }

    #[test]
    fn splits_respect_the_partition_and_are_disjoint() {
        let b = small_benchmark();
        assert_eq!(b.train_intersections.len(), 8);
        assert_eq!(b.hard_intersections.len(), 4);
        for id in &b.hard_intersections {
            assert!(!b.train_intersections.contains(id));
            assert_eq!(b.intersections[*id].map, "t-hard");
        }
        let train = b.generate(Split::Train, 1, 10).unwrap();
        let easy = b.generate(Split::Easy, 1, b.easy_episodes).unwrap();
        let hard = b.generate(Split::Hard, 1, 4).unwrap();
        // TEST-HARD intersections and its map never appear in train.
        assert!(train.iter().all(|e| b.train_intersections.contains(&e.intersection) && e.map != "t-hard"));
        assert!(hard.iter().all(|e| b.hard_intersections.contains(&e.intersection) && e.map == "t-hard"));
        // Easy stays at seen intersections but shares no episode with train.
        assert!(easy.iter().all(|e| b.train_intersections.contains(&e.intersection)));
        assert!(!overlapping(&train, &easy));
        // Ids are unique and dense; routes respect the limits.
        for (k, e) in train.iter().enumerate() {
            assert_eq!(e.id, format!("train-{k:04}"));
            assert!(e.expert_length >= 60.0 && e.expert_length <= 300.0, "{}", e.expert_length);
            assert!(e.expert_actions.len() <= 80);
            assert!(!e.instruction.is_empty());
        }
        // Deterministic, and a different seed draws different episodes.
        assert_eq!(b.generate(Split::Hard, 1, 4).unwrap(), hard);
        assert_ne!(b.generate(Split::Hard, 2, 4).unwrap(), hard);
        // The cache returns the same episodes, and detects a stale file.
        let dir = tempfile::tempdir().unwrap();
        let mut cached_bench = small_benchmark();
        cached_bench.cache_dir = Some(dir.path().to_path_buf());
        assert_eq!(cached_bench.generate(Split::Hard, 1, 4).unwrap(), hard);
        let file = std::fs::read_dir(dir.path()).unwrap().next().unwrap().unwrap().path();
        let written = std::fs::read_to_string(&file).unwrap();
        let mut tampered = hard.clone();
        tampered[0].instruction = "stale".into();
        std::fs::write(&file, serde_json::to_string(&tampered).unwrap()).unwrap();
        assert_eq!(cached_bench.generate(Split::Hard, 1, 4).unwrap(), hard);
        assert_eq!(std::fs::read_to_string(&file).unwrap(), written, "a stale file is rewritten");
        // An episode edited in the middle, which the spot check of the first
        // and last would miss, fails the checksum.
        let mut edited: serde_json::Value = serde_json::from_str(&written).unwrap();
        edited["episodes"][1]["goal"][0] = serde_json::json!(1.5);
        std::fs::write(&file, edited.to_string()).unwrap();
        assert_eq!(cached_bench.generate(Split::Hard, 1, 4).unwrap(), hard);
        assert_eq!(std::fs::read_to_string(&file).unwrap(), written, "an edited file is rewritten");
        // Another seed's TEST-EASY shares no episode with the canonical
        // train split either (drawn without that rule, it would).
        let canonical_train = b.generate(Split::Train, CANONICAL_SEED, b.train_episodes).unwrap();
        assert!(!overlapping(&canonical_train, &easy));
        let unfiltered = b.generate_excluding(Split::Easy, 1, b.easy_episodes, &[], &|_| {}).unwrap();
        assert!(overlapping(&canonical_train, &unfiltered), "the check above would pass vacuously");
        assert_eq!(b.generate(Split::Easy, CANONICAL_SEED, b.easy_episodes).unwrap(), b.generate_excluding(Split::Easy, CANONICAL_SEED, b.easy_episodes, &[], &|_| {}).unwrap(), "the canonical TEST-EASY is unchanged");
        // Every demonstration replays to success with SPL 1.
        for e in easy.iter().chain(&hard) {
            let ctx = b.context(&e.map).unwrap();
            let r = run_episode(&mut ExpertPolicy::default(), e, ctx.kinematics(), None, EvalConfig::default()).unwrap();
            assert_eq!((r.success, r.spl, r.ended_by), (true, 1.0, EndedBy::Stop), "{}", e.id);
        }
    }

    #[test]
    fn splits_generated_on_the_way_go_through_the_cache_too() {
        let mut b = small_benchmark();
        let uncached = b.generate(Split::Train, 1, 10).unwrap();
        let dir = tempfile::tempdir().unwrap();
        b.cache_dir = Some(dir.path().to_path_buf());
        assert_eq!(b.generate(Split::Train, 1, 10).unwrap(), uncached);
        // Train seed 1 is kept disjoint from TEST-EASY seed 1, which is kept
        // disjoint from the canonical train split, which is kept disjoint from
        // the canonical TEST-EASY: all four are in the cache now, so the next
        // split that needs one of them reads it instead of planning it again.
        let mut kept: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|f| f.unwrap().file_name().to_string_lossy().split("-n").next().unwrap().to_string())
            .collect();
        kept.sort();
        assert_eq!(kept, ["easy-seed0", "easy-seed1", "train-seed0", "train-seed1"]);
        let from_cache = b.generate(Split::Easy, 1, b.easy_episodes).unwrap();
        b.cache_dir = None;
        // Progress names the split being generated: the ones on the way first
        // (the canonical train split, and before it the canonical TEST-EASY).
        let seen = std::sync::Mutex::new(Vec::new());
        let fresh = b
            .generate_with_progress(Split::Easy, 1, b.easy_episodes, &|p| seen.lock().unwrap().push(p))
            .unwrap();
        assert_eq!(from_cache, fresh);
        let seen = seen.into_inner().unwrap();
        let named: Vec<(Split, u64)> = seen.iter().map(|p| (p.split, p.seed)).collect();
        let first_easy = named.iter().position(|&n| n == (Split::Easy, 1)).unwrap();
        let mut on_the_way = named[..first_easy].to_vec();
        on_the_way.dedup();
        assert_eq!(on_the_way, [(Split::Easy, CANONICAL_SEED), (Split::Train, CANONICAL_SEED)]);
        assert_eq!(seen[first_easy - 1].accepted, b.train_episodes);
        assert_eq!(seen.last().map(|p| (p.split, p.accepted, p.count)), Some((Split::Easy, b.easy_episodes, b.easy_episodes)));
    }
}
