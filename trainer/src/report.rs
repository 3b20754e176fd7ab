//! Feedback: the JSONL training log and the loss-curve PNG.

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::atomic;
use crate::error::{Result, TrainerError};

/// One line of `training_log.jsonl`: the values of a logged step.
/// `step` counts updates done (1 = after the first update).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogEntry {
    pub step: u64,
    pub loss: f64,
    /// `L_W` (absent for `action-only`).
    pub loss_world: Option<f64>,
    /// `L_A`.
    pub loss_action: f64,
    /// Learning rate the update used.
    pub lr: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Throughput over the steps since the previous log line.
    pub samples_per_s: f64,
    /// Wall seconds since this process started training.
    pub elapsed_s: f64,
}

/// Reads a JSONL log; a torn last line (a kill mid-write) is dropped.
pub fn read_log(path: &Path) -> Result<Vec<LogEntry>> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(Vec::new()) };
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        match serde_json::from_str::<LogEntry>(line) {
            Ok(e) => out.push(e),
            Err(_) if i + 1 == lines.len() => break,
            Err(source) => return Err(TrainerError::Json { path: path.to_path_buf(), source }),
        }
    }
    Ok(out)
}

/// Rewrites the log keeping only entries up to `step` (used on resume, so the
/// log continues exactly where the checkpoint is).
pub fn truncate_log(path: &Path, step: u64) -> Result<Vec<LogEntry>> {
    let kept: Vec<LogEntry> = read_log(path)?.into_iter().filter(|e| e.step <= step).collect();
    write_log(path, &kept)?;
    Ok(kept)
}

/// Writes `entries` as a JSONL log (atomically), replacing any file at `path`.
pub fn write_log(path: &Path, entries: &[LogEntry]) -> Result<()> {
    let mut bytes = Vec::new();
    for e in entries {
        serde_json::to_writer(&mut bytes, e).map_err(|source| TrainerError::Json { path: path.to_path_buf(), source })?;
        bytes.push(b'\n');
    }
    atomic::write_file(path, &bytes)
}

/// Appends one entry and flushes it to disk.
pub fn append_log(path: &Path, entry: &LogEntry) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| TrainerError::io(path, e))?;
    let mut line = serde_json::to_vec(entry).map_err(|source| TrainerError::Json { path: path.to_path_buf(), source })?;
    line.push(b'\n');
    f.write_all(&line).map_err(|e| TrainerError::io(path, e))?;
    f.sync_data().map_err(|e| TrainerError::io(path, e))
}

/// Draws the loss curve (total, and the world/action terms when present)
/// over the steps, with a moving average, into a PNG.
pub fn plot_loss_curve(path: &Path, log: &[LogEntry], title: &str) -> Result<()> {
    use plotters::prelude::*;
    let perr = |e: &dyn std::fmt::Display| TrainerError::Plot { path: path.to_path_buf(), reason: e.to_string() };
    if log.is_empty() {
        return Err(perr(&"empty training log"));
    }
    let max_step = log.iter().map(|e| e.step).max().unwrap_or(1).max(1) as f64;
    let values = log.iter().flat_map(|e| [Some(e.loss), e.loss_world, Some(e.loss_action)]).flatten().filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = values.fold((f64::INFINITY, 0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo, hi) } else { (0.0, 1.0) };
    // Linear axis: flow-matching losses stay within about a decade, where a
    // log axis gets too few labelled ticks to read.
    let (lo, hi) = ((lo - 0.05 * (hi - lo)).max(0.0), hi + 0.05 * (hi - lo));
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| perr(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..max_step, lo..hi)
        .map_err(|e| perr(&e))?;
    chart.configure_mesh().x_desc("step").y_desc("flow-matching loss").y_labels(10).y_label_formatter(&|v| format!("{v:.3}")).draw().map_err(|e| perr(&e))?;
    let smooth = |xs: Vec<(f64, f64)>| -> Vec<(f64, f64)> {
        let w = (xs.len() / 25).max(1);
        (0..xs.len())
            .map(|i| {
                let a = i.saturating_sub(w);
                let s = &xs[a..=i];
                (xs[i].0, s.iter().map(|p| p.1).sum::<f64>() / s.len() as f64)
            })
            .collect()
    };
    type Series<'a> = (&'a str, RGBColor, Vec<(f64, f64)>);
    let series: Vec<Series> = vec![
        ("total", RGBColor(30, 30, 30), log.iter().map(|e| (e.step as f64, e.loss)).collect()),
        ("L_W (world)", RGBColor(30, 100, 200), log.iter().filter_map(|e| e.loss_world.map(|w| (e.step as f64, w))).collect()),
        ("L_A (action)", RGBColor(200, 60, 40), log.iter().map(|e| (e.step as f64, e.loss_action)).collect()),
    ];
    for (name, color, pts) in series {
        let pts: Vec<(f64, f64)> = pts.into_iter().filter(|p| p.1.is_finite() && p.1 > 0.0).collect();
        if pts.is_empty() {
            continue;
        }
        chart.draw_series(LineSeries::new(pts.clone(), color.mix(0.25))).map_err(|e| perr(&e))?;
        chart
            .draw_series(LineSeries::new(smooth(pts), color.stroke_width(2)))
            .map_err(|e| perr(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart.configure_series_labels().position(SeriesLabelPosition::UpperRight).background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(|e| perr(&e))?;
    root.present().map_err(|e| perr(&e))?;
    Ok(())
}
