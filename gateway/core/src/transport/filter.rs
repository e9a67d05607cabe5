//! Pure pieces of the SocketCAN transport: the receive filters derived from the [`BusMap`],
//! and the decoding of kernel error frames into bus conditions.
//!
//! Kept apart from the socket code so they are unit-tested without a CAN interface.
//! Constants are those of `<linux/can.h>` and `<linux/can/error.h>`.

use drivers::BusMap;
use drivers::claim::{PGN_ADDRESS_CLAIMED, PGN_REQUEST};
use drivers::dm1::PGN_DM1;
use drivers::engine::{PGN_EEC1, PGN_TSC1};
use drivers::tp::{PGN_TP_CM, PGN_TP_DT};
use drivers::valve::{MAX_SECTION, PGN_COMMAND_BASE, PGN_ESTIMATED_FLOW_BASE};

/// `CAN_EFF_FLAG`: the id is 29 bits.
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// `CAN_RTR_FLAG`.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// `CAN_ERR_FLAG`: an error frame.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// `CAN_ERR_MASK`: every error class.
pub const CAN_ERR_MASK: u32 = 0x1FFF_FFFF;

/// TX timeout (by netdevice driver).
pub const CAN_ERR_TX_TIMEOUT: u32 = 0x001;
/// Lost arbitration.
pub const CAN_ERR_LOSTARB: u32 = 0x002;
/// Controller problems, detail in `data[1]`.
pub const CAN_ERR_CRTL: u32 = 0x004;
/// Protocol violations, detail in `data[2..=3]`.
pub const CAN_ERR_PROT: u32 = 0x008;
/// Transceiver status, detail in `data[4]`.
pub const CAN_ERR_TRX: u32 = 0x010;
/// No ACK on transmission.
pub const CAN_ERR_ACK: u32 = 0x020;
/// Bus off.
pub const CAN_ERR_BUSOFF: u32 = 0x040;
/// Bus error.
pub const CAN_ERR_BUSERROR: u32 = 0x080;
/// Controller restarted.
pub const CAN_ERR_RESTARTED: u32 = 0x100;
/// TX/RX error counters in `data[6..=7]`.
pub const CAN_ERR_CNT: u32 = 0x200;

/// `data[1]` bits of a controller-problem error frame.
const CRTL_RX_OVERFLOW: u8 = 0x01;
const CRTL_TX_OVERFLOW: u8 = 0x02;
const CRTL_RX_WARNING: u8 = 0x04;
const CRTL_TX_WARNING: u8 = 0x08;
const CRTL_RX_PASSIVE: u8 = 0x10;
const CRTL_TX_PASSIVE: u8 = 0x20;
const CRTL_ACTIVE: u8 = 0x40;

/// The error classes the gateway subscribes to: everything that says the bus or the
/// controller is in trouble. Lost arbitration is left out: on a shared J1939 bus it is
/// normal traffic, not a fault.
pub const ERROR_FILTER_MASK: u32 = CAN_ERR_TX_TIMEOUT
    | CAN_ERR_CRTL
    | CAN_ERR_PROT
    | CAN_ERR_TRX
    | CAN_ERR_ACK
    | CAN_ERR_BUSOFF
    | CAN_ERR_BUSERROR
    | CAN_ERR_RESTARTED;

/// J1939 fields a filter keys on: PGN (with EDP/DP) and source address, any priority.
const J1939_PGN_SA_MASK: u32 = 0x03FF_FFFF;

// The valve-command filter leaves the low nibble of PS free: sections 0..=15.
const _: () = assert!(PGN_COMMAND_BASE & 0xF == 0 && MAX_SECTION == 0xF);

/// One `CAN_RAW_FILTER` entry: a frame passes if `frame_id & mask == id & mask`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RawFilter {
    /// `can_id` (with `CAN_EFF_FLAG`).
    pub id: u32,
    /// `can_mask` (with `CAN_EFF_FLAG`, so 11-bit frames never match).
    pub mask: u32,
}

fn j1939(pgn: u32, source: u8) -> RawFilter {
    RawFilter {
        id: CAN_EFF_FLAG | (pgn << 8) | u32::from(source),
        mask: CAN_EFF_FLAG | J1939_PGN_SA_MASK,
    }
}

/// The frames the gateway reads: both inclinometers (their configured message), the swing
/// encoder, the valve driver's estimated flow for the three mapped sections, EEC1 from
/// the engine, and every frame on the gateway's own command PGNs (valve command of any
/// section, TSC1 to any destination, payload) that carries the gateway's source address.
/// The socket does not receive its own frames (`CAN_RAW_RECV_OWN_MSGS` stays off, the
/// kernel default, which [`super::socketcan`] sets explicitly), so one of those arriving is a
/// second node commanding in our name: the core trips `foreign_commander`. J1939 network
/// management from any address to any destination (Address Claimed / Cannot Claim, PGN 60928,
/// so contention and every device's claim are seen; Request, PGN 59904), and the DM1 of the
/// valve driver and the engine with their BAM transport (TP.CM, TP.DT) pass too. Everything
/// else on the bus (other ECUs) is dropped in the kernel, so it costs no wake-up. Every entry
/// also requires `CAN_EFF_FLAG`.
#[must_use]
pub fn rx_filters(map: &BusMap) -> [RawFilter; 18] {
    let c = map.config();
    let flow = |j: drivers::Joint| {
        j1939(
            PGN_ESTIMATED_FLOW_BASE + u32::from(map.section(j)),
            c.valves.source_address,
        )
    };
    [
        j1939(
            c.boom_inclinometer.message.pgn(),
            c.boom_inclinometer.source_address,
        ),
        j1939(
            c.arm_inclinometer.message.pgn(),
            c.arm_inclinometer.source_address,
        ),
        j1939(c.swing_encoder.pgn, c.swing_encoder.source_address),
        flow(drivers::Joint::Swing),
        flow(drivers::Joint::Boom),
        flow(drivers::Joint::Arm),
        j1939(PGN_EEC1, c.engine.source_address),
        // Valve commands for sections 0..=15 (PGN 0xFE30..=0xFE3F: the low nibble of PS is
        // free) from our address.
        RawFilter {
            id: CAN_EFF_FLAG | (PGN_COMMAND_BASE << 8) | u32::from(c.gateway_address),
            mask: CAN_EFF_FLAG | (J1939_PGN_SA_MASK & !(u32::from(MAX_SECTION) << 8)),
        },
        // TSC1 (PGN 0, PDU1) from our address to any destination (PS free).
        RawFilter {
            id: CAN_EFF_FLAG | (PGN_TSC1 << 8) | u32::from(c.gateway_address),
            mask: CAN_EFF_FLAG | (J1939_PGN_SA_MASK & !0xFF00),
        },
        j1939(c.payload.pgn, c.gateway_address),
        // PDU1 network management: PF only (any destination, any source).
        any_source_pdu1(PGN_ADDRESS_CLAIMED),
        any_source_pdu1(PGN_REQUEST),
        j1939(PGN_DM1, c.valves.source_address),
        j1939(PGN_DM1, c.engine.source_address),
        pdu1_from(PGN_TP_CM, c.valves.source_address),
        pdu1_from(PGN_TP_DT, c.valves.source_address),
        pdu1_from(PGN_TP_CM, c.engine.source_address),
        pdu1_from(PGN_TP_DT, c.engine.source_address),
    ]
}

/// A PDU1 PGN (its PF, with DP/EDP) from any source to any destination.
fn any_source_pdu1(pgn: u32) -> RawFilter {
    RawFilter {
        id: CAN_EFF_FLAG | (pgn << 8),
        mask: CAN_EFF_FLAG | (J1939_PGN_SA_MASK & !0xFFFF),
    }
}

/// A PDU1 PGN from `source` to any destination.
fn pdu1_from(pgn: u32, source: u8) -> RawFilter {
    RawFilter {
        id: CAN_EFF_FLAG | (pgn << 8) | u32::from(source),
        mask: CAN_EFF_FLAG | (J1939_PGN_SA_MASK & !0xFF00),
    }
}

/// `true` if a frame with SocketCAN id word `id_word` passes `filters` (the kernel's rule).
#[must_use]
pub fn passes(filters: &[RawFilter], id_word: u32) -> bool {
    filters.iter().any(|f| id_word & f.mask == f.id & f.mask)
}

/// A condition of the bus or of the CAN controller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BusCondition {
    /// Error counters below 96 again (controller back to error-active).
    ErrorActive,
    /// An error counter reached 96.
    ErrorWarning,
    /// An error counter reached 128: the controller only sends passive error flags.
    ErrorPassive,
    /// The transmit error counter passed 255: the controller is off the bus.
    BusOff,
    /// The controller was restarted after a bus-off (`restart-ms` or `ip link ... restart`).
    Restarted,
    /// The controller or driver dropped received frames.
    RxOverflow,
    /// The controller or driver dropped frames to send.
    TxOverflow,
    /// A transmission failed: no ACK, or the driver's TX timeout.
    TxFailed,
    /// Protocol violations, transceiver faults, bus errors.
    BusError,
    /// The interface is down or stopped (netlink state, or `ENETDOWN` on a socket).
    Down,
}

impl BusCondition {
    const ALL: [Self; 10] = [
        Self::ErrorActive,
        Self::ErrorWarning,
        Self::ErrorPassive,
        Self::BusOff,
        Self::Restarted,
        Self::RxOverflow,
        Self::TxOverflow,
        Self::TxFailed,
        Self::BusError,
        Self::Down,
    ];

    const fn bit(self) -> u16 {
        1 << self as u16
    }

    /// `snake_case` name, as in the logs.
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::ErrorActive => "error_active",
            Self::ErrorWarning => "error_warning",
            Self::ErrorPassive => "error_passive",
            Self::BusOff => "bus_off",
            Self::Restarted => "restarted",
            Self::RxOverflow => "rx_overflow",
            Self::TxOverflow => "tx_overflow",
            Self::TxFailed => "tx_failed",
            Self::BusError => "bus_error",
            Self::Down => "down",
        }
    }

    /// The core's view of the condition, if it has one. An interface that is down cannot
    /// send: for the core it is a bus-off (latched until an operator reset). Protocol and
    /// transceiver errors have no core event: they are counted by the transport, and their
    /// consequence (error-passive, bus-off) arrives as its own condition.
    #[must_use]
    pub const fn bus_event(self) -> Option<crate::record::BusEvent> {
        use crate::record::BusEvent as E;
        Some(match self {
            Self::ErrorActive => E::ErrorActive,
            Self::ErrorWarning => E::ErrorWarning,
            Self::ErrorPassive => E::ErrorPassive,
            Self::BusOff | Self::Down => E::BusOff,
            Self::Restarted => E::Restarted,
            Self::RxOverflow => E::RxOverflow,
            Self::TxOverflow | Self::TxFailed => E::TxFailed,
            Self::BusError => return None,
        })
    }
}

/// The set of conditions one error frame reports (one frame may carry several classes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Conditions(u16);

impl Conditions {
    /// No condition.
    pub const NONE: Self = Self(0);

    /// Adds `c`.
    pub fn insert(&mut self, c: BusCondition) {
        self.0 |= c.bit();
    }

    /// `true` if `c` is in the set.
    #[must_use]
    pub const fn contains(self, c: BusCondition) -> bool {
        self.0 & c.bit() != 0
    }

    /// `true` for the empty set.
    #[must_use]
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// The conditions, most severe first (bus-off before restarted before the rest), so a
    /// consumer that handles them in order sees a bus-off before the restart that follows it.
    pub fn iter(self) -> impl Iterator<Item = BusCondition> {
        const ORDER: [BusCondition; 10] = [
            BusCondition::Down,
            BusCondition::BusOff,
            BusCondition::Restarted,
            BusCondition::ErrorPassive,
            BusCondition::ErrorWarning,
            BusCondition::ErrorActive,
            BusCondition::RxOverflow,
            BusCondition::TxOverflow,
            BusCondition::TxFailed,
            BusCondition::BusError,
        ];
        debug_assert_eq!(ORDER.len(), BusCondition::ALL.len());
        ORDER.into_iter().filter(move |c| self.contains(*c))
    }
}

/// Decodes an error frame: `error_bits` is the class field of the id (`id & CAN_ERR_MASK`),
/// `data` its eight detail bytes. Unknown bits are ignored; a frame with none of the known
/// classes yields [`Conditions::NONE`].
#[must_use]
pub fn classify_error(error_bits: u32, data: &[u8; 8]) -> Conditions {
    let mut c = Conditions::NONE;
    if error_bits & CAN_ERR_BUSOFF != 0 {
        c.insert(BusCondition::BusOff);
    }
    if error_bits & CAN_ERR_RESTARTED != 0 {
        c.insert(BusCondition::Restarted);
    }
    if error_bits & CAN_ERR_CRTL != 0 {
        let d = data[1];
        if d & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE) != 0 {
            c.insert(BusCondition::ErrorPassive);
        }
        if d & (CRTL_RX_WARNING | CRTL_TX_WARNING) != 0 {
            c.insert(BusCondition::ErrorWarning);
        }
        if d & CRTL_ACTIVE != 0 {
            c.insert(BusCondition::ErrorActive);
        }
        if d & CRTL_RX_OVERFLOW != 0 {
            c.insert(BusCondition::RxOverflow);
        }
        if d & CRTL_TX_OVERFLOW != 0 {
            c.insert(BusCondition::TxOverflow);
        }
    }
    if error_bits & (CAN_ERR_ACK | CAN_ERR_TX_TIMEOUT) != 0 {
        c.insert(BusCondition::TxFailed);
    }
    if error_bits & (CAN_ERR_PROT | CAN_ERR_TRX | CAN_ERR_BUSERROR) != 0 {
        c.insert(BusCondition::BusError);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use drivers::{BusConfig, Joint};

    fn map() -> BusMap {
        BusMap::new(BusConfig::default()).unwrap()
    }

    #[test]
    fn filters_pass_exactly_the_sensor_frames_of_the_default_bus() {
        let m = map();
        let f = rx_filters(&m);
        // Boom SSI2 from 0xE2 at priority 3 and at priority 6: both pass (priority ignored).
        assert!(passes(&f, CAN_EFF_FLAG | 0x0CF0_29E2));
        assert!(passes(&f, CAN_EFF_FLAG | 0x18F0_29E2));
        assert!(passes(&f, CAN_EFF_FLAG | 0x0CF0_29E3));
        // Swing encoder, estimated flow of sections 0..=2, EEC1.
        assert!(passes(&f, CAN_EFF_FLAG | 0x18FF_AAE4));
        for s in 0..3 {
            assert!(passes(&f, CAN_EFF_FLAG | 0x0CFE_1080 | (s << 8)));
        }
        assert!(passes(&f, CAN_EFF_FLAG | 0x0CF0_0400));
        // Not for us: section 3 flow, SSI from the boom (configured SSI2), EEC1 from another
        // ECU, the same id as an 11-bit frame.
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CFE_1380));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CF0_13E2));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CF0_0401));
        assert!(!passes(&f, 0x0E2));
    }

    // Issue 13, finding 11: frames with our own source address on the command PGNs come from
    // a second node (the kernel never loops our own frames back to our socket); they must
    // reach the core, which trips `foreign_commander`.
    #[test]
    fn filters_pass_commands_carrying_our_source_address() {
        let m = map();
        let f = rx_filters(&m);
        // Valve commands (PGN 0xFE30 + section) from 0x27: every section, any priority.
        for s in 0..16u32 {
            assert!(
                passes(&f, CAN_EFF_FLAG | 0x0CFE_3027 | (s << 8)),
                "section {s}"
            );
            assert!(
                passes(&f, CAN_EFF_FLAG | 0x18FE_3027 | (s << 8)),
                "section {s}"
            );
        }
        // TSC1 (PGN 0, PDU1) from 0x27 to the engine (0x00) and to any other destination.
        assert!(passes(&f, CAN_EFF_FLAG | 0x0C00_0027));
        assert!(passes(&f, CAN_EFF_FLAG | 0x0C00_0327));
        // The payload command from 0x27.
        let p = m.encode_payload(&drivers::payload::PayloadCommand::Release { ramp_ms: 100 });
        assert!(passes(&f, CAN_EFF_FLAG | p.id()), "{p:?}");
        // Every frame the gateway itself encodes would pass (so any copy of them that
        // arrives is seen).
        for fr in m.safe_state(0) {
            assert!(passes(&f, CAN_EFF_FLAG | fr.id()), "{fr:?}");
        }
        // The same PGNs from other addresses still do not wake the gateway, nor other PGNs
        // from 0x27, nor valve commands beyond the command range.
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CFE_3128));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0C00_0028));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x18FE_CA27));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CFE_4027));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CFE_2027));
        // A PDU1 frame whose PF is not 0 from 0x27 (PGN 0x0100 with a destination) does not pass.
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0C01_0027));
    }

    // Issue 16: network management from anyone, DM1 and its BAM from the valve driver and
    // the engine only.
    #[test]
    fn filters_pass_j1939_network_management_and_peer_diagnostics() {
        let f = rx_filters(&map());
        // Address Claimed from anyone (a contender for 0x27 included), to global or to us;
        // Cannot Claim from 254; a Request for 60928 from 254 to global, one to us.
        for id in [
            0x18EE_FF27,
            0x18EE_FF80,
            0x18EE_FFF9,
            0x18EE_27F9,
            0x18EE_FFFE,
            0x18EA_FFFE,
            0x18EA_27F9,
        ] {
            assert!(passes(&f, CAN_EFF_FLAG | id), "{id:#x}");
        }
        // DM1 single frame and BAM (TP.CM / TP.DT to global) from 0x80 and 0x00.
        for id in [
            0x18FE_CA80,
            0x18FE_CA00,
            0x1CEC_FF80,
            0x1CEB_FF80,
            0x1CEC_FF00,
            0x1CEB_FF00,
        ] {
            assert!(passes(&f, CAN_EFF_FLAG | id), "{id:#x}");
        }
        // Not: DM1 or BAM from an ECU the gateway does not read, another PDU1 PGN from anyone.
        for id in [0x18FE_CAE2, 0x1CEC_FFE2, 0x1CEB_FF42, 0x18EF_FF42] {
            assert!(!passes(&f, CAN_EFF_FLAG | id), "{id:#x}");
        }
    }

    #[test]
    fn filters_follow_a_remapped_bus() {
        let mut cfg = BusConfig::default();
        cfg.valves.swing_section = 7;
        cfg.valves.boom_section = 3;
        cfg.valves.arm_section = 0;
        cfg.boom_inclinometer.source_address = 0x50;
        let m = BusMap::new(cfg).unwrap();
        let f = rx_filters(&m);
        assert!(passes(&f, CAN_EFF_FLAG | 0x0CF0_2950));
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CF0_29E2));
        for s in [7u32, 3, 0] {
            assert!(passes(&f, CAN_EFF_FLAG | 0x0CFE_1080 | (s << 8)));
        }
        assert!(!passes(&f, CAN_EFF_FLAG | 0x0CFE_1180));
        // Every frame the plant's sensors would send through this map passes.
        let r = drivers::inclinometer::SlopeReading::new(0.2, 0.0, 10.0);
        for fr in [
            m.encode_slope(drivers::Inclinometer::Boom, &r),
            m.encode_slope(drivers::Inclinometer::Arm, &r),
            m.encode_swing(0.5, 0.0, drivers::encoder::EncoderStatus::Ok),
            m.encode_eec1(&drivers::engine::Eec1::speed(1450.0)),
        ] {
            assert!(passes(&f, CAN_EFF_FLAG | fr.id()), "{fr:?}");
        }
        let _ = Joint::ALL;
    }

    #[test]
    fn error_frames_map_to_conditions() {
        let d0 = [0u8; 8];
        let c = classify_error(CAN_ERR_BUSOFF, &d0);
        assert_eq!(c.iter().collect::<Vec<_>>(), [BusCondition::BusOff]);
        // The kernel's can_change_state(): CRTL | CNT with RX_PASSIVE|TX_PASSIVE in data[1].
        let mut d = [0u8; 8];
        d[1] = 0x30;
        d[6] = 130;
        let c = classify_error(CAN_ERR_CRTL | CAN_ERR_CNT, &d);
        assert_eq!(c.iter().collect::<Vec<_>>(), [BusCondition::ErrorPassive]);
        d[1] = 0x0C;
        assert!(classify_error(CAN_ERR_CRTL, &d).contains(BusCondition::ErrorWarning));
        d[1] = 0x40;
        assert!(classify_error(CAN_ERR_CRTL, &d).contains(BusCondition::ErrorActive));
        // Bus-off and restart in one frame: bus-off comes first.
        let c = classify_error(CAN_ERR_RESTARTED | CAN_ERR_BUSOFF, &d0);
        assert_eq!(
            c.iter().collect::<Vec<_>>(),
            [BusCondition::BusOff, BusCondition::Restarted]
        );
        assert!(classify_error(CAN_ERR_ACK, &d0).contains(BusCondition::TxFailed));
        assert!(classify_error(CAN_ERR_PROT, &d0).contains(BusCondition::BusError));
        assert_eq!(
            BusCondition::Down.bus_event(),
            Some(crate::record::BusEvent::BusOff)
        );
        assert_eq!(BusCondition::BusError.bus_event(), None);
        assert!(classify_error(CAN_ERR_LOSTARB, &d0).is_empty());
        assert!(classify_error(0x8000, &d0).is_empty());
    }
}
