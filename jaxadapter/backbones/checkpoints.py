"""Checkpoint readers, strict key mapping and the converted-weights folder.

Nothing read here ever runs code from a file:

* ``.model`` (VPT's pickled kwargs) goes through :class:`PlainDataUnpickler`, which admits only
  plain containers and refuses every other global by name;
* ``.weights`` / ``.bin`` go through ``torch.load(weights_only=True)``;
* ``.safetensors`` holds no code at all.

A converted folder (``weights/NAME/``) holds ``params.safetensors`` (flat keys joined with ``/``) and
``config.json`` (``{"kind": ..., "config": {...}, "source": {...}}``), enough for
:func:`jaxadapter.load_backbone` to rebuild the model with nothing else. Both files are written atomically.

The per-model key tables live beside their models (``vpt.py``, ``siglip.py``); :func:`assign_strict`
enforces that every source tensor is used or explicitly ignored, every target is filled once and every
shape matches.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import CheckpointError
from ..utils import atomic_write_bytes, atomic_write_json, flatten, unflatten

# -------------------------------------------------------------------------------------------- readers

# Globals a plain-data pickle may name. Plain dicts, lists, tuples, strings and numbers need none.
_PLAIN_GLOBALS = {
    ("collections", "OrderedDict"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "complex"),
    ("builtins", "slice"),
}


class PlainDataUnpickler(pickle.Unpickler):
    """Unpickler that admits plain data only; any other class or function is refused by name."""

    def __init__(self, file, filename: str):
        super().__init__(file)
        self._filename = filename

    def find_class(self, module, name):
        if (module, name) in _PLAIN_GLOBALS:
            return super().find_class(module, name)
        raise CheckpointError(
            f"{self._filename}: refusing to load: the pickle asks for {module}.{name}, which is not plain "
            "data (a .model file holds only dicts, lists, strings and numbers; nothing in it may run code)"
        )


def read_model_pickle(path: str | os.PathLike) -> dict:
    """Read a VPT ``.model`` file (a pickle of plain kwargs) without executing anything."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        obj = PlainDataUnpickler(io.BytesIO(data), str(path)).load()
    except CheckpointError:
        raise
    except Exception as e:  # truncated or not a pickle at all
        raise CheckpointError(f"{path}: not a readable .model pickle ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict at the top of the .model pickle, got {type(obj).__name__}")
    return obj


def read_torch_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a ``torch.save`` state dict (``.weights``, ``.bin``) with ``weights_only=True`` into numpy."""
    import torch  # torch is only needed to read checkpoints

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        culprit = next((ln.strip() for ln in str(e).splitlines() if "GLOBAL" in ln), None)
        if culprit:
            raise CheckpointError(f"{path}: refusing to load: the file asks to run code ({culprit})") from None
        raise CheckpointError(
            f"{path}: not a torch.save state dict of tensors (is it the .model file? the weights are the .weights file)"
        ) from None
    except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: corrupt or not a PyTorch checkpoint ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise CheckpointError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(sd).__name__}")
    out = {}
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor")
        out[k] = v.detach().to(torch.float32 if v.is_floating_point() else v.dtype).numpy()
    return out


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a safetensors file into numpy (bf16/fp16 tensors are widened to fp32)."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    path = Path(path)
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        msg = str(e)
        if "bf16" in msg.lower() or "bfloat16" in msg.lower():
            return _read_safetensors_via_torch(path)
        raise CheckpointError(f"{path}: corrupt or not a safetensors file ({msg.splitlines()[0] if msg else type(e).__name__})") from None


def _read_safetensors_via_torch(path: Path) -> dict[str, np.ndarray]:
    import torch
    from safetensors.torch import load_file

    return {k: v.to(torch.float32).numpy() for k, v in load_file(str(path)).items()}


def read_hf_state_dict(folder: str | os.PathLike) -> tuple[dict[str, np.ndarray], str]:
    """Tensors of a Hugging Face folder as ``save_pretrained`` writes it.

    Accepts ``model.safetensors``, sharded ``model-0000x-of-0000y.safetensors`` with
    ``model.safetensors.index.json``, or ``pytorch_model.bin``. Returns the tensors and a description of
    what was read.
    """
    folder = Path(folder)
    single = folder / "model.safetensors"
    index = folder / "model.safetensors.index.json"
    binary = folder / "pytorch_model.bin"
    if single.is_file():
        return read_safetensors(single), str(single)
    if index.is_file():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CheckpointError(f"{index}: not a valid safetensors index ({e})") from None
        out: dict[str, np.ndarray] = {}
        for shard in sorted(set(weight_map.values())):
            shard_path = folder / shard
            if not shard_path.is_file():
                raise CheckpointError(f"{index}: names shard {shard}, which is missing from {folder}")
            out.update(read_safetensors(shard_path))
        missing = sorted(set(weight_map) - set(out))
        if missing:
            raise CheckpointError(f"{index}: tensor {missing[0]} is listed but in none of the shards")
        return out, f"{index} ({len(set(weight_map.values()))} shards)"
    if binary.is_file():
        return read_torch_state_dict(binary), str(binary)
    raise CheckpointError(
        f"{folder}: no weights found (expected model.safetensors, model.safetensors.index.json or pytorch_model.bin)"
    )


# ------------------------------------------------------------------------------------ strict mapping

Rule = Callable[[str], "tuple[str, Callable[[np.ndarray], np.ndarray]] | None"]


def assign_strict(
    source: dict[str, np.ndarray],
    target_shapes: dict[str, tuple[int, ...]],
    rule: Rule,
    ignore: Callable[[str], bool],
    filename: str,
) -> tuple[dict[str, np.ndarray], dict]:
    """Fill every target path from exactly one source tensor.

    ``rule(source_key)`` returns ``(target_path, transform)`` or None; ``transform`` turns the PyTorch
    array into the JAX layout (a transpose, say). ``ignore(source_key)`` lists the keys dropped on purpose.
    Raises :class:`CheckpointError` on an unmapped source key, a target filled twice, a shape that does not
    match, or a target left empty. Returns the flat parameters and a summary.
    """
    out: dict[str, np.ndarray] = {}
    ignored = []
    for key in sorted(source):
        if ignore(key):
            ignored.append(key)
            continue
        mapped = rule(key)
        if mapped is None:
            raise CheckpointError(f"{filename}: unexpected tensor {key} {tuple(source[key].shape)}: the model has no place for it")
        path, transform = mapped
        if path not in target_shapes:
            raise CheckpointError(f"{filename}: tensor {key} maps to {path}, which this model configuration does not have")
        if path in out:
            raise CheckpointError(f"{filename}: tensor {key} maps to {path}, which is already filled")
        value = np.asarray(transform(source[key]), dtype=np.float32)
        want = tuple(target_shapes[path])
        if tuple(value.shape) != want:
            raise CheckpointError(
                f"{filename}: tensor {key} has shape {tuple(source[key].shape)} "
                f"(as {path}: {tuple(value.shape)}) but the configuration needs {want}"
            )
        out[path] = value
    missing = [p for p in target_shapes if p not in out]
    if missing:
        raise CheckpointError(
            f"{filename}: missing tensor for {missing[0]} {tuple(target_shapes[missing[0]])}"
            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    summary = {
        "tensors": len(out),
        "parameters": int(sum(v.size for v in out.values())),
        "ignored": ignored,
    }
    return out, summary


def check_tree_shapes(want: dict[str, tuple], params, where: str, what: str = "the configuration") -> None:
    """Every tensor of a converted folder's tree ``params`` is the one ``want`` (flat key -> shape) names:
    none missing, none of another shape, none extra; else :class:`CheckpointError` naming the first."""
    have = {k: tuple(np.shape(v)) for k, v in flatten(params).items()}
    for k in sorted(want):
        if k not in have:
            raise CheckpointError(f"{where}: missing tensor {k} {tuple(want[k])}")
        if have[k] != tuple(want[k]):
            raise CheckpointError(f"{where}: tensor {k} has shape {have[k]} but {what} needs {tuple(want[k])}")
    extra = sorted(set(have) - set(want))
    if extra:
        raise CheckpointError(f"{where}: unexpected tensor {extra[0]} {have[extra[0]]} (not in {what})")


def summary_line(summary: dict) -> str:
    ign = summary["ignored"]
    shown = ", ".join(ign[:4]) + (" ..." if len(ign) > 4 else "")
    return (
        f"converted {summary['tensors']} tensors, {summary['parameters']:,} parameters; "
        f"ignored {len(ign)} keys" + (f" ({shown})" if ign else "")
    )


# ---------------------------------------------------------------------------------- converted folder


def save_converted(out_dir: str | os.PathLike, kind: str, config: dict, params, source: dict | None = None) -> Path:
    """Write ``params.safetensors`` and ``config.json`` into ``out_dir`` (both atomically)."""
    from safetensors.numpy import save

    out_dir = Path(out_dir)
    # np.require keeps 0-d arrays 0-d (np.ascontiguousarray would make them 1-d)
    flat = {k: np.require(np.asarray(v, dtype=np.float32), requirements="C") for k, v in flatten(params).items()}
    atomic_write_bytes(out_dir / "params.safetensors", save(flat, metadata={"kind": kind}))
    atomic_write_json(out_dir / "config.json", {"kind": kind, "config": config, "source": source or {}})
    return out_dir


def load_converted(folder: str | os.PathLike) -> tuple[str, dict, dict, dict]:
    """Read a converted folder: ``(kind, config, params_tree, source)``."""
    folder = Path(folder)
    cfg_path, params_path = folder / "config.json", folder / "params.safetensors"
    if not folder.is_dir():
        raise CheckpointError(f"{folder}: no such backbone folder (make one with convert_weights.py)")
    if not cfg_path.is_file() or not params_path.is_file():
        raise CheckpointError(
            f"{folder}: not a converted backbone folder (needs config.json and params.safetensors; "
            "make one with convert_weights.py)"
        )
    try:
        meta = json.loads(cfg_path.read_text())
        kind, config = meta["kind"], meta["config"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path}: not a valid converted config ({type(e).__name__}: {e})") from None
    flat = read_safetensors(params_path)
    return kind, config, unflatten(flat), meta.get("source", {})
