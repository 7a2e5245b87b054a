#!/usr/bin/env python
"""Training speed of the adapters: the jitted JAX step against the same adapter in PyTorch, on this CPU.

For each adapter (transformer, FiLM) at the training defaults (``TrainConfig(make_config(kind, D, 16))``: width 128, 2 layers,
4 heads, T = 16, batch 64) over ``--feature-dim``-d features (1024 = VPT 1x; 768 = SigLIP2 B/16):

* ``jax``            : :func:`jaxadapter.training.make_train_step` (forward, hierarchical CE, gradients,
  clip + AdamW, buffers donated), samples/s after compilation;
* ``torch eager``    : ``tests/reference/adapters_torch.py`` with the same weights, the same loss,
  ``clip_grad_norm_`` + ``torch.optim.AdamW``; for the transformer also ``torch eager qo``, the peer with
  the JAX adapter's shortcut (its last block updates only the query token: same outputs, less work), so
  that one ratio compares the frameworks on equal work;
* ``torch.compile``  : the same module through ``torch.compile`` (reported as unavailable if it fails);
* ``MFU``            : the JAX step's FLOPs (XLA's cost analysis of the compiled step) per second over a
  measured fp32 matmul peak (a jitted 2048 x 2048 matmul, best of several);
* ``loader``         : windows/s that :class:`jaxadapter.training.Prefetcher` gathers from a memory-mapped
  float16 cache on disk, against the windows/s the step consumes (it must keep the step fed).

One run, numbers printed with the ratios (JAX / torch eager must be >= 2). Other processes on the machine
change absolute numbers; the contenders take turns (:func:`interleaved`), so the ratios see the same load.

    python benchmarks/bench_train.py [--feature-dim 1024] [--steps 30] [--adapters transformer film] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def _batch(rng, b, t, d):
    return {
        "feats": rng.normal(size=(b, t, d)).astype(np.float32),
        "prev": (rng.random((b, t - 1, 42)) < 0.2).astype(np.float32),
        "button": rng.integers(0, 8641, b).astype(np.int32),
        "camera": rng.integers(0, 121, b).astype(np.int32),
    }


def _best(times):
    return float(np.median(times))


def bench_jax(cfg, acfg, batches):
    """Compiles and warms up the JAX step; returns ``(info, params, run)``, ``run(i)`` one timed step."""
    import jax

    from jaxadapter.training import adapters
    from jaxadapter.training import loop as training

    tx = training.make_optimizer(cfg.optim, 1000)
    step = training.make_train_step(acfg, tx)
    batches = [jax.device_put(b) for b in batches]  # as the training loop's Prefetcher hands them over
    params = adapters.init(jax.random.PRNGKey(0), acfg)
    params = jax.tree_util.tree_map(lambda x: x + 0.01, params)  # non-zero gates and generators
    opt = tx.init(params)
    t0 = time.perf_counter()
    params, opt, loss = step(params, opt, batches[0])
    jax.block_until_ready(loss)
    compile_s = time.perf_counter() - t0
    cost = step.lower(params, opt, batches[0]).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan")))
    for b in batches[:3]:  # warm up
        params, opt, loss = step(params, opt, b)
    jax.block_until_ready(loss)
    start = adapters.numpy_params(params)  # the peers start from these weights (params is donated below)
    state = {"params": params, "opt": opt, "loss": loss}

    def run(i):
        t = time.perf_counter()
        state["params"], state["opt"], state["loss"] = step(state["params"], state["opt"], batches[i % len(batches)])
        jax.block_until_ready(state["loss"])
        return time.perf_counter() - t

    info = {"compile_s": compile_s, "flops": flops, "loss": lambda: float(state["loss"])}
    return info, start, run


def bench_torch(cfg, acfg, params, batches, compile_mode: bool, query_only_last: bool = False):
    """Builds and warms up the PyTorch peer; returns ``(info, run)``, ``run(i)`` one timed step."""
    import torch

    from jaxadapter import actions
    from jaxadapter.training import adapters
    from tests.reference.adapters_torch import build, load_jax_params, loss_torch

    model = load_jax_params(build(acfg, query_only_last), adapters.numpy_params(params)).train()
    decay = [p for p in model.parameters() if p.ndim >= 2]
    no_decay = [p for p in model.parameters() if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.optim.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                            lr=cfg.optim.lr)
    on = torch.from_numpy(np.array(actions.CAMERA_ON_TABLE))
    tb = [{k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in b.items()} for b in batches]
    for b in tb:
        b["button"], b["camera"] = b["button"].long(), b["camera"].long()
    fwd = model
    if compile_mode:
        fwd = torch.compile(model)

    def step(b):
        opt.zero_grad(set_to_none=True)
        bl, cl = fwd(b["feats"], b["prev"])
        loss = loss_torch(bl, cl, b["button"], b["camera"], on)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip)
        opt.step()
        return loss

    t0 = time.perf_counter()
    step(tb[0])
    first_s = time.perf_counter() - t0
    for b in tb[:3]:
        step(b)
    state = {}

    def run(i):
        t = time.perf_counter()
        state["loss"] = step(tb[i % len(tb)])
        return time.perf_counter() - t

    return {"first_step_s": first_s, "loss": lambda: float(state["loss"].detach())}, run


def interleaved(runs: dict, steps: int, rounds: int = 5) -> dict:
    """Median seconds per step of each ``run`` in ``runs``, timed in ``rounds`` alternating turns.

    Other processes on the machine come and go; taking turns spreads their load over every contender
    instead of charging it to whichever was being timed at the moment.
    """
    times = {k: [] for k in runs}
    per_round = max(1, steps // rounds)
    for _ in range(rounds):
        for k, run in runs.items():
            times[k].extend(run(i) for i in range(per_round))
    return {k: _best(v) for k, v in times.items()}


def matmul_peak(n: int = 2048, reps: int = 8) -> float:
    """fp32 GFLOP/s of a jitted n x n matmul on this machine (best of ``reps``)."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.normal(size=(n, n)).astype(np.float32))
    b = jnp.asarray(rng.normal(size=(n, n)).astype(np.float32))
    f = jax.jit(lambda x, y: x @ y)
    jax.block_until_ready(f(a, b))
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(a, b))
        best = min(best, time.perf_counter() - t)
    return 2 * n**3 / best / 1e9


class _Ep:
    def __init__(self, name, feats, bc, cc):
        self.name, self.features, self.length = name, feats, len(bc)
        self.button_class, self.camera_class = bc, cc


def bench_loader(cfg, d: int, n_episodes: int = 8, length: int = 2000, batches: int = 60) -> float:
    """Windows/s the prefetch thread gathers from memory-mapped float16 features on disk."""
    from jaxadapter.data import sampling
    from jaxadapter.training import loop as training

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        eps = []
        for i in range(n_episodes):
            path = Path(tmp) / f"ep{i}.npy"
            m = np.lib.format.open_memmap(path, mode="w+", dtype=np.float16, shape=(length, d))
            m[:] = rng.normal(size=(length, d)).astype(np.float16)
            m.flush()
            del m
            feats = np.load(path, mmap_mode="r")
            eps.append(_Ep(f"ep{i}", feats, rng.integers(0, 8641, length), rng.integers(0, 121, length)))
        w = sampling.make_windows(eps, cfg.window)
        order = rng.permutation(len(w))[: batches * cfg.data.batch].reshape(batches, cfg.data.batch)
        t = time.perf_counter()
        with training.Prefetcher(w, order, cfg.data.prefetch) as pf:
            n = sum(b["feats"].shape[0] for b, _ in pf)
        return n / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--feature-dim", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--adapters", nargs="+", default=["transformer", "film"], choices=["transformer", "film"])
    ap.add_argument("--no-compile", action="store_true", help="skip torch.compile")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)

    import jax
    import torch

    from jaxadapter.training import adapters
    from jaxadapter.training import loop as training

    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    peak = matmul_peak()
    print(f"matmul peak (fp32, jitted 2048^3): {peak:.1f} GFLOP/s")
    results = {"peak_gflops": peak, "feature_dim": args.feature_dim, "adapters": {}}
    rng = np.random.default_rng(0)
    for kind in args.adapters:
        cfg = training.TrainConfig(adapters.make_config(kind, args.feature_dim, 16))
        acfg = cfg.adapter
        batches = [_batch(rng, cfg.data.batch, cfg.window, args.feature_dim) for _ in range(4)]
        n_params = adapters.param_count(acfg)
        print(f"\n{kind} adapter: {n_params:,} parameters, batch {cfg.data.batch}, T={cfg.window}, D={args.feature_dim}")
        j, params, run_jax = bench_jax(cfg, acfg, batches)
        peers = {"torch_eager": (False, False, "torch eager   ", "")}
        if kind == "transformer":  # the same shortcut as the JAX adapter: the last block updates the query only
            peers["torch_eager_query_only"] = (False, True, "torch eager qo", "  (last block: query only, as in JAX)")
        if not args.no_compile:
            peers["torch_compile"] = (True, False, "torch.compile ", "")
        r = {"params": n_params}
        runs, infos = {"jax": run_jax}, {"jax": j}
        for name, (compiled, query_only, _, _) in peers.items():
            try:
                infos[name], runs[name] = bench_torch(cfg, acfg, params, batches, compiled, query_only)
            except Exception as e:  # torch.compile needs a C++ toolchain; report, do not fail
                msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
                r[name] = {"error": f"{type(e).__name__}: {msg}"}
        step_s = interleaved(runs, args.steps)
        js = step_s["jax"]
        sps = cfg.data.batch / js
        mfu = j["flops"] / js / 1e9 / peak
        r["jax"] = {"step_s": js, "compile_s": j["compile_s"], "flops": j["flops"], "loss": j["loss"](),
                    "samples_per_s": sps, "mfu": mfu}
        print(f"  jax           : {js * 1e3:7.1f} ms/step  {sps:8.0f} samples/s  (compile {j['compile_s']:.1f} s; "
              f"{j['flops'] / 1e9:.2f} GFLOP/step = {j['flops'] / js / 1e9:.1f} GFLOP/s, MFU {100 * mfu:.0f}% of the matmul peak)")
        for name, (_, _, label, note) in peers.items():
            if name not in step_s:
                print(f"  {label}: unavailable ({r[name]['error']})")
                continue
            ts, info = step_s[name], infos[name]
            r[name] = {"step_s": ts, "first_step_s": info["first_step_s"], "loss": info["loss"](), "samples_per_s": cfg.data.batch / ts}
            r["jax_over_" + name] = ts / js
            first = f"  (first step {info['first_step_s']:.1f} s)" if name == "torch_compile" else ""
            print(f"  {label}: {ts * 1e3:7.1f} ms/step  {cfg.data.batch / ts:8.0f} samples/s   -> jax is {ts / js:.2f}x{note}{first}")
        results["adapters"][kind] = r
    lw = bench_loader(cfg, args.feature_dim)
    need = max(r["jax"]["samples_per_s"] for r in results["adapters"].values())
    results["loader_windows_per_s"] = lw
    print(f"\nloader: {lw:,.0f} windows/s from a memory-mapped float16 cache (T={cfg.window}, D={args.feature_dim}); "
          f"the fastest step consumes {need:,.0f}/s -> {lw / need:.1f}x headroom")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
