#!/usr/bin/env python
"""Training speed of the adapters: the jitted JAX step against the same adapter in PyTorch, on this CPU.

For each adapter (transformer, FiLM) at the training defaults (``TrainConfig(make_config(kind, D, 16))``: width 128, 2 layers,
4 heads, T = 16, batch 64) over ``--feature-dim``-d features (1024 = VPT 1x; 768 = SigLIP2 B/16):

* ``jax``            : :func:`jaxadapter.training.make_train_step` (forward, hierarchical CE, gradients,
  clip + AdamW, buffers donated), samples/s after compilation; ``jax bf16`` the same step with
  ``precision="bf16"`` (bf16 products, float32 master weights, optimiser state, loss and log-softmax);
* ``torch eager``    : ``tests/reference/adapters_torch.py`` with the same weights, the same loss,
  ``clip_grad_norm_`` + ``torch.optim.AdamW``; for the transformer also ``torch eager qo``, the peer with
  the JAX adapter's shortcut (its last block updates only the query token: same outputs, less work), so
  that one ratio compares the frameworks on equal work;
* ``torch autocast`` : torch eager with forward and loss under ``torch.autocast("cpu", torch.bfloat16)``;
* ``torch.compile``  : the same module through ``torch.compile`` (reported as unavailable if it fails);
* ``MFU``            : the JAX step's FLOPs (XLA's cost analysis of the compiled step) per second over the
  measured matmul peak at the same precision (a 2048 x 2048 matmul, fp32 or bf16, best seen between rounds);
* ``loader``         : windows/s that :class:`jaxadapter.training.Prefetcher` gathers from a memory-mapped
  float16 cache on disk, against the windows/s the step consumes (it must keep the step fed).

One run, numbers printed with the ratios (JAX / torch eager must be >= 2). Other processes on the machine
change absolute numbers; the contenders take turns (:func:`interleaved`), so the ratios see the same load.

    python benchmarks/bench_train.py [--feature-dim 1024] [--steps 30] [--adapters transformer film] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import DotPeak, random_batch  # noqa: E402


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


def bench_torch(cfg, acfg, params, batches, compile_mode: bool, query_only_last: bool = False, autocast: bool = False):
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
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            bl, cl = fwd(b["feats"], b["prev"])
            loss = loss_torch(bl.float(), cl.float(), b["button"], b["camera"], on)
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


def interleaved(runs: dict, steps: int, rounds: int = 5, peak: DotPeak | None = None) -> dict:
    """Median seconds per step of each ``run`` in ``runs``, timed in ``rounds`` alternating turns.

    Other processes on the machine come and go; taking turns spreads their load over every contender
    instead of charging it to whichever was being timed at the moment.
    """
    times = {k: [] for k in runs}
    per_round = max(1, steps // rounds)
    for _ in range(rounds):
        for k, run in runs.items():
            times[k].extend(run(i) for i in range(per_round))
        if peak is not None:
            peak.sample(1)
    return {k: _best(v) for k, v in times.items()}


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
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"],
                    help="JAX step precisions, and torch eager fp32 / under bf16 autocast (default both)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)

    import jax
    import torch

    from jaxadapter.training import adapters
    from jaxadapter.training import loop as training

    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} "
          f"({torch.get_num_threads()} threads), {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    peaks = DotPeak()
    peaks.sample(3)
    results = {"feature_dim": args.feature_dim, "adapters": {}}
    rng = np.random.default_rng(0)
    for kind in args.adapters:
        cfg = training.TrainConfig(adapters.make_config(kind, args.feature_dim, 16))
        acfg = cfg.adapter
        batches = [random_batch(rng, cfg.data.batch, cfg.window, args.feature_dim) for _ in range(4)]
        n_params = adapters.param_count(acfg)
        print(f"\n{kind} adapter: {n_params:,} parameters, batch {cfg.data.batch}, T={cfg.window}, D={args.feature_dim}")
        r = {"params": n_params}
        runs, infos, jax_names = {}, {}, []
        for precision in args.precisions:
            name = "jax" if precision == "fp32" else "jax_bf16"
            pcfg = dataclasses.replace(cfg, adapter=dataclasses.replace(acfg, precision=precision))
            infos[name], params, runs[name] = bench_jax(pcfg, pcfg.adapter, batches)
            jax_names.append((name, precision))
        peers = {}
        if "fp32" in args.precisions:
            peers["torch_eager"] = (False, False, False, "torch eager   ", "")
            if kind == "transformer":  # the same shortcut as the JAX adapter: the last block updates the query only
                peers["torch_eager_query_only"] = (False, True, False, "torch eager qo", "  (last block: query only, as in JAX)")
        if "bf16" in args.precisions:
            peers["torch_autocast"] = (False, False, True, "torch autocast", "  (bf16 autocast)")
        if not args.no_compile:
            peers["torch_compile"] = (True, False, False, "torch.compile ", "")
        for name, (compiled, query_only, autocast, _, _) in peers.items():
            try:
                infos[name], runs[name] = bench_torch(cfg, acfg, params, batches, compiled, query_only, autocast)
            except Exception as e:  # torch.compile needs a C++ toolchain; report, do not fail
                msg = str(e).strip().splitlines()[0][:160] if str(e).strip() else type(e).__name__
                r[name] = {"error": f"{type(e).__name__}: {msg}"}
        step_s = interleaved(runs, args.steps, peak=peaks)
        for name, precision in jax_names:
            j, js = infos[name], step_s[name]
            sps = cfg.data.batch / js
            peak = peaks.peak(precision)
            mfu = j["flops"] / js / 1e9 / peak
            r[name] = {"step_s": js, "compile_s": j["compile_s"], "flops": j["flops"], "loss": j["loss"](),
                       "samples_per_s": sps, "mfu": mfu, "precision": precision}
            print(f"  {name:14s}: {js * 1e3:7.1f} ms/step  {sps:8.0f} samples/s  (compile {j['compile_s']:.1f} s; "
                  f"{j['flops'] / 1e9:.2f} GFLOP/step = {j['flops'] / js / 1e9:.1f} GFLOP/s, {100 * mfu:.0f}% of the "
                  f"{precision} dot peak {peak:.0f})")
        js = step_s[jax_names[0][0]]
        for name, (_, _, _, label, note) in peers.items():
            if name not in step_s:
                print(f"  {label}: unavailable ({r[name]['error']})")
                continue
            ts, info = step_s[name], infos[name]
            r[name] = {"step_s": ts, "first_step_s": info["first_step_s"], "loss": info["loss"](), "samples_per_s": cfg.data.batch / ts}
            r["jax_over_" + name] = ts / js
            first = f"  (first step {info['first_step_s']:.1f} s)" if name == "torch_compile" else ""
            print(f"  {label}: {ts * 1e3:7.1f} ms/step  {cfg.data.batch / ts:8.0f} samples/s   -> {jax_names[0][0]} is "
                  f"{ts / js:.2f}x{note}{first}")
        if "jax_bf16" in step_s and "torch_eager" in step_s:
            r["jax_bf16_over_torch_eager"] = step_s["torch_eager"] / step_s["jax_bf16"]
            print(f"  jax bf16 vs torch eager fp32: {r['jax_bf16_over_torch_eager']:.2f}x (target >= 2)")
        results["adapters"][kind] = r
    results["dot_peaks_gflops"] = {f"{lib}_{p}": v for (lib, p), v in peaks.best.items()}
    print(f"\ndot peaks (2048^2, GFLOP/s): {peaks.describe()}; load average {os.getloadavg()[0]:.1f}")
    cfg = training.TrainConfig(adapters.make_config("transformer", args.feature_dim, 16))
    lw = bench_loader(cfg, args.feature_dim)
    need = max(v["samples_per_s"] for r in results["adapters"].values() for k, v in r.items() if k.startswith("jax")
               and isinstance(v, dict) and "samples_per_s" in v)
    results["loader_windows_per_s"] = lw
    print(f"\nloader: {lw:,.0f} windows/s from a memory-mapped float16 cache (T={cfg.window}, D={args.feature_dim}); "
          f"the fastest step consumes {need:,.0f}/s -> {lw / need:.1f}x headroom")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
