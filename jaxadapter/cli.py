"""How every command line ends: one ``error:`` line for an expected failure, one line for Ctrl-C.

``raise SystemExit(run(main, resume_hint))`` at the bottom of a command gives it the same exits:

* 0: everything asked for was done;
* 1: done, but some inputs were bad (a command returns it itself, after its summary: ``contractor check``);
* 2: a :class:`~jaxadapter.errors.JaxAdapterError` or an ``OSError`` (the message names the file and the
  place), or a usage error from argparse;
* 130: interrupted (Ctrl-C), with one line saying how to resume;
* a closed pipe (``... | head``): the rest of the listing is dropped without a word; exit 0 when it closed
  while the command was still printing (the reader asked for no more), else the command's own code.

Ctrl-C gives the one line and 130 at every moment of a command, start-up included: a command calls
:func:`start` at the top of its file, before its heavy imports, which parses its flags (``--help`` and a bad
value answer before jax is imported) and, until :func:`run` begins, ends the process at once on SIGINT
(nothing has been written yet; a ``KeyboardInterrupt`` raised inside ``import jax`` would be a traceback).
While :func:`run` runs, SIGINT raises ``KeyboardInterrupt`` as usual, so ``finally`` blocks clean up, except
inside a garbage-collector callback (jax installs one), where Python would print "Exception ignored" and
drop it; there it is raised again a moment later, once the callback has returned.

A command interrupted ends with ``os._exit(130)`` once its ``finally`` blocks have run and its streams are
flushed, not through the interpreter's shutdown: XLA compiles on its own threads, and when Ctrl-C comes
while it does, the shutdown's garbage collection frees JAX's client (``~PjRtClient``) under a compilation
still running (``PjRtLoadedExecutable::Create``): a segmentation fault, exit 139, in 13 of 20 interrupts
of an extraction while its encoder compiled. Nothing is lost by skipping the shutdown: the ``finally``
blocks have removed what was half-written, every file is written atomically, and the background writers
were waited for on the way out.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import threading
from collections.abc import Callable

from .allocator import keep_freed_memory
from .errors import JaxAdapterError

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
_program = False  # whether start() saw this process run a command as its program (not a test calling run())


def start(module_name: str, parse: Callable[[], object], resume_hint: str = "nothing was written; run the same command again") -> None:
    """At the top of a command's file, before its heavy imports: when it runs as the program (``module_name ==
    "__main__"``), Ctrl-C ends it at once with one line and exit 130, and ``parse()`` checks its flags
    (argparse exits on ``--help`` or a bad value), and the C allocator keeps what XLA frees
    (:func:`jaxadapter.allocator.keep_freed_memory`). Imported as a module, nothing happens."""
    if module_name != "__main__":
        return
    global _program
    _program = True
    keep_freed_memory()  # before jax starts its threads (jaxadapter.allocator)
    line = f"interrupted; {resume_hint}\n".encode()

    def stop(signum, frame):  # nothing to clean up yet; exit before a traceback from inside an import
        os.write(2, line)
        os._exit(EXIT_INTERRUPTED)

    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # left alone when ignored (nohup, cmd &)
        signal.signal(signal.SIGINT, stop)
    parse()


def run(main: Callable[[], int | None], resume_hint: str = "run the same command again to resume") -> int:
    """Call ``main()`` and turn expected failures into one line on stderr and an exit code."""
    previous = signal.getsignal(signal.SIGINT)
    ours = previous is not signal.SIG_IGN and threading.current_thread() is threading.main_thread()
    if ours:
        signal.signal(signal.SIGINT, _interrupt)
    try:
        code = _call(main, resume_hint)
    finally:
        if ours:
            signal.signal(signal.SIGINT, previous)
    try:  # a closed pipe shows here, not at exit as Python's "Exception ignored ... BrokenPipeError", exit 120
        sys.stdout.flush()
    except BrokenPipeError:
        _quiet_pipe()
    if code == EXIT_INTERRUPTED and _program:
        _exit_now(code)
    return code


def _exit_now(code: int) -> None:
    """End the process without the interpreter's shutdown (see the module's docstring): XLA may still be
    compiling on its threads, and JAX's exit-time cleanup would free the client under it."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said there
            pass
    os._exit(code)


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


def _interrupt(signum, frame) -> None:
    """SIGINT while a command works: ``KeyboardInterrupt``, unless it would be raised inside a garbage-collector
    callback (Python prints it as "Exception ignored" and the command carries on): then once that returned."""
    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks} - {None}
    f = frame
    while f is not None:
        if f.f_code in callbacks:
            # delivered to this handler again, as a signal to the main thread so that a wait there is woken
            main = threading.main_thread().ident
            threading.Timer(0.05, signal.pthread_kill, (main, signal.SIGINT)).start()
            return
        f = f.f_back
    raise KeyboardInterrupt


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
