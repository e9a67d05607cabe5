//! The training pipeline on a synthetic plant with known dynamics (a valve-driven second-order
//! joint per axis, an engine-speed gain and a small cross-coupling): the loss falls, the
//! exported model loads into the runtime and predicts better than holding the last angle, the
//! rolled baseline trains, the split and the whole run are deterministic for a seed, and the
//! hybrid evaluation learns a step change of the plant.
#![cfg(feature = "train")]
// Index loops mirror the equations (joints, horizon steps).
#![allow(clippy::needless_range_loop)]

use std::sync::OnceLock;

use controller::config::OnlineConfig;
use controller::kernels::Isa;
use controller::model::{CELL_DIM, JOINTS, Ssmp, SsmpWeights};
use controller::rng::SplitMix64;
use controller::train::baseline::{BaselineSpec, train_baseline};
use controller::train::data::{Trajectory, split_by_trajectory};
use controller::train::eval::{
    baseline_armse, hindsight_linear, horizon_rmse, hybrid_armse, ssmp_armse,
};
use controller::train::fit::{EvalPoint, FitConfig, Observer, Silent, StopReason};
use controller::train::offline::{OfflineSpec, train_ssmp};

const DT: f32 = 0.02;

/// `len` ticks of random-sine valve inputs at a random gear per segment; `gain` scales the
/// valve-to-speed gain (a payload lowers it).
fn synthetic(len: usize, seed: u64, gain: f32) -> Trajectory {
    let mut rng = SplitMix64::new(seed);
    let mut q = [0.0f32; 3];
    let mut qd = [0.0f32; 3];
    let mut qdd = [0.0f32; 3];
    let mut u_prev = [0.0f32, 0.0, 0.0, 1450.0];
    let (mut amp, mut freq, mut rpm) = ([0.0f32; 3], [0.0f32; 3], 1450.0f32);
    let mut cells = Vec::with_capacity(len);
    for k in 0..len {
        if k % 150 == 0 {
            for j in 0..3 {
                amp[j] = rng.range(0.3, 0.9);
                freq[j] = rng.range(0.1, 0.6);
            }
            rpm = [1150.0, 1450.0, 1750.0][rng.below(3)];
        }
        let mut c = [0.0f32; CELL_DIM];
        c[..3].copy_from_slice(&q);
        c[3..6].copy_from_slice(&qd);
        c[6..9].copy_from_slice(&qdd);
        c[9..13].copy_from_slice(&u_prev);
        cells.push(c);
        let t = k as f32 * DT;
        let mut u = [0.0f32; 4];
        for j in 0..3 {
            u[j] = amp[j] * (std::f32::consts::TAU * freq[j] * t).sin();
        }
        u[3] = rpm;
        // The valve applied now drives the next state.
        for j in 0..3 {
            let target =
                gain * (0.4 + 0.2 * j as f32) * (rpm / 1450.0) * u[j] + 0.05 * u[(j + 1) % 3];
            let acc = (target - qd[j]) / 0.15;
            qdd[j] = acc;
            qd[j] += DT * acc;
            q[j] += DT * qd[j];
        }
        u_prev = u;
    }
    Trajectory {
        label: format!("synthetic-{seed}"),
        cells,
    }
}

fn spec(h: usize, n: usize, j: usize) -> OfflineSpec {
    OfflineSpec {
        history_len: h,
        horizon: n,
        hidden: j,
        period_ms: 20,
        gears_rpm: vec![1150.0, 1450.0, 1750.0],
        dataset: "synthetic".into(),
        notes: "test".into(),
        init: None,
        valve_dead_zone: [0.0; 3],
    }
}

fn cfg(steps: u64, seed: u64) -> FitConfig {
    FitConfig {
        steps,
        batch: 64,
        eval_every: 50,
        patience: 0,
        seed,
        ..FitConfig::default()
    }
}

#[derive(Default)]
struct Record(Vec<EvalPoint>, u64);

impl Observer for Record {
    fn step(&mut self, step: u64, _total: u64, loss: f32) {
        assert!(loss.is_finite());
        self.1 = step;
    }
    fn eval(&mut self, p: &EvalPoint) {
        self.0.push(*p);
    }
}

#[test]
fn ssmp_trains_loads_and_beats_holding_still() {
    let trajs: Vec<Trajectory> = (0..6).map(|s| synthetic(1500, s, 1.0)).collect();
    let (train, val) = split_by_trajectory(trajs, 0.2, 3);
    assert!(!val.is_empty());
    let mut rec = Record::default();
    let (w, report) = train_ssmp(&spec(8, 5, 32), &train, &val, &cfg(300, 9), &mut rec).unwrap();
    assert_eq!(report.stopped, StopReason::Steps);
    assert_eq!(rec.1, 300);
    let first = rec.0.first().unwrap();
    let best = report.best_validation_loss;
    assert!(
        best < 0.25 * first.validation_loss,
        "validation loss {} -> {best}",
        first.validation_loss
    );
    assert!(report.samples_per_s > 0.0);
    let p = &w.meta.provenance;
    assert_eq!((p.seed, p.batch), (Some(9), Some(64)));
    assert_eq!(p.steps, Some(report.best_step));
    assert!(p.validation_loss.is_some() && p.dataset.as_deref() == Some("synthetic"));

    // Through the file format into the runtime.
    let dir = std::env::temp_dir().join(format!("controller-training-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (wp, mp) = (dir.join("m.safetensors"), dir.join("m.json"));
    w.save(&wp, &mp).unwrap();
    let loaded = controller::model::SsmpWeights::load(&wp, &mp).unwrap();
    let model = Ssmp::new(&loaded, Isa::detect());
    let test = synthetic(1200, 77, 1.0);
    let a = ssmp_armse(&model, &test);
    // Holding the angle of t-1 over the horizon.
    let n = 5;
    let mut hold = [0.0f64; JOINTS];
    let ticks: Vec<usize> = test.window_ticks(8, n).collect();
    for &t in &ticks {
        let q0 = test.q(t - 1);
        let pred: Vec<f32> = (0..JOINTS * n).map(|i| q0[i % JOINTS]).collect();
        let r = horizon_rmse(&test, t, &pred, n);
        for j in 0..JOINTS {
            hold[j] += r[j] / ticks.len() as f64;
        }
    }
    for j in 0..JOINTS {
        assert!(
            a.armse[j] < 0.3 * hold[j],
            "joint {j}: {} vs hold {}",
            a.armse[j],
            hold[j]
        );
    }
    assert_eq!(a.series.len(), ticks.len());
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let trajs: Vec<Trajectory> = (0..3).map(|s| synthetic(600, s, 1.0)).collect();
    let (train, val) = split_by_trajectory(trajs, 0.3, 1);
    let run = |seed| {
        train_ssmp(&spec(4, 3, 8), &train, &val, &cfg(20, seed), &mut Silent)
            .unwrap()
            .0
    };
    let (a, b, c) = (run(5), run(5), run(6));
    assert_eq!(a.lstm_w_ih, b.lstm_w_ih);
    assert_eq!(a.g3_w, b.g3_w);
    assert_ne!(a.g3_w, c.g3_w);
}

#[test]
fn early_stopping_keeps_the_best_weights() {
    let trajs: Vec<Trajectory> = (0..3).map(|s| synthetic(500, s, 1.0)).collect();
    let (train, val) = split_by_trajectory(trajs, 0.3, 1);
    let mut c = cfg(100_000, 2);
    c.eval_every = 10;
    c.patience = 2;
    // A learning rate this large cannot keep improving: the loop must stop on its own.
    c.learning_rate = 0.05;
    let mut rec = Record::default();
    let (_, report) = train_ssmp(&spec(4, 3, 8), &train, &val, &c, &mut rec).unwrap();
    assert_eq!(report.stopped, StopReason::EarlyStopping);
    let min = rec
        .0
        .iter()
        .map(|p| p.validation_loss)
        .fold(f64::INFINITY, f64::min);
    assert_eq!(report.best_validation_loss, min);
}

#[test]
fn baseline_trains_and_rolls() {
    let trajs: Vec<Trajectory> = (0..4).map(|s| synthetic(1000, s, 1.0)).collect();
    let (train, val) = split_by_trajectory(trajs, 0.25, 3);
    let mut meta = controller::model::ModelMeta::new(8, 5, 8, 20);
    controller::train::data::fit_normalization(&mut meta, &train, &[1150.0, 1750.0]).unwrap();
    let mut rec = Record::default();
    let spec = BaselineSpec {
        history_len: 8,
        hidden: 32,
        period_ms: 20,
        input_min: meta.input_min,
        input_max: meta.input_max,
    };
    let (b, report) = train_baseline(&spec, &train, &val, &cfg(300, 4), &mut rec).unwrap();
    assert!(report.best_validation_loss < 0.25 * rec.0[0].validation_loss);
    let dir = std::env::temp_dir().join(format!("controller-baseline-{}", std::process::id()));
    b.save(&dir).unwrap();
    let b2 = controller::train::baseline::StepMlp::load(&dir).unwrap();
    let test = synthetic(600, 99, 1.0);
    let a1 = baseline_armse(&b, &test, 8, 5).unwrap();
    let a2 = baseline_armse(&b2, &test, 8, 5).unwrap();
    assert_eq!(a1, a2);
    assert!(a1.armse.iter().all(|v| v.is_finite() && *v > 0.0));
    // Errors name the file.
    let e = controller::train::baseline::StepMlp::load(&dir.join("missing"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("baseline.json"), "{e}");
}

/// The SSMP trained on the unit-gain plant that the load-change tests start from; trained once
/// (training is deterministic for its seed) and shared by those tests.
fn unit_gain_model() -> &'static SsmpWeights {
    static WEIGHTS: OnceLock<SsmpWeights> = OnceLock::new();
    WEIGHTS.get_or_init(|| {
        let trajs: Vec<Trajectory> = (0..6).map(|s| synthetic(1500, s, 1.0)).collect();
        let (train, val) = split_by_trajectory(trajs, 0.2, 3);
        let (w, _) = train_ssmp(&spec(8, 5, 32), &train, &val, &cfg(300, 9), &mut Silent).unwrap();
        w
    })
}

#[test]
fn hybrid_learns_a_changed_plant() {
    let model = Ssmp::new(unit_gain_model(), Isa::detect());
    // The plant with 30 % less valve gain (a heavy load).
    let loaded = synthetic(2000, 55, 0.7);
    let online = OnlineConfig {
        loops_per_tick: 10,
        ..OnlineConfig::with_learning_rate(0.01)
    };
    let r = hybrid_armse(&model, &online, &loaded, Isa::detect());
    assert_eq!(r.diverged, 0);
    for j in 0..JOINTS {
        assert!(
            r.hybrid.armse[j] < r.offline.armse[j],
            "joint {j}: hybrid {} offline {}",
            r.hybrid.armse[j],
            r.offline.armse[j]
        );
        // The drift estimate runs on the same predictions: finite, and moving them.
        assert!(
            r.drift.armse[j].is_finite(),
            "joint {j}: drift {}",
            r.drift.armse[j]
        );
        assert_ne!(
            r.drift.armse[j], r.hybrid.armse[j],
            "joint {j}: the drift estimate did nothing"
        );
    }
}

#[test]
fn a_hindsight_linear_fit_removes_a_gain_change() {
    let model = Ssmp::new(unit_gain_model(), Isa::detect());
    // 30 % less valve gain: at a fixed gear the residual is linear in the openings. 6000 ticks,
    // so that the first half sees every gear (measured: 71 / 70 / 79 % whole run, 58 / 48 / 73 %
    // first half to second).
    let loaded = synthetic(6000, 56, 0.7);
    let r = hindsight_linear(&model, &loaded, 10.0);
    let dec = |a: &[f64; 3], b: &[f64; 3], j: usize| 100.0 * (1.0 - b[j] / a[j]);
    for j in 0..JOINTS {
        let whole = dec(&r.offline.armse, &r.in_sample.armse, j);
        let held = dec(&r.second_half_offline.armse, &r.second_half.armse, j);
        println!("joint {j}: whole run {whole:.0} %, first half -> second {held:.0} %");
        assert!(
            whole > 50.0 && held > 30.0,
            "joint {j}: {whole:.0} % / {held:.0} %"
        );
    }
    // Scored on the same ticks as G alone.
    assert_eq!(r.offline.series.len(), r.in_sample.series.len());
    assert_eq!(
        r.second_half.series.len(),
        r.second_half_offline.series.len()
    );
}
