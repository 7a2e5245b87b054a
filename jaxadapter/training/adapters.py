"""Trainable adapters that read a window of frozen frame features and previous actions and predict the next action.

A window holds the features of frames o_1..o_T (``feats_btd``, ``[B, T, D]``) and the actions taken at the
first T-1 of them, a_1..a_{T-1} (``prev_bsa``, ``[B, T-1, 42]``); the target is a_T. Both adapters output
the hierarchical action VPT's head uses: ``button_logits [B, 8641]`` and ``camera_logits [B, 121]``.

**Previous actions are fed as binary vectors** (20 button bits + 11 pitch one-hot + 11 yaw one-hot, the
vector :func:`jaxadapter.actions.binary_vector` builds from the hierarchical class after the round trip)
through one dense layer, not as button-class / camera-class embedding tables. An 8641 x d table is mostly
rows that a few thousand windows never touch; a rare combination such as "forward+jump+attack" shares
its bits with common ones and so gets a meaningful embedding anyway, and the input layer costs 42 x d
parameters instead of 8762 x d.

**Transformer adapter** (the main one; the fusion follows Flamingo's gated cross-attention, Alayrac et al.
2022, with pre-LN blocks as in GPT-2). The sequence of "action tokens" is a_1..a_{T-1} embedded, then a
learned query for step T, each with a learned position. Every block does

    a = a + SelfAttn(LN(a))                            causal: token t sees tokens <= t
    a = a + tanh(gate) * CrossAttn(LN(a), LN(v))      causal in time: token t sees frames o_1..o_t
    a = a + MLP(LN(a))

where ``v`` are the visual tokens (LN, dense to the width, learned positions). Both attentions add a
learned recency bias ``-slope_h * (t - s)`` to their logits (ALiBi, Press et al. 2022, with learnable
slopes initialised 1, 1/2, 1/4, ... per head): the latest frame and the latest action carry most of
the information about the next action, and learned positions that start at std 0.02 would need
hundreds of steps to single them out after the LayerNorms. Token t is the action taken
*at* frame t, so it may see that frame; the query (token T) sees all T frames and all previous actions.
``gate`` starts at 0, so a fresh adapter is exactly its action-only self. Adam moves a scalar by about
the learning rate per step whatever the size of its gradient, which would open a gate at lr 1e-3 only
after hundreds of steps; the gate therefore reads ``tanh(gate_scale * gate)`` (``gate_scale`` 10 by
default, the same as a 10x learning rate for the gate), so vision is used within a few dozen steps
(``tests/test_adapters.py`` checks that a vision-only target is learnt).

**FiLM adapter** (the comparison; Perez et al. 2018). A context vector is an MLP of the flattened
action history; it generates per-channel ``gamma, beta`` (zero-initialised, so the modulation starts as
the identity) that modulate the projected visual tokens ``v * (1 + gamma) + beta``; the T modulated
tokens are flattened and go through an MLP. No attention, and a first MLP layer that sees every frame at
once: more parameters per window and less inductive bias, which is why it is the one expected to overfit.

Both end in ``LN`` then two dense heads. The heads' weights start small (std 0.01; zero would block
every gradient into the trunk for the first step) and their biases at zero, or at the training set's
log prior (:func:`set_output_prior`), so that a fresh adapter predicts nearly the prior.

Parameters are plain dicts; dense weights are ``[in, out]`` as in :mod:`jaxadapter.nn`.

**Precision** is the config's ``precision``: ``"fp32"`` (the reference) or ``"bf16"``, mixed precision:
every product runs on bfloat16 operands with float32 accumulation while the parameters (the master
copy the optimiser updates), LayerNorms, softmax, residual stream and the logits stay float32.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

import jaxadapter.nn as nn

from ..actions import BINARY_DIM, N_BUTTON_CLASSES, N_BUTTONS, N_CAMERA_CLASSES
from ..binary import binary_to_classes
from ..errors import AdapterError

PARAM_BUDGET = 500_000_000  # backbone + adapter, the seed abstract's budget


@dataclass(frozen=True)
class TransformerAdapterConfig:
    """Cross-attention fusion adapter. ``window`` is T (frames per window, T-1 previous actions)."""

    feature_dim: int
    window: int = 16
    width: int = 128
    depth: int = 2
    heads: int = 4
    mlp_ratio: int = 2
    gate_scale: float = 10.0
    ln_eps: float = 1e-5
    n_button_classes: int = N_BUTTON_CLASSES
    n_camera_classes: int = N_CAMERA_CLASSES
    action_dim: int = BINARY_DIM
    precision: str = "fp32"
    copy_residual: bool = False

    kind = "transformer"

    def __post_init__(self):
        _check_common(self)
        if self.width % self.heads:
            raise AdapterError(f"transformer adapter: width {self.width} is not divisible by heads {self.heads}")


@dataclass(frozen=True)
class FilmAdapterConfig:
    """FiLM adapter. ``width``: projected visual channels; ``hidden``: MLP width; ``depth``: MLP layers."""

    feature_dim: int
    window: int = 16
    width: int = 128
    hidden: int = 256
    depth: int = 2
    context: int = 128
    ln_eps: float = 1e-5
    n_button_classes: int = N_BUTTON_CLASSES
    n_camera_classes: int = N_CAMERA_CLASSES
    action_dim: int = BINARY_DIM
    precision: str = "fp32"
    copy_residual: bool = False

    kind = "film"

    def __post_init__(self):
        _check_common(self)


AdapterConfig = TransformerAdapterConfig | FilmAdapterConfig


def _check_common(cfg) -> None:
    name = type(cfg).__name__
    for field in dataclasses.fields(cfg):
        v = getattr(cfg, field.name)
        if isinstance(v, int) and not isinstance(v, bool) and v < 1:
            raise AdapterError(f"{name}: {field.name} must be >= 1, got {v}")
    if cfg.window < 2:
        raise AdapterError(f"{name}: window must be >= 2 (T frames and T-1 previous actions), got {cfg.window}")
    if cfg.precision not in nn.PRECISIONS:
        raise AdapterError(f"{name}: precision must be one of {', '.join(nn.PRECISIONS)}, got {cfg.precision!r}")


def make_config(kind: str, feature_dim: int, window: int, **widths) -> AdapterConfig:
    """``kind`` "transformer" or "film"; ``widths`` are that config's fields (unknown ones are an error)."""
    cls = {"transformer": TransformerAdapterConfig, "film": FilmAdapterConfig}.get(kind)
    if cls is None:
        raise AdapterError(f"unknown adapter {kind!r} (expected 'transformer' or 'film')")
    names = {f.name for f in dataclasses.fields(cls)}
    bad = sorted(set(widths) - names)
    if bad:
        raise AdapterError(f"{kind} adapter has no option {bad[0]!r} (it has: {', '.join(sorted(names))})")
    return cls(feature_dim=int(feature_dim), window=int(window), **widths)


def config_to_dict(cfg: AdapterConfig) -> dict:
    return {"kind": cfg.kind, **dataclasses.asdict(cfg)}


def config_from_dict(d: dict) -> AdapterConfig:
    d = dict(d)
    kind = d.pop("kind")
    return make_config(kind, d.pop("feature_dim"), d.pop("window"), **d)


# ---------------------------------------------------------------------------------------------- init


def _attn_spec(d: int) -> dict:
    return {"q": nn.dense_spec(d, d), "k": nn.dense_spec(d, d), "v": nn.dense_spec(d, d), "o": nn.dense_spec(d, d)}


def _recency_spec(heads: int) -> nn.Param:
    """Per-head slopes of the recency bias, 1, 1/2, 1/4, ...: head 0 looks mostly at the latest step."""
    return nn.Param((heads,), "fixed", values=tuple(2.0**-h for h in range(heads)))


def _heads_spec(d: int, cfg) -> dict:
    heads = {
        "buttons": {"weight": nn.Param((d, cfg.n_button_classes), "normal", 0.01), "bias": nn.Param((cfg.n_button_classes,))},
        "camera": {"weight": nn.Param((d, cfg.n_camera_classes), "normal", 0.01), "bias": nn.Param((cfg.n_camera_classes,))},
    }
    if cfg.copy_residual:  # per class, the logit added when the previous action had that class
        heads["copy"] = {"buttons": nn.Param((cfg.n_button_classes,)), "camera": nn.Param((cfg.n_camera_classes,))}
    return heads


def _transformer_spec(cfg: TransformerAdapterConfig) -> dict:
    d, t = cfg.width, cfg.window
    block = {
        "self_norm": nn.norm_spec(d),
        "self_attn": _attn_spec(d),
        "self_recency": _recency_spec(cfg.heads),
        "cross_norm": nn.norm_spec(d),
        "cross_kv_norm": nn.norm_spec(d),
        "cross_attn": _attn_spec(d),
        "cross_recency": _recency_spec(cfg.heads),
        "gate": nn.Param((1,), "zeros"),
        "mlp_norm": nn.norm_spec(d),
        "mlp": {"fc1": nn.dense_spec(d, cfg.mlp_ratio * d), "fc2": nn.dense_spec(cfg.mlp_ratio * d, d)},
    }
    return {
        "visual": {"norm": nn.norm_spec(cfg.feature_dim), "proj": nn.dense_spec(cfg.feature_dim, d)},
        "pos_visual": nn.Param((t, d), "normal", 0.02),
        "action_embed": nn.dense_spec(cfg.action_dim, d),
        "query": nn.Param((d,), "normal", 0.02),
        "pos_action": nn.Param((t, d), "normal", 0.02),
        "blocks": [block] * cfg.depth,  # specs are immutable: one description serves every block
        "final_norm": nn.norm_spec(d),
        "head": _heads_spec(d, cfg),
    }


def _film_spec(cfg: FilmAdapterConfig) -> dict:
    d, t = cfg.width, cfg.window
    d_ins = [t * d] + [cfg.hidden] * (cfg.depth - 1)
    return {
        "visual": {"norm": nn.norm_spec(cfg.feature_dim), "proj": nn.dense_spec(cfg.feature_dim, d)},
        "history": nn.dense_spec((t - 1) * cfg.action_dim, cfg.context),
        "film": {"weight": nn.Param((cfg.context, 2 * d)), "bias": nn.Param((2 * d,))},
        "mlp": [nn.dense_spec(d_in, cfg.hidden) for d_in in d_ins],
        "final_norm": nn.norm_spec(cfg.hidden),
        "head": _heads_spec(cfg.hidden, cfg),
    }


def param_spec(cfg: AdapterConfig) -> dict:
    """Every parameter of either adapter as an :class:`jaxadapter.nn.Param` (shape and initialiser).

    Dense layers start as PyTorch's ``nn.Linear`` does (U(+-1/sqrt(in))), learned positions and the
    query N(0, 0.02), head weights N(0, 0.01), norms 1 / 0, the gate, the head biases and the FiLM
    generator 0, the recency slopes 1, 1/2, 1/4, ...
    """
    if isinstance(cfg, TransformerAdapterConfig):
        return _transformer_spec(cfg)
    if isinstance(cfg, FilmAdapterConfig):
        return _film_spec(cfg)
    raise AdapterError(f"not an adapter config: {type(cfg).__name__}")


def init(key, cfg: AdapterConfig) -> dict:
    """Fresh parameters for either adapter from :func:`param_spec` (float32 dicts and lists)."""
    return nn.init(key, param_spec(cfg))


def transformer_init(key, cfg: TransformerAdapterConfig) -> dict:
    return init(key, cfg)


def film_init(key, cfg: FilmAdapterConfig) -> dict:
    return init(key, cfg)


def abstract(cfg: AdapterConfig) -> dict:
    """Shapes and dtypes of :func:`init`'s output (``jax.ShapeDtypeStruct`` leaves), computed without work."""
    return nn.abstract(param_spec(cfg))


def set_output_prior(params: dict, button_log_prior, camera_log_prior) -> dict:
    """Return ``params`` with the head biases set to log priors ``[8641]`` and ``[121]``.

    With zero head weights the fresh adapter then predicts exactly the prior, so training starts at the
    class-prior baseline instead of at log(8641) nats.
    """
    head = params["head"]
    new_head = {
        "buttons": {**head["buttons"], "bias": jnp.asarray(button_log_prior, jnp.float32)},
        "camera": {**head["camera"], "bias": jnp.asarray(camera_log_prior, jnp.float32)},
    }
    if new_head["buttons"]["bias"].shape != head["buttons"]["bias"].shape:
        raise AdapterError(f"button prior has shape {new_head['buttons']['bias'].shape}, head needs {head['buttons']['bias'].shape}")
    if new_head["camera"]["bias"].shape != head["camera"]["bias"].shape:
        raise AdapterError(f"camera prior has shape {new_head['camera']['bias'].shape}, head needs {head['camera']['bias'].shape}")
    return {**params, "head": {**head, **new_head}}


def set_copy_prior(params: dict, button_stay_logit, camera_stay_logit) -> dict:
    """Return ``params`` with the copy-residual logits (``[8641]``, ``[121]``: what a class gains when it is
    the previous action's) set, e.g. to :func:`jaxadapter.training.baselines.stay_logits`; unchanged
    without a copy residual."""
    if "copy" not in params["head"]:
        return params
    copy = {"buttons": jnp.asarray(button_stay_logit, jnp.float32), "camera": jnp.asarray(camera_stay_logit, jnp.float32)}
    for k, v in copy.items():
        if v.shape != params["head"]["copy"][k].shape:
            raise AdapterError(f"{k} stay logits have shape {v.shape}, the copy residual needs {params['head']['copy'][k].shape}")
    return {**params, "head": {**params["head"], "copy": copy}}


# --------------------------------------------------------------------------------------------- apply


def _gelu(x) -> jax.Array:
    """Exact (erf) GELU: on XLA:CPU it costs a third of the tanh approximation's time, forward and back."""
    return jax.nn.gelu(x, approximate=False)


def _mha(p: dict, x_btd, kv_bsd, heads: int, mask_ts, slopes_h, dist_ts, dtype=None) -> jax.Array:
    q = nn.split_heads(nn.dense(p["q"], x_btd, dtype), heads)
    k = nn.split_heads(nn.dense(p["k"], kv_bsd, dtype), heads)
    v = nn.split_heads(nn.dense(p["v"], kv_bsd, dtype), heads)
    scale = 1.0 / math.sqrt(q.shape[-1])
    bias_hts = -slopes_h[:, None, None] * dist_ts
    out_bhtd = nn.attention(q, k, v, scale, mask_bhts=mask_ts[None, None], bias_bhts=bias_hts[None], dtype=dtype)
    return nn.dense(p["o"], nn.merge_heads(out_bhtd), dtype)


def _mlp(p: dict, x, dtype=None):
    return nn.dense(p["fc2"], _gelu(nn.dense(p["fc1"], x, dtype)), dtype)


def _dtype(cfg):
    """The products' operand dtype for ``cfg.precision``: None (plain float32) or bfloat16."""
    dtype = nn.compute_dtype(cfg.precision)
    return None if dtype == jnp.float32 else dtype


def _check_inputs(cfg, feats_btd, prev_bsa):
    t = cfg.window
    if feats_btd.ndim != 3 or feats_btd.shape[1:] != (t, cfg.feature_dim):
        raise AdapterError(f"features have shape {tuple(feats_btd.shape)}, the adapter needs [B, {t}, {cfg.feature_dim}]")
    if prev_bsa.ndim != 3 or prev_bsa.shape[1:] != (t - 1, cfg.action_dim):
        raise AdapterError(f"previous actions have shape {tuple(prev_bsa.shape)}, the adapter needs [B, {t - 1}, {cfg.action_dim}]")
    if prev_bsa.shape[0] != feats_btd.shape[0]:
        raise AdapterError(f"batch sizes differ: features {feats_btd.shape[0]}, previous actions {prev_bsa.shape[0]}")


def _visual_tokens(p: dict, cfg, feats_btd):
    """``LN(feats) @ proj``: ``[B, T, D] -> [B, T, width]``, with the LN's affine part folded into the dense.

    ``(xhat * g + b) @ W + c = xhat @ (g[:, None] * W) + (b @ W + c)`` (the same function up to fp32
    rounding). The normalised ``xhat`` then depends on no parameter, so the backward pass needs neither
    the ``[B*T, D]`` input gradient (a third of the projection's FLOPs) nor the LN's elementwise backward
    over every feature: the two cost ~40% of the transformer step on XLA:CPU at D = 1024.
    """
    xhat_btd = nn.layer_norm(None, feats_btd.astype(jnp.float32), cfg.ln_eps)
    w_dk = p["norm"]["weight"][:, None] * p["proj"]["weight"]
    bias_k = p["norm"]["bias"] @ p["proj"]["weight"] + p["proj"]["bias"]
    return nn.dense({"weight": w_dk, "bias": bias_k}, xhat_btd, _dtype(cfg))


def _transformer_forward(params: dict, cfg: TransformerAdapterConfig, feats_btd, prev_bsa, query_only: bool):
    _check_inputs(cfg, feats_btd, prev_bsa)
    b, t, dtype = feats_btd.shape[0], cfg.window, _dtype(cfg)
    v_btd = _visual_tokens(params["visual"], cfg, feats_btd) + params["pos_visual"]
    act_bsd = nn.dense(params["action_embed"], prev_bsa.astype(jnp.float32), dtype)
    query_b1d = jnp.broadcast_to(params["query"], (b, 1, cfg.width))
    a_btd = jnp.concatenate([act_bsd, query_b1d], axis=1) + params["pos_action"]
    # One mask and one distance serve both attentions: token t may see tokens and frames s <= t.
    causal_tt = jnp.tril(jnp.ones((t, t), bool))
    dist_tt = (jnp.arange(t)[:, None] - jnp.arange(t)[None, :]).astype(jnp.float32)
    last = len(params["blocks"]) - 1
    for i, blk in enumerate(params["blocks"]):
        h = nn.layer_norm(blk["self_norm"], a_btd, cfg.ln_eps)
        mask, dist = causal_tt, dist_tt
        if query_only and i == last:
            # Only the query's output is read: in the last block the other tokens serve as keys and
            # values of the self-attention and need no update (the same numbers, ~1/3 less work).
            a_btd, mask, dist = a_btd[:, -1:], causal_tt[-1:], dist_tt[-1:]
        a_btd = a_btd + _mha(blk["self_attn"], h[:, -a_btd.shape[1]:], h, cfg.heads, mask, blk["self_recency"], dist, dtype)
        h = nn.layer_norm(blk["cross_norm"], a_btd, cfg.ln_eps)
        kv = nn.layer_norm(blk["cross_kv_norm"], v_btd, cfg.ln_eps)
        gate = jnp.tanh(cfg.gate_scale * blk["gate"][0])
        a_btd = a_btd + gate * _mha(blk["cross_attn"], h, kv, cfg.heads, mask, blk["cross_recency"], dist, dtype)
        h = nn.layer_norm(blk["mlp_norm"], a_btd, cfg.ln_eps)
        a_btd = a_btd + _mlp(blk["mlp"], h, dtype)
    return nn.layer_norm(params["final_norm"], a_btd, cfg.ln_eps)


def transformer_tokens(params: dict, cfg: TransformerAdapterConfig, feats_btd, prev_bsa) -> jax.Array:
    """Final (normed) action-token states ``[B, T, width]``: a_1..a_{T-1}, then the query for step T."""
    return _transformer_forward(params, cfg, feats_btd, prev_bsa, query_only=False)


def _heads(p: dict, h_bd, prev_bsa, dtype=None):
    """Float32 logits (the 8641- and 121-way log-softmax of the loss run on them in float32).

    With a copy residual (``p["copy"]``), the class of the previous action a_{T-1} gets its learned stay
    logit added in each head, so the trunk models how the next action *differs* from the last one rather
    than spending itself on reproducing it; a withheld history (all zeros, no real action) adds nothing.
    """
    bl, cl = nn.dense(p["buttons"], h_bd, dtype), nn.dense(p["camera"], h_bd, dtype)
    if "copy" not in p:
        return bl, cl
    last_ba = prev_bsa[:, -1].astype(jnp.float32)
    has = (jnp.sum(last_ba[:, N_BUTTONS:], axis=-1) > 0.5).astype(jnp.float32)[:, None]
    prev_b, prev_c = binary_to_classes(last_ba)
    bl = bl + has * jax.nn.one_hot(prev_b, bl.shape[-1]) * p["copy"]["buttons"]
    cl = cl + has * jax.nn.one_hot(prev_c, cl.shape[-1]) * p["copy"]["camera"]
    return bl, cl


def transformer_apply(params: dict, cfg: TransformerAdapterConfig, feats_btd, prev_bsa):
    """``feats [B, T, D]``, ``prev [B, T-1, 42]`` -> ``(button_logits [B, 8641], camera_logits [B, 121])``."""
    h_b1d = _transformer_forward(params, cfg, feats_btd, prev_bsa, query_only=True)
    return _heads(params["head"], h_b1d[:, -1], prev_bsa, _dtype(cfg))


def film_apply(params: dict, cfg: FilmAdapterConfig, feats_btd, prev_bsa):
    """``feats [B, T, D]``, ``prev [B, T-1, 42]`` -> ``(button_logits [B, 8641], camera_logits [B, 121])``."""
    _check_inputs(cfg, feats_btd, prev_bsa)
    b, dtype = feats_btd.shape[0], _dtype(cfg)
    v_btd = _visual_tokens(params["visual"], cfg, feats_btd)
    ctx_bc = _gelu(nn.dense(params["history"], prev_bsa.astype(jnp.float32).reshape(b, -1), dtype))
    gamma_bd, beta_bd = jnp.split(nn.dense(params["film"], ctx_bc, dtype), 2, axis=-1)
    v_btd = v_btd * (1.0 + gamma_bd[:, None, :]) + beta_bd[:, None, :]
    h = v_btd.reshape(b, -1)
    for layer in params["mlp"]:
        h = _gelu(nn.dense(layer, h, dtype))
    return _heads(params["head"], nn.layer_norm(params["final_norm"], h, cfg.ln_eps), prev_bsa, dtype)


def apply(params: dict, cfg: AdapterConfig, feats_btd, prev_bsa):
    """Either adapter: ``(button_logits [B, 8641], camera_logits [B, 121])``."""
    if isinstance(cfg, TransformerAdapterConfig):
        return transformer_apply(params, cfg, feats_btd, prev_bsa)
    if isinstance(cfg, FilmAdapterConfig):
        return film_apply(params, cfg, feats_btd, prev_bsa)
    raise AdapterError(f"not an adapter config: {type(cfg).__name__}")


# ------------------------------------------------------------------------------------------- budget


def param_count(params_or_cfg) -> int:
    """Number of trainable scalars of an adapter: its parameters, or its config (via :func:`abstract`)."""
    if isinstance(params_or_cfg, (TransformerAdapterConfig, FilmAdapterConfig)):
        params_or_cfg = abstract(params_or_cfg)
    return nn.count_params(params_or_cfg)


def check_budget(adapter_params: int, backbone_params: int | None, log=print, budget: int = PARAM_BUDGET) -> bool:
    """Report the parameter counts; warn (``warnings.warn`` and ``log``) when the sum exceeds ``budget``.

    Returns True when within budget (or when the backbone's count is unknown).
    """
    if backbone_params is None:
        log(f"adapter: {adapter_params:,} parameters (backbone size unknown)")
        return True
    total = int(adapter_params) + int(backbone_params)
    log(f"parameters: backbone {int(backbone_params):,} + adapter {int(adapter_params):,} = {total:,}")
    if total > budget:
        msg = f"backbone + adapter = {total:,} parameters, over the {budget:,} budget of the seed experiment"
        warnings.warn(msg, stacklevel=2)
        log(f"warning: {msg}")
        return False
    return True


def numpy_params(params) -> dict:
    """A copy of the parameters as numpy float32 arrays (for saving, or for a reference model)."""
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), params)
