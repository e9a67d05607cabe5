//! `gateway`: the command line. Parses arguments, loads the config, calls into the library
//! (`gateway::commands`, `gateway_core`); nothing else lives here.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use gateway::commands::{self, RemoteCommand, RemoteOptions};
use gateway_core::config::GatewayConfig;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "HIL gateway for a retrofitted 22-t excavator: NMPC, safety supervisor, CAN, MCAP logs",
    after_help = "Relative paths in a config file resolve against that file's directory. Without a \
                  config file (demo, replay without --config, the collect/train defaults) they \
                  resolve against the configs directory: $EXCAVATOR_CONFIGS, else ./configs, \
                  else /etc/excavator-nmpc (the first that exists)."
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum ExperimentCmd {
    /// The paper's experiments (no load, load sweep, mean against first, the scrap-handling
    /// task) and ablations, in lockstep simulated time; writes README.md, PNGs and JSON.
    Paper {
        /// Print one JSON object with every number as the last line.
        #[arg(long)]
        json: bool,
        /// Output directory (default docs/experiments).
        #[arg(long)]
        out: Option<std::path::PathBuf>,
        /// The CI subset: no load and 3 t with NMPC, PID low and high, and the task.
        #[arg(long)]
        quick: bool,
    },
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Experiments that check the paper's claims on the simulated excavator.
    #[command(subcommand)]
    Experiment(ExperimentCmd),
    /// Run the gateway in real time (SocketCAN, the CAN-over-UDP tunnel, or the simulated
    /// machine in-process), until SIGINT/SIGTERM; then the safe state and a counters summary.
    Run {
        /// The machine / deployment TOML.
        #[arg(long)]
        config: PathBuf,
        /// Run the loop thread at SCHED_FIFO with this priority (1..=99).
        #[arg(long, value_name = "PRIO")]
        rt_priority: Option<i32>,
        /// Lock all memory (mlockall).
        #[arg(long)]
        lock_memory: bool,
        /// Stop after this many seconds.
        #[arg(long, value_name = "S")]
        duration_s: Option<f64>,
        /// Operator reset at start: clear the faults restored from `[safety] state_file`
        /// (a crash, or faults latched at the last exit) through reset-to-start.
        #[arg(long)]
        reset: bool,
    },
    /// The embedded default: the simulated excavator in-process, the scrap-handling task;
    /// writes an MCAP log and a PNG plot, prints a summary.
    Demo {
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
        /// Config (default: the embedded configs/demo.toml, its model and task files from the
        /// configs directory: $EXCAVATOR_CONFIGS, ./configs or /etc/excavator-nmpc).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where the log and the plot go (default: `[logging] dir`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Serve the run live over the Foxglove WebSocket protocol (`[live] listen`, default
        /// ws://127.0.0.1:8765).
        #[arg(long)]
        live: bool,
        /// Run the simulation at 1x wall-clock speed (to watch it live).
        #[arg(long)]
        realtime: bool,
    },
    /// Re-run the controller on a recorded log in simulated time; report how its commands
    /// differ from the recorded ones.
    Replay {
        /// The MCAP log, or a can-utils log (`candump -l`), which needs `--config`.
        log: PathBuf,
        /// Config to replay with (default: the one recorded in an MCAP log), e.g. a new
        /// controller.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print the report as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Collect training data: collect mode against the simulated excavator in lockstep,
    /// faster than real time, MCAP logs (on a machine: `run` + `remote mode collect`).
    Collect(gateway::training::cli::CollectArgs),
    /// Train the SSMP model and the rolled single-step baseline from MCAP logs.
    Train(gateway::training::cli::TrainArgs),
    /// Evaluate a model like the paper: ARMSE tables, markdown report, plots.
    Eval(gateway::training::cli::EvalArgs),
    /// Summarise a log: metadata, messages per channel, safety and task events in order; or
    /// list a directory of logs with duration, faults and the controller used.
    LogInfo {
        /// The MCAP log, or a directory of them.
        log: PathBuf,
        /// The directory listing as one JSON array.
        #[arg(long)]
        json: bool,
    },
    /// Validate a config file and print what it sets up.
    CheckConfig {
        /// The config TOML.
        file: PathBuf,
    },
    /// Write a new pre-shared link key (64 hex digits) with owner-only permissions.
    Keygen {
        /// The key file to create (must not exist).
        file: PathBuf,
    },
    /// The remote station's client of the supervisory link.
    Remote {
        /// Config with the `[link]` table (address, key file, suite).
        #[arg(long)]
        config: PathBuf,
        /// Gateway address (default: `[link] listen`, loopback for 0.0.0.0).
        #[arg(long)]
        gateway: Option<SocketAddr>,
        /// Key file (default: `[link] key_file`).
        #[arg(long)]
        key: Option<PathBuf>,
        #[command(subcommand)]
        cmd: RemoteCmd,
    },
}

#[derive(Subcommand, Debug)]
enum RemoteCmd {
    /// Send a joint goal, degrees `[swing, boom, arm]`.
    Goal {
        /// Swing, deg.
        #[arg(allow_hyphen_values = true)]
        swing: f64,
        /// Boom, deg.
        #[arg(allow_hyphen_values = true)]
        boom: f64,
        /// Arm, deg.
        #[arg(allow_hyphen_values = true)]
        arm: f64,
        /// Goal id (echoed in telemetry).
        #[arg(long, default_value_t = 100)]
        id: u32,
    },
    /// Send the waypoints of a task file (`configs/tasks/*.toml`).
    Task {
        /// The task TOML.
        file: PathBuf,
    },
    /// Request a mode: run, stop, reset, collect or idle.
    Mode {
        /// The mode.
        #[arg(value_parser = gateway::remote::parse_mode)]
        mode: drivers::link::ModeRequest,
    },
    /// Keep a heartbeat going (until Ctrl-C).
    Heartbeat {
        /// Rate, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// Stop after this many.
        #[arg(long)]
        count: Option<u64>,
    },
    /// Show telemetry live (until Ctrl-C).
    Watch {
        /// One JSON object per line.
        #[arg(long)]
        json: bool,
        /// Also send heartbeats (always on when `[link] peer` is absent).
        #[arg(long)]
        heartbeat: bool,
        /// Stop after this many telemetry datagrams.
        #[arg(long)]
        count: Option<u64>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gateway: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn load(path: &std::path::Path) -> Result<GatewayConfig> {
    GatewayConfig::load(path).with_context(|| format!("loading {}", path.display()))
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::Run {
            config,
            rt_priority,
            lock_memory,
            duration_s,
            reset,
        } => {
            let cfg = load(&config)?;
            let law = gateway_core::control::ControlLaw::from_config(&cfg)?;
            let opts = commands::RunOptions {
                rt_priority,
                lock_memory,
                duration: duration_s.map(std::time::Duration::from_secs_f64),
                start_task: true,
                reset,
            };
            let report = commands::run(&cfg, law, &opts)?;
            println!(
                "gateway stopped ({:?}); counters:\n{}",
                report.exit,
                commands::counters_table(&report)
            );
            if let Some(e) = &report.state_write_error {
                anyhow::bail!("{e}");
            }
            // A run whose log stopped is a failed run (non-zero exit): the record of what
            // the machine did is incomplete.
            if let Some(why) = report.failure() {
                anyhow::bail!("{why}");
            }
        }
        Cmd::Demo {
            json,
            config,
            out,
            live,
            realtime,
        } => {
            let cfg = match &config {
                Some(p) => load(p)?,
                None => GatewayConfig::embedded_demo(&gateway_core::config::configs_dir())?,
            };
            let out = out.unwrap_or_else(|| cfg.resolve_path(&cfg.logging.dir));
            let r =
                gateway::demo::run_with(&cfg, &out, gateway::demo::DemoOptions { live, realtime })?;
            print!("{}", gateway::demo::table(&r));
            if json {
                println!("{}", gateway::demo::json(&r));
            }
            if !r.task.completed {
                anyhow::bail!("the demo task did not complete");
            }
        }
        Cmd::Replay { log, config, json } => {
            let candump = gateway_core::replay::is_candump(&log)?;
            let cfg = match &config {
                Some(p) => load(p)?,
                None if candump => anyhow::bail!(
                    "{}: a candump log holds no config: pass --config FILE (e.g. configs/bench-vcan.toml)",
                    log.display()
                ),
                None => {
                    gateway_core::replay::log_config(&log, &gateway_core::config::configs_dir())?
                }
            };
            let (law, name, fallback) = gateway_core::control::law_with_fallback(&cfg)?;
            let r = if candump {
                gateway_core::replay::replay_candump(&log, &cfg, law)?
            } else {
                gateway_core::replay::replay(&log, &cfg, law)?
            };
            if json {
                println!("{}", serde_json::to_string(&r)?);
            } else {
                print!(
                    "{}",
                    gateway_core::replay::table(&r, name, fallback.as_deref())
                );
            }
        }
        Cmd::Experiment(ExperimentCmd::Paper { json, out, quick }) => {
            let opts = gateway::experiment::Options {
                quick,
                configs: gateway_core::config::configs_dir(),
                out: out.unwrap_or_else(gateway::experiment::default_out),
            };
            let o = gateway::experiment::paper(&opts)?;
            println!("report: {}", o.readme.display());
            for c in &o.claims {
                println!(
                    "  {:<14} {}: {}",
                    if c.holds { "holds" } else { "DOES NOT HOLD" },
                    c.text,
                    c.evidence
                );
            }
            if json {
                println!("{}", o.json);
            }
        }
        Cmd::Collect(a) => print!("{}", gateway::training::cli::run_collect(&a)?),
        Cmd::Train(a) => {
            // SAFETY: the process is still single-threaded here (nothing has spawned yet).
            unsafe { gateway::training::cli::set_threads(a.threads) };
            let line = std::env::args().collect::<Vec<_>>().join(" ");
            print!("{}", gateway::training::cli::run_train(&a, &line)?);
        }
        Cmd::Eval(a) => print!("{}", gateway::training::cli::run_eval(&a)?),
        Cmd::LogInfo { log, json } if log.is_dir() => {
            let files = commands::log_dir_info(&log)?;
            if json {
                println!("{}", serde_json::to_string(&files)?);
            } else {
                print!("{}", commands::log_dir_table(&log, &files));
            }
        }
        Cmd::LogInfo { log, .. } => print!("{}", commands::log_info(&log)?),
        Cmd::CheckConfig { file } => print!("{}", commands::check_config(&file)?),
        Cmd::Keygen { file } => {
            commands::keygen(&file)?;
            println!("wrote a new link key to {} (mode 0600)", file.display());
        }
        Cmd::Remote {
            config,
            gateway,
            key,
            cmd,
        } => {
            let cfg = load(&config)?;
            let cmd = match cmd {
                RemoteCmd::Goal {
                    swing,
                    boom,
                    arm,
                    id,
                } => RemoteCommand::Goal {
                    q_deg: [swing, boom, arm],
                    id,
                },
                RemoteCmd::Task { file } => RemoteCommand::Task { file },
                RemoteCmd::Mode { mode } => RemoteCommand::Mode(mode),
                RemoteCmd::Heartbeat { hz, count } => RemoteCommand::Heartbeat { hz, count },
                RemoteCmd::Watch {
                    json,
                    heartbeat,
                    count,
                } => RemoteCommand::Watch {
                    json,
                    heartbeat,
                    count,
                },
            };
            let opts = RemoteOptions {
                gateway,
                key_file: key,
            };
            commands::remote(&cfg, &opts, &cmd)?;
        }
    }
    Ok(())
}
