"""Functional layers shared by every model in the package.

Parameters are plain dicts of arrays. Names mirror PyTorch's (``weight``, ``bias``) so that a tree path
reads like the checkpoint key it came from, but layouts are JAX's:

* dense ``weight`` is ``[in, out]`` (PyTorch stores ``[out, in]``; the converter transposes),
* conv ``weight`` is HWIO ``[kh, kw, in, out]`` and activations are NHWC,
* norms hold ``weight`` (scale) and ``bias`` (shift) of shape ``[C]``.

Every ``*_init`` returns such a dict, float32, initialised like PyTorch's default so that a randomly
built model behaves like a randomly built PyTorch one.

Precision. A dense or conv weight stored in bfloat16 (a backbone loaded with ``precision="bf16"``), or a
``dtype=jnp.bfloat16`` argument (the adapters' mixed-precision step, which keeps float32 master weights),
makes that product run on bfloat16 operands with float32 accumulation and a float32 result
(``preferred_element_type``); everything around it (biases, norms, softmax, residuals) stays float32. With
float32 weights and no ``dtype`` the arithmetic is exactly the plain float32 one, the parity reference.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

Params = dict


# ---------------------------------------------------------------------------------------------- init


def _uniform(key, shape, bound):
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def dense_init(key, d_in: int, d_out: int, bias: bool = True) -> Params:
    """PyTorch ``nn.Linear`` default: U(-1/sqrt(in), 1/sqrt(in)) for weight and bias."""
    k_w, k_b = jax.random.split(key)
    bound = 1.0 / math.sqrt(d_in)
    p = {"weight": _uniform(k_w, (d_in, d_out), bound)}
    if bias:
        p["bias"] = _uniform(k_b, (d_out,), bound)
    return p


def conv_init(key, kh: int, kw: int, c_in: int, c_out: int, bias: bool = True) -> Params:
    """PyTorch ``nn.Conv2d`` default, HWIO layout."""
    k_w, k_b = jax.random.split(key)
    bound = 1.0 / math.sqrt(c_in * kh * kw)
    p = {"weight": _uniform(k_w, (kh, kw, c_in, c_out), bound)}
    if bias:
        p["bias"] = _uniform(k_b, (c_out,), bound)
    return p


def norm_init(c: int) -> Params:
    """LayerNorm / GroupNorm / BatchNorm affine parameters: ones and zeros."""
    return {"weight": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}


# --------------------------------------------------------------------------------------------- apply


PRECISIONS = {"fp32": jnp.float32, "bf16": jnp.bfloat16}  # the ``precision`` settings and their operand dtypes


def compute_dtype(precision: str):
    """``"fp32"`` -> float32, ``"bf16"`` -> bfloat16 (the operand dtype of the products)."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}; got {precision!r}")
    return PRECISIONS[precision]


def _low(dtype) -> bool:
    """Whether ``dtype`` asks for low-precision operands (anything but None / float32)."""
    return dtype is not None and jnp.dtype(dtype) != jnp.float32


def matmul(a: jax.Array, b: jax.Array, dtype=None) -> jax.Array:
    """``a @ b``; with a low-precision ``dtype`` both operands are cast to it and the product accumulates and
    returns in float32. ``None`` (or float32): the plain product of the operands as given."""
    if not _low(dtype):
        return jnp.matmul(a, b)
    return jnp.matmul(a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


def einsum(spec: str, a: jax.Array, b: jax.Array, dtype=None) -> jax.Array:
    """``jnp.einsum(spec, a, b)`` with :func:`matmul`'s precision rule."""
    if not _low(dtype):
        return jnp.einsum(spec, a, b)
    return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)


def weight_dtype(w: jax.Array, dtype=None):
    """The compute dtype of a product with weight ``w``: ``dtype`` when given, else ``w``'s own when it is low."""
    if dtype is not None:
        return dtype
    return w.dtype if _low(w.dtype) else None


def dense(p: Params, x_nd: jax.Array, dtype=None) -> jax.Array:
    """``x @ weight + bias`` over the last axis: ``[..., in] -> [..., out]`` (precision: :func:`weight_dtype`)."""
    y = matmul(x_nd, p["weight"], weight_dtype(p["weight"], dtype))
    if "bias" in p:
        y = y + p["bias"]
    return y


def conv2d(p: Params, x_bhwc: jax.Array, stride: int = 1, padding: int | str = "SAME", dtype=None) -> jax.Array:
    """2-D convolution, NHWC activations, HWIO weights. ``padding`` is symmetric pixels or a XLA name.

    Precision as :func:`dense`: a low-precision weight (or ``dtype``) gives low-precision operands and a
    float32 accumulation and result."""
    if isinstance(padding, int):
        padding = ((padding, padding), (padding, padding))
    w = p["weight"]
    dtype = weight_dtype(w, dtype)
    low = _low(dtype)
    y = jax.lax.conv_general_dilated(
        x_bhwc.astype(dtype) if low else x_bhwc,
        w.astype(dtype) if low else w,
        window_strides=(stride, stride),
        padding=padding,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=jnp.float32 if low else None,
    )
    if "bias" in p:
        y = y + p["bias"]
    return y


def layer_norm(p: Params | None, x: jax.Array, eps: float = 1e-5, axes=(-1,)) -> jax.Array:
    """LayerNorm over ``axes`` (the last by default); ``p`` None means no affine part.

    With several axes the scale and shift have the shape of those axes (PyTorch's
    ``normalized_shape``), which VPT uses over a flattened CNN map.
    """
    mean = jnp.mean(x, axis=axes, keepdims=True)
    var = jnp.mean(jnp.square(x - mean), axis=axes, keepdims=True)
    y = (x - mean) * jax.lax.rsqrt(var + eps)
    if p is not None:
        y = y * p["weight"] + p["bias"]
    return y


def group_norm(p: Params, x_bhwc: jax.Array, groups: int, eps: float = 1e-5) -> jax.Array:
    """GroupNorm over NHWC: statistics per sample and group over (H, W, C/groups)."""
    b, h, w, c = x_bhwc.shape
    x_g = x_bhwc.reshape(b, h, w, groups, c // groups)
    mean = jnp.mean(x_g, axis=(1, 2, 4), keepdims=True)
    var = jnp.mean(jnp.square(x_g - mean), axis=(1, 2, 4), keepdims=True)
    y = ((x_g - mean) * jax.lax.rsqrt(var + eps)).reshape(b, h, w, c)
    return y * p["weight"] + p["bias"]


def max_pool(x_bhwc: jax.Array, window: int, stride: int, padding: int) -> jax.Array:
    """Max pooling with PyTorch's semantics (padding counts as -inf)."""
    pad = ((0, 0), (padding, padding), (padding, padding), (0, 0))
    return jax.lax.reduce_window(
        x_bhwc, -jnp.inf, jax.lax.max, (1, window, window, 1), (1, stride, stride, 1), pad
    )


def gelu_tanh(x: jax.Array) -> jax.Array:
    """GELU with the tanh approximation (``gelu_pytorch_tanh``)."""
    return jax.nn.gelu(x, approximate=True)


def attention(
    q_bhtd: jax.Array,
    k_bhsd: jax.Array,
    v_bhsd: jax.Array,
    scale: float,
    mask_bhts: jax.Array | None = None,
    bias_bhts: jax.Array | None = None,
    dtype=None,
) -> jax.Array:
    """Softmax attention: ``softmax(q k^T * scale + bias, where mask) v``.

    ``mask_bhts`` is boolean (True = may attend) and broadcasts over batch and heads; masked logits get
    a large negative value rather than -inf so a fully masked row yields a uniform average, not NaN.
    ``dtype`` (e.g. bfloat16) is the operand precision of the two products (:func:`matmul`'s rule); the
    logits, the softmax and the output stay float32. Returns ``[B, H, T, D]``.
    """
    logits_bhts = einsum("bhtd,bhsd->bhts", q_bhtd, k_bhsd, dtype) * scale
    if bias_bhts is not None:
        logits_bhts = logits_bhts + bias_bhts
    if mask_bhts is not None:
        logits_bhts = jnp.where(mask_bhts, logits_bhts, jnp.finfo(logits_bhts.dtype).min)
    weights_bhts = jax.nn.softmax(logits_bhts, axis=-1)
    return einsum("bhts,bhsd->bhtd", weights_bhts, v_bhsd, dtype)


def split_heads(x_btd: jax.Array, heads: int) -> jax.Array:
    """``[B, T, H*D] -> [B, H, T, D]``."""
    b, t, d = x_btd.shape
    return x_btd.reshape(b, t, heads, d // heads).transpose(0, 2, 1, 3)


def merge_heads(x_bhtd: jax.Array) -> jax.Array:
    """``[B, H, T, D] -> [B, T, H*D]``."""
    b, h, t, d = x_bhtd.shape
    return x_bhtd.transpose(0, 2, 1, 3).reshape(b, t, h * d)


def count_params(tree) -> int:
    """Number of scalars in a pytree of arrays."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))
