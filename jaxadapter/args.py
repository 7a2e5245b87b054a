"""Command-line flags checked where argparse reads them: a bad value is refused before any work, naming the flag.

Each ``type=`` below turns the text of one flag into its value or raises :class:`argparse.ArgumentTypeError`,
which argparse reports as ``PROG: error: argument --epochs: must be an integer >= 1, got '-1'`` (exit 2)::

    p.add_argument("--epochs", type=positive_int)
    p.add_argument("--history-dropout", type=probability)         # [0, 1)
    p.add_argument("--change-weight", type=at_least(1.0))

Checks that involve several flags go in ``check(parser, args)`` callbacks of the command (``parser.error``).
This module imports nothing of the package and nothing heavy (no jax): the command lines parse their
flags with it before they import the rest, so ``--help`` and a bad flag answer at once
(:func:`jaxadapter.cli.start`). The choices the parsers offer are repeated here as literals for the same
reason; ``tests/test_cli.py`` checks that they equal the library's.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

PRECISIONS = ("fp32", "bf16")  # jaxadapter.nn.PRECISIONS
PRECISION_CHOICES = ("auto", *PRECISIONS)  # auto: bf16 where the machine has bf16 units (jaxadapter.nn.auto_precision)
FEATURE_DTYPES = ("float16", "float32")  # jaxadapter.data.features.FEATURE_DTYPES


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` shows each flag's default, where it has one worth saying (not None, not a switch's False)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == argparse.SUPPRESS \
                or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def describe(doc: str) -> str:
    """A module docstring's first paragraph as a parser's description (reST's double backquotes dropped)."""
    return doc.split("\n\n")[0].replace("``", "")


def _number(cast: type, what: str, low: float | None = None, high: float | None = None, *, low_open: bool = False,
            high_open: bool = False) -> Callable[[str], float]:
    """A ``type=`` for a number in ``[low, high]`` (an end left open when asked); ``what`` says it in words."""

    def parse(text: str):
        try:
            value = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
        bad = (isinstance(value, float) and not math.isfinite(value)) \
            or (low is not None and (value < low or (low_open and value == low))) \
            or (high is not None and (value > high or (high_open and value == high)))
        if bad:
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = what  # argparse names the type by it in some messages
    return parse


positive_int = _number(int, "an integer >= 1", 1)
nonneg_int = _number(int, "an integer >= 0", 0)
positive_float = _number(float, "a number > 0", 0.0, low_open=True)
nonneg_float = _number(float, "a number >= 0", 0.0)
fraction = _number(float, "a number in [0, 1]", 0.0, 1.0)
probability = _number(float, "a probability in [0, 1)", 0.0, 1.0, high_open=True)


def int_at_least(n: int) -> Callable[[str], int]:
    """An integer ``>= n``."""
    return _number(int, f"an integer >= {n}", n)


def at_least(x: float) -> Callable[[str], float]:
    """A number ``>= x``."""
    return _number(float, f"a number >= {x:g}", x)


def shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n with 0 <= i < n, e.g. 0/4; got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"need 0 <= i < n, got {text!r}")
    return i, n


def host_port(text: str) -> str:
    """``HOST:PORT`` (a coordinator's address)."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, e.g. 10.0.0.1:1234; got {text!r}")
    return text


def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of every command that can run as one of several processes (:mod:`jaxadapter.distributed`)."""
    g = parser.add_argument_group("several processes or hosts (jax.distributed)")
    g.add_argument("--coordinator", type=host_port, metavar="HOST:PORT",
                   help="address of process 0's coordinator (all processes the same)")
    g.add_argument("--num-processes", type=positive_int, metavar="N", help="how many processes take part")
    g.add_argument("--process-id", type=nonneg_int, metavar="I", help="this process's number, 0..N-1")


def check_distributed(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """The three flags go together, with ``0 <= --process-id < --num-processes``."""
    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes, "--process-id": args.process_id}
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            parser.error(f"{', '.join(missing)} missing: give --coordinator, --num-processes and --process-id "
                         "together (or none, under SLURM / Open MPI)")
        if args.process_id >= args.num_processes:
            parser.error(f"--process-id {args.process_id} --num-processes {args.num_processes}: need 0 <= I < N")


def add_reader_arguments(parser: argparse.ArgumentParser, title: str | None = None) -> None:
    """How recordings are read (:class:`jaxadapter.data.contractor.ReaderOptions`), for every command that reads them."""
    r = parser.add_argument_group(title or "reading recordings (as VPT's pipeline by default)")
    r.add_argument("--keep-null", action="store_true", help="keep the null actions VPT's BC pipeline drops")
    r.add_argument("--float-camera", action="store_true", help="keep fractional camera degrees (VPT truncates)")
    r.add_argument("--join-segments", action="store_true", help="join a session's 5-minute segments into one episode")
    r.add_argument("--frame-slack", type=nonneg_int, default=0, metavar="K",
                   help="accept up to K more frames than lines, or fewer, per segment; the unmatched tail is dropped "
                        "(default 0)")
