//! Plausibility of command, valve flow and joint motion (`[safety.response]`): what catches a
//! frozen sensor, a stalled joint or a burst hose while the valves are open.
//!
//! A frozen sensor is the worst of the sensor faults: everything downstream (the joint and
//! workspace limits included) is judged on a value that no longer moves while the machine does.
//! Two checks, both armed per joint while `|u|` exceeds the valve's dead zone by `arm_margin`
//! and the valve's reported flow (when the driver reports one) is in the same direction:
//!
//! - **motion** (`no_response`): after `delay_ms` (valve, pump and pressure build-up), a lower
//!   bound of the joint's speed, `speed_fraction · v_max · (|u| − dz)/(1 − dz)`, built up at no
//!   more than `accel_deg_s2`, is integrated into the motion the joint must at least make. A
//!   window is judged once `judge_motion_deg` is expected, or after `timeout_ms` (≤ 300 ms) if
//!   at least `min_judge_deg` is; the estimate's range over the window must reach `min_ratio`
//!   of the expectation. So the reaction time follows from the expected speed: at a
//!   steady 5 °/s, 0.5° is expected after 100 ms.
//!   A joint still moving against the command when the check arms (the house braked by a
//!   reversed swing valve) must first stop: the bound starts from that speed, negative, so
//!   nothing is expected until it has built up past zero at `accel_deg_s2`. The speed taken
//!   is capped at the joint's bound `speed_fraction · v_max`, so a wild estimate delays the
//!   judgement by at most `speed_fraction · v_max / accel_deg_s2` (swing 1.2 s, boom 0.2 s,
//!   arm 0.27 s with the machine file's values); a frozen or stuck sensor shows no speed and
//!   is judged as before.
//!   Judged only while the joint's section is the only one open: with several open, the
//!   pump's flow divides by pressure (a lifting boom gets nothing while the arm moves at low
//!   pressure, measured in collect mode: 0.17 °/s at u = 0.32 with the arm at 0.35), so no
//!   joint has a positive lower bound of its own.
//! - **identical readings** (`frozen_reading`): `identical_samples` raw readings in a row
//!   bit-identical (`identical_samples_shared` while other sections are open too: a starved
//!   joint at rest may repeat a quantised reading now and then, never for long) while the
//!   joint is expected to move at `identical_min_speed_deg_s` or more.
//!   A live inclinometer moving shows noise and motion in every sample; this catches a frozen
//!   value even at speeds too slow for the motion check. The arm inclinometer measures the
//!   arm's absolute pitch, so it is expected to change when boom or arm moves.
//!
//! The bound is deliberately low (slowest gear, full load, flow shared): a false trip stops a
//! machine, a missed one lets it drive on a dead sensor, and the bound only has to be beaten
//! by a factor `1 / min_ratio` by a live one.
#![allow(
    clippy::needless_range_loop,
    reason = "per-joint loops over parallel arrays read clearer indexed"
)]

use super::{Fault, Trip, ValveFeedback};
use crate::config::{MachineConfig, ResponseCheckConfig};
use drivers::units::{DEG, MS};

/// Ticks a joint's window can hold: 300 ms at a 5 ms period.
const RING: usize = 64;

/// One joint's recent history while armed.
#[derive(Debug, Clone, Copy)]
struct Window {
    /// Armed since.
    armed_ns: Option<u64>,
    /// Previous evaluation, for the integration step.
    last_ns: u64,
    /// Lower bound of the speed now (rad/s, in the commanded direction; negative while the
    /// joint still moves against it).
    v_lb: f64,
    /// Expected motion accumulated since the delay ended (rad).
    expected: f64,
    /// `(t, q, expected)` per tick since the delay ended, newest at `next - 1`.
    ring: [(u64, f64, f64); RING],
    len: usize,
    next: usize,
}

impl Default for Window {
    fn default() -> Self {
        Self {
            armed_ns: None,
            last_ns: 0,
            v_lb: 0.0,
            expected: 0.0,
            ring: [(0, 0.0, 0.0); RING],
            len: 0,
            next: 0,
        }
    }
}

impl Window {
    fn push(&mut self, t: u64, q: f64) {
        self.ring[self.next] = (t, q, self.expected);
        self.next = (self.next + 1) % RING;
        self.len = (self.len + 1).min(RING);
    }

    /// The newest `k`-th entry (0 = newest).
    fn back(&self, k: usize) -> (u64, f64, f64) {
        self.ring[(self.next + RING - 1 - k) % RING]
    }
}

/// The two checks' state.
#[derive(Debug, Clone, Copy)]
pub struct ResponseCheck {
    arm_above: [f64; 3],
    dead_zone: [f64; 3],
    v_bound: [f64; 3],
    accel: [f64; 3],
    delay_ns: u64,
    judge: f64,
    min_judge: f64,
    timeout_ns: u64,
    min_ratio: f64,
    identical_samples: u32,
    identical_samples_shared: u32,
    identical_speed: f64,
    flow_min: f64,
    w: [Window; 3],
}

impl ResponseCheck {
    /// From `[safety.response]`, the machine's dead zones and speeds, and the flow fraction
    /// above which a valve counts as open (`safety.valve_mismatch_flow`).
    #[must_use]
    pub fn new(r: &ResponseCheckConfig, m: &MachineConfig, flow_min: f64) -> Self {
        let v_max = m.max_speed_rad_s();
        Self {
            arm_above: m.valve_dead_zone.map(|dz| dz + r.arm_margin),
            dead_zone: m.valve_dead_zone,
            v_bound: v_max.map(|v| v * r.speed_fraction),
            accel: r.accel_deg_s2.map(|a| a * DEG),
            delay_ns: u64::from(r.delay_ms) * MS,
            judge: r.judge_motion_deg * DEG,
            min_judge: r.min_judge_deg * DEG,
            timeout_ns: u64::from(r.timeout_ms) * MS,
            min_ratio: r.min_ratio,
            identical_samples: r.identical_samples,
            identical_samples_shared: r.identical_samples_shared,
            identical_speed: r.identical_min_speed_deg_s * DEG,
            flow_min,
            w: [Window::default(); 3],
        }
    }

    /// Forgets every window (operator reset).
    pub fn reset(&mut self) {
        self.w = [Window::default(); 3];
    }

    /// One tick: the estimate `q` and its rate `qd` (with validity), the commands in the last
    /// frames, the valve drivers' reports and the identical-reading runs `[swing, boom, arm]`
    /// of the sensors.
    #[allow(clippy::too_many_arguments)]
    pub fn check(
        &mut self,
        now_ns: u64,
        q: [f64; 3],
        qd: [f64; 3],
        valid: [bool; 3],
        u_sent: [f64; 3],
        fb: &[Option<ValveFeedback>; 3],
        identical: [u32; 3],
    ) -> Option<Trip> {
        let open = |k: usize| u_sent[k].abs() >= self.arm_above[k];
        let mut sole = [false; 3];
        for j in 0..3 {
            sole[j] = (0..3).all(|k| k == j || !open(k));
        }
        for j in 0..3 {
            let u = u_sent[j];
            let flow_agrees = fb[j].is_none_or(|f| {
                !f.flow.is_finite()
                    || (f.flow.abs() >= self.flow_min && f.flow.signum() == u.signum())
            });
            let armed = valid[j] && u.abs() >= self.arm_above[j] && flow_agrees;
            let w = &mut self.w[j];
            if !armed {
                *w = Window::default();
                continue;
            }
            if w.armed_ns.is_none() {
                // Moving against the command: the joint has to stop before it can follow.
                let against = (-qd[j] * u.signum()).clamp(0.0, self.v_bound[j]);
                *w = Window {
                    armed_ns: Some(now_ns),
                    last_ns: now_ns,
                    v_lb: if against.is_finite() { -against } else { 0.0 },
                    ..Window::default()
                };
            }
            let since = w.armed_ns.unwrap_or(now_ns);
            if now_ns.saturating_sub(since) < self.delay_ns {
                w.last_ns = now_ns;
                continue;
            }
            let dt = now_ns.saturating_sub(w.last_ns) as f64 * 1e-9;
            w.last_ns = now_ns;
            let opening =
                ((u.abs() - self.dead_zone[j]) / (1.0 - self.dead_zone[j])).clamp(0.0, 1.0);
            let target = self.v_bound[j] * opening;
            w.v_lb = (w.v_lb + self.accel[j] * dt).min(target);
            w.expected += w.v_lb.max(0.0) * dt;
            w.push(now_ns, q[j]);
            // Sliding window: the shortest recent stretch in which `judge_motion_deg` was
            // expected, else the whole `timeout_ms` if `min_judge_deg` was; so a sensor that
            // freezes mid-motion is judged on samples taken after it froze, within the timeout.
            let step_ns = if w.len > 1 {
                now_ns.saturating_sub(w.back(1).0)
            } else {
                0
            };
            let mut range = (q[j], q[j]);
            let mut verdict = None;
            for k in 1..w.len {
                let (t, qk, ek) = w.back(k);
                if now_ns.saturating_sub(t) > self.timeout_ns {
                    break;
                }
                range = (range.0.min(qk), range.1.max(qk));
                let expected = w.expected - ek;
                // The whole timeout, to within one tick.
                let full = now_ns.saturating_sub(t) + step_ns > self.timeout_ns;
                if expected >= self.judge || (full && expected >= self.min_judge) {
                    verdict = Some((range.1 - range.0, expected));
                    break;
                }
            }
            // With another section open the pump's flow divides by pressure (a lifting boom
            // gets nothing while the arm is open at low pressure): no positive lower bound.
            if let Some((moved, expected)) = verdict.filter(|_| sole[j]) {
                let need = self.min_ratio * expected;
                if !(moved >= need) {
                    return Some(Trip::new(Fault::NoResponse, moved / DEG, need / DEG));
                }
            }
        }
        // Which sensors must change: swing ← swing; boom ← boom; the arm's absolute pitch ←
        // boom or arm.
        let fast = |j: usize| self.w[j].v_lb >= self.identical_speed;
        let expect_change = [fast(0), fast(1), fast(1) || fast(2)];
        let alone = [sole[0], sole[1], sole[1] || sole[2]];
        for s in 0..3 {
            let limit = if alone[s] {
                self.identical_samples
            } else {
                self.identical_samples_shared
            };
            if expect_change[s] && identical[s] >= limit {
                return Some(Trip::new(
                    Fault::FrozenReading,
                    f64::from(identical[s]),
                    f64::from(limit),
                ));
            }
        }
        None
    }
}
