//! One pass of the blade as the force pipeline sees it: raw blocks in,
//! conditioned and collision-checked samples out, each given its carriage
//! position from the axis reads around it, delivered to the fan-out.
//!
//! The device task, the acquisition benchmark and the collision-latency
//! test all drive this one type; only where the blocks and axis reads come
//! from differs.

use std::collections::VecDeque;

use hal::bridge::BridgeBlock;

use super::{Collision, CollisionMonitor, Conditioned, Conditioner, Fanout, RecordingReport};
use crate::config::CollisionConfig;
use crate::trace::{ForceSummary, SummaryAcc, TraceRow};

/// The axis reads of a pass that samples still waiting for their position
/// may need: positions are interpolated between the two reads around each
/// sample's time, however late the samples arrive.
#[derive(Debug, Default, Clone)]
pub struct AxisHistory {
    /// `(device time s, x mm)`, times strictly increasing.
    reads: VecDeque<(f64, f64)>,
}

impl AxisHistory {
    /// Adds the read of position `x_mm` at device time `t_s`; a read no
    /// newer than the last one is ignored.
    pub fn push(&mut self, t_s: f64, x_mm: f64) {
        if self.reads.back().is_none_or(|&(t_last, _)| t_s > t_last) {
            self.reads.push_back((t_s, x_mm));
        }
    }

    /// Drops reads no sample at or after `t_s` needs.
    pub fn forget_before(&mut self, t_s: f64) {
        while self.reads.len() > 2 && self.reads[1].0 <= t_s {
            self.reads.pop_front();
        }
    }

    /// Linear interpolation at device time `t_s`; the first (last) read
    /// before (after) the history, 0 with no read at all.
    pub fn x_at(&self, t_s: f64) -> f64 {
        let Some(&(t_first, x_first)) = self.reads.front() else {
            return 0.0;
        };
        if t_s <= t_first {
            return x_first;
        }
        let k = self.reads.partition_point(|&(t, _)| t < t_s);
        match (self.reads.get(k.wrapping_sub(1)), self.reads.get(k)) {
            (Some(&(t0, x0)), Some(&(t1, x1))) if t1 > t0 => {
                x0 + (t_s - t0) / (t1 - t0) * (x1 - x0)
            }
            (_, Some(&(_, x))) | (Some(&(_, x)), None) => x,
            (None, None) => x_first,
        }
    }
}

/// What a finished pass delivered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PassReport {
    /// What the recorder wrote and missed.
    pub recording: RecordingReport,
    /// Samples dropped for slow live subscribers during the pass.
    pub live_lost_samples: u64,
    /// Force statistics of every positioned sample.
    pub summary: ForceSummary,
    /// Blocks pushed.
    pub blocks: u64,
    /// Samples the bridge input reported lost in those blocks.
    pub bridge_lost_samples: u64,
}

/// The pipeline of one pass: conditioner → collision monitor → carriage
/// position → fan-out (recorder and live subscribers).
pub struct Pass {
    conditioner: Conditioner,
    monitor: CollisionMonitor,
    fanout: Fanout,
    history: AxisHistory,
    fresh: Vec<Conditioned>,
    /// Samples wait here until an axis read at or after their time exists,
    /// so x is interpolated between reads, never extrapolated.
    pending: VecDeque<Conditioned>,
    acc: SummaryAcc,
    /// Device time of the pass's start: earlier samples are dropped and the
    /// trace's time is counted from here.
    t_rec0: f64,
    blocks: u64,
    bridge_lost_samples: u64,
}

impl Pass {
    /// A pass starting at device time `t_rec0`, where the carriage was at
    /// `x0_mm`, delivering to `fanout`.
    pub fn new(
        conditioner: Conditioner,
        collision: &CollisionConfig,
        fanout: Fanout,
        t_rec0: f64,
        x0_mm: f64,
    ) -> Self {
        let mut history = AxisHistory::default();
        history.push(t_rec0, x0_mm);
        Self {
            conditioner,
            monitor: CollisionMonitor::new(collision),
            fanout,
            history,
            fresh: Vec::new(),
            pending: VecDeque::new(),
            acc: SummaryAcc::default(),
            t_rec0,
            blocks: 0,
            bridge_lost_samples: 0,
        }
    }

    /// Takes one raw block: records it raw, conditions it and checks every
    /// new sample against the limits as soon as it exists, before it waits
    /// for its position. Returns the first sample over a limit.
    pub fn push(&mut self, block: &BridgeBlock) -> Option<Collision> {
        self.blocks += 1;
        self.bridge_lost_samples += block.lost_samples;
        self.fanout.recorder.raw(block);
        self.fresh.clear();
        self.conditioner.push(block, &mut self.fresh);
        let t_rec0 = self.t_rec0;
        self.fresh.retain(|s| s.t_s >= t_rec0);
        let monitor = &mut self.monitor;
        let hit = self
            .fresh
            .iter()
            .find_map(|s| monitor.check(s.t_s, s.fx_n, s.fz_n));
        self.pending.extend(self.fresh.drain(..));
        hit
    }

    /// Takes an axis read (`x_mm` at device time `t_s`) and delivers every
    /// waiting sample up to that time; with `last`, every waiting sample.
    pub fn axis(&mut self, t_s: f64, x_mm: f64, last: bool) {
        self.history.push(t_s, x_mm);
        let rows = self.position_rows((!last).then_some(t_s));
        self.fanout.send(rows);
    }

    /// Ends the pass early (a collision, a fault): every waiting sample is
    /// placed with the reads so far, plus `read` if there is one, and
    /// delivered now.
    pub fn cut(&mut self, read: Option<(f64, f64)>) {
        if let Some((t_s, x_mm)) = read {
            self.history.push(t_s, x_mm);
        }
        let rows = self.position_rows(None);
        self.fanout.send(rows);
        self.fanout.flush();
    }

    /// Whether the recorder has stopped (its file failed); the pass must
    /// end.
    pub fn recorder_failed(&self) -> bool {
        self.fanout.recorder.failed()
    }

    /// Force statistics of the samples positioned so far.
    pub fn summary(&self) -> ForceSummary {
        self.acc.summary()
    }

    /// Delivers every queued row and waits until the recorder has written
    /// and synced them. Samples still waiting for a position are not placed
    /// (call [`Pass::axis`] with `last` or [`Pass::cut`] first).
    ///
    /// # Errors
    /// The recorder's I/O error.
    pub async fn finish(mut self) -> std::io::Result<PassReport> {
        self.fanout.flush();
        let live_lost_samples = self.fanout.live_lost();
        let summary = self.acc.summary();
        let recording = self.fanout.recorder.finish().await?;
        Ok(PassReport {
            recording,
            live_lost_samples,
            summary,
            blocks: self.blocks,
            bridge_lost_samples: self.bridge_lost_samples,
        })
    }

    /// Takes the waiting samples up to device time `up_to` (all if `None`),
    /// gives each its carriage position and adds it to the summary.
    fn position_rows(&mut self, up_to: Option<f64>) -> Vec<TraceRow> {
        let mut rows = Vec::with_capacity(self.pending.len());
        while let Some(s) = self.pending.front() {
            if up_to.is_some_and(|t| s.t_s > t) {
                break;
            }
            let s = self.pending.pop_front().expect("non-empty");
            self.acc.add(s.fx_n, s.fz_n);
            rows.push(TraceRow {
                t_s: s.t_s - self.t_rec0,
                x_mm: self.history.x_at(s.t_s),
                fx_n: s.fx_n,
                fz_n: s.fz_n,
                uv: s.uv,
                position: s.position,
            });
        }
        // Later samples are no older than the next waiting one, or than the
        // last one placed.
        let oldest_needed = self
            .pending
            .front()
            .map(|s| s.t_s)
            .or_else(|| rows.last().map(|r| r.t_s + self.t_rec0));
        if let Some(t) = oldest_needed {
            self.history.forget_before(t);
        }
        rows
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn position_is_interpolated_between_the_reads_around_each_sample() {
        let mut h = AxisHistory::default();
        for (t, x) in [(1.0, 10.0), (1.1, 20.0), (1.2, 40.0), (1.3, 40.0)] {
            h.push(t, x);
        }
        // A read no newer than the last is ignored.
        h.push(1.3, 99.0);
        assert_eq!(h.x_at(1.05), 15.0);
        // A sample that arrives after later reads still gets the reads
        // around its own time, not the latest.
        assert!((h.x_at(1.15) - 30.0).abs() < 1e-9);
        assert_eq!(h.x_at(0.9), 10.0);
        assert_eq!(h.x_at(1.4), 40.0);
        h.forget_before(1.15);
        assert!((h.x_at(1.15) - 30.0).abs() < 1e-9);
        assert_eq!(h.reads.len(), 3);
    }
}
