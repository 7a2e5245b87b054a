#!/usr/bin/env python
"""Train adapters over frozen backbones to predict a Minecraft player's next action.

    python train.py                                  # the embedded demo: synthetic data, small VPT- and
                                                     # SigLIP2-shaped towers pretrained on another world
                                                     # (--demo-backbones random: untrained), 2x2 grid, 4 epochs
    python train.py --data DIR --backbone weights/vpt-1x --adapter transformer
    python train.py --data DIR --backbone weights/vpt-1x --backbone weights/siglip2-b16 --compare

Features are extracted into the cache first when missing (resuming a partial cache); every run writes
``runs/NAME/summary.json`` and per-run ``metrics.jsonl``, ``curves.png`` and checkpoints. An existing
``runs/NAME`` is refused unless ``--resume`` (continue it, with its recorded configuration) or
``--overwrite`` (replace its runs' training files; what else is in the folders is kept), and so is one
another train.py is writing. Nothing is written before the data and backbone folders are checked. Exit 1:
trained, but some episodes could not be read (listed at the end; ``--skip-bad``: exit 0).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shlex
import sys
import time
from pathlib import Path

from jaxadapter import args as A
from jaxadapter.cli import run, start

DEMO_DATA = Path("data/synthetic-demo")
DEMO_WEIGHTS = Path("weights")
DEMO_EPISODES, DEMO_FRAMES, DEMO_SEED = 8, 400, 0
DEMO_NAMES = {"pretrained": "default", "random": "random-towers"}  # the demo's run names, by --demo-backbones
PRETRAIN_DATA = Path("data/synthetic-pretrain")  # the demo towers' pretraining world (jaxadapter.training.demo_towers)
DEMO_ROLLOUTS, ROLLOUT_FRAMES, ROLLOUT_TEMPERATURE = 1, 100, 0.5  # 1 x 100 keeps the demo short; 0.5: README "Playing"


def build_parser() -> argparse.ArgumentParser:
    """Every flag is checked here (``type=`` from :mod:`jaxadapter.args`, :func:`check_args` for the flags that
    go together), before anything is imported or written. Training options default to None: given, they
    override the recorded configuration of a resumed run, else the defaults their help names."""
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0], formatter_class=A.HelpFormatter)
    p.add_argument("--data", type=Path, help="folder of recordings (NAME.mp4 + NAME.jsonl, searched recursively)")
    p.add_argument("--backbone", type=Path, action="append", help="converted backbone folder (repeat with --compare)")
    p.add_argument("--adapter", choices=["transformer", "film"], default="transformer")
    p.add_argument("--compare", action="store_true", help="grid: every --backbone x both adapters, with the comparison table")
    p.add_argument("--name", help="run name under runs/ (default: DATA-BACKBONE-ADAPTER, or DATA-compare, from the "
                   "folder names; the demo's: 'default', with --demo-backbones random 'random-towers')")
    p.add_argument("--demo-backbones", choices=("pretrained", "random"), default="pretrained",
                   help="the demo's towers: pretrained once on a synthetic world of another seed, as the real ones "
                        "were (VPT: behaviour cloning; SigLIP2: sigmoid loss on captions of the world's truth), or "
                        "their random-weight controls (run name 'random-towers')")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="where runs are written")
    p.add_argument("--cache", type=Path, help="feature cache folder, for one backbone (default: cache/<data>-<backbone>-<hash>)")
    p.add_argument("--dtype", choices=A.FEATURE_DTYPES, default="float16", help="feature cache dtype")
    p.add_argument("--skip-bad", action="store_true",
                   help="episodes that cannot be read (a damaged video, a malformed .jsonl line, a file without its "
                        "pair) are left out of the training and listed at the end, exit 0 (without: exit 1)")
    t = p.add_argument_group("training (given with --resume, an option overrides the resumed run's)")
    t.add_argument("--epochs", type=A.positive_int, help="passes over the training windows (default 4)")
    t.add_argument("--batch", type=A.positive_int, help="windows per step, over all devices (default 64)")
    t.add_argument("--window", type=A.int_at_least(2),
                   help="window length T: frames o_1..o_T, actions a_1..a_{T-1}, target a_T (default 16)")
    t.add_argument("--stride", type=A.positive_int, help="take a window every STRIDE steps (default 1)")
    t.add_argument("--lr", type=A.positive_float, help="peak learning rate of AdamW (default 0.002)")
    t.add_argument("--seed", type=A.nonneg_int, help="seed of the initialisation, the split and the draws (default 0)")
    t.add_argument("--balance-power", type=A.fraction, metavar="P",
                   help="class-balanced draws, weight count^-P: 0 uniform, 1 fully balanced (default 0.25)")
    t.add_argument("--precision", choices=A.PRECISION_CHOICES, default="auto",
                   help="compute precision of extraction and of the adapter step; auto: bf16 where the machine has "
                        "bfloat16 units (a GPU or TPU, an x86 CPU with AMX or AVX512-BF16), else fp32, or the "
                        "precision of a feature cache already made (bf16: bfloat16 products with float32 "
                        "accumulation, norms and softmax)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue interrupted runs from their last checkpoint")
    g.add_argument("--overwrite", action="store_true", help="train the runs of an existing --name again; each one is "
                   "replaced once its new training is complete")
    p.add_argument("--compile-cache", type=Path, default=Path("cache/xla"),
                   help="where XLA keeps compiled train steps between runs ('' to turn off)")
    p.add_argument("--rollouts", type=A.nonneg_int, metavar="N", help="after training, play every run's agent N episodes "
                   f"in the synthetic world (python -m jaxadapter.rollout; demo default {DEMO_ROLLOUTS}, else off)")
    c = p.add_argument_group("against copying the previous action (README \"Does the adapter see?\")")
    c.add_argument("--history-dropout", type=A.probability, metavar="P",
                   help="withhold a training window's whole action history with probability P (default 0)")
    c.add_argument("--change-weight", type=A.positive_float, metavar="W",
                   help="loss weight of the windows whose target differs from the previous action (default 2)")
    c.add_argument("--keyframe-weight", type=A.positive_float, metavar="W",
                   help="loss weight of the keyframes, the training windows the history-only ablation predicts worst "
                        "(Wen et al. 2021: 5; the grid trains that ablation first; default 1: off)")
    c.add_argument("--keyframe-share", type=A.fraction, metavar="S",
                   help="the share of the training windows that are keyframes (default 0.1)")
    c.add_argument("--copy-residual", action="store_true", default=None,
                   help="add a learned per-class 'stay' logit for the previous action's class to the heads (off by default)")
    c.add_argument("--no-ablations", action="store_true",
                   help="with --compare and in the demo: skip the transformer adapter's history-only and vision-only ablations")
    A.add_reader_arguments(p)
    A.add_distributed_arguments(p)
    return p


def check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The checks that involve several flags (``p.error``: usage and one line, exit 2)."""
    if (args.data is None) != (args.backbone is None):
        p.error("give both --data and --backbone (or neither, for the demo)")
    if args.data is not None and args.demo_backbones != "pretrained":
        p.error("--demo-backbones chooses the demo's towers; with --data, --backbone names them")
    if args.backbone and len(args.backbone) > 1 and not args.compare:
        p.error("several --backbone values need --compare")
    if args.backbone and len(args.backbone) > 1 and args.cache:
        p.error("--cache names one backbone's cache; leave it out with several --backbone")
    A.check_distributed(p, args)


def parse_args(argv):
    p = build_parser()
    args = p.parse_args(argv)
    check_args(p, args)
    return args


start(__name__, lambda: parse_args(sys.argv[1:]))  # --help and bad flags answer here, before jax is imported

import jax  # noqa: E402

import jaxadapter.distributed as distributed  # noqa: E402
from jaxadapter import probe  # noqa: E402
from jaxadapter.backbones import resolve_precision, siglip, truth, vpt  # noqa: E402
from jaxadapter.backbones.checkpoints import save_converted  # noqa: E402
from jaxadapter.data import contractor, synthetic  # noqa: E402
from jaxadapter.errors import JaxAdapterError  # noqa: E402
from jaxadapter.rollout import OnlinePlayer  # noqa: E402
from jaxadapter.training import adapters, demo_towers, experiment  # noqa: E402
from jaxadapter.training.config import TrainConfig  # noqa: E402
from jaxadapter.utils import atomic_write_json, print_above_bars  # noqa: E402

ADAPTER_CONFIGS = {"transformer": adapters.TransformerAdapterConfig, "film": adapters.FilmAdapterConfig}


def train_config_factory(args, precision: str | None = None):
    """``(adapter kind, feature_dim, recorded) -> TrainConfig``: the options given on the command line over
    the recorded configuration of the run being resumed (``--resume`` needs no options repeated), else over
    the defaults. ``precision``: the adapter step's, ``--precision auto`` resolved (a resumed run keeps its own
    unless ``--precision`` names one)."""

    def given(**kv):
        return {k: v for k, v in kv.items() if v is not None}

    def make(kind: str, feature_dim: int, recorded: TrainConfig | None) -> TrainConfig:
        auto = args.precision == "auto"
        fresh = recorded is None or recorded.adapter.kind != kind
        step_precision = (precision or "fp32") if auto and fresh else None if auto else args.precision
        if fresh:
            recorded = TrainConfig(ADAPTER_CONFIGS[kind](feature_dim=feature_dim))
        return dataclasses.replace(
            recorded,
            adapter=dataclasses.replace(recorded.adapter, feature_dim=feature_dim,
                                        **given(window=args.window, precision=step_precision,
                                                copy_residual=args.copy_residual)),
            data=dataclasses.replace(recorded.data, **given(batch=args.batch, stride=args.stride,
                                                            balance_power=args.balance_power)),
            optim=dataclasses.replace(recorded.optim, **given(lr=args.lr)),
            anti_copy=dataclasses.replace(recorded.anti_copy, **given(history_dropout=args.history_dropout,
                                                                      change_weight=args.change_weight,
                                                                      keyframe_weight=args.keyframe_weight,
                                                                      keyframe_share=args.keyframe_share)),
            **given(epochs=args.epochs, seed=args.seed),
        )

    return make


def prepare_demo(data_dir: Path = DEMO_DATA, weights_dir: Path = DEMO_WEIGHTS, episodes: int = DEMO_EPISODES,
                 frames: int = DEMO_FRAMES, log=print) -> tuple[Path, tuple[Path, Path]]:
    """Synthetic episodes and two random small backbones, made once and reused."""
    log(f"demo: synthetic world, {episodes} episodes x {frames} frames in {data_dir} (made once)")
    synthetic.write_dataset(data_dir, episodes, frames, DEMO_SEED, workers=os.cpu_count() or 1)
    paths = []
    makers = (
        ("demo-vpt", "vpt", vpt.demo_config(), vpt.init, lambda c: c.to_json()),
        ("demo-siglip2", "siglip", siglip.demo_config(), siglip.init, siglip.demo_folder_config),
    )
    for name, kind, cfg, init, to_json in makers:
        out = weights_dir / name
        if not (out / "config.json").is_file():
            params = init(jax.random.PRNGKey(0), cfg)
            save_converted(out, kind, to_json(cfg), params, source={"random_init": True, "seed": 0})
        paths.append(out)
    return data_dir, tuple(paths)


def prepare_truth(weights_dir: Path = DEMO_WEIGHTS) -> Path:
    """The truth backbone's folder (no network: the synthetic world's own state), made once."""
    out = weights_dir / "demo-truth"
    if not (out / "config.json").is_file():
        truth.save_folder(out)
    return out


def demo_probes(summary: dict, run_dir: Path, log=print) -> list[dict]:
    """Linear probes of every backbone's cache in the grid and of their controls (other random weights, raw
    pixels): one line each, kept in ``summary["probes"]`` (summary.json) and drawn in ``probes.png``."""
    results = probe.probe_all(list(summary.get("caches", {}).values()), controls=True, log=log)
    summary["probes"] = results
    if distributed.is_main():
        atomic_write_json(run_dir / "summary.json", summary)
        log(f"probes: {probe.figure(results, run_dir / 'probes.png')}")
    return results


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.overwrite:  # --resume would be refused beside --overwrite, and the runs not yet replaced are whole
        hint = ("the runs not trained again yet are kept as they were (a run is replaced only once its new training "
                "is complete); run the same command again to go on: the runs it replaced are not trained again, "
                "and the one it was training resumes from its last finished epoch")
    else:
        hint = f"run {_command_with(argv, '--resume')} to continue"
    return run(lambda: _train_everywhere(args), resume_hint=hint)


def _command_with(argv: list[str], flag: str) -> str:
    """The command line that was run (``argv``: its flags), with ``flag`` added once, as a user types it again."""
    script = sys.argv[0] if sys.argv and sys.argv[0].endswith("train.py") else "train.py"
    words = [script, *argv]
    if flag not in words:
        words.append(flag)
    return "python " + " ".join(shlex.quote(w) for w in words)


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
        # and the small programs too (JAX keeps only those that took a second to compile): of a warm demo's 99
        # compilations 7 were found there, the rest took 4.9 s; with every program kept, 1.4 s in all
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    demo = args.data is None and args.backbone is None
    if demo:
        if not args.overwrite:  # refuse before making the demo's data (run_grid removes the old run otherwise)
            experiment.claim_run_dir(args.runs / (args.name or DEMO_NAMES[args.demo_backbones]), args.resume,
                                     overwrite=False)
        data, backbones = prepare_demo()
        if args.demo_backbones == "pretrained":
            backbones = demo_towers.pretrain_towers(PRETRAIN_DATA, DEMO_WEIGHTS)
        else:
            print("demo: the backbones are small VPT- and SigLIP2-shaped networks with RANDOM weights, the control "
                  "of the pretrained ones (python train.py)")
        print("demo: small towers of the released shapes, not the released weights: convert those with "
              "convert_weights.py for the paper's comparison")
        backbones = (prepare_truth(), *backbones)  # first: the table reads truth -> VPT / SigLIP2 -> history-only
        kinds = ("transformer", "film")
        name = args.name or DEMO_NAMES[args.demo_backbones]
    else:  # check_args made sure of --data with --backbone, --compare with several, no --cache with several
        data, backbones = args.data, tuple(args.backbone)
        kinds = ("transformer", "film") if args.compare else (args.adapter,)
        # the data folder in the name: a second dataset on the same backbone and adapter is a new run, not a clash
        data_name = data.resolve().name or "data"
        name = args.name or (f"{data_name}-compare" if args.compare else f"{data_name}-{backbones[0].name}-{args.adapter}")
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
                               ablations=(demo or args.compare) and not args.no_ablations,
                               transformer_only=("truth",) if demo else ())
    n_rollouts = args.rollouts if args.rollouts is not None else (DEMO_ROLLOUTS if demo else 0)
    # the online column: every run's agent plays the synthetic world, in a thread beside the next run's training
    player = (OnlinePlayer(spec.run_dir, n_rollouts, ROLLOUT_FRAMES, temperature=ROLLOUT_TEMPERATURE, log=print_above_bars)
              if n_rollouts > 0 else None)
    with player or contextlib.nullcontext():
        summary = experiment.run_grid(spec, train_config_factory(args, resolve_precision(args.precision)[0]),
                                      on_run=player.add if player else None)
        print()
        print(experiment.format_table(summary))
        print()
        if demo:  # what each backbone's features carry, beside its controls (python -m jaxadapter.probe)
            demo_probes(summary, spec.run_dir)
            print()
        if player:
            print(player.table(summary))
            print()
    for r in summary["runs"]:  # a history-only twin has no folder: its curves are its twin's
        same = f"  ({r['name']} is the same run)" if r.get("same_as") else ""
        print(f"curves: {spec.run_dir / r.get('same_as', r['name']) / 'curves.png'}{same}")
    print(f"comparison: {spec.run_dir / 'compare.png'}")
    print(f"summary: {spec.run_dir / 'summary.json'}  ({time.perf_counter() - start:.0f} s)")
    return _left_out(data, problems + summary.get("left_out", []), args.skip_bad)


EXIT_INCOMPLETE = 1  # trained, but some episodes could not be read (as python -m jaxadapter.extract)


def _left_out(data: Path, problems: list[str], skip_bad: bool) -> int:
    """After the table: the episodes that could not be used (each message names its file and why); exit 1 unless
    ``--skip-bad`` accepted them left out."""
    if not problems:
        return 0
    print(f"warning: {len(problems)} episode file(s) in {data} could not be used and were left out of every run:",
          file=sys.stderr)
    for p in problems:
        print(f"  {p}", file=sys.stderr)
    if skip_bad:
        return 0
    print("the runs trained on the other episodes; fix or remove these files and train again with --overwrite, or "
          "pass --skip-bad to accept them left out (exit 0)", file=sys.stderr)
    return EXIT_INCOMPLETE


if __name__ == "__main__":
    raise SystemExit(main())
