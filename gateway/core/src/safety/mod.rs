//! The safety supervisor: the only path from a computed command to the valve frames.
//!
//! Requirements (DESIGN.md "Safety supervisor", research/protocols_and_safety.md §3.2), each
//! with its config value and its test in `gateway/core/tests/safety.rs`:
//!
//! | requirement | check | config |
//! |---|---|---|
//! | sensor liveness per device | newest accepted frame age | `sensors.*_timeout_ms` |
//! | batched arrival (CAN over UDP) | a sensor whose last samples shared one arrival and that is then silent beyond its timeout trips `batched_arrival` instead of `*_sensor_timeout` ([`crate::estimator`], *Batched arrival*) | `sensors.*_timeout_ms`, `transport.tunnel_buffer_timeout_us` (check-config) |
//! | plausibility: FOM / not available / status | per frame ([`crate::estimator`]) | – |
//! | plausibility: range | per frame | `safety.{boom,arm}_pitch_range_deg` |
//! | plausibility: rate vs actuator speed | per frame | `safety.rate_margin`, `jump_noise_deg`, `machine.max_speed_deg_s` |
//! | inter-sensor consistency | roll agreement, encoder speed field vs position | `safety.roll_mismatch_max_deg`, `swing_speed_mismatch_deg_s` |
//! | output/input mismatch (frozen sensor, stalled joint) | motion against the slowest plausible for the open valve, armed just above the dead zone, judged within ≤ 300 ms ([`response`]) | `safety.response.*` |
//! | frozen reading | raw readings bit-identical while the joint is expected to move ([`response`]) | `safety.response.identical_*` |
//! | valve feedback | driver error state; flow against the command | `valve_mismatch_ms`, `valve_mismatch_flow` |
//! | joint limits | every tick | `machine.*_limits_deg` |
//! | Cartesian workspace (FK) | every tick ([`limits`]) | `[workspace]` |
//! | command freshness | age of the command in the frames | `safety.command_max_age_ms` |
//! | loop overrun | late ticks in a window | `safety.overrun_tolerance_ms`, `max_overruns`, `overrun_window_ticks` |
//! | controller output finite and bounded, on time | [`crate::core::Gateway`] | `safety.controller_budget_ms`, `max_controller_failures` |
//! | remote-link loss | heartbeat age of the station supervising the motion: with the link enabled every motion (run, collect, reset; local or remote) is bound to one station at its start, and only that session's datagrams count; no station, no motion ([`crate::core`] `supervising_station`; tests `tests/mode_changes.rs`) | `safety.link_timeout_ms` |
//! | nothing crosses a mode change | a pending goal and the held command are cleared on every change; a mode's first ticks block until its own first command (≤ `command_max_age_ms`, then `command_stale`) | `safety.command_max_age_ms` |
//! | reset path inside the workspace | reset-to-start's nominal path is checked before it starts; a path that leaves the limits after being inside them is rejected ([`reset::ResetToStart::path_violation`]) | `[safety.reset]`, `[workspace]` |
//! | authenticated link anomalies (replayed, stale, future, superseded session, bad body: passed the tag) | count in a window | `safety.link_rejects_to_trip`, `link_reject_window_ms` |
//! | unauthenticated link junk (bad tag, malformed, wrong version): counted and dropped, never tripped on by count | rate sustained (`LinkFlood`) | `safety.link_flood_rate_per_s`, `link_flood_sustain_s` |
//! | link drop records bounded under a flood | one record per reason per second, with its count ([`crate::core::DROP_RECORD_INTERVAL_NS`]) | – |
//! | sensor liveness independent of the wall clock | monotonic time; a kernel stamp only within ¼ of the shortest sensor timeout before the handling time ([`crate::clock::Clock::mono_from_unix`]) | – |
//! | link age judged on the live wall clock | [`crate::clock::Clock::unix_now_ns`] | `link.max_age_ms`, `max_future_ms` |
//! | MCAP log stopped (write error, disk full, free-space guard): `LogFailure`, trips to the safe state and re-trips after a reset while logging is down (no motion without a record); non-zero exit of `gateway run` | writer state each tick | `logging.min_free_mb` |
//! | bus-off, interface down | transport event: an error frame, the netlink state, or a send or receive failing with ENETDOWN / ENODEV / ENXIO (latched as `bus_off`; HIL: `vcan_tests/tests/fault_matrix.rs`) | – |
//! | latched faults survive a restart | the latched set and the run status in the state file ([`crate::persist`], written atomically with `fsync` on every change); at start a run that did not end cleanly restores `unclean_shutdown`, an unreadable or corrupt file `state_file`, and the core comes up `Faulted` with them (`GatewayOptions::restored_faults`); a failed write trips `state_file`; `[task] file` starts only after a clean exit with nothing latched (tests: `tests/restart.rs`, `gateway/tests/restart.rs`) | `safety.state_file` |
//! | no second node commanding in our name | any frame on a command PGN (valve command, TSC1, payload) with our source address trips `foreign_commander` (the kernel filter passes them; the socket never receives its own frames) | `bus.gateway_address` |
//! | output saturation and rate limit | [`OutputFilter`] | `safety.u_max`, `u_rate_max_per_s` |
//!
//! Any trip latches in [`Latch`]; the gateway then commands the safe state within the same tick
//! (every section Block with zero flow, TSC1 released with override off
//! `safety.tsc1_release_frames` times, then no TSC1). Nothing clears a latched fault except an
//! operator reset, and a reset only starts reset-to-start ([`reset`]); motion under the
//! controller needs a further run request. Not even a restart clears one: the shell persists
//! the latched set and restores it at start ([`crate::persist`]).
#![allow(
    clippy::neg_cmp_op_on_partial_ord,
    reason = "`!(x <= limit)` is the NaN-safe form: NaN fails the check"
)]
#![allow(
    clippy::needless_range_loop,
    reason = "per-joint loops over parallel arrays read clearer indexed"
)]

pub mod reset;
pub mod response;

use crate::config::limits;
pub use crate::fault::{Fault, FaultSet};

use crate::config::{GatewayConfig, SafetyConfig};
use crate::estimator::{Estimate, SensorSnapshot};
use drivers::units::{DEG, MS};

/// A check that failed: which, the measured value and the threshold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trip {
    /// The check.
    pub fault: Fault,
    /// Measured value.
    pub value: f64,
    /// Threshold.
    pub limit: f64,
}

impl Trip {
    /// A trip.
    #[must_use]
    pub const fn new(fault: Fault, value: f64, limit: f64) -> Self {
        Self {
            fault,
            value,
            limit,
        }
    }
}

/// Latched faults.
#[derive(Debug, Clone, Copy, Default)]
pub struct Latch {
    faults: FaultSet,
    first: Option<(u64, Trip)>,
}

impl Latch {
    /// Latches `trip`; returns `true` if that fault was not latched yet (log it).
    pub fn trip(&mut self, now_ns: u64, trip: Trip) -> bool {
        let new = !self.faults.contains(trip.fault);
        if new {
            self.faults.insert(trip.fault);
            if self.first.is_none() {
                self.first = Some((now_ns, trip));
            }
        }
        new
    }

    /// The latched set.
    #[must_use]
    pub const fn faults(&self) -> FaultSet {
        self.faults
    }

    /// The first trip since the last reset, with its time.
    #[must_use]
    pub const fn first(&self) -> Option<(u64, Trip)> {
        self.first
    }

    /// Operator reset.
    pub fn clear(&mut self) {
        self.faults.clear();
        self.first = None;
    }
}

/// Saturation and rate limit of the valve commands, and the finite check.
#[derive(Debug, Clone, Copy)]
pub struct OutputFilter {
    u_max: [f64; 3],
    step_max: [f64; 3],
}

impl OutputFilter {
    /// From `[safety]` and the period.
    #[must_use]
    pub fn new(s: &SafetyConfig, period_s: f64) -> Self {
        Self {
            u_max: s.u_max,
            step_max: s.u_rate_max_per_s.map(|r| r * period_s),
        }
    }

    /// Filters `raw` given the previous output `prev`; returns the output and whether any
    /// channel was limited. A non-finite channel yields 0 (callers reject non-finite commands
    /// before this; the filter never passes NaN whatever it is given).
    #[must_use]
    pub fn apply(&self, raw: [f64; 3], prev: [f64; 3]) -> ([f64; 3], bool) {
        let mut out = [0.0; 3];
        let mut limited = false;
        for j in 0..3 {
            let r = if raw[j].is_finite() { raw[j] } else { 0.0 };
            let p = if prev[j].is_finite() { prev[j] } else { 0.0 };
            let sat = r.clamp(-self.u_max[j], self.u_max[j]);
            let v = sat.clamp(p - self.step_max[j], p + self.step_max[j]);
            // A NaN input compares unequal: it counts as limited.
            limited |= v != raw[j];
            out[j] = v;
        }
        (out, limited)
    }
}

/// The periodic checks and their state.
#[derive(Debug, Clone)]
pub struct Supervisor {
    limits: limits::Limits,
    timeouts_ns: [u64; 5],
    roll_max: f64,
    swing_speed_max: f64,
    period_ns: u64,
    overrun_tol_ns: u64,
    overrun_mask: u64,
    max_overruns: u32,
    overrun_bits: u64,
    last_tick_ns: Option<u64>,
    response: response::ResponseCheck,
    valve_mismatch_ns: u64,
    valve_mismatch_flow: f64,
    valve_mismatch_since: [Option<u64>; 3],
    link_timeout_ns: u64,
    rejects_to_trip: u32,
    reject_window_ns: u64,
    rejects: [u64; 64],
    reject_next: usize,
    flood: FloodMeter,
    bus_off: bool,
    overruns_total: u64,
    started_ns: Option<u64>,
}

/// Valve driver feedback for one section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValveFeedback {
    /// Time of the report.
    pub t_ns: u64,
    /// Signed flow fraction the driver reports (+ extend), NaN if not available.
    pub flow: f64,
    /// The driver reports its error state.
    pub error: bool,
}

impl Supervisor {
    /// From the config.
    #[must_use]
    pub fn new(cfg: &GatewayConfig) -> Self {
        let s = &cfg.safety;
        let sn = &cfg.sensors;
        let w = s.overrun_window_ticks.min(64);
        Self {
            limits: limits::Limits::new(&cfg.machine, &cfg.workspace, &cfg.kinematics),
            timeouts_ns: [
                sn.swing_timeout_ms,
                sn.boom_timeout_ms,
                sn.arm_timeout_ms,
                sn.engine_timeout_ms,
                sn.valve_feedback_timeout_ms,
            ]
            .map(|ms| u64::from(ms) * MS),
            roll_max: s.roll_mismatch_max_deg * DEG,
            swing_speed_max: s.swing_speed_mismatch_deg_s * DEG,
            period_ns: cfg.period_ns(),
            overrun_tol_ns: u64::from(s.overrun_tolerance_ms) * MS,
            overrun_mask: if w >= 64 { u64::MAX } else { (1u64 << w) - 1 },
            max_overruns: s.max_overruns,
            overrun_bits: 0,
            last_tick_ns: None,
            response: response::ResponseCheck::new(
                &s.response,
                &cfg.machine,
                s.valve_mismatch_flow,
            ),
            valve_mismatch_ns: u64::from(s.valve_mismatch_ms) * MS,
            valve_mismatch_flow: s.valve_mismatch_flow,
            valve_mismatch_since: [None; 3],
            link_timeout_ns: u64::from(s.link_timeout_ms) * MS,
            rejects_to_trip: s.link_rejects_to_trip.min(64),
            reject_window_ns: u64::from(s.link_reject_window_ms) * MS,
            rejects: [0; 64],
            reject_next: 0,
            flood: FloodMeter::new(s.link_flood_rate_per_s, s.link_flood_sustain_s),
            bus_off: false,
            overruns_total: 0,
            started_ns: None,
        }
    }

    /// The hard limits.
    #[must_use]
    pub const fn limits(&self) -> &limits::Limits {
        &self.limits
    }

    /// Overruns since start.
    #[must_use]
    pub const fn overruns(&self) -> u64 {
        self.overruns_total
    }

    /// `true` while the bus is off (until the transport reports a restart).
    #[must_use]
    pub const fn bus_off(&self) -> bool {
        self.bus_off
    }

    /// Records a bus-off or a restart. Returns the trip for a bus-off.
    pub fn bus_state(&mut self, off: bool) -> Option<Trip> {
        self.bus_off = off;
        off.then(|| Trip::new(Fault::BusOff, 1.0, 0.0))
    }

    fn push_overrun(&mut self, late: bool) -> Option<Trip> {
        self.overrun_bits = (self.overrun_bits << 1) | u64::from(late);
        if late {
            self.overruns_total += 1;
        }
        let n = (self.overrun_bits & self.overrun_mask).count_ones();
        (n >= self.max_overruns).then(|| {
            Trip::new(
                Fault::LoopOverrun,
                f64::from(n),
                f64::from(self.max_overruns),
            )
        })
    }

    /// Start of a tick at `now_ns`: a tick later than period + tolerance after the previous one
    /// is an overrun.
    pub fn tick_started(&mut self, now_ns: u64) -> Option<Trip> {
        self.started_ns.get_or_insert(now_ns);
        let late = self
            .last_tick_ns
            .is_some_and(|last| now_ns.saturating_sub(last) > self.period_ns + self.overrun_tol_ns);
        self.last_tick_ns = Some(now_ns);
        self.push_overrun(late)
    }

    /// The tick's own computation took `compute_ns`: longer than a period is an overrun too.
    pub fn tick_finished(&mut self, compute_ns: u64) -> Option<Trip> {
        if compute_ns > self.period_ns {
            // Mark the current tick's bit instead of shifting a new one in.
            self.overrun_bits |= 1;
            self.overruns_total += 1;
            let n = (self.overrun_bits & self.overrun_mask).count_ones();
            return (n >= self.max_overruns).then(|| {
                Trip::new(
                    Fault::LoopOverrun,
                    f64::from(n),
                    f64::from(self.max_overruns),
                )
            });
        }
        None
    }

    /// The shell missed `n` ticks (its interval fell behind): each one is an overrun.
    pub fn missed_ticks(&mut self, n: u32) -> Option<Trip> {
        let mut trip = None;
        for _ in 0..n.min(64) {
            trip = trip.or(self.push_overrun(true));
        }
        trip
    }

    /// Liveness of every device. A device is checked once it has been heard from; before
    /// that, modes that move refuse to start (see `Gateway`).
    #[must_use]
    pub fn liveness(
        &self,
        now_ns: u64,
        est: &SensorSnapshot,
        valve_t_ns: [Option<u64>; 3],
    ) -> Option<Trip> {
        let s = est.last_sample_ns;
        let faults = [
            Fault::SwingSensorTimeout,
            Fault::BoomSensorTimeout,
            Fault::ArmSensorTimeout,
        ];
        for j in 0..3 {
            if let Some(t) = s[j] {
                let age = now_ns.saturating_sub(t);
                if age > self.timeouts_ns[j] {
                    // Its last samples came several to one arrival: a tunnel batching longer
                    // than the timeout, named as such (the estimator's *Batched arrival*).
                    let fault = if est.batched[j] > 1 {
                        Fault::BatchedArrival
                    } else {
                        faults[j]
                    };
                    return Some(Trip::new(
                        fault,
                        age as f64 * 1e-6,
                        self.timeouts_ns[j] as f64 * 1e-6,
                    ));
                }
            }
        }
        if let Some(t) = est.engine_time_ns {
            let age = now_ns.saturating_sub(t);
            if age > self.timeouts_ns[3] {
                return Some(Trip::new(
                    Fault::EngineTimeout,
                    age as f64 * 1e-6,
                    self.timeouts_ns[3] as f64 * 1e-6,
                ));
            }
        }
        for t in valve_t_ns.iter().flatten() {
            let age = now_ns.saturating_sub(*t);
            if age > self.timeouts_ns[4] {
                return Some(Trip::new(
                    Fault::ValveFeedbackTimeout,
                    age as f64 * 1e-6,
                    self.timeouts_ns[4] as f64 * 1e-6,
                ));
            }
        }
        None
    }

    /// `true` when every device has been heard from recently: required to start moving.
    #[must_use]
    pub fn all_alive(
        &self,
        now_ns: u64,
        est: &SensorSnapshot,
        valve_t_ns: [Option<u64>; 3],
    ) -> bool {
        let s = est.last_sample_ns;
        let fresh = |t: Option<u64>, to: u64| t.is_some_and(|t| now_ns.saturating_sub(t) <= to);
        (0..3).all(|j| fresh(s[j], self.timeouts_ns[j]))
            && fresh(est.engine_time_ns, self.timeouts_ns[3])
            && valve_t_ns.iter().all(|t| fresh(*t, self.timeouts_ns[4]))
            && !self.bus_off
    }

    /// Inter-sensor consistency.
    #[must_use]
    pub fn consistency(&self, est: &SensorSnapshot, e: &Estimate) -> Option<Trip> {
        if let Some((rb, ra)) = est.rolls {
            let d = (rb - ra).abs();
            if !(d <= self.roll_max) {
                return Some(Trip::new(Fault::RollMismatch, d / DEG, self.roll_max / DEG));
            }
        }
        if e.valid[0] {
            let d = (est.swing_speed_field - e.qd[0]).abs();
            if !(d <= self.swing_speed_max) {
                return Some(Trip::new(
                    Fault::SwingSpeedMismatch,
                    d / DEG,
                    self.swing_speed_max / DEG,
                ));
            }
        }
        None
    }

    /// Joint limits and workspace on the estimate (only valid joints can be judged; invalid
    /// ones are the liveness check's business).
    #[must_use]
    pub fn geometry(&self, e: &Estimate) -> Option<Trip> {
        if !(e.valid[1] && e.valid[2]) {
            return None;
        }
        let q = [if e.valid[0] { e.q[0] } else { 0.0 }, e.q[1], e.q[2]];
        let mut lim = self.limits.joints;
        if !e.valid[0] {
            lim.swing = None;
        }
        if let Some(v) = lim.violation(q) {
            return Some(Trip::new(Fault::JointLimit, v.excess, 0.0));
        }
        self.limits
            .workspace
            .violation(q)
            .map(|v| Trip::new(Fault::Workspace, v.excess, 0.0))
    }

    /// Plausibility of command, valve flow and joint motion ([`response`]): `no_response`
    /// when a joint moves less than the slowest plausible motion for its open valve,
    /// `frozen_reading` when a sensor repeats a bit-identical reading while its joint is
    /// expected to move.
    pub fn response(
        &mut self,
        now_ns: u64,
        e: &Estimate,
        u_sent: [f64; 3],
        fb: &[Option<ValveFeedback>; 3],
        identical: [u32; 3],
    ) -> Option<Trip> {
        self.response
            .check(now_ns, e.q, e.qd, e.valid, u_sent, fb, identical)
    }

    /// Valve driver feedback against the command sent: an error state trips at once; a flow
    /// above `valve_mismatch_flow` in a direction the command does not ask for (including any
    /// flow while blocked) for `valve_mismatch_ms` trips.
    pub fn valve_feedback(
        &mut self,
        now_ns: u64,
        fb: &[Option<ValveFeedback>; 3],
        u_sent: [f64; 3],
    ) -> Option<Trip> {
        for j in 0..3 {
            let Some(f) = fb[j] else {
                continue;
            };
            if f.error {
                return Some(Trip::new(Fault::ValveMismatch, j as f64, 0.0));
            }
            let contradicts = f.flow.is_finite()
                && f.flow.abs() > self.valve_mismatch_flow
                && (u_sent[j] == 0.0 || f.flow.signum() != u_sent[j].signum());
            if contradicts {
                let since = *self.valve_mismatch_since[j].get_or_insert(now_ns);
                if now_ns.saturating_sub(since) >= self.valve_mismatch_ns {
                    return Some(Trip::new(
                        Fault::ValveMismatch,
                        f.flow,
                        self.valve_mismatch_flow,
                    ));
                }
            } else {
                self.valve_mismatch_since[j] = None;
            }
        }
        None
    }

    /// Heartbeat age while the link is in charge. `last_rx_ns`: the last authenticated
    /// datagram, `None` if there was none (silence counts from the first tick).
    #[must_use]
    pub fn link(&self, now_ns: u64, last_rx_ns: Option<u64>) -> Option<Trip> {
        let since = last_rx_ns.or(self.started_ns).unwrap_or(now_ns);
        let age = now_ns.saturating_sub(since);
        (age > self.link_timeout_ns).then(|| {
            Trip::new(
                Fault::LinkLoss,
                age as f64 * 1e-6,
                self.link_timeout_ns as f64 * 1e-6,
            )
        })
    }

    /// A rejected datagram at `now_ns`. `authenticated`: it passed the tag under our key
    /// (replayed, stale, from the future, from a superseded session, malformed inside): an
    /// anomaly only a key holder or a replayer of our own traffic can cause, counted against
    /// `link_rejects_to_trip` in `link_reject_window_ms` (`LinkRejects`). Anything else is
    /// a stranger's junk, which anyone on the network can send: it never trips by count,
    /// only by a sustained rate (`LinkFlood`).
    pub fn link_reject(&mut self, now_ns: u64, authenticated: bool) -> Option<Trip> {
        if !authenticated {
            return self.flood.junk(now_ns);
        }
        if self.rejects_to_trip == 0 {
            return None;
        }
        self.rejects[self.reject_next] = now_ns;
        self.reject_next = (self.reject_next + 1) % 64;
        let recent = self
            .rejects
            .iter()
            .filter(|&&t| t != 0 && now_ns.saturating_sub(t) <= self.reject_window_ns)
            .count() as u32;
        (recent >= self.rejects_to_trip).then(|| {
            Trip::new(
                Fault::LinkRejects,
                f64::from(recent),
                f64::from(self.rejects_to_trip),
            )
        })
    }

    /// Operator reset: clears the stateful checks' timers (not the bus-off state, which only
    /// the transport clears).
    pub fn reset(&mut self) {
        self.overrun_bits = 0;
        self.response.reset();
        self.valve_mismatch_since = [None; 3];
        self.rejects = [0; 64];
        self.flood.reset();
    }
}

/// Unauthenticated datagrams per whole second (on the monotonic clock); a trip when more than
/// `rate` arrive in each of `sustain` consecutive seconds. Fixed-size state, no allocation.
#[derive(Debug, Clone, Copy)]
struct FloodMeter {
    rate: u32,
    sustain: u32,
    /// The current second (`now / 1 s`) and its count.
    second: u64,
    count: u32,
    /// Consecutive whole seconds above the rate that ended just before `second`.
    streak: u32,
}

impl FloodMeter {
    const fn new(rate: u32, sustain: u32) -> Self {
        Self {
            rate,
            sustain: if sustain == 0 { 1 } else { sustain },
            second: 0,
            count: 0,
            streak: 0,
        }
    }

    fn junk(&mut self, now_ns: u64) -> Option<Trip> {
        if self.rate == 0 {
            return None;
        }
        let s = now_ns / 1_000_000_000;
        if s != self.second {
            self.streak = if self.count > self.rate && s == self.second + 1 {
                self.streak.saturating_add(1)
            } else {
                0
            };
            self.second = s;
            self.count = 0;
        }
        self.count = self.count.saturating_add(1);
        (self.count > self.rate && self.streak + 1 >= self.sustain).then(|| {
            Trip::new(
                Fault::LinkFlood,
                f64::from(self.count),
                f64::from(self.rate),
            )
        })
    }

    const fn reset(&mut self) {
        self.count = 0;
        self.streak = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filter_saturates_rate_limits_and_never_passes_nan() {
        let f = OutputFilter {
            u_max: [0.8, 1.0, 1.0],
            step_max: [0.1, 0.1, 1.0],
        };
        let (u, lim) = f.apply([1.0, -1.0, 0.5], [0.75, 0.0, 0.0]);
        assert_eq!(u, [0.8, -0.1, 0.5]);
        assert!(lim);
        let (u, lim) = f.apply([f64::NAN, f64::INFINITY, 0.2], [0.0, 0.0, 0.2]);
        assert_eq!(u, [0.0, 0.0, 0.2]);
        assert!(lim);
        assert_eq!(
            f.apply([0.05, 0.0, 0.0], [0.0; 3]),
            ([0.05, 0.0, 0.0], false)
        );
    }

    #[test]
    fn latch_keeps_the_first_trip_until_cleared() {
        let mut l = Latch::default();
        assert!(l.trip(5, Trip::new(Fault::BusOff, 1.0, 0.0)));
        assert!(!l.trip(6, Trip::new(Fault::BusOff, 1.0, 0.0)));
        assert!(l.trip(7, Trip::new(Fault::LinkLoss, 600.0, 500.0)));
        assert_eq!(l.first().unwrap().1.fault, Fault::BusOff);
        assert_eq!(l.faults().iter().count(), 2);
        l.clear();
        assert!(l.faults().is_empty() && l.first().is_none());
    }
}
