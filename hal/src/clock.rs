//! Device time: the clock every driver and the daemon read.
//!
//! On the real machine device time is wall time. The simulated machine runs
//! its clock `time_scale` times faster than wall time, so a 31 s recoat can
//! take a second in a test while every timestamp, velocity and slew rate stays
//! in physical units.

use std::time::Duration;

/// A monotonic clock that may run faster than wall time.
///
/// Built on `tokio::time::Instant`, so tests that pause tokio's clock control
/// device time as well.
#[derive(Clone, Copy, Debug)]
pub struct Clock {
    origin: tokio::time::Instant,
    scale: f64,
}

impl Clock {
    /// Wall time, starting now.
    pub fn real() -> Self {
        Self::scaled(1.0)
    }

    /// A clock running `time_scale` times faster than wall time, starting now.
    ///
    /// # Panics
    /// If `time_scale` is not a finite positive number; configuration
    /// validation rejects such values before a clock is built.
    pub fn scaled(time_scale: f64) -> Self {
        assert!(
            time_scale.is_finite() && time_scale > 0.0,
            "time_scale must be finite and positive, got {time_scale}"
        );
        Self {
            origin: tokio::time::Instant::now(),
            scale: time_scale,
        }
    }

    /// How many device seconds pass per wall-clock second.
    pub fn time_scale(&self) -> f64 {
        self.scale
    }

    /// Device time elapsed since the clock was created.
    pub fn now(&self) -> Duration {
        self.origin.elapsed().mul_f64(self.scale)
    }

    /// Device time in seconds since the clock was created.
    pub fn now_s(&self) -> f64 {
        self.now().as_secs_f64()
    }

    /// Sleeps for at least `device_time` of device time.
    pub async fn sleep(&self, device_time: Duration) {
        tokio::time::sleep(device_time.div_f64(self.scale)).await;
    }

    /// Sleeps until device time is at least `t` (returns at once if it is).
    pub async fn sleep_until(&self, t: Duration) {
        let now = self.now();
        if t > now {
            // Wall-clock rounding can leave device time a hair short of `t`;
            // sleep once more for the remainder so callers may rely on it.
            self.sleep(t - now).await;
            while self.now() < t {
                tokio::task::yield_now().await;
                tokio::time::sleep(Duration::from_micros(50)).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn scaled_clock_runs_faster_than_wall_time() {
        let clock = Clock::scaled(20.0);
        clock.sleep(Duration::from_secs(10)).await;
        // 10 device seconds at 20x take 0.5 wall seconds.
        let t = clock.now().as_secs_f64();
        assert!((10.0..10.1).contains(&t), "device time {t}");
    }

    #[tokio::test(start_paused = true)]
    async fn sleep_until_reaches_the_deadline() {
        let clock = Clock::scaled(7.0);
        let deadline = Duration::from_millis(1234);
        clock.sleep_until(deadline).await;
        assert!(clock.now() >= deadline);
    }
}
