//! The can-utils log format (`candump -l`, `candump -L`, what `canplayer` plays): one frame a
//! line, `(SECONDS.MICROS) IFACE ID#DATA`, e.g. `(1767225600.012345) vcan0 0CF029E2#0011223344556677`.
//!
//! Sans-I/O: [`parse_line`] turns one line into a [`DumpLine`]; the reader in
//! [`crate::replay`] numbers the lines so an error names the file and line. Classical CAN
//! data frames are returned as frames; remote frames, error frames (`CAN_ERR_FLAG` in the id)
//! and CAN FD frames (`ID##FLAGS DATA`) are recognised and returned as [`DumpLine::Other`]
//! (the gateway's buses carry none of them); anything else is an error. Blank lines and lines
//! starting with `#` are [`DumpLine::Blank`]. A trailing direction flag (`R` / `T`, written by
//! newer can-utils) is accepted.

use drivers::CanFrame;

/// `CAN_ERR_FLAG` of `linux/can.h`: an error frame's id carries it.
const CAN_ERR_FLAG: u32 = 0x2000_0000;

/// One parsed line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DumpLine<'a> {
    /// A classical CAN data frame.
    Frame {
        /// Receive time, UNIX ns.
        t_unix_ns: u64,
        /// Interface name as logged.
        interface: &'a str,
        /// The frame.
        frame: CanFrame,
    },
    /// A remote, error or CAN FD frame (well-formed, not for the gateway).
    Other {
        /// Receive time, UNIX ns.
        t_unix_ns: u64,
    },
    /// Blank or a `#` comment.
    Blank,
}

/// Why a line is not a can-utils log line (`&'static str`: never allocates).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DumpLineError(pub &'static str);

/// Parses one line of a candump log (without its line break).
///
/// # Errors
/// [`DumpLineError`] saying which part is malformed.
pub fn parse_line(line: &str) -> Result<DumpLine<'_>, DumpLineError> {
    let line = line.trim_end_matches('\r');
    let trimmed = line.trim();
    if trimmed.is_empty() || trimmed.starts_with('#') {
        return Ok(DumpLine::Blank);
    }
    let mut parts = trimmed.split_ascii_whitespace();
    let stamp = parts.next().ok_or(DumpLineError("empty line"))?;
    let interface = parts
        .next()
        .ok_or(DumpLineError("no interface after the time stamp"))?;
    let frame = parts
        .next()
        .ok_or(DumpLineError("no frame after the interface"))?;
    match parts.next() {
        None | Some("R" | "T") => {}
        Some(_) => return Err(DumpLineError("unexpected text after the frame")),
    }
    if parts.next().is_some() {
        return Err(DumpLineError("unexpected text after the frame"));
    }
    let t_unix_ns = parse_stamp(stamp)?;
    let (id_text, data_text) = frame
        .split_once('#')
        .ok_or(DumpLineError("frame without '#' between id and data"))?;
    let extended = match id_text.len() {
        3 => false,
        8 => true,
        _ => {
            return Err(DumpLineError(
                "id must be 3 (standard) or 8 (extended) hex digits",
            ));
        }
    };
    if !id_text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(DumpLineError("id is not hex"));
    }
    let id = u32::from_str_radix(id_text, 16).map_err(|_| DumpLineError("id is not hex"))?;
    if id & CAN_ERR_FLAG != 0 {
        // An error frame: classical data, 8 bytes at most.
        hex_bytes(data_text, &mut [0u8; 8])?;
        return Ok(DumpLine::Other { t_unix_ns });
    }
    if let Some(fd) = data_text.strip_prefix('#') {
        // CAN FD: `ID##<flags nibble><data>`, up to 64 bytes.
        let mut flags = fd.chars();
        if !flags.next().is_some_and(|c| c.is_ascii_hexdigit()) {
            return Err(DumpLineError(
                "CAN FD frame without its flags digit after '##'",
            ));
        }
        hex_bytes(flags.as_str(), &mut [0u8; 64])?;
        CanFrame::new(id, extended, &[])
            .map_err(|_| DumpLineError("id out of range for its length"))?;
        return Ok(DumpLine::Other { t_unix_ns });
    }
    if let Some(rtr) = data_text.strip_prefix('R') {
        // A remote frame: `ID#R`, with an optional length digit 0..=8.
        if !(rtr.is_empty() || matches!(rtr.as_bytes(), [b'0'..=b'8'])) {
            return Err(DumpLineError("remote frame length must be one digit 0..=8"));
        }
        CanFrame::new(id, extended, &[])
            .map_err(|_| DumpLineError("id out of range for its length"))?;
        return Ok(DumpLine::Other { t_unix_ns });
    }
    // A classical data frame; 8 bytes may carry a DLC of 9..=F as `_X` (candump -8).
    let data_text = match data_text.split_once('_') {
        Some((d, dlc)) => {
            if d.replace('.', "").len() != 16
                || dlc.len() != 1
                || !matches!(dlc.as_bytes()[0], b'9' | b'A'..=b'F' | b'a'..=b'f')
            {
                return Err(DumpLineError(
                    "'_' must follow 8 data bytes and give a DLC of 9..F",
                ));
            }
            d
        }
        None => data_text,
    };
    let mut data = [0u8; 8];
    let n = hex_bytes(data_text, &mut data)?;
    let frame = CanFrame::new(id, extended, &data[..n])
        .map_err(|_| DumpLineError("id out of range for its length"))?;
    Ok(DumpLine::Frame {
        t_unix_ns,
        interface,
        frame,
    })
}

/// Hex data bytes, optionally separated by `.` (canplayer reads them; candump never writes
/// them), into `out`; returns how many.
fn hex_bytes(text: &str, out: &mut [u8]) -> Result<usize, DumpLineError> {
    let bytes = text.as_bytes();
    let mut n = 0;
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'.' {
            i += 1;
            continue;
        }
        if i + 1 >= bytes.len() || bytes[i + 1] == b'.' {
            return Err(DumpLineError("odd number of hex digits in the data"));
        }
        if n == out.len() {
            return Err(if out.len() == 8 {
                DumpLineError("more than 8 data bytes in a classical CAN frame")
            } else {
                DumpLineError("more than 64 data bytes in a CAN FD frame")
            });
        }
        let hex = |c: u8| (c as char).to_digit(16);
        let (Some(h), Some(l)) = (hex(bytes[i]), hex(bytes[i + 1])) else {
            return Err(DumpLineError("data is not hex"));
        };
        out[n] = (h * 16 + l) as u8;
        n += 1;
        i += 2;
    }
    Ok(n)
}

/// `(SECONDS.MICROS)` → UNIX ns.
fn parse_stamp(s: &str) -> Result<u64, DumpLineError> {
    const BAD: DumpLineError = DumpLineError("time stamp must be (SECONDS.MICROSECONDS)");
    let inner = s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or(BAD)?;
    let (sec, frac) = inner.split_once('.').ok_or(BAD)?;
    if sec.is_empty()
        || frac.is_empty()
        || frac.len() > 9
        || !sec.bytes().all(|b| b.is_ascii_digit())
        || !frac.bytes().all(|b| b.is_ascii_digit())
    {
        return Err(BAD);
    }
    let sec: u64 = sec.parse().map_err(|_| BAD)?;
    let frac_ns: u64 = frac.parse::<u64>().map_err(|_| BAD)? * 10u64.pow(9 - frac.len() as u32);
    sec.checked_mul(1_000_000_000)
        .and_then(|ns| ns.checked_add(frac_ns))
        .ok_or(BAD)
}

/// Whether `text` (the start of a file) looks like a candump log rather than MCAP: its
/// first non-blank, non-comment line starts with `(`.
#[must_use]
pub fn looks_like_candump(text: &[u8]) -> bool {
    text.split(|b| *b == b'\n')
        .map(|l| l.trim_ascii())
        .find(|l| !l.is_empty() && !l.starts_with(b"#"))
        .is_some_and(|l| l.starts_with(b"("))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_of_candump_l_parse() {
        let l = parse_line("(1767225600.012345) vcan0 0CF029E2#0011223344556677").unwrap();
        let DumpLine::Frame {
            t_unix_ns,
            interface,
            frame,
        } = l
        else {
            panic!("{l:?}")
        };
        assert_eq!(t_unix_ns, 1_767_225_600_012_345_000);
        assert_eq!(interface, "vcan0");
        assert_eq!(frame.id(), 0x0CF0_29E2);
        assert!(frame.is_extended());
        assert_eq!(frame.data(), &[0, 0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77]);
        let DumpLine::Frame { frame, .. } = parse_line("(1.5) can0 123#").unwrap() else {
            panic!()
        };
        assert!(!frame.is_extended());
        assert!(frame.data().is_empty());
        assert!(matches!(
            parse_line("(1.000001) can0 123#R").unwrap(),
            DumpLine::Other { .. }
        ));
        assert!(matches!(
            parse_line("(1.000001) can0 20000004#0000000000000000").unwrap(),
            DumpLine::Other { .. }
        ));
        assert!(matches!(
            parse_line("(1.000001) can0 123##1AABB").unwrap(),
            DumpLine::Other { .. }
        ));
        assert!(matches!(
            parse_line("(1.000001) can0 123#AABB T").unwrap(),
            DumpLine::Frame { .. }
        ));
        // CAN FD: 64 bytes with '.' separators; a classical frame with DLC 9..F; RTR lengths.
        let fd = format!("(1.000001) can0 0CF029E2##3{}", "00.".repeat(64));
        assert!(matches!(parse_line(&fd).unwrap(), DumpLine::Other { .. }));
        let fd65 = format!("(1.000001) can0 0CF029E2##3{}", "00".repeat(65));
        assert!(parse_line(&fd65).unwrap_err().0.contains("more than 64"));
        let DumpLine::Frame { frame, .. } =
            parse_line("(1.000001) can0 123#11.22.33.44.55.66.77.88_F").unwrap()
        else {
            panic!()
        };
        assert_eq!(
            frame.data(),
            &[0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77, 0x88]
        );
        assert!(matches!(
            parse_line("(1.000001) can0 123#R8").unwrap(),
            DumpLine::Other { .. }
        ));
        assert_eq!(parse_line("").unwrap(), DumpLine::Blank);
        assert_eq!(parse_line("# comment").unwrap(), DumpLine::Blank);
    }

    #[test]
    fn malformed_lines_are_errors_that_say_what_is_wrong() {
        for (line, what) in [
            ("1767225600.012345 vcan0 123#00", "time stamp"),
            ("(1767225600) vcan0 123#00", "time stamp"),
            ("(x.1) vcan0 123#00", "time stamp"),
            ("(1.1) vcan0", "no frame"),
            ("(1.1) vcan0 12300", "'#'"),
            ("(1.1) vcan0 1234#00", "3 (standard) or 8"),
            ("(1.1) vcan0 12G#00", "not hex"),
            ("(1.1) vcan0 123#0", "odd number"),
            ("(1.1) vcan0 123#0G", "not hex"),
            ("(1.1) vcan0 123#000000000000000000", "more than 8"),
            ("(1.1) vcan0 40000000#00", "out of range"),
            ("(1.1) vcan0 800#00", "out of range"),
            ("(1.1) vcan0 123#00 extra", "after the frame"),
            ("(1.1) vcan0 +23#00", "not hex"),
            ("(1.1) vcan0 123##", "flags digit"),
            ("(1.1) vcan0 123##G00", "flags digit"),
            ("(1.1) vcan0 123##1001", "odd number"),
            ("(1.1) vcan0 123##0.0.", "odd number"),
            ("(1.1) vcan0 800##100", "out of range"),
            ("(1.1) vcan0 123#R9", "remote frame length"),
            ("(1.1) vcan0 123#R12", "remote frame length"),
            ("(1.1) vcan0 123#0011_9", "'_' must follow 8"),
            ("(1.1) vcan0 123#0011223344556677_7", "'_' must follow 8"),
            ("(1.1) vcan0 20000004#GG", "not hex"),
        ] {
            let e = parse_line(line).expect_err(line);
            assert!(e.0.contains(what), "{line}: {e}");
        }
    }

    #[test]
    fn a_candump_log_is_told_from_mcap() {
        assert!(looks_like_candump(b"\n(1.0) vcan0 123#00\n"));
        assert!(!looks_like_candump(b"\x89MCAP0\r\n"));
    }
}
