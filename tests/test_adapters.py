"""jaxadapter.adapters: parity with the PyTorch peer, causality, the gate, budgets and errors."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import torch

from jaxadapter.training import adapters as A
from tests.conftest import rel_err
from tests.reference.adapters_torch import build, load_jax_params

D, T = 24, 6


def _cfg(kind, **kw):
    if kind == "transformer":
        return A.make_config(kind, D, T, width=32, depth=2, heads=4, **kw)
    return A.make_config(kind, D, T, width=16, hidden=48, depth=2, context=20, **kw)


def _randomise(params, seed):
    """Every leaf non-trivial (heads, gates and FiLM generators start at zero otherwise)."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    rng = np.random.default_rng(seed)
    out = [np.asarray(x) + rng.normal(size=x.shape).astype(np.float32) * 0.3 for x in leaves]
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in out])


def _inputs(seed, b=5):
    rng = np.random.default_rng(seed)
    feats = (rng.normal(size=(b, T, D)) * 2 + 0.5).astype(np.float32)
    prev = (rng.random((b, T - 1, 42)) < 0.3).astype(np.float32)
    return feats, prev


@pytest.mark.parametrize("kind", ["transformer", "film"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_matches_pytorch(kind, seed):
    cfg = _cfg(kind)
    params = _randomise(A.init(jax.random.PRNGKey(seed), cfg), seed)
    feats, prev = _inputs(seed)
    bl, cl = jax.jit(lambda p, f, a: A.apply(p, cfg, f, a))(params, feats, prev)
    assert bl.shape == (5, 8641) and cl.shape == (5, 121)
    for query_only_last in (False, True):
        model = load_jax_params(build(cfg, query_only_last), A.numpy_params(params)).eval()
        with torch.no_grad():
            tb, tc = model(torch.from_numpy(feats), torch.from_numpy(prev))
        assert rel_err(bl, tb.numpy()) <= 1e-5
        assert rel_err(cl, tc.numpy()) <= 1e-5
    assert np.std(np.asarray(bl)) > 0.1  # not a degenerate comparison


@pytest.mark.parametrize("seed", [0, 1])
def test_transformer_is_causal_in_time(seed):
    cfg = _cfg("transformer")
    params = _randomise(A.init(jax.random.PRNGKey(seed), cfg), seed)
    feats, prev = _inputs(seed)
    tokens = jax.jit(lambda p, f, a: A.transformer_tokens(p, cfg, f, a))
    base = np.asarray(tokens(params, feats, prev))
    for t in range(T):
        f2 = feats.copy()
        f2[:, t] += 3.0 * np.random.default_rng(t).normal(size=(5, D)).astype(np.float32)
        out = np.asarray(tokens(params, f2, prev))
        # a step sees only frames up to its own: tokens before t are unchanged, bit for bit
        np.testing.assert_array_equal(out[:, :t], base[:, :t])
        # the token at t and the target query (last token) see frame t
        assert np.abs(out[:, t] - base[:, t]).max() > 1e-3
        assert np.abs(out[:, -1] - base[:, -1]).max() > 1e-3
    for s in range(T - 1):  # previous action a_{s+1} reaches only later tokens
        p2 = prev.copy()
        p2[:, s] = 1.0 - p2[:, s]
        out = np.asarray(tokens(params, feats, p2))
        np.testing.assert_array_equal(out[:, :s], base[:, :s])
        assert np.abs(out[:, -1] - base[:, -1]).max() > 1e-3


def test_fresh_adapters_ignore_what_their_zero_init_switches_off():
    feats, prev = _inputs(0)
    cfg = _cfg("transformer")
    params = A.init(jax.random.PRNGKey(0), cfg)
    f = jax.jit(lambda p, x, a: A.apply(p, cfg, x, a)[0])
    bl, bl2 = f(params, feats, prev), f(params, feats * 5 + 1, prev)  # gate 0: vision not used yet
    np.testing.assert_array_equal(np.asarray(bl), np.asarray(bl2))
    assert A.param_count(params) == A.param_count(cfg)
    cfg = _cfg("film")
    params = A.init(jax.random.PRNGKey(0), cfg)
    f = jax.jit(lambda p, x, a: A.apply(p, cfg, x, a)[0])
    bl, bl2 = f(params, feats, prev), f(params, feats, 1.0 - prev)  # gamma = beta = 0: history not used yet
    np.testing.assert_array_equal(np.asarray(bl), np.asarray(bl2))


def test_transformer_learns_to_use_vision_quickly():
    """A target that depends on the current frame only; the gate starts closed and must open.

    The action history is noise; without vision the best accuracy is 0.5. 120 Adam steps suffice.
    """
    cfg = A.make_config("transformer", 32, 8, width=32, depth=1, heads=2)
    rng = np.random.default_rng(0)
    n = 2048
    x = rng.normal(size=(n, 8, 32)).astype(np.float32)
    prev = (rng.random((n, 7, 42)) < 0.2).astype(np.float32)
    y = np.where(x[:, -1, 0] > 0, 4, 1).astype(np.int32)
    params = A.init(jax.random.PRNGKey(0), cfg)
    prior = np.full(8641, -20.0, np.float32)
    prior[[1, 4]] = np.log(0.5)
    params = A.set_output_prior(params, prior, np.zeros(121, np.float32))
    tx = optax.adam(2e-3)
    opt = tx.init(params)

    def loss_fn(p, xb, pb, yb):
        bl, _ = A.apply(p, cfg, xb, pb)
        return optax.softmax_cross_entropy_with_integer_labels(bl, yb).mean()

    @jax.jit
    def step(p, o, xb, pb, yb):
        g = jax.grad(loss_fn)(p, xb, pb, yb)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o

    for _ in range(120):
        idx = rng.integers(0, n - 512, 64)
        params, opt = step(params, opt, x[idx], prev[idx], y[idx])
    bl, _ = jax.jit(lambda p, xb, pb: A.apply(p, cfg, xb, pb))(params, x[-512:], prev[-512:])
    acc = float(np.mean(np.argmax(np.asarray(bl), -1) == y[-512:]))
    gates = [float(np.tanh(cfg.gate_scale * b["gate"][0])) for b in params["blocks"]]
    assert acc >= 0.85, (acc, gates)
    assert max(abs(g) for g in gates) > 0.2


def test_param_count_and_budget(recwarn):
    cfg = A.make_config("transformer", 1024, 16)
    n = A.param_count(cfg)
    d, m = 128, cfg.mlp_ratio
    per_block = 2 * (4 * d * d + 4 * d) + 2 * 4 + 1 + 4 * 2 * d + (d * m * d + m * d + m * d * d + d)
    want = (
        2 * 1024 + 1024 * d + d + 16 * d + 42 * d + d + d + 16 * d + 2 * per_block + 2 * d
        + d * 8641 + 8641 + d * 121 + 121
    )
    assert n == want
    logs = []
    assert A.check_budget(n, 70_000_000, log=logs.append)
    assert not recwarn.list
    assert not A.check_budget(n, 499_500_000, log=logs.append)
    assert "over the 500,000,000 budget" in str(recwarn.pop(UserWarning).message)
    assert any("warning" in line for line in logs)


def test_bad_configs_and_inputs_are_refused_clearly():
    with pytest.raises(A.AdapterError, match="not divisible by heads"):
        A.make_config("transformer", 16, 4, width=30, heads=4)
    with pytest.raises(A.AdapterError, match="window must be >= 2"):
        A.make_config("film", 16, 1)
    with pytest.raises(A.AdapterError, match="unknown adapter 'lstm'"):
        A.make_config("lstm", 16, 4)
    with pytest.raises(A.AdapterError, match="has no option 'hidden'"):
        A.make_config("transformer", 16, 4, hidden=3)
    cfg = _cfg("film")
    params = A.init(jax.random.PRNGKey(0), cfg)
    feats, prev = _inputs(0)
    with pytest.raises(A.AdapterError, match=r"features have shape \(5, 6, 23\), the adapter needs \[B, 6, 24\]"):
        A.apply(params, cfg, feats[..., :23], prev)
    with pytest.raises(A.AdapterError, match="previous actions have shape"):
        A.apply(params, cfg, feats, prev[:, :4])
    d = A.config_to_dict(cfg)
    assert A.config_from_dict(d) == cfg
