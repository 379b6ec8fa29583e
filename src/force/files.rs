//! The force calibration's files: `CAL.csv` (weight readings) and the
//! bridge signals to convert (`INPUT.csv` → `FORCES.csv`). Errors name the
//! file, the line and the column.

use std::path::Path;

use super::{CalPoint, Calibration, G};
use crate::positioner::files::{
    FileError, column as col, err, next_record, number as num, open_csv as reader,
};

const BRIDGES: [&str; 4] = [
    "normal_left_uv",
    "normal_right_uv",
    "shear_left_uv",
    "shear_right_uv",
];

/// Reads a calibration session (header
/// `t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv`).
///
/// # Errors
/// [`FileError`] naming the file, line and column.
pub fn read_cal(file: &Path) -> Result<Vec<CalPoint>, FileError> {
    let (mut rdr, h) = reader(file)?;
    let ti = col(file, &h, "t_s")?;
    let mi = col(file, &h, "mass_g")?;
    let ai = col(file, &h, "axis")?;
    let pi = col(file, &h, "position")?;
    let bi: Vec<usize> = BRIDGES
        .iter()
        .map(|b| col(file, &h, b))
        .collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    let mut t_prev = f64::NEG_INFINITY;
    for rec in rdr.records() {
        let (line, rec) = next_record(file, rec)?;
        let t = num(file, line, &rec, ti, "t_s")?;
        if t < t_prev {
            return Err(err(
                file,
                line,
                "t_s",
                format!("time {t} goes back (previous {t_prev})"),
            ));
        }
        t_prev = t;
        let m = num(file, line, &rec, mi, "mass_g")?;
        if m < 0.0 {
            return Err(err(file, line, "mass_g", format!("negative mass {m}")));
        }
        let p = num(file, line, &rec, pi, "position")?;
        if !(-1.0..=1.0).contains(&p) {
            return Err(err(
                file,
                line,
                "position",
                format!("{p} is outside -1..=1"),
            ));
        }
        let f = m * 1e-3 * G;
        let (fz, fx) = match rec.get(ai).unwrap_or("") {
            "normal" => (f, 0.0),
            "shear" => (0.0, f),
            other => {
                return Err(err(
                    file,
                    line,
                    "axis",
                    format!("{other:?} is not `normal` or `shear`"),
                ));
            }
        };
        let mut uv = [0.0; 4];
        for (k, &i) in bi.iter().enumerate() {
            uv[k] = num(file, line, &rec, i, BRIDGES[k])?;
        }
        out.push(CalPoint {
            fz_n: fz,
            fx_n: fx,
            position: p,
            uv,
        });
    }
    Ok(out)
}

/// Converts the four bridge columns of `input` (other columns ignored) to
/// `fx_n,fz_n,position`, written through a temporary file.
///
/// # Errors
/// [`FileError`] for bad input; I/O errors as a [`FileError`] on `out`.
pub fn apply(cal: &Calibration, input: &Path, out: &Path) -> Result<usize, FileError> {
    let (mut rdr, h) = reader(input)?;
    let bi: Vec<usize> = BRIDGES
        .iter()
        .map(|b| col(input, &h, b))
        .collect::<Result<_, _>>()?;
    let mut rows = Vec::new();
    for rec in rdr.records() {
        let (line, rec) = next_record(input, rec)?;
        let mut uv = [0.0; 4];
        for (k, &i) in bi.iter().enumerate() {
            uv[k] = num(input, line, &rec, i, BRIDGES[k])?;
        }
        rows.push(cal.apply(uv));
    }
    let io = |e: std::io::Error| err(out, 0, "-", e.to_string());
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["fx_n", "fz_n", "position"])
        .map_err(|e| io(e.into()))?;
    for l in &rows {
        let p = l.position.map_or(String::new(), |p| format!("{p:.5}"));
        w.write_record([format!("{:.6}", l.fx_n), format!("{:.6}", l.fz_n), p])
            .map_err(|e| io(e.into()))?;
    }
    let bytes = w.into_inner().map_err(|e| io(e.into_error()))?;
    crate::fsutil::write_atomic(out, &bytes).map_err(|e| io(e.source))?;
    Ok(rows.len())
}
