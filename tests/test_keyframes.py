"""jaxadapter.training.keyframes: the windows a history-only model predicts worst, and their loss weight."""


import jax
import numpy as np
import pytest
from test_training import CFG, make_standin

from jaxadapter import actions
from jaxadapter.data import sampling
from jaxadapter.training import adapters, keyframes
from jaxadapter.training import loop as training
from jaxadapter.training.config import AntiCopyConfig


def test_mark_takes_the_top_share():
    errors = np.array([0.1, 5.0, 3.0, 5.0, 0.2, 1.0, 4.0, 0.0, 2.0, 0.3])
    m = keyframes.mark(errors, 0.25)  # ceil(2.5) = 3 windows: 5.0, 5.0, 4.0
    assert m.tolist() == [False, True, False, True, False, False, True, False, False, False]
    assert keyframes.mark(errors, 0.1).sum() == 1


def test_keyframes_weigh_on_top_of_the_change_weight():
    cache = make_standin(n_episodes=3, length=40)
    windows = sampling.make_windows(cache.episodes, 6)
    marks = np.zeros(len(windows), bool)
    marks[::3] = True
    idx = np.arange(0, len(windows), 2)
    b, _ = training.make_batch(windows, idx, put=lambda x: x, keyframes=marks,
                               anti_copy=AntiCopyConfig(change_weight=2.0, keyframe_weight=5.0))
    chg = sampling.changed(windows.target_button, windows.target_camera, windows.prev_button, windows.prev_camera)[idx]
    assert chg.any() and marks[idx].any()
    np.testing.assert_array_equal(b["weight"], np.where(chg, 2.0, 1.0) * np.where(marks[idx], 5.0, 1.0))


def test_window_errors_average_to_the_evaluations_ce():
    cache = make_standin(n_episodes=5, length=40, seed=2)
    val = training.prepare_data(cache, CFG).val
    params = adapters.init(jax.random.PRNGKey(3), CFG.adapter)
    rng = np.random.default_rng(0)
    ratio = (rng.normal(size=actions.N_BUTTON_CLASSES).astype(np.float32),
             rng.normal(size=actions.N_CAMERA_CLASSES).astype(np.float32))
    errors = keyframes.errors_of(params, CFG.adapter, ratio, val, "history-only", batch=64)
    m = training.evaluate(params, CFG.adapter, val, ratio, eval_batch=64, ablation="history-only")
    assert errors.shape == (len(val),) and np.all(errors > 0)
    assert errors.mean() == pytest.approx(m["ce"], rel=1e-5)
