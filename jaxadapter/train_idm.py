"""Command line of IDM training: fit VPT's inverse dynamics model to labelled recordings (or fine-tune one).

    python -m jaxadapter.train_idm --data DIR --out weights/idm-mine [--init weights/idm-4x] [--epochs 4]
        [--window 32] [--stride 16] [--batch 4] [--lr 1e-3] [--size 64] [--seed 0] [--resume] [--no-progress]

``OUT`` becomes a converted IDM folder after every epoch (``python -m jaxadapter.label --idm OUT`` reads it),
with ``OUT/train/`` holding the checkpoint and ``metrics.jsonl`` (:mod:`jaxadapter.training.idm`). Without
``--init`` the model is :func:`jaxadapter.training.idm.cpu_config` at ``--size`` pixels and ``--window`` frames.
Exit status: 0 done, 2 an ``error:`` line, 130 interrupted (``--resume`` continues after the last epoch).
"""

from __future__ import annotations

import argparse

from .cli import run
from .training import idm as T


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.train_idm", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="folder of labelled recordings (NAME.mp4 + NAME.jsonl)")
    ap.add_argument("--out", required=True, help="output IDM folder")
    ap.add_argument("--init", default=None, help="a converted IDM to start from (fine-tuning)")
    d = T.IDMTrainConfig()
    for name in ("epochs", "window", "stride", "batch", "seed"):
        ap.add_argument(f"--{name}", type=int, default=getattr(d, name))
    ap.add_argument("--lr", type=float, default=d.lr)
    ap.add_argument("--size", type=int, default=64, help="frame size of a new IDM (pixels, square)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    tc = T.IDMTrainConfig(window=args.window, stride=args.stride, batch=args.batch, epochs=args.epochs, lr=args.lr,
                          seed=args.seed)
    cfg = None if args.init else T.cpu_config(img=args.size, window=args.window)
    return run(lambda: T.fit(args.data, args.out, cfg, tc, init=args.init, resume=args.resume,
                             progress=not args.no_progress) and 0, resume_hint="run it again with --resume to continue")


if __name__ == "__main__":
    raise SystemExit(main())
