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
