"""The frozen backbones as the rest of the package sees them: frames in, one feature vector per frame out.

A backbone lives in a converted folder (``weights/NAME/``, written by ``convert_weights.py``); its
``config.json`` names the kind, and :func:`load_backbone` hands the folder to that kind's class:

* ``"vpt"``   -> :class:`jaxadapter.backbones.vpt.VPTBackbone`
* ``"siglip"`` (FixRes: SigLIP 1 and fixed-resolution SigLIP2) and ``"siglip2"`` (NaFlex)
  -> :class:`jaxadapter.backbones.siglip.SiglipBackbone`

Every backbone class offers:

* ``kind: str``, ``config`` (its frozen dataclass), ``params`` (pytree), ``feature_dim: int``,
  ``input_size: tuple[int, int]`` (H, W the frames are resized to), ``identity: str`` (hash of config and
  parameters, used by feature-cache manifests), ``num_params: int``;
* ``encode(frames) -> np.ndarray [T, D]`` float32 for one episode's uint8 RGB frames ``[T, H, W, 3]``
  (resized inside when not at ``input_size``), computed from a fresh state;
* ``stream() -> stream`` whose ``stream.encode(frames [t, H, W, 3]) -> np.ndarray [t, D]`` continues the
  same episode chunk after chunk with bounded memory (VPT carries its transformer state between calls;
  SigLIP has none). ``encode`` equals concatenating ``stream().encode`` over any chunking;
* ``precision: str``, ``"fp32"`` or ``"bf16"`` (see :func:`load_backbone`);
* optionally ``frame_size``: ``None`` when the backbone takes frames as recorded and resizes them itself (SigLIP:
  its checkpoint's Hugging Face image processor); without it frames are resized to ``input_size`` with
  ``cv2.INTER_LINEAR`` before ``encode`` (VPT's own pipeline). :func:`reader_size` says which.
"""

from __future__ import annotations

import os

import jaxadapter.nn as nn

from ..errors import CheckpointError
from .checkpoints import load_converted, save_converted
from .siglip import SiglipBackbone
from .vpt import VPTBackbone

PRECISIONS = tuple(nn.PRECISIONS)  # ("fp32", "bf16")
# What the command lines use when not told: measured, see the README's "Speed" section. On CPUs without
# bfloat16 units (no AMX / AVX512-BF16: XLA and PyTorch then run a bf16 product at 0.3-0.7x the fp32 rate)
# bf16 only loses; choose --precision bf16 on GPUs and on CPUs that have them.
DEFAULT_PRECISION = "fp32"


def reader_size(backbone) -> tuple[int, int] | None:
    """(H, W) to resize frames to (``cv2.INTER_LINEAR``) before ``backbone.encode``, or None: hand them over as
    recorded (the backbone preprocesses them itself, exactly as its reference does)."""
    size = getattr(backbone, "frame_size", backbone.input_size)
    return None if size is None else (int(size[0]), int(size[1]))


def load_backbone(path: str | os.PathLike, precision: str = "fp32"):
    """Load a converted backbone folder (written by ``convert_weights.py`` or :func:`save_converted`).

    ``precision``: ``"fp32"`` (the parity reference) or ``"bf16"``: the matmul and conv weights are cast
    to bfloat16 here, every product runs on bfloat16 operands accumulating in float32; LayerNorms, softmax,
    attention logits, the residual stream and VPT's action heads stay float32. ``identity`` (the hash of
    the float32 weights) is the same at either precision; feature caches record the precision separately.
    """
    nn.compute_dtype(precision)  # a ValueError naming the choices, before reading anything
    kind, config, params, source = load_converted(path)
    if kind == "vpt":
        return VPTBackbone.from_converted(config, params, source=source, path=str(path), precision=precision)
    if kind in ("siglip", "siglip2"):
        return SiglipBackbone.from_converted(kind, config, params, source=source, path=str(path), precision=precision)
    raise CheckpointError(f"{path}/config.json: unknown backbone kind {kind!r} (expected vpt, siglip or siglip2)")


__all__ = ["load_backbone", "reader_size", "save_converted", "PRECISIONS", "DEFAULT_PRECISION"]
