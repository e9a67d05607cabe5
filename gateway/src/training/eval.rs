//! `gateway eval`: the paper's prediction results (§IV-A, §IV-B) for a trained model on
//! held-out random-sine trajectories from the simulated excavator.
//!
//! Held-out data: collect mode's open-loop random sines (the core's own excitation, collect
//! volume halts and reset-to-start included) at one fixed gear per trajectory, with seeds the
//! training data did not use; no payload for the offline tables, a 1.5 t payload for the hybrid
//! ones (set on the simulated grapple, as the paper adds a load at the terminal joint). ARMSE
//! (eq. 13) is scored at the ticks of open-loop excitation; the online model learns on every
//! tick, as it would in the controller.
//!
//! Results:
//! 1. "ARMSE of Prediction": SSMP (h, N of the model) against the rolled single-step MLP
//!    trained on the same data, two trajectories per gear;
//! 2. "ARMSE with Different Parameters": every model of a grid directory (`h{h}-N{N}/`);
//! 3. "ARMSE of Hybrid Prediction": offline against offline + online under the payload, and
//!    how systematic G's error there is ([`Mismatch`]: mean against RMS error, and what a
//!    constant correction fitted in hindsight would gain);
//! 4. "Percentage Decrease … with Different Hyperparameters": the online model's loops × rate;
//! 5. plots: a predicted horizon against the actual trajectory, and RMSE over time across a
//!    payload step (attached, then released).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use controller::config::{Gear, OnlineConfig};
use controller::kernels::Isa;
use controller::model::{JOINTS, Ssmp, SsmpWeights};
use controller::train::baseline::StepMlp;
use controller::train::data::{Trajectory, compensate_dead_zone};
use controller::train::eval::{
    JointArmse, baseline_predictions, hindsight_linear, horizon_rmse, hybrid_armse,
    ssmp_predictions,
};
use drivers::link::ModeRequest;
use serde_json::{Value, json};

use super::plots::{Panel, Series, panels_png};
use gateway_core::GatewayError;
use gateway_core::config::{CollectSchedule, GatewayConfig};
use gateway_core::control::ControlLaw;
use gateway_core::core::GatewayOptions;
use gateway_core::record::{CommandSource, Mode, Record};
use gateway_core::sim::Simulation;

/// The paper's "ARMSE of Prediction" (DBN, ours) per joint, rows Low1 .. High2.
pub const PAPER_PREDICTION: [(&str, [f64; 6]); 6] = [
    (
        "Low1",
        [2.96e-4, 2.34e-4, 1.38e-4, 5.67e-5, 3.04e-4, 1.79e-4],
    ),
    (
        "Low2",
        [4.61e-4, 2.74e-4, 1.54e-4, 3.83e-5, 1.32e-3, 2.99e-4],
    ),
    (
        "Medium1",
        [3.54e-4, 1.75e-4, 2.71e-4, 7.47e-5, 1.58e-3, 3.96e-4],
    ),
    (
        "Medium2",
        [2.98e-4, 1.74e-4, 1.48e-4, 3.36e-5, 1.95e-3, 5.40e-4],
    ),
    (
        "High1",
        [4.51e-4, 2.72e-4, 1.33e-4, 4.98e-5, 6.33e-4, 1.74e-4],
    ),
    (
        "High2",
        [4.27e-4, 2.57e-4, 1.24e-4, 4.37e-5, 6.47e-4, 2.31e-4],
    ),
];
/// The paper's (h, N) table: swing, boom, arm.
pub const PAPER_GRID: [((usize, usize), [f64; 3]); 6] = [
    ((10, 5), [5.42e-5, 1.45e-5, 1.19e-4]),
    ((10, 10), [2.83e-4, 4.63e-5, 3.32e-4]),
    ((10, 20), [8.81e-4, 1.43e-4, 9.08e-4]),
    ((20, 5), [5.09e-5, 1.10e-5, 1.14e-4]),
    ((20, 10), [2.48e-4, 3.12e-5, 2.64e-4]),
    ((20, 20), [8.47e-4, 1.17e-4, 7.43e-4]),
];
/// The paper's hybrid table (offline, hybrid) per joint, rows Low, Medium, High.
pub const PAPER_HYBRID: [(&str, [f64; 6]); 3] = [
    (
        "Low",
        [2.89e-4, 7.93e-5, 1.58e-4, 7.20e-5, 1.97e-3, 6.47e-4],
    ),
    (
        "Medium",
        [3.02e-4, 1.32e-4, 1.43e-4, 6.20e-5, 1.83e-3, 5.46e-4],
    ),
    (
        "High",
        [2.09e-4, 1.09e-4, 1.69e-4, 6.99e-5, 9.25e-4, 2.87e-4],
    ),
];
/// Online grid of the paper: loops.
pub const GRID_LOOPS: [u32; 3] = [10, 30, 50];
/// Online grid of the paper: learning rates.
pub const GRID_RATES: [f32; 4] = [0.001, 0.005, 0.01, 0.05];
/// The paper's percentage decrease of the arm ARMSE, rows loops, columns rates.
pub const PAPER_ONLINE: [[f64; 4]; 3] = [
    [27.4, 58.5, 67.7, 68.5],
    [47.6, 69.5, 70.0, 62.9],
    [58.5, 70.1, 68.7, 62.0],
];

const GEAR_NAMES: [&str; 3] = ["Low", "Medium", "High"];
const JOINT_NAMES: [&str; 3] = ["swing", "boom", "arm"];

/// `gateway eval` options.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// The model directory (`ssmp.*`, `baseline.*`).
    pub model_dir: PathBuf,
    /// A directory of `h{h}-N{N}/` model directories for the parameter table.
    pub grid_dir: Option<PathBuf>,
    /// Where `report.md`, `eval.json` and the PNGs go.
    pub out_dir: PathBuf,
    /// Length of each held-out trajectory (simulated s).
    pub duration_s: f64,
    /// Payload of the hybrid tables (kg).
    pub payload_kg: f64,
    /// First seed of the held-out trajectories (training uses `[collect] seed`, default 1).
    pub seed: u64,
    /// Run the online hyper-parameter grid.
    pub online_grid: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            model_dir: PathBuf::from("configs/models"),
            grid_dir: None,
            out_dir: PathBuf::from("eval"),
            duration_s: 60.0,
            payload_kg: 1500.0,
            seed: 1000,
            online_grid: true,
        }
    }
}

/// When the simulated grapple carries the payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PayloadPlan {
    /// Never.
    None,
    /// From the start.
    Always(f64),
    /// Attached at `attach_s`, released at `release_s` (s after collect mode starts).
    Step {
        /// Mass (kg).
        kg: f64,
        /// Attach time (s).
        attach_s: f64,
        /// Release time (s).
        release_s: f64,
    },
}

/// One held-out trajectory.
#[derive(Debug, Clone)]
pub struct HeldOut {
    /// `Low1`, `MediumLoaded`, …
    pub label: String,
    /// The gear of its excitation.
    pub gear: Gear,
    /// The seed of its excitation.
    pub seed: u64,
    /// Cells `[X_t, U_{t-1}]`.
    pub traj: Trajectory,
    /// Tick `t` was open-loop excitation (scored).
    pub scored: Vec<bool>,
    /// Payload mass at each tick (kg).
    pub payload_kg: Vec<f32>,
    /// Control period (s).
    pub period_s: f64,
}

/// Runs collect mode's open-loop excitation at `gear` for `duration_s` and records it.
///
/// # Errors
/// The simulation cannot be built.
pub fn generate(
    cfg: &GatewayConfig,
    label: &str,
    gear: Gear,
    seed: u64,
    duration_s: f64,
    payload: PayloadPlan,
) -> Result<HeldOut, GatewayError> {
    let mut cfg = cfg.clone();
    cfg.collect.schedule = CollectSchedule::OpenLoop;
    cfg.collect.vary_gears = false;
    cfg.collect.gear = gear;
    cfg.collect.seed = seed;
    let law = ControlLaw::Pid(ControlLaw::pid(&cfg)?);
    let mut sim = Simulation::new(&cfg, law, GatewayOptions::default())?;
    let settle = cfg.sim.as_ref().map_or(1.0, |s| s.settle_s.max(0.5));
    sim.run_for(settle, &mut |_| {});
    let t0 = sim.now_ns();
    sim.gateway_mut().request_mode(t0, ModeRequest::Collect);
    let period_ns = cfg.period_ns();
    let mut cells = Vec::new();
    let mut scored = Vec::new();
    let mut kg = Vec::new();
    let mut prev_ok = false;
    let end = t0 + (duration_s * 1e9) as u64;
    let mut load = 0.0f64;
    while sim.now_ns() < end {
        let t = (sim.now_ns() - t0) as f64 * 1e-9;
        let want = match payload {
            PayloadPlan::None => 0.0,
            PayloadPlan::Always(m) => m,
            PayloadPlan::Step {
                kg,
                attach_s,
                release_s,
            } => {
                if (attach_s..release_s).contains(&t) {
                    kg
                } else {
                    0.0
                }
            }
        };
        if want != load {
            sim.machine_mut().physics_mut().set_payload(want);
            load = want;
        }
        let mut state = None;
        let mut source = None;
        sim.step(&mut |r| match r {
            Record::State(s) => state = Some(*s),
            Record::Command(c) => source = Some(c.source),
            _ => {}
        });
        let (Some(s), Some(src)) = (state, source) else {
            continue;
        };
        let ok = s.mode == Mode::Collect
            && s.valid.iter().all(|v| *v)
            && s.x.iter().chain(&s.u_prev).all(|v| v.is_finite());
        if ok && prev_ok {
            let c = super::logs::cell_of(&s);
            cells.push(c);
            scored.push(src == CommandSource::CollectOpenLoop);
            kg.push(load as f32);
        } else if !cells.is_empty() {
            // The excitation broke off (a hard fault): the trajectory ends here.
            tracing::warn!(
                label,
                t_s = t,
                "held-out trajectory ended early (mode {:?})",
                s.mode
            );
            break;
        }
        prev_ok = ok;
    }
    Ok(HeldOut {
        label: label.to_string(),
        gear,
        seed,
        traj: Trajectory {
            label: label.to_string(),
            cells,
        },
        scored,
        payload_kg: kg,
        period_s: period_ns as f64 * 1e-9,
    })
}

/// Per-joint mean of the RMSE series over the scored ticks.
#[must_use]
pub fn scored_armse(a: &JointArmse, scored: &[bool]) -> [f64; JOINTS] {
    let mut s = [0.0; JOINTS];
    let mut n = 0usize;
    for (t, r) in &a.series {
        if scored.get(*t).copied().unwrap_or(false) {
            for j in 0..JOINTS {
                s[j] += r[j];
            }
            n += 1;
        }
    }
    s.map(|v| if n > 0 { v / n as f64 } else { f64::NAN })
}

fn series_of(preds: &[(usize, Vec<f32>)], traj: &Trajectory, n: usize) -> JointArmse {
    JointArmse {
        armse: [f64::NAN; JOINTS],
        series: preds
            .iter()
            .map(|(t, p)| (*t, horizon_rmse(traj, *t, p, n)))
            .collect(),
    }
}

/// A loaded model directory.
pub struct Models {
    /// The SSMP runtime.
    pub ssmp: Ssmp,
    /// Its weights (metadata, provenance).
    pub weights: SsmpWeights,
    /// The baseline, if the directory has one.
    pub baseline: Option<StepMlp>,
}

impl core::fmt::Debug for Models {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Models")
            .field("meta", &self.weights.meta)
            .finish_non_exhaustive()
    }
}

/// Loads `ssmp.*` (checked against the controller configuration with the model's own `h`,
/// `N`, `j` when `dims_from_config` is false) and `baseline.*` from `dir`.
///
/// # Errors
/// Missing or malformed files, or a model that does not fit the controller configuration
/// (period, gears; and `h`, `N`, `j` when `dims_from_config`), naming the file.
pub fn load_models(
    cfg: &GatewayConfig,
    dir: &Path,
    dims_from_config: bool,
) -> Result<Models, GatewayError> {
    let (wp, mp) = (dir.join("ssmp.safetensors"), dir.join("ssmp.json"));
    let w = SsmpWeights::load(&wp, &mp).map_err(|e| GatewayError::Controller(e.to_string()))?;
    let mut c = cfg.controller.clone();
    if !dims_from_config {
        c.model.history_len = w.meta.history_len;
        c.model.horizon = w.meta.horizon;
        c.model.hidden = w.meta.hidden;
    }
    controller::nmpc::check_model(&c, &w, &mp)
        .map_err(|e| GatewayError::Controller(e.to_string()))?;
    let baseline = if dir.join("baseline.json").exists() {
        Some(StepMlp::load(dir).map_err(|e| GatewayError::Controller(e.to_string()))?)
    } else {
        None
    };
    Ok(Models {
        ssmp: Ssmp::new(&w, Isa::detect()),
        weights: w,
        baseline,
    })
}

/// How systematic G's error under the payload is (per joint).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Mismatch {
    /// Mean of `actual - predicted` at horizon step N (rad).
    pub mean_n: [f64; 3],
    /// RMS of `actual - predicted` at horizon step N (rad).
    pub rms_n: [f64; 3],
    /// ARMSE decrease (%) of G plus its mean error per output: what a constant offset, the
    /// simplest thing H could learn, would give with hindsight.
    pub offset_decrease: [f64; 3],
    /// ARMSE decrease (%) of G plus a linear function of H's input fitted on the whole run
    /// with hindsight (ridge, [`LINEAR_RIDGE`]): the ceiling of a linear H.
    pub linear_in_sample_decrease: [f64; 3],
    /// The same fitted on the first half of the run and scored on the second: what a linear
    /// H that had learned perfectly from the first half would give.
    pub linear_second_half_decrease: [f64; 3],
}

/// Ridge of the hindsight linear fit, on the normalised features.
pub const LINEAR_RIDGE: f64 = 10.0;

/// [`Mismatch`] of G on `ho` (scored ticks).
#[must_use]
pub fn mismatch(model: &Ssmp, ho: &HeldOut) -> Mismatch {
    let n = model.horizon;
    let preds = ssmp_predictions(model, &ho.traj);
    let scored = |t: usize| ho.scored.get(t).copied().unwrap_or(false);
    let mut mean = vec![0.0f64; JOINTS * n];
    let mut sq = [0.0f64; JOINTS];
    let mut cnt = 0.0f64;
    for (t, p) in preds.iter().filter(|(t, _)| scored(*t)) {
        for (i, m) in mean.iter_mut().enumerate() {
            let err = f64::from(ho.traj.q(t + 1 + i / JOINTS)[i % JOINTS] - p[i]);
            *m += err;
            if i / JOINTS == n - 1 {
                sq[i % JOINTS] += err * err;
            }
        }
        cnt += 1.0;
    }
    let cnt = cnt.max(1.0);
    mean.iter_mut().for_each(|m| *m /= cnt);
    let corrected: Vec<(usize, Vec<f32>)> = preds
        .iter()
        .map(|(t, p)| {
            let q: Vec<f32> = p.iter().zip(&mean).map(|(v, m)| v + *m as f32).collect();
            (*t, q)
        })
        .collect();
    let off = scored_armse(&series_of(&preds, &ho.traj, n), &ho.scored);
    let cor = scored_armse(&series_of(&corrected, &ho.traj, n), &ho.scored);
    let lin = hindsight_linear(model, &ho.traj, LINEAR_RIDGE);
    let decrease = |a: &JointArmse, b: &JointArmse| {
        let (a, b) = (scored_armse(a, &ho.scored), scored_armse(b, &ho.scored));
        [0, 1, 2].map(|j| 100.0 * (1.0 - b[j] / a[j]))
    };
    Mismatch {
        mean_n: [0, 1, 2].map(|j| mean[(n - 1) * JOINTS + j]),
        rms_n: sq.map(|v| (v / cnt).sqrt()),
        offset_decrease: [0, 1, 2].map(|j| 100.0 * (1.0 - cor[j] / off[j])),
        linear_in_sample_decrease: decrease(&lin.offline, &lin.in_sample),
        linear_second_half_decrease: decrease(&lin.second_half_offline, &lin.second_half),
    }
}

/// One gear of the hybrid table: label, then the ARMSE per joint offline, with H, and with H
/// and the drift estimate.
pub type HybridRow = (String, [f64; 3], [f64; 3], [f64; 3]);

/// Everything `gateway eval` measured.
#[derive(Debug, Clone, Default)]
pub struct EvalResults {
    /// `(label, baseline, ours)` per joint.
    pub prediction: Vec<(String, Option<[f64; 3]>, [f64; 3])>,
    /// `((h, N), ARMSE per joint)`, mean over the unloaded trajectories.
    pub grid: Vec<((usize, usize), [f64; 3])>,
    /// `(label, offline, hybrid, hybrid with the drift estimate)` per joint under the payload.
    pub hybrid: Vec<HybridRow>,
    /// Percentage decrease of the arm ARMSE, rows loops, columns rates.
    pub online: Vec<Vec<f64>>,
    /// Under the payload, per gear: G's mean signed error (actual minus predicted) at step N,
    /// its RMS at step N, and the ARMSE decrease of the best constant correction (the mean
    /// error per output over the scored ticks, fitted in hindsight), per joint.
    pub mismatch: Vec<(String, Mismatch)>,
    /// PNG files written.
    pub plots: Vec<PathBuf>,
    /// Whether the plots have labels.
    pub labelled: bool,
    /// Held-out ticks per trajectory (total, scored).
    pub ticks: Vec<(String, usize, usize)>,
    /// Wall time (s).
    pub wall_s: f64,
}

fn online_cfg(cfg: &GatewayConfig, loops: Option<u32>, rate: Option<f32>) -> OnlineConfig {
    let mut o = cfg.controller.online.clone();
    o.enabled = true;
    if let Some(l) = loops {
        o.loops_per_tick = l;
    }
    if let Some(r) = rate {
        o.learning_rate = r;
        o.bias_learning_rate = None;
    }
    o
}

/// Runs the whole evaluation; `progress` gets a short description of each stage.
///
/// # Errors
/// Model files, simulation, plots.
pub fn evaluate(
    cfg: &GatewayConfig,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<EvalResults, GatewayError> {
    let wall = std::time::Instant::now();
    let models = load_models(cfg, &opts.model_dir, true)?;
    let (h, n) = (models.weights.meta.history_len, models.weights.meta.horizon);
    // The held-out data as the model sees it (the logs keep the commands as sent).
    let dz = models.weights.meta.valve_dead_zone;
    let generate = |cfg: &GatewayConfig,
                    label: &str,
                    gear: Gear,
                    seed: u64,
                    duration_s: f64,
                    payload: PayloadPlan|
     -> Result<HeldOut, GatewayError> {
        let mut ho = generate(cfg, label, gear, seed, duration_s, payload)?;
        compensate_dead_zone(std::slice::from_mut(&mut ho.traj), dz);
        Ok(ho)
    };
    std::fs::create_dir_all(&opts.out_dir)
        .map_err(|e| gateway_core::error::context(opts.out_dir.display(), e))?;
    let mut res = EvalResults::default();
    let isa = Isa::detect();

    // 1. Unloaded trajectories, two per gear.
    let mut plain = Vec::new();
    for (g, gear) in Gear::ALL.iter().enumerate() {
        for k in 0..2 {
            let label = format!("{}{}", GEAR_NAMES[g], k + 1);
            progress(&format!("held-out trajectory {label}"));
            plain.push(generate(
                cfg,
                &label,
                *gear,
                opts.seed + (2 * g + k) as u64,
                opts.duration_s,
                PayloadPlan::None,
            )?);
        }
    }
    for ho in &plain {
        res.ticks.push((
            ho.label.clone(),
            ho.traj.cells.len(),
            ho.scored.iter().filter(|s| **s).count(),
        ));
        let ours = scored_armse(
            &series_of(&ssmp_predictions(&models.ssmp, &ho.traj), &ho.traj, n),
            &ho.scored,
        );
        let base = match &models.baseline {
            Some(b) => Some(scored_armse(
                &series_of(
                    &baseline_predictions(b, &ho.traj, h, n)
                        .map_err(|e| GatewayError::Controller(e.to_string()))?,
                    &ho.traj,
                    n,
                ),
                &ho.scored,
            )),
            None => None,
        };
        res.prediction.push((ho.label.clone(), base, ours));
    }

    // 2. The (h, N) grid.
    if let Some(dir) = &opts.grid_dir {
        for &((gh, gn), _) in &PAPER_GRID {
            let d = dir.join(format!("h{gh}-N{gn}"));
            if !d.join("ssmp.json").exists() {
                tracing::warn!("grid model {} missing; row skipped", d.display());
                continue;
            }
            progress(&format!("grid model h={gh} N={gn}"));
            let m = load_models(cfg, &d, false)?;
            if m.weights.meta.valve_dead_zone != dz {
                return Err(GatewayError::Controller(format!(
                    "{}: valve_dead_zone {:?} differs from the evaluated model's {dz:?}",
                    d.join("ssmp.json").display(),
                    m.weights.meta.valve_dead_zone
                )));
            }
            let mut sum = [0.0; 3];
            for ho in &plain {
                let a = scored_armse(
                    &series_of(&ssmp_predictions(&m.ssmp, &ho.traj), &ho.traj, gn),
                    &ho.scored,
                );
                for j in 0..3 {
                    sum[j] += a[j] / plain.len() as f64;
                }
            }
            res.grid.push(((gh, gn), sum));
        }
    }

    // 3. Hybrid under the payload, one trajectory per gear.
    let mut loaded = Vec::new();
    for (g, gear) in Gear::ALL.iter().enumerate() {
        let label = format!("{}Loaded", GEAR_NAMES[g]);
        progress(&format!(
            "held-out trajectory {label} ({} kg)",
            opts.payload_kg
        ));
        loaded.push(generate(
            cfg,
            &label,
            *gear,
            opts.seed + 100 + g as u64,
            opts.duration_s,
            PayloadPlan::Always(opts.payload_kg),
        )?);
    }
    let base_online = online_cfg(cfg, None, None);
    for ho in &loaded {
        res.ticks.push((
            ho.label.clone(),
            ho.traj.cells.len(),
            ho.scored.iter().filter(|s| **s).count(),
        ));
        res.mismatch
            .push((ho.label.clone(), mismatch(&models.ssmp, ho)));
        let r = hybrid_armse(&models.ssmp, &base_online, &ho.traj, isa);
        res.hybrid.push((
            GEAR_NAMES[Gear::ALL.iter().position(|g| *g == ho.gear).unwrap_or(0)].to_string(),
            scored_armse(&r.offline, &ho.scored),
            scored_armse(&r.hybrid, &ho.scored),
            scored_armse(&r.drift, &ho.scored),
        ));
    }

    // 4. Online hyper-parameters: decrease of the arm ARMSE, mean over the loaded runs.
    if opts.online_grid {
        for &loops in &GRID_LOOPS {
            let mut row = Vec::new();
            for &rate in &GRID_RATES {
                progress(&format!("online grid: {loops} loops, rate {rate}"));
                let oc = online_cfg(cfg, Some(loops), Some(rate));
                let mut dec = 0.0;
                for ho in &loaded {
                    let r = hybrid_armse(&models.ssmp, &oc, &ho.traj, isa);
                    let (off, hyb) = (
                        scored_armse(&r.offline, &ho.scored)[2],
                        scored_armse(&r.hybrid, &ho.scored)[2],
                    );
                    dec += 100.0 * (1.0 - hyb / off) / loaded.len() as f64;
                }
                row.push(dec);
            }
            res.online.push(row);
        }
    }

    // 5. Plots.
    progress("plots");
    let (p1, l1) = horizon_plot(&opts.out_dir, &plain[2], &models, n, h)?;
    res.plots.push(p1);
    let step = generate(
        cfg,
        "PayloadStep",
        Gear::Medium,
        opts.seed + 200,
        90.0,
        PayloadPlan::Step {
            kg: opts.payload_kg,
            attach_s: 30.0,
            release_s: 60.0,
        },
    )?;
    let (p2, l2) = payload_step_plot(&opts.out_dir, &step, &models, &base_online, isa)?;
    res.plots.push(p2);
    res.labelled = l1 && l2;
    res.wall_s = wall.elapsed().as_secs_f64();
    Ok(res)
}

const BLUE: (u8, u8, u8) = (31, 119, 180);
const ORANGE: (u8, u8, u8) = (255, 127, 14);
const GREEN: (u8, u8, u8) = (44, 160, 44);
const GREY: (u8, u8, u8) = (60, 60, 60);

/// A predicted horizon against the actual trajectory: 8 s of the medium-gear trajectory,
/// actual joint angles, and the N-step predictions of the SSMP model and of the rolled
/// baseline from every 10th tick.
fn horizon_plot(
    dir: &Path,
    ho: &HeldOut,
    m: &Models,
    n: usize,
    h: usize,
) -> Result<(PathBuf, bool), GatewayError> {
    let dt = ho.period_s;
    let len = ho.traj.cells.len();
    // The 8 s window with the most open-loop ticks.
    let w = ((8.0 / dt) as usize).min(len.saturating_sub(1)).max(1);
    let mut best = (0usize, 0usize);
    let mut k = h + 1;
    while k + w + n < len {
        let c = ho.scored[k..k + w].iter().filter(|s| **s).count();
        if c > best.1 {
            best = (k, c);
        }
        k += 25;
    }
    let (a, b) = (best.0, best.0 + w);
    let ours = ssmp_predictions(&m.ssmp, &ho.traj);
    let base = match &m.baseline {
        Some(bl) => baseline_predictions(bl, &ho.traj, h, n)
            .map_err(|e| GatewayError::Controller(e.to_string()))?,
        None => Vec::new(),
    };
    let pick = |preds: &[(usize, Vec<f32>)], j: usize| -> Vec<Vec<(f64, f64)>> {
        preds
            .iter()
            .filter(|(t, _)| (a..b).contains(t) && (t - a) % 10 == 0)
            .map(|(t, p)| {
                let mut v = vec![(*t as f64 * dt, f64::from(ho.traj.q(t - 1)[j]).to_degrees())];
                v.extend((0..n).map(|i| {
                    (
                        (t + 1 + i) as f64 * dt,
                        f64::from(p[i * JOINTS + j]).to_degrees(),
                    )
                }));
                v
            })
            .collect()
    };
    let panels: Vec<Panel> = (0..JOINTS)
        .map(|j| {
            let actual: Vec<(f64, f64)> = (a..b + n)
                .map(|t| (t as f64 * dt, f64::from(ho.traj.q(t)[j]).to_degrees()))
                .collect();
            let mut series = vec![Series {
                label: "actual (estimate)".into(),
                rgb: GREY,
                width: 2,
                pieces: vec![actual],
            }];
            series.push(Series {
                label: format!("SSMP, {n}-step horizon every 10th tick"),
                rgb: BLUE,
                width: 2,
                pieces: pick(&ours, j),
            });
            if !base.is_empty() {
                series.push(Series {
                    label: "rolled single-step MLP".into(),
                    rgb: ORANGE,
                    width: 1,
                    pieces: pick(&base, j),
                });
            }
            Panel {
                title: format!("{} (deg)", JOINT_NAMES[j]),
                y_label: "deg".into(),
                series,
                marks: Vec::new(),
                log_y: false,
            }
        })
        .collect();
    let path = dir.join("horizon.png");
    let lab = panels_png(
        &path,
        &format!(
            "Predicted horizons against the actual trajectory ({}, held-out, h={h}, N={n})",
            ho.label
        ),
        "time (s)",
        (a as f64 * dt, (b + n) as f64 * dt),
        &panels,
    )?;
    Ok((path, lab))
}

/// RMSE over time across a payload step: the per-tick horizon RMSE of boom and arm, averaged
/// over a sliding 2 s window, offline against hybrid; markers at attach and release.
fn payload_step_plot(
    dir: &Path,
    ho: &HeldOut,
    m: &Models,
    online: &OnlineConfig,
    isa: Isa,
) -> Result<(PathBuf, bool), GatewayError> {
    let r = hybrid_armse(&m.ssmp, online, &ho.traj, isa);
    let dt = ho.period_s;
    let win = (2.0 / dt) as usize;
    let smooth = |a: &JointArmse, j: usize| -> Vec<(f64, f64)> {
        let v: Vec<(usize, f64)> = a.series.iter().map(|(t, e)| (*t, e[j])).collect();
        let mut out = Vec::with_capacity(v.len());
        let mut sum = 0.0;
        for i in 0..v.len() {
            sum += v[i].1;
            if i >= win {
                sum -= v[i - win].1;
            }
            let cnt = (i + 1).min(win) as f64;
            out.push((v[i].0 as f64 * dt, sum / cnt));
        }
        out
    };
    let mut marks = Vec::new();
    for t in 1..ho.payload_kg.len() {
        if ho.payload_kg[t] != ho.payload_kg[t - 1] {
            marks.push(t as f64 * dt);
        }
    }
    let panels: Vec<Panel> = [1usize, 2]
        .iter()
        .map(|&j| Panel {
            title: format!(
                "{}: horizon RMSE, 2 s moving average (rad); payload {} kg between the markers",
                JOINT_NAMES[j],
                ho.payload_kg.iter().fold(0.0f32, |a, b| a.max(*b))
            ),
            y_label: "rad".into(),
            series: vec![
                Series {
                    label: "offline".into(),
                    rgb: ORANGE,
                    width: 2,
                    pieces: vec![smooth(&r.offline, j)],
                },
                Series {
                    label: "hybrid (offline + online)".into(),
                    rgb: GREEN,
                    width: 2,
                    pieces: vec![smooth(&r.hybrid, j)],
                },
            ],
            marks: marks.clone(),
            log_y: true,
        })
        .collect();
    let path = dir.join("payload_step.png");
    let lab = panels_png(
        &path,
        "Online learning across a payload step (medium gear, held-out)",
        "time (s)",
        (0.0, ho.traj.cells.len() as f64 * dt),
        &panels,
    )?;
    Ok((path, lab))
}

fn e(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.2e}")
    } else {
        "–".into()
    }
}

/// The markdown report (ours beside the paper's numbers).
#[must_use]
pub fn markdown(res: &EvalResults, m: &SsmpWeights, opts: &EvalOptions) -> String {
    let mut s = String::new();
    let meta = &m.meta;
    let _ = writeln!(s, "# Evaluation of {}\n", opts.model_dir.display());
    let _ = writeln!(
        s,
        "Model: h = {}, N = {}, j = {}; provenance: {} steps, seed {:?}, validation loss {:?}; data: {}.\n",
        meta.history_len,
        meta.horizon,
        meta.hidden,
        meta.provenance.steps.unwrap_or(0),
        meta.provenance.seed,
        meta.provenance.validation_loss,
        meta.provenance.dataset.as_deref().unwrap_or("?")
    );
    let _ = writeln!(
        s,
        "Held-out data: open-loop random sines of collect mode at one gear per trajectory, {} s each, seeds from {} (training used others); ARMSE (eq. 13, rad) at the open-loop ticks. Paper values (MATLAB/AMESim plant) beside ours for reference.\n",
        opts.duration_s, opts.seed
    );
    let _ = writeln!(
        s,
        "## ARMSE of prediction [rad] (rolled single-step MLP vs SSMP)\n"
    );
    let _ = writeln!(
        s,
        "| trajectory | swing MLP | swing SSMP | boom MLP | boom SSMP | arm MLP | arm SSMP | paper swing DBN / ours | paper boom | paper arm |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for (i, (label, base, ours)) in res.prediction.iter().enumerate() {
        let b = base.unwrap_or([f64::NAN; 3]);
        let p = PAPER_PREDICTION.get(i).map_or([f64::NAN; 6], |r| r.1);
        let _ = writeln!(
            s,
            "| {label} | {} | **{}** | {} | **{}** | {} | **{}** | {} / {} | {} / {} | {} / {} |",
            e(b[0]),
            e(ours[0]),
            e(b[1]),
            e(ours[1]),
            e(b[2]),
            e(ours[2]),
            e(p[0]),
            e(p[1]),
            e(p[2]),
            e(p[3]),
            e(p[4]),
            e(p[5])
        );
    }
    let wins = res
        .prediction
        .iter()
        .all(|(_, b, o)| b.is_some_and(|b| (0..3).all(|j| o[j] < b[j])));
    let _ = writeln!(
        s,
        "\nSSMP better than the baseline on every joint and trajectory: **{}**.\n",
        if wins { "yes" } else { "no" }
    );
    if !res.grid.is_empty() {
        let _ = writeln!(
            s,
            "## ARMSE with different parameters [rad] (mean over the six trajectories)\n"
        );
        let _ = writeln!(
            s,
            "| h, N | swing | boom | arm | paper swing | paper boom | paper arm |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        for ((hh, nn), a) in &res.grid {
            let p = PAPER_GRID
                .iter()
                .find(|r| r.0 == (*hh, *nn))
                .map_or([f64::NAN; 3], |r| r.1);
            let _ = writeln!(
                s,
                "| h={hh}, N={nn} | {} | {} | {} | {} | {} | {} |",
                e(a[0]),
                e(a[1]),
                e(a[2]),
                e(p[0]),
                e(p[1]),
                e(p[2])
            );
        }
        s.push('\n');
    }
    let _ = writeln!(
        s,
        "## ARMSE of hybrid prediction [rad], {} kg payload\n",
        opts.payload_kg
    );
    let _ = writeln!(
        s,
        "| gear | swing offline | swing hybrid | boom offline | boom hybrid | arm offline | arm hybrid | decrease swing / boom / arm | with the drift estimate | paper decrease swing / boom / arm |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for (i, (label, off, hyb, dri)) in res.hybrid.iter().enumerate() {
        let d = |j: usize| 100.0 * (1.0 - hyb[j] / off[j]);
        let dd = |j: usize| 100.0 * (1.0 - dri[j] / off[j]);
        let p = PAPER_HYBRID.get(i).map_or([f64::NAN; 6], |r| r.1);
        let pd = |j: usize| 100.0 * (1.0 - p[2 * j + 1] / p[2 * j]);
        let _ = writeln!(
            s,
            "| {label} | {} | **{}** | {} | **{}** | {} | **{}** | {:.0} % / {:.0} % / {:.0} % | {:.0} % / {:.0} % / {:.0} % | {:.0} % / {:.0} % / {:.0} % |",
            e(off[0]),
            e(hyb[0]),
            e(off[1]),
            e(hyb[1]),
            e(off[2]),
            e(hyb[2]),
            d(0),
            d(1),
            d(2),
            dd(0),
            dd(1),
            dd(2),
            pd(0),
            pd(1),
            pd(2)
        );
    }
    let _ = writeln!(
        s,
        "\n*With the drift estimate*: G + H plus the NMPC's disturbance estimate (`nmpc.disturbance_gain` {}, bound {} rad/s): the error of G + H on the last completed horizon fitted as a constant rate, filtered, added to the prediction. Where it makes the ARMSE worse than H alone, the mismatch under the payload is not a slow drift that a 0.2 s-old estimate can follow.",
        controller::train::eval::DRIFT_GAIN,
        controller::train::eval::DRIFT_MAX_RAD_S
    );
    if !res.mismatch.is_empty() {
        let _ = writeln!(
            s,
            "\nHow systematic the offline model's error under the payload is (actual minus predicted, rad), and what corrections fitted in hindsight would give (ARMSE decrease swing / boom / arm): a constant per output; a linear function of H's own input (ridge {LINEAR_RIDGE}) fitted on the whole run and scored on it, the ceiling of a linear H; the same fitted on the first half and scored on the second, what a linear H that had learned the first half perfectly would give. If the ceilings are low, the mismatch does not depend on what H sees in a way one run can teach:\n"
        );
        let _ = writeln!(
            s,
            "| trajectory | mean error at step N swing / boom / arm | RMS at step N | constant correction | linear, whole run | linear, 1st half → 2nd |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        for (label, m) in &res.mismatch {
            let _ = writeln!(
                s,
                "| {label} | {} / {} / {} | {} / {} / {} | {:.0} % / {:.0} % / {:.0} % | {:.0} % / {:.0} % / {:.0} % | {:.0} % / {:.0} % / {:.0} % |",
                e(m.mean_n[0]),
                e(m.mean_n[1]),
                e(m.mean_n[2]),
                e(m.rms_n[0]),
                e(m.rms_n[1]),
                e(m.rms_n[2]),
                m.offset_decrease[0],
                m.offset_decrease[1],
                m.offset_decrease[2],
                m.linear_in_sample_decrease[0],
                m.linear_in_sample_decrease[1],
                m.linear_in_sample_decrease[2],
                m.linear_second_half_decrease[0],
                m.linear_second_half_decrease[1],
                m.linear_second_half_decrease[2]
            );
        }
    }
    if !res.online.is_empty() {
        let _ = writeln!(
            s,
            "\n## Percentage decrease of the arm ARMSE with different online hyper-parameters (ours / paper)\n"
        );
        let _ = writeln!(
            s,
            "| loops | {} |",
            GRID_RATES
                .iter()
                .map(|r| format!("lr {r}"))
                .collect::<Vec<_>>()
                .join(" | ")
        );
        let _ = writeln!(s, "|---|---|---|---|---|");
        for (i, row) in res.online.iter().enumerate() {
            let cells: Vec<String> = row
                .iter()
                .zip(PAPER_ONLINE[i])
                .map(|(o, p)| format!("{o:.1} % / {p:.1} %"))
                .collect();
            let _ = writeln!(s, "| {} | {} |", GRID_LOOPS[i], cells.join(" | "));
        }
    }
    let _ = writeln!(s, "\n## Plots\n");
    for p in &res.plots {
        let name = p
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
        let _ = writeln!(s, "![{name}]({name})\n");
    }
    if !res.labelled {
        let _ = writeln!(
            s,
            "(No TrueType font was found: the plots have no labels. Set EXCAVATOR_PLOT_FONT.)\n"
        );
    }
    let _ = writeln!(
        s,
        "Held-out ticks (total / scored): {}.",
        res.ticks
            .iter()
            .map(|(l, t, k)| format!("{l} {t}/{k}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(s, "\nEvaluation wall time {:.0} s.", res.wall_s);
    s
}

/// The results as one JSON object.
#[must_use]
pub fn to_json(res: &EvalResults, m: &SsmpWeights) -> Value {
    let j3 = |a: &[f64; 3]| json!({"swing": a[0], "boom": a[1], "arm": a[2]});
    json!({
        "model": {"h": m.meta.history_len, "N": m.meta.horizon, "j": m.meta.hidden, "steps": m.meta.provenance.steps, "seed": m.meta.provenance.seed},
        "prediction": res.prediction.iter().map(|(l, b, o)| json!({"trajectory": l, "baseline": b.as_ref().map(j3), "ssmp": j3(o)})).collect::<Vec<_>>(),
        "grid": res.grid.iter().map(|((h, n), a)| json!({"h": h, "N": n, "armse": j3(a)})).collect::<Vec<_>>(),
        "hybrid": res.hybrid.iter().map(|(l, o, h, d)| json!({"gear": l, "offline": j3(o), "hybrid": j3(h), "hybrid_drift": j3(d)})).collect::<Vec<_>>(),
        "loaded_mismatch": res.mismatch.iter().map(|(l, m)| json!({"trajectory": l, "mean_error_step_n": j3(&m.mean_n), "rms_step_n": j3(&m.rms_n), "constant_correction_decrease_percent": j3(&m.offset_decrease), "linear_whole_run_decrease_percent": j3(&m.linear_in_sample_decrease), "linear_first_to_second_half_decrease_percent": j3(&m.linear_second_half_decrease)})).collect::<Vec<_>>(),
        "online_grid": res.online.iter().enumerate().map(|(i, row)| json!({"loops": GRID_LOOPS[i], "arm_decrease_percent": GRID_RATES.iter().zip(row).map(|(r, d)| json!({"learning_rate": r, "decrease": d})).collect::<Vec<_>>()})).collect::<Vec<_>>(),
        "ticks": res.ticks.iter().map(|(l, t, k)| json!({"trajectory": l, "ticks": t, "scored": k})).collect::<Vec<_>>(),
        "plots": res.plots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "wall_s": res.wall_s,
    })
}
