//! CAN over UDP in the cannelloni datagram format (the drivers' codec), so a stock
//! `cannelloni -I can0 -R <gateway> -r <port> -l <port> -t 1000` on the cab computer bridges
//! the machine bus to a gateway running elsewhere (README, "CAN over UDP with cannelloni":
//! without `-t 1000` it batches for 100 ms).
//!
//! Receiving: each datagram is decoded into a fixed buffer of frames that [`TunnelPort::recv`]
//! hands out one at a time, so `recv` stays cancel-safe. Only datagrams from the configured
//! peer are accepted; others are counted and dropped (the tunnel has no authentication, so
//! this is the least it can do). Frames carry no kernel timestamp: cannelloni does not convey
//! one (cannelloni issue #39). A datagram holding several frames with one id is *batched*: the
//! peer held them (cannelloni's `-t` buffer timeout, 100 ms by default) and they all arrive at
//! once; it is counted, and the first is reported with the fix (the estimator re-spaces such
//! samples and the supervisor names a resulting silence `batched_arrival`). Sending: the frames of one tick are batched into one datagram
//! and sent by [`TunnelPort::flush`] without waiting.

use std::io;
use std::net::SocketAddr;

use drivers::CanFrame;
use drivers::tunnel::{self, UDP_PAYLOAD_SIZE};
use tokio::net::UdpSocket;

use super::RxEvent;
use crate::error::GatewayError;
use crate::error::context;

/// Most frames one cannelloni datagram can hold: (1472 − 5) / 5 for empty frames.
const MAX_FRAMES_PER_DATAGRAM: usize =
    (UDP_PAYLOAD_SIZE - tunnel::HEADER_LEN) / tunnel::FRAME_HEADER_LEN;

/// Counters of the tunnel's own failure modes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TunnelCounters {
    /// Datagrams received from the peer.
    pub datagrams_rx: u64,
    /// Datagrams sent.
    pub datagrams_tx: u64,
    /// Datagrams from an address other than the peer.
    pub foreign_source: u64,
    /// Datagrams with a bad header.
    pub bad_header: u64,
    /// Frames skipped inside otherwise good datagrams (FD, RTR, error, truncated).
    pub bad_frames: u64,
    /// Gaps in the peer's 8-bit sequence number (lost or reordered datagrams).
    pub sequence_gaps: u64,
    /// Datagrams not sent because the socket buffer was full.
    pub tx_dropped: u64,
    /// Datagrams holding more than one frame with the same id (a batching peer).
    pub batched_datagrams: u64,
}

/// A bound tunnel endpoint.
#[derive(Debug)]
pub struct TunnelPort {
    socket: UdpSocket,
    peer: SocketAddr,
    name: String,
    rx_buf: Box<[u8; UDP_PAYLOAD_SIZE]>,
    pending: Box<[CanFrame; MAX_FRAMES_PER_DATAGRAM]>,
    pending_len: usize,
    pending_pos: usize,
    last_rx_seq: Option<u8>,
    tx_buf: Box<[u8; UDP_PAYLOAD_SIZE]>,
    tx_frames: Box<[CanFrame; MAX_FRAMES_PER_DATAGRAM]>,
    tx_len: usize,
    tx_count: usize,
    tx_seq: u8,
    counters: TunnelCounters,
}

impl TunnelPort {
    /// Binds `listen`; frames are exchanged with `peer`; `name` labels the bus in the log.
    /// Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the address if it cannot be bound.
    pub fn open(listen: SocketAddr, peer: SocketAddr, name: &str) -> Result<Self, GatewayError> {
        let std_sock = std::net::UdpSocket::bind(listen)
            .map_err(|e| context(format_args!("CAN tunnel bind {listen}"), e))?;
        Self::from_std(std_sock, peer, name)
    }

    /// Wraps an already bound socket (tests bind port 0 and read the address back).
    ///
    /// # Errors
    /// [`GatewayError::Io`] if the socket cannot be registered with tokio.
    pub fn from_std(
        std_sock: std::net::UdpSocket,
        peer: SocketAddr,
        name: &str,
    ) -> Result<Self, GatewayError> {
        let local = std_sock
            .local_addr()
            .map(|a| a.to_string())
            .unwrap_or_default();
        let udp_err = |e| context(format_args!("CAN tunnel {local}"), e);
        std_sock.set_nonblocking(true).map_err(udp_err)?;
        let socket = UdpSocket::from_std(std_sock).map_err(udp_err)?;
        let blank = CanFrame::new_standard(0, &[]).expect("id 0 is valid");
        Ok(Self {
            socket,
            peer,
            name: name.to_string(),
            rx_buf: Box::new([0; UDP_PAYLOAD_SIZE]),
            pending: Box::new([blank; MAX_FRAMES_PER_DATAGRAM]),
            pending_len: 0,
            pending_pos: 0,
            last_rx_seq: None,
            tx_buf: Box::new([0; UDP_PAYLOAD_SIZE]),
            tx_frames: Box::new([blank; MAX_FRAMES_PER_DATAGRAM]),
            tx_len: 0,
            tx_count: 0,
            tx_seq: 0,
            counters: TunnelCounters::default(),
        })
    }

    /// Name used for the log channels (`/can/<name>/rx`).
    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The local address.
    ///
    /// # Errors
    /// The socket's error.
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// Counters so far.
    #[must_use]
    pub const fn counters(&self) -> TunnelCounters {
        self.counters
    }

    /// Next frame from the peer. Cancel-safe: a datagram's frames are buffered in `self`.
    ///
    /// # Errors
    /// The socket's I/O error.
    pub async fn recv(&mut self) -> io::Result<RxEvent> {
        loop {
            if self.pending_pos < self.pending_len {
                let frame = self.pending[self.pending_pos];
                self.pending_pos += 1;
                return Ok(RxEvent::Frame {
                    frame,
                    kernel_ts_ns: None,
                });
            }
            let (n, from) = self.socket.recv_from(&mut self.rx_buf[..]).await?;
            if let Some(ev) = self.ingest(n, from) {
                return Ok(ev);
            }
        }
    }

    /// Decodes one received datagram into the pending buffer; returns an event to report
    /// instead of a frame, if any.
    fn ingest(&mut self, n: usize, from: SocketAddr) -> Option<RxEvent> {
        if from != self.peer {
            self.counters.foreign_source += 1;
            return Some(RxEvent::Unsupported);
        }
        match tunnel::decode_into(&self.rx_buf[..n], &mut self.pending[..]) {
            Ok(s) => {
                self.counters.datagrams_rx += 1;
                if let Some(last) = self.last_rx_seq
                    && s.seq != last.wrapping_add(1)
                {
                    self.counters.sequence_gaps += 1;
                }
                self.last_rx_seq = Some(s.seq);
                self.counters.bad_frames += s.skipped as u64;
                self.pending_len = s.decoded;
                self.pending_pos = 0;
                if let Some((id, n)) = repeated_id(&self.pending[..s.decoded]) {
                    self.counters.batched_datagrams += 1;
                    if self.counters.batched_datagrams == 1 {
                        tracing::warn!(
                            bus = %self.name,
                            peer = %self.peer,
                            "CAN tunnel: {n} frames with id {id:#x} in one datagram: the peer batches \
                             (cannelloni's -t buffer timeout, 100000 µs by default), so each sensor \
                             arrives in bursts; run cannelloni with -t 1000 (README, \"CAN over UDP \
                             with cannelloni\")"
                        );
                    }
                }
                if s.skipped > 0 {
                    return Some(RxEvent::Unsupported);
                }
                None
            }
            Err(_) => {
                self.counters.bad_header += 1;
                Some(RxEvent::Unsupported)
            }
        }
    }

    /// Adds `frame` to the datagram being built; sends the full one first if it does not
    /// fit. Returns `false` if a datagram had to be dropped.
    pub fn queue(&mut self, frame: &CanFrame) -> bool {
        let mut ok = true;
        if self.tx_len + tunnel::FRAME_HEADER_LEN + frame.len() > UDP_PAYLOAD_SIZE
            || self.tx_count == MAX_FRAMES_PER_DATAGRAM
        {
            ok = self.flush();
        }
        if self.tx_count == 0 {
            self.tx_len = tunnel::HEADER_LEN;
        }
        self.tx_frames[self.tx_count] = *frame;
        self.tx_count += 1;
        self.tx_len += tunnel::FRAME_HEADER_LEN + frame.len();
        ok
    }

    /// Sends the queued frames as one datagram, without waiting. Returns `false` if the
    /// socket buffer was full (the datagram is dropped and counted).
    pub fn flush(&mut self) -> bool {
        if self.tx_count == 0 {
            return true;
        }
        let n = self.tx_count;
        let seq = self.tx_seq;
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.tx_count = 0;
        self.tx_len = 0;
        // `queue` keeps the batch within one datagram, so encoding cannot run out of room.
        let Ok(len) = tunnel::encode(seq, &self.tx_frames[..n], &mut self.tx_buf[..]) else {
            self.counters.tx_dropped += 1;
            return false;
        };
        match self.socket.try_send_to(&self.tx_buf[..len], self.peer) {
            Ok(_) => {
                self.counters.datagrams_tx += 1;
                true
            }
            Err(_) => {
                self.counters.tx_dropped += 1;
                false
            }
        }
    }
}

/// The first id that occurs more than once in `frames`, with its count. Quadratic without
/// allocation: a datagram holds at most 294 frames, a batched one of this bus about 40.
fn repeated_id(frames: &[CanFrame]) -> Option<(u32, usize)> {
    frames.iter().enumerate().find_map(|(i, f)| {
        let n = 1 + frames[i + 1..].iter().filter(|g| g.id() == f.id()).count();
        (n > 1).then_some((f.id(), n))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeated_ids_are_found() {
        let f = |id| CanFrame::new_extended(id, &[1]).unwrap();
        assert_eq!(repeated_id(&[f(1), f(2), f(3)]), None);
        assert_eq!(repeated_id(&[f(1), f(2), f(1), f(1)]), Some((1, 3)));
        assert_eq!(repeated_id(&[]), None);
    }
}
