//! CAN-over-UDP in the cannelloni datagram format, so a stock cannelloni on the cab computer
//! can bridge `can0` to a gateway running elsewhere.
//!
//! Layout, from the cannelloni sources (mguentner/cannelloni `doc/udp_format.md`,
//! `cannelloni.h`, `parser.cpp`), everything big-endian:
//!
//! ```text
//! header (CANNELLONI_DATA_PACKET_BASE_SIZE = 5):
//!   u8  version   = CANNELLONI_FRAME_VERSION = 2
//!   u8  op_code   = DATA (0)   (enum op_codes {DATA, ACK, NACK})
//!   u8  seq_no    (wraps at 255)
//!   u16 count     number of CAN frames that follow
//! each frame (CANNELLONI_FRAME_BASE_SIZE = 5 + data):
//!   u32 can_id    as in <linux/can.h>: bit 31 CAN_EFF_FLAG, bit 30 CAN_RTR_FLAG, bit 29 CAN_ERR_FLAG
//!   u8  len       data length; bit 7 (CANFD_FRAME = 0x80) marks CAN FD, then a u8 flags byte follows
//!   data          len & 0x7F bytes; none for RTR frames
//! ```
//!
//! cannelloni's UDP payload limit is 1472 bytes (`UDP_PAYLOAD_SIZE`), which holds
//! (1472 − 5) / 13 = 112 full classical frames. This bus is classical CAN: FD, RTR and error
//! frames are delimited and skipped with a typed error so the caller can count them, and the
//! rest of the datagram is still read. Encoding writes into a caller buffer and decoding
//! iterates over the caller's bytes: nothing is allocated.

use crate::error::TunnelError;
use crate::frame::CanFrame;

/// Protocol version written and accepted.
pub const VERSION: u8 = 2;
/// The DATA op code.
pub const OP_DATA: u8 = 0;
/// Bytes of the datagram header.
pub const HEADER_LEN: usize = 5;
/// Bytes of a frame's header (id + len).
pub const FRAME_HEADER_LEN: usize = 5;
/// Largest encoded classical frame.
pub const MAX_FRAME_LEN: usize = FRAME_HEADER_LEN + 8;
/// cannelloni's UDP payload limit.
pub const UDP_PAYLOAD_SIZE: usize = 1472;
/// `CAN_EFF_FLAG` of `<linux/can.h>`.
pub const CAN_EFF_FLAG: u32 = 0x8000_0000;
/// `CAN_RTR_FLAG`.
pub const CAN_RTR_FLAG: u32 = 0x4000_0000;
/// `CAN_ERR_FLAG`.
pub const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// `CANFD_FRAME` marker in the len byte.
pub const CANFD_FRAME: u8 = 0x80;

/// Builds one datagram in a caller buffer.
#[derive(Debug)]
pub struct DatagramWriter<'a> {
    buf: &'a mut [u8],
    pos: usize,
    count: u16,
}

impl<'a> DatagramWriter<'a> {
    /// Starts a datagram with sequence number `seq`.
    ///
    /// # Errors
    /// [`TunnelError::BufferFull`] if `buf` cannot hold the header.
    pub fn new(buf: &'a mut [u8], seq: u8) -> Result<Self, TunnelError> {
        if buf.len() < HEADER_LEN {
            return Err(TunnelError::BufferFull);
        }
        buf[..HEADER_LEN].copy_from_slice(&[VERSION, OP_DATA, seq, 0, 0]);
        Ok(Self {
            buf,
            pos: HEADER_LEN,
            count: 0,
        })
    }

    /// Appends one frame.
    ///
    /// # Errors
    /// [`TunnelError::BufferFull`] if it does not fit (or 65535 frames are already in).
    pub fn push(&mut self, frame: &CanFrame) -> Result<(), TunnelError> {
        let need = FRAME_HEADER_LEN + frame.len();
        if self.pos + need > self.buf.len() || self.count == u16::MAX {
            return Err(TunnelError::BufferFull);
        }
        let id = if frame.is_extended() {
            frame.id() | CAN_EFF_FLAG
        } else {
            frame.id()
        };
        let out = &mut self.buf[self.pos..self.pos + need];
        out[..4].copy_from_slice(&id.to_be_bytes());
        out[4] = frame.len() as u8;
        out[5..].copy_from_slice(frame.data());
        self.pos += need;
        self.count += 1;
        Ok(())
    }

    /// Frames written so far.
    #[must_use]
    pub const fn count(&self) -> u16 {
        self.count
    }

    /// Bytes written so far (header included).
    #[must_use]
    pub const fn len(&self) -> usize {
        self.pos
    }

    /// `true` when no frame has been pushed.
    #[must_use]
    pub const fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Writes the frame count into the header; returns the datagram length.
    pub fn finish(self) -> usize {
        self.buf[3..5].copy_from_slice(&self.count.to_be_bytes());
        self.pos
    }
}

/// Encodes all of `frames` into `out`; returns the datagram length.
///
/// # Errors
/// [`TunnelError::BufferFull`] if they do not all fit.
pub fn encode(seq: u8, frames: &[CanFrame], out: &mut [u8]) -> Result<usize, TunnelError> {
    let mut w = DatagramWriter::new(out, seq)?;
    for f in frames {
        w.push(f)?;
    }
    Ok(w.finish())
}

/// A datagram whose header has been checked.
#[derive(Debug, Clone, Copy)]
pub struct Datagram<'a> {
    seq: u8,
    count: u16,
    body: &'a [u8],
}

/// Checks the header of a datagram.
///
/// # Errors
/// [`TunnelError::ShortHeader`], [`TunnelError::Version`] or [`TunnelError::OpCode`].
pub fn decode(buf: &[u8]) -> Result<Datagram<'_>, TunnelError> {
    if buf.len() < HEADER_LEN {
        return Err(TunnelError::ShortHeader(buf.len()));
    }
    if buf[0] != VERSION {
        return Err(TunnelError::Version(buf[0]));
    }
    if buf[1] != OP_DATA {
        return Err(TunnelError::OpCode(buf[1]));
    }
    Ok(Datagram {
        seq: buf[2],
        count: u16::from_be_bytes([buf[3], buf[4]]),
        body: &buf[HEADER_LEN..],
    })
}

impl<'a> Datagram<'a> {
    /// Sequence number.
    #[must_use]
    pub const fn seq(&self) -> u8 {
        self.seq
    }

    /// Frame count announced in the header.
    #[must_use]
    pub const fn count(&self) -> u16 {
        self.count
    }

    /// The frames, in order. Skipped kinds (FD, RTR, error, bad 11-bit id) come out as `Err`
    /// and iteration goes on; a truncated or undelimitable frame comes out as `Err` once and
    /// ends the iteration.
    #[must_use]
    pub const fn frames(&self) -> Frames<'a> {
        Frames {
            body: self.body,
            pos: 0,
            index: 0,
            count: self.count,
            done: false,
        }
    }
}

/// Iterator over the frames of a [`Datagram`].
#[derive(Debug, Clone)]
pub struct Frames<'a> {
    body: &'a [u8],
    pos: usize,
    index: u16,
    count: u16,
    done: bool,
}

impl Frames<'_> {
    fn fail(&mut self, e: TunnelError) -> Option<Result<CanFrame, TunnelError>> {
        self.done = true;
        Some(Err(e))
    }

    /// Bytes after the last frame read so far (non-zero at the end means trailing garbage).
    #[must_use]
    pub fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }
}

impl Iterator for Frames<'_> {
    type Item = Result<CanFrame, TunnelError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done || self.index >= self.count {
            return None;
        }
        let index = self.index;
        self.index += 1;
        let rest = &self.body[self.pos..];
        if rest.len() < FRAME_HEADER_LEN {
            return self.fail(TunnelError::Truncated { index });
        }
        let raw_id = u32::from_be_bytes([rest[0], rest[1], rest[2], rest[3]]);
        let len_byte = rest[4];
        let mut off = FRAME_HEADER_LEN;
        let fd = len_byte & CANFD_FRAME != 0;
        let len = usize::from(len_byte & !CANFD_FRAME);
        if fd {
            off += 1; // the flags byte
            if len > 64 {
                return self.fail(TunnelError::BadLength {
                    index,
                    len: len_byte,
                });
            }
        } else if len > 8 {
            return self.fail(TunnelError::BadLength {
                index,
                len: len_byte,
            });
        }
        // cannelloni sends no data section for RTR frames.
        let data_len = if raw_id & CAN_RTR_FLAG != 0 { 0 } else { len };
        if rest.len() < off + data_len {
            return self.fail(TunnelError::Truncated { index });
        }
        let data = &rest[off..off + data_len];
        self.pos += off + data_len;
        if fd {
            return Some(Err(TunnelError::CanFd { index }));
        }
        if raw_id & CAN_RTR_FLAG != 0 {
            return Some(Err(TunnelError::Rtr { index }));
        }
        if raw_id & CAN_ERR_FLAG != 0 {
            return Some(Err(TunnelError::ErrorFrame { index }));
        }
        let extended = raw_id & CAN_EFF_FLAG != 0;
        let id = raw_id & 0x1FFF_FFFF;
        Some(
            CanFrame::new(id, extended, data)
                .map_err(|_| TunnelError::IdOutOfRange { index, id: raw_id }),
        )
    }
}

/// What [`decode_into`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeSummary {
    /// Sequence number of the datagram.
    pub seq: u8,
    /// Frames written to the output slice.
    pub decoded: usize,
    /// Frames skipped (FD, RTR, error frames, bad ids, or no room left in the output).
    pub skipped: usize,
    /// The first error met, if any (a fatal one ends the datagram early).
    pub first_error: Option<TunnelError>,
}

/// Decodes a datagram into a caller slice.
///
/// # Errors
/// Header errors only; frame-level problems are counted in the summary.
pub fn decode_into(buf: &[u8], out: &mut [CanFrame]) -> Result<DecodeSummary, TunnelError> {
    let dg = decode(buf)?;
    let mut s = DecodeSummary {
        seq: dg.seq(),
        decoded: 0,
        skipped: 0,
        first_error: None,
    };
    for item in dg.frames() {
        match item {
            Ok(f) if s.decoded < out.len() => {
                out[s.decoded] = f;
                s.decoded += 1;
            }
            Ok(_) => {
                s.skipped += 1;
                s.first_error.get_or_insert(TunnelError::BufferFull);
            }
            Err(e) => {
                s.skipped += 1;
                s.first_error.get_or_insert(e);
            }
        }
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_vector_two_frames() {
        // seq 7, 2 frames:
        //  header: 02 (version) 00 (DATA) 07 (seq) 00 02 (count, BE)
        //  frame 1: TSC1 0x0C000027 extended -> 0x8C000027 BE = 8C 00 00 27, len 08, 8 data bytes
        //  frame 2: 11-bit 0x123 -> 00 00 01 23, len 02, DE AD
        let frames = [
            CanFrame::new_extended(
                0x0C00_0027,
                &[0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15],
            )
            .unwrap(),
            CanFrame::new_standard(0x123, &[0xDE, 0xAD]).unwrap(),
        ];
        let want: &[u8] = &[
            0x02, 0x00, 0x07, 0x00, 0x02, //
            0x8C, 0x00, 0x00, 0x27, 0x08, 0xC1, 0x50, 0x2D, 0xFF, 0xFF, 0xFF, 0xFF, 0x15, //
            0x00, 0x00, 0x01, 0x23, 0x02, 0xDE, 0xAD,
        ];
        let mut buf = [0u8; 64];
        let n = encode(7, &frames, &mut buf).unwrap();
        // 5 + (5 + 8) + (5 + 2) = 25 bytes.
        assert_eq!(n, 25);
        assert_eq!(&buf[..n], want);
        let dg = decode(want).unwrap();
        assert_eq!((dg.seq(), dg.count()), (7, 2));
        let mut it = dg.frames();
        assert_eq!(it.next(), Some(Ok(frames[0])));
        assert_eq!(it.next(), Some(Ok(frames[1])));
        assert_eq!(it.next(), None);
        assert_eq!(it.remaining(), 0);
    }

    #[test]
    fn skips_fd_rtr_and_error_frames_and_keeps_going() {
        let bytes: &[u8] = &[
            0x02, 0x00, 0x00, 0x00, 0x04, //
            // FD frame: id 0x100, len 0x80 | 3, flags 0x01, 3 data bytes
            0x00, 0x00, 0x01, 0x00, 0x83, 0x01, 0xAA, 0xBB, 0xCC, //
            // RTR frame: 0x40000200, len 4, no data
            0x40, 0x00, 0x02, 0x00, 0x04, //
            // error frame: 0x20000004, len 8, 8 bytes
            0x20, 0x00, 0x00, 0x04, 0x08, 0, 0, 0, 0, 0, 0, 0, 0, //
            // a good 11-bit frame 0x7FF, len 1
            0x00, 0x00, 0x07, 0xFF, 0x01, 0x42,
        ];
        let got: Vec<_> = decode(bytes).unwrap().frames().collect();
        assert_eq!(got[0], Err(TunnelError::CanFd { index: 0 }));
        assert_eq!(got[1], Err(TunnelError::Rtr { index: 1 }));
        assert_eq!(got[2], Err(TunnelError::ErrorFrame { index: 2 }));
        assert_eq!(got[3], Ok(CanFrame::new_standard(0x7FF, &[0x42]).unwrap()));
    }

    #[test]
    fn header_and_truncation_errors() {
        assert_eq!(
            decode(&[2, 0, 0, 0]).unwrap_err(),
            TunnelError::ShortHeader(4)
        );
        assert_eq!(
            decode(&[1, 0, 0, 0, 0]).unwrap_err(),
            TunnelError::Version(1)
        );
        assert_eq!(
            decode(&[2, 1, 0, 0, 0]).unwrap_err(),
            TunnelError::OpCode(1)
        );
        // count 2 but only one frame present.
        let b: &[u8] = &[2, 0, 0, 0, 2, 0, 0, 0, 1, 1, 0xAA];
        let v: Vec<_> = decode(b).unwrap().frames().collect();
        assert_eq!(
            v,
            vec![
                Ok(CanFrame::new_standard(1, &[0xAA]).unwrap()),
                Err(TunnelError::Truncated { index: 1 })
            ]
        );
        // len 9 on a classical frame: undelimitable.
        let b: &[u8] = &[2, 0, 0, 0, 2, 0, 0, 0, 1, 9, 0, 0, 0, 0, 0, 0, 0, 0, 0];
        let v: Vec<_> = decode(b).unwrap().frames().collect();
        assert_eq!(v, vec![Err(TunnelError::BadLength { index: 0, len: 9 })]);
        // 11-bit frame with id bits above 11.
        let b: &[u8] = &[2, 0, 0, 0, 1, 0x00, 0x00, 0x08, 0x00, 0x00];
        assert_eq!(
            decode(b).unwrap().frames().next(),
            Some(Err(TunnelError::IdOutOfRange {
                index: 0,
                id: 0x800
            }))
        );
    }

    #[test]
    fn writer_fills_a_cannelloni_sized_datagram() {
        let mut buf = [0u8; UDP_PAYLOAD_SIZE];
        let mut w = DatagramWriter::new(&mut buf, 0).unwrap();
        let f = CanFrame::new_extended(0x18FF_AAE4, &[1; 8]).unwrap();
        while w.push(&f).is_ok() {}
        // (1472 - 5) / 13 = 112 frames.
        assert_eq!(w.count(), 112);
        let n = w.finish();
        assert_eq!(n, 5 + 112 * 13);
        let mut out = [CanFrame::new_standard(0, &[]).unwrap(); 200];
        let s = decode_into(&buf[..n], &mut out).unwrap();
        assert_eq!((s.decoded, s.skipped, s.first_error), (112, 0, None));
        // Output slice too small: the rest is counted as skipped.
        let s = decode_into(&buf[..n], &mut out[..100]).unwrap();
        assert_eq!(
            (s.decoded, s.skipped, s.first_error),
            (100, 12, Some(TunnelError::BufferFull))
        );
        assert_eq!(
            DatagramWriter::new(&mut [0u8; 4], 0).unwrap_err(),
            TunnelError::BufferFull
        );
    }

    proptest::proptest! {
        #[test]
        fn round_trip(seq in 0u8..=255, spec in proptest::collection::vec((0u32..=0x1FFF_FFFF, proptest::bool::ANY, proptest::collection::vec(proptest::num::u8::ANY, 0..=8)), 0..40)) {
            let frames: Vec<CanFrame> = spec.iter().map(|(id, ext, d)| CanFrame::new(if *ext { *id } else { id & 0x7FF }, *ext, d).unwrap()).collect();
            let mut buf = [0u8; 40 * MAX_FRAME_LEN + HEADER_LEN];
            let n = encode(seq, &frames, &mut buf).unwrap();
            let dg = decode(&buf[..n]).unwrap();
            proptest::prop_assert_eq!(dg.seq(), seq);
            let back: Result<Vec<CanFrame>, _> = dg.frames().collect();
            proptest::prop_assert_eq!(back.unwrap(), frames);
        }

        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..300)) {
            if let Ok(dg) = decode(&bytes) {
                for _ in dg.frames() {}
            }
        }
    }
}
