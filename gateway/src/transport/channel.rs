//! A real-time in-process bus: two bounded tokio channels between the gateway's loop and a
//! peer on another thread (the simulated machine in the benchmark, a test's scripted ECU).
//!
//! This is the real-time shell's flavour of the in-process bus; the lockstep simulation uses
//! the core's synchronous bus and no channels. A frame is stamped with the wall-clock time at
//! which the peer sent it, in the role a kernel receive timestamp plays on SocketCAN, so the
//! same latency measurement works on both.

use std::time::{SystemTime, UNIX_EPOCH};

use drivers::CanFrame;
use tokio::sync::mpsc;

use super::RxEvent;

/// Wall-clock now, ns since the UNIX epoch.
#[must_use]
pub fn realtime_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// The gateway's end.
#[derive(Debug)]
pub struct ChannelPort {
    rx: mpsc::Receiver<(CanFrame, u64)>,
    tx: mpsc::Sender<(CanFrame, u64)>,
}

/// The other end, usable from any thread without a runtime.
#[derive(Debug)]
pub struct ChannelPeer {
    rx: mpsc::Receiver<(CanFrame, u64)>,
    tx: mpsc::Sender<(CanFrame, u64)>,
}

/// A connected pair; each direction holds up to `capacity` frames.
#[must_use]
pub fn pair(capacity: usize) -> (ChannelPort, ChannelPeer) {
    let (to_gw, from_peer) = mpsc::channel(capacity.max(1));
    let (to_peer, from_gw) = mpsc::channel(capacity.max(1));
    (
        ChannelPort {
            rx: from_peer,
            tx: to_peer,
        },
        ChannelPeer {
            rx: from_gw,
            tx: to_gw,
        },
    )
}

impl ChannelPort {
    /// Next frame from the peer; `None` once the peer is gone. Cancel-safe.
    pub async fn recv(&mut self) -> Option<RxEvent> {
        let (frame, ts) = self.rx.recv().await?;
        Some(RxEvent::Frame {
            frame,
            kernel_ts_ns: Some(ts),
        })
    }

    /// Sends without waiting; `false` if the peer's queue is full or the peer is gone.
    pub fn try_send(&self, frame: &CanFrame) -> bool {
        self.tx.try_send((*frame, realtime_ns())).is_ok()
    }
}

impl ChannelPeer {
    /// Sends a frame to the gateway, stamped now; `false` if its queue is full or it is gone.
    pub fn send(&self, frame: &CanFrame) -> bool {
        self.tx.try_send((*frame, realtime_ns())).is_ok()
    }

    /// A frame from the gateway with the time it was sent, if one is waiting.
    pub fn try_recv(&mut self) -> Option<(CanFrame, u64)> {
        self.rx.try_recv().ok()
    }

    /// Waits for a frame from the gateway (blocking; not inside a runtime).
    pub fn blocking_recv(&mut self) -> Option<(CanFrame, u64)> {
        self.rx.blocking_recv()
    }
}
