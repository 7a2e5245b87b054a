"""Keyframes: the training windows where the past actions alone predict the next one worst.

Wen et al., "Keyframe-Focused Visual Imitation Learning" (ICML 2021): an imitation policy given a history of
observations learns to copy its own past actions and fails where the expert changes what it does. Their
remedy weighs the training samples by how badly a model of the *action history alone* predicts them: those
are the moments the expert decides something ("keyframes"). With their numbers, the samples whose
history-only error is in the top 10% weigh 5 in the loss, the others 1.

Here the history-only model is the grid's own history-only ablation of the transformer adapter
(:mod:`jaxadapter.training.experiment`, which trains it first when a run weighs keyframes), its error a
training window's CE (button + camera, with the run's prior correction), and the weight is
``anti_copy.keyframe_weight`` on the ``anti_copy.keyframe_share`` of the windows with the largest CE
(:class:`jaxadapter.training.config.AntiCopyConfig`; applied in :func:`jaxadapter.training.loop.make_batch`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..binary import camera_on
from ..data import sampling
from . import adapters
from . import loop as training
from .config import AntiCopyConfig


@functools.lru_cache(maxsize=4)
def _per_window_ce(acfg):
    @jax.jit
    def ce(params, feats, prev, button, camera, ratio_b, ratio_c):
        bl, cl = adapters.apply(params, acfg, feats, prev)
        lb = jax.nn.log_softmax(bl + ratio_b, axis=-1)
        lc = jax.nn.log_softmax(cl + ratio_c, axis=-1)
        on = camera_on(button)
        pick = lambda lp, t: jnp.take_along_axis(lp, t[:, None].astype(jnp.int32), axis=1)[:, 0]  # noqa: E731
        return -pick(lb, button) - pick(lc, camera) * on

    return ce


def window_errors(run_dir, windows: sampling.Windows, batch: int = 256) -> np.ndarray:
    """``float64 [N]``: the CE of the trained run in ``run_dir`` (:func:`jaxadapter.training.loop.load_run`) on each
    of ``windows``, with the run's ablation's input withheld as in its training."""
    run = training.load_run(run_dir)
    cfg = run["config"]
    return errors_of(run["params"], cfg.adapter, run["ratio"], windows, cfg.anti_copy.ablation, batch)


def errors_of(params, acfg, ratio, windows: sampling.Windows, ablation: str = "none", batch: int = 256) -> np.ndarray:
    """``float64 [N]``: each window's CE (button + camera) under ``params`` with the prior correction ``ratio``."""
    ce = _per_window_ce(acfg)
    anti_copy = AntiCopyConfig(ablation=ablation)
    out = np.empty(len(windows), np.float64)
    for lo in range(0, len(windows), batch):
        idx = np.arange(lo, min(lo + batch, len(windows)))
        b, n = training.make_batch(windows, idx, pad_to=batch, anti_copy=anti_copy)
        out[lo : lo + n] = np.asarray(ce(params, b["feats"], b["prev"], b["button"], b["camera"], *ratio))[:n]
    return out


def mark(errors, share: float) -> np.ndarray:
    """``bool [N]``: the ``ceil(share * N)`` windows of largest ``errors`` (ties broken by position, stably)."""
    errors = np.asarray(errors, np.float64)
    top = int(np.ceil(share * errors.size))
    out = np.zeros(errors.size, bool)
    out[np.argsort(-errors, kind="stable")[:top]] = True
    return out


def keyframes_for(run_dir, cache, cfg) -> np.ndarray:
    """The keyframes of ``cfg``'s training windows of ``cache``, marked by the history-only run in ``run_dir``."""
    data = training.prepare_data(cache, cfg)
    return mark(window_errors(run_dir, data.train), cfg.anti_copy.keyframe_share)


__all__ = ["errors_of", "keyframes_for", "mark", "window_errors"]
