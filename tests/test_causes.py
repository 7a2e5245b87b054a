"""The causes of change steps (jaxadapter.training.causes): an instrumented replay that only reads."""

import hashlib

import numpy as np

from jaxadapter.backbones import truth
from jaxadapter.data import features as F
from jaxadapter.data import sampling, synthetic
from jaxadapter.data.extract import extract
from jaxadapter.training import adapters, causes, loop
from jaxadapter.training.config import DataConfig, TrainConfig

FRAMES = 80


def test_replay_is_the_recorded_episode():
    """The wrapped player decides as the recorder's: the same keys and buttons at every frame."""
    rec = causes.replay(synthetic.Simulation(0, 0), FRAMES)
    for d, (_, _, t) in zip(rec, synthetic.simulate_episode(0, 0, FRAMES, render=False)):
        want = set(t["keys"]) | {f"btn{b}" for b in t["mouse_buttons"]} | ({"wheel"} if t["wheel"] else set())
        assert d.held == want


def test_a_timer_expiry_is_tagged():
    """The player starts idle on a 5-25 frame timer; the frame it runs out, it explores: a timer expiry."""
    rec = causes.replay(synthetic.Simulation(0, 0), FRAMES)
    e = next(i for i, d in enumerate(rec) if d.pre["mode"] == "idle" and d.post["mode"] == "explore")
    assert rec[e].pre["timer"] == 1
    assert causes.cause_of(rec, e, e + 1, True) == "mode timer expiry"
    assert causes.FAMILY["mode timer expiry"] == causes.COUNTER


def test_tag_reads_a_folder_without_changing_it(tmp_path):
    data = tmp_path / "data"
    synthetic.write_dataset(data, 2, FRAMES, 0, progress=False)
    before = _hashes(data)
    bb = truth.save_folder(tmp_path / "truth")
    extract(bb, data, tmp_path / "cache" / "truth", log=lambda *a: None, progress=False)
    cache = F.open_cache(tmp_path / "cache" / "truth")
    cfg = TrainConfig(adapters.TransformerAdapterConfig(feature_dim=int(cache.feature_dim), window=4),
                      data=DataConfig(val_fraction=0.5))
    val = loop.prepare_data(cache, cfg).val
    tags, why = causes.tag(cache, val, data)
    assert why is None
    chg = sampling.changed(val.target_button, val.target_camera, val.prev_button, val.prev_camera)
    assert chg.any() and (tags[chg] != "").all() and (tags[~chg] == "").all()
    assert _hashes(data) == before  # the recordings and synthetic.json, byte for byte
    rows = causes.table(tags, {"hist": np.ones(len(val)), "floor": np.zeros(len(val))}, reference="floor")
    assert rows[-1]["n"] == chg.sum()
    assert abs(sum(r["gap_share"] for r in rows if "all" not in (r["family"], r["cause"])) - 1) < 1e-9


def _hashes(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.iterdir() if p.is_file()}
