#!/usr/bin/env python3
"""One NMPC tick of the controller crate, written in JAX (jit) or PyTorch (eager), for
`scripts/bench-peers.sh`.

The same arithmetic as `nmpc-bench` (controller/src/bin/nmpc_bench.rs), one thread:

- predict: the LSTM (13 -> j, gates i f g o) over the h newest cells, G's first-layer term on
  the LSTM feature, H's first-layer term on the 13h history, and one G forward for the
  residual sample of tick t - N (from that tick's cached feature);
- nmpc: 30 gradient-descent iterations on the 3N valve openings (one per joint and step, the
  engine speed held) through G + H, the cost of eq. 10 (position, velocity by finite
  difference, engine), projected to [-1, 1]; then three gear evaluations (one forward each);
- online: the residual sample into a 1024-sample ring, then 10 SGD loops on H
  (13h + 4N -> 64 -> 64 -> 3N, ReLU), each on a fresh batch of 16 drawn uniformly from the
  ring, learning rate 1e-3.

Weights are random (the arithmetic does not depend on the values). Prints one JSON line with
the keys of nmpc-bench (`predict_ms_median`, ..., `tick_ms_p99`) plus `peer` and
`cpu_per_wall` (process CPU time over wall time of the measured ticks: about 1 when the
framework keeps to one thread).

    python tick_peer.py --framework jax|torch [--h 20 --j 128 --N 10] [--ticks 1000]
"""

import argparse
import json
import os
import sys
import time


def one_thread_env():
    # Before importing either framework.
    for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[k] = "1"
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    )
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


CELL, INP, JOINTS = 13, 4, 3
HID_H, BATCH, RING, LOOPS, ITERS = 64, 16, 1024, 10, 30


def shapes(h, j, n):
    nu, no, nh = INP * n, JOINTS * n, CELL * h
    return {
        "w_ih": (4 * j, CELL),
        "w_hh": (4 * j, j),
        "b": (4 * j,),
        "g1f": (j, j),
        "g1u": (j, nu),
        "g1b": (j,),
        "g2": (j, j),
        "g2b": (j,),
        "g3": (no, j),
        "g3b": (no,),
        "h1h": (HID_H, nh),
        "h1u": (HID_H, nu),
        "h1b": (HID_H,),
        "h2": (HID_H, HID_H),
        "h2b": (HID_H,),
        "h3": (no, HID_H),
        "h3b": (no,),
    }


def percentile(v, p):
    v = sorted(v)
    return v[int(round((len(v) - 1) * p))]


def report(peer, h, j, n, times, ticks):
    out = {"peer": peer, "h": h, "j": j, "N": n}
    for name in ("predict", "online", "nmpc", "tick"):
        out[f"{name}_ms_median"] = round(percentile(times[name], 0.5), 4)
        out[f"{name}_ms_p99"] = round(percentile(times[name], 0.99), 4)
    out["ticks"] = ticks
    # Process CPU time over wall time of the measured ticks: about 1 on one thread.
    out["cpu_per_wall"] = round(sum(times["cpu"]) / sum(times["tick"]), 3)
    print(json.dumps(out))


def run_jax(h, j, n, ticks, warmup):
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", False)
    rng = np.random.default_rng(1)
    sh = shapes(h, j, n)
    g_keys = [k for k in sh if not k.startswith("h")]
    h_keys = [k for k in sh if k.startswith("h")]
    p = {k: jnp.asarray(rng.uniform(-0.1, 0.1, s).astype(np.float32)) for k, s in sh.items()}
    gp = {k: p[k] for k in g_keys}
    hp = {k: p[k] for k in h_keys}
    nu, no = INP * n, JOINTS * n
    dt, step, thr = 0.02, 0.5, 0.05
    wpos = jnp.ones(JOINTS, jnp.float32)
    wvel = jnp.full(JOINTS, 0.01, jnp.float32)

    def lstm(gp, cells):
        def cell(carry, x):
            hh, c = carry
            z = gp["w_ih"] @ x + gp["w_hh"] @ hh + gp["b"]
            i, f, g, o = jnp.split(z, 4)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            hh = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (hh, c), None

        z = jnp.zeros(j, jnp.float32)
        (hh, _), _ = jax.lax.scan(cell, (z, z), cells)
        return hh

    def g_fwd(gp, gf, u):
        a1 = jax.nn.relu(gf + gp["g1u"] @ u + gp["g1b"])
        a2 = jax.nn.relu(gp["g2"] @ a1 + gp["g2b"])
        return gp["g3"] @ a2 + gp["g3b"]

    def h_fwd(hp, hh, u):
        a1 = jax.nn.relu(hh + hp["h1u"] @ u + hp["h1b"])
        a2 = jax.nn.relu(hp["h2"] @ a1 + hp["h2b"])
        return hp["h3"] @ a2 + hp["h3b"]

    @jax.jit
    def predict(gp, hp, cells, hist, f_old, u_old):
        f = lstm(gp, cells)
        gf = gp["g1f"] @ f
        hh = hp["h1h"] @ hist
        y_old = g_fwd(gp, gp["g1f"] @ f_old, u_old)
        return f, gf, hh, y_old

    def cost(v, gp, hp, gf, hh, rpm, y_now, r_pos, r_vel):
        u = jnp.concatenate([v.reshape(n, JOINTS), jnp.full((n, 1), rpm)], axis=1).reshape(nu)
        y = (g_fwd(gp, gf, u) + h_fwd(hp, hh, u)).reshape(n, JOINTS)
        prev = jnp.concatenate([y_now[None, :], y[:-1]], axis=0)
        e = r_pos - y
        ev = r_vel - (y - prev) / dt
        return jnp.sum(wpos * e * e) + jnp.sum(wvel * ev * ev) + n * 1e-3 * (rpm * 1e-3) ** 2

    grad = jax.grad(cost)

    @jax.jit
    def solve(gp, hp, gf, hh, y_now, r_pos, r_vel):
        def body(_, v):
            g = grad(v, gp, hp, gf, hh, 1450.0, y_now, r_pos, r_vel)
            return jnp.clip(v - step * g, -1.0, 1.0)

        v = jax.lax.fori_loop(0, ITERS, body, jnp.zeros(no, jnp.float32))
        costs = jnp.stack(
            [cost(v, gp, hp, gf, hh, r, y_now, r_pos, r_vel) for r in (1150.0, 1450.0, 1750.0)]
        )
        return v, costs

    def h_full(hp, x):
        # x: batch x (nu + nh), [u, history]
        a1 = jax.nn.relu(x[:, :nu] @ hp["h1u"].T + x[:, nu:] @ hp["h1h"].T + hp["h1b"])
        a2 = jax.nn.relu(a1 @ hp["h2"].T + hp["h2b"])
        return a2 @ hp["h3"].T + hp["h3b"]

    def loss(hp, x, t):
        return jnp.mean(jnp.sum((h_full(hp, x) - t) ** 2, axis=1))

    lgrad = jax.grad(loss)

    @jax.jit
    def online(hp, ring_x, ring_t, slot, x, t, count, key):
        ring_x = ring_x.at[slot].set(x)
        ring_t = ring_t.at[slot].set(t)

        def body(_, carry):
            hp, key = carry
            key, sub = jax.random.split(key)
            idx = jax.random.randint(sub, (BATCH,), 0, count)
            g = lgrad(hp, ring_x[idx], ring_t[idx])
            hp = jax.tree_util.tree_map(lambda w, d: w - 1e-3 * d, hp, g)
            return hp, key

        hp, key = jax.lax.fori_loop(0, LOOPS, body, (hp, key))
        return hp, ring_x, ring_t, key

    online = jax.jit(online.__wrapped__, donate_argnums=(1, 2))
    ring_x = jnp.zeros((RING, nu + CELL * h), jnp.float32)
    ring_t = jnp.zeros((RING, no), jnp.float32)
    key = jax.random.PRNGKey(0)
    r_pos = jnp.asarray(np.tile([0.6, 0.4, -0.3], (n, 1)).astype(np.float32))
    r_vel = jnp.zeros((n, JOINTS), jnp.float32)
    times = {k: [] for k in ("predict", "online", "nmpc", "tick", "cpu")}
    count = 0
    f_old = jnp.zeros(j, jnp.float32)
    for k in range(warmup + ticks):
        cells = jnp.asarray(rng.uniform(0, 1, (h, CELL)).astype(np.float32))
        hist = cells.reshape(-1)
        u_old = jnp.asarray(rng.uniform(0, 1, nu).astype(np.float32))
        y_now = jnp.asarray(rng.uniform(-0.1, 0.1, JOINTS).astype(np.float32))
        c0, t0 = time.process_time(), time.perf_counter()
        f, gf, hh, y_old = predict(gp, hp, cells, hist, f_old, u_old)
        f_old = f
        jax.block_until_ready(y_old)
        t1 = time.perf_counter()
        v, costs = solve(gp, hp, gf, hh, y_now, r_pos, r_vel)
        jax.block_until_ready(costs)
        t2 = time.perf_counter()
        count = min(count + 1, RING)
        x = jnp.concatenate([u_old, hist])
        hp, ring_x, ring_t, key = online(
            hp, ring_x, ring_t, k % RING, x, y_old, max(count, BATCH), key
        )
        jax.block_until_ready(hp)
        t3, c3 = time.perf_counter(), time.process_time()
        if k >= warmup:
            for name, a, b in (("predict", t0, t1), ("nmpc", t1, t2), ("online", t2, t3),
                               ("tick", t0, t3), ("cpu", c0, c3)):
                times[name].append((b - a) * 1e3)
    report("jax-jit " + jax.__version__, h, j, n, times, ticks)


def run_torch(h, j, n, ticks, warmup):
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(1)
    sh = shapes(h, j, n)
    p = {k: (torch.rand(s) * 0.2 - 0.1) for k, s in sh.items()}
    hp = {k: p[k].clone().requires_grad_(True) for k in sh if k.startswith("h")}
    nu, no = INP * n, JOINTS * n
    dt, step = 0.02, 0.5
    wpos = torch.ones(JOINTS)
    wvel = torch.full((JOINTS,), 0.01)

    def lstm(cells):
        hh = torch.zeros(j)
        c = torch.zeros(j)
        for x in cells:
            z = p["w_ih"] @ x + p["w_hh"] @ hh + p["b"]
            i, f, g, o = z.chunk(4)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            hh = torch.sigmoid(o) * torch.tanh(c)
        return hh

    def g_fwd(gf, u):
        a1 = torch.relu(gf + p["g1u"] @ u + p["g1b"])
        a2 = torch.relu(p["g2"] @ a1 + p["g2b"])
        return p["g3"] @ a2 + p["g3b"]

    def h_fwd(hh, u):
        a1 = torch.relu(hh + hp["h1u"] @ u + hp["h1b"])
        a2 = torch.relu(hp["h2"] @ a1 + hp["h2b"])
        return hp["h3"] @ a2 + hp["h3b"]

    def cost(v, gf, hh, rpm, y_now, r_pos, r_vel):
        u = torch.cat([v.reshape(n, JOINTS), torch.full((n, 1), rpm)], dim=1).reshape(nu)
        y = (g_fwd(gf, u) + h_fwd(hh, u)).reshape(n, JOINTS)
        prev = torch.cat([y_now[None, :], y[:-1]], dim=0)
        e = r_pos - y
        ev = r_vel - (y - prev) / dt
        return (wpos * e * e).sum() + (wvel * ev * ev).sum() + n * 1e-3 * (rpm * 1e-3) ** 2

    ring_x = torch.zeros(RING, nu + CELL * h)
    ring_t = torch.zeros(RING, no)
    r_pos = torch.tensor([0.6, 0.4, -0.3]).repeat(n, 1)
    r_vel = torch.zeros(n, JOINTS)
    gen = torch.Generator().manual_seed(0)
    times = {k: [] for k in ("predict", "online", "nmpc", "tick", "cpu")}
    count = 0
    for k in range(warmup + ticks):
        cells = torch.rand(h, CELL)
        hist = cells.reshape(-1)
        u_old = torch.rand(nu)
        y_now = torch.rand(JOINTS) * 0.2 - 0.1
        c0, t0 = time.process_time(), time.perf_counter()
        with torch.no_grad():
            f = lstm(cells)
            gf = p["g1f"] @ f
            hh = hp["h1h"] @ hist
            y_old = g_fwd(p["g1f"] @ f, u_old)
        t1 = time.perf_counter()
        v = torch.zeros(no, requires_grad=True)
        for _ in range(ITERS):
            c = cost(v, gf, hh, 1450.0, y_now, r_pos, r_vel)
            (g,) = torch.autograd.grad(c, v)
            with torch.no_grad():
                v = (v - step * g).clamp(-1.0, 1.0)
            v.requires_grad_(True)
        with torch.no_grad():
            costs = [cost(v, gf, hh, r, y_now, r_pos, r_vel) for r in (1150.0, 1450.0, 1750.0)]
        t2 = time.perf_counter()
        count = min(count + 1, RING)
        ring_x[k % RING] = torch.cat([u_old, hist])
        ring_t[k % RING] = y_old
        for _ in range(LOOPS):
            idx = torch.randint(0, max(count, BATCH), (BATCH,), generator=gen)
            x, t = ring_x[idx], ring_t[idx]
            a1 = torch.relu(x[:, :nu] @ hp["h1u"].T + x[:, nu:] @ hp["h1h"].T + hp["h1b"])
            a2 = torch.relu(a1 @ hp["h2"].T + hp["h2b"])
            out = a2 @ hp["h3"].T + hp["h3b"]
            loss = ((out - t) ** 2).sum(1).mean()
            grads = torch.autograd.grad(loss, list(hp.values()))
            with torch.no_grad():
                for w, d in zip(hp.values(), grads):
                    w -= 1e-3 * d
        t3, c3 = time.perf_counter(), time.process_time()
        if k >= warmup:
            for name, a, b in (("predict", t0, t1), ("nmpc", t1, t2), ("online", t2, t3),
                               ("tick", t0, t3), ("cpu", c0, c3)):
                times[name].append((b - a) * 1e3)
        del costs
    report("pytorch-eager " + torch.__version__, h, j, n, times, ticks)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--framework", choices=["jax", "torch"], required=True)
    ap.add_argument("--h", type=int, default=20)
    ap.add_argument("--j", type=int, default=128)
    ap.add_argument("--N", type=int, default=10)
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=100)
    a = ap.parse_args()
    one_thread_env()
    if a.framework == "jax":
        run_jax(a.h, a.j, a.N, a.ticks, a.warmup)
    else:
        run_torch(a.h, a.j, a.N, a.ticks, a.warmup)
    return 0


if __name__ == "__main__":
    sys.exit(main())
