//! [`Clock`]: the one time source of the gateway. The core is driven by the timestamps the
//! shell passes in; it reads the clock only to measure how long the controller step took
//! (the budget check), to read the wall clock the supervisory link's stamps are judged
//! against, and to convert wall-clock receive stamps to monotonic time.
//!
//! Two time scales, never mixed up (issue 13 finding 5):
//! - monotonic (`CLOCK_MONOTONIC`, [`Clock::now_ns`]): every liveness, timeout, rate and
//!   period of the core; no wall-clock step (NTP, `date -s`) moves it;
//! - the wall clock (`CLOCK_REALTIME`, UNIX ns), read *live* ([`Clock::unix_now_ns`]) for the
//!   link's age check and telemetry stamps, and converted with a live offset
//!   ([`Clock::mono_from_unix`]) for SocketCAN's receive stamps. [`Clock::unix_ns`], the
//!   mapping read at start-up, only labels log records with UNIX times.
//!
//! - [`Clock::monotonic`]: real time (`std::time::Instant`), for the real-time shell.
//! - [`Clock::simulated`]: a shared counter the lockstep shell advances; a controller step
//!   takes zero simulated time unless a test advances it, so simulated runs are
//!   bit-for-bit repeatable whatever the CPU.
//! - [`Clock::replay`]: simulated time positioned at the log's record times.

use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// UNIX time (ns) that simulated time 0 maps to: 2026-01-01T00:00:00Z, so link timestamps in
/// simulation look like real ones.
pub const SIM_EPOCH_UNIX_NS: u64 = 1_767_225_600_000_000_000;

#[derive(Debug, Default)]
struct SimInner {
    /// Simulated monotonic time, ns.
    mono: AtomicU64,
    /// How far the simulated wall clock has been stepped (NTP, `date -s`), ns.
    wall_step: AtomicI64,
}

/// A handle on simulated time; clones share it. Besides the monotonic counter it holds a
/// simulated wall clock (UNIX time) that starts at [`SIM_EPOCH_UNIX_NS`] and that a test can
/// step ([`SimTime::step_wall_ns`]) the way NTP or an operator steps `CLOCK_REALTIME`.
#[derive(Debug, Clone, Default)]
pub struct SimTime(Arc<SimInner>);

impl SimTime {
    /// Simulated time 0.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Current simulated time, ns.
    #[must_use]
    pub fn now_ns(&self) -> u64 {
        self.0.mono.load(Ordering::Acquire)
    }

    /// Sets the time (never backwards: an earlier value is ignored).
    pub fn set_ns(&self, t_ns: u64) {
        self.0.mono.fetch_max(t_ns, Ordering::AcqRel);
    }

    /// Advances the time by `dt_ns` (a test's "the step took this long").
    pub fn advance_ns(&self, dt_ns: u64) {
        self.0.mono.fetch_add(dt_ns, Ordering::AcqRel);
    }

    /// Steps the simulated wall clock by `dt_ns` (negative: back), leaving monotonic time
    /// alone: what an NTP step or `date -s` does to `CLOCK_REALTIME`.
    pub fn step_wall_ns(&self, dt_ns: i64) {
        self.0.wall_step.fetch_add(dt_ns, Ordering::AcqRel);
    }

    /// The simulated wall clock now, UNIX ns.
    #[must_use]
    pub fn wall_now_ns(&self) -> u64 {
        let step = self.0.wall_step.load(Ordering::Acquire);
        SIM_EPOCH_UNIX_NS
            .saturating_add(self.now_ns())
            .saturating_add_signed(step)
    }
}

#[derive(Debug, Clone)]
enum Source {
    Monotonic {
        origin: Instant,
        unix_at_origin_ns: u64,
    },
    Simulated(SimTime),
}

/// Monotonic real time, simulated time or log-replay time.
#[derive(Debug, Clone)]
pub struct Clock {
    source: Source,
}

impl Clock {
    /// Real monotonic time; 0 is now. The UNIX offset read once here only labels log times
    /// ([`Clock::unix_ns`]); a later wall-clock step does not move the core's time base.
    #[must_use]
    pub fn monotonic() -> Self {
        let origin = Instant::now();
        let unix_at_origin_ns = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
        Self {
            source: Source::Monotonic {
                origin,
                unix_at_origin_ns,
            },
        }
    }

    /// Simulated time driven through `time`.
    #[must_use]
    pub fn simulated(time: SimTime) -> Self {
        Self {
            source: Source::Simulated(time),
        }
    }

    /// Replay time: simulated time the replayer sets to each record's time.
    #[must_use]
    pub fn replay(time: SimTime) -> Self {
        Self::simulated(time)
    }

    /// `true` for real time.
    #[must_use]
    pub const fn is_real_time(&self) -> bool {
        matches!(self.source, Source::Monotonic { .. })
    }

    /// Now, ns on this clock's monotonic scale.
    #[must_use]
    pub fn now_ns(&self) -> u64 {
        match &self.source {
            Source::Monotonic { origin, .. } => {
                u64::try_from(origin.elapsed().as_nanos()).unwrap_or(u64::MAX)
            }
            Source::Simulated(t) => t.now_ns(),
        }
    }

    /// UNIX time (ns) of monotonic time `mono_ns` by the mapping read at start-up. For log
    /// timestamps only (they must stay monotonic and consistent within a file); never for
    /// liveness or for judging a datagram's age, which use [`Clock::unix_now_ns`] and
    /// [`Clock::mono_from_unix`].
    #[must_use]
    pub const fn unix_ns(&self, mono_ns: u64) -> u64 {
        match &self.source {
            Source::Monotonic {
                unix_at_origin_ns, ..
            } => unix_at_origin_ns.saturating_add(mono_ns),
            Source::Simulated(_) => SIM_EPOCH_UNIX_NS.saturating_add(mono_ns),
        }
    }

    /// The wall clock now, UNIX ns: what the station stamps its datagrams with, so the
    /// link's age check compares against this.
    #[must_use]
    pub fn unix_now_ns(&self) -> u64 {
        match &self.source {
            Source::Monotonic { .. } => unix_now_ns(),
            Source::Simulated(t) => t.wall_now_ns(),
        }
    }

    /// A wall-clock (UNIX ns) receive timestamp, such as the kernel's `SO_TIMESTAMP`, on this
    /// clock's monotonic scale.
    ///
    /// Why a *live* offset (both clocks read now, back to back) and not the one read at
    /// start-up: SocketCAN's `SO_TIMESTAMP` is `CLOCK_REALTIME`, which NTP or an operator may
    /// step at any time. With a frozen offset every frame after a step back of 1 s looks 1 s
    /// old (a false sensor timeout, and a reset refused until restart) and after a step
    /// forward of 300 ms looks 300 ms younger than it is (every 50 ms timeout silently
    /// becomes 350 ms). The live offset is exact for every frame stamped and converted on the
    /// same side of a step; the few frames in flight across a step come out wrong by the
    /// step, which is why the estimator accepts a converted stamp only within a short window
    /// before the monotonic handling time and uses the handling time otherwise
    /// (`Estimator::sample_time`): liveness never depends on the wall clock.
    #[must_use]
    pub fn mono_from_unix(&self, unix_ns: u64) -> u64 {
        let mono = i128::from(self.now_ns());
        let wall = i128::from(self.unix_now_ns());
        let t = mono - (wall - i128::from(unix_ns));
        u64::try_from(t.max(0)).unwrap_or(u64::MAX)
    }
}

/// Wall-clock now, UNIX ns: what link timestamps are.
#[must_use]
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Raises the calling thread to `SCHED_FIFO` at `priority` (1..=99).
///
/// # Errors
/// A message saying what is missing when the kernel refuses (no `CAP_SYS_NICE`, no
/// `RLIMIT_RTPRIO`, a cgroup without an RT budget).
pub fn set_realtime_priority(priority: i32) -> Result<(), String> {
    if !(1..=99).contains(&priority) {
        return Err(format!("real-time priority {priority} is outside 1..=99"));
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pthread_self() is the calling thread; `param` is a valid sched_param that
    // outlives the call.
    let rc = unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
    if rc == 0 {
        return Ok(());
    }
    let e = io::Error::from_raw_os_error(rc);
    Err(format!(
        "SCHED_FIFO priority {priority} not permitted ({e}): run as root, grant CAP_SYS_NICE \
         (systemd: AmbientCapabilities=CAP_SYS_NICE), or raise RLIMIT_RTPRIO \
         (systemd: LimitRTPRIO={priority}; /etc/security/limits.conf: <user> - rtprio {priority}). \
         In a container or a cgroup v2 slice without an RT budget the kernel refuses it anyway"
    ))
}

/// Locks every current and future page of the process in RAM (`mlockall`), so the loop never
/// waits on a page fault from swap.
///
/// # Errors
/// A message saying what is missing when the kernel refuses (`CAP_IPC_LOCK` or
/// `RLIMIT_MEMLOCK`).
pub fn lock_memory() -> Result<(), String> {
    // SAFETY: mlockall takes flags only.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        return Ok(());
    }
    let e = io::Error::last_os_error();
    Err(format!(
        "mlockall not permitted ({e}): run as root, grant CAP_IPC_LOCK \
         (systemd: AmbientCapabilities=CAP_IPC_LOCK), or raise RLIMIT_MEMLOCK \
         (systemd: LimitMEMLOCK=infinity)"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn simulated_time_is_shared_and_monotone() {
        let t = SimTime::new();
        let c = Clock::simulated(t.clone());
        assert_eq!(c.now_ns(), 0);
        t.set_ns(5_000);
        t.set_ns(1_000);
        assert_eq!(c.now_ns(), 5_000);
        t.advance_ns(20);
        assert_eq!(c.now_ns(), 5_020);
        assert_eq!(c.unix_ns(1), SIM_EPOCH_UNIX_NS + 1);
        assert!(!c.is_real_time());
        // A wall-clock step moves the live wall clock and the conversion of wall stamps,
        // never monotonic time.
        t.step_wall_ns(-1_000_000_000);
        assert_eq!(c.now_ns(), 5_020);
        assert_eq!(c.unix_now_ns(), SIM_EPOCH_UNIX_NS + 5_020 - 1_000_000_000);
        assert_eq!(c.mono_from_unix(c.unix_now_ns() - 20), 5_000);
        assert_eq!(c.mono_from_unix(0), 0);
    }

    #[test]
    fn the_live_wall_clock_and_the_conversion_of_wall_stamps() {
        let c = Clock::monotonic();
        let wall = c.unix_now_ns();
        assert!(wall.abs_diff(unix_now_ns()) < 100_000_000);
        // A stamp taken just now converts to about now on the monotonic scale.
        let m = c.mono_from_unix(unix_now_ns());
        assert!(m.abs_diff(c.now_ns()) < 100_000_000, "{m}");
    }

    #[test]
    fn monotonic_time_moves_forward_and_maps_to_unix() {
        let c = Clock::monotonic();
        let a = c.now_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = c.now_ns();
        assert!(b >= a + 1_000_000);
        let unix_now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        let diff = unix_now.abs_diff(c.unix_ns(b));
        assert!(diff < 1_000_000_000, "{diff}");
    }

    #[test]
    fn priority_out_of_range_is_refused_before_the_kernel() {
        assert!(set_realtime_priority(0).unwrap_err().contains("outside"));
        assert!(set_realtime_priority(100).is_err());
    }
}
