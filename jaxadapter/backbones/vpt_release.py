"""A VPT policy written back as OpenAI releases one: a ``.model`` pickle of kwargs and a ``.weights`` state dict.

The inverse of :func:`jaxadapter.backbones.vpt.convert_checkpoint`: :func:`model_dict` turns a
:class:`~jaxadapter.backbones.vpt.VPTConfig` into the ``MinecraftAgentPolicy`` kwargs
(``{"model": {"args": {"net": {"args": ...}, "pi_head_opts": ...}}}``, plain data only, the layout of
``foundation-model-1x.model``), and :func:`state_dict` turns the parameter tree into the torch key names and
layouts through the converter's own :data:`~jaxadapter.backbones.vpt.KEY_TABLE`, each rule's transform undone
(dense ``[in, out]`` -> ``[out, in]``, conv HWIO -> OIHW, the value normaliser's ``debiasing_term`` back to a
0-d tensor). Converting the written pair gives back the same configuration and the same float32 parameters,
bit for bit. A policy trained here (``python -m jaxadapter.pretrain vpt``) is written so, and OpenAI's
``lib/policy.py`` can load it as it loads a released model.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import numpy as np

from ..errors import CheckpointError
from ..utils import atomic_write_bytes, flatten
from . import vpt as V

# each forward transform of the key table -> its inverse (JAX layout -> torch layout)
_INVERSE = {
    V._SAME: lambda a: a,
    V._DENSE_T: lambda a: np.ascontiguousarray(a.T),
    V._CONV_T: lambda a: np.ascontiguousarray(a.transpose(3, 2, 0, 1)),  # HWIO -> OIHW
    V._TO_1D: lambda a: a.reshape(()),
}


def model_dict(cfg: V.VPTConfig) -> dict:
    """The ``.model`` pickle's content for ``cfg``: what :meth:`VPTConfig.from_model_dict` reads back as ``cfg``.

    Raises :class:`CheckpointError` for a configuration ``MinecraftPolicy``'s kwargs cannot express (a
    GroupNorm before the convs without a LayerNorm before the dense layers, or the reverse: the original
    derives both from ``init_norm_kwargs``)."""
    g = cfg.conv_norm_groups
    if (g is not None) != cfg.dense_layer_norm:
        raise CheckpointError(f"conv_norm_groups={g} with dense_layer_norm={cfg.dense_layer_norm}: MinecraftPolicy "
                              "derives both from init_norm_kwargs, so no .model file can say this")
    net = {
        "recurrence_type": "transformer",
        "attention_mask_style": "clipped_causal",
        "img_shape": list(cfg.img_shape),
        "impala_width": cfg.impala_width,
        "impala_chans": list(cfg.impala_chans),
        "impala_kwargs": {"post_pool_groups": cfg.post_pool_groups},
        "init_norm_kwargs": {"batch_norm": False, "group_norm_groups": g},
        "first_conv_norm": cfg.first_conv_norm,
        "hidsize": cfg.hidsize,
        "use_pre_lstm_ln": cfg.use_pre_lstm_ln,
        "n_recurrence_layers": cfg.n_recurrence_layers,
        "attention_heads": cfg.attention_heads,
        "attention_memory_size": cfg.attention_memory_size,
        "timesteps": cfg.timesteps,
        "use_pointwise_layer": cfg.use_pointwise_layer,
        "pointwise_ratio": cfg.pointwise_ratio,
        "pointwise_use_activation": cfg.pointwise_use_activation,
        "recurrence_is_residual": cfg.recurrence_is_residual,
        "scale_input_img": cfg.scale_input_img,
        "img_statistics": cfg.img_statistics,
        "only_img_input": True,
    }
    return {"model": {"args": {"net": {"args": net}, "pi_head_opts": {"temperature": cfg.temperature}}}}


def state_dict(cfg: V.VPTConfig, params: dict) -> dict[str, np.ndarray]:
    """``{torch key: float32 numpy array in torch's layout}`` of a parameter tree of ``cfg``."""
    want = V.param_shapes(cfg)
    flat = {k: np.asarray(v, np.float32) for k, v in flatten(params).items()}
    if set(flat) != set(want):
        extra, missing = sorted(set(flat) - set(want)), sorted(set(want) - set(flat))
        raise CheckpointError(f"the parameters do not fit this VPT configuration: extra {extra[:3]}, missing {missing[:3]}")
    out = {}
    for path, a in flat.items():
        key = path.replace("/", ".")
        rule = V._rule(key)
        if rule is None:  # param_spec and KEY_TABLE disagree: a bug, not a user's mistake
            raise AssertionError(f"no key-table rule for {key}")
        out[key] = _INVERSE[rule[1]](a)
    return out


def write_released(out_dir, name: str, cfg: V.VPTConfig, params: dict) -> tuple[Path, Path]:
    """Write ``OUT/NAME.model`` and ``OUT/NAME.weights`` (``torch.save`` of the state dict), each atomically."""
    import torch  # only the .weights file needs it, as only reading one does

    out_dir = Path(out_dir)
    model_path, weights_path = out_dir / f"{name}.model", out_dir / f"{name}.weights"
    sd = {k: torch.from_numpy(np.array(v, order="C")) for k, v in state_dict(cfg, params).items()}
    buf = io.BytesIO()
    torch.save(sd, buf)
    atomic_write_bytes(model_path, pickle.dumps(model_dict(cfg), protocol=2))
    atomic_write_bytes(weights_path, buf.getvalue())
    return model_path, weights_path


__all__ = ["model_dict", "state_dict", "write_released"]
