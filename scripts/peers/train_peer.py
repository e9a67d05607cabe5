#!/usr/bin/env python3
"""Training throughput of the SSMP model in PyTorch (eager), for `scripts/bench-peers.sh`.

The same model, batch and optimiser as `train-bench` (controller/src/bin/train_bench.rs,
model in controller/src/train.rs `SsmpNet`):

- LSTM 13 -> j (one layer, gates i f g o, both biases), over the h cells of each window
  (batch first, `(B, h, 13)`), its last hidden state F;
- G: fc1 `[F, U]` (j + 4N) -> j, ReLU, fc2 j -> j, ReLU, out j -> 3N;
- loss: mean squared error over batch and outputs (candle_nn::loss::mse);
- Adam, lr 1e-3, betas (0.9, 0.999), eps 1e-8, no weight decay (candle's AdamW with
  weight_decay 0);
- one step = forward, backward, optimiser step, and reading the loss as a float (train-bench's
  `Trainer::step` returns it with `to_scalar`).

Random data (the arithmetic does not depend on the values), one warm-up step, then `--steps`
timed steps; one thread (torch.set_num_threads(1)). Prints one JSON line with the keys of
train-bench (`ms_per_step_median`, `ms_per_step_min`, `samples_per_s` at the median) plus
`peer`.

    python train_peer.py [--h 20 --j 128 --N 10] [--batch 256] [--steps 20]
"""

import argparse
import json
import os
import sys
import time

CELL, INP, JOINTS = 13, 4, 3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--h", type=int, default=20)
    ap.add_argument("--j", type=int, default=128)
    ap.add_argument("--N", type=int, default=10)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args()
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[k] = "1"

    import torch
    from torch import nn

    torch.set_num_threads(1)
    torch.manual_seed(1)
    h, j, n, b = a.h, a.j, a.N, a.batch

    class Ssmp(nn.Module):
        def __init__(self):
            super().__init__()
            self.lstm = nn.LSTM(CELL, j, num_layers=1, batch_first=True)
            self.fc1 = nn.Linear(j + INP * n, j)
            self.fc2 = nn.Linear(j, j)
            self.out = nn.Linear(j, JOINTS * n)

        def forward(self, cells, future):
            _, (hn, _) = self.lstm(cells)
            x = torch.cat([hn[-1], future], dim=1)
            a1 = torch.relu(self.fc1(x))
            a2 = torch.relu(self.fc2(a1))
            return self.out(a2)

    net = Ssmp()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-8,
                           weight_decay=0.0)
    cells = torch.rand(b, h, CELL)
    fut = torch.rand(b, INP * n)
    tgt = torch.rand(b, JOINTS * n)

    def step():
        opt.zero_grad(set_to_none=True)
        loss = nn.functional.mse_loss(net(cells, fut), tgt)
        loss.backward()
        opt.step()
        return loss.item()

    step()
    ms = []
    c0, w0 = time.process_time(), time.perf_counter()
    for _ in range(a.steps):
        t0 = time.perf_counter()
        step()
        ms.append((time.perf_counter() - t0) * 1e3)
    cpu_per_wall = (time.process_time() - c0) / (time.perf_counter() - w0)
    med = sorted(ms)[len(ms) // 2]
    print(json.dumps({
        "peer": "pytorch-eager " + torch.__version__,
        "model": "ssmp", "h": h, "j": j, "N": n, "batch": b,
        "threads": torch.get_num_threads(), "steps": a.steps,
        "ms_per_step_median": round(med, 2), "ms_per_step_min": round(min(ms), 2),
        "samples_per_s": round(b / (med * 1e-3)),
        "cpu_per_wall": round(cpu_per_wall, 3),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
