//! Mode requests (from the link or the local operator) and goals: what is allowed from which
//! mode, the operator reset and what blocks it, refusing goals that leave the limits.

use super::*;

impl Gateway {
    // ----- the tick -----

    /// Every device alive and valid, our address held and every device's claim verified.
    pub(super) fn motion_allowed(&self, now_ns: u64) -> bool {
        self.supervisor
            .all_alive(now_ns, &self.estimator.snapshot(), self.valve_times())
            && self.last_estimate.all_valid()
            && self.address_claimed()
            && self.peers_verified()
    }

    pub(super) fn valve_times(&self) -> [Option<u64>; 3] {
        [
            self.valve_fb[0].map(|f| f.t_ns),
            self.valve_fb[1].map(|f| f.t_ns),
            self.valve_fb[2].map(|f| f.t_ns),
        ]
    }

    /// Starts `goal`, unless its path leaves the hard limits: a goal is refused up front
    /// rather than driven into a trip. `false` when refused (the machine then holds).
    pub(super) fn start_goal(&mut self, now_ns: u64, goal: Goal, out: &mut Outputs) -> bool {
        let from = if self.last_estimate.all_valid() {
            self.last_estimate.q
        } else {
            self.task.hold.target()
        };
        if !crate::task::path_inside(&goal, from, self.supervisor.limits()) {
            self.task.runner = None;
            self.task.hold = Segment::hold(now_ns, from);
            self.refuse(now_ns, Mode::Run, out);
            return false;
        }
        self.task.runner = Some(TaskRunner::new(&self.cfg.task, goal, now_ns, from));
        self.task.results.clear();
        self.law.as_step().start_task();
        true
    }

    pub(super) fn refuse(&self, now_ns: u64, requested: Mode, out: &mut Outputs) {
        self.record_safety(
            out,
            now_ns,
            SafetyEvent::RequestRefused {
                requested,
                current: self.mode,
            },
        );
    }

    pub(super) fn apply_requests(&mut self, now_ns: u64, out: &mut Outputs) {
        if let Some(goal) = self.task.pending_goal.take() {
            if self.mode == Mode::Run {
                self.start_goal(now_ns, goal, out);
            } else {
                // Kept until a run request starts it.
                self.task.pending_goal = Some(goal);
            }
        }
        let Some((req, origin, t_req)) = self.pending_mode.take() else {
            return;
        };
        let station = self.supervising_station(now_ns, origin);
        // With the link enabled, every motion is supervised by a station that is heard from.
        let moving_ok =
            self.motion_allowed(now_ns) && (!self.cfg.link_enabled || station.is_some());
        match (req, self.mode) {
            (ModeRequest::Reset, _) => {
                let x = self.supervisor.limits().excess(self.last_estimate.q);
                let reset = ResetToStart::new(&self.cfg.reset, &self.cfg.machine, now_ns, x);
                let path_blocked = reset
                    .path_violation(self.last_estimate.q, self.supervisor.limits())
                    .map(|x| {
                        if x.joint_rad > 0.0 {
                            Fault::JointLimit
                        } else {
                            Fault::Workspace
                        }
                    });
                let blocker = self.reset_blocker(now_ns).or(path_blocked).or_else(|| {
                    // Reset-to-start moves the machine: with the link enabled, a station must
                    // be there to supervise it.
                    (self.cfg.link_enabled && station.is_none()).then_some(Fault::LinkLoss)
                });
                if blocker.is_some()
                    && self.startup_request
                    && now_ns.saturating_sub(t_req) < REQUEST_WAIT_NS
                {
                    // Requested before the first tick: wait for the devices (and the station).
                    self.pending_mode = Some((req, origin, t_req));
                    return;
                }
                self.record_safety(out, now_ns, SafetyEvent::ResetRequested);
                if let Some(blocking) = blocker {
                    self.record_safety(out, now_ns, SafetyEvent::ResetRejected { blocking });
                    return;
                }
                // A reset during reset-to-start keeps what the first one still owes.
                self.reset_owed = self.persistent_faults();
                self.latch.clear();
                self.parked = false;
                self.supervisor.reset();
                self.command.failures = 0;
                self.task.runner = None;
                self.reset = Some(reset);
                self.link.commander = station;
                self.set_mode(now_ns, Mode::ResetToStart, out);
            }
            (_, Mode::Faulted) => self.refuse(now_ns, requested_mode(req), out),
            (ModeRequest::Stop | ModeRequest::Idle, _) => {
                // Also when already stopped or idle: the request cancels a waiting goal.
                self.task.runner = None;
                self.task.pending_goal = None;
                let to = if req == ModeRequest::Stop {
                    Mode::Stopped
                } else {
                    Mode::Idle
                };
                self.set_mode(now_ns, to, out);
            }
            (ModeRequest::Run | ModeRequest::Collect, Mode::ResetToStart) => {
                self.refuse(now_ns, requested_mode(req), out)
            }
            (ModeRequest::Run | ModeRequest::Collect, _) if !moving_ok => {
                if now_ns.saturating_sub(t_req) < REQUEST_WAIT_NS {
                    // Start-up: wait for the devices (a later request replaces this one).
                    self.pending_mode = Some((req, origin, t_req));
                } else {
                    self.refuse(now_ns, requested_mode(req), out);
                }
            }
            (ModeRequest::Run, _) => {
                // Taken before the mode change, which clears a pending goal.
                let goal = self.task.pending_goal.take();
                self.link.commander = station;
                self.task.hold = Segment::hold(now_ns, self.last_estimate.q);
                self.set_mode(now_ns, Mode::Run, out);
                match goal {
                    Some(g) => {
                        self.start_goal(now_ns, g, out);
                    }
                    None => {
                        self.task.runner = None;
                        self.law.as_step().start_task();
                    }
                }
            }
            (ModeRequest::Collect, _) => {
                self.link.commander = station;
                self.task.runner = None;
                self.collector.start(now_ns);
                self.set_mode(now_ns, Mode::Collect, out);
            }
        }
    }

    /// The station that would supervise a motion requested by `origin` now, with the time it
    /// was last heard:
    /// - a requesting station that sends heartbeats itself;
    /// - else the session of the newest heartbeat younger than the link timeout (a one-shot
    ///   `gateway remote mode run` is a session of its own, the heartbeat process another);
    /// - else the requesting station itself, which must then keep sending.
    ///
    /// `None` for a local request with no live heartbeat, or with the link disabled.
    pub(super) fn supervising_station(
        &self,
        now_ns: u64,
        origin: Origin,
    ) -> Option<(SessionId, u64)> {
        if !self.cfg.link_enabled {
            return None;
        }
        let live = |h: &&(SessionId, u64)| now_ns.saturating_sub(h.1) <= self.cfg.link_timeout_ns;
        let beating = self.link.heartbeats.iter().flatten().filter(live);
        if let Origin::Link(s) = origin
            && let Some(own) = beating.clone().find(|h| h.0 == s)
        {
            return Some(*own);
        }
        let newest = beating.max_by_key(|h| h.1).copied();
        match origin {
            _ if newest.is_some() => newest,
            Origin::Link(s) => Some((s, now_ns)),
            Origin::Local => None,
        }
    }

    /// A condition that makes a reset pointless (nothing could be driven safely).
    pub(super) fn reset_blocker(&self, now_ns: u64) -> Option<Fault> {
        if self.supervisor.bus_off() {
            return Some(Fault::BusOff);
        }
        // Nothing can be driven without our address, nor with a device not verified.
        if !self.address_claimed() {
            return Some(
                if matches!(self.claim_state(), drivers::ClaimState::Lost { .. }) {
                    Fault::AddressLost
                } else {
                    Fault::PeerMissing
                },
            );
        }
        if let Some(f) = self.peer_blocker() {
            return Some(f);
        }
        let s = self.estimator.last_sample_ns();
        let to = |f| match f {
            Fault::SwingSensorTimeout => 0,
            Fault::BoomSensorTimeout => 1,
            _ => 2,
        };
        for f in [
            Fault::SwingSensorTimeout,
            Fault::BoomSensorTimeout,
            Fault::ArmSensorTimeout,
        ] {
            if !self.last_estimate.valid[to(f)] || s[to(f)].is_none() {
                return Some(f);
            }
        }
        if let Some(t) =
            self.supervisor
                .liveness(now_ns, &self.estimator.snapshot(), self.valve_times())
        {
            return Some(t.fault);
        }
        if !self
            .supervisor
            .all_alive(now_ns, &self.estimator.snapshot(), self.valve_times())
        {
            return Some(if self.estimator.engine_time_ns().is_none() {
                Fault::EngineTimeout
            } else {
                Fault::ValveFeedbackTimeout
            });
        }
        None
    }
}

const fn requested_mode(r: ModeRequest) -> Mode {
    match r {
        ModeRequest::Idle => Mode::Idle,
        ModeRequest::Run => Mode::Run,
        ModeRequest::Collect => Mode::Collect,
        ModeRequest::Reset => Mode::ResetToStart,
        ModeRequest::Stop => Mode::Stopped,
    }
}
