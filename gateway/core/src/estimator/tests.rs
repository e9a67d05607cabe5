use drivers::encoder::EncoderStatus;
use drivers::inclinometer::{FigureOfMerit, SlopeAxis};
use drivers::{BusConfig, BusMap};

use super::*;
use crate::config::GatewayConfig;

const S: u64 = 1_000_000_000;

fn cfg() -> GatewayConfig {
    let dir = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs"));
    GatewayConfig::load(&dir.join("excavator-22t.toml")).unwrap()
}

fn estimator(c: &GatewayConfig) -> Estimator {
    let mut s = c.sensors.clone();
    s.compensate_latency = false;
    Estimator::new(&s, &c.machine, &c.safety, &c.bus)
}

#[test]
fn fit_is_exact_for_parabolas_at_any_sampling() {
    // y = 0.3 + 0.5 t − 0.8 t², irregular sampling (jitter up to 3 ms), evaluated between samples.
    let f = |t: f64| 0.3 + 0.5 * t - 0.8 * t * t;
    let mut r = Ring::new();
    let mut t = 0.0;
    let mut k = 0u32;
    while t < 1.0 {
        r.push((t * 1e9) as u64, f(t));
        k += 1;
        t += 0.010 + 0.003 * f64::from(k % 3) / 2.0;
    }
    let te = 1.004;
    let fit = fit_quadratic(&r, (te * 1e9) as u64, 100_000_000, 3).unwrap();
    assert!((fit.y - f(te)).abs() < 1e-8, "{}", fit.y - f(te));
    assert!((fit.yd - (0.5 - 1.6 * te)).abs() < 1e-7, "{}", fit.yd);
    assert!((fit.ydd + 1.6).abs() < 1e-5, "{}", fit.ydd);
    // Too few samples in the window: no estimate.
    assert!(fit_quadratic(&r, (te * 1e9) as u64, 20_000_000, 5).is_none());
}

/// Gain of the q̇ and q̈ estimates on a unit sine of `f_hz` sampled at 100 Hz, estimated at
/// 50 Hz ticks as the samples arrive: the least-squares ratio of the estimate to the true
/// derivative, and the largest error of q.
fn gains(f_hz: f64, vw_ms: u64, aw_ms: u64) -> (f64, f64, f64) {
    let w = core::f64::consts::TAU * f_hz;
    let mut r = Ring::new();
    let (mut num_v, mut den_v, mut num_a, mut den_a, mut err) = (0.0, 0.0, 0.0, 0.0, 0.0f64);
    let periods = (3.0 * f_hz).max(1.0) / f_hz;
    let n = (periods * 100.0) as u64 + 100;
    for i in 0..n {
        let t = i as f64 * 0.01;
        r.push(i * 10_000_000, (w * t).sin());
        if i >= 100 && i % 2 == 0 {
            let te = i * 10_000_000;
            let v = fit_quadratic(&r, te, vw_ms * 1_000_000, 3).unwrap();
            let a = fit_quadratic(&r, te, aw_ms * 1_000_000, 3).unwrap();
            let (vt, at) = (w * (w * t).cos(), -w * w * (w * t).sin());
            num_v += v.yd * vt;
            den_v += vt * vt;
            num_a += a.ydd * at;
            den_a += at * at;
            err = err.max((v.y - (w * t).sin()).abs());
        }
    }
    (num_v / den_v, num_a / den_a, err)
}

#[test]
fn derivative_filter_bandwidth_matches_the_module_docs() {
    // Shipped windows: 100 ms (q, q̇) and 200 ms (q̈). Gains measured on unit sines.
    let mut table = Vec::new();
    for f in [0.05, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0] {
        let (gv, ga, err) = gains(f, 100, 200);
        eprintln!("{f} Hz: q̇ gain {gv:.4}, q̈ gain {ga:.4}, q error {err:.5}");
        table.push((f, gv, ga, err));
    }
    for &(f, gv, ga, err) in &table {
        if f <= 1.5 {
            assert!((gv - 1.0).abs() < 0.1, "q̇ gain {gv} at {f} Hz");
        }
        if f <= 0.5 {
            assert!((ga - 1.0).abs() < 0.1, "q̈ gain {ga} at {f} Hz");
        }
        if f <= 1.0 {
            assert!(err < 0.002, "q error {err} at {f} Hz");
        }
    }
    // At the paper's excitation frequencies (≤ 0.5 Hz) q̇ is within 1 %.
    assert!((table[2].1 - 1.0).abs() < 0.01, "{:?}", table[2]);
}

#[test]
fn noise_attenuation_matches_the_module_docs() {
    // σ = 0.01° white noise on a still sensor, 100 Hz.
    let sigma = 0.01 * DEG;
    let mut state = 12345u64;
    let mut gauss = || {
        // Box-Muller on a xorshift generator: deterministic.
        let mut u = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (a, b) = (u().max(1e-300), u());
        (-2.0 * a.ln()).sqrt() * (core::f64::consts::TAU * b).cos()
    };
    let mut r = Ring::new();
    let (mut sv, mut sa, mut n) = (0.0, 0.0, 0.0);
    for i in 0..20_000u64 {
        r.push(i * 10_000_000, sigma * gauss());
        if i > 50 && i % 2 == 0 {
            let te = i * 10_000_000;
            let v = fit_quadratic(&r, te, 100_000_000, 3).unwrap();
            let a = fit_quadratic(&r, te, 200_000_000, 3).unwrap();
            sv += v.yd * v.yd;
            sa += a.ydd * a.ydd;
            n += 1.0;
        }
    }
    let (rv, ra) = ((sv / n).sqrt(), (sa / n).sqrt());
    eprintln!("noise: q̇ {rv:.5} rad/s, q̈ {ra:.5} rad/s²");
    assert!(rv < 0.008 && rv > 0.004, "q̇ noise {rv} rad/s");
    assert!(ra < 0.035 && ra > 0.015, "q̈ noise {ra} rad/s²");
}

fn slope_frame(map: &BusMap, sensor: Inclinometer, pitch: f64) -> SlopeReading {
    let f = map.encode_slope(sensor, &SlopeReading::new(pitch, 0.0, 10.0));
    match map.classify(&f).unwrap() {
        drivers::BusMessage::Slope { reading, .. } => reading,
        other => panic!("{other:?}"),
    }
}

#[test]
fn joint_angles_from_encoded_frames_with_offsets_and_swing_unwrap() {
    let c = cfg();
    let map = BusMap::new(c.bus).unwrap();
    let mut e = estimator(&c);
    let ob = c.sensors.boom_mount_offset_deg * DEG;
    let oa = c.sensors.arm_mount_offset_deg * DEG;
    // Boom 0.3 + 0.1 t, arm −1.6 − 0.05 t (joint), swing through +π (a wrap of the single-turn
    // reading) at 0.5 rad/s.
    let q = |t: f64| [3.0 + 0.5 * t, 0.3 + 0.1 * t, -1.6 - 0.05 * t];
    for i in 0..100u64 {
        let t = i as f64 * 0.01;
        let now = i * 10_000_000;
        let qq = q(t);
        e.on_slope(
            Inclinometer::Boom,
            now,
            None,
            &slope_frame(&map, Inclinometer::Boom, qq[1] + ob),
        )
        .unwrap();
        e.on_slope(
            Inclinometer::Arm,
            now,
            None,
            &slope_frame(&map, Inclinometer::Arm, qq[1] + qq[2] + oa),
        )
        .unwrap();
        let sf = map.encode_swing(qq[0], 0.5, EncoderStatus::Ok);
        let drivers::BusMessage::Swing(sr) = map.classify(&sf).unwrap() else {
            panic!()
        };
        e.on_swing(now, None, &sr).unwrap();
    }
    let est = e.estimate(990_000_000);
    let want = q(0.99);
    assert!(est.all_valid());
    // Quantisation: SSI2 1/32768°, 16384 counts/rev.
    assert!((est.q[1] - want[1]).abs() < 1e-5, "{:?}", est.q);
    assert!((est.q[2] - want[2]).abs() < 1e-5, "{:?}", est.q);
    assert!((est.q[0] - want[0]).abs() < 1e-3, "{:?}", est.q);
    assert!(
        (est.qd[1] - 0.1).abs() < 1e-3
            && (est.qd[2] + 0.05).abs() < 1e-3
            && (est.qd[0] - 0.5).abs() < 0.02,
        "{:?}",
        est.qd
    );
    // Freshness: 50 ms after the last sample every joint goes invalid.
    assert!(!e.estimate(990_000_000 + 51_000_000).valid[1]);
    let x = est.x();
    assert_eq!(&x[..3], &est.q);
}

#[test]
fn plausibility_rejects_fom_range_rate_and_status_without_storing() {
    let c = cfg();
    let map = BusMap::new(BusConfig::default()).unwrap();
    let mut e = estimator(&c);
    let ok = slope_frame(&map, Inclinometer::Boom, 0.3);
    e.on_slope(Inclinometer::Boom, 0, None, &ok).unwrap();
    let mut bad = ok;
    bad.pitch = SlopeAxis {
        value: drivers::j1939::Param::Valid(0.3),
        fom: FigureOfMerit::Error,
    };
    assert_eq!(
        e.on_slope(Inclinometer::Boom, 10_000_000, None, &bad)
            .unwrap_err()
            .fault,
        crate::fault::Fault::BoomSensorInvalid
    );
    bad.pitch = SlopeAxis {
        value: drivers::j1939::Param::NotAvailable,
        fom: FigureOfMerit::Functional,
    };
    assert_eq!(
        e.on_slope(Inclinometer::Boom, 10_000_000, None, &bad)
            .unwrap_err()
            .fault,
        crate::fault::Fault::BoomSensorInvalid
    );
    let far = slope_frame(&map, Inclinometer::Boom, 100f64.to_radians());
    assert_eq!(
        e.on_slope(Inclinometer::Boom, 10_000_000, None, &far)
            .unwrap_err()
            .fault,
        crate::fault::Fault::BoomSensorRange
    );
    // 10 ms later, 5° away: the boom cannot move 1.5 × 30 °/s × 0.01 s + 0.5° = 0.95°.
    let jump = slope_frame(&map, Inclinometer::Boom, 0.3 + 5f64.to_radians());
    let f = e
        .on_slope(Inclinometer::Boom, 10_000_000, None, &jump)
        .unwrap_err();
    assert_eq!(f.fault, crate::fault::Fault::BoomSensorRate);
    assert!((f.limit - 0.95).abs() < 0.01, "{f:?}");
    // None of those were stored: the newest sample is still the first.
    assert_eq!(e.last_sample_ns()[1], Some(0));
    // A plausible step is accepted.
    let step = slope_frame(&map, Inclinometer::Boom, 0.3 + 0.5f64.to_radians());
    e.on_slope(Inclinometer::Boom, 10_000_000, None, &step)
        .unwrap();
    let sf = map.encode_swing(0.0, 0.0, EncoderStatus::GeneralError);
    let drivers::BusMessage::Swing(sr) = map.classify(&sf).unwrap() else {
        panic!()
    };
    assert_eq!(
        e.on_swing(0, None, &sr).unwrap_err().fault,
        crate::fault::Fault::SwingSensorInvalid
    );
    assert_eq!(e.last_sample_ns()[0], None);
}

#[test]
fn kernel_timestamps_and_latency_are_used_when_configured() {
    let c = cfg();
    let map = BusMap::new(c.bus).unwrap();
    let mut s = c.sensors.clone();
    s.compensate_latency = true;
    let mut e = Estimator::new(&s, &c.machine, &c.safety, &c.bus);
    let r = slope_frame(&map, Inclinometer::Boom, 0.1);
    e.on_slope(Inclinometer::Boom, 5 * S, Some(5 * S - 3_000_000), &r)
        .unwrap();
    // Kernel time (3 ms before handling) minus the 10 ms latency the frame reports.
    assert_eq!(e.last_sample_ns()[1], Some(5 * S - 13_000_000));
    // A kernel stamp that cannot be right on the monotonic handling time (from the future,
    // or older than a quarter of the shortest sensor timeout: converted across a wall-clock
    // step) is not believed: the sample counts from its handling time (issue 13 finding 5).
    s.compensate_latency = false;
    let lag = u64::from(
        s.boom_timeout_ms
            .min(s.arm_timeout_ms)
            .min(s.swing_timeout_ms),
    ) * 1_000_000
        / 4;
    for (now, k, want) in [
        (6 * S, 6 * S + 300_000_000, 6 * S),
        (7 * S, 6 * S, 7 * S),
        (8 * S, 8 * S - lag - 1, 8 * S),
        (9 * S, 9 * S - lag, 9 * S - lag),
    ] {
        let mut e = Estimator::new(&s, &c.machine, &c.safety, &c.bus);
        e.on_slope(Inclinometer::Boom, now, Some(k), &r).unwrap();
        assert_eq!(e.last_sample_ns()[1], Some(want), "now {now} kernel {k}");
    }
    s.use_kernel_timestamps = false;
    s.compensate_latency = false;
    let mut e = Estimator::new(&s, &c.machine, &c.safety, &c.bus);
    e.on_slope(Inclinometer::Boom, 5 * S, Some(4 * S), &r)
        .unwrap();
    assert_eq!(e.last_sample_ns()[1], Some(5 * S));
}

/// Issue 14: cannelloni with its default `-t 100000` delivers ten 10 ms samples of a sensor in
/// one datagram, handled microseconds apart with no receive stamp. The arrival groups are
/// re-spaced over the interval since the previous datagram, so the rates stay right (within
/// what the 11 ms transport delay of the newest sample costs), no jump counts as a rate fault,
/// and the snapshot reports the group size the supervisor names `batched_arrival` by.
#[test]
fn batched_arrival_keeps_rates_right() {
    let c = cfg();
    let map = BusMap::new(c.bus).unwrap();
    let mut e = estimator(&c);
    let ob = c.sensors.boom_mount_offset_deg * DEG;
    // Boom 0.3 + 0.3 t + 0.2 t² (q̈ = 0.4), swing 1.0 rad/s (a 10 ms step is 0.57°, more than
    // the 0.5° jump allowance over zero time).
    let boom = |t: f64| 0.3 + 0.3 * t + 0.2 * t * t;
    let swing = |t: f64| 1.0 * t;
    const LATENCY_NS: u64 = 1_000_000;
    let mut checked = 0;
    for k in 0..12u64 {
        // Datagram k holds samples 10k..10k+9 (taken every 10 ms) and arrives 1 ms after the
        // last one was taken; its frames are handled 5 µs apart.
        let arrival = (10 * k + 9) * 10_000_000 + LATENCY_NS;
        for j in 0..10u64 {
            let i = 10 * k + j;
            let t = i as f64 * 0.01;
            let now = arrival + j * 5_000;
            e.on_slope(
                Inclinometer::Boom,
                now,
                None,
                &slope_frame(&map, Inclinometer::Boom, boom(t) + ob),
            )
            .unwrap_or_else(|f| panic!("boom sample {i} rejected: {f:?}"));
            let sf = map.encode_swing(swing(t), 1.0, EncoderStatus::Ok);
            let drivers::BusMessage::Swing(sr) = map.classify(&sf).unwrap() else {
                panic!()
            };
            e.on_swing(now, None, &sr)
                .unwrap_or_else(|f| panic!("swing sample {i} rejected: {f:?}"));
        }
        assert_eq!(e.snapshot().batched, [10, 10, 0], "group sizes");
        if k == 0 {
            // The first datagram has no interval to spread over: no estimate from it alone.
            assert!(!e.estimate(arrival + 5_000_000).valid[1]);
            continue;
        }
        // Ticks 5, 25 and 45 ms after the datagram (at 55 ms the boom is 50 ms stale).
        for dt_ms in [5u64, 25, 45] {
            let tick = arrival + dt_ms * 1_000_000;
            let est = e.estimate(tick);
            assert!(est.valid[0] && est.valid[1], "k {k} +{dt_ms} ms: {est:?}");
            // The newest sample is stamped at its arrival, 1 ms after it was taken, and its
            // predecessors 10 ms apart before it: the estimate lags the truth by 1 ms.
            let t_true = (tick - LATENCY_NS) as f64 * 1e-9;
            let qd_want = 0.3 + 0.4 * t_true;
            assert!(
                (est.qd[1] - qd_want).abs() < 2e-3,
                "k {k} +{dt_ms} ms: boom q̇ {} want {qd_want}",
                est.qd[1]
            );
            // q̈'s 200 ms window still holds the first datagram (one time) right after it.
            assert!(
                k < 3 || (est.qdd[1] - 0.4).abs() < 0.05,
                "k {k} +{dt_ms} ms: boom q̈ {}",
                est.qdd[1]
            );
            assert!(
                (est.q[1] - boom(t_true)).abs() < 1e-4,
                "k {k} +{dt_ms} ms: boom q {} want {}",
                est.q[1],
                boom(t_true)
            );
            // The encoder's 0.38 mrad counts, extrapolated up to 45 ms past a 50 ms stretch
            // (as at any tick that late: the age the batching costs, not the spacing).
            let tol = if dt_ms < 45 { 0.02 } else { 0.08 };
            assert!(
                (est.qd[0] - 1.0).abs() < tol,
                "k {k} +{dt_ms} ms: swing q̇ {}",
                est.qd[0]
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 33);
    // Silent beyond the timeout after batched arrivals: the supervisor names the batching.
    let last = (10 * 11 + 9) * 10_000_000 + LATENCY_NS;
    let sup = crate::safety::Supervisor::new(&c);
    let trip = sup
        .liveness(last + 60_000_000, &e.snapshot(), [None; 3])
        .expect("a trip 60 ms after the last datagram");
    assert_eq!(trip.fault, Fault::BatchedArrival, "{trip:?}");
    // The same silence after samples that arrived one by one is a plain sensor timeout.
    let mut single = estimator(&c);
    for i in 0..10u64 {
        single
            .on_slope(
                Inclinometer::Boom,
                i * 10_000_000,
                None,
                &slope_frame(&map, Inclinometer::Boom, 0.3 + ob),
            )
            .unwrap();
    }
    assert_eq!(single.snapshot().batched[1], 1);
    let trip = sup
        .liveness(90_000_000 + 60_000_000, &single.snapshot(), [None; 3])
        .unwrap();
    assert_eq!(trip.fault, Fault::BoomSensorTimeout, "{trip:?}");
    // A stamped sample (SocketCAN) has its own time and ends the group.
    e.on_slope(
        Inclinometer::Boom,
        last + 10_000_000,
        Some(last + 9_000_000),
        &slope_frame(&map, Inclinometer::Boom, boom(1.2) + ob),
    )
    .unwrap();
    assert_eq!(e.snapshot().batched[1], 0);
}
