"""Raw pixels as a backbone: each frame downsampled to a grid of RGB cells, a probe's control.

``weights/NAME/config.json`` of kind ``"pixels"`` with ``{"grid": [h, w]}`` (no parameters): the reader
resizes each frame to ``(4h, 8w)`` (``cv2.INTER_LINEAR``, as for VPT), and each 4 x 8 block is averaged into
one cell, so a 640 x 360 frame becomes ``h x w x 3`` values in [0, 1] (row-major, RGB last): ``feature_dim``
``3 h w`` (192 for the default 8 x 8, the demo's width). What a linear probe reads off these features is what
needs no backbone at all (:mod:`jaxadapter.probe`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from ..errors import CheckpointError, FrameError
from .checkpoints import save_converted

KIND = "pixels"
BLOCK = (4, 8)  # reader pixels per cell (rows, columns)


class _Stream:
    def __init__(self, bb):
        self.bb = bb

    def encode(self, frames) -> np.ndarray:
        return self.bb.encode(frames)


class PixelsBackbone:
    kind = KIND
    precision = "fp32"
    num_params = 0
    params: dict = {}

    def __init__(self, config: dict, path: str | None = None):
        grid = config.get("grid")
        if not (isinstance(grid, list) and len(grid) == 2 and all(isinstance(g, int) and g > 0 for g in grid)):
            raise CheckpointError(f"{path}/config.json: a pixels backbone needs \"grid\": [rows, columns], got {grid!r}")
        self.config = {"grid": list(grid)}
        self.path = path
        self.grid = tuple(grid)
        self.feature_dim = 3 * grid[0] * grid[1]
        self.input_size = (grid[0] * BLOCK[0], grid[1] * BLOCK[1])
        self.identity = hashlib.sha256(json.dumps({"kind": KIND, **self.config}, sort_keys=True).encode()).hexdigest()

    @classmethod
    def from_converted(cls, config: dict, path: str | None = None) -> PixelsBackbone:
        return cls(config, path)

    def encode(self, frames) -> np.ndarray:
        """uint8 ``[T, 4h, 8w, 3]`` (the reader's resize) -> float32 ``[T, 3 h w]``."""
        f = np.asarray(frames)
        h, w = self.grid
        if f.ndim != 4 or f.shape[1:] != (*self.input_size, 3):
            raise FrameError(f"pixels backbone: frames must be [T, {self.input_size[0]}, {self.input_size[1]}, 3], "
                             f"got {f.shape}")
        cells = f.reshape(len(f), h, BLOCK[0], w, BLOCK[1], 3).astype(np.float32).mean((2, 4)) / 255.0
        return cells.reshape(len(f), -1)

    def stream(self, pad_to: int | None = None) -> _Stream:
        return _Stream(self)


def save_folder(out_dir: str | os.PathLike, grid: tuple[int, int] = (8, 8)) -> Path:
    """Write a pixels backbone folder (``config.json`` and an empty ``params.safetensors``)."""
    return save_converted(out_dir, KIND, {"grid": [int(grid[0]), int(grid[1])]}, {},
                          source={"pixels": "frames downsampled, no network"})
