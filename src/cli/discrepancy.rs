//! `recoater discrepancy DATASET --out DIR`: the discrepancy workflow on a
//! dataset directory (the workflow itself is [`crate::discrepancy`]).

use std::path::Path;

use super::Failure;

/// Runs `recoater discrepancy`.
///
/// # Errors
/// A [`Failure`] with the workflow's exit code and message.
pub fn run(dataset: &Path, out: &Path, seed: u64) -> Result<String, Failure> {
    crate::discrepancy::run_cmd(dataset, out, seed).map_err(|f| Failure {
        code: f.code,
        message: f.message,
    })
}
