//! The `recoater positioner …` commands: fit, plan, simulate and plot.
//! Errors carry the exit code: 2 for bad input files or targets, 1 for
//! anything else.

use std::path::{Path, PathBuf};

use super::files::{self, SweepRow};
use super::{PositionerModel, SideVolts, eval, fit};

/// A command failure: exit code and message.
pub struct Failure {
    /// Process exit code.
    pub code: u8,
    /// Message for the operator.
    pub message: String,
}

fn bad_input(message: impl ToString) -> Failure {
    Failure {
        code: 2,
        message: message.to_string(),
    }
}

fn other(message: impl ToString) -> Failure {
    Failure {
        code: 1,
        message: message.to_string(),
    }
}

/// Reads a model file.
///
/// # Errors
/// Exit code 2 if it cannot be read or parsed.
pub fn load_model(path: &Path) -> Result<PositionerModel, Failure> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| bad_input(format!("{}: cannot read: {e}", path.display())))?;
    let m: PositionerModel = serde_json::from_str(&text).map_err(|e| {
        bad_input(format!(
            "{}:{}: column {}: not a positioner model: {e}",
            path.display(),
            e.line(),
            e.column()
        ))
    })?;
    for side in [&m.left, &m.right] {
        let n = super::model::hysterons(side.k);
        if side.k == 0 || side.weights_um.len() != n || side.state.len() != n {
            return Err(bad_input(format!(
                "{}: inconsistent model grid",
                path.display()
            )));
        }
    }
    Ok(m)
}

/// `fit SWEEP… --out MODEL.json`.
///
/// # Errors
/// Exit code 2 for malformed sweeps.
pub fn fit_cmd(sweeps: &[PathBuf], out: &Path) -> Result<String, Failure> {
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
pub fn plan_cmd(model: &Path, targets: &Path, out: &Path) -> Result<String, Failure> {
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
pub fn simulate_cmd(out: &Path, seed: u64) -> Result<String, Failure> {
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
pub fn plot_cmd(model: &Path, sweep: &Path, out: &Path) -> Result<String, Failure> {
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
