"""jaxadapter.allocator: with freed memory kept, XLA's large per-call buffers no longer come back as fresh pages."""

import subprocess
import sys

import pytest

# One jitted function whose 64 MB product (4096 x 4096 float32) is a temporary buffer of every call, as a training
# step's activations are; the page faults of calls 2..12 are printed. A fresh process, so that the allocator's
# settings apply from its start, as a command's. Dispatch is synchronous, so that each call's buffer is freed before
# the next one's is asked for: asynchronously, on a loaded machine (the suite's other worker), the free ran late and
# 2 to 6 of the 11 calls faulted anew in 15 runs by hand, and once, in CI, most of them.
SCRIPT = """
import resource, sys
from jaxadapter.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
import jax, jax.numpy as jnp
jax.config.update("jax_cpu_enable_async_dispatch", False)
x = jnp.ones((4096, 64), jnp.float32)
f = jax.jit(lambda x: jnp.sin(x @ x.T).sum())
faults = []
for i in range(12):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(kept, *faults[1:])
"""


def later_call_faults(mode: str) -> tuple[bool, list[int]]:
    out = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, check=True).stdout.split()
    return out[0] == "True", [int(x) for x in out[1:]]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_memory_serves_the_next_call_without_new_pages():
    kept, faults_kept = later_call_faults("keep")
    _, faults_default = later_call_faults("default")
    assert kept
    # Medians of the 11 calls. By default the 16,384 pages of 4 KB come afresh on every call. Kept, most calls need
    # none: measured in 30 runs beside a busy numpy process, 0 to 2 of the 11 calls (the first ones, while the heap
    # settles) still got 16,384.
    median = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    assert median(faults_default) >= 16_000, faults_default
    assert median(faults_kept) <= 200, faults_kept


# A freed block larger than 2^31 - 1 bytes, the largest finite trim threshold, at the heap's top: glibc gives it back
# to the kernel unless trimming is off. Prints the resident MB with the block written and after it is freed; the
# resident size is read through a file opened before, so that nothing is allocated past the block meanwhile.
TRIM_SCRIPT = """
import ctypes, os
from jaxadapter import allocator
allocator.keep_freed_memory()
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
statm = os.open("/proc/self/statm", os.O_RDONLY)
resident_pages = lambda: os.pread(statm, 100, 0).split()[1]
n = 9 << 28  # 2.25 GiB
block = libc.malloc(n)
ctypes.memset(block, 1, n)
written = resident_pages()
libc.free(block)
freed = resident_pages()
page = os.sysconf("SC_PAGE_SIZE")
print(int(written) * page >> 20, int(freed) * page >> 20)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_block_over_two_gigabytes_stays_with_the_process():
    out = subprocess.run([sys.executable, "-c", TRIM_SCRIPT], capture_output=True, text=True, check=True).stdout
    written, freed = (int(x) for x in out.split())
    # Measured: 2313 MB written, 2313 MB kept after the free. At the finite threshold (2^31 - 1) the same script
    # kept 265 MB (the 256 MB top pad) in 17 of 17 runs by hand, but once, inside the suite, kept it all, as
    # glibc trims only a heap it grew contiguously; so only the kept side is asserted.
    assert written >= 2300, written
    assert freed >= written - 16, (written, freed)
