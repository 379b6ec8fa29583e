//! Multi-layer prints on the job queue: their records, and the layer loop
//! with continue, dwell, pause, resume and cancel.

use super::*;

/// Where a print stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PrintState {
    /// Accepted; waits for the jobs before it.
    Queued,
    /// A layer is being recoated.
    Recoating,
    /// Waiting for `continue` (the layer was exposed) or the dwell.
    Waiting,
    /// Paused by the operator; the machine is at rest.
    Paused,
    /// Every layer was recoated.
    Completed,
    /// Cancelled (or stopped) by the operator.
    Cancelled,
    /// A layer did not complete.
    Failed,
    /// The daemon stopped while the print was active.
    Interrupted,
}

impl PrintState {
    /// The print has ended.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            PrintState::Completed
                | PrintState::Cancelled
                | PrintState::Failed
                | PrintState::Interrupted
        )
    }

    pub(super) fn name(self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .expect("states serialise as strings")
    }
}

/// A print as stored and returned by the API.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrintRecord {
    /// Print number.
    pub id: u64,
    /// Where it stands.
    pub state: PrintState,
    /// Number of layers.
    pub layers: u32,
    /// The recoat of every layer.
    pub params: RecoatParams,
    /// Wait after each layer before the next starts by itself, s; `None`:
    /// only `continue` starts it.
    pub dwell_s: Option<f64>,
    /// When it was accepted.
    pub created_at: String,
    /// When it ended.
    pub finished_at: Option<String>,
    /// Index of the next layer to recoat (= layers done).
    pub next_layer: u32,
    /// The layer runs, in order.
    pub runs: Vec<u64>,
    /// A pause asked for during a layer, taking effect after it.
    pub pause_requested: bool,
    /// When the current wait began (dwell counted from here).
    pub waiting_since: Option<String>,
    /// Why it ended, if not completed.
    pub message: Option<String>,
    /// The state a pause interrupted (`queued` or `waiting`).
    #[serde(default)]
    pub(super) paused_from: Option<PrintState>,
    #[serde(default)]
    pub(super) cancel_requested: bool,
    #[serde(default)]
    pub(super) continue_requested: bool,
}

impl Jobs {
    /// One print.
    ///
    /// # Errors
    /// [`JobError::NotFound`], or a store error.
    pub fn print(&self, id: u64) -> Result<PrintRecord, JobError> {
        self.runs
            .prints(Some(id), 1)
            .map_err(store_err)?
            .pop()
            .ok_or(JobError::NotFound(id))
    }

    /// Prints, newest first.
    ///
    /// # Errors
    /// A store error.
    pub fn prints(&self, limit: usize) -> Result<Vec<PrintRecord>, JobError> {
        self.runs.prints(None, limit).map_err(store_err)
    }

    /// Queues a print of `layers` layers.
    ///
    /// # Errors
    /// A store error; nothing is queued then.
    pub fn create_print(
        &self,
        layers: u32,
        params: RecoatParams,
        dwell_s: Option<f64>,
    ) -> Result<PrintRecord, JobError> {
        let mut inner = self.lock();
        let id = self.runs.next_print_id().map_err(store_err)?;
        let p = PrintRecord {
            id,
            state: PrintState::Queued,
            layers,
            params,
            dwell_s,
            created_at: now_rfc3339(),
            finished_at: None,
            next_layer: 0,
            runs: Vec::new(),
            pause_requested: false,
            waiting_since: None,
            message: None,
            paused_from: None,
            cancel_requested: false,
            continue_requested: false,
        };
        self.put(&p)?;
        inner.queue.push_back(Job::Print { id });
        drop(inner);
        self.notify.notify_one();
        Ok(p)
    }

    /// Changes a print under the queue's lock and wakes the runner.
    pub(super) fn change(
        &self,
        id: u64,
        f: impl FnOnce(&mut PrintRecord) -> Result<(), String>,
    ) -> Result<PrintRecord, JobError> {
        let mut inner = self.lock();
        let mut p = self.print(id)?;
        if let Err(what) = f(&mut p) {
            return Err(JobError::Conflict {
                id,
                state: p.state.name(),
                what,
            });
        }
        if p.state.is_final() {
            p.finished_at.get_or_insert_with(now_rfc3339);
            inner.queue.retain(|j| *j != Job::Print { id });
        }
        self.put(&p)?;
        drop(inner);
        self.notify.notify_one();
        Ok(p)
    }

    /// The layer was exposed: start the next one.
    ///
    /// # Errors
    /// [`JobError::Conflict`] unless the print is waiting.
    pub fn continue_print(&self, id: u64) -> Result<PrintRecord, JobError> {
        self.change(id, |p| {
            if p.state != PrintState::Waiting {
                return Err("continue needs it waiting for the layer to be exposed".into());
            }
            p.continue_requested = true;
            Ok(())
        })
    }

    /// Pauses a print: at once if it is queued or waiting, after the
    /// current layer if one is being recoated.
    ///
    /// # Errors
    /// [`JobError::Conflict`] if it is paused or has ended.
    pub fn pause(&self, id: u64) -> Result<PrintRecord, JobError> {
        self.change(id, |p| match p.state {
            PrintState::Queued | PrintState::Waiting => {
                p.paused_from = Some(p.state);
                p.state = PrintState::Paused;
                p.continue_requested = false;
                Ok(())
            }
            PrintState::Recoating if !p.pause_requested => {
                p.pause_requested = true;
                Ok(())
            }
            _ => Err("pause needs it queued, recoating or waiting".into()),
        })
    }

    /// Resumes a paused print; a dwell counts from now.
    ///
    /// # Errors
    /// [`JobError::Conflict`] unless the print is paused.
    pub fn resume(&self, id: u64) -> Result<PrintRecord, JobError> {
        self.change(id, |p| {
            if p.state != PrintState::Paused {
                return Err("resume needs it paused".into());
            }
            p.state = p.paused_from.take().unwrap_or(PrintState::Waiting);
            if p.state == PrintState::Waiting {
                p.waiting_since = Some(now_rfc3339());
            }
            Ok(())
        })
    }

    /// Cancels a print; a layer being recoated is stopped (its run ends
    /// `aborted`, its trace kept).
    ///
    /// # Errors
    /// [`JobError::Conflict`] if it has ended.
    pub async fn cancel(&self, id: u64) -> Result<PrintRecord, JobError> {
        let p = self.change(id, |p| match p.state {
            PrintState::Queued | PrintState::Waiting | PrintState::Paused => {
                p.state = PrintState::Cancelled;
                p.message = Some("cancelled by the operator".into());
                Ok(())
            }
            PrintState::Recoating => {
                p.cancel_requested = true;
                Ok(())
            }
            _ => Err("it has already ended".into()),
        })?;
        if p.state == PrintState::Recoating {
            let _ = self.device.stop().await;
        }
        self.print(id)
    }

    pub(super) async fn run_print(&self, id: u64) {
        loop {
            let Ok(p) = self.print(id) else { return };
            let start = match p.state {
                PrintState::Queued => true,
                PrintState::Waiting if p.continue_requested => true,
                PrintState::Waiting => {
                    let waited = p
                        .waiting_since
                        .as_deref()
                        .and_then(|t| humantime::parse_rfc3339_weak(t).ok())
                        .and_then(|t| t.elapsed().ok())
                        .unwrap_or_default();
                    match p.dwell_s {
                        Some(d) if waited.as_secs_f64() >= d => true,
                        Some(d) => {
                            let left = Duration::from_secs_f64(d - waited.as_secs_f64());
                            tokio::select! {
                                _ = self.notify.notified() => {}
                                _ = tokio::time::sleep(left) => {}
                            }
                            continue;
                        }
                        None => {
                            self.notify.notified().await;
                            continue;
                        }
                    }
                }
                PrintState::Paused => {
                    self.notify.notified().await;
                    continue;
                }
                PrintState::Recoating => false,
                _ => return,
            };
            if start {
                self.run_layer(id).await;
            }
        }
    }

    pub(super) async fn run_layer(&self, id: u64) {
        let Ok(p) = self.print(id) else { return };
        let layer = p.next_layer;
        let created = self
            .runs
            .create_kind("print_layer", Some(p.params), |r| {
                r.print_id = Some(id);
                r.layer = Some(layer);
            })
            .map_err(store_err);
        let run = match created {
            Ok(r) => r.id,
            Err(e) => {
                let _ = self.change(id, |p| {
                    p.state = PrintState::Failed;
                    p.message = Some(format!("layer {layer}: {e}"));
                    Ok(())
                });
                return;
            }
        };
        let _ = self.change(id, |p| {
            p.state = PrintState::Recoating;
            p.continue_requested = false;
            p.runs.push(run);
            Ok(())
        });
        let rec = self.run_one(run, p.params).await;
        let _ = self.change(id, |p| {
            let ended = rec.as_ref().map(|r| r.state);
            if p.cancel_requested {
                p.state = PrintState::Cancelled;
                if p.message.is_none() {
                    p.message = Some(format!("cancelled by the operator during layer {layer}"));
                }
                if ended == Some(RunState::Completed) {
                    p.next_layer += 1;
                }
                return Ok(());
            }
            if ended != Some(RunState::Completed) {
                p.state = PrintState::Failed;
                let why = rec
                    .as_ref()
                    .and_then(|r| r.message.clone())
                    .unwrap_or_else(|| "it could not start".into());
                let how = ended.map_or("not started".to_string(), |s| {
                    serde_json::to_value(s)
                        .ok()
                        .and_then(|v| v.as_str().map(str::to_string))
                        .unwrap_or_default()
                });
                p.message = Some(format!("layer {layer} (run {run}) ended {how}: {why}"));
                return Ok(());
            }
            p.next_layer += 1;
            if p.next_layer >= p.layers {
                p.state = PrintState::Completed;
            } else if p.pause_requested {
                p.pause_requested = false;
                p.paused_from = Some(PrintState::Waiting);
                p.state = PrintState::Paused;
            } else {
                p.state = PrintState::Waiting;
                p.waiting_since = Some(now_rfc3339());
            }
            Ok(())
        });
    }
}
