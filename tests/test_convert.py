"""The checkpoint readers, strict assignment and converted folders (model-independent parts)."""

import os
import pickle

import numpy as np
import pytest
import torch

from jaxadapter.backbones.checkpoints import (
    assign_strict,
    load_converted,
    read_hf_state_dict,
    read_model_pickle,
    read_torch_state_dict,
    save_converted,
)
from jaxadapter.errors import CheckpointError
from jaxadapter.utils import flatten, unflatten


class RunsCode:
    """An object whose unpickling would call os.system (the classic malicious pickle)."""

    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/jaxadapter-pwned",))


def test_model_pickle_plain_data_round_trip(tmp_path):
    kwargs = {"model": {"args": {"net": {"args": {"hidsize": 1024, "img_shape": [128, 128, 3], "impala_chans": (16, 32, 32)}},
                                 "pi_head_opts": {"temperature": 2.0}}}}
    path = tmp_path / "foundation-model-1x.model"
    with open(path, "wb") as f:
        pickle.dump(kwargs, f)
    assert read_model_pickle(path) == kwargs


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_model_pickle_that_runs_code_is_refused(tmp_path, protocol):
    path = tmp_path / "evil.model"
    with open(path, "wb") as f:
        pickle.dump({"model": RunsCode()}, f, protocol=protocol)
    with pytest.raises(CheckpointError, match=r"evil\.model.*posix\.system|evil\.model.*os\.system"):
        read_model_pickle(path)
    assert not os.path.exists("/tmp/jaxadapter-pwned")


def test_model_pickle_corrupt(tmp_path):
    path = tmp_path / "cut.model"
    path.write_bytes(pickle.dumps({"model": {"args": {}}})[:-5])
    with pytest.raises(CheckpointError, match="cut.model: not a readable"):
        read_model_pickle(path)


def test_torch_state_dict_read_and_refusals(tmp_path):
    sd = {"a.weight": torch.randn(3, 4), "a.bias": torch.randn(3), "steps": torch.tensor(5)}
    good = tmp_path / "good.weights"
    torch.save(sd, good)
    out = read_torch_state_dict(good)
    np.testing.assert_array_equal(out["a.weight"], sd["a.weight"].numpy())
    assert out["steps"] == 5

    evil = tmp_path / "evil.weights"
    torch.save({"a.weight": torch.randn(2), "payload": RunsCode()}, evil)
    with pytest.raises(CheckpointError, match=r"evil.weights: refusing to load.*GLOBAL posix.system"):
        read_torch_state_dict(evil)
    assert not os.path.exists("/tmp/jaxadapter-pwned")

    corrupt = tmp_path / "corrupt.weights"
    corrupt.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    with pytest.raises(CheckpointError, match="corrupt.weights: corrupt"):
        read_torch_state_dict(corrupt)

    with pytest.raises(CheckpointError, match="missing.weights: no such file"):
        read_torch_state_dict(tmp_path / "missing.weights")


def test_hf_folder_without_weights(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="no weights found"):
        read_hf_state_dict(tmp_path)


def _strict(source, shapes):
    rule = lambda k: (k.replace(".", "/"), lambda a: a.T) if k.startswith("lin") else None
    return assign_strict(source, shapes, rule, lambda k: k == "skip.me", "ckpt.bin")


def test_assign_strict_maps_transposes_and_reports():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(3, 5)).astype(np.float32)
    out, summary = _strict({"lin.weight": w, "skip.me": np.ones(2)}, {"lin/weight": (5, 3)})
    np.testing.assert_array_equal(out["lin/weight"], w.T)
    assert summary == {"tensors": 1, "parameters": 15, "ignored": ["skip.me"]}


@pytest.mark.parametrize(
    "source, shapes, message",
    [
        ({"lin.weight": np.ones((3, 5))}, {"lin/weight": (5, 3), "lin/bias": (3,)}, "missing tensor for lin/bias"),
        ({"lin.weight": np.ones((3, 5)), "other.x": np.ones(1)}, {"lin/weight": (5, 3)}, "unexpected tensor other.x"),
        ({"lin.weight": np.ones((4, 5))}, {"lin/weight": (5, 3)}, r"lin.weight has shape \(4, 5\).*needs \(5, 3\)"),
        ({"lin.extra": np.ones(1)}, {"lin/weight": (5, 3)}, "lin/extra, which this model configuration does not have"),
    ],
)
def test_assign_strict_errors_name_file_and_key(source, shapes, message):
    with pytest.raises(CheckpointError, match="ckpt.bin: .*" + message):
        _strict(source, shapes)


def test_flatten_unflatten_and_folder_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    tree = {"net": {"blocks": [{"w": rng.normal(size=(2, 3)).astype(np.float32)} for _ in range(3)]},
            "head": {"bias": rng.normal(size=(4,)).astype(np.float32)}}
    flat = flatten(tree)
    assert sorted(flat) == ["head/bias", "net/blocks/0/w", "net/blocks/1/w", "net/blocks/2/w"]
    back = unflatten(flat)
    assert isinstance(back["net"]["blocks"], list) and len(back["net"]["blocks"]) == 3

    save_converted(tmp_path / "bb", "vpt", {"hidsize": 4}, tree, source={"model": "x.model"})
    assert not [p for p in os.listdir(tmp_path / "bb") if p.endswith(".tmp")]
    kind, config, params, source = load_converted(tmp_path / "bb")
    assert (kind, config, source) == ("vpt", {"hidsize": 4}, {"model": "x.model"})
    got = flatten(params)
    assert sorted(got) == sorted(flat)
    for k in flat:
        np.testing.assert_array_equal(got[k], flat[k])


def test_load_converted_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such backbone folder"):
        load_converted(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="not a converted backbone folder"):
        load_converted(tmp_path / "half")
