//! The positioner's file formats: `SWEEP.csv` (measured sweeps),
//! `TARGETS.csv` (heights wanted) and `PLAN.csv` (voltages to apply).
//! Every error names the file, the line and the column.

use std::path::{Path, PathBuf};

use super::SideVolts;

/// A malformed file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}:{line}: column `{column}`: {message}", file.display())]
pub struct FileError {
    /// The file.
    pub file: PathBuf,
    /// 1-based line (the header is line 1; 0 if the file could not be read).
    pub line: u64,
    /// Column name, or `-` when the problem is not one column's.
    pub column: String,
    /// What is wrong.
    pub message: String,
}

/// A [`FileError`] for `file`.
pub(crate) fn err(file: &Path, line: u64, column: &str, message: impl Into<String>) -> FileError {
    FileError {
        file: file.to_path_buf(),
        line,
        column: column.to_string(),
        message: message.into(),
    }
}

/// A model file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    /// It cannot be read.
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        /// The model file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// It is not the JSON of a model.
    #[error("{}:{}: column {}: not a positioner model: {source}", path.display(), source.line(), source.column())]
    Parse {
        /// The model file.
        path: PathBuf,
        /// Where and why.
        source: serde_json::Error,
    },
    /// Its grids do not match their sizes.
    #[error("{}: inconsistent model grid", path.display())]
    Grid {
        /// The model file.
        path: PathBuf,
    },
}

/// Reads a model file (as `positioner fit` writes it) and checks that its
/// grids are whole.
///
/// # Errors
/// A [`ModelFileError`] naming the file.
pub fn read_model(path: &Path) -> Result<super::PositionerModel, ModelFileError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelFileError::Read {
        path: path.into(),
        source,
    })?;
    let m: super::PositionerModel =
        serde_json::from_str(&text).map_err(|source| ModelFileError::Parse {
            path: path.into(),
            source,
        })?;
    for side in [&m.left, &m.right] {
        let n = super::model::hysterons(side.k);
        if side.k == 0 || side.weights_um.len() != n || side.state.len() != n {
            return Err(ModelFileError::Grid { path: path.into() });
        }
    }
    Ok(m)
}

/// One sweep sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SweepRow {
    /// Time, s.
    pub t_s: f64,
    /// Left DAQ voltage.
    pub left_v: f64,
    /// Right DAQ voltage.
    pub right_v: f64,
    /// Left height, µm down.
    pub left_um: f64,
    /// Right height, µm down.
    pub right_um: f64,
}

struct Table {
    headers: Vec<String>,
    records: Vec<(u64, csv::StringRecord)>,
}

/// Opens a CSV file (fields trimmed) and reads its header.
pub(crate) fn open_csv(
    file: &Path,
) -> Result<(csv::Reader<std::fs::File>, Vec<String>), FileError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(file)
        .map_err(|e| err(file, 0, "-", format!("cannot read: {e}")))?;
    let headers = rdr
        .headers()
        .map_err(|e| err(file, 1, "-", format!("bad header: {e}")))?
        .iter()
        .map(str::to_string)
        .collect();
    Ok((rdr, headers))
}

/// The next record with its line number, or the error naming the line.
pub(crate) fn next_record(
    file: &Path,
    r: Result<csv::StringRecord, csv::Error>,
) -> Result<(u64, csv::StringRecord), FileError> {
    let r = r.map_err(|e| {
        let line = e.position().map_or(0, |p| p.line());
        err(file, line, "-", format!("{e}"))
    })?;
    Ok((r.position().map_or(0, |p| p.line()), r))
}

/// The index of column `name`, or an error listing the header.
pub(crate) fn column(file: &Path, headers: &[String], name: &str) -> Result<usize, FileError> {
    headers.iter().position(|h| h == name).ok_or_else(|| {
        err(
            file,
            1,
            name,
            format!("missing column (header has: {})", headers.join(",")),
        )
    })
}

fn read_table(file: &Path) -> Result<Table, FileError> {
    let (mut rdr, headers) = open_csv(file)?;
    let mut records = Vec::new();
    for r in rdr.records() {
        records.push(next_record(file, r)?);
    }
    Ok(Table { headers, records })
}

impl Table {
    fn col(&self, name: &str) -> Option<usize> {
        self.headers.iter().position(|h| h == name)
    }

    fn need(&self, file: &Path, name: &str) -> Result<usize, FileError> {
        column(file, &self.headers, name)
    }
}

/// Field `idx` of `rec` as a finite number.
pub(crate) fn number(
    file: &Path,
    line: u64,
    rec: &csv::StringRecord,
    idx: usize,
    name: &str,
) -> Result<f64, FileError> {
    let raw = rec.get(idx).unwrap_or("");
    let v: f64 = raw
        .parse()
        .map_err(|_| err(file, line, name, format!("not a number: {raw:?}")))?;
    if !v.is_finite() {
        return Err(err(
            file,
            line,
            name,
            format!("not a finite number: {raw:?}"),
        ));
    }
    Ok(v)
}

fn volts(file: &Path, line: u64, name: &str, v: f64) -> Result<f64, FileError> {
    if (0.0..=10.0).contains(&v) {
        Ok(v)
    } else {
        Err(err(file, line, name, format!("{v} V is outside 0..=10 V")))
    }
}

/// Reads a sweep: header `t_s,daq_v,left_um,right_um`, or with
/// `left_v,right_v` instead of (or as well as) `daq_v`.
///
/// # Errors
/// [`FileError`] for a missing column, a non-number, a voltage outside
/// 0–10 V, or time that does not increase.
pub fn read_sweep(file: &Path) -> Result<Vec<SweepRow>, FileError> {
    let t = read_table(file)?;
    let ti = t.need(file, "t_s")?;
    let li = t.need(file, "left_um")?;
    let ri = t.need(file, "right_um")?;
    let sides = match (t.col("left_v"), t.col("right_v")) {
        (Some(l), Some(r)) => (l, r),
        _ => {
            let d = t.need(file, "daq_v")?;
            (d, d)
        }
    };
    let (lv_name, rv_name) = if sides.0 == sides.1 {
        ("daq_v", "daq_v")
    } else {
        ("left_v", "right_v")
    };
    let mut rows = Vec::with_capacity(t.records.len());
    let mut t_prev = f64::NEG_INFINITY;
    for (line, rec) in &t.records {
        let line = *line;
        let t_s = number(file, line, rec, ti, "t_s")?;
        if t_s <= t_prev {
            return Err(err(
                file,
                line,
                "t_s",
                format!("time {t_s} does not increase (previous {t_prev})"),
            ));
        }
        t_prev = t_s;
        let left_v = volts(
            file,
            line,
            lv_name,
            number(file, line, rec, sides.0, lv_name)?,
        )?;
        let right_v = volts(
            file,
            line,
            rv_name,
            number(file, line, rec, sides.1, rv_name)?,
        )?;
        rows.push(SweepRow {
            t_s,
            left_v,
            right_v,
            left_um: number(file, line, rec, li, "left_um")?,
            right_um: number(file, line, rec, ri, "right_um")?,
        });
    }
    if rows.is_empty() {
        return Err(err(file, 1, "-", "no data rows"));
    }
    Ok(rows)
}

/// Reads targets: header `target_um` (level blade) or `left_um,right_um`.
///
/// # Errors
/// [`FileError`].
pub fn read_targets(file: &Path) -> Result<Vec<(u64, f64, f64)>, FileError> {
    let t = read_table(file)?;
    let cols = match (t.col("target_um"), t.col("left_um"), t.col("right_um")) {
        (Some(c), _, _) => (c, c, "target_um", "target_um"),
        (None, Some(l), Some(r)) => (l, r, "left_um", "right_um"),
        _ => {
            return Err(err(
                file,
                1,
                "target_um",
                format!(
                    "missing column: need `target_um` or `left_um,right_um` (header has: {})",
                    t.headers.join(",")
                ),
            ));
        }
    };
    let mut out = Vec::with_capacity(t.records.len());
    for (line, rec) in &t.records {
        let l = number(file, *line, rec, cols.0, cols.2)?;
        let r = number(file, *line, rec, cols.1, cols.3)?;
        out.push((*line, l, r));
    }
    Ok(out)
}

/// Writes `PLAN.csv` atomically, so a failed run leaves no partial plan.
///
/// # Errors
/// I/O errors.
pub fn write_plan(file: &Path, rows: &[(usize, SideVolts)]) -> std::io::Result<()> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["target_index", "left_v", "right_v"])?;
    for (i, v) in rows {
        w.write_record([
            i.to_string(),
            format!("{:.6}", v.left_v),
            format!("{:.6}", v.right_v),
        ])?;
    }
    let bytes = w.into_inner().map_err(|e| e.into_error())?;
    crate::fsutil::write_atomic(file, &bytes).map_err(|e| e.source)
}

/// Writes a sweep file (used to record simulated sweeps).
///
/// # Errors
/// I/O errors.
pub fn write_sweep(file: &Path, rows: &[SweepRow]) -> std::io::Result<()> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["t_s", "left_v", "right_v", "left_um", "right_um"])?;
    for r in rows {
        w.write_record([
            format!("{:.4}", r.t_s),
            format!("{:.5}", r.left_v),
            format!("{:.5}", r.right_v),
            format!("{:.4}", r.left_um),
            format!("{:.4}", r.right_um),
        ])?;
    }
    let bytes = w.into_inner().map_err(|e| e.into_error())?;
    crate::fsutil::write_atomic(file, &bytes).map_err(|e| e.source)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(dir: &Path, name: &str, text: &str) -> PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    #[test]
    fn sweeps_parse_both_layouts_and_errors_name_line_and_column() {
        let d = tempfile::tempdir().unwrap();
        let a = file(
            d.path(),
            "a.csv",
            "t_s,daq_v,left_um,right_um\n0,0,0,0\n0.1,1,4.5,5\n",
        );
        let rows = read_sweep(&a).unwrap();
        assert_eq!(rows[1].left_v, 1.0);
        assert_eq!(rows[1].right_v, 1.0);
        let b = file(
            d.path(),
            "b.csv",
            "t_s,left_v,right_v,left_um,right_um\n0,1,2,3,4\n",
        );
        assert_eq!(read_sweep(&b).unwrap()[0].right_v, 2.0);
        for (text, line, col) in [
            ("t_s,left_um,right_um\n0,0,0\n", 1, "daq_v"),
            ("t_s,daq_v,left_um,right_um\n0,0,0,0\n1,x,0,0\n", 3, "daq_v"),
            ("t_s,daq_v,left_um,right_um\n0,0,0,0\n0,1,0,0\n", 3, "t_s"),
            ("t_s,daq_v,left_um,right_um\n0,10.5,0,0\n", 2, "daq_v"),
            ("t_s,daq_v,left_um,right_um\n0,1,0,nan\n", 2, "right_um"),
        ] {
            let p = file(d.path(), "bad.csv", text);
            let e = read_sweep(&p).unwrap_err();
            assert_eq!((e.line, e.column.as_str()), (line, col), "{e}");
            assert!(e.to_string().contains("bad.csv"), "{e}");
        }
    }

    #[test]
    fn targets_are_level_or_per_side() {
        let d = tempfile::tempdir().unwrap();
        let a = file(d.path(), "t.csv", "target_um\n10\n20.5\n");
        assert_eq!(read_targets(&a).unwrap()[1], (3, 20.5, 20.5));
        let b = file(d.path(), "u.csv", "left_um,right_um\n10,11\n");
        assert_eq!(read_targets(&b).unwrap()[0], (2, 10.0, 11.0));
        let c = file(d.path(), "v.csv", "height\n1\n");
        assert_eq!(read_targets(&c).unwrap_err().line, 1);
    }
}
