//! Force-trace files: one CSV row per decimated bridge sample.

use std::io::Write;
use std::path::Path;

use crate::fsutil::RecordFile;

use serde::Serialize;

/// The header of every trace file.
pub const HEADER: &str =
    "t_s,x_mm,fx_n,fz_n,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv,position";

/// One row of a trace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    /// Time since recording started, s.
    pub t_s: f64,
    /// Carriage position, mm.
    pub x_mm: f64,
    /// Shear force, N, positive against the travel.
    pub fx_n: f64,
    /// Normal force, N, positive pushing the blade up.
    pub fz_n: f64,
    /// Tared bridge readings, µV, in bridge order.
    pub uv: [f64; 4],
    /// Load position along the blade (−1 left flexure … +1 right), when
    /// the calibration can place the load; an empty cell otherwise.
    pub position: Option<f64>,
}

/// Bytes buffered before rows are written without waiting for a flush.
const BUFFER_BYTES: usize = 64 * 1024;

/// Writes a trace file row by row; rows reach the disk at every `flush`.
///
/// The file only ever receives whole rows ([`RecordFile`]), so a trace
/// cut short by a crash, a kill or a full disk ends at a row boundary and
/// reads back cleanly.
pub struct TraceWriter {
    out: RecordFile,
    line: Vec<u8>,
    rows: u64,
}

impl TraceWriter {
    /// Creates `path` (which must not exist) and writes the header.
    ///
    /// # Errors
    /// I/O errors, including an existing file.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        let mut out = RecordFile::create_new(path)?;
        out.push(format!("{HEADER}\n").as_bytes());
        out.flush()?;
        Ok(Self {
            out,
            line: Vec::with_capacity(256),
            rows: 0,
        })
    }

    /// Appends one row.
    ///
    /// # Errors
    /// I/O errors.
    pub fn write(&mut self, r: &TraceRow) -> std::io::Result<()> {
        self.rows += 1;
        self.line.clear();
        write!(
            self.line,
            "{:.6},{:.4},{:.6},{:.6},{:.4},{:.4},{:.4},{:.4},",
            r.t_s, r.x_mm, r.fx_n, r.fz_n, r.uv[0], r.uv[1], r.uv[2], r.uv[3]
        )?;
        match r.position {
            Some(p) => writeln!(self.line, "{p:.4}")?,
            None => writeln!(self.line)?,
        }
        self.out.push(&self.line);
        if self.out.buffered() >= BUFFER_BYTES {
            self.flush()?;
        }
        Ok(())
    }

    /// Pushes buffered rows to the file.
    ///
    /// # Errors
    /// I/O errors; the file then ends at its last whole row.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Flushes and syncs the file to disk.
    ///
    /// # Errors
    /// I/O errors.
    pub fn finish(self) -> std::io::Result<u64> {
        self.out.finish()?;
        Ok(self.rows)
    }
}

/// Reads a trace file back. A malformed row is an error naming its line.
///
/// # Errors
/// I/O errors, a wrong header, or a row that does not parse.
pub fn read_rows(path: &Path) -> std::io::Result<Vec<TraceRow>> {
    let text = std::fs::read_to_string(path)?;
    parse_rows(&text).map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("{}: {e}", path.display()),
        )
    })
}

/// Parses the text of a trace file.
///
/// # Errors
/// A wrong header, or the first row that does not parse, with its line.
pub fn parse_rows(text: &str) -> Result<Vec<TraceRow>, String> {
    let mut lines = text.lines();
    if lines.next() != Some(HEADER) {
        return Err("line 1: not a trace header".into());
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        if line.is_empty() {
            continue;
        }
        let bad = || format!("line {}: {line:?} is not a trace row", i + 2);
        let cells: Vec<&str> = line.split(',').collect();
        if cells.len() != 9 {
            return Err(bad());
        }
        let num = |k: usize| cells[k].parse::<f64>().map_err(|_| bad());
        rows.push(TraceRow {
            t_s: num(0)?,
            x_mm: num(1)?,
            fx_n: num(2)?,
            fz_n: num(3)?,
            uv: [num(4)?, num(5)?, num(6)?, num(7)?],
            position: if cells[8].is_empty() {
                None
            } else {
                Some(num(8)?)
            },
        });
    }
    Ok(rows)
}

/// Summary statistics of the forces in a trace.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, serde::Deserialize)]
pub struct ForceSummary {
    /// Rows in the trace.
    pub samples: u64,
    /// Mean shear force, N.
    pub fx_mean_n: f64,
    /// Largest shear force, N.
    pub fx_max_n: f64,
    /// Standard deviation of the shear force, N.
    pub fx_std_n: f64,
    /// Mean normal force, N.
    pub fz_mean_n: f64,
    /// Largest normal force, N.
    pub fz_max_n: f64,
    /// Standard deviation of the normal force, N.
    pub fz_std_n: f64,
}

/// Accumulates a [`ForceSummary`] in constant memory.
#[derive(Debug, Clone, Default)]
pub struct SummaryAcc {
    n: u64,
    sum: [f64; 2],
    sum_sq: [f64; 2],
    max: [f64; 2],
}

impl SummaryAcc {
    /// Adds one sample.
    pub fn add(&mut self, fx_n: f64, fz_n: f64) {
        for (i, v) in [fx_n, fz_n].into_iter().enumerate() {
            self.sum[i] += v;
            self.sum_sq[i] += v * v;
            self.max[i] = if self.n == 0 { v } else { self.max[i].max(v) };
        }
        self.n += 1;
    }

    /// The statistics so far.
    pub fn summary(&self) -> ForceSummary {
        if self.n == 0 {
            return ForceSummary::default();
        }
        let n = self.n as f64;
        let mean = self.sum.map(|s| s / n);
        let std = [0, 1].map(|i| (self.sum_sq[i] / n - mean[i] * mean[i]).max(0.0).sqrt());
        ForceSummary {
            samples: self.n,
            fx_mean_n: mean[0],
            fx_max_n: self.max[0],
            fx_std_n: std[0],
            fz_mean_n: mean[1],
            fz_max_n: self.max[1],
            fz_std_n: std[1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_trace_reads_back_and_a_bad_row_is_named_by_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("trace.csv");
        let mut w = TraceWriter::create(&path).unwrap();
        let rows = [
            TraceRow {
                t_s: 0.001,
                x_mm: 120.5,
                fx_n: 0.0123,
                fz_n: -0.0045,
                uv: [1.0, -2.0, 3.5, 0.25],
                position: Some(0.5),
            },
            TraceRow {
                t_s: 0.002,
                x_mm: 120.6,
                fx_n: 0.0124,
                fz_n: 0.001,
                uv: [0.0; 4],
                position: None,
            },
        ];
        for r in &rows {
            w.write(r).unwrap();
        }
        w.finish().unwrap();
        assert_eq!(read_rows(&path).unwrap(), rows);
        let text = std::fs::read_to_string(&path).unwrap();
        let broken = text.replace("120.6000", "x");
        let e = parse_rows(&broken).unwrap_err();
        assert!(e.starts_with("line 3:"), "{e}");
        assert_eq!(
            parse_rows("t_s,x\n").unwrap_err(),
            "line 1: not a trace header"
        );
    }

    #[test]
    fn summary_of_known_values() {
        let mut a = SummaryAcc::default();
        for (x, z) in [(1.0, -1.0), (2.0, -2.0), (3.0, -3.0)] {
            a.add(x, z);
        }
        let s = a.summary();
        assert_eq!(s.samples, 3);
        assert!((s.fx_mean_n - 2.0).abs() < 1e-12);
        assert_eq!(s.fx_max_n, 3.0);
        assert_eq!(s.fz_max_n, -1.0);
        // Population std of 1, 2, 3 is sqrt(2/3).
        assert!((s.fx_std_n - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn writer_refuses_to_overwrite_and_writes_the_header() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("trace.csv");
        let mut w = TraceWriter::create(&p).unwrap();
        w.write(&TraceRow {
            t_s: 0.5,
            x_mm: 1.0,
            fx_n: 0.1,
            fz_n: 0.2,
            uv: [1.0, 2.0, 3.0, 4.0],
            position: Some(-0.25),
        })
        .unwrap();
        assert_eq!(w.finish().unwrap(), 1);
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.starts_with(HEADER));
        assert_eq!(text.lines().count(), 2);
        assert!(text.lines().nth(1).unwrap().ends_with(",-0.2500"), "{text}");
        assert!(TraceWriter::create(&p).is_err());
    }
}
