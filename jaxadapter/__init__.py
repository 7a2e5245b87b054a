"""jaxadapter: adapters over frozen VPT and SigLIP2 backbones that predict a Minecraft player's next action.

Layout, bottom to top (a module imports only from below itself):

* ``errors``, ``utils`` (leaves), ``nn`` (functional layers), ``actions`` (VPT's action space);
* ``backbones/``: VPT, SigLIP/SigLIP2, their checkpoint readers, :func:`load_backbone`;
* ``data/``: contractor reader, synthetic world, feature cache, extraction, window sampling;
* ``training/``: adapters, losses, the loop, checkpoints, the experiment grid, plots;
* ``agent``, ``predict``, and the command lines (``convert``, ``extract``, ``contractor``, ``synthetic``).
"""

from .agent import Agent
from .backbones import load_backbone

__all__ = ["Agent", "load_backbone"]
