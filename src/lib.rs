//! The recoater daemon: configuration, the device task that owns the
//! machine, run records and traces, and the REST API.
#![warn(missing_docs)]

pub mod acquisition;
pub mod auth;
pub mod blade;
pub mod calseq;
pub mod cli;
pub mod config;
pub mod crosscheck;
pub mod dashboard;
pub mod discrepancy;
pub mod force;
pub mod fsutil;
pub mod http;
pub mod jobs;
pub mod liggghts;
pub mod machine;
pub mod metrics;
pub mod monitor;
pub mod plot;
pub mod positioner;
pub mod recoat;
pub mod repose_fit;
pub mod runs;
pub mod study;
pub mod trace;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use config::{Backend, Config};
use machine::Devices;
use runs::RunStore;

/// Longest wait for the device task to reach the safe state at shutdown.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Why the daemon could not start or ended badly.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The configured backend cannot be used.
    #[error("{0}")]
    Backend(String),
    /// The run store could not be opened.
    #[error(transparent)]
    Store(#[from] runs::StoreError),
    /// The HTTP server failed.
    #[error("http server: {0}")]
    Http(std::io::Error),
    /// The device task ended unexpectedly.
    #[error("the device task ended unexpectedly ({0}); the outputs were set to the safe state")]
    DeviceTask(String),
}

/// The simulation settings with the DEM cache directory resolved: by
/// default `data_dir/dem-cache`, a relative one under `data_dir`.
fn sim_params(config: &Config) -> sim_hal::SimParams {
    let mut p = config.sim.clone();
    let data_dir = &config.daemon.data_dir;
    let cache = &mut p.powder.dem.cache_dir;
    *cache = Some(match cache.take() {
        None => data_dir.join("dem-cache"),
        Some(d) if d.is_relative() => data_dir.join(d),
        Some(d) => d,
    });
    p
}

fn spawn_devices<S: hal::stepper::Stepper + 'static>(
    stepper: S,
    m: &sim_hal::SimMachine,
    config: Arc<Config>,
    runs: Arc<RunStore>,
    blade: blade::Blade,
) -> (machine::DeviceHandle, tokio::task::JoinHandle<()>) {
    let devices = Devices {
        stepper,
        piezo: m.piezo(),
        bridges: m.bridges(),
        platform: m.platform(),
        gauge: Some(Box::new(m.gauge(0.15))),
        clock: m.clock(),
    };
    machine::spawn(devices, config, runs, blade)
}

/// The real machine's devices: the NI-DAQmx library first (so a machine
/// without it says so before anything else), then the piezo outputs at
/// 0 V, the bridge task, and the TinyG. Returns the devices and, for the
/// log, the TinyG port and the DAQmx library path.
async fn hardware_devices(
    config: &Config,
) -> Result<
    (
        Devices<
            hal::tinyg::TinyG,
            hal::daqmx::DaqmxPiezo,
            hal::daqmx::DaqmxBridges,
            hal::platform::ExternalPlatform,
        >,
        (String, String),
    ),
    ServeError,
> {
    let (Some(daq), Some(tinyg)) = (&config.daq, &config.tinyg) else {
        return Err(ServeError::Backend(
            "the hardware backend needs [daq] and [tinyg] sections".into(),
        ));
    };
    let clock = hal::Clock::real();
    let daq_error = |e: hal::daqmx::DaqmxError| ServeError::Backend(format!("NI DAQ: {e}"));
    let lib = hal::daqmx::Daqmx::load(daq.library.as_deref()).map_err(daq_error)?;
    let piezo =
        hal::daqmx::DaqmxPiezo::open(&lib, &daq.piezo_channels(), config.piezo_limits(), clock)
            .map_err(daq_error)?;
    let bridges =
        hal::daqmx::DaqmxBridges::open(&lib, daq.bridge_settings(config.sample_rate()), clock)
            .map_err(daq_error)?;
    let settings = tinyg.settings(config.axis_limits());
    let driver = hal::tinyg::TinyG::start(settings, clock);
    driver
        .wait_connected(Duration::from_secs(5))
        .await
        .map_err(|e| ServeError::Backend(format!("TinyG on {}: {e}", tinyg.port)))?;
    let devices = Devices {
        stepper: driver,
        piezo,
        bridges,
        platform: hal::platform::ExternalPlatform::default(),
        gauge: None,
        clock,
    };
    Ok((devices, (tinyg.port.clone(), lib.path().to_string())))
}

/// Runs the daemon on `listener` until `shutdown` completes: on shutdown the
/// device task goes to the safe state first, then the HTTP server stops.
///
/// # Errors
/// [`ServeError`].
pub async fn serve(
    config: Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    serve_with(config, listener, shutdown, |_| {}).await
}

/// [`serve`], calling `ready` with the bound address once the daemon can
/// answer: the run store open, the devices up, the job queue running
/// (`recoater serve` prints its "listening on" line there).
///
/// # Errors
/// [`ServeError`].
pub async fn serve_with(
    mut config: Config,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    ready: impl FnOnce(std::net::SocketAddr) + Send,
) -> Result<(), ServeError> {
    let local = listener.local_addr().map_err(ServeError::Http)?;
    // The `Host` rule needs the port actually bound (0 picks one).
    config.daemon.port = local.port();
    let limits = http::server::Limits::from_config(&config.daemon);
    let config = Arc::new(config);
    // Refuse a calibration file that cannot be used before anything starts.
    force::ForceModel::from_config(&config.calibration)
        .map_err(|e| ServeError::Backend(e.to_string()))?;
    let runs = Arc::new(RunStore::open(&config.daemon.data_dir)?);
    let blade = blade::Blade::load(&config, &config.daemon.data_dir)
        .map_err(|e| ServeError::Backend(e.to_string()))?;
    let max_level_um = blade.model().max_level_um();
    let positioner = Arc::new(blade.model().clone());
    if config.recoat.blade_height_um > max_level_um {
        return Err(ServeError::Backend(format!(
            "config key `recoat.blade_height_um` = {}: must be in 0..={max_level_um:.1} µm (the positioner model's reach)",
            config.recoat.blade_height_um
        )));
    }
    // Whatever must live as long as the devices (the TinyG emulator).
    let mut _keep_alive: Option<Box<dyn std::any::Any + Send>> = None;
    let sim;
    let (device, mut device_task) = match config.machine.backend {
        Backend::Sim => {
            let m = sim_hal::SimMachine::new(config.machine_spec(), sim_params(&config));
            sim = Some(m.clone());
            match config.sim.stepper {
                sim_hal::SimStepperKind::Model => spawn_devices(
                    m.stepper(),
                    &m,
                    Arc::clone(&config),
                    Arc::clone(&runs),
                    blade,
                ),
                sim_hal::SimStepperKind::Emulator => {
                    let link = config.daemon.data_dir.join("tinyg-emulator");
                    let emu = m
                        .tinyg_emulator(sim_hal::tinyg_emu::EmulatorConfig::new(&link))
                        .map_err(|e| ServeError::Backend(format!("TinyG emulator: {e}")))?;
                    let mut settings = hal::tinyg::TinygSettings::new(&link, config.axis_limits());
                    if let Some(t) = &config.tinyg {
                        settings = t.apply(settings);
                    }
                    let driver = hal::tinyg::TinyG::start(settings, m.clock());
                    driver
                        .wait_connected(Duration::from_secs(5))
                        .await
                        .map_err(|e| ServeError::Backend(format!("TinyG emulator: {e}")))?;
                    _keep_alive = Some(Box::new(emu));
                    spawn_devices(driver, &m, Arc::clone(&config), Arc::clone(&runs), blade)
                }
            }
        }
        Backend::Hardware => {
            sim = None;
            let (devices, tinyg) = hardware_devices(&config).await?;
            tracing::info!(
                daq = %tinyg.1,
                tinyg = %tinyg.0,
                "hardware backend: TinyG and NI-DAQmx devices open"
            );
            machine::spawn(devices, Arc::clone(&config), Arc::clone(&runs), blade)
        }
    };
    let time_scale = match config.machine.backend {
        Backend::Sim => config.sim.time_scale,
        Backend::Hardware => 1.0,
    };
    let jobs = jobs::Jobs::start(Arc::clone(&runs), device.clone(), time_scale, sim.clone())
        .map_err(|e| ServeError::Backend(format!("job queue: {e}")))?;
    let calibration = Arc::new(jobs::calibration::CalibrationDesk::new(
        Arc::clone(&runs),
        device.clone(),
        config.calibration.sequence_file.clone(),
    ));
    let state = http::AppState {
        jobs: jobs.clone(),
        calibration: Arc::clone(&calibration),
        sim,
        device: device.clone(),
        runs,
        config,
        max_level_um,
        positioner,
        discrepancy: Arc::new(tokio::sync::watch::Sender::new(serde_json::Value::Null)),
    };
    let (http_stop, http_stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(http::server::run(
        listener,
        http::app(state),
        limits,
        async {
            let _ = http_stopped.await;
        },
    ));
    tracing::info!("listening on http://{local}");
    ready(local);
    let outcome = tokio::select! {
        _ = shutdown => {
            tracing::info!("shutting down: outputs to the safe state");
            jobs.shutdown();
            calibration.close_at_shutdown().await;
            device.shutdown().await;
            let ended = tokio::time::timeout(SHUTDOWN_GRACE, &mut device_task).await;
            jobs.finish_shutdown().await;
            match ended {
                Ok(Ok(())) => Ok(()),
                Ok(Err(e)) => Err(ServeError::DeviceTask(e.to_string())),
                Err(_) => Err(ServeError::DeviceTask("no safe state within the grace period".into())),
            }
        }
        r = &mut device_task => Err(ServeError::DeviceTask(match r {
            Ok(()) => "it returned".into(),
            Err(e) => e.to_string(),
        })),
    };
    let _ = http_stop.send(());
    match server.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(ServeError::Http(e)),
        Err(e) => return Err(ServeError::Http(std::io::Error::other(e))),
    }
    outcome
}
