"""The extraction job: encode every episode of a recordings folder once into a feature cache.

``python -m jaxadapter.extract --backbone weights/NAME --data DIR [--out CACHE] [--dtype float16|float32]
[--shard i/n] [--keep-null] [--float-camera] [--join-segments]``

For every episode (``jaxadapter.contractor``): read the actions, decode and resize the frames in a
background thread (a bounded queue of chunks, so memory stays bounded whatever the episode length),
encode them with the backbone's ``stream()`` (VPT causally over the whole episode, its transformer state
carried from chunk to chunk) and write the features and action arrays into the cache
(:mod:`jaxadapter.features`). For VPT the pretrained head's log-probabilities are reduced on the fly to
the per-frame zero-shot baseline arrays (log-prob of the true classes and the binary marginals of
``binary.binary_marginals``), so training can report it without touching the videos again.

Resumable and shardable: finished episodes are skipped, a half-written one is never taken for
finished, and ``--shard i/n`` takes every n-th episode of the sorted list starting at i, so n processes
(or machines sharing the folder) fill one cache between them. Under ``jax.distributed`` the processes
deal the episodes among themselves by the same rule, and within a process the episodes go side by side
to its devices, one worker thread (and one decoder thread) per device. One unreadable episode is reported,
recorded under ``failed/`` and counted; it never stops the job.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import inspect
import json
import os
import queue
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxadapter.binary as binary
import jaxadapter.distributed as distributed

from ..backbones import load_backbone, reader_size, resolve_precision, vpt
from ..errors import ExtractError
from ..utils import progress_bar, put_until_stopped, restart_clock
from . import contractor
from . import features as F

CHUNK = 64  # frames per decode/encode chunk
PREFETCH = 4  # decoded chunks waiting in the queue (each 64 x H x W x 3 uint8)


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ExtractError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ExtractError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def shard_episodes(episodes: list, shard: tuple[int, int]) -> list:
    """Episodes of shard ``(i, n)``: every n-th of the list sorted by name, from the i-th."""
    i, n = shard
    if n < 1 or not 0 <= i < n:
        raise ExtractError(f"shard {i}/{n}: need 0 <= i < n")
    ordered = sorted(episodes, key=lambda e: e.name)
    return ordered[i::n]


def _sources(ep) -> list[str]:
    """The files an episode was read from, as strings, whatever shape the reader's segments take."""
    out: list[str] = []

    def add(obj):
        if isinstance(obj, (str, os.PathLike)):
            out.append(str(obj))
        elif isinstance(obj, dict):
            for v in obj.values():
                add(v)
        elif isinstance(obj, (list, tuple)):
            for v in obj:
                add(v)
        elif hasattr(obj, "__dataclass_fields__"):
            for name in obj.__dataclass_fields__:
                add(getattr(obj, name))

    add(getattr(ep, "segments", []))
    return out


def _relative(paths: list[str], root: Path) -> list[str]:
    """Paths relative to the data folder where they lie under it (records stay valid if it moves)."""
    root = Path(os.path.abspath(root))
    out = []
    for p in paths:
        a = Path(os.path.abspath(p))
        out.append(str(a.relative_to(root)) if a.is_relative_to(root) else str(a))
    return out


def _estimate_frames(ep) -> int:
    """Rows in the episode's .jsonl files (a cheap upper bound on its frames, for the progress bar)."""
    n = 0
    for s in _sources(ep):
        if s.endswith(".jsonl"):
            try:
                with open(s, "rb") as f:
                    n += sum(block.count(b"\n") for block in iter(lambda: f.read(1 << 20), b""))
            except OSError:
                pass
    return n


def _preprocessing(bb) -> dict:
    """What the frames went through before the tower (stored in, and compared by, the manifest).

    VPT: the reader resizes them with ``cv2.INTER_LINEAR``. SigLIP: the reader hands them over as recorded and
    the backbone applies its checkpoint's image processor, recorded in full under ``image_processor``; a cache
    made before that (resized by the reader) differs in ``resize`` and is refused as made otherwise.
    """
    if not getattr(bb, "reads_pixels", True):  # the truth backbone: no frame is read
        return dict(bb.preprocessing)
    size = reader_size(bb)
    out = {"reader": "jaxadapter.contractor.iter_episode_frames", "cursor": "drawn while isGuiOpen", "color": "RGB"}
    if size is not None:
        return dict(out, resize="cv2.INTER_LINEAR", size=list(size))
    pre = bb.preprocessing
    return dict(out, resize=f"in the backbone: PIL {pre.resample} ({pre.processor})",
                size=[int(s) for s in bb.input_size], image_processor=pre.to_dict())


class _Producer(threading.Thread):
    """Reads actions and decodes frames of each episode in turn into a bounded queue.

    Items: ``("start", ep, actions)``, ``("frames", ep, uint8 [t, H, W, 3])``, ``("end", ep, None)``,
    ``("error", ep, EpisodeError)``, and finally ``("done", None, None)`` or ``("crash", ep, exc)``.
    """

    def __init__(self, contractor, episodes, options, size, chunk, prefetch, pixels: bool = True):
        super().__init__(daemon=True, name="extract-decoder")
        self.c, self.episodes, self.options, self.size, self.chunk = contractor, episodes, options, size, chunk
        self.pixels = pixels  # False: a backbone that reads no frame (truth) gets [t, 1, 1, 3] zeros per chunk
        self.q: queue.Queue = queue.Queue(maxsize=prefetch)
        self.stop = threading.Event()

    def _put(self, item) -> bool:
        return put_until_stopped(self.q, item, self.stop)

    def run(self):
        for ep in self.episodes:
            try:
                actions = load_actions(self.c, ep, self.options)
                if not self._put(("start", ep, actions)):
                    return
                chunks = (self.c.iter_episode_frames(ep, size=self.size, options=self.options, chunk=self.chunk)
                          if self.pixels else _placeholders(len(actions["rows"]["frame"]), self.chunk))
                for frames in chunks:
                    if not self._put(("frames", ep, frames)):
                        return
                if not self._put(("end", ep, None)):
                    return
            except self.c.EpisodeError as e:
                if not self._put(("error", ep, e)):
                    return
            except BaseException as e:  # a bug, not bad data: hand it to the main thread
                self._put(("crash", ep, e))
                return
        self._put(("done", None, None))

    def close(self):
        self.stop.set()
        while True:  # unblock a put in progress
            try:
                self.q.get_nowait()
            except queue.Empty:
                break
        self.join(timeout=5)


def _placeholders(n: int, chunk: int):
    for s in range(0, n, chunk):
        yield np.zeros((min(chunk, n - s), 1, 1, 3), np.uint8)


def load_actions(contractor, ep, options) -> dict:
    """The reader's rows for ``ep`` plus ``null_dropped`` (how many null rows ``options.drop_null`` removed).

    Reads the episode once with the null rows kept and drops them here, exactly as
    ``contractor.load_episode_actions`` does (``rows[~is_null]``), so the count costs no second read.
    """
    if not getattr(options, "drop_null", False):
        rows = contractor.load_episode_actions(ep, options)
        return {"rows": rows, "null_dropped": 0}
    rows = contractor.load_episode_actions(ep, dataclasses.replace(options, drop_null=False))
    keep = ~np.asarray(rows["is_null"], bool)
    return {"rows": {k: v[keep] for k, v in rows.items()}, "null_dropped": int((~keep).sum())}


def _load_backbone(backbone, precision: str | None):
    if isinstance(backbone, (str, os.PathLike)):
        return load_backbone(backbone, precision=resolve_precision(precision or "fp32")[0])
    if precision == "auto":
        return backbone
    if precision is not None and getattr(backbone, "precision", "fp32") != precision:
        raise ExtractError(f"the backbone was loaded at precision {getattr(backbone, 'precision', 'fp32')}, not {precision}")
    return backbone


def cache_for(bb, data_dir, cache_dir, options, dtype: str, auto: bool) -> tuple[object, Path, str | None]:
    """``(backbone, cache folder, why)``: where ``bb``'s features of ``data_dir`` go (``cache_dir``, else the
    default folder), and with ``auto`` (``--precision auto``) a cache already made for this backbone at the
    other precision (in ``cache_dir``, or in the other precision's default folder) is used as it is: the
    backbone is then loaded again at that precision (``why`` says so; None when nothing changed)."""
    here = Path(cache_dir) if cache_dir is not None else F.default_cache_dir(data_dir, bb, options=options, dtype=dtype)
    if not auto or _cached_precision(here) == bb.precision or getattr(bb, "path", None) is None:
        return bb, here, None
    other = "fp32" if bb.precision == "bf16" else "bf16"
    if cache_dir is None:
        twin = dataclasses.make_dataclass("Twin", ["path", "identity", "kind", "precision"])(
            bb.path, bb.identity, bb.kind, other)
        there = F.default_cache_dir(data_dir, twin, options=options, dtype=dtype)
    else:
        there = here
    if _cached_precision(here) is None and _cached_precision(there) != other:
        return bb, here, None
    return load_backbone(bb.path, precision=other), there, f"the cache {there} was made in {other}"


def _cached_precision(cache_dir: Path) -> str | None:
    """The precision a cache folder's manifest records (older caches: fp32), or None where there is none."""
    try:
        manifest = json.loads((Path(cache_dir) / F.MANIFEST).read_text())
    except (OSError, ValueError):
        return None
    return str(manifest.get("precision", "fp32")) if isinstance(manifest, dict) else None


class _EpisodeJob:
    """Encodes one episode chunk by chunk into an :class:`~jaxadapter.features.EpisodeWriter`."""

    def __init__(self, cache: F.CacheWriter, bb, ep, actions: dict, dtype: str, chunk: int):
        self.ep, self.bb, self.actions, self.dtype, self.chunk = ep, bb, actions, dtype, chunk
        self.length = int(len(actions["button_class"]))
        self.pos = 0
        self.vpt = bb.kind == "vpt"
        # episodes end in chunks of every length: one compiled shape, not one per power of two
        # a backbone that encodes from the episode's own record (truth: its simulation replayed) says so
        self.stream = bb.episode_stream(ep, actions) if hasattr(bb, "episode_stream") else _stream(bb, chunk)
        self.writer = cache.begin(ep.name)
        self.writer.stream("features", dtype, (self.length, int(bb.feature_dim)))
        if self.vpt:
            self.writer.stream("zs_button_logp", np.float32, (self.length,))
            self.writer.stream("zs_camera_logp", np.float32, (self.length,))
            self.writer.stream("zs_marginals", np.float32, (self.length, 42))

    def feed(self, frames: np.ndarray) -> None:
        t = len(frames)
        if self.pos + t > self.length:
            raise _Mismatch(f"{self.ep.name}: the video has more frames than the {self.length} action rows (frame {self.pos + t - 1})")
        sl = slice(self.pos, self.pos + t)
        if self.vpt:
            feats, (zs_b, zs_c, zs_m) = self._encode_vpt(frames, self.actions["button_class"][sl], self.actions["camera_class"][sl])
            self.writer.put("zs_button_logp", self.pos, zs_b)
            self.writer.put("zs_camera_logp", self.pos, zs_c)
            self.writer.put("zs_marginals", self.pos, zs_m)
        else:
            feats = self.stream.encode(frames)
        feats = np.asarray(feats, np.float32)
        if feats.shape != (t, self.bb.feature_dim):
            raise RuntimeError(f"backbone returned {feats.shape} for {t} frames, expected ({t}, {self.bb.feature_dim})")
        with np.errstate(over="ignore"):  # checked just below, with a message that says what to do
            stored = feats.astype(self.dtype)
        if self.dtype == "float16" and not np.isfinite(stored).all() and np.isfinite(feats).all():
            raise ExtractError(
                f"{self.ep.name}: frame {self.pos + int(np.argmin(np.isfinite(stored).all(1)))}: features overflow "
                f"float16 (max |x| {np.abs(feats).max():.3g}); extract with --dtype float32"
            )
        self.writer.put("features", self.pos, stored)
        self.pos += t

    def _encode_vpt(self, frames, bcls, ccls):
        """VPT: features and the zero-shot arrays of one chunk, the head's state carried by the stream."""
        t = len(frames)
        if hasattr(self.stream, "latents"):  # the latent stays on the device; only [t, 44] come back
            latent_td = self.stream.latents(frames)[0]  # padded to a full chunk's shape (pad_to): one shape
            cls = np.zeros((2, len(latent_td)), np.int32)
            cls[0, :t], cls[1, :t] = bcls, ccls
            zs = _zero_shot(vpt.heads, self.bb.params, self.bb.config, latent_td, cls)
            return np.asarray(latent_td)[:t], tuple(np.asarray(a)[:t] for a in zs)
        if hasattr(self.stream, "encode_with_log_probs"):
            feats, logp = self.stream.encode_with_log_probs(frames)
            return feats, _zero_shot_host(logp, bcls, ccls)
        raise ExtractError(
            "this VPT backbone's stream() offers neither latents(chunk) nor encode_with_log_probs(chunk); the "
            "zero-shot baseline cannot be computed causally over the episode"
        )

    def finish(self, source_files: list[str], null_dropped: int) -> bool:
        if self.pos != self.length:
            raise _Mismatch(f"{self.ep.name}: the video has {self.pos} frames but the actions have {self.length} rows")
        for key in sorted(self.actions):
            value = np.asarray(self.actions[key])
            if value.ndim >= 1 and len(value) == self.length:
                self.writer.save(key, value)
        for key, value in getattr(self.stream, "arrays", dict)().items():  # per-row arrays a stream adds (truth's labels)
            self.writer.save(key, np.asarray(value))
        return self.writer.commit({"length": self.length, "null_dropped": int(null_dropped), "sources": source_files,
                                   "labels": contractor.labels_kind(self.ep)})

    def abort(self):
        self.writer.abort()


def _stream(bb, chunk: int):
    """``bb.stream(pad_to=chunk)`` where the backbone offers it (the project's VPT and SigLIP), else its stream."""
    if "pad_to" in inspect.signature(bb.stream).parameters:
        return bb.stream(pad_to=chunk)
    return bb.stream()


class _Mismatch(Exception):
    pass


@functools.partial(jax.jit, static_argnums=(0, 2))
def _zero_shot(heads_fn, params, cfg, latent_td, classes_2t):
    """VPT's head on latents ``[t, D]`` and the true (button, camera) classes ``[2, t]`` -> (log p(button class)
    ``[t]``, log p(camera class) ``[t]``, binary marginals ``[t, 42]``), in one jitted call so the
    ``[t, 8641]`` log-probs never leave the device."""
    logp = heads_fn(params, cfg, latent_td)
    b = jnp.take_along_axis(logp["buttons"], classes_2t[0][:, None], axis=-1)[:, 0]
    c = jnp.take_along_axis(logp["camera"], classes_2t[1][:, None], axis=-1)[:, 0]
    return b, c, binary.binary_marginals(logp["buttons"], logp["camera"])


def _zero_shot_host(logp: dict, bcls, ccls):
    b, c = np.asarray(logp["buttons"], np.float32), np.asarray(logp["camera"], np.float32)
    rows = np.arange(len(b))
    return b[rows, np.asarray(bcls)], c[rows, np.asarray(ccls)], np.asarray(binary.binary_marginals(b, c), np.float32)


# ------------------------------------------------------------------------------------------- plan


@dataclasses.dataclass
class Plan:
    """What one extraction run will do: the cache it writes, this shard's episodes and what is left of them.

    ``no_pair``: the reader's sentences for files without their pair (an ``.mp4`` without its ``.jsonl``
    or the reverse), which are skipped and counted; ``rows``: per pending episode, its ``.jsonl`` rows.
    """

    data_dir: Path
    cache_dir: Path
    cache: F.CacheWriter
    mine: list
    pending: list
    no_pair: list[str]
    rows: dict[str, int]


def plan(bb, data_dir, cache_dir, options, dtype: str, shard: tuple[int, int], log=print) -> Plan:
    """Find the episodes, open (or create) the cache, and list what this shard still has to encode.

    Raises :class:`ExtractError` (no data folder, no episodes, two episodes of one name) or
    :class:`~jaxadapter.errors.CacheError` (the folder holds a cache made otherwise, or something else).
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ExtractError(f"{data_dir}: no such data folder")
    cache_dir = Path(cache_dir) if cache_dir is not None else F.default_cache_dir(data_dir, bb, options=options, dtype=dtype)
    episodes, problems = contractor.find_episodes(data_dir, options)
    for p in problems:
        log(f"warning: {p}")
    if not episodes:
        raise ExtractError(f"{data_dir}: no episodes found (expected NAME.mp4 + NAME.jsonl pairs in it or below it)")
    names = sorted(e.name for e in episodes)
    if len(set(names)) != len(names):
        dup = next(n for i, n in enumerate(names) if i and names[i - 1] == n)
        raise ExtractError(f"{data_dir}: two episodes are both named {dup!r}")
    mine = shard_episodes(episodes, shard)
    header = F.make_header(bb, options, dtype, _preprocessing(bb))
    header["data_dir"] = os.path.abspath(data_dir)
    cache = F.CacheWriter(cache_dir, header, sources=names)
    cache.clean_stale([e.name for e in mine])
    pending = [e for e in mine if not cache.is_done(e.name)]
    rows = {e.name: _estimate_frames(e) for e in pending}
    return Plan(data_dir, cache_dir, cache, mine, pending, list(problems), rows)


# -------------------------------------------------------------------------------------- the tally


@dataclasses.dataclass
class Tally:
    """What happened to each episode of a run, and the progress bar that shows it.

    The bar counts ``.jsonl`` rows, a total known before the first frame and never changed: every encoded
    frame advances it by one, and when an episode ends the rows it did not encode (null actions dropped,
    a tail cut by ``--frame-slack``) are added at once; a failed episode's are not (the bar then stops
    short, and says how many failed). Until the first chunk is encoded it says "compiling" (XLA compiles
    the encoder then), and its rate and ETA are counted from after that chunk.
    """

    plan: Plan
    log: object = print
    bar: object = None
    done: int = 0
    skipped_cached: int = 0
    failed: int = 0
    failures: list = dataclasses.field(default_factory=list)
    frames: int = 0
    null_dropped: int = 0
    _advanced: dict = dataclasses.field(default_factory=dict)
    _compiling: bool = True
    _lock: object = dataclasses.field(default_factory=threading.RLock)  # one tally, one worker per device

    def start_bar(self, progress: bool) -> None:
        if progress and self.plan.pending:
            self.bar = progress_bar(sum(self.plan.rows.values()), "extract", unit="rows")
            self.bar.set_postfix_str("compiling the encoder")

    def encoded(self, ep, n: int) -> None:
        """``n`` more frames of ``ep`` are in the cache."""
        with self._lock:
            self._advance(ep, n)

    def _advance(self, ep, n: int) -> None:
        if self.bar is not None:
            step = min(n, self.plan.rows.get(ep.name, 0) - self._advanced.get(ep.name, 0))
            self._advanced[ep.name] = self._advanced.get(ep.name, 0) + max(step, 0)
            self.bar.update(max(step, 0))
            if self._compiling and n > 0:
                self._compiling = False
                restart_clock(self.bar, self._postfix())

    def _postfix(self) -> str:
        failed = f", {self.failed} failed" if self.failed else ""
        return f"{self.done}/{len(self.plan.pending)} episodes{failed}, {self.frames} frames"

    def _close_episode(self, ep, failed: bool = False) -> None:
        if self.bar is not None:
            left = self.plan.rows.get(ep.name, 0) - self._advanced.pop(ep.name, 0)
            if not failed:
                self.bar.update(max(left, 0))
            self.bar.set_postfix_str(self._postfix())

    def finished(self, ep, length: int, nulls: int, committed: bool) -> None:
        with self._lock:
            self._finished(ep, length, nulls, committed)

    def _finished(self, ep, length: int, nulls: int, committed: bool) -> None:
        if committed:
            self.done += 1
            self.frames += length
            self.null_dropped += nulls
        else:  # another process finished the same episode first; its folder is kept
            self.skipped_cached += 1
        self._close_episode(ep)

    def fail(self, ep, msg: str) -> None:
        with self._lock:
            self._fail(ep, msg)

    def _fail(self, ep, msg: str) -> None:
        self.failed += 1
        self.failures.append(msg)
        self.plan.cache.record_failure(ep.name, msg)
        self.log(f"skipping episode {ep.name}: {msg}")
        self._close_episode(ep, failed=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# --------------------------------------------------------------------------------- one episode


class _Stopped(Exception):
    """A device worker told to stop because another one failed or the user interrupted."""


def _messages(producer: _Producer, stop: threading.Event | None = None):
    """The producer's items until it is done; a crash in its thread is raised here."""
    while True:
        if stop is not None and stop.is_set():
            raise _Stopped
        kind, ep, payload = producer.q.get()
        if kind == "done":
            return
        if kind == "crash":
            raise payload
        yield kind, ep, payload


def encode_episode(cache: F.CacheWriter, bb, ep, loaded: dict, messages, dtype: str, chunk: int, tally: Tally,
                   data_dir: Path) -> None:
    """Encode ``ep`` from its ``("frames", ...)`` items up to its ``"end"`` (or ``"error"``) and commit it.

    ``loaded``: :func:`load_actions`'s result. Bad data (unreadable video, frames and rows that do not
    match) is recorded as a failure in ``tally``; anything else propagates, and the half-written episode
    is removed either way.
    """
    job = _EpisodeJob(cache, bb, ep, loaded["rows"], dtype, chunk)
    error = None
    try:
        for kind, _, payload in messages:
            if kind == "frames":
                if error is None:
                    try:
                        job.feed(payload)
                        tally.encoded(ep, len(payload))
                    except _Mismatch as e:
                        error = str(e)
                continue  # after a mismatch, the rest of the episode's frames are read and dropped
            if kind == "error":
                error = error or str(payload)
            elif error is None:  # "end"
                try:
                    committed = job.finish(_relative(_sources(ep), data_dir), loaded["null_dropped"])
                except _Mismatch as e:
                    error = str(e)
                else:
                    tally.finished(ep, job.length, loaded["null_dropped"], committed)
                    job = None
            break
    finally:
        if job is not None:
            job.abort()
    if error is not None:
        tally.fail(ep, error)


def encode_pending(plan_: Plan, bb, options, dtype: str, chunk: int, prefetch: int, tally: Tally,
                   devices=None) -> None:
    """Encode every pending episode, side by side on this process's devices (one episode per device at a
    time: VPT is sequential within an episode, and SigLIP's per-frame batches gain nothing from being split
    when whole episodes already keep every device busy); the manifest is rebuilt at the end, also when
    interrupted. Episode ``k`` of the pending list goes to device ``k % len(devices)``."""
    devices = list(jax.local_devices() if devices is None else devices)
    try:
        if len(devices) <= 1 or len(plan_.pending) <= 1:
            _encode_in_turn(plan_, plan_.pending, bb, options, dtype, chunk, prefetch, tally)
        else:
            _encode_side_by_side(plan_, bb, devices, options, dtype, chunk, prefetch, tally)
    finally:
        tally.close()
        plan_.cache.rebuild_manifest()


def _encode_in_turn(plan_: Plan, episodes, bb, options, dtype, chunk, prefetch, tally, stop=None) -> None:
    """Decode ``episodes`` in a background thread and encode them one after the other on ``bb``'s device,
    refreshing the manifest at most every 30 s."""
    producer = _Producer(contractor, episodes, options, reader_size(bb), chunk, prefetch,
                         pixels=getattr(bb, "reads_pixels", True))
    producer.start()
    last_manifest = time.monotonic()
    try:
        messages = _messages(producer, stop)
        for kind, ep, payload in messages:
            if kind == "error":  # the actions could not be read: no frames follow
                tally.fail(ep, str(payload))
            else:  # "start"
                encode_episode(plan_.cache, bb, ep, payload, messages, dtype, chunk, tally, plan_.data_dir)
            if time.monotonic() - last_manifest > 30:
                plan_.cache.rebuild_manifest()
                last_manifest = time.monotonic()
    finally:
        producer.close()


def on_device(bb, device):
    """A shallow copy of backbone ``bb`` whose arrays (its parameters, in whatever attribute it keeps them)
    live on ``device``: each device worker then runs the same jitted functions on its own copy."""
    out = copy.copy(bb)
    for name, value in vars(bb).items():
        if any(isinstance(leaf, jax.Array) for leaf in jax.tree_util.tree_leaves(value)):
            setattr(out, name, jax.device_put(value, device))
    return out


def _encode_side_by_side(plan_: Plan, bb, devices, options, dtype, chunk, prefetch, tally) -> None:
    """One worker thread per device, each with its own decoder thread and its share of the episodes; the
    first failure (or Ctrl-C here) stops the others, whose half-written episodes are removed."""
    stop, errors = threading.Event(), []

    def work(k: int, device) -> None:
        try:
            with jax.default_device(device):
                episodes = plan_.pending[k :: len(devices)]
                _encode_in_turn(plan_, episodes, on_device(bb, device), options, dtype, chunk, prefetch, tally, stop)
        except _Stopped:
            pass
        except BaseException as e:  # handed to the main thread
            errors.append(e)
            stop.set()

    workers = [threading.Thread(target=work, args=(k, d), name=f"extract-{d}", daemon=True)
               for k, d in enumerate(devices[: len(plan_.pending)])]
    for w in workers:
        w.start()
    try:
        for w in workers:
            while w.is_alive():
                w.join(timeout=0.2)  # a timed join lets Ctrl-C reach this thread
    except BaseException:
        stop.set()
        for w in workers:
            w.join()
        raise
    if errors:
        raise errors[0]


# -------------------------------------------------------------------------------------- summary


def summarise(tally: Tally, seconds: float, log=print) -> dict:
    """The run's summary (also logged as one line); ``ok`` is False when any episode failed or had no pair."""
    p = tally.plan
    summary = {
        "cache": str(p.cache_dir),
        "episodes": len(p.mine),
        "done": tally.done,
        "skipped": len(p.mine) - len(p.pending) + tally.skipped_cached,
        "failed": tally.failed,
        "failures": list(tally.failures),
        "no_pair": len(p.no_pair),
        "frames": tally.frames,
        "null_dropped": tally.null_dropped,
        "seconds": round(seconds, 3),
    }
    summary["ok"] = summary["failed"] == 0 and summary["no_pair"] == 0
    log(
        f"extract: {summary['done']} episodes done, {summary['skipped']} already cached, "
        f"{summary['failed']} failed, {summary['no_pair']} file(s) without a pair; {summary['frames']} frames, "
        f"{summary['null_dropped']} null frames dropped; {summary['seconds']:.1f}s -> {p.cache_dir}"
    )
    return summary


def extract(
    backbone,
    data_dir,
    cache_dir=None,
    *,
    options=None,
    dtype: str = "float16",
    shard: tuple[int, int] = (0, 1),
    progress: bool = True,
    log=print,
    chunk: int | None = None,
    prefetch: int = PREFETCH,
    devices=None,
    precision: str | None = None,
) -> dict:
    """Encode every episode of ``data_dir`` (of this shard, not yet cached) into ``cache_dir``.

    ``backbone``: a converted folder or a loaded backbone. ``cache_dir`` None -> :func:`default_cache_dir`.
    ``chunk``: frames per decode/encode step (default: the backbone's own ``chunk``, else 64); the stored
    bytes do not depend on it beyond float rounding. ``devices``: where episodes are encoded side by side
    (default: this process's local devices); with several processes (:mod:`jaxadapter.distributed`) each
    takes its share of the episodes, by the ``shard`` rule, and waits for the others before returning.
    ``precision``: ``"fp32"`` / ``"bf16"`` for a folder (default fp32), or ``"auto"``: what the machine runs
    best (:func:`~jaxadapter.backbones.auto_precision`), or the precision of a cache already made for this
    backbone (:func:`cache_for`); for a loaded backbone None or ``"auto"`` takes its own (given, it must
    match). The manifest records it. Returns a summary: ``cache``, ``episodes`` (in this shard), ``done``, ``skipped`` (already cached),
    ``failed``, ``failures`` (messages), ``no_pair`` (files without their .mp4/.jsonl pair, in the whole
    folder), ``frames`` (encoded now), ``null_dropped``, ``seconds``, ``ok`` (nothing failed, nothing
    without its pair). Raises :class:`ExtractError` (no episodes),
    :class:`~jaxadapter.features.CacheError` (a cache made otherwise) or
    :class:`~jaxadapter.errors.CheckpointError` (not a backbone folder).
    """
    t0 = time.perf_counter()
    options = options if options is not None else contractor.ReaderOptions()
    bb = _load_backbone(backbone, precision)
    if precision == "auto":
        bb, cache_dir, why = cache_for(bb, data_dir, cache_dir, options, dtype, auto=True)
        log(f"extract: precision {bb.precision} ({why or resolve_precision('auto')[1]})")
    chunk = int(chunk or getattr(bb, "chunk", None) or CHUNK)
    devices = list(jax.local_devices() if devices is None else devices)
    procs = distributed.processes()
    shard = distributed.process_shard(shard, procs)  # unchanged with one process
    p = plan(bb, data_dir, cache_dir, options, dtype, shard, log)
    shard_txt = f" (shard {shard[0]}/{shard[1]})" if shard[1] > 1 else ""
    log(
        f"extract: {len(p.mine)} episodes{shard_txt}, {len(p.mine) - len(p.pending)} already cached, "
        f"{len(p.pending)} to do -> {p.cache_dir} [{bb.kind} {bb.identity[:8]}, {bb.feature_dim}-d {dtype}]"
        f"{f' on {len(devices)} devices' if len(devices) > 1 else ''}"
    )
    tally = Tally(p, log)
    tally.start_bar(progress)
    encode_pending(p, bb, options, dtype, chunk, prefetch, tally, devices)
    distributed.barrier("jaxadapter.extract")  # the cache is whole once every process is here
    return summarise(tally, time.perf_counter() - t0, log)
