//! The collision monitor: every conditioned sample of a pass checked against
//! the configured force limits, before it waits for its carriage position.

use crate::config::CollisionConfig;

/// Which limit a sample crossed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CollisionCause {
    /// |Fx| above `collision.max_fx_n`.
    Fx,
    /// |Fz| above `collision.max_fz_n`.
    Fz,
    /// |F| rose faster than `collision.max_rate_n_per_s`.
    Rate,
}

/// A sample that crossed a limit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Collision {
    /// The limit crossed.
    pub cause: CollisionCause,
    /// Device time of the sample, s.
    pub t_s: f64,
    /// The value that crossed it: |Fx| or |Fz| in N, or the rise of |F| in
    /// N/s.
    pub value: f64,
    /// The limit, in the same unit.
    pub limit: f64,
}

impl std::fmt::Display for Collision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (value, limit) = (self.value, self.limit);
        match self.cause {
            CollisionCause::Fx => write!(f, "|Fx| = {value:.3} N exceeds {limit:.3} N"),
            CollisionCause::Fz => write!(f, "|Fz| = {value:.3} N exceeds {limit:.3} N"),
            CollisionCause::Rate => {
                write!(f, "|F| rose at {value:.0} N/s, faster than {limit:.0} N/s")
            }
        }
    }
}

/// Watches the forces of a pass against the configured limits: |Fx|, |Fz|,
/// and the rise of |F| between consecutive samples, in that order.
#[derive(Debug, Clone)]
pub struct CollisionMonitor {
    max_fx: f64,
    max_fz: f64,
    max_rate: f64,
    /// Time and |F| of the previous sample.
    last: Option<(f64, f64)>,
}

impl CollisionMonitor {
    /// A monitor with the limits of `c` and no history.
    pub fn new(c: &CollisionConfig) -> Self {
        Self {
            max_fx: c.max_fx_n,
            max_fz: c.max_fz_n,
            max_rate: c.max_rate_n_per_s,
            last: None,
        }
    }

    /// The limit this sample at device time `t_s` crosses, if any.
    pub fn check(&mut self, t_s: f64, fx: f64, fz: f64) -> Option<Collision> {
        let mag = fx.hypot(fz);
        let rate = self
            .last
            .filter(|(t0, _)| t_s > *t0)
            .map(|(t0, m0)| (mag - m0) / (t_s - t0));
        self.last = Some((t_s, mag));
        let hit = |cause, value, limit| {
            Some(Collision {
                cause,
                t_s,
                value,
                limit,
            })
        };
        if fx.abs() > self.max_fx {
            return hit(CollisionCause::Fx, fx.abs(), self.max_fx);
        }
        if fz.abs() > self.max_fz {
            return hit(CollisionCause::Fz, fz.abs(), self.max_fz);
        }
        match rate {
            Some(r) if r > self.max_rate => hit(CollisionCause::Rate, r, self.max_rate),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> CollisionConfig {
        CollisionConfig {
            max_fx_n: 2.0,
            max_fz_n: 3.0,
            max_rate_n_per_s: 100.0,
        }
    }

    #[test]
    fn each_limit_is_named_with_its_value() {
        let mut m = CollisionMonitor::new(&limits());
        assert_eq!(m.check(0.0, 1.0, 1.0), None);
        let c = m.check(1.0, -2.5, 0.0).expect("Fx over its limit");
        assert_eq!((c.cause, c.t_s), (CollisionCause::Fx, 1.0));
        assert_eq!(c.to_string(), "|Fx| = 2.500 N exceeds 2.000 N");
        let c = m.check(2.0, 0.0, 3.5).expect("Fz over its limit");
        assert_eq!(c.cause, CollisionCause::Fz);
        // |F| from 3.5 N to 1.0 N and back up within 10 ms: 250 N/s.
        assert_eq!(m.check(3.0, 1.0, 0.0), None);
        let c = m.check(3.01, 1.0, 2.5).expect("rise too fast");
        assert_eq!(c.cause, CollisionCause::Rate);
        assert!(c.to_string().starts_with("|F| rose at "), "{c}");
    }

    #[test]
    fn a_rise_needs_time_to_pass() {
        let mut m = CollisionMonitor::new(&limits());
        assert_eq!(m.check(1.0, 0.0, 0.0), None);
        // The same timestamp again: no rate can be formed.
        assert_eq!(m.check(1.0, 1.9, 2.9), None);
    }
}
