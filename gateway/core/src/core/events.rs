//! The core's inputs besides the tick: received CAN frames (decoded, plausibility-checked,
//! fed to the estimator), bus events, missed ticks, supervisory-link datagrams (authenticated,
//! replay-checked, their drops counted and recorded aggregated), the log's health and the
//! local operator's requests.

use super::*;

/// At most one `/udp/link` drop record per drop reason per this interval (1 s); it carries the
/// number of datagrams dropped for that reason since the previous one. The first drop after a
/// quiet interval is recorded at once; the rest of a burst at the end of the interval
/// ([`Gateway::tick`]). 200 000 forged datagrams in 4 s write ≤ 6 records, not 200 000.
pub const DROP_RECORD_INTERVAL_NS: u64 = 1_000_000_000;

/// Drops of one reason not yet recorded.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct DropLog {
    pending: u32,
    len: u16,
    /// No record for this reason before this time.
    next_ns: u64,
}

/// What [`Gateway::handle_link`] did with a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkOutcome {
    /// Authenticated, fresh and in order: acted on. `kind` is the message's wire kind.
    Accepted {
        /// The message kind (`drivers::link::LinkMessage::kind`).
        kind: u8,
        /// The sending station's session.
        session: SessionId,
    },
    /// Dropped and counted, for this reason.
    Dropped(LinkDrop),
}

impl LinkOutcome {
    /// `true` for [`LinkOutcome::Accepted`].
    #[must_use]
    pub const fn is_accepted(&self) -> bool {
        matches!(self, Self::Accepted { .. })
    }
}

/// `true` for the errors the receiver reports only after the tag verified under our key.
const fn authenticated(e: &LinkError) -> bool {
    matches!(
        e,
        LinkError::Replayed(_)
            | LinkError::Stale { .. }
            | LinkError::Future { .. }
            | LinkError::OldSession(_)
            | LinkError::Payload(_)
    )
}

fn drop_reason(e: &LinkError) -> LinkDrop {
    match e {
        LinkError::Tag => LinkDrop::Tag,
        LinkError::Replayed(_) => LinkDrop::Replayed,
        LinkError::Stale { .. } | LinkError::Future { .. } | LinkError::OldSession(_) => {
            LinkDrop::Stale
        }
        LinkError::Superseded { .. } => LinkDrop::OutOfOrder,
        _ => LinkDrop::Malformed,
    }
}

impl Gateway {
    /// A received CAN frame. `kernel_ts_ns` must be on the same scale as `now_ns` (the shell
    /// converts the kernel's clock).
    pub fn handle_can(
        &mut self,
        now_ns: u64,
        bus: u8,
        frame: &CanFrame,
        kernel_ts_ns: Option<u64>,
        out: &mut Outputs,
    ) {
        self.counters.can_rx += 1;
        out.push_record(Record::CanRx(CanRecord {
            t_ns: now_ns,
            kernel_ts_ns,
            bus,
            frame: *frame,
        }));
        if self.busmap.is_gateway_command(frame) {
            // Our source address on a command PGN: SocketCAN never hands a socket its own
            // frames (`CAN_RAW_RECV_OWN_MSGS` is off, and the in-process buses do not echo),
            // so another node is commanding the valves or the engine in our name. Checked
            // before decoding: a malformed or unmapped one is just as foreign.
            self.counters.can_rx_own_address += 1;
            let sa = f64::from(self.busmap.config().gateway_address);
            self.trip(now_ns, Trip::new(Fault::ForeignCommander, sa, sa), out);
            return;
        }
        if self.j1939_frame(now_ns, frame, out) {
            return;
        }
        let msg = match self.busmap.classify(frame) {
            Ok(m) => m,
            Err(DecodeError::NotExtended(_)) => {
                self.counters.can_rx_foreign += 1;
                return;
            }
            Err(_) => {
                self.counters.can_rx_malformed += 1;
                return;
            }
        };
        let verdict = match msg {
            BusMessage::Slope { sensor, reading } => {
                self.estimator
                    .on_slope(sensor, now_ns, kernel_ts_ns, &reading)
            }
            BusMessage::Swing(r) => self.estimator.on_swing(now_ns, kernel_ts_ns, &r),
            BusMessage::Eec1(e) => {
                self.estimator.on_engine(now_ns, e.engine_speed_rpm);
                Ok(())
            }
            BusMessage::EstimatedFlow { joint, flow } => {
                self.valve_fb[joint.index()] = Some(ValveFeedback {
                    t_ns: now_ns,
                    flow: flow.signed_fraction(),
                    error: flow.state == drivers::valve::ValveState::Error,
                });
                Ok(())
            }
            BusMessage::ValveCommand { .. } | BusMessage::Tsc1(_) | BusMessage::Payload(_) => {
                // Unreachable in practice: `is_gateway_command` caught these above.
                self.counters.can_rx_own_address += 1;
                let sa = f64::from(self.busmap.config().gateway_address);
                Err(crate::estimator::SampleFault {
                    fault: Fault::ForeignCommander,
                    value: sa,
                    limit: sa,
                })
            }
            BusMessage::Foreign(_) => {
                self.counters.can_rx_foreign += 1;
                Ok(())
            }
        };
        if let Err(f) = verdict {
            self.counters.can_rx_rejected += 1;
            self.trip(now_ns, Trip::new(f.fault, f.value, f.limit), out);
        }
    }

    /// A bus event from the transport.
    pub fn handle_bus_event(&mut self, now_ns: u64, bus: u8, event: BusEvent, out: &mut Outputs) {
        self.counters.bus_events += 1;
        out.push_record(Record::Bus(BusRecord {
            t_ns: now_ns,
            bus,
            event,
        }));
        match event {
            BusEvent::BusOff => {
                if let Some(t) = self.supervisor.bus_state(true) {
                    self.trip(now_ns, t, out);
                }
            }
            BusEvent::Restarted | BusEvent::ErrorActive => {
                // The bus is usable again; the latch stays until the operator resets.
                let _ = self.supervisor.bus_state(false);
            }
            BusEvent::ErrorWarning
            | BusEvent::ErrorPassive
            | BusEvent::RxOverflow
            | BusEvent::TxFailed => {}
        }
    }

    /// The shell's interval fell behind by `missed` ticks.
    pub fn handle_missed_ticks(&mut self, now_ns: u64, missed: u32, out: &mut Outputs) {
        if let Some(t) = self.supervisor.missed_ticks(missed) {
            self.trip(now_ns, t, out);
        }
    }

    /// A supervisory-link datagram (decrypted in place when the suite encrypts). Returns what
    /// became of it: the shell learns the telemetry peer only from accepted ones.
    pub fn handle_link(
        &mut self,
        now_ns: u64,
        datagram: &mut [u8],
        out: &mut Outputs,
    ) -> LinkOutcome {
        let len = u16::try_from(datagram.len()).unwrap_or(u16::MAX);
        let unix_ns = self.clock.unix_now_ns();
        let Some(rx) = self.link.rx.as_mut() else {
            self.link_dropped(now_ns, LinkDrop::Disabled, len, out);
            return LinkOutcome::Dropped(LinkDrop::Disabled);
        };
        let r = match rx.open(datagram, unix_ns) {
            Ok(r) => r,
            Err(e) => {
                let reason = drop_reason(&e);
                self.link_dropped(now_ns, reason, len, out);
                // A command superseded by a newer one is ordering between genuine stations,
                // not an anomaly; everything else that passed the tag is.
                let anomaly = authenticated(&e);
                if (anomaly || reason != LinkDrop::OutOfOrder)
                    && let Some(t) = self.supervisor.link_reject(now_ns, anomaly)
                {
                    self.trip(now_ns, t, out);
                }
                return LinkOutcome::Dropped(reason);
            }
        };
        self.counters.link_accepted += 1;
        // Only the supervising station's datagrams keep a motion alive; a heartbeat from any
        // other session does not (issue 13 finding 3).
        if let Some((s, t)) = self.link.commander.as_mut()
            && *s == r.session
        {
            *t = now_ns;
            self.link.timed_out = false;
        }
        if matches!(r.msg, LinkMessage::Heartbeat { .. }) {
            self.heard_heartbeat(r.session, now_ns);
        }
        out.push_record(Record::Link(LinkRecord {
            t_ns: now_ns,
            event: LinkEvent::Accepted {
                kind: r.msg.kind(),
                seq: r.seq,
                session: r.session.short(),
                age_ns: unix_ns as i64 - r.t_send_ns as i64,
            },
        }));
        match r.msg {
            LinkMessage::Goal(g) => self.goal(now_ns, g),
            LinkMessage::Mode(m) => {
                self.pending_mode = Some((m, Origin::Link(r.session), now_ns));
                self.startup_request = false;
            }
            LinkMessage::Heartbeat { .. } | LinkMessage::Telemetry(_) => {}
        }
        LinkOutcome::Accepted {
            kind: r.msg.kind(),
            session: r.session,
        }
    }

    /// Counts a dropped datagram and records it, aggregated (see [`DROP_RECORD_INTERVAL_NS`]).
    fn link_dropped(&mut self, now_ns: u64, reason: LinkDrop, len: u16, out: &mut Outputs) {
        self.counters.link_dropped[reason as usize] += 1;
        let d = &mut self.link.drop_log[reason as usize];
        d.pending = d.pending.saturating_add(1);
        d.len = len;
        self.flush_drops(now_ns, out);
    }

    /// Records every reason with drops pending whose interval has passed.
    pub(super) fn flush_drops(&mut self, now_ns: u64, out: &mut Outputs) {
        for (i, d) in self.link.drop_log.iter_mut().enumerate() {
            if d.pending == 0 || now_ns < d.next_ns {
                continue;
            }
            out.push_record(Record::Link(LinkRecord {
                t_ns: now_ns,
                event: LinkEvent::Dropped {
                    reason: LinkDrop::ALL[i],
                    len: d.len,
                    count: d.pending,
                },
            }));
            d.pending = 0;
            d.next_ns = now_ns.saturating_add(DROP_RECORD_INTERVAL_NS);
        }
    }

    /// The shell reports that the MCAP log stopped (a write error, or the free-space guard
    /// closed it). Latches [`Fault::LogFailure`] at once, and again at every tick while it
    /// lasts, so an operator reset does not bring motion back without a log: the machine
    /// stays in the safe state until the gateway is restarted with a working log (design
    /// decision, see the safety module's table and `logging.min_free_mb`). Idempotent.
    pub fn log_stopped(&mut self, now_ns: u64, state: crate::logging::LogState, out: &mut Outputs) {
        if state == crate::logging::LogState::Ok {
            return;
        }
        let first = self.log_stop.is_none();
        self.log_stop = Some(state);
        if first || !self.latch.faults().contains(Fault::LogFailure) {
            self.trip(now_ns, Trip::new(Fault::LogFailure, state.code(), 0.0), out);
        }
    }

    /// Why the log stopped, if it did.
    #[must_use]
    pub const fn log_state(&self) -> Option<crate::logging::LogState> {
        self.log_stop
    }

    fn heard_heartbeat(&mut self, session: SessionId, now_ns: u64) {
        let slot = self
            .link
            .heartbeats
            .iter()
            .position(|h| h.is_some_and(|(s, _)| s == session))
            .or_else(|| self.link.heartbeats.iter().position(Option::is_none))
            .unwrap_or_else(|| {
                // Replace the session heard from least recently.
                let mut oldest = 0;
                for (i, h) in self.link.heartbeats.iter().enumerate() {
                    if h.map_or(0, |(_, t)| t) < self.link.heartbeats[oldest].map_or(0, |(_, t)| t)
                    {
                        oldest = i;
                    }
                }
                oldest
            });
        self.link.heartbeats[slot] = Some((session, now_ns));
    }

    /// A mode request from the local operator (CLI, task file). Applied at the next tick; a
    /// run or collect request made before every device has been heard from (start-up) waits
    /// for them up to [`REQUEST_WAIT_NS`], then is refused.
    ///
    /// A reset requested before the first tick (`gateway run --reset`: the operator at the
    /// machine clearing faults restored from the previous run) waits for the devices the same
    /// way; later, a reset that something blocks is rejected at once.
    pub fn request_mode(&mut self, now_ns: u64, request: ModeRequest) {
        self.pending_mode = Some((request, Origin::Local, now_ns));
        self.startup_request = self.counters.ticks == 0;
    }

    /// The shell could not persist the latched faults (`safety.state_file`): a restart would
    /// lose them, so this trips [`Fault::StateFile`].
    pub fn state_file_failed(&mut self, now_ns: u64, out: &mut Outputs) {
        self.trip(now_ns, Trip::new(Fault::StateFile, 1.0, 0.0), out);
    }

    /// A goal from the local operator. In `Run` it replaces the current goal at the next tick;
    /// otherwise it waits for a run request.
    pub fn set_goal(&mut self, now_ns: u64, goal: Goal) {
        self.goal(now_ns, goal);
    }

    fn goal(&mut self, _now_ns: u64, goal: Goal) {
        self.task.pending_goal = Some(goal);
    }
}
