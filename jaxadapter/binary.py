"""The binary view of VPT's actions on the device (jax): what a distribution over the 8641 button and 121
camera classes says of each of the 42 binary entries (20 buttons, 11 pitch and 11 yaw bins), a label's own
binary vector, and the classes back from such a vector.

:mod:`jaxadapter.actions` holds the action space itself in plain numpy (and imports no jax, so that the
recording reader and the synthetic world start without it); the losses and the adapters use this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .actions import (
    _GROUP_STRIDES,
    BUTTON_CLASS_TABLE,
    BUTTON_GROUPS,
    BUTTON_INDEX,
    CAMERA_CLASS_TABLE,
    CAMERA_NULL_BIN,
    CAMERA_NULL_CLASS,
    CAMERA_ON_TABLE,
    INVENTORY_CLASS,
    N_BUTTONS,
    N_CAMERA_BINS,
)

# float32 views of the action tables, built once.
_BUTTONS_CB = np.asarray(BUTTON_CLASS_TABLE, np.float32)  # [8641, 20]
_CAMERA_ON_C = np.asarray(CAMERA_ON_TABLE, np.float32)  # [8641]
_EYE = np.eye(N_CAMERA_BINS, dtype=np.float32)
_PITCH_CK = _EYE[CAMERA_CLASS_TABLE[:, 0]]  # [121, 11]: camera class -> one-hot pitch bin
_YAW_CK = _EYE[CAMERA_CLASS_TABLE[:, 1]]  # [121, 11]
_NULL_K = _EYE[CAMERA_NULL_BIN]  # [11]


def binary_marginals(button_logp, camera_logp) -> jax.Array:
    """Marginal probability of every binary-vector entry: ``[N, 8641], [N, 121] -> [N, 42]``.

    Inputs are log-probabilities (logits are fine too: they are normalised here). Buttons:
    ``p_button @ BUTTON_CLASS_TABLE``; each camera axis: ``P(on) * marginal of the camera class over that
    axis's bins + P(off) * one-hot(null bin 5)``, with ``P(on) = p_button @ CAMERA_ON_TABLE``.
    """
    p_b = jnp.exp(jax.nn.log_softmax(jnp.asarray(button_logp, jnp.float32), axis=-1))
    p_c = jnp.exp(jax.nn.log_softmax(jnp.asarray(camera_logp, jnp.float32), axis=-1))
    buttons = p_b @ _BUTTONS_CB
    on = (p_b @ _CAMERA_ON_C)[..., None]
    pitch = on * (p_c @ _PITCH_CK) + (1.0 - on) * _NULL_K
    yaw = on * (p_c @ _YAW_CK) + (1.0 - on) * _NULL_K
    return jnp.concatenate([buttons, pitch, yaw], axis=-1)


def binary_marginals_numpy(button_logp, camera_logp) -> np.ndarray:
    """:func:`binary_marginals` in float64 numpy, for small host-side computations (no compilation)."""
    lb = np.asarray(button_logp, np.float64)
    lc = np.asarray(camera_logp, np.float64)
    p_b = np.exp(lb - lb.max(-1, keepdims=True))
    p_b /= p_b.sum(-1, keepdims=True)
    p_c = np.exp(lc - lc.max(-1, keepdims=True))
    p_c /= p_c.sum(-1, keepdims=True)
    on = (p_b @ _CAMERA_ON_C.astype(np.float64))[..., None]
    pitch = on * (p_c @ _PITCH_CK) + (1.0 - on) * _NULL_K
    yaw = on * (p_c @ _YAW_CK) + (1.0 - on) * _NULL_K
    return np.concatenate([p_b @ _BUTTONS_CB.astype(np.float64), pitch, yaw], axis=-1)


def target_binary(button_class, camera_class) -> jax.Array:
    """The binary vector ``[N, 42]`` of a label after the hierarchical round trip (jit-safe).

    Equals ``actions.binary_vector(*actions.classes_to_factored(button_class, camera_class))``.
    """
    bc = jnp.asarray(button_class)
    cc = jnp.asarray(camera_class)
    on = jnp.asarray(_CAMERA_ON_C)[bc][..., None]
    pitch = on * jnp.asarray(_PITCH_CK)[cc] + (1.0 - on) * _NULL_K
    yaw = on * jnp.asarray(_YAW_CK)[cc] + (1.0 - on) * _NULL_K
    return jnp.concatenate([jnp.asarray(_BUTTONS_CB)[bc], pitch, yaw], axis=-1)


# button -> its option number within its group (0: not in that group), for the 8 groups before the camera
_CHOICE_BG = np.zeros((N_BUTTONS, len(BUTTON_GROUPS) - 1), np.float32)
for _g, (_, _opts) in enumerate(BUTTON_GROUPS[:-1]):
    for _k, _opt in enumerate(_opts[1:], start=1):
        _CHOICE_BG[BUTTON_INDEX[_opt], _g] = _k


def binary_to_classes(binary) -> tuple[jax.Array, jax.Array]:
    """The classes of round-trip binary vectors (jit-safe): ``[..., 42] -> (button_class, camera_class)``
    int32 ``[...]``, the inverse of ``binary_vector(*classes_to_factored(b, c))`` for every valid pair
    (such a vector holds at most one option per group, so each group's choice is a dot product)."""
    x = jnp.asarray(binary, jnp.float32)
    pitch = jnp.argmax(x[..., N_BUTTONS : N_BUTTONS + N_CAMERA_BINS], axis=-1)
    yaw = jnp.argmax(x[..., N_BUTTONS + N_CAMERA_BINS :], axis=-1)
    on = ~((pitch == CAMERA_NULL_BIN) & (yaw == CAMERA_NULL_BIN))
    choices = x[..., :N_BUTTONS] @ _CHOICE_BG  # [..., 8], small exact integers
    button = jnp.round(choices @ _GROUP_STRIDES[:-1].astype(np.float32)).astype(jnp.int32) + on.astype(jnp.int32)
    inventory = x[..., BUTTON_INDEX["inventory"]] > 0.5
    button = jnp.where(inventory, INVENTORY_CLASS, button)
    camera = jnp.where(inventory, CAMERA_NULL_CLASS, pitch * N_CAMERA_BINS + yaw).astype(jnp.int32)
    return button, camera


def camera_on(button_class) -> jax.Array:
    """1.0 where the button class's camera meta-action is on, else 0.0: ``[N] -> [N]``."""
    return jnp.asarray(_CAMERA_ON_C)[jnp.asarray(button_class)]


__all__ = ["binary_marginals", "binary_marginals_numpy", "binary_to_classes", "camera_on", "target_binary"]
