//! The MCAP writer thread, fed by a bounded queue of the core's `Copy` records.
//!
//! The producer side, [`LogSink::log`], is a `try_send` into a preallocated queue: it never
//! blocks and never allocates; a full queue drops the record and counts it. The thread owns
//! the file: it encodes each record as JSON, writes it to its channel, and closes the current
//! chunk at least every `chunk_period_ms` of wall time (and whenever it passes
//! [`CHUNK_SIZE_BYTES`]), then flushes and `fdatasync`s, so a crash or a power cut loses at
//! most that period. [`LogWriter::finish`] writes the summary section, which makes the file
//! indexed; a killed process leaves a file without one that linear readers (the mcap CLI's
//! `cat`, [`super::reader`], Foxglove after `mcap recover`) read up to the last closed chunk.
//!
//! # When the disk fills (issue 13 finding 6)
//! The writer's health is shared with the shell ([`LogSink::state`], [`LogState`]): a write
//! error (ENOSPC, EIO) marks it [`LogState::WriteFailed`]; the free-space guard
//! ([`LogGuard`], `logging.min_free_mb`, checked with `statvfs` every
//! [`SPACE_CHECK_RECORDS`] records and at every chunk close) marks it
//! [`LogState::LowSpace`] *before* the disk is full (with [`GUARD_MARGIN_BYTES`] for what is
//! still buffered), writes only the `/safety` records of the next [`STOP_GRACE`] (longer until the core's
//! trip record is in, at most [`STOP_GRACE_MAX`]), a `log_stopped` metadata
//! record, and the summary section, so the file stays complete and indexed. The shell reports
//! either state to the core, which latches `log_failure` (see the safety module).
//!
//! # Rotation (`[logging] max_file_mb`, `max_file_s`)
//! A file-backed log ([`LogWriter::create_rotating`]) moves on to a new file at the first
//! chunk close after the file passes [`Rotation::max_file_bytes`] on the disk or has been open
//! [`Rotation::max_file_s`]: the old file gets a `log_continues` metadata record (the next
//! file's name) and its summary section; the new one, named by its own start time, starts with
//! the header, every schema and channel, the start metadata again (config, build, run,
//! model) and a `log_part` record (its number, the previous file, the mode and the latched
//! faults at its start), so each file reads on its own. The end-of-run metadata (`summary`)
//! is in the last file.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mcap::records::{MessageHeader, Metadata};

use super::schema;
use super::topic::{self, Topic};
use crate::config::Compression;
use crate::error::GatewayError;
use crate::record::Record;

/// A chunk is also closed when its uncompressed size passes this.
pub const CHUNK_SIZE_BYTES: u64 = 4 << 20;

/// Profile string of the MCAP header (none of the registered profiles applies).
pub const PROFILE: &str = "";

/// Library string of the MCAP header; [`super::reader`] recognises our files by it.
pub const LIBRARY_PREFIX: &str = "excavator-nmpc-gateway";

/// The free-space guard checks every this many records (and at every chunk close).
pub const SPACE_CHECK_RECORDS: u32 = 256;

/// What the writer may still put on the disk after a free-space check: the open chunk (closed
/// when it passes [`CHUNK_SIZE_BYTES`]), the file's write buffer and the summary section. The
/// guard stops when less than `min_free_bytes` plus this is free, so the minimum is really
/// left free.
pub const GUARD_MARGIN_BYTES: u64 = CHUNK_SIZE_BYTES + (1 << 20);

/// After the guard fires, `/safety` records (only) are still written for this long (so the
/// core's trip record reaches the file), then the file is closed.
pub const STOP_GRACE: Duration = Duration::from_millis(200);

/// … or longer, until a `/safety` record with `log_failure` latched has been written, but no
/// longer than this: a stalled host (User-Mode Linux under load stalls for 100-200 ms) can
/// deliver the core's trip record after [`STOP_GRACE`], and the log must still say why it
/// stopped.
pub const STOP_GRACE_MAX: Duration = Duration::from_secs(2);

/// Health of the writer, shared with the producers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum LogState {
    /// Writing.
    Ok = 0,
    /// A write failed (disk full, I/O error): nothing more is written; the file is readable
    /// up to its last closed chunk.
    WriteFailed = 1,
    /// The free-space guard stopped logging before the disk filled; the file was closed
    /// cleanly (summary section written).
    LowSpace = 2,
}

impl LogState {
    const fn from_u8(v: u8) -> Self {
        match v {
            0 => Self::Ok,
            1 => Self::WriteFailed,
            _ => Self::LowSpace,
        }
    }

    /// The code in the `log_failure` trip record's `value` (1 write failed, 2 low space).
    #[must_use]
    pub fn code(self) -> f64 {
        f64::from(self as u8)
    }

    /// snake_case name.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::WriteFailed => "write_failed",
            Self::LowSpace => "low_space",
        }
    }
}

/// What the MCAP writer writes to: a file ([`LogWriter::create`]) or, in tests, any
/// `Write + Seek` (e.g. a sink that fails with ENOSPC after N bytes). `flush` must mean
/// "durable" for a file.
pub trait LogTarget: Write + Seek + Send {}
impl<T: Write + Seek + Send> LogTarget for T {}

/// Free bytes on the target's filesystem, `None` if unknown.
pub type FreeSpace = Box<dyn FnMut() -> Option<u64> + Send>;

/// The free-space guard: logging stops cleanly when fewer than `min_free_bytes` are free.
pub struct LogGuard {
    /// 0: no guard.
    pub min_free_bytes: u64,
    /// The probe.
    pub free_bytes: FreeSpace,
}

impl core::fmt::Debug for LogGuard {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LogGuard")
            .field("min_free_bytes", &self.min_free_bytes)
            .finish_non_exhaustive()
    }
}

impl LogGuard {
    /// No guard.
    #[must_use]
    pub fn none() -> Self {
        Self {
            min_free_bytes: 0,
            free_bytes: Box::new(|| None),
        }
    }

    /// `statvfs` of `dir` (blocks available to unprivileged users × fragment size).
    #[must_use]
    pub fn statvfs(dir: &Path, min_free_bytes: u64) -> Self {
        let c = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()).ok();
        Self {
            min_free_bytes,
            free_bytes: Box::new(move || {
                let c = c.as_ref()?;
                // SAFETY: `statvfs` is plain old data; all-zero is a valid value.
                let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
                // SAFETY: `c` is a NUL-terminated path; `st` is a valid out-parameter.
                let rc = unsafe { libc::statvfs(c.as_ptr(), &raw mut st) };
                #[allow(
                    clippy::useless_conversion,
                    reason = "fsblkcnt_t and c_ulong are 32-bit on some targets"
                )]
                let free = u64::from(st.f_bavail).saturating_mul(u64::from(st.f_frsize));
                (rc == 0).then_some(free)
            }),
        }
    }
}

/// What to write where.
#[derive(Debug, Clone)]
pub struct LogOptions {
    /// The file to create (parent directories are created).
    pub path: PathBuf,
    /// Chunk compression.
    pub compression: Compression,
    /// A chunk is closed at least this often, ms (1..=1000).
    pub chunk_period_ms: u32,
    /// Records the queue holds.
    pub queue_records: usize,
    /// Bus names by bus index, for `/can/<name>/…`.
    pub bus_names: Vec<String>,
    /// Added to every record's monotonic `t_ns` to give the MCAP `log_time` in UNIX ns, so
    /// Foxglove shows wall-clock time ([`crate::clock::Clock::unix_ns`] of 0).
    pub unix_offset_ns: u64,
    /// Metadata records written at the start (name → key/value map): config text, model
    /// hash, version, git commit, command line.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
}

/// When a log moves on to a new file (0: never by that measure).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rotation {
    /// At the first chunk close after the file is this large on the disk, bytes.
    pub max_file_bytes: u64,
    /// At the first chunk close after the file has been open this long, s.
    pub max_file_s: u64,
}

impl Rotation {
    /// No rotation: one file per run.
    pub const NONE: Self = Self {
        max_file_bytes: 0,
        max_file_s: 0,
    };

    const fn is_none(self) -> bool {
        self.max_file_bytes == 0 && self.max_file_s == 0
    }
}

/// The name of the file after `prev`: the same prefix with the current UTC stamp when `prev`
/// ends in one (`gateway-20260101T000000Z.mcap` → `gateway-<now>.mcap`), else `prev`'s stem
/// with `-<part>`; `-2`, `-3`… added while the name is taken.
#[must_use]
pub fn next_file_path(prev: &Path, part: u32) -> PathBuf {
    let dir = prev.parent().unwrap_or_else(|| Path::new("."));
    let stem = prev
        .file_stem()
        .map_or_else(String::new, |s| s.to_string_lossy().into_owned());
    // A stamp is 16 characters, `yyyymmddThhmmssZ`, after a dash; a suffix `-N` may follow it.
    let base = stem
        .rsplit_once('-')
        .filter(|(_, n)| !n.is_empty() && n.len() < 4 && n.bytes().all(|b| b.is_ascii_digit()))
        .map_or(stem.as_str(), |(b, _)| b);
    let is_stamp = |s: &str| s.len() == 16 && &s[8..9] == "T" && s.ends_with('Z');
    let stem = match base.rsplit_once('-') {
        Some((prefix, stamp)) if is_stamp(stamp) => {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_secs());
            format!("{prefix}-{}", super::utc_stamp(secs))
        }
        _ => format!("{base}-{part:03}"),
    };
    let mut p = dir.join(format!("{stem}.mcap"));
    let mut n = 2;
    while p.exists() {
        p = dir.join(format!("{stem}-{n}.mcap"));
        n += 1;
    }
    p
}

/// What a finished log holds.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LogSummary {
    /// The (first) file.
    pub path: PathBuf,
    /// Every file of the run in order, `path` first (more than one after a rotation).
    pub files: Vec<PathBuf>,
    /// Messages written per topic.
    pub messages: BTreeMap<String, u64>,
    /// Records dropped because the queue was full.
    pub dropped_queue_full: u64,
    /// Records not written because of a write error (after the first one).
    pub dropped_write_error: u64,
    /// Chunks closed by the period timer or the size limit.
    pub chunks: u64,
    /// Size of all the files, bytes.
    pub bytes: u64,
    /// The first write error, or why the free-space guard stopped logging, if either.
    pub error: Option<String>,
    /// How the writer ended.
    pub state: Option<LogState>,
    /// Records not written because the guard had closed the file.
    pub dropped_log_stopped: u64,
}

impl LogSummary {
    /// Total messages.
    #[must_use]
    pub fn total_messages(&self) -> u64 {
        self.messages.values().sum()
    }
}

// The record travels by value on purpose: the queue's slots are preallocated, so queueing
// never allocates (a Box per record would, on the real-time thread).
#[allow(clippy::large_enum_variant)]
enum Msg {
    Record(Record),
    Finish(Vec<(String, BTreeMap<String, String>)>),
}

/// The producer handle: cheap to clone, usable from the real-time thread.
#[derive(Clone)]
pub struct LogSink {
    tx: SyncSender<Msg>,
    dropped: Arc<AtomicU64>,
    state: Arc<AtomicU8>,
}

impl core::fmt::Debug for LogSink {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LogSink")
            .field("dropped", &self.dropped())
            .finish()
    }
}

impl LogSink {
    /// Queues a record without blocking or allocating; `false` if the queue was full (or
    /// the writer has stopped) and the record was dropped (counted).
    pub fn log(&self, r: &Record) -> bool {
        match self.tx.try_send(Msg::Record(*r)) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    /// Queues a record, waiting while the queue is full: for shells that are not real time
    /// (the lockstep simulation, replay), where a complete log matters more than latency.
    /// `false` if the writer has stopped.
    pub fn log_blocking(&self, r: &Record) -> bool {
        if self.tx.send(Msg::Record(*r)).is_ok() {
            true
        } else {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            false
        }
    }

    /// Records dropped so far.
    #[must_use]
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// The writer's health (an atomic load: fine on the real-time thread).
    #[must_use]
    pub fn state(&self) -> LogState {
        LogState::from_u8(self.state.load(Ordering::Acquire))
    }
}

/// The running writer.
pub struct LogWriter {
    sink: LogSink,
    thread: Option<JoinHandle<LogSummary>>,
    path: PathBuf,
}

impl core::fmt::Debug for LogWriter {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LogWriter")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

/// The file, with `flush` meaning "on disk": buffer out, then `fdatasync`.
struct DurableFile {
    inner: BufWriter<File>,
}

type Target = Box<dyn LogTarget>;

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write(buf)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()?;
        self.inner.get_ref().sync_data()
    }
}

impl Seek for DurableFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.inner.seek(pos)
    }
}

fn mcap_err(path: &Path, e: mcap::McapError) -> GatewayError {
    GatewayError::Io(io::Error::other(format!("MCAP {}: {e}", path.display())))
}

/// Channel ids of one file, by [`Topic`].
struct Channels {
    ids: BTreeMap<Topic, u16>,
    /// Topic by channel id, for the summary.
    topics: BTreeMap<u16, String>,
}

fn register(w: &mut mcap::Writer<Target>, buses: &[String]) -> mcap::McapResult<Channels> {
    let mut sid = BTreeMap::new();
    let mut ids = BTreeMap::new();
    let mut topics = BTreeMap::new();
    for t in Topic::all(buses.len()) {
        let name = t.schema_name();
        if !sid.contains_key(name) {
            let s = schema::schema(name).map_or_else(String::new, |v| v.to_string());
            sid.insert(name, w.add_schema(name, "jsonschema", s.as_bytes())?);
        }
        let Some(topic) = t.name(buses) else { continue };
        let id = w.add_channel(sid[name], &topic, "json", &BTreeMap::new())?;
        ids.insert(t, id);
        topics.insert(id, topic);
    }
    Ok(Channels { ids, topics })
}

/// The writer thread's state.
struct Worker {
    w: mcap::Writer<Target>,
    ch: Channels,
    buses: Vec<String>,
    compression: Compression,
    offset_ns: u64,
    seq: BTreeMap<u16, u32>,
    buf: String,
    summary: LogSummary,
    failed: bool,
    state: Arc<AtomicU8>,
    guard: LogGuard,
    since_check: u32,
    /// A `/safety` record with `log_failure` latched was written after the guard fired.
    trip_logged: bool,
    /// The guard fired at this instant; the file closes [`STOP_GRACE`] later.
    stopping: Option<(Instant, u64)>,
    /// The guard closed the file.
    closed: bool,
    /// Moving on to new files ([`Rotation`]); `None` for a target that is not a file.
    rotate: Option<Rotator>,
}

/// The rotation state of a file-backed writer.
struct Rotator {
    limits: Rotation,
    /// The current file was opened then.
    opened: Instant,
    /// Start metadata repeated at the top of every file.
    metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Files opened so far (1 before the first rotation).
    part: u32,
    /// The mode, from the last `mode_changed` record (`None`: none seen yet).
    mode: Option<crate::record::Mode>,
    /// The latched faults after the last `/safety` record.
    faults: u64,
}

/// Opens a log file as a durable write target.
fn open_file(path: &Path) -> io::Result<Target> {
    let file = File::create(path)?;
    Ok(Box::new(DurableFile {
        inner: BufWriter::with_capacity(256 << 10, file),
    }))
}

/// A writer on `target` with the header, every schema and channel, and `metadata`.
fn start_file(
    target: Target,
    compression: Compression,
    buses: &[String],
    metadata: &[(String, BTreeMap<String, String>)],
) -> mcap::McapResult<(mcap::Writer<Target>, Channels)> {
    let compression = match compression {
        Compression::Zstd => Some(mcap::Compression::Zstd),
        Compression::Lz4 => Some(mcap::Compression::Lz4),
        Compression::None => None,
    };
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .profile(PROFILE)
        .library(format!("{LIBRARY_PREFIX}/{}", env!("CARGO_PKG_VERSION")))
        .chunk_size(Some(CHUNK_SIZE_BYTES))
        // Compress in the writer thread itself: no worker threads competing with the
        // control loop for the two cores.
        .compression_threads(0)
        .create(target)?;
    let ch = register(&mut w, buses)?;
    for (name, metadata) in metadata {
        w.write_metadata(&Metadata {
            name: name.clone(),
            metadata: metadata.clone(),
        })?;
    }
    w.flush()?;
    Ok((w, ch))
}

impl Worker {
    fn encode(&mut self, r: &Record) -> Option<(u16, u64, u64)> {
        let t = r.t_ns();
        let (publish, bus) = match r {
            Record::CanRx(c) => (c.kernel_ts_ns.unwrap_or(t), Some(c.bus)),
            Record::CanTx(c) => (t, Some(c.bus)),
            Record::Bus(b) => (t, Some(b.bus)),
            _ => (t, None),
        };
        let name = bus
            .and_then(|b| self.buses.get(usize::from(b)))
            .map_or("unknown", String::as_str);
        let topic = topic::encode(&mut self.buf, r, name);
        let ch = *self.ch.ids.get(&topic)?;
        Some((
            ch,
            self.offset_ns.saturating_add(t),
            self.offset_ns.saturating_add(publish),
        ))
    }

    fn fail(&mut self, what: &str, e: &dyn core::fmt::Display) {
        if !self.failed {
            tracing::error!(path = %self.summary.path.display(), "MCAP {what} failed: {e}; logging stops, the gateway latches log_failure");
            self.summary.error = Some(format!("{what}: {e}"));
            self.failed = true;
            self.state
                .store(LogState::WriteFailed as u8, Ordering::Release);
        }
    }

    /// The free-space guard: below the minimum, start stopping.
    fn check_space(&mut self) {
        self.since_check = 0;
        if self.guard.min_free_bytes == 0 || self.failed || self.closed || self.stopping.is_some() {
            return;
        }
        if let Some(free) = (self.guard.free_bytes)()
            && free < self.guard.min_free_bytes.saturating_add(GUARD_MARGIN_BYTES)
        {
            tracing::error!(path = %self.summary.path.display(), free_bytes = free, min_free_bytes = self.guard.min_free_bytes, "free space below logging.min_free_mb: closing the MCAP log; the gateway latches log_failure");
            self.summary.error = Some(format!(
                "free space {free} bytes below logging.min_free_mb ({} bytes): log closed",
                self.guard.min_free_bytes
            ));
            self.state
                .store(LogState::LowSpace as u8, Ordering::Release);
            self.stopping = Some((Instant::now(), free));
        }
    }

    /// How long the file may still stay open after the guard fired at `since`: at least
    /// [`STOP_GRACE`], and until the trip record is in, at most [`STOP_GRACE_MAX`].
    fn stop_wait(&self, since: Instant) -> Duration {
        let grace = STOP_GRACE.saturating_sub(since.elapsed());
        if self.trip_logged {
            grace
        } else {
            STOP_GRACE_MAX.saturating_sub(since.elapsed())
        }
    }

    /// Closes the file cleanly once the grace period after the guard fired has passed (or at
    /// once with `now`): a `log_stopped` metadata record, then the summary section.
    fn close_if_due(&mut self, now: bool) {
        let Some((since, free)) = self.stopping else {
            return;
        };
        if self.closed || !(now || self.stop_wait(since).is_zero()) {
            return;
        }
        self.closed = true;
        if self.failed {
            return;
        }
        let mut m = BTreeMap::new();
        m.insert("reason".into(), "low_space".into());
        m.insert("free_bytes".into(), free.to_string());
        m.insert(
            "min_free_bytes".into(),
            self.guard.min_free_bytes.to_string(),
        );
        m.insert(
            "end_unix_ns".into(),
            crate::clock::unix_now_ns().to_string(),
        );
        if let Err(e) = self.w.write_metadata(&Metadata {
            name: "log_stopped".into(),
            metadata: m,
        }) {
            self.fail("metadata", &e);
            return;
        }
        if let Err(e) = self.w.finish() {
            self.fail("finish", &e);
        }
    }

    fn write(&mut self, r: &Record) {
        if self.closed {
            self.summary.dropped_log_stopped += 1;
            return;
        }
        if self.failed {
            self.summary.dropped_write_error += 1;
            return;
        }
        // While stopping, only `/safety` (the trip record): the queue may hold far more than
        // the margin left on the disk.
        if self.stopping.is_some() && !matches!(r, Record::Safety(_)) {
            self.summary.dropped_log_stopped += 1;
            return;
        }
        let Some((channel_id, log_time, publish_time)) = self.encode(r) else {
            // A bus index with no name: the shell's bus list and the core disagree.
            self.summary.dropped_write_error += 1;
            return;
        };
        let seq = self.seq.entry(channel_id).or_insert(0);
        *seq = seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: *seq,
            log_time,
            publish_time,
        };
        if let (Some(rot), Record::Safety(x)) = (self.rotate.as_mut(), r) {
            rot.faults = x.faults;
            if let crate::record::SafetyEvent::ModeChanged { to, .. } = x.event {
                rot.mode = Some(to);
            }
        }
        match self.w.write_to_known_channel(&header, self.buf.as_bytes()) {
            Ok(()) => {
                if let Record::Safety(x) = r
                    && self.stopping.is_some()
                    && x.faults & crate::fault::Fault::LogFailure.bit() != 0
                {
                    self.trip_logged = true;
                }
                let topic = self.ch.topics.get(&channel_id).cloned().unwrap_or_default();
                *self.summary.messages.entry(topic).or_insert(0) += 1;
            }
            Err(e) => self.fail("write", &e),
        }
        self.since_check += 1;
        if self.since_check >= SPACE_CHECK_RECORDS {
            self.check_space();
        }
    }

    fn close_chunk(&mut self) {
        if self.failed || self.closed {
            return;
        }
        match self.w.flush() {
            Ok(()) => self.summary.chunks += 1,
            Err(e) => self.fail("chunk flush", &e),
        }
        self.check_space();
        self.rotate_if_due();
    }

    /// At a chunk boundary: a new file when the current one is large or old enough.
    fn rotate_if_due(&mut self) {
        let Some(rot) = self.rotate.as_ref() else {
            return;
        };
        if self.failed || self.closed || self.stopping.is_some() {
            return;
        }
        let current = self.summary.files.last().cloned().unwrap_or_default();
        let by_size = rot.limits.max_file_bytes > 0
            && std::fs::metadata(&current).is_ok_and(|m| m.len() >= rot.limits.max_file_bytes);
        let by_time = rot.limits.max_file_s > 0
            && rot.opened.elapsed() >= Duration::from_secs(rot.limits.max_file_s);
        if !(by_size || by_time) {
            return;
        }
        let part = rot.part + 1;
        let next = next_file_path(&current, part);
        let name = |p: &Path| {
            p.file_name()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
        };
        let mut meta = rot.metadata.clone();
        let mut m = BTreeMap::new();
        m.insert("part".into(), part.to_string());
        m.insert("previous".into(), name(&current));
        m.insert(
            "start_unix_ns".into(),
            crate::clock::unix_now_ns().to_string(),
        );
        m.insert(
            "mode".into(),
            rot.mode.map_or("unknown", crate::record::Mode::name).into(),
        );
        m.insert(
            "faults".into(),
            crate::fault::fault_names(rot.faults).join(","),
        );
        m.insert(
            "reason".into(),
            if by_size { "size" } else { "time" }.into(),
        );
        meta.push(("log_part".into(), m));
        let opened = open_file(&next)
            .map_err(mcap::McapError::Io)
            .and_then(|t| start_file(t, self.compression, &self.buses, &meta));
        let (w, ch) = match opened {
            Ok(v) => v,
            Err(e) => {
                self.fail(&format!("rotation to {}", next.display()), &e);
                return;
            }
        };
        let mut cont = BTreeMap::new();
        cont.insert("next".into(), name(&next));
        cont.insert(
            "end_unix_ns".into(),
            crate::clock::unix_now_ns().to_string(),
        );
        let mut old = std::mem::replace(&mut self.w, w);
        self.ch = ch;
        self.seq.clear();
        let closed = old
            .write_metadata(&Metadata {
                name: "log_continues".into(),
                metadata: cont,
            })
            .and_then(|()| old.finish().map(drop))
            .map_err(|e| e.to_string())
            .and_then(|()| old.into_inner().flush().map_err(|e| e.to_string()));
        if let Err(e) = closed {
            // The old file ends at its last chunk; the new one goes on.
            tracing::error!(path = %current.display(), "closing the rotated MCAP log failed: {e}");
        }
        tracing::info!(path = %next.display(), part, "MCAP log rotated");
        self.summary.files.push(next);
        if let Some(rot) = self.rotate.as_mut() {
            rot.part = part;
            rot.opened = Instant::now();
        }
    }

    fn run(mut self, rx: mpsc::Receiver<Msg>, period: Duration) -> LogSummary {
        let mut open_since: Option<Instant> = None;
        let finish_meta = loop {
            let timeout = open_since.map_or(Duration::from_secs(3600), |t| {
                period.saturating_sub(t.elapsed())
            });
            let timeout = match self.stopping {
                Some((since, _)) if !self.closed => timeout.min(self.stop_wait(since)),
                _ => timeout,
            };
            self.close_if_due(false);
            match rx.recv_timeout(timeout) {
                Ok(Msg::Record(r)) => {
                    self.write(&r);
                    let since = *open_since.get_or_insert_with(Instant::now);
                    if since.elapsed() >= period {
                        self.close_chunk();
                        open_since = None;
                    }
                }
                Ok(Msg::Finish(meta)) => break meta,
                Err(RecvTimeoutError::Timeout) => {
                    if open_since.take().is_some() {
                        self.close_chunk();
                    }
                }
                Err(RecvTimeoutError::Disconnected) => break Vec::new(),
            }
        };
        // Drain what is still queued (the sink may outlive the Finish request briefly).
        while let Ok(Msg::Record(r)) = rx.try_recv() {
            self.write(&r);
        }
        self.close_if_due(true);
        if !self.failed && !self.closed {
            for (name, metadata) in finish_meta {
                if let Err(e) = self.w.write_metadata(&Metadata { name, metadata }) {
                    self.fail("metadata", &e);
                    break;
                }
            }
        }
        if !self.failed
            && !self.closed
            && let Err(e) = self.w.finish()
        {
            self.fail("finish", &e);
        }
        // Make the summary section durable too.
        let mut file = self.w.into_inner();
        if let Err(e) = file.flush()
            && self.summary.error.is_none()
        {
            self.summary.error = Some(format!("final flush: {e}"));
        }
        drop(file);
        if self.summary.files.is_empty() {
            self.summary.files.push(self.summary.path.clone());
        }
        self.summary.bytes = self
            .summary
            .files
            .iter()
            .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
            .sum();
        self.summary.state = Some(LogState::from_u8(self.state.load(Ordering::Acquire)));
        self.summary
    }
}

impl LogWriter {
    /// Creates the file, writes the header, schemas, channels and start metadata
    /// synchronously (so a bad path fails here, before the loop starts), then starts the
    /// thread.
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the file.
    pub fn create(opts: LogOptions) -> Result<Self, GatewayError> {
        Self::create_guarded(opts, 0)
    }

    /// As [`LogWriter::create`], with the free-space guard on the log's directory: refused
    /// at start with fewer than `min_free_bytes` free; during the run, logging stops cleanly
    /// below it ([`LogState::LowSpace`]).
    ///
    /// # Errors
    /// [`GatewayError::Io`] naming the file, or the free space below the minimum.
    pub fn create_guarded(opts: LogOptions, min_free_bytes: u64) -> Result<Self, GatewayError> {
        Self::create_rotating(opts, min_free_bytes, Rotation::NONE)
    }

    /// As [`LogWriter::create_guarded`], moving on to a new file by `rotation` (see the
    /// module docs, *Rotation*).
    ///
    /// # Errors
    /// As [`LogWriter::create_guarded`].
    pub fn create_rotating(
        opts: LogOptions,
        min_free_bytes: u64,
        rotation: Rotation,
    ) -> Result<Self, GatewayError> {
        let path = opts.path.clone();
        let io_err = |e: io::Error| crate::error::context(path.display(), e);
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or_else(|| Path::new("."));
        std::fs::create_dir_all(dir).map_err(io_err)?;
        let mut guard = LogGuard::statvfs(dir, min_free_bytes);
        if min_free_bytes > 0
            && let Some(free) = (guard.free_bytes)()
            && free < min_free_bytes
        {
            return Err(io_err(io::Error::other(format!(
                "only {} MB free in {}, below logging.min_free_mb ({} MB): not starting a log",
                free >> 20,
                dir.display(),
                min_free_bytes >> 20
            ))));
        }
        let target = open_file(&path).map_err(io_err)?;
        Self::start(opts, target, guard, rotation)
    }

    /// As [`LogWriter::create`], writing to `target` (the file named by `opts.path` is only
    /// used in the summary and messages) with the free-space `guard`; never rotates.
    ///
    /// # Errors
    /// [`GatewayError::Io`] if the header cannot be written.
    pub fn create_on(
        opts: LogOptions,
        target: Box<dyn LogTarget>,
        guard: LogGuard,
    ) -> Result<Self, GatewayError> {
        Self::start(opts, target, guard, Rotation::NONE)
    }

    fn start(
        opts: LogOptions,
        target: Target,
        guard: LogGuard,
        rotation: Rotation,
    ) -> Result<Self, GatewayError> {
        let path = opts.path.clone();
        let io_err = |e: io::Error| crate::error::context(path.display(), e);
        let (w, ch) = start_file(target, opts.compression, &opts.bus_names, &opts.metadata)
            .map_err(|e| mcap_err(&path, e))?;
        let (tx, rx) = mpsc::sync_channel(opts.queue_records.max(1));
        let state = Arc::new(AtomicU8::new(LogState::Ok as u8));
        let rotate = (!rotation.is_none()).then(|| Rotator {
            limits: rotation,
            opened: Instant::now(),
            metadata: opts.metadata.clone(),
            part: 1,
            mode: None,
            faults: 0,
        });
        let worker = Worker {
            w,
            ch,
            buses: opts.bus_names.clone(),
            compression: opts.compression,
            offset_ns: opts.unix_offset_ns,
            seq: BTreeMap::new(),
            buf: String::with_capacity(4096),
            summary: LogSummary {
                path: path.clone(),
                files: vec![path.clone()],
                ..LogSummary::default()
            },
            failed: false,
            state: state.clone(),
            guard,
            since_check: 0,
            stopping: None,
            trip_logged: false,
            closed: false,
            rotate,
        };
        let period = Duration::from_millis(u64::from(opts.chunk_period_ms.clamp(1, 1000)));
        let thread = std::thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || worker.run(rx, period))
            .map_err(io_err)?;
        Ok(Self {
            sink: LogSink {
                tx,
                dropped: Arc::new(AtomicU64::new(0)),
                state,
            },
            thread: Some(thread),
            path,
        })
    }

    /// A producer handle.
    #[must_use]
    pub fn sink(&self) -> LogSink {
        self.sink.clone()
    }

    /// The file.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes what is queued, then `metadata` (e.g. the counters at exit), the summary
    /// section, and closes the file. Blocks until the thread is done.
    ///
    /// # Errors
    /// [`GatewayError::Io`] if the thread panicked.
    pub fn finish(
        mut self,
        metadata: Vec<(String, BTreeMap<String, String>)>,
    ) -> Result<LogSummary, GatewayError> {
        let dropped = self.sink.dropped();
        let _ = self.sink.tx.send(Msg::Finish(metadata));
        let thread = self.thread.take();
        drop(self);
        let mut s = thread
            .map(JoinHandle::join)
            .transpose()
            .map_err(|_| GatewayError::Io(io::Error::other("MCAP writer thread panicked")))?
            .unwrap_or_default();
        s.dropped_queue_full = dropped;
        Ok(s)
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        // Without finish(): the sink's sender drops with self; the thread sees the queue
        // disconnect once every clone is gone and writes the summary then.
        if let Some(t) = self.thread.take() {
            let _ = self.sink.tx.send(Msg::Finish(Vec::new()));
            let _ = t.join();
        }
    }
}
