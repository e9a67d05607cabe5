//! The `[controller]` configuration table: serde structs with `deny_unknown_fields`, validated
//! right after parsing by [`ControllerConfig::validate`]. Errors name the field path
//! (`controller.nmpc.step_size`), the value and the rule. Range checks are written as positive
//! containment so NaN fails them.
//!
//! ```toml
//! [controller]
//! mode = "nmpc"                    # or "pid"
//! period_ms = 20
//! simd = "auto"                    # "avx512" | "avx2" | "portable"
//!
//! [controller.model]
//! weights_path = "models/ssmp.safetensors"   # relative to the config file's directory
//! metadata_path = "models/ssmp.json"
//! history_len = 20                 # h
//! horizon = 10                     # N
//! hidden = 128                     # j
//!
//! [controller.gears]               # optional; these are the defaults
//! rpm = [1150.0, 1450.0, 1750.0]   # low, medium, high
//! cooldown_ms = 1000
//! initial = "low"
//!
//! [controller.nmpc]
//! step_size = 0.5                  # eta_U
//! error_threshold_rad = 0.05       # e of eq. 12
//! position_weight = [1.0, 1.0, 1.0]            # a, per joint
//! velocity_weight = [0.01, 0.01, 0.01]         # b, per joint (rad/s)^-2
//! engine_weight_per_krpm2 = 0.001              # c, on (rpm / 1000)^2
//! max_iterations = 30              # optional from here on
//! tolerance = 0.0                  # stop when the largest valve step is <= this
//! output = "mean"                  # or "first"
//! warm_start = false
//! gear_search = "after_gd"         # or "per_gear"
//! gear_switch_margin = 0.0
//! valve_min = [-1.0, -1.0, -1.0]
//! valve_max = [1.0, 1.0, 1.0]
//!
//! [controller.online]
//! learning_rate = 0.01
//! enabled = true                   # optional from here on
//! bias_learning_rate = 0.01        # defaults to learning_rate
//! hidden = 64
//! loops_per_tick = 10
//! batch = 16
//! buffer_len = 1024               # 20 s of samples at 50 Hz
//! batch_selection = "random"       # or "latest"
//! init_scale = 0.01
//! seed = 1
//!
//! [controller.pid]                 # required when mode = "pid"
//! kp = [2.0, 2.0, 2.0]
//! ki = [0.5, 0.5, 0.5]
//! kd = [0.0, 0.0, 0.0]
//! dead_zone = [0.1, 0.1, 0.1]      # valve fraction added on top of a non-zero command
//! dead_band_rad = [0.002, 0.002, 0.002]
//! integral_limit = [0.5, 0.5, 0.5] # on ki * integral, valve fraction
//! gear = "low"
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::Error;
use crate::kernels::{Isa, IsaKind};
use crate::model::JOINTS;

/// Which controller drives the machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// The paper's data-driven NMPC.
    Nmpc,
    /// PID with dead-zone compensation at a fixed gear (the paper's baseline).
    Pid,
}

/// Kernel variant selection.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SimdChoice {
    /// The fastest the CPU supports.
    #[default]
    Auto,
    /// AVX-512F (error if absent).
    Avx512,
    /// AVX2 + FMA (error if absent).
    Avx2,
    /// Portable code.
    Portable,
}

impl SimdChoice {
    /// The kernel variant, or an error naming `controller.simd` if the CPU lacks it.
    ///
    /// # Errors
    /// [`Error::Config`] when a forced variant is not supported here.
    pub fn resolve(self) -> Result<Isa, Error> {
        let kind = match self {
            Self::Auto => return Ok(Isa::detect()),
            Self::Avx512 => IsaKind::Avx512,
            Self::Avx2 => IsaKind::Avx2,
            Self::Portable => IsaKind::Portable,
        };
        Isa::new(kind)
            .ok_or_else(|| Error::config("controller.simd", self, "not supported by this CPU"))
    }
}

/// An engine gear.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Gear {
    /// Gear 3 of 10 on the machine.
    Low,
    /// Gear 5 of 10.
    Medium,
    /// Gear 7 of 10.
    High,
}

impl Gear {
    /// All gears, low to high.
    pub const ALL: [Self; 3] = [Self::Low, Self::Medium, Self::High];

    /// Index into [`GearConfig::rpm`].
    #[must_use]
    pub const fn index(self) -> usize {
        match self {
            Self::Low => 0,
            Self::Medium => 1,
            Self::High => 2,
        }
    }
}

/// The whole `[controller]` table.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ControllerConfig {
    /// NMPC or PID.
    pub mode: Mode,
    /// Control period; must equal the model's.
    pub period_ms: u32,
    /// Kernel variant.
    #[serde(default)]
    pub simd: SimdChoice,
    /// The offline model files and their expected dimensions.
    pub model: ModelConfig,
    /// Engine gears.
    #[serde(default)]
    pub gears: GearConfig,
    /// The optimiser.
    pub nmpc: NmpcConfig,
    /// The online residual model.
    pub online: OnlineConfig,
    /// The PID baseline (required when `mode = "pid"`).
    #[serde(default)]
    pub pid: Option<PidConfig>,
}

/// `[controller.model]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// safetensors file, relative paths against the configuration file's directory.
    pub weights_path: PathBuf,
    /// JSON metadata file, same rule.
    pub metadata_path: PathBuf,
    /// Expected `h`.
    pub history_len: usize,
    /// Expected `N`.
    pub horizon: usize,
    /// Expected `j`.
    pub hidden: usize,
}

impl ModelConfig {
    /// `(weights, metadata)` resolved against `base_dir`.
    #[must_use]
    pub fn paths_in(&self, base_dir: &Path) -> (PathBuf, PathBuf) {
        (
            base_dir.join(&self.weights_path),
            base_dir.join(&self.metadata_path),
        )
    }
}

/// `[controller.gears]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GearConfig {
    /// Engine speed of low, medium, high (rpm), strictly increasing.
    pub rpm: [f32; 3],
    /// Minimum time between two gear changes.
    pub cooldown_ms: u32,
    /// Gear at construction and at every task start.
    pub initial: Gear,
}

impl Default for GearConfig {
    fn default() -> Self {
        Self {
            rpm: [1150.0, 1450.0, 1750.0],
            cooldown_ms: 1000,
            initial: Gear::Low,
        }
    }
}

/// Which element of the optimised sequence is commanded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputRule {
    /// The mean over the horizon (the paper's choice).
    #[default]
    Mean,
    /// The first element (the paper's comparison).
    First,
}

/// How the gear is chosen (see `nmpc` module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GearSearch {
    /// GD on the valves at the current gear, then the cost of each admissible gear with
    /// those valves: one GD, up to two extra forward passes.
    #[default]
    AfterGd,
    /// A full GD per admissible gear, keep the cheapest: up to three GDs.
    PerGear,
}

/// How the GD parameterises the valve sequence.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Blocking {
    /// One opening per joint and step (paper eq. 8).
    #[default]
    None,
    /// One opening per joint, held over the horizon. A single-shot model trained on smooth
    /// excitation also learns how the late inputs of a window correlate with its early
    /// outputs; per-step GD follows those correlations, pushes the late steps against the
    /// early ones and the mean of the sequence collapses to zero (measured on the shipped
    /// model: first step +1.0, mean -0.01, swing 0.41 rad short of its target).
    Hold,
}

/// `[controller.nmpc]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NmpcConfig {
    /// `eta_U` of eq. 8 and 12 (valve fraction per unit gradient).
    pub step_size: f32,
    /// `e` of eq. 12: below this position error (rad, per joint) the step is scaled by it.
    pub error_threshold_rad: f32,
    /// `a` of eq. 10, per joint (rad^-2).
    pub position_weight: [f32; JOINTS],
    /// `b` of eq. 10, per joint ((rad/s)^-2).
    pub velocity_weight: [f32; JOINTS],
    /// `c` of eq. 10, on `(rpm / 1000)^2` per step.
    pub engine_weight_per_krpm2: f32,
    /// Weight on the change of the valve opening from step to step, the first step against
    /// the opening applied last tick: `d sum_i (v_i - v_{i-1})^2` per joint. Not in the paper
    /// (0 = eq. 10 as written); it damps the tick-to-tick chatter of the command near a target
    /// (see the `nmpc` module docs, section Tuning).
    #[serde(default)]
    pub rate_weight: [f32; JOINTS],
    /// Weight on the opening itself, `w sum_i v_i^2` per joint: the pump's flow follows the
    /// openings (positive flow), so this is the flow the solution asks for. Not in the paper
    /// (0 = eq. 10 as written).
    #[serde(default)]
    pub opening_weight: [f32; JOINTS],
    /// Inside this position error (rad, per joint) the dead-zone compensation of the command
    /// fades linearly to zero, as the PID baseline's does (`controller.pid.dead_band_rad`):
    /// a small opening near the target then stays inside the spool overlap instead of
    /// cracking the valve open, so the joint holds still rather than being nudged back and
    /// forth. 0 = always compensate.
    #[serde(default)]
    pub dead_band_rad: [f32; JOINTS],
    /// Brake by closing, not by reversing: while a joint moves faster than this (rad/s), the
    /// optimiser may not open its valve against the motion. A closed swing valve brakes the
    /// house on the motor's crossover reliefs; a reversed one adds pump flow that goes over
    /// those same reliefs at their setting, engine energy for almost no extra braking. Not in
    /// the paper (0 = off, eq. 8 as written).
    #[serde(default)]
    pub brake_by_closing_rad_s: [f32; JOINTS],
    /// Offset-free correction (not in the paper; 0 = off): per joint, the gain in (0, 1] of a
    /// first-order filter on the model's measured drift. Every tick, once the outcome of the
    /// inputs applied `N` ticks ago is known, the error of `G + H` on that window is fitted
    /// as a constant rate (rad per period); the filtered rate `d` is added to the prediction,
    /// `d (i + 2)` at step `i` (the model predicts from `y_{t-1}`). An integrating disturbance
    /// model, as offset-free MPC uses: a steady bias of the model near rest (a boom it
    /// believes sinks under the payload) no longer holds the joint off its target.
    #[serde(default)]
    pub disturbance_gain: [f32; JOINTS],
    /// Bound on `|d|` of `disturbance_gain` (rad/s; 0 = unbounded): during fast motion the
    /// window's error is mostly transient, and a large estimate would steer the next stop.
    #[serde(default)]
    pub disturbance_max_rad_s: [f32; JOINTS],
    /// GD iterations per solve (paper: 30).
    #[serde(default = "default_iterations")]
    pub max_iterations: u32,
    /// Converged when the largest valve change of a step is at most this (0: always run
    /// `max_iterations`, as the paper does).
    #[serde(default)]
    pub tolerance: f32,
    /// Mean or first element.
    #[serde(default)]
    pub output: OutputRule,
    /// Start from the shifted previous solution instead of zero.
    #[serde(default)]
    pub warm_start: bool,
    /// Move blocking: `"hold"` optimises one opening per joint held over the whole horizon
    /// (the GD step is the horizon's summed gradient); `"none"` (the paper) one per step.
    #[serde(default)]
    pub blocking: Blocking,
    /// Gear selection strategy.
    #[serde(default)]
    pub gear_search: GearSearch,
    /// A gear change needs a cost at least this much lower (relative) than staying.
    #[serde(default)]
    pub gear_switch_margin: f32,
    /// Lower bounds of the valve command (after the dead-zone compensation), in [-1, 0].
    #[serde(default = "default_valve_min")]
    pub valve_min: [f32; JOINTS],
    /// Upper bounds of the valve command (after the dead-zone compensation), in [0, 1].
    #[serde(default = "default_valve_max")]
    pub valve_max: [f32; JOINTS],
}

const fn default_iterations() -> u32 {
    30
}
const fn default_valve_min() -> [f32; JOINTS] {
    [-1.0; JOINTS]
}
const fn default_valve_max() -> [f32; JOINTS] {
    [1.0; JOINTS]
}

/// How the mini-batch is drawn from the sample ring.
///
/// The default is [`Self::Random`]: on the shipped model under a 1.5 t payload, the newest 16
/// samples (0.32 s of one motion) make H chase the most recent residual, which at a lag of
/// `N` ticks no longer holds, and the hybrid ARMSE is 1 to 18 % worse than the offline one;
/// random batches from a 20 s ring make it better (see the `online` module docs).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BatchSelection {
    /// The newest `batch` samples, the same batch for every loop of a tick (the literal sum
    /// of paper eq. 6); enables the Gram-matrix update of the first layer (see `online`
    /// module docs).
    Latest,
    /// `batch` samples drawn uniformly (with replacement) from the ring, afresh for every
    /// loop: stochastic gradient descent on the whole ring.
    #[default]
    Random,
}

/// `[controller.online]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OnlineConfig {
    /// `eta_w` of eq. 6.
    pub learning_rate: f32,
    /// Learn online at all.
    #[serde(default = "yes")]
    pub enabled: bool,
    /// `eta_b` of eq. 6 (defaults to `learning_rate`).
    #[serde(default)]
    pub bias_learning_rate: Option<f32>,
    /// Width of both hidden layers (paper: 64).
    #[serde(default = "default_online_hidden")]
    pub hidden: usize,
    /// SGD steps per tick (paper: 10).
    #[serde(default = "default_loops")]
    pub loops_per_tick: u32,
    /// Mini-batch size `B`.
    #[serde(default = "default_batch")]
    pub batch: usize,
    /// Capacity of the sample ring (samples, one per tick; default 1024 = 20 s at 50 Hz).
    #[serde(default = "default_buffer")]
    pub buffer_len: usize,
    /// Latest or random batches.
    #[serde(default)]
    pub batch_selection: BatchSelection,
    /// Scale of the output layer's initial weights relative to PyTorch's default; hidden
    /// layers use the default, biases start at zero.
    #[serde(default = "default_init_scale")]
    pub init_scale: f32,
    /// Seed of the initialisation and of random batches.
    #[serde(default = "default_seed")]
    pub seed: u64,
}

const fn yes() -> bool {
    true
}
const fn default_online_hidden() -> usize {
    64
}
const fn default_loops() -> u32 {
    10
}
const fn default_batch() -> usize {
    16
}
const fn default_buffer() -> usize {
    1024
}
const fn default_init_scale() -> f32 {
    0.01
}
const fn default_seed() -> u64 {
    1
}

impl OnlineConfig {
    /// The paper's settings with the given learning rate.
    #[must_use]
    pub fn with_learning_rate(learning_rate: f32) -> Self {
        Self {
            learning_rate,
            enabled: true,
            bias_learning_rate: None,
            hidden: default_online_hidden(),
            loops_per_tick: default_loops(),
            batch: default_batch(),
            buffer_len: default_buffer(),
            batch_selection: BatchSelection::Random,
            init_scale: default_init_scale(),
            seed: default_seed(),
        }
    }

    /// `eta_b`.
    #[must_use]
    pub fn bias_rate(&self) -> f32 {
        self.bias_learning_rate.unwrap_or(self.learning_rate)
    }
}

/// `[controller.pid]`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PidConfig {
    /// Proportional gain (valve fraction per rad).
    pub kp: [f32; JOINTS],
    /// Integral gain (valve fraction per rad s).
    pub ki: [f32; JOINTS],
    /// Derivative gain on the rate error (valve fraction per rad/s).
    pub kd: [f32; JOINTS],
    /// Valve dead zone added to any command outside the dead band (valve fraction).
    pub dead_zone: [f32; JOINTS],
    /// Position error below which the compensation fades out linearly (rad), so the valve
    /// does not chatter across the dead zone at rest.
    pub dead_band_rad: [f32; JOINTS],
    /// Bound on the integral term `ki * integral` (valve fraction).
    pub integral_limit: [f32; JOINTS],
    /// The fixed gear.
    pub gear: Gear,
    /// Lower valve bounds.
    #[serde(default = "default_valve_min")]
    pub valve_min: [f32; JOINTS],
    /// Upper valve bounds.
    #[serde(default = "default_valve_max")]
    pub valve_max: [f32; JOINTS],
}

fn check(ok: bool, field: &str, value: impl core::fmt::Debug, rule: &str) -> Result<(), Error> {
    if ok {
        Ok(())
    } else {
        Err(Error::config(format!("controller.{field}"), value, rule))
    }
}

fn check_each(
    vals: &[f32],
    field: &str,
    ok: impl Fn(f32) -> bool,
    rule: &str,
) -> Result<(), Error> {
    for (i, &v) in vals.iter().enumerate() {
        check(ok(v), &format!("{field}[{i}]"), v, rule)?;
    }
    Ok(())
}

fn check_box(lo: &[f32; JOINTS], hi: &[f32; JOINTS], table: &str) -> Result<(), Error> {
    check_each(
        lo,
        &format!("{table}.valve_min"),
        |v| (-1.0..=0.0).contains(&v),
        "must be in [-1, 0]",
    )?;
    check_each(
        hi,
        &format!("{table}.valve_max"),
        |v| (0.0..=1.0).contains(&v),
        "must be in [0, 1]",
    )
}

impl ControllerConfig {
    /// Checks every rule; the first violation is returned.
    ///
    /// # Errors
    /// [`Error::Config`] with the field path, the value and the rule.
    pub fn validate(&self) -> Result<(), Error> {
        check(
            (1..=1000).contains(&self.period_ms),
            "period_ms",
            self.period_ms,
            "must be in 1..=1000",
        )?;
        let m = &self.model;
        check(
            (1..=200).contains(&m.history_len),
            "model.history_len",
            m.history_len,
            "must be in 1..=200",
        )?;
        check(
            (1..=100).contains(&m.horizon),
            "model.horizon",
            m.horizon,
            "must be in 1..=100",
        )?;
        check(
            (1..=1024).contains(&m.hidden),
            "model.hidden",
            m.hidden,
            "must be in 1..=1024",
        )?;
        let g = &self.gears;
        check_each(
            &g.rpm,
            "gears.rpm",
            |v| (300.0..=4000.0).contains(&v),
            "must be in [300, 4000] rpm",
        )?;
        check(
            g.rpm[0] < g.rpm[1] && g.rpm[1] < g.rpm[2],
            "gears.rpm",
            g.rpm,
            "must increase low < medium < high",
        )?;
        check(
            g.cooldown_ms <= 60_000,
            "gears.cooldown_ms",
            g.cooldown_ms,
            "must be at most 60000",
        )?;
        let n = &self.nmpc;
        check(
            (0.0..=1e6).contains(&n.step_size) && n.step_size > 0.0,
            "nmpc.step_size",
            n.step_size,
            "must be in (0, 1e6]",
        )?;
        check(
            (0.0..=10.0).contains(&n.error_threshold_rad),
            "nmpc.error_threshold_rad",
            n.error_threshold_rad,
            "must be in [0, 10] rad",
        )?;
        check_each(
            &n.position_weight,
            "nmpc.position_weight",
            |v| (0.0..=1e9).contains(&v),
            "must be in [0, 1e9]",
        )?;
        check_each(
            &n.velocity_weight,
            "nmpc.velocity_weight",
            |v| (0.0..=1e9).contains(&v),
            "must be in [0, 1e9]",
        )?;
        check_each(
            &n.opening_weight,
            "nmpc.opening_weight",
            |v| (0.0..=1e9).contains(&v),
            "must be in [0, 1e9]",
        )?;
        check_each(
            &n.dead_band_rad,
            "nmpc.dead_band_rad",
            |v| (0.0..=1.0).contains(&v),
            "must be in [0, 1] rad",
        )?;
        check_each(
            &n.brake_by_closing_rad_s,
            "nmpc.brake_by_closing_rad_s",
            |v| (0.0..=100.0).contains(&v),
            "must be in [0, 100] rad/s (0 = off)",
        )?;
        check_each(
            &n.disturbance_gain,
            "nmpc.disturbance_gain",
            |v| (0.0..=1.0).contains(&v),
            "must be in [0, 1] (0 = off)",
        )?;
        check_each(
            &n.disturbance_max_rad_s,
            "nmpc.disturbance_max_rad_s",
            |v| (0.0..=100.0).contains(&v),
            "must be in [0, 100] rad/s (0 = unbounded)",
        )?;
        check_each(
            &n.rate_weight,
            "nmpc.rate_weight",
            |v| (0.0..=1e9).contains(&v),
            "must be in [0, 1e9]",
        )?;
        check(
            (0.0..=1e9).contains(&n.engine_weight_per_krpm2),
            "nmpc.engine_weight_per_krpm2",
            n.engine_weight_per_krpm2,
            "must be in [0, 1e9]",
        )?;
        check(
            (1..=10_000).contains(&n.max_iterations),
            "nmpc.max_iterations",
            n.max_iterations,
            "must be in 1..=10000",
        )?;
        check(
            (0.0..=1.0).contains(&n.tolerance),
            "nmpc.tolerance",
            n.tolerance,
            "must be in [0, 1]",
        )?;
        check(
            (0.0..=1.0).contains(&n.gear_switch_margin),
            "nmpc.gear_switch_margin",
            n.gear_switch_margin,
            "must be in [0, 1]",
        )?;
        check_box(&n.valve_min, &n.valve_max, "nmpc")?;
        let o = &self.online;
        check(
            (0.0..=10.0).contains(&o.learning_rate),
            "online.learning_rate",
            o.learning_rate,
            "must be in [0, 10]",
        )?;
        if let Some(b) = o.bias_learning_rate {
            check(
                (0.0..=10.0).contains(&b),
                "online.bias_learning_rate",
                b,
                "must be in [0, 10]",
            )?;
        }
        check(
            (1..=1024).contains(&o.hidden),
            "online.hidden",
            o.hidden,
            "must be in 1..=1024",
        )?;
        check(
            (1..=1000).contains(&o.loops_per_tick),
            "online.loops_per_tick",
            o.loops_per_tick,
            "must be in 1..=1000",
        )?;
        check(
            (1..=1024).contains(&o.batch),
            "online.batch",
            o.batch,
            "must be in 1..=1024",
        )?;
        check(
            (o.batch..=100_000).contains(&o.buffer_len),
            "online.buffer_len",
            o.buffer_len,
            "must be at least online.batch and at most 100000",
        )?;
        check(
            (0.0..=10.0).contains(&o.init_scale),
            "online.init_scale",
            o.init_scale,
            "must be in [0, 10]",
        )?;
        match (&self.pid, self.mode) {
            (None, Mode::Pid) => check(false, "pid", "missing", "required when mode = \"pid\"")?,
            (Some(p), _) => {
                let gain = |v: f32| (0.0..=1e6).contains(&v);
                check_each(&p.kp, "pid.kp", gain, "must be in [0, 1e6]")?;
                check_each(&p.ki, "pid.ki", gain, "must be in [0, 1e6]")?;
                check_each(&p.kd, "pid.kd", gain, "must be in [0, 1e6]")?;
                check_each(
                    &p.dead_zone,
                    "pid.dead_zone",
                    |v| (0.0..=0.9).contains(&v),
                    "must be in [0, 0.9]",
                )?;
                check_each(
                    &p.dead_band_rad,
                    "pid.dead_band_rad",
                    |v| (0.0..=1.0).contains(&v),
                    "must be in [0, 1] rad",
                )?;
                check_each(
                    &p.integral_limit,
                    "pid.integral_limit",
                    |v| (0.0..=1.0).contains(&v),
                    "must be in [0, 1]",
                )?;
                check_box(&p.valve_min, &p.valve_max, "pid")?;
            }
            (None, Mode::Nmpc) => {}
        }
        Ok(())
    }

    /// The kernel variant to use.
    ///
    /// # Errors
    /// If `simd` forces a variant this CPU lacks.
    pub fn isa(&self) -> Result<Isa, Error> {
        self.simd.resolve()
    }

    /// A configuration for a model of the given size with the paper's optimiser and online
    /// settings and moderate weights (used by tests, benchmarks and examples).
    #[must_use]
    pub fn for_dims(history_len: usize, horizon: usize, hidden: usize) -> Self {
        Self {
            mode: Mode::Nmpc,
            period_ms: 20,
            simd: SimdChoice::Auto,
            model: ModelConfig {
                weights_path: PathBuf::from("ssmp.safetensors"),
                metadata_path: PathBuf::from("ssmp.json"),
                history_len,
                horizon,
                hidden,
            },
            gears: GearConfig::default(),
            nmpc: NmpcConfig {
                step_size: 0.5,
                error_threshold_rad: 0.05,
                position_weight: [1.0; JOINTS],
                velocity_weight: [0.01; JOINTS],
                engine_weight_per_krpm2: 1e-3,
                rate_weight: [0.0; JOINTS],
                opening_weight: [0.0; JOINTS],
                dead_band_rad: [0.0; JOINTS],
                brake_by_closing_rad_s: [0.0; JOINTS],
                disturbance_gain: [0.0; JOINTS],
                disturbance_max_rad_s: [0.0; JOINTS],
                max_iterations: 30,
                tolerance: 0.0,
                output: OutputRule::Mean,
                warm_start: false,
                blocking: Blocking::None,
                gear_search: GearSearch::AfterGd,
                gear_switch_margin: 0.0,
                valve_min: default_valve_min(),
                valve_max: default_valve_max(),
            },
            online: OnlineConfig::with_learning_rate(0.01),
            pid: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DOC: &str = r#"
[controller]
mode = "nmpc"
period_ms = 20
[controller.model]
weights_path = "m.safetensors"
metadata_path = "m.json"
history_len = 20
horizon = 10
hidden = 128
[controller.nmpc]
step_size = 0.5
error_threshold_rad = 0.05
position_weight = [1.0, 1.0, 1.0]
velocity_weight = [0.01, 0.01, 0.01]
engine_weight_per_krpm2 = 0.001
[controller.online]
learning_rate = 0.01
"#;

    /// What the gateway does: deserialise its `[controller]` table, then validate.
    fn from_toml(text: &str) -> Result<ControllerConfig, Error> {
        #[derive(Deserialize)]
        struct Doc {
            controller: ControllerConfig,
        }
        let doc: Doc =
            toml::from_str(text).map_err(|e| Error::config("controller", "", e.to_string()))?;
        doc.controller.validate()?;
        Ok(doc.controller)
    }

    #[test]
    fn parses_with_defaults() {
        let c = from_toml(DOC).unwrap();
        assert_eq!(c.nmpc.max_iterations, 30);
        assert_eq!(c.online.loops_per_tick, 10);
        assert_eq!(c.online.batch, 16);
        assert_eq!(c.online.buffer_len, 1024);
        assert_eq!(c.online.batch_selection, BatchSelection::Random);
        assert_eq!(c.gears.rpm, [1150.0, 1450.0, 1750.0]);
        assert_eq!(c.online.bias_rate(), 0.01);
        assert_eq!(
            c.model.paths_in(Path::new("/etc/x")).0,
            PathBuf::from("/etc/x/m.safetensors")
        );
    }

    #[test]
    fn rejects_unknown_keys_and_names_fields() {
        let e = from_toml(&DOC.replace("step_size", "step_sise"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("step_sise"), "{e}");
        let e = from_toml(&DOC.replace("step_size = 0.5", "step_size = nan"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("controller.nmpc.step_size") && e.contains("NaN"),
            "{e}"
        );
        let e = from_toml(&DOC.replace("[1.0, 1.0, 1.0]", "[1.0, -1.0, 1.0]"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("controller.nmpc.position_weight[1]"), "{e}");
        let e = from_toml(&DOC.replace("mode = \"nmpc\"", "mode = \"pid\""))
            .unwrap_err()
            .to_string();
        assert!(e.contains("controller.pid"), "{e}");
        let doc = DOC.replace(
            "learning_rate = 0.01",
            "learning_rate = 0.01\nbatch = 100\nbuffer_len = 64",
        );
        let e = from_toml(&doc).unwrap_err().to_string();
        assert!(e.contains("controller.online.buffer_len"), "{e}");
    }

    #[test]
    fn for_dims_is_valid() {
        ControllerConfig::for_dims(20, 10, 128).validate().unwrap();
    }
}
