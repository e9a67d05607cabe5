//! Experiment: candle training throughput, candle-nn LSTM vs fused input projection.
use std::time::Instant;

use candle_core::{DType, Device, IndexOp, Module, Tensor, D};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use controller::model::ModelMeta;
use controller::train::{Trainer, loss};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let (h, n, j, b) = (20usize, 10usize, 128usize, 256usize);
    let steps: usize = args.get(1).map_or(10, |s| s.parse().unwrap());
    let dev = Device::Cpu;
    let meta = ModelMeta::new(h, n, j, 20);
    let cells = Tensor::rand(0f32, 1f32, (b, h, 13), &dev)?;
    let fut = Tensor::rand(0f32, 1f32, (b, 4 * n), &dev)?;
    let tgt = Tensor::rand(0f32, 1f32, (b, 3 * n), &dev)?;
    // A: candle-nn LSTM.
    let mut t = Trainer::new(meta.clone(), 1, 1e-3)?;
    t.step(&cells, &fut, &tgt)?;
    let t0 = Instant::now();
    for _ in 0..steps {
        t.step(&cells, &fut, &tgt)?;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("{{\"variant\":\"candle_nn_lstm\",\"samples_per_s\":{:.0},\"ms_per_step\":{:.1}}}", (steps * b) as f64 / dt, dt * 1e3 / steps as f64);
    // B: fused.
    let t2 = Trainer::new(meta, 1, 1e-3)?;
    let vars = t2.varmap.data().lock().unwrap().clone();
    let get = |n: &str| vars.get(n).unwrap().as_tensor().clone();
    let (wih, whh, bih, bhh) = (get("lstm.weight_ih_l0"), get("lstm.weight_hh_l0"), get("lstm.bias_ih_l0"), get("lstm.bias_hh_l0"));
    let (g1w, g1b, g2w, g2b, g3w, g3b) = (get("g.fc1.weight"), get("g.fc1.bias"), get("g.fc2.weight"), get("g.fc2.bias"), get("g.out.weight"), get("g.out.bias"));
    let mut opt = AdamW::new(t2.varmap.all_vars(), ParamsAdamW { lr: 1e-3, weight_decay: 0.0, ..Default::default() })?;
    let fwd = |cells: &Tensor, fut: &Tensor| -> candle_core::Result<Tensor> {
        let bias = (&bih + &bhh)?;
        let xp = cells.reshape((b * h, 13))?.matmul(&wih.t()?)?.broadcast_add(&bias)?.reshape((b, h, 4 * j))?;
        let whh_t = whh.t()?.contiguous()?;
        let mut hs = Tensor::zeros((b, j), DType::F32, &dev)?;
        let mut cs = Tensor::zeros((b, j), DType::F32, &dev)?;
        for k in 0..h {
            let g = if k == 0 { xp.i((.., 0, ..))?.contiguous()? } else { (xp.i((.., k, ..))? + hs.matmul(&whh_t)?)? };
            let s = candle_nn::ops::sigmoid(&g)?;
            let i = s.narrow(D::Minus1, 0, j)?;
            let f = s.narrow(D::Minus1, j, j)?;
            let o = s.narrow(D::Minus1, 3 * j, j)?;
            let gg = g.narrow(D::Minus1, 2 * j, j)?.tanh()?;
            cs = if k == 0 { (i * gg)? } else { ((f * &cs)? + (i * gg)?)? };
            hs = (o * cs.tanh()?)?;
        }
        let x = Tensor::cat(&[&hs, fut], 1)?;
        let a1 = x.matmul(&g1w.t()?)?.broadcast_add(&g1b)?.relu()?;
        let a2 = a1.matmul(&g2w.t()?)?.broadcast_add(&g2b)?.relu()?;
        a2.matmul(&g3w.t()?)?.broadcast_add(&g3b)
    };
    // Same result as the candle-nn LSTM?
    let za = t2.net.forward(&cells, &fut)?;
    let zb = fwd(&cells, &fut)?;
    let diff = (za - &zb)?.abs()?.max_all()?.to_scalar::<f32>()?;
    println!("{{\"max_abs_diff\":{diff:e}}}");
    let l = loss(&fwd(&cells, &fut)?, &tgt)?;
    opt.backward_step(&l)?;
    let t0 = Instant::now();
    for _ in 0..steps {
        let l = loss(&fwd(&cells, &fut)?, &tgt)?;
        opt.backward_step(&l)?;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("{{\"variant\":\"fused\",\"samples_per_s\":{:.0},\"ms_per_step\":{:.1}}}", (steps * b) as f64 / dt, dt * 1e3 / steps as f64);
    let _ = t2.net.forward(&cells, &fut)?.apply(&candle_nn::Activation::Relu);
    Ok(())
}
