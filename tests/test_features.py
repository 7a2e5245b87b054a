"""The feature cache end to end: extraction with the demo backbones over synthetic episodes, checked
against the backbone's own ``encode`` of the reader's frames and the reader's own action arrays; the
manifest; refusal of a mismatched cache; resume after a failure and after a SIGKILL (same bytes as an
uninterrupted run); shards; a corrupt episode; memory-mapped reads; the CLI's error lines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import rel_err

from jaxadapter.backbones import load_backbone, reader_size, siglip, vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import contractor, synthetic
from jaxadapter.data.extract import extract, parse_shard, shard_episodes
from jaxadapter.data.features import CacheError, default_cache_dir, episode_dirname, open_cache
from jaxadapter.errors import ExtractError
from jaxadapter.extract import main
from jaxadapter.training import losses

REPO = Path(__file__).resolve().parents[1]
CHUNK = 16  # small, so every episode spans several chunks
FRAMES = 40  # per synthetic episode, before null rows are dropped
# The VPT cache keeps null rows, so its episodes are exactly FRAMES long; the backbones encode in CHUNK-frame
# pieces too, so every jitted shape is compiled once (compiling dominates this file's time on CPU).
KEEP_NULL = contractor.ReaderOptions(drop_null=False)


def quiet(*_):
    pass


def cfg_json(mod, cfg) -> dict:
    return cfg.to_json() if hasattr(cfg, "to_json") else mod.config_to_dict(cfg)


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (but the lock file) -> its bytes."""
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != ".lock"
    }


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("features")


@pytest.fixture(scope="module")
def data_dir(work):
    out = work / "data"
    synthetic.write_dataset(out, episodes=3, frames=FRAMES, seed=0, progress=False)
    return out


@pytest.fixture(scope="module")
def vpt_bb(work):
    cfg = vpt.demo_config()
    save_converted(work / "vpt-demo", "vpt", cfg_json(vpt, cfg), vpt.init(jax.random.PRNGKey(1), cfg))
    bb = load_backbone(work / "vpt-demo")
    bb.chunk = CHUNK  # encode() in the same pieces as the extraction: one compiled shape
    return bb


@pytest.fixture(scope="module")
def siglip_bb(work):
    cfg = siglip.demo_config()
    save_converted(work / "siglip-demo", "siglip", cfg_json(siglip, cfg), siglip.init(jax.random.PRNGKey(2), cfg))
    bb = load_backbone(work / "siglip-demo")
    bb.batch_size = CHUNK
    return bb


@pytest.fixture(scope="module")
def vpt_cache(work, vpt_bb, data_dir):
    """The float32 VPT extraction, null rows kept."""
    out = work / "cache-vpt32"
    summary = extract(vpt_bb, data_dir, out, dtype="float32", options=KEEP_NULL, progress=False, log=quiet, chunk=CHUNK)
    return out, summary


@pytest.fixture(scope="module")
def siglip_cache(work, siglip_bb, data_dir):
    out = work / "cache-siglip16"
    summary = extract(siglip_bb, data_dir, out, dtype="float16", progress=False, log=quiet, chunk=CHUNK)
    return out, summary


def reader_episodes(data_dir, options=None):
    options = options or contractor.ReaderOptions()
    eps, problems = contractor.find_episodes(data_dir, options)
    assert not problems
    return sorted(eps, key=lambda e: e.name), options


def reader_frames(ep, size, options):
    return np.concatenate(list(contractor.iter_episode_frames(ep, size=size, options=options, chunk=CHUNK)))


# ------------------------------------------------------------------------------------ correctness


def test_vpt_features_and_actions_match_the_reader_and_backbone(vpt_cache, vpt_bb, data_dir):
    out, summary = vpt_cache
    eps, options = reader_episodes(data_dir, KEEP_NULL)
    cache = open_cache(out)
    assert [e.name for e in cache.episodes] == [e.name for e in eps]
    assert summary["done"] == 3 and summary["failed"] == 0 and summary["skipped"] == 0
    assert summary["frames"] == cache.num_frames
    for ep, ce in zip(eps, cache.episodes):
        frames = reader_frames(ep, vpt_bb.input_size, options)
        actions = contractor.load_episode_actions(ep, options)
        assert ce.length == len(frames) == len(actions["button_class"]) > CHUNK
        want = vpt_bb.encode(frames)
        assert ce.features.dtype == np.float32 and ce.features.shape == (ce.length, vpt_bb.feature_dim)
        assert rel_err(ce.features, want) <= 1e-5
        for key in ("buttons", "camera_bins", "button_class", "camera_class", "is_null"):
            got = getattr(ce, key)
            assert got.dtype == np.asarray(actions[key]).dtype
            np.testing.assert_array_equal(got, actions[key])
        # The zero-shot baseline: the pretrained head's log-probs of the true classes, and its marginals.
        logp = vpt_bb.action_log_probs(frames)
        rows = np.arange(ce.length)
        want_b = np.asarray(logp["buttons"])[rows, actions["button_class"]]
        want_c = np.asarray(logp["camera"])[rows, actions["camera_class"]]
        assert rel_err(ce.zs_button_logp, want_b) <= 1e-5
        assert rel_err(ce.zs_camera_logp, want_c) <= 1e-5
        want_m = np.asarray(losses.binary_marginals(logp["buttons"], logp["camera"]))
        assert ce.zs_marginals.shape == (ce.length, 42)
        assert rel_err(ce.zs_marginals, want_m) <= 1e-5


def test_siglip_float16_features_within_rounding(siglip_cache, siglip_bb, data_dir):
    out, _ = siglip_cache
    eps, options = reader_episodes(data_dir)
    cache = open_cache(out)
    assert cache.kind == "siglip" and cache.dtype == "float16"
    for ep, ce in zip(eps, cache.episodes):
        want = siglip_bb.encode(reader_frames(ep, reader_size(siglip_bb), options))  # as recorded: SigLIP resizes itself
        got = np.asarray(ce.features)
        assert got.dtype == np.float16
        # fp16 keeps 11 significant bits: |x - fp16(x)| <= 2^-11 |x| (normal range).
        np.testing.assert_array_less(np.abs(got.astype(np.float32) - want), 2.0**-11 * np.abs(want) + 1e-6)
        assert ce.zs_button_logp is None and ce.zs_camera_logp is None and ce.zs_marginals is None


def test_manifest_contents(siglip_cache, siglip_bb, data_dir):
    out, summary = siglip_cache
    m = json.loads((out / "manifest.json").read_text())
    eps, options = reader_episodes(data_dir)
    assert m["identity"] == siglip_bb.identity and m["kind"] == "siglip"
    assert m["feature_dim"] == siglip_bb.feature_dim and m["input_size"] == list(siglip_bb.input_size)
    assert m["dtype"] == "float16"
    assert m["preprocessing"]["size"] == list(siglip_bb.input_size)
    assert m["reader_options"] == {"drop_null": True, "truncate_camera": True, "join_segments": False, "frame_slack": 0}
    assert [e["name"] for e in m["episodes"]] == [e.name for e in eps]
    assert m["episodes_found"] == [e.name for e in eps]
    for entry, ep in zip(m["episodes"], eps):
        actions = contractor.load_episode_actions(ep, options)
        every = contractor.load_episode_actions(ep, KEEP_NULL)
        assert entry["length"] == len(actions["button_class"])
        assert entry["null_dropped"] == int(every["is_null"].sum()) == len(every["is_null"]) - entry["length"]
        assert [Path(m["data_dir"]) / s for s in entry["sources"]] == [Path(p) for seg in ep.segments for p in seg]
        assert entry["arrays"]["features"] == {"dtype": "float16", "shape": [entry["length"], siglip_bb.feature_dim]}
    assert m["num_frames"] == sum(e["length"] for e in m["episodes"])
    assert m["null_frames_dropped"] == summary["null_dropped"] == sum(e["null_dropped"] for e in m["episodes"]) > 0
    assert m["failed"] == []


def test_keep_null_stores_every_row(vpt_cache, siglip_cache):
    kept, dropped = open_cache(vpt_cache[0], expect={"reader_options": KEEP_NULL}), open_cache(siglip_cache[0])
    assert vpt_cache[1]["null_dropped"] == 0 and all(e.length == FRAMES for e in kept.episodes)
    assert kept.num_frames == dropped.num_frames + dropped.manifest["null_frames_dropped"]
    assert all(e.is_null.any() for e in kept.episodes) and not any(e.is_null.any() for e in dropped.episodes)


# --------------------------------------------------------------------------------- refusals, errors


def test_mismatched_cache_is_refused(vpt_cache, siglip_bb, vpt_bb, data_dir):
    out, _ = vpt_cache
    with pytest.raises(CacheError) as e:
        extract(siglip_bb, data_dir, out, dtype="float32", options=KEEP_NULL, progress=False, log=quiet)
    msg = str(e.value)
    assert f"was made by backbone {vpt_bb.identity[:8]}… (vpt), not {siglip_bb.identity[:8]}… (siglip)" in msg
    if vpt_bb.feature_dim != siglip_bb.feature_dim:  # the demo backbones share a width (192) since 67141b1
        assert f"holds {vpt_bb.feature_dim}-d features, not {siglip_bb.feature_dim}-d" in msg
    else:
        assert "-d features" not in msg
    with pytest.raises(CacheError, match="stores features as float32, not float16"):
        extract(vpt_bb, data_dir, out, dtype="float16", options=KEEP_NULL, progress=False, log=quiet)
    with pytest.raises(CacheError, match="drop_null=False, not drop_null=True"):
        extract(vpt_bb, data_dir, out, dtype="float32", progress=False, log=quiet)
    with pytest.raises(CacheError, match=f"not {siglip_bb.identity[:8]}"):
        open_cache(out, expect={"identity": siglip_bb.identity, "kind": "siglip"})
    assert open_cache(out, expect={"identity": vpt_bb.identity, "dtype": "float32"}).kind == "vpt"


def test_corrupt_episode_is_skipped_and_counted(work, siglip_bb, data_dir, capsys):
    import shutil

    bad = work / "data-bad"
    shutil.copytree(data_dir, bad)
    eps, _ = reader_episodes(bad)
    victim = next(p for p in map(Path, __import__("jaxadapter.data.extract", fromlist=["_sources"])._sources(eps[1])) if p.suffix == ".jsonl")
    lines = victim.read_text().splitlines()
    lines[5] = "{this is not json"
    victim.write_text("\n".join(lines) + "\n")
    out = work / "cache-bad"
    summary = extract(siglip_bb, bad, out, progress=False, log=quiet, chunk=CHUNK)
    assert summary["done"] == 2 and summary["failed"] == 1
    assert victim.name in summary["failures"][0]
    cache = open_cache(out)
    assert [e.name for e in cache.episodes] == [eps[0].name, eps[2].name]
    assert cache.failed == [eps[1].name] and cache.missing == []
    assert not (out / "episodes" / episode_dirname(eps[1].name)).exists()
    # The other episodes are exactly what a clean run stores.
    clean = tree_bytes(work / "cache-siglip16" / "episodes" / episode_dirname(eps[0].name))
    assert tree_bytes(out / "episodes" / episode_dirname(eps[0].name)) == clean
    # The command line says so with exit 1 (not 0, not 2), after the summary; the good episodes stay.
    argv = ["--backbone", str(work / "siglip-demo"), "--data", str(bad), "--out", str(out), "--no-progress"]
    assert main(argv) == 1
    assert "extract: 0 episodes done, 2 already cached, 1 failed, 0 file(s) without a pair; " in capsys.readouterr().out
    assert [e.name for e in open_cache(out).episodes] == [eps[0].name, eps[2].name]


class _Bar:
    """Records what the extraction tells its progress bar."""

    made: list = []

    def __init__(self, total, desc, unit="it", **_):
        self.total, self.n, self.totals = total, 0, [total]
        _Bar.made.append(self)

    def update(self, n):
        assert n >= 0
        self.n += n
        self.totals.append(self.total)

    def set_postfix_str(self, _):
        pass

    def close(self):
        pass


def test_missing_pair_is_counted_and_the_bar_total_does_not_move(work, siglip_bb, siglip_cache, data_dir, capsys,
                                                                 monkeypatch):
    import shutil

    import jaxadapter.data.extract as job

    data = work / "data-orphan"
    shutil.copytree(data_dir, data)
    eps, _ = reader_episodes(data_dir)
    shutil.copy(next(s for s in job._sources(eps[0]) if s.endswith(".mp4")), data / "orphan.mp4")
    rows = sum(len(Path(s).read_text().splitlines()) for e in eps for s in job._sources(e) if s.endswith(".jsonl"))
    monkeypatch.setattr(job, "progress_bar", _Bar)
    _Bar.made.clear()
    out = work / "cache-orphan"
    summary = extract(siglip_bb, data, out, progress=True, log=quiet, chunk=CHUNK)
    assert summary["no_pair"] == 1 and summary["done"] == 3 and summary["failed"] == 0 and not summary["ok"]
    assert summary["null_dropped"] > 0  # so that frames encoded < rows read: the case where the total used to shrink
    (bar,) = _Bar.made
    assert set(bar.totals) == {rows} and bar.n == rows == summary["frames"] + summary["null_dropped"]
    assert tree_bytes(out / "episodes") == tree_bytes(siglip_cache[0] / "episodes")
    argv = ["--backbone", str(work / "siglip-demo"), "--out", str(out), "--no-progress", "--data"]
    assert main(argv + [str(data)]) == 1
    assert "episodes done, 3 already cached, 0 failed, 1 file(s) without a pair; " in capsys.readouterr().out
    assert main(argv + [str(data_dir)]) == 0  # everything there, nothing unpaired


def test_damaged_cache_file_names_the_file(work, siglip_cache):
    import shutil

    out = work / "cache-damaged"
    shutil.copytree(siglip_cache[0], out)
    ce = open_cache(out).episodes[0]
    path = ce.dir / "features.npy"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(CacheError, match="features.npy"):
        open_cache(out).episodes[0].features  # noqa: B018 (the property reads the file)
    with pytest.raises(CacheError, match="not a feature cache"):
        open_cache(work)


def test_cli_errors_are_one_line_exit_2(work, vpt_cache, siglip_bb, data_dir, capsys):
    empty = work / "empty-data"
    empty.mkdir()
    not_bb = work / "not-a-backbone"
    not_bb.mkdir()
    cases = [
        ["--backbone", str(not_bb), "--data", str(data_dir), "--out", str(work / "x")],
        ["--backbone", str(work / "siglip-demo"), "--data", str(data_dir), "--out", str(data_dir)],
        ["--backbone", str(work / "siglip-demo"), "--data", str(empty), "--out", str(work / "x")],
        ["--backbone", str(work / "siglip-demo"), "--data", str(data_dir), "--out", str(vpt_cache[0])],
    ]  # a bad --shard is argparse's, at parse time (tests/test_cli.py)
    wants = [str(not_bb), "not a feature cache", str(empty), "was made by backbone"]
    for argv, want in zip(cases, wants):
        assert main(argv + ["--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err and want in err


# ------------------------------------------------------------------------------------ resume, shards


class _Failing:
    """A backbone whose stream raises after ``after`` chunks (over all episodes): an interrupted run."""

    def __init__(self, bb, after):
        self._bb, self.left = bb, after

    def __getattr__(self, name):
        return getattr(self._bb, name)

    def stream(self):
        inner, outer = self._bb.stream(), self

        class S:
            def encode(self, frames):
                outer.left -= 1
                if outer.left < 0:
                    raise KeyboardInterrupt("injected")
                return inner.encode(frames)

        return S()


class _Scaled:
    """A backbone whose features are scaled past float16's range."""

    def __init__(self, bb, factor):
        self._bb, self.factor = bb, factor

    def __getattr__(self, name):
        return getattr(self._bb, name)

    def stream(self):
        inner, factor = self._bb.stream(), self.factor

        class S:
            def encode(self, frames):
                return inner.encode(frames) * factor

        return S()


def test_float16_overflow_is_refused(work, siglip_bb, data_dir):
    out = work / "cache-overflow"
    with pytest.raises(ExtractError, match=r"overflow float16 .*--dtype float32"):
        extract(_Scaled(siglip_bb, 1e9), data_dir, out, progress=False, log=quiet, chunk=CHUNK)
    assert open_cache(out).episodes == []


def test_resume_after_interruption_gives_the_same_bytes(work, siglip_cache, siglip_bb, data_dir):
    out = work / "cache-resumed"
    first = open_cache(siglip_cache[0]).episodes[0]
    assert first.length > CHUNK
    with pytest.raises(KeyboardInterrupt):  # in the second chunk of the second episode
        extract(_Failing(siglip_bb, -(-first.length // CHUNK) + 1), data_dir, out, progress=False, log=quiet, chunk=CHUNK)
    partial = open_cache(out)
    assert len(partial.episodes) == 1 and len(partial.missing) == 2
    assert not [p for p in (out / "episodes").iterdir() if p.name.startswith(".tmp-")]  # cleaned up
    summary = extract(siglip_bb, data_dir, out, progress=False, log=quiet, chunk=CHUNK)
    assert summary["skipped"] == 1 and summary["done"] == 2
    assert tree_bytes(out) == tree_bytes(siglip_cache[0])


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from jaxadapter.backbones import load_backbone
    from jaxadapter.data.extract import extract

    bb = load_backbone(sys.argv[1])
    bb.batch_size = int(sys.argv[4])

    class Slow:
        def __getattr__(self, name):
            return getattr(bb, name)

        def stream(self):
            inner = bb.stream()

            class S:
                def encode(self, frames):
                    time.sleep(0.4)
                    return inner.encode(frames)

            return S()

    extract(Slow(), sys.argv[2], sys.argv[3], progress=False, log=lambda *a: None, chunk=int(sys.argv[4]))
    """
)


def test_resume_after_sigkill_gives_the_same_bytes(work, siglip_cache, siglip_bb, data_dir):
    out = work / "cache-killed"
    script = work / "slow_extract.py"
    script.write_text(KILL_SCRIPT)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen(
        [sys.executable, str(script), str(work / "siglip-demo"), str(data_dir), str(out), str(CHUNK)], env=env
    )
    try:
        deadline = time.monotonic() + 60
        # Kill it while the second episode is half written: one finished folder and one temp folder.
        while time.monotonic() < deadline:
            names = [p.name for p in (out / "episodes").iterdir()] if (out / "episodes").is_dir() else []
            tmp = [n for n in names if n.startswith(".tmp-")]
            if len(names) - len(tmp) == 1 and tmp and any((out / "episodes" / tmp[0]).iterdir()):
                break
            assert proc.poll() is None, "the extraction ended before it could be killed"
            time.sleep(0.05)
        else:
            pytest.fail("the extraction never reached its second episode")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert any(p.name.startswith(".tmp-") for p in (out / "episodes").iterdir())  # left behind by the kill
    assert len(open_cache(out).episodes) == 1  # the half-written one is not taken for finished
    summary = extract(siglip_bb, data_dir, out, progress=False, log=quiet, chunk=CHUNK)
    assert summary["skipped"] == 1 and summary["done"] == 2
    assert tree_bytes(out) == tree_bytes(siglip_cache[0])


def test_shards_union_is_the_whole(work, siglip_cache, siglip_bb, data_dir):
    eps, _ = reader_episodes(data_dir)
    parts = [shard_episodes(eps, (i, 2)) for i in range(2)]
    names = [[e.name for e in p] for p in parts]
    assert sorted(names[0] + names[1]) == sorted(e.name for e in eps) and not set(names[0]) & set(names[1])
    out = work / "cache-sharded"
    # Two writers at once on one folder (threads here; the manifest lock is per open file, as across processes).
    sums = [None, None]

    def run(i):
        sums[i] = extract(siglip_bb, data_dir, out, shard=(i, 2), progress=False, log=quiet, chunk=CHUNK)

    threads = [threading.Thread(target=run, args=(i,)) for i in (1, 0)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [s["done"] for s in sums] == [len(names[0]), len(names[1])]
    assert open_cache(work / "cache-sharded").missing == []
    assert tree_bytes(out) == tree_bytes(siglip_cache[0])
    assert parse_shard("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "1", "a/b"):
        with pytest.raises(ExtractError):
            parse_shard(bad)


def test_a_writer_that_races_the_first_one_joins_its_cache(work, siglip_cache, monkeypatch):
    """Two shards starting at once on an empty folder: the second looked for the manifest just before the first
    wrote it, then listed the folder holding it and ``episodes/`` (CI saw "not a feature cache (no manifest.json)
    and not empty (holds episodes and 1 more)"). It joins the cache; a folder of someone else's is still refused."""
    import jaxadapter.data.features as F

    header = json.loads((siglip_cache[0] / "manifest.json").read_text())
    out = work / "cache-race"
    F.CacheWriter(out, header)  # the first writer: manifest.json and episodes/
    manifest, real_exists, looked = out / "manifest.json", Path.exists, []

    def exists(self, *args, **kwargs):  # the second writer's first look comes just before the manifest
        if self == manifest and not looked:
            looked.append(self)
            return False
        return real_exists(self, *args, **kwargs)

    monkeypatch.setattr(Path, "exists", exists)
    F.CacheWriter(out, header)
    assert looked and sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["episodes", "manifest.json"]
    foreign = work / "not-a-cache"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(CacheError, match=r"not a feature cache .*\(holds notes.txt\)"):
        F.CacheWriter(foreign, header)


def test_reads_are_memory_mapped_and_read_only(siglip_cache):
    cache = open_cache(siglip_cache[0])
    ce = cache.episodes[0]
    assert isinstance(ce.features, np.memmap) and isinstance(ce.button_class, np.memmap)
    with pytest.raises(ValueError):
        ce.features[0, 0] = 1.0
    assert cache.feature_dim == ce.features.shape[1]


def test_default_cache_dir_rule(work, siglip_bb, data_dir):
    d = default_cache_dir(data_dir, siglip_bb)
    assert d == Path("cache") / f"data-siglip-demo-{siglip_bb.identity[:8]}"
    assert default_cache_dir(data_dir, work / "siglip-demo") == d
    opts = contractor.ReaderOptions(drop_null=False, join_segments=True)
    assert default_cache_dir(data_dir, siglip_bb, options=opts, dtype="float32").name.endswith("-f32-keepnull-joined")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_fill_the_cache_of_one(work, siglip_cache, data_dir):
    """jax.distributed on localhost (CPU collectives over gloo): the processes share the episodes and the
    cache is byte for byte the one-process one, whichever process finishes last."""
    out = work / "cache-2proc"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    port = _free_port()
    argv = [sys.executable, "-m", "jaxadapter.extract", "--backbone", str(work / "siglip-demo"), "--data",
            str(data_dir), "--out", str(out), "--chunk", str(CHUNK), "--no-progress", "--coordinator",
            f"127.0.0.1:{port}", "--num-processes", "2", "--precision", "fp32"]  # the fixture's (auto: bf16 on AMX)
    procs = [subprocess.Popen(argv + ["--process-id", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for i in range(2)]
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    done = [int(o[0].split("extract: ")[-1].split(" episodes done")[0]) for o in outs]
    assert sorted(done) == [1, 2]  # 3 episodes dealt as shards 0/2 and 1/2
    assert tree_bytes(out) == tree_bytes(siglip_cache[0])


def test_four_devices_side_by_side_fill_the_cache_of_one(work, siglip_cache, data_dir):
    """Four fake CPU devices in one process: the episodes are encoded side by side, one per device, into
    the same bytes as on one device."""
    out = work / "cache-4dev"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + ["--xla_force_host_platform_device_count=4"])
    p = subprocess.run([sys.executable, "-m", "jaxadapter.extract", "--backbone", str(work / "siglip-demo"), "--data",
                        str(data_dir), "--out", str(out), "--chunk", str(CHUNK), "--no-progress", "--precision", "fp32"],
                       env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "on 4 devices" in p.stdout and "3 episodes done" in p.stdout
    assert tree_bytes(out) == tree_bytes(siglip_cache[0])
