//! The TinyG (and g2core) driver: a [`Stepper`] over a serial line.
//!
//! Three tasks per connection: a reader that frames and parses what the
//! board sends, a writer that owns the port's write half (realtime
//! characters jump the line queue), and the link actor, which does the
//! connect sequence, line-mode flow control, state tracking from reports,
//! the watchdog, resynchronisation and reconnection. The [`TinyG`] handle
//! talks to the actor. See `docs/tinyg.md`.

pub mod protocol;

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use serde_json::{Map, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot};
use tokio::time::Instant;

use crate::Clock;
use crate::stepper::{
    self, AxisLimits, ErrorKind, LinkState, MachineState, MoveRejection, Stepper, StepperStatus,
};
use protocol::{Family, LineError, LineSplitter, Message, StatusFields};

/// How the driver reaches and supervises the board.
#[derive(Debug, Clone)]
pub struct TinygSettings {
    /// Serial device path.
    pub path: PathBuf,
    /// Baud rate.
    pub baud: u32,
    /// Soft limits enforced before anything is sent.
    pub limits: AxisLimits,
    /// Status report interval requested from the board, ms.
    pub status_interval_ms: u32,
    /// Lines sent ahead of their responses.
    pub lines_in_flight: usize,
    /// Silence after which a missing response starts a resynchronisation.
    pub response_timeout: Duration,
    /// How long to listen for a start-up banner after opening the port.
    pub banner_wait: Duration,
    /// First reconnection delay; doubles up to `backoff_max`.
    pub backoff_min: Duration,
    /// Longest reconnection delay.
    pub backoff_max: Duration,
}

impl TinygSettings {
    /// Defaults for `path` with the given limits: 115200 baud, 100 ms status
    /// reports, four lines in flight.
    pub fn new(path: impl Into<PathBuf>, limits: AxisLimits) -> Self {
        Self {
            path: path.into(),
            baud: 115_200,
            limits,
            status_interval_ms: 100,
            lines_in_flight: 4,
            response_timeout: Duration::from_millis(800),
            banner_wait: Duration::from_millis(250),
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_secs(5),
        }
    }

    /// No status report for this long while moving is a dead link.
    pub fn watchdog(&self) -> Duration {
        Duration::from_millis(3 * u64::from(self.status_interval_ms))
    }
}

/// Errors of the TinyG driver.
#[derive(Debug, Clone, thiserror::Error)]
pub enum TinygError {
    /// Target or feed outside the limits; nothing was sent.
    #[error(transparent)]
    Move(#[from] MoveRejection),
    /// An absolute move before homing.
    #[error("the axis is not homed; home it before an absolute move")]
    NotHomed,
    /// The board answered with a non-zero status code.
    #[error("TinyG refused {line:?}: status {code}: {message}")]
    Status {
        /// The line sent.
        line: String,
        /// Firmware status code.
        code: u64,
        /// Firmware message, if it gave one.
        message: String,
    },
    /// The board is in an alarm, shutdown or panic state.
    #[error("TinyG in {state:?} (status {code}): {message}")]
    Alarm {
        /// Machine state.
        state: MachineState,
        /// Firmware status code of the exception, 0 if none was reported.
        code: u64,
        /// Firmware message.
        message: String,
    },
    /// No response within the time allowed.
    #[error("no response from the TinyG: {0}")]
    Timeout(String),
    /// The serial link is down.
    #[error("TinyG link down: {0}")]
    Disconnected(String),
    /// A line the driver refuses to send.
    #[error(transparent)]
    Line(#[from] LineError),
}

impl stepper::Error for TinygError {
    fn kind(&self) -> ErrorKind {
        match self {
            TinygError::Move(_) => ErrorKind::OutOfRange,
            TinygError::NotHomed => ErrorKind::NotHomed,
            TinygError::Alarm { .. } => ErrorKind::Alarm,
            TinygError::Timeout(_) => ErrorKind::Timeout,
            TinygError::Disconnected(_) => ErrorKind::Disconnected,
            TinygError::Status { .. } => ErrorKind::Protocol,
            TinygError::Line(_) => ErrorKind::Other,
        }
    }
}

/// What the driver knows about the board, only from what the board said.
#[derive(Debug, Clone)]
struct Known {
    connected: bool,
    configured: bool,
    family: Family,
    firmware_build: f64,
    posx: f64,
    vel_mm_min: f64,
    state: MachineState,
    line: u64,
    homed: bool,
    at: Duration,
    exception: Option<(u64, String)>,
    disconnect_reason: String,
    planner_free: Option<u64>,
    /// A state implied by an accepted command but not yet reported (a move
    /// just accepted is `Run` before the next report says so), and when
    /// the assumption lapses.
    provisional: Option<(MachineState, Instant)>,
}

impl Known {
    /// The reported state, or the provisional one while it holds.
    fn current_state(&self) -> MachineState {
        match self.provisional {
            Some((s, until)) if Instant::now() < until => s,
            _ => self.state,
        }
    }
}

impl Known {
    fn link_state(&self) -> LinkState {
        if !self.connected {
            LinkState::Disconnected
        } else if !self.configured {
            LinkState::Initialising
        } else if self.state.is_fault() {
            LinkState::Faulted
        } else if self.state == MachineState::Hold {
            LinkState::Holding
        } else if self.current_state().is_moving() {
            LinkState::Running
        } else if !self.homed {
            LinkState::NeedsHoming
        } else {
            LinkState::Idle
        }
    }
}

type Reply = oneshot::Sender<Result<Map<String, Value>, TinygError>>;

/// What the handle asks of the link actor.
enum Req {
    /// Send a line; `move_n` is its line number if it is a move.
    Line {
        text: String,
        move_n: Option<u64>,
        reply: Reply,
    },
    /// Discard queued moves, then send `%` in order behind lines in transit.
    Flush { reply: oneshot::Sender<()> },
}

/// What the writer task writes.
enum Out {
    Line(String),
    Byte(u8),
}

struct Shared {
    known: Mutex<Known>,
    /// When the writer last handed a feedhold byte to the port.
    feedhold_written: Mutex<Option<Instant>>,
    realtime: Mutex<Option<mpsc::UnboundedSender<u8>>>,
    ordered: Mutex<Option<mpsc::UnboundedSender<Out>>>,
    next_n: AtomicU64,
}

impl Shared {
    fn known(&self) -> MutexGuard<'_, Known> {
        self.known.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn send_realtime(&self, b: u8) -> Result<(), TinygError> {
        let g = self.realtime.lock().unwrap_or_else(|e| e.into_inner());
        match g.as_ref() {
            Some(tx) if tx.send(b).is_ok() => Ok(()),
            _ => Err(TinygError::Disconnected("no serial connection".into())),
        }
    }
}

/// The TinyG driver handle.
pub struct TinyG {
    settings: Arc<TinygSettings>,
    clock: Clock,
    shared: Arc<Shared>,
    req: mpsc::Sender<Req>,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for TinyG {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl TinyG {
    /// Starts the driver. It connects in the background and reconnects
    /// with backoff whenever the link drops; until it is connected every
    /// command fails with [`ErrorKind::Disconnected`].
    pub fn start(settings: TinygSettings, clock: Clock) -> Self {
        let settings = Arc::new(settings);
        let shared = Arc::new(Shared {
            known: Mutex::new(Known {
                connected: false,
                configured: false,
                family: Family::TinyG,
                firmware_build: 0.0,
                posx: 0.0,
                vel_mm_min: 0.0,
                state: MachineState::Initializing,
                line: 0,
                homed: false,
                at: Duration::ZERO,
                exception: None,
                disconnect_reason: "not connected yet".into(),
                planner_free: None,
                provisional: None,
            }),
            feedhold_written: Mutex::new(None),
            realtime: Mutex::new(None),
            ordered: Mutex::new(None),
            next_n: AtomicU64::new(1),
        });
        let (req_tx, req_rx) = mpsc::channel(64);
        let actor = Actor {
            settings: Arc::clone(&settings),
            shared: Arc::clone(&shared),
            clock,
            req_rx,
        };
        let task = tokio::spawn(actor.run());
        Self {
            settings,
            clock,
            shared,
            req: req_tx,
            task,
        }
    }

    /// Waits until the driver is connected and configured, up to `timeout`.
    ///
    /// # Errors
    /// [`TinygError::Disconnected`] with the last reason if it is not.
    pub async fn wait_connected(&self, timeout: Duration) -> Result<(), TinygError> {
        let t0 = Instant::now();
        loop {
            {
                let k = self.shared.known();
                if k.connected && k.configured {
                    return Ok(());
                }
                if t0.elapsed() >= timeout {
                    return Err(TinygError::Disconnected(k.disconnect_reason.clone()));
                }
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }

    /// When a feedhold byte was last written to the port (for latency
    /// measurements).
    pub fn last_feedhold_written(&self) -> Option<std::time::Instant> {
        let g = self
            .shared
            .feedhold_written
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        g.map(Instant::into_std)
    }

    /// The firmware build the board reported (0 before the first connect).
    pub fn firmware_build(&self) -> f64 {
        self.shared.known().firmware_build
    }

    fn ready(&self) -> Result<Known, TinygError> {
        let k = self.shared.known().clone();
        if !(k.connected && k.configured) {
            return Err(TinygError::Disconnected(k.disconnect_reason));
        }
        Ok(k)
    }

    fn alarm_error(k: &Known) -> TinygError {
        let (code, message) = k
            .exception
            .clone()
            .unwrap_or((0, "the controller reports an alarm state".into()));
        TinygError::Alarm {
            state: k.state,
            code,
            message,
        }
    }

    async fn send_line(
        &self,
        text: String,
        move_n: Option<u64>,
    ) -> Result<Map<String, Value>, TinygError> {
        protocol::check_line(&text)?;
        let (reply, rx) = oneshot::channel();
        self.req
            .send(Req::Line {
                text,
                move_n,
                reply,
            })
            .await
            .map_err(|_| TinygError::Disconnected("driver stopped".into()))?;
        rx.await
            .map_err(|_| TinygError::Disconnected("driver stopped".into()))?
    }

    /// Queues a move without waiting for the board to accept it, so that a
    /// caller can stream moves with the driver's flow control keeping the
    /// line full. The returned future resolves when the board accepted it.
    ///
    /// # Errors
    /// The same refusals as [`Stepper::move_to`], before anything is sent.
    pub async fn submit_move(
        &self,
        x_mm: f64,
        feed_mm_s: f64,
    ) -> Result<impl std::future::Future<Output = Result<(), TinygError>> + Send + use<>, TinygError>
    {
        self.settings.limits.check_move(x_mm, feed_mm_s)?;
        let k = self.ready()?;
        if k.state.is_fault() {
            return Err(Self::alarm_error(&k));
        }
        if !k.homed {
            return Err(TinygError::NotHomed);
        }
        let n = self.shared.next_n.fetch_add(1, Ordering::Relaxed);
        let text = protocol::move_line(n, x_mm, feed_mm_s);
        protocol::check_line(&text)?;
        let (reply, rx) = oneshot::channel();
        self.req
            .send(Req::Line {
                text,
                move_n: Some(n),
                reply,
            })
            .await
            .map_err(|_| TinygError::Disconnected("driver stopped".into()))?;
        Ok(async move {
            rx.await
                .map_err(|_| TinygError::Disconnected("driver stopped".into()))?
                .map(|_| ())
        })
    }

    /// Sends a JSON command line and returns the `r` body of the response.
    ///
    /// # Errors
    /// Link errors, a refused line, or a non-zero status.
    pub async fn command(&self, json: &str) -> Result<Map<String, Value>, TinygError> {
        self.ready()?;
        self.send_line(json.to_string(), None).await
    }

    /// Writes a configuration value (EEPROM): refused during motion, sent
    /// alone and waited for.
    ///
    /// # Errors
    /// [`TinygError::Status`] if refused, or when the axis is moving.
    pub async fn configure(&self, key: &str, value: Value) -> Result<(), TinygError> {
        let k = self.ready()?;
        let line = serde_json::json!({ key: value }).to_string();
        if k.state.is_moving() || k.state == MachineState::Hold {
            return Err(TinygError::Status {
                line,
                code: 0,
                message: "configuration writes are refused while the axis moves".into(),
            });
        }
        self.send_line(line, None).await.map(|_| ())
    }

    /// Resets the board (Ctrl-X): motion stops, the planner is cleared and
    /// the axis must be homed again.
    ///
    /// # Errors
    /// [`TinygError::Disconnected`].
    pub fn reset(&self) -> Result<(), TinygError> {
        self.shared.send_realtime(protocol::RESET)
    }
}

impl stepper::ErrorType for TinyG {
    type Error = TinygError;
}

impl Stepper for TinyG {
    fn limits(&self) -> AxisLimits {
        self.settings.limits
    }

    async fn home(&mut self) -> Result<(), TinygError> {
        let k = self.ready()?;
        if k.state.is_fault() {
            return Err(Self::alarm_error(&k));
        }
        let n = self.shared.next_n.fetch_add(1, Ordering::Relaxed);
        self.shared.known().homed = false;
        self.send_line(protocol::home_line(n), Some(n))
            .await
            .map(|_| ())
    }

    async fn move_to(&mut self, x_mm: f64, feed_mm_s: f64) -> Result<(), TinygError> {
        self.submit_move(x_mm, feed_mm_s).await?.await
    }

    async fn feedhold(&mut self) -> Result<(), TinygError> {
        self.shared.send_realtime(protocol::FEEDHOLD)
    }

    async fn resume(&mut self) -> Result<(), TinygError> {
        self.shared.send_realtime(protocol::RESUME)
    }

    async fn flush_queue(&mut self) -> Result<(), TinygError> {
        self.ready()?;
        let (reply, rx) = oneshot::channel();
        self.req
            .send(Req::Flush { reply })
            .await
            .map_err(|_| TinygError::Disconnected("driver stopped".into()))?;
        rx.await
            .map_err(|_| TinygError::Disconnected("driver stopped".into()))
    }

    async fn status(&mut self) -> Result<StepperStatus, TinygError> {
        let k = self.ready()?;
        let state = k.current_state();
        // Reports are filtered: at rest none come, and the last one is
        // still true now.
        let at_rest = !state.is_moving() && state != MachineState::Hold && k.vel_mm_min == 0.0;
        Ok(StepperStatus {
            position_mm: k.posx,
            velocity_mm_s: k.vel_mm_min / 60.0,
            state,
            homed: k.homed,
            at: if at_rest { self.clock.now() } else { k.at },
        })
    }

    fn emergency_stop(&mut self) {
        let _ = self.shared.send_realtime(protocol::FEEDHOLD);
        let g = self
            .shared
            .ordered
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if let Some(tx) = g.as_ref() {
            let _ = tx.send(Out::Byte(protocol::QUEUE_FLUSH));
        }
    }

    async fn clear_alarm(&mut self) -> Result<(), TinygError> {
        self.ready()?;
        self.send_line(r#"{"clear":null}"#.into(), None).await?;
        self.shared.known().exception = None;
        Ok(())
    }

    fn link(&self) -> Option<LinkState> {
        Some(self.shared.known().link_state())
    }
}

/// A line sent and not yet answered.
struct InFlight {
    text: String,
    move_n: Option<u64>,
    reply: Option<Reply>,
    internal: Internal,
}

#[derive(Clone, Copy, PartialEq)]
enum Internal {
    None,
    HomedQuery,
}

/// Why a connection ended.
struct LinkDown(String);

struct Actor {
    settings: Arc<TinygSettings>,
    shared: Arc<Shared>,
    clock: Clock,
    req_rx: mpsc::Receiver<Req>,
}

/// One open connection.
struct Conn {
    msgs: mpsc::Receiver<Result<String, String>>,
    out: mpsc::UnboundedSender<Out>,
    tasks: [tokio::task::JoinHandle<()>; 2],
}

impl Drop for Conn {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

/// Flow control and resynchronisation state of one connection.
struct Link {
    in_flight: VecDeque<InFlight>,
    waiting: VecDeque<InFlight>,
    last_progress: Instant,
    last_report: Instant,
    resync: Option<Resync>,
}

struct Resync {
    started: Instant,
    attempts: u32,
    unconfirmed: Vec<InFlight>,
}

fn fail(item: InFlight, e: TinygError) {
    if let Some(r) = item.reply {
        let _ = r.send(Err(e));
    }
}

impl Actor {
    async fn run(mut self) {
        let mut backoff = self.settings.backoff_min;
        loop {
            match self.connect().await {
                Ok((conn, link)) => {
                    backoff = self.settings.backoff_min;
                    let LinkDown(reason) = self.serve(conn, link).await;
                    tracing::warn!("TinyG link down: {reason}");
                    self.mark_down(&reason);
                }
                Err(LinkDown(reason)) => {
                    tracing::debug!("TinyG connect failed: {reason}");
                    self.mark_down(&reason);
                }
            }
            // Refuse whatever was asked while down.
            while let Ok(r) = self.req_rx.try_recv() {
                self.refuse(r);
            }
            let wake = Instant::now() + backoff;
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(wake) => break,
                    r = self.req_rx.recv() => match r {
                        Some(r) => self.refuse(r),
                        None => return,
                    },
                }
            }
            backoff = (backoff * 2).min(self.settings.backoff_max);
        }
    }

    fn refuse(&self, r: Req) {
        let reason = self.shared.known().disconnect_reason.clone();
        match r {
            Req::Line { reply, .. } => {
                let _ = reply.send(Err(TinygError::Disconnected(reason)));
            }
            Req::Flush { reply } => drop(reply),
        }
    }

    fn mark_down(&self, reason: &str) {
        *self
            .shared
            .realtime
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = None;
        *self
            .shared
            .ordered
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = None;
        let mut k = self.shared.known();
        k.connected = false;
        k.configured = false;
        k.disconnect_reason = reason.to_string();
    }

    /// Opens the port (no reset), reads the banner or asks for the build,
    /// enables JSON mode and status reports, and reads the state.
    async fn connect(&mut self) -> Result<(Conn, Link), LinkDown> {
        let s = &self.settings;
        let port =
            tokio_serial::SerialStream::open(&tokio_serial::new(s.path.to_string_lossy(), s.baud))
                .map_err(|e| LinkDown(format!("cannot open {}: {e}", s.path.display())))?;
        let (mut rd, mut wr) = tokio::io::split(port);
        let (msg_tx, msg_rx) = mpsc::channel::<Result<String, String>>(256);
        let reader = tokio::spawn(async move {
            let mut split = LineSplitter::default();
            let mut buf = [0u8; 512];
            let mut lines = Vec::new();
            loop {
                match rd.read(&mut buf).await {
                    Ok(0) => {
                        let _ = msg_tx
                            .send(Err("end of file on the serial port".into()))
                            .await;
                        return;
                    }
                    Ok(n) => {
                        split.push(&buf[..n], &mut lines);
                        for l in lines.drain(..) {
                            if msg_tx.send(Ok(l)).await.is_err() {
                                return;
                            }
                        }
                    }
                    Err(e) => {
                        let _ = msg_tx.send(Err(format!("serial read: {e}"))).await;
                        return;
                    }
                }
            }
        });
        let (rt_tx, mut rt_rx) = mpsc::unbounded_channel::<u8>();
        let (out_tx, mut out_rx) = mpsc::unbounded_channel::<Out>();
        let shared = Arc::clone(&self.shared);
        let writer = tokio::spawn(async move {
            loop {
                let item = tokio::select! {
                    biased;
                    b = rt_rx.recv() => match b { Some(b) => Out::Byte(b), None => return },
                    o = out_rx.recv() => match o { Some(o) => o, None => return },
                };
                let r = match item {
                    Out::Byte(b) => {
                        let r = wr.write_all(&[b]).await;
                        if b == protocol::FEEDHOLD {
                            *shared
                                .feedhold_written
                                .lock()
                                .unwrap_or_else(|e| e.into_inner()) = Some(Instant::now());
                        }
                        r
                    }
                    Out::Line(l) => {
                        let mut bytes = l.into_bytes();
                        bytes.push(b'\n');
                        wr.write_all(&bytes).await
                    }
                };
                // No flush: on a serial port it is tcdrain(), which blocks
                // until the bytes are on the wire; write() has handed them
                // to the kernel already.
                if r.is_err() {
                    return;
                }
            }
        });
        let mut conn = Conn {
            msgs: msg_rx,
            out: out_tx.clone(),
            tasks: [reader, writer],
        };
        {
            let mut k = self.shared.known();
            k.connected = true;
            k.configured = false;
        }
        *self
            .shared
            .realtime
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(rt_tx);
        *self
            .shared
            .ordered
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(out_tx);

        // A banner arrives only if the board has just started.
        let mut build = None;
        let until = Instant::now() + s.banner_wait;
        while let Ok(Some(m)) = tokio::time::timeout_at(until, conn.msgs.recv()).await {
            let line = m.map_err(LinkDown)?;
            if let Ok(msg) = protocol::parse_line(&line) {
                build = build.or(msg.firmware_build());
                self.apply(&msg);
            }
        }
        let r = self.request(&mut conn, r#"{"ej":1}"#).await?;
        drop(r);
        let fb = match build {
            Some(b) => b,
            None => self
                .request(&mut conn, r#"{"fb":null}"#)
                .await?
                .get("fb")
                .and_then(Value::as_f64)
                .ok_or_else(|| LinkDown("the board did not report its firmware build".into()))?,
        };
        {
            let mut k = self.shared.known();
            k.firmware_build = fb;
            k.family = Family::from_build(fb);
        }
        let sr = self.request(&mut conn, r#"{"sr":null}"#).await?;
        if let Some(o) = sr.get("sr").and_then(Value::as_object) {
            self.apply_status(&StatusFields::from_object(o));
        }
        let state = self.shared.known().state;
        if state.is_moving() || state == MachineState::Hold {
            // Reconnected to a board still running the old connection's
            // motion: stop it rather than let it run unsupervised.
            tracing::warn!("TinyG was in {state:?} at connect: feedhold and flush");
            let _ = conn.out.send(Out::Byte(protocol::FEEDHOLD));
            tokio::time::sleep(Duration::from_millis(50)).await;
            let _ = conn.out.send(Out::Byte(protocol::QUEUE_FLUSH));
        } else {
            // EEPROM writes only at rest, one at a time.
            let si = s.status_interval_ms;
            for line in [
                r#"{"sr":{"posx":true,"vel":true,"stat":true,"line":true}}"#.to_string(),
                r#"{"sv":1}"#.to_string(),
                format!(r#"{{"si":{si}}}"#),
                r#"{"qv":1}"#.to_string(),
                "G21G90".to_string(),
            ] {
                self.request(&mut conn, &line).await?;
            }
        }
        let hom = self.request(&mut conn, r#"{"homx":null}"#).await?;
        {
            let mut k = self.shared.known();
            k.homed = hom.get("homx").and_then(Value::as_u64) == Some(1);
            k.configured = true;
        }
        tracing::info!(build = fb, "TinyG connected");
        let now = Instant::now();
        Ok((
            conn,
            Link {
                in_flight: VecDeque::new(),
                waiting: VecDeque::new(),
                last_progress: now,
                last_report: now,
                resync: None,
            },
        ))
    }

    /// Sends one line during the connect sequence and waits for its response.
    async fn request(&self, conn: &mut Conn, line: &str) -> Result<Map<String, Value>, LinkDown> {
        protocol::check_line(line).map_err(|e| LinkDown(e.to_string()))?;
        conn.out
            .send(Out::Line(line.to_string()))
            .map_err(|_| LinkDown("writer stopped".into()))?;
        let until = Instant::now() + self.settings.response_timeout * 2;
        loop {
            let m = tokio::time::timeout_at(until, conn.msgs.recv())
                .await
                .map_err(|_| LinkDown(format!("no response to {line}")))?
                .ok_or_else(|| LinkDown("reader stopped".into()))?
                .map_err(LinkDown)?;
            match protocol::parse_line(&m) {
                Ok(Message::Response { body, footer }) => {
                    if body.contains_key("fb")
                        && body.contains_key("msg")
                        && line != r#"{"fb":null}"#
                    {
                        // A banner: the board restarted under us; keep waiting.
                        continue;
                    }
                    if footer.status != 0 {
                        return Err(LinkDown(format!(
                            "{line} refused with status {}",
                            footer.status
                        )));
                    }
                    return Ok(body);
                }
                Ok(other) => self.apply(&other),
                Err(e) => tracing::warn!("TinyG: skipped unparsable line: {e}"),
            }
        }
    }

    fn apply(&self, m: &Message) {
        match m {
            Message::Status(f) => {
                self.apply_status(f);
            }
            Message::Queue(n) => self.shared.known().planner_free = Some(*n),
            Message::Exception { status, message } => {
                tracing::warn!("TinyG exception {status}: {message}");
                self.shared.known().exception = Some((*status, message.clone()));
            }
            Message::Response { .. } => {}
        }
    }

    /// Updates the known state; returns true if a homing cycle just ended.
    fn apply_status(&self, f: &StatusFields) -> bool {
        let mut k = self.shared.known();
        k.at = self.clock.now();
        if let Some(x) = f.posx {
            k.posx = x;
        }
        if let Some(v) = f.vel {
            k.vel_mm_min = v;
        }
        if let Some(l) = f.line {
            k.line = l;
        }
        let mut homing_ended = false;
        k.provisional = None;
        if let Some(code) = f.stat {
            match k.family.state(code) {
                Some(s) => {
                    homing_ended = k.state == MachineState::Homing && s != MachineState::Homing;
                    if k.state.is_fault() && !s.is_fault() {
                        k.exception = None;
                    }
                    k.state = s;
                }
                None => tracing::warn!("TinyG: unknown stat code {code}"),
            }
        }
        if homing_ended {
            // Busy until the board has said whether the axis is homed.
            k.provisional = Some((
                MachineState::Homing,
                Instant::now() + Duration::from_secs(2),
            ));
        }
        homing_ended
    }

    fn send(&self, conn: &Conn, link: &mut Link, item: InFlight) -> Result<(), LinkDown> {
        conn.out
            .send(Out::Line(item.text.clone()))
            .map_err(|_| LinkDown("writer stopped".into()))?;
        link.last_progress = Instant::now();
        link.in_flight.push_back(item);
        Ok(())
    }

    fn pump(&self, conn: &Conn, link: &mut Link) -> Result<(), LinkDown> {
        while link.resync.is_none() && link.in_flight.len() < self.settings.lines_in_flight {
            let Some(item) = link.waiting.pop_front() else {
                break;
            };
            self.send(conn, link, item)?;
        }
        Ok(())
    }

    async fn serve(&mut self, mut conn: Conn, mut link: Link) -> LinkDown {
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let result: Result<(), LinkDown> = async {
            loop {
                tokio::select! {
                    m = conn.msgs.recv() => {
                        let line = m.ok_or_else(|| LinkDown("reader stopped".into()))?.map_err(LinkDown)?;
                        self.on_line(&conn, &mut link, &line)?;
                    }
                    r = self.req_rx.recv() => match r {
                        Some(Req::Line { text, move_n, reply }) => link.waiting.push_back(InFlight {
                            text, move_n, reply: Some(reply), internal: Internal::None,
                        }),
                        Some(Req::Flush { reply }) => {
                            for item in link.waiting.drain(..) {
                                fail(item, TinygError::Status {
                                    line: String::new(),
                                    code: 0,
                                    message: "discarded by a queue flush".into(),
                                });
                            }
                            conn.out.send(Out::Byte(protocol::QUEUE_FLUSH))
                                .map_err(|_| LinkDown("writer stopped".into()))?;
                            let _ = reply.send(());
                        }
                        None => return Err(LinkDown("driver dropped".into())),
                    },
                    _ = tick.tick() => self.supervise(&conn, &mut link)?,
                }
                self.pump(&conn, &mut link)?;
            }
        }
        .await;
        let down = result.err().unwrap_or_else(|| LinkDown("closed".into()));
        let e = TinygError::Disconnected(down.0.clone());
        for item in link.in_flight.drain(..).chain(link.waiting.drain(..)) {
            fail(item, e.clone());
        }
        if let Some(r) = link.resync.take() {
            for item in r.unconfirmed {
                fail(item, e.clone());
            }
        }
        down
    }

    fn on_line(&self, conn: &Conn, link: &mut Link, line: &str) -> Result<(), LinkDown> {
        let msg = match protocol::parse_line(line) {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!("TinyG: skipped unparsable line: {e}");
                return Ok(());
            }
        };
        match msg {
            Message::Response { body, footer } => {
                if let Some(o) = body.get("sr").and_then(Value::as_object) {
                    self.apply_status(&StatusFields::from_object(o));
                    link.last_report = Instant::now();
                }
                if body.contains_key("fb") && body.contains_key("msg") {
                    self.board_restarted(link);
                    return Ok(());
                }
                if link.resync.is_some() {
                    if body.contains_key("sr") {
                        let line_no = self.shared.known().line;
                        let r = link.resync.take().expect("checked");
                        self.finish_resync(link, r, line_no);
                    }
                    // Anything else is a stale answer from before the resync.
                    return Ok(());
                }
                link.last_progress = Instant::now();
                let Some(item) = link.in_flight.pop_front() else {
                    tracing::warn!("TinyG: response with nothing in flight: {line}");
                    return Ok(());
                };
                if item.internal == Internal::HomedQuery {
                    let mut k = self.shared.known();
                    k.homed = body.get("homx").and_then(Value::as_u64) == Some(1);
                    k.provisional = None;
                }
                if footer.status == 0 && item.move_n.is_some() {
                    // Accepted motion runs from now on, whether or not the
                    // report saying so has arrived yet.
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
                    let result = if footer.status == 0 {
                        Ok(body)
                    } else {
                        let message = ["msg", "err"]
                            .iter()
                            .find_map(|k| body.get(*k).and_then(Value::as_str))
                            .map_or_else(
                                || format!("status code {}", footer.status),
                                str::to_string,
                            );
                        Err(TinygError::Status {
                            line: item.text,
                            code: footer.status,
                            message,
                        })
                    };
                    let _ = reply.send(result);
                }
            }
            Message::Status(f) => {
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
            other => self.apply(&other),
        }
        let _ = conn;
        Ok(())
    }

    fn board_restarted(&self, link: &mut Link) {
        tracing::warn!("TinyG restarted: planner cleared, axis must be homed");
        {
            let mut k = self.shared.known();
            k.homed = false;
            k.line = 0;
        }
        let e = TinygError::Status {
            line: String::new(),
            code: 0,
            message: "the board was reset".into(),
        };
        for item in link.in_flight.drain(..).chain(link.waiting.drain(..)) {
            fail(item, e.clone());
        }
        if let Some(r) = link.resync.take() {
            for item in r.unconfirmed {
                fail(item, e.clone());
            }
        }
    }

    /// Watchdog while moving; resynchronisation when a response is overdue
    /// and the axis is at rest (a move waiting for planner room is not late).
    fn supervise(&self, conn: &Conn, link: &mut Link) -> Result<(), LinkDown> {
        let now = Instant::now();
        let state = self.shared.known().state;
        let watchdog = self.settings.watchdog();
        if state.is_moving() && now - link.last_report > watchdog {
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
                conn.out
                    .send(Out::Line(r#"{"sr":null}"#.into()))
                    .map_err(|_| LinkDown("writer stopped".into()))?;
            }
            return Ok(());
        }
        let at_rest = !state.is_moving() && state != MachineState::Hold;
        if !link.in_flight.is_empty() && at_rest && now - link.last_progress > timeout {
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
            conn.out
                .send(Out::Line(r#"{"sr":null}"#.into()))
                .map_err(|_| LinkDown("writer stopped".into()))?;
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
