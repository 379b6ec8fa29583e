//! The entry points: the `recoater discrepancy` command on a dataset
//! directory, and the inline dataset the daemon receives over HTTP (from a
//! client's directory or from stored runs), written to disk and run there.

use std::path::{Path, PathBuf};

use super::analyse::analyse;
use super::dataset::{Kind, load_dataset};
use super::error::Error;
use super::problem::{Progress, problem_with};
use super::report;
use crate::positioner::files::err;

/// `recoater discrepancy DATASET_DIR --out REPORT_DIR [--seed N]`: runs the
/// workflow and writes the report; returns the line the command prints.
///
/// # Errors
/// A bad dataset ([`Error::is_bad_input`]: the message names file, line
/// and column), or anything else that stops it (an unfittable base model,
/// no font, I/O).
pub fn run_cmd(dataset: &Path, out: &Path, seed: u64) -> Result<String, Error> {
    run_cmd_with(dataset, out, seed, &|_| {})
}

/// [`run_cmd`], telling `progress` how the slow part (a powder dataset's
/// DEM runs) goes.
///
/// # Errors
/// As [`run_cmd`].
pub fn run_cmd_with(
    dataset: &Path,
    out: &Path,
    seed: u64,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<String, Error> {
    let d = load_dataset(dataset)?;
    let p = problem_with(&d, progress)?;
    let a = analyse(&p, seed)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    report::write(&d, &p, &a, out)?;
    Ok(format!(
        "{}: verdict {}{}; report in {}",
        d.kind.name(),
        a.verdict.name(),
        if a.accepted.is_empty() {
            String::new()
        } else {
            format!(
                " ({})",
                a.accepted
                    .iter()
                    .map(|x| x.effect)
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        },
        out.display()
    ))
}

/// A run file name the daemon accepts from a request: letters, digits,
/// `.`, `_`, `-`, not starting with `.` — so a run can only name a file
/// inside its own dataset directory.
fn safe_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// Runs the workflow on a dataset sent inline —
/// `{"kind": …, "runs": [{"file": …, "protocol": …, "content": "CSV text"}]}`
/// — for `POST /api/v1/discrepancy` and `recoater ctl discrepancy`: the
/// dataset is written to `root/<id>/data`, the report to
/// `root/<id>/report`, and report.json is returned with `id` and
/// `report_dir` added.
///
/// # Errors
/// [`Error::BadInput`] or [`Error::BadFile`] for a bad dataset (the
/// message names the field, or the file, line and column); any other
/// [`Error`] for a failure of the workflow.
pub fn run_inline(
    root: &Path,
    dataset: &serde_json::Value,
    seed: u64,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<serde_json::Value, Error> {
    let bad = Error::BadInput;
    let runs = dataset["runs"]
        .as_array()
        .ok_or_else(|| bad("dataset: `runs` must be a list".into()))?;
    let id = format!(
        "{}-{}",
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis()),
        std::process::id()
    );
    // Every run's name and text is checked before anything is created.
    for (k, r) in runs.iter().enumerate() {
        let name = r["file"].as_str().unwrap_or("");
        if !safe_name(name) {
            return Err(bad(format!(
                "dataset: runs[{k}].file {name:?} must be a plain file name (letters, digits, `.`, `_`, `-`)"
            )));
        }
        if !r["content"].is_string() {
            return Err(bad(format!(
                "dataset: runs[{k}].content must be the file's text"
            )));
        }
    }
    let dir = root.join(&id);
    std::fs::create_dir_all(root).map_err(|e| Error::io(root, e))?;
    std::fs::create_dir(&dir).map_err(|e| Error::io(&dir, e))?;
    let out = stage_and_run(&dir, runs, dataset, seed, progress);
    if out.is_err() {
        // A refused dataset (or a failed run) leaves no report directory.
        if let Err(e) = std::fs::remove_dir_all(&dir) {
            tracing::warn!("cannot remove the refused discrepancy run's directory: {e}");
        }
    }
    let mut v = out?;
    v["id"] = serde_json::json!(id);
    v["report_dir"] = serde_json::json!(dir.join("report").display().to_string());
    Ok(v)
}

/// Writes the checked runs and dataset.json into `dir/data` and runs the
/// workflow into `dir/report`; returns report.json.
fn stage_and_run(
    dir: &Path,
    runs: &[serde_json::Value],
    dataset: &serde_json::Value,
    seed: u64,
    progress: &(dyn Fn(&Progress) + Sync),
) -> Result<serde_json::Value, Error> {
    let data = dir.join("data");
    std::fs::create_dir_all(&data).map_err(|e| Error::io(&data, e))?;
    let mut listed = Vec::new();
    for r in runs {
        // Checked by the caller.
        let name = r["file"].as_str().unwrap_or("");
        let content = r["content"].as_str().unwrap_or("");
        std::fs::write(data.join(name), content).map_err(|e| Error::io(Path::new(name), e))?;
        listed.push(
            serde_json::json!({"file": name, "protocol": r["protocol"].as_str().unwrap_or("")}),
        );
    }
    let mut d = serde_json::json!({"kind": dataset["kind"], "runs": listed});
    // A powder dataset's DEM size goes with it (checked when it is loaded).
    if let Some(dem) = dataset.get("dem").filter(|v| !v.is_null()) {
        d["dem"] = dem.clone();
    }
    let text = serde_json::to_string_pretty(&d)?;
    std::fs::write(data.join("dataset.json"), text).map_err(Error::io_bare)?;
    let out = dir.join("report");
    run_cmd_with(&data, &out, seed, progress)?;
    let text = std::fs::read_to_string(out.join("report.json")).map_err(Error::io_bare)?;
    Ok(serde_json::from_str(&text)?)
}

/// Reads a dataset directory into the inline form of [`run_inline`].
///
/// # Errors
/// [`Error::BadFile`] naming dataset.json or a run file that cannot be
/// read.
pub fn read_inline(dir: &Path) -> Result<serde_json::Value, Error> {
    let d = load_dataset(dir)?;
    let runs: Vec<serde_json::Value> = d
        .runs
        .iter()
        .map(|r| {
            let content = std::fs::read_to_string(&r.path)
                .map_err(|e| err(&r.path, 0, "-", format!("cannot read: {e}")))?;
            Ok(serde_json::json!({"file": r.name, "protocol": r.protocol, "content": content}))
        })
        .collect::<Result<_, Error>>()?;
    let mut v = serde_json::json!({"kind": d.kind.name(), "runs": runs});
    if d.kind == Kind::Powder {
        v["dem"] = serde_json::to_value(d.dem)?;
    }
    Ok(v)
}

/// Why stored runs cannot become a dataset.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunsError {
    /// No run has this id.
    #[error("no run {0}")]
    NotFound(u64),
    /// The runs cannot be compared by the workflow; the message says why.
    #[error("{0}")]
    Unusable(String),
}

/// The inline dataset of [`run_inline`] from stored runs of the history:
/// identification sweeps (kind `identification`, measured with a height
/// gauge) make a `positioner` dataset; weight-calibration sessions (kind
/// `calibration`) and sequences with labelled readings (kind `sequence`)
/// make a `force` dataset. Runs go in the order given (the workflow holds
/// out the later ones). Files named in a run's result are read relative to
/// `data_dir` unless they exist as given.
///
/// # Errors
/// [`RunsError::NotFound`] for an unknown id; [`RunsError::Unusable`]
/// naming the run for one without data files, for a mix of kinds, for a
/// repeated id or an empty list.
pub fn dataset_from_runs(
    store: &crate::runs::RunStore,
    ids: &[u64],
) -> Result<serde_json::Value, RunsError> {
    let bad = |m: String| RunsError::Unusable(m);
    if ids.is_empty() {
        return Err(bad("runs: give at least one run id".into()));
    }
    let mut kind: Option<(Kind, u64)> = None;
    let mut runs = Vec::new();
    for (k, &id) in ids.iter().enumerate() {
        if ids[..k].contains(&id) {
            return Err(bad(format!("runs: run {id} is listed twice")));
        }
        let rec = store.get(id).ok_or(RunsError::NotFound(id))?;
        let result = rec.result.clone().unwrap_or(serde_json::Value::Null);
        let (this, file) = match rec.kind.as_str() {
            "identification" => {
                // A model is fitted only when the sweep has gauge heights.
                if result["model_file"].as_str().is_none() {
                    return Err(bad(format!(
                        "run {id}: the identification sweep has no gauge heights (it ran without a height gauge, or did not finish), so it cannot be compared with the model"
                    )));
                }
                (Kind::Positioner, result["sweep_file"].as_str())
            }
            "calibration" | "sequence" => (Kind::Force, result["readings_file"].as_str()),
            other => {
                return Err(bad(format!(
                    "run {id}: a {other} run holds no positioner sweep or calibration readings; use identification, calibration or sequence runs"
                )));
            }
        };
        let Some(file) = file else {
            return Err(bad(format!(
                "run {id}: its {} run has no data file (no readings were taken)",
                rec.kind
            )));
        };
        match kind {
            Some((k0, first)) if k0 != this => {
                return Err(bad(format!(
                    "runs: run {id} holds {} data but run {first} holds {} data; one dataset has one kind",
                    this.name(),
                    k0.name()
                )));
            }
            None => kind = Some((this, id)),
            _ => {}
        }
        let as_given = PathBuf::from(file);
        let path = if as_given.exists() {
            as_given
        } else {
            store.data_dir().join(file)
        };
        let content = std::fs::read_to_string(&path)
            .map_err(|e| bad(format!("run {id}: {}: {e}", path.display())))?;
        runs.push(serde_json::json!({
            "file": format!("run-{id}.csv"),
            "protocol": format!(
                "run {id} ({}, {})",
                rec.kind,
                rec.started_at.as_deref().unwrap_or(&rec.created_at)
            ),
            "content": content,
        }));
    }
    let kind = kind.expect("at least one run").0;
    Ok(serde_json::json!({"kind": kind.name(), "runs": runs}))
}
