#!/usr/bin/env python
"""Data-parallel training on 1, 2 and 4 devices in one run: windows/s of the sharded train step.

The devices are fake CPU devices (``--xla_force_host_platform_device_count=4``, set here before JAX
starts): they are one CPU split four ways, sharing its cores, so going from 1 to 4 shows what splitting the
batch and averaging the gradients *costs* (the collectives, smaller matmuls per device), not a speed-up.
On real devices the step's compute divides by the device count and this overhead is what stays.

For each device count k the step is :func:`jaxadapter.training.loop.make_train_step` compiled for a
1-D ``"data"`` mesh of the first k devices (batch split, parameters and optimiser state replicated); the
global batch is the same (``--batch``, default 64) for every k; batches are put with the batch sharding
beforehand, as the Prefetcher does, so the number is the step's alone. Counts take turns (round-robin
rounds) so that every k sees the same load; the median over rounds is printed, with the load average.

    python benchmarks/bench_distributed.py [--adapter transformer] [--feature-dim 1024] [--steps 10] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ["XLA_FLAGS"] = " ".join(
    [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    + ["--xla_force_host_platform_device_count=4"]
)
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402  (after XLA_FLAGS)
import numpy as np  # noqa: E402
from common import random_batch  # noqa: E402

import jaxadapter.distributed as distributed  # noqa: E402
from jaxadapter.training import adapters  # noqa: E402
from jaxadapter.training import loop as training  # noqa: E402
from jaxadapter.training.config import OptimConfig  # noqa: E402


def setup(k: int, batch: int, acfg, batches):
    """Compile the step for a mesh of the first ``k`` devices; returns ``run(n) -> seconds for n steps``."""
    mesh = distributed.data_mesh(jax.devices()[:k])
    tx = training.make_optimizer(OptimConfig(), 1000)
    step = training.make_train_step(acfg, tx, mesh)
    params = adapters.init(jax.random.PRNGKey(0), acfg)
    state = {"p": distributed.replicate(params, mesh)}
    state["o"] = distributed.replicate(tx.init(params), mesh)
    placed = [distributed.put_batch(b, mesh, batch) for b in batches]
    state["p"], state["o"], loss = step(state["p"], state["o"], placed[0])  # compile
    jax.block_until_ready(loss)

    def run(n: int) -> float:
        t0 = time.perf_counter()
        for i in range(n):
            state["p"], state["o"], loss = step(state["p"], state["o"], placed[i % len(placed)])
        jax.block_until_ready(loss)
        return time.perf_counter() - t0

    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--adapter", default="transformer", choices=["transformer", "film"])
    ap.add_argument("--feature-dim", type=int, default=1024)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10, help="steps per timed round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", help="write the numbers here too")
    args = ap.parse_args(argv)
    acfg = adapters.make_config(args.adapter, args.feature_dim, 16)
    batch, window = args.batch, acfg.window
    rng = np.random.default_rng(0)
    batches = [random_batch(rng, batch, window, args.feature_dim) for _ in range(4)]
    counts = [k for k in (1, 2, 4) if k <= jax.device_count()]
    runs = {k: setup(k, batch, acfg, batches) for k in counts}
    times = {k: [] for k in counts}
    for _ in range(args.rounds):
        for k in counts:
            times[k].append(runs[k](args.steps))
    load = os.getloadavg()
    out = {"adapter": args.adapter, "feature_dim": args.feature_dim, "batch": batch, "window": window,
           "cpus": os.cpu_count(), "loadavg": [round(v, 2) for v in load], "devices": {}}
    print(f"{args.adapter} adapter, D {args.feature_dim}, global batch {batch}, T {window}; "
          f"fake CPU devices sharing {os.cpu_count()} cores (overhead, not speed-up); load {load[0]:.1f}")
    base = None
    for k in counts:
        sec = float(np.median(times[k])) / args.steps
        wps = batch / sec
        base = base or wps
        out["devices"][k] = {"ms_per_step": round(1e3 * sec, 2), "windows_per_s": round(wps, 1)}
        print(f"  {k} device{'s' if k > 1 else ' '}: {1e3 * sec:7.1f} ms/step  {wps:8.0f} windows/s  ({wps / base:.2f}x)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
