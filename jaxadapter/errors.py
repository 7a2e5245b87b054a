"""Every failure the package expects, under one root, so that each command line catches it once.

A :class:`JaxAdapterError` carries a message written for the user: it names the file and the place (a
line, a frame, a tensor) and says what to change. Command lines print it as one ``error:`` line and exit
with code 2 (:mod:`jaxadapter.cli`); anything else that escapes is a bug and keeps its traceback.
This module imports nothing of the package.
"""

from __future__ import annotations


class JaxAdapterError(Exception):
    """Root of every expected error of jaxadapter."""


class CheckpointError(JaxAdapterError):
    """A checkpoint or converted folder cannot be used; the message names the file and the place."""


class UnsupportedPreprocessorError(CheckpointError):
    """A checkpoint's image processor (``preprocessor_config.json``) does something this package cannot reproduce
    exactly (a torchvision "Fast" processor, another family, a crop); the message names the type or the key."""


class BackboneError(JaxAdapterError, NotImplementedError):
    """A backbone is asked for what only another kind has (VPT's action heads, asked of SigLIP)."""


class FrameError(JaxAdapterError, ValueError):
    """Frames handed to a backbone or preprocessing function have the wrong type or shape."""


class EpisodeError(JaxAdapterError):
    """A recording cannot be used; the message names the file and the line or frame."""


class CacheError(JaxAdapterError):
    """A feature cache cannot be used as asked; the message names the folder and what differs."""


class ExtractError(JaxAdapterError):
    """An extraction cannot start or go on (no episodes, a bad --shard, features that do not fit the dtype)."""


class AdapterError(JaxAdapterError, ValueError):
    """An adapter configuration or its inputs do not fit together; the message says which and how."""


class TrainError(JaxAdapterError):
    """Training cannot go on as asked; the message says why and what to change."""


class AgentError(JaxAdapterError):
    """The backbone and the run do not fit together, or a frame is not usable; the message says which."""


class PredictError(JaxAdapterError):
    """The inputs of a prediction cannot be used; the message names the file."""


class EnvError(JaxAdapterError, ValueError):
    """An environment action or call cannot be used (unknown key, wrong shape, NaN camera, a step after the
    episode's end); the message names the step and the key. Rollouts that cannot run as asked raise it too."""


class DistributedError(JaxAdapterError):
    """The process group cannot be formed as asked (incomplete flags, a coordinator that never answers)."""
