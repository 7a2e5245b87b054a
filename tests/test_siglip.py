"""SigLIP / SigLIP2 towers against transformers: converted hub-layout folders, module and model parity, errors.

References are random transformers models (real B/16 widths, 1-2 layers) saved with ``save_pretrained`` in
the layouts the hub uses, converted with ``convert_checkpoint`` + ``save_converted`` and loaded back with
``load_backbone``; every comparison is on the same random inputs.
"""

from __future__ import annotations

import ast
import json
import math
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F
import transformers
from conftest import rel_err
from safetensors.numpy import load_file, save_file
from transformers import (
    Siglip2Config,
    Siglip2Model,
    Siglip2VisionModel,
    SiglipConfig,
    SiglipModel,
    SiglipVisionModel,
)
from transformers import Siglip2VisionConfig as HFSiglip2VisionConfig
from transformers import SiglipVisionConfig as HFSiglipVisionConfig

from jaxadapter import load_backbone
from jaxadapter.backbones import siglip as S
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.errors import CheckpointError
from jaxadapter.utils import flatten

TINY_TEXT = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, vocab_size=64,
                 bos_token_id=1, eos_token_id=2, pad_token_id=0)


# --------------------------------------------------------------------------------------------- helpers


def _randomise(model: torch.nn.Module, seed: int, scale: float = 0.01, copied=("probe",)) -> torch.nn.Module:
    """HF zeroes biases and sets norms to 1; make every tensor random and non-zero so the tests can fail. A tensor
    whose name ends with one of ``copied`` (or starts with it, for a name ending in ``_``) is pure noise; other
    weights get ``scale`` times noise added."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if any(name.startswith(c) if c.endswith("_") else name.endswith(c) for c in copied):
                p.copy_(noise)
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * noise)
            elif name.endswith("bias"):
                p.copy_(0.1 * noise)
            else:
                p.add_(scale * noise)
    return model.eval()


def _hf_fixres(layers: int, seed: int, full: bool = False, **vision):
    torch.manual_seed(seed)
    vcfg = dict(num_hidden_layers=layers, **vision)
    if full:
        return _randomise(SiglipModel(SiglipConfig(vision_config=vcfg, text_config=TINY_TEXT)), seed)
    return _randomise(SiglipVisionModel(HFSiglipVisionConfig(**vcfg)), seed)


def _hf_naflex(layers: int, seed: int, full: bool = False, **vision):
    torch.manual_seed(seed)
    vcfg = dict(num_hidden_layers=layers, **vision)
    if full:
        return _randomise(Siglip2Model(Siglip2Config(vision_config=vcfg, text_config=TINY_TEXT)), seed)
    return _randomise(Siglip2VisionModel(HFSiglip2VisionConfig(**vcfg)), seed)


def _convert_and_load(hf_dir: Path, out_dir: Path):
    kind, config, params, summary = S.convert_checkpoint(hf_dir)
    save_converted(out_dir, kind, config, params, source={"checkpoint": str(hf_dir)})
    return load_backbone(out_dir), summary


def _vision(model):
    return model.vision_model if hasattr(model, "vision_model") else model


def _save_pytorch_bin(model, folder: Path):
    """Old hub layout: config.json + pytorch_model.bin (transformers 5 only writes safetensors itself)."""
    model.save_pretrained(folder)
    (folder / "model.safetensors").unlink()
    torch.save(model.state_dict(), folder / "pytorch_model.bin")


def _prefix_keys(folder: Path, prefix: str = "vision_model."):
    """Hub layout of a vision tower saved by transformers 4: every key under ``vision_model.``."""
    path = folder / "model.safetensors"
    sd = load_file(path)
    save_file({prefix + k: v for k, v in sd.items()}, path, metadata={"format": "pt"})


def _hf_source_functions(*names):
    """Pure helpers from HF's SigLIP2 image processor, taken from its source (the module itself needs torchvision)."""
    path = Path(transformers.__file__).parent / "models" / "siglip2" / "image_processing_siglip2.py"
    tree = ast.parse(path.read_text())
    ns = {"torch": torch, "math": math}
    nodes = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in names]
    assert sorted(n.name for n in nodes) == sorted(names)
    for n in nodes:
        n.returns = None
        for a in n.args.args:
            a.annotation = None
    exec(compile(ast.Module(body=nodes, type_ignores=[]), str(path), "exec"), ns)
    return [ns[n] for n in names]


def _jit(fn):
    return jax.jit(fn, static_argnums=1)


def _t(x):
    return torch.from_numpy(np.ascontiguousarray(x))


def _naflex_batch(cfg: S.Siglip2VisionConfig, max_num_patches: int, seed: int):
    """Three images of different aspect ratios, processed one by one and padded to one batch."""
    rng = np.random.default_rng(seed)
    parts = [S.preprocess_naflex(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), cfg, max_num_patches)
             for h, w in [(40, 100), (64, 64), (90, 30)]]
    patches, shapes, mask = (np.concatenate(x) for x in zip(*parts))
    assert len(set(map(tuple, shapes))) == 3 and mask.sum(1).min() < max_num_patches  # really padded, really mixed
    return patches, shapes, mask


# -------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def fixres(tmp_path_factory):
    """SiglipModel (both towers, ``vision_model.`` prefix, one safetensors file), B/16 widths, 2 layers."""
    root = tmp_path_factory.mktemp("fixres")
    hf = _hf_fixres(layers=2, seed=0, full=True)
    hf.save_pretrained(root / "hf")
    bb, summary = _convert_and_load(root / "hf", root / "jax")
    return hf, bb, summary


@pytest.fixture(scope="module")
def naflex(tmp_path_factory):
    """Siglip2VisionModel (no prefix), B/16 widths, 2 layers, 16x16 position grid."""
    root = tmp_path_factory.mktemp("naflex")
    hf = _hf_naflex(layers=2, seed=1)
    hf.save_pretrained(root / "hf")
    bb, summary = _convert_and_load(root / "hf", root / "jax")
    return hf, bb, summary


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory):
    """A small SiglipModel folder for the error cases (speed, not realism)."""
    root = tmp_path_factory.mktemp("tiny")
    hf = _hf_fixres(layers=1, seed=3, full=True, hidden_size=32, intermediate_size=64, num_attention_heads=2,
                    image_size=32, patch_size=16)
    hf.save_pretrained(root / "hf")
    return root / "hf"


# ---------------------------------------------------------------------------------------------- FixRes


def test_fixres_conversion_summary(fixres):
    hf, bb, summary = fixres
    sd = hf.state_dict()
    vision = {k: v for k, v in sd.items() if k.startswith("vision_model.")}
    assert summary["kind"] == "siglip" and summary["model_type"] == "siglip"
    # a full model converts both towers and the logit scalars (tests/test_siglip_text.py); nothing is ignored
    assert summary["tensors"] == len(sd) and summary["ignored"] == []
    assert summary["tensors"] - summary["text_tensors"] - 2 == len(vision)
    assert bb.num_params == sum(v.numel() for v in vision.values())
    assert summary["parameters"] - summary["text_parameters"] - 2 == bb.num_params
    assert bb.text is not None and bb.logit_scale == float(sd["logit_scale"][0])
    assert bb.kind == "siglip" and bb.feature_dim == 768 and bb.input_size == (224, 224)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixres_modules_match_transformers(fixres, seed):
    hf, bb, _ = fixres
    vm, cfg, params = _vision(hf), bb.config, bb.params
    rng = np.random.default_rng(seed)
    pixels = rng.uniform(-1, 1, (2, 224, 224, 3)).astype(np.float32)
    hidden = rng.standard_normal((2, 196, 768)).astype(np.float32)
    with torch.no_grad():
        ref_emb = vm.embeddings(_t(pixels.transpose(0, 3, 1, 2))).numpy()
        ref_layer = vm.encoder.layers[1](_t(hidden), None).numpy()
        ref_head = vm.head(_t(hidden)).numpy()
    assert rel_err(_jit(S.embed_fixres)(params, cfg, pixels), ref_emb) <= 1e-5
    assert rel_err(_jit(S.encoder_layer)(params["encoder"]["layers"][1], cfg, hidden), ref_layer) <= 1e-5
    assert rel_err(_jit(S.map_head)(params["head"], cfg, hidden), ref_head) <= 1e-5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fixres_model_matches_transformers(fixres, seed):
    hf, bb, _ = fixres
    pixels = np.random.default_rng(10 + seed).uniform(-1, 1, (2, 224, 224, 3)).astype(np.float32)
    with torch.no_grad():
        ref = _vision(hf)(pixel_values=_t(pixels.transpose(0, 3, 1, 2)))
    last, pooled = S.apply(bb.params, bb.config, pixels)
    assert last.shape == (2, 196, 768) and pooled.shape == (2, 768)
    assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-4
    assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-4
    # The prepared (stacked, scanned, fused q/k/v) layout the backbone runs computes the same.
    last_p, pooled_p = S.apply(bb.prepared, bb.config, pixels)
    assert rel_err(pooled_p, ref.pooler_output.numpy()) <= 1e-4 and rel_err(last_p, last) <= 1e-5


def test_vision_tower_hub_layouts(tmp_path):
    """One SiglipVisionModel saved as: sharded safetensors, pytorch_model.bin, and transformers-4 prefixed keys."""
    hf = _hf_fixres(layers=1, seed=4)
    hf.save_pretrained(tmp_path / "sharded", max_shard_size="20MB")
    assert (tmp_path / "sharded" / "model.safetensors.index.json").is_file()
    assert len(list((tmp_path / "sharded").glob("model-*.safetensors"))) > 1
    _save_pytorch_bin(hf, tmp_path / "bin")
    hf.save_pretrained(tmp_path / "prefixed")
    _prefix_keys(tmp_path / "prefixed")

    pixels = np.random.default_rng(5).uniform(-1, 1, (2, 224, 224, 3)).astype(np.float32)
    with torch.no_grad():
        ref = hf(pixel_values=_t(pixels.transpose(0, 3, 1, 2)))
    flats = []
    for layout in ("sharded", "bin", "prefixed"):
        bb, summary = _convert_and_load(tmp_path / layout, tmp_path / f"{layout}-jax")
        assert summary["ignored"] == []
        last, pooled = S.apply(bb.params, bb.config, pixels)
        assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-4, layout
        assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-4, layout
        flats.append(flatten(S.convert_checkpoint(tmp_path / layout)[2]))
    for other in flats[1:]:
        assert other.keys() == flats[0].keys()
        assert all(np.array_equal(other[k], flats[0][k]) for k in flats[0])


def test_fixres_image_size_not_a_multiple_of_patch(tmp_path):
    """Like So400m/14-384 (384 = 27*14 + 6): the stride-p conv drops the last pixels; so must we."""
    hf = _hf_fixres(layers=1, seed=11, hidden_size=64, intermediate_size=128, num_attention_heads=2,
                    image_size=40, patch_size=16)
    hf.save_pretrained(tmp_path / "hf")
    bb, _ = _convert_and_load(tmp_path / "hf", tmp_path / "jax")
    pixels = np.random.default_rng(12).uniform(-1, 1, (3, 40, 40, 3)).astype(np.float32)
    with torch.no_grad():
        ref = hf(pixel_values=_t(pixels.transpose(0, 3, 1, 2)))
    last, pooled = S.apply(bb.params, bb.config, pixels)
    assert last.shape == (3, 4, 64)
    assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-5
    assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-5


# ---------------------------------------------------------------------------------------------- NaFlex


def test_position_resize_matches_torch_interpolate():
    """Our per-axis weights == F.interpolate(bilinear, antialias=True, align_corners=False), up and down."""
    grid, d = 16, 8
    pos = np.random.default_rng(0).standard_normal((grid * grid, d)).astype(np.float32)
    pos_t = _t(pos).reshape(grid, grid, d).permute(2, 0, 1)[None]
    for h, w in [(5, 12), (16, 16), (20, 7), (1, 1), (32, 40), (3, 30), (12, 21)]:
        ref = F.interpolate(pos_t, size=(h, w), mode="bilinear", antialias=True, align_corners=False)
        ref = ref[0].reshape(d, h * w).T.numpy()
        m = S.position_resize_weights(np.array([[h, w]]), grid, h * w + 3)[0]
        assert rel_err(m[: h * w] @ pos, ref) <= 1e-5, (h, w)
        assert np.array_equal(m[h * w :], np.broadcast_to(m[0], (3, grid * grid)))  # padding rows repeat row 0


def test_naflex_size_and_patchify_match_hf_processor():
    hf_size, hf_patches, hf_pad = _hf_source_functions(
        "get_image_size_for_max_num_patches", "convert_image_to_patches", "pad_along_first_dim")
    for h, w in [(360, 640), (224, 224), (100, 30), (17, 1000), (1, 1), (480, 640)]:
        for mnp in (64, 256, 1024):
            assert S.naflex_size(h, w, 16, mnp) == tuple(hf_size(h, w, 16, mnp)), (h, w, mnp)
    cfg = S.Siglip2VisionConfig(patch_size=4)
    image = np.random.default_rng(1).integers(0, 256, (13, 27, 3), dtype=np.uint8)
    patches, shapes, mask = S.preprocess_naflex(image, cfg, max_num_patches=40)
    th, tw = hf_size(13, 27, 4, 40)
    resized = S.resize_frames(image, th, tw, "bilinear")[0]  # Pillow's, as HF's: tests/test_siglip_preprocess.py
    chw = (_t(resized).permute(2, 0, 1).float() * (1 / 255) - 0.5) / 0.5
    ref_patches, ref_mask = hf_pad(hf_patches(chw, 4), 40)
    assert patches.shape == (1, 40, 48) and tuple(shapes[0]) == (th // 4, tw // 4)
    np.testing.assert_allclose(patches[0], ref_patches.numpy(), atol=1e-6)
    np.testing.assert_array_equal(mask[0], ref_mask.numpy())


@pytest.mark.parametrize("seed", [0, 1])
def test_naflex_modules_match_transformers(naflex, seed):
    hf, bb, _ = naflex
    cfg, params = bb.config, bb.params
    patches, shapes, mask = _naflex_batch(cfg, 64, seed)
    hidden = np.random.default_rng(seed).standard_normal((3, 64, 768)).astype(np.float32)
    add_mask = (1.0 - _t(mask).float())[:, None, None, :] * torch.finfo(torch.float32).min
    with torch.no_grad():
        ref_emb = hf.embeddings(_t(patches), _t(shapes)).numpy()
        ref_layer = hf.encoder.layers[0](_t(hidden), add_mask).numpy()
        ref_head = hf.head(_t(hidden), _t(mask)).numpy()
    pos = S.position_resize_weights(shapes, cfg.grid, 64)
    maskj = jnp.asarray(mask.astype(bool))
    assert rel_err(_jit(S.embed_naflex)(params, cfg, patches, pos), ref_emb) <= 1e-5
    assert rel_err(_jit(S.encoder_layer)(params["encoder"]["layers"][0], cfg, hidden, maskj), ref_layer) <= 1e-5
    assert rel_err(_jit(S.map_head)(params["head"], cfg, hidden, maskj), ref_head) <= 1e-5


@pytest.mark.parametrize("seed", [0, 1])
def test_naflex_model_matches_transformers_on_padded_mixed_batch(naflex, seed):
    hf, bb, summary = naflex
    assert summary["kind"] == "siglip2" and bb.input_size == (192, 336)
    patches, shapes, mask = _naflex_batch(bb.config, 64, 10 + seed)
    with torch.no_grad():
        ref = hf(pixel_values=_t(patches), pixel_attention_mask=_t(mask), spatial_shapes=_t(shapes))
    last, pooled = S.apply_naflex(bb.params, bb.config, patches, shapes, mask)
    assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-4  # padded rows included
    assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-4


def test_naflex_full_model_sharded(tmp_path):
    """Siglip2Model (prefix + text tower), sharded safetensors, 1 layer; padding does not change the result."""
    hf = _hf_naflex(layers=1, seed=6, full=True)
    hf.save_pretrained(tmp_path / "hf", max_shard_size="20MB")
    bb, summary = _convert_and_load(tmp_path / "hf", tmp_path / "jax")
    assert summary["ignored"] == [] and summary["text_tensors"] > 0 and bb.text is not None
    patches, shapes, mask = _naflex_batch(bb.config, 64, 7)
    with torch.no_grad():
        ref = hf.vision_model(pixel_values=_t(patches), pixel_attention_mask=_t(mask), spatial_shapes=_t(shapes))
    last, pooled = S.apply_naflex(bb.params, bb.config, patches, shapes, mask)
    assert rel_err(pooled, ref.pooler_output.numpy()) <= 1e-4
    assert rel_err(last, ref.last_hidden_state.numpy()) <= 1e-4
    # The same first image alone, without padding: same embedding.
    n = int(mask[0].sum())
    _, alone = S.apply_naflex(bb.params, bb.config, patches[:1, :n], shapes[:1], mask[:1, :n])
    assert rel_err(alone[0], ref.pooler_output.numpy()[0]) <= 1e-5


# -------------------------------------------------------------------------------------------- backbone


def test_fixres_backbone_encode_stream_hidden(fixres, tmp_path):
    hf, bb, _ = fixres
    frames = np.random.default_rng(0).integers(0, 256, (7, 360, 640, 3), dtype=np.uint8)
    bb.batch_size = 4  # batches of 4 and 3 (padded to 4)
    feats = bb.encode(frames)
    pixels = S.preprocess_fixres(frames, bb.config)
    with torch.no_grad():
        ref = _vision(hf)(pixel_values=_t(pixels.transpose(0, 3, 1, 2))).pooler_output.numpy()
    assert feats.shape == (7, 768) and feats.dtype == np.float32
    assert rel_err(feats, ref) <= 1e-4
    stream = bb.stream()
    chunked = np.concatenate([stream.encode(frames[:3]), stream.encode(frames[3:])])  # 3+4 frames: 4, 4, 4 compiled
    assert rel_err(chunked, feats) <= 1e-6
    hidden = bb.hidden_states(frames[:2])
    assert hidden.shape == (2, 196, 768)
    assert rel_err(hidden, np.asarray(S.apply(bb.params, bb.config, pixels[:2])[0])) <= 1e-5
    with pytest.raises(S.FrameError, match=r"uint8 RGB \[T, H, W, 3\].*float32"):
        bb.encode(frames.astype(np.float32))
    with pytest.raises(S.FrameError, match=r"\[B, 224, 224, 3\].*\(1, 64, 64, 3\)"):
        S.apply(bb.params, bb.config, np.zeros((1, 64, 64, 3), np.float32))


def test_backbone_identity_and_params_round_trip(fixres, tmp_path):
    _, bb, _ = fixres
    again = load_backbone(bb.path)
    assert again.identity == bb.identity and len(bb.identity) == 16
    flat, flat_again = flatten(bb.params), flatten(again.params)
    assert all(np.array_equal(np.asarray(v), np.asarray(flat_again[k])) for k, v in flat.items())
    changed = {k: np.asarray(v) for k, v in flat.items()}
    changed["encoder/layers/1/mlp/fc2/bias"] = changed["encoder/layers/1/mlp/fc2/bias"] + 1e-3
    save_converted(tmp_path / "changed", "siglip", S.config_to_dict(bb.config), changed)
    assert load_backbone(tmp_path / "changed").identity != bb.identity


def test_naflex_backbone_encode(naflex):
    hf, bb, _ = naflex
    frames = np.random.default_rng(2).integers(0, 256, (3, 360, 640, 3), dtype=np.uint8)
    feats = bb.encode(frames)
    patches, shapes, mask = S.preprocess_naflex(frames, bb.config)  # padded to 256 like HF's processor
    assert tuple(shapes[0]) == (12, 21) and mask.sum(1).tolist() == [252] * 3
    with torch.no_grad():
        ref = hf(pixel_values=_t(patches), pixel_attention_mask=_t(mask), spatial_shapes=_t(shapes)).pooler_output
    assert feats.shape == (3, 768)
    assert rel_err(feats, ref.numpy()) <= 1e-4


def test_random_demo_backbone():
    bb = S.SiglipBackbone.random()
    cfg = S.demo_config()
    assert (cfg.image_size, cfg.patch_size, cfg.hidden_size, cfg.num_hidden_layers) == (96, 16, 192, 3)
    feats = bb.encode(np.random.default_rng(0).integers(0, 256, (5, 360, 640, 3), dtype=np.uint8))
    assert feats.shape == (5, 192) and np.isfinite(feats).all() and feats.std() > 0
    assert bb.num_params == sum(math.prod(s) for s in S.param_shapes(cfg).values())
    shapes = {k: tuple(v.shape) for k, v in flatten(S.init(jax.random.PRNGKey(0), cfg)).items()}
    assert shapes == S.param_shapes(cfg)


# --------------------------------------------------------------------------------------------- configs


def test_defaults_are_transformers_class_defaults():
    for ours, theirs in [(S.SiglipVisionConfig(), HFSiglipVisionConfig()), (S.Siglip2VisionConfig(), HFSiglip2VisionConfig())]:
        for f in ours.__dataclass_fields__:
            if f != "max_num_patches":
                assert getattr(ours, f) == getattr(theirs, f), f


def test_sparse_hub_configs_fill_defaults(tmp_path):
    """Hub config.json files name only a few keys; the rest are transformers' defaults."""
    hf = _hf_fixres(layers=1, seed=8, full=True)
    hf.save_pretrained(tmp_path / "full")
    (tmp_path / "full" / "config.json").write_text(json.dumps(
        {"architectures": ["SiglipModel"], "model_type": "siglip", "text_config": TINY_TEXT,
         "vision_config": {"num_hidden_layers": 1}}))
    kind, config, params, _ = S.convert_checkpoint(tmp_path / "full")
    assert config.pop("text_config")["max_position_embeddings"] == 64  # a class default (tests/test_siglip_text.py)
    pre = config.pop("preprocessing")
    assert config.pop("preprocessing_from").startswith("no preprocessor_config.json")
    assert kind == "siglip" and config == S.config_to_dict(S.SiglipVisionConfig(num_hidden_layers=1))
    assert pre == S.default_preprocessing(S.SiglipVisionConfig()).to_dict()  # the class defaults

    hf2 = _hf_naflex(layers=1, seed=9)
    hf2.save_pretrained(tmp_path / "vision")
    (tmp_path / "vision" / "config.json").write_text(json.dumps({"model_type": "siglip2_vision_model", "num_hidden_layers": 1}))
    (tmp_path / "vision" / "preprocessor_config.json").write_text(json.dumps({"max_num_patches": 576, "patch_size": 16}))
    bb, _ = _convert_and_load(tmp_path / "vision", tmp_path / "vision-jax")
    assert bb.config == S.Siglip2VisionConfig(num_hidden_layers=1, max_num_patches=576)
    assert bb.input_size == (288, 512)


def test_real_configurations_shapes_without_running():
    """L/16-256, So400m/14-384, B/32-256 and NaFlex So400m: parameter table == transformers' (on the meta
    device, nothing allocated) and the forward's output shapes via jax.eval_shape."""
    so400m = dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16)
    cases = [
        ("siglip", dict(hidden_size=1024, intermediate_size=4096, num_hidden_layers=24, num_attention_heads=16,
                        image_size=256, patch_size=16), 316e6),
        ("siglip", dict(so400m, image_size=384, patch_size=14), 428e6),
        ("siglip", dict(image_size=256, patch_size=32), 94e6),
        ("siglip2", dict(so400m, patch_size=16, num_patches=256), 428e6),
    ]
    for kind, vision, approx in cases:
        cfg = S.config_from_dict(kind, vision)
        hf_cls, hf_cfg = (SiglipVisionModel, HFSiglipVisionConfig) if kind == "siglip" else (Siglip2VisionModel, HFSiglip2VisionConfig)
        with torch.device("meta"):
            hf = hf_cls(hf_cfg(**vision))
        rule = S._rule_for(kind)
        hf_shapes = {}
        for k, v in hf.state_dict().items():
            path, fn = rule(k)
            hf_shapes[path] = tuple(fn(np.broadcast_to(np.float32(0), tuple(v.shape))).shape)
        assert hf_shapes == S.param_shapes(cfg), vision
        n = sum(math.prod(s) for s in hf_shapes.values())
        assert abs(n - approx) / approx < 0.02, (vision, n)
        abstract = S.abstract(cfg)
        d = cfg.hidden_size
        if kind == "siglip":
            s = cfg.image_size
            last, pooled = jax.eval_shape(lambda p, x: S.apply(p, cfg, x), abstract, jax.ShapeDtypeStruct((2, s, s, 3), jnp.float32))
            assert last.shape == (2, (s // cfg.patch_size) ** 2, d) and pooled.shape == (2, d)
        else:
            k = cfg.patch_size**2 * 3
            shapes = np.array([[16, 16], [12, 21]])
            last, pooled = jax.eval_shape(lambda p, x, m: S.apply_naflex(p, cfg, x, shapes, m), abstract,
                                          jax.ShapeDtypeStruct((2, 256, k), jnp.float32), jax.ShapeDtypeStruct((2, 256), jnp.int32))
            assert last.shape == (2, 256, d) and pooled.shape == (2, d)


# ---------------------------------------------------------------------------------------------- errors


def _copy(folder: Path, dst: Path) -> Path:
    shutil.copytree(folder, dst)
    return dst


def _edit_weights(folder: Path, edit):
    path = folder / "model.safetensors"
    sd = load_file(path)
    edit(sd)
    save_file(sd, path, metadata={"format": "pt"})


def test_error_missing_tensor(tiny_folder, tmp_path):
    folder = _copy(tiny_folder, tmp_path / "m")
    _edit_weights(folder, lambda sd: sd.pop("vision_model.encoder.layers.0.mlp.fc1.bias"))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: missing tensor for encoder/layers/0/mlp/fc1/bias \(64,\)"):
        S.convert_checkpoint(folder)


def test_error_wrong_shape(tiny_folder, tmp_path):
    folder = _copy(tiny_folder, tmp_path / "m")
    _edit_weights(folder, lambda sd: sd.__setitem__("vision_model.head.probe", np.zeros((1, 1, 31), np.float32)))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: tensor vision_model\.head\.probe has shape \(1, 1, 31\).*needs \(1, 1, 32\)"):
        S.convert_checkpoint(folder)


def test_error_unknown_tensor(tiny_folder, tmp_path):
    folder = _copy(tiny_folder, tmp_path / "m")
    _edit_weights(folder, lambda sd: sd.__setitem__("vision_model.encoder.layers.0.extra.weight", np.ones((2,), np.float32)))
    with pytest.raises(CheckpointError, match=r"model\.safetensors: unexpected tensor vision_model\.encoder\.layers\.0\.extra\.weight"):
        S.convert_checkpoint(folder)


def test_error_corrupt_safetensors(tiny_folder, tmp_path):
    folder = _copy(tiny_folder, tmp_path / "m")
    path = folder / "model.safetensors"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match=r"m/model\.safetensors: corrupt"):
        S.convert_checkpoint(folder)


def test_error_folder_without_weights_or_config(tiny_folder, tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    shutil.copy(tiny_folder / "config.json", folder / "config.json")
    with pytest.raises(CheckpointError, match=r"m: no weights found"):
        S.convert_checkpoint(folder)
    with pytest.raises(CheckpointError, match=r"empty: no config\.json"):
        S.convert_checkpoint(tmp_path / "empty")


def test_error_bad_configs(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    cases = [
        ({"model_type": "clip"}, r"config\.json: model_type 'clip' is not a SigLIP vision model"),
        ({"model_type": "siglip", "vision_config": {"hidden_size": 100, "num_attention_heads": 12}},
         r"config\.json \(vision_config\): hidden_size 100 is not divisible by num_attention_heads 12"),
        ({"model_type": "siglip_vision_model", "hidden_act": "swish"}, r"config\.json: hidden_act 'swish' is not supported"),
        ({"model_type": "siglip2_vision_model", "num_patches": 200}, r"num_patches 200 is not a square"),
        ({"model_type": "siglip_vision_model", "image_size": [224, 256]}, r"image_size \[224, 256\] is not square"),
    ]
    for cfg, pattern in cases:
        (folder / "config.json").write_text(json.dumps(cfg))
        with pytest.raises(CheckpointError, match=pattern):
            S.read_hf_config(folder)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: not valid JSON"):
        S.read_hf_config(folder)


def test_error_converted_folder_mismatch(fixres, tmp_path):
    _, bb, _ = fixres
    flat = {k: np.asarray(v) for k, v in flatten(bb.params).items()}
    flat["post_layernorm/weight"] = flat["post_layernorm/weight"][:10]
    save_converted(tmp_path / "bad", "siglip", S.config_to_dict(bb.config), flat)
    with pytest.raises(CheckpointError, match=r"bad/params\.safetensors: tensor post_layernorm/weight has shape \(10,\).*\(768,\)"):
        load_backbone(tmp_path / "bad")
