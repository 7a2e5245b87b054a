#!/usr/bin/env python
"""Is the reader the bottleneck of feature extraction? Decode + preprocess frames/s against encode frames/s.

For each backbone (the demo VPT and demo SigLIP by default; ``--backbone weights/NAME`` for real ones;
``--full`` adds randomly initialised full-size VPT 1x and SigLIP2 B/16-224):

* ``reader``  : ``contractor.load_episode_actions`` + ``iter_episode_frames`` at the size the backbone
  wants (VPT: its input size; SigLIP: as recorded, its encode resizes), one thread (what extraction's decoder thread does): mp4 decode, BGR->RGB, cursor, resize;
* ``encode``  : ``backbone.stream().encode`` over the already decoded chunks (compilation excluded);
* ``extract`` : the whole job (decoder thread + encode + cache writes) into a fresh cache, after a
  first run that compiles every shape;
* ``windows`` : random 128-step windows read back from the memory-mapped cache (the trainer's access).

The reader must run faster than the encoder, or extraction waits on decoding. Recordings are synthetic
(640x360, 20 fps, contractor format) unless ``--data`` names a folder.

    python benchmarks/bench_reader.py [--episodes 2] [--frames 256] [--full | --only-full] [--backbone weights/NAME ...]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def _cfg_json(mod, cfg) -> dict:
    return cfg.to_json() if hasattr(cfg, "to_json") else mod.config_to_dict(cfg)


def random_params(shapes: dict, seed: int = 0) -> dict:
    """Random weights of the right shapes (N(0, 1/fan_in); norms near 1): speed does not depend on values,
    and this is much faster than the models' own ``init`` for full-size networks."""
    from jaxadapter.utils import unflatten

    rng = np.random.default_rng(seed)
    flat = {}
    for k, shape in shapes.items():
        if len(shape) <= 1:
            base = 1.0 if k.endswith("weight") else 0.0
            flat[k] = (base + 0.02 * rng.standard_normal(shape)).astype(np.float32)
        else:
            fan_in = int(np.prod(shape[:-1]))
            flat[k] = (rng.standard_normal(shape) / np.sqrt(fan_in)).astype(np.float32)
    return unflatten(flat)


def make_backbones(tmp: Path, full: bool) -> list[tuple[str, Path]]:
    import dataclasses

    from jaxadapter.backbones import siglip, vpt
    from jaxadapter.backbones.checkpoints import save_converted

    specs = [("vpt-demo", "vpt", vpt, vpt.demo_config()), ("siglip-demo", "siglip", siglip, siglip.demo_config())]
    if full:
        vpt_1x = dataclasses.replace(  # foundation-model-1x: hidsize 1024, width 4, 4 blocks of 16 heads
            vpt.demo_config(), impala_width=4, hidsize=1024, n_recurrence_layers=4, attention_heads=16,
            attention_memory_size=256, timesteps=128,
        )
        specs += [("vpt-1x-random", "vpt", vpt, vpt_1x), ("siglip2-b16-224-random", "siglip", siglip, siglip.SiglipVisionConfig())]
    out = []
    for name, kind, mod, cfg in specs:
        save_converted(tmp / name, kind, _cfg_json(mod, cfg), random_params(mod.param_shapes(cfg)))
        out.append((name, tmp / name))
    return out


def bench_reader(contractor, episodes, size, options, chunk) -> tuple[float, list]:
    chunks, n = [], 0
    t0 = time.perf_counter()
    for ep in episodes:
        contractor.load_episode_actions(ep, options)
        for frames in contractor.iter_episode_frames(ep, size=size, options=options, chunk=chunk):
            chunks.append(frames)
            n += len(frames)
    return n / (time.perf_counter() - t0), chunks


def bench_encode(bb, chunks) -> float:
    bb.stream().encode(chunks[0])  # compile the full chunk shape
    if len(chunks[-1]) != len(chunks[0]):
        bb.stream().encode(chunks[-1])  # and the tail shape
    t0 = time.perf_counter()
    s = bb.stream()
    n = 0
    for c in chunks:
        out = s.encode(c)
        n += len(c)
    np.asarray(out)
    return n / (time.perf_counter() - t0)


def bench_windows(cache_dir, steps=128, draws=2000, seed=0) -> tuple[float, float]:
    from jaxadapter.data.features import open_cache

    cache = open_cache(cache_dir)
    eps = [e for e in cache.episodes if e.length >= steps]
    if not eps:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    nbytes = 0
    t0 = time.perf_counter()
    for _ in range(draws):
        e = eps[rng.integers(len(eps))]
        s = int(rng.integers(e.length - steps + 1))
        w = np.array(e.features[s : s + steps])
        np.array(e.button_class[s : s + steps])
        nbytes += w.nbytes
    dt = time.perf_counter() - t0
    return draws / dt, nbytes / dt / 2**20


HEAD = (f"{'backbone':<24}{'kind':<8}{'input':>9}{'D':>6}{'reader f/s':>12}{'encode f/s':>12}"
        f"{'extract f/s':>13}{'reader/enc':>12}{'windows/s':>11}{'MB/s':>8}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="recordings folder (default: synthetic episodes in a temp folder)")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=256, help="frames per synthetic episode (a multiple of --chunk)")
    ap.add_argument("--backbone", action="append", default=[], help="converted backbone folder (repeatable)")
    ap.add_argument("--full", action="store_true", help="also full-size random VPT 1x and SigLIP2 B/16-224")
    ap.add_argument("--only-full", action="store_true", help="only the full-size ones")
    ap.add_argument("--chunk", type=int, default=64)
    args = ap.parse_args(argv)

    import jax

    from jaxadapter.backbones import load_backbone, reader_size
    from jaxadapter.data import contractor, synthetic
    from jaxadapter.extract import extract

    quiet = lambda *a: None  # noqa: E731
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} cores", flush=True)
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        data = Path(args.data) if args.data else tmp / "data"
        if not args.data:
            t0 = time.perf_counter()
            synthetic.write_dataset(data, episodes=args.episodes, frames=args.frames, seed=0, progress=False)
            print(f"synthetic data: {args.episodes} episodes x {args.frames} frames in {time.perf_counter() - t0:.1f}s")
        # Null rows kept: every chunk is full, so no tail shape compiles in the middle of a measurement.
        options = contractor.ReaderOptions(drop_null=False)
        episodes, problems = contractor.find_episodes(data, options)
        if problems:
            print("problems:", *problems, sep="\n  ")
        warm = tmp / "warm"  # one chunk-long episode: compiles what extraction needs beyond encode
        synthetic.write_dataset(warm, episodes=1, frames=args.chunk, seed=1, progress=False)
        backbones = [(Path(p).name, Path(p)) for p in args.backbone] or make_backbones(tmp, args.full or args.only_full)
        if args.only_full and not args.backbone:
            backbones = [b for b in backbones if "random" in b[0]]
        print(HEAD)
        print("-" * len(HEAD), flush=True)
        for name, path in backbones:
            bb = load_backbone(path)
            size = reader_size(bb)  # None: the frames as recorded (SigLIP resizes them itself, in encode)
            read_fps, chunks = bench_reader(contractor, episodes, size, options, args.chunk)
            enc_fps = bench_encode(bb, chunks)
            del chunks
            extract(bb, warm, tmp / f"warm-{name}", options=options, progress=False, log=quiet, chunk=args.chunk)
            cache = tmp / f"cache-{name}"
            summary = extract(bb, data, cache, options=options, progress=False, log=quiet, chunk=args.chunk)
            ext_fps = summary["frames"] / summary["seconds"]
            win_s, win_mb = bench_windows(cache)
            print(f"{name:<24}{bb.kind:<8}{'x'.join(map(str, size)) if size else 'raw':>9}{bb.feature_dim:>6}{read_fps:>12.1f}{enc_fps:>12.1f}"
                  f"{ext_fps:>13.1f}{read_fps / enc_fps:>11.1f}x{win_s:>11.0f}{win_mb:>8.0f}", flush=True)
        print("(reader/enc > 1: decoding keeps up with encoding; windows: 128-step random reads of the memmapped cache)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
