import jax
import numpy as np
import pytest

jax.config.update("jax_numpy_rank_promotion", "allow")


def rel_err(a, b) -> float:
    """max |a - b| / max |b|: the relative error the parity standards are stated in."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


@pytest.fixture
def rng():
    return np.random.default_rng(0)
