//! The server settings the shipped deploy files set (`WORLDFLY_*` in the
//! Dockerfiles' `ENV` and the Kubernetes Deployment's `env`) are ones the
//! server starts with: a value it refuses (the CUDA image once set
//! `WORLDFLY_DTYPE=bf16`, which this build cannot run) would make the image
//! exit after binding and the pod crash-loop, which nothing else here would
//! catch without building the image.

use std::path::{Path, PathBuf};

use clap::{CommandFactory, Parser};
use worldfly_server::ServerArgs;

fn deploy_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
}

/// `WORLDFLY_*=value` pairs of a Dockerfile's uncommented `ENV` lines.
fn dockerfile_env(text: &str) -> Vec<(String, String)> {
    text.lines()
        .map(str::trim)
        .filter(|l| !l.starts_with('#'))
        .flat_map(|l| l.split_whitespace())
        .filter_map(|word| word.split_once('='))
        .filter(|(k, _)| k.starts_with("WORLDFLY_"))
        .map(|(k, v)| (k.to_string(), v.trim_matches('"').to_string()))
        .collect()
}

/// `- name: WORLDFLY_*` / `value: ...` pairs of a Kubernetes manifest.
fn k8s_env(text: &str) -> Vec<(String, String)> {
    let lines: Vec<&str> = text.lines().map(str::trim).collect();
    lines
        .windows(2)
        .filter_map(|w| {
            let name = w[0].strip_prefix("- name: ")?;
            let value = w[1].strip_prefix("value: ")?;
            name.starts_with("WORLDFLY_").then(|| (name.to_string(), value.trim_matches('"').to_string()))
        })
        .collect()
}

/// The flags the server would read from `env`, parsed and checked.
fn check(source: &str, env: &[(String, String)]) {
    assert!(!env.is_empty(), "{source}: no WORLDFLY_ settings found (has the file's format changed?)");
    let command = ServerArgs::command();
    let mut argv = vec!["worldfly-server".to_string()];
    for (name, value) in env {
        let arg = command
            .get_arguments()
            .find(|a| a.get_env().is_some_and(|e| e == name.as_str()))
            .unwrap_or_else(|| panic!("{source}: {name} is no worldfly-server setting"));
        let long = arg.get_long().expect("every setting has a long flag");
        argv.push(format!("--{long}={value}"));
    }
    let mut args = ServerArgs::try_parse_from(&argv).unwrap_or_else(|e| panic!("{source}: {argv:?}: {e}"));
    if args.device.starts_with("cuda") && !cfg!(feature = "cuda") {
        // This build cannot open a GPU; check the syntax, then the rest.
        assert!(worldfly_server::engine::device_ordinal(&args.device).unwrap_err().to_string().contains("without CUDA"));
        args.device = "cpu".into();
    }
    args.check().unwrap_or_else(|e| panic!("{source}: the server refuses {argv:?}: {e:#}"));
}

#[test]
fn the_deploy_files_set_only_settings_the_server_accepts() {
    for file in ["Dockerfile", "Dockerfile.cuda"] {
        let text = std::fs::read_to_string(deploy_dir().join(file)).unwrap();
        check(file, &dockerfile_env(&text));
    }
    let text = std::fs::read_to_string(deploy_dir().join("k8s/deployment.yaml")).unwrap();
    check("k8s/deployment.yaml", &k8s_env(&text));
}

#[test]
fn a_refused_value_in_a_deploy_file_would_be_caught() {
    let env = dockerfile_env("ENV WORLDFLY_DEVICE=cpu \\\n    WORLDFLY_DTYPE=bf16\n");
    assert_eq!(env.len(), 2);
    let caught = std::panic::catch_unwind(|| check("example", &env));
    assert!(caught.is_err(), "WORLDFLY_DTYPE=bf16 must be refused");
}
