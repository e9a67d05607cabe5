//! What the vcan tests share: child processes, the latency probe and the timing overlay
//! derived from it, the gateway's config, the in-test link station, candump parsing and the
//! bus-side measurements (safe state, motion).
#![allow(
    dead_code,
    reason = "each test binary uses its own subset of these helpers"
)]

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use drivers::link::{
    AuthSuite, Direction, Goal, LinkMessage, LinkReceiver, LinkSender, MAX_PACKET_LEN, ModeRequest,
    OperatingMode, ReceiverLimits,
};
use drivers::valve::ValveState;
use drivers::{BusMap, BusMessage, CanFrame, Joint};

/// A child process, killed on drop (named for the messages).
pub struct Proc(pub Child, pub &'static str);

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            eprintln!("stopping {} (pid {})", self.1, self.0.id());
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub fn bin(name: &str) -> PathBuf {
    let dir = std::env::var("EXCAVATOR_BIN_DIR")
        .expect("EXCAVATOR_BIN_DIR unset: run through `cargo run -p vcan_tests --bin vcan-runner`");
    PathBuf::from(dir).join(name)
}

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn unix_us() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
        * 1e6
}

/// The working directory: key, configs, logs.
pub fn workdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gw-vcan-{}-{tag}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn in_uml() -> bool {
    std::env::var("VCAN_TESTS_IN_UML").is_ok()
}

/// Lowers (or raises) the calling thread's nice value (Linux: per thread).
pub fn set_thread_nice(nice: i32) {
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
pub struct Lateness {
    pub name: &'static str,
    pub period_ms: f64,
    pub sorted_ns: Vec<u64>,
    /// Wake-ups with their scheduled time, ns (for the overrun replay), gateway probe only.
    pub wakes: Vec<(u64, u64)>,
}

impl Lateness {
    pub fn new(
        name: &'static str,
        period_ms: f64,
        mut ns: Vec<u64>,
        wakes: Vec<(u64, u64)>,
    ) -> Self {
        ns.sort_unstable();
        Self {
            name,
            period_ms,
            sorted_ns: ns,
            wakes,
        }
    }

    /// The `p` quantile (nearest rank), ms.
    pub fn q_ms(&self, p: f64) -> f64 {
        let n = self.sorted_ns.len();
        if n == 0 {
            return f64::NAN;
        }
        let rank = ((n as f64 * p).ceil() as usize).clamp(1, n);
        self.sorted_ns[rank - 1] as f64 * 1e-6
    }

    pub fn max_ms(&self) -> f64 {
        self.q_ms(1.0)
    }

    pub fn json(&self) -> serde_json::Value {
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
pub fn ticker_thread(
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

pub fn probe_gateway_ticker(
    period_ms: u64,
    secs: f64,
    prio: i32,
) -> std::thread::JoinHandle<Lateness> {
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
pub struct Monitor {
    pub stop: Arc<AtomicBool>,
    pub gw: std::thread::JoinHandle<Lateness>,
    pub plant: std::thread::JoinHandle<Lateness>,
}

impl Monitor {
    pub fn start() -> Self {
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

    pub fn stop(self) -> (Lateness, Lateness) {
        self.stop.store(true, Ordering::Relaxed);
        (self.gw.join().unwrap(), self.plant.join().unwrap())
    }
}

/// The plant's mechanism: a 1 ms `tokio::time::interval` with `MissedTickBehavior::Skip` at
/// nice -15 (how the test starts the plant).
pub fn probe_plant_interval(secs: f64, nice: i32) -> std::thread::JoinHandle<Lateness> {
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
pub fn probe_latency(secs: f64) -> (Lateness, Lateness) {
    let g = probe_gateway_ticker(20, secs, 10);
    let p = probe_plant_interval(secs, -15);
    (g.join().unwrap(), p.join().unwrap())
}

/// The overruns the supervisor would count (ticks later than period + `tol_ms` after the
/// previous one, plus each skipped tick) in the worst `window` ticks of the probe.
pub fn worst_overruns_in_window(g: &Lateness, tol_ms: f64, window: usize) -> usize {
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
pub fn ceil10(ms: f64) -> u32 {
    ((ms / 10.0).ceil() * 10.0) as u32
}

/// The bench config's timing values (`configs/excavator-22t.toml`), which the overlay widens.
pub struct Bench {
    pub sensor_timeout_ms: u32,
    pub engine_timeout_ms: u32,
    pub valve_feedback_timeout_ms: u32,
    pub velocity_window_ms: u32,
    pub acceleration_window_ms: u32,
    pub overrun_tolerance_ms: u32,
    pub max_overruns: u32,
    pub overrun_window_ticks: u32,
    pub command_max_age_ms: u32,
    pub controller_budget_ms: f64,
    pub link_timeout_ms: u32,
    pub period_ms: u32,
    pub swing_speed_mismatch_deg_s: f64,
    /// The fastest the swing moves in the scenario: a joint goal's speed limit, or the
    /// reset-to-start's (deg/s).
    pub swing_speed_deg_s: f64,
}

pub fn bench() -> Bench {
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
pub const HEARTBEAT_MS: u64 = 100;

/// Seconds of latency probing before each gateway start.
pub const PROBE_S: f64 = 10.0;

/// Margin over the probe's worst lateness. The host is shared (other builds), and its load
/// changes over a run: in one boot a 95 ms plant stall came after a probe whose maximum was
/// 16 ms, and tripped a 90 ms sensor timeout derived with a margin of 2.
pub const MARGIN: f64 = 4.0;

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
pub struct Timing {
    pub sensor_timeout_ms: u32,
    pub engine_timeout_ms: u32,
    pub valve_feedback_timeout_ms: u32,
    pub velocity_window_ms: u32,
    pub acceleration_window_ms: u32,
    pub overrun_tolerance_ms: u32,
    pub max_overruns: u32,
    pub command_max_age_ms: u32,
    pub controller_budget_ms: f64,
    pub link_timeout_ms: u32,
    pub swing_speed_mismatch_deg_s: f64,
    /// Lateness of the gateway's loop and of the plant the overlay absorbs (ms).
    pub covered_gw_ms: f64,
    pub covered_plant_ms: f64,
    pub derived: bool,
}

impl Timing {
    pub fn bench(b: &Bench) -> Self {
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

    pub fn derive(b: &Bench, gw: &Lateness, plant: &Lateness) -> Self {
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

    /// The TOML merged over the bench config (empty when nothing is widened), with
    /// `safety_extra` (lines of `[safety]` keys) added to its `[safety]` table.
    pub fn overlay(&self, safety_extra: &str) -> String {
        if !self.derived {
            return if safety_extra.is_empty() {
                String::new()
            } else {
                format!("\n[safety]\n{safety_extra}")
            };
        }
        format!(
            "\n# Derived at test start from the latency probe of this UML boot (gateway_on_vcan.rs, Timing).\n\
             [sensors]\nboom_timeout_ms = {st}\narm_timeout_ms = {st}\nswing_timeout_ms = {st}\n\
             engine_timeout_ms = {}\nvalve_feedback_timeout_ms = {}\nvelocity_window_ms = {}\n\
             acceleration_window_ms = {}\n\n[safety]\noverrun_tolerance_ms = {}\nmax_overruns = {}\n\
             command_max_age_ms = {}\nlink_timeout_ms = {}\nswing_speed_mismatch_deg_s = {:.1}\n{safety_extra}",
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

    pub fn json(&self) -> serde_json::Value {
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

/// The latency probe (with the plant already running) and the timing the gateway runs with:
/// inside UML derived from the probe, natively the bench config's.
pub fn probe_and_timing(b: &Bench) -> (Lateness, Lateness, Timing) {
    std::thread::sleep(Duration::from_millis(500));
    let (lat_gw, lat_plant) = probe_latency(PROBE_S);
    let timing = if in_uml() {
        Timing::derive(b, &lat_gw, &lat_plant)
    } else {
        Timing::bench(b)
    };
    (lat_gw, lat_plant, timing)
}

// ----- configs ---------------------------------------------------------------------------

/// Gateway link addresses of the test (the config's `listen` and `peer`).
pub const GATEWAY_LINK: &str = "127.0.0.1:47100";
pub const STATION_LINK: &str = "127.0.0.1:47101";

/// The key file (`gateway keygen`) and the gateway's config: the bench file with this test's
/// key, station address and log dir, the controller under test, and the timing overlay.
/// Validated with `check-config` before anything runs.
pub fn gateway_config(dir: &Path, controller: &str, timing: &Timing) -> (PathBuf, PathBuf) {
    gateway_config_with(dir, "gateway", controller, timing, &Extra::default())
}

/// Keys added to the generated config's tables (lines of TOML).
#[derive(Debug, Default, Clone)]
pub struct Extra {
    /// Into `[safety]`.
    pub safety: String,
    /// Into `[logging]`; `dir` here replaces the default `<dir>/logs`.
    pub logging: String,
    /// Into `[transport]` (over the bench file's SocketCAN on vcan0).
    pub transport: String,
}

/// [`gateway_config`] with extra keys, written to `dir/<name>.toml`; the key file is made once
/// per `dir` and shared.
pub fn gateway_config_with(
    dir: &Path,
    name: &str,
    controller: &str,
    timing: &Timing,
    extra: &Extra,
) -> (PathBuf, PathBuf) {
    let key = dir.join("link.key");
    if !key.exists() {
        let st = Command::new(bin("gateway"))
            .arg("keygen")
            .arg(&key)
            .status()
            .unwrap();
        assert!(st.success(), "gateway keygen");
    }
    let log_dir = if extra.logging.contains("dir =") {
        String::new()
    } else {
        format!("dir = \"{}\"\n", dir.join("logs").display())
    };
    // Relative paths resolve against the file that holds them: this one is in `dir`, so the
    // shipped model is named absolutely.
    let models = repo().join("configs/models");
    let text = format!(
        "include = \"{}\"\n\n[controller]\nmode = \"{controller}\"\n\n[controller.model]\nweights_path = \"{}\"\nmetadata_path = \"{}\"\n\n[link]\nenabled = true\nlisten = \"{GATEWAY_LINK}\"\npeer = \"{STATION_LINK}\"\nkey_file = \"{}\"\n\n[transport]\n{}\n[logging]\nenabled = true\n{log_dir}{}{}",
        repo().join("configs/bench-vcan.toml").display(),
        models.join("ssmp.safetensors").display(),
        models.join("ssmp.json").display(),
        key.display(),
        extra.transport,
        extra.logging,
        timing.overlay(&extra.safety),
    );
    let p = dir.join(format!("{name}.toml"));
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
pub struct Station {
    pub tx: Arc<Mutex<LinkSender>>,
    pub sock: UdpSocket,
    pub gateway: SocketAddr,
    pub stop: Arc<AtomicBool>,
    pub threads: Vec<std::thread::JoinHandle<()>>,
    pub rx: mpsc::Receiver<serde_json::Value>,
    pub last: Option<serde_json::Value>,
    /// The gateway's stderr file, shown when telemetry does not come.
    pub gateway_stderr: Option<PathBuf>,
    /// Heartbeats go out while this is set (cleared: the link goes silent).
    pub heartbeat_on: Arc<AtomicBool>,
    /// When the last heartbeat went out, µs since the epoch (CLOCK_REALTIME, as candump's).
    pub last_heartbeat_us: Arc<AtomicU64>,
    /// Every datagram [`Station::send`] sent, in order (for replays).
    pub sent: Mutex<Vec<Vec<u8>>>,
}

/// Seals `msg` into `buf` and sends it; returns its length.
pub fn send_sealed(
    tx: &Mutex<LinkSender>,
    sock: &UdpSocket,
    to: SocketAddr,
    msg: &LinkMessage,
    buf: &mut [u8; MAX_PACKET_LEN],
) -> usize {
    // Sealed and sent under the lock: sequence numbers go out in order.
    let tx = &mut *tx.lock().unwrap();
    let n = tx
        .seal(msg, gateway_core::clock::unix_now_ns(), buf)
        .expect("sealing a station datagram");
    sock.send_to(&buf[..n], to).expect("sending to the gateway");
    n
}

pub const fn mode_name(m: OperatingMode) -> &'static str {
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
    pub fn start(key_file: &Path) -> Self {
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
        let heartbeat_on = Arc::new(AtomicBool::new(true));
        let last_heartbeat_us = Arc::new(AtomicU64::new(0));
        let mut threads = Vec::new();
        {
            let (tx, sock, stop) = (tx.clone(), sock.try_clone().unwrap(), stop.clone());
            let (on, last) = (heartbeat_on.clone(), last_heartbeat_us.clone());
            threads.push(std::thread::spawn(move || {
                set_thread_nice(-15);
                let mut counter = 0u32;
                let mut next = Instant::now();
                while !stop.load(Ordering::Relaxed) {
                    if on.load(Ordering::Relaxed) {
                        counter = counter.wrapping_add(1);
                        let mut buf = [0u8; MAX_PACKET_LEN];
                        let msg = LinkMessage::Heartbeat { counter };
                        send_sealed(&tx, &sock, gateway, &msg, &mut buf);
                        last.store(unix_us() as u64, Ordering::Relaxed);
                    }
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
            heartbeat_on,
            last_heartbeat_us,
            sent: Mutex::new(Vec::new()),
        }
    }

    pub fn send(&self, msg: &LinkMessage) {
        let mut buf = [0u8; MAX_PACKET_LEN];
        let n = send_sealed(&self.tx, &self.sock, self.gateway, msg, &mut buf);
        self.sent.lock().unwrap().push(buf[..n].to_vec());
    }

    /// Sends bytes as they are (forged or replayed datagrams).
    pub fn send_raw(&self, bytes: &[u8]) {
        self.sock
            .send_to(bytes, self.gateway)
            .expect("sending to the gateway");
    }

    /// Drops the telemetry received so far (the next `until` sees only fresh telemetry).
    pub fn drain(&mut self) {
        while let Ok(v) = self.rx.try_recv() {
            self.last = Some(v);
        }
    }

    pub fn mode(&self, m: ModeRequest) {
        self.send(&LinkMessage::Mode(m));
    }

    pub fn goal(&self, goal_id: u32, q_deg: [f64; 3]) {
        self.send(&LinkMessage::Goal(Goal::Joints {
            goal_id,
            q_rad: q_deg.map(|d| d.to_radians() as f32),
        }));
    }

    /// Waits up to `timeout` for telemetry satisfying `pred`; the last one seen on failure.
    pub fn until(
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
pub fn mode_is(v: &serde_json::Value, m: &str) -> bool {
    v["mode"] == m
}

pub fn faults(v: &serde_json::Value) -> Vec<String> {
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
pub fn parse_candump(text: &str) -> Vec<(f64, CanFrame)> {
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
pub fn valve_commands(bus: &BusMap, dump: &[(f64, CanFrame)]) -> Vec<(f64, Joint, f64, bool)> {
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
pub fn safe_state_after(cmds: &[(f64, Joint, f64, bool)], from: f64) -> Option<f64> {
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

pub fn moving_after(cmds: &[(f64, Joint, f64, bool)], from: f64) -> bool {
    cmds.iter().any(|c| c.0 >= from && !c.3 && c.2.abs() > 0.05)
}

/// Writes `frame` to vcan0 from this process (no `cansend` launch inside the measured window).
pub fn send_frame(s: &socketcan::CanSocket, frame: &CanFrame) {
    use socketcan::{EmbeddedFrame, ExtendedId, Id, Socket, StandardId};
    let id: Id = if frame.is_extended() {
        Id::Extended(ExtendedId::new(frame.id()).unwrap())
    } else {
        Id::Standard(StandardId::new(frame.id() as u16).unwrap())
    };
    let f = socketcan::CanFrame::new(id, frame.data()).unwrap();
    match s.write_frame(&f) {
        // An outage of the interface is reported once, to the next call on every socket
        // bound to it: that was the news, not this frame's fate.
        Err(e) if e.raw_os_error() == Some(libc::ENETDOWN) => {
            s.write_frame(&f).expect("writing a frame to vcan0");
        }
        r => r.expect("writing a frame to vcan0"),
    }
}

pub fn write_error_frame(s: &socketcan::CanSocket, bits: u32) {
    use socketcan::{CanErrorFrame, CanFrame as ScFrame, Socket};
    let f = CanErrorFrame::new_error(bits, &[0; 8]).unwrap();
    s.write_frame(&ScFrame::Error(f))
        .expect("writing an error frame to vcan0");
}

pub fn signal(pid: u32, sig: i32) {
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
pub fn quantiles(v: &mut [f64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() as f64 * p).ceil() as usize).clamp(1, v.len()) - 1];
    serde_json::json!({"n": v.len(), "p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": q(1.0)})
}

/// What the MCAP log says about the controller: `/nmpc` solve times and outcomes.
pub fn controller_stats(log: &Path) -> serde_json::Value {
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
pub fn start_bus(dir: &Path) -> (Proc, Proc, PathBuf) {
    start_bus_with(dir, &[])
}

/// [`start_bus`] with extra plant arguments (e.g. `--inject ADDR`).
pub fn start_bus_with(dir: &Path, plant_args: &[&str]) -> (Proc, Proc, PathBuf) {
    let dump_path = dir.join("candump.log");
    let dump_file = std::fs::File::create(&dump_path).unwrap();
    let candump = Proc(
        // `-D`: it keeps logging when vcan0 goes down and comes back.
        // At the plant's niceness, with a 4 MiB receive buffer: starved at nice 0 under UML it
        // lost 40 % of the gateway's frames (vcan drops what a full socket cannot take).
        Command::new("nice")
            .args(["-n", "-15", "candump", "-D", "-r", "4194304", "-L", "vcan0"])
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
            .args(plant_args)
            .spawn()
            .unwrap(),
        "plant",
    );
    (candump, plant, dump_path)
}
