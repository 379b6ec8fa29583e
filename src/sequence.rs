//! Scripted sequences: a TOML file of steps the daemon carries out in
//! order, as one job of the job queue, each step logged in the run history.
//!
//! ```toml
//! name = "Recoat-velocity study"
//! samples = 1000          # default of `record` steps (decimated samples)
//! settle_s = 0.5          # default of `record` steps, s
//!
//! [[step]]
//! do = "home"
//!
//! [[step]]
//! do = "recoat"
//! velocity_mm_s = 10.0
//! layer_um = 50.0
//! ```
//!
//! Steps (`do = …`):
//!
//! | `do` | keys | what it does |
//! |---|---|---|
//! | `home` | | homes the axis, blade raised |
//! | `blade` | `height_um`, `tilt_um` (0) | moves the blade through the positioner (axis at home) |
//! | `identify` | | sweeps both piezos through the identification voltages, reads the gauge, fits a positioner model |
//! | `recoat` | `velocity_mm_s`, `layer_um`, `travel_mm`, `blade_height_um` | one recoat cycle, recorded as its own run |
//! | `wait` | `seconds` | waits (device time) |
//! | `prompt` | `message` | waits for the operator's confirmation |
//! | `record` | `samples`, `settle_s`, and `mass_g`, `axis`, `position` together or not at all | averages the bridges; with a weight, the reading goes to the sequence's `readings.csv` (`CAL.csv` format) |
//! | `weights` | `axis`, `position`, `masses_g` | a group of the weight calibration: for each weight (and a zero reading first) a prompt and a labelled record |
//! | `fit_calibration` | | fits the labelled readings and stores the calibration |
//!
//! The whole file is checked before it is queued: a bad step is refused
//! with its number and key, and nothing moves.

use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::calseq::{self, Axis, MAX_SAMPLES, ReadingsLog};
use crate::config::Config;
use crate::machine::DeviceHandle;
use crate::recoat::{RecoatParams, RecoatRequest};
use crate::runs::{RunState, RunStore, now_rfc3339};

/// Most steps a sequence may have once its `weights` steps are expanded.
pub const MAX_STEPS: usize = 10_000;

/// Longest `wait`, s.
pub const MAX_WAIT_S: f64 = 86_400.0;

fn default_samples() -> usize {
    1000
}

fn default_settle() -> f64 {
    0.5
}

/// A sequence file as the operator writes it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default = "default_samples")]
    samples: usize,
    #[serde(default = "default_settle")]
    settle_s: f64,
    #[serde(rename = "step", default)]
    steps: Vec<StepSpec>,
}

/// A step as written in the file.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "do", rename_all = "snake_case", deny_unknown_fields)]
enum StepSpec {
    Home {},
    Blade {
        height_um: f64,
        #[serde(default)]
        tilt_um: f64,
    },
    Identify {},
    Recoat {
        velocity_mm_s: f64,
        layer_um: f64,
        travel_mm: Option<f64>,
        blade_height_um: Option<f64>,
    },
    Wait {
        seconds: f64,
    },
    Prompt {
        message: String,
    },
    Record {
        samples: Option<usize>,
        settle_s: Option<f64>,
        mass_g: Option<f64>,
        axis: Option<Axis>,
        position: Option<f64>,
    },
    Weights {
        axis: Axis,
        position: f64,
        masses_g: Vec<f64>,
    },
    FitCalibration {},
}

/// One step the daemon carries out.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "do", rename_all = "snake_case")]
pub enum Action {
    /// Home the axis.
    Home,
    /// Move the blade.
    Blade {
        /// Level height, µm down.
        height_um: f64,
        /// Right minus left, µm.
        tilt_um: f64,
    },
    /// Identification sweep and positioner fit.
    Identify,
    /// One recoat cycle.
    Recoat {
        /// Its validated parameters.
        params: RecoatParams,
    },
    /// A wait.
    Wait {
        /// Device seconds.
        seconds: f64,
    },
    /// A prompt to the operator.
    Prompt {
        /// What the operator is asked to do.
        message: String,
    },
    /// An averaged bridge reading.
    Record {
        /// Samples averaged.
        samples: usize,
        /// Wait before averaging, s.
        settle_s: f64,
        /// The weight on the blade, for the calibration fit.
        weight: Option<calseq::Step>,
    },
    /// Fit and store the force calibration.
    FitCalibration,
}

impl Action {
    /// A one-line description for logs and progress.
    pub fn describe(&self) -> String {
        match self {
            Action::Home => "home the axis".into(),
            Action::Blade { height_um, tilt_um } => {
                format!("blade to {height_um} µm (tilt {tilt_um} µm)")
            }
            Action::Identify => "positioner identification sweep and fit".into(),
            Action::Recoat { params } => format!(
                "recoat at {} mm/s, {} µm layer",
                params.velocity_mm_s, params.layer_um
            ),
            Action::Wait { seconds } => format!("wait {seconds} s"),
            Action::Prompt { message } => format!("prompt: {message}"),
            Action::Record {
                samples, weight, ..
            } => match weight {
                Some(w) if w.mass_g > 0.0 => format!(
                    "record {samples} samples with {} g {} at {:+}",
                    w.mass_g,
                    axis_name(w.axis),
                    w.position
                ),
                Some(_) => format!("record {samples} samples unloaded (zero)"),
                None => format!("record {samples} samples"),
            },
            Action::FitCalibration => "fit and store the force calibration".into(),
        }
    }
}

fn axis_name(a: Axis) -> &'static str {
    match a {
        Axis::Normal => "normal",
        Axis::Shear => "shear",
    }
}

/// A checked sequence, its steps expanded.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Its name.
    pub name: String,
    /// What it is for.
    pub description: String,
    /// The steps, in order.
    pub actions: Vec<Action>,
    /// The file as it was given.
    pub text: String,
}

impl Plan {
    /// Reads and checks a sequence file.
    ///
    /// # Errors
    /// A message naming the file, the step and the key.
    pub fn load(path: &Path, config: &Config, max_level_um: f64) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("sequence file {}: {e}", path.display()))?;
        Self::parse(&text, config, max_level_um)
            .map_err(|e| format!("sequence file {}: {e}", path.display()))
    }

    /// Parses and checks a sequence from its TOML text against the
    /// machine's limits.
    ///
    /// # Errors
    /// What is wrong, naming the step (from 1) and the key.
    pub fn parse(text: &str, config: &Config, max_level_um: f64) -> Result<Self, String> {
        let f: File = toml::from_str(text).map_err(|e| e.to_string())?;
        if f.name.trim().is_empty() {
            return Err("name is empty".into());
        }
        if !(1..=MAX_SAMPLES).contains(&f.samples) {
            return Err(format!(
                "samples = {}: must be in 1..={MAX_SAMPLES}",
                f.samples
            ));
        }
        check_settle("settle_s", f.settle_s)?;
        if f.steps.is_empty() {
            return Err("no [[step]]: at least one is needed".into());
        }
        let mut actions = Vec::new();
        let mut weights = 0usize;
        for (i, spec) in f.steps.into_iter().enumerate() {
            let at = |e: String| format!("step {}: {e}", i + 1);
            match spec {
                StepSpec::Home {} => actions.push(Action::Home),
                StepSpec::Identify {} => actions.push(Action::Identify),
                StepSpec::Blade { height_um, tilt_um } => {
                    if !(height_um.is_finite() && (0.0..=max_level_um).contains(&height_um)) {
                        return Err(at(format!(
                            "height_um = {height_um}: must be in 0..={max_level_um:.1} µm"
                        )));
                    }
                    if !(tilt_um.is_finite() && tilt_um.abs() <= max_level_um) {
                        return Err(at(format!(
                            "tilt_um = {tilt_um}: must be within ±{max_level_um:.1} µm"
                        )));
                    }
                    actions.push(Action::Blade { height_um, tilt_um });
                }
                StepSpec::Recoat {
                    velocity_mm_s,
                    layer_um,
                    travel_mm,
                    blade_height_um,
                } => {
                    let req = RecoatRequest {
                        velocity_mm_s,
                        layer_um,
                        travel_mm,
                        blade_height_um,
                        queue: true,
                    };
                    let params = req
                        .validate(config, max_level_um)
                        .map_err(|e| at(e.to_string()))?;
                    actions.push(Action::Recoat { params });
                }
                StepSpec::Wait { seconds } => {
                    if !(seconds.is_finite() && (0.0..=MAX_WAIT_S).contains(&seconds)) {
                        return Err(at(format!(
                            "seconds = {seconds}: must be in 0..={MAX_WAIT_S} s"
                        )));
                    }
                    actions.push(Action::Wait { seconds });
                }
                StepSpec::Prompt { message } => {
                    if message.trim().is_empty() {
                        return Err(at("message is empty".into()));
                    }
                    actions.push(Action::Prompt { message });
                }
                StepSpec::Record {
                    samples,
                    settle_s,
                    mass_g,
                    axis,
                    position,
                } => {
                    let samples = samples.unwrap_or(f.samples);
                    if !(1..=MAX_SAMPLES).contains(&samples) {
                        return Err(at(format!(
                            "samples = {samples}: must be in 1..={MAX_SAMPLES}"
                        )));
                    }
                    let settle_s = settle_s.unwrap_or(f.settle_s);
                    check_settle("settle_s", settle_s).map_err(at)?;
                    let weight = match (mass_g, axis, position) {
                        (None, None, None) => None,
                        (Some(mass_g), Some(axis), Some(position)) => {
                            check_weight(mass_g, position).map_err(at)?;
                            weights += 1;
                            Some(calseq::Step {
                                axis,
                                position,
                                mass_g,
                                prompt: String::new(),
                            })
                        }
                        _ => {
                            return Err(at(
                                "mass_g, axis and position go together: give all three or none"
                                    .into(),
                            ));
                        }
                    };
                    actions.push(Action::Record {
                        samples,
                        settle_s,
                        weight,
                    });
                }
                StepSpec::Weights {
                    axis,
                    position,
                    masses_g,
                } => {
                    let group = calseq::Sequence {
                        samples: f.samples,
                        settle_s: f.settle_s,
                        groups: vec![calseq::Group {
                            axis,
                            position,
                            masses_g,
                        }],
                    };
                    let text = toml::to_string(&group).map_err(|e| at(e.to_string()))?;
                    let group = calseq::Sequence::parse(&text)
                        .map_err(|e| at(e.replace("group 1: ", "")))?;
                    for s in group.steps() {
                        actions.push(Action::Prompt {
                            message: s.prompt.clone(),
                        });
                        actions.push(Action::Record {
                            samples: f.samples,
                            settle_s: f.settle_s,
                            weight: Some(s),
                        });
                        weights += 1;
                    }
                }
                StepSpec::FitCalibration {} => {
                    if weights == 0 {
                        return Err(at(
                            "fit_calibration needs labelled readings (record with mass_g, or weights) before it"
                                .into(),
                        ));
                    }
                    actions.push(Action::FitCalibration);
                }
            }
            if actions.len() > MAX_STEPS {
                return Err(format!(
                    "more than {MAX_STEPS} steps once weights are expanded"
                ));
            }
        }
        Ok(Self {
            name: f.name,
            description: f.description,
            actions,
            text: text.to_string(),
        })
    }

    /// True if a step records labelled readings (the run keeps a
    /// `readings.csv`).
    pub fn has_weights(&self) -> bool {
        self.actions.iter().any(|a| {
            matches!(
                a,
                Action::Record {
                    weight: Some(_),
                    ..
                }
            )
        })
    }
}

fn check_settle(key: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && (0.0..=60.0).contains(&v) {
        Ok(())
    } else {
        Err(format!("{key} = {v}: must be in 0..=60 s"))
    }
}

fn check_weight(mass_g: f64, position: f64) -> Result<(), String> {
    if !(mass_g.is_finite() && (0.0..=5000.0).contains(&mass_g)) {
        return Err(format!("mass_g = {mass_g}: must be in 0..=5000 g"));
    }
    if !(position.is_finite() && (-1.0..=1.0).contains(&position)) {
        return Err(format!("position = {position}: must be in -1..=1"));
    }
    Ok(())
}

/// Where a sequence stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Accepted; waits for the jobs before it.
    Queued,
    /// Carrying out a step.
    Running,
    /// Waiting for the operator to confirm a prompt.
    WaitingForOperator,
    /// Every step done.
    Completed,
    /// A step failed; the steps after it were not carried out.
    Failed,
    /// Stopped or cancelled by the operator, or by shutdown.
    Aborted,
    /// The daemon stopped while it ran (found at start-up).
    Interrupted,
}

impl Phase {
    /// True once it can no longer change.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            Phase::Completed | Phase::Failed | Phase::Aborted | Phase::Interrupted
        )
    }
}

/// What became of one step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    /// Step number, from 1.
    pub step: usize,
    /// What it did.
    pub action: String,
    /// When it began (RFC 3339).
    pub started_at: String,
    /// When it ended.
    pub finished_at: String,
    /// `ok`, `failed` or `aborted`.
    pub outcome: String,
    /// The recoat run it made, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<u64>,
    /// What it produced (reading, files, fit) or why it failed.
    #[serde(default, skip_serializing_if = "serde_json::Value::is_null")]
    pub detail: serde_json::Value,
}

/// The progress of a sequence: stored as the `result` of its run (kind
/// `sequence`), returned by `GET /api/v1/sequences/{id}` and sent on the
/// live stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// The run id of the sequence.
    pub id: u64,
    /// Its name.
    pub name: String,
    /// Where it stands.
    pub state: Phase,
    /// Steps done (the current step's index, from 0).
    pub step: usize,
    /// Number of steps.
    pub steps: usize,
    /// The step being carried out.
    pub current: Option<String>,
    /// The prompt waiting for a confirmation.
    pub prompt: Option<String>,
    /// The weight the prompt asks for, when the next step records it.
    pub weight: Option<calseq::Step>,
    /// Every step done so far.
    pub log: Vec<StepLog>,
    /// The labelled readings, relative to the data directory.
    pub readings_file: Option<String>,
    /// The calibration stored by `fit_calibration`.
    pub calibration_id: Option<String>,
    /// Its file, relative to the data directory.
    pub calibration_file: Option<String>,
    /// The positioner model fitted by `identify`.
    pub positioner_model_file: Option<String>,
    /// Why it failed or was aborted.
    pub error: Option<String>,
}

impl Progress {
    /// A queued sequence.
    pub fn queued(id: u64, plan: &Plan) -> Self {
        Self {
            id,
            name: plan.name.clone(),
            state: Phase::Queued,
            step: 0,
            steps: plan.actions.len(),
            current: None,
            prompt: None,
            weight: None,
            log: Vec::new(),
            readings_file: None,
            calibration_id: None,
            calibration_file: None,
            positioner_model_file: None,
            error: None,
        }
    }
}

/// The operator's hold on the sequence being carried out.
#[derive(Debug, Default)]
pub struct Control {
    confirm: tokio::sync::Notify,
    cancel: tokio::sync::Notify,
    cancelled: AtomicBool,
    waiting: AtomicBool,
    /// Held while a prompt is opened (flag and stored state together) and
    /// while one is confirmed, so the two never interleave.
    gate: std::sync::Mutex<()>,
    reason: std::sync::Mutex<Option<String>>,
}

impl Control {
    /// Confirms the prompt waiting and calls `then` (to store the new
    /// state) before a new prompt can open; false if none is waiting.
    pub fn confirm(&self, then: impl FnOnce()) -> bool {
        let _g = self.gate.lock().unwrap_or_else(|e| e.into_inner());
        if self.waiting.swap(false, Ordering::SeqCst) {
            then();
            self.confirm.notify_one();
            true
        } else {
            false
        }
    }

    /// Ends the sequence at the next step boundary, or now if it waits;
    /// `why` goes into its error (the first reason given stays).
    pub fn cancel(&self, why: &str) {
        self.reason
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get_or_insert_with(|| why.to_string());
        self.cancelled.store(true, Ordering::SeqCst);
        self.cancel.notify_one();
    }

    /// True once cancelled.
    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::SeqCst)
    }

    fn reason(&self) -> String {
        self.reason
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
            .unwrap_or_else(|| "cancelled".into())
    }
}

/// Carries out one sequence.
pub struct Runner<'a> {
    /// The device task.
    pub device: &'a DeviceHandle,
    /// The run store.
    pub runs: &'a RunStore,
    /// Confirmations and cancellation.
    pub control: &'a Control,
    /// Device seconds per wall second (the simulation's time scale).
    pub time_scale: f64,
    /// Where progress is published for the live stream.
    pub publish: &'a tokio::sync::watch::Sender<Option<Progress>>,
}

/// What a step produced: the run it made and its details.
type StepOut = Result<(Option<u64>, serde_json::Value), String>;

impl Runner<'_> {
    /// Stores and publishes `p`; false if the run was closed meanwhile
    /// (by shutdown), in which case nothing is changed.
    fn save(&self, p: &Progress) -> bool {
        let state = match p.state {
            Phase::Queued => RunState::Queued,
            Phase::Running | Phase::WaitingForOperator => RunState::Running,
            Phase::Completed => RunState::Completed,
            Phase::Failed => RunState::Fault,
            Phase::Aborted => RunState::Aborted,
            Phase::Interrupted => RunState::Interrupted,
        };
        let progress = serde_json::to_value(p).expect("progress serializes");
        let r = if state.is_final() {
            self.runs
                .finish(p.id, state, p.error.clone(), |r| r.result = Some(progress))
        } else {
            self.runs
                .advance(p.id, state, |r| r.result = Some(progress))
        };
        let open = !matches!(r, Ok(None));
        if let Err(e) = r {
            tracing::error!(sequence = p.id, "cannot store the sequence's progress: {e}");
        }
        if open {
            self.publish.send_replace(Some(p.clone()));
        }
        open
    }

    /// Carries out `plan` as run `id` (stored `queued`, kind `sequence`).
    pub async fn run(&self, id: u64, plan: &Plan) -> Progress {
        let mut p = Progress::queued(id, plan);
        p.state = Phase::Running;
        let data_dir = self.runs.data_dir().to_path_buf();
        let seq_file = self.runs.run_dir(id).join("sequence.toml");
        let mut log = None;
        let prepared = std::fs::write(&seq_file, &plan.text)
            .map_err(|e| format!("{}: {e}", seq_file.display()))
            .and_then(|()| {
                if plan.has_weights() {
                    let name = format!("runs/{id}/readings.csv");
                    let l = ReadingsLog::create(&data_dir, &name)
                        .map_err(|e| format!("{name}: {e}"))?;
                    p.readings_file = Some(name);
                    log = Some(l);
                }
                Ok(())
            });
        if let Err(e) = prepared {
            return self.end(p, Phase::Failed, e);
        }
        tracing::info!(sequence = id, name = %plan.name, steps = plan.actions.len(), "sequence started");
        if !self.save(&p) {
            return p;
        }
        for (i, action) in plan.actions.iter().enumerate() {
            if self.control.is_cancelled() {
                let why = format!("{} before step {}", self.control.reason(), i + 1);
                return self.end(p, Phase::Aborted, why);
            }
            p.step = i;
            p.current = Some(action.describe());
            if !self.save(&p) {
                return p;
            }
            let started_at = now_rfc3339();
            if let Action::Prompt { .. } = action {
                p.weight = match plan.actions.get(i + 1) {
                    Some(Action::Record {
                        weight: Some(w), ..
                    }) => Some(w.clone()),
                    _ => None,
                };
            }
            let out = self.step(&mut p, action, log.as_mut()).await;
            p.weight = None;
            let (outcome, run, detail) = match &out {
                Ok((run, d)) => ("ok", *run, d.clone()),
                Err(e) if self.control.is_cancelled() => ("aborted", None, json!(e)),
                Err(e) => ("failed", None, json!(e)),
            };
            tracing::info!(
                sequence = id,
                step = i + 1,
                outcome,
                "{}",
                action.describe()
            );
            p.log.push(StepLog {
                step: i + 1,
                action: action.describe(),
                started_at,
                finished_at: now_rfc3339(),
                outcome: outcome.into(),
                run,
                detail,
            });
            if let Err(e) = out {
                let (phase, why) = if self.control.is_cancelled() {
                    (Phase::Aborted, self.control.reason())
                } else {
                    (Phase::Failed, e)
                };
                let why = format!("step {} ({}): {why}", i + 1, action.describe());
                return self.end(p, phase, why);
            }
        }
        p.step = plan.actions.len();
        p.current = None;
        p.state = Phase::Completed;
        self.save(&p);
        tracing::info!(sequence = id, "sequence completed");
        p
    }

    fn end(&self, mut p: Progress, phase: Phase, why: String) -> Progress {
        tracing::warn!(sequence = p.id, "sequence ended {phase:?}: {why}");
        p.state = phase;
        p.current = None;
        p.prompt = None;
        p.error = Some(why);
        self.save(&p);
        p
    }

    /// Waits for `notify` or a cancellation; false if cancelled.
    async fn hold(&self, wait: impl std::future::Future<Output = ()>) -> bool {
        if self.control.is_cancelled() {
            return false;
        }
        tokio::select! {
            () = wait => !self.control.is_cancelled(),
            () = self.control.cancel.notified() => false,
        }
    }

    async fn step(
        &self,
        p: &mut Progress,
        action: &Action,
        log: Option<&mut ReadingsLog>,
    ) -> StepOut {
        let show = |e: &dyn std::fmt::Display| e.to_string();
        match action {
            Action::Home => {
                self.device.home().await.map_err(|e| show(&e))?;
                Ok((None, serde_json::Value::Null))
            }
            Action::Blade { height_um, tilt_um } => {
                let r = self
                    .device
                    .set_blade(*height_um, *tilt_um)
                    .await
                    .map_err(|e| show(&e))?;
                Ok((None, json!(r)))
            }
            Action::Identify => {
                let r = self.device.identify().await.map_err(|e| show(&e))?;
                p.positioner_model_file.clone_from(&r.model_file);
                Ok((None, json!(r)))
            }
            Action::Recoat { params } => {
                let rec = self
                    .runs
                    .create_kind("recoat", Some(*params), |r| r.sequence_id = Some(p.id))
                    .map_err(|e| show(&e))?;
                let run = rec.id;
                if let Err(e) = self.device.run_queued(run, *params).await {
                    let _ =
                        self.runs
                            .not_started(run, RunState::Fault, format!("not started: {e}"));
                    return Err(format!("run {run} not started: {e}"));
                }
                let r = crate::jobs::wait_final(self.runs, run).await;
                if r.state != RunState::Completed {
                    return Err(format!(
                        "run {run} ended {}: {}",
                        json!(r.state).as_str().unwrap_or("?"),
                        r.message.unwrap_or_default()
                    ));
                }
                Ok((
                    Some(run),
                    json!({ "state": r.state, "summary": r.summary, "trace_file": r.trace_file }),
                ))
            }
            Action::Wait { seconds } => {
                let wall = std::time::Duration::from_secs_f64(seconds / self.time_scale);
                if self.hold(tokio::time::sleep(wall)).await {
                    Ok((None, serde_json::Value::Null))
                } else {
                    Err("cancelled during the wait".into())
                }
            }
            Action::Prompt { message } => {
                p.state = Phase::WaitingForOperator;
                p.prompt = Some(message.clone());
                {
                    let _g = self.control.gate.lock().unwrap_or_else(|e| e.into_inner());
                    self.save(p);
                    self.control.waiting.store(true, Ordering::SeqCst);
                }
                let confirmed = self.hold(self.control.confirm.notified()).await;
                self.control.waiting.store(false, Ordering::SeqCst);
                p.state = Phase::Running;
                p.prompt = None;
                if confirmed {
                    Ok((None, json!({ "confirmed_at": now_rfc3339() })))
                } else {
                    Err("cancelled at the prompt".into())
                }
            }
            Action::Record {
                samples,
                settle_s,
                weight,
            } => {
                let r = self.device.measure_bridges(*samples, *settle_s).await?;
                if let (Some(w), Some(log)) = (weight, log) {
                    log.append(w, &r)?;
                }
                let mut d = json!(r);
                if let Some(w) = weight {
                    d["mass_g"] = json!(w.mass_g);
                    d["axis"] = json!(w.axis);
                    d["position"] = json!(w.position);
                }
                Ok((None, d))
            }
            Action::FitCalibration => {
                let log = log.ok_or("no readings file")?;
                let r = log.fit_and_store(self.runs.data_dir())?;
                p.calibration_id = Some(r.calibration_id.clone());
                p.calibration_file = Some(r.calibration_file.clone());
                Ok((
                    None,
                    json!({
                        "calibration_id": r.calibration_id,
                        "calibration_file": r.calibration_file,
                        "readings_file": log.name(),
                    }),
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Plan, String> {
        Plan::parse(text, &Config::default(), 60.0)
    }

    #[test]
    fn shipped_sequences_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sequences");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            let plan = Plan::load(&p, &Config::default(), 60.0).unwrap();
            assert!(!plan.actions.is_empty());
            n += 1;
        }
        assert_eq!(n, 3);
        let cal = Plan::load(
            &dir.join("force-calibration.toml"),
            &Config::default(),
            60.0,
        )
        .unwrap();
        // Home, then 6 groups (3 positions × 2 axes) of a zero reading and
        // 6 weights, each reading a prompt and a record, then the fit.

        assert_eq!(cal.actions.len(), 1 + 6 * 7 * 2 + 1);
        assert_eq!(cal.actions.last(), Some(&Action::FitCalibration));
        let v = Plan::load(&dir.join("velocity-study.toml"), &Config::default(), 60.0).unwrap();
        let speeds: Vec<f64> = v
            .actions
            .iter()
            .filter_map(|a| match a {
                Action::Recoat { params } => Some(params.velocity_mm_s),
                _ => None,
            })
            .collect();
        assert_eq!(speeds, [10.0, 25.0, 50.0, 100.0]);
    }

    #[test]
    fn bad_steps_are_named() {
        for (text, want) in [
            ("name = 'x'", "no [[step]]"),
            ("name = 'x'\n[[step]]\ndo = 'fly'", "fly"),
            ("name = 'x'\n[[step]]\ndo = 'home'\nspeed = 3", "speed"),
            (
                "name = 'x'\n[[step]]\ndo = 'home'\n[[step]]\ndo = 'recoat'\nvelocity_mm_s = 900\nlayer_um = 50",
                "step 2: velocity_mm_s",
            ),
            (
                "name = 'x'\n[[step]]\ndo = 'wait'\nseconds = -1",
                "step 1: seconds = -1",
            ),
            (
                "name = 'x'\n[[step]]\ndo = 'record'\nmass_g = 10",
                "step 1: mass_g, axis and position go together",
            ),
            (
                "name = 'x'\n[[step]]\ndo = 'fit_calibration'",
                "step 1: fit_calibration needs labelled readings",
            ),
            (
                "name = 'x'\n[[step]]\ndo = 'weights'\naxis = 'normal'\nposition = 3\nmasses_g = [1]",
                "step 1: position = 3",
            ),
            (
                "name = 'x'\n[[step]]\ndo = 'blade'\nheight_um = 500",
                "step 1: height_um = 500",
            ),
        ] {
            let e = parse(text).unwrap_err();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn weights_expand_to_prompts_and_labelled_records() {
        let plan = parse(
            "name = 'w'\nsamples = 10\n[[step]]\ndo = 'weights'\naxis = 'shear'\nposition = 0\nmasses_g = [50, 70]\n[[step]]\ndo = 'fit_calibration'",
        )
        .unwrap();
        let masses: Vec<f64> = plan
            .actions
            .iter()
            .filter_map(|a| match a {
                Action::Record {
                    weight: Some(w),
                    samples: 10,
                    ..
                } => Some(w.mass_g),
                _ => None,
            })
            .collect();
        assert_eq!(masses, [0.0, 50.0, 70.0]);
        assert!(matches!(&plan.actions[2], Action::Prompt { message } if message.contains("50 g")));
        assert!(plan.has_weights());
    }
}
