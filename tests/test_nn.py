"""jaxadapter.nn: parameter descriptions (init statistics against PyTorch's own initialisers, per-path
draws, abstract shapes) and the shared layers against torch."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import jaxadapter.nn as nn
from jaxadapter.utils import flatten
from tests.conftest import rel_err


def _ks(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov statistic: the largest gap between the empirical CDFs."""
    a, b = np.sort(np.ravel(a)), np.sort(np.ravel(b))
    grid = np.concatenate([a, b])
    return float(np.max(np.abs(np.searchsorted(a, grid, "right") / a.size - np.searchsorted(b, grid, "right") / b.size)))


def _ks_limit(n: int, m: int) -> float:
    """KS statistic two samples of one distribution exceed with probability 1e-6 (asymptotic formula)."""
    return math.sqrt(-math.log(0.5e-6) / 2) * math.sqrt((n + m) / (n * m))


def _check_same_distribution(ours, theirs, bound=None):
    ours, theirs = np.asarray(ours, np.float64).ravel(), np.asarray(theirs, np.float64).ravel()
    assert _ks(ours, theirs) < _ks_limit(ours.size, theirs.size)
    # moments within sampling error (5 standard errors of the std; the mean relative to the std)
    se = 5 / math.sqrt(2 * min(ours.size, theirs.size))
    assert abs(ours.std() / theirs.std() - 1) < se
    assert abs(ours.mean() - theirs.mean()) < 10 * theirs.std() / math.sqrt(min(ours.size, theirs.size))
    if bound is not None:
        assert np.abs(ours).max() <= bound and np.abs(ours).max() > 0.999 * bound


def test_torch_uniform_matches_pytorch_linear_default():
    torch.manual_seed(0)
    lin = torch.nn.Linear(1536, 1024)  # 1.5M weights
    p = nn.init(jax.random.key(0), nn.dense_spec(1536, 1024))
    bound = 1 / math.sqrt(1536)
    assert p["weight"].shape == (1536, 1024) and p["bias"].shape == (1024,)
    _check_same_distribution(p["weight"], lin.weight.detach().numpy(), bound)
    _check_same_distribution(p["bias"], lin.bias.detach().numpy())
    assert np.abs(np.asarray(p["bias"])).max() <= bound
    # a different shape with the same fan-in has the same bound; the bound follows the fan-in
    assert nn.Param((1536, 7), "torch_uniform").bound == bound == nn.Param((7,), "torch_uniform", fan_in=1536).bound


def test_torch_uniform_matches_pytorch_conv2d_default():
    torch.manual_seed(1)
    conv = torch.nn.Conv2d(128, 512, 3)  # fan-in 1152, 590k weights
    p = nn.init(jax.random.key(1), nn.conv_spec(3, 3, 128, 512))
    assert p["weight"].shape == (3, 3, 128, 512)
    bound = 1 / math.sqrt(3 * 3 * 128)
    _check_same_distribution(p["weight"], conv.weight.detach().numpy(), bound)
    _check_same_distribution(p["bias"], conv.bias.detach().numpy())


def test_normal_matches_torch_randn():
    torch.manual_seed(2)
    p = nn.init(jax.random.key(2), {"b": nn.Param((1000, 800), "normal", 0.2)})
    _check_same_distribution(p["b"], torch.randn(1000, 800).numpy() * 0.2)


def test_fan_in_norm_matches_vpt_fan_in_layer():
    """VPT's FanInInitReLULayer: PyTorch's default draw, each output unit's fan-in rescaled to norm init_scale."""
    torch.manual_seed(3)
    conv = torch.nn.Conv2d(64, 256, 3)
    with torch.no_grad():
        conv.weight *= 0.7 / torch.linalg.vector_norm(conv.weight, dim=(1, 2, 3), keepdim=True)
    w = np.asarray(nn.init(jax.random.key(3), {"w": nn.Param((3, 3, 64, 256), "fan_in_norm", 0.7)})["w"])
    norms = np.sqrt((w.astype(np.float64) ** 2).sum(axis=(0, 1, 2)))
    np.testing.assert_allclose(norms, 0.7, rtol=1e-5)
    _check_same_distribution(w, conv.weight.detach().numpy())
    d = np.asarray(nn.init(jax.random.key(4), {"w": nn.Param((300, 40), "fan_in_norm", 1.4)})["w"])
    np.testing.assert_allclose(np.sqrt((d.astype(np.float64) ** 2).sum(axis=0)), 1.4, rtol=1e-5)


def test_draws_follow_the_path_not_the_tree():
    """Adding, removing or reordering leaves leaves every other leaf's numbers as they were."""
    spec = {
        "a": nn.dense_spec(8, 16),
        "blocks": [{"w": nn.Param((16, 16), "normal", 1.0)} for _ in range(3)],
        "norm": nn.norm_spec(16),
    }
    key = jax.random.key(7)
    base = flatten(nn.init(key, spec))
    grown = {"extra": nn.Param((5000,), "uniform", 3.0), **spec, "blocks": spec["blocks"] + [spec["blocks"][0]]}
    grown["a"] = {"bias": spec["a"]["bias"]}  # the weight removed
    after = flatten(nn.init(key, grown))
    for k, v in after.items():
        if k in base:
            np.testing.assert_array_equal(np.asarray(v), np.asarray(base[k]), err_msg=k)
    # same shape and initialiser at different paths, or another key: different numbers
    assert not np.array_equal(base["blocks/0/w"], base["blocks/1/w"])
    other = flatten(nn.init(jax.random.key(8), spec))
    assert not np.array_equal(other["blocks/0/w"], base["blocks/0/w"])
    # a raw uint32 key works the same way as a typed one
    raw = flatten(nn.init(jax.random.PRNGKey(7), spec))
    assert all(np.asarray(raw[k]).shape == np.asarray(base[k]).shape for k in base)
    # a leaf bigger than one draw block: no repeated blocks
    big = np.asarray(nn.init(key, {"x": nn.Param((3 * nn.DRAW_BLOCK + 5,), "uniform", 1.0)})["x"])
    blocks = big[: 3 * nn.DRAW_BLOCK].reshape(3, -1)
    assert not np.array_equal(blocks[0], blocks[1]) and not np.array_equal(blocks[1], blocks[2])


def test_abstract_and_shapes_describe_init():
    spec = {
        "conv": nn.conv_spec(3, 3, 4, 8, bias=False),
        "layers": [nn.dense_spec(8, 8), nn.dense_spec(8, 2)],
        "slopes": nn.Param((4,), "fixed", values=(1.0, 0.5, 0.25, 0.125)),
        "stats": {"mean": nn.Param((2, 3), "zeros"), "std": nn.Param((2, 3), "ones")},
    }
    params = nn.init(jax.random.key(0), spec)
    abstract = nn.abstract(spec)
    assert jax.tree_util.tree_structure(abstract) == jax.tree_util.tree_structure(params)
    assert jax.eval_shape(lambda k: nn.init(k, spec), jax.random.key(0)) == abstract
    assert nn.shapes(spec) == {k: v.shape for k, v in flatten(params).items()}
    assert "conv/bias" not in nn.shapes(spec) and nn.shapes(spec)["layers/1/weight"] == (8, 2)
    np.testing.assert_array_equal(params["slopes"], [1.0, 0.5, 0.25, 0.125])
    np.testing.assert_array_equal(params["stats"]["mean"], np.zeros((2, 3)))
    np.testing.assert_array_equal(params["stats"]["std"], np.ones((2, 3)))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(params))
    half = nn.init(jax.random.key(0), spec, jnp.bfloat16)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree_util.tree_leaves(half))
    assert nn.abstract(spec, jnp.bfloat16)["layers"][0]["weight"].dtype == jnp.bfloat16


def test_param_refuses_what_it_cannot_fill():
    with pytest.raises(ValueError, match="unknown initialiser 'glorot'"):
        nn.Param((2, 2), "glorot")
    with pytest.raises(ValueError, match="one value per element"):
        nn.Param((2, 3), "fixed", values=(1.0, 2.0))
    with pytest.raises(TypeError, match="a/b is a ndarray, not a Param"):
        nn.init(jax.random.key(0), {"a": {"b": np.zeros(2)}})


# ------------------------------------------------------------------------------------------- layers


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dense_matches_torch_linear(seed):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((3, 5, 24)).astype(np.float32)
    lin = torch.nn.Linear(24, 40)
    with torch.no_grad():
        lin.weight.normal_()
        lin.bias.normal_()
        want = lin(torch.from_numpy(x)).numpy()
    p = {"weight": jnp.asarray(lin.weight.detach().numpy().T), "bias": jnp.asarray(lin.bias.detach().numpy())}
    assert rel_err(nn.dense(p, jnp.asarray(x)), want) <= 1e-6
    assert rel_err(nn.dense(p, jnp.asarray(x[0, 0])), want[0, 0]) <= 1e-6  # one vector, no batch axes
    assert nn.dense({"weight": p["weight"]}, jnp.asarray(x)).shape == (3, 5, 40)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_attention_matches_torch_sdpa(seed):
    rng = np.random.default_rng(seed)
    b, h, t, s, d = 2, 3, 7, 9, 16
    q, k, v = (rng.standard_normal(shape).astype(np.float32) for shape in ((b, h, t, d), (b, h, s, d), (b, h, s, d)))
    mask = rng.random((b, 1, t, s)) < 0.7
    mask[..., 0] = True  # every query sees a key (a fully masked row is uniform here, NaN in torch)
    bias = rng.standard_normal((1, h, t, s)).astype(np.float32)
    tq, tk, tv = map(torch.from_numpy, (q, k, v))
    want = F.scaled_dot_product_attention(
        tq, tk, tv, attn_mask=torch.from_numpy(np.where(mask, bias, -np.inf).astype(np.float32)), scale=0.3
    ).numpy()
    got = nn.attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), 0.3, jnp.asarray(mask), jnp.asarray(bias))
    assert np.abs(want).max() > 0.1
    assert rel_err(got, want) <= 1e-5
    plain = F.scaled_dot_product_attention(tq, tk, tv).numpy()
    assert rel_err(nn.attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), d**-0.5), plain) <= 1e-5
