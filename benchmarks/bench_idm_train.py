#!/usr/bin/env python
"""IDM training speed: the jitted train step of :mod:`jaxadapter.training.idm` on this CPU, in frames/s and GFLOP/s
against the measured fp32 (and bf16) matmul peak (:class:`benchmarks.common.DotPeak`).

Models: ``tiny`` (the recipe's, :func:`jaxadapter.training.idm.tiny_config`) and ``cpu``
(:func:`~jaxadapter.training.idm.cpu_config`), each at its default frame size and window, ``--batch`` windows a
step. Contenders, timed interleaved (:func:`benchmarks.common.interleave`), the best round of each:

* ``fp32 ynn``  : the step jitted with XLA:CPU's default (each convolution on YNNPACK, one thread);
* ``fp32 eigen``: with :func:`jaxadapter.backbones.vpt._cpu_compiler_options` (Eigen convolutions on all cores),
  as :func:`jaxadapter.training.idm.make_step` jits it;
* ``bf16 eigen``: the same with ``precision="bf16"`` (bf16 products, fp32 accumulation and master weights).

FLOPs are counted two ways and both printed: ``hand`` = 3x the forward pass counted from the layer shapes
(:func:`jaxadapter.backbones.idm.flops_per_frame`: convolutions, dense layers and attention; norms, pooling and
the optimiser left out), which the GFLOP/s columns use; ``xla`` = XLA's cost analysis of the compiled step
(everything it runs, gradient and optimiser included), per frame.

    python benchmarks/bench_idm_train.py [--models tiny cpu] [--batch 4] [--steps 5] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.common import KEEPS_FREED_MEMORY, DotPeak, interleave, load, page_faults, report  # noqa: E402
from jaxadapter.backbones import idm as I  # noqa: E402
from jaxadapter.backbones import vpt  # noqa: E402
from jaxadapter.training import idm as T  # noqa: E402

MODELS = {"tiny": T.tiny_config, "cpu": T.cpu_config}
VARIANTS = {"fp32 ynn": ("fp32", None), "fp32 eigen": ("fp32", "eigen"), "bf16 eigen": ("bf16", "eigen")}


def contender(cfg: I.IDMConfig, batch: int, steps: int, precision: str, options, seed: int = 0):
    """(run ``steps`` steps, XLA's FLOPs of one step, compile seconds) for one variant."""
    t = cfg.net.timesteps
    tc = T.IDMTrainConfig(window=t, batch=batch, precision=precision)
    step = jax.jit(T.step_fn(cfg, tc, 1000), donate_argnums=(0, 1),
                   compiler_options=vpt._cpu_compiler_options() if options else None)
    rng = np.random.default_rng(seed)
    h, w, _ = cfg.frame_shape
    frames = jnp.asarray(rng.integers(0, 256, (batch, t, h, w, 3), dtype=np.uint8))
    buttons = jnp.asarray(rng.integers(0, 2, (batch, t, 20), dtype=np.uint8))
    bins = jnp.asarray(rng.integers(0, 11, (batch, t, 2)))
    params = I.init(jax.random.key(seed), cfg)
    state = {"p": params, "o": T.make_optimizer(tc, 1000).init(params)}
    t0 = time.perf_counter()
    compiled = step.lower(state["p"], state["o"], frames, buttons, bins).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    compile_s = time.perf_counter() - t0

    def run():
        for _ in range(steps):
            state["p"], state["o"], m = compiled(state["p"], state["o"], frames, buttons, bins)
        jax.block_until_ready(m)

    run()  # warm-up
    faults = page_faults(run) / steps
    return run, float(cost.get("flops", float("nan"))), compile_s, faults


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=sorted(MODELS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--batch", type=int, default=4, help="windows per step")
    ap.add_argument("--steps", type=int, default=5, help="steps per round")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"cores {os.cpu_count()}, jax {jax.__version__} ({jax.default_backend()}); load average before: {load()}; "
          f"freed memory kept (jaxadapter.allocator): {KEEPS_FREED_MEMORY}")
    peak = DotPeak(torch_too=False)
    for name in args.models:
        cfg = MODELS[name]()
        per_step = args.batch * cfg.net.timesteps
        hand = 3 * I.flops_per_frame(cfg)
        runs, xla = {}, {}
        for v in args.variants:
            precision, options = VARIANTS[v]
            runs[v], flops, compile_s, faults = contender(cfg, args.batch, args.steps, precision, options)
            xla[v] = flops / per_step
            print(f"{name} {v}: compiled in {compile_s:.1f} s; {faults:,.0f} page faults a step")
        times = interleave(runs, args.rounds, peak)
        h, w, _ = cfg.frame_shape
        print(f"\n{name}: {h}x{w} frames, window {cfg.net.timesteps}, batch {args.batch} ({per_step} frames a step), "
              f"{sum(x.size for x in jax.tree_util.tree_leaves(I.abstract(cfg))):,} parameters; FLOP/frame of a "
              f"step: hand (3x forward) {hand / 1e9:.3f} G, xla (cost analysis) "
              + ", ".join(f"{v} {x / 1e9:.3f} G" for v, x in xla.items()))
        report([(v, VARIANTS[v][0], per_step * args.steps / min(t)) for v, t in times.items()], hand, peak)
    print(f"load average after: {load()}")


if __name__ == "__main__":
    main()
