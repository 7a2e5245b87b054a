"""Command line of the extraction job: encode every episode of a recordings folder once into a feature cache.

    python -m jaxadapter.extract --backbone weights/NAME --data DIR [--out CACHE] [--dtype float16|float32]
        [--precision auto|fp32|bf16] [--shard i/n] [--keep-null] [--float-camera] [--join-segments] [--frame-slack K]
        [--coordinator HOST:PORT --num-processes N --process-id I]

Several processes (hosts) share the work through ``jax.distributed`` (:mod:`jaxadapter.distributed`): with
the three flags, or with none under SLURM / Open MPI; episodes are dealt to processes by the rule of
``--shard`` (process p of P takes shard p/P, of the given shard when both are used) and every process
waits for the others before it exits. Within a process the episodes go side by side to its devices.

The job itself is :mod:`jaxadapter.data.extract`; the cache :mod:`jaxadapter.data.features`.

Exit status: 0 when every episode asked for is in the cache (encoded now or before); 1 when the run went
through but some episode failed (unreadable, frames and actions that do not match) or a file had no pair
(an .mp4 without its .jsonl or the reverse) — the summary line is printed and the good episodes are kept;
2 when nothing could be done (an ``error:`` line: no data, a cache made otherwise, a bad option); 130 when
interrupted (run the same command again to resume).
"""

from __future__ import annotations

import argparse

from .args import (
    FEATURE_DTYPES,
    PRECISION_CHOICES,
    HelpFormatter,
    add_distributed_arguments,
    add_reader_arguments,
    check_distributed,
    describe,
    positive_int,
    shard,
)
from .cli import run, start

EXIT_INCOMPLETE = 1  # the run went through, but some episode failed or had no pair


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.extract", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--backbone", required=True, help="converted backbone folder (weights/NAME)")
    ap.add_argument("--data", required=True, help="recordings folder (contractor NAME.mp4 + NAME.jsonl pairs)")
    ap.add_argument("--out", default=None, help="cache folder (default: cache/<data>-<backbone>-<identity>)")
    ap.add_argument("--dtype", default="float16", choices=FEATURE_DTYPES, help="stored feature dtype")
    ap.add_argument("--precision", default="auto", choices=PRECISION_CHOICES,
                    help="backbone compute precision, recorded in the cache manifest; auto: bf16 where the machine "
                         "has bfloat16 units (a GPU or TPU, an x86 CPU with AMX or AVX512-BF16), else fp32, or "
                         "the precision of the cache already at --out")
    ap.add_argument("--shard", type=shard, default=(0, 1), metavar="i/n",
                    help="i/n: do every n-th episode from the i-th (default 0/1)")
    add_reader_arguments(ap)
    ap.add_argument("--chunk", type=positive_int, default=None, help="frames per encode step (default: the backbone's)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    add_distributed_arguments(ap)
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    ap = parser()
    args = ap.parse_args(argv)
    check_distributed(ap, args)
    return args


start(__name__, parse_args)  # --help and bad flags answer here, before jax is imported

import jaxadapter.distributed as distributed  # noqa: E402

from .data.contractor import ReaderOptions  # noqa: E402
from .data.extract import extract  # noqa: E402


def main(argv=None) -> int:
    args = parse_args(argv)
    return run(lambda: _extract(args))


def _extract(args) -> int:
    distributed.initialize(args.coordinator, args.num_processes, args.process_id)  # before any device is touched
    options = ReaderOptions(
        drop_null=not args.keep_null,
        truncate_camera=not args.float_camera,
        join_segments=args.join_segments,
        frame_slack=args.frame_slack,
    )
    with distributed.stop_if_lost():  # several processes: a lost one ends this one with a line, not a hang
        summary = extract(
            args.backbone, args.data, args.out, options=options, dtype=args.dtype, shard=args.shard,
            progress=not args.no_progress, chunk=args.chunk, precision=args.precision,
        )
    return 0 if summary["ok"] else EXIT_INCOMPLETE


if __name__ == "__main__":
    raise SystemExit(main())
