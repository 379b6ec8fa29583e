//! The daemon's device task with the TinyG driver and the emulator over a
//! pseudo-terminal, with faults injected into the emulated board.

use std::sync::Arc;
use std::time::{Duration, Instant};

use hal::piezo::PiezoVolts;
use hal::tinyg::{TinyG, TinygSettings};
use recoater::config::Config;
use recoater::machine::{self, Devices, Phase, StartError};
use recoater::recoat::RecoatParams;
use recoater::runs::{RunState, RunStore};
use sim_hal::SimMachine;
use sim_hal::tinyg_emu::{EmulatorConfig, Fault, TinygEmulator};

struct Rig {
    machine: SimMachine,
    emu: TinygEmulator,
    handle: machine::DeviceHandle,
    runs: Arc<RunStore>,
    _dir: tempfile::TempDir,
}

async fn rig() -> Rig {
    let mut config = Config::default();
    config.sim.time_scale = 5.0;
    let dir = tempfile::tempdir().unwrap();
    let machine = SimMachine::new(config.machine_spec(), config.sim.clone());
    let emu = machine
        .tinyg_emulator(EmulatorConfig::new(dir.path().join("tinyg")))
        .unwrap();
    let driver = TinyG::start(
        TinygSettings::new(emu.path(), config.axis_limits()),
        machine.clock(),
    );
    driver.wait_connected(Duration::from_secs(5)).await.unwrap();
    let runs = Arc::new(RunStore::open(&dir.path().join("data")).unwrap());
    let devices = Devices {
        stepper: driver,
        piezo: machine.piezo(),
        bridges: machine.bridges(),
        platform: machine.platform(),
        gauge: None,
        clock: machine.clock(),
    };
    let blade = recoater::blade::Blade::load(&config, dir.path()).unwrap();
    let (handle, _join) = machine::spawn(devices, Arc::new(config), Arc::clone(&runs), blade);
    Rig {
        machine,
        emu,
        handle,
        runs,
        _dir: dir,
    }
}

fn params(v: f64) -> RecoatParams {
    RecoatParams {
        velocity_mm_s: v,
        layer_um: 50.0,
        travel_mm: 310.0,
        blade_height_um: 30.0,
    }
}

async fn wait_final(r: &Rig, id: u64) -> recoater::runs::RunRecord {
    let t0 = Instant::now();
    loop {
        let rec = r.runs.get(id).unwrap();
        if rec.state.is_final() {
            return rec;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{rec:?}");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_link_dropped_mid_recoat_ends_the_run_disconnected_and_safe() {
    let r = rig().await;
    let id = r.handle.recoat(params(20.0)).await.unwrap();
    let mut w = r.handle.watch();
    w.wait_for(|s| s.phase == Some(Phase::Pass) && s.stepper.is_some_and(|a| a.position_mm > 30.0))
        .await
        .unwrap();
    assert!(r.machine.probe().piezo.left_v > 1.0);
    let t0 = Instant::now();
    r.emu.inject(Fault::DropLink {
        down_for: Duration::from_millis(300),
    });
    let rec = wait_final(&r, id).await;
    assert!(
        t0.elapsed() < Duration::from_secs(1),
        "took {:?}",
        t0.elapsed()
    );
    assert_eq!(rec.state, RunState::Disconnected, "{rec:?}");
    assert_eq!(r.machine.probe().piezo, PiezoVolts::SAFE, "blade up");
    let trace = std::fs::read_to_string(r.runs.trace_path(id)).unwrap();
    assert!(trace.lines().count() > 100, "trace kept");

    // The driver reconnects by itself; the axis does not move until told.
    let t1 = Instant::now();
    w.wait_for(|s| s.link == Some(hal::stepper::LinkState::Idle))
        .await
        .unwrap();
    assert!(t1.elapsed() < Duration::from_secs(5));
    let clock = r.machine.clock();
    clock.sleep(Duration::from_millis(500)).await;
    let a = r.machine.probe();
    clock.sleep(Duration::from_millis(500)).await;
    let b = r.machine.probe();
    assert_eq!(a.x_mm, b.x_mm, "no motion after reconnect");
    assert_eq!(b.velocity_mm_s, 0.0);
    assert!(b.x_mm > 30.0 && b.x_mm < 310.0);

    // A new command works.
    let id2 = r.handle.recoat(params(150.0)).await.unwrap();
    assert_eq!(wait_final(&r, id2).await.state, RunState::Completed);
    assert_eq!(
        r.emu
            .stats()
            .dropped_bytes
            .load(std::sync::atomic::Ordering::Relaxed),
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_alarm_ends_the_run_and_blocks_recoats_until_cleared() {
    let r = rig().await;
    let id = r.handle.recoat(params(50.0)).await.unwrap();
    let mut w = r.handle.watch();
    w.wait_for(|s| s.phase == Some(Phase::Pass)).await.unwrap();
    r.emu.inject(Fault::Alarm("Limit switch hit".into()));
    let rec = wait_final(&r, id).await;
    assert_eq!(rec.state, RunState::Fault, "{rec:?}");
    assert_eq!(r.machine.probe().piezo, PiezoVolts::SAFE);
    w.wait_for(|s| s.state == machine::DaemonState::Idle)
        .await
        .unwrap();
    let e = r.handle.recoat(params(50.0)).await.unwrap_err();
    assert!(matches!(e, StartError::Alarm(_)), "{e:?}");
    r.handle.clear_alarm().await.unwrap();
    w.wait_for(|s| s.link == Some(hal::stepper::LinkState::Idle))
        .await
        .unwrap();
    let id2 = r.handle.recoat(params(150.0)).await.unwrap();
    assert_eq!(wait_final(&r, id2).await.state, RunState::Completed);
}
