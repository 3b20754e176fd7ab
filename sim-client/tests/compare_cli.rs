//! `sim-client compare` through the real command line: the expert and the
//! random policy on the same four TEST-EASY episodes, each run's summary
//! carrying its 95 % intervals, then their paired comparison; runs on other
//! episodes are refused by name.

use worldfly_sim::compare::{Comparison, Run};
use worldfly_sim::metrics::Summary;

fn run(args: &[&str]) -> anyhow::Result<()> {
    let mut full = vec!["sim-client"];
    full.extend_from_slice(args);
    worldfly_sim::cli::main_with_args(full)
}

#[test]
fn the_expert_and_random_compare_on_the_same_episodes() {
    let out = tempfile::tempdir().unwrap();
    let dir = |name: &str| out.path().join(name).to_str().unwrap().to_string();
    for (policy, episodes) in [("expert", "4"), ("random", "4"), ("random", "3")] {
        let d = dir(&format!("{policy}-{episodes}"));
        run(&["--split", "easy", "--policy", policy, "--episodes", episodes, "--out", &d]).unwrap();
    }
    let text = std::fs::read_to_string(out.path().join("expert-4").join("summary.json")).unwrap();
    let summary: Summary = serde_json::from_str(&text).unwrap();
    let intervals = summary.intervals.expect("summary.json carries the intervals");
    assert_eq!(summary.sr, 1.0);
    assert!(intervals.sr.hi == 1.0 && intervals.sr.lo < 0.6, "four episodes say little: {intervals:?}");

    let (expert, random) = (dir("expert-4"), dir("random-4"));
    run(&["compare", &expert, &random]).unwrap();
    run(&["compare", &expert, &random, "--json", "--resamples", "200", "--seed", "3"]).unwrap();
    let c = Comparison::of(&Run::load(expert.as_ref()).unwrap(), &Run::load(random.as_ref()).unwrap(), 200, 3).unwrap();
    let sr = &c.metrics[1];
    assert_eq!((sr.metric, sr.a, sr.b, c.episodes), ("SR", 100.0, 0.0, 4));
    // 4 against 0 discordant episodes: p = 2 / 16, not significant.
    assert!((sr.p_value - 0.125).abs() < 1e-12 && !sr.significant(), "{sr:?}");

    let err = run(&["compare", &expert, &dir("random-3")]).unwrap_err();
    assert!(format!("{err:#}").contains("episodes: 1 only in A (easy-0003)"), "{err:#}");
    // Comma-separated folders pool into one side; the same split twice is refused.
    let err = run(&["compare", &format!("{expert},{}", dir("random-3")), &random]).unwrap_err();
    assert!(format!("{err:#}").contains("are both easy"), "{err:#}");
    let err = run(&["compare", &expert, &dir("missing")]).unwrap_err();
    assert!(format!("{err:#}").contains("summary.json"), "{err:#}");
}
