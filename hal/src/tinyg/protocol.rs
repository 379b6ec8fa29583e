//! The TinyG/g2core JSON wire protocol: framing, parsing of everything the
//! board sends, and the lines the driver may send. Pure code, no I/O.
//!
//! Every line sent gets one response `{"r":{…},"f":[rev,status,n,…]}`;
//! status reports `{"sr":{…}}`, queue reports `{"qr":n}` and exception
//! reports `{"er":{…}}` arrive unasked. Single characters (`!` feedhold,
//! `~` resume, `%` queue flush, Ctrl-X reset) act wherever they appear in
//! the byte stream, so they must never appear inside a line.

use serde_json::{Map, Value};

use crate::stepper::MachineState;

/// Longest line the driver sends, bytes without the newline. With four
/// lines in flight this stays inside the board's 254-byte receive buffer.
pub const MAX_LINE: usize = 60;

/// Longest line accepted from the board; longer ones are discarded.
pub const MAX_RX_LINE: usize = 1024;

/// Feedhold.
pub const FEEDHOLD: u8 = b'!';
/// Resume after feedhold.
pub const RESUME: u8 = b'~';
/// Queue flush.
pub const QUEUE_FLUSH: u8 = b'%';
/// Reset (Ctrl-X).
pub const RESET: u8 = 0x18;

/// Firmware family, which decides the meaning of `stat` codes above 10.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// TinyG (builds 2xx and up, e.g. 440.20).
    TinyG,
    /// g2core (builds 100.xx–199.xx).
    G2core,
}

impl Family {
    /// The family of firmware build `fb`.
    pub fn from_build(fb: f64) -> Self {
        if (100.0..200.0).contains(&fb) {
            Family::G2core
        } else {
            Family::TinyG
        }
    }

    /// The machine state of `stat` code `code`, or `None` if unknown.
    pub fn state(self, code: u64) -> Option<MachineState> {
        use MachineState::*;
        Some(match code {
            0 => Initializing,
            1 => Ready,
            2 => Alarm,
            3 => Stop,
            4 => End,
            5 => Run,
            6 => Hold,
            7 => Probe,
            8 => Cycle,
            9 => Homing,
            10 => Jog,
            11 if self == Family::TinyG => Shutdown,
            11 => Interlock,
            12 if self == Family::G2core => Shutdown,
            13 if self == Family::G2core => Panic,
            _ => return None,
        })
    }

    /// The `stat` code of `state` (the inverse of [`Family::state`]).
    pub fn code(self, state: MachineState) -> u64 {
        use MachineState::*;
        match state {
            Initializing => 0,
            Ready => 1,
            Alarm => 2,
            Stop => 3,
            End => 4,
            Run => 5,
            Hold => 6,
            Probe => 7,
            Cycle => 8,
            Homing => 9,
            Jog => 10,
            Shutdown if self == Family::TinyG => 11,
            Interlock => 11,
            Shutdown => 12,
            Panic => 13,
        }
    }
}

/// The footer of a response.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Footer {
    /// Protocol revision.
    pub revision: u64,
    /// Status code; 0 is OK.
    pub status: u64,
    /// Bytes taken from the receive buffer, or free slots (firmware dependent).
    pub rx: u64,
}

/// Fields of a status report (any may be absent: reports may be filtered).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StatusFields {
    /// X position, mm (G21).
    pub posx: Option<f64>,
    /// Velocity, mm/min.
    pub vel: Option<f64>,
    /// Machine state code.
    pub stat: Option<u64>,
    /// Line number of the move in progress or last run.
    pub line: Option<u64>,
}

impl StatusFields {
    /// Reads the known fields of a report object.
    pub fn from_object(o: &Map<String, Value>) -> Self {
        Self {
            posx: o.get("posx").and_then(Value::as_f64),
            vel: o.get("vel").and_then(Value::as_f64),
            stat: o.get("stat").and_then(Value::as_u64),
            line: o.get("line").and_then(Value::as_u64),
        }
    }
}

/// One line from the board.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// The response to a line the host sent (or a start-up banner).
    Response {
        /// The `r` object.
        body: Map<String, Value>,
        /// The footer.
        footer: Footer,
    },
    /// An unsolicited status report.
    Status(StatusFields),
    /// A queue report: free planner slots.
    Queue(u64),
    /// An exception report.
    Exception {
        /// Status code.
        status: u64,
        /// The firmware's message.
        message: String,
    },
}

impl Message {
    /// The firmware build, if this is a banner or an `fb` response.
    pub fn firmware_build(&self) -> Option<f64> {
        match self {
            Message::Response { body, .. } => body.get("fb").and_then(Value::as_f64),
            _ => None,
        }
    }
}

/// Why a received line was not understood.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    /// Not JSON (text-mode output, noise, a corrupted line).
    #[error("not JSON: {0}")]
    NotJson(String),
    /// JSON of an unknown shape.
    #[error("unexpected JSON: {0}")]
    Unexpected(String),
}

fn clip(s: &str) -> String {
    s.chars().take(80).collect()
}

/// Parses one line from the board (without its line ending).
///
/// # Errors
/// [`ParseError`] for anything that is not a known message; never panics.
pub fn parse_line(line: &str) -> Result<Message, ParseError> {
    let v: Value =
        serde_json::from_str(line.trim()).map_err(|_| ParseError::NotJson(clip(line)))?;
    let Value::Object(o) = v else {
        return Err(ParseError::Unexpected(clip(line)));
    };
    if let Some(r) = o.get("r") {
        let body = r.as_object().cloned().unwrap_or_default();
        let f = o.get("f").and_then(Value::as_array);
        let n = |i: usize| f.and_then(|f| f.get(i)).and_then(Value::as_u64);
        let footer = Footer {
            revision: n(0).unwrap_or(0),
            status: n(1).ok_or_else(|| ParseError::Unexpected(clip(line)))?,
            rx: n(2).unwrap_or(0),
        };
        return Ok(Message::Response { body, footer });
    }
    if let Some(sr) = o.get("sr").and_then(Value::as_object) {
        return Ok(Message::Status(StatusFields::from_object(sr)));
    }
    if let Some(q) = o.get("qr").and_then(Value::as_u64) {
        return Ok(Message::Queue(q));
    }
    if let Some(er) = o.get("er").and_then(Value::as_object) {
        return Ok(Message::Exception {
            status: er.get("st").and_then(Value::as_u64).unwrap_or(0),
            message: er
                .get("msg")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_string(),
        });
    }
    Err(ParseError::Unexpected(clip(line)))
}

/// Splits a byte stream into lines, keeping at most [`MAX_RX_LINE`] bytes:
/// a longer line is dropped whole (and counted), so memory stays bounded
/// whatever arrives.
#[derive(Debug, Default)]
pub struct LineSplitter {
    buf: Vec<u8>,
    overflow: bool,
    dropped: u64,
}

impl LineSplitter {
    /// Feeds bytes and appends every completed, non-empty line to `out`.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<String>) {
        for &b in bytes {
            if b == b'\n' || b == b'\r' {
                if self.overflow {
                    self.overflow = false;
                    self.dropped += 1;
                } else if !self.buf.is_empty() {
                    out.push(String::from_utf8_lossy(&self.buf).into_owned());
                }
                self.buf.clear();
            } else if !self.overflow {
                if self.buf.len() >= MAX_RX_LINE {
                    self.overflow = true;
                    self.buf.clear();
                } else {
                    self.buf.push(b);
                }
            }
        }
    }

    /// Bytes of the line in progress.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Over-long lines dropped so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// A line the driver refuses to send.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LineError {
    /// Longer than [`MAX_LINE`].
    #[error("line of {0} bytes exceeds the {MAX_LINE}-byte limit")]
    TooLong(usize),
    /// Contains a realtime command or a control character.
    #[error("line contains the forbidden byte {0:#04x}")]
    Forbidden(u8),
}

/// Checks that `line` is printable ASCII without `!`, `~`, `%`, `^` or
/// control characters, and short enough for the receive buffer.
///
/// # Errors
/// [`LineError`].
pub fn check_line(line: &str) -> Result<(), LineError> {
    if line.len() > MAX_LINE {
        return Err(LineError::TooLong(line.len()));
    }
    for b in line.bytes() {
        if !(0x20..0x7f).contains(&b) || matches!(b, b'!' | b'~' | b'%' | b'^') {
            return Err(LineError::Forbidden(b));
        }
    }
    Ok(())
}

/// A numbered linear move: `N<n>G1X<x>F<mm/min>`.
pub fn move_line(n: u64, x_mm: f64, feed_mm_s: f64) -> String {
    format!("N{n}G1X{x_mm:.4}F{:.3}", feed_mm_s * 60.0)
}

/// A numbered homing cycle of the X axis.
pub fn home_line(n: u64) -> String {
    format!("N{n}G28.2X0")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn responses_reports_and_exceptions_parse() {
        let m = parse_line(r#"{"r":{"fv":0.970,"fb":440.20,"msg":"SYSTEM READY"},"f":[1,0,0]}"#)
            .unwrap();
        assert_eq!(m.firmware_build(), Some(440.20));
        let m = parse_line(r#"{"r":{},"f":[1,108,12,4567]}"#).unwrap();
        assert!(matches!(
            m,
            Message::Response {
                footer: Footer {
                    status: 108,
                    rx: 12,
                    ..
                },
                ..
            }
        ));
        let m = parse_line(r#"{"sr":{"posx":12.5,"vel":600,"stat":5,"line":7}}"#).unwrap();
        assert_eq!(
            m,
            Message::Status(StatusFields {
                posx: Some(12.5),
                vel: Some(600.0),
                stat: Some(5),
                line: Some(7)
            })
        );
        assert_eq!(parse_line(r#"{"qr":28}"#).unwrap(), Message::Queue(28));
        let m = parse_line(r#"{"er":{"fb":440.2,"st":204,"msg":"Limit switch hit"}}"#).unwrap();
        assert_eq!(
            m,
            Message::Exception {
                status: 204,
                message: "Limit switch hit".into()
            }
        );
        assert!(matches!(
            parse_line("tinyg [mm] ok>"),
            Err(ParseError::NotJson(_))
        ));
        assert!(matches!(
            parse_line("[1,2]"),
            Err(ParseError::Unexpected(_))
        ));
        assert!(
            parse_line(r#"{"r":{}}"#).is_err(),
            "a response needs a status"
        );
    }

    #[test]
    fn stat_tables_differ_above_ten() {
        assert_eq!(Family::from_build(440.20), Family::TinyG);
        assert_eq!(Family::from_build(101.03), Family::G2core);
        assert_eq!(Family::TinyG.state(11), Some(MachineState::Shutdown));
        assert_eq!(Family::G2core.state(11), Some(MachineState::Interlock));
        assert_eq!(Family::G2core.state(13), Some(MachineState::Panic));
        assert_eq!(Family::TinyG.state(13), None);
        for fam in [Family::TinyG, Family::G2core] {
            for code in 0..14 {
                if let Some(s) = fam.state(code) {
                    assert_eq!(fam.code(s), code);
                }
            }
        }
    }

    #[test]
    fn lines_are_split_and_overlong_lines_dropped() {
        let mut s = LineSplitter::default();
        let mut out = Vec::new();
        s.push(b"{\"qr\":1}\r\n{\"q", &mut out);
        s.push(b"r\":2}\n", &mut out);
        assert_eq!(out, ["{\"qr\":1}", "{\"qr\":2}"]);
        out.clear();
        s.push(&vec![b'x'; MAX_RX_LINE + 5], &mut out);
        assert_eq!(s.pending(), 0);
        s.push(b"\nok\n", &mut out);
        assert_eq!(out, ["ok"]);
        assert_eq!(s.dropped(), 1);
    }

    #[test]
    fn realtime_characters_never_pass_the_line_check() {
        assert!(check_line(&move_line(12, 310.0, 150.0)).is_ok());
        assert!(check_line(&home_line(1)).is_ok());
        assert!(check_line(r#"{"sr":{"posx":true,"vel":true}}"#).is_ok());
        for bad in ["G1X1!", "G1~", "%", "G1\u{18}", "G1\nG1", "G1^x", "é"] {
            assert!(check_line(bad).is_err(), "{bad:?}");
        }
        assert!(matches!(
            check_line(&"G".repeat(61)),
            Err(LineError::TooLong(61))
        ));
    }

    proptest::proptest! {
        /// Whatever bytes arrive, splitting and parsing never panic and the
        /// splitter never holds more than one line's worth of memory.
        #[test]
        fn arbitrary_bytes_never_panic_the_parser(
            chunks in proptest::collection::vec(proptest::collection::vec(proptest::num::u8::ANY, 0..600), 0..20)
        ) {
            let mut split = LineSplitter::default();
            let mut out = Vec::new();
            for c in &chunks {
                split.push(c, &mut out);
                proptest::prop_assert!(split.pending() <= MAX_RX_LINE);
                for l in out.drain(..) {
                    proptest::prop_assert!(l.len() <= 4 * MAX_RX_LINE);
                    let _ = parse_line(&l);
                }
            }
        }

        /// Every move the driver can build from values the API accepts is a
        /// clean line: no realtime or control characters, short enough.
        #[test]
        fn every_accepted_move_is_a_clean_line(
            n in proptest::num::u64::ANY,
            x in 0.0f64..=1000.0,
            feed in 1e-9f64..=150.0,
        ) {
            let line = move_line(n, x, feed);
            proptest::prop_assert!(check_line(&line).is_ok(), "{line}");
            proptest::prop_assert!(check_line(&home_line(n)).is_ok());
        }

        /// JSON-shaped noise: valid JSON of any shape parses or is refused,
        /// never panics.
        #[test]
        fn arbitrary_json_never_panics(s in r#"\{("(r|f|sr|qr|er|st|msg|posx|stat)":(-?[0-9]{1,25}(\.[0-9]*)?|null|true|"[a-z]*"|\[[0-9,-]*\]|\{\}),?){0,6}\}"#) {
            let _ = parse_line(&s);
        }
    }

    #[test]
    fn moves_are_in_mm_per_minute() {
        assert_eq!(move_line(3, 310.0, 150.0), "N3G1X310.0000F9000.000");
    }
}
