//! The NMPC: gradient of the whole cost, residual samples, GD behaviour, constraints, errors,
//! gear selection and cooldown, warm start.

use super::*;
use crate::config::{BatchSelection, OnlineConfig};
use crate::model::ModelMeta;
use crate::oracle::{self, RefH};
use crate::rng::SplitMix64;

const DT_NS: u64 = 20_000_000;

fn random_setup(h: usize, n: usize, j: usize, seed: u64) -> (ControllerConfig, SsmpWeights) {
    let mut cfg = ControllerConfig::for_dims(h, n, j);
    cfg.online = OnlineConfig {
        init_scale: 1.0,
        ..OnlineConfig::with_learning_rate(0.01)
    };
    (cfg, SsmpWeights::random(ModelMeta::new(h, n, j, 20), seed))
}

fn random_state(rng: &mut SplitMix64) -> [f32; STATE_DIM] {
    core::array::from_fn(|_| rng.symmetric(0.8))
}

fn random_applied(rng: &mut SplitMix64) -> [f32; INPUT_DIM] {
    [
        rng.symmetric(1.0),
        rng.symmetric(1.0),
        rng.symmetric(1.0),
        1150.0 + 300.0 * rng.below(3) as f32,
    ]
}

/// Runs `ticks` prepare + solve + learn steps on random measurements; returns the raw cells.
fn drive(
    c: &mut Nmpc,
    rng: &mut SplitMix64,
    ticks: usize,
    r_pos: &[f32],
    r_vel: &[f32],
) -> Vec<[f32; CELL_DIM]> {
    let mut cells = Vec::new();
    for k in 0..ticks {
        let state = random_state(rng);
        let applied = random_applied(rng);
        let mut cell = [0.0; CELL_DIM];
        cell[..STATE_DIM].copy_from_slice(&state);
        cell[STATE_DIM..].copy_from_slice(&applied);
        cells.push(cell);
        let input = TickInput {
            now_ns: c.last_now.map_or(0, |t| t + DT_NS),
            state,
            applied,
            reference: Reference {
                position_rad: r_pos,
                velocity_rad_s: r_vel,
            },
        };
        match c.step(&input) {
            Ok(_) => {
                c.learn();
            }
            Err(StepError::HistoryNotReady { .. }) => {}
            Err(e) => panic!("tick {k}: {e}"),
        }
    }
    cells
}

#[test]
fn warm_up_bad_inputs_and_clock() {
    let (cfg, w) = random_setup(4, 3, 16, 1);
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let r = vec![0.0; 9];
    let mut input = TickInput {
        now_ns: 0,
        state: [0.0; STATE_DIM],
        applied: [0.0, 0.0, 0.0, 1150.0],
        reference: Reference {
            position_rad: &r,
            velocity_rad_s: &r,
        },
    };
    for k in 0..c.warm_up_ticks() - 1 {
        input.now_ns = k as u64 * DT_NS;
        assert!(matches!(
            c.step(&input),
            Err(StepError::HistoryNotReady { need: 5, .. })
        ));
    }
    input.now_ns += DT_NS;
    assert!(c.step(&input).is_ok());
    let short = vec![0.0; 8];
    let bad = TickInput {
        reference: Reference {
            position_rad: &short,
            velocity_rad_s: &r,
        },
        ..input
    };
    assert!(matches!(
        c.step(&bad),
        Err(StepError::ReferenceLength {
            expected: 9,
            got: 8,
            ..
        })
    ));
    let mut nan = input;
    nan.state[4] = f32::NAN;
    assert_eq!(
        c.step(&nan).unwrap_err(),
        StepError::NonFiniteInput {
            field: "state",
            index: 4
        }
    );
    let mut inf_ref = r.clone();
    inf_ref[2] = f32::INFINITY;
    let bad = TickInput {
        reference: Reference {
            position_rad: &r,
            velocity_rad_s: &inf_ref,
        },
        ..input
    };
    assert!(matches!(
        c.step(&bad),
        Err(StepError::NonFiniteInput { index: 2, .. })
    ));
    let mut back = input;
    back.now_ns -= 1;
    assert!(matches!(
        c.step(&back),
        Err(StepError::ClockBackwards { .. })
    ));
    assert!(c.solve().is_err(), "no solve without a prepared tick");
    // A gap of more than 1.5 periods restarts the history.
    let mut later = input;
    later.now_ns += 3 * DT_NS;
    assert!(matches!(
        c.step(&later),
        Err(StepError::HistoryNotReady { have: 1, need: 5 })
    ));
    for _ in 0..3 {
        later.now_ns += DT_NS;
        assert!(c.step(&later).is_err());
    }
    later.now_ns += DT_NS;
    assert!(c.step(&later).is_ok());
    // prefill makes a fresh controller ready at once.
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    c.prefill([0.0; STATE_DIM], [0.0, 0.0, 0.0, 1150.0])
        .unwrap();
    assert!(c.step(&input).is_ok());
}

#[test]
fn model_mismatch_names_the_field() {
    let (mut cfg, w) = random_setup(4, 3, 16, 1);
    cfg.model.horizon = 4;
    let e = Nmpc::new(&cfg, &w).unwrap_err().to_string();
    assert!(e.contains("horizon") && e.contains("ssmp.json"), "{e}");
    let (mut cfg, w) = random_setup(4, 3, 16, 1);
    cfg.gears.rpm[2] = 1950.0;
    let e = Nmpc::new(&cfg, &w).unwrap_err().to_string();
    assert!(e.contains("gears.rpm[2]"), "{e}");
}

#[allow(clippy::too_many_arguments)]
/// f64 cost of valve sequence `v` (physical, `3N`) at `rpm`, through the reference models.
fn reference_cost(
    w: &SsmpWeights,
    rh: Option<&RefH>,
    cfg: &ControllerConfig,
    cells: &[[f32; CELL_DIM]],
    v: &[f64],
    rpm: f32,
    r_pos: &[f32],
    r_vel: &[f32],
) -> f64 {
    let (h, n) = (cfg.model.history_len, cfg.model.horizon);
    let window = &cells[cells.len() - h..];
    let cells_n: Vec<Vec<f64>> = window.iter().map(|c| oracle::norm_cell(w, c)).collect();
    let f = oracle::features(w, &cells_n);
    let mut u = Vec::new();
    for i in 0..n {
        for k in 0..JOINTS {
            u.push(v[i * JOINTS + k]);
        }
        u.push(f64::from(rpm));
    }
    let lo = |c: usize| f64::from(w.meta.input_min[c]);
    let span = |c: usize| f64::from(w.meta.input_max[c]) - lo(c);
    let u_n: Vec<f64> = u
        .iter()
        .enumerate()
        .map(|(i, &x)| (x - lo(9 + i % 4)) / span(9 + i % 4))
        .collect();
    let mut z = oracle::g(w, &f, &u_n);
    if let Some(rh) = rh {
        let mut x = vec![0.0; rh.inp];
        x[..u_n.len()].copy_from_slice(&u_n);
        let off = crate::align::pad16(4 * n);
        for (k, c) in cells_n.iter().enumerate() {
            x[off + k * CELL_DIM..off + (k + 1) * CELL_DIM].copy_from_slice(c);
        }
        let (_, _, hz) = rh.forward(&x);
        for (a, b) in z.iter_mut().zip(&hz) {
            *a += b;
        }
    }
    let y_prev = &cells[cells.len() - 2];
    let y_now = &cells[cells.len() - 1];
    let nc = &cfg.nmpc;
    let mut j = 0.0;
    let mut prev = [
        f64::from(y_now[0]),
        f64::from(y_now[1]),
        f64::from(y_now[2]),
    ];
    for i in 0..n {
        let mut y = [0.0; 3];
        for k in 0..JOINTS {
            let idx = i * JOINTS + k;
            let (mn, mx) = (
                f64::from(w.meta.output_min[idx]),
                f64::from(w.meta.output_max[idx]),
            );
            y[k] = f64::from(y_prev[k]) + z[idx] * (mx - mn) + mn;
            let vel = (y[k] - prev[k]) / 0.02;
            j += f64::from(nc.position_weight[k]) * (f64::from(r_pos[idx]) - y[k]).powi(2);
            j += f64::from(nc.velocity_weight[k]) * (f64::from(r_vel[idx]) - vel).powi(2);
        }
        prev = y;
        j += f64::from(nc.engine_weight_per_krpm2) * (f64::from(rpm) * 1e-3).powi(2);
    }
    j
}

#[test]
fn cost_gradient_matches_central_differences() {
    for (h, n, j, with_h) in [(20, 10, 128, true), (10, 5, 64, true), (6, 4, 32, false)] {
        for isa in Isa::available() {
            let (mut cfg, w) = random_setup(h, n, j, 7);
            cfg.online.enabled = with_h;
            cfg.simd = match isa.kind() {
                crate::kernels::IsaKind::Avx512 => crate::config::SimdChoice::Avx512,
                crate::kernels::IsaKind::Avx2 => crate::config::SimdChoice::Avx2,
                crate::kernels::IsaKind::Portable => crate::config::SimdChoice::Portable,
            };
            let mut c = Nmpc::new(&cfg, &w).unwrap();
            assert_eq!(c.isa(), isa);
            let mut rng = SplitMix64::new(99);
            let r_pos: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(1.0)).collect();
            let r_vel: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(0.5)).collect();
            // Train H for a while so it is not at its initial weights.
            let mut cells = drive(&mut c, &mut rng, h + n + 30, &r_pos, &r_vel);
            let state = random_state(&mut rng);
            let applied = random_applied(&mut rng);
            let mut cell = [0.0; CELL_DIM];
            cell[..STATE_DIM].copy_from_slice(&state);
            cell[STATE_DIM..].copy_from_slice(&applied);
            cells.push(cell);
            let input = TickInput {
                now_ns: c.last_now.map_or(0, |t| t + DT_NS),
                state,
                applied,
                reference: Reference {
                    position_rad: &r_pos,
                    velocity_rad_s: &r_vel,
                },
            };
            c.prepare(&input).unwrap();
            let rh = with_h.then(|| RefH::from_model(c.online()));
            let v: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(0.9)).collect();
            let mut g = vec![0.0f32; 3 * n];
            let j32 = c.cost_gradient(&v, Gear::Medium, &mut g).unwrap();
            let v64: Vec<f64> = v.iter().map(|&x| f64::from(x)).collect();
            let rpm = cfg.gears.rpm[1];
            let j64 = reference_cost(&w, rh.as_ref(), &cfg, &cells, &v64, rpm, &r_pos, &r_vel);
            assert!(
                (f64::from(j32) - j64).abs() < 1e-4 * j64,
                "{isa:?} J {j32} vs {j64}"
            );
            let eps = 1e-6;
            let fd: Vec<f64> = (0..3 * n)
                .map(|i| {
                    let mut p = v64.clone();
                    p[i] += eps;
                    let jp = reference_cost(&w, rh.as_ref(), &cfg, &cells, &p, rpm, &r_pos, &r_vel);
                    p[i] -= 2.0 * eps;
                    let jm = reference_cost(&w, rh.as_ref(), &cfg, &cells, &p, rpm, &r_pos, &r_vel);
                    (jp - jm) / (2.0 * eps)
                })
                .collect();
            let an: Vec<f64> = g.iter().map(|&x| f64::from(x)).collect();
            let err = oracle::rel_err(&an, &fd);
            assert!(
                err < 1e-5,
                "{isa:?} h{h} N{n} j{j} H={with_h}: cost gradient rel err {err}"
            );
            // And against f32 differences of the runtime's own cost. Without kink filtering
            // (G's own check filters them) a step that crosses a ReLU kink costs a few 1e-3.
            let e32 = 1e-2f32;
            let mut tmp = vec![0.0f32; 3 * n];
            let fd32: Vec<f64> = (0..3 * n)
                .map(|i| {
                    let mut p = v.clone();
                    p[i] += e32;
                    let jp = c.cost_gradient(&p, Gear::Medium, &mut tmp).unwrap();
                    p[i] -= 2.0 * e32;
                    let jm = c.cost_gradient(&p, Gear::Medium, &mut tmp).unwrap();
                    f64::from(jp - jm) / f64::from(2.0 * e32)
                })
                .collect();
            let err32 = oracle::rel_err(&an, &fd32);
            assert!(
                err32 < 5e-3,
                "{isa:?} h{h} N{n} j{j}: f32 FD rel err {err32}"
            );
        }
    }
}

#[test]
fn residual_samples_are_actual_change_minus_offline_prediction() {
    let (h, n, j) = (5, 3, 16);
    let (cfg, w) = random_setup(h, n, j, 3);
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let mut rng = SplitMix64::new(4);
    let r = vec![0.0; 3 * n];
    let cells = drive(&mut c, &mut rng, h + 1 + n + 4, &r, &r);
    // Ticks 0..h are warm-up; the first prepared tick is h, its sample appears at h + N.
    let prepared = cells.len() - h;
    assert_eq!(c.online().samples(), prepared - n);
    // The newest sample is about tick s = T - 1 - N.
    let t = cells.len() - 1;
    let s = t - n;
    let window = &cells[s + 1 - h..=s];
    let applied: Vec<f32> = (0..n)
        .flat_map(|i| cells[s + 1 + i][STATE_DIM..].to_vec())
        .collect();
    let offline = oracle::predict(&w, window, &applied);
    let (x, target) = c.online().sample(0).unwrap();
    for i in 0..n {
        for k in 0..JOINTS {
            let idx = i * JOINTS + k;
            let actual = f64::from(cells[s + 1 + i][k] - cells[s - 1][k]);
            let span = f64::from(w.meta.output_max[idx] - w.meta.output_min[idx]);
            let want = (actual - offline[idx]) / span;
            assert!(
                (f64::from(target[idx]) - want).abs() < 1e-5,
                "target[{idx}] {} vs {want}",
                target[idx]
            );
        }
    }
    // Its input: the applied inputs (normalised), then the window.
    let u_n = oracle::norm_future(&w, &applied);
    for (i, &u) in u_n.iter().enumerate() {
        assert!((f64::from(x[i]) - u).abs() < 1e-6);
    }
    let off = c.online().history_offset();
    let cell0 = oracle::norm_cell(&w, &window[0]);
    for (k, &v) in cell0.iter().enumerate() {
        assert!((f64::from(x[off + k]) - v).abs() < 1e-6);
    }
    // start_task empties the ring; samples come back N ticks later.
    c.start_task();
    assert_eq!(c.online().samples(), 0);
    drive(&mut c, &mut rng, n, &r, &r);
    assert_eq!(c.online().samples(), 0);
    drive(&mut c, &mut rng, 1, &r, &r);
    assert_eq!(c.online().samples(), 1);
}

#[test]
fn gd_reduces_cost_stays_in_the_box_and_reports_status() {
    let (h, n, j) = (10, 5, 64);
    let (mut cfg, w) = random_setup(h, n, j, 5);
    cfg.nmpc.valve_min = [-0.3, -1.0, -0.5];
    cfg.nmpc.valve_max = [0.4, 1.0, 0.2];
    cfg.nmpc.step_size = 50.0;
    cfg.nmpc.error_threshold_rad = 0.0;
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let mut rng = SplitMix64::new(6);
    let r_pos: Vec<f32> = (0..3 * n)
        .map(|i| if i % 3 == 1 { 2.0 } else { -2.0 })
        .collect();
    let r_vel = vec![0.0; 3 * n];
    drive(&mut c, &mut rng, h + 1, &r_pos, &r_vel);
    let sol = *c.solution().unwrap();
    assert_eq!(sol.status.iterations, 30);
    assert_eq!(sol.status.termination, Termination::IterationLimit);
    assert!(
        sol.status.final_cost <= sol.status.initial_cost,
        "{:?}",
        sol.status
    );
    for (k, &v) in sol.command.valves.iter().enumerate() {
        assert!(
            (cfg.nmpc.valve_min[k]..=cfg.nmpc.valve_max[k]).contains(&v),
            "valve {k} = {v}"
        );
    }
    for (i, &v) in c.sequence().iter().enumerate() {
        let k = i % INPUT_DIM;
        if k < JOINTS {
            assert!((cfg.nmpc.valve_min[k]..=cfg.nmpc.valve_max[k]).contains(&v));
        } else {
            assert_eq!(v, sol.command.engine_rpm);
        }
    }
    // Mean vs first element.
    let seq = c.sequence().to_vec();
    let mean0: f32 = (0..n).map(|i| seq[i * INPUT_DIM]).sum::<f32>() / n as f32;
    assert!((sol.command.valves[0] - mean0).abs() < 1e-6);
    let mut first = cfg.clone();
    first.nmpc.output = OutputRule::First;
    let mut c2 = Nmpc::new(&first, &w).unwrap();
    drive(&mut c2, &mut SplitMix64::new(6), h + 1, &r_pos, &r_vel);
    assert_eq!(c2.solution().unwrap().command.valves[0], c2.sequence()[0]);
    // A loose tolerance converges early.
    let mut loose = cfg.clone();
    loose.nmpc.tolerance = 1.0;
    let mut c3 = Nmpc::new(&loose, &w).unwrap();
    drive(&mut c3, &mut SplitMix64::new(6), h + 1, &r_pos, &r_vel);
    let st = c3.solution().unwrap().status;
    assert_eq!((st.iterations, st.termination), (1, Termination::Converged));
}

#[test]
fn adaptive_step_shrinks_near_the_reference() {
    // With the reference exactly at the measured angles, eq. 12 scales the step by |R - Y| = 0
    // and the sequence stays at zero.
    let (h, n, j) = (4, 3, 16);
    let (mut cfg, w) = random_setup(h, n, j, 8);
    cfg.nmpc.error_threshold_rad = 0.1;
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let state = [0.3, -0.2, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let r_pos: Vec<f32> = (0..3 * n).map(|i| state[i % 3]).collect();
    let r_vel = vec![0.0; 3 * n];
    c.prefill(state, [0.0, 0.0, 0.0, 1150.0]).unwrap();
    let input = TickInput {
        now_ns: 0,
        state,
        applied: [0.0, 0.0, 0.0, 1150.0],
        reference: Reference {
            position_rad: &r_pos,
            velocity_rad_s: &r_vel,
        },
    };
    let sol = *c.step(&input).unwrap();
    assert_eq!(sol.command.valves, [0.0; 3]);
    assert_eq!(sol.status.termination, Termination::Converged);
}

/// The synthetic flow model: more motion per valve opening at a higher gear, none at `u = 0`.
fn gear_model(n: usize) -> (ControllerConfig, SsmpWeights) {
    let w = crate::model::synthetic::flow_model(n, [0.02; JOINTS]);
    let (h, j) = (w.meta.history_len, w.meta.hidden);
    let mut cfg = ControllerConfig::for_dims(h, n, j);
    cfg.online.enabled = false;
    cfg.nmpc.velocity_weight = [0.0; JOINTS];
    cfg.nmpc.engine_weight_per_krpm2 = 1e-4;
    cfg.nmpc.step_size = 20.0;
    (cfg, w)
}

fn gear_tick(c: &mut Nmpc, now_ns: u64, q: [f32; 3], target: [f32; 3]) -> Solution {
    let n = c.dims().1;
    let r_pos: Vec<f32> = (0..3 * n).map(|i| target[i % 3]).collect();
    let r_vel = vec![0.0; 3 * n];
    let state = [q[0], q[1], q[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let input = TickInput {
        now_ns,
        state,
        applied: [0.0, 0.0, 0.0, 1150.0],
        reference: Reference {
            position_rad: &r_pos,
            velocity_rad_s: &r_vel,
        },
    };
    *c.step(&input).unwrap()
}

#[test]
fn gear_high_when_far_low_at_rest_and_cooldown_respected() {
    for search in [GearSearch::AfterGd, GearSearch::PerGear] {
        let (mut cfg, w) = gear_model(4);
        cfg.nmpc.gear_search = search;
        let mut c = Nmpc::new(&cfg, &w).unwrap();
        let q = [0.1, 0.2, -1.0];
        c.prefill(
            [q[0], q[1], q[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 1150.0],
        )
        .unwrap();
        // At rest on the target: lowest gear.
        let s = gear_tick(&mut c, 0, q, q);
        assert_eq!(s.command.gear, Gear::Low, "{search:?} {:?}", s.status);
        assert!(!s.status.gear_changed);
        // Far from it: the highest gear, at once (no change has happened yet).
        let far = [1.1, 1.2, 0.0];
        let s = gear_tick(&mut c, DT_NS, q, far);
        assert_eq!(s.command.gear, Gear::High, "{search:?} {:?}", s.status);
        assert!(s.status.gear_changed);
        assert_eq!(s.command.engine_rpm, 1750.0);
        let costs = s.status.gear_costs.map(Option::unwrap);
        assert!(costs[2] < costs[1] && costs[1] < costs[0], "{costs:?}");
        // Back at rest within the cooldown: stays high.
        for k in 2..51 {
            let s = gear_tick(&mut c, k * DT_NS, q, q);
            assert_eq!(s.command.gear, Gear::High, "tick {k}");
            assert!(s.status.cooldown_active);
            assert_eq!(s.status.gear_costs[0], None);
        }
        // 50 periods (one second) after the change: low again.
        let s = gear_tick(&mut c, 51 * DT_NS, q, q);
        assert_eq!(s.command.gear, Gear::Low, "{search:?}");
        assert!(s.status.gear_changed && !s.status.cooldown_active);
        // start_task resets the gear state.
        c.start_task();
        assert_eq!(c.gear(), Gear::Low);
    }
}

#[test]
fn gear_margin_suppresses_small_gains() {
    let (mut cfg, w) = gear_model(4);
    cfg.nmpc.gear_switch_margin = 0.9;
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let q = [0.0; 3];
    c.prefill([0.0; STATE_DIM], [0.0, 0.0, 0.0, 1150.0])
        .unwrap();
    let s = gear_tick(&mut c, 0, q, [0.05, 0.05, 0.05]);
    assert_eq!(s.command.gear, Gear::Low, "{:?}", s.status);
}

#[test]
fn warm_start_starts_from_the_shifted_solution() {
    let (mut cfg, w) = gear_model(4);
    cfg.nmpc.warm_start = true;
    cfg.nmpc.max_iterations = 3;
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let q = [0.0; 3];
    c.prefill([0.0; STATE_DIM], [0.0, 0.0, 0.0, 1150.0])
        .unwrap();
    let s1 = gear_tick(&mut c, 0, q, [0.3, -0.3, 0.3]);
    assert!(!s1.status.warm_started);
    let s2 = gear_tick(&mut c, DT_NS, q, [0.3, -0.3, 0.3]);
    assert!(s2.status.warm_started);
    assert!(
        s2.status.initial_cost < s1.status.initial_cost,
        "{:?} vs {:?}",
        s2.status,
        s1.status
    );
    c.start_task();
    let s3 = gear_tick(&mut c, 2 * DT_NS, q, [0.3, -0.3, 0.3]);
    assert!(!s3.status.warm_started);
}

#[test]
fn online_model_learns_a_constant_disturbance() {
    // The "machine" is the offline model plus a constant drift of the boom: after some ticks
    // H's batch loss falls well below its initial level.
    let (h, n, j) = (4, 3, 16);
    let (mut cfg, w) = random_setup(h, n, j, 21);
    cfg.online = OnlineConfig {
        learning_rate: 0.05,
        batch_selection: BatchSelection::Latest,
        ..OnlineConfig::with_learning_rate(0.05)
    };
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let model = Ssmp::new(&w, Isa::detect());
    let mut ws = crate::model::SsmpWorkspace::new(&model);
    let mut rng = SplitMix64::new(22);
    let r = vec![0.0; 3 * n];
    let mut cells: Vec<[f32; CELL_DIM]> = Vec::new();
    let mut q_hist: Vec<[f32; 3]> = Vec::new();
    let mut first_loss = None;
    let mut last_loss = f32::NAN;
    for k in 0..400u64 {
        // Next state from the model's own one-step prediction plus the drift.
        let applied = [
            rng.symmetric(0.5),
            rng.symmetric(0.5),
            rng.symmetric(0.5),
            1450.0,
        ];
        let q = if cells.len() > h {
            let window = &cells[cells.len() - h..];
            let mut u = vec![0.0; INPUT_DIM * n];
            for i in 0..n {
                u[i * INPUT_DIM..(i + 1) * INPUT_DIM].copy_from_slice(&applied);
            }
            let mut dq = vec![0.0; 3 * n];
            model.predict(window, &u, &mut ws, &mut dq);
            let prev = q_hist[q_hist.len() - 2];
            [prev[0] + dq[0], prev[1] + dq[1] + 0.01, prev[2] + dq[2]]
        } else {
            [0.0; 3]
        };
        let q = q.map(|v| v.clamp(-0.9, 0.9));
        q_hist.push(q);
        let state = [q[0], q[1], q[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let mut cell = [0.0; CELL_DIM];
        cell[..STATE_DIM].copy_from_slice(&state);
        cell[STATE_DIM..].copy_from_slice(&applied);
        cells.push(cell);
        let input = TickInput {
            now_ns: k * DT_NS,
            state,
            applied,
            reference: Reference {
                position_rad: &r,
                velocity_rad_s: &r,
            },
        };
        if c.prepare(&input).is_ok() {
            let st = c.learn();
            if st.outcome == crate::online::TrainOutcome::Trained {
                first_loss.get_or_insert(st.loss_first);
                last_loss = st.loss_last;
            }
        }
    }
    let first = first_loss.expect("trained");
    assert!(last_loss < 0.2 * first, "loss {first} -> {last_loss}");
}

/// What a closed-loop run on the flow machine left behind.
struct FlowRun {
    q: [f32; 3],
    target: [f32; 3],
    high_seen: bool,
    /// Non-zero commands inside the valves' overlap (commands that move nothing).
    inside_overlap: usize,
    controller: Nmpc,
}

/// 400 ticks of the NMPC on the machine the synthetic model describes (joint k moves by
/// step_k (relu(v + w) - relu(w - v)) per period), behind spools with `overlap` (v is the
/// opening past it; 0: v = u). The model's own `valve_dead_zone` says what it compensates.
/// The model lacks the motion between t-1 and t, a real mismatch.
fn run_flow_machine(w: &SsmpWeights, n: usize, step: [f32; 3], overlap: f32) -> FlowRun {
    run_flow_machine_with(w, n, step, overlap, [0.0; 3], |_| {})
}

/// [`run_flow_machine`] with a drift the model does not know (rad per period, added to every
/// joint every tick, as a load sinking a boom) and a configuration hook.
fn run_flow_machine_with(
    w: &SsmpWeights,
    n: usize,
    step: [f32; 3],
    overlap: f32,
    drift: [f32; 3],
    tune: impl Fn(&mut ControllerConfig),
) -> FlowRun {
    let mut cfg = ControllerConfig::for_dims(1, n, w.meta.hidden);
    cfg.online.enabled = false;
    cfg.nmpc.velocity_weight = [1e-3; JOINTS];
    // Eq. 12 scales the step by the error (rad) below the threshold; with a cold start every
    // tick, the step must be large enough to still act on a 1 cm-scale error.
    cfg.nmpc.step_size = 20.0;
    cfg.nmpc.error_threshold_rad = 0.02;
    tune(&mut cfg);
    let mut c = Nmpc::new(&cfg, w).unwrap();
    let mut q = [0.0f32; 3];
    let mut applied = [0.0, 0.0, 0.0, 1150.0];
    let target = [0.4f32, -0.3, -0.5];
    let r_pos: Vec<f32> = (0..3 * n).map(|i| target[i % 3]).collect();
    let r_vel = vec![0.0f32; 3 * n];
    let mut high_seen = false;
    let mut inside_overlap = 0;
    for k in 0..400u64 {
        let input = TickInput {
            now_ns: k * DT_NS,
            state: [q[0], q[1], q[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            applied,
            reference: Reference {
                position_rad: &r_pos,
                velocity_rad_s: &r_vel,
            },
        };
        let cmd = match c.step(&input) {
            Ok(sol) => sol.command,
            Err(StepError::HistoryNotReady { .. }) => Command {
                valves: [0.0; 3],
                engine_rpm: 1150.0,
                gear: Gear::Low,
            },
            Err(e) => panic!("{e}"),
        };
        high_seen |= cmd.gear == Gear::High;
        let w_n = (cmd.engine_rpm - 1000.0) / 900.0;
        for j in 0..3 {
            let u = cmd.valves[j];
            if u != 0.0 && u.abs() < overlap - 1e-6 {
                inside_overlap += 1;
            }
            let v = crate::model::meta::valve_to_opening(u, overlap);
            q[j] += step[j] * ((v + w_n).max(0.0) - (w_n - v).max(0.0)) + drift[j];
        }
        applied = [cmd.valves[0], cmd.valves[1], cmd.valves[2], cmd.engine_rpm];
    }
    FlowRun {
        q,
        target,
        high_seen,
        inside_overlap,
        controller: c,
    }
}

#[test]
fn closed_loop_on_the_flow_machine_reaches_the_target_and_idles_low() {
    let n = 10;
    let step = [0.01f32, 0.01, -0.01];
    let w = crate::model::synthetic::flow_model(n, step);
    let r = run_flow_machine(&w, n, step, 0.0);
    for j in 0..3 {
        assert!(
            (r.q[j] - r.target[j]).abs() < 0.005,
            "joint {j}: {} vs {}",
            r.q[j],
            r.target[j]
        );
    }
    assert!(r.high_seen, "a 0.5 rad move should use the high gear");
    assert_eq!(
        r.controller.gear(),
        Gear::Low,
        "at rest on the target the engine idles low"
    );
}

#[test]
fn dead_zone_model_commands_past_the_overlap_and_reaches_the_target() {
    // The same flow machine behind closed-centre spools with a 0.2 overlap. A model trained
    // on openings (metadata valve_dead_zone = 0.2) is the synthetic model itself; the NMPC
    // must record the applied commands as openings and command u = sign(v) (0.2 + 0.8 |v|).
    let n = 10;
    let step = [0.01f32, 0.01, -0.01];
    let mut w = crate::model::synthetic::flow_model(n, step);
    w.meta.valve_dead_zone = [0.2; JOINTS];
    let r = run_flow_machine(&w, n, step, 0.2);
    assert_eq!(r.inside_overlap, 0);
    for j in 0..3 {
        assert!(
            (r.q[j] - r.target[j]).abs() < 0.005,
            "joint {j}: {} vs {}",
            r.q[j],
            r.target[j]
        );
    }
}

#[test]
fn disturbance_estimate_removes_the_offset_of_an_unmodelled_drift() {
    // The boom sinks 0.5 mrad per period (25 mrad/s) whatever the valve does; the model does
    // not know it and H is off. Without the estimate the NMPC, having no integral action,
    // holds the boom below its target (measured: 4.7 mrad); with it the estimate finds the
    // drift (-21.8 mrad/s: the flow machine also moves between t-1 and t, which the model
    // lacks) and the offset falls to 0.8 mrad.
    let n = 10;
    let step = [0.01f32, 0.01, -0.01];
    let w = crate::model::synthetic::flow_model(n, step);
    let drift = [0.0, -5e-4, 0.0];
    // The shipped step rule (no eq. 12 scaling): with it, a cold-started GD cannot build the
    // opening for a 1 cm error whatever the prediction says.
    let shipped = |cfg: &mut ControllerConfig| {
        cfg.nmpc.error_threshold_rad = 0.0;
        cfg.nmpc.step_size = 2.5;
    };
    let off = run_flow_machine_with(&w, n, step, 0.0, drift, shipped);
    let on = run_flow_machine_with(&w, n, step, 0.0, drift, |cfg| {
        shipped(cfg);
        cfg.nmpc.disturbance_gain = [0.1; JOINTS];
    });
    let e_off = (off.q[1] - off.target[1]).abs();
    let e_on = (on.q[1] - on.target[1]).abs();
    assert!(
        e_off > 2e-3,
        "the drift should leave an offset without the estimate: {e_off}"
    );
    assert!(e_on < 0.3 * e_off, "offset {e_off} -> {e_on}");
    assert_eq!(off.controller.disturbance(), [0.0; 3]);
    let d = on.controller.disturbance();
    assert!(
        (d[1] + 0.025).abs() < 0.005,
        "estimated drift {d:?} rad/s, actual -0.025"
    );
    assert!(
        d[0].abs() < 0.005 && d[2].abs() < 0.005,
        "no drift on swing or arm: {d:?}"
    );
}

/// The rate and opening terms (not in the paper) add exactly
/// `sum_k d_k sum_i (v_ik - v_(i-1)k)^2 + w_k v_ik^2` to `J` and its gradient, with `v_(-1)`
/// the opening applied last tick.
#[test]
fn rate_and_opening_terms_add_their_closed_form_to_cost_and_gradient() {
    let (h, n, j) = (6, 4, 32);
    let (mut cfg, w) = random_setup(h, n, j, 11);
    cfg.online.enabled = false;
    let mut rng = SplitMix64::new(5);
    let r_pos: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(1.0)).collect();
    let r_vel: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(0.5)).collect();
    let states: Vec<[f32; STATE_DIM]> = (0..h + 2).map(|_| random_state(&mut rng)).collect();
    let applied: Vec<[f32; INPUT_DIM]> = (0..h + 2).map(|_| random_applied(&mut rng)).collect();
    let v: Vec<f32> = (0..3 * n).map(|_| rng.symmetric(0.9)).collect();
    let run = |cfg: &ControllerConfig| {
        let mut c = Nmpc::new(cfg, &w).unwrap();
        for (t, (s, a)) in states.iter().zip(&applied).enumerate() {
            let _ = c.prepare(&TickInput {
                now_ns: t as u64 * DT_NS,
                state: *s,
                applied: *a,
                reference: Reference {
                    position_rad: &r_pos,
                    velocity_rad_s: &r_vel,
                },
            });
        }
        let mut g = vec![0.0f32; 3 * n];
        let j = c.cost_gradient(&v, Gear::Medium, &mut g).unwrap();
        (j, g)
    };
    let (j0, g0) = run(&cfg);
    let d = [0.3f32, 0.05, 0.7];
    let e = [0.02f32, 0.4, 0.001];
    cfg.nmpc.rate_weight = d;
    cfg.nmpc.opening_weight = e;
    let (j1, g1) = run(&cfg);
    let last = applied.last().unwrap();
    let dz = w.meta.valve_dead_zone;
    let mut jd = 0.0f64;
    let mut gd = vec![0.0f64; 3 * n];
    for k in 0..JOINTS {
        let mut prev = f64::from(valve_to_opening(last[k], dz[k]));
        for i in 0..n {
            let x = f64::from(v[i * JOINTS + k]);
            let dv = x - prev;
            jd += f64::from(d[k]) * dv * dv + f64::from(e[k]) * x * x;
            gd[i * JOINTS + k] += 2.0 * f64::from(d[k]) * dv + 2.0 * f64::from(e[k]) * x;
            if i > 0 {
                gd[(i - 1) * JOINTS + k] -= 2.0 * f64::from(d[k]) * dv;
            }
            prev = x;
        }
    }
    assert!(
        (f64::from(j1 - j0) - jd).abs() < 1e-4 * jd.max(1.0),
        "J difference {} vs {jd}",
        j1 - j0
    );
    for i in 0..3 * n {
        let diff = f64::from(g1[i] - g0[i]);
        assert!(
            (diff - gd[i]).abs() < 1e-4 * gd[i].abs().max(1.0),
            "[{i}] gradient difference {diff} vs {}",
            gd[i]
        );
    }
}

#[test]
fn brake_by_closing_keeps_the_opening_on_the_side_of_a_fast_motion() {
    let (h, n, j) = (10, 5, 64);
    let (mut cfg, w) = random_setup(h, n, j, 5);
    cfg.nmpc.step_size = 50.0;
    cfg.nmpc.error_threshold_rad = 0.0;
    // Every target far below: unconstrained, the GD opens every valve negative.
    let r_pos = vec![-3.0; 3 * n];
    let r_vel = vec![0.0; 3 * n];
    let solve = |brake: [f32; JOINTS], qd: [f32; JOINTS]| {
        let mut cfg = cfg.clone();
        cfg.nmpc.brake_by_closing_rad_s = brake;
        let mut c = Nmpc::new(&cfg, &w).unwrap();
        let mut rng = SplitMix64::new(6);
        drive(&mut c, &mut rng, h, &r_pos, &r_vel);
        let mut state = random_state(&mut rng);
        state[JOINTS..2 * JOINTS].copy_from_slice(&qd);
        let input = TickInput {
            now_ns: c.last_now.map_or(0, |t| t + DT_NS),
            state,
            applied: random_applied(&mut rng),
            reference: Reference {
                position_rad: &r_pos,
                velocity_rad_s: &r_vel,
            },
        };
        let sol = *c.step(&input).unwrap();
        (sol.command.valves, c.sequence().to_vec())
    };
    let (free, _) = solve([0.0; JOINTS], [0.3, -0.3, 0.01]);
    assert!(free.iter().all(|v| *v < 0.0), "unconstrained: {free:?}");
    // Joint 0 moves up at 0.3 rad/s: its opening may not go negative; joint 1 moves down
    // already (no constraint against it); joint 2 is slower than the threshold.
    let (braked, seq) = solve([0.05; JOINTS], [0.3, -0.3, 0.01]);
    assert!(braked[0] >= 0.0, "{braked:?}");
    assert!(braked[1] < 0.0 && braked[2] < 0.0, "{braked:?}");
    for (i, v) in seq.iter().enumerate() {
        if i % INPUT_DIM == 0 {
            assert!(*v >= 0.0, "sequence element {i} = {v}");
        }
    }
}

/// `valve_min` / `valve_max` bound the valve command, after the dead-zone compensation: a far
/// target saturates the command exactly at the bound, and never turns into an out-of-range
/// error (it did while the bounds were applied to the opening before the map: with 0.5, the
/// opening 0.5 became the command 0.6).
#[test]
fn valve_bounds_apply_to_the_compensated_command() {
    let n = 10;
    let step = [0.01f32, 0.01, -0.01];
    let mut w = crate::model::synthetic::flow_model(n, step);
    w.meta.valve_dead_zone = [0.2; JOINTS];
    let mut cfg = ControllerConfig::for_dims(1, n, w.meta.hidden);
    cfg.online.enabled = false;
    cfg.nmpc.step_size = 20.0;
    cfg.nmpc.valve_max = [0.5, 1.0, 0.3];
    cfg.nmpc.valve_min = [-0.5, -0.4, -1.0];
    let mut c = Nmpc::new(&cfg, &w).unwrap();
    let target = [2.0f32, -2.0, -2.0];
    let r_pos: Vec<f32> = (0..3 * n).map(|i| target[i % 3]).collect();
    let r_vel = vec![0.0f32; 3 * n];
    let mut last = None;
    for k in 0..10u64 {
        let input = TickInput {
            now_ns: k * DT_NS,
            state: [0.0; STATE_DIM],
            applied: [0.0, 0.0, 0.0, 1150.0],
            reference: Reference {
                position_rad: &r_pos,
                velocity_rad_s: &r_vel,
            },
        };
        match c.step(&input) {
            Ok(sol) => last = Some(sol.command),
            Err(StepError::HistoryNotReady { .. }) => {}
            Err(e) => panic!("tick {k}: {e}"),
        }
    }
    let cmd = last.expect("the solver ran");
    // Swing and boom saturate at their bounds (the boom towards -2 rad at its lower one);
    // the arm, driven negative, stays inside [-1, 0.3].
    assert_eq!(cmd.valves[0], 0.5, "{cmd:?}");
    assert_eq!(cmd.valves[1], -0.4, "{cmd:?}");
    assert!((-1.0..=0.3).contains(&cmd.valves[2]), "{cmd:?}");
}
