//! Training throughput of the candle SSMP model (candle-nn LSTM + MLP G, one Adam step on a
//! batch) and of the rolled baseline's single-step MLP, per `(h, j, N)`: one JSON line per
//! configuration.
//!
//! ```text
//! cargo run --release -p controller --bin train-bench -- [--steps 20] [--batch 256] [--only h,j,N]
//! RAYON_NUM_THREADS=1 cargo run --release -p controller --bin train-bench   # one thread
//! ```
//!
//! Keys: `model`, `h`, `j`, `N`, `batch`, `threads` (candle's CPU threads, from
//! `RAYON_NUM_THREADS` or the core count), `steps`, `ms_per_step_median`, `ms_per_step_min`,
//! `samples_per_s` (at the median). The data are random: the arithmetic does not depend on
//! the values.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use controller::model::ModelMeta;
use controller::train::Trainer;

const CONFIGS: [(usize, usize, usize); 6] = [
    (20, 128, 10),
    (10, 128, 5),
    (10, 128, 10),
    (10, 128, 20),
    (20, 128, 5),
    (20, 128, 20),
];

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<()> {
    let mut steps = 20usize;
    let mut batch = 256usize;
    let mut only: Option<(usize, usize, usize)> = None;
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--steps" => steps = it.next().context("--steps needs a value")?.parse()?,
            "--batch" => batch = it.next().context("--batch needs a value")?.parse()?,
            "--only" => {
                let v: Vec<usize> = it
                    .next()
                    .context("--only needs h,j,N")?
                    .split(',')
                    .map(str::parse)
                    .collect::<Result<_, _>>()?;
                if v.len() != 3 {
                    bail!("--only needs h,j,N");
                }
                only = Some((v[0], v[1], v[2]));
            }
            other => bail!("unknown argument {other}"),
        }
    }
    if steps == 0 || batch == 0 {
        bail!("--steps and --batch must be positive");
    }
    let threads = candle_core::utils::get_num_threads();
    let dev = Device::Cpu;
    let configs: Vec<_> = only.map_or_else(|| CONFIGS.to_vec(), |c| vec![c]);
    for (h, j, n) in configs {
        let meta = ModelMeta::new(h, n, j, 20);
        let mut t = Trainer::new(meta, 1, 1e-3)?;
        let cells = Tensor::rand(0f32, 1f32, (batch, h, 13), &dev)?;
        let fut = Tensor::rand(0f32, 1f32, (batch, 4 * n), &dev)?;
        let tgt = Tensor::rand(0f32, 1f32, (batch, 3 * n), &dev)?;
        t.step(&cells, &fut, &tgt)?;
        let mut ms = Vec::with_capacity(steps);
        for _ in 0..steps {
            let t0 = Instant::now();
            t.step(&cells, &fut, &tgt)?;
            ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let min = ms.iter().copied().fold(f64::INFINITY, f64::min);
        let med = median(&mut ms);
        println!(
            "{{\"model\":\"ssmp\",\"h\":{h},\"j\":{j},\"N\":{n},\"batch\":{batch},\"threads\":{threads},\"steps\":{steps},\"ms_per_step_median\":{med:.2},\"ms_per_step_min\":{min:.2},\"samples_per_s\":{:.0}}}",
            batch as f64 / (med * 1e-3)
        );
    }
    Ok(())
}
