//! Run records: one directory per run under `DATA_DIR/runs/<id>/` holding
//! `run.json` (rewritten atomically at every change) and `trace.csv`.
//!
//! At start-up every record is loaded; runs that a crash left `running` or
//! `queued` become `interrupted`, their traces kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::SystemTime;

use hal::piezo::PiezoVolts;
use serde::{Deserialize, Serialize};

use crate::recoat::RecoatParams;
use crate::trace::ForceSummary;

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Accepted, not started.
    Queued,
    /// In progress.
    Running,
    /// Finished normally.
    Completed,
    /// Stopped by an operator or by shutdown.
    Aborted,
    /// Ended by a device error.
    Fault,
    /// Ended because the link to the motion controller was lost.
    Disconnected,
    /// Stopped by the collision monitor.
    Collision,
    /// The daemon died while the run was in progress.
    Interrupted,
}

impl RunState {
    /// The run has ended.
    pub fn is_final(self) -> bool {
        !matches!(self, RunState::Queued | RunState::Running)
    }
}

/// Durations of the phases of a recoat, device seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Timings {
    /// Homing (0 if the axis was homed already).
    pub homing_s: Option<f64>,
    /// Platform, blade height and tare.
    pub prepare_s: Option<f64>,
    /// The recorded pass, from the start of the move to standstill.
    pub pass_s: Option<f64>,
    /// The return home.
    pub return_s: Option<f64>,
}

/// Everything known about one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// Run number.
    pub id: u64,
    /// What kind of run (`recoat`).
    pub kind: String,
    /// Where it stands.
    pub state: RunState,
    /// Its parameters.
    pub params: RecoatParams,
    /// When it was accepted (RFC 3339, UTC).
    pub created_at: String,
    /// When it started.
    pub started_at: Option<String>,
    /// When it ended.
    pub finished_at: Option<String>,
    /// Phase durations.
    pub timings: Timings,
    /// Piezo voltages used for the pass.
    pub piezo_v: Option<PiezoVolts>,
    /// Lowest and highest voltage commanded on either piezo during the run.
    pub piezo_range_v: Option<[f64; 2]>,
    /// Bridge offsets subtracted from the trace, µV.
    pub tare_uv: Option<[f64; 4]>,
    /// Force statistics of the trace.
    pub summary: Option<ForceSummary>,
    /// Bridge samples lost to overruns.
    pub lost_samples: u64,
    /// The force calibration used.
    #[serde(default)]
    pub calibration_id: Option<String>,
    /// The positioner model used.
    #[serde(default)]
    pub positioner_model_id: Option<String>,
    /// What the recording consumers received and missed.
    #[serde(default)]
    pub recording: Option<RecordingStats>,
    /// The trace file, relative to the data directory.
    pub trace_file: String,
    /// Why the run ended if not `completed`.
    pub message: Option<String>,
}

/// What the consumers of a pass's samples received and missed.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RecordingStats {
    /// Rows written to the trace.
    pub trace_rows: u64,
    /// Blocks written to the raw recording.
    pub raw_blocks: u64,
    /// Decimated samples the recorder missed (its queue was full).
    pub recorder_lost_samples: u64,
    /// Raw blocks the recorder missed.
    pub recorder_lost_raw_blocks: u64,
    /// Decimated samples dropped for slow live subscribers, summed over
    /// subscribers.
    pub live_lost_samples: u64,
}

/// Failure to store a run.
#[derive(Debug, thiserror::Error)]
#[error("run store {path}: {source}")]
pub struct StoreError {
    path: PathBuf,
    source: std::io::Error,
}

/// The runs of this daemon.
pub struct RunStore {
    data_dir: PathBuf,
    runs: Mutex<BTreeMap<u64, RunRecord>>,
}

/// The current time, RFC 3339 in UTC.
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(SystemTime::now()).to_string()
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError {
        path: path.to_path_buf(),
        source,
    }
}

impl RunStore {
    /// Opens (creating if needed) the store in `data_dir`.
    ///
    /// # Errors
    /// I/O errors, or a `run.json` that cannot be parsed (never skipped
    /// silently: the operator must know).
    pub fn open(data_dir: &Path) -> Result<Self, StoreError> {
        let runs_dir = data_dir.join("runs");
        std::fs::create_dir_all(&runs_dir).map_err(io_err(&runs_dir))?;
        let mut runs = BTreeMap::new();
        for entry in std::fs::read_dir(&runs_dir).map_err(io_err(&runs_dir))? {
            let entry = entry.map_err(io_err(&runs_dir))?;
            let path = entry.path().join("run.json");
            if !path.exists() {
                continue;
            }
            let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
            let rec: RunRecord = serde_json::from_str(&text).map_err(|e| StoreError {
                path: path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?;
            runs.insert(rec.id, rec);
        }
        let store = Self {
            data_dir: data_dir.to_path_buf(),
            runs: Mutex::new(runs),
        };
        let stale: Vec<u64> = store
            .lock()
            .values()
            .filter(|r| !r.state.is_final())
            .map(|r| r.id)
            .collect();
        for id in stale {
            store.update(id, |r| {
                r.state = RunState::Interrupted;
                r.message = Some("the daemon stopped while this run was in progress".into());
            })?;
        }
        Ok(store)
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<u64, RunRecord>> {
        self.runs.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The data directory.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// The directory of a run's files.
    pub fn run_dir(&self, id: u64) -> PathBuf {
        self.data_dir.join("runs").join(id.to_string())
    }

    /// Absolute path of a run's trace file.
    pub fn trace_path(&self, id: u64) -> PathBuf {
        self.run_dir(id).join("trace.csv")
    }

    /// Creates a queued recoat run and stores it.
    ///
    /// # Errors
    /// I/O errors; nothing is kept then.
    pub fn create(&self, params: RecoatParams) -> Result<RunRecord, StoreError> {
        let mut runs = self.lock();
        let id = runs.keys().next_back().map_or(1, |k| k + 1);
        let rec = RunRecord {
            id,
            kind: "recoat".into(),
            state: RunState::Queued,
            params,
            created_at: now_rfc3339(),
            started_at: None,
            finished_at: None,
            timings: Timings::default(),
            piezo_v: None,
            piezo_range_v: None,
            tare_uv: None,
            summary: None,
            lost_samples: 0,
            calibration_id: None,
            positioner_model_id: None,
            recording: None,
            trace_file: format!("runs/{id}/trace.csv"),
            message: None,
        };
        let dir = self.run_dir(id);
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        self.persist(&rec)?;
        runs.insert(id, rec.clone());
        Ok(rec)
    }

    /// Changes a run and stores the result.
    ///
    /// # Errors
    /// I/O errors; the in-memory record is changed only if the file was.
    pub fn update(&self, id: u64, f: impl FnOnce(&mut RunRecord)) -> Result<RunRecord, StoreError> {
        let mut runs = self.lock();
        let Some(current) = runs.get(&id) else {
            return Err(StoreError {
                path: self.run_dir(id),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such run"),
            });
        };
        let mut next = current.clone();
        f(&mut next);
        self.persist(&next)?;
        runs.insert(id, next.clone());
        Ok(next)
    }

    /// One run.
    pub fn get(&self, id: u64) -> Option<RunRecord> {
        self.lock().get(&id).cloned()
    }

    /// Writes `run.json` through a temporary file and a rename, so a crash
    /// leaves the old or the new record, never half of one.
    fn persist(&self, rec: &RunRecord) -> Result<(), StoreError> {
        let dir = self.run_dir(rec.id);
        let tmp = dir.join("run.json.tmp");
        let path = dir.join("run.json");
        let text = serde_json::to_string_pretty(rec).expect("records serialize");
        std::fs::write(&tmp, text).map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io_err(&path))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> RecoatParams {
        RecoatParams {
            velocity_mm_s: 50.0,
            layer_um: 50.0,
            travel_mm: 310.0,
            blade_height_um: 30.0,
        }
    }

    #[test]
    fn records_survive_a_restart_and_stale_runs_become_interrupted() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = RunStore::open(dir.path()).unwrap();
            let a = s.create(params()).unwrap();
            s.update(a.id, |r| r.state = RunState::Completed).unwrap();
            let b = s.create(params()).unwrap();
            s.update(b.id, |r| r.state = RunState::Running).unwrap();
            assert_eq!((a.id, b.id), (1, 2));
        }
        let s = RunStore::open(dir.path()).unwrap();
        assert_eq!(s.get(1).unwrap().state, RunState::Completed);
        assert_eq!(s.get(2).unwrap().state, RunState::Interrupted);
        assert_eq!(s.create(params()).unwrap().id, 3);
    }

    #[test]
    fn a_corrupt_record_is_reported_not_skipped() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("runs/7")).unwrap();
        std::fs::write(dir.path().join("runs/7/run.json"), "{not json").unwrap();
        let e = RunStore::open(dir.path())
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("runs/7/run.json"), "{e}");
    }
}
