//! The force acquisition pipeline of a pass.
//!
//! ```text
//! BridgeInput blocks ─► Conditioner ─► collision monitor (inline, every sample)
//!   (50 kS/s)          decimate        │
//!                      tare            ▼ position from the axis reports
//!                      calibrate     Fanout ─► recorder thread (trace.csv, raw.bin)
//!                                          └─► live subscribers
//! ```
//!
//! Block averaging runs first: the tare (an offset) and the force matrix are
//! linear, so averaging before or after them gives the same forces, and the
//! load position — the one non-linear step — is then solved once per
//! recorded sample from averaged, less noisy signals.
//!
//! Every consumer behind the [`Fanout`] has a bounded queue. Delivery never
//! waits: a batch that does not fit is dropped for that consumer, counted,
//! and the consumer's next batch says how many samples it missed
//! ([`Batch::lost_before`]). Memory is therefore bounded by the queue sizes,
//! whatever the length of the run.
//!
//! [`Pass`] is the pipeline of one pass as one type: the machine task, the
//! acquisition benchmark and the collision-latency test all drive it.

use std::sync::{Arc, Mutex, mpsc as std_mpsc};

use hal::bridge::{BRIDGES, BridgeBlock, BridgeSample, Decimator, Tare};
use tokio::sync::mpsc;

use crate::force::ForceModel;
use crate::trace::TraceRow;

mod collision;
mod pass;
mod recorder;

pub use collision::{Collision, CollisionCause, CollisionMonitor};
pub use pass::{AxisHistory, Pass, PassReport};
pub use recorder::{
    RAW_MAGIC, Recorder, RecorderMsg, RecordingReport, RecordingSpec, Sidecar, read_raw,
    write_json_atomic,
};

/// Rows are handed to the consumers in batches spanning at least this much
/// device time (or at the end of the pass), s.
pub const BATCH_S: f64 = 0.02;

/// A conditioned sample: tared signals, forces and load position, before its
/// carriage position is known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditioned {
    /// Device time, s.
    pub t_s: f64,
    /// Tared bridge signals, µV.
    pub uv: [f64; BRIDGES],
    /// Shear force, N.
    pub fx_n: f64,
    /// Normal force, N, positive pushing the blade up.
    pub fz_n: f64,
    /// Load position along the blade, −1 … +1, if it can be placed.
    pub position: Option<f64>,
}

/// Decimation, tare and calibration of raw bridge blocks.
pub struct Conditioner {
    decimator: Decimator,
    tare: Tare,
    model: Arc<ForceModel>,
    scratch: Vec<BridgeSample>,
}

impl Conditioner {
    /// A conditioner averaging `decimation` samples per output.
    pub fn new(decimation: usize, tare: Tare, model: Arc<ForceModel>) -> Self {
        Self {
            decimator: Decimator::new(decimation),
            tare,
            model,
            scratch: Vec::new(),
        }
    }

    /// Feeds one block; appends every completed sample to `out`.
    pub fn push(&mut self, block: &BridgeBlock, out: &mut Vec<Conditioned>) {
        self.scratch.clear();
        self.decimator.push(block, &mut self.scratch);
        out.extend(self.scratch.iter().map(|s| {
            let uv = self.tare.apply(s.uv);
            let (fx_n, fz_n, position) = self.model.load(&uv);
            Conditioned {
                t_s: s.t_s,
                uv,
                fx_n,
                fz_n,
                position,
            }
        }));
    }
}

/// Trace rows delivered to one consumer.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Samples this consumer missed since its previous batch.
    pub lost_before: u64,
    /// The rows, in time order.
    pub rows: Arc<[TraceRow]>,
}

/// Why a batch was not delivered.
enum Refused {
    Full,
    Closed,
}

/// The sending side of one consumer's queue.
trait Sink: Send {
    fn offer(&self, batch: Batch) -> Result<(), Refused>;
}

impl Sink for mpsc::Sender<Batch> {
    fn offer(&self, batch: Batch) -> Result<(), Refused> {
        self.try_send(batch).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => Refused::Full,
            mpsc::error::TrySendError::Closed(_) => Refused::Closed,
        })
    }
}

impl Sink for std_mpsc::SyncSender<RecorderMsg> {
    fn offer(&self, batch: Batch) -> Result<(), Refused> {
        self.try_send(RecorderMsg::Rows(batch))
            .map_err(|e| match e {
                std_mpsc::TrySendError::Full(_) => Refused::Full,
                std_mpsc::TrySendError::Disconnected(_) => Refused::Closed,
            })
    }
}

/// One consumer with its loss count.
struct Outlet<T: Sink> {
    sink: T,
    pending_lost: u64,
    lost: u64,
    closed: bool,
}

impl<T: Sink> Outlet<T> {
    fn new(sink: T) -> Self {
        Self {
            sink,
            pending_lost: 0,
            lost: 0,
            closed: false,
        }
    }

    fn offer(&mut self, rows: &Arc<[TraceRow]>) {
        if self.closed {
            return;
        }
        let batch = Batch {
            lost_before: self.pending_lost,
            rows: Arc::clone(rows),
        };
        match self.sink.offer(batch) {
            Ok(()) => self.pending_lost = 0,
            Err(Refused::Full) => {
                self.pending_lost += rows.len() as u64;
                self.lost += rows.len() as u64;
            }
            Err(Refused::Closed) => self.closed = true,
        }
    }
}

/// Live subscribers to the samples of the current pass.
///
/// Shared between the device task (which delivers) and the API (which
/// subscribes); subscribing never involves the device task.
pub struct LiveHub {
    capacity: usize,
    outlets: Mutex<Vec<Outlet<mpsc::Sender<Batch>>>>,
    lost: Mutex<u64>,
}

impl LiveHub {
    /// A hub whose subscribers each queue up to `capacity` batches.
    pub fn new(capacity: usize) -> Self {
        Self {
            capacity: capacity.max(1),
            outlets: Mutex::new(Vec::new()),
            lost: Mutex::new(0),
        }
    }

    /// A new subscriber; it receives every batch from now on that fits in
    /// its queue.
    pub fn subscribe(&self) -> mpsc::Receiver<Batch> {
        let (tx, rx) = mpsc::channel(self.capacity);
        self.outlets
            .lock()
            .expect("live hub lock")
            .push(Outlet::new(tx));
        rx
    }

    /// Current number of subscribers.
    pub fn subscribers(&self) -> usize {
        let mut outlets = self.outlets.lock().expect("live hub lock");
        outlets.retain(|o| !o.closed && !o.sink.is_closed());
        outlets.len()
    }

    fn deliver(&self, rows: &Arc<[TraceRow]>) {
        let mut outlets = self.outlets.lock().expect("live hub lock");
        for o in outlets.iter_mut() {
            let before = o.lost;
            o.offer(rows);
            *self.lost.lock().expect("live hub lock") += o.lost - before;
        }
        outlets.retain(|o| !o.closed);
    }

    /// Samples dropped for slow subscribers since the hub was made.
    pub fn lost(&self) -> u64 {
        *self.lost.lock().expect("live hub lock")
    }
}

/// Hands each positioned batch to the recorder and the live subscribers.
pub struct Fanout {
    /// The trace recorder.
    pub recorder: Recorder,
    live: Arc<LiveHub>,
    live_lost_at_start: u64,
    buf: Vec<TraceRow>,
}

impl Fanout {
    /// Delivers to `recorder` and to the subscribers of `live`.
    pub fn new(recorder: Recorder, live: Arc<LiveHub>) -> Self {
        let live_lost_at_start = live.lost();
        Self {
            recorder,
            live,
            live_lost_at_start,
            buf: Vec::new(),
        }
    }

    /// Queues rows; once they span [`BATCH_S`], delivers them to every
    /// consumer as one batch, without waiting.
    pub fn send(&mut self, rows: Vec<TraceRow>) {
        self.buf.extend(rows);
        let span = match (self.buf.first(), self.buf.last()) {
            (Some(a), Some(b)) => b.t_s - a.t_s,
            _ => return,
        };
        if span >= BATCH_S {
            self.flush();
        }
    }

    /// Delivers whatever rows are queued.
    pub fn flush(&mut self) {
        if self.buf.is_empty() {
            return;
        }
        let rows: Arc<[TraceRow]> = std::mem::take(&mut self.buf).into();
        self.recorder.rows(&rows);
        self.live.deliver(&rows);
    }

    /// Samples dropped for slow live subscribers during this pass.
    pub fn live_lost(&self) -> u64 {
        self.live.lost() - self.live_lost_at_start
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t: f64) -> TraceRow {
        TraceRow {
            t_s: t,
            x_mm: t,
            fx_n: 0.0,
            fz_n: 0.0,
            uv: [0.0; BRIDGES],
            position: None,
        }
    }

    #[tokio::test]
    async fn a_slow_subscriber_is_told_what_it_missed_and_the_rest_are_unaffected() {
        let hub = Arc::new(LiveHub::new(2));
        let mut slow = hub.subscribe();
        let mut fast = hub.subscribe();
        let mut got_fast = 0;
        for i in 0..10 {
            let rows: Arc<[TraceRow]> = vec![row(f64::from(i)); 5].into();
            hub.deliver(&rows);
            while let Ok(b) = fast.try_recv() {
                assert_eq!(b.lost_before, 0);
                got_fast += b.rows.len();
            }
        }
        assert_eq!(got_fast, 50);
        // The slow one holds two batches; 8 × 5 samples were dropped for it.
        assert_eq!(hub.lost(), 40);
        let first = slow.recv().await.unwrap();
        assert_eq!((first.lost_before, first.rows[0].t_s), (0, 0.0));
        let _ = slow.recv().await.unwrap();
        // Its next delivery carries the count of what it missed.
        hub.deliver(&vec![row(99.0)].into());
        let next = slow.recv().await.unwrap();
        assert_eq!(next.lost_before, 40);
        assert_eq!(next.rows[0].t_s, 99.0);
    }

    #[tokio::test]
    async fn closed_subscribers_are_forgotten() {
        let hub = LiveHub::new(4);
        let rx = hub.subscribe();
        assert_eq!(hub.subscribers(), 1);
        drop(rx);
        hub.deliver(&vec![row(0.0)].into());
        assert_eq!(hub.subscribers(), 0);
        assert_eq!(hub.lost(), 0);
    }
}
