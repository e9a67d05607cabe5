//! Link tests. Crypto reference values come from Python's `hmac`/`hashlib` and the
//! `cryptography` package's ChaCha20Poly1305 (an independent implementation), computed with
//! the layout written out byte by byte below.

use super::*;

const KEY_HEX: &str = "000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f";
const LIMITS: ReceiverLimits = ReceiverLimits {
    max_age_ns: 200_000_000,
    max_future_ns: 50_000_000,
};
const T0: u64 = 1_000_000_000;

fn key() -> LinkKey {
    LinkKey::parse_hex(KEY_HEX).unwrap()
}

/// A test session id: `n` little-endian, then a fixed pattern (real ones are random).
fn sid(n: u32) -> SessionId {
    let mut b = [0xA5u8; 16];
    b[..4].copy_from_slice(&n.to_le_bytes());
    SessionId::from_bytes(b)
}

/// The session of the hand vectors.
const HAND_SESSION: [u8; 16] = [
    0x44, 0x33, 0x22, 0x11, 0x01, 0x23, 0x45, 0x67, 0x89, 0xAB, 0xCD, 0xEF, 0xFE, 0xDC, 0xBA, 0x98,
];

// Header of a heartbeat (counter 7), session 44332211 0123456789abcdef fedcba98, seq 1,
// t = 1e9 ns:
//   58 4C          magic "XL"
//   03             version (3: 64-bit telemetry faults; the key derivation is version 2's)
//   02 / 01        suite HMAC-SHA256 / ChaCha20-Poly1305
//   03             kind heartbeat
//   00             reserved
//   04 00          body length 4
//   44 33 .. 98    session id (16 bytes, as drawn)
//   01 00 .. 00    seq 1 LE (8 bytes)
//   00 CA 9A 3B 00 00 00 00   t = 1_000_000_000 = 0x3B9ACA00 LE
// body: 07 00 00 00 (counter 7 LE)
const HMAC_PACKET: [u8; 76] = [
    0x58, 0x4C, 0x03, 0x02, 0x03, 0x00, 0x04, 0x00, 0x44, 0x33, 0x22, 0x11, 0x01, 0x23, 0x45, 0x67,
    0x89, 0xAB, 0xCD, 0xEF, 0xFE, 0xDC, 0xBA, 0x98, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x00, 0xCA, 0x9A, 0x3B, 0x00, 0x00, 0x00, 0x00, // header
    0x07, 0x00, 0x00, 0x00, // body
    // HMAC-SHA256(session key, header || body), session key = HKDF-SHA256(salt = session id,
    // IKM = key, info = "excavator-nmpc link v2 station->gateway hmac-sha256"), 32 bytes
    0x25, 0xBE, 0x63, 0xEC, 0x88, 0xB3, 0x4D, 0x98, 0x9D, 0xAA, 0xE5, 0x01, 0x73, 0xFE, 0x27, 0x12,
    0xF2, 0x6D, 0x8E, 0x5C, 0x6A, 0xAB, 0x11, 0xE9, 0xA9, 0xC4, 0x46, 0x9F, 0x99, 0x65, 0x1F, 0xC1,
];

const AEAD_PACKET: [u8; 60] = [
    0x58, 0x4C, 0x03, 0x01, 0x03, 0x00, 0x04, 0x00, 0x44, 0x33, 0x22, 0x11, 0x01, 0x23, 0x45, 0x67,
    0x89, 0xAB, 0xCD, 0xEF, 0xFE, 0xDC, 0xBA, 0x98, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x00, 0xCA, 0x9A, 0x3B, 0x00, 0x00, 0x00, 0x00, // header = AAD
    // ChaCha20-Poly1305(session key (info "... station->gateway chacha20poly1305"),
    // nonce = 00 00 00 00 || seq LE) of 07 00 00 00: ciphertext then tag
    0x1A, 0x9E, 0xF9, 0xB3, 0xA7, 0x79, 0x07, 0x41, 0x69, 0x6E, 0x3B, 0x8F, 0x13, 0x8D, 0xDB, 0x7B,
    0x60, 0x0B, 0x71, 0x86,
];

#[test]
fn session_keys_match_reference() {
    let s = SessionId::from_bytes(HAND_SESSION);
    let hmac_key = [
        0x96, 0x6C, 0x2F, 0xD8, 0xC7, 0x5B, 0xFC, 0x0F, 0x1E, 0xE5, 0x7D, 0x55, 0x17, 0x0A, 0x0E,
        0x14, 0x16, 0x41, 0x75, 0xA7, 0x89, 0x93, 0xC5, 0xC9, 0x64, 0x0C, 0xE1, 0x0F, 0xF3, 0xE7,
        0x88, 0x32,
    ];
    let aead_key = [
        0x35, 0x94, 0xD2, 0x8F, 0xD3, 0x62, 0xD3, 0x86, 0x3C, 0x46, 0x3A, 0xC2, 0x6E, 0x02, 0x53,
        0x62, 0x13, 0x4E, 0x59, 0x50, 0x1F, 0x4A, 0xD4, 0xB1, 0xAA, 0x6D, 0x22, 0xCF, 0x49, 0x56,
        0x2E, 0x1B,
    ];
    let k = key();
    let d = Direction::StationToGateway;
    assert_eq!(k.session_key(d, AuthSuite::HmacSha256, &s), hmac_key);
    assert_eq!(k.session_key(d, AuthSuite::ChaCha20Poly1305, &s), aead_key);
    // Another direction, another session: other keys.
    let back = Direction::GatewayToStation;
    assert_ne!(k.session_key(back, AuthSuite::HmacSha256, &s), hmac_key);
    assert_ne!(k.session_key(d, AuthSuite::HmacSha256, &sid(1)), hmac_key);
}

#[test]
fn hand_vectors_seal_and_open() {
    for (suite, want) in [
        (AuthSuite::HmacSha256, &HMAC_PACKET[..]),
        (AuthSuite::ChaCha20Poly1305, &AEAD_PACKET[..]),
    ] {
        let session = SessionId::from_bytes(HAND_SESSION);
        let mut tx = LinkSender::new(&key(), suite, Direction::StationToGateway, session);
        let mut buf = [0u8; MAX_PACKET_LEN];
        let n = tx
            .seal(&LinkMessage::Heartbeat { counter: 7 }, T0, &mut buf)
            .unwrap();
        assert_eq!(&buf[..n], want, "{suite:?}");
        let mut rx = LinkReceiver::new(&key(), suite, Direction::StationToGateway, LIMITS);
        let mut p = want.to_vec();
        let got = rx.open(&mut p, T0 + 1_000_000).unwrap();
        assert_eq!(got.msg, LinkMessage::Heartbeat { counter: 7 });
        assert_eq!((got.session, got.seq, got.t_send_ns), (session, 1, T0));
    }
}

#[test]
fn rejections_are_typed_and_leave_state_alone() {
    let mut rx = LinkReceiver::new(
        &key(),
        AuthSuite::HmacSha256,
        Direction::StationToGateway,
        LIMITS,
    );
    let now = T0 + 1_000;
    let mut p = HMAC_PACKET;
    p[42] ^= 1; // body bit flip
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Tag));
    let mut p = HMAC_PACKET;
    p[72] ^= 0x80; // tag bit flip
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Tag));
    let mut p = HMAC_PACKET;
    p[10] ^= 4; // session id bit flip: another session's key
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Tag));
    // Version 1 (one key for every session) and version 2 (32-bit telemetry faults) are
    // refused.
    for old in [1, 2] {
        let mut p = HMAC_PACKET;
        p[2] = old;
        assert_eq!(rx.open(&mut p, now), Err(LinkError::Version(old)));
    }
    let mut p = HMAC_PACKET;
    p[0] = b'Y';
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Magic));
    let mut p = HMAC_PACKET;
    assert_eq!(rx.open(&mut p[..75], now), Err(LinkError::Length(75)));
    assert_eq!(rx.open(&mut [0u8; 10], now), Err(LinkError::Length(10)));
    // The AEAD packet at an HMAC receiver: suite mismatch, no downgrade.
    let mut p = AEAD_PACKET;
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Suite(1)));
    // Wrong direction: a gateway->station receiver with the same PSK rejects the tag.
    let mut other = LinkReceiver::new(
        &key(),
        AuthSuite::HmacSha256,
        Direction::GatewayToStation,
        LIMITS,
    );
    let mut p = HMAC_PACKET;
    assert_eq!(other.open(&mut p, now), Err(LinkError::Tag));
    // Stale and future.
    let mut p = HMAC_PACKET;
    assert_eq!(
        rx.open(&mut p, T0 + 200_000_001),
        Err(LinkError::Stale {
            age_ns: 200_000_001,
            max_ns: 200_000_000
        })
    );
    let mut p = HMAC_PACKET;
    assert_eq!(
        rx.open(&mut p, T0 - 50_000_001),
        Err(LinkError::Future {
            ahead_ns: 50_000_001
        })
    );
    // None of that moved the state: the genuine packet is accepted once, then replayed.
    assert_eq!(rx.session(), None);
    let mut p = HMAC_PACKET;
    assert!(rx.open(&mut p, now).is_ok());
    let mut p = HMAC_PACKET;
    assert_eq!(rx.open(&mut p, now), Err(LinkError::Replayed(1)));
}

#[test]
fn window_reorders_and_sessions_only_move_forward() {
    let suite = AuthSuite::ChaCha20Poly1305;
    let mut tx = LinkSender::new(&key(), suite, Direction::GatewayToStation, sid(1));
    let mut rx = LinkReceiver::new(&key(), suite, Direction::GatewayToStation, LIMITS);
    let mut pkts = Vec::new();
    for i in 0..70u64 {
        let mut b = [0u8; MAX_PACKET_LEN];
        let n = tx
            .seal(
                &LinkMessage::Heartbeat { counter: i as u32 },
                T0 + i,
                &mut b,
            )
            .unwrap();
        pkts.push(b[..n].to_vec());
    }
    let now = T0 + 100;
    // Deliver 69 first, then 10 (69 - 10 = 59 < 64: inside the window), then 4 (65 back: outside).
    assert!(rx.open(&mut pkts[69].clone(), now).is_ok());
    assert!(rx.open(&mut pkts[10].clone(), now).is_ok());
    assert_eq!(
        rx.open(&mut pkts[10].clone(), now),
        Err(LinkError::Replayed(11))
    );
    assert_eq!(
        rx.open(&mut pkts[4].clone(), now),
        Err(LinkError::Replayed(5))
    );
    // A restarted sender (new session, newer timestamps) is followed.
    let mut tx2 = LinkSender::new(&key(), suite, Direction::GatewayToStation, sid(2));
    let mut b = [0u8; MAX_PACKET_LEN];
    let n = tx2
        .seal(&LinkMessage::Heartbeat { counter: 0 }, T0 + 80, &mut b)
        .unwrap();
    assert_eq!(rx.open(&mut b[..n].to_vec(), now).unwrap().seq, 1);
    assert_eq!(rx.session(), Some(sid(2)));
    // The first session is still tracked: its undelivered heartbeat is accepted, once.
    assert!(rx.open(&mut pkts[20].clone(), now).is_ok());
    assert_eq!(
        rx.open(&mut pkts[20].clone(), now),
        Err(LinkError::Replayed(21))
    );
    assert_eq!(rx.session(), Some(sid(2)), "the newest packet's session");
}

fn sealed(tx: &mut LinkSender, msg: LinkMessage, t_ns: u64) -> Vec<u8> {
    let mut b = [0u8; MAX_PACKET_LEN];
    let n = tx.seal(&msg, t_ns, &mut b).unwrap();
    b[..n].to_vec()
}

fn station(session: u32) -> LinkSender {
    LinkSender::new(
        &key(),
        AuthSuite::ChaCha20Poly1305,
        Direction::StationToGateway,
        sid(session),
    )
}

fn gateway_rx() -> LinkReceiver {
    LinkReceiver::new(
        &key(),
        AuthSuite::ChaCha20Poly1305,
        Direction::StationToGateway,
        LIMITS,
    )
}

const GOAL: LinkMessage = LinkMessage::Goal(Goal::Joints {
    goal_id: 9,
    q_rad: [0.3, 0.6, -1.7],
});

#[test]
fn a_command_sealed_before_another_stations_heartbeat_but_delivered_after_it_is_accepted() {
    // The race seen under UML: `remote goal` seals at t, a heartbeat process seals at t + 5 ms
    // and is delivered first.
    let mut rx = gateway_rx();
    let mut beat = station(0xB0);
    let mut cmd = station(0xC0);
    let now = T0 + 50_000_000;
    let mut b0 = sealed(&mut beat, LinkMessage::Heartbeat { counter: 0 }, T0);
    assert!(rx.open(&mut b0, now).is_ok());
    let mut goal = sealed(&mut cmd, GOAL, T0 + 10_000_000);
    let mut b1 = sealed(
        &mut beat,
        LinkMessage::Heartbeat { counter: 1 },
        T0 + 15_000_000,
    );
    assert!(rx.open(&mut b1, now).is_ok());
    assert_eq!(rx.open(&mut goal.clone(), now).unwrap().msg, GOAL);
    assert_eq!(rx.open(&mut goal, now), Err(LinkError::Replayed(1)));
    // Both stay tracked: the heartbeat goes on.
    let mut b2 = sealed(
        &mut beat,
        LinkMessage::Heartbeat { counter: 2 },
        T0 + 20_000_000,
    );
    assert!(rx.open(&mut b2, now).is_ok());
}

#[test]
fn commands_take_effect_in_the_order_issued_but_stop_is_always_honoured() {
    let mut rx = gateway_rx();
    let (mut a, mut b, mut c) = (station(1), station(2), station(3));
    let now = T0 + 100_000_000;
    let mut stop = sealed(&mut a, LinkMessage::Mode(ModeRequest::Stop), T0 + 10);
    let mut goal = sealed(&mut b, GOAL, T0 + 20);
    let mut run = sealed(&mut c, LinkMessage::Mode(ModeRequest::Run), T0 + 30);
    // Delivered run, goal, stop: the older goal would re-target a machine told to run after
    // it, so it is refused; the stop, older still, is obeyed all the same.
    assert!(rx.open(&mut run, now).is_ok());
    assert_eq!(
        rx.open(&mut goal.clone(), now),
        Err(LinkError::Superseded { behind_ns: 10 })
    );
    assert_eq!(
        rx.open(&mut stop, now).unwrap().msg,
        LinkMessage::Mode(ModeRequest::Stop)
    );
    // The refusal moved nothing: the goal is still refused, not "replayed".
    assert_eq!(
        rx.open(&mut goal, now),
        Err(LinkError::Superseded { behind_ns: 10 })
    );
    // Inside one session too: reset sealed after a goal, delivered before it.
    let mut d = station(4);
    let mut goal2 = sealed(&mut d, GOAL, T0 + 40);
    let mut reset = sealed(&mut d, LinkMessage::Mode(ModeRequest::Reset), T0 + 50);
    assert!(rx.open(&mut reset, now).is_ok());
    assert_eq!(
        rx.open(&mut goal2, now),
        Err(LinkError::Superseded { behind_ns: 10 })
    );
    // Heartbeats are not commands: an old one from a tracked session still counts.
    let mut hb = sealed(&mut a, LinkMessage::Heartbeat { counter: 0 }, T0 + 15);
    assert!(rx.open(&mut hb, now).is_ok());
}

#[test]
fn an_evicted_session_cannot_come_back() {
    let mut rx = gateway_rx();
    let now = T0 + 100_000_000;
    let mut first = station(100);
    let mut h0 = sealed(&mut first, LinkMessage::Heartbeat { counter: 0 }, T0);
    // Sealed, held back by the network, delivered after the eviction.
    let mut held = sealed(&mut first, LinkMessage::Heartbeat { counter: 1 }, T0 + 1);
    assert!(rx.open(&mut h0.clone(), now).is_ok());
    // SESSIONS newer sessions push session 100 (heard from longest ago) out.
    for k in 0..SESSIONS as u32 {
        let mut tx = station(200 + k);
        let mut p = sealed(
            &mut tx,
            LinkMessage::Heartbeat { counter: 0 },
            T0 + 10 + u64::from(k),
        );
        assert!(rx.open(&mut p, now).is_ok(), "session {k}");
    }
    // Its window is gone, so what it sent before can no longer be told from a replay: refused,
    // authentic and fresh as it is.
    assert_eq!(
        rx.open(&mut h0.clone(), now),
        Err(LinkError::OldSession(sid(100)))
    );
    // A packet newer than anything it had delivered is not a replay: accepted, and the session
    // is tracked again, still refusing its old packets.
    assert!(rx.open(&mut held, now).is_ok());
    assert_eq!(rx.open(&mut h0, now), Err(LinkError::OldSession(sid(100))));
    // Re-admitting it evicted session 200 (last heard at T0 + 10): a new session must be newer
    // than that.
    let mut late = station(300);
    let mut p = sealed(&mut late, LinkMessage::Heartbeat { counter: 0 }, T0 + 10);
    assert_eq!(rx.open(&mut p, now), Err(LinkError::OldSession(sid(300))));
    let mut p = sealed(&mut late, LinkMessage::Heartbeat { counter: 1 }, T0 + 11);
    assert!(rx.open(&mut p, now).is_ok());
}

#[test]
fn a_session_key_is_derived_once_and_forged_sessions_are_never_admitted() {
    let mut rx = gateway_rx();
    let now = T0 + 1_000;
    let hb = |c| LinkMessage::Heartbeat { counter: c };
    let mut tx = station(1);
    let first = sealed(&mut tx, hb(0), T0);
    assert!(rx.open(&mut first.clone(), now).is_ok());
    for i in 1..5 {
        assert!(
            rx.open(&mut sealed(&mut tx, hb(i), T0 + u64::from(i)), now)
                .is_ok()
        );
    }
    assert_eq!(
        rx.key_derivations(),
        1,
        "one HKDF per session, not per packet"
    );
    // Forgeries under fresh session ids: one HKDF each, refused, and none takes a slot.
    let forged = 2 * SESSIONS as u32;
    for k in 0..forged {
        let mut p = sealed(&mut station(1_000 + k), hb(0), T0 + 100);
        let last = p.len() - 1;
        p[last] ^= 1;
        assert_eq!(rx.open(&mut p, now), Err(LinkError::Tag));
    }
    assert_eq!(rx.key_derivations(), 1 + u64::from(forged));
    // Session 1 is still tracked (its old packet is a replay, not an old session) and its
    // key still cached.
    assert_eq!(
        rx.open(&mut first.clone(), now),
        Err(LinkError::Replayed(1))
    );
    assert!(rx.open(&mut sealed(&mut tx, hb(5), T0 + 5), now).is_ok());
    assert_eq!(rx.key_derivations(), 1 + u64::from(forged));
    // A new session's packet refused for its age, then a fresh one: the key derived for
    // the first is re-used from the scratch slot.
    let mut late = station(7);
    let mut stale = sealed(&mut late, hb(0), now - LIMITS.max_age_ns - 1);
    assert!(matches!(
        rx.open(&mut stale, now),
        Err(LinkError::Stale { .. })
    ));
    assert!(rx.open(&mut sealed(&mut late, hb(1), now), now).is_ok());
    assert_eq!(rx.key_derivations(), 2 + u64::from(forged));
    assert_eq!(rx.session(), Some(sid(7)));
}

#[test]
fn every_message_round_trips() {
    let wp = |x: f32, m| Waypoint {
        q_rad: [x, 0.5, -1.5],
        max_speed_rad_s: 0.3,
        marker: m,
    };
    let msgs = [
        LinkMessage::Goal(Goal::Joints {
            goal_id: 9,
            q_rad: [0.1, 0.2, -1.0],
        }),
        LinkMessage::Goal(
            Goal::task(
                10,
                &[
                    wp(0.0, Marker::None),
                    wp(1.0, Marker::Grasp),
                    wp(2.0, Marker::Release),
                ],
            )
            .unwrap(),
        ),
        LinkMessage::Goal(Goal::task(11, &[wp(0.5, Marker::Grasp); MAX_WAYPOINTS]).unwrap()),
        LinkMessage::Mode(ModeRequest::Idle),
        LinkMessage::Mode(ModeRequest::Run),
        LinkMessage::Mode(ModeRequest::Collect),
        LinkMessage::Mode(ModeRequest::Reset),
        LinkMessage::Mode(ModeRequest::Stop),
        LinkMessage::Heartbeat { counter: u32::MAX },
        LinkMessage::Telemetry(Telemetry {
            mode: OperatingMode::Faulted,
            q_rad: [1.0, 2.0, 3.0],
            qd_rad_s: [-1.0, 0.0, 1.0],
            u: [0.5, -0.5, 0.0],
            engine_rpm: 1450.0,
            faults: 0x8000_0001,
            counters: [1, 2, 3, 4],
            goal_id: 10,
            waypoint: 2,
        }),
    ];
    for suite in [AuthSuite::HmacSha256, AuthSuite::ChaCha20Poly1305] {
        let mut tx = LinkSender::new(&key(), suite, Direction::StationToGateway, sid(77));
        let mut rx = LinkReceiver::new(&key(), suite, Direction::StationToGateway, LIMITS);
        for m in &msgs {
            let mut b = [0u8; MAX_PACKET_LEN];
            let n = tx.seal(m, T0, &mut b).unwrap();
            assert_eq!(rx.open(&mut b[..n], T0).unwrap().msg, *m);
        }
    }
    assert!(Goal::task(1, &[]).is_err());
    assert!(Goal::task(1, &[wp(0.0, Marker::None); MAX_WAYPOINTS + 1]).is_err());
    // A full task is the largest body: 6 + 17 * 16 = 278 bytes; packet 40 + 278 + 32 = 350.
    assert_eq!(MAX_PACKET_LEN, 350);
    let mut tx = LinkSender::new(
        &key(),
        AuthSuite::HmacSha256,
        Direction::StationToGateway,
        sid(1),
    );
    let mut b = [0u8; MAX_PACKET_LEN];
    assert_eq!(tx.seal(&msgs[2], T0, &mut b), Ok(MAX_PACKET_LEN));
    assert_eq!(
        tx.seal(&msgs[2], T0, &mut b[..MAX_PACKET_LEN - 1]),
        Err(LinkError::BufferTooSmall)
    );
}

#[test]
fn authentic_but_malformed_bodies_are_rejected() {
    // The sender cannot produce bad bodies, so build authentic packets by hand: the header laid
    // out byte by byte, the body as given, and the HMAC tag under the session key.
    let sub = key().session_key(Direction::StationToGateway, AuthSuite::HmacSha256, &sid(5));
    let make = |kind: u8, body: &[u8]| {
        let mut p = vec![0x58, 0x4C, VERSION, 2, kind, 0];
        p.extend_from_slice(&(body.len() as u16).to_le_bytes());
        p.extend_from_slice(&sid(5).to_bytes());
        p.extend_from_slice(&1u64.to_le_bytes());
        p.extend_from_slice(&T0.to_le_bytes());
        p.extend_from_slice(body);
        let mut m = <HmacSha256 as KeyInit>::new_from_slice(&sub).unwrap();
        m.update(&p);
        let tag = m.finalize().into_bytes();
        p.extend_from_slice(&tag);
        p
    };
    let open = |mut p: Vec<u8>| {
        LinkReceiver::new(
            &key(),
            AuthSuite::HmacSha256,
            Direction::StationToGateway,
            LIMITS,
        )
        .open(&mut p, T0)
    };
    // Mode 9 does not exist.
    assert_eq!(open(make(2, &[9])), Err(LinkError::Payload("mode")));
    // Joint goal with a NaN target: goal_id 1, form 0, n 1, then q = [NaN, 0, 0].
    let mut g = vec![1, 0, 0, 0, 0, 1];
    g.extend_from_slice(&f32::NAN.to_le_bytes());
    g.extend_from_slice(&[0; 8]);
    assert_eq!(open(make(1, &g)), Err(LinkError::Payload("goal.q_rad")));
    // Task waypoint with max speed 0.
    let mut t = vec![1, 0, 0, 0, 1, 1];
    t.extend_from_slice(&[0; 12]);
    t.extend_from_slice(&0f32.to_le_bytes());
    t.push(0);
    assert_eq!(
        open(make(1, &t)),
        Err(LinkError::Payload("goal.waypoint.max_speed_rad_s"))
    );
    // Heartbeat with a trailing byte.
    assert_eq!(open(make(3, &[1, 2, 3, 4, 5])), Err(LinkError::Length(5)));
    // Unknown kind.
    assert_eq!(open(make(9, &[])), Err(LinkError::Kind(9)));
}

#[test]
fn key_parsing() {
    assert_eq!(
        LinkKey::parse_hex(&format!("  {KEY_HEX}\n")).unwrap(),
        key()
    );
    assert_eq!(LinkKey::parse_hex(&KEY_HEX.to_uppercase()).unwrap(), key());
    assert_eq!(LinkKey::parse_hex("abcd"), Err(KeyError::Length(4)));
    let mut bad = KEY_HEX.to_string();
    bad.replace_range(5..6, "g");
    assert_eq!(LinkKey::parse_hex(&bad), Err(KeyError::NotHex(5)));
    assert_eq!(LinkKey::parse_hex(&"0".repeat(64)), Err(KeyError::AllZero));
    assert_eq!(format!("{:?}", key()), "LinkKey(<redacted>)");
}

proptest::proptest! {
    #[test]
    fn open_never_panics_on_garbage(mut bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..400)) {
        let mut rx = LinkReceiver::new(&key(), AuthSuite::ChaCha20Poly1305, Direction::StationToGateway, LIMITS);
        let _ = rx.open(&mut bytes, T0);
    }

    #[test]
    fn telemetry_round_trip(q in proptest::array::uniform3(-10.0f32..10.0), faults in proptest::num::u64::ANY, seq_skip in 0u64..5) {
        let mut tx = LinkSender::new(&key(), AuthSuite::HmacSha256, Direction::GatewayToStation, sid(3));
        let mut rx = LinkReceiver::new(&key(), AuthSuite::HmacSha256, Direction::GatewayToStation, LIMITS);
        let mut b = [0u8; MAX_PACKET_LEN];
        for _ in 0..seq_skip {
            tx.seal(&LinkMessage::Heartbeat { counter: 0 }, T0, &mut b).unwrap();
        }
        let t = Telemetry { mode: OperatingMode::Run, q_rad: q, qd_rad_s: q, u: [0.0; 3], engine_rpm: 1150.0, faults, counters: [0; 4], goal_id: 0, waypoint: 0 };
        let n = tx.seal(&LinkMessage::Telemetry(t), T0, &mut b).unwrap();
        let r = rx.open(&mut b[..n], T0).unwrap();
        proptest::prop_assert_eq!(r.msg, LinkMessage::Telemetry(t));
        proptest::prop_assert_eq!(r.seq, seq_skip + 1);
    }
}

// Issue 13, finding 1: two station processes whose session ids collide (~1 % after ~9,300
// one-shot commands with 32-bit ids, each sending seq 1) must not share a keystream, and what
// an eavesdropper learns from one session must not forge packets of the other.
// Version 1 session ids were these four bytes; now they are only the first four of sixteen.
const SESSION_A: SessionId = SessionId::from_bytes([
    0x44, 0x33, 0x22, 0x11, 0x6B, 0x0E, 0x91, 0x3C, 0xD2, 0x57, 0xA8, 0x04, 0x7F, 0xE3, 0x19, 0xC6,
]);
const SESSION_B: SessionId = SessionId::from_bytes([
    0x44, 0x33, 0x22, 0x11, 0x0D, 0xF4, 0x62, 0xB9, 0x3A, 0x85, 0x1E, 0xC7, 0x50, 0x2B, 0x9F, 0x76,
]);

#[test]
fn colliding_session_ids_share_no_keystream_and_one_sessions_secrets_forge_nothing() {
    let suite = AuthSuite::ChaCha20Poly1305;
    let dir = Direction::StationToGateway;
    assert_eq!(SESSION_A.short(), SESSION_B.short());
    let mut a = LinkSender::new(&key(), suite, dir, SESSION_A);
    let mut b = LinkSender::new(&key(), suite, dir, SESSION_B);
    // The eavesdropper's power over A's first packet once A and B have sent the same
    // (session, seq): keystream and Poly1305 key (the forbidden attack recovers the latter
    // from two tags under one nonce).
    let leaked_a = a.clone();
    let idle = LinkMessage::Mode(ModeRequest::Idle);
    let pa = sealed(&mut a, idle, T0);
    let pb = sealed(&mut b, idle, T0);
    let body = HEADER_LEN..HEADER_LEN + 1;
    assert_eq!(pa.len(), pb.len());
    // The same plaintext at the same sequence number: the keystreams (ciphertext xor
    // plaintext) must differ.
    let p_idle = ModeRequest::Idle as u8;
    assert_ne!(
        pa[body.clone()]
            .iter()
            .map(|c| c ^ p_idle)
            .collect::<Vec<_>>(),
        pb[body.clone()]
            .iter()
            .map(|c| c ^ p_idle)
            .collect::<Vec<_>>(),
        "two sessions with the same id bytes and seq reuse the keystream"
    );
    // Forgery 1, xor only: B's packet with its body re-encrypted to `run` with A's keystream.
    let p_run = ModeRequest::Run as u8;
    let mut f1 = pb.clone();
    f1[HEADER_LEN] = pa[HEADER_LEN] ^ p_idle ^ p_run;
    assert_eq!(gateway_rx().open(&mut f1, T0), Err(LinkError::Tag));
    // Forgery 2: `mode run` in B's session, fresh timestamp, sealed with everything A's
    // packet leaked (keystream and one-time MAC key of A's nonce).
    let mut f2 = pb.clone();
    f2[HEADER_LEN - 8..HEADER_LEN].copy_from_slice(&(T0 + 5).to_le_bytes());
    f2[HEADER_LEN] = p_run;
    let (header, rest) = f2.split_at_mut(HEADER_LEN);
    let tag = leaked_a.seal_raw(1, header, &mut rest[..1]);
    rest[1..].copy_from_slice(&tag);
    assert_eq!(
        gateway_rx().open(&mut f2, T0 + 10),
        Err(LinkError::Tag),
        "a forged `mode run` built from another session's leaked keystream was accepted"
    );
    // Both genuine packets still open.
    assert!(gateway_rx().open(&mut pa.clone(), T0).is_ok());
    assert!(gateway_rx().open(&mut pb.clone(), T0).is_ok());
}

/// `Replayed` is reported only for a datagram that passed the tag (the gateway may trip on
/// authenticated anomalies); a forged datagram naming an already-seen sequence number of a
/// known session is a tag failure, junk anyone can send (issue 13 finding 6).
#[test]
fn replayed_means_authenticated_and_a_forged_old_sequence_number_is_a_tag_error() {
    let mut tx = station(1);
    let mut rx = gateway_rx();
    let p = sealed(&mut tx, LinkMessage::Heartbeat { counter: 1 }, T0);
    assert!(rx.open(&mut p.clone(), T0).is_ok());
    let mut forged = p.clone();
    let last = forged.len() - 1;
    forged[last] ^= 1;
    assert_eq!(rx.open(&mut forged, T0), Err(LinkError::Tag));
    assert_eq!(rx.open(&mut p.clone(), T0), Err(LinkError::Replayed(1)));
}
