//! Runs the demo task in lockstep with config overrides and prints the figures the control
//! issue asks for: task time, engine energy, final errors, the boom's oscillation while a
//! waypoint is held, gear occupancy. For tuning; `gateway experiment paper` is the report.
//!
//! `cargo run --release -p gateway --example task_probe -- [BASE.toml] [table.key=value ...]`

use std::collections::BTreeMap;
use std::path::Path;

use gateway_core::config::GatewayConfig;
use gateway_core::core::GatewayOptions;
use gateway_core::record::Record;
use gateway_core::sim::Simulation;

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    let base = if args.first().is_some_and(|a| a.ends_with(".toml")) {
        args.remove(0)
    } else {
        "demo.toml".into()
    };
    let mut tables: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for a in &args {
        let (k, v) = a
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("{a}: key=value"))?;
        let (t, key) = k
            .rsplit_once('.')
            .ok_or_else(|| anyhow::anyhow!("{k}: table.key"))?;
        tables
            .entry(t.into())
            .or_default()
            .push(format!("{key} = {v}"));
    }
    let mut text = format!("include = \"{base}\"\n");
    for (t, kv) in &tables {
        text.push_str(&format!("[{t}]\n{}\n", kv.join("\n")));
    }
    let dir = Path::new("configs");
    let cfg = GatewayConfig::from_toml_str(&text, dir)?;
    let task =
        gateway_core::task::TaskFile::load(&cfg.resolve_path(cfg.task.file.as_ref().unwrap()))?;
    let (law, name, fb) = gateway_core::control::law_with_fallback(&cfg)?;
    anyhow::ensure!(fb.is_none(), "fallback: {fb:?}");
    let mut sim = Simulation::new(&cfg, law, GatewayOptions::default())?;
    let sim_cfg = cfg.sim.clone().unwrap();
    let mut q: Vec<[f64; 3]> = Vec::new();
    let mut r: Vec<[f64; 3]> = Vec::new();
    let mut rd: Vec<[f64; 3]> = Vec::new();
    let mut u: Vec<[f64; 4]> = Vec::new();
    let mut running = false;
    let mut cur_r = [f64::NAN; 3];
    let mut cur_rd = [0.0; 3];
    let mut cur_u = [0.0; 4];
    let report = sim.run_task(
        task.goal,
        sim_cfg.settle_s,
        sim_cfg.max_duration_s,
        &mut |rec| match rec {
            Record::Reference(x) => {
                cur_r = x.r_y;
                cur_rd = x.r_yd;
            }
            Record::Command(c) => cur_u = c.u,
            Record::State(s) => {
                if s.mode == gateway_core::record::Mode::Run {
                    running = true;
                }
                if running {
                    q.push([s.x[0], s.x[1], s.x[2]]);
                    r.push(cur_r);
                    rd.push(cur_rd);
                    u.push(cur_u);
                }
            }
            _ => {}
        },
    );
    if let Ok(path) = std::env::var("PROBE_CSV") {
        let mut t = String::from("i,q0,q1,q2,r0,r1,r2,u0,u1,u2,rpm\n");
        for i in 0..q.len() {
            t.push_str(&format!(
                "{i},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.3},{:.3},{:.3},{:.0}\n",
                q[i][0],
                q[i][1],
                q[i][2],
                r[i][0],
                r[i][1],
                r[i][2],
                u[i][0],
                u[i][1],
                u[i][2],
                u[i][3]
            ));
        }
        std::fs::write(path, t)?;
    }
    let e = *sim.machine().physics().energy();
    println!(
        "  kJ: shaft {:.0} hyd {:.0} unload {:.0} meter_in {:.0} meter_out {:.0} relief {:.0} leak {:.0} act_mech {:.0} friction {:.0} brake {:.0} endstop {:.0} compr {:.0} act_hyd {:.0} makeup {:.0} line_relief {:.0} (swing/boom/arm {:.1}/{:.1}/{:.1})",
        e.pump_shaft_j / 1e3,
        e.pump_hydraulic_j / 1e3,
        e.unloading_j / 1e3,
        e.meter_in_j / 1e3,
        e.meter_out_j / 1e3,
        e.relief_j / 1e3,
        e.leakage_j / 1e3,
        e.actuator_mechanical_j / 1e3,
        e.friction_j / 1e3,
        e.brake_j / 1e3,
        e.end_stop_j / 1e3,
        e.compression_j / 1e3,
        e.actuator_hydraulic_j / 1e3,
        e.makeup_j / 1e3,
        e.line_relief_j / 1e3,
        e.line_relief_by_joint_j[0] / 1e3,
        e.line_relief_by_joint_j[1] / 1e3,
        e.line_relief_by_joint_j[2] / 1e3
    );
    // Boom oscillation while its reference rests: half peak-to-peak of q - 0.5 s moving
    // average over 1 s windows.
    let n = q.len();
    let ma = |i: usize| -> f64 {
        let lo = i.saturating_sub(12);
        let hi = (i + 13).min(n);
        (lo..hi).map(|k| q[k][1]).sum::<f64>() / (hi - lo) as f64
    };
    let dev: Vec<f64> = (0..n).map(|i| q[i][1] - ma(i)).collect();
    let mut osc = 0.0f64;
    for s in 0..n.saturating_sub(50) {
        if (s..s + 50).all(|k| rd[k][1] == 0.0 && r[k][1] == r[s][1]) {
            let (mn, mx) = dev[s..s + 50]
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            osc = osc.max(0.5 * (mx - mn));
        }
    }
    let mut rmse = [0.0; 3];
    let mut cnt = 0.0;
    for i in 0..n {
        if r[i][0].is_finite() {
            for j in 0..3 {
                rmse[j] += (q[i][j] - r[i][j]).powi(2);
            }
            cnt += 1.0;
        }
    }
    let rmse = rmse.map(|v| (v / cnt).sqrt().to_degrees());
    let mut gears = [0usize; 3];
    for x in &u {
        let g = if x[3] < 1300.0 {
            0
        } else if x[3] < 1600.0 {
            1
        } else {
            2
        };
        gears[g] += 1;
    }
    let du: f64 = u.windows(2).map(|w| (w[1][1] - w[0][1]).abs()).sum::<f64>() / (n as f64 * 0.02);
    println!(
        "{name} completed {} time {:.1} s energy {:.0} kJ E {:.3} faults {:?}",
        report.completed,
        report.duration_s,
        report.engine_energy_j * 1e-3,
        report.flow_efficiency,
        report.fault_names
    );
    for w in &report.waypoints {
        println!(
            "  wp {} reached {} err {:.4} settle {:.2}",
            w.index, w.reached, w.final_error_rad, w.settle_s
        );
    }
    println!(
        "  boom osc {:.3} deg; rmse deg {:.2} {:.2} {:.2}; gears l/m/h {:.2} {:.2} {:.2}; boom |du|/s {:.3}; tick p50 {:.3} ms",
        osc.to_degrees(),
        rmse[0],
        rmse[1],
        rmse[2],
        gears[0] as f64 / n as f64,
        gears[1] as f64 / n as f64,
        gears[2] as f64 / n as f64,
        du,
        report.tick_ms_p50
    );
    Ok(())
}
