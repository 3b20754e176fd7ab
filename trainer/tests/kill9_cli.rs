//! `kill -9` of a real `trainer` process, then `trainer --resume`.
//!
//! `training.rs` stops a run in-process at a chosen step (`halt_after_step`);
//! this test kills the binary with SIGKILL wherever it happens to be: in an
//! update, writing the log, or half-way through writing a checkpoint. The
//! resumed run must then finish with the uninterrupted run's step count,
//! learning-rate schedule, losses and weights, bit for bit.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use worldfly_trainer::report::read_log;

const STEPS: u64 = 30;
/// Log lines (= updates, logged every step) to wait for before the kill:
/// past the checkpoints at steps 5 and 10, so there is one to resume from.
const KILL_AFTER_LOGGED: usize = 13;

fn trainer(data: &Path, root: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_trainer"));
    cmd.args(["--data"]).arg(data);
    cmd.args(["--out"]).arg(root.join("model"));
    cmd.args(["--work-dir"]).arg(root.join("work"));
    cmd.args(["--preset", "tiny", "--steps", &STEPS.to_string(), "--checkpoint-every", "5", "--log-every", "1"]);
    cmd.args(["--vae-steps", "4", "--seed", "7", "--holdout-fraction", "0.2", "--matmul-threads", "1", "--no-progress"]);
    cmd.env("RAYON_NUM_THREADS", "1").stdout(Stdio::null()).stderr(Stdio::piped());
    cmd
}

fn run_to_end(mut cmd: Command, what: &str) {
    let out = cmd.output().unwrap_or_else(|e| panic!("{what}: cannot start the trainer: {e}"));
    assert!(out.status.success(), "{what} failed ({}):\n{}", out.status, String::from_utf8_lossy(&out.stderr));
}

fn logged_lines(log: &Path) -> usize {
    std::fs::read_to_string(log).map(|s| s.lines().count()).unwrap_or(0)
}

#[test]
fn sigkill_mid_run_then_resume_reproduces_the_uninterrupted_run() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let data = tmp.path().join("data");
    common::make_dataset(&data, 4, 6);

    // The uninterrupted run (it also makes the tokenizer, VAE and latents).
    let reference = tmp.path().join("ref");
    run_to_end(trainer(&data, &reference), "the uninterrupted run");
    let ref_log = read_log(&reference.join("work/training_log.jsonl")).expect("reference log");
    assert_eq!(ref_log.len() as u64, STEPS);

    // The same run with the same stages, killed with SIGKILL mid-training.
    let killed = tmp.path().join("killed");
    common::copy_stages(&reference.join("work"), &killed.join("work"));
    let log_path = killed.join("work/training_log.jsonl");
    let mut child = trainer(&data, &killed).stderr(Stdio::null()).spawn().expect("spawn the trainer");
    let started = Instant::now();
    while logged_lines(&log_path) < KILL_AFTER_LOGGED {
        if let Some(status) = child.try_wait().expect("try_wait") {
            panic!("the trainer ended ({status}) after {} logged steps, before it could be killed", logged_lines(&log_path));
        }
        assert!(started.elapsed() < Duration::from_secs(600), "no {KILL_AFTER_LOGGED} logged steps within 10 minutes");
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().expect("SIGKILL"); // std's kill is SIGKILL on Unix
    let status = child.wait().expect("wait");
    assert!(!status.success(), "the trainer finished before the kill landed: raise STEPS");
    let at_kill = logged_lines(&log_path);
    assert!((at_kill as u64) < STEPS, "the run was complete ({at_kill} steps) when killed: raise STEPS");
    assert!(!killed.join("model").exists(), "a model directory after a kill");

    // Without --resume the run's checkpoints are not overwritten.
    let refused = trainer(&data, &killed).output().expect("run");
    assert!(!refused.status.success() && String::from_utf8_lossy(&refused.stderr).contains("--resume"), "{}", String::from_utf8_lossy(&refused.stderr));

    let mut resume = trainer(&data, &killed);
    resume.arg("--resume");
    run_to_end(resume, "the resumed run");
    let log = read_log(&log_path).expect("resumed log");
    assert_eq!(log.len(), ref_log.len(), "step count after the resume (killed after {at_kill} logged steps)");
    for (a, b) in log.iter().zip(&ref_log) {
        assert_eq!(a.step, b.step, "killed after {at_kill} logged steps");
        assert_eq!(a.lr, b.lr, "schedule differs at step {} (killed after {at_kill})", a.step);
        assert_eq!(a.loss, b.loss, "loss differs at step {} (killed after {at_kill})", a.step);
        assert_eq!(a.grad_norm, b.grad_norm, "grad norm differs at step {} (killed after {at_kill})", a.step);
    }
    let weights = |root: &Path| std::fs::read(root.join("model/model.safetensors")).expect("model.safetensors");
    assert!(weights(&killed) == weights(&reference), "the resumed weights differ from the uninterrupted run's (killed after {at_kill} logged steps)");
}
