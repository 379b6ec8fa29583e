//! Run records in an SQLite database, `DATA_DIR/recoater.db` (WAL mode,
//! versioned migrations), with each run's files in `DATA_DIR/runs/<id>/`
//! (`trace.csv`, `trace.json`, `raw.bin`).
//!
//! At start-up runs that a crash left `running` or `queued` become
//! `interrupted`, their traces kept. Runs are never deleted.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};
use std::time::SystemTime;

use hal::piezo::PiezoVolts;
use rusqlite::{Connection, OptionalExtension, params};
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

/// The runs of this daemon.
pub struct RunStore {
    data_dir: PathBuf,
    db_path: PathBuf,
    db: Mutex<Connection>,
}

/// The current time, RFC 3339 in UTC.
pub fn now_rfc3339() -> String {
    humantime::format_rfc3339_millis(SystemTime::now()).to_string()
}

fn state_name(s: RunState) -> String {
    serde_json::to_value(s)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .expect("run states serialise as strings")
}

impl RunStore {
    /// Opens (creating and migrating if needed) the store in `data_dir`.
    ///
    /// # Errors
    /// I/O and database errors, a database from a newer version, or a
    /// record that cannot be read (never skipped silently).
    pub fn open(data_dir: &Path) -> Result<Self, StoreError> {
        let runs_dir = data_dir.join("runs");
        std::fs::create_dir_all(&runs_dir).map_err(|source| StoreError::Io {
            path: runs_dir.clone(),
            source,
        })?;
        let db_path = data_dir.join("recoater.db");
        let db_err = |source| StoreError::Db {
            path: db_path.clone(),
            source,
        };
        let mut conn = Connection::open(&db_path).map_err(db_err)?;
        conn.pragma_update(None, "journal_mode", "WAL")
            .map_err(db_err)?;
        conn.pragma_update(None, "synchronous", "FULL")
            .map_err(db_err)?;
        conn.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(db_err)?;
        let version: u32 = conn
            .pragma_query_value(None, "user_version", |r| r.get(0))
            .map_err(db_err)?;
        let known = MIGRATIONS.len() as u32;
        if version > known {
            return Err(StoreError::TooNew {
                path: db_path.clone(),
                found: version,
                known,
            });
        }
        for (k, sql) in MIGRATIONS.iter().enumerate().skip(version as usize) {
            let tx = conn.transaction().map_err(db_err)?;
            tx.execute_batch(sql).map_err(db_err)?;
            tx.pragma_update(None, "user_version", k as u32 + 1)
                .map_err(db_err)?;
            tx.commit().map_err(db_err)?;
            tracing::info!(path = %db_path.display(), version = k + 1, "run database migrated");
        }
        let store = Self {
            data_dir: data_dir.to_path_buf(),
            db_path,
            db: Mutex::new(conn),
        };
        if version == 0 {
            store.import_run_files()?;
        }
        let stale: Vec<u64> = {
            let db = store.lock();
            let mut q = db
                .prepare("SELECT id FROM runs WHERE state IN ('queued', 'running')")
                .map_err(|e| store.db_err(e))?;
            q.query_map([], |r| r.get::<_, i64>(0))
                .and_then(Iterator::collect::<Result<Vec<_>, _>>)
                .map_err(|e| store.db_err(e))?
                .into_iter()
                .map(|id| id as u64)
                .collect()
        };
        for id in stale {
            store.update(id, |r| {
                r.state = RunState::Interrupted;
                r.message = Some("the daemon stopped while this run was in progress".into());
            })?;
        }
        Ok(store)
    }

    /// Brings runs recorded as `runs/<id>/run.json` (the store's earlier
    /// layout) into a new database; the files stay.
    fn import_run_files(&self) -> Result<(), StoreError> {
        let runs_dir = self.data_dir.join("runs");
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| StoreError::Io { path, source }
        };
        let mut n = 0;
        for entry in std::fs::read_dir(&runs_dir).map_err(io(&runs_dir))? {
            let path = entry.map_err(io(&runs_dir))?.path().join("run.json");
            if !path.exists() {
                continue;
            }
            let text = std::fs::read_to_string(&path).map_err(io(&path))?;
            let rec: RunRecord = serde_json::from_str(&text).map_err(|e| StoreError::Io {
                path: path.clone(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidData, e),
            })?;
            self.insert(&rec)?;
            n += 1;
        }
        if n > 0 {
            tracing::info!(runs = n, "imported run.json records into the run database");
        }
        Ok(())
    }

    fn lock(&self) -> MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn db_err(&self, source: rusqlite::Error) -> StoreError {
        StoreError::Db {
            path: self.db_path.clone(),
            source,
        }
    }

    /// The data directory.
    pub fn data_dir(&self) -> &Path {
        &self.data_dir
    }

    /// The database file.
    pub fn db_path(&self) -> &Path {
        &self.db_path
    }

    /// The directory of a run's files.
    pub fn run_dir(&self, id: u64) -> PathBuf {
        self.data_dir.join("runs").join(id.to_string())
    }

    /// Absolute path of a run's trace file.
    pub fn trace_path(&self, id: u64) -> PathBuf {
        self.run_dir(id).join("trace.csv")
    }

    fn write(&self, db: &Connection, rec: &RunRecord, insert: bool) -> Result<(), StoreError> {
        let json = serde_json::to_string(rec).expect("records serialise");
        let sql = if insert {
            "INSERT INTO runs (id, kind, state, created_at, finished_at, print_id, layer,
                calibration_id, positioner_model_id, trace_file, record)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)"
        } else {
            "UPDATE runs SET kind = ?2, state = ?3, created_at = ?4, finished_at = ?5,
                print_id = ?6, layer = ?7, calibration_id = ?8, positioner_model_id = ?9,
                trace_file = ?10, record = ?11 WHERE id = ?1"
        };
        db.execute(
            sql,
            params![
                rec.id as i64,
                rec.kind,
                state_name(rec.state),
                rec.created_at,
                rec.finished_at,
                rec.print_id.map(|v| v as i64),
                rec.layer.map(|v| v as i64),
                rec.calibration_id,
                rec.positioner_model_id,
                rec.trace_file,
                json
            ],
        )
        .map_err(|e| self.db_err(e))?;
        Ok(())
    }

    fn insert(&self, rec: &RunRecord) -> Result<(), StoreError> {
        let db = self.lock();
        self.write(&db, rec, true)
    }

    /// Creates a queued run of `kind` and stores it.
    ///
    /// # Errors
    /// Database or I/O errors; nothing is kept then.
    pub fn create_kind(
        &self,
        kind: &str,
        params: Option<RecoatParams>,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<RunRecord, StoreError> {
        let mut db = self.lock();
        let tx = db.transaction().map_err(|e| self.db_err(e))?;
        let last: Option<i64> = tx
            .query_row("SELECT MAX(id) FROM runs", [], |r| r.get(0))
            .map_err(|e| self.db_err(e))?;
        let id = last.map_or(1, |k| k as u64 + 1);
        let mut rec = RunRecord {
            id,
            kind: kind.into(),
            state: RunState::Queued,
            params,
            print_id: None,
            layer: None,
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
            result: None,
            trace_file: format!("runs/{id}/trace.csv"),
            message: None,
        };
        f(&mut rec);
        let dir = self.run_dir(id);
        std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
            path: dir.clone(),
            source,
        })?;
        self.write(&tx, &rec, true)?;
        tx.commit().map_err(|e| self.db_err(e))?;
        Ok(rec)
    }

    /// Creates a queued recoat run and stores it.
    ///
    /// # Errors
    /// Database or I/O errors; nothing is kept then.
    pub fn create(&self, params: RecoatParams) -> Result<RunRecord, StoreError> {
        self.create_kind("recoat", Some(params), |_| {})
    }

    /// Changes a run and stores the result.
    ///
    /// # Errors
    /// Database errors; nothing changes then.
    pub fn update(&self, id: u64, f: impl FnOnce(&mut RunRecord)) -> Result<RunRecord, StoreError> {
        let mut db = self.lock();
        let tx = db.transaction().map_err(|e| self.db_err(e))?;
        let mut rec = self.read(&tx, id)?.ok_or(StoreError::NotFound(id))?;
        f(&mut rec);
        rec.id = id;
        self.write(&tx, &rec, false)?;
        tx.commit().map_err(|e| self.db_err(e))?;
        Ok(rec)
    }

    fn read(&self, db: &Connection, id: u64) -> Result<Option<RunRecord>, StoreError> {
        let json: Option<String> = db
            .query_row("SELECT record FROM runs WHERE id = ?1", [id as i64], |r| {
                r.get(0)
            })
            .optional()
            .map_err(|e| self.db_err(e))?;
        json.map(|j| self.parse(id, &j)).transpose()
    }

    fn parse(&self, id: u64, json: &str) -> Result<RunRecord, StoreError> {
        serde_json::from_str(json).map_err(|e| StoreError::Corrupt {
            path: self.db_path.clone(),
            id,
            message: e.to_string(),
        })
    }

    /// One run.
    pub fn get(&self, id: u64) -> Option<RunRecord> {
        let db = self.lock();
        match self.read(&db, id) {
            Ok(r) => r,
            Err(e) => {
                tracing::error!("{e}");
                None
            }
        }
    }

    /// Stores a print record (new or changed), as JSON with its state.
    ///
    /// # Errors
    /// Database errors; nothing changes then.
    pub fn put_print<T: Serialize>(
        &self,
        id: u64,
        state: &str,
        created_at: &str,
        record: &T,
    ) -> Result<(), StoreError> {
        let json = serde_json::to_string(record).expect("records serialise");
        self.lock()
            .execute(
                "INSERT INTO prints (id, state, created_at, record) VALUES (?1, ?2, ?3, ?4)
                 ON CONFLICT (id) DO UPDATE SET state = ?2, record = ?4",
                params![id as i64, state, created_at, json],
            )
            .map_err(|e| self.db_err(e))?;
        Ok(())
    }

    /// The next free print id.
    ///
    /// # Errors
    /// Database errors.
    pub fn next_print_id(&self) -> Result<u64, StoreError> {
        let last: Option<i64> = self
            .lock()
            .query_row("SELECT MAX(id) FROM prints", [], |r| r.get(0))
            .map_err(|e| self.db_err(e))?;
        Ok(last.map_or(1, |k| k as u64 + 1))
    }

    /// Print records as JSON, newest first; only `id` if given.
    ///
    /// # Errors
    /// Database errors or an unreadable record.
    pub fn prints<T: serde::de::DeserializeOwned>(
        &self,
        id: Option<u64>,
        limit: usize,
    ) -> Result<Vec<T>, StoreError> {
        let db = self.lock();
        let mut stmt = db
            .prepare_cached(
                "SELECT id, record FROM prints WHERE (?1 IS NULL OR id = ?1) ORDER BY id DESC LIMIT ?2",
            )
            .map_err(|e| self.db_err(e))?;
        let rows = stmt
            .query_map(params![id.map(|v| v as i64), limit as i64], |r| {
                Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?))
            })
            .and_then(Iterator::collect::<Result<Vec<_>, _>>)
            .map_err(|e| self.db_err(e))?;
        rows.into_iter()
            .map(|(id, j)| {
                serde_json::from_str(&j).map_err(|e| StoreError::Corrupt {
                    path: self.db_path.clone(),
                    id: id as u64,
                    message: format!("print record: {e}"),
                })
            })
            .collect()
    }

    /// Number of runs per (kind, state).
    ///
    /// # Errors
    /// Database errors.
    pub fn counts(&self) -> Result<Vec<(String, String, u64)>, StoreError> {
        let db = self.lock();
        let mut stmt = db
            .prepare_cached(
                "SELECT kind, state, COUNT(*) FROM runs GROUP BY kind, state ORDER BY kind, state",
            )
            .map_err(|e| self.db_err(e))?;
        stmt.query_map([], |r| {
            Ok((r.get(0)?, r.get(1)?, r.get::<_, i64>(2)? as u64))
        })
        .and_then(Iterator::collect)
        .map_err(|e| self.db_err(e))
    }

    /// Runs matching `q`, newest first.
    ///
    /// # Errors
    /// Database errors or an unreadable record.
    pub fn list(&self, q: &RunQuery) -> Result<Vec<RunRecord>, StoreError> {
        let db = self.lock();
        let mut sql = String::from("SELECT id, record FROM runs WHERE 1 = 1");
        let mut args: Vec<rusqlite::types::Value> = Vec::new();
        if let Some(k) = &q.kind {
            args.push(k.clone().into());
            sql += &format!(" AND kind = ?{}", args.len());
        }
        if let Some(s) = q.state {
            args.push(state_name(s).into());
            sql += &format!(" AND state = ?{}", args.len());
        }
        if let Some(t) = &q.since {
            args.push(t.clone().into());
            sql += &format!(" AND created_at >= ?{}", args.len());
        }
        if let Some(c) = q.before_id {
            args.push((c.min(i64::MAX as u64) as i64).into());
            sql += &format!(" AND id < ?{}", args.len());
        }
        args.push((q.limit.min(i64::MAX as usize) as i64).into());
        sql += &format!(" ORDER BY id DESC LIMIT ?{}", args.len());
        let mut stmt = db.prepare_cached(&sql).map_err(|e| self.db_err(e))?;
        let rows = stmt
            .query_map(rusqlite::params_from_iter(args), |r| {
                Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?))
            })
            .and_then(Iterator::collect::<Result<Vec<_>, _>>)
            .map_err(|e| self.db_err(e))?;
        rows.into_iter()
            .map(|(id, j)| self.parse(id as u64, &j))
            .collect()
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
    fn a_corrupt_run_file_to_import_is_reported_not_skipped() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("runs/7")).unwrap();
        std::fs::write(dir.path().join("runs/7/run.json"), "{not json").unwrap();
        let e = RunStore::open(dir.path())
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("runs/7/run.json"), "{e}");
    }

    #[test]
    fn run_files_of_the_earlier_layout_are_imported_once() {
        let dir = tempfile::tempdir().unwrap();
        let rec = {
            let s = RunStore::open(dir.path()).unwrap();
            s.create(params()).unwrap()
        };
        std::fs::remove_file(dir.path().join("recoater.db")).unwrap();
        let _ = std::fs::remove_file(dir.path().join("recoater.db-wal"));
        let _ = std::fs::remove_file(dir.path().join("recoater.db-shm"));
        std::fs::write(
            dir.path().join("runs/1/run.json"),
            serde_json::to_string(&rec).unwrap(),
        )
        .unwrap();
        let s = RunStore::open(dir.path()).unwrap();
        assert_eq!(s.get(1).unwrap().state, RunState::Interrupted);
        drop(s);
        // Not again: the database now owns the record.
        std::fs::remove_file(dir.path().join("runs/1/run.json")).unwrap();
        assert!(RunStore::open(dir.path()).unwrap().get(1).is_some());
    }

    #[test]
    fn a_database_from_a_newer_version_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        drop(RunStore::open(dir.path()).unwrap());
        let c = Connection::open(dir.path().join("recoater.db")).unwrap();
        c.pragma_update(None, "user_version", 99).unwrap();
        drop(c);
        let e = RunStore::open(dir.path()).err().unwrap().to_string();
        assert!(e.contains("schema version 99"), "{e}");
    }

    #[test]
    fn listing_filters_and_pages_newest_first() {
        let dir = tempfile::tempdir().unwrap();
        let s = RunStore::open(dir.path()).unwrap();
        for i in 0..25 {
            let r = s.create(params()).unwrap();
            if i % 5 == 0 {
                s.update(r.id, |r| r.state = RunState::Collision).unwrap();
            }
        }
        s.create_kind("calibration", None, |_| {}).unwrap();
        let page = |q: RunQuery| s.list(&q).unwrap().iter().map(|r| r.id).collect::<Vec<_>>();
        let all = RunQuery {
            limit: 10,
            ..RunQuery::default()
        };
        assert_eq!(page(all.clone()), (17..=26).rev().collect::<Vec<_>>());
        assert_eq!(
            page(RunQuery {
                before_id: Some(17),
                ..all.clone()
            }),
            (7..=16).rev().collect::<Vec<_>>()
        );
        assert_eq!(
            page(RunQuery {
                state: Some(RunState::Collision),
                ..all.clone()
            }),
            [21, 16, 11, 6, 1]
        );
        assert_eq!(
            page(RunQuery {
                kind: Some("calibration".into()),
                ..all.clone()
            }),
            [26]
        );
        assert!(
            page(RunQuery {
                since: Some("2999-01-01T00:00:00.000Z".into()),
                ..all
            })
            .is_empty()
        );
    }
}
