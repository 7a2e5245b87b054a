"""How every command line ends: one ``error:`` line for an expected failure, one line for Ctrl-C.

``raise SystemExit(run(main, resume_hint))`` at the bottom of a command gives it the same exits:

* 0: everything asked for was done (a command may return 1 itself for "done, but some inputs failed");
* 2: a :class:`~jaxadapter.errors.JaxAdapterError` (the message names the file and the place);
* 130: interrupted (Ctrl-C), with one line saying how to resume;
* a closed pipe (``... | head``) ends the listing quietly with the code it would have had.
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
    try:
        return int(main() or 0)
    except JaxAdapterError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:  # a file that is missing, unreadable or on a full disk: the message names it
        if isinstance(e, BrokenPipeError):
            return _quiet_pipe()
        print(f"error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"\ninterrupted; {resume_hint}", file=sys.stderr)
        return EXIT_INTERRUPTED


def _quiet_pipe() -> int:
    """The reader of our stdout went away (``| head``): stop quietly, and keep Python from complaining at exit."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 0
