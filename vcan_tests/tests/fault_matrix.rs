//! The hardware-in-the-loop fault matrix (issue 13): every fault a safety engineer asks about,
//! played on real SocketCAN (vcan0) against the `gateway` and `plant` binaries, with the
//! reaction taken from candump's kernel timestamps, and the report a safety engineer keeps,
//! `docs/safety/validation-report.md`.
//!
//! One plant (`--inject`, [`plant::inject`]'s commands over loopback UDP), one candump, the
//! station in this process (heartbeats, commands, telemetry) and two gateway lives: the first
//! runs every scenario up to its own `kill -9`; the second is its restart on the same state
//! file, logging to a small tmpfs that the disk-full scenario fills.
//!
//! A fault scenario: a goal that moves the joint concerned, the fault injected while it moves,
//! then: the fault latched (telemetry), the safe state on the bus within the bound (every
//! section Block, candump), a run request refused while latched, no valve opened until the
//! reset, reset-to-start completed (idle, nothing latched), and the trip in the MCAP log.
//! Disturbances that must not trip (malformed and unknown frames at full bus load, forged
//! datagrams, one replay, clock steps, a goal outside the workspace) check the opposite.
//!
//! The bound of each reaction is the configured one (timeout plus a tick, or a tick); inside
//! User-Mode Linux the timing overlay of `gateway_on_vcan.rs` (derived from a latency probe of
//! this boot) widens the configured timeouts, and an allowance of the lateness that overlay
//! covers is added to each bound; both are printed in the report.
//!
//! J1939 (issue 16): a DM1 from the valve driver is a scenario like the others; the gateway's
//! own DM1 must follow within 1 s and is decoded at the end with cantools and the DBC; a third
//! gateway life ends with a higher-priority NAME taking its address while it moves (Cannot
//! Claim, silence, and the valve driver blocking on its own command time-out, measured).
//!
//! Run by `vcan-runner`; `vcan-runner --report docs/safety/validation-report.md` writes the
//! report there (otherwise to `target/vcan-runner/validation-report.md` or the temp dir).

mod common;

use std::fmt::Write as _;
use std::io::{Read, Seek, SeekFrom};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use common::*;
use drivers::encoder::EncoderStatus;
use drivers::engine::Eec1;
use drivers::inclinometer::{FigureOfMerit, SlopeReading};
use drivers::link::{AuthSuite, Direction, LinkKey, LinkMessage, LinkSender, ModeRequest};
use drivers::valve::ValveState;
use drivers::{BusConfig, BusMap, BusMessage, CanFrame, Inclinometer};

const INJECT_ADDR: &str = "127.0.0.1:47200";
/// Goals start from the start pose `[swing, boom, arm]` (deg).
const START: [f64; 3] = [0.0, 35.0, -100.0];

// ----- small system helpers ----------------------------------------------------------------

/// Brings `iface` up or down (SIOCSIFFLAGS; root, as in UML).
fn set_link_up(iface: &str, up: bool) {
    // SAFETY: a zeroed ifreq with a NUL-terminated name, passed to the two flag ioctls on a
    // socket this function owns and closes.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_DGRAM, 0);
        assert!(fd >= 0, "socket: {}", std::io::Error::last_os_error());
        let mut ifr: libc::ifreq = std::mem::zeroed();
        for (i, b) in iface.bytes().enumerate() {
            ifr.ifr_name[i] = b as libc::c_char;
        }
        let rc = libc::ioctl(fd, libc::SIOCGIFFLAGS, &mut ifr);
        assert_eq!(rc, 0, "SIOCGIFFLAGS: {}", std::io::Error::last_os_error());
        let up_flag = libc::IFF_UP as libc::c_short;
        if up {
            ifr.ifr_ifru.ifru_flags |= up_flag;
        } else {
            ifr.ifr_ifru.ifru_flags &= !up_flag;
        }
        let rc = libc::ioctl(fd, libc::SIOCSIFFLAGS, &ifr);
        assert_eq!(rc, 0, "SIOCSIFFLAGS: {}", std::io::Error::last_os_error());
        libc::close(fd);
    }
}

/// Steps CLOCK_REALTIME by `delta_ms` (UML only: its clock is its own).
fn step_realtime(delta_ms: i64) {
    // SAFETY: clock_gettime/clock_settime on a local timespec.
    unsafe {
        let mut ts: libc::timespec = std::mem::zeroed();
        assert_eq!(libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts), 0);
        let ns = ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64 + delta_ms * 1_000_000;
        ts.tv_sec = (ns / 1_000_000_000) as libc::time_t;
        ts.tv_nsec = (ns % 1_000_000_000) as libc::c_long;
        let rc = libc::clock_settime(libc::CLOCK_REALTIME, &ts);
        assert_eq!(rc, 0, "clock_settime: {}", std::io::Error::last_os_error());
    }
}

fn cstr(p: &Path) -> std::ffi::CString {
    std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap()
}

/// Mounts a tmpfs of `mb` MiB on `dir` (root).
fn mount_tmpfs(dir: &Path, mb: u32) {
    let opts = std::ffi::CString::new(format!("size={mb}m")).unwrap();
    // SAFETY: NUL-terminated strings that outlive the call.
    let rc = unsafe {
        libc::mount(
            c"tmpfs".as_ptr(),
            cstr(dir).as_ptr(),
            c"tmpfs".as_ptr(),
            0,
            opts.as_ptr().cast(),
        )
    };
    assert_eq!(rc, 0, "mount tmpfs: {}", std::io::Error::last_os_error());
}

fn umount(dir: &Path) {
    // SAFETY: a NUL-terminated path.
    unsafe { libc::umount2(cstr(dir).as_ptr(), libc::MNT_DETACH) };
}

/// Free bytes in the file system of `dir`.
fn free_bytes(dir: &Path) -> u64 {
    // SAFETY: statvfs into a zeroed local.
    unsafe {
        let mut s: libc::statvfs = std::mem::zeroed();
        assert_eq!(libc::statvfs(cstr(dir).as_ptr(), &mut s), 0);
        s.f_bavail as u64 * s.f_frsize as u64
    }
}

// ----- the plant's injection port ------------------------------------------------------------

struct Injector {
    sock: UdpSocket,
}

impl Injector {
    fn new() -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
        Self { sock }
    }

    /// Sends `cmd` and waits for the plant's `ok`; returns when it was sent (µs, realtime).
    fn send(&self, cmd: &str) -> f64 {
        let t = unix_us();
        self.sock.send_to(cmd.as_bytes(), INJECT_ADDR).unwrap();
        let mut buf = [0u8; 128];
        let (n, _) = self
            .sock
            .recv_from(&mut buf)
            .unwrap_or_else(|e| panic!("the plant did not answer `{cmd}`: {e}"));
        let reply = String::from_utf8_lossy(&buf[..n]);
        assert_eq!(reply, "ok", "plant refused `{cmd}`: {reply}");
        t
    }
}

// ----- candump, read as it grows ----------------------------------------------------------

struct Dump {
    path: PathBuf,
    offset: u64,
    partial: String,
    frames: Vec<(f64, CanFrame)>,
}

impl Dump {
    fn new(path: PathBuf) -> Self {
        Self {
            path,
            offset: 0,
            partial: String::new(),
            frames: Vec::new(),
        }
    }

    /// Reads what candump has written since the last call (it writes in blocks: a short wait
    /// first lets the block that holds an event reach the file).
    fn update(&mut self) {
        std::thread::sleep(Duration::from_millis(300));
        let mut f = std::fs::File::open(&self.path).unwrap();
        f.seek(SeekFrom::Start(self.offset)).unwrap();
        let mut text = String::new();
        let n = f.read_to_string(&mut text).unwrap_or(0);
        self.offset += n as u64;
        self.partial.push_str(&text);
        if let Some(end) = self.partial.rfind('\n') {
            let complete: String = self.partial.drain(..=end).collect();
            self.frames.extend(parse_candump(&complete));
        }
    }
}

// ----- scenarios ----------------------------------------------------------------------------

/// How to find, on the bus, the moment a fault began.
#[derive(Clone, Copy)]
enum Evidence {
    /// The last frame with this id (of full length) before the fault was cleared.
    LastFrame(u32),
    /// The first frame of a run of bit-identical frames with this id that lasts until the
    /// fault was cleared.
    FrozenFrom(u32),
    /// The first frame with this id at or after the injection for which the predicate holds.
    FirstFaulty(u32, fn(&BusMap, &CanFrame) -> bool),
    /// The time the injection returned (µs): when the test caused the event.
    Injected,
    /// The last frame the gateway sent (id's source address = the gateway's) before this time.
    LastGatewayFrameBefore(f64),
}

/// One row of the report.
#[derive(Default, Clone)]
struct Row {
    scenario: String,
    requirement: String,
    expected: String,
    observed: String,
    reaction_ms: Option<f64>,
    bound_ms: Option<f64>,
    pass: bool,
    note: String,
}

struct Bounds {
    period_ms: f64,
    sensor_timeout_ms: f64,
    engine_timeout_ms: f64,
    velocity_window_ms: f64,
    link_timeout_ms: f64,
    valve_mismatch_ms: f64,
    plant_valve_timeout_ms: f64,
    plant_flow_period_ms: f64,
    chunk_period_ms: f64,
    /// Added to every bound: the lateness the timing overlay covers (UML) or a tick (native).
    allowance_ms: f64,
}

struct Matrix {
    bus: BusMap,
    station: Station,
    inj: Injector,
    can: socketcan::CanSocket,
    dump: Dump,
    gateway: Option<Proc>,
    dir: PathBuf,
    b: Bounds,
    rows: Vec<Row>,
    goal_id: u32,
    /// Expected trips by (fault names, from µs, to µs), checked against the MCAP logs.
    trips: Vec<(Vec<String>, f64, f64, usize)>,
    /// Trips during a reset-to-start since the last scenario row (the reset was sent again).
    reset_retrips: Vec<String>,
}

fn ids(bus: &BusMap) -> (u32, u32, u32, u32) {
    let s = SlopeReading::new(0.0, 0.0, 10.0);
    (
        bus.encode_slope(Inclinometer::Boom, &s).id(),
        bus.encode_slope(Inclinometer::Arm, &s).id(),
        bus.encode_swing(0.0, 0.0, EncoderStatus::Ok).id(),
        bus.encode_eec1(&Eec1::speed(1000.0)).id(),
    )
}

/// Any decodable frame of the device (after a jump, the first one carries it).
fn any_slope(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Slope { .. }))
}
fn any_swing(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Swing(_)))
}
fn slope_fom_error(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Slope { reading, .. }) if reading.pitch.fom == FigureOfMerit::Error)
}
fn slope_out_of_range(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Slope { reading, .. })
        if reading.pitch.value.value().is_some_and(|p| p.to_degrees() > 80.0))
}
fn swing_status_error(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Swing(r)) if r.raw.status != EncoderStatus::Ok)
}
fn swing_speed_saturated(bus: &BusMap, f: &CanFrame) -> bool {
    matches!(bus.classify(f), Ok(BusMessage::Swing(r)) if r.raw.speed_raw == i16::MAX || r.raw.speed_raw == i16::MIN)
}

impl Matrix {
    fn fresh_goal(&mut self) -> u32 {
        self.goal_id += 1;
        self.goal_id
    }

    /// Idle, nothing latched.
    fn armed(&mut self) {
        self.station
            .until(Duration::from_secs(90), "idle, nothing latched", |v| {
                mode_is(v, "idle") && v["faults"] == 0
            });
    }

    /// A goal `delta` (deg) from the start pose, run, until joint `j` moves.
    fn start_moving(&mut self, delta: [f64; 3], j: usize) {
        let id = self.fresh_goal();
        let q = [
            START[0] + delta[0],
            START[1] + delta[1],
            START[2] + delta[2],
        ];
        self.station.goal(id, q);
        self.station.mode(ModeRequest::Run);
        self.station
            .until(Duration::from_secs(10), "mode run with the goal", |v| {
                mode_is(v, "run") && v["goal_id"] == id
            });
        let v = self
            .station
            .until(Duration::from_secs(15), "the joint moving", |v| {
                v["qd_rad_s"][j].as_f64().unwrap_or(0.0).abs() > 0.03 || !mode_is(v, "run")
            });
        assert!(
            mode_is(&v, "run"),
            "the run stopped before the joint moved: {v}"
        );
    }

    /// Resets after a trip, until idle with nothing latched; returns when the (first) reset
    /// was sent. A reset is refused while a fault's cause is still there (a sensor whose
    /// estimate has not refilled its window just after the fault was cleared): it is sent
    /// again every 2 s while the gateway stays faulted, for up to 90 s. A trip during the
    /// reset-to-start itself (seen once: `no_response` at 0.96 of its bound while the boom
    /// rose from the pose a stuck spool had pushed it to) is answered as an operator would,
    /// with another reset, and recorded in `reset_retrips` for the scenario's row.
    fn reset(&mut self) -> f64 {
        std::thread::sleep(Duration::from_millis(300));
        let t = unix_us();
        let end = Instant::now() + Duration::from_secs(90);
        loop {
            self.station.mode(ModeRequest::Reset);
            let deadline = Instant::now() + Duration::from_secs(2);
            let mut last = None;
            while Instant::now() < deadline {
                if let Ok(v) = self.station.rx.recv_timeout(Duration::from_millis(200)) {
                    last = Some(v);
                }
            }
            if let Some(v) = &last {
                self.station.last = last.clone();
                if !mode_is(v, "faulted") {
                    // Reset-to-start under way: until idle with nothing latched, or faulted
                    // again.
                    let v = self.station.until(
                        Duration::from_secs(60),
                        "idle with nothing latched, or faulted again",
                        |v| (mode_is(v, "idle") && v["faults"] == 0) || mode_is(v, "faulted"),
                    );
                    if !mode_is(&v, "faulted") {
                        break;
                    }
                    let names = faults(&v).join(", ");
                    println!("fault_matrix: reset-to-start tripped ({names}); reset again");
                    self.reset_retrips.push(names);
                }
            }
            assert!(
                Instant::now() < end,
                "the gateway stayed faulted through 90 s of resets: {:?}",
                self.station.last
            );
        }
        self.armed();
        t
    }

    /// A fault scenario (see the module docs). `inject` runs while the joint moves and
    /// returns when the fault began (µs); `clear` undoes it.
    #[allow(clippy::too_many_arguments)]
    fn fault(
        &mut self,
        scenario: &str,
        requirement: &str,
        delta: [f64; 3],
        joint: usize,
        expected: &[&str],
        bound_ms: f64,
        evidence: Evidence,
        inject: &mut dyn FnMut(&mut Self) -> f64,
        clear: &mut dyn FnMut(&mut Self),
    ) {
        // Retrips of earlier resets (not this scenario's) are not this row's.
        self.reset_retrips.clear();
        let mut row = Row {
            scenario: scenario.into(),
            requirement: requirement.into(),
            expected: format!(
                "{} latched; safe state within {bound_ms:.0} ms (+{:.0} allowance); no valve open until reset; reset-to-start completes",
                expected.join(" or "),
                self.b.allowance_ms
            ),
            bound_ms: Some(bound_ms + self.b.allowance_ms),
            ..Row::default()
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.armed();
            self.start_moving(delta, joint);
            let t_inj = inject(self);
            let v = self
                .station
                .until(Duration::from_secs(5), "mode faulted", |v| {
                    mode_is(v, "faulted")
                });
            let names = faults(&v);
            std::thread::sleep(Duration::from_millis(300));
            self.station.mode(ModeRequest::Run);
            std::thread::sleep(Duration::from_millis(500));
            self.station.drain();
            let still = self
                .station
                .until(Duration::from_secs(3), "telemetry", |_| true);
            // Everything latched by now (a consequence can latch after the first trip).
            let mut names = names;
            for n in faults(&still) {
                if !names.contains(&n) {
                    names.push(n);
                }
            }
            let t_clear = unix_us();
            clear(self);
            let t_reset = self.reset();
            (t_inj, names, mode_is(&still, "faulted"), t_clear, t_reset)
        }));
        let (t_inj, names, refused, t_clear, t_reset) = match r {
            Ok(x) => x,
            Err(p) => {
                row.observed = format!("scenario failed: {}", panic_text(&p));
                row.pass = false;
                println!("fault_matrix: {scenario}: FAILED: {}", row.observed);
                self.recover();
                self.rows.push(row);
                return;
            }
        };
        self.dump.update();
        let cmds = valve_commands(&self.bus, &self.dump.frames);
        let t_event = self.evidence(evidence, t_inj, t_clear);
        let react = t_event.and_then(|t| safe_state_after(&cmds, t).map(|s| (s - t) * 1e-3));
        let safe_at = t_event.zip(react).map(|(t, r)| t + r * 1e3);
        let opened = safe_at.is_some_and(|s| {
            cmds.iter()
                .any(|c| c.0 > s + 1.0 && c.0 < t_reset && (!c.3 || c.2.abs() > 0.0))
        });
        let matched = names.iter().any(|n| expected.contains(&n.as_str()));
        row.reaction_ms = react;
        let retrips = std::mem::take(&mut self.reset_retrips);
        row.observed = format!(
            "latched {}; safe state {}; run refused while latched: {}; valve opened before reset: {}; re-armed after reset{}",
            names.join(", "),
            react.map_or("NOT SEEN".into(), |r| format!(
                "{r:.1} ms after the fault began"
            )),
            if refused { "yes" } else { "NO" },
            if opened { "YES" } else { "no" },
            if retrips.is_empty() {
                String::new()
            } else {
                format!(
                    " (reset-to-start tripped {} and was reset again: {})",
                    retrips.len(),
                    retrips.join("; ")
                )
            },
        );
        row.pass = matched
            && refused
            && !opened
            && react.is_some_and(|r| r <= bound_ms + self.b.allowance_ms);
        if t_event.is_none() {
            row.note = "the fault's first frame was not found on the bus".into();
        }
        println!(
            "fault_matrix: {scenario}: {} ({})",
            if row.pass { "pass" } else { "FAIL" },
            row.observed
        );
        let idx = self.rows.len();
        self.rows.push(row);
        self.trips.push((
            expected.iter().map(|s| s.to_string()).collect(),
            t_inj - 1e6,
            t_reset,
            idx,
        ));
    }

    /// After a failed scenario: clear every injection, heartbeats on, reset until armed.
    fn recover(&mut self) {
        let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.station.heartbeat_on.store(true, Ordering::Relaxed);
            self.inj.send("clear all");
            self.inj.send("payload 0");
            std::thread::sleep(Duration::from_millis(500));
            self.reset();
        }));
    }

    fn evidence(&self, e: Evidence, t_inj: f64, t_clear: f64) -> Option<f64> {
        let frames = &self.dump.frames;
        match e {
            Evidence::Injected => Some(t_inj),
            Evidence::LastFrame(id) => frames
                .iter()
                .rev()
                .find(|(t, f)| {
                    f.id() == id && f.data().len() == 8 && *t < t_clear && *t > t_inj - 1e6
                })
                .map(|(t, _)| *t),
            Evidence::FrozenFrom(id) => {
                let run: Vec<&(f64, CanFrame)> = frames
                    .iter()
                    .filter(|(t, f)| f.id() == id && *t < t_clear && *t > t_inj - 1e6)
                    .collect();
                let last = run.last()?;
                let mut first = run.len() - 1;
                while first > 0 && run[first - 1].1 == last.1 {
                    first -= 1;
                }
                Some(run[first].0)
            }
            Evidence::FirstFaulty(id, pred) => frames
                .iter()
                .find(|(t, f)| f.id() == id && *t >= t_inj - 5e3 && pred(&self.bus, f))
                .map(|(t, _)| *t),
            Evidence::LastGatewayFrameBefore(t_end) => {
                let sa = u32::from(self.bus.config().gateway_address);
                frames
                    .iter()
                    .rev()
                    .find(|(t, f)| f.is_extended() && f.id() & 0xFF == sa && *t < t_end)
                    .map(|(t, _)| *t)
            }
        }
    }

    /// A disturbance that must not trip: `disturb` runs while the machine moves towards a
    /// goal; afterwards nothing may be latched and the run must still be on.
    fn no_trip(
        &mut self,
        scenario: &str,
        requirement: &str,
        expected: &str,
        delta: [f64; 3],
        joint: usize,
        disturb: &mut dyn FnMut(&mut Self) -> String,
    ) {
        let mut row = Row {
            scenario: scenario.into(),
            requirement: requirement.into(),
            expected: expected.into(),
            ..Row::default()
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.armed();
            self.start_moving(delta, joint);
            let what = disturb(self);
            std::thread::sleep(Duration::from_millis(500));
            self.station.drain();
            let v = self
                .station
                .until(Duration::from_secs(3), "telemetry", |_| true);
            let ok = mode_is(&v, "run") && v["faults"] == 0;
            // Back to the start for the next scenario.
            self.station.mode(ModeRequest::Stop);
            std::thread::sleep(Duration::from_millis(300));
            self.reset();
            (what, ok, v)
        }));
        match r {
            Ok((what, ok, v)) => {
                row.observed = format!(
                    "{what}; afterwards mode {}, faults {:?}",
                    v["mode"],
                    faults(&v)
                );
                row.pass = ok;
            }
            Err(p) => {
                row.observed = format!("scenario failed: {}", panic_text(&p));
                self.recover();
            }
        }
        println!(
            "fault_matrix: {scenario}: {} ({})",
            if row.pass { "pass" } else { "FAIL" },
            row.observed
        );
        self.rows.push(row);
    }
}

/// A DM1 with at least one active code.
fn dm1_active(_: &BusMap, f: &CanFrame) -> bool {
    drivers::dm1::Dm1::decode(f).is_ok_and(|(_, d)| !d.dtcs.is_empty())
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02X}")).collect()
}

/// Decodes `frame` with `cantools` and `configs/excavator.dbc` (the venv `vcan-runner` makes
/// in `target/cantools-venv`, named by `VCAN_CANTOOLS_PYTHON`) and checks the
/// lamps, SPN and FMI against the gateway's table.
fn cantools_row(frame: Option<&CanFrame>) -> Row {
    let (spn, fmi, _) = gateway_core::safety::Fault::ValveDtc.dtc();
    let mut row = Row {
        scenario: "cantools decodes the gateway's DM1 with configs/excavator.dbc".into(),
        requirement: "the DBC describes the gateway's DM1".into(),
        expected: format!(
            "DM1: SPN {spn} (SPN_Low + SPN_High << 16), FMI {fmi}, amber and red stop lamps 1"
        ),
        ..Row::default()
    };
    let Some(f) = frame else {
        row.observed = "no DM1 of the gateway's to decode".into();
        return row;
    };
    let Ok(py) = std::env::var("VCAN_CANTOOLS_PYTHON") else {
        row.observed =
            "VCAN_CANTOOLS_PYTHON unset: run through vcan-runner, which makes the cantools venv"
                .into();
        return row;
    };
    let script = "import cantools, json, sys\n\
                  db = cantools.database.load_file(sys.argv[1])\n\
                  m = db.get_message_by_frame_id(int(sys.argv[2], 16))\n\
                  print(json.dumps({'name': m.name, 'signals': {k: int(v) for k, v in m.decode(bytes.fromhex(sys.argv[3]), decode_choices=False).items()}}))\n";
    let out = Command::new(&py)
        .arg("-c")
        .arg(script)
        .arg(repo().join("configs/excavator.dbc"))
        .arg(format!("{:X}", f.id()))
        .arg(hex(f.data()))
        .output();
    let out = match out {
        Ok(o) if o.status.success() => o,
        Ok(o) => {
            row.observed = format!("cantools failed: {}", String::from_utf8_lossy(&o.stderr));
            return row;
        }
        Err(e) => {
            row.observed = format!("cannot run {py}: {e}");
            return row;
        }
    };
    let text = String::from_utf8_lossy(&out.stdout).trim().to_string();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
    let sg = &v["signals"];
    let got_spn =
        sg["DM1_SPN_Low"].as_u64().unwrap_or(0) + (sg["DM1_SPN_High"].as_u64().unwrap_or(0) << 16);
    row.pass = v["name"] == "DM1"
        && got_spn == u64::from(spn)
        && sg["DM1_FMI"].as_u64() == Some(u64::from(fmi))
        && sg["DM1_AmberWarningLamp"].as_u64() == Some(1)
        && sg["DM1_RedStopLamp"].as_u64() == Some(1);
    row.observed = format!("{:08X}#{} → {text}", f.id(), hex(f.data()));
    println!("fault_matrix: cantools: {} ({})", row.pass, row.observed);
    row
}

fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    let s = p
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "panic".into());
    s.lines().take(3).collect::<Vec<_>>().join(" / ")
}

fn start_gateway(dir: &Path, cfg: &Path) -> Proc {
    let gw_log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("gateway.stderr"))
        .unwrap();
    Proc(
        Command::new(bin("gateway"))
            .args(["run", "--config"])
            .arg(cfg)
            .args(["--rt-priority", "10"])
            .env("RUST_LOG", "info")
            .stderr(gw_log)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap(),
        "gateway",
    )
}

fn mcap_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|e| e == "mcap"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Every `/safety` trip in the logs: (UNIX µs, fault name).
fn logged_trips(files: &[PathBuf]) -> Vec<(f64, String)> {
    let mut out = Vec::new();
    for f in files {
        let Ok(mut r) = gateway_core::logging::reader::LogReader::open(f) else {
            continue;
        };
        while let Some(Ok(m)) = r.next_message() {
            if m.topic == "/safety" && m.body["event"] == "tripped" {
                out.push((
                    m.log_time_ns as f64 * 1e-3,
                    m.body["fault"].as_str().unwrap_or("?").to_string(),
                ));
            }
        }
    }
    out
}

fn report_path() -> PathBuf {
    if let Ok(p) = std::env::var("VCAN_REPORT") {
        return PathBuf::from(p);
    }
    let t = repo().join("target/vcan-runner");
    if std::fs::create_dir_all(&t).is_ok() {
        t.join("validation-report.md")
    } else {
        std::env::temp_dir().join("validation-report.md")
    }
}

#[test]
#[allow(clippy::too_many_lines)]
fn fault_matrix_on_vcan0() {
    let t_start = Instant::now();
    let dir = workdir("matrix");
    let bus = BusMap::new(BusConfig::default()).unwrap();
    let (boom_id, arm_id, swing_id, eec1_id) = ids(&bus);
    let (candump, plant, dump_path) = start_bus_with(&dir, &["--inject", INJECT_ADDR]);
    let can = {
        use socketcan::Socket;
        socketcan::CanSocket::open("vcan0").expect("vcan0")
    };
    let (lat_gw, lat_plant, timing) = probe_and_timing(&bench());
    println!(
        "{}",
        serde_json::json!({"test": "fault_matrix", "in_uml": in_uml(),
            "latency_probe": [lat_gw.json(), lat_plant.json()], "timing": timing.json()})
    );
    let cfg =
        gateway_core::config::GatewayConfig::load(&repo().join("configs/bench-vcan.toml")).unwrap();
    let machine_cfg =
        plant::MachineTables::load(&repo().join("configs/excavator-22t.toml")).unwrap();
    let period_ms = f64::from(cfg.machine.period_ms);
    let b = Bounds {
        period_ms,
        sensor_timeout_ms: f64::from(timing.sensor_timeout_ms),
        engine_timeout_ms: f64::from(timing.engine_timeout_ms),
        velocity_window_ms: f64::from(timing.velocity_window_ms),
        link_timeout_ms: f64::from(timing.link_timeout_ms),
        valve_mismatch_ms: f64::from(cfg.safety.valve_mismatch_ms),
        plant_valve_timeout_ms: f64::from(machine_cfg.plant.ecus.valve_command_timeout_ms),
        plant_flow_period_ms: f64::from(machine_cfg.plant.ecus.estimated_flow_period_ms),
        chunk_period_ms: f64::from(cfg.logging.chunk_period_ms),
        allowance_ms: if timing.derived {
            timing.covered_gw_ms + timing.covered_plant_ms + period_ms
        } else {
            period_ms
        },
    };

    // Both gateway lives' configs (and check-config) before anything is measured.
    let state = dir.join("safety-state.json");
    let state_line = format!("state_file = \"{}\"\n", state.display());
    let (cfg_a, key) = gateway_config_with(
        &dir,
        "gateway-a",
        "pid",
        &timing,
        &Extra {
            safety: state_line.clone(),
            ..Extra::default()
        },
    );
    let small = dir.join("small-disk");
    std::fs::create_dir_all(&small).unwrap();
    mount_tmpfs(&small, 48);
    let (cfg_b, _) = gateway_config_with(
        &dir,
        "gateway-b",
        "pid",
        &timing,
        &Extra {
            safety: state_line,
            logging: format!("dir = \"{}\"\nmin_free_mb = 8\n", small.display()),
            ..Extra::default()
        },
    );
    let gateway = start_gateway(&dir, &cfg_a);
    let mut station = Station::start(&key);
    station.gateway_stderr = Some(dir.join("gateway.stderr"));
    let mut m = Matrix {
        bus,
        station,
        inj: Injector::new(),
        can,
        dump: Dump::new(dump_path),
        gateway: Some(gateway),
        dir: dir.clone(),
        b,
        rows: Vec::new(),
        goal_id: 100,
        trips: Vec::new(),
        reset_retrips: Vec::new(),
    };
    m.armed();
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();

    // --- sensors: silent, frozen, jumping, flagged, out of range, cut short ---------------
    let st = m.b.sensor_timeout_ms + m.b.period_ms;
    let tick = m.b.period_ms;
    // A frozen reading is judged once the joint is expected to move at
    // identical_min_speed_deg_s: the check arms when the valve's estimated flow (one report
    // per estimated_flow_period_ms) agrees with the command; after the arming delay the
    // expected speed ramps at accel_deg_s2; then identical_samples readings (10 ms apart)
    // must repeat, identical_samples_shared while another section is open too (the PID's
    // hold corrections on the other joints open theirs now and then: seen at 683 ms on the
    // boom against 100-170 ms in other runs).
    let rc = &cfg.safety.response;
    let flow_period_ms = f64::from(machine_cfg.plant.ecus.estimated_flow_period_ms);
    let frozen_bound = |j: usize| {
        flow_period_ms
            + f64::from(rc.delay_ms)
            + 1e3 * rc.identical_min_speed_deg_s / rc.accel_deg_s2[j]
            + 10.0 * f64::from(rc.identical_samples.max(rc.identical_samples_shared))
            + period_ms
    };
    let (frozen_swing, frozen_boom, frozen_arm) =
        (frozen_bound(0), frozen_bound(1), frozen_bound(2));
    let mism = m.b.velocity_window_ms + m.b.period_ms;
    type Case = (
        &'static str,
        &'static str,
        [f64; 3],
        usize,
        &'static [&'static str],
        f64,
        Evidence,
        &'static str,
    );
    let cases: Vec<Case> = vec![
        (
            "boom inclinometer silent",
            "sensor liveness (sensors.boom_timeout_ms)",
            [0.0, 11.0, 0.0],
            1,
            &["boom_sensor_timeout"],
            st,
            Evidence::LastFrame(boom_id),
            "boom silent",
        ),
        (
            "boom inclinometer frozen (bit-identical frames)",
            "frozen reading (safety.response: delay_ms, accel_deg_s2, identical_*)",
            [0.0, 11.0, 0.0],
            1,
            &["frozen_reading", "no_response"],
            frozen_boom,
            Evidence::FrozenFrom(boom_id),
            "boom frozen",
        ),
        (
            "boom inclinometer jumps 10°",
            "rate plausibility (safety.rate_margin, jump_noise_deg)",
            [0.0, 11.0, 0.0],
            1,
            &["boom_sensor_rate"],
            tick,
            Evidence::FirstFaulty(boom_id, any_slope),
            "boom offset 10",
        ),
        (
            "boom inclinometer figure of merit \"error\"",
            "per-frame validity (FOM)",
            [0.0, 11.0, 0.0],
            1,
            &["boom_sensor_invalid"],
            tick,
            Evidence::FirstFaulty(boom_id, slope_fom_error),
            "boom error",
        ),
        (
            "boom inclinometer out of range (88°)",
            "range plausibility (safety.boom_pitch_range_deg)",
            [0.0, 11.0, 0.0],
            1,
            &["boom_sensor_range"],
            tick,
            Evidence::FirstFaulty(boom_id, slope_out_of_range),
            "boom range",
        ),
        (
            "boom inclinometer frames of wrong DLC (4 bytes)",
            "malformed frames dropped and counted; the sensor then times out",
            [0.0, 11.0, 0.0],
            1,
            &["boom_sensor_timeout"],
            st,
            Evidence::LastFrame(boom_id),
            "boom short",
        ),
        (
            "arm inclinometer silent",
            "sensor liveness (sensors.arm_timeout_ms)",
            [0.0, 0.0, 20.0],
            2,
            &["arm_sensor_timeout"],
            st,
            Evidence::LastFrame(arm_id),
            "arm silent",
        ),
        (
            "arm inclinometer frozen",
            "frozen reading (safety.response: delay_ms, accel_deg_s2, identical_*)",
            [0.0, 0.0, 20.0],
            2,
            &["frozen_reading", "no_response"],
            frozen_arm,
            Evidence::FrozenFrom(arm_id),
            "arm frozen",
        ),
        (
            "arm inclinometer jumps 10°",
            "rate plausibility",
            [0.0, 0.0, 20.0],
            2,
            &["arm_sensor_rate"],
            tick,
            Evidence::FirstFaulty(arm_id, any_slope),
            "arm offset 10",
        ),
        (
            "arm inclinometer figure of merit \"error\"",
            "per-frame validity (FOM)",
            [0.0, 0.0, 20.0],
            2,
            &["arm_sensor_invalid"],
            tick,
            Evidence::FirstFaulty(arm_id, slope_fom_error),
            "arm error",
        ),
        (
            "arm inclinometer out of range (88°)",
            "range plausibility (safety.arm_pitch_range_deg)",
            [0.0, 0.0, 20.0],
            2,
            &["arm_sensor_range"],
            tick,
            Evidence::FirstFaulty(arm_id, slope_out_of_range),
            "arm range",
        ),
        (
            "swing encoder silent",
            "sensor liveness (sensors.swing_timeout_ms)",
            [20.0, 0.0, 0.0],
            0,
            &["swing_sensor_timeout"],
            st,
            Evidence::LastFrame(swing_id),
            "swing silent",
        ),
        (
            "swing encoder frozen",
            "frozen reading (safety.response: delay_ms, accel_deg_s2, identical_*)",
            [20.0, 0.0, 0.0],
            0,
            &["frozen_reading", "no_response", "swing_speed_mismatch"],
            frozen_swing,
            Evidence::FrozenFrom(swing_id),
            "swing frozen",
        ),
        (
            "swing encoder jumps 10°",
            "rate plausibility",
            [20.0, 0.0, 0.0],
            0,
            &["swing_sensor_rate"],
            tick,
            Evidence::FirstFaulty(swing_id, any_swing),
            "swing offset 10",
        ),
        (
            "swing encoder status \"general error\"",
            "per-frame validity (status word)",
            [20.0, 0.0, 0.0],
            0,
            &["swing_sensor_invalid"],
            tick,
            Evidence::FirstFaulty(swing_id, swing_status_error),
            "swing error",
        ),
        (
            "swing encoder speed field out of range (saturated)",
            "inter-signal consistency (safety.swing_speed_mismatch_deg_s)",
            [20.0, 0.0, 0.0],
            0,
            &["swing_speed_mismatch"],
            mism,
            Evidence::FirstFaulty(swing_id, swing_speed_saturated),
            "swing range",
        ),
        (
            "engine ECU silent (no EEC1)",
            "engine liveness (sensors.engine_timeout_ms)",
            [20.0, 0.0, 0.0],
            0,
            &["engine_timeout"],
            m.b.engine_timeout_ms + tick,
            Evidence::LastFrame(eec1_id),
            "engine silent",
        ),
    ];
    for (name, req, delta, j, expected, bound, ev, cmd) in cases {
        let dev = cmd.split_whitespace().next().unwrap().to_string();
        m.fault(
            name,
            req,
            delta,
            j,
            expected,
            bound,
            ev,
            &mut |m| m.inj.send(cmd),
            &mut |m| {
                m.inj.send(&format!("{dev} clear"));
            },
        );
    }

    // --- malformed and unknown traffic at full bus load: counted, no trip -----------------
    m.no_trip(
        "11-bit ids, wrong-DLC frames and unknown PGNs filling the bus for 3 s (up to 1400 frames/s on top of ~600 frames/s of traffic: ~2000 frames/s fill 250 kbit/s)",
        "bad input is a counted drop, never a trip or a moving boom",
        "no fault; the run goes on",
        [20.0, 0.0, 0.0],
        0,
        &mut |_| {
            let can = {
                use socketcan::Socket;
                socketcan::CanSocket::open("vcan0").expect("vcan0")
            };
            // The flood runs at the lowest priority: the machine's ECUs (the plant) and the
            // gateway are not this test's CPU to starve on UML's single CPU, where every frame
            // costs each of the four readers a system call; it writes what is left over, up
            // to the bus's capacity, and the row says how much that was.
            let flood = std::thread::spawn(move || {
                set_thread_nice(19);
                let mut n = 0u32;
                let t0 = Instant::now();
                let end = t0 + Duration::from_secs(3);
                while Instant::now() < end {
                    // A 250 kbit/s bus carries about 2000 8-byte extended frames a second;
                    // the machine's own traffic is about 600 (plant 380, gateway 200).
                    // Written in bursts to the count due by now (UML's timers are too coarse
                    // for one frame per 0.7 ms).
                    let due = (t0.elapsed().as_secs_f64() * 1400.0) as u32;
                    while n < due {
                        let f = match n % 4 {
                            0 => CanFrame::new_standard(0x123, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
                            // A boom inclinometer id with 3 bytes: dropped as malformed.
                            1 => CanFrame::new_extended(boom_id, &[0xAA, 0xBB, 0xCC]).unwrap(),
                            // An unknown PGN (0xFFEE) from an unknown source.
                            _ => CanFrame::new_extended(0x18FF_EE7A, &[n as u8; 8]).unwrap(),
                        };
                        send_frame(&can, &f);
                        n += 1;
                    }
                    std::thread::sleep(Duration::from_millis(2));
                }
                (n, t0.elapsed().as_secs_f64())
            });
            let (n, secs) = flood.join().unwrap();
            format!(
                "{n} frames written in {secs:.2} s ({:.0} frames/s, at nice 19)",
                f64::from(n) / secs
            )
        },
    );

    // --- goal outside the workspace: refused, no motion ----------------------------------
    {
        let mut row = Row {
            scenario: "goal outside the workspace (boom 60°, past its 48° limit)".into(),
            requirement: "a goal whose path leaves the limits is refused up front".into(),
            expected: "refused; the machine holds (every joint within 0.5°); no fault".into(),
            ..Row::default()
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            m.armed();
            let id = m.fresh_goal();
            m.station.drain();
            let v0 = m
                .station
                .until(Duration::from_secs(3), "telemetry", |_| true);
            m.station.goal(id, [0.0, 60.0, -100.0]);
            m.station.mode(ModeRequest::Run);
            // Two seconds of telemetry: how far any joint went from where it was.
            let end = Instant::now() + Duration::from_secs(2);
            let mut moved = 0.0f64;
            let mut v = v0.clone();
            while Instant::now() < end {
                if let Ok(x) = m.station.rx.recv_timeout(Duration::from_millis(200)) {
                    for j in 0..3 {
                        let d = x["q_rad"][j].as_f64().unwrap_or(f64::NAN)
                            - v0["q_rad"][j].as_f64().unwrap_or(f64::NAN);
                        moved = moved.max(d.abs().to_degrees());
                        if d.is_nan() {
                            moved = f64::INFINITY;
                        }
                    }
                    v = x;
                }
            }
            m.station.mode(ModeRequest::Stop);
            std::thread::sleep(Duration::from_millis(300));
            m.reset();
            (v, moved)
        }));
        match r {
            Ok((v, moved)) => {
                // The hold may correct by a few hundredths of a degree; a started goal moves
                // the boom by degrees within the two seconds.
                row.pass = moved < 0.5 && v["faults"] == 0 && v["goal_id"] != m.goal_id;
                row.observed = format!(
                    "largest joint motion over 2 s: {moved:.2}°; goal adopted: {}; faults {:?}",
                    v["goal_id"] == m.goal_id,
                    faults(&v)
                );
            }
            Err(p) => {
                row.observed = format!("scenario failed: {}", panic_text(&p));
                m.recover();
            }
        }
        println!(
            "fault_matrix: goal outside: {} ({})",
            row.pass, row.observed
        );
        m.rows.push(row);
    }

    // --- the link: forged, one replay, a replay burst, silence ---------------------------
    m.no_trip(
        "forged datagrams: 200 random, 50 sealed under a wrong key",
        "unauthenticated junk is dropped and counted, never tripped on by count",
        "no fault; the run goes on",
        [20.0, 0.0, 0.0],
        0,
        &mut |m| {
            let mut seed = 0x9E37_79B9_7F4A_7C15u64;
            for _ in 0..200 {
                let mut d = [0u8; 64];
                for b in &mut d {
                    seed ^= seed << 13;
                    seed ^= seed >> 7;
                    seed ^= seed << 17;
                    *b = seed as u8;
                }
                m.station.send_raw(&d);
            }
            let wrong = LinkKey::from_bytes([0x5A; 32]);
            let mut tx = LinkSender::new(
                &wrong,
                AuthSuite::ChaCha20Poly1305,
                Direction::StationToGateway,
                gateway_core::link::random_session().unwrap(),
            );
            let mut buf = [0u8; drivers::link::MAX_PACKET_LEN];
            for _ in 0..50 {
                let n = tx
                    .seal(
                        &LinkMessage::Mode(ModeRequest::Reset),
                        gateway_core::clock::unix_now_ns(),
                        &mut buf,
                    )
                    .unwrap();
                m.station.send_raw(&buf[..n]);
            }
            "250 forged datagrams sent".into()
        },
    );
    m.no_trip(
        "one replayed datagram (the station's last goal)",
        "a replay is dropped and counted; one is not a trip (safety.link_rejects_to_trip)",
        "no fault; the run goes on",
        [20.0, 0.0, 0.0],
        0,
        &mut |m| {
            let last = m.station.sent.lock().unwrap().last().cloned().unwrap();
            m.station.send_raw(&last);
            "1 replay sent".into()
        },
    );
    let rejects = cfg.safety.link_rejects_to_trip;
    m.fault(
        &format!("replay burst ({rejects} of the station's old datagrams)"),
        "authenticated anomalies in a window trip (safety.link_rejects_to_trip)",
        [20.0, 0.0, 0.0],
        0,
        &["link_rejects"],
        tick,
        Evidence::Injected,
        &mut |m| {
            let sent = m.station.sent.lock().unwrap().clone();
            for d in sent.iter().rev().take(rejects as usize) {
                m.station.send_raw(d);
            }
            unix_us()
        },
        &mut |_| {},
    );
    m.fault(
        "link lost (the station's heartbeats stop)",
        "supervising station's heartbeat (safety.link_timeout_ms)",
        [20.0, 0.0, 0.0],
        0,
        &["link_loss"],
        m.b.link_timeout_ms + tick,
        Evidence::Injected,
        &mut |m| {
            m.station.heartbeat_on.store(false, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(150));
            m.station.last_heartbeat_us.load(Ordering::Relaxed) as f64
        },
        &mut |m| {
            m.station.heartbeat_on.store(true, Ordering::Relaxed);
            std::thread::sleep(Duration::from_millis(300));
        },
    );

    // --- clock steps (UML only: natively it would step the host's clock) ------------------
    if in_uml() {
        m.no_trip(
            "wall clock stepped +1 s, then −1 s, while moving",
            "liveness on monotonic time; link age on the live wall clock",
            "no fault; the run goes on",
            [20.0, 0.0, 0.0],
            0,
            &mut |_| {
                step_realtime(1000);
                std::thread::sleep(Duration::from_millis(700));
                step_realtime(-1000);
                std::thread::sleep(Duration::from_millis(700));
                "stepped +1000 ms and −1000 ms".into()
            },
        );
    } else {
        m.rows.push(Row {
            scenario: "wall clock stepped +1 s, then −1 s".into(),
            requirement: "liveness on monotonic time".into(),
            expected: "no fault".into(),
            observed: "NOT RUN: outside User-Mode Linux this would step the host's clock (covered in process by gateway/core/tests/clock_steps.rs)".into(),
            pass: true,
            ..Row::default()
        });
    }

    // --- the machine pushed towards a workspace limit under load ----------------------------
    m.fault(
        "pushed towards the ground under 3 t: boom spool stuck open lowering (u = −0.4)",
        "valve feedback against the command (safety.valve_mismatch_ms); workspace (FK) every tick",
        [20.0, 0.0, 0.0],
        0,
        &["valve_mismatch", "workspace", "no_response"],
        // The stuck spool opens with its time constant (3 τ to 95 %); the first estimated-flow
        // report that contradicts the command comes within a report period; the mismatch
        // must then last valve_mismatch_ms; the trip goes out at the next tick.
        3e3 * machine_cfg.plant.valves.boom.spool_time_constant_s
            + m.b.plant_flow_period_ms
            + m.b.valve_mismatch_ms
            + tick,
        Evidence::Injected,
        &mut |m| {
            m.inj.send("payload 3000");
            m.inj.send("valve boom stuck -0.4")
        },
        &mut |m| {
            // Stuck until the jaws reach the ground keep-out or 3 s: the workspace trip too.
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                m.station.until(Duration::from_secs(3), "workspace", |v| {
                    faults(v).iter().any(|n| n == "workspace")
                })
            }));
            m.inj.send("valve boom clear");
            m.inj.send("payload 0");
        },
    );

    // --- the interface down and up ----------------------------------------------------------
    m.fault(
        "vcan0 taken down for 1 s and brought up again",
        "interface loss latched (bus_off: the kernel reports ENETDOWN once, to the next send or receive; the outage shows first as the sensors' silence); the safe state goes out as soon as the interface is back",
        [20.0, 0.0, 0.0],
        0,
        &["bus_off"],
        tick,
        Evidence::Injected,
        &mut |_| {
            set_link_up("vcan0", false);
            std::thread::sleep(Duration::from_secs(1));
            set_link_up("vcan0", true);
            unix_us()
        },
        &mut |_| {},
    );

    // --- a DM1 from the valve driver (issue 16; not last before the kill -9, whose log loses
    // what the writer had not flushed) ---------------------------------------------
    let t_dm1 = std::cell::Cell::new(0.0f64);
    m.fault(
        "the valve driver reports a DTC in its DM1 (plant: `valves dm1 spn=520300 fmi=3`)",
        "an active code in a valve driver's DM1 is a fault naming its SPN and FMI; safe state within one tick",
        [20.0, 0.0, 0.0],
        0,
        &["valve_dtc"],
        tick,
        Evidence::FirstFaulty(0x18FE_CA80, dm1_active),
        &mut |m| {
            let t = m.inj.send("valves dm1 spn=520300 fmi=3");
            t_dm1.set(t);
            t
        },
        &mut |m| {
            m.inj.send("valves dm1 clear");
        },
    );
    // The gateway's own DM1 with that fault, within 1 s of it (single frame: one code).
    let mut dm1_row = Row {
        scenario: "the gateway's own DM1 after the valve driver's DTC".into(),
        requirement: "latched faults broadcast as DM1 at once on change (PGN 65226 from the gateway's address; valve_dtc = SPN 520484 FMI 31, amber and red stop lamps)".into(),
        expected: "a DM1 from 0x27 with SPN 520484 FMI 31 within 1000 ms of the valve driver's DM1".into(),
        bound_ms: Some(1000.0),
        ..Row::default()
    };
    let t_plant_dm1 = m
        .dump
        .frames
        .iter()
        .find(|(t, f)| f.id() == 0x18FE_CA80 && *t >= t_dm1.get() - 5e3 && dm1_active(&m.bus, f))
        .map(|(t, _)| *t);
    let (spn, fmi, _) = gateway_core::safety::Fault::ValveDtc.dtc();
    let our_dm1 = t_plant_dm1.and_then(|t0| {
        m.dump.frames.iter().find(|(t, f)| {
            *t >= t0
                && f.id() == 0x18FE_CA27
                && drivers::dm1::Dm1::decode(f).is_ok_and(|(_, d)| {
                    d.dtcs
                        .as_slice()
                        .iter()
                        .any(|c| c.spn() == spn && c.fmi() == fmi)
                })
        })
    });
    let gateway_dm1_frame = our_dm1.map(|(_, f)| *f);
    match (t_plant_dm1, our_dm1) {
        (Some(t0), Some((t1, f))) => {
            let r = (t1 - t0) * 1e-3;
            dm1_row.reaction_ms = Some(r);
            dm1_row.pass = r <= 1000.0;
            dm1_row.observed = format!(
                "{:08X}#{} {r:.1} ms after the valve driver's DM1",
                f.id(),
                hex(f.data())
            );
        }
        (t0, _) => {
            dm1_row.observed = format!(
                "valve driver's DM1 seen: {}; the gateway's DM1 with the code: not seen",
                t0.is_some()
            );
        }
    }
    println!(
        "fault_matrix: gateway DM1: {} ({})",
        dm1_row.pass, dm1_row.observed
    );
    m.rows.push(dm1_row);

    // --- a second node on the bus commanding in our name -------------------------------------
    m.fault(
        "a second node sends one boom valve command with the gateway's source address",
        "no second node commanding in our name (bus.gateway_address on a command PGN)",
        [20.0, 0.0, 0.0],
        0,
        &["foreign_commander"],
        tick,
        Evidence::Injected,
        &mut |m| {
            let cmd =
                drivers::valve::ValveCommand::from_u(0.5, drivers::valve::FailSafeMode::Block);
            let f = m.bus.encode_valve_command(drivers::Joint::Boom, &cmd);
            let t = unix_us();
            send_frame(&m.can, &f);
            t
        },
        &mut |_| {},
    );

    // --- kill -9 while moving: the plant's valve driver blocks on its own ------------------
    let mut kill_row = Row {
        scenario: "gateway killed with SIGKILL while moving".into(),
        requirement: "the valve driver blocks on its own command timeout (plant.ecus.valve_command_timeout_ms)".into(),
        expected: format!(
            "every section reports Block within {:.0} ms (+{:.0} allowance) of the gateway's last frame",
            m.b.plant_valve_timeout_ms + m.b.plant_flow_period_ms,
            m.b.allowance_ms
        ),
        bound_ms: Some(m.b.plant_valve_timeout_ms + m.b.plant_flow_period_ms + m.b.allowance_ms),
        ..Row::default()
    };
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        m.armed();
        m.start_moving([20.0, 0.0, 0.0], 0);
        let mut g = m.gateway.take().unwrap();
        signal(g.0.id(), libc::SIGKILL);
        let _ = g.0.wait();
        let t_kill = unix_us();
        std::thread::sleep(Duration::from_millis(800));
        m.dump.update();
        t_kill
    }));
    let mut t_kill = None;
    match r {
        Ok(t) => {
            t_kill = Some(t);
            let last = m.evidence(Evidence::LastGatewayFrameBefore(t + 1e5), 0.0, 0.0);
            let mut blocked = [false; 3];
            let mut when = None;
            for (ts, f) in m
                .dump
                .frames
                .iter()
                .filter(|(ts, _)| last.is_some_and(|l| *ts > l))
            {
                if let Ok(BusMessage::EstimatedFlow { joint, flow }) = m.bus.classify(f) {
                    blocked[joint.index()] = flow.state == ValveState::Block;
                    if blocked.iter().all(|b| *b) {
                        when = Some(*ts);
                        break;
                    }
                }
            }
            let react = last.zip(when).map(|(l, w)| (w - l) * 1e-3);
            kill_row.reaction_ms = react;
            kill_row.pass = react.is_some_and(|r| r <= kill_row.bound_ms.unwrap());
            kill_row.observed = react.map_or("the sections did not all report Block".into(), |r| {
                format!("all three sections report Block {r:.1} ms after the gateway's last frame")
            });
        }
        Err(p) => kill_row.observed = format!("scenario failed: {}", panic_text(&p)),
    }
    println!(
        "fault_matrix: kill -9: {} ({})",
        kill_row.pass, kill_row.observed
    );
    m.rows.push(kill_row);

    // --- restart on the same state file: faulted until an operator reset ------------------
    let mut restart_row = Row {
        scenario: "gateway restarted after the SIGKILL".into(),
        requirement: "latched faults and unclean exits persist (safety.state_file); no motion without an operator request".into(),
        expected: "comes up faulted with unclean_shutdown; run refused; reset-to-start re-arms".into(),
        ..Row::default()
    };
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let t0 = unix_us();
        m.gateway = Some(start_gateway(&m.dir, &cfg_b));
        let v = m.station.until(
            Duration::from_secs(30),
            "telemetry from the restarted gateway",
            |v| !v["mode"].is_null(),
        );
        let names = faults(&v);
        m.station.mode(ModeRequest::Run);
        std::thread::sleep(Duration::from_millis(800));
        m.station.drain();
        let v2 = m
            .station
            .until(Duration::from_secs(3), "telemetry", |_| true);
        m.dump.update();
        let cmds = valve_commands(&m.bus, &m.dump.frames);
        let t1 = unix_us();
        let opened = cmds.iter().any(|c| c.0 > t0 && c.0 < t1 && !c.3);
        m.reset();
        (v, names, v2, opened)
    }));
    match r {
        Ok((v, names, v2, opened)) => {
            restart_row.pass = mode_is(&v, "faulted")
                && names.iter().any(|n| n == "unclean_shutdown")
                && mode_is(&v2, "faulted")
                && !opened;
            restart_row.observed = format!(
                "came up {} with {}; after a run request {}; valve opened before reset: {}; re-armed after reset",
                v["mode"],
                names.join(", "),
                v2["mode"],
                if opened { "YES" } else { "no" }
            );
        }
        Err(p) => {
            restart_row.observed = format!("scenario failed: {}", panic_text(&p));
            m.recover();
        }
    }
    println!(
        "fault_matrix: restart: {} ({})",
        restart_row.pass, restart_row.observed
    );
    m.rows.push(restart_row);

    // --- the disk fills under the log ------------------------------------------------------
    let filler = small.join("filler.bin");
    let mut disk_row = Row {
        scenario: "the log's disk fills (filler written to a 48 MiB tmpfs; logging.min_free_mb = 8)".into(),
        requirement: "free-space guard: the log closes cleanly, log_failure trips; a reset re-trips while logging is down".into(),
        expected: format!(
            "log_failure latched; safe state within {:.0} ms (+{:.0} allowance); reset re-trips",
            m.b.chunk_period_ms + tick,
            m.b.allowance_ms
        ),
        bound_ms: Some(m.b.chunk_period_ms + tick + m.b.allowance_ms),
        ..Row::default()
    };
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        m.armed();
        m.start_moving([20.0, 0.0, 0.0], 0);
        let free = free_bytes(&small);
        let mut f = std::fs::File::create(&filler).unwrap();
        let block = vec![0u8; 1 << 20];
        let mut left = free.saturating_sub(5 << 20);
        while left > 0 {
            let n = left.min(block.len() as u64) as usize;
            std::io::Write::write_all(&mut f, &block[..n]).unwrap();
            left -= n as u64;
        }
        f.sync_all().unwrap();
        let t_full = unix_us();
        let v = m
            .station
            .until(Duration::from_secs(10), "log_failure", |v| {
                mode_is(v, "faulted") && faults(v).iter().any(|n| n == "log_failure")
            });
        std::thread::sleep(Duration::from_millis(500));
        let t_reset = unix_us();
        m.station.mode(ModeRequest::Reset);
        std::thread::sleep(Duration::from_millis(1500));
        m.station.drain();
        let again = m
            .station
            .until(Duration::from_secs(3), "telemetry", |_| true);
        m.dump.update();
        let cmds = valve_commands(&m.bus, &m.dump.frames);
        let react = safe_state_after(&cmds, t_full).map(|s| (s - t_full) * 1e-3);
        let retrip =
            mode_is(&again, "faulted") && faults(&again).iter().any(|n| n == "log_failure");
        let _ = std::fs::remove_file(&filler);
        (faults(&v), react, retrip, t_full, t_reset)
    }));
    match r {
        Ok((names, react, retrip, t_full, t_reset)) => {
            disk_row.reaction_ms = react;
            disk_row.pass = retrip && react.is_some_and(|r| r <= disk_row.bound_ms.unwrap());
            disk_row.observed = format!(
                "latched {}; safe state {}; reset with logging down re-tripped: {}",
                names.join(", "),
                react.map_or("NOT SEEN".into(), |r| format!(
                    "{r:.1} ms after the disk filled"
                )),
                if retrip { "yes" } else { "NO" }
            );
            m.trips.push((
                vec!["log_failure".into()],
                t_full - 1e6,
                t_reset,
                m.rows.len(),
            ));
        }
        Err(p) => disk_row.observed = format!("scenario failed: {}", panic_text(&p)),
    }
    println!(
        "fault_matrix: disk full: {} ({})",
        disk_row.pass, disk_row.observed
    );
    m.rows.push(disk_row);

    // SIGTERM: `gateway run` must exit non-zero after a logging failure.
    let mut exit_row = Row {
        scenario: "SIGTERM after the logging failure".into(),
        requirement: "a logging failure shows in the exit status".into(),
        expected: "exit status non-zero; the log's files readable".into(),
        ..Row::default()
    };
    if let Some(mut g) = m.gateway.take() {
        signal(g.0.id(), libc::SIGTERM);
        let end = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = g.0.try_wait().unwrap() {
                break Some(s);
            }
            if Instant::now() > end {
                break None;
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        exit_row.pass = status.is_some_and(|s| !s.success());
        exit_row.observed = status.map_or("no exit within 10 s".into(), |s| s.to_string());
    }
    m.rows.push(exit_row);

    // --- a higher-priority NAME takes the gateway's address (issue 16): a third life -------
    let own = m.bus.config().names.gateway.name().unwrap();
    let contender = drivers::Name::from_raw(own.raw() - 1);
    let mut claim_row = Row {
        scenario: format!(
            "a second node claims the gateway's address 0x27 with a higher-priority NAME ({:#018X}) while moving",
            contender.raw()
        ),
        requirement: "J1939-81: give the address up at once, Cannot Claim from 254, nothing more from 0x27 (not even the safe state), address_lost latched; the valve driver blocks on its own command time-out".into(),
        expected: format!(
            "Cannot Claim within 153 ms (+{:.0} allowance); no other frame from 0x27; address_lost latched; every section reports Block within {:.0} ms (+{:.0}) of the gateway's last frame",
            m.b.allowance_ms,
            m.b.plant_valve_timeout_ms + m.b.plant_flow_period_ms,
            m.b.allowance_ms
        ),
        bound_ms: Some(m.b.plant_valve_timeout_ms + m.b.plant_flow_period_ms + m.b.allowance_ms),
        ..Row::default()
    };
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        // The third life logs where the first did (the small disk is full); it comes up with
        // the second's log_failure latched, so a reset first.
        m.gateway = Some(start_gateway(&m.dir, &cfg_a));
        m.station.until(
            Duration::from_secs(30),
            "telemetry from the third gateway",
            |v| !v["mode"].is_null(),
        );
        // Up to three tries to get moving: a fault unrelated to J1939 on the way (a loop
        // overrun when UML's host is starved) is reset and tried again; the contention itself
        // is played once.
        for attempt in 1..=3 {
            m.reset();
            let moving = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                m.start_moving([20.0, 0.0, 0.0], 0);
            }));
            match moving {
                Ok(()) => break,
                Err(p) if attempt == 3 => std::panic::resume_unwind(p),
                Err(p) => println!(
                    "fault_matrix: address contention: not moving on try {attempt} ({}), again",
                    panic_text(&p)
                ),
            }
        }
        let claim = drivers::claim::ClaimMessage::AddressClaimed {
            name: contender,
            source: 0x27,
            destination: 255,
        }
        .encode();
        let t = unix_us();
        send_frame(&m.can, &claim);
        let v = m
            .station
            .until(Duration::from_secs(5), "address_lost", |v| {
                faults(v).iter().any(|n| n == "address_lost")
            });
        std::thread::sleep(Duration::from_millis(
            (m.b.plant_valve_timeout_ms + m.b.plant_flow_period_ms + m.b.allowance_ms) as u64 + 500,
        ));
        m.dump.update();
        (t, v, claim)
    }));
    match r {
        Ok((t_send, v, claim)) => {
            let frames = &m.dump.frames;
            // The contending frame as candump saw it.
            let t_c = frames
                .iter()
                .find(|(ts, f)| *ts >= t_send - 5e3 && *f == claim)
                .map(|(ts, _)| *ts);
            let cannot = t_c.and_then(|tc| {
                frames
                    .iter()
                    .find(|(ts, f)| {
                        *ts >= tc
                            && f.id() == 0x18EE_FFFE
                            && drivers::Name::from_bytes(*f.data_padded()) == own
                    })
                    .map(|(ts, _)| (ts - tc) * 1e-3)
            });
            let after: Vec<&(f64, CanFrame)> = t_c.map_or(Vec::new(), |tc| {
                frames
                    .iter()
                    .filter(|(ts, f)| *ts > tc && f.is_extended() && f.id() & 0xFF == 0x27)
                    .collect()
            });
            let last = t_c.and_then(|tc| {
                frames
                    .iter()
                    .rev()
                    .find(|(ts, f)| {
                        *ts <= tc && f.is_extended() && f.id() & 0xFF == 0x27 && *f != claim
                    })
                    .map(|(ts, _)| *ts)
            });
            let mut blocked = [false; 3];
            let mut when = None;
            for (ts, f) in frames
                .iter()
                .filter(|(ts, _)| last.is_some_and(|l| *ts > l))
            {
                if let Ok(BusMessage::EstimatedFlow { joint, flow }) = m.bus.classify(f) {
                    blocked[joint.index()] = flow.state == ValveState::Block;
                    if blocked.iter().all(|b| *b) {
                        when = Some(*ts);
                        break;
                    }
                }
            }
            let react = last.zip(when).map(|(l, w)| (w - l) * 1e-3);
            let lost = faults(&v).iter().any(|n| n == "address_lost");
            claim_row.reaction_ms = react;
            claim_row.pass = lost
                && after.is_empty()
                && cannot.is_some_and(|c| c <= 153.0 + m.b.allowance_ms)
                && react.is_some_and(|r| r <= claim_row.bound_ms.unwrap());
            claim_row.observed = format!(
                "latched {}; Cannot Claim {}; frames from 0x27 after the contender's claim: {}; every section reports Block {} after the gateway's last frame",
                faults(&v).join(", "),
                cannot.map_or("NOT SEEN".into(), |c| format!("{c:.1} ms after it")),
                after.len(),
                react.map_or("NOT SEEN".into(), |r| format!("{r:.1} ms")),
            );
            m.trips.push((
                vec!["address_lost".into()],
                t_send - 1e6,
                unix_us(),
                m.rows.len(),
            ));
        }
        Err(p) => claim_row.observed = format!("scenario failed: {}", panic_text(&p)),
    }
    println!(
        "fault_matrix: address contention: {} ({})",
        claim_row.pass, claim_row.observed
    );
    m.rows.push(claim_row);
    if let Some(mut g) = m.gateway.take() {
        signal(g.0.id(), libc::SIGTERM);
        let end = Instant::now() + Duration::from_secs(10);
        while g.0.try_wait().unwrap().is_none() && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    m.station.heartbeat_on.store(false, Ordering::Relaxed);
    drop(plant);
    std::thread::sleep(Duration::from_millis(300));
    drop(candump);
    let _ = t_kill;

    // --- cantools reads the gateway's DM1 with the DBC (no process launched earlier: every
    // launch stalls UML's CPU) ----------------------------------------------------------------
    m.rows.push(cantools_row(gateway_dm1_frame.as_ref()));

    // --- nothing lost from the log --------------------------------------------------------
    let mut files = mcap_files(&dir.join("logs"));
    files.extend(mcap_files(&small));
    let logged = logged_trips(&files);
    let mut missing = Vec::new();
    for (names, from, to, idx) in &m.trips {
        let found = logged
            .iter()
            .any(|(t, n)| *t >= *from && *t <= *to && names.contains(n));
        if !found {
            missing.push(m.rows[*idx].scenario.clone());
            m.rows[*idx].pass = false;
            m.rows[*idx]
                .note
                .push_str(" trip NOT found in the MCAP log");
        } else {
            m.rows[*idx].note.push_str(" trip in the MCAP log");
        }
    }
    umount(&small);

    // --- the report -------------------------------------------------------------------------
    let passed = m.rows.iter().filter(|r| r.pass).count();
    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Safety-limit validation report\n\n\
         Generated by `vcan_tests/tests/fault_matrix.rs` (issue 13). Regenerate with:\n\n\
         ```sh\ncargo run --release -p vcan_tests --bin vcan-runner -- --release --report docs/safety/validation-report.md -- fault_matrix\n```\n\n\
         - where: kernel {} {}, real SocketCAN (vcan0), `gateway` and `plant` as separate processes, candump's kernel timestamps\n\
         - controller: PID baseline (the supervisor does not depend on the controller)\n\
         - result: **{passed} of {} scenarios passed** in {:.0} s\n\
         - timing: {}\n\
         - allowance added to each bound: {:.0} ms ({})\n\n\
         Reaction: from the moment the fault began on the bus (the faulty device's first bad frame, the last frame before a silence, the first of a frozen run; for link, disk and interface events the moment the test caused them) to the first tick at which every valve section was commanded Block. Bound: the configured detection time (a timeout plus a tick, or a tick) plus the allowance.\n",
        kernel.trim(),
        if in_uml() {
            "inside User-Mode Linux (the host kernel has no CAN)"
        } else {
            "on the host"
        },
        m.rows.len(),
        t_start.elapsed().as_secs_f64(),
        serde_json::to_string(&timing.json()).unwrap(),
        m.b.allowance_ms,
        if timing.derived {
            "lateness covered by the derived overlay, gateway + plant, plus a tick"
        } else {
            "one tick"
        },
    );
    let _ = writeln!(
        md,
        "| # | scenario | requirement | expected | observed | reaction (ms) | bound (ms) | result |\n|---|---|---|---|---|---|---|---|"
    );
    for (i, r) in m.rows.iter().enumerate() {
        let esc = |s: &str| s.replace('|', "\\|");
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {}{} | {} | {} | {} |",
            i + 1,
            esc(&r.scenario),
            esc(&r.requirement),
            esc(&r.expected),
            esc(&r.observed),
            if r.note.is_empty() {
                String::new()
            } else {
                format!(" ({})", esc(r.note.trim()))
            },
            r.reaction_ms.map_or("–".into(), |v| format!("{v:.1}")),
            r.bound_ms.map_or("–".into(), |v| format!("{v:.0}")),
            if r.pass { "pass" } else { "**FAIL**" },
        );
    }
    let path = report_path();
    if let Some(p) = path.parent() {
        let _ = std::fs::create_dir_all(p);
    }
    std::fs::write(&path, &md).unwrap();
    println!("fault_matrix: report written to {}\n{md}", path.display());
    println!(
        "{}",
        serde_json::json!({"test": "fault_matrix", "passed": passed, "scenarios": m.rows.len(),
            "missing_from_log": missing, "seconds": t_start.elapsed().as_secs_f64()})
    );
    let failed: Vec<&str> = m
        .rows
        .iter()
        .filter(|r| !r.pass)
        .map(|r| r.scenario.as_str())
        .collect();
    assert!(failed.is_empty(), "fault matrix: failed: {failed:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
