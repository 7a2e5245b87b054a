"""VPT-1x encoding speed: jaxadapter (JAX, XLA:CPU) against the PyTorch reference on the same frames.

Both run fp32 in chunks of 128 frames carrying the transformer state, PyTorch with ``torch.set_num_threads``
equal to the cores. Prints frames/s of each, the ratio, FLOPs per frame and how they compare with a measured
sgemm peak. The weights are random (the released shapes); the outputs of the two are compared as a check.

    python benchmarks/bench_vpt.py [--frames 256] [--chunk 128] [--repeats 3]

Other processes on the machine skew the numbers: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from jaxadapter.backbones import vpt  # noqa: E402
from tests.reference import vpt_torch as R  # noqa: E402


def flops_per_frame(cfg: vpt.VPTConfig, chunk: int) -> dict[str, float]:
    """Multiply-adds x 2 of one frame (convs, dense layers, attention at a chunk of ``chunk`` frames)."""
    h, w, c = cfg.img_shape
    conv = 0.0
    for co in cfg.chans:
        conv += 2 * 9 * c * co * h * w  # firstconv at the stack's input resolution
        h, w = (h + 1) // 2, (w + 1) // 2
        conv += 2 * 2 * 2 * 9 * co * co * h * w  # 2 blocks x 2 convs after pooling
        c = co
    d = cfg.hidsize
    dense = 2 * (c * h * w * 256 + 256 * d + d * d)  # cnn.dense, img_process.linear, lastlayer
    keys = cfg.maxlen + chunk
    per_block = 2 * (4 * d * d + d * vpt.N_BASIS * cfg.attention_heads)  # q, k, v, proj, r_layer
    per_block += 2 * 2 * d * keys  # q k^T and a v over maxlen + chunk keys
    per_block += 2 * 2 * d * d * cfg.pointwise_ratio if cfg.use_pointwise_layer else 0
    return {"cnn": conv, "dense": dense, "transformer": per_block * cfg.n_recurrence_layers}


class SgemmPeak:
    """Best sgemm rate seen (JAX and numpy, fp32 n x n); sampled between the model runs so it sees the same load."""

    def __init__(self, n: int = 2048):
        self.n = n
        self.a = np.random.default_rng(0).standard_normal((n, n), np.float32)
        self.aj = jnp.asarray(self.a)
        self.f = jax.jit(lambda x: x @ x)
        self.f(self.aj).block_until_ready()
        self.best = {"jax": 0.0, "numpy": 0.0}

    def sample(self, repeats: int = 3) -> None:
        flops = 2 * self.n**3
        for _ in range(repeats):
            t = time.perf_counter()
            self.f(self.aj).block_until_ready()
            self.best["jax"] = max(self.best["jax"], flops / (time.perf_counter() - t) / 1e9)
            t = time.perf_counter()
            self.a @ self.a
            self.best["numpy"] = max(self.best["numpy"], flops / (time.perf_counter() - t) / 1e9)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"cores {os.cpu_count()}, torch threads {args.threads}, jax {jax.__version__}, torch {torch.__version__}")
    print("load average before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))

    with tempfile.TemporaryDirectory() as d:
        mp, wp = R.write_released_files(d, "vpt-1x-random", R.KWARGS_1X, R.PI_HEAD_1X, seed=0)
        cfg_json, params, _ = vpt.convert_checkpoint(mp, wp)
        policy = R.load_policy(mp, wp)
    cfg = vpt.VPTConfig.from_json(cfg_json)
    bb = vpt.VPTBackbone(cfg, params, chunk=args.chunk)
    print(f"VPT-1x: {bb.num_params:,} parameters")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (args.frames, *cfg.img_shape), dtype=np.uint8)

    t = time.perf_counter()
    bb.encode(frames[: args.chunk])  # compile
    print(f"jax compile + first chunk: {time.perf_counter() - t:.1f}s")

    def run_torch():
        state = policy.initial_state(1)
        outs = []
        with torch.no_grad():
            for s in range(0, args.frames, args.chunk):
                x = torch.from_numpy(frames[None, s : s + args.chunk])
                latent, state = policy.net(x, torch.zeros(x.shape[:2], dtype=torch.bool), state)
                outs.append(latent[0].numpy())
        return np.concatenate(outs)

    with torch.no_grad():
        policy.net(torch.from_numpy(frames[None, :8]), torch.zeros((1, 8), dtype=torch.bool), policy.initial_state(1))
    peak = SgemmPeak()
    jax_times, torch_times = [], []
    for _ in range(args.repeats):  # interleaved so all three see the same background load
        t = time.perf_counter()
        got = bb.encode(frames)
        jax_times.append(time.perf_counter() - t)
        t = time.perf_counter()
        want = run_torch()
        torch_times.append(time.perf_counter() - t)
        peak.sample()
    err = float(np.abs(got - want).max() / np.abs(want).max())

    fps_jax, fps_torch = args.frames / min(jax_times), args.frames / min(torch_times)
    fl = flops_per_frame(cfg, args.chunk)
    total = sum(fl.values())
    peak = peak.best
    print(f"frames {args.frames}, chunk {args.chunk}, best of {args.repeats}")
    print(f"jax     {fps_jax:7.1f} frames/s   (runs: {', '.join(f'{args.frames / x:.1f}' for x in jax_times)})")
    print(f"torch   {fps_torch:7.1f} frames/s   (runs: {', '.join(f'{args.frames / x:.1f}' for x in torch_times)})")
    paired = sorted(tt / tj for tj, tt in zip(jax_times, torch_times))
    print(f"ratio   {fps_jax / fps_torch:7.2f} x   best vs best (latent rel. error jax vs torch {err:.1e})")
    print(f"paired  {float(np.median(paired)):7.2f} x   median of the per-repeat ratios ({', '.join(f'{r:.2f}' for r in paired)})")
    print(
        f"FLOPs/frame {total / 1e9:.2f} G (cnn {fl['cnn'] / 1e9:.2f}, dense {fl['dense'] / 1e9:.3f}, "
        f"transformer {fl['transformer'] / 1e9:.3f})"
    )
    print(f"sgemm peak (2048^2, best seen between runs): jax {peak['jax']:.0f} GFLOP/s, numpy {peak['numpy']:.0f} GFLOP/s")
    best = max(peak.values())
    for name, fps in (("jax", fps_jax), ("torch", fps_torch)):
        print(f"{name:6s} {fps * total / 1e9:6.0f} GFLOP/s = {100 * fps * total / 1e9 / best:4.0f}% of the sgemm peak")
    print("load average after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
