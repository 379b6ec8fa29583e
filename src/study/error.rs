//! What can go wrong with a study: a study file that does not check
//! ([`CheckError`], with a point's bad parameter as [`PointError`]), and
//! everything else a sweep or a task meets ([`StudyError`]).

use std::path::PathBuf;

use dem::ScenarioKind;

/// A parameter of a point that the scenario cannot take; worded as the
/// command line words the same mistake in its flags.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PointError {
    /// Not a setting of the scenario.
    #[error("unexpected argument '--{0}' found")]
    Unknown(String),
    /// A value that is not of the setting's type.
    #[error(
        "invalid value '{value}' for '--{flag} <{}>': {reason}",
        value_name(flag)
    )]
    Invalid {
        /// The setting (`surface-energy`).
        flag: String,
        /// The value as text.
        value: String,
        /// Why it is not one.
        reason: ParseError,
    },
    /// The same setting twice (`layer_um` and `layer-um`).
    #[error(
        "the argument '--{flag} <{}>' cannot be used multiple times",
        value_name(flag)
    )]
    Repeated {
        /// The setting.
        flag: String,
    },
}

/// Why a value is not a number.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// Not a decimal number.
    #[error(transparent)]
    Float(#[from] std::num::ParseFloatError),
    /// Not a whole number.
    #[error(transparent)]
    Int(#[from] std::num::ParseIntError),
    /// Neither `true` nor `false`.
    #[error(transparent)]
    Bool(#[from] std::str::ParseBoolError),
}

/// The placeholder the command line's help shows for a flag's value.
fn value_name(flag: &str) -> String {
    flag.replace('-', "_").to_uppercase()
}

/// What is wrong with a study file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CheckError {
    /// `seeds = 0`.
    #[error("seeds must be at least 1")]
    NoSeeds,
    /// `threads = 0`.
    #[error("threads must be at least 1")]
    NoThreads,
    /// `[slurm] tasks = 0`.
    #[error("slurm.tasks (MPI ranks) must be at least 1")]
    NoRanks,
    /// A scenario the engine cannot run.
    #[error(
        "engine = \"liggghts\" runs the repose and recoat scenarios (recoater dem export), not {}",
        .0.name()
    )]
    EngineScenario(ScenarioKind),
    /// `metrics = []`.
    #[error("metrics: name at least one")]
    NoMetrics,
    /// A metric the scenario does not report.
    #[error(
        "metrics: {metric:?} is not a metric of the {} scenario (one of {})",
        scenario.name(),
        scenario.metrics().join(", ")
    )]
    UnknownMetric {
        /// The name given.
        metric: String,
        /// The study's scenario.
        scenario: ScenarioKind,
    },
    /// Nothing swept.
    #[error("sweep: name at least one swept parameter")]
    NoSweep,
    /// A parameter the study sets itself.
    #[error("{0}: set by the study itself (seeds, threads, the output), not a parameter")]
    Reserved(String),
    /// A parameter both fixed and swept.
    #[error("{0}: both fixed and swept")]
    FixedAndSwept(String),
    /// A plot axis or line parameter that is not swept.
    #[error("plot {file:?}: {name:?} is not a swept parameter")]
    PlotNotSwept {
        /// The plot's file.
        file: String,
        /// The parameter named.
        name: String,
    },
    /// A plot of a metric the study does not keep.
    #[error("plot {file:?}: metric {metric:?} is not in `metrics`")]
    PlotMetric {
        /// The plot's file.
        file: String,
        /// The metric named.
        metric: String,
    },
    /// A plot file that is not a plain `.svg` name.
    #[error("plot {0:?}: file must be a plain name ending in .svg")]
    PlotFile(String),
    /// A swept list without values.
    #[error("sweep.{0}: the list is empty")]
    EmptyList(String),
    /// A range that is not one.
    #[error("sweep.{0}: a range needs finite `from`, `to` and `steps` ≥ 2")]
    BadRange(String),
    /// A geometric range through zero or below.
    #[error("sweep.{0}: a geometric range needs positive ends")]
    BadLogRange(String),
    /// A point the scenario cannot take.
    #[error("point {point} ({params}): {problem}")]
    Point {
        /// Point number.
        point: usize,
        /// Its swept parameters (`a = 1, b = 2`).
        params: String,
        /// What is wrong.
        problem: PointError,
    },
}

/// Why a sweep or a task did not finish.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// A file that cannot be read.
    #[error("{}: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A study file that is not TOML of a study.
    #[error("{}: {source}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// Why.
        source: toml::de::Error,
    },
    /// A study file that does not check.
    #[error("{}: {source}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: CheckError,
    },
    /// The points of a checked study (cannot fail once it loaded).
    #[error(transparent)]
    Tasks(CheckError),
    /// A study directory's `study.json` that is not JSON.
    #[error("{}: {source}", path.display())]
    Marker {
        /// The file.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
    /// The output directory holds another study's results.
    #[error(
        "{} holds the results of another study (hash {found}, this file's is {hash}): the study file changed since; use a new --out, or delete the directory to start over",
        dir.display()
    )]
    OtherStudy {
        /// The directory.
        dir: PathBuf,
        /// The hash it holds.
        found: String,
        /// This study's hash.
        hash: String,
    },
    /// A task number the study does not have.
    #[error("task {task}: the study has {count} tasks")]
    NoSuchTask {
        /// The number asked for.
        task: usize,
        /// How many there are.
        count: usize,
    },
    /// A file or directory that cannot be made or used.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A result that cannot be written.
    #[error(transparent)]
    Write(#[from] crate::fsutil::WriteError),
    /// A CSV table that cannot be written.
    #[error("{}: {source}", dir.display())]
    Csv {
        /// The study directory.
        dir: PathBuf,
        /// Why.
        source: csv::Error,
    },
    /// No font for the plots.
    #[error(transparent)]
    Font(#[from] crate::plot::FontError),
    /// A plot that cannot be drawn.
    #[error("{}: {message}", path.display())]
    Plot {
        /// The plot's file.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
    /// The running binary cannot be found to start the tasks.
    #[error("{context}: {source}")]
    Binary {
        /// What it was wanted for.
        context: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// A task process cannot be started.
    #[error("cannot start a task process: {0}")]
    Spawn(std::io::Error),
    /// A task's log cannot be shared between its output streams.
    #[error("{0}")]
    Log(std::io::Error),
    /// Slurm refused or cannot be reached.
    #[error(transparent)]
    Slurm(#[from] super::slurm::SlurmError),
    /// `sbatch` accepted the job but gave no id to follow it by.
    #[error("sbatch gave no job id")]
    NoJobId,
    /// The task's scenario failed; its error is in the task's error file.
    #[error("task {task}: {error}")]
    TaskFailed {
        /// Task number.
        task: usize,
        /// The scenario's error, as written to the error file.
        error: String,
    },
    /// Tasks failed or did not run: the sweep's summary, with each failed
    /// task and its error.
    #[error("{0}")]
    Unfinished(String),
}
