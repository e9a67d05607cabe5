//! Behaviour the "Done when" list names, in simulated time: relief and the paper's
//! efficiency metric E, flow sharing without compensators, the payload's effect on the boom,
//! the energy books, step-size convergence and determinism.

mod common;
use common::*;
use plant::{Inputs, Physics};

#[test]
fn idle_machine_keeps_e_at_one_and_the_pump_at_minimum() {
    let mut ph = settled([0.0, 10.0, -90.0], 0.0, HIGH, 1.0);
    run(&mut ph, [0.0; 3], HIGH, 10.0, |_| false);
    let o = *ph.outputs();
    let e = ph.energy().efficiency();
    println!(
        "idle: E = {e:.6}, p_s = {:.2} MPa, D = {:.1} cc, Q_relief = {:.2e} m³/s",
        o.pump_pressure_pa / 1e6,
        o.pump_displacement_cc,
        o.relief_flow_m3_s
    );
    assert!(e > 0.999, "E = {e}");
    assert!((o.pump_displacement_cc - tables().plant.pump.min_displacement_cc).abs() < 1e-6);
    assert!(
        o.pump_pressure_pa < 3e6,
        "standby pressure {}",
        o.pump_pressure_pa
    );
    // Only the closed relief's leakage passes: under 0.2 % of the standby flow.
    assert!(
        o.relief_flow_m3_s < 2e-3 * o.pump_flow_m3_s,
        "{} of {}",
        o.relief_flow_m3_s,
        o.pump_flow_m3_s
    );
}

#[test]
fn a_cylinder_held_at_its_end_stop_opens_the_relief_and_e_falls() {
    let ph0 = physics();
    let boom_hi = ph0.joint_ranges()[0][1];
    let mut ph = settled([0.0, deg(boom_hi) - 2.0, -90.0], 0.0, HIGH, 1.0);
    // Raise into the stop and keep commanding.
    run(&mut ph, [0.0, 1.0, 0.0], HIGH, 1.0, |_| false);
    let e_before = ph.energy().efficiency();
    // E over the time spent pressing on the stop alone.
    ph.reset_energy();
    run(&mut ph, [0.0, 1.0, 0.0], HIGH, 4.0, |_| false);
    let o = *ph.outputs();
    let e_after = ph.energy().efficiency();
    let set = tables().plant.relief.set_pressure_pa;
    println!(
        "end stop: p_s = {:.2} MPa, Q_relief/Q_pump = {:.3}, E {e_before:.3} → {e_after:.3}",
        o.pump_pressure_pa / 1e6,
        o.relief_flow_m3_s / o.pump_flow_m3_s
    );
    assert!(
        o.cylinder_stroke_m[0] > ph.stroke_length(0) - 0.002,
        "not at the stop"
    );
    assert!(o.pump_pressure_pa > set - 1e6 && o.pump_pressure_pa < set + 0.2e6);
    // Everything the pump delivers overflows (the only other path is leakage).
    assert!(
        o.relief_flow_m3_s > 0.97 * o.pump_flow_m3_s,
        "{} vs {}",
        o.relief_flow_m3_s,
        o.pump_flow_m3_s
    );
    // The horsepower limit keeps the pump below full displacement at 34 MPa, so E settles at
    // 1 − Q_pump/(n·D_max), not 0.
    assert!(
        e_after < e_before - 0.1 && e_after < 0.7,
        "E {e_before} → {e_after}"
    );
    // The books still close with the relief open.
    let a = ph.energy();
    assert!(
        a.hydraulic_imbalance_j().abs() < 1e-3 * a.pump_hydraulic_j,
        "{a:?}"
    );
    assert!(a.relief_j > 0.95 * a.pump_hydraulic_j, "{a:?}");
}

#[test]
fn flow_sharing_at_low_gear_with_a_heavy_payload_starves_the_loaded_boom() {
    // Paper §V-C: without pressure compensators the lightly loaded actuator takes the flow.
    // Arm in (gravity helps it) and boom raise (holding 1.5 t) together at low gear.
    let pose = [0.0, 0.0, -80.0];
    let solo = |valves: [f64; 3]| {
        let mut ph = settled(pose, 1500.0, LOW, 2.0);
        let q0 = ph.outputs().q;
        let mut boom_min: f64 = 0.0;
        run(&mut ph, valves, LOW, 1.0, |o| {
            boom_min = boom_min.min(o.q[1] - q0[1]);
            false
        });
        let q = ph.outputs().q;
        (
            deg(q[1] - q0[1]),
            deg(q[2] - q0[2]),
            deg(boom_min),
            ph.outputs().pump_pressure_pa,
        )
    };
    let (boom_alone, _, _, p_boom) = solo([0.0, 1.0, 0.0]);
    let (_, arm_alone, _, _) = solo([0.0, 0.0, 1.0]);
    let (boom_both, arm_both, boom_dip, p_both) = solo([0.0, 1.0, 1.0]);
    println!(
        "1 s at 1150 rpm, 1.5 t: boom alone {boom_alone:.2}° (p_s {:.1} MPa), arm alone {arm_alone:.2}°; together boom {boom_both:.2}° (lowest {boom_dip:.2}°), arm {arm_both:.2}° (p_s {:.1} MPa)",
        p_boom / 1e6,
        p_both / 1e6
    );
    assert!(boom_alone > 5.0, "the boom lifts the load on its own");
    assert!(
        arm_both.abs() > 0.9 * arm_alone.abs(),
        "the arm keeps its flow"
    );
    assert!(
        boom_both.abs() < 0.1 * boom_alone,
        "the boom stalls: {boom_both} vs {boom_alone}"
    );
    // The pump pressure stays at the arm's level, below what the boom needs.
    assert!(p_both < 0.5 * p_boom);
}

#[test]
fn a_1500_kg_payload_slows_the_boom_and_raises_its_holding_pressure() {
    let measure = |payload: f64| {
        let mut ph = settled([0.0, 0.0, -80.0], payload, HIGH, 2.0);
        let hold = ph.outputs().chamber_pressure_pa[1][0];
        let q0 = ph.outputs().q[1];
        run(&mut ph, [0.0, 1.0, 0.0], HIGH, 1.0, |_| false);
        (deg(ph.outputs().q[1] - q0), hold)
    };
    let (rise0, hold0) = measure(0.0);
    let (rise1, hold1) = measure(1500.0);
    let slower = 1.0 - rise1 / rise0;
    println!(
        "boom raise for 1 s at 1750 rpm: {rise0:.2}° empty, {rise1:.2}° with 1.5 t ({:.0} % less); head-side holding pressure {:.1} → {:.1} MPa",
        slower * 100.0,
        hold0 / 1e6,
        hold1 / 1e6
    );
    // Stated effect: the load adds ≈ 6 MPa of holding pressure and costs ≈ 15–30 % of the rise
    // (more pressure → the horsepower limit cuts the displacement; more inertia).
    assert!((4e6..9e6).contains(&(hold1 - hold0)), "{hold0} → {hold1}");
    assert!((0.10..0.40).contains(&slower), "{slower}");
}

/// A multi-joint manoeuvre used by the books and convergence tests.
fn manoeuvre(ph: &mut Physics, dt: f64, seconds: f64, mut each: impl FnMut(&Physics)) {
    let n = (seconds / dt).round() as usize;
    for i in 0..n {
        let t = i as f64 * dt;
        let valves = [
            0.8 * (0.9 * t).sin(),
            0.9 * (0.7 * t + 0.3).sin(),
            -0.9 * (1.1 * t).sin(),
        ];
        ph.step(
            &Inputs {
                valves,
                engine_speed_rpm: if t < 3.0 { HIGH } else { LOW },
            },
            dt,
        );
        each(ph);
    }
}

#[test]
fn energy_books_close() {
    let mut ph = settled([0.0, 10.0, -90.0], 1000.0, HIGH, 1.0);
    let e0 = ph.mechanical_energy();
    let dt = ph.dt();
    manoeuvre(&mut ph, dt, 6.0, |_| {});
    let a = *ph.energy();
    let d_mech = ph.mechanical_energy() - e0;
    let mech_gap = a.actuator_mechanical_j - a.friction_j - a.end_stop_j - a.brake_j - d_mech;
    println!(
        "{a:#?}\nΔ(KE+PE) = {d_mech:.0} J, mechanical gap {mech_gap:.0} J, hydraulic gap {:.3} J",
        a.hydraulic_imbalance_j()
    );
    assert!(a.pump_hydraulic_j > 1e5, "the manoeuvre did work");
    // Pump energy = every loss + storage + actuator work, per step by construction of the
    // implicit balance: only Newton's residual may remain.
    assert!(a.hydraulic_imbalance_j().abs() < 1e-4 * a.pump_hydraulic_j);
    // Actuator work = Δ(kinetic + potential) + friction + stops (semi-implicit Euler: O(dt)).
    assert!(
        mech_gap.abs() < 0.01 * a.actuator_mechanical_j.abs().max(a.friction_j),
        "{mech_gap}"
    );
    // The two ways of counting actuator work (chamber flows vs joint torques) agree.
    assert!(
        (a.actuator_hydraulic_j - a.actuator_mechanical_j).abs()
            < 0.01 * a.actuator_mechanical_j.abs().max(1e4)
    );
}

#[test]
fn slamming_the_swing_valve_shut_brakes_the_house_on_its_crossover_reliefs() {
    // Swing up to speed, then close the valve at once (the NMPC's braking on the demo) or
    // ramp it shut over 4 s: the abrupt stop books the house's kinetic energy on the
    // crossover reliefs, while braking, on the swing alone.
    let brake = |ramp_s: f64| {
        let mut ph = settled([0.0, 35.0, -100.0], 1500.0, LOW, 1.0);
        run(&mut ph, [0.7, 0.0, 0.0], LOW, 2.0, |_| false);
        let speed = ph.outputs().qd[0];
        ph.reset_energy();
        let steps = (ramp_s / 0.05).round().max(1.0) as usize;
        for k in 0..steps {
            let u = 0.7 * (1.0 - (k + 1) as f64 / steps as f64);
            run(&mut ph, [u, 0.0, 0.0], LOW, 0.05, |_| false);
        }
        run(&mut ph, [0.0; 3], LOW, 3.0, |_| false);
        (speed, *ph.energy())
    };
    let (speed, slam) = brake(0.0);
    let (_, ramp) = brake(4.0);
    println!(
        "swing at {speed:.2} rad/s; crossover relief slammed {:.1} kJ ({:.1} braking), ramped {:.1} kJ",
        slam.line_relief_j / 1e3,
        slam.swing_relief_braking_j / 1e3,
        ramp.line_relief_j / 1e3
    );
    assert!(speed > 0.2, "{speed}");
    for a in [slam, ramp] {
        let by_joint: f64 = a.line_relief_by_joint_j.iter().sum();
        assert!((by_joint - a.line_relief_j).abs() < 1e-6 * a.line_relief_j.max(1.0));
        assert!(a.swing_relief_braking_j <= a.line_relief_by_joint_j[0] + 1e-9);
    }
    assert!(slam.line_relief_by_joint_j[1] == 0.0 && slam.line_relief_by_joint_j[2] == 0.0);
    assert!(
        slam.swing_relief_braking_j > 0.9 * slam.line_relief_j,
        "{slam:?}"
    );
    assert!(slam.line_relief_j > 5e3, "{slam:?}");
    assert!(ramp.line_relief_j < 0.5 * slam.line_relief_j, "{ramp:?}");
}

fn trajectory(dt: f64) -> Vec<[f64; 3]> {
    let mut t = tables();
    t.plant.sim.dt_s = dt;
    let mut ph = Physics::new(&t.plant, &t.kinematics).unwrap();
    ph.reset([0.0, 10f64.to_radians(), -90f64.to_radians()], 800.0);
    let mut out = Vec::new();
    let every = (0.01 / dt).round() as usize;
    let mut i = 0;
    manoeuvre(&mut ph, dt, 6.0, |p| {
        i += 1;
        if i % every == 0 {
            out.push(p.outputs().q);
        }
    });
    out
}

#[test]
fn halving_the_step_changes_trajectories_by_less_than_one_percent() {
    let base = tables().plant.sim.dt_s;
    let a = trajectory(base);
    let b = trajectory(base / 2.0);
    assert_eq!(a.len(), b.len());
    for j in 0..3 {
        let lo = a.iter().map(|q| q[j]).fold(f64::INFINITY, f64::min);
        let hi = a.iter().map(|q| q[j]).fold(f64::NEG_INFINITY, f64::max);
        let span = hi - lo;
        let worst = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x[j] - y[j]).abs())
            .fold(0.0, f64::max);
        println!(
            "joint {j}: span {:.2}°, worst difference {:.4}° ({:.3} %)",
            deg(span),
            deg(worst),
            worst / span * 100.0
        );
        assert!(span > 0.1, "joint {j} moved");
        assert!(worst < 0.01 * span, "joint {j}: {worst} of {span}");
    }
}

#[test]
fn same_inputs_give_the_same_bits() {
    let run_once = || {
        let mut ph = settled([0.0, 10.0, -90.0], 500.0, HIGH, 0.5);
        let dt = ph.dt();
        let mut bits = Vec::new();
        manoeuvre(&mut ph, dt, 2.0, |p| {
            let o = p.outputs();
            bits.extend(o.q.iter().chain(&o.qd).map(|x| x.to_bits()));
            bits.push(o.pump_pressure_pa.to_bits());
        });
        bits
    };
    assert_eq!(run_once(), run_once());
}

#[test]
fn non_finite_inputs_are_counted_not_propagated() {
    let mut ph = settled([0.0, 10.0, -90.0], 0.0, HIGH, 0.2);
    let dt = ph.dt();
    for _ in 0..100 {
        ph.step(
            &Inputs {
                valves: [f64::NAN, f64::INFINITY, -f64::NAN],
                engine_speed_rpm: f64::NAN,
            },
            dt,
        );
    }
    ph.step(
        &Inputs {
            valves: [0.0; 3],
            engine_speed_rpm: HIGH,
        },
        f64::NAN,
    );
    let o = ph.outputs();
    assert!(o.q.iter().chain(&o.qd).all(|x| x.is_finite()));
    assert_eq!(ph.stats().nonfinite_inputs, 100 * 4 + 1);
}
