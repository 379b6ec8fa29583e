//! DEM parameter studies: a study file (TOML) names a scenario, fixed and
//! swept parameters, seeds and metrics; `recoater dem sweep` runs every
//! point × seed as a task, on this machine ([`local`]) or as one Slurm job
//! array ([`slurm`]), and collects the results. See docs/studies.md.
//!
//! Every task is the hidden `recoater dem sweep-task --dir DIR --task N`,
//! run as a process of its own by either executor: it reads the study
//! copied into `DIR`, runs its scenario, and writes its result (or its
//! error) into `DIR/points/` by rename, so a result file is whole or
//! absent. A rerun skips the tasks with a result, reruns the others, and
//! refuses a directory whose study differs from the file given.

mod collect;
mod error;
pub mod local;
mod points;
mod run;
pub mod slurm;

use std::collections::BTreeMap;
use std::path::Path;

use dem::ScenarioKind;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub use collect::{PointSummary, summary};
pub use error::{CheckError, ParseError, PointError, StudyError};
pub use run::{Executor, Progress, SweepOptions, error_path, progress, result_path, sweep, task};

/// Swept values: a list, or `{from, to, steps}` evenly spaced (`log =
/// true`: geometrically).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Values {
    /// The values themselves.
    List(Vec<toml::Value>),
    /// A range.
    Range {
        /// First value.
        from: f64,
        /// Last value.
        to: f64,
        /// Number of values, at least 2.
        steps: usize,
        /// Geometric spacing.
        #[serde(default)]
        log: bool,
    },
}

/// Resources of each Slurm array task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlurmSpec {
    /// CPUs per task (`--cpus-per-task`).
    pub cpus: u32,
    /// Memory per task, MB (`--mem`).
    pub memory_mb: u64,
    /// Time limit per task (`--time`, `HH:MM:SS` or `D-HH:MM:SS`).
    pub time_limit: String,
    /// Partition (`--partition`), if the cluster wants one.
    pub partition: Option<String>,
    /// Account (`--account`), if the cluster wants one.
    pub account: Option<String>,
    /// Seconds between two looks at the queue.
    pub poll_s: f64,
    /// MPI ranks per task (`--ntasks`) of a LIGGGHTS study; locally,
    /// `mpirun -np` this many.
    pub tasks: u32,
}

impl Default for SlurmSpec {
    fn default() -> Self {
        Self {
            cpus: 1,
            memory_mb: 2048,
            time_limit: "01:00:00".into(),
            partition: None,
            account: None,
            poll_s: 2.0,
            tasks: 1,
        }
    }
}

/// A plot of the summary: metrics against one swept parameter, one line
/// per value of another.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    /// Output file in the study directory (`.svg`).
    pub file: String,
    /// Swept parameter on the x axis.
    pub x: String,
    /// Swept parameter with one line per value (optional).
    pub lines: Option<String>,
    /// Metrics, one panel each.
    pub metrics: Vec<String>,
    /// Title.
    #[serde(default)]
    pub title: String,
}

/// The DEM code of a study.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StudyEngine {
    /// The embedded model (`dem`).
    #[default]
    Embedded,
    /// LIGGGHTS 3.8, as a subprocess on `slurm.tasks` MPI ranks.
    Liggghts,
}

/// A study file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    /// What it is, for people.
    pub name: String,
    /// The scenario every task runs.
    pub scenario: ScenarioKind,
    /// Seeds per point (1, 2, …).
    #[serde(default = "one")]
    pub seeds: u64,
    /// Metrics kept in the results (any of the scenario's).
    pub metrics: Vec<String>,
    /// DEM threads per task.
    #[serde(default = "one_usize")]
    pub threads: usize,
    /// Which DEM code runs the tasks: the embedded one, or LIGGGHTS
    /// (`recoater dem export` per task, `mpirun -np slurm.tasks liggghts`,
    /// `recoater dem import`).
    #[serde(default)]
    pub engine: StudyEngine,
    /// Parameters every task shares: flags of `recoater dem recoat|repose`
    /// with `_` for `-` (`velocity_mm_s = 10`).
    #[serde(default)]
    pub fixed: BTreeMap<String, toml::Value>,
    /// Swept parameters: every combination is a point.
    pub sweep: BTreeMap<String, Values>,
    /// Resources on a Slurm cluster.
    #[serde(default)]
    pub slurm: SlurmSpec,
    /// Plots of the summary.
    #[serde(default, rename = "plot")]
    pub plots: Vec<PlotSpec>,
}

fn one() -> u64 {
    1
}

fn one_usize() -> usize {
    1
}

/// The parameters a study may not set: the study sets them.
const RESERVED: [&str; 3] = ["seed", "threads", "out"];

/// One task: a point and a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    /// Task number.
    pub id: usize,
    /// Point number.
    pub point: usize,
    /// Seed.
    pub seed: u64,
    /// The swept parameters of the point.
    pub params: BTreeMap<String, toml::Value>,
}

/// What a finished task wrote.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskResult {
    /// Task number.
    pub task: usize,
    /// Point number.
    pub point: usize,
    /// Seed.
    pub seed: u64,
    /// The point's swept parameters.
    pub params: BTreeMap<String, toml::Value>,
    /// Metrics by name (success).
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
    /// Wall time of the scenario, s.
    pub wall_time_s: f64,
    /// Why it failed (failure).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The study's hash it belongs to.
    pub study_hash: String,
}

fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

impl Values {
    fn expand(&self, key: &str) -> Result<Vec<toml::Value>, CheckError> {
        match self {
            Values::List(v) if v.is_empty() => Err(CheckError::EmptyList(key.into())),
            Values::List(v) => Ok(v.clone()),
            Values::Range {
                from,
                to,
                steps,
                log,
            } => {
                if *steps < 2 || !from.is_finite() || !to.is_finite() {
                    return Err(CheckError::BadRange(key.into()));
                }
                if *log && (*from <= 0.0 || *to <= 0.0) {
                    return Err(CheckError::BadLogRange(key.into()));
                }
                Ok((0..*steps)
                    .map(|k| {
                        let t = k as f64 / (*steps - 1) as f64;
                        let v = if *log {
                            from * (to / from).powf(t)
                        } else {
                            from + (to - from) * t
                        };
                        // Shortest decimal that round-trips, so names and
                        // CSV stay readable.
                        toml::Value::Float((v * 1e9).round() / 1e9)
                    })
                    .collect())
            }
        }
    }
}

impl Study {
    /// Reads and checks a study file: its fields, the scenario's metrics,
    /// and that every point's parameters are flags of the scenario with
    /// values of the right type (values out of range fail their point when
    /// it runs, and do not stop the others).
    ///
    /// # Errors
    /// [`StudyError::Read`], [`StudyError::Parse`] or
    /// [`StudyError::Invalid`], naming the file.
    pub fn load(path: &Path) -> Result<Self, StudyError> {
        let text = std::fs::read_to_string(path).map_err(|source| StudyError::Read {
            path: path.into(),
            source,
        })?;
        let s: Study = toml::from_str(&text).map_err(|source| StudyError::Parse {
            path: path.into(),
            source,
        })?;
        s.check().map_err(|source| StudyError::Invalid {
            path: path.into(),
            source,
        })?;
        Ok(s)
    }

    fn check(&self) -> Result<(), CheckError> {
        if self.seeds == 0 {
            return Err(CheckError::NoSeeds);
        }
        if self.threads == 0 {
            return Err(CheckError::NoThreads);
        }
        if self.metrics.is_empty() {
            return Err(CheckError::NoMetrics);
        }
        let known = self.scenario.metrics();
        if let Some(m) = self.metrics.iter().find(|m| !known.contains(&m.as_str())) {
            return Err(CheckError::UnknownMetric {
                metric: m.clone(),
                scenario: self.scenario,
            });
        }
        if self.sweep.is_empty() {
            return Err(CheckError::NoSweep);
        }
        if self.engine == StudyEngine::Liggghts {
            if self.slurm.tasks == 0 {
                return Err(CheckError::NoRanks);
            }
            if !matches!(self.scenario, ScenarioKind::Repose | ScenarioKind::Recoat) {
                return Err(CheckError::EngineScenario(self.scenario));
            }
        }
        if let Some(key) = self
            .fixed
            .keys()
            .chain(self.sweep.keys())
            .find(|k| RESERVED.contains(&k.as_str()))
        {
            return Err(CheckError::Reserved(key.clone()));
        }
        if let Some(k) = self.fixed.keys().find(|k| self.sweep.contains_key(*k)) {
            return Err(CheckError::FixedAndSwept(k.clone()));
        }
        for p in &self.plots {
            for name in std::iter::once(&p.x).chain(&p.lines) {
                if !self.sweep.contains_key(name) {
                    return Err(CheckError::PlotNotSwept {
                        file: p.file.clone(),
                        name: name.clone(),
                    });
                }
            }
            if let Some(m) = p.metrics.iter().find(|m| !self.metrics.contains(m)) {
                return Err(CheckError::PlotMetric {
                    file: p.file.clone(),
                    metric: m.clone(),
                });
            }
            if !p.file.ends_with(".svg") || p.file.contains('/') {
                return Err(CheckError::PlotFile(p.file.clone()));
            }
        }
        for t in &self.tasks()? {
            self.settings(t)?;
        }
        Ok(())
    }

    /// Every point × seed, in order.
    ///
    /// # Errors
    /// A [`CheckError`] naming a bad swept parameter.
    pub fn tasks(&self) -> Result<Vec<Task>, CheckError> {
        let axes: Vec<(String, Vec<toml::Value>)> = self
            .sweep
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.expand(k)?)))
            .collect::<Result<_, CheckError>>()?;
        let mut points: Vec<BTreeMap<String, toml::Value>> = vec![BTreeMap::new()];
        for (k, vals) in &axes {
            points = points
                .into_iter()
                .flat_map(|p| {
                    vals.iter().map(move |v| {
                        let mut q = p.clone();
                        q.insert(k.clone(), v.clone());
                        q
                    })
                })
                .collect();
        }
        Ok(points
            .into_iter()
            .enumerate()
            .flat_map(|(i, params)| {
                (1..=self.seeds).map(move |seed| Task {
                    id: i * self.seeds as usize + (seed - 1) as usize,
                    point: i,
                    seed,
                    params: params.clone(),
                })
            })
            .collect())
    }

    /// Content hash of what decides the results: scenario, seeds, metrics,
    /// fixed and swept parameters, and for LIGGGHTS the engine and its MPI
    /// ranks (not the name, other resources or plots).
    pub fn hash(&self) -> String {
        let mut key = serde_json::json!({
            "scenario": self.scenario,
            "seeds": self.seeds,
            "metrics": self.metrics,
            "fixed": self.fixed,
            "sweep": self.sweep,
        });
        if self.engine == StudyEngine::Liggghts {
            key["engine"] = serde_json::json!("liggghts");
            key["ranks"] = serde_json::json!(self.slurm.tasks);
        }
        let d = Sha256::digest(key.to_string().as_bytes());
        d.iter().take(8).map(|b| format!("{b:02x}")).collect()
    }
}

fn describe(params: &BTreeMap<String, toml::Value>) -> String {
    params
        .iter()
        .map(|(k, v)| format!("{k} = {}", value_text(v)))
        .collect::<Vec<_>>()
        .join(", ")
}
