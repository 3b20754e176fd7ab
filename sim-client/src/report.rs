//! The report folder of an evaluation run: what a user looks at after
//! `sim-client --split ... --out DIR`.
//!
//! [`write_report`] writes, into a folder (the CLI uses `DIR/report/`):
//!
//! - `maps/<episode>.png`: a top-down map per episode: the buildings of the
//!   city map (grey footprints, the view cropped around the episode), the
//!   expert's path (blue), the agent's path coloured by outcome (green success,
//!   red collision, orange a failed Stop, purple an invalid action, brown the
//!   step cap), the start (black dot) and the goal with its success-radius circle;
//! - `sr_by_length.png`: SR of the short / medium / long thirds of the
//!   episodes by expert route length ([`crate::metrics::length_thirds`], the
//!   paper's path-length analysis);
//! - `report.md`: the summary table (NE m, SR / OSR / SPL %, collision rate,
//!   mean steps, ended-by counts, goal progress), the short / medium / long
//!   breakdown, the chart, where the episodes fail (the start heading and
//!   where the expert's route was left, [`crate::failures`]), and one row per
//!   episode (with its goal progress) linking its map (and its FPV frames when
//!   `--save-frames` wrote them into `DIR/frames/`, see [`crate::frames_out`]);
//! - `failures.json`: that failure breakdown as JSON.
//!
//! Everything is drawn from the run's files plus the episodes and maps of the
//! split: [`write_run_report`] reads `DIR/episodes.jsonl` and
//! `DIR/summary.json`, which is what `sim-client report --run DIR` does after
//! regenerating the split.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::city::CityMap;
use crate::episodes::Episode;
use crate::failures::FailureBreakdown;
use crate::eval::{read_records, EvalError};
use crate::metrics::{goal_progress, length_thirds, EndedBy, EpisodeRecord, GroupMetrics, Summary};
use crate::uncertainty::RunIntervals;

/// Sub-folder of the report holding one map per episode.
pub const MAPS_DIR: &str = "maps";
/// File name of the SR-by-path-length chart.
pub const LENGTH_CHART: &str = "sr_by_length.png";
/// File name of the markdown report.
pub const REPORT_MD: &str = "report.md";
/// File name of the [`FailureBreakdown`] as JSON.
pub const FAILURES_JSON: &str = "failures.json";

/// Metres of free view around everything an episode map shows.
const VIEW_PADDING_M: f64 = 25.0;
/// Side of a map's (square) plotting area, pixels.
const MAP_PLOT_PX: u32 = 640;

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("drawing {path}: {message}")]
    Plot { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
    #[error(transparent)]
    Records(#[from] EvalError),
    #[error("episode {id} is recorded but not in the split given to the report (wrong --split or --seed?)")]
    MissingEpisode { id: String },
    #[error("episode {episode}: no map named {map:?}")]
    UnknownMap { episode: String, map: String },
    #[error("episode {id}: the recorded {field} ({recorded}) differs from the split's ({split}); the split was regenerated with another --seed than the run's")]
    Mismatch { id: String, field: &'static str, recorded: String, split: String },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io { path: path.to_path_buf(), source }
}

fn plot_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> ReportError + '_ {
    move |e| ReportError::Plot { path: path.to_path_buf(), message: e.to_string() }
}

/// A file-name-safe form of an episode id (ids are `easy-00012`; anything
/// else is replaced so a hand-made id can never escape the folder).
pub fn file_stem(id: &str) -> String {
    let s: String = id.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    if s.is_empty() {
        "_".into()
    } else {
        s
    }
}

/// The outcome word and colour of a record, as the maps and the table show it.
fn outcome(r: &EpisodeRecord) -> (&'static str, RGBColor) {
    if r.success {
        return ("success", RGBColor(30, 150, 60));
    }
    match r.ended_by {
        EndedBy::Collision => ("collision", RGBColor(210, 40, 40)),
        EndedBy::Stop => ("stopped short", RGBColor(235, 140, 20)),
        EndedBy::InvalidAction => ("invalid action", RGBColor(140, 60, 180)),
        EndedBy::MaxSteps => ("step cap", RGBColor(140, 90, 40)),
    }
}

/// Check that `episode` is the one `record` was flown on (same goal and
/// expert length), so a report never draws a run over the wrong split.
fn check_match(record: &EpisodeRecord, episode: &Episode) -> Result<(), ReportError> {
    match record.episode_difference(episode.goal, episode.expert_length) {
        None => Ok(()),
        Some(d) => Err(ReportError::Mismatch { id: record.id.clone(), field: d.field, recorded: d.recorded, split: d.other }),
    }
}

/// Sutherland-Hodgman: the part of a convex polygon inside an axis-aligned
/// rectangle. Plotters does not clip to the plotting area, so a building
/// straddling the view would otherwise paint over the axes.
fn clip_to_rect(poly: &[[f64; 2]], min: [f64; 2], max: [f64; 2]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = poly.to_vec();
    // (axis, bound, keep-if-greater)
    for (axis, bound, keep_greater) in [(0, min[0], true), (0, max[0], false), (1, min[1], true), (1, max[1], false)] {
        let inside = |p: &[f64; 2]| if keep_greater { p[axis] >= bound } else { p[axis] <= bound };
        let input = std::mem::take(&mut out);
        for (i, cur) in input.iter().enumerate() {
            let prev = &input[(i + input.len() - 1) % input.len()];
            let cross = |a: &[f64; 2], b: &[f64; 2]| {
                let t = (bound - a[axis]) / (b[axis] - a[axis]);
                [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
            };
            match (inside(prev), inside(cur)) {
                (true, true) => out.push(*cur),
                (true, false) => out.push(cross(prev, cur)),
                (false, true) => {
                    out.push(cross(prev, cur));
                    out.push(*cur);
                }
                (false, false) => {}
            }
        }
        if out.is_empty() {
            break;
        }
    }
    out
}

/// The square view (min, max) around every point, padded.
fn view(points: &[[f64; 2]], radius: f64) -> ([f64; 2], [f64; 2]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let pad = VIEW_PADDING_M + radius;
    let side = (hi[0] - lo[0]).max(hi[1] - lo[1]) + 2.0 * pad;
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    ([centre[0] - side / 2.0, centre[1] - side / 2.0], [centre[0] + side / 2.0, centre[1] + side / 2.0])
}

/// Draw one episode's top-down map to `path`.
pub fn draw_episode_map(path: &Path, record: &EpisodeRecord, episode: &Episode, map: &CityMap, success_radius: f64) -> Result<(), ReportError> {
    let err = plot_err(path);
    let expert: Vec<[f64; 2]> = episode.expert_poses().iter().map(|p| [p.position[0], p.position[1]]).collect();
    let agent: Vec<[f64; 2]> = record.positions.iter().map(|p| [p[0], p[1]]).collect();
    let goal = [episode.goal[0], episode.goal[1]];
    let start = [episode.start.position[0], episode.start.position[1]];
    let mut all = expert.clone();
    all.extend(&agent);
    all.push(goal);
    all.push(start);
    let (lo, hi) = view(&all, success_radius);
    let (caption_px, x_label_px, y_label_px, margin) = (34u32, 40u32, 55u32, 12u32);
    let size = (MAP_PLOT_PX + y_label_px + 2 * margin, MAP_PLOT_PX + caption_px + x_label_px + 2 * margin);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (word, colour) = outcome(record);
    // The end reason only where the outcome word does not already say it.
    let reason = if record.ended_by == EndedBy::Collision { String::new() } else { format!(" ({})", record.ended_by.name()) };
    let caption = format!("{}: {word}{reason}, NE {:.1} m, {} steps, SPL {:.2}", record.id, record.ne, record.steps, record.spl);
    let mut chart = ChartBuilder::on(&root)
        .caption(caption, ("sans-serif", 18))
        .margin(margin)
        .x_label_area_size(x_label_px)
        .y_label_area_size(y_label_px)
        .build_cartesian_2d(lo[0]..hi[0], lo[1]..hi[1])
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x east (m)")
        .y_desc("y north (m)")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(|e| err(&e))?;
    let footprints: Vec<Vec<(f64, f64)>> = map
        .buildings
        .iter()
        .map(|b| clip_to_rect(&b.footprint, lo, hi))
        .filter(|p| p.len() >= 3)
        .map(|p| p.into_iter().map(|v| (v[0], v[1])).collect())
        .collect();
    chart
        .draw_series(footprints.into_iter().map(|p| Polygon::new(p, RGBColor(175, 175, 180).filled())))
        .map_err(|e| err(&e))?;
    let circle: Vec<(f64, f64)> = (0..=72)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / 72.0;
            (goal[0] + success_radius * a.cos(), goal[1] + success_radius * a.sin())
        })
        .collect();
    chart.draw_series(std::iter::once(Polygon::new(circle.clone(), RGBColor(30, 150, 60).mix(0.15).filled()))).map_err(|e| err(&e))?;
    chart
        .draw_series(std::iter::once(PathElement::new(circle, RGBColor(30, 150, 60).stroke_width(1))))
        .map_err(|e| err(&e))?
        .label(format!("goal, {success_radius} m radius"))
        .legend(|(x, y)| Circle::new((x + 10, y), 5, RGBColor(30, 150, 60).stroke_width(1)));
    chart
        // Wide and light, under the agent's path: visible where the two coincide.
        .draw_series(LineSeries::new(expert.iter().map(|p| (p[0], p[1])), RGBColor(110, 150, 235).stroke_width(7)))
        .map_err(|e| err(&e))?
        .label("expert")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RGBColor(110, 150, 235).stroke_width(7)));
    chart
        .draw_series(LineSeries::new(agent.iter().map(|p| (p[0], p[1])), colour.stroke_width(3)))
        .map_err(|e| err(&e))?
        .label(format!("agent: {word}"))
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3)));
    chart
        .draw_series(agent.iter().map(|p| Circle::new((p[0], p[1]), 2, colour.filled())))
        .map_err(|e| err(&e))?;
    if record.ended_by == EndedBy::Collision {
        if let Some(last) = agent.last() {
            chart.draw_series(std::iter::once(Cross::new((last[0], last[1]), 7, colour.stroke_width(3)))).map_err(|e| err(&e))?;
        }
    }
    chart
        .draw_series(std::iter::once(Circle::new((start[0], start[1]), 6, BLACK.filled())))
        .map_err(|e| err(&e))?
        .label("start")
        .legend(|(x, y)| Circle::new((x + 10, y), 5, BLACK.filled()));
    chart
        .draw_series(std::iter::once(TriangleMarker::new((goal[0], goal[1]), 8, RGBColor(30, 150, 60).filled())))
        .map_err(|e| err(&e))?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The expert-length range of a third, for labels (`"-"` when it is empty).
fn length_range(group: &[&EpisodeRecord]) -> String {
    let lengths = group.iter().map(|r| r.expert_length);
    let lo = lengths.clone().fold(f64::INFINITY, f64::min);
    let hi = lengths.fold(f64::NEG_INFINITY, f64::max);
    if group.is_empty() {
        "-".into()
    } else if format!("{lo:.0}") == format!("{hi:.0}") {
        format!("{lo:.0} m")
    } else {
        format!("{lo:.0}-{hi:.0} m")
    }
}

/// Draw the SR bars of the short / medium / long thirds to `path`.
pub fn draw_length_chart(path: &Path, summary: &Summary, records: &[EpisodeRecord]) -> Result<(), ReportError> {
    let err = plot_err(path);
    let thirds = length_thirds(records);
    let groups = [&summary.by_length.short, &summary.by_length.medium, &summary.by_length.long];
    let labels: Vec<String> = ["short", "medium", "long"]
        .iter()
        .zip(&thirds)
        .zip(groups)
        .map(|((name, g), m)| format!("{name} ({}, n={})", length_range(g), m.episodes))
        .collect();
    let root = BitMapBackend::new(path, (760, 460)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{} / {}: SR by expert path length", summary.split, summary.policy), ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(40)
        .y_label_area_size(55)
        // 0..2 segmented is three segments, 0, 1 and 2.
        .build_cartesian_2d((0usize..2).into_segmented(), 0.0f64..112.0)
        .map_err(|e| err(&e))?;
    let names = labels.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        // Only the labelled grid lines (light lines would be every 1%).
        .light_line_style(WHITE)
        .y_desc("SR (%)")
        .x_labels(3)
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(k) | SegmentValue::Exact(k) => names.get(*k).cloned().unwrap_or_default(),
            SegmentValue::Last => String::new(),
        })
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| err(&e))?;
    let bar_colour = RGBColor(60, 110, 190);
    chart
        .draw_series(
            plotters::series::Histogram::vertical(&chart)
                .style(bar_colour.filled())
                .margin(30)
                .data(groups.iter().enumerate().map(|(k, g)| (k, 100.0 * g.sr))),
        )
        .map_err(|e| err(&e))?;
    let value_style = TextStyle::from(("sans-serif", 15).into_font()).pos(Pos::new(HPos::Center, VPos::Bottom));
    chart
        .draw_series(groups.iter().enumerate().map(|(k, g)| {
            Text::new(format!("{:.1}%", 100.0 * g.sr), (SegmentValue::CenterOf(k), 100.0 * g.sr + 1.0), value_style.clone())
        }))
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

fn group_row(name: &str, range: &str, g: &GroupMetrics) -> String {
    format!("| {name} | {range} | {} | {:.2} | {:.1} | {:.2} |\n", g.episodes, g.ne, 100.0 * g.sr, 100.0 * g.spl)
}

/// The markdown text of the report. `frames` gives, per record, the markdown
/// links to its saved frame sheets (none without `--save-frames`).
fn markdown(summary: &Summary, records: &[EpisodeRecord], failures: &FailureBreakdown, frames: &dyn Fn(&EpisodeRecord) -> Vec<String>) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Evaluation report: {} / {}\n", summary.split, summary.policy);
    let _ = writeln!(s, "{} episodes, success radius {} m.", summary.episodes, summary.success_radius);
    s.push_str("\n| NE (m) | SR (%) | OSR (%) | SPL (%) | Collision (%) | Mean steps | nDTW (%) |\n|---:|---:|---:|---:|---:|---:|---:|\n");
    let _ = writeln!(
        s,
        "| {:.2} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {} |",
        summary.ne,
        100.0 * summary.sr,
        100.0 * summary.osr,
        100.0 * summary.spl,
        100.0 * summary.collision_rate,
        summary.mean_steps,
        summary.ndtw.map_or("-".into(), |n| format!("{:.1}", 100.0 * n))
    );
    let e = &summary.ended_by;
    let _ = writeln!(
        s,
        "\nEnded by: stop {}, invalid_action {}, collision {}, max_steps {}.",
        e.stop, e.invalid_action, e.collision, e.max_steps
    );
    // The end-of-run table as the CLI printed it (it also carries the run
    // metadata: model, action voting, imagination quality, when present).
    let _ = writeln!(s, "\nAs printed at the end of the run:\n\n```text\n{}```", summary.table());
    let thirds = length_thirds(records);
    s.push_str("\n## By expert path length (thirds)\n\n| length | expert L | episodes | NE (m) | SR (%) | SPL (%) |\n|---|---|---:|---:|---:|---:|\n");
    let b = &summary.by_length;
    for ((name, g), third) in [("short", &b.short), ("medium", &b.medium), ("long", &b.long)].into_iter().zip(&thirds) {
        s.push_str(&group_row(name, &length_range(third), g));
    }
    let _ = writeln!(s, "\n![SR by path length]({LENGTH_CHART})\n");
    let _ = writeln!(s, "{}", failures.markdown());
    s.push_str("## Episodes\n\nMaps: grey buildings, the expert path wide in light blue, the agent's path coloured by outcome ");
    s.push_str("(green success, red collision, orange stopped short, purple invalid action, brown step cap), ");
    s.push_str("black dot the start, green circle the success radius around the goal.\n\n");
    s.push_str("| episode | outcome | ended by | NE (m) | progress (m) | steps | SPL | L (m) | P (m) | map | frames |\n|---|---|---|---:|---:|---:|---:|---:|---:|---|---|\n");
    let mut sorted: Vec<&EpisodeRecord> = records.iter().collect();
    sorted.sort_by(|a, b| a.id.cmp(&b.id));
    for r in sorted {
        let stem = file_stem(&r.id);
        let links = frames(r);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:+.1} | {} | {:.2} | {:.1} | {:.1} | [map]({MAPS_DIR}/{stem}.png) | {} |",
            r.id,
            outcome(r).0,
            r.ended_by.name(),
            r.ne,
            goal_progress(&r.positions, r.goal) + 0.0,
            r.steps,
            r.spl,
            r.expert_length,
            // + 0.0: an empty f64 sum is -0.0, which would print as "-0.0".
            r.path_length + 0.0,
            if links.is_empty() { "-".into() } else { links.join(" ") }
        );
    }
    s
}

/// Write the report folder `dir` (created if needed) for `records`, drawing
/// each record's episode (looked up by id in `episodes`) on its map (by name in
/// `maps`). `frames_dir`, when given, is where `--save-frames` wrote the FPV
/// strips ([`crate::frames_out`]); existing ones are linked from `report.md`.
/// Returns the path of `report.md`.
pub fn write_report(
    dir: &Path,
    summary: &Summary,
    records: &[EpisodeRecord],
    episodes: &[Episode],
    maps: &[&CityMap],
    frames_dir: Option<&Path>,
) -> Result<PathBuf, ReportError> {
    let maps_dir = dir.join(MAPS_DIR);
    std::fs::create_dir_all(&maps_dir).map_err(io_err(&maps_dir))?;
    for r in records {
        let episode = episodes.iter().find(|e| e.id == r.id).ok_or_else(|| ReportError::MissingEpisode { id: r.id.clone() })?;
        check_match(r, episode)?;
        let map = maps
            .iter()
            .find(|m| m.name == episode.map)
            .ok_or_else(|| ReportError::UnknownMap { episode: episode.id.clone(), map: episode.map.clone() })?;
        draw_episode_map(&maps_dir.join(format!("{}.png", file_stem(&r.id))), r, episode, map, summary.success_radius)?;
    }
    draw_length_chart(&dir.join(LENGTH_CHART), summary, records)?;
    let frames = |r: &EpisodeRecord| -> Vec<String> {
        let Some(fd) = frames_dir else { return Vec::new() };
        ["fpv", "imagined"]
            .into_iter()
            .zip(crate::frames_out::files_of(fd, &r.id))
            .filter(|(_, p)| p.is_file())
            .map(|(label, p)| format!("[{label}]({})", relative_link(dir, &p)))
            .collect()
    };
    let failures = FailureBreakdown::of(records, episodes);
    let json_path = dir.join(FAILURES_JSON);
    let json = serde_json::to_string_pretty(&failures).map_err(|source| ReportError::Json { path: json_path.clone(), source })?;
    std::fs::write(&json_path, json + "\n").map_err(io_err(&json_path))?;
    let path = dir.join(REPORT_MD);
    std::fs::write(&path, markdown(summary, records, &failures, &frames)).map_err(io_err(&path))?;
    Ok(path)
}

/// A markdown link from the report folder to `target`: relative when both
/// live under the same run folder (`../frames/x.png`), else absolute.
fn relative_link(report_dir: &Path, target: &Path) -> String {
    match report_dir.parent().and_then(|run| target.strip_prefix(run).ok()) {
        Some(rest) => format!("../{}", rest.display()),
        None => target.display().to_string(),
    }
}

/// The report of a finished run folder: reads `run_dir/episodes.jsonl` and
/// `run_dir/summary.json` and writes `run_dir/report/` (linking
/// `run_dir/frames/` when present). `episodes` and `maps` are the run's split
/// and benchmark maps.
pub fn write_run_report(run_dir: &Path, episodes: &[Episode], maps: &[&CityMap]) -> Result<PathBuf, ReportError> {
    let records = read_records(&run_dir.join("episodes.jsonl"))?;
    let summary_path = run_dir.join("summary.json");
    let text = std::fs::read_to_string(&summary_path).map_err(io_err(&summary_path))?;
    let mut summary: Summary = serde_json::from_str(&text).map_err(|source| ReportError::Json { path: summary_path.clone(), source })?;
    // A run stopped midway (or written before intervals existed) has a
    // summary without them; the records give them.
    if summary.intervals.is_none() {
        summary.intervals = RunIntervals::of(&records);
    }
    let frames = run_dir.join(crate::frames_out::FRAMES_DIR);
    write_report(&run_dir.join("report"), &summary, &records, episodes, maps, frames.is_dir().then_some(frames.as_path()))
}

/// The split name and episode seed a run folder was evaluated on, from its
/// `summary.json`.
pub fn run_episode_set(run_dir: &Path) -> Result<(String, u64), ReportError> {
    let path = run_dir.join("summary.json");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    let summary: Summary = serde_json::from_str(&text).map_err(|source| ReportError::Json { path: path.clone(), source })?;
    Ok((summary.split, summary.episode_seed))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episodes::Split;
    use crate::eval::{run_split, EvalConfig, EvalRun};
    use crate::policy::ExpertPolicy;

    #[test]
    fn clipping_keeps_the_inside_part() {
        let square = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]];
        let clipped = clip_to_rect(&square, [0.0, 0.0], [5.0, 5.0]);
        let mut got: Vec<(i64, i64)> = clipped.iter().map(|p| (p[0].round() as i64, p[1].round() as i64)).collect();
        got.sort();
        got.dedup();
        assert_eq!(got, vec![(0, 0), (0, 1), (1, 0), (1, 1)]);
        assert!(clip_to_rect(&square, [3.0, 3.0], [5.0, 5.0]).is_empty());
        assert_eq!(clip_to_rect(&square, [-5.0, -5.0], [5.0, 5.0]).len(), 4);
    }

    #[test]
    fn file_stems_stay_in_the_folder() {
        assert_eq!(file_stem("easy-00012"), "easy-00012");
        assert_eq!(file_stem("../x/y"), "___x_y");
        assert_eq!(file_stem(""), "_");
    }

    /// Every `](target)` of a markdown text.
    fn links(md: &str) -> Vec<String> {
        md.split("](").skip(1).filter_map(|rest| rest.split(')').next()).map(str::to_string).collect()
    }

    #[test]
    fn a_two_episode_expert_run_gets_maps_a_chart_and_a_linked_report() {
        let b = crate::splits::two_map_test_benchmark("r");
        let eps = b.generate(Split::Hard, 0, 2).unwrap();
        let run_dir = tempfile::tempdir().unwrap();
        let world = |e: &Episode| b.context(&e.map).map(|c| (c.kinematics(), None));
        let run = EvalRun {
            split: "hard",
            episode_seed: 0,
            policy_seed: None,
            config: EvalConfig::default(),
            out_dir: Some(run_dir.path()),
            resume: false,
            progress: None,
        };
        let summary = run_split(&run, &mut ExpertPolicy::default(), &eps, &world).unwrap();
        assert_eq!(summary.episodes, 2);
        let map_refs: Vec<&CityMap> = b.contexts.iter().map(|c| &c.map).collect();
        // --save-frames output for the first episode only: only it gets frame links.
        let mut frames = crate::frames_out::EpisodeFrames::new(eps[0].id.clone());
        frames.push_observation(0, &image::RgbImage::new(8, 6));
        frames.push_imagined(0, &[image::RgbImage::new(4, 3)], &[]);
        frames.write(&run_dir.path().join(crate::frames_out::FRAMES_DIR)).unwrap();
        let md_path = write_run_report(run_dir.path(), &eps, &map_refs).unwrap();
        assert_eq!(md_path, run_dir.path().join("report").join(REPORT_MD));
        let md = std::fs::read_to_string(&md_path).unwrap();
        assert!(md.contains("| NE (m) | SR (%) | OSR (%) | SPL (%)"));
        assert!(md.contains("| 100.0 |"), "the expert's SR: {md}");
        assert!(md.contains("Ended by: stop 2"));
        // Where the episodes fail: the expert has its own heading and finishes.
        assert!(md.contains("## Where the episodes fail") && md.contains("| finished (success) | 2 | 100.0 | 0 |"), "{md}");
        let failures: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(md_path.with_file_name(FAILURES_JSON)).unwrap()).unwrap();
        assert_eq!(failures["start_heading_right"]["successes"], 2);
        let targets = links(&md);
        assert_eq!(targets.len(), 5, "the chart, two maps, one FPV and one imagined sheet: {targets:?}");
        assert!(targets.contains(&format!("../frames/{}-imagined.png", eps[0].id)), "{targets:?}");
        for t in targets {
            let file = md_path.parent().unwrap().join(&t);
            let img = image::open(&file).unwrap_or_else(|e| panic!("{t}: {e}"));
            if !t.starts_with("../frames/") {
                assert!(img.width() > 300 && img.height() > 300, "{t}");
            }
        }
        // The same report from the files again is byte-identical (deterministic drawing).
        let again = std::fs::read(run_dir.path().join("report").join(MAPS_DIR).join(format!("{}.png", eps[0].id))).unwrap();
        write_run_report(run_dir.path(), &eps, &map_refs).unwrap();
        assert_eq!(again, std::fs::read(run_dir.path().join("report").join(MAPS_DIR).join(format!("{}.png", eps[0].id))).unwrap());
        // A split regenerated with another seed is refused, naming the field.
        let other = b.generate(Split::Hard, 1, 2).unwrap();
        match write_run_report(run_dir.path(), &other, &map_refs) {
            Err(ReportError::Mismatch { field, .. }) => assert!(field == "goal" || field == "expert_length"),
            Err(ReportError::MissingEpisode { .. }) => {}
            other => panic!("expected a mismatch, got {other:?}"),
        }
        assert!(matches!(write_run_report(run_dir.path(), &eps[..1], &map_refs), Err(ReportError::MissingEpisode { .. })));
        assert!(matches!(write_run_report(run_dir.path(), &eps, &[]), Err(ReportError::UnknownMap { .. })));
        // A summary without intervals (a run stopped midway, or an older one)
        // still gets them in the report, from the records.
        assert!(md.contains("95 % intervals: NE "), "{md}");
        let summary_path = run_dir.path().join("summary.json");
        let stripped = Summary { intervals: None, ..summary };
        std::fs::write(&summary_path, serde_json::to_string(&stripped).unwrap()).unwrap();
        let md_path = write_run_report(run_dir.path(), &eps, &map_refs).unwrap();
        assert_eq!(std::fs::read_to_string(&md_path).unwrap(), md);
    }
}
