"""``--precision auto``: bf16 where the machine has bfloat16 units, fp32 elsewhere; a cache already made at either
precision is used as it is."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from jaxadapter.backbones import auto_precision, load_backbone, resolve_precision, siglip
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import features
from jaxadapter.data.contractor import ReaderOptions
from jaxadapter.data.extract import cache_for

SAPPHIRE_RAPIDS = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_bf16 amx_bf16 amx_tile amx_int8\n"
COOPER_LAKE = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_bf16\n"
SKYLAKE = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512dq avx512vl\nbugs\t\t: avx512_bf16\n"
EPYC = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\nprocessor\t: 1\nflags\t\t: fpu sse2 avx avx2 fma\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd bf16 i8mm\n"


@pytest.mark.parametrize("cpuinfo, want", [(SAPPHIRE_RAPIDS, "bf16"), (COOPER_LAKE, "bf16"), (SKYLAKE, "fp32"),
                                           (EPYC, "fp32"), (ARM, "fp32"), ("", "fp32")])
def test_a_cpu_takes_bf16_only_with_bf16_units(cpuinfo, want):
    precision, why = auto_precision(cpuinfo, backend="cpu")
    assert precision == want
    assert why.startswith("this CPU has bfloat16 units (") == (want == "bf16"), why
    assert ("amx_bf16, avx512_bf16" in why) == (cpuinfo is SAPPHIRE_RAPIDS)


def test_accelerators():
    assert auto_precision("", backend="tpu")[0] == "bf16"
    assert auto_precision("", backend="gpu", compute_capability="9.0")[0] == "bf16"  # H100
    assert auto_precision("", backend="gpu", compute_capability="7.5")[0] == "fp32"  # T4: no bf16 tensor cores
    assert resolve_precision("fp32") == ("fp32", "as asked") and resolve_precision("bf16")[0] == "bf16"
    assert resolve_precision("auto")[0] in ("fp32", "bf16")


TINY = siglip.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                 image_size=32, patch_size=16)


def _fake_cache(path, precision):
    path.mkdir(parents=True)
    (path / features.MANIFEST).write_text(json.dumps({"precision": precision}))


def test_auto_uses_a_cache_of_either_precision_as_it_is(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    params = jax.tree.map(lambda a: np.full(a.shape, 0.01, a.dtype), siglip.abstract(TINY))  # no init to compile
    save_converted(tmp_path / "bb", "siglip", siglip.config_to_dict(TINY), params, source={})
    data, opts = tmp_path / "data", ReaderOptions()
    bf16 = load_backbone(tmp_path / "bb", precision="bf16")
    fp32_dir = features.default_cache_dir(data, load_backbone(tmp_path / "bb"), options=opts)
    bf16_dir = features.default_cache_dir(data, bf16, options=opts)
    assert fp32_dir != bf16_dir
    # nothing cached: the machine's choice stands
    bb, where, why = cache_for(bf16, data, None, opts, "float16", auto=True)
    assert (bb, where, why) == (bf16, bf16_dir, None)
    # an fp32 cache of this backbone: used, at fp32
    _fake_cache(fp32_dir, "fp32")
    bb, where, why = cache_for(bf16, data, None, opts, "float16", auto=True)
    assert bb.precision == "fp32" and where == fp32_dir and "made in fp32" in why
    # asked for bf16 by name: the bf16 folder, refused later if it were made otherwise
    assert cache_for(bf16, data, None, opts, "float16", auto=False) == (bf16, bf16_dir, None)
    # a named cache folder made in bf16, the machine's choice fp32
    _fake_cache(tmp_path / "mine", "bf16")
    bb, where, why = cache_for(load_backbone(tmp_path / "bb"), data, tmp_path / "mine", opts, "float16", auto=True)
    assert bb.precision == "bf16" and where == tmp_path / "mine"
