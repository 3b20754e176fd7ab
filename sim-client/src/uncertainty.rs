//! How sure a benchmark number is.
//!
//! A split has 100 episodes, so one run's SR is a binomial proportion with a
//! standard error of up to 5 points, and two policies that differ by 6 points
//! of SR may not differ at all. This module gives every run its 95 %
//! intervals and gives a pair of runs on the same episodes a paired test:
//!
//! - SR and OSR: the Wilson score interval (Wilson 1927), which, unlike the
//!   normal approximation, stays inside [0, 1] and is not empty at 0 / 100.
//! - NE and SPL: the percentile bootstrap of the mean over episodes
//!   (Efron & Tibshirani 1993), resampling episodes with a fixed seed so the
//!   interval is reproducible.
//! - Two runs on the same episodes ([`crate::compare`]): the exact McNemar
//!   test on the episodes that only one run finished (the binomial test of
//!   the discordant pairs, two-sided), the paired bootstrap interval of each
//!   mean difference, and a paired sign-flip permutation test of the mean
//!   difference for NE and SPL. Pairing matters: the episodes differ far
//!   more from one another than the policies do, so an unpaired test wastes
//!   most of the 100 episodes.
//!
//! Everything here is a pure function of its inputs and an explicit seed.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::metrics::{mean, EpisodeRecord};

/// Coverage of every interval (two-sided).
pub const LEVEL: f64 = 0.95;
/// The standard normal quantile for [`LEVEL`] (z at 0.975).
const Z: f64 = 1.959_963_984_540_054;
/// Bootstrap and permutation resamples used unless a caller asks otherwise:
/// enough that the 2.5 % / 97.5 % quantiles move by well under a tenth of a
/// point between seeds.
pub const DEFAULT_RESAMPLES: usize = 10_000;
/// Seed of the resampling unless a caller asks otherwise.
pub const DEFAULT_SEED: u64 = 0;

/// A two-sided interval `[lo, hi]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
}

impl Interval {
    /// Whether `x` lies inside (bounds included).
    pub fn contains(&self, x: f64) -> bool {
        self.lo <= x && x <= self.hi
    }
}

/// Wilson score interval of a proportion with `successes` out of `n`.
/// `n = 0` gives the uninformative `[0, 1]`.
pub fn wilson_interval(successes: usize, n: usize) -> Interval {
    if n == 0 {
        return Interval { lo: 0.0, hi: 1.0 };
    }
    let all = successes >= n;
    let (k, n) = (successes.min(n) as f64, n as f64);
    let p = k / n;
    let z2 = Z * Z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    // At 0 and at n the bound is exactly 0 (1); rounding would leave 1e-18.
    let lo = if successes == 0 { 0.0 } else { (centre - half).max(0.0) };
    let hi = if all { 1.0 } else { (centre + half).min(1.0) };
    Interval { lo, hi }
}

/// The `q`-quantile of sorted values, linearly interpolated between order
/// statistics (Hyndman & Fan's type 7, R's and NumPy's default).
fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    let h = q * (sorted.len() - 1) as f64;
    let (i, frac) = (h.floor() as usize, h - h.floor());
    match sorted.get(i + 1) {
        Some(next) => sorted[i] + frac * (next - sorted[i]),
        None => sorted[i],
    }
}

/// Percentile bootstrap interval of the mean of `values`: `resamples` means
/// of `n` values drawn with replacement, their 2.5 % and 97.5 % quantiles.
/// `None` for no values or no resamples.
pub fn bootstrap_mean_interval(values: &[f64], resamples: usize, seed: u64) -> Option<Interval> {
    if values.is_empty() || resamples == 0 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = values.len();
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let tail = (1.0 - LEVEL) / 2.0;
    Some(Interval { lo: quantile_sorted(&means, tail), hi: quantile_sorted(&means, 1.0 - tail) })
}

/// Exact two-sided McNemar test: `only_a` episodes succeeded under A alone,
/// `only_b` under B alone. Under "the policies are equally good" each
/// discordant episode is a fair coin, so the p-value is twice the binomial
/// tail of the smaller count (capped at 1). No discordant episode gives 1.
pub fn mcnemar_exact_p(only_a: usize, only_b: usize) -> f64 {
    let n = only_a + only_b;
    let k = only_a.min(only_b);
    // P(X <= k) for X ~ Binomial(n, 1/2), term by term: C(n, i) / 2^n, in
    // logarithms: 2^-n alone underflows to 0 from n = 1075 on (pooled runs
    // reach that), while the terms near k stay representable.
    let mut log_term = -(n as f64) * std::f64::consts::LN_2;
    let mut log_terms = Vec::with_capacity(k + 1);
    log_terms.push(log_term);
    for i in 0..k {
        log_term += ((n - i) as f64).ln() - ((i + 1) as f64).ln();
        log_terms.push(log_term);
    }
    // log-sum-exp around the largest term (the last: k <= n / 2).
    let top = log_terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let scaled: f64 = log_terms.iter().map(|l| (l - top).exp()).sum();
    (2.0 * (top + scaled.ln()).exp()).min(1.0)
}

/// Paired sign-flip permutation test of "the mean paired difference is 0":
/// under the null each difference is as likely to have the other sign, so
/// the p-value is the fraction of random sign assignments whose mean is at
/// least as far from 0 as the observed one (with the observed assignment
/// counted, so it is never 0). All-zero differences give 1.
pub fn sign_flip_p(differences: &[f64], resamples: usize, seed: u64) -> f64 {
    if differences.is_empty() || resamples == 0 {
        return 1.0;
    }
    let observed = mean(differences.iter().copied()).abs();
    // Equal means up to rounding count as "as far" (ties go to the null).
    let tolerance = 1e-12 * differences.iter().map(|d| d.abs()).sum::<f64>().max(1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let at_least = (0..resamples)
        .filter(|_| {
            let m = differences.iter().map(|d| if rng.random_bool(0.5) { *d } else { -*d }).sum::<f64>() / differences.len() as f64;
            m.abs() >= observed - tolerance
        })
        .count();
    (at_least + 1) as f64 / (resamples + 1) as f64
}

/// Paired percentile bootstrap interval of the mean of `a[i] - b[i]`:
/// episodes are resampled together, so both runs see the same draw.
pub fn paired_bootstrap_interval(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> Option<Interval> {
    debug_assert_eq!(a.len(), b.len());
    let differences: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    bootstrap_mean_interval(&differences, resamples, seed)
}

/// The 95 % intervals of one run's headline metrics, stored in
/// `summary.json` (fractions, as the summary's rates; NE in metres).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIntervals {
    /// Wilson interval of SR.
    pub sr: Interval,
    /// Wilson interval of OSR.
    pub osr: Interval,
    /// Bootstrap interval of mean SPL.
    pub spl: Interval,
    /// Bootstrap interval of mean NE.
    pub ne: Interval,
    /// Bootstrap resamples and seed behind `spl` and `ne`.
    pub resamples: usize,
    pub seed: u64,
}

impl RunIntervals {
    /// Intervals over `records` with the default resamples and seed; `None`
    /// for no records. The records' order does not matter.
    pub fn of(records: &[EpisodeRecord]) -> Option<Self> {
        if records.is_empty() {
            return None;
        }
        let mut sorted: Vec<&EpisodeRecord> = records.iter().collect();
        sorted.sort_by(|a, b| a.id.cmp(&b.id));
        let n = sorted.len();
        let count = |f: fn(&EpisodeRecord) -> bool| sorted.iter().filter(|r| f(r)).count();
        let values = |f: fn(&EpisodeRecord) -> f64| sorted.iter().map(|r| f(r)).collect::<Vec<f64>>();
        let (resamples, seed) = (DEFAULT_RESAMPLES, DEFAULT_SEED);
        Some(RunIntervals {
            sr: wilson_interval(count(|r| r.success), n),
            osr: wilson_interval(count(|r| r.oracle_success), n),
            spl: bootstrap_mean_interval(&values(|r| r.spl), resamples, seed)?,
            ne: bootstrap_mean_interval(&values(|r| r.ne), resamples, seed)?,
            resamples,
            seed,
        })
    }

    /// One line for the run's table, in its units (metres, percent).
    pub fn line(&self) -> String {
        let pct = |i: &Interval| format!("{:.1}-{:.1}", 100.0 * i.lo, 100.0 * i.hi);
        format!(
            "95 % intervals: NE {:.1}-{:.1} m, SR {} %, OSR {} % (Wilson), SPL {} % (NE and SPL: bootstrap over episodes, {} resamples, seed {})\n",
            self.ne.lo,
            self.ne.hi,
            pct(&self.sr),
            pct(&self.osr),
            pct(&self.spl),
            self.resamples,
            self.seed
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_matches_hand_computed_intervals() {
        // 21 / 100: centre (0.21 + z^2 / 200) / (1 + z^2 / 100) = 0.220728, half-width 0.079072.
        let i = wilson_interval(21, 100);
        assert!(close(i.lo, 0.141657, 1e-5) && close(i.hi, 0.299800, 1e-5), "{i:?}");
        // 0 / 100 is not the empty interval the normal approximation gives.
        let zero = wilson_interval(0, 100);
        assert_eq!(zero.lo, 0.0);
        assert!(close(zero.hi, 0.036993, 1e-5), "{zero:?}");
        let all = wilson_interval(100, 100);
        assert!(close(all.lo, 1.0 - 0.036993, 1e-5) && all.hi == 1.0, "{all:?}");
        assert_eq!(wilson_interval(0, 0), Interval { lo: 0.0, hi: 1.0 });
        // Narrower with more episodes at the same rate.
        let (small, large) = (wilson_interval(20, 100), wilson_interval(200, 1000));
        assert!(large.hi - large.lo < small.hi - small.lo);
    }

    #[test]
    fn mcnemar_exact_matches_the_binomial_tail() {
        // 12 vs 6 discordant: 2 * P(X <= 6), X ~ B(18, 1/2) = 2 * 0.118942 = 0.237885.
        assert!(close(mcnemar_exact_p(12, 6), 0.237885, 1e-5));
        assert_eq!(mcnemar_exact_p(6, 12), mcnemar_exact_p(12, 6), "two-sided: symmetric");
        // 10 vs 0: 2 / 1024.
        assert!(close(mcnemar_exact_p(10, 0), 2.0 / 1024.0, 1e-12));
        assert_eq!(mcnemar_exact_p(0, 0), 1.0);
        assert_eq!(mcnemar_exact_p(5, 5), 1.0, "capped at 1");
    }

    /// From 1075 discordant episodes on 2^-n underflows: a balanced pool
    /// must still give 1 and an unbalanced one its exact tail (the values
    /// from exact integer arithmetic), not 0.
    #[test]
    fn mcnemar_exact_survives_large_pooled_comparisons() {
        assert_eq!(mcnemar_exact_p(1000, 1000), 1.0);
        let relative = |p: f64, want: f64| (p - want).abs() <= 1e-9 * want;
        assert!(relative(mcnemar_exact_p(600, 500), 0.0028195449914364275), "{}", mcnemar_exact_p(600, 500));
        assert!(relative(mcnemar_exact_p(900, 1100), 8.457089535503927e-06), "{}", mcnemar_exact_p(900, 1100));
        assert!(relative(mcnemar_exact_p(12, 6), 0.237884521484375), "{}", mcnemar_exact_p(12, 6));
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(quantile_sorted(&v, 0.0), 1.0);
        assert_eq!(quantile_sorted(&v, 1.0), 4.0);
        assert!(close(quantile_sorted(&v, 0.5), 2.5, 1e-12));
        assert!(close(quantile_sorted(&v, 0.025), 1.075, 1e-12));
    }

    #[test]
    fn the_bootstrap_is_seeded_and_covers_the_mean() {
        let values: Vec<f64> = (0..100).map(|i| (i * 37 % 100) as f64).collect();
        let a = bootstrap_mean_interval(&values, 2000, 7).unwrap();
        assert_eq!(a, bootstrap_mean_interval(&values, 2000, 7).unwrap(), "same seed, same interval");
        assert_ne!(a, bootstrap_mean_interval(&values, 2000, 8).unwrap());
        // Mean 49.5, standard error 28.87 / 10 = 2.89: the interval is about +-5.7.
        assert!(a.contains(49.5));
        assert!(close(a.hi - a.lo, 2.0 * 1.96 * 2.887, 1.5), "{a:?}");
        // A constant has no spread.
        assert_eq!(bootstrap_mean_interval(&[3.0; 10], 100, 0), Some(Interval { lo: 3.0, hi: 3.0 }));
        assert_eq!(bootstrap_mean_interval(&[], 100, 0), None);
    }

    #[test]
    fn sign_flips_tell_a_shift_from_noise() {
        // A consistent shift of 1 on 40 pairs: no sign assignment but the
        // observed one (and its mirror) reaches |mean| = 1.
        let shift = vec![1.0; 40];
        assert!(sign_flip_p(&shift, 2000, 0) < 0.01);
        // Differences symmetric around 0: nothing to find.
        let noise: Vec<f64> = (0..40).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 }).collect();
        assert!(sign_flip_p(&noise, 2000, 0) > 0.9);
        assert_eq!(sign_flip_p(&[0.0; 10], 100, 0), 1.0);
        assert_eq!(sign_flip_p(&shift, 500, 3), sign_flip_p(&shift, 500, 3));
    }

    #[test]
    fn paired_intervals_are_narrower_than_the_runs_spread() {
        // Two runs whose episodes vary a lot but whose difference is a steady 2.
        let a: Vec<f64> = (0..100).map(|i| (i * 53 % 100) as f64 * 3.0).collect();
        let b: Vec<f64> = a.iter().enumerate().map(|(i, x)| x - 2.0 + if i % 2 == 0 { 0.5 } else { -0.5 }).collect();
        let paired = paired_bootstrap_interval(&a, &b, 2000, 0).unwrap();
        assert!(paired.contains(2.0) && paired.lo > 1.8 && paired.hi < 2.2, "{paired:?}");
        let single = bootstrap_mean_interval(&a, 2000, 0).unwrap();
        assert!(single.hi - single.lo > 20.0 * (paired.hi - paired.lo));
    }
}
