//! The two tasks of a connection: the reader frames what the board sends
//! into lines, and the writer owns the write half, where realtime bytes
//! jump the queue of lines.

use std::sync::Arc;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::{LinkDown, Transport};
use crate::tinyg::protocol::{self, LineSplitter};
use crate::tinyg::state::{Out, Shared, lock};

/// One open connection.
pub(super) struct Conn {
    /// Lines from the reader, then why it stopped.
    pub msgs: mpsc::Receiver<Result<String, LinkDown>>,
    /// Ordered output to the writer.
    pub out: mpsc::UnboundedSender<Out>,
    tasks: [tokio::task::JoinHandle<()>; 2],
}

impl Drop for Conn {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

impl Conn {
    /// Splits `transport` and starts its reader and writer; returns the
    /// connection and the sender of realtime bytes to its writer.
    pub fn start<T: Transport>(
        transport: T,
        shared: Arc<Shared>,
    ) -> (Self, mpsc::UnboundedSender<u8>) {
        let (rd, wr) = tokio::io::split(transport);
        let (msg_tx, msg_rx) = mpsc::channel(256);
        let reader = tokio::spawn(read_lines(rd, msg_tx));
        let (rt_tx, rt_rx) = mpsc::unbounded_channel();
        let (out_tx, out_rx) = mpsc::unbounded_channel();
        let writer = tokio::spawn(write_out(wr, rt_rx, out_rx, shared));
        let conn = Conn {
            msgs: msg_rx,
            out: out_tx,
            tasks: [reader, writer],
        };
        (conn, rt_tx)
    }

    /// Queues `item` for the writer.
    pub fn send(&self, item: Out) -> Result<(), LinkDown> {
        self.out
            .send(item)
            .map_err(|_| LinkDown("writer stopped".into()))
    }
}

/// Forwards every complete line, then why reading stopped.
async fn read_lines<R: AsyncRead + Unpin>(
    mut rd: R,
    msg_tx: mpsc::Sender<Result<String, LinkDown>>,
) {
    let mut split = LineSplitter::default();
    let mut buf = [0u8; 512];
    let mut lines = Vec::new();
    loop {
        match rd.read(&mut buf).await {
            Ok(0) => {
                let eof = LinkDown("end of file on the serial port".into());
                let _ = msg_tx.send(Err(eof)).await;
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
                let _ = msg_tx
                    .send(Err(LinkDown(format!("serial read: {e}"))))
                    .await;
                return;
            }
        }
    }
}

/// Writes realtime bytes ahead of queued output, each line in one write so
/// that a realtime byte never lands inside it; stops at the first error.
async fn write_out<W: AsyncWrite + Unpin>(
    mut wr: W,
    mut rt_rx: mpsc::UnboundedReceiver<u8>,
    mut out_rx: mpsc::UnboundedReceiver<Out>,
    shared: Arc<Shared>,
) {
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
                    *lock(&shared.feedhold_written) = Some(Instant::now());
                }
                r
            }
            Out::Line(l) => {
                let mut bytes = l.into_bytes();
                bytes.push(b'\n');
                wr.write_all(&bytes).await
            }
        };
        // No flush: on a serial port it is tcdrain(), which blocks until
        // the bytes are on the wire; write() has handed them to the kernel
        // already.
        if r.is_err() {
            return;
        }
    }
}
