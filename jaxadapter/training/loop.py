"""Training an adapter on cached backbone features: the jitted step, epochs, evaluation, the run folder.

:func:`train` runs one adapter on one feature cache into a run folder::

    runs/NAME/
      run.json                  the configuration, the backbone (path, identity, kind), the split, counts
      checkpoint.safetensors    after every epoch, atomically (jaxadapter.training.checkpoint): params,
                                optimiser state, step, epoch, the prior correction, the configuration
      metrics.jsonl             {"kind": "train", ...} every ``log_every`` steps, {"kind": "epoch", ...}
      curves.png                train / val CE and val MAE against epoch (jaxadapter.training.plots), drawn
                                after the last epoch and after any epoch that ends 30 s after the last drawing
                                (:func:`draw_curves`, from the files above)
      val_windows.npz           the last epoch's per-window validation CE, MAE and change flags, from the same
                                evaluation pass (jaxadapter.training.bootstrap); a finished run resumed scores
                                its windows again

With ``writer`` (:class:`jaxadapter.utils.Background`, as :func:`jaxadapter.training.experiment.run_grid`
passes it) the checkpoints and figures are written in that thread while the training goes on.

It reads as its steps: :func:`plan_run` (split, windows, sampler, batch and step counts),
:func:`_init_or_resume` (fresh parameters, or the last checkpoint's), then per epoch :func:`_train_epoch`
(the steps over the sampler's draws), :func:`evaluate` (the validation windows) and :func:`_record_epoch`
(checkpoint, metrics line, curves, one log line).

The step (forward, hierarchical CE, gradients, ``optax.chain(clip_by_global_norm, adamw)`` with a
linear warm-up and a cosine decay) is one jitted function of ``(params, opt_state, batch)`` whose
parameter and optimiser buffers are donated. Batches are made in one place, :func:`make_batch`, called by
a background thread (:class:`Prefetcher`) into a bounded queue, so the step does not wait on the disk. At
the end of every epoch the validation windows (whole validation episodes, never resampled) are scored by
a jitted evaluation step: ``val_ce`` (and per head), ``val_mae``, ``val_acc_buttons``, ``val_acc_camera``
(:mod:`jaxadapter.training.losses`), with the logits corrected from the sampler's prior to the natural one
(:mod:`jaxadapter.data.sampling`). A NaN or infinite training loss stops the run with :class:`TrainError`;
the checkpoint of the last finished epoch is left untouched.

Runs are reproducible from ``seed``: the initial parameters come from ``PRNGKey(seed)`` and epoch ``e``'s
draws from ``numpy.random.default_rng([seed, e])``, so ``resume=True`` after an interruption continues
with exactly the batches, parameters and optimiser state the uninterrupted run would have had.

:func:`baselines` evaluates the class prior, "repeat the previous action" and, for VPT caches, VPT's own
pretrained head zero-shot, on the same validation windows (:mod:`jaxadapter.training.baselines`).
"""

from __future__ import annotations

import functools
import json
import math
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxadapter.distributed as distributed

from ..data import sampling
from ..errors import TrainError
from ..utils import (
    atomic_write_bytes,
    atomic_write_json,
    compiled_yet,
    progress_bar,
    put_until_stopped,
    restart_clock,
    run_or_submit,
)
from . import adapters, bootstrap, checkpoint, losses
from . import baselines as baseline_scores
from .config import AntiCopyConfig, DataConfig, OptimConfig, TrainConfig
from .plots import train_loss_label, training_curves

CHECKPOINT = "checkpoint.safetensors"
RUN_JSON = "run.json"
METRICS = "metrics.jsonl"
CURVES = "curves.png"
VAL_WINDOWS = bootstrap.VAL_WINDOWS  # the last epoch's per-window validation values (jaxadapter.training.bootstrap)
CURVES_EVERY_S = 30.0  # curves.png is redrawn after an epoch when the last drawing is this old, and at the end
RUN_FORMAT = "jaxadapter.run/2"
CHANGE_METRICS = ("ce_change", "mae_change", "acc_buttons_change", "acc_camera_change")


def backbone_label(kind: str) -> str:
    """The backbone's name in tables and plots: 'vpt', 'siglip2' (fixed-resolution SigLIP2 checkpoints load
    as the 'siglip' kind, NaFlex ones as 'siglip2'; the demo and the paper's grid use SigLIP2)."""
    return {"siglip": "siglip2", "siglip2": "siglip2"}.get(kind, kind)


# ---------------------------------------------------------------------------------------- data


@dataclass
class Data:
    """The split and windows of one cache under one configuration."""

    train_names: list
    val_names: list
    train: sampling.Windows
    val: sampling.Windows


def prepare_data(cache, cfg: TrainConfig) -> Data:
    """Split ``cache``'s episodes by episode and index the windows (T = ``cfg.window``) of both sides."""
    episodes = list(getattr(cache, "episodes", []) or [])
    where = getattr(cache, "dir", None) or "the feature cache"
    if not episodes:
        raise TrainError(f"{where}: no episodes to train on (is the data folder empty, or did extraction fail?)")
    train_names, val_names = sampling.split_episodes([e.name for e in episodes], cfg.data.val_fraction, cfg.seed)
    by_name = {e.name: e for e in episodes}
    longest = max(episodes, key=lambda e: int(e.length))
    if int(longest.length) < cfg.window:
        raise TrainError(
            f"{where}: window T={cfg.window} is longer than every episode (the longest, {longest.name}, has "
            f"{int(longest.length)} steps); use a smaller window"
        )
    stride = cfg.data.stride
    train = sampling.make_windows([by_name[n] for n in train_names], cfg.window, stride, "training episodes")
    val = sampling.make_windows([by_name[n] for n in val_names], cfg.window, stride, "validation episodes")
    return Data(train_names, val_names, train, val)


def make_batch(windows: sampling.Windows, idx, pad_to: int | None = None, put=jax.device_put,
               anti_copy: AntiCopyConfig | None = None, keep_history=None, keyframes=None) -> tuple[dict, int]:
    """The batch of windows ``idx`` on the device(s), and how many of its rows are real.

    ``{"feats" [B, T, D], "prev" [B, T-1, 42], "button" [B], "camera" [B], "prev_button" [B],
    "prev_camera" [B]}`` (:func:`sampling.gather`) and ``"weight" [B]``, each window's loss weight:
    ``anti_copy.change_weight`` where the target differs from the previous action, 1 elsewhere, times
    ``anti_copy.keyframe_weight`` where ``keyframes [len(windows)]`` (bool, :mod:`jaxadapter.training.keyframes`) marks
    the window. The
    ``anti_copy.ablation``'s input is withheld (:func:`sampling.withhold`); ``keep_history [len(idx)]`` bool,
    in training: the windows whose action history is kept, the others' is zeroed (history dropout).
    With ``pad_to``, a shorter ``idx`` is padded to that size by repeating its first window. ``put`` places
    it (default ``jax.device_put``; training puts this process's rows split over the data mesh,
    :func:`jaxadapter.distributed.put_batch`).
    """
    anti_copy = anti_copy or AntiCopyConfig()
    idx = np.asarray(idx)
    n = idx.size
    if pad_to is not None and n < pad_to:
        idx = np.concatenate([idx, np.full(pad_to - n, idx[0])])
    b = sampling.gather(windows, idx)
    b["feats"], b["prev"] = sampling.withhold(b["feats"], b["prev"], anti_copy.ablation)
    if keep_history is not None:
        keep = np.ones(idx.size, np.float32)
        keep[:n] = np.asarray(keep_history, np.float32)
        b["prev"] *= keep[:, None, None]
    chg = sampling.changed(b["button"], b["camera"], b["prev_button"], b["prev_camera"])
    b["weight"] = np.where(chg, np.float32(anti_copy.change_weight), np.float32(1.0))
    if keyframes is not None:
        b["weight"] *= np.where(np.asarray(keyframes)[idx], np.float32(anti_copy.keyframe_weight), np.float32(1.0))
    return put(b), n


class Prefetcher:
    """Makes batches (:func:`make_batch`) in a background thread into a bounded queue.

    ``Prefetcher(windows, index_batches, depth, pad_to, put, **batch_options)`` iterates over
    ``(batch_dict, n_valid)``, the batch already on the device, so that the consumer's step does not wait on
    the copy; an item of ``index_batches`` is the window indices, or ``(indices, keep_history)``;
    ``batch_options`` go to :func:`make_batch`. Errors in the thread are raised in the consumer; ``close``
    (or leaving the ``with``) stops the thread.
    """

    _END = object()

    def __init__(self, windows: sampling.Windows, index_batches, depth: int = 4, pad_to: int | None = None, put=None,
                 **batch_options):
        self.windows, self.batches, self.pad_to, self.options = windows, list(index_batches), pad_to, batch_options
        self.put = put or jax.device_put
        self.q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="jaxadapter-prefetch", daemon=True)
        self.thread.start()

    def _put(self, item) -> bool:
        return put_until_stopped(self.q, item, self.stop)

    def _run(self):
        try:
            for item in self.batches:
                idx, keep = item if isinstance(item, tuple) else (item, None)
                if not self._put(make_batch(self.windows, idx, self.pad_to, self.put, keep_history=keep, **self.options)):
                    return
            self._put(self._END)
        except BaseException as e:  # handed to the consumer
            self._put(e)

    def __iter__(self):
        while True:
            item = self.q.get()
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------------------------------ steps


def _decay_mask(params):
    """Weight decay on matrices only (not on biases, norms, gates, slopes)."""
    return jax.tree_util.tree_map(lambda x: x.ndim >= 2, params)


def make_optimizer(ocfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    """``ocfg``'s update rule over a run of ``total_steps`` steps (see :class:`OptimConfig`)."""
    warmup = int(round(ocfg.warmup * total_steps))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup > 0 else ocfg.lr, peak_value=ocfg.lr, warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1), end_value=ocfg.lr * 0.01,
    )
    return optax.chain(
        optax.clip_by_global_norm(ocfg.clip),
        optax.adamw(schedule, weight_decay=ocfg.weight_decay, mask=_decay_mask),
    )


def _cpu_compiler_options() -> dict | None:
    """XLA:CPU options for the train step (None on other backends).

    By default XLA:CPU hands dots *fused with their neighbours* (bias adds, the log-softmax's max, the
    LayerNorms) to YNNPACK; for these small matrices the fused kernels are slower than a plain YNNPACK
    dot followed by XLA's own elementwise fusion: the transformer step takes ~20% less time, the FiLM
    step ~15%, with bit-identical results (measured with ``benchmarks/bench_train.py``).
    """
    if jax.default_backend() != "cpu":
        return None
    return {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT"}


def _shardings(mesh, in_kinds: str, out_kinds: str) -> dict:
    """``jax.jit`` shardings for ``mesh``: ``r`` replicated, ``b`` split over ``"data"`` (rows of a batch)."""
    if mesh is None:
        return {}
    kind = {"r": distributed.replicated(mesh), "b": distributed.batch_sharding(mesh)}
    out = tuple(kind[k] for k in out_kinds)
    return {"in_shardings": tuple(kind[k] for k in in_kinds), "out_shardings": out if len(out) > 1 else out[0]}


def make_train_step(acfg: adapters.AdapterConfig, tx: optax.GradientTransformation, mesh=None):
    """``step(params, opt_state, batch) -> (params, opt_state, loss)``, jitted, params/opt_state donated.

    With ``mesh`` (:func:`jaxadapter.distributed.data_mesh`) the step is compiled for the batch split over
    its ``"data"`` axis and everything else replicated: XLA averages the gradients across devices itself.
    """

    def loss_fn(params, batch):
        bl, cl = adapters.apply(params, acfg, batch["feats"], batch["prev"])
        return losses.training_loss(bl, cl, batch["button"], batch["camera"], batch["weight"])

    @partial(jax.jit, donate_argnums=(0, 1), compiler_options=_cpu_compiler_options(), **_shardings(mesh, "rrb", "rrr"))
    def step(params, opt_state, batch):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


def make_eval_step(acfg: adapters.AdapterConfig, mesh=None):
    """``eval(params, batch, weight, ratio_button, ratio_camera) -> (metric sums, per-row values)`` (jitted;
    :func:`jaxadapter.training.losses.metric_sums` with ``with_rows``; with ``mesh``, batch and weights split over
    ``"data"``, the outputs replicated: the rows are a few floats each, and every process can read them)."""

    @partial(jax.jit, **_shardings(mesh, "rbbrr", "rr"))
    def evaluate(params, batch, weight, ratio_b, ratio_c):
        bl, cl = adapters.apply(params, acfg, batch["feats"], batch["prev"])
        return losses.metric_sums(bl + ratio_b, cl + ratio_c, batch["button"], batch["camera"], weight,
                                  batch["prev_button"], batch["prev_camera"], with_rows=True)

    return evaluate


@functools.lru_cache(maxsize=8)
def _compiled(acfg: adapters.AdapterConfig, ocfg: OptimConfig, total_steps: int, mesh=None):
    """(optimizer, train step, eval step) for one adapter, schedule and mesh; cached so that runs with the
    same configuration in one process (a resume, a test suite) compile once."""
    tx = make_optimizer(ocfg, total_steps)
    # the state's init jitted: eagerly it is a call per leaf, 50-60 ms a run at the demo's sizes, 3 ms jitted
    tx = optax.GradientTransformation(jax.jit(tx.init), tx.update)
    return tx, make_train_step(acfg, tx, mesh), make_eval_step(acfg, mesh)


def evaluate(params, acfg, windows: sampling.Windows, ratio, eval_batch: int = 256, prefetch: int = 4, eval_step=None,
             mesh=None, ablation: str = "none", with_windows: bool = False):
    """Metrics of ``params`` over every window of ``windows`` (see :func:`jaxadapter.losses.metrics_from_sums`),
    with the ``ablation``'s input withheld as in training.

    Batches are split over ``mesh`` (default: every device) as in training, each process gathering only
    its rows; the batch is rounded up to a multiple of the devices, padding rows weigh 0. With
    ``with_windows``: ``(metrics, rows)``, ``rows`` the per-window values of the same pass, numpy ``[len(windows)]``
    in the windows' order (``ce``, ``mae``, ``change``: :func:`jaxadapter.training.losses.metric_sums`).
    """
    mesh = mesh if mesh is not None else distributed.data_mesh()
    eval_step = eval_step or make_eval_step(acfg, mesh)
    n = len(windows)
    bs = -(-min(eval_batch, n) // mesh.size) * mesh.size
    rows = distributed.local_rows(mesh, bs)
    batches, weights = [], []
    for i in range(0, n, bs):
        idx = np.arange(i, min(i + bs, n))
        w = np.zeros(bs, np.float32)
        w[: idx.size] = 1.0
        idx = np.concatenate([idx, np.full(bs - idx.size, idx[0])])
        batches.append(idx[rows])
        weights.append(distributed.put_batch({"w": w[rows]}, mesh, bs)["w"])
    params, ratio = distributed.replicate((params, tuple(ratio)), mesh)
    total, rows = None, []
    with Prefetcher(windows, batches, prefetch, put=lambda b: distributed.put_batch(b, mesh, bs),
                    anti_copy=AntiCopyConfig(ablation=ablation)) as pf:
        for (batch, _), w in zip(pf, weights):
            s, r = eval_step(params, batch, w, ratio[0], ratio[1])
            total = s if total is None else jax.tree_util.tree_map(jnp.add, total, s)
            if with_windows:
                rows.append(r)
    metrics = losses.metrics_from_sums(jax.device_get(total))
    if not with_windows:
        return metrics
    rows = jax.device_get(rows)  # per batch, every row of the global batch (padding last)
    return metrics, {k: np.concatenate([np.asarray(r[k]) for r in rows])[:n] for k in rows[0]}


def _val_record(m: dict) -> dict:
    return {
        "val_ce": m["ce"],
        "val_ce_buttons": m["ce_buttons"],
        "val_ce_camera": m["ce_camera"],
        "val_ce_camera_on": m["ce_camera_on"],
        "val_mae": m["mae"],
        "val_acc_buttons": m["acc_buttons"],
        "val_acc_camera": m["acc_camera"],
        **{f"val_{k}": m[k] for k in CHANGE_METRICS},
    }


# ---------------------------------------------------------------------------------------- run files


@dataclass(frozen=True)
class RunFiles:
    """The files of one run folder."""

    dir: Path

    @property
    def name(self) -> str:
        return self.dir.name

    @property
    def checkpoint(self) -> Path:
        return self.dir / CHECKPOINT

    @property
    def metrics(self) -> Path:
        return self.dir / METRICS

    @property
    def run_json(self) -> Path:
        return self.dir / RUN_JSON

    @property
    def curves(self) -> Path:
        return self.dir / CURVES

    @property
    def val_windows(self) -> Path:
        return self.dir / VAL_WINDOWS


def _read_metrics(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    out = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # a line torn by an interruption: it followed the last checkpoint anyway
                break
            raise TrainError(f"{path}: line {i + 1} is not JSON; cannot resume this run's metrics") from None
    return out


def _write_metrics(path: Path, records: list[dict]) -> None:
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in records).encode())


def _append_metrics(path: Path, records: list[dict]) -> None:
    # appending is not atomic, but a torn last line only ever follows the last checkpoint and is dropped
    # (rewritten) by a resume.
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")


def _json_float(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _backbone_info(cache, backbone_path=None, placed_at=None) -> dict:
    """run.json's ``backbone``: the folders recorded twice, absolute (``path``, ``cache_dir``) and relative to the
    run folder (``path_from_run``, ``cache_dir_from_run``: a clone or copy moved with its weights and caches);
    :func:`recorded_folder` finds them again. ``backbone_path``: the folder the backbone was loaded from
    (default: the one the cache's manifest names); ``placed_at``: where the run folder ends up (default: where
    it trains)."""
    manifest = getattr(cache, "manifest", None) or {}
    path = str(backbone_path or "") or manifest.get("backbone_path") or None
    n = manifest.get("num_params")
    if n is None and path:
        n = _count_saved_params(Path(path) / "params.safetensors")
    kind = getattr(cache, "kind", manifest.get("kind"))
    cache_dir = str(getattr(cache, "dir", "") or "")
    return {
        "kind": kind,
        "label": backbone_label(kind),
        "identity": getattr(cache, "identity", manifest.get("identity")),
        **_recorded("path", path, placed_at),
        "feature_dim": int(cache.feature_dim),
        "num_params": n,
        **_recorded("cache_dir", cache_dir, placed_at),
    }


def _recorded(key: str, path, placed_at) -> dict:
    """``{key: absolute path, key_from_run: the same relative to the run folder placed_at}`` ("" or None kept)."""
    if not path:
        return {key: path}
    absolute = Path(os.path.abspath(path))
    out = {key: str(absolute)}
    if placed_at is not None:
        out[f"{key}_from_run"] = os.path.relpath(absolute, os.path.abspath(placed_at))
    return out


def recorded_folder(run_dir, backbone: dict, key: str = "path") -> tuple[Path | None, list[str]]:
    """Where a folder that run.json's ``backbone`` records (``key``: ``"path"``, the backbone folder, or
    ``"cache_dir"``, the feature cache) is now, and the places tried, in this order: the absolute path recorded;
    the path recorded relative to the run folder (``KEY_from_run``: the runs moved or cloned together with
    their weights and caches); a relative path recorded by an older run, taken from the current folder.
    (A folder given on the command line, ``--backbone``, comes before all of them; the callers see to it.)"""
    tried: list[str] = []
    rel = backbone.get(f"{key}_from_run")
    for p in (backbone.get(key), str(Path(run_dir) / rel) if rel else None):
        if p and p not in tried:
            tried.append(p)
            if Path(p).is_dir():
                return Path(p), tried
    return None, tried


def _count_saved_params(path: Path) -> int | None:
    """Scalars in a safetensors file, from its header only (None if it cannot be read)."""
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as f:
            return int(sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys()))
    except Exception:  # informational only: the budget warning then says the size is unknown
        return None


# --------------------------------------------------------------------------------------------- train


@dataclass
class RunPlan:
    """What one configuration makes of one cache: windows, sampler, batch and step counts, baselines."""

    data: Data
    sampler: sampling.BalancedSampler
    ratio: tuple  # the prior correction, numpy (button [8641], camera [121])
    batch: int
    steps_per_epoch: int
    total_steps: int
    backbone: dict
    prior_baseline: dict
    mesh: object  # the 1-D "data" mesh over every device of every process
    rows: slice  # the rows of each batch this process gathers
    write: bool  # only process 0 writes the run folder
    keyframes: np.ndarray | None = None  # bool [training windows]: weighed anti_copy.keyframe_weight (train's keyframes)


@dataclass
class RunState:
    """Where a run stands after its last finished epoch (``epoch`` 0: none yet)."""

    params: dict
    opt_state: object
    step: int = 0
    epoch: int = 0
    epochs: list = field(default_factory=list)  # public per-epoch records
    curves_drawn_at: float = 0.0  # time.perf_counter() of the last curves.png, or of this process's start on the run


def plan_run(cache, cfg: TrainConfig, log=print, name: str = "run", backbone_path=None, placed_at=None) -> RunPlan:
    """Split, windows and class-balanced sampler of ``cache`` under ``cfg``; logs what it found.
    ``backbone_path``, ``placed_at``: what run.json records of the backbone (:func:`_backbone_info`)."""
    if int(cache.feature_dim) != cfg.adapter.feature_dim:
        raise TrainError(f"{getattr(cache, 'dir', None) or 'the feature cache'}: has {int(cache.feature_dim)}-d features "
                         f"but the adapter configuration says feature_dim {cfg.adapter.feature_dim}")
    data = prepare_data(cache, cfg)
    if data.train.skipped or data.val.skipped:
        log(f"[{name}] skipped {len(data.train.skipped)} training and {len(data.val.skipped)} validation episodes "
            f"shorter than the window T={cfg.window}")
    sampler = sampling.BalancedSampler(data.train, cfg.data.balance_power, cfg.data.balance_key)
    mesh = distributed.data_mesh()  # data-parallel over every device of every process
    distributed.check_batch(cfg.data.batch, mesh)
    batch = max(min(cfg.data.batch, len(data.train)) // mesh.size, 1) * mesh.size
    steps = max(len(data.train) // batch, 1)
    log(f"[{name}] {len(data.train_names)} training episodes ({len(data.train)} windows), "
        f"{len(data.val_names)} validation episodes ({len(data.val)} windows); T={cfg.window}, "
        f"stride {cfg.data.stride}, batch {batch}, {steps} steps/epoch x {cfg.epochs} epochs")
    log(f"[{name}] {sampler.describe()}")
    return RunPlan(data, sampler, sampler.log_prior_ratio(), batch, steps, steps * cfg.epochs,
                   _backbone_info(cache, backbone_path, placed_at),
                   baseline_scores.prior(data.train, data.val), mesh, distributed.local_rows(mesh, batch), distributed.is_main())


def _init_or_resume(run: RunFiles, plan: RunPlan, cfg: TrainConfig, tx, resume: bool, log) -> RunState:
    """Fresh parameters (the output biases at the sampled prior) and optimiser state; or, with ``resume``
    and a checkpoint in the folder, the checkpoint's, with the metrics cut back to its epoch."""
    if resume and run.checkpoint.is_file():
        like = jax.eval_shape(tx.init, adapters.abstract(cfg.adapter))
        ck = checkpoint.load(run.checkpoint, expect=cfg, opt_like=like)
        kept = [r for r in _read_metrics(run.metrics) if int(r.get("epoch", 0)) <= ck.epoch]
        if plan.write:
            _write_metrics(run.metrics, kept)
        log(f"[{run.name}] resuming after epoch {ck.epoch} (step {ck.step}) from {run.checkpoint}")
        epochs = [_public_epoch(r) for r in kept if r.get("kind") == "epoch"]
        return RunState(ck.params, ck.opt_state, ck.step, ck.epoch, epochs)
    if resume:
        log(f"[{run.name}] nothing to resume in {run.dir}; starting a new run")
    if plan.write:
        for p in (run.checkpoint, run.metrics):
            p.unlink(missing_ok=True)
        _write_metrics(run.metrics, [])
    params = adapters.init(jax.random.PRNGKey(cfg.seed), cfg.adapter)
    log_prior = plan.sampler.sampled_log_prior()
    params = adapters.set_output_prior(params, *log_prior)
    params = adapters.set_copy_prior(params, *baseline_scores.stay_logits(plan.data.train, *log_prior))
    return RunState(params, tx.init(params))


def _write_run_json(run: RunFiles, plan: RunPlan, cfg: TrainConfig, n_params: int, cache) -> None:
    if not plan.write:
        return
    d = plan.data
    atomic_write_json(run.run_json, {
        "format": RUN_FORMAT,
        "name": run.name,
        "train_config": cfg.to_dict(),
        "backbone": plan.backbone,
        "feature_dim": int(cache.feature_dim),
        "reader_options": (getattr(cache, "manifest", None) or {}).get("reader_options"),
        "params": n_params,
        "split": {"seed": cfg.seed, "val_fraction": cfg.data.val_fraction, "train": d.train_names, "val": d.val_names},
        "windows": {"train": len(d.train), "val": len(d.val), "skipped_train": list(d.train.skipped),
                    "skipped_val": list(d.val.skipped)},
        "sampler": plan.sampler.histograms(),
        "prior_baseline": plan.prior_baseline,
        "batch": plan.batch,
        "steps_per_epoch": plan.steps_per_epoch,
    })


class _LossLog:
    """The training losses of one epoch: kept on the device, checked and written every ``log_every`` steps.

    Reading a loss back waits for its step, so they are read in groups; a non-finite one stops the run
    (with an ``error`` line in the metrics) while the last epoch's checkpoint is still untouched.
    """

    def __init__(self, run: RunFiles, state: RunState, plan: RunPlan, cfg: TrainConfig, epoch: int, bar):
        self.run, self.state, self.plan, self.cfg, self.epoch, self.bar = run, state, plan, cfg, epoch, bar
        self.pending: list = []  # (step, device loss)
        self.losses: list[float] = []
        self.t0 = time.perf_counter()

    def add(self, step: int, loss) -> None:
        self.pending.append((step, loss))
        if len(self.pending) >= self.cfg.log_every:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        vals = np.asarray(jax.device_get([loss for _, loss in self.pending]), np.float64)
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            self._stop(self.pending[int(bad[0])][0], vals[int(bad[0])])
        self.losses.extend(vals.tolist())
        step = self.pending[-1][0]
        done = len(self.losses) * self.plan.batch
        rec = {"kind": "train", "epoch": self.epoch, "step": step, "epoch_frac": step / self.plan.steps_per_epoch,
               "loss": float(vals.mean()), "samples_per_s": done / max(time.perf_counter() - self.t0, 1e-9)}
        if self.plan.write:
            _append_metrics(self.run.metrics, [rec])
        self.bar.set_postfix_str(f"loss {rec['loss']:.4f}")
        self.pending = []

    def _stop(self, step: int, value: float):
        if self.plan.write:
            _append_metrics(self.run.metrics, [{"kind": "error", "epoch": self.epoch, "step": step, "loss": None,
                                                "message": f"non-finite loss {value}"}])
        last = self.state.epoch
        where = (f"the last good checkpoint, {self.run.checkpoint} (epoch {last}), is kept" if last
                 else "no epoch had finished, so there is no checkpoint")
        raise TrainError(f"{self.run.dir}: training loss became {value} at step {step} (epoch {self.epoch}); "
                         f"stopped; {where}. Lower the learning rate (now {self.cfg.optim.lr:g}) or check the features")


def _train_epoch(run: RunFiles, state: RunState, plan: RunPlan, cfg: TrainConfig, epoch: int, train_step) -> dict:
    """One pass over epoch ``epoch``'s draws, updating ``state`` in place; returns its timings and loss."""
    t0 = time.perf_counter()
    order = plan.sampler.epoch(np.random.default_rng([cfg.seed, epoch]))
    order = order[: plan.steps_per_epoch * plan.batch].reshape(plan.steps_per_epoch, plan.batch)
    # history dropout: which windows keep their action history, drawn per (seed, epoch) like the order
    keep = np.random.default_rng([cfg.seed, epoch, 1]).random(order.shape) >= cfg.anti_copy.history_dropout
    wait = 0.0  # time the step loop spent waiting for the loader
    with progress_bar(plan.steps_per_epoch * plan.batch, f"[{run.name}] epoch {epoch}/{cfg.epochs}",
                      unit="samples") as bar, Prefetcher(plan.data.train, list(zip(order[:, plan.rows], keep[:, plan.rows])),
                                           cfg.data.prefetch, put=lambda b: distributed.put_batch(b, plan.mesh, plan.batch),
                                           anti_copy=cfg.anti_copy, keyframes=plan.keyframes) as batches:
        log = _LossLog(run, state, plan, cfg, epoch, bar)
        compiling = not compiled_yet(train_step)
        if compiling:  # the first step waits for XLA; the bar says so, and counts its rate after it
            bar.set_postfix_str("compiling the train step")
        it = iter(batches)
        while True:
            tw = time.perf_counter()
            item = next(it, None)
            wait += time.perf_counter() - tw
            if item is None:
                break
            state.params, state.opt_state, loss = train_step(state.params, state.opt_state, item[0])
            state.step += 1
            log.add(state.step, loss)
            bar.update(plan.batch)
            if compiling:
                compiling = False
                restart_clock(bar)
        log.flush()
    seconds = time.perf_counter() - t0
    return {"train_loss": float(np.mean(log.losses)), "train_seconds": seconds, "loader_wait_seconds": wait,
            "train_samples_per_s": plan.steps_per_epoch * plan.batch / seconds}


def draw_curves(run_dir) -> Path:
    """``run_dir/curves.png`` (:func:`jaxadapter.training.plots.training_curves`) from the run's files: the losses
    and epoch records of ``metrics.jsonl``, the title and the class prior's line from ``run.json``."""
    run = RunFiles(Path(run_dir))
    info = json.loads(run.run_json.read_text())
    records = _read_metrics(run.metrics)
    epochs = [r for r in records if r.get("kind") == "epoch"]
    points = [(r["epoch_frac"], r["loss"]) for r in records if r.get("kind") == "train" and r.get("loss") is not None]
    title = f"{run.name}: {info['train_config']['adapter']['kind']} adapter on {info['backbone']['label']}"
    anti_copy = info["train_config"].get("anti_copy", {})
    label = train_loss_label(anti_copy.get("change_weight", 1.0), anti_copy.get("keyframe_weight", 1.0),
                             info["train_config"].get("log_every") if points else None)
    return training_curves(run.curves, epochs, points, info.get("prior_baseline"), title=title, train_label=label)


def _record_epoch(run: RunFiles, state: RunState, plan: RunPlan, cfg: TrainConfig, rec: dict, log, writer=None,
                  last_curves: bool = True) -> None:
    """Checkpoint, metrics line, curves (process 0; written by ``writer``, a :class:`jaxadapter.utils.Background`,
    if given) and a log line for the epoch just finished (``rec``)."""
    state.epoch = rec["epoch"]
    state.epochs.append(_public_epoch(rec))
    if plan.write:
        checkpoint.save(run.checkpoint, state.params, state.opt_state, config=cfg, step=state.step,
                        epoch=rec["epoch"], ratio=plan.ratio, writer=writer)
        _append_metrics(run.metrics, [rec])
        # a figure costs 0.3-0.6 s: drawn for the last epoch, and between only where epochs are long
        last = rec["epoch"] == cfg.epochs
        if (last and last_curves) or (not last and time.perf_counter() - state.curves_drawn_at >= CURVES_EVERY_S):
            run_or_submit(writer, draw_curves, run.dir)
            state.curves_drawn_at = time.perf_counter()
    log(f"[{run.name}] epoch {rec['epoch']}/{cfg.epochs}: train loss {rec['train_loss']:.4f}, val CE {_f(rec['val_ce'])} "
        f"(buttons {_f(rec['val_ce_buttons'])}, camera {_f(rec['val_ce_camera'])}), val MAE {_f(rec['val_mae'], 5)}, "
        f"acc buttons {_f(rec['val_acc_buttons'])} camera {_f(rec['val_acc_camera'])} (on change steps "
        f"{_f(rec['val_acc_buttons_change'])} / {_f(rec['val_acc_camera_change'])}); "
        f"{rec['train_samples_per_s']:.0f} samples/s, {rec['seconds']:.1f}s")


def train(cache, run_dir, cfg: TrainConfig, resume: bool = False, log=print, writer=None,
          last_curves: bool = True, backbone_path=None, placed_at=None, keyframes=None) -> dict:
    """Train ``cfg.adapter`` on ``cache`` into ``run_dir``; returns the run's record.

    ``{"backbone": label, "adapter": kind, "params", "epochs": [{"epoch", "train_loss", "val_ce",
    "val_ce_buttons", "val_ce_camera", "val_ce_camera_on", "val_mae", "val_acc_buttons",
    "val_acc_camera", "step", "seconds", ...}, ...], "run_dir"}``. With ``resume`` a run whose checkpoint
    exists continues after its last finished epoch (the configuration must be the same); without, the
    folder's previous checkpoint and metrics are replaced. ``writer`` (a :class:`jaxadapter.utils.Background`)
    writes the run's checkpoints and draws its ``curves.png`` off this thread (a resume cuts the metrics back
    to the checkpoint, should one be lost); ``last_curves=False`` leaves the figure after the last epoch to
    the caller (:func:`draw_curves`; :func:`jaxadapter.training.experiment.run_grid` draws it once the run's
    folder is in place). ``backbone_path``: the backbone folder the cache was made with, as run.json records it
    (default: the one the cache's manifest names); ``placed_at``: where the run folder will be once in place, if
    it trains elsewhere (an ``--overwrite`` trains under ``.overwrite/``), for run.json's relative paths.
    ``keyframes``: bool ``[training windows]``, the windows that weigh ``cfg.anti_copy.keyframe_weight`` in the loss
    (:func:`jaxadapter.training.keyframes.mark`).
    """
    if not isinstance(cfg, TrainConfig):
        raise TrainError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    run = RunFiles(Path(run_dir))
    plan = plan_run(cache, cfg, log, run.name, backbone_path, placed_at or run.dir)
    if keyframes is not None:
        if np.shape(keyframes) != (len(plan.data.train),):
            raise TrainError(f"[{run.name}] keyframes mark {np.shape(keyframes)} windows, the run has "
                             f"{len(plan.data.train)} training windows")
        plan.keyframes = np.asarray(keyframes, bool)
        log(f"[{run.name}] keyframes: {int(plan.keyframes.sum())} of {plan.keyframes.size} training windows weigh "
            f"{cfg.anti_copy.keyframe_weight:g}x")
    tx, train_step, eval_step = _compiled(cfg.adapter, cfg.optim, plan.total_steps, plan.mesh)
    n_params = adapters.param_count(cfg.adapter)
    adapters.check_budget(n_params, plan.backbone["num_params"], log=lambda m: log(f"[{run.name}] {m}"))
    if plan.write:
        run.dir.mkdir(parents=True, exist_ok=True)
    state = _init_or_resume(run, plan, cfg, tx, resume, log)
    state.params, state.opt_state = distributed.replicate((state.params, state.opt_state), plan.mesh)
    _write_run_json(run, plan, cfg, n_params, cache)
    ratio = jax.device_put(tuple(plan.ratio))
    state.curves_drawn_at = time.perf_counter()  # the first figure after CURVES_EVERY_S of training, or at the end
    rows = None  # the last epoch's per-window validation values, once scored
    for epoch in range(state.epoch + 1, cfg.epochs + 1):
        t0 = time.perf_counter()
        stats = _train_epoch(run, state, plan, cfg, epoch, train_step)
        te = time.perf_counter()
        m = evaluate(state.params, cfg.adapter, plan.data.val, ratio, cfg.data.eval_batch, cfg.data.prefetch, eval_step,
                     plan.mesh, cfg.anti_copy.ablation, with_windows=epoch == cfg.epochs)
        m, rows = m if epoch == cfg.epochs else (m, None)
        rec = {"kind": "epoch", "epoch": epoch, "step": state.step, **stats,
               **{k: _json_float(v) for k, v in _val_record(m).items()},
               "seconds": time.perf_counter() - t0, "eval_seconds": time.perf_counter() - te}
        _record_epoch(run, state, plan, cfg, rec, log, writer, last_curves)
    if rows is None and state.epoch == cfg.epochs:  # finished before: its values scored again (one pass)
        _, rows = evaluate(state.params, cfg.adapter, plan.data.val, ratio, cfg.data.eval_batch, cfg.data.prefetch,
                           eval_step, plan.mesh, cfg.anti_copy.ablation, with_windows=True)
    if rows is not None and plan.write:
        run_or_submit(writer, bootstrap.write_windows, run.val_windows, rows, plan.data.val, state.epoch)
    return {"backbone": plan.backbone["label"], "adapter": cfg.adapter.kind, "params": n_params,
            "epochs": state.epochs, "run_dir": str(run.dir)}


def load_run(run_dir) -> dict:
    """Everything needed to use a trained adapter: ``{"run", "config", "params", "ratio", "epoch"}``.

    ``run`` is ``run.json``; ``config`` the :class:`TrainConfig` (``config.adapter`` the adapter's);
    ``params`` are jnp arrays; ``ratio`` the prior correction of each head.
    """
    run = RunFiles(Path(run_dir))
    if not run.run_json.is_file():
        raise TrainError(f"{run.dir}: not a training run folder (no {RUN_JSON}; make one with train.py)")
    try:
        info = json.loads(run.run_json.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TrainError(f"{run.run_json}: unreadable ({type(e).__name__}: {e})") from None
    if info.get("format") != RUN_FORMAT:
        raise TrainError(f"{run.run_json}: not a jaxadapter run file of format {RUN_FORMAT} (format "
                         f"{info.get('format')!r}); train it again")
    ck = checkpoint.load(run.checkpoint)
    return {"run": info, "config": ck.config, "params": ck.params,
            "ratio": jax.device_put(tuple(ck.ratio)), "epoch": ck.epoch}


def _f(v, digits: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _public_epoch(r: dict) -> dict:
    keys = ("epoch", "train_loss", "val_ce", "val_ce_buttons", "val_ce_camera", "val_ce_camera_on", "val_mae",
            "val_acc_buttons", "val_acc_camera", *(f"val_{k}" for k in CHANGE_METRICS), "step", "seconds",
            "train_seconds", "eval_seconds", "loader_wait_seconds")
    return {k: r.get(k) for k in keys}


# ------------------------------------------------------------------------------------------ baselines


def baselines(cache, cfg: TrainConfig) -> dict:
    """The baselines (:mod:`jaxadapter.training.baselines`: class prior, copy-the-last-action, VPT's own head
    where the cache has it) on the validation windows of ``cfg``'s split, fitted on its training windows."""
    data = prepare_data(cache, cfg)
    return baseline_scores.evaluate(data.train, data.val, cache.episodes)


__all__ = [
    "DataConfig",
    "OptimConfig",
    "Prefetcher",
    "RunFiles",
    "TrainConfig",
    "TrainError",
    "backbone_label",
    "baselines",
    "draw_curves",
    "evaluate",
    "load_run",
    "make_batch",
    "make_eval_step",
    "make_optimizer",
    "make_train_step",
    "plan_run",
    "prepare_data",
    "recorded_folder",
    "train",
]
