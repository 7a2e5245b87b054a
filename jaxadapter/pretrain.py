"""Command line of pretraining: a tower trained here becomes a backbone folder like a converted one.

    python -m jaxadapter.pretrain vpt --data DIR --out weights/NAME [--init weights/vpt-1x] [--model demo|tiny]
        [--size PIXELS] [--epochs 4] [--batch 4] [--lr 1e-3] [--seed 0] [--val-fraction 0.2]
        [--resume | --overwrite] [--no-progress] [reader options]

``vpt``: behaviour cloning of VPT's policy over whole episodes (:mod:`jaxadapter.training.pretrain_vpt`) on
recordings with their own labels or with the ones ``python -m jaxadapter.label`` inferred. ``OUT`` is, after
every epoch, a VPT folder ``load_backbone`` reads (``config.json`` + ``params.safetensors``) holding also the
released pair ``NAME.model`` + ``NAME.weights`` (NAME: the folder's name) and ``OUT/train/`` (checkpoint,
``metrics.jsonl`` with the validation NLL per head). A new tower is :func:`jaxadapter.backbones.vpt.demo_config`
(``--model demo``, 64x64 frames) or :func:`jaxadapter.training.pretrain_vpt.tiny_config` (``--model tiny``,
16x16), at ``--size`` pixels when given; ``--init`` fine-tunes a VPT folder instead.
A folder with a run in it is continued with ``--resume`` (after its last finished epoch, as an uninterrupted
run would) or started again with ``--overwrite`` (its train/ files removed, the rest replaced as written).

    python -m jaxadapter.pretrain siglip2 --data DIR --out weights/NAME [--init weights/demo-siglip2]
        [--epochs 10] [--batch 64] [--lr 1e-3] [--stride 4] [--seed 0] [--val-fraction 0.2]
        [--resume | --overwrite] [--no-progress]

``siglip2``: SigLIP's sigmoid loss over (frame, caption) pairs of synthetic recordings, the captions written
from the replayed world's truth (:mod:`jaxadapter.training.pretrain_siglip`, :mod:`jaxadapter.data.captions`);
``OUT`` is, after every epoch, a SigLIP folder with both towers (``text_config``, the caption vocabulary) and
``OUT/train/`` (checkpoint, ``metrics.jsonl``: validation loss and text -> frame recall@1/@5 against chance).
A new vision tower is :func:`jaxadapter.backbones.siglip.demo_config`; ``--init`` starts from a SigLIP folder.
Exit status: 0 done, 2 an ``error:`` line, 130 interrupted (``--resume`` continues after the last epoch).
"""

from __future__ import annotations

import argparse

from .args import HelpFormatter, add_reader_arguments, describe, nonneg_int, positive_float, positive_int
from .cli import run, start

VPT_MODELS = ("demo", "tiny")  # jaxadapter.backbones.vpt.demo_config, jaxadapter.training.pretrain_vpt.tiny_config


def _fraction(text: str) -> float:
    x = float(text)
    if not 0.0 < x < 1.0:
        raise argparse.ArgumentTypeError(f"must be a number between 0 and 1 (exclusive), got {text}")
    return x


def _add_run_control(p) -> None:
    """``--resume`` | ``--overwrite`` (jaxadapter.training.checkpoint.claim_pretrain_dir) and ``--no-progress``."""
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true", help="continue the run in --out after its last finished epoch")
    again.add_argument("--overwrite", action="store_true", help="start the run in --out again from the beginning")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_vpt(sub) -> None:
    """``vpt``: the defaults are :class:`jaxadapter.training.pretrain_vpt.PretrainConfig`'s."""
    p = sub.add_parser("vpt", help="behaviour cloning of VPT's policy (ImpalaCNN, recurrent transformer, action heads)",
                       description=describe(__doc__), formatter_class=HelpFormatter)
    p.add_argument("--data", required=True, help="folder of recordings (NAME.mp4 + NAME.jsonl; recorded or inferred labels)")
    p.add_argument("--out", required=True, help="output VPT folder, e.g. weights/vpt-mine")
    p.add_argument("--init", default=None, help="a VPT folder to start from (fine-tuning a converted or pretrained tower)")
    p.add_argument("--model", choices=VPT_MODELS, default="demo",
                   help="a new tower's shape: demo (64x64 frames, hidsize 192, 2 blocks) or tiny (16x16, hidsize 32, 1 block)")
    p.add_argument("--size", type=positive_int, default=None, help="frame size of a new tower (pixels, square)")
    p.add_argument("--epochs", type=positive_int, default=4, help="passes over the training episodes")
    p.add_argument("--batch", type=positive_int, default=4, help="episodes side by side (lanes), one chunk of each a step")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="peak learning rate (AdamW, warmup then cosine)")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the initialisation, split and order")
    p.add_argument("--val-fraction", type=_fraction, default=0.2, help="share of episodes kept for validation")
    _add_run_control(p)
    add_reader_arguments(p)


# a tower's subcommand: _add_NAME(sub) listed in SUBCOMMANDS, and its _run_NAME below in RUNNERS
def _add_siglip2(sub) -> None:
    """``siglip2``: the defaults are :class:`jaxadapter.training.pretrain_siglip.PretrainConfig`'s."""
    p = sub.add_parser("siglip2", help="SigLIP's sigmoid loss over (frame, caption) pairs, captions from the world's truth",
                       description=describe(__doc__), formatter_class=HelpFormatter)
    p.add_argument("--data", required=True, help="folder of synthetic recordings (python -m jaxadapter.synthetic)")
    p.add_argument("--out", required=True, help="output SigLIP folder (both towers), e.g. weights/siglip2-mine")
    p.add_argument("--init", default=None, help="a SigLIP folder whose vision tower to start from (default: a random "
                                                "demo tower)")
    p.add_argument("--epochs", type=positive_int, default=10, help="passes over the training pairs")
    p.add_argument("--batch", type=positive_int, default=64, help="(frame, caption) pairs a step")
    p.add_argument("--lr", type=positive_float, default=1e-3, help="peak learning rate (AdamW, warmup then cosine)")
    p.add_argument("--stride", type=positive_int, default=4, help="every STRIDE-th frame of a recording is a pair")
    p.add_argument("--text-layers", type=positive_int, default=3, help="layers of the new text tower")
    p.add_argument("--positives", choices=("diagonal", "caption"), default="diagonal",
                   help="which pairs are positive: a frame and its own caption (the paper), or every pair whose "
                        "captions are the same text")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the initialisation and the batch order")
    p.add_argument("--val-fraction", type=_fraction, default=0.2, help="share of recordings kept for validation")
    _add_run_control(p)


SUBCOMMANDS = {"vpt": _add_vpt, "siglip2": _add_siglip2}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.pretrain", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    sub = ap.add_subparsers(dest="tower", required=True, metavar="{" + ",".join(SUBCOMMANDS) + "}")
    for add in SUBCOMMANDS.values():
        add(sub)
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

from .backbones.vpt import demo_config  # noqa: E402
from .data.contractor import ReaderOptions  # noqa: E402
from .errors import TrainError  # noqa: E402
from .training import pretrain_siglip, pretrain_vpt  # noqa: E402


def _run_vpt(args: argparse.Namespace) -> int:
    tc = pretrain_vpt.PretrainConfig(batch=args.batch, epochs=args.epochs, lr=args.lr, seed=args.seed,
                                     val_fraction=args.val_fraction)
    cfg = None
    if args.init is not None and args.size is not None:
        raise TrainError("--size shapes a new tower; the one --init names keeps its own frame size")
    if args.init is None:
        cfg = pretrain_vpt.tiny_config() if args.model == "tiny" else demo_config()
        if args.size:
            cfg = pretrain_vpt.with_size(cfg, args.size)
    options = ReaderOptions(drop_null=not args.keep_null, truncate_camera=not args.float_camera,
                            join_segments=args.join_segments, frame_slack=args.frame_slack)
    pretrain_vpt.fit(args.data, args.out, cfg, tc, init=args.init, resume=args.resume, overwrite=args.overwrite,
                     options=options, progress=not args.no_progress)
    return 0


def _run_siglip2(args: argparse.Namespace) -> int:
    cfg = pretrain_siglip.PretrainConfig(epochs=args.epochs, batch_size=args.batch, learning_rate=args.lr,
                                         stride=args.stride, val_fraction=args.val_fraction, seed=args.seed,
                                         positives=args.positives, text_layers=args.text_layers)
    pretrain_siglip.pretrain(args.data, args.out, cfg, init=args.init, resume=args.resume, overwrite=args.overwrite,
                             progress=not args.no_progress)
    return 0


RUNNERS = {"vpt": _run_vpt, "siglip2": _run_siglip2}


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return run(lambda: RUNNERS[args.tower](args), resume_hint="run it again with --resume to continue")


if __name__ == "__main__":
    raise SystemExit(main())
