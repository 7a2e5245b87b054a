"""jaxadapter: adapters over frozen VPT and SigLIP2 backbones that predict a Minecraft player's next action."""

from .backbone import load_backbone

__all__ = ["load_backbone"]
