//! The remote station's end of the supervisory link (`gateway remote`): sends goals, tasks,
//! mode requests and heartbeats as authenticated datagrams, and receives telemetry.
//!
//! Every station process starts a fresh random session, so several can run side by side (a
//! `heartbeat` in one terminal, `goal` and `mode` commands in another): the gateway tracks the
//! most recent sessions side by side and applies commands in the order they were issued
//! (see `drivers::link`). Telemetry goes
//! to `[link] peer`, so `watch` binds that address; with no `peer` configured the gateway
//! answers the last authenticated sender, and `watch` sends heartbeats itself to be it.

use std::net::SocketAddr;
use std::time::Duration;

use drivers::link::{
    AuthSuite, Direction, Goal, LinkKey, LinkMessage, LinkReceiver, LinkSender, MAX_PACKET_LEN,
    ModeRequest, OperatingMode, Received, ReceiverLimits, Telemetry,
};
use tokio::net::UdpSocket;

use gateway_core::config::LinkConfig;
use gateway_core::error::GatewayError;
use gateway_core::error::context;
use gateway_core::fault::Fault;

/// Where the station sends: `explicit`, else `[link] listen` with an unspecified address
/// (`0.0.0.0`, `::`) replaced by loopback.
///
/// # Errors
/// [`GatewayError::Config`] if `listen` is not `host:port`.
pub fn gateway_addr(
    cfg: &LinkConfig,
    explicit: Option<SocketAddr>,
) -> Result<SocketAddr, GatewayError> {
    if let Some(a) = explicit {
        return Ok(a);
    }
    let mut a: SocketAddr = cfg.listen.parse().map_err(|_| {
        GatewayError::Config(gateway_core::error::ConfigError::Field {
            path: "link.listen".into(),
            value: cfg.listen.clone(),
            rule: "must be host:port".into(),
        })
    })?;
    if a.ip().is_unspecified() {
        a.set_ip(if a.is_ipv4() {
            std::net::Ipv4Addr::LOCALHOST.into()
        } else {
            std::net::Ipv6Addr::LOCALHOST.into()
        });
    }
    Ok(a)
}

/// A station endpoint.
pub struct Station {
    sock: UdpSocket,
    gateway: SocketAddr,
    tx: LinkSender,
    rx: LinkReceiver,
    buf: [u8; MAX_PACKET_LEN],
    /// Telemetry datagrams that failed authentication or the replay/age checks.
    pub rejected: u64,
}

impl core::fmt::Debug for Station {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Station")
            .field("gateway", &self.gateway)
            .field("rejected", &self.rejected)
            .finish_non_exhaustive()
    }
}

impl Station {
    /// Binds `bind` and prepares both directions of the link with `key` and the config's
    /// suite and age limits. Must be called inside a tokio runtime.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the address; the system random source for the session.
    pub fn new(
        cfg: &LinkConfig,
        key: &LinkKey,
        gateway: SocketAddr,
        bind: SocketAddr,
    ) -> Result<Self, GatewayError> {
        let s = std::net::UdpSocket::bind(bind)
            .map_err(|e| context(format_args!("station bind {bind}"), e))?;
        s.set_nonblocking(true)
            .map_err(|e| context("station socket", e))?;
        let sock = UdpSocket::from_std(s).map_err(|e| context("station socket", e))?;
        let session =
            gateway_core::link::random_session().map_err(|e| context("/dev/urandom", e))?;
        Ok(Self::with_socket(
            sock,
            cfg.suite,
            cfg.max_age_ms,
            cfg.max_future_ms,
            key,
            gateway,
            session,
        ))
    }

    /// From parts (tests).
    #[must_use]
    pub fn with_socket(
        sock: UdpSocket,
        suite: AuthSuite,
        max_age_ms: u32,
        max_future_ms: u32,
        key: &LinkKey,
        gateway: SocketAddr,
        session: drivers::link::SessionId,
    ) -> Self {
        Self {
            sock,
            gateway,
            tx: LinkSender::new(key, suite, Direction::StationToGateway, session),
            rx: LinkReceiver::new(
                key,
                suite,
                Direction::GatewayToStation,
                ReceiverLimits {
                    max_age_ns: u64::from(max_age_ms) * 1_000_000,
                    max_future_ns: u64::from(max_future_ms) * 1_000_000,
                },
            ),
            buf: [0; MAX_PACKET_LEN],
            rejected: 0,
        }
    }

    /// The bound address.
    ///
    /// # Errors
    /// The socket's error.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.sock.local_addr()
    }

    /// Seals and sends one message.
    ///
    /// # Errors
    /// [`GatewayError::Io`] if it cannot be sealed or sent.
    pub async fn send(&mut self, msg: &LinkMessage) -> Result<(), GatewayError> {
        let n = self
            .tx
            .seal(msg, gateway_core::clock::unix_now_ns(), &mut self.buf)
            .map_err(|e| {
                GatewayError::Io(std::io::Error::other(format!("sealing {msg:?}: {e}")))
            })?;
        self.sock
            .send_to(&self.buf[..n], self.gateway)
            .await
            .map_err(|e| context(format_args!("send to gateway {}", self.gateway), e))?;
        Ok(())
    }

    /// The next authenticated telemetry within `timeout`; `Ok(None)` on timeout. Datagrams
    /// that fail the checks are counted in [`Station::rejected`] and skipped.
    ///
    /// # Errors
    /// [`GatewayError::Io`] on a socket error.
    pub async fn recv_telemetry(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<(Telemetry, Received)>, GatewayError> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let r = tokio::time::timeout_at(deadline, self.sock.recv_from(&mut self.buf)).await;
            let Ok(r) = r else { return Ok(None) };
            let (n, _) = r.map_err(|e| context("station receive", e))?;
            match self
                .rx
                .open(&mut self.buf[..n], gateway_core::clock::unix_now_ns())
            {
                Ok(p) => {
                    if let LinkMessage::Telemetry(t) = p.msg {
                        return Ok(Some((t, p)));
                    }
                }
                Err(_) => self.rejected += 1,
            }
        }
    }
}

/// Parses `run|stop|reset|collect|idle`.
///
/// # Errors
/// The accepted words.
pub fn parse_mode(s: &str) -> Result<ModeRequest, String> {
    Ok(match s {
        "run" => ModeRequest::Run,
        "stop" => ModeRequest::Stop,
        "reset" => ModeRequest::Reset,
        "collect" => ModeRequest::Collect,
        "idle" => ModeRequest::Idle,
        _ => {
            return Err(format!(
                "unknown mode {s:?}: use run, stop, reset, collect or idle"
            ));
        }
    })
}

/// Lower-case name of a telemetry mode.
#[must_use]
pub const fn mode_name(m: OperatingMode) -> &'static str {
    match m {
        OperatingMode::Idle => "idle",
        OperatingMode::Run => "run",
        OperatingMode::Collect => "collect",
        OperatingMode::ResetToStart => "reset_to_start",
        OperatingMode::Stopped => "stopped",
        OperatingMode::Faulted => "faulted",
    }
}

/// Why the machine is not armed and what to type, from its telemetry; `None` unless faulted.
/// A machine faulted on nothing but the geometry (workspace, joint limits) reads as "not
/// armed: reset-to-start needed", as a parked machine is (standing outside the workspace
/// before anything moved it): reset-to-start is what re-arms it either way.
#[must_use]
pub fn not_armed(t: &Telemetry, reset_command: &str) -> Option<String> {
    if t.mode != OperatingMode::Faulted {
        return None;
    }
    let geometric = Fault::Workspace.bit() | Fault::JointLimit.bit();
    let faults = gateway_core::fault::fault_names(t.faults);
    Some(if t.faults != 0 && t.faults & !geometric == 0 {
        format!(
            "not armed: reset-to-start needed (outside the {}); type `{reset_command}`",
            faults.join(" and ").replace('_', " ")
        )
    } else {
        format!(
            "not armed: FAULTS {}; once the cause is fixed, type `{reset_command}`",
            faults.join(",")
        )
    })
}

/// One line for the terminal; `reset_command` is named when the machine is not armed.
#[must_use]
pub fn format_telemetry(t: &Telemetry, reset_command: &str) -> String {
    let d = |v: f32| f64::from(v).to_degrees();
    let faults = gateway_core::fault::fault_names(t.faults);
    format!(
        "{:<14} q=[{:7.2} {:7.2} {:7.2}]° qd=[{:6.2} {:6.2} {:6.2}]°/s u=[{:5.2} {:5.2} {:5.2}] rpm={:6.0} goal={} wp={} ticks={} overruns={} bad_frames={} link_drops={}{}",
        mode_name(t.mode),
        d(t.q_rad[0]),
        d(t.q_rad[1]),
        d(t.q_rad[2]),
        d(t.qd_rad_s[0]),
        d(t.qd_rad_s[1]),
        d(t.qd_rad_s[2]),
        t.u[0],
        t.u[1],
        t.u[2],
        t.engine_rpm,
        t.goal_id,
        t.waypoint,
        t.counters[0],
        t.counters[1],
        t.counters[2],
        t.counters[3],
        match not_armed(t, reset_command) {
            Some(why) => format!("  {why}"),
            None if faults.is_empty() => String::new(),
            None => format!(" FAULTS: {}", faults.join(",")),
        }
    )
}

/// Telemetry as one JSON object (for `watch --json`).
#[must_use]
pub fn telemetry_json(t: &Telemetry, r: &Received, reset_command: &str) -> String {
    let age_ms =
        (gateway_core::clock::unix_now_ns() as i128 - i128::from(r.t_send_ns)) as f64 * 1e-6;
    serde_json::json!({
        "mode": mode_name(t.mode),
        "q_rad": t.q_rad,
        "qd_rad_s": t.qd_rad_s,
        "u": t.u,
        "engine_rpm": if t.engine_rpm.is_finite() { Some(t.engine_rpm) } else { None },
        "faults": t.faults,
        "fault_names": gateway_core::fault::fault_names(t.faults),
        "not_armed": not_armed(t, reset_command),
        "ticks": t.counters[0],
        "overruns": t.counters[1],
        "bad_frames": t.counters[2],
        "link_drops": t.counters[3],
        "goal_id": t.goal_id,
        "waypoint": t.waypoint,
        "seq": r.seq,
        "age_ms": age_ms,
    })
    .to_string()
}

/// A joint-target goal in degrees.
#[must_use]
pub fn joint_goal(goal_id: u32, q_deg: [f64; 3]) -> Goal {
    Goal::Joints {
        goal_id,
        q_rad: q_deg.map(|d| d.to_radians() as f32),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn telemetry(mode: OperatingMode, faults: u64) -> Telemetry {
        Telemetry {
            mode,
            q_rad: [0.0; 3],
            qd_rad_s: [0.0; 3],
            u: [0.0; 3],
            engine_rpm: f32::NAN,
            faults,
            counters: [0; 4],
            goal_id: 0,
            waypoint: 0,
        }
    }

    /// Issue 14, item 3: a machine faulted on nothing but the geometry reads as "not armed:
    /// reset-to-start needed" with the command; any other fault names the faults.
    #[test]
    fn a_parked_machine_reads_as_not_armed_with_the_command() {
        let cmd = "gateway remote --config bench.toml mode reset";
        let parked = telemetry(OperatingMode::Faulted, Fault::Workspace.bit());
        assert_eq!(
            not_armed(&parked, cmd).as_deref(),
            Some(
                "not armed: reset-to-start needed (outside the workspace); type `gateway remote --config bench.toml mode reset`"
            )
        );
        let line = format_telemetry(&parked, cmd);
        assert!(line.contains("not armed: reset-to-start needed"), "{line}");
        assert!(!line.contains("FAULTS"), "{line}");
        let other = telemetry(
            OperatingMode::Faulted,
            Fault::Workspace.bit() | Fault::BoomSensorTimeout.bit(),
        );
        let why = not_armed(&other, cmd).unwrap();
        assert!(
            why.starts_with("not armed: FAULTS ") && why.contains("boom_sensor_timeout"),
            "{why}"
        );
        assert_eq!(not_armed(&telemetry(OperatingMode::Idle, 0), cmd), None);
        assert!(!format_telemetry(&telemetry(OperatingMode::Idle, 0), cmd).contains("armed"));
    }
}
