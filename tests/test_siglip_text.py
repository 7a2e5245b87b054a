"""SigLIP / SigLIP2 text tower and the full model's similarity against transformers; its conversion and errors.

References are random ``SiglipModel`` (FixRes) and ``Siglip2Model`` (NaFlex) models of the real layout at tiny
widths (64 positions, a text width unlike the vision one, a ``head`` that projects to the vision width), saved
with ``save_pretrained``, converted with ``convert_checkpoint`` + ``save_converted`` and loaded back with
``load_backbone``; every comparison is on the same random token ids (and pixels).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from conftest import rel_err
from safetensors.numpy import load_file, save_file
from test_siglip import _randomise as randomise
from transformers import Siglip2Config, Siglip2Model, SiglipConfig, SiglipModel, SiglipTextModel, SiglipVisionModel
from transformers import Siglip2TextConfig as HFSiglip2TextConfig
from transformers import SiglipTextConfig as HFSiglipTextConfig
from transformers import SiglipVisionConfig as HFSiglipVisionConfig

from jaxadapter import load_backbone
from jaxadapter.backbones import siglip as S
from jaxadapter.backbones.checkpoints import load_converted, save_converted
from jaxadapter.convert import main as convert_main
from jaxadapter.errors import BackboneError, CheckpointError, JaxAdapterError
from jaxadapter.utils import flatten

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# The real text layout (64 positions, pooled width = the vision width) at tiny widths; 3 heads of 16.
TEXT = dict(vocab_size=97, hidden_size=48, intermediate_size=96, num_hidden_layers=2, num_attention_heads=3,
            max_position_embeddings=64, projection_size=32, pad_token_id=1, bos_token_id=2, eos_token_id=3)
FIXRES_VISION = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=32,
                     patch_size=16)
NAFLEX_VISION = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, num_patches=16,
                     patch_size=4)


def _randomise(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every tensor random and non-zero (HF zeroes biases, sets norms to 1 and SigLIP2's logit scalars to 0)."""
    return randomise(model, seed, scale=0.02, copied=("probe", "_embedding.weight", "logit_"))


def _hf_full(variant: str, seed: int, **text):
    torch.manual_seed(seed)
    tcfg = dict(TEXT, **text)
    if variant == "fixres":
        return _randomise(SiglipModel(SiglipConfig(vision_config=FIXRES_VISION, text_config=tcfg)), seed)
    return _randomise(Siglip2Model(Siglip2Config(vision_config=NAFLEX_VISION, text_config=tcfg)), seed)


def _convert_and_load(hf_dir: Path, out_dir: Path, precision: str = "fp32"):
    kind, config, params, summary = S.convert_checkpoint(hf_dir)
    save_converted(out_dir, kind, config, params, source={"checkpoint": str(hf_dir)})
    return load_backbone(out_dir, precision=precision), summary


def _ids(seed: int, b: int, t: int, vocab: int = TEXT["vocab_size"]) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, vocab, (b, t)).astype(np.int64)


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """{variant: (hf model, hf folder, loaded backbone, summary)} for a FixRes and a NaFlex full model."""
    root = tmp_path_factory.mktemp("text")
    out = {}
    for i, variant in enumerate(("fixres", "naflex")):
        hf = _hf_full(variant, seed=20 + i)
        hf.save_pretrained(root / variant)
        bb, summary = _convert_and_load(root / variant, root / f"{variant}-jax")
        out[variant] = hf, root / variant, bb, summary
    return out


# --------------------------------------------------------------------------------------------- configs


def test_text_config_defaults_are_transformers_class_defaults():
    for theirs in (HFSiglipTextConfig(), HFSiglip2TextConfig()):
        ours = S.SiglipTextConfig()
        for f in ours.__dataclass_fields__:
            assert getattr(ours, f) == getattr(theirs, f), f
    assert S.SiglipTextConfig(hidden_size=64).projection_size == 64  # None -> hidden_size, as in transformers
    assert S.text_config_from_dict({"hidden_size": 64, "num_attention_heads": 4, "projection_size": 32, "pad_token_id": 1}).projection_size == 32


def test_real_text_configurations_shapes_without_running():
    """SigLIP 1 B/16, SigLIP2 B/16 (FixRes and NaFlex share the text tower) and So400m text towers: our parameter
    table == transformers' (meta device, nothing allocated) through the converter's own table, and the
    forward's output shapes via jax.eval_shape."""
    so400m = dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                  vocab_size=256000)
    cases = [(dict(), 110e6), (dict(vocab_size=256000), 282e6), (so400m, 708e6)]
    for text, approx in cases:
        cfg = S.text_config_from_dict(text)
        with torch.device("meta"):
            hf = SiglipTextModel(HFSiglipTextConfig(**text))
        rule = S._model_rule("siglip")
        hf_shapes = {}
        for k, v in hf.state_dict().items():
            path, fn = rule("text_model." + k)
            hf_shapes[path] = tuple(fn(np.broadcast_to(np.float32(0), tuple(v.shape))).shape)
        want = {k: v for k, v in S.model_param_shapes(S.SiglipVisionConfig(), cfg).items()
                if k.startswith("text_model/")}
        assert hf_shapes == want, text
        n = sum(math.prod(s) for s in hf_shapes.values())
        assert abs(n - approx) / approx < 0.02, (text, n)
        spec = jax.tree_util.tree_map(lambda p: jax.ShapeDtypeStruct(p.shape, jnp.float32), S.text_param_spec(cfg),
                                      is_leaf=lambda p: isinstance(p, S.nn.Param))
        last, pooled = jax.eval_shape(lambda p, i: S._text_tower(p, cfg, i, None), spec,
                                      jax.ShapeDtypeStruct((2, 64), jnp.int32))
        assert last.shape == (2, 64, cfg.hidden_size) and pooled.shape == (2, cfg.projection_size)


# ---------------------------------------------------------------------------------------------- parity


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_text_modules_match_transformers(folders, seed):
    hf, _, bb, _ = folders["fixres"]
    tm, cfg, params = hf.text_model, bb.text.config, bb.text.params
    ids = _ids(seed, 2, 64)
    hidden = np.random.default_rng(seed).standard_normal((2, 64, 48)).astype(np.float32)
    mask = np.ones((2, 64), bool)
    mask[0, 40:] = False
    add_mask = (1.0 - _t(mask).float())[:, None, None, :] * torch.finfo(torch.float32).min
    with torch.no_grad():
        ref_emb = tm.embeddings(input_ids=_t(ids)).numpy()
        ref_layer = tm.encoder.layers[1](_t(hidden), None).numpy()
        ref_masked = tm.encoder.layers[1](_t(hidden), add_mask).numpy()
        ref_head = tm.head(_t(hidden[:, -1])).numpy()
    jit = lambda f: jax.jit(f, static_argnums=1)  # noqa: E731
    layer = params["encoder"]["layers"][1]
    assert rel_err(jit(S.embed_text)(params, cfg, ids), ref_emb) <= 1e-5
    assert rel_err(jit(S.encoder_layer)(layer, cfg, hidden), ref_layer) <= 1e-5
    assert rel_err(jit(S.encoder_layer)(layer, cfg, hidden, jnp.asarray(mask)), ref_masked) <= 1e-5
    assert rel_err(S.nn.dense(params["head"], hidden[:, -1]), ref_head) <= 1e-5


@pytest.mark.parametrize("variant", ["fixres", "naflex"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_encode_text_matches_transformers(folders, variant, seed):
    """64 tokens (padding="max_length", no mask: how SigLIP is used) and 9 tokens; pooled and hidden states."""
    hf, _, bb, _ = folders[variant]
    for b, t in [(3, 64), (2, 9)]:
        ids = _ids(100 * seed + t, b, t)
        with torch.no_grad():
            ref = hf.text_model(input_ids=_t(ids))
        pooled = bb.encode_text(ids)
        assert pooled.shape == (b, 32) and pooled.dtype == np.float32
        assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-4, (b, t)
        last, pooled_c = S.apply_text(bb.text.params, bb.text.config, ids)  # the checkpoint-shaped (unrolled) tree
        assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-4
        assert rel_err(pooled_c, ref.pooler_output.numpy()) <= 1e-4
        with torch.no_grad():
            feats = hf.get_text_features(input_ids=_t(ids))
        feats = getattr(feats, "pooler_output", feats)
        assert rel_err(pooled, feats.numpy()) <= 1e-4


@pytest.mark.parametrize("variant", ["fixres", "naflex"])
@pytest.mark.parametrize("seed", [0, 1])
def test_encode_text_with_attention_mask_matches_transformers(folders, variant, seed):
    """transformers hides padded keys (a bidirectional mask) and still pools the last position; so do we."""
    hf, _, bb, _ = folders[variant]
    ids = _ids(seed, 3, 64)
    mask = np.ones((3, 64), np.int64)
    mask[0, 10:] = 0
    mask[1, 50:] = 0
    with torch.no_grad():
        ref = hf.text_model(input_ids=_t(ids), attention_mask=_t(mask)).pooler_output.numpy()
        unmasked = hf.text_model(input_ids=_t(ids)).pooler_output.numpy()
    assert rel_err(ref, unmasked) > 1e-2  # the mask changes the result
    assert rel_err(bb.encode_text(ids, mask), ref) <= 1e-4
    assert rel_err(bb.encode_text(ids, mask.astype(bool)), ref) <= 1e-4
    assert rel_err(bb.encode_text(ids, np.ones_like(mask)), unmasked) <= 1e-4


@pytest.mark.parametrize("variant", ["fixres", "naflex"])
@pytest.mark.parametrize("seed", [0, 1])
def test_logits_per_text_match_full_model(folders, variant, seed):
    """``logits_per_text`` of our two towers == ``SiglipModel(input_ids, pixel_values).logits_per_text``."""
    hf, _, bb, _ = folders[variant]
    rng = np.random.default_rng(50 + seed)
    ids = _ids(60 + seed, 4, 64)
    if variant == "fixres":
        pixels = rng.uniform(-1, 1, (3, 32, 32, 3)).astype(np.float32)
        with torch.no_grad():
            ref = hf(input_ids=_t(ids), pixel_values=_t(pixels.transpose(0, 3, 1, 2)))
        _, image = S.apply(bb.params, bb.config, pixels)
    else:
        patches = rng.uniform(-1, 1, (3, 16, 48)).astype(np.float32)
        shapes = np.array([[4, 4], [2, 6], [3, 3]])
        mask = np.zeros((3, 16), np.int64)
        for i, (h, w) in enumerate(shapes):
            mask[i, : h * w] = 1
        with torch.no_grad():
            ref = hf(input_ids=_t(ids), pixel_values=_t(patches), pixel_attention_mask=_t(mask),
                     spatial_shapes=_t(shapes))
        _, image = S.apply_naflex(bb.params, bb.config, patches, shapes, mask)
    assert bb.logit_scale == pytest.approx(float(hf.logit_scale.detach()), rel=1e-7)
    assert bb.logit_bias == pytest.approx(float(hf.logit_bias.detach()), rel=1e-7)
    assert bb.logit_scale != 0 and bb.logit_bias != 0
    logits = bb.logits_per_text(bb.encode_text(ids), image)
    assert logits.shape == (4, 3)
    assert rel_err(logits, ref.logits_per_text.numpy()) <= 1e-4
    assert rel_err(logits.T, ref.logits_per_image.numpy()) <= 1e-4


def test_bf16_text_tower_against_fp32(folders, tmp_path):
    """bf16 matrices (the token table stays fp32): measured against fp32, not assumed."""
    _, hf_dir, bb, _ = folders["fixres"]
    bf, _ = _convert_and_load(hf_dir, tmp_path / "bf16", precision="bf16")
    assert bf.text.prepared["embeddings"]["token_embedding"]["weight"].dtype == jnp.float32
    assert bf.text.prepared["head"]["weight"].dtype == jnp.bfloat16
    ids = _ids(7, 4, 64)
    assert rel_err(bf.encode_text(ids), bb.encode_text(ids)) <= 3e-2


# ------------------------------------------------------------------------------------------ conversion


def test_conversion_summary_folder_and_cli(folders, tmp_path, capsys):
    for variant, kind in (("fixres", "siglip"), ("naflex", "siglip2")):
        hf, hf_dir, bb, summary = folders[variant]
        sd = hf.state_dict()
        text = {k: v for k, v in sd.items() if k.startswith("text_model.")}
        assert summary["kind"] == kind and summary["ignored"] == []
        assert summary["tensors"] == len(sd) and summary["text_tensors"] == len(text)
        assert summary["parameters"] == sum(v.numel() for v in sd.values())
        assert summary["text_parameters"] == sum(v.numel() for v in text.values())
        assert bb.text.num_params == summary["text_parameters"] + 2
        assert bb.num_params == sum(v.numel() for k, v in sd.items() if k.startswith("vision_model."))
        fields = S.SiglipTextConfig.__dataclass_fields__
        assert bb.text.config == S.SiglipTextConfig(**{k: TEXT[k] for k in fields if k in TEXT})
        _, config, params, _ = load_converted(bb.path)
        assert config["text_config"] == S.text_config_to_dict(bb.text.config)
        # the tree mirrors the checkpoint: text_model/<HF key with / for .>, linears transposed
        flat = flatten(params)
        np.testing.assert_array_equal(flat["text_model/head/weight"], sd["text_model.head.weight"].numpy().T)
        np.testing.assert_array_equal(flat["text_model/embeddings/token_embedding/weight"],
                                      sd["text_model.embeddings.token_embedding.weight"].numpy())
        np.testing.assert_array_equal(flat["logit_scale"], sd["logit_scale"].numpy())
        assert "text=SiglipText(D=48, layers=2, vocab=97, positions=64, pooled=32" in repr(bb)
    # The command line converts the text tower too and says so.
    out = tmp_path / "cli"
    assert convert_main(["siglip2", "--checkpoint", str(folders["naflex"][1]), "--out", str(out)]) == 0
    line = capsys.readouterr().out
    assert f"text tower: {folders['naflex'][3]['text_tensors']} tensors" in line
    assert "logit_scale" in line and str(out) in line
    ids = _ids(3, 2, 64)
    assert rel_err(load_backbone(out).encode_text(ids), folders["naflex"][2].encode_text(ids)) == 0


def test_vision_only_folders_have_no_text_tower(tmp_path):
    hf = _randomise(SiglipVisionModel(HFSiglipVisionConfig(**FIXRES_VISION)), 5)
    hf.save_pretrained(tmp_path / "hf")
    bb, summary = _convert_and_load(tmp_path / "hf", tmp_path / "jax")
    assert summary["ignored"] == [] and "text" not in summary and S.read_hf_text_config(tmp_path / "hf") is None
    assert "text_config" not in load_converted(tmp_path / "jax")[1]
    assert bb.text is None and bb.logit_scale is None and bb.logit_bias is None and "text=" not in repr(bb)
    with pytest.raises(BackboneError, match="vision-only checkpoint.*no text tower"):
        bb.encode_text(_ids(0, 1, 64))
    with pytest.raises(BackboneError, match="no text tower"):
        bb.logits_per_text(np.ones((1, 32)), np.ones((1, 32)))


def test_sparse_text_config_fills_defaults(folders, tmp_path):
    """A hub config names few keys: the text tower's others are transformers' class defaults (64 positions,
    projection = width); a text_config that does not fit the tensors fails naming the tensor."""
    hf_dir = folders["fixres"][1]
    folder = tmp_path / "sparse"
    shutil.copytree(hf_dir, folder)
    top = json.loads((folder / "config.json").read_text())
    sparse = {k: TEXT[k] for k in ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                                   "num_attention_heads", "projection_size")}
    (folder / "config.json").write_text(json.dumps(dict(top, text_config=sparse)))
    assert S.read_hf_text_config(folder) == folders["fixres"][2].text.config
    del top["text_config"]  # SiglipConfig's defaults: a B/16 text tower of width 768
    (folder / "config.json").write_text(json.dumps(top))
    assert S.read_hf_text_config(folder) == S.SiglipTextConfig()
    with pytest.raises(CheckpointError, match=r"model\.safetensors: tensor text_model\.embeddings\.position_embedding"
                                              r"\.weight has shape \(64, 48\).*needs \(64, 768\)"):
        S.convert_checkpoint(folder)


# ---------------------------------------------------------------------------------------------- errors


def _edited(src: Path, dst: Path, edit) -> Path:
    shutil.copytree(src, dst)
    sd = load_file(dst / "model.safetensors")
    edit(sd)
    save_file(sd, dst / "model.safetensors", metadata={"format": "pt"})
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda sd: sd.pop("text_model.encoder.layers.1.mlp.fc2.bias"),
     r"missing tensor for text_model/encoder/layers/1/mlp/fc2/bias \(48,\)"),
    (lambda sd: sd.pop("text_model.head.weight"), r"missing tensor for text_model/head/weight \(48, 32\)"),
    (lambda sd: sd.pop("logit_bias"), r"missing tensor for logit_bias \(1,\)"),
    (lambda sd: sd.update({"text_model.head.weight": np.ones((32, 40), np.float32)}),
     r"tensor text_model\.head\.weight has shape \(32, 40\).*needs \(48, 32\)"),
    (lambda sd: sd.update({"logit_scale": np.ones((), np.float32)}), r"tensor logit_scale has shape \(\).*needs \(1,\)"),
    (lambda sd: sd.update({"text_model.encoder.layers.0.extra.weight": np.ones(2, np.float32)}),
     r"unexpected tensor text_model\.encoder\.layers\.0\.extra\.weight"),
    (lambda sd: sd.update({"text_model.encoder.layers.2.mlp.fc1.bias": np.ones(96, np.float32)}),
     r"tensor text_model\.encoder\.layers\.2\.mlp\.fc1\.bias maps to text_model/encoder/layers/2/mlp/fc1/bias, which this "
     r"model configuration does not have"),
])
def test_error_text_tensors(folders, tmp_path, edit, message):
    """A full model's folder converts the text tower completely or fails naming the file and the tensor."""
    folder = _edited(folders["naflex"][1], tmp_path / "m", edit)
    with pytest.raises(CheckpointError, match=r"m/model\.safetensors: " + message):
        S.convert_checkpoint(folder)


def test_error_bad_text_configs(folders, tmp_path):
    folder = tmp_path / "m"
    shutil.copytree(folders["fixres"][1], folder)
    top = json.loads((folder / "config.json").read_text())
    for text, pattern in [
        (dict(TEXT, hidden_size=50), r"\(text_config\): hidden_size 50 is not divisible by num_attention_heads 3"),
        (dict(TEXT, hidden_act="swish"), r"\(text_config\): hidden_act 'swish' is not supported"),
        (dict(TEXT, projection_size=0), r"\(text_config\): projection_size must be a positive integer"),
        ([1, 2], r"\(text_config\): the text config must be a JSON object"),
    ]:
        (folder / "config.json").write_text(json.dumps(dict(top, text_config=text)))
        with pytest.raises(CheckpointError, match=r"m/config\.json " + pattern):
            S.convert_checkpoint(folder)


def test_error_converted_folder_text_mismatch(folders, tmp_path):
    _, hf_dir, _, _ = folders["fixres"]
    kind, config, params, _ = S.convert_checkpoint(hf_dir)
    vision_config = {k: v for k, v in config.items() if k != "text_config"}
    save_converted(tmp_path / "no-config", kind, vision_config, params)  # text tensors, no text_config
    with pytest.raises(CheckpointError, match=r"no-config/params\.safetensors: unexpected tensor logit_bias"):
        load_backbone(tmp_path / "no-config")
    vision = {k: v for k, v in params.items() if k not in S.TEXT_KEYS}
    save_converted(tmp_path / "no-text", kind, config, vision)  # a text_config, no text tensors
    with pytest.raises(CheckpointError, match=r"no-text/params\.safetensors: missing tensor logit_bias"):
        load_backbone(tmp_path / "no-text")
    flat = flatten(params)
    flat["text_model/final_layer_norm/bias"] = flat["text_model/final_layer_norm/bias"][:5]
    save_converted(tmp_path / "shape", kind, config, flat)
    with pytest.raises(CheckpointError, match=r"shape/params\.safetensors: tensor text_model/final_layer_norm/bias has "
                                              r"shape \(5,\) but the text_config needs \(48,\)"):
        load_backbone(tmp_path / "shape")


def test_error_token_ids(folders):
    bb = folders["fixres"][2]
    ids = _ids(0, 2, 64)
    cases = [
        (lambda: bb.encode_text(ids.astype(np.float32)), r"token ids must be integers \[B, T\]"),
        (lambda: bb.encode_text(np.zeros((2, 0), np.int64)), r"token ids must be integers"),
        (lambda: bb.encode_text(_ids(0, 1, 65)), r"65 tokens per text.*max_position_embeddings 64"),
        (lambda: bb.encode_text(np.full((1, 64), 97)), r"token id 97 is outside the vocabulary \(vocab_size 97\)"),
        (lambda: bb.encode_text(np.full((1, 64), -1)), r"token id -1 is outside"),
        (lambda: bb.encode_text(ids, np.ones((2, 63), np.int64)), r"attention_mask must be .* shaped like the ids"),
        (lambda: bb.encode_text(ids, np.full((2, 64), 2)), r"only 0 \(padding\) and 1"),
        (lambda: bb.encode_text(ids, np.stack([np.ones(64), np.zeros(64)]).astype(np.int64)), r"no real token"),
    ]
    for call, pattern in cases:
        with pytest.raises(S.TokenError, match=pattern):
            call()
    assert issubclass(S.TokenError, JaxAdapterError)
    assert bb.encode_text(ids[0]).shape == (1, 32)  # one text: [T] reads as [1, T]
