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

With ``plan: true`` in its config (``width`` 256, :data:`PLAN_ENCODING`; :func:`save_folder` with ``plan=True``) the
backbone is the *control* that knows what no frame shows: dims ``0:192`` as above, then the scripted player's
hidden state before it decides at that frame (:func:`encode_plan`, dims ``192:256``, layout :data:`PLAN_LAYOUT`):
its mode, the mode timer, each overlay key's frames left (as ``1 / left``: 1 on its last frame), the sprint,
look and target-cooldown counters, the AR(1) mouse jitter ``jx, jy``, the target's bearing and distance, the
``lost`` / ``still`` counters, the GUI plan's step, and the player's per-episode traits. An adapter that closes
the gap to the floor on these features and not on the plain ones shows that the gap is the hidden plan.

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
PLAN_ENCODING = "jaxadapter.truth-plan/1"  # the same, for the plan variant's dims 192:256
PLAN_WIDTH = 256
MODES = ("idle", "explore", "turn", "target", "linger")
# the keys and buttons a Player holds through its overlay counters (Player._rand_key_overlays, _explore, _gui)
OVERLAY_KEYS = (S.KEY_SPACE, S.KEY_A, S.KEY_D, S.KEY_S, S.KEY_SHIFT, S.KEY_Q, 1, *S.UNMAPPED_KEYS, S.KEY_F,
                *S.KEY_DIGITS, "wheel", S.KEY_E, S.KEY_ESC)
GUI_STEPS = ("none", "wait", "move", "click", "close")
PLAN_LAYOUT = {  # name -> (first dim, dims); encode_plan's order
    "mode": (192, len(MODES)),  # one-hot
    "timer": (197, 3),  # timer / 400, min(timer, 40) / 40, timer <= 1 (the mode's timer runs out in this decision)
    "overlay": (200, len(OVERLAY_KEYS)),  # 1 / frames left, 0 where the key has no overlay
    "sprint": (224, 2),  # sprint_left > 0, sprint_left / 80
    "look": (226, 3),  # look_left > 0, look_left / 14, (turn_rate + 16) / 32
    "cooldown": (229, 2),  # cooldown > 0, cooldown / 150
    "jitter": (231, 3),  # jx / 24 + 0.5, jy / 24 + 0.5, the player's jitter scale / 3
    "target": (234, 4),  # a target is set, (sin, cos of its bearing from the view) / 2 + 0.5, distance / 24
    "lost_still": (238, 2),  # lost / 16, still / 26
    "gui": (240, 11),  # GUI_STEPS one-hot, gui_t / (the wait's length or 80), the wait ends now, E still held / 3,
    # the move's slot relative to the cursor (x / 1280 + 0.5, y / 720 + 0.5), plan steps left / 14
    "flags": (251, 2),  # timer_fwd (walk while turning), linger_attack
    "traits": (253, 3),  # pitch_pref / 14, turn_gain / 0.5, max_rate / 16
}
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


def _unit(x: float) -> float:
    return float(min(max(x, 0.0), 1.0))


def encode_plan(player: S.Player, world: S.World) -> np.ndarray:
    """float32 ``[64]``: the hidden state of ``player`` before it decides at the frame ``world`` is observed at
    (dims ``192:256`` of the plan variant; :data:`PLAN_LAYOUT`), every value in [0, 1]."""
    out = np.zeros(PLAN_WIDTH - WIDTH, np.float32)

    def put(name: str, values) -> None:
        lo, n = PLAN_LAYOUT[name]
        values = np.asarray(values, np.float32).ravel()
        assert values.size == n, (name, values.size, n)
        out[lo - WIDTH : lo - WIDTH + n] = values

    p = player
    put("mode", [p.mode == m for m in MODES])
    put("timer", [_unit(p.timer / 400), _unit(p.timer / 40), p.timer <= 1])
    put("overlay", [1.0 / max(p.overlay[k], 1) if k in p.overlay else 0.0 for k in OVERLAY_KEYS])
    put("sprint", [p.sprint_left > 0, _unit(p.sprint_left / 80)])
    put("look", [p.look_left > 0, _unit(p.look_left / 14), _unit((p.turn_rate + 16) / 32)])
    put("cooldown", [p.cooldown > 0, _unit(p.cooldown / 150)])
    put("jitter", [_unit(p.jx / 24 + 0.5), _unit(p.jy / 24 + 0.5), _unit(p.jitter / 3)])
    tgt = [0.0, 0.5, 0.5, 0.0]
    if p.target is not None:
        tx, ty = p.target
        err = math.radians((math.degrees(math.atan2(ty + 0.5 - world.y, tx + 0.5 - world.x)) - world.yaw + 180) % 360 - 180)
        tgt = [1.0, math.sin(err) / 2 + 0.5, math.cos(err) / 2 + 0.5, _unit(math.hypot(tx + 0.5 - world.x, ty + 0.5 - world.y) / 24)]
    put("target", tgt)
    put("lost_still", [_unit(p.lost / 16), _unit(p.still / 26)])
    step, arg = p.gui_plan[0] if p.gui_plan else ("none", None)
    gui = [step == g for g in GUI_STEPS]
    length = arg if step == "wait" else 80
    ex = ey = 0.0
    if step == "move":
        fx, fy = S.slot_center(arg)
        ex, ey = fx * 2 - world.cursor[0], fy * 2 - world.cursor[1]
    gui += [_unit(p.gui_t / max(length, 1)), step == "wait" and p.gui_t + 1 >= arg, _unit(p.gui_hold_e / 3),
            _unit(ex / 1280 + 0.5), _unit(ey / 720 + 0.5), _unit(len(p.gui_plan) / 14)]
    put("gui", gui)
    put("flags", [p.timer_fwd, p.linger_attack])
    put("traits", [_unit(p.pitch_pref / 14), _unit(p.turn_gain / 0.5), _unit(p.max_rate / 16)])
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

    def __init__(self, ep, rows: dict, origin: S.Origin, plan: bool = False):
        self.plan = plan
        offsets = segment_offsets(ep)
        segment = np.asarray(rows.get("segment", np.zeros(len(rows["frame"]), np.int64)))
        self.frames = origin.first_frame + np.asarray(offsets)[segment] + np.asarray(rows["frame"])
        self.replay = ReplayStream(origin)
        self.pos = 0
        self.labels: dict[str, list[int]] = {k: [] for k in LABELS}

    def _row(self, sim) -> np.ndarray:
        for k, v in frame_labels(sim.world, sim.rays).items():
            self.labels[k].append(v)
        f = encode_frame(sim.world, sim.rays)
        return np.concatenate([f, encode_plan(sim.player, sim.world)]) if self.plan else f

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
        self.plan = bool(config.get("plan", False))
        want_width, want_encoding = (PLAN_WIDTH, PLAN_ENCODING) if self.plan else (WIDTH, ENCODING)
        width = config.get("width", want_width)
        if width != want_width or config.get("encoding", want_encoding) != want_encoding:
            raise CheckpointError(f"{path}/config.json: a truth backbone{' with plan' if self.plan else ''} is "
                                  f"{want_encoding} at width {want_width}, not {config.get('encoding')} at width {width}")
        # the plain config stays as it was (its identity, hence the demo's cache folder, is unchanged)
        self.config = {"width": want_width, "encoding": want_encoding, **({"plan": True} if self.plan else {})}
        self.path = path
        self.feature_dim = want_width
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
        return TruthStream(ep, rows, found, self.plan)

    def stream(self, pad_to: int | None = None) -> _NoPixels:
        return _NoPixels()

    def encode(self, frames) -> np.ndarray:
        return _NoPixels().encode(frames)


def save_folder(out_dir: str | os.PathLike, plan: bool = False) -> Path:
    """Write a truth backbone folder (``config.json`` and an empty ``params.safetensors``); with ``plan`` the
    variant that also encodes the player's hidden state (module docstring)."""
    config = {"width": PLAN_WIDTH, "encoding": PLAN_ENCODING, "plan": True} if plan else {"width": WIDTH, "encoding": ENCODING}
    source = "the synthetic world's own state and its player's hidden state, replayed" if plan else \
        "the synthetic world's own state, replayed"
    return save_converted(out_dir, KIND, config, {}, source={"truth": source})


__all__ = ["KINDS", "LABELS", "OVERLAY_KEYS", "PLAN_LAYOUT", "PLAN_WIDTH", "WIDTH", "encode_plan", "frame_labels", "TruthBackbone", "encode_frame", "column_kinds", "crosshair_kind", "save_folder"]
