"""Command line of IDM training: fit VPT's inverse dynamics model to labelled recordings (or fine-tune one).

    python -m jaxadapter.train_idm --data DIR --out weights/idm-mine [--init weights/idm-4x] [--epochs 4]
        [--model cpu|tiny] [--window 32] [--stride 16] [--batch 4] [--lr 1e-3] [--size PIXELS] [--seed 0] [--resume]
        [--no-progress]

``OUT`` becomes a converted IDM folder after every epoch (``python -m jaxadapter.label --idm OUT`` reads it),
with ``OUT/train/`` holding the checkpoint and ``metrics.jsonl`` (:mod:`jaxadapter.training.idm`). Without
``--init`` the model is :func:`jaxadapter.training.idm.cpu_config` (``--model cpu``, 64x64 frames) or
:func:`~jaxadapter.training.idm.tiny_config` (``--model tiny``, 32x32: the recipe's), at ``--size`` pixels when
given, over ``--window`` frames.
Exit status: 0 done, 2 an ``error:`` line, 130 interrupted (``--resume`` continues after the last epoch).
"""

from __future__ import annotations

import argparse

from .args import HelpFormatter, describe, nonneg_int, positive_float, positive_int
from .cli import run, start

MODELS = ("cpu", "tiny")  # jaxadapter.training.idm.cpu_config, tiny_config


def parser() -> argparse.ArgumentParser:
    """The defaults are :class:`jaxadapter.training.idm.IDMTrainConfig`'s (tests/test_cli.py checks them)."""
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.train_idm", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--data", required=True, help="folder of labelled recordings (NAME.mp4 + NAME.jsonl)")
    ap.add_argument("--out", required=True, help="output IDM folder")
    ap.add_argument("--init", default=None, help="a converted IDM to start from (fine-tuning)")
    ap.add_argument("--epochs", type=positive_int, default=4, help="passes over the training windows")
    ap.add_argument("--window", type=positive_int, default=32, help="frames per window (the model's attention span)")
    ap.add_argument("--stride", type=positive_int, default=16, help="a window every STRIDE frames")
    ap.add_argument("--batch", type=positive_int, default=4, help="windows per step")
    ap.add_argument("--seed", type=nonneg_int, default=0, help="seed of the initialisation, split and order")
    ap.add_argument("--lr", type=positive_float, default=1e-3, help="peak learning rate")
    ap.add_argument("--model", choices=sorted(MODELS), default="cpu",
                    help="a new IDM's size: cpu (64x64 frames, hidsize 128) or tiny (32x32, hidsize 64)")
    ap.add_argument("--size", type=positive_int, default=None, help="frame size of a new IDM (pixels, square; "
                    "default the model's)")
    ap.add_argument("--resume", action="store_true", help="continue after the last finished epoch")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

from .training import idm as T  # noqa: E402


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    tc = T.IDMTrainConfig(window=args.window, stride=args.stride, batch=args.batch, epochs=args.epochs, lr=args.lr,
                          seed=args.seed)
    make = {"cpu": T.cpu_config, "tiny": T.tiny_config}[args.model]
    cfg = None if args.init else make(**({"img": args.size} if args.size else {}), window=args.window)
    return run(lambda: T.fit(args.data, args.out, cfg, tc, init=args.init, resume=args.resume,
                             progress=not args.no_progress) and 0, resume_hint="run it again with --resume to continue")


if __name__ == "__main__":
    raise SystemExit(main())
