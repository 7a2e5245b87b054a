"""Command line of the synthetic world: write contractor-format recordings (``NAME.mp4`` + ``NAME.jsonl``).

    python -m jaxadapter.synthetic --out DIR --episodes N --frames T --seed S

The world itself is :mod:`jaxadapter.data.synthetic`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from .args import HelpFormatter, describe, nonneg_int, positive_int
from .cli import run, start


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.synthetic", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--out", required=True, help="folder to write NAME.mp4 + NAME.jsonl pairs into")
    ap.add_argument("--episodes", type=nonneg_int, default=4, help="episodes to write")
    ap.add_argument("--frames", type=positive_int, default=1200, help="frames per episode (20 per second)")
    ap.add_argument("--seed", type=nonneg_int, default=0, help="the world's seed (the same seed, the same files)")
    ap.add_argument("--segment-frames", type=positive_int, default=None,
                    help="split episodes into segments of this many frames")
    ap.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                    help="episodes written at a time, each by a process of its own (default: the CPU count)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

from .data.synthetic import write_dataset  # noqa: E402
from .errors import JaxAdapterError  # noqa: E402


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return run(lambda: _write(args))


def _write(args) -> int:
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise JaxAdapterError(f"{args.out}: is a file; --out names the folder to write the recordings into")
    eps = write_dataset(args.out, args.episodes, args.frames, args.seed, not args.no_progress, args.segment_frames,
                        args.workers)
    print(f"{len(eps)} episode(s) of {args.frames} frames in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
