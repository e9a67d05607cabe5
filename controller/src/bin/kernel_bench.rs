//! Throughput of the kernels on the shapes one NMPC tick uses, one JSON line per shape and
//! variant: `cargo run --release -p controller --bin kernel-bench`.
//!
//! Each line: `kernel`, `shape`, `simd`, `ns` (median of 201 runs of a batch of calls),
//! `gflops` (dense FLOPs per second). Weights and operands stay in cache between calls, as
//! they do in the tick. The first line of each variant is `fma_peak`: independent FMAs on
//! register accumulators, the single-core limit the other lines compare with (the portable one
//! is not fused and is no limit). The second is `online_train`: one `OnlineModel::train` at
//! h = 20, N = 10 with the variant's default route, its dense-equivalent GFLOP/s.

use std::time::Instant;

use controller::align::AlignedBuf;
use controller::kernels::{self, ActiveSet, Isa, Lhs};
use controller::rng::SplitMix64;

fn rand_buf(rng: &mut SplitMix64, n: usize) -> AlignedBuf {
    let mut b = AlignedBuf::zeros(n);
    for v in b.iter_mut() {
        *v = rng.symmetric(1.0);
    }
    b
}

/// Median nanoseconds per call of `f`.
fn time(mut f: impl FnMut()) -> f64 {
    let reps = 50;
    for _ in 0..reps {
        f();
    }
    let mut t: Vec<f64> = (0..201)
        .map(|_| {
            let s = Instant::now();
            for _ in 0..reps {
                f();
            }
            s.elapsed().as_secs_f64() * 1e9 / f64::from(reps)
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[100]
}

fn line(kernel: &str, shape: &str, isa: Isa, ns: f64, flop: f64) {
    println!(
        "{{\"kernel\":\"{kernel}\",\"shape\":\"{shape}\",\"simd\":\"{:?}\",\"ns\":{ns:.1},\"gflops\":{:.1}}}",
        isa.kind(),
        flop / ns
    );
}

/// The `fma_peak` line of `isa` ([`kernels::fma_peak`]: best of 20 runs).
fn peak_line(isa: Isa) {
    let accumulators = match isa.kind() {
        kernels::IsaKind::Avx512 => 24,
        kernels::IsaKind::Avx2 => 12,
        kernels::IsaKind::Portable => 8,
    };
    let gf = kernels::measure_peak_gflops(isa, 200_000, 20);
    println!(
        "{{\"kernel\":\"fma_peak\",\"shape\":\"{accumulators} accumulators\",\"simd\":\"{:?}\",\"gflops\":{gf:.1}}}",
        isa.kind()
    );
}

/// One `OnlineModel::train` (10 loops, batch 16, random batches from a full 1024 ring) at
/// h = 20, N = 10: median of 400 calls, a new sample pushed before each.
fn online_train(isa: Isa, rng: &mut SplitMix64) {
    use controller::config::OnlineConfig;
    use controller::online::OnlineModel;
    let cfg = OnlineConfig::with_learning_rate(1e-3);
    let mut m = OnlineModel::new(40, 260, 30, &cfg, isa);
    let mut x = vec![0.0f32; m.input_len()];
    let t: Vec<f32> = (0..30).map(|_| rng.symmetric(0.01)).collect();
    let push = |m: &mut OnlineModel, rng: &mut SplitMix64, x: &mut Vec<f32>| {
        for v in &mut x[..40] {
            *v = rng.next_f32();
        }
        let off = m.history_offset();
        for v in &mut x[off..off + 260] {
            *v = rng.next_f32();
        }
        m.push_sample(x, &t);
    };
    for _ in 0..1024 {
        push(&mut m, rng, &mut x);
    }
    let mut ns: Vec<f64> = (0..400)
        .map(|_| {
            push(&mut m, rng, &mut x);
            let s = Instant::now();
            m.train();
            s.elapsed().as_secs_f64() * 1e9
        })
        .collect();
    ns.sort_by(f64::total_cmp);
    // Dense-equivalent FLOPs, as `nmpc-bench` counts them (multiply and add separately; the
    // input padding and the zeros the sparse W1 update skips not counted as saved): per loop
    // layers 2 and 3 forward, backward and update, and the first layer forward and update.
    let (hid, inp, no, b) = (64.0, 300.0, 30.0, 16.0);
    let per_loop = 6.0 * hid * hid * b + 6.0 * no * hid * b + 4.0 * hid * inp * b;
    line(
        "online_train",
        "h20 N10 hid64 B16 L10 random",
        isa,
        ns[200],
        10.0 * per_loop,
    );
}

fn main() {
    let mut rng = SplitMix64::new(1);
    // (m, n, k, L transposed?, what)
    let shapes = [
        (1, 512, 128, false, "lstm recurrence h W_hh^T"),
        (1, 128, 40, false, "G layer 1 on U"),
        (64, 16, 64, false, "H train W2 A1 (feature-major)"),
        (64, 16, 64, true, "H train W2^T D2"),
        (64, 64, 16, false, "H train dW2 = D2 A1^T"),
        (64, 16, 320, false, "H train W1 X (once per tick)"),
        (16, 64, 64, false, "sample-major A1 W2^T (alternative)"),
    ];
    for isa in Isa::available() {
        peak_line(isa);
        online_train(isa, &mut rng);
        for &(m, n, k, trans, what) in &shapes {
            let l = rand_buf(&mut rng, m * k);
            let r = rand_buf(&mut rng, k * n);
            let mut c = AlignedBuf::zeros(m * n);
            let lhs = if trans {
                Lhs::transposed(&l, m)
            } else {
                Lhs::rows(&l, k)
            };
            let ns = time(|| kernels::gemm(isa, m, n, k, 1e-3, lhs, &r, n, &mut c, n));
            line(
                "gemm",
                &format!("{m}x{n}x{k} {what}"),
                isa,
                ns,
                2.0 * (m * n * k) as f64,
            );
        }
        for &(rows, n, what) in &[
            (128usize, 128usize, "G layer 2"),
            (64, 64, "H layer 2"),
            (128, 32, "G layer 3"),
        ] {
            let z = rand_buf(&mut rng, rows);
            let r = rand_buf(&mut rng, rows * n);
            let mut set = ActiveSet::new(rows);
            kernels::relu_compact(isa, &z, &mut set);
            let mut y = AlignedBuf::zeros(n);
            let nnz = set.len();
            let ns = time(|| kernels::spmv(isa, &set, set.values(), &r, n, n, &mut y));
            line(
                "spmv",
                &format!("{nnz}/{rows}x{n} {what}"),
                isa,
                ns,
                2.0 * (nnz * n) as f64,
            );
            let ns = time(|| kernels::relu_compact(isa, &z, &mut set));
            line("relu_compact", &format!("{rows}"), isa, ns, rows as f64);
        }
        let jp = 128;
        let gates = rand_buf(&mut rng, 4 * jp);
        let mut c = rand_buf(&mut rng, jp);
        let mut h = AlignedBuf::zeros(jp);
        let ns = time(|| kernels::lstm_cell(isa, &gates, &mut c, &mut h));
        line("lstm_cell", "128 units", isa, ns, 0.0);
        let src = rand_buf(&mut rng, 64 * 16);
        let mut dst = AlignedBuf::zeros(16 * 64);
        let ns = time(|| kernels::transpose(isa, &src, 16, 64, 16, &mut dst, 64));
        line("transpose", "64x16", isa, ns, 0.0);
    }
}
