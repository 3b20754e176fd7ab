//! The report and `--save-frames` through the real command line: an expert run
//! on two TEST-EASY episodes writes the report folder and the frame sheets, and
//! `sim-client report --run DIR` regenerates the same report from the files.

use std::path::Path;

fn run(args: &[&str]) {
    let mut full = vec!["sim-client"];
    full.extend_from_slice(args);
    worldfly_sim::cli::main_with_args(full).unwrap_or_else(|e| panic!("sim-client {args:?}: {e:#}"));
}

/// Every `](target)` of a markdown text.
fn links(md: &str) -> Vec<String> {
    md.split("](").skip(1).filter_map(|rest| rest.split(')').next()).map(str::to_string).collect()
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn an_expert_run_writes_the_report_and_frames_and_report_regenerates_it() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().to_str().unwrap();
    run(&["--split", "easy", "--policy", "expert", "--episodes", "2", "--out", dir, "--save-frames"]);
    let md_path = out.path().join("report").join("report.md");
    let md = String::from_utf8(read(&md_path)).unwrap();
    let targets = links(&md);
    // The chart, two maps and two FPV sheets (the expert has no imagination).
    assert_eq!(targets.len(), 5, "{targets:?}");
    for t in &targets {
        let img = image::load_from_memory(&read(&md_path.parent().unwrap().join(t))).unwrap_or_else(|e| panic!("{t}: {e}"));
        assert!(img.width() > 0 && img.height() > 0);
    }
    for id in ["easy-0000", "easy-0001"] {
        assert!(out.path().join("frames").join(format!("{id}.json")).is_file(), "{id}");
        assert!(md.contains(&format!("| {id} | success | stop |")), "{md}");
    }
    let map = out.path().join("report").join("maps").join("easy-0001.png");
    let before = read(&map);
    std::fs::remove_dir_all(out.path().join("report")).unwrap();
    run(&["report", "--run", dir]);
    assert_eq!(read(&md_path), md.as_bytes(), "report --run rewrites the same report.md");
    assert_eq!(read(&map), before, "and the same maps");
}

/// A run on another episode set (`--seed 3`; TEST-HARD, whose other sets
/// need no canonical train split to stay clear of, so the debug build stays
/// fast) records its seed: `report
/// --run` regenerates that set without being told, `--resume` with the
/// canonical seed (or another policy) is refused, and `compare` keeps the
/// two sets apart.
#[test]
fn the_episode_seed_is_recorded_and_followed() {
    let out = tempfile::tempdir().unwrap();
    let (seeded, canonical) = (out.path().join("seed3"), out.path().join("seed0"));
    let (s3, s0) = (seeded.to_str().unwrap(), canonical.to_str().unwrap());
    run(&["--split", "hard", "--policy", "expert", "--episodes", "2", "--seed", "3", "--out", s3]);
    run(&["--split", "hard", "--policy", "expert", "--episodes", "2", "--out", s0]);
    let summary: worldfly_sim::metrics::Summary = serde_json::from_slice(&read(&seeded.join("summary.json"))).unwrap();
    assert_eq!(summary.episode_seed, 3);
    assert!(summary.table().starts_with("split hard (episode seed 3) |"), "{}", summary.table());
    let md = read(&seeded.join("report").join("report.md"));
    std::fs::remove_dir_all(seeded.join("report")).unwrap();
    run(&["report", "--run", s3]);
    assert_eq!(read(&seeded.join("report").join("report.md")), md);

    let mut full = vec!["sim-client", "--split", "hard", "--policy", "expert", "--episodes", "2", "--out", s3, "--resume"];
    let err = worldfly_sim::cli::main_with_args(full.clone()).unwrap_err();
    assert!(format!("{err:#}").contains("recorded with --seed 3 (this run: 0)"), "{err:#}");
    full.extend(["--seed", "3"]);
    worldfly_sim::cli::main_with_args(full).unwrap();
    // Another local policy (or split) is refused as well, not mixed in.
    let other = ["sim-client", "--split", "hard", "--policy", "random", "--episodes", "2", "--out", s0, "--resume"];
    let err = worldfly_sim::cli::main_with_args(other).unwrap_err();
    assert!(format!("{err:#}").contains("--policy expert (this run: random)"), "{err:#}");
    // And without --resume the finished run is not emptied.
    let err = worldfly_sim::cli::main_with_args(["sim-client", "--split", "hard", "--policy", "expert", "--episodes", "2", "--out", s0]).unwrap_err();
    assert!(format!("{err:#}").contains("pass --resume"), "{err:#}");

    // The two episode sets pool into one side of four episodes, and neither
    // pairs with the other.
    let both = format!("{s0},{s3}");
    let err = worldfly_sim::cli::main_with_args(["sim-client", "compare", s0, s3]).unwrap_err();
    assert!(format!("{err:#}").contains("split: A is hard, B is hard@seed3"), "{err:#}");
    worldfly_sim::cli::main_with_args(["sim-client", "compare", &both, &both]).unwrap();
    let err = worldfly_sim::cli::main_with_args(["sim-client", "compare", &format!("{s3},{s3}"), &both]).unwrap_err();
    assert!(format!("{err:#}").contains("are both hard@seed3"), "{err:#}");
}
