//! Helpers shared by the tests that run the `freehand` binary.

#![allow(dead_code)]

use std::process::{Command, Output};

/// The `freehand` binary built for this test run.
pub fn freehand() -> Command {
    Command::new(env!("CARGO_BIN_EXE_freehand"))
}

/// Runs a `freehand` command to completion; fails the test (with its stderr) if it fails.
pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs a `freehand` command that must fail; returns its stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "expected a failure");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// One JSON value per line (NDJSON output).
pub fn json_lines(stdout: &[u8]) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}
