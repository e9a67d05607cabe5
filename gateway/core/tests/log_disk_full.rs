//! Issue 13 finding 6 (c, d): a full disk is a visible fault, and the free-space guard closes
//! the MCAP log cleanly before the disk fills. The "disk" is an in-memory sink that returns
//! ENOSPC after N bytes and reports its free space to the guard (no root, no tmpfs).

mod common;

use std::collections::BTreeMap;
use std::io::{self, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use common::*;
use gateway_core::config::Compression;
use gateway_core::logging::reader::LogReader;
use gateway_core::logging::{LogGuard, LogOptions, LogState, LogWriter};
use gateway_core::record::{Mode, Record, SafetyEvent, SafetyRecord, StateRecord};
use gateway_core::safety::Fault;

/// A filesystem of `capacity` bytes holding one file.
#[derive(Clone)]
struct TinyDisk {
    data: Arc<Mutex<Vec<u8>>>,
    capacity: usize,
}

struct TinyFile {
    disk: TinyDisk,
    pos: usize,
}

impl TinyDisk {
    fn new(capacity: usize) -> Self {
        Self {
            data: Arc::new(Mutex::new(Vec::new())),
            capacity,
        }
    }
    fn file(&self) -> TinyFile {
        TinyFile {
            disk: self.clone(),
            pos: 0,
        }
    }
    fn free(&self) -> u64 {
        (self.capacity - self.data.lock().unwrap().len()) as u64
    }
    fn bytes(&self) -> Vec<u8> {
        self.data.lock().unwrap().clone()
    }
}

impl Write for TinyFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut d = self.disk.data.lock().unwrap();
        let end = (self.pos + buf.len()).min(self.disk.capacity);
        if end <= self.pos && !buf.is_empty() {
            return Err(io::Error::from_raw_os_error(libc::ENOSPC));
        }
        let n = end - self.pos;
        if d.len() < end {
            d.resize(end, 0);
        }
        d[self.pos..end].copy_from_slice(&buf[..n]);
        self.pos = end;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Seek for TinyFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        let len = self.disk.data.lock().unwrap().len() as i64;
        let p = match pos {
            SeekFrom::Start(p) => p as i64,
            SeekFrom::End(o) => len + o,
            SeekFrom::Current(o) => self.pos as i64 + o,
        };
        self.pos = usize::try_from(p).map_err(|_| io::Error::other("negative seek"))?;
        Ok(self.pos as u64)
    }
}

fn opts(name: &str) -> LogOptions {
    LogOptions {
        path: PathBuf::from(format!("/tiny-disk/{name}.mcap")),
        compression: Compression::None,
        chunk_period_ms: 50,
        queue_records: 1 << 16,
        bus_names: vec!["can0".into()],
        unix_offset_ns: gateway_core::clock::SIM_EPOCH_UNIX_NS,
        metadata: vec![("run".into(), BTreeMap::new())],
    }
}

fn state(k: u64) -> Record {
    Record::State(StateRecord {
        t_ns: k * 20 * MS,
        mode: Mode::Run,
        x: [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        valid: [true; 3],
        u_prev: [0.0, 0.0, 0.0, 1500.0],
        engine_rpm_measured: 1500.0,
        grapple_pin_m: [5.0, 0.0, 1.0],
        payload_attached: false,
        payload_kg: 0.0,
        faults: 0,
    })
}

/// Feeds records until the sink reports a stopped writer (or `max` records).
fn feed_until_stopped(w: &LogWriter, max: u64) -> (u64, LogState) {
    let sink = w.sink();
    for k in 0..max {
        sink.log_blocking(&state(k));
        if k % 64 == 0 {
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        let s = sink.state();
        if s != LogState::Ok {
            return (k, s);
        }
    }
    (max, sink.state())
}

fn read_back(disk: &TinyDisk, name: &str) -> LogReader {
    let p = std::env::temp_dir().join(format!("gw-tiny-{}-{name}.mcap", std::process::id()));
    std::fs::write(&p, disk.bytes()).unwrap();
    LogReader::open(&p).unwrap()
}

#[test]
fn enospc_is_a_visible_write_failure_not_a_silent_stop() {
    let disk = TinyDisk::new(256 << 10);
    let w = LogWriter::create_on(opts("enospc"), Box::new(disk.file()), LogGuard::none()).unwrap();
    let (_, s) = feed_until_stopped(&w, 2_000_000);
    assert_eq!(s, LogState::WriteFailed);
    let summary = w.finish(Vec::new()).unwrap();
    assert_eq!(summary.state, Some(LogState::WriteFailed));
    let e = summary.error.expect("the error is reported");
    assert!(e.contains("write") || e.contains("flush"), "{e}");
}

/// A writer on a 16 MiB disk with a 4 MiB guard, fed until the guard fired; the disk, the
/// writer and the records fed.
fn stopped_log(name: &str) -> (TinyDisk, LogWriter, u64) {
    let disk = TinyDisk::new(16 << 20);
    let probe = disk.clone();
    let guard = LogGuard {
        min_free_bytes: 4 << 20,
        free_bytes: Box::new(move || Some(probe.free())),
    };
    let w = LogWriter::create_on(opts(name), Box::new(disk.file()), guard).unwrap();
    let (n, s) = feed_until_stopped(&w, 2_000_000);
    assert_eq!(s, LogState::LowSpace, "after {n} records");
    (disk, w, n)
}

/// The core's `log_failure` trip record at tick `k`.
fn log_failure_trip(k: u64) -> Record {
    Record::Safety(SafetyRecord {
        t_ns: k * 20 * MS,
        event: SafetyEvent::Tripped {
            fault: Fault::LogFailure,
            value: LogState::LowSpace.code(),
            limit: 0.0,
        },
        faults: Fault::LogFailure.bit(),
    })
}

#[test]
fn the_free_space_guard_closes_the_log_cleanly_before_the_disk_fills() {
    let (disk, w, n) = stopped_log("guard");
    // The core's trip record, sent within the grace period, still reaches /safety.
    let sink = w.sink();
    sink.log_blocking(&log_failure_trip(n + 1));
    std::thread::sleep(std::time::Duration::from_millis(400));
    // Anything after the close is counted, not written.
    for k in 0..1000 {
        sink.log_blocking(&state(n + 2 + k));
    }
    let summary = w.finish(Vec::new()).unwrap();
    assert_eq!(summary.state, Some(LogState::LowSpace), "{summary:?}");
    assert!(summary.error.as_deref().unwrap().contains("min_free_mb"));
    assert!(summary.dropped_log_stopped >= 1000, "{summary:?}");
    // Never reached the end of the disk, and the file is complete: summary section, the
    // log_stopped metadata, the trip record on /safety.
    assert!(disk.free() >= 4 << 20, "{} bytes left", disk.free());
    let mut r = read_back(&disk, "guard");
    let mut safety = 0;
    let mut messages = 0;
    while let Some(m) = r.next_message() {
        let m = m.unwrap();
        messages += 1;
        if m.topic == "/safety" {
            safety += 1;
            assert_eq!(m.body["event"], "tripped");
        }
    }
    assert_eq!(safety, 1);
    assert!(messages as u64 > n / 2, "{messages} of {n}");
    let stopped = r
        .metadata_named("log_stopped")
        .expect("log_stopped metadata")
        .clone();
    assert_eq!(stopped["reason"], "low_space");
    assert!(r.finished(), "summary section and footer written");
}

/// A stalled host delivers the core's trip record after the 200 ms grace: the file stays open
/// for `/safety` until it is in (at most `STOP_GRACE_MAX`), so the log still says why it
/// stopped (the vcan fault matrix's disk-full row missed it once under User-Mode Linux).
#[test]
fn a_late_trip_record_still_reaches_the_stopped_log() {
    let (disk, w, n) = stopped_log("late");
    std::thread::sleep(std::time::Duration::from_millis(600));
    let sink = w.sink();
    sink.log_blocking(&log_failure_trip(n + 1));
    std::thread::sleep(std::time::Duration::from_millis(400));
    let summary = w.finish(Vec::new()).unwrap();
    assert_eq!(summary.state, Some(LogState::LowSpace), "{summary:?}");
    let mut r = read_back(&disk, "late");
    let mut safety = 0;
    while let Some(m) = r.next_message() {
        if m.unwrap().topic == "/safety" {
            safety += 1;
        }
    }
    assert_eq!(
        safety, 1,
        "the trip record sent 600 ms after the guard fired"
    );
    assert!(r.finished(), "summary section and footer written");
}

#[test]
fn a_stopped_log_latches_log_failure_and_a_reset_does_not_bring_motion_back() {
    let cfg = demo_cfg();
    let mut sim = sim_with(&cfg, pid_law(&cfg), false, 1.0);
    let mut log = Log::default();
    start_moving(&mut sim, 1.0, &mut log);
    let t = sim.now_ns();
    let (g, out) = sim.gateway_and_outputs();
    g.log_stopped(t, LogState::LowSpace, out);
    sim.run_for(0.1, &mut log.sink());
    let (t_trip, f) = first_trip(&log).expect("a trip");
    assert_eq!(f, Fault::LogFailure);
    assert_safe_from(
        &log,
        &drivers::BusMap::new(cfg.bus).unwrap(),
        t_trip,
        20 * MS,
        3,
    );
    assert!(sim.gateway().faults().contains(Fault::LogFailure));
    assert_eq!(sim.gateway().log_state(), Some(LogState::LowSpace));
    // An operator reset: the log is still down, so the fault comes straight back.
    let t = sim.now_ns();
    sim.gateway_mut()
        .request_mode(t, drivers::link::ModeRequest::Reset);
    sim.run_for(1.0, &mut log.sink());
    assert_eq!(sim.gateway().mode(), Mode::Faulted);
    assert!(sim.gateway().faults().contains(Fault::LogFailure));
    assert!(sim.gateway().u_sent().iter().all(|u| *u == 0.0));
}

#[test]
fn the_guard_reads_statvfs_and_a_run_does_not_start_a_log_below_the_minimum() {
    let dir = std::env::temp_dir();
    let mut g = LogGuard::statvfs(&dir, 1);
    let free = (g.free_bytes)().expect("statvfs of the temp dir");
    assert!(free > 0);
    let mut o = opts("refused");
    o.path = dir.join(format!("gw-guard-{}.mcap", std::process::id()));
    let e = LogWriter::create_guarded(o.clone(), free.saturating_mul(4) + (1 << 40))
        .unwrap_err()
        .to_string();
    assert!(e.contains("logging.min_free_mb"), "{e}");
    assert!(!o.path.exists(), "no file created");
    // With room, it starts.
    let w = LogWriter::create_guarded(o.clone(), 1 << 20).unwrap();
    assert_eq!(w.sink().state(), LogState::Ok);
    w.finish(Vec::new()).unwrap();
    std::fs::remove_file(&o.path).unwrap();
}
