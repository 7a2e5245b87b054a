"""Why the scripted player changed its action: each validation change step tagged with its cause.

On synthetic recordings (:mod:`jaxadapter.data.synthetic`) a change step's cause can be read off the player
that made it. Each validation episode's :class:`~jaxadapter.data.synthetic.Simulation` is replayed once
(``render=False``), as the floor replays it (:mod:`jaxadapter.training.oracle`); around every decision the
player's hidden state is noted (its mode and timer, the overlay keys it holds for a few more frames and
which of them began this frame, the sprint and look counters, whether the GUI is open). A change step's
cause is then a rule on what changed between the decision of the previous recorded row and the target's
(:func:`cause_of`): a mode change says which rule of :class:`~jaxadapter.data.synthetic.Player` fired (a
timer ran out, the screen showed a wall or a target, a block broke), a key that appeared is a random onset
or a counter's expiry, a camera-only change is the mouse's jitter or steering. The replay only reads: it is
a fresh simulation, stepped with its own decisions, and makes the recorded episode exactly (a test checks
its lines against the recorder's); nothing is written.

Each cause belongs to one of a few families (:data:`FAMILY`): what no model of the frames and past actions
can foresee (random onsets, the mouse's jitter), what a model could foresee only by keeping count of the
player's hidden timers (expiries), what the screen shows (screen-driven transitions), and the inventory
script (GUI plan steps). :func:`table` scores the floor and each run per cause.

The rules are read off ``Player.decide`` and its helpers; a cause the rules do not know is named
``mode A->B`` or ``button: other (MODE)``, so a change to the player shows up as new rows, not wrong ones.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np

from ..data import contractor, sampling, synthetic
from . import oracle

RANDOM, COUNTER, JITTER, SCREEN, GUI, OTHER = ("random onset", "hidden counter expiry", "mouse jitter",
                                               "screen-driven", "GUI plan step", "other")
FAMILY = {
    "random onset (idle, sprint, look, W drop)": RANDOM,
    "overlay onset (random key or button)": RANDOM,
    "camera: look start (random) / stop (counter)": RANDOM,
    "mode timer expiry": COUNTER,
    "overlay expiry (hidden counter)": COUNTER,
    "sprint/look counter expiry": COUNTER,
    "camera: mouse jitter": JITTER,
    "camera: jitter (turning)": JITTER,
    "screen: wall ahead / stuck -> turn": SCREEN,
    "screen: target seen (15%/frame)": SCREEN,
    "screen: dig the wall ahead (20%)": SCREEN,
    "screen: target lost / stuck": SCREEN,
    "screen: block broken": SCREEN,
    "screen: approach/attack in target mode": SCREEN,
    "camera: steering to target + jitter": SCREEN,
    "GUI plan step": GUI,
    "button: no physical change (hotbar/reader)": OTHER,
}
FAMILIES = (RANDOM, COUNTER, JITTER, SCREEN, GUI, OTHER)

_FIELDS = ("mode", "timer", "sprint_left", "look_left")


@dataclasses.dataclass(frozen=True)
class Decision:
    """The player around its decision at one frame: ``pre`` / ``post`` its state before and after
    (:data:`_FIELDS`), ``overlay`` the overlay keys held before, ``applied`` those it held in this decision
    (after this frame's random onsets, before the count-down), ``gui`` whether the GUI was open, ``held`` the
    keys and buttons (``btn<i>``, ``wheel``) of the intent."""

    pre: dict
    post: dict
    overlay: frozenset
    applied: frozenset
    gui: bool
    held: frozenset


def _name(key) -> str:
    """An overlay key's name as in :attr:`Decision.held` (a mouse button is an int in the overlay)."""
    return f"btn{key}" if isinstance(key, int) else str(key)


def _held(it: synthetic.Intent) -> frozenset:
    return frozenset(set(it.keys) | {f"btn{b}" for b in it.buttons} | ({"wheel"} if it.wheel else set()))


def replay(sim: synthetic.Simulation, frames: int) -> list[Decision]:
    """The first ``frames`` decisions of ``sim`` (a fresh simulation), stepped with its own decisions.

    The overlay keys a decision holds are seen by wrapping this one player's ``_apply_overlays`` (which runs
    after the frame's random onsets and before the count-down); the wrapper calls the original with the same
    arguments, so the random stream and every decision are the recorder's."""
    player = sim.player
    original = player._apply_overlays
    seen: dict = {}

    def apply_overlays(keys, buttons):
        seen["applied"] = frozenset(_name(k) for k in player.overlay)
        return original(keys, buttons)

    player._apply_overlays = apply_overlays
    out = []
    for _ in range(frames):
        sim.observe(render=False)
        pre = {k: getattr(player, k) for k in _FIELDS}
        overlay = frozenset(_name(k) for k in player.overlay)
        gui = bool(sim.world.gui_open)
        seen["applied"] = frozenset()  # the GUI script and the idle/linger modes apply no overlay
        it = sim.decide()
        out.append(Decision(pre, {k: getattr(player, k) for k in _FIELDS}, overlay, seen["applied"], gui, _held(it)))
        sim.step(it)
    return out


_MODES = {("idle", "explore"): "mode timer expiry", ("turn", "explore"): "mode timer expiry",
          ("linger", "explore"): "mode timer expiry", ("explore", "idle"): "random onset (idle, sprint, look, W drop)",
          ("target", "linger"): "screen: block broken", ("explore", "turn"): "screen: wall ahead / stuck -> turn"}


def cause_of(rec: list[Decision], f0: int, f1: int, button_changed: bool) -> str:
    """The cause of the change from the decision at frame ``f0`` (the previous recorded row's) to the one at
    ``f1`` (the target's; later frames between them were null lines the reader dropped); ``button_changed``:
    whether the button class changed (else only the camera's)."""
    a, b = rec[f0], rec[f1]
    if a.gui or b.gui:
        return "GUI plan step"
    if a.pre["mode"] != b.pre["mode"]:  # the first mode change in between is the cause
        for f in range(f0, f1):
            m = (rec[f].pre["mode"], rec[f].post["mode"])
            if m[0] == m[1]:
                continue
            if m == ("target", "turn"):
                return "mode timer expiry" if rec[f].pre["timer"] <= 1 else "screen: target lost / stuck"
            if m == ("explore", "target"):
                return "screen: target seen (15%/frame)" if rec[f].post["timer"] == 400 else "screen: dig the wall ahead (20%)"
            return _MODES.get(m, f"mode {m[0]}->{m[1]}")
    mode = b.pre["mode"]
    if button_changed:
        added, removed = b.held - a.held, a.held - b.held
        if added & (b.applied - b.overlay):
            return "overlay onset (random key or button)"
        if removed & (a.applied - b.applied):
            return "overlay expiry (hidden counter)"
        if "key.keyboard.left.control" in added | removed and (a.pre["sprint_left"] > 0) != (b.pre["sprint_left"] > 0):
            return ("random onset (idle, sprint, look, W drop)" if b.pre["sprint_left"] > 0
                    else "sprint/look counter expiry")
        if mode == "explore":
            return "random onset (idle, sprint, look, W drop)"
        if mode == "target":
            return "screen: approach/attack in target mode"
        if not added and not removed:
            return "button: no physical change (hotbar/reader)"
        return f"button: other ({mode})"
    if mode == "explore" and (a.pre["look_left"] > 0) != (b.pre["look_left"] > 0):
        return "camera: look start (random) / stop (counter)"
    if mode == "target":
        return "camera: steering to target + jitter"
    if mode == "turn" and a.pre["mode"] == "turn":
        return "camera: jitter (turning)"
    return "camera: mouse jitter"


def tag(cache, val: sampling.Windows, data_dir, simulation=synthetic.Simulation) -> tuple[np.ndarray | None, str | None]:
    """``(causes, None)``: ``str [N]``, the cause of each validation window's target that is a change step
    (:func:`jaxadapter.data.sampling.changed`), ``""`` elsewhere; or ``(None, why)`` where the recordings
    have no simulation behind them (:func:`jaxadapter.training.oracle.targets`). ``simulation(seed, index)``
    makes an episode's simulation."""
    per_episode, why = oracle.targets(cache, val, data_dir)
    if per_episode is None:
        return None, why
    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    chg = sampling.changed(tb, tc, val.prev_button, val.prev_camera)
    out = np.full(len(val), "", dtype=object)
    for (o, starts, frames, rows) in per_episode:
        cached = cache.episode(val.episodes[val.episode[rows[0]]].name)
        frame, segment = np.asarray(cached.array("frame")), cached.array("segment")
        pos = val.start[rows] + val.window - 2  # the previous row: the last action of the window's history
        seg = np.zeros(pos.size, np.int64) if segment is None else np.asarray(segment)[pos].astype(np.int64)
        before = np.asarray(starts)[seg] + frame[pos].astype(np.int64)
        rec = replay(simulation(o.seed, o.index), int(frames.max()) + 1)
        for r, f0, f1 in zip(rows, before, frames):
            if chg[r]:
                out[r] = cause_of(rec, int(f0), int(f1), bool(tb[r] != val.prev_button[r]))
    return out.astype(str), None


def floor_ce(cache, train: sampling.Windows, val: sampling.Windows, data_dir=None, store=None) -> np.ndarray | None:
    """``float64 [N]``: the floor's CE at each validation target (button, plus camera where it is on), from the
    same draws as :func:`jaxadapter.training.oracle.evaluate` (its store and key; drawn by it where missing),
    so that its mean is evaluate's ``val_ce``; None where there is no floor."""
    manifest = getattr(cache, "manifest", None) or {}
    data_dir = Path(data_dir if data_dir is not None else manifest.get("data_dir") or "")
    fields = {f.name for f in dataclasses.fields(contractor.ReaderOptions)}
    options = contractor.ReaderOptions(**{k: v for k, v in (manifest.get("reader_options") or {}).items()
                                                if k in fields})
    store = Path(store) if store is not None else Path(cache.dir).parent / "oracle"
    out, _ = oracle.evaluate(cache, train, val, data_dir, options, store=store, log=lambda *a: None)
    if out is None:
        return None
    per_episode, _ = oracle.targets(cache, val, data_dir)
    draws = oracle._load(store / f"{oracle._key(per_episode, oracle.K_DRAWS, options)}.npz")
    lb, lc = sampling.prior_log_probs(train.target_button, train.target_camera)
    b, c = oracle._target_ce(draws, val, np.exp(lb), np.exp(lc), oracle.PRIOR_DRAWS, np.ones(draws.button.shape))
    return b + c


def table(causes, ce: dict, reference: str | None = None) -> list[dict]:
    """Per cause of the change steps (``causes`` non-empty), grouped by family (:data:`FAMILIES` order, then
    by count): ``{"family", "cause", "n", "share", <name>: mean CE for each of ``ce`` (name -> float [N])}``,
    then a row per family (cause ``"all"``) and the total (family ``"all"``). With ``reference`` (a name in
    ``ce``, e.g. ``"floor"``) and a first name ``base`` in ``ce`` other than it, ``gap_share``: the share of
    the total gap ``sum(base - reference)`` over the change steps that falls on the row."""
    causes = np.asarray(causes).astype(str)
    chg = causes != ""
    n = int(chg.sum())
    names = list(ce)
    base = next((k for k in names if k != reference), None) if reference else None
    gap = (np.asarray(ce[base]) - np.asarray(ce[reference])) if base else None
    total = gap[chg].sum() if base else None

    def row(family, cause, m):
        r = {"family": family, "cause": cause, "n": int(m.sum()), "share": m.sum() / max(n, 1),
             **{k: float(np.asarray(v)[m].mean()) if m.any() else float("nan") for k, v in ce.items()}}
        if base:
            r["gap_share"] = float(gap[m].sum() / total) if total else float("nan")
        return r

    counts = Counter(causes[chg])
    rows = []
    for fam in FAMILIES + tuple(sorted({FAMILY.get(c, OTHER) for c in counts} - set(FAMILIES))):
        mine = [c for c, _ in counts.most_common() if FAMILY.get(c, OTHER) == fam]
        for c in mine:
            rows.append(row(fam, c, causes == c))
        if len(mine) > 1:
            rows.append(row(fam, "all", np.isin(causes, mine)))
    rows.append(row("all", "all change steps", chg))
    return rows


__all__ = ["FAMILIES", "FAMILY", "Decision", "cause_of", "floor_ce", "replay", "table", "tag"]
