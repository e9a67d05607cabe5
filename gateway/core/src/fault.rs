//! [`Fault`]: every check of the supervisor, one bit each in [`FaultSet`] (a `u64`: bits
//! 0..=31 are the original checks, 32 on the J1939 network-management and diagnostics ones;
//! telemetry, the logs and the state file carry all 64 bits).

/// SPN of bit 0 in the gateway's DM1 ([`Fault::dtc`]): 0x7F100, proprietary range.
pub const SPN_BASE: u32 = 520_448;

/// One supervisor check. The discriminant is the bit in [`FaultSet`] and in telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Fault {
    /// No valid boom inclinometer frame within `sensors.boom_timeout_ms`.
    BoomSensorTimeout = 0,
    /// No valid arm inclinometer frame within `sensors.arm_timeout_ms`.
    ArmSensorTimeout = 1,
    /// No valid swing encoder frame within `sensors.swing_timeout_ms`.
    SwingSensorTimeout = 2,
    /// No EEC1 within `sensors.engine_timeout_ms`.
    EngineTimeout = 3,
    /// No valve estimated flow within `sensors.valve_feedback_timeout_ms`.
    ValveFeedbackTimeout = 4,
    /// Boom inclinometer: figure of merit error / not available, or pitch not available.
    BoomSensorInvalid = 5,
    /// Arm inclinometer: figure of merit error / not available, or pitch not available.
    ArmSensorInvalid = 6,
    /// Swing encoder status word not OK.
    SwingSensorInvalid = 7,
    /// Boom pitch outside `safety.boom_pitch_range_deg`.
    BoomSensorRange = 8,
    /// Arm pitch outside `safety.arm_pitch_range_deg`.
    ArmSensorRange = 9,
    /// Boom pitch jumped faster than the boom can move.
    BoomSensorRate = 10,
    /// Arm pitch jumped faster than boom and arm together can move.
    ArmSensorRate = 11,
    /// Swing position jumped faster than the swing can turn.
    SwingSensorRate = 12,
    /// Boom and arm inclinometers disagree on roll (inter-sensor consistency).
    RollMismatch = 13,
    /// The swing encoder's speed field disagrees with its position's derivative.
    SwingSpeedMismatch = 14,
    /// A joint moved less than the slowest plausible motion for its open valve (frozen sensor,
    /// stalled joint, jammed spool): `safety.response`.
    NoResponse = 15,
    /// The valve driver reports an error state or a state contradicting the command.
    ValveMismatch = 16,
    /// A joint outside `[machine]` limits.
    JointLimit = 17,
    /// The grapple outside `[workspace]` (volume, ground plane, cab keep-out).
    Workspace = 18,
    /// The command in the valve frames would be older than `safety.command_max_age_ms`.
    CommandStale = 19,
    /// `safety.max_overruns` late ticks within `safety.overrun_window_ticks`.
    LoopOverrun = 20,
    /// `safety.max_controller_failures` failed controller steps in a row.
    ControllerFault = 21,
    /// Link heartbeat silent beyond `safety.link_timeout_ms` while moving under it.
    LinkLoss = 22,
    /// Authenticated anomalies on the link: datagrams that passed the tag under our key but
    /// were replayed, stale, from the future, from a superseded session or malformed inside,
    /// `safety.link_rejects_to_trip` of them within `safety.link_reject_window_ms`.
    LinkRejects = 23,
    /// The CAN controller went bus-off.
    BusOff = 24,
    /// Reset-to-start did not reach the start pose in `safety.reset.timeout_s`.
    ResetTimeout = 25,
    /// Unauthenticated junk (bad tag, malformed, wrong version) above
    /// `safety.link_flood_rate_per_s` for `safety.link_flood_sustain_s` seconds in a row.
    LinkFlood = 26,
    /// The MCAP log stopped: a write error (disk full, I/O error) or the free-space guard
    /// (`logging.min_free_mb`). No motion without a record of it.
    LogFailure = 27,
    /// A sensor repeated a bit-identical reading while its joint was expected to move
    /// (`safety.response.identical_samples`).
    FrozenReading = 28,
    /// A frame on one of the gateway's command PGNs (valve command, TSC1, payload) carrying
    /// the gateway's own source address arrived: another node is commanding in our name.
    /// SocketCAN never delivers a socket's own frames back to it (`CAN_RAW_RECV_OWN_MSGS`
    /// off), so any such frame is someone else's.
    ForeignCommander = 29,
    /// The previous run did not end in an orderly shutdown (crash, kill, power loss): restored
    /// from the state file at start (`safety.state_file`).
    UncleanShutdown = 30,
    /// The persisted safety state (`safety.state_file`) could not be read, parsed or
    /// written: at start the gateway cannot know what was latched, so it comes up faulted.
    StateFile = 31,
    /// A sensor fell silent for longer than its timeout while its last samples had arrived
    /// together (several frames of one sensor in one tunnel datagram, one arrival time): the
    /// CAN-over-UDP tunnel batches longer than the sensor timeouts allow (cannelloni's `-t`
    /// buffer timeout, 100 ms by default), not a dead sensor. Named apart from the
    /// `*_sensor_timeout` faults so the fix (a shorter `-t`) is plain.
    BatchedArrival = 32,
    /// A NAME of higher priority claimed the gateway's source address (J1939-81 contention):
    /// the gateway gave the address up at once, sent Cannot Claim from 254 and sends nothing
    /// more, not even the safe state (the valve drivers' own command time-out blocks the
    /// sections). The `/safety` record `address_lost` names the contender's NAME. Only a
    /// restart claims again.
    AddressLost = 33,
    /// A device the gateway listens to or commands claimed its address with a NAME other than
    /// `[bus.names]` expects (another device at that address). The `/safety` record
    /// `peer_name` names the address, the expected and the found NAME.
    PeerName = 34,
    /// A device the gateway listens to or commands had not claimed its address
    /// `bus.names.claim_timeout_ms` after start (nor answered the gateway's Request for
    /// Address Claimed); or the gateway's own claim had not held by then.
    PeerMissing = 35,
    /// The valve driver reports an active DTC in its DM1 (single frame or BAM). The trip's
    /// value is the SPN, its limit the FMI; a `/safety` `peer_dtc` record per code.
    ValveDtc = 36,
    /// The engine ECU reports an active DTC in its DM1. Value SPN, limit FMI, as above.
    EngineDtc = 37,
}

impl Fault {
    /// Every fault, in bit order.
    pub const ALL: [Fault; 38] = [
        Self::BoomSensorTimeout,
        Self::ArmSensorTimeout,
        Self::SwingSensorTimeout,
        Self::EngineTimeout,
        Self::ValveFeedbackTimeout,
        Self::BoomSensorInvalid,
        Self::ArmSensorInvalid,
        Self::SwingSensorInvalid,
        Self::BoomSensorRange,
        Self::ArmSensorRange,
        Self::BoomSensorRate,
        Self::ArmSensorRate,
        Self::SwingSensorRate,
        Self::RollMismatch,
        Self::SwingSpeedMismatch,
        Self::NoResponse,
        Self::ValveMismatch,
        Self::JointLimit,
        Self::Workspace,
        Self::CommandStale,
        Self::LoopOverrun,
        Self::ControllerFault,
        Self::LinkLoss,
        Self::LinkRejects,
        Self::BusOff,
        Self::ResetTimeout,
        Self::LinkFlood,
        Self::LogFailure,
        Self::FrozenReading,
        Self::ForeignCommander,
        Self::UncleanShutdown,
        Self::StateFile,
        Self::BatchedArrival,
        Self::AddressLost,
        Self::PeerName,
        Self::PeerMissing,
        Self::ValveDtc,
        Self::EngineDtc,
    ];

    /// Its bit in [`FaultSet::bits`].
    #[must_use]
    pub const fn bit(self) -> u64 {
        1 << (self as u8)
    }

    /// snake_case name, as logged.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::BoomSensorTimeout => "boom_sensor_timeout",
            Self::ArmSensorTimeout => "arm_sensor_timeout",
            Self::SwingSensorTimeout => "swing_sensor_timeout",
            Self::EngineTimeout => "engine_timeout",
            Self::ValveFeedbackTimeout => "valve_feedback_timeout",
            Self::BoomSensorInvalid => "boom_sensor_invalid",
            Self::ArmSensorInvalid => "arm_sensor_invalid",
            Self::SwingSensorInvalid => "swing_sensor_invalid",
            Self::BoomSensorRange => "boom_sensor_range",
            Self::ArmSensorRange => "arm_sensor_range",
            Self::BoomSensorRate => "boom_sensor_rate",
            Self::ArmSensorRate => "arm_sensor_rate",
            Self::SwingSensorRate => "swing_sensor_rate",
            Self::RollMismatch => "roll_mismatch",
            Self::SwingSpeedMismatch => "swing_speed_mismatch",
            Self::NoResponse => "no_response",
            Self::ValveMismatch => "valve_mismatch",
            Self::JointLimit => "joint_limit",
            Self::Workspace => "workspace",
            Self::CommandStale => "command_stale",
            Self::LoopOverrun => "loop_overrun",
            Self::ControllerFault => "controller_fault",
            Self::LinkLoss => "link_loss",
            Self::LinkRejects => "link_rejects",
            Self::BusOff => "bus_off",
            Self::ResetTimeout => "reset_timeout",
            Self::LinkFlood => "link_flood",
            Self::LogFailure => "log_failure",
            Self::FrozenReading => "frozen_reading",
            Self::ForeignCommander => "foreign_commander",
            Self::UncleanShutdown => "unclean_shutdown",
            Self::StateFile => "state_file",
            Self::BatchedArrival => "batched_arrival",
            Self::AddressLost => "address_lost",
            Self::PeerName => "peer_name",
            Self::PeerMissing => "peer_missing",
            Self::ValveDtc => "valve_dtc",
            Self::EngineDtc => "engine_dtc",
        }
    }

    /// The DTC the gateway's DM1 reports this fault as: `(SPN, FMI, red stop lamp)`. Every
    /// fault also lights the amber warning lamp. The SPN is `SPN_BASE + bit`, in J1939's
    /// proprietary range (the plant's valve-driver codes use 520192 + section). FMIs
    /// (J1939-73): 2 data erratic or incorrect, 7 mechanical system not responding, 9
    /// abnormal update rate, 12 bad intelligent device, 13 out of calibration, 14 special
    /// instructions, 19 received network data in error, 31 condition exists. Red stop: the
    /// machine itself is suspect (hydraulics not following, someone else commanding, a
    /// device's own fault). The table is in docs/contracts.md and docs/j1939.md.
    #[must_use]
    pub const fn dtc(self) -> (u32, u8, bool) {
        let fmi = match self {
            Self::BoomSensorTimeout
            | Self::ArmSensorTimeout
            | Self::SwingSensorTimeout
            | Self::EngineTimeout
            | Self::ValveFeedbackTimeout
            | Self::CommandStale
            | Self::LinkLoss
            | Self::PeerMissing
            | Self::BatchedArrival => 9,
            Self::BoomSensorInvalid
            | Self::ArmSensorInvalid
            | Self::SwingSensorInvalid
            | Self::BoomSensorRange
            | Self::ArmSensorRange
            | Self::BoomSensorRate
            | Self::ArmSensorRate
            | Self::SwingSensorRate
            | Self::RollMismatch
            | Self::SwingSpeedMismatch
            | Self::FrozenReading => 2,
            Self::NoResponse | Self::ValveMismatch | Self::ResetTimeout => 7,
            Self::JointLimit | Self::Workspace => 14,
            Self::LoopOverrun
            | Self::ControllerFault
            | Self::BusOff
            | Self::LogFailure
            | Self::StateFile => 12,
            Self::LinkRejects | Self::LinkFlood | Self::ForeignCommander => 19,
            Self::PeerName => 13,
            Self::UncleanShutdown | Self::AddressLost | Self::ValveDtc | Self::EngineDtc => 31,
        };
        let red = matches!(
            self,
            Self::NoResponse
                | Self::ValveMismatch
                | Self::ForeignCommander
                | Self::ValveDtc
                | Self::EngineDtc
        );
        (SPN_BASE + self as u32, fmi, red)
    }

    /// The fault named `name` ([`Fault::name`]), if any.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }
}

/// Names of the fault bits set in `bits`.
#[must_use]
pub fn fault_names(bits: u64) -> Vec<&'static str> {
    Fault::ALL
        .iter()
        .filter(|f| bits & f.bit() != 0)
        .map(|f| f.name())
        .collect()
}

impl core::fmt::Display for Fault {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// A set of faults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FaultSet(u64);

impl FaultSet {
    /// No fault.
    pub const EMPTY: Self = Self(0);

    /// The raw bits.
    #[must_use]
    pub const fn bits(self) -> u64 {
        self.0
    }

    /// The set with exactly `bits`; bits without a [`Fault`] are dropped (a newer peer's
    /// telemetry or log read by an older build).
    #[must_use]
    pub const fn from_bits(bits: u64) -> Self {
        let mut known = 0u64;
        let mut i = 0;
        while i < Fault::ALL.len() {
            known |= Fault::ALL[i].bit();
            i += 1;
        }
        Self(bits & known)
    }

    /// `true` if none.
    #[must_use]
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// `true` if `f` is in the set.
    #[must_use]
    pub const fn contains(self, f: Fault) -> bool {
        self.0 & f.bit() != 0
    }

    /// Adds `f`.
    pub fn insert(&mut self, f: Fault) {
        self.0 |= f.bit();
    }

    /// The faults in either set.
    #[must_use]
    pub const fn union(self, other: Self) -> Self {
        Self(self.0 | other.0)
    }

    /// Removes everything.
    pub fn clear(&mut self) {
        self.0 = 0;
    }

    /// The faults in bit order.
    pub fn iter(self) -> impl Iterator<Item = Fault> {
        Fault::ALL.into_iter().filter(move |f| self.contains(*f))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bits_are_distinct_and_in_order() {
        for (i, f) in Fault::ALL.iter().enumerate() {
            assert_eq!(*f as usize, i);
            assert_eq!(f.bit(), 1 << i);
        }
        let mut s = FaultSet::EMPTY;
        s.insert(Fault::BusOff);
        s.insert(Fault::BoomSensorTimeout);
        assert_eq!(
            s.iter().collect::<Vec<_>>(),
            [Fault::BoomSensorTimeout, Fault::BusOff]
        );
        assert_eq!(s.bits(), 1 | 1 << 24);
        for f in Fault::ALL {
            assert_eq!(Fault::from_name(f.name()), Some(f));
        }
        assert_eq!(Fault::from_name("no_such_fault"), None);
    }

    /// The Fault → DTC table in docs/contracts.md is this code's (one row per fault, exactly).
    #[test]
    fn the_dtc_table_in_the_contracts_is_the_code() {
        let doc = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../docs/contracts.md"
        ))
        .unwrap();
        let fmi_text = |f: u8| match f {
            2 => "data erratic or incorrect",
            7 => "mechanical system not responding",
            9 => "abnormal update rate",
            12 => "bad intelligent device",
            13 => "out of calibration",
            14 => "special instructions",
            19 => "received network data in error",
            31 => "condition exists",
            _ => "?",
        };
        let mut spns = std::collections::BTreeSet::new();
        for f in Fault::ALL {
            let (spn, fmi, red) = f.dtc();
            assert!(spns.insert(spn), "SPN {spn} twice");
            assert!((520_192..=524_287).contains(&spn), "proprietary range");
            let row = format!(
                "| `{}` ({}) | {spn} | {fmi} ({}) | amber{} |",
                f.name(),
                f as u8,
                fmi_text(fmi),
                if red { " + red stop" } else { "" }
            );
            assert!(doc.contains(&row), "docs/contracts.md lacks the row {row}");
        }
    }
}
