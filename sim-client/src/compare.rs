//! `sim-client compare A B`: are two finished runs on the same episodes
//! really different?
//!
//! Two runs of the same split (two policies, two training seeds, one policy
//! with and without `--consensus`) visit the same 100 episodes, so they are
//! compared episode by episode ([`crate::uncertainty`] says why that
//! matters): for each headline metric the difference A - B, its 95 % paired
//! bootstrap interval and a p-value, from the exact McNemar test for the
//! per-episode rates (SR, OSR, collisions) and from the paired sign-flip
//! permutation test for the means (NE, SPL). The runs must match: same
//! split, same success radius, step cap and instructions (where both
//! recorded them), the same episode ids, each once; anything else is
//! refused with the field that differs. A policy seed or
//! `--imagination-metrics` that differs is what one may mean to compare, so
//! it is only noted.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::eval::{read_records, EvalError};
use crate::metrics::{mean, EndedBy, EpisodeRecord, SettingDifference, Summary};
use crate::splits::CANONICAL_SEED;
use crate::uncertainty::{mcnemar_exact_p, paired_bootstrap_interval, sign_flip_p, Interval, LEVEL};

/// Why two runs could not be compared.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {source}")]
    Parse { path: PathBuf, source: serde_json::Error },
    #[error(transparent)]
    Records(#[from] EvalError),
    #[error("{path}: no episodes recorded (is it a finished run's --out folder?)")]
    Empty { path: PathBuf },
    #[error("no run folder given")]
    NoRun,
    #[error("the runs differ in {field}: {detail}")]
    Mismatch { field: &'static str, detail: String },
}

/// One side of a comparison: one finished run, or several runs of
/// different splits pooled (TEST-EASY and TEST-HARD together are 200
/// episodes, twice the evidence of either).
#[derive(Debug, Clone)]
pub struct Run {
    /// Each run folder and its `summary.json`, sorted by split.
    pub parts: Vec<(PathBuf, Summary)>,
    /// All parts' episodes, sorted by episode id, each id once.
    pub records: Vec<EpisodeRecord>,
}

impl Run {
    /// Read a run folder written by `sim-client --out DIR`.
    pub fn load(dir: &Path) -> Result<Self, CompareError> {
        let path = dir.join("summary.json");
        let text = std::fs::read_to_string(&path).map_err(|source| CompareError::Io { path: path.clone(), source })?;
        let summary: Summary = serde_json::from_str(&text).map_err(|source| CompareError::Parse { path, source })?;
        let path = dir.join("episodes.jsonl");
        let mut records = read_records(&path)?;
        if records.is_empty() {
            return Err(CompareError::Empty { path });
        }
        // Every --seed numbers its episodes alike (easy-0003); another
        // seed's are other episodes, kept apart when runs are pooled.
        if summary.episode_seed != CANONICAL_SEED {
            for r in &mut records {
                r.id = format!("{}@seed{}", r.id, summary.episode_seed);
            }
        }
        Ok(Self::from_parts(vec![(dir.to_path_buf(), summary)], records))
    }

    /// Pool run folders of one policy on different splits, or on other
    /// episode sets of a split (`--seed`), into one side.
    pub fn load_all(dirs: &[PathBuf]) -> Result<Self, CompareError> {
        if dirs.is_empty() {
            return Err(CompareError::NoRun);
        }
        let mut parts = Vec::new();
        let mut records = Vec::new();
        for dir in dirs {
            let mut run = Self::load(dir)?;
            parts.append(&mut run.parts);
            records.append(&mut run.records);
        }
        parts.sort_by(|a, b| (&a.1.split, a.1.episode_seed).cmp(&(&b.1.split, b.1.episode_seed)));
        for w in parts.windows(2) {
            let ((da, a), (db, b)) = (&w[0], &w[1]);
            let detail =
                |what: &str| format!("{} and {} {what} (pool one policy's runs of different splits or --seed)", da.display(), db.display());
            if a.split == b.split && a.episode_seed == b.episode_seed {
                return Err(CompareError::Mismatch { field: "split", detail: detail(&format!("are both {}", part_name(a))) });
            }
            if a.success_radius != b.success_radius {
                return Err(CompareError::Mismatch { field: "success_radius", detail: detail("use different radii") });
            }
            if a.policy != b.policy || a.model != b.model {
                return Err(CompareError::Mismatch { field: "policy", detail: detail("evaluated different policies or sampling settings") });
            }
            if let Some(d) = a.settings.differences(&b.settings).first() {
                return Err(CompareError::Mismatch { field: d.flag, detail: detail(&format!("were run with {} and {}", d.recorded, d.other)) });
            }
        }
        Ok(Self::from_parts(parts, records))
    }

    /// Each id is there once: `read_records` refuses a file that repeats
    /// one, pooled parts are of different splits or episode sets (checked
    /// above), and ids carry both (`easy-0003`, `easy-0003@seed1`).
    fn from_parts(parts: Vec<(PathBuf, Summary)>, mut records: Vec<EpisodeRecord>) -> Self {
        records.sort_by(|a, b| a.id.cmp(&b.id));
        Run { parts, records }
    }

    /// The split, or the pooled splits joined by `+`; an episode set
    /// other than the canonical one is named with its seed (`easy@seed1`).
    pub fn split(&self) -> String {
        self.parts.iter().map(|(_, s)| part_name(s)).collect::<Vec<_>>().join("+")
    }

    fn success_radius(&self) -> f64 {
        self.parts[0].1.success_radius
    }

    /// What the run evaluated: its folders, policy and the model's sampling settings.
    fn label(&self) -> String {
        let dirs: Vec<String> = self.parts.iter().map(|(d, _)| d.display().to_string()).collect();
        let summary = &self.parts[0].1;
        let mut s = format!("{} ({})", dirs.join(" + "), summary.policy);
        if let Some(n) = summary.model.as_ref().and_then(|m| m.consensus) {
            s.push_str(&format!(", consensus {n}"));
        }
        s
    }
}

/// A run's split, with its `--seed` unless canonical.
fn part_name(summary: &Summary) -> String {
    match summary.episode_seed {
        CANONICAL_SEED => summary.split.clone(),
        seed => format!("{}@seed{seed}", summary.split),
    }
}

/// How one metric differs between the runs.
#[derive(Debug, Clone, Serialize)]
pub struct MetricDifference {
    /// `NE`, `SR`, ...
    pub metric: &'static str,
    /// `m` or `%` (rates and SPL in percent).
    pub unit: &'static str,
    pub a: f64,
    pub b: f64,
    /// `a - b`.
    pub difference: f64,
    /// 95 % paired bootstrap interval of `difference`.
    pub interval: Interval,
    pub p_value: f64,
    /// The test behind `p_value`.
    pub test: String,
}

impl MetricDifference {
    /// Whether the difference is significant at the 5 % level.
    pub fn significant(&self) -> bool {
        self.p_value < 1.0 - LEVEL
    }
}

/// The paired comparison of two runs.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub split: String,
    pub episodes: usize,
    pub a: String,
    pub b: String,
    pub metrics: Vec<MetricDifference>,
    pub resamples: usize,
    pub seed: u64,
    /// Settings the runs differ in that do not make them incomparable
    /// (`--policy-seed 0 in A, 1 in B`), printed above the table.
    pub notes: Vec<String>,
}

/// A p-value to three decimals; below 0.001 as `<0.001`, not as a 0 no test can give.
fn p_text(p: f64) -> String {
    if p < 0.001 {
        "<0.001".to_string()
    } else {
        format!("{p:.3}")
    }
}

/// Episode ids of a run, for the mismatch message.
fn ids(run: &Run) -> BTreeSet<&str> {
    run.records.iter().map(|r| r.id.as_str()).collect()
}

/// Up to five ids and how many more.
fn some_of<'a>(ids: impl Iterator<Item = &'a str>) -> String {
    let all: Vec<&str> = ids.collect();
    let shown = all.iter().take(5).copied().collect::<Vec<_>>().join(", ");
    match all.len() {
        n if n > 5 => format!("{shown} and {} more", n - 5),
        _ => shown,
    }
}

/// The recorded settings A and B differ in (every pair of their parts:
/// a pooled side's parts agree where recorded, but may not all record).
fn setting_differences(a: &Run, b: &Run) -> Vec<SettingDifference> {
    let mut out: Vec<SettingDifference> = Vec::new();
    for (_, x) in &a.parts {
        for (_, y) in &b.parts {
            for d in x.settings.differences(&y.settings) {
                if !out.iter().any(|o| o.flag == d.flag) {
                    out.push(d);
                }
            }
        }
    }
    out
}

/// Settings of the protocol: a run with another step cap or other
/// instructions flew other tasks, like one with another success radius.
const PROTOCOL_FLAGS: [&str; 2] = ["--max-steps", "--llm-endpoint / --llm-model"];

/// Refuses runs that flew other tasks or other episodes; returns the
/// settings they differ in otherwise (noted under the table).
fn check_comparable(a: &Run, b: &Run) -> Result<Vec<SettingDifference>, CompareError> {
    if a.split() != b.split() {
        return Err(CompareError::Mismatch { field: "split", detail: format!("A is {}, B is {}", a.split(), b.split()) });
    }
    if a.success_radius() != b.success_radius() {
        return Err(CompareError::Mismatch {
            field: "success_radius",
            detail: format!("A used {} m, B {} m", a.success_radius(), b.success_radius()),
        });
    }
    let differences = setting_differences(a, b);
    if let Some(d) = differences.iter().find(|d| PROTOCOL_FLAGS.contains(&d.flag)) {
        return Err(CompareError::Mismatch { field: d.flag, detail: format!("A used {}, B {}", d.recorded, d.other) });
    }
    let (ia, ib) = (ids(a), ids(b));
    if ia != ib {
        let only_a: Vec<&str> = ia.difference(&ib).copied().collect();
        let only_b: Vec<&str> = ib.difference(&ia).copied().collect();
        let mut parts = Vec::new();
        if !only_a.is_empty() {
            parts.push(format!("{} only in A ({})", only_a.len(), some_of(only_a.into_iter())));
        }
        if !only_b.is_empty() {
            parts.push(format!("{} only in B ({})", only_b.len(), some_of(only_b.into_iter())));
        }
        return Err(CompareError::Mismatch {
            field: "episodes",
            detail: format!("{} (a run with another --seed or --episodes, or one not finished)", parts.join("; ")),
        });
    }
    // The same ids are not yet the same episodes: every --seed numbers its
    // episodes alike.
    for (x, y) in a.records.iter().zip(&b.records) {
        if let Some(d) = x.episode_difference(y.goal, y.expert_length) {
            return Err(CompareError::Mismatch {
                field: "episodes",
                detail: format!(
                    "{} has {} {} in A and {} in B: the runs flew other episodes under the same ids (another --seed)",
                    x.id, d.field, d.recorded, d.other
                ),
            });
        }
    }
    Ok(differences)
}

impl Comparison {
    /// Compare `a` with `b`, resampling `resamples` times from `seed`.
    pub fn of(a: &Run, b: &Run, resamples: usize, seed: u64) -> Result<Self, CompareError> {
        let differences = check_comparable(a, b)?;
        let n = a.records.len();
        let pairs: Vec<(&EpisodeRecord, &EpisodeRecord)> = a.records.iter().zip(&b.records).collect();
        let column = |f: &dyn Fn(&EpisodeRecord) -> f64| -> (Vec<f64>, Vec<f64>) { pairs.iter().map(|(x, y)| (f(x), f(y))).unzip() };
        let interval = |xa: &[f64], xb: &[f64]| paired_bootstrap_interval(xa, xb, resamples, seed).unwrap_or(Interval { lo: 0.0, hi: 0.0 });
        let mean_of = |v: &[f64]| mean(v.iter().copied());

        // A rate: per-episode 0 / 1, the exact McNemar test on the discordant episodes.
        let rate = |metric: &'static str, f: fn(&EpisodeRecord) -> bool| {
            let (xa, xb) = column(&|r| 100.0 * f64::from(u8::from(f(r))));
            let only_a = pairs.iter().filter(|(x, y)| f(x) && !f(y)).count();
            let only_b = pairs.iter().filter(|(x, y)| !f(x) && f(y)).count();
            MetricDifference {
                metric,
                unit: "%",
                a: mean_of(&xa),
                b: mean_of(&xb),
                difference: mean_of(&xa) - mean_of(&xb),
                interval: interval(&xa, &xb),
                p_value: mcnemar_exact_p(only_a, only_b),
                test: format!("exact McNemar, A alone {only_a}, B alone {only_b}"),
            }
        };
        // A mean: the paired sign-flip permutation test.
        let average = |metric: &'static str, unit: &'static str, f: fn(&EpisodeRecord) -> f64| {
            let (xa, xb) = column(&f);
            let differences: Vec<f64> = xa.iter().zip(&xb).map(|(x, y)| x - y).collect();
            MetricDifference {
                metric,
                unit,
                a: mean_of(&xa),
                b: mean_of(&xb),
                difference: mean_of(&differences),
                interval: interval(&xa, &xb),
                p_value: sign_flip_p(&differences, resamples, seed),
                test: "paired sign-flip permutation".to_string(),
            }
        };
        Ok(Comparison {
            split: a.split(),
            episodes: n,
            a: a.label(),
            b: b.label(),
            metrics: vec![
                average("NE", "m", |r| r.ne),
                rate("SR", |r| r.success),
                rate("OSR", |r| r.oracle_success),
                average("SPL", "%", |r| 100.0 * r.spl),
                rate("collisions", |r| r.ended_by == EndedBy::Collision),
            ],
            resamples,
            seed,
            notes: differences.iter().map(|d| format!("{} {} in A, {} in B", d.flag, d.recorded, d.other)).collect(),
        })
    }

    /// The comparison as a table, one row per metric, then the reading.
    pub fn table(&self) -> String {
        let mut s = format!("paired comparison on {}, {} common episodes\n  A: {}\n  B: {}\n", self.split, self.episodes, self.a, self.b);
        for n in &self.notes {
            s.push_str(&format!("  note: the runs differ in {n}\n"));
        }
        s.push_str(&format!("{:<14} {:>8} {:>8} {:>8}   {:<20} {:>7}  test\n", "metric", "A", "B", "A - B", "95 % interval", "p"));
        for m in &self.metrics {
            let name = format!("{} ({})", m.metric, m.unit);
            let interval = format!("[{:+.1}, {:+.1}]", m.interval.lo, m.interval.hi);
            s.push_str(&format!(
                "{:<14} {:>8.1} {:>8.1} {:>+8.1}   {:<20} {:>7}{} {}\n",
                name,
                m.a,
                m.b,
                m.difference,
                interval,
                p_text(m.p_value),
                if m.significant() { "*" } else { " " },
                m.test
            ));
        }
        let significant: Vec<&str> = self.metrics.iter().filter(|m| m.significant()).map(|m| m.metric).collect();
        s.push_str(&format!(
            "intervals: paired bootstrap over episodes, {} resamples, seed {}; * p < 0.05\n",
            self.resamples, self.seed
        ));
        s.push_str(&match significant.as_slice() {
            [] => "no difference is significant at the 5 % level\n".to_string(),
            some => format!("significant at the 5 % level: {}\n", some.join(", ")),
        });
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::EpisodeRecord;

    const GOAL: [f64; 3] = [0.0, 0.0, 10.0];

    /// An episode that ends `ne` metres from the goal after flying 30 m.
    fn record(id: &str, ne: f64, ended_by: EndedBy) -> EpisodeRecord {
        let start = [0.0, -30.0 - ne, 10.0];
        let end = [0.0, -ne, 10.0];
        EpisodeRecord::score(id, vec![start, end], GOAL, 30.0 + ne.min(5.0), ended_by, 2, 12.0)
    }

    fn run(dir: &Path, records: &[EpisodeRecord], split: &str) -> Run {
        let summary = Summary::from_records(split, "test", 12.0, records);
        let mut records = records.to_vec();
        records.sort_by(|a, b| a.id.cmp(&b.id));
        Run { parts: vec![(dir.to_path_buf(), summary)], records }
    }

    #[test]
    fn a_clear_difference_is_significant_and_a_small_one_is_not() {
        // A succeeds on 30 of 40 episodes, B on 10; B's NE is 40 m larger on its failures.
        let a: Vec<EpisodeRecord> = (0..40).map(|i| record(&format!("e{i:02}"), if i < 30 { 5.0 } else { 50.0 }, EndedBy::Stop)).collect();
        let b: Vec<EpisodeRecord> = (0..40).map(|i| record(&format!("e{i:02}"), if i < 10 { 5.0 } else { 90.0 }, EndedBy::Stop)).collect();
        let c = Comparison::of(&run(Path::new("a"), &a, "easy"), &run(Path::new("b"), &b, "easy"), 2000, 0).unwrap();
        let sr = &c.metrics[1];
        assert_eq!((sr.metric, sr.a, sr.b), ("SR", 75.0, 25.0));
        assert!((sr.difference - 50.0).abs() < 1e-9);
        assert_eq!(sr.p_value, mcnemar_exact_p(20, 0));
        assert!(sr.significant() && sr.interval.lo > 25.0, "{sr:?}");
        let ne = &c.metrics[0];
        assert!(ne.difference < -50.0 && ne.significant() && ne.interval.hi < 0.0, "{ne:?}");
        assert!(c.table().contains("significant at the 5 % level: NE, SR, OSR, SPL"), "{}", c.table());
        assert!(c.table().contains("<0.001*"), "McNemar's 2 / 2^20 prints as <0.001: {}", c.table());

        // One episode apart: McNemar p = 1, the SR interval straddles 0.
        let mut b2 = a.clone();
        b2[0] = record("e00", 50.0, EndedBy::Collision);
        let c = Comparison::of(&run(Path::new("a"), &a, "easy"), &run(Path::new("b2"), &b2, "easy"), 2000, 0).unwrap();
        let sr = &c.metrics[1];
        assert!((sr.difference - 2.5).abs() < 1e-9 && !sr.significant() && sr.interval.contains(0.0), "{sr:?}");
        assert_eq!(c.metrics[4].metric, "collisions");
        assert!((c.metrics[4].difference + 2.5).abs() < 1e-9);
        assert!(c.table().contains("no difference is significant"), "{}", c.table());
    }

    #[test]
    fn runs_that_do_not_match_are_refused_by_field() {
        let a: Vec<EpisodeRecord> = (0..6).map(|i| record(&format!("e{i}"), 5.0, EndedBy::Stop)).collect();
        let ra = run(Path::new("a"), &a, "easy");
        let err = Comparison::of(&ra, &run(Path::new("h"), &a, "hard"), 100, 0).unwrap_err();
        assert!(err.to_string().contains("split: A is easy, B is hard"), "{err}");
        let mut wide = run(Path::new("w"), &a, "easy");
        wide.parts[0].1.success_radius = 20.0;
        assert!(Comparison::of(&ra, &wide, 100, 0).unwrap_err().to_string().contains("success_radius"));
        let fewer = run(Path::new("f"), &a[..4], "easy");
        let err = Comparison::of(&ra, &fewer, 100, 0).unwrap_err();
        assert!(err.to_string().contains("episodes: 2 only in A (e4, e5)"), "{err}");
        // Another --seed: the same ids, other routes.
        let mut moved = a.clone();
        moved[3].goal[0] += 40.0;
        let err = Comparison::of(&ra, &run(Path::new("s"), &moved, "easy"), 100, 0).unwrap_err();
        assert!(err.to_string().contains("episodes: e3 has goal") && err.to_string().contains("another --seed"), "{err}");
        let mut longer = a.clone();
        longer[0].expert_length += 9.0;
        let err = Comparison::of(&ra, &run(Path::new("l"), &longer, "easy"), 100, 0).unwrap_err();
        assert!(err.to_string().contains("e0 has expert_length 35 in A and 44 in B"), "{err}");
    }

    /// Runs with another step cap or other instructions flew other tasks:
    /// refused, where both recorded the setting; another policy seed is
    /// what one may compare, so it is noted above the table.
    #[test]
    fn runs_with_other_protocol_settings_are_refused_and_other_seeds_noted() {
        use crate::metrics::RunSettings;
        let a: Vec<EpisodeRecord> = (0..6).map(|i| record(&format!("e{i}"), 5.0, EndedBy::Stop)).collect();
        let with = |name: &str, settings: RunSettings| {
            let mut r = run(Path::new(name), &a, "easy");
            r.parts[0].1.settings = settings;
            r
        };
        let recorded = RunSettings { max_steps: Some(100), policy_seed: Some(0), instructions: Some("templates".into()), ..RunSettings::default() };
        let base = with("a", recorded.clone());
        let capped = with("c", RunSettings { max_steps: Some(50), ..recorded.clone() });
        let err = Comparison::of(&base, &capped, 100, 0).unwrap_err();
        assert!(err.to_string().contains("the runs differ in --max-steps: A used 100, B 50"), "{err}");
        let llm = with("l", RunSettings { instructions: Some("llm qwen3-vl at http://x".into()), ..recorded.clone() });
        let err = Comparison::of(&base, &llm, 100, 0).unwrap_err();
        assert!(err.to_string().contains("--llm-endpoint / --llm-model: A used templates, B llm qwen3-vl at http://x"), "{err}");
        // A run from before the settings were recorded compares with any.
        assert!(Comparison::of(&with("old", RunSettings::default()), &capped, 100, 0).unwrap().notes.is_empty());
        let seeded = with("s", RunSettings { policy_seed: Some(1), ..recorded.clone() });
        let c = Comparison::of(&base, &seeded, 100, 0).unwrap();
        assert_eq!(c.notes, ["--policy-seed 0 in A, 1 in B"]);
        assert!(c.table().contains("\n  note: the runs differ in --policy-seed 0 in A, 1 in B\n"), "{}", c.table());
        assert!(Comparison::of(&base, &base, 100, 0).unwrap().notes.is_empty());
        // --expert-start is what one compares (with against without), so it
        // is noted, also against a run from before the flag (which flew its
        // own start).
        let oracle = with("x", RunSettings { expert_start: true, ..recorded.clone() });
        assert_eq!(Comparison::of(&oracle, &base, 100, 0).unwrap().notes, ["--expert-start true in A, false in B"]);
        assert_eq!(Comparison::of(&oracle, &with("old", RunSettings::default()), 100, 0).unwrap().notes, ["--expert-start true in A, false in B"]);
    }

    #[test]
    fn one_policys_splits_pool_into_one_side() {
        let out = tempfile::tempdir().unwrap();
        let write = |name: &str, split: &str, policy: &str, ne: f64| {
            let records: Vec<EpisodeRecord> = (0..3).map(|i| record(&format!("{split}-{i}"), ne, EndedBy::Stop)).collect();
            let dir = out.path().join(name);
            std::fs::create_dir(&dir).unwrap();
            let summary = Summary::from_records(split, policy, 12.0, &records);
            std::fs::write(dir.join("summary.json"), serde_json::to_string(&summary).unwrap()).unwrap();
            let lines: Vec<String> = records.iter().map(|r| serde_json::to_string(r).unwrap()).collect();
            std::fs::write(dir.join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
            dir
        };
        let (ae, ah) = (write("a-easy", "easy", "p", 5.0), write("a-hard", "hard", "p", 5.0));
        let (be, bh) = (write("b-easy", "easy", "q", 50.0), write("b-hard", "hard", "q", 50.0));
        // The order of the folders does not matter: parts are sorted by split.
        let a = Run::load_all(&[ah.clone(), ae.clone()]).unwrap();
        let b = Run::load_all(&[be.clone(), bh.clone()]).unwrap();
        assert_eq!((a.split(), a.records.len()), ("easy+hard".to_string(), 6));
        let c = Comparison::of(&a, &b, 500, 0).unwrap();
        assert_eq!((c.split.as_str(), c.episodes), ("easy+hard", 6));
        assert_eq!((c.metrics[1].a, c.metrics[1].b), (100.0, 0.0));
        assert!(c.table().starts_with("paired comparison on easy+hard, 6 common episodes"), "{}", c.table());
        // Pooled against one split alone: refused by split.
        let err = Comparison::of(&a, &Run::load(&be).unwrap(), 100, 0).unwrap_err();
        assert!(err.to_string().contains("split: A is easy+hard, B is easy"), "{err}");
        // A side of two runs of one split, or of two policies: refused.
        let err = Run::load_all(&[ae.clone(), be.clone()]).unwrap_err();
        assert!(err.to_string().contains("split") && err.to_string().contains("are both easy"), "{err}");
        assert!(matches!(Run::load_all(&[]), Err(CompareError::NoRun)));
        let err = Run::load_all(&[ae.clone(), bh]).unwrap_err();
        assert!(err.to_string().contains("the runs differ in policy"), "{err}");
        // One policy's runs of two splits with other settings do not pool.
        let summary_path = ah.join("summary.json");
        let mut s: Summary = serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
        s.settings.max_steps = Some(50);
        std::fs::write(&summary_path, serde_json::to_string(&s).unwrap()).unwrap();
        let mut e: Summary = serde_json::from_str(&std::fs::read_to_string(ae.join("summary.json")).unwrap()).unwrap();
        e.settings.max_steps = Some(100);
        std::fs::write(ae.join("summary.json"), serde_json::to_string(&e).unwrap()).unwrap();
        let err = Run::load_all(&[ae, ah]).unwrap_err();
        assert!(err.to_string().contains("the runs differ in --max-steps") && err.to_string().contains("were run with 100 and 50"), "{err}");
    }

    #[test]
    fn a_run_folder_is_read_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let err = Run::load(dir.path()).unwrap_err();
        assert!(err.to_string().contains("summary.json"), "{err}");
        let records: Vec<EpisodeRecord> = (0..3).map(|i| record(&format!("e{i}"), 5.0, EndedBy::Stop)).collect();
        let summary = Summary::from_records("easy", "test", 12.0, &records);
        std::fs::write(dir.path().join("summary.json"), serde_json::to_string(&summary).unwrap()).unwrap();
        assert!(matches!(Run::load(dir.path()), Err(CompareError::Empty { .. })));
        let mut lines: Vec<String> = records.iter().map(|r| serde_json::to_string(r).unwrap()).collect();
        lines.push(lines[1].clone());
        std::fs::write(dir.path().join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
        let err = Run::load(dir.path()).unwrap_err();
        assert!(err.to_string().contains("line 4: episode e1 is recorded again (first at line 2)"), "{err}");
        lines.pop();
        std::fs::write(dir.path().join("episodes.jsonl"), lines.join("\n") + "\n").unwrap();
        let run = Run::load(dir.path()).unwrap();
        assert_eq!(run.records.len(), 3);
        // A run compared with itself differs in nothing.
        let c = Comparison::of(&run, &run, 500, 0).unwrap();
        assert!(c.metrics.iter().all(|m| m.difference == 0.0 && m.p_value == 1.0), "{c:?}");
    }
}
