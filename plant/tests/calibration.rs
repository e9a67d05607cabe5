//! Calibration against the machine data of research/plant_model.md §1: cylinder speeds
//! (CAT 323F cylinder-speed check, new machine, empty bucket [S] 9), swing speed (CAT 320D3
//! 11.0 rpm [S] 1), cylinder drift (≤ 10 mm in 5 min, Hyundai performance spec [S] 10).
//!
//! The CAT check is a stopwatch procedure (catsch.info/ch-part.com, "Cylinder Speed - Check"):
//! boom: stick and bucket cylinders fully retracted, bucket on the ground → boom cylinders fully
//! extended (and back down to the ground); stick: boom upper surface level, stick cylinder from
//! fully retracted to fully extended (and back). The stick times are full strokes. The boom
//! times are not: they start with the tool on the ground. Both readings are printed, with the
//! full-stroke time the issue asks for; the table is in the report of this crate.
//!
//! CAT's procedure says "do not include the time of the snubber operation": the stopwatch stops
//! where the cylinder enters its end cushion (`cushion_length_m` before the end), here too.

mod common;
use common::*;

/// CAT 323F, seconds: boom extend / retract, stick extend / retract [S] 9.
const CAT_BOOM_EXTEND: f64 = 3.1;
const CAT_BOOM_RETRACT: f64 = 1.8;
const CAT_STICK_EXTEND: f64 = 3.2;
const CAT_STICK_RETRACT: f64 = 2.5;

struct Row {
    name: &'static str,
    sim_s: f64,
    reference_s: f64,
}

fn within(sim: f64, reference: f64, tol: f64) -> bool {
    (sim - reference).abs() <= tol * reference
}

/// Boom angle at which the hanging grapple's tips touch the ground with the arm at `arm`.
fn ground_contact_boom(arm: f64) -> f64 {
    let k = tables().kinematics;
    let f = |b: f64| {
        k.boom_foot_z_m + k.boom_length_m * b.sin() + k.arm_length_m * (b + arm).sin()
            - k.tool_offset_m
    };
    let (mut lo, mut hi) = (-1.0, 1.5);
    for _ in 0..80 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

fn stroke_time(
    pose_deg: [f64; 3],
    cyl: usize,
    u: f64,
    stop: impl FnMut(&plant::Outputs) -> bool,
) -> f64 {
    let mut ph = settled(pose_deg, 0.0, HIGH, 2.0);
    let mut valves = [0.0; 3];
    valves[cyl + 1] = u;
    let t = run(&mut ph, valves, HIGH, 15.0, stop);
    assert!(t < 14.9, "cylinder {cyl} never reached the end");
    t
}

#[test]
fn cycle_times_swing_speed_and_the_reference_table() {
    let ph = physics();
    let [[boom_lo, boom_hi], [arm_lo, arm_hi]] = ph.joint_ranges();
    let (s_boom, s_arm) = (ph.stroke_length(0), ph.stroke_length(1));
    let cfg = tables().plant;
    let (end_boom, end_arm) = (
        cfg.boom_cylinder.cushion_length_m,
        cfg.arm_cylinder.cushion_length_m,
    );
    // Stick retracted = arm out = the largest arm angle.
    let stick_out = deg(arm_hi);
    let ground = ground_contact_boom(arm_hi);

    let boom_raise_full = stroke_time([0.0, deg(boom_lo), stick_out], 0, 1.0, |o| {
        o.cylinder_stroke_m[0] > s_boom - end_boom
    });
    let boom_lower_full = stroke_time([0.0, deg(boom_hi), stick_out], 0, -1.0, |o| {
        o.cylinder_stroke_m[0] < end_boom
    });
    let boom_raise_cat = stroke_time([0.0, deg(ground), stick_out], 0, 1.0, |o| {
        o.cylinder_stroke_m[0] > s_boom - end_boom
    });
    // The notes' reading of the CAT time (§1: "a 3.1 s boom raise needs ≈ 440 L/min over ~1 m
    // of stroke"): the last metre of the stroke, from standstill.
    let boom_raise_1m = stroke_time(
        [0.0, deg(ph.angle_at_stroke(0, s_boom - 1.0)), stick_out],
        0,
        1.0,
        |o| o.cylinder_stroke_m[0] > s_boom - end_boom,
    );
    let boom_lower_cat = stroke_time([0.0, deg(boom_hi), stick_out], 0, -1.0, |o| o.q[1] < ground);
    let arm_in = stroke_time([0.0, 0.0, deg(arm_hi)], 1, 1.0, |o| {
        o.cylinder_stroke_m[1] > s_arm - end_arm
    });
    let arm_out = stroke_time([0.0, 0.0, deg(arm_lo)], 1, -1.0, |o| {
        o.cylinder_stroke_m[1] < end_arm
    });

    let rows = [
        Row {
            name: "boom raise, full stroke",
            sim_s: boom_raise_full,
            reference_s: CAT_BOOM_EXTEND,
        },
        Row {
            name: "boom raise, CAT procedure (tool on ground)",
            sim_s: boom_raise_cat,
            reference_s: CAT_BOOM_EXTEND,
        },
        Row {
            name: "boom raise, last 1.0 m of stroke (notes §1)",
            sim_s: boom_raise_1m,
            reference_s: CAT_BOOM_EXTEND,
        },
        Row {
            name: "boom lower, full stroke",
            sim_s: boom_lower_full,
            reference_s: CAT_BOOM_RETRACT,
        },
        Row {
            name: "boom lower, CAT procedure (to ground)",
            sim_s: boom_lower_cat,
            reference_s: CAT_BOOM_RETRACT,
        },
        Row {
            name: "arm in (stick extend), full stroke",
            sim_s: arm_in,
            reference_s: CAT_STICK_EXTEND,
        },
        Row {
            name: "arm out (stick retract), full stroke",
            sim_s: arm_out,
            reference_s: CAT_STICK_RETRACT,
        },
    ];
    println!(
        "tool on the ground with the stick out: boom at {:.1}°, {:.0} % of the boom stroke left",
        deg(ground),
        (1.0 - ph.stroke_at(0, ground) / s_boom) * 100.0
    );
    println!("| function at 1750 rpm | simulated (s) | CAT 323F (s) | deviation |");
    println!("|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.2} | {:.1} ± 0.3 | {:+.0} % |",
            r.name,
            r.sim_s,
            r.reference_s,
            (r.sim_s / r.reference_s - 1.0) * 100.0
        );
    }

    // Swing: full command from standstill, speed after 8 s.
    let mut sw = settled([0.0, 20.0, -90.0], 0.0, HIGH, 1.0);
    run(&mut sw, [1.0, 0.0, 0.0], HIGH, 8.0, |_| false);
    let rpm = sw.outputs().qd[0] * 60.0 / std::f64::consts::TAU;
    println!(
        "| swing, full command | {rpm:.2} rpm | 11.0 rpm (CAT 320D3) | {:+.0} % |",
        (rpm / 11.0 - 1.0) * 100.0
    );

    assert!(
        within(boom_lower_full, CAT_BOOM_RETRACT, 0.2),
        "boom lower {boom_lower_full:.2} s"
    );
    assert!(
        within(arm_in, CAT_STICK_EXTEND, 0.2),
        "arm in {arm_in:.2} s"
    );
    assert!(
        within(arm_out, CAT_STICK_RETRACT, 0.2),
        "arm out {arm_out:.2} s"
    );
    assert!(within(rpm, 11.0, 0.1), "swing {rpm:.2} rpm");
    // The notes' reading of the CAT time: ~1 m of stroke at both pumps' flow. The raise runs
    // at ~86 % of the pump's geometric flow (power limit at 1750 rpm).
    assert!(
        within(boom_raise_1m, CAT_BOOM_EXTEND, 0.2),
        "boom raise over the last metre {boom_raise_1m:.2} s"
    );
    assert!(boom_raise_1m < boom_raise_full);
    // Boom raise cannot be a 3.1 s full stroke: 2 × 113 cm² × 1.26 m = 28.5 L in 3.1 s is
    // 550 L/min, beyond the pump (238 cm³/rev × 1750 rpm = 417 L/min). The simulated full
    // stroke must be flow-limited: at most 25 % above what the pump's geometric flow allows.
    let t = tables();
    let v_head = 2.0 * std::f64::consts::PI / 4.0
        * t.plant.boom_cylinder.bore_m.powi(2)
        * (s_boom - end_boom);
    let q_max = t.plant.pump.max_displacement_cc * 1e-6 * HIGH / 60.0;
    let bound = v_head / q_max;
    println!("boom raise full stroke: {boom_raise_full:.2} s; pump-flow bound {bound:.2} s");
    assert!(
        boom_raise_full >= bound && boom_raise_full <= 1.25 * bound,
        "boom raise {boom_raise_full:.2} s vs flow bound {bound:.2} s"
    );
    // The CAT procedure covers part of the stroke only, so it must be faster than the full one.
    assert!(boom_raise_cat < boom_raise_full && boom_lower_cat < boom_lower_full);
}

#[test]
fn drift_with_payload_and_valves_blocked_is_within_10_mm_in_5_minutes() {
    // Load held out front with 1.5 t, engine idling, every spool centred (what the valve
    // driver does when it blocks), for 5 minutes after the pressures have settled.
    let mut ph = settled([0.0, 20.0, -90.0], 1500.0, 800.0, 2.0);
    let x0 = ph.outputs().cylinder_stroke_m;
    run(&mut ph, [0.0; 3], 800.0, 300.0, |_| false);
    let x1 = ph.outputs().cylinder_stroke_m;
    let drift_mm = [(x1[0] - x0[0]) * 1e3, (x1[1] - x0[1]) * 1e3];
    println!(
        "drift in 5 min with 1.5 t: boom {:.2} mm, arm {:.2} mm",
        drift_mm[0], drift_mm[1]
    );
    assert!(
        drift_mm[0].abs() <= 10.0 && drift_mm[1].abs() <= 10.0,
        "{drift_mm:?}"
    );
    // Not frozen either: leakage must show (a model without it would drift exactly 0).
    assert!(
        drift_mm[0].abs() > 0.01 || drift_mm[1].abs() > 0.01,
        "{drift_mm:?}"
    );
}
