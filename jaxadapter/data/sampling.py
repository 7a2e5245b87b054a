"""Training samples: the episode split, the window index, batch gathering and the class-balanced sampler.

A sample is a window of T consecutive steps of one episode: the features of frames o_1..o_T, the
actions a_1..a_{T-1} (as binary vectors of their hierarchical classes) and the target a_T, its button
class and camera class. Windows start at every position ``0, stride, 2*stride, ...`` that leaves T steps.

**The split** is by episode, never by window (neighbouring windows share T-1 frames, so a window split
would leak), and deterministic: :func:`split_episodes` ranks episodes by a hash of ``(seed, name)`` and
sends the first ones to validation, so the split does not depend on the order the cache lists them in.

**Balanced sampling.** :class:`BalancedSampler` draws the training windows of an epoch with replacement,
with weight ``count(target class) ** -power`` (``power`` 0: every window once per epoch, in a random
order; 1: every class equally often). The class is the target's *button class* by default: the button
head is where the imbalance is extreme (8641 classes, a few hold most targets) while the camera head's
main imbalance, "no camera move", is already taken out by the camera meta-action. ``key="joint"`` uses
the (button, camera) pair instead. Validation is never resampled.

**Keeping validation CE honest.** A model trained on the balanced draws learns the *sampled* prior
``q(c)`` instead of the natural ``f(c)``; its CE on the natural validation distribution is then worse for
no fault of its features. We correct for that instead of forbidding it: at evaluation (and in the agent)
the logits get ``log f(c) - log q(c)`` added per class (:meth:`BalancedSampler.log_prior_ratio`), the
Bayes correction from the sampled to the natural prior, exact for the head whose class the weights are
computed from and a marginal approximation for the other head. ``TrainConfig``'s default power is 0.25
(class-balanced draws as the seed used, tempered: at 0.5 the transformer adapter already overfits the demo data by epoch 4) with
this correction; power 0 trains on the natural distribution and needs no correction.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from ..actions import (
    CAMERA_ON_TABLE,
    N_BUTTON_CLASSES,
    N_CAMERA_CLASSES,
    binary_vector,
    classes_to_factored,
)
from ..errors import TrainError


# ---------------------------------------------------------------------------------------------- split


def split_episodes(names, val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """``(train_names, val_names)``, each sorted; ``round(val_fraction * n)`` episodes (at least 1) go to val.

    Deterministic in ``(names, val_fraction, seed)`` and independent of the order of ``names``.
    """
    names = sorted(set(names))
    if not 0.0 < val_fraction < 1.0:
        raise TrainError(f"val_fraction must be between 0 and 1 (exclusive), got {val_fraction}")
    if len(names) < 2:
        raise TrainError(
            f"need at least 2 episodes to split into training and validation by episode, got {len(names)}"
        )
    n_val = min(max(int(round(val_fraction * len(names))), 1), len(names) - 1)
    rank = sorted(names, key=lambda n: hashlib.sha256(f"{seed}\0{n}".encode()).hexdigest())
    val = set(rank[:n_val])
    return [n for n in names if n not in val], [n for n in names if n in val]


# -------------------------------------------------------------------------------------------- windows


class EpisodeArrays:
    """What batches are gathered from for one episode: memory-mapped features and compact actions.

    ``features [L, D]`` (the cache's memmap, float16 or float32), ``button_class [L]``, ``camera_class
    [L]`` int32, ``binary [L, 42]`` uint8: the round-trip binary vector of each step's action.
    """

    def __init__(self, episode):
        self.name = episode.name
        self.length = int(episode.length)
        self.features = episode.features
        bc = np.asarray(episode.button_class).astype(np.int64)
        cc = np.asarray(episode.camera_class).astype(np.int64)
        if self.features is None or self.features.ndim != 2 or self.features.shape[0] != self.length:
            shape = None if self.features is None else tuple(self.features.shape)
            raise TrainError(f"episode {self.name!r}: features have shape {shape}, expected [{self.length}, D]")
        if bc.shape != (self.length,) or cc.shape != (self.length,):
            raise TrainError(
                f"episode {self.name!r}: button_class {bc.shape} / camera_class {cc.shape} do not match its "
                f"{self.length} frames"
            )
        bad = np.flatnonzero((bc < 0) | (bc >= N_BUTTON_CLASSES) | (cc < 0) | (cc >= N_CAMERA_CLASSES))
        if bad.size:
            i = int(bad[0])
            raise TrainError(
                f"episode {self.name!r}: frame {i}: action classes ({bc[i]}, {cc[i]}) outside "
                f"0..{N_BUTTON_CLASSES - 1} / 0..{N_CAMERA_CLASSES - 1}"
            )
        self.button_class = bc.astype(np.int32)
        self.camera_class = cc.astype(np.int32)
        self.binary = binary_vector(*classes_to_factored(bc, cc)).astype(np.uint8)


@dataclass(frozen=True)
class Windows:
    """Every window of a set of episodes: ``episode [N]`` (index into ``episodes``) and ``start [N]``.

    ``target_button [N]``, ``target_camera [N]`` are the classes of each window's last step, ``prev_button
    [N]``, ``prev_camera [N]`` those of the step before it (a_{T-1}, what "repeat the last action" predicts).
    ``skipped``: names of the episodes shorter than ``window``.
    """

    episodes: tuple
    window: int
    episode: np.ndarray
    start: np.ndarray
    target_button: np.ndarray
    target_camera: np.ndarray
    prev_button: np.ndarray
    prev_camera: np.ndarray
    skipped: tuple

    def __len__(self) -> int:
        return int(self.episode.shape[0])

    def target_positions(self) -> list[np.ndarray]:
        """Per episode, the step indices that are a window's target (for baselines over the same targets)."""
        out = []
        for i in range(len(self.episodes)):
            out.append(self.start[self.episode == i] + self.window - 1)
        return out


def make_windows(episodes, window: int, stride: int = 1, what: str = "episodes") -> Windows:
    """Index the windows of ``episodes`` (objects with ``name``, ``length``, ``button_class``, ...).

    Episodes shorter than ``window`` are skipped (their names are kept in ``skipped``); if that leaves
    none, :class:`TrainError` says how long the longest one is.
    """
    if window < 2:
        raise TrainError(f"window must be >= 2 steps (T frames and T-1 previous actions), got {window}")
    if stride < 1:
        raise TrainError(f"stride must be >= 1, got {stride}")
    arrays = [e if isinstance(e, EpisodeArrays) else EpisodeArrays(e) for e in episodes]
    ep_idx, starts, skipped = [], [], []
    for i, e in enumerate(arrays):
        if e.length < window:
            skipped.append(e.name)
            continue
        s = np.arange(0, e.length - window + 1, stride, dtype=np.int64)
        ep_idx.append(np.full(s.shape, i, np.int64))
        starts.append(s)
    if not starts:
        longest = max(arrays, key=lambda e: e.length, default=None)
        where = f"the longest has {longest.length} steps ({longest.name})" if longest else "there are none"
        raise TrainError(f"window T={window} is longer than every one of the {len(arrays)} {what}: {where}; use a smaller window")
    ep_idx, starts = np.concatenate(ep_idx), np.concatenate(starts)
    def classes_at(offset):
        return (np.array([arrays[e].button_class[s + offset] for e, s in zip(ep_idx, starts)], np.int32),
                np.array([arrays[e].camera_class[s + offset] for e, s in zip(ep_idx, starts)], np.int32))

    return Windows(tuple(arrays), window, ep_idx, starts, *classes_at(window - 1), *classes_at(window - 2), tuple(skipped))


def gather(windows: Windows, idx) -> dict:
    """The batch of windows ``idx``: ``feats float32 [B, T, D]``, ``prev float32 [B, T-1, 42]``,
    ``button int32 [B]``, ``camera int32 [B]`` (the target a_T) and ``prev_button``, ``prev_camera`` int32
    ``[B]`` (the classes of a_{T-1})."""
    t = windows.window
    idx = np.asarray(idx)
    ep0 = windows.episodes[int(windows.episode[idx[0]])] if idx.size else None
    d = ep0.features.shape[1] if ep0 is not None else 0
    feats = np.empty((idx.size, t, d), np.float32)
    prev = np.empty((idx.size, t - 1, 42), np.float32)
    for j, i in enumerate(idx):
        ep = windows.episodes[int(windows.episode[i])]
        s = int(windows.start[i])
        feats[j] = ep.features[s : s + t]
        prev[j] = ep.binary[s : s + t - 1]
    return {"feats": feats, "prev": prev, "button": windows.target_button[idx], "camera": windows.target_camera[idx],
            "prev_button": windows.prev_button[idx], "prev_camera": windows.prev_camera[idx]}


def changed(button, camera, prev_button, prev_camera) -> np.ndarray:
    """``[N]`` bool: the target action differs from the previous one (its button class or its camera class;
    the camera class is the null class 60 wherever the camera meta-action is off)."""
    return (np.asarray(button) != np.asarray(prev_button)) | (np.asarray(camera) != np.asarray(prev_camera))


ABLATIONS = ("none", "history-only", "vision-only")


def withhold(feats_btd, prev_bsa, ablation: str):
    """The adapter's inputs under an ablation: ``"history-only"`` puts a constant (0) in place of every frame
    feature, ``"vision-only"`` in place of every previous action (an all-zero action vector is no real action:
    a real one always has a pitch and a yaw bin), ``"none"`` leaves both. numpy or jax arrays."""
    if ablation == "history-only":
        return feats_btd * 0, prev_bsa
    if ablation == "vision-only":
        return feats_btd, prev_bsa * 0
    if ablation == "none":
        return feats_btd, prev_bsa
    raise TrainError(f"unknown ablation {ablation!r} (expected one of {', '.join(ABLATIONS)})")


# -------------------------------------------------------------------------------------------- priors


def smoothed_prior(counts, unseen_mass: float | None = None) -> np.ndarray:
    """A probability vector from (possibly weighted) class counts ``[C]`` that gives unseen classes a little.

    Unseen classes share ``unseen_mass`` uniformly (default: the Good–Turing estimate, the fraction of
    samples whose class was seen exactly once, clamped to ``[1/(N+1), 0.5]``); seen classes share the
    rest in proportion to their counts. No class gets probability 0, so the CE of a class the training
    set never had is large but finite.
    """
    counts = np.asarray(counts, np.float64)
    total = counts.sum()
    if total <= 0:
        raise TrainError("class prior from zero samples")
    seen = counts > 0
    n_unseen = int((~seen).sum())
    if n_unseen == 0:
        return counts / total
    if unseen_mass is None:
        singletons = float(np.sum(np.isclose(counts, 1.0)))
        unseen_mass = min(max(singletons / total, 1.0 / (total + 1.0)), 0.5)
    p = np.where(seen, (1.0 - unseen_mass) * counts / total, unseen_mass / n_unseen)
    return p


def class_counts(classes, n_classes: int, weights=None) -> np.ndarray:
    return np.bincount(np.asarray(classes, np.int64), weights=weights, minlength=n_classes).astype(np.float64)


def prior_log_probs(target_button, target_camera) -> tuple[np.ndarray, np.ndarray]:
    """Log of the smoothed training-set priors: buttons over all targets ``[8641]``, camera over the
    camera-on targets ``[121]`` (the camera head is trained and scored only there)."""
    tb = np.asarray(target_button, np.int64)
    on = CAMERA_ON_TABLE[tb]
    cb = class_counts(tb, N_BUTTON_CLASSES)
    cc = class_counts(np.asarray(target_camera, np.int64)[on], N_CAMERA_CLASSES)
    if cc.sum() == 0:  # no camera-on target at all: any camera prior is as good as another
        cc = np.ones(N_CAMERA_CLASSES)
    return np.log(smoothed_prior(cb)).astype(np.float32), np.log(smoothed_prior(cc)).astype(np.float32)


def histogram_summary(classes, weights=None, top: int = 5) -> dict:
    """Shape of a class histogram: classes present, the share of the ``top`` biggest, the effective number
    of classes ``exp(entropy)``, and the ``top`` classes with their shares."""
    classes = np.asarray(classes, np.int64)
    w = np.ones(classes.shape, np.float64) if weights is None else np.asarray(weights, np.float64)
    uniq, inv = np.unique(classes, return_inverse=True)
    mass = np.bincount(inv, weights=w)
    mass = mass / mass.sum()
    order = np.argsort(-mass, kind="stable")
    nz = mass[mass > 0]
    return {
        "classes": int(uniq.size),
        "top_share": float(mass[order[:top]].sum()),
        "effective_classes": float(np.exp(-(nz * np.log(nz)).sum())),
        "top": [[int(uniq[i]), float(mass[i])] for i in order[:top]],
    }


# -------------------------------------------------------------------------------------------- sampler


class BalancedSampler:
    """Draws the training windows of each epoch with weight ``count(class of the target) ** -power``.

    ``key`` "button" (default: the target's button class) or "joint" (button class and, where the camera
    meta-action is on, camera class). ``power`` 0 gives a random permutation of all windows per epoch.
    """

    def __init__(self, windows: Windows, power: float = 0.0, key: str = "button"):
        if not 0.0 <= power <= 1.0:
            raise TrainError(f"balance_power must be between 0 and 1, got {power}")
        if key not in ("button", "joint"):
            raise TrainError(f"balance key must be 'button' or 'joint', got {key!r}")
        self.windows, self.power, self.key = windows, float(power), key
        tb = windows.target_button.astype(np.int64)
        if key == "button":
            self.classes = tb
        else:
            cam = np.where(CAMERA_ON_TABLE[tb], windows.target_camera, N_CAMERA_CLASSES)
            self.classes = tb * (N_CAMERA_CLASSES + 1) + cam
        _, inv, counts = np.unique(self.classes, return_inverse=True, return_counts=True)
        w = counts[inv].astype(np.float64) ** (-self.power)
        self.weights = w / w.sum()  # [N], sums to 1

    def __len__(self) -> int:
        return len(self.windows)

    def epoch(self, rng: np.random.Generator) -> np.ndarray:
        """Window indices for one epoch (``len(self)`` of them)."""
        n = len(self.windows)
        if self.power == 0.0:
            return rng.permutation(n)
        return rng.choice(n, size=n, replace=True, p=self.weights)

    def histograms(self, top: int = 5) -> dict:
        """The target-class histogram before (natural) and after (expected under the draws) balancing."""
        return {
            "key": self.key,
            "power": self.power,
            "before": histogram_summary(self.classes, None, top),
            "after": histogram_summary(self.classes, self.weights, top),
        }

    def describe(self) -> str:
        h = self.histograms()
        b, a = h["before"], h["after"]
        return (
            f"sampler: balance power {self.power:g} on the {self.key} class, {b['classes']} classes; "
            f"top-5 share {100 * b['top_share']:.1f}% -> {100 * a['top_share']:.1f}%, effective classes "
            f"{b['effective_classes']:.1f} -> {a['effective_classes']:.1f}"
        )

    def log_prior_ratio(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-class ``log f(c) - log q(c)`` for each head (``[8641]``, ``[121]``; 0 for absent classes).

        ``f``: the natural frequency of the class among training targets, ``q``: its frequency under the
        sampler's draws. Adding these to the logits turns a model fitted to the draws into one for the
        natural distribution. All zeros when ``power`` is 0.
        """
        tb = self.windows.target_button.astype(np.int64)
        on = CAMERA_ON_TABLE[tb]
        tc = self.windows.target_camera.astype(np.int64)
        out = []
        for classes, n, mask in ((tb, N_BUTTON_CLASSES, None), (tc, N_CAMERA_CLASSES, on)):
            if mask is not None:
                classes, w = classes[mask], self.weights[mask]
            else:
                w = self.weights
            ratio = np.zeros(n, np.float64)
            if classes.size and self.power > 0:
                f = class_counts(classes, n)
                q = class_counts(classes, n, w)
                seen = f > 0
                ratio[seen] = np.log(f[seen] / f.sum()) - np.log(q[seen] / q.sum())
            out.append(ratio.astype(np.float32))
        return out[0], out[1]

    def sampled_log_prior(self) -> tuple[np.ndarray, np.ndarray]:
        """Log priors ``([8641], [121])`` under the draws (smoothed as :func:`prior_log_probs`): the
        adapter's head biases start here, so that, with the correction, it starts at the natural prior."""
        lb, lc = prior_log_probs(self.windows.target_button, self.windows.target_camera)
        rb, rc = self.log_prior_ratio()
        return _renorm(lb - rb), _renorm(lc - rc)


def _renorm(logp):
    logp = np.asarray(logp, np.float64)
    m = logp.max()
    return (logp - m - np.log(np.exp(logp - m).sum())).astype(np.float32)


__all__ = [
    "ABLATIONS",
    "BalancedSampler",
    "EpisodeArrays",
    "TrainError",
    "Windows",
    "changed",
    "class_counts",
    "gather",
    "histogram_summary",
    "make_windows",
    "prior_log_probs",
    "smoothed_prior",
    "split_episodes",
    "withhold",
]
