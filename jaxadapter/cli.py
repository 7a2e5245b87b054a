"""How every command line ends: one ``error:`` line for an expected failure, one line for Ctrl-C.

``raise SystemExit(run(main, resume_hint))`` at the bottom of a command gives it the same exits:

* 0: everything asked for was done;
* 1: done, but some inputs were bad (a command returns it itself, after its summary: ``contractor check``);
* 2: a :class:`~jaxadapter.errors.JaxAdapterError` or an ``OSError`` (the message names the file and the
  place), or a usage error from argparse;
* 130: interrupted (Ctrl-C), with one line saying how to resume;
* a closed pipe (``... | head``): the rest of the listing is dropped without a word; exit 0 when it closed
  while the command was still printing (the reader asked for no more), else the command's own code.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

from .errors import JaxAdapterError

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


def run(main: Callable[[], int | None], resume_hint: str = "run the same command again to resume") -> int:
    """Call ``main()`` and turn expected failures into one line on stderr and an exit code."""
    code = _call(main, resume_hint)
    try:  # a closed pipe shows here, not at exit as Python's "Exception ignored ... BrokenPipeError", exit 120
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_pipe()
    return code


def _call(main: Callable[[], int | None], resume_hint: str) -> int:
    try:
        return int(main() or 0)
    except JaxAdapterError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:  # a file that is missing, unreadable or on a full disk: the message names it
        if isinstance(e, BrokenPipeError):
            return _quiet_pipe()
        print(f"error: {os_message(e)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        # on a terminal the line may hold the echoed ^C or a progress bar; a log gets exactly one line
        lead = "\n" if sys.stderr.isatty() else ""
        print(f"{lead}interrupted; {resume_hint}", file=sys.stderr)
        return EXIT_INTERRUPTED


def os_message(e: OSError) -> str:
    """``PATH: reason`` (``No space left on device``), not Python's ``[Errno 28] ...: 'PATH'``."""
    if e.filename is None or not e.strerror:
        return str(e)
    target = f" -> {e.filename2}" if e.filename2 is not None else ""
    return f"{e.filename}{target}: {e.strerror}"


def _quiet_pipe() -> int:
    """The reader of our stdout went away (``| head``): stop quietly, and keep Python from complaining at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 0
