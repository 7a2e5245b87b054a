"""A backbone that sees the synthetic world's truth: per frame, what the frame shows as the world knows it.

``weights/NAME/config.json`` of kind ``"truth"`` (no parameters, no network; :func:`save_folder` writes one)
turns each recording of a synthetic folder into the world's own account of its frames: the recording's
simulation (:func:`jaxadapter.data.synthetic.origin`) is replayed exactly (observe without pixels, the
scripted player decides, the world steps) and every frame the cache keeps is encoded from the ray hits
and the world state, not from pixels. An adapter trained on these features measures what an adapter can do
when its backbone misses nothing on screen; the player's hidden state (its mode, timers, target) is not
in them, as it is not on screen.

The encoding (:func:`encode_frame`, ``width`` 192, the demo's backbones' width, so that the demo's compiled
adapter steps are shared), deterministic, every value in [0, 1]:

====================  ====  ===========================================================================
dims                  n     what
====================  ====  ===========================================================================
``0:160``             160   16 groups of 10 screen columns (render columns, left to right); per group
                            the fraction of its columns whose ray ends in each of the 9 :data:`KINDS`
                            (fog: nothing within view distance; stone ... bedrock), then the group's
                            nearest hit distance / ``VIEW_DIST``
``160:169``           9     the block under the crosshair, one-hot over :data:`KINDS` (fog: the centre
                            ray sees floor, sky or fog, no block face)
``169``               1     that block is within reach (the world's ``rays.crosshair``: attack works)
``170``               1     the inventory GUI is open
``171:180``           9     the hotbar slot, one-hot
``180``               1     pitch, ``(pitch + 90) / 180``
``181``               1     crack progress of the block being broken (damage / hardness; 0 if none)
``182``               1     eye height above the floor while jumping (``world.z``, blocks)
``183``, ``184``      2     sneaking, sprinting (the camera drops; the field of view widens)
``185``               1     nearest hit of the 16 centre columns / ``VIEW_DIST`` (the player's "wall ahead")
``186``, ``187``      2     mean hit distance of the left and right thirds / ``VIEW_DIST``
``188``, ``189``      2     the GUI cursor, x / 1280 and y / 720 (0 while the GUI is closed)
``190``               1     a stack is held on the GUI cursor
``191``               1     0 (reserved)
====================  ====  ===========================================================================

Beside the features the cache gets, per row, the :data:`LABELS` a probe is asked to read
(:func:`frame_labels`: the crosshair block and reach, the nearest target block's screen third, a wall close
ahead), so that :mod:`jaxadapter.probe` needs no second replay.

Only the extraction job can use it (through :meth:`TruthBackbone.episode_stream`, which it calls with the
episode and its rows): frames are not read at all, and a recording that is not a synthetic one (no
``synthetic.json`` entry beside it) stops the job with one error naming it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np

from ..data import synthetic as S
from ..errors import BackboneError, CheckpointError, ExtractError
from .checkpoints import save_converted

KIND = "truth"
WIDTH = 192
GROUPS = 16
KINDS = ("fog", "stone", "dirt", "oak_log", "oak_leaves", "coal_ore", "iron_ore", "diamond_ore", "bedrock")
GROUP_DIMS = len(KINDS) + 1
CROSSHAIR = GROUPS * GROUP_DIMS  # 160
REACH, GUI, HOTBAR, PITCH = CROSSHAIR + len(KINDS), CROSSHAIR + len(KINDS) + 1, CROSSHAIR + len(KINDS) + 2, 180
CRACK, JUMP, SNEAK, SPRINT, AHEAD, LEFT, RIGHT, CURSOR_X, CURSOR_Y, HELD = range(181, 191)
ENCODING = "jaxadapter.truth/1"  # changes whenever the layout above does (it is part of the identity)
assert S.BLOCKS[1][0] == KINDS[1] and S.BLOCKS[S.BEDROCK][0] == KINDS[-1] and HOTBAR + 9 == PITCH


def column_kinds(rays: S.Rays) -> np.ndarray:
    """int ``[RW]``: per render column the index into :data:`KINDS` of what its ray ends in (0: fog)."""
    far = rays.dist >= S.VIEW_DIST  # the ray caster ends a ray that hits nothing in a fogged stone wall
    return np.where(far, 0, rays.block.astype(np.int64))


def crosshair_kind(world: S.World, rays: S.Rays) -> int:
    """Index into :data:`KINDS` of the block face under the crosshair at any distance (0: none, or fog), by the
    ray caster's own test (``World.raycast``: the centre ray's hit height between the floor and the top)."""
    c = S.RW // 2
    tan_half = math.tan(math.radians(S.HFOV_DEG * (1.1 if world.sprinting else 1.0)) / 2)
    f = (S.RW / 2) / tan_half
    z = rays.eye - (S.RH / 2 - rays.horizon) * rays.dist[c] / f
    if not 0 <= z < S.WALL_H:
        return 0
    return int(column_kinds(rays)[c])


def encode_frame(world: S.World, rays: S.Rays) -> np.ndarray:
    """float32 ``[192]``: the frame whose ray hits are ``rays`` (world state as observed), laid out as the
    module docstring's table."""
    out = np.zeros(WIDTH, np.float32)
    kinds = column_kinds(rays).reshape(GROUPS, S.RW // GROUPS)
    dist = rays.dist.reshape(GROUPS, S.RW // GROUPS) / S.VIEW_DIST
    groups = out[:CROSSHAIR].reshape(GROUPS, GROUP_DIMS)
    groups[:, : len(KINDS)] = (kinds[:, :, None] == np.arange(len(KINDS))).mean(1)
    groups[:, -1] = dist.min(1)
    out[CROSSHAIR + crosshair_kind(world, rays)] = 1.0
    out[REACH] = rays.crosshair is not None
    out[GUI] = world.gui_open
    out[HOTBAR + world.hotbar] = 1.0
    out[PITCH] = (world.pitch + 90.0) / 180.0
    if world.damage_cell is not None and world.damage > 0:
        hardness = S.BLOCKS[world.grid[world.damage_cell[1], world.damage_cell[0]]][2]
        out[CRACK] = min(1.0, world.damage / max(hardness, 1))
    out[JUMP] = world.z
    out[SNEAK], out[SPRINT] = world.sneaking, world.sprinting
    c, third = S.RW // 2, S.RW // 3
    out[AHEAD] = rays.dist[c - 8 : c + 8].min() / S.VIEW_DIST
    out[LEFT], out[RIGHT] = rays.dist[:third].mean() / S.VIEW_DIST, rays.dist[-third:].mean() / S.VIEW_DIST
    if world.gui_open:
        out[CURSOR_X], out[CURSOR_Y] = world.cursor[0] / 1280.0, world.cursor[1] / 720.0
        out[HELD] = world.held is not None
    return out


LABELS = {  # the truth a probe is asked to read (jaxadapter.probe), per cached row: name -> classes
    "truth_crosshair": KINDS,  # the block face under the crosshair (crosshair_kind)
    "truth_reach": ("no", "yes"),  # that block is within reach (attack works)
    "truth_target": ("none", "left", "centre", "right"),  # the nearest log or ore within 12 blocks, by screen third
    "truth_wall": ("no", "yes"),  # a wall within 1.5 blocks of the 16 centre columns (the player turns away)
}
TARGET_DIST, WALL_DIST = 12.0, 1.5  # the scripted player's own thresholds (Player._visible_target, _explore)


def frame_labels(world: S.World, rays: S.Rays) -> dict[str, int]:
    """The :data:`LABELS` of one observed frame, as class indices."""
    ok = np.isin(rays.block, S.TARGETS) & (rays.dist < TARGET_DIST)
    target = 0
    if ok.any():  # the column the player would pick (Player._visible_target): the nearest such hit
        col = int(np.flatnonzero(ok)[np.argmin(rays.dist[ok])])
        target = 1 + min(3 * col // S.RW, 2)
    c = S.RW // 2
    return {"truth_crosshair": crosshair_kind(world, rays), "truth_reach": int(rays.crosshair is not None),
            "truth_target": target, "truth_wall": int(rays.dist[c - 8 : c + 8].min() < WALL_DIST)}


class ReplayStream:
    """Episode ``(seed, index)`` stepped forward with its own player's decisions, exactly as recorded."""

    def __init__(self, origin: S.Origin):
        self.sim = S.Simulation(origin.seed, origin.index)
        self.next = 0  # the frame observe() gives next

    def at(self, frame: int, fn):
        """``fn(sim)`` at simulation frame ``frame`` (observed: ``sim.rays`` and ``sim.world`` are that frame's,
        before its action). Frames must come in increasing order."""
        if frame < self.next - 1:
            raise ValueError(f"replay: frame {frame} asked after frame {self.next - 1}")
        while self.next <= frame:
            if self.next > 0:  # the frame observed last gets its action now
                self.sim.step(self.sim.decide())
            self.sim.observe(render=False)
            self.next += 1
        return fn(self.sim)


def find_origin(ep) -> S.Origin | None:
    """The :class:`~jaxadapter.data.synthetic.Origin` of a reader episode (``contractor.EpisodeFiles``): from the
    ``synthetic.json`` in the folder of its first recording or a folder above it."""
    first = Path(ep.segments[0][1]).resolve()
    for folder in first.parents:
        if (folder / S.ORIGINS).is_file():
            found = S.origin(folder, ep.name)
            if found is not None:
                return found
    return None


def segment_offsets(ep) -> list[int]:
    """Simulation frame of each segment's first line, relative to the episode's first: the lines before it
    (a segment's ``.jsonl`` has one line per simulated frame; a cut tail does not move the next segment)."""
    out, n = [], 0
    for _, jsonl in ep.segments:
        out.append(n)
        with open(jsonl, "rb") as f:
            n += sum(1 for _ in f)
    return out


class TruthStream:
    """The features of one episode's cached rows in order: :meth:`encode` takes the next ``len(frames)`` rows
    (the frames themselves are not looked at)."""

    def __init__(self, ep, rows: dict, origin: S.Origin):
        offsets = segment_offsets(ep)
        segment = np.asarray(rows.get("segment", np.zeros(len(rows["frame"]), np.int64)))
        self.frames = origin.first_frame + np.asarray(offsets)[segment] + np.asarray(rows["frame"])
        self.replay = ReplayStream(origin)
        self.pos = 0
        self.labels: dict[str, list[int]] = {k: [] for k in LABELS}

    def _row(self, sim) -> np.ndarray:
        for k, v in frame_labels(sim.world, sim.rays).items():
            self.labels[k].append(v)
        return encode_frame(sim.world, sim.rays)

    def encode(self, frames) -> np.ndarray:
        t = len(frames)
        want = self.frames[self.pos : self.pos + t]
        if len(want) != t:
            raise ExtractError(f"truth backbone: {t} frames asked past the episode's {len(self.frames)} rows")
        self.pos += t
        return np.stack([self.replay.at(int(f), self._row) for f in want])

    def arrays(self) -> dict[str, np.ndarray]:
        """The :data:`LABELS` of the rows encoded so far, int8 ``[rows]`` each (stored beside the features)."""
        return {k: np.asarray(v, np.int8) for k, v in self.labels.items()}


class _NoPixels:
    def encode(self, frames):
        raise BackboneError("the truth backbone reads the synthetic world's simulation, not frames: it encodes "
                            "recordings in the extraction job (python -m jaxadapter.extract), and cannot play online")


class TruthBackbone:
    """The world's truth as a backbone (see the module docstring). ``reads_pixels`` False: the extraction job
    hands it placeholders instead of decoded frames and asks :meth:`episode_stream` for each episode."""

    kind = KIND
    reads_pixels = False
    precision = "fp32"
    num_params = 0
    params: dict = {}

    def __init__(self, config: dict, path: str | None = None):
        width = config.get("width", WIDTH)
        if width != WIDTH or config.get("encoding", ENCODING) != ENCODING:
            raise CheckpointError(f"{path}/config.json: a truth backbone is {ENCODING} at width {WIDTH}, not "
                                  f"{config.get('encoding')} at width {width}")
        self.config = {"width": WIDTH, "encoding": ENCODING}
        self.path = path
        self.feature_dim = WIDTH
        self.input_size = (S.RH, S.RW)  # the ray caster's resolution: one ray per column
        self.identity = hashlib.sha256(json.dumps(self.config, sort_keys=True).encode()).hexdigest()
        self.preprocessing = {"reader": "jaxadapter.data.synthetic.Simulation replayed (no pixels)", "encoding": ENCODING}

    @classmethod
    def from_converted(cls, config: dict, path: str | None = None) -> TruthBackbone:
        return cls(config, path)

    def episode_stream(self, ep, rows: dict) -> TruthStream:
        """The stream of episode ``ep`` (``contractor.EpisodeFiles``) whose cached rows are ``rows`` (the reader's
        arrays: ``frame`` and ``segment`` say which frame each row is)."""
        found = find_origin(ep)
        if found is None:
            raise ExtractError(
                f"{ep.segments[0][1]}: recording {ep.name!r} is not a synthetic one (no synthetic.json entry beside "
                f"it names its simulation); the truth backbone encodes only recordings written by "
                f"python -m jaxadapter.synthetic")
        return TruthStream(ep, rows, found)

    def stream(self, pad_to: int | None = None) -> _NoPixels:
        return _NoPixels()

    def encode(self, frames) -> np.ndarray:
        return _NoPixels().encode(frames)


def save_folder(out_dir: str | os.PathLike) -> Path:
    """Write a truth backbone folder (``config.json`` and an empty ``params.safetensors``)."""
    return save_converted(out_dir, KIND, {"width": WIDTH, "encoding": ENCODING}, {},
                          source={"truth": "the synthetic world's own state, replayed"})


__all__ = ["KINDS", "LABELS", "WIDTH", "frame_labels", "TruthBackbone", "encode_frame", "column_kinds", "crosshair_kind", "save_folder"]
