#!/usr/bin/env python
"""SigLIP2-B/16-224 (FixRes) frame encoding speed: jaxadapter's JAX tower vs transformers' SiglipVisionModel.

Both get random weights (the same ones: the HF model is converted with ``convert_checkpoint``) and the same
uint8 frames, fp32, PyTorch with ``torch.set_num_threads(cores)`` under ``torch.inference_mode``. JAX time
includes the in-jit uint8 -> [-1, 1] normalisation; both exclude resizing (frames are generated at 224x224).
Prints frames/s of each, the ratio, the model's FLOPs per frame and a measured fp32 matmul peak.

    python benchmarks/bench_siglip.py [--frames 64] [--batch 32] [--layers 12]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def flops_per_frame(cfg) -> float:
    """Multiply-adds x 2 of the matmuls (patch embedding, encoder, MAP head); softmax/LN/GELU ignored."""
    d, f, n = cfg.hidden_size, cfg.intermediate_size, cfg.num_positions
    k = cfg.patch_size**2 * cfg.num_channels
    layer = 2 * n * (4 * d * d + 2 * d * f) + 2 * 2 * n * n * d  # qkv+out, mlp; q k^T and a v
    head = 2 * (n * 2 * d * d + 2 * d * d + 2 * d * f + 2 * n * d)
    return 2 * n * k * d + cfg.num_hidden_layers * layer + head


def matmul_peak_gflops(size: int = 1024, reps: int = 10) -> float:
    import jax
    import jax.numpy as jnp

    a = jnp.asarray(np.random.default_rng(0).standard_normal((size, size), np.float32))
    f = jax.jit(lambda x, y: x @ y)
    f(a, a).block_until_ready()
    t = time.perf_counter()
    for _ in range(reps):
        out = f(a, a)
    out.block_until_ready()
    return 2 * size**3 * reps / (time.perf_counter() - t) / 1e9


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=64, help="frames per timed run (default 64)")
    ap.add_argument("--batch", type=int, default=32, help="frames per forward call (default 32)")
    ap.add_argument("--layers", type=int, default=12, help="encoder depth (12 = real B/16)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    args = ap.parse_args(argv)

    import jax
    import torch
    from transformers import SiglipVisionConfig as HFConfig
    from transformers import SiglipVisionModel

    from jaxadapter import load_backbone, siglip
    from jaxadapter.convert import save_converted

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    hf = SiglipVisionModel(HFConfig(num_hidden_layers=args.layers)).eval()
    with tempfile.TemporaryDirectory() as tmp:
        hf.save_pretrained(os.path.join(tmp, "hf"))
        kind, config, params, _ = siglip.convert_checkpoint(os.path.join(tmp, "hf"))
        save_converted(os.path.join(tmp, "jax"), kind, config, params)
        bb = load_backbone(os.path.join(tmp, "jax"))
    bb.batch_size = args.batch
    cfg = bb.config
    frames = np.random.default_rng(0).integers(0, 256, (args.frames, 224, 224, 3), dtype=np.uint8)

    # JAX: first call compiles; time the second.
    t = time.perf_counter()
    bb.encode(frames[: args.batch])
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    feats_jax = bb.encode(frames)
    jax_fps = args.frames / (time.perf_counter() - t)

    # PyTorch: same frames, same normalisation, one warm-up batch.
    def torch_encode(x_u8):
        outs = []
        with torch.inference_mode():
            for s in range(0, len(x_u8), args.batch):
                x = torch.from_numpy(x_u8[s : s + args.batch]).permute(0, 3, 1, 2).float()
                outs.append(hf(pixel_values=(x / 255.0 - 0.5) / 0.5).pooler_output.numpy())
        return np.concatenate(outs)

    torch_encode(frames[: args.batch])
    t = time.perf_counter()
    feats_torch = torch_encode(frames)
    torch_fps = args.frames / (time.perf_counter() - t)

    err = float(np.abs(feats_jax - feats_torch).max() / np.abs(feats_torch).max())
    flops = flops_per_frame(cfg)
    peak = matmul_peak_gflops()
    print(f"SigLIP2-B/16-224 FixRes, {cfg.num_hidden_layers} layers, {bb.num_params / 1e6:.1f}M params, "
          f"{args.frames} frames, batch {args.batch}, {args.threads} torch threads, jax {jax.__version__}, "
          f"torch {torch.__version__}")
    print(f"  jax   : {jax_fps:8.2f} frames/s  (first call incl. compile {compile_s:.1f} s)")
    print(f"  torch : {torch_fps:8.2f} frames/s")
    print(f"  ratio jax/torch: {jax_fps / torch_fps:.2f}   pooled rel. error vs torch: {err:.1e}")
    print(f"  {flops / 1e9:.1f} GFLOP/frame -> jax {jax_fps * flops / 1e9:.0f} GFLOP/s, torch "
          f"{torch_fps * flops / 1e9:.0f} GFLOP/s; measured jit matmul peak (1024^3 fp32) {peak:.0f} GFLOP/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
