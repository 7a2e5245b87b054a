"""OpenAI's VPT policy (Video PreTraining, Baker et al. 2022) in pure JAX: a frozen Minecraft backbone.

The math follows OpenAI's ``Video-Pre-Training/lib``:

* ``policy.py`` ``MinecraftPolicy``: image scaling (``ImgPreprocessing``), ``ImgObsProcess`` (ImpalaCNN then a
  linear layer to ``hidsize``), an optional pre-LN, the residual recurrent blocks, ReLU, ``lastlayer``,
  ``final_ln``; ``MinecraftAgentPolicy``: the action heads and the value head on that latent;
* ``impala_cnn.py``: down-stacks of a first conv, 3/2/1 max-pool, post-pool GroupNorm and residual blocks,
  then a dense layer over the flattened map (PyTorch flattens it C, H, W; we transpose before flattening);
* ``util.py`` ``FanInInitReLULayer`` (norm *before* the layer, bias only without a norm, ReLU) and
  ``ResidualRecurrentBlock`` (pre-LN, masked attention which adds its own residual to the *normalised* input,
  then a residual pointwise MLP), ``bandify`` (the relative-position bias);
* ``masked_attention.py`` / ``xf.py``: self-attention over a key/value cache with the clipped-causal band
  mask and muP logits (``q k^T / head_dim``) plus the relative bias ``r_layer(x) . b_nd[:, t - s]``;
* ``action_head.py`` ``CategoricalActionHead`` (logits / temperature -> log-softmax),
  ``scaled_mse_head.py`` + ``normalize_ewma.py`` (the value head and its de-normaliser).

Attention state. With ``maxlen = attention_memory_size - timesteps`` (128 for the released models) every frame
attends to itself and the ``maxlen - 1`` frames before it, whatever the chunking: the original keeps the last
``maxlen`` keys and values per block as its state and its band mask admits time differences ``0..maxlen-1``.
The state here holds the same cache plus one ``valid`` flag per cached frame (the original's ``state_mask``,
identical across blocks, kept once). A ``first`` flag cuts everything before its frame. The original honours
``first`` only on a chunk's first frame; here it is honoured on any frame, so a chunk with an episode boundary
inside equals running the frames one by one (which is what the original does online). Chunk outputs do not
depend on the chunk length: chunks of 1, 7, 128 or 300 frames give the same latents.

Speed on XLA:CPU (measured, see ``benchmarks/bench_vpt.py``): the CNN runs 4 frames at a time inside each jitted
chunk (activations stay in cache), the 3/2/1 max-pool is two fused element-wise passes over strided views
instead of ``reduce_window``, and a 3x3 conv on very few input channels (the RGB input) folds pixel pairs into
channels (a block-Toeplitz weight), which XLA runs several times faster. All are exact rewrites of the same
arithmetic. The chunk function is compiled with the convolutions left to XLA's multi-threaded Eigen kernel
rather than YNNPACK's single-threaded one (see ``_cpu_compiler_options``).

Precision (:func:`with_precision`, ``VPTBackbone(..., precision="bf16")``): the CNN's and the transformer's
weight matrices and kernels in bfloat16, every product on bfloat16 operands accumulating in float32; the
GroupNorm / LayerNorm statistics, the attention logits and softmax, the relative bias, the residual stream,
the key/value cache and the action and value heads stay float32. The convolutions stay
``lax.conv_general_dilated`` in both precisions: rewritten as dots (9 shifted dots, a 3-tap width im2col,
a full im2col, ``conv_general_dilated_patches``; ``benchmarks/bench_conv.py``) none was faster on the
project's CPU, which has no bfloat16 units (see the README's "Speed").

Parameters are a plain pytree whose ``/``-joined paths are the PyTorch keys with ``.`` -> ``/``
(``net/img_process/cnn/stacks/0/firstconv/layer/weight``); layouts follow :mod:`jaxadapter.nn` (dense
``[in, out]``, conv HWIO). The value normaliser's buffers sit under ``value_head/normalizer/`` with the rest
(``debiasing_term`` as shape ``(1,)``: the torch scalar, kept 1-d so every file format round-trips it).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import jaxadapter.nn as nn

from ..actions import N_BUTTON_CLASSES, N_CAMERA_CLASSES
from ..errors import CheckpointError
from ..utils import flatten, params_digest, unflatten
from .checkpoints import assign_strict, check_tree_shapes, read_model_pickle, read_torch_state_dict

N_BASIS = 10  # relative-attention basis functions (xf.AttentionLayerBase)
CNN_OUTSIZE = 256  # ImgObsProcess(cnn_outsize=256)
N_BLOCK_PER_STACK = 2  # ImpalaCNN(nblock=2)
DEFAULT_CHUNK = 128  # frames per jitted call; bounds attention and activation memory
CNN_MICROBATCH = 4  # frames per CNN step inside a chunk: keeps the conv activations in cache

# ------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class VPTConfig:
    """Everything that shapes a VPT network; built from a ``.model`` file's kwargs by :meth:`from_model_dict`.

    ``conv_norm_groups`` is ``init_norm_kwargs["group_norm_groups"]`` (None: convs have no norm and a bias);
    ``dense_layer_norm`` is whether the dense layers (CNN dense, linear, lastlayer) get a LayerNorm, which
    ``MinecraftPolicy`` derives from the same kwargs.
    """

    img_shape: tuple[int, int, int] = (128, 128, 3)
    impala_width: int = 1
    impala_chans: tuple[int, ...] = (16, 32, 32)
    post_pool_groups: int | None = None
    conv_norm_groups: int | None = None
    first_conv_norm: bool = False
    dense_layer_norm: bool = False
    hidsize: int = 512
    use_pre_lstm_ln: bool = True
    n_recurrence_layers: int = 1
    attention_heads: int = 8
    attention_memory_size: int = 2048
    timesteps: int = 128
    use_pointwise_layer: bool = True
    pointwise_ratio: int = 4
    pointwise_use_activation: bool = False
    recurrence_is_residual: bool = True
    scale_input_img: bool = True
    img_statistics: str | None = None  # the original's path to a mean/std image; the tensors are in .weights
    img_stats_shape: tuple[int, ...] | None = None  # shape of net.img_preprocess.img_mean / img_std
    temperature: float = 1.0

    # -- derived sizes
    @property
    def chans(self) -> tuple[int, ...]:
        return tuple(int(self.impala_width * c) for c in self.impala_chans)

    @property
    def maxlen(self) -> int:
        """Frames each frame attends to, itself included (``memory_size - timesteps``)."""
        return self.attention_memory_size - self.timesteps

    @property
    def head_dim(self) -> int:
        return self.hidsize // self.attention_heads

    @property
    def cnn_out_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of the ImpalaCNN's last stack, the order PyTorch flattens."""
        h, w = self.img_shape[0], self.img_shape[1]
        for _ in self.chans:
            h, w = (h + 1) // 2, (w + 1) // 2
        return (self.chans[-1], h, w)

    # -- reading a .model file
    @classmethod
    def from_model_dict(cls, d: dict, filename: str = "<model>") -> VPTConfig:
        """Read ``d["model"]["args"]["net"]["args"]`` and ``d["model"]["args"]["pi_head_opts"]``.

        Unknown keys are warned about (naming them and the file); values this port does not implement raise
        :class:`CheckpointError` naming the key, the value and the file.
        """
        try:
            args = d["model"]["args"]
            net = args["net"]["args"]
        except (KeyError, TypeError):
            raise CheckpointError(
                f"{filename}: not a VPT .model file: expected the policy kwargs at ['model']['args']['net']['args']"
            ) from None
        if not isinstance(net, dict):
            raise CheckpointError(f"{filename}: ['model']['args']['net']['args'] is a {type(net).__name__}, not a dict")
        head = args.get("pi_head_opts") or {}
        if not isinstance(head, dict):
            raise CheckpointError(f"{filename}: ['model']['args']['pi_head_opts'] is a {type(head).__name__}, not a dict")
        return _config_from_kwargs(net, head, filename)

    # -- config.json
    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, tuple):
                out[k] = list(v)
        return out

    @classmethod
    def from_json(cls, d: dict, filename: str = "config.json") -> VPTConfig:
        if not isinstance(d, dict):
            raise CheckpointError(f"{filename}: the VPT config is a {type(d).__name__}, not a dict")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise CheckpointError(f"{filename}: unknown VPT config keys {unknown}")
        kw = {}
        for k, v in d.items():
            if k in ("img_shape", "impala_chans", "img_stats_shape") and v is not None:
                v = tuple(int(x) for x in v)
            kw[k] = v
        cfg = cls(**kw)
        _check_config(cfg, filename)
        return cfg


# net kwargs MinecraftPolicy accepts that do not change the network (or only name its inputs)
_IGNORED_NET_KWARGS = {"single_output", "only_img_input", "input_shape", "active_reward_monitors", "diff_mlp_embedding"}
_NET_KWARGS = {
    "recurrence_type", "impala_width", "impala_chans", "obs_processing_width", "hidsize", "img_shape",
    "scale_input_img", "init_norm_kwargs", "impala_kwargs", "img_statistics", "first_conv_norm",
    "attention_mask_style", "attention_heads", "attention_memory_size", "use_pointwise_layer", "pointwise_ratio",
    "pointwise_use_activation", "n_recurrence_layers", "recurrence_is_residual", "timesteps", "use_pre_lstm_ln",
} | _IGNORED_NET_KWARGS
_NORM_KWARGS = {"batch_norm", "batch_norm_kwargs", "group_norm_groups", "layer_norm"}
_IMPALA_KWARGS = {"post_pool_groups", "pool"}
_HEAD_KWARGS = {"temperature"}


def _config_from_kwargs(net: dict, head: dict, filename: str, mask_styles=("clipped_causal",), min_maxlen: int = 1,
                        extra_net_kwargs=frozenset()) -> VPTConfig:
    """The kwargs of ``MinecraftPolicy`` -> :class:`VPTConfig`. The IDM (:mod:`.idm`) reuses it with its own
    mask style, no attention memory and its extra kwargs (``conv3d_params``)."""

    def unknown(keys, known, where):
        extra = sorted(set(keys) - known)
        if extra:
            warnings.warn(f"{filename}: ignoring unknown {where} keys {extra}", stacklevel=4)

    def refuse(key, value, why):
        raise CheckpointError(f"{filename}: unsupported value {key}={value!r}: {why}")

    unknown(net, _NET_KWARGS | set(extra_net_kwargs), "net kwargs")
    unknown(head, _HEAD_KWARGS, "pi_head_opts")

    rt = net.get("recurrence_type", "lstm")
    if rt != "transformer":
        refuse("recurrence_type", rt, "only the transformer policy (all released VPT models) is supported")
    style = net.get("attention_mask_style", "clipped_causal")
    if style not in mask_styles:
        refuse("attention_mask_style", style, f"only {' or '.join(mask_styles)} is supported here"
               + (" (other styles see future frames)" if mask_styles == ("clipped_causal",) else ""))
    if net.get("timesteps") is None:
        refuse("timesteps", None, "the transformer needs timesteps (128 in the released models)")
    if net.get("img_shape") is None:
        refuse("img_shape", None, "the image shape is needed to size the CNN (e.g. [128, 128, 3])")

    norm = net.get("init_norm_kwargs") or {}
    if not isinstance(norm, dict):
        refuse("init_norm_kwargs", norm, "expected a dict")
    unknown(norm, _NORM_KWARGS, "init_norm_kwargs")
    if norm.get("batch_norm", False):
        refuse("init_norm_kwargs.batch_norm", norm["batch_norm"], "BatchNorm is not supported (released models use GroupNorm)")
    gng = norm.get("group_norm_groups", None)
    if norm.get("layer_norm", False) and gng is None:
        refuse("init_norm_kwargs.layer_norm", True, "a LayerNorm before a conv (over the width axis) is not supported")
    dense_ln = gng is not None or bool(norm.get("layer_norm", False))

    impala = net.get("impala_kwargs") or {}
    if not isinstance(impala, dict):
        refuse("impala_kwargs", impala, "expected a dict")
    unknown(impala, _IMPALA_KWARGS, "impala_kwargs")
    if not impala.get("pool", True):
        refuse("impala_kwargs.pool", impala["pool"], "only down-stacks with max-pooling are supported")

    temperature = head.get("temperature", 1.0)
    try:
        cfg = VPTConfig(
            img_shape=tuple(int(x) for x in net["img_shape"]),
            impala_width=int(net.get("impala_width", 1)),
            impala_chans=tuple(int(c) for c in net.get("impala_chans", (16, 32, 32))),
            post_pool_groups=None if impala.get("post_pool_groups") is None else int(impala["post_pool_groups"]),
            conv_norm_groups=None if gng is None else int(gng),
            first_conv_norm=bool(net.get("first_conv_norm", False)),
            dense_layer_norm=dense_ln,
            hidsize=int(net.get("hidsize", 512)),
            use_pre_lstm_ln=bool(net.get("use_pre_lstm_ln", True)),
            n_recurrence_layers=int(net.get("n_recurrence_layers", 1)),
            attention_heads=int(net.get("attention_heads", 8)),
            attention_memory_size=int(net.get("attention_memory_size", 2048)),
            timesteps=int(net["timesteps"]),
            use_pointwise_layer=bool(net.get("use_pointwise_layer", True)),
            pointwise_ratio=int(net.get("pointwise_ratio", 4)),
            pointwise_use_activation=bool(net.get("pointwise_use_activation", False)),
            recurrence_is_residual=bool(net.get("recurrence_is_residual", True)),
            scale_input_img=bool(net.get("scale_input_img", True)),
            img_statistics=None if net.get("img_statistics") is None else str(net["img_statistics"]),
            img_stats_shape=None,
            temperature=float(temperature),
        )
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{filename}: malformed VPT kwargs ({type(e).__name__}: {e})") from None
    _check_config(cfg, filename, min_maxlen)
    return cfg


def _check_config(cfg: VPTConfig, filename: str, min_maxlen: int = 1) -> None:
    def bad(key, value, why):
        raise CheckpointError(f"{filename}: unsupported value {key}={value!r}: {why}")

    if len(cfg.img_shape) != 3 or min(cfg.img_shape) < 1:
        bad("img_shape", list(cfg.img_shape), "expected [height, width, channels]")
    if cfg.hidsize % cfg.attention_heads:
        bad("attention_heads", cfg.attention_heads, f"hidsize {cfg.hidsize} is not divisible by it")
    if cfg.maxlen < min_maxlen:
        bad("attention_memory_size", cfg.attention_memory_size,
            f"must exceed timesteps ({cfg.timesteps})" if min_maxlen else f"must be at least timesteps ({cfg.timesteps})")
    if cfg.temperature <= 0:
        bad("temperature", cfg.temperature, "must be positive")
    normed = list(cfg.chans) + ([cfg.img_shape[2]] if cfg.first_conv_norm else [])
    for g, where, chans in ((cfg.conv_norm_groups, "group_norm_groups", normed), (cfg.post_pool_groups, "post_pool_groups", cfg.chans)):
        if g is not None and (g < 1 or any(c % g for c in chans)):
            bad(where, g, f"channels {list(chans)} are not all divisible by it")


# --------------------------------------------------------------------------------------------- init


def _fan_in_conv(c_in, c_out, norm_groups, scale=1.0) -> dict:
    """``FanInInitReLULayer`` around a 3x3 conv: GroupNorm before it (when configured), else a zero bias."""
    p = {} if norm_groups is None else {"norm": nn.norm_spec(c_in)}
    layer = {"weight": nn.Param((3, 3, c_in, c_out), "fan_in_norm", scale)}
    if norm_groups is None:
        layer["bias"] = nn.Param((c_out,), "zeros")
    p["layer"] = layer
    return p


def _normed_linear(d_in, d_out, scale, bias=True) -> dict:
    """``NormedLinear``: each output unit's fan-in weights at L2 norm ``scale``, zero bias; ``[in, out]``."""
    layer = {"weight": nn.Param((d_in, d_out), "fan_in_norm", scale)}
    if bias:
        layer["bias"] = nn.Param((d_out,), "zeros")
    return layer


def _fan_in_dense(d_in, d_out, layer_norm, scale=1.0) -> dict:
    """``FanInInitReLULayer`` around a linear layer: a LayerNorm before it, or a (zero) bias without one."""
    p = {"norm": nn.norm_spec(d_in)} if layer_norm else {}
    p["layer"] = _normed_linear(d_in, d_out, scale, bias=not layer_norm)
    return p


def param_spec(cfg: VPTConfig) -> dict:
    """Every parameter of the policy as an :class:`jaxadapter.nn.Param` (shape and initialiser), at its torch
    key's path: ``{"net": ..., "pi_head": ..., "value_head": ...}``.

    Initialised the way OpenAI's constructors do: fan-in normalised weights with their ``init_scale``, zero
    biases, the relative-attention basis ``b_nd`` N(0, 0.2), the policy and value heads' linears at PyTorch's
    default, the value normaliser's buffers zero, the image statistics (when the model has them) 0 and 1.
    """
    chans = cfg.chans
    stacks = []
    c_in = cfg.img_shape[2]
    stack_scale = math.sqrt(len(chans))  # ImpalaCNN passes init_scale=sqrt(len(chans)) to each stack
    for i, c in enumerate(chans):
        first_norm = cfg.conv_norm_groups if (i > 0 or cfg.first_conv_norm) else None
        stack: dict[str, Any] = {"firstconv": _fan_in_conv(c_in, c, first_norm)}
        if cfg.post_pool_groups is not None:
            stack["n"] = nn.norm_spec(c)
        s = math.sqrt(stack_scale / math.sqrt(N_BLOCK_PER_STACK))
        stack["blocks"] = [
            {f"conv{j}": _fan_in_conv(c, c, cfg.conv_norm_groups, s) for j in range(2)} for _ in range(N_BLOCK_PER_STACK)
        ]
        stacks.append(stack)
        c_in = c
    cnn = {"stacks": stacks, "dense": _fan_in_dense(math.prod(cfg.cnn_out_shape), CNN_OUTSIZE, cfg.dense_layer_norm, 1.4)}
    net: dict[str, Any] = {}
    if cfg.img_statistics is not None:
        shape = cfg.img_stats_shape or tuple(cfg.img_shape)
        net["img_preprocess"] = {"img_mean": nn.Param(shape, "zeros"), "img_std": nn.Param(shape, "ones")}
    net["img_process"] = {"cnn": cnn, "linear": _fan_in_dense(CNN_OUTSIZE, cfg.hidsize, cfg.dense_layer_norm)}
    if cfg.use_pre_lstm_ln:
        net["pre_lstm_ln"] = nn.norm_spec(cfg.hidsize)

    d, n_layers = cfg.hidsize, cfg.n_recurrence_layers
    blocks = []
    block_scale = n_layers**-0.5 if cfg.recurrence_is_residual else 1.0
    for _ in range(n_layers):
        s = block_scale * (2**-0.5 if (cfg.use_pointwise_layer and cfg.recurrence_is_residual) else 1.0)
        b: dict[str, Any] = {}
        if cfg.use_pointwise_layer:
            b["mlp0"] = _fan_in_dense(d, d * cfg.pointwise_ratio, True, 1.0)
            b["mlp1"] = _fan_in_dense(d * cfg.pointwise_ratio, d, False, s)
        b["pre_r_ln"] = nn.norm_spec(d)
        sq = math.sqrt(s)  # AttentionLayerBase: s = sqrt(scale)
        b["r"] = {
            "orc_block": {
                "q_layer": _normed_linear(d, d, 0.1),
                "k_layer": _normed_linear(d, d, 0.2, bias=False),
                "v_layer": _normed_linear(d, d, 1.0 * sq, bias=False),
                "proj_layer": _normed_linear(d, d, 1.0 * sq),
                "r_layer": _normed_linear(d, N_BASIS * cfg.attention_heads, 0.1),
                "b_nd": nn.Param((N_BASIS, cfg.maxlen), "normal", 0.2),
            }
        }
        blocks.append(b)
    net["recurrent_layer"] = {"blocks": blocks}
    net["lastlayer"] = _fan_in_dense(d, d, cfg.dense_layer_norm)
    net["final_ln"] = nn.norm_spec(d)

    return {
        "net": net,
        "pi_head": {
            "buttons": {"linear_layer": nn.dense_spec(d, N_BUTTON_CLASSES)},
            "camera": {"linear_layer": nn.dense_spec(d, N_CAMERA_CLASSES)},
        },
        "value_head": {
            "linear": nn.dense_spec(d, 1),
            "normalizer": {
                "running_mean": nn.Param((1,), "zeros"),
                "running_mean_sq": nn.Param((1,), "zeros"),
                "debiasing_term": nn.Param((1,), "zeros"),  # torch: shape (); kept 1-d so files round-trip
            },
        },
    }


def init(key: jax.Array, cfg: VPTConfig) -> dict:
    """Random parameters from :func:`param_spec`, float32 (:func:`jaxadapter.nn.init`)."""
    return nn.init(key, param_spec(cfg))


def abstract(cfg: VPTConfig) -> dict:
    """:func:`init`'s tree as ``jax.ShapeDtypeStruct`` leaves (no memory, no work)."""
    return nn.abstract(param_spec(cfg))


def param_shapes(cfg: VPTConfig) -> dict[str, tuple[int, ...]]:
    """Flat ``{path: shape}`` of :func:`param_spec`: the converter's target table."""
    return nn.shapes(param_spec(cfg))


# -------------------------------------------------------------------------------------------- state


def initial_state(cfg: VPTConfig, batch: int) -> dict:
    """A fresh transformer state: empty (invalid) key/value caches of ``maxlen`` frames per block.

    ``{"valid": bool [B, maxlen], "blocks": [{"k": [B, maxlen, D], "v": [B, maxlen, D]}, ...]}``.
    """
    z = jnp.zeros((batch, cfg.maxlen, cfg.hidsize), jnp.float32)
    return {
        "valid": jnp.zeros((batch, cfg.maxlen), jnp.bool_),
        "blocks": [{"k": z, "v": z} for _ in range(cfg.n_recurrence_layers)],
    }


# ------------------------------------------------------------------------------------------ forward


def with_precision(params: dict, precision: str) -> dict:
    """The parameter tree to compute in ``precision``: for ``"bf16"`` the dense and conv weights of the policy
    network (``net/.../weight`` matrices and kernels) become bfloat16, so every product of the CNN and the
    transformer runs on bfloat16 operands with float32 accumulation (:mod:`jaxadapter.nn`). Norms, biases,
    the image statistics, the relative-position basis ``b_nd`` and the action and value heads stay float32.
    ``"fp32"``: unchanged."""
    dtype = nn.compute_dtype(precision)
    if dtype == jnp.float32:
        return params
    flat = flatten(params)
    low = {k for k, v in flat.items() if k.startswith("net/") and k.endswith("layer/weight") and np.ndim(v) >= 2}
    return unflatten({k: (jnp.asarray(v, dtype) if k in low else v) for k, v in flat.items()})


def _width_fold(c_in: int, c_out: int, width: int) -> int:
    # XLA:CPU's convolution is slow when the input has very few channels (the RGB input): folding pairs of
    # pixels into channels makes a 3->16 conv ~4x faster; from 64 output channels on it no longer pays.
    return 2 if c_in < 8 and c_out < 64 and width % 2 == 0 else 1


def _folded_weight(w_hwio: jax.Array, f: int) -> jax.Array:
    """3x3 HWIO weight -> the block-Toeplitz weight of the same conv on ``f`` pixels folded into channels.

    Input block ``J + kb - 1`` phase ``a`` meets output block ``J`` phase ``p`` at kernel column
    ``dw = f (kb - 1) + a - p + 1`` (zero when outside 0..2). Returns ``[3, 3, f*C, f*Co]``.
    """
    kh, kw, c, co = w_hwio.shape
    kb, a, p = np.meshgrid(np.arange(3), np.arange(f), np.arange(f), indexing="ij")
    dw = f * (kb - 1) + a - p + 1
    inside_kap = (dw >= 0) & (dw < kw)
    w = w_hwio[:, np.clip(dw, 0, kw - 1)]  # [3, kb, a, p, C, Co]
    w = jnp.where(inside_kap[None, :, :, :, None, None], w, 0.0).transpose(0, 1, 2, 4, 3, 5)  # [3, kb, a, C, p, Co]
    return w.reshape(kh, 3, f * c, f * co)


def conv3x3(layer: dict, x_nhwc: jax.Array) -> jax.Array:
    """3x3 conv, stride 1, padding 1 (``nn.Conv2d(..., 3, padding=1)``), NHWC / HWIO."""
    n, h, w, c = x_nhwc.shape
    co = layer["weight"].shape[-1]
    f = _width_fold(c, co, w)
    if f == 1:
        return nn.conv2d(layer, x_nhwc, padding=1)
    folded = {"weight": _folded_weight(layer["weight"], f)}
    if "bias" in layer:
        folded["bias"] = jnp.tile(layer["bias"], f)
    return nn.conv2d(folded, x_nhwc.reshape(n, h, w // f, f * c), padding=1).reshape(n, h, w, co)


def _fan_in_conv_apply(p, x_nhwc, groups):
    if "norm" in p:
        x_nhwc = nn.group_norm(p["norm"], x_nhwc, groups)
    return jax.nn.relu(conv3x3(p["layer"], x_nhwc))


def _fan_in_dense_apply(p, x, activation=True):
    if "norm" in p:
        x = nn.layer_norm(p["norm"], x)
    x = nn.dense(p["layer"], x)
    return jax.nn.relu(x) if activation else x


def preprocess(params: dict, cfg: VPTConfig, frames_nhwc: jax.Array) -> jax.Array:
    """``ImgPreprocessing``: uint8 (or float) ``[..., H, W, C]`` -> float32, mean/std- or /255-scaled."""
    x = frames_nhwc.astype(jnp.float32)
    if cfg.img_statistics is not None:
        pre = params["net"]["img_preprocess"]
        return (x - pre["img_mean"]) / pre["img_std"]
    return x / 255.0 if cfg.scale_input_img else x


def _pool_axis(x, axis):
    # out[i] = max(x[2i-1], x[2i], x[2i+1]) with x[-1] = -inf, for an even length along ``axis``
    n = x.shape[axis]
    pairs = x.reshape(x.shape[:axis] + (n // 2, 2) + x.shape[axis + 1 :])
    even = jax.lax.index_in_dim(pairs, 0, axis + 1, keepdims=False)
    odd = jax.lax.index_in_dim(pairs, 1, axis + 1, keepdims=False)
    pad = [(0, 0)] * odd.ndim
    pad[axis] = (1, 0)
    odd_before = jax.lax.slice_in_dim(jnp.pad(odd, pad, constant_values=-jnp.inf), 0, n // 2, axis=axis)
    return jnp.maximum(jnp.maximum(even, odd), odd_before)


def max_pool_3_2_1(x_nhwc: jax.Array) -> jax.Array:
    """``F.max_pool2d(x, 3, stride=2, padding=1)`` on NHWC.

    For even sizes it is two element-wise passes over strided views, which XLA fuses (about twice as fast
    on CPU as ``reduce_window``); odd sizes fall back to :func:`jaxadapter.nn.max_pool`.
    """
    if x_nhwc.shape[1] % 2 or x_nhwc.shape[2] % 2:
        return nn.max_pool(x_nhwc, 3, 2, 1)
    return _pool_axis(_pool_axis(x_nhwc, 1), 2)


def impala_cnn(cnn: dict, cfg: VPTConfig, x_nhwc: jax.Array) -> jax.Array:
    """``ImpalaCNN`` on preprocessed frames: ``[N, H, W, C]`` float -> ``[N, 256]``."""
    for stack in cnn["stacks"]:
        x_nhwc = _fan_in_conv_apply(stack["firstconv"], x_nhwc, cfg.conv_norm_groups)
        x_nhwc = max_pool_3_2_1(x_nhwc)
        if "n" in stack:
            x_nhwc = nn.group_norm(stack["n"], x_nhwc, cfg.post_pool_groups)
        for block in stack["blocks"]:
            y = _fan_in_conv_apply(block["conv0"], x_nhwc, cfg.conv_norm_groups)
            x_nhwc = x_nhwc + _fan_in_conv_apply(block["conv1"], y, cfg.conv_norm_groups)
    n = x_nhwc.shape[0]
    x_nchw_flat = x_nhwc.transpose(0, 3, 1, 2).reshape(n, -1)  # PyTorch flattens C, H, W
    return _fan_in_dense_apply(cnn["dense"], x_nchw_flat)


def encode_images(params: dict, cfg: VPTConfig, frames_nhwc: jax.Array,
                  microbatch: int | None = CNN_MICROBATCH) -> jax.Array:
    """Preprocessing, ImpalaCNN and ``img_process.linear``: ``[N, H, W, C]`` -> ``[N, hidsize]``.

    Runs the CNN ``microbatch`` frames at a time (``lax.map``) so its activations stay small and in cache;
    ``None``: all at once, as a gradient wants (XLA:CPU differentiates a ``lax.map`` over the CNN about 10x
    slower than the same CNN on the whole batch: ``benchmarks/bench_pretrain.py``).
    """
    proc = params["net"]["img_process"]

    def one(x_nhwc):
        return _fan_in_dense_apply(proc["linear"], impala_cnn(proc["cnn"], cfg, preprocess(params, cfg, x_nhwc)))

    n = frames_nhwc.shape[0]
    if microbatch is None or n <= microbatch:
        return one(frames_nhwc)
    pad = (-n) % microbatch
    x = frames_nhwc
    if pad:
        x = jnp.concatenate([x, jnp.broadcast_to(x[-1:], (pad, *x.shape[1:]))], axis=0)
    y = jax.lax.map(one, x.reshape(-1, microbatch, *x.shape[1:]))
    return y.reshape(-1, y.shape[-1])[:n]


def _relative_bias(b_nd: jax.Array, t: int, maxlen: int) -> jax.Array:
    """``util.bandify``: ``D[n, r, j] = b_nd[n, maxlen + r - j]`` for query r, key column j (``[n, t, maxlen + t]``).

    Entries outside the band ``0 <= maxlen + r - j < maxlen`` are zero (and masked anyway).
    """
    d_tj = maxlen + jnp.arange(t)[:, None] - jnp.arange(maxlen + t)[None, :]
    inside = (d_tj >= 0) & (d_tj < b_nd.shape[1])
    return jnp.where(inside[None], b_nd[:, jnp.clip(d_tj, 0, b_nd.shape[1] - 1)], 0.0)


def _attention_block(p: dict, cfg: VPTConfig, x_btd, allowed_btj, k_cache, v_cache, n_valid):
    """``MaskedAttention`` + ``SelfAttentionLayer`` (norm none): returns ``x + proj(attn(x))`` and the new cache."""
    o = p["r"]["orc_block"]
    b, t, d = x_btd.shape
    m, h = cfg.maxlen, cfg.attention_heads
    q_btd = nn.dense(o["q_layer"], x_btd)
    k_btd = nn.dense(o["k_layer"], x_btd)
    v_btd = nn.dense(o["v_layer"], x_btd)
    k_bjd = jnp.concatenate([k_cache, k_btd], axis=1)  # j: maxlen cached frames, then this chunk
    v_bjd = jnp.concatenate([v_cache, v_btd], axis=1)
    r_bthn = nn.dense(o["r_layer"], x_btd).reshape(b, t, h, N_BASIS)
    bias_bhtj = jnp.einsum("bthn,ntj->bhtj", r_bthn, _relative_bias(o["b_nd"], t, m))
    a_bhtd = nn.attention(
        nn.split_heads(q_btd, h),
        nn.split_heads(k_bjd, h),
        nn.split_heads(v_bjd, h),
        scale=1.0 / cfg.head_dim,  # muP factor (use_muP_factor=True)
        mask_bhts=allowed_btj[:, None],
        bias_bhts=bias_bhtj,
        dtype=nn.weight_dtype(o["q_layer"]["weight"]),  # bf16 q k^T and a v when the weights are bf16
    )
    out_btd = x_btd + nn.dense(o["proj_layer"], nn.merge_heads(a_bhtd))
    new_k = jax.lax.dynamic_slice_in_dim(k_bjd, n_valid, m, axis=1)
    new_v = jax.lax.dynamic_slice_in_dim(v_bjd, n_valid, m, axis=1)
    return out_btd, new_k, new_v


def attention_masks(cfg: VPTConfig, first_bt, valid_bm, n_valid):
    """Which key columns each query may see, and the cache's ``valid`` flags after ``n_valid`` frames.

    Key columns ``j`` are the ``maxlen`` cached frames followed by the chunk's ``t`` frames. Segments:
    ``seg[r]`` counts the ``first`` flags up to frame r; a query sees a chunk frame of its own segment, and a
    cached frame only while no ``first`` has come in this chunk (cached frames are segment 0 when valid, -1
    when not). The clipped-causal band limits time differences to ``0 .. maxlen-1``.
    Returns ``allowed_btj`` bool ``[B, t, maxlen + t]`` and ``new_valid_bm`` bool ``[B, maxlen]``.
    """
    t, m = first_bt.shape[1], cfg.maxlen
    seg_bt = jnp.cumsum(first_bt.astype(jnp.int32), axis=1)
    key_seg_bj = jnp.concatenate([jnp.where(valid_bm, 0, -1), seg_bt], axis=1)
    d_tj = m + jnp.arange(t)[:, None] - jnp.arange(m + t)[None, :]
    band_tj = (d_tj >= 0) & (d_tj < m)
    allowed_btj = band_tj[None] & (key_seg_bj[:, None, :] == seg_bt[:, :, None])
    seg_last_b1 = jax.lax.dynamic_slice_in_dim(seg_bt, n_valid - 1, 1, axis=1)
    new_valid_bm = jax.lax.dynamic_slice_in_dim(key_seg_bj, n_valid, m, axis=1) == seg_last_b1
    return allowed_btj, new_valid_bm


def recurrent_block(p: dict, cfg: VPTConfig, x_btd, allowed_btj, cache: dict, n_valid):
    """``ResidualRecurrentBlock``: pre-LN, masked attention (residual around the *normalised* input: the
    block's own residual is dropped for transformers, "Transformer already residual"), then the residual
    pointwise MLP. ``cache`` is ``{"k", "v": [B, maxlen, D]}``; returns ``(x_btd, new_cache)``.
    """
    x_btd = nn.layer_norm(p["pre_r_ln"], x_btd)
    x_btd, k, v = _attention_block(p, cfg, x_btd, allowed_btj, cache["k"], cache["v"], n_valid)
    if "mlp0" in p:
        y = nn.dense(p["mlp1"]["layer"], _fan_in_dense_apply(p["mlp0"], x_btd))
        if cfg.pointwise_use_activation:
            y = jax.nn.relu(y)
        x_btd = x_btd + y if cfg.recurrence_is_residual else y
    return x_btd, {"k": k, "v": v}


def transformer(params: dict, cfg: VPTConfig, x_btd, first_bt, state, n_valid=None):
    """Pre-LN, ``ResidualRecurrentBlocks``, ReLU, ``lastlayer``, ``final_ln``: ``[B, T, D]`` -> ``[B, T, D]``.

    ``n_valid`` (default T) is how many leading frames are real; the cache after the call holds the frames up
    to it, so a chunk padded at the end leaves the same state as the unpadded chunk.
    """
    net = params["net"]
    t = x_btd.shape[1]
    n_valid = t if n_valid is None else n_valid
    if "pre_lstm_ln" in net:
        x_btd = nn.layer_norm(net["pre_lstm_ln"], x_btd)
    allowed_btj, new_valid = attention_masks(cfg, first_bt, state["valid"], n_valid)
    new_blocks = []
    for p, cache in zip(net["recurrent_layer"]["blocks"], state["blocks"]):
        x_btd, cache = recurrent_block(p, cfg, x_btd, allowed_btj, cache, n_valid)
        new_blocks.append(cache)
    x_btd = jax.nn.relu(x_btd)
    x_btd = _fan_in_dense_apply(net["lastlayer"], x_btd)
    x_btd = nn.layer_norm(net["final_ln"], x_btd)
    return x_btd, {"valid": new_valid, "blocks": new_blocks}


def forward_chunk(params: dict, cfg: VPTConfig, frames_bthwc, first_bt, state, n_valid=None,
                  microbatch: int | None = CNN_MICROBATCH):
    """One chunk, unjitted: uint8 ``[B, T, H, W, C]``, bool ``[B, T]`` -> (latent ``[B, T, D]``, state);
    ``microbatch``: :func:`encode_images`'."""
    b, t = frames_bthwc.shape[:2]
    x_nd = encode_images(params, cfg, frames_bthwc.reshape(b * t, *frames_bthwc.shape[2:]), microbatch)
    return transformer(params, cfg, x_nd.reshape(b, t, -1), first_bt, state, n_valid)


def _cpu_compiler_options() -> dict | None:
    """XLA:CPU options for the chunk function (None on other backends).

    By default XLA:CPU hands each convolution on its own to YNNPACK, which runs it on one thread; XLA's
    Eigen convolution uses every core (the 64-channel 3x3 convs: ~2x on 2 cores). Reductions (the GroupNorm
    statistics) and dots stay with YNNPACK: XLA's own reduction is less accurate (3.6e-4 vs the torch
    reference instead of 1e-5 over the CNN).
    """
    if jax.default_backend() != "cpu":
        return None
    return {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT,LIBRARY_FUSION_TYPE_REDUCE"}


@functools.cache
def _forward_chunk_jit():
    """The jitted chunk function, made on first use: asking for the backend at import would start it before
    ``jax.distributed.initialize`` could (:mod:`jaxadapter.distributed`)."""
    return jax.jit(forward_chunk, static_argnums=(1,), compiler_options=_cpu_compiler_options())


def _bucket(t: int, cap: int) -> int:
    """Chunk length to pad ``t`` frames to: the next power of two, at most ``cap`` (bounds recompiles)."""
    return min(cap, 1 << max(t - 1, 0).bit_length())


def forward(params: dict, cfg: VPTConfig, frames_bthwc_uint8, first_bt, state, max_chunk: int = DEFAULT_CHUNK,
            pad_to: int | None = None):
    """The policy network from frames to the latent after ``final_ln``, carrying the transformer state.

    ``frames_bthwc_uint8``: uint8 ``[B, T, H, W, C]`` at ``cfg.img_shape`` (numpy or jax); ``first_bt``: bool
    ``[B, T]`` (True where an episode starts); ``state``: from :func:`initial_state` or a previous call.
    Returns ``(latent_btd [B, T, hidsize], new_state)``. Any T: the frames go through the jitted chunk
    function ``max_chunk`` at a time (only that piece is moved to the device), each piece padded to a power
    of two so few shapes are ever compiled. ``pad_to``: a caller that feeds ``pad_to`` frames a call (an
    extractor, whose episodes end in pieces of every length) has its shorter calls padded to the shape of a
    full one, so one shape is compiled, and gets the latent padded, ``[B, T', hidsize]`` with the T real
    frames first (the padding never reaches the state).
    """
    xp = jnp if isinstance(frames_bthwc_uint8, jax.Array) else np
    frames = xp.asarray(frames_bthwc_uint8)
    first = np.asarray(first_bt, bool) if xp is np else jnp.asarray(first_bt, jnp.bool_)
    b, t = frames.shape[:2]
    if tuple(frames.shape[2:]) != tuple(cfg.img_shape):
        raise ValueError(f"VPT frames must be [B, T, {', '.join(map(str, cfg.img_shape))}], got {tuple(frames.shape)}")
    if tuple(first.shape) != (b, t):
        raise ValueError(f"first flags must be [B, T] = {(b, t)}, got {tuple(first.shape)}")
    outs = []
    for start in range(0, t, max_chunk):
        n = min(max_chunk, t - start)
        size = _bucket(max(n, pad_to or 0), max_chunk)
        f, fl = frames[:, start : start + n], first[:, start : start + n]
        if size > n:  # pad at the end with copies of the last frame (causal: earlier outputs unaffected)
            f = xp.concatenate([f, xp.broadcast_to(f[:, -1:], (b, size - n, *f.shape[2:]))], axis=1)
            fl = xp.concatenate([fl, xp.zeros((b, size - n), bool)], axis=1)
        latent, state = _forward_chunk_jit()(params, cfg, jnp.asarray(f), jnp.asarray(fl), state, jnp.int32(n))
        outs.append(latent if pad_to else latent[:, :n])
    if not outs:
        return jnp.zeros((b, 0, cfg.hidsize), jnp.float32), state
    return (outs[0] if len(outs) == 1 else jnp.concatenate(outs, axis=1)), state


# -------------------------------------------------------------------------------------------- heads


def _heads(params: dict, cfg: VPTConfig, latent_btd):
    out = {}
    for name in ("buttons", "camera"):
        logits = nn.dense(params["pi_head"][name]["linear_layer"], latent_btd) / cfg.temperature
        out[name] = jax.nn.log_softmax(logits, axis=-1)
    return out


_heads_jit = jax.jit(_heads, static_argnums=(1,))


def heads(params: dict, cfg: VPTConfig, latent_btd) -> dict:
    """``pi_head``: log-probabilities at the model's temperature, ``{"buttons": [B, T, 8641], "camera": [B, T, 121]}``.

    (The original keeps a singleton action axis, ``[B, T, 1, n]``; it is dropped here.)
    """
    return _heads_jit(params, cfg, latent_btd)


def _value(params: dict, cfg: VPTConfig, latent_btd):
    vh = params["value_head"]
    v_bt = nn.dense(vh["linear"], latent_btd)[..., 0]
    nz = vh["normalizer"]
    eps = 1e-5  # NormalizeEwma.epsilon
    mean = nz["running_mean"][0] / jnp.maximum(nz["debiasing_term"][0], eps)
    mean_sq = nz["running_mean_sq"][0] / jnp.maximum(nz["debiasing_term"][0], eps)
    var = jnp.maximum(mean_sq - jnp.square(mean), 1e-2)
    return v_bt * jnp.sqrt(var) + mean


_value_jit = jax.jit(_value, static_argnums=(1,))


def value(params: dict, cfg: VPTConfig, latent_btd) -> jax.Array:
    """The value prediction de-normalised by the EWMA statistics (``policy.v``): ``[B, T]``."""
    return _value_jit(params, cfg, latent_btd)


# ---------------------------------------------------------------------------------------- converter

_DENSE_T = lambda a: np.ascontiguousarray(a.T)  # noqa: E731  torch [out, in] -> [in, out]
_CONV_T = lambda a: np.ascontiguousarray(a.transpose(2, 3, 1, 0))  # noqa: E731  OIHW -> HWIO
_SAME = lambda a: a  # noqa: E731
_TO_1D = lambda a: a.reshape(1)  # noqa: E731  a torch scalar () -> (1,) (0-d arrays do not survive every writer)

_CONV = r"net\.img_process\.cnn\.stacks\.\d+\.(firstconv|blocks\.\d+\.conv[01])"
# torch key (regex) -> transform; the JAX path is the key with '.' -> '/'
KEY_TABLE: list[tuple[str, Any]] = [
    (r"net\.img_preprocess\.img_(mean|std)", _SAME),
    (_CONV + r"\.layer\.weight", _CONV_T),
    (_CONV + r"\.layer\.bias", _SAME),
    (_CONV + r"\.norm\.(weight|bias)", _SAME),
    (r"net\.img_process\.cnn\.stacks\.\d+\.n\.(weight|bias)", _SAME),
    (r"net\.img_process\.(cnn\.dense|linear)\.layer\.weight", _DENSE_T),
    (r"net\.img_process\.(cnn\.dense|linear)\.layer\.bias", _SAME),
    (r"net\.img_process\.(cnn\.dense|linear)\.norm\.(weight|bias)", _SAME),
    (r"net\.pre_lstm_ln\.(weight|bias)", _SAME),
    (r"net\.recurrent_layer\.blocks\.\d+\.(pre_r_ln|mlp0\.norm)\.(weight|bias)", _SAME),
    (r"net\.recurrent_layer\.blocks\.\d+\.mlp[01]\.layer\.weight", _DENSE_T),
    (r"net\.recurrent_layer\.blocks\.\d+\.mlp[01]\.layer\.bias", _SAME),
    (r"net\.recurrent_layer\.blocks\.\d+\.r\.orc_block\.(q|k|v|proj|r)_layer\.weight", _DENSE_T),
    (r"net\.recurrent_layer\.blocks\.\d+\.r\.orc_block\.(q|k|v|proj|r)_layer\.bias", _SAME),
    (r"net\.recurrent_layer\.blocks\.\d+\.r\.orc_block\.b_nd", _SAME),
    (r"net\.lastlayer\.layer\.weight", _DENSE_T),
    (r"net\.lastlayer\.layer\.bias", _SAME),
    (r"net\.(lastlayer\.norm|final_ln)\.(weight|bias)", _SAME),
    (r"pi_head\.(buttons|camera)\.linear_layer\.weight", _DENSE_T),
    (r"pi_head\.(buttons|camera)\.linear_layer\.bias", _SAME),
    (r"value_head\.linear\.weight", _DENSE_T),
    (r"value_head\.linear\.bias", _SAME),
    (r"value_head\.normalizer\.(running_mean|running_mean_sq)", _SAME),
    (r"value_head\.normalizer\.debiasing_term", _TO_1D),
]
_KEY_TABLE_RE = [(re.compile(p + r"$"), f) for p, f in KEY_TABLE]
# Keys dropped on purpose. The released policies have none: every tensor of MinecraftAgentPolicy is used.
IGNORED_KEYS: tuple[str, ...] = ()


def _rule(key: str):
    for pattern, transform in _KEY_TABLE_RE:
        if pattern.match(key):
            return key.replace(".", "/"), transform
    return None


def convert_checkpoint(model_path, weights_path) -> tuple[dict, dict, dict]:
    """Read a released VPT ``.model`` + ``.weights`` pair without running any code from them.

    Returns ``(config_json, params, summary)``: the :class:`VPTConfig` as JSON, the parameter tree (numpy,
    JAX layouts, paths = torch keys with ``/``) and what was converted.
    """
    model_path, weights_path = Path(model_path), Path(weights_path)
    cfg = VPTConfig.from_model_dict(read_model_pickle(model_path), str(model_path))
    sd = read_torch_state_dict(weights_path)
    if cfg.img_statistics is not None:
        mean = sd.get("net.img_preprocess.img_mean")
        if mean is None:
            raise CheckpointError(
                f"{weights_path}: missing tensor net.img_preprocess.img_mean "
                f"({model_path} names img_statistics {cfg.img_statistics!r})"
            )
        try:
            np.broadcast_shapes(mean.shape, cfg.img_shape)
        except ValueError:
            raise CheckpointError(
                f"{weights_path}: tensor net.img_preprocess.img_mean has shape {tuple(mean.shape)}, which does not "
                f"broadcast to the image shape {tuple(cfg.img_shape)}"
            ) from None
        cfg = dataclasses.replace(cfg, img_stats_shape=tuple(int(x) for x in mean.shape))
    flat, summary = assign_strict(sd, param_shapes(cfg), _rule, lambda k: k in IGNORED_KEYS, str(weights_path))
    summary = {**summary, "model_file": str(model_path), "weights_file": str(weights_path)}
    return cfg.to_json(), unflatten(flat), summary


# ----------------------------------------------------------------------------------------- backbone


def demo_config() -> VPTConfig:
    """A small VPT-shaped network (same key structure as the released ones) for demos and tests: 64x64 input
    (a quarter of the released CNN's pixels, so the demo extracts its features fast) and 192-d latents, the
    width of :func:`jaxadapter.backbones.siglip.demo_config`'s embedding, so that the demo's adapters over
    either backbone have the same shapes and share their compiled train steps."""
    return VPTConfig(
        img_shape=(64, 64, 3),
        impala_width=1,
        impala_chans=(16, 32, 32),
        post_pool_groups=1,
        conv_norm_groups=1,
        first_conv_norm=False,
        dense_layer_norm=True,
        hidsize=192,
        use_pre_lstm_ln=False,
        n_recurrence_layers=2,
        attention_heads=4,
        attention_memory_size=64,
        timesteps=32,
        pointwise_ratio=4,
        temperature=1.0,
    )


def _resize(frames_thwc: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    import cv2

    h, w = size_hw
    if frames_thwc.shape[1:3] == (h, w):
        return frames_thwc
    if len(frames_thwc) == 0:
        return np.zeros((0, h, w, frames_thwc.shape[3]), frames_thwc.dtype)
    # VPT's agent.py: "do not resize with any function than INTER_LINEAR"
    return np.stack([cv2.resize(f, (w, h), interpolation=cv2.INTER_LINEAR) for f in frames_thwc])


class VPTStream:
    """One episode encoded chunk after chunk; ``encode`` carries the transformer state between calls."""

    def __init__(self, backbone: VPTBackbone, pad_to: int | None = None):
        self._bb = backbone
        self.state = initial_state(backbone.config, 1)
        self.pad_to = pad_to

    def latents(self, frames) -> jax.Array:
        """uint8 ``[t, H, W, 3]`` -> latent ``[1, t, D]`` (jax), continuing the episode; with ``pad_to``
        (:func:`forward`) ``[1, t', D]``, padded to a full call's shape, the t frames first."""
        frames = self._bb._prepare(frames)
        first = np.zeros((1, frames.shape[0]), bool)
        latent, self.state = forward(self._bb.params, self._bb.config, frames[None], first, self.state, self._bb.chunk,
                                     self.pad_to)
        return latent

    def encode(self, frames) -> np.ndarray:
        """uint8 ``[t, H, W, 3]`` -> float32 ``[t, D]``."""
        return np.asarray(self.latents(frames)[0])[: len(frames)]


class VPTBackbone:
    """A frozen VPT policy as a backbone: frames in, the ``final_ln`` latent per frame out (causal)."""

    kind = "vpt"

    def __init__(self, config: VPTConfig, params: dict, source: dict | None = None, path: str | None = None,
                 chunk: int = DEFAULT_CHUNK, precision: str = "fp32"):
        self.config = config
        self.precision = precision
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
        self.source = dict(source or {})
        self.path = path
        self.chunk = int(chunk)
        self.feature_dim = config.hidsize
        self.input_size = (config.img_shape[0], config.img_shape[1])
        flat = {k: np.asarray(v) for k, v in flatten(params).items()}
        self.identity = params_digest(flat, config.to_json())  # of the float32 weights, whatever the precision
        self.num_params = nn.count_params(params)
        self.params = with_precision(params, precision)  # bf16: the weights are cast once, here

    @classmethod
    def from_converted(cls, config: dict, params: dict, source: dict | None = None, path: str = "<memory>",
                       precision: str = "fp32") -> VPTBackbone:
        """Build from a converted folder's ``config.json`` ``config`` entry and its parameter tree."""
        cfg = VPTConfig.from_json(config, f"{path}/config.json")
        check_tree_shapes(param_shapes(cfg), params, f"{path}/params.safetensors", "this VPT configuration")
        return cls(cfg, params, source=source, path=path, precision=precision)

    @classmethod
    def random(cls, cfg: VPTConfig | None = None, seed: int = 0, precision: str = "fp32") -> VPTBackbone:
        """Random weights (for demos): ``demo_config()`` unless told otherwise."""
        cfg = cfg or demo_config()
        return cls(cfg, init(jax.random.key(seed), cfg), source={"random": seed}, precision=precision)

    def _prepare(self, frames) -> np.ndarray:
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"VPT frames must be uint8 [T, H, W, 3], got shape {frames.shape}")
        if frames.dtype != np.uint8:
            raise ValueError(f"VPT frames must be uint8, got {frames.dtype}")
        return _resize(frames, self.input_size)

    def stream(self, pad_to: int | None = None) -> VPTStream:
        """A causal stream over one episode; ``pad_to``: calls of at most that many frames, all compiled at the
        shape of a full one (:func:`forward`)."""
        return VPTStream(self, pad_to)

    def encode(self, frames) -> np.ndarray:
        """uint8 ``[T, H, W, 3]`` -> float32 ``[T, hidsize]``, causally from a fresh state."""
        return self.stream().encode(frames)

    def action_log_probs(self, frames) -> dict[str, np.ndarray]:
        """The policy head on ``encode``'s latents: ``{"buttons": [T, 8641], "camera": [T, 121]}`` log-probs
        at the model's temperature, as the original ``pi_head`` gives them (causal, from a fresh state)."""
        stream, out = self.stream(), {"buttons": [], "camera": []}
        for s in range(0, max(len(frames), 1), self.chunk):
            for k, v in heads(self.params, self.config, stream.latents(frames[s : s + self.chunk])).items():
                out[k].append(np.asarray(v[0]))
        return {k: np.concatenate(v) for k, v in out.items()}

    def values(self, frames) -> np.ndarray:
        """The value head (de-normalised, as ``policy.v``): ``[T]``."""
        stream = self.stream()
        return np.concatenate(
            [np.asarray(value(self.params, self.config, stream.latents(frames[s : s + self.chunk]))[0])
             for s in range(0, max(len(frames), 1), self.chunk)]
        )


__all__ = [
    "VPTConfig",
    "param_spec",
    "init",
    "abstract",
    "param_shapes",
    "initial_state",
    "forward",
    "forward_chunk",
    "with_precision",
    "encode_images",
    "attention_masks",
    "recurrent_block",
    "heads",
    "value",
    "convert_checkpoint",
    "demo_config",
    "VPTBackbone",
    "KEY_TABLE",
    "IGNORED_KEYS",
]
