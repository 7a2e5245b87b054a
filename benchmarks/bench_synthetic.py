"""Speed of the synthetic world (render + mp4 encode) and of the contractor reader (decode + preprocess).

    python benchmarks/bench_synthetic.py [--frames 1200] [--episodes 2] [--one-core]

Prints frames per second for:

* ``synthetic write``: :func:`jaxadapter.synthetic.write_dataset` end to end (simulate, render, encode
  640x360 mp4v, write jsonl), and its parts (simulate only, simulate + render without encoding);
* ``reader NxN``: :func:`jaxadapter.contractor.iter_episode_frames` decoding the written episodes, drawing
  the GUI cursor, resizing (INTER_LINEAR) and converting to RGB, at 128x128 (VPT) and 224x224 (SigLIP), and
  :func:`load_episode_actions` alone.

``--one-core`` pins the process to one CPU (``os.sched_setaffinity``) and sets OpenCV to one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxadapter.data import contractor as C  # noqa: E402
from jaxadapter.data import synthetic as S  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1200)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--one-core", action="store_true")
    args = ap.parse_args(argv)
    import cv2

    if args.one_core:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        cv2.setNumThreads(1)
    n = args.frames * args.episodes
    print(f"cpus {len(os.sched_getaffinity(0))}, cv2 threads {cv2.getNumThreads()}, {args.episodes} x {args.frames} frames")
    for kind in range(3):  # build the shared assets outside the timings
        S._atlas(kind)

    t = time.perf_counter()
    for i in range(args.episodes):
        for _ in S.simulate_episode(0, i, args.frames, render=False):
            pass
    print(f"synthetic simulate only   {n / (time.perf_counter() - t):8.1f} frames/s")
    t = time.perf_counter()
    for i in range(args.episodes):
        for _ in S.simulate_episode(0, i, args.frames):
            pass
    print(f"synthetic simulate+render {n / (time.perf_counter() - t):8.1f} frames/s")

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        eps = S.write_dataset(d, args.episodes, args.frames, seed=0, progress=False)
        print(f"synthetic write (+encode) {n / (time.perf_counter() - t):8.1f} frames/s")
        t = time.perf_counter()
        rows = sum(len(C.load_episode_actions(e)["frame"]) for e in eps)
        print(f"reader actions only       {n / (time.perf_counter() - t):8.1f} lines/s ({rows} of {n} rows kept)")
        for size in (128, 224):
            t = time.perf_counter()
            got = sum(len(c) for e in eps for c in C.iter_episode_frames(e, (size, size)))
            dt = time.perf_counter() - t
            print(f"reader frames {size}x{size}     {n / dt:8.1f} frames/s decoded ({got / dt:.1f} kept frames/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
