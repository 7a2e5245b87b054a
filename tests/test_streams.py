"""The extractor's fixed-shape streams: every chunk padded to one compiled shape gives the features of the
power-of-two buckets (VPT with its transformer state carried across chunks; SigLIP per frame)."""

import dataclasses

import numpy as np
import pytest
from conftest import rel_err

from jaxadapter.backbones import siglip, vpt

# one CNN stack (three compile ~1 s longer): the state carried across chunks is the transformer's, both blocks kept
TINY_VPT = dataclasses.replace(vpt.demo_config(), img_shape=(32, 32, 3), impala_chans=(8,), hidsize=32,
                               attention_heads=2, attention_memory_size=16, timesteps=8)
TINY_SIGLIP = siglip.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                        image_size=32, patch_size=16)


def _chunks(frames, lengths):
    out, s = [], 0
    for n in lengths:
        out.append(frames[s : s + n])
        s += n
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_vpt_padded_chunks_carry_the_same_state(seed):
    bb = vpt.VPTBackbone.random(TINY_VPT, seed=seed)
    bb.chunk = 8
    frames = np.random.default_rng(seed).integers(0, 256, (21, 32, 32, 3), dtype=np.uint8)
    lengths = [8, 3, 8, 2]  # full chunks and short ones in the middle and at the end: the state must skip the padding
    want = bb.stream().encode(frames)  # one call: pieces of 8, 8 and 5 (padded to 8), the state carried
    padded = bb.stream(pad_to=8)
    latents = [padded.latents(c) for c in _chunks(frames, lengths)]
    assert [lat.shape[1] for lat in latents] == [8, 8, 8, 8]  # one shape for every call, the one compiled above
    got_padded = np.concatenate([np.asarray(lat[0])[: len(c)] for lat, c in zip(latents, _chunks(frames, lengths))])
    assert got_padded.shape == want.shape == (21, 32)
    assert rel_err(got_padded, want) <= 1e-5
    assert np.abs(want).max() > 0.1  # not a trivially small output


@pytest.mark.parametrize("seed", [0, 1])
def test_siglip_padded_batches_give_the_same_embeddings(seed):
    bb = siglip.SiglipBackbone.random(TINY_SIGLIP, seed=seed)
    bb.batch_size = 8
    frames = np.random.default_rng(seed).integers(0, 256, (11, 36, 64, 3), dtype=np.uint8)
    want = bb.encode(frames)
    got = bb.stream(pad_to=8).encode(frames)
    assert got.shape == want.shape == (11, 16)
    assert rel_err(got, want) <= 1e-5
