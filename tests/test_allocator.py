"""jaxadapter.allocator: with freed memory kept, XLA's large per-call buffers no longer come back as fresh pages."""

import subprocess
import sys

import pytest

# One jitted function whose 64 MB product (4096 x 4096 float32) is a temporary buffer of every call, as a training
# step's activations are; the page faults of calls 2..12 are printed. A fresh process, so that the allocator's
# settings apply from its start, as a command's.
SCRIPT = """
import resource, sys
from jaxadapter.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
import jax, jax.numpy as jnp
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
    # none: measured in 4 runs, 0 to 4 of the 11 calls still got 16,384 (the next call's buffer asked for before the
    # last one's was freed, which grows the heap once more).
    median = lambda xs: sorted(xs)[len(xs) // 2]  # noqa: E731
    assert median(faults_default) >= 16_000, faults_default
    assert median(faults_kept) <= 200, faults_kept
