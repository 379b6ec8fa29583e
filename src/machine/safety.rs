//! The safe state (0 V on both piezos, blade up; axis stopped by feedhold
//! and held) and the blade moves that lead to and from it.

use super::*;

impl<S: Stepper, P: PiezoOutput, B: BridgeInput, L: Platform> Drop for Devices<S, P, B, L> {
    fn drop(&mut self) {
        self.piezo.emergency_safe();
        self.stepper.emergency_stop();
    }
}

impl<S, P, B, L> Task<S, P, B, L>
where
    S: Stepper,
    P: PiezoOutput,
    B: BridgeInput,
    L: Platform,
{
    /// Piezos to 0 V first (lifts the blade off the powder), then the axis
    /// stopped with its queue discarded, then acquisition stopped. Errors
    /// are logged: every step is tried regardless.
    pub(super) async fn make_safe(&mut self) {
        if let Err(e) = self.raise_blade().await {
            tracing::error!("piezo safe write failed, forced: {e}");
        }
        if let Err(e) = self.dev.stepper.feedhold().await {
            tracing::error!("feedhold failed: {e}");
            self.dev.stepper.emergency_stop();
        }
        if let Err(e) = self.dev.stepper.flush_queue().await {
            tracing::error!("queue flush failed: {e}");
            self.dev.stepper.emergency_stop();
        }
        if let Err(e) = self.dev.bridges.stop().await {
            tracing::warn!("stopping acquisition failed: {e}");
        }
        // Wait (bounded) for the axis to come to rest, so that "stopped"
        // means stopped.
        let deadline = self.dev.clock.now() + SETTLE_MAX;
        while self.dev.clock.now() < deadline {
            match self.dev.stepper.status().await {
                Ok(s) => {
                    self.publish_axis(&s);
                    if !s.state.is_moving() && s.velocity_mm_s.abs() < 1e-6 {
                        break;
                    }
                }
                Err(_) => break,
            }
            self.dev.clock.sleep(POLL).await;
        }
        self.refresh_status().await;
    }

    /// Raises the blade (0 V), keeping the positioner's state in step.
    pub(super) async fn raise_blade(&mut self) -> Result<(), P::Error> {
        let r = self.dev.piezo.write_safe().await;
        if r.is_err() {
            self.dev.piezo.emergency_safe();
        }
        self.blade.applied(
            SideVolts {
                left_v: 0.0,
                right_v: 0.0,
            },
            None,
        );
        self.publish();
        r
    }

    pub(super) async fn ramp(&mut self, target: PiezoVolts) -> Result<(), P::Error> {
        let clock = self.dev.clock;
        self.dev.piezo.ramp_to(target, &clock, RAMP_STEP).await
    }

    /// Moves the blade through the positioner: plans first (nothing moves
    /// for an unreachable target), wipes out an unknown state if the axis
    /// is parked at home, then ramps within the slew limit.
    pub(super) async fn move_blade(
        &mut self,
        height_um: f64,
        tilt_um: f64,
    ) -> Result<(), BladeError> {
        self.blade.plan(height_um, tilt_um)?;
        if !self.blade.state_known() {
            self.require_parked("the hysteretic state is unknown")
                .await?;
            tracing::info!("positioner wipe-out: 0 V -> 10 V -> 0 V at home");
            for v in [10.0, 0.0] {
                if let Err(e) = self.ramp(PiezoVolts::both(v)).await {
                    self.blade.lost();
                    return Err(BladeError::Device(format!("piezo: {e}")));
                }
            }
            self.blade.wiped();
        }
        let v = self.blade.plan(height_um, tilt_um)?;
        let target = PiezoVolts {
            left_v: v.left_v,
            right_v: v.right_v,
        };
        if let Err(e) = self.ramp(target).await {
            self.blade.lost();
            return Err(BladeError::Device(format!("piezo: {e}")));
        }
        self.blade.applied(v, Some((height_um, tilt_um)));
        self.publish();
        Ok(())
    }
}
