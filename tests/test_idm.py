"""jaxadapter.backbones.idm against the PyTorch reference written from OpenAI's code (tests/reference/idm_torch.py),
and against OpenAI's own ``InverseActionNet`` where ``VPT_REPO`` names a Video-Pre-Training checkout: released-format
files, the 4x layout's keys and shapes, window-by-window parity with the state carried, the converter's errors."""

from __future__ import annotations

import dataclasses
import math
import os
import pickle

import jax
import numpy as np
import pytest
import torch

from jaxadapter import load_backbone
from jaxadapter.backbones import idm, load_idm
from jaxadapter.convert import main as convert_main
from jaxadapter.errors import CheckpointError
from tests.conftest import rel_err
from tests.reference import idm_torch as R

# The released key structure at 32x32 frames, width 1, hidsize 64, 128-frame windows.
SMALL = dict(R.KWARGS_4X, img_shape=[32, 32, 16], impala_width=1, hidsize=64, attention_heads=4,
             conv3d_params=dict(R.KWARGS_4X["conv3d_params"], outchan=16))
N_FRAMES = 300  # two full windows and a short one, as OpenAI's demo cuts a 300-frame video


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _files(d, seed):
    """(model, weights, JAX model, reference policy, frames) for SMALL at a seed."""
    mp, wp = R.write_released_files(d, "small", SMALL, R.PI_HEAD_4X, seed=seed)
    cfg_json, params, _ = idm.convert_checkpoint(mp, wp)
    frames = np.random.default_rng(seed).integers(0, 256, (N_FRAMES, 32, 32, 3), dtype=np.uint8)
    return mp, wp, idm.InverseDynamicsModel.from_converted(cfg_json, params), R.load_policy(mp, wp), frames


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return _files(tmp_path_factory.mktemp("idm0"), 0)


# ------------------------------------------------------------------------------- keys and config


def test_4x_layout_keys_shapes_and_count():
    """The 4x kwargs (as public code loading 4x_idm.model records them) give the released tensor inventory:
    482,330,046 parameters, and our tree has one leaf per torch key at its path, in JAX layout."""
    net, head = idm.released_4x_kwargs()
    assert net == R.KWARGS_4X and head == R.PI_HEAD_4X
    with torch.device("meta"):
        ref = R.Policy(R.KWARGS_4X, R.PI_HEAD_4X)
    sd = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    assert sum(math.prod(s) for s in sd.values()) == 482_330_046
    assert sum(math.prod(s) for k, s in sd.items() if k.startswith("net.")) == 482_076_032
    assert sd["net.conv3d_layer.layer.weight"] == (128, 3, 5, 1, 1)
    assert sd["net.img_process.cnn.stacks.0.firstconv.norm.weight"] == (128,)  # first_conv_norm behind the 3-D conv
    assert sd["net.img_process.cnn.dense.layer.weight"] == (256, 131072)
    assert sd["net.recurrent_layer.blocks.1.r.orc_block.b_nd"] == (10, 0)
    assert sd["pi_head.buttons.linear_layer.weight"] == (40, 4096)
    assert sd["pi_head.camera.linear_layer.weight"] == (22, 4096)
    cfg = idm.IDMConfig.from_model_dict({"model": {"args": {"net": {"args": net}, "pi_head_opts": head}}})
    shapes = idm.param_shapes(cfg)
    assert set(shapes) == {k.replace(".", "/") for k in sd}
    for k, s in sd.items():
        _, transform = idm._rule(k)
        assert shapes[k.replace(".", "/")] == transform(np.empty(s, np.float32)).shape, k
    assert cfg.net.temperature == 4.0 and cfg.net.maxlen == 0 and cfg.frame_shape == (128, 128, 3)
    out = jax.eval_shape(lambda p, f: idm.forward_window(p, cfg, f), idm.abstract(cfg),
                         jax.ShapeDtypeStruct((1, 128, 128, 128, 3), np.uint8))
    assert out[0].shape == (1, 128, 4096) and out[1]["buttons"].shape == (1, 128, 20, 2)
    assert out[1]["camera"].shape == (1, 128, 2, 11)
    assert idm.flops_per_frame(cfg) > 60e9  # why the 4x model takes a GPU or patience


# ------------------------------------------------------------------------------------------ parity


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_windows_match_the_reference_with_the_state_carried(small, seed, tmp_path):
    """OpenAI's demo loop (128 frames per predict call, state carried, a short last call) against ours: the
    action distributions of every frame to 1e-4 relative, the argmax MineRL actions equal."""
    _, _, model, ref, frames = small if seed == 0 else _files(tmp_path, seed)
    want, state = R.run_windows(ref, frames, 128)
    got = model.log_probs(frames, tail="short")
    assert [tuple(kv[0].shape) for _, kv in state] == [(1, 0, 64)] * 2  # the released IDM carries no memory
    for k in ("buttons", "camera"):
        assert got[k].shape == want[k].shape
        assert rel_err(np.exp(got[k]), np.exp(want[k])) <= 1e-4, k
        assert rel_err(got[k], want[k]) <= 1e-4, k
    ours = idm.predict(got)
    theirs = R.predict({k: torch.from_numpy(v) for k, v in want.items()})
    clear = {k: _clear_choice(got[k], want[k]) for k in ("buttons", "camera")}  # [T, 20], [T, 2]
    for i, name in enumerate(R.BUTTONS):
        np.testing.assert_array_equal(ours["buttons"][clear["buttons"][:, i], i],
                                      theirs[name][clear["buttons"][:, i]], err_msg=name)
    on = clear["camera"].all(axis=1)
    np.testing.assert_array_equal(ours["camera"][on], theirs["camera"][on])
    assert ours["buttons"].any() and (ours["camera_bins"] != 5).any()  # not a trivial all-null labelling


def _clear_choice(got_logp, want_logp):
    """Where the reference's argmax is not a near-tie: its top two log-probs further apart than twice the largest
    difference between the two models' log-probs (only there can rounding not flip the choice; on an AVX2 EPYC
    one camera bin of 600 in seed 0 was such a tie). Near-ties must stay rare, so that the argmax is still tested."""
    top2 = np.sort(want_logp, axis=-1)[..., -2:]
    clear = top2[..., 1] - top2[..., 0] > 2 * np.max(np.abs(got_logp - want_logp))
    assert clear.mean() >= 0.99, clear.mean()
    np.testing.assert_array_equal(got_logp.argmax(-1)[clear], want_logp.argmax(-1)[clear])
    return clear


def test_overlapping_tail_is_the_last_full_window(small):
    _, _, model, _, frames = small
    got = model.log_probs(frames)  # tail="overlap"
    last = model.window_log_probs(frames[-128:])
    np.testing.assert_allclose(got["buttons"][-44:], last["buttons"][-44:], rtol=0, atol=1e-6)
    short = model.log_probs(frames, tail="short")
    np.testing.assert_array_equal(got["camera"][:256], short["camera"][:256])
    assert idm.windows(300) == [(0, 128, 0, 128), (128, 256, 128, 256), (172, 300, 256, 300)]
    assert idm.windows(300, tail="short")[-1] == (256, 300, 256, 300)
    assert idm.windows(50) == [(0, 50, 0, 50)] and idm.windows(0) == []
    assert idm.windows(256) == [(0, 128, 0, 128), (128, 256, 128, 256)]


def test_half_window_hops_label_each_frame_from_the_window_it_is_central_in(small):
    """``hop=64``: windows at 0, 64, 128 and the last 128 frames; frames 96..223 come from windows in which they
    have 32 frames or more on either side, and each frame's log-probs are its own window's."""
    _, _, model, _, frames = small
    plan = [(0, 128, 0, 96), (64, 192, 96, 160), (128, 256, 160, 224), (172, 300, 224, 300)]
    assert idm.windows(300, hop=64) == plan
    got = model.log_probs(frames, hop=64)
    for start, stop, keep_from, keep_to in plan:
        want = model.window_log_probs(frames[start:stop])
        for k in ("buttons", "camera"):
            np.testing.assert_array_equal(got[k][keep_from:keep_to], want[k][keep_from - start : keep_to - start])
    end_to_end = model.log_probs(frames)
    assert np.abs(got["camera"][96:128] - end_to_end["camera"][96:128]).max() > 1e-3  # other context, other numbers
    np.testing.assert_array_equal(got["camera"][:96], end_to_end["camera"][:96])  # both from the first window


@pytest.mark.skipif(not os.environ.get("VPT_REPO"), reason="VPT_REPO (OpenAI's Video-Pre-Training) not given")
def test_matches_openais_inverse_action_net(small, tmp_path):
    """OpenAI's own InverseActionNet on the same weights and frames: the reference's latents exactly, ours to 1e-4."""
    _, wp, model, ref, frames = small
    net = R.openai_inverse_action_net(os.environ["VPT_REPO"], SMALL, wp, str(tmp_path))
    state, state_r = net.initial_state(1), ref.initial_state(1)
    for s in range(0, N_FRAMES, 128):
        x = torch.from_numpy(frames[None, s : s + 128].copy())
        with torch.no_grad():
            (lat, _), state = net({"img": x}, state, {"first": torch.zeros(x.shape[:2])})
            lat_r, _, state_r = ref(x, state_r)
        assert float((lat - lat_r).abs().max()) == 0.0
        latent, _ = idm.forward_window(model.params, model.config, frames[None, s : s + 128])
        assert rel_err(latent, lat.numpy()) <= 1e-4


def test_centred_input_is_ours_and_only_where_asked(small):
    """``center_input`` (frames / 255 - 0.5) is off for a converted IDM, whose folder and identity say nothing of it;
    on, it equals the uncentred model with the 3-D conv's bias moved by -0.5 x its weights' sum (a 1-frame kernel:
    no zero padding in time, where the two would differ), and it survives the config's JSON."""
    _, _, model, _, frames = small
    assert not model.config.center_input and "center_input" not in model.config.to_json()
    # one CNN stack and one transformer block (test_idm_training's IDM): what is checked happens at the input, and the
    # released depth (three stacks, two blocks) costs ~1.5 s more
    base = idm.small_config(hidsize=32, img=32, heads=2, window=8, chans=(8,), conv3d_out=8)
    cfg = dataclasses.replace(base, net=dataclasses.replace(base.net, n_recurrence_layers=1),
                              conv3d_kernel=(1, 1, 1), conv3d_padding=(0, 0, 0))
    centred = dataclasses.replace(cfg, center_input=True)
    assert idm.IDMConfig.from_json(centred.to_json()) == centred and idm.IDMConfig.from_json(cfg.to_json()) == cfg
    params = idm.init(jax.random.key(0), cfg)
    conv = params["net"]["conv3d_layer"]["layer"]
    moved = jax.tree_util.tree_map(lambda a: a, params)
    moved["net"]["conv3d_layer"]["layer"] = dict(conv, bias=conv["bias"] - 0.5 * conv["weight"].sum((0, 1, 2, 3)))
    x = frames[None, :8]
    got, _ = idm.forward_window(params, centred, x)
    want, _ = idm.forward_window(moved, cfg, x)
    assert rel_err(got, want) <= 1e-4 and rel_err(got, idm.forward_window(params, cfg, x)[0]) > 1e-2
    with pytest.raises(CheckpointError, match="center_input must be true or false"):
        idm.IDMConfig.from_json(dict(cfg.to_json(), center_input=1))


# --------------------------------------------------------------------------------------- converter


def test_convert_command_and_folder(small, tmp_path, capsys):
    mp, wp, model, _, frames = small
    out = tmp_path / "idm-small"
    assert convert_main(["idm", "--model", str(mp), "--weights", str(wp), "--out", str(out)]) == 0
    assert "idm: converted 100 tensors" in capsys.readouterr().out
    loaded = load_idm(out)
    assert loaded.identity == model.identity and loaded.window == 128
    np.testing.assert_array_equal(loaded.window_log_probs(frames[:20])["camera"], model.window_log_probs(frames[:20])["camera"])
    with pytest.raises(CheckpointError, match="inverse dynamics model.*not a backbone.*jaxadapter.label"):
        load_backbone(out)


def _model_file(tmp_path, **changes):
    net = dict(SMALL, **changes)
    path = tmp_path / "bad.model"
    path.write_bytes(pickle.dumps({"model": {"args": {"net": {"args": net}, "pi_head_opts": R.PI_HEAD_4X}}}))
    return path


@pytest.mark.parametrize("change, message", [
    (dict(attention_memory_size=256), "attention_memory_size=256: the IDM needs attention_memory_size == timesteps"),
    (dict(attention_mask_style="clipped_causal"), "attention_mask_style='clipped_causal': only none"),
    (dict(conv3d_params=None), "no conv3d_params dict"),
    (dict(conv3d_params={"inchan": 3, "outchan": 16, "kernel_size": [5, 1, 1], "padding": [0, 0, 0]}), "'same' padding"),
    (dict(conv3d_params={"inchan": 3, "outchan": 8, "kernel_size": [5, 1, 1], "padding": [2, 0, 0]}), "outchan=8"),
    (dict(first_conv_norm=False), "first_conv_norm"),
], ids=["memory", "mask", "no-conv3d", "padding", "outchan", "first-conv-norm"])
def test_bad_model_files_are_refused(small, tmp_path, change, message):
    _, wp, _, _, _ = small
    with pytest.raises(CheckpointError, match=message):
        idm.convert_checkpoint(_model_file(tmp_path, **change), wp)


def test_bad_weights_are_refused(small, tmp_path):
    mp, wp, _, _, _ = small
    sd = torch.load(wp, weights_only=True)
    bad = dict(sd, **{"net.conv3d_layer.layer.weight": torch.zeros(16, 3, 3, 1, 1)})
    torch.save(bad, tmp_path / "shape.weights")
    with pytest.raises(CheckpointError, match=r"net.conv3d_layer.layer.weight has shape \(16, 3, 3, 1, 1\)"):
        idm.convert_checkpoint(mp, tmp_path / "shape.weights")
    torch.save(dict(sd, **{"value_head.linear.weight": torch.zeros(1, 64)}), tmp_path / "extra.weights")
    with pytest.raises(CheckpointError, match="value_head.linear.weight"):
        idm.convert_checkpoint(mp, tmp_path / "extra.weights")
    torch.save({k: v for k, v in sd.items() if "camera" not in k}, tmp_path / "missing.weights")
    with pytest.raises(CheckpointError, match="missing tensor for pi_head/camera"):
        idm.convert_checkpoint(mp, tmp_path / "missing.weights")


def test_bf16_is_close_to_fp32(small):
    """bf16 weights and products (float32 norms, softmax, residual stream, heads), measured against fp32 on
    random weights (seeds 0, 1): KL(fp32 || bf16) per head and frame 2.3e-4 .. 2.6e-3 nats on average (max
    0.035), argmax agreement 0.977 .. 1.0."""
    mp, wp, model, _, frames = small
    low = load_idm_pair(mp, wp, "bf16")
    a, b = model.window_log_probs(frames[:128]), low.window_log_probs(frames[:128])
    for k in a:
        kl = (np.exp(a[k]) * (a[k] - b[k])).sum(-1)
        assert kl.mean() < 5e-3 and kl.max() < 0.1, k
        assert (a[k].argmax(-1) == b[k].argmax(-1)).mean() >= 0.95, k


def load_idm_pair(mp, wp, precision):
    cfg_json, params, _ = idm.convert_checkpoint(mp, wp)
    return idm.InverseDynamicsModel.from_converted(cfg_json, params, precision=precision)


@pytest.mark.parametrize("hold", [1.0, 8.0])
def test_sampled_labels_follow_the_idms_distribution(hold):
    """Every frame's draw has the IDM's law, whatever ``hold``; a longer ``hold`` only makes draws persist."""
    rng = np.random.default_rng(0)
    t = 40000
    pb = np.array([0.9, 0.3, 0.02])  # three buttons' "pressed" probabilities, the same on every frame
    pc = rng.dirichlet(np.ones(11), 2)  # pitch, yaw
    lp = {"buttons": np.log(np.broadcast_to(np.stack([1 - pb, pb], -1), (t, 3, 2))),
          "camera": np.log(np.broadcast_to(pc, (t, 2, 11)))}
    s = idm.sample(lp, np.random.default_rng(1), hold)
    assert s["buttons"].dtype == np.uint8 and s["camera_bins"].shape == (t, 2)
    assert np.abs(s["buttons"].mean(0) - pb).max() < 0.02 * hold ** 0.5
    for axis in range(2):
        freq = np.bincount(s["camera_bins"][:, axis], minlength=11) / t
        assert np.abs(freq - pc[axis]).max() < 0.02 * hold ** 0.5
    flips = np.mean(s["buttons"][1:, 1] != s["buttons"][:-1, 1])  # independent draws: 2 p (1 - p) = 0.42
    assert flips == pytest.approx(0.42 / hold, rel=0.15)
    assert np.array_equal(idm.predict(lp)["camera_bins"][0], np.argmax(pc, -1))  # the argmax is the other labelling


def test_sampling_a_certain_idm_is_its_argmax():
    lp = {"buttons": np.log(np.array([[[1.0, 0.0], [0.0, 1.0]]] * 5) + 1e-30),
          "camera": np.log(np.eye(11)[[[5, 7]] * 5] + 1e-30)}
    s, p = idm.sample(lp, np.random.default_rng(0), 3.0), idm.predict(lp)
    assert all(np.array_equal(s[k], p[k]) for k in ("buttons", "camera_bins"))
    with pytest.raises(ValueError, match="hold"):
        idm.sample(lp, np.random.default_rng(0), 0.5)
