"""OpenAI's VPT inverse dynamics model (IDM; Baker et al. 2022) in pure JAX: which keys and mouse moves made a video.

The math follows OpenAI's ``Video-Pre-Training`` (``inverse_dynamics_model.py`` ``IDMAgent``, ``lib/policy.py``
``InverseActionPolicy`` / ``InverseActionNet``, ``lib/action_mapping.py`` ``IDMActionMapping``, ``lib/actions.py``
``ActionTransformer``), with the pieces it shares with the VPT policy taken from :mod:`.vpt`:

* ``ImgPreprocessing`` (frames / 255), then ``conv3d_layer``: a ``FanInInitReLULayer`` around ``nn.Conv3d``
  (no norm, a bias, ReLU) over (time, height, width) of each batch element -- the released ``4x_idm`` has a
  (5, 1, 1) kernel with padding (2, 0, 0): every pixel's 128 channels see frames t-2 .. t+2, zero beyond
  the window's ends;
* the ImpalaCNN and ``img_process.linear`` of :mod:`.vpt` on those 128-channel frames (``first_conv_norm`` is
  forced on: ``InverseActionNet`` normalises the whole CNN when it has a 3-D conv in front);
* the residual transformer blocks with ``attention_mask_style="none"`` and ``attention_memory_size ==
  timesteps``: ``MaskedAttention``'s ``maxlen`` is 0, so the mask is off (every frame of a call attends to
  every other, future ones included), the relative-position basis ``b_nd`` is ``[10, 0]`` (its bias is
  identically zero) and the key/value state OpenAI carries between calls is empty (``update_state`` keeps
  ``cache_keep_len = 0`` frames). A call's frames are therefore labelled from themselves alone: OpenAI's demo
  feeds 128-frame batches, and so do we (:func:`windows`);
* ``InverseActionNet.forward`` never applies ``pre_lstm_ln`` and computes ``lastlayer`` and then discards it
  (``pi_latent = self.lastlayer(x); pi_latent = self.final_ln(x)``): the latent is ``final_ln(relu(x))``.
  Their tensors are in the released file and are kept here (mapped, unused), so the folder mirrors it;
* ``pi_head``: ``make_action_head`` of the IDM's action space ``{"buttons": 20 x Discrete(2), "camera":
  2 x Discrete(11)}``: one linear each, reshaped to ``[.., 20, 2]`` and ``[.., 2, 11]``, divided by the
  temperature (4 in the released file), log-softmax; ``predict(deterministic=True)`` is the argmax;
* ``IDMActionMapping`` is the identity and ``ActionTransformer(camera_binsize=2, camera_maxval=10,
  camera_mu=10, mu_law)`` turns camera bins (pitch, yaw) into degrees: :func:`jaxadapter.actions.bins_to_camera`.

Ours, for newly initialised IDMs only (:attr:`IDMConfig.center_input`): frames / 255 - 0.5, centred on zero. The
released preprocessing (/ 255, all positive) stays for converted checkpoints; trained from scratch on 2 cores, an IDM
with the centred input learned the camera faster (``benchmarks/results/xeon-avx512-amx-2vcpu/idm_configs.txt``).

Only ``attention_memory_size == timesteps`` is supported (the released model): with a memory, OpenAI's
unmasked attention would also attend to its zero-initialised cache, which no IDM was trained with.

Parameters: a plain pytree at the torch keys' paths (``net/conv3d_layer/layer/weight`` DHWIO, the rest as in
:mod:`.vpt`). Precision: :func:`jaxadapter.backbones.vpt.with_precision` (bf16 conv and dense weights of
``net``, float32 norms, softmax, residual stream and heads).
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxadapter.nn as nn

from ..actions import N_BUTTONS, N_CAMERA_BINS, bins_to_camera
from ..errors import CheckpointError
from ..utils import flatten, params_digest, unflatten
from . import vpt
from .checkpoints import assign_strict, check_tree_shapes, read_model_pickle, read_torch_state_dict

WINDOW = 128  # frames per call: OpenAI's demo (``--n-frames``) and the released model's ``timesteps``
CNN_MICROBATCH = vpt.CNN_MICROBATCH
IDM_ACTION_TRANSFORMER = dict(camera_binsize=2, camera_maxval=10, camera_mu=10, camera_quantization_scheme="mu_law")
_CONV3D_KEYS = {"inchan", "outchan", "kernel_size", "padding", "init_scale"}

# ------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class IDMConfig:
    """An IDM: ``net`` is the :class:`~.vpt.VPTConfig` of the CNN and transformer behind the 3-D conv
    (``img_shape`` = (H, W, conv3d out channels), ``maxlen`` 0), plus the 3-D conv's kernel and padding
    (time, height, width). Frames are RGB at ``net.img_shape[:2]``. ``center_input``: frames / 255 - 0.5 instead
    of OpenAI's / 255 (ours; False for every converted checkpoint, whose parity needs OpenAI's preprocessing)."""

    net: vpt.VPTConfig
    conv3d_kernel: tuple[int, int, int] = (5, 1, 1)
    conv3d_padding: tuple[int, int, int] = (2, 0, 0)
    conv3d_init_scale: float = 1.0
    center_input: bool = False

    @property
    def conv3d_out(self) -> int:
        return self.net.img_shape[2]

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.net.img_shape[0], self.net.img_shape[1], 3)

    @classmethod
    def from_model_dict(cls, d: dict, filename: str = "<model>") -> IDMConfig:
        """Read ``d["model"]["args"]["net"]["args"]`` (``InverseActionNet`` kwargs) and ``["pi_head_opts"]``,
        as ``run_inverse_dynamics_model.py`` does."""
        try:
            args = d["model"]["args"]
            net = dict(args["net"]["args"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(
                f"{filename}: not an IDM .model file: expected the net kwargs at ['model']['args']['net']['args']"
            ) from None
        head = args.get("pi_head_opts") or {}
        if not isinstance(head, dict):
            raise CheckpointError(f"{filename}: ['model']['args']['pi_head_opts'] is a {type(head).__name__}, not a dict")
        conv = net.pop("conv3d_params", None)
        if not isinstance(conv, dict):
            raise CheckpointError(
                f"{filename}: net kwargs have no conv3d_params dict (got {conv!r:.60}): an IDM .model names its 3-D "
                "convolution there (is this a VPT policy? convert it with `convert_weights.py vpt`)"
            )
        if "first_conv_norm" in net:
            raise CheckpointError(f"{filename}: net kwargs set first_conv_norm, which InverseActionNet sets itself")
        if net.get("img_statistics") is not None:
            raise CheckpointError(f"{filename}: unsupported value img_statistics={net['img_statistics']!r} for an IDM")
        unknown = sorted(set(conv) - _CONV3D_KEYS)
        if unknown:
            raise CheckpointError(f"{filename}: unsupported conv3d_params keys {unknown} (known: {sorted(_CONV3D_KEYS)})")
        net["first_conv_norm"] = True  # InverseActionNet: normalise the whole ImpalaCNN behind a 3-D conv
        ncfg = vpt._config_from_kwargs(net, head, filename, mask_styles=("none",), min_maxlen=0)
        try:
            cfg = cls(
                net=ncfg,
                conv3d_kernel=_triple(conv.get("kernel_size", 1)),
                conv3d_padding=_triple(conv.get("padding", 0)),
                conv3d_init_scale=float(conv.get("init_scale", 1.0)),
            )
            inchan, outchan = int(conv["inchan"]), int(conv["outchan"])
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"{filename}: malformed conv3d_params {conv!r:.80} ({type(e).__name__}: {e})") from None
        if inchan != 3:
            raise CheckpointError(f"{filename}: conv3d_params.inchan={inchan}: the IDM reads RGB frames (3)")
        if outchan != ncfg.img_shape[2]:
            raise CheckpointError(
                f"{filename}: conv3d_params.outchan={outchan} but img_shape {list(ncfg.img_shape)} gives the CNN "
                f"{ncfg.img_shape[2]} input channels"
            )
        _check(cfg, filename)
        return cfg

    def to_json(self) -> dict:
        """``center_input`` only where set, so that the folders (and identities) of OpenAI-preprocessed IDMs stay
        as they were."""
        d = {"net": self.net.to_json(), "conv3d_kernel": list(self.conv3d_kernel),
             "conv3d_padding": list(self.conv3d_padding), "conv3d_init_scale": self.conv3d_init_scale}
        return {**d, "center_input": True} if self.center_input else d

    @classmethod
    def from_json(cls, d: dict, filename: str = "config.json") -> IDMConfig:
        if not isinstance(d, dict) or not isinstance(d.get("net"), dict):
            raise CheckpointError(f"{filename}: the IDM config must be a dict with a 'net' dict")
        unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise CheckpointError(f"{filename}: unknown IDM config keys {unknown}")
        names = {f.name for f in dataclasses.fields(vpt.VPTConfig)}
        bad = sorted(set(d["net"]) - names)
        if bad:
            raise CheckpointError(f"{filename}: unknown IDM net config keys {bad}")
        kw = {k: (tuple(int(x) for x in v) if k in ("img_shape", "impala_chans", "img_stats_shape") and v is not None else v)
              for k, v in d["net"].items()}
        try:
            cfg = cls(net=vpt.VPTConfig(**kw), conv3d_kernel=_triple(d.get("conv3d_kernel", (5, 1, 1))),
                      conv3d_padding=_triple(d.get("conv3d_padding", (2, 0, 0))),
                      conv3d_init_scale=float(d.get("conv3d_init_scale", 1.0)),
                      center_input=_flag(d.get("center_input", False), "center_input", filename))
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{filename}: malformed IDM config ({type(e).__name__}: {e})") from None
        vpt._check_config(cfg.net, filename, min_maxlen=0)
        _check(cfg, filename)
        return cfg


def _flag(v, key: str, filename: str) -> bool:
    if not isinstance(v, bool):
        raise CheckpointError(f"{filename}: {key} must be true or false, got {v!r}")
    return v


def _triple(v) -> tuple[int, int, int]:
    t = (int(v),) * 3 if isinstance(v, (int, float)) else tuple(int(x) for x in v)
    if len(t) != 3:
        raise ValueError(f"expected 3 values (time, height, width), got {v!r}")
    return t


def _check(cfg: IDMConfig, filename: str) -> None:
    def bad(key, value, why):
        raise CheckpointError(f"{filename}: unsupported value {key}={value!r}: {why}")

    if cfg.net.maxlen != 0:
        bad("attention_memory_size", cfg.net.attention_memory_size,
            f"the IDM needs attention_memory_size == timesteps ({cfg.net.timesteps}), as the released 4x_idm has: with a "
            "memory OpenAI's unmasked attention would also see its zero-initialised cache")
    if cfg.net.img_statistics is not None:
        bad("img_statistics", cfg.net.img_statistics, "the IDM scales frames by 1/255")
    for k, p in zip(cfg.conv3d_kernel, cfg.conv3d_padding):
        if k < 1 or k % 2 == 0 or p != (k - 1) // 2:
            bad("conv3d_params", {"kernel_size": list(cfg.conv3d_kernel), "padding": list(cfg.conv3d_padding)},
                "only odd kernels with 'same' padding (one output per frame and pixel) are supported")


def released_4x_kwargs() -> tuple[dict, dict]:
    """The ``InverseActionNet`` kwargs and ``pi_head_opts`` of OpenAI's released ``4x_idm.model`` (as public code
    that loads it records them: hidsize 4096, ImpalaCNN width 16 = (256, 512, 512) channels, 2 transformer
    blocks of 32 heads over 128 frames, no memory, no mask, a (5, 1, 1) 3-D conv to 128 channels, temperature
    4; 482,330,046 parameters)."""
    net = dict(
        attention_heads=32, attention_mask_style="none", attention_memory_size=128,
        conv3d_params={"inchan": 3, "outchan": 128, "kernel_size": [5, 1, 1], "padding": [2, 0, 0]},
        hidsize=4096, img_shape=[128, 128, 128], impala_chans=[16, 32, 32], impala_kwargs={"post_pool_groups": 1},
        impala_width=16, init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1}, n_recurrence_layers=2,
        only_img_input=True, pointwise_ratio=4, pointwise_use_activation=False, recurrence_is_residual=True,
        recurrence_type="transformer", timesteps=128, use_pointwise_layer=True, use_pre_lstm_ln=False,
    )
    return net, {"temperature": 4}


def small_config(hidsize: int = 64, width: int = 1, img: int = 32, heads: int = 4, window: int = 16,
                 chans: tuple[int, ...] = (16, 32, 32), conv3d_out: int = 16, temperature: float = 4.0,
                 center_input: bool = False) -> IDMConfig:
    """A small IDM with the released key structure (for tests, demos and CPU training); ``chans``: the ImpalaCNN's
    stacks (before ``width``; the released model's three by default); ``conv3d_out``: the 3-D conv's channels;
    ``temperature``: the heads' (the released 4 by default); ``center_input``: :attr:`IDMConfig.center_input`."""
    net, _ = released_4x_kwargs()
    net = dict(net, hidsize=hidsize, impala_width=width, impala_chans=list(chans), img_shape=[img, img, conv3d_out],
               attention_heads=heads,
               attention_memory_size=window, timesteps=window,
               conv3d_params=dict(net["conv3d_params"], outchan=conv3d_out))
    head = {"temperature": temperature}
    cfg = IDMConfig.from_model_dict({"model": {"args": {"net": {"args": net}, "pi_head_opts": head}}}, "<small IDM>")
    return dataclasses.replace(cfg, center_input=center_input)


# --------------------------------------------------------------------------------------------- init


def param_spec(cfg: IDMConfig) -> dict:
    """Every parameter of ``InverseActionPolicy`` as an :class:`jaxadapter.nn.Param` at its torch key's path:
    ``{"net": {... VPT's net ..., "conv3d_layer": ...}, "pi_head": {"buttons", "camera"}}``, initialised as
    OpenAI's constructors do (the 3-D conv fan-in normalised, zero bias; the heads at PyTorch's default)."""
    net = vpt.param_spec(cfg.net)["net"]
    kt, kh, kw = cfg.conv3d_kernel
    net["conv3d_layer"] = {"layer": {
        "weight": nn.Param((kt, kh, kw, 3, cfg.conv3d_out), "fan_in_norm", cfg.conv3d_init_scale),
        "bias": nn.Param((cfg.conv3d_out,), "zeros"),
    }}
    d = cfg.net.hidsize
    return {"net": net, "pi_head": {
        "buttons": {"linear_layer": nn.dense_spec(d, N_BUTTONS * 2)},
        "camera": {"linear_layer": nn.dense_spec(d, 2 * N_CAMERA_BINS)},
    }}


def init(key: jax.Array, cfg: IDMConfig) -> dict:
    return nn.init(key, param_spec(cfg))


def abstract(cfg: IDMConfig) -> dict:
    return nn.abstract(param_spec(cfg))


def param_shapes(cfg: IDMConfig) -> dict[str, tuple[int, ...]]:
    return nn.shapes(param_spec(cfg))


with_precision = vpt.with_precision  # the same rule: net/**/layer/weight matrices and kernels in bf16


# ------------------------------------------------------------------------------------------ forward


def conv3d(layer: dict, x_bthwc: jax.Array) -> jax.Array:
    """``nn.Conv3d`` over (T, H, W) with 'same' padding in H and W and *none* in T: ``[B, T + kt - 1, H, W, 3]``
    (already padded in time) -> ``[B, T, H, W, C]``, then bias. A 1x1 spatial kernel (the released one) is
    one dense layer over the ``kt`` stacked frames (K = 3 kt), which XLA:CPU runs far faster than a 3-D conv."""
    w = layer["weight"]  # [kt, kh, kw, 3, C]
    kt, kh, kw, c_in, c_out = w.shape
    t = x_bthwc.shape[1] - kt + 1
    if kh == kw == 1:
        stacked = jnp.concatenate([x_bthwc[:, k : k + t] for k in range(kt)], axis=-1)  # [B, T, H, W, kt*3]
        return nn.dense({"weight": w.reshape(kt * c_in, c_out), "bias": layer["bias"]}, stacked)
    dtype = nn.weight_dtype(w)
    low = dtype is not None
    y = jax.lax.conv_general_dilated(
        x_bthwc.astype(dtype) if low else x_bthwc, w, window_strides=(1, 1, 1),
        padding=((0, 0), ((kh - 1) // 2,) * 2, ((kw - 1) // 2,) * 2),
        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"), preferred_element_type=jnp.float32 if low else None,
    )
    return y + layer["bias"]


def encode_window(params: dict, cfg: IDMConfig, frames_bthwc, n_valid, microbatch: int | None = CNN_MICROBATCH):
    """Preprocessing (centred where :attr:`IDMConfig.center_input`), the 3-D conv, the ImpalaCNN and
    ``img_process.linear`` of one window per batch row:
    uint8 ``[B, T, H, W, 3]`` -> ``[B, T, hidsize]``. Frames from ``n_valid`` on are padding: they are zeroed
    after scaling, so the real frames see the conv's zero padding exactly as a window of ``n_valid`` frames
    would. The CNN runs ``microbatch`` frames at a time (``lax.map``), each with its ``kt - 1`` neighbours,
    which keeps labelling's activations in cache; ``None`` runs every frame at once (training: XLA compiles
    the gradient of a ``lax.map`` over the CNN very slowly)."""
    b, t = frames_bthwc.shape[:2]
    kt, pt = cfg.conv3d_kernel[0], cfg.conv3d_padding[0]
    x = vpt.preprocess(params, cfg.net, frames_bthwc)
    if cfg.center_input:
        x = x - 0.5
    x = jnp.where((jnp.arange(t) < n_valid)[None, :, None, None, None], x, 0.0)
    m = t if microbatch is None else min(microbatch, t)
    groups = -(-t // m)
    x = jnp.pad(x, ((0, 0), (pt, pt + groups * m - t), (0, 0), (0, 0), (0, 0)))
    proc = params["net"]["img_process"]
    conv_layer = params["net"]["conv3d_layer"]["layer"]

    def frames_to_latent(xs_bthwc):  # [n, m + kt - 1, H, W, 3] -> [n * m, D]
        y = jax.nn.relu(conv3d(conv_layer, xs_bthwc))
        y = y.reshape(-1, *y.shape[2:])
        return vpt._fan_in_dense_apply(proc["linear"], vpt.impala_cnn(proc["cnn"], cfg.net, y))

    if microbatch is None:
        return frames_to_latent(x).reshape(b, t, -1)

    def one(i):
        bi, gi = i // groups, i % groups
        xs = jax.lax.dynamic_slice_in_dim(jax.lax.dynamic_index_in_dim(x, bi, 0, keepdims=False), gi * m, m + kt - 1, axis=0)
        return frames_to_latent(xs[None])

    y = jax.lax.map(one, jnp.arange(b * groups))  # [B * groups, m, D]
    return y.reshape(b, groups * m, -1)[:, :t]


def transformer(params: dict, cfg: IDMConfig, x_btd, n_valid):
    """The residual blocks with unmasked attention over the window's first ``n_valid`` frames, ReLU, ``final_ln``
    (``pre_lstm_ln`` and ``lastlayer`` are not applied: ``InverseActionNet.forward``)."""
    ncfg = cfg.net
    t = x_btd.shape[1]
    keys_ok = (jnp.arange(t) < n_valid)[None, None, None, :]  # [1, 1, 1, T]: padding frames are never attended to
    for p in params["net"]["recurrent_layer"]["blocks"]:
        x_btd = nn.layer_norm(p["pre_r_ln"], x_btd)
        o = p["r"]["orc_block"]
        h = ncfg.attention_heads
        a = nn.attention(
            nn.split_heads(nn.dense(o["q_layer"], x_btd), h),
            nn.split_heads(nn.dense(o["k_layer"], x_btd), h),
            nn.split_heads(nn.dense(o["v_layer"], x_btd), h),
            scale=1.0 / ncfg.head_dim,  # muP logits; the relative bias is zero (b_nd is [10, 0])
            mask_bhts=keys_ok,
            dtype=nn.weight_dtype(o["q_layer"]["weight"]),
        )
        x_btd = x_btd + nn.dense(o["proj_layer"], nn.merge_heads(a))
        if "mlp0" in p:
            y = nn.dense(p["mlp1"]["layer"], vpt._fan_in_dense_apply(p["mlp0"], x_btd))
            if ncfg.pointwise_use_activation:
                y = jax.nn.relu(y)
            x_btd = x_btd + y if ncfg.recurrence_is_residual else y
    return nn.layer_norm(params["net"]["final_ln"], jax.nn.relu(x_btd))


def heads(params: dict, cfg: IDMConfig, latent_btd) -> dict:
    """``pi_head`` at the model's temperature: ``{"buttons": [B, T, 20, 2], "camera": [B, T, 2, 11]}`` log-probs
    (camera rows: pitch, yaw)."""
    lead = latent_btd.shape[:-1]
    out = {}
    for name, shape in (("buttons", (N_BUTTONS, 2)), ("camera", (2, N_CAMERA_BINS))):
        logits = nn.dense(params["pi_head"][name]["linear_layer"], latent_btd).reshape(*lead, *shape)
        out[name] = jax.nn.log_softmax(logits / cfg.net.temperature, axis=-1)
    return out


def forward_window(params: dict, cfg: IDMConfig, frames_bthwc, n_valid=None, microbatch: int | None = CNN_MICROBATCH
                   ) -> tuple[jax.Array, dict]:
    """One window per batch row, unjitted: uint8 ``[B, T, H, W, 3]`` -> (latent ``[B, T, D]``, :func:`heads`)."""
    t = frames_bthwc.shape[1]
    n_valid = t if n_valid is None else n_valid
    latent = transformer(params, cfg, encode_window(params, cfg, frames_bthwc, n_valid, microbatch), n_valid)
    return latent, heads(params, cfg, latent)


@functools.cache
def _forward_window_jit():
    return jax.jit(forward_window, static_argnums=(1,), static_argnames=("microbatch",),
                   compiler_options=vpt._cpu_compiler_options())


WHOLE_WINDOW_BYTES = 16 << 20  # a window whose CNN activations stay under this runs its CNN on every frame at once


def labelling_microbatch(cfg: IDMConfig) -> int | None:
    """Frames per CNN step when labelling: ``None`` (the whole window at once) when the window's largest activation,
    float32 at full resolution with the 3-D conv's or the first stack's channels, stays under
    :data:`WHOLE_WINDOW_BYTES`, else :data:`CNN_MICROBATCH`. A small IDM's CNN is dozens of small steps a frame, each
    with the runtime's fixed cost, so fewer, larger steps label faster (``bench_idm.py``'s small layout, 8 MB a
    window; docs/speed.md)."""
    h, w, c = cfg.net.img_shape
    largest = 4 * h * w * max(c, cfg.net.chans[0]) * cfg.net.timesteps
    return None if largest <= WHOLE_WINDOW_BYTES else CNN_MICROBATCH


TAILS = ("overlap", "short")  # how the frames after the last full window are labelled (stream_windows)


def stream_windows(frames, size: int = WINDOW, tail: str = "overlap", hop: int | None = None):
    """How a stream of frames is cut into IDM calls, holding at most two windows of frames: yields ``(window [t, ...],
    start, keep_from, keep_to)``, the window being frames ``start .. start+t-1`` of the stream; the labels of frames
    ``keep_from .. keep_to-1`` are taken from it, so every frame is labelled exactly once, in order.

    Windows of ``size`` frames start every ``hop`` frames (default ``size``: end to end, as OpenAI's demo feeds
    them); each keeps the ``hop`` frames around its middle (the first one from frame 0), so that with ``hop <
    size`` a frame is labelled from the window where it has ``(size - hop) // 2`` or more frames on either side,
    where end to end a window's last frame sees none after it; a window that ends the stream keeps its frames to
    the end. The frames after the last full window: ``tail="overlap"`` (default) from the stream's last ``size``
    frames, so they get a full window of context too; ``"short"`` from a window of themselves alone (the demo).
    Measured on the 64x64 IDM of ``benchmarks/results/epyc-avx2-no-bf16-2vcpu/idm_configs.txt`` (16-frame windows):
    camera on the held-out change steps 0.7667 end to end, 0.7758 with ``hop=8`` (``idm_bins_64_hop.txt``)."""
    if tail not in TAILS:
        raise ValueError(f"tail must be one of {', '.join(TAILS)}, got {tail!r}")
    hop = size if hop is None else hop
    if not 0 < hop <= size:
        raise ValueError(f"the hop between IDM windows must be 1..{size} frames (the window), got {hop}")
    keep_to = size - (size - hop) // 2  # in a window, past the frames kept from it
    buf, n, done, last = collections.deque(maxlen=size), 0, 0, None
    for frame in frames:
        buf.append(frame)
        n += 1
        start = n - size
        if start >= 0 and start % hop == 0:
            if last is not None:  # held back until the next one, so that a window that ends the stream keeps its end
                yield *last, done, last[1] + keep_to
                done = last[1] + keep_to
            last = (np.stack(buf), start)
    if last is not None:
        stop = n if last[1] + size == n else last[1] + keep_to
        yield *last, done, stop
        done = stop
    if done < n:
        rest = list(buf) if tail == "overlap" else list(buf)[len(buf) - (n - done):]
        yield np.stack(rest), n - len(rest), done, n


def windows(n: int, size: int = WINDOW, tail: str = "overlap", hop: int | None = None) -> list[tuple[int, int, int, int]]:
    """:func:`stream_windows`' plan for an ``n``-frame video: ``(start, stop, keep_from, keep_to)`` per window."""
    return [(s, s + len(w), a, b) for w, s, a, b in stream_windows(np.arange(n), size, tail, hop)]


# ---------------------------------------------------------------------------------------- converter

_CONV3D_T = lambda a: np.ascontiguousarray(a.transpose(2, 3, 4, 1, 0))  # noqa: E731  OIDHW -> DHWIO
_CONV3D_RE = re.compile(r"net\.conv3d_layer\.layer\.(weight|bias)$")


def _rule(key: str):
    m = _CONV3D_RE.match(key)
    if m:
        return key.replace(".", "/"), (_CONV3D_T if m[1] == "weight" else vpt._SAME)
    return vpt._rule(key)


def convert_checkpoint(model_path, weights_path) -> tuple[dict, dict, dict]:
    """Read ``4x_idm.model`` + ``4x_idm.weights`` (or any IDM pair) without running code from them.

    Every tensor is mapped by the key table of :mod:`.vpt` plus the 3-D conv's rule, every target filled,
    every shape checked. Returns ``(config_json, params, summary)``."""
    model_path, weights_path = Path(model_path), Path(weights_path)
    cfg = IDMConfig.from_model_dict(read_model_pickle(model_path), str(model_path))
    sd = read_torch_state_dict(weights_path)
    flat, summary = assign_strict(sd, param_shapes(cfg), _rule, lambda k: False, str(weights_path))
    return cfg.to_json(), unflatten(flat), {**summary, "model_file": str(model_path), "weights_file": str(weights_path)}


# ------------------------------------------------------------------------------------------- model


class InverseDynamicsModel:
    """A loaded IDM: video frames in, the action of every frame out (non-causal, per window)."""

    kind = "idm"

    def __init__(self, config: IDMConfig, params: dict, source: dict | None = None, path: str | None = None,
                 precision: str = "fp32"):
        self.config = config
        self.precision = precision
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)
        self.source = dict(source or {})
        self.path = path
        self.input_size = config.frame_shape[:2]
        self.window = config.net.timesteps
        self.microbatch = labelling_microbatch(config)
        self.identity = params_digest({k: np.asarray(v) for k, v in flatten(params).items()}, config.to_json())
        self.num_params = nn.count_params(params)
        self.params = with_precision(params, precision)

    @classmethod
    def from_converted(cls, config: dict, params: dict, source: dict | None = None, path: str = "<memory>",
                       precision: str = "fp32") -> InverseDynamicsModel:
        cfg = IDMConfig.from_json(config, f"{path}/config.json")
        check_tree_shapes(param_shapes(cfg), params, f"{path}/params.safetensors", "this IDM configuration")
        return cls(cfg, params, source=source, path=path, precision=precision)

    @classmethod
    def random(cls, cfg: IDMConfig | None = None, seed: int = 0, precision: str = "fp32") -> InverseDynamicsModel:
        cfg = cfg or small_config()
        return cls(cfg, init(jax.random.key(seed), cfg), source={"random": seed}, precision=precision)

    def _prepare(self, frames) -> np.ndarray:
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
            raise ValueError(f"IDM frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape}")
        return vpt._resize(frames, self.input_size)

    def window_log_probs(self, frames) -> dict[str, np.ndarray]:
        """One call of at most ``window`` frames (OpenAI's ``policy.predict`` on that batch): log-probs
        ``{"buttons": [t, 20, 2], "camera": [t, 2, 11]}``. Shorter windows are padded to ``window`` frames
        and masked, which gives the short window's own numbers with one compiled shape."""
        frames = self._prepare(frames)
        t = len(frames)
        if not 0 < t <= self.window:
            raise ValueError(f"an IDM window holds 1..{self.window} frames, got {t}")
        if t < self.window:
            frames = np.concatenate([frames, np.zeros((self.window - t, *frames.shape[1:]), np.uint8)])
        _, out = _forward_window_jit()(self.params, self.config, jnp.asarray(frames[None]), jnp.int32(t),
                                       microbatch=self.microbatch)
        return {k: np.asarray(v[0, :t]) for k, v in out.items()}

    def log_probs(self, frames, tail: str = "overlap", on_window=None, hop: int | None = None) -> dict[str, np.ndarray]:
        """Every frame of a video (an iterable of uint8 ``[H, W, 3]`` frames, resized when needed), window after
        window (:func:`stream_windows`); ``on_window(n_frames)`` is called after each (a progress bar)."""
        parts = {"buttons": [], "camera": []}
        for window, start, keep_from, keep_to in stream_windows(frames, self.window, tail, hop):
            for k, v in self.window_log_probs(window).items():
                parts[k].append(v[keep_from - start : keep_to - start])
            if on_window is not None:
                on_window(keep_to - keep_from)
        if not parts["buttons"]:
            return {"buttons": np.zeros((0, N_BUTTONS, 2), np.float32), "camera": np.zeros((0, 2, N_CAMERA_BINS), np.float32)}
        return {k: np.concatenate(v) for k, v in parts.items()}


def predict(log_probs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The deterministic action (argmax, ``pi_head.sample(deterministic=True)``) mapped as ``IDMAgent`` maps it:
    ``buttons uint8 [T, 20]`` (:data:`jaxadapter.actions.BUTTONS` order), ``camera_bins int64 [T, 2]`` (pitch,
    yaw) and ``camera`` degrees ``float64 [T, 2]`` (``ActionTransformer.policy2env``, mu-law)."""
    buttons = np.argmax(log_probs["buttons"], axis=-1).astype(np.uint8)
    bins = np.argmax(log_probs["camera"], axis=-1).astype(np.int64)
    return {"buttons": buttons, "camera_bins": bins, "camera": bins_to_camera(bins)}


def sample(log_probs: dict[str, np.ndarray], rng: np.random.Generator, hold: float = 1.0) -> dict[str, np.ndarray]:
    """Actions drawn from the IDM's distribution (same form as :func:`predict`): frame ``t``'s draw of every head
    is the inverse CDF of its ``[T, .., K]`` probabilities at a uniform ``u_t``, so each frame's labels are
    distributed exactly as the IDM says, whatever ``hold``.

    ``hold`` (>= 1): how many frames a head keeps its uniform on average (it is redrawn with probability
    ``1 / hold`` each frame; a kept uniform is still uniform, so the per-frame law is unchanged). ``hold=1``
    draws frames independently, which makes an uncertain head flicker frame by frame; a longer ``hold`` makes
    the draws change only where the IDM's probabilities move across the kept uniform or it is redrawn, as a
    player's held keys do. Why sampled labels: an adapter trained on the argmax keeps almost no mass on the
    actions the argmax never picks (README, "Labelling video")."""
    if hold < 1.0:
        raise ValueError(f"hold must be >= 1 frame, got {hold}")
    out = {}
    for k in ("buttons", "camera"):
        p = np.exp(np.asarray(log_probs[k], np.float64))  # [T, heads, K]
        t, h, _ = p.shape
        u = rng.random((t, h))
        if hold > 1.0 and t:
            fresh = rng.random((t, h)) < 1.0 / hold
            fresh[0] = True
            idx = np.maximum.accumulate(np.where(fresh, np.arange(t)[:, None], 0), axis=0)
            u = np.take_along_axis(u, idx, 0)
        cdf = np.cumsum(p, -1)
        out[k] = np.minimum((cdf < (u * cdf[..., -1])[..., None]).sum(-1), p.shape[-1] - 1)
    bins = out["camera"].astype(np.int64)
    return {"buttons": out["buttons"].astype(np.uint8), "camera_bins": bins, "camera": bins_to_camera(bins)}


def flops_per_frame(cfg: IDMConfig) -> float:
    """Multiply-adds x 2 of one frame in a full window (for the benchmark's GFLOP/s)."""
    n = cfg.net
    h, w, c = n.img_shape
    total = 2.0 * h * w * 3 * cfg.conv3d_out * math.prod(cfg.conv3d_kernel)
    for co in n.chans:
        total += 2.0 * h * w * c * co * 9  # firstconv
        h, w = (h + 1) // 2, (w + 1) // 2
        total += 2 * vpt.N_BLOCK_PER_STACK * 2.0 * h * w * co * co * 9
        c = co
    d = n.hidsize
    total += 2.0 * (c * h * w * vpt.CNN_OUTSIZE + vpt.CNN_OUTSIZE * d)
    per_block = 2.0 * 4 * d * d + 2 * 2 * d * n.timesteps + (4.0 * d * d * n.pointwise_ratio if n.use_pointwise_layer else 0)
    return total + per_block * n.n_recurrence_layers + 2.0 * d * (2 * N_BUTTONS + 2 * N_CAMERA_BINS)


__all__ = [
    "IDMConfig", "WINDOW", "IDM_ACTION_TRANSFORMER", "released_4x_kwargs", "small_config", "param_spec", "init",
    "abstract", "param_shapes", "with_precision", "conv3d", "encode_window", "transformer", "heads",
    "forward_window", "WHOLE_WINDOW_BYTES", "labelling_microbatch", "TAILS", "stream_windows", "windows", "convert_checkpoint",
    "InverseDynamicsModel", "predict", "sample", "flops_per_frame",
]
