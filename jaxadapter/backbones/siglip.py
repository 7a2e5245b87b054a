"""SigLIP and SigLIP2 in pure JAX: the vision towers (configs, forward passes, preprocessing, backbone), the
text tower and the full model's similarity, and the converter of a Hugging Face folder.

Two variants, both a pre-LN ViT with a multi-head attention pooling ("MAP") head:

* **FixRes** (kind ``"siglip"``: SigLIP 1 and the fixed-resolution SigLIP2 checkpoints, HF ``model_type``
  ``siglip`` / ``siglip_vision_model``): square ``image_size`` inputs, conv patch embedding, one learned
  position per patch.
* **NaFlex** (kind ``"siglip2"``: HF ``model_type`` ``siglip2`` / ``siglip2_vision_model``): each image keeps
  its aspect ratio, is resized so that it fills at most ``max_num_patches`` patches, patchified in
  ``(py, px, c)`` order and padded; a linear patch embedding; the ``sqrt(num_patches)``-square grid of learned
  positions is resized per image with antialiased bilinear interpolation; padding is masked out of the
  encoder's attention and the MAP head.

The math follows Hugging Face transformers 5 (``models/siglip/modeling_siglip.py``,
``models/siglip2/modeling_siglip2.py``: ``SiglipVisionModel``, ``Siglip2VisionModel``) and the papers
(Zhai et al. 2023, "Sigmoid Loss for Language Image Pre-Training"; Tschannen et al. 2025, "SigLIP 2").
``tests/test_siglip.py`` checks parity against transformers module by module.

Parameters are plain nested dicts/lists whose paths are the HF keys without the ``vision_model.`` prefix
(``embeddings/patch_embedding/weight``, ``encoder/layers/0/self_attn/q_proj/weight``, ``head/probe``, ...),
in JAX layouts:

* linear ``weight`` is ``[in, out]`` (HF ``[out, in]``, transposed by the converter);
* the FixRes conv ``embeddings/patch_embedding/weight`` is HWIO ``[p, p, C, D]`` (HF OIHW). It is applied as
  a matmul over patches flattened in ``(py, px, c)`` order, which is exactly the HWIO weight reshaped to
  ``[p*p*C, D]``; the NaFlex linear patch embedding is ``[p*p*C, D]`` in the same order;
* the MAP head keeps PyTorch's fused ``nn.MultiheadAttention`` input projection:
  ``head/attention/in_proj_weight`` is ``[D, 3D]`` (HF ``[3D, D]`` transposed; columns are q, k, v) and
  ``head/attention/in_proj_bias`` is ``[3D]``, so the tree still reads like the checkpoint.

The encoder fuses q/k/v into one matmul. On the checkpoint-shaped tree its layers are unrolled;
:func:`prepare` (done once by :class:`SiglipBackbone` at load) stacks the layers with q/k/v pre-fused so the
encoder runs as one ``jax.lax.scan`` (compile time flat in depth, no per-call weight copies). Attention runs
in ``[B, H, T, K]`` layout, where XLA:CPU's batched matmuls are fastest.

Preprocessing is the checkpoint's own, reproduced exactly: the converter reads the HF folder's
``preprocessor_config.json`` (``resample``, ``size``, ``rescale_factor``, ``image_mean`` / ``image_std``, the
``do_*`` flags, NaFlex's ``max_num_patches`` and ``patch_size``; without the file, the transformers class
defaults of the processor) into a :class:`Preprocessing` kept in the converted ``config.json``, and ``encode``
does to raw uint8 RGB frames what transformers 5's PIL processors (``SiglipImageProcessorPil``,
``Siglip2ImageProcessorPil`` in ``image_processing_pil_siglip*.py``; transformers 4's slow processors did the
same) do:

* resize with Pillow, ``Image.resize((w, h), resample, reducing_gap=None)`` as ``image_transforms.resize``
  calls it, with the file's filter (SigLIP's class default is bicubic; released SigLIP2 checkpoints say
  bilinear): FixRes to ``size`` (the model's ``image_size`` square, aspect not kept); NaFlex to HF's
  ``get_image_size_for_max_num_patches`` (:func:`naflex_size`: a binary search on the scale, sides rounded up
  to multiples of the patch size), aspect kept, then patches in ``(py, px, c)`` order;
* rescale and normalise with HF's operations and dtypes (``float32(float64(x) * rescale_factor)``, then
  ``(x - mean) / std`` in float32). Each output pixel depends only on its uint8 level and channel, so the two
  steps are a ``[256, 3]`` table (:meth:`Preprocessing.pixel_table`) looked up inside the jitted encoder: the
  frames travel as uint8 and the pixels are HF's bit for bit.

:func:`preprocess_fixres` / :func:`preprocess_naflex` give HF's ``pixel_values`` (NaFlex padded to
``max_num_patches`` with a mask, exactly like HF); the backbone's ``encode`` skips NaFlex's padding (all frames
of an episode share one size, and masked padding does not change the output). ``tests/test_siglip_preprocess.py``
checks pixels (equal) and pooled embeddings (<= 1e-4) against HF's processor and model from raw 640x360
frames, for every ``resample``. The torchvision ("Fast") processors resize differently and are refused.

:class:`SiglipBackbone` wraps either variant behind :mod:`jaxadapter.backbone`'s protocol; its feature is
the MAP head's pooled embedding (``pooler_output``), or the mean of the last hidden states for a checkpoint
saved without a head.

**The text tower** (HF ``SiglipTextModel``; ``Siglip2TextModel`` is the same code, and FixRes and NaFlex
checkpoints share it): token embedding plus learned positions (the first ``T``), the vision tower's pre-LN
encoder block (:func:`encoder_layer`, reused), ``final_layer_norm``, then the LAST position (SigLIP is trained
and used with ``padding="max_length"``, 64 tokens, so it is a pad token) through a linear ``head`` to
``projection_size`` (:func:`apply_text`). No causal mask; an optional attention mask hides padded keys only,
as transformers' ``create_bidirectional_mask`` does. The full model's similarity is
``logits_per_text = normalise(text) @ normalise(image).T * exp(logit_scale) + logit_bias``
(:func:`logits_per_text`). A folder saved for ``Siglip(2)Model`` converts both towers, completely or not at
all: the text tower's tensors sit under ``text_model/`` (HF keys with ``.`` -> ``/``, linears transposed) with
``logit_scale`` and ``logit_bias`` (``[1]`` each) beside the vision tower's, and ``config.json`` holds
``text_config``. :class:`SiglipBackbone` loads them as ``backbone.text`` (:class:`SiglipText`):
``encode_text(ids)``, ``logit_scale``, ``logit_bias``, ``logits_per_text(text, image)``; a vision-only folder
has ``text`` None, as before.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import PIL.Image

import jaxadapter.nn as nn

from ..errors import BackboneError, CheckpointError, FrameError, JaxAdapterError, UnsupportedPreprocessorError
from ..utils import flatten, params_digest, unflatten
from .checkpoints import assign_strict, check_tree_shapes, read_hf_state_dict

Params = dict


# -------------------------------------------------------------------------------------------- configs


_ACTIVATIONS = {
    "gelu_pytorch_tanh": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu_fast": lambda x: jax.nn.gelu(x, approximate=True),
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),
}


@dataclass(frozen=True)
class SiglipVisionConfig:
    """FixRes SigLIP / SigLIP2 vision tower (HF ``SiglipVisionConfig``; defaults are that class's = B/16-224)."""

    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    num_channels: int = 3
    image_size: int = 224
    patch_size: int = 16
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu_pytorch_tanh"
    vision_use_head: bool = True

    @property
    def grid(self) -> int:
        """Patches per side."""
        return self.image_size // self.patch_size

    @property
    def num_positions(self) -> int:
        return self.grid**2


@dataclass(frozen=True)
class Siglip2VisionConfig:
    """NaFlex SigLIP2 vision tower (HF ``Siglip2VisionConfig``) plus the processor's ``max_num_patches``.

    ``num_patches`` is the size of the learned position grid (a square, 256 = 16 x 16); ``max_num_patches``
    bounds the patches an image is resized to (HF ``Siglip2ImageProcessor.max_num_patches``).
    """

    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    num_channels: int = 3
    num_patches: int = 256
    patch_size: int = 16
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu_pytorch_tanh"
    vision_use_head: bool = True
    max_num_patches: int = 256

    @property
    def grid(self) -> int:
        """Side of the learned position grid."""
        return math.isqrt(self.num_patches)

    @property
    def num_positions(self) -> int:
        return self.num_patches


AnyConfig = SiglipVisionConfig | Siglip2VisionConfig


@dataclass(frozen=True)
class SiglipTextConfig:
    """The text tower of a SigLIP / SigLIP2 model (HF ``SiglipTextConfig`` = ``Siglip2TextConfig``: the same
    fields and defaults, the same math). ``projection_size`` (the width of the pooled embedding, the ``head``'s
    output) is ``hidden_size`` when not given, as in transformers."""

    vocab_size: int = 32000
    hidden_size: int = 768
    intermediate_size: int = 3072
    num_hidden_layers: int = 12
    num_attention_heads: int = 12
    max_position_embeddings: int = 64
    hidden_act: str = "gelu_pytorch_tanh"
    layer_norm_eps: float = 1e-6
    projection_size: int | None = None

    def __post_init__(self):
        if self.projection_size is None:
            object.__setattr__(self, "projection_size", self.hidden_size)

KIND_OF = {SiglipVisionConfig: "siglip", Siglip2VisionConfig: "siglip2"}
CONFIG_OF = {"siglip": SiglipVisionConfig, "siglip2": Siglip2VisionConfig}


def demo_config() -> SiglipVisionConfig:
    """A small SigLIP2-shaped FixRes tower (96x96, patch 16, width 192, 3 layers, 3 heads of 64) for demos.

    Encodes far more than 300 frames/s on 2 CPU cores (see ``benchmarks/bench_siglip.py``).
    """
    return SiglipVisionConfig(
        hidden_size=192, intermediate_size=768, num_hidden_layers=3, num_attention_heads=3, image_size=96, patch_size=16
    )


def config_to_dict(cfg: AnyConfig) -> dict:
    """The JSON form stored in a converted folder's ``config.json``."""
    return dataclasses.asdict(cfg)


def config_from_dict(kind: str, d: dict, filename: str = "config") -> AnyConfig:
    """Rebuild a config from :func:`config_to_dict` output (or a HF vision config); missing keys take defaults."""
    if kind not in CONFIG_OF:
        raise CheckpointError(f"{filename}: unknown SigLIP kind {kind!r} (expected 'siglip' or 'siglip2')")
    cls = CONFIG_OF[kind]
    if not isinstance(d, dict):
        raise CheckpointError(f"{filename}: the vision config must be a JSON object, got {type(d).__name__}")
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in d or d[f.name] is None:
            continue
        values[f.name] = _check_field(cls, f, d[f.name], filename)
    cfg = cls(**values)
    _validate(cfg, filename)
    return cfg


def _check_field(cls, f, v, filename):
    name = f.name
    if name in ("image_size", "patch_size") and isinstance(v, (list, tuple)):
        if len(v) != 2 or v[0] != v[1]:
            raise CheckpointError(f"{filename}: {name} {v} is not square; only square {name} is supported")
        v = v[0]
    default = f.default
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise CheckpointError(f"{filename}: {name} must be true or false, got {v!r}")
        return v
    if isinstance(default, int):
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            raise CheckpointError(f"{filename}: {name} must be a positive integer, got {v!r}")
        return v
    if isinstance(default, float):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0:
            raise CheckpointError(f"{filename}: {name} must be a positive number, got {v!r}")
        return float(v)
    if name == "hidden_act" and v not in _ACTIVATIONS:
        raise CheckpointError(f"{filename}: hidden_act {v!r} is not supported (known: {', '.join(_ACTIVATIONS)})")
    return v


def _validate(cfg: AnyConfig, filename: str) -> None:
    if cfg.hidden_size % cfg.num_attention_heads:
        raise CheckpointError(
            f"{filename}: hidden_size {cfg.hidden_size} is not divisible by num_attention_heads {cfg.num_attention_heads}"
        )
    if isinstance(cfg, SiglipVisionConfig) and cfg.image_size < cfg.patch_size:
        raise CheckpointError(f"{filename}: image_size {cfg.image_size} is smaller than patch_size {cfg.patch_size}")
    if isinstance(cfg, Siglip2VisionConfig) and cfg.grid**2 != cfg.num_patches:
        raise CheckpointError(f"{filename}: num_patches {cfg.num_patches} is not a square (the position grid is square)")


def text_config_to_dict(cfg: SiglipTextConfig) -> dict:
    """The JSON form stored as ``text_config`` in a converted folder's ``config.json``."""
    return dataclasses.asdict(cfg)


def text_config_from_dict(d: dict, filename: str = "config") -> SiglipTextConfig:
    """A :class:`SiglipTextConfig` from :func:`text_config_to_dict` output or a HF ``text_config`` (sparse:
    missing keys take transformers' class defaults; keys that change no tensor, like the token ids, are left)."""
    if not isinstance(d, dict):
        raise CheckpointError(f"{filename}: the text config must be a JSON object, got {type(d).__name__}")
    values = {}
    for f in dataclasses.fields(SiglipTextConfig):
        if f.name not in d or d[f.name] is None:
            continue
        v = d[f.name]
        if f.name == "projection_size":  # its default is None (= hidden_size), so _check_field cannot type it
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise CheckpointError(f"{filename}: projection_size must be a positive integer, got {v!r}")
            values[f.name] = v
        else:
            values[f.name] = _check_field(SiglipTextConfig, f, v, filename)
    cfg = SiglipTextConfig(**values)
    if cfg.hidden_size % cfg.num_attention_heads:
        raise CheckpointError(
            f"{filename}: hidden_size {cfg.hidden_size} is not divisible by num_attention_heads {cfg.num_attention_heads}"
        )
    return cfg


_MODEL_TYPES = {
    "siglip": ("siglip", True),
    "siglip_vision_model": ("siglip", False),
    "siglip2": ("siglip2", True),
    "siglip2_vision_model": ("siglip2", False),
}


def read_hf_config(folder: str | os.PathLike) -> AnyConfig:
    """The vision config of a HF folder saved for ``Siglip(2)Model`` or ``Siglip(2)VisionModel``.

    Hub ``config.json`` files are sparse; absent keys take transformers' class defaults. For NaFlex,
    ``max_num_patches`` comes from ``preprocessor_config.json`` when the folder has one (else 256).
    """
    return _read_hf_config(folder)[0]


def read_hf_text_config(folder: str | os.PathLike) -> SiglipTextConfig | None:
    """The text tower's config of a HF folder saved for ``Siglip(2)Model``, or None for a vision-only folder
    (``Siglip(2)VisionModel``). A full model always has a text tower: an absent or sparse ``text_config`` takes
    transformers' class defaults, as ``SiglipConfig`` does."""
    folder = Path(folder)
    read_hf_config(folder)  # the model_type and the vision config first, with their errors
    path = folder / "config.json"
    top = _read_json_object(path)
    if not _MODEL_TYPES[top["model_type"]][1]:
        return None
    return text_config_from_dict(top.get("text_config") or {}, f"{path} (text_config)")


def read_hf_preprocessing(folder: str | os.PathLike) -> tuple[Preprocessing, bool]:
    """The folder's image preprocessing and whether it came from its ``preprocessor_config.json`` (False: the
    file is absent and the processor's transformers class defaults are used); see :func:`preprocessing_from_hf`."""
    _, _, pre, from_file = _read_hf_config(folder)
    return pre, from_file


def _read_json_object(path: Path) -> dict:
    try:
        top = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(top, dict):
        raise CheckpointError(f"{path}: expected a JSON object at the top")
    return top


def _read_hf_config(folder: str | os.PathLike) -> tuple[AnyConfig, str, Preprocessing, bool]:
    folder = Path(folder)
    path = folder / "config.json"
    if not path.is_file():
        raise CheckpointError(f"{folder}: no config.json (expected a Hugging Face folder saved with save_pretrained)")
    top = _read_json_object(path)
    model_type = top.get("model_type")
    if model_type not in _MODEL_TYPES:
        raise CheckpointError(
            f"{path}: model_type {model_type!r} is not a SigLIP vision model "
            f"(expected one of {', '.join(_MODEL_TYPES)})"
        )
    kind, full = _MODEL_TYPES[model_type]
    vision = (top.get("vision_config") or {}) if full else top
    where = f"{path} (vision_config)" if full else str(path)
    if full and not isinstance(vision, dict):
        raise CheckpointError(f"{path}: vision_config must be a JSON object, got {type(vision).__name__}")
    vision = dict(vision)
    pre_path = folder / "preprocessor_config.json"
    raw = _read_json_object(pre_path) if pre_path.is_file() else None
    if kind == "siglip2":
        vision.pop("max_num_patches", None)
        if raw is not None and raw.get("max_num_patches") is not None:
            vision["max_num_patches"] = raw["max_num_patches"]
    cfg = config_from_dict(kind, vision, where)
    return cfg, model_type, preprocessing_from_hf(raw, cfg, str(pre_path)), raw is not None


# ----------------------------------------------------------------------------------------------- init


def _layer_spec(d: int, f: int) -> Params:
    """One encoder layer (HF ``SiglipEncoderLayer``): PyTorch-default linears, LayerNorms at 1 / 0."""
    return {
        "layer_norm1": nn.norm_spec(d),
        "self_attn": {proj: nn.dense_spec(d, d) for proj in ("q_proj", "k_proj", "v_proj", "out_proj")},
        "layer_norm2": nn.norm_spec(d),
        "mlp": {"fc1": nn.dense_spec(d, f), "fc2": nn.dense_spec(f, d)},
    }


def param_spec(cfg: AnyConfig) -> Params:
    """Every parameter of ``cfg``'s tower as an :class:`jaxadapter.nn.Param`, at its HF key's path.

    Initialised like a fresh PyTorch module: linears and the FixRes patch conv at PyTorch's default
    (U(+-1/sqrt(fan_in)) for weight and bias), LayerNorms 1 / 0, positions N(0, 1/D) (HF's ``_init_weights``),
    the probe N(0, 1) (``torch.randn``), the MAP head's fused ``in_proj_bias`` 0 and its ``in_proj_weight``
    at the Linear default for fan-in D.
    """
    d, f, p, c = cfg.hidden_size, cfg.intermediate_size, cfg.patch_size, cfg.num_channels
    if isinstance(cfg, SiglipVisionConfig):
        patch = nn.conv_spec(p, p, c, d)
    else:
        patch = nn.dense_spec(p * p * c, d)
    spec = {
        "embeddings": {
            "patch_embedding": patch,
            "position_embedding": {"weight": nn.Param((cfg.num_positions, d), "normal", d**-0.5)},
        },
        "encoder": {"layers": [_layer_spec(d, f) for _ in range(cfg.num_hidden_layers)]},
        "post_layernorm": nn.norm_spec(d),
    }
    if cfg.vision_use_head:
        spec["head"] = {
            "probe": nn.Param((1, 1, d), "normal", 1.0),
            "attention": {
                "in_proj_weight": nn.Param((d, 3 * d), "torch_uniform"),
                "in_proj_bias": nn.Param((3 * d,), "zeros"),
                "out_proj": nn.dense_spec(d, d),
            },
            "layernorm": nn.norm_spec(d),
            "mlp": {"fc1": nn.dense_spec(d, f), "fc2": nn.dense_spec(f, d)},
        }
    return spec


def text_param_spec(cfg: SiglipTextConfig) -> Params:
    """Every parameter of the text tower at its HF key's path without ``text_model.``: ``embeddings``
    (``token_embedding/weight [V, D]``, ``position_embedding/weight [P, D]``, N(0, 1) like a fresh
    ``nn.Embedding``), ``encoder/layers/i`` (the vision tower's block), ``final_layer_norm``, ``head`` (a linear
    ``[D, projection_size]``)."""
    d = cfg.hidden_size
    return {
        "embeddings": {
            "token_embedding": {"weight": nn.Param((cfg.vocab_size, d), "normal", 1.0)},
            "position_embedding": {"weight": nn.Param((cfg.max_position_embeddings, d), "normal", 1.0)},
        },
        "encoder": {"layers": [_layer_spec(d, cfg.intermediate_size) for _ in range(cfg.num_hidden_layers)]},
        "final_layer_norm": nn.norm_spec(d),
        "head": nn.dense_spec(d, cfg.projection_size),
    }


#: Top-level keys of a converted folder's tree that are not the vision tower's: the text tower and the
#: full model's two contrastive scalars (each ``[1]``, as in the checkpoint).
TEXT_KEYS = ("text_model", "logit_scale", "logit_bias")


def model_param_shapes(cfg: AnyConfig, text_cfg: SiglipTextConfig | None) -> dict[str, tuple[int, ...]]:
    """Flat ``{path: shape}`` of a whole converted folder: the vision tower (:func:`param_shapes`) and, with a
    text config, ``text_model/...`` (:func:`text_param_spec`), ``logit_scale`` and ``logit_bias`` (``(1,)``)."""
    out = dict(param_shapes(cfg))
    if text_cfg is not None:
        out.update({f"text_model/{k}": v for k, v in nn.shapes(text_param_spec(text_cfg)).items()})
        out.update(logit_scale=(1,), logit_bias=(1,))
    return out


def param_shapes(cfg: AnyConfig) -> dict[str, tuple[int, ...]]:
    """Flat ``{path: shape}`` of :func:`param_spec` (the converter's target table)."""
    return nn.shapes(param_spec(cfg))


def abstract(cfg: AnyConfig):
    """The parameter tree as ``jax.ShapeDtypeStruct`` leaves (no memory), e.g. for ``jax.eval_shape``."""
    return nn.abstract(param_spec(cfg))


def init(key: jax.Array, cfg: AnyConfig) -> Params:
    """Random parameters from :func:`param_spec`, float32 (:func:`jaxadapter.nn.init`)."""
    return nn.init(key, param_spec(cfg))


# ---------------------------------------------------------------------------------------------- apply


def _mlp(p: Params, cfg: AnyConfig, x_btd: jax.Array) -> jax.Array:
    return nn.dense(p["fc2"], _ACTIVATIONS[cfg.hidden_act](nn.dense(p["fc1"], x_btd)))


def _key_mask(mask_bn: jax.Array | None) -> jax.Array | None:
    """``[B, N]`` validity -> ``[B, 1, 1, N]`` (broadcast over heads and queries)."""
    return None if mask_bn is None else mask_bn.astype(bool)[:, None, None, :]


def _self_attention(p: Params, cfg: AnyConfig, x_btd: jax.Array, mask_bn: jax.Array | None) -> jax.Array:
    """Multi-head self-attention with one fused q/k/v matmul; ``[B, T, D] -> [B, T, D]``.

    ``p`` holds HF's ``q_proj``/``k_proj``/``v_proj``/``out_proj``, or (prepared, see :func:`prepare`)
    ``qkv`` ``{weight [D, 3D], bias [3D]}`` in place of the first three.
    """
    b, t, d = x_btd.shape
    h = cfg.num_attention_heads
    qkv = p["qkv"] if "qkv" in p else _fuse_qkv(p)
    qkv_bt3hk = nn.dense(qkv, x_btd).reshape(b, t, 3, h, d // h)
    # each of q, k, v goes to [B, H, T, K] on its own: XLA then moves k once, straight to the [B, H, K, T] of q k^T
    q_bhtk, k_bhtk, v_bhtk = (qkv_bt3hk[:, :, i].transpose(0, 2, 1, 3) for i in range(3))
    dtype = nn.weight_dtype(qkv["weight"])
    out_bhtk = nn.attention(q_bhtk, k_bhtk, v_bhtk, (d // h) ** -0.5, _key_mask(mask_bn), dtype=dtype)
    return nn.dense(p["out_proj"], nn.merge_heads(out_bhtk))


def _fuse_qkv(p: Params, xp=jnp) -> Params:
    names = ("q_proj", "k_proj", "v_proj")
    return {
        "weight": xp.concatenate([p[n]["weight"] for n in names], axis=-1),
        "bias": xp.concatenate([p[n]["bias"] for n in names], axis=-1),
    }


def encoder_layer(p: Params, cfg: AnyConfig, x_btd: jax.Array, mask_bn: jax.Array | None = None) -> jax.Array:
    """One pre-LN block (HF ``SiglipEncoderLayer``): ``x + attn(ln1(x))``, then ``+ mlp(ln2(.))``.

    ``mask_bn`` (bool ``[B, N]``, True = real patch) hides padded keys; ``None`` attends everywhere.
    """
    eps = cfg.layer_norm_eps
    x_btd = x_btd + _self_attention(p["self_attn"], cfg, nn.layer_norm(p["layer_norm1"], x_btd, eps), mask_bn)
    return x_btd + _mlp(p["mlp"], cfg, nn.layer_norm(p["layer_norm2"], x_btd, eps))


def prepare(params: Params) -> Params:
    """The compute layout of a parameter tree: encoder layers stacked on a leading axis with q/k/v fused.

    ``{"embeddings", "encoder": {"stacked": {..., "self_attn": {"qkv", "out_proj"}}}, "post_layernorm",
    "head"}``. Works on numpy leaves (on the host, as :class:`SiglipBackbone` does once at load) and on JAX
    arrays or tracers.
    """
    layers = params["encoder"]["layers"]
    xp = np if all(isinstance(a, np.ndarray) for a in jax.tree_util.tree_leaves(layers)) else jnp
    fused = [dict(lp, self_attn={"qkv": _fuse_qkv(lp["self_attn"], xp), "out_proj": lp["self_attn"]["out_proj"]})
             for lp in layers]
    stacked = jax.tree_util.tree_map(lambda *xs: xp.stack(xs), *fused) if fused else None
    return dict(params, encoder={"stacked": stacked})


def with_precision(prepared: Params, precision: str) -> Params:
    """A (prepared or checkpoint-shaped) tree to compute in ``precision``: for ``"bf16"`` every matmul weight
    (patch embedding, q/k/v/out, MLPs, the MAP head's projections) becomes bfloat16, so those products run on
    bfloat16 operands with float32 accumulation (:mod:`jaxadapter.nn`); LayerNorms, biases, positions and
    the probe stay float32, and so do the residual stream, the attention logits and the softmax.
    ``"fp32"``: unchanged. Works on numpy leaves (cast on the host) and on JAX arrays."""
    dtype = nn.compute_dtype(precision)
    if dtype == jnp.float32:
        return prepared

    def cast(path, a):
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        matrix = (name.endswith("weight") and "norm" not in name and "position_embedding" not in name
                  and "token_embedding" not in name)  # embeddings are gathered, not multiplied
        if not matrix:
            return a
        return a.astype(dtype) if isinstance(a, np.ndarray) else jnp.asarray(a, dtype)

    return jax.tree_util.tree_map_with_path(cast, prepared)


def unprepare(prepared: Params) -> Params:
    """Inverse of :func:`prepare`: back to the checkpoint-mirroring tree (new arrays)."""
    stacked = prepared["encoder"]["stacked"]
    layers = []
    n = 0 if stacked is None else jax.tree_util.tree_leaves(stacked)[0].shape[0]
    for i in range(n):
        lp = jax.tree_util.tree_map(lambda a: a[i], stacked)
        w, bias = lp["self_attn"]["qkv"]["weight"], lp["self_attn"]["qkv"]["bias"]
        d = w.shape[0]
        attn = {f"{name}_proj": {"weight": w[:, j * d : (j + 1) * d], "bias": bias[j * d : (j + 1) * d]}
                for j, name in enumerate("qkv")}
        attn["out_proj"] = lp["self_attn"]["out_proj"]
        layers.append(dict(lp, self_attn=attn))
    return dict(prepared, encoder={"layers": layers})


def encoder(enc: Params, cfg: AnyConfig, x_btd: jax.Array, mask_bn: jax.Array | None = None) -> jax.Array:
    """All encoder layers: ``enc`` is ``params["encoder"]`` (``{"layers": [...]}``) or prepared (``{"stacked"}``).

    Prepared layers run under ``jax.lax.scan`` (one compiled body for any depth); a plain list is unrolled.
    """
    if "stacked" in enc:
        if enc["stacked"] is None:
            return x_btd

        def body(x, p):
            return encoder_layer(p, cfg, x, mask_bn), None

        x_btd, _ = jax.lax.scan(body, x_btd, enc["stacked"])
        return x_btd
    for lp in enc["layers"]:
        x_btd = encoder_layer(lp, cfg, x_btd, mask_bn)
    return x_btd


def map_head(p: Params, cfg: AnyConfig, x_btd: jax.Array, mask_bn: jax.Array | None = None) -> jax.Array:
    """Multi-head attention pooling (HF ``SiglipMultiheadAttentionPoolingHead``): ``[B, N, D] -> [B, D]``.

    A learned probe attends over the tokens (PyTorch ``nn.MultiheadAttention`` with a fused input
    projection, padding hidden as ``key_padding_mask``), then a residual ``LN -> MLP``.
    """
    b, n, d = x_btd.shape
    h = cfg.num_attention_heads
    att = p["attention"]
    w_q, w_kv = att["in_proj_weight"][:, :d], att["in_proj_weight"][:, d:]
    b_q, b_kv = att["in_proj_bias"][:d], att["in_proj_bias"][d:]
    dtype = nn.weight_dtype(w_q)
    q_1d = nn.matmul(p["probe"][0], w_q, dtype) + b_q
    kv_bn2hk = (nn.matmul(x_btd, w_kv, dtype) + b_kv).reshape(b, n, 2, h, d // h)
    k_bhnk, v_bhnk = (kv_bn2hk[:, :, i].transpose(0, 2, 1, 3) for i in range(2))
    q_bh1k = jnp.broadcast_to(q_1d.reshape(1, h, 1, d // h), (b, h, 1, d // h))
    out_bh1k = nn.attention(q_bh1k, k_bhnk, v_bhnk, (d // h) ** -0.5, _key_mask(mask_bn), dtype=dtype)
    y_bd = nn.dense(att["out_proj"], out_bh1k.reshape(b, d))
    return y_bd + _mlp(p["mlp"], cfg, nn.layer_norm(p["layernorm"], y_bd, cfg.layer_norm_eps))


def _patchify(x_bhwc: jax.Array, p: int) -> jax.Array:
    """``[B, H, W, C] -> [B, (H/p)*(W/p), p*p*C]``, patches row-major, each in ``(py, px, c)`` order."""
    b, hh, ww, c = x_bhwc.shape
    gh, gw = hh // p, ww // p
    x = x_bhwc[:, : gh * p, : gw * p].reshape(b, gh, p, gw, p, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, gh * gw, p * p * c)


def embed_fixres(params: Params, cfg: SiglipVisionConfig, pixels_bhwc: jax.Array) -> jax.Array:
    """HF ``SiglipVisionEmbeddings``: stride-p conv (as a patch matmul) plus learned positions -> ``[B, N, D]``."""
    p = cfg.patch_size
    emb = params["embeddings"]
    w_kd = emb["patch_embedding"]["weight"].reshape(p * p * cfg.num_channels, cfg.hidden_size)
    x_bnd = nn.matmul(_patchify(pixels_bhwc, p), w_kd, nn.weight_dtype(w_kd)) + emb["patch_embedding"]["bias"]
    return x_bnd + emb["position_embedding"]["weight"][None]


def _tower(params: Params, cfg: AnyConfig, x_bnd: jax.Array, mask_bn):
    x_bnd = encoder(params["encoder"], cfg, x_bnd, mask_bn)
    last_bnd = nn.layer_norm(params["post_layernorm"], x_bnd, cfg.layer_norm_eps)
    pooled_bd = map_head(params["head"], cfg, last_bnd, mask_bn) if cfg.vision_use_head else None
    return last_bnd, pooled_bd


def _check_pixels(cfg: SiglipVisionConfig, pixels_bhwc) -> None:
    s = cfg.image_size
    if pixels_bhwc.ndim != 4 or tuple(pixels_bhwc.shape[1:]) != (s, s, cfg.num_channels):
        raise FrameError(
            f"SigLIP pixels must be [B, {s}, {s}, {cfg.num_channels}] (image_size {s}); got {tuple(pixels_bhwc.shape)}"
        )


@functools.partial(jax.jit, static_argnums=1)
def _apply_jit(params, cfg, pixels_bhwc):
    return _tower(params, cfg, embed_fixres(params, cfg, pixels_bhwc), None)


def apply(params: Params, cfg: SiglipVisionConfig, pixels_bhwc: jax.Array) -> tuple[jax.Array, jax.Array | None]:
    """FixRes forward (HF ``SiglipVisionModel``), jitted.

    ``pixels_bhwc``: float ``[B, S, S, C]`` already normalised to [-1, 1] (S = ``image_size``).
    Returns ``(last_hidden_state [B, N, D], pooled [B, D])``; ``pooled`` is None without a head.
    """
    _check_pixels(cfg, pixels_bhwc)
    return _apply_jit(params, cfg, jnp.asarray(pixels_bhwc, jnp.float32))


# ------------------------------------------------------------------------------------------ text tower


class TokenError(JaxAdapterError, ValueError):
    """Token ids (or their attention mask) handed to the text tower have the wrong type, shape or range."""


def embed_text(params: Params, cfg: SiglipTextConfig, ids_bt: jax.Array) -> jax.Array:
    """HF ``SiglipTextEmbeddings``: token embedding plus the first ``T`` learned positions -> ``[B, T, D]``."""
    emb = params["embeddings"]
    t = ids_bt.shape[1]
    return jnp.take(emb["token_embedding"]["weight"], ids_bt, axis=0) + emb["position_embedding"]["weight"][None, :t]


def _text_tower(params: Params, cfg: SiglipTextConfig, ids_bt, mask_bt):
    x_btd = encoder(params["encoder"], cfg, embed_text(params, cfg, ids_bt), mask_bt)
    last_btd = nn.layer_norm(params["final_layer_norm"], x_btd, cfg.layer_norm_eps)
    # SigLIP pools the LAST position whatever it holds (trained with padding="max_length": a pad token).
    return last_btd, nn.dense(params["head"], last_btd[:, -1])


_text_jit = jax.jit(_text_tower, static_argnums=1)


def _check_ids(cfg: SiglipTextConfig, ids_bt, mask_bt) -> tuple[np.ndarray, np.ndarray | None]:
    ids = np.asarray(ids_bt)
    if ids.ndim == 1:
        ids = ids[None]
    if ids.ndim != 2 or ids.shape[1] < 1 or not np.issubdtype(ids.dtype, np.integer):
        raise TokenError(f"token ids must be integers [B, T] (T >= 1); got {ids.dtype} {tuple(np.shape(ids_bt))}")
    if ids.shape[1] > cfg.max_position_embeddings:
        raise TokenError(f"{ids.shape[1]} tokens per text, but the text tower has max_position_embeddings "
                         f"{cfg.max_position_embeddings}")
    if ids.size and (ids.min() < 0 or ids.max() >= cfg.vocab_size):
        raise TokenError(f"token id {int(ids.min() if ids.min() < 0 else ids.max())} is outside the vocabulary "
                         f"(vocab_size {cfg.vocab_size})")
    if mask_bt is None:
        return ids.astype(np.int32), None
    mask = np.asarray(mask_bt)
    if mask.ndim == 1:
        mask = mask[None]
    if mask.shape != ids.shape or not (np.issubdtype(mask.dtype, np.integer) or mask.dtype == bool):
        raise TokenError(f"attention_mask must be 0/1 integers or booleans shaped like the ids {ids.shape}; "
                         f"got {mask.dtype} {tuple(mask.shape)}")
    if not np.isin(mask, (0, 1)).all():
        raise TokenError("attention_mask must hold only 0 (padding) and 1 (a real token)")
    if len(mask) and not mask.any(axis=1).all():
        raise TokenError("attention_mask has a text with no real token (a row of zeros)")
    return ids.astype(np.int32), mask.astype(bool)


def apply_text(params: Params, cfg: SiglipTextConfig, ids_bt, attention_mask_bt=None) -> tuple[jax.Array, jax.Array]:
    """Text forward (HF ``SiglipTextModel`` = ``Siglip2TextModel``), jitted.

    ``params``: the text tower's tree (a converted folder's ``text_model`` subtree, checkpoint-shaped or
    :func:`prepare`-d); ``ids_bt``: int ``[B, T]`` token ids, ``T <= max_position_embeddings`` (SigLIP's
    tokenizers pad to 64 with ``padding="max_length"``, how the checkpoints were trained and used);
    ``attention_mask_bt``: optional 0/1 ``[B, T]``; as in transformers it only hides padded keys from every
    query (the encoder is bidirectional), and the pooled token is still the last one. Returns
    ``(last_hidden_state [B, T, D], pooled [B, projection_size])`` (HF's ``pooler_output``: ``head`` of the
    last position after ``final_layer_norm``).
    """
    ids, mask = _check_ids(cfg, ids_bt, attention_mask_bt)
    return _text_jit(params, cfg, jnp.asarray(ids), None if mask is None else jnp.asarray(mask))


def logits_per_text(text_embeds_bd, image_embeds_bd, logit_scale, logit_bias) -> jax.Array:
    """The full model's similarity (HF ``SiglipModel.forward``): both embeddings L2-normalised, then
    ``text @ image.T * exp(logit_scale) + logit_bias`` -> ``[B_text, B_image]`` (``sigmoid`` of it is the
    probability that a text matches an image; ``logits_per_image`` is its transpose)."""
    t = jnp.asarray(text_embeds_bd, jnp.float32)
    i = jnp.asarray(image_embeds_bd, jnp.float32)
    t = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    i = i / jnp.linalg.norm(i, axis=-1, keepdims=True)
    scale, bias = (jnp.asarray(v, jnp.float32).reshape(()) for v in (logit_scale, logit_bias))
    return jnp.matmul(t, i.T, precision=jax.lax.Precision.HIGHEST) * jnp.exp(scale) + bias


# --------------------------------------------------------------------------------------------- NaFlex


def _aa_bilinear_weights(out_size: int, in_size: int) -> np.ndarray:
    """``[out, in]`` weights of ``F.interpolate(mode="bilinear", antialias=True, align_corners=False)`` on one axis.

    PyTorch's antialiased kernel (``upsample_bilinear2d_aa``) is a triangle filter whose support grows with
    the downscale factor (``max(scale, 1)``), centred at ``(i + 0.5) * scale - 0.5`` in source pixels, each
    row normalised to sum 1. Upscaling (support 1) reduces to ordinary bilinear with edge clamping.
    """
    scale = in_size / out_size
    support = max(scale, 1.0)
    center_o = (np.arange(out_size, dtype=np.float64) + 0.5) * scale - 0.5
    w_oi = np.clip(1.0 - np.abs(np.arange(in_size, dtype=np.float64)[None, :] - center_o[:, None]) / support, 0.0, None)
    return w_oi / w_oi.sum(axis=1, keepdims=True)


def position_resize_weights(spatial_shapes_b2, grid: int, max_len: int) -> np.ndarray:
    """``[B, max_len, grid*grid]`` float32 matrices that resize the position grid to each image's patch grid.

    Row ``i*w + j`` of image ``b`` (``h, w = spatial_shapes[b]``) holds the antialiased-bilinear weights of
    output position ``(i, j)``; rows past ``h*w`` (padding) repeat row 0, as HF's
    ``resize_positional_embeddings`` does. Computed in numpy, outside jit, once per distinct shape.
    """
    shapes = np.asarray(spatial_shapes_b2, dtype=np.int64).reshape(-1, 2)
    out = np.zeros((len(shapes), max_len, grid * grid), np.float32)
    for b, (h, w) in enumerate(shapes):
        out[b] = _resize_matrix(int(h), int(w), grid, max_len)
    return out


@functools.lru_cache(maxsize=64)
def _resize_matrix(h: int, w: int, grid: int, max_len: int) -> np.ndarray:
    if h <= 0 or w <= 0 or h * w > max_len:
        raise FrameError(f"spatial shape ({h}, {w}) must be positive and hold at most {max_len} patches")
    m = np.einsum("ia,jb->ijab", _aa_bilinear_weights(h, grid), _aa_bilinear_weights(w, grid)).reshape(h * w, grid * grid)
    full = np.empty((max_len, grid * grid), np.float32)
    full[: h * w] = m
    full[h * w :] = m[0]
    full.setflags(write=False)
    return full


def embed_naflex(params: Params, cfg: Siglip2VisionConfig, patches_bnp: jax.Array, pos_weights_bnk: jax.Array) -> jax.Array:
    """HF ``Siglip2VisionEmbeddings``: linear patch embedding plus resized positions -> ``[B, N, D]``.

    ``pos_weights_bnk`` comes from :func:`position_resize_weights` (``K = num_patches``).
    """
    emb = params["embeddings"]
    x_bnd = nn.dense(emb["patch_embedding"], patches_bnp)
    return x_bnd + jnp.matmul(pos_weights_bnk, emb["position_embedding"]["weight"])


@functools.partial(jax.jit, static_argnums=1)
def _apply_naflex_jit(params, cfg, patches_bnp, pos_weights_bnk, mask_bn):
    return _tower(params, cfg, embed_naflex(params, cfg, patches_bnp, pos_weights_bnk), mask_bn)


def apply_naflex(
    params: Params, cfg: Siglip2VisionConfig, patches_bnp, spatial_shapes_b2, mask_bn
) -> tuple[jax.Array, jax.Array | None]:
    """NaFlex forward (HF ``Siglip2VisionModel``), jitted.

    ``patches_bnp``: float ``[B, N, p*p*C]`` in ``(py, px, c)`` order (HF's ``pixel_values``);
    ``spatial_shapes_b2``: int ``[B, 2]`` patch rows and columns per image (concrete, not traced);
    ``mask_bn``: ``[B, N]`` 1 for real patches, 0 for padding (HF's ``pixel_attention_mask``).
    Returns ``(last_hidden_state [B, N, D], pooled [B, D])``; ``pooled`` is None without a head.
    """
    patches_bnp = jnp.asarray(patches_bnp, jnp.float32)
    p = cfg.patch_size
    if patches_bnp.ndim != 3 or patches_bnp.shape[-1] != p * p * cfg.num_channels:
        raise FrameError(f"NaFlex patches must be [B, N, {p * p * cfg.num_channels}]; got {tuple(patches_bnp.shape)}")
    b, n, _ = patches_bnp.shape
    mask_bn = jnp.asarray(mask_bn)
    if mask_bn.shape != (b, n):
        raise FrameError(f"NaFlex mask must be [B, N] = {(b, n)} like the patches; got {tuple(mask_bn.shape)}")
    pos = position_resize_weights(spatial_shapes_b2, cfg.grid, n)
    if pos.shape[0] != b:
        raise FrameError(f"spatial_shapes holds {pos.shape[0]} images but the patches {b}")
    return _apply_naflex_jit(params, cfg, patches_bnp, pos, mask_bn.astype(bool))


# ----------------------------------------------------------------------------------------- preprocessing


def _check_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim == 3:
        frames = frames[None]
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise FrameError(f"frames must be uint8 RGB [T, H, W, 3]; got {frames.dtype} {tuple(frames.shape)}")
    if frames.shape[1] < 1 or frames.shape[2] < 1:
        raise FrameError(f"frames have no pixels: shape {tuple(frames.shape)}")
    return frames


#: PIL's resampling filters by the codes HF's processors store in ``resample`` (``PILImageResampling``, which
#: is ``PIL.Image.Resampling``); every one of them is accepted by the PIL processors, so every one is reproduced.
RESAMPLE = {0: "nearest", 1: "lanczos", 2: "bilinear", 3: "bicubic", 4: "box", 5: "hamming"}
_RESAMPLE_CODE = {name: code for code, name in RESAMPLE.items()}

#: The image processors reproduced, by the ``image_processor_type`` a folder names, and the model kind each
#: serves. transformers 5 saves its PIL backend (``SiglipImageProcessorPil``) under the name without ``Pil``,
#: which is also what transformers 4's PIL processors wrote.
PROCESSOR_KINDS = {
    "SiglipImageProcessor": "siglip",
    "SiglipImageProcessorPil": "siglip",
    "Siglip2ImageProcessor": "siglip2",
    "Siglip2ImageProcessorPil": "siglip2",
}
_PROCESSOR_OF = {"siglip": "SiglipImageProcessor", "siglip2": "Siglip2ImageProcessor"}
# preprocessor_config.json keys that change no pixel of an RGB frame (names, the output format).
_INERT_KEYS = {"image_processor_type", "processor_class", "feature_extractor_type", "return_tensors", "data_format",
               "input_data_format", "device", "do_convert_rgb"}
_COMMON_KEYS = {"do_resize", "resample", "do_rescale", "rescale_factor", "do_normalize", "image_mean", "image_std",
                "do_center_crop", "do_pad"}
_KIND_KEYS = {"siglip": {"size"}, "siglip2": {"max_num_patches", "patch_size"}}


@dataclass(frozen=True)
class Preprocessing:
    """What Hugging Face's PIL image processor does to a uint8 RGB frame before the tower (one per backbone).

    ``processor`` is ``"SiglipImageProcessor"`` (FixRes: resize to ``size`` = (height, width), aspect ratio not
    kept) or ``"Siglip2ImageProcessor"`` (NaFlex: resize to :func:`naflex_size` for ``patch_size`` and
    ``max_num_patches``; ``size`` is None). Then, as ``transformers.image_transforms`` does it:
    ``x = float32(float64(x) * rescale_factor)`` when ``do_rescale``, ``x = (x - mean) / std`` in float32 when
    ``do_normalize``. The defaults are ``SiglipImageProcessorPil``'s class defaults (transformers 5).
    """

    processor: str = "SiglipImageProcessor"
    do_resize: bool = True
    size: tuple[int, int] | None = (224, 224)
    resample: str = "bicubic"
    do_rescale: bool = True
    rescale_factor: float = 1 / 255
    do_normalize: bool = True
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    do_convert_rgb: bool | None = True
    max_num_patches: int | None = None
    patch_size: int | None = None

    def to_dict(self) -> dict:
        """The JSON form (``config.json``'s ``preprocessing``, the feature-cache manifest)."""
        d = dataclasses.asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict, where: str) -> Preprocessing:
        """Inverse of :meth:`to_dict` (every field present; a converted folder's record)."""
        if not isinstance(d, dict) or set(d) != {f.name for f in dataclasses.fields(cls)}:
            raise CheckpointError(f"{where}: preprocessing must name exactly {', '.join(f.name for f in dataclasses.fields(cls))}")
        d = dict(d)
        for k in ("size", "image_mean", "image_std"):
            if d[k] is not None:
                d[k] = tuple(d[k])
        pre = cls(**d)
        _check_preprocessing(pre, where)
        return pre

    @property
    def kind(self) -> str:
        return PROCESSOR_KINDS[self.processor]

    @property
    def pil_filter(self) -> int:
        return _RESAMPLE_CODE[self.resample]

    def pixel_table(self) -> np.ndarray:
        """float32 ``[256, 3]``: the processor's value for each uint8 level of each channel, computed with HF's
        own operations and dtypes, so looking it up inside the jitted encoder gives HF's pixels bit for bit."""
        x = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1)
        if self.do_rescale:  # image_transforms.rescale: upcast to float64, multiply, back to float32
            x = (x.astype(np.float64) * self.rescale_factor).astype(np.float32)
        if self.do_normalize:  # image_transforms.normalize: float32 image, float32 mean and std
            x = x.astype(np.float32)
            x = (x - np.array(self.image_mean, np.float32)) / np.array(self.image_std, np.float32)
        return np.ascontiguousarray(x, np.float32)

    def describe(self) -> str:
        """One line for the converter's summary: ``SiglipImageProcessor: bicubic to 224x224, x/255, (x-0.5)/0.5``."""
        if not self.do_resize:
            what = "no resize"
        elif self.size is not None:
            what = f"{self.resample} to {self.size[0]}x{self.size[1]}"
        else:
            what = f"{self.resample}, aspect kept, <= {self.max_num_patches} patches of {self.patch_size}"
        steps = [what]
        if self.do_rescale:
            steps.append("x/255" if self.rescale_factor == 1 / 255 else f"x*{self.rescale_factor:g}")
        if self.do_normalize:
            steps.append(f"(x-{_nums(self.image_mean)})/{_nums(self.image_std)}")
        return f"{self.processor}: " + ", ".join(steps)


def _nums(v) -> str:
    return f"{v[0]:g}" if len(set(v)) == 1 else "[" + ",".join(f"{x:g}" for x in v) + "]"


def default_preprocessing(cfg: AnyConfig) -> Preprocessing:
    """The transformers class defaults of ``cfg``'s processor (``SiglipImageProcessorPil`` for FixRes,
    ``Siglip2ImageProcessorPil`` for NaFlex), with the size (FixRes) or patch size and budget (NaFlex) of the
    model itself, which is what a processor for that model must use."""
    if isinstance(cfg, SiglipVisionConfig):
        return Preprocessing(size=(cfg.image_size, cfg.image_size))
    return Preprocessing(processor="Siglip2ImageProcessor", size=None, resample="bilinear", do_convert_rgb=None,
                         max_num_patches=cfg.max_num_patches, patch_size=cfg.patch_size)


def demo_folder_config(cfg: AnyConfig | None = None) -> dict:
    """``config.json`` of the demo's random tower (``train.py``'s ``weights/demo-siglip2``, the recipe's):
    ``cfg`` (:func:`demo_config` by default) with SiglipImageProcessor's defaults but a bilinear resize, the
    filter SigLIP2's NaFlex processor uses, at less than half the bicubic filter's cost per 640x360 frame."""
    cfg = demo_config() if cfg is None else cfg
    pre = dataclasses.replace(default_preprocessing(cfg), resample="bilinear")
    return dict(config_to_dict(cfg), preprocessing=pre.to_dict(),
                preprocessing_from="the demo: SiglipImageProcessor's defaults with a bilinear resize")


def _check_preprocessing(pre: Preprocessing, where: str) -> None:
    if pre.processor not in PROCESSOR_KINDS:
        raise UnsupportedPreprocessorError(
            f"{where}: image processor {pre.processor!r} cannot be reproduced (known: {', '.join(PROCESSOR_KINDS)})")
    if pre.resample not in _RESAMPLE_CODE:
        raise CheckpointError(f"{where}: resample {pre.resample!r} is not a PIL filter ({', '.join(_RESAMPLE_CODE)})")
    if (pre.size is None) != (pre.kind == "siglip2"):
        raise CheckpointError(f"{where}: {pre.processor} {'takes no' if pre.kind == 'siglip2' else 'needs a'} size")
    if pre.kind == "siglip2" and not all(isinstance(v, int) and v > 0 for v in (pre.max_num_patches, pre.patch_size)):
        raise CheckpointError(f"{where}: {pre.processor} needs positive integers max_num_patches and patch_size")
    if pre.do_normalize and (len(pre.image_mean) != 3 or len(pre.image_std) != 3 or 0 in pre.image_std):
        raise CheckpointError(f"{where}: image_mean and image_std must be 3 numbers each, std non-zero")


def _flag(raw: dict, key: str, default, where: str):
    """A ``do_*`` value as HF's processor uses it: absent -> class default, null -> off (a falsy flag)."""
    if key not in raw:
        return default
    v = raw[key]
    if v is not None and not isinstance(v, bool):
        raise CheckpointError(f"{where}: {key} must be true, false or null, got {v!r}")
    return bool(v)


def _triple(raw: dict, key: str, default, where: str) -> tuple[float, float, float]:
    v = raw.get(key, default)
    v = [v] * 3 if isinstance(v, (int, float)) and not isinstance(v, bool) else v
    if not isinstance(v, (list, tuple)) or len(v) != 3 or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise CheckpointError(f"{where}: {key} must be a number or 3 numbers, got {v!r}")
    return tuple(float(x) for x in v)


def preprocessing_from_hf(raw: dict | None, cfg: AnyConfig, where: str) -> Preprocessing:
    """A ``preprocessor_config.json`` (parsed) for the model ``cfg`` -> :class:`Preprocessing`.

    ``None`` (no file) gives :func:`default_preprocessing`. Keys it does not know are named in a warning; an
    ``image_processor_type`` it cannot reproduce (a torchvision ``...Fast`` processor, another family) raises
    :class:`~jaxadapter.errors.UnsupportedPreprocessorError`; values HF's processor would apply but that do
    not fit the model (a size other than ``image_size``, another patch size, a center crop) raise
    :class:`~jaxadapter.errors.CheckpointError` naming the key.
    """
    kind = KIND_OF[type(cfg)]
    base = default_preprocessing(cfg)
    if raw is None:
        return base
    if not isinstance(raw, dict):
        raise CheckpointError(f"{where}: expected a JSON object at the top")
    ptype = raw.get("image_processor_type", base.processor)
    if ptype not in PROCESSOR_KINDS:
        raise UnsupportedPreprocessorError(
            f"{where}: image_processor_type {ptype!r} cannot be reproduced: jaxadapter reproduces transformers' PIL "
            f"processors {', '.join(PROCESSOR_KINDS)} (a ...Fast processor resizes with torchvision, other pixels)")
    if PROCESSOR_KINDS[ptype] != kind:
        raise CheckpointError(f"{where}: image_processor_type {ptype} is for {PROCESSOR_KINDS[ptype]} models, "
                              f"but config.json describes a {kind} model")
    unknown = sorted(set(raw) - _INERT_KEYS - _COMMON_KEYS - _KIND_KEYS[kind])
    if unknown:
        warnings.warn(f"{where}: ignoring keys this converter does not know: {', '.join(unknown)}", stacklevel=3)
    for key in ("do_center_crop", "do_pad"):
        if raw.get(key):
            raise UnsupportedPreprocessorError(f"{where}: {key} is true; {ptype} as reproduced here neither crops nor pads")
    resample = raw.get("resample", base.pil_filter)
    resample = _RESAMPLE_CODE["bilinear"] if resample is None else resample  # PilBackend.resize's fallback
    if isinstance(resample, bool) or resample not in RESAMPLE:
        raise CheckpointError(f"{where}: resample {resample!r} is not a PIL filter code "
                              f"({', '.join(f'{c} {n}' for c, n in RESAMPLE.items())})")
    values = dict(
        processor=_PROCESSOR_OF[kind], resample=RESAMPLE[resample],
        do_resize=_flag(raw, "do_resize", base.do_resize, where),
        do_rescale=_flag(raw, "do_rescale", base.do_rescale, where),
        do_normalize=_flag(raw, "do_normalize", base.do_normalize, where),
        do_convert_rgb=raw.get("do_convert_rgb", base.do_convert_rgb),
    )
    scale = raw.get("rescale_factor", base.rescale_factor)
    if values["do_rescale"] and (isinstance(scale, bool) or not isinstance(scale, (int, float))):
        raise CheckpointError(f"{where}: rescale_factor must be a number, got {scale!r}")
    values["rescale_factor"] = float(scale) if isinstance(scale, (int, float)) else base.rescale_factor
    for key in ("image_mean", "image_std"):
        values[key] = _triple(raw, key, getattr(base, key), where) if values["do_normalize"] else getattr(base, key)
    if kind == "siglip":
        values["size"] = _hf_size(raw.get("size"), cfg, where) if values["do_resize"] else base.size
    else:
        for key in ("max_num_patches", "patch_size"):
            v = raw.get(key, getattr(base, key))
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise CheckpointError(f"{where}: {key} must be a positive integer, got {v!r}")
            values[key] = v
        if values["patch_size"] != cfg.patch_size:
            raise CheckpointError(f"{where}: patch_size {values['patch_size']} but the model's patch_size is "
                                  f"{cfg.patch_size} (the patches would not fit its patch embedding)")
    pre = dataclasses.replace(base, **values)
    _check_preprocessing(pre, where)
    return pre


def _hf_size(size, cfg: SiglipVisionConfig, where: str) -> tuple[int, int]:
    s = cfg.image_size
    if size is None:
        return (s, s)
    if not isinstance(size, dict) or set(size) != {"height", "width"}:
        raise UnsupportedPreprocessorError(
            f"{where}: size {size!r}: only {{'height': H, 'width': W}} is reproduced (SiglipImageProcessor's form)")
    if (size["height"], size["width"]) != (s, s):
        raise CheckpointError(f"{where}: size {size['height']}x{size['width']} but the model's image_size is "
                              f"{s} (its position embedding holds {cfg.grid}x{cfg.grid} patches)")
    return (s, s)


def resize_frames(frames_thwc: np.ndarray, height: int, width: int, resample: str = "bilinear") -> np.ndarray:
    """uint8 ``[T, H, W, 3] -> [T, height, width, 3]`` with Pillow's ``resample`` filter (a name of
    :data:`RESAMPLE`), exactly as HF's PIL image processors call it (``Image.resize``, ``reducing_gap=None``)."""
    frames_thwc = _check_frames(frames_thwc)
    t, h, w, _ = frames_thwc.shape
    if resample not in _RESAMPLE_CODE:
        raise FrameError(f"resample {resample!r} is not a PIL filter ({', '.join(_RESAMPLE_CODE)})")
    if (h, w) == (height, width):  # Pillow returns a copy then
        return frames_thwc
    out = np.empty((t, height, width, 3), np.uint8)
    for i in range(t):
        img = PIL.Image.fromarray(frames_thwc[i])
        out[i] = np.asarray(img.resize((width, height), resample=_RESAMPLE_CODE[resample], reducing_gap=None))
    return out


def normalize(frames_u8, table=None):
    """uint8 -> float32 pixels: ``table[x, c]`` (``[256, 3]``, :meth:`Preprocessing.pixel_table`), by default
    SigLIP's ``(x / 255 - 0.5) / 0.5``; on numpy and inside jit. The last axis must end in whole RGB triples."""
    xp = jnp if isinstance(frames_u8, jax.Array) or isinstance(table, jax.Array) else np
    table = Preprocessing().pixel_table() if table is None else table
    channel = xp.arange(frames_u8.shape[-1]) % 3  # (..., c) and NaFlex's (py, px, c) rows alike
    return xp.asarray(table)[frames_u8.astype(xp.int32), channel]


def _resize_for(frames_thwc: np.ndarray, cfg: AnyConfig, pre: Preprocessing) -> np.ndarray:
    """The processor's resize of same-sized frames (none when ``do_resize`` is off: the sizes must fit then)."""
    t, h, w, _ = frames_thwc.shape
    if isinstance(cfg, SiglipVisionConfig):
        th, tw = pre.size if pre.do_resize else (cfg.image_size, cfg.image_size)
    elif pre.do_resize:
        th, tw = naflex_size(h, w, cfg.patch_size, cfg.max_num_patches)
    else:
        p = cfg.patch_size
        th, tw = h, w
        if h % p or w % p or (h // p) * (w // p) > cfg.max_num_patches:
            raise FrameError(f"frames of {h}x{w}: this processor does not resize (do_resize false), so they must be "
                             f"multiples of {p} with at most {cfg.max_num_patches} patches")
    if not pre.do_resize:
        if (h, w) != (th, tw):
            raise FrameError(f"frames of {h}x{w}: this processor does not resize (do_resize false); give {th}x{tw}")
        return frames_thwc
    return resize_frames(frames_thwc, th, tw, pre.resample)


def preprocess_fixres(frames_thwc: np.ndarray, cfg: SiglipVisionConfig, preprocessing: Preprocessing | None = None):
    """uint8 ``[T, H, W, 3]`` -> float32 ``[T, S, S, 3]``, HF's ``pixel_values`` (channels last), for :func:`apply`.

    ``preprocessing`` defaults to :func:`default_preprocessing` (``SiglipImageProcessorPil``'s defaults).
    """
    pre = default_preprocessing(cfg) if preprocessing is None else preprocessing
    return normalize(_resize_for(_check_frames(frames_thwc), cfg, pre), pre.pixel_table())


def naflex_size(height: int, width: int, patch_size: int, max_num_patches: int, eps: float = 1e-5) -> tuple[int, int]:
    """HF's ``get_image_size_for_max_num_patches``: the largest aspect-keeping size within the patch budget.

    Binary search on the scale; each side is rounded up to a multiple of ``patch_size`` (at least one patch).
    """

    def side(scale: float, size: int) -> int:
        return max(patch_size, math.ceil(size * scale / patch_size) * patch_size)

    lo, hi = eps / 10, 100.0
    while hi - lo >= eps:
        mid = (lo + hi) / 2
        if (side(mid, height) / patch_size) * (side(mid, width) / patch_size) <= max_num_patches:
            lo = mid
        else:
            hi = mid
    return side(lo, height), side(lo, width)


def _patches(x_thwc: np.ndarray, p: int) -> np.ndarray:
    t, h, w, c = x_thwc.shape
    return x_thwc.reshape(t, h // p, p, w // p, p, c).transpose(0, 1, 3, 2, 4, 5).reshape(t, (h // p) * (w // p), p * p * c)


def preprocess_naflex(
    frames_thwc: np.ndarray, cfg: Siglip2VisionConfig, max_num_patches: int | None = None, pad: bool = True,
    preprocessing: Preprocessing | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """uint8 ``[T, H, W, 3]`` (one size) -> ``(patches [T, N, p*p*3], spatial_shapes [T, 2], mask [T, N])``.

    Like HF's ``Siglip2ImageProcessorPil``: resize to :func:`naflex_size` with the processor's filter, rescale
    and normalise, patchify in ``(py, px, c)`` order, and (``pad=True``) zero-pad to ``N = max_num_patches``
    with mask 0; ``pad=False`` gives ``N = h*w``. For images of different sizes, call once per image and stack.
    """
    frames_thwc = _check_frames(frames_thwc)
    pre = default_preprocessing(cfg) if preprocessing is None else preprocessing
    if max_num_patches is not None:
        cfg = dataclasses.replace(cfg, max_num_patches=max_num_patches)
    p, t = cfg.patch_size, len(frames_thwc)
    x = _resize_for(frames_thwc, cfg, pre)
    gh, gw = x.shape[1] // p, x.shape[2] // p
    patches = normalize(_patches(x, p), pre.pixel_table())
    n = cfg.max_num_patches if pad else gh * gw
    out = np.zeros((t, n, p * p * 3), np.float32)
    out[:, : gh * gw] = patches
    mask = np.zeros((t, n), np.int32)
    mask[:, : gh * gw] = 1
    return out, np.tile(np.array([[gh, gw]], np.int64), (t, 1)), mask


# ------------------------------------------------------------------------------------------- converter


_PREFIX = "vision_model."


def _linear_t(a: np.ndarray) -> np.ndarray:
    return a.T


def _same(a: np.ndarray) -> np.ndarray:
    return a


def _oihw_to_hwio(a: np.ndarray) -> np.ndarray:
    return a.transpose(2, 3, 1, 0) if a.ndim == 4 else a


def _rule_for(kind: str):
    """Map a HF key (``vision_model.`` stripped) to ``(tree path, transform)``: the whole table is here."""
    patch_weight = _oihw_to_hwio if kind == "siglip" else _linear_t
    table = [
        (r"embeddings\.patch_embedding\.weight", patch_weight),
        (r"embeddings\.patch_embedding\.bias", _same),
        (r"embeddings\.position_embedding\.weight", _same),
        (r"encoder\.layers\.\d+\.layer_norm[12]\.(weight|bias)", _same),
        (r"encoder\.layers\.\d+\.self_attn\.(q|k|v|out)_proj\.weight", _linear_t),
        (r"encoder\.layers\.\d+\.self_attn\.(q|k|v|out)_proj\.bias", _same),
        (r"encoder\.layers\.\d+\.mlp\.fc[12]\.weight", _linear_t),
        (r"encoder\.layers\.\d+\.mlp\.fc[12]\.bias", _same),
        (r"post_layernorm\.(weight|bias)", _same),
        (r"head\.probe", _same),
        (r"head\.attention\.in_proj_weight", _linear_t),
        (r"head\.attention\.in_proj_bias", _same),
        (r"head\.attention\.out_proj\.weight", _linear_t),
        (r"head\.attention\.out_proj\.bias", _same),
        (r"head\.layernorm\.(weight|bias)", _same),
        (r"head\.mlp\.fc[12]\.weight", _linear_t),
        (r"head\.mlp\.fc[12]\.bias", _same),
    ]
    compiled = [(re.compile(pat), fn) for pat, fn in table]

    def rule(key: str):
        short = key[len(_PREFIX) :] if key.startswith(_PREFIX) else key
        for pat, fn in compiled:
            if pat.fullmatch(short):
                return short.replace(".", "/"), fn
        return None

    return rule


_TEXT_PREFIX = "text_model."


def _text_rule(key: str):
    """Map a HF text-tower key (``text_model.`` stripped) to ``(tree path under text_model/, transform)``."""
    for pat, fn in _TEXT_TABLE:
        if pat.fullmatch(key):
            return key.replace(".", "/"), fn
    return None


_TEXT_TABLE = [(re.compile(pat), fn) for pat, fn in [
    (r"embeddings\.(token|position)_embedding\.weight", _same),
    (r"encoder\.layers\.\d+\.layer_norm[12]\.(weight|bias)", _same),
    (r"encoder\.layers\.\d+\.self_attn\.(q|k|v|out)_proj\.weight", _linear_t),
    (r"encoder\.layers\.\d+\.self_attn\.(q|k|v|out)_proj\.bias", _same),
    (r"encoder\.layers\.\d+\.mlp\.fc[12]\.weight", _linear_t),
    (r"encoder\.layers\.\d+\.mlp\.fc[12]\.bias", _same),
    (r"final_layer_norm\.(weight|bias)", _same),
    (r"head\.weight", _linear_t),
    (r"head\.bias", _same),
]]


def _model_rule(kind: str):
    """The whole folder's table: ``text_model.*`` -> ``text_model/...``, the two logit scalars as they are,
    everything else through the vision tower's :func:`_rule_for`."""
    vision = _rule_for(kind)

    def rule(key: str):
        if key.startswith(_TEXT_PREFIX):
            mapped = _text_rule(key[len(_TEXT_PREFIX) :])
            return None if mapped is None else ("text_model/" + mapped[0], mapped[1])
        if key in ("logit_scale", "logit_bias"):
            return key, _same
        return vision(key)

    return rule


def _ignored(key: str) -> bool:
    """Keys a vision-only folder drops on purpose: a stray text tower or contrastive scale/bias (a
    ``Siglip(2)VisionModel`` config has no place for them), and integer position-id buffers."""
    return (
        key.startswith(_TEXT_PREFIX)
        or key in ("logit_scale", "logit_bias")
        or key.endswith("embeddings.position_ids")
    )


def _ignored_full(key: str) -> bool:
    """Keys a full-model folder drops: only the integer position-id buffers (both towers are converted)."""
    return key.endswith("embeddings.position_ids")


def convert_checkpoint(folder: str | os.PathLike) -> tuple[str, dict, Params, dict]:
    """Convert a HF SigLIP / SigLIP2 folder (``config.json`` + weights) into this module's layout.

    Returns ``(kind, config_json, params, summary)``: ``kind`` is ``"siglip"`` (FixRes) or ``"siglip2"``
    (NaFlex); ``config_json`` is :func:`config_to_dict` of the vision config plus ``"preprocessing"`` (the
    folder's image processor as :meth:`Preprocessing.to_dict`, from its ``preprocessor_config.json`` or, without
    one, the processor's transformers class defaults) and ``"preprocessing_from"`` (which of the two), and for
    a full model (``Siglip(2)Model``) ``"text_config"`` (:func:`text_config_to_dict`);
    ``params`` is the tree of numpy float32 arrays: the vision tower at the top, and for a full model the text
    tower under ``text_model`` plus ``logit_scale`` / ``logit_bias`` (:data:`TEXT_KEYS`); ``summary`` counts
    tensors and parameters (``text_tensors`` / ``text_parameters`` of them the text tower's), lists the
    ignored keys and says where the preprocessing came from (``summary["preprocessing"]``) and what the text
    tower is (``summary["text"]``, a full model only). A full model's folder converts both towers completely
    or not at all. Raises :class:`~jaxadapter.errors.CheckpointError` naming the file and key on any
    mismatch, and its subclass :class:`~jaxadapter.errors.UnsupportedPreprocessorError` for an image processor
    it cannot reproduce.
    """
    folder = Path(folder)
    cfg, model_type, pre, from_file = _read_hf_config(folder)
    text_cfg = read_hf_text_config(folder)
    kind = KIND_OF[type(cfg)]
    source, described = read_hf_state_dict(folder)
    if text_cfg is None:
        flat, summary = assign_strict(source, param_shapes(cfg), _rule_for(kind), _ignored, described)
    else:
        flat, summary = assign_strict(source, model_param_shapes(cfg, text_cfg), _model_rule(kind), _ignored_full,
                                      described)
    origin = ("preprocessor_config.json" if from_file else
              f"no preprocessor_config.json: the transformers class defaults of {pre.processor}Pil")
    summary = dict(summary, kind=kind, model_type=model_type, read=described,
                   preprocessing=f"preprocessing ({origin}) {pre.describe()}")
    config = dict(config_to_dict(cfg), preprocessing=pre.to_dict(), preprocessing_from=origin)
    if text_cfg is not None:
        text = {k: v for k, v in flat.items() if k.startswith("text_model/")}
        summary.update(
            text_tensors=len(text), text_parameters=int(sum(v.size for v in text.values())),
            text=(f"text tower: {len(text)} tensors, {sum(v.size for v in text.values()):,} parameters "
                  f"(vocab {text_cfg.vocab_size}, {text_cfg.max_position_embeddings} positions, width "
                  f"{text_cfg.hidden_size}, {text_cfg.num_hidden_layers} layers, pooled {text_cfg.projection_size}); "
                  f"logit_scale {float(flat['logit_scale'][0]):.4g}, logit_bias {float(flat['logit_bias'][0]):.4g}"))
        config["text_config"] = text_config_to_dict(text_cfg)
    return kind, config, unflatten(flat), summary


# -------------------------------------------------------------------------------------------- backbone


def _next_pow2(n: int) -> int:
    return 1 << (n - 1).bit_length()


def _features(last_bnd, pooled_bd, hidden: bool):
    if hidden:
        return last_bnd
    return pooled_bd if pooled_bd is not None else jnp.mean(last_bnd, axis=1)


def _encode_fixres_u8(prepared, cfg, frames_u8, table, hidden):
    """uint8 ``[B, S, S, 3]`` -> pooled ``[B, D]`` (or last hidden states ``[B, N, D]`` when ``hidden``);
    ``table`` is the processor's :meth:`Preprocessing.pixel_table`."""
    return _features(*_tower(prepared, cfg, embed_fixres(prepared, cfg, normalize(frames_u8, table)), None), hidden)


def _encode_naflex_u8(prepared, cfg, patches_u8, table, pos_weights_bnk, hidden):
    """uint8 patches ``[B, N, p*p*3]`` (no padding) -> pooled ``[B, D]`` (or ``[B, N, D]`` when ``hidden``)."""
    x_bnd = embed_naflex(prepared, cfg, normalize(patches_u8, table), pos_weights_bnk)
    return _features(*_tower(prepared, cfg, x_bnd, None), hidden)


@functools.cache
def _encoders(compiler_options: tuple) -> tuple:
    """The jitted encoders for one set of XLA compiler options (kept per process, shared by backbones)."""
    opts = dict(compiler_options) or None
    return (
        jax.jit(_encode_fixres_u8, static_argnums=(1, 4), compiler_options=opts),
        jax.jit(_encode_naflex_u8, static_argnums=(1, 5), compiler_options=opts),
    )


def _check_fits(pre: Preprocessing, cfg: AnyConfig, where: str) -> None:
    """A recorded preprocessing must be the one for this model: its kind, size, patch size and patch budget."""
    want = default_preprocessing(cfg)
    if pre.kind != KIND_OF[type(cfg)]:
        raise CheckpointError(f"{where}: preprocessing {pre.processor} is not for a {KIND_OF[type(cfg)]} model")
    for key in ("max_num_patches", "patch_size") + (("size",) if pre.do_resize else ()):
        if getattr(pre, key) != getattr(want, key):
            raise CheckpointError(f"{where}: preprocessing {key} {getattr(pre, key)} does not fit the model "
                                  f"(which needs {getattr(want, key)})")


def _default_batch(cfg: AnyConfig) -> int:
    """Largest power of two <= 2048 / tokens per frame (1..64): enough rows for the matmuls, bounded memory."""
    tokens = cfg.num_positions if isinstance(cfg, SiglipVisionConfig) else cfg.max_num_patches
    return 1 << (max(1, min(64, 2048 // tokens)).bit_length() - 1)


class SiglipBackbone:
    """A frozen SigLIP (FixRes) or SigLIP2 (NaFlex) vision tower behind :mod:`jaxadapter.backbone`'s protocol.

    ``encode`` takes uint8 RGB frames as recorded (any size; ``frame_size`` is None: nobody resizes them
    before the backbone) and preprocesses them exactly as the checkpoint's HF image processor does
    (``preprocessing``, a :class:`Preprocessing`; see the module docstring), runs the jitted tower in batches of at
    most ``batch_size`` frames (default: a power of two near 2048 tokens per batch, i.e. 8 frames for B/16-224,
    the fastest on 2 CPU cores; the last batch is padded to a power of two so only a few shapes compile) and
    returns the pooled embedding per frame. ``input_size`` is ``(image_size, image_size)`` for FixRes; for
    NaFlex it is the size HF's rule picks for the 640x360 contractor frames (``(192, 336)``: 12x21 = 252
    patches at the default ``max_num_patches`` 256); frames of other sizes get their own rule size.

    The weights are held once, in :func:`prepare`'s compute layout; ``params`` rebuilds the
    checkpoint-mirroring tree on access.
    """

    #: XLA options for the jitted encoder (per function: no global ``XLA_FLAGS``); see benchmarks/bench_siglip.py.
    compiler_options: dict = {}

    #: Frames go to ``encode`` as recorded: the backbone does its processor's resize itself (VPT's is (128, 128)).
    frame_size = None

    def __init__(self, kind: str, config: AnyConfig, params: Params, source: dict | None = None, path: str | None = None,
                 batch_size: int | None = None, precision: str = "fp32", preprocessing: Preprocessing | None = None,
                 text_config: SiglipTextConfig | None = None):
        where = f"{path}/params.safetensors" if path else "params"
        if KIND_OF.get(type(config)) != kind:
            raise CheckpointError(f"{where}: kind {kind!r} does not match the config ({type(config).__name__})")
        params = dict(params)
        text_tree = {k: params.pop(k) for k in TEXT_KEYS if k in params}
        #: The text tower (a :class:`SiglipText`), or None for a vision-only checkpoint.
        self.text = None
        if text_config is not None:
            self.text = SiglipText(text_config, text_tree, where, precision)
        elif text_tree:
            extra = sorted(flatten(text_tree))[0]
            raise CheckpointError(f"{where}: unexpected tensor {extra} (the config has no text_config: a vision-only "
                                  "model; convert the folder again)")
        pre = default_preprocessing(config) if preprocessing is None else preprocessing
        _check_fits(pre, config, f"{path}/config.json" if path else "preprocessing")
        self.preprocessing = pre
        self._table = jax.device_put(pre.pixel_table())
        self.kind = kind
        self.config = config
        self.source = source or {}
        self.path = path
        self.batch_size = int(batch_size) if batch_size else _default_batch(config)
        want = param_shapes(config)
        check_tree_shapes(want, params, where)
        self.precision = precision
        host = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), params)
        if nn.compute_dtype(precision) != jnp.float32:  # the float32 weights are gone after the cast
            self.__dict__["identity"] = self._digest(host)
        # device_put, not jnp.asarray: a compiled program per leaf shape otherwise (28 in the demo's, 0.3 s)
        self.prepared = jax.device_put(with_precision(prepare(host), precision))
        del host
        self.feature_dim = config.hidden_size
        self.num_params = int(sum(math.prod(s) for s in want.values()))
        if kind == "siglip":
            self.input_size = (config.image_size, config.image_size)
        elif pre.do_resize:
            self.input_size = naflex_size(360, 640, config.patch_size, config.max_num_patches)
        else:
            self.input_size = (360, 640)

    @classmethod
    def from_converted(cls, kind: str, config: dict, params: Params, source: dict | None = None, path: str | None = None,
                       precision: str = "fp32"):
        """Build from what :func:`jaxadapter.convert.load_converted` returns.

        ``config["preprocessing"]`` is the image processor the converter recorded; a folder converted before it
        was recorded (or written by hand, like the demo's) gets :func:`default_preprocessing`.
        """
        where = f"{path}/config.json" if path else "config"
        cfg = config_from_dict(kind, config, where)
        pre = config.get("preprocessing") if isinstance(config, dict) else None
        pre = None if pre is None else Preprocessing.from_dict(pre, f"{where} (preprocessing)")
        text = config.get("text_config") if isinstance(config, dict) else None
        text = None if text is None else text_config_from_dict(text, f"{where} (text_config)")
        return cls(kind, cfg, params, source=source, path=path, precision=precision, preprocessing=pre, text_config=text)

    @classmethod
    def random(cls, cfg: AnyConfig | None = None, seed: int = 0, precision: str = "fp32"):
        """A randomly initialised backbone (``demo_config()`` by default), for demos and tests."""
        cfg = demo_config() if cfg is None else cfg
        return cls(KIND_OF[type(cfg)], cfg, init(jax.random.PRNGKey(seed), cfg), source={"random_seed": seed},
                   precision=precision)

    @property
    def params(self) -> Params:
        """The checkpoint-mirroring parameter tree (rebuilt from the prepared weights on each access; its
        matrices are bfloat16 for a ``precision="bf16"`` backbone)."""
        return unprepare(self.prepared)

    def _digest(self, params: Params) -> str:
        flat = {k: np.asarray(v) for k, v in flatten(params).items()}
        return params_digest(flat, {"kind": self.kind, **config_to_dict(self.config)})

    @functools.cached_property
    def identity(self) -> str:
        """Hash of config and float32 parameters (for feature-cache manifests; the same at every precision)."""
        return self._digest(self.params)

    # -- encoding

    def _batches(self, frames, hidden: bool, pad_to: int | None = None):
        """Run the tower over ``frames`` in batches; yields ``(features, n_real)``. A short last batch is padded
        to a power of two (few shapes compiled), or with ``pad_to`` (a caller's frames per call) to the shape
        of a full call's batch (one shape)."""
        frames = _check_frames(frames)
        cfg, p = self.config, self.config.patch_size
        fixres_fn, naflex_fn = _encoders(tuple(sorted(self.compiler_options.items())))
        for start in range(0, len(frames), self.batch_size):
            x = _resize_for(frames[start : start + self.batch_size], cfg, self.preprocessing)  # uint8, on the host
            n = len(x)
            if self.kind == "siglip2":
                gh, gw = x.shape[1] // p, x.shape[2] // p
                x = _patches(x, p)
            b = min(self.batch_size, _next_pow2(max(n, pad_to or 0)))
            if b != n:
                x = np.concatenate([x, np.zeros((b - n, *x.shape[1:]), np.uint8)])
            if self.kind == "siglip":
                yield fixres_fn(self.prepared, cfg, jnp.asarray(x), self._table, hidden), n
            else:
                pos_b = np.broadcast_to(_resize_matrix(gh, gw, cfg.grid, gh * gw), (b, gh * gw, cfg.grid**2))
                yield naflex_fn(self.prepared, cfg, jnp.asarray(x), self._table, jnp.asarray(pos_b), hidden), n

    def encode(self, frames: np.ndarray, pad_to: int | None = None) -> np.ndarray:
        """uint8 RGB ``[T, H, W, 3]`` -> float32 ``[T, D]`` pooled embeddings (bounded memory); ``pad_to``:
        short batches compiled at a full call's shape (:meth:`_batches`)."""
        # JAX dispatches asynchronously: holding the results unread lets the host resize the next batch while
        # the tower runs on this one.
        outs = [np.asarray(f)[:n] for f, n in list(self._batches(frames, hidden=False, pad_to=pad_to))]
        if not outs:
            return np.zeros((0, self.feature_dim), np.float32)
        return np.concatenate(outs).astype(np.float32, copy=False)

    def hidden_states(self, frames: np.ndarray) -> np.ndarray:
        """uint8 RGB ``[T, H, W, 3]`` -> float32 ``[T, N, D]`` last hidden states (after the post-LN)."""
        outs = [np.asarray(f)[:n] for f, n in list(self._batches(frames, hidden=True))]
        if not outs:
            return np.zeros((0, 0, self.feature_dim), np.float32)
        return np.concatenate(outs).astype(np.float32, copy=False)

    def stream(self, pad_to: int | None = None) -> SiglipStream:
        """A stream for chunked encoding; SigLIP is per-frame, so it carries no state. ``pad_to``: calls of at
        most that many frames, short ones compiled at a full one's shape (:meth:`_batches`; an extractor's)."""
        return SiglipStream(self, pad_to)

    # -- the text tower (full-model checkpoints)

    def _need_text(self) -> SiglipText:
        if self.text is None:
            raise BackboneError(
                f"{self.path or 'this backbone'}: converted from a vision-only checkpoint (Siglip(2)VisionModel); "
                "it has no text tower (convert a Siglip(2)Model folder, which has both towers)"
            )
        return self.text

    def encode_text(self, token_ids, attention_mask=None) -> np.ndarray:
        """int ``[B, T]`` token ids -> float32 ``[B, projection_size]`` pooled text embeddings (HF
        ``SiglipTextModel(...).pooler_output``; see :func:`apply_text`). Raises
        :class:`~jaxadapter.errors.BackboneError` for a vision-only backbone."""
        return self._need_text().encode(token_ids, attention_mask)

    @property
    def logit_scale(self) -> float | None:
        """The full model's learned log temperature (None for a vision-only checkpoint)."""
        return None if self.text is None else self.text.logit_scale

    @property
    def logit_bias(self) -> float | None:
        """The full model's learned logit bias (None for a vision-only checkpoint)."""
        return None if self.text is None else self.text.logit_bias

    def logits_per_text(self, text_embeds, image_embeds) -> np.ndarray:
        """``[B_text, B_image]`` float32: HF ``SiglipModel``'s ``logits_per_text`` of pooled text embeddings
        (:meth:`encode_text`) and pooled image embeddings (:meth:`encode`); see :func:`logits_per_text`."""
        text = self._need_text()
        return np.asarray(logits_per_text(text_embeds, image_embeds, text.logit_scale, text.logit_bias))

    def action_log_probs(self, frames) -> dict[str, np.ndarray]:
        """Not for SigLIP: zero-shot action heads exist only for VPT backbones (a SigLIP tower has none)."""
        raise BackboneError(
            f"{self.path or 'this backbone'}: a {self.kind} backbone has no action heads; zero-shot action "
            "log-probs exist only for VPT backbones (train an adapter on its features: train.py --backbone ...)"
        )

    def __repr__(self):
        text = "" if self.text is None else f", text={self.text!r}"
        return (f"SiglipBackbone(kind={self.kind!r}, D={self.feature_dim}, layers={self.config.num_hidden_layers}, "
                f"input_size={self.input_size}, params={self.num_params:,}{text})")


class SiglipText:
    """The text tower of a full SigLIP / SigLIP2 checkpoint with the model's ``logit_scale`` / ``logit_bias``:
    what :class:`SiglipBackbone` holds as ``text`` (None for a vision-only checkpoint).

    ``tree`` is a converted folder's ``{"text_model": ..., "logit_scale": [1], "logit_bias": [1]}`` (every
    tensor checked against ``config``); the tower is held once, :func:`prepare`-d (stacked layers, one
    ``lax.scan``) at ``precision`` (bf16: the encoder's and the head's matrices; the token table is gathered
    and stays float32). ``num_params`` counts the tower's tensors and the two scalars.
    """

    def __init__(self, config: SiglipTextConfig, tree: Params, where: str = "params", precision: str = "fp32"):
        want = {f"text_model/{k}": v for k, v in nn.shapes(text_param_spec(config)).items()}
        want.update(logit_scale=(1,), logit_bias=(1,))
        check_tree_shapes(want, tree, where, "the text_config")
        self.config = config
        self.precision = precision
        host = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), tree["text_model"])
        self.prepared = jax.device_put(with_precision(prepare(host), precision))
        self.logit_scale = float(np.asarray(tree["logit_scale"]).reshape(()))
        self.logit_bias = float(np.asarray(tree["logit_bias"]).reshape(()))
        self.feature_dim = config.projection_size
        self.num_params = int(sum(math.prod(s) for s in want.values()))

    @property
    def params(self) -> Params:
        """The checkpoint-mirroring text tree (``text_model``'s; rebuilt from the prepared weights)."""
        return unprepare(self.prepared)

    def encode(self, token_ids, attention_mask=None) -> np.ndarray:
        """int ``[B, T]`` -> float32 ``[B, projection_size]`` (:func:`apply_text`'s pooled output)."""
        return np.asarray(apply_text(self.prepared, self.config, token_ids, attention_mask)[1], np.float32)

    def __repr__(self):
        c = self.config
        return (f"SiglipText(D={c.hidden_size}, layers={c.num_hidden_layers}, vocab={c.vocab_size}, "
                f"positions={c.max_position_embeddings}, pooled={c.projection_size}, params={self.num_params:,})")


class SiglipStream:
    """Chunk-by-chunk encoding; stateless (each frame is encoded on its own)."""

    def __init__(self, backbone: SiglipBackbone, pad_to: int | None = None):
        self.backbone, self.pad_to = backbone, pad_to

    def encode(self, frames: np.ndarray) -> np.ndarray:
        return self.backbone.encode(frames, self.pad_to)


__all__ = [
    "FrameError",
    "SiglipVisionConfig",
    "Siglip2VisionConfig",
    "SiglipTextConfig",
    "SiglipBackbone",
    "SiglipStream",
    "SiglipText",
    "TokenError",
    "TEXT_KEYS",
    "text_config_to_dict",
    "text_config_from_dict",
    "read_hf_text_config",
    "text_param_spec",
    "model_param_shapes",
    "embed_text",
    "apply_text",
    "logits_per_text",
    "demo_config",
    "demo_folder_config",
    "config_to_dict",
    "config_from_dict",
    "read_hf_config",
    "param_spec",
    "param_shapes",
    "abstract",
    "init",
    "apply",
    "apply_naflex",
    "embed_fixres",
    "embed_naflex",
    "encoder_layer",
    "encoder",
    "prepare",
    "with_precision",
    "unprepare",
    "map_head",
    "position_resize_weights",
    "naflex_size",
    "Preprocessing",
    "RESAMPLE",
    "PROCESSOR_KINDS",
    "default_preprocessing",
    "preprocessing_from_hf",
    "read_hf_preprocessing",
    "resize_frames",
    "normalize",
    "preprocess_fixres",
    "preprocess_naflex",
    "convert_checkpoint",
]
