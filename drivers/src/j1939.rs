//! SAE J1939 identifiers and parameter ranges.
//!
//! A 29-bit id is `priority(3) | EDP | DP | PF(8) | PS(8) | SA(8)`. PF < 240 is PDU1 and PS is
//! the destination address; PF >= 240 is PDU2 (broadcast) and PS is the group extension, part
//! of the PGN (J1939-21; recap in `research/protocols_and_safety.md` §1.1). This module also
//! owns the J1939-71 convention for the top of a parameter's raw range ("error" and "not
//! available" indicators), which every codec shares through [`Param`].

use crate::error::{DecodeError, IdError};
use crate::frame::CanFrame;

/// Global (broadcast) destination address.
pub const GLOBAL_ADDRESS: u8 = 0xFF;

/// A parsed or to-be-built J1939 identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct J1939Id {
    priority: u8,
    pgn: u32,
    destination: Option<u8>,
    source: u8,
}

impl J1939Id {
    /// Builds an identifier. PDU1 PGNs (PF < 240) take `Some(destination)` and must have a zero
    /// low byte; PDU2 PGNs take `None`.
    ///
    /// # Errors
    /// [`IdError`] for a priority above 7, a PGN above 18 bits, or a destination that does not
    /// match the PDU format.
    pub const fn new(
        priority: u8,
        pgn: u32,
        destination: Option<u8>,
        source: u8,
    ) -> Result<Self, IdError> {
        if priority > 7 {
            return Err(IdError::Priority(priority));
        }
        if pgn > 0x3_FFFF {
            return Err(IdError::PgnRange(pgn));
        }
        let pf = (pgn >> 8) & 0xFF;
        if pf < 240 {
            if pgn & 0xFF != 0 || destination.is_none() {
                return Err(IdError::Pdu1(pgn));
            }
        } else if destination.is_some() {
            return Err(IdError::Pdu2(pgn));
        }
        Ok(Self {
            priority,
            pgn,
            destination,
            source,
        })
    }

    /// Parses a raw 29-bit identifier (bits above 28 are ignored).
    #[must_use]
    pub const fn from_raw(raw: u32) -> Self {
        let priority = ((raw >> 26) & 0x7) as u8;
        let dp_edp = (raw >> 24) & 0x3;
        let pf = (raw >> 16) & 0xFF;
        let ps = (raw >> 8) & 0xFF;
        let source = (raw & 0xFF) as u8;
        let (pgn, destination) = if pf < 240 {
            ((dp_edp << 16) | (pf << 8), Some(ps as u8))
        } else {
            ((dp_edp << 16) | (pf << 8) | ps, None)
        };
        Self {
            priority,
            pgn,
            destination,
            source,
        }
    }

    /// Parses the identifier of a frame.
    ///
    /// # Errors
    /// [`DecodeError::NotExtended`] for an 11-bit frame.
    pub const fn from_frame(frame: &CanFrame) -> Result<Self, DecodeError> {
        if !frame.is_extended() {
            return Err(DecodeError::NotExtended(frame.id()));
        }
        Ok(Self::from_raw(frame.id()))
    }

    /// The raw 29-bit identifier.
    #[must_use]
    pub const fn raw(&self) -> u32 {
        let ps = match self.destination {
            Some(da) => da as u32,
            None => self.pgn & 0xFF,
        };
        ((self.priority as u32) << 26)
            | ((self.pgn & 0x3_FF00) << 8)
            | (ps << 8)
            | self.source as u32
    }

    /// Priority, 0 (highest) to 7.
    #[must_use]
    pub const fn priority(&self) -> u8 {
        self.priority
    }

    /// Parameter group number (for PDU1 with the PS byte zero).
    #[must_use]
    pub const fn pgn(&self) -> u32 {
        self.pgn
    }

    /// Destination address for PDU1, `None` for PDU2 (broadcast).
    #[must_use]
    pub const fn destination(&self) -> Option<u8> {
        self.destination
    }

    /// Source address.
    #[must_use]
    pub const fn source(&self) -> u8 {
        self.source
    }

    /// An 8-byte frame with this identifier.
    #[must_use]
    pub fn frame(&self, data: [u8; 8]) -> CanFrame {
        CanFrame::j1939(self.raw(), data)
    }
}

/// Priority and source address of a frame to send: the part of the id that comes from the
/// configuration rather than from the message itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tx {
    /// Priority 0..=7 (masked to 3 bits when the id is built).
    pub priority: u8,
    /// Source address.
    pub source: u8,
}

impl Tx {
    /// The id of a PDU2 (broadcast) PGN; only the low 18 bits of `pgn` are used. Codecs call it
    /// with PF >= 240 PGNs they own, so no validation is needed and it cannot fail.
    #[must_use]
    pub const fn pdu2(&self, pgn: u32) -> J1939Id {
        J1939Id {
            priority: self.priority & 7,
            pgn: pgn & 0x3_FFFF,
            destination: None,
            source: self.source,
        }
    }

    /// The id of a PDU1 PGN sent to `destination`; the PS byte of `pgn` is dropped.
    #[must_use]
    pub const fn pdu1(&self, pgn: u32, destination: u8) -> J1939Id {
        J1939Id {
            priority: self.priority & 7,
            pgn: pgn & 0x3_FF00,
            destination: Some(destination),
            source: self.source,
        }
    }
}

/// Checks that `frame` is an 8-byte J1939 frame of `pgn` and returns its id.
pub(crate) fn expect(frame: &CanFrame, pgn: u32) -> Result<J1939Id, DecodeError> {
    let id = J1939Id::from_frame(frame)?;
    if id.pgn() != pgn {
        return Err(DecodeError::WrongPgn {
            expected: pgn,
            found: id.pgn(),
        });
    }
    if frame.len() != 8 {
        return Err(DecodeError::Length {
            expected: 8,
            found: frame.len() as u8,
        });
    }
    Ok(id)
}

/// A J1939 parameter after range classification (J1939-71 §5.1.4: for an n-byte field the top
/// 1/256 of the range is "not available", the next 1/256 "error", the next 3/256 reserved).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Param<T> {
    /// A value in the valid range, scaled.
    Valid(T),
    /// The sender flags an error ("error indicator" range).
    Error,
    /// The sender has no value ("not available" range).
    NotAvailable,
    /// A raw value in the reserved range: treated as invalid.
    Reserved,
}

impl<T: Copy> Param<T> {
    /// The value if valid.
    #[must_use]
    pub const fn value(&self) -> Option<T> {
        match self {
            Self::Valid(v) => Some(*v),
            _ => None,
        }
    }
}

/// Raw-range classes of a J1939 field of `bytes` bytes (1, 2, 3 or 4).
#[derive(Debug, Clone, Copy)]
pub(crate) enum RawClass {
    Valid(u32),
    Error,
    NotAvailable,
    Reserved,
}

pub(crate) const fn classify(raw: u32, bytes: u32) -> RawClass {
    let shift = 8 * (bytes - 1);
    let top = raw >> shift;
    match top {
        0xFF => RawClass::NotAvailable,
        0xFE => RawClass::Error,
        0xFB..=0xFD => RawClass::Reserved,
        _ => RawClass::Valid(raw),
    }
}

/// Largest valid raw value of a `bytes`-byte field (0xFA, 0xFAFF, 0xFAFFFF, ...).
pub(crate) const fn max_valid(bytes: u32) -> u32 {
    ((0xFAu64 << (8 * (bytes - 1))) | ((1u64 << (8 * (bytes - 1))) - 1)) as u32
}

/// Decodes a linear parameter: `value = raw * scale + offset`.
pub(crate) fn decode_linear(raw: u32, bytes: u32, scale: f64, offset: f64) -> Param<f64> {
    match classify(raw, bytes) {
        RawClass::Valid(r) => Param::Valid(f64::from(r) * scale + offset),
        RawClass::Error => Param::Error,
        RawClass::NotAvailable => Param::NotAvailable,
        RawClass::Reserved => Param::Reserved,
    }
}

/// Encodes a linear parameter, rounding to the nearest step and saturating to the valid range;
/// a non-finite value is sent as the error indicator, [`Param::NotAvailable`] as all ones.
pub(crate) fn encode_linear(p: Param<f64>, bytes: u32, scale: f64, offset: f64) -> u32 {
    let shift = 8 * (bytes - 1);
    let all_ones = if bytes == 4 {
        u32::MAX
    } else {
        (1u32 << (8 * bytes)) - 1
    };
    match p {
        Param::Valid(v) if v.is_finite() => {
            let raw = ((v - offset) / scale).round();
            let max = f64::from(max_valid(bytes));
            // `as` saturates, and the clamp keeps the value out of the indicator ranges.
            raw.clamp(0.0, max) as u32
        }
        Param::Valid(_) | Param::Error => 0xFE << shift | (all_ones >> 8),
        Param::NotAvailable => all_ones,
        Param::Reserved => 0xFB << shift,
    }
}

/// Little-endian field readers on an 8-byte payload (J1939 byte order).
pub(crate) const fn le16(d: &[u8; 8], i: usize) -> u32 {
    d[i] as u32 | (d[i + 1] as u32) << 8
}
pub(crate) const fn le24(d: &[u8; 8], i: usize) -> u32 {
    d[i] as u32 | (d[i + 1] as u32) << 8 | (d[i + 2] as u32) << 16
}
pub(crate) const fn le32(d: &[u8; 8], i: usize) -> u32 {
    d[i] as u32 | (d[i + 1] as u32) << 8 | (d[i + 2] as u32) << 16 | (d[i + 3] as u32) << 24
}
pub(crate) fn put_le16(d: &mut [u8; 8], i: usize, v: u32) {
    d[i..i + 2].copy_from_slice(&(v as u16).to_le_bytes());
}
pub(crate) fn put_le24(d: &mut [u8; 8], i: usize, v: u32) {
    d[i..i + 3].copy_from_slice(&v.to_le_bytes()[..3]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eec1_id_from_the_notes() {
        // 0x0CF00400: 0x0C >> 2 = prio 3, DP/EDP 0, PF 0xF0 (240, PDU2), PS 0x04, SA 0x00
        // -> PGN 0xF004 = 61444 (EEC1).
        let id = J1939Id::from_raw(0x0CF0_0400);
        assert_eq!(id.priority(), 3);
        assert_eq!(id.pgn(), 61444);
        assert_eq!(id.destination(), None);
        assert_eq!(id.source(), 0x00);
        assert_eq!(J1939Id::new(3, 61444, None, 0).unwrap().raw(), 0x0CF0_0400);
    }

    #[test]
    fn tsc1_id_is_pdu1_with_destination() {
        // TSC1 PGN 0, prio 3, DA 0x00 (engine), SA 0x27: (3 << 26) | (0 << 16) | (0 << 8) | 0x27
        // = 0x0C00_0027.
        let id = J1939Id::new(3, 0, Some(0x00), 0x27).unwrap();
        assert_eq!(id.raw(), 0x0C00_0027);
        let back = J1939Id::from_raw(0x0C00_0027);
        assert_eq!(back, id);
        // ifm config: Proprietary A 0xEF00 to DA 0x19 from SA 0x27 = 0x0CEF_1927.
        let p = J1939Id::from_raw(0x0CEF_1927);
        assert_eq!((p.pgn(), p.destination()), (0xEF00, Some(0x19)));
    }

    #[test]
    fn baumer_encoder_id_from_the_notes() {
        // 0x18FFAAAC: 0x18 >> 2 = prio 6, PF 0xFF, PS 0xAA -> PGN 0xFFAA = 65450, SA 0xAC.
        let id = J1939Id::from_raw(0x18FF_AAAC);
        assert_eq!((id.priority(), id.pgn(), id.source()), (6, 65450, 0xAC));
    }

    #[test]
    fn data_page_bits_are_part_of_the_pgn() {
        // DP = 1 (bit 24): raw 0x19FF_AA01 -> PGN 0x1FFAA.
        assert_eq!(J1939Id::from_raw(0x19FF_AA01).pgn(), 0x1_FFAA);
    }

    #[test]
    fn constructor_rejects_inconsistent_parts() {
        assert_eq!(J1939Id::new(8, 0, Some(0), 0), Err(IdError::Priority(8)));
        assert_eq!(
            J1939Id::new(3, 0x4_0000, None, 0),
            Err(IdError::PgnRange(0x4_0000))
        );
        assert_eq!(J1939Id::new(3, 0, None, 0), Err(IdError::Pdu1(0)));
        assert_eq!(
            J1939Id::new(3, 0xEF01, Some(1), 0),
            Err(IdError::Pdu1(0xEF01))
        );
        assert_eq!(
            J1939Id::new(3, 0xFE30, Some(1), 0),
            Err(IdError::Pdu2(0xFE30))
        );
    }

    #[test]
    fn standard_frames_are_rejected() {
        let f = CanFrame::new_standard(0x181, &[0; 8]).unwrap();
        assert_eq!(
            J1939Id::from_frame(&f),
            Err(DecodeError::NotExtended(0x181))
        );
    }

    #[test]
    fn raw_ranges() {
        assert_eq!(max_valid(1), 0xFA);
        assert_eq!(max_valid(2), 0xFAFF);
        assert_eq!(max_valid(3), 0xFA_FFFF);
        assert!(matches!(classify(0xFE12, 2), RawClass::Error));
        assert!(matches!(classify(0xFF00, 2), RawClass::NotAvailable));
        assert!(matches!(classify(0xFB00, 2), RawClass::Reserved));
        assert!(matches!(classify(0xFAFF, 2), RawClass::Valid(0xFAFF)));
        assert_eq!(encode_linear(Param::Error, 2, 1.0, 0.0), 0xFEFF);
        assert_eq!(encode_linear(Param::Valid(f64::NAN), 1, 1.0, 0.0), 0xFE);
        assert_eq!(encode_linear(Param::NotAvailable, 3, 1.0, 0.0), 0xFF_FFFF);
        assert_eq!(encode_linear(Param::Valid(1e12), 2, 1.0, 0.0), 0xFAFF);
        assert_eq!(encode_linear(Param::Valid(-5.0), 2, 1.0, 0.0), 0);
    }

    proptest::proptest! {
        #[test]
        fn id_round_trip(raw in 0u32..=0x1FFF_FFFF) {
            let id = J1939Id::from_raw(raw);
            proptest::prop_assert_eq!(id.raw(), raw);
            let rebuilt = J1939Id::new(id.priority(), id.pgn(), id.destination(), id.source()).unwrap();
            proptest::prop_assert_eq!(rebuilt, id);
        }
    }
}
