//! The daemon's configuration: one TOML file, validated as a whole at start.
//!
//! Every key has a default, so a file only needs what differs; unknown keys
//! are errors (a misspelt key must not silently fall back to a default).

use std::net::IpAddr;
use std::path::{Path, PathBuf};

use hal::bridge::{BRIDGES, SampleRate};
use hal::daqmx::{BridgeSettings, BridgeType, PiezoChannels};
use hal::piezo::PiezoLimits;
use hal::stepper::AxisLimits;
use serde::Deserialize;
use sim_hal::{MachineSpec, SimParamError, SimParams};

mod daq;
#[cfg(test)]
mod tests;
mod validate;

/// Why a configuration could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this schema.
    #[error("config file {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said, with the line and key.
        message: String,
    },
    /// A value outside its allowed range.
    #[error("config key `{key}` = {value}: {allowed}")]
    Invalid {
        /// Dotted key, e.g. `axis.max_velocity_mm_s`.
        key: &'static str,
        /// The value found.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// A parameter of the simulated machine (`[sim]`) outside its allowed
    /// range; displayed as [`ConfigError::Invalid`] is, with the key below
    /// `sim`.
    #[error("config key `sim.{}` = {}: {}", .0.field, .0.value, .0.allowed)]
    Sim(SimParamError),
    /// A layer-monitor setting (`[monitor]`) out of range: the key, its
    /// value and what is allowed.
    #[error("config key {0}")]
    Monitor(String),
}

/// The whole configuration.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// HTTP server and data storage.
    pub daemon: DaemonConfig,
    /// Which machine to drive.
    pub machine: MachineConfig,
    /// The horizontal axis.
    pub axis: AxisConfig,
    /// The blade piezos.
    pub piezo: PiezoConfig,
    /// The strain-gauge bridges.
    pub bridges: BridgeConfig,
    /// Bridge-to-force calibration.
    pub calibration: CalibrationConfig,
    /// Recoat cycle settings and limits.
    pub recoat: RecoatConfig,
    /// The blade positioner.
    pub positioner: PositionerConfig,
    /// The collision monitor.
    pub collision: CollisionConfig,
    /// Trace recording and the live stream.
    pub recording: RecordingConfig,
    /// API tokens.
    pub auth: crate::auth::AuthConfig,
    /// TinyG serial line (hardware backend).
    pub tinyg: Option<TinygConfig>,
    /// DAQ channel names (hardware backend).
    pub daq: Option<DaqConfig>,
    /// The simulated machine (sim backend).
    pub sim: SimParams,
    /// The layer monitor's defaults for every print.
    pub monitor: crate::monitor::MonitorSettings,
}

/// HTTP server and data storage.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    /// Address to listen on.
    pub listen: IpAddr,
    /// TCP port; 0 picks a free one.
    pub port: u16,
    /// Where runs and traces are stored (relative to the working directory).
    pub data_dir: PathBuf,
    /// The sequences a request may name (`{"name": …}` at
    /// `POST /api/v1/sequences` and `POST /api/v1/calibration/sequence`):
    /// `NAME.toml` files in this directory, relative to the working
    /// directory. Requests never name a path.
    pub sequences_dir: PathBuf,
    /// Host names (or addresses) the daemon answers to besides `localhost`,
    /// `127.0.0.1` and `[::1]`, without the port: a request whose `Host`
    /// is none of them is refused (DNS rebinding).
    pub allowed_hosts: Vec<String>,
    /// Origins (`scheme://host[:port]`) besides the daemon's own whose
    /// requests are accepted; a request carrying any other `Origin` is
    /// refused.
    pub allowed_origins: Vec<String>,
    /// Most connections open at once (also kept below the open-file limit);
    /// at the cap the oldest connection that is not being answered is
    /// closed for a new one.
    pub max_connections: usize,
    /// Longest time a client may take to send a request's headers, and
    /// longest idle time of a kept-alive connection, seconds.
    pub header_timeout_s: f64,
    /// Longest time a client may take to send a whole request body, seconds.
    pub body_timeout_s: f64,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        Self {
            listen: IpAddr::from([127, 0, 0, 1]),
            port: 8470,
            data_dir: PathBuf::from("data"),
            sequences_dir: PathBuf::from("config/sequences"),
            allowed_hosts: Vec::new(),
            allowed_origins: Vec::new(),
            max_connections: 512,
            header_timeout_s: 10.0,
            body_timeout_s: 30.0,
        }
    }
}

/// Which machine backs the devices.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// The simulated machine.
    #[default]
    Sim,
    /// The HAMR recoater's TinyG and NI DAQ.
    Hardware,
}

/// Which machine to drive.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MachineConfig {
    /// `sim` or `hardware`.
    pub backend: Backend,
}

/// The horizontal axis.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AxisConfig {
    /// Length of a recoat pass from home, mm.
    pub travel_mm: f64,
    /// Lower soft limit, mm.
    pub soft_min_mm: f64,
    /// Upper soft limit, mm.
    pub soft_max_mm: f64,
    /// Fastest allowed feed, mm/s.
    pub max_velocity_mm_s: f64,
    /// Slowest pass a request may ask for, mm/s. The thesis's velocity
    /// study runs 1 to 10 × V0 with V0 = 10 mm/s (section 5, Figure 5.12);
    /// 5 mm/s leaves room below it without letting a pass creep.
    pub min_velocity_mm_s: f64,
    /// Longest pass a request may ask for, s (travel ÷ velocity); without
    /// it, [`AxisConfig::max_pass_s`] derives one from the travel and the
    /// slowest velocity.
    #[serde(rename = "max_pass_s")]
    pub max_pass_s_set: Option<f64>,
}

/// Margin of the derived longest pass over travel ÷ slowest velocity: a
/// pass of the configured travel at the slowest velocity, or one a quarter
/// longer, is accepted.
pub const PASS_MARGIN: f64 = 1.25;

impl AxisConfig {
    /// The longest pass a request may ask for, s: `axis.max_pass_s`, or
    /// [`PASS_MARGIN`] × travel ÷ slowest velocity.
    pub fn max_pass_s(&self) -> f64 {
        self.max_pass_s_set
            .unwrap_or(PASS_MARGIN * self.travel_mm / self.min_velocity_mm_s)
    }
}

impl Default for AxisConfig {
    fn default() -> Self {
        Self {
            travel_mm: 310.0,
            soft_min_mm: 0.0,
            soft_max_mm: 320.0,
            max_velocity_mm_s: 150.0,
            min_velocity_mm_s: 5.0,
            max_pass_s_set: None,
        }
    }
}

/// The blade piezos and their amplifier.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PiezoConfig {
    /// Amplifier gain, V at the stack per V at the DAQ.
    pub amplifier_gain: f64,
    /// Largest rate of change of a DAQ output, V/s.
    pub slew_v_per_s: f64,
    /// Measured left stroke at full scale, µm.
    pub stroke_left_um: f64,
    /// Measured right stroke at full scale, µm.
    pub stroke_right_um: f64,
    /// Left transfer function on rising voltage, µm per V at the stack.
    pub rise_left_um_per_v: f64,
    /// Right transfer function on rising voltage, µm per V at the stack.
    pub rise_right_um_per_v: f64,
}

impl Default for PiezoConfig {
    fn default() -> Self {
        Self {
            amplifier_gain: 15.0,
            slew_v_per_s: 50.0,
            stroke_left_um: 63.8,
            stroke_right_um: 72.5,
            rise_left_um_per_v: 0.4545,
            rise_right_um_per_v: 0.5102,
        }
    }
}

/// The strain-gauge bridges.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeConfig {
    /// N in 50 kS/s ÷ N.
    pub sample_rate_divisor: u8,
    /// Block-averaging factor of the recorded trace.
    pub decimation: usize,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            sample_rate_divisor: 1,
            decimation: 50,
        }
    }
}

/// Combined bridge sensitivities (sum of both flexures).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// A calibration from `recoater force fit`; without one, the combined
    /// transfer functions below are used.
    pub file: Option<PathBuf>,
    /// The weight sequence `POST /api/v1/calibration/sequence` runs unless
    /// the request names another.
    pub sequence_file: PathBuf,
    /// Sum of the two normal bridges, µV per N of downward load.
    pub normal_uv_per_n: f64,
    /// Sum of the two shear bridges, µV per N of shear load.
    pub shear_uv_per_n: f64,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            file: None,
            sequence_file: PathBuf::from("config/calibration-sequence.toml"),
            normal_uv_per_n: -32.7,
            shear_uv_per_n: 20.9,
        }
    }
}

/// Recoat cycle settings and the limits of its parameters.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecoatConfig {
    /// Thinnest layer accepted, µm.
    pub layer_min_um: f64,
    /// Thickest layer accepted, µm.
    pub layer_max_um: f64,
    /// Blade-mount height for a pass unless the request sets one, µm down.
    pub blade_height_um: f64,
    /// Length of the tare measurement before each pass, s.
    pub tare_s: f64,
}

impl Default for RecoatConfig {
    fn default() -> Self {
        Self {
            layer_min_um: 20.0,
            layer_max_um: 200.0,
            blade_height_um: 30.0,
            tare_s: 0.2,
        }
    }
}

/// The collision monitor: limits on the blade forces during a pass.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionConfig {
    /// Largest |Fx| allowed, N.
    pub max_fx_n: f64,
    /// Largest |Fz| allowed, N.
    pub max_fz_n: f64,
    /// Fastest allowed rise of |F| between samples, N/s.
    pub max_rate_n_per_s: f64,
}

impl Default for CollisionConfig {
    fn default() -> Self {
        Self {
            max_fx_n: 1.0,
            max_fz_n: 1.0,
            max_rate_n_per_s: 500.0,
        }
    }
}

/// Trace recording and the consumers of the acquisition pipeline.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// Also record every undecimated bridge sample (`raw.bin` beside the
    /// trace); about 0.8 MB/s at 50 kS/s.
    pub raw: bool,
    /// Longest time a recorded sample stays in memory before it reaches
    /// the trace file, s.
    pub flush_interval_s: f64,
    /// Queue of the trace recorder, in batches of
    /// [`crate::acquisition::BATCH_S`] of samples.
    pub recorder_queue_batches: usize,
    /// Queue of each live subscriber, in batches.
    pub live_queue_batches: usize,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        Self {
            raw: false,
            flush_interval_s: 0.5,
            recorder_queue_batches: 512,
            live_queue_batches: 100,
        }
    }
}

/// The blade positioner.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionerConfig {
    /// Model file from `recoater positioner fit`; without one, the
    /// rising-voltage transfer functions are used as a linear model.
    pub model_file: Option<PathBuf>,
}

/// The TinyG serial line.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TinygConfig {
    /// Serial device path.
    pub port: String,
    /// Baud rate.
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Status report interval asked of the board (`si`), ms; the firmware's
    /// minimum is 100.
    #[serde(default = "default_status_interval_ms")]
    pub status_interval_ms: u32,
    /// No status report for this long while the axis moves trips the
    /// watchdog (feedhold and queue flush, the run ends), ms. Left out:
    /// ten report intervals, at least 1000.
    #[serde(default)]
    pub watchdog_ms: Option<u64>,
}

fn default_baud() -> u32 {
    115_200
}

fn default_status_interval_ms() -> u32 {
    100
}

impl TinygConfig {
    /// The driver's settings for this section.
    pub fn settings(&self, limits: hal::stepper::AxisLimits) -> hal::tinyg::TinygSettings {
        self.apply(hal::tinyg::TinygSettings::new(&self.port, limits))
    }

    /// Applies this section's timings (not the port) to `s`.
    pub fn apply(&self, mut s: hal::tinyg::TinygSettings) -> hal::tinyg::TinygSettings {
        s.baud = self.baud;
        s.status_interval_ms = self.status_interval_ms;
        s.watchdog = self.watchdog_ms.map(std::time::Duration::from_millis);
        s
    }
}

/// The NI DAQ devices (hardware backend): the library, channel names and
/// the bridge module's settings. The bridge sample rate is
/// `bridges.sample_rate_divisor`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaqConfig {
    /// The NI-DAQmx shared library; without it, `libnidaqmx.so` and then
    /// `libnidaqmx.so.1` on the loader's search path.
    #[serde(default)]
    pub library: Option<PathBuf>,
    /// Analog output of the left piezo amplifier, e.g. `Dev1/ao0`.
    pub piezo_left: String,
    /// Analog output of the right piezo amplifier, e.g. `Dev1/ao1`.
    pub piezo_right: String,
    /// Bridge input channels in bridge order (normal left, normal right,
    /// shear left, shear right), e.g. `cDAQ1Mod1/ai0:3`.
    pub bridges: String,
    /// Wiring of each bridge in the same order, `half` or `full`.
    #[serde(default = "default_bridge_types")]
    pub bridge_types: [BridgeType; BRIDGES],
    /// Internal bridge excitation, V: one of the NI-9237's settings (2.0,
    /// 2.5, 3.3, 5.0, 10.0 V) whose power for the bridges as wired stays
    /// within the module's 150 mW (docs/hardware.md).
    #[serde(default = "default_excitation_v")]
    pub excitation_v: f64,
    /// Nominal bridge resistance, Ω (also sets the excitation power).
    #[serde(default = "default_nominal_resistance_ohm")]
    pub nominal_resistance_ohm: f64,
    /// Expected bridge output range, ± mV/V (sets the module's gain).
    #[serde(default = "default_range_mv_per_v")]
    pub range_mv_per_v: f64,
    /// Samples per channel in each block read from the driver.
    #[serde(default = "default_samples_per_read")]
    pub samples_per_read: usize,
    /// The driver's input buffer, samples per channel, set with
    /// `DAQmxCfgInputBuffer` (without it DAQmx would allocate at least
    /// 100 kS per channel at 50 kS/s); a reader this far behind loses data
    /// (reported as lost samples of the run).
    #[serde(default = "default_buffer_samples")]
    pub buffer_samples: u64,
}

fn default_bridge_types() -> [BridgeType; BRIDGES] {
    [
        BridgeType::Half,
        BridgeType::Half,
        BridgeType::Full,
        BridgeType::Full,
    ]
}

/// 3.3 V: the highest NI-9237 setting within its power budget for the
/// HAMR bridges (two half and two full bridges of 350 Ω draw 94 mW).
fn default_excitation_v() -> f64 {
    3.3
}

fn default_nominal_resistance_ohm() -> f64 {
    350.0
}

fn default_range_mv_per_v() -> f64 {
    7.8
}

fn default_samples_per_read() -> usize {
    100
}

fn default_buffer_samples() -> u64 {
    50_000
}

impl DaqConfig {
    /// The piezo output channels.
    pub fn piezo_channels(&self) -> PiezoChannels {
        PiezoChannels {
            left: self.piezo_left.clone(),
            right: self.piezo_right.clone(),
        }
    }

    /// The bridge task's settings at `sample_rate`.
    pub fn bridge_settings(&self, sample_rate: SampleRate) -> BridgeSettings {
        BridgeSettings {
            channels: self.bridges.clone(),
            bridge_types: self.bridge_types,
            excitation_v: self.excitation_v,
            nominal_resistance_ohm: self.nominal_resistance_ohm,
            range_mv_per_v: self.range_mv_per_v,
            sample_rate,
            samples_per_read: self.samples_per_read,
            buffer_samples: self.buffer_samples,
        }
    }
}

impl Config {
    /// Reads and validates a configuration file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file, or the key and its allowed range.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let config: Config = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// The highest blade-mount height both piezos reach with the rising
    /// transfer functions at 10 V, µm.
    pub fn max_blade_height_um(&self) -> f64 {
        let p = &self.piezo;
        let full = 10.0 * p.amplifier_gain;
        (p.rise_left_um_per_v * full).min(p.rise_right_um_per_v * full)
    }

    /// The axis limits drivers enforce.
    pub fn axis_limits(&self) -> AxisLimits {
        AxisLimits {
            min_mm: self.axis.soft_min_mm,
            max_mm: self.axis.soft_max_mm,
            max_feed_mm_s: self.axis.max_velocity_mm_s,
        }
    }

    /// The piezo output limits drivers enforce.
    pub fn piezo_limits(&self) -> PiezoLimits {
        PiezoLimits {
            min_v: 0.0,
            max_v: 10.0,
            slew_v_per_s: self.piezo.slew_v_per_s,
            amplifier_gain: self.piezo.amplifier_gain,
        }
    }

    /// The bridge sample rate.
    pub fn sample_rate(&self) -> SampleRate {
        SampleRate::from_divisor(self.bridges.sample_rate_divisor).expect("validated divisor")
    }

    /// Machine facts for the simulated machine.
    pub fn machine_spec(&self) -> MachineSpec {
        MachineSpec {
            axis: self.axis_limits(),
            piezo: self.piezo_limits(),
            sample_rate: self.sample_rate(),
            stroke_left_um: self.piezo.stroke_left_um,
            stroke_right_um: self.piezo.stroke_right_um,
        }
    }
}
