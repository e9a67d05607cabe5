//! Runs the demo task like `task_probe` and prints, every `EVERY` ticks, where the engine's
//! energy went in that interval (shaft, pump hydraulic, line reliefs, metering), beside the
//! swing's angle, rate and command: which phase of the task costs what, for tuning.
//!
//! `cargo run --release -p gateway --example energy_trace -- [EVERY] [--pid GEAR] [table.key=value ...]`

use std::path::Path;

use drivers::link::ModeRequest;
use gateway::experiment::scenario::{self, Law};
use gateway_core::core::GatewayOptions;
use gateway_core::record::{Mode, Record};
use gateway_core::sim::Simulation;

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let every: usize = match args.first().and_then(|a| a.parse().ok()).filter(|&e| e > 0) {
        Some(e) => {
            args.remove(0);
            e
        }
        None => 5,
    };
    // `--pid GEAR`: the PID baseline at that gear instead of the NMPC.
    let mut law = Law::Nmpc;
    if let Some(k) = args.iter().position(|a| a == "--pid") {
        let gear = args.get(k + 1).map(String::as_str);
        law = Law::Pid(match gear {
            Some("low") => "low",
            Some("medium") => "medium",
            Some("high") => "high",
            other => anyhow::bail!("--pid needs low, medium or high, not {other:?}"),
        });
        args.drain(k..k + 2);
    }
    let overrides = args
        .iter()
        .map(|a| {
            a.split_once('=')
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .ok_or_else(|| anyhow::anyhow!("{a}: table.key=value"))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let cfg = scenario::config(Path::new("configs"), law, &overrides)?;
    let task =
        gateway_core::task::TaskFile::load(&cfg.resolve_path(cfg.task.file.as_ref().unwrap()))?;
    let (law, _, _) = gateway_core::control::law_with_fallback(&cfg)?;
    let mut sim = Simulation::new(&cfg, law, GatewayOptions::default())?;
    let sim_cfg = cfg.sim.clone().unwrap();
    let mut sink = |_: &Record| {};
    sim.run_for(sim_cfg.settle_s, &mut sink);
    let (mut q, mut u, mut mode) = ([0.0f64; 3], [0.0f64; 4], Mode::Idle);
    let t = sim.now_ns();
    sim.gateway_mut().set_goal(t, task.goal);
    sim.gateway_mut().request_mode(t, ModeRequest::Run);
    sim.machine_mut().physics_mut().reset_energy();
    let mut last = *sim.machine().physics().energy();
    let mut q_last = [f64::NAN; 3];
    println!(
        "t_s q_swing qd_swing u_swing u_boom u_arm rpm | kJ: shaft hyd line_relief swing_brake meter_in meter_out"
    );
    let mut i = 0usize;
    loop {
        sim.step(&mut |r| match r {
            Record::State(s) => {
                q = [s.x[0], s.x[1], s.x[2]];
                mode = s.mode;
            }
            Record::Command(c) => u = c.u,
            _ => {}
        });
        i += 1;
        if i.is_multiple_of(every) {
            let e = *sim.machine().physics().energy();
            let qd = if q_last[0].is_finite() {
                (q[0] - q_last[0]) / (every as f64 * 0.02)
            } else {
                0.0
            };
            q_last = q;
            println!(
                "{:6.2} {:+.4} {:+.3} {:+.3} {:+.3} {:+.3} {:4.0} | {:6.2} {:6.2} {:6.2} {:6.2} {:6.2} {:6.2}",
                i as f64 * 0.02,
                q[0],
                qd,
                u[0],
                u[1],
                u[2],
                u[3],
                (e.pump_shaft_j - last.pump_shaft_j) * 1e-3,
                (e.pump_hydraulic_j - last.pump_hydraulic_j) * 1e-3,
                (e.line_relief_j - last.line_relief_j) * 1e-3,
                (e.swing_relief_braking_j - last.swing_relief_braking_j) * 1e-3,
                (e.meter_in_j - last.meter_in_j) * 1e-3,
                (e.meter_out_j - last.meter_out_j) * 1e-3,
            );
            last = e;
        }
        if sim.gateway_mut().task_done() || mode == Mode::Faulted || i > 9000 {
            break;
        }
    }
    Ok(())
}
