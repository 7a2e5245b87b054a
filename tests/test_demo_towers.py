"""jaxadapter.training.demo_towers: the demo's two towers pretrained on a world of another seed, each a folder
load_backbone reads, said in one line each with the pretraining's held-out numbers, made once (a second call
trains nothing and leaves the folders as they were; a tower of other settings is pretrained again)."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest

from jaxadapter import probe
from jaxadapter.backbones import load_backbone, siglip
from jaxadapter.training import demo_towers as D
from jaxadapter.training import pretrain_vpt
from jaxadapter.utils import flatten

# Towers smaller than the demo's, for the test's time: the tiny VPT with one CNN stack, a SigLIP tower of one 64-wide
# layer over 32x32 frames (2x2 patches) on every 2nd frame (its 48 held-out pairs are one batch of the embedding: one
# compile less; measured held-out loss 9.90 -> 4.06, floor 3.74), and 4 VPT epochs (its steps cost little beside its
# compilation): what is checked is the demo's path, not the towers' size.
PLAN = D.DemoPretraining(seed=3, episodes=3, frames=96, vpt_epochs=4, vpt_lanes=2, siglip_epochs=2, siglip_stride=2,
                         vpt_config=dataclasses.replace(pretrain_vpt.tiny_config(), impala_chans=(16,)),
                         siglip_config=siglip.SiglipVisionConfig(hidden_size=64, intermediate_size=128, num_hidden_layers=1,
                                                                 num_attention_heads=2, image_size=32, patch_size=16))


# This module's programs compiled without most of XLA's optimisation (jax_disable_most_optimizations): each is
# compiled once and then runs for milliseconds (the VPT train step: 13 ms optimised, 40 ms not), and compiling
# was most of the file's CPU time (34 of 47 s measured optimised: 11-13 s the VPT train step, 11 s the SigLIP
# one; about half of that not). What is computed is the same: both towers' held-out numbers agree with an
# optimised build's to 1e-7. The caches are cleared on the way in and out: every program here is compiled so
# (whatever ran before in this process), and none compiled so is reused after it.
pytestmark = pytest.mark.usefixtures("unoptimised_xla")  # conftest.py


@pytest.fixture(scope="module")
def towers(tmp_path_factory):
    root = tmp_path_factory.mktemp("towers")
    lines = []
    folders = D.pretrain_towers(root / "data", root / "weights", PLAN, progress=False, log=lines.append)
    return root, folders, lines


def test_both_towers_load_and_say_what_they_learned(towers):
    root, (vpt_dir, siglip_dir), lines = towers
    assert (vpt_dir.name, siglip_dir.name) == (D.VPT_NAME, D.SIGLIP_NAME)
    assert load_backbone(vpt_dir).kind == "vpt"
    bb = load_backbone(siglip_dir)
    assert bb.kind.startswith("siglip") and bb.text is not None  # the text tower travels with it
    assert len(lines) == 2 and "world 3" in lines[0] and "world 3" in lines[1]
    # the VPT line's held-out button NLL falls (its numbers are the metrics file's first and last epoch)
    first, last = D._records(vpt_dir)[0]["val"], D._records(vpt_dir)[-1]["val"]
    assert last["nll_buttons"] < first["nll_buttons"] - 0.5  # measured: 8.80 -> 6.86 (world 3), 8.57 -> 7.71 (world 4)
    assert f"{first['nll_buttons']:.2f} -> {last['nll_buttons']:.2f}" in lines[0]
    s_first, s_last = D._records(siglip_dir)[0], D._records(siglip_dir)[-1]
    assert s_last["val_loss"] < s_first["val_loss"]
    assert f"{s_first['val_loss']:.2f} -> {s_last['val_loss']:.2f}" in lines[1]


def test_a_second_call_trains_nothing(towers):
    root, folders, _ = towers
    before = {p: p.stat().st_mtime_ns for f in folders for p in f.rglob("*") if p.is_file()}
    lines = []
    assert D.pretrain_towers(root / "data", root / "weights", PLAN, progress=False, log=lines.append) == folders
    assert {p: p.stat().st_mtime_ns for f in folders for p in f.rglob("*") if p.is_file()} == before
    assert len(lines) == 2 and " s:" not in lines[0]  # no time: nothing was trained



def test_the_pretrained_siglip_towers_random_control_is_its_vision_tower_with_other_weights(towers):
    _, (_, siglip_dir), _ = towers
    twin = load_backbone(probe.random_twin(siglip_dir))  # the probes' control (the text tower is no part of it)
    bb = load_backbone(siglip_dir)
    assert twin.kind == bb.kind and twin.config == bb.config and twin.text is None
    assert not np.allclose(flatten(twin.params)["embeddings/patch_embedding/weight"],
                           flatten(bb.params)["embeddings/patch_embedding/weight"])


def test_a_tower_of_other_settings_is_pretrained_again(towers, tmp_path):
    """A tower's recorded settings decide: the same plan is done, another plan's tower (an older version's) is
    claimed as stale, which pretrain_towers answers with a run from the start (overwrite)."""
    root, (vpt_dir, siglip_dir), _ = towers
    other = dataclasses.replace(PLAN, vpt_epochs=1)  # the SigLIP tower's settings are the same: it is kept
    assert D._done(vpt_dir, D._part(PLAN, "vpt")) and not D._done(vpt_dir, D._part(other, "vpt"))
    assert D._done(siglip_dir, D._part(other, "siglip"))
    copy = tmp_path / D.VPT_NAME
    shutil.copytree(vpt_dir, copy)
    lines = []
    assert D._claim(copy, D._part(other, "vpt"), lines.append) is True and "pretraining it again" in lines[0]
    assert D._recorded_plan(copy) == D._part(other, "vpt")
    assert D._claim(copy, D._part(other, "vpt"), lines.append) is False  # the same plan again: resumed, not restarted
