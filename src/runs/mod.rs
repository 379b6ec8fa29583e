//! Run records in an SQLite database, `DATA_DIR/recoater.db` (WAL mode,
//! versioned migrations), with each run's files in `DATA_DIR/runs/<id>/`
//! (`trace.csv`, `trace.json`, `raw.bin`).
//!
//! At start-up runs that a crash left `running` or `queued` become
//! `interrupted`, their traces kept. Runs are never deleted.

use std::path::PathBuf;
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
    /// Recoat parameters (recoats and print layers).
    pub params: Option<RecoatParams>,
    /// The print this run is a layer of.
    #[serde(default)]
    pub print_id: Option<u64>,
    /// Layer index within the print, from 0.
    #[serde(default)]
    pub layer: Option<u32>,
    /// The sequence this run is a step of.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence_id: Option<u64>,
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
    /// What a non-recoat run produced (a calibration, a sweep file …).
    #[serde(default)]
    pub result: Option<serde_json::Value>,
    /// What the layer monitor found in this print layer's trace.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub monitor: Option<crate::monitor::LayerReport>,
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

/// Failure to store or read a run.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database file could not be used.
    #[error("run database {path}: {source}")]
    Db {
        /// The database file.
        path: PathBuf,
        /// What SQLite said.
        source: rusqlite::Error,
    },
    /// A file or directory of the store.
    #[error("run store {path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A record that cannot be read back.
    #[error("run database {path}: run {id}: {message}")]
    Corrupt {
        /// The database file.
        path: PathBuf,
        /// The run.
        id: u64,
        /// What is wrong.
        message: String,
    },
    /// No such run.
    #[error("no run {0}")]
    NotFound(u64),
    /// The database was written by a newer version.
    #[error(
        "run database {path} has schema version {found}; this recoater knows up to {known}: use a newer recoater"
    )]
    TooNew {
        /// The database file.
        path: PathBuf,
        /// Its version.
        found: u32,
        /// The newest this build knows.
        known: u32,
    },
}

/// The schema, one migration per version; `PRAGMA user_version` is the
/// number applied. Never edit an entry: append a new one.
const MIGRATIONS: &[&str] = &[
    // 1: runs with their record as JSON and the columns queries filter on.
    "CREATE TABLE runs (
        id INTEGER PRIMARY KEY,
        kind TEXT NOT NULL,
        state TEXT NOT NULL,
        created_at TEXT NOT NULL,
        finished_at TEXT,
        print_id INTEGER,
        layer INTEGER,
        calibration_id TEXT,
        positioner_model_id TEXT,
        trace_file TEXT NOT NULL,
        record TEXT NOT NULL
    );
    CREATE INDEX runs_kind_state ON runs (kind, state, id);
    CREATE INDEX runs_state ON runs (state, id);
    CREATE INDEX runs_created ON runs (created_at);",
    // 2: prints, their record as JSON.
    "CREATE TABLE prints (
        id INTEGER PRIMARY KEY,
        state TEXT NOT NULL,
        created_at TEXT NOT NULL,
        record TEXT NOT NULL
    );",
    // 3: listing by kind alone walks the runs of that kind newest first;
    // with only (kind, state, id) SQLite sorted every run of the kind to
    // return a page (issue #7: 4 ms for 7,000 recoats, growing with them).
    "CREATE INDEX runs_kind ON runs (kind, id);",
];

/// Filters of a run listing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunQuery {
    /// Only runs of this kind.
    pub kind: Option<String>,
    /// Only runs in this state.
    pub state: Option<RunState>,
    /// Only runs created at or after this time (RFC 3339, UTC).
    pub since: Option<String>,
    /// Only runs with ids below this (the cursor of the previous page).
    pub before_id: Option<u64>,
    /// Most runs returned.
    pub limit: usize,
}

/// The current time, RFC 3339 in UTC.
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(SystemTime::now()).to_string()
}

pub(crate) fn state_name(s: RunState) -> String {
    serde_json::to_value(s)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .expect("run states serialise as strings")
}

mod lifecycle;
mod space;
mod store;

pub use space::{StorageFull, is_out_of_space};

pub use store::{DamagedRun, RunPage, RunStore};
