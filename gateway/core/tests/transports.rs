//! The CAN-over-UDP tunnel transport on loopback against a peer speaking the cannelloni
//! format (the drivers' codec, as a stock cannelloni would): frames in, one datagram out per
//! batch, strangers and bad datagrams dropped and counted, sequence gaps counted. And the
//! in-process channel bus's timestamps.

use std::time::Duration;

use drivers::CanFrame;
use drivers::tunnel;
use gateway_core::transport::tunnel::TunnelPort;
use gateway_core::transport::{CanPort, RxEvent, Transport, channel};

fn frames(n: usize) -> Vec<CanFrame> {
    (0..n)
        .map(|i| CanFrame::new_extended(0x0CF0_29E2, &[i as u8, 1, 2, 3, 4, 5, 6, 7]).unwrap())
        .collect()
}

async fn next_frame(t: &mut Transport) -> RxEvent {
    tokio::time::timeout(Duration::from_secs(2), t.recv())
        .await
        .expect("no event within 2 s")
        .expect("socket error")
        .expect("event")
}

#[tokio::test(flavor = "current_thread")]
async fn tunnel_moves_frames_both_ways_and_drops_strangers() {
    let gw_sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let gw_addr = gw_sock.local_addr().unwrap();
    let peer = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let stranger = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let port = TunnelPort::from_std(gw_sock, peer.local_addr().unwrap(), "can0").unwrap();
    let mut t = Transport::from_port(CanPort::Tunnel(port), "can0");
    assert_eq!(t.name(), "can0");

    // Peer → gateway: a datagram of 3 frames (seq 0), then one of 2 (seq 2: a gap).
    let mut buf = [0u8; tunnel::UDP_PAYLOAD_SIZE];
    let f = frames(5);
    let n = tunnel::encode(0, &f[..3], &mut buf).unwrap();
    peer.send_to(&buf[..n], gw_addr).await.unwrap();
    for want in &f[..3] {
        match next_frame(&mut t).await {
            RxEvent::Frame {
                frame,
                kernel_ts_ns,
            } => {
                assert_eq!(frame, *want);
                assert_eq!(kernel_ts_ns, None, "cannelloni carries no timestamps");
            }
            other => panic!("{other:?}"),
        }
    }
    // A stranger's datagram: dropped, counted, reported as unsupported.
    stranger.send_to(&buf[..n], gw_addr).await.unwrap();
    assert_eq!(next_frame(&mut t).await, RxEvent::Unsupported);
    // Garbage from the peer: a bad header.
    peer.send_to(&[9, 9, 9], gw_addr).await.unwrap();
    assert_eq!(next_frame(&mut t).await, RxEvent::Unsupported);
    let n = tunnel::encode(2, &f[3..], &mut buf).unwrap();
    peer.send_to(&buf[..n], gw_addr).await.unwrap();
    for want in &f[3..] {
        assert!(matches!(next_frame(&mut t).await, RxEvent::Frame { frame, .. } if frame == *want));
    }
    let c = t.tunnel_counters().unwrap();
    assert_eq!(c.datagrams_rx, 2);
    assert_eq!(c.foreign_source, 1);
    assert_eq!(c.bad_header, 1);
    assert_eq!(c.sequence_gaps, 1);
    assert_eq!(t.counters().rx_frames, 5);
    assert_eq!(t.counters().rx_unsupported, 2);

    // Gateway → peer: four frames of one tick leave as one datagram.
    let out = [
        CanFrame::new_extended(0x0CFE_3027, &[0; 8]).unwrap(),
        CanFrame::new_extended(0x0CFE_3127, &[1; 8]).unwrap(),
        CanFrame::new_extended(0x0CFE_3227, &[2; 8]).unwrap(),
        CanFrame::new_extended(0x0C00_0027, &[3; 8]).unwrap(),
    ];
    for fr in &out {
        assert!(t.send(fr));
    }
    t.flush();
    let (n, _) = tokio::time::timeout(Duration::from_secs(2), peer.recv_from(&mut buf))
        .await
        .unwrap()
        .unwrap();
    let dg = tunnel::decode(&buf[..n]).unwrap();
    assert_eq!(dg.count(), 4);
    let back: Vec<CanFrame> = dg.frames().map(Result::unwrap).collect();
    assert_eq!(back, out);
    // 200 frames do not fit one 1472-byte datagram (112 do): split in two, both sent.
    for _ in 0..200 {
        t.send(&out[0]);
    }
    t.flush();
    let mut total = 0;
    for _ in 0..2 {
        let (n, _) = tokio::time::timeout(Duration::from_secs(2), peer.recv_from(&mut buf))
            .await
            .unwrap()
            .unwrap();
        assert!(n <= tunnel::UDP_PAYLOAD_SIZE);
        total += tunnel::decode(&buf[..n]).unwrap().count();
    }
    assert_eq!(total, 200);
    assert_eq!(t.tunnel_counters().unwrap().datagrams_tx, 3);
}

#[tokio::test(flavor = "current_thread")]
async fn channel_bus_stamps_frames_with_the_send_time() {
    let (port, mut peer) = channel::pair(8);
    let mut t = Transport::from_port(CanPort::Channel(port), "sim0");
    let before = channel::realtime_ns();
    assert!(peer.send(&frames(1)[0]));
    match next_frame(&mut t).await {
        RxEvent::Frame {
            kernel_ts_ns: Some(ts),
            ..
        } => {
            assert!(ts >= before && ts <= channel::realtime_ns());
        }
        other => panic!("{other:?}"),
    }
    assert!(t.send(&frames(1)[0]));
    let (f, ts) = peer.try_recv().unwrap();
    assert_eq!(f, frames(1)[0]);
    assert!(ts >= before);
    // A full queue drops and counts.
    for _ in 0..20 {
        t.send(&f);
    }
    assert_eq!(t.counters().tx_dropped, 20 - 8);
    drop(peer);
    assert_eq!(
        tokio::time::timeout(Duration::from_secs(1), t.recv())
            .await
            .unwrap()
            .unwrap(),
        None
    );
}

// Issue 13, finding 11: a frame with the gateway's own source address on a command PGN trips
// `foreign_commander`, because SocketCAN never hands a socket its own frames. The in-process
// buses must behave the same: what the gateway sends reaches the peer only, never the
// gateway's own receive side.
#[tokio::test(flavor = "current_thread")]
async fn in_process_buses_do_not_echo_the_gateways_own_frames() {
    let map = drivers::BusMap::new(drivers::BusConfig::default()).unwrap();
    let own = map.safe_state(0);
    // The real-time channel pair.
    let (port, mut peer) = channel::pair(16);
    let mut t = Transport::from_port(CanPort::Channel(port), "sim");
    for f in &own {
        assert!(map.is_gateway_command(f));
        assert!(t.send(f));
    }
    t.flush();
    for f in &own {
        assert_eq!(peer.try_recv().map(|(g, _)| g), Some(*f));
    }
    assert!(
        tokio::time::timeout(Duration::from_millis(50), t.recv())
            .await
            .is_err(),
        "the channel echoed a frame to the gateway"
    );
    // The lockstep simulation's bus.
    let mut bus = gateway_core::sim::InProcessBus::new();
    for f in &own {
        bus.send_to_plant(0, *f);
    }
    assert!(bus.recv_gateway().is_none());
    assert_eq!(bus.recv_plant().map(|(_, f)| f), Some(own[0]));
}
