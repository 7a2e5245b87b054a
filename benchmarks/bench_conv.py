#!/usr/bin/env python
"""A 3x3 stride-1 convolution (VPT's ImpalaCNN shape) as XLA:CPU runs it, and as matmuls, in fp32 and bf16.

VPT-1x spends 97% of its FLOPs in these convolutions. XLA:CPU's bf16 convolution is no faster than its fp32
one, so bf16 only pays in the CNN if the convolution becomes dots. Candidates, each at fp32 and bf16
(operands; float32 accumulation), with VPT's compiler options (YNNPACK dots, Eigen convolutions) and the
defaults:

* ``conv``     ``lax.conv_general_dilated`` (what ``vpt.py`` uses);
* ``dot9``     sum over the 9 taps of (shifted input) @ W[dy, dx];
* ``wcat``     the 3 width-shifted inputs concatenated on channels (3x copy), one dot with K = 3C and N = 3Co,
  and a sum of the 3 height-shifted slices of the product;
* ``im2col``   the 9 shifted inputs concatenated (9x copy), one dot with K = 9C;
* ``patches``  ``lax.conv_general_dilated_patches`` then one dot.

    python benchmarks/bench_conv.py [--batch 4] [--size 64] [--cin 64] [--cout 64] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

F32, BF16 = jnp.float32, jnp.bfloat16
VPT_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"}


def _pad(x, dt):
    return jnp.pad(x.astype(dt), ((0, 0), (1, 1), (1, 1), (0, 0)))


def conv(x, w, dt):
    return jax.lax.conv_general_dilated(x.astype(dt), w.astype(dt), (1, 1), ((1, 1), (1, 1)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=F32)


def dot9(x, w, dt):
    _, h, wd, _ = x.shape
    xp, y = _pad(x, dt), 0.0
    for dy in range(3):
        for dx in range(3):
            y = y + jnp.einsum("nhwc,co->nhwo", xp[:, dy:dy + h, dx:dx + wd], w[dy, dx].astype(dt),
                               preferred_element_type=F32)
    return y


def wcat(x, w, dt):
    _, h, wd, c = x.shape
    xp = _pad(x, dt)
    x3 = jnp.concatenate([xp[:, :, dx:dx + wd] for dx in range(3)], axis=-1)  # [N, H+2, W, 3C]
    w3 = w.reshape(3, 3 * c, -1).transpose(1, 0, 2).astype(dt)  # [3C, 3 (dy), Co]
    z = jnp.einsum("nhwc,cko->nhwko", x3, w3, preferred_element_type=F32)
    return z[:, 0:h, :, 0] + z[:, 1:h + 1, :, 1] + z[:, 2:h + 2, :, 2]


def im2col(x, w, dt):
    _, h, wd, c = x.shape
    xp = _pad(x, dt)
    x9 = jnp.concatenate([xp[:, dy:dy + h, dx:dx + wd] for dy in range(3) for dx in range(3)], axis=-1)
    return jnp.einsum("nhwc,co->nhwo", x9, w.reshape(9 * c, -1).astype(dt), preferred_element_type=F32)


def patches(x, w, dt):
    c = x.shape[-1]
    p = jax.lax.conv_general_dilated_patches(x.astype(dt), (3, 3), (1, 1), ((1, 1), (1, 1)),
                                             dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jnp.einsum("nhwc,co->nhwo", p, w.transpose(2, 0, 1, 3).reshape(c * 9, -1).astype(dt),
                      preferred_element_type=F32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4, help="frames (VPT runs its CNN 4 frames at a time)")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--cin", type=int, default=64)
    ap.add_argument("--cout", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    print(f"jax {jax.__version__} ({jax.default_backend()}), load average before {os.getloadavg()}")
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((args.batch, args.size, args.size, args.cin)), F32)
    w = jnp.asarray(rng.standard_normal((3, 3, args.cin, args.cout)) * 0.1, F32)
    flops = 2 * 9 * args.batch * args.size**2 * args.cin * args.cout
    ref = conv(x, w, F32)
    fns = {}
    for f in (conv, dot9, wcat, im2col, patches):
        for dt in (F32, BF16):
            for label, opts in (("vpt-opts", VPT_OPTIONS), ("default", None)):
                fn = jax.jit(lambda x, w, f=f, dt=dt: f(x, w, dt), compiler_options=opts)
                y = fn(x, w).block_until_ready()
                err = float(jnp.abs(y - ref).max() / jnp.abs(ref).max())
                fns[(f.__name__, jnp.dtype(dt).name, label)] = (fn, err)
    best = {k: 0.0 for k in fns}
    for _ in range(args.rounds):  # interleaved: every candidate once per round
        for k, (fn, _) in fns.items():
            t = time.perf_counter()
            fn(x, w).block_until_ready()
            best[k] = max(best[k], flops / (time.perf_counter() - t) / 1e9)
    print(f"3x3 conv {args.batch}x{args.size}x{args.size}x{args.cin} -> {args.cout}: {flops / 1e9:.2f} GFLOP")
    for k, (_, err) in fns.items():
        print(f"  {k[0]:8s} {k[1]:9s} {k[2]:9s} {best[k]:7.1f} GFLOP/s   rel. error vs fp32 conv {err:.1e}")
    print(f"load average after {os.getloadavg()}")


if __name__ == "__main__":
    main()
