//! The gateway's journal: its `/safety` events as lines on stderr (`tracing`, so
//! `journalctl -u excavator-gateway` and a bench terminal show them), written by a thread of
//! its own so the loop thread only does a `try_send` of a `Copy` record per event.
//!
//! A parked machine (outside the limits before anything moved under the gateway, see
//! [`crate::core::Gateway::parked`]) reads as "not armed: reset-to-start needed" with the
//! command to type, not as a trip with a measured value; any other trip reads as the fault,
//! its value and limit, and the same command for after the cause is fixed.

use std::sync::mpsc::{self, SyncSender};
use std::thread::JoinHandle;

use crate::fault::{Fault, fault_names};
use crate::record::{SafetyEvent, SafetyRecord};

/// Events the queue holds; beyond it an event is not journalled (it is still in the log).
pub const QUEUE_EVENTS: usize = 64;

/// The producer side, held by the real-time shell.
#[derive(Debug, Clone)]
pub struct Journal {
    tx: SyncSender<SafetyRecord>,
}

impl Journal {
    /// Starts the journal thread. `reset_command` is what the operator types to reset (e.g.
    /// `gateway remote --config configs/bench-vcan.toml mode reset`). The thread ends when
    /// every [`Journal`] is dropped; join the handle to see its last lines out.
    ///
    /// # Errors
    /// The thread cannot be spawned.
    pub fn start(reset_command: String) -> std::io::Result<(Self, JoinHandle<()>)> {
        let (tx, rx) = mpsc::sync_channel::<SafetyRecord>(QUEUE_EVENTS);
        let h = std::thread::Builder::new()
            .name("journal".into())
            .spawn(move || {
                let mut said = Said::default();
                while let Ok(r) = rx.recv() {
                    if let Some((warn, line)) = describe(&r, &reset_command, &mut said) {
                        if warn {
                            tracing::warn!("{line}");
                        } else {
                            tracing::info!("{line}");
                        }
                    }
                }
            })?;
        Ok((Self { tx }, h))
    }

    /// Hands `r` to the journal thread without blocking (dropped when the queue is full).
    pub fn offer(&self, r: &SafetyRecord) {
        let _ = self.tx.try_send(*r);
    }
}

/// What the journal already said, to say a parked machine once, not once per fault.
#[derive(Debug, Default, Clone, Copy)]
pub struct Said {
    /// Faults announced as "not armed" whose `Tripped` record follows.
    not_armed: crate::fault::FaultSet,
}

/// The journal line of one `/safety` record: `(is a warning, text)`, or `None` for events
/// not worth a line.
#[must_use]
pub fn describe(r: &SafetyRecord, reset_command: &str, said: &mut Said) -> Option<(bool, String)> {
    let latched = || fault_names(r.faults).join(",");
    Some(match r.event {
        SafetyEvent::NotArmed { fault } => {
            said.not_armed.insert(fault);
            (
                true,
                format!(
                    "not armed: reset-to-start needed (the machine stands outside the {}: parked); type `{reset_command}`",
                    what(fault)
                ),
            )
        }
        SafetyEvent::Tripped { fault, .. } if said.not_armed.contains(fault) => {
            said.not_armed =
                crate::fault::FaultSet::from_bits(said.not_armed.bits() & !fault.bit());
            return None;
        }
        SafetyEvent::Tripped {
            fault,
            value,
            limit,
        } => (
            true,
            format!(
                "TRIP {}: value {value} against limit {limit}; safe state commanded (latched: {}); once the cause is fixed, type `{reset_command}`",
                fault.name(),
                latched()
            ),
        ),
        SafetyEvent::ResetRequested => (false, "reset requested".into()),
        SafetyEvent::ResetRejected { blocking } => (
            true,
            format!(
                "reset rejected: {} still holds (latched: {})",
                blocking.name(),
                latched()
            ),
        ),
        SafetyEvent::ReArmed => (
            false,
            "armed: at the start pose, every check passing".into(),
        ),
        SafetyEvent::RequestRefused { requested, current } => (
            true,
            if current == crate::record::Mode::Faulted {
                format!(
                    "{} refused: faulted (latched: {}); type `{reset_command}` first",
                    requested.name(),
                    latched()
                )
            } else {
                format!("{} refused in {}", requested.name(), current.name())
            },
        ),
        SafetyEvent::ModeChanged { from, to } => {
            (false, format!("mode {} -> {}", from.name(), to.name()))
        }
        SafetyEvent::CollectHalted { fault, .. } => (
            false,
            format!("collect halted ({}): back to the start pose", fault.name()),
        ),
        SafetyEvent::CollectResumed => (false, "collect resumed".into()),
        SafetyEvent::AddressLost { .. }
        | SafetyEvent::PeerName { .. }
        | SafetyEvent::PeerDtc { .. } => (true, format!("{:?}", r.event)),
    })
}

const fn what(f: Fault) -> &'static str {
    match f {
        Fault::JointLimit => "joint limits",
        _ => "workspace",
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::Mode;

    fn rec(event: SafetyEvent, faults: u64) -> SafetyRecord {
        SafetyRecord {
            t_ns: 0,
            event,
            faults,
        }
    }

    #[test]
    fn a_parked_machine_reads_not_armed_with_the_command_and_no_trip_number() {
        let cmd = "gateway remote --config configs/bench-vcan.toml mode reset";
        let mut said = Said::default();
        let ws = Fault::Workspace.bit();
        let (warn, line) = describe(
            &rec(
                SafetyEvent::NotArmed {
                    fault: Fault::Workspace,
                },
                ws,
            ),
            cmd,
            &mut said,
        )
        .unwrap();
        assert!(warn);
        assert!(
            line.starts_with("not armed: reset-to-start needed"),
            "{line}"
        );
        assert!(line.contains(cmd), "{line}");
        let trip = rec(
            SafetyEvent::Tripped {
                fault: Fault::Workspace,
                value: 0.83,
                limit: 0.0,
            },
            ws,
        );
        assert_eq!(describe(&trip, cmd, &mut said), None, "said once");
        // A later trip of the same check (after a reset, while moving) is a trip again.
        let (_, line) = describe(&trip, cmd, &mut said).unwrap();
        assert!(line.starts_with("TRIP workspace: value 0.83"), "{line}");
        let (_, line) = describe(
            &rec(
                SafetyEvent::RequestRefused {
                    requested: Mode::Run,
                    current: Mode::Faulted,
                },
                ws,
            ),
            cmd,
            &mut said,
        )
        .unwrap();
        assert!(line.contains(cmd) && line.contains("workspace"), "{line}");
    }
}
