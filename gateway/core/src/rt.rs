//! The real-time shell: one tokio task on one thread drives the core from the CAN transport,
//! the supervisory link and a 50 Hz interval, hands the core's frames and datagrams to the
//! sockets and its records to the MCAP writer's queue, and on shutdown puts the safe state
//! on the bus.
//!
//! Everything the loop touches is preallocated: the core's [`Outputs`], the transports'
//! buffers, the log queue, the latency histograms. A tick never waits on a socket or the disk:
//! sends are `try_send`, log records a `try_send` into a bounded queue (and the same for the
//! live view's queue, [`crate::live`]); a full queue is a counted drop.
//!
//! The 50 Hz interval is a [`Ticker`]: a Linux `timerfd` on `CLOCK_MONOTONIC` with an absolute
//! periodic deadline, registered with tokio's reactor. Not `tokio::time::interval`: tokio's
//! timer wheel has 1 ms resolution, so its ticks fire up to a millisecond late by design (the
//! rt_shell test measured 1.99 ms p99 jitter with it; the timerfd gives tens of µs). Missed
//! ticks are handled as `MissedTickBehavior::Skip` would: a loop that fell behind does not
//! fire a burst of catch-up ticks (each would command the valves on stale timing), the next
//! tick stays on the original 20 ms grid, and the number of ticks skipped (the timerfd's
//! expiration count minus one) is reported to the core ([`Gateway::handle_missed_ticks`]),
//! whose supervisor decides when overruns trip `loop_overrun`.
//!
//! [`crate::clock::set_realtime_priority`] and [`crate::clock::lock_memory`] are the optional `SCHED_FIFO` + `mlockall`
//! of the loop thread; both fail with a message saying what to grant when not permitted.

use std::future::Future;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::time::Duration;

use tokio::io::unix::AsyncFd;
use tokio::time::Instant;

use crate::core::Gateway;
use crate::error::GatewayError;
use crate::link::LinkEndpoint;
use crate::live::LiveSink;
use crate::logging::LogSink;
use crate::outputs::Outputs;
use crate::persist::StatePersister;
use crate::record::{CanRecord, Record};
use crate::safety::FaultSet;
use crate::transport::{BusCondition, RxEvent, Transport};

/// Bins of a [`Histogram`]: 1 µs each up to 50 ms.
pub const HISTOGRAM_BINS: usize = 50_000;

/// A fixed-size latency histogram with 1 µs bins (allocated once).
#[derive(Clone)]
pub struct Histogram {
    bins: Box<[u32; HISTOGRAM_BINS]>,
    overflow: u64,
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

impl core::fmt::Debug for Histogram {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("Histogram")
            .field("count", &self.count)
            .field("p50_us", &self.percentile_us(0.5))
            .field("p99_us", &self.percentile_us(0.99))
            .field("max_us", &(self.max_ns as f64 * 1e-3))
            .finish()
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    /// An empty histogram.
    #[must_use]
    pub fn new() -> Self {
        Self {
            bins: vec![0u32; HISTOGRAM_BINS]
                .into_boxed_slice()
                .try_into()
                .unwrap_or_else(|_| unreachable!("length is HISTOGRAM_BINS")),
            overflow: 0,
            count: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }

    /// Adds one sample.
    pub fn record(&mut self, ns: u64) {
        let us = (ns / 1000) as usize;
        match self.bins.get_mut(us) {
            Some(b) => *b = b.saturating_add(1),
            None => self.overflow += 1,
        }
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += u128::from(ns);
    }

    /// Samples so far.
    #[must_use]
    pub const fn count(&self) -> u64 {
        self.count
    }

    /// Largest sample, µs.
    #[must_use]
    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 * 1e-3
    }

    /// Mean, µs.
    #[must_use]
    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        self.sum_ns as f64 / self.count as f64 * 1e-3
    }

    /// The `p` quantile (0..=1), µs, to the upper edge of its 1 µs bin; NaN when empty; the
    /// maximum when it falls in the overflow (> 50 ms).
    #[must_use]
    pub fn percentile_us(&self, p: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let rank = ((self.count as f64 * p).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (i, b) in self.bins.iter().enumerate() {
            seen += u64::from(*b);
            if seen >= rank {
                return (i + 1) as f64;
            }
        }
        self.max_us()
    }
}

/// `CLOCK_MONOTONIC` now, ns (the clock `std::time::Instant` and the timerfd use).
#[must_use]
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64).saturating_mul(1_000_000_000) + ts.tv_nsec as u64
}

/// A periodic timer on a `timerfd` (see the module docs for why not `tokio::time::interval`).
#[derive(Debug)]
pub struct Ticker {
    fd: AsyncFd<OwnedFd>,
    start_ns: u64,
    period_ns: u64,
    expirations: u64,
}

/// One tick of a [`Ticker`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickInfo {
    /// When this tick was due, `CLOCK_MONOTONIC` ns.
    pub scheduled_ns: u64,
    /// When the loop woke for it.
    pub woke_ns: u64,
    /// Ticks that passed unserved since the previous one (0 when on time).
    pub missed: u64,
}

impl Ticker {
    /// Ticks every `period_ns`, the first one `period_ns` from now. Must be called inside a
    /// tokio runtime with I/O enabled.
    ///
    /// # Errors
    /// The OS error of `timerfd_create` / `timerfd_settime`.
    pub fn new(period_ns: u64) -> io::Result<Self> {
        // SAFETY: plain syscall; the result is checked.
        let raw = unsafe {
            libc::timerfd_create(
                libc::CLOCK_MONOTONIC,
                libc::TFD_NONBLOCK | libc::TFD_CLOEXEC,
            )
        };
        if raw < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `raw` is a fresh descriptor we own.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let start_ns = monotonic_ns() + period_ns;
        let ts = |ns: u64| libc::timespec {
            tv_sec: (ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (ns % 1_000_000_000) as libc::c_long,
        };
        let spec = libc::itimerspec {
            it_interval: ts(period_ns),
            it_value: ts(start_ns),
        };
        // SAFETY: `fd` is a timerfd; `spec` is valid; the old value is not requested.
        let rc = unsafe {
            libc::timerfd_settime(
                fd.as_raw_fd(),
                libc::TFD_TIMER_ABSTIME,
                &spec,
                std::ptr::null_mut(),
            )
        };
        if rc != 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `fd` is an open timerfd owned by the AsyncFd for its whole life; OwnedFd
        // always returns that same descriptor.
        let fd = unsafe { AsyncFd::register_with_interest(fd, tokio::io::Interest::READABLE)? };
        Ok(Self {
            fd,
            start_ns,
            period_ns,
            expirations: 0,
        })
    }

    /// Waits for the next tick. Cancel-safe (an expiration not yet read stays in the fd).
    ///
    /// # Errors
    /// The OS error of reading the timerfd.
    pub async fn tick(&mut self) -> io::Result<TickInfo> {
        loop {
            let mut guard = self.fd.readable().await?;
            let mut buf = [0u8; 8];
            let r = guard.try_io(|fd| {
                // SAFETY: reading 8 bytes into an 8-byte buffer from our timerfd.
                let n = unsafe { libc::read(fd.as_raw_fd(), buf.as_mut_ptr().cast(), 8) };
                if n == 8 {
                    Ok(())
                } else {
                    Err(io::Error::last_os_error())
                }
            });
            match r {
                Ok(Ok(())) => {
                    let n = u64::from_ne_bytes(buf).max(1);
                    self.expirations += n;
                    return Ok(TickInfo {
                        scheduled_ns: self.start_ns + (self.expirations - 1) * self.period_ns,
                        woke_ns: monotonic_ns(),
                        missed: n - 1,
                    });
                }
                Ok(Err(e)) if e.kind() == io::ErrorKind::Interrupted => {}
                Ok(Err(e)) => return Err(e),
                Err(_would_block) => {}
            }
        }
    }
}

/// What the shell measured and counted.
#[derive(Debug, Clone, Default)]
pub struct RtStats {
    /// Interval wake-up minus the tick's scheduled instant.
    pub jitter: Histogram,
    /// Interval wake-up to the tick's last frame handed to the transport.
    pub tick_to_tx: Histogram,
    /// The tick's scheduled instant to its last frame handed to the transport: jitter plus
    /// the tick's work, i.e. how late the valves get the command against the 20 ms grid.
    pub deadline_to_tx: Histogram,
    /// A frame's receive timestamp (kernel, or in-process send time) to the end of
    /// `handle_can` for it.
    pub rx_to_handled: Histogram,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks the interval skipped (reported to the core).
    pub missed_ticks: u64,
    /// Frames the transport would not take.
    pub tx_dropped: u64,
    /// Log records the queue would not take.
    pub log_dropped: u64,
    /// Records the live view's queue would not take.
    pub live_dropped: u64,
    /// Telemetry datagrams the link socket would not take.
    pub telemetry_dropped: u64,
    /// Receive errors of the CAN transport.
    pub rx_errors: u64,
    /// Safe-state frames sent at shutdown.
    pub shutdown_frames: u32,
}

impl RtStats {
    /// The shell's rows of the log's `summary` metadata.
    #[must_use]
    pub fn summary_rows(&self) -> [(&'static str, String); 3] {
        [
            (
                "jitter_us_p99",
                format!("{:.0}", self.jitter.percentile_us(0.99)),
            ),
            (
                "tick_to_tx_us_p99",
                format!("{:.0}", self.tick_to_tx.percentile_us(0.99)),
            ),
            ("missed_ticks", self.missed_ticks.to_string()),
        ]
    }
}

/// The shell's I/O.
#[derive(Debug)]
pub struct RtIo {
    /// The CAN transport (bus 0).
    pub transport: Transport,
    /// The supervisory link, if enabled.
    pub link: Option<LinkEndpoint>,
    /// The MCAP log queue, if logging.
    pub log: Option<LogSink>,
    /// The live view's queue, if serving one ([`crate::live`]).
    pub live: Option<LiveSink>,
    /// The safety state file's writer ([`crate::persist`]), if persisting: every change of
    /// the core's latched faults is handed to it; a failed write trips `state_file`.
    pub state: Option<StatePersister>,
    /// The stderr journal of `/safety` events ([`crate::journal`]), if one is kept.
    pub journal: Option<crate::journal::Journal>,
}

/// What the loop last handed to the state persister.
#[derive(Debug)]
struct StateSync {
    persisted: FaultSet,
    failure_reported: bool,
}

/// Hands a changed latched set ([`Gateway::persistent_faults`]) to the persister (no disk
/// access here), and trips `state_file` in the core once when a write has failed.
fn sync_state(
    gw: &mut Gateway,
    io: &mut RtIo,
    out: &mut Outputs,
    stats: &mut RtStats,
    s: &mut StateSync,
) {
    let Some(p) = io.state.as_ref() else {
        return;
    };
    if p.failed() {
        if !s.failure_reported {
            s.failure_reported = true;
            let now_ns = gw.clock().now_ns();
            gw.state_file_failed(now_ns, out);
            drain(out, io, stats);
        }
    } else {
        s.failure_reported = false;
    }
    let f = gw.persistent_faults();
    if f != s.persisted {
        s.persisted = f;
        if let Some(p) = io.state.as_ref() {
            p.update(f);
        }
    }
}

/// Why [`run`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// The shutdown future completed (SIGINT, SIGTERM, a test).
    Shutdown,
    /// The in-process peer went away.
    PeerGone,
}

/// Sends what the core produced and queues its records (the core logs its own frames as
/// `CanTx` records, so the frames are not logged again here).
fn drain(out: &mut Outputs, io: &mut RtIo, stats: &mut RtStats) {
    for f in &out.frames {
        if !io.transport.send(&f.frame) {
            stats.tx_dropped += 1;
        }
    }
    if !out.frames.is_empty() {
        io.transport.flush();
    }
    if let Some(link) = io.link.as_mut() {
        for d in &out.datagrams {
            if !link.send(d.bytes()) {
                stats.telemetry_dropped += 1;
            }
        }
    }
    if let Some(log) = &io.log {
        for r in &out.records {
            if !log.log(r) {
                stats.log_dropped += 1;
            }
        }
    }
    if let Some(live) = &io.live {
        for r in &out.records {
            if !live.offer(r) {
                stats.live_dropped += 1;
            }
        }
    }
    if let Some(j) = &io.journal {
        for r in &out.records {
            if let Record::Safety(s) = r {
                j.offer(s);
            }
        }
    }
    out.clear();
}

fn on_condition(gw: &mut Gateway, now_ns: u64, c: BusCondition, out: &mut Outputs) {
    if let Some(e) = c.bus_event() {
        gw.handle_bus_event(now_ns, 0, e, out);
    }
}

/// Most frames handled between a tick's wake-up and its computation.
const MAX_FRAMES_BEFORE_TICK: usize = 256;

/// Polls `f` once: its output if it is ready now, `None` otherwise (the future is dropped,
/// which every receive here tolerates: they are cancel-safe).
async fn poll_once<F: Future>(f: F) -> Option<F::Output> {
    let mut f = std::pin::pin!(f);
    std::future::poll_fn(|cx| match f.as_mut().poll(cx) {
        std::task::Poll::Ready(v) => std::task::Poll::Ready(Some(v)),
        std::task::Poll::Pending => std::task::Poll::Ready(None),
    })
    .await
}

/// Receive-side state of the loop.
#[derive(Debug, Default)]
struct RxState {
    /// After a receive error, reads pause until then (no spinning on a dead interface).
    backoff_until: Option<Instant>,
    /// The interface-down condition was reported to the core (once per outage).
    reported_down: bool,
}

/// One event from the CAN transport into the core.
fn on_rx(
    gw: &mut Gateway,
    io: &mut RtIo,
    out: &mut Outputs,
    stats: &mut RtStats,
    ev: io::Result<Option<RxEvent>>,
    rx: &mut RxState,
) -> Option<Exit> {
    let now_ns = gw.clock().now_ns();
    match ev {
        Ok(Some(RxEvent::Frame {
            frame,
            kernel_ts_ns,
        })) => {
            // The kernel's stamp is CLOCK_REALTIME: converted with the live offset (see
            // `Clock::mono_from_unix`), then the handling time read after it, so a frame is
            // never stamped later than it is handled.
            let ts = kernel_ts_ns.map(|t| gw.clock().mono_from_unix(t));
            let now_ns = gw.clock().now_ns().max(now_ns);
            gw.handle_can(now_ns, 0, &frame, ts, out);
            if let Some(t) = kernel_ts_ns {
                let done = gw.clock().unix_now_ns();
                stats.rx_to_handled.record(done.saturating_sub(t));
            }
            if rx.reported_down {
                // A frame came through: the interface is back and the bus usable (a virtual
                // or USB interface has no controller state to say so). The latch stays until
                // the operator resets; the reset is no longer refused for a dead bus.
                tracing::info!(bus = io.transport.name(), "CAN interface back");
                on_condition(gw, now_ns, BusCondition::ErrorActive, out);
            }
            rx.reported_down = false;
        }
        Ok(Some(RxEvent::ErrorFrame { conditions, .. })) => {
            for c in conditions.iter() {
                on_condition(gw, now_ns, c, out);
            }
        }
        Ok(Some(RxEvent::Netlink(c))) => on_condition(gw, now_ns, c, out),
        Ok(Some(RxEvent::Unsupported)) => {}
        Ok(None) => return Some(Exit::PeerGone),
        Err(e) => {
            stats.rx_errors += 1;
            // ENETDOWN and friends: the interface is gone; the core latches it as a bus-off
            // once, and the loop keeps ticking (the safe state goes out as soon as the
            // interface is back) without spinning on the error.
            if !rx.reported_down {
                tracing::warn!(bus = io.transport.name(), error = %e, "CAN receive failed");
                on_condition(gw, now_ns, BusCondition::Down, out);
                rx.reported_down = true;
            }
            rx.backoff_until = Some(Instant::now() + Duration::from_millis(10));
        }
    }
    None
}

/// Runs the loop until `shutdown` completes (or an in-process peer disappears), then sends
/// the safe-state frames. `period_ns` is the control period (`GatewayConfig::period_ns`), `out`
/// the core's preallocated outputs. Must run inside a tokio
/// runtime with time and I/O enabled; meant for a current-thread runtime on a thread of its
/// own.
///
/// # Errors
/// None in the loop itself (every failure is counted); reserved for the shell's start-up.
pub async fn run(
    gw: &mut Gateway,
    period_ns: u64,
    io: &mut RtIo,
    out: &mut Outputs,
    stats: &mut RtStats,
    shutdown: impl Future<Output = ()>,
) -> Result<Exit, GatewayError> {
    let mut ticker = Ticker::new(period_ns).map_err(|e| crate::error::context("timerfd", e))?;
    let mut rx = RxState::default();
    let mut state = StateSync {
        persisted: gw.persistent_faults(),
        failure_reported: false,
    };
    tokio::pin!(shutdown);

    let exit = 'outer: loop {
        let rx_ready = rx.backoff_until.is_none_or(|t| Instant::now() >= t);
        tokio::select! {
            biased;
            () = &mut shutdown => break Exit::Shutdown,
            t = ticker.tick() => {
                let Ok(t) = t else {
                    // A timerfd read cannot fail short of a kernel bug; stop rather than tick
                    // blind, and leave the safe state below.
                    tracing::error!("timerfd read failed: stopping the loop");
                    break Exit::Shutdown;
                };
                stats.jitter.record(t.woke_ns.saturating_sub(t.scheduled_ns));
                // Frames that arrived while the loop was away (late wake-up, a slow CPU) are
                // handled before the tick, so it never judges sensor liveness on a backlog
                // still in the socket. Bounded: a flood cannot hold the tick back.
                if rx.backoff_until.is_none() {
                    for _ in 0..MAX_FRAMES_BEFORE_TICK {
                        let Some(ev) = poll_once(io.transport.recv()).await else { break };
                        if let Some(exit) = on_rx(gw, io, out, stats, ev, &mut rx) {
                            break 'outer exit;
                        }
                    }
                }
                let now_ns = gw.clock().now_ns();
                // A stopped log (write error, free-space guard) is a fault the core latches
                // (`log_failure`): an atomic load, no allocation.
                if let Some(log) = &io.log {
                    let s = log.state();
                    if s != crate::logging::LogState::Ok {
                        gw.log_stopped(now_ns, s, out);
                    }
                }
                if t.missed > 0 {
                    let m = u32::try_from(t.missed).unwrap_or(u32::MAX);
                    stats.missed_ticks += t.missed;
                    gw.handle_missed_ticks(now_ns, m, out);
                }
                gw.tick(now_ns, out);
                stats.ticks += 1;
                // Frames first, so the valves get this tick's command before anything else.
                let n_frames = out.frames.len();
                for f in &out.frames {
                    if !io.transport.send(&f.frame) {
                        stats.tx_dropped += 1;
                    }
                }
                io.transport.flush();
                // The interface went down under a send: the receive side may never see the
                // error (the kernel reports it once, to the first call).
                if io.transport.take_interface_down() && !rx.reported_down {
                    tracing::warn!(bus = io.transport.name(), "CAN send failed: interface down");
                    on_condition(gw, now_ns, BusCondition::Down, out);
                    rx.reported_down = true;
                }
                if n_frames > 0 {
                    let sent = monotonic_ns();
                    stats.tick_to_tx.record(sent.saturating_sub(t.woke_ns));
                    stats.deadline_to_tx.record(sent.saturating_sub(t.scheduled_ns));
                }
                gw.after_send();
                out.frames.clear();
                drain(out, io, stats);
            }
            ev = io.transport.recv(), if rx_ready => {
                if let Some(exit) = on_rx(gw, io, out, stats, ev, &mut rx) {
                    break exit;
                }
                drain(out, io, stats);
            }
            () = async {
                match rx.backoff_until {
                    Some(t) => tokio::time::sleep_until(t).await,
                    None => std::future::pending().await,
                }
            } => {
                rx.backoff_until = None;
            }
            accepted = async {
                match io.link.as_mut() {
                    Some(link) => {
                        let d = link.recv().await;
                        let now_ns = gw.clock().now_ns();
                        gw.handle_link(now_ns, d, out).is_accepted()
                    }
                    None => std::future::pending().await,
                }
            } => {
                if accepted && let Some(link) = io.link.as_mut() {
                    link.accepted_last();
                }
                drain(out, io, stats);
            }
        }
        sync_state(gw, io, out, stats, &mut state);
    };
    stats.shutdown_frames = send_safe_state(gw, io).await;
    // What the core latched up to the end (the shell finishes the file: `clean` on an orderly
    // exit).
    sync_state(gw, io, out, stats, &mut state);
    if let Some(log) = &io.log {
        stats.log_dropped = stats.log_dropped.max(log.dropped());
    }
    Ok(exit)
}

/// Puts the safe state on the bus: every section Block, TSC1 released. Retries a frame the
/// transport does not take for up to 100 ms (a full queue drains at bus speed). Returns the
/// frames sent.
pub async fn send_safe_state(gw: &mut Gateway, io: &mut RtIo) -> u32 {
    let Some(frames) = gw.safe_state_frames() else {
        tracing::warn!(
            "our J1939 address is not held: no safe state sent at exit (the valve drivers' \
             command time-out blocks the sections)"
        );
        return 0;
    };
    let now_ns = gw.clock().now_ns();
    let deadline = Instant::now() + Duration::from_millis(100);
    let mut sent = 0;
    for f in &frames {
        loop {
            if io.transport.send(f) {
                sent += 1;
                if let Some(log) = &io.log {
                    log.log(&Record::CanTx(CanRecord {
                        t_ns: now_ns,
                        kernel_ts_ns: None,
                        bus: 0,
                        frame: *f,
                    }));
                }
                break;
            }
            if Instant::now() >= deadline {
                tracing::error!(frame = ?f, "safe-state frame could not be sent; the valve driver's command timeout must stop the machine");
                break;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }
    io.transport.flush();
    sent
}

/// A future that completes at SIGINT or SIGTERM.
///
/// # Errors
/// The signal handlers could not be installed.
pub fn shutdown_signal() -> Result<impl Future<Output = ()>, GatewayError> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut int = signal(SignalKind::interrupt())?;
    let mut term = signal(SignalKind::terminate())?;
    Ok(async move {
        tokio::select! {
            _ = int.recv() => tracing::info!("SIGINT: stopping"),
            _ = term.recv() => tracing::info!("SIGTERM: stopping"),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles() {
        let mut h = Histogram::new();
        assert!(h.percentile_us(0.5).is_nan());
        for us in 1..=100u64 {
            h.record(us * 1000 + 500);
        }
        assert_eq!(h.count(), 100);
        assert_eq!(h.percentile_us(0.5), 51.0);
        assert_eq!(h.percentile_us(0.99), 100.0);
        assert_eq!(h.percentile_us(1.0), 101.0);
        h.record(80_000_000);
        assert_eq!(h.percentile_us(1.0), 80_000.0);
        assert!((h.max_us() - 80_000.0).abs() < 1e-9);
    }
}
