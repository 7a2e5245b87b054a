#!/usr/bin/env python
"""SigLIP2-B/16-224 (FixRes) frame encoding speed: jaxadapter's JAX tower vs transformers' SiglipVisionModel.

Four contenders on the same random weights (the HF model is saved, converted with ``convert_checkpoint``
and loaded with ``load_backbone``) and the same uint8 224x224 frames: jax fp32, jax bf16
(``load_backbone(..., precision="bf16")``), transformers fp32 and transformers under
``torch.autocast("cpu", torch.bfloat16)``. PyTorch uses ``torch.set_num_threads(cores)`` and
``torch.inference_mode``, HF's default (sdpa) attention, and the same uint8 -> [-1, 1] normalisation.
Resizing is excluded on both sides (frames are generated at 224x224).

The contenders are timed chunk by chunk, in turn (a chunk of frames through each, then the next chunk),
so a shared or throttled CPU slows all alike; after one warm-up chunk each (JAX compiles there). Prints
frames/s, GFLOP/s and the fraction of the measured dot peak at each one's precision, and the ratios.

    python benchmarks/bench_siglip.py [--frames 48] [--batch 8] [--torch-batch 16] [--layers 12] [--xnn] [--demo]

Each side runs at its own best batch size on 2 cores (JAX 8, PyTorch 16; both bounded-memory).

``--xnn`` compiles the JAX encoder with XLA:CPU's XNNPACK dot kernels
(``xla_cpu_experimental_xnn_fusion_type``, per function, see ``SiglipBackbone.compiler_options``).
``--demo`` times ``siglip.demo_config()`` (JAX only, includes resizing 640x360 frames).
``--preprocess`` times the image preprocessing of raw 640x360 frames (Pillow's resize as HF's PIL processor does
it, the same call transformers' ``Siglip*ImageProcessorPil`` makes, timed beside it) against encoding, per frame:
FixRes B/16-224 (bicubic, bilinear) and NaFlex B/16 at 256 patches (bilinear), ``--layers`` deep (JAX only):

    python benchmarks/bench_siglip.py --preprocess [--layers 12] [--frames 32]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import DotPeak, load, report  # noqa: E402

XNN = {"xla_cpu_experimental_xnn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


def flops_per_frame(cfg) -> float:
    """2 x multiply-adds of the matmuls (patch embedding, encoder, MAP head); softmax/LN/GELU ignored."""
    d, f, n = cfg.hidden_size, cfg.intermediate_size, cfg.num_positions
    k = cfg.patch_size**2 * cfg.num_channels
    layer = 2 * n * (4 * d * d + 2 * d * f) + 2 * 2 * n * n * d  # q/k/v/out, MLP; q k^T and weights @ v
    head = 2 * (n * 2 * d * d + 2 * d * d + 2 * d * f + 2 * n * d)
    return 2 * n * k * d + cfg.num_hidden_layers * layer + head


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


def bench_preprocess(frames_n: int, layers: int, batch: int) -> int:
    """Per frame: preprocessing alone, HF's PIL processor on the same frames, and encode from raw frames."""
    import jax

    from jaxadapter.backbones import siglip

    try:
        import transformers
    except ImportError:
        transformers = None
    print(f"load average before: {load()}")
    frames = np.random.default_rng(0).integers(0, 256, (frames_n, 360, 640, 3), dtype=np.uint8)
    cases = [
        ("FixRes B/16-224, bicubic", siglip.SiglipVisionConfig(num_hidden_layers=layers), {}),
        ("FixRes B/16-224, bilinear", siglip.SiglipVisionConfig(num_hidden_layers=layers), {"resample": "bilinear"}),
        ("NaFlex B/16, 256 patches, bilinear", siglip.Siglip2VisionConfig(num_hidden_layers=layers), {}),
        ("demo_config() 96x96, bicubic", siglip.demo_config(), {}),
    ]
    for name, cfg, change in cases:
        pre = dataclasses.replace(siglip.default_preprocessing(cfg), **change)
        bb = siglip.SiglipBackbone(siglip.KIND_OF[type(cfg)], cfg, siglip.init(jax.random.PRNGKey(0), cfg),
                                   batch_size=batch, preprocessing=pre)
        bb.encode(frames[:batch])  # compile
        t = time.perf_counter()
        resized = siglip._resize_for(frames, cfg, pre)
        pre_s = (time.perf_counter() - t) / frames_n
        hf_s = float("nan")
        if transformers is not None:
            cls = getattr(transformers, pre.processor + "Pil", None) or getattr(transformers, pre.processor)
            kw = {"size": {"height": pre.size[0], "width": pre.size[1]}} if pre.size else {"max_num_patches": pre.max_num_patches}
            proc = cls(resample=pre.pil_filter, **kw)
            t = time.perf_counter()
            proc(images=list(frames), return_tensors="np")
            hf_s = (time.perf_counter() - t) / frames_n
        t = time.perf_counter()
        bb.encode(frames)
        enc_s = (time.perf_counter() - t) / frames_n
        t = time.perf_counter()
        bb.encode(resized)
        tower_s = (time.perf_counter() - t) / frames_n
        print(f"  {name} ({layers if cfg.num_hidden_layers == layers else cfg.num_hidden_layers} layers): preprocess "
              f"{pre_s * 1e3:.2f} ms/frame (HF's PIL processor {hf_s * 1e3:.2f}); encode from raw 640x360 "
              f"{enc_s * 1e3:.1f} ms/frame, from resized frames {tower_s * 1e3:.1f}; preprocessing "
              f"{pre_s / enc_s:.1%} of encode")
    print(f"load average after: {load()}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames per timed run (default 48)")
    ap.add_argument("--batch", type=int, default=8, help="frames per JAX forward call (default 8)")
    ap.add_argument("--torch-batch", type=int, default=16, help="frames per PyTorch forward call (default 16)")
    ap.add_argument("--layers", type=int, default=12, help="encoder depth (12 = real B/16)")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads (default: all cores)")
    ap.add_argument("--xnn", action="store_true", help="JAX with XNNPACK dot kernels")
    ap.add_argument("--demo", action="store_true", help="time demo_config() instead")
    ap.add_argument("--preprocess", action="store_true", help="time preprocessing of raw frames beside encoding")
    args = ap.parse_args(argv)
    if args.demo:
        return bench_demo(args.frames * 4)
    if args.preprocess:
        return bench_preprocess(args.frames, args.layers, args.batch)

    import jax
    import torch
    from transformers import SiglipVisionConfig as HFConfig
    from transformers import SiglipVisionModel

    from jaxadapter import load_backbone
    from jaxadapter.backbones import siglip
    from jaxadapter.backbones.checkpoints import save_converted

    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    print(f"load average before: {load()}")
    hf = SiglipVisionModel(HFConfig(num_hidden_layers=args.layers)).eval()
    with tempfile.TemporaryDirectory() as tmp:
        hf.save_pretrained(os.path.join(tmp, "hf"))
        kind, config, params, _ = siglip.convert_checkpoint(os.path.join(tmp, "hf"))
        save_converted(os.path.join(tmp, "jax"), kind, config, params)
        del params
        bbs = {p: load_backbone(os.path.join(tmp, "jax"), precision=p) for p in ("fp32", "bf16")}
    for bb in bbs.values():
        bb.batch_size = args.batch
        if args.xnn:
            bb.compiler_options = XNN
    cfg = bbs["fp32"].config
    frames = np.random.default_rng(0).integers(0, 256, (args.frames, 224, 224, 3), dtype=np.uint8)

    def torch_encode(x_u8, autocast):
        outs = []
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            for s in range(0, len(x_u8), args.torch_batch):
                x = torch.from_numpy(x_u8[s : s + args.torch_batch]).permute(0, 3, 1, 2).float()
                outs.append(hf(pixel_values=(x / 255.0 - 0.5) / 0.5).pooler_output.float().numpy())
        return np.concatenate(outs)

    contenders = {
        "jax fp32": ("fp32", bbs["fp32"].encode),
        "jax bf16": ("bf16", bbs["bf16"].encode),
        "transformers fp32": ("fp32", lambda x: torch_encode(x, False)),
        "transformers autocast": ("bf16", lambda x: torch_encode(x, True)),
    }
    chunk_n = max(args.batch, args.torch_batch)
    compile_s = {}
    for name, (_, fn) in contenders.items():
        t = time.perf_counter()
        fn(frames[:chunk_n])
        compile_s[name] = time.perf_counter() - t
    peak = DotPeak()

    seconds = {name: 0.0 for name in contenders}
    feats = {name: [] for name in contenders}
    for s in range(0, args.frames, chunk_n):
        chunk = frames[s : s + chunk_n]
        for name, (_, fn) in contenders.items():
            t = time.perf_counter()
            feats[name].append(fn(chunk))
            seconds[name] += time.perf_counter() - t
        peak.sample(1)
    fps = {name: args.frames / v for name, v in seconds.items()}
    feats = {name: np.concatenate(v) for name, v in feats.items()}
    ref = feats["transformers fp32"]
    err = float(np.abs(feats["jax fp32"] - ref).max() / np.abs(ref).max())

    def cosine_min(a, b):
        return float(np.min(np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))))

    flops = flops_per_frame(cfg)
    opts = " (XNNPACK dots)" if args.xnn else ""
    print(f"SigLIP2-B/16-224 FixRes, {cfg.num_hidden_layers} layers, {bbs['fp32'].num_params / 1e6:.1f}M params, "
          f"{args.frames} frames, batches jax {args.batch} / torch {args.torch_batch}, {os.cpu_count()} cores, "
          f"{args.threads} torch threads; jax {jax.__version__}{opts}, torch {torch.__version__} "
          f"({torch.backends.cpu.get_cpu_capability()}); {flops / 1e9:.1f} GFLOP/frame")
    print(f"  first batch incl. compile: jax fp32 {compile_s['jax fp32']:.1f} s, jax bf16 {compile_s['jax bf16']:.1f} s")
    report([(name, p, fps[name]) for name, (p, _) in contenders.items()], flops, peak)
    print(f"  pooled rel. error jax fp32 vs transformers fp32: {err:.1e}; cosine min jax bf16 vs jax fp32 "
          f"{cosine_min(feats['jax bf16'], feats['jax fp32']):.5f}, transformers autocast vs fp32 "
          f"{cosine_min(feats['transformers autocast'], ref):.5f}")
    print(f"  ratios: jax fp32 / transformers fp32 {fps['jax fp32'] / fps['transformers fp32']:.2f}x;  jax bf16 / "
          f"transformers autocast {fps['jax bf16'] / fps['transformers autocast']:.2f}x;  jax bf16 / transformers fp32 "
          f"{fps['jax bf16'] / fps['transformers fp32']:.2f}x")
    print(f"load average after: {load()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
