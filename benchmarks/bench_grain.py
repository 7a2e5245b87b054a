#!/usr/bin/env python
"""Google's ``grain`` against our :class:`jaxadapter.training.Prefetcher`: windows/s delivered to the step.

Should training load its batches with grain (per-process sharding, checkpointable iterator state)? This
measures both on the same work. A real feature cache is written to a temporary folder with jaxadapter's
own writer (:class:`jaxadapter.data.features.CacheWriter`; by default 64 episodes x 2000 frames of 768-d
float16 features, 197 MB, as a SigLIP2 B/16 cache) and opened with ``open_cache``, so windows are read
from memory-mapped ``.npy`` files as in training. Each round draws one epoch as ``_train_epoch`` does
(``BalancedSampler(power 0.25).epoch(default_rng([seed, epoch]))`` reshaped to ``[steps, batch]``, this
process's columns ``local_rows(mesh, batch)``) and times its first ``--batches`` batches of ``--batch``
windows of T = ``--window`` steps, delivered as device arrays (``distributed.put_batch`` on the data mesh,
waited for with ``block_until_ready``), by:

* ``prefetcher``     : ``Prefetcher(windows, order[:, rows], 4, put=put_batch)``, as training does: one
  background thread, one ``sampling.gather`` per batch into preallocated arrays, a bounded queue;
* ``grain dataset``  : grain's dataset API doing the same work: ``MapDataset.source(order[:, rows])
  .map(gather).to_iter_dataset(ReadOptions(num_threads=N))``, then ``grain.experimental.device_put``
  (grain's CPU and device prefetch threads); N = ``--threads``;
* ``grain windows``  : the dataset API with one record per window, as grain pipelines are usually written:
  ``MapDataset.source(EpochWindows).to_iter_dataset(ReadOptions(num_threads=N)).batch(B)`` + ``device_put``;
  N = ``--window-threads``;
* ``grain loader``   : ``grain.DataLoader``: an ``EpochWindows`` source (record k = window ``order.flat[k]``),
  ``IndexSampler(shuffle=False, num_epochs=1, shard_options=ShardByJaxProcess())`` (grain's own
  per-process sharding), ``Batch``, ``worker_count=0`` with ``ReadOptions(num_threads=N)``; the consumer
  puts the batch. (With several processes it deals a step's windows to processes round-robin, not in
  column blocks: the same windows per step, other rows.)
* ``--workers W``    : also grain with W worker processes (``mp_prefetch`` of the dataset form; a DataLoader
  with one record per batch, since workers batch their own round-robin share of the records, which would
  regroup per-window records into other batches), 2 passes after the rounds, start-up shown apart.

The contenders take turns on the same epoch's draws (order reversed every other round), so a shared CPU
slows all alike; printed are the median windows/s of each (a pass, start-up included), its ratio to the
Prefetcher's median and the median of the per-round ratios ("paired"), the first batch's latency and the
rate after it. Before timing, every contender's first batches are checked to be bit-identical to
``sampling.gather`` of the same indices, and resumption is exercised: after 3 of 8 batches our loader is
restarted on ``order[3:]`` (the epoch's order is a pure function of ``(seed, epoch)``; training checkpoints
at epoch boundaries and needs no loader state at all), grain's iterators by ``get_state`` / ``set_state``
(a 377-byte JSON for the DataLoader, ``{'next_index': 3}`` for the dataset iterator: the step within the
epoch); both must continue with the same batches. The cache is warm in the page cache (just written), as
a cache smaller than RAM is after the first epoch.

Settings tried on the 2-core development machine (load 4-7 from other jobs): read threads 0, 1, 2, 4, 8,
16 (grain's default) for every form; 0 was best for the per-window forms (GIL contention grows with
threads), the dataset form was within noise of itself at 0-8; worker processes (2) were the slowest (6-12 s
start-up: spawned workers import jax and jaxadapter and reopen the cache; then 670-1920 windows/s). The
defaults time the best of each form.

grain is not a dependency of jaxadapter. To run this without touching the project's environment, put
grain and the packages it needs that the venv lacks (none of them changes jax or numpy) in a folder::

    pip install --target ../grainlib --no-deps grain==0.2.19 array_record==0.10.0 cloudpickle==3.1.3 \
        etils==1.15.0 portpicker==1.6.0 protobuf==7.37.0 psutil==7.2.2 zipp==4.1.2
    PYTHONPATH=../grainlib python benchmarks/bench_grain.py [--episodes 64] [--frames 2000] [--dim 768] \
        [--window 16] [--batch 64] [--batches 100] [--rounds 9] [--threads 0 2] [--window-threads 0] [--workers 2]

(or ``pip install grain`` into a scratch environment). About 75 s on 2 busy cores with the defaults.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from common import load  # noqa: E402

DEPTH = 4  # DataConfig.prefetch's default


def import_grain():
    """grain, or exit with one line saying how to get it."""
    try:
        import grain
        import grain.python  # noqa: F401  (the DataLoader, IndexSampler, ShardByJaxProcess)
    except ImportError as e:
        sys.exit(f"bench_grain: grain is not installed ({e}); install it as this file's docstring says "
                 "(pip install --target DIR --no-deps grain ... and PYTHONPATH=DIR)")
    return grain


# ------------------------------------------------------------------------------------------ the cache


def write_cache(root: Path, n_episodes: int, frames: int, dim: int, seed: int = 0):
    """A real feature cache (jaxadapter's writer and reader) of random float16 features and actions."""
    from jaxadapter.actions import N_BUTTON_CLASSES, N_CAMERA_CLASSES
    from jaxadapter.data import features

    backbone = types.SimpleNamespace(identity="bench-grain", kind="bench", feature_dim=dim, input_size=(224, 224))
    header = features.make_header(backbone, None, "float16", {})
    names = [f"ep{i:03d}" for i in range(n_episodes)]
    cache = features.CacheWriter(root, header, sources=names)
    rng = np.random.default_rng(seed)
    for name in names:
        ep = cache.begin(name)
        ep.stream("features", np.float16, (frames, dim))
        for s in range(0, frames, 500):
            n = min(500, frames - s)
            ep.put("features", s, rng.standard_normal((n, dim), np.float32).astype(np.float16))
        # a skewed button distribution, so that the balanced sampler draws with replacement as in training
        ep.save("button_class", np.minimum(rng.zipf(1.5, frames) - 1, N_BUTTON_CLASSES - 1).astype(np.int32))
        ep.save("camera_class", rng.integers(0, N_CAMERA_CLASSES, frames).astype(np.int32))
        ep.commit({"length": frames})
    cache.rebuild_manifest()
    return features.open_cache(root)


# -------------------------------------------------------------------------------------------- grain


class CacheWindows:
    """The windows of a cache folder, rebuilt from the folder when unpickled: grain's worker processes are
    spawned and get the pipeline by (cloud)pickle, and a pickled memmap would carry all of its bytes."""

    def __init__(self, cache_dir, window: int, windows=None):
        self.dir, self.window, self._windows = str(cache_dir), int(window), windows

    @property
    def windows(self):
        if self._windows is None:
            from jaxadapter.data import features, sampling

            self._windows = sampling.make_windows(features.open_cache(self.dir).episodes, self.window)
        return self._windows

    def __getstate__(self):
        return {"dir": self.dir, "window": self.window}

    def __setstate__(self, state):
        self.dir, self.window, self._windows = state["dir"], state["window"], None

    def gather(self, idx) -> dict:
        """One batch, as the Prefetcher makes it (:func:`sampling.gather`)."""
        from jaxadapter.data import sampling

        return sampling.gather(self.windows, idx)


class EpochWindows:
    """A grain ``RandomAccessDataSource``: record ``k`` is window ``order.flat[k]`` of ``cw``'s windows,
    gathered alone (the per-window element grain's ``Batch`` / ``.batch`` stack)."""

    def __init__(self, cw: CacheWindows, order):
        self.cw, self.order = cw, np.asarray(order).reshape(-1)

    def __len__(self) -> int:
        return int(self.order.size)

    def __getitem__(self, k):
        w, i = self.cw.windows, int(self.order[k])
        ep, s, t = w.episodes[int(w.episode[i])], int(w.start[i]), w.window
        return {"feats": np.asarray(ep.features[s : s + t], np.float32),
                "prev": np.asarray(ep.binary[s : s + t - 1], np.float32),
                "button": w.target_button[i], "camera": w.target_camera[i]}

    def __repr__(self) -> str:  # grain checks a restored state against repr(source)
        return f"EpochWindows({self.cw.dir}, T={self.cw.window}, {self.order.size} draws)"


class EpochBatches:
    """A grain ``RandomAccessDataSource`` whose record ``k`` is the whole batch ``local[k]`` (one gather)."""

    def __init__(self, cw: CacheWindows, local):
        self.cw, self.local = cw, np.asarray(local)

    def __len__(self) -> int:
        return int(self.local.shape[0])

    def __getitem__(self, k):
        return self.cw.gather(self.local[k])

    def __repr__(self) -> str:
        return f"EpochBatches({self.cw.dir}, T={self.cw.window}, {self.local.shape} draws)"


def grain_loader(grain, cw, order, batch_local: int, threads: int, workers: int = 0, rows=None):
    """``grain.DataLoader`` over the epoch's draws ``order [steps, batch]``.

    Without ``rows``: one record per window, all processes' columns, grain sharding the records itself
    (``ShardByJaxProcess``) and batching them (``Batch``). With ``rows`` (this process's columns): one record
    per batch (:class:`EpochBatches`), ``NoSharding``; needed with worker processes, which are dealt the
    records round-robin and batch their own, so per-window records would be regrouped into other batches.
    """
    gp = grain.python
    read = gp.ReadOptions(num_threads=threads, prefetch_buffer_size=max(64, 4 * batch_local) if rows is None
                          else max(DEPTH, threads))
    if rows is None:
        source, ops, shard = EpochWindows(cw, order), [gp.Batch(batch_size=batch_local, drop_remainder=True)], \
            gp.ShardByJaxProcess(drop_remainder=True)
    else:
        source, ops, shard = EpochBatches(cw, order[:, rows]), [], gp.NoSharding()
    sampler = gp.IndexSampler(num_records=len(source), shuffle=False, num_epochs=1, seed=0, shard_options=shard)
    return gp.DataLoader(data_source=source, sampler=sampler, operations=ops, worker_count=workers,
                         worker_buffer_size=DEPTH, read_options=read)


def grain_dataset(grain, cw, local, threads: int, sharding, workers: int = 0):
    """grain's dataset API over this process's index batches ``local [steps, b]``: one gather per batch
    (the Prefetcher's own work), read threads, optionally worker processes, then grain's ``device_put``."""
    ds = grain.MapDataset.source(local).map(cw.gather)
    ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(DEPTH, threads)))
    if workers:
        ds = ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=workers, per_worker_buffer_size=DEPTH))
    return grain.experimental.device_put(ds, sharding, cpu_buffer_size=DEPTH, device_buffer_size=2)


def grain_windows(grain, cw, local, threads: int, sharding):
    """grain's dataset API per window: a source of this process's draws, read threads, ``.batch``,
    ``device_put``."""
    b = local.shape[1]
    ds = grain.MapDataset.source(EpochWindows(cw, local))
    ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=threads, prefetch_buffer_size=max(64, 4 * b)))
    ds = ds.batch(b, drop_remainder=True)
    return grain.experimental.device_put(ds, sharding, cpu_buffer_size=DEPTH, device_buffer_size=2)


# ------------------------------------------------------------------------------------------- checks


def host(batch) -> dict:
    return {k: np.asarray(v) for k, v in batch.items()}


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--dim", type=int, default=768)
    ap.add_argument("--window", type=int, default=16)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=100, help="batches timed per contender and round")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--threads", type=int, nargs="+", default=[0, 2],
                    help="read threads of the 'grain dataset' form (one gather per batch)")
    ap.add_argument("--window-threads", type=int, nargs="+", default=[0],
                    help="read threads of the per-window forms ('grain loader', 'grain windows')")
    ap.add_argument("--workers", type=int, default=0,
                    help="also time grain with this many worker processes (2 rounds after the others; 0: no)")
    args = ap.parse_args(argv)

    grain = import_grain()
    import jax

    import jaxadapter.distributed as distributed
    from jaxadapter.data import sampling
    from jaxadapter.training import loop as training

    mesh = distributed.data_mesh()
    sharding = distributed.batch_sharding(mesh)
    distributed.check_batch(args.batch, mesh)
    rows = distributed.local_rows(mesh, args.batch)
    bl = rows.stop - rows.start

    def put(b):
        return distributed.put_batch(b, mesh, args.batch)

    print(f"bench_grain: grain {_version('grain')}, jax {jax.__version__}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPUs, {jax.device_count()} {jax.default_backend()} device(s), load {load()}")
    with tempfile.TemporaryDirectory(prefix="bench_grain-") as tmp:
        t0 = time.perf_counter()
        cache = write_cache(Path(tmp) / "cache", args.episodes, args.frames, args.dim)
        windows = sampling.make_windows(cache.episodes, args.window)
        cw = CacheWindows(cache.dir, args.window, windows)
        sampler = sampling.BalancedSampler(windows, power=0.25)
        steps = len(windows) // args.batch
        print(f"  cache: {args.episodes} episodes x {args.frames} frames x {args.dim}-d float16 "
              f"({args.episodes * args.frames * args.dim * 2 / 1e6:.0f} MB, written in {time.perf_counter() - t0:.1f} s); "
              f"{len(windows)} windows of T={args.window}, batch {args.batch} ({steps} steps/epoch); "
              f"{args.batches} batches per contender and round, {args.rounds} rounds")

        def epoch_order(epoch: int, n: int) -> np.ndarray:
            """The first ``n`` steps of epoch ``epoch``'s draws, as _train_epoch makes them."""
            order = sampler.epoch(np.random.default_rng([0, epoch]))
            return order[: steps * args.batch].reshape(steps, args.batch)[:n]

        # ---- contenders: make(order [n, batch]) -> iterable of device batches (dicts)
        def prefetcher(order):
            pf = training.Prefetcher(windows, order[:, rows], DEPTH, put=put)
            try:
                yield from (b for b, _ in pf)
            finally:
                pf.close()

        def loader(n, workers=0, per_batch=False):
            r = rows if per_batch else None
            return lambda order: (put(b) for b in grain_loader(grain, cw, order, bl, n, workers, r))

        def dataset(n, workers=0):
            return lambda order: grain_dataset(grain, cw, order[:, rows], n, sharding, workers)

        def per_window(n):
            return lambda order: grain_windows(grain, cw, order[:, rows], n, sharding)

        contenders = {"prefetcher": prefetcher}
        contenders.update({f"grain dataset, {n} thr": dataset(n) for n in args.threads})
        contenders.update({f"grain windows, {n} thr": per_window(n) for n in args.window_threads})
        contenders.update({f"grain loader, {n} thr": loader(n) for n in args.window_threads})
        separate = {}
        if args.workers:
            separate = {f"grain dataset, {args.workers} procs": dataset(1, args.workers),
                        f"grain loader/batch, {args.workers} procs": loader(1, args.workers, True)}

        def consume(make, order, check=None):
            """(seconds to the first batch, seconds in all, windows) for one pass; ``check`` collects them."""
            t = time.perf_counter()
            it, first, n = iter(make(order)), None, 0
            try:
                for b in it:
                    jax.block_until_ready(b)
                    first = time.perf_counter() - t if first is None else first
                    n += b["feats"].shape[0]
                    if check is not None:
                        check.append(host(b))
            finally:
                getattr(it, "close", lambda: None)()
            return first, time.perf_counter() - t, n

        # ---- the same batches
        check = epoch_order(1, 4)
        want = [sampling.gather(windows, idx) for idx in check[:, rows]]
        for name, make in {**contenders, **separate}.items():
            got = []
            consume(make, check, got)
            if len(got) != len(want) or not all(same(g, w) for g, w in zip(got, want)):
                sys.exit(f"bench_grain: {name} does not deliver the Prefetcher's batches")
        print(f"  batches: all {len(contenders) + len(separate)} contenders delivered the same {len(want)} batches "
              "as sampling.gather of the same indices (bit-identical feats, prev, button, camera)")

        # ---- resumption after k batches: ours re-slices the epoch's order; grain restores iterator state
        order, k = epoch_order(2, 8), 3
        want = [sampling.gather(windows, idx) for idx in order[k:, rows]]
        ours = []
        consume(prefetcher, order[k:], ours)
        it = iter(grain_loader(grain, cw, order, bl, 1))
        for _ in range(k):
            next(it)
        state = it.get_state()  # bytes (JSON): would be stored with the checkpoint
        again = iter(grain_loader(grain, cw, order, bl, 1))
        again.set_state(state)
        theirs = [host(put(b)) for b in again]
        ds_it = iter(grain_dataset(grain, cw, order[:, rows], 1, sharding))
        for _ in range(k):
            next(ds_it)
        ds_state = ds_it.get_state()  # a dict
        ds_it.close()
        ds_again = iter(grain_dataset(grain, cw, order[:, rows], 1, sharding))
        ds_again.set_state(ds_state)
        theirs_ds = [host(b) for b in ds_again]
        ok = all(len(x) == len(want) and all(same(a, b) for a, b in zip(x, want)) for x in (ours, theirs, theirs_ds))
        print(f"  resumption after {k} of {len(order)} batches: Prefetcher(order[{k}:]), DataLoaderIterator.set_state"
              f"({len(state)}-byte JSON) and the dataset iterator's set_state({ds_state}) give the remaining "
              f"batches: {'the same' if ok else 'DIFFERENT'}")
        if not ok:
            sys.exit("bench_grain: a resumed loader did not continue with the remaining batches")

        # ---- timing: interleaved rounds, each on its own epoch's draws, the same for every contender
        for make in contenders.values():  # warm-up (thread pools, the first device_put)
            consume(make, epoch_order(9, 8))
        results = {name: [] for name in contenders}
        for r in range(args.rounds):
            order = epoch_order(10 + r, args.batches)
            for name in list(contenders)[:: 1 if r % 2 == 0 else -1]:  # turns, the order reversed every round
                results[name].append(consume(contenders[name], order))
        load_rounds = load()
        for name, make in separate.items():
            results[name] = [consume(make, epoch_order(10 + r, args.batches)) for r in range(2)]

        def rate(res):
            return float(np.median([n / total for _, total, n in res]))

        base = rate(results["prefetcher"])
        base_rounds = [n / total for _, total, n in results["prefetcher"]]
        print(f"  load average after the rounds: {load_rounds}")
        print(f"  {'':28s} {'windows/s':>9s} {'(min-max)':>13s} {'/ prefetcher':>12s} {'paired':>7s} {'1st batch':>9s} "
              f"{'after it':>8s}")
        for name, res in results.items():
            rates = [n / total for _, total, n in res]
            paired = f"{np.median([a / b for a, b in zip(rates, base_rounds)]):6.2f}x" if name in contenders else ""
            first = float(np.median([f for f, _, _ in res]))
            after = float(np.median([(n - bl) / (total - f) for f, total, n in res]))
            print(f"  {name:28s} {rate(res):9.0f} {f'({min(rates):.0f}-{max(rates):.0f})':>13s} "
                  f"{rate(res) / base:11.2f}x {paired:>7s} {1e3 * first:7.0f}ms {after:8.0f}")
        print("  (windows/s: median over the rounds of windows / seconds for the pass, start-up included; paired: "
              "median of the per-round ratios to the prefetcher; after it: windows/s after the first batch)")
        if separate:
            print(f"  ({', '.join(separate)}: 2 passes after the interleaved rounds, worker start-up in the 1st batch)")
        del cache
    return 0


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


if __name__ == "__main__":
    sys.exit(main())
