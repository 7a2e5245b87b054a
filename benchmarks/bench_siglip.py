#!/usr/bin/env python
"""SigLIP2-B/16-224 (FixRes) frame encoding speed: jaxadapter's JAX tower vs transformers' SiglipVisionModel.

Both run the same random weights (the HF model is saved, converted with ``convert_checkpoint`` and loaded
with ``load_backbone``) on the same uint8 224x224 frames, fp32; PyTorch uses ``torch.set_num_threads(cores)``
and ``torch.inference_mode``, HF's default (sdpa) attention, and the same uint8 -> [-1, 1] normalisation.
Resizing is excluded on both sides (frames are generated at 224x224).

The two are timed chunk by chunk, alternating (a chunk of frames through JAX, then the same frames through
PyTorch), so a shared or throttled CPU slows both alike; after one warm-up chunk each (JAX compiles there). Prints frames/s
of each, the ratio, the model's matmul FLOPs per frame and a measured fp32 matmul rate for scale.

    python benchmarks/bench_siglip.py [--frames 96] [--batch 8] [--torch-batch 16] [--layers 12] [--xnn] [--demo]

Each side runs at its own best batch size on 2 cores (JAX 8, PyTorch 16; both bounded-memory).

``--xnn`` compiles the JAX encoder with XLA:CPU's XNNPACK dot kernels
(``xla_cpu_experimental_xnn_fusion_type``, per function, see ``SiglipBackbone.compiler_options``).
``--demo`` times ``siglip.demo_config()`` (JAX only, includes resizing 640x360 frames).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

XNN = {"xla_cpu_experimental_xnn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


def flops_per_frame(cfg) -> float:
    """2 x multiply-adds of the matmuls (patch embedding, encoder, MAP head); softmax/LN/GELU ignored."""
    d, f, n = cfg.hidden_size, cfg.intermediate_size, cfg.num_positions
    k = cfg.patch_size**2 * cfg.num_channels
    layer = 2 * n * (4 * d * d + 2 * d * f) + 2 * 2 * n * n * d  # q/k/v/out, MLP; q k^T and weights @ v
    head = 2 * (n * 2 * d * d + 2 * d * d + 2 * d * f + 2 * n * d)
    return 2 * n * k * d + cfg.num_hidden_layers * layer + head


def matmul_gflops(size: int = 2048, reps: int = 5) -> tuple[float, float]:
    """fp32 ``size^3`` matmul rate of jitted JAX and of torch (GFLOP/s, best of ``reps``)."""
    import jax
    import torch

    a = np.random.default_rng(0).standard_normal((size, size), np.float32)
    aj, at = jax.numpy.asarray(a), torch.from_numpy(a)
    f = jax.jit(lambda x, y: x @ y)
    f(aj, aj).block_until_ready()
    best_j = best_t = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        f(aj, aj).block_until_ready()
        best_j = min(best_j, time.perf_counter() - t)
        t = time.perf_counter()
        at @ at
        best_t = min(best_t, time.perf_counter() - t)
    return 2 * size**3 / best_j / 1e9, 2 * size**3 / best_t / 1e9


def bench_demo(frames_n: int) -> int:
    from jaxadapter.backbones import siglip

    bb = siglip.SiglipBackbone.random(siglip.demo_config())
    frames = np.random.default_rng(0).integers(0, 256, (frames_n, 360, 640, 3), dtype=np.uint8)
    bb.encode(frames[: bb.batch_size])
    t = time.perf_counter()
    bb.encode(frames)
    fps = frames_n / (time.perf_counter() - t)
    print(f"demo_config {bb}: {fps:.0f} frames/s on 640x360 uint8 frames (resize included)")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=96, help="frames per timed run (default 96)")
    ap.add_argument("--batch", type=int, default=8, help="frames per JAX forward call (default 8)")
    ap.add_argument("--torch-batch", type=int, default=16, help="frames per PyTorch forward call (default 16)")
    ap.add_argument("--layers", type=int, default=12, help="encoder depth (12 = real B/16)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    ap.add_argument("--xnn", action="store_true", help="JAX with XNNPACK dot kernels")
    ap.add_argument("--demo", action="store_true", help="time demo_config() instead")
    args = ap.parse_args(argv)
    if args.demo:
        return bench_demo(args.frames * 4)

    import jax
    import torch
    from transformers import SiglipVisionConfig as HFConfig
    from transformers import SiglipVisionModel

    from jaxadapter import load_backbone
    from jaxadapter.backbones import siglip
    from jaxadapter.backbones.checkpoints import save_converted

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    hf = SiglipVisionModel(HFConfig(num_hidden_layers=args.layers)).eval()
    with tempfile.TemporaryDirectory() as tmp:
        hf.save_pretrained(os.path.join(tmp, "hf"))
        kind, config, params, _ = siglip.convert_checkpoint(os.path.join(tmp, "hf"))
        save_converted(os.path.join(tmp, "jax"), kind, config, params)
        del params
        bb = load_backbone(os.path.join(tmp, "jax"))
    bb.batch_size = args.batch
    if args.xnn:
        bb.compiler_options = XNN
    cfg = bb.config
    frames = np.random.default_rng(0).integers(0, 256, (args.frames, 224, 224, 3), dtype=np.uint8)

    def torch_encode(x_u8):
        outs = []
        with torch.inference_mode():
            for s in range(0, len(x_u8), args.torch_batch):
                x = torch.from_numpy(x_u8[s : s + args.torch_batch]).permute(0, 3, 1, 2).float()
                outs.append(hf(pixel_values=(x / 255.0 - 0.5) / 0.5).pooler_output.numpy())
        return np.concatenate(outs)

    chunk_n = max(args.batch, args.torch_batch)
    t = time.perf_counter()
    bb.encode(frames[:chunk_n])
    compile_s = time.perf_counter() - t
    torch_encode(frames[:chunk_n])

    t_jax = t_torch = 0.0
    feats_jax, feats_torch = [], []
    for s in range(0, args.frames, chunk_n):
        chunk = frames[s : s + chunk_n]
        t = time.perf_counter()
        feats_jax.append(bb.encode(chunk))
        t_jax += time.perf_counter() - t
        t = time.perf_counter()
        feats_torch.append(torch_encode(chunk))
        t_torch += time.perf_counter() - t
    jax_fps, torch_fps = args.frames / t_jax, args.frames / t_torch
    feats_jax, feats_torch = np.concatenate(feats_jax), np.concatenate(feats_torch)
    err = float(np.abs(feats_jax - feats_torch).max() / np.abs(feats_torch).max())

    flops = flops_per_frame(cfg)
    mm_jax, mm_torch = matmul_gflops()
    opts = " (XNNPACK dots)" if args.xnn else ""
    print(f"SigLIP2-B/16-224 FixRes, {cfg.num_hidden_layers} layers, {bb.num_params / 1e6:.1f}M params, "
          f"{args.frames} frames, batches jax {args.batch} / torch {args.torch_batch}, {os.cpu_count()} cores, {args.threads} torch threads; "
          f"jax {jax.__version__}{opts}, torch {torch.__version__}")
    print(f"  jax   : {jax_fps:7.2f} frames/s   (first batch incl. compile {compile_s:.1f} s)")
    print(f"  torch : {torch_fps:7.2f} frames/s")
    print(f"  ratio jax/torch: {jax_fps / torch_fps:.2f}    pooled rel. error jax vs torch: {err:.1e}")
    print(f"  {flops / 1e9:.1f} GFLOP/frame -> jax {jax_fps * flops / 1e9:.0f} GFLOP/s, torch "
          f"{torch_fps * flops / 1e9:.0f} GFLOP/s; 2048^3 fp32 matmul alone: jax {mm_jax:.0f}, torch {mm_torch:.0f} GFLOP/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
