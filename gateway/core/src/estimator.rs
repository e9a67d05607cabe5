//! The state estimator: joint angles from the inclinometers and the swing encoder, their rates
//! and accelerations, validity per signal, and the h-step `[X, U]` history of the model.
//!
//! # Joint angles (DESIGN.md, docs/contracts.md)
//! The inclinometers measure pitch against gravity. With `o_b`, `o_a` the calibrated mount
//! offsets (reading minus the chord's true pitch):
//! `q_boom = p_boom − o_b` and `q_arm = (p_arm − o_a) − (p_boom − o_b)` (the arm chord's absolute
//! pitch minus the boom's). Swing is the encoder's multi-turn angle, unwrapped
//! ([`drivers::encoder::SwingUnwrapper`]).
//!
//! # The derivative filter
//! Each sensor channel keeps its last samples with their timestamps (kernel receive time when
//! the transport has one and `sensors.use_kernel_timestamps`, else the host time at
//! `handle_can`; minus the inclinometer's reported latency when `sensors.compensate_latency`).
//! At a tick at time `t`, a **quadratic least-squares fit** `y(τ) = a + bτ + cτ²` over the samples
//! in `[t − W, t]` (τ = sample time − t) gives `q = a`, `q̇ = b`, `q̈ = 2c`, all evaluated at the
//! tick instant itself. `W` is `sensors.velocity_window_ms` for q and q̇ and
//! `sensors.acceleration_window_ms` for q̈. Properties (tested in `tests`):
//! - **exact, with no lag, for any trajectory up to a parabola** (constant acceleration): the
//!   fit reproduces it whatever the sampling pattern, so there is no delay at DC for any of
//!   the three outputs and jitter or missing frames do not bias it;
//! - for faster motion it is an FIR filter; measured on unit sines sampled at 100 Hz with the
//!   shipped windows (W = 100 ms for q and q̇, 200 ms for q̈; test
//!   `derivative_filter_bandwidth_matches_the_module_docs`): the q̇ gain is 1.002 at 0.2 Hz,
//!   1.009 at 0.5 Hz, 1.036 at 1 Hz and within 10 % up to 1.5 Hz (an end-point fit
//!   extrapolates, so the gain rises above 1 rather than falling); the q̈ gain is 0.99 at
//!   0.2 Hz, 0.94 at 0.5 Hz and 0.78 at 1 Hz; the error of q is 0.15 % of the amplitude at
//!   1 Hz (the equivalent of a 0.2 ms delay). The excavator's motion and the paper's sine
//!   excitation are at 0.05–0.5 Hz;
//! - sensor noise of σ = 0.01° (the inclinometer's resolution) becomes a q̇ noise of
//!   0.006 rad/s and a q̈ noise of 0.023 rad/s² (test `noise_attenuation_matches_the_module_docs`);
//! - sensors sampled at different instants are aligned to the tick instant, so the arm angle
//!   (a difference of two sensors) has no skew.
//!
//! # Batched arrival (CAN over UDP)
//! A transport without receive stamps (the cannelloni tunnel) hands over a datagram's frames
//! one after the other at one handling time. cannelloni collects frames for up to its `-t`
//! buffer timeout (100 ms by default) before it sends, so ten samples of one 10 ms sensor can
//! share one arrival time: with those times the fit sees two or three distinct instants, its
//! normal equations are near-singular and q̇, q̈ (and q, extrapolated to the tick) are
//! garbage, and every sample after the first of a datagram looks like a jump in zero time.
//! Samples of one sensor that arrive without a stamp within [`BATCH_GAP_NS`] of the one
//! before are one **arrival group**: they are spread evenly over the interval since the
//! previous group (for a periodic sensor: its sampling instants, shifted by the transmission
//! delay), the newest at the group's arrival time, and the rate check judges each jump over
//! that spacing. Rates then stay right (test `batched_arrival_keeps_rates_right`). The group
//! size is in [`SensorSnapshot::batched`]: a sensor whose last group held several samples and
//! then falls silent beyond its timeout trips `batched_arrival`, not `*_sensor_timeout`.
//!
//! An estimate is valid when its window holds at least `sensors.min_samples` samples and the
//! newest is younger than the sensor's timeout.
//!
//! Frame-level plausibility (figure of merit, range, rate against the actuator's top speed,
//! the encoder's status word) is checked here as samples arrive; a rejected sample is not
//! stored and the verdict goes to the supervisor.
#![allow(
    clippy::neg_cmp_op_on_partial_ord,
    reason = "`!(x <= limit)` is the NaN-safe form: NaN fails the check"
)]

use drivers::Inclinometer;
use drivers::encoder::{SwingReading, SwingUnwrapper};
use drivers::inclinometer::SlopeReading;
use drivers::j1939::Param;

use crate::config::{MachineConfig, SafetyConfig, SensorsConfig};
use crate::fault::Fault;
use drivers::units::{DEG, MS};

/// Samples kept per channel: 640 ms at 100 Hz, more than any window allowed (≤ 1 s needs
/// ≤ 100 at 100 Hz; windows are capped by this count, oldest dropped first).
const CAP: usize = 64;

/// Two samples of one sensor without a receive stamp handled at most this far apart arrived
/// together (one datagram, one backlog). Every sensor here sends at 10 ms or slower, so two
/// genuine arrivals are never this close; a datagram's frames are handled within
/// microseconds (2 ms leaves room for a preempted handler).
pub const BATCH_GAP_NS: u64 = 2 * MS;

/// The arrival group a channel's newest samples belong to (see the module docs).
#[derive(Debug, Clone, Copy, Default)]
struct Group {
    /// Arrival time of the group (its first sample's handling time).
    arrival_ns: u64,
    /// Handling time of its newest sample.
    last_ns: u64,
    /// Samples in it.
    len: u32,
    /// Arrival time of the group before it.
    prev_arrival_ns: Option<u64>,
}

impl Group {
    /// Files a sample handled at `now_ns` (no receive stamp). Returns `Some((spacing_ns,
    /// judge_ns))` when it joins the current group: the caller re-spaces the group's samples
    /// `spacing_ns` apart and judges the jump from the previous one over `judge_ns`. `None`
    /// when it starts a new group.
    fn join(&mut self, now_ns: u64, max_spacing_ns: u64) -> Option<(u64, u64)> {
        if self.len > 0 && now_ns.saturating_sub(self.last_ns) <= BATCH_GAP_NS {
            self.len += 1;
            self.last_ns = now_ns;
            // Spread over the interval since the group before (after a long silence: at most
            // `max_spacing_ns` apart). A first group has no interval: its samples keep one
            // time (the fit cannot use them: no estimate from it alone), and their jumps are
            // judged over the widest spacing, since nothing says they were close in time.
            return Some(self.prev_arrival_ns.map_or((0, max_spacing_ns), |p| {
                let s =
                    (self.arrival_ns.saturating_sub(p) / u64::from(self.len)).min(max_spacing_ns);
                (s, s)
            }));
        }
        self.prev_arrival_ns = (self.len > 0).then_some(self.arrival_ns);
        self.arrival_ns = now_ns;
        self.last_ns = now_ns;
        self.len = 1;
        None
    }

    /// A sample with a receive stamp ends any group.
    fn stamped(&mut self) {
        *self = Self::default();
    }
}

/// Samples of one channel, newest last.
#[derive(Debug, Clone, Copy)]
struct Ring {
    t: [u64; CAP],
    v: [f64; CAP],
    next: usize,
    len: usize,
}

impl Ring {
    const fn new() -> Self {
        Self {
            t: [0; CAP],
            v: [0.0; CAP],
            next: 0,
            len: 0,
        }
    }

    fn push(&mut self, t: u64, v: f64) {
        self.t[self.next] = t;
        self.v[self.next] = v;
        self.next = (self.next + 1) % CAP;
        self.len = (self.len + 1).min(CAP);
    }

    /// Re-times the newest `k` samples (an arrival group) `spacing_ns` apart, the newest at
    /// `newest_ns`.
    fn respace(&mut self, k: usize, newest_ns: u64, spacing_ns: u64) {
        for j in 0..k.min(self.len) {
            let i = (self.next + CAP - 1 - j) % CAP;
            self.t[i] = newest_ns.saturating_sub(j as u64 * spacing_ns);
        }
    }

    fn newest(&self) -> Option<(u64, f64)> {
        (self.len > 0).then(|| {
            let i = (self.next + CAP - 1) % CAP;
            (self.t[i], self.v[i])
        })
    }

    /// Newest first.
    fn iter(&self) -> impl Iterator<Item = (u64, f64)> + '_ {
        (0..self.len).map(move |k| {
            let i = (self.next + CAP - 1 - k) % CAP;
            (self.t[i], self.v[i])
        })
    }
}

/// Result of a quadratic fit: value, first and second derivative at the evaluation time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// y(t).
    pub y: f64,
    /// ẏ(t), per s.
    pub yd: f64,
    /// ÿ(t), per s².
    pub ydd: f64,
    /// Samples used.
    pub n: u32,
}

/// Least-squares quadratic through `(t_i, y_i)` with `t_i >= t_eval − window_ns`, evaluated
/// at `t_eval`. `None` with fewer than `min_samples` samples or a degenerate time spread.
fn fit_quadratic(r: &Ring, t_eval: u64, window_ns: u64, min_samples: u32) -> Option<Fit> {
    let (_, y0) = r.newest()?;
    let w = window_ns as f64 * 1e-9;
    let t_min = t_eval.saturating_sub(window_ns);
    // Normalised time s = τ / W ∈ [−1, ~0]; y relative to the newest sample (multi-turn swing).
    let (mut s0, mut s1, mut s2, mut s3, mut s4) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
    let (mut t0, mut t1, mut t2) = (0.0f64, 0.0, 0.0);
    let mut n = 0u32;
    for (t, y) in r.iter() {
        if t < t_min {
            break;
        }
        let s = (t as f64 - t_eval as f64) * 1e-9 / w;
        let dy = y - y0;
        let s_2 = s * s;
        s0 += 1.0;
        s1 += s;
        s2 += s_2;
        s3 += s_2 * s;
        s4 += s_2 * s_2;
        t0 += dy;
        t1 += s * dy;
        t2 += s_2 * dy;
        n += 1;
    }
    if n < min_samples.max(3) {
        return None;
    }
    // Cramer's rule on the symmetric 3×3 normal equations.
    let det = s0 * (s2 * s4 - s3 * s3) - s1 * (s1 * s4 - s3 * s2) + s2 * (s1 * s3 - s2 * s2);
    if !(det.abs() > 1e-12) {
        return None;
    }
    let a = (t0 * (s2 * s4 - s3 * s3) - s1 * (t1 * s4 - s3 * t2) + s2 * (t1 * s3 - s2 * t2)) / det;
    let b = (s0 * (t1 * s4 - t2 * s3) - t0 * (s1 * s4 - s3 * s2) + s2 * (s1 * t2 - t1 * s2)) / det;
    let c = (s0 * (s2 * t2 - s3 * t1) - s1 * (s1 * t2 - s2 * t1) + t0 * (s1 * s3 - s2 * s2)) / det;
    Some(Fit {
        y: y0 + a,
        yd: b / w,
        ydd: 2.0 * c / (w * w),
        n,
    })
}

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleFault {
    /// The supervisor check it breaks.
    pub fault: Fault,
    /// The offending value (deg, or deg/s for rates, or the raw code).
    pub value: f64,
    /// The threshold.
    pub limit: f64,
}

/// One inclinometer channel.
#[derive(Debug, Clone, Copy)]
struct Slope {
    ring: Ring,
    offset_rad: f64,
    range_rad: [f64; 2],
    max_rate_rad_s: f64,
    timeout_ns: u64,
    roll_rad: Option<f64>,
    faults: [Fault; 3],
    /// Samples in a row bit-identical to the one before.
    identical: u32,
    group: Group,
}

/// The swing channel.
#[derive(Debug, Clone, Copy)]
struct Swing {
    ring: Ring,
    unwrap: SwingUnwrapper,
    max_rate_rad_s: f64,
    timeout_ns: u64,
    speed_field_rad_s: f64,
    /// Samples in a row bit-identical to the one before.
    identical: u32,
    group: Group,
}

/// The estimate at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Joint angles `[swing, boom, arm]` (rad).
    pub q: [f64; 3],
    /// Joint rates (rad/s).
    pub qd: [f64; 3],
    /// Joint accelerations (rad/s²).
    pub qdd: [f64; 3],
    /// Per joint: enough fresh samples for all three.
    pub valid: [bool; 3],
}

impl Estimate {
    /// `X = [q, q̇, q̈]` in the contract layout.
    #[must_use]
    pub fn x(&self) -> [f64; 9] {
        let mut x = [0.0; 9];
        x[..3].copy_from_slice(&self.q);
        x[3..6].copy_from_slice(&self.qd);
        x[6..].copy_from_slice(&self.qdd);
        x
    }

    /// `true` when every joint is valid.
    #[must_use]
    pub fn all_valid(&self) -> bool {
        self.valid.iter().all(|v| *v)
    }
}

/// The estimator. Allocation-free; `Copy`-sized state only.
#[derive(Debug, Clone)]
pub struct Estimator {
    boom: Slope,
    arm: Slope,
    swing: Swing,
    v_window_ns: u64,
    a_window_ns: u64,
    min_samples: u32,
    use_kernel_ts: bool,
    kernel_ts_max_lag_ns: u64,
    compensate_latency: bool,
    jump_noise_rad: f64,
    rate_margin: f64,
    engine_rpm: f64,
    engine_t_ns: Option<u64>,
}

impl Estimator {
    /// From the config.
    #[must_use]
    pub fn new(
        s: &SensorsConfig,
        m: &MachineConfig,
        safety: &SafetyConfig,
        bus: &drivers::BusConfig,
    ) -> Self {
        let vmax = m.max_speed_rad_s();
        let slope = |offset_deg: f64, range: [f64; 2], vmax: f64, timeout_ms: u32, faults| Slope {
            ring: Ring::new(),
            offset_rad: offset_deg * DEG,
            range_rad: range.map(|d| d * DEG),
            max_rate_rad_s: vmax,
            timeout_ns: u64::from(timeout_ms) * MS,
            roll_rad: None,
            faults,
            identical: 0,
            group: Group::default(),
        };
        Self {
            boom: slope(
                s.boom_mount_offset_deg,
                safety.boom_pitch_range_deg,
                vmax[1],
                s.boom_timeout_ms,
                [
                    Fault::BoomSensorInvalid,
                    Fault::BoomSensorRange,
                    Fault::BoomSensorRate,
                ],
            ),
            // The arm sensor's absolute pitch moves with boom and arm together.
            arm: slope(
                s.arm_mount_offset_deg,
                safety.arm_pitch_range_deg,
                vmax[1] + vmax[2],
                s.arm_timeout_ms,
                [
                    Fault::ArmSensorInvalid,
                    Fault::ArmSensorRange,
                    Fault::ArmSensorRate,
                ],
            ),
            swing: Swing {
                ring: Ring::new(),
                unwrap: SwingUnwrapper::new(bus.swing_encoder),
                max_rate_rad_s: vmax[0],
                timeout_ns: u64::from(s.swing_timeout_ms) * MS,
                speed_field_rad_s: 0.0,
                identical: 0,
                group: Group::default(),
            },
            v_window_ns: u64::from(s.velocity_window_ms) * MS,
            a_window_ns: u64::from(s.acceleration_window_ms) * MS,
            min_samples: s.min_samples,
            use_kernel_ts: s.use_kernel_timestamps,
            kernel_ts_max_lag_ns: u64::from(
                s.boom_timeout_ms
                    .min(s.arm_timeout_ms)
                    .min(s.swing_timeout_ms),
            ) * MS
                / 4,
            compensate_latency: s.compensate_latency,
            jump_noise_rad: safety.jump_noise_deg * DEG,
            rate_margin: safety.rate_margin,
            engine_rpm: f64::NAN,
            engine_t_ns: None,
        }
    }

    /// The time a sample counts from, for the estimate and for liveness. A kernel stamp is
    /// used only when it is plausible on the monotonic handling time `now_ns`: not later than
    /// it, and at most `kernel_ts_max_lag_ns` earlier (a quarter of the shortest sensor
    /// timeout). Anything else (a frame stamped across a wall-clock step, a shell that
    /// converted with a stale offset) counts from `now_ns`: at worst the sample is judged
    /// fresher by the backlog, never older, so a clock step can neither trip a false timeout
    /// nor widen one.
    fn sample_time(&self, now_ns: u64, kernel_ts_ns: Option<u64>) -> u64 {
        match kernel_ts_ns {
            Some(k)
                if self.use_kernel_ts && k <= now_ns && now_ns - k <= self.kernel_ts_max_lag_ns =>
            {
                k
            }
            _ => now_ns,
        }
    }

    /// The jump from the newest stored sample to `v`, judged over `dt_ns` (`None`: from the
    /// newest sample's time to `t`).
    fn rate_check(
        &self,
        ring: &Ring,
        t: u64,
        dt_ns: Option<u64>,
        v: f64,
        max_rate: f64,
        fault: Fault,
    ) -> Result<(), SampleFault> {
        if let Some((tp, vp)) = ring.newest() {
            let dt = dt_ns.unwrap_or_else(|| t.saturating_sub(tp)) as f64 * 1e-9;
            let allowed = self.rate_margin * max_rate * dt + self.jump_noise_rad;
            let jump = (v - vp).abs();
            if !(jump <= allowed) {
                return Err(SampleFault {
                    fault,
                    value: jump / DEG,
                    limit: allowed / DEG,
                });
            }
        }
        Ok(())
    }

    /// An inclinometer frame, received at `now_ns` (kernel timestamp if any, same time scale).
    ///
    /// # Errors
    /// The sample is rejected (not stored) with the check it breaks: figure of merit error or
    /// not available, pitch outside the plausible range, or a jump faster than the joint can
    /// move.
    pub fn on_slope(
        &mut self,
        sensor: Inclinometer,
        now_ns: u64,
        kernel_ts_ns: Option<u64>,
        r: &SlopeReading,
    ) -> Result<(), SampleFault> {
        let mut t = self.sample_time(now_ns, kernel_ts_ns);
        if self.compensate_latency
            && let Param::Valid(ms) = r.latency_ms
        {
            t = t.saturating_sub((ms * 1e6) as u64);
        }
        let ch = match sensor {
            Inclinometer::Boom => &self.boom,
            Inclinometer::Arm => &self.arm,
        };
        let [invalid, range, rate] = ch.faults;
        let Some(p) = r.pitch.usable() else {
            return Err(SampleFault {
                fault: invalid,
                value: f64::from(r.pitch.fom as u8),
                limit: 1.0,
            });
        };
        if !(ch.range_rad[0]..=ch.range_rad[1]).contains(&p) {
            return Err(SampleFault {
                fault: range,
                value: p / DEG,
                limit: if p < ch.range_rad[0] {
                    ch.range_rad[0]
                } else {
                    ch.range_rad[1]
                } / DEG,
            });
        }
        let mut group = ch.group;
        let joined = arrival_group(&mut group, &ch.ring, now_ns, kernel_ts_ns, ch.timeout_ns);
        let (t, dt) = match joined {
            Some((anchor, _, judge)) => (anchor, Some(judge)),
            None => (t, None),
        };
        self.rate_check(&ch.ring, t, dt, p, ch.max_rate_rad_s, rate)?;
        let roll = r.roll.usable();
        let ch = match sensor {
            Inclinometer::Boom => &mut self.boom,
            Inclinometer::Arm => &mut self.arm,
        };
        ch.identical = identical_run(&ch.ring, p, ch.identical);
        ch.ring.push(t, p);
        if let Some((anchor, spacing, _)) = joined {
            ch.ring.respace(group.len as usize, anchor, spacing);
        }
        ch.group = group;
        ch.roll_rad = roll;
        Ok(())
    }

    /// A swing encoder frame.
    ///
    /// # Errors
    /// Rejected (not stored): status word not OK, or a jump faster than the swing can turn.
    pub fn on_swing(
        &mut self,
        now_ns: u64,
        kernel_ts_ns: Option<u64>,
        r: &SwingReading,
    ) -> Result<(), SampleFault> {
        let mut t = self.sample_time(now_ns, kernel_ts_ns);
        if !r.is_ok() {
            return Err(SampleFault {
                fault: Fault::SwingSensorInvalid,
                value: f64::from(r.raw.status.raw()),
                limit: 0.0,
            });
        }
        // Unwrap on a copy: a rejected sample must not move the turn count.
        let mut unwrap = self.swing.unwrap;
        let angle = unwrap.update(r.raw.position_counts);
        let mut group = self.swing.group;
        let joined = arrival_group(
            &mut group,
            &self.swing.ring,
            now_ns,
            kernel_ts_ns,
            self.swing.timeout_ns,
        );
        let mut dt = None;
        if let Some((anchor, _, judge)) = joined {
            (t, dt) = (anchor, Some(judge));
        }
        self.rate_check(
            &self.swing.ring,
            t,
            dt,
            angle,
            self.swing.max_rate_rad_s,
            Fault::SwingSensorRate,
        )?;
        self.swing.unwrap = unwrap;
        self.swing.identical = identical_run(&self.swing.ring, angle, self.swing.identical);
        self.swing.ring.push(t, angle);
        if let Some((anchor, spacing, _)) = joined {
            self.swing.ring.respace(group.len as usize, anchor, spacing);
        }
        self.swing.group = group;
        self.swing.speed_field_rad_s = r.speed_rad_s;
        Ok(())
    }

    /// An EEC1 engine speed.
    pub fn on_engine(&mut self, now_ns: u64, rpm: Param<f64>) {
        if let Param::Valid(v) = rpm {
            self.engine_rpm = v;
            self.engine_t_ns = Some(now_ns);
        }
    }

    /// Last reported engine speed (rpm), NaN before the first.
    #[must_use]
    pub const fn engine_rpm(&self) -> f64 {
        self.engine_rpm
    }

    /// Time of the last valid EEC1.
    #[must_use]
    pub const fn engine_time_ns(&self) -> Option<u64> {
        self.engine_t_ns
    }

    /// What the supervisor's liveness and consistency checks read, as one value.
    #[must_use]
    pub fn snapshot(&self) -> SensorSnapshot {
        SensorSnapshot {
            last_sample_ns: self.last_sample_ns(),
            engine_time_ns: self.engine_time_ns(),
            rolls: self.rolls(),
            swing_speed_field: self.swing_speed_field(),
            identical: [
                self.swing.identical,
                self.boom.identical,
                self.arm.identical,
            ],
            batched: [
                self.swing.group.len,
                self.boom.group.len,
                self.arm.group.len,
            ],
        }
    }

    /// Time of the newest accepted sample of each sensor `[swing, boom, arm]`.
    #[must_use]
    pub fn last_sample_ns(&self) -> [Option<u64>; 3] {
        [
            self.swing.ring.newest().map(|s| s.0),
            self.boom.ring.newest().map(|s| s.0),
            self.arm.ring.newest().map(|s| s.0),
        ]
    }

    /// Roll readings `(boom, arm)` of the inclinometers (rad) if both reported one.
    #[must_use]
    pub fn rolls(&self) -> Option<(f64, f64)> {
        Some((self.boom.roll_rad?, self.arm.roll_rad?))
    }

    /// The swing encoder's own speed field (rad/s) of its newest frame.
    #[must_use]
    pub const fn swing_speed_field(&self) -> f64 {
        self.swing.speed_field_rad_s
    }

    fn fresh(ring: &Ring, now_ns: u64, timeout_ns: u64) -> bool {
        ring.newest()
            .is_some_and(|(t, _)| now_ns.saturating_sub(t) <= timeout_ns)
    }

    fn channel(&self, ring: &Ring, now_ns: u64, timeout_ns: u64) -> Option<(Fit, Fit)> {
        if !Self::fresh(ring, now_ns, timeout_ns) {
            return None;
        }
        let v = fit_quadratic(ring, now_ns, self.v_window_ns, self.min_samples)?;
        let a = fit_quadratic(ring, now_ns, self.a_window_ns, self.min_samples)?;
        Some((v, a))
    }

    /// The estimate at `now_ns`. Invalid joints read NaN.
    #[must_use]
    pub fn estimate(&self, now_ns: u64) -> Estimate {
        let nan = f64::NAN;
        let mut e = Estimate {
            q: [nan; 3],
            qd: [nan; 3],
            qdd: [nan; 3],
            valid: [false; 3],
        };
        if let Some((v, a)) = self.channel(&self.swing.ring, now_ns, self.swing.timeout_ns) {
            e.q[0] = v.y;
            e.qd[0] = v.yd;
            e.qdd[0] = a.ydd;
            e.valid[0] = true;
        }
        let boom = self.channel(&self.boom.ring, now_ns, self.boom.timeout_ns);
        let arm = self.channel(&self.arm.ring, now_ns, self.arm.timeout_ns);
        if let Some((v, a)) = boom {
            e.q[1] = v.y - self.boom.offset_rad;
            e.qd[1] = v.yd;
            e.qdd[1] = a.ydd;
            e.valid[1] = true;
            if let Some((va, aa)) = arm {
                e.q[2] = (va.y - self.arm.offset_rad) - (v.y - self.boom.offset_rad);
                e.qd[2] = va.yd - v.yd;
                e.qdd[2] = aa.ydd - a.ydd;
                e.valid[2] = true;
            }
        }
        e
    }
}

/// The sensors' side of the estimator that the safety supervisor judges (liveness,
/// inter-sensor consistency): a plain value, so the supervisor does not read the estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorSnapshot {
    /// Time of the newest accepted sample of each sensor `[swing, boom, arm]`.
    pub last_sample_ns: [Option<u64>; 3],
    /// Time of the newest engine speed (EEC1).
    pub engine_time_ns: Option<u64>,
    /// Roll readings `(boom, arm)` of the inclinometers (rad) if both reported one.
    pub rolls: Option<(f64, f64)>,
    /// The swing encoder's own speed field (rad/s) of its newest frame.
    pub swing_speed_field: f64,
    /// Accepted samples in a row whose raw reading is bit-identical to the one before, per
    /// sensor `[swing encoder, boom inclinometer, arm inclinometer]` (a frozen sensor repeats
    /// its last value; a live one moving shows noise and motion).
    pub identical: [u32; 3],
    /// Samples in each sensor's newest arrival group `[swing, boom, arm]` (0 or 1: they arrive
    /// one by one, or with receive stamps; more: several shared one arrival, see the module
    /// docs).
    pub batched: [u32; 3],
}

/// Files a sample in its channel's arrival group (module docs, *Batched arrival*). A sample
/// with a receive stamp has its own time and ends any group. Returns `(anchor_ns, spacing_ns,
/// judge_ns)` when it joins the group whose newest sample sits at `anchor_ns` in `ring`
/// ([`Group::join`]).
fn arrival_group(
    group: &mut Group,
    ring: &Ring,
    now_ns: u64,
    kernel_ts_ns: Option<u64>,
    timeout_ns: u64,
) -> Option<(u64, u64, u64)> {
    if kernel_ts_ns.is_some() {
        group.stamped();
        return None;
    }
    let (spacing, judge) = group.join(now_ns, timeout_ns / 2)?;
    let anchor = ring.newest().map_or(now_ns, |(t, _)| t);
    Some((anchor, spacing, judge))
}

/// The run of bit-identical samples after adding `v` to `ring`: the decode is deterministic,
/// so an identical raw reading gives an identical value.
fn identical_run(ring: &Ring, v: f64, run: u32) -> u32 {
    match ring.newest() {
        Some((_, prev)) if prev.to_bits() == v.to_bits() => run.saturating_add(1),
        _ => 0,
    }
}

#[cfg(test)]
mod tests;
