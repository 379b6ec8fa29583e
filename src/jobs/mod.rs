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
pub mod sequence;

mod prints;
mod sequences;

pub use prints::{PrintRecord, PrintState};

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::Notify;

use tokio::sync::watch;

use crate::machine::{DeviceHandle, StartError};
use crate::recoat::RecoatParams;
use crate::runs::{RunRecord, RunState, RunStore, now_rfc3339};
use sequence::{Control, Phase, Plan, Progress, Runner};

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
    /// The simulated machine, which makes a print's defects.
    sim: Option<sim_hal::SimMachine>,
    /// The layer monitor of each active print.
    monitors: Arc<Mutex<std::collections::HashMap<u64, crate::monitor::PrintMonitor>>>,
    /// Every layer the monitor judged, for the live stream.
    layers: tokio::sync::broadcast::Sender<Arc<LayerMessage>>,
}

/// A print layer the monitor judged (or judged again), as the live stream
/// sends it.
#[derive(Debug, Clone, Serialize)]
pub struct LayerMessage {
    /// The print.
    pub print_id: u64,
    /// The layer's run.
    pub run: u64,
    /// What the monitor found.
    pub report: crate::monitor::LayerReport,
    /// A later layer changed this layer's verdict (a contact that did not
    /// come back is debris).
    pub revised: bool,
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
        sim: Option<sim_hal::SimMachine>,
    ) -> Result<Self, JobError> {
        let jobs = Self {
            inner: Arc::default(),
            notify: Arc::new(Notify::new()),
            runs,
            device,
            time_scale,
            progress: Arc::new(watch::channel(None).0),
            sim,
            monitors: Arc::default(),
            layers: tokio::sync::broadcast::channel(64).0,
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

    /// Layers the monitor judges from now on.
    pub fn subscribe_layers(&self) -> tokio::sync::broadcast::Receiver<Arc<LayerMessage>> {
        self.layers.subscribe()
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn put(&self, p: &PrintRecord) -> Result<(), JobError> {
        self.runs
            .put_print(p.id, &p.state.name(), &p.created_at, p)
            .map_err(store_err)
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

    /// The operator's stop: every queued job is dropped (queued recoats end
    /// `aborted`, active prints `cancelled`), then the machine is stopped.
    ///
    /// # Errors
    /// [`StartError::Unavailable`] if the device task has ended.
    pub async fn stop_all(&self) -> Result<Option<u64>, StartError> {
        let dropped = self.take_jobs(false, "stopped by the operator");
        // The machine first: closing the dropped jobs writes to the run
        // store, which a slow disk may hold up.
        let stopped = self.device.stop().await;
        self.close_jobs(dropped, "stopped by the operator");
        stopped
    }

    /// Empties the queue and returns its jobs with the active one, except
    /// an active sequence: that is cancelled with `why` and closed by its
    /// runner, which logs the step it interrupted. With `close`, no job
    /// starts afterwards.
    fn take_jobs(&self, close: bool, why: &str) -> Vec<Job> {
        let mut inner = self.lock();
        inner.closed |= close;
        let mut all: Vec<Job> = inner.queue.drain(..).collect();
        // A recoat job that has not reached the machine yet (it waits for
        // the machine to be free) is taken from the runner too, so that it
        // never starts once the machine is free again.
        if matches!(inner.active, Some(Job::Recoat { .. })) {
            all.extend(inner.active.take());
        } else {
            all.extend(
                inner
                    .active
                    .clone()
                    .filter(|j| !matches!(j, Job::Sequence { .. })),
            );
        }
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
            if job.is_some() {
                self.machine_free().await;
            }
            match job {
                None => self.notify.notified().await,
                Some(Job::Recoat { run, params }) => {
                    // Taken by a stop while it waited for the machine.
                    if self.recoat_still_active(run) {
                        self.run_one(run, params).await;
                    }
                }
                Some(Job::Print { id }) => self.run_print(id).await,
                Some(Job::Sequence { run, plan }) => self.run_sequence(run, &plan).await,
            }
            self.lock().active = None;
        }
    }

    /// Waits until nothing else holds the machine: a recoat the API started
    /// directly on an idle machine, an identification or a calibration
    /// reading may still be under way when a queued job comes up, and the
    /// job must wait for it rather than be refused. Returns at once if the
    /// device task has ended (the job is then refused as unavailable).
    async fn machine_free(&self) {
        let mut w = self.device.watch();
        loop {
            {
                let s = w.borrow_and_update();
                if s.current_run.is_none()
                    && matches!(
                        s.state,
                        crate::machine::DaemonState::Idle | crate::machine::DaemonState::Stopped
                    )
                {
                    return;
                }
            }
            if w.changed().await.is_err() {
                return;
            }
        }
    }

    /// Whether queued recoat `run` is still the runner's job: a stop takes
    /// it (and closes it `aborted`) while it waits for the machine.
    fn recoat_still_active(&self, run: u64) -> bool {
        matches!(self.lock().active, Some(Job::Recoat { run: r, .. }) if r == run)
    }

    /// Carries out a queued run and waits for its end.
    async fn run_one(&self, run: u64, params: RecoatParams) -> Option<RunRecord> {
        let mut started = self.device.run_queued(run, params).await;
        // Another run got to the machine first (a direct recoat the API
        // started just before this job came up): wait for it, then start.
        while let Err(crate::machine::StartError::Busy(other)) = started {
            self.wait_final(other).await;
            self.machine_free().await;
            if !self.recoat_still_active(run) {
                return None;
            }
            started = self.device.run_queued(run, params).await;
        }
        match started {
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
}

/// Waits until run `run` is final and returns it.
pub(crate) async fn wait_final(runs: &RunStore, run: u64) -> RunRecord {
    runs.wait_final(run)
        .await
        .unwrap_or_else(|| panic!("run {run} vanished from the store"))
}
