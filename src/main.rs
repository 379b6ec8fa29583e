//! `recoater`: the daemon and its command line.

use std::io::{IsTerminal, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use recoater::config::Config;

#[derive(Parser)]
#[command(
    name = "recoater",
    version,
    about = "Control daemon for an instrumented powder recoater"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the daemon: the device task and the REST API.
    Serve {
        /// Configuration file.
        #[arg(long, default_value = "config/default.toml")]
        config: PathBuf,
        /// Override `daemon.port` (0 picks a free port).
        #[arg(long)]
        port: Option<u16>,
        /// Override `daemon.data_dir`.
        #[arg(long)]
        data_dir: Option<PathBuf>,
        /// Override `sim.time_scale`.
        #[arg(long)]
        time_scale: Option<f64>,
        /// Override `sim.stepper`: `model` or `emulator` (the TinyG driver
        /// talking to an emulated board over a pseudo-terminal).
        #[arg(long, value_parser = ["model", "emulator"])]
        sim_stepper: Option<String>,
    },
    /// Check a configuration file and exit.
    CheckConfig {
        /// Configuration file.
        file: PathBuf,
    },
}

fn load(path: &std::path::Path) -> Result<Config, String> {
    Config::load(path).map_err(|e| e.to_string())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

async fn serve(
    config: PathBuf,
    port: Option<u16>,
    data_dir: Option<PathBuf>,
    time_scale: Option<f64>,
    sim_stepper: Option<String>,
) -> Result<(), String> {
    let mut cfg = load(&config)?;
    if let Some(p) = port {
        cfg.daemon.port = p;
    }
    if let Some(d) = data_dir {
        cfg.daemon.data_dir = d;
    }
    if let Some(t) = time_scale {
        cfg.sim.time_scale = t;
    }
    match sim_stepper.as_deref() {
        Some("emulator") => cfg.sim.stepper = sim_hal::SimStepperKind::Emulator,
        Some(_) => cfg.sim.stepper = sim_hal::SimStepperKind::Model,
        None => {}
    }
    cfg.validate().map_err(|e| e.to_string())?;
    let addr = SocketAddr::new(cfg.daemon.listen, cfg.daemon.port);
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| format!("cannot listen on {addr}: {e}"))?;
    let local = listener.local_addr().map_err(|e| e.to_string())?;
    // Scripts and tests read the bound address from this line.
    println!("recoater listening on http://{local}");
    let _ = std::io::stdout().flush();
    recoater::serve(cfg, listener, shutdown_signal())
        .await
        .map_err(|e| e.to_string())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Cmd::CheckConfig { file } => load(&file).map(|c| {
            println!("{}: ok (backend {:?})", file.display(), c.machine.backend);
        }),
        Cmd::Serve {
            config,
            port,
            data_dir,
            time_scale,
            sim_stepper,
        } => tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())
            .and_then(|rt| rt.block_on(serve(config, port, data_dir, time_scale, sim_stepper))),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("recoater: {e}");
            ExitCode::FAILURE
        }
    }
}
