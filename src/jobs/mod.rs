//! The job queue: queued recoats and multi-layer prints, carried out one at
//! a time, in order, by a runner task in front of the device task.
//!
//! A print is N layers; each layer is a recoat run (`kind = "print_layer"`,
//! with `print_id` and `layer`). After a layer the print waits for the
//! "layer exposed" call (`continue`) or, if it has one, its dwell. Pause is
//! a state of its own: between layers the machine is at rest with the blade
//! up at home (every recoat cycle ends there); a pause asked for during a
//! layer takes effect when the layer is done. Resume re-arms the dwell.
//! Prints are stored in the run database and survive restarts; one that a
//! crash interrupted is marked `interrupted`, never resumed by itself.

pub mod calibration;

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::Notify;

use tokio::sync::watch;

use crate::machine::{DeviceHandle, StartError};
use crate::recoat::RecoatParams;
use crate::runs::{RunRecord, RunState, RunStore, now_rfc3339};
use crate::sequence::{Control, Phase, Plan, Progress, Runner};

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

    fn name(self) -> String {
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
    paused_from: Option<PrintState>,
    #[serde(default)]
    cancel_requested: bool,
    #[serde(default)]
    continue_requested: bool,
}

/// Why a job request was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobError {
    /// No such print.
    #[error("print {0} not found")]
    NotFound(u64),
    /// The request does not fit the print's state.
    #[error("print {id} is {state}: {what}")]
    Conflict {
        /// The print.
        id: u64,
        /// Its state.
        state: String,
        /// What would be needed.
        what: String,
    },
    /// No such sequence.
    #[error("sequence {0} not found")]
    NoSequence(u64),
    /// The request does not fit the sequence's state.
    #[error("sequence {id} is {state}: {what}")]
    SequenceConflict {
        /// The sequence.
        id: u64,
        /// Its state.
        state: String,
        /// What would be needed.
        what: String,
    },
    /// The store failed; nothing changed.
    #[error("{0}")]
    Store(String),
}

/// A job in the queue.
#[derive(Debug, Clone, PartialEq)]
enum Job {
    Recoat { run: u64, params: RecoatParams },
    Print { id: u64 },
    Sequence { run: u64, plan: Arc<Plan> },
}

#[derive(Default)]
struct Inner {
    queue: VecDeque<Job>,
    active: Option<Job>,
    /// The control of the sequence being carried out.
    sequence: Option<(u64, Arc<Control>)>,
    /// Set at shutdown: no job starts any more.
    closed: bool,
}

/// The job queue; cheap to clone.
#[derive(Clone)]
pub struct Jobs {
    inner: Arc<Mutex<Inner>>,
    notify: Arc<Notify>,
    runs: Arc<RunStore>,
    device: DeviceHandle,
    time_scale: f64,
    progress: Arc<watch::Sender<Option<Progress>>>,
}

fn store_err(e: crate::runs::StoreError) -> JobError {
    JobError::Store(e.to_string())
}

impl Jobs {
    /// Starts the runner. Prints a crash left active become `interrupted`.
    /// `time_scale` is device seconds per wall second (for sequence waits).
    ///
    /// # Errors
    /// The store could not be read or written.
    pub fn start(
        runs: Arc<RunStore>,
        device: DeviceHandle,
        time_scale: f64,
    ) -> Result<Self, JobError> {
        let jobs = Self {
            inner: Arc::default(),
            notify: Arc::new(Notify::new()),
            runs,
            device,
            time_scale,
            progress: Arc::new(watch::channel(None).0),
        };
        let stale: Vec<PrintRecord> = jobs.runs.prints(None, usize::MAX >> 1).map_err(store_err)?;
        for mut p in stale.into_iter().filter(|p| !p.state.is_final()) {
            p.state = PrintState::Interrupted;
            p.finished_at = Some(now_rfc3339());
            p.message = Some("the daemon stopped while this print was active".into());
            jobs.put(&p)?;
        }
        tokio::spawn(jobs.clone().runner());
        Ok(jobs)
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn put(&self, p: &PrintRecord) -> Result<(), JobError> {
        self.runs
            .put_print(p.id, &p.state.name(), &p.created_at, p)
            .map_err(store_err)
    }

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

    /// What holds the machine, if anything: the reason a direct recoat is
    /// refused.
    pub fn busy(&self) -> Option<String> {
        let inner = self.lock();
        let describe = |j: &Job| match j {
            Job::Recoat { run, .. } => format!("queued recoat {run}"),
            Job::Print { id } => match self.print(*id) {
                Ok(p) => format!("print {id} is {}", p.state.name()),
                Err(_) => format!("print {id}"),
            },
            Job::Sequence { run, plan } => format!("sequence {run} ({})", plan.name),
        };
        if let Some(j) = &inner.active {
            return Some(describe(j));
        }
        inner
            .queue
            .front()
            .map(|j| format!("{} ({} job(s) queued)", describe(j), inner.queue.len()))
    }

    /// Queues a recoat; it runs after the jobs before it.
    ///
    /// # Errors
    /// A store error; nothing is queued then.
    pub fn enqueue_recoat(&self, params: RecoatParams) -> Result<RunRecord, JobError> {
        let rec = self.runs.create(params).map_err(store_err)?;
        self.lock().queue.push_back(Job::Recoat {
            run: rec.id,
            params,
        });
        self.notify.notify_one();
        Ok(rec)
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
    fn change(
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

    /// The operator's stop: every queued job is dropped (queued recoats end
    /// `aborted`, active prints `cancelled`), then the machine is stopped.
    ///
    /// # Errors
    /// [`StartError::Unavailable`] if the device task has ended.
    pub async fn stop_all(&self) -> Result<Option<u64>, StartError> {
        let dropped = self.take_jobs(false, "stopped by the operator");
        self.close_jobs(dropped, "stopped by the operator");
        self.device.stop().await
    }

    /// Empties the queue and returns its jobs with the active one, except
    /// an active sequence: that is cancelled with `why` and closed by its
    /// runner, which logs the step it interrupted. With `close`, no job
    /// starts afterwards.
    fn take_jobs(&self, close: bool, why: &str) -> Vec<Job> {
        let mut inner = self.lock();
        inner.closed |= close;
        let mut all: Vec<Job> = inner.queue.drain(..).collect();
        all.extend(
            inner
                .active
                .clone()
                .filter(|j| !matches!(j, Job::Sequence { .. })),
        );
        if let Some((_, c)) = &inner.sequence {
            c.cancel(why);
        }
        all
    }

    /// Closes the jobs at shutdown, before the device task goes to the
    /// safe state: nothing new starts, queued runs and sequences end
    /// `aborted`, active prints `interrupted`, and the sequence being
    /// carried out is cancelled (see [`Jobs::finish_shutdown`]). The run
    /// the device task is carrying out is closed by the device task itself.
    pub fn shutdown(&self) {
        let dropped = self.take_jobs(true, "the daemon shut down");
        for j in &dropped {
            if let Job::Print { id } = j {
                let _ = self.change(*id, |p| {
                    if !p.state.is_final() {
                        p.state = PrintState::Interrupted;
                        p.finished_at = Some(now_rfc3339());
                        p.message = Some("the daemon shut down while this print was active".into());
                    }
                    Ok(())
                });
            }
        }
        self.close_jobs(dropped, "the daemon shut down");
        self.notify.notify_one();
    }

    /// After the device task has ended: gives the sequence that was being
    /// carried out a moment to log its last step, then closes it `aborted`
    /// if it has not closed itself.
    pub async fn finish_shutdown(&self) {
        let active = self.lock().sequence.as_ref().map(|(run, _)| *run);
        let Some(run) = active else { return };
        for _ in 0..100 {
            if self.runs.get(run).is_none_or(|r| r.state.is_final()) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        self.close_sequence(run, "the daemon shut down");
    }

    /// Marks dropped jobs' queued runs and sequences `aborted` and asks
    /// active prints to end.
    fn close_jobs(&self, dropped: Vec<Job>, why: &str) {
        for j in dropped {
            match j {
                Job::Sequence { run, .. } => self.close_sequence(run, why),
                Job::Recoat { run, .. } => {
                    let _ = self.runs.not_started(
                        run,
                        RunState::Aborted,
                        format!("{why} before it started"),
                    );
                }
                Job::Print { id } => {
                    let _ = self.change(id, |p| {
                        if p.state.is_final() {
                            return Ok(());
                        }
                        if p.state == PrintState::Recoating {
                            p.cancel_requested = true;
                        } else {
                            p.state = PrintState::Cancelled;
                        }
                        if p.message.is_none() {
                            p.message = Some(format!(
                                "{why} after {} of {} layers",
                                p.next_layer, p.layers
                            ));
                        }
                        Ok(())
                    });
                }
            }
        }
    }

    async fn runner(self) {
        loop {
            let job = {
                let mut inner = self.lock();
                if inner.closed {
                    return;
                }
                inner.active = inner.queue.pop_front();
                inner.active.clone()
            };
            match job {
                None => self.notify.notified().await,
                Some(Job::Recoat { run, params }) => {
                    self.run_one(run, params).await;
                }
                Some(Job::Print { id }) => self.run_print(id).await,
                Some(Job::Sequence { run, plan }) => self.run_sequence(run, &plan).await,
            }
            self.lock().active = None;
        }
    }

    /// Carries out a queued run and waits for its end.
    async fn run_one(&self, run: u64, params: RecoatParams) -> Option<RunRecord> {
        match self.device.run_queued(run, params).await {
            Ok(_) => Some(self.wait_final(run).await),
            Err(e) => {
                tracing::warn!(run, "queued run not started: {e}");
                let _ = self
                    .runs
                    .not_started(run, RunState::Fault, format!("not started: {e}"));
                None
            }
        }
    }

    async fn wait_final(&self, run: u64) -> RunRecord {
        wait_final(&self.runs, run).await
    }

    async fn run_sequence(&self, run: u64, plan: &Plan) {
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

    fn sequence_conflict(&self, id: u64, what: &str) -> JobError {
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
    fn close_sequence(&self, run: u64, why: &str) {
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

    async fn run_print(&self, id: u64) {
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

    async fn run_layer(&self, id: u64) {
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

/// Waits until run `run` is final and returns it.
pub(crate) async fn wait_final(runs: &RunStore, run: u64) -> RunRecord {
    runs.wait_final(run)
        .await
        .unwrap_or_else(|| panic!("run {run} vanished from the store"))
}
