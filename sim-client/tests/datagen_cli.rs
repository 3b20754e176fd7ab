//! `sim-client datagen --slow-approach` through the real command line: the
//! flag reaches the exported demonstrations, and bad values are refused by
//! name before anything is written.

use std::path::Path;

/// The exported episodes' action codes (`train.json`, OpenFly format).
fn actions(dir: &Path) -> Vec<Vec<u8>> {
    let index: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("train.json")).unwrap()).unwrap();
    index.as_array().unwrap().iter().map(|e| e["action"].as_array().unwrap().iter().map(|a| a.as_u64().unwrap() as u8).collect()).collect()
}

fn datagen(out: &Path, extra: &[&str]) -> anyhow::Result<()> {
    let mut args = vec!["sim-client", "datagen", "--split", "train", "--episodes", "2", "--size", "16", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    worldfly_sim::cli::main_with_args(args)
}

#[test]
fn datagen_slow_approach_flies_the_last_metres_before_each_turn_in_3_m_steps() {
    let t = tempfile::tempdir().unwrap();
    let (plain, slow) = (t.path().join("plain"), t.path().join("slow"));
    datagen(&plain, &[]).unwrap();
    datagen(&slow, &["--slow-approach", "9"]).unwrap();
    let (plain, slow) = (actions(&plain), actions(&slow));
    assert_eq!(plain.len(), slow.len());
    // Codes: 0 Stop, 1 forward 3 m, 2 / 3 turns, 8 / 9 forward 6 / 9 m.
    let forward = |a: u8| matches!(a, 1 | 8 | 9);
    let metres = |ep: &[u8]| ep.iter().map(|&a| match a { 1 => 3, 8 => 6, 9 => 9, _ => 0 }).sum::<u32>();
    for (p, s) in plain.iter().zip(&slow) {
        assert!(s.len() > p.len(), "nothing slowed: {p:?} -> {s:?}");
        assert_eq!(metres(p), metres(s), "the same metres: {p:?} -> {s:?}");
        for w in s.windows(2) {
            if matches!(w[1], 0 | 2 | 3) && forward(w[0]) {
                assert_eq!(w[0], 1, "a forward move before a turn or the Stop is 3 m: {s:?}");
            }
        }
    }
}

#[test]
fn datagen_refuses_a_slow_approach_on_a_test_split_or_out_of_range_by_name() {
    let t = tempfile::tempdir().unwrap();
    let dir = t.path().join("out");
    for (split, value, expect) in [("easy", "9", "--slow-approach applies to the train split only"), ("train", "-3", "invalid --slow-approach -3")] {
        let flag = format!("--slow-approach={value}");
        let args = ["sim-client", "datagen", "--split", split, "--out", dir.to_str().unwrap(), flag.as_str()];
        let e = worldfly_sim::cli::main_with_args(args).unwrap_err();
        assert!(format!("{e:#}").contains(expect), "{split} {value}: {e:#}");
        assert!(!dir.exists(), "{split} {value}: nothing is written");
    }
}
