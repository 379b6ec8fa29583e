//! `recoater ctl …`: the commands that talk to a running daemon over its
//! REST API (the client itself is [`super::client`]).

use std::path::PathBuf;

use clap::Subcommand;

use super::Failure;

/// The `ctl` subcommands.
#[derive(Subcommand)]
pub enum CtlCmd {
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
    /// A print's layers with the layer monitor's verdicts, one per line.
    Layers {
        /// Print id.
        print_id: u64,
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

/// Runs `recoater ctl …` against the daemon at `url`.
///
/// # Errors
/// A [`Failure`] with the exit code [`super::client`] gives.
pub fn run(url: &str, token: Option<String>, c: CtlCmd) -> Result<String, Failure> {
    run_inner(url, token, c).map_err(|(code, message)| Failure { code, message })
}

fn run_inner(url: &str, token: Option<String>, c: CtlCmd) -> Result<String, (u8, String)> {
    use super::client as ctl;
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
        CtlCmd::Layers { print_id } => ctl::layers(&client, print_id),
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
