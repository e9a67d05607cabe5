//! `[safety]`: one threshold per supervisor requirement (DESIGN.md "Safety supervisor",
//! research/protocols_and_safety.md §3.2), and `[safety.reset]` for reset-to-start.

use serde::Deserialize;

use super::machine::{Gear, MachineConfig};
use super::{in_range, in_range_u, interval};
use crate::error::ConfigError;

/// "Commanded but not moving": a valve held open for long without the joint moving means a
/// stuck sensor, a broken hose or a jammed spool (ISO 15817's output/input mismatch).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResponseCheckConfig {
    /// Armed while |u| exceeds the valve's dead zone (`machine.valve_dead_zone`) by this, and
    /// the valve's estimated flow (when it reports one) agrees in direction.
    pub arm_margin: f64,
    /// Valve, pump and pressure build-up after arming: no motion is expected before (ms).
    pub delay_ms: u32,
    /// The slowest plausible joint speed, as a fraction of `machine.max_speed_deg_s` times the
    /// opening beyond the dead zone (low gear, full load, flow shared between sections).
    pub speed_fraction: f64,
    /// The expected speed builds up no faster than this per joint (deg/s²): the house's inertia.
    pub accel_deg_s2: [f64; 3],
    /// A window is judged once this much motion is expected (deg) …
    pub judge_motion_deg: f64,
    /// … or at the latest this long after it opened (ms), if at least `min_judge_deg` is
    /// expected by then (less cannot be told from sensor noise: left to the reading check).
    pub timeout_ms: u32,
    /// See `timeout_ms` (deg).
    pub min_judge_deg: f64,
    /// The joint must have moved (range of the estimate in the window) at least this fraction
    /// of the expected motion, else `no_response`.
    pub min_ratio: f64,
    /// Raw readings bit-identical this many samples in a row …
    pub identical_samples: u32,
    /// The same run while other sections are open too (the joint may be starved of flow).
    pub identical_samples_shared: u32,
    /// … while the sensor's joint is expected to move at least this fast (deg/s): `frozen_reading`.
    pub identical_min_speed_deg_s: f64,
}

/// `[safety.reset]`: how reset-to-start drives back to the start pose.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResetConfig {
    /// Speed limit per joint on the way back (deg/s).
    pub max_speed_deg_s: [f64; 3],
    /// Position loop gain: speed reference = gain × error, limited (1/s).
    pub position_gain_per_s: f64,
    /// Speed loop gain: valve command per unit speed error (per deg/s).
    pub speed_gain: f64,
    /// Speed loop integral gain: valve command per deg of integrated speed error.
    pub speed_integral_gain: f64,
    /// Largest valve command reset-to-start uses.
    pub u_max: f64,
    /// Engine gear during reset-to-start.
    pub gear: Gear,
    /// At the start pose means every joint within this (deg) …
    pub tolerance_deg: f64,
    /// … and slower than this (deg/s) …
    pub settle_speed_deg_s: f64,
    /// … for this long (ms).
    pub settle_ms: u32,
    /// Give up (latch `ResetTimeout`) if the start pose is not reached in this time (s).
    pub timeout_s: f64,
    /// While outside the limits, the workspace excess may exceed its smallest value so far by
    /// at most this (m) before the reset itself trips: room for a load sagging while the
    /// pump pressure builds, not for driving deeper in.
    pub max_violation_growth_m: f64,
    /// The same for joint-limit excess (deg).
    pub max_violation_growth_deg: f64,
}

/// `[safety]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Plausible boom inclinometer pitch `[min, max]` (deg, as the sensor reads it); outside
    /// is a sensor fault (a value the mounted sensor cannot show).
    pub boom_pitch_range_deg: [f64; 2],
    /// Plausible arm inclinometer pitch `[min, max]` (deg).
    pub arm_pitch_range_deg: [f64; 2],
    /// Rate plausibility: a sample-to-sample change may be at most
    /// `rate_margin × max_speed × Δt + jump_noise_deg`.
    pub rate_margin: f64,
    /// Noise allowance of the rate check (deg).
    pub jump_noise_deg: f64,
    /// Inter-sensor consistency: the boom and arm inclinometers sit on the same vertical plane,
    /// so their roll readings may differ by at most this (deg).
    pub roll_mismatch_max_deg: f64,
    /// Inter-sensor consistency: the swing encoder's own speed field may differ from the
    /// derivative of its position by at most this (deg/s).
    pub swing_speed_mismatch_deg_s: f64,
    /// The commanded-but-not-moving check.
    pub response: ResponseCheckConfig,
    /// Valve driver feedback: an estimated-flow state that contradicts the command for longer
    /// than this trips (ms).
    pub valve_mismatch_ms: u32,
    /// Reported flow fraction above which a valve counts as moving (the driver estimates flow
    /// from the spool, which decays to zero after a block rather than stepping to it).
    pub valve_mismatch_flow: f64,
    /// Command freshness: the valve frames may carry a controller command at most this old
    /// (ms); a failed controller tick holds the last good one until then.
    pub command_max_age_ms: u32,
    /// A tick later than `period + overrun_tolerance_ms` after the previous one is an overrun.
    pub overrun_tolerance_ms: u32,
    /// This many overruns …
    pub max_overruns: u32,
    /// … within this many ticks (at most 64) trip `LoopOverrun`.
    pub overrun_window_ticks: u32,
    /// The controller's compute budget per tick (ms); a slower step is a controller failure.
    pub controller_budget_ms: f64,
    /// Consecutive controller failures (error, non-finite, out of range, over budget) that
    /// trip `ControllerFault`. 1 trips on the first.
    pub max_controller_failures: u32,
    /// Supervisory-link heartbeat timeout (ms) while anything moves under the link's control.
    pub link_timeout_ms: u32,
    /// Authenticated anomalies (datagrams that passed the tag under our key but were
    /// replayed, stale, from the future, from a superseded session or malformed inside)
    /// within `link_reject_window_ms` that trip `LinkRejects` (at most 64); 0 only counts
    /// them. Unauthenticated junk never counts here: anyone can send it.
    pub link_rejects_to_trip: u32,
    /// Window of the authenticated-anomaly count (ms).
    pub link_reject_window_ms: u32,
    /// Unauthenticated junk (bad tag, malformed, wrong version or suite) is dropped and
    /// counted; more than this many in each of `link_flood_sustain_s` consecutive seconds
    /// trips `LinkFlood` (datagrams per second; 0: never trips, only counts).
    pub link_flood_rate_per_s: u32,
    /// Consecutive seconds above `link_flood_rate_per_s` that trip `LinkFlood` (s).
    pub link_flood_sustain_s: u32,
    /// Output saturation per valve `[swing, boom, arm]` (fraction of full flow).
    pub u_max: [f64; 3],
    /// Output rate limit per valve (full strokes per s).
    pub u_rate_max_per_s: [f64; 3],
    /// TSC1 release frames (override off) sent on entering the safe state before TSC1 stops.
    pub tsc1_release_frames: u32,
    /// Reset-to-start.
    pub reset: ResetConfig,
    /// Where the latched faults and the run status (running / ended cleanly) are persisted,
    /// so a restart after a crash or with faults latched comes up `Faulted`
    /// ([`crate::persist`]). Relative to the config file's directory, or absolute; default
    /// `<logging.dir>/safety-state.json`. The directory must be writable by the gateway.
    #[serde(default)]
    pub state_file: Option<String>,
}

impl SafetyConfig {
    pub(crate) fn validate(&self, m: &MachineConfig) -> Result<(), ConfigError> {
        interval(
            "safety.boom_pitch_range_deg",
            self.boom_pitch_range_deg,
            -250.0,
            252.0,
        )?;
        interval(
            "safety.arm_pitch_range_deg",
            self.arm_pitch_range_deg,
            -250.0,
            252.0,
        )?;
        in_range("safety.rate_margin", self.rate_margin, 1.0, 10.0)?;
        in_range("safety.jump_noise_deg", self.jump_noise_deg, 0.0, 10.0)?;
        in_range(
            "safety.roll_mismatch_max_deg",
            self.roll_mismatch_max_deg,
            0.1,
            90.0,
        )?;
        in_range(
            "safety.swing_speed_mismatch_deg_s",
            self.swing_speed_mismatch_deg_s,
            0.1,
            100.0,
        )?;
        let r = &self.response;
        in_range("safety.response.arm_margin", r.arm_margin, 0.0, 0.5)?;
        in_range_u("safety.response.delay_ms", u64::from(r.delay_ms), 0, 2_000)?;
        in_range(
            "safety.response.speed_fraction",
            r.speed_fraction,
            0.01,
            1.0,
        )?;
        for (i, a) in r.accel_deg_s2.iter().enumerate() {
            in_range(
                [
                    "safety.response.accel_deg_s2[0]",
                    "safety.response.accel_deg_s2[1]",
                    "safety.response.accel_deg_s2[2]",
                ][i],
                *a,
                0.1,
                10_000.0,
            )?;
        }
        in_range(
            "safety.response.judge_motion_deg",
            r.judge_motion_deg,
            0.05,
            20.0,
        )?;
        // The bound: a frozen sensor is caught within 300 ms of its joint being
        // expected to move.
        in_range_u(
            "safety.response.timeout_ms",
            u64::from(r.timeout_ms),
            20,
            300,
        )?;
        in_range(
            "safety.response.min_judge_deg",
            r.min_judge_deg,
            0.01,
            r.judge_motion_deg,
        )?;
        in_range("safety.response.min_ratio", r.min_ratio, 0.01, 1.0)?;
        in_range_u(
            "safety.response.identical_samples",
            u64::from(r.identical_samples),
            2,
            1_000,
        )?;
        in_range_u(
            "safety.response.identical_samples_shared",
            u64::from(r.identical_samples_shared),
            u64::from(r.identical_samples),
            1_000,
        )?;
        in_range(
            "safety.response.identical_min_speed_deg_s",
            r.identical_min_speed_deg_s,
            0.01,
            1_000.0,
        )?;
        in_range_u(
            "safety.valve_mismatch_ms",
            u64::from(self.valve_mismatch_ms),
            50,
            10_000,
        )?;
        in_range(
            "safety.valve_mismatch_flow",
            self.valve_mismatch_flow,
            0.0,
            1.0,
        )?;
        in_range_u(
            "safety.command_max_age_ms",
            u64::from(self.command_max_age_ms),
            5,
            1000,
        )?;
        in_range_u(
            "safety.overrun_tolerance_ms",
            u64::from(self.overrun_tolerance_ms),
            1,
            1000,
        )?;
        in_range_u(
            "safety.overrun_window_ticks",
            u64::from(self.overrun_window_ticks),
            1,
            64,
        )?;
        in_range_u(
            "safety.max_overruns",
            u64::from(self.max_overruns),
            1,
            u64::from(self.overrun_window_ticks),
        )?;
        in_range(
            "safety.controller_budget_ms",
            self.controller_budget_ms,
            0.01,
            f64::from(m.period_ms),
        )?;
        in_range_u(
            "safety.max_controller_failures",
            u64::from(self.max_controller_failures),
            1,
            100,
        )?;
        in_range_u(
            "safety.link_timeout_ms",
            u64::from(self.link_timeout_ms),
            20,
            60_000,
        )?;
        in_range_u(
            "safety.link_rejects_to_trip",
            u64::from(self.link_rejects_to_trip),
            0,
            64,
        )?;
        in_range_u(
            "safety.link_reject_window_ms",
            u64::from(self.link_reject_window_ms),
            10,
            600_000,
        )?;
        in_range_u(
            "safety.link_flood_rate_per_s",
            u64::from(self.link_flood_rate_per_s),
            0,
            10_000_000,
        )?;
        in_range_u(
            "safety.link_flood_sustain_s",
            u64::from(self.link_flood_sustain_s),
            1,
            60,
        )?;
        for i in 0..3 {
            in_range(&format!("safety.u_max[{i}]"), self.u_max[i], 0.0, 1.0)?;
            in_range(
                &format!("safety.u_rate_max_per_s[{i}]"),
                self.u_rate_max_per_s[i],
                0.1,
                1000.0,
            )?;
        }
        in_range_u(
            "safety.tsc1_release_frames",
            u64::from(self.tsc1_release_frames),
            1,
            100,
        )?;
        if let Some(f) = &self.state_file {
            if f.trim().is_empty() {
                return Err(ConfigError::field(
                    "safety.state_file",
                    "\"\"",
                    "must name a file (or leave it out for <logging.dir>/safety-state.json)",
                ));
            }
            if f.ends_with('/') || f.ends_with("/.") || f.ends_with("/..") || f == "." || f == ".."
            {
                return Err(ConfigError::field(
                    "safety.state_file",
                    format!("{f:?}"),
                    "names a directory, not a file",
                ));
            }
        }
        let r = &self.reset;
        for i in 0..3 {
            in_range(
                &format!("safety.reset.max_speed_deg_s[{i}]"),
                r.max_speed_deg_s[i],
                0.1,
                m.max_speed_deg_s[i],
            )?;
        }
        in_range(
            "safety.reset.position_gain_per_s",
            r.position_gain_per_s,
            0.01,
            50.0,
        )?;
        in_range("safety.reset.speed_gain", r.speed_gain, 0.0, 1.0)?;
        in_range(
            "safety.reset.speed_integral_gain",
            r.speed_integral_gain,
            0.0,
            1.0,
        )?;
        in_range("safety.reset.u_max", r.u_max, 0.05, 1.0)?;
        in_range("safety.reset.tolerance_deg", r.tolerance_deg, 0.01, 10.0)?;
        in_range(
            "safety.reset.settle_speed_deg_s",
            r.settle_speed_deg_s,
            0.01,
            10.0,
        )?;
        in_range_u("safety.reset.settle_ms", u64::from(r.settle_ms), 0, 10_000)?;
        in_range("safety.reset.timeout_s", r.timeout_s, 1.0, 3600.0)?;
        in_range(
            "safety.reset.max_violation_growth_m",
            r.max_violation_growth_m,
            0.0,
            1.0,
        )?;
        in_range(
            "safety.reset.max_violation_growth_deg",
            r.max_violation_growth_deg,
            0.0,
            10.0,
        )
    }
}
