//! `recoater positioner …`: fit, plan, simulate and plot.
//! Errors carry the exit code: 2 for bad input files or targets, 1 for
//! anything else.

use std::path::{Path, PathBuf};

use clap::Subcommand;

use super::{Failure, bad as bad_input, other};
use crate::positioner::files::{self, SweepRow};
use crate::positioner::{PositionerModel, SideVolts, eval, fit};

/// The `positioner` subcommands.
#[derive(Subcommand)]
pub enum PosCmd {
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

/// Runs `recoater positioner …`.
///
/// # Errors
/// A [`Failure`]: 2 for bad input files or targets, 1 for anything else.
pub fn run(cmd: &PosCmd) -> Result<String, Failure> {
    match cmd {
        PosCmd::Fit { sweeps, out } => fit_cmd(sweeps, out),
        PosCmd::Plan {
            model,
            targets,
            out,
        } => plan_cmd(model, targets, out),
        PosCmd::Simulate { out, seed } => simulate_cmd(out, *seed),
        PosCmd::Plot { model, sweep, out } => plot_cmd(model, sweep, out),
    }
}

/// Reads a model file; exit code 2 when it cannot be used.
fn load_model(path: &Path) -> Result<PositionerModel, Failure> {
    files::read_model(path).map_err(bad_input)
}

/// `fit SWEEP… --out MODEL.json`.
///
/// # Errors
/// Exit code 2 for malformed sweeps.
fn fit_cmd(sweeps: &[PathBuf], out: &Path) -> Result<String, Failure> {
    let mut rows: Vec<SweepRow> = Vec::new();
    for s in sweeps {
        rows.extend(files::read_sweep(s).map_err(bad_input)?);
    }
    let model = eval::fit_model(&rows, fit::DEFAULT_GRID);
    let json = serde_json::to_string_pretty(&model).expect("models serialize");
    crate::fsutil::write_atomic(out, json.as_bytes()).map_err(other)?;
    Ok(format!(
        "model {}: {} samples; left RMS {:.3} µm max {:.3} µm; right RMS {:.3} µm max {:.3} µm",
        model.id,
        rows.len(),
        model.fit_left.rms_um,
        model.fit_left.max_um,
        model.fit_right.rms_um,
        model.fit_right.max_um
    ))
}

/// `plan --model MODEL.json --targets TARGETS.csv --out PLAN.csv`.
///
/// # Errors
/// Exit code 2 for malformed files and unreachable targets; no plan is
/// written then.
fn plan_cmd(model: &Path, targets: &Path, out: &Path) -> Result<String, Failure> {
    let mut m = load_model(model)?;
    let ts = files::read_targets(targets).map_err(bad_input)?;
    let mut rows: Vec<(usize, SideVolts)> = Vec::with_capacity(ts.len());
    for (i, (line, l, r)) in ts.iter().enumerate() {
        let v = m
            .plan(*l, *r)
            .map_err(|e| bad_input(format!("{}:{line}: {e}", targets.display())))?;
        rows.push((i, v));
    }
    files::write_plan(out, &rows).map_err(|e| other(format!("{}: {e}", out.display())))?;
    Ok(format!(
        "{} targets planned with model {}",
        rows.len(),
        m.id
    ))
}

/// `simulate --out SWEEP.csv`: an identification sweep of the simulated
/// blade.
///
/// # Errors
/// I/O errors.
fn simulate_cmd(out: &Path, seed: u64) -> Result<String, Failure> {
    let mut bench = eval::SimBench::new(seed);
    let rows = bench.sweep(&eval::identification_sequence(seed));
    files::write_sweep(out, &rows).map_err(|e| other(format!("{}: {e}", out.display())))?;
    Ok(format!("{} rows written to {}", rows.len(), out.display()))
}

/// `plot --model MODEL.json --sweep SWEEP.csv --out PLOT.svg`: the measured
/// left-side loop and the model's prediction over it (the model replays the
/// sweep from the wiped state).
///
/// # Errors
/// Exit code 2 for bad files; 1 when no font is found.
fn plot_cmd(model: &Path, sweep: &Path, out: &Path) -> Result<String, Failure> {
    use plotters::prelude::*;
    let m = load_model(model)?;
    let rows = files::read_sweep(sweep).map_err(bad_input)?;
    crate::plot::register_font().map_err(other)?;
    let mut side = m.left.clone();
    side.wipe();
    let predicted: Vec<(f64, f64)> = rows
        .iter()
        .map(|r| (r.left_v, side.apply(r.left_v)))
        .collect();
    let ymax = rows.iter().map(|r| r.left_um).fold(0.0f64, f64::max) * 1.05;
    let root = SVGBackend::new(out, (900, 600)).into_drawing_area();
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Left blade end: measured sweep and hysteresis model",
                ("sans-serif", 22),
            )
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..10.0, -2.0..ymax)?;
        chart
            .configure_mesh()
            .x_desc("DAQ voltage (V)")
            .y_desc("blade-mount height (µm, down)")
            .draw()?;
        chart
            .draw_series(LineSeries::new(
                rows.iter().map(|r| (r.left_v, r.left_um)),
                &RGBColor(150, 150, 150),
            ))?
            .label("measured (simulated profilometer)")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RGBColor(150, 150, 150)));
        chart
            .draw_series(LineSeries::new(predicted.iter().copied(), &RED))?
            .label(format!("model {}", m.id))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE)
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| other(format!("{}: {e}", out.display())))?;
    Ok(format!("plot written to {}", out.display()))
}
