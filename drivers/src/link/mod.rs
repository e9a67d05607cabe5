//! Supervisory link between the remote station and the gateway: versioned, authenticated UDP
//! packets with a sequence number, a 64-packet anti-replay window and a maximum age.
//!
//! Packet layout (little-endian; design from `research/protocols_and_safety.md` §5):
//!
//! ```text
//! off len field
//!  0   2  magic "XL" (0x58 0x4C)
//!  2   1  version = 2
//!  3   1  suite: 1 = ChaCha20-Poly1305 (body encrypted), 2 = HMAC-SHA256 (body in clear)
//!  4   1  kind: 1 goal, 2 mode request, 3 heartbeat, 4 telemetry
//!  5   1  reserved, 0
//!  6   2  body length
//!  8  16  session id: 16 random bytes the sender draws at every start, the HKDF salt of its keys
//! 24   8  sequence number (per session, strictly increasing, from 1)
//! 32   8  sender timestamp, ns (UNIX time; the two hosts' clocks must agree within max age)
//! 40   n  body (see [`message`])
//! 40+n    tag: 16 bytes (Poly1305) or 32 bytes (HMAC-SHA256)
//! ```
//!
//! The 40 header bytes are authenticated (AEAD associated data, or HMAC input before the body).
//!
//! Keys: one pre-shared 32-byte key (PSK). Every session has its own key,
//! `HKDF-SHA256(salt = session id, IKM = PSK, info = "excavator-nmpc link v2 " + direction +
//! " " + suite)`, 32 bytes (RFC 5869); the AEAD nonce is 4 zero bytes then the sequence number.
//! A (key, nonce) pair can only repeat if two senders draw the same 128-bit session id, which
//! is negligible (version 1 put a random 32-bit session id in the nonce under one key for
//! every session: one-shot `remote` commands all send sequence 1, and after ~9,300 of them two
//! collided with ~1 % probability, handing an eavesdropper the keystream and the Poly1305 key).
//! The direction in the info keeps a packet from being reflected back to its sender; the suite
//! keeps one key from serving two algorithms. The sender derives its key once, at
//! [`LinkSender::new`]; the receiver derives a session's key when it first hears the session
//! (one HKDF, into a scratch slot), keeps it in the session's slot only once a packet of the
//! session has authenticated, and re-uses it from there: a forged packet with a new session id
//! costs one HKDF and changes nothing.
//!
//! Receiving, in order: length, magic, version, suite, kind, body length; if the session is
//! tracked, a window check (no state change); the tag (under the session's key); then the age;
//! only then the window moves (RFC 4303 A2: verify before updating). Everything is in place in
//! the caller's buffer: no allocation.
//!
//! Several station processes may talk at once (a heartbeat in one terminal, one-shot `goal` and
//! `mode` commands from another), so the receiver keeps a replay window for each of the
//! [`SESSIONS`] most recently heard sessions, not only the newest one: a one-shot command sealed
//! just before another process's heartbeat, and delivered just after it, is still accepted. Two
//! rules keep what the single window guaranteed:
//! - a session no longer tracked cannot replay itself: a packet from an unknown session must be
//!   newer than the last packet of every session evicted so far, and stays so for as long as
//!   its session is tracked again ([`LinkError::OldSession`]);
//! - commands (goals and mode requests) take effect in the order they were issued, whichever
//!   session and whatever the delivery order: a command older than the last accepted command
//!   is refused ([`LinkError::Superseded`]), so a delayed "run" never overrides a newer "stop"
//!   (idle and stop themselves are honoured whenever they arrive: they only make it safer).

pub mod message;
pub mod replay;

use chacha20poly1305::aead::AeadInOut;
use chacha20poly1305::{ChaCha20Poly1305, KeyInit, Nonce, Tag};
use hkdf::Hkdf;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use zeroize::Zeroize;

use crate::error::{KeyError, LinkError};
pub use message::{
    Goal, LinkMessage, MAX_BODY_LEN, MAX_WAYPOINTS, Marker, ModeRequest, OperatingMode, Telemetry,
    Waypoint,
};
pub use replay::ReplayWindow;

/// Magic bytes.
pub const MAGIC: [u8; 2] = *b"XL";
/// Protocol version (2: per-session keys and 16-byte session ids; 3: telemetry's fault bits
/// are 64 wide). A datagram of another version is refused before anything else is read.
pub const VERSION: u8 = 3;
/// Header length.
pub const HEADER_LEN: usize = 40;
/// Largest tag.
pub const MAX_TAG_LEN: usize = 32;
/// Largest packet; a receive buffer of this size always suffices.
pub const MAX_PACKET_LEN: usize = HEADER_LEN + MAX_BODY_LEN + MAX_TAG_LEN;

type HmacSha256 = Hmac<Sha256>;

/// A pre-shared 32-byte key. `Debug` does not print it; it is wiped from memory on drop
/// (as are the cipher and MAC states derived from it, through the RustCrypto `zeroize` features).
#[derive(Clone, PartialEq, Eq)]
pub struct LinkKey([u8; 32]);

impl Drop for LinkKey {
    fn drop(&mut self) {
        self.0.zeroize();
    }
}

impl core::fmt::Debug for LinkKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("LinkKey(<redacted>)")
    }
}

impl LinkKey {
    /// A key from raw bytes.
    #[must_use]
    pub const fn from_bytes(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    /// Parses a key file's contents: 64 hex digits, surrounding whitespace ignored (reading
    /// the file is the gateway's job).
    ///
    /// # Errors
    /// [`KeyError`] for a wrong length, a non-hex character, or an all-zero key.
    pub fn parse_hex(text: &str) -> Result<Self, KeyError> {
        let t = text.trim();
        if t.len() != 64 {
            return Err(KeyError::Length(t.chars().count()));
        }
        let mut k = [0u8; 32];
        for (i, pair) in t.as_bytes().chunks_exact(2).enumerate() {
            let hi = hex_val(pair[0]).ok_or(KeyError::NotHex(2 * i))?;
            let lo = hex_val(pair[1]).ok_or(KeyError::NotHex(2 * i + 1))?;
            k[i] = hi << 4 | lo;
        }
        if k == [0; 32] {
            return Err(KeyError::AllZero);
        }
        let key = Self(k);
        k.zeroize();
        Ok(key)
    }

    /// The key of one session: HKDF-SHA256 with the session id as salt and the PSK as input
    /// keying material, for one direction and one suite.
    fn session_key(&self, dir: Direction, suite: AuthSuite, session: &SessionId) -> [u8; 32] {
        let dir_label: &[u8] = match dir {
            Direction::StationToGateway => b"station->gateway",
            Direction::GatewayToStation => b"gateway->station",
        };
        let suite_label: &[u8] = match suite {
            AuthSuite::ChaCha20Poly1305 => b"chacha20poly1305",
            AuthSuite::HmacSha256 => b"hmac-sha256",
        };
        let mut okm = [0u8; 32];
        let hk = Hkdf::<Sha256>::new(Some(&session.0), &self.0);
        // 32 bytes is far below HKDF's 255 × 32 limit: this cannot fail.
        let _ = hk.expand_multi_info(
            &[b"excavator-nmpc link v2 ", dir_label, b" ", suite_label],
            &mut okm,
        );
        okm
    }
}

const fn hex_val(c: u8) -> Option<u8> {
    match c {
        b'0'..=b'9' => Some(c - b'0'),
        b'a'..=b'f' => Some(c - b'a' + 10),
        b'A'..=b'F' => Some(c - b'A' + 10),
        _ => None,
    }
}

/// A session id: the 16 random bytes a sender draws at every start (the gateway reads them
/// from the kernel's random source), carried in every packet header and used as the HKDF salt
/// of the session's key. Two senders must never share one: draw it at random, never count.
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct SessionId([u8; 16]);

impl SessionId {
    /// Length in bytes.
    pub const LEN: usize = 16;

    /// A session id from its bytes (draw them at random).
    #[must_use]
    pub const fn from_bytes(bytes: [u8; 16]) -> Self {
        Self(bytes)
    }

    /// Its bytes.
    #[must_use]
    pub const fn to_bytes(self) -> [u8; 16] {
        self.0
    }

    /// The first four bytes, little-endian: a short name for logs, not unique.
    #[must_use]
    pub const fn short(self) -> u32 {
        u32::from_le_bytes([self.0[0], self.0[1], self.0[2], self.0[3]])
    }
}

impl core::fmt::Display for SessionId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        Ok(())
    }
}

impl core::fmt::Debug for SessionId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "SessionId({self})")
    }
}

/// Which way a packet travels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Remote station → gateway (goals, mode, heartbeat).
    StationToGateway,
    /// Gateway → remote station (telemetry, heartbeat).
    GatewayToStation,
}

/// Authentication suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AuthSuite {
    /// ChaCha20-Poly1305 AEAD, body encrypted, 16-byte tag.
    #[serde(rename = "chacha20poly1305")]
    ChaCha20Poly1305,
    /// HMAC-SHA256, body in clear, 32-byte tag.
    HmacSha256,
}

impl AuthSuite {
    const fn id(self) -> u8 {
        match self {
            Self::ChaCha20Poly1305 => 1,
            Self::HmacSha256 => 2,
        }
    }

    /// Tag length in bytes.
    #[must_use]
    pub const fn tag_len(self) -> usize {
        match self {
            Self::ChaCha20Poly1305 => 16,
            Self::HmacSha256 => 32,
        }
    }
}

#[derive(Clone)]
enum Auth {
    Aead(ChaCha20Poly1305),
    Hmac(HmacSha256),
}

impl Auth {
    /// The authenticator of one session (one HKDF).
    fn derive(key: &LinkKey, suite: AuthSuite, dir: Direction, session: &SessionId) -> Self {
        let mut k = key.session_key(dir, suite, session);
        let auth = match suite {
            AuthSuite::ChaCha20Poly1305 => Self::Aead(ChaCha20Poly1305::new(&k.into())),
            AuthSuite::HmacSha256 => match <HmacSha256 as KeyInit>::new_from_slice(&k) {
                Ok(m) => Self::Hmac(m),
                // 32 bytes is always a valid HMAC key.
                Err(_) => Self::Aead(ChaCha20Poly1305::new(&k.into())),
            },
        };
        k.zeroize();
        auth
    }

    /// Checks the tag of `header ‖ body` (decrypting `body` in place for the AEAD).
    fn open(&self, seq: u64, header: &[u8], body: &mut [u8], tag: &[u8]) -> Result<(), LinkError> {
        match self {
            Self::Aead(c) => {
                let tag = Tag::try_from(tag).map_err(|_| LinkError::Tag)?;
                c.decrypt_inout_detached(&nonce(seq), header, body.into(), &tag)
                    .map_err(|_| LinkError::Tag)
            }
            Self::Hmac(m) => {
                let mut m = m.clone();
                m.update(header);
                m.update(body);
                m.verify_slice(tag).map_err(|_| LinkError::Tag)
            }
        }
    }
}

/// The AEAD nonce: every session has its own key, so the sequence number alone is unique.
fn nonce(seq: u64) -> Nonce {
    let mut n = [0u8; 12];
    n[4..].copy_from_slice(&seq.to_le_bytes());
    n.into()
}

/// Builds packets for one direction.
#[derive(Clone)]
pub struct LinkSender {
    auth: Auth,
    suite: AuthSuite,
    session: SessionId,
    next_seq: u64,
}

impl LinkSender {
    /// A sender for `dir`, starting at sequence number 1, with the session key derived from
    /// `key` and `session` (one HKDF, here only). `session` must be drawn at random at every
    /// start: two senders with the same session id would reuse nonces under one key.
    #[must_use]
    pub fn new(key: &LinkKey, suite: AuthSuite, dir: Direction, session: SessionId) -> Self {
        Self {
            auth: Auth::derive(key, suite, dir, &session),
            suite,
            session,
            next_seq: 1,
        }
    }

    /// Its session id.
    #[must_use]
    pub const fn session(&self) -> SessionId {
        self.session
    }

    /// Sequence number the next packet will carry.
    #[must_use]
    pub const fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Seals `msg` stamped `t_send_ns` into `out`; returns the packet length.
    ///
    /// # Errors
    /// [`LinkError::BufferTooSmall`], [`LinkError::SequenceExhausted`].
    pub fn seal(
        &mut self,
        msg: &LinkMessage,
        t_send_ns: u64,
        out: &mut [u8],
    ) -> Result<usize, LinkError> {
        if self.next_seq == u64::MAX {
            return Err(LinkError::SequenceExhausted);
        }
        let seq = self.next_seq;
        let tag_len = self.suite.tag_len();
        if out.len() < HEADER_LEN + tag_len {
            return Err(LinkError::BufferTooSmall);
        }
        let room = out.len() - HEADER_LEN - tag_len;
        let body_len = message::write_body(msg, &mut out[HEADER_LEN..HEADER_LEN + room])?;
        let (header, rest) = out.split_at_mut(HEADER_LEN);
        header[0..2].copy_from_slice(&MAGIC);
        header[2] = VERSION;
        header[3] = self.suite.id();
        header[4] = msg.kind();
        header[5] = 0;
        header[6..8].copy_from_slice(&(body_len as u16).to_le_bytes());
        header[8..24].copy_from_slice(&self.session.0);
        header[24..32].copy_from_slice(&seq.to_le_bytes());
        header[32..40].copy_from_slice(&t_send_ns.to_le_bytes());
        let (body, tail) = rest.split_at_mut(body_len);
        match &self.auth {
            Auth::Aead(c) => {
                let tag = c
                    .encrypt_inout_detached(&nonce(seq), header, body.into())
                    .map_err(|_| LinkError::Length(body_len))?;
                tail[..16].copy_from_slice(&tag);
            }
            Auth::Hmac(m) => {
                let mut m = m.clone();
                m.update(header);
                m.update(body);
                tail[..32].copy_from_slice(&m.finalize().into_bytes());
            }
        }
        self.next_seq += 1;
        Ok(HEADER_LEN + body_len + tag_len)
    }
}

#[cfg(test)]
impl LinkSender {
    /// Test-only: everything an eavesdropper learns about this sender's packet `seq` after a
    /// nonce collision (the keystream and the Poly1305 one-time key): the power to seal any
    /// header and body under this sender's key and the nonce of `seq`. Returns the tag.
    fn seal_raw(&self, seq: u64, header: &[u8], body: &mut [u8]) -> [u8; 16] {
        let Auth::Aead(c) = &self.auth else {
            panic!("AEAD suite only");
        };
        c.encrypt_inout_detached(&nonce(seq), header, body.into())
            .expect("short body")
            .into()
    }
}

/// Receiver limits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReceiverLimits {
    /// Oldest acceptable packet, ns.
    pub max_age_ns: u64,
    /// Largest tolerated lead of the sender's clock, ns.
    pub max_future_ns: u64,
}

/// An accepted packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    /// The message.
    pub msg: LinkMessage,
    /// Its session.
    pub session: SessionId,
    /// Its sequence number.
    pub seq: u64,
    /// Sender timestamp, ns.
    pub t_send_ns: u64,
}

/// Sessions whose replay windows a receiver keeps at once.
pub const SESSIONS: usize = 8;

/// One tracked session.
#[derive(Clone)]
struct SessionSlot {
    id: SessionId,
    /// The session's key, derived when the session was first heard.
    auth: Auth,
    window: ReplayWindow,
    /// Newest timestamp accepted from this session.
    last_t_ns: u64,
    /// Every packet must be newer than this: the evicted sessions' newest timestamp when the
    /// session was admitted, so a session evicted and heard again cannot replay what it sent
    /// before its eviction.
    floor_t_ns: u64,
}

/// Verifies packets of one direction.
#[derive(Clone)]
pub struct LinkReceiver {
    key: LinkKey,
    suite: AuthSuite,
    dir: Direction,
    limits: ReceiverLimits,
    slots: [Option<SessionSlot>; SESSIONS],
    /// The key of the last untracked session heard, derived but not admitted: it joins the
    /// slots only with a packet that authenticates, and a retry of the same session (a
    /// packet refused for its age, say) costs no second HKDF.
    scratch: Option<(SessionId, Auth)>,
    /// Session keys derived so far.
    derivations: u64,
    /// Session of the newest accepted packet.
    newest: Option<SessionId>,
    newest_t_ns: u64,
    /// Newest timestamp of any evicted session: an unknown session must be newer.
    evicted_t_ns: u64,
    /// Timestamp of the last accepted command (goal or mode request).
    last_command_t_ns: u64,
}

impl LinkReceiver {
    /// A receiver for packets travelling `dir`.
    #[must_use]
    pub fn new(key: &LinkKey, suite: AuthSuite, dir: Direction, limits: ReceiverLimits) -> Self {
        Self {
            key: key.clone(),
            suite,
            dir,
            limits,
            slots: core::array::from_fn(|_| None),
            scratch: None,
            derivations: 0,
            newest: None,
            newest_t_ns: 0,
            evicted_t_ns: 0,
            last_command_t_ns: 0,
        }
    }

    /// The session of the newest accepted packet.
    #[must_use]
    pub const fn session(&self) -> Option<SessionId> {
        self.newest
    }

    /// Session keys derived so far: one per untracked session id heard (a forged packet with
    /// a fresh id costs one HKDF and nothing more; a tracked session's key is cached).
    #[must_use]
    pub const fn key_derivations(&self) -> u64 {
        self.derivations
    }

    fn slot(&self, session: SessionId) -> Option<usize> {
        self.slots
            .iter()
            .position(|s| s.as_ref().is_some_and(|s| s.id == session))
    }

    /// Verifies (and, for the AEAD suite, decrypts in place) one datagram received at `now_ns`.
    ///
    /// # Errors
    /// [`LinkError`]: length, magic, version, suite, kind, tag, replayed, stale, future,
    /// old session, payload. The receiver's state changes only on success.
    pub fn open(&mut self, packet: &mut [u8], now_ns: u64) -> Result<Received, LinkError> {
        let tag_len = self.suite.tag_len();
        if packet.len() < HEADER_LEN || packet.len() > MAX_PACKET_LEN {
            return Err(LinkError::Length(packet.len()));
        }
        if packet[0..2] != MAGIC {
            return Err(LinkError::Magic);
        }
        if packet[2] != VERSION {
            return Err(LinkError::Version(packet[2]));
        }
        if packet[3] != self.suite.id() {
            return Err(LinkError::Suite(packet[3]));
        }
        if packet.len() < HEADER_LEN + tag_len {
            return Err(LinkError::Length(packet.len()));
        }
        let (header, rest) = packet.split_at_mut(HEADER_LEN);
        let kind = header[4];
        if !(1..=4).contains(&kind) {
            return Err(LinkError::Kind(kind));
        }
        let body_len = usize::from(u16::from_le_bytes([header[6], header[7]]));
        if header[5] != 0 || body_len + tag_len != rest.len() {
            return Err(LinkError::Length(HEADER_LEN + rest.len()));
        }
        let mut sid = [0u8; SessionId::LEN];
        sid.copy_from_slice(&header[8..24]);
        let session = SessionId(sid);
        let mut seq_b = [0u8; 8];
        seq_b.copy_from_slice(&header[24..32]);
        let seq = u64::from_le_bytes(seq_b);
        let mut t_b = [0u8; 8];
        t_b.copy_from_slice(&header[32..40]);
        let t_send_ns = u64::from_le_bytes(t_b);
        let slot = self.slot(session);
        let (body, tag) = rest.split_at_mut(body_len);
        // The session's key: from its slot, else derived (once) into the scratch slot.
        let auth = match slot.and_then(|i| self.slots[i].as_ref()) {
            Some(s) => &s.auth,
            None => {
                if self.scratch.as_ref().is_none_or(|(id, _)| *id != session) {
                    let a = Auth::derive(&self.key, self.suite, self.dir, &session);
                    self.derivations += 1;
                    self.scratch = Some((session, a));
                }
                match &self.scratch {
                    Some((_, a)) => a,
                    None => return Err(LinkError::Tag),
                }
            }
        };
        auth.open(seq, header, body, tag)?;
        // The replay window only after the tag: `Replayed` (like every error below) then
        // means the datagram is genuinely ours, sent again, which the gateway may treat as an
        // anomaly worth a trip; a forged header naming an old sequence number is a `Tag`
        // error, junk anyone can send. The window is still only updated on acceptance.
        if let Some(i) = slot
            && self.slots[i].as_ref().is_some_and(|s| !s.window.check(seq))
        {
            return Err(LinkError::Replayed(seq));
        }
        if t_send_ns > now_ns {
            let ahead_ns = t_send_ns - now_ns;
            if ahead_ns > self.limits.max_future_ns {
                return Err(LinkError::Future { ahead_ns });
            }
        } else {
            let age_ns = now_ns - t_send_ns;
            if age_ns > self.limits.max_age_ns {
                return Err(LinkError::Stale {
                    age_ns,
                    max_ns: self.limits.max_age_ns,
                });
            }
        }
        let floor_t_ns = match slot {
            Some(i) => self.slots[i].as_ref().map_or(0, |s| s.floor_t_ns),
            None => self.evicted_t_ns,
        };
        if t_send_ns <= floor_t_ns {
            return Err(LinkError::OldSession(session));
        }
        let msg = message::read_body(kind, body)?;
        let command = matches!(msg, LinkMessage::Goal(_) | LinkMessage::Mode(_));
        // Idle and stop make the machine safer whenever they arrive, so they are never refused
        // for their order; they still order what comes after them.
        let safe_side = matches!(
            msg,
            LinkMessage::Mode(ModeRequest::Idle | ModeRequest::Stop)
        );
        if command && !safe_side && t_send_ns < self.last_command_t_ns {
            return Err(LinkError::Superseded {
                behind_ns: self.last_command_t_ns - t_send_ns,
            });
        }
        // Accepted: only now does any state change.
        let i = slot.unwrap_or_else(|| self.admit(session));
        if let Some(s) = &mut self.slots[i] {
            s.window.accept(seq);
            s.last_t_ns = s.last_t_ns.max(t_send_ns);
        }
        if command {
            self.last_command_t_ns = self.last_command_t_ns.max(t_send_ns);
        }
        if t_send_ns >= self.newest_t_ns {
            self.newest = Some(session);
            self.newest_t_ns = t_send_ns;
        }
        Ok(Received {
            msg,
            session,
            seq,
            t_send_ns,
        })
    }

    /// A slot for a new session: a free one, else the one heard from longest ago, whose last
    /// timestamp then bounds every unknown session from below.
    fn admit(&mut self, session: SessionId) -> usize {
        let i = self
            .slots
            .iter()
            .position(Option::is_none)
            .unwrap_or_else(|| {
                let mut oldest = 0;
                for (j, s) in self.slots.iter().enumerate() {
                    if let (Some(s), Some(o)) = (s, &self.slots[oldest])
                        && s.last_t_ns < o.last_t_ns
                    {
                        oldest = j;
                    }
                }
                oldest
            });
        if let Some(victim) = &self.slots[i] {
            self.evicted_t_ns = self.evicted_t_ns.max(victim.last_t_ns);
        }
        // The key derived for this packet's authentication.
        let auth = match self.scratch.take() {
            Some((id, a)) if id == session => a,
            _ => {
                self.derivations += 1;
                Auth::derive(&self.key, self.suite, self.dir, &session)
            }
        };
        self.slots[i] = Some(SessionSlot {
            id: session,
            auth,
            window: ReplayWindow::new(),
            last_t_ns: 0,
            floor_t_ns: self.evicted_t_ns,
        });
        i
    }
}

#[cfg(test)]
mod tests;
