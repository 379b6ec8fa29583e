//! Contract tests: the behaviour every implementation of a HAL trait must
//! show, written once as generic functions.
//!
//! A backend crate runs them with the macros at the bottom of this file,
//! giving an expression that builds a fresh [`Fixture`]; the same test
//! functions then run against the simulated machine, the TinyG driver on a
//! pseudo-terminal, and so on.

use std::any::Any;
use std::time::Duration;

use crate::Clock;
use crate::bridge::{self, BridgeInput};
use crate::piezo::{self, PiezoOutput, PiezoVolts};
use crate::platform::{self, Platform};
use crate::stepper::{self, Stepper};

/// A device under test, its clock, and whatever must live as long as it
/// (an emulator task, a temporary directory).
pub struct Fixture<D> {
    /// The device under test, fresh: not homed, not started, 0 V.
    pub device: D,
    /// The clock the device timestamps with.
    pub clock: Clock,
    /// Dropped after the test.
    pub guard: Box<dyn Any + Send>,
}

const POLL: Duration = Duration::from_millis(5);

async fn home<S: Stepper>(s: &mut S, clock: &Clock) {
    s.home().await.expect("home accepted");
    let st = s
        .wait_until_idle(clock, POLL)
        .await
        .expect("homing finishes");
    assert!(st.homed, "homed after the homing cycle: {st:?}");
    assert!(st.position_mm.abs() < 0.01, "at x = 0 after homing: {st:?}");
}

/// A fresh axis refuses absolute moves before homing and does not move.
pub async fn stepper_refuses_moves_before_homing<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    let before = s.status().await.unwrap();
    assert!(!before.homed, "a fresh axis is not homed");
    let e = s.move_to(10.0, 10.0).await.unwrap_err();
    assert_eq!(
        stepper::Error::kind(&e),
        stepper::ErrorKind::NotHomed,
        "{e}"
    );
    f.clock.sleep(Duration::from_millis(100)).await;
    let after = s.status().await.unwrap();
    assert_eq!(after.position_mm, before.position_mm, "the axis moved");
    assert!(!after.state.is_moving());
}

/// Targets and feeds outside the limits are refused and nothing moves.
pub async fn stepper_refuses_moves_outside_limits<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    home(s, &f.clock).await;
    let lim = s.limits();
    let before = s.status().await.unwrap();
    let bad = [
        (lim.max_mm + 1.0, 10.0),
        (lim.min_mm - 1.0, 10.0),
        (f64::NAN, 10.0),
        (10.0, 0.0),
        (10.0, -5.0),
        (10.0, lim.max_feed_mm_s + 1.0),
        (10.0, f64::INFINITY),
    ];
    for (x, feed) in bad {
        let e = s.move_to(x, feed).await.unwrap_err();
        assert_eq!(
            stepper::Error::kind(&e),
            stepper::ErrorKind::OutOfRange,
            "x={x} feed={feed}: {e}"
        );
        assert!(!e.to_string().is_empty());
    }
    f.clock.sleep(Duration::from_millis(100)).await;
    let after = s.status().await.unwrap();
    assert_eq!(after.position_mm, before.position_mm, "the axis moved");
    assert!(after.state.is_idle(), "{after:?}");
}

/// Homing ends at x = 0, and a move ends at its target.
pub async fn stepper_homes_and_reaches_targets<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    home(s, &f.clock).await;
    s.move_to(20.0, 50.0).await.unwrap();
    let st = s.wait_until_idle(&f.clock, POLL).await.unwrap();
    assert!((st.position_mm - 20.0).abs() < 0.01, "{st:?}");
    assert!(st.velocity_mm_s.abs() < 1e-6, "{st:?}");
    s.move_to(5.0, 100.0).await.unwrap();
    let st = s.wait_until_idle(&f.clock, POLL).await.unwrap();
    assert!((st.position_mm - 5.0).abs() < 0.01, "{st:?}");
}

/// Feedhold stops the axis short of its target; flushing the queue then
/// discards the rest, so the axis stays where it stopped.
pub async fn stepper_feedhold_and_flush_stop_motion<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    home(s, &f.clock).await;
    let target = 0.8 * s.limits().max_mm;
    s.move_to(target, 50.0).await.unwrap();
    f.clock.sleep(Duration::from_millis(500)).await;
    s.feedhold().await.unwrap();
    // A controller reports the hold once it has decelerated, at its next
    // status report: allow up to 5 s (a loaded machine delays reports).
    let mut held = s.status().await.unwrap();
    for _ in 0..50 {
        if held.state == stepper::MachineState::Hold && held.velocity_mm_s.abs() < 1e-6 {
            break;
        }
        f.clock.sleep(Duration::from_millis(100)).await;
        held = s.status().await.unwrap();
    }
    assert_eq!(held.state, stepper::MachineState::Hold, "{held:?}");
    assert!(held.velocity_mm_s.abs() < 1e-6, "stopped in hold: {held:?}");
    assert!(
        held.position_mm > 1.0 && held.position_mm < target - 1.0,
        "{held:?}"
    );
    s.flush_queue().await.unwrap();
    let idle = s.wait_until_idle(&f.clock, POLL).await.unwrap();
    f.clock.sleep(Duration::from_millis(300)).await;
    let later = s.status().await.unwrap();
    assert!(
        (later.position_mm - held.position_mm).abs() < 0.01,
        "{idle:?} {later:?}"
    );
    assert!(later.state.is_idle(), "{later:?}");
    assert!(later.homed, "a flush keeps the position known");
}

/// Resume after a feedhold completes the interrupted move.
pub async fn stepper_resume_completes_the_move<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    home(s, &f.clock).await;
    // Long and slow, so the hold lands mid-move however late it comes.
    let target = 0.5 * s.limits().max_mm;
    s.move_to(target, 50.0).await.unwrap();
    f.clock.sleep(Duration::from_millis(200)).await;
    s.feedhold().await.unwrap();
    f.clock.sleep(Duration::from_millis(300)).await;
    assert!(s.status().await.unwrap().position_mm < target - 10.0);
    s.resume().await.unwrap();
    let st = s.wait_until_idle(&f.clock, POLL).await.unwrap();
    assert!((st.position_mm - target).abs() < 0.01, "{st:?}");
}

/// `emergency_stop` halts a moving axis without any further command.
pub async fn stepper_emergency_stop_halts<S: Stepper>(mut f: Fixture<S>) {
    let s = &mut f.device;
    home(s, &f.clock).await;
    let target = 0.8 * s.limits().max_mm;
    s.move_to(target, 50.0).await.unwrap();
    f.clock.sleep(Duration::from_millis(300)).await;
    s.emergency_stop();
    f.clock.sleep(Duration::from_millis(500)).await;
    let a = s.status().await.unwrap();
    f.clock.sleep(Duration::from_millis(300)).await;
    let b = s.status().await.unwrap();
    assert!(a.position_mm < target - 1.0, "{a:?}");
    assert!(
        (a.position_mm - b.position_mm).abs() < 1e-6,
        "still moving: {a:?} {b:?}"
    );
}

fn piezo_kind<E: piezo::Error>(e: &E) -> piezo::ErrorKind {
    e.kind()
}

/// Writes outside the output range are refused and nothing is written.
pub async fn piezo_refuses_out_of_range<P: PiezoOutput>(mut f: Fixture<P>) {
    let p = &mut f.device;
    let lim = p.limits();
    let bad = [
        PiezoVolts::both(lim.max_v + 0.5),
        PiezoVolts::both(lim.min_v - 0.1),
        PiezoVolts {
            left_v: 1.0,
            right_v: lim.max_v + 0.001,
        },
        PiezoVolts {
            left_v: f64::NAN,
            right_v: 0.0,
        },
    ];
    for v in bad {
        f.clock.sleep(Duration::from_millis(500)).await;
        let e = p.write(v).await.unwrap_err();
        assert_eq!(piezo_kind(&e), piezo::ErrorKind::OutOfRange, "{v:?}: {e}");
        assert!(e.to_string().contains('V'), "message says why: {e}");
        assert_eq!(p.last_written(), PiezoVolts::SAFE, "something was written");
    }
}

/// A step faster than the slew limit is refused and nothing is written.
pub async fn piezo_refuses_fast_steps<P: PiezoOutput>(mut f: Fixture<P>) {
    let p = &mut f.device;
    let lim = p.limits();
    p.ramp_to(PiezoVolts::both(1.0), &f.clock, Duration::from_millis(5))
        .await
        .unwrap();
    // Right after a write, a jump of half the range needs far more time
    // than has passed.
    let jump = PiezoVolts::both(1.0 + 0.5 * (lim.max_v - lim.min_v));
    let e = p.write(jump).await.unwrap_err();
    assert_eq!(piezo_kind(&e), piezo::ErrorKind::SlewRate, "{e}");
    assert!(e.to_string().contains("slew"), "{e}");
    assert_eq!(p.last_written(), PiezoVolts::both(1.0));
}

/// `ramp_to` reaches its target, and takes at least the time the slew limit
/// requires.
pub async fn piezo_ramp_respects_slew<P: PiezoOutput>(mut f: Fixture<P>) {
    let p = &mut f.device;
    let lim = p.limits();
    let target = PiezoVolts {
        left_v: 0.4 * lim.max_v,
        right_v: 0.3 * lim.max_v,
    };
    let t0 = f.clock.now();
    p.ramp_to(target, &f.clock, Duration::from_millis(5))
        .await
        .unwrap();
    let took = (f.clock.now() - t0).as_secs_f64();
    assert_eq!(p.last_written(), target);
    let min = target.left_v / lim.slew_v_per_s;
    assert!(
        took >= min,
        "ramp took {took} s, slew allows no less than {min} s"
    );
    let out_of_range = PiezoVolts::both(lim.max_v * 2.0);
    assert!(
        p.ramp_to(out_of_range, &f.clock, Duration::from_millis(5))
            .await
            .is_err()
    );
    assert_eq!(p.last_written(), target, "a refused ramp moved the output");
}

/// The safe state is reachable at once, whatever the slew limit.
pub async fn piezo_safe_state_ignores_slew<P: PiezoOutput>(mut f: Fixture<P>) {
    let p = &mut f.device;
    let lim = p.limits();
    p.ramp_to(
        PiezoVolts::both(0.5 * lim.max_v),
        &f.clock,
        Duration::from_millis(5),
    )
    .await
    .unwrap();
    p.write_safe().await.unwrap();
    assert_eq!(p.last_written(), PiezoVolts::SAFE);
    p.ramp_to(
        PiezoVolts::both(0.2 * lim.max_v),
        &f.clock,
        Duration::from_millis(5),
    )
    .await
    .unwrap();
    p.emergency_safe();
    assert_eq!(p.last_written(), PiezoVolts::SAFE);
}

/// Reading before `start` is an error of kind `NotStarted`.
pub async fn bridge_read_before_start_fails<B: BridgeInput>(mut f: Fixture<B>) {
    let e = f.device.read_block().await.unwrap_err();
    assert_eq!(
        bridge::Error::kind(&e),
        bridge::ErrorKind::NotStarted,
        "{e}"
    );
}

/// Blocks are numbered, contiguous, at the configured rate, and delivered
/// only after their last sample.
pub async fn bridge_blocks_are_contiguous<B: BridgeInput>(mut f: Fixture<B>) {
    let b = &mut f.device;
    let dt = 1.0 / b.sample_rate().hz();
    b.start().await.unwrap();
    let mut prev: Option<bridge::BridgeBlock> = None;
    for k in 0..6u64 {
        let blk = b.read_block().await.unwrap();
        assert_eq!(blk.seq, k);
        assert_eq!(blk.lost_samples, 0);
        assert!(!blk.samples_uv.is_empty());
        assert!(
            (blk.dt_s - dt).abs() < 1e-12 * dt.max(1.0),
            "dt {}",
            blk.dt_s
        );
        assert!(
            blk.t_end_s() <= f.clock.now_s() + 1e-9,
            "block from the future"
        );
        assert!(blk.samples_uv.iter().flatten().all(|v| v.is_finite()));
        if let Some(p) = &prev {
            assert!(
                (blk.t0_s - p.t_end_s()).abs() < 1e-6 * dt,
                "gap between blocks"
            );
        }
        prev = Some(blk);
    }
    b.stop().await.unwrap();
    b.stop().await.unwrap();
    b.start().await.unwrap();
    assert_eq!(b.read_block().await.unwrap().seq, 0, "numbering restarts");
    b.stop().await.unwrap();
}

/// A platform refuses impossible layers and accepts a normal one.
pub async fn platform_checks_layers<L: Platform>(mut f: Fixture<L>) {
    let p = &mut f.device;
    for bad in [0.0, -20.0, f64::NAN] {
        let e = p.prepare_layer(bad).await.unwrap_err();
        assert_eq!(platform::Error::kind(&e), platform::ErrorKind::OutOfRange);
    }
    p.prepare_layer(50.0).await.unwrap();
}

/// Runs every stepper contract test against the fixtures built by `$make`
/// (an expression of type `impl Future<Output = Fixture<S>>`).
#[macro_export]
macro_rules! stepper_contract_tests {
    ($make:expr) => {
        $crate::__contract_tests!($make;
            stepper_refuses_moves_before_homing,
            stepper_refuses_moves_outside_limits,
            stepper_homes_and_reaches_targets,
            stepper_feedhold_and_flush_stop_motion,
            stepper_resume_completes_the_move,
            stepper_emergency_stop_halts);
    };
}

/// Runs every piezo-output contract test; see [`stepper_contract_tests`].
#[macro_export]
macro_rules! piezo_contract_tests {
    ($make:expr) => {
        $crate::__contract_tests!($make;
            piezo_refuses_out_of_range,
            piezo_refuses_fast_steps,
            piezo_ramp_respects_slew,
            piezo_safe_state_ignores_slew);
    };
}

/// Runs every bridge-input contract test; see [`stepper_contract_tests`].
#[macro_export]
macro_rules! bridge_contract_tests {
    ($make:expr) => {
        $crate::__contract_tests!($make;
            bridge_read_before_start_fails,
            bridge_blocks_are_contiguous);
    };
}

/// Runs every platform contract test; see [`stepper_contract_tests`].
#[macro_export]
macro_rules! platform_contract_tests {
    ($make:expr) => {
        $crate::__contract_tests!($make; platform_checks_layers);
    };
}

#[doc(hidden)]
#[macro_export]
macro_rules! __contract_tests {
    ($make:expr; $($name:ident),+) => {
        $(
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn $name() {
                $crate::contract::$name($make.await).await;
            }
        )+
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::platform::ExternalPlatform;

    async fn external() -> Fixture<ExternalPlatform> {
        Fixture {
            device: ExternalPlatform::default(),
            clock: Clock::real(),
            guard: Box::new(()),
        }
    }

    crate::platform_contract_tests!(external());
}
