//! What the integration tests share: running the real `dycot` binary, scratch directories.

use std::process::Command;

mod scratch;
#[allow(unused_imports)]
pub use scratch::Scratch;

/// Runs `dycot args…` in the package root; returns the exit code (-1 for a signal), stdout and
/// stderr.
#[allow(dead_code)]
pub fn dycot(args: &[&str]) -> (i32, String, String) {
    dycot_env(args, &[])
}

/// [`dycot`] with further environment variables.
#[allow(dead_code)]
pub fn dycot_env(args: &[&str], vars: &[(&str, &str)]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dycot"))
        .args(args)
        .envs(vars.iter().copied())
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Every tag of every log under `logdir`, read back by TensorBoard's own event reader from the
/// project's venv: `{run: {tag: [[step, value], ...]}}`.
#[allow(dead_code)]
pub fn tensorboard_tags(logdir: &std::path::Path) -> serde_json::Value {
    let python = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    assert!(python.is_file(), "no venv at {}: run `bash scripts/bootstrap.sh --tests`", python.display());
    let out = Command::new(python)
        .arg("tests/python/tb_read.py")
        .arg(logdir)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}
