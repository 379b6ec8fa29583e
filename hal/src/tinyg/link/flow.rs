//! Serving a configured connection: line-mode flow control (a bounded
//! number of lines in flight, each response releasing the next), state
//! tracking from what arrives, the watchdog while moving, and
//! resynchronisation when a response goes missing at rest.

use std::collections::VecDeque;
use std::time::Duration;

use serde_json::{Map, Value};
use tokio::time::Instant;

use super::io::Conn;
use super::{Actor, LinkDown};
use crate::stepper::MachineState;
use crate::tinyg::TinygError;
use crate::tinyg::protocol::{self, Footer, Message, StatusFields};
use crate::tinyg::state::{Out, Reply, Req};

/// A line sent and not yet answered.
struct InFlight {
    text: String,
    move_n: Option<u64>,
    reply: Option<Reply>,
    internal: Internal,
}

/// Lines the driver sends of its own accord, whose answers it reads itself.
#[derive(Clone, Copy, PartialEq)]
enum Internal {
    None,
    HomedQuery,
}

impl InFlight {
    fn fail(self, e: TinygError) {
        if let Some(r) = self.reply {
            let _ = r.send(Err(e));
        }
    }
}

/// Flow control and resynchronisation state of one connection.
pub(super) struct Link {
    in_flight: VecDeque<InFlight>,
    waiting: VecDeque<InFlight>,
    last_progress: Instant,
    last_report: Instant,
    resync: Option<Resync>,
}

/// A resynchronisation under way: `{"sr":null}` asked, moves not yet known
/// to have arrived held back.
struct Resync {
    started: Instant,
    attempts: u32,
    unconfirmed: Vec<InFlight>,
}

impl Link {
    pub fn new() -> Self {
        let now = Instant::now();
        Self {
            in_flight: VecDeque::new(),
            waiting: VecDeque::new(),
            last_progress: now,
            last_report: now,
            resync: None,
        }
    }

    /// Fails every line sent, queued or held back by a resynchronisation.
    fn fail_all(&mut self, e: &TinygError) {
        for item in self.in_flight.drain(..).chain(self.waiting.drain(..)) {
            item.fail(e.clone());
        }
        if let Some(r) = self.resync.take() {
            for item in r.unconfirmed {
                item.fail(e.clone());
            }
        }
    }
}

/// The outcome a response gives the line it answers.
fn outcome(
    text: String,
    body: Map<String, Value>,
    footer: Footer,
) -> Result<Map<String, Value>, TinygError> {
    if footer.status == 0 {
        return Ok(body);
    }
    let message = ["msg", "err"]
        .iter()
        .find_map(|k| body.get(*k).and_then(Value::as_str))
        .map_or_else(|| format!("status code {}", footer.status), str::to_string);
    Err(TinygError::Status {
        line: text,
        code: footer.status,
        message,
    })
}

impl Actor {
    /// Serves the connection until it drops; every line still pending then
    /// fails with the reason.
    pub(super) async fn serve(&mut self, mut conn: Conn, mut link: Link) -> LinkDown {
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let result: Result<(), LinkDown> = async {
            loop {
                tokio::select! {
                    m = conn.msgs.recv() => {
                        let line = m.ok_or_else(|| LinkDown("reader stopped".into()))??;
                        self.on_line(&mut link, &line);
                    }
                    r = self.req_rx.recv() => match r {
                        Some(r) => on_request(&conn, &mut link, r)?,
                        None => return Err(LinkDown("driver dropped".into())),
                    },
                    _ = tick.tick() => self.supervise(&conn, &mut link)?,
                }
                self.pump(&conn, &mut link)?;
            }
        }
        .await;
        let down = result.err().unwrap_or_else(|| LinkDown("closed".into()));
        link.fail_all(&TinygError::Disconnected(down.0.clone()));
        down
    }

    /// Sends queued lines while there is room in flight and no
    /// resynchronisation is under way.
    fn pump(&self, conn: &Conn, link: &mut Link) -> Result<(), LinkDown> {
        while link.resync.is_none() && link.in_flight.len() < self.settings.lines_in_flight {
            let Some(item) = link.waiting.pop_front() else {
                break;
            };
            conn.send(Out::Line(item.text.clone()))?;
            link.last_progress = Instant::now();
            link.in_flight.push_back(item);
        }
        Ok(())
    }

    fn on_line(&self, link: &mut Link, line: &str) {
        match protocol::parse_line(line) {
            Ok(Message::Response { body, footer }) => self.on_response(link, line, body, footer),
            Ok(Message::Status(f)) => {
                link.last_report = Instant::now();
                if self.apply_status(&f) {
                    // Ask whether the homing cycle set the axis homed.
                    link.waiting.push_front(InFlight {
                        text: r#"{"homx":null}"#.into(),
                        move_n: None,
                        reply: None,
                        internal: Internal::HomedQuery,
                    });
                }
            }
            Ok(other) => self.apply(&other),
            Err(e) => tracing::warn!("TinyG: skipped unparsable line: {e}"),
        }
    }

    fn on_response(&self, link: &mut Link, line: &str, body: Map<String, Value>, footer: Footer) {
        if let Some(o) = body.get("sr").and_then(Value::as_object) {
            self.apply_status(&StatusFields::from_object(o));
            link.last_report = Instant::now();
        }
        if body.contains_key("fb") && body.contains_key("msg") {
            self.board_restarted(link);
            return;
        }
        if let Some(r) = link.resync.take() {
            if body.contains_key("sr") {
                let line_no = self.shared.known().line;
                self.finish_resync(link, r, line_no);
            } else {
                // A stale answer from before the resynchronisation.
                link.resync = Some(r);
            }
            return;
        }
        link.last_progress = Instant::now();
        let Some(item) = link.in_flight.pop_front() else {
            tracing::warn!("TinyG: response with nothing in flight: {line}");
            return;
        };
        self.answered(item, body, footer);
    }

    /// Takes in the response to `item` and hands its outcome to the caller.
    fn answered(&self, item: InFlight, body: Map<String, Value>, footer: Footer) {
        if item.internal == Internal::HomedQuery {
            let mut k = self.shared.known();
            k.homed = body.get("homx").and_then(Value::as_u64) == Some(1);
            k.provisional = None;
        }
        if footer.status == 0 && item.move_n.is_some() {
            // Accepted motion runs from now on, whether or not the report
            // saying so has arrived yet.
            let homing = item.text.contains("G28");
            let mut k = self.shared.known();
            if k.state != MachineState::Hold {
                let s = if homing {
                    MachineState::Homing
                } else {
                    MachineState::Run
                };
                k.provisional = Some((s, Instant::now() + self.settings.watchdog()));
            }
        }
        if let Some(reply) = item.reply {
            let _ = reply.send(outcome(item.text, body, footer));
        }
    }

    fn board_restarted(&self, link: &mut Link) {
        tracing::warn!("TinyG restarted: planner cleared, axis must be homed");
        {
            let mut k = self.shared.known();
            k.homed = false;
            k.line = 0;
        }
        link.fail_all(&TinygError::Status {
            line: String::new(),
            code: 0,
            message: "the board was reset".into(),
        });
    }

    /// Watchdog while moving; resynchronisation when a response is overdue
    /// and the axis is at rest (a move waiting for planner room is not late).
    fn supervise(&self, conn: &Conn, link: &mut Link) -> Result<(), LinkDown> {
        let now = Instant::now();
        let state = self.shared.known().state;
        if state.is_moving() && now - link.last_report > self.settings.watchdog() {
            return Err(LinkDown(format!(
                "no status report for {} ms while moving",
                (now - link.last_report).as_millis()
            )));
        }
        let timeout = self.settings.response_timeout;
        if let Some(r) = link.resync.as_mut() {
            if now - r.started > timeout {
                r.attempts += 1;
                if r.attempts > 3 {
                    return Err(LinkDown("no answer to resynchronisation".into()));
                }
                r.started = now;
                conn.send(Out::Line(r#"{"sr":null}"#.into()))?;
            }
            return Ok(());
        }
        let at_rest = !state.is_moving() && state != MachineState::Hold;
        if !link.in_flight.is_empty() && at_rest && now - link.last_progress > timeout {
            start_resync(conn, link, now)?;
        }
        Ok(())
    }

    /// Moves the board has run (line number up to `line_no`) are confirmed;
    /// the others never arrived and go back to the head of the queue.
    fn finish_resync(&self, link: &mut Link, r: Resync, line_no: u64) {
        let mut resend = Vec::new();
        for item in r.unconfirmed {
            let n = item.move_n.expect("only moves are kept");
            if n <= line_no {
                if let Some(reply) = item.reply {
                    let _ = reply.send(Ok(Map::new()));
                }
            } else {
                resend.push(item);
            }
        }
        tracing::info!(
            resent = resend.len(),
            line = line_no,
            "TinyG resynchronised"
        );
        for item in resend.into_iter().rev() {
            link.waiting.push_front(item);
        }
        link.last_progress = Instant::now();
    }
}

fn on_request(conn: &Conn, link: &mut Link, r: Req) -> Result<(), LinkDown> {
    match r {
        Req::Line {
            text,
            move_n,
            reply,
        } => link.waiting.push_back(InFlight {
            text,
            move_n,
            reply: Some(reply),
            internal: Internal::None,
        }),
        Req::Flush { reply } => {
            let flushed = TinygError::Status {
                line: String::new(),
                code: 0,
                message: "discarded by a queue flush".into(),
            };
            for item in link.waiting.drain(..) {
                item.fail(flushed.clone());
            }
            conn.send(Out::Byte(protocol::QUEUE_FLUSH))?;
            let _ = reply.send(());
        }
    }
    Ok(())
}

/// Stops sending and asks for a status report: pending non-motion lines
/// time out, moves wait until the report's line number says which arrived.
fn start_resync(conn: &Conn, link: &mut Link, now: Instant) -> Result<(), LinkDown> {
    tracing::warn!(
        in_flight = link.in_flight.len(),
        "TinyG: response overdue, resynchronising"
    );
    let mut unconfirmed = Vec::new();
    for item in link.in_flight.drain(..) {
        if item.move_n.is_some() {
            unconfirmed.push(item);
        } else if let Some(reply) = item.reply {
            let _ = reply.send(Err(TinygError::Timeout(format!(
                "no response to {}",
                item.text
            ))));
        }
    }
    link.resync = Some(Resync {
        started: now,
        attempts: 0,
        unconfirmed,
    });
    conn.send(Out::Line(r#"{"sr":null}"#.into()))
}
