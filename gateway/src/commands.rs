//! What the CLI's subcommands do; `main.rs` only parses arguments and calls these.
//!
//! - [`run`]: the real-time gateway (`gateway run --config FILE`).
//! - [`check_config`]: load and validate a config, print what it sets up.
//! - [`keygen`]: a new pre-shared key file with owner-only permissions.
//! - [`remote`]: the remote station's client.
//! - [`counters_table`]: the counters summary printed at exit.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use drivers::link::{LinkMessage, ModeRequest};

use crate::remote::{self, Station};
use gateway_core::GatewayError;
use gateway_core::clock::Clock;
use gateway_core::config::{GatewayConfig, TransportKind};
use gateway_core::control::ControlLaw;
use gateway_core::core::{Counters, Gateway, GatewayOptions};
use gateway_core::link::LinkEndpoint;
use gateway_core::live::{LiveCounters, LiveOptions, LiveServer};
use gateway_core::logging::{self, LogOptions, LogSummary, LogWriter};
use gateway_core::outputs::Outputs;
use gateway_core::persist::{self, StatePersister};
use gateway_core::record::Mode;
use gateway_core::rt::{self, RtIo, RtStats};
use gateway_core::safety::FaultSet;
use gateway_core::transport::{CanPort, Transport, TransportCounters, channel};

/// `gateway run` options beyond the config file.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Raise the loop thread to `SCHED_FIFO` at this priority (1..=99).
    pub rt_priority: Option<i32>,
    /// `mlockall` the process.
    pub lock_memory: bool,
    /// Stop after this long (default: at SIGINT/SIGTERM).
    pub duration: Option<Duration>,
    /// Start `[task] file` at once (goal + run request), as the config says: only when the
    /// previous run ended cleanly with nothing latched (see [`run`]).
    pub start_task: bool,
    /// Request an operator reset at start (`gateway run --reset`): clears the faults restored
    /// from the state file through reset-to-start, like `gateway remote … mode reset`.
    pub reset: bool,
}

/// What a `run` did.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// The core's counters.
    pub counters: Counters,
    /// The shell's measurements.
    pub stats: RtStats,
    /// The CAN transport's counters.
    pub transport: TransportCounters,
    /// The link endpoint's counters.
    pub link: Option<gateway_core::link::EndpointCounters>,
    /// The log, if one was written.
    pub log: Option<LogSummary>,
    /// The live view's counters, if it was served.
    pub live: Option<LiveCounters>,
    /// Why the loop ended.
    pub exit: rt::Exit,
    /// Faults restored from the state file at start.
    pub restored: FaultSet,
    /// Why the state file could not be used (then `restored` is `state_file`).
    pub state_error: Option<String>,
    /// A write of the state file failed during the run or at exit (`gateway run` then exits
    /// non-zero: the next start may not know what was latched).
    pub state_write_error: Option<String>,
    /// `[task] file` was started.
    pub task_started: bool,
    /// The core's mode at exit.
    pub mode: Mode,
    /// Faults latched at exit (the state file holds these with status `clean`, plus the
    /// faults a reset cleared if reset-to-start had not completed).
    pub faults: FaultSet,
}

impl RunReport {
    /// Why the run must exit non-zero although the loop ended normally: the MCAP log stopped
    /// (write error, disk full, free-space guard) or `log_failure` was latched.
    #[must_use]
    pub fn failure(&self) -> Option<String> {
        if let Some(l) = &self.log
            && (l.error.is_some()
                || l.state
                    .is_some_and(|s| s != gateway_core::logging::LogState::Ok))
        {
            return Some(format!(
                "the MCAP log {} stopped during the run: {}",
                l.path.display(),
                l.error.as_deref().unwrap_or("unknown error")
            ));
        }
        self.faults
            .contains(gateway_core::safety::Fault::LogFailure)
            .then(|| "log_failure was latched during the run".to_string())
    }
}

/// The counters summary printed at exit, one `name value` per line.
#[must_use]
pub fn counters_table(r: &RunReport) -> String {
    let mut s = String::new();
    let mut row = |k: &str, v: String| s.push_str(&format!("  {k:<28} {v}\n"));
    for (k, v) in r.counters.rows() {
        row(k, v.to_string());
    }
    let t = &r.transport;
    row("bus_rx_frames", t.rx_frames.to_string());
    row("bus_rx_error_frames", t.rx_error_frames.to_string());
    row("bus_rx_unsupported", t.rx_unsupported.to_string());
    row("bus_rx_errors", t.rx_errors.to_string());
    row("bus_tx_frames", t.tx_frames.to_string());
    row("bus_tx_dropped", t.tx_dropped.to_string());
    row("bus_tx_errors", t.tx_errors.to_string());
    if let Some(l) = &r.link {
        row("link_rx_datagrams", l.rx_datagrams.to_string());
        row("link_rx_oversize", l.rx_oversize.to_string());
        row("link_tx_datagrams", l.tx_datagrams.to_string());
        row("link_tx_dropped", l.tx_dropped.to_string());
    }
    let st = &r.stats;
    row("missed_ticks", st.missed_ticks.to_string());
    row(
        "tick_jitter_us p50/p99/max",
        format!(
            "{:.0} / {:.0} / {:.0}",
            st.jitter.percentile_us(0.5),
            st.jitter.percentile_us(0.99),
            st.jitter.max_us()
        ),
    );
    row(
        "tick_to_tx_us p50/p99/max",
        format!(
            "{:.0} / {:.0} / {:.0}",
            st.tick_to_tx.percentile_us(0.5),
            st.tick_to_tx.percentile_us(0.99),
            st.tick_to_tx.max_us()
        ),
    );
    row("log_dropped", st.log_dropped.to_string());
    if let Some(l) = &r.live {
        row("live_dropped", st.live_dropped.to_string());
        row("live_published", l.published.to_string());
        row("live_thinned", l.thinned.to_string());
    }
    let names = |f: FaultSet| {
        let n = gateway_core::fault::fault_names(f.bits());
        if n.is_empty() {
            "-".to_string()
        } else {
            n.join(",")
        }
    };
    row("faults_restored", names(r.restored));
    row(
        "faults_at_exit",
        format!("{} ({:?})", names(r.faults), r.mode),
    );
    if let Some(e) = &r.state_error {
        row("state_file_error_at_start", e.clone());
    }
    if let Some(e) = &r.state_write_error {
        row("state_file_write_error", e.clone());
    }
    row("safe_state_frames_at_exit", st.shutdown_frames.to_string());
    if let Some(l) = &r.log {
        row("log_file", l.path.display().to_string());
        row("log_messages", l.total_messages().to_string());
        row("log_bytes", l.bytes.to_string());
        if let Some(e) = &l.error {
            row("log_error", e.clone());
        }
    }
    s
}

/// What the loop thread hands back: the core, the shell's stats, the transport's and the
/// link's counters, why it stopped, and a failed state-file write.
type LoopResult = (
    Gateway,
    RtStats,
    TransportCounters,
    Option<gateway_core::link::EndpointCounters>,
    rt::Exit,
    Option<String>,
);

/// What the operator types to reset this gateway: over the link when it is enabled (the
/// station's config is the same file on the bench), else `gateway run --reset`.
#[must_use]
pub fn reset_command(cfg: &GatewayConfig) -> String {
    match (&cfg.source.path, cfg.link.enabled) {
        (Some(p), true) => format!("gateway remote --config {} mode reset", p.display()),
        (None, true) => "gateway remote --config <station config> mode reset".into(),
        (Some(p), false) => format!("gateway run --config {} --reset", p.display()),
        (None, false) => "gateway run --config <config> --reset".into(),
    }
}

/// `gateway run`: the real-time gateway until SIGINT/SIGTERM (or `opts.duration`). The loop
/// runs on a thread of its own (the one that gets the real-time priority); the MCAP writer and
/// the netlink watcher stay at normal priority.
///
/// # Errors
/// Config, key file, transport, link socket, log file, or a refused real-time request.
pub fn run(
    cfg: &GatewayConfig,
    law: ControlLaw,
    opts: &RunOptions,
) -> Result<RunReport, GatewayError> {
    if opts.lock_memory {
        gateway_core::clock::lock_memory()
            .map_err(|m| GatewayError::Io(std::io::Error::other(m)))?;
        tracing::info!("memory locked (mlockall)");
    }
    let key = if cfg.link.enabled {
        Some(gateway_core::link::load_key(
            &cfg.resolve_path(&cfg.link.key_file),
        )?)
    } else {
        None
    };
    for w in cfg.transport.batching_warnings(&cfg.sensors) {
        tracing::warn!("{w}");
    }
    // The previous run's latched faults and whether it ended cleanly (issue 13, finding 4).
    let state_path = cfg.state_file_path();
    let restored = persist::restore(&state_path);
    let state_error = restored.error.as_ref().map(ToString::to_string);
    if let Some(e) = &state_error {
        tracing::error!(
            "{e}: coming up faulted (state_file); check the file, then reset (`gateway run --reset` or `gateway remote … mode reset`)"
        );
    } else if !restored.faults.is_empty() {
        tracing::warn!(
            faults = ?gateway_core::fault::fault_names(restored.faults.bits()),
            file = %state_path.display(),
            "restored from the previous run: coming up faulted; an operator reset clears them"
        );
    }
    let clock = Clock::monotonic();
    let session = gateway_core::link::random_session()?;
    let mut gw = Gateway::new(
        cfg,
        law,
        clock.clone(),
        GatewayOptions {
            link_key: key,
            link_session: session,
            restored_faults: restored.faults,
            ..GatewayOptions::default()
        },
    )?;
    // `[task] file` starts by itself only after a clean exit with nothing latched (or on a
    // first start): after a crash or with faults restored, the operator resets and asks for
    // the run (`gateway remote … task` + `mode run`, or a restart once the exit was clean).
    let mut task_started = false;
    if opts.start_task
        && let Some(file) = &cfg.task.file
    {
        let task = gateway_core::task::TaskFile::load(&cfg.resolve_path(file))?;
        if restored.task_may_start() {
            tracing::info!(task = %task.name, waypoints = task.waypoint_names.len(), "task from [task] file: starting it");
            gw.set_goal(0, task.goal);
            gw.request_mode(0, ModeRequest::Run);
            task_started = true;
        } else {
            tracing::warn!(task = %task.name, "task from [task] file NOT started: the previous run ended with faults latched or uncleanly; reset, then request the run");
        }
    }
    if opts.reset {
        tracing::info!("operator reset requested at start (--reset)");
        gw.request_mode(0, ModeRequest::Reset);
    }
    let writer = if cfg.logging.enabled {
        let dir = cfg.resolve_path(&cfg.logging.dir);
        let path = logging::log_path(&dir, "gateway");
        let w = LogWriter::create_rotating(
            LogOptions {
                path,
                compression: cfg.logging.compression,
                chunk_period_ms: cfg.logging.chunk_period_ms,
                queue_records: cfg.logging.queue_records as usize,
                bus_names: vec![cfg.transport.interface.clone()],
                unix_offset_ns: clock.unix_ns(0),
                metadata: {
                    let mut m = logging::start_metadata(cfg, "run");
                    // What the core started with, so `gateway replay` starts the same way.
                    if let Some((_, run)) = m.iter_mut().find(|(n, _)| n == "run") {
                        run.insert(
                            "restored_faults".into(),
                            gateway_core::fault::fault_names(restored.faults.bits()).join(","),
                        );
                    }
                    m
                },
            },
            cfg.logging.min_free_bytes(),
            cfg.logging.rotation(),
        )?;
        tracing::info!(path = %w.path().display(), "MCAP log");
        Some(w)
    } else {
        None
    };
    let sink = writer.as_ref().map(LogWriter::sink);
    // The live view binds before the loop starts, so a taken port fails the start.
    let live = if cfg.live.enabled {
        Some(LiveServer::start(LiveOptions::from_config(
            cfg,
            clock.unix_ns(0),
        )?)?)
    } else {
        None
    };
    let live_sink = live.as_ref().map(LiveServer::sink);
    let (journal, journal_thread) = gateway_core::journal::Journal::start(reset_command(cfg))?;
    let stop = Arc::new(AtomicBool::new(false));
    let sim = if cfg.transport.kind == TransportKind::InProcess {
        Some(gateway_core::sim::sim_tables(cfg)?)
    } else {
        None
    };
    let cfg2 = cfg.clone();
    let rt_priority = opts.rt_priority;
    let duration = opts.duration;
    let stop2 = stop.clone();
    let loop_thread = std::thread::Builder::new()
        .name("gw-loop".into())
        .spawn(move || -> Result<LoopResult, GatewayError> {
            let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
            runtime.block_on(async move {
                let mut gw = gw;
                let (transport, peer) = match &sim {
                    Some(tables) => {
                        let (port, peer) = channel::pair(1024);
                        let h = channel::spawn_simulated_machine(
                            tables,
                            peer,
                            stop2.clone(),
                            Duration::from_micros(500),
                            false,
                            rt_priority.map(|p| (p - 1).max(1)),
                        )?;
                        (Transport::from_port(CanPort::Channel(port), &cfg2.transport.interface), Some(h))
                    }
                    None => (Transport::open(&cfg2.transport, gw.bus_map())?, None),
                };
                let link = if cfg2.link.enabled { Some(LinkEndpoint::bind(&cfg2.link)?) } else { None };
                if let Some(p) = rt_priority {
                    gateway_core::clock::set_realtime_priority(p).map_err(|m| GatewayError::Io(std::io::Error::other(m)))?;
                    tracing::info!(priority = p, "loop thread at SCHED_FIFO");
                }
                // Marked `running` (synchronously) only now that the transports are open: a
                // start-up failure before this leaves the previous state as it was.
                let state = StatePersister::start(&state_path, gw.persistent_faults())?;
                if state.failed() {
                    tracing::error!(file = %state_path.display(), "the safety state file cannot be written: coming up faulted (state_file)");
                }
                let mut io = RtIo { transport, link, log: sink, live: live_sink, state: Some(state), journal: Some(journal) };
                let mut out = Outputs::new(4096);
                let mut stats = RtStats::default();
                let signal = rt::shutdown_signal()?;
                let shutdown = async move {
                    match duration {
                        Some(d) => tokio::select! {
                            () = signal => {}
                            () = tokio::time::sleep(d) => tracing::info!("run duration reached: stopping"),
                        },
                        None => signal.await,
                    }
                };
                tracing::info!(transport = ?cfg2.transport.kind, interface = %cfg2.transport.interface, "gateway running");
                let exit = rt::run(&mut gw, cfg2.period_ns(), &mut io, &mut out, &mut stats, shutdown).await?;
                // An orderly exit (the safe state is out): `clean`, with what is latched now.
                let mut state_write_error = None;
                if let Some(state) = io.state.take() {
                    let failed_before = state.failed();
                    if let Err(e) = state.finish(gw.persistent_faults(), true) {
                        tracing::error!("{e}: the next start will not know what was latched");
                        state_write_error = Some(e.to_string());
                    } else if failed_before {
                        state_write_error = Some(format!("safety state file {}: a write failed during the run", state_path.display()));
                    }
                }
                stop2.store(true, std::sync::atomic::Ordering::Relaxed);
                if let Some(h) = peer {
                    let _ = h.join();
                }
                let link_counters = io.link.as_ref().map(LinkEndpoint::counters);
                Ok((gw, stats, io.transport.counters(), link_counters, exit, state_write_error))
            })
        })?;
    let joined = loop_thread
        .join()
        .map_err(|_| GatewayError::Io(std::io::Error::other("the loop thread panicked")))?;
    // The loop's journal handle is gone with it: the thread writes what is queued and ends.
    let _ = journal_thread.join();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let live = live.map(LiveServer::finish);
    let (gw, stats, transport, link, exit, state_write_error) = match joined {
        Ok(v) => v,
        Err(e) => {
            if let Some(w) = writer {
                let _ = w.finish(Vec::new());
            }
            return Err(e);
        }
    };
    let log = match writer {
        Some(w) => Some(w.finish(vec![logging::summary_metadata(
            &gw.counters().rows(),
            &stats.summary_rows(),
        )])?),
        None => None,
    };
    Ok(RunReport {
        counters: *gw.counters(),
        stats,
        transport,
        link,
        log,
        live,
        exit,
        restored: restored.faults,
        state_error,
        state_write_error,
        task_started,
        mode: gw.mode(),
        faults: gw.faults(),
    })
}

/// `gateway check-config`: a validated config's summary, or the error naming the field.
///
/// # Errors
/// The [`GatewayError::Config`] that rejected it; an unreadable or world-readable key file.
pub fn check_config(path: &Path) -> Result<String, GatewayError> {
    let cfg = GatewayConfig::load(path)?;
    let mut s = String::new();
    s.push_str(&format!("{}: OK\n", path.display()));
    s.push_str(&format!(
        "  period          {} ms\n  transport       {:?} {}\n",
        cfg.machine.period_ms, cfg.transport.kind, cfg.transport.interface
    ));
    for w in cfg.transport.batching_warnings(&cfg.sensors) {
        s.push_str(&format!("  WARNING         {w}\n"));
    }
    if cfg.link.enabled {
        let key = cfg.resolve_path(&cfg.link.key_file);
        // An unusable key is a failed check (non-zero exit): `gateway run` would refuse it.
        gateway_core::link::load_key(&key)?;
        s.push_str(&format!(
            "  link            {} ({:?}), key {} [ok]\n",
            cfg.link.listen,
            cfg.link.suite,
            key.display()
        ));
    } else {
        s.push_str("  link            disabled\n");
    }
    s.push_str(&format!(
        "  logging         {}\n",
        if cfg.logging.enabled {
            format!(
                "{} ({:?}, chunk every {} ms, stops below {} MB free)",
                cfg.resolve_path(&cfg.logging.dir).display(),
                cfg.logging.compression,
                cfg.logging.chunk_period_ms,
                cfg.logging.min_free_mb
            )
        } else {
            "disabled".into()
        }
    ));
    s.push_str(&format!(
        "  live view       {}\n",
        if cfg.live.enabled {
            format!(
                "ws://{} (Foxglove WebSocket; per client at most {} Hz per tick channel, {} CAN frames/s per bus direction)",
                cfg.live.listen, cfg.live.max_rate_hz, cfg.live.max_can_frames_per_s
            )
        } else {
            "disabled".into()
        }
    ));
    // What `gateway run` would restore from the state file (a check, not a failure: a
    // corrupt file makes the gateway come up faulted, which is safe).
    let state_path = cfg.state_file_path();
    let restored = persist::restore(&state_path);
    s.push_str(&format!(
        "  state file      {} ({})\n",
        state_path.display(),
        match (&restored.error, restored.previous) {
            (Some(e), _) => format!("UNUSABLE: {e}; run comes up faulted (state_file)"),
            (None, None) => "none yet: first start".into(),
            (None, Some(_)) if restored.faults.is_empty() => "clean, nothing latched".into(),
            (None, Some(_)) => format!(
                "run comes up faulted: {}",
                gateway_core::fault::fault_names(restored.faults.bits()).join(", ")
            ),
        }
    ));
    s.push_str(&format!(
        "  start pose      {:?} deg\n  plant           {}\n",
        cfg.machine.start_pose_deg,
        if cfg.plant.is_some() {
            "present (simulation)"
        } else {
            "absent"
        }
    ));
    Ok(s)
}

/// `gateway keygen FILE`.
///
/// # Errors
/// As [`gateway_core::link::keygen`].
pub fn keygen(path: &Path) -> Result<(), GatewayError> {
    gateway_core::link::keygen(path)
}

/// What `gateway remote` does.
#[derive(Debug, Clone)]
pub enum RemoteCommand {
    /// Send a joint goal (deg).
    Goal {
        /// `[swing, boom, arm]`, deg.
        q_deg: [f64; 3],
        /// Goal id.
        id: u32,
    },
    /// Send a task file's waypoints.
    Task {
        /// The task TOML.
        file: PathBuf,
    },
    /// Request a mode.
    Mode(ModeRequest),
    /// Send heartbeats until interrupted (or `count` of them).
    Heartbeat {
        /// Rate, Hz.
        hz: f64,
        /// Stop after this many.
        count: Option<u64>,
    },
    /// Print telemetry until interrupted (or `count` datagrams).
    Watch {
        /// One JSON object per line instead of the terminal view.
        json: bool,
        /// Also send heartbeats at 10 Hz (on by default when `[link] peer` is absent: the
        /// gateway then answers the last authenticated sender).
        heartbeat: bool,
        /// Stop after this many telemetry datagrams.
        count: Option<u64>,
    },
}

/// `gateway remote` options.
#[derive(Debug, Clone)]
pub struct RemoteOptions {
    /// The gateway's address (default: `[link] listen`, loopback for an unspecified host).
    pub gateway: Option<SocketAddr>,
    /// The key file (default: `[link] key_file`).
    pub key_file: Option<PathBuf>,
}

/// `gateway remote`.
///
/// # Errors
/// Key file, sockets; for `watch` with `count`, no telemetry within 5 s.
pub fn remote(
    cfg: &GatewayConfig,
    opts: &RemoteOptions,
    cmd: &RemoteCommand,
) -> Result<(), GatewayError> {
    let key_path = opts
        .key_file
        .clone()
        .unwrap_or_else(|| cfg.resolve_path(&cfg.link.key_file));
    let key = gateway_core::link::load_key(&key_path)?;
    let gateway = remote::gateway_addr(&cfg.link, opts.gateway)?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let any: SocketAddr = if gateway.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }
            .parse()
            .unwrap_or_else(|_| unreachable!("literal address"));
        match cmd {
            RemoteCommand::Goal { q_deg, id } => {
                let mut st = Station::new(&cfg.link, &key, gateway, any)?;
                st.send(&LinkMessage::Goal(remote::joint_goal(*id, *q_deg))).await?;
                println!("goal {id} [{:.2} {:.2} {:.2}] deg sent to {gateway}", q_deg[0], q_deg[1], q_deg[2]);
            }
            RemoteCommand::Task { file } => {
                let task = gateway_core::task::TaskFile::load(file)?;
                let mut st = Station::new(&cfg.link, &key, gateway, any)?;
                st.send(&LinkMessage::Goal(task.goal)).await?;
                println!(
                    "task {:?} ({} waypoints: {}) sent to {gateway}",
                    task.name,
                    task.waypoint_names.len(),
                    task.waypoint_names.join(" → ")
                );
            }
            RemoteCommand::Mode(m) => {
                let mut st = Station::new(&cfg.link, &key, gateway, any)?;
                st.send(&LinkMessage::Mode(*m)).await?;
                println!("mode {m:?} requested from {gateway}");
            }
            RemoteCommand::Heartbeat { hz, count } => {
                let mut st = Station::new(&cfg.link, &key, gateway, any)?;
                let period = Duration::from_secs_f64(1.0 / hz.clamp(0.1, 1000.0));
                let mut iv = tokio::time::interval(period);
                let signal = rt::shutdown_signal()?;
                tokio::pin!(signal);
                let mut k = 0u64;
                loop {
                    tokio::select! {
                        () = &mut signal => break,
                        _ = iv.tick() => {
                            st.send(&LinkMessage::Heartbeat { counter: k as u32 }).await?;
                            k += 1;
                            if count.is_some_and(|c| k >= c) { break; }
                        }
                    }
                }
                eprintln!("{k} heartbeats sent to {gateway}");
            }
            RemoteCommand::Watch { json, heartbeat, count } => {
                let bind = match &cfg.link.peer {
                    Some(p) => p.parse().map_err(|_| {
                        GatewayError::Config(gateway_core::error::ConfigError::Field {
                            path: "link.peer".into(),
                            value: p.clone(),
                            rule: "must be host:port".into(),
                        })
                    })?,
                    None => any,
                };
                let beat = *heartbeat || cfg.link.peer.is_none();
                let reset = reset_command(cfg);
                let mut st = Station::new(&cfg.link, &key, gateway, bind)?;
                let signal = rt::shutdown_signal()?;
                tokio::pin!(signal);
                let mut iv = tokio::time::interval(Duration::from_millis(100));
                let mut n = 0u64;
                let mut k = 0u32;
                let mut last_rx = tokio::time::Instant::now();
                let stdout = std::io::stdout();
                loop {
                    tokio::select! {
                        () = &mut signal => break,
                        _ = iv.tick() => {
                            if beat {
                                st.send(&LinkMessage::Heartbeat { counter: k }).await?;
                                k = k.wrapping_add(1);
                            }
                            if count.is_some() && last_rx.elapsed() > Duration::from_secs(5) {
                                return Err(GatewayError::Io(std::io::Error::new(
                                    std::io::ErrorKind::TimedOut,
                                    format!("no telemetry from {gateway} for 5 s (is the gateway running, the key the same, [link] peer this host?)"),
                                )));
                            }
                        }
                        r = st.recv_telemetry(Duration::from_millis(200)) => {
                            if let Some((t, p)) = r? {
                                last_rx = tokio::time::Instant::now();
                                let mut out = stdout.lock();
                                if *json {
                                    let _ = writeln!(out, "{}", remote::telemetry_json(&t, &p, &reset));
                                } else {
                                    let _ = writeln!(out, "{}", remote::format_telemetry(&t, &reset));
                                }
                                let _ = out.flush();
                                n += 1;
                                if count.is_some_and(|c| n >= c) { break; }
                            }
                        }
                    }
                }
                if st.rejected > 0 {
                    eprintln!("{} telemetry datagrams failed authentication or freshness", st.rejected);
                }
            }
        }
        Ok(())
    })
}

/// One log file as `gateway log-info DIR` lists it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LogFileInfo {
    /// File name.
    pub file: String,
    /// Log time of the first message, UNIX ns (0: no message).
    pub start_unix_ns: u64,
    /// Last minus first message log time, s.
    pub duration_s: f64,
    /// Messages read.
    pub messages: u64,
    /// Faults latched when the file started (a rotated file: its `log_part` record).
    pub faults_at_start: Vec<String>,
    /// Faults tripped in the file, in order, once each (`not_armed` ones marked so).
    pub faults: Vec<String>,
    /// The run-mode controller: `[controller] mode` of the recorded config (`controller`
    /// metadata of a demo), with the model hash's first 12 digits for the NMPC.
    pub controller: String,
    /// How the file ends: `clean` (summary metadata), `rotated` (continues in `next`),
    /// `stopped` (the free-space guard), `cut` (no summary section: killed, power cut) or
    /// `unreadable: …`.
    pub end: String,
    /// The file this one continues in (rotation).
    pub next: Option<String>,
}

/// `gateway log-info DIR`: every `*.mcap` of this gateway in `dir` (not recursive), oldest
/// first, with duration, faults and the controller; files of other programs are listed as
/// unreadable, never skipped silently.
///
/// # Errors
/// `dir` cannot be read.
pub fn log_dir_info(dir: &Path) -> Result<Vec<LogFileInfo>, GatewayError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| gateway_core::error::context(dir.display(), e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap") && p.is_file())
        .collect();
    files.sort();
    let mut out: Vec<LogFileInfo> = files.iter().map(|p| log_file_info(p)).collect();
    out.sort_by(|a, b| (a.start_unix_ns, &a.file).cmp(&(b.start_unix_ns, &b.file)));
    Ok(out)
}

fn log_file_info(path: &Path) -> LogFileInfo {
    let mut info = LogFileInfo {
        file: path
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        start_unix_ns: 0,
        duration_s: 0.0,
        messages: 0,
        faults_at_start: Vec::new(),
        faults: Vec::new(),
        controller: String::new(),
        end: String::new(),
        next: None,
    };
    let mut r = match gateway_core::logging::reader::LogReader::open(path) {
        Ok(r) => r,
        Err(e) => {
            info.end = format!("unreadable: {e}");
            return info;
        }
    };
    let (mut first, mut last) = (None, 0u64);
    let mut cut = None;
    while let Some(m) = r.next_message() {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                cut = Some(e.to_string());
                break;
            }
        };
        info.messages += 1;
        first.get_or_insert(m.log_time_ns);
        last = last.max(m.log_time_ns);
        if m.topic == "/safety" {
            let fault = m.body["fault"].as_str().unwrap_or("");
            let name = match m.body["event"].as_str() {
                Some("tripped") => fault.to_string(),
                Some("not_armed") => format!("not_armed({fault})"),
                _ => continue,
            };
            // A not_armed fault's trip record follows it: listed once.
            let shown = info
                .faults
                .iter()
                .any(|f| *f == name || *f == format!("not_armed({name})"));
            if !shown {
                info.faults.push(name);
            }
        }
    }
    info.start_unix_ns = first.unwrap_or(0);
    info.duration_s = last.saturating_sub(info.start_unix_ns) as f64 * 1e-9;
    if let Some(p) = r.metadata_named("log_part") {
        info.faults_at_start = p
            .get("faults")
            .map(|f| {
                f.split(',')
                    .filter(|s| !s.is_empty())
                    .map(String::from)
                    .collect()
            })
            .unwrap_or_default();
    }
    info.controller = match (r.metadata_named("controller"), r.metadata_named("model")) {
        (Some(c), _) if c.contains_key("controller") => c["controller"].clone(),
        (_, Some(m)) => {
            let mode = m.get("mode").cloned().unwrap_or_else(|| "?".into());
            match m.get("model_sha256") {
                Some(h) if mode == "nmpc" && h != "none" => {
                    format!("nmpc (model {})", h.chars().take(12).collect::<String>())
                }
                _ => mode,
            }
        }
        _ => "unknown".into(),
    };
    info.next = r
        .metadata_named("log_continues")
        .and_then(|m| m.get("next").cloned());
    info.end = if let Some(e) = cut {
        format!("cut ({e})")
    } else if info.next.is_some() {
        "rotated".into()
    } else if r.metadata_named("log_stopped").is_some() {
        "stopped".into()
    } else if r.metadata_named("summary").is_some() {
        "clean".into()
    } else {
        "cut".into()
    };
    info
}

/// [`log_dir_info`] as a table.
#[must_use]
pub fn log_dir_table(dir: &Path, files: &[LogFileInfo]) -> String {
    let mut s = format!(
        "{}: {} log file(s), oldest first\n",
        dir.display(),
        files.len()
    );
    s.push_str(&format!(
        "  {:<40} {:<20} {:>10} {:>9}  {:<26} {:<8} faults\n",
        "file", "start (UTC)", "duration", "messages", "controller", "end"
    ));
    for f in files {
        let start = if f.start_unix_ns == 0 {
            "-".to_string()
        } else {
            gateway_core::logging::utc_stamp(f.start_unix_ns / 1_000_000_000)
        };
        let mut faults = f.faults.join(",");
        if !f.faults_at_start.is_empty() {
            faults = format!(
                "(latched at start: {}) {faults}",
                f.faults_at_start.join(",")
            );
        }
        if faults.is_empty() {
            faults = "-".into();
        }
        s.push_str(&format!(
            "  {:<40} {:<20} {:>9.1}s {:>9}  {:<26} {:<8} {}\n",
            f.file, start, f.duration_s, f.messages, f.controller, f.end, faults
        ));
    }
    s
}

/// `gateway log-info LOG.mcap`: metadata, message counts per channel, and every `/safety`
/// and `/task` event in order (what happened, when), read linearly so a cut-off log works.
///
/// # Errors
/// The file is not one of this gateway's logs.
pub fn log_info(path: &Path) -> Result<String, GatewayError> {
    let mut r = gateway_core::logging::reader::LogReader::open(path)?;
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let mut events = String::new();
    let mut first_t: Option<u64> = None;
    let mut end = String::new();
    while let Some(m) = r.next_message() {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                end = format!("  (log ends early: {e})\n");
                break;
            }
        };
        *counts.entry(m.topic.clone()).or_default() += 1;
        let t = m.body["t_ns"].as_u64().unwrap_or(0);
        let t0 = *first_t.get_or_insert(t);
        if m.topic == "/safety" || m.topic == "/task" || m.topic.ends_with("/events") {
            let mut body = m.body.clone();
            if let Some(o) = body.as_object_mut() {
                o.remove("t_ns");
            }
            events.push_str(&format!(
                "  {:>10.3} s  {:<18} {}\n",
                t.saturating_sub(t0) as f64 * 1e-9,
                m.topic,
                body
            ));
        }
    }
    let mut s = format!("{} ({})\n", path.display(), r.library());
    for (name, m) in r.metadata() {
        let keys: Vec<String> = m
            .iter()
            .filter(|(k, _)| k.as_str() != "toml")
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        s.push_str(&format!("  metadata {name}: {}\n", keys.join(" ")));
    }
    for (t, n) in &counts {
        s.push_str(&format!("  {t:<22} {n}\n"));
    }
    s.push_str("events (time from the first message):\n");
    s.push_str(&events);
    s.push_str(&end);
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 13, finding 6: a run whose MCAP log stopped (write error, disk full, the
    /// free-space guard) or that latched `log_failure` is a failed run: `gateway run` exits
    /// non-zero on `RunReport::failure`.
    #[test]
    fn a_run_whose_log_stopped_is_a_failure() {
        use gateway_core::logging::LogState;
        use gateway_core::safety::{Fault, FaultSet};
        let mut r = RunReport {
            counters: Counters::default(),
            stats: RtStats::default(),
            transport: TransportCounters::default(),
            link: None,
            log: Some(LogSummary::default()),
            live: None,
            exit: rt::Exit::Shutdown,
            restored: FaultSet::EMPTY,
            state_error: None,
            state_write_error: None,
            task_started: false,
            mode: Mode::Idle,
            faults: FaultSet::EMPTY,
        };
        assert_eq!(r.failure(), None);
        if let Some(l) = r.log.as_mut() {
            l.state = Some(LogState::LowSpace);
            l.error = Some("free space 1 bytes below logging.min_free_mb".into());
        }
        assert!(r.failure().unwrap().contains("min_free_mb"));
        r.log = Some(LogSummary {
            state: Some(LogState::WriteFailed),
            error: Some("write: No space left on device".into()),
            ..LogSummary::default()
        });
        assert!(r.failure().unwrap().contains("No space left"));
        r.log = None;
        r.faults.insert(Fault::LogFailure);
        assert!(r.failure().unwrap().contains("log_failure"));
    }

    /// `[logging] min_free_mb`: no log is started (and so no run) with less free space.
    #[test]
    fn gateway_run_refuses_to_start_below_min_free_mb() {
        let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let mut cfg = GatewayConfig::load(&configs.join("demo.toml")).unwrap();
        let dir = std::env::temp_dir().join(format!("gw-minfree-{}", std::process::id()));
        cfg.logging.enabled = true;
        cfg.logging.dir = dir.display().to_string();
        cfg.logging.min_free_mb = 1_000_000;
        let law = ControlLaw::Pid(ControlLaw::pid(&cfg).unwrap());
        let opts = RunOptions {
            rt_priority: None,
            lock_memory: false,
            duration: Some(Duration::from_millis(100)),
            start_task: false,
            reset: false,
        };
        let Err(e) = run(&cfg, law, &opts) else {
            panic!("a run started with less free space than logging.min_free_mb");
        };
        let e = e.to_string();
        assert!(e.contains("logging.min_free_mb"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Issue 13, finding 8: a missing or group/world-readable key file fails the check.
    #[test]
    fn check_config_fails_on_a_missing_or_readable_key_file() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = std::env::temp_dir().join(format!("gw-checkkey-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let cfg = dir.join("gw.toml");
        std::fs::write(
            &cfg,
            format!(
                "include = \"{}\"\n[link]\nenabled = true\nkey_file = \"link.key\"\n",
                configs.join("excavator-22t.toml").display()
            ),
        )
        .unwrap();
        let e = check_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("link.key"), "{e}");
        keygen(&dir.join("link.key")).unwrap();
        assert!(check_config(&cfg).unwrap().contains("[ok]"));
        std::fs::set_permissions(dir.join("link.key"), std::fs::Permissions::from_mode(0o644))
            .unwrap();
        let e = check_config(&cfg).unwrap_err().to_string();
        assert!(e.contains("chmod"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
    /// Issue 14: check-config compares the tunnel's batching (cannelloni's `-t`) with the
    /// sensor timeouts: its default 100 ms against the shipped 50 ms warns, 1 ms does not.
    #[test]
    fn check_config_warns_when_the_tunnel_batches_longer_than_the_sensor_timeouts() {
        let dir = std::env::temp_dir().join(format!("gw-checktunnel-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let write = |extra: &str| {
            let cfg = dir.join("gw.toml");
            std::fs::write(
                &cfg,
                format!(
                    "include = \"{}\"\n[link]\nenabled = false\n[transport]\nkind = \"udp_tunnel\"\ntunnel_listen = \"127.0.0.1:20000\"\ntunnel_peer = \"127.0.0.1:20001\"\n{extra}",
                    configs.join("excavator-22t.toml").display()
                ),
            )
            .unwrap();
            check_config(&cfg).unwrap()
        };
        let r = write("");
        assert!(
            r.contains("WARNING") && r.contains("sensors.boom_timeout_ms = 50"),
            "{r}"
        );
        assert!(
            r.contains("batched_arrival") && r.contains("-t 1000"),
            "{r}"
        );
        let r = write("tunnel_buffer_timeout_us = 30000\n");
        assert!(r.contains("WARNING"), "30 ms against 50 ms: {r}");
        let r = write("tunnel_buffer_timeout_us = 1000\n");
        assert!(!r.contains("WARNING"), "{r}");
        let _ = std::fs::remove_dir_all(&dir);
    }
    /// Issue 13, finding 4: check-config says what a run would restore.
    #[test]
    fn check_config_reports_the_state_file() {
        let dir = std::env::temp_dir().join(format!("gw-checkstate-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let configs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs");
        let cfg = dir.join("gw.toml");
        std::fs::write(
            &cfg,
            format!(
                "include = \"{}\"\n[link]\nenabled = false\n[safety]\nstate_file = \"state.json\"\n",
                configs.join("excavator-22t.toml").display()
            ),
        )
        .unwrap();
        let out = check_config(&cfg).unwrap();
        assert!(out.contains("state.json (none yet: first start)"), "{out}");
        let st = |status| persist::SafetyState {
            status,
            faults: FaultSet::EMPTY,
        };
        persist::write_atomic(&dir.join("state.json"), &st(persist::RunStatus::Running)).unwrap();
        let out = check_config(&cfg).unwrap();
        assert!(
            out.contains("run comes up faulted: unclean_shutdown"),
            "{out}"
        );
        persist::write_atomic(&dir.join("state.json"), &st(persist::RunStatus::Clean)).unwrap();
        assert!(
            check_config(&cfg)
                .unwrap()
                .contains("clean, nothing latched")
        );
        std::fs::write(dir.join("state.json"), "x").unwrap();
        let out = check_config(&cfg).unwrap();
        assert!(out.contains("UNUSABLE") && out.contains("corrupt"), "{out}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Issue 14, item 5: `gateway log-info DIR` lists each file with its duration, faults
    /// (a parked machine's trip once, as `not_armed(...)`), controller and how it ends; a file
    /// that is not one of this gateway's logs is listed as unreadable, not skipped.
    #[test]
    fn log_info_of_a_directory_lists_every_file_with_faults_and_controller() {
        use gateway_core::logging::{LogOptions, LogWriter};
        use gateway_core::record::{Record, SafetyEvent, SafetyRecord};
        use gateway_core::safety::Fault;
        let dir = std::env::temp_dir().join(format!("gw-log-info-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let model = |mode: &str| {
            let mut m = std::collections::BTreeMap::new();
            m.insert("mode".to_string(), mode.to_string());
            m.insert(
                "model_sha256".to_string(),
                "0123456789abcdef0123".to_string(),
            );
            ("model".to_string(), m)
        };
        let write = |name: &str, mode: &str, events: &[(u64, SafetyEvent, u64)], clean: bool| {
            let w = LogWriter::create(LogOptions {
                path: dir.join(name),
                compression: gateway_core::config::Compression::None,
                chunk_period_ms: 100,
                queue_records: 1024,
                bus_names: vec!["vcan0".into()],
                unix_offset_ns: 1_767_225_600_000_000_000,
                metadata: vec![gateway_core::logging::build_metadata(), model(mode)],
            })
            .unwrap();
            let sink = w.sink();
            for (t_ns, event, faults) in events {
                assert!(sink.log_blocking(&Record::Safety(SafetyRecord {
                    t_ns: *t_ns,
                    event: *event,
                    faults: *faults,
                })));
            }
            let meta = if clean {
                vec![("summary".to_string(), std::collections::BTreeMap::new())]
            } else {
                Vec::new()
            };
            w.finish(meta).unwrap();
        };
        let ws = Fault::Workspace.bit();
        write(
            "gateway-20260101T000000Z.mcap",
            "nmpc",
            &[
                (
                    1_000_000_000,
                    SafetyEvent::NotArmed {
                        fault: Fault::Workspace,
                    },
                    0,
                ),
                (
                    1_000_000_000,
                    SafetyEvent::Tripped {
                        fault: Fault::Workspace,
                        value: 0.4,
                        limit: 0.0,
                    },
                    ws,
                ),
                (
                    4_500_000_000,
                    SafetyEvent::Tripped {
                        fault: Fault::BoomSensorTimeout,
                        value: 80.0,
                        limit: 50.0,
                    },
                    ws | Fault::BoomSensorTimeout.bit(),
                ),
            ],
            true,
        );
        write(
            "gateway-20260101T010000Z.mcap",
            "pid",
            &[
                (2_000_000_000, SafetyEvent::ResetRequested, 0),
                (3_000_000_000, SafetyEvent::ResetRequested, 0),
            ],
            false,
        );
        std::fs::write(dir.join("notes.mcap"), b"not an MCAP file").unwrap();
        let files = log_dir_info(&dir).unwrap();
        let table = log_dir_table(&dir, &files);
        eprintln!("{table}");
        assert_eq!(files.len(), 3, "{files:?}");
        // Oldest first; the unreadable file (no start time) comes first.
        assert_eq!(files[0].file, "notes.mcap");
        assert!(files[0].end.starts_with("unreadable"), "{:?}", files[0]);
        let a = &files[1];
        assert_eq!(a.file, "gateway-20260101T000000Z.mcap");
        assert_eq!(a.faults, ["not_armed(workspace)", "boom_sensor_timeout"]);
        assert!((a.duration_s - 3.5).abs() < 1e-6, "{a:?}");
        assert_eq!(a.controller, "nmpc (model 0123456789ab)");
        assert_eq!(a.end, "clean");
        let b = &files[2];
        assert!(b.faults.is_empty(), "{b:?}");
        assert_eq!(b.controller, "pid");
        assert_eq!(b.end, "cut");
        assert!(
            table.contains("not_armed(workspace),boom_sensor_timeout"),
            "{table}"
        );
        assert!(log_dir_info(&dir.join("missing")).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
