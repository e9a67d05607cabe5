//! [`BusMap`]: the one dispatcher from CAN frames to typed messages, and from typed messages
//! to frames, built from a validated [`BusConfig`]. The gateway and the plant's virtual ECUs
//! both use it, so they cannot disagree on which id means what.
//!
//! Classification keys on (PGN, source address), plus the destination for TSC1. A J1939 frame
//! that matches nothing configured is [`BusMessage::Foreign`] (another ECU on a shared bus);
//! a frame that matches but does not decode is an error, for the caller to count.

use crate::Joint;
use crate::config::BusConfig;
use crate::encoder::{EncoderFrame, EncoderStatus, SwingReading};
use crate::engine::{Eec1, PGN_EEC1, PGN_TSC1, Tsc1};
use crate::error::{ConfigError, DecodeError};
use crate::frame::CanFrame;
use crate::inclinometer::{self, SlopeReading};
use crate::j1939::{J1939Id, Tx};
use crate::payload::PayloadCommand;
use crate::valve::{
    EstimatedFlow, FailSafeMode, MAX_SECTION, PGN_COMMAND_BASE, PGN_ESTIMATED_FLOW_BASE,
    ValveCommand,
};

/// The two slope sensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Inclinometer {
    /// On the boom.
    Boom,
    /// On the arm.
    Arm,
}

/// A classified frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BusMessage {
    /// A slope reading from one of the inclinometers.
    Slope {
        /// Which sensor.
        sensor: Inclinometer,
        /// The reading.
        reading: SlopeReading,
    },
    /// A swing encoder reading, in joint units.
    Swing(SwingReading),
    /// A valve command from the gateway.
    ValveCommand {
        /// The joint whose section it addresses.
        joint: Joint,
        /// The command.
        command: ValveCommand,
    },
    /// An estimated-flow report from the valve driver.
    EstimatedFlow {
        /// The joint whose section it reports.
        joint: Joint,
        /// The report.
        flow: EstimatedFlow,
    },
    /// A TSC1 from the gateway to the engine (checksum verified; counter continuity is
    /// [`crate::engine::Tsc1Monitor`]'s job, as it needs state).
    Tsc1(Tsc1),
    /// Engine speed report.
    Eec1(Eec1),
    /// Simulation payload command from the gateway.
    Payload(PayloadCommand),
    /// A well-formed J1939 frame nobody here is configured for.
    Foreign(J1939Id),
}

/// Frame ↔ message map for one machine.
#[derive(Debug, Clone, Copy)]
pub struct BusMap {
    cfg: BusConfig,
    /// Joint per valve section, `None` for unused sections.
    joint_of_section: [Option<Joint>; 16],
}

impl BusMap {
    /// Validates `cfg` and builds the map.
    ///
    /// # Errors
    /// [`ConfigError`] from [`BusConfig::validate`].
    pub fn new(cfg: BusConfig) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let mut joint_of_section = [None; 16];
        for j in Joint::ALL {
            joint_of_section[usize::from(Self::section_in(&cfg, j))] = Some(j);
        }
        Ok(Self {
            cfg,
            joint_of_section,
        })
    }

    /// The configuration it was built from.
    #[must_use]
    pub const fn config(&self) -> &BusConfig {
        &self.cfg
    }

    const fn section_in(cfg: &BusConfig, j: Joint) -> u8 {
        match j {
            Joint::Swing => cfg.valves.swing_section,
            Joint::Boom => cfg.valves.boom_section,
            Joint::Arm => cfg.valves.arm_section,
        }
    }

    /// Valve section number of a joint.
    #[must_use]
    pub const fn section(&self, j: Joint) -> u8 {
        Self::section_in(&self.cfg, j)
    }

    /// Classifies and decodes one frame. Allocation-free; never panics.
    ///
    /// # Errors
    /// [`DecodeError::NotExtended`] for an 11-bit frame; any decoding error of a frame whose
    /// PGN and source say it is one of ours.
    pub fn classify(&self, frame: &CanFrame) -> Result<BusMessage, DecodeError> {
        let id = J1939Id::from_frame(frame)?;
        let (pgn, sa) = (id.pgn(), id.source());
        let c = &self.cfg;
        let incl = [
            (Inclinometer::Boom, &c.boom_inclinometer),
            (Inclinometer::Arm, &c.arm_inclinometer),
        ];
        for (sensor, ic) in incl {
            if sa == ic.source_address && pgn == ic.message.pgn() {
                let reading = inclinometer::decode(ic.message, frame)?;
                return Ok(BusMessage::Slope { sensor, reading });
            }
        }
        if sa == c.swing_encoder.source_address && pgn == c.swing_encoder.pgn {
            let raw = EncoderFrame::decode(frame, pgn)?;
            return Ok(BusMessage::Swing(c.swing_encoder.reading(&raw)));
        }
        if sa == c.gateway_address
            && (PGN_COMMAND_BASE..=PGN_COMMAND_BASE + u32::from(MAX_SECTION)).contains(&pgn)
            && let Some(joint) = self.joint_of_section[(pgn - PGN_COMMAND_BASE) as usize]
        {
            let (_, command) = ValveCommand::decode(frame)?;
            return Ok(BusMessage::ValveCommand { joint, command });
        }
        if sa == c.valves.source_address
            && (PGN_ESTIMATED_FLOW_BASE..=PGN_ESTIMATED_FLOW_BASE + u32::from(MAX_SECTION))
                .contains(&pgn)
            && let Some(joint) = self.joint_of_section[(pgn - PGN_ESTIMATED_FLOW_BASE) as usize]
        {
            let (_, flow) = EstimatedFlow::decode(frame)?;
            return Ok(BusMessage::EstimatedFlow { joint, flow });
        }
        if pgn == PGN_TSC1
            && sa == c.gateway_address
            && id.destination() == Some(c.engine.source_address)
        {
            let (_, tsc1) = Tsc1::decode(frame)?;
            return Ok(BusMessage::Tsc1(tsc1));
        }
        if pgn == PGN_EEC1 && sa == c.engine.source_address {
            return Ok(BusMessage::Eec1(Eec1::decode(frame)?));
        }
        if pgn == c.payload.pgn && sa == c.gateway_address {
            return Ok(BusMessage::Payload(PayloadCommand::decode(frame, pgn)?));
        }
        Ok(BusMessage::Foreign(id))
    }

    /// `true` if `frame` carries the gateway's source address on one of the gateway's
    /// command PGNs: a valve command for any section (mapped or not), a TSC1 to any
    /// destination, the payload command. Whether it decodes does not matter: the gateway
    /// receiving such a frame means another node is commanding in its name. Never panics.
    #[must_use]
    pub fn is_gateway_command(&self, frame: &CanFrame) -> bool {
        let Ok(id) = J1939Id::from_frame(frame) else {
            return false;
        };
        let pgn = id.pgn();
        id.source() == self.cfg.gateway_address
            && ((PGN_COMMAND_BASE..=PGN_COMMAND_BASE + u32::from(MAX_SECTION)).contains(&pgn)
                || pgn == PGN_TSC1
                || pgn == self.cfg.payload.pgn)
    }

    const fn gateway_tx(&self, priority: u8) -> Tx {
        Tx {
            priority,
            source: self.cfg.gateway_address,
        }
    }

    /// A slope frame as the configured sensor sends it (plant side).
    #[must_use]
    pub fn encode_slope(&self, sensor: Inclinometer, reading: &SlopeReading) -> CanFrame {
        let ic = match sensor {
            Inclinometer::Boom => &self.cfg.boom_inclinometer,
            Inclinometer::Arm => &self.cfg.arm_inclinometer,
        };
        let tx = Tx {
            priority: ic.priority,
            source: ic.source_address,
        };
        inclinometer::encode(ic.message, reading, tx)
    }

    /// The swing encoder's frame at multi-turn angle `angle_rad` and rate `speed_rad_s`
    /// (plant side; direction, zero offset and scales from the config).
    #[must_use]
    pub fn encode_swing(
        &self,
        angle_rad: f64,
        speed_rad_s: f64,
        status: EncoderStatus,
    ) -> CanFrame {
        let e = &self.cfg.swing_encoder;
        let raw = e.frame_for(angle_rad, speed_rad_s, status);
        raw.encode(
            e.pgn,
            Tx {
                priority: e.priority,
                source: e.source_address,
            },
        )
    }

    /// A valve command frame for `joint` (gateway side), always with fail-safe block.
    #[must_use]
    pub fn encode_valve_command(&self, joint: Joint, command: &ValveCommand) -> CanFrame {
        // Whatever the caller built, the valves are told to block if commands stop.
        let command = ValveCommand {
            fail_safe: FailSafeMode::Block,
            ..*command
        };
        command.encode(
            self.section(joint),
            self.gateway_tx(self.cfg.valves.command_priority),
        )
    }

    /// The valve command frame for normalised command `u` on `joint`, fail-safe block.
    #[must_use]
    pub fn encode_u(&self, joint: Joint, u: f64) -> CanFrame {
        self.encode_valve_command(joint, &ValveCommand::from_u(u, FailSafeMode::Block))
    }

    /// An estimated-flow frame for `joint` (plant side).
    #[must_use]
    pub fn encode_estimated_flow(&self, joint: Joint, flow: &EstimatedFlow) -> CanFrame {
        let tx = Tx {
            priority: self.cfg.valves.estimated_flow_priority,
            source: self.cfg.valves.source_address,
        };
        flow.encode(self.section(joint), tx)
    }

    /// A TSC1 frame to the engine (gateway side).
    #[must_use]
    pub fn encode_tsc1(&self, tsc1: &Tsc1) -> CanFrame {
        tsc1.encode(
            self.cfg.engine.source_address,
            self.gateway_tx(self.cfg.engine.tsc1_priority),
        )
    }

    /// A speed request at `rpm` with the configured override priority.
    #[must_use]
    pub fn encode_speed_request(&self, rpm: f64, counter: u8) -> CanFrame {
        self.encode_tsc1(&Tsc1::speed(
            rpm,
            self.cfg.engine.override_priority,
            counter,
        ))
    }

    /// An EEC1 frame (plant side).
    #[must_use]
    pub fn encode_eec1(&self, eec1: &Eec1) -> CanFrame {
        eec1.encode(Tx {
            priority: self.cfg.engine.eec1_priority,
            source: self.cfg.engine.source_address,
        })
    }

    /// A payload frame (gateway or test side).
    #[must_use]
    pub fn encode_payload(&self, cmd: &PayloadCommand) -> CanFrame {
        cmd.encode(
            self.cfg.payload.pgn,
            self.gateway_tx(self.cfg.payload.priority),
        )
    }

    /// The safe state as frames, in send order: every section Block with zero flow (swing,
    /// boom, arm), then a TSC1 release (override off) with rolling counter `counter`.
    #[must_use]
    pub fn safe_state(&self, counter: u8) -> [CanFrame; 4] {
        let safe = ValveCommand::SAFE;
        [
            self.encode_valve_command(Joint::Swing, &safe),
            self.encode_valve_command(Joint::Boom, &safe),
            self.encode_valve_command(Joint::Arm, &safe),
            self.encode_tsc1(&Tsc1::release(self.cfg.engine.override_priority, counter)),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inclinometer::InclinometerKind;
    use crate::j1939::Param;
    use crate::valve::ValveState;

    fn cfg_fail_safe() -> crate::valve::FailSafeMode {
        BusConfig::default().valves.fail_safe
    }

    fn map() -> BusMap {
        BusMap::new(BusConfig::default()).unwrap()
    }

    #[test]
    fn classifies_every_message_of_the_default_bus() {
        let m = map();
        // SSI2 from the boom sensor 0xE2: 0x0CF029E2 (see inclinometer tests for the bytes).
        let f = CanFrame::new_extended(
            0x0CF0_29E2,
            &[0x00, 0x00, 0x82, 0x00, 0x40, 0x7A, 0x00, 0x14],
        )
        .unwrap();
        assert!(matches!(
            m.classify(&f),
            Ok(BusMessage::Slope {
                sensor: Inclinometer::Boom,
                ..
            })
        ));
        let f = CanFrame::new_extended(
            0x0CF0_29E3,
            &[0x00, 0x00, 0x82, 0x00, 0x40, 0x7A, 0x00, 0x14],
        )
        .unwrap();
        assert!(matches!(
            m.classify(&f),
            Ok(BusMessage::Slope {
                sensor: Inclinometer::Arm,
                ..
            })
        ));
        // SSI (not configured kind) from the boom sensor: foreign, not misread.
        let f = CanFrame::new_extended(0x0CF0_13E2, &[0; 8]).unwrap();
        assert!(matches!(m.classify(&f), Ok(BusMessage::Foreign(_))));
        // Swing: 0x18FFAAE4.
        let f = CanFrame::new_extended(0x18FF_AAE4, &[0x00, 0x10, 0, 0, 0, 0, 0, 0]).unwrap();
        match m.classify(&f).unwrap() {
            BusMessage::Swing(r) => {
                assert!((r.angle_rad - core::f64::consts::FRAC_PI_2).abs() < 1e-12)
            }
            other => panic!("{other:?}"),
        }
        // Valve command section 2 from the gateway = arm.
        let f = CanFrame::new_extended(
            0x0CFE_3227,
            &[0xFA, 0xFD, 0x32, 0x00, 0xFA, 0xFF, 0xFF, 0xFF],
        )
        .unwrap();
        match m.classify(&f).unwrap() {
            BusMessage::ValveCommand { joint, command } => {
                assert_eq!(joint, Joint::Arm);
                assert_eq!(command.to_u(), -1.0);
            }
            other => panic!("{other:?}"),
        }
        // Section 5 is not mapped: foreign.
        let f = CanFrame::new_extended(0x0CFE_3527, &[0; 8]).unwrap();
        assert!(matches!(m.classify(&f), Ok(BusMessage::Foreign(_))));
        // Estimated flow section 0 from 0x80 = swing.
        let f = CanFrame::new_extended(
            0x0CFE_1080,
            &[0x7D, 0x7D, 0x30, 0x1F, 0x50, 0x7A, 0xFF, 0xFF],
        )
        .unwrap();
        assert!(matches!(
            m.classify(&f),
            Ok(BusMessage::EstimatedFlow {
                joint: Joint::Swing,
                ..
            })
        ));
        // TSC1 1450 rpm.
        let f = CanFrame::new_extended(
            0x0C00_0027,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15],
        )
        .unwrap();
        assert!(
            matches!(m.classify(&f), Ok(BusMessage::Tsc1(t)) if t.requested_speed_rpm == Param::Valid(1450.0))
        );
        // TSC1 to another destination (0x01): foreign.
        let f = CanFrame::new_extended(
            0x0C00_0127,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15],
        )
        .unwrap();
        assert!(matches!(m.classify(&f), Ok(BusMessage::Foreign(_))));
        // EEC1.
        let f = CanFrame::new_extended(
            0x0CF0_0400,
            &[0xFF, 0xFF, 0xFF, 0xE8, 0x25, 0xFF, 0xFF, 0x7D],
        )
        .unwrap();
        assert!(matches!(m.classify(&f), Ok(BusMessage::Eec1(_))));
        // Payload.
        let f = CanFrame::new_extended(
            0x18FF_5027,
            &[0x01, 0xDC, 0x05, 0xF4, 0x01, 0xFF, 0xFF, 0xFF],
        )
        .unwrap();
        assert_eq!(
            m.classify(&f),
            Ok(BusMessage::Payload(PayloadCommand::Attach {
                mass_kg: 1500,
                ramp_ms: 500
            }))
        );
        // 11-bit: rejected.
        let f = CanFrame::new_standard(0x181, &[0; 8]).unwrap();
        assert_eq!(m.classify(&f), Err(DecodeError::NotExtended(0x181)));
        // Ours but malformed: an error, not foreign.
        let f = CanFrame::new_extended(0x0CF0_29E2, &[0; 4]).unwrap();
        assert_eq!(
            m.classify(&f),
            Err(DecodeError::Length {
                expected: 8,
                found: 4
            })
        );
    }

    #[test]
    fn encoders_and_classifier_agree_on_a_remapped_bus() {
        let mut cfg = BusConfig::default();
        cfg.valves.swing_section = 7;
        cfg.valves.boom_section = 3;
        cfg.valves.arm_section = 0;
        cfg.boom_inclinometer.message = InclinometerKind::Ssi;
        cfg.gateway_address = 0x10;
        cfg.engine.source_address = 0x01;
        let m = BusMap::new(cfg).unwrap();
        for (i, j) in Joint::ALL.into_iter().enumerate() {
            let u = 0.25 * (i as f64 + 1.0) * if i == 1 { -1.0 } else { 1.0 };
            match m.classify(&m.encode_u(j, u)).unwrap() {
                BusMessage::ValveCommand { joint, command } => {
                    assert_eq!(joint, j);
                    assert!((command.to_u() - u).abs() < 1e-4);
                }
                other => panic!("{other:?}"),
            }
            let ef = EstimatedFlow::from_u(u, cfg.valves.fail_safe);
            assert!(
                matches!(m.classify(&m.encode_estimated_flow(j, &ef)), Ok(BusMessage::EstimatedFlow { joint, .. }) if joint == j)
            );
        }
        let r = SlopeReading::new(0.3, -0.1, 10.0);
        match m.classify(&m.encode_slope(Inclinometer::Boom, &r)).unwrap() {
            BusMessage::Slope { sensor, reading } => {
                assert_eq!(sensor, Inclinometer::Boom);
                assert!((reading.pitch.usable().unwrap() - 0.3).abs() < 1e-4);
                assert!(reading.pitch_rate.is_some(), "SSI carries the pitch rate");
            }
            other => panic!("{other:?}"),
        }
        assert!(matches!(
            m.classify(&m.encode_speed_request(1750.0, 3)),
            Ok(BusMessage::Tsc1(_))
        ));
        assert!(matches!(
            m.classify(&m.encode_eec1(&Eec1::speed(1750.0))),
            Ok(BusMessage::Eec1(_))
        ));
        match m
            .classify(&m.encode_swing(1.0, 0.1, EncoderStatus::Ok))
            .unwrap()
        {
            BusMessage::Swing(s) => assert!((s.angle_rad - 1.0).abs() < 1e-3),
            other => panic!("{other:?}"),
        }
        let p = PayloadCommand::Release { ramp_ms: 100 };
        assert_eq!(
            m.classify(&m.encode_payload(&p)),
            Ok(BusMessage::Payload(p))
        );
    }

    // Issue 13, finding 2: whatever command it is handed, the gateway never tells a valve to
    // float (or "don't care") if commands stop.
    #[test]
    fn commands_always_carry_fail_safe_block() {
        let m = map();
        let float = ValveCommand::from_u(0.5, FailSafeMode::Float);
        let sent = m.encode_valve_command(Joint::Boom, &float);
        let Ok(BusMessage::ValveCommand { command, .. }) = m.classify(&sent) else {
            panic!("not a valve command");
        };
        assert_eq!(command.fail_safe, FailSafeMode::Block);
        assert_eq!(command.state, ValveState::Extend);
        let mut frames = m.safe_state(0)[..3].to_vec();
        frames.push(m.encode_u(Joint::Arm, -0.3));
        for f in frames {
            let Ok(BusMessage::ValveCommand { command, .. }) = m.classify(&f) else {
                panic!("not a valve command");
            };
            assert_eq!(command.fail_safe, FailSafeMode::Block);
        }
    }

    #[test]
    fn safe_state_blocks_every_section_and_releases_the_engine() {
        let m = map();
        let frames = m.safe_state(4);
        for (f, j) in frames[..3].iter().zip(Joint::ALL) {
            match m.classify(f).unwrap() {
                BusMessage::ValveCommand { joint, command } => {
                    assert_eq!(joint, j);
                    assert_eq!(command.state, ValveState::Block);
                    assert_eq!(command.to_u(), 0.0);
                }
                other => panic!("{other:?}"),
            }
        }
        // Golden bytes of the section 1 block frame: flow 0, mode 0xFD, 0x30, hr 0.
        assert_eq!(frames[1].id(), 0x0CFE_3127);
        assert_eq!(
            frames[1].data(),
            &[0x00, 0xFD, 0x30, 0x00, 0x00, 0xFF, 0xFF, 0xFF]
        );
        match m.classify(&frames[3]).unwrap() {
            BusMessage::Tsc1(t) => {
                assert_eq!(t.override_mode, crate::engine::OverrideMode::Disabled);
                assert_eq!(t.counter, 4);
            }
            other => panic!("{other:?}"),
        }
    }

    proptest::proptest! {
        #[test]
        fn encoders_never_panic_on_any_float(a in proptest::num::f64::ANY, b in proptest::num::f64::ANY, c in proptest::num::u8::ANY) {
            // Includes NaN, ±inf, subnormals and huge values; debug builds check overflow.
            let m = map();
            for j in Joint::ALL {
                let f = m.encode_u(j, a);
                proptest::prop_assert!(m.classify(&f).is_ok());
                let _ = m.encode_estimated_flow(j, &EstimatedFlow::from_u(b, cfg_fail_safe()));
            }
            let _ = m.encode_swing(a, b, EncoderStatus::Ok);
            let _ = m.encode_slope(Inclinometer::Arm, &SlopeReading::new(a, b, a));
            let _ = m.encode_speed_request(a, c);
            let _ = m.encode_eec1(&Eec1::speed(b));
        }

        #[test]
        fn classify_never_panics(id in 0u32..=0x1FFF_FFFF, ext in proptest::bool::ANY, data in proptest::collection::vec(proptest::num::u8::ANY, 0..=8)) {
            let m = map();
            if let Ok(f) = CanFrame::new(if ext { id } else { id & 0x7FF }, ext, &data) {
                let _ = m.classify(&f);
            }
        }
    }
    // Issue 13, finding 11.
    #[test]
    fn gateway_commands_are_recognised_whether_or_not_they_decode() {
        let m = BusMap::new(BusConfig::default()).unwrap();
        for f in m.safe_state(3) {
            assert!(m.is_gateway_command(&f), "{f:?}");
        }
        let p = m.encode_payload(&PayloadCommand::Release { ramp_ms: 10 });
        assert!(m.is_gateway_command(&p));
        // Short valve command, unmapped section 9, TSC1 to another destination.
        for id in [0x0CFE_3127u32, 0x0CFE_3927, 0x0C00_0527] {
            let f = CanFrame::new(id, true, &[0, 1, 2]).unwrap();
            assert!(m.is_gateway_command(&f), "{id:#x}");
        }
        // Other sources, other PGNs, 11-bit frames.
        for (id, ext) in [
            (0x0CFE_3128u32, true),
            (0x18EE_FF27, true),
            (0x0CFE_1080, true),
            (0x027, false),
        ] {
            let f = CanFrame::new(id, ext, &[0; 8]).unwrap();
            assert!(!m.is_gateway_command(&f), "{id:#x}");
        }
    }
}
