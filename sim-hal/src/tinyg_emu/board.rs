//! The board itself: the receive buffer, the planner, the status reports
//! and the fault injection, following the firmware rules listed in the
//! module above.

use super::*;

pub(super) struct Emu {
    machine: SimMachine,
    cfg: EmulatorConfig,
    stats: Arc<EmulatorStats>,
    wire: VecDeque<u8>,
    rx: VecDeque<u8>,
    credit: f64,
    last_dev: f64,
    sr_fields: Vec<String>,
    sv: u64,
    si_ms: u64,
    qv: bool,
    last_sr: f64,
    last_stat: Option<u64>,
    /// The value of every field as last reported (the filter's memory).
    last_report: Map<String, Value>,
    last_qr: Option<usize>,
    /// `N` of the block running or last run.
    line_n: u64,
    /// `N` of every motion block in the planner, oldest (running) first.
    blocks: VecDeque<u64>,
    alarm: Option<(MachineState, String)>,
    stall: bool,
    drop_next_line: bool,
    corrupt_next: bool,
    drop_response: bool,
    drop_report: Option<Option<u64>>,
    silent: bool,
    garble_reports: bool,
    flush_pending: bool,
    resume_pending: bool,
    /// json_parser.c: every command asks for an immediate (filtered) report.
    report_now: bool,
    out: Vec<u8>,
    idle_since: Option<f64>,
}

/// `STAT_LIMIT_SWITCH_HIT` (tinyg.h) and its message (main.c `stat_204`).
const ALARM_STATUS: u64 = 204;
const LIMIT_SWITCH_MSG: &str = "Limit switch hit - Shutdown occurred";
/// `STAT_MACHINE_ALARMED` (tinyg.h), main.c `stat_203`.
const ALARMED_STATUS: u64 = 203;
/// `STATUS_REPORT_MIN_MS` (settings.h): `si` below it is raised to it.
const SI_MIN_MS: u64 = 100;

impl Emu {
    /// A board just powered up, driving `machine`'s axis, at device time
    /// `now`.
    pub(super) fn new(
        machine: SimMachine,
        cfg: EmulatorConfig,
        stats: Arc<EmulatorStats>,
        now: f64,
    ) -> Self {
        Self {
            machine,
            cfg,
            stats,
            wire: VecDeque::new(),
            rx: VecDeque::new(),
            credit: 0.0,
            last_dev: now,
            sr_fields: vec!["posx".into(), "vel".into(), "stat".into()],
            sv: 1,
            si_ms: 100,
            qv: false,
            last_sr: f64::NEG_INFINITY,
            last_stat: None,
            last_report: Map::new(),
            last_qr: None,
            line_n: 0,
            blocks: VecDeque::new(),
            alarm: None,
            stall: false,
            drop_next_line: false,
            corrupt_next: false,
            drop_response: false,
            drop_report: None,
            silent: false,
            garble_reports: false,
            flush_pending: false,
            resume_pending: false,
            report_now: false,
            out: Vec::new(),
            idle_since: Some(now),
        }
    }
}

impl Emu {
    pub(super) async fn run(
        mut self,
        mut master: SerialStream,
        mut slave: SerialStream,
        mut ctl: mpsc::UnboundedReceiver<Fault>,
    ) {
        self.banner();
        let mut tick = tokio::time::interval(Duration::from_millis(1));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut buf = [0u8; 1024];
        loop {
            // Biased, faults first: a fault injected before the driver
            // writes a line takes effect before the board reads that line
            // (an unbiased select could read and step first when the host
            // is busy). Then the motion step, so that input waiting on the
            // line never starves the board's clock.
            tokio::select! {
                biased;
                f = ctl.recv() => match f {
                    None => return,
                    Some(Fault::DropLink { down_for }) => {
                        drop(master);
                        drop(slave);
                        let _ = std::fs::remove_file(&self.cfg.link_path);
                        self.wire.clear();
                        self.rx.clear();
                        tokio::time::sleep(down_for).await;
                        match open_pty(&self.cfg.link_path) {
                            Ok((m, s)) => {
                                master = m;
                                slave = s;
                            }
                            Err(e) => {
                                tracing::error!("emulator cannot reopen its link: {e}");
                                return;
                            }
                        }
                    }
                    Some(f) => self.fault(f),
                },
                _ = tick.tick() => self.step(),
                r = master.read(&mut buf) => match r {
                    Ok(n) if n > 0 => {
                        if buf[..n].contains(&FEEDHOLD) {
                            *self.stats.last_feedhold_read.lock().unwrap_or_else(|e| e.into_inner()) =
                                Some(std::time::Instant::now());
                        }
                        self.stats.bytes_in.fetch_add(n as u64, Ordering::Relaxed);
                        self.wire.extend(&buf[..n]);
                    }
                    // No reader on the other side for now; try again shortly.
                    _ => tokio::time::sleep(Duration::from_millis(5)).await,
                },
            }
            let _ = &slave;
            if !self.out.is_empty() {
                let bytes = std::mem::take(&mut self.out);
                let _ = master.write_all(&bytes).await;
            }
        }
    }

    fn now(&self) -> f64 {
        self.machine.shared.now()
    }

    fn fault(&mut self, f: Fault) {
        match f {
            Fault::StallResponses(on) => self.stall = on,
            Fault::DropNextLine => self.drop_next_line = true,
            Fault::CorruptNextResponse => self.corrupt_next = true,
            Fault::Alarm(msg) => {
                let now = self.now();
                {
                    let mut p = self.machine.shared.plant();
                    p.motion.feedhold(now);
                    p.motion.flush(now);
                }
                self.emit(
                    &json!({"er": {"fb": self.cfg.firmware_build, "st": ALARM_STATUS, "msg": msg}}),
                );
                self.alarm = Some((MachineState::Alarm, msg));
            }
            Fault::LimitSwitch => {
                // cm_hard_alarm: stepper_init() stops the motors where they
                // are, then the exception report, then SHUTDOWN.
                let now = self.now();
                {
                    let mut p = self.machine.shared.plant();
                    p.motion.feedhold(now);
                    p.motion.flush(now);
                }
                self.blocks.clear();
                self.emit(&json!({"er": {"fb": self.cfg.firmware_build, "st": ALARM_STATUS, "msg": LIMIT_SWITCH_MSG}}));
                self.alarm = Some((MachineState::Shutdown, LIMIT_SWITCH_MSG.into()));
            }
            Fault::DropNextResponse => self.drop_response = true,
            Fault::DropNextReport(stat) => self.drop_report = Some(stat),
            Fault::Silent(on) => self.silent = on,
            Fault::GarbleReports(on) => self.garble_reports = on,
            Fault::Input(bytes) => self.wire.extend(bytes),
            Fault::DropLink { .. } => {}
        }
    }

    fn banner(&mut self) {
        let fb = self.cfg.firmware_build;
        self.respond(
            json!({"fv": 0.97, "fb": fb, "hp": 1, "hv": 8, "id": "emulator", "msg": "SYSTEM READY"}),
            0,
            0,
        );
    }

    fn emit(&mut self, v: &Value) {
        if self.stall && v.get("r").is_some() {
            self.stats.suppressed.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let lost = self.silent
            || (v.get("r").is_some() && std::mem::take(&mut self.drop_response))
            || v.get("sr").is_some_and(|sr| {
                let hit = match self.drop_report {
                    Some(None) => true,
                    Some(Some(code)) => sr.get("stat").and_then(Value::as_u64) == Some(code),
                    None => false,
                };
                if hit {
                    self.drop_report = None;
                }
                hit
            });
        if lost {
            self.stats.lost_lines.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let mut line = v.to_string().into_bytes();
        if self.garble_reports && v.get("sr").is_some() {
            // Noise on the line: the report arrives, but not as JSON.
            line.truncate(line.len() * 2 / 3);
            line.insert(0, b'~');
        }
        if std::mem::take(&mut self.corrupt_next) {
            line.truncate(line.len() / 2);
            line.insert(0, b'#');
        }
        self.out.extend_from_slice(&line);
        self.out.push(b'\n');
    }

    fn respond(&mut self, body: Value, status: u64, bytes: usize) {
        self.emit(&json!({"r": body, "f": [1, status, bytes]}));
        self.report_now = true;
    }

    fn state(&mut self, now: f64) -> (f64, f64, MachineState) {
        let (x, v, s) = self.machine.shared.plant().motion.status(now);
        let s = match &self.alarm {
            Some((a, _)) => *a,
            None => s,
        };
        (x, v, s)
    }

    /// Keeps `line` on the block running: blocks that have left the
    /// planner have run, the oldest one left is the one running.
    fn track_blocks(&mut self, now: f64) {
        let planned = self.machine.shared.plant().motion.planned(now);
        while self.blocks.len() > planned {
            if let Some(n) = self.blocks.pop_front() {
                self.line_n = n;
            }
        }
        if let Some(&n) = self.blocks.front() {
            self.line_n = n;
        }
    }

    /// cm_feedhold_sequencing_callback: a pending flush is honoured once
    /// the motion has stopped or the hold has been reached (the
    /// deceleration done); a pending cycle start after it.
    fn sequence_holds(&mut self, now: f64) {
        let (_, v, s) = self.machine.shared.plant().motion.status(now);
        let stopped = !s.is_moving() && s != MachineState::Hold;
        let held = s == MachineState::Hold && v == 0.0;
        if self.flush_pending && (stopped || held) {
            self.flush_pending = false;
            self.machine.shared.plant().motion.flush(now);
            // Planner flushed: the blocks not yet run never will be.
            let keep = self.machine.shared.plant().motion.planned(now);
            self.blocks.truncate(keep);
            self.stats.flushes.fetch_add(1, Ordering::Relaxed);
        }
        if self.resume_pending && !self.flush_pending && (held || stopped) {
            self.resume_pending = false;
            self.machine.shared.plant().motion.resume(now);
        }
    }

    fn step(&mut self) {
        let now = self.now();
        let dt_us = ((now - self.last_dev).max(0.0) * 1e6) as u64;
        if self.wire.is_empty() {
            self.stats.line_idle_us.fetch_add(dt_us, Ordering::Relaxed);
        }
        if self.rx.contains(&b'\n') {
            self.stats
                .planner_full_us
                .fetch_add(dt_us, Ordering::Relaxed);
        }
        self.credit += (now - self.last_dev) * f64::from(self.cfg.baud) / 10.0;
        self.last_dev = now;
        while self.credit >= 1.0 {
            let Some(b) = self.wire.pop_front() else {
                break;
            };
            self.credit -= 1.0;
            self.on_byte(b, now);
        }
        if self.wire.is_empty() {
            self.credit = self.credit.min(1.0);
        }
        self.parse(now);
        self.sequence_holds(now);
        self.track_blocks(now);
        self.reports(now);
    }

    fn on_byte(&mut self, b: u8, now: f64) {
        let realtime = matches!(b, FEEDHOLD | RESUME | QUEUE_FLUSH | RESET);
        if realtime {
            self.stats.realtime.fetch_add(1, Ordering::Relaxed);
        }
        match b {
            // xio_usb.c traps the three characters on arrival and only sets
            // a request; canonical_machine.c acts on it.
            FEEDHOLD => {
                let running = self.machine.shared.plant().motion.status(now).2.is_moving();
                if running {
                    self.stats.feedholds.fetch_add(1, Ordering::Relaxed);
                    self.machine.shared.plant().feedhold(now);
                }
            }
            RESUME => self.resume_pending = true,
            QUEUE_FLUSH => self.flush_pending = true,
            RESET => self.reset(now),
            _ => {
                if self.rx.len() < self.cfg.rx_buffer {
                    self.rx.push_back(b);
                    if b == b'\n' || b == b'\r' {
                        self.parse(now);
                    }
                } else {
                    self.stats.dropped_bytes.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    fn reset(&mut self, now: f64) {
        {
            let mut p = self.machine.shared.plant();
            p.motion.feedhold(now);
            p.motion.flush(now);
            p.motion.clear_homed();
        }
        self.rx.clear();
        self.wire.clear();
        self.line_n = 0;
        self.blocks.clear();
        self.alarm = None;
        self.flush_pending = false;
        self.resume_pending = false;
        self.last_stat = None;
        self.last_report.clear();
        self.banner();
    }

    fn parse(&mut self, now: f64) {
        loop {
            let Some(end) = self.rx.iter().position(|&b| b == b'\n' || b == b'\r') else {
                return;
            };
            let line: String = self.rx.iter().take(end).map(|&b| b as char).collect();
            let upper = line.to_ascii_uppercase();
            let is_motion = !upper.starts_with('{')
                && (upper.contains("G1") || upper.contains("G0") || upper.contains("G28"));
            if is_motion {
                let planned = self.machine.shared.plant().motion.planned(now);
                if planned >= self.cfg.planner_slots {
                    return;
                }
            }
            self.rx.drain(..=end);
            let trimmed = line.trim();
            if trimmed.is_empty() {
                continue;
            }
            self.stats.lines.fetch_add(1, Ordering::Relaxed);
            if std::mem::take(&mut self.drop_next_line) {
                continue;
            }
            self.handle_line(trimmed, end + 1, now);
        }
    }

    fn handle_line(&mut self, line: &str, bytes: usize, now: f64) {
        if !line.starts_with('{') {
            // controller.c: in JSON mode a G-code line runs as {"gc":"…"}.
            let (_, status) = self.gcode(line, now);
            self.respond(json!({"gc": line}), status, bytes);
            return;
        }
        let Ok(Value::Object(req)) = serde_json::from_str::<Value>(line) else {
            self.respond(json!({"msg": "JSON syntax error"}), 108, bytes);
            return;
        };
        let mut body = Map::new();
        let mut status = 0;
        for (k, v) in req {
            let key = k.to_ascii_lowercase();
            let answer = match key.as_str() {
                "ej" => Some(json!(1)),
                "fb" => Some(json!(self.cfg.firmware_build)),
                "fv" => Some(json!(0.97)),
                "homx" => {
                    let homed = self.machine.shared.plant().motion.homed(now);
                    Some(json!(u8::from(homed)))
                }
                "clear" => {
                    self.alarm = None;
                    Some(Value::Null)
                }
                "sv" => {
                    // set_012: 0, 1 or 2.
                    match v.as_u64() {
                        Some(n @ 0..=2) => self.sv = n,
                        Some(_) => status = 100,
                        None => {}
                    }
                    Some(json!(self.sv))
                }
                "si" => {
                    if let Some(ms) = v.as_u64() {
                        self.si_ms = ms.max(SI_MIN_MS);
                    }
                    Some(json!(self.si_ms))
                }
                "mpox" | "posx" => Some(json!((self.state(now).0 * 1e4).round() / 1e4)),
                "stat" => {
                    let s = self.state(now).2;
                    Some(json!(Family::TinyG.code(s)))
                }
                "line" => Some(json!(self.line_n)),
                "qv" => {
                    if let Some(q) = v.as_u64() {
                        self.qv = q > 0;
                    }
                    Some(json!(u8::from(self.qv)))
                }
                "sr" => match v {
                    Value::Object(fields) => {
                        self.sr_fields = fields
                            .iter()
                            .filter(|(_, on)| on.as_bool().unwrap_or(false))
                            .map(|(f, _)| f.to_ascii_lowercase())
                            .collect();
                        Some(Value::Object(fields))
                    }
                    _ => Some(self.full_report(now)),
                },
                "gc" => {
                    let (b, st) = self.gcode(v.as_str().unwrap_or(""), now);
                    status = st;
                    Some(b)
                }
                _ => None,
            };
            match answer {
                Some(a) => {
                    body.insert(key, a);
                }
                None => {
                    status = 100;
                    body.insert("msg".into(), json!(format!("unrecognized command {key}")));
                }
            }
        }
        self.respond(Value::Object(body), status, bytes);
    }

    /// Executes a G-code block; returns the response body and status.
    fn gcode(&mut self, line: &str, now: f64) -> (Value, u64) {
        let upper = line.to_ascii_uppercase();
        let mut words = Vec::new();
        let mut chars = upper.chars().filter(|c| !c.is_whitespace()).peekable();
        while let Some(c) = chars.next() {
            if !c.is_ascii_alphabetic() {
                return (json!({"msg": format!("bad G-code {line:?}")}), 130);
            }
            let mut num = String::new();
            while let Some(&d) = chars.peek() {
                if d.is_ascii_digit() || d == '.' || d == '-' || d == '+' {
                    num.push(d);
                    chars.next();
                } else {
                    break;
                }
            }
            let Ok(v) = num.parse::<f64>() else {
                return (json!({"msg": format!("bad number in {line:?}")}), 130);
            };
            words.push((c, v));
        }
        let get = |l: char| words.iter().find(|(c, _)| *c == l).map(|&(_, v)| v);
        let n = get('N').map(|v| v as u64);
        let gs: Vec<f64> = words
            .iter()
            .filter(|(c, _)| *c == 'G')
            .map(|&(_, v)| v)
            .collect();
        let motion = gs
            .iter()
            .any(|&g| g == 0.0 || g == 1.0 || (g - 28.2).abs() < 1e-9);
        if motion && self.alarm.is_some() {
            return (
                json!({"msg": "Machine is alarmed - Command not processed"}),
                ALARMED_STATUS,
            );
        }
        for g in &gs {
            let homing = (g - 28.2).abs() < 1e-9;
            if homing {
                self.machine.shared.plant().motion.queue_home(now);
            } else if *g == 0.0 || *g == 1.0 {
                let Some(x) = get('X') else {
                    continue;
                };
                let feed = if *g == 0.0 {
                    self.cfg.max_feed_mm_s
                } else {
                    match get('F') {
                        Some(f) if f > 0.0 => f / 60.0,
                        _ => return (json!({"msg": "feed rate missing"}), 134),
                    }
                };
                self.machine.shared.plant().motion.queue_move(now, x, feed);
            } else if *g != 21.0 && *g != 90.0 {
                return (json!({"msg": format!("unsupported G{g}")}), 131);
            }
            if homing || *g == 0.0 || *g == 1.0 {
                self.stats.moves.fetch_add(1, Ordering::Relaxed);
                if let Some(idle) = self.idle_since.take() {
                    let us = ((now - idle).max(0.0) * 1e6) as u64;
                    self.stats.starved_us.fetch_add(us, Ordering::Relaxed);
                }
                // The block's N (or the last one's, as the model keeps it).
                self.blocks.push_back(n.unwrap_or(self.line_n));
            }
        }
        (json!({}), 0)
    }

    /// Every configured field, as `{"sr":null}` answers (report.c `sr_get`).
    fn full_report(&mut self, now: f64) -> Value {
        self.track_blocks(now);
        let (x, v, s) = self.state(now);
        let mut o = Map::new();
        for f in self.sr_fields.clone() {
            let val = match f.as_str() {
                "posx" | "mpox" => json!((x * 1e4).round() / 1e4),
                "vel" => json!(((v * 60.0).abs() * 1e3).round() / 1e3),
                "stat" => json!(Family::TinyG.code(s)),
                "line" => json!(self.line_n),
                _ => continue,
            };
            o.insert(f, val);
        }
        Value::Object(o)
    }

    fn reports(&mut self, now: f64) {
        let (_, v_now, s) = self.state(now);
        if s.is_moving() || s == MachineState::Hold {
            self.idle_since = None;
        } else if self.idle_since.is_none() {
            self.idle_since = Some(now);
        }
        let code = Family::TinyG.code(s);
        // A state change, or coming to rest, is reported at once (cycle
        // end and the hold reached request an immediate report); while
        // motion runs, a timed report every `si`.
        let stopped = v_now == 0.0
            && self
                .last_report
                .get("vel")
                .and_then(Value::as_f64)
                .is_some_and(|v| v != 0.0);
        let changed =
            self.last_stat != Some(code) || stopped || std::mem::take(&mut self.report_now);
        let due = now - self.last_sr >= self.si_ms as f64 / 1000.0;
        if self.sv > 0 && (changed || (due && (s.is_moving() || v_now != 0.0))) {
            let full = self.full_report(now);
            let mut report = Map::new();
            if let Value::Object(full) = full {
                for (k, val) in full {
                    // Filtered: only the values that changed since they
                    // were last reported; verbose: all of them.
                    if self.sv == 2 || self.last_report.get(&k) != Some(&val) {
                        report.insert(k.clone(), val.clone());
                    }
                    self.last_report.insert(k, val);
                }
            }
            self.last_stat = Some(code);
            if !report.is_empty() {
                self.emit(&json!({ "sr": report }));
                self.last_sr = now;
            }
        }
        if self.qv {
            let planned = self.machine.shared.plant().motion.planned(now);
            if self.last_qr != Some(planned) {
                self.last_qr = Some(planned);
                let free = self.cfg.planner_slots.saturating_sub(planned);
                self.emit(&json!({ "qr": free }));
            }
        }
    }
}
