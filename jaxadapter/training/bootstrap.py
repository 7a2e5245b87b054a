"""How sure a comparison of two runs is: their per-window validation values, and a paired bootstrap over them.

At its last epoch every run keeps, per validation window, the two terms whose means the table prints
(:func:`jaxadapter.training.losses.metric_sums` with ``with_rows``): ``ce`` (button CE + camera CE where the
target's camera is on) and ``mae``, whether the window is a change step, and where it lies (its validation
episode and first step). They are in the run folder's ``val_windows.npz`` (:func:`write_windows`,
:func:`read_windows`); their means over all windows and over the change steps are the run's ``val_ce``,
``val_mae``, ``val_ce_change`` and ``val_mae_change``.

:func:`compare` says how much lower one run's means are than another's, in percent of the other's, with a
percentile interval (Efron & Tibshirani, *An Introduction to the Bootstrap*, 1993, ch. 13). The two runs
must have scored the same windows; each draw resamples the *same* units for both (a paired bootstrap: what
is common to the two runs, such as a hard episode, cancels) and recomputes both means as ratios of the
resampled sums. The unit, because the windows of one episode are correlated:

* **whole validation episodes** when there are at least :data:`MIN_EPISODES` of them: a draw takes as many
  episodes, with replacement;
* otherwise **blocks of** :data:`BLOCK_STEPS` **contiguous steps** (the windows whose first step falls in
  the block; shorter where an episode would have fewer than :data:`MIN_BLOCKS` of them) *within* each
  episode, each episode's blocks resampled among themselves (a stratified block bootstrap, Künsch 1989):
  with two episodes an episode bootstrap has three distinct outcomes. The blocks
  see how the numbers vary within the episodes held out, not between worlds, so such an interval is
  narrower than one over many episodes would be; every report of it names its unit.

Only numpy: the draws are :data:`DRAWS` index sets from ``numpy.random.default_rng(seed)``, so an interval
is the same every time for the same values and seed.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ..utils import atomic_write_bytes

VAL_WINDOWS = "val_windows.npz"
FORMAT = "jaxadapter.val_windows/1"
DRAWS = 2000
LEVEL = 0.9
MIN_EPISODES = 5  # from this many validation episodes on, they are the unit; below, blocks within them
BLOCK_STEPS = 100  # 5 s at 20 Hz
MIN_BLOCKS = 5  # per episode: a shorter episode's blocks are shorter
_CHUNK = 250  # draws at a time (bounds the memory of the index sets)
# per-unit sums, in this order: windows, CE, MAE; change steps, their CE, their MAE
_N, _CE, _MAE, _NC, _CEC, _MAEC = range(6)


def write_windows(path, rows: dict, windows, epoch: int) -> None:
    """``path`` (atomically): the per-window values ``rows`` (``ce``, ``mae``, ``change``, each ``[N]``, in the order
    of ``windows``, a :class:`jaxadapter.data.sampling.Windows`) of epoch ``epoch``, with where each window lies."""
    buf = io.BytesIO()
    np.savez(buf, format=np.array(FORMAT), epoch=np.array(int(epoch)), window=np.array(int(windows.window)),
             episodes=np.array([e.name for e in windows.episodes], dtype=str),
             episode=np.asarray(windows.episode, np.int32), start=np.asarray(windows.start, np.int32),
             ce=np.asarray(rows["ce"], np.float32), mae=np.asarray(rows["mae"], np.float32),
             change=np.asarray(rows["change"]) > 0)
    atomic_write_bytes(path, buf.getvalue())


def read_windows(path) -> dict | None:
    """What :func:`write_windows` wrote (numpy arrays; ``episodes`` a list of names), or None where ``path`` is
    missing, unreadable or of another format."""
    try:
        with np.load(Path(path), allow_pickle=False) as f:
            if str(f["format"]) != FORMAT:
                return None
            out = {k: f[k] for k in ("episode", "start", "ce", "mae", "change")}
            out.update(epoch=int(f["epoch"]), window=int(f["window"]), episodes=[str(n) for n in f["episodes"]])
    except (OSError, ValueError, KeyError):
        return None
    n = out["ce"].shape
    if any(out[k].shape != n for k in ("episode", "start", "mae", "change")):
        return None
    return out


def means(w: dict) -> dict:
    """``{"ce", "mae", "ce_change", "mae_change"}`` of per-window values ``w`` (float64; NaN over no change step)."""
    s = _unit_sums([w], np.zeros(len(w["ce"]), np.int64), 1)[0, 0]
    return dict(zip(("ce", "mae", "ce_change", "mae_change"), (float(v) for v in _ratios(s))))


def same_windows(a: dict, b: dict) -> bool:
    """Whether ``a`` and ``b`` score the same validation windows (episodes, first steps, window length)."""
    return (a["episodes"] == b["episodes"] and a["window"] == b["window"] and np.array_equal(a["episode"], b["episode"])
            and np.array_equal(a["start"], b["start"]))


def units(w: dict, min_episodes: int = MIN_EPISODES, block_steps: int = BLOCK_STEPS) -> tuple[np.ndarray, list, dict]:
    """The resampling units of windows ``w`` (module docstring): ``(unit [N], strata, description)``.

    ``unit[i]``: the unit of window ``i`` (0..U-1); ``strata``: arrays of unit numbers, each resampled among
    itself with replacement (one stratum of episodes, or one per episode of its blocks); ``description``:
    ``{"unit": "episode" | "block", "units": U, "episodes": E, "block_steps"}``. An episode whose windows start
    over ``S`` steps is cut into ``max(MIN_BLOCKS, ceil(S / block_steps))`` blocks of equal length (at most
    ``block_steps``; ``block_steps`` records the longest): fewer would leave its stratum too few outcomes."""
    episode, start = np.asarray(w["episode"], np.int64), np.asarray(w["start"], np.int64)
    present = np.unique(episode)
    if present.size >= min_episodes:
        unit = np.searchsorted(present, episode)
        return unit, [np.arange(present.size)], {"unit": "episode", "units": int(present.size),
                                                 "episodes": int(present.size), "block_steps": None}
    unit, strata, longest = np.zeros(len(episode), np.int64), [], 1
    for e in present:
        at = np.flatnonzero(episode == e)
        offset = start[at] - start[at].min()
        span = int(offset.max()) + 1
        length = -(-span // max(MIN_BLOCKS, -(-span // block_steps)))
        block = offset // length
        first = sum(s.size for s in strata)
        kinds = np.unique(block)
        unit[at] = first + np.searchsorted(kinds, block)
        strata.append(first + np.arange(kinds.size))
        longest = max(longest, length)
    return unit, strata, {"unit": "block", "units": int(sum(s.size for s in strata)), "episodes": int(present.size),
                          "block_steps": int(longest)}


def _unit_sums(runs: list[dict], unit: np.ndarray, n_units: int) -> np.ndarray:
    """``[U, len(runs), 6]`` float64: per unit and run, the sums of :data:`_N` .. :data:`_MAEC`."""
    out = np.zeros((n_units, len(runs), 6))
    for r, w in enumerate(runs):
        ce, mae = np.asarray(w["ce"], np.float64), np.asarray(w["mae"], np.float64)
        chg = np.asarray(w["change"], np.float64)
        for k, v in enumerate((np.ones_like(ce), ce, mae, chg, chg * ce, chg * mae)):
            out[:, r, k] = np.bincount(unit, weights=v, minlength=n_units)
    return out


def _ratios(s: np.ndarray) -> np.ndarray:
    """Sums ``[..., 6]`` -> means ``[4, ...]``: CE, MAE, CE on change steps, MAE on change steps."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.stack([s[..., _CE] / s[..., _N], s[..., _MAE] / s[..., _N],
                         s[..., _CEC] / s[..., _NC], s[..., _MAEC] / s[..., _NC]])


def _draw_sums(sums: np.ndarray, strata: list, draws: int, seed: int) -> np.ndarray:
    """``[draws, runs, 6]``: the sums of ``draws`` resamples of the units (the same units for every run)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((draws, *sums.shape[1:]))
    flat = sums.reshape(sums.shape[0], -1)
    for lo in range(0, draws, _CHUNK):
        b = min(_CHUNK, draws - lo)
        for stratum in strata:
            k = stratum.size
            pick = rng.integers(0, k, size=(b, k))
            counts = np.bincount((np.arange(b)[:, None] * k + pick).ravel(), minlength=b * k).reshape(b, k)
            out[lo:lo + b] += (counts @ flat[stratum]).reshape(b, *sums.shape[1:])
    return out


def pct_lower(ref, x):
    """How much lower ``x`` is than ``ref``, in percent of ``ref`` (negative: higher)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return 100.0 * (np.asarray(ref) - np.asarray(x)) / np.asarray(ref)


def compare(ref: dict, other: dict, draws: int = DRAWS, seed: int = 0, level: float = LEVEL,
            min_episodes: int = MIN_EPISODES, block_steps: int = BLOCK_STEPS) -> dict:
    """How much lower ``other``'s means are than ``ref``'s, with a paired bootstrap interval (module docstring).

    ``ref``, ``other``: per-window values (:func:`read_windows`) of the same windows (:func:`same_windows`;
    ValueError otherwise). Returns ``{"ce", "mae", "ce_change", "mae_change"}``, each ``{"point": % lower,
    "interval": [lo, hi]}`` (the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles of the draws' % lower;
    None where a mean is undefined, e.g. no change step), and the unit's description (:func:`units`) with
    ``draws``, ``seed`` and ``level``.
    """
    if not same_windows(ref, other):
        raise ValueError("the two runs did not score the same validation windows")
    unit, strata, desc = units(ref, min_episodes, block_steps)
    sums = _unit_sums([ref, other], unit, desc["units"])
    point = pct_lower(*_ratios(sums.sum(0)).T)  # [4]: per mean
    drawn = _ratios(_draw_sums(sums, strata, draws, seed))  # [4, draws, 2]
    d = pct_lower(drawn[..., 0], drawn[..., 1])  # [4, draws]
    q = 50.0 * np.array([1.0 - level, 1.0 + level])
    out = {}
    for i, key in enumerate(("ce", "mae", "ce_change", "mae_change")):
        ok = np.isfinite(d[i])
        interval = [float(v) for v in np.percentile(d[i][ok], q)] if np.isfinite(point[i]) and ok.any() else None
        out[key] = {"point": float(point[i]) if np.isfinite(point[i]) else None, "interval": interval}
    return {**out, **desc, "draws": int(draws), "seed": int(seed), "level": float(level)}
