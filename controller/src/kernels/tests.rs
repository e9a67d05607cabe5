//! Every kernel variant against a plain f64 reference, on shapes that exercise all tile tails.

use super::*;
use crate::rng::SplitMix64;

fn rand_vec(rng: &mut SplitMix64, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.symmetric(1.0)).collect()
}

fn close(a: f32, b: f64, tol: f64) -> bool {
    (f64::from(a) - b).abs() <= tol * (1.0 + b.abs())
}

#[test]
fn gemm_matches_reference_on_all_variants_and_tails() {
    let mut rng = SplitMix64::new(1);
    let shapes = [
        (1, 16, 1),
        (1, 512, 128),
        (1, 48, 40),
        (3, 16, 7),
        (4, 64, 13),
        (5, 80, 9),
        (9, 16, 33),
        (16, 16, 300),
        (20, 512, 16),
        (64, 16, 64),
        (17, 144, 5),
    ];
    for &(m, n, k) in &shapes {
        // Row-major L (m x k) and, separately, L given as the transpose of a k x m matrix.
        let l = rand_vec(&mut rng, m * k);
        let lt: Vec<f32> = (0..k * m).map(|idx| l[(idx % m) * k + idx / m]).collect();
        let ldr = n + 16;
        let r = rand_vec(&mut rng, k * ldr);
        let c0 = rand_vec(&mut rng, m * n);
        let alpha = -0.75_f32;
        let mut want = vec![0.0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k)
                    .map(|kk| f64::from(l[i * k + kk]) * f64::from(r[kk * ldr + j]))
                    .sum();
                want[i * n + j] = f64::from(c0[i * n + j]) + f64::from(alpha) * s;
            }
        }
        for isa in Isa::available() {
            for (lhs, name) in [
                (Lhs::rows(&l, k), "rows"),
                (Lhs::transposed(&lt, m), "transposed"),
            ] {
                let mut c = c0.clone();
                gemm(isa, m, n, k, alpha, lhs, &r, ldr, &mut c, n);
                for (idx, (&got, &w)) in c.iter().zip(&want).enumerate() {
                    assert!(
                        close(got, w, 1e-5),
                        "{isa:?} {name} {m}x{n}x{k} [{idx}]: {got} vs {w}"
                    );
                }
            }
        }
    }
}

#[test]
fn spmv_matches_dense_product_over_active_units() {
    let mut rng = SplitMix64::new(2);
    for &(rows, n) in &[
        (128usize, 128usize),
        (64, 32),
        (40, 48),
        (128, 512),
        (7, 16),
    ] {
        let z: Vec<f32> = rand_vec(&mut rng, rows);
        let ldr = n;
        let r = rand_vec(&mut rng, rows * ldr);
        let y0 = rand_vec(&mut rng, n);
        let want: Vec<f64> = (0..n)
            .map(|j| {
                f64::from(y0[j])
                    + (0..rows)
                        .map(|i| f64::from(z[i].max(0.0)) * f64::from(r[i * ldr + j]))
                        .sum::<f64>()
            })
            .collect();
        for isa in Isa::available() {
            let mut set = ActiveSet::new(rows);
            relu_compact(isa, &z, &mut set);
            let want_idx: Vec<u32> = (0..rows as u32).filter(|&i| z[i as usize] > 0.0).collect();
            assert_eq!(set.indices(), want_idx.as_slice(), "{isa:?}");
            assert!(
                set.values()
                    .iter()
                    .zip(set.indices())
                    .all(|(&v, &i)| v == z[i as usize])
            );
            let mut y = y0.clone();
            spmv(isa, &set, set.values(), &r, ldr, n, &mut y);
            for (j, (&got, &w)) in y.iter().zip(&want).enumerate() {
                assert!(
                    close(got, w, 1e-5),
                    "{isa:?} {rows}x{n} [{j}]: {got} vs {w}"
                );
            }
            // The scaled form: y0 + alpha * (the same sum).
            let alpha = -0.37f32;
            let mut y = y0.clone();
            spmv_scaled(isa, &set, set.values(), &r, ldr, n, alpha, &mut y);
            for (j, (&got, &w)) in y.iter().zip(&want).enumerate() {
                let w = f64::from(y0[j]) + f64::from(alpha) * (w - f64::from(y0[j]));
                assert!(
                    close(got, w, 1e-5),
                    "{isa:?} {rows}x{n} scaled [{j}]: {got} vs {w}"
                );
            }
        }
    }
}

#[test]
fn relu_compact_keeps_nan() {
    for isa in Isa::available() {
        // 21 units: one full AVX-512 block and a scalar tail.
        let mut z = [-1.0f32; 21];
        z[0] = 1.0;
        z[2] = f32::NAN;
        z[4] = 2.0;
        z[17] = 3.0;
        z[20] = f32::NAN;
        let mut set = ActiveSet::new(21);
        relu_compact(isa, &z, &mut set);
        assert_eq!(set.indices(), &[0, 2, 4, 17, 20]);
        assert!(set.values()[1].is_nan() && set.values()[4].is_nan());
        assert_eq!(set.bound(), 21);
        let mut g = [0.0f32; 5];
        set.gather(&[10.0f32; 21].map(|v| v + 1.0), &mut g);
        assert_eq!(g, [11.0; 5]);
        let mut z2 = z;
        relu(isa, &mut z2);
        assert_eq!(z2[1], 0.0);
        assert!(z2[2].is_nan());
    }
}

#[test]
fn dot_rows_matches_reference() {
    let mut rng = SplitMix64::new(3);
    for &(m, k, lda) in &[
        (64usize, 48usize, 320usize),
        (64, 272, 320),
        (32, 64, 64),
        (7, 16, 16),
        (1, 32, 32),
    ] {
        let a = rand_vec(&mut rng, m * lda);
        let x = rand_vec(&mut rng, k);
        let y0 = rand_vec(&mut rng, m);
        for isa in Isa::available() {
            let mut y = y0.clone();
            dot_rows(isa, m, k, &a, lda, &x, &mut y);
            for o in 0..m {
                let w = f64::from(y0[o])
                    + (0..k)
                        .map(|c| f64::from(a[o * lda + c]) * f64::from(x[c]))
                        .sum::<f64>();
                assert!(
                    close(y[o], w, 1e-5),
                    "{isa:?} {m}x{k} [{o}]: {} vs {w}",
                    y[o]
                );
            }
        }
    }
}

#[test]
fn activations_match_libm() {
    let mut worst = [0.0f64; 3];
    let mut x = -30.0f32;
    while x < 30.0 {
        let e = f64::from(x).exp();
        worst[0] = worst[0].max(((f64::from(scalar::exp(x)) - e) / e).abs());
        let s = 1.0 / (1.0 + (-f64::from(x)).exp());
        worst[1] = worst[1].max((f64::from(scalar::sigmoid(x)) - s).abs());
        worst[2] = worst[2].max((f64::from(scalar::tanh(x)) - f64::from(x).tanh()).abs());
        x += 0.001_3;
    }
    assert!(worst[0] < 3e-7, "exp rel err {}", worst[0]);
    assert!(worst[1] < 2e-7, "sigmoid abs err {}", worst[1]);
    assert!(worst[2] < 3e-7, "tanh abs err {}", worst[2]);
    assert!(scalar::exp(f32::NAN).is_nan());
    assert!(scalar::sigmoid(-200.0) < 1e-37 && scalar::sigmoid(-200.0) >= 0.0);
    assert!(
        scalar::sigmoid(200.0) == 1.0 && scalar::tanh(200.0) == 1.0 && scalar::tanh(-200.0) == -1.0
    );
}

#[test]
fn lstm_cell_variants_agree_with_scalar_formula() {
    let mut rng = SplitMix64::new(4);
    let jp = 144;
    let gates: Vec<f32> = (0..4 * jp).map(|_| rng.symmetric(6.0)).collect();
    let c0 = rand_vec(&mut rng, jp);
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    for isa in Isa::available() {
        let mut c = c0.clone();
        let mut h = vec![0.0f32; jp];
        lstm_cell(isa, &gates, &mut c, &mut h);
        for u in 0..jp {
            let g = |q: usize| f64::from(gates[q * jp + u]);
            let cn = sig(g(1)) * f64::from(c0[u]) + sig(g(0)) * g(2).tanh();
            let hn = sig(g(3)) * cn.tanh();
            assert!((f64::from(c[u]) - cn).abs() < 1e-6, "{isa:?} c[{u}]");
            assert!((f64::from(h[u]) - hn).abs() < 1e-6, "{isa:?} h[{u}]");
        }
    }
}

#[test]
fn detect_returns_an_available_variant() {
    let d = Isa::detect();
    assert_eq!(Isa::new(d.kind()), Some(d));
    assert!(Isa::available().any(|i| i.kind() == IsaKind::Portable));
}

#[test]
fn elementwise_kernels_and_transpose() {
    let mut rng = SplitMix64::new(8);
    for isa in Isa::available() {
        // transpose, with strides larger than the extents
        let (rows, cols, ls, ld) = (48usize, 32usize, 40usize, 64usize);
        let src = rand_vec(&mut rng, rows * ls);
        let mut dst = vec![f32::NAN; cols * ld];
        transpose(isa, &src, ls, rows, cols, &mut dst, ld);
        for r in 0..rows {
            for c in 0..cols {
                assert_eq!(dst[c * ld + r], src[r * ls + c], "{isa:?} ({r}, {c})");
            }
        }
        // row sums
        let a = rand_vec(&mut rng, 5 * 48);
        let mut out = [0.0f32; 5];
        row_sums(isa, &a, 48, 32, &mut out);
        for i in 0..5 {
            let w: f64 = a[i * 48..i * 48 + 32].iter().map(|&x| f64::from(x)).sum();
            assert!(close(out[i], w, 1e-5), "{isa:?} row {i}");
        }
        // masked error
        let z = rand_vec(&mut rng, 32);
        let t = rand_vec(&mut rng, 32);
        let mask: Vec<f32> = (0..32)
            .map(|i| if i % 16 < 10 { 1.0 } else { 0.0 })
            .collect();
        let mut d = vec![0.0f32; 32];
        let loss = masked_error(isa, &z, &t, &mask, 0.5, &mut d);
        let mut want = 0.0f64;
        for i in 0..32 {
            let e = f64::from(z[i] - t[i]) * f64::from(mask[i]);
            want += e * e;
            assert!(close(d[i], 0.5 * e, 1e-6));
        }
        assert!(close(loss, want, 1e-5), "{isa:?} loss {loss} vs {want}");
        // relu mask keeps NaN pre-activations and zeroes inactive units
        let mut g = [1.0f32, 2.0, 3.0, 4.0];
        relu_mask(isa, &mut g, &[1.0, -1.0, f32::NAN, 0.0]);
        assert_eq!(g, [1.0, 0.0, 3.0, 0.0]);
    }
}

#[test]
fn transpose_at_the_online_shapes_on_all_variants() {
    // The gather of the online trainer: 16 x 320 sample-major into 320 x 16 and back, and a
    // block count that is odd in 8 x 8 blocks (AVX2) and in 16 x 16 blocks (AVX-512).
    let mut rng = SplitMix64::new(21);
    for &(rows, cols, ls, ld) in &[
        (16usize, 320usize, 320usize, 16usize),
        (320, 16, 16, 320),
        (48, 80, 96, 64),
    ] {
        let src = rand_vec(&mut rng, rows * ls);
        for isa in Isa::available() {
            let mut dst = vec![f32::NAN; cols * ld];
            transpose(isa, &src, ls, rows, cols, &mut dst, ld);
            for c in 0..cols {
                for r in 0..rows {
                    assert_eq!(dst[c * ld + r], src[r * ls + c], "{isa:?} ({r}, {c})");
                }
                // Past the extent the destination is untouched.
                assert!(dst[c * ld + rows..(c + 1) * ld].iter().all(|v| v.is_nan()));
            }
        }
    }
}

#[test]
fn fma_peak_computes_its_recurrence() {
    // Accumulator i starts at i * 1e-3 and takes v = v * a + b; every lane of a vector holds
    // the same value, so the checksum is lanes * sum_i v_i.
    let iters = 1000;
    for isa in Isa::available() {
        let (flops, sum) = fma_peak(isa, iters);
        let (acc, lanes) = match isa.kind() {
            IsaKind::Avx512 => (24usize, 16usize),
            IsaKind::Avx2 => (12, 8),
            IsaKind::Portable => (8, 8),
        };
        assert_eq!(flops, 2.0 * (iters * acc * lanes) as f64, "{isa:?}");
        let (a, b) = (f64::from(0.999_9f32), f64::from(1e-4f32));
        let want: f64 = (0..acc)
            .map(|i| {
                let mut v = f64::from(i as f32 * 1e-3);
                for _ in 0..iters {
                    v = v * a + b;
                }
                v
            })
            .sum::<f64>()
            * lanes as f64;
        assert!(close(sum, want, 1e-4), "{isa:?}: {sum} vs {want}");
        assert!(measure_peak_gflops(isa, 1000, 2) > 0.0);
    }
}
