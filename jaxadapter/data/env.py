"""The synthetic world as a MineRL-like environment: ``reset() -> obs``, ``step(action) -> obs, reward, done, info``.

``SyntheticEnv(seed=S, episode_frames=T, index=0)`` plays the world of synthetic episode ``(S, index)``
(:class:`jaxadapter.data.synthetic.Simulation`: the map, the start, the clock) under the recorder's rules
(:meth:`World.step`), with actions given as MineRL env action dicts, the ones :meth:`jaxadapter.agent.Agent.act`
returns and :func:`jaxadapter.actions.factored_to_env` builds:

* the 20 policy buttons, ``ESC``, ``pickItem`` and ``swapHands`` (:data:`jaxadapter.actions.ENV_KEYS`), each 0 or 1
  (a Python or numpy scalar, or an array of one element as VPT's agent returns); a missing key is 0;
* ``camera``: (pitch, yaw) in degrees, 2 finite numbers (shape ``(2,)`` or ``(1, 2)``).

Buttons are held keys: they map back to the recorder's key names and mouse buttons through the reader's
tables (:data:`jaxadapter.data.contractor.KEYBOARD_BUTTON_MAPPING`), so a key acts on its press where the
world says so (E, Q, ESC, the digit keys) and while held otherwise. The camera becomes whole mouse counts,
``round(degrees / CAMERA_SCALER)`` (0.15 degrees a count, the recorder's sensitivity): the world, like
the recorder, only knows integer counts, and a policy's bin centres lose at most 0.075 degrees.

Observations are MineRL's names: ``pov`` uint8 RGB ``[360, 640, 3]`` (the recorder's frame; while the GUI is
open with the cursor drawn as :func:`jaxadapter.data.contractor.draw_cursor` draws it on recordings, which is
also what MineRL shows), ``inventory`` (item -> count, every item of the world, 0 when absent), ``hotbar``
(the selected slot 0..8) and ``isGuiOpen``. ``info`` holds the frame index, the recorder line's ``state``
fields, the world's ``events`` (``broke``: block id, ``opened``, ``closed``), the horizontal distance
``moved`` by the step, ``stuck`` (a move was asked and the walls let through less than 0.02 blocks) and
``scripted_action``: what the scripted player would do in the new state (also :attr:`scripted_action`).
``reward`` is the number of blocks broken by the step; ``done`` comes with the ``episode_frames``-th step,
after which :meth:`step` refuses until :meth:`reset`. ``SyntheticEnv(..., render=False)`` makes no pixels
(``pov`` is None): the world, the scripted player and every other field are the same, for a policy that
does not look (the rollouts' scripted, random and null baselines; a frame costs 1.5 ms to render).

The scripted player decides on every frame whoever acts (it draws from the episode's random stream in
the recorder's order), so that a rollout can compare any policy with it state by state, and so that
playing ``scripted_action`` every step is the recorded episode ``(S, index)`` exactly: the same frames
before encoding, the same state fields, line for line (``tests/test_env.py``). Its hotbar choices come as
``hotbar.N`` on the frame they select slot N (a MineRL action has no scroll wheel); its other keys as held.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

import jaxadapter.actions as A
from ..errors import EnvError
from .contractor import CAMERA_SCALER, KEYBOARD_BUTTON_MAPPING, MOUSE_BUTTON_MAPPING, draw_cursor
from .synthetic import BLOCKS, ITEM_COLOURS, KEY_DIGITS, TARGETS, Intent, Simulation

_ENV_KEY = {name: key for key, name in KEYBOARD_BUTTON_MAPPING.items()}  # env button -> recorder key name
_ENV_MOUSE = {name: code for code, name in MOUSE_BUTTON_MAPPING.items()}  # env button -> mouse button
_HOTBAR_KEYS = frozenset(KEY_DIGITS)
_VALID = frozenset(A.ENV_KEYS)
assert set(_ENV_KEY) | set(_ENV_MOUSE) | {"camera"} == _VALID
STUCK_MOVE = 0.02  # blocks: less than a tenth of a walking step (0.216) counts as pushing against a wall
ITEMS = tuple(sorted(ITEM_COLOURS))


def _button_value(v, key: str, where: str) -> int:
    if type(v) is int and (v == 0 or v == 1):  # the common case, fast
        return v
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    a = np.asarray(v)
    if a.size != 1 or a.ndim > 1:
        raise EnvError(f"{where}: {key!r} must be one 0/1 value, got shape {a.shape}")
    x = a.reshape(()).item()
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_) or np.issubdtype(a.dtype, np.floating)):
        raise EnvError(f"{where}: {key!r} must be 0 or 1, got {x!r}")
    if x not in (0, 1):
        raise EnvError(f"{where}: {key!r} must be 0 or 1, got {x!r}")
    return int(x)


def env_to_intent(action, where: str = "action") -> Intent:
    """A MineRL env action dict -> the world's :class:`Intent` (held keys, mouse buttons, whole mouse counts).

    Raises :class:`EnvError` naming ``where`` and the key for anything that is not such a dict.
    """
    if not isinstance(action, Mapping):
        raise EnvError(f"{where}: an action is a dict of MineRL env keys, got a {type(action).__name__}")
    unknown = sorted(str(k) for k in action if k not in _VALID)
    if unknown:
        raise EnvError(f"{where}: unknown action key {unknown[0]!r} (the keys are {', '.join(A.ENV_KEYS)})")
    keys, buttons = set(), set()
    for name, v in action.items():
        if name == "camera":
            continue
        if _button_value(v, name, where):
            if name in _ENV_MOUSE:
                buttons.add(_ENV_MOUSE[name])
            else:
                keys.add(_ENV_KEY[name])
    cam = action.get("camera", (0.0, 0.0))
    try:
        c = np.asarray(cam, dtype=np.float64)
    except (TypeError, ValueError):
        raise EnvError(f"{where}: 'camera' must be 2 numbers (pitch, yaw) in degrees, got {cam!r:.60}") from None
    if c.shape not in ((2,), (1, 2)):
        raise EnvError(f"{where}: 'camera' must have shape (2,) (pitch, yaw degrees), got {c.shape}")
    c = c.reshape(2)
    if not np.isfinite(c).all():
        raise EnvError(f"{where}: 'camera' must be finite degrees, got {c.tolist()}")
    dy, dx = (int(round(float(v) / CAMERA_SCALER)) for v in c)
    return Intent(frozenset(keys), frozenset(buttons), dx, dy, 0)


def intent_to_env(it: Intent, world, prev: Intent) -> dict:
    """The scripted player's intent in ``world`` (before it is applied) -> a MineRL env action dict.

    ``prev`` is the player's own previous intent. Keys and mouse buttons the reader maps become their env
    buttons (others do nothing in the world and are left out); the digit keys and the scroll wheel become
    ``hotbar.N`` on the frame they select slot N (:meth:`World.selected_slot`); ``camera`` is the mouse
    motion in degrees, ``(dy, dx) * CAMERA_SCALER``.
    """
    a = {k: 0 for k in A.ENV_KEYS}
    for k in it.keys - _HOTBAR_KEYS:
        name = KEYBOARD_BUTTON_MAPPING.get(k)
        if name is not None:
            a[name] = 1
    for b in it.buttons:
        name = MOUSE_BUTTON_MAPPING.get(b)
        if name is not None:
            a[name] = 1
    slot = world.selected_slot(it, prev)
    if slot != world.hotbar:
        a[f"hotbar.{slot + 1}"] = 1
    a["camera"] = np.array([it.dy * CAMERA_SCALER, it.dx * CAMERA_SCALER], np.float64)
    return a


class SyntheticEnv:
    """``SyntheticEnv(seed=S, episode_frames=T, index=0)``: ``reset() -> obs``, ``step(action) -> (obs,
    reward, done, info)``; deterministic in ``(seed, index)`` and the actions. See the module docstring."""

    def __init__(self, seed: int = 0, episode_frames: int = 1200, index: int = 0, render: bool = True):
        for name, v, lo in (("seed", seed, 0), ("episode_frames", episode_frames, 1), ("index", index, 0)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise EnvError(f"SyntheticEnv: {name} must be an integer >= {lo}, got {v!r}")
        self.seed, self.episode_frames, self.index = int(seed), int(episode_frames), int(index)
        self.render = bool(render)
        self.sim: Simulation | None = None
        self.done = True

    # ---------------------------------------------------------------------------------------- api

    def reset(self) -> dict:
        """Start the episode again from its first frame; returns the first observation."""
        self.sim = Simulation(self.seed, self.index)
        self.steps = 0
        self.done = False
        self._player_prev = Intent()
        return self._observe()

    def step(self, action):
        """Apply one MineRL env action; returns ``(obs, reward, done, info)``."""
        if self.sim is None:
            raise EnvError(f"SyntheticEnv(seed={self.seed}): step() before reset()")
        if self.done:
            raise EnvError(f"SyntheticEnv(seed={self.seed}): the episode ended after {self.episode_frames} steps; call reset()")
        it = env_to_intent(action, f"SyntheticEnv(seed={self.seed}) step {self.steps}")
        w = self.sim.world
        x0, y0 = w.x, w.y
        moving = not w.gui_open and (_axis(it, "forward", "back") or _axis(it, "right", "left"))
        events = self.sim.step(it)
        self._player_prev = self._scripted_intent
        self.steps += 1
        self.done = self.steps >= self.episode_frames
        moved = math.hypot(w.x - x0, w.y - y0)
        obs = self._observe()
        info = {"frame": self.steps, "state": self.state, "events": events, "moved": moved,
                "stuck": bool(moving and moved < STUCK_MOVE), "scripted_action": self.scripted_action}
        return obs, float("broke" in events), self.done, info

    @property
    def scripted_action(self) -> dict:
        """What the scripted player would do in the current state, as an env action dict (a fresh copy)."""
        a = dict(self._scripted_env)
        a["camera"] = a["camera"].copy()
        return a

    # ------------------------------------------------------------------------------------ helpers

    def _observe(self) -> dict:
        import cv2

        sim = self.sim
        self.frame, self.state = sim.observe(self.render)  # BGR, before the cursor: the recorder's frame
        self._scripted_intent = sim.decide()
        self._scripted_env = intent_to_env(self._scripted_intent, sim.world, self._player_prev)
        w = sim.world
        view = self.frame
        if w.gui_open and view is not None:
            view = view.copy()
            draw_cursor(view, w.cursor[0], w.cursor[1])
        counts = dict.fromkeys(ITEMS, 0)
        for s in w.inventory:
            if s is not None:
                counts[s[0]] = counts.get(s[0], 0) + int(s[1])
        pov = None if view is None else cv2.cvtColor(view, cv2.COLOR_BGR2RGB)
        return {"pov": pov, "inventory": counts, "hotbar": int(w.hotbar), "isGuiOpen": bool(w.gui_open)}


def _axis(it: Intent, plus: str, minus: str) -> int:
    return (_ENV_KEY[plus] in it.keys) - (_ENV_KEY[minus] in it.keys)


def is_target(block: int) -> bool:
    """Logs and ores: the blocks whose item counts as collected."""
    return int(block) in TARGETS


__all__ = ["BLOCKS", "EnvError", "ITEMS", "STUCK_MOVE", "SyntheticEnv", "env_to_intent", "intent_to_env", "is_target"]
