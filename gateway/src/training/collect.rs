//! `gateway collect`: the model's training data (paper §III-B) from the simulated excavator in
//! lockstep ([`gateway_core::sim::Simulation`]), faster than real time, logged in the field-logging
//! format (MCAP, one file per `chunk_s` of simulated time).
//!
//! The excitation is the gateway core's own collect mode ([`gateway_core::collect`]): open-loop random
//! sines with the gear drawn per segment, closed-loop random-sine references tracked by the PID
//! baseline, alternating as `[collect] schedule` says, with the collect volume halting the
//! excitation at once and reset-to-start bringing the machine back. On a bench or a machine the
//! same core runs under the real-time shell (`gateway run`, collect requested over the link);
//! this command is the simulated case.
//!
//! Should a hard limit of the supervisor latch anyway (the collect volume is inside the hard
//! limits, so it should not), the run does what an operator would: a reset, reset-to-start,
//! and collect again; every such event is counted and in the log's `/safety` channel.
//!
//! With `--live` the run is also served over the Foxglove WebSocket protocol (`[live]`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use drivers::link::ModeRequest;

use gateway_core::GatewayError;
use gateway_core::clock::SIM_EPOCH_UNIX_NS;
use gateway_core::config::GatewayConfig;
use gateway_core::control::ControlLaw;
use gateway_core::core::GatewayOptions;
use gateway_core::live::{LiveCounters, LiveOptions, LiveServer, LiveSink};
use gateway_core::logging::{LogOptions, LogSummary, LogWriter};
use gateway_core::record::{CommandSource, Mode, Record, SafetyEvent};
use gateway_core::sim::Simulation;

/// `gateway collect` options beyond the config file.
#[derive(Debug, Clone, PartialEq)]
pub struct CollectOptions {
    /// Simulated time to collect (s), settling excluded.
    pub duration_s: f64,
    /// Directory of the MCAP files.
    pub out_dir: PathBuf,
    /// A new file every this much simulated time (s).
    pub chunk_s: f64,
    /// Overrides `[collect] seed`.
    pub seed: Option<u64>,
    /// File name prefix.
    pub prefix: String,
    /// Serve the live view (`[live]`) while collecting.
    pub live: bool,
}

impl Default for CollectOptions {
    fn default() -> Self {
        Self {
            duration_s: 7200.0,
            out_dir: PathBuf::from("collect-logs"),
            chunk_s: 600.0,
            seed: None,
            prefix: "collect".into(),
            live: false,
        }
    }
}

/// What a collection run did.
#[derive(Debug, Clone, Default)]
pub struct CollectReport {
    /// One summary per file, in order.
    pub files: Vec<LogSummary>,
    /// The excitation's seed.
    pub seed: u64,
    /// Simulated seconds collected (settling excluded).
    pub simulated_s: f64,
    /// Wall seconds.
    pub wall_s: f64,
    /// Ticks in collect mode.
    pub collect_ticks: u64,
    /// Collect-volume halts (each followed by reset-to-start).
    pub halts: u64,
    /// Ticks of open-loop excitation, PID-tracked references, and halt / reset-to-start.
    pub sources: [u64; 3],
    /// Hard faults that latched (each cleared by a reset, then collection went on).
    pub faults: u64,
    /// Names of those faults.
    pub fault_names: Vec<String>,
    /// The live view's counters, if it was served.
    pub live: Option<LiveCounters>,
}

/// Parses a duration: `90`, `90s`, `15m`, `2h`, `1.5h` (seconds by default).
///
/// # Errors
/// A message naming the text.
pub fn parse_duration_s(text: &str) -> Result<f64, String> {
    let t = text.trim();
    let (num, mult) = match t.chars().last() {
        Some('h') => (&t[..t.len() - 1], 3600.0),
        Some('m') => (&t[..t.len() - 1], 60.0),
        Some('s') => (&t[..t.len() - 1], 1.0),
        _ => (t, 1.0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("{text:?}: not a duration (e.g. 90s, 15m, 2h)"))?;
    let s = v * mult;
    if s > 0.0 && s.is_finite() {
        Ok(s)
    } else {
        Err(format!("{text:?}: must be a positive duration"))
    }
}

fn writer(
    cfg: &GatewayConfig,
    opts: &CollectOptions,
    index: usize,
    seed: u64,
) -> Result<LogWriter, GatewayError> {
    let path = opts
        .out_dir
        .join(format!("{}-seed{seed}-{index:03}.mcap", opts.prefix));
    let mut meta = gateway_core::logging::start_metadata(cfg, "collect");
    let mut c = BTreeMap::new();
    c.insert("seed".into(), seed.to_string());
    c.insert("chunk_index".into(), index.to_string());
    c.insert("chunk_s".into(), opts.chunk_s.to_string());
    c.insert("schedule".into(), format!("{:?}", cfg.collect.schedule));
    c.insert("payload_kg".into(), "0".into());
    meta.push(("collect".into(), c));
    LogWriter::create(LogOptions {
        path,
        compression: cfg.logging.compression,
        chunk_period_ms: cfg.logging.chunk_period_ms,
        queue_records: cfg.logging.queue_records as usize,
        bus_names: vec![cfg.transport.interface.clone()],
        unix_offset_ns: SIM_EPOCH_UNIX_NS,
        metadata: meta,
    })
}

/// Collects `opts.duration_s` of simulated data into `opts.out_dir`. `progress` is called
/// about ten times per simulated second with the seconds collected so far.
///
/// # Errors
/// No `[plant]` table, the PID baseline cannot be built, a log file cannot be written, or
/// the machine cannot be brought back after a fault.
pub fn collect(
    cfg: &GatewayConfig,
    opts: &CollectOptions,
    progress: &mut dyn FnMut(f64),
) -> Result<CollectReport, GatewayError> {
    let wall = std::time::Instant::now();
    let mut cfg = cfg.clone();
    if let Some(s) = opts.seed {
        cfg.collect.seed = s;
    }
    let seed = cfg.collect.seed;
    if !(opts.chunk_s > 0.0 && opts.duration_s > 0.0) {
        return Err(GatewayError::Config(
            gateway_core::error::ConfigError::Field {
                path: "collect --duration/--chunk".into(),
                value: format!("{} / {}", opts.duration_s, opts.chunk_s),
                rule: "must be positive".into(),
            },
        ));
    }
    let law = ControlLaw::Pid(ControlLaw::pid(&cfg)?);
    let pid = ControlLaw::pid(&cfg)?;
    let mut sim = Simulation::new(
        &cfg,
        law,
        GatewayOptions {
            collect_pid: Some(Box::new(pid)),
            ..GatewayOptions::default()
        },
    )?;
    let settle_s = cfg.sim.as_ref().map_or(1.0, |s| s.settle_s.max(0.5));
    let mut report = CollectReport {
        seed,
        ..CollectReport::default()
    };
    let mut index = 0usize;
    let mut w = writer(&cfg, opts, index, seed)?;
    let mut sink = w.sink();
    let live = if opts.live {
        let offset = gateway_core::clock::unix_now_ns().saturating_sub(sim.now_ns());
        Some(LiveServer::start(LiveOptions::from_config(&cfg, offset)?)?)
    } else {
        None
    };
    let mut tally = Tally {
        live: live.as_ref().map(LiveServer::sink),
        ..Tally::default()
    };
    sim.run_for(settle_s, &mut |r| tally.note(&sink, r));
    let t0 = sim.now_ns();
    sim.gateway_mut().request_mode(t0, ModeRequest::Collect);
    let end = t0 + (opts.duration_s * 1e9) as u64;
    let chunk_ns = (opts.chunk_s * 1e9) as u64;
    let mut next_chunk = t0 + chunk_ns;
    let mut ticks = 0u64;
    let mut resets = 0u32;
    while sim.now_ns() < end {
        sim.step(&mut |r| tally.note(&sink, r));
        ticks += 1;
        let now = sim.now_ns();
        match sim.gateway().mode() {
            Mode::Collect => report.collect_ticks += 1,
            Mode::Faulted => {
                // What an operator does: reset, back to the start pose, collect again.
                resets += 1;
                if resets > 1000 {
                    return Err(GatewayError::Controller(format!(
                        "collect: the machine faulted {resets} times ({:?}); giving up",
                        tally.faults
                    )));
                }
                sim.gateway_mut().request_mode(now, ModeRequest::Reset);
            }
            Mode::Idle => sim.gateway_mut().request_mode(now, ModeRequest::Collect),
            _ => {}
        }
        if now >= next_chunk && now < end {
            drop(sink);
            report
                .files
                .push(w.finish(vec![gateway_core::logging::summary_metadata(
                    &sim.gateway().counters().rows(),
                    &[],
                )])?);
            index += 1;
            w = writer(&cfg, opts, index, seed)?;
            sink = w.sink();
            next_chunk += chunk_ns;
        }
        if ticks.is_multiple_of(50) {
            progress((now - t0) as f64 * 1e-9);
        }
    }
    drop(sink);
    report
        .files
        .push(w.finish(vec![gateway_core::logging::summary_metadata(
            &sim.gateway().counters().rows(),
            &[],
        )])?);
    progress(opts.duration_s);
    report.simulated_s = (sim.now_ns() - t0) as f64 * 1e-9;
    report.wall_s = wall.elapsed().as_secs_f64();
    report.halts = tally.halts;
    report.sources = tally.sources;
    report.faults = tally.faults.len() as u64;
    report.fault_names = tally.faults;
    report.live = live.map(LiveServer::finish);
    Ok(report)
}

/// Halts and faults seen in the records, which all go to the log.
#[derive(Default)]
struct Tally {
    halts: u64,
    faults: Vec<String>,
    /// Ticks by command source: open-loop sines, PID-tracked sines, reset-to-start / halt.
    sources: [u64; 3],
    /// The live view, if served: best effort (a full queue drops, counted).
    live: Option<LiveSink>,
}

impl Tally {
    fn note(&mut self, sink: &gateway_core::logging::LogSink, r: &Record) {
        if let Record::Command(c) = r {
            match c.source {
                CommandSource::CollectOpenLoop => self.sources[0] += 1,
                CommandSource::CollectClosedLoop => self.sources[1] += 1,
                CommandSource::Reset => self.sources[2] += 1,
                _ => {}
            }
        }
        if let Record::Safety(s) = r {
            match s.event {
                SafetyEvent::CollectHalted { .. } => self.halts += 1,
                SafetyEvent::Tripped { fault, .. } => self.faults.push(fault.name().to_string()),
                _ => {}
            }
        }
        // The lockstep shell is faster than real time: wait for the writer rather than drop.
        sink.log_blocking(r);
        if let Some(l) = &self.live {
            l.offer(r);
        }
    }
}

/// The `.mcap` files in `dir`, sorted by name.
///
/// # Errors
/// The directory cannot be read, or holds no `.mcap` file.
pub fn mcap_files(dir: &Path) -> Result<Vec<PathBuf>, GatewayError> {
    let rd = std::fs::read_dir(dir).map_err(|e| gateway_core::error::context(dir.display(), e))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap") && p.is_file())
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(GatewayError::Io(std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!("{}: no .mcap files", dir.display()),
        )));
    }
    Ok(v)
}
