//! `recoater discrepancy DATASET --out DIR`: the discrepancy workflow on a
//! dataset directory (the workflow itself is [`crate::discrepancy`]).

use std::path::Path;

use super::Failure;

/// Runs `recoater discrepancy`.
///
/// # Errors
/// A [`Failure`]: exit code 2 for bad input, 1 otherwise, and the
/// workflow's message.
pub fn run(dataset: &Path, out: &Path, seed: u64) -> Result<String, Failure> {
    crate::discrepancy::run_cmd(dataset, out, seed).map_err(|e| Failure {
        code: if e.is_bad_input() { 2 } else { 1 },
        message: e.to_string(),
    })
}
