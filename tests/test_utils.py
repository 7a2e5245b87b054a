"""jaxadapter.utils: atomic writes give the mode an ordinary open() gives (umask respected), the flat <-> tree
round trip, that every file the package writes goes through them or through an ordinary open(), and the
background jobs' order, errors and Ctrl-C."""

from __future__ import annotations

import contextlib
import os
import re
import stat
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter.backbones import siglip
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data.features import CacheWriter
from jaxadapter.utils import Background, atomic_write_bytes, atomic_write_json, flatten, unflatten

PACKAGE = Path(__file__).resolve().parents[1] / "jaxadapter"


@contextlib.contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


@pytest.mark.parametrize("mask, file_mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_get_an_ordinary_files_mode(tmp_path, mask, file_mode):
    with umask(mask):
        atomic_write_bytes(tmp_path / "a.bin", b"\x00\x01")
        atomic_write_json(tmp_path / "sub" / "b.json", {"x": [1, 2]})
        with open(tmp_path / "plain", "wb"):  # what they must match
            pass
    assert mode(tmp_path / "plain") == file_mode
    assert mode(tmp_path / "a.bin") == mode(tmp_path / "sub" / "b.json") == file_mode
    assert mode(tmp_path / "sub") == 0o777 & ~mask
    assert (tmp_path / "a.bin").read_bytes() == b"\x00\x01"
    assert (tmp_path / "sub" / "b.json").read_text() == '{\n  "x": [\n    1,\n    2\n  ]\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "plain", "sub"]  # no temporary left behind


def test_replacing_a_file_takes_the_umask_not_the_old_mode(tmp_path):
    p = tmp_path / "f"
    p.write_bytes(b"old")
    os.chmod(p, 0o600)
    with umask(0o022):
        atomic_write_bytes(p, b"new")
    assert p.read_bytes() == b"new" and mode(p) == 0o644


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "f.json"
    atomic_write_json(p, {"a": 1})
    with pytest.raises(TypeError):
        atomic_write_json(p, {"a": object()})
    with pytest.raises(TypeError):
        atomic_write_bytes(p, "not bytes")
    assert p.read_text() == '{\n  "a": 1\n}\n' and [q.name for q in tmp_path.iterdir()] == ["f.json"]


@pytest.mark.parametrize("mask", [0o022, 0o077])
def test_converted_backbones_and_feature_caches_are_readable_as_the_umask_says(tmp_path, mask):
    cfg = siglip.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                    image_size=32, patch_size=16)
    with umask(mask):
        save_converted(tmp_path / "weights", "siglip", siglip.config_to_dict(cfg), siglip.init(jax.random.PRNGKey(0), cfg))
        cache = CacheWriter(tmp_path / "cache", {"format": "test"}, sources=["ep"])
        ep = cache.begin("ep")
        ep.stream("features", np.float16, (3, 4))
        ep.put("features", 0, np.ones((3, 4), np.float16))
        ep.save("button_class", np.arange(3))
        assert ep.commit({"length": 3})
        cache.record_failure("bad-ep", "cannot read")
        cache.rebuild_manifest()
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    dirs = [p for p in tmp_path.rglob("*") if p.is_dir()]
    names = {p.relative_to(tmp_path).as_posix() for p in files}
    assert {"weights/params.safetensors", "weights/config.json", "cache/manifest.json", "cache/failed/bad-ep.json",
            "cache/episodes/ep/features.npy", "cache/episodes/ep/button_class.npy", "cache/episodes/ep/record.json"} <= names
    assert {p.relative_to(tmp_path).as_posix(): mode(p) for p in files} == {n: 0o666 & ~mask for n in names}
    assert {p.relative_to(tmp_path).as_posix(): mode(p) for p in dirs} == {
        p.relative_to(tmp_path).as_posix(): 0o777 & ~mask for p in dirs}


def test_no_other_writer_makes_private_files():
    """mkstemp / mkdtemp / NamedTemporaryFile make 0600 / 0700 files; only atomic_write_bytes may use one (and
    fchmod it back). Checkpoints, PNGs, jsonl and manifests all go through it; .npy and videos use open()."""
    private = re.compile(r"\b(mkstemp|mkdtemp|NamedTemporaryFile|TemporaryDirectory|chmod|fchmod|os\.open)\(")  # calls
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for n, text in enumerate(path.read_text().splitlines(), 1):
            if private.search(text) and not text.lstrip().startswith("#"):
                found.append(f"{path.relative_to(PACKAGE)}:{n}: {text.strip()}")
    allowed = {"utils.py": ("tempfile.mkstemp(", "os.fchmod("), "cli.py": ("os.open(os.devnull",)}
    unexpected = [f for f in found if not any(f.startswith(k + ":") and any(a in f for a in v) for k, v in allowed.items())]
    assert unexpected == []
    assert any("utils.py" in f and "fchmod" in f for f in found)  # the guard sees what it should


def test_flatten_round_trip():
    tree = {"a": {"b": np.ones(2), "c": [np.zeros(1), {"d": np.arange(3)}]}, "e": np.float32(1)}
    flat = flatten(tree)
    assert sorted(flat) == ["a/b", "a/c/0", "a/c/1/d", "e"]
    back = unflatten(flat)
    assert isinstance(back["a"]["c"], list) and back["a"]["c"][1]["d"].tolist() == [0, 1, 2]


def test_background_jobs_run_in_order_and_their_errors_reach_the_caller():
    done, started, release = [], threading.Event(), threading.Event()
    with Background("test") as bg:
        for i in range(5):
            bg.submit(done.append, i)
        bg.wait()
        assert done == [0, 1, 2, 3, 4] and [t for t in threading.enumerate() if t.name.startswith("jaxadapter-test")]
        bg.submit(_fail, "figure")
        with pytest.raises(ValueError, match="figure"):  # by wait() ...
            bg.wait()
        bg.submit(_fail, "again")
        time.sleep(0.2)
        with pytest.raises(ValueError, match="again"):  # ... and, once it has failed, by the next submit()
            bg.submit(done.append, "never")
    assert "never" not in done and not [t for t in threading.enumerate() if t.name.startswith("jaxadapter-test")]

    # leaving on an exception (Ctrl-C) finishes the jobs given (a checkpoint taken is kept), raising none of their errors
    with pytest.raises(KeyboardInterrupt), Background("test") as bg:
        bg.submit(lambda: (started.set(), release.wait(5), done.append("running")))
        bg.submit(done.append, "queued")
        bg.submit(_fail, "hidden by the interrupt")
        started.wait(5)
        threading.Timer(0.2, release.set).start()
        raise KeyboardInterrupt
    assert done[-2:] == ["running", "queued"]
    assert not [t for t in threading.enumerate() if t.name.startswith("jaxadapter-test")]


def _fail(what: str):
    raise ValueError(what)
