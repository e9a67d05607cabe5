//! The model metadata file (JSON) that travels with the safetensors weights: dimensions,
//! normalisation, gate order and where the weights came from.
//!
//! ```json
//! {
//!   "format": "excavator-nmpc.ssmp", "version": 1,
//!   "history_len": 20, "horizon": 10, "hidden": 128, "period_ms": 20,
//!   "gate_order": "ifgo",
//!   "input_min": [13 floats], "input_max": [13 floats],
//!   "output_min": [3N floats], "output_max": [3N floats],
//!   "provenance": { "tool": "controller::train 0.1.0", "dataset": "...", "steps": 20000 }
//! }
//! ```
//!
//! Normalisation is min-max to (0, 1): `x_n = (x - min) / (max - min)` for the 13 cell inputs
//! `[X(9), U(4)]` (the future inputs of G use the `U` part, indices 9..13) and for the 3N
//! outputs (the N-step change of the joint angles relative to `y_{t-1}`, time-major).

use serde::{Deserialize, Serialize};

use super::{CELL_DIM, JOINTS};

/// The value of [`ModelMeta::format`].
pub const FORMAT: &str = "excavator-nmpc.ssmp";
/// The metadata version this crate reads and writes.
pub const VERSION: u32 = 1;

/// The contents of the metadata file. See the module docs for the meaning of each field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// `h`: LSTM cells (history length).
    pub history_len: usize,
    /// `N`: prediction horizon in control periods.
    pub horizon: usize,
    /// `j`: LSTM hidden units and width of both hidden layers of G.
    pub hidden: usize,
    /// Sampling period of the training data; must equal the controller period.
    pub period_ms: u32,
    /// Order of the four gate blocks in `weight_ih`/`weight_hh`/biases, a permutation of
    /// `"ifgo"` (input, forget, cell candidate, output). PyTorch and candle use `"ifgo"`.
    pub gate_order: String,
    /// Per-feature minimum of the 13 cell inputs.
    pub input_min: [f32; CELL_DIM],
    /// Per-feature maximum of the 13 cell inputs.
    pub input_max: [f32; CELL_DIM],
    /// Per-output minimum of the 3N outputs (rad).
    pub output_min: Vec<f32>,
    /// Per-output maximum of the 3N outputs (rad).
    pub output_max: Vec<f32>,
    /// Where the weights came from.
    pub provenance: Provenance,
    /// Valve dead zone per joint (fraction of the command) that the model's valve inputs are
    /// compensated for: the model sees the opening `v` ([`valve_to_opening`]), the valve
    /// driver gets `u` ([`opening_to_valve`]). Zero (the default, and older files): the model
    /// sees the valve command itself. See the `dead_zone` module docs of `nmpc`.
    #[serde(default)]
    pub valve_dead_zone: [f32; JOINTS],
}

/// Valve command `u` to the dead-zone-compensated opening `v` the model sees:
/// `v = sign(u) max(0, |u| - d) / (1 - d)`. A command inside the dead zone is no opening.
#[must_use]
#[inline]
pub fn valve_to_opening(u: f32, dead_zone: f32) -> f32 {
    if dead_zone <= 0.0 {
        return u;
    }
    let m = (u.abs() - dead_zone).max(0.0) / (1.0 - dead_zone);
    m.copysign(u)
}

/// Opening `v` to the valve command `u = sign(v) (d + (1 - d) |v|)` (0 for `|v|` below
/// [`OPENING_EPS`], so that a solution at rest does not hold the spools at the edge of the
/// dead zone): the inverse of [`valve_to_opening`] outside the dead zone.
#[must_use]
#[inline]
pub fn opening_to_valve(v: f32, dead_zone: f32) -> f32 {
    if dead_zone <= 0.0 {
        return v;
    }
    if v.abs() < OPENING_EPS {
        return 0.0;
    }
    (dead_zone + (1.0 - dead_zone) * v.abs())
        .min(1.0)
        .copysign(v)
}

/// Openings smaller than this command a closed valve.
pub const OPENING_EPS: f32 = 1e-3;

/// Training provenance; every field is optional so hand-made or random models can say so.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Provenance {
    /// Program and version that wrote the file, e.g. `"controller::train 0.1.0"`.
    pub tool: Option<String>,
    /// Training data: log files, their hash, or `"random"`.
    pub dataset: Option<String>,
    /// Optimiser steps taken.
    pub steps: Option<u64>,
    /// Training batch size.
    pub batch: Option<usize>,
    /// Final training loss (MSE on the normalised N-step change).
    pub train_loss: Option<f64>,
    /// Validation loss, same definition.
    pub validation_loss: Option<f64>,
    /// Random seed of the initialisation.
    pub seed: Option<u64>,
    /// Creation time, seconds since the Unix epoch.
    pub created_unix_s: Option<u64>,
    /// Free text.
    pub notes: Option<String>,
}

impl ModelMeta {
    /// Metadata for the given dimensions with an identity-like normalisation over the given
    /// ranges (used for random models in tests and benchmarks).
    #[must_use]
    pub fn new(history_len: usize, horizon: usize, hidden: usize, period_ms: u32) -> Self {
        let mut input_min = [-1.0; CELL_DIM];
        let mut input_max = [1.0; CELL_DIM];
        // Engine speed in rpm: the default gears must fall inside.
        input_min[CELL_DIM - 1] = 1000.0;
        input_max[CELL_DIM - 1] = 1900.0;
        Self {
            format: FORMAT.to_owned(),
            version: VERSION,
            history_len,
            horizon,
            hidden,
            period_ms,
            gate_order: "ifgo".to_owned(),
            input_min,
            input_max,
            output_min: vec![-0.2; JOINTS * horizon],
            output_max: vec![0.2; JOINTS * horizon],
            provenance: Provenance::default(),
            valve_dead_zone: [0.0; JOINTS],
        }
    }

    /// Checks the metadata on its own. Returns `(field, problem)` for the first failure.
    ///
    /// # Errors
    /// A description naming the offending field and value.
    pub fn validate(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format: {:?}, expected {FORMAT:?}", self.format));
        }
        if self.version != VERSION {
            return Err(format!(
                "version: {}, this build reads {VERSION}",
                self.version
            ));
        }
        for (name, v) in [
            ("history_len", self.history_len),
            ("horizon", self.horizon),
            ("hidden", self.hidden),
        ] {
            if !(1..=4096).contains(&v) {
                return Err(format!("{name}: {v}, must be in 1..=4096"));
            }
        }
        if !(1..=10_000).contains(&self.period_ms) {
            return Err(format!(
                "period_ms: {}, must be in 1..=10000",
                self.period_ms
            ));
        }
        gate_permutation(&self.gate_order)?;
        for i in 0..CELL_DIM {
            let (lo, hi) = (self.input_min[i], self.input_max[i]);
            if !(lo.is_finite() && hi.is_finite() && hi - lo > 0.0) {
                return Err(format!(
                    "input_min[{i}]/input_max[{i}]: [{lo}, {hi}], need finite min < max"
                ));
            }
        }
        for (k, &d) in self.valve_dead_zone.iter().enumerate() {
            if !(0.0..0.9).contains(&d) {
                return Err(format!("valve_dead_zone[{k}]: {d}, must be in [0, 0.9)"));
            }
        }
        let n_out = JOINTS * self.horizon;
        if self.output_min.len() != n_out || self.output_max.len() != n_out {
            return Err(format!(
                "output_min/output_max: lengths {}/{}, need 3 * horizon = {n_out}",
                self.output_min.len(),
                self.output_max.len()
            ));
        }
        for i in 0..n_out {
            let (lo, hi) = (self.output_min[i], self.output_max[i]);
            if !(lo.is_finite() && hi.is_finite() && hi - lo > 0.0) {
                return Err(format!(
                    "output_min[{i}]/output_max[{i}]: [{lo}, {hi}], need finite min < max"
                ));
            }
        }
        Ok(())
    }
}

/// For a gate-order string, where each internal gate (`i, f, g, o`) sits in the file:
/// `perm[q]` is the file block index of internal gate `q`.
///
/// # Errors
/// If `order` is not a permutation of `"ifgo"`.
pub fn gate_permutation(order: &str) -> Result<[usize; 4], String> {
    let bytes = order.as_bytes();
    let mut perm = [usize::MAX; 4];
    if bytes.len() == 4 {
        for (q, ch) in b"ifgo".iter().enumerate() {
            if let Some(pos) = bytes.iter().position(|b| b == ch) {
                perm[q] = pos;
            }
        }
    }
    if perm.contains(&usize::MAX) {
        return Err(format!(
            "gate_order: {order:?}, must be a permutation of \"ifgo\""
        ));
    }
    Ok(perm)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gate_orders() {
        assert_eq!(gate_permutation("ifgo").unwrap(), [0, 1, 2, 3]);
        assert_eq!(gate_permutation("iofg").unwrap(), [0, 2, 3, 1]);
        assert!(gate_permutation("ifgg").is_err());
        assert!(gate_permutation("ifg").is_err());
    }

    #[test]
    fn validation_names_the_field() {
        let mut m = ModelMeta::new(20, 10, 128, 20);
        assert!(m.validate().is_ok());
        m.input_max[4] = f32::NAN;
        assert!(m.validate().unwrap_err().contains("input_max[4]"));
        let mut m = ModelMeta::new(20, 10, 128, 20);
        m.output_min.pop();
        assert!(m.validate().unwrap_err().contains("output_min"));
        let json = serde_json::to_string(&ModelMeta::new(2, 1, 4, 20)).unwrap();
        let bad = json.replacen("\"hidden\"", "\"hiden\":1,\"hidden\"", 1);
        assert!(serde_json::from_str::<ModelMeta>(&bad).is_err());
    }

    #[test]
    fn dead_zone_maps_invert_outside_the_dead_zone() {
        let d = 0.2;
        // By hand: u = 0.6 -> v = (0.6 - 0.2) / 0.8 = 0.5; v = -0.25 -> u = -(0.2 + 0.8 * 0.25) = -0.4.
        assert!((valve_to_opening(0.6, d) - 0.5).abs() < 1e-6);
        assert!((opening_to_valve(-0.25, d) + 0.4).abs() < 1e-6);
        // Inside the dead zone there is no opening; no opening commands a closed valve.
        assert_eq!(valve_to_opening(0.15, d), 0.0);
        assert_eq!(valve_to_opening(-0.2, d), 0.0);
        assert_eq!(opening_to_valve(0.0, d), 0.0);
        assert_eq!(opening_to_valve(OPENING_EPS * 0.5, d), 0.0);
        assert_eq!(opening_to_valve(1.0, d), 1.0);
        assert_eq!(opening_to_valve(-1.0, d), -1.0);
        for i in -100..=100 {
            let v = i as f32 / 100.0;
            if v.abs() >= OPENING_EPS {
                let back = valve_to_opening(opening_to_valve(v, d), d);
                assert!((back - v).abs() < 1e-6, "{v} -> {back}");
            }
            // Zero dead zone: both are the identity.
            assert_eq!(opening_to_valve(v, 0.0), v);
            assert_eq!(valve_to_opening(v, 0.0), v);
        }
        let mut m = ModelMeta::new(2, 1, 4, 20);
        m.valve_dead_zone[1] = 0.95;
        assert!(m.validate().unwrap_err().contains("valve_dead_zone[1]"));
        // Older metadata without the field loads with no compensation.
        let json = serde_json::to_string(&ModelMeta::new(2, 1, 4, 20)).unwrap();
        let old = json.replace(",\"valve_dead_zone\":[0.0,0.0,0.0]", "");
        assert_ne!(old, json);
        let m: ModelMeta = serde_json::from_str(&old).unwrap();
        assert_eq!(m.valve_dead_zone, [0.0; 3]);
    }
}
