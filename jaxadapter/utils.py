"""Helpers shared by every layer: atomic file writes, pytrees <-> flat ``a/b/0/c`` dicts, parameter
digests, and the bounded-queue idiom of the background threads. Imports nothing of the package.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

# ------------------------------------------------------------------------------------------- files


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write to a temporary file beside ``path``, fsync, then rename over it.

    The file gets the mode an ordinary ``open()`` would give it (0666 less the umask), not mkstemp's 0600,
    so that colleagues on a shared folder can read runs and caches.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


# --------------------------------------------------------------------------------- pytrees <-> flat


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts (and lists) of arrays -> ``{"a/b/0/c": array}``."""
    out = {}
    items = tree.items() if isinstance(tree, dict) else enumerate(tree)
    for k, v in items:
        path = f"{prefix}{k}"
        if isinstance(v, (dict, list, tuple)):
            out.update(flatten(v, path + "/"))
        else:
            out[path] = v
    return out


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    """Inverse of :func:`flatten`; dicts whose keys are 0..n-1 become lists."""
    root: dict = {}
    for path, v in flat.items():
        node = root
        parts = path.split("/")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = v
    return _lists(root)


def _lists(node):
    if not isinstance(node, dict):
        return node
    node = {k: _lists(v) for k, v in node.items()}
    if node and all(k.isdigit() for k in node) and sorted(int(k) for k in node) == list(range(len(node))):
        return [node[str(i)] for i in range(len(node))]
    return node


def params_digest(flat: dict[str, np.ndarray], config: dict) -> str:
    """A stable hash of a configuration and its parameters (for cache manifests)."""
    h = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
    for k in sorted(flat):
        a = np.ascontiguousarray(flat[k])
        h.update(k.encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------- threads


def put_until_stopped(q: queue.Queue, item, stop: threading.Event, poll_s: float = 0.1) -> bool:
    """Put ``item`` into the bounded queue ``q``, waiting for room; False if ``stop`` was set first.

    Polling lets a producer blocked on a full queue notice that its consumer has gone away.
    """
    while not stop.is_set():
        try:
            q.put(item, timeout=poll_s)
            return True
        except queue.Full:
            continue
    return False


class Background:
    """Jobs run one at a time, in the order given, in one background thread (``jaxadapter-NAME``).

    ``submit(fn, *args)`` queues ``fn(*args)``, first raising the error of an earlier job that failed;
    ``wait()`` returns once every job given so far is done and raises the first error among them. Leaving
    the ``with`` block waits for every job, on an exception (Ctrl-C) too: the jobs are short (a checkpoint, a
    figure), and what they write was already computed; without an exception it raises as ``wait`` does.
    """

    def __init__(self, name: str):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"jaxadapter-{name}")
        self._jobs: list = []

    def submit(self, fn, *args, **kwargs) -> None:
        done = [job for job in self._jobs if job.done()]
        self._jobs = [job for job in self._jobs if not job.done()]
        for job in done:  # each error is raised once
            if job.exception() is not None:
                raise job.exception()
        self._jobs.append(self._pool.submit(fn, *args, **kwargs))

    def wait(self) -> None:
        jobs, self._jobs = self._jobs, []
        for job in jobs:
            job.result()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_) -> None:
        self._pool.shutdown(wait=True)
        if exc_type is None:
            self.wait()


def run_or_submit(writer: Background | None, fn, *args) -> None:
    """``fn(*args)`` now, or queued on ``writer`` where there is one."""
    if writer is None:
        fn(*args)
    else:
        writer.submit(fn, *args)


# ---------------------------------------------------------------------------------------- progress


def progress_bar(total: int | None, desc: str, unit: str = "it", **kwargs):
    """A tqdm bar on stderr: redrawn a few times a second on a terminal, a line every 10 s in a log."""
    from tqdm.auto import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit=unit, unit_scale=False, dynamic_ncols=True,
                mininterval=0.2 if tty else 10.0, file=sys.stderr, **kwargs)


def print_above_bars(msg: str) -> None:
    """``print(msg)`` from a thread beside a progress bar: the bars are cleared, the line printed and the bars
    drawn again below it (``tqdm.write``), rather than the line landing in the middle of a bar."""
    from tqdm.auto import tqdm

    tqdm.write(msg, file=sys.stdout)


def compiled_yet(fn) -> bool:
    """Whether a jitted ``fn`` has compiled anything in this process (a plain function: True)."""
    size = getattr(fn, "_cache_size", None)
    return size is None or size() > 0


def restart_clock(bar, postfix: str = "") -> None:
    """Count a tqdm bar's rate and ETA from now, keeping its position: the first step that compiled (seconds
    of XLA, once) is not the pace of the rest, and an ETA from it overstates the time left many times over."""
    if getattr(bar, "disable", True):
        return
    n = bar.n
    bar.reset()
    bar.initial = bar.n = bar.last_print_n = n
    bar.set_postfix_str(postfix)
