//! The NI-DAQmx stand-in library (`test-support/daqmx-standin`) for tests: builds
//! it, installs copies of it, reads the calls it recorded and writes its
//! control file.
//!
//! Each installed copy lives in its own directory with its own call log
//! and control file, and the dynamic loader treats copies as different
//! libraries, so tests in one process do not see each other's tasks.

use std::io;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde_json::Value;

/// The package that builds the stand-in.
pub const PACKAGE: &str = "recoater-daqmx-standin";
/// The call log beside an installed copy.
pub const LOG_FILE: &str = "daqmx-calls.jsonl";
/// The control file beside an installed copy.
pub const CONTROL_FILE: &str = "daqmx-control";
/// The file name given to installed copies.
pub const INSTALLED_NAME: &str = "libnidaqmx-standin.so";

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Builds the stand-in (once per process; cargo does nothing if it is up to
/// date) and returns the path of the shared library.
///
/// It builds into its own target directory (`target/daqmx-standin`), so the
/// build does not wait for the lock of the `cargo test` that runs the
/// caller.
///
/// # Errors
/// If cargo cannot be run or the build fails.
pub fn library() -> io::Result<PathBuf> {
    static BUILT: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    BUILT.get_or_init(build).clone().map_err(io::Error::other)
}

fn build() -> Result<PathBuf, String> {
    let root = workspace_root();
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("target"))
        .join("daqmx-standin");
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let out = Command::new(cargo)
        .current_dir(&root)
        .args(["build", "--quiet", "-p", PACKAGE, "--target-dir"])
        .arg(&target)
        .output()
        .map_err(|e| format!("cannot run cargo to build {PACKAGE}: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "building {PACKAGE} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let lib = target
        .join("debug")
        .join(format!("lib{}.so", PACKAGE.replace('-', "_")));
    if lib.is_file() {
        Ok(lib)
    } else {
        Err(format!("{PACKAGE} built, but {} is missing", lib.display()))
    }
}

/// Copies the stand-in into `dir` and returns the copy's path; its call log
/// and control file are in `dir` too.
///
/// # Errors
/// If the build or the copy fails.
pub fn install(dir: &Path) -> io::Result<PathBuf> {
    let lib = library()?;
    std::fs::create_dir_all(dir)?;
    let copy = dir.join(INSTALLED_NAME);
    std::fs::copy(lib, &copy)?;
    Ok(copy)
}

/// Every call the copy in `dir` recorded, in order (one JSON object each,
/// with at least `call` and `status`).
///
/// # Errors
/// If the log exists but cannot be read or parsed.
pub fn calls(dir: &Path) -> io::Result<Vec<Value>> {
    let text = match std::fs::read_to_string(dir.join(LOG_FILE)) {
        Ok(t) => t,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e),
    };
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).map_err(io::Error::other))
        .collect()
}

/// Replaces the control file of the copy in `dir` (see the stand-in's
/// documentation for the keys).
///
/// # Errors
/// If the file cannot be written.
pub fn set_control(dir: &Path, text: &str) -> io::Result<()> {
    // Written aside and renamed, so the library never reads half a file.
    let tmp = dir.join(format!("{CONTROL_FILE}.tmp"));
    std::fs::write(&tmp, text)?;
    std::fs::rename(tmp, dir.join(CONTROL_FILE))
}
