//! Simulation-only grapple payload message (proprietary B, default PGN 0xFF50 from the
//! gateway). Real machines never see it; the simulated plant attaches or releases its grapple
//! load when it does, so tests and the gateway's task markers can script a pick-and-place.
//!
//! Layout (this project's, documented in `configs/excavator.dbc` as `SIM_Payload`): byte 1
//! command (0 release, 1 attach); bytes 2–3 mass, 1 kg/bit (0..=64255 kg; 0xFFFF on release);
//! bytes 4–5 ramp time, 1 ms/bit (the load is applied or removed linearly over it, so the plant
//! sees no step force); bytes 6–8 0xFF.

use crate::error::DecodeError;
use crate::frame::CanFrame;
use crate::j1939::{self, Tx};

/// Default PGN of the payload message.
pub const PGN_PAYLOAD_DEFAULT: u32 = 0xFF50;
/// Largest mass the message carries, kg.
pub const MAX_MASS_KG: u16 = 0xFAFF;

/// Attach or release the grapple load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PayloadCommand {
    /// Attach a load of `mass_kg`, ramped in over `ramp_ms`.
    Attach {
        /// Load mass, kg.
        mass_kg: u16,
        /// Ramp time, ms.
        ramp_ms: u16,
    },
    /// Release the load over `ramp_ms`.
    Release {
        /// Ramp time, ms.
        ramp_ms: u16,
    },
}

impl PayloadCommand {
    /// Decodes the message (the PGN is configurable, so it is passed in).
    ///
    /// # Errors
    /// [`DecodeError`] for an 11-bit id, another PGN, a length other than 8, an unknown command
    /// byte or an attach mass outside the valid range.
    pub fn decode(frame: &CanFrame, pgn: u32) -> Result<Self, DecodeError> {
        j1939::expect(frame, pgn)?;
        let d = frame.data_padded();
        let mass = j1939::le16(d, 1);
        let ramp_ms = j1939::le16(d, 3) as u16;
        match d[0] {
            0 => Ok(Self::Release { ramp_ms }),
            1 if mass <= u32::from(MAX_MASS_KG) => Ok(Self::Attach {
                mass_kg: mass as u16,
                ramp_ms,
            }),
            1 => Err(DecodeError::InvalidField {
                field: "SIM_PayloadMass",
                raw: mass,
            }),
            other => Err(DecodeError::InvalidField {
                field: "SIM_PayloadCommand",
                raw: u32::from(other),
            }),
        }
    }

    /// Encodes the message; an attach mass above 64255 kg saturates.
    #[must_use]
    pub fn encode(&self, pgn: u32, tx: Tx) -> CanFrame {
        let mut d = [0xFFu8; 8];
        match *self {
            Self::Attach { mass_kg, ramp_ms } => {
                d[0] = 1;
                j1939::put_le16(&mut d, 1, u32::from(mass_kg.min(MAX_MASS_KG)));
                j1939::put_le16(&mut d, 3, u32::from(ramp_ms));
            }
            Self::Release { ramp_ms } => {
                d[0] = 0;
                j1939::put_le16(&mut d, 3, u32::from(ramp_ms));
            }
        }
        tx.pdu2(pgn).frame(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GW: Tx = Tx {
        priority: 6,
        source: 0x27,
    };

    #[test]
    fn hand_vectors() {
        // Attach 1500 kg = 0x05DC -> DC 05, ramp 500 ms = 0x01F4 -> F4 01.
        // id: prio 6 -> 0x18, PGN 0xFF50, SA 0x27 -> 0x18FF5027.
        let a = CanFrame::new_extended(
            0x18FF_5027,
            &[0x01, 0xDC, 0x05, 0xF4, 0x01, 0xFF, 0xFF, 0xFF],
        )
        .unwrap();
        let cmd = PayloadCommand::Attach {
            mass_kg: 1500,
            ramp_ms: 500,
        };
        assert_eq!(cmd.encode(PGN_PAYLOAD_DEFAULT, GW), a);
        assert_eq!(PayloadCommand::decode(&a, PGN_PAYLOAD_DEFAULT), Ok(cmd));
        // Release, ramp 200 ms = 0x00C8; mass field all ones.
        let r = CanFrame::new_extended(
            0x18FF_5027,
            &[0x00, 0xFF, 0xFF, 0xC8, 0x00, 0xFF, 0xFF, 0xFF],
        )
        .unwrap();
        assert_eq!(
            PayloadCommand::Release { ramp_ms: 200 }.encode(PGN_PAYLOAD_DEFAULT, GW),
            r
        );
        assert_eq!(
            PayloadCommand::decode(&r, PGN_PAYLOAD_DEFAULT),
            Ok(PayloadCommand::Release { ramp_ms: 200 })
        );
    }

    #[test]
    fn rejects_unknown_command_and_mass_indicator() {
        let bad =
            CanFrame::new_extended(0x18FF_5027, &[0x02, 0, 0, 0, 0, 0xFF, 0xFF, 0xFF]).unwrap();
        assert_eq!(
            PayloadCommand::decode(&bad, PGN_PAYLOAD_DEFAULT),
            Err(DecodeError::InvalidField {
                field: "SIM_PayloadCommand",
                raw: 2
            })
        );
        let na = CanFrame::new_extended(0x18FF_5027, &[0x01, 0xFF, 0xFF, 0, 0, 0xFF, 0xFF, 0xFF])
            .unwrap();
        assert!(PayloadCommand::decode(&na, PGN_PAYLOAD_DEFAULT).is_err());
    }

    proptest::proptest! {
        #[test]
        fn round_trip(mass in 0u16..=MAX_MASS_KG, ramp in proptest::num::u16::ANY, attach in proptest::bool::ANY, pgn in 0xFF00u32..=0xFFFF) {
            let c = if attach { PayloadCommand::Attach { mass_kg: mass, ramp_ms: ramp } } else { PayloadCommand::Release { ramp_ms: ramp } };
            proptest::prop_assert_eq!(PayloadCommand::decode(&c.encode(pgn, GW), pgn), Ok(c));
        }
    }
}
