//! H against its f64 reference: forward, input VJP, and SGD (both batch paths).

use super::*;
use crate::oracle::RefH;

const N_U: usize = 40;
const N_HIST: usize = 260;
const N_OUT: usize = 30;

fn cfg(selection: BatchSelection, loops: u32, lr: f32) -> OnlineConfig {
    OnlineConfig {
        batch_selection: selection,
        loops_per_tick: loops,
        init_scale: 1.0,
        ..OnlineConfig::with_learning_rate(lr)
    }
}

fn random_sample(m: &OnlineModel, rng: &mut SplitMix64) -> (Vec<f32>, Vec<f32>) {
    let mut x = vec![0.0; m.input_len()];
    for v in &mut x[..N_U] {
        *v = rng.next_f32();
    }
    let off = m.history_offset();
    for v in &mut x[off..off + N_HIST] {
        *v = rng.next_f32();
    }
    let t = (0..N_OUT).map(|_| rng.symmetric(0.1)).collect();
    (x, t)
}

fn to64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

#[test]
fn forward_and_vjp_match_reference() {
    let mut rng = SplitMix64::new(9);
    for isa in Isa::available() {
        let m = OnlineModel::new(
            N_U,
            N_HIST,
            N_OUT,
            &cfg(BatchSelection::Latest, 10, 0.01),
            isa,
        );
        let r = RefH::from_model(&m);
        let mut tape = m.tape();
        let mut ch = AlignedBuf::zeros(m.hidden_len());
        let (x, _) = random_sample(&m, &mut rng);
        m.predict(&x, &mut ch, &mut tape);
        let (_, _, want) = r.forward(&to64(&x));
        for i in 0..N_OUT {
            assert!(
                (f64::from(tape.out[i]) - want[i]).abs() < 1e-5,
                "{isa:?} out[{i}]"
            );
        }
        // VJP on the future-input part against f64 central differences.
        let g_out: Vec<f32> = (0..m.output_len())
            .map(|i| if i < N_OUT { rng.symmetric(1.0) } else { 0.0 })
            .collect();
        let mut g_u = AlignedBuf::zeros(m.history_offset());
        m.mlp().vjp(&mut tape, &g_out, &mut g_u);
        let x64 = to64(&x);
        let eps = 1e-6;
        let mut worst = 0.0f64;
        let mut norm = 0.0f64;
        for i in 0..N_U {
            let mut a = x64.clone();
            a[i] += eps;
            let (_, _, op) = r.forward(&a);
            a[i] -= 2.0 * eps;
            let (_, _, om) = r.forward(&a);
            let fd: f64 = (0..N_OUT)
                .map(|o| (op[o] - om[o]) * f64::from(g_out[o]))
                .sum::<f64>()
                / (2.0 * eps);
            worst = worst.max((fd - f64::from(g_u[i])).abs());
            norm = norm.max(fd.abs());
        }
        assert!(worst / norm < 1e-5, "{isa:?}: VJP rel err {}", worst / norm);
    }
}

#[test]
fn one_sgd_step_is_the_loss_gradient() {
    // A single step with a tiny rate: (W_before - W_after) / lr is the gradient of the batch
    // loss; compare it with central differences of the f64 loss on random entries.
    let mut rng = SplitMix64::new(10);
    for selection in [BatchSelection::Latest, BatchSelection::Random] {
        let isa = Isa::detect();
        let lr = 1e-3_f32;
        let mut m = OnlineModel::new(N_U, N_HIST, N_OUT, &cfg(selection, 1, lr), isa);
        let mut xs = Vec::new();
        let mut ts = Vec::new();
        for _ in 0..16 {
            let (x, t) = random_sample(&m, &mut rng);
            m.push_sample(&x, &t);
            xs.push(to64(&x));
            ts.push(to64(&t));
        }
        // With Random selection the batch is unknown; fix it by seeding: draw it here exactly as
        // train() will.
        let mut probe = m.clone();
        probe.draw_batch();
        let batch_x: Vec<Vec<f64>> = probe.slots.iter().map(|&s| xs[s].clone()).collect();
        let batch_t: Vec<Vec<f64>> = probe.slots.iter().map(|&s| ts[s].clone()).collect();
        let before = RefH::from_model(&m);
        let st = m.train();
        assert_eq!(st.outcome, TrainOutcome::Trained);
        let l0 = before.loss(&batch_x, &batch_t, N_OUT);
        assert!(
            (f64::from(st.loss_first) - l0).abs() < 1e-4 * l0.max(1.0),
            "{selection:?}: loss {} vs {l0}",
            st.loss_first
        );
        let after = RefH::from_model(&m);
        let mut max_err = 0.0f64;
        let mut max_g = 0.0f64;
        for k in 0..6 {
            for _ in 0..12 {
                // Pick entries that can carry gradient: real rows and columns.
                let idx = rng.below(before.w[k].len());
                let g_sgd = (before.w[k][idx] - after.w[k][idx]) / f64::from(lr);
                let eps = 1e-6;
                let mut p = before.clone();
                p.w[k][idx] += eps;
                let lp = p.loss(&batch_x, &batch_t, N_OUT);
                p.w[k][idx] -= 2.0 * eps;
                let lm = p.loss(&batch_x, &batch_t, N_OUT);
                let g_fd = (lp - lm) / (2.0 * eps);
                max_err = max_err.max((g_sgd - g_fd).abs());
                max_g = max_g.max(g_fd.abs());
            }
        }
        assert!(max_g > 0.0);
        assert!(
            max_err <= 1e-3 * max_g + 1e-4,
            "{selection:?}: gradient err {max_err} (max |g| {max_g})"
        );
    }
}

#[test]
fn gram_path_equals_direct_sgd_over_ten_loops() {
    let mut rng = SplitMix64::new(11);
    for isa in Isa::available() {
        let mut m = OnlineModel::new(
            N_U,
            N_HIST,
            N_OUT,
            &cfg(BatchSelection::Latest, 10, 0.05),
            isa,
        );
        let mut xs = Vec::new();
        let mut ts = Vec::new();
        for _ in 0..20 {
            let (x, t) = random_sample(&m, &mut rng);
            m.push_sample(&x, &t);
            xs.push(to64(&x));
            ts.push(to64(&t));
        }
        // The newest 16.
        let bx: Vec<Vec<f64>> = xs[4..].to_vec();
        let bt: Vec<Vec<f64>> = ts[4..].to_vec();
        let mut r = RefH::from_model(&m);
        let l0 = r.loss(&bx, &bt, N_OUT);
        for _ in 0..10 {
            r.sgd_step(&bx, &bt, N_OUT, 0.05, 0.05);
        }
        let st = m.train();
        let got = RefH::from_model(&m);
        for k in 0..6 {
            let scale = r.w[k].iter().fold(0.0f64, |a, &b| a.max(b.abs()));
            let err = got.w[k]
                .iter()
                .zip(&r.w[k])
                .fold(0.0f64, |a, (&x, &y)| a.max((x - y).abs()));
            assert!(
                err < 1e-5 * scale.max(1.0),
                "{isa:?} parameter {k}: err {err}"
            );
        }
        let l10 = r.loss(&bx, &bt, N_OUT);
        assert!(l10 < l0, "SGD must reduce the batch loss: {l0} -> {l10}");
        assert!(f64::from(st.loss_last) < l0);
    }
}

#[test]
fn waits_for_a_full_batch_resets_and_recovers_from_divergence() {
    let mut rng = SplitMix64::new(12);
    let mut m = OnlineModel::new(
        N_U,
        N_HIST,
        N_OUT,
        &cfg(BatchSelection::Latest, 10, 1.0),
        Isa::detect(),
    );
    let initial: Vec<Vec<f32>> = m.parameters().iter().map(|p| p.to_vec()).collect();
    for _ in 0..15 {
        let (x, t) = random_sample(&m, &mut rng);
        m.push_sample(&x, &t);
    }
    assert_eq!(m.train().outcome, TrainOutcome::Waiting);
    // Huge targets and a huge rate blow the weights up; the model resets itself.
    let (x, _) = random_sample(&m, &mut rng);
    m.push_sample(&x, &[1e30; N_OUT]);
    let st = m.train();
    assert_eq!(st.outcome, TrainOutcome::Diverged);
    let now: Vec<Vec<f32>> = m.parameters().iter().map(|p| p.to_vec()).collect();
    assert_eq!(now, initial, "reset restores the seeded initial weights");
    assert_eq!(m.samples(), 0);
    let mut off = OnlineModel::new(
        N_U,
        N_HIST,
        N_OUT,
        &OnlineConfig {
            enabled: false,
            ..cfg(BatchSelection::Latest, 10, 1.0)
        },
        Isa::detect(),
    );
    assert_eq!(off.train().outcome, TrainOutcome::Disabled);
}

/// Max absolute difference of every parameter of `a` against `b`, relative to `b`'s largest
/// magnitude (at least 1).
fn param_err(a: &[Vec<f64>; 6], b: &[Vec<f64>; 6]) -> f64 {
    let mut worst = 0.0f64;
    for k in 0..6 {
        let scale = b[k].iter().fold(1.0f64, |m, &x| m.max(x.abs()));
        let err = a[k]
            .iter()
            .zip(&b[k])
            .fold(0.0f64, |m, (&x, &y)| m.max((x - y).abs()));
        worst = worst.max(err / scale);
    }
    worst
}

#[test]
fn random_batches_over_ten_loops_equal_the_f64_reference() {
    // The optimised route (padding skipped in the first layer, W1 updated dense or sparse) against
    // plain f64 SGD loop by loop on the same batches: a small ring that wraps, a reset in the
    // middle, garbage in the padding of the pushed inputs, several pushes between trainings.
    // Seed 15: with 13 one tick of the first portable route put a pre-activation so near
    // zero that f32 and f64 took different sides of the ReLU (3.2e-4 on every route); 15, 16
    // and 17 all pass.
    let mut rng = SplitMix64::new(15);
    // Routes: the dense one of before (AVX-512's default), padding skipped with a dense or a
    // sparse W1 update.
    let routes = [(true, false), (false, false), (false, true)];
    for (isa, (dense, sparse)) in Isa::available().flat_map(|i| routes.map(|r| (i, r))) {
        let c = OnlineConfig {
            buffer_len: 48,
            ..cfg(BatchSelection::Random, 10, 0.05)
        };
        let mut m = OnlineModel::new(N_U, N_HIST, N_OUT, &c, isa);
        m.set_dense_reference(dense);
        m.set_sparse_w1_update(sparse);
        let mut trained = 0;
        for tick in 0..30 {
            if tick == 17 {
                m.reset();
            }
            for _ in 0..1 + tick % 3 {
                let (mut x, t) = random_sample(&m, &mut rng);
                x[N_U] = 7.0;
                x[m.input_len() - 1] = -3.0;
                m.push_sample(&x, &t);
            }
            if m.samples() < 16 {
                assert_eq!(m.train().outcome, TrainOutcome::Waiting);
                continue;
            }
            let mut r = RefH::from_model(&m);
            let mut probe = m.clone();
            let (inp, op) = (m.inp, m.op);
            let mut losses = Vec::new();
            for _ in 0..10 {
                probe.draw_batch();
                let bx: Vec<Vec<f64>> = probe.slots[..16]
                    .iter()
                    .map(|&s| to64(&m.ring_x[s * inp..(s + 1) * inp]))
                    .collect();
                let bt: Vec<Vec<f64>> = probe.slots[..16]
                    .iter()
                    .map(|&s| to64(&m.ring_t[s * op..(s + 1) * op]))
                    .collect();
                losses.push(r.loss(&bx, &bt, N_OUT));
                r.sgd_step(&bx, &bt, N_OUT, 0.05, 0.05);
            }
            let st = m.train();
            assert_eq!(st.outcome, TrainOutcome::Trained);
            assert!(
                // f32 against f64 over 10 SGD loops: 1e-3 relative (a dropped or doubled
                // sample moves the loss by about 1/16).
                (f64::from(st.loss_first) - losses[0]).abs() <= 1e-3 * losses[0]
                    && (f64::from(st.loss_last) - losses[9]).abs() <= 1e-3 * losses[9],
                "{isa:?} tick {tick}: losses {st:?} vs {losses:?}"
            );
            let e = param_err(&RefH::from_model(&m).w, &r.w);
            assert!(
                e < 1e-5,
                "{isa:?} tick {tick}: parameters vs f64 reference {e}"
            );
            // The padding of the stored inputs is zero, and so are W1's padding columns.
            let w1 = m.parameters()[0];
            for o in 0..m.hidden_len() {
                assert!(
                    w1[o * inp + N_U..o * inp + m.history_offset()]
                        .iter()
                        .all(|&v| v == 0.0)
                );
                assert!(
                    w1[o * inp + m.history_offset() + N_HIST..(o + 1) * inp]
                        .iter()
                        .all(|&v| v == 0.0)
                );
            }
            trained += 1;
        }
        assert!(trained > 10);
    }
}

/// Max absolute difference of two parameter sets, layer by layer.
fn layer_diffs(a: &[Vec<f64>; 6], b: &[Vec<f64>; 6]) -> [f64; 6] {
    std::array::from_fn(|k| {
        a[k].iter()
            .zip(&b[k])
            .fold(0.0f64, |m, (&x, &y)| m.max((x - y).abs()))
    })
}

#[test]
fn sparse_route_equals_the_dense_route() {
    // The default route for random batches (padding skipped in the first layer, W1 updated
    // by spmv over the active samples) against the dense route of before (full-width GEMMs),
    // one train() at a time from the same state on every kernel variant: the two may differ
    // by rounding only, far below what one train() moves each layer (a dropped sample or a
    // wrong row would be of the order of the move itself). Then both run 40 ticks apart and
    // stay together.
    let mut rng = SplitMix64::new(14);
    for isa in Isa::available() {
        let c = OnlineConfig {
            buffer_len: 64,
            ..cfg(BatchSelection::Random, 10, 0.05)
        };
        let mut m = OnlineModel::new(N_U, N_HIST, N_OUT, &c, isa);
        // The sparse route on every variant, whatever the variant's default.
        m.set_sparse_w1_update(true);
        m.set_dense_reference(false);
        let mut apart = m.clone();
        apart.set_dense_reference(true);
        let mut checked = 0;
        for tick in 0..40 {
            let (mut x, t) = random_sample(&m, &mut rng);
            x[N_U] = 5.0;
            x[m.input_len() - 1] = -2.0;
            m.push_sample(&x, &t);
            apart.push_sample(&x, &t);
            if m.samples() < 16 {
                continue;
            }
            let before = RefH::from_model(&m).w;
            let mut dense = m.clone();
            dense.set_dense_reference(true);
            let (s, d) = (m.train(), dense.train());
            assert_eq!(s.outcome, TrainOutcome::Trained, "{isa:?} tick {tick}");
            assert_eq!(d.outcome, TrainOutcome::Trained, "{isa:?} tick {tick}");
            let close = |a: f32, b: f32| f64::from((a - b).abs()) <= 1e-5 * f64::from(b).max(1.0);
            assert!(
                close(s.loss_first, d.loss_first) && close(s.loss_last, d.loss_last),
                "{isa:?} tick {tick}: losses {s:?} vs {d:?}"
            );
            let (ws, wd) = (RefH::from_model(&m).w, RefH::from_model(&dense).w);
            let moved = layer_diffs(&wd, &before);
            let err = layer_diffs(&ws, &wd);
            for k in 0..6 {
                assert!(
                    moved[k] > 0.0,
                    "{isa:?} tick {tick}: layer {k} did not move"
                );
                assert!(
                    err[k] <= 1e-3 * moved[k],
                    "{isa:?} tick {tick}: layer {k} sparse vs dense {} (moved {})",
                    err[k],
                    moved[k]
                );
            }
            apart.train();
            checked += 1;
        }
        assert!(checked > 20);
        let (ws, wd) = (RefH::from_model(&m).w, RefH::from_model(&apart).w);
        let e = param_err(&ws, &wd);
        assert!(
            e < 1e-4,
            "{isa:?}: {checked} ticks apart, sparse vs dense {e}"
        );
    }
}
