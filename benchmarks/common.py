"""Shared pieces of the benchmarks: the measured dot peaks per precision, load averages, interleaved timing.

Every benchmark times its contenders interleaved (one round of each, then the next round) on the same
inputs, so a shared or throttled CPU slows all alike, and reports the best round of each. Rates are put
against the *measured* peak of a large matmul at the same precision, on the same machine, sampled between
the rounds: fp32 x fp32 for the fp32 contenders, bf16 x bf16 accumulating in fp32 for the bf16 ones.
"""

from __future__ import annotations

import os
import resource
import time

import numpy as np

from jaxadapter.allocator import keep_freed_memory

# The benchmarks' processes keep what XLA frees, as every command's does (jaxadapter.allocator); both contenders of a
# benchmark share the process, and so the setting.
KEEPS_FREED_MEMORY = keep_freed_memory()


def page_faults(fn) -> int:
    """Minor page faults of this process while ``fn()`` runs (pages the kernel had to give it afresh)."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    fn()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def load() -> str:
    return "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


class DotPeak:
    """Best rate seen of an ``n x n`` matmul, per library and precision (GFLOP/s)."""

    SLOW_S = 2.0  # seconds: a case slower than this is timed once (see __init__)

    def __init__(self, n: int = 2048, torch_too: bool = True):
        import jax
        import jax.numpy as jnp

        self.n = n
        self.flops = 2 * n**3
        a = np.random.default_rng(0).standard_normal((n, n), np.float32)
        mm = jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
        a32, a16 = jnp.asarray(a), jnp.asarray(a, jnp.bfloat16)
        self.cases = {
            ("jax", "fp32"): lambda: mm(a32, a32).block_until_ready(),
            ("jax", "bf16"): lambda: mm(a16, a16).block_until_ready(),
        }
        if torch_too:
            import torch

            t32, t16 = torch.from_numpy(a), torch.from_numpy(a).to(torch.bfloat16)
            self.cases[("torch", "fp32")] = lambda: t32 @ t32
            self.cases[("torch", "bf16")] = lambda: t16 @ t16
        self.best = {k: 0.0 for k in self.cases}
        # A case that takes over SLOW_S seconds (torch's bf16 matmul on a CPU without bf16 units: 0.3 GFLOP/s,
        # a minute a call, on an AVX2 EPYC) is timed by its first call only and then left out of the samples,
        # which would otherwise take most of a benchmark's time; its rate includes the warm-up (a lower bound).
        self.once = set()
        for key, f in self.cases.items():
            t = time.perf_counter()
            f()
            took = time.perf_counter() - t
            if took > self.SLOW_S:
                self.once.add(key)
                self.best[key] = self.flops / took / 1e9

    def sample(self, repeats: int = 2) -> None:
        for key, f in self.cases.items():
            if key in self.once:
                continue
            for _ in range(repeats):
                t = time.perf_counter()
                f()
                self.best[key] = max(self.best[key], self.flops / (time.perf_counter() - t) / 1e9)

    def peak(self, precision: str) -> float:
        """The best rate of any library at ``precision`` (the hardware's measured dot peak here)."""
        return max(v for (_, p), v in self.best.items() if p == precision)

    def describe(self) -> str:
        return ", ".join(f"{lib} {p} {v:.{1 if v < 10 else 0}f}{' (timed once)' if (lib, p) in self.once else ''}"
                         for (lib, p), v in self.best.items())


def interleave(contenders: dict, rounds: int, peak: DotPeak | None = None) -> dict[str, list[float]]:
    """``{name: fn}`` each called once per round, in turn; returns ``{name: [seconds per round]}``."""
    times = {name: [] for name in contenders}
    for _ in range(rounds):
        for name, fn in contenders.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
        if peak is not None:
            peak.sample(1)
    return times


def report(rows: list[tuple[str, str, float]], flops_per_item: float, peak: DotPeak, unit: str = "frames") -> None:
    """Print ``(name, precision, items/s)`` rows with GFLOP/s and the fraction of that precision's dot peak."""
    print(f"  dot peak, {peak.n}^2 matmul (GFLOP/s, best seen between rounds): {peak.describe()}")
    print(f"  {'':24s} {unit + '/s':>10s} {'GFLOP/s':>8s} {'of peak':>8s}")
    for name, precision, rate in rows:
        gflops = rate * flops_per_item / 1e9
        print(f"  {name:24s} {rate:10.2f} {gflops:8.0f} {100 * gflops / max(peak.peak(precision), 1e-9):7.0f}%")


def random_batch(rng, b, t, d):
    """A batch of ``b`` random windows of ``t`` steps of ``d``-d features, as the train step takes it."""
    return {
        "feats": rng.normal(size=(b, t, d)).astype(np.float32),
        "prev": (rng.random((b, t - 1, 42)) < 0.2).astype(np.float32),
        "button": rng.integers(0, 8641, b).astype(np.int32),
        "camera": rng.integers(0, 121, b).astype(np.int32),
        "prev_button": rng.integers(0, 8641, b).astype(np.int32),
        "prev_camera": rng.integers(0, 121, b).astype(np.int32),
        "weight": np.where(rng.random(b) < 0.2, 2.0, 1.0).astype(np.float32),  # change steps weigh 2 (the default)
    }
