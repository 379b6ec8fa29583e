//! The call log: one JSON object per call, appended to the log file, with
//! the call's arguments and the status it returned. Written by hand so the
//! library needs no dependencies and builds quickly on its own.

use std::fmt::Write as _;
use std::io::Write as _;

use crate::control::paths;

/// A JSON value for the call log.
pub(crate) enum J<'a> {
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

pub(crate) fn log_call(call: &str, args: &[(&str, J)], status: i32) {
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
