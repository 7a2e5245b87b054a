"""Predictors that learn nothing from the frames, scored on the validation windows as the adapters are.

* ``prior``: the smoothed training-set class frequencies (:func:`jaxadapter.data.sampling.prior_log_probs`)
  as one constant prediction.
* ``copy``: "repeat the previous action". At 20 Hz a_T = a_{T-1} on most steps, so this is the number an
  adapter that reads a_1..a_{T-1} has to beat before it can be said to use what it sees. Its accuracy is
  the share of targets equal to a_{T-1} (camera: over camera-on targets), and exactly 0 on the change
  steps. Its CE and MAE are those of a calibrated copy distribution per head,
  ``p(c) = s * [c == previous class] + (1 - s) * prior(c)``, with the stay probability ``s`` of each head
  fitted by maximum likelihood on the training windows (the camera head's on the camera-on targets) and
  the camera term counted as :mod:`jaxadapter.training.losses` counts it.
* ``vpt_zero_shot`` (VPT caches): VPT's own pretrained head, from the arrays the extraction stored.

Every baseline is a dict of the same ``val_*`` keys as an epoch record of a run, change-step metrics
included (``val_ce_change``, ``val_mae_change``, ``val_acc_buttons_change``, ``val_acc_camera_change``);
an accuracy a baseline has no argmax for (VPT's head stores only the true classes' log-probabilities) is
left out. Plain numpy, float64.
"""

from __future__ import annotations

import numpy as np

from ..actions import (
    BUTTON_CLASS_TABLE,
    CAMERA_CLASS_TABLE,
    CAMERA_NULL_BIN,
    CAMERA_ON_TABLE,
    N_CAMERA_BINS,
    binary_vector,
    classes_to_factored,
)
from ..binary import binary_marginals_numpy
from ..data import sampling

_S_GRID = np.linspace(0.0, 0.9995, 2000)


def score(val: sampling.Windows, ce_b, ce_c, pred_binary, hit_b=None, hit_c=None) -> dict:
    """The ``val_*`` metrics from per-window terms over ``val``'s windows ``[N]``.

    ``ce_b``: -log p(target button class); ``ce_c``: -log p(target camera class), already 0 where the
    target's camera is off; ``pred_binary [N, 42]`` (or ``[1, 42]``): the predicted binary marginals;
    ``hit_b``, ``hit_c``: whether the argmax equals the target (hit_c counted over camera-on targets).
    """
    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    on = CAMERA_ON_TABLE[tb]
    truth = binary_vector(*classes_to_factored(tb, tc)).astype(np.float64)
    err = np.abs(np.asarray(pred_binary, np.float64) - truth).mean(axis=1)
    ce = np.asarray(ce_b, np.float64) + np.asarray(ce_c, np.float64)
    chg = sampling.changed(tb, tc, val.prev_button, val.prev_camera)
    chg_b = tb != val.prev_button
    chg_c = on & (tc != val.prev_camera)

    def mean(x, where=None):
        x = np.asarray(x, np.float64)
        if where is not None:
            x = x[where]
        return float(x.mean()) if x.size else None

    out = {"val_ce": mean(ce), "val_ce_buttons": mean(ce_b), "val_ce_camera": mean(ce_c), "val_mae": mean(err),
           "val_ce_change": mean(ce, chg), "val_mae_change": mean(err, chg)}
    if hit_b is not None:
        hit_b, hit_c = np.asarray(hit_b, np.float64), np.asarray(hit_c, np.float64)
        out.update(val_acc_buttons=mean(hit_b), val_acc_camera=mean(hit_c, on),
                   val_acc_buttons_change=mean(hit_b, chg_b), val_acc_camera_change=mean(hit_c, chg_c))
    return out


def prior(train: sampling.Windows, val: sampling.Windows) -> dict:
    """The smoothed training-set prior as a constant prediction, scored on ``val``."""
    lb, lc = sampling.prior_log_probs(train.target_button, train.target_camera)
    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    on = CAMERA_ON_TABLE[tb]
    pred = binary_marginals_numpy(lb[None], lc[None])  # [1, 42], the same for every window
    return score(val, -lb.astype(np.float64)[tb], -lc.astype(np.float64)[tc] * on, pred,
                 int(np.argmax(lb)) == tb, int(np.argmax(lc)) == tc)


def fit_stay(target, prev, prior_p) -> float:
    """The maximum-likelihood ``s`` of ``p(c) = s [c == prev] + (1 - s) prior(c)`` over ``target [N]``.

    The log-likelihood is concave in ``s``; a grid of 2000 values in [0, 0.9995] is exact to its step."""
    target, prev = np.asarray(target, np.int64), np.asarray(prev, np.int64)
    if target.size == 0:
        return 0.0
    pi = np.asarray(prior_p, np.float64)[target]
    stay = (target == prev)[:, None]
    ll = np.log(np.where(stay, _S_GRID[None] + (1 - _S_GRID[None]) * pi[:, None], (1 - _S_GRID[None]) * pi[:, None]))
    return float(_S_GRID[int(np.argmax(ll.sum(axis=0)))])


def stay_logits(train: sampling.Windows, log_prior_b, log_prior_c, smoothing: float = 5.0):
    """Per class, the logit that turns a prediction of ``exp(log_prior)`` into the class's stay probability
    when it was the previous action: ``logit(s_c) - logit(prior_c)`` (``[8641]``, ``[121]``), ``s_c`` the
    share of training windows whose previous class c is repeated, smoothed towards the overall share with
    ``smoothing`` pseudo-windows. The copy residual of an adapter starts here, so that a fresh adapter
    predicts about what the calibrated copy does."""
    out = []
    on = CAMERA_ON_TABLE[train.target_button]
    for target, prev, log_prior in ((train.target_button, train.prev_button, log_prior_b),
                                    (train.target_camera[on], train.prev_camera[on], log_prior_c)):
        n = np.asarray(log_prior).shape[0]
        target, prev = np.asarray(target, np.int64), np.asarray(prev, np.int64)
        stays = np.bincount(prev[target == prev], minlength=n).astype(np.float64)
        seen = np.bincount(prev, minlength=n).astype(np.float64)
        overall = stays.sum() / max(seen.sum(), 1.0)
        s = np.clip((stays + smoothing * overall) / (seen + smoothing), 1e-4, 1 - 1e-4)
        p = np.clip(np.exp(np.asarray(log_prior, np.float64)), 1e-9, 1 - 1e-4)
        out.append((np.log(s / (1 - s)) - np.log(p / (1 - p))).astype(np.float32))
    return out[0], out[1]


def copy(train: sampling.Windows, val: sampling.Windows) -> dict:
    """"Repeat a_{T-1}": accuracy of the repeat, CE / MAE of the calibrated copy distribution (module
    docstring), fitted on ``train`` and scored on ``val``; ``stay_buttons`` / ``stay_camera`` are the fits."""
    lb, lc = sampling.prior_log_probs(train.target_button, train.target_camera)
    pb, pc = np.exp(lb.astype(np.float64)), np.exp(lc.astype(np.float64))
    on_train = CAMERA_ON_TABLE[train.target_button]
    s_b = fit_stay(train.target_button, train.prev_button, pb)
    s_c = fit_stay(train.target_camera[on_train], train.prev_camera[on_train], pc)

    tb, tc = val.target_button.astype(np.int64), val.target_camera.astype(np.int64)
    prev_b, prev_c = val.prev_button.astype(np.int64), val.prev_camera.astype(np.int64)
    on = CAMERA_ON_TABLE[tb]
    p_tb = s_b * (tb == prev_b) + (1 - s_b) * pb[tb]
    p_tc = s_c * (tc == prev_c) + (1 - s_c) * pc[tc]
    # binary marginals of the mixture, in closed form: the buttons and P(camera on) are linear in p(button);
    # each camera axis is P(on) * (its bins' marginal under p(camera)) + P(off) * one-hot(null bin)
    buttons_cb = BUTTON_CLASS_TABLE.astype(np.float64)
    on_c = CAMERA_ON_TABLE.astype(np.float64)
    eye = np.eye(N_CAMERA_BINS)
    axes = [eye[CAMERA_CLASS_TABLE[:, k]] for k in (0, 1)]  # [121, 11] each: class -> one-hot bin
    buttons = s_b * buttons_cb[prev_b] + (1 - s_b) * (pb @ buttons_cb)
    p_on = (s_b * on_c[prev_b] + (1 - s_b) * (pb @ on_c))[:, None]
    cams = [p_on * (s_c * ax[prev_c] + (1 - s_c) * (pc @ ax)) + (1 - p_on) * eye[CAMERA_NULL_BIN] for ax in axes]
    pred = np.concatenate([buttons, *cams], axis=1)
    out = score(val, -np.log(p_tb), -np.log(p_tc) * on, pred, tb == prev_b, tc == prev_c)
    return {**out, "stay_buttons": s_b, "stay_camera": s_c}


def vpt_zero_shot(val: sampling.Windows, cache_episodes) -> dict | None:
    """VPT's pretrained head on ``val``'s targets, from the cache's zero-shot arrays (None without them)."""
    by_name = {e.name: e for e in cache_episodes}
    zs = [by_name[e.name] for e in val.episodes]
    if not all(getattr(e, "zs_button_logp", None) is not None for e in zs):
        return None
    pos = val.start + val.window - 1  # the target step of every window

    def per_window(key):
        first = np.asarray(getattr(zs[0], key))
        out = np.empty((len(val), *first.shape[1:]), np.float64)
        for i, e in enumerate(zs):
            rows = np.flatnonzero(val.episode == i)
            out[rows] = np.asarray(getattr(e, key))[pos[rows]]
        return out

    ce_b, ce_c = -per_window("zs_button_logp"), -per_window("zs_camera_logp") * CAMERA_ON_TABLE[val.target_button]
    marg = per_window("zs_marginals")
    return score(val, ce_b, ce_c, marg)


def evaluate(train: sampling.Windows, val: sampling.Windows, cache_episodes=()) -> dict:
    """``{"prior", "copy"[, "vpt_zero_shot"]}``: every baseline on ``val`` (fitted on ``train``)."""
    out = {"prior": prior(train, val), "copy": copy(train, val)}
    zs = vpt_zero_shot(val, cache_episodes)
    if zs is not None:
        out["vpt_zero_shot"] = zs
    return out


__all__ = ["copy", "evaluate", "fit_stay", "prior", "score", "stay_logits", "vpt_zero_shot"]
