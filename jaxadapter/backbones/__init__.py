"""The frozen backbones as the rest of the package sees them: frames in, one feature vector per frame out.

A backbone lives in a converted folder (``weights/NAME/``, written by ``convert_weights.py``); its
``config.json`` names the kind, and :func:`load_backbone` hands the folder to that kind's class:

* ``"vpt"``   -> :class:`jaxadapter.backbones.vpt.VPTBackbone`
* ``"idm"`` is not a backbone: VPT's inverse dynamics model, :func:`load_idm` ->
  :class:`jaxadapter.backbones.idm.InverseDynamicsModel` (it labels videos: ``python -m jaxadapter.label``)
* ``"siglip"`` (FixRes: SigLIP 1 and fixed-resolution SigLIP2) and ``"siglip2"`` (NaFlex)
  -> :class:`jaxadapter.backbones.siglip.SiglipBackbone`
* ``"truth"`` (synthetic recordings only: the world's own state, replayed; no parameters)
  -> :class:`jaxadapter.backbones.truth.TruthBackbone`
* ``"pixels"`` (frames downsampled to a grid of RGB cells; a probe's control) -> :class:`jaxadapter.backbones.pixels.PixelsBackbone`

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
from pathlib import Path

import jax

import jaxadapter.nn as nn

from ..errors import CheckpointError
from .checkpoints import load_converted, save_converted
from .idm import InverseDynamicsModel
from .pixels import PixelsBackbone
from .siglip import SiglipBackbone
from .truth import TruthBackbone
from .vpt import VPTBackbone

PRECISIONS = tuple(nn.PRECISIONS)  # ("fp32", "bf16")
# What the command lines use when not told: "auto", resolved by auto_precision. Measured, see the README's
# "Speed" section: on CPUs without bfloat16 units (no AMX / AVX512-BF16: XLA and PyTorch then run a bf16
# product at 0.3-0.7x the fp32 rate) bf16 only loses; with them (and on GPUs) it wins.
DEFAULT_PRECISION = "auto"
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of x86 bfloat16 units (AMX tiles, AVX512-BF16)


def auto_precision(cpuinfo: str | None = None, backend: str | None = None,
                   compute_capability: str | None = None) -> tuple[str, str]:
    """``(precision, why)``: ``"bf16"`` where the machine has bfloat16 units, else ``"fp32"``.

    ``backend``: JAX's platform (default :func:`jax.default_backend`); a TPU, and a GPU of compute capability
    8.0 or more (Ampere on; older ones have no bf16 tensor cores), take bf16. On a CPU, ``cpuinfo`` (the text
    of ``/proc/cpuinfo``, read when not given) decides: an x86 CPU whose flags include ``amx_bf16`` or
    ``avx512_bf16``; anything else (no such flag, or no ``/proc/cpuinfo``) runs fp32.
    """
    backend = backend or jax.default_backend()
    if backend == "tpu":
        return "bf16", "a TPU"
    if backend != "cpu":
        if compute_capability is None:
            compute_capability = getattr(jax.devices()[0], "compute_capability", None)
        try:
            if compute_capability is not None and float(compute_capability) < 8.0:
                return "fp32", f"a {backend} device of compute capability {compute_capability} (no bf16 tensor cores)"
        except ValueError:
            pass
        return "bf16", f"a {backend} device"
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text(errors="replace")
        except OSError:
            cpuinfo = ""
    flags = set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "flags":
            flags.update(value.split())
    found = [f for f in BF16_CPU_FLAGS if f in flags]
    if found:
        return "bf16", f"this CPU has bfloat16 units ({', '.join(found)})"
    return "fp32", "this CPU has no bfloat16 units (no amx_bf16 or avx512_bf16 flag)"


def resolve_precision(precision: str) -> tuple[str, str]:
    """``"auto"`` -> :func:`auto_precision`; ``"fp32"`` / ``"bf16"`` as given (``why``: "as asked")."""
    if precision == "auto":
        return auto_precision()
    nn.compute_dtype(precision)  # a ValueError naming the choices
    return precision, "as asked"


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
    if kind in ("truth", "pixels"):
        return (TruthBackbone if kind == "truth" else PixelsBackbone).from_converted(config, path=str(path))
    if kind == "idm":
        raise CheckpointError(
            f"{path}: an inverse dynamics model (it labels videos with actions), not a backbone; "
            f"label videos with it: python -m jaxadapter.label --idm {path} --videos DIR"
        )
    raise CheckpointError(f"{path}/config.json: unknown backbone kind {kind!r} (expected vpt, siglip, siglip2, truth or pixels)")


def load_idm(path: str | os.PathLike, precision: str = "fp32") -> InverseDynamicsModel:
    """Load a converted inverse dynamics model folder (``convert_weights.py idm ...``)."""
    nn.compute_dtype(precision)
    kind, config, params, source = load_converted(path)
    if kind != "idm":
        raise CheckpointError(f"{path}: a {kind} backbone, not an inverse dynamics model (convert one with `convert_weights.py idm`)")
    return InverseDynamicsModel.from_converted(config, params, source=source, path=str(path), precision=precision)


__all__ = ["load_backbone", "load_idm", "reader_size", "save_converted", "PRECISIONS", "DEFAULT_PRECISION", "auto_precision",
           "resolve_precision"]
