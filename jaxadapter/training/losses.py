"""Losses and metrics of the hierarchical action, the way the seed abstract measures its adapters.

* **CE over integer classes** (:func:`cross_entropy`): button-class CE plus camera-class CE, the camera
  term counted only where the *target's* camera meta-action is on (``CAMERA_ON_TABLE[target_button]``),
  as VPT's hierarchical head scores an action: ``log p(a) = log p(button) + on * log p(camera)``. Per
  sample that is the negative log-likelihood of the whole action, so ``ce = ce_buttons + ce_camera``
  where both are averaged over *all* samples (the camera term is 0 where the meta-action is off);
  ``ce_camera_on`` is the camera CE averaged over the camera-on samples only, for reading.
* **MAE over binary vectors** (:func:`mae`): the predicted vector is the marginal probability of each of
  the 20 buttons and of each pitch / yaw bin under the predicted distributions
  (:func:`jaxadapter.binary.binary_marginals`); the truth is the binary vector of the label after the hierarchical round
  trip (``actions.binary_vector(*actions.classes_to_factored(b, c))``); the mean absolute difference over
  the 42 dimensions and the samples.
* **Accuracy** per head: argmax button class == target; argmax camera class == target over camera-on
  targets only (elsewhere the camera head is not used).

* **Change steps**: given the classes of the previous action a_{T-1}, every metric is also taken over the
  windows whose target differs from it (``*_change``): ``acc_buttons_change`` over the targets whose
  button class changed, ``acc_camera_change`` over the camera-on targets whose camera class changed,
  ``ce_change`` and ``mae_change`` over the targets where either changed. At 20 Hz most actions repeat the
  last one, so "repeat a_{T-1}" scores high over all windows and exactly 0 in accuracy here: these are the
  numbers that say whether a model predicts what the player *decides*.

Every function works on batches and takes an optional per-sample ``weight [N]`` (0 for padding rows).
For accumulation over many batches, :func:`metric_sums` returns sums and :func:`metrics_from_sums`
divides them at the end. Everything is jax.numpy and jit-safe; numpy arrays are accepted.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..binary import binary_marginals, camera_on, target_binary

SUM_KEYS = ("n", "n_on", "ce_buttons", "ce_camera", "mae", "correct_buttons", "correct_camera")
CHANGE_SUM_KEYS = ("n_change", "ce_change", "mae_change", "n_change_buttons", "correct_buttons_change",
                   "n_change_camera", "correct_camera_change")


def _pick(logp_nc, target_n):
    return jnp.take_along_axis(logp_nc, jnp.asarray(target_n)[:, None].astype(jnp.int32), axis=1)[:, 0]


def metric_sums(button_logits, camera_logits, button_class, camera_class, weight=None, prev_button=None,
                prev_camera=None, with_rows: bool = False):
    """Weighted sums of every metric over a batch (add them up over batches, then :func:`metrics_from_sums`).

    ``button_logits [N, 8641]``, ``camera_logits [N, 121]``, targets ``[N]`` int, ``weight [N]`` (default 1).
    Keys: :data:`SUM_KEYS`; ``n`` = sum of weights, ``n_on`` = sum of weights of camera-on targets. With the
    previous action's classes ``prev_button``, ``prev_camera [N]`` also :data:`CHANGE_SUM_KEYS`, the same
    sums over the change steps (module docstring).

    ``with_rows``: returns ``(sums, rows)``, ``rows`` the unweighted per-sample terms of those sums, float32
    ``[N]``: ``ce`` (button CE + camera CE where on, what ``ce`` averages), ``mae`` and, with the previous
    action, ``change`` (1 on a change step): ``sum(w * rows["ce"]) / n`` is ``ce``, ``sum(w * change * ce) /
    sum(w * change)`` is ``ce_change`` (:mod:`jaxadapter.training.bootstrap` resamples them).
    """
    logp_b = jax.nn.log_softmax(jnp.asarray(button_logits, jnp.float32), axis=-1)
    logp_c = jax.nn.log_softmax(jnp.asarray(camera_logits, jnp.float32), axis=-1)
    w = jnp.ones(logp_b.shape[0], jnp.float32) if weight is None else jnp.asarray(weight, jnp.float32)
    on = camera_on(button_class)
    ce_b = -_pick(logp_b, button_class)
    ce_c = -_pick(logp_c, camera_class) * on
    pred = binary_marginals(logp_b, logp_c)
    truth = target_binary(button_class, camera_class)
    abs_err = jnp.mean(jnp.abs(pred - truth), axis=-1)
    hit_b = (jnp.argmax(logp_b, axis=-1) == jnp.asarray(button_class)).astype(jnp.float32)
    hit_c = (jnp.argmax(logp_c, axis=-1) == jnp.asarray(camera_class)).astype(jnp.float32) * on
    sums = {
        "n": jnp.sum(w),
        "n_on": jnp.sum(w * on),
        "ce_buttons": jnp.sum(w * ce_b),
        "ce_camera": jnp.sum(w * ce_c),
        "mae": jnp.sum(w * abs_err),
        "correct_buttons": jnp.sum(w * hit_b),
        "correct_camera": jnp.sum(w * hit_c),
    }
    rows = {"ce": ce_b + ce_c, "mae": abs_err}
    if prev_button is None:
        return (sums, rows) if with_rows else sums
    chg_b = (jnp.asarray(button_class) != jnp.asarray(prev_button)).astype(jnp.float32)
    chg_cls = (jnp.asarray(camera_class) != jnp.asarray(prev_camera)).astype(jnp.float32)
    chg = jnp.maximum(chg_b, chg_cls)
    sums = {
        **sums,
        "n_change": jnp.sum(w * chg),
        "ce_change": jnp.sum(w * chg * (ce_b + ce_c)),
        "mae_change": jnp.sum(w * chg * abs_err),
        "n_change_buttons": jnp.sum(w * chg_b),
        "correct_buttons_change": jnp.sum(w * chg_b * hit_b),
        "n_change_camera": jnp.sum(w * chg_cls * on),
        "correct_camera_change": jnp.sum(w * chg_cls * hit_c),
    }
    return (sums, {**rows, "change": chg}) if with_rows else sums


def metrics_from_sums(sums: dict) -> dict:
    """Sums (possibly accumulated over batches) -> means as Python floats.

    ``ce``, ``ce_buttons``, ``ce_camera`` (these two add up to ``ce``), ``ce_camera_on``, ``mae``,
    ``acc_buttons``, ``acc_camera`` (over camera-on targets; NaN when there are none), ``n``, ``n_on``; and
    where the sums have them, ``ce_change``, ``mae_change``, ``acc_buttons_change``, ``acc_camera_change``
    (NaN over no such step) and ``n_change``.
    """
    s = {k: float(np.asarray(v, np.float64)) for k, v in sums.items()}
    n, n_on = s["n"], s["n_on"]
    if n <= 0:
        raise ValueError("metrics over zero samples")
    nan = float("nan")

    def mean(key, count):
        return s[key] / s[count] if s[count] > 0 else nan

    change = {}
    if "n_change" in s:
        change = {
            "ce_change": mean("ce_change", "n_change"),
            "mae_change": mean("mae_change", "n_change"),
            "acc_buttons_change": mean("correct_buttons_change", "n_change_buttons"),
            "acc_camera_change": mean("correct_camera_change", "n_change_camera"),
            "n_change": s["n_change"],
        }
    return {
        "ce": (s["ce_buttons"] + s["ce_camera"]) / n,
        "ce_buttons": s["ce_buttons"] / n,
        "ce_camera": s["ce_camera"] / n,
        "ce_camera_on": s["ce_camera"] / n_on if n_on > 0 else nan,
        "mae": s["mae"] / n,
        "acc_buttons": s["correct_buttons"] / n,
        "acc_camera": s["correct_camera"] / n_on if n_on > 0 else nan,
        "n": n,
        "n_on": n_on,
        **change,
    }


def cross_entropy(button_logits, camera_logits, button_class, camera_class, weight=None) -> dict:
    """``{"ce", "ce_buttons", "ce_camera"}`` as scalar arrays (weighted means over the batch; jit-safe)."""
    s = metric_sums(button_logits, camera_logits, button_class, camera_class, weight)
    ce_b, ce_c = s["ce_buttons"] / s["n"], s["ce_camera"] / s["n"]
    return {"ce": ce_b + ce_c, "ce_buttons": ce_b, "ce_camera": ce_c}


def training_loss(button_logits, camera_logits, button_class, camera_class, weight=None) -> jax.Array:
    """Mean hierarchical CE (button CE + camera CE where on) over the batch: the training objective; with
    ``weight [N]``, the weighted mean ``sum(w * ce) / sum(w)`` (change steps weighted up, see
    :func:`jaxadapter.training.loop.make_batch`)."""
    logp_b = jax.nn.log_softmax(button_logits.astype(jnp.float32), axis=-1)
    logp_c = jax.nn.log_softmax(camera_logits.astype(jnp.float32), axis=-1)
    ce = -_pick(logp_b, button_class) - _pick(logp_c, camera_class) * camera_on(button_class)
    if weight is None:
        return jnp.mean(ce)
    w = jnp.asarray(weight, jnp.float32)
    return jnp.sum(w * ce) / jnp.sum(w)


def mae(button_logits, camera_logits, button_class, camera_class, weight=None) -> jax.Array:
    """Mean absolute difference between :func:`binary_marginals` and :func:`target_binary` (weighted)."""
    s = metric_sums(button_logits, camera_logits, button_class, camera_class, weight)
    return s["mae"] / s["n"]


def accuracy(button_logits, camera_logits, button_class, camera_class, weight=None) -> dict:
    """``{"acc_buttons", "acc_camera"}``; the camera accuracy counts camera-on targets only (NaN if none)."""
    s = metric_sums(button_logits, camera_logits, button_class, camera_class, weight)
    return {"acc_buttons": s["correct_buttons"] / s["n"], "acc_camera": s["correct_camera"] / s["n_on"]}


__all__ = [
    "CHANGE_SUM_KEYS",
    "SUM_KEYS",
    "accuracy",
    "binary_marginals",
    "camera_on",
    "cross_entropy",
    "mae",
    "metric_sums",
    "metrics_from_sums",
    "target_binary",
    "training_loss",
]
