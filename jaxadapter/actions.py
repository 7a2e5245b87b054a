"""The VPT action space: 20 buttons, a mu-law camera quantiser and the hierarchical joint classes.

Everything here is plain numpy, vectorised over a leading batch axis ``N``. The math follows OpenAI's
Video-Pre-Training code (``lib/actions.py``: ``Buttons.ALL``, ``CameraQuantizer``; ``lib/action_mapping.py``:
``CameraHierarchicalMapping``; ``agent.py``: ``ACTION_TRANSFORMER_KWARGS``), re-derived and vectorised.

Three views of one action
-------------------------
* **factored**: ``buttons uint8 [N, 20]`` in :data:`BUTTONS` order and the camera, either in degrees
  ``camera_deg float [N, 2]`` = (pitch, yaw) or as bins ``camera_bins int64 [N, 2]`` in ``0..10``
  (:func:`camera_to_bins`: clip to +-10 degrees, mu-law with mu = 10, then ``round((v + 10) / 2)``; bin 5 is
  "no camera move", which covers roughly +-0.6 degrees).
* **classes** (what VPT's policy heads predict): ``button_class int64 [N]`` in ``0..8640`` and
  ``camera_class int64 [N]`` in ``0..120``. A button class is one choice per group, in this order (the last
  group varies fastest)::

      hotbar       none, hotbar.1 .. hotbar.9   (10)
      fore_back    none, forward, back          (3)
      left_right   none, left, right            (3)
      sprint_sneak none, sprint, sneak          (3)
      use          none, use                    (2)
      drop         none, drop                   (2)
      attack       none, attack                 (2)
      jump         none, jump                   (2)
      camera       none, camera                 (2)   the camera meta-action

  = 8640 classes, plus class 8640 = inventory alone. ``camera_class = pitch_bin * 11 + yaw_bin``; the null
  camera is class 60. The mapping from factored to classes is lossy, exactly as VPT's ``from_factored``:

  - forward+back together -> neither; left+right together -> neither;
  - sprint+sneak together -> sneak, several hotbar keys -> the highest one (VPT lets the later button of
    a group win);
  - inventory pressed -> the inventory class whatever else is pressed, with the null camera class;
  - the camera meta-action is on iff the camera bins are not both 5; when it is off the camera class is 60.

  Going back (:func:`classes_to_factored`, VPT's ``to_factored``) sets the camera to the null bins when the
  class's meta-action is off. The inventory class does not switch the camera off (VPT's
  ``BUTTON_IDX_TO_CAMERA_META_OFF`` is False there), so :data:`CAMERA_ON_TABLE` is True for it; the
  factored -> class direction pairs it with camera class 60 anyway.
* **binary** (:func:`binary_vector`): ``float32 [N, 42]`` = the 20 button bits, then a one-hot of the pitch
  bin (11), then a one-hot of the yaw bin (11). A binary vector rebuilt from the classes
  (``binary_vector(*classes_to_factored(...))``) can differ from one built from the raw label because of the
  lossy cases above.

MineRL env action dicts (:func:`env_to_factored`, :func:`factored_to_env`) carry the 20 buttons plus
``ESC``, ``pickItem`` and ``swapHands`` (which the policy never sees) and ``camera`` (pitch, yaw) degrees.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

import numpy as np

BUTTONS: tuple[str, ...] = (
    "attack",
    "back",
    "forward",
    "jump",
    "left",
    "right",
    "sneak",
    "sprint",
    "use",
    "drop",
    "inventory",
) + tuple(f"hotbar.{i}" for i in range(1, 10))
BUTTON_INDEX: dict[str, int] = {b: i for i, b in enumerate(BUTTONS)}

N_BUTTONS = 20
N_CAMERA_BINS = 11
N_BUTTON_CLASSES = 8641
N_CAMERA_CLASSES = 121
CAMERA_NULL_BIN = 5
CAMERA_NULL_CLASS = 60
BINARY_DIM = 42
INVENTORY_CLASS = 8640

# agent.py ACTION_TRANSFORMER_KWARGS
CAMERA_MAXVAL = 10.0
CAMERA_BINSIZE = 2.0
CAMERA_MU = 10.0

# The keys of a MineRL env action (agent.py TARGET_ACTION_SPACE), in sorted order.
ENV_KEYS: tuple[str, ...] = (
    "ESC",
    "attack",
    "back",
    "camera",
    "drop",
    "forward",
    *(f"hotbar.{i}" for i in range(1, 10)),
    "inventory",
    "jump",
    "left",
    "pickItem",
    "right",
    "sneak",
    "sprint",
    "swapHands",
    "use",
)

# VPT's ActionMapping.BUTTONS_GROUPS plus the camera meta-action, in order.
BUTTON_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("hotbar", ("none",) + tuple(f"hotbar.{i}" for i in range(1, 10))),
    ("fore_back", ("none", "forward", "back")),
    ("left_right", ("none", "left", "right")),
    ("sprint_sneak", ("none", "sprint", "sneak")),
    ("use", ("none", "use")),
    ("drop", ("none", "drop")),
    ("attack", ("none", "attack")),
    ("jump", ("none", "jump")),
    ("camera", ("none", "camera")),
)
_GROUP_SIZES = np.array([len(opts) for _, opts in BUTTON_GROUPS], dtype=np.int64)
# Mixed-radix place value of each group's choice in the class index (the last group varies fastest).
_GROUP_STRIDES = np.array([int(np.prod(_GROUP_SIZES[i + 1 :])) for i in range(len(BUTTON_GROUPS))], dtype=np.int64)


def _build_tables() -> tuple[np.ndarray, np.ndarray, tuple]:
    combos = list(itertools.product(*(opts for _, opts in BUTTON_GROUPS))) + ["inventory"]
    table = np.zeros((len(combos), N_BUTTONS), dtype=np.uint8)
    camera_on = np.zeros(len(combos), dtype=bool)
    for idx, combo in enumerate(combos):
        if combo == "inventory":
            table[idx, BUTTON_INDEX["inventory"]] = 1
            camera_on[idx] = True  # VPT: the inventory class never switches the camera off
            continue
        for choice in combo[:-1]:
            if choice != "none":
                table[idx, BUTTON_INDEX[choice]] = 1
        camera_on[idx] = combo[-1] == "camera"
    table.setflags(write=False)
    camera_on.setflags(write=False)
    return table, camera_on, tuple(combos)


BUTTON_CLASS_TABLE, CAMERA_ON_TABLE, BUTTON_COMBINATIONS = _build_tables()
"""``BUTTON_CLASS_TABLE uint8 [8641, 20]``: the buttons of each class; ``CAMERA_ON_TABLE bool [8641]``: its
camera meta-action; ``BUTTON_COMBINATIONS``: each class as VPT's tuple of group choices (or "inventory")."""

# camera_class -> (pitch_bin, yaw_bin)
CAMERA_CLASS_TABLE = np.stack(np.divmod(np.arange(N_CAMERA_CLASSES), N_CAMERA_BINS), axis=1).astype(np.int64)
CAMERA_CLASS_TABLE.setflags(write=False)

assert BUTTON_CLASS_TABLE.shape == (N_BUTTON_CLASSES, N_BUTTONS)
assert len(BUTTONS) == N_BUTTONS and N_CAMERA_BINS * N_CAMERA_BINS == N_CAMERA_CLASSES
assert CAMERA_NULL_BIN * N_CAMERA_BINS + CAMERA_NULL_BIN == CAMERA_NULL_CLASS


# ------------------------------------------------------------------------------------------ camera


def camera_to_bins(camera_deg) -> np.ndarray:
    """Camera degrees ``[..., 2]`` (pitch, yaw) -> bins ``int64 [..., 2]`` in ``0..10``.

    VPT's ``CameraQuantizer.discretize`` with the mu-law scheme: clip to +-10, ``v = 10 * sign(x) *
    log(1 + mu |x| / 10) / log(1 + mu)``, then ``round((v + 10) / 2)`` (numpy's round half to even, as VPT).
    """
    xy = np.clip(np.asarray(camera_deg, dtype=np.float64), -CAMERA_MAXVAL, CAMERA_MAXVAL)
    xy = xy / CAMERA_MAXVAL
    v = np.sign(xy) * (np.log1p(CAMERA_MU * np.abs(xy)) / np.log1p(CAMERA_MU)) * CAMERA_MAXVAL
    return np.round((v + CAMERA_MAXVAL) / CAMERA_BINSIZE).astype(np.int64)


def bins_to_camera(bins) -> np.ndarray:
    """Bins ``[..., 2]`` -> camera degrees ``float64 [..., 2]``: VPT's ``CameraQuantizer.undiscretize``."""
    xy = np.asarray(bins, dtype=np.float64) * CAMERA_BINSIZE - CAMERA_MAXVAL
    xy = xy / CAMERA_MAXVAL
    return np.sign(xy) * (1.0 / CAMERA_MU) * ((1.0 + CAMERA_MU) ** np.abs(xy) - 1.0) * CAMERA_MAXVAL


# ----------------------------------------------------------------------------------- validation


def _as_buttons(buttons, name: str = "buttons") -> np.ndarray:
    b = np.asarray(buttons)
    if b.ndim != 2 or b.shape[1] != N_BUTTONS:
        raise ValueError(f"{name} must have shape [N, {N_BUTTONS}] (in BUTTONS order), got {b.shape}")
    ok = (b == 0) | (b == 1)  # np.isin's sort costs 30 us a call, a rollout's step makes four
    if b.size and not ok.all():
        bad = np.argwhere(~ok)[0]
        raise ValueError(f"{name} must be 0/1, got {b[tuple(bad)]!r} at row {bad[0]} ({BUTTONS[bad[1]]})")
    return b.astype(np.uint8)


def _as_bins(camera_bins, n: int | None = None, name: str = "camera_bins") -> np.ndarray:
    c = np.asarray(camera_bins)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"{name} must have shape [N, 2] (pitch, yaw), got {c.shape}")
    if n is not None and c.shape[0] != n:
        raise ValueError(f"{name} has {c.shape[0]} rows but buttons has {n}")
    if c.size and (not np.issubdtype(c.dtype, np.integer) or c.min() < 0 or c.max() >= N_CAMERA_BINS):
        raise ValueError(f"{name} must be integers in 0..{N_CAMERA_BINS - 1}, got dtype {c.dtype} range [{c.min()}, {c.max()}]")
    return c.astype(np.int64)


def _as_classes(x, limit: int, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim == 2 and a.shape[1] == 1:  # VPT's [N, 1] layout
        a = a[:, 0]
    if a.ndim != 1:
        raise ValueError(f"{name} must have shape [N], got {a.shape}")
    if a.size and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= limit):
        raise ValueError(f"{name} must be integers in 0..{limit - 1}, got dtype {a.dtype} range [{a.min()}, {a.max()}]")
    return a.astype(np.int64)


# ---------------------------------------------------------------------------------- hierarchical


def factored_to_classes(buttons, camera_bins) -> tuple[np.ndarray, np.ndarray]:
    """``buttons [N, 20]``, ``camera_bins [N, 2]`` -> ``(button_class int64 [N], camera_class int64 [N])``.

    VPT's ``CameraHierarchicalMapping.from_factored``, vectorised (lossy cases in the module docstring).
    """
    b = _as_buttons(buttons).astype(bool)
    cam = _as_bins(camera_bins, n=b.shape[0])
    col = BUTTON_INDEX

    # hotbar: the highest pressed key wins (VPT iterates the pressed ones in order, the last one sticks)
    hot = b[:, col["hotbar.1"] : col["hotbar.9"] + 1] * np.arange(1, 10)
    hotbar = hot.max(axis=1) if b.shape[0] else np.zeros(0, np.int64)
    fwd, back = b[:, col["forward"]], b[:, col["back"]]
    fore_back = np.where(fwd & back, 0, np.where(fwd, 1, np.where(back, 2, 0)))
    left, right = b[:, col["left"]], b[:, col["right"]]
    left_right = np.where(left & right, 0, np.where(left, 1, np.where(right, 2, 0)))
    sprint, sneak = b[:, col["sprint"]], b[:, col["sneak"]]
    sprint_sneak = np.where(sneak, 2, np.where(sprint, 1, 0))  # no special case: the later (sneak) wins
    camera_on = ~np.all(cam == CAMERA_NULL_BIN, axis=1)

    choices = np.stack(
        [
            hotbar,
            fore_back,
            left_right,
            sprint_sneak,
            b[:, col["use"]],
            b[:, col["drop"]],
            b[:, col["attack"]],
            b[:, col["jump"]],
            camera_on,
        ],
        axis=1,
    ).astype(np.int64)
    button_class = choices @ _GROUP_STRIDES
    camera_class = cam[:, 0] * N_CAMERA_BINS + cam[:, 1]

    inventory = b[:, col["inventory"]]
    button_class = np.where(inventory, INVENTORY_CLASS, button_class)
    camera_class = np.where(inventory, CAMERA_NULL_CLASS, camera_class)
    return button_class.astype(np.int64), camera_class.astype(np.int64)


def classes_to_factored(button_class, camera_class) -> tuple[np.ndarray, np.ndarray]:
    """``(button_class [N], camera_class [N])`` -> ``(buttons uint8 [N, 20], camera_bins int64 [N, 2])``.

    VPT's ``CameraHierarchicalMapping.to_factored``: the class's buttons, and the camera class's bins unless
    the class's camera meta-action is off, in which case the null bins.
    """
    bc = _as_classes(button_class, N_BUTTON_CLASSES, "button_class")
    cc = _as_classes(camera_class, N_CAMERA_CLASSES, "camera_class")
    if bc.shape != cc.shape:
        raise ValueError(f"button_class has shape {bc.shape} but camera_class has {cc.shape}")
    buttons = BUTTON_CLASS_TABLE[bc].copy()
    bins = CAMERA_CLASS_TABLE[cc].copy()
    bins[~CAMERA_ON_TABLE[bc]] = CAMERA_NULL_BIN
    return buttons, bins


def binary_vector(buttons, camera_bins) -> np.ndarray:
    """``buttons [N, 20]``, ``camera_bins [N, 2]`` -> ``float32 [N, 42]``: buttons, pitch one-hot, yaw one-hot."""
    b = _as_buttons(buttons)
    cam = _as_bins(camera_bins, n=b.shape[0])
    eye = np.eye(N_CAMERA_BINS, dtype=np.float32)
    return np.concatenate([b.astype(np.float32), eye[cam[:, 0]], eye[cam[:, 1]]], axis=1)


# ------------------------------------------------------------------------------------- env dicts


def env_to_factored(env_actions: Sequence[Mapping] | Mapping) -> tuple[np.ndarray, np.ndarray]:
    """MineRL env actions -> ``(buttons uint8 [N, 20], camera_deg float64 [N, 2])``.

    Accepts a list of action dicts, or one dict of arrays (``{"forward": [N], "camera": [N, 2], ...}``; a dict
    whose ``camera`` has shape ``(2,)`` is one action, N = 1). Missing buttons count as 0, as in VPT's
    ``env2policy``; ``ESC``, ``pickItem`` and ``swapHands`` are not policy buttons and are dropped.
    """
    if isinstance(env_actions, Mapping):
        cam = np.asarray(env_actions.get("camera", np.zeros(2)), dtype=np.float64)
        if cam.ndim == 1:
            cam = cam[None]
        if cam.ndim != 2 or cam.shape[1] != 2:
            raise ValueError(f"env action 'camera' must have shape [N, 2] or (2,), got {np.shape(env_actions['camera'])}")
        n = cam.shape[0]
        cols = []
        for k in BUTTONS:
            v = np.asarray(env_actions.get(k, np.zeros(n)))
            v = v.reshape(-1)
            if v.shape[0] != n:
                raise ValueError(f"env action {k!r} has {v.shape[0]} entries but 'camera' has {n}")
            cols.append(v)
        buttons = np.stack(cols, axis=1) if n else np.zeros((0, N_BUTTONS))
        return _as_buttons(buttons, "env action buttons"), cam
    env_actions = list(env_actions)
    n = len(env_actions)
    buttons = np.zeros((n, N_BUTTONS), dtype=np.int64)
    cam = np.zeros((n, 2), dtype=np.float64)
    for i, a in enumerate(env_actions):
        if not isinstance(a, Mapping):
            raise ValueError(f"env action {i} is a {type(a).__name__}, not a dict")
        for j, k in enumerate(BUTTONS):
            buttons[i, j] = int(np.asarray(a.get(k, 0)).reshape(()))
        c = np.asarray(a.get("camera", (0.0, 0.0)), dtype=np.float64).reshape(-1)
        if c.shape != (2,):
            raise ValueError(f"env action {i}: 'camera' must hold 2 numbers (pitch, yaw), got shape {c.shape}")
        cam[i] = c
    return _as_buttons(buttons, "env action buttons"), cam


def factored_to_env(buttons, camera_deg) -> list[dict]:
    """``buttons [N, 20]``, ``camera_deg [N, 2]`` -> N MineRL env action dicts (all :data:`ENV_KEYS`).

    Button values are Python ints, ``camera`` a float64 array (pitch, yaw); ESC, pickItem and swapHands are 0.
    """
    b = _as_buttons(buttons)
    cam = np.asarray(camera_deg, dtype=np.float64)
    if cam.shape != (b.shape[0], 2):
        raise ValueError(f"camera_deg must have shape [{b.shape[0]}, 2] to match buttons, got {cam.shape}")
    out = []
    for i in range(b.shape[0]):
        a = {k: 0 for k in ENV_KEYS}
        for j, k in enumerate(BUTTONS):
            a[k] = int(b[i, j])
        a["camera"] = cam[i].copy()
        out.append(a)
    return out


__all__ = [
    "BUTTONS",
    "BUTTON_INDEX",
    "BUTTON_GROUPS",
    "N_BUTTONS",
    "N_CAMERA_BINS",
    "N_BUTTON_CLASSES",
    "N_CAMERA_CLASSES",
    "CAMERA_NULL_BIN",
    "CAMERA_NULL_CLASS",
    "INVENTORY_CLASS",
    "BINARY_DIM",
    "ENV_KEYS",
    "BUTTON_CLASS_TABLE",
    "CAMERA_ON_TABLE",
    "CAMERA_CLASS_TABLE",
    "BUTTON_COMBINATIONS",
    "camera_to_bins",
    "bins_to_camera",
    "factored_to_classes",
    "classes_to_factored",
    "binary_vector",
    "env_to_factored",
    "factored_to_env",
]
