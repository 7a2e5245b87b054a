"""jaxadapter.recipe: VPT's recipe in the synthetic world. The two adapter folders share their validation episodes
with the true labels; at a tiny size the adapter trained on the IDM's sampled labels lands within 10% of the one trained
on the true labels, on the same validation."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from jaxadapter import recipe
from jaxadapter.data import contractor as C
from jaxadapter.data import sampling
from jaxadapter.data.synthetic import write_dataset
from jaxadapter.errors import TrainError
from jaxadapter.training import idm as T
from jaxadapter.training import pretrain_vpt


def test_adapter_folders_validate_on_the_true_labels(tmp_path):
    held = write_dataset(tmp_path / "world", episodes=5, frames=20, seed=3, progress=False)
    labelled = tmp_path / "labelled"
    labelled.mkdir()
    for ep in held:  # stand-in IDM labels: files of our own beside the true ones
        (_, jsonl), = ep.segments
        (labelled / jsonl.name).write_text("ours\n")
        (labelled / jsonl.with_suffix(C.LABELS_SUFFIX).name).write_text("{}")
    truth, idm, val = recipe.adapter_folders(tmp_path, held, labelled, 0.4, seed=1)
    names = [ep.name for ep in held]
    assert val == sampling.split_episodes(names, 0.4, 1)[1] and len(val) == 2
    for folder in (truth, idm):  # the loop's split of either folder is the same: the names are the same
        found, problems = C.find_episodes(folder, T.ALL_FRAMES)
        assert problems == [] and sorted(e.name for e in found) == sorted(names)
    for ep in held:
        (mp4, jsonl), = ep.segments
        assert os.path.realpath(truth / jsonl.name) == os.path.realpath(jsonl)
        want = jsonl if ep.name in val else labelled / jsonl.name
        assert os.path.realpath(idm / jsonl.name) == os.path.realpath(want)
        assert (idm / jsonl.with_suffix(C.LABELS_SUFFIX).name).exists() == (ep.name not in val)
        assert os.path.realpath(idm / mp4.name) == os.path.realpath(mp4)


def test_tower_folders_hold_the_training_episodes_only(tmp_path):
    """The towers pretrain on the held-out episodes that validate no adapter: the true actions in one folder, the
    IDM's labels (and their sidecar) in the other."""
    held = write_dataset(tmp_path / "world", episodes=4, frames=20, seed=5, progress=False)
    labelled = tmp_path / "labelled"
    labelled.mkdir()
    for ep in held:
        (_, jsonl), = ep.segments
        (labelled / jsonl.name).write_text("ours\n")
        (labelled / jsonl.with_suffix(C.LABELS_SUFFIX).name).write_text("{}")
    val = [held[1].name]
    truth, idm = recipe.tower_folders(tmp_path, held, labelled, val, tag="-x")
    assert idm.name == "tower-data-idm-x"
    for folder in (truth, idm):
        found, problems = C.find_episodes(folder, T.ALL_FRAMES)
        assert problems == [] and sorted(e.name for e in found) == sorted(ep.name for ep in held if ep.name not in val)
    for ep in held[2:]:
        (mp4, jsonl), = ep.segments
        assert os.path.realpath(truth / jsonl.name) == os.path.realpath(jsonl)
        assert os.path.realpath(idm / jsonl.name) == os.path.realpath(labelled / jsonl.name)
        assert (idm / jsonl.with_suffix(C.LABELS_SUFFIX).name).exists() and not (truth / jsonl.with_suffix(
            C.LABELS_SUFFIX).name).exists()


def test_bad_sizes_are_refused():
    with pytest.raises(TrainError, match="held-out"):
        recipe.RecipeConfig(held_out=1)


# The tiny run: 32x32 frames, windows of 8, 6 x 160 labelled frames, 3 IDM epochs (174 steps); measured numbers in
# the asserts' comments (tiny_config centred, 64-channel 3-D conv, temperature 1; 77 s on the 2-core Xeon beside other
# work). With the earlier IDM (/255, 16 channels, temperature 4) its argmax labelled the held-out training episodes null
# everywhere (the adapter then had no training step at all); its draws (hold 4) carry the actions in the proportions it
# believes in.
TINY = recipe.RecipeConfig(train=6, held_out=4, frames=160, idm_img=32, adapter_epochs=2, adapter_window=8,
                           val_fraction=0.25, labels="sample", hold=4.0,
                           idm=T.IDMTrainConfig(window=8, stride=4, batch=4, epochs=3, lr=3e-3, val_fraction=0.0),
                           tower=pretrain_vpt.tiny_config(), tower_epochs=2, tower_lanes=2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("recipe")
    return out, recipe.run(out, TINY, log=lambda s: None)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("JAXADAPTER_RECIPE_TEST"), reason="the tiny recipe takes about 190 s of CPU "
                    "(an IDM's gradient compiles slowly on XLA:CPU); set JAXADAPTER_RECIPE_TEST=1 to run it")
def test_tiny_recipe(tiny):
    out, r = tiny
    assert json.loads((out / f"recipe{TINY.tag}.json").read_text())["val_ce_gap"] == pytest.approx(r["val_ce_gap"])
    idm, null = r["idm"], r["all_null"]
    assert idm["frames"] == null["frames"] == TINY.held_out * TINY.frames
    # draws are scored as labels: at or below the all-null labelling per head (measured buttons 0.9635 against 0.9581,
    # camera 0.5813 against 0.7625), by design: a draw is not the IDM's best guess, it is a sample of its belief
    assert 0.5 < idm["camera"] < null["camera"] and idm["buttons"] > 0.9
    truth, ours = r["adapter"]["true_labels"], r["adapter"]["idm_labels"]
    assert np.isfinite(truth["val_ce"]) and np.isfinite(ours["val_ce"])
    assert r["val_ce_gap"] == pytest.approx(ours["val_ce"] / truth["val_ce"] - 1)
    # on the same true-labelled validation windows: the true-labelled run beats the class prior (measured 3.4808
    # against 3.9192); the run on the IDM's draws is within the 10% goal (3.1266: 10.2% below; 3.5229, 1.2% above,
    # with the earlier IDM; on its argmax labels this size had no training step, the default size 12.747 against 1.766)
    assert truth["val_ce"] < r["baselines"]["prior"]["val_ce"] - 0.2
    assert r["val_ce_gap"] < 0.10
    # stage 4: the tiny VPT-shaped tower pretrained on the IDM's draws and on the true labels, an adapter on each
    # (and on the random tower), all validated on the same true-labelled windows as above
    towers = r["towers"]["runs"]
    assert set(towers) == {"true_labels", "idm_labels", "random"} and towers["random"]["pretraining"] is None
    for label in ("true_labels", "idm_labels"):
        assert np.isfinite(towers[label]["pretraining"]["nll_buttons"])
    ce = {k: v["adapter"]["val_ce"] for k, v in towers.items()}
    assert r["towers"]["val_ce_gap"] == pytest.approx(ce["idm_labels"] / ce["true_labels"] - 1)
    # measured: 3.4737 against 3.4752 (0.04% below; the random tower 3.4710: at this size no tower adds anything)
    assert r["towers"]["val_ce_gap"] < 0.10
