#!/usr/bin/env python
"""Train adapters over frozen backbones to predict a Minecraft player's next action.

    python train.py                                  # the embedded demo: synthetic data, random small
                                                     # VPT- and SigLIP2-shaped backbones, 2x2 grid, 4 epochs
    python train.py --data DIR --backbone weights/vpt-1x --adapter transformer
    python train.py --data DIR --backbone weights/vpt-1x --backbone weights/siglip2-b16 --compare

Features are extracted into the cache first when missing (resuming a partial cache); every run writes
``runs/NAME/summary.json`` and per-run ``metrics.jsonl``, ``curves.png`` and checkpoints. An existing
``runs/NAME`` is refused unless ``--resume`` (continue it, with its recorded configuration) or
``--overwrite`` (replace it). Nothing is written before the data and backbone folders are checked.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax

import jaxadapter.distributed as distributed
from jaxadapter.backbones import DEFAULT_PRECISION, PRECISIONS, siglip, vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.cli import run
from jaxadapter.data import contractor, synthetic
from jaxadapter.errors import JaxAdapterError
from jaxadapter.rollout import online_column
from jaxadapter.training import adapters, experiment
from jaxadapter.training.config import AntiCopyConfig, TrainConfig

DEMO_DATA = Path("data/synthetic-demo")
DEMO_WEIGHTS = Path("weights")
DEMO_EPISODES, DEMO_FRAMES, DEMO_SEED = 12, 500, 0
DEMO_ROLLOUTS, ROLLOUT_FRAMES, ROLLOUT_TEMPERATURE = 1, 300, 0.5  # 1 x 300 keeps the demo's time; 0.5: README "Playing"


def parse_args(argv):
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, help="folder of recordings (NAME.mp4 + NAME.jsonl, searched recursively)")
    p.add_argument("--backbone", type=Path, action="append", help="converted backbone folder (repeat with --compare)")
    p.add_argument("--adapter", choices=["transformer", "film"], default="transformer")
    p.add_argument("--compare", action="store_true", help="grid: every --backbone x both adapters, with the comparison table")
    p.add_argument("--name", help="run name under runs/ (default: from backbone and adapter, or 'compare')")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="where runs are written (default runs/)")
    p.add_argument("--cache", type=Path, help="feature cache folder, for one backbone (default: cache/<data>-<backbone>-<hash>)")
    p.add_argument("--dtype", choices=["float16", "float32"], default="float16", help="feature cache dtype")
    p.add_argument("--epochs", type=int)
    p.add_argument("--batch", type=int)
    p.add_argument("--window", type=int, help="window length T (frames o_1..o_T, actions a_1..a_{T-1}, target a_T)")
    p.add_argument("--stride", type=int, help="take a window every STRIDE steps")
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--balance-power", type=float, help="class-balanced sampling: 0 uniform, 1 fully balanced")
    p.add_argument("--resume", action="store_true", help="continue interrupted runs from their last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run of the same --name")
    p.add_argument("--compile-cache", type=Path, default=Path("cache/xla"),
                   help="where XLA keeps compiled train steps between runs (default cache/xla; '' to turn off)")
    p.add_argument("--rollouts", type=int, metavar="N", help="after training, play every run's agent N episodes in the "
                   f"synthetic world (python -m jaxadapter.rollout; demo default {DEMO_ROLLOUTS}, else off)")
    p.add_argument("--precision", choices=PRECISIONS, default=DEFAULT_PRECISION,
                   help=f"compute precision of extraction and of the adapter step (default {DEFAULT_PRECISION}; "
                        "bf16: bfloat16 products with float32 accumulation, norms and softmax)")
    c = p.add_argument_group("against copying the previous action (README \"Does the adapter see?\")")
    c.add_argument("--history-dropout", type=float, metavar="P",
                   help=f"withhold a training window's whole action history with probability P (default {DEFAULT_ANTI_COPY.history_dropout:g})")
    c.add_argument("--change-weight", type=float, metavar="W",
                   help=f"loss weight of the windows whose target differs from the previous action (default {DEFAULT_ANTI_COPY.change_weight:g})")
    c.add_argument("--no-ablations", action="store_true",
                   help="with --compare and in the demo: skip the transformer adapter's history-only and vision-only ablations")
    r = p.add_argument_group("reading recordings (as VPT's pipeline by default)")
    r.add_argument("--keep-null", action="store_true", help="keep the null actions VPT's BC pipeline drops")
    r.add_argument("--float-camera", action="store_true", help="keep fractional camera degrees (VPT truncates)")
    r.add_argument("--join-segments", action="store_true", help="join a session's 5-minute segments into one episode")
    r.add_argument("--frame-slack", type=int, default=0, help="accept up to K more frames than lines or fewer")
    distributed.add_arguments(p)
    return p.parse_args(argv)


DEFAULT_ANTI_COPY = AntiCopyConfig()
ADAPTER_CONFIGS = {"transformer": adapters.TransformerAdapterConfig, "film": adapters.FilmAdapterConfig}


def train_config_factory(args):
    """``(adapter kind, feature_dim, recorded) -> TrainConfig``: the options given on the command line over
    the recorded configuration of the run being resumed (``--resume`` needs no options repeated), else over
    the defaults."""

    def given(**kv):
        return {k: v for k, v in kv.items() if v is not None}

    def make(kind: str, feature_dim: int, recorded: TrainConfig | None) -> TrainConfig:
        if recorded is None or recorded.adapter.kind != kind:
            recorded = TrainConfig(ADAPTER_CONFIGS[kind](feature_dim=feature_dim))
        return dataclasses.replace(
            recorded,
            adapter=dataclasses.replace(recorded.adapter, feature_dim=feature_dim,
                                        **given(window=args.window, precision=args.precision)),
            data=dataclasses.replace(recorded.data, **given(batch=args.batch, stride=args.stride,
                                                            balance_power=args.balance_power)),
            optim=dataclasses.replace(recorded.optim, **given(lr=args.lr)),
            anti_copy=dataclasses.replace(recorded.anti_copy, **given(history_dropout=args.history_dropout,
                                                                      change_weight=args.change_weight)),
            **given(epochs=args.epochs, seed=args.seed),
        )

    return make


def prepare_demo(data_dir: Path = DEMO_DATA, weights_dir: Path = DEMO_WEIGHTS, episodes: int = DEMO_EPISODES,
                 frames: int = DEMO_FRAMES, log=print) -> tuple[Path, tuple[Path, Path]]:
    """Synthetic episodes and two random small backbones, made once and reused."""
    log(f"demo: synthetic world, {episodes} episodes x {frames} frames in {data_dir} (made once)")
    synthetic.write_dataset(data_dir, episodes, frames, DEMO_SEED)
    paths = []
    makers = (
        ("demo-vpt", "vpt", vpt.demo_config(), vpt.init, lambda c: c.to_json()),
        ("demo-siglip2", "siglip", siglip.demo_config(), siglip.init, siglip.config_to_dict),
    )
    for name, kind, cfg, init, to_json in makers:
        out = weights_dir / name
        if not (out / "config.json").is_file():
            params = init(jax.random.PRNGKey(0), cfg)
            save_converted(out, kind, to_json(cfg), params, source={"random_init": True, "seed": 0})
        paths.append(out)
    log("demo: the backbones are small VPT- and SigLIP2-shaped networks with RANDOM weights, so the numbers "
        "below show the machinery working, not the paper's result. Convert the released checkpoints with "
        "convert_weights.py for that.")
    return data_dir, tuple(paths)


def main(argv=None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    return run(lambda: _train_everywhere(args), resume_hint="run the same command with --resume to continue")


def _train_everywhere(args) -> int:
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)  # before any device is touched
    with distributed.stop_if_lost():  # several processes: a lost one ends this one with a line, not a hang
        return _train(args)


def _train(args) -> int:
    start = time.perf_counter()
    if str(args.compile_cache) not in ("", "."):
        # A warm rerun (data and feature caches present) otherwise spends most of its first epochs compiling
        # the same train and eval steps again, one pair per backbone x adapter.
        jax.config.update("jax_compilation_cache_dir", str(args.compile_cache.resolve()))
    if args.resume and args.overwrite:
        raise JaxAdapterError("--resume continues a run and --overwrite replaces it: give one of them")
    demo = args.data is None and args.backbone is None
    if demo:
        if not args.overwrite:  # refuse before making the demo's data (run_grid removes the old run otherwise)
            experiment.claim_run_dir(args.runs / (args.name or "default"), args.resume, overwrite=False)
        data, backbones = prepare_demo()
        kinds, name = ("transformer", "film"), args.name or "default"
    else:
        if args.data is None or not args.backbone:
            raise JaxAdapterError("give both --data and --backbone (or neither, for the demo)")
        data, backbones = args.data, tuple(args.backbone)
        if len(backbones) > 1 and not args.compare:
            raise JaxAdapterError("several --backbone values need --compare")
        if len(backbones) > 1 and args.cache:
            raise JaxAdapterError("--cache names one backbone's cache; leave it out with several --backbone")
        kinds = ("transformer", "film") if args.compare else (args.adapter,)
        name = args.name or ("compare" if args.compare else f"{backbones[0].name}-{args.adapter}")
    if not data.is_dir():
        raise JaxAdapterError(f"{data}: no such data folder")
    options = contractor.ReaderOptions(
        drop_null=not args.keep_null, truncate_camera=not args.float_camera,
        join_segments=args.join_segments, frame_slack=args.frame_slack,
    )
    episodes, problems = contractor.find_episodes(data, options)
    for p in problems:
        print(f"warning: {p}", file=sys.stderr)
    if not episodes:
        raise JaxAdapterError(f"{data}: no episodes found (expected NAME.mp4 + NAME.jsonl pairs)")
    spec = experiment.GridSpec(data, backbones, kinds, args.runs / name, args.cache, args.dtype, args.resume,
                               args.overwrite, options, precision=args.precision,
                               ablations=(demo or args.compare) and not args.no_ablations)
    summary = experiment.run_grid(spec, train_config_factory(args))
    print()
    print(experiment.format_table(summary))
    print()
    n_rollouts = args.rollouts if args.rollouts is not None else (DEMO_ROLLOUTS if demo else 0)
    if n_rollouts > 0:  # the online column: every run's agent plays the synthetic world
        print(online_column(summary, spec.run_dir, n_rollouts, ROLLOUT_FRAMES, temperature=ROLLOUT_TEMPERATURE))
        print()
    for r in summary["runs"]:
        print(f"curves: {spec.run_dir / r['name'] / 'curves.png'}")
    print(f"comparison: {spec.run_dir / 'compare.png'}")
    print(f"summary: {spec.run_dir / 'summary.json'}  ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
