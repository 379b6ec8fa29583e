//! `recoater force …`: fit the strain-bridge calibration and apply it.
//! Exit codes: 2 for bad input files, 1 when the output cannot be written.

use std::path::PathBuf;

use clap::Subcommand;

use super::{Failure, bad, other};

/// The `force` subcommands.
#[derive(Subcommand)]
pub enum ForceCmd {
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

/// Runs `recoater force …`.
///
/// # Errors
/// A [`Failure`]: 2 for bad input files, 1 when the output cannot be
/// written.
pub fn run(cmd: &ForceCmd) -> Result<String, Failure> {
    use crate::force::{Calibration, files};
    match cmd {
        ForceCmd::Fit { cal, out } => {
            let mut points = Vec::new();
            for f in cal {
                points.extend(files::read_cal(f).map_err(bad)?);
            }
            let sources = cal.iter().map(|p| p.display().to_string()).collect();
            let c = Calibration::fit(&points, sources).map_err(bad)?;
            let json = serde_json::to_string_pretty(&c).expect("calibrations serialize");
            crate::fsutil::write_atomic(out, json.as_bytes()).map_err(other)?;
            Ok(format!(
                "calibration {}: condition number {:.1}; residual RMS {:.3} % of full scale (worst bridge)",
                c.id,
                c.condition,
                c.rows.iter().map(|r| r.rms_pct_fs).fold(0.0f64, f64::max)
            ))
        }
        ForceCmd::Apply { cal, input, out } => {
            let text =
                std::fs::read_to_string(cal).map_err(|e| bad(format!("{}: {e}", cal.display())))?;
            let c: Calibration = serde_json::from_str(&text).map_err(|e| {
                bad(format!(
                    "{}:{}: column {}: not a calibration: {e}",
                    cal.display(),
                    e.line(),
                    e.column()
                ))
            })?;
            let n = files::apply(&c, input, out).map_err(bad)?;
            Ok(format!("{n} rows converted with calibration {}", c.id))
        }
    }
}
