//! A stand-in for NI's `libnidaqmx.so`: the C functions the recoater's DAQ
//! backends call, with the same names and signatures, for tests on machines
//! without NI hardware.
//!
//! Every call is appended as one JSON object per line to a call log, with
//! its arguments and the status it returned. Analog input tasks produce
//! bridge samples in real time from a hardware-like sample clock and a
//! bounded buffer, so a reader that falls behind gets the real overrun
//! error. Faults are injected through a control file, re-read on every
//! call (so a test can change it while a daemon runs):
//!
//! ```text
//! remove_device = cDAQ1Mod1      # calls on tasks using it fail: device removed
//! overrun_on_read = 5            # the 5th read of a task reports an overrun
//! fail = DAQmxStartTask -50103   # that function returns that code
//! devices = Dev1,cDAQ1Mod1       # the devices that exist (this is the default)
//! ```
//!
//! The log is `$DAQMX_STANDIN_LOG` and the control file
//! `$DAQMX_STANDIN_CONTROL`; without them, `daqmx-calls.jsonl` and
//! `daqmx-control` in the directory that holds this library. Copies of the
//! library in different directories are therefore independent, even inside
//! one process.
//!
//! Known devices: `Dev1` (a USB-6211: `ao0`, `ao1`, `ai0`…`ai15`, outputs
//! ±10 V) and `cDAQ1Mod1` (an NI-9237: `ai0`…`ai3`, bridge channels).

// The functions' contract is NI-DAQmx's C API reference; restating it as a
// `# Safety` section on every export would add nothing.
#![allow(clippy::missing_safety_doc)]

use std::cell::RefCell;
use std::collections::HashMap;
use std::ffi::{CStr, c_char, c_int, c_void};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::{Duration, Instant};

type TaskHandle = *mut c_void;

// Values from NIDAQmx.h.
const VAL_VOLTS: i32 = 10348;
const VAL_VOLTS_PER_VOLT: i32 = 15896;
const VAL_MVOLTS_PER_VOLT: i32 = 15897;
const VAL_FULL_BRIDGE: i32 = 10182;
const VAL_HALF_BRIDGE: i32 = 10187;
const VAL_QUARTER_BRIDGE: i32 = 10270;
const VAL_INTERNAL: i32 = 10200;
const VAL_EXTERNAL: i32 = 10167;
const VAL_NONE: i32 = 10230;
const VAL_RISING: i32 = 10280;
const VAL_FALLING: i32 = 10171;
const VAL_CONT_SAMPS: i32 = 10123;
const VAL_FINITE_SAMPS: i32 = 10178;
const VAL_GROUP_BY_CHANNEL: u32 = 0;
const VAL_GROUP_BY_SCAN_NUMBER: u32 = 1;

// Error codes from NIDAQmx.h.
const ERR_DEVICE_REMOVED: i32 = -200045;
const ERR_INVALID_ATTRIBUTE_VALUE: i32 = -200077;
const ERR_INVALID_TASK: i32 = -200088;
const ERR_PHYSICAL_CHAN_DOES_NOT_EXIST: i32 = -200170;
const ERR_READ_BUFFER_TOO_SMALL: i32 = -200229;
const ERR_SAMPLES_NO_LONGER_AVAILABLE: i32 = -200279;
const ERR_SAMPLES_NOT_YET_AVAILABLE: i32 = -200284;
const ERR_NO_ACQ_STARTED: i32 = -200286;
const ERR_SAMPLE_VALUE_OUT_OF_RANGE: i32 = -200490;

/// Bridge output of each input channel at rest, V/V.
const BASE_V_PER_V: [f64; 4] = [1.5e-6, -1.0e-6, 2.2e-6, -1.7e-6];
/// Amplitude of the slow sine on every input channel, V/V.
const RIPPLE_V_PER_V: f64 = 0.1e-6;
/// Frequency of that sine, Hz.
const RIPPLE_HZ: f64 = 7.0;

#[derive(Debug, Clone)]
struct Channel {
    device: String,
    physical: String,
    min: f64,
    max: f64,
}

#[derive(Debug, Default)]
struct Task {
    name: String,
    ao: Vec<Channel>,
    ai: Vec<Channel>,
    rate_hz: Option<f64>,
    buffer_samples: u64,
    started: Option<Instant>,
    read_samples: u64,
    reads_total: u64,
    overrun: bool,
}

impl Task {
    fn devices(&self) -> impl Iterator<Item = &str> {
        self.ao.iter().chain(&self.ai).map(|c| c.device.as_str())
    }
}

#[derive(Default)]
struct State {
    next_handle: usize,
    tasks: HashMap<usize, Task>,
}

fn state() -> MutexGuard<'static, State> {
    static STATE: OnceLock<Mutex<State>> = OnceLock::new();
    STATE
        .get_or_init(Mutex::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner())
}

thread_local! {
    static LAST_ERROR: RefCell<String> = const { RefCell::new(String::new()) };
}

/// What the control file asks for.
#[derive(Debug, Default)]
struct Control {
    devices: Option<Vec<String>>,
    removed: Vec<String>,
    overrun_on_read: Option<u64>,
    fail: Vec<(String, i32)>,
}

impl Control {
    fn read() -> Self {
        let mut c = Control::default();
        let Ok(text) = std::fs::read_to_string(paths().control.as_path()) else {
            return c;
        };
        for line in text.lines() {
            let line = line.split('#').next().unwrap_or("").trim();
            let Some((key, value)) = line.split_once('=') else {
                continue;
            };
            let list = || value.split(',').map(|s| s.trim().to_string()).collect();
            match key.trim() {
                "devices" => c.devices = Some(list()),
                "remove_device" => c.removed = list(),
                "overrun_on_read" => c.overrun_on_read = value.trim().parse().ok(),
                "fail" => {
                    let mut it = value.split_whitespace();
                    if let (Some(f), Some(code)) =
                        (it.next(), it.next().and_then(|s| s.parse().ok()))
                    {
                        c.fail.push((f.to_string(), code));
                    }
                }
                _ => {}
            }
        }
        c
    }

    fn device_exists(&self, device: &str) -> bool {
        match &self.devices {
            Some(list) => list.iter().any(|d| d == device),
            None => device == "Dev1" || device == "cDAQ1Mod1",
        }
    }

    fn injected_failure(&self, call: &str) -> Option<i32> {
        self.fail.iter().find(|(f, _)| f == call).map(|&(_, c)| c)
    }
}

struct Paths {
    log: PathBuf,
    control: PathBuf,
}

#[repr(C)]
struct DlInfo {
    fname: *const c_char,
    fbase: *mut c_void,
    sname: *const c_char,
    saddr: *mut c_void,
}

unsafe extern "C" {
    fn dladdr(addr: *const c_void, info: *mut DlInfo) -> c_int;
}

/// The directory this library was loaded from.
fn own_dir() -> PathBuf {
    let mut info = DlInfo {
        fname: std::ptr::null(),
        fbase: std::ptr::null_mut(),
        sname: std::ptr::null(),
        saddr: std::ptr::null_mut(),
    };
    let anchor = own_dir as fn() -> PathBuf as *const c_void;
    // SAFETY: dladdr only reads the address and fills `info`.
    let ok = unsafe { dladdr(anchor, &mut info) } != 0 && !info.fname.is_null();
    if !ok {
        return PathBuf::from(".");
    }
    // SAFETY: dladdr returned a NUL-terminated path owned by the loader.
    let file = unsafe { CStr::from_ptr(info.fname) }.to_string_lossy();
    PathBuf::from(file.as_ref())
        .parent()
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("."))
}

fn paths() -> &'static Paths {
    static PATHS: OnceLock<Paths> = OnceLock::new();
    PATHS.get_or_init(|| {
        let dir = own_dir();
        Paths {
            log: std::env::var_os("DAQMX_STANDIN_LOG")
                .map(PathBuf::from)
                .unwrap_or_else(|| dir.join("daqmx-calls.jsonl")),
            control: std::env::var_os("DAQMX_STANDIN_CONTROL")
                .map(PathBuf::from)
                .unwrap_or_else(|| dir.join("daqmx-control")),
        }
    })
}

/// A JSON value for the call log.
enum J<'a> {
    S(&'a str),
    F(f64),
    I(i64),
    A(&'a [f64]),
}

fn push_json_str(out: &mut String, s: &str) {
    out.push('"');
    for ch in s.chars() {
        match ch {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
}

fn push_json_f64(out: &mut String, v: f64) {
    if v.is_finite() {
        let _ = write!(out, "{v:?}");
    } else {
        out.push_str("null");
    }
}

fn log_call(call: &str, args: &[(&str, J)], status: i32) {
    let mut line = String::from("{\"call\":");
    push_json_str(&mut line, call);
    for (key, value) in args {
        line.push(',');
        push_json_str(&mut line, key);
        line.push(':');
        match value {
            J::S(s) => push_json_str(&mut line, s),
            J::F(v) => push_json_f64(&mut line, *v),
            J::I(v) => {
                let _ = write!(line, "{v}");
            }
            J::A(vs) => {
                line.push('[');
                for (i, v) in vs.iter().enumerate() {
                    if i > 0 {
                        line.push(',');
                    }
                    push_json_f64(&mut line, *v);
                }
                line.push(']');
            }
        }
    }
    let _ = write!(line, ",\"status\":{status}}}");
    line.push('\n');
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&paths().log)
    {
        let _ = f.write_all(line.as_bytes());
    }
}

/// Records `message` as this thread's extended error and returns `code`.
fn fail(code: i32, message: String) -> i32 {
    LAST_ERROR.with(|e| *e.borrow_mut() = message);
    code
}

fn text(p: *const c_char) -> String {
    if p.is_null() {
        return String::new();
    }
    // SAFETY: the caller passes a NUL-terminated string, as the C API requires.
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

fn handle_id(h: TaskHandle) -> usize {
    h as usize
}

/// One physical channel: device, kind (`ao` or `ai`) and index.
fn parse_physical(list: &str) -> Result<Vec<(String, String, u32)>, String> {
    let mut out = Vec::new();
    for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let (device, chan) = item
            .trim_start_matches('/')
            .split_once('/')
            .ok_or_else(|| format!("'{item}' names no device"))?;
        let kind: String = chan
            .chars()
            .take_while(|c| c.is_ascii_alphabetic())
            .collect();
        let range = &chan[kind.len()..];
        let (first, last) = match range.split_once(':') {
            Some((a, b)) => (a.parse::<u32>(), b.parse::<u32>()),
            None => (range.parse::<u32>(), range.parse::<u32>()),
        };
        let (Ok(first), Ok(last)) = (first, last) else {
            return Err(format!("'{item}' is not a channel name"));
        };
        for i in first.min(last)..=first.max(last) {
            out.push((device.to_string(), kind.clone(), i));
        }
    }
    if out.is_empty() {
        return Err("no physical channel given".into());
    }
    Ok(out)
}

fn channel_count(device: &str, kind: &str) -> u32 {
    match (device.starts_with("cDAQ"), kind) {
        (false, "ao") => 2,
        (false, "ai") => 16,
        (true, "ai") => 4,
        _ => 0,
    }
}

/// Expands and checks `physical` against the devices that exist.
fn resolve(control: &Control, physical: &str, kind: &str) -> Result<Vec<Channel>, i32> {
    let parsed = parse_physical(physical).map_err(|m| {
        fail(
            ERR_PHYSICAL_CHAN_DOES_NOT_EXIST,
            format!("Physical channel specified does not exist on this device.\nPhysical Channel Name: {physical}\n{m}"),
        )
    })?;
    let mut out = Vec::new();
    for (device, k, i) in parsed {
        let name = format!("{device}/{k}{i}");
        if control.removed.contains(&device) {
            return Err(fail(
                ERR_DEVICE_REMOVED,
                format!(
                    "The specified device is not present or is not active in the system. The device may not be installed on this system, may have been unplugged, or may not be installed correctly.\nDevice: {device}"
                ),
            ));
        }
        if !control.device_exists(&device) || k != kind || i >= channel_count(&device, &k) {
            return Err(fail(
                ERR_PHYSICAL_CHAN_DOES_NOT_EXIST,
                format!(
                    "Physical channel specified does not exist on this device.\nPhysical Channel Name: {name}\nDevice: {device}"
                ),
            ));
        }
        out.push(Channel {
            device,
            physical: name,
            min: 0.0,
            max: 0.0,
        });
    }
    Ok(out)
}

/// Looks up a task and checks that its devices are still there.
fn with_task<R>(
    st: &mut State,
    control: &Control,
    h: TaskHandle,
    f: impl FnOnce(&mut Task) -> Result<R, i32>,
) -> Result<R, i32> {
    let Some(task) = st.tasks.get_mut(&handle_id(h)) else {
        return Err(fail(
            ERR_INVALID_TASK,
            "Task specified is invalid or does not exist.".into(),
        ));
    };
    let gone = task
        .devices()
        .find(|d| control.removed.iter().any(|r| r == d))
        .map(str::to_string);
    if let Some(gone) = gone {
        let msg = format!(
            "Device has been removed from the system or is no longer accessible.\nDevice: {gone}\nTask Name: {}",
            task.name
        );
        task.started = None;
        return Err(fail(ERR_DEVICE_REMOVED, msg));
    }
    f(task)
}

fn status_of(r: Result<(), i32>) -> i32 {
    r.err().unwrap_or(0)
}

fn injected(control: &Control, call: &str) -> Result<(), i32> {
    match control.injected_failure(call) {
        Some(code) => Err(fail(
            code,
            format!("Injected failure of {call} (code {code}) by the stand-in's control file."),
        )),
        None => Ok(()),
    }
}

/// `DAQmxCreateTask`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxCreateTask(task_name: *const c_char, task: *mut TaskHandle) -> i32 {
    let name = text(task_name);
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxCreateTask").and_then(|()| {
        if task.is_null() {
            return Err(fail(
                ERR_INVALID_ATTRIBUTE_VALUE,
                "taskHandle must not be NULL".into(),
            ));
        }
        st.next_handle += 1;
        let id = st.next_handle;
        st.tasks.insert(
            id,
            Task {
                name: name.clone(),
                ..Task::default()
            },
        );
        // SAFETY: checked non-null; the caller owns the handle's storage.
        unsafe { *task = id as TaskHandle };
        Ok(id)
    });
    let id = r.unwrap_or(0);
    log_call(
        "DAQmxCreateTask",
        &[("name", J::S(&name)), ("task", J::I(id as i64))],
        status_of(r.map(|_| ())),
    );
    r.map(|_| 0).unwrap_or_else(|c| c)
}

/// `DAQmxCreateAOVoltageChan`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxCreateAOVoltageChan(
    task: TaskHandle,
    physical_channel: *const c_char,
    name_to_assign: *const c_char,
    min_val: f64,
    max_val: f64,
    units: i32,
    custom_scale_name: *const c_char,
) -> i32 {
    let physical = text(physical_channel);
    let name = text(name_to_assign);
    let scale = text(custom_scale_name);
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxCreateAOVoltageChan").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            if units != VAL_VOLTS {
                return Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Requested value is not a supported value for this property.\nProperty: DAQmx_AO_Voltage_Units\nRequested Value: {units}"),
                ));
            }
            if !(min_val < max_val && min_val >= -10.0 && max_val <= 10.0) {
                return Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Requested output range {min_val} V to {max_val} V is not supported; the device's range is -10 V to 10 V.\nPhysical Channel Name: {physical}"),
                ));
            }
            let chans = resolve(&control, &physical, "ao")?;
            t.ao.extend(chans.into_iter().map(|c| Channel {
                min: min_val,
                max: max_val,
                ..c
            }));
            Ok(())
        })
    });
    log_call(
        "DAQmxCreateAOVoltageChan",
        &[
            ("task", J::I(handle_id(task) as i64)),
            ("physical_channel", J::S(&physical)),
            ("name", J::S(&name)),
            ("min", J::F(min_val)),
            ("max", J::F(max_val)),
            ("units", J::I(units.into())),
            ("custom_scale", J::S(&scale)),
        ],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxCreateAIBridgeChan`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxCreateAIBridgeChan(
    task: TaskHandle,
    physical_channel: *const c_char,
    name_to_assign: *const c_char,
    min_val: f64,
    max_val: f64,
    units: i32,
    bridge_config: i32,
    voltage_excit_source: i32,
    voltage_excit_val: f64,
    nominal_bridge_resistance: f64,
    custom_scale_name: *const c_char,
) -> i32 {
    let physical = text(physical_channel);
    let name = text(name_to_assign);
    let scale = text(custom_scale_name);
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxCreateAIBridgeChan").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            let bad = |what: &str, v: String| {
                Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Requested value is not a supported value for this property.\nProperty: {what}\nRequested Value: {v}\nPhysical Channel Name: {physical}"),
                ))
            };
            if units != VAL_VOLTS_PER_VOLT && units != VAL_MVOLTS_PER_VOLT {
                return bad("DAQmx_AI_Bridge_Units", units.to_string());
            }
            if ![VAL_FULL_BRIDGE, VAL_HALF_BRIDGE, VAL_QUARTER_BRIDGE].contains(&bridge_config) {
                return bad("DAQmx_AI_Bridge_Cfg", bridge_config.to_string());
            }
            if ![VAL_INTERNAL, VAL_EXTERNAL, VAL_NONE].contains(&voltage_excit_source) {
                return bad("DAQmx_AI_Excit_Src", voltage_excit_source.to_string());
            }
            if !(voltage_excit_val > 0.0 && voltage_excit_val <= 10.0) {
                return bad("DAQmx_AI_Excit_Val", voltage_excit_val.to_string());
            }
            if nominal_bridge_resistance.is_nan() || nominal_bridge_resistance <= 0.0 {
                return bad(
                    "DAQmx_AI_Bridge_NomResistance",
                    nominal_bridge_resistance.to_string(),
                );
            }
            if min_val.is_nan() || max_val.is_nan() || min_val >= max_val {
                return bad("DAQmx_AI_Min", min_val.to_string());
            }
            let chans = resolve(&control, &physical, "ai")?;
            t.ai.extend(chans.into_iter().map(|c| Channel {
                min: min_val,
                max: max_val,
                ..c
            }));
            Ok(())
        })
    });
    log_call(
        "DAQmxCreateAIBridgeChan",
        &[
            ("task", J::I(handle_id(task) as i64)),
            ("physical_channel", J::S(&physical)),
            ("name", J::S(&name)),
            ("min", J::F(min_val)),
            ("max", J::F(max_val)),
            ("units", J::I(units.into())),
            ("bridge_config", J::I(bridge_config.into())),
            ("excitation_source", J::I(voltage_excit_source.into())),
            ("excitation_v", J::F(voltage_excit_val)),
            ("nominal_resistance_ohm", J::F(nominal_bridge_resistance)),
            ("custom_scale", J::S(&scale)),
        ],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxCfgSampClkTiming`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxCfgSampClkTiming(
    task: TaskHandle,
    source: *const c_char,
    rate: f64,
    active_edge: i32,
    sample_mode: i32,
    samps_per_chan: u64,
) -> i32 {
    let source = text(source);
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxCfgSampClkTiming").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            if !(rate > 0.0 && rate <= 50_000.0) {
                return Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Requested value is not a supported value for this property.\nProperty: DAQmx_SampClk_Rate\nRequested Value: {rate}\nPossible Values: 0 < rate <= 50000"),
                ));
            }
            if ![VAL_RISING, VAL_FALLING].contains(&active_edge)
                || ![VAL_CONT_SAMPS, VAL_FINITE_SAMPS].contains(&sample_mode)
            {
                return Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Requested value is not a supported value for this property.\nActive edge {active_edge}, sample mode {sample_mode}"),
                ));
            }
            t.rate_hz = Some(rate);
            t.buffer_samples = samps_per_chan.max(1);
            Ok(())
        })
    });
    log_call(
        "DAQmxCfgSampClkTiming",
        &[
            ("task", J::I(handle_id(task) as i64)),
            ("source", J::S(&source)),
            ("rate_hz", J::F(rate)),
            ("active_edge", J::I(active_edge.into())),
            ("sample_mode", J::I(sample_mode.into())),
            ("samples_per_channel", J::I(samps_per_chan as i64)),
        ],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxStartTask`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxStartTask(task: TaskHandle) -> i32 {
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxStartTask").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            t.started = Some(Instant::now());
            t.read_samples = 0;
            t.overrun = false;
            Ok(())
        })
    });
    log_call(
        "DAQmxStartTask",
        &[("task", J::I(handle_id(task) as i64))],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxStopTask`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxStopTask(task: TaskHandle) -> i32 {
    let control = Control::read();
    let mut st = state();
    let r = injected(&control, "DAQmxStopTask").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            t.started = None;
            Ok(())
        })
    });
    log_call(
        "DAQmxStopTask",
        &[("task", J::I(handle_id(task) as i64))],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxClearTask`: also succeeds for a task whose device is gone, as the
/// driver releases what it can.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxClearTask(task: TaskHandle) -> i32 {
    let mut st = state();
    let r = match st.tasks.remove(&handle_id(task)) {
        Some(_) => Ok(()),
        None => Err(fail(
            ERR_INVALID_TASK,
            "Task specified is invalid or does not exist.".into(),
        )),
    };
    log_call(
        "DAQmxClearTask",
        &[("task", J::I(handle_id(task) as i64))],
        status_of(r),
    );
    status_of(r)
}

/// `DAQmxWriteAnalogF64`: on-demand writes to the task's output channels.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxWriteAnalogF64(
    task: TaskHandle,
    num_samps_per_chan: i32,
    auto_start: u32,
    timeout: f64,
    data_layout: u32,
    write_array: *const f64,
    samps_per_chan_written: *mut i32,
    _reserved: *mut u32,
) -> i32 {
    let control = Control::read();
    let mut st = state();
    let mut values = Vec::new();
    let r = injected(&control, "DAQmxWriteAnalogF64").and_then(|()| {
        with_task(&mut st, &control, task, |t| {
            let n = usize::try_from(num_samps_per_chan).unwrap_or(0);
            let nch = t.ao.len();
            if nch == 0 || n == 0 || write_array.is_null() {
                return Err(fail(
                    ERR_INVALID_ATTRIBUTE_VALUE,
                    format!("Write needs output channels and at least one sample (channels {nch}, samples {num_samps_per_chan})."),
                ));
            }
            // SAFETY: the caller passes n samples for each channel.
            values = unsafe { std::slice::from_raw_parts(write_array, n * nch) }.to_vec();
            for (i, v) in values.iter().enumerate() {
                let c = if data_layout == VAL_GROUP_BY_CHANNEL {
                    i / n
                } else {
                    i % nch
                };
                let ch = &t.ao[c];
                if !(v.is_finite() && *v >= ch.min && *v <= ch.max) {
                    return Err(fail(
                        ERR_SAMPLE_VALUE_OUT_OF_RANGE,
                        format!("Value passed to the Task/Channels In control is outside of the range specified by the Task/Channels.\nChannel Name: {}\nRequested Value: {v}\nMinimum Value: {}\nMaximum Value: {}", ch.physical, ch.min, ch.max),
                    ));
                }
            }
            if t.started.is_none() {
                if auto_start == 0 {
                    return Err(fail(
                        ERR_NO_ACQ_STARTED,
                        "The task is not running and autoStart is false.".into(),
                    ));
                }
                t.started = Some(Instant::now());
            }
            if !samps_per_chan_written.is_null() {
                // SAFETY: non-null out-parameter from the caller.
                unsafe { *samps_per_chan_written = num_samps_per_chan };
            }
            Ok(())
        })
    });
    log_call(
        "DAQmxWriteAnalogF64",
        &[
            ("task", J::I(handle_id(task) as i64)),
            ("samples_per_channel", J::I(num_samps_per_chan.into())),
            ("auto_start", J::I(auto_start.into())),
            ("timeout_s", J::F(timeout)),
            ("layout", J::I(data_layout.into())),
            ("values", J::A(&values)),
        ],
        status_of(r),
    );
    status_of(r)
}

fn sample_v_per_v(channel: usize, k: u64, rate_hz: f64) -> f64 {
    let t = k as f64 / rate_hz;
    BASE_V_PER_V[channel % BASE_V_PER_V.len()]
        + RIPPLE_V_PER_V * (2.0 * std::f64::consts::PI * RIPPLE_HZ * t + channel as f64).sin()
}

/// `DAQmxReadAnalogF64`: blocks until the requested samples were taken by
/// the (simulated) sample clock, or the timeout.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxReadAnalogF64(
    task: TaskHandle,
    num_samps_per_chan: i32,
    timeout: f64,
    fill_mode: u32,
    read_array: *mut f64,
    array_size_in_samps: u32,
    samps_per_chan_read: *mut i32,
    _reserved: *mut u32,
) -> i32 {
    let control = Control::read();
    let called = Instant::now();
    let mut got = 0i64;
    let r = loop {
        let mut st = state();
        let step = injected(&control, "DAQmxReadAnalogF64").and_then(|()| {
            with_task(&mut st, &control, task, |t| {
                let Some(started) = t.started else {
                    return Err(fail(
                        ERR_NO_ACQ_STARTED,
                        format!("The task is not running; start it before reading.\nTask Name: {}", t.name),
                    ));
                };
                let (Some(rate), false) = (t.rate_hz, t.ai.is_empty()) else {
                    return Err(fail(
                        ERR_INVALID_ATTRIBUTE_VALUE,
                        "Read needs input channels and a sample clock.".into(),
                    ));
                };
                let acquired = (started.elapsed().as_secs_f64() * rate) as u64;
                let unread = acquired.saturating_sub(t.read_samples);
                if t.overrun || unread > t.buffer_samples {
                    t.overrun = true;
                    return Err(fail(
                        ERR_SAMPLES_NO_LONGER_AVAILABLE,
                        format!("The application is not able to keep up with the hardware acquisition. Increasing the buffer size, reading the data more frequently, or specifying a fixed number of samples to read instead of reading all available samples might correct the problem.\nTask Name: {}\nBuffer size: {} samples, unread: {unread}", t.name, t.buffer_samples),
                    ));
                }
                let want = if num_samps_per_chan < 0 {
                    unread
                } else {
                    num_samps_per_chan as u64
                };
                let nch = t.ai.len();
                if (want as usize) * nch > array_size_in_samps as usize {
                    return Err(fail(
                        ERR_READ_BUFFER_TOO_SMALL,
                        format!("Buffer is too small to fit read data.\nBuffer Size: {array_size_in_samps}\nRequired: {}", want as usize * nch),
                    ));
                }
                if unread < want {
                    return Ok(None);
                }
                let out = if read_array.is_null() || want == 0 {
                    &mut [][..]
                } else {
                    // SAFETY: checked against the caller's array size.
                    unsafe { std::slice::from_raw_parts_mut(read_array, want as usize * nch) }
                };
                for j in 0..want as usize {
                    let k = t.read_samples + j as u64;
                    for c in 0..nch {
                        let idx = if fill_mode == VAL_GROUP_BY_SCAN_NUMBER {
                            j * nch + c
                        } else {
                            c * want as usize + j
                        };
                        out[idx] = sample_v_per_v(c, k, rate);
                    }
                }
                t.read_samples += want;
                Ok(Some(want))
            })
        });
        match step {
            Ok(Some(n)) => {
                got = n as i64;
                break Ok(());
            }
            Ok(None) => {
                drop(st);
                if timeout >= 0.0 && called.elapsed().as_secs_f64() > timeout {
                    break Err(fail(
                        ERR_SAMPLES_NOT_YET_AVAILABLE,
                        format!(
                            "Some or all of the samples requested have not yet been acquired.\nTimeout: {timeout} s"
                        ),
                    ));
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(code) => break Err(code),
        }
    };
    // The n-th read since the task was created, for `overrun_on_read`.
    let r = {
        let mut st = state();
        match st.tasks.get_mut(&handle_id(task)) {
            Some(t) => {
                t.reads_total += 1;
                if r.is_ok() && control.overrun_on_read == Some(t.reads_total) {
                    t.overrun = true;
                    got = 0;
                    Err(fail(
                        ERR_SAMPLES_NO_LONGER_AVAILABLE,
                        format!(
                            "The application is not able to keep up with the hardware acquisition.\nTask Name: {}",
                            t.name
                        ),
                    ))
                } else {
                    r
                }
            }
            None => r,
        }
    };
    if !samps_per_chan_read.is_null() {
        // SAFETY: non-null out-parameter from the caller.
        unsafe { *samps_per_chan_read = got as i32 };
    }
    log_call(
        "DAQmxReadAnalogF64",
        &[
            ("task", J::I(handle_id(task) as i64)),
            ("samples_per_channel", J::I(num_samps_per_chan.into())),
            ("timeout_s", J::F(timeout)),
            ("fill_mode", J::I(fill_mode.into())),
            ("array_size", J::I(array_size_in_samps.into())),
            ("read", J::I(got)),
        ],
        status_of(r),
    );
    status_of(r)
}

fn copy_out(s: &str, buf: *mut c_char, size: u32) -> i32 {
    let bytes = s.as_bytes();
    if buf.is_null() || size == 0 {
        // The C API returns the size needed when given no buffer.
        return bytes.len() as i32 + 1;
    }
    let n = bytes.len().min(size as usize - 1);
    // SAFETY: the caller's buffer holds `size` bytes; we write n + 1 <= size.
    unsafe {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), buf.cast::<u8>(), n);
        *buf.add(n) = 0;
    }
    0
}

/// `DAQmxGetExtendedErrorInfo`: the message of this thread's last error.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxGetExtendedErrorInfo(error_string: *mut c_char, size: u32) -> i32 {
    let msg = LAST_ERROR.with(|e| e.borrow().clone());
    copy_out(&msg, error_string, size)
}

/// `DAQmxGetErrorString`: a short text for a code.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn DAQmxGetErrorString(
    error_code: i32,
    error_string: *mut c_char,
    size: u32,
) -> i32 {
    let msg = match error_code {
        0 => "No error.",
        ERR_DEVICE_REMOVED => "Device has been removed from the system.",
        ERR_PHYSICAL_CHAN_DOES_NOT_EXIST => "Physical channel specified does not exist.",
        ERR_SAMPLES_NO_LONGER_AVAILABLE => {
            "The application is not able to keep up with the hardware acquisition."
        }
        ERR_SAMPLES_NOT_YET_AVAILABLE => {
            "Some or all of the samples requested have not yet been acquired."
        }
        ERR_SAMPLE_VALUE_OUT_OF_RANGE => "Value is outside the range of the channel.",
        _ => "Unknown error.",
    };
    copy_out(msg, error_string, size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_lists_and_ranges_expand() {
        let c = parse_physical("cDAQ1Mod1/ai0:3").unwrap();
        assert_eq!(c.len(), 4);
        assert_eq!(c[3], ("cDAQ1Mod1".into(), "ai".into(), 3));
        let c = parse_physical("Dev1/ao0, Dev1/ao1").unwrap();
        assert_eq!(c[1], ("Dev1".into(), "ao".into(), 1));
        assert!(parse_physical("ao0").is_err());
        assert!(parse_physical("Dev1/aox").is_err());
    }

    #[test]
    fn samples_start_at_the_channel_base() {
        let v = sample_v_per_v(2, 0, 1000.0);
        assert!((v - (BASE_V_PER_V[2] + RIPPLE_V_PER_V * 2f64.sin())).abs() < 1e-15);
    }
}
