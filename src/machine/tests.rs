//! Tests of the machine task on the simulated machine.

use super::*;
use sim_hal::SimMachine;

fn sim(time_scale: f64) -> (Config, SimMachine) {
    let mut config = Config::default();
    config.sim.time_scale = time_scale;
    let m = SimMachine::new(config.machine_spec(), config.sim.clone());
    (config, m)
}

fn devices(
    m: &SimMachine,
) -> Devices<sim_hal::SimStepper, sim_hal::SimPiezo, sim_hal::SimBridges, sim_hal::SimPlatform> {
    Devices {
        stepper: m.stepper(),
        piezo: m.piezo(),
        bridges: m.bridges(),
        platform: m.platform(),
        gauge: Some(Box::new(m.gauge(0.15))),
        clock: m.clock(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_while_holding_the_devices_ends_in_the_safe_state() {
    let (_, m) = sim(10.0);
    let mut dev = devices(&m);
    let task = tokio::spawn(async move {
        dev.stepper.home().await.unwrap();
        dev.stepper.wait_until_idle(&dev.clock, POLL).await.unwrap();
        dev.piezo
            .ramp_to(PiezoVolts::both(5.0), &dev.clock, RAMP_STEP)
            .await
            .unwrap();
        // Slow, so that it is still moving at the panic however loaded
        // the machine is.
        dev.stepper.move_to(300.0, 10.0).await.unwrap();
        dev.clock.sleep(Duration::from_millis(500)).await;
        panic!("injected fault while moving with the blade down");
    });
    let err = task.await.unwrap_err();
    assert!(err.is_panic());
    let a = m.probe();
    assert_eq!(a.piezo, PiezoVolts::SAFE, "blade up after the panic");
    m.clock().sleep(Duration::from_millis(500)).await;
    let b = m.probe();
    assert!(b.x_mm < 290.0, "stopped short of the target: {b:?}");
    assert_eq!(b.velocity_mm_s, 0.0, "axis at rest: {b:?}");
    // Up to the creep still relaxing (a few % of the 31 µm it was down).
    assert!(
        a.blade_left_um.abs() < 1.0,
        "the blade mount is back up: {a:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_during_a_pass_aborts_the_run_and_keeps_its_trace() {
    let (config, m) = sim(10.0);
    let dir = tempfile::tempdir().unwrap();
    let runs = Arc::new(RunStore::open(dir.path()).unwrap());
    let blade = Blade::load(&config, dir.path()).unwrap();
    let (handle, join) = spawn(devices(&m), Arc::new(config), Arc::clone(&runs), blade);
    let id = handle
        .recoat(RecoatParams {
            velocity_mm_s: 20.0,
            layer_um: 50.0,
            travel_mm: 310.0,
            blade_height_um: 30.0,
        })
        .await
        .unwrap();
    let mut w = handle.watch();
    w.wait_for(|s| s.phase == Some(Phase::Pass)).await.unwrap();
    m.clock().sleep(Duration::from_secs(2)).await;
    assert!(m.probe().piezo.left_v > 1.0, "blade down during the pass");
    handle.shutdown().await;
    join.await.unwrap();
    let p = m.probe();
    assert_eq!(p.piezo, PiezoVolts::SAFE);
    m.clock().sleep(Duration::from_millis(300)).await;
    assert_eq!(m.probe().velocity_mm_s, 0.0);
    assert!(m.probe().x_mm < 300.0);
    let rec = runs.get(id).unwrap();
    assert_eq!(rec.state, RunState::Aborted);
    let trace = std::fs::read_to_string(runs.trace_path(id)).unwrap();
    assert!(trace.lines().count() > 100, "trace kept");
    assert_eq!(handle.status().state, DaemonState::Stopped);
}

mod pipeline {
    use super::*;
    use sim_hal::SimMachine;

    /// A full pass with one live subscriber that reads everything, one that
    /// reads nothing, and raw recording on.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn consumers_get_every_sample_or_a_count_of_what_they_missed() {
        let mut config = Config::default();
        config.sim.time_scale = 5.0;
        config.recording.raw = true;
        // 64 batches of 20 ms: 1.3 device-seconds, enough for a reader that
        // keeps up to ride out a scheduling burst, a third of this pass.
        config.recording.live_queue_batches = 64;
        let m = SimMachine::new(config.machine_spec(), config.sim.clone());
        let dir = tempfile::tempdir().unwrap();
        let runs = Arc::new(RunStore::open(dir.path()).unwrap());
        let blade = Blade::load(&config, dir.path()).unwrap();
        let devices = Devices {
            stepper: m.stepper(),
            piezo: m.piezo(),
            bridges: m.bridges(),
            platform: m.platform(),
            gauge: None,
            clock: m.clock(),
        };
        let decimation = config.bridges.decimation;
        let (handle, _join) = spawn(devices, Arc::new(config), Arc::clone(&runs), blade);
        let mut reader = handle.subscribe();
        let _stalled = handle.subscribe();
        let (stop_tx, mut stop_rx) = oneshot::channel::<()>();
        let collect = tokio::spawn(async move {
            let mut rows = Vec::new();
            let mut take = |b: Batch| {
                assert_eq!(b.lost_before, 0, "a subscriber that keeps up loses nothing");
                rows.extend(b.rows.iter().copied());
            };
            loop {
                tokio::select! {
                    b = reader.recv() => take(b.expect("hub alive")),
                    _ = &mut stop_rx => break,
                }
            }
            while let Ok(b) = reader.try_recv() {
                take(b);
            }
            rows
        });
        let id = handle
            .recoat(RecoatParams {
                velocity_mm_s: 80.0,
                layer_um: 50.0,
                travel_mm: 310.0,
                blade_height_um: 30.0,
            })
            .await
            .unwrap();
        let rec = loop {
            let rec = runs.get(id).unwrap();
            if !matches!(rec.state, RunState::Queued | RunState::Running) {
                break rec;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        assert_eq!(rec.state, RunState::Completed, "{rec:?}");
        let stats = rec.recording.unwrap();
        let csv = std::fs::read_to_string(runs.trace_path(id)).unwrap();
        let trace_rows = csv.lines().count() as u64 - 1;
        assert_eq!(stats.trace_rows, trace_rows);
        assert_eq!(stats.recorder_lost_samples, 0);
        // The stalled subscriber holds 64 batches; the rest of the pass
        // (about 4 s, 200 batches) was dropped for it alone, and counted.
        assert!(stats.live_lost_samples > trace_rows / 2, "{stats:?}");
        assert!(stats.live_lost_samples < trace_rows, "{stats:?}");
        stop_tx.send(()).unwrap();
        let rows = collect.await.unwrap();
        assert_eq!(rows.len() as u64, trace_rows);

        // The raw file holds every sample of the pass: averaging it the way
        // the pipeline does and subtracting the tare gives the trace.
        let raw = crate::acquisition::read_raw(&runs.run_dir(id).join("raw.bin")).unwrap();
        assert_eq!(stats.raw_blocks, raw.len() as u64);
        let samples: Vec<[f32; 4]> = raw.iter().flat_map(|b| b.4.iter().copied()).collect();
        assert!(samples.len() as u64 >= trace_rows * decimation as u64);
        let tare = rec.tare_uv.unwrap();
        let t0 = raw[0].1;
        let side: crate::acquisition::Sidecar = serde_json::from_str(
            &std::fs::read_to_string(runs.run_dir(id).join("trace.json")).unwrap(),
        )
        .unwrap();
        // Groups of the pass start at the first raw block; the trace starts
        // with the first group centred at or after the recording start.
        let half = 0.5 * (decimation as f64 - 1.0);
        let skip = (((side.t0_device_s - t0) / raw[0].2 - half) / decimation as f64)
            .ceil()
            .max(0.0) as usize;
        let group = &samples[skip * decimation..(skip + 1) * decimation];
        let mean0: f64 = group.iter().map(|s| f64::from(s[0])).sum::<f64>() / decimation as f64;
        assert!(
            (mean0 - tare[0] - rows[0].uv[0]).abs() < 1e-3,
            "{mean0} - {} vs {}",
            tare[0],
            rows[0].uv[0]
        );
    }
}

mod identify {
    use super::*;
    use sim_hal::SimMachine;

    /// The identification run drives the simulated blade through the
    /// sequence, reads the gauge, and fits a model as good as the offline
    /// one; the positioner state is known afterwards. Paused tokio time
    /// makes the 8-minute sequence instant.
    #[tokio::test(start_paused = true)]
    async fn identification_at_home_records_a_sweep_and_fits_a_model() {
        let config = Config::default();
        let m = SimMachine::new(config.machine_spec(), config.sim.clone());
        let dir = tempfile::tempdir().unwrap();
        let runs = Arc::new(RunStore::open(dir.path()).unwrap());
        let blade = Blade::load(&config, dir.path()).unwrap();
        let devices = Devices {
            stepper: m.stepper(),
            piezo: m.piezo(),
            bridges: m.bridges(),
            platform: m.platform(),
            gauge: Some(Box::new(m.gauge(0.15))),
            clock: m.clock(),
        };
        let (handle, _join) = spawn(devices, Arc::new(config), runs, blade);
        let e = handle.identify().await.unwrap_err();
        assert!(matches!(e, BladeError::NeedsParking(_)), "{e:?}");
        handle.home().await.unwrap();
        let r = handle.identify().await.unwrap();
        assert!(r.rows > 10_000);
        let fit = r.fit.unwrap();
        assert!(fit[0].rms_um < 0.3 && fit[1].rms_um < 0.3, "{fit:?}");
        let rows =
            crate::positioner::files::read_sweep(std::path::Path::new(&r.sweep_file)).unwrap();
        assert_eq!(rows.len(), r.rows);
        assert!(std::path::Path::new(r.model_file.as_ref().unwrap()).exists());
        assert!(handle.status().blade.state_known);
        assert_eq!(m.probe().piezo, PiezoVolts::SAFE);
    }
}
