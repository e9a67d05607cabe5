//! Runtime forward pass == candle forward pass (to 1e-5 on the normalised output) on random
//! weights, through the file format: candle's VarMap writer -> runtime loader, gate order and
//! normalisation included.
#![cfg(feature = "train")]

use candle_core::{Device, Tensor};
use controller::kernels::Isa;
use controller::model::{CELL_DIM, INPUT_DIM, ModelMeta, Ssmp, SsmpWeights, SsmpWorkspace};
use controller::rng::SplitMix64;
use controller::train::Trainer;

/// Metadata with a different, non-trivial range for every input and output.
fn meta(h: usize, n: usize, j: usize) -> ModelMeta {
    let mut m = ModelMeta::new(h, n, j, 20);
    let mut rng = SplitMix64::new(17);
    for i in 0..CELL_DIM {
        let lo = rng.range(-3.0, 0.0);
        m.input_min[i] = lo;
        m.input_max[i] = lo + rng.range(0.5, 4.0);
    }
    m.input_min[12] = 1000.0;
    m.input_max[12] = 1900.0;
    for i in 0..3 * n {
        m.output_min[i] = rng.range(-0.5, -0.01);
        m.output_max[i] = rng.range(0.01, 0.5);
    }
    m
}

fn dir() -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("controller-parity-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `(cells (B*h*13), future (B*4N))` drawn inside and slightly outside the training ranges.
fn batch(m: &ModelMeta, b: usize, rng: &mut SplitMix64) -> (Vec<f32>, Vec<f32>) {
    let widen = |lo: f32, hi: f32, rng: &mut SplitMix64| {
        let pad = 0.1 * (hi - lo);
        rng.range(lo - pad, hi + pad)
    };
    let cells = (0..b * m.history_len * CELL_DIM)
        .map(|i| {
            let c = i % CELL_DIM;
            widen(m.input_min[c], m.input_max[c], rng)
        })
        .collect();
    let future = (0..b * INPUT_DIM * m.horizon)
        .map(|i| {
            let c = CELL_DIM - INPUT_DIM + i % INPUT_DIM;
            widen(m.input_min[c], m.input_max[c], rng)
        })
        .collect();
    (cells, future)
}

/// Largest `|runtime - candle|` over the normalised outputs of a random batch, all ISAs.
fn worst_error(trainer: &Trainer, w: &SsmpWeights) -> f32 {
    let m = &trainer.meta;
    let (h, n) = (m.history_len, m.horizon);
    let b = 8;
    let mut rng = SplitMix64::new(5);
    let (cells, future) = batch(m, b, &mut rng);
    let dev = Device::Cpu;
    let ct = Tensor::from_vec(cells.clone(), (b, h, CELL_DIM), &dev).unwrap();
    let ft = Tensor::from_vec(future.clone(), (b, INPUT_DIM * n), &dev).unwrap();
    let z = trainer
        .net
        .forward(
            &trainer.norm.cells(&ct).unwrap(),
            &trainer.norm.future(&ft).unwrap(),
        )
        .unwrap();
    let dq_candle: Vec<Vec<f32>> = trainer
        .norm
        .denormalize_output(&z)
        .unwrap()
        .to_vec2()
        .unwrap();
    let z: Vec<Vec<f32>> = z.to_vec2().unwrap();
    let mut worst = 0.0f32;
    for isa in Isa::available() {
        let model = Ssmp::new(w, isa);
        let mut ws = SsmpWorkspace::new(&model);
        let mut dq = vec![0.0; 3 * n];
        for s in 0..b {
            let sample_cells: Vec<[f32; CELL_DIM]> = (0..h)
                .map(|k| core::array::from_fn(|c| cells[(s * h + k) * CELL_DIM + c]))
                .collect();
            model.predict(
                &sample_cells,
                &future[s * INPUT_DIM * n..(s + 1) * INPUT_DIM * n],
                &mut ws,
                &mut dq,
            );
            for i in 0..3 * n {
                let range = m.output_max[i] - m.output_min[i];
                let z_rt = (dq[i] - m.output_min[i]) / range;
                worst = worst.max((z_rt - z[s][i]).abs());
                // Physical outputs (rad) agree to the same relative precision.
                worst = worst.max((dq[i] - dq_candle[s][i]).abs() / range);
            }
        }
    }
    worst
}

fn check(trainer: &Trainer, w: &SsmpWeights, label: &str) {
    let worst = worst_error(trainer, w);
    eprintln!("{label}: worst |runtime - candle| on normalised outputs = {worst:.2e}");
    assert!(
        worst < 1e-5,
        "{label}: runtime and candle differ by {worst}"
    );
}

#[test]
fn runtime_matches_candle_through_the_file_format() {
    let d = dir();
    for (h, n, j) in [(20, 10, 128), (10, 5, 64), (3, 2, 20)] {
        let mut trainer = Trainer::new(meta(h, n, j), 1000 + j as u64, 1e-3).unwrap();
        if j == 64 {
            // Trained weights export the same way: take a few Adam steps first.
            let dev = Device::Cpu;
            let mut rng = SplitMix64::new(1);
            let (cells, future) = batch(&trainer.meta, 16, &mut rng);
            let ct = trainer
                .norm
                .cells(&Tensor::from_vec(cells, (16, h, CELL_DIM), &dev).unwrap())
                .unwrap();
            let ft = trainer
                .norm
                .future(&Tensor::from_vec(future, (16, INPUT_DIM * n), &dev).unwrap())
                .unwrap();
            let target = Tensor::rand(0f32, 1f32, (16, 3 * n), &dev).unwrap();
            let l0 = trainer.step(&ct, &ft, &target).unwrap();
            for _ in 0..20 {
                trainer.step(&ct, &ft, &target).unwrap();
            }
            let l1 = trainer.evaluate(&ct, &ft, &target).unwrap();
            assert!(l1 < l0, "Adam must reduce the loss: {l0} -> {l1}");
        }
        let (wp, mp) = (
            d.join(format!("m{j}.safetensors")),
            d.join(format!("m{j}.json")),
        );
        trainer.save(&wp, &mp).unwrap();
        let w = SsmpWeights::load(&wp, &mp).unwrap();
        assert_eq!(
            w,
            trainer.export().unwrap(),
            "file and in-memory export agree"
        );
        check(&trainer, &w, &format!("h{h} N{n} j{j}"));
        // The same weights written with the gates in another order load to the same model.
        let p = w.with_gate_order("gofi").unwrap();
        let (wp2, mp2) = (
            d.join(format!("p{j}.safetensors")),
            d.join(format!("p{j}.json")),
        );
        std::fs::write(&wp2, p.to_safetensors().unwrap()).unwrap();
        std::fs::write(&mp2, serde_json::to_string(&p.meta).unwrap()).unwrap();
        let back = SsmpWeights::load(&wp2, &mp2).unwrap();
        assert_eq!(back, w);
        check(&trainer, &back, &format!("h{h} N{n} j{j} gofi"));
    }
}

#[test]
fn wrong_gate_order_is_detected_by_parity() {
    // Sanity of the test itself: loading the file while claiming another gate order breaks
    // parity, so the check above would catch a gate-order bug.
    let d = dir();
    let trainer = Trainer::new(meta(4, 2, 16), 7, 1e-3).unwrap();
    let (wp, mp) = (d.join("g.safetensors"), d.join("g.json"));
    trainer.save(&wp, &mp).unwrap();
    let mut m = trainer.meta.clone();
    m.gate_order = "figo".to_owned();
    std::fs::write(&mp, serde_json::to_string(&m).unwrap()).unwrap();
    let w = SsmpWeights::load(&wp, &mp).unwrap();
    let worst = worst_error(&trainer, &w);
    assert!(
        worst > 1e-3,
        "a swapped gate order must break parity (worst error {worst})"
    );
}
