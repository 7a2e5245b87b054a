"""jaxadapter.vpt against the PyTorch reference (tests/reference/vpt_torch.py): converted released-format files,
per-module and whole-policy parity, chunking and ``first`` semantics, the converted folder, and bad files."""

from __future__ import annotations

import json
import math
import os
import pickle

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from jaxadapter import load_backbone
from jaxadapter.backbones import vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.errors import CheckpointError
from jaxadapter.utils import flatten
from tests.conftest import rel_err
from tests.reference import vpt_torch as R
from tests.reference.game_frames import raw_frames

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# A reduced policy with the released key structure: 32x32 frames, width 1, hidsize 64, maxlen 16.
SMALL = dict(R.KWARGS_1X, img_shape=[32, 32, 3], impala_width=1, hidsize=64, attention_heads=4,
             attention_memory_size=24, timesteps=8, n_recurrence_layers=2)
# The same with the other code paths: no norms (conv/dense biases), pre-LN, mean/std image statistics.
SMALL_VARIANT = dict(SMALL, init_norm_kwargs={}, impala_kwargs={}, use_pre_lstm_ln=True,
                     img_statistics="stats.npz", pointwise_use_activation=True, first_conv_norm=False)
HEAD = {"temperature": 2.0}
H, W = 32, 32


def _converted(tmp_path_factory, name, kwargs):
    """(model_path, weights_path, cfg, jax params, reference policy) for ``kwargs``, seed 0."""
    d = tmp_path_factory.mktemp(f"vpt_{name}")
    mp, wp = R.write_released_files(d, name, kwargs, HEAD, seed=0)
    cfg_json, params, _ = vpt.convert_checkpoint(mp, wp)
    return mp, wp, vpt.VPTConfig.from_json(cfg_json), _jnp(params), R.load_policy(mp, wp)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return _converted(tmp_path_factory, "small", SMALL)


@pytest.fixture(scope="module")
def variant(tmp_path_factory):
    """SMALL_VARIANT's: the chunking, ``first`` and folder tests run on it. What they check is the transformer's
    state and the backbone's path, the same in both; without the conv norms XLA:CPU compiles each chunk shape in
    about half the time (3 s of CPU instead of 6), and the tests need four shapes. SMALL's norms are checked by
    the parity tests, and a converted folder of a normed tower by test_pretrain_vpt."""
    return _converted(tmp_path_factory, "variant", SMALL_VARIANT)


def _jnp(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def _frames(seed, b, t, h=H, w=W):
    return np.random.default_rng(seed).integers(0, 256, (b, t, h, w, 3), dtype=np.uint8)


def _run_jax(params, cfg, frames, first, chunk, max_chunk=vpt.DEFAULT_CHUNK):
    state = vpt.initial_state(cfg, frames.shape[0])
    outs = []
    for s in range(0, frames.shape[1], chunk):
        lat, state = vpt.forward(params, cfg, frames[:, s : s + chunk], first[:, s : s + chunk], state, max_chunk)
        outs.append(np.asarray(lat))
    return np.concatenate(outs, axis=1), state


# ------------------------------------------------------------------------------- keys and config


def test_1x_keys_and_shapes_match_released_layout():
    with torch.device("meta"):
        ref = R.Policy(R.KWARGS_1X, R.PI_HEAD_1X)
    sd = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    # Released names and shapes (DESIGN.md "VPT checkpoints").
    assert sd["net.img_process.cnn.stacks.0.firstconv.layer.weight"] == (64, 3, 3, 3)
    assert "net.img_process.cnn.stacks.0.firstconv.layer.bias" in sd
    assert "net.img_process.cnn.stacks.0.firstconv.norm.weight" not in sd
    assert sd["net.img_process.cnn.stacks.1.firstconv.norm.weight"] == (64,)
    assert "net.img_process.cnn.stacks.1.firstconv.layer.bias" not in sd
    assert sd["net.img_process.cnn.stacks.2.n.weight"] == (128,)
    assert sd["net.img_process.cnn.stacks.0.blocks.1.conv1.norm.bias"] == (64,)
    assert sd["net.img_process.cnn.dense.norm.weight"] == (32768,)
    assert sd["net.img_process.cnn.dense.layer.weight"] == (256, 32768)
    assert sd["net.img_process.linear.layer.weight"] == (1024, 256)
    assert sd["net.recurrent_layer.blocks.3.r.orc_block.r_layer.weight"] == (160, 1024)
    assert sd["net.recurrent_layer.blocks.3.r.orc_block.b_nd"] == (10, 128)
    assert sd["net.recurrent_layer.blocks.0.mlp0.layer.weight"] == (4096, 1024)
    assert "net.recurrent_layer.blocks.0.r.orc_block.k_layer.bias" not in sd
    assert sd["pi_head.buttons.linear_layer.weight"] == (8641, 1024)
    assert sd["pi_head.camera.linear_layer.weight"] == (121, 1024)
    assert sd["value_head.normalizer.debiasing_term"] == ()
    assert "net.pre_lstm_ln.weight" not in sd and "net.recurrent_layer.blocks.4.pre_r_ln.weight" not in sd
    n = sum(int(np.prod(s)) for s in sd.values())
    assert 70e6 < n < 72e6

    # The JAX tree has one leaf per torch key, at the key's path, in JAX layout.
    cfg = vpt.VPTConfig.from_model_dict({"model": {"args": {"net": {"args": R.KWARGS_1X}, "pi_head_opts": R.PI_HEAD_1X}}})
    shapes = vpt.param_shapes(cfg)
    assert set(shapes) == {k.replace(".", "/") for k in sd}
    for k, s in sd.items():
        _, transform = vpt._rule(k)
        # the transforms move axes whatever the dtype: one byte an element copies a quarter of the 1x's 284 MB
        assert shapes[k.replace(".", "/")] == transform(np.empty(s, np.uint8)).shape, k
    assert cfg.maxlen == 128 and cfg.head_dim == 64 and cfg.temperature == 2.0 and cfg.cnn_out_shape == (128, 16, 16)


@pytest.mark.parametrize("kwargs", [SMALL, SMALL_VARIANT], ids=["small", "variant"])
def test_init_follows_the_reference_constructors(kwargs):
    """vpt.init against a freshly built reference policy (OpenAI's init): the same constants, the same fan-in
    norms per output unit, the same distribution elsewhere (different draws)."""
    torch.manual_seed(0)
    ref = R.Policy(kwargs, HEAD)
    cfg = vpt.VPTConfig.from_model_dict({"model": {"args": {"net": {"args": kwargs}, "pi_head_opts": HEAD}}})
    ours = {k: np.asarray(v, np.float64) for k, v in flatten(vpt.init(jax.random.key(0), cfg)).items()}
    assert jax.eval_shape(lambda k: vpt.init(k, cfg), jax.random.key(0)) == vpt.abstract(cfg)
    fan_in = 0
    for key, t in ref.state_dict().items():
        path, transform = vpt._rule(key)
        want = np.asarray(transform(t.numpy()), np.float64)
        got = ours[path]
        assert got.shape == want.shape, key
        if np.isin(want, (0.0, 1.0)).all():  # constants: zero biases, norms, image statistics, the normaliser
            np.testing.assert_array_equal(got, want, err_msg=key)
        elif key.endswith("layer.weight") and not key.startswith(("pi_head", "value_head")):  # fan-in normalised
            axes = tuple(range(want.ndim - 1))
            np.testing.assert_allclose(np.sqrt((got**2).sum(axes)), np.sqrt((want**2).sum(axes)), rtol=1e-5, err_msg=key)
            fan_in += 1
        else:  # b_nd N(0, 0.2); the heads' linears at PyTorch's default, U(+-1/sqrt(hidsize))
            rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
            if want.size >= 100:
                assert abs(rms(got) / rms(want) - 1) < 6 / math.sqrt(want.size), key
            if key.startswith(("pi_head", "value_head")):
                assert np.abs(got).max() <= 1 / math.sqrt(cfg.hidsize) and np.abs(want).max() <= 1 / math.sqrt(cfg.hidsize)
    assert fan_in >= 15


def test_config_json_round_trip():
    d = {"model": {"args": {"net": {"args": SMALL_VARIANT}, "pi_head_opts": {"temperature": 1.5}}}}
    cfg = vpt.VPTConfig.from_model_dict(d, "x.model")
    assert cfg.use_pre_lstm_ln and cfg.conv_norm_groups is None and not cfg.dense_layer_norm and cfg.img_statistics == "stats.npz"
    j = json.loads(json.dumps(cfg.to_json()))
    assert vpt.VPTConfig.from_json(j) == cfg
    with pytest.raises(CheckpointError, match="cfg.json.*bogus"):
        vpt.VPTConfig.from_json({**j, "bogus": 1}, "cfg.json")


# ------------------------------------------------------------------------------------ parity


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cnn_parity(tmp_path, seed):
    mp, wp = R.write_released_files(tmp_path, "cnn", SMALL, HEAD, seed=seed)
    cfg_json, params, _ = vpt.convert_checkpoint(mp, wp)
    cfg, params, policy = vpt.VPTConfig.from_json(cfg_json), _jnp(params), R.load_policy(mp, wp)
    frames = _frames(seed, 2, 5)
    with torch.no_grad():
        want = policy.net.cnn_features(torch.from_numpy(frames)).numpy()
    got = vpt.encode_images(params, cfg, jnp.asarray(frames.reshape(10, H, W, 3)), microbatch=4).reshape(2, 5, -1)
    assert np.abs(want).max() > 0.1
    assert rel_err(got, want) <= 1e-5


def test_cnn_rewrites_match_plain_ops():
    """The width-folded conv and the strided-view max-pool equal the plain XLA ops (odd sizes included)."""
    rng = np.random.default_rng(4)
    # jitted, as the chunk function runs them: one compile a shape instead of one per primitive (~1 s less CPU)
    conv, plain_conv = jax.jit(vpt.conv3x3), jax.jit(lambda layer, x: vpt.nn.conv2d(layer, x, padding=1))
    pool, plain_pool = jax.jit(vpt.max_pool_3_2_1), jax.jit(lambda x: vpt.nn.max_pool(x, 3, 2, 1))
    for c_in, c_out, width in [(3, 16, 32), (3, 32, 10), (5, 8, 7), (3, 64, 8)]:
        x = jnp.asarray(rng.standard_normal((2, 6, width, c_in)), jnp.float32)
        layer = {"weight": jnp.asarray(rng.standard_normal((3, 3, c_in, c_out)), jnp.float32),
                 "bias": jnp.asarray(rng.standard_normal(c_out), jnp.float32)}
        assert rel_err(conv(layer, x), plain_conv(layer, x)) <= 1e-6
    assert vpt._width_fold(3, 16, 32) == 2 and vpt._width_fold(3, 64, 32) == 1 and vpt._width_fold(3, 16, 7) == 1
    for h, w in [(8, 6), (7, 6), (8, 5), (1, 2)]:
        x = jnp.asarray(rng.standard_normal((2, h, w, 3)), jnp.float32)
        np.testing.assert_array_equal(pool(x), plain_pool(x))


def test_transformer_block_parity_with_state(small):
    _, _, cfg, params, policy = small
    rng = np.random.default_rng(5)
    block_t = policy.net.recurrent_layer.blocks[1]
    block_j = params["net"]["recurrent_layer"]["blocks"][1]
    state_t = block_t.r.initial_state(2, cfg.hidsize)
    state_j = vpt.initial_state(cfg, 2)
    cache = state_j["blocks"][0]
    # jitted as in vpt.forward: one compile each instead of one per primitive run eagerly
    masks = jax.jit(vpt.attention_masks, static_argnums=(0, 3))
    block = jax.jit(vpt.recurrent_block, static_argnums=(1, 5))
    firsts = [np.array([[True] + [False] * 5] * 2), np.array([[False] * 6, [True] + [False] * 5]), np.zeros((2, 6), bool)]
    for step, first in enumerate(firsts):  # three chunks: fresh, one reset, a window sliding past the cache
        x = rng.standard_normal((2, 6, cfg.hidsize)).astype(np.float32)
        with torch.no_grad():
            want, state_t = block_t(torch.from_numpy(x), torch.from_numpy(first), state_t)
        allowed, valid = masks(cfg, jnp.asarray(first), state_j["valid"], 6)
        got, cache = block(block_j, cfg, jnp.asarray(x), allowed, cache, 6)
        state_j = {"valid": valid, "blocks": [cache]}
        assert rel_err(got, want.numpy()) <= 1e-5, step
        assert rel_err(cache["k"], state_t[1][0].numpy()) <= 1e-5
        np.testing.assert_array_equal(np.asarray(valid), state_t[0][:, 0].numpy())


@pytest.mark.parametrize("seed,kwargs", [(0, SMALL), (1, SMALL), (2, SMALL_VARIANT)])
def test_whole_policy_parity(tmp_path, seed, kwargs):
    mp, wp = R.write_released_files(tmp_path, f"p{seed}", kwargs, HEAD, seed=seed)
    cfg_json, params, summary = vpt.convert_checkpoint(mp, wp)
    cfg, params = vpt.VPTConfig.from_json(cfg_json), _jnp(params)
    policy = R.load_policy(mp, wp)
    assert summary["tensors"] == len(policy.state_dict()) and summary["ignored"] == []
    frames = _frames(10 + seed, 2, 24)
    first = np.zeros((2, 24), bool)
    first[:, 0] = True
    lat_r, bt_r, cam_r, v_r, _ = R.run_frames(policy, frames, first, chunk=cfg.timesteps)
    lat, _ = _run_jax(params, cfg, frames, first, chunk=cfg.timesteps)
    h = vpt.heads(params, cfg, jnp.asarray(lat))
    assert rel_err(lat, lat_r) <= 1e-4
    assert rel_err(h["buttons"], bt_r) <= 1e-4
    assert rel_err(h["camera"], cam_r) <= 1e-4
    assert rel_err(vpt.value(params, cfg, jnp.asarray(lat)), v_r) <= 1e-4
    assert np.std(v_r) > 1e-3 and np.abs(bt_r - bt_r.mean(-1, keepdims=True)).max() > 0.1  # nothing degenerate


# -------------------------------------------------------------------------- chunking and first


def test_chunk_lengths_equal_frame_by_frame(variant):
    _, _, cfg, params, policy = variant
    # Shapes are what costs here (each (batch, padded chunk) is one XLA compile): batch 1 at padded lengths
    # 1, 8 and 64 only, the ones test_converted_folder_backbone compiles too (on the same config). 70 = 10 x 7 = 64 + 6.
    t, piece = 70, 64
    frames = _frames(3, 1, t)
    first = np.zeros((1, t), bool)
    lat_r, *_ = R.run_frames(policy, frames, first, chunk=1)
    one, state_one = _run_jax(params, cfg, frames, first, chunk=1)
    assert rel_err(one, lat_r) <= 1e-4
    # 64 runs as one piece (4x maxlen, 8x timesteps); 70 is split internally into 64 + 6 (padded to 8)
    for chunk, max_chunk in [(7, vpt.DEFAULT_CHUNK), (piece, piece), (t, piece)]:
        lat, state = _run_jax(params, cfg, frames, first, chunk=chunk, max_chunk=max_chunk)
        assert rel_err(lat, one) <= 1e-5, (chunk, max_chunk)
        assert rel_err(state["blocks"][1]["v"], state_one["blocks"][1]["v"]) <= 1e-5
        np.testing.assert_array_equal(np.asarray(state["valid"]), np.asarray(state_one["valid"]))
    assert np.asarray(state_one["valid"]).all()
    # the window really slides: each block looks maxlen - 1 frames back, so the stack sees L * (maxlen - 1)
    other = frames.copy()
    changed = 8  # horizon 8 + 2 x 15 = 38: frames 38-69 (2 x maxlen) must be untouched by the change
    other[:, :changed] = _frames(4, 1, changed)
    late, _ = _run_jax(params, cfg, other, first, chunk=piece, max_chunk=piece)
    horizon = changed + cfg.n_recurrence_layers * (cfg.maxlen - 1)
    assert t - horizon >= 2 * cfg.maxlen
    assert rel_err(late[:, horizon:], one[:, horizon:]) <= 1e-5  # measured 0.0: bit for bit
    # the last frame that still sees a changed one, through both blocks at the band's edge, differs by more than
    # what this test calls equal: measured 5.6e-5 (5.2e-5 to 6.9e-5 at seeds 0-2; SMALL's norms give 2.5e-4)
    assert rel_err(late[:, horizon - 1], one[:, horizon - 1]) > 1e-5
    assert rel_err(late[:, changed : changed + cfg.maxlen - 1], one[:, changed : changed + cfg.maxlen - 1]) > 1e-3


def test_first_resets_in_the_middle_of_a_chunk(variant):
    _, _, cfg, params, policy = variant
    # chunk of cfg.timesteps frames at batch 2: the shape test_whole_policy_parity compiles for SMALL_VARIANT (batch 1
    # at 8 for fresh)
    t = cfg.timesteps
    frames = _frames(6, 2, t)
    first = np.zeros((2, t), bool)
    first[0, 3] = first[1, 5] = first[1, 6] = True
    lat_r, *_ = R.run_frames(policy, frames, first, chunk=1)  # the original honours every flag frame by frame
    lat, _ = _run_jax(params, cfg, frames, first, chunk=t)
    assert rel_err(lat, lat_r) <= 1e-4
    fresh, _ = _run_jax(params, cfg, frames[:1, 3:], first[:1, 3:], chunk=t)
    assert rel_err(lat[:1, 3:], fresh) <= 1e-5  # after a reset, nothing of the past is visible
    no_reset, _ = _run_jax(params, cfg, frames, np.zeros_like(first), chunk=t)
    assert rel_err(lat[:1, 3:], no_reset[:1, 3:]) > 1e-3
    # the original's own chunked semantics (flag at a chunk start) agree as well
    lat_r2, *_ = R.run_frames(policy, frames[:1], first[:1], chunk=3)
    assert rel_err(lat[:1], lat_r2) <= 1e-4


# ------------------------------------------------------------------------ converted backbone


def test_converted_folder_backbone(variant, tmp_path):
    mp, wp, _, _, policy = variant
    cfg_json, params, summary = vpt.convert_checkpoint(mp, wp)
    save_converted(tmp_path / "vpt", "vpt", cfg_json, params, {"model": str(mp), "weights": str(wp)})
    bb = load_backbone(tmp_path / "vpt")
    assert bb.kind == "vpt" and bb.feature_dim == 64 and bb.input_size == (32, 32)
    assert bb.num_params == summary["parameters"] == sum(p.numel() for p in policy.state_dict().values())
    assert bb.identity == load_backbone(tmp_path / "vpt").identity

    frames = _frames(8, 1, 48)[0]  # lengths chosen to reuse the shapes other tests compile
    lat_r, bt_r, cam_r, _, _ = R.run_frames(policy, frames[None], np.zeros((1, 48), bool), chunk=8)
    enc = bb.encode(frames)
    assert enc.shape == (48, 64) and enc.dtype == np.float32
    assert rel_err(enc, lat_r[0]) <= 1e-4
    lp = bb.action_log_probs(frames)
    assert lp["buttons"].shape == (48, 8641) and lp["camera"].shape == (48, 121)
    assert rel_err(lp["buttons"], bt_r[0]) <= 1e-4 and rel_err(lp["camera"], cam_r[0]) <= 1e-4
    stream = bb.stream()
    pieces = np.concatenate([stream.encode(frames[a:b]) for a, b in [(0, 1), (1, 8), (8, 48)]])
    assert rel_err(pieces, enc) <= 1e-5

    big = np.random.default_rng(9).integers(0, 256, (5, 45, 61, 3), dtype=np.uint8)
    small_frames = np.stack([cv2.resize(f, (32, 32), interpolation=cv2.INTER_LINEAR) for f in big])
    assert rel_err(bb.encode(big), bb.encode(small_frames)) == 0.0

    # From raw 640x360 game frames, as OpenAI's agent does it: resize_image (cv2 INTER_LINEAR), then the policy.
    for seed in (0, 1):
        raw = raw_frames(seed)  # 5 frames, like `big`: the same compiled shapes
        lat_r, *_ = R.run_frames(policy, np.stack([R.resize_image(f, (W, H)) for f in raw])[None], np.zeros((1, 5), bool))
        assert rel_err(bb.encode(raw), lat_r[0]) <= 1e-4

    other = dict(params)
    other["net"] = {**params["net"], "final_ln": {"weight": params["net"]["final_ln"]["weight"] * 2, "bias": params["net"]["final_ln"]["bias"]}}
    assert vpt.VPTBackbone.from_converted(cfg_json, other, {}, "x").identity != bb.identity

    wrong = dict(params, value_head={**params["value_head"], "linear": {**params["value_head"]["linear"], "weight": np.zeros((64, 2), np.float32)}})
    with pytest.raises(CheckpointError, match=r"x/params.safetensors.*value_head/linear/weight.*\(64, 2\).*\(64, 1\)"):
        vpt.VPTBackbone.from_converted(cfg_json, wrong, {}, "x")


def test_demo_config_backbone():
    cfg = vpt.demo_config()
    assert cfg.img_shape == (64, 64, 3) and cfg.hidsize == 192  # the demo SigLIP2 tower's width: shared steps
    bb = vpt.VPTBackbone.random(cfg, seed=0)
    # 8 frames: the piece test_features' encode of its 40-frame episodes ends with (one compile for the suite)
    out = bb.encode(np.random.default_rng(0).integers(0, 256, (8, 64, 64, 3), dtype=np.uint8))
    assert out.shape == (8, cfg.hidsize) and np.isfinite(out).all() and out.std() > 0.1
    keys = set(flatten(bb.params))
    assert "net/recurrent_layer/blocks/1/r/orc_block/b_nd" in keys and "net/img_process/cnn/stacks/2/n/weight" in keys


# ------------------------------------------------------------------------------------ bad files


@pytest.fixture
def written(tmp_path):
    mp, wp = R.write_released_files(tmp_path, "m", SMALL, HEAD, seed=0)
    return tmp_path, mp, wp, torch.load(wp, weights_only=True)


def test_missing_extra_and_misshapen_tensors(written):
    d, mp, wp, sd = written
    cases = [
        ({k: v for k, v in sd.items() if k != "net.final_ln.weight"}, r"m\.weights.*missing tensor.*net/final_ln/weight"),
        ({**sd, "net.extra.weight": torch.zeros(3)}, r"m\.weights.*net\.extra\.weight"),
        ({**sd, "net.final_ln.weight": torch.zeros(65)}, r"m\.weights.*net\.final_ln\.weight.*\(65,\).*\(64,\)"),
        ({**sd, "net.recurrent_layer.blocks.2.pre_r_ln.weight": torch.zeros(64)}, r"m\.weights.*blocks\.2\.pre_r_ln"),
    ]
    for bad, pattern in cases:
        torch.save(bad, wp)
        with pytest.raises(CheckpointError, match=pattern):
            vpt.convert_checkpoint(mp, wp)


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_corrupt_and_code_running_files(written):
    d, mp, wp, sd = written
    wp.write_bytes(wp.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"m\.weights.*corrupt"):
        vpt.convert_checkpoint(mp, wp)

    marker = d / "pwned"
    torch.save({**sd, "net.final_ln.weight": _RunsCode(marker)}, wp)
    with pytest.raises(CheckpointError, match=r"m\.weights.*refusing"):
        vpt.convert_checkpoint(mp, wp)
    assert not marker.exists()

    torch.save(sd, wp)
    with open(mp, "wb") as f:
        pickle.dump({"model": {"args": {"net": {"args": dict(SMALL, hidsize=_RunsCode(marker))}}}}, f)
    with pytest.raises(CheckpointError, match=r"m\.model.*refusing.*system"):
        vpt.convert_checkpoint(mp, wp)
    assert not marker.exists()


def test_unknown_keys_warn_and_unsupported_values_refused(written):
    d, mp, wp, _ = written
    with open(mp, "wb") as f:
        pickle.dump({"model": {"args": {"net": {"args": dict(SMALL, fancy_option=3)}, "pi_head_opts": HEAD}}}, f)
    with pytest.warns(UserWarning, match=r"m\.model.*fancy_option"):
        cfg_json, _, _ = vpt.convert_checkpoint(mp, wp)
    assert cfg_json["temperature"] == 2.0
    for key, value, pattern in [
        ("recurrence_type", "multi_layer_lstm", r"m\.model.*recurrence_type.*multi_layer_lstm"),
        ("attention_mask_style", "none", r"m\.model.*attention_mask_style.*none"),
        ("init_norm_kwargs", {"batch_norm": True, "group_norm_groups": 1}, r"m\.model.*batch_norm.*True"),
        ("attention_heads", 5, r"m\.model.*attention_heads.*5"),
    ]:
        with open(mp, "wb") as f:
            pickle.dump({"model": {"args": {"net": {"args": dict(SMALL, **{key: value})}}}}, f)
        with pytest.raises(CheckpointError, match=pattern):
            vpt.convert_checkpoint(mp, wp)
