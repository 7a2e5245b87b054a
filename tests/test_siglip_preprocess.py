"""From raw game frames, as the reference does it: SigLIP through Hugging Face's own PIL image processor.

SigLIP: tiny random towers are saved with ``save_pretrained`` beside a ``preprocessor_config.json`` written by
the PIL processor itself (``SiglipImageProcessorPil`` / ``Siglip2ImageProcessorPil``, every ``resample`` they
accept); HF's pipeline is that processor loaded back from the folder, then the HF model; ours is
``load_backbone(converted folder).encode`` on the same raw 640x360 uint8 frames
(``tests/reference/game_frames.py``; VPT's counterpart, OpenAI's agent pipeline, is in ``test_vpt.py``). Also:
what the converter records and refuses, and the feature cache refusing features made with the old resize.
"""

from __future__ import annotations

import json
import shutil
import types
import warnings

import numpy as np
import pytest
import torch
import transformers
from conftest import rel_err
from transformers import Siglip2VisionConfig as HFSiglip2VisionConfig
from transformers import Siglip2VisionModel, SiglipVisionModel
from transformers import SiglipVisionConfig as HFSiglipVisionConfig

from jaxadapter import load_backbone
from jaxadapter.backbones import siglip as S
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import features as F
from jaxadapter.data.extract import _preprocessing
from jaxadapter.errors import CacheError, CheckpointError, UnsupportedPreprocessorError
from tests.reference.game_frames import raw_frames

FixResPil = getattr(transformers, "SiglipImageProcessorPil", None) or transformers.SiglipImageProcessor
NaFlexPil = getattr(transformers, "Siglip2ImageProcessorPil", None) or transformers.Siglip2ImageProcessor
RESAMPLES = sorted(S.RESAMPLE)  # PIL's six filters: what the PIL processors accept
TINY = dict(hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=2, patch_size=16)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _randomise(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * noise)
            elif name.endswith("bias") or name.endswith("probe"):
                p.copy_(0.1 * noise if name.endswith("bias") else noise)
            else:
                p.add_(0.02 * noise)
    return model.eval()


def _hf_folder(root, variant: str, seed: int, resample: int, max_num_patches: int = 256):
    """A saved tiny HF vision tower and its PIL processor (``resample``) in ``root/hf-...``; (model, processor)."""
    torch.manual_seed(seed)
    if variant == "fixres":
        model = SiglipVisionModel(HFSiglipVisionConfig(image_size=224, **TINY))
        proc = FixResPil(resample=resample, size={"height": 224, "width": 224})
    else:
        model = Siglip2VisionModel(HFSiglip2VisionConfig(num_patches=256, **TINY))
        proc = NaFlexPil(resample=resample, max_num_patches=max_num_patches, patch_size=16)
    folder = root / f"hf-{variant}-{seed}-{resample}"
    _randomise(model, seed).save_pretrained(folder)
    proc.save_pretrained(folder)
    loaded = (FixResPil if variant == "fixres" else NaFlexPil).from_pretrained(folder)  # HF's own reading
    return model, loaded, folder


def _hf_pooled(model, proc, frames, variant):
    out = proc(images=list(frames), return_tensors="pt")
    with torch.no_grad():
        if variant == "fixres":
            y = model(pixel_values=out["pixel_values"])
        else:
            y = model(pixel_values=out["pixel_values"], pixel_attention_mask=out["pixel_attention_mask"],
                      spatial_shapes=out["spatial_shapes"])
    return y.pooler_output.numpy(), out


def _convert(folder, out):
    kind, config, params, summary = S.convert_checkpoint(folder)
    save_converted(out, kind, config, params, source={"checkpoint": str(folder)})
    return load_backbone(out), summary


# ------------------------------------------------------------------------------- end to end from raw frames


@pytest.mark.parametrize("variant", ["fixres", "naflex"])
@pytest.mark.parametrize("resample", RESAMPLES)
@pytest.mark.parametrize("seed", [0, 1])
def test_raw_frames_match_hf_processor_and_model(tmp_path, variant, resample, seed):
    model, proc, folder = _hf_folder(tmp_path, variant, seed, resample)
    frames = raw_frames(seed)
    want, hf_in = _hf_pooled(model, proc, frames, variant)
    bb, _ = _convert(folder, tmp_path / "jax")
    assert bb.preprocessing.resample == S.RESAMPLE[resample] and bb.frame_size is None
    # The pixels are HF's bit for bit (Pillow's resize, HF's float64 rescale and float32 normalisation) ...
    if variant == "fixres":
        pixels = S.preprocess_fixres(frames, bb.config, bb.preprocessing)
        np.testing.assert_array_equal(pixels, hf_in["pixel_values"].numpy().transpose(0, 2, 3, 1))
    else:
        patches, shapes, mask = S.preprocess_naflex(frames, bb.config, preprocessing=bb.preprocessing)
        np.testing.assert_array_equal(patches, hf_in["pixel_values"].numpy())
        np.testing.assert_array_equal(shapes, hf_in["spatial_shapes"].numpy())
        np.testing.assert_array_equal(mask, hf_in["pixel_attention_mask"].numpy())
    # ... and so is the pooled embedding, per frame.
    got = bb.encode(frames)
    for i in range(len(frames)):
        assert rel_err(got[i], want[i]) <= 1e-4, (i, rel_err(got[i], want[i]))


def test_processor_class_defaults_are_transformers(tmp_path):
    """Without preprocessor_config.json: the PIL processor's class defaults, with the model's own size."""
    cfg = S.SiglipVisionConfig(image_size=224)
    ours, theirs = S.default_preprocessing(cfg), FixResPil()
    assert ours.size == (theirs.size["height"], theirs.size["width"])
    assert S.default_preprocessing(S.Siglip2VisionConfig()).max_num_patches == NaFlexPil().max_num_patches
    for pre, hf in [(ours, theirs), (S.default_preprocessing(S.Siglip2VisionConfig()), NaFlexPil())]:
        assert S.RESAMPLE[int(hf.resample)] == pre.resample
        for key in ("do_resize", "do_rescale", "rescale_factor", "do_normalize"):
            assert getattr(pre, key) == getattr(hf, key), key
        assert pre.image_mean == tuple(hf.image_mean) and pre.image_std == tuple(hf.image_std)
        assert pre.do_convert_rgb == getattr(hf, "do_convert_rgb", None)


@pytest.fixture(scope="module")
def fixres_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre")
    model, proc, folder = _hf_folder(root, "fixres", 3, 2)
    return model, proc, folder


def test_converter_records_preprocessing_and_says_where_from(fixres_folder, tmp_path):
    model, proc, folder = fixres_folder
    bb, summary = _convert(folder, tmp_path / "a")
    config = json.loads((tmp_path / "a" / "config.json").read_text())["config"]
    assert config["preprocessing"]["resample"] == "bilinear" and config["preprocessing"]["size"] == [224, 224]
    assert config["preprocessing_from"] == "preprocessor_config.json"
    assert "preprocessor_config.json" in summary["preprocessing"] and "bilinear to 224x224" in summary["preprocessing"]
    # No file: the class defaults (bicubic for SiglipImageProcessor), and the summary says so.
    bare = tmp_path / "bare"
    shutil.copytree(folder, bare)
    (bare / "preprocessor_config.json").unlink()
    bb, summary = _convert(bare, tmp_path / "b")
    assert bb.preprocessing == S.default_preprocessing(bb.config) and bb.preprocessing.resample == "bicubic"
    assert "no preprocessor_config.json: the transformers class defaults of SiglipImageProcessorPil" in summary["preprocessing"]
    frames = raw_frames(3)
    want, _ = _hf_pooled(model, FixResPil(), frames, "fixres")  # HF's processor built with its defaults
    assert rel_err(bb.encode(frames), want) <= 1e-4


def _with_pre(folder, tmp_path, **changes):
    out = tmp_path / "edited"
    shutil.copytree(folder, out)
    p = out / "preprocessor_config.json"
    raw = json.loads(p.read_text())
    raw.update(changes)
    p.write_text(json.dumps(raw))
    return out


def test_converter_warns_unknown_keys_and_refuses_what_it_cannot_reproduce(fixres_folder, tmp_path):
    _, _, folder = fixres_folder
    with pytest.warns(UserWarning, match=r"preprocessor_config.json: ignoring keys .*: crop_pct, sharpen"):
        S.convert_checkpoint(_with_pre(folder, tmp_path / "1", sharpen=1, crop_pct=0.9))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # what transformers itself writes warns about nothing
        S.convert_checkpoint(folder)
    for changes, match in [
        ({"image_processor_type": "SiglipImageProcessorFast"}, "'SiglipImageProcessorFast' cannot be reproduced"),
        ({"image_processor_type": "CLIPImageProcessor"}, "'CLIPImageProcessor' cannot be reproduced"),
        ({"do_center_crop": True}, "do_center_crop is true"),
        ({"size": {"shortest_edge": 224}}, "only {'height': H, 'width': W}"),
    ]:
        with pytest.raises(UnsupportedPreprocessorError, match=match):
            S.convert_checkpoint(_with_pre(folder, tmp_path / str(len(match)), **changes))
    for changes, match in [
        ({"size": {"height": 256, "width": 256}}, "size 256x256 but the model's image_size is 224"),
        ({"resample": 7}, "resample 7 is not a PIL filter"),
        ({"image_processor_type": "Siglip2ImageProcessor"}, "is for siglip2 models"),
        ({"image_mean": [0.5, 0.5]}, "image_mean must be a number or 3 numbers"),
    ]:
        with pytest.raises(CheckpointError, match=match):
            S.convert_checkpoint(_with_pre(folder, tmp_path / ("c" + str(len(match))), **changes))


def test_hf_flags_are_followed(fixres_folder, tmp_path):
    """null flags are off, as in HF; rescale and normalisation constants are the file's."""
    model, _, folder = fixres_folder
    edited = _with_pre(folder, tmp_path, do_normalize=None, rescale_factor=1 / 127.5, image_mean=[0.1, 0.2, 0.3])
    bb, _ = _convert(edited, tmp_path / "jax")
    assert not bb.preprocessing.do_normalize
    frames = raw_frames(5)
    want, _ = _hf_pooled(model, FixResPil.from_pretrained(edited), frames, "fixres")
    assert rel_err(bb.encode(frames), want) <= 1e-4


def test_cache_made_with_the_old_resize_is_refused(fixres_folder, tmp_path):
    _, _, folder = fixres_folder
    bb, _ = _convert(folder, tmp_path / "jax")
    header = F.make_header(bb, None, "float16", _preprocessing(bb))
    assert header["preprocessing"]["image_processor"] == bb.preprocessing.to_dict()
    old = dict(header, preprocessing={"reader": "jaxadapter.contractor.iter_episode_frames", "cursor": "drawn while isGuiOpen",
                                      "resize": "cv2.INTER_LINEAR", "color": "RGB", "size": [224, 224]})
    F.CacheWriter(tmp_path / "cache", old)
    with pytest.raises(CacheError, match=r"was made with preprocessing image_processor=<unset>, resize=cv2.INTER_LINEAR, not"):
        F.CacheWriter(tmp_path / "cache", header)
    with pytest.raises(CacheError, match="resize=cv2.INTER_LINEAR"):
        F.open_cache(tmp_path / "cache", expect={"preprocessing": header["preprocessing"]})
    vpt_like = types.SimpleNamespace(input_size=(128, 128))  # VPT's record is what it was: its caches stay valid
    assert _preprocessing(vpt_like) == {**old["preprocessing"], "size": [128, 128]}
