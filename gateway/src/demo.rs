//! `gateway demo`: the embedded default. The simulated excavator in-process (the lockstep shell
//! of [`gateway_core::sim`], as fast as the CPU allows, deterministic), the configured controller,
//! the scrap-handling task with the payload picked up at the grasp point; an MCAP log of the
//! whole run, a PNG of references against joints, a summary table and a JSON line.
//!
//! The controller is `[controller] mode` of the config. When that is the NMPC and its model
//! files are missing or unusable (before the training issue ships one), the demo runs the PID
//! baseline instead and says so in the table and in the JSON (`controller`,
//! `controller_fallback`), never silently.
//!
//! Beside it the demo runs the same task with the PID baseline at each fixed gear (no log, no
//! plot; the same plant, payload and settle), so the summary shows the NMPC's figures against
//! the baseline it has to beat (issue 12).
//!
//! `--live` serves the run over the Foxglove WebSocket protocol (`[live]`, [`gateway_core::live`]);
//! `--realtime` paces the simulation at 1x wall-clock speed so a person can watch it there.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::plot::PlotData;
use gateway_core::GatewayError;
use gateway_core::clock::SIM_EPOCH_UNIX_NS;
use gateway_core::config::GatewayConfig;
use gateway_core::core::GatewayOptions;
use gateway_core::live::{LiveCounters, LiveOptions, LiveServer};
use gateway_core::logging::{LogOptions, LogSummary, LogWriter};
use gateway_core::record::{Record, TaskEvent};
use gateway_core::sim::{Simulation, TaskReport};

/// What `gateway demo` did.
#[derive(Debug, Clone)]
pub struct DemoReport {
    /// The task's outcome (from the lockstep shell).
    pub task: TaskReport,
    /// Waypoint names from the task file.
    pub waypoint_names: Vec<String>,
    /// The controller that ran (`nmpc`, `pid`).
    pub controller: &'static str,
    /// Why the configured controller was replaced, if it was.
    pub controller_fallback: Option<String>,
    /// The log.
    pub log: LogSummary,
    /// The plot.
    pub png: PathBuf,
    /// Whether the plot has its labels (a font was found).
    pub png_labelled: bool,
    /// The same task with the PID baseline at low, medium and high gear.
    pub baselines: Vec<Baseline>,
    /// The live view's address and counters, if it was served.
    pub live: Option<(String, LiveCounters)>,
}

/// `gateway demo` options beyond the config.
#[derive(Debug, Clone, Copy, Default)]
pub struct DemoOptions {
    /// Serve the live view (`[live] listen`) while the demo runs.
    pub live: bool,
    /// Pace the simulation at 1x wall-clock speed.
    pub realtime: bool,
}

/// One PID baseline run of the demo task.
#[derive(Debug, Clone)]
pub struct Baseline {
    /// `pid_low`, `pid_medium`, `pid_high`.
    pub name: &'static str,
    /// Its outcome.
    pub task: TaskReport,
}

/// The largest final waypoint error of a run (rad; NaN without waypoints).
fn max_final_error(t: &TaskReport) -> f64 {
    t.waypoints
        .iter()
        .map(|w| w.final_error_rad)
        .fold(f64::NAN, f64::max)
}

/// The demo task with the PID at each gear.
fn baselines(
    cfg: &GatewayConfig,
    goal: &drivers::link::Goal,
    settle_s: f64,
    max_s: f64,
) -> Result<Vec<Baseline>, GatewayError> {
    use controller::config::Gear;
    let Some(pid) = &cfg.controller.pid else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for (name, gear) in [
        ("pid_low", Gear::Low),
        ("pid_medium", Gear::Medium),
        ("pid_high", Gear::High),
    ] {
        let mut c = cfg.clone();
        c.controller.pid = Some(controller::config::PidConfig {
            gear,
            ..pid.clone()
        });
        let law =
            gateway_core::control::ControlLaw::Pid(gateway_core::control::ControlLaw::pid(&c)?);
        let mut sim = Simulation::new(&c, law, GatewayOptions::default())?;
        let task = sim.run_task(*goal, settle_s, max_s, &mut |_| {});
        out.push(Baseline { name, task });
    }
    Ok(out)
}

/// Runs the demo with `cfg`, writing the log and the plot into `out_dir`, as fast as the CPU
/// allows and without the live view.
///
/// # Errors
/// Config (no `[plant]`, no task file), controller, log file, plot.
pub fn run(cfg: &GatewayConfig, out_dir: &Path) -> Result<DemoReport, GatewayError> {
    run_with(cfg, out_dir, DemoOptions::default())
}

/// [`run`] with the live view and real-time pacing as `opts` says.
///
/// # Errors
/// As [`run`]; the live view's address cannot be bound.
pub fn run_with(
    cfg: &GatewayConfig,
    out_dir: &Path,
    opts: DemoOptions,
) -> Result<DemoReport, GatewayError> {
    let task_file = cfg.task.file.as_ref().ok_or_else(|| {
        GatewayError::Config(gateway_core::error::ConfigError::Field {
            path: "task.file".into(),
            value: "(absent)".into(),
            rule: "the demo needs a waypoint task".into(),
        })
    })?;
    let task = gateway_core::task::TaskFile::load(&cfg.resolve_path(task_file))?;
    let sim_cfg = cfg.sim.clone().ok_or_else(|| {
        GatewayError::Config(gateway_core::error::ConfigError::Field {
            path: "sim".into(),
            value: "(absent)".into(),
            rule: "the demo needs a [sim] table (max_duration_s, settle_s)".into(),
        })
    })?;
    let baselines = baselines(cfg, &task.goal, sim_cfg.settle_s, sim_cfg.max_duration_s)?;
    let (law, controller, controller_fallback) = gateway_core::control::law_with_fallback(cfg)?;
    let mut sim = Simulation::new(cfg, law, GatewayOptions::default())?;

    let stamp =
        gateway_core::logging::utc_stamp(gateway_core::clock::unix_now_ns() / 1_000_000_000);
    let mcap_path = out_dir.join(format!("demo-{stamp}.mcap"));
    let png = out_dir.join(format!("demo-{stamp}.png"));
    let mut meta = gateway_core::logging::start_metadata(cfg, "demo");
    let mut ctl = BTreeMap::new();
    ctl.insert("controller".into(), controller.to_string());
    if let Some(f) = &controller_fallback {
        ctl.insert("fallback_reason".into(), f.clone());
    }
    ctl.insert(
        "model_sha256".into(),
        gateway_core::logging::model_hash(cfg).unwrap_or_else(|| "none".into()),
    );
    ctl.insert("task".into(), task.name.clone());
    meta.push(("controller".into(), ctl));
    let writer = LogWriter::create(LogOptions {
        path: mcap_path,
        compression: cfg.logging.compression,
        chunk_period_ms: cfg.logging.chunk_period_ms,
        queue_records: cfg.logging.queue_records as usize,
        bus_names: vec![cfg.transport.interface.clone()],
        unix_offset_ns: SIM_EPOCH_UNIX_NS,
        metadata: meta,
    })?;
    let sink = writer.sink();
    // Message times on the live view are wall-clock: Foxglove shows "now" while it runs.
    let live = if opts.live {
        let offset = gateway_core::clock::unix_now_ns().saturating_sub(sim.now_ns());
        Some(LiveServer::start(LiveOptions::from_config(cfg, offset)?)?)
    } else {
        None
    };
    let live_sink = live.as_ref().map(LiveServer::sink);
    if let Some(l) = &live {
        tracing::info!(
            url = %format!("ws://{}", l.local_addr()),
            realtime = opts.realtime,
            "demo served live: in Foxglove, Open connection → Foxglove WebSocket, then import configs/foxglove-layout.json"
        );
    }
    let pace = opts
        .realtime
        .then(|| (std::time::Instant::now(), sim.now_ns()));

    let mut plot = PlotData {
        title: format!("gateway demo: {} ({controller})", task.name),
        ..PlotData::default()
    };
    let deg = f64::to_degrees;
    let report = {
        let mut on_record = |r: &Record| {
            // The lockstep shell is faster than real time: wait for the writer rather than drop.
            sink.log_blocking(r);
            if let Some(l) = &live_sink {
                // The view is best effort: a full queue drops (counted), the run goes on.
                l.offer(r);
            }
            match r {
                Record::State(s) => {
                    if let Some((wall0, sim0)) = pace {
                        // One state record per tick: hold the simulation back to wall time.
                        let due =
                            wall0 + std::time::Duration::from_nanos(s.t_ns.saturating_sub(sim0));
                        let now = std::time::Instant::now();
                        if due > now {
                            std::thread::sleep(due - now);
                        }
                    }
                    let t = s.t_ns as f64 * 1e-9;
                    // Before the estimator has its window the angles are not valid: not plotted.
                    for j in (0..3).filter(|&j| s.valid[j]) {
                        plot.joints[j].q.push((t, deg(s.x[j])));
                    }
                }
                Record::Reference(rf) => {
                    let t = rf.t_ns as f64 * 1e-9;
                    for j in 0..3 {
                        plot.joints[j].r.push((t, deg(rf.r_y[j])));
                    }
                }
                Record::Task(tr) => {
                    if let TaskEvent::WaypointReached { index, .. } = tr.event {
                        plot.waypoints.push((tr.t_ns as f64 * 1e-9, index));
                    }
                }
                _ => {}
            }
        };
        sim.run_task(
            task.goal,
            sim_cfg.settle_s,
            sim_cfg.max_duration_s,
            &mut on_record,
        )
    };
    let mut fin = gateway_core::logging::summary_metadata(&sim.gateway().counters().rows(), &[]);
    fin.1
        .insert("task_completed".into(), report.completed.to_string());
    fin.1
        .insert("flow_efficiency".into(), report.flow_efficiency.to_string());
    fin.1
        .insert("engine_energy_j".into(), report.engine_energy_j.to_string());
    let log = writer.finish(vec![fin])?;
    let live = live.map(|l| (format!("ws://{}", l.local_addr()), l.finish()));
    let png_labelled = crate::plot::joints_png(&png, &plot)?;
    Ok(DemoReport {
        task: report,
        waypoint_names: task.waypoint_names,
        controller,
        controller_fallback,
        log,
        png,
        png_labelled,
        baselines,
        live,
    })
}

/// The summary table.
#[must_use]
pub fn table(r: &DemoReport) -> String {
    let t = &r.task;
    let mut s = String::new();
    s.push_str(&format!(
        "gateway demo: task {} in {:.1} s simulated ({:.0}x real time), controller {}{}\n\n",
        if t.completed {
            "COMPLETED"
        } else {
            "NOT COMPLETED"
        },
        t.duration_s,
        t.realtime_factor,
        r.controller,
        r.controller_fallback
            .as_ref()
            .map_or(String::new(), |f| format!(" (NMPC unavailable: {f})"))
    ));
    s.push_str("  #  waypoint        reached  final error (rad)  settle (s)\n");
    for w in &t.waypoints {
        let name = r
            .waypoint_names
            .get(usize::from(w.index))
            .map_or("?", String::as_str);
        s.push_str(&format!(
            "  {:<2} {:<15} {:<8} {:>17.4}  {:>10.2}\n",
            w.index,
            name,
            if w.reached { "yes" } else { "NO" },
            w.final_error_rad,
            w.settle_s
        ));
    }
    if !r.baselines.is_empty() {
        s.push_str(
            "\n  the same task         time (s)  energy (kJ)  max final error (rad)  completed\n",
        );
        let row = |name: &str, t: &TaskReport| {
            format!(
                "  {:<20} {:>9.1}  {:>11.1}  {:>21.4}  {}\n",
                name,
                t.duration_s,
                t.engine_energy_j * 1e-3,
                max_final_error(t),
                if t.completed { "yes" } else { "NO" }
            )
        };
        s.push_str(&row(&format!("{} (this run)", r.controller), t));
        for b in &r.baselines {
            s.push_str(&row(b.name, &b.task));
        }
    }
    s.push_str(&format!(
        "\n  flow efficiency      {:.3}\n  engine energy        {:.1} kJ\n  tick p50 / p99       {:.3} / {:.3} ms\n  faults               {}\n  MCAP                 {} ({} messages, {} bytes)\n  plot                 {}{}\n",
        t.flow_efficiency,
        t.engine_energy_j * 1e-3,
        t.tick_ms_p50,
        t.tick_ms_p99,
        if t.fault_names.is_empty() {
            "none".to_string()
        } else {
            t.fault_names.join(", ")
        },
        r.log.path.display(),
        r.log.total_messages(),
        r.log.bytes,
        r.png.display(),
        if r.png_labelled { "" } else { " (no font found: unlabelled)" }
    ));
    if let Some((url, c)) = &r.live {
        s.push_str(&format!(
            "  live view            {url} ({} messages published, {} thinned by the rate limit, {} dropped on a full queue)\n",
            c.published, c.thinned, c.dropped_queue_full
        ));
    }
    s
}

/// The JSON line: `task_completed`, `waypoints` (each with `final_error_rad` and `settle_s`),
/// `flow_efficiency`, `engine_energy` (J), `tick_ms_p50`, `tick_ms_p99`, `faults`, `mcap`,
/// and `png`, `controller`, `controller_fallback`, `duration_s`, `realtime_factor`,
/// `max_final_error_rad`, and `baselines` (the PID at each gear: `controller`,
/// `task_completed`, `duration_s`, `engine_energy`, `max_final_error_rad`, `faults`).
#[must_use]
pub fn json(r: &DemoReport) -> String {
    let t = &r.task;
    let num = |v: f64| {
        if v.is_finite() {
            serde_json::json!(v)
        } else {
            serde_json::Value::Null
        }
    };
    let wps: Vec<_> = t
        .waypoints
        .iter()
        .map(|w| {
            serde_json::json!({
                "index": w.index,
                "name": r.waypoint_names.get(usize::from(w.index)),
                "reached": w.reached,
                "final_error_rad": num(w.final_error_rad),
                "settle_s": num(w.settle_s),
            })
        })
        .collect();
    serde_json::json!({
        "task_completed": t.completed,
        "waypoints": wps,
        "flow_efficiency": num(t.flow_efficiency),
        "engine_energy": num(t.engine_energy_j),
        "tick_ms_p50": num(t.tick_ms_p50),
        "tick_ms_p99": num(t.tick_ms_p99),
        "faults": t.fault_names,
        "mcap": r.log.path.display().to_string(),
        "png": r.png.display().to_string(),
        "controller": r.controller,
        "controller_fallback": r.controller_fallback,
        "duration_s": num(t.duration_s),
        "realtime_factor": num(t.realtime_factor),
        "max_final_error_rad": num(max_final_error(t)),
        "baselines": r.baselines.iter().map(|b| serde_json::json!({
            "controller": b.name,
            "task_completed": b.task.completed,
            "duration_s": num(b.task.duration_s),
            "engine_energy": num(b.task.engine_energy_j),
            "max_final_error_rad": num(max_final_error(&b.task)),
            "faults": b.task.fault_names,
        })).collect::<Vec<_>>(),
    })
    .to_string()
}
