//! SocketCAN through `socketcan::tokio`: one raw socket with the [`BusMap`]'s receive
//! filters, the error filter, `CAN_RAW_RECV_OWN_MSGS` off (our own frames never come back), kernel receive timestamps (`SO_TIMESTAMPNS`), and a netlink
//! watcher thread that reports controller state changes (vcan reports none; a real `can0`
//! does, also when a bus-off happens while no error frame gets through).
//!
//! Sending uses `try_write_frame`: the tick never waits on the bus. A full socket or qdisc
//! queue (`EAGAIN`/`ENOBUFS`, which is what a controller in bus-off produces) is a counted
//! drop, and the core's safety supervisor sees the consequences through sensor liveness and
//! the bus events.

use std::io;
use std::time::{Duration, UNIX_EPOCH};

use drivers::{BusMap, CanFrame};
use socketcan::{
    CanFilter, CanInterface, EmbeddedFrame, ExtendedId, Id, SocketOptions, StandardId,
};
use tokio::sync::mpsc;

use super::RxEvent;
use super::filter::{self, BusCondition};
use crate::error::GatewayError;
use crate::error::context;

/// An open SocketCAN interface.
#[derive(Debug)]
pub struct SocketCanPort {
    socket: socketcan::tokio::CanSocket,
    interface: String,
    /// Controller state changes from the netlink watcher thread.
    states: Option<mpsc::Receiver<BusCondition>>,
}

fn can_err(interface: &str, source: io::Error) -> GatewayError {
    context(format_args!("CAN interface {interface}"), source)
}

impl SocketCanPort {
    /// Opens `interface`, installs the filters and timestamps, and starts the netlink
    /// watcher if `netlink_poll_ms > 0`. Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the interface if it does not exist or a socket option is
    /// refused.
    pub fn open(interface: &str, map: &BusMap, netlink_poll_ms: u64) -> Result<Self, GatewayError> {
        let name = interface;
        let socket = socketcan::tokio::CanSocket::open(name).map_err(|e| can_err(name, e))?;
        let filters: Vec<CanFilter> = filter::rx_filters(map)
            .iter()
            .map(|f| CanFilter::new(f.id, f.mask))
            .collect();
        socket.set_filters(&filters).map_err(|e| can_err(name, e))?;
        socket
            .set_error_filter(filter::ERROR_FILTER_MASK)
            .map_err(|e| can_err(name, e))?;
        // Never hand this socket its own frames (the kernel default, set explicitly; loopback
        // to other sockets stays on, so candump and a bench plant on the host see them). A
        // frame with our source address on a command PGN that arrives is then always another
        // node's, which the core trips on (`foreign_commander`, issue 13 finding 11).
        socket
            .set_recv_own_msgs(false)
            .map_err(|e| can_err(name, e))?;
        socket
            .set_recv_timestamp(true)
            .map_err(|e| can_err(name, e))?;
        let states = if netlink_poll_ms > 0 {
            Some(spawn_state_watcher(
                name,
                Duration::from_millis(netlink_poll_ms),
            )?)
        } else {
            None
        };
        Ok(Self {
            socket,
            interface: interface.to_string(),
            states,
        })
    }

    /// The interface name.
    #[must_use]
    pub fn interface(&self) -> &str {
        &self.interface
    }

    /// Waits for the next frame, error frame or controller state change. Cancel-safe.
    ///
    /// # Errors
    /// The socket's I/O error (`ENETDOWN` when the interface goes down).
    pub async fn recv(&mut self) -> io::Result<RxEvent> {
        let states = &mut self.states;
        tokio::select! {
            biased;
            Some(c) = async { match states { Some(rx) => rx.recv().await, None => None } } => {
                Ok(RxEvent::Netlink(c))
            }
            r = self.socket.read_frame_with_timestamps() => {
                let (frame, ts) = r?;
                let kernel_ts_ns = ts
                    .socket
                    .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
                    .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
                Ok(convert_rx(&frame, kernel_ts_ns))
            }
        }
    }

    /// Queues `frame` without waiting. `Ok(false)` if the kernel queue is full (the frame is
    /// dropped, the caller counts it).
    ///
    /// # Errors
    /// Any other socket error.
    pub fn try_send(&self, frame: &CanFrame) -> io::Result<bool> {
        let f = to_socketcan(frame);
        match self.socket.try_write_frame(f) {
            Ok(()) => Ok(true),
            Err(e)
                if e.kind() == io::ErrorKind::WouldBlock
                    || e.raw_os_error() == Some(105 /* ENOBUFS */) =>
            {
                Ok(false)
            }
            Err(e) => Err(e),
        }
    }
}

/// socketcan frame → transport event.
fn convert_rx(frame: &socketcan::CanFrame, kernel_ts_ns: Option<u64>) -> RxEvent {
    match frame {
        socketcan::CanFrame::Data(d) => {
            let (id, extended) = match d.id() {
                Id::Standard(s) => (u32::from(s.as_raw()), false),
                Id::Extended(e) => (e.as_raw(), true),
            };
            match CanFrame::new(id, extended, d.data()) {
                Ok(frame) => RxEvent::Frame {
                    frame,
                    kernel_ts_ns,
                },
                Err(_) => RxEvent::Unsupported,
            }
        }
        socketcan::CanFrame::Remote(_) => RxEvent::Unsupported,
        socketcan::CanFrame::Error(e) => {
            let mut data = [0u8; 8];
            let src = e.data();
            let n = src.len().min(8);
            data[..n].copy_from_slice(&src[..n]);
            RxEvent::ErrorFrame {
                conditions: filter::classify_error(e.error_bits(), &data),
                error_bits: e.error_bits(),
                kernel_ts_ns,
            }
        }
    }
}

/// drivers frame → socketcan frame. `CanFrame`'s constructors guarantee the id range and
/// length, so the conversions cannot fail; the fallbacks only keep this total.
fn to_socketcan(frame: &CanFrame) -> socketcan::CanFrame {
    let id: Id = if frame.is_extended() {
        ExtendedId::new(frame.id())
            .map(Id::Extended)
            .unwrap_or(Id::Extended(ExtendedId::ZERO))
    } else {
        StandardId::new(frame.id() as u16)
            .map(Id::Standard)
            .unwrap_or(Id::Standard(StandardId::ZERO))
    };
    socketcan::CanFrame::new(id, frame.data())
        .unwrap_or_else(|| socketcan::CanFrame::new(id, &[]).expect("empty frame always fits"))
}

fn condition_of(state: socketcan::nl::CanState) -> BusCondition {
    use socketcan::nl::CanState;
    match state {
        CanState::ErrorActive => BusCondition::ErrorActive,
        CanState::ErrorWarning => BusCondition::ErrorWarning,
        CanState::ErrorPassive => BusCondition::ErrorPassive,
        CanState::BusOff => BusCondition::BusOff,
        CanState::Stopped | CanState::Sleeping => BusCondition::Down,
    }
}

/// A thread that reads the controller state over netlink every `period` and sends each
/// change. A driver that reports no state (vcan) makes the thread exit after its first read.
fn spawn_state_watcher(
    interface: &str,
    period: Duration,
) -> Result<mpsc::Receiver<BusCondition>, GatewayError> {
    let iface = CanInterface::open(interface)
        .map_err(|e| can_err(interface, io::Error::other(e.to_string())))?;
    let (tx, rx) = mpsc::channel(16);
    let name = interface.to_string();
    std::thread::Builder::new()
        .name(format!("can-state-{name}"))
        .spawn(move || {
            let mut last = None;
            loop {
                match iface.state() {
                    Ok(Some(s)) => {
                        let c = condition_of(s);
                        if last != Some(c) {
                            // After the first read only changes matter; the first is sent
                            // too unless it is the normal state.
                            if (last.is_some() || c != BusCondition::ErrorActive)
                                && tx.blocking_send(c).is_err()
                            {
                                return;
                            }
                            last = Some(c);
                        }
                    }
                    Ok(None) => {
                        tracing::debug!(interface = %name, "driver reports no CAN state; netlink watcher stops");
                        return;
                    }
                    Err(e) => {
                        tracing::warn!(interface = %name, error = %e, "netlink CAN state read failed");
                    }
                }
                if tx.is_closed() {
                    return;
                }
                std::thread::sleep(period);
            }
        })
        .map_err(GatewayError::Io)?;
    Ok(rx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_convert_both_ways() {
        for f in [
            CanFrame::new_extended(0x0CFE_3127, &[0, 0xFD, 0x30, 0, 0, 0xFF, 0xFF, 0xFF]).unwrap(),
            CanFrame::new_standard(0x123, &[0xDE, 0xAD]).unwrap(),
            CanFrame::new_extended(0x1FFF_FFFF, &[]).unwrap(),
        ] {
            let s = to_socketcan(&f);
            match convert_rx(&s, Some(7)) {
                RxEvent::Frame {
                    frame,
                    kernel_ts_ns,
                } => {
                    assert_eq!(frame, f);
                    assert_eq!(kernel_ts_ns, Some(7));
                }
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn error_frames_become_conditions() {
        let e = socketcan::CanErrorFrame::new_error(filter::CAN_ERR_BUSOFF, &[0; 8]).unwrap();
        match convert_rx(&socketcan::CanFrame::Error(e), None) {
            RxEvent::ErrorFrame { conditions, .. } => {
                assert!(conditions.contains(BusCondition::BusOff));
            }
            other => panic!("{other:?}"),
        }
    }
}
