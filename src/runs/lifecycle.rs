//! The lifecycle every run goes through, whatever its kind: created
//! (`queued`) or begun (`running`), started, finished in a final state, or
//! ended before it started. Waiters learn that a run ended from the store
//! itself ([`RunStore::wait_final`]), never by polling.

use super::*;

impl RunStore {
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
        self.with_db(|db| {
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
                sequence_id: None,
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
                monitor: None,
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
            if rec.state.is_final() {
                self.ended.send_modify(|n| *n += 1);
            }
            Ok(rec)
        })
    }

    /// Creates a queued recoat run and stores it.
    ///
    /// # Errors
    /// Database or I/O errors; nothing is kept then.
    pub fn create(&self, params: RecoatParams) -> Result<RunRecord, StoreError> {
        self.create_kind("recoat", Some(params), |_| {})
    }

    /// Changes a run and stores the result; waiters learn of a run that
    /// became final. The one place a record is rewritten.
    pub(super) fn change(
        &self,
        id: u64,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<RunRecord, StoreError> {
        let rec = self.with_db(|db| {
            let tx = db.transaction().map_err(|e| self.db_err(e))?;
            let mut rec = self.read(&tx, id)?.ok_or(StoreError::NotFound(id))?;
            f(&mut rec);
            rec.id = id;
            let stored = self
                .write(&tx, &rec, false)
                .and_then(|()| tx.commit().map_err(|e| self.db_err(e)));
            match stored {
                // The change that ends a run must not be lost to a full
                // disk: free the reserve and write it again (the failed
                // transaction has rolled back; the lock is still held, so
                // the record read above is still current).
                Err(StoreError::Db { source, .. }) if super::space::db_out_of_space(&source) => {
                    self.space.latch(format!("run database: {source}"));
                    if !self.space.release() {
                        return Err(self.db_err(source));
                    }
                    let tx = db.transaction().map_err(|e| self.db_err(e))?;
                    self.write(&tx, &rec, false)?;
                    tx.commit().map_err(|e| self.db_err(e))?;
                    Ok(rec)
                }
                Err(e) => Err(e),
                Ok(()) => Ok(rec),
            }
        })?;
        if rec.state.is_final() {
            self.ended.send_modify(|n| *n += 1);
        }
        Ok(rec)
    }

    /// Creates a run of `kind` that starts now (`running`).
    ///
    /// # Errors
    /// Database or I/O errors; nothing is kept then.
    pub fn begin(
        &self,
        kind: &str,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<RunRecord, StoreError> {
        self.create_kind(kind, None, |r| {
            r.state = RunState::Running;
            r.started_at = Some(now_rfc3339());
            f(r);
        })
    }

    /// Moves an open run to `state` (`queued` or `running`; a final state
    /// is [`RunStore::finish`]'s), stamping `started_at` when it first
    /// runs, and applies `f`. `Ok(None)`, with nothing changed, if the run
    /// had already ended.
    ///
    /// # Errors
    /// Database errors, or an unknown run; nothing changes then.
    pub fn advance(
        &self,
        id: u64,
        state: RunState,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<Option<RunRecord>, StoreError> {
        debug_assert!(!state.is_final(), "a run ends through finish");
        self.transition(id, state, None, f)
    }

    /// Marks a queued run `running` and applies `f`.
    ///
    /// # Errors
    /// As [`RunStore::advance`].
    pub fn start(
        &self,
        id: u64,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<Option<RunRecord>, StoreError> {
        self.advance(id, RunState::Running, f)
    }

    /// Ends an open run in the final `state` with `message`, stamps
    /// `finished_at`, applies `f` and wakes every waiter. `Ok(None)`, with
    /// nothing changed, if it had already ended.
    ///
    /// # Errors
    /// Database errors, or an unknown run; nothing changes then.
    pub fn finish(
        &self,
        id: u64,
        state: RunState,
        message: Option<String>,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<Option<RunRecord>, StoreError> {
        debug_assert!(state.is_final(), "finish takes a final state");
        self.transition(id, state, Some(message), f)
    }

    /// Ends a run that never started (still `queued`) in `state` with
    /// `message`; a run that started is left alone (`Ok(None)`).
    ///
    /// # Errors
    /// Database errors, or an unknown run; nothing changes then.
    pub fn not_started(
        &self,
        id: u64,
        state: RunState,
        message: String,
    ) -> Result<Option<RunRecord>, StoreError> {
        if self.get(id).is_some_and(|r| r.state != RunState::Queued) {
            return Ok(None);
        }
        self.finish(id, state, Some(message), |_| {})
    }

    /// Changes what a run recorded (timings, results, files), never its
    /// state or time stamps: those go through the lifecycle above.
    ///
    /// # Errors
    /// Database errors, or an unknown run; nothing changes then.
    pub fn update(&self, id: u64, f: impl FnOnce(&mut RunRecord)) -> Result<RunRecord, StoreError> {
        self.change(id, |r| {
            let kept = (r.state, r.started_at.clone(), r.finished_at.clone());
            f(r);
            debug_assert_eq!(
                r.state, kept.0,
                "run {id}: a state change outside the lifecycle"
            );
            (r.state, r.started_at, r.finished_at) = kept;
        })
    }

    /// Waits until run `id` is final and returns it; `None` for a run that
    /// does not exist.
    pub async fn wait_final(&self, id: u64) -> Option<RunRecord> {
        let mut ended = self.ended.subscribe();
        loop {
            let found = self.lookup(id);
            match found {
                Ok(Some(r)) if r.state.is_final() => return Some(r),
                Ok(None) => return None,
                Ok(Some(_)) => {}
                // Not a reason to give up on the run: look again at the
                // next change.
                Err(e) => tracing::error!(run = id, "{e}"),
            }
            // The sender lives as long as the store.
            if ended.changed().await.is_err() {
                return self.get(id);
            }
        }
    }

    fn transition(
        &self,
        id: u64,
        state: RunState,
        message: Option<Option<String>>,
        f: impl FnOnce(&mut RunRecord),
    ) -> Result<Option<RunRecord>, StoreError> {
        let mut open = true;
        let rec = self.change(id, |r| {
            if r.state.is_final() {
                open = false;
                return;
            }
            if state != RunState::Queued && r.started_at.is_none() && !state.is_final() {
                r.started_at = Some(now_rfc3339());
            }
            r.state = state;
            if let Some(m) = message {
                r.finished_at = Some(now_rfc3339());
                r.message = m;
            }
            f(r);
        })?;
        Ok(open.then_some(rec))
    }
}
