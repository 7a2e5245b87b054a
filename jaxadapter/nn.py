"""Functional layers shared by every model in the package.

Parameters are plain dicts of arrays. Names mirror PyTorch's (``weight``, ``bias``) so that a tree path
reads like the checkpoint key it came from, but layouts are JAX's:

* dense ``weight`` is ``[in, out]`` (PyTorch stores ``[out, in]``; the converter transposes),
* conv ``weight`` is HWIO ``[kh, kw, in, out]`` and activations are NHWC,
* norms hold ``weight`` (scale) and ``bias`` (shift) of shape ``[C]``.

Parameters are *described* before they exist: a model's ``param_spec(cfg)`` is a tree (dicts and lists, the
checkpoint's names) of :class:`Param` leaves, each a shape and an initialiser. Everything else derives from that
one description: :func:`init` fills it with random numbers, :func:`abstract` gives
``jax.ShapeDtypeStruct`` leaves (what ``jax.eval_shape`` would), :func:`shapes` the flat ``{path: shape}``
table a converter checks a checkpoint against. (The pattern is jax-ml/jax-llm-examples' llama3
``ArrayInfo`` leaves with ``abstract(cfg)`` and ``init(key, cfg)``.)

Every ``*_init`` returns such a dict, float32, initialised like PyTorch's default so that a randomly
built model behaves like a randomly built PyTorch one.

Precision. A dense or conv weight stored in bfloat16 (a backbone loaded with ``precision="bf16"``), or a
``dtype=jnp.bfloat16`` argument (the adapters' mixed-precision step, which keeps float32 master weights),
makes that product run on bfloat16 operands with float32 accumulation and a float32 result
(``preferred_element_type``); everything around it (biases, norms, softmax, residuals) stays float32. With
float32 weights and no ``dtype`` the arithmetic is exactly the plain float32 one, the parity reference.
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

Params = dict


# ---------------------------------------------------------------------------------------- parameters

INITS = ("zeros", "ones", "fixed", "normal", "uniform", "torch_uniform", "fan_in_norm")
_RANDOM = ("normal", "uniform", "torch_uniform", "fan_in_norm")


@dataclass(frozen=True)
class Param:
    """One parameter leaf: its ``shape`` and how :func:`init` fills it (``init`` is one of :data:`INITS`).

    * ``"zeros"``, ``"ones"``;
    * ``"fixed"``: ``values`` (one per element of the last axis, broadcast over the others);
    * ``"normal"``: N(0, ``scale`` squared); ``"uniform"``: U(-``scale``, ``scale``);
    * ``"torch_uniform"``: PyTorch's default for ``nn.Linear`` / ``nn.Conv2d`` weights and biases
      (``kaiming_uniform_(a=sqrt(5))`` and its bias rule), U(+-1/sqrt(``fan_in``)). ``fan_in`` defaults to the
      product of all but the last axis, which is the fan-in of a JAX-layout weight (dense ``[in, out]``,
      conv HWIO); a bias names its weight's fan-in;
    * ``"fan_in_norm"``: a uniform draw whose fan-in vector for each output unit (all but the last axis) is
      rescaled to L2 norm ``scale``: VPT's ``FanInInitReLULayer`` / ``NormedLinear`` (the direction of a
      PyTorch-default draw, the norm the constructor asks for).
    """

    shape: tuple[int, ...]
    init: str = "zeros"
    scale: float = 1.0
    fan_in: int | None = None
    values: tuple[float, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "values", tuple(float(v) for v in self.values))
        if self.init not in INITS:
            raise ValueError(f"unknown initialiser {self.init!r} (known: {', '.join(INITS)})")
        if self.init == "fixed" and (not self.shape or len(self.values) != self.shape[-1]):
            raise ValueError(f"'fixed' needs one value per element of the last axis of {self.shape}, got {len(self.values)}")
        if self.init in ("torch_uniform", "fan_in_norm") and not self.shape:
            raise ValueError(f"{self.init!r} needs at least one axis")

    @property
    def bound(self) -> float:
        """``torch_uniform``'s bound, 1/sqrt(fan_in)."""
        return 1.0 / math.sqrt(self.fan_in if self.fan_in is not None else math.prod(self.shape[:-1]))


def dense_spec(d_in: int, d_out: int, bias: bool = True) -> dict:
    """``nn.Linear(d_in, d_out)`` as PyTorch initialises it; weight ``[in, out]``."""
    p = {"weight": Param((d_in, d_out), "torch_uniform")}
    if bias:
        p["bias"] = Param((d_out,), "torch_uniform", fan_in=d_in)
    return p


def conv_spec(kh: int, kw: int, c_in: int, c_out: int, bias: bool = True) -> dict:
    """``nn.Conv2d(c_in, c_out, (kh, kw))`` as PyTorch initialises it; weight HWIO ``[kh, kw, in, out]``."""
    p = {"weight": Param((kh, kw, c_in, c_out), "torch_uniform")}
    if bias:
        p["bias"] = Param((c_out,), "torch_uniform", fan_in=kh * kw * c_in)
    return p


def norm_spec(c: int | tuple[int, ...]) -> dict:
    """LayerNorm / GroupNorm affine parameters (``weight`` ones, ``bias`` zeros) of shape ``[C]`` (or a tuple)."""
    shape = (c,) if isinstance(c, int) else tuple(c)
    return {"weight": Param(shape, "ones"), "bias": Param(shape, "zeros")}


def _path_name(path) -> str:
    """A tree path as ``/``-joined names and list indices (``blocks/0/mlp/fc1/weight``), as files store it."""
    parts = []
    for k in path:
        for attr in ("key", "idx", "name"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            raise TypeError(f"unexpected tree path entry {k!r}")
    return "/".join(parts)


def _leaves(spec) -> tuple[list[str], list[Param], jax.tree_util.PyTreeDef]:
    flat, treedef = jax.tree_util.tree_flatten_with_path(spec)
    names, leaves = [], []
    for path, leaf in flat:
        if not isinstance(leaf, Param):
            raise TypeError(f"parameter spec leaf {_path_name(path)} is a {type(leaf).__name__}, not a Param")
        names.append(_path_name(path))
        leaves.append(leaf)
    return names, leaves, treedef


def shapes(spec) -> dict[str, tuple[int, ...]]:
    """Flat ``{path: shape}`` of a spec (paths as :func:`jaxadapter.utils.flatten` writes them)."""
    names, leaves, _ = _leaves(spec)
    return {n: p.shape for n, p in zip(names, leaves)}


def abstract(spec, dtype=jnp.float32):
    """The spec's tree with ``jax.ShapeDtypeStruct`` leaves: shapes and dtypes, no memory."""
    return jax.tree_util.tree_map(lambda p: jax.ShapeDtypeStruct(p.shape, dtype), spec)


def init(key: jax.Array, spec, dtype=jnp.float32):
    """Fill every leaf of ``spec`` with its initialiser; returns the same tree with arrays on the default device.

    Each random leaf draws from ``key`` folded with a hash of its path, so adding, removing or reordering a
    leaf leaves every other leaf's numbers unchanged. The draw is cut into blocks of :data:`DRAW_BLOCK`
    numbers (block ``j`` of a leaf: its key folded with ``j``), made :data:`DRAW_CALL` blocks per call of
    one compiled function whatever the model: XLA:CPU compiles a random-bits kernel per distinct shape
    (about 3 s on a 2-core machine for one whole-model call, once per model), and with fixed-shape calls
    every model of a process, and of every process sharing a compilation cache, shares one compile. The
    rest (scales, norms, constants) is numpy on the host, or jax.numpy where ``init`` is traced (under
    ``jax.jit`` or ``jax.eval_shape``), which gives the same numbers.
    """
    xp = jnp if isinstance(key, jax.core.Tracer) else np
    names, leaves, treedef = _leaves(spec)
    blocks = {"uniform": [], "normal": []}  # (path word 0, path word 1, block index) per block, leaf after leaf
    first_block = {}
    for i, p in enumerate(leaves):
        if p.init in _RANDOM:
            kind = "normal" if p.init == "normal" else "uniform"
            first_block[i] = (kind, len(blocks[kind]))
            w0, w1 = _path_words(names[i])
            blocks[kind] += [(w0, w1, j) for j in range(-(-math.prod(p.shape) // DRAW_BLOCK))]
    drawn = {kind: _draw_blocks(key, rows, kind == "normal", xp) for kind, rows in blocks.items()}
    out = []
    for i, p in enumerate(leaves):
        if p.init in _RANDOM:
            kind, start = first_block[i]
            n = math.prod(p.shape)
            out.append(_scale_draw(p, drawn[kind][start * DRAW_BLOCK : start * DRAW_BLOCK + n].reshape(p.shape), xp))
        elif p.init == "fixed":
            out.append(xp.broadcast_to(xp.asarray(p.values, np.float32), p.shape))
        else:
            out.append((xp.ones if p.init == "ones" else xp.zeros)(p.shape, np.float32))
    tree = jax.tree_util.tree_unflatten(treedef, [xp.asarray(x).astype(jnp.dtype(dtype)) for x in out])
    return tree if xp is jnp else jax.device_put(tree)


DRAW_BLOCK = 1024  # numbers per random block (a leaf wastes less than one block)
DRAW_CALL = 256  # blocks per compiled call (256K numbers, 1 MiB)


def _path_words(name: str) -> tuple[int, int]:
    """Two 32-bit words of a stable hash of a path (64 bits: distinct paths do not collide in practice)."""
    h = hashlib.blake2b(name.encode(), digest_size=8).digest()
    return int.from_bytes(h[:4], "little"), int.from_bytes(h[4:], "little")


@functools.partial(jax.jit, static_argnums=2)
def _draw_call(key, words_n3, normal: bool):
    """``[DRAW_CALL, DRAW_BLOCK]`` U(-1, 1) numbers, block ``i`` from ``key`` folded with ``words_n3[i]``; with
    ``normal``, their ``erfinv`` (kept off the boundary), which times sqrt(2) is what ``jax.random.normal`` makes."""

    def block(w):
        k = jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(key, w[0]), w[1]), w[2])
        return jax.random.uniform(k, (DRAW_BLOCK,), jnp.float32, -1.0, 1.0)

    u = jax.vmap(block)(words_n3)
    if not normal:
        return u
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    return jax.scipy.special.erfinv(jnp.maximum(u, lo))


def _draw_blocks(key, rows: list, normal: bool, xp=np):
    """The blocks of ``rows`` (path words and block index each), flat, ``DRAW_CALL`` blocks per call."""
    if not rows:
        return xp.zeros(0, np.float32)
    words = np.asarray(rows, np.uint32)
    pad = -len(rows) % DRAW_CALL
    words = np.concatenate([words, np.zeros((pad, 3), np.uint32)])
    calls = [_draw_call(key, words[i : i + DRAW_CALL], normal) for i in range(0, len(words), DRAW_CALL)]
    return xp.concatenate([xp.asarray(c).reshape(-1) for c in calls])[: len(rows) * DRAW_BLOCK]


def _scale_draw(p: Param, x, xp=np):
    """A random leaf from its draw (U(-1, 1), or erfinv of it for ``"normal"``) of its shape, float32."""
    if p.init == "normal":
        return np.float32(p.scale * math.sqrt(2.0)) * x
    if p.init == "uniform":
        return np.float32(p.scale) * x
    if p.init == "torch_uniform":
        return np.float32(p.bound) * x
    axes = tuple(range(len(p.shape) - 1))  # fan_in_norm
    return x * (np.float32(p.scale) / xp.sqrt(xp.sum(xp.square(x), axis=axes, keepdims=True, dtype=np.float32)))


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
    """``x @ weight + bias`` over the last axis: ``[..., in] -> [..., out]``, as one 2-D matmul
    (precision: :func:`weight_dtype`).

    XLA:CPU emits the weight gradient of a 3-D ``[B, T, in] @ [in, out]`` as a slower batched contraction;
    folding the leading axes first makes forward and backward plain GEMMs (~1.4x faster in training).
    """
    lead = x_nd.shape[:-1]
    y = matmul(x_nd.reshape(-1, x_nd.shape[-1]), p["weight"], weight_dtype(p["weight"], dtype))
    if "bias" in p:
        y = y + p["bias"]
    return y.reshape(*lead, y.shape[-1])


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

    The products are batched matmuls with the batch axes leading and ``scale`` applied to q (``T*D``
    multiplies, not ``T*S``): the form SigLIP's encoder was tuned with on XLA:CPU.
    """
    logits_bhts = matmul(q_bhtd * scale, jnp.swapaxes(k_bhsd, -1, -2), dtype)
    if bias_bhts is not None:
        logits_bhts = logits_bhts + bias_bhts
    if mask_bhts is not None:
        logits_bhts = jnp.where(mask_bhts, logits_bhts, jnp.finfo(logits_bhts.dtype).min)
    weights_bhts = jax.nn.softmax(logits_bhts, axis=-1)
    return matmul(weights_bhts, v_bhsd, dtype)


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
