//! Multi-layer prints on the job queue: their records, and the layer loop
//! with continue, dwell, pause, resume and cancel.

use super::*;
use crate::monitor::{Action, LayerFeatures, LayerReport, MonitorSettings, PrintMonitor, Verdict};
use sim_hal::defects::PrintDefects;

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
    /// The layer monitor stopped it (a class whose policy is `stop`).
    Stopped,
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
                | PrintState::Stopped
        )
    }

    pub(super) fn name(self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .expect("states serialise as strings")
    }
}

/// A finding of the layer monitor that called for more than recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alert {
    /// The layer.
    pub layer: u32,
    /// The layer's verdict.
    pub verdict: Verdict,
    /// What the print did.
    pub action: Action,
    /// The monitor's account of the layer.
    pub message: String,
}

/// Most alerts kept on a print record.
const MAX_ALERTS: usize = 100;

/// One layer of a print as `GET /api/v1/prints/{id}/layers` lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PrintLayer {
    /// The layer, from 0.
    pub layer: u32,
    /// Its run.
    pub run: u64,
    /// The run's state.
    pub state: RunState,
    /// The monitor's verdict (absent: not judged).
    pub verdict: Option<Verdict>,
    /// What the monitor found.
    pub monitor: Option<LayerReport>,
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
    /// The layer monitor's settings for this print (absent: not
    /// monitored).
    #[serde(default)]
    pub monitor: Option<MonitorSettings>,
    /// What the simulated machine makes go wrong (simulated machine only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sim: Option<PrintDefects>,
    /// The layer monitor's findings that called for more than recording,
    /// with what the print did (the newest 100).
    #[serde(default)]
    pub alerts: Vec<Alert>,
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

    /// Up to `limit` of a print's layers from layer `from`, with what the
    /// monitor found in each, and the next page's `from` if there is one.
    ///
    /// # Errors
    /// [`JobError::NotFound`], or a store error.
    pub fn print_layers(
        &self,
        id: u64,
        from: u32,
        limit: u32,
    ) -> Result<(Vec<PrintLayer>, Option<u32>), JobError> {
        let p = self.print(id)?;
        let start = (from as usize).min(p.runs.len());
        let end = (start + limit as usize).min(p.runs.len());
        let mut out = Vec::with_capacity(end - start);
        for (i, run) in p.runs.iter().enumerate().take(end).skip(start) {
            let Some(r) = self.runs.lookup(*run).map_err(store_err)? else {
                continue;
            };
            out.push(PrintLayer {
                layer: r.layer.unwrap_or(i as u32),
                run: *run,
                state: r.state,
                verdict: r.monitor.as_ref().map(|m| m.verdict),
                monitor: r.monitor,
            });
        }
        let next = (end < p.runs.len()).then_some(end as u32);
        Ok((out, next))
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
        monitor: Option<MonitorSettings>,
        sim: Option<PrintDefects>,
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
            monitor,
            sim,
            alerts: Vec::new(),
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
            // The reason for the pause is answered.
            p.message = None;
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
                _ => {
                    self.monitors_lock().remove(&id);
                    if p.state == PrintState::Stopped {
                        // The machine is at rest after the layer; make sure
                        // it is in its safe state.
                        let _ = self.device.stop().await;
                    }
                    return;
                }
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
        if let (Some(m), Some(d)) = (&self.sim, &p.sim) {
            m.set_layer_defects(Some(d.at_layer(layer, &m.params().powder)));
        }
        let rec = self.run_one(run, p.params).await;
        if let Some(m) = &self.sim {
            m.set_layer_defects(None);
        }
        let completed = rec.as_ref().is_some_and(|r| r.state == RunState::Completed);
        let judged = match (&p.monitor, completed) {
            (Some(s), true) if s.enabled => self.judge(&p, s, layer, run).await,
            _ => None,
        };
        let _ = self.change(id, |p| {
            let ended = rec.as_ref().map(|r| r.state);
            let action = judged.as_ref().map(|(a, _)| *a).unwrap_or(Action::Record);
            if let Some((a, report)) = judged.as_ref().filter(|(a, _)| *a != Action::Record) {
                p.alerts.push(Alert {
                    layer,
                    verdict: report.verdict,
                    action: *a,
                    message: report.describe(),
                });
                if p.alerts.len() > MAX_ALERTS {
                    p.alerts.remove(0);
                }
            }
            if ended == Some(RunState::Completed) && !p.cancel_requested {
                if let Some((_, report)) = judged.as_ref() {
                    match action {
                        Action::Stop => {
                            p.next_layer += 1;
                            p.state = PrintState::Stopped;
                            p.message = Some(format!(
                                "stopped by the layer monitor: {}",
                                report.describe()
                            ));
                            return Ok(());
                        }
                        Action::Pause if p.next_layer + 1 < p.layers => {
                            p.pause_requested = true;
                            p.message = Some(format!(
                                "paused by the layer monitor: {}",
                                report.describe()
                            ));
                        }
                        _ => {}
                    }
                }
            }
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

    fn monitors_lock(
        &self,
    ) -> std::sync::MutexGuard<'_, std::collections::HashMap<u64, PrintMonitor>> {
        self.monitors.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Reads layer `layer`'s trace and judges it with the print's monitor
    /// (made on its first layer); stores the report with the layer's run,
    /// and a revised earlier layer's with that one; counts and streams
    /// both. Returns the strongest action the layer's classes call for.
    /// A trace that cannot be read is logged and judged as nothing.
    async fn judge(
        &self,
        p: &PrintRecord,
        settings: &MonitorSettings,
        layer: u32,
        run: u64,
    ) -> Option<(Action, LayerReport)> {
        let mut monitor = self
            .monitors_lock()
            .remove(&p.id)
            .unwrap_or_else(|| PrintMonitor::new(Arc::new(settings.clone())));
        let path = self.runs.trace_path(run);
        let joined = tokio::task::spawn_blocking(move || {
            let judged = crate::trace::read_rows(&path).map(|rows| {
                let f = LayerFeatures::from_rows(&rows, monitor.settings());
                monitor.analyse(layer, f)
            });
            (monitor, judged)
        })
        .await;
        let Ok((monitor, judged)) = joined else {
            tracing::error!(print = p.id, run, "layer monitor: the analysis panicked");
            return None;
        };
        self.monitors_lock().insert(p.id, monitor);
        let (report, revised) = match judged {
            Ok(r) => r,
            Err(e) => {
                tracing::warn!(print = p.id, run, "layer monitor: {e}");
                return None;
            }
        };
        self.publish(p.id, run, &report, false);
        if let Some(rev) = revised {
            if let Some(&prev) = p.runs.get(rev.layer as usize) {
                self.publish(p.id, prev, &rev, true);
                if settings.policy.action(Verdict::Debris) >= Action::Warn {
                    tracing::warn!(
                        print = p.id,
                        run = prev,
                        "layer monitor: {}",
                        rev.describe()
                    );
                }
            }
        }
        let action = report
            .classes
            .iter()
            .map(|c| settings.policy.action(*c))
            .max()
            .unwrap_or(Action::Record);
        if action >= Action::Warn {
            tracing::warn!(
                print = p.id,
                run,
                ?action,
                "layer monitor: {}",
                report.describe()
            );
        }
        Some((action, report))
    }

    /// Stores a layer's report with its run, counts it and streams it.
    fn publish(&self, print_id: u64, run: u64, report: &LayerReport, revised: bool) {
        if let Err(e) = self.runs.update(run, |r| r.monitor = Some(report.clone())) {
            tracing::warn!(
                print = print_id,
                run,
                "layer monitor: the report was not stored: {e}"
            );
        }
        self.device.metrics().count_layer(report, revised);
        let _ = self.layers.send(Arc::new(LayerMessage {
            print_id,
            run,
            report: report.clone(),
            revised,
        }));
    }
}
