//! One control period: the supervisor's periodic checks, the mode's command (the control law
//! timed and checked, collect excitation, reset-to-start), command freshness, the frames
//! (valve commands and TSC1, or the safe state), the records and the telemetry.

use super::*;

impl Gateway {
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
        let u = self.u_sent;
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
        let supervised = self.link_enabled && self.mode.is_moving();
        let heard = self.commander.map(|(_, t)| t);
        if supervised && let Some(t) = self.supervisor.link(now_ns, heard) {
            if !self.link_timed_out {
                self.link_timed_out = true;
                out.push_record(Record::Link(LinkRecord {
                    t_ns: now_ns,
                    event: LinkEvent::Timeout,
                }));
            }
            self.trip(now_ns, t, out);
        }
    }

    /// The run-mode controller step, checked. `Some((u, rpm))` when its command may be used.
    pub(super) fn controller_step(
        &mut self,
        now_ns: u64,
        out: &mut Outputs,
    ) -> Option<([f64; 3], f64)> {
        let seg = self.runner.as_ref().map_or(self.hold, |r| *r.segment());
        seg.horizon(now_ns, self.period_ns, &mut self.r_y, &mut self.r_yd);
        let input = ControlInput {
            now_ns,
            x: self.last_estimate.x(),
            u_prev: self.u_prev,
            history: self.history.as_slice(),
            r_y: &self.r_y,
            r_yd: &self.r_yd,
        };
        let t0 = self.clock.now_ns();
        self.law_stepped = true;
        let res = self.law.as_step().step(&input, &mut self.law_out);
        let solve_ns = self.clock.now_ns().saturating_sub(t0);
        self.counters.controller_steps += 1;
        let o = &self.law_out;
        let outcome = match res {
            Err(ControlError::NOT_READY) => StepOutcome::NotReady,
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
            Ok(()) if solve_ns > self.budget_ns => StepOutcome::OverBudget,
            Ok(()) if o.converged => StepOutcome::Converged,
            Ok(()) => StepOutcome::IterationLimit,
        };
        let mut prediction = [0.0f32; 3 * MAX_HORIZON];
        let h = usize::from(o.horizon).min(MAX_HORIZON);
        prediction[..3 * h].copy_from_slice(&o.prediction[..3 * h]);
        out.push_record(Record::Nmpc(NmpcRecord {
            t_ns: now_ns,
            outcome,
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
            self.failures = 0;
            self.not_ready = 0;
            self.learn_pending = true;
            Some((o.u, o.engine_rpm))
        } else if outcome == StepOutcome::NotReady && self.not_ready < self.max_not_ready {
            // The history is filling (the mode's first ticks after a start, or after a tick
            // gap the model cannot bridge): hold safely, valves at zero at the initial gear,
            // instead of failing the step (issue 13 finding 12). Bounded: a history that never
            // fills counts as failures.
            self.not_ready += 1;
            Some(([0.0; 3], self.not_ready_rpm))
        } else {
            self.counters.controller_failures += 1;
            self.failures += 1;
            if self.failures >= self.max_failures {
                self.trip(
                    now_ns,
                    Trip::new(
                        Fault::ControllerFault,
                        f64::from(self.failures),
                        f64::from(self.max_failures),
                    ),
                    out,
                );
            }
            None
        }
    }

    pub(super) fn is_gear(&self, rpm: f64) -> bool {
        self.machine
            .gears_rpm
            .iter()
            .any(|g| (g - rpm).abs() <= 1.0)
    }

    /// The command of a moving mode: fresh `(u, rpm, source, raw)`, or the held one while fresh.
    pub(super) fn moving_command(
        &mut self,
        now_ns: u64,
        out: &mut Outputs,
    ) -> Option<([f64; 3], f64, CommandSource)> {
        let fresh = match self.mode {
            Mode::Run => self
                .controller_step(now_ns, out)
                .map(|(u, r)| (u, r, CommandSource::Controller)),
            Mode::Collect => {
                let e = self.last_estimate;
                let cmd = self
                    .collector
                    .tick(now_ns, &e, &self.u_prev, self.history.as_slice());
                match cmd {
                    CollectCommand::Excite {
                        u,
                        rpm,
                        closed_loop,
                    } => Some((
                        u,
                        rpm,
                        if closed_loop {
                            CommandSource::CollectClosedLoop
                        } else {
                            CommandSource::CollectOpenLoop
                        },
                    )),
                    CollectCommand::Halted {
                        fault,
                        value,
                        u,
                        rpm,
                    } => {
                        self.record_safety(
                            out,
                            now_ns,
                            SafetyEvent::CollectHalted { fault, value },
                        );
                        // "Halts at once": this tick blocks, bypassing the rate limit.
                        self.u_sent = [0.0; 3];
                        Some((u, rpm, CommandSource::Reset))
                    }
                    CollectCommand::Returning { u, rpm } => Some((u, rpm, CommandSource::Reset)),
                    CollectCommand::Resumed { u, rpm } => {
                        self.record_safety(out, now_ns, SafetyEvent::CollectResumed);
                        Some((u, rpm, CommandSource::CollectOpenLoop))
                    }
                    CollectCommand::Failed(t) => {
                        self.trip(now_ns, t, out);
                        None
                    }
                }
            }
            Mode::ResetToStart => self.reset_step(now_ns, out),
            _ => None,
        };
        if let Some((u, rpm, src)) = fresh {
            self.last_cmd = Some((now_ns, u, rpm, src));
            return Some((u, rpm, src));
        }
        if !self.mode.is_moving() {
            return None;
        }
        // Command freshness: hold the last good command of this mode while it is young
        // enough. With none yet (the mode's first ticks), the valves stay blocked for up to the
        // same age instead: a mode change never resends an older mode's command and never
        // trips on its first tick (issue 13 findings 10 and 12).
        let since_ns = self.last_cmd.map_or(self.mode_since_ns, |c| c.0);
        let age_ns = now_ns.saturating_sub(since_ns);
        match self.last_cmd {
            Some((_, u, rpm, src)) if age_ns <= self.cmd_max_age_ns => {
                self.held = true;
                Some((u, rpm, src))
            }
            None if age_ns <= self.cmd_max_age_ns => None,
            _ => {
                let age = age_ns as f64 * 1e-6;
                self.trip(
                    now_ns,
                    Trip::new(Fault::CommandStale, age, self.cmd_max_age_ns as f64 * 1e-6),
                    out,
                );
                None
            }
        }
    }

    pub(super) fn reset_step(
        &mut self,
        now_ns: u64,
        out: &mut Outputs,
    ) -> Option<([f64; 3], f64, CommandSource)> {
        let e = self.last_estimate;
        let limits = *self.supervisor.limits();
        let rpm = self.machine.gear_rpm(self.reset_cfg.gear);
        let r = self.reset.as_mut()?;
        let best = r.best_excess();
        let (u, x) = r.command(now_ns, &e, &limits);
        // The one geometric rule while resetting: the violation must not grow.
        let grow_rad = self.reset_cfg.max_violation_growth_deg.to_radians();
        let grow_m = self.reset_cfg.max_violation_growth_m;
        if x.joint_rad > best.joint_rad + grow_rad || x.workspace_m > best.workspace_m + grow_m {
            let (fault, v, l) = if x.joint_rad > best.joint_rad + grow_rad {
                (Fault::JointLimit, x.joint_rad, best.joint_rad)
            } else {
                (Fault::Workspace, x.workspace_m, best.workspace_m)
            };
            self.trip(now_ns, Trip::new(fault, v, l), out);
            return None;
        }
        match r.status(now_ns, &e, x) {
            ResetStatus::Driving => Some((u, rpm, CommandSource::Reset)),
            ResetStatus::Arrived => {
                self.record_safety(out, now_ns, SafetyEvent::ReArmed);
                self.set_mode(now_ns, Mode::Idle, out);
                None
            }
            ResetStatus::TimedOut => {
                let t = Trip::new(
                    Fault::ResetTimeout,
                    (now_ns as f64) * 1e-9,
                    self.reset_cfg.timeout_s,
                );
                self.trip(now_ns, t, out);
                None
            }
        }
    }

    pub(super) fn send(&mut self, out: &mut Outputs, now_ns: u64, frame: CanFrame) {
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
                let c = self.tsc1.next_value();
                let f = self.busmap.encode_speed_request(rpm, c);
                self.send(out, now_ns, f);
                self.release_left = self.release_frames;
                self.engine_req = Some(rpm);
            }
            None => {
                let c = self.tsc1.next_value();
                let safe = self.busmap.safe_state(c);
                for f in &safe[..3] {
                    self.send(out, now_ns, *f);
                }
                // TSC1 released `tsc1_release_frames` times, then no TSC1 at all: the engine
                // falls back on its own governor.
                if self.release_left > 0 || self.engine_req.is_some() {
                    if self.engine_req.is_some() {
                        self.release_left = self.release_frames;
                    }
                    self.send(out, now_ns, safe[3]);
                    self.release_left = self.release_left.saturating_sub(1);
                }
                self.engine_req = None;
            }
        }
        if let Some(p) = self.pending_payload.take() {
            let f = self.busmap.encode_payload(&p);
            self.send(out, now_ns, f);
        }
    }

    pub(super) fn task_update(&mut self, now_ns: u64, out: &mut Outputs) {
        let e = self.last_estimate;
        let Some(r) = self.runner.as_mut() else {
            return;
        };
        let goal_id = r.goal_id();
        let was_done = r.is_done();
        let (action, result) = r.update(now_ns, e.q, e.qd);
        let done = r.is_done();
        if let Some(res) = result {
            if self.results.len() < self.results.capacity() {
                self.results.push(res);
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
            let ramp_ms = u16::try_from(self.task_cfg.payload_ramp_ms).unwrap_or(u16::MAX);
            let kg = if attach {
                self.task_cfg.payload_kg
            } else {
                0.0
            };
            self.pending_payload = Some(if attach {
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
            self.payload = Payload {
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

    /// One control step at `now_ns`. Appends the frames to send, the telemetry datagram when
    /// due and the tick's records to `out`.
    pub fn tick(&mut self, now_ns: u64, out: &mut Outputs) {
        let t_start = self.clock.now_ns();
        if self.learn_pending {
            // The shell did not call `after_send`: learn now, before this tick's step.
            self.after_send();
        }
        self.counters.ticks += 1;
        if !self.restored.is_empty() {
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

        self.held = false;
        self.law_stepped = false;
        let moving = self.moving_command(now_ns, out);
        let raw = match moving {
            Some((u, _, _)) if !self.held => u,
            _ => [f64::NAN; 3],
        };
        let (cmd, limited, source) = match (moving, self.mode) {
            (Some((u, rpm, src)), Mode::Run | Mode::Collect | Mode::ResetToStart) => {
                let (f, limited) = self.filter.apply(u, self.u_sent);
                (Some((f, rpm)), limited, src)
            }
            _ => (None, false, CommandSource::Safe),
        };
        if !self.law_stepped {
            // The run law did not step this tick (another mode, or a safe tick): record the
            // tick with it anyway, so its history is continuous when run mode starts.
            let input = ControlInput {
                now_ns,
                x: self.last_estimate.x(),
                u_prev: self.u_prev,
                history: self.history.as_slice(),
                r_y: &self.r_y,
                r_yd: &self.r_yd,
            };
            let _ = self.law.as_step().observe(&input);
        }
        self.emit_frames(now_ns, cmd, out);
        self.u_sent = cmd.map_or([0.0; 3], |c| c.0);
        let u_now = [
            self.u_sent[0],
            self.u_sent[1],
            self.u_sent[2],
            self.engine_req.unwrap_or(self.estimator.engine_rpm()),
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
            u_prev: self.u_prev,
            engine_rpm_measured: self.estimator.engine_rpm(),
            grapple_pin_m: pose.grapple_pin,
            payload_attached: self.payload.attached,
            payload_kg: self.payload.kg,
            faults: self.latch.faults().bits(),
        }));
        if matches!(self.mode, Mode::Run) {
            let seg = self.runner.as_ref().map_or(self.hold, |r| *r.segment());
            let (p, v) = seg.sample(now_ns + self.period_ns);
            out.push_record(Record::Reference(ReferenceRecord {
                t_ns: now_ns,
                r_y: p,
                r_yd: v,
                target: seg.target(),
                goal_id: self.runner.as_ref().map_or(0, TaskRunner::goal_id),
                waypoint: self.runner.as_ref().map_or(0, |r| r.index() as u8),
            }));
        } else if let Some((p, v, target)) = self
            .collector
            .reference(now_ns + self.period_ns)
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
            source,
            u_raw: raw,
            u: [
                u_now[0],
                u_now[1],
                u_now[2],
                self.engine_req.unwrap_or(f64::NAN),
            ],
            safe: cmd.is_none(),
            limited,
        }));
        // History cell for the next tick pairs X_{t+1} with this U_t; this tick's cell is
        // [X_t, U_{t-1}].
        if self.last_estimate.all_valid()
            && u_now.iter().all(|v| v.is_finite())
            && self.u_prev.iter().all(|v| v.is_finite())
        {
            self.history.push(&x, &self.u_prev);
        } else {
            self.history.clear();
        }
        self.u_prev = u_now;
        self.telemetry(now_ns, out);

        let compute = self.clock.now_ns().saturating_sub(t_start);
        self.counters.tick_compute_ns_max = self.counters.tick_compute_ns_max.max(compute);
        if let Some(t) = self.supervisor.tick_finished(compute) {
            self.trip(now_ns, t, out);
            // The frames of this tick are already out: command the safe state now too.
            self.emit_frames(now_ns, None, out);
            self.u_sent = [0.0; 3];
        }
    }

    /// Call once the tick's frames have been handed to the transport: runs the control law's
    /// learning phase (the NMPC's online update) off the frame path.
    pub fn after_send(&mut self) {
        if self.learn_pending {
            self.learn_pending = false;
            self.law.as_step().learn();
        }
    }

    pub(super) fn telemetry(&mut self, now_ns: u64, out: &mut Outputs) {
        if now_ns < self.next_telemetry_ns {
            return;
        }
        let Some(tx) = self.link_tx.as_mut() else {
            return;
        };
        self.next_telemetry_ns = now_ns + self.telemetry_period_ns;
        let e = &self.last_estimate;
        let f = |v: [f64; 3]| v.map(|x| x as f32);
        let c = &self.counters;
        let t = Telemetry {
            mode: self.mode.operating_mode(),
            q_rad: f(e.q),
            qd_rad_s: f(e.qd),
            u: f(self.u_sent),
            engine_rpm: self.engine_req.unwrap_or(f64::NAN) as f32,
            faults: self.latch.faults().bits(),
            counters: [
                c.ticks as u32,
                c.overruns as u32,
                (c.can_rx_malformed + c.can_rx_rejected) as u32,
                c.link_drops() as u32,
            ],
            goal_id: self.runner.as_ref().map_or(0, TaskRunner::goal_id),
            waypoint: self.runner.as_ref().map_or(0, |r| r.index() as u8),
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
