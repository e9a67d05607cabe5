//! Reading the gateway's MCAP logs back: every message in file order, and the per-tick view
//! the trainer (issue 6) and `gateway replay` need.
//!
//! The reader is linear (mcap's sans-I/O `LinearReader`, chunks decompressed on the fly, no
//! summary needed), so it reads files of a process that was killed: everything up to the last
//! chunk that was closed comes out, then one error of kind `UnexpectedEof` says where the file
//! ends. Files that are not MCAP, or MCAP files without this gateway's `/state` channel, are
//! refused up front with kind `InvalidData`.
//!
//! ```no_run
//! # fn main() -> Result<(), gateway_core::GatewayError> {
//! use gateway_core::logging::reader::LogReader;
//! for tick in LogReader::open("run.mcap".as_ref())?.ticks() {
//!     let tick = tick?; // the last item is an error if the file was cut short
//!     let x = tick.state.x;        // X_t = [q, qd, qdd]
//!     let u = tick.command.u;      // U_t as sent
//!     let _ = (x, u, tick.state.mode, tick.state.payload_attached);
//! }
//! # Ok(()) }
//! ```

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, BufReader, Read};
use std::path::{Path, PathBuf};

use mcap::records::Record as McapRecord;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde_json::Value;

use super::json::{MODES, SOURCES, source_name};
use super::schema::names;
use crate::error::GatewayError;
use crate::record::{CanRecord, CommandRecord, ReferenceRecord, StateRecord};

/// MCAP magic: `0x89 "MCAP" 0x30 "\r\n"`.
const MAGIC: [u8; 8] = [0x89, b'M', b'C', b'A', b'P', 0x30, b'\r', b'\n'];

/// One message.
#[derive(Debug, Clone, PartialEq)]
pub struct LogMessage {
    /// Channel topic (`/state`, `/can/vcan0/rx`, …).
    pub topic: String,
    /// MCAP log time, UNIX ns.
    pub log_time_ns: u64,
    /// MCAP publish time, UNIX ns (the kernel timestamp for received frames).
    pub publish_time_ns: u64,
    /// The decoded JSON body.
    pub body: Value,
}

/// One control tick: the state and the command of the same tick, and the reference if the
/// tick had one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// `/state`: X_t, U_{t-1}, mode, validity, payload, faults.
    pub state: StateRecord,
    /// `/command`: U_t as sent, its source, safe or not.
    pub command: CommandRecord,
    /// `/reference`, in run and collect mode.
    pub reference: Option<ReferenceRecord>,
}

fn invalid(path: &Path, why: impl core::fmt::Display) -> GatewayError {
    GatewayError::Io(io::Error::new(
        io::ErrorKind::InvalidData,
        format!("{}: {why}", path.display()),
    ))
}

fn truncated(path: &Path, messages: u64, why: impl core::fmt::Display) -> GatewayError {
    GatewayError::Io(io::Error::new(
        io::ErrorKind::UnexpectedEof,
        format!(
            "{}: log ends early after {messages} messages ({why}); everything before is intact — \
             the writer was stopped without finishing the file (crash, kill, power loss)",
            path.display()
        ),
    ))
}

/// A log opened for linear reading.
pub struct LogReader {
    path: PathBuf,
    file: BufReader<File>,
    reader: LinearReader,
    /// Channel id → (topic, schema name).
    channels: HashMap<u16, (String, String)>,
    schemas: HashMap<u16, String>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    library: String,
    messages: u64,
    /// Queued first message found while checking the file in `open`.
    peeked: Option<LogMessage>,
    finished: bool,
    done: bool,
}

impl core::fmt::Debug for LogReader {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("LogReader")
            .field("path", &self.path)
            .field("messages", &self.messages)
            .finish_non_exhaustive()
    }
}

enum Step {
    Message(LogMessage),
    Other,
    End,
}

impl LogReader {
    /// Opens `path`, checks it is MCAP and that it carries this gateway's `/state` channel
    /// (reading up to its first message, or the end of a file with none).
    ///
    /// # Errors
    /// Kind `NotFound`/… from the OS, `InvalidData` for a foreign or non-MCAP file,
    /// `UnexpectedEof` for a file cut off before its first message.
    pub fn open(path: &Path) -> Result<Self, GatewayError> {
        let mut f = File::open(path).map_err(|e| crate::error::context(path.display(), e))?;
        let mut magic = [0u8; 8];
        let n =
            read_full(&mut f, &mut magic).map_err(|e| crate::error::context(path.display(), e))?;
        if n < 8 || magic != MAGIC {
            return Err(invalid(
                path,
                "not an MCAP file (no MCAP magic at the start)",
            ));
        }
        let mut r = Self {
            path: path.to_path_buf(),
            file: BufReader::with_capacity(1 << 20, f),
            reader: LinearReader::new_with_options(
                LinearReaderOptions::default()
                    .with_skip_start_magic(true)
                    .with_skip_end_magic(false),
            ),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            metadata: Vec::new(),
            library: String::new(),
            messages: 0,
            peeked: None,
            finished: false,
            done: false,
        };
        // Read until the first message (channels are registered before any message).
        loop {
            match r.step() {
                Ok(Step::Message(m)) => {
                    r.peeked = Some(m);
                    break;
                }
                Ok(Step::Other) => {}
                Ok(Step::End) => break,
                Err(e) => return Err(e),
            }
        }
        let ours = r
            .channels
            .values()
            .any(|(t, s)| t == "/state" && s == names::STATE);
        if !ours {
            return Err(invalid(
                path,
                format!(
                    "an MCAP file, but not an excavator-nmpc gateway log (no /state channel with schema {}; library {:?})",
                    names::STATE,
                    r.library
                ),
            ));
        }
        Ok(r)
    }

    /// The file.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The MCAP header's library string (`excavator-nmpc-gateway/<version>` for ours).
    #[must_use]
    pub fn library(&self) -> &str {
        &self.library
    }

    /// Metadata records seen so far (all of them once the iteration has ended): `config`,
    /// `build`, `run`, and `summary` when the file was finished.
    #[must_use]
    pub fn metadata(&self) -> &[(String, BTreeMap<String, String>)] {
        &self.metadata
    }

    /// The metadata record `name`, if seen.
    #[must_use]
    pub fn metadata_named(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| m)
    }

    /// `true` once the file's footer was read (the writer finished it).
    #[must_use]
    pub const fn finished(&self) -> bool {
        self.finished
    }

    /// Messages returned so far.
    #[must_use]
    pub const fn messages_read(&self) -> u64 {
        self.messages
    }

    fn step(&mut self) -> Result<Step, GatewayError> {
        loop {
            let Some(ev) = self.reader.next_event() else {
                return Ok(Step::End);
            };
            let ev = match ev {
                Ok(ev) => ev,
                Err(e) => return Err(truncated(&self.path, self.messages, e)),
            };
            match ev {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need);
                    let n = loop {
                        match self.file.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                            Err(e) => {
                                return Err(crate::error::context(self.path.display(), e));
                            }
                        }
                    };
                    self.reader.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    let rec = mcap::parse_record(opcode, data)
                        .map_err(|e| truncated(&self.path, self.messages, e))?;
                    return Ok(match rec {
                        McapRecord::Header(h) => {
                            self.library = h.library;
                            Step::Other
                        }
                        McapRecord::Schema { header, .. } => {
                            self.schemas.insert(header.id, header.name);
                            Step::Other
                        }
                        McapRecord::Channel(c) => {
                            let schema =
                                self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                            self.channels.insert(c.id, (c.topic, schema));
                            Step::Other
                        }
                        McapRecord::Metadata(m) => {
                            self.metadata.push((m.name, m.metadata));
                            Step::Other
                        }
                        McapRecord::Footer(_) => {
                            self.finished = true;
                            Step::Other
                        }
                        McapRecord::Message { header, data } => {
                            let topic = self
                                .channels
                                .get(&header.channel_id)
                                .map(|(t, _)| t.clone())
                                .unwrap_or_default();
                            let body: Value = serde_json::from_slice(&data).map_err(|e| {
                                invalid(
                                    &self.path,
                                    format!(
                                        "message {} on {topic} is not JSON: {e}",
                                        self.messages
                                    ),
                                )
                            })?;
                            Step::Message(LogMessage {
                                topic,
                                log_time_ns: header.log_time,
                                publish_time_ns: header.publish_time,
                                body,
                            })
                        }
                        _ => Step::Other,
                    });
                }
            }
        }
    }

    /// The next message, in file order. After the last one: `None` for a finished file; for
    /// one that was cut short, one `Err` of kind `UnexpectedEof`, then `None`.
    pub fn next_message(&mut self) -> Option<Result<LogMessage, GatewayError>> {
        if let Some(m) = self.peeked.take() {
            self.messages += 1;
            return Some(Ok(m));
        }
        if self.done {
            return None;
        }
        loop {
            match self.step() {
                Ok(Step::Message(m)) => {
                    self.messages += 1;
                    return Some(Ok(m));
                }
                Ok(Step::Other) => {}
                Ok(Step::End) => {
                    self.done = true;
                    return None;
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
    }

    /// Iterates over the ticks (pairs of `/state` and `/command` of the same tick).
    #[must_use]
    pub fn ticks(self) -> Ticks {
        Ticks {
            reader: self,
            state: None,
            reference: None,
        }
    }
}

impl Iterator for LogReader {
    type Item = Result<LogMessage, GatewayError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_message()
    }
}

/// Iterator of [`Tick`]s; see [`LogReader::ticks`].
#[derive(Debug)]
pub struct Ticks {
    reader: LogReader,
    state: Option<StateRecord>,
    reference: Option<ReferenceRecord>,
}

impl Ticks {
    /// The underlying reader (metadata, path).
    #[must_use]
    pub const fn reader(&self) -> &LogReader {
        &self.reader
    }
}

impl Iterator for Ticks {
    type Item = Result<Tick, GatewayError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            let m = match self.reader.next_message()? {
                Ok(m) => m,
                Err(e) => return Some(Err(e)),
            };
            let bad = |what: &str| {
                Some(Err(invalid(
                    &self.reader.path,
                    format!(
                        "{what} message {} does not match its schema: {}",
                        self.reader.messages, m.body
                    ),
                )))
            };
            match m.topic.as_str() {
                "/state" => match decode_state(&m.body) {
                    Some(s) => {
                        self.state = Some(s);
                        self.reference = None;
                    }
                    None => return bad("/state"),
                },
                "/reference" => match decode_reference(&m.body) {
                    Some(r) => self.reference = Some(r),
                    None => return bad("/reference"),
                },
                "/command" => {
                    let Some(c) = decode_command(&m.body) else {
                        return bad("/command");
                    };
                    if let Some(s) = self.state.take().filter(|s| s.t_ns == c.t_ns) {
                        let reference = self.reference.take().filter(|r| r.t_ns == c.t_ns);
                        return Some(Ok(Tick {
                            state: s,
                            command: c,
                            reference,
                        }));
                    }
                }
                _ => {}
            }
        }
    }
}

fn read_full(f: &mut File, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn f(v: &Value) -> Option<f64> {
    if v.is_null() {
        Some(f64::NAN)
    } else {
        v.as_f64()
    }
}

fn arr<const N: usize>(v: &Value) -> Option<[f64; N]> {
    let a = v.as_array()?;
    if a.len() != N {
        return None;
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = f(x)?;
    }
    Some(out)
}

fn u(v: &Value) -> Option<u64> {
    v.as_u64()
}

/// `/state` JSON → record.
#[must_use]
pub fn decode_state(v: &Value) -> Option<StateRecord> {
    let q: [f64; 3] = arr(&v["q_rad"])?;
    let qd: [f64; 3] = arr(&v["qd_rad_s"])?;
    let qdd: [f64; 3] = arr(&v["qdd_rad_s2"])?;
    let mut x = [0.0; 9];
    x[..3].copy_from_slice(&q);
    x[3..6].copy_from_slice(&qd);
    x[6..].copy_from_slice(&qdd);
    let valid_v = v["valid"].as_array()?;
    if valid_v.len() != 3 {
        return None;
    }
    let mut valid = [false; 3];
    for (o, b) in valid.iter_mut().zip(valid_v) {
        *o = b.as_bool()?;
    }
    let mode_name = v["mode"].as_str()?;
    Some(StateRecord {
        t_ns: u(&v["t_ns"])?,
        mode: *MODES.iter().find(|m| m.name() == mode_name)?,
        x,
        valid,
        u_prev: arr(&v["u_prev"])?,
        engine_rpm_measured: f(&v["engine_rpm_measured"])?,
        grapple_pin_m: arr(&v["grapple_pin_m"])?,
        payload_attached: v["payload_attached"].as_bool()?,
        payload_kg: f(&v["payload_kg"])?,
        faults: u(&v["faults"])?,
    })
}

/// `/command` JSON → record.
#[must_use]
pub fn decode_command(v: &Value) -> Option<CommandRecord> {
    let src = v["source"].as_str()?;
    Some(CommandRecord {
        t_ns: u(&v["t_ns"])?,
        source: *SOURCES.iter().find(|s| source_name(**s) == src)?,
        u_raw: arr(&v["u_raw"])?,
        u: arr(&v["u"])?,
        safe: v["safe"].as_bool()?,
        limited: v["limited"].as_bool()?,
    })
}

/// `/reference` JSON → record.
#[must_use]
pub fn decode_reference(v: &Value) -> Option<ReferenceRecord> {
    Some(ReferenceRecord {
        t_ns: u(&v["t_ns"])?,
        r_y: arr(&v["r_y_rad"])?,
        r_yd: arr(&v["r_yd_rad_s"])?,
        target: arr(&v["target_rad"])?,
        goal_id: u32::try_from(u(&v["goal_id"])?).ok()?,
        waypoint: u8::try_from(u(&v["waypoint"])?).ok()?,
    })
}

/// `/can/<if>/rx|tx` JSON → record (bus index 0; the topic names the bus).
#[must_use]
pub fn decode_can(v: &Value) -> Option<CanRecord> {
    let data: Vec<u8> = v["data"]
        .as_array()?
        .iter()
        .map(|b| b.as_u64().and_then(|b| u8::try_from(b).ok()))
        .collect::<Option<_>>()?;
    let id = u32::try_from(u(&v["id"])?).ok()?;
    Some(CanRecord {
        t_ns: u(&v["t_ns"])?,
        kernel_ts_ns: v["kernel_ts_ns"].as_u64(),
        bus: 0,
        frame: drivers::CanFrame::new(id, v["is_extended"].as_bool()?, &data).ok()?,
    })
}
