"""Training checkpoints: one safetensors file per run, written atomically after every epoch.

Tensors are named by their path in the tree they come from (``jax.tree_util.tree_flatten_with_path``,
joined with ``/``)::

    params/blocks/0/self_attn/q/weight     the adapter's parameters (the names of adapters.init's tree)
    opt/1/0/mu/blocks/0/self_attn/q/weight the optimiser state: optax.chain's second part (adamw), its
    opt/1/0/count                          first state (Adam's moments and step count), ...
    prior/button_ratio, prior/camera_ratio the prior correction evaluation adds to the logits

and the metadata holds the format, ``step``, ``epoch`` and the run's configuration
(:meth:`TrainConfig.to_dict`, JSON). Restoring goes the other way: every tensor is put back into a
template tree of the current configuration (the adapter's :func:`adapters.abstract` shapes, the current
optimiser's state), by name. A checkpoint that lacks a leaf the template has, has one it does not, or
has it with another shape or dtype is refused with a :class:`TrainError` naming the file and the leaf:
the optimiser or adapter changed since the checkpoint was written. Values are restored exactly (same
dtype, no arithmetic), so a resumed run continues bit for bit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import numpy as np

from ..errors import TrainError
from ..utils import atomic_write_bytes, run_or_submit
from . import adapters
from .config import TrainConfig, differences

FORMAT = "jaxadapter.train/2"


@dataclass(frozen=True)
class Checkpoint:
    """A restored checkpoint. ``opt_state`` is None unless an optimiser template was given."""

    config: TrainConfig
    step: int
    epoch: int
    params: Any
    opt_state: Any
    ratio: tuple  # (button [8641], camera [121]) float32 numpy


def leaf_name(path) -> str:
    """``blocks/0/self_attn/q/weight`` for a ``tree_flatten_with_path`` key path."""
    return jax.tree_util.keystr(path, simple=True, separator="/")


def named_leaves(tree, prefix: str) -> dict[str, np.ndarray]:
    """``{prefix/leaf_name: numpy array}`` for every leaf of ``tree`` (copied to the host)."""
    leaves, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    # np.array(copy, order C) keeps 0-d arrays 0-d (np.ascontiguousarray would make them 1-d)
    return {f"{prefix}/{leaf_name(p)}": np.array(v, order="C") for p, v in leaves}


def save(path, params, opt_state, *, config: TrainConfig, step: int, epoch: int, ratio, writer=None) -> None:
    """Write params, optimiser state and the prior correction ``ratio`` to ``path`` (atomically); with ``writer``
    (a :class:`jaxadapter.utils.Background`) they are copied to the host here and written in its thread."""
    tensors = {**named_leaves(params, "params"), **named_leaves(opt_state, "opt")}
    tensors["prior/button_ratio"] = np.asarray(ratio[0], np.float32)
    tensors["prior/camera_ratio"] = np.asarray(ratio[1], np.float32)
    meta = {
        "format": FORMAT,
        "step": str(int(step)),
        "epoch": str(int(epoch)),
        "train_config": json.dumps(config.to_dict(), sort_keys=True),
    }
    run_or_submit(writer, _write, path, tensors, meta)


def _write(path, tensors: dict, meta: dict) -> None:
    from safetensors.numpy import save as save_tensors

    atomic_write_bytes(path, save_tensors(tensors, metadata=meta))


def load(path, expect: TrainConfig | None = None, opt_like=None) -> Checkpoint:
    """Read the checkpoint at ``path`` into the trees its configuration implies.

    ``expect``: the configuration it must have been made with (resuming): any difference is an error that
    lists them. ``opt_like``: the current optimiser's state (a tree of arrays or shape structs) to restore
    the optimiser state into; None skips it (using a trained adapter needs only its parameters).
    """
    path = Path(path)
    meta, tensors = _read(path)
    config = _config(path, meta)
    try:
        step, epoch = int(meta["step"]), int(meta["epoch"])
    except (KeyError, ValueError, TypeError) as e:
        raise TrainError(f"{path}: damaged checkpoint metadata ({type(e).__name__}: {e})") from None
    if expect is not None and config != expect:
        diffs = differences(config.to_dict(), expect.to_dict())
        raise TrainError(f"{path}: cannot resume: the run was made with " + ", ".join(diffs) +
                         "; resume with the same options or use another run name")
    params = restore_tree(path, tensors, "params", adapters.abstract(config.adapter), "the adapter configuration")
    opt_state = None if opt_like is None else restore_tree(path, tensors, "opt", opt_like, "the current optimiser")
    ratio = (tensors.get("prior/button_ratio"), tensors.get("prior/camera_ratio"))
    if ratio[0] is None or ratio[1] is None:
        raise TrainError(f"{path}: damaged checkpoint (no prior correction)")
    return Checkpoint(config, step, epoch, params, opt_state, ratio)


def read_config(path) -> TrainConfig:
    """The configuration a checkpoint was made with (from its metadata only)."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise _unreadable(path, e) from None
    _check_format(path, meta)
    return _config(path, meta)


def _config(path: Path, meta: dict) -> TrainConfig:
    try:
        return TrainConfig.from_dict(json.loads(meta["train_config"]), where=f"{path}: train_config")
    except (KeyError, ValueError, TypeError) as e:
        raise TrainError(f"{path}: damaged checkpoint metadata ({type(e).__name__}: {e})") from None


def restore_tree(path, tensors: dict, prefix: str, like, what: str):
    """The tree of ``like`` with every leaf taken from ``tensors[prefix/leaf_name]`` (as a jnp array).

    Refuses, naming ``path`` and the leaf, a tensor ``like`` lacks, a leaf the file lacks, another shape
    or another dtype; ``what`` names the side ``like`` stands for in the message.
    """
    leaves, treedef = jax.tree_util.tree_flatten_with_path(like)
    want = {f"{prefix}/{leaf_name(p)}": v for p, v in leaves}
    have = {k for k in tensors if k.startswith(prefix + "/")}
    extra = sorted(have - set(want))
    if extra:
        raise TrainError(f"{path}: checkpoint has {extra[0]}{_more(extra)}, which {what} does not have")
    out = []
    for name, ref in want.items():
        shape, dtype = tuple(ref.shape), np.dtype(ref.dtype)
        if name not in tensors:
            missing = sorted(set(want) - have)
            raise TrainError(f"{path}: checkpoint lacks {name} {shape}{_more(missing)}, which {what} needs")
        a = tensors[name]
        if tuple(a.shape) != shape or a.dtype != dtype:
            raise TrainError(f"{path}: {name} is {a.dtype} {tuple(a.shape)} in the checkpoint but {what} "
                             f"needs {dtype} {shape}")
        out.append(jax.device_put(a))  # jnp.asarray would compile a program per leaf shape
    return jax.tree_util.tree_unflatten(treedef, out)


def _more(names: list) -> str:
    return f" (and {len(names) - 1} more)" if len(names) > 1 else ""


def _read(path: Path) -> tuple[dict, dict]:
    from safetensors import SafetensorError, safe_open

    if not path.is_file():
        raise TrainError(f"{path}: no checkpoint")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise _unreadable(path, e) from None
    _check_format(path, meta)
    return meta, tensors


def _unreadable(path: Path, e: Exception) -> TrainError:
    """A file cut short or damaged (a copy that did not finish, a full disk elsewhere): ours are written whole,
    so nothing in it can be trusted to resume from."""
    return TrainError(f"{path}: unreadable checkpoint, damaged or cut short ({type(e).__name__}: {e}); it cannot "
                      f"be resumed: train the run again with train.py --overwrite (or remove the run folder)")


def _check_format(path: Path, meta: dict) -> None:
    if meta.get("format") != FORMAT:
        old = meta.get("format", "")
        hint = ("; it was written by an older version that named optimiser arrays by position: train it again"
                if str(old).startswith("jaxadapter.train/") else "")
        raise TrainError(f"{path}: not a jaxadapter training checkpoint of format {FORMAT} (format {old!r}){hint}")


def claim_pretrain_dir(out: Path, resume: bool, overwrite: bool) -> bool:
    """Whether a pretraining run (``python -m jaxadapter.pretrain``) resumes from ``out/train/checkpoint.safetensors``.
    A folder with a run's files is refused without ``resume`` or ``overwrite`` (``overwrite`` removes them); a
    folder with a backbone that is no run of ours (a converted checkpoint) is never written into."""
    ckpt, metrics = out / "train" / "checkpoint.safetensors", out / "train" / "metrics.jsonl"
    ours = ckpt.is_file() or metrics.is_file()
    if not ours and (out / "config.json").exists():
        raise TrainError(f"{out}: holds a backbone that is not a pretraining run (config.json without train/); "
                         "not writing into it: choose another --out")
    if ours and overwrite:
        for p in (ckpt, metrics):
            p.unlink(missing_ok=True)
        return False
    if ours and not resume:
        raise TrainError(f"{out}: a pretraining run is already there; continue it (--resume), start it again "
                         "(--overwrite) or choose another --out")
    return resume and ckpt.is_file()


__all__ = ["FORMAT", "Checkpoint", "claim_pretrain_dir", "leaf_name", "load", "named_leaves", "read_config",
           "restore_tree", "save"]

