"""Command line of the synthetic world: write contractor-format recordings (``NAME.mp4`` + ``NAME.jsonl``).

    python -m jaxadapter.synthetic --out DIR --episodes N --frames T --seed S

The world itself is :mod:`jaxadapter.data.synthetic`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .cli import run
from .data.synthetic import write_dataset
from .errors import JaxAdapterError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.synthetic", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, help="folder to write NAME.mp4 + NAME.jsonl pairs into")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--frames", type=int, default=1200, help="frames per episode (20 per second)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--segment-frames", type=int, default=None, help="split episodes into segments of this many frames")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.episodes < 0 or args.frames <= 0:
        ap.error(f"--episodes must be >= 0 and --frames > 0, got {args.episodes} and {args.frames}")
    if args.segment_frames is not None and args.segment_frames <= 0:
        ap.error(f"--segment-frames must be > 0, got {args.segment_frames}")
    return run(lambda: _write(args))


def _write(args) -> int:
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise JaxAdapterError(f"{args.out}: is a file; --out names the folder to write the recordings into")
    eps = write_dataset(args.out, args.episodes, args.frames, args.seed, not args.no_progress, args.segment_frames)
    print(f"{len(eps)} episode(s) of {args.frames} frames in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
