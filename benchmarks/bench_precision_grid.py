#!/usr/bin/env python
"""End to end at both precisions: the small demo grid (synthetic recordings, the random demo VPT and SigLIP2
backbones, transformer and FiLM adapters) extracted and trained once with ``--precision fp32`` and once with
``--precision bf16``; prints each run's final val CE and the relative difference (the quality bar: within 2%).

    python benchmarks/bench_precision_grid.py [--episodes 5] [--frames 300] [--epochs 2] [--keep DIR]

The same data, backbone weights, seeds and window order for both; each precision extracts into its own cache.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import train as train_cli  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--keep", type=Path, help="work in this folder (kept) instead of a temporary one")
    args = ap.parse_args()
    print("load average before: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))
    with tempfile.TemporaryDirectory() as tmp:
        root = (args.keep or Path(tmp)).resolve()
        data, backbones = train_cli.prepare_demo(root / "data", root / "weights", episodes=args.episodes,
                                                 frames=args.frames, log=lambda *a: None)
        results = {}
        for precision in ("fp32", "bf16"):
            work = root / precision
            work.mkdir(parents=True, exist_ok=True)
            argv = ["--data", str(data), "--compare", "--epochs", str(args.epochs), "--runs", str(work / "runs"),
                    "--name", "grid", "--precision", precision]
            for b in backbones:
                argv += ["--backbone", str(b)]
            cwd = os.getcwd()
            t = time.perf_counter()
            try:
                os.chdir(work)  # the default cache folder is under the working directory: one per precision
                with contextlib.redirect_stdout(io.StringIO()):
                    rc = train_cli.main(argv)
            finally:
                os.chdir(cwd)
            if rc != 0:
                raise SystemExit(f"train.py --precision {precision} failed with exit code {rc}")
            summary = json.loads((work / "runs" / "grid" / "summary.json").read_text())
            results[precision] = {r["name"]: r["epochs"][-1]["val_ce"] for r in summary["runs"]}
            print(f"{precision}: grid done in {time.perf_counter() - t:.0f} s")
    print(f"{'run':<22} {'val CE fp32':>12} {'val CE bf16':>12} {'bf16 vs fp32':>13}")
    worst = 0.0
    for name, ce32 in results["fp32"].items():
        ce16 = results["bf16"][name]
        rel = (ce16 - ce32) / ce32
        worst = max(worst, abs(rel))
        print(f"{name:<22} {ce32:12.4f} {ce16:12.4f} {100 * rel:+12.2f}%")
    print(f"largest |difference| {100 * worst:.2f}% ({'within' if worst <= 0.02 else 'NOT within'} the 2% bar)")
    print("load average after: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
