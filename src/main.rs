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
    /// Log as JSON lines (one object per event) instead of text.
    #[arg(long, global = true)]
    log_json: bool,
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
        /// Override `sim.powder.dem.cache_dir`: where DEM windows are
        /// cached (one directory can serve several data directories).
        #[arg(long, env = "RECOATER_DEM_CACHE")]
        dem_cache: Option<PathBuf>,
    },
    /// Check a configuration file and exit.
    CheckConfig {
        /// Configuration file.
        file: PathBuf,
    },
    /// Identify, plan with and inspect the blade positioner's model.
    Positioner {
        #[command(subcommand)]
        command: PosCmd,
    },
    /// Fit and apply the strain-bridge force calibration.
    Force {
        #[command(subcommand)]
        command: ForceCmd,
    },
    /// Run the embedded DEM powder model: spread a layer, or measure an
    /// angle of repose (defaults: the calibrated medium powder).
    Dem {
        #[command(subcommand)]
        command: recoater::dem_cli::DemCmd,
    },
    /// Find where measured runs and the project's model disagree, name the
    /// missing effect, fit it and show the held-out gap shrink
    /// (docs/discrepancy.md).
    Discrepancy {
        /// Directory holding `dataset.json` and the run files.
        dataset: PathBuf,
        /// Directory for report.json, report.md and fit.svg.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the permutation test and the bootstrap.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Make API tokens and their hashes for `[[auth.tokens]]`.
    Token {
        #[command(subcommand)]
        command: TokenCmd,
    },
    /// Talk to a running daemon.
    Ctl {
        /// The daemon.
        #[arg(long, env = "RECOATER_URL", default_value = "http://127.0.0.1:8470")]
        url: String,
        /// API token, if the daemon needs one.
        #[arg(long, env = "RECOATER_TOKEN", hide_env_values = true)]
        token: Option<String>,
        #[command(subcommand)]
        command: CtlCmd,
    },
}

#[derive(Subcommand)]
enum CtlCmd {
    /// The machine's state in one line.
    Status,
    /// Start a recoat and follow it to its end.
    Recoat {
        /// Blade velocity, mm/s.
        #[arg(long)]
        velocity: f64,
        /// Layer thickness, µm.
        #[arg(long)]
        layer: f64,
        /// Pass length, mm (default: the configured travel).
        #[arg(long)]
        travel: Option<f64>,
        /// Blade height, µm down (default: the configured one).
        #[arg(long)]
        blade_height: Option<f64>,
        /// Queue behind running jobs instead of being refused.
        #[arg(long)]
        queue: bool,
        /// Return once it is accepted.
        #[arg(long)]
        no_wait: bool,
    },
    /// Recent runs.
    Runs {
        /// Only this kind (`recoat`, `print_layer`, …).
        #[arg(long)]
        kind: Option<String>,
        /// Only this state.
        #[arg(long)]
        status: Option<String>,
        /// How many.
        #[arg(long, default_value_t = 20)]
        limit: usize,
        /// The next page (from the previous listing).
        #[arg(long)]
        cursor: Option<String>,
    },
    /// Download a run's trace.
    Trace {
        /// Run id.
        id: u64,
        /// Where to write it.
        #[arg(long)]
        out: PathBuf,
    },
    /// Stop everything: the safe state.
    Stop,
    /// Run the weight calibration sequence with prompts on this terminal.
    Calibrate {
        /// A sequence file (default: the daemon's `calibration.sequence_file`).
        file: Option<PathBuf>,
    },
    /// Run a sequence file on the daemon, with its prompts on this terminal.
    Sequence {
        /// The sequence file (TOML; see config/sequences/).
        file: PathBuf,
    },
    /// Run the discrepancy workflow in the daemon on a dataset directory
    /// or on stored runs (`POST /api/v1/discrepancy`).
    Discrepancy {
        /// Directory holding `dataset.json` and the run files.
        #[arg(required_unless_present = "runs")]
        dataset: Option<PathBuf>,
        /// Ids of stored runs instead, in time order (`--runs 3,4,7`):
        /// identification sweeps, or calibration sessions and sequences.
        #[arg(long, value_delimiter = ',', conflicts_with = "dataset")]
        runs: Vec<u64>,
        /// Also write report.json here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Seed of the permutation test and the bootstrap.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print the live stream.
    Watch {
        /// Stop after this many messages.
        #[arg(long)]
        count: Option<usize>,
    },
}

fn ctl_cmd(url: &str, token: Option<String>, c: CtlCmd) -> Result<String, (u8, String)> {
    use recoater::ctl;
    if let CtlCmd::Watch { count } = c {
        return ctl::watch(url, token.as_deref(), count);
    }
    let client = ctl::Client::new(url, token)?;
    match c {
        CtlCmd::Status => ctl::status(&client),
        CtlCmd::Recoat {
            velocity,
            layer,
            travel,
            blade_height,
            queue,
            no_wait,
        } => {
            let mut body =
                serde_json::json!({"velocity_mm_s": velocity, "layer_um": layer, "queue": queue});
            if let Some(t) = travel {
                body["travel_mm"] = t.into();
            }
            if let Some(h) = blade_height {
                body["blade_height_um"] = h.into();
            }
            ctl::recoat(&client, &body, !no_wait)
        }
        CtlCmd::Runs {
            kind,
            status,
            limit,
            cursor,
        } => {
            let mut q = format!("limit={limit}");
            for (k, v) in [("kind", kind), ("status", status), ("cursor", cursor)] {
                if let Some(v) = v {
                    q += &format!("&{k}={v}");
                }
            }
            ctl::runs(&client, &q)
        }
        CtlCmd::Trace { id, out } => ctl::trace(&client, id, &out),
        CtlCmd::Stop => ctl::stop(&client),
        CtlCmd::Calibrate { file } => ctl::calibrate(&client, file.as_deref()),
        CtlCmd::Sequence { file } => ctl::sequence(&client, &file),
        CtlCmd::Discrepancy {
            dataset,
            runs,
            out,
            seed,
        } => {
            let input = match &dataset {
                Some(d) => ctl::DiscrepancyInput::Dataset(d),
                None => ctl::DiscrepancyInput::Runs(&runs),
            };
            ctl::discrepancy(&client, input, out.as_deref(), seed)
        }
        CtlCmd::Watch { .. } => unreachable!("handled above"),
    }
}

#[derive(Subcommand)]
enum TokenCmd {
    /// A new random token, with the configuration entry that accepts it.
    New {
        /// Who will hold it.
        #[arg(long)]
        name: String,
        /// `viewer` (read, stream, stop) or `operator` (everything).
        #[arg(long, value_parser = ["viewer", "operator"])]
        role: String,
    },
    /// The SHA-256 of a token read from standard input.
    Hash,
}

fn token_cmd(c: &TokenCmd) -> Result<String, String> {
    match c {
        TokenCmd::New { name, role } => {
            let token = recoater::auth::new_token();
            let hash = recoater::auth::hash_token(&token);
            Ok(format!(
                "token (give it to {name}; it is not stored anywhere): {token}\n\n\
                 [[auth.tokens]]\nname = {name:?}\nrole = \"{role}\"\nsha256 = \"{hash}\""
            ))
        }
        TokenCmd::Hash => {
            let mut line = String::new();
            std::io::stdin()
                .read_line(&mut line)
                .map_err(|e| format!("standard input: {e}"))?;
            if line.trim().is_empty() {
                return Err("no token on standard input".into());
            }
            Ok(recoater::auth::hash_token(&line))
        }
    }
}

#[derive(Subcommand)]
enum ForceCmd {
    /// Fit a calibration to weight readings.
    Fit {
        /// Calibration sessions (`t_s,mass_g,axis,position,normal_left_uv,…`).
        #[arg(required = true)]
        cal: Vec<PathBuf>,
        /// Calibration file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Convert bridge signals to forces and load position.
    Apply {
        /// Calibration file.
        #[arg(long)]
        cal: PathBuf,
        /// Bridge signals (the four `*_uv` columns; others are ignored).
        input: PathBuf,
        /// Forces file to write (`fx_n,fz_n,position`).
        #[arg(long)]
        out: PathBuf,
    },
}

fn force_cmd(cmd: &ForceCmd) -> Result<String, (u8, String)> {
    use recoater::force::{Calibration, files};
    match cmd {
        ForceCmd::Fit { cal, out } => {
            let mut points = Vec::new();
            for f in cal {
                points.extend(files::read_cal(f).map_err(|e| (2, e.to_string()))?);
            }
            let sources = cal.iter().map(|p| p.display().to_string()).collect();
            let c = Calibration::fit(&points, sources).map_err(|e| (2, e.to_string()))?;
            let json = serde_json::to_string_pretty(&c).expect("calibrations serialize");
            recoater::fsutil::write_atomic(out, json.as_bytes()).map_err(|e| (1, e.to_string()))?;
            Ok(format!(
                "calibration {}: condition number {:.1}; residual RMS {:.3} % of full scale (worst bridge)",
                c.id,
                c.condition,
                c.rows.iter().map(|r| r.rms_pct_fs).fold(0.0f64, f64::max)
            ))
        }
        ForceCmd::Apply { cal, input, out } => {
            let text =
                std::fs::read_to_string(cal).map_err(|e| (2, format!("{}: {e}", cal.display())))?;
            let c: Calibration = serde_json::from_str(&text).map_err(|e| {
                (
                    2,
                    format!(
                        "{}:{}: column {}: not a calibration: {e}",
                        cal.display(),
                        e.line(),
                        e.column()
                    ),
                )
            })?;
            let n = files::apply(&c, input, out).map_err(|e| (2, e.to_string()))?;
            Ok(format!("{n} rows converted with calibration {}", c.id))
        }
    }
}

#[derive(Subcommand)]
enum PosCmd {
    /// Fit a model to sweeps (in time order, starting from the wiped state).
    Fit {
        /// Sweep files (`t_s,daq_v,left_um,right_um` or with `left_v,right_v`).
        #[arg(required = true)]
        sweeps: Vec<PathBuf>,
        /// Model file to write.
        #[arg(long)]
        out: PathBuf,
    },
    /// Plan DAQ voltages for target heights, continuing from the model's state.
    Plan {
        /// Model file.
        #[arg(long)]
        model: PathBuf,
        /// Targets (`target_um`, or `left_um,right_um`).
        #[arg(long)]
        targets: PathBuf,
        /// Plan file to write (`target_index,left_v,right_v`).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write an identification sweep of the simulated blade.
    Simulate {
        /// Sweep file to write.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random reversals and the sensor noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Plot a measured sweep (left side) with the model over it, as SVG.
    Plot {
        /// Model file.
        #[arg(long)]
        model: PathBuf,
        /// Sweep file.
        #[arg(long)]
        sweep: PathBuf,
        /// SVG file to write.
        #[arg(long)]
        out: PathBuf,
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
    dem_cache: Option<PathBuf>,
) -> Result<(), String> {
    let mut cfg = load(&config)?;
    if let Some(d) = dem_cache {
        cfg.sim.powder.dem.cache_dir = Some(d);
    }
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

/// Prints a command's message (stdout, if any) or error (stderr) and gives
/// its exit code.
fn finish(r: Result<String, (u8, String)>) -> ExitCode {
    match r {
        Ok(msg) => {
            if !msg.is_empty() {
                println!("{msg}");
            }
            ExitCode::SUCCESS
        }
        Err((code, msg)) => {
            eprintln!("recoater: {msg}");
            ExitCode::from(code)
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if cli.log_json {
        logs.json().init();
    } else {
        logs.with_ansi(std::io::stderr().is_terminal()).init();
    }
    if let Cmd::Positioner { command } = &cli.command {
        use recoater::positioner::cli;
        let r = match command {
            PosCmd::Fit { sweeps, out } => cli::fit_cmd(sweeps, out),
            PosCmd::Plan {
                model,
                targets,
                out,
            } => cli::plan_cmd(model, targets, out),
            PosCmd::Simulate { out, seed } => cli::simulate_cmd(out, *seed),
            PosCmd::Plot { model, sweep, out } => cli::plot_cmd(model, sweep, out),
        };
        return finish(r.map_err(|f| (f.code, f.message)));
    }
    if let Cmd::Force { command } = &cli.command {
        return finish(force_cmd(command));
    }
    if let Cmd::Dem { command } = &cli.command {
        return finish(recoater::dem_cli::run(command).map_err(|f| (f.code, f.message)));
    }
    if let Cmd::Discrepancy { dataset, out, seed } = &cli.command {
        return finish(
            recoater::discrepancy::run_cmd(dataset, out, *seed).map_err(|f| (f.code, f.message)),
        );
    }
    if let Cmd::Token { command } = &cli.command {
        return finish(token_cmd(command).map_err(|m| (2, m)));
    }
    if let Cmd::Ctl {
        url,
        token,
        command,
    } = cli.command
    {
        return finish(ctl_cmd(&url, token, command));
    }
    let result = match cli.command {
        Cmd::Positioner { .. }
        | Cmd::Force { .. }
        | Cmd::Dem { .. }
        | Cmd::Discrepancy { .. }
        | Cmd::Token { .. }
        | Cmd::Ctl { .. } => {
            unreachable!("handled above")
        }
        Cmd::CheckConfig { file } => load(&file).map(|c| {
            println!("{}: ok (backend {:?})", file.display(), c.machine.backend);
        }),
        Cmd::Serve {
            config,
            port,
            data_dir,
            time_scale,
            sim_stepper,
            dem_cache,
        } => tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .build()
            .map_err(|e| e.to_string())
            .and_then(|rt| {
                rt.block_on(serve(
                    config,
                    port,
                    data_dir,
                    time_scale,
                    sim_stepper,
                    dem_cache,
                ))
            }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("recoater: {e}");
            ExitCode::FAILURE
        }
    }
}
