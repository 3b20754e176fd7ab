//! Split statistics, the paper's Figure 2 for our data: trajectory-length
//! histogram, instruction word-count histogram, most frequent words.
//!
//! The numbers are computed by pure functions (tested); the PNG plots are drawn
//! with plotters' bitmap backend from the same numbers, and `stats.json` holds them.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
// Our `Histogram` (the numbers) shadows the prelude's series type; name that one apart.
use plotters::series::Histogram as BarSeries;
use serde::{Deserialize, Serialize};

use crate::episodes::{Episode, Split};

/// Words too common to say anything about the instructions.
const STOP_WORDS: [&str; 22] = [
    "the", "a", "an", "and", "then", "to", "at", "of", "for", "you", "onto", "into", "by", "on", "in", "near", "about",
    "after", "that", "before", "next", "now",
];

/// A histogram with fixed-width bins starting at `start`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    pub start: f64,
    pub bin_width: f64,
    pub counts: Vec<usize>,
}

impl Histogram {
    pub fn of(values: &[f64], start: f64, bin_width: f64) -> Self {
        let mut counts = Vec::new();
        for v in values {
            let k = ((v - start) / bin_width).floor().max(0.0) as usize;
            if counts.len() <= k {
                counts.resize(k + 1, 0);
            }
            counts[k] += 1;
        }
        Histogram { start, bin_width, counts }
    }
}

/// Everything `stats.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SplitStats {
    pub split: Split,
    pub episodes: usize,
    pub mean_expert_length: f64,
    pub min_expert_length: f64,
    pub max_expert_length: f64,
    pub mean_expert_steps: f64,
    pub max_expert_steps: usize,
    pub mean_words: f64,
    pub vocabulary: usize,
    pub distinct_instructions: usize,
    pub intersections_used: usize,
    pub length_histogram: Histogram,
    pub word_count_histogram: Histogram,
    /// Most frequent words (stop words excluded), with counts.
    pub top_words: Vec<(String, usize)>,
}

impl SplitStats {
    /// The scalar part, for printing.
    pub fn headline(&self) -> serde_json::Value {
        serde_json::json!({
            "split": self.split,
            "episodes": self.episodes,
            "mean_expert_length": self.mean_expert_length,
            "min_expert_length": self.min_expert_length,
            "max_expert_length": self.max_expert_length,
            "mean_expert_steps": self.mean_expert_steps,
            "max_expert_steps": self.max_expert_steps,
            "mean_words": self.mean_words,
            "vocabulary": self.vocabulary,
            "distinct_instructions": self.distinct_instructions,
            "intersections_used": self.intersections_used,
        })
    }
}

/// Lower-case words of an instruction (letters, digits, hyphens).
pub fn words(text: &str) -> Vec<String> {
    text.split(|c: char| !(c.is_alphanumeric() || c == '-')).filter(|w| !w.is_empty()).map(|w| w.to_lowercase()).collect()
}

pub fn compute(episodes: &[Episode], split: Split) -> SplitStats {
    let lengths: Vec<f64> = episodes.iter().map(|e| e.expert_length).collect();
    let word_counts: Vec<f64> = episodes.iter().map(|e| words(&e.instruction).len() as f64).collect();
    let mut freq: HashMap<String, usize> = HashMap::new();
    for e in episodes {
        for w in words(&e.instruction) {
            *freq.entry(w).or_default() += 1;
        }
    }
    let vocabulary = freq.len();
    let mut top: Vec<(String, usize)> = freq.into_iter().filter(|(w, _)| !STOP_WORDS.contains(&w.as_str())).collect();
    top.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    top.truncate(30);
    let n = episodes.len().max(1) as f64;
    let distinct: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instruction.as_str()).collect();
    let inters: std::collections::HashSet<usize> = episodes.iter().map(|e| e.intersection).collect();
    SplitStats {
        split,
        episodes: episodes.len(),
        mean_expert_length: lengths.iter().sum::<f64>() / n,
        min_expert_length: lengths.iter().copied().fold(f64::INFINITY, f64::min),
        max_expert_length: lengths.iter().copied().fold(0.0, f64::max),
        mean_expert_steps: episodes.iter().map(|e| e.expert_actions.len() as f64).sum::<f64>() / n,
        max_expert_steps: episodes.iter().map(|e| e.expert_actions.len()).max().unwrap_or(0),
        mean_words: word_counts.iter().sum::<f64>() / n,
        vocabulary,
        distinct_instructions: distinct.len(),
        intersections_used: inters.len(),
        length_histogram: Histogram::of(&lengths, 0.0, 20.0),
        word_count_histogram: Histogram::of(&word_counts, 0.0, 5.0),
        top_words: top,
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("drawing {path}: {message}")]
    Plot { path: PathBuf, message: String },
    #[error("encoding {path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
}

fn bar_chart(path: &Path, title: &str, x_label: &str, labels: &[String], counts: &[usize]) -> Result<(), StatsError> {
    let err = |e: &dyn std::fmt::Display| StatsError::Plot { path: path.to_path_buf(), message: e.to_string() };
    let root = BitMapBackend::new(path, (900, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let max = counts.iter().copied().max().unwrap_or(1).max(1);
    let n = counts.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(50)
        .build_cartesian_2d((0..n).into_segmented(), 0..(max + max / 10 + 1))
        .map_err(|e| err(&e))?;
    let labels_owned = labels.to_vec();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_desc(x_label)
        .y_desc("count")
        .x_labels(n.min(30))
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(k) | SegmentValue::Exact(k) => labels_owned.get(*k).cloned().unwrap_or_default(),
            SegmentValue::Last => String::new(),
        })
        .x_label_style(("sans-serif", 13).into_font())
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(BarSeries::vertical(&chart).style(RGBColor(60, 110, 190).filled()).margin(2).data(counts.iter().enumerate().map(|(k, c)| (k, *c))))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Horizontal bars with the labels (words) on the y axis, most frequent on top.
fn word_chart(path: &Path, title: &str, words: &[String], counts: &[usize]) -> Result<(), StatsError> {
    let err = |e: &dyn std::fmt::Display| StatsError::Plot { path: path.to_path_buf(), message: e.to_string() };
    let root = BitMapBackend::new(path, (700, 40 + 22 * words.len().max(1) as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let max = counts.iter().copied().max().unwrap_or(1).max(1);
    let n = counts.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(35)
        .y_label_area_size(110)
        .build_cartesian_2d(0..(max + max / 10 + 1), (0..n).into_segmented())
        .map_err(|e| err(&e))?;
    let labels = words.to_vec();
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc("count")
        .y_labels(n)
        .y_label_formatter(&|v| match v {
            // Row 0 is at the bottom: put the most frequent word on top.
            SegmentValue::CenterOf(k) | SegmentValue::Exact(k) => labels.get(n - 1 - *k).cloned().unwrap_or_default(),
            SegmentValue::Last => String::new(),
        })
        .y_label_style(("sans-serif", 14).into_font())
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            BarSeries::horizontal(&chart)
                .style(RGBColor(60, 110, 190).filled())
                .margin(2)
                .data(counts.iter().enumerate().map(|(k, c)| (n - 1 - k, *c))),
        )
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Compute the statistics and write `stats.json` and three PNG plots to `dir`.
pub fn write_stats(episodes: &[Episode], split: Split, dir: &Path) -> Result<SplitStats, StatsError> {
    std::fs::create_dir_all(dir).map_err(|source| StatsError::Io { path: dir.to_path_buf(), source })?;
    let s = compute(episodes, split);
    let bins = |h: &Histogram| -> Vec<String> {
        (0..h.counts.len()).map(|k| format!("{:.0}", h.start + k as f64 * h.bin_width)).collect()
    };
    bar_chart(
        &dir.join("trajectory_length.png"),
        &format!("{split}: expert trajectory length"),
        "metres (bin start)",
        &bins(&s.length_histogram),
        &s.length_histogram.counts,
    )?;
    bar_chart(
        &dir.join("word_count.png"),
        &format!("{split}: instruction word count"),
        "words (bin start)",
        &bins(&s.word_count_histogram),
        &s.word_count_histogram.counts,
    )?;
    let (words, counts): (Vec<String>, Vec<usize>) = s.top_words.iter().cloned().unzip();
    word_chart(&dir.join("top_words.png"), &format!("{split}: most frequent words"), &words, &counts)?;
    let path = dir.join("stats.json");
    let text = serde_json::to_string_pretty(&s).map_err(|source| StatsError::Json { path: path.clone(), source })?;
    std::fs::write(&path, text).map_err(|source| StatsError::Io { path: path.clone(), source })?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_bins_by_floor() {
        let h = Histogram::of(&[0.0, 19.9, 20.0, 65.0], 0.0, 20.0);
        assert_eq!(h.counts, vec![2, 1, 0, 1]);
    }

    #[test]
    fn words_are_lowercased_and_split_on_punctuation() {
        assert_eq!(words("Turn left, then fly 20 meters. Stop near the U-turn!"), vec![
            "turn", "left", "then", "fly", "20", "meters", "stop", "near", "the", "u-turn"
        ]);
    }
}
