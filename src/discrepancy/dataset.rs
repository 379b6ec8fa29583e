//! The dataset format: `dataset.json` (kind, run files in time order, the
//! DEM size of a powder dataset), read and checked before any run file is
//! opened, with every error pointing at a line and column.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::powder;
use crate::positioner::files::{FileError, err};

/// What kind of data a dataset holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Kind {
    /// Blade positioner sweeps (`SWEEP.csv`).
    Positioner,
    /// Weight-calibration sessions (`CAL.csv`).
    Force,
    /// Powder observations (needs the DEM; not supported yet).
    Powder,
}

impl Kind {
    /// The name used in dataset.json and report.json.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Positioner => "positioner",
            Kind::Force => "force",
            Kind::Powder => "powder",
        }
    }
}

#[derive(Deserialize)]
struct DatasetFile {
    kind: Kind,
    runs: Vec<RunEntry>,
    /// Size of the DEM runs of a powder dataset.
    #[serde(default)]
    dem: Option<powder::DemBudget>,
}

#[derive(Deserialize)]
struct RunEntry {
    file: String,
    #[serde(default)]
    protocol: String,
}

/// One run of a dataset.
#[derive(Debug, Clone)]
pub struct Run {
    /// The file, resolved against the dataset directory.
    pub path: PathBuf,
    /// The file as dataset.json names it.
    pub name: String,
    /// Free text: how the run was measured.
    pub protocol: String,
}

/// A loaded dataset description (the run files are read by the kind).
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The kind.
    pub kind: Kind,
    /// The runs, in time order.
    pub runs: Vec<Run>,
    /// Size of the DEM runs (powder datasets).
    pub dem: powder::DemBudget,
}

/// 1-based line and column of the first `needle` in `text` (1, 1 if absent).
fn locate(text: &str, needle: &str) -> (u64, u64) {
    let Some(at) = text.find(needle) else {
        return (1, 1);
    };
    let before = &text[..at];
    let line = before.matches('\n').count() as u64 + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) as u64 + 1;
    (line, col)
}

fn json_err(file: &Path, line: u64, col: u64, message: impl Into<String>) -> FileError {
    err(file, line, &format!("col {col}"), message)
}

/// Reads `DIR/dataset.json` and checks that every run file exists.
///
/// # Errors
/// [`FileError`] naming dataset.json (line and column) or the run file: a
/// missing or unparsable dataset.json, an unknown kind, a powder dataset
/// with other than one run or a DEM budget out of range, fewer than two
/// runs of another kind (one must be held out), a missing run file.
pub fn load_dataset(dir: &Path) -> Result<Dataset, FileError> {
    let file = dir.join("dataset.json");
    let text = std::fs::read_to_string(&file)
        .map_err(|e| err(&file, 0, "-", format!("cannot read: {e}")))?;
    let d: DatasetFile = serde_json::from_str(&text).map_err(|e| {
        json_err(
            &file,
            e.line() as u64,
            e.column() as u64,
            format!("not a dataset: {e}"),
        )
    })?;
    if d.kind == Kind::Powder && d.runs.len() != 1 {
        let (l, c) = locate(&text, "\"runs\"");
        return Err(json_err(
            &file,
            l,
            c,
            format!(
                "{} run(s): a powder dataset has one file, observations.csv (its conditions are held out, not its files)",
                d.runs.len()
            ),
        ));
    }
    if let Some(b) = &d.dem
        && !(b.scale.is_finite()
            && b.scale > 0.0
            && b.scale <= 4.0
            && (1..=16).contains(&b.seeds)
            && (1..=1_000_000).contains(&b.joint_first_seed))
    {
        let (l, c) = locate(&text, "\"dem\"");
        return Err(json_err(
            &file,
            l,
            c,
            "dem: `scale` must be in (0, 4], `seeds` in 1..=16 and `joint_first_seed` in 1..=1000000",
        ));
    }
    if d.kind != Kind::Powder && d.runs.len() < 2 {
        let (l, c) = locate(&text, "\"runs\"");
        return Err(json_err(
            &file,
            l,
            c,
            format!(
                "{} run(s): need at least 2, since whole runs are held out to judge the fit",
                d.runs.len()
            ),
        ));
    }
    let mut runs = Vec::with_capacity(d.runs.len());
    for r in d.runs {
        let path = dir.join(&r.file);
        if !path.is_file() {
            let (l, c) = locate(&text, &format!("\"{}\"", r.file));
            return Err(json_err(
                &file,
                l,
                c,
                format!("run file {} does not exist", path.display()),
            ));
        }
        runs.push(Run {
            path,
            name: r.file,
            protocol: r.protocol,
        });
    }
    Ok(Dataset {
        kind: d.kind,
        runs,
        dem: d.dem.unwrap_or_default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locate_gives_line_and_column() {
        assert_eq!(
            locate("{\n  \"kind\": \"powder\"\n}", "\"powder\""),
            (2, 11)
        );
    }

    /// A powder dataset's DEM budget out of range is refused by name, the
    /// joint grid's first seed included (a huge one would overflow the
    /// seeds after it); in range, it is read as given.
    #[test]
    fn a_dem_budget_out_of_range_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("observations.csv"), "").unwrap();
        let write = |dem: &str| {
            let text = format!(
                r#"{{"kind": "powder", "runs": [{{"file": "observations.csv"}}], "dem": {dem}}}"#
            );
            std::fs::write(dir.path().join("dataset.json"), text).unwrap();
            load_dataset(dir.path())
        };
        for bad in [
            r#"{"scale": 0}"#,
            r#"{"seeds": 17}"#,
            r#"{"joint_first_seed": 0}"#,
            r#"{"joint_first_seed": 18446744073709551615}"#,
        ] {
            let e = write(bad).expect_err(bad).to_string();
            assert!(
                e.contains("dataset.json") && e.contains("joint_first_seed"),
                "{bad}: {e}"
            );
        }
        let d = write(r#"{"seeds": 8, "joint_first_seed": 9}"#).unwrap();
        let b = d.dem;
        assert_eq!((b.seeds, b.joint_first_seed, b.scale), (8, 9, 1.0));
    }
}
