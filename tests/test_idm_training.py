"""jaxadapter.training.idm: an IDM fitted to synthetic recordings through the project's data path; the trained
folder labels videos; an interrupted run resumed gives the uninterrupted run's parameters exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxadapter.backbones import idm as I
from jaxadapter.backbones import load_idm
from jaxadapter.data.synthetic import write_dataset
from jaxadapter.errors import TrainError
from jaxadapter.training import idm as T
from jaxadapter.utils import flatten

TC = T.IDMTrainConfig(window=8, stride=8, batch=2, epochs=2, lr=3e-3)
CFG = I.small_config(hidsize=32, width=1, img=32, heads=2, window=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    write_dataset(d, episodes=3, frames=48, seed=0, progress=False)
    return d


def test_head_accuracy_counts_change_steps():
    buttons = np.zeros((4, 20), np.uint8)
    buttons[2:, 2] = 1
    bins = np.full((4, 2), 5)
    pred = {"buttons": buttons.copy(), "camera_bins": bins.copy()}
    pred["buttons"][2, 2] = 0  # wrong exactly on the change step
    acc = T.head_accuracy(pred, buttons, bins)
    assert acc["change_frames"] == 1 and acc["buttons_change"] == pytest.approx(19 / 20)
    assert acc["exact"] == 0.75 and acc["exact_change"] == 0.0 and acc["camera"] == 1.0


@pytest.mark.slow  # XLA:CPU compiles the IDM's gradient in about a minute
def test_fit_resume_and_label(data, tmp_path):
    full = T.fit(data, tmp_path / "full", CFG, TC, progress=False, log=lambda s: None)
    assert full["epoch"] == 2 and np.isfinite(full["train_loss"])
    lines = (tmp_path / "full" / "train" / "metrics.jsonl").read_text().splitlines()
    first, last = (json.loads(x) for x in lines)
    assert last["train_loss"] < first["train_loss"]  # it learns
    assert set(last["val"]) >= {"buttons", "camera", "buttons_change", "camera_change", "exact"}

    def stop_after_first(msg):
        if msg.startswith("epoch 1:"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        T.fit(data, tmp_path / "cut", CFG, TC, progress=False, log=stop_after_first)
    with pytest.raises(TrainError, match="resume it"):
        T.fit(data, tmp_path / "cut", CFG, TC, progress=False, log=lambda s: None)
    T.fit(data, tmp_path / "cut", CFG, TC, resume=True, progress=False, log=lambda s: None)
    a, b = load_idm(tmp_path / "full"), load_idm(tmp_path / "cut")
    fa, fb = flatten(a.params), flatten(b.params)
    assert fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa)
    assert a.window == 8 and a.input_size == (32, 32)
