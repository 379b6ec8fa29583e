//! The two analog outputs that drive the blade's piezo stacks.
//!
//! Each output is 0–10 V from the DAQ into a high-voltage amplifier (15 V/V on
//! the HAMR machine, so 0–150 V at the stacks). Raising the voltage extends
//! the stacks and moves the blade *down*; 0 V on both channels is the safe
//! state (blade fully up).

use std::future::Future;
use std::time::Duration;

use crate::Clock;

/// What kind of failure a piezo output reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum ErrorKind {
    /// A voltage outside the output range; nothing was written.
    OutOfRange,
    /// The change is faster than the configured slew rate; nothing was written.
    SlewRate,
    /// The device is gone.
    Disconnected,
    /// Anything else.
    Other,
}

/// A piezo output error.
pub trait Error: std::error::Error + Send + Sync + 'static {
    /// The category of this error, for generic handling.
    fn kind(&self) -> ErrorKind;
}

/// Names a driver's error type.
pub trait ErrorType {
    /// The driver's own error.
    type Error: Error;
}

/// A pair of DAQ output voltages (before the amplifier).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PiezoVolts {
    /// Left piezo, V at the DAQ output.
    pub left_v: f64,
    /// Right piezo, V at the DAQ output.
    pub right_v: f64,
}

impl PiezoVolts {
    /// The safe state: 0 V on both channels, blade up.
    pub const SAFE: PiezoVolts = PiezoVolts {
        left_v: 0.0,
        right_v: 0.0,
    };

    /// The same voltage on both channels.
    pub fn both(v: f64) -> Self {
        Self {
            left_v: v,
            right_v: v,
        }
    }

    /// The larger of the two channel changes from `self` to `other`, V.
    pub fn max_step_to(&self, other: &PiezoVolts) -> f64 {
        (other.left_v - self.left_v)
            .abs()
            .max((other.right_v - self.right_v).abs())
    }
}

/// Range and slew limits of the outputs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PiezoLimits {
    /// Lowest allowed output, V (0 on the machine).
    pub min_v: f64,
    /// Highest allowed output, V (10 on the machine).
    pub max_v: f64,
    /// Largest allowed rate of change of either output, V/s at the DAQ.
    pub slew_v_per_s: f64,
    /// Amplifier gain, V at the stack per V at the DAQ.
    pub amplifier_gain: f64,
}

/// Why a write was refused by [`PiezoLimits::check`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WriteRejection {
    /// A channel outside the output range.
    #[error("{channel} piezo voltage {volts} V is outside {min_v}..={max_v} V")]
    Range {
        /// `left` or `right`.
        channel: &'static str,
        /// Requested voltage.
        volts: f64,
        /// Lower limit.
        min_v: f64,
        /// Upper limit.
        max_v: f64,
    },
    /// A change faster than the slew limit.
    #[error(
        "changing the {channel} piezo by {step_v:.4} V in {dt_s:.4} s is {rate:.1} V/s, above the slew limit of {limit:.1} V/s"
    )]
    Slew {
        /// `left` or `right`.
        channel: &'static str,
        /// Size of the requested step, V.
        step_v: f64,
        /// Time since the previous write, s.
        dt_s: f64,
        /// Resulting rate, V/s.
        rate: f64,
        /// The limit, V/s.
        limit: f64,
    },
}

impl PiezoLimits {
    /// Checks a write of `next`, given the previous write `prev` made at
    /// device time `prev_at`, at device time `now`.
    pub fn check(
        &self,
        prev: PiezoVolts,
        prev_at: Option<Duration>,
        next: PiezoVolts,
        now: Duration,
    ) -> Result<(), WriteRejection> {
        for (channel, volts) in [("left", next.left_v), ("right", next.right_v)] {
            if !(volts.is_finite() && volts >= self.min_v && volts <= self.max_v) {
                return Err(WriteRejection::Range {
                    channel,
                    volts,
                    min_v: self.min_v,
                    max_v: self.max_v,
                });
            }
        }
        let Some(prev_at) = prev_at else {
            return Ok(());
        };
        let dt_s = now.saturating_sub(prev_at).as_secs_f64();
        for (channel, step_v) in [
            ("left", (next.left_v - prev.left_v).abs()),
            ("right", (next.right_v - prev.right_v).abs()),
        ] {
            // A tiny absolute allowance absorbs float rounding of ramp steps.
            if step_v > self.slew_v_per_s * dt_s + 1e-9 {
                return Err(WriteRejection::Slew {
                    channel,
                    step_v,
                    dt_s,
                    rate: if dt_s > 0.0 {
                        step_v / dt_s
                    } else {
                        f64::INFINITY
                    },
                    limit: self.slew_v_per_s,
                });
            }
        }
        Ok(())
    }
}

/// The two blade piezo outputs.
///
/// # Note for implementers
/// - `write` checks [`PiezoLimits::check`] against the previous write and
///   writes both channels or neither.
/// - `write_safe` and `emergency_safe` put 0 V on both channels at once,
///   exempt from the slew limit: the safe state must always be reachable
///   (the amplifier's own bandwidth bounds the real rate).
/// - `emergency_safe` is called from `Drop` and panic paths: it must not
///   block or await.
/// - The voltage reported by `last_written` is what was commanded; the
///   stack's actual extension lags and shows hysteresis.
pub trait PiezoOutput: ErrorType + Send {
    /// Range and slew limits of this output.
    fn limits(&self) -> PiezoLimits;

    /// Writes both channels.
    ///
    /// # Errors
    /// [`ErrorKind::OutOfRange`] or [`ErrorKind::SlewRate`] with the reason;
    /// nothing is written then.
    fn write(&mut self, volts: PiezoVolts) -> impl Future<Output = Result<(), Self::Error>> + Send;

    /// The voltages last written.
    fn last_written(&self) -> PiezoVolts;

    /// Writes 0 V to both channels (blade up), ignoring the slew limit.
    fn write_safe(&mut self) -> impl Future<Output = Result<(), Self::Error>> + Send;

    /// Best-effort immediate 0 V for `Drop` and panic paths; never blocks.
    fn emergency_safe(&mut self);

    /// Ramps both channels from the last written voltages to `target` within
    /// the slew limit, writing a step every `step` of device time.
    ///
    /// # Errors
    /// The driver's errors; `target` out of range is refused before the ramp
    /// starts, so nothing moves.
    fn ramp_to(
        &mut self,
        target: PiezoVolts,
        clock: &Clock,
        step: Duration,
    ) -> impl Future<Output = Result<(), Self::Error>> + Send
    where
        Self: Sized,
    {
        let clock = *clock;
        async move {
            let limits = self.limits();
            // Validate the end point first (range only): a ramp towards an
            // invalid target must not start; the driver's own refusal
            // carries the reason.
            if limits.check(target, None, target, Duration::ZERO).is_err() {
                return self.write(target).await;
            }
            // Stay a little under the limit so clock granularity never trips it.
            let max_step_v = 0.9 * limits.slew_v_per_s * step.as_secs_f64();
            loop {
                let from = self.last_written();
                let remaining = from.max_step_to(&target);
                if remaining <= 1e-12 {
                    return Ok(());
                }
                let frac = (max_step_v / remaining).min(1.0);
                let next = PiezoVolts {
                    left_v: from.left_v + (target.left_v - from.left_v) * frac,
                    right_v: from.right_v + (target.right_v - from.right_v) * frac,
                };
                clock.sleep(step).await;
                self.write(next).await?;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: PiezoLimits = PiezoLimits {
        min_v: 0.0,
        max_v: 10.0,
        slew_v_per_s: 50.0,
        amplifier_gain: 15.0,
    };

    #[test]
    fn range_is_checked_on_both_channels() {
        let ok = LIMITS.check(
            PiezoVolts::SAFE,
            None,
            PiezoVolts::both(10.0),
            Duration::ZERO,
        );
        assert!(ok.is_ok());
        let e = LIMITS
            .check(
                PiezoVolts::SAFE,
                None,
                PiezoVolts {
                    left_v: 1.0,
                    right_v: 10.5,
                },
                Duration::ZERO,
            )
            .unwrap_err();
        assert!(matches!(
            e,
            WriteRejection::Range {
                channel: "right",
                ..
            }
        ));
        assert!(
            LIMITS
                .check(
                    PiezoVolts::SAFE,
                    None,
                    PiezoVolts::both(-0.1),
                    Duration::ZERO
                )
                .is_err()
        );
        assert!(
            LIMITS
                .check(
                    PiezoVolts::SAFE,
                    None,
                    PiezoVolts::both(f64::NAN),
                    Duration::ZERO
                )
                .is_err()
        );
    }

    #[test]
    fn slew_limit_compares_step_with_elapsed_time() {
        let t0 = Duration::from_secs(1);
        // 50 V/s for 0.1 s allows 5 V.
        let at = t0 + Duration::from_millis(100);
        assert!(
            LIMITS
                .check(PiezoVolts::SAFE, Some(t0), PiezoVolts::both(5.0), at)
                .is_ok()
        );
        let e = LIMITS
            .check(PiezoVolts::SAFE, Some(t0), PiezoVolts::both(5.1), at)
            .unwrap_err();
        assert!(e.to_string().contains("slew limit"), "{e}");
    }
}
