//! CAN transports of the real-time shell, chosen by the `[transport]` table: SocketCAN
//! (`socketcan::tokio`, kernel timestamps, filters, error frames, netlink state), the
//! cannelloni CAN-over-UDP tunnel, and a channel-based in-process bus.
//!
//! Every transport turns bytes into [`RxEvent`]s and [`drivers::CanFrame`]s into bytes; none
//! of them interprets a frame (that is the core's job, through the drivers' `BusMap`).
//! Receiving is cancel-safe, so the shell can `select!` over it; sending never waits, so the
//! tick cannot block on the bus: a full queue is a counted drop.
//!
//! # Layout
//! - [`filter`]: receive filters from the `BusMap`, error-frame decoding (pure).
//! - [`socketcan`]: the SocketCAN port and its netlink watcher.
//! - [`tunnel`]: the cannelloni port.
//! - [`channel`]: the in-process real-time bus.

pub mod channel;
pub mod filter;
pub mod socketcan;
pub mod tunnel;

use std::io;

use drivers::{BusMap, CanFrame};
use serde::Serialize;

pub use filter::{BusCondition, Conditions};

use crate::config::{TransportConfig, TransportKind};
use crate::error::GatewayError;

/// How often the netlink watcher reads the controller state, ms. Error frames report a
/// bus-off at once; the watcher is the second path, for controllers whose error frames do not
/// get through (or are filtered away by a driver).
pub const NETLINK_POLL_MS: u64 = 100;

/// What a transport delivers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RxEvent {
    /// A classical data frame. `kernel_ts_ns` is the kernel's receive time (SocketCAN,
    /// `SO_TIMESTAMPNS`, ns since the UNIX epoch) or the in-process send time; `None` for the
    /// tunnel.
    Frame {
        /// The frame.
        frame: CanFrame,
        /// Receive timestamp, ns since the UNIX epoch.
        kernel_ts_ns: Option<u64>,
    },
    /// A kernel error frame.
    ErrorFrame {
        /// What it reports.
        conditions: Conditions,
        /// Its raw class bits (for the log).
        error_bits: u32,
        /// Receive timestamp.
        kernel_ts_ns: Option<u64>,
    },
    /// A controller state change read over netlink.
    Netlink(BusCondition),
    /// Something arrived that is not a classical data frame (RTR, FD, a bad tunnel
    /// datagram, a datagram from a stranger): already counted, nothing to hand on.
    Unsupported,
}

/// Per-transport counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TransportCounters {
    /// Data frames received.
    pub rx_frames: u64,
    /// Error frames received.
    pub rx_error_frames: u64,
    /// Things received and dropped (RTR, FD, bad datagrams).
    pub rx_unsupported: u64,
    /// Receive errors from the socket.
    pub rx_errors: u64,
    /// Frames sent.
    pub tx_frames: u64,
    /// Frames (or tunnel datagrams) dropped because the queue was full.
    pub tx_dropped: u64,
    /// Send errors other than a full queue.
    pub tx_errors: u64,
}

/// The open transport.
#[derive(Debug)]
pub enum CanPort {
    /// SocketCAN.
    SocketCan(socketcan::SocketCanPort),
    /// cannelloni tunnel.
    Tunnel(tunnel::TunnelPort),
    /// In-process channels.
    Channel(channel::ChannelPort),
}

/// An open transport with its counters.
#[derive(Debug)]
pub struct Transport {
    port: CanPort,
    name: String,
    counters: TransportCounters,
    /// A send failed because the interface is gone (ENETDOWN, ENODEV, ENXIO), and no send
    /// has worked since.
    send_down: bool,
    /// `send_down` began and nobody has taken the news yet ([`Transport::take_interface_down`]).
    down_unreported: bool,
}

impl Transport {
    /// Opens the transport `cfg` names (a validated config). `kind = "in_process"` cannot be
    /// opened from a config (there is no peer to connect to): use [`Transport::from_port`]
    /// with [`channel::pair`]. Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the interface or address, or [`GatewayError::Config`] for
    /// `in_process`.
    pub fn open(cfg: &TransportConfig, map: &BusMap) -> Result<Self, GatewayError> {
        let port = match cfg.kind {
            TransportKind::Socketcan => CanPort::SocketCan(socketcan::SocketCanPort::open(
                &cfg.interface,
                map,
                NETLINK_POLL_MS,
            )?),
            TransportKind::UdpTunnel => {
                let addr = |name: &'static str, v: &Option<String>| {
                    v.as_deref()
                        .and_then(|a| a.parse::<std::net::SocketAddr>().ok())
                        .ok_or_else(|| {
                            GatewayError::Config(crate::error::ConfigError::Field {
                                path: name.into(),
                                value: format!("{v:?}"),
                                rule: "must be host:port for kind = \"udp_tunnel\"".into(),
                            })
                        })
                };
                let listen = addr("transport.tunnel_listen", &cfg.tunnel_listen)?;
                let peer = addr("transport.tunnel_peer", &cfg.tunnel_peer)?;
                CanPort::Tunnel(tunnel::TunnelPort::open(listen, peer, &cfg.interface)?)
            }
            TransportKind::InProcess => {
                return Err(GatewayError::Config(crate::error::ConfigError::Field {
                    path: "transport.kind".into(),
                    value: "\"in_process\"".into(),
                    rule: "has no peer to open in real time; `gateway run` needs socketcan or udp_tunnel (`gateway demo` runs the in-process bus itself)".into(),
                }));
            }
        };
        Ok(Self::from_port(port, &cfg.interface))
    }

    /// Wraps an opened port.
    #[must_use]
    pub fn from_port(port: CanPort, name: &str) -> Self {
        Self {
            port,
            name: name.to_string(),
            counters: TransportCounters::default(),
            send_down: false,
            down_unreported: false,
        }
    }

    /// Bus name for the log channels.
    #[must_use]
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Counters so far.
    #[must_use]
    pub const fn counters(&self) -> TransportCounters {
        self.counters
    }

    /// The tunnel's own counters, for a tunnel.
    #[must_use]
    pub fn tunnel_counters(&self) -> Option<tunnel::TunnelCounters> {
        match &self.port {
            CanPort::Tunnel(t) => Some(t.counters()),
            _ => None,
        }
    }

    /// Next event. Cancel-safe. `Ok(None)` when an in-process peer has gone away.
    ///
    /// # Errors
    /// The socket's error (counted).
    pub async fn recv(&mut self) -> io::Result<Option<RxEvent>> {
        let r = match &mut self.port {
            CanPort::SocketCan(p) => p.recv().await.map(Some),
            CanPort::Tunnel(p) => p.recv().await.map(Some),
            CanPort::Channel(p) => Ok(p.recv().await),
        };
        match &r {
            Ok(Some(RxEvent::Frame { .. })) => self.counters.rx_frames += 1,
            Ok(Some(RxEvent::ErrorFrame { .. })) => self.counters.rx_error_frames += 1,
            Ok(Some(RxEvent::Unsupported)) => self.counters.rx_unsupported += 1,
            Ok(Some(RxEvent::Netlink(_)) | None) => {}
            Err(_) => self.counters.rx_errors += 1,
        }
        r
    }

    /// Sends (or, on the tunnel, queues) one frame without waiting. `false` if it was
    /// dropped.
    pub fn send(&mut self, frame: &CanFrame) -> bool {
        let ok = match &mut self.port {
            CanPort::SocketCan(p) => match p.try_send(frame) {
                Ok(true) => true,
                Ok(false) => {
                    self.counters.tx_dropped += 1;
                    return false;
                }
                Err(e) => {
                    self.counters.tx_errors += 1;
                    // The kernel reports an interface going down once, as a pending socket
                    // error, to whichever call comes first; every tick sends, so that is
                    // usually a send, and the receive side never hears of it.
                    let gone = matches!(
                        e.raw_os_error(),
                        Some(libc::ENETDOWN | libc::ENODEV | libc::ENXIO)
                    );
                    if gone && !self.send_down {
                        self.down_unreported = true;
                    }
                    self.send_down |= gone;
                    return false;
                }
            },
            CanPort::Tunnel(p) => p.queue(frame),
            CanPort::Channel(p) => p.try_send(frame),
        };
        if ok {
            self.counters.tx_frames += 1;
            self.send_down = false;
        } else {
            self.counters.tx_dropped += 1;
        }
        ok
    }

    /// `true` once per outage: a send found the interface gone (ENETDOWN, ENODEV, ENXIO) since
    /// the last call. The shell reports it to the core as [`BusCondition::Down`].
    pub fn take_interface_down(&mut self) -> bool {
        std::mem::take(&mut self.down_unreported)
    }

    /// Ends a batch: the tunnel sends its datagram; the others send frame by frame already.
    pub fn flush(&mut self) {
        if let CanPort::Tunnel(p) = &mut self.port
            && !p.flush()
        {
            self.counters.tx_dropped += 1;
        }
    }
}
