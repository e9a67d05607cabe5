//! The noise floor of the prediction ARMSE (eq. 13) on this plant. It runs the open-loop
//! excitation of `gateway eval` (collect mode, one gear, 60 s) and records, at every tick, the
//! estimator's angles (what the model is trained on and scored against) beside the plant's
//! true angles. The true future scored as a "prediction" against the measured one is a figure
//! no model can beat on average: it is the sensors' noise and quantisation seen through the
//! estimator's fit. The run is repeated with the inclinometers' noise off, which leaves the
//! quantisation, the sensor filters and the fit.
//!
//! `cargo run --release -p gateway --example noise_floor -- [DURATION_S]`
#![allow(clippy::needless_range_loop)]

use std::path::Path;

use controller::train::data::Trajectory;
use controller::train::eval::{JointArmse, horizon_rmse};
use drivers::link::ModeRequest;
use gateway::training::eval::scored_armse;
use gateway_core::config::{CollectSchedule, GatewayConfig, Gear};
use gateway_core::control::ControlLaw;
use gateway_core::core::GatewayOptions;
use gateway_core::record::{CommandSource, Mode, Record};
use gateway_core::sim::Simulation;

fn run(cfg: &GatewayConfig, gear: Gear, seed: u64, duration_s: f64) -> anyhow::Result<String> {
    let mut cfg = cfg.clone();
    cfg.collect.schedule = CollectSchedule::OpenLoop;
    cfg.collect.vary_gears = false;
    cfg.collect.gear = gear;
    cfg.collect.seed = seed;
    let law = ControlLaw::Pid(ControlLaw::pid(&cfg)?);
    let mut sim = Simulation::new(&cfg, law, GatewayOptions::default())?;
    sim.run_for(1.0, &mut |_| {});
    let t0 = sim.now_ns();
    sim.gateway_mut().request_mode(t0, ModeRequest::Collect);
    let end = t0 + (duration_s * 1e9) as u64;
    let mut cells = Vec::new();
    let mut truth: Vec<[f32; 3]> = Vec::new();
    let mut scored = Vec::new();
    while sim.now_ns() < end {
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
        if s.mode != Mode::Collect || !s.x.iter().all(|v| v.is_finite()) {
            continue;
        }
        cells.push(gateway::training::logs::cell_of(&s));
        truth.push(sim.machine().physics().outputs().q.map(|v| v as f32));
        scored.push(src == CommandSource::CollectOpenLoop);
    }
    let traj = Trajectory {
        label: "noise".into(),
        cells,
    };
    let n = 10;
    let mut pred = vec![0.0f32; 3 * n];
    let mut series = Vec::new();
    for t in 20..traj.cells.len().saturating_sub(n + 1) {
        for i in 0..n {
            pred[i * 3..i * 3 + 3].copy_from_slice(&truth[t + 1 + i]);
        }
        series.push((t, horizon_rmse(&traj, t, &pred, n)));
    }
    let a = JointArmse {
        armse: [f64::NAN; 3],
        series,
    };
    let floor = scored_armse(&a, &scored);
    let mut rms = [0.0f64; 3];
    for k in 0..truth.len() {
        for j in 0..3 {
            rms[j] += f64::from(traj.q(k)[j] - truth[k][j]).powi(2);
        }
    }
    let rms = rms.map(|v| (v / truth.len() as f64).sqrt());
    Ok(format!(
        "\"truth_armse_rad\":[{:.3e},{:.3e},{:.3e}],\"rms_measured_minus_true_rad\":[{:.3e},{:.3e},{:.3e}]",
        floor[0], floor[1], floor[2], rms[0], rms[1], rms[2]
    ))
}

fn main() -> anyhow::Result<()> {
    let duration_s: f64 = std::env::args().nth(1).map_or(Ok(60.0), |a| a.parse())?;
    let cfg = GatewayConfig::from_toml_str("include = \"demo.toml\"\n", Path::new("configs"))?;
    let mut quiet = cfg.clone();
    let p = quiet
        .plant
        .as_mut()
        .ok_or_else(|| anyhow::anyhow!("no [plant]"))?;
    p.sensors.boom_inclinometer.noise_std_deg = 0.0;
    p.sensors.arm_inclinometer.noise_std_deg = 0.0;
    for (gear, seed) in [(Gear::Low, 1000), (Gear::Medium, 1002), (Gear::High, 1004)] {
        println!(
            "{{\"gear\":\"{gear:?}\",\"noisy\":{{{}}},\"noise_off\":{{{}}}}}",
            run(&cfg, gear, seed, duration_s)?,
            run(&quiet, gear, seed, duration_s)?
        );
    }
    Ok(())
}
