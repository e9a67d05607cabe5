//! The arguments of `gateway collect`, `gateway train` and `gateway eval` (clap) and what each
//! subcommand does with them, so `main.rs` only dispatches. Each returns the text to print.

use std::path::PathBuf;

use clap::Args;
use controller::train::fit::FitConfig;

use super::collect::{CollectOptions, collect, parse_duration_s};
use super::eval::{EvalOptions, evaluate, load_models, markdown, to_json};
use super::logs::TickFilter;
use super::progress::{CollectBar, TrainBar};
use super::train::{TrainOptions, train};
use gateway_core::GatewayError;
use gateway_core::config::GatewayConfig;
use gateway_core::record::Mode;

fn duration(s: &str) -> Result<f64, String> {
    parse_duration_s(s)
}

/// `gateway collect`.
#[derive(Args, Debug, Clone)]
pub struct CollectArgs {
    /// Config with `[plant]` (the simulated machine), `[collect]`, `[logging]`.
    #[arg(long)]
    pub config: PathBuf,
    /// Simulated time to collect: `90s`, `15m`, `2h`.
    #[arg(long, value_parser = duration, default_value = "2h")]
    pub duration: f64,
    /// Output directory of the MCAP files.
    #[arg(long)]
    pub out: PathBuf,
    /// A new file every this much simulated time.
    #[arg(long, value_parser = duration, default_value = "10m")]
    pub chunk: f64,
    /// Override `[collect] seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Serve the run live over the Foxglove WebSocket protocol (`[live] listen`, default
    /// ws://127.0.0.1:8765).
    #[arg(long)]
    pub live: bool,
}

/// Runs `gateway collect`.
///
/// # Errors
/// Config, simulation or log errors.
pub fn run_collect(a: &CollectArgs) -> Result<String, GatewayError> {
    let cfg = GatewayConfig::load(&a.config)?;
    let opts = CollectOptions {
        duration_s: a.duration,
        out_dir: a.out.clone(),
        chunk_s: a.chunk,
        seed: a.seed,
        live: a.live,
        ..CollectOptions::default()
    };
    let bar = CollectBar::new(a.duration, a.quiet);
    let r = collect(&cfg, &opts, &mut |s| bar.set(s))?;
    bar.finish();
    let bytes: u64 = r.files.iter().map(|f| f.bytes).sum();
    let mut s = format!(
        "collected {:.0} s of simulated data in {:.1} s wall ({:.0}x real time), seed {}\n  {} collect ticks: {} open-loop sines, {} PID-tracked sines, {} halt/return; {} collect-volume halts (reset-to-start each), {} hard faults {:?}\n  {} files, {:.1} MB in {}\n",
        r.simulated_s,
        r.wall_s,
        r.simulated_s / r.wall_s.max(1e-9),
        r.seed,
        r.collect_ticks,
        r.sources[0],
        r.sources[1],
        r.sources[2],
        r.halts,
        r.faults,
        r.fault_names,
        r.files.len(),
        bytes as f64 / 1e6,
        a.out.display()
    );
    for f in &r.files {
        s.push_str(&format!(
            "  {} ({} messages)\n",
            f.path.display(),
            f.total_messages()
        ));
    }
    Ok(s)
}

/// `gateway train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Directory of MCAP logs (every `.mcap` in it), or one file.
    #[arg(long)]
    pub logs: PathBuf,
    /// History length `h`.
    #[arg(long = "h", default_value_t = 20)]
    pub h: usize,
    /// Horizon `N`.
    #[arg(long = "N", default_value_t = 10)]
    pub n: usize,
    /// Hidden units `j`.
    #[arg(long = "j", default_value_t = 128)]
    pub j: usize,
    /// Output directory (`ssmp.safetensors`, `ssmp.json`, `baseline.*`, `training.json`).
    #[arg(long)]
    pub out: PathBuf,
    /// Largest number of Adam steps.
    #[arg(long, default_value_t = 12_000)]
    pub steps: u64,
    /// Mini-batch size.
    #[arg(long, default_value_t = 256)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Cosine-decay the learning rate to this over the steps (default: constant, as the paper).
    #[arg(long)]
    pub lr_final: Option<f64>,
    /// Continue from the model in this directory instead of a fresh initialisation.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Seed of the initialisation, the batch order and the split.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Steps between validation passes.
    #[arg(long, default_value_t = 500)]
    pub eval_every: u64,
    /// Validation passes without improvement before stopping (0: never).
    #[arg(long, default_value_t = 6)]
    pub patience: u32,
    /// Stop after this much wall time (`40m`).
    #[arg(long, value_parser = duration)]
    pub time_limit: Option<f64>,
    /// Fraction of the data held out for validation (by trajectory).
    #[arg(long, default_value_t = 0.15)]
    pub validation: f64,
    /// Steps of the rolled single-step baseline (0: do not train it).
    #[arg(long, default_value_t = 8000)]
    pub baseline_steps: u64,
    /// Config whose gears and period the model is for (default: the machine file).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Use the intact part of logs that were cut short.
    #[arg(long)]
    pub allow_truncated: bool,
    /// Also train on run-mode ticks (default: collect mode only).
    #[arg(long)]
    pub include_run: bool,
    /// Train on the valve commands as logged instead of the dead-zone-compensated openings
    /// (`machine.valve_dead_zone`; see the controller's `nmpc` docs, section Dead zone).
    #[arg(long)]
    pub no_dead_zone_compensation: bool,
    /// candle CPU threads (1 measured faster on a loaded 2-core machine).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `gateway train`. Call [`set_threads`] first, while the process has one thread.
///
/// # Errors
/// Bad logs, training or output errors.
pub fn run_train(a: &TrainArgs, command: &str) -> Result<String, GatewayError> {
    let cfg_path = a
        .config
        .clone()
        .unwrap_or_else(|| gateway_core::config::configs_dir().join("excavator-22t.toml"));
    let cfg = GatewayConfig::load(&cfg_path)?;
    let mut modes = vec![Mode::Collect];
    if a.include_run {
        modes.push(Mode::Run);
    }
    let fit = FitConfig {
        steps: a.steps,
        batch: a.batch,
        learning_rate: a.lr,
        final_learning_rate: a.lr_final,
        seed: a.seed,
        eval_every: a.eval_every,
        patience: a.patience,
        time_limit_s: a.time_limit,
        ..FitConfig::default()
    };
    let opts = TrainOptions {
        logs: a.logs.clone(),
        out: a.out.clone(),
        history_len: a.h,
        horizon: a.n,
        hidden: a.j,
        baseline: (a.baseline_steps > 0).then(|| FitConfig {
            steps: a.baseline_steps,
            time_limit_s: None,
            ..fit.clone()
        }),
        fit,
        validation_fraction: a.validation,
        segment_s: 60.0,
        filter: TickFilter {
            modes,
            payload: Some(false),
            allow_truncated: a.allow_truncated,
            period_ns: cfg.period_ns(),
        },
        gears_rpm: cfg.controller.gears.rpm.to_vec(),
        period_ms: cfg.controller.period_ms,
        command: command.to_string(),
        init: a.resume.clone(),
        valve_dead_zone: if a.no_dead_zone_compensation {
            [0.0; 3]
        } else {
            cfg.machine.valve_dead_zone.map(|d| d as f32)
        },
    };
    let mut sb = TrainBar::new("ssmp", a.steps, a.quiet);
    let mut bb = TrainBar::new(
        "baseline",
        a.baseline_steps.max(1),
        a.quiet || a.baseline_steps == 0,
    );
    let r = train(&opts, &mut sb, &mut bb);
    sb.finish();
    bb.finish();
    let r = r?;
    let mut s = format!(
        "data: {} files, {} trajectories train ({:.0} s) / {} validation ({:.0} s), sha256 {}\n",
        r.logs.files.len(),
        r.split.0,
        r.split_s.0,
        r.split.1,
        r.split_s.1,
        &r.logs.sha256[..16]
    );
    for (name, rep) in [("ssmp", Some(&r.ssmp)), ("baseline", r.baseline.as_ref())] {
        if let Some(rep) = rep {
            s.push_str(&format!(
                "{name}: {} steps ({}), best validation loss {:.4e} at step {}, train loss {:.4e}, {:.0} samples/s, {:.0} s\n",
                rep.steps,
                rep.stopped.name(),
                rep.best_validation_loss,
                rep.best_step,
                rep.best_train_loss,
                rep.samples_per_s,
                rep.elapsed_s
            ));
        }
    }
    s.push_str(&format!("wrote {}\n", r.out.display()));
    Ok(s)
}

/// Sets candle's CPU thread count (`RAYON_NUM_THREADS`, read by candle at every matmul).
///
/// # Safety
/// Must be called while the process has a single thread (environment writes race with reads
/// on other threads).
pub unsafe fn set_threads(n: usize) {
    // SAFETY: the caller guarantees no other thread reads the environment concurrently.
    unsafe { std::env::set_var("RAYON_NUM_THREADS", n.max(1).to_string()) };
}

/// `gateway eval`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// The model directory (`ssmp.*`, `baseline.*`).
    #[arg(long)]
    pub model: PathBuf,
    /// Config of the simulated machine and collect mode (default: `configs/collect.toml`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory of `h{h}-N{N}/` models for the parameter table.
    #[arg(long)]
    pub grid: Option<PathBuf>,
    /// Where `report.md`, `eval.json` and the PNGs go (default: `<model>/eval`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Simulated length of each held-out trajectory.
    #[arg(long, value_parser = duration, default_value = "60s")]
    pub duration: f64,
    /// Payload of the hybrid tables (kg).
    #[arg(long, default_value_t = 1500.0)]
    pub payload_kg: f64,
    /// First seed of the held-out trajectories.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Skip the online hyper-parameter grid.
    #[arg(long)]
    pub no_online_grid: bool,
    /// Print the results as one JSON object instead of the markdown.
    #[arg(long)]
    pub json: bool,
}

/// Runs `gateway eval`: writes `report.md`, `eval.json` and the plots, returns the JSON or
/// the markdown.
///
/// # Errors
/// Model files (naming the file), simulation, plots, output files.
pub fn run_eval(a: &EvalArgs) -> Result<String, GatewayError> {
    let cfg_path = a
        .config
        .clone()
        .unwrap_or_else(|| gateway_core::config::configs_dir().join("collect.toml"));
    let cfg = GatewayConfig::load(&cfg_path)?;
    let opts = EvalOptions {
        model_dir: a.model.clone(),
        grid_dir: a.grid.clone(),
        out_dir: a.out.clone().unwrap_or_else(|| a.model.join("eval")),
        duration_s: a.duration,
        payload_kg: a.payload_kg,
        seed: a.seed,
        online_grid: !a.no_online_grid,
    };
    let res = evaluate(&cfg, &opts, &mut |stage| tracing::info!("eval: {stage}"))?;
    let m = load_models(&cfg, &opts.model_dir, true)?;
    let md = markdown(&res, &m.weights, &opts);
    let js = to_json(&res, &m.weights);
    let write = |name: &str, text: &str| {
        let p = opts.out_dir.join(name);
        std::fs::write(&p, text).map_err(|e| gateway_core::error::context(p.display(), e))
    };
    write("report.md", &md)?;
    write(
        "eval.json",
        &serde_json::to_string_pretty(&js).unwrap_or_default(),
    )?;
    Ok(if a.json { format!("{js}\n") } else { md })
}
