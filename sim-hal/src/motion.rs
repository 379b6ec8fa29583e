//! Kinematics of the simulated axis: queued moves executed as trapezoidal
//! velocity profiles, with feedhold, resume, queue flush and homing.
//!
//! Pure code in device seconds. The motion is evaluated lazily: every query
//! first plays the queue forward to the query time, so results do not depend
//! on how often anyone asks.

use std::collections::VecDeque;

use hal::stepper::MachineState;

/// How long past segments are kept so that bridge samples slightly in the
/// past can still be evaluated, s.
const HISTORY_S: f64 = 5.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Move,
    Homing,
    Decel,
}

/// Motion from speed `v0` (towards the target) to rest over `dist`, with a
/// cruise at `vmax` if there is room.
#[derive(Debug, Clone, Copy)]
struct Segment {
    kind: Kind,
    t0: f64,
    x0: f64,
    dir: f64,
    v0: f64,
    vpk: f64,
    a: f64,
    t_acc: f64,
    t_cruise: f64,
    t_dec: f64,
    /// End of the segment; earlier than the profile's end when truncated by
    /// a feedhold.
    t_end: f64,
    target: f64,
    feed: f64,
    handled: bool,
}

impl Segment {
    fn new(kind: Kind, t0: f64, x0: f64, target: f64, v0: f64, feed: f64, a: f64) -> Self {
        let dist = (target - x0).abs();
        let dir = if target >= x0 { 1.0 } else { -1.0 };
        let vmax = feed.max(v0);
        let d_acc_full = (vmax * vmax - v0 * v0) / (2.0 * a);
        let d_dec_full = vmax * vmax / (2.0 * a);
        let (vpk, t_cruise) = if dist >= d_acc_full + d_dec_full {
            (vmax, (dist - d_acc_full - d_dec_full) / vmax)
        } else {
            (((2.0 * a * dist + v0 * v0) / 2.0).sqrt().max(v0), 0.0)
        };
        let t_acc = (vpk - v0) / a;
        let t_dec = vpk / a;
        Self {
            kind,
            t0,
            x0,
            dir,
            v0,
            vpk,
            a,
            t_acc,
            t_cruise,
            t_dec,
            t_end: t0 + t_acc + t_cruise + t_dec,
            target,
            feed,
            handled: false,
        }
    }

    /// Position and signed velocity at device time `t` (clamped to the segment).
    fn eval(&self, t: f64) -> (f64, f64) {
        let tau = (t.min(self.t_end) - self.t0).max(0.0);
        let (s, v) = if tau < self.t_acc {
            (
                self.v0 * tau + 0.5 * self.a * tau * tau,
                self.v0 + self.a * tau,
            )
        } else {
            let s_acc = (self.vpk * self.vpk - self.v0 * self.v0) / (2.0 * self.a);
            let tc = tau - self.t_acc;
            if tc < self.t_cruise {
                (s_acc + self.vpk * tc, self.vpk)
            } else {
                let td = (tc - self.t_cruise).min(self.t_dec);
                (
                    s_acc + self.vpk * self.t_cruise + self.vpk * td - 0.5 * self.a * td * td,
                    self.vpk - self.a * td,
                )
            }
        };
        let v = if t >= self.t_end { 0.0 } else { v };
        // The profile ends exactly on the target; avoid rounding drift there.
        let x = if tau >= self.t_acc + self.t_cruise + self.t_dec - 1e-12 {
            self.target
        } else {
            self.x0 + self.dir * s
        };
        (x, self.dir * v)
    }
}

#[derive(Debug, Clone, Copy)]
enum Pending {
    Move { x_mm: f64, feed_mm_s: f64 },
    Home,
}

/// The simulated axis kinematics.
#[derive(Debug, Clone)]
pub struct Motion {
    accel: f64,
    homing_feed: f64,
    segs: VecDeque<Segment>,
    queue: VecDeque<Pending>,
    hold: bool,
    not_before: f64,
    homed: bool,
    rest_x: f64,
    ever_moved: bool,
}

impl Motion {
    /// An axis at rest at `x_mm`, not homed.
    pub fn new(x_mm: f64, accel_mm_s2: f64, homing_feed_mm_s: f64) -> Self {
        Self {
            accel: accel_mm_s2,
            homing_feed: homing_feed_mm_s,
            segs: VecDeque::new(),
            queue: VecDeque::new(),
            hold: false,
            not_before: 0.0,
            homed: false,
            rest_x: x_mm,
            ever_moved: false,
        }
    }

    fn end_of_motion(&self) -> (f64, f64) {
        match self.segs.back() {
            Some(s) => (s.t_end, s.eval(s.t_end).0),
            None => (self.not_before, self.rest_x),
        }
    }

    /// Plays queued motion forward to device time `now`.
    fn advance(&mut self, now: f64) {
        loop {
            if let Some(last) = self.segs.back_mut() {
                if last.t_end > now {
                    break;
                }
                if !last.handled {
                    last.handled = true;
                    if last.kind == Kind::Homing {
                        self.homed = true;
                    }
                }
            }
            if self.hold {
                break;
            }
            let Some(next) = self.queue.pop_front() else {
                break;
            };
            let (end, x) = self.end_of_motion();
            let t0 = end.max(self.not_before);
            let (kind, target, feed) = match next {
                Pending::Move { x_mm, feed_mm_s } => (Kind::Move, x_mm, feed_mm_s),
                Pending::Home => {
                    self.homed = false;
                    (Kind::Homing, 0.0, self.homing_feed)
                }
            };
            self.segs
                .push_back(Segment::new(kind, t0, x, target, 0.0, feed, self.accel));
            self.ever_moved = true;
        }
        while self.segs.len() > 1 && self.segs[0].t_end < now - HISTORY_S {
            let old = self.segs.pop_front().expect("len > 1");
            self.rest_x = old.eval(old.t_end).0;
        }
    }

    fn active(&self, now: f64) -> Option<&Segment> {
        self.segs.back().filter(|s| s.t0 <= now && now < s.t_end)
    }

    fn idle(&mut self, now: f64) -> bool {
        self.advance(now);
        self.active(now).is_none() && self.queue.is_empty() && !self.hold
    }

    /// Queues a move; starts at once if the axis is idle.
    pub fn queue_move(&mut self, now: f64, x_mm: f64, feed_mm_s: f64) {
        self.queue_pending(now, Pending::Move { x_mm, feed_mm_s });
    }

    /// Queues a homing cycle towards x = 0.
    pub fn queue_home(&mut self, now: f64) {
        self.queue_pending(now, Pending::Home);
    }

    fn queue_pending(&mut self, now: f64, p: Pending) {
        if self.idle(now) {
            self.not_before = now;
        }
        self.queue.push_back(p);
        self.advance(now);
    }

    /// Decelerates at the axis acceleration and holds; the rest of the
    /// interrupted move goes back to the head of the queue.
    pub fn feedhold(&mut self, now: f64) {
        self.advance(now);
        if self.hold {
            return;
        }
        self.hold = true;
        let Some(seg) = self.active(now).copied() else {
            return;
        };
        if seg.kind == Kind::Decel {
            return;
        }
        let (x, v) = seg.eval(now);
        if let Some(last) = self.segs.back_mut() {
            last.t_end = now;
            last.handled = true;
        }
        let stop_x = x + v.signum() * v * v / (2.0 * self.accel);
        self.segs.push_back(Segment::new(
            Kind::Decel,
            now,
            x,
            stop_x,
            v.abs(),
            v.abs(),
            self.accel,
        ));
        self.queue.push_front(match seg.kind {
            Kind::Homing => Pending::Home,
            _ => Pending::Move {
                x_mm: seg.target,
                feed_mm_s: seg.feed,
            },
        });
    }

    /// Leaves a feedhold; queued motion continues from where it stopped.
    pub fn resume(&mut self, now: f64) {
        self.advance(now);
        if self.hold {
            self.hold = false;
            self.not_before = self.not_before.max(now);
            self.advance(now);
        }
    }

    /// Discards queued motion and leaves a hold; a deceleration in progress
    /// finishes.
    pub fn flush(&mut self, now: f64) {
        self.advance(now);
        self.queue.clear();
        self.hold = false;
    }

    /// Position (mm) and signed velocity (mm/s) at device time `t`, which
    /// may lie up to a few seconds in the past.
    pub fn sample(&self, t: f64) -> (f64, f64) {
        // Segments are ordered; find the last one that started by `t`.
        match self.segs.iter().rev().find(|s| s.t0 <= t) {
            Some(s) => s.eval(t),
            None => match self.segs.front() {
                Some(first) => (first.x0, 0.0),
                None => (self.rest_x, 0.0),
            },
        }
    }

    /// Position, velocity and state at device time `now`.
    pub fn status(&mut self, now: f64) -> (f64, f64, MachineState) {
        self.advance(now);
        let (x, v) = self.sample(now);
        let state = if self.hold {
            MachineState::Hold
        } else {
            match self.active(now).map(|s| s.kind) {
                Some(Kind::Homing) => MachineState::Homing,
                Some(_) => MachineState::Run,
                None if self.ever_moved => MachineState::Stop,
                None => MachineState::Ready,
            }
        };
        (x, v, state)
    }

    /// Forgets the homing (a controller reset loses its reference).
    pub fn clear_homed(&mut self) {
        self.homed = false;
    }

    /// Moves in the planner: the one executing plus those queued.
    pub fn planned(&mut self, now: f64) -> usize {
        self.advance(now);
        self.queue.len() + usize::from(self.active(now).is_some())
    }

    /// Whether a homing cycle has completed (as of the last query).
    pub fn homed(&mut self, now: f64) -> bool {
        self.advance(now);
        self.homed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trapezoid_duration_matches_the_analytic_value() {
        // 310 mm at 100 mm/s with 1000 mm/s²: T = d/v + v/a = 3.1 + 0.1 s.
        let mut m = Motion::new(0.0, 1000.0, 20.0);
        m.homed = true;
        m.queue_move(1.0, 310.0, 100.0);
        let seg = m.segs[0];
        assert!((seg.t_end - seg.t0 - 3.2).abs() < 1e-12);
        let (x, v, st) = m.status(1.0 + 1.6);
        assert!((x - 155.0).abs() < 1e-9, "midpoint by symmetry: {x}");
        assert!((v - 100.0).abs() < 1e-9);
        assert_eq!(st, MachineState::Run);
        let (x, v, st) = m.status(4.3);
        assert_eq!((x, v, st), (310.0, 0.0, MachineState::Stop));
    }

    #[test]
    fn short_moves_are_triangular() {
        // 1 mm at 1000 mm/s²: peak sqrt(a d) = 31.6 mm/s, T = 2 sqrt(d/a).
        let m = {
            let mut m = Motion::new(0.0, 1000.0, 20.0);
            m.queue_move(0.0, 1.0, 150.0);
            m
        };
        let seg = m.segs[0];
        assert!((seg.t_end - 2.0 * (1.0f64 / 1000.0).sqrt()).abs() < 1e-12);
        assert!((seg.vpk - (1000.0f64).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn feedhold_stops_within_the_braking_distance() {
        let mut m = Motion::new(0.0, 1000.0, 20.0);
        m.queue_move(0.0, 300.0, 100.0);
        let (x_h, v_h, _) = m.status(1.0);
        m.feedhold(1.0);
        let (x, v, st) = m.status(2.0);
        assert_eq!(st, MachineState::Hold);
        assert_eq!(v, 0.0);
        // v²/2a = 5 mm past the hold point.
        assert!((x - (x_h + v_h * v_h / 2000.0)).abs() < 1e-9, "{x}");
        m.resume(3.0);
        let (_, _, st) = m.status(3.5);
        assert_eq!(st, MachineState::Run);
        let (x, _, st) = m.status(10.0);
        assert_eq!((x, st), (300.0, MachineState::Stop));
    }

    #[test]
    fn flush_after_hold_discards_the_rest() {
        let mut m = Motion::new(0.0, 1000.0, 20.0);
        m.queue_move(0.0, 300.0, 100.0);
        m.queue_move(0.0, 10.0, 100.0);
        m.feedhold(1.0);
        m.flush(1.05);
        let (x1, _, _) = m.status(2.0);
        let (x2, _, st) = m.status(20.0);
        assert_eq!(x1, x2);
        assert_eq!(st, MachineState::Stop);
    }

    #[test]
    fn homing_sets_homed_on_completion_only() {
        let mut m = Motion::new(12.0, 1000.0, 20.0);
        m.queue_home(0.0);
        assert!(!m.homed(0.3));
        assert_eq!(m.status(0.3).2, MachineState::Homing);
        assert!(m.homed(5.0));
        assert_eq!(m.status(5.0).0, 0.0);
    }

    #[test]
    fn samples_in_the_past_use_the_profile_in_force_then() {
        let mut m = Motion::new(0.0, 1000.0, 20.0);
        m.queue_move(0.0, 300.0, 100.0);
        m.feedhold(1.0);
        let _ = m.status(3.0);
        let (x_then, v_then) = m.sample(0.5);
        assert!((v_then - 100.0).abs() < 1e-9);
        assert!((x_then - (100.0 * 0.5 - 5.0)).abs() < 1e-9);
    }
}
