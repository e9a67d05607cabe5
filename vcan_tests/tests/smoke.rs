//! Smoke test of the whole chain on real SocketCAN: tokio + `socketcan::tokio::CanSocket` on
//! vcan0, 1000 extended frames sent by one task and received in order, with kernel
//! timestamps, by another. The receiver echoes each frame on a second id, so the sender
//! measures the round trip and the test is flow-controlled (vcan drops frames when a reader
//! falls behind a burst).
//!
//! Run through `vcan-runner`; run directly it fails unless vcan0 exists.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use socketcan::tokio::CanSocket;
use socketcan::{CanFilter, CanFrame, EmbeddedFrame, ExtendedId, Id, SocketOptions};

/// How many frames the sender sends.
const FRAMES_SENT: u32 = 1000;
/// How many the receiver must see, in order. Making this 1001 must fail the suite.
const FRAMES_EXPECTED: u32 = 1000;

const PING_ID: u32 = 0x18FF_A0E1;
const ECHO_ID: u32 = 0x18FF_A1E2;

fn open(iface: &str) -> CanSocket {
    CanSocket::open(iface).unwrap_or_else(|e| {
        panic!(
            "cannot open {iface}: {e}. This test needs a vcan interface: run it through \
             `cargo run -p vcan_tests --bin vcan-runner`, which boots User-Mode Linux when \
             the host has none"
        )
    })
}

fn filter(id: u32) -> CanFilter {
    CanFilter::new(id | libc_eff_flag(), 0x1FFF_FFFF | libc_eff_flag())
}

/// CAN_EFF_FLAG: the filter must match extended frames only.
const fn libc_eff_flag() -> u32 {
    0x8000_0000
}

fn ext(id: u32) -> ExtendedId {
    ExtendedId::new(id).expect("29-bit id")
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

#[tokio::test(flavor = "current_thread")]
async fn thousand_extended_frames_in_order_with_kernel_timestamps() {
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .unwrap_or_default()
        .trim()
        .to_string();
    let in_uml = std::env::var("VCAN_TESTS_IN_UML").is_ok();

    let tx = open("vcan0");
    tx.set_filters(&[filter(ECHO_ID)]).unwrap();
    let rx = open("vcan0");
    rx.set_filters(&[filter(PING_ID)]).unwrap();
    rx.set_recv_timestamp(true).unwrap();

    let receiver = tokio::spawn(async move {
        let mut seqs = Vec::with_capacity(FRAMES_SENT as usize);
        let mut stamps = Vec::with_capacity(FRAMES_SENT as usize);
        loop {
            let next =
                tokio::time::timeout(Duration::from_secs(2), rx.read_frame_with_timestamp()).await;
            let Ok(read) = next else { break };
            let (frame, ts): (CanFrame, SystemTime) = read.expect("read with timestamp");
            assert!(frame.is_extended(), "standard frame on the ping id");
            assert_eq!(frame.id(), Id::Extended(ext(PING_ID)));
            let data = frame.data();
            let seq = u32::from_le_bytes([data[0], data[1], data[2], data[3]]);
            seqs.push(seq);
            stamps.push(ts);
            let echo = CanFrame::new(ext(ECHO_ID), data).expect("echo frame");
            rx.write_frame(echo).await.expect("write echo");
        }
        (seqs, stamps)
    });

    let mut rtt_us = Vec::with_capacity(FRAMES_SENT as usize);
    let t_start = SystemTime::now();
    for seq in 0..FRAMES_SENT {
        let mut data = [0u8; 8];
        data[..4].copy_from_slice(&seq.to_le_bytes());
        data[4..].copy_from_slice(&0xA5A5_5A5Au32.to_le_bytes());
        let frame = CanFrame::new(ext(PING_ID), &data).expect("ping frame");
        let sent = Instant::now();
        tx.write_frame(frame).await.expect("write ping");
        let echo = tokio::time::timeout(Duration::from_secs(2), tx.read_frame())
            .await
            .unwrap_or_else(|_| panic!("no echo of frame {seq} within 2 s"))
            .expect("read echo");
        rtt_us.push(sent.elapsed().as_secs_f64() * 1e6);
        assert_eq!(&echo.data()[..4], &seq.to_le_bytes(), "echo out of order");
    }
    let (seqs, stamps) = receiver.await.expect("receiver task");

    assert_eq!(
        seqs.len() as u32,
        FRAMES_EXPECTED,
        "received {} frames, expected {FRAMES_EXPECTED}",
        seqs.len()
    );
    for (i, s) in seqs.iter().enumerate() {
        assert_eq!(*s, i as u32, "frame {i} out of order");
    }
    for w in stamps.windows(2) {
        assert!(w[1] >= w[0], "kernel timestamps went backwards");
    }
    let first = stamps[0].duration_since(UNIX_EPOCH).unwrap();
    let since_start = stamps[0]
        .duration_since(t_start)
        .expect("kernel timestamp before the test started");
    assert!(
        since_start < Duration::from_secs(2),
        "first kernel timestamp {first:?} is not from this run"
    );

    rtt_us.sort_by(f64::total_cmp);
    let span_ms = stamps
        .last()
        .unwrap()
        .duration_since(stamps[0])
        .unwrap()
        .as_secs_f64()
        * 1e3;
    println!(
        "{{\"test\":\"vcan_smoke\",\"kernel\":\"{kernel}\",\"in_uml\":{in_uml},\"frames\":{},\"rtt_us_p50\":{:.1},\"rtt_us_p99\":{:.1},\"rtt_us_max\":{:.1},\"kernel_ts_span_ms\":{span_ms:.1}}}",
        seqs.len(),
        percentile(&rtt_us, 0.50),
        percentile(&rtt_us, 0.99),
        rtt_us.last().unwrap(),
    );
}
