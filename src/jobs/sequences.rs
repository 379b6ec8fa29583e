//! Sequences on the job queue: queued, followed, confirmed and cancelled.

use super::*;

impl Jobs {
    pub(super) async fn run_sequence(&self, run: u64, plan: &Plan) {
        let control = Arc::new(Control::default());
        {
            let mut inner = self.lock();
            if inner.closed {
                return;
            }
            inner.sequence = Some((run, Arc::clone(&control)));
        }
        let runner = Runner {
            device: &self.device,
            runs: &self.runs,
            control: &control,
            time_scale: self.time_scale,
            publish: &self.progress,
        };
        runner.run(run, plan).await;
        self.lock().sequence = None;
    }

    /// Queues a checked sequence; it runs after the jobs before it.
    ///
    /// # Errors
    /// A store error; nothing is queued then.
    pub fn enqueue_sequence(&self, plan: Plan) -> Result<Progress, JobError> {
        let mut progress = None;
        let rec = self
            .runs
            .create_kind("sequence", None, |r| {
                let p = Progress::queued(r.id, &plan);
                r.result = Some(serde_json::to_value(&p).expect("progress serializes"));
                progress = Some(p);
            })
            .map_err(store_err)?;
        self.lock().queue.push_back(Job::Sequence {
            run: rec.id,
            plan: Arc::new(plan),
        });
        self.notify.notify_one();
        Ok(progress.expect("set when created"))
    }

    /// A sequence's progress, as stored.
    ///
    /// # Errors
    /// [`JobError::NoSequence`], or a store error.
    pub fn sequence(&self, id: u64) -> Result<Progress, JobError> {
        let r = self
            .runs
            .get(id)
            .filter(|r| r.kind == "sequence")
            .ok_or(JobError::NoSequence(id))?;
        let mut p: Progress = r
            .result
            .clone()
            .and_then(|v| serde_json::from_value(v).ok())
            .ok_or_else(|| JobError::Store(format!("sequence {id}: progress unreadable")))?;
        // The run's own state is the authority once it is final (a crash
        // marks it `interrupted` without touching the progress).
        if r.state.is_final() && !p.state.is_final() {
            p.state = match r.state {
                RunState::Completed => Phase::Completed,
                RunState::Aborted => Phase::Aborted,
                RunState::Interrupted => Phase::Interrupted,
                _ => Phase::Failed,
            };
            p.prompt = None;
            p.current = None;
            if p.error.is_none() {
                p.error.clone_from(&r.message);
            }
        }
        Ok(p)
    }

    pub(super) fn sequence_conflict(&self, id: u64, what: &str) -> JobError {
        match self.sequence(id) {
            Ok(p) => JobError::SequenceConflict {
                id,
                state: serde_json::to_value(p.state)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                what: what.into(),
            },
            Err(e) => e,
        }
    }

    /// Confirms the prompt sequence `id` waits at.
    ///
    /// # Errors
    /// [`JobError::NoSequence`], or a conflict if it is not waiting.
    pub fn confirm_sequence(&self, id: u64) -> Result<Progress, JobError> {
        let control = self
            .lock()
            .sequence
            .as_ref()
            .filter(|(run, _)| *run == id)
            .map(|(_, c)| Arc::clone(c));
        // Stored at once, so that nobody reads the prompt as still waiting.
        let store = || {
            let _ = self.runs.update(id, |r| {
                if let Some(p) = r.result.as_mut() {
                    if p["state"] == serde_json::json!(Phase::WaitingForOperator) {
                        p["state"] = serde_json::json!(Phase::Running);
                        p["prompt"] = serde_json::Value::Null;
                        p["weight"] = serde_json::Value::Null;
                    }
                }
            });
        };
        match control {
            Some(c) if c.confirm(store) => self.sequence(id),
            _ => Err(self.sequence_conflict(id, "it is not waiting for a confirmation")),
        }
    }

    /// Cancels sequence `id`: a queued one never starts; a running one
    /// stops (the machine is stopped if a step is moving it).
    ///
    /// # Errors
    /// [`JobError::NoSequence`], or a conflict if it has ended.
    pub async fn cancel_sequence(&self, id: u64) -> Result<Progress, JobError> {
        let (queued, control) = {
            let mut inner = self.lock();
            let before = inner.queue.len();
            inner
                .queue
                .retain(|j| !matches!(j, Job::Sequence { run, .. } if *run == id));
            let queued = inner.queue.len() < before;
            let control = inner
                .sequence
                .as_ref()
                .filter(|(run, _)| *run == id)
                .map(|(_, c)| Arc::clone(c));
            (queued, control)
        };
        if queued {
            self.close_sequence(id, "cancelled by the operator");
            return self.sequence(id);
        }
        let Some(c) = control else {
            return Err(self.sequence_conflict(id, "it is not queued or running"));
        };
        c.cancel("cancelled by the operator");
        // A step that moves the machine or reads it ends only when the
        // device task is interrupted.
        let busy = self.device.status().state != crate::machine::DaemonState::Idle;
        if busy {
            self.device
                .stop()
                .await
                .map_err(|e| JobError::Store(e.to_string()))?;
        }
        // The runner closes the run at once; wait for it briefly.
        for _ in 0..100 {
            let p = self.sequence(id)?;
            if p.state.is_final() {
                return Ok(p);
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        self.sequence(id)
    }

    /// Marks sequence run `run` `aborted` unless it has ended.
    pub(super) fn close_sequence(&self, run: u64, why: &str) {
        let _ = self
            .runs
            .finish(run, RunState::Aborted, Some(why.to_string()), |r| {
                if let Some(p) = r.result.as_mut() {
                    p["state"] = serde_json::json!(Phase::Aborted);
                    p["error"] = serde_json::json!(why);
                    p["prompt"] = serde_json::Value::Null;
                    p["current"] = serde_json::Value::Null;
                }
            });
    }

    /// Progress of the sequence being carried out, for the live stream.
    pub fn watch_sequences(&self) -> watch::Receiver<Option<Progress>> {
        self.progress.subscribe()
    }
}
