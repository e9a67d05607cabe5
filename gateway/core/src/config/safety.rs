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
    /// Only commands at least this large (|u|, beyond the dead zone) count.
    pub min_command: f64,
    /// For this long (ms) …
    pub timeout_ms: u32,
    /// … the joint must move at least this much (deg), else the check trips.
    pub min_motion_deg: f64,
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
    /// Rejected datagrams (forged, replayed, stale, malformed) within `link_reject_window_ms`
    /// that trip `LinkRejects` (at most 64); 0 only counts them.
    pub link_rejects_to_trip: u32,
    /// Window of the reject count (ms).
    pub link_reject_window_ms: u32,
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
        in_range(
            "safety.response.min_command",
            self.response.min_command,
            0.05,
            1.0,
        )?;
        in_range_u(
            "safety.response.timeout_ms",
            u64::from(self.response.timeout_ms),
            100,
            60_000,
        )?;
        in_range(
            "safety.response.min_motion_deg",
            self.response.min_motion_deg,
            0.01,
            20.0,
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
