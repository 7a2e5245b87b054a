"""Linear probes (jaxadapter/probe.py): a known-answer cache, shuffled labels, the pixels control."""

import numpy as np
import pytest

from jaxadapter import probe
from jaxadapter.backbones import pixels
from jaxadapter.data import features as F
from jaxadapter.data import sampling

D, EPISODES, ROWS = 24, 5, 240


def _cache(path, rng, shuffle: bool):
    """A cache whose features say the answer: dims 0-8 the hotbar slot one-hot, dim 9 the GUI open, dims 10-23
    noise. With ``shuffle`` the stored labels are drawn afresh, independent of the features."""
    header = {"format": F.FORMAT, "identity": "known-answer", "kind": "known", "feature_dim": D, "input_size": [1, 1],
              "dtype": "float32", "precision": "fp32", "preprocessing": {}, "reader_options": {}, "data_dir": "",
              "backbone_path": ""}
    w = F.CacheWriter(path, header, sources=[f"ep{i}" for i in range(EPISODES)])
    for i in range(EPISODES):
        hotbar = rng.choice(9, ROWS, p=[0.4] + [0.6 / 8] * 8)
        gui = (rng.random(ROWS) < 0.3).astype(bool)
        x = rng.normal(0, 1, (ROWS, D)).astype(np.float32)
        x[:, :9] = np.eye(9)[hotbar]
        x[:, 9] = gui
        if shuffle:
            hotbar, gui = rng.choice(9, ROWS, p=[0.4] + [0.6 / 8] * 8), rng.random(ROWS) < 0.3
        ep = w.begin(f"ep{i}")
        for key, a in (("features", x), ("hotbar", hotbar.astype(np.int64)), ("gui_open", gui),
                       ("frame", np.arange(ROWS))):
            ep.save(key, a)
        ep.commit({"length": ROWS})
    w.rebuild_manifest()
    return F.open_cache(path)


def test_a_field_the_features_encode_is_read_exactly(tmp_path, rng):
    out = probe.probe_cache(_cache(tmp_path / "c", rng, shuffle=False))
    assert set(out["fields"]) == {"gui", "hotbar"}  # no .jsonl (pitch) and no simulation (truth) behind it
    _, val = sampling.split_episodes([f"ep{i}" for i in range(EPISODES)], 0.2, 0)
    assert out["fields"]["gui"]["rows_val"] == len(val) * ROWS and out["train_rows"] == (EPISODES - len(val)) * ROWS
    for f in ("gui", "hotbar"):
        assert out["fields"][f]["accuracy"] == 1.0 and out["fields"][f]["balanced"] == 1.0
        assert out["fields"][f]["majority_accuracy"] < 0.8


def test_shuffled_labels_stay_near_the_majority_class(tmp_path, rng):
    out = probe.probe_cache(_cache(tmp_path / "c", rng, shuffle=True))
    for f, chance in (("gui", 0.5), ("hotbar", 1 / 9)):
        s = out["fields"][f]
        assert abs(s["accuracy"] - s["majority_accuracy"]) < 0.06, (f, s)
        assert abs(s["balanced"] - chance) < 0.06, (f, s)
    assert "gui" in probe.line({"name": "known", "fields": out["fields"]})


def test_pixels_backbone_averages_cells(tmp_path):
    bb = pixels.PixelsBackbone({"grid": [2, 3]})
    assert bb.feature_dim == 18 and bb.input_size == (8, 24)
    frames = np.zeros((1, 8, 24, 3), np.uint8)
    frames[0, 4:, 16:, 0] = 255  # the bottom-right cell, red
    frames[0, :4, :8, 2] = np.arange(8, dtype=np.uint8) * 10  # the top-left cell, a ramp of blue: mean 35
    f = bb.encode(frames).reshape(2, 3, 3)
    assert f[1, 2, 0] == 1.0 and f[0, 0, 2] == pytest.approx(35 / 255) and np.count_nonzero(f) == 2
    assert probe.pixels_folder(tmp_path, 192).name == "pixels-8x8"
