"""The one threading idiom the data path needs: a producer that fills a bounded queue until told to stop."""

from __future__ import annotations

import queue
import threading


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
