import atexit
import os
import shutil
import tempfile

# One persistent XLA compilation cache for the whole test session: the same train/eval steps and backbones are
# compiled by several tests, by the subprocesses the command-line and multi-process tests start (they inherit
# the variable) and by the parallel workers (pytest -n 2, which inherit it from the first process). Set before
# jax is imported; removed at the end by the process that made it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _made = tempfile.mkdtemp(prefix="jaxadapter-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _made
    atexit.register(shutil.rmtree, _made, ignore_errors=True)

from jaxadapter.allocator import keep_freed_memory  # noqa: E402

keep_freed_memory()  # as every command does, before jax starts its threads (each worker imports this file first)

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "allow")


def rel_err(a, b) -> float:
    """max |a - b| / max |b|: the relative error the parity standards are stated in."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny reference models run many small calls, which torch's thread pool only slows on a 2-core machine:
    a module that asks for this (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``) runs torch on
    one thread."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def unoptimised_xla():
    """A module whose programs compile for far longer than they run asks for this (``pytestmark =
    pytest.mark.usefixtures("unoptimised_xla")``): they are compiled without most of XLA's optimisation
    (``jax_disable_most_optimizations``). The caches are cleared on the way in and out: every program of the module
    is compiled so, whatever ran before in the process, and none compiled so is reused after it."""
    if jax.config.read("jax_disable_most_optimizations"):  # already so for the whole process
        yield
        return
    jax.clear_caches()
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        yield
    finally:
        jax.config.update("jax_disable_most_optimizations", False)
        jax.clear_caches()


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# The files that take longest start first (longest first, as measured with --durations=0), so that with several
# workers (pytest -n) no long one is left running alone at the end; the rest keep their order.
SLOW_FIRST = ("test_rollout.py", "test_train_cli.py", "test_distributed.py", "test_siglip.py", "test_demo_towers.py",
              "test_vpt.py", "test_pretrain_vpt.py", "test_copycat.py", "test_features.py", "test_precision.py",
              "test_pretrain_siglip.py", "test_agent.py", "test_idm.py", "test_cli.py", "test_adapters.py",
              "test_siglip_text.py", "test_training.py", "test_idm_training.py", "test_readme.py", "test_losses.py",
              "test_bootstrap.py", "test_siglip_preprocess.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(SLOW_FIRST)))
