//! Engine messages: TSC1 (PGN 0, speed request to the engine) and EEC1 (PGN 61444, speed).
//!
//! TSC1 layout (`research/protocols_and_safety.md` §1.3: Perkins 1200F §20.2, PACCAR MX PEC017):
//! byte 1 bits 1–2 override mode, 3–4 speed conditions, 5–6 override priority; bytes 2–3
//! requested speed 0.125 rpm/bit; byte 4 torque 1 %/bit −125 %; byte 5 bits 1–3 transmission
//! rate, 4–8 control purpose; bytes 6–7 reserved here (0xFF); byte 8 bits 1–4 rolling counter
//! 0..7, bits 5–8 checksum:
//!
//! ```text
//! sum = B1 + … + B7 + (counter & 0x0F) + id_byte0 + id_byte1 + id_byte2 + id_byte3
//! chk = (((sum >> 6) & 0x03) + (sum >> 3) + sum) & 0x07,   B8 = (chk << 4) | counter
//! ```
//!
//! (CODESYS forum, quoting the engine OEM spec.) Releasing control is a frame with the override
//! mode 00 (J1939DA: "send at least one broadcast with the override control modes set to 00b").
//!
//! EEC1 (CSS Electronics J1939 DBC): byte 1 bits 1–4 torque mode; byte 2 driver's demand
//! torque, byte 3 actual torque (1 %/bit, −125 %); bytes 4–5 engine speed 0.125 rpm/bit;
//! byte 6 source address of the controlling device; byte 7 bits 1–4 starter mode; byte 8
//! engine demand torque.

use crate::error::DecodeError;
use crate::frame::CanFrame;
use crate::j1939::{self, J1939Id, Param, Tx};

/// PGN of TSC1 (PDU1: the PS byte carries the engine's address).
pub const PGN_TSC1: u32 = 0;
/// PGN of EEC1.
pub const PGN_EEC1: u32 = 61444;

const RPM_PER_BIT: f64 = 0.125;
const PCT_OFFSET: f64 = -125.0;

/// Engine override control mode (SPN 695).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum OverrideMode {
    /// 00: override disabled (control released).
    Disabled = 0,
    /// 01: speed control.
    Speed = 1,
    /// 10: torque control.
    Torque = 2,
    /// 11: speed/torque limit control.
    SpeedTorqueLimit = 3,
}

impl OverrideMode {
    const fn from_bits(b: u8) -> Self {
        match b & 3 {
            0 => Self::Disabled,
            1 => Self::Speed,
            2 => Self::Torque,
            _ => Self::SpeedTorqueLimit,
        }
    }
}

/// Torque/Speed Control 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tsc1 {
    /// Override control mode.
    pub override_mode: OverrideMode,
    /// Requested speed control conditions, raw 2 bits (SPN 696).
    pub speed_conditions: u8,
    /// Override control mode priority, raw 2 bits (00 highest … 11 low, SPN 897).
    pub override_priority: u8,
    /// Requested speed / speed limit, rpm.
    pub requested_speed_rpm: Param<f64>,
    /// Requested torque / torque limit, %.
    pub requested_torque_percent: Param<f64>,
    /// TSC1 transmission rate, raw 3 bits (7 = default 10 ms, SPN 3349).
    pub transmission_rate: u8,
    /// Control purpose, raw 5 bits (SPN 3350).
    pub control_purpose: u8,
    /// Rolling message counter 0..=7.
    pub counter: u8,
}

impl Tsc1 {
    /// A speed-control request at `rpm` (non-finite → "not available").
    #[must_use]
    pub fn speed(rpm: f64, override_priority: u8, counter: u8) -> Self {
        Self {
            override_mode: OverrideMode::Speed,
            speed_conditions: 0,
            override_priority: override_priority & 3,
            requested_speed_rpm: if rpm.is_finite() {
                Param::Valid(rpm)
            } else {
                Param::NotAvailable
            },
            requested_torque_percent: Param::NotAvailable,
            transmission_rate: 7,
            control_purpose: 0x1F,
            counter: counter & 7,
        }
    }

    /// The release frame: override disabled, speed and torque "not available".
    #[must_use]
    pub const fn release(override_priority: u8, counter: u8) -> Self {
        Self {
            override_mode: OverrideMode::Disabled,
            speed_conditions: 0,
            override_priority: override_priority & 3,
            requested_speed_rpm: Param::NotAvailable,
            requested_torque_percent: Param::NotAvailable,
            transmission_rate: 7,
            control_purpose: 0x1F,
            counter: counter & 7,
        }
    }

    /// Encodes the frame to the engine at `engine_address`, with counter and checksum.
    #[must_use]
    pub fn encode(&self, engine_address: u8, tx: Tx) -> CanFrame {
        let id = tx.pdu1(PGN_TSC1, engine_address);
        let mut d = [0xFFu8; 8];
        d[0] = 0b11 << 6
            | (self.override_priority & 3) << 4
            | (self.speed_conditions & 3) << 2
            | self.override_mode as u8;
        j1939::put_le16(
            &mut d,
            1,
            j1939::encode_linear(self.requested_speed_rpm, 2, RPM_PER_BIT, 0.0),
        );
        d[3] = j1939::encode_linear(self.requested_torque_percent, 1, 1.0, PCT_OFFSET) as u8;
        d[4] = (self.control_purpose & 0x1F) << 3 | (self.transmission_rate & 7);
        let counter = self.counter & 7;
        d[7] = checksum(&d, counter, id.raw()) << 4 | counter;
        id.frame(d)
    }

    /// Decodes a TSC1 frame and verifies its checksum. Returns the destination (engine)
    /// address and the message.
    ///
    /// # Errors
    /// [`DecodeError`] for an 11-bit id, another PGN, a length other than 8, a counter above 7,
    /// or a checksum mismatch.
    pub fn decode(frame: &CanFrame) -> Result<(u8, Self), DecodeError> {
        let id = j1939::expect(frame, PGN_TSC1)?;
        let d = frame.data_padded();
        let counter = d[7] & 0x0F;
        if counter > 7 {
            return Err(DecodeError::InvalidField {
                field: "TSC1_MessageCounter",
                raw: u32::from(counter),
            });
        }
        let computed = checksum(d, counter, id.raw());
        let found = d[7] >> 4;
        if computed != found {
            return Err(DecodeError::Checksum { computed, found });
        }
        Ok((
            // PDU1 always has a destination; GLOBAL only to keep this total.
            id.destination().unwrap_or(j1939::GLOBAL_ADDRESS),
            Self {
                override_mode: OverrideMode::from_bits(d[0]),
                speed_conditions: (d[0] >> 2) & 3,
                override_priority: (d[0] >> 4) & 3,
                requested_speed_rpm: j1939::decode_linear(j1939::le16(d, 1), 2, RPM_PER_BIT, 0.0),
                requested_torque_percent: j1939::decode_linear(u32::from(d[3]), 1, 1.0, PCT_OFFSET),
                transmission_rate: d[4] & 7,
                control_purpose: d[4] >> 3,
                counter,
            },
        ))
    }
}

/// The TSC1 checksum over bytes 1–7, the counter and the four id bytes.
#[must_use]
pub fn checksum(d: &[u8; 8], counter: u8, id: u32) -> u8 {
    let sum: u32 = d[..7].iter().map(|&b| u32::from(b)).sum::<u32>()
        + u32::from(counter & 0x0F)
        + id.to_le_bytes().iter().map(|&b| u32::from(b)).sum::<u32>();
    ((((sum >> 6) & 0x03) + (sum >> 3) + sum) & 0x07) as u8
}

/// The sender's rolling counter: 0, 1, …, 7, 0, …
#[derive(Debug, Clone, Copy, Default)]
pub struct RollingCounter(u8);

impl RollingCounter {
    /// The counter value for the next frame.
    pub fn next_value(&mut self) -> u8 {
        let c = self.0;
        self.0 = (self.0 + 1) & 7;
        c
    }
}

/// Result of a successful receiver-side TSC1 check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tsc1Checked {
    /// Destination (engine) address.
    pub destination: u8,
    /// The message.
    pub tsc1: Tsc1,
    /// Frames missed since the previous one, by counter arithmetic (0 when in sequence).
    pub missed: u8,
}

/// Receiver-side TSC1 check (the simulated engine ECU; `research` §3.2 item 5): checksum, and a
/// counter that must move. A counter equal to the previous frame's is reported as
/// [`DecodeError::CounterRepeated`] (a frozen or replayed sender); gaps are counted.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tsc1Monitor {
    last: Option<u8>,
    repeats: u32,
}

impl Tsc1Monitor {
    /// A monitor that has seen no frame yet.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            last: None,
            repeats: 0,
        }
    }

    /// Checks one frame.
    ///
    /// # Errors
    /// Decoding errors of [`Tsc1::decode`], or [`DecodeError::CounterRepeated`].
    pub fn check(&mut self, frame: &CanFrame) -> Result<Tsc1Checked, DecodeError> {
        let (destination, tsc1) = Tsc1::decode(frame)?;
        let missed = self.observe(&tsc1)?;
        Ok(Tsc1Checked {
            destination,
            tsc1,
            missed,
        })
    }

    /// Checks the counter of an already decoded TSC1 (e.g. from [`crate::BusMap::classify`],
    /// which has verified the checksum). Returns the number of frames missed.
    ///
    /// # Errors
    /// [`DecodeError::CounterRepeated`].
    pub fn observe(&mut self, tsc1: &Tsc1) -> Result<u8, DecodeError> {
        let counter = tsc1.counter & 7;
        let missed = match self.last {
            Some(prev) if prev == counter => {
                self.repeats = self.repeats.saturating_add(1);
                return Err(DecodeError::CounterRepeated {
                    counter,
                    repeats: self.repeats,
                });
            }
            Some(prev) => (counter.wrapping_sub(prev).wrapping_sub(1)) & 7,
            None => 0,
        };
        self.repeats = 0;
        self.last = Some(counter);
        Ok(missed)
    }

    /// Forgets the last counter (after a command timeout).
    pub fn reset(&mut self) {
        *self = Self::new();
    }
}

/// Electronic Engine Controller 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Eec1 {
    /// Engine torque mode, raw 4 bits.
    pub torque_mode: u8,
    /// Driver's demand engine torque, %.
    pub driver_demand_torque_percent: Param<f64>,
    /// Actual engine torque, %.
    pub actual_torque_percent: Param<f64>,
    /// Engine speed, rpm.
    pub engine_speed_rpm: Param<f64>,
    /// Source address of the device controlling the engine.
    pub controlling_source: u8,
    /// Engine starter mode, raw 4 bits.
    pub starter_mode: u8,
    /// Engine demand torque, %.
    pub demand_torque_percent: Param<f64>,
}

impl Eec1 {
    /// A frame reporting only the speed (every other field "not available").
    #[must_use]
    pub fn speed(rpm: f64) -> Self {
        Self {
            torque_mode: 0xF,
            driver_demand_torque_percent: Param::NotAvailable,
            actual_torque_percent: Param::NotAvailable,
            engine_speed_rpm: if rpm.is_finite() {
                Param::Valid(rpm)
            } else {
                Param::Error
            },
            controlling_source: 0xFF,
            starter_mode: 0xF,
            demand_torque_percent: Param::NotAvailable,
        }
    }

    /// Decodes an EEC1 frame.
    ///
    /// # Errors
    /// [`DecodeError`] for an 11-bit id, another PGN or a length other than 8.
    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {
        j1939::expect(frame, PGN_EEC1)?;
        let d = frame.data_padded();
        Ok(Self {
            torque_mode: d[0] & 0xF,
            driver_demand_torque_percent: j1939::decode_linear(u32::from(d[1]), 1, 1.0, PCT_OFFSET),
            actual_torque_percent: j1939::decode_linear(u32::from(d[2]), 1, 1.0, PCT_OFFSET),
            engine_speed_rpm: j1939::decode_linear(j1939::le16(d, 3), 2, RPM_PER_BIT, 0.0),
            controlling_source: d[5],
            starter_mode: d[6] & 0xF,
            demand_torque_percent: j1939::decode_linear(u32::from(d[7]), 1, 1.0, PCT_OFFSET),
        })
    }

    /// Encodes the frame (reserved bits as ones).
    #[must_use]
    pub fn encode(&self, tx: Tx) -> CanFrame {
        let mut d = [0xFFu8; 8];
        d[0] = 0xF0 | (self.torque_mode & 0xF);
        d[1] = j1939::encode_linear(self.driver_demand_torque_percent, 1, 1.0, PCT_OFFSET) as u8;
        d[2] = j1939::encode_linear(self.actual_torque_percent, 1, 1.0, PCT_OFFSET) as u8;
        j1939::put_le16(
            &mut d,
            3,
            j1939::encode_linear(self.engine_speed_rpm, 2, RPM_PER_BIT, 0.0),
        );
        d[5] = self.controlling_source;
        d[6] = 0xF0 | (self.starter_mode & 0xF);
        d[7] = j1939::encode_linear(self.demand_torque_percent, 1, 1.0, PCT_OFFSET) as u8;
        tx.pdu2(PGN_EEC1).frame(d)
    }
}

/// The id a TSC1 from `tx` to `engine_address` carries (for filters and tests).
#[must_use]
pub const fn tsc1_id(engine_address: u8, tx: Tx) -> J1939Id {
    tx.pdu1(PGN_TSC1, engine_address)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GW: Tx = Tx {
        priority: 3,
        source: 0x27,
    };

    #[test]
    fn tsc1_hand_vector_1450_rpm() {
        // Speed control at 1450 rpm, override priority 00, counter 5, from 0x27 to engine 0x00.
        // id = 0x0C000027. byte 1: 11 << 6 | prio 00 << 4 | cond 00 << 2 | mode 01 = 0xC1.
        // bytes 2-3: 1450 / 0.125 = 11600 = 0x2D50 -> 50 2D. byte 4: torque n/a 0xFF.
        // byte 5: purpose 0x1F << 3 | rate 7 = 0xFF. bytes 6-7: 0xFF.
        // sum = 0xC1 + 0x50 + 0x2D + 0xFF + 0xFF + 0xFF + 0xFF     (= 193 + 80 + 45 + 4*255 = 1338)
        //     + counter 5                                           (= 1343)
        //     + id bytes 0x27 + 0x00 + 0x00 + 0x0C                  (= 1343 + 39 + 12 = 1394)
        // chk = ((1394 >> 6) & 3) + (1394 >> 3) + 1394 = (21 & 3 = 1) + 174 + 1394 = 1569;
        // 1569 & 7 = 1. byte 8 = 1 << 4 | 5 = 0x15.
        let f = CanFrame::new_extended(
            0x0C00_0027,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15],
        )
        .unwrap();
        assert_eq!(Tsc1::speed(1450.0, 0, 5).encode(0x00, GW), f);
        let (da, t) = Tsc1::decode(&f).unwrap();
        assert_eq!(da, 0);
        assert_eq!(t.override_mode, OverrideMode::Speed);
        assert_eq!(t.requested_speed_rpm, Param::Valid(1450.0));
        assert_eq!(t.counter, 5);
    }

    #[test]
    fn tsc1_release_hand_vector() {
        // Release, priority 00, counter 0: byte 1 = 0xC0; speed n/a 0xFFFF; torque 0xFF; byte 5 0xFF.
        // sum = 0xC0 + 6 * 0xFF = 192 + 1530 = 1722; + counter 0; + id bytes 0x27 + 0x0C = 51
        //     -> 1773. chk = ((1773 >> 6) & 3 = 27 & 3 = 3) + (1773 >> 3 = 221) + 1773 = 1997;
        // 1997 & 7 = 5. byte 8 = 0x50.
        let f = CanFrame::new_extended(
            0x0C00_0027,
            &[0xC0, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x50],
        )
        .unwrap();
        assert_eq!(Tsc1::release(0, 0).encode(0x00, GW), f);
        let (_, t) = Tsc1::decode(&f).unwrap();
        assert_eq!(t.override_mode, OverrideMode::Disabled);
        assert_eq!(t.requested_speed_rpm, Param::NotAvailable);
    }

    #[test]
    fn tsc1_bad_checksum_and_counter_are_rejected() {
        // The 1450 rpm frame with checksum nibble 2 instead of 1.
        let bad = CanFrame::new_extended(
            0x0C00_0027,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x25],
        )
        .unwrap();
        assert_eq!(
            Tsc1::decode(&bad),
            Err(DecodeError::Checksum {
                computed: 1,
                found: 2
            })
        );
        // The same bytes from another source (0x28) change the id sum by 1, so the checksum fails.
        let spoofed = CanFrame::new_extended(
            0x0C00_0028,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15],
        )
        .unwrap();
        assert!(matches!(
            Tsc1::decode(&spoofed),
            Err(DecodeError::Checksum { .. })
        ));
        let counter_f = CanFrame::new_extended(
            0x0C00_0027,
            &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x1F],
        )
        .unwrap();
        assert_eq!(
            Tsc1::decode(&counter_f),
            Err(DecodeError::InvalidField {
                field: "TSC1_MessageCounter",
                raw: 15
            })
        );
    }

    #[test]
    fn monitor_detects_repeated_counter_and_counts_gaps() {
        let mut m = Tsc1Monitor::new();
        let mut c = RollingCounter::default();
        for _ in 0..10 {
            let f = Tsc1::speed(1150.0, 0, c.next_value()).encode(0, GW);
            assert_eq!(m.check(&f).unwrap().missed, 0);
        }
        // Counter is now at 2 (10 frames: 0..7, 0, 1). A frozen sender repeats the last frame.
        let frozen = Tsc1::speed(1150.0, 0, 1).encode(0, GW);
        assert_eq!(
            m.check(&frozen),
            Err(DecodeError::CounterRepeated {
                counter: 1,
                repeats: 1
            })
        );
        assert_eq!(
            m.check(&frozen),
            Err(DecodeError::CounterRepeated {
                counter: 1,
                repeats: 2
            })
        );
        // Jump from 1 to 4: frames 2 and 3 missed.
        let jump = Tsc1::speed(1150.0, 0, 4).encode(0, GW);
        assert_eq!(m.check(&jump).unwrap().missed, 2);
        // Wrap: 4 -> 1 skips 5, 6, 7, 0.
        let wrap = Tsc1::speed(1150.0, 0, 1).encode(0, GW);
        assert_eq!(m.check(&wrap).unwrap().missed, 4);
    }

    #[test]
    fn eec1_hand_vector_from_rusefi() {
        // rusefi test: FF FF FF E8 25 FF FF 7D -> speed 0x25E8 = 9704 * 0.125 = 1213 rpm;
        // byte 8 0x7D = 125 -> 0 % demand torque. id 0x0CF00400 (prio 3, SA 0).
        let f = CanFrame::new_extended(
            0x0CF0_0400,
            &[0xFF, 0xFF, 0xFF, 0xE8, 0x25, 0xFF, 0xFF, 0x7D],
        )
        .unwrap();
        let e = Eec1::decode(&f).unwrap();
        assert_eq!(e.engine_speed_rpm, Param::Valid(1213.0));
        assert_eq!(e.demand_torque_percent, Param::Valid(0.0));
        assert_eq!(e.actual_torque_percent, Param::NotAvailable);
        assert_eq!(
            e.encode(Tx {
                priority: 3,
                source: 0
            }),
            f
        );
        let mut s = Eec1::speed(1213.0);
        s.demand_torque_percent = Param::Valid(0.0);
        assert_eq!(
            s.encode(Tx {
                priority: 3,
                source: 0
            }),
            f
        );
    }

    #[test]
    fn observe_matches_check_on_pre_decoded_messages() {
        let mut m = Tsc1Monitor::new();
        assert_eq!(m.observe(&Tsc1::speed(1000.0, 0, 6)), Ok(0));
        assert_eq!(m.observe(&Tsc1::speed(1000.0, 0, 7)), Ok(0));
        assert_eq!(m.observe(&Tsc1::speed(1000.0, 0, 0)), Ok(0));
        assert_eq!(
            m.observe(&Tsc1::speed(1000.0, 0, 0)),
            Err(DecodeError::CounterRepeated {
                counter: 0,
                repeats: 1
            })
        );
        m.reset();
        assert_eq!(m.observe(&Tsc1::speed(1000.0, 0, 0)), Ok(0));
    }

    proptest::proptest! {
        #[test]
        fn eec1_round_trip(rpm in 0.0f64..8031.875, torque in -125.0f64..125.0, sa in 0u8..=255, mode in 0u8..16) {
            let e = Eec1 {
                torque_mode: mode,
                driver_demand_torque_percent: Param::Valid(torque.round()),
                actual_torque_percent: Param::NotAvailable,
                engine_speed_rpm: Param::Valid(rpm),
                controlling_source: sa,
                starter_mode: 15 - mode,
                demand_torque_percent: Param::Error,
            };
            let d = Eec1::decode(&e.encode(Tx { priority: 3, source: 0 })).unwrap();
            proptest::prop_assert!((d.engine_speed_rpm.value().unwrap() - rpm).abs() <= 0.0625);
            proptest::prop_assert_eq!(d.driver_demand_torque_percent, e.driver_demand_torque_percent);
            proptest::prop_assert_eq!((d.torque_mode, d.starter_mode, d.controlling_source), (mode, 15 - mode, sa));
            proptest::prop_assert_eq!(d.actual_torque_percent, Param::NotAvailable);
            proptest::prop_assert_eq!(d.demand_torque_percent, Param::Error);
        }

        #[test]
        fn tsc1_round_trip(rpm in 0.0f64..8031.875, counter in 0u8..8, prio in 0u8..4, sa in 0u8..=255, da in 0u8..=255) {
            let tx = Tx { priority: 3, source: sa };
            let (d, t) = Tsc1::decode(&Tsc1::speed(rpm, prio, counter).encode(da, tx)).unwrap();
            proptest::prop_assert_eq!(d, da);
            proptest::prop_assert_eq!(t.counter, counter);
            proptest::prop_assert_eq!(t.override_priority, prio);
            proptest::prop_assert!((t.requested_speed_rpm.value().unwrap() - rpm).abs() <= 0.0625);
        }
    }
}
