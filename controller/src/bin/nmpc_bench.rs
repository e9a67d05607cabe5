//! Per-phase timing of one NMPC tick for the four configurations of the paper's table
//! "Computational Duration", one thread, fixed random weights.
//!
//! ```text
//! cargo run --release -p controller --bin nmpc-bench -- --json [--ticks 1000] [--warmup 200]
//!     [--simd auto|avx512|avx2|portable] [--study warm-start] [--only h,j,N] [--baseline]
//!     [--sparse-w1 on|off]
//! ```
//!
//! Default output: one JSON line per configuration with the keys of the issue (`h, j, N,
//! predict_ms_median, predict_ms_p99, online_ms_median, ..., tick_ms_p99`) plus the
//! dense-equivalent FLOP count of each phase (multiply and add counted separately; work the
//! kernels skip, such as the zeros of the sparse `W1` update, still counts), the GFLOP/s at
//! the median, and `peak_gflops`, the single-core FMA peak of the kernel variant in use
//! measured in the same run ([`controller::kernels::fma_peak`]). Phases: `predict`
//! = [`Nmpc::prepare`] (new cell, LSTM over h cells, history terms of G and H, the residual
//! sample's G forward); `nmpc` = [`Nmpc::solve`] (30 GD iterations, gear costs, command);
//! `online` = [`Nmpc::learn`] (10 SGD loops, batch 16, the configured batch selection: random
//! by default); `tick` = all three.
//!
//! `--baseline` turns the online model's first-layer savings on in the measured controller
//! (off by default) and runs a second controller beside it, fed the same inputs, the two
//! alternating tick by tick, whose online model takes the default dense route
//! (`OnlineModel::set_dense_reference`), and adds its `dense_online_ms_*`, `dense_tick_ms_*`
//! and the median ratios `online_speedup`, `tick_speedup` to the line. `--sparse-w1 on|off`
//! overrides the kernel variant's default `W1` update route (`OnlineModel`'s module docs).
//!
//! `--study warm-start` instead compares cold and warm starts on identical problems: the
//! random h=20 j=128 N=10 model on a synthetic trajectory, and the synthetic flow model
//! (`controller::model::synthetic`) in closed loop with the machine it describes.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use controller::config::{BatchSelection, ControllerConfig, SimdChoice};
use controller::model::{ModelMeta, SsmpWeights};
use controller::nmpc::{Nmpc, Reference, TickInput};
use controller::rng::SplitMix64;

const CONFIGS: [(usize, usize, usize); 4] =
    [(20, 128, 10), (20, 64, 10), (10, 128, 5), (10, 64, 5)];

struct Args {
    json: bool,
    ticks: usize,
    warmup: usize,
    simd: SimdChoice,
    study: Option<String>,
    only: Option<(usize, usize, usize)>,
    baseline: bool,
    sparse_w1: Option<bool>,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        json: false,
        ticks: 1000,
        warmup: 200,
        simd: SimdChoice::Auto,
        study: None,
        only: None,
        baseline: false,
        sparse_w1: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--json" => a.json = true,
            "--baseline" => a.baseline = true,
            "--sparse-w1" => {
                a.sparse_w1 = match it.next().context("--sparse-w1 needs on|off")?.as_str() {
                    "on" => Some(true),
                    "off" => Some(false),
                    other => bail!("unknown --sparse-w1 {other}"),
                }
            }
            "--ticks" => a.ticks = it.next().context("--ticks needs a value")?.parse()?,
            "--warmup" => a.warmup = it.next().context("--warmup needs a value")?.parse()?,
            "--simd" => {
                a.simd = match it.next().context("--simd needs a value")?.as_str() {
                    "auto" => SimdChoice::Auto,
                    "avx512" => SimdChoice::Avx512,
                    "avx2" => SimdChoice::Avx2,
                    "portable" => SimdChoice::Portable,
                    other => bail!("unknown --simd {other}"),
                }
            }
            "--study" => a.study = Some(it.next().context("--study needs a value")?),
            "--only" => {
                let v: Vec<usize> = it
                    .next()
                    .context("--only needs h,j,N")?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?;
                let [h, j, n] = v[..] else {
                    bail!("--only needs h,j,N")
                };
                a.only = Some((h, j, n));
            }
            other => bail!("unknown argument {other}"),
        }
    }
    if a.ticks == 0 {
        bail!("--ticks must be positive");
    }
    Ok(a)
}

/// Dense-equivalent FLOPs (multiply and add counted separately) of the three phases.
fn flops(h: usize, j: usize, n: usize, cfg: &ControllerConfig) -> (f64, f64, f64) {
    let (h, j, n) = (h as f64, j as f64, n as f64);
    let hid = cfg.online.hidden as f64;
    let b = cfg.online.batch as f64;
    let loops = f64::from(cfg.online.loops_per_tick);
    let iters = f64::from(cfg.nmpc.max_iterations);
    let (nu, no, nh) = (4.0 * n, 3.0 * n, 13.0 * h);
    let g_fwd = 2.0 * (j * nu + j * j + no * j);
    let h_fwd = 2.0 * (hid * nu + hid * hid + no * hid);
    let predict =
        2.0 * 4.0 * j * j * (h - 1.0) + 2.0 * 4.0 * j * 13.0 + 2.0 * j * j + g_fwd + 2.0 * hid * nh;
    // Forward and backward of G and H per iteration, the final forward, two gear evaluations.
    let nmpc = iters * 2.0 * (g_fwd + h_fwd) + 3.0 * (g_fwd + h_fwd);
    let inp = nu + nh;
    let upper = 3.0 * 2.0 * hid * hid * b + 3.0 * 2.0 * no * hid * b;
    let online = match cfg.online.batch_selection {
        // Gram matrix, first layer once, Z1 through the Gram matrix per loop, W1 update once.
        BatchSelection::Latest => {
            2.0 * b * b * inp + 2.0 * 2.0 * hid * inp * b + loops * (upper + 2.0 * hid * b * b)
        }
        // A new batch per loop: first layer and its update every loop.
        BatchSelection::Random => loops * (upper + 2.0 * 2.0 * hid * inp * b),
    };
    (predict, online, nmpc)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let idx = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[idx]
}

fn setup(
    h: usize,
    j: usize,
    n: usize,
    simd: SimdChoice,
) -> Result<(ControllerConfig, SsmpWeights)> {
    let mut cfg = ControllerConfig::for_dims(h, n, j);
    cfg.simd = simd;
    cfg.nmpc.max_iterations = 30;
    cfg.nmpc.tolerance = 0.0;
    cfg.online.loops_per_tick = 10;
    cfg.online.batch = 16;
    let w = SsmpWeights::random(ModelMeta::new(h, n, j, cfg.period_ms), 2024);
    Ok((cfg, w))
}

/// A smooth synthetic excursion of the three joints, the same for every run.
fn measurement(k: usize, rng: &mut SplitMix64) -> ([f32; 9], [f32; 4]) {
    let t = k as f32 * 0.02;
    let mut x = [0.0f32; 9];
    for q in 0..3 {
        let w = 0.7 + 0.3 * q as f32;
        x[q] = 0.5 * (w * t).sin();
        x[3 + q] = 0.5 * w * (w * t).cos();
        x[6 + q] = -0.5 * w * w * (w * t).sin();
    }
    let u = [
        rng.symmetric(0.8),
        rng.symmetric(0.8),
        rng.symmetric(0.8),
        1450.0,
    ];
    (x, u)
}

/// Sorted per-phase times of one controller: predict, nmpc, online, tick (ms).
type PhaseTimes = [Vec<f64>; 4];

fn bench(h: usize, j: usize, n: usize, args: &Args, peak: f64) -> Result<String> {
    let (cfg, w) = setup(h, j, n, args.simd)?;
    // Controller 0 as configured; with --baseline, controller 1 takes the online model's
    // dense reference route, fed the same inputs, the two alternating tick by tick.
    let mut ctl = vec![Nmpc::new(&cfg, &w)?];
    if let Some(on) = args.sparse_w1 {
        ctl[0].set_online_sparse_w1_update(on);
        // AVX-512 defaults to the whole dense route; the sparse update needs it off.
        if on {
            ctl[0].set_online_dense_reference(false);
        }
    }
    if args.baseline {
        // The route under test: the padding skip (and the sparse W1 update where the variant
        // takes it), off by default (controller::online module docs).
        ctl[0].set_online_dense_reference(false);
        let mut b = Nmpc::new(&cfg, &w)?;
        b.set_online_dense_reference(true);
        ctl.push(b);
    }
    let r_pos: Vec<f32> = (0..3 * n).map(|i| [0.6, 0.4, -0.3][i % 3]).collect();
    let r_vel = vec![0.0f32; 3 * n];
    let mut rng = SplitMix64::new(7);
    let total = args.warmup + args.ticks;
    let mut times: Vec<PhaseTimes> = ctl
        .iter()
        .map(|_| std::array::from_fn(|_| Vec::with_capacity(total)))
        .collect();
    let mut iterations = vec![0u64; ctl.len()];
    let mut trained = vec![0u64; ctl.len()];
    let mut last = vec![None; ctl.len()];
    for k in 0..total {
        let (state, applied) = measurement(k, &mut rng);
        let input = TickInput {
            now_ns: k as u64 * 20_000_000,
            state,
            applied,
            reference: Reference {
                position_rad: &r_pos,
                velocity_rad_s: &r_vel,
            },
        };
        // Alternate which controller goes first so neither always runs on a warm cache.
        for q in 0..ctl.len() {
            let i = (q + k) % ctl.len();
            let c = &mut ctl[i];
            let t0 = Instant::now();
            let ready = c.prepare(&input).is_ok();
            let t1 = Instant::now();
            if !ready {
                continue;
            }
            let sol = *c.solve()?;
            let t2 = Instant::now();
            let st = c.learn();
            let t3 = Instant::now();
            if k >= args.warmup {
                let d = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
                let t = &mut times[i];
                t[0].push(d(t0, t1));
                t[1].push(d(t1, t2));
                t[2].push(d(t2, t3));
                t[3].push(d(t0, t3));
                iterations[i] += u64::from(sol.status.iterations);
                trained[i] += u64::from(st.outcome == controller::online::TrainOutcome::Trained);
                last[i] = Some(sol);
            }
        }
    }
    if trained.iter().any(|&t| t != args.ticks as u64) {
        bail!(
            "online model trained on {trained:?} of {} ticks (warm-up too short?)",
            args.ticks
        );
    }
    let stats: Vec<Vec<(f64, f64)>> = times
        .iter_mut()
        .map(|t| {
            t.iter_mut()
                .map(|v| {
                    v.sort_by(f64::total_cmp);
                    (percentile(v, 0.5), percentile(v, 0.99))
                })
                .collect()
        })
        .collect();
    let (fp, fo, fn_) = flops(h, j, n, &cfg);
    let gf = |f: f64, ms: f64| f / (ms * 1e-3) / 1e9;
    let sol = last[0].context("no solution")?;
    let s = &stats[0];
    let baseline = stats.get(1).map_or_else(String::new, |b| {
        format!(
            concat!(
                ",\"dense_online_ms_median\":{:.4},\"dense_online_ms_p99\":{:.4},",
                "\"dense_tick_ms_median\":{:.4},\"dense_tick_ms_p99\":{:.4},",
                "\"online_speedup\":{:.3},\"tick_speedup\":{:.3}"
            ),
            b[2].0,
            b[2].1,
            b[3].0,
            b[3].1,
            b[2].0 / s[2].0,
            b[3].0 / s[3].0,
        )
    });
    Ok(format!(
        concat!(
            "{{\"h\":{},\"j\":{},\"N\":{},",
            "\"predict_ms_median\":{:.4},\"predict_ms_p99\":{:.4},",
            "\"online_ms_median\":{:.4},\"online_ms_p99\":{:.4},",
            "\"nmpc_ms_median\":{:.4},\"nmpc_ms_p99\":{:.4},",
            "\"tick_ms_median\":{:.4},\"tick_ms_p99\":{:.4},",
            "\"predict_mflop\":{:.3},\"online_mflop\":{:.3},\"nmpc_mflop\":{:.3},",
            "\"predict_gflops\":{:.1},\"online_gflops\":{:.1},\"nmpc_gflops\":{:.1},",
            "\"peak_gflops\":{:.1},",
            "\"gd_iterations_mean\":{:.1},\"ticks\":{},\"simd\":\"{:?}\",\"final_cost\":{:.4}{}}}"
        ),
        h,
        j,
        n,
        s[0].0,
        s[0].1,
        s[2].0,
        s[2].1,
        s[1].0,
        s[1].1,
        s[3].0,
        s[3].1,
        fp / 1e6,
        fo / 1e6,
        fn_ / 1e6,
        gf(fp, s[0].0),
        gf(fo, s[2].0),
        gf(fn_, s[1].0),
        peak,
        iterations[0] as f64 / args.ticks as f64,
        args.ticks,
        ctl[0].isa().kind(),
        sol.status.final_cost,
        baseline,
    ))
}

/// Cold versus warm start on identical problems: one controller per (start, iteration
/// budget), all fed the same measurements and references; the measured machine follows the
/// commands of the cold 30-iteration controller (`plant`), or a fixed synthetic trajectory
/// when there is no plant. Reports the mean cost reached after k = 1, 2, 5, 10, 20, 30
/// iterations and how many iterations the warm start needs to match the cold 30-iteration
/// cost (the smallest k of that list, over the ticks where one does).
fn warm_start_study(
    label: &str,
    cfg: &ControllerConfig,
    w: &SsmpWeights,
    plant: bool,
    ticks: usize,
) -> Result<String> {
    let ks = [1u32, 2, 5, 10, 20, 30];
    let n = cfg.model.horizon;
    let mut ctrls: Vec<(usize, usize, Nmpc)> = Vec::new();
    for (wi, warm) in [false, true].into_iter().enumerate() {
        for (ki, &k) in ks.iter().enumerate() {
            let mut c = cfg.clone();
            c.nmpc.warm_start = warm;
            c.nmpc.max_iterations = k;
            ctrls.push((wi, ki, Nmpc::new(&c, w)?));
        }
    }
    let targets = [[0.3f32, 0.2, -0.4], [-0.2, 0.5, -0.1], [0.1, -0.1, -0.6]];
    let step = [0.01f32, 0.01, -0.01];
    let mut rng = SplitMix64::new(7);
    let mut q = [0.0f32; 3];
    let mut qd = [0.0f32; 3];
    let mut applied = [0.0f32, 0.0, 0.0, cfg.gears.rpm[0]];
    let (mut cost, mut reach, mut reached, mut measured) =
        ([[0.0f64; 6]; 2], 0.0f64, 0usize, 0usize);
    let warmup = 50;
    for k in 0..warmup + ticks {
        let target = targets[(k / 75) % targets.len()];
        let r_pos: Vec<f32> = (0..3 * n).map(|i| target[i % 3]).collect();
        let r_vel = vec![0.0f32; 3 * n];
        let state = if plant {
            [q[0], q[1], q[2], qd[0], qd[1], qd[2], 0.0, 0.0, 0.0]
        } else {
            let (x, u) = measurement(k, &mut rng);
            applied = u;
            x
        };
        let input = TickInput {
            now_ns: k as u64 * 20_000_000,
            state,
            applied,
            reference: Reference {
                position_rad: &r_pos,
                velocity_rad_s: &r_vel,
            },
        };
        let mut row = [[f64::NAN; 6]; 2];
        let mut master = None;
        for (wi, ki, c) in &mut ctrls {
            if let Ok(sol) = c.step(&input) {
                row[*wi][*ki] = f64::from(sol.status.final_cost);
                if *wi == 0 && *ki == 5 {
                    master = Some(sol.command);
                }
            }
            c.learn();
        }
        if plant {
            // The machine: joint k moves by step_k * (relu(u + w) - relu(w - u)) per period.
            let cmd = master.map_or([0.0, 0.0, 0.0, cfg.gears.rpm[0]], |c| {
                [c.valves[0], c.valves[1], c.valves[2], c.engine_rpm]
            });
            let w_n = (cmd[3] - 1000.0) / 900.0;
            for j in 0..3 {
                let u = cmd[j];
                let dq = step[j] * ((u + w_n).max(0.0) - (w_n - u).max(0.0));
                q[j] += dq;
                qd[j] = dq / 0.02;
            }
            applied = cmd;
        }
        if k < warmup || row[0][5].is_nan() {
            continue;
        }
        measured += 1;
        for wi in 0..2 {
            for ki in 0..6 {
                cost[wi][ki] += row[wi][ki];
            }
        }
        if let Some(ki) = (0..6).find(|&ki| row[1][ki] <= row[0][5]) {
            reach += f64::from(ks[ki]);
            reached += 1;
        }
    }
    let m = measured.max(1) as f64;
    let fmt = |v: &[f64; 6]| {
        v.iter()
            .map(|x| format!("{:.5}", x / m))
            .collect::<Vec<_>>()
            .join(",")
    };
    Ok(format!(
        concat!(
            "{{\"study\":\"warm-start\",\"model\":\"{}\",\"h\":{},\"j\":{},\"N\":{},",
            "\"iterations\":[1,2,5,10,20,30],\"cold_cost\":[{}],\"warm_cost\":[{}],",
            "\"warm_iterations_to_cold30\":{:.2},\"warm_reached_cold30_fraction\":{:.3},\"ticks\":{}}}"
        ),
        label,
        cfg.model.history_len,
        cfg.model.hidden,
        n,
        fmt(&cost[0]),
        fmt(&cost[1]),
        if reached > 0 {
            reach / reached as f64
        } else {
            f64::NAN
        },
        reached as f64 / m,
        measured,
    ))
}

fn warm_start_studies(args: &Args) -> Result<()> {
    let ticks = args.ticks.min(600);
    let (cfg, w) = setup(20, 128, 10, args.simd)?;
    println!("{}", warm_start_study("random", &cfg, &w, false, ticks)?);
    let w = controller::model::synthetic::flow_model(10, [0.01, 0.01, -0.01]);
    let mut cfg = ControllerConfig::for_dims(1, 10, w.meta.hidden);
    cfg.simd = args.simd;
    cfg.online.enabled = false;
    println!("{}", warm_start_study("flow", &cfg, &w, true, ticks)?);
    Ok(())
}

fn main() -> Result<()> {
    let args = parse_args()?;
    match args.study.as_deref() {
        None => {}
        Some("warm-start") => return warm_start_studies(&args),
        Some(other) => bail!("unknown study {other}"),
    }
    // The single-core FMA peak of the variant the controller will use, measured here.
    let isa = {
        let (cfg, w) = setup(10, 64, 5, args.simd)?;
        Nmpc::new(&cfg, &w)?.isa()
    };
    let peak = controller::kernels::measure_peak_gflops(isa, 200_000, 20);
    for &(h, j, n) in &CONFIGS {
        if args.only.is_some_and(|o| o != (h, j, n)) {
            continue;
        }
        let line = bench(h, j, n, &args, peak)?;
        if args.json {
            println!("{line}");
        } else {
            println!("h={h} j={j} N={n}: {line}");
        }
    }
    Ok(())
}
