//! `sim-client perturb` through the real command line: bad parameters are
//! refused by name before any episode is generated or any file written.

#[test]
fn perturb_refuses_zero_forks_and_zero_moves_by_flag_name() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("perturb");
    for (flag, expect) in [("--forks", "--forks must be at least 1"), ("--max-perturbation", "--max-perturbation must be at least 1")] {
        let args = ["sim-client", "perturb", "--out", dir.to_str().unwrap(), flag, "0"];
        let e = worldfly_sim::cli::main_with_args(args).unwrap_err();
        assert!(format!("{e:#}").contains(expect), "{flag}: {e:#}");
        assert!(!dir.exists(), "{flag}: nothing is written");
    }
}

/// `--off-axis-cost` below 1 (the planner's heuristic would no longer be a
/// lower bound) is refused by name by both fork-and-recover commands, before
/// any episode is generated, any server is called or any file is written.
#[test]
fn perturb_and_takeover_refuse_an_off_axis_cost_below_one_by_name() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("forked");
    for command in ["perturb", "takeover"] {
        // Port 9 (discard): a takeover that got past the check would fail to connect instead.
        let args = ["sim-client", command, "--out", dir.to_str().unwrap(), "--off-axis-cost", "0.5", "--server", "http://127.0.0.1:9"];
        let args: Vec<&str> = if command == "perturb" { args[..6].to_vec() } else { args.to_vec() };
        let e = worldfly_sim::cli::main_with_args(args).unwrap_err();
        assert!(format!("{e:#}").contains("invalid --off-axis-cost 0.5"), "{command}: {e:#}");
        assert!(!dir.exists(), "{command}: nothing is written");
    }
}
