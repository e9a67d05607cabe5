//! One control period, as a pipeline: [`Gateway::tick`] reads top to bottom, each stage a
//! method below it in the same order: the supervisor's periodic checks, pending requests, the
//! task, the mode's [`Decision`] (the control law timed and checked, collect excitation or
//! reset-to-start; command freshness), the output filter, the frames (valve commands and
//! TSC1, or the safe state), the records and the telemetry.

use super::*;

/// What the mode decided for one tick. Every stage after [`Gateway::decide`] reads this value;
/// nothing is passed back through fields.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(super) struct Decision {
    /// What to command; `None` is the safe state.
    pub command: Option<Command>,
    /// `command` is the previous one, held while it is young enough (not made this tick).
    pub held: bool,
    /// The run law stepped this tick; otherwise it is given the tick to observe, so its
    /// history is continuous when run mode starts.
    pub law_stepped: bool,
    /// The law's command was usable: its learning phase is due once the frames are out.
    pub learn: bool,
    /// Send without the output filter's rate limit (collect mode's halt blocks at once).
    pub immediate: bool,
}

impl Decision {
    const SAFE: Self = Self {
        command: None,
        held: false,
        law_stepped: false,
        learn: false,
        immediate: false,
    };

    const fn fresh(u: [f64; 3], rpm: f64, source: CommandSource) -> Self {
        Self {
            command: Some(Command { u, rpm, source }),
            ..Self::SAFE
        }
    }
}

/// Valve commands, engine request and where they came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Command {
    pub u: [f64; 3],
    pub rpm: f64,
    pub source: CommandSource,
}

/// The run law's checked step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct LawStep {
    /// `(u, rpm)` when the command may be used.
    command: Option<([f64; 3], f64)>,
    /// The step succeeded (not a not-ready hold): learning is due after the frames.
    learn: bool,
}

impl Gateway {
    /// One control step at `now_ns`. Appends the frames to send, the telemetry datagram when
    /// due and the tick's records to `out`.
    pub fn tick(&mut self, now_ns: u64, out: &mut Outputs) {
        let t_start = self.clock.now_ns();
        if self.command.learn_pending {
            // The shell did not call `after_send`: learn now, before this tick's step.
            self.after_send();
        }
        self.counters.ticks += 1;
        self.log_restored_faults(now_ns, out);
        self.j1939_tick(now_ns, out);
        if let Some(t) = self.supervisor.tick_started(now_ns) {
            self.trip(now_ns, t, out);
        }
        self.counters.overruns = self.supervisor.overruns();
        self.last_estimate = self.estimator.estimate(now_ns);

        self.checks(now_ns, out);
        self.apply_requests(now_ns, out);
        if self.mode == Mode::Run {
            self.task_update(now_ns, out);
        }
        let decision = self.decide(now_ns, out);
        let (sent, limited) = self.filtered(&decision);
        if !decision.law_stepped {
            self.observe(now_ns);
        }
        self.command.learn_pending = decision.learn;
        self.emit_frames(now_ns, sent.map(|c| (c.u, c.rpm)), out);
        self.command.u_sent = sent.map_or([0.0; 3], |c| c.u);
        self.record_tick(now_ns, &decision, sent, limited, out);
        self.j1939_send(now_ns, out);
        self.telemetry(now_ns, out);

        let compute = self.clock.now_ns().saturating_sub(t_start);
        self.counters.tick_compute_ns_max = self.counters.tick_compute_ns_max.max(compute);
        if let Some(t) = self.supervisor.tick_finished(compute) {
            self.trip(now_ns, t, out);
            // The frames of this tick are already out: command the safe state now too.
            self.emit_frames(now_ns, None, out);
            self.command.u_sent = [0.0; 3];
        }
    }

    /// Call once the tick's frames have been handed to the transport: runs the control law's
    /// learning phase (the NMPC's online update) off the frame path.
    pub fn after_send(&mut self) {
        if self.command.learn_pending {
            self.command.learn_pending = false;
            self.law.as_step().learn();
        }
    }

    /// Faults restored at construction are logged as trips at the first tick.
    fn log_restored_faults(&mut self, now_ns: u64, out: &mut Outputs) {
        if self.restored.is_empty() {
            return;
        }
        for f in self.restored.iter() {
            self.record_safety(
                out,
                now_ns,
                SafetyEvent::Tripped {
                    fault: f,
                    value: f64::NAN,
                    limit: f64::NAN,
                },
            );
        }
        self.restored = crate::safety::FaultSet::EMPTY;
    }

    pub(super) fn checks(&mut self, now_ns: u64, out: &mut Outputs) {
        let e = self.last_estimate;
        let vt = self.valve_times();
        let sensors = self.estimator.snapshot();
        if let Some(t) = self.supervisor.liveness(now_ns, &sensors, vt) {
            self.trip(now_ns, t, out);
        }
        if let Some(t) = self.supervisor.consistency(&sensors, &e) {
            self.trip(now_ns, t, out);
        }
        // During reset-to-start the pose may still be outside: the reset controller's
        // "excess must not grow" rule replaces the geometric trip (see `reset_step`).
        if self.mode != Mode::ResetToStart
            && let Some(t) = self.supervisor.geometry(&e)
        {
            self.trip(now_ns, t, out);
        }
        let u = self.command.u_sent;
        let fb = self.valve_fb;
        if let Some(t) = self
            .supervisor
            .response(now_ns, &e, u, &fb, sensors.identical)
        {
            self.trip(now_ns, t, out);
        }
        if let Some(t) = self.supervisor.valve_feedback(now_ns, &fb, u) {
            self.trip(now_ns, t, out);
        }
        if let Some(s) = self.log_stop
            && !self.latch.faults().contains(Fault::LogFailure)
        {
            self.trip(now_ns, Trip::new(Fault::LogFailure, s.code(), 0.0), out);
        }
        self.flush_drops(now_ns, out);
        // With the link enabled every motion is supervised, whoever asked for it (a task file
        // run too), and only the supervising station's datagrams count.
        let supervised = self.cfg.link_enabled && self.mode.is_moving();
        let heard = self.link.commander.map(|(_, t)| t);
        if supervised && let Some(t) = self.supervisor.link(now_ns, heard) {
            if !self.link.timed_out {
                self.link.timed_out = true;
                out.push_record(Record::Link(LinkRecord {
                    t_ns: now_ns,
                    event: LinkEvent::Timeout,
                }));
            }
            self.trip(now_ns, t, out);
        }
    }

    /// The mode's command for this tick: fresh from the mode, else the held previous one
    /// while it is young enough, else the safe state.
    pub(super) fn decide(&mut self, now_ns: u64, out: &mut Outputs) -> Decision {
        let fresh = match self.mode {
            Mode::Run => {
                let step = self.controller_step(now_ns, out);
                Decision {
                    law_stepped: true,
                    learn: step.learn,
                    ..step.command.map_or(Decision::SAFE, |(u, rpm)| {
                        Decision::fresh(u, rpm, CommandSource::Controller)
                    })
                }
            }
            Mode::Collect => self.collect_step(now_ns, out),
            Mode::ResetToStart => self.reset_step(now_ns, out),
            _ => Decision::SAFE,
        };
        if let Some(c) = fresh.command {
            self.command.last = Some(FreshCommand {
                t_ns: now_ns,
                command: c,
            });
            return fresh;
        }
        if !self.mode.is_moving() {
            return fresh;
        }
        // Command freshness: hold the last good command of this mode while it is young
        // enough. With none yet (the mode's first ticks), the valves stay blocked for up to the
        // same age instead: a mode change never resends an older mode's command and never
        // trips on its first tick (issue 13 findings 10 and 12).
        let since_ns = self.command.last.map_or(self.mode_since_ns, |c| c.t_ns);
        let age_ns = now_ns.saturating_sub(since_ns);
        match self.command.last {
            Some(last) if age_ns <= self.cfg.cmd_max_age_ns => Decision {
                command: Some(last.command),
                held: true,
                ..fresh
            },
            None if age_ns <= self.cfg.cmd_max_age_ns => fresh,
            _ => {
                let age = age_ns as f64 * 1e-6;
                self.trip(
                    now_ns,
                    Trip::new(
                        Fault::CommandStale,
                        age,
                        self.cfg.cmd_max_age_ns as f64 * 1e-6,
                    ),
                    out,
                );
                fresh
            }
        }
    }

    /// The run-mode controller step, checked: timed, its output range-checked, logged on
    /// `/nmpc`, its failures counted.
    fn controller_step(&mut self, now_ns: u64, out: &mut Outputs) -> LawStep {
        let seg = self
            .task
            .runner
            .as_ref()
            .map_or(self.task.hold, |r| *r.segment());
        seg.horizon(
            now_ns,
            self.cfg.period_ns,
            &mut self.law.r_y,
            &mut self.law.r_yd,
        );
        let clock = &self.clock;
        let (res, solve_ns) = self.law.with_input(
            now_ns,
            &self.last_estimate,
            self.command.u_prev,
            |law, input, out| {
                let t0 = clock.now_ns();
                let res = law.step(input, out);
                (res, clock.now_ns().saturating_sub(t0))
            },
        );
        self.counters.controller_steps += 1;
        let o = &self.law.out;
        let outcome = match res {
            Err(e) if e.is_not_ready() => StepOutcome::NotReady,
            Err(_) => StepOutcome::Error,
            Ok(()) if !(o.u.iter().all(|v| v.is_finite()) && o.engine_rpm.is_finite()) => {
                StepOutcome::NonFinite
            }
            Ok(())
                if !(o.u.iter().all(|v| (-1.0..=1.0).contains(v))
                    && self.is_gear(o.engine_rpm)) =>
            {
                StepOutcome::OutOfRange
            }
            Ok(()) if solve_ns > self.cfg.budget_ns => StepOutcome::OverBudget,
            Ok(()) if o.converged => StepOutcome::Converged,
            Ok(()) => StepOutcome::IterationLimit,
        };
        let mut prediction = [0.0f32; 3 * MAX_HORIZON];
        let h = usize::from(o.horizon).min(MAX_HORIZON);
        prediction[..3 * h].copy_from_slice(&o.prediction[..3 * h]);
        out.push_record(Record::Nmpc(NmpcRecord {
            t_ns: now_ns,
            outcome,
            error: res.err(),
            iterations: o.iterations,
            cost: o.cost,
            solve_ns,
            horizon: h as u8,
            prediction,
        }));
        if matches!(
            outcome,
            StepOutcome::Converged | StepOutcome::IterationLimit
        ) {
            self.command.failures = 0;
            self.command.not_ready = 0;
            LawStep {
                command: Some((o.u, o.engine_rpm)),
                learn: true,
            }
        } else if outcome == StepOutcome::NotReady
            && self.command.not_ready < self.cfg.max_not_ready
        {
            // The history is filling (the mode's first ticks after a start, or after a tick
            // gap the model cannot bridge): hold safely, valves at zero at the initial gear,
            // instead of failing the step (issue 13 finding 12). Bounded: a history that never
            // fills counts as failures.
            self.command.not_ready += 1;
            LawStep {
                command: Some(([0.0; 3], self.cfg.not_ready_rpm)),
                learn: false,
            }
        } else {
            self.counters.controller_failures += 1;
            self.command.failures += 1;
            if self.command.failures >= self.cfg.max_failures {
                self.trip(
                    now_ns,
                    Trip::new(
                        Fault::ControllerFault,
                        f64::from(self.command.failures),
                        f64::from(self.cfg.max_failures),
                    ),
                    out,
                );
            }
            LawStep {
                command: None,
                learn: false,
            }
        }
    }

    /// Collect mode's command: excitation, or the return into the soft box and back.
    fn collect_step(&mut self, now_ns: u64, out: &mut Outputs) -> Decision {
        let e = self.last_estimate;
        match self.collector.tick(now_ns, &e, &self.command.u_prev) {
            CollectCommand::Excite {
                u,
                rpm,
                closed_loop,
            } => Decision::fresh(
                u,
                rpm,
                if closed_loop {
                    CommandSource::CollectClosedLoop
                } else {
                    CommandSource::CollectOpenLoop
                },
            ),
            CollectCommand::Halted {
                fault,
                value,
                u,
                rpm,
            } => {
                self.record_safety(out, now_ns, SafetyEvent::CollectHalted { fault, value });
                // "Halts at once": this tick blocks, bypassing the rate limit.
                Decision {
                    immediate: true,
                    ..Decision::fresh(u, rpm, CommandSource::Reset)
                }
            }
            CollectCommand::Returning { u, rpm } => Decision::fresh(u, rpm, CommandSource::Reset),
            CollectCommand::Resumed { u, rpm } => {
                self.record_safety(out, now_ns, SafetyEvent::CollectResumed);
                Decision::fresh(u, rpm, CommandSource::CollectOpenLoop)
            }
            CollectCommand::Failed(t) => {
                self.trip(now_ns, t, out);
                Decision::SAFE
            }
        }
    }

    /// Reset-to-start's command, under its one geometric rule.
    fn reset_step(&mut self, now_ns: u64, out: &mut Outputs) -> Decision {
        let e = self.last_estimate;
        let limits = *self.supervisor.limits();
        let rpm = self.cfg.machine.gear_rpm(self.cfg.reset.gear);
        let Some(r) = self.reset.as_mut() else {
            return Decision::SAFE;
        };
        let best = r.best_excess();
        let (u, x) = r.command(now_ns, &e, &limits);
        // The one geometric rule while resetting: the violation must not grow.
        let grow_rad = self.cfg.reset.max_violation_growth_deg.to_radians();
        let grow_m = self.cfg.reset.max_violation_growth_m;
        if x.joint_rad > best.joint_rad + grow_rad || x.workspace_m > best.workspace_m + grow_m {
            let (fault, v, l) = if x.joint_rad > best.joint_rad + grow_rad {
                (Fault::JointLimit, x.joint_rad, best.joint_rad)
            } else {
                (Fault::Workspace, x.workspace_m, best.workspace_m)
            };
            self.trip(now_ns, Trip::new(fault, v, l), out);
            return Decision::SAFE;
        }
        match r.status(now_ns, &e, x) {
            ResetStatus::Driving => Decision::fresh(u, rpm, CommandSource::Reset),
            ResetStatus::Arrived => {
                self.record_safety(out, now_ns, SafetyEvent::ReArmed);
                self.set_mode(now_ns, Mode::Idle, out);
                Decision::SAFE
            }
            ResetStatus::TimedOut(t) => {
                self.trip(now_ns, t, out);
                Decision::SAFE
            }
        }
    }

    /// The decision through the output filter (saturation and rate limit); a mode that is no
    /// longer moving (a trip during the decision) sends the safe state.
    fn filtered(&self, d: &Decision) -> (Option<Command>, bool) {
        match d.command {
            Some(c) if self.mode.is_moving() => {
                let prev = if d.immediate {
                    [0.0; 3]
                } else {
                    self.command.u_sent
                };
                let (u, limited) = self.filter.apply(c.u, prev);
                (Some(Command { u, ..c }), limited)
            }
            _ => (None, false),
        }
    }

    /// The run law did not step this tick (another mode, or a safe tick): it records the tick
    /// anyway, so its history is continuous when run mode starts.
    fn observe(&mut self, now_ns: u64) {
        let _ = self.law.with_input(
            now_ns,
            &self.last_estimate,
            self.command.u_prev,
            |law, input, _| law.observe(input),
        );
    }

    pub(super) fn is_gear(&self, rpm: f64) -> bool {
        self.cfg
            .machine
            .gears_rpm
            .iter()
            .any(|g| (g - rpm).abs() <= 1.0)
    }

    /// Sends a frame from our address: only while the address claim holds (J1939-81). Every
    /// frame but the claim's own goes through here.
    pub(super) fn send(&mut self, out: &mut Outputs, now_ns: u64, frame: CanFrame) {
        if !self.address_claimed() {
            self.counters.can_tx_unclaimed += 1;
            return;
        }
        if out.push_frame(0, frame) {
            self.counters.can_tx += 1;
            out.push_record(Record::CanTx(CanRecord {
                t_ns: now_ns,
                kernel_ts_ns: None,
                bus: 0,
                frame,
            }));
        }
    }

    pub(super) fn emit_frames(
        &mut self,
        now_ns: u64,
        cmd: Option<([f64; 3], f64)>,
        out: &mut Outputs,
    ) {
        match cmd {
            Some((u, rpm)) => {
                for j in Joint::ALL {
                    let f = self.busmap.encode_u(j, u[j.index()]);
                    self.send(out, now_ns, f);
                }
                let c = self.command.tsc1.next_value();
                let f = self.busmap.encode_speed_request(rpm, c);
                self.send(out, now_ns, f);
                self.command.release_left = self.cfg.release_frames;
                self.command.engine_req = Some(rpm);
            }
            None => {
                let c = self.command.tsc1.next_value();
                let safe = self.busmap.safe_state(c);
                for f in &safe[..3] {
                    self.send(out, now_ns, *f);
                }
                // TSC1 released `tsc1_release_frames` times, then no TSC1 at all: the engine
                // falls back on its own governor.
                if self.command.release_left > 0 || self.command.engine_req.is_some() {
                    if self.command.engine_req.is_some() {
                        self.command.release_left = self.cfg.release_frames;
                    }
                    self.send(out, now_ns, safe[3]);
                    self.command.release_left = self.command.release_left.saturating_sub(1);
                }
                self.command.engine_req = None;
            }
        }
        if let Some(p) = self.command.pending_payload.take() {
            let f = self.busmap.encode_payload(&p);
            self.send(out, now_ns, f);
        }
    }

    /// `/state`, `/reference` and `/command` for this tick; then `U_{t-1}` becomes this
    /// tick's command for the next.
    fn record_tick(
        &mut self,
        now_ns: u64,
        d: &Decision,
        sent: Option<Command>,
        limited: bool,
        out: &mut Outputs,
    ) {
        let u_now = [
            self.command.u_sent[0],
            self.command.u_sent[1],
            self.command.u_sent[2],
            self.command
                .engine_req
                .unwrap_or(self.estimator.engine_rpm()),
        ];
        let x = self.last_estimate.x();
        let pose = self
            .supervisor
            .limits()
            .workspace
            .kinematics()
            .forward(self.last_estimate.q);
        out.push_record(Record::State(StateRecord {
            t_ns: now_ns,
            mode: self.mode,
            x,
            valid: self.last_estimate.valid,
            u_prev: self.command.u_prev,
            engine_rpm_measured: self.estimator.engine_rpm(),
            grapple_pin_m: pose.grapple_pin,
            payload_attached: self.command.payload.attached,
            payload_kg: self.command.payload.kg,
            faults: self.latch.faults().bits(),
        }));
        if matches!(self.mode, Mode::Run) {
            let runner = self.task.runner.as_ref();
            let seg = runner.map_or(self.task.hold, |r| *r.segment());
            let (p, v) = seg.sample(now_ns + self.cfg.period_ns);
            out.push_record(Record::Reference(ReferenceRecord {
                t_ns: now_ns,
                r_y: p,
                r_yd: v,
                target: seg.target(),
                goal_id: runner.map_or(0, TaskRunner::goal_id),
                waypoint: runner.map_or(0, |r| r.index() as u8),
            }));
        } else if let Some((p, v, target)) = self
            .collector
            .reference(now_ns + self.cfg.period_ns)
            .filter(|_| self.mode == Mode::Collect)
        {
            out.push_record(Record::Reference(ReferenceRecord {
                t_ns: now_ns,
                r_y: p,
                r_yd: v,
                target,
                goal_id: 0,
                waypoint: 0,
            }));
        }
        out.push_record(Record::Command(CommandRecord {
            t_ns: now_ns,
            source: sent.map_or(CommandSource::Safe, |c| c.source),
            // The mode's own command before the filter; NaN when it made none this tick.
            u_raw: match d.command {
                Some(c) if !d.held => c.u,
                _ => [f64::NAN; 3],
            },
            u: [
                u_now[0],
                u_now[1],
                u_now[2],
                self.command.engine_req.unwrap_or(f64::NAN),
            ],
            safe: sent.is_none(),
            limited,
        }));
        self.command.u_prev = u_now;
    }

    pub(super) fn task_update(&mut self, now_ns: u64, out: &mut Outputs) {
        let e = self.last_estimate;
        let Some(r) = self.task.runner.as_mut() else {
            return;
        };
        let goal_id = r.goal_id();
        let was_done = r.is_done();
        let (action, result) = r.update(now_ns, e.q, e.qd);
        let done = r.is_done();
        if let Some(res) = result {
            if self.task.results.len() < self.task.results.capacity() {
                self.task.results.push(res);
            }
            let event = if res.reached {
                TaskEvent::WaypointReached {
                    index: res.index,
                    final_error_rad: res.final_error_rad,
                    settle_s: res.settle_s,
                }
            } else {
                TaskEvent::WaypointTimeout {
                    index: res.index,
                    error_rad: res.final_error_rad,
                }
            };
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event,
            }));
        }
        if let TaskAction::Payload { attach } = action {
            let ramp_ms = u16::try_from(self.cfg.task.payload_ramp_ms).unwrap_or(u16::MAX);
            let kg = if attach {
                self.cfg.task.payload_kg
            } else {
                0.0
            };
            self.command.pending_payload = Some(if attach {
                PayloadCommand::Attach {
                    mass_kg: kg
                        .round()
                        .clamp(0.0, f64::from(drivers::payload::MAX_MASS_KG))
                        as u16,
                    ramp_ms,
                }
            } else {
                PayloadCommand::Release { ramp_ms }
            });
            self.command.payload = Payload {
                attached: attach,
                kg,
            };
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event: TaskEvent::Payload {
                    attached: attach,
                    mass_kg: kg,
                },
            }));
        }
        if done && !was_done {
            out.push_record(Record::Task(TaskRecord {
                t_ns: now_ns,
                goal_id,
                event: TaskEvent::Completed { goal_id },
            }));
        }
    }

    pub(super) fn telemetry(&mut self, now_ns: u64, out: &mut Outputs) {
        if now_ns < self.link.next_telemetry_ns {
            return;
        }
        let Some(tx) = self.link.tx.as_mut() else {
            return;
        };
        self.link.next_telemetry_ns = now_ns + self.cfg.telemetry_period_ns;
        let e = &self.last_estimate;
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let c = &self.counters;
        let t = Telemetry {
            mode: self.mode.operating_mode(),
            q_rad: f(e.q),
            qd_rad_s: f(e.qd),
            u: f(self.command.u_sent),
            engine_rpm: self.command.engine_req.unwrap_or(f64::NAN) as f32,
            faults: self.latch.faults().bits(),
            counters: [
                c.ticks as u32,
                c.overruns as u32,
                (c.can_rx_malformed + c.can_rx_rejected) as u32,
                c.link_drops() as u32,
            ],
            goal_id: self.task.runner.as_ref().map_or(0, TaskRunner::goal_id),
            waypoint: self.task.runner.as_ref().map_or(0, |r| r.index() as u8),
        };
        // The live wall clock: the station judges the datagram's age on its own wall clock.
        let unix = self.clock.unix_now_ns();
        let seq = tx.next_seq();
        if let Some(d) =
            Datagram::from_fn(|buf| tx.seal(&LinkMessage::Telemetry(t), unix, buf).ok())
            && out.push_datagram(d)
        {
            self.counters.telemetry_sent += 1;
            out.push_record(Record::Link(LinkRecord {
                t_ns: now_ns,
                event: LinkEvent::TelemetrySent { seq },
            }));
        }
    }
}
