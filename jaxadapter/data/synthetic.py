"""A synthetic Minecraft-like world and a scripted player that write contractor-format recordings.

``python -m jaxadapter.synthetic --out DIR --episodes N --frames T --seed S`` (or :func:`write_dataset`)
writes ``<alias>-<session>-<date>-<time>.mp4`` (640x360, 20 fps, mp4v) + ``.jsonl`` pairs that
:mod:`jaxadapter.contractor` reads exactly like OpenAI's contractor data, for tests, benchmarks and
training runs on machines without the real recordings.

The world is a 2.5D block world rendered by ray casting a grid map (one ray per column at 160x90, upscaled
4x, nearest neighbour): two-block-high walls of stone, dirt, leaves, logs and ores, a textured floor, a sky
with sun and clouds, distance fog, a hand, a hotbar and an inventory GUI. Its rules are Minecraft's in
miniature: mouse counts x 0.15 turn the view (yaw, pitch), W/A/S/D move with collisions (sprint faster,
sneak slower and lower), space jumps with Minecraft's jump arc, holding attack cracks the block under the
crosshair (within reach) through ten visible stages and breaks it into the inventory, E opens the inventory
(the world dims, the panel shows the 36 slots, the mouse moves the cursor and clicks move stacks; the cursor
itself is *not* drawn, as in the real recordings, the reader draws it), 1-9 and the scroll wheel change the
highlighted hotbar slot, Q drops one item of the selected stack.

The scripted player decides from what is on screen (the ray hits of the frame it sees): it walks, turns
towards a visible log or ore, walks up to it, attacks it until it breaks, turns away from walls it is about
to hit, idles, jumps, strafes, opens the inventory to shuffle stacks, changes hotbar slots, and moves the
mouse with human-like jitter. Keys and mouse motion persist over frames, so forward and the null action
dominate and the next action is predictable from the frames and the past actions. A quarter of the
episodes start with the recorder's "stuck attack" (mouse button 0 reported down until the player first
presses it), which the reader's fix removes.

The frame loop, :class:`Simulation` (observe, the player decides, the world steps), is the one the
environment of :mod:`jaxadapter.data.env` runs, with any policy's actions in place of the player's.

A line's state fields (``hotbar``, ``isGuiOpen``, ``yaw``, ``pitch``, positions, ``inventory``) describe
the frame it is paired with, i.e. the state *before* the line's action takes effect. Everything is
deterministic in ``(seed, episode index)``; an episode of T frames is the first T frames of a longer one.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..utils import atomic_write_json, progress_bar
from .contractor import CAMERA_SCALER, EpisodeFiles

WIDTH, HEIGHT, FPS = 640, 360, 20
RW, RH = 160, 90  # render resolution, upscaled by 4
HFOV_DEG = 90.0
VIEW_DIST = 18.0
EYE = 1.62
SNEAK_EYE = 1.27
WALL_H = 2.0
REACH = 4.5
MAP_SIZE = 48

# blocks: name, item dropped, frames of attack to break, base colour (RGB)
AIR, STONE, DIRT, LOG, LEAVES, COAL, IRON, DIAMOND, BEDROCK = range(9)
BLOCKS = (
    ("air", None, 0, (0, 0, 0)),
    ("stone", "cobblestone", 24, (125, 125, 125)),
    ("dirt", "dirt", 10, (134, 96, 67)),
    ("oak_log", "oak_log", 30, (102, 81, 51)),
    ("oak_leaves", None, 5, (60, 130, 40)),
    ("coal_ore", "coal", 36, (125, 125, 125)),
    ("iron_ore", "raw_iron", 42, (125, 125, 125)),
    ("diamond_ore", "diamond", 50, (125, 125, 125)),
    ("bedrock", None, 10**9, (60, 60, 60)),
)
TARGETS = (LOG, COAL, IRON, DIAMOND)
ITEM_COLOURS = {  # RGB icon colours
    "cobblestone": (110, 110, 110),
    "dirt": (134, 96, 67),
    "oak_log": (150, 115, 65),
    "coal": (30, 30, 30),
    "raw_iron": (216, 175, 147),
    "diamond": (90, 230, 220),
    "wooden_pickaxe": (170, 130, 70),
    "stone_pickaxe": (150, 150, 150),
    "torch": (250, 200, 60),
    "bread": (200, 150, 60),
    "apple": (220, 40, 40),
    "oak_planks": (180, 145, 90),
}
START_ITEMS = ("wooden_pickaxe", "stone_pickaxe", "torch", "bread", "apple", "oak_planks", "dirt")

K = "key.keyboard."
KEY_W, KEY_A, KEY_S, KEY_D = K + "w", K + "a", K + "s", K + "d"
KEY_SPACE, KEY_SHIFT, KEY_CTRL = K + "space", K + "left.shift", K + "left.control"
KEY_E, KEY_Q, KEY_ESC, KEY_F = K + "e", K + "q", K + "escape", K + "f"
KEY_DIGITS = tuple(K + str(i) for i in range(1, 10))
UNMAPPED_KEYS = (K + "t", K + "f3", K + "tab", K + "c")

# inventory GUI layout in frame pixels (the recorder's mouse x/y are twice these)
SLOT = 22
GUI_W, GUI_H = 9 * SLOT + 14, 3 * SLOT + SLOT + 96
GUI_X0, GUI_Y0 = (WIDTH - GUI_W) // 2, (HEIGHT - GUI_H) // 2
HOTBAR_X0, HOTBAR_Y0 = (WIDTH - 9 * SLOT - 4) // 2, HEIGHT - SLOT - 6

_ADJ = ("cheeky", "brave", "sleepy", "jumpy", "woozy", "gimpy", "wiggy", "gloppy", "zesty", "mellow")
_COL = ("cornflower", "teal", "sangria", "denim", "ruby", "jade", "aquamarine", "persimmon", "amber", "lilac")
_ANI = ("setter", "otter", "bat", "panda", "ostrich", "tapir", "ferret", "heron", "lynx", "badger")


# ------------------------------------------------------------------------------------------ assets


def _clamp(v: float, lo: float, hi: float) -> float:
    return min(max(v, lo), hi)



@dataclass
class _Assets:
    tex: np.ndarray  # uint8 [n_blocks, 16, 16, 3] BGR wall textures
    floor: np.ndarray  # uint8 [n_floors, 16, 16, 3] BGR floor textures
    fog: np.ndarray  # float32 [3] BGR
    sky: np.ndarray  # uint8 [90, 720, 3] BGR panorama: elevation degree x half-degree azimuth
    crack: np.ndarray  # bool [10, 16, 16] crack stages
    icons: dict  # item -> uint8 [14, 14, 3] BGR
    hotbar: np.ndarray  # uint8 [SLOT + 4, 9 * SLOT + 4, 3] BGR
    gui: np.ndarray  # uint8 [GUI_H, GUI_W, 3] BGR


def _noise_tex(rng, base, amp, size=16):
    t = np.asarray(base, np.float32) + rng.normal(0, amp, (size, size, 1)).astype(np.float32)
    return t


def _make_assets() -> _Assets:
    rng = np.random.default_rng(20220715)  # fixed: every episode shares the look of its blocks
    tex = np.zeros((len(BLOCKS), 16, 16, 3), np.float32)
    for b, (_, _, _, rgb) in enumerate(BLOCKS):
        tex[b] = _noise_tex(rng, rgb, 12)
    tex[DIRT] += rng.normal(0, 10, (16, 16, 1))
    bark = np.where((np.arange(16) % 4 == 0)[None, :, None], -28.0, 0.0)
    tex[LOG] += bark + rng.normal(0, 8, (16, 1, 1))
    tex[LEAVES] *= np.where(rng.random((16, 16, 1)) < 0.25, 0.55, 1.0)
    tex[BEDROCK] = _noise_tex(rng, (70, 70, 70), 35)
    for b, colour in ((COAL, (25, 25, 25)), (IRON, (216, 175, 147)), (DIAMOND, (90, 230, 220))):
        for _ in range(6):
            y, x = rng.integers(1, 14, 2)
            tex[b, y : y + 2, x : x + 2] = colour
    tex[:, 0, :] *= 0.85  # block seams
    tex[:, :, 0] *= 0.9
    tex = np.clip(tex, 0, 255)[..., ::-1].astype(np.uint8)

    floors = []
    for base in ((95, 159, 53), (120, 120, 120), (218, 207, 163)):  # grass, stone, sand
        f = _noise_tex(rng, base, 9)
        f[0, :] *= 0.9
        f[:, 0] *= 0.9
        floors.append(f)
    floor = np.clip(np.stack(floors), 0, 255)[..., ::-1].astype(np.uint8)

    horizon, zenith = np.array([185, 210, 255.0]), np.array([110, 150, 240.0])  # RGB
    elev = np.arange(90, dtype=np.float32)[:, None, None]
    w = np.clip(elev / 60.0, 0, 1)
    sky = (horizon * (1 - w) + zenith * w) * np.ones((1, 720, 1))
    az = np.arange(720)[None, :] / 2.0
    for _ in range(14):  # clouds
        ca, ce = rng.uniform(0, 360), rng.uniform(8, 45)
        wa, we = rng.uniform(6, 20), rng.uniform(2, 5)
        da = (az - ca + 180) % 360 - 180
        m = (np.abs(da) < wa) & (np.abs(elev[:, :, 0] - ce) < we)
        sky[m] = sky[m] * 0.2 + 0.8 * 250
    da = (az - 135 + 180) % 360 - 180
    sun = (np.abs(da) < 4) & (np.abs(elev[:, :, 0] - 35) < 4)
    sky[sun] = (255, 250, 200)
    sky = np.clip(sky, 0, 255)[..., ::-1].astype(np.uint8)

    crack = np.zeros((10, 16, 16), bool)
    walkers = [np.array([8.0, 8.0]) for _ in range(5)]
    dirs = [rng.normal(0, 1, 2) for _ in range(5)]
    acc = np.zeros((16, 16), bool)
    for s in range(10):
        for _ in range(5):
            for k in range(5):
                dirs[k] = dirs[k] + rng.normal(0, 0.6, 2)
                dirs[k] /= np.linalg.norm(dirs[k]) + 1e-9
                walkers[k] = np.clip(walkers[k] + dirs[k], 0, 15)
                acc[int(walkers[k][0]), int(walkers[k][1])] = True
        crack[s] = acc

    icons = {}
    for name, rgb in ITEM_COLOURS.items():
        ic = np.empty((14, 14, 3), np.float32)
        ic[:] = rgb
        ic[2:12, 2:12] *= 1.1
        ic[:, :2] *= 0.6
        ic[:, 12:] *= 0.6
        ic[:2] *= 0.6
        ic[12:] *= 0.6
        icons[name] = np.clip(ic, 0, 255)[..., ::-1].astype(np.uint8)

    hot = np.full((SLOT + 4, 9 * SLOT + 4, 3), 60, np.uint8)
    for i in range(9):
        x = 2 + i * SLOT
        hot[3 : SLOT + 1, x + 1 : x + SLOT - 1] = 100
        hot[4 : SLOT, x + 2 : x + SLOT - 2] = 80
    gui = np.full((GUI_H, GUI_W, 3), 198, np.uint8)
    gui[:2] = gui[:, :2] = 255
    gui[-2:] = gui[:, -2:] = 85
    gui[8:88, 8:80] = 40  # player preview
    for r in range(4):
        for c in range(9):
            x, y = _slot_xy_local(r, c)
            gui[y : y + SLOT - 2, x : x + SLOT - 2] = 139
            gui[y + 1 : y + SLOT - 2, x + 1 : x + SLOT - 2] = 160
    return _Assets(tex, floor, np.array(horizon[::-1], np.float32), sky, crack, icons, hot, gui)


def _slot_xy_local(r: int, c: int) -> tuple[int, int]:
    """Top-left of GUI slot row ``r`` (0..2 main, 3 hotbar), column ``c``, inside the panel."""
    y = 96 + r * SLOT + (6 if r == 3 else 0)
    return 7 + c * SLOT, y - 6


def slot_center(slot: int) -> tuple[float, float]:
    """Frame-pixel centre of inventory slot 0..35 in the GUI (0-8 hotbar row, 9-35 the main rows)."""
    r, c = (3, slot) if slot < 9 else ((slot - 9) // 9, (slot - 9) % 9)
    x, y = _slot_xy_local(r, c)
    return GUI_X0 + x + (SLOT - 2) / 2, GUI_Y0 + y + (SLOT - 2) / 2


def _slot_at(fx: float, fy: float) -> int | None:
    for s in range(36):
        cx, cy = slot_center(s)
        if abs(fx - cx) <= SLOT / 2 and abs(fy - cy) <= SLOT / 2:
            return s
    return None


_ASSETS: _Assets | None = None


def _assets() -> _Assets:
    global _ASSETS
    if _ASSETS is None:
        _ASSETS = _make_assets()
    return _ASSETS


N_FOG = 16
_ROWS = (np.arange(RH, dtype=np.float32) + 0.5)[:, None]
_CAM = 2.0 * (np.arange(RW) + 0.5) / RW - 1.0
N_CROSS = 30  # grid lines a ray may cross within VIEW_DIST (|ray| <= 1.6 per unit of distance)
_KS = np.arange(1, N_CROSS + 1)
_OFF_FLOOR = N_FOG * 4 * len(BLOCKS) * 256
_OFF_SKY = _OFF_FLOOR + N_FOG * 2 * 256
_ATLAS: dict[int, np.ndarray] = {}
_COL_AZ: dict[float, np.ndarray] = {}


def _atlas(floor_kind: int) -> np.ndarray:
    """Colour atlas ``uint8 [n, 3]`` BGR: walls [fog, shade variant, block, v, u], floor [fog, tint, v, u], sky."""
    if floor_kind not in _ATLAS:
        A = _assets()
        fog_w = ((np.arange(N_FOG) + 0.5) / N_FOG) ** 1.5
        shade = np.array([1.0, 0.78, 0.25, 0.78 * 0.25], np.float32)  # x face, y face, cracked x, cracked y
        tex = A.tex.astype(np.float32)
        walls = tex[None, None] * shade[None, :, None, None, None, None]
        walls = walls * (1 - fog_w)[:, None, None, None, None, None] + A.fog * fog_w[:, None, None, None, None, None]
        fl = A.floor[floor_kind].astype(np.float32)[None, None] * np.array([1.0, 0.9], np.float32)[None, :, None, None, None]
        fl = fl * (1 - fog_w)[:, None, None, None, None] + A.fog * fog_w[:, None, None, None, None]
        parts = [walls.reshape(-1, 3), fl.reshape(-1, 3), A.sky.reshape(-1, 3).astype(np.float32)]
        _ATLAS[floor_kind] = np.clip(np.concatenate(parts), 0, 255).astype(np.uint8)
    return _ATLAS[floor_kind]


def _col_az(tan_half: float) -> np.ndarray:
    """Azimuth offset (degrees) of each render column from the view direction."""
    if tan_half not in _COL_AZ:
        cam = 2.0 * (np.arange(RW) + 0.5) / RW - 1.0
        _COL_AZ[tan_half] = np.degrees(np.arctan(cam * tan_half))
    return _COL_AZ[tan_half]


# ------------------------------------------------------------------------------------------- world


@dataclass
class Rays:
    """One frame's ray hits: per column ``[RW]`` arrays, plus what sits under the crosshair."""

    dist: np.ndarray  # perpendicular distance to the wall
    block: np.ndarray  # block id hit
    cell_x: np.ndarray
    cell_y: np.ndarray
    side: np.ndarray  # 0: an x face, 1: a y face
    u: np.ndarray  # texel column 0..15
    ray_x: np.ndarray
    ray_y: np.ndarray
    horizon: float  # horizon row at render resolution
    eye: float
    crosshair: tuple[int, int] | None  # the cell under the crosshair within reach


@dataclass
class Intent:
    """What the player's hands do in one frame."""

    keys: frozenset = frozenset()
    buttons: frozenset = frozenset()  # mouse buttons held
    dx: int = 0
    dy: int = 0
    wheel: int = 0


def _generate_map(rng, n: int = MAP_SIZE) -> np.ndarray:
    g = rng.random((n, n)) < 0.45
    for _ in range(4):  # cellular-automaton caves
        p = np.pad(g, 1, constant_values=True)
        nb = sum(p[1 + dy : n + 1 + dy, 1 + dx : n + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx)
        g = np.where(g, nb >= 4, nb >= 5)
    grid = np.where(g, STONE, AIR).astype(np.uint8)
    dirt = rng.random((n // 4 + 1, n // 4 + 1)) < 0.35
    dirt = np.kron(dirt, np.ones((4, 4), bool))[:n, :n]
    grid[(grid == STONE) & dirt] = DIRT
    open_ = grid == AIR
    p = np.pad(open_, 1)
    near_air = (p[:-2, 1:-1] | p[2:, 1:-1] | p[1:-1, :-2] | p[1:-1, 2:]) & ~open_
    r = rng.random((n, n))
    grid[near_air & (r < 0.015)] = DIAMOND
    grid[near_air & (r >= 0.015) & (r < 0.055)] = IRON
    grid[near_air & (r >= 0.055) & (r < 0.13)] = COAL
    p = np.pad(open_, 1)
    roomy = open_ & (sum(p[1 + dy : n + 1 + dy, 1 + dx : n + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)) == 9)
    trees = roomy & (rng.random((n, n)) < 0.05)
    for y, x in np.argwhere(trees):
        grid[y, x] = LOG
        for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            if grid[y + dy, x + dx] == AIR and rng.random() < 0.5:
                grid[y + dy, x + dx] = LEAVES
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = BEDROCK
    return grid


def _largest_open_region(grid: np.ndarray, rng) -> tuple[float, float]:
    n = grid.shape[0]
    seen = np.zeros_like(grid, bool)
    best: list = []
    for y0, x0 in np.argwhere(grid == AIR):
        if seen[y0, x0]:
            continue
        comp, stack = [], [(y0, x0)]
        seen[y0, x0] = True
        while stack:
            y, x = stack.pop()
            comp.append((y, x))
            for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                yy, xx = y + dy, x + dx
                if 0 <= yy < n and 0 <= xx < n and not seen[yy, xx] and grid[yy, xx] == AIR:
                    seen[yy, xx] = True
                    stack.append((yy, xx))
        if len(comp) > len(best):
            best = comp
    y, x = best[int(rng.integers(len(best)))]
    # fill the other pockets so the player never sees unreachable caves behind thin walls
    keep = np.zeros_like(seen)
    for cy, cx in best:
        keep[cy, cx] = True
    grid[(grid == AIR) & ~keep] = STONE
    return x + 0.5, y + 0.5


class World:
    """The world state and its rules; :meth:`raycast`, :meth:`render` and :meth:`step` per frame."""

    def __init__(self, rng: np.random.Generator):
        self.grid = _generate_map(rng)
        self.x, self.y = _largest_open_region(self.grid, rng)
        self.yaw = float(rng.uniform(0, 360))
        self.pitch = float(rng.uniform(0, 12))
        self.z, self.vz = 0.0, 0.0
        self.floor_kind = int(rng.integers(0, 3))
        self.inventory: list[list | None] = [None] * 36
        for i, item in enumerate(rng.choice(START_ITEMS, size=int(rng.integers(3, 7)), replace=False)):
            self.inventory[int(rng.integers(0, 9)) if i == 0 else i] = [str(item), int(rng.integers(1, 17))]
        self.hotbar = 0
        self.gui_open = False
        self.cursor = [640.0, 360.0]  # recorder pixels (1280x720)
        self.held: list | None = None
        self.damage_cell: tuple[int, int] | None = None
        self.damage = 0
        self.swing = 0
        self.sneaking = False
        self.sprinting = False
        self.tick = int(rng.integers(1000, 200000))
        self.stats: dict[str, int] = {}
        self.assets = _assets()

    # -------------------------------------------------------------------------------- view
    def raycast(self) -> Rays:
        """Cast one ray per render column against the grid.

        All rays start at the player, so instead of stepping cell by cell the crossings of every ray with
        the next :data:`N_CROSS` vertical and horizontal grid lines are computed at once and the first
        solid cell behind a crossing is the hit (the perpendicular distance is the ray parameter, as in a
        classic DDA ray caster with a camera plane). Rays that hit nothing within :data:`VIEW_DIST` end in
        fog.
        """
        th = math.radians(self.yaw)
        tan_half = math.tan(math.radians(HFOV_DEG * (1.1 if self.sprinting else 1.0)) / 2)
        cam = _CAM
        rx = math.cos(th) - math.sin(th) * tan_half * cam
        ry = math.sin(th) + math.cos(th) * tan_half * cam
        rx = np.where(np.abs(rx) < 1e-9, 1e-9, rx)
        ry = np.where(np.abs(ry) < 1e-9, 1e-9, ry)
        n = self.grid.shape[0]
        k = _KS[None, :]  # 1..N_CROSS
        # the k-th vertical grid line a ray crosses, and the cell it enters there; then the same for y
        fx, fy = math.floor(self.x), math.floor(self.y)
        posx, posy = (rx > 0)[:, None], (ry > 0)[:, None]
        t_x = (np.where(posx, fx + k, fx + 1 - k) - self.x) / rx[:, None]  # [RW, N_CROSS]
        cell_xx = np.where(posx, fx + k, fx - k)
        cell_xy = np.floor(self.y + t_x * ry[:, None]).astype(np.int64)
        t_y = (np.where(posy, fy + k, fy + 1 - k) - self.y) / ry[:, None]
        cell_yy = np.where(posy, fy + k, fy - k)
        cell_yx = np.floor(self.x + t_y * rx[:, None]).astype(np.int64)
        sol_x = (self.grid[np.clip(cell_xy, 0, n - 1), np.clip(cell_xx, 0, n - 1)] != AIR) & (t_x <= VIEW_DIST)
        sol_y = (self.grid[np.clip(cell_yy, 0, n - 1), np.clip(cell_yx, 0, n - 1)] != AIR) & (t_y <= VIEW_DIST)
        rows = np.arange(RW)
        kx, ky = sol_x.argmax(1), sol_y.argmax(1)
        tx = np.where(sol_x[rows, kx], t_x[rows, kx], np.inf)
        ty = np.where(sol_y[rows, ky], t_y[rows, ky], np.inf)
        side = (ty < tx).astype(np.int64)
        far = np.isinf(tx) & np.isinf(ty)
        dist = np.where(side == 0, tx, ty)
        mx = np.where(side == 0, cell_xx[rows, kx], cell_yx[rows, ky])
        my = np.where(side == 0, cell_xy[rows, kx], cell_yy[rows, ky])
        mx, my = np.clip(mx, 0, n - 1), np.clip(my, 0, n - 1)
        block = np.where(far, STONE, self.grid[my, mx]).astype(np.uint8)
        dist = np.maximum(np.where(far, VIEW_DIST, dist), 1e-3)
        wall_x = np.where(side == 0, self.y + dist * ry, self.x + dist * rx)
        u = ((wall_x - np.floor(wall_x)) * 16).astype(np.int64) & 15
        f = (RW / 2) / tan_half
        horizon = RH / 2 - f * math.tan(math.radians(self.pitch))
        eye = (SNEAK_EYE if self.sneaking else EYE) + self.z
        c = RW // 2
        z_center = eye - (RH / 2 - horizon) * dist[c] / f
        crosshair = None
        if 0 <= z_center < WALL_H and dist[c] <= REACH and block[c] != BEDROCK:
            crosshair = (int(mx[c]), int(my[c]))
        return Rays(dist, block, mx, my, side, u, rx, ry, horizon, eye, crosshair)

    def render(self, rays: Rays) -> np.ndarray:
        """The frame the player sees: BGR uint8 ``[360, 640, 3]``.

        Every low-resolution pixel is one lookup into a colour atlas (fogged, shaded and cracked variants
        of the wall textures, fogged floor textures, the sky panorama), which keeps a frame near a
        millisecond.
        """
        import cv2

        A = self.assets
        atlas = _atlas(self.floor_kind)
        nb = len(BLOCKS)
        tan_half = math.tan(math.radians(HFOV_DEG * (1.1 if self.sprinting else 1.0)) / 2)
        f = (RW / 2) / tan_half
        ys = _ROWS
        hz, eye = rays.horizon, rays.eye
        d = rays.dist.astype(np.float32)
        fq = np.minimum((d * (N_FOG / VIEW_DIST)).astype(np.int32), N_FOG - 1)
        wall_base = ((fq * 4 + rays.side.astype(np.int32)) * nb + rays.block) * 256 + rays.u.astype(np.int32)  # [RW]
        z = eye - (ys - hz) * (d / f)[None, :]  # [RH, RW] height of the wall point seen
        wall = (z >= 0) & (z < WALL_H)
        tv = ((np.ceil(z) - z) * 16).astype(np.int32) & 15  # texel row, 0 at the top of a block
        idx_wall = wall_base[None, :] + tv * 16
        if self.damage_cell is not None and self.damage > 0:
            hardness = BLOCKS[self.grid[self.damage_cell[1], self.damage_cell[0]]][2]
            stage = min(9, int(10 * self.damage / max(hardness, 1)))
            on = (rays.cell_x == self.damage_cell[0]) & (rays.cell_y == self.damage_cell[1])
            if on.any():
                cracked = on[None, :] & A.crack[stage][tv, rays.u[None, :]]
                idx_wall = idx_wall + cracked.astype(np.int32) * (2 * nb * 256)

        idx = np.empty((RH, RW), np.int32)
        h0 = int(min(max(math.ceil(hz - 0.5), 0), RH))  # first row below the horizon
        if h0 > 0:  # sky
            elev = np.degrees(np.arctan((hz - ys[:h0]) / f))
            ei = np.minimum(np.maximum(elev, 0), 89).astype(np.int32)  # [h0, 1]
            ai = (((self.yaw + _col_az(tan_half)) % 360) * 2).astype(np.int32) % 720  # [RW]
            idx[:h0] = _OFF_SKY + ei * 720 + ai[None, :]
        if h0 < RH:  # floor
            rowd = (eye * f / (ys[h0:] - hz)).astype(np.float32)  # [RH - h0, 1] distance of each floor row
            wx = self.x + rays.ray_x.astype(np.float32)[None, :] * rowd
            wy = self.y + rays.ray_y.astype(np.float32)[None, :] * rowd
            fwx, fwy = np.floor(wx), np.floor(wy)
            fu = ((wx - fwx) * 16).astype(np.int32) & 15
            fv = ((wy - fwy) * 16).astype(np.int32) & 15
            par = (fwx + fwy).astype(np.int32) & 1
            fqr = np.minimum((rowd * (N_FOG / VIEW_DIST)).astype(np.int32), N_FOG - 1)
            idx[h0:] = _OFF_FLOOR + ((fqr * 2 + par) * 16 + fv) * 16 + fu
        np.copyto(idx, idx_wall, where=wall)
        img = atlas[idx]  # [RH, RW, 3]
        if self.gui_open:
            img = ((img.astype(np.uint16) * 115) >> 8).astype(np.uint8)
        frame = cv2.resize(img, (WIDTH, HEIGHT), interpolation=cv2.INTER_NEAREST)
        self._draw_hud(frame)
        return frame

    def _draw_hud(self, frame: np.ndarray) -> None:
        import cv2

        A = self.assets
        if not self.gui_open:
            cx, cy = WIDTH // 2, HEIGHT // 2
            frame[cy - 1 : cy + 1, cx - 7 : cx + 7] = 235
            frame[cy - 7 : cy + 7, cx - 1 : cx + 1] = 235
            # the hand, swinging while attacking or using
            s = math.sin(math.pi * self.swing / 6) if self.swing else 0.0
            ox, oy = int(470 - 60 * s), int(300 + 25 * s + 4 * math.sin(self.tick * 0.3) * (self.sprinting or 0))
            hand = np.array([[ox, oy], [ox + 70, oy - 20], [ox + 130, HEIGHT + 10], [ox + 40, HEIGHT + 10]], np.int32)
            cv2.fillConvexPoly(frame, hand, (110, 150, 205))
            stack = self.inventory[self.hotbar]
            if stack is not None:
                ic = cv2.resize(A.icons[stack[0]], (36, 36), interpolation=cv2.INTER_NEAREST)
                y0, x0 = oy - 30, ox + 20
                frame[y0 : y0 + 36, x0 : x0 + 36] = ic
        y0, x0 = HOTBAR_Y0, HOTBAR_X0
        frame[y0 : y0 + SLOT + 4, x0 : x0 + 9 * SLOT + 4] = A.hotbar
        for i in range(9):
            stack = self.inventory[i]
            if stack is not None:
                frame[y0 + 5 : y0 + 19, x0 + 6 + i * SLOT : x0 + 20 + i * SLOT] = A.icons[stack[0]]
        sx = x0 + self.hotbar * SLOT
        cv2.rectangle(frame, (sx, y0), (sx + SLOT + 3, y0 + SLOT + 3), (255, 255, 255), 2)
        if self.gui_open:
            frame[GUI_Y0 : GUI_Y0 + GUI_H, GUI_X0 : GUI_X0 + GUI_W] = A.gui
            for s in range(36):
                stack = self.inventory[s]
                if stack is not None:
                    cx, cy = slot_center(s)
                    frame[int(cy) - 7 : int(cy) + 7, int(cx) - 7 : int(cx) + 7] = A.icons[stack[0]]
            if self.held is not None:  # the stack on the cursor (the cursor itself is not recorded)
                fx = int(_clamp(self.cursor[0] / 2, 7, WIDTH - 8))
                fy = int(_clamp(self.cursor[1] / 2, 7, HEIGHT - 8))
                frame[fy - 3 : fy + 11, fx - 3 : fx + 11] = A.icons[self.held[0]]

    # -------------------------------------------------------------------------------- rules
    def _add_item(self, item: str, n: int = 1) -> None:
        for s in range(36):
            st = self.inventory[s]
            if st is not None and st[0] == item and st[1] < 64:
                st[1] += n
                return
        for s in range(36):
            if self.inventory[s] is None:
                self.inventory[s] = [item, n]
                return

    def _stat(self, key: str, n: int = 1) -> None:
        self.stats[key] = self.stats.get(key, 0) + n

    def _solid(self, x: float, y: float, r: float = 0.3) -> bool:
        for ox in (-r, r):
            for oy in (-r, r):
                if self.grid[int(y + oy), int(x + ox)] != AIR:
                    return True
        return False

    def selected_slot(self, it: Intent, prev: Intent) -> int:
        """The hotbar slot after ``it``: a newly pressed digit key selects its slot (the last one wins), then the
        scroll wheel moves the selection; with the GUI open neither does anything."""
        if self.gui_open:
            return self.hotbar
        slot = self.hotbar
        new_keys = it.keys - prev.keys
        for i, k in enumerate(KEY_DIGITS):
            if k in new_keys:
                slot = i
        if it.wheel:
            slot = (slot - int(np.sign(it.wheel))) % 9
        return slot

    def state(self, milli: int, server_tick_ms: float | None = None) -> dict:
        """The state fields of a recorder line (the frame's state, before the line's action), in the recorder's
        order; ``serverTickDurationMs`` only when ``server_tick_ms`` is given (it is the server's, not the world's)."""
        s = {
            "isGuiOpen": self.gui_open,
            "isGuiInventory": self.gui_open,
            "hotbar": self.hotbar,
            "yaw": round((self.yaw + 180) % 360 - 180, 3),
            "pitch": round(self.pitch, 3),
            "xpos": round(self.x, 4),
            "ypos": round(64.0 + self.z, 4),
            "zpos": round(self.y, 4),
            "tick": self.tick,
            "milli": int(milli),
            "inventory": [{"type": s[0], "quantity": int(s[1])} for s in self.inventory if s is not None],
            "serverTick": self.tick,
        }
        if server_tick_ms is not None:
            s["serverTickDurationMs"] = server_tick_ms
        s["stats"] = dict(self.stats)
        return s

    def step(self, it: Intent, prev: Intent, rays: Rays) -> dict:
        """Apply one frame's intent; returns the events (``broke``: block id, ``opened``/``closed``)."""
        events: dict = {}
        new_keys = it.keys - prev.keys
        new_buttons = it.buttons - prev.buttons
        self.tick += 1
        self._stat("minecraft.custom:minecraft.play_time")
        self.swing = (self.swing + 1) % 6 if (self.swing or 0 in it.buttons or 1 in it.buttons) and not self.gui_open else 0
        if self.gui_open:
            self.cursor[0] = float(_clamp(self.cursor[0] + it.dx, 0, 1279))
            self.cursor[1] = float(_clamp(self.cursor[1] + it.dy, 0, 719))
            if 0 in new_buttons:
                s = _slot_at(self.cursor[0] / 2, self.cursor[1] / 2)
                if s is not None:
                    here = self.inventory[s]
                    if self.held is not None and here is not None and here[0] == self.held[0]:
                        here[1] += self.held[1]
                        self.held = None
                    else:
                        self.inventory[s], self.held = self.held, here
            if KEY_E in new_keys or KEY_ESC in new_keys:
                self.gui_open = False
                if self.held is not None:
                    self._add_item(*self.held)
                    self.held = None
                events["closed"] = True
            self.sprinting = False
            return events

        self.yaw = (self.yaw + it.dx * CAMERA_SCALER) % 360.0
        self.pitch = float(_clamp(self.pitch + it.dy * CAMERA_SCALER, -89.0, 89.0))
        self.hotbar = self.selected_slot(it, prev)
        self.sneaking = KEY_SHIFT in it.keys
        fwd = (KEY_W in it.keys) - (KEY_S in it.keys)
        strafe = (KEY_D in it.keys) - (KEY_A in it.keys)
        self.sprinting = KEY_CTRL in it.keys and fwd > 0 and not self.sneaking
        speed = 0.065 if self.sneaking else (0.28 if self.sprinting else 0.216)
        if fwd or strafe:
            th = math.radians(self.yaw)
            vx = fwd * math.cos(th) - strafe * math.sin(th)
            vy = fwd * math.sin(th) + strafe * math.cos(th)
            norm = math.hypot(vx, vy)
            vx, vy = vx / norm * speed, vy / norm * speed
            moved = 0.0
            if not self._solid(self.x + vx, self.y):
                self.x += vx
                moved += abs(vx)
            if not self._solid(self.x, self.y + vy):
                self.y += vy
                moved += abs(vy)
            self._stat("minecraft.custom:minecraft." + ("sprint_one_cm" if self.sprinting else "walk_one_cm"), int(moved * 100))
        if self.z == 0.0 and KEY_SPACE in it.keys:
            self.vz = 0.42
            self._stat("minecraft.custom:minecraft.jump")
        if self.z > 0.0 or self.vz > 0.0:
            self.z += self.vz
            self.vz = (self.vz - 0.08) * 0.98
            if self.z <= 0.0:
                self.z, self.vz = 0.0, 0.0
        if 0 in it.buttons and rays.crosshair is not None:
            if rays.crosshair != self.damage_cell:
                self.damage_cell, self.damage = rays.crosshair, 0
            self.damage += 1
            cx, cy = self.damage_cell
            block = int(self.grid[cy, cx])
            if self.damage >= BLOCKS[block][2]:
                self.grid[cy, cx] = AIR
                self._stat(f"minecraft.mine_block:minecraft.{BLOCKS[block][0]}")
                if BLOCKS[block][1]:
                    self._add_item(BLOCKS[block][1])
                    self._stat(f"minecraft.pickup:minecraft.{BLOCKS[block][1]}")
                self.damage_cell, self.damage = None, 0
                events["broke"] = block
        else:
            self.damage_cell, self.damage = None, 0
        if KEY_Q in new_keys and self.inventory[self.hotbar] is not None:
            st = self.inventory[self.hotbar]
            self._stat(f"minecraft.drop:minecraft.{st[0]}")
            st[1] -= 1
            if st[1] <= 0:
                self.inventory[self.hotbar] = None
        if KEY_E in new_keys:
            self.gui_open = True
            self.cursor = [640.0, 360.0]
            self.sprinting = False
            events["opened"] = True
        return events


# ------------------------------------------------------------------------------------------ player


class Player:
    """A scripted human: persistent keys and mouse, decisions from the ray hits of the current frame."""

    def __init__(self, rng: np.random.Generator, stuck_attack: bool):
        self.rng = rng
        self.sprint_prob = rng.uniform(0.2, 0.8)
        self.jitter = rng.uniform(0.8, 3.0)
        self.turn_gain = rng.uniform(0.25, 0.5)
        self.max_rate = rng.uniform(8, 16)  # degrees per frame
        self.pitch_pref = rng.uniform(2, 14)
        self.idle_rate = rng.uniform(0.003, 0.008)
        self.mode = "idle"
        self.timer = int(rng.integers(5, 25))
        self.target: tuple[int, int] | None = None
        self.lost = 0
        self.turn_rate = 0.0
        self.jx = self.jy = 0.0
        self.overlay: dict[str, int] = {}  # key or button -> frames left
        self.sprint_left = 0
        self.last_pos = (0.0, 0.0)
        self.still = 0
        self.gui_plan: list = []
        self.gui_t = 0
        self.gui_hold_e = 0
        self.timer_fwd = False
        self.look_left = 0
        self.linger_attack = False
        self.cooldown = 0
        self.stuck_attack = stuck_attack

    def _rand_key_overlays(self, explore: bool) -> None:
        r = self.rng
        ov = self.overlay
        if explore:
            if r.random() < 0.012:
                ov[KEY_SPACE] = int(r.integers(2, 6))
            if r.random() < 0.004:
                ov[KEY_A if r.random() < 0.5 else KEY_D] = int(r.integers(5, 16))
            if r.random() < 0.002:
                ov[KEY_S] = int(r.integers(3, 10))
            if r.random() < 0.002:
                ov[KEY_SHIFT] = int(r.integers(10, 30))
        if r.random() < 0.0015:
            ov[KEY_Q] = 1
        if r.random() < 0.003:
            ov[1] = int(r.integers(2, 6))  # use (right mouse button)
        if r.random() < 0.002:
            ov[str(r.choice(UNMAPPED_KEYS))] = int(r.integers(1, 4))
        if r.random() < 0.001:
            ov[KEY_F] = 1
        if r.random() < 0.006:
            if r.random() < 0.7:
                ov[KEY_DIGITS[int(r.integers(0, 9))]] = int(r.integers(1, 4))
            else:
                ov["wheel"] = 1

    def _pitch_dy(self, pitch: float, want: float, gain: float = 0.25) -> float:
        err = want - pitch
        return 0.0 if abs(err) < 1.5 else float(_clamp(err * gain, -6, 6)) / CAMERA_SCALER

    def _visible_target(self, w: World, rays: Rays) -> tuple[int, int] | None:
        ok = np.isin(rays.block, TARGETS) & (rays.dist < 12)
        if not ok.any():
            return None
        i = int(np.flatnonzero(ok)[np.argmin(rays.dist[ok])])
        return int(rays.cell_x[i]), int(rays.cell_y[i])

    def decide(self, w: World, rays: Rays) -> Intent:
        r = self.rng
        keys: set = set()
        buttons: set = set()
        dx = dy = 0.0
        self.jx = 0.85 * self.jx + r.normal(0, self.jitter)
        self.jy = 0.85 * self.jy + r.normal(0, self.jitter * 0.6)

        if w.gui_open:
            return self._gui(w)
        moved = math.hypot(w.x - self.last_pos[0], w.y - self.last_pos[1])
        self.last_pos = (w.x, w.y)

        c = RW // 2
        ahead = float(rays.dist[c - 8 : c + 8].min())
        mode = self.mode
        if mode == "idle":
            self.timer -= 1
            if r.random() < 0.3:
                dx, dy = self.jx * 0.5, self.jy * 0.5
            if self.timer <= 0:
                self.mode = "explore"
        elif mode == "turn":
            keys |= {KEY_W} if self.timer_fwd else set()
            dx = self.turn_rate / CAMERA_SCALER + self.jx
            dy = self._pitch_dy(w.pitch, self.pitch_pref) + self.jy
            self.timer -= 1
            if self.timer <= 0:
                self.mode = "explore"
        elif mode == "target":
            keys, buttons, dx, dy = self._toward_target(w, rays, moved)
        elif mode == "linger":
            if self.linger_attack:
                buttons.add(0)
            dx, dy = self.jx, self.jy
            self.timer -= 1
            if self.timer <= 0:
                self.mode = "explore"
                self.cooldown = int(r.integers(30, 150))
        else:
            keys, dx, dy = self._explore(w, rays, ahead, moved)
        self.sprint_left -= 1
        if self.mode in ("explore", "target", "turn"):
            self._rand_key_overlays(self.mode == "explore")
        wheel = self._apply_overlays(keys, buttons)
        if KEY_E in keys:  # humans stop moving to open the inventory
            keys -= {KEY_W, KEY_CTRL, KEY_A, KEY_D, KEY_S}
        return self._intent(keys, buttons, dx, dy, wheel)

    def _apply_overlays(self, keys: set, buttons: set) -> int:
        """Add the keys and buttons held over several frames (``overlay``) and count them down; the wheel turn."""
        wheel = 0
        for k in list(self.overlay):
            if k == "wheel":
                wheel = 1 if self.rng.random() < 0.5 else -1
            elif isinstance(k, int):
                buttons.add(k)
            else:
                keys.add(k)
            self.overlay[k] -= 1
            if self.overlay[k] <= 0:
                del self.overlay[k]
        return wheel

    def _toward_target(self, w: World, rays: Rays, moved: float) -> tuple[set, set, float, float]:
        """Turn to the target block, walk up to it and attack it; give up when it is lost or nothing moves."""
        r = self.rng
        keys: set = set()
        buttons: set = set()
        dx = dy = 0.0
        tx, ty = self.target
        if w.grid[ty, tx] == AIR:  # broken
            self.mode = "linger"
            self.timer = int(r.integers(2, 12))
            self.linger_attack = r.random() < 0.3
        else:
            vis = bool(((rays.cell_x == tx) & (rays.cell_y == ty)).any())
            self.lost = 0 if vis else self.lost + 1
            bearing = math.degrees(math.atan2(ty + 0.5 - w.y, tx + 0.5 - w.x))
            err = (bearing - w.yaw + 180) % 360 - 180
            dist = math.hypot(tx + 0.5 - w.x, ty + 0.5 - w.y)
            rate = float(_clamp(err * self.turn_gain, -self.max_rate, self.max_rate))
            dx = (rate / CAMERA_SCALER if abs(err) > 1.5 else 0.0) + self.jx * 0.5
            want = math.degrees(math.atan2(rays.eye - 1.0, max(dist - 0.5, 0.5)))
            dy = self._pitch_dy(w.pitch, want, 0.35) + self.jy * 0.5
            if abs(err) < 30 and dist > 2.0:
                keys.add(KEY_W)
                if dist > 6 and self.sprint_left > 0:
                    keys.add(KEY_CTRL)
            if rays.crosshair is not None and rays.crosshair != self.target and abs(err) < 12 and dist < 3.5:
                self.target = rays.crosshair  # something is in the way (leaves around a log): dig it
            on_it = rays.crosshair == self.target
            if on_it and (dist < 3.0 or r.random() < 0.1):
                buttons.add(0)
            busy = 0 in buttons or (KEY_W in keys and moved > 0.01) or abs(err) > 3
            self.still = 0 if busy else self.still + 1
            self.timer -= 1
            if self.lost > 15 or self.timer <= 0 or self.still > 25:
                self.cooldown = int(r.integers(20, 80))
                self._start_turn(rays)
        return keys, buttons, dx, dy

    def _explore(self, w: World, rays: Rays, ahead: float, moved: float) -> tuple[set, float, float]:
        """Walk (and sometimes sprint), look around; pick a visible target, turn from walls, idle, open the GUI."""
        r = self.rng
        keys: set = set()
        dx = 0.0
        fwd = r.random() > 0.03
        if fwd:
            keys.add(KEY_W)
            if self.sprint_left > 0:
                keys.add(KEY_CTRL)
        if self.sprint_left <= 0 and ahead > 6 and r.random() < 0.05 * self.sprint_prob:
            self.sprint_left = int(r.integers(20, 80))
        if r.random() < 0.025:
            self.turn_rate = float(r.uniform(-6, 6))
            self.look_left = int(r.integers(4, 14))
        if self.look_left > 0:
            self.look_left -= 1
            dx = self.turn_rate / CAMERA_SCALER
        dx += self.jx
        dy = self._pitch_dy(w.pitch, self.pitch_pref) + self.jy
        if KEY_W in keys and moved < 0.01:
            self.still += 1
        else:
            self.still = 0
        tgt = self._visible_target(w, rays) if self.cooldown <= 0 else None
        self.cooldown -= 1
        if tgt is not None and r.random() < 0.15:
            self.mode, self.target, self.timer, self.lost, self.still = "target", tgt, 400, 0, 0
        elif ahead < 1.4 or self.still > 8:
            if rays.crosshair is not None and r.random() < 0.2:  # dig through the wall
                self.mode, self.target, self.timer, self.lost, self.still = "target", rays.crosshair, 200, 0, 0
            else:
                self._start_turn(rays)
        elif r.random() < self.idle_rate:
            self.mode, self.timer = "idle", int(r.integers(10, 60))
        elif r.random() < 0.003:
            self.overlay[KEY_E] = int(r.integers(1, 4))
            self.gui_plan = []
        return keys, dx, dy

    def _intent(self, keys, buttons, dx, dy, wheel) -> Intent:
        return Intent(frozenset(keys), frozenset(buttons), int(round(dx)), int(round(dy)), int(wheel))

    def _start_turn(self, rays: Rays) -> None:
        r = self.rng
        left = float(rays.dist[: RW // 3].mean())
        right = float(rays.dist[-RW // 3 :].mean())
        sign = 1.0 if right > left + 0.3 else (-1.0 if left > right + 0.3 else (1.0 if r.random() < 0.5 else -1.0))
        total = r.uniform(60, 160)
        rate = r.uniform(6, 14)
        self.mode, self.turn_rate, self.timer = "turn", sign * rate, max(1, int(total / rate))
        self.timer_fwd = r.random() < 0.4
        self.still = 0

    def _gui(self, w: World) -> Intent:
        """Inventory scripts: wait, move to a stack, click, move to a slot, click, maybe again, close."""
        r = self.rng
        if not self.gui_plan:
            plan: list = [("wait", int(r.integers(3, 10)))]
            full = [s for s in range(36) if w.inventory[s] is not None]
            for _ in range(int(r.integers(1, 3))):
                if not full:
                    break
                src = int(r.choice(full))
                dst = int(r.integers(0, 9)) if r.random() < 0.6 else int(r.integers(9, 36))
                plan += [("move", src), ("click", 0), ("wait", int(r.integers(1, 4))), ("move", dst), ("click", 0), ("wait", int(r.integers(2, 8)))]
            plan += [("close", KEY_E if r.random() < 0.75 else KEY_ESC)]
            self.gui_plan = plan
            self.gui_t = 0
            self.gui_hold_e = self.overlay.pop(KEY_E, 0)  # the E that opened the GUI may still be down
            self.overlay.clear()
        step, arg = self.gui_plan[0]
        self.gui_t += 1
        keys: set = set()
        buttons: set = set()
        dx = dy = 0.0
        if self.gui_hold_e > 0:
            keys.add(KEY_E)
            self.gui_hold_e -= 1
        if step == "wait":
            if self.gui_t >= arg:
                self._next_gui()
        elif step == "move":
            fx, fy = slot_center(arg)
            ex, ey = fx * 2 - w.cursor[0], fy * 2 - w.cursor[1]
            if math.hypot(ex, ey) < 6 or self.gui_t > 80:
                self._next_gui()
            else:
                dx = float(_clamp(ex * 0.35, -70, 70)) + self.jx * 0.5
                dy = float(_clamp(ey * 0.35, -70, 70)) + self.jy * 0.5
        elif step == "click":
            buttons.add(0)
            if self.gui_t >= 2:
                self._next_gui()
        elif step == "close" and KEY_E not in keys:
            keys.add(arg)  # the world closes the GUI on this press
            self.overlay = {arg: int(r.integers(0, 3))} if r.random() < 0.5 else {}
            self.gui_plan = []
            self.mode, self.timer = "idle", int(r.integers(2, 8))
        if self.gui_t > 300:  # give up
            self.gui_plan = [("close", KEY_E)]
        return self._intent(keys, buttons, dx, dy, 0)

    def _next_gui(self) -> None:
        self.gui_plan.pop(0)
        self.gui_t = 0
        if not self.gui_plan:
            self.gui_plan = [("close", KEY_E)]


# ---------------------------------------------------------------------------------------- episodes


def _rng(seed: int, index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), stream]))


def session_prefix(seed: int, index: int) -> str:
    """``<alias>-<session>`` of episode ``index``: e.g. ``brave-teal-otter-1a2b3c4d5e6f``."""
    r = _rng(seed, index, 1)
    alias = f"{r.choice(_ADJ)}-{r.choice(_COL)}-{r.choice(_ANI)}"
    return f"{alias}-{r.bytes(6).hex()}"


def _start_time(seed: int, index: int) -> _dt.datetime:
    r = _rng(seed, index, 2)
    return _dt.datetime(2022, 7, 14, 8, 0, 0) + _dt.timedelta(seconds=int(r.integers(0, 2 * 86400)))


def segment_names(seed: int, index: int, frames: int, segment_frames: int | None = None) -> list[str]:
    """File stems of episode ``index``: one per segment of ``segment_frames`` frames (default: one)."""
    seg = frames if not segment_frames else segment_frames
    t0 = _start_time(seed, index)
    names = []
    for k in range(max(1, math.ceil(frames / seg))):
        t = t0 + _dt.timedelta(seconds=k * (seg / FPS + 2))
        names.append(f"{session_prefix(seed, index)}-{t:%Y%m%d-%H%M%S}")
    return names


class Simulation:
    """One episode frame by frame: the world, the scripted player and the clock of episode ``(seed, index)``.

    The loop the recorder (:func:`simulate_episode`) and the environment (:mod:`jaxadapter.data.env`) share::

        frame, state = sim.observe()     # ray hits, the frame (BGR) and the line's state fields
        intent = sim.decide()            # the scripted player's choice for this frame
        events = sim.step(intent)        # the world's rules (World.step) with any intent

    ``observe`` and ``decide`` draw from the episode's one random stream in the recorder's order, so a
    :class:`Simulation` stepped with its own decisions is the recorded episode exactly; stepped with other
    intents, the world follows the same rules and the player goes on deciding what it would do.
    """

    def __init__(self, seed: int, index: int):
        self.rng = _rng(seed, index, 0)
        self.world = World(self.rng)
        self.player = Player(self.rng, stuck_attack=(index % 4 == 3))
        self.t0_ms = int(_start_time(seed, index).replace(tzinfo=_dt.UTC).timestamp() * 1000)
        self.frame_index = 0
        self.prev = Intent()  # the intent applied last (the world's "new key" reference)
        self.rays: Rays | None = None

    def observe(self, render: bool = True) -> tuple[np.ndarray | None, dict]:
        """Ray hits of the current frame, the frame (BGR ``[360, 640, 3]``, None without ``render``) and its state."""
        self.rays = self.world.raycast()
        frame = self.world.render(self.rays) if render else None
        tick_ms = round(float(self.rng.uniform(8, 30)), 3)
        return frame, self.world.state(self.t0_ms + 50 * self.frame_index, tick_ms)

    def decide(self) -> Intent:
        """What the scripted player does in the frame last observed."""
        return self.player.decide(self.world, self.rays)

    def step(self, it: Intent) -> dict:
        """Apply ``it`` to the frame last observed; returns the world's events (see :meth:`World.step`)."""
        events = self.world.step(it, self.prev, self.rays)
        self.prev = it
        self.frame_index += 1
        return events


def simulate_episode(seed: int, index: int, frames: int, render: bool = True) -> Iterator[tuple[np.ndarray | None, dict, dict]]:
    """Play episode ``index``: yields ``(frame BGR [360, 640, 3] or None, jsonl record, truth)`` per frame.

    ``truth`` is what the player physically did: ``keys`` (sorted key names held), ``mouse_buttons`` (held,
    without the recorder's stuck attack), ``dx``, ``dy``, ``wheel`` (mouse counts), ``hotbar`` and
    ``gui_open`` (the state shown in the frame). With ``render=False`` no pixels are made (the player still
    sees the same ray hits), which is much faster.
    """
    sim = Simulation(seed, index)
    stuck = sim.player.stuck_attack
    prev = Intent()
    for i in range(frames):
        frame, state = sim.observe(render)
        it = sim.decide()
        rec, stuck_after = record_line(it, prev, stuck, i, sim.world, state)
        truth = {
            "keys": sorted(it.keys),
            "mouse_buttons": sorted(it.buttons),
            "dx": it.dx,
            "dy": it.dy,
            "wheel": it.wheel,
            "hotbar": state["hotbar"],
            "gui_open": state["isGuiOpen"],
        }
        yield frame, rec, truth
        sim.step(it)
        prev, stuck = it, stuck_after


def record_line(it: Intent, prev: Intent, stuck: bool, i: int, world: World, state: dict) -> tuple[dict, bool]:
    """The jsonl line the recorder writes for intent ``it`` at frame ``i`` of an episode, and whether the
    recorder's stuck attack lasts after it. ``prev``: the intent of frame ``i - 1`` (``Intent()`` at 0);
    ``stuck``: the stuck attack before this frame (``Player.stuck_attack`` at 0); ``world`` and ``state``:
    the world as observed at this frame and its state fields (:meth:`Simulation.observe`)."""
    cursor = list(world.cursor) if world.gui_open else [640.0, 360.0]
    rec_new = it.buttons - prev.buttons  # the recorder reports real presses
    if stuck and i > 0 and 0 in rec_new:
        stuck = False
    rec_buttons = it.buttons | {0} if stuck else it.buttons
    if stuck and i == 0:
        rec_new = rec_new | {0}
    new_keys = sorted(it.keys - prev.keys)
    chars = "".join(k[len(K) :] for k in new_keys if len(k) == len(K) + 1) if world.gui_open else ""
    rec = {
        "mouse": {
            "x": cursor[0],
            "y": cursor[1],
            "dx": float(it.dx),
            "dy": float(it.dy),
            "scaledX": cursor[0] / 2.0,
            "scaledY": cursor[1] / 2.0,
            "dwheel": float(it.wheel),
            "buttons": sorted(rec_buttons),
            "newButtons": sorted(rec_new),
        },
        "keyboard": {"keys": sorted(it.keys), "newKeys": new_keys, "chars": chars},
        **state,
    }
    return rec, stuck


# ------------------------------------------------------------------------------------------ writing


def _complete(mp4: Path, jsonl: Path, n: int) -> bool:
    if not (mp4.is_file() and jsonl.is_file()):
        return False
    try:
        with open(jsonl, "rb") as f:
            if sum(1 for _ in f) != n:
                return False
    except OSError:
        return False
    import cv2

    cap = cv2.VideoCapture(str(mp4))
    try:
        return cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    finally:
        cap.release()


def _segment_counts(frames: int, segment_frames: int | None) -> list[int]:
    seg = segment_frames or frames
    return [min(seg, frames - k * seg) for k in range(-(-frames // seg))]


def _episode_files(out_dir: Path, seed: int, index: int, frames: int, segment_frames: int | None) -> EpisodeFiles:
    """Where episode ``index`` is (or will be) written: its ``NAME.mp4`` + ``NAME.jsonl`` per segment."""
    names = segment_names(seed, index, frames, segment_frames)
    final = tuple((out_dir / f"{n}.mp4", out_dir / f"{n}.jsonl") for n in names)
    return EpisodeFiles(names[0] if len(names) == 1 else session_prefix(seed, index), final)


def _episode_complete(ep: EpisodeFiles, counts: list[int]) -> bool:
    return all(_complete(m, j, c) for (m, j), c in zip(ep.segments, counts))


def _partial_dir(out_dir: Path, seed: int, index: int, frames: int, segment_frames: int | None) -> Path:
    """Where episode ``index`` is assembled: a folder of its own, so writers side by side never share one."""
    return out_dir / ".partial" / segment_names(seed, index, frames, segment_frames)[0]


def write_episode(out_dir, seed: int, index: int, frames: int, segment_frames: int | None = None, bar=None) -> EpisodeFiles:
    """Write episode ``index`` (skipped when complete); returns its files. Writes are atomic per episode."""
    import cv2

    out_dir = Path(out_dir)
    ep = _episode_files(out_dir, seed, index, frames, segment_frames)
    final, counts = ep.segments, _segment_counts(frames, segment_frames)
    if _episode_complete(ep, counts):
        if bar is not None:
            bar.update(frames)
        return ep
    tmp_dir = _partial_dir(out_dir, seed, index, frames, segment_frames)
    tmps = [(tmp_dir / m.name, tmp_dir / j.name) for m, j in final]
    try:
        tmp_dir.mkdir(parents=True, exist_ok=True)
        sim = simulate_episode(seed, index, frames)
        for (tm, tj), c in zip(tmps, counts):
            vw = cv2.VideoWriter(str(tm), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
            if not vw.isOpened():
                raise OSError(f"{tm}: cv2.VideoWriter cannot write mp4v video here")
            with open(tj, "w", encoding="utf-8") as fj:
                for _ in range(c):
                    frame, rec, _ = next(sim)
                    vw.write(frame)
                    fj.write(json.dumps(rec, separators=(",", ":")) + "\n")
                    if bar is not None:
                        bar.update(1)
            vw.release()
        for (tm, tj), (m, j) in zip(tmps, final):
            os.replace(tm, m)
            os.replace(tj, j)
    finally:
        for tm, tj in tmps:
            tm.unlink(missing_ok=True)
            tj.unlink(missing_ok=True)
        for d in (tmp_dir, tmp_dir.parent):  # .partial itself stays while another writer uses it
            try:
                d.rmdir()
            except OSError:
                pass
    return ep


def write_dataset(out_dir, episodes: int, frames: int, seed: int, progress: bool = True, segment_frames: int | None = None,
                  workers: int = 1) -> list[EpisodeFiles]:
    """Write ``episodes`` synthetic recordings of ``frames`` frames into ``out_dir``; returns their files.

    Idempotent: an episode whose files are complete (line and frame counts right) is skipped, a missing or
    half-written one is (re)written through ``out_dir/.partial`` and renamed into place. With
    ``segment_frames`` each episode is split into consecutive segments of one session, like the 5-minute
    files of the real data (read them back with ``ReaderOptions(join_segments=True)``). ``workers`` > 1
    writes that many episodes at a time, each in a process of its own (one episode is one core's work:
    rendering and the mp4 encoder); the files are the same bytes as one writer's.
    """
    if episodes < 0 or frames <= 0:
        raise ValueError(f"episodes must be >= 0 and frames > 0, got {episodes} and {frames}")
    if segment_frames is not None and segment_frames <= 0:
        raise ValueError(f"segment_frames must be > 0, got {segment_frames}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = _segment_counts(frames, segment_frames)
    eps = [_episode_files(out_dir, seed, i, frames, segment_frames) for i in range(episodes)]
    todo = [i for i, ep in enumerate(eps) if not _episode_complete(ep, counts)]
    bar = None
    if progress:  # a bar only over what is written: a warm run says so instead of a bar at 300,000 frames/s
        if len(todo) < episodes:
            there = "all" if not todo else f"{episodes - len(todo)} of"
            print(f"synthetic: {there} {episodes} episode(s) of {frames} frames already there in {out_dir}"
                  + (f"; writing {len(todo)}" if todo else ""), file=sys.stderr)
        if todo:
            bar = progress_bar(len(todo) * frames, "synthetic", unit="frames")
    try:
        if workers > 1 and len(todo) > 1:
            _write_side_by_side(out_dir, seed, frames, segment_frames, todo, min(workers, len(todo)), bar)
        else:
            for i in todo:
                write_episode(out_dir, seed, i, frames, segment_frames, bar)
        _write_origins(out_dir, seed, frames, segment_frames, episodes)
        return eps
    finally:
        if bar is not None:
            bar.close()


ORIGINS = "synthetic.json"  # beside the recordings: which simulation each one is (Origin), for the floor and truth
ORIGINS_FORMAT = "jaxadapter.synthetic/1"


@dataclass(frozen=True)
class Origin:
    """The simulation behind a recording: episode ``(seed, index)``, whose frame ``first_frame`` is its frame 0
    (a segment of a split episode starts later; a joined or whole episode at 0)."""

    seed: int
    index: int
    first_frame: int = 0


def _write_origins(out_dir: Path, seed: int, frames: int, segment_frames: int | None, episodes: int) -> None:
    """``out_dir/synthetic.json``: every recording name (segment stems and, for a split episode, the session
    prefix the reader joins them under) -> its :class:`Origin`. Other seeds' entries already there are kept."""
    path = out_dir / ORIGINS
    before = _read_origins(out_dir)
    known = dict(before)
    seg = segment_frames or frames
    for i in range(episodes):
        names = segment_names(seed, i, frames, segment_frames)
        for k, n in enumerate(names):
            known[n] = Origin(seed, i, k * seg)
        if len(names) > 1:
            known[session_prefix(seed, i)] = Origin(seed, i, 0)
    if known != before or not path.is_file():
        body = {n: [o.seed, o.index, o.first_frame] for n, o in sorted(known.items())}
        atomic_write_json(path, {"format": ORIGINS_FORMAT, "episodes": body})


def _read_origins(data_dir: Path) -> dict[str, Origin]:
    path = Path(data_dir) / ORIGINS
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != ORIGINS_FORMAT:
            return {}
        return {n: Origin(int(s), int(i), int(f)) for n, (s, i, f) in doc["episodes"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}


def origins(data_dir) -> dict[str, Origin]:
    """Every recording name of ``data_dir``'s ``synthetic.json`` -> its :class:`Origin` (empty where there is none)."""
    return _read_origins(Path(data_dir))


def origin(data_dir, name: str) -> Origin | None:
    """The simulation behind recording ``name`` of ``data_dir`` (from its ``synthetic.json``, written by
    :func:`write_dataset`), or None where there is none: real recordings, or synthetic ones written otherwise."""
    return _read_origins(Path(data_dir)).get(name)


def _write_side_by_side(out_dir: Path, seed: int, frames: int, segment_frames: int | None, todo: list[int],
                        workers: int, bar) -> None:
    """Episodes ``todo`` written by ``workers`` child processes (``python -c`` running :func:`_worker_main`:
    a fresh interpreter that imports numpy and OpenCV only, never the caller's ``__main__`` or jax), each
    taking every ``workers``-th episode. A child says each episode it finished on its stdout (the bar moves
    an episode at a time); a failed child's last stderr line is raised here; on an interruption the children
    are stopped (each removes its half-written files, as :func:`write_episode` does)."""
    import queue
    import shutil
    import signal
    import subprocess
    import tempfile
    import threading

    package_root = str(Path(__file__).resolve().parents[2])  # the folder holding jaxadapter/
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")])))
    code = "import sys; from jaxadapter.data.synthetic import _worker_main; _worker_main(sys.argv[1:])"
    done: queue.Queue = queue.Queue()
    children, said = [], []  # said: each child's stderr, a file (a pipe nobody reads could fill and stall it)
    for k in range(workers):
        args = json.dumps({"out_dir": str(out_dir), "seed": seed, "frames": frames, "segment_frames": segment_frames,
                           "indices": todo[k::workers]})
        said.append(tempfile.TemporaryFile("w+"))
        children.append(subprocess.Popen([sys.executable, "-c", code, args], stdout=subprocess.PIPE, stderr=said[-1],
                                         text=True, env=env))

    def follow(child):
        for _ in child.stdout:
            done.put(child)
        done.put(None)

    for child in children:
        threading.Thread(target=follow, args=(child,), daemon=True).start()
    try:
        finished = 0
        while finished < workers:
            if done.get() is None:
                finished += 1
            elif bar is not None:
                bar.update(frames)
        for child, err in zip(children, said):
            if child.wait() != 0:
                err.seek(0)
                lines = err.read().strip().splitlines()
                why = lines[-1] if lines else f"a writer process exited with code {child.returncode}"
                raise OSError(f"{out_dir}: writing the synthetic episodes failed: {why}")
    finally:  # interrupted or failed: a child still writing is asked as Ctrl-C asks (it removes its partial files)
        for child in children:
            if child.poll() is None:
                child.send_signal(signal.SIGINT)
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
        for i in todo:  # what a child killed outright left behind
            shutil.rmtree(_partial_dir(out_dir, seed, i, frames, segment_frames), ignore_errors=True)
        try:
            (out_dir / ".partial").rmdir()
        except OSError:
            pass
        for err in said:
            err.close()


def _worker_main(argv: list[str]) -> None:
    """A child of :func:`_write_side_by_side`: write the episodes it was given, a line on stdout after each."""
    a = json.loads(argv[0])
    try:
        for i in a["indices"]:
            write_episode(a["out_dir"], a["seed"], i, a["frames"], a["segment_frames"])
            print(i, flush=True)
    except KeyboardInterrupt:
        sys.exit(130)
