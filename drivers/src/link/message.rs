//! Bodies of the supervisory-link messages (little-endian, fixed layouts, f32 values).
//!
//! | kind | body | bytes |
//! |------|------|-------|
//! | 1 goal | goal_id u32, form u8 (0 joints, 1 task), n u8, then joints: `q[3]` f32, or task: n × (`q[3]` f32, max_speed f32, marker u8) | 6 + 12, or 6 + 17 n (n = 1..=16) |
//! | 2 mode request | mode u8 (0 idle, 1 run, 2 collect, 3 reset, 4 stop) | 1 |
//! | 3 heartbeat | counter u32 | 4 |
//! | 4 telemetry | mode u8, `q[3]`, `q̇[3]`, `u[3]`, engine_rpm f32, faults u64, `counters[4]` u32, goal_id u32, waypoint u8 | 70 |

use crate::error::LinkError;

/// Most waypoints a task can hold.
pub const MAX_WAYPOINTS: usize = 16;
/// Largest body of any message.
pub const MAX_BODY_LEN: usize = 6 + 17 * MAX_WAYPOINTS;

/// What the machine does on reaching a waypoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Marker {
    /// Nothing.
    None = 0,
    /// Close the grapple (attach the load).
    Grasp = 1,
    /// Open the grapple (release the load).
    Release = 2,
}

/// One waypoint of a task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Joint targets `[swing, boom, arm]`, rad.
    pub q_rad: [f32; 3],
    /// Speed limit on the way there, rad/s (> 0).
    pub max_speed_rad_s: f32,
    /// Action at arrival.
    pub marker: Marker,
}

impl Waypoint {
    const ZERO: Self = Self {
        q_rad: [0.0; 3],
        max_speed_rad_s: 0.0,
        marker: Marker::None,
    };
}

/// A goal: a joint target, or a task of waypoints.
#[allow(
    clippy::large_enum_variant,
    reason = "fixed-size and Copy so decoding never allocates"
)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Goal {
    /// Go to joint targets `[swing, boom, arm]`, rad.
    Joints {
        /// Goal identifier echoed in telemetry.
        goal_id: u32,
        /// Targets.
        q_rad: [f32; 3],
    },
    /// Follow waypoints in order.
    Task {
        /// Goal identifier echoed in telemetry.
        goal_id: u32,
        /// Waypoints; only the first `len` are used.
        waypoints: [Waypoint; MAX_WAYPOINTS],
        /// Number of waypoints, 1..=16.
        len: u8,
    },
}

impl Goal {
    /// A task from a slice of 1..=16 waypoints.
    ///
    /// # Errors
    /// [`LinkError::Payload`] for an empty or too long slice.
    pub fn task(goal_id: u32, points: &[Waypoint]) -> Result<Self, LinkError> {
        if points.is_empty() || points.len() > MAX_WAYPOINTS {
            return Err(LinkError::Payload("goal.waypoints"));
        }
        let mut waypoints = [Waypoint::ZERO; MAX_WAYPOINTS];
        waypoints[..points.len()].copy_from_slice(points);
        Ok(Self::Task {
            goal_id,
            waypoints,
            len: points.len() as u8,
        })
    }

    /// The waypoints of a task (empty for a joint goal).
    #[must_use]
    pub fn waypoints(&self) -> &[Waypoint] {
        match self {
            Self::Joints { .. } => &[],
            Self::Task { waypoints, len, .. } => &waypoints[..usize::from(*len).min(MAX_WAYPOINTS)],
        }
    }
}

/// Operator mode request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ModeRequest {
    /// Hold still, outputs safe.
    Idle = 0,
    /// Track goals with the NMPC.
    Run = 1,
    /// Data collection (excitation).
    Collect = 2,
    /// Operator reset: clear latched faults and return to the start pose.
    Reset = 3,
    /// Stop now (safe state).
    Stop = 4,
}

/// Operating mode reported in telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OperatingMode {
    /// Idle.
    Idle = 0,
    /// Running goals.
    Run = 1,
    /// Collecting data.
    Collect = 2,
    /// Returning to the start pose after a reset.
    ResetToStart = 3,
    /// Stopped on request.
    Stopped = 4,
    /// A fault is latched.
    Faulted = 5,
}

/// Gateway → station status.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    /// Current mode.
    pub mode: OperatingMode,
    /// Joint angles, rad.
    pub q_rad: [f32; 3],
    /// Joint rates, rad/s.
    pub qd_rad_s: [f32; 3],
    /// Valve commands sent, `[swing, boom, arm]` in [−1, 1].
    pub u: [f32; 3],
    /// Engine speed requested, rpm.
    pub engine_rpm: f32,
    /// Latched fault bits (meaning owned by the gateway's supervisor; 64 bits since link
    /// protocol version 3).
    pub faults: u64,
    /// Counters (meaning owned by the gateway, e.g. ticks, overruns, CAN drops, link drops).
    pub counters: [u32; 4],
    /// Goal being executed (0 if none).
    pub goal_id: u32,
    /// Index of the waypoint being approached.
    pub waypoint: u8,
}

/// Any link message.
#[allow(
    clippy::large_enum_variant,
    reason = "fixed-size and Copy so decoding never allocates"
)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkMessage {
    /// Station → gateway.
    Goal(Goal),
    /// Station → gateway.
    Mode(ModeRequest),
    /// Either way; keeps the link alive.
    Heartbeat {
        /// Sender's counter.
        counter: u32,
    },
    /// Gateway → station.
    Telemetry(Telemetry),
}

impl LinkMessage {
    /// Wire kind byte.
    #[must_use]
    pub const fn kind(&self) -> u8 {
        match self {
            Self::Goal(_) => 1,
            Self::Mode(_) => 2,
            Self::Heartbeat { .. } => 3,
            Self::Telemetry(_) => 4,
        }
    }
}

struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        let end = self.pos + bytes.len();
        let dst = self
            .buf
            .get_mut(self.pos..end)
            .ok_or(LinkError::BufferTooSmall)?;
        dst.copy_from_slice(bytes);
        self.pos = end;
        Ok(())
    }
    fn f32s(&mut self, v: &[f32]) -> Result<(), LinkError> {
        for x in v {
            self.put(&x.to_le_bytes())?;
        }
        Ok(())
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], LinkError> {
        let s = self
            .buf
            .get(self.pos..self.pos + N)
            .ok_or(LinkError::Length(self.buf.len()))?;
        self.pos += N;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, LinkError> {
        Ok(self.take::<1>()?[0])
    }
    fn u64(&mut self) -> Result<u64, LinkError> {
        Ok(u64::from_le_bytes(self.take()?))
    }

    fn u32(&mut self) -> Result<u32, LinkError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn f32(&mut self) -> Result<f32, LinkError> {
        Ok(f32::from_le_bytes(self.take()?))
    }
    fn f32x3(&mut self) -> Result<[f32; 3], LinkError> {
        Ok([self.f32()?, self.f32()?, self.f32()?])
    }
    fn finite3(&mut self, field: &'static str) -> Result<[f32; 3], LinkError> {
        let v = self.f32x3()?;
        if v.iter().all(|x| x.is_finite()) {
            Ok(v)
        } else {
            Err(LinkError::Payload(field))
        }
    }
}

/// Writes the body of `msg` into `out`; returns its length. [`crate::link::LinkSender::seal`]
/// calls it; it is public for tests and fuzzing.
///
/// # Errors
/// [`LinkError::BufferTooSmall`].
pub fn write_body(msg: &LinkMessage, out: &mut [u8]) -> Result<usize, LinkError> {
    let mut w = Writer { buf: out, pos: 0 };
    match msg {
        LinkMessage::Goal(Goal::Joints { goal_id, q_rad }) => {
            w.put(&goal_id.to_le_bytes())?;
            w.put(&[0, 1])?;
            w.f32s(q_rad)?;
        }
        LinkMessage::Goal(g @ Goal::Task { goal_id, .. }) => {
            let pts = g.waypoints();
            w.put(&goal_id.to_le_bytes())?;
            w.put(&[1, pts.len() as u8])?;
            for p in pts {
                w.f32s(&p.q_rad)?;
                w.f32s(&[p.max_speed_rad_s])?;
                w.put(&[p.marker as u8])?;
            }
        }
        LinkMessage::Mode(m) => w.put(&[*m as u8])?,
        LinkMessage::Heartbeat { counter } => w.put(&counter.to_le_bytes())?,
        LinkMessage::Telemetry(t) => {
            w.put(&[t.mode as u8])?;
            w.f32s(&t.q_rad)?;
            w.f32s(&t.qd_rad_s)?;
            w.f32s(&t.u)?;
            w.f32s(&[t.engine_rpm])?;
            w.put(&t.faults.to_le_bytes())?;
            for c in t.counters {
                w.put(&c.to_le_bytes())?;
            }
            w.put(&t.goal_id.to_le_bytes())?;
            w.put(&[t.waypoint])?;
        }
    }
    Ok(w.pos)
}

/// Parses a body of message `kind`; the body must be consumed exactly. Only ever applied to
/// authenticated bytes by [`crate::link::LinkReceiver::open`]; public for tests and fuzzing.
///
/// # Errors
/// [`LinkError::Kind`], [`LinkError::Length`], [`LinkError::Payload`].
pub fn read_body(kind: u8, body: &[u8]) -> Result<LinkMessage, LinkError> {
    let mut r = Reader { buf: body, pos: 0 };
    let msg = match kind {
        1 => {
            let goal_id = r.u32()?;
            let form = r.u8()?;
            let n = usize::from(r.u8()?);
            match form {
                0 if n == 1 => LinkMessage::Goal(Goal::Joints {
                    goal_id,
                    q_rad: r.finite3("goal.q_rad")?,
                }),
                1 if (1..=MAX_WAYPOINTS).contains(&n) => {
                    let mut waypoints = [Waypoint::ZERO; MAX_WAYPOINTS];
                    for wp in waypoints.iter_mut().take(n) {
                        let q_rad = r.finite3("goal.waypoint.q_rad")?;
                        let max_speed_rad_s = r.f32()?;
                        // Positive containment: NaN fails.
                        if !(max_speed_rad_s > 0.0 && max_speed_rad_s < 100.0) {
                            return Err(LinkError::Payload("goal.waypoint.max_speed_rad_s"));
                        }
                        let marker = match r.u8()? {
                            0 => Marker::None,
                            1 => Marker::Grasp,
                            2 => Marker::Release,
                            _ => return Err(LinkError::Payload("goal.waypoint.marker")),
                        };
                        *wp = Waypoint {
                            q_rad,
                            max_speed_rad_s,
                            marker,
                        };
                    }
                    LinkMessage::Goal(Goal::Task {
                        goal_id,
                        waypoints,
                        len: n as u8,
                    })
                }
                _ => return Err(LinkError::Payload("goal.form")),
            }
        }
        2 => LinkMessage::Mode(match r.u8()? {
            0 => ModeRequest::Idle,
            1 => ModeRequest::Run,
            2 => ModeRequest::Collect,
            3 => ModeRequest::Reset,
            4 => ModeRequest::Stop,
            _ => return Err(LinkError::Payload("mode")),
        }),
        3 => LinkMessage::Heartbeat { counter: r.u32()? },
        4 => {
            let mode = match r.u8()? {
                0 => OperatingMode::Idle,
                1 => OperatingMode::Run,
                2 => OperatingMode::Collect,
                3 => OperatingMode::ResetToStart,
                4 => OperatingMode::Stopped,
                5 => OperatingMode::Faulted,
                _ => return Err(LinkError::Payload("telemetry.mode")),
            };
            LinkMessage::Telemetry(Telemetry {
                mode,
                q_rad: r.f32x3()?,
                qd_rad_s: r.f32x3()?,
                u: r.f32x3()?,
                engine_rpm: r.f32()?,
                faults: r.u64()?,
                counters: [r.u32()?, r.u32()?, r.u32()?, r.u32()?],
                goal_id: r.u32()?,
                waypoint: r.u8()?,
            })
        }
        other => return Err(LinkError::Kind(other)),
    };
    if r.pos != body.len() {
        return Err(LinkError::Length(body.len()));
    }
    Ok(msg)
}
