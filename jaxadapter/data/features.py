"""The feature cache: every episode encoded once by a frozen backbone, read back by memory mapping.

Training an adapter never touches videos: :mod:`jaxadapter.extract` decodes each episode, runs the
backbone over it (VPT causally with its transformer state) and stores the per-frame features together
with the per-step action arrays of :func:`jaxadapter.contractor.load_episode_actions`. This module owns
the on-disk layout, the manifest, the checks that refuse a stale or mismatched cache, and the reader.

Layout of a cache folder::

    CACHE/
      manifest.json              header (backbone identity, kind, feature_dim, input size, compute
                                 precision (fp32 / bf16), preprocessing, dtype, reader options; backbone path and data folder for information),
                                 episodes_found (every episode name in the data folder at the last run),
                                 totals, "labels" (recorded / inferred / mixed: whether the actions
                                 are the recordings' or an IDM's), one entry per finished episode
                                 ("episodes", each with its "labels") and "failed"
      .lock                      empty; flock'd while the manifest is created or rebuilt
      episodes/NAME/             one folder per finished episode, renamed into place when complete
        features.npy             [T, D] float16 or float32
        buttons.npy ...          every per-step array of the reader (buttons [T, 20] uint8,
                                 camera [T, 2], camera_bins [T, 2], button_class [T], camera_class [T],
                                 is_null [T])
        zs_button_logp.npy       VPT only: log-prob of the true button class under the pretrained head [T]
        zs_camera_logp.npy       VPT only: same for the camera class [T]
        zs_marginals.npy         VPT only: the head's binary marginals [T, 42] (losses.binary_marginals)
        record.json              the episode's manifest entry (sources relative to the manifest's
                                 data_dir); written inside the folder before the rename
      failed/NAME.json           an episode that could not be read, with the reason (retried next run)

An episode folder is assembled under ``episodes/.tmp-NAME-HOST-PID`` and renamed into place only once
every array and its ``record.json`` are on disk, so a folder named after an episode is always complete;
the manifest is rebuilt from the records (under the lock, so concurrent writers of different shards
merge rather than overwrite each other). Every file is a plain ``.npy`` read with
``np.load(mmap_mode="r")``: a cache larger than RAM works, and nothing in it can run code.
Nothing run-specific (times, process ids) goes into the stored files, so an interrupted and resumed
extraction leaves the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import re
import shutil
import socket
from pathlib import Path

import numpy as np

from ..backbones import load_backbone
from ..errors import CacheError
from ..utils import atomic_write_json

FORMAT = "jaxadapter.features/1"
MANIFEST = "manifest.json"
FEATURE_DTYPES = ("float16", "float32")
ZS_ARRAYS = ("zs_button_logp", "zs_camera_logp", "zs_marginals")
# Header fields a cache must agree on with whoever writes to or reads from it (paths are informational).
_COMPARED = ("format", "identity", "kind", "feature_dim", "input_size", "precision", "preprocessing", "dtype",
             "reader_options")


def make_header(backbone, options, dtype: str, preprocessing: dict) -> dict:
    """The part of the manifest that says what made the cache (compared on every open)."""
    if dtype not in FEATURE_DTYPES:
        raise CacheError(f"feature dtype must be one of {', '.join(FEATURE_DTYPES)}, not {dtype!r}")
    return {
        "format": FORMAT,
        "identity": str(backbone.identity),
        "kind": str(backbone.kind),
        "feature_dim": int(backbone.feature_dim),
        "input_size": [int(s) for s in backbone.input_size],
        "precision": str(getattr(backbone, "precision", "fp32")),  # the backbone's compute precision
        "backbone_path": str(getattr(backbone, "path", "") or ""),
        "data_dir": "",
        "preprocessing": preprocessing,
        "dtype": dtype,
        "reader_options": options_dict(options),
    }


def options_dict(options) -> dict:
    """ReaderOptions (a dataclass) or a plain dict -> a JSON-ready dict."""
    if options is None:
        return {}
    if dataclasses.is_dataclass(options):
        return {f.name: _jsonable(getattr(options, f.name)) for f in dataclasses.fields(options)}
    return {k: _jsonable(v) for k, v in dict(options).items()}


def _jsonable(v):
    return list(v) if isinstance(v, tuple) else v


def header_differences(cache_dir, found: dict, wanted: dict) -> list[str]:
    """Human sentences for every compared field of ``wanted`` that ``found`` disagrees with."""
    diffs = []
    where = str(cache_dir)
    if "format" in wanted and found.get("format") != wanted["format"]:
        diffs.append(f"{where} has format {found.get('format')!r}, not {wanted['format']!r}")
    if ("identity" in wanted and found.get("identity") != wanted["identity"]) or (
        "kind" in wanted and found.get("kind") != wanted["kind"]
    ):
        diffs.append(
            f"{where} was made by backbone {str(found.get('identity'))[:8]}… ({found.get('kind')}), "
            f"not {str(wanted.get('identity', found.get('identity')))[:8]}… ({wanted.get('kind', found.get('kind'))})"
        )
    if "feature_dim" in wanted and found.get("feature_dim") != wanted["feature_dim"]:
        diffs.append(f"{where} holds {found.get('feature_dim')}-d features, not {wanted['feature_dim']}-d")
    if "input_size" in wanted and list(found.get("input_size") or []) != list(wanted["input_size"]):
        diffs.append(f"{where} resized frames to {_size(found.get('input_size'))}, not {_size(wanted['input_size'])}")
    if "precision" in wanted and found.get("precision", "fp32") != wanted["precision"]:  # older caches: fp32
        diffs.append(f"{where} was computed by the backbone in {found.get('precision', 'fp32')}, not {wanted['precision']}")
    if "preprocessing" in wanted and found.get("preprocessing") != wanted["preprocessing"]:
        diffs.append(
            f"{where} was made with preprocessing {_dict_diff(found.get('preprocessing'), wanted['preprocessing'])}"
        )
    if "dtype" in wanted and found.get("dtype") != wanted["dtype"]:
        diffs.append(f"{where} stores features as {found.get('dtype')}, not {wanted['dtype']}")
    if "reader_options" in wanted:
        want_opts = options_dict(wanted["reader_options"])
        if found.get("reader_options") != want_opts:
            diffs.append(f"{where} was made with reader options {_dict_diff(found.get('reader_options'), want_opts)}")
    return diffs


def _size(s) -> str:
    return "x".join(str(v) for v in s) if s else "?"


def _dict_diff(found, wanted) -> str:
    found, wanted = found or {}, wanted or {}
    keys = [k for k in sorted(set(found) | set(wanted)) if found.get(k, "<unset>") != wanted.get(k, "<unset>")]
    have = ", ".join(f"{k}={found.get(k, '<unset>')}" for k in keys)
    want = ", ".join(f"{k}={wanted.get(k, '<unset>')}" for k in keys)
    return f"{have}, not {want}"


# --------------------------------------------------------------------------------------- names


_SAFE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,150}")


def episode_dirname(name: str) -> str:
    """The folder name for an episode: the name itself when filesystem-safe, else a sanitised name + hash."""
    if _SAFE.fullmatch(name) and not name.startswith(".tmp-"):
        return name
    digest = hashlib.sha256(name.encode()).hexdigest()[:10]
    clean = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")[:100] or "episode"
    return f"{clean}-{digest}"


def default_cache_dir(data_dir, backbone, *, options=None, dtype: str = "float16", root="cache") -> Path:
    """Where a cache goes when no ``--out`` is given.

    ``<root>/<data-name>-<backbone-name>-<identity[:8]>[-f32][-bf16][-keepnull][-floatcam][-joined]`` under the
    current directory: ``data-name`` is the data folder's name, ``backbone-name`` the converted folder's
    name (the kind when the backbone was built in memory); non-default dtype and reader options add a
    suffix, so two caches that could not share a folder never get the same default one.
    """
    data_name = Path(os.path.abspath(data_dir)).name or "data"
    path = getattr(backbone, "path", None) if not isinstance(backbone, (str, os.PathLike)) else backbone
    bb_name = Path(os.path.abspath(path)).name if path else str(getattr(backbone, "kind", "backbone"))
    identity = getattr(backbone, "identity", None)
    if identity is None:  # a path: identity lives in the folder
        identity = load_backbone(backbone).identity
    opts = options_dict(options)
    suffix = "-f32" if dtype == "float32" else ""
    if getattr(backbone, "precision", "fp32") != "fp32":
        suffix += f"-{backbone.precision}"  # a bf16 backbone's features are not the fp32 ones
    if opts.get("drop_null") is False:
        suffix += "-keepnull"
    if opts.get("truncate_camera") is False:
        suffix += "-floatcam"
    if opts.get("join_segments") is True:
        suffix += "-joined"
    return Path(root) / f"{data_name}-{bb_name}-{str(identity)[:8]}{suffix}"


# ------------------------------------------------------------------------------------------ writer


@contextlib.contextmanager
def _locked(cache_dir: Path):
    cache_dir.mkdir(parents=True, exist_ok=True)
    with open(cache_dir / ".lock", "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _read_json(path: Path, what: str) -> dict:
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise CacheError(f"{path}: missing ({what})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: not a readable {what} ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict):
        raise CacheError(f"{path}: not a readable {what} (expected a JSON object)")
    return obj


class CacheWriter:
    """Writes episodes into a cache folder; several writers (processes) may share one folder.

    ``CacheWriter(cache_dir, header)`` creates the folder and its manifest, or checks that an existing
    one was made with the same header (raising :class:`CacheError` listing every difference).
    """

    def __init__(self, cache_dir, header: dict, sources: list[str] | None = None):
        self.dir = Path(cache_dir)
        self.header = header
        path = self.dir / MANIFEST
        if self.dir.is_dir() and not path.exists():
            self._refuse_foreign()  # before the lock file is put into someone else's folder
        with _locked(self.dir):
            if path.exists():
                found = _read_json(path, "feature cache manifest")
                diffs = header_differences(self.dir, found, {k: header[k] for k in _COMPARED})
                if diffs:
                    raise CacheError("; ".join(diffs) + " (give another cache folder: --cache of train.py, --out of "
                                     "python -m jaxadapter.extract)")
            else:
                self._refuse_foreign()
                atomic_write_json(path, self._manifest([], [], sources or []))
        (self.dir / "episodes").mkdir(exist_ok=True)
        self.sources = sources

    def _refuse_foreign(self) -> None:
        # Hidden names are ours (.lock, a manifest being written by a concurrent writer) or nobody's business.
        other = sorted(p.name for p in self.dir.iterdir() if not p.name.startswith("."))
        if MANIFEST in other:  # a concurrent writer made it a cache since the caller looked: its header is checked
            return
        if other:
            raise CacheError(
                f"{self.dir}: not a feature cache (no {MANIFEST}) and not empty (holds {other[0]}"
                + (f" and {len(other) - 1} more" if len(other) > 1 else "")
                + "); give another cache folder (--cache of train.py, --out of python -m jaxadapter.extract)"
            )

    # ---- state

    def episode_dir(self, name: str) -> Path:
        return self.dir / "episodes" / episode_dirname(name)

    def is_done(self, name: str) -> bool:
        return (self.episode_dir(name) / "record.json").is_file()

    def clean_stale(self, names) -> int:
        """Remove temp folders this host's dead processes left for ``names``; returns how many."""
        host = socket.gethostname()
        wanted = {episode_dirname(n) for n in names}
        removed = 0
        for p in (self.dir / "episodes").glob(".tmp-*"):
            m = re.fullmatch(r"\.tmp-(.+)-(.+?)-(\d+)", p.name)
            if not m or m.group(1) not in wanted or m.group(2) != host:
                continue
            if _pid_alive(int(m.group(3))):
                continue
            shutil.rmtree(p, ignore_errors=True)
            removed += 1
        return removed

    def begin(self, name: str) -> "EpisodeWriter":
        return EpisodeWriter(self, name)

    def record_failure(self, name: str, error: str) -> None:
        atomic_write_json(self.dir / "failed" / f"{episode_dirname(name)}.json", {"name": name, "error": error})

    def clear_failure(self, name: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            (self.dir / "failed" / f"{episode_dirname(name)}.json").unlink()

    # ---- manifest

    def _manifest(self, episodes: list[dict], failed: list[dict], sources: list[str]) -> dict:
        out = dict(self.header)
        out["episodes_found"] = sorted(sources)
        out["num_episodes"] = len(episodes)
        out["num_frames"] = int(sum(e["length"] for e in episodes))
        out["null_frames_dropped"] = int(sum(e.get("null_dropped", 0) for e in episodes))
        kinds = {e.get("labels", "recorded") for e in episodes}  # recorded actions, or a model's (jaxadapter.label)
        out["labels"] = kinds.pop() if len(kinds) == 1 else ("mixed" if kinds else "recorded")
        out["episodes"] = episodes
        out["failed"] = failed
        return out

    def rebuild_manifest(self) -> dict:
        """Merge every finished record (and failure) into ``manifest.json``, atomically, under the lock."""
        with _locked(self.dir):
            old = _read_json(self.dir / MANIFEST, "feature cache manifest")
            episodes = _scan_records(self.dir)
            done = {e["name"] for e in episodes}
            failed = []
            for p in sorted((self.dir / "failed").glob("*.json")):
                with contextlib.suppress(CacheError):
                    rec = _read_json(p, "failure record")
                    if rec.get("name") not in done:
                        failed.append(rec)
            # Every shard sees the whole data folder, so the latest writer's list is the folder's list.
            sources = self.sources if self.sources is not None else old.get("episodes_found", [])
            manifest = self._manifest(episodes, sorted(failed, key=lambda r: r["name"]), sources)
            atomic_write_json(self.dir / MANIFEST, manifest)
        return manifest


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _scan_records(cache_dir: Path) -> list[dict]:
    out = []
    root = cache_dir / "episodes"
    if not root.is_dir():
        return out
    for d in sorted(root.iterdir()):
        if d.name.startswith(".") or not (d / "record.json").is_file():
            continue
        rec = _read_json(d / "record.json", "episode record")
        rec["dir"] = d.name
        out.append(rec)
    out.sort(key=lambda r: r["name"])
    return out


class EpisodeWriter:
    """One episode being written: streamed arrays go through memmaps, small ones are saved whole.

    Use ``stream(name, dtype, shape)`` + ``put(name, start, values)`` for arrays written chunk by chunk,
    ``save(name, array)`` for arrays already in memory, then ``commit(record)`` (or ``abort()``).
    """

    def __init__(self, cache: CacheWriter, name: str):
        self.cache, self.name = cache, name
        self.final = cache.episode_dir(name)
        self.tmp = self.final.parent / f".tmp-{self.final.name}-{socket.gethostname()}-{os.getpid()}"
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True)
        self._maps: dict[str, np.memmap] = {}
        self._filled: dict[str, int] = {}
        self.arrays: dict[str, dict] = {}

    def stream(self, key: str, dtype, shape: tuple[int, ...]) -> None:
        self._maps[key] = np.lib.format.open_memmap(self.tmp / f"{key}.npy", mode="w+", dtype=np.dtype(dtype), shape=shape)
        self._filled[key] = 0
        self.arrays[key] = {"dtype": np.dtype(dtype).name, "shape": list(shape)}

    def put(self, key: str, start: int, values: np.ndarray) -> None:
        m = self._maps[key]
        stop = start + len(values)
        if stop > m.shape[0]:
            raise ValueError(f"{key}: rows {start}:{stop} past the end ({m.shape[0]} rows)")
        m[start:stop] = values
        self._filled[key] = max(self._filled[key], stop)

    def save(self, key: str, array: np.ndarray) -> None:
        array = np.ascontiguousarray(array)
        np.save(self.tmp / f"{key}.npy", array, allow_pickle=False)
        self.arrays[key] = {"dtype": array.dtype.name, "shape": list(array.shape)}

    def commit(self, record: dict) -> bool:
        """Flush, write ``record.json`` and rename the folder into place. False if another writer won."""
        for key, m in self._maps.items():
            if self._filled[key] != m.shape[0]:
                raise ValueError(f"{key}: only {self._filled[key]} of {m.shape[0]} rows written")
            m.flush()
            with open(m.filename, "rb+") as f:
                os.fsync(f.fileno())
        self._maps.clear()
        rec = dict(record, name=self.name, arrays={k: self.arrays[k] for k in sorted(self.arrays)})
        atomic_write_json(self.tmp / "record.json", rec)
        try:
            os.rename(self.tmp, self.final)
        except OSError:
            if (self.final / "record.json").is_file():  # a concurrent writer finished it first
                shutil.rmtree(self.tmp, ignore_errors=True)
                return False
            raise
        self.cache.clear_failure(self.name)
        return True

    def abort(self) -> None:
        self._maps.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)


# ------------------------------------------------------------------------------------------ reader


class CachedEpisode:
    """One cached episode. Arrays are memory-mapped on first access (``np.load(mmap_mode="r")``).

    ``features [T, D]``, ``buttons [T, 20] uint8``, ``camera_bins [T, 2]``, ``button_class [T]``,
    ``camera_class [T]`` and any other array the reader stored (``array(key)``); for VPT caches
    ``zs_button_logp [T]``, ``zs_camera_logp [T]``, ``zs_marginals [T, 42]`` (None otherwise).
    """

    def __init__(self, cache_dir: Path, record: dict):
        self.record = record
        self.name: str = record["name"]
        self.length: int = int(record["length"])
        self.dir = cache_dir / "episodes" / record.get("dir", episode_dirname(self.name))
        self._arrays = record.get("arrays", {})
        self._open: dict[str, np.ndarray] = {}

    def __repr__(self) -> str:
        return f"CachedEpisode({self.name!r}, length={self.length})"

    @property
    def keys(self) -> list[str]:
        return sorted(self._arrays)

    def array(self, key: str) -> np.ndarray | None:
        """The memory-mapped array ``key``, checked against the record; None if this cache has none."""
        if key not in self._arrays:
            return None
        if key in self._open:
            return self._open[key]
        path = self.dir / f"{key}.npy"
        try:
            a = np.load(path, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise CacheError(f"{path}: missing (episode {self.name!r} lists it; the cache is damaged)") from None
        except (OSError, ValueError) as e:
            raise CacheError(f"{path}: unreadable ({e}); the cache is damaged, re-extract episode {self.name!r}") from None
        want = self._arrays[key]
        if list(a.shape) != list(want["shape"]) or a.dtype.name != want["dtype"]:
            raise CacheError(
                f"{path}: holds {a.dtype.name} {tuple(a.shape)} but the record says "
                f"{want['dtype']} {tuple(want['shape'])}; re-extract episode {self.name!r}"
            )
        self._open[key] = a
        return a

    features = property(lambda self: self.array("features"))
    buttons = property(lambda self: self.array("buttons"))
    camera = property(lambda self: self.array("camera"))
    camera_bins = property(lambda self: self.array("camera_bins"))
    button_class = property(lambda self: self.array("button_class"))
    camera_class = property(lambda self: self.array("camera_class"))
    is_null = property(lambda self: self.array("is_null"))
    zs_button_logp = property(lambda self: self.array("zs_button_logp"))
    zs_camera_logp = property(lambda self: self.array("zs_camera_logp"))
    zs_marginals = property(lambda self: self.array("zs_marginals"))


class FeatureCache:
    """An opened cache: ``manifest`` (dict), ``identity``, ``kind``, ``feature_dim``, ``dtype``,
    ``input_size``, ``episodes`` (list of :class:`CachedEpisode`, sorted by name), ``failed`` (names),
    ``missing`` (episodes found in the data but neither finished nor failed: an extraction still running
    or interrupted)."""

    def __init__(self, cache_dir: Path, manifest: dict, records: list[dict]):
        self.dir = cache_dir
        self.manifest = manifest
        self.identity: str = manifest["identity"]
        self.kind: str = manifest["kind"]
        self.feature_dim: int = int(manifest["feature_dim"])
        self.dtype: str = manifest["dtype"]
        self.input_size = tuple(manifest["input_size"])
        self.episodes = [CachedEpisode(cache_dir, r) for r in sorted(records, key=lambda r: r["name"])]
        self.failed = [f["name"] for f in manifest.get("failed", [])]
        have = {e.name for e in self.episodes} | set(self.failed)
        self.missing = [n for n in manifest.get("episodes_found", []) if n not in have]

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return (
            f"FeatureCache({str(self.dir)!r}, {self.kind} {self.identity[:8]}, {len(self.episodes)} episodes, "
            f"{self.num_frames} frames, {self.feature_dim}-d {self.dtype})"
        )

    @property
    def num_frames(self) -> int:
        return sum(e.length for e in self.episodes)

    def episode(self, name: str) -> CachedEpisode:
        for e in self.episodes:
            if e.name == name:
                return e
        raise KeyError(f"{self.dir}: no episode {name!r}")


def open_cache(cache_dir, expect: dict | None = None) -> FeatureCache:
    """Open a cache folder for reading.

    ``expect`` may hold any of ``identity``, ``kind``, ``feature_dim``, ``input_size``, ``dtype``,
    ``preprocessing``, ``reader_options`` (a dict or ReaderOptions); a cache that disagrees is refused with
    :class:`CacheError` saying what differs. Episodes finished after the manifest was last rebuilt (an
    interrupted run) are included from their records.
    """
    cache_dir = Path(cache_dir)
    if not cache_dir.is_dir():
        raise CacheError(f"{cache_dir}: no such feature cache (make one with python -m jaxadapter.extract)")
    if not (cache_dir / MANIFEST).is_file():
        raise CacheError(f"{cache_dir}: not a feature cache (no {MANIFEST}; make one with python -m jaxadapter.extract)")
    manifest = _read_json(cache_dir / MANIFEST, "feature cache manifest")
    missing = [k for k in ("format", "identity", "kind", "feature_dim", "input_size", "dtype") if k not in manifest]
    if missing:
        raise CacheError(f"{cache_dir / MANIFEST}: not a feature cache manifest (no {missing[0]!r})")
    if manifest["format"] != FORMAT:
        raise CacheError(f"{cache_dir / MANIFEST}: format {manifest['format']!r}, this version reads {FORMAT!r}")
    if expect:
        unknown = sorted(set(expect) - set(_COMPARED))
        if unknown:
            raise ValueError(f"open_cache: cannot check {unknown[0]!r}; known fields: {', '.join(_COMPARED)}")
        diffs = header_differences(cache_dir, manifest, expect)
        if diffs:
            raise CacheError("; ".join(diffs))
    records = {e["name"]: e for e in manifest.get("episodes", [])}
    for rec in _scan_records(cache_dir):
        records.setdefault(rec["name"], rec)
    # A record listed by the manifest whose folder is gone means the cache was damaged by hand.
    for rec in records.values():
        d = cache_dir / "episodes" / rec.get("dir", episode_dirname(rec["name"]))
        if not (d / "record.json").is_file():
            raise CacheError(f"{d}: episode {rec['name']!r} is in the manifest but its folder is missing or incomplete")
    return FeatureCache(cache_dir, manifest, list(records.values()))


__all__ = [
    "CacheError",
    "CacheWriter",
    "CachedEpisode",
    "EpisodeWriter",
    "FeatureCache",
    "default_cache_dir",
    "episode_dirname",
    "header_differences",
    "make_header",
    "open_cache",
]
