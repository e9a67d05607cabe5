//! The `gateway` and `plant` binaries as separate processes on real SocketCAN (vcan0), driven
//! over the authenticated UDP link on loopback by this test process itself (one station
//! session for heartbeats and commands, telemetry decoded here), observed with can-utils'
//! `candump`. The scenario runs twice: with the PID baseline and with the shipped NMPC.
//!
//! 0. latency probe: with the plant running, the gateway's tick mechanism (a `timerfd` tick
//!    at `SCHED_FIFO` 10, [`gateway_core::rt::Ticker`]) and the plant's (a 1 ms tokio interval
//!    at nice -15) are timed for a few seconds; the wake-up lateness histogram is printed as
//!    one JSON line, and inside User-Mode Linux the timing overlay merged over the bench
//!    config is derived from it (natively the bench config runs unchanged);
//! 1. start-up: the gateway arms (idle, no fault) once the plant's sensors arrive; candump sees
//!    its valve commands and TSC1 at 50 Hz;
//! 2. goal + run over the link: the machine moves towards the goal;
//! 3. injection of one boom-inclinometer frame with figure of merit "error" (written to vcan0
//!    from this process): the gateway latches a fault and the bus carries the safe state
//!    within one tick; no resume until a reset, which re-arms at the start pose;
//! 4. a bus-off error frame written to vcan0: latched, and the controller's "restarted" error
//!    frame does not resume motion;
//! 5. fault injection: SIGKILL the plant while moving: the dead sensors trip the gateway and
//!    the safe state is on the bus within the sensor timeout plus a tick;
//! 6. SIGTERM: the gateway's last frames are the safe state, it exits 0, and its MCAP log
//!    reads back (with the NMPC: its solve times, printed).
//!
//! No process is launched once the gateway runs (every launch stalls UML's single CPU for
//! tens of ms): the key, the configs and `check-config` come first, then candump and the
//! plant, the probe, the gateway; everything after is sockets and signals from this process.
//!
//! Run through `vcan-runner` (EXCAVATOR_BIN_DIR). Reaction times are asserted with
//! tolerances and printed as one JSON line per controller.

use std::io::Write as _;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use drivers::inclinometer::{FigureOfMerit, SlopeAxis, SlopeReading};
use drivers::j1939::Param;
use drivers::link::{
    AuthSuite, Direction, Goal, LinkMessage, LinkReceiver, LinkSender, MAX_PACKET_LEN, ModeRequest,
    OperatingMode, ReceiverLimits,
};
use drivers::valve::ValveState;
use drivers::{BusConfig, BusMap, BusMessage, CanFrame, Inclinometer, Joint};

/// A child process, killed on drop (named for the messages).
struct Proc(Child, &'static str);

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            eprintln!("stopping {} (pid {})", self.1, self.0.id());
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn bin(name: &str) -> PathBuf {
    let dir = std::env::var("EXCAVATOR_BIN_DIR")
        .expect("EXCAVATOR_BIN_DIR unset: run through `cargo run -p vcan_tests --bin vcan-runner`");
    PathBuf::from(dir).join(name)
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn unix_us() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e6
}

/// The working directory: key, configs, logs.
fn workdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gw-vcan-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn in_uml() -> bool {
    std::env::var("VCAN_TESTS_IN_UML").is_ok()
}

/// Lowers (or raises) the calling thread's nice value (Linux: per thread).
fn set_thread_nice(nice: i32) {
    // SAFETY: setpriority with who = 0 acts on the calling thread; no pointers.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) };
    assert_eq!(
        rc,
        0,
        "setpriority({nice}): {}",
        std::io::Error::last_os_error()
    );
}

// ----- latency probe ---------------------------------------------------------------------

/// Wake-up lateness samples of one periodic mechanism, ns.
#[derive(Debug, Clone)]
struct Lateness {
    name: &'static str,
    period_ms: f64,
    sorted_ns: Vec<u64>,
    /// Wake-ups with their scheduled time, ns (for the overrun replay), gateway probe only.
    wakes: Vec<(u64, u64)>,
}

impl Lateness {
    fn new(name: &'static str, period_ms: f64, mut ns: Vec<u64>, wakes: Vec<(u64, u64)>) -> Self {
        ns.sort_unstable();
        Self {
            name,
            period_ms,
            sorted_ns: ns,
            wakes,
        }
    }

    /// The `p` quantile (nearest rank), ms.
    fn q_ms(&self, p: f64) -> f64 {
        let n = self.sorted_ns.len();
        if n == 0 {
            return f64::NAN;
        }
        let rank = ((n as f64 * p).ceil() as usize).clamp(1, n);
        self.sorted_ns[rank - 1] as f64 * 1e-6
    }

    fn max_ms(&self) -> f64 {
        self.q_ms(1.0)
    }

    fn json(&self) -> serde_json::Value {
        // Bins: [0,0.1) [0.1,0.2) [0.2,0.5) [0.5,1) [1,2) [2,5) [5,10) [10,20) [20,50) [50,∞) ms.
        let edges = [
            0.1,
            0.2,
            0.5,
            1.0,
            2.0,
            5.0,
            10.0,
            20.0,
            50.0,
            f64::INFINITY,
        ];
        let mut counts = [0u64; 10];
        for &v in &self.sorted_ns {
            let ms = v as f64 * 1e-6;
            let i = edges.iter().position(|e| ms < *e).unwrap_or(9);
            counts[i] += 1;
        }
        serde_json::json!({
            "mechanism": self.name,
            "period_ms": self.period_ms,
            "samples": self.sorted_ns.len(),
            "p50_ms": self.q_ms(0.5),
            "p99_ms": self.q_ms(0.99),
            "p999_ms": self.q_ms(0.999),
            "max_ms": self.max_ms(),
            "histogram_ms": {
                "<0.1": counts[0], "0.1-0.2": counts[1], "0.2-0.5": counts[2], "0.5-1": counts[3],
                "1-2": counts[4], "2-5": counts[5], "5-10": counts[6], "10-20": counts[7],
                "20-50": counts[8], ">=50": counts[9],
            },
        })
    }
}

/// The gateway's tick mechanism: a `timerfd` [`gateway_core::rt::Ticker`] on a current-thread
/// tokio runtime, at `SCHED_FIFO` `prio` (the test starts the gateway with `--rt-priority 10`)
/// or at nice `nice`, for `max_ticks` ticks or until `stop`. Lateness is taken from the first
/// deadline a wake-up served (a wake-up that also covers skipped ticks is late by the whole
/// stall).
fn ticker_thread(
    name: &'static str,
    period_ms: u64,
    prio: Option<i32>,
    nice: Option<i32>,
    max_ticks: usize,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Lateness> {
    std::thread::spawn(move || {
        if let Some(p) = prio {
            gateway_core::clock::set_realtime_priority(p).expect("SCHED_FIFO for the probe");
        }
        if let Some(n) = nice {
            set_thread_nice(n);
        }
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let period_ns = period_ms * 1_000_000;
        let (late, wakes) = rt.block_on(async {
            let mut t = gateway_core::rt::Ticker::new(period_ns).unwrap();
            let mut late = Vec::with_capacity(max_ticks.min(100_000));
            let mut wakes = Vec::with_capacity(max_ticks.min(100_000));
            while late.len() < max_ticks && !stop.load(Ordering::Relaxed) {
                let i = t.tick().await.unwrap();
                let first_due = i.scheduled_ns - i.missed * period_ns;
                late.push(i.woke_ns.saturating_sub(first_due));
                wakes.push((i.woke_ns, i.missed));
            }
            (late, wakes)
        });
        Lateness::new(name, period_ms as f64, late, wakes)
    })
}

fn probe_gateway_ticker(period_ms: u64, secs: f64, prio: i32) -> std::thread::JoinHandle<Lateness> {
    ticker_thread(
        "gateway: timerfd Ticker, SCHED_FIFO 10",
        period_ms,
        Some(prio),
        None,
        (secs * 1000.0 / period_ms as f64) as usize,
        Arc::new(AtomicBool::new(false)),
    )
}

/// Cheap probes that run through a whole scenario (50 and 100 wake-ups a second), to tell a
/// failure that follows a stall beyond what the overlay covers from one that does not.
struct Monitor {
    stop: Arc<AtomicBool>,
    gw: std::thread::JoinHandle<Lateness>,
    plant: std::thread::JoinHandle<Lateness>,
}

impl Monitor {
    fn start() -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        Self {
            gw: ticker_thread(
                "monitor: timerfd Ticker 20 ms, SCHED_FIFO 10",
                20,
                Some(10),
                None,
                usize::MAX,
                stop.clone(),
            ),
            plant: ticker_thread(
                "monitor: timerfd Ticker 10 ms, nice -15",
                10,
                None,
                Some(-15),
                usize::MAX,
                stop.clone(),
            ),
            stop,
        }
    }

    fn stop(self) -> (Lateness, Lateness) {
        self.stop.store(true, Ordering::Relaxed);
        (self.gw.join().unwrap(), self.plant.join().unwrap())
    }
}

/// The plant's mechanism: a 1 ms `tokio::time::interval` with `MissedTickBehavior::Skip` at
/// nice -15 (how the test starts the plant).
fn probe_plant_interval(secs: f64, nice: i32) -> std::thread::JoinHandle<Lateness> {
    std::thread::spawn(move || {
        set_thread_nice(nice);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let late = rt.block_on(async {
            let mut iv = tokio::time::interval(Duration::from_millis(1));
            iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let end = tokio::time::Instant::now() + Duration::from_secs_f64(secs);
            let mut late = Vec::with_capacity((secs * 1000.0) as usize + 16);
            loop {
                let due = iv.tick().await;
                let now = tokio::time::Instant::now();
                late.push(now.saturating_duration_since(due).as_nanos() as u64);
                if now >= end {
                    break;
                }
            }
            late
        });
        Lateness::new(
            "plant: tokio interval 1 ms, nice -15",
            1.0,
            late,
            Vec::new(),
        )
    })
}

/// Both probes at once, for `secs`, while whatever runs now (the plant, candump) loads the CPU.
fn probe_latency(secs: f64) -> (Lateness, Lateness) {
    let g = probe_gateway_ticker(20, secs, 10);
    let p = probe_plant_interval(secs, -15);
    (g.join().unwrap(), p.join().unwrap())
}

/// The overruns the supervisor would count (ticks later than period + `tol_ms` after the
/// previous one, plus each skipped tick) in the worst `window` ticks of the probe.
fn worst_overruns_in_window(g: &Lateness, tol_ms: f64, window: usize) -> usize {
    let limit = ((g.period_ms + tol_ms) * 1e6) as u64;
    let per_tick: Vec<usize> = g
        .wakes
        .windows(2)
        .map(|w| usize::from(w[1].0 - w[0].0 > limit) + w[1].1 as usize)
        .collect();
    per_tick
        .windows(window.min(per_tick.len()).max(1))
        .map(|w| w.iter().sum())
        .max()
        .unwrap_or(0)
}

/// Rounds `ms` up to a multiple of 10 ms.
fn ceil10(ms: f64) -> u32 {
    ((ms / 10.0).ceil() * 10.0) as u32
}

/// The bench config's timing values (`configs/excavator-22t.toml`), which the overlay widens.
struct Bench {
    sensor_timeout_ms: u32,
    engine_timeout_ms: u32,
    valve_feedback_timeout_ms: u32,
    velocity_window_ms: u32,
    acceleration_window_ms: u32,
    overrun_tolerance_ms: u32,
    max_overruns: u32,
    overrun_window_ticks: u32,
    command_max_age_ms: u32,
    controller_budget_ms: f64,
    link_timeout_ms: u32,
    period_ms: u32,
    swing_speed_mismatch_deg_s: f64,
    /// The fastest the swing moves in the scenario: a joint goal's speed limit, or the
    /// reset-to-start's (deg/s).
    swing_speed_deg_s: f64,
}

fn bench() -> Bench {
    let c = gateway_core::config::GatewayConfig::load(&repo().join("configs/bench-vcan.toml"))
        .expect("configs/bench-vcan.toml");
    Bench {
        sensor_timeout_ms: c.sensors.boom_timeout_ms,
        engine_timeout_ms: c.sensors.engine_timeout_ms,
        valve_feedback_timeout_ms: c.sensors.valve_feedback_timeout_ms,
        velocity_window_ms: c.sensors.velocity_window_ms,
        acceleration_window_ms: c.sensors.acceleration_window_ms,
        overrun_tolerance_ms: c.safety.overrun_tolerance_ms,
        max_overruns: c.safety.max_overruns,
        overrun_window_ticks: c.safety.overrun_window_ticks,
        command_max_age_ms: c.safety.command_max_age_ms,
        controller_budget_ms: c.safety.controller_budget_ms,
        link_timeout_ms: c.safety.link_timeout_ms,
        period_ms: c.machine.period_ms,
        swing_speed_mismatch_deg_s: c.safety.swing_speed_mismatch_deg_s,
        swing_speed_deg_s: c
            .task
            .joint_goal_speed_rad_s
            .to_degrees()
            .max(c.safety.reset.max_speed_deg_s[0]),
    }
}

/// Heartbeat period of the test's station, ms.
const HEARTBEAT_MS: u64 = 100;

/// Seconds of latency probing before each gateway start.
const PROBE_S: f64 = 10.0;

/// Margin over the probe's worst lateness. The host is shared (other builds), and its load
/// changes over a run: in one boot a 95 ms plant stall came after a probe whose maximum was
/// 16 ms, and tripped a 90 ms sensor timeout derived with a margin of 2.
const MARGIN: f64 = 4.0;

/// The timing the gateway runs with here: natively the bench config's; inside UML the bench
/// values widened by what the probe measured. `extra(L) = ceil10(MARGIN × L)`: the worst
/// measured lateness times the margin, rounded up to 10 ms.
/// - sensor timeouts (and the engine's, the valve feedback's): bench + extra(plant);
/// - estimator windows: bench + extra(plant) (so that a dead sensor still times out before
///   its estimate runs out of samples);
/// - overrun tolerance: bench + extra(gateway); max overruns: the most the supervisor would
///   have counted in any window of the probe under that tolerance, plus one, at least bench;
/// - command age: at least a period + extra(gateway) (a late tick holds the last command);
/// - controller budget: unchanged (the NMPC's solve times measured in UML, printed at the
///   end, are far below it);
/// - link timeout: at least the heartbeat period + extra(plant) (the station is a nice -15
///   thread like the plant);
/// - swing speed mismatch (the encoder's speed field against the derivative of its
///   positions): a stall of L leaves the newest samples of the velocity window W misplaced by
///   v·L at speed v, and the quadratic fit's end-point slope weighs them by a few 1/W (1.4/W
///   for the newest of 21 samples): bench + 4·v·extra(plant)/W, v the fastest the swing moves
///   here. Measured without it: 14.7 °/s against the bench's 10 after a 60 ms stall.
#[derive(Debug, Clone)]
struct Timing {
    sensor_timeout_ms: u32,
    engine_timeout_ms: u32,
    valve_feedback_timeout_ms: u32,
    velocity_window_ms: u32,
    acceleration_window_ms: u32,
    overrun_tolerance_ms: u32,
    max_overruns: u32,
    command_max_age_ms: u32,
    controller_budget_ms: f64,
    link_timeout_ms: u32,
    swing_speed_mismatch_deg_s: f64,
    /// Lateness of the gateway's loop and of the plant the overlay absorbs (ms).
    covered_gw_ms: f64,
    covered_plant_ms: f64,
    derived: bool,
}

impl Timing {
    fn bench(b: &Bench) -> Self {
        Self {
            sensor_timeout_ms: b.sensor_timeout_ms,
            engine_timeout_ms: b.engine_timeout_ms,
            valve_feedback_timeout_ms: b.valve_feedback_timeout_ms,
            velocity_window_ms: b.velocity_window_ms,
            acceleration_window_ms: b.acceleration_window_ms,
            overrun_tolerance_ms: b.overrun_tolerance_ms,
            max_overruns: b.max_overruns,
            command_max_age_ms: b.command_max_age_ms,
            controller_budget_ms: b.controller_budget_ms,
            link_timeout_ms: b.link_timeout_ms,
            swing_speed_mismatch_deg_s: b.swing_speed_mismatch_deg_s,
            covered_gw_ms: f64::INFINITY,
            covered_plant_ms: f64::INFINITY,
            derived: false,
        }
    }

    fn derive(b: &Bench, gw: &Lateness, plant: &Lateness) -> Self {
        let x_gw = ceil10(MARGIN * gw.max_ms());
        let x_pl = ceil10(MARGIN * plant.max_ms());
        // Longer by the same extra as the timeouts: an estimate goes invalid once its window
        // holds fewer than min_samples samples, after a silence of about window − (min_samples
        // − 1) sensor periods; widening both by extra keeps the sensor timeout first, as in the
        // bench config (a window of 40 ms + extra let the PID's step fail, and trip
        // controller_fault, before the timeout after the plant's SIGKILL).
        let velocity_window_ms = b.velocity_window_ms + x_pl;
        let overrun_tolerance_ms = b.overrun_tolerance_ms + x_gw;
        let counted = worst_overruns_in_window(
            gw,
            f64::from(overrun_tolerance_ms),
            b.overrun_window_ticks as usize,
        ) as u32;
        Self {
            sensor_timeout_ms: b.sensor_timeout_ms + x_pl,
            engine_timeout_ms: b.engine_timeout_ms + x_pl,
            valve_feedback_timeout_ms: b.valve_feedback_timeout_ms + x_pl,
            velocity_window_ms,
            acceleration_window_ms: b.acceleration_window_ms + x_pl,
            overrun_tolerance_ms,
            max_overruns: b.max_overruns.max(counted + 1).min(b.overrun_window_ticks),
            command_max_age_ms: b.command_max_age_ms.max(b.period_ms + x_gw),
            controller_budget_ms: b.controller_budget_ms,
            link_timeout_ms: b.link_timeout_ms.max(HEARTBEAT_MS as u32 + x_pl),
            swing_speed_mismatch_deg_s: (b.swing_speed_mismatch_deg_s
                + 4.0 * b.swing_speed_deg_s * f64::from(x_pl) / f64::from(velocity_window_ms))
            .ceil(),
            covered_gw_ms: f64::from(x_gw),
            covered_plant_ms: f64::from(x_pl),
            derived: true,
        }
    }

    /// The TOML merged over the bench config (empty when nothing is widened).
    fn overlay(&self) -> String {
        if !self.derived {
            return String::new();
        }
        format!(
            "\n# Derived at test start from the latency probe of this UML boot (gateway_on_vcan.rs, Timing).\n\
             [sensors]\nboom_timeout_ms = {st}\narm_timeout_ms = {st}\nswing_timeout_ms = {st}\n\
             engine_timeout_ms = {}\nvalve_feedback_timeout_ms = {}\nvelocity_window_ms = {}\n\
             acceleration_window_ms = {}\n\n[safety]\noverrun_tolerance_ms = {}\nmax_overruns = {}\n\
             command_max_age_ms = {}\nlink_timeout_ms = {}\nswing_speed_mismatch_deg_s = {:.1}\n",
            self.engine_timeout_ms,
            self.valve_feedback_timeout_ms,
            self.velocity_window_ms,
            self.acceleration_window_ms,
            self.overrun_tolerance_ms,
            self.max_overruns,
            self.command_max_age_ms,
            self.link_timeout_ms,
            self.swing_speed_mismatch_deg_s,
            st = self.sensor_timeout_ms,
        )
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "derived_from_probe": self.derived,
            "sensor_timeout_ms": self.sensor_timeout_ms,
            "engine_timeout_ms": self.engine_timeout_ms,
            "valve_feedback_timeout_ms": self.valve_feedback_timeout_ms,
            "velocity_window_ms": self.velocity_window_ms,
            "acceleration_window_ms": self.acceleration_window_ms,
            "overrun_tolerance_ms": self.overrun_tolerance_ms,
            "max_overruns": self.max_overruns,
            "command_max_age_ms": self.command_max_age_ms,
            "controller_budget_ms": self.controller_budget_ms,
            "link_timeout_ms": self.link_timeout_ms,
            "swing_speed_mismatch_deg_s": self.swing_speed_mismatch_deg_s,
            "covers_lateness_ms": {"gateway": self.covered_gw_ms, "plant": self.covered_plant_ms},
        })
    }
}

// ----- configs ---------------------------------------------------------------------------

/// Gateway link addresses of the test (the config's `listen` and `peer`).
const GATEWAY_LINK: &str = "127.0.0.1:47100";
const STATION_LINK: &str = "127.0.0.1:47101";

/// The key file (`gateway keygen`) and the gateway's config: the bench file with this test's
/// key, station address and log dir, the controller under test, and the timing overlay.
/// Validated with `check-config` before anything runs.
fn gateway_config(dir: &Path, controller: &str, timing: &Timing) -> (PathBuf, PathBuf) {
    let key = dir.join("link.key");
    let st = Command::new(bin("gateway"))
        .arg("keygen")
        .arg(&key)
        .status()
        .unwrap();
    assert!(st.success(), "gateway keygen");
    // Relative paths resolve against the file that holds them: this one is in `dir`, so the
    // shipped model is named absolutely.
    let models = repo().join("configs/models");
    let text = format!(
        "include = \"{}\"\n\n[controller]\nmode = \"{controller}\"\n\n[controller.model]\nweights_path = \"{}\"\nmetadata_path = \"{}\"\n\n[link]\nenabled = true\nlisten = \"{GATEWAY_LINK}\"\npeer = \"{STATION_LINK}\"\nkey_file = \"{}\"\n\n[logging]\nenabled = true\ndir = \"{}\"\n{}",
        repo().join("configs/bench-vcan.toml").display(),
        models.join("ssmp.safetensors").display(),
        models.join("ssmp.json").display(),
        key.display(),
        dir.join("logs").display(),
        timing.overlay(),
    );
    let p = dir.join("gateway.toml");
    std::fs::write(&p, text).unwrap();
    let out = Command::new(bin("gateway"))
        .arg("check-config")
        .arg(&p)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "check-config: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (p, key)
}

// ----- the station: link driven from this process ----------------------------------------

/// The remote station inside the test: one link session (random 128-bit id, the keygen'd
/// key) for heartbeats and commands, so the gateway binds this session as the supervising
/// station; a heartbeat thread and a telemetry thread at nice -15 (they stand for another
/// computer, as the plant does).
struct Station {
    tx: Arc<Mutex<LinkSender>>,
    sock: UdpSocket,
    gateway: SocketAddr,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
    rx: mpsc::Receiver<serde_json::Value>,
    last: Option<serde_json::Value>,
    /// The gateway's stderr file, shown when telemetry does not come.
    gateway_stderr: Option<PathBuf>,
}

fn send_sealed(tx: &Mutex<LinkSender>, sock: &UdpSocket, to: SocketAddr, msg: &LinkMessage) {
    let mut buf = [0u8; MAX_PACKET_LEN];
    // Sealed and sent under the lock: sequence numbers go out in order.
    let tx = &mut *tx.lock().unwrap();
    let n = tx
        .seal(msg, gateway_core::clock::unix_now_ns(), &mut buf)
        .expect("sealing a station datagram");
    sock.send_to(&buf[..n], to).expect("sending to the gateway");
}

const fn mode_name(m: OperatingMode) -> &'static str {
    match m {
        OperatingMode::Idle => "idle",
        OperatingMode::Run => "run",
        OperatingMode::Collect => "collect",
        OperatingMode::ResetToStart => "reset_to_start",
        OperatingMode::Stopped => "stopped",
        OperatingMode::Faulted => "faulted",
    }
}

impl Station {
    fn start(key_file: &Path) -> Self {
        let key = gateway_core::link::load_key(key_file).expect("the keygen'd key loads");
        let session = gateway_core::link::random_session().expect("/dev/urandom");
        let suite = AuthSuite::ChaCha20Poly1305;
        let tx = Arc::new(Mutex::new(LinkSender::new(
            &key,
            suite,
            Direction::StationToGateway,
            session,
        )));
        let mut rx_link = LinkReceiver::new(
            &key,
            suite,
            Direction::GatewayToStation,
            ReceiverLimits {
                max_age_ns: 200_000_000,
                max_future_ns: 200_000_000,
            },
        );
        let sock = UdpSocket::bind(STATION_LINK).expect("binding the station address");
        sock.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let gateway: SocketAddr = GATEWAY_LINK.parse().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        {
            let (tx, sock, stop) = (tx.clone(), sock.try_clone().unwrap(), stop.clone());
            threads.push(std::thread::spawn(move || {
                set_thread_nice(-15);
                let mut counter = 0u32;
                let mut next = Instant::now();
                while !stop.load(Ordering::Relaxed) {
                    counter = counter.wrapping_add(1);
                    send_sealed(&tx, &sock, gateway, &LinkMessage::Heartbeat { counter });
                    next += Duration::from_millis(HEARTBEAT_MS);
                    std::thread::sleep(next.saturating_duration_since(Instant::now()));
                }
            }));
        }
        let (chan, rx) = mpsc::channel();
        {
            let (sock, stop) = (sock.try_clone().unwrap(), stop.clone());
            threads.push(std::thread::spawn(move || {
                set_thread_nice(-15);
                let mut buf = [0u8; MAX_PACKET_LEN + 1];
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, _)) = sock.recv_from(&mut buf) else {
                        continue;
                    };
                    let Ok(r) = rx_link.open(&mut buf[..n], gateway_core::clock::unix_now_ns())
                    else {
                        continue;
                    };
                    let LinkMessage::Telemetry(t) = r.msg else {
                        continue;
                    };
                    let v = serde_json::json!({
                        "mode": mode_name(t.mode),
                        "q_rad": t.q_rad,
                        "qd_rad_s": t.qd_rad_s,
                        "u": t.u,
                        "faults": t.faults,
                        "fault_names": gateway_core::fault::fault_names(t.faults),
                        "ticks": t.counters[0],
                        "overruns": t.counters[1],
                        "goal_id": t.goal_id,
                        "seq": r.seq,
                    });
                    if chan.send(v).is_err() {
                        break;
                    }
                }
            }));
        }
        Self {
            tx,
            sock,
            gateway,
            stop,
            threads,
            rx,
            last: None,
            gateway_stderr: None,
        }
    }

    fn send(&self, msg: &LinkMessage) {
        send_sealed(&self.tx, &self.sock, self.gateway, msg);
    }

    fn mode(&self, m: ModeRequest) {
        self.send(&LinkMessage::Mode(m));
    }

    fn goal(&self, goal_id: u32, q_deg: [f64; 3]) {
        self.send(&LinkMessage::Goal(Goal::Joints {
            goal_id,
            q_rad: q_deg.map(|d| d.to_radians() as f32),
        }));
    }

    /// Waits up to `timeout` for telemetry satisfying `pred`; the last one seen on failure.
    fn until(
        &mut self,
        timeout: Duration,
        what: &str,
        pred: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if let Ok(v) = self.rx.recv_timeout(Duration::from_millis(200)) {
                let ok = pred(&v);
                self.last = Some(v.clone());
                if ok {
                    return v;
                }
            }
        }
        let stderr = self
            .gateway_stderr
            .as_ref()
            .and_then(|p| std::fs::read_to_string(p).ok())
            .unwrap_or_default();
        let tail: Vec<&str> = stderr.lines().rev().take(30).collect();
        panic!(
            "no telemetry with {what} within {timeout:?}; last: {:?}\ngateway stderr (last lines, newest first):\n{}",
            self.last,
            tail.join("\n")
        );
    }
}

impl Drop for Station {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}
fn mode_is(v: &serde_json::Value, m: &str) -> bool {
    v["mode"] == m
}

fn faults(v: &serde_json::Value) -> Vec<String> {
    v["fault_names"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|s| s.as_str().map(String::from))
                .collect()
        })
        .unwrap_or_default()
}

/// candump -L output: `(sec.usec) vcan0 ID#DATA`.
fn parse_candump(text: &str) -> Vec<(f64, CanFrame)> {
    let mut v = Vec::new();
    for l in text.lines() {
        let mut it = l.split_whitespace();
        let (Some(ts), Some(_if), Some(fr)) = (it.next(), it.next(), it.next()) else {
            continue;
        };
        let Ok(t) = ts.trim_matches(['(', ')']).parse::<f64>() else {
            continue;
        };
        let Some((id, data)) = fr.split_once('#') else {
            continue;
        };
        let Ok(id) = u32::from_str_radix(id, 16) else {
            continue;
        };
        let bytes: Vec<u8> = (0..data.len() / 2)
            .filter_map(|i| u8::from_str_radix(&data[2 * i..2 * i + 2], 16).ok())
            .collect();
        let f = if fr.split_once('#').unwrap().0.len() == 8 {
            CanFrame::new_extended(id, &bytes)
        } else {
            CanFrame::new_standard(id, &bytes)
        };
        if let Ok(f) = f {
            v.push((t * 1e6, f));
        }
    }
    v
}

/// Valve commands from the gateway: (time µs, joint, flow u, blocked).
fn valve_commands(bus: &BusMap, dump: &[(f64, CanFrame)]) -> Vec<(f64, Joint, f64, bool)> {
    dump.iter()
        .filter_map(|(t, f)| match bus.classify(f) {
            Ok(BusMessage::ValveCommand { joint, command }) => Some((
                *t,
                joint,
                command.to_u(),
                command.state == ValveState::Block,
            )),
            _ => None,
        })
        .collect()
}

/// First time after `from` (µs) at which all three sections were commanded Block.
fn safe_state_after(cmds: &[(f64, Joint, f64, bool)], from: f64) -> Option<f64> {
    let mut seen = [false; 3];
    for (t, j, _, blocked) in cmds.iter().filter(|c| c.0 >= from) {
        if *blocked {
            seen[j.index()] = true;
            if seen.iter().all(|b| *b) {
                return Some(*t);
            }
        } else {
            seen = [false; 3];
        }
    }
    None
}

fn moving_after(cmds: &[(f64, Joint, f64, bool)], from: f64) -> bool {
    cmds.iter().any(|c| c.0 >= from && !c.3 && c.2.abs() > 0.05)
}

/// Writes `frame` to vcan0 from this process (no `cansend` launch inside the measured window).
fn send_frame(s: &socketcan::CanSocket, frame: &CanFrame) {
    use socketcan::{EmbeddedFrame, ExtendedId, Id, Socket, StandardId};
    let id: Id = if frame.is_extended() {
        Id::Extended(ExtendedId::new(frame.id()).unwrap())
    } else {
        Id::Standard(StandardId::new(frame.id() as u16).unwrap())
    };
    let f = socketcan::CanFrame::new(id, frame.data()).unwrap();
    s.write_frame(&f).expect("writing a frame to vcan0");
}

fn write_error_frame(s: &socketcan::CanSocket, bits: u32) {
    use socketcan::{CanErrorFrame, CanFrame as ScFrame, Socket};
    let f = CanErrorFrame::new_error(bits, &[0; 8]).unwrap();
    s.write_frame(&ScFrame::Error(f))
        .expect("writing an error frame to vcan0");
}

fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) with a pid this test started; no pointers.
    let rc = unsafe { libc::kill(pid as libc::pid_t, sig) };
    assert_eq!(
        rc,
        0,
        "kill({pid}, {sig}): {}",
        std::io::Error::last_os_error()
    );
}

/// Quantiles (nearest rank) of `v`, which is sorted here.
fn quantiles(v: &mut [f64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1];
    serde_json::json!({"n": v.len(), "p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": q(1.0)})
}

/// What the MCAP log says about the controller: `/nmpc` solve times and outcomes.
fn controller_stats(log: &Path) -> serde_json::Value {
    let mut r = gateway_core::logging::reader::LogReader::open(log).unwrap();
    let mut solve_ms = Vec::new();
    let mut outcomes = std::collections::BTreeMap::<String, u64>::new();
    while let Some(Ok(m)) = r.next_message() {
        if m.topic == "/nmpc" {
            if let Some(s) = m.body["solve_ms"].as_f64() {
                solve_ms.push(s);
            }
            let o = m.body["outcome"].as_str().unwrap_or("?").to_string();
            *outcomes.entry(o).or_default() += 1;
        }
    }
    serde_json::json!({"solve_ms": quantiles(&mut solve_ms), "outcomes": outcomes})
}

/// Starts `candump` and the plant, the processes that stand for the bus analyser and the
/// machine. The plant reads the shipped machine file as a bench user's would: it starts at
/// the start pose, inside the workspace.
fn start_bus(dir: &Path) -> (Proc, Proc, PathBuf) {
    let dump_path = dir.join("candump.log");
    let dump_file = std::fs::File::create(&dump_path).unwrap();
    let candump = Proc(
        // At the plant's niceness, with a 4 MiB receive buffer: starved at nice 0 under UML it
        // lost 40 % of the gateway's frames (vcan drops what a full socket cannot take).
        Command::new("nice")
            .args(["-n", "-15", "candump", "-r", "4194304", "-L", "vcan0"])
            .stdout(dump_file)
            .spawn()
            .expect("candump (can-utils)"),
        "candump",
    );
    // The plant stands in for the machine's ECUs, which never wait for a busy computer: it
    // runs at nice -15, so the rest of UML's single CPU cannot starve its sensors into a
    // (correct, but unwanted here) sensor-timeout trip. Not SCHED_FIFO: its 1 kHz loop under
    // UML would then starve the gateway's loop instead.
    let plant = Proc(
        Command::new("nice")
            .args(["-n", "-15"])
            .arg(bin("plant"))
            .arg("--config")
            .arg(repo().join("configs/excavator-22t.toml"))
            .args(["--can", "vcan0"])
            .spawn()
            .unwrap(),
        "plant",
    );
    (candump, plant, dump_path)
}

/// The whole scenario with `controller` ("pid" or "nmpc"), attempt `attempt`. `false` when it
/// failed after the monitor saw a stall beyond what the derived overlay covers (UML only; the
/// failure is printed, and the caller tries again with a fresh probe).
fn scenario(controller: &str, attempt: u32) -> bool {
    let dir = workdir(&format!("{controller}-{attempt}"));
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let b = bench();
    let (candump, mut plant, dump_path) = start_bus(&dir);
    // The sockets this process writes with, opened before anything is measured.
    let can = {
        use socketcan::Socket;
        socketcan::CanSocket::open("vcan0").expect("vcan0")
    };

    // 0. Latency probe with the plant running, and the timing derived from it.
    std::thread::sleep(Duration::from_millis(500));
    let (lat_gw, lat_plant) = probe_latency(PROBE_S);
    let timing = if in_uml() {
        Timing::derive(&b, &lat_gw, &lat_plant)
    } else {
        Timing::bench(&b)
    };
    println!(
        "{}",
        serde_json::json!({
            "test": "gateway_on_vcan", "controller": controller, "in_uml": in_uml(),
            "latency_probe": [lat_gw.json(), lat_plant.json()],
            "timing": timing.json(),
        })
    );
    let monitor = Monitor::start();
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let (gw_cfg, key) = gateway_config(&dir, controller, &timing);
        println!(
            "gateway config:\n{}",
            std::fs::read_to_string(&gw_cfg).unwrap()
        );

        let gw_log = std::fs::File::create(dir.join("gateway.stderr")).unwrap();
        let mut gateway = Proc(
            Command::new(bin("gateway"))
                .args(["run", "--config"])
                .arg(&gw_cfg)
                .args(["--rt-priority", "10"])
                .env("RUST_LOG", "info")
                .stderr(gw_log)
                .stdout(Stdio::piped())
                .spawn()
                .unwrap(),
            "gateway",
        );
        let mut station = Station::start(&key);
        station.gateway_stderr = Some(dir.join("gateway.stderr"));
        let stderr = || std::fs::read_to_string(dir.join("gateway.stderr")).unwrap_or_default();

        // 1. Armed at the start pose: the plant starts there.
        let t_armed = Instant::now();
        let v = station.until(Duration::from_secs(20), "mode idle and no fault", |v| {
            mode_is(v, "idle") && v["faults"] == 0
        });
        if let Some(st) = gateway.0.try_wait().unwrap() {
            panic!("gateway exited at start ({st}):\n{}", stderr());
        }
        println!("armed after {:.1} s: {v}", t_armed.elapsed().as_secs_f64());
        // No wait: with the NMPC the run starts before its 21-tick history is full, and its
        // first steps hold the valves at zero (not_ready) instead of tripping.

        // 2. Goal + run over the link.
        station.goal(7, [15.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        let v = station.until(Duration::from_secs(10), "mode run, goal 7", |v| {
            mode_is(v, "run") && v["goal_id"] == 7
        });
        println!("running: {v}");
        let v = station.until(Duration::from_secs(20), "swing above 5°", |v| {
            v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() > 5.0 || !mode_is(v, "run")
        });
        assert!(
            mode_is(&v, "run"),
            "the run stopped before the swing moved: {v}"
        );
        println!("moving: {v}");

        // 3. One boom inclinometer frame with FOM "error", written to vcan0.
        let mut bad = SlopeReading::new(0.6, 0.0, 10.0);
        bad.pitch = SlopeAxis {
            value: Param::Valid(0.6),
            fom: FigureOfMerit::Error,
        };
        let bad_frame = bus.encode_slope(Inclinometer::Boom, &bad);
        let t_inject = unix_us();
        send_frame(&can, &bad_frame);
        let v = station.until(Duration::from_secs(5), "mode faulted", |v| {
            mode_is(v, "faulted")
        });
        let names = faults(&v);
        assert!(
            names.iter().any(|n| n.starts_with("boom_sensor")),
            "expected a boom sensor fault: {names:?}"
        );
        println!("after injection: {names:?}");
        // Stays latched without a reset.
        std::thread::sleep(Duration::from_secs(1));
        station.mode(ModeRequest::Run);
        std::thread::sleep(Duration::from_millis(500));
        let v = station.until(Duration::from_secs(3), "still faulted", |v| {
            mode_is(v, "faulted")
        });
        assert!(
            mode_is(&v, "faulted"),
            "run request while faulted must be refused"
        );
        station.mode(ModeRequest::Reset);
        let v = station.until(Duration::from_secs(60), "re-armed idle after reset", |v| {
            mode_is(v, "idle") && v["faults"] == 0
        });
        println!("re-armed: {v}");
        let t_rearmed = unix_us();

        // 4. Bus-off error frame, then "restarted": latched, no resume. The first run after the
        // reset moves (the first tick of a mode never trips command_stale).
        station.goal(8, [-10.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        station.until(Duration::from_secs(10), "mode run, goal 8", |v| {
            mode_is(v, "run") && v["goal_id"] == 8
        });
        let v = station.until(Duration::from_secs(20), "swing below -2°", |v| {
            v["q_rad"][0].as_f64().unwrap_or(0.0).to_degrees() < -2.0 || !mode_is(v, "run")
        });
        assert!(mode_is(&v, "run"), "the run after the reset stopped: {v}");
        let t_busoff = unix_us();
        write_error_frame(&can, 0x040); // CAN_ERR_BUSOFF
        let v = station.until(Duration::from_secs(5), "faulted with bus_off", |v| {
            mode_is(v, "faulted") && faults(v).iter().any(|n| n == "bus_off")
        });
        println!("bus-off: {v}");
        write_error_frame(&can, 0x100); // CAN_ERR_RESTARTED
        std::thread::sleep(Duration::from_secs(1));
        let v = station.until(
            Duration::from_secs(3),
            "still faulted after restart",
            |_| true,
        );
        assert!(
            mode_is(&v, "faulted"),
            "a controller restart must not resume motion: {v}"
        );
        let t_after_restart = unix_us();
        station.mode(ModeRequest::Reset);
        station.until(
            Duration::from_secs(60),
            "re-armed idle after the bus-off reset",
            |v| mode_is(v, "idle") && v["faults"] == 0,
        );

        // 5. Moving, then SIGKILL the plant: its sensors die.
        station.goal(9, [20.0, 35.0, -100.0]);
        station.mode(ModeRequest::Run);
        station.until(Duration::from_secs(10), "mode run, goal 9", |v| {
            mode_is(v, "run") && v["goal_id"] == 9
        });
        let v = station.until(Duration::from_secs(20), "swing moving", |v| {
            v["qd_rad_s"][0].as_f64().unwrap_or(0.0).abs() > 0.02 || !mode_is(v, "run")
        });
        assert!(
            mode_is(&v, "run"),
            "the run stopped before the swing moved: {v}"
        );
        let t_kill = unix_us();
        plant.0.kill().unwrap();
        let _ = plant.0.wait();
        let v = station.until(
            Duration::from_secs(5),
            "faulted after the plant died",
            |v| mode_is(v, "faulted"),
        );
        let names = faults(&v);
        assert!(names.iter().any(|n| n.ends_with("_timeout")), "{names:?}");
        println!("plant killed: {names:?}");

        // 6. SIGTERM: safe state, exit 0, counters, log.
        signal(gateway.0.id(), libc::SIGTERM);
        let end = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = gateway.0.try_wait().unwrap() {
                break s;
            }
            assert!(
                Instant::now() < end,
                "gateway ignored SIGTERM; stderr:\n{}",
                stderr()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(
            status.success(),
            "gateway exit {status}; stderr:\n{}",
            stderr()
        );
        drop(station);
        let mut summary = String::new();
        let _ = std::io::Read::read_to_string(gateway.0.stdout.as_mut().unwrap(), &mut summary);
        assert!(summary.contains("safe_state_frames_at_exit"), "{summary}");
        println!("gateway summary:\n{summary}");
        std::thread::sleep(Duration::from_millis(300));
        drop(candump);

        let dump = parse_candump(&std::fs::read_to_string(&dump_path).unwrap());
        let cmds = valve_commands(&bus, &dump);
        assert!(!cmds.is_empty(), "candump saw no valve command");
        // Rates while armed (between re-arm and the bus-off run): 50 Hz per section.
        let armed: Vec<_> = cmds
            .iter()
            .filter(|c| c.1 == Joint::Boom && c.0 > t_rearmed && c.0 < t_busoff)
            .collect();
        let span_s = (armed.last().unwrap().0 - armed.first().unwrap().0) * 1e-6;
        let hz = (armed.len() - 1) as f64 / span_s;
        assert!((40.0..=60.0).contains(&hz), "boom commands at {hz:.1} Hz");
        let tsc1 = dump
            .iter()
            .filter(|(_, f)| matches!(bus.classify(f), Ok(BusMessage::Tsc1(_))))
            .count();
        assert!(tsc1 > 0, "candump saw no TSC1");
        // Reaction times, measured on candump's kernel timestamps.
        let react = |from: f64| safe_state_after(&cmds, from).map(|t| (t - from) * 1e-3);
        // From the injected frame itself as candump saw it.
        let t_bad = dump
            .iter()
            .find(|(t, f)| *t >= t_inject && f == &bad_frame)
            .map(|(t, _)| *t)
            .expect("candump saw the injected frame");
        let r_inject = react(t_bad).expect("safe state after the injected frame");
        let r_busoff = react(t_busoff).expect("safe state after bus-off");
        let r_kill = react(t_kill).expect("safe state after the plant died");
        // One tick (20 ms) after the event, plus UML slowness.
        assert!(
            r_inject < 150.0,
            "safe state {r_inject:.1} ms after the bad frame"
        );
        assert!(
            r_busoff < 150.0,
            "safe state {r_busoff:.1} ms after bus-off"
        );
        // Sensor timeout + one tick, plus UML slowness.
        let kill_limit = f64::from(timing.sensor_timeout_ms) + 20.0 + 130.0;
        assert!(
            r_kill < kill_limit,
            "safe state {r_kill:.1} ms after the plant died (limit {kill_limit} ms)"
        );
        assert!(
            moving_after(&cmds, t_rearmed),
            "no valve opened after the re-arm (goal 8)"
        );
        let resumed_after_restart = cmds
            .iter()
            .any(|c| c.0 > t_busoff + r_busoff * 1e3 + 1.0 && c.0 < t_after_restart && !c.3);
        assert!(
            !resumed_after_restart,
            "a valve opened between bus-off and the operator reset"
        );
        // The last frames before exit are the safe state.
        let last_boom = cmds.iter().rev().find(|c| c.1 == Joint::Boom).unwrap();
        assert!(
            last_boom.3 && last_boom.0 >= t_kill,
            "last boom command is not Block"
        );

        // The MCAP log reads back, with ticks; the controller's solve times.
        let logs: Vec<_> = std::fs::read_dir(dir.join("logs"))
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .collect();
        let log = logs
            .iter()
            .find(|p| p.extension().is_some_and(|e| e == "mcap"))
            .expect("an MCAP log");
        let ticks = gateway_core::logging::reader::LogReader::open(log)
            .unwrap()
            .ticks()
            .filter_map(Result::ok)
            .count();
        assert!(ticks > 500, "{ticks} ticks in the log");
        let ctl = controller_stats(log);
        if controller == "nmpc" {
            assert!(
                ctl["solve_ms"]["n"].as_u64().unwrap_or(0) > 50,
                "no NMPC steps in the log: {ctl}"
            );
        }
        // What the overlay had to cover, as it happened: the largest gap between two boom
        // inclinometer frames on the bus from the probe to the plant's kill (kernel timestamps;
        // sensor timeouts), and the gateway's own tick jitter (its summary; overrun tolerance).
        let boom_t: Vec<f64> = dump
            .iter()
            .filter(|(t, f)| {
                *t < t_kill
                    && *f != bad_frame
                    && matches!(
                        bus.classify(f),
                        Ok(BusMessage::Slope {
                            sensor: Inclinometer::Boom,
                            ..
                        })
                    )
            })
            .map(|(t, _)| *t)
            .collect();
        let boom_gap_max_ms = boom_t
            .windows(2)
            .map(|w| (w[1] - w[0]) * 1e-3)
            .fold(0.0, f64::max);
        let jitter = summary
            .lines()
            .find(|l| l.contains("tick_jitter_us"))
            .map(|l| l.split_whitespace().skip(2).collect::<Vec<_>>().join(" "))
            .unwrap_or_default();

        let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
        let mut o = std::io::stdout();
        let _ = writeln!(
            o,
            "{}",
            serde_json::json!({
                "test": "gateway_on_vcan", "controller": controller, "kernel": kernel.trim(),
                "in_uml": in_uml(), "valve_hz": (hz * 10.0).round() / 10.0,
                "safe_state_ms_after_bad_frame": (r_inject * 10.0).round() / 10.0,
                "safe_state_ms_after_bus_off": (r_busoff * 10.0).round() / 10.0,
                "safe_state_ms_after_plant_kill": (r_kill * 10.0).round() / 10.0,
                "log_ticks": ticks, "controller_log": ctl,
                "gateway_tick_jitter_us_p50_p99_max": jitter,
                "boom_frame_gap_max_ms": (boom_gap_max_ms * 10.0).round() / 10.0,
                "timing": timing.json(),
            })
        );
        let _ = std::fs::remove_dir_all(&dir);
    }));
    let (mon_gw, mon_plant) = monitor.stop();
    let stalled =
        mon_gw.max_ms() > timing.covered_gw_ms || mon_plant.max_ms() > timing.covered_plant_ms;
    println!(
        "{}",
        serde_json::json!({
            "test": "gateway_on_vcan", "controller": controller, "attempt": attempt,
            "passed": result.is_ok(), "stall_beyond_overlay": stalled,
            "monitor_during_scenario": [mon_gw.json(), mon_plant.json()],
            "overlay_covers_lateness_ms": {"gateway": timing.covered_gw_ms, "plant": timing.covered_plant_ms},
        })
    );
    match result {
        Ok(()) => true,
        Err(_) if stalled => {
            println!(
                "gateway_on_vcan {controller} attempt {attempt}: failed after a stall beyond the derived overlay (gateway {:.1} ms, plant {:.1} ms against {} / {} ms covered): UML's host was starved; trying again with a fresh probe",
                mon_gw.max_ms(),
                mon_plant.max_ms(),
                timing.covered_gw_ms,
                timing.covered_plant_ms
            );
            false
        }
        Err(p) => std::panic::resume_unwind(p),
    }
}

/// Attempts of a scenario: a failure is retried only when a stall beyond the overlay's
/// measured cover preceded it.
const ATTEMPTS: u32 = 3;

fn run_scenario(controller: &str) {
    for attempt in 1..=ATTEMPTS {
        if scenario(controller, attempt) {
            return;
        }
    }
    panic!("gateway_on_vcan {controller}: every attempt ran into a UML stall beyond its overlay");
}

#[test]
fn pid_gateway_and_plant_on_vcan0_driven_over_the_link_observed_by_candump() {
    run_scenario("pid");
}

#[test]
fn nmpc_gateway_and_plant_on_vcan0_driven_over_the_link_observed_by_candump() {
    run_scenario("nmpc");
}
