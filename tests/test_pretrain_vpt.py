"""jaxadapter.training.pretrain_vpt and ``python -m jaxadapter.pretrain vpt``: behaviour cloning of a tiny VPT tower
on synthetic recordings lowers its validation NLL; the lanes' chunked, state-carrying pass scores every frame as the
tower's own causal run of its episode does; an interrupted run resumed ends with the uninterrupted run's parameters
bit for bit; the folder is a VPT load_backbone reads, and its released .model + .weights pair converts back to it
exactly and loads into the PyTorch reference policy, which agrees with our encoder."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import jax
import numpy as np
import pytest
import torch

from jaxadapter import pretrain
from jaxadapter.backbones import load_backbone, save_converted
from jaxadapter.backbones import vpt as V
from jaxadapter.backbones import vpt_release as R
from jaxadapter.backbones.checkpoints import read_model_pickle
from jaxadapter.binary import camera_on
from jaxadapter.data.synthetic import write_dataset
from jaxadapter.errors import CheckpointError, TrainError
from jaxadapter.training import pretrain_vpt as P
from jaxadapter.utils import flatten
from tests.conftest import rel_err
from tests.reference import vpt_torch as T

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# 16x16 frames, one block, 8-frame chunks, and one CNN stack (test_demo_towers' tower): the second stack of
# tiny_config takes the gradient's compilation, most of this file's time, from ~9 to ~12 s
CFG = dataclasses.replace(P.tiny_config(), impala_chans=(16,))
TC = P.PretrainConfig(batch=2, epochs=3, lr=1e-2)
QUIET = dict(progress=False, log=lambda s: None)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    write_dataset(d, episodes=5, frames=64, seed=0, progress=False)
    return d


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    """An uninterrupted 3-epoch run: its folder."""
    out = tmp_path_factory.mktemp("runs") / "full"
    P.fit(data, out, CFG, TC, **QUIET)
    return out


def _same(a, b) -> bool:
    fa, fb = flatten(a), flatten(b)
    return fa.keys() == fb.keys() and all(np.array_equal(np.asarray(fa[k]), np.asarray(fb[k])) for k in fa)


def test_lanes_cover_every_frame_once_in_order():
    length = np.array([5, 3, 9, 2])
    start = np.concatenate([[0], np.cumsum(length)[:-1]])
    data = P.Episodes([f"e{i}" for i in range(4)], np.zeros((20, 1, 1, 3), np.uint8), np.zeros(20, np.int64),
                      np.zeros(20, np.int64), start, length, {})
    lanes = P.lay_out(data, [2, 0, 1, 3], batch=3, chunk=4)
    assert lanes.rows.shape == (3, 12)  # the longest lane (9 frames) rounded up to 3 chunks
    real = lanes.rows[lanes.weight > 0]
    assert sorted(real.tolist()) == list(range(19)) and np.all(lanes.rows[lanes.weight == 0] == data.pad_row)
    for rows, first, w in zip(lanes.rows, lanes.first, lanes.weight):
        n = int(w.sum())
        assert np.all(w[:n] == 1) and np.all(w[n:] == 0)  # padding only after a lane's end
        starts = rows[first]
        assert set(starts.tolist()) <= set(start.tolist())  # a first flag exactly where an episode begins
        assert np.all(np.diff(rows[:n])[~first[1:n]] == 1)  # frames in order within an episode
    assert lanes.rows[0, 0] == start[2] and lanes.rows[1, 0] == start[0] and lanes.rows[2, 0] == start[1]


def test_lanes_score_frames_as_the_tower_runs_its_episodes(data):
    """The chunked pass with its carried state, two episodes per lane and first flags between them, gives each
    frame the NLL of the tower's own causal run over that episode from a fresh state."""
    ep = P.load_episodes(data, CFG.img_shape[:2], log=lambda s: None)
    params = V.init(jax.random.key(1), CFG)
    got = P.evaluate(params, CFG, ep, [0, 1, 2, 3], batch=2, chunk=CFG.timesteps)
    bb = V.VPTBackbone(CFG, params)
    nll_b, nll_c, on = [], [], []
    for i in range(4):
        rows = slice(ep.start[i], ep.start[i] + ep.length[i])
        lp = bb.action_log_probs(ep.frames[rows])
        b, c = ep.button_class[rows], ep.camera_class[rows]
        o = np.asarray(camera_on(b))
        nll_b.append(-lp["buttons"][np.arange(len(b)), b])
        nll_c.append(-lp["camera"][np.arange(len(c)), c] * o)
        on.append(o)
    nll_b, nll_c, on = (np.concatenate(x) for x in (nll_b, nll_c, on))
    assert got["frames"] == len(nll_b) and got["camera_on_frames"] == int(on.sum())
    assert got["nll_buttons"] == pytest.approx(nll_b.mean(), rel=1e-5)
    assert got["nll_camera"] == pytest.approx(nll_c.mean(), rel=1e-5)
    assert got["nll"] == pytest.approx(got["nll_buttons"] + got["nll_camera"], rel=1e-12)


@pytest.mark.slow  # XLA:CPU compiles the tower's gradient in about 40 s (once for the file)
def test_pretraining_lowers_validation_nll(full):
    lines = [json.loads(x) for x in (full / "train" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1, 2, 3]
    before, after = lines[0]["val"], lines[-1]["val"]
    assert set(after) >= {"nll", "nll_buttons", "nll_camera", "nll_camera_on", "acc_buttons", "acc_camera"}
    # measured (this file's data, 3 epochs, one 44-frame validation episode): 9.71 -> 2.88 nats; asked: 5 lower
    assert after["nll"] < before["nll"] - 5.0, (before, after)
    assert after["nll_buttons"] < before["nll_buttons"]


@pytest.mark.slow
def test_interrupted_run_resumes_bit_identically(data, full, tmp_path):
    def stop_after_first(msg):
        if msg.startswith("epoch 1:"):
            raise KeyboardInterrupt

    cut = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        P.fit(data, cut, CFG, TC, progress=False, log=stop_after_first)
    with pytest.raises(TrainError, match="--resume"):
        P.fit(data, cut, CFG, TC, **QUIET)
    with pytest.raises(TrainError, match="other options"):
        P.fit(data, cut, CFG, P.PretrainConfig(batch=2, epochs=4, lr=1e-2), resume=True, **QUIET)
    P.fit(data, cut, CFG, TC, resume=True, **QUIET)
    assert _same(load_backbone(full).params, load_backbone(cut).params)
    assert (cut / "train" / "metrics.jsonl").read_text() == (full / "train" / "metrics.jsonl").read_text()


@pytest.mark.slow
def test_pretrained_folder_is_a_vpt_and_its_released_pair_is_the_same_tower(full, tmp_path):
    bb = load_backbone(full)
    assert bb.kind == "vpt" and bb.config == CFG and bb.source["epoch"] == 3
    model, weights = full / "full.model", full / "full.weights"
    cfg_json, params, _ = V.convert_checkpoint(model, weights)  # our converter: the same tower, bit for bit
    assert V.VPTConfig.from_json(cfg_json) == CFG and _same(params, bb.params)
    save_converted(tmp_path / "conv", "vpt", cfg_json, params)
    # 40 frames: padded to 64, the chunk shape test_lanes_score_frames_as_the_tower_runs_its_episodes compiles
    frames = np.random.default_rng(0).integers(0, 256, (1, 40, 16, 16, 3), dtype=np.uint8)
    ours = load_backbone(tmp_path / "conv").encode(frames[0])
    policy = T.load_policy(model, weights)  # strict: every released key name and shape
    lat, _, _, _, _ = T.run_frames(policy, frames, np.eye(1, 40, dtype=bool), chunk=8)
    assert rel_err(ours, lat[0]) <= 1e-4


@pytest.mark.skipif(not os.environ.get("VPT_REPO"), reason="extra check: set VPT_REPO to a checkout (or bare git "
                    "dir) of openai/Video-Pre-Training")
def test_openais_own_lib_loads_the_released_pair_and_agrees_with_our_encoder(full, tmp_path):
    """The pair as OpenAI's ``agent.py`` reads it: the ``.model`` pickle's ``net`` kwargs build ``lib.policy``'s
    ``MinecraftPolicy``, the ``.weights`` state dict's ``net.`` tensors load into it strictly, and its latent over
    20 frames (8-frame chunks, the state carried) is our encoder's."""
    model, weights = full / "full.model", full / "full.weights"
    args = read_model_pickle(model)["model"]["args"]  # what OpenAI's agent.py unpickles (plain data only)
    net = T.openai_lib_policy(os.environ["VPT_REPO"], str(tmp_path)).MinecraftPolicy(**args["net"]["args"]).eval()
    sd = torch.load(weights, map_location="cpu", weights_only=True)
    net.load_state_dict({k[len("net."):]: v for k, v in sd.items() if k.startswith("net.")}, strict=True)
    for seed in (0, 1, 2):
        frames = np.random.default_rng(seed).integers(0, 256, (1, 20, 16, 16, 3), dtype=np.uint8)
        first = np.eye(1, 20, dtype=bool)
        state, outs = net.initial_state(1), []
        with torch.inference_mode():
            for s in range(0, 20, 8):
                x = torch.from_numpy(np.ascontiguousarray(frames[:, s : s + 8]))
                (latent, _), state = net({"img": x}, state, {"first": torch.from_numpy(first[:, s : s + 8])})
                outs.append(latent[0].numpy())
        assert rel_err(load_backbone(full).encode(frames[0]), np.concatenate(outs)) <= 1e-4


def test_released_pair_round_trips_the_demo_tower(tmp_path):
    cfg = V.demo_config()
    params = V.init(jax.random.key(3), cfg)
    m, w = R.write_released(tmp_path, "demo", cfg, params)
    cfg_json, back, summary = V.convert_checkpoint(m, w)
    assert V.VPTConfig.from_json(cfg_json) == cfg and _same(back, params) and summary["ignored"] == []
    with pytest.raises(CheckpointError, match="init_norm_kwargs"):
        R.model_dict(V.VPTConfig(conv_norm_groups=1, dense_layer_norm=False))


@pytest.mark.slow
def test_run_folders_are_claimed_carefully(data, full, tmp_path):
    conv = tmp_path / "converted"
    save_converted(conv, "vpt", CFG.to_json(), load_backbone(full).params)
    for flags in ({}, {"overwrite": True}, {"resume": True}):
        with pytest.raises(TrainError, match="not a pretraining run"):
            P.fit(data, conv, CFG, TC, **flags, **QUIET)
    with pytest.raises(TrainError, match="same folder"):
        P.fit(data, full, CFG, TC, init=full, **QUIET)
    again = tmp_path / "again"
    shutil.copytree(full, again)  # a finished run of these options (what a fit into it would leave)
    with pytest.raises(TrainError, match="--resume"):
        P.fit(data, again, CFG, TC, **QUIET)
    P.fit(data, again, CFG, TC, overwrite=True, **QUIET)
    lines = [json.loads(x) for x in (again / "train" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines] == [0, 1, 2, 3]  # started again: the old run's lines are gone


def test_command_line_errors_are_one_line(data, tmp_path, capsys):
    assert pretrain.main(["vpt", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "none" in err[0]
    assert pretrain.main(["vpt", "--data", str(data), "--out", str(tmp_path / "o"), "--init", "x", "--size", "32"]) == 2
    assert "--size" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        pretrain.parser().parse_args(["vpt", "--data", "d", "--out", "o", "--resume", "--overwrite"])
