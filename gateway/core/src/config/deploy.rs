//! The deployment tables: `[controller]`, `[task]`, `[collect]`, `[link]`, `[transport]`,
//! `[logging]`, `[live]`, `[sim]`.

use serde::Deserialize;

use super::machine::{Gear, MachineConfig};
use super::{in_range, in_range_u, interval};
use crate::error::ConfigError;

/// `[task]`: turning goals into references and deciding when a waypoint is reached.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// Waypoint task run at start (relative to the config file); absent: wait for goals.
    #[serde(default)]
    pub file: Option<String>,
    /// A waypoint is reached when every joint is within this of its target (rad) …
    pub reach_tolerance_rad: f64,
    /// … and every joint is slower than this (rad/s) …
    pub settle_speed_rad_s: f64,
    /// … continuously for this long (ms).
    pub settle_ms: u32,
    /// A waypoint not reached this long after its reference arrived fails the task (s).
    pub waypoint_timeout_s: f64,
    /// Pause at a grasp or release waypoint while the grapple closes or opens (ms).
    pub dwell_ms: u32,
    /// Payload attached at a grasp waypoint (kg, simulation payload message).
    pub payload_kg: f64,
    /// Ramp time of the payload message (ms).
    pub payload_ramp_ms: u32,
    /// Speed limit of a joint-target goal (rad/s) — task waypoints carry their own.
    pub joint_goal_speed_rad_s: f64,
    /// Acceleration limit of every reference (rad/s²).
    pub accel_rad_s2: f64,
}

impl TaskConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        in_range(
            "task.reach_tolerance_rad",
            self.reach_tolerance_rad,
            1e-4,
            0.5,
        )?;
        in_range(
            "task.settle_speed_rad_s",
            self.settle_speed_rad_s,
            1e-4,
            1.0,
        )?;
        in_range_u("task.settle_ms", u64::from(self.settle_ms), 0, 10_000)?;
        in_range(
            "task.waypoint_timeout_s",
            self.waypoint_timeout_s,
            1.0,
            3600.0,
        )?;
        in_range_u("task.dwell_ms", u64::from(self.dwell_ms), 0, 60_000)?;
        in_range("task.payload_kg", self.payload_kg, 0.0, 64_255.0)?;
        in_range_u(
            "task.payload_ramp_ms",
            u64::from(self.payload_ramp_ms),
            0,
            65_535,
        )?;
        in_range(
            "task.joint_goal_speed_rad_s",
            self.joint_goal_speed_rad_s,
            0.01,
            2.0,
        )?;
        in_range("task.accel_rad_s2", self.accel_rad_s2, 0.01, 20.0)
    }
}

/// What collect mode excites.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollectSchedule {
    /// Open-loop random sines on the valves only.
    OpenLoop,
    /// Random-sine references tracked by the PID baseline only.
    ClosedLoop,
    /// Alternate the two, `phase_s` each.
    Alternate,
}

/// `[collect.closed_loop]`: random-sine joint references tracked by the PID baseline.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClosedLoopCollectConfig {
    /// Amplitude range per joint `[[min, max]; 3]` (deg), about the start pose.
    pub amplitude_deg: [[f64; 2]; 3],
    /// Frequency range (Hz).
    pub frequency_hz: [f64; 2],
}

/// `[collect]`: data collection for the model (paper §III-B, issue 6).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CollectConfig {
    /// Seed of every random draw: the same seed gives the same excitation.
    pub seed: u64,
    /// Open loop, closed loop or both in turn.
    pub schedule: CollectSchedule,
    /// Length of each phase when alternating (s).
    pub phase_s: f64,
    /// Each sine segment lasts a random time in `[min, max]` (s) before new draws.
    pub segment_s: [f64; 2],
    /// Open-loop valve amplitude range per joint `[[min, max]; 3]` (fraction of full flow).
    pub amplitude: [[f64; 2]; 3],
    /// Open-loop frequency range (Hz).
    pub frequency_hz: [f64; 2],
    /// Draw a gear per segment (else `gear` throughout).
    pub vary_gears: bool,
    /// Gear when not varied (and of the closed-loop phase).
    pub gear: Gear,
    /// The collect volume is the workspace shrunk by this (m): leaving it halts the excitation
    /// at once, drives back to the start pose and goes on, without a latched fault.
    pub soft_margin_m: f64,
    /// And the joint limits shrunk by this (deg).
    pub soft_joint_margin_deg: f64,
    /// The halt also looks this far ahead (s): it checks the pose the machine heads for at
    /// its current rates, so a fast joint stops inside the collect volume, not past it.
    pub lookahead_s: f64,
    /// Speed limit per joint of the drive back to the start pose after a halt (deg/s); the
    /// rest of the drive is `[safety.reset]`.
    pub return_speed_deg_s: [f64; 3],
    /// The closed-loop phase.
    pub closed_loop: ClosedLoopCollectConfig,
}

impl CollectConfig {
    pub(crate) fn validate(&self, m: &MachineConfig) -> Result<(), ConfigError> {
        in_range("collect.phase_s", self.phase_s, 1.0, 86_400.0)?;
        interval("collect.segment_s", self.segment_s, 0.1, 600.0)?;
        for i in 0..3 {
            interval(
                &format!("collect.amplitude[{i}]"),
                self.amplitude[i],
                0.0,
                1.0,
            )?;
            interval(
                &format!("collect.closed_loop.amplitude_deg[{i}]"),
                self.closed_loop.amplitude_deg[i],
                0.0,
                180.0,
            )?;
        }
        interval("collect.frequency_hz", self.frequency_hz, 0.001, 10.0)?;
        interval(
            "collect.closed_loop.frequency_hz",
            self.closed_loop.frequency_hz,
            0.001,
            5.0,
        )?;
        in_range("collect.soft_margin_m", self.soft_margin_m, 0.0, 5.0)?;
        in_range("collect.lookahead_s", self.lookahead_s, 0.0, 5.0)?;
        for (i, v) in self.return_speed_deg_s.iter().enumerate() {
            in_range(
                &format!("collect.return_speed_deg_s[{i}]"),
                *v,
                0.1,
                m.max_speed_deg_s[i],
            )?;
        }
        let span = (m.boom_limits_deg[1] - m.boom_limits_deg[0])
            .min(m.arm_limits_deg[1] - m.arm_limits_deg[0]);
        in_range(
            "collect.soft_joint_margin_deg",
            self.soft_joint_margin_deg,
            0.0,
            span / 2.0 - 1.0,
        )
    }
}

/// `[link]`: the supervisory UDP link to the remote station.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// Off: no endpoint, goals and modes only from the task file / the local API.
    pub enabled: bool,
    /// UDP address the gateway listens on (`host:port`).
    pub listen: String,
    /// Where telemetry goes; absent: to the last authenticated sender.
    #[serde(default)]
    pub peer: Option<String>,
    /// Pre-shared key file (64 hex digits, owner-only permissions), relative to the config.
    pub key_file: String,
    /// Authentication suite: "chacha20poly1305" or "hmac-sha256".
    pub suite: drivers::link::AuthSuite,
    /// Oldest acceptable datagram (ms, sender's timestamp against ours).
    pub max_age_ms: u32,
    /// Largest tolerated lead of the sender's clock (ms).
    pub max_future_ms: u32,
    /// Telemetry period (ms): 20 to 100 (50 to 10 Hz).
    pub telemetry_period_ms: u32,
}

impl LinkConfig {
    pub(crate) fn validate(&self, s: &super::SafetyConfig) -> Result<(), ConfigError> {
        if self.enabled && self.key_file.trim().is_empty() {
            return Err(ConfigError::field(
                "link.key_file",
                "\"\"",
                "must name the key file when the link is enabled",
            ));
        }
        if self.enabled && self.listen.parse::<std::net::SocketAddr>().is_err() {
            return Err(ConfigError::field(
                "link.listen",
                &self.listen,
                "must be host:port",
            ));
        }
        if let Some(p) = &self.peer
            && p.parse::<std::net::SocketAddr>().is_err()
        {
            return Err(ConfigError::field("link.peer", p, "must be host:port"));
        }
        in_range_u("link.max_age_ms", u64::from(self.max_age_ms), 1, 60_000)?;
        in_range_u(
            "link.max_future_ms",
            u64::from(self.max_future_ms),
            0,
            60_000,
        )?;
        in_range_u(
            "link.telemetry_period_ms",
            u64::from(self.telemetry_period_ms),
            20,
            100,
        )?;
        if self.max_age_ms > s.link_timeout_ms {
            return Err(ConfigError::field(
                "link.max_age_ms",
                self.max_age_ms,
                "must not exceed safety.link_timeout_ms (a datagram older than the timeout cannot prove the link alive)",
            ));
        }
        Ok(())
    }
}

/// How the gateway reaches the CAN bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransportKind {
    /// SocketCAN interface `interface`.
    Socketcan,
    /// CAN-over-UDP (cannelloni) between `tunnel_listen` and `tunnel_peer`.
    UdpTunnel,
    /// The in-process bus of the lockstep simulation (`gateway demo`, tests).
    InProcess,
}

/// `[transport]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransportConfig {
    /// Which transport.
    pub kind: TransportKind,
    /// Interface name (SocketCAN) or label of the bus in the log (`/can/<interface>/rx`).
    pub interface: String,
    /// Tunnel: local UDP address.
    #[serde(default)]
    pub tunnel_listen: Option<String>,
    /// Tunnel: the cab computer's UDP address.
    #[serde(default)]
    pub tunnel_peer: Option<String>,
    /// Tunnel: the buffer timeout the peer's cannelloni runs with (its `-t`, µs): how long it
    /// may hold a frame before it sends the datagram. Absent: cannelloni's default, 100000.
    /// Only compared with the sensor timeouts ([`TransportConfig::batching_warnings`]).
    #[serde(default)]
    pub tunnel_buffer_timeout_us: Option<u32>,
}

/// cannelloni's default `-t` (µs).
pub const CANNELLONI_DEFAULT_TIMEOUT_US: u32 = 100_000;

impl TransportConfig {
    /// The tunnel's batching against the sensor timeouts: one line per timeout it can break
    /// (empty for other transports). A frame can wait up to `-t` in cannelloni's buffer, so
    /// a sensor's frames can arrive as far apart as `-t` plus its period, several to one
    /// datagram; a timeout below twice `-t` then calls a live sensor dead (`batched_arrival`).
    #[must_use]
    pub fn batching_warnings(&self, sensors: &super::SensorsConfig) -> Vec<String> {
        if self.kind != TransportKind::UdpTunnel {
            return Vec::new();
        }
        let (t_us, said) = match self.tunnel_buffer_timeout_us {
            Some(t) => (t, "transport.tunnel_buffer_timeout_us"),
            None => (
                CANNELLONI_DEFAULT_TIMEOUT_US,
                "cannelloni's default -t (transport.tunnel_buffer_timeout_us absent)",
            ),
        };
        let t_ms = f64::from(t_us) / 1000.0;
        [
            ("sensors.boom_timeout_ms", sensors.boom_timeout_ms),
            ("sensors.arm_timeout_ms", sensors.arm_timeout_ms),
            ("sensors.swing_timeout_ms", sensors.swing_timeout_ms),
            ("sensors.engine_timeout_ms", sensors.engine_timeout_ms),
            ("sensors.valve_feedback_timeout_ms", sensors.valve_feedback_timeout_ms),
        ]
        .into_iter()
        .filter(|(_, to)| 2.0 * t_ms >= f64::from(*to))
        .map(|(name, to)| {
            format!(
                "the tunnel batches frames for up to {t_ms} ms ({said} = {t_us} µs), against {name} = {to}:                  a live sensor's frames arrive up to {t_ms} ms apart, several to one datagram, and trip                  batched_arrival. Run cannelloni with -t 1000 (1 ms) and set tunnel_buffer_timeout_us = 1000                  (README, \"CAN over UDP with cannelloni\")"
            )
        })
        .collect()
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        let ok_name = !self.interface.is_empty()
            && self.interface.len() <= 15
            && self
                .interface
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.');
        if !ok_name {
            return Err(ConfigError::field(
                "transport.interface",
                &self.interface,
                "must be 1 to 15 characters [A-Za-z0-9_.-] (a Linux interface name)",
            ));
        }
        if let Some(t) = self.tunnel_buffer_timeout_us
            && t > 10_000_000
        {
            return Err(ConfigError::field(
                "transport.tunnel_buffer_timeout_us",
                t,
                "must be at most 10000000 (10 s; cannelloni's -t, µs)",
            ));
        }
        if self.kind == TransportKind::UdpTunnel {
            for (name, v) in [
                ("transport.tunnel_listen", &self.tunnel_listen),
                ("transport.tunnel_peer", &self.tunnel_peer),
            ] {
                match v {
                    Some(a) if a.parse::<std::net::SocketAddr>().is_ok() => {}
                    Some(a) => return Err(ConfigError::field(name, a, "must be host:port")),
                    None => {
                        return Err(ConfigError::field(
                            name,
                            "(absent)",
                            "is required for kind = \"udp_tunnel\"",
                        ));
                    }
                }
            }
        }
        Ok(())
    }
}

/// MCAP chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// zstd.
    Zstd,
    /// lz4.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// The smallest `logging.max_file_mb`: one chunk ([`crate::logging::writer::CHUNK_SIZE_BYTES`]).
const CHUNK_MB: u64 = crate::logging::writer::CHUNK_SIZE_BYTES >> 20;

/// `[logging]`: the MCAP field log.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoggingConfig {
    /// Write a log at all.
    pub enabled: bool,
    /// Directory of the log files (relative to the config file's directory, or absolute).
    pub dir: String,
    /// A chunk is closed at least this often (ms, at most 1000): a crash loses at most this.
    pub chunk_period_ms: u32,
    /// Chunk compression.
    pub compression: Compression,
    /// Records queued between the tick and the writer thread; beyond it records are dropped
    /// and counted, never blocking the tick.
    pub queue_records: u32,
    /// Free-space guard (MB; 0: none): a run refuses to start a log with less free in `dir`,
    /// and closes the log cleanly when less is left during the run; the gateway then latches
    /// `log_failure` (safe state; a reset re-trips while logging is down) and `gateway run`
    /// exits non-zero.
    pub min_free_mb: u32,
    /// Rotation by size (MB; 0: none): at the first chunk close after the file passes this,
    /// the log goes on in a new file, each one readable on its own.
    #[serde(default)]
    pub max_file_mb: u32,
    /// Rotation by time (s; 0: none): at the first chunk close after the file has been open
    /// this long, likewise.
    #[serde(default)]
    pub max_file_s: u32,
}

impl LoggingConfig {
    /// `min_free_mb` in bytes.
    #[must_use]
    pub const fn min_free_bytes(&self) -> u64 {
        (self.min_free_mb as u64) << 20
    }

    /// `max_file_mb` and `max_file_s` as the writer's [`crate::logging::Rotation`].
    #[must_use]
    pub const fn rotation(&self) -> crate::logging::Rotation {
        crate::logging::Rotation {
            max_file_bytes: (self.max_file_mb as u64) << 20,
            max_file_s: self.max_file_s as u64,
        }
    }
}

impl LoggingConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.enabled && self.dir.trim().is_empty() {
            return Err(ConfigError::field(
                "logging.dir",
                "\"\"",
                "must name a directory",
            ));
        }
        in_range_u(
            "logging.chunk_period_ms",
            u64::from(self.chunk_period_ms),
            10,
            1000,
        )?;
        in_range_u(
            "logging.queue_records",
            u64::from(self.queue_records),
            64,
            10_000_000,
        )?;
        in_range_u(
            "logging.min_free_mb",
            u64::from(self.min_free_mb),
            0,
            1_000_000,
        )?;
        // A file smaller than one chunk, or shorter than ten chunk periods, is all overhead
        // (every file repeats the schemas and the config).
        let off_or = |path: &str, v: u32, lo: u64, hi: u64| {
            if v == 0 || (lo..=hi).contains(&u64::from(v)) {
                Ok(())
            } else {
                Err(ConfigError::field(
                    path,
                    v,
                    format!("must be 0 (no rotation) or in [{lo}, {hi}]"),
                ))
            }
        };
        off_or("logging.max_file_mb", self.max_file_mb, CHUNK_MB, 1_000_000)?;
        off_or("logging.max_file_s", self.max_file_s, 10, 7 * 86_400)?;
        Ok(())
    }
}

/// `[sim]`: the lockstep simulation shell.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Stop the simulation after this much simulated time (s).
    pub max_duration_s: f64,
    /// Seconds of simulated time at rest before the task starts (sensors settle, the
    /// estimator fills its windows and the controller its history).
    pub settle_s: f64,
}

impl SimConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        in_range("sim.max_duration_s", self.max_duration_s, 0.1, 1e7)?;
        in_range("sim.settle_s", self.settle_s, 0.0, 60.0)
    }
}

/// `[live]`: the live view, a Foxglove WebSocket server ([`crate::live`]) with the log's
/// channels and a 3D scene of the arm. The tick only hands records to a bounded queue; a slow
/// or stalled client never delays it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveConfig {
    /// Serve the live view.
    #[serde(default)]
    pub enabled: bool,
    /// TCP address of the WebSocket server (`host:port`; port 0: any free port).
    #[serde(default = "LiveConfig::default_listen")]
    pub listen: String,
    /// Each client receives each per-tick channel (`/state`, `/reference`, `/command`,
    /// `/nmpc`) and the arm's transforms at most this often (Hz); events (`/safety`, `/task`,
    /// `/udp/link`, bus events) are never thinned.
    #[serde(default = "LiveConfig::default_max_rate_hz")]
    pub max_rate_hz: f64,
    /// Each client receives at most this many frames per second on each `/can/<bus>/rx` and
    /// `/can/<bus>/tx` (the rest are dropped and counted).
    #[serde(default = "LiveConfig::default_max_can_frames_per_s")]
    pub max_can_frames_per_s: u32,
    /// Records queued between the tick and the live view's thread; beyond it records are
    /// dropped and counted, never blocking the tick.
    #[serde(default = "LiveConfig::default_queue_records")]
    pub queue_records: u32,
    /// Messages queued per client; a client that does not read loses the oldest ones.
    #[serde(default = "LiveConfig::default_client_backlog_messages")]
    pub client_backlog_messages: u32,
}

impl Default for LiveConfig {
    fn default() -> Self {
        Self {
            enabled: false,
            listen: Self::default_listen(),
            max_rate_hz: Self::default_max_rate_hz(),
            max_can_frames_per_s: Self::default_max_can_frames_per_s(),
            queue_records: Self::default_queue_records(),
            client_backlog_messages: Self::default_client_backlog_messages(),
        }
    }
}

impl LiveConfig {
    fn default_listen() -> String {
        "127.0.0.1:8765".into()
    }
    const fn default_max_rate_hz() -> f64 {
        50.0
    }
    const fn default_max_can_frames_per_s() -> u32 {
        500
    }
    const fn default_queue_records() -> u32 {
        4096
    }
    const fn default_client_backlog_messages() -> u32 {
        1024
    }

    /// `listen` as an address (valid after [`super::GatewayConfig::validate`]).
    ///
    /// # Errors
    /// [`ConfigError::Field`] naming `live.listen`.
    pub fn listen_addr(&self) -> Result<std::net::SocketAddr, ConfigError> {
        self.listen.parse().map_err(|_| {
            ConfigError::field(
                "live.listen",
                format!("{:?}", self.listen),
                "must be host:port with a numeric host, e.g. 127.0.0.1:8765",
            )
        })
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        self.listen_addr()?;
        in_range("live.max_rate_hz", self.max_rate_hz, 0.1, 1000.0)?;
        in_range_u(
            "live.max_can_frames_per_s",
            u64::from(self.max_can_frames_per_s),
            0,
            100_000,
        )?;
        in_range_u(
            "live.queue_records",
            u64::from(self.queue_records),
            64,
            1_000_000,
        )?;
        in_range_u(
            "live.client_backlog_messages",
            u64::from(self.client_backlog_messages),
            16,
            1_000_000,
        )
    }
}
