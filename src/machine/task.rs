//! The machine task's loop: one command at a time, status published on
//! every change, the inbox watched while an operation runs.

use super::*;

impl<S, P, B, L> Task<S, P, B, L>
where
    S: Stepper,
    P: PiezoOutput,
    B: BridgeInput,
    L: Platform,
{
    pub(super) async fn run(mut self) {
        loop {
            if self.shutdown_requested {
                break;
            }
            self.refresh_status().await;
            let cmd = tokio::select! {
                c = self.rx.recv() => c,
                _ = tokio::time::sleep(IDLE_REFRESH) => continue,
            };
            match cmd {
                None | Some(Command::Shutdown) => break,
                Some(Command::Stop { reply }) => {
                    self.make_safe().await;
                    let _ = reply.send(None);
                }
                Some(Command::SetBlade {
                    height_um,
                    tilt_um,
                    reply,
                }) => {
                    let r = self.move_blade(height_um, tilt_um).await;
                    let _ = reply.send(r.map(|()| self.status.blade.clone()));
                }
                Some(Command::Home { reply }) => {
                    let r = self.home_axis().await;
                    let _ = reply.send(r);
                }
                Some(Command::Identify { reply }) => {
                    let r = self.identify_run().await;
                    if r.is_err() {
                        self.make_safe().await;
                    }
                    let _ = reply.send(r);
                }
                Some(Command::MeasureBridges {
                    samples,
                    settle_s,
                    reply,
                }) => {
                    self.status.state = DaemonState::Measuring;
                    self.publish();
                    let r = self.measure_bridges(samples, settle_s).await;
                    self.status.state = DaemonState::Idle;
                    self.publish();
                    let _ = reply.send(r);
                }
                Some(Command::ClearAlarm { reply }) => {
                    let r = self
                        .dev
                        .stepper
                        .clear_alarm()
                        .await
                        .map_err(|e| StartError::NotReady(e.to_string()));
                    if r.is_ok() {
                        self.status.last_error = None;
                    }
                    let _ = reply.send(r);
                }
                Some(Command::Recoat { params, run, reply }) => match self.ready_for_motion().await
                {
                    Err(e) => {
                        let _ = reply.send(Err(e));
                    }
                    Ok(()) => match run.map_or_else(
                        || self.runs.create(params),
                        |id| match self.runs.get(id) {
                            Some(r) if r.state == RunState::Queued => Ok(r),
                            _ => Err(crate::runs::StoreError::NotFound(id)),
                        },
                    ) {
                        Ok(rec) => {
                            // Busy before the caller hears of the run: a
                            // job that looks at the status after this
                            // reply sees the run in progress.
                            self.status.state = DaemonState::Recoating;
                            self.status.current_run = Some(rec.id);
                            self.publish();
                            let _ = reply.send(Ok(rec.id));
                            if self.run_recoat(rec.id, params).await {
                                break;
                            }
                        }
                        Err(e) => {
                            let _ = reply.send(Err(StartError::Store(e.to_string())));
                        }
                    },
                },
            }
        }
        self.make_safe().await;
        self.status.state = DaemonState::Stopped;
        self.status.phase = None;
        self.publish();
        let axis = self.status.stepper.as_ref();
        tracing::info!(
            left_v = self.status.piezo.left_v,
            right_v = self.status.piezo.right_v,
            axis_velocity_mm_s = axis.map(|a| a.velocity_mm_s),
            axis_state = axis.map(|a| format!("{:?}", a.state)),
            "device task ended in the safe state"
        );
    }

    /// Answers every queued command except a stop or a shutdown with "busy
    /// with `what`", and returns the first stop or shutdown (a shutdown is
    /// also remembered, so the task ends after the operation).
    pub(super) fn interrupted(&mut self, what: &'static str) -> Option<Interrupt> {
        loop {
            match self.rx.try_recv() {
                Ok(Command::Stop { reply }) => return Some(Interrupt::Stop(reply)),
                Ok(Command::Shutdown) | Err(mpsc::error::TryRecvError::Disconnected) => {
                    self.shutdown_requested = true;
                    return Some(Interrupt::Shutdown);
                }
                Err(mpsc::error::TryRecvError::Empty) => return None,
                Ok(Command::Recoat { reply, .. }) => {
                    let _ = reply.send(Err(StartError::Occupied(what)));
                }
                Ok(Command::Home { reply } | Command::ClearAlarm { reply }) => {
                    let _ = reply.send(Err(StartError::Occupied(what)));
                }
                Ok(Command::SetBlade { reply, .. }) => {
                    let _ = reply.send(Err(BladeError::Occupied(what)));
                }
                Ok(Command::Identify { reply }) => {
                    // Refused before it began: no run is recorded.
                    let _ = reply.send(Err(BladeError::Occupied(what)));
                }
                Ok(Command::MeasureBridges { reply, .. }) => {
                    let _ = reply.send(Err(StartError::Occupied(what).into()));
                }
            }
        }
    }

    pub(super) fn publish(&mut self) {
        let v = self.dev.piezo.last_written();
        self.status.piezo = v;
        self.status.link = self.dev.stepper.link();
        self.status.blade = self.blade.report(SideVolts {
            left_v: v.left_v,
            right_v: v.right_v,
        });
        self.status_tx.send_replace(self.status.clone());
    }

    pub(super) fn publish_axis(&mut self, s: &StepperStatus) {
        self.status.stepper = Some(AxisStatus {
            position_mm: s.position_mm,
            velocity_mm_s: s.velocity_mm_s,
            state: s.state,
            homed: s.homed,
        });
        self.publish();
    }

    pub(super) async fn refresh_status(&mut self) {
        match self.dev.stepper.status().await {
            Ok(s) => self.publish_axis(&s),
            Err(e) => {
                self.status.last_error = Some(format!("stepper status: {e}"));
                self.publish();
            }
        }
    }

    pub(super) fn set_phase(&mut self, phase: Option<Phase>) {
        self.status.phase = phase;
        self.publish();
    }

    /// Handles commands that arrive during a cycle.
    pub(super) fn poll_inbox(&mut self, run: u64) -> Result<(), Abort> {
        loop {
            match self.rx.try_recv() {
                Ok(Command::Recoat { reply, .. }) => {
                    let _ = reply.send(Err(StartError::Busy(run)));
                }
                Ok(Command::ClearAlarm { reply }) => {
                    let _ = reply.send(Err(StartError::Busy(run)));
                }
                Ok(Command::SetBlade { reply, .. }) => {
                    let _ = reply.send(Err(BladeError::Busy(run)));
                }
                Ok(Command::Home { reply }) => {
                    let _ = reply.send(Err(StartError::Busy(run)));
                }
                Ok(Command::Identify { reply }) => {
                    // Refused before it began: no run is recorded.
                    let _ = reply.send(Err(BladeError::Busy(run)));
                }
                Ok(Command::MeasureBridges { reply, .. }) => {
                    let _ = reply.send(Err(StartError::Busy(run).into()));
                }
                Ok(Command::Stop { reply }) => return Err(Abort::Stop(reply)),
                Ok(Command::Shutdown) | Err(mpsc::error::TryRecvError::Disconnected) => {
                    return Err(Abort::Shutdown);
                }
                Err(mpsc::error::TryRecvError::Empty) => return Ok(()),
            }
        }
    }

    /// Reads and publishes the axis status; a controller fault ends the cycle.
    pub(super) async fn poll_axis(&mut self) -> Result<StepperStatus, Abort> {
        let s = self
            .dev
            .stepper
            .status()
            .await
            .map_err(axis("stepper status"))?;
        self.publish_axis(&s);
        if s.state.is_fault() {
            return Err(Abort::Fault(self.alarm_text(s.state)));
        }
        Ok(s)
    }

    /// "motion controller entered Shutdown", with the controller's own
    /// words for it when it gave them (e.g. TinyG status 204, "Limit switch
    /// hit - Shutdown occurred").
    pub(super) fn alarm_text(&self, state: MachineState) -> String {
        match self.dev.stepper.alarm_message() {
            Some(m) => format!("motion controller entered {state:?}: {m}"),
            None => format!("motion controller entered {state:?}"),
        }
    }

    pub(super) async fn wait_idle(&mut self, run: u64) -> Result<StepperStatus, Abort> {
        loop {
            let s = self.poll_axis().await?;
            if s.state.is_idle() {
                return Ok(s);
            }
            self.poll_inbox(run)?;
            self.dev.clock.sleep(POLL).await;
        }
    }

    pub(super) fn store(&self, id: u64, f: impl FnOnce(&mut crate::runs::RunRecord)) {
        if let Err(e) = self.runs.update(id, f) {
            tracing::error!("run {id}: {e}");
        }
    }

    /// Raises the blade and runs a homing cycle.
    pub(super) async fn home_axis(&mut self) -> Result<(), StartError> {
        self.ready_for_motion().await?;
        self.raise_blade()
            .await
            .map_err(|e| StartError::NotReady(format!("piezo: {e}")))?;
        self.dev
            .stepper
            .home()
            .await
            .map_err(|e| StartError::NotReady(format!("homing: {e}")))?;
        loop {
            let s = self
                .dev
                .stepper
                .status()
                .await
                .map_err(|e| StartError::NotReady(format!("stepper status: {e}")))?;
            self.publish_axis(&s);
            if s.state.is_fault() {
                return Err(StartError::Alarm(self.alarm_text(s.state)));
            }
            if s.state.is_idle() {
                return if s.homed {
                    Ok(())
                } else {
                    Err(StartError::NotReady(
                        "the homing cycle did not complete".into(),
                    ))
                };
            }
            self.dev.clock.sleep(POLL).await;
        }
    }

    /// Refuses to start motion on an axis that is unreachable or alarmed.
    pub(super) async fn ready_for_motion(&mut self) -> Result<(), StartError> {
        match self.dev.stepper.status().await {
            Err(e) => Err(StartError::NotReady(e.to_string())),
            Ok(s) if s.state.is_fault() => Err(StartError::Alarm(self.alarm_text(s.state))),
            Ok(_) => Ok(()),
        }
    }

    /// Refuses unless the axis is homed and at x = 0, off the powder.
    pub(super) async fn require_parked(&mut self, why: &str) -> Result<(), BladeError> {
        let s = self
            .dev
            .stepper
            .status()
            .await
            .map_err(|e| BladeError::Device(format!("stepper status: {e}")))?;
        if !s.homed || s.position_mm.abs() > 0.01 {
            return Err(BladeError::NeedsParking(format!(
                "{why}; axis {} at x = {:.3} mm",
                if s.homed { "homed" } else { "not homed" },
                s.position_mm
            )));
        }
        Ok(())
    }
}
