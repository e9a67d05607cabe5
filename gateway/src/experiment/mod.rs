//! `gateway experiment paper`: the paper's experiments (§IV-C, figures "noload", "load",
//! "grasp", the mean against the first element) and the ablations it lacks, in lockstep
//! simulated time on the simulated excavator, each run through the same gateway core as the
//! demo. Writes `README.md` (tables, one paragraph per claim: holds or not, with the numbers),
//! PNG figures, and `results.json` with every number (also the `--json` line).
//!
//! - [`scenario`]: one run (config overrides, controller, reference, payload) and its series;
//! - [`metrics`]: the figures of a run;
//! - [`plots`]: the PNGs.

pub mod metrics;
pub mod plots;
pub mod scenario;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use gateway_core::GatewayError;
use metrics::Metrics;
use plots::{Line, Panel};
use scenario::{Law, Reference, RunResult, RunSpec};

/// The reversal's excursion per joint (deg): swing, boom, arm move away from the start pose
/// together for 5 s, reverse together, and come back (the paper's "highest power demand").
pub const REVERSAL_DELTA_DEG: [f64; 3] = [40.0, 10.0, 30.0];
/// The time of the reversal (s), as in the paper.
pub const REVERSE_S: f64 = 5.0;
/// Hold after the return (s).
pub const HOLD_S: f64 = 5.0;
/// Payloads of the load sweep (kg). 3 t is the simulated machine's `plant.bodies.max_payload_kg`
/// ([E] in configs/excavator-22t.toml), the largest load it can carry: its rated lift here.
pub const PAYLOADS_KG: [f64; 3] = [0.0, 1500.0, 3000.0];

/// What to run.
#[derive(Debug, Clone)]
pub struct Options {
    /// Fewer runs (CI): no-load and one payload with NMPC, PID low and high; the task.
    pub quick: bool,
    /// The `configs/` directory (demo config, machine, model, task).
    pub configs: PathBuf,
    /// Where the report goes.
    pub out: PathBuf,
}

/// A claim of the paper (or of the control issue) checked against the numbers.
#[derive(Debug, Clone)]
pub struct Claim {
    /// Short key.
    pub key: String,
    /// What is claimed.
    pub text: &'static str,
    /// Whether it holds here.
    pub holds: bool,
    /// The numbers.
    pub evidence: String,
}

/// What the experiment produced.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// Every number, keyed by experiment, controller and metric.
    pub json: Value,
    /// The claims.
    pub claims: Vec<Claim>,
    /// The report.
    pub readme: PathBuf,
}

fn reversal(payload_kg: f64) -> Reference {
    Reference::Reversal {
        delta_rad: REVERSAL_DELTA_DEG.map(f64::to_radians),
        reverse_s: REVERSE_S,
        hold_s: HOLD_S,
        payload_kg,
        payload_at_s: REVERSE_S,
    }
}

fn spec(law: Law, reference: Reference, overrides: &[(&str, &str)]) -> RunSpec {
    RunSpec {
        law,
        reference,
        overrides: overrides
            .iter()
            .map(|(k, v)| ((*k).to_string(), (*v).to_string()))
            .collect(),
    }
}

struct Done {
    run: RunResult,
    m: Metrics,
}

fn go(opts: &Options, s: RunSpec, period_s: f64) -> Result<Done, GatewayError> {
    let run = scenario::run(&opts.configs, &s)?;
    let m = metrics::compute(&run, period_s);
    tracing::info!(
        law = %s.law.key(),
        reference = ?s.reference,
        overrides = ?s.overrides,
        rmse_deg = ?m.rmse_deg,
        energy_kj = m.energy_kj,
        "experiment run"
    );
    Ok(Done { run, m })
}

fn num(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

fn metrics_json(m: &Metrics) -> Value {
    json!({
        "rmse_deg": m.rmse_deg.map(num),
        "max_error_deg": m.max_error_deg.map(num),
        "settle_s": m.settle_s.map(num),
        "overshoot_deg": m.overshoot_deg.map(num),
        "flow_efficiency": num(m.flow_efficiency),
        "energy_kj": num(m.energy_kj),
        "boom_oscillation_deg": num(m.boom_oscillation_deg),
        "gear_share": m.gear_share.map(num),
        "boom_command_activity_per_s": num(m.boom_command_activity),
        "reverse_motion_s": m.reverse_motion_s.map(num),
        "lost_control": m.lost_control,
        "armse_rad": m.armse_rad.map(|a| a.map(num)),
        "task_time_s": m.task_time_s.map(num),
        "task_completed": m.task_completed,
        "waypoint_final_error_rad": m.waypoint_errors_rad.iter().copied().map(num).collect::<Vec<_>>(),
        "waypoint_settle_s": m.waypoint_settle_s.iter().copied().map(num).collect::<Vec<_>>(),
        "faults": m.faults,
    })
}

fn fmt3(v: [f64; 3], p: usize) -> String {
    format!("{:.p$} / {:.p$} / {:.p$}", v[0], v[1], v[2])
}

fn opt(v: Option<f64>, p: usize) -> String {
    v.map_or_else(|| "never".into(), |v| format!("{v:.p$}"))
}

fn reversal_table(rows: &[(String, &Metrics)]) -> String {
    let mut s = String::from(
        "| controller | RMSE swing / boom / arm (deg) | max error (deg) | settle (s) | overshoot (deg) | E | energy (kJ) | gears l/m/h | lost control |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for (name, m) in rows {
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {} | {} | {:.3} | {:.1} | {} | {} |",
            fmt3(m.rmse_deg, 2),
            fmt3(m.max_error_deg, 2),
            opt(m.settle_s, 2),
            fmt3(m.overshoot_deg, 2),
            m.flow_efficiency,
            m.energy_kj,
            fmt3(m.gear_share.map(|v| v * 100.0), 0),
            if m.lost_control {
                format!(
                    "yes (reverse {:.2} s)",
                    m.reverse_motion_s.iter().fold(0.0f64, |a, b| a.max(*b))
                )
            } else {
                "no".into()
            }
        );
    }
    s
}

fn task_table(rows: &[(String, &Metrics)]) -> String {
    let mut s = String::from(
        "| controller | completed | task time (s) | energy (kJ) | final errors (rad) | boom oscillation (deg) | gears l/m/h (%) | faults |\n|---|---|---|---|---|---|---|---|\n",
    );
    for (name, m) in rows {
        let errs: Vec<String> = m
            .waypoint_errors_rad
            .iter()
            .map(|e| format!("{e:.4}"))
            .collect();
        let _ = writeln!(
            s,
            "| {name} | {} | {} | {:.1} | {} | {:.3} | {} | {} |",
            m.task_completed.unwrap_or(false),
            opt(m.task_time_s, 1),
            m.energy_kj,
            errs.join(" "),
            m.boom_oscillation_deg,
            fmt3(m.gear_share.map(|v| v * 100.0), 0),
            if m.faults.is_empty() {
                "none".to_string()
            } else {
                m.faults.join(", ")
            },
        );
    }
    s
}

/// Where the engine's energy went on each run (kJ), from the plant's energy account.
fn energy_table(rows: &[(String, &RunResult)]) -> String {
    let mut s = String::from(
        "| controller | engine | pump hydraulic | meter-in | meter-out | swing crossover relief (braking) | other reliefs | friction | peak swing rate (rad/s) |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for (name, r) in rows {
        let e = &r.energy;
        let swing = e.line_relief_by_joint_j[0];
        let other = e.relief_j + e.line_relief_j - swing;
        let _ = writeln!(
            s,
            "| {name} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} ({:.1}) | {:.1} | {:.1} | {:.2} |",
            e.pump_shaft_j / 1e3,
            e.pump_hydraulic_j / 1e3,
            e.meter_in_j / 1e3,
            e.meter_out_j / 1e3,
            swing / 1e3,
            e.swing_relief_braking_j / 1e3,
            other / 1e3,
            e.friction_j / 1e3,
            r.peak_swing_rate_rad_s,
        );
    }
    s
}

fn joint_panels(runs: &[(String, &RunResult)], with_rpm: bool) -> Vec<Panel> {
    let names = ["swing", "boom", "arm"];
    let mut panels: Vec<Panel> = (0..3)
        .map(|j| {
            let mut lines = Vec::new();
            if let Some((first, r)) = runs.first() {
                let s = &r.series;
                lines.push(Line {
                    label: format!("reference ({first} run)"),
                    color: 0,
                    dashed: true,
                    points: s
                        .t
                        .iter()
                        .zip(&s.r)
                        .map(|(t, r)| (*t, r[j].to_degrees()))
                        .collect(),
                });
            }
            for (k, (name, r)) in runs.iter().enumerate() {
                let s = &r.series;
                lines.push(Line {
                    label: name.clone(),
                    color: k + 1,
                    dashed: false,
                    points: s
                        .t
                        .iter()
                        .zip(&s.q)
                        .map(|(t, q)| (*t, q[j].to_degrees()))
                        .collect(),
                });
            }
            Panel {
                title: format!("{} angle", names[j]),
                y_desc: "angle (deg)".into(),
                log_y: false,
                lines,
            }
        })
        .collect();
    if with_rpm {
        panels.push(Panel {
            title: "engine speed request".into(),
            y_desc: "rpm".into(),
            log_y: false,
            lines: runs
                .iter()
                .enumerate()
                .map(|(k, (name, r))| Line {
                    label: name.clone(),
                    color: k + 1,
                    dashed: false,
                    points: r
                        .series
                        .t
                        .iter()
                        .zip(&r.series.u)
                        .map(|(t, u)| (*t, u[3]))
                        .collect(),
                })
                .collect(),
        });
    }
    panels
}

/// Runs the experiments and writes the report into `opts.out`.
///
/// # Errors
/// A run that cannot be built (config, model, plant), or the report cannot be written.
#[allow(clippy::too_many_lines)]
pub fn paper(opts: &Options) -> Result<Outcome, GatewayError> {
    std::fs::create_dir_all(&opts.out)?;
    let period_s = scenario::config(&opts.configs, Law::Nmpc, &[])?.period_ns() as f64 * 1e-9;
    let pids: &[&'static str] = if opts.quick {
        &["low", "high"]
    } else {
        &["low", "medium", "high"]
    };
    let mut out = serde_json::Map::new();
    let mut md = String::new();
    let mut claims = Vec::new();
    let _ = writeln!(
        md,
        "# The paper's experiments on the simulated excavator\n\nGenerated by `gateway experiment paper{}` (lockstep simulated time, the demo config, the shipped model). Reversal runs: swing, boom and arm move away from the start pose by {:?} deg in {REVERSE_S} s, reverse together at {REVERSE_S} s, come back, hold {HOLD_S} s; a payload, where there is one, is attached at {REVERSE_S} s. Settle: every joint within {} rad of the final target for the rest of the run. Lost control: a tracking error over {:.1} deg, or a joint moving against its moving reference for {} s or longer.\n",
        if opts.quick { " --quick" } else { "" },
        REVERSAL_DELTA_DEG,
        metrics::SETTLE_TOL_RAD,
        metrics::LOST_ERROR_RAD.to_degrees(),
        metrics::REVERSE_MIN_S,
    );

    // a. No load.
    let mut a_runs: Vec<(String, Done)> = Vec::new();
    a_runs.push((
        "NMPC".into(),
        go(opts, spec(Law::Nmpc, reversal(0.0), &[]), period_s)?,
    ));
    for g in pids {
        a_runs.push((
            format!("PID {g}"),
            go(opts, spec(Law::Pid(g), reversal(0.0), &[]), period_s)?,
        ));
    }
    let rows: Vec<(String, &Metrics)> = a_runs.iter().map(|(n, d)| (n.clone(), &d.m)).collect();
    let _ = writeln!(
        md,
        "## a. No load (figure \"noload\")\n\n{}\n![noload](noload.png)\n",
        reversal_table(&rows)
    );
    plots::panels_png(
        &opts.out.join("noload.png"),
        "No load: direction reversal at 5 s",
        "time (s)",
        &joint_panels(
            &a_runs
                .iter()
                .map(|(n, d)| (n.clone(), &d.run))
                .collect::<Vec<_>>(),
            true,
        ),
    )?;
    out.insert(
        "a_noload".into(),
        Value::Object(
            a_runs
                .iter()
                .map(|(_, d)| (d.run.spec.law.key(), metrics_json(&d.m)))
                .collect(),
        ),
    );
    let find = |runs: &[(String, Done)], key: &str| -> Option<Metrics> {
        runs.iter()
            .find(|(_, d)| d.run.spec.law.key() == key)
            .map(|(_, d)| d.m.clone())
    };
    let nm = find(&a_runs, "nmpc").expect("nmpc ran");
    let low = find(&a_runs, "pid_low").expect("pid low ran");
    let high = find(&a_runs, "pid_high").expect("pid high ran");
    claims.extend(tracking_claims("noload", &nm, &low, &high));

    // b. Under load.
    let payloads: &[f64] = if opts.quick {
        &[3000.0]
    } else {
        &PAYLOADS_KG[1..]
    };
    let mut b_json = serde_json::Map::new();
    let _ = writeln!(
        md,
        "## b. Under load (figure \"load\")\n\nThe payload is attached at {REVERSE_S} s, when the reference reverses.\n"
    );
    let mut lost_pid_low = Vec::new();
    let mut lost_nmpc = Vec::new();
    for &kg in payloads {
        let mut runs: Vec<(String, Done)> = Vec::new();
        runs.push((
            "NMPC".into(),
            go(opts, spec(Law::Nmpc, reversal(kg), &[]), period_s)?,
        ));
        runs.push((
            "NMPC, online model off".into(),
            go(
                opts,
                spec(
                    Law::Nmpc,
                    reversal(kg),
                    &[("controller.online.enabled", "false")],
                ),
                period_s,
            )?,
        ));
        for g in pids {
            runs.push((
                format!("PID {g}"),
                go(opts, spec(Law::Pid(g), reversal(kg), &[]), period_s)?,
            ));
        }
        let rows: Vec<(String, &Metrics)> = runs.iter().map(|(n, d)| (n.clone(), &d.m)).collect();
        let fig = format!("load_{}kg.png", kg as u64);
        let _ = writeln!(
            md,
            "### {:.1} t\n\n{}\n![load {kg} kg]({fig})\n",
            kg / 1000.0,
            reversal_table(&rows)
        );
        let plotted: Vec<(String, &RunResult)> = runs
            .iter()
            .filter(|(n, _)| !n.contains("off"))
            .map(|(n, d)| (n.clone(), &d.run))
            .collect();
        plots::panels_png(
            &opts.out.join(&fig),
            &format!("Payload {:.1} t attached at 5 s", kg / 1000.0),
            "time (s)",
            &joint_panels(&plotted, true),
        )?;
        // Prediction ARMSE over time, hybrid against offline.
        let armse_fig = format!("load_{}kg_armse.png", kg as u64);
        let names = ["swing", "boom", "arm"];
        let panels: Vec<Panel> = (0..3)
            .map(|j| Panel {
                title: format!(
                    "{} prediction RMSE over the horizon (1 s moving mean)",
                    names[j]
                ),
                y_desc: "RMSE (rad)".into(),
                log_y: true,
                lines: runs
                    .iter()
                    .filter(|(n, _)| n.starts_with("NMPC"))
                    .enumerate()
                    .map(|(k, (n, d))| Line {
                        label: if n.contains("off") {
                            "offline (G)".into()
                        } else {
                            "hybrid (G + H)".into()
                        },
                        color: k + 1,
                        dashed: false,
                        points: d.m.rmse_over_time.iter().map(|(t, e)| (*t, e[j])).collect(),
                    })
                    .collect(),
            })
            .collect();
        plots::panels_png(
            &opts.out.join(&armse_fig),
            &format!("Prediction error, payload {:.1} t at 5 s", kg / 1000.0),
            "time (s)",
            &panels,
        )?;
        let _ = writeln!(md, "![prediction ARMSE {kg} kg]({armse_fig})\n");
        let nm = find(&runs, "nmpc").expect("nmpc ran");
        let off = runs
            .iter()
            .find(|(n, _)| n.contains("off"))
            .map(|(_, d)| d.m.clone())
            .expect("off ran");
        let low = find(&runs, "pid_low").expect("pid low ran");
        let high = find(&runs, "pid_high").expect("pid high ran");
        if low.lost_control {
            lost_pid_low.push(kg);
        }
        if nm.lost_control {
            lost_nmpc.push(kg);
        }
        if let (Some(h), Some(o)) = (nm.armse_rad, off.armse_rad) {
            let dec = [0, 1, 2].map(|j| 100.0 * (1.0 - h[j] / o[j]));
            let _ = writeln!(
                md,
                "Prediction ARMSE of the NMPC's own horizon, hybrid against offline (swing / boom / arm): {:.2e} / {:.2e} / {:.2e} against {:.2e} / {:.2e} / {:.2e} rad, a decrease of {} %. (Closed loop: the two runs move differently, so this compares each model on its own trajectory.)\n",
                h[0],
                h[1],
                h[2],
                o[0],
                o[1],
                o[2],
                fmt3(dec, 0)
            );
        }
        claims.extend(tracking_claims(
            &format!("load_{}kg", kg as u64),
            &nm,
            &low,
            &high,
        ));
        let mut per = serde_json::Map::new();
        for (n, d) in &runs {
            let key = if n.contains("off") {
                "nmpc_online_off".to_string()
            } else {
                d.run.spec.law.key()
            };
            per.insert(key, metrics_json(&d.m));
        }
        b_json.insert(format!("{}", kg as u64), Value::Object(per));
    }
    out.insert("b_load".into(), Value::Object(b_json));
    claims.push(Claim {
        key: "load_pid_low_loses_nmpc_keeps".into(),
        text: "Where the PID at low gear loses control under load, the NMPC does not (vacuous if the PID never loses it)",
        holds: lost_pid_low.iter().all(|kg| !lost_nmpc.contains(kg)),
        evidence: format!("PID low lost control at {lost_pid_low:?} kg, the NMPC at {lost_nmpc:?} kg"),
    });

    // d. The scrap-handling task.
    let task_pids: &[&'static str] = &["low", "medium", "high"];
    let mut d_runs: Vec<(String, Done)> = Vec::new();
    d_runs.push((
        "NMPC".into(),
        go(opts, spec(Law::Nmpc, Reference::Task, &[]), period_s)?,
    ));
    for g in task_pids {
        d_runs.push((
            format!("PID {g}"),
            go(opts, spec(Law::Pid(g), Reference::Task, &[]), period_s)?,
        ));
    }
    let rows: Vec<(String, &Metrics)> = d_runs.iter().map(|(n, d)| (n.clone(), &d.m)).collect();
    let _ = writeln!(
        md,
        "## d. Scrap handling with 1.5 t (figure \"grasp\")\n\n{}\n![grasp](grasp.png)\n",
        task_table(&rows)
    );
    let energy_rows: Vec<(String, &RunResult)> =
        d_runs.iter().map(|(n, d)| (n.clone(), &d.run)).collect();
    let _ = writeln!(
        md,
        "Where the engine's energy went (kJ, the plant's energy account; \"braking\" is the part \
         booked while the house decelerates):\n\n{}",
        energy_table(&energy_rows)
    );
    plots::panels_png(
        &opts.out.join("grasp.png"),
        "Scrap handling, 1.5 t picked up at the grasp point",
        "time (s)",
        &joint_panels(
            &d_runs
                .iter()
                .map(|(n, d)| (n.clone(), &d.run))
                .collect::<Vec<_>>(),
            true,
        ),
    )?;
    out.insert(
        "d_task".into(),
        Value::Object(
            d_runs
                .iter()
                .map(|(_, d)| (d.run.spec.law.key(), metrics_json(&d.m)))
                .collect(),
        ),
    );
    claims.extend(task_claims(
        &d_runs
            .iter()
            .map(|(_, d)| (d.run.spec.law.key(), d.m.clone()))
            .collect::<Vec<_>>(),
    ));

    if !opts.quick {
        // c. Mean against first, move blocking.
        // With blocking = "hold" every element of the sequence is the same opening, so the mean
        // and the first element only differ without it (the paper's setting).
        let variants: [(&str, &[(&str, &str)]); 3] = [
            ("mean, blocking hold (default)", &[]),
            (
                "mean, no blocking (paper)",
                &[("controller.nmpc.blocking", "\"none\"")],
            ),
            (
                "first element, no blocking",
                &[
                    ("controller.nmpc.blocking", "\"none\""),
                    ("controller.nmpc.output", "\"first\""),
                ],
            ),
        ];
        let mut c_json = serde_json::Map::new();
        let mut rows_rev = Vec::new();
        let mut rows_task = Vec::new();
        for (name, ov) in variants {
            let r = go(opts, spec(Law::Nmpc, reversal(0.0), ov), period_s)?;
            let t = go(opts, spec(Law::Nmpc, Reference::Task, ov), period_s)?;
            c_json.insert(
                name.into(),
                json!({"noload": metrics_json(&r.m), "task": metrics_json(&t.m)}),
            );
            rows_rev.push((name.to_string(), r.m));
            rows_task.push((name.to_string(), t.m));
        }
        let rr: Vec<(String, &Metrics)> = rows_rev.iter().map(|(n, m)| (n.clone(), m)).collect();
        let rt: Vec<(String, &Metrics)> = rows_task.iter().map(|(n, m)| (n.clone(), m)).collect();
        let _ = writeln!(
            md,
            "## c. Mean of the sequence against its first element; move blocking\n\nNo load:\n\n{}\nTask:\n\n{}\nBoom command activity (mean |Δu| per second), no load: {}.\n",
            reversal_table(&rr),
            task_table(&rt),
            rows_rev
                .iter()
                .map(|(n, m)| format!("{n} {:.2}", m.boom_command_activity))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let mean = &rows_rev[1].1;
        let first = &rows_rev[2].1;
        claims.push(Claim {
            key: "mean_more_stable_than_first".into(),
            text: "The mean of the optimised sequence gives more stable control than its first element (both without move blocking)",
            holds: mean.boom_command_activity <= first.boom_command_activity
                && mean.boom_oscillation_deg <= first.boom_oscillation_deg + 1e-9,
            evidence: format!(
                "boom command activity {:.2} vs {:.2} /s, boom oscillation {:.3} vs {:.3} deg, RMSE {} vs {} deg",
                mean.boom_command_activity,
                first.boom_command_activity,
                mean.boom_oscillation_deg,
                first.boom_oscillation_deg,
                fmt3(mean.rmse_deg, 2),
                fmt3(first.rmse_deg, 2)
            ),
        });
        out.insert("c_output_and_blocking".into(), Value::Object(c_json));

        // e. Ablations.
        let ablations: [(&str, &[(&str, &str)]); 7] = [
            ("default", &[]),
            ("warm start off", &[("controller.nmpc.warm_start", "false")]),
            ("warm start on", &[("controller.nmpc.warm_start", "true")]),
            (
                "10 GD iterations",
                &[("controller.nmpc.max_iterations", "10")],
            ),
            (
                "50 GD iterations",
                &[("controller.nmpc.max_iterations", "50")],
            ),
            (
                "online model off",
                &[("controller.online.enabled", "false")],
            ),
            (
                "disturbance estimate on",
                &[
                    ("controller.nmpc.disturbance_gain", "[0.05, 0.05, 0.05]"),
                    (
                        "controller.nmpc.disturbance_max_rad_s",
                        "[0.02, 0.02, 0.02]",
                    ),
                ],
            ),
        ];
        let mut e_json = serde_json::Map::new();
        let mut rows_load = Vec::new();
        let mut rows_task = Vec::new();
        for (name, ov) in ablations {
            let r = go(opts, spec(Law::Nmpc, reversal(3000.0), ov), period_s)?;
            let t = go(opts, spec(Law::Nmpc, Reference::Task, ov), period_s)?;
            e_json.insert(
                name.into(),
                json!({"load_3000kg": metrics_json(&r.m), "task": metrics_json(&t.m)}),
            );
            rows_load.push((name.to_string(), r.m));
            rows_task.push((name.to_string(), t.m));
        }
        let rl: Vec<(String, &Metrics)> = rows_load.iter().map(|(n, m)| (n.clone(), m)).collect();
        let rt: Vec<(String, &Metrics)> = rows_task.iter().map(|(n, m)| (n.clone(), m)).collect();
        let _ = writeln!(
            md,
            "## e. Ablations (not in the paper)\n\nReversal with 3 t:\n\n{}\nTask:\n\n{}",
            reversal_table(&rl),
            task_table(&rt)
        );
        out.insert("e_ablations".into(), Value::Object(e_json));
    }

    let _ = writeln!(md, "## Claims\n");
    for c in &claims {
        let _ = writeln!(
            md,
            "- **{}** — {}. {}.",
            if c.holds { "Holds" } else { "Does not hold" },
            c.text,
            c.evidence
        );
    }
    out.insert(
        "claims".into(),
        Value::Object(
            claims
                .iter()
                .map(|c| {
                    (
                        c.key.clone(),
                        json!({"holds": c.holds, "evidence": c.evidence}),
                    )
                })
                .collect(),
        ),
    );
    let readme = opts.out.join("README.md");
    std::fs::write(&readme, md)?;
    let json = Value::Object(out);
    std::fs::write(opts.out.join("results.json"), format!("{json:#}\n"))?;
    Ok(Outcome {
        json,
        claims,
        readme,
    })
}

fn tracking_claims(key: &str, nm: &Metrics, low: &Metrics, high: &Metrics) -> Vec<Claim> {
    let ratio = [0, 1, 2].map(|j| nm.rmse_deg[j] / high.rmse_deg[j].max(1e-9));
    vec![
        Claim {
            key: format!("{key}_rmse_within_10pct_of_pid_high"),
            text: "The NMPC tracks within 10 % of the PID at high gear (RMSE, every joint)",
            holds: ratio.iter().all(|r| *r <= 1.1),
            evidence: format!(
                "{key}: RMSE {} deg against {} deg (ratio {})",
                fmt3(nm.rmse_deg, 2),
                fmt3(high.rmse_deg, 2),
                fmt3(ratio, 2)
            ),
        },
        Claim {
            key: format!("{key}_e_at_least_pid_low"),
            text: "The NMPC's flow efficiency E is at least the PID's at low gear",
            holds: nm.flow_efficiency >= low.flow_efficiency - 1e-4,
            evidence: format!(
                "{key}: E {:.4} against {:.4}",
                nm.flow_efficiency, low.flow_efficiency
            ),
        },
        Claim {
            key: format!("{key}_energy_below_pid_high"),
            text: "The NMPC uses less engine energy than the PID at high gear",
            holds: nm.energy_kj < high.energy_kj,
            evidence: format!(
                "{key}: {:.1} kJ against {:.1} kJ",
                nm.energy_kj, high.energy_kj
            ),
        },
    ]
}

fn task_claims(runs: &[(String, Metrics)]) -> Vec<Claim> {
    let get = |k: &str| {
        runs.iter()
            .find(|(n, _)| n == k)
            .map(|(_, m)| m.clone())
            .expect("ran")
    };
    let nm = get("nmpc");
    let low = get("pid_low");
    let high = get("pid_high");
    let pids: Vec<&(String, Metrics)> = runs.iter().filter(|(n, _)| n.starts_with("pid")).collect();
    let fastest = pids
        .iter()
        .filter(|(_, m)| m.task_completed == Some(true))
        .min_by(|a, b| {
            a.1.task_time_s
                .partial_cmp(&b.1.task_time_s)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
    let t_nm = nm.task_time_s.unwrap_or(f64::INFINITY);
    let max_err = nm.waypoint_errors_rad.iter().fold(0.0f64, |a, b| a.max(*b));
    vec![
        Claim {
            key: "task_time_within_10pct_of_fastest_pid".into(),
            text: "On the task the NMPC finishes no slower than the fastest PID gear (within 10 %)",
            holds: nm.task_completed == Some(true)
                && fastest.is_some_and(|(_, m)| t_nm <= 1.1 * m.task_time_s.unwrap_or(0.0)),
            evidence: format!(
                "NMPC {:.1} s, fastest PID ({}) {:.1} s",
                t_nm,
                fastest.map_or("none", |(n, _)| n.as_str()),
                fastest.and_then(|(_, m)| m.task_time_s).unwrap_or(f64::NAN)
            ),
        },
        Claim {
            key: "task_energy_15pct_below_pid_high".into(),
            text: "On the task the NMPC uses at least 15 % less engine energy than the PID at high gear",
            holds: nm.energy_kj <= 0.85 * high.energy_kj,
            evidence: format!(
                "{:.1} kJ against {:.1} kJ ({:+.1} %)",
                nm.energy_kj,
                high.energy_kj,
                100.0 * (nm.energy_kj / high.energy_kj - 1.0)
            ),
        },
        Claim {
            key: "task_energy_not_above_pid_low".into(),
            text: "On the task the NMPC uses no more engine energy than the PID at low gear",
            holds: nm.energy_kj <= low.energy_kj,
            evidence: format!(
                "{:.1} kJ against {:.1} kJ ({:+.1} %)",
                nm.energy_kj,
                low.energy_kj,
                100.0 * (nm.energy_kj / low.energy_kj - 1.0)
            ),
        },
        Claim {
            key: "task_waypoints_within_0_01_rad".into(),
            text: "Every waypoint ends within 0.01 rad",
            holds: nm.task_completed == Some(true) && max_err <= 0.01,
            evidence: format!("largest final error {max_err:.4} rad"),
        },
        Claim {
            key: "task_boom_oscillation_at_most_0_2_deg".into(),
            text: "While a waypoint is held the boom oscillates at most 0.2 deg",
            holds: nm.boom_oscillation_deg <= 0.2,
            evidence: format!(
                "NMPC {:.3} deg; PID low / high {:.3} / {:.3} deg",
                nm.boom_oscillation_deg, low.boom_oscillation_deg, high.boom_oscillation_deg
            ),
        },
    ]
}

/// The directory holding the report of `--out` or the default.
#[must_use]
pub fn default_out() -> PathBuf {
    Path::new("docs").join("experiments")
}
