//! Issue 13, finding 4, end to end through `gateway run` (`commands::run`) on the in-process
//! simulated machine in real time: latched faults and an unclean end persist in the state
//! file and come back as `Faulted` at the next start; a corrupt file comes up `Faulted` with
//! the error; only an operator reset clears them, and the clearing is persisted; `[task] file`
//! starts by itself only after a clean exit with nothing latched.

use std::path::{Path, PathBuf};
use std::time::Duration;

use gateway::commands::{self, RunOptions, RunReport};
use gateway_core::config::GatewayConfig;
use gateway_core::control::ControlLaw;
use gateway_core::persist::{self, RunStatus, SafetyState};
use gateway_core::record::Mode;
use gateway_core::safety::{Fault, FaultSet};

fn configs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs")
}

fn workdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gw-restart-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The demo config (in-process machine, the scrap-handling task file), no MCAP log, the state
/// file in `dir`.
fn cfg(dir: &Path) -> GatewayConfig {
    let mut c = GatewayConfig::load(&configs().join("demo.toml")).unwrap();
    assert!(c.task.file.is_some());
    c.logging.enabled = false;
    c.safety.state_file = Some(dir.join("state.json").display().to_string());
    // A shared 2-core machine with other builds running: a late tick or a starved simulation
    // thread must not be what these tests see (they are about the state file, not timing).
    c.safety.overrun_tolerance_ms = 200;
    let sn = &mut c.sensors;
    for t in [
        &mut sn.boom_timeout_ms,
        &mut sn.arm_timeout_ms,
        &mut sn.swing_timeout_ms,
        &mut sn.engine_timeout_ms,
        &mut sn.valve_feedback_timeout_ms,
    ] {
        *t = (*t).max(500);
    }
    c.safety.command_max_age_ms = c.safety.command_max_age_ms.max(500);
    c.safety.max_controller_failures = 100;
    c
}

/// One real-time run at a time: each is a loop thread and a simulated machine in real time.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn run(c: &GatewayConfig, secs: f64, reset: bool) -> RunReport {
    let _one = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let law = ControlLaw::Pid(ControlLaw::pid(c).unwrap());
    commands::run(
        c,
        law,
        &RunOptions {
            duration: Some(Duration::from_secs_f64(secs)),
            start_task: true,
            reset,
            ..RunOptions::default()
        },
    )
    .unwrap()
}

fn set(fs: &[Fault]) -> FaultSet {
    let mut s = FaultSet::EMPTY;
    for f in fs {
        s.insert(*f);
    }
    s
}

fn write_state(c: &GatewayConfig, status: RunStatus, faults: FaultSet) {
    persist::write_atomic(&c.state_file_path(), &SafetyState { status, faults }).unwrap();
}

fn state(c: &GatewayConfig) -> SafetyState {
    persist::read(&c.state_file_path())
        .unwrap()
        .expect("state file")
}

#[test]
fn after_a_crash_it_comes_up_faulted_and_the_task_file_does_not_run() {
    let d = workdir("crash");
    let c = cfg(&d);
    // What a crash leaves: the file still says running (nothing latched at the time).
    write_state(&c, RunStatus::Running, FaultSet::EMPTY);
    let r = run(&c, 1.5, false);
    assert_eq!(r.restored, set(&[Fault::UncleanShutdown]));
    assert_eq!(r.mode, Mode::Faulted);
    assert_eq!(
        r.faults,
        set(&[Fault::UncleanShutdown]),
        "{:?}",
        gateway_core::fault::fault_names(r.faults.bits())
    );
    assert!(!r.task_started);
    assert_eq!(r.counters.controller_steps, 0, "the controller ran");
    // An orderly exit now, still latched.
    assert_eq!(
        state(&c),
        SafetyState {
            status: RunStatus::Clean,
            faults: set(&[Fault::UncleanShutdown])
        }
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_latched_fault_survives_a_restart() {
    let d = workdir("latched");
    let c = cfg(&d);
    write_state(&c, RunStatus::Clean, set(&[Fault::Workspace]));
    let r = run(&c, 1.0, false);
    assert_eq!(r.mode, Mode::Faulted);
    assert_eq!(r.faults, set(&[Fault::Workspace]));
    assert!(!r.task_started);
    assert_eq!(r.counters.controller_steps, 0);
    assert_eq!(state(&c).faults, set(&[Fault::Workspace]));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_corrupt_state_file_comes_up_faulted_with_the_error() {
    let d = workdir("corrupt");
    let c = cfg(&d);
    std::fs::write(
        c.state_file_path(),
        "{\"format\": \"excavator-nmpc safety st",
    )
    .unwrap();
    let r = run(&c, 1.0, false);
    assert_eq!(r.mode, Mode::Faulted);
    assert!(r.faults.contains(Fault::StateFile));
    assert!(!r.task_started);
    let e = r.state_error.expect("the error");
    assert!(e.contains("corrupt") && e.contains("state.json"), "{e}");
    // The file is valid again, with the fault kept until a reset.
    assert_eq!(state(&c).faults, set(&[Fault::StateFile]));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn an_operator_reset_clears_it_persistently_and_then_the_task_file_runs_again() {
    let d = workdir("reset");
    let c = cfg(&d);
    write_state(&c, RunStatus::Running, set(&[Fault::LinkLoss]));
    // `gateway run --reset`: reset-to-start, then idle; the task file does not start in this
    // run (the restart was not clean).
    let r = run(&c, 4.0, true);
    assert_eq!(r.restored, set(&[Fault::LinkLoss, Fault::UncleanShutdown]));
    assert!(!r.task_started);
    assert_eq!(
        r.mode,
        Mode::Idle,
        "{:?}",
        gateway_core::fault::fault_names(r.faults.bits())
    );
    assert!(r.faults.is_empty());
    assert_eq!(
        state(&c),
        SafetyState {
            status: RunStatus::Clean,
            faults: FaultSet::EMPTY
        }
    );
    // A clean exit with nothing latched: the task file starts by itself.
    let r = run(&c, 1.5, false);
    assert!(r.restored.is_empty());
    assert!(r.task_started);
    assert_eq!(
        r.mode,
        Mode::Run,
        "{:?}",
        gateway_core::fault::fault_names(r.faults.bits())
    );
    assert!(r.counters.controller_steps > 0);
    assert_eq!(state(&c).status, RunStatus::Clean);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn a_state_file_that_cannot_be_written_trips_and_is_reported() {
    let d = workdir("unwritable");
    let c = cfg(&d);
    // No state file (a first start) but its temporary file's name taken by a directory: every
    // write fails while the read succeeds.
    let mut tmp = c.state_file_path().into_os_string();
    tmp.push(".tmp");
    std::fs::create_dir_all(&tmp).unwrap();
    let r = run(&c, 1.0, false);
    assert!(r.restored.is_empty());
    assert_eq!(r.mode, Mode::Faulted);
    assert!(r.faults.contains(Fault::StateFile), "{:?}", r.faults);
    let e = r.state_write_error.expect("reported");
    assert!(e.contains("state.json"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn replay_of_a_restarted_run_starts_from_the_restored_faults() {
    let d = workdir("replay");
    let mut c = cfg(&d);
    c.logging.enabled = true;
    c.logging.dir = d.join("logs").display().to_string();
    write_state(&c, RunStatus::Running, set(&[Fault::Workspace]));
    let r = run(&c, 1.0, false);
    assert_eq!(r.mode, Mode::Faulted);
    let log = r.log.expect("log").path;
    let law = ControlLaw::Pid(ControlLaw::pid(&c).unwrap());
    let rep = gateway_core::replay::replay(&log, &c, law).unwrap();
    assert!(rep.ticks_replayed > 10);
    assert_eq!(rep.recorded_faults, r.faults.bits());
    assert_eq!(rep.replayed_faults, rep.recorded_faults);
    assert_eq!(rep.mode_mismatch_ticks, 0);
    let _ = std::fs::remove_dir_all(&d);
}
