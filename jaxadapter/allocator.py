"""How the process's C allocator treats the large blocks XLA:CPU frees: kept for the next call.

XLA:CPU allocates an executable's temporary buffer afresh on every call (151 MB for the tiny IDM's training step at
batch 4) and frees it at the end. glibc serves a block that large with its own ``mmap`` and gives it back with
``munmap``, so every call touches brand-new pages: 31,500 page faults a step, each page zeroed by the kernel
before XLA writes it (``benchmarks/bench_idm_train.py`` prints the count). :func:`keep_freed_memory` asks glibc
to serve every block from one heap (one arena, no ``mmap``), to grow it in large steps and never to trim it, so
that a freed buffer is reused as it is: most steps then fault no page (``tests/test_allocator.py``). "Never"
matters for the CPU-sized IDM's step (600 MB of temporaries at batch 4): a buffer that no longer fits its freed
hole goes to the heap's top, and with the largest finite threshold (2^31 - 1 bytes) glibc gave that top back every
few steps, so one step in two faulted 156,000 pages anew (measured on a 2-core AMD EPYC). The price: the process
keeps the most memory it ever held until it exits, which suits a training or labelling command and the test suite.
"""

from __future__ import annotations

import ctypes
import sys

# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_MAX = -4
M_ARENA_MAX = -8
TOP_PAD = 256 << 20  # bytes the heap grows by beyond a request (address space; a page costs only once touched)


def keep_freed_memory() -> bool:
    """Set glibc's ``M_ARENA_MAX`` 1, ``M_MMAP_MAX`` 0, ``M_TRIM_THRESHOLD`` -1 (never trim, as ``mallopt(3)``
    defines it) and ``M_TOP_PAD`` 256 MB for this process; True when it did (Linux with glibc), False elsewhere
    (nothing changed). Without the padding a large block was often placed past a small one at the heap's top and
    faulted again (5 of 11 calls, measured). Best called before jax starts its threads: an arena a thread already
    made keeps serving it."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    settings = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, -1), (M_TOP_PAD, TOP_PAD))
    return all(mallopt(k, v) == 1 for k, v in settings)


__all__ = ["keep_freed_memory"]
