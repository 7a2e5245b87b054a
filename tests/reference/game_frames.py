"""Raw game-like frames for the from-raw-frames tests: 640x360 uint8 RGB, as a recording or MineRL gives them."""

from __future__ import annotations

import numpy as np

from jaxadapter.data import contractor

H, W = 360, 640


def raw_frames(seed: int) -> np.ndarray:
    """Five 640x360 uint8 RGB frames: 8-pixel blocks of flat colour, a sky gradient over blocks, textured
    blocks, pure noise, and blocks with the GUI cursor drawn (the reader's own ``draw_cursor``)."""
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, (H // 8, W // 8, 3)).repeat(8, 0).repeat(8, 1)
    yy, xx = (np.mgrid[0:H, 0:W] / np.array([H, W]).reshape(2, 1, 1))[..., None]
    sky = np.array([90, 150, 250]) * (1 - yy) + np.array([235, 240, 255]) * yy * (0.9 + 0.1 * xx)
    sky[H // 2 :] = blocks[H // 2 :]
    texture = blocks * 0.8 + rng.integers(0, 52, (H, W, 3))
    noise = rng.integers(0, 256, (H, W, 3))
    cursor = blocks.astype(np.uint8)
    contractor.draw_cursor(cursor, *rng.uniform([0, 0], [1280, 720]))
    frames = np.stack([blocks, sky, texture, noise, cursor]).clip(0, 255).astype(np.uint8)
    assert not np.array_equal(frames[4], blocks.astype(np.uint8))  # the cursor is there
    return frames
