//! A real daemon in a subprocess, on a free port, with its own data
//! directory, and small HTTP helpers.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// A weight-calibration session like the thesis's on the simulated
/// machine's flexures, as `recoater force fit` reads it: unloaded readings
/// between weights, normal 1–50 g and shear 50–150 g at each position.
pub fn weight_calibration_csv(positions: &[f64]) -> String {
    use std::fmt::Write as _;
    let r = sim_hal::flexure::FlexureResponse::default();
    let mut s = String::from(
        "t_s,mass_g,axis,position,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv\n",
    );
    let mut t = 0.0;
    for &p in positions {
        for (axis, masses) in [
            ("normal", [1.0, 2.0, 5.0, 10.0, 20.0, 50.0]),
            ("shear", [50.0, 70.0, 90.0, 110.0, 130.0, 150.0]),
        ] {
            for m in masses {
                let f = m * 1e-3 * 9.80665;
                let uv = if axis == "normal" {
                    r.bridges_uv(0.0, -f, p)
                } else {
                    r.bridges_uv(f, 0.0, p)
                };
                t += 1.0;
                writeln!(s, "{t},0,{axis},{p},0,0,0,0").unwrap();
                t += 1.0;
                writeln!(
                    s,
                    "{t},{m},{axis},{p},{},{},{},{}",
                    uv[0], uv[1], uv[2], uv[3]
                )
                .unwrap();
            }
        }
    }
    s
}

/// Polls `GET /api/v1/prints/{id}` until `cond` holds (at most `secs`),
/// and returns the print.
pub fn wait_print(
    d: &Daemon,
    id: u64,
    what: &str,
    secs: u64,
    cond: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let p = d.get_json(&format!("/api/v1/prints/{id}"));
        if cond(&p) {
            return p;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}: {p}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn default_config() -> PathBuf {
    root().join("config/default.toml")
}

/// `config` (a configuration file's text) with the simulated bed's forces
/// from the closed-form heap model (`sim.powder.model = "analytic"`)
/// instead of DEM windows. For tests whose verdicts are sized to a
/// deterministic plant: the layer monitor's on 40 µm layers, thinner than
/// the medium powder's largest grains, where a DEM window's shear is a few
/// particle events (its mean varies tenfold between seeds and its spread
/// exceeds its mean; docs/dem.md). The DEM path of the machine is covered
/// by the recoat-cycle and DEM daemon tests.
pub fn with_analytic_powder(config: &str) -> String {
    assert!(
        config.contains("\nmodel = \"dem\""),
        "default.toml no longer sets sim.powder.model = \"dem\""
    );
    config.replacen("\nmodel = \"dem\"", "\nmodel = \"analytic\"", 1)
}

/// Writes `dir/analytic.toml`, the default configuration with
/// [`with_analytic_powder`], and returns its path.
pub fn analytic_config(dir: &std::path::Path) -> PathBuf {
    let text = std::fs::read_to_string(default_config()).unwrap();
    let p = dir.join("analytic.toml");
    std::fs::write(&p, with_analytic_powder(&text)).unwrap();
    p
}

/// Writes `dir/auth.toml`: the default configuration with API tokens
/// (name, role, token; the file keeps their SHA-256) and returns its path.
pub fn config_with_tokens(dir: &std::path::Path, tokens: &[(&str, &str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(default_config()).unwrap();
    for (name, role, token) in tokens {
        text.push_str(&format!(
            "\n[[auth.tokens]]\nname = \"{name}\"\nrole = \"{role}\"\nsha256 = \"{}\"\n",
            recoater::auth::hash_token(token)
        ));
    }
    let p = dir.join("auth.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// The DEM window cache the test daemons share (`serve --dem-cache`): a
/// layer and velocity is simulated once per build directory, not once per
/// test.
pub fn shared_dem_cache() -> PathBuf {
    PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("dem-cache")
}

/// The backend the test daemons run on: unset, the simulated machine;
/// `RECOATER_TEST_BACKEND=daqmx`, the hardware backend with the NI DAQ
/// through the stand-in DAQmx library and the axis through the TinyG
/// driver and an emulated board on a pseudo-terminal (`.ci/run` runs the
/// foundation's suites both ways).
pub fn hardware_backend() -> bool {
    std::env::var("RECOATER_TEST_BACKEND").is_ok_and(|v| v == "daqmx")
}

/// A stand-in DAQ and an emulated TinyG, and `config` rewritten to use
/// them (`machine.backend = "hardware"`, `[tinyg]`, `[daq]`); every other
/// setting stays.
pub struct HardwareRig {
    pub config: PathBuf,
    pub dir: tempfile::TempDir,
    _emu: sim_hal::tinyg_emu::TinygEmulator,
    _rt: tokio::runtime::Runtime,
}

impl HardwareRig {
    pub fn new(config: &Path) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let lib = test_support::daqmx_standin::install(&dir.path().join("daq")).unwrap();
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let base = recoater::config::Config::load(config).unwrap();
        // The board's own plant runs in wall time, like the hardware.
        let machine = sim_hal::SimMachine::new(base.machine_spec(), sim_hal::SimParams::default());
        let emu = {
            let _ctx = rt.enter();
            machine
                .tinyg_emulator(sim_hal::tinyg_emu::EmulatorConfig::new(
                    dir.path().join("tinyg"),
                ))
                .unwrap()
        };
        let text = std::fs::read_to_string(config).unwrap();
        let mut t: toml::Table = toml::from_str(&text).unwrap();
        t.entry("machine")
            .or_insert(toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .unwrap()
            .insert("backend".into(), "hardware".into());
        let mut tinyg = toml::Table::new();
        tinyg.insert("port".into(), emu.path().display().to_string().into());
        t.insert("tinyg".into(), toml::Value::Table(tinyg));
        let daq: toml::Table = toml::from_str(&format!(
            r#"
library = "{}"
piezo_left = "Dev1/ao0"
piezo_right = "Dev1/ao1"
bridges = "cDAQ1Mod1/ai0:3"
bridge_types = ["half", "half", "full", "full"]
excitation_v = 3.3
nominal_resistance_ohm = 350.0
"#,
            lib.display()
        ))
        .unwrap();
        t.insert("daq".into(), toml::Value::Table(daq));
        let out = dir.path().join("hardware.toml");
        std::fs::write(&out, toml::to_string(&t).unwrap()).unwrap();
        Self {
            config: out,
            dir,
            _emu: emu,
            _rt: rt,
        }
    }
}

pub struct Daemon {
    pub child: Child,
    pub base: String,
    pub http: reqwest::blocking::Client,
    /// The stand-in DAQ and emulated board under a hardware-backend run.
    pub rig: Option<HardwareRig>,
}

impl Daemon {
    /// Starts `recoater serve` with the default config on port 0.
    pub fn start(data_dir: &Path, time_scale: f64) -> Self {
        Self::start_with(&default_config(), data_dir, time_scale, "model")
    }

    /// Starts the daemon with the axis behind `stepper` (`model` or
    /// `emulator`).
    pub fn start_stepper(data_dir: &Path, time_scale: f64, stepper: &str) -> Self {
        Self::start_with(&default_config(), data_dir, time_scale, stepper)
    }

    pub fn start_with(config: &Path, data_dir: &Path, time_scale: f64, stepper: &str) -> Self {
        Self::spawn(
            config,
            data_dir,
            time_scale,
            stepper,
            "warn",
            Stdio::inherit(),
        )
    }

    /// Starts the daemon with its own DEM window cache in `cache`.
    pub fn start_with_dem_cache(
        config: &Path,
        data_dir: &Path,
        time_scale: f64,
        cache: &Path,
    ) -> Self {
        Self::spawn_full(
            config,
            data_dir,
            time_scale,
            "model",
            ("warn", Stdio::inherit()),
            &[],
            cache,
        )
    }

    /// Starts with `RUST_LOG=debug`, the log going to `log`.
    #[allow(dead_code)]
    pub fn start_logged(config: &Path, data_dir: &Path, time_scale: f64, log: &Path) -> Self {
        let f = std::fs::File::create(log).unwrap();
        Self::spawn(
            config,
            data_dir,
            time_scale,
            "model",
            "debug",
            Stdio::from(f),
        )
    }

    /// Starts with `--log-json` at `RUST_LOG=info`, the log going to `log`.
    #[allow(dead_code)]
    pub fn start_json_logged(config: &Path, data_dir: &Path, log: &Path) -> Self {
        let f = std::fs::File::create(log).unwrap();
        Self::spawn_with(
            config,
            data_dir,
            5.0,
            "model",
            "info",
            Stdio::from(f),
            &["--log-json"],
        )
    }

    fn spawn(
        config: &Path,
        data_dir: &Path,
        time_scale: f64,
        stepper: &str,
        log_level: &str,
        stderr: Stdio,
    ) -> Self {
        Self::spawn_with(
            config,
            data_dir,
            time_scale,
            stepper,
            log_level,
            stderr,
            &[],
        )
    }

    fn spawn_with(
        config: &Path,
        data_dir: &Path,
        time_scale: f64,
        stepper: &str,
        log_level: &str,
        stderr: Stdio,
        extra: &[&str],
    ) -> Self {
        Self::spawn_full(
            config,
            data_dir,
            time_scale,
            stepper,
            (log_level, stderr),
            extra,
            &shared_dem_cache(),
        )
    }

    fn spawn_full(
        config: &Path,
        data_dir: &Path,
        time_scale: f64,
        stepper: &str,
        (log_level, stderr): (&str, Stdio),
        extra: &[&str],
        dem_cache: &Path,
    ) -> Self {
        // A configuration that already names the hardware (the DAQ tests'
        // own) is used as it is.
        let own_hardware = std::fs::read_to_string(config)
            .ok()
            .and_then(|t| toml::from_str::<toml::Table>(&t).ok())
            .is_some_and(|t| {
                t.get("machine")
                    .and_then(|m| m.get("backend"))
                    .and_then(|b| b.as_str())
                    == Some("hardware")
            });
        let rig = (hardware_backend() && !own_hardware).then(|| HardwareRig::new(config));
        let config = rig.as_ref().map_or(config, |r| r.config.as_path());
        let mut child = Command::new(env!("CARGO_BIN_EXE_recoater"))
            .args(extra)
            .args(["serve", "--config"])
            .arg(config)
            .args(["--port", "0", "--data-dir"])
            .arg(data_dir)
            .args(["--time-scale", &time_scale.to_string()])
            .args(["--sim-stepper", stepper])
            .env("RUST_LOG", log_level)
            .env("RECOATER_DEM_CACHE", dem_cache)
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("start recoater");
        let stdout = child.stdout.take().unwrap();
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).unwrap();
        let base = line
            .trim()
            .strip_prefix("recoater listening on ")
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .to_string();
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs(30))
            .build()
            .unwrap();
        if let Some(r) = &rig {
            // The devices open after the address is printed: wait until the
            // daemon has created its output task in the stand-in library.
            let t0 = Instant::now();
            while !test_support::daqmx_standin::calls(&r.dir.path().join("daq"))
                .unwrap_or_default()
                .iter()
                .any(|c| c["call"] == "DAQmxCreateAOVoltageChan")
            {
                assert!(
                    t0.elapsed() < Duration::from_secs(20),
                    "the daemon did not open the stand-in DAQ"
                );
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Self {
            child,
            base,
            http,
            rig,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    pub fn get(&self, path: &str) -> reqwest::blocking::Response {
        self.http.get(self.url(path)).send().unwrap()
    }

    pub fn get_json(&self, path: &str) -> Value {
        let r = self.get(path);
        assert!(r.status().is_success(), "GET {path}: {}", r.status());
        r.json().unwrap()
    }

    pub fn post_json(&self, path: &str, body: &Value) -> reqwest::blocking::Response {
        self.http.post(self.url(path)).json(body).send().unwrap()
    }

    pub fn put_json(&self, path: &str, body: &Value) -> reqwest::blocking::Response {
        self.http.put(self.url(path)).json(body).send().unwrap()
    }

    pub fn delete(&self, path: &str) -> reqwest::blocking::Response {
        self.http.delete(self.url(path)).send().unwrap()
    }

    pub fn post_raw(
        &self,
        path: &str,
        content_type: &str,
        body: &str,
    ) -> reqwest::blocking::Response {
        self.http
            .post(self.url(path))
            .header("content-type", content_type)
            .body(body.to_string())
            .send()
            .unwrap()
    }

    pub fn status(&self) -> Value {
        self.get_json("/api/v1/status")
    }

    /// Polls a run until `done` holds for it, or panics after `timeout`.
    pub fn wait_run(&self, id: u64, timeout: Duration, done: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            let r = self.get_json(&format!("/api/v1/recoats/{id}"));
            if done(&r) {
                return r;
            }
            assert!(t0.elapsed() < timeout, "run {id} did not get there: {r}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Polls the status until `cond` holds, or panics after `timeout`.
    pub fn wait_status(&self, timeout: Duration, cond: impl Fn(&Value) -> bool) -> Value {
        let t0 = Instant::now();
        loop {
            let s = self.status();
            if cond(&s) {
                return s;
            }
            assert!(t0.elapsed() < timeout, "status never got there: {s}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{sig}"), &self.child.id().to_string()])
            .status()
            .unwrap()
            .success();
        assert!(ok, "kill -{sig}");
    }

    /// Waits for the process to exit and returns its exit status.
    pub fn wait_exit(&mut self, timeout: Duration) -> std::process::ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(t0.elapsed() < timeout, "daemon did not exit");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A parsed trace.
pub struct Trace {
    /// t_s, x_mm, fx_n, fz_n and the four bridges.
    pub rows: Vec<[f64; 8]>,
    /// The position column (empty cells are `None`).
    pub positions: Vec<Option<f64>>,
}

impl Trace {
    pub fn parse(csv: &str) -> Self {
        let mut lines = csv.lines();
        assert_eq!(
            lines.next(),
            Some(
                "t_s,x_mm,fx_n,fz_n,normal_left_uv,normal_right_uv,shear_left_uv,shear_right_uv,position"
            )
        );
        let mut rows = Vec::new();
        let mut positions = Vec::new();
        for l in lines {
            let cells: Vec<&str> = l.split(',').collect();
            assert_eq!(cells.len(), 9, "{l}");
            let v: Vec<f64> = cells[..8].iter().map(|c| c.parse().unwrap()).collect();
            rows.push(v.try_into().unwrap());
            positions.push((!cells[8].is_empty()).then(|| cells[8].parse().unwrap()));
        }
        Self { rows, positions }
    }
}

/// Does what the current prompt of the guided weight calibration
/// (`/api/v1/calibration/sequence`) says on the simulated machine — places
/// the weight through the simulator's load endpoint, or takes it off —
/// confirms, and returns the session afterwards.
pub fn calibration_step(d: &Daemon, session: &Value) -> Value {
    let step = &session["current"];
    let mass = step["mass_g"].as_f64().unwrap();
    if mass == 0.0 {
        assert_eq!(d.delete("/api/v1/sim/load").status(), 200);
    } else {
        let r = d.put_json(
            "/api/v1/sim/load",
            &serde_json::json!({"mass_g": mass, "axis": step["axis"], "position": step["position"]}),
        );
        assert_eq!(r.status(), 200);
    }
    let r = d.post_json(
        "/api/v1/calibration/sequence/confirm",
        &serde_json::json!({}),
    );
    assert_eq!(r.status(), 200, "{}", r.text().unwrap());
    r.json().unwrap()
}

/// A guided weight calibration: three positions, both axes, two weights
/// each (18 readings, 200 samples each).
pub const WEIGHT_SEQUENCE: &str = include_str!("../fixtures/weight-sequence.toml");
