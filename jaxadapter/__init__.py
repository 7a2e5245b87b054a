"""jaxadapter: adapters over frozen VPT and SigLIP2 backbones that predict a Minecraft player's next action.

Layout, bottom to top (a module imports only from below itself):

* ``errors``, ``utils``, ``args`` (leaves), ``nn`` (functional layers), ``actions`` (VPT's action space, numpy),
  ``binary`` (its binary view in jax);
* ``backbones/``: VPT, SigLIP/SigLIP2, their checkpoint readers, :func:`load_backbone`;
* ``data/``: contractor reader, synthetic world, feature cache, extraction, window sampling;
* ``training/``: adapters, losses, the loop, checkpoints, the experiment grid, plots;
* ``agent``, ``predict``, and the command lines (``convert``, ``extract``, ``contractor``, ``synthetic``).

``jaxadapter.Agent`` and ``jaxadapter.load_backbone`` are imported on first use (PEP 562), so that
``python -m jaxadapter.X --help`` and a bad flag answer before jax is imported.
"""

import importlib

_LAZY = {"Agent": "jaxadapter.agent", "load_backbone": "jaxadapter.backbones"}

__all__ = ["Agent", "load_backbone"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'jaxadapter' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY])
