//! Collision response measured end to end through the device task: from the
//! first recorded sample that crosses a limit to the feedhold the simulated
//! axis received. Shared by `tests/collision.rs` and `benches/collision.rs`.
#![allow(dead_code)]

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use recoater::acquisition::Sidecar;
use recoater::acquisition::{CollisionCause, CollisionMonitor};
use recoater::blade::Blade;
use recoater::config::Config;
use recoater::machine::{self, DeviceHandle, Devices};
use recoater::recoat::RecoatParams;
use recoater::runs::{RunState, RunStore};
use sim_hal::SimMachine;

/// `(t_s, fx_n, fz_n)` of every row of a trace file.
pub fn read_trace_forces(path: &Path) -> Vec<(f64, f64, f64)> {
    let text = std::fs::read_to_string(path).expect("trace readable");
    text.lines()
        .skip(1)
        .map(|line| {
            let mut cols = line.split(',').map(|c| c.parse::<f64>().expect("number"));
            let t = cols.next().expect("t_s");
            let _x = cols.next();
            let fx = cols.next().expect("fx_n");
            let fz = cols.next().expect("fz_n");
            (t, fx, fz)
        })
        .collect()
}

/// One collision run.
#[derive(Debug, Clone, Copy)]
pub struct RunLatency {
    pub id: u64,
    /// Device time of the first sample over a limit (the centre of its
    /// averaging group), s.
    pub crossing_s: f64,
    /// The limit it crossed.
    pub cause: CollisionCause,
    /// Device time at which the axis went into feedhold, s.
    pub feedhold_s: f64,
    /// End of the bridge block holding the crossing sample, device s
    /// (only with raw recording on).
    pub block_end_s: Option<f64>,
    /// Time this process's threads spent runnable but waiting for a CPU
    /// during the run, s.
    pub runqueue_wait_s: f64,
    /// Time some task of the whole machine waited for a CPU during the
    /// run, s (Linux pressure stall information; `None` without it).
    pub cpu_pressure_s: Option<f64>,
}

impl RunLatency {
    /// Crossing sample to feedhold, s.
    pub fn latency_s(&self) -> f64 {
        self.feedhold_s - self.crossing_s
    }
}

/// A device task on a simulated machine with a part standing proud of the
/// bed near home, so that every recoat ends in a collision soon after it
/// starts.
pub struct CollisionRig {
    pub config: Config,
    pub machine: SimMachine,
    pub runs: Arc<RunStore>,
    pub handle: DeviceHandle,
    pub params: RecoatParams,
    _dir: tempfile::TempDir,
}

impl CollisionRig {
    /// Default configuration with the obstacle at `obstacle_x_mm`, the
    /// simulated clock at `time_scale`, raw recording on or off. Call from
    /// inside a tokio runtime.
    pub fn start(obstacle_x_mm: f64, time_scale: f64, raw: bool) -> Self {
        let mut config = Config::default();
        config.sim.time_scale = time_scale;
        config.sim.powder.obstacle_x_mm = Some(obstacle_x_mm);
        config.recording.raw = raw;
        let machine = SimMachine::new(config.machine_spec(), config.sim.clone());
        let dir = tempfile::tempdir().expect("tempdir");
        let runs = Arc::new(RunStore::open(dir.path()).expect("run store"));
        let blade = Blade::load(&config, dir.path()).expect("positioner model");
        let devices = Devices {
            stepper: machine.stepper(),
            piezo: machine.piezo(),
            bridges: machine.bridges(),
            platform: machine.platform(),
            gauge: None,
            clock: machine.clock(),
        };
        let (handle, _join) =
            machine::spawn(devices, Arc::new(config.clone()), Arc::clone(&runs), blade);
        Self {
            config,
            machine,
            runs,
            handle,
            params: RecoatParams {
                velocity_mm_s: 50.0,
                layer_um: 50.0,
                travel_mm: 310.0,
                blade_height_um: 30.0,
            },
            _dir: dir,
        }
    }

    /// Runs one recoat into the obstacle and measures it.
    ///
    /// # Errors
    /// A message if the run did not end in a collision or left nothing to
    /// measure.
    pub async fn run_once(&self) -> Result<RunLatency, String> {
        let (wait0, pressure0) = (runqueue_wait_s(), cpu_pressure_s());
        let id = self
            .handle
            .recoat(self.params)
            .await
            .map_err(|e| format!("recoat refused: {e}"))?;
        let rec = loop {
            if let Some(r) = self.runs.get(id).filter(|r| r.state.is_final()) {
                break r;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        };
        let (wait1, pressure1) = (runqueue_wait_s(), cpu_pressure_s());
        if rec.state != RunState::Collision {
            return Err(format!("run {id} ended {:?}: {:?}", rec.state, rec.message));
        }
        let run_dir = self.runs.run_dir(id);
        let sidecar: Sidecar = serde_json::from_str(
            &std::fs::read_to_string(run_dir.join("trace.json")).map_err(|e| e.to_string())?,
        )
        .map_err(|e| e.to_string())?;
        // The device task's own monitor, run over the recorded trace.
        let mut monitor = CollisionMonitor::new(&self.config.collision);
        let (crossing_s, cause) = read_trace_forces(&self.runs.trace_path(id))
            .into_iter()
            .find_map(|(t, fx, fz)| {
                let t = t + sidecar.t0_device_s;
                monitor.check(t, fx, fz).map(|c| (t, c.cause))
            })
            .ok_or_else(|| format!("run {id}: no trace sample crosses a limit"))?;
        let feedhold_s = self
            .machine
            .probe()
            .last_feedhold_s
            .filter(|&t| t > sidecar.t0_device_s)
            .ok_or_else(|| format!("run {id}: the axis received no feedhold during the pass"))?;
        let block_end_s = sidecar.raw_file.as_ref().and_then(|f| {
            let blocks = recoater::acquisition::read_raw(&run_dir.join(f)).ok()?;
            blocks.iter().find_map(|(_, t0, dt, _, samples)| {
                let end = t0 + dt * samples.len() as f64;
                (*t0 <= crossing_s && crossing_s < end).then_some(end)
            })
        });
        Ok(RunLatency {
            id,
            crossing_s,
            cause,
            feedhold_s,
            block_end_s,
            runqueue_wait_s: wait1 - wait0,
            cpu_pressure_s: pressure0.zip(pressure1).map(|(a, b)| b - a),
        })
    }
}

/// Time this process's threads have spent runnable, waiting for a CPU, s:
/// the sum of the second field of `/proc/self/task/*/schedstat` (threads
/// that have ended are not counted).
pub fn runqueue_wait_s() -> f64 {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return 0.0;
    };
    tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().nth(1)?.parse::<f64>().ok())
        .sum::<f64>()
        * 1e-9
}

/// Time some task of the machine has waited for a CPU since boot, s
/// (`some total` of `/proc/pressure/cpu`); `None` without pressure stall
/// information.
pub fn cpu_pressure_s() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/pressure/cpu").ok()?;
    let some = text.lines().find(|l| l.starts_with("some"))?;
    let total = some
        .split_whitespace()
        .find_map(|f| f.strip_prefix("total="))?;
    Some(total.parse::<f64>().ok()? * 1e-6)
}

/// The `q`-quantile of `v` by the nearest-rank method (`q = 1` is the
/// largest value).
pub fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = ((q * s.len() as f64).ceil() as usize).clamp(1, s.len());
    s[rank - 1]
}
