//! The four strain-gauge bridges on the blade flexures.
//!
//! Two half bridges read bending from the normal force, two full bridges read
//! the shear force, one of each per flexure. Readings are bridge output
//! voltages in µV, delivered in timestamped blocks of equally spaced samples.
//! Decimation by block averaging ([`Decimator`]) and zeroing ([`Tare`]) are
//! part of the contract and are the same code for every backend.

use std::future::Future;

/// What kind of failure a bridge input reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// `read_block` before `start`.
    NotStarted,
    /// The device is gone.
    Disconnected,
    /// No data arrived in time.
    Timeout,
    /// A configuration the device cannot do.
    InvalidConfig,
    /// Anything else.
    Other,
}

/// A bridge input error.
pub trait Error: std::error::Error + Send + Sync + 'static {
    /// The category of this error, for generic handling.
    fn kind(&self) -> ErrorKind;
}

/// Names a driver's error type.
pub trait ErrorType {
    /// The driver's own error.
    type Error: Error;
}

/// Number of bridges.
pub const BRIDGES: usize = 4;

/// One bridge; the discriminant is its index in a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Bridge {
    /// Half bridge on the left flexure (normal force).
    NormalLeft = 0,
    /// Half bridge on the right flexure (normal force).
    NormalRight = 1,
    /// Full bridge on the left flexure (shear force).
    ShearLeft = 2,
    /// Full bridge on the right flexure (shear force).
    ShearRight = 3,
}

impl Bridge {
    /// All bridges in sample order.
    pub const ALL: [Bridge; BRIDGES] = [
        Bridge::NormalLeft,
        Bridge::NormalRight,
        Bridge::ShearLeft,
        Bridge::ShearRight,
    ];

    /// The name used in trace files, e.g. `normal_left`.
    pub fn name(self) -> &'static str {
        match self {
            Bridge::NormalLeft => "normal_left",
            Bridge::NormalRight => "normal_right",
            Bridge::ShearLeft => "shear_left",
            Bridge::ShearRight => "shear_right",
        }
    }
}

/// The NI-9237's sample rates: 50 kS/s divided by an integer 1..=31.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleRate {
    divisor: u8,
}

impl SampleRate {
    /// The module's base rate, S/s.
    pub const BASE_HZ: f64 = 50_000.0;

    /// `50 kS/s / divisor`, or `None` unless `1 <= divisor <= 31`.
    pub fn from_divisor(divisor: u8) -> Option<Self> {
        (1..=31).contains(&divisor).then_some(Self { divisor })
    }

    /// The divisor N.
    pub fn divisor(self) -> u8 {
        self.divisor
    }

    /// Samples per second.
    pub fn hz(self) -> f64 {
        Self::BASE_HZ / f64::from(self.divisor)
    }
}

/// A block of consecutive samples from all four bridges.
#[derive(Debug, Clone, PartialEq)]
pub struct BridgeBlock {
    /// Block number since `start`, counting blocks lost to overruns.
    pub seq: u64,
    /// Device time of the first sample, s.
    pub t0_s: f64,
    /// Sample spacing, s.
    pub dt_s: f64,
    /// Samples lost between the previous block and this one (overrun).
    pub lost_samples: u64,
    /// Samples, µV, indexed by [`Bridge`] discriminant.
    pub samples_uv: Vec<[f64; BRIDGES]>,
}

impl BridgeBlock {
    /// Device time just after the last sample, s.
    pub fn t_end_s(&self) -> f64 {
        self.t0_s + self.dt_s * self.samples_uv.len() as f64
    }
}

/// One averaged sample: the mean time and the mean of each bridge, µV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BridgeSample {
    /// Device time at the centre of the averaged samples, s.
    pub t_s: f64,
    /// Mean readings, µV.
    pub uv: [f64; BRIDGES],
}

/// Block averaging by a fixed factor, carried across block boundaries.
///
/// Each output is the mean of `factor` consecutive input samples, so no
/// sample is used twice or dropped while blocks are contiguous. A block that
/// reports lost samples discards the partial group that straddles the gap.
#[derive(Debug, Clone)]
pub struct Decimator {
    factor: usize,
    sum: [f64; BRIDGES],
    count: usize,
    t_first: f64,
}

impl Decimator {
    /// Averages groups of `factor` samples (`factor >= 1`).
    ///
    /// # Panics
    /// If `factor` is 0.
    pub fn new(factor: usize) -> Self {
        assert!(factor >= 1, "decimation factor must be at least 1");
        Self {
            factor,
            sum: [0.0; BRIDGES],
            count: 0,
            t_first: 0.0,
        }
    }

    /// The averaging factor.
    pub fn factor(&self) -> usize {
        self.factor
    }

    /// Feeds a block and appends every completed average to `out`.
    pub fn push(&mut self, block: &BridgeBlock, out: &mut Vec<BridgeSample>) {
        if block.lost_samples > 0 {
            self.count = 0;
            self.sum = [0.0; BRIDGES];
        }
        for (i, s) in block.samples_uv.iter().enumerate() {
            if self.count == 0 {
                self.t_first = block.t0_s + block.dt_s * i as f64;
            }
            for (acc, v) in self.sum.iter_mut().zip(s) {
                *acc += v;
            }
            self.count += 1;
            if self.count == self.factor {
                let n = self.factor as f64;
                out.push(BridgeSample {
                    t_s: self.t_first + 0.5 * block.dt_s * (n - 1.0),
                    uv: self.sum.map(|v| v / n),
                });
                self.count = 0;
                self.sum = [0.0; BRIDGES];
            }
        }
    }
}

/// Zero offsets of the four bridges, measured with the blade unloaded.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Tare {
    /// Offset of each bridge, µV, subtracted from every reading.
    pub offsets_uv: [f64; BRIDGES],
}

impl Tare {
    /// The mean of every sample in `blocks`; `None` if there are none.
    pub fn measure<'a>(blocks: impl IntoIterator<Item = &'a BridgeBlock>) -> Option<Self> {
        let mut sum = [0.0; BRIDGES];
        let mut n = 0usize;
        for s in blocks.into_iter().flat_map(|b| b.samples_uv.iter()) {
            for (acc, v) in sum.iter_mut().zip(s) {
                *acc += v;
            }
            n += 1;
        }
        (n > 0).then(|| Self {
            offsets_uv: sum.map(|v| v / n as f64),
        })
    }

    /// Subtracts the offsets from one reading.
    pub fn apply(&self, uv: [f64; BRIDGES]) -> [f64; BRIDGES] {
        let mut out = uv;
        for (o, off) in out.iter_mut().zip(self.offsets_uv) {
            *o -= off;
        }
        out
    }
}

/// The four strain-gauge bridges.
///
/// # Note for implementers
/// - Blocks are contiguous: block `k + 1` starts where block `k` ended unless
///   it reports `lost_samples`; data is never dropped silently.
/// - Timestamps are device time ([`crate::Clock`]) so they line up with the
///   stepper's status.
/// - `read_block` returns a block only after its last sample was taken.
pub trait BridgeInput: ErrorType + Send {
    /// The configured sample rate.
    fn sample_rate(&self) -> SampleRate;

    /// Starts continuous acquisition; block numbering restarts at 0.
    fn start(&mut self) -> impl Future<Output = Result<(), Self::Error>> + Send;

    /// Waits for and returns the next block.
    ///
    /// # Errors
    /// [`ErrorKind::NotStarted`] before `start`; device errors.
    fn read_block(&mut self) -> impl Future<Output = Result<BridgeBlock, Self::Error>> + Send;

    /// Stops acquisition. Stopping a stopped input is not an error.
    fn stop(&mut self) -> impl Future<Output = Result<(), Self::Error>> + Send;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(seq: u64, t0_s: f64, values: &[f64]) -> BridgeBlock {
        BridgeBlock {
            seq,
            t0_s,
            dt_s: 0.001,
            lost_samples: 0,
            samples_uv: values.iter().map(|&v| [v, 2.0 * v, -v, 0.0]).collect(),
        }
    }

    #[test]
    fn sample_rates_are_base_over_divisor() {
        assert_eq!(SampleRate::from_divisor(1).unwrap().hz(), 50_000.0);
        assert_eq!(SampleRate::from_divisor(25).unwrap().hz(), 2_000.0);
        assert!(SampleRate::from_divisor(0).is_none());
        assert!(SampleRate::from_divisor(32).is_none());
    }

    #[test]
    fn decimation_averages_across_block_boundaries() {
        let mut d = Decimator::new(4);
        let mut out = Vec::new();
        d.push(&block(0, 0.0, &[1.0, 2.0, 3.0]), &mut out);
        assert!(out.is_empty());
        d.push(&block(1, 0.003, &[4.0, 5.0, 6.0, 7.0, 8.0]), &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].uv, [2.5, 5.0, -2.5, 0.0]);
        assert_eq!(out[1].uv[0], 6.5);
        // Centre of samples 0..4 at 1 ms spacing is 1.5 ms.
        assert!((out[0].t_s - 0.0015).abs() < 1e-12);
        assert!((out[1].t_s - 0.0055).abs() < 1e-12);
    }

    #[test]
    fn decimation_drops_the_group_that_straddles_lost_data() {
        let mut d = Decimator::new(2);
        let mut out = Vec::new();
        d.push(&block(0, 0.0, &[1.0]), &mut out);
        let mut b = block(2, 0.010, &[10.0, 20.0]);
        b.lost_samples = 9;
        d.push(&b, &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].uv[0], 15.0);
    }

    #[test]
    fn tare_removes_the_mean_offset() {
        let t = Tare::measure([&block(0, 0.0, &[3.0, 5.0]), &block(1, 0.002, &[4.0])]).unwrap();
        assert_eq!(t.offsets_uv, [4.0, 8.0, -4.0, 0.0]);
        assert_eq!(t.apply([4.0, 8.0, -4.0, 1.0]), [0.0, 0.0, 0.0, 1.0]);
        assert!(Tare::measure(std::iter::empty()).is_none());
    }
}
