"""Training an adapter on cached backbone features: the jitted step, epochs, evaluation and checkpoints.

:func:`train` runs one adapter on one feature cache into a run folder::

    runs/NAME/
      run.json                  the configuration, the backbone (path, identity, kind), the split, counts
      checkpoint.safetensors    after every epoch, atomically: params, optimiser state, step, epoch,
                                the prior correction; the configuration in the metadata
      metrics.jsonl             {"kind": "train", ...} every ``log_every`` steps, {"kind": "epoch", ...}
      curves.png                train / val CE and val MAE against epoch (jaxadapter.plots)

The step (forward, hierarchical CE, gradients, ``optax.chain(clip_by_global_norm, adamw)`` with a
linear warm-up and a cosine decay) is one jitted function whose parameter and optimiser buffers are
donated. Batches are gathered from the memory-mapped cache by a background thread into a bounded
queue, so the step does not wait on the disk. At the end of every epoch the validation windows (whole
validation episodes, never resampled) are scored by a jitted evaluation step: ``val_ce`` (and per head),
``val_mae``, ``val_acc_buttons``, ``val_acc_camera`` (:mod:`jaxadapter.losses`), with the logits corrected
from the sampler's prior to the natural one (:mod:`jaxadapter.sampling`). A NaN or infinite training loss
stops the run with :class:`TrainError`; the checkpoint of the last finished epoch is left untouched.

Runs are reproducible from ``seed``: the initial parameters come from ``PRNGKey(seed)`` and epoch ``e``'s
draws from ``numpy.random.default_rng([seed, e])``, so ``resume=True`` after an interruption continues
with exactly the batches, parameters and optimiser state the uninterrupted run would have had.

:func:`baselines` evaluates the class prior (training-set frequencies) and, for VPT caches, VPT's own
pretrained head zero-shot, on the same validation targets.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import queue
import threading
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..actions import CAMERA_ON_TABLE, binary_marginals_numpy, binary_vector, classes_to_factored
from ..data import sampling
from ..errors import TrainError
from ..utils import atomic_write_bytes, atomic_write_json, flatten, progress_bar, put_until_stopped, unflatten
from . import adapters, losses
from .plots import training_curves

CHECKPOINT = "checkpoint.safetensors"
RUN_JSON = "run.json"
METRICS = "metrics.jsonl"
CURVES = "curves.png"
CKPT_FORMAT = "jaxadapter.train/1"
RUN_FORMAT = "jaxadapter.run/1"


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on. ``warmup`` is a fraction of the total number of steps.

    Adapter widths: ``width``, ``depth``, ``heads``, ``mlp_ratio`` (transformer); ``width``, ``hidden``,
    ``film_depth``, ``context`` (FiLM). ``balance_power`` / ``balance_key``: see
    :class:`jaxadapter.sampling.BalancedSampler`.
    """

    adapter: str = "transformer"
    window: int = 16
    stride: int = 1
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 0.05
    warmup: float = 0.05
    epochs: int = 4
    clip: float = 1.0
    seed: int = 0
    balance_power: float = 0.25
    balance_key: str = "button"
    val_fraction: float = 0.2
    width: int = 128
    depth: int = 2
    heads: int = 4
    mlp_ratio: int = 2
    hidden: int = 256
    film_depth: int = 2
    context: int = 128
    eval_batch: int = 256
    log_every: int = 25
    prefetch: int = 4
    precision: str = "fp32"  # the adapter's products: "fp32" or "bf16" (mixed precision, see adapters.py)

    def __post_init__(self):
        if self.adapter not in ("transformer", "film"):
            raise TrainError(f"adapter must be 'transformer' or 'film', got {self.adapter!r}")
        for name in ("window", "stride", "batch", "epochs", "eval_batch", "log_every", "prefetch"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise TrainError(f"{name} must be a positive integer, got {v!r}")
        if self.window < 2:
            raise TrainError(f"window must be >= 2 (T frames and T-1 previous actions), got {self.window}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"lr must be a positive number, got {self.lr}")
        if not 0 <= self.warmup < 1:
            raise TrainError(f"warmup is a fraction of the steps, in [0, 1), got {self.warmup}")
        if self.weight_decay < 0 or self.clip <= 0:
            raise TrainError(f"weight_decay must be >= 0 and clip > 0, got {self.weight_decay} and {self.clip}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise TrainError(f"unknown training option {unknown[0]!r}")
        return cls(**d)


def adapter_config(cfg: TrainConfig, feature_dim: int) -> adapters.AdapterConfig:
    """The adapter configuration a training configuration asks for, for ``feature_dim``-d features."""
    if cfg.adapter == "transformer":
        return adapters.make_config(
            "transformer", feature_dim, cfg.window, width=cfg.width, depth=cfg.depth, heads=cfg.heads,
            mlp_ratio=cfg.mlp_ratio, precision=cfg.precision,
        )
    return adapters.make_config(
        "film", feature_dim, cfg.window, width=cfg.width, hidden=cfg.hidden, depth=cfg.film_depth, context=cfg.context,
        precision=cfg.precision,
    )


# ---------------------------------------------------------------------------------------- data


@dataclass
class Data:
    """The split and windows of one cache under one configuration."""

    train_names: list
    val_names: list
    train: sampling.Windows
    val: sampling.Windows


def prepare_data(cache, cfg: TrainConfig) -> Data:
    """Split ``cache``'s episodes by episode and index the windows of both sides."""
    episodes = list(getattr(cache, "episodes", []) or [])
    where = getattr(cache, "dir", None) or "the feature cache"
    if not episodes:
        raise TrainError(f"{where}: no episodes to train on (is the data folder empty, or did extraction fail?)")
    train_names, val_names = sampling.split_episodes([e.name for e in episodes], cfg.val_fraction, cfg.seed)
    by_name = {e.name: e for e in episodes}
    longest = max(episodes, key=lambda e: int(e.length))
    if int(longest.length) < cfg.window:
        raise TrainError(
            f"{where}: window T={cfg.window} is longer than every episode (the longest, {longest.name}, has "
            f"{int(longest.length)} steps); use a smaller window"
        )
    train = sampling.make_windows([by_name[n] for n in train_names], cfg.window, cfg.stride, "training episodes")
    val = sampling.make_windows([by_name[n] for n in val_names], cfg.window, cfg.stride, "validation episodes")
    return Data(train_names, val_names, train, val)


class Prefetcher:
    """Gathers batches of windows in a background thread into a bounded queue.

    ``Prefetcher(windows, index_batches, depth)`` iterates over ``(batch_dict, n_valid)``, the batch already
    on the default device (``jax.device_put``); batches of
    ``index_batches`` shorter than the longest are padded by repeating their first window
    (``n_valid`` says how many rows are real). Errors in the thread are raised in the consumer.
    """

    _END = object()

    def __init__(self, windows: sampling.Windows, index_batches, depth: int = 4, pad_to: int | None = None):
        self.windows, self.batches, self.pad_to = windows, list(index_batches), pad_to
        self.q: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="jaxadapter-prefetch", daemon=True)
        self.thread.start()

    def _put(self, item) -> bool:
        return put_until_stopped(self.q, item, self.stop)

    def _run(self):
        try:
            for idx in self.batches:
                idx = np.asarray(idx)
                n = idx.size
                if self.pad_to is not None and n < self.pad_to:
                    idx = np.concatenate([idx, np.full(self.pad_to - n, idx[0])])
                # Transferred here, so that the consumer's step does not wait on the copy.
                if not self._put((jax.device_put(sampling.gather(self.windows, idx)), n)):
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


def make_optimizer(cfg: TrainConfig, total_steps: int) -> optax.GradientTransformation:
    warmup = int(round(cfg.warmup * total_steps))
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup > 0 else cfg.lr, peak_value=cfg.lr, warmup_steps=warmup,
        decay_steps=max(total_steps, warmup + 1), end_value=cfg.lr * 0.01,
    )
    return optax.chain(
        optax.clip_by_global_norm(cfg.clip),
        optax.adamw(schedule, weight_decay=cfg.weight_decay, mask=_decay_mask),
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


def make_train_step(acfg: adapters.AdapterConfig, tx: optax.GradientTransformation):
    """``step(params, opt_state, batch) -> (params, opt_state, loss)``, jitted, params/opt_state donated."""

    def loss_fn(params, batch):
        bl, cl = adapters.apply(params, acfg, batch["feats"], batch["prev"])
        return losses.training_loss(bl, cl, batch["button"], batch["camera"])

    @partial(jax.jit, donate_argnums=(0, 1), compiler_options=_cpu_compiler_options())
    def step(params, opt_state, batch):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    return step


@functools.lru_cache(maxsize=8)
def _compiled(acfg, lr: float, weight_decay: float, warmup: float, clip: float, total_steps: int):
    """(optimizer, train step, eval step) for one adapter and schedule; cached so that runs with the same
    configuration in one process (a resume, a test suite) compile once."""
    probe = TrainConfig(lr=lr, weight_decay=weight_decay, warmup=warmup, clip=clip)
    tx = make_optimizer(probe, total_steps)
    return tx, make_train_step(acfg, tx), make_eval_step(acfg)


def make_eval_step(acfg: adapters.AdapterConfig):
    """``eval(params, batch, weight, ratio_button, ratio_camera) -> metric sums`` (jitted)."""

    @jax.jit
    def evaluate(params, batch, weight, ratio_b, ratio_c):
        bl, cl = adapters.apply(params, acfg, batch["feats"], batch["prev"])
        return losses.metric_sums(bl + ratio_b, cl + ratio_c, batch["button"], batch["camera"], weight)

    return evaluate


def evaluate(params, acfg, windows: sampling.Windows, ratio, eval_batch: int = 256, prefetch: int = 4, eval_step=None) -> dict:
    """Metrics of ``params`` over every window of ``windows`` (see :func:`jaxadapter.losses.metrics_from_sums`)."""
    eval_step = eval_step or make_eval_step(acfg)
    n = len(windows)
    bs = min(eval_batch, n)
    batches = [np.arange(i, min(i + bs, n)) for i in range(0, n, bs)]
    total = None
    with Prefetcher(windows, batches, prefetch, pad_to=bs) as pf:
        for batch, valid in pf:
            w = np.zeros(bs, np.float32)
            w[:valid] = 1.0
            s = eval_step(params, batch, w, ratio[0], ratio[1])
            total = s if total is None else jax.tree_util.tree_map(jnp.add, total, s)
    return losses.metrics_from_sums(jax.device_get(total))


def _val_record(m: dict) -> dict:
    return {
        "val_ce": m["ce"],
        "val_ce_buttons": m["ce_buttons"],
        "val_ce_camera": m["ce_camera"],
        "val_ce_camera_on": m["ce_camera_on"],
        "val_mae": m["mae"],
        "val_acc_buttons": m["acc_buttons"],
        "val_acc_camera": m["acc_camera"],
    }


# ------------------------------------------------------------------------------------- checkpoints


def save_checkpoint(path, params, opt_state, step: int, epoch: int, cfg: TrainConfig, acfg, ratio) -> None:
    """Params, optimiser state (its leaves in tree order), the prior correction; config in the metadata."""
    from safetensors.numpy import save

    # np.array(copy, order C) keeps 0-d arrays 0-d (np.ascontiguousarray would make them 1-d)
    tensors = {f"params/{k}": np.array(v, order="C") for k, v in flatten(jax.device_get(params)).items()}
    for i, leaf in enumerate(jax.tree_util.tree_leaves(jax.device_get(opt_state))):
        tensors[f"opt/{i:04d}"] = np.array(leaf, order="C")
    tensors["prior/button_ratio"] = np.asarray(ratio[0], np.float32)
    tensors["prior/camera_ratio"] = np.asarray(ratio[1], np.float32)
    meta = {
        "format": CKPT_FORMAT,
        "step": str(int(step)),
        "epoch": str(int(epoch)),
        "train_config": json.dumps(cfg.to_dict(), sort_keys=True),
        "adapter_config": json.dumps(adapters.config_to_dict(acfg), sort_keys=True),
    }
    atomic_write_bytes(path, save(tensors, metadata=meta))


def load_checkpoint(path) -> dict:
    """``{"params", "opt_leaves", "ratio", "step", "epoch", "train_config", "adapter_config"}`` (numpy)."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if not path.is_file():
        raise TrainError(f"{path}: no checkpoint")
    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise TrainError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from None
    if meta.get("format") != CKPT_FORMAT:
        raise TrainError(f"{path}: not a jaxadapter training checkpoint (format {meta.get('format')!r})")
    try:
        train_cfg = json.loads(meta["train_config"])
        acfg = adapters.config_from_dict(json.loads(meta["adapter_config"]))
        step, epoch = int(meta["step"]), int(meta["epoch"])
    except (KeyError, ValueError, TypeError, adapters.AdapterError) as e:
        raise TrainError(f"{path}: damaged checkpoint metadata ({type(e).__name__}: {e})") from None
    params = unflatten({k[len("params/"):]: v for k, v in tensors.items() if k.startswith("params/")})
    opt = [tensors[k] for k in sorted(k for k in tensors if k.startswith("opt/"))]
    ratio = (tensors.get("prior/button_ratio"), tensors.get("prior/camera_ratio"))
    if ratio[0] is None or ratio[1] is None:
        raise TrainError(f"{path}: damaged checkpoint (no prior correction)")
    _check_tree(path, params, adapters.abstract(acfg))
    return {"params": params, "opt_leaves": opt, "ratio": ratio, "step": step, "epoch": epoch,
            "train_config": train_cfg, "adapter_config": acfg}


def _check_tree(path, params, abstract) -> None:
    got = {k: tuple(v.shape) for k, v in flatten(params).items()}
    want = {k: tuple(v.shape) for k, v in flatten(abstract).items()}
    for k in sorted(set(got) | set(want)):
        if k not in got:
            raise TrainError(f"{path}: checkpoint lacks params/{k} {want[k]}")
        if k not in want:
            raise TrainError(f"{path}: checkpoint has params/{k}, which the adapter configuration does not")
        if got[k] != want[k]:
            raise TrainError(f"{path}: params/{k} has shape {got[k]} but the adapter configuration needs {want[k]}")


def _restore_opt_state(path, leaves, template):
    t_leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(leaves) != len(t_leaves):
        raise TrainError(f"{path}: optimiser state has {len(leaves)} arrays, this configuration needs {len(t_leaves)}")
    for i, (a, b) in enumerate(zip(leaves, t_leaves)):
        if tuple(a.shape) != tuple(b.shape):
            raise TrainError(f"{path}: optimiser array opt/{i:04d} has shape {tuple(a.shape)}, expected {tuple(b.shape)}")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(a, dtype=b.dtype) for a, b in zip(leaves, t_leaves)])


def load_run(run_dir) -> dict:
    """Everything needed to use a trained adapter: ``{"run", "params", "adapter_config", "ratio", "epoch"}``.

    ``run`` is ``run.json``; ``params`` are jnp arrays; ``ratio`` the prior correction of each head.
    """
    run_dir = Path(run_dir)
    rj = run_dir / RUN_JSON
    if not rj.is_file():
        raise TrainError(f"{run_dir}: not a training run folder (no {RUN_JSON}; make one with train.py)")
    try:
        run = json.loads(rj.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TrainError(f"{rj}: unreadable ({type(e).__name__}: {e})") from None
    if run.get("format") != RUN_FORMAT:
        raise TrainError(f"{rj}: not a jaxadapter run file (format {run.get('format')!r})")
    ck = load_checkpoint(run_dir / CHECKPOINT)
    return {
        "run": run,
        "params": jax.tree_util.tree_map(jnp.asarray, ck["params"]),
        "adapter_config": ck["adapter_config"],
        "ratio": tuple(jnp.asarray(r) for r in ck["ratio"]),
        "epoch": ck["epoch"],
    }


# ------------------------------------------------------------------------------------------ metrics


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


# --------------------------------------------------------------------------------------------- train


def _backbone_info(cache) -> dict:
    manifest = getattr(cache, "manifest", None) or {}
    path = manifest.get("backbone_path") or None
    n = manifest.get("num_params")
    if n is None and path:
        n = _count_saved_params(Path(path) / "params.safetensors")
    return {
        "kind": getattr(cache, "kind", manifest.get("kind")),
        "identity": getattr(cache, "identity", manifest.get("identity")),
        "path": path,
        "feature_dim": int(cache.feature_dim),
        "num_params": n,
        "cache_dir": str(getattr(cache, "dir", "") or ""),
    }


def _count_saved_params(path: Path) -> int | None:
    """Scalars in a safetensors file, from its header only (None if it cannot be read)."""
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="numpy") as f:
            return int(sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys()))
    except Exception:  # informational only: the budget warning then says the size is unknown
        return None


def train(cache, run_dir, cfg: TrainConfig, resume: bool = False, log=print) -> dict:
    """Train ``cfg.adapter`` on ``cache`` into ``run_dir``; returns the run's record.

    ``{"backbone": cache.kind, "adapter", "params", "epochs": [{"epoch", "train_loss", "val_ce",
    "val_ce_buttons", "val_ce_camera", "val_ce_camera_on", "val_mae", "val_acc_buttons",
    "val_acc_camera", "step", "seconds"}, ...], "run_dir"}``. With ``resume`` a run whose checkpoint exists
    continues after its last finished epoch (the configuration must be the same); without, the folder's
    previous checkpoint and metrics are replaced.
    """
    if not isinstance(cfg, TrainConfig):
        raise TrainError(f"cfg must be a TrainConfig, got {type(cfg).__name__}")
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    name = run_dir.name
    ckpt_path, metrics_path = run_dir / CHECKPOINT, run_dir / METRICS

    data = prepare_data(cache, cfg)
    acfg = adapter_config(cfg, int(cache.feature_dim))
    if data.train.skipped or data.val.skipped:
        log(f"[{name}] skipped {len(data.train.skipped)} training and {len(data.val.skipped)} validation episodes "
            f"shorter than the window T={cfg.window}")
    sampler = sampling.BalancedSampler(data.train, cfg.balance_power, cfg.balance_key)
    ratio_np = sampler.log_prior_ratio()
    ratio = (jnp.asarray(ratio_np[0]), jnp.asarray(ratio_np[1]))
    batch = min(cfg.batch, len(data.train))
    steps_per_epoch = max(len(data.train) // batch, 1)
    total_steps = steps_per_epoch * cfg.epochs
    log(f"[{name}] {len(data.train_names)} training episodes ({len(data.train)} windows), "
        f"{len(data.val_names)} validation episodes ({len(data.val)} windows); T={cfg.window}, stride {cfg.stride}, "
        f"batch {batch}, {steps_per_epoch} steps/epoch x {cfg.epochs} epochs")
    log(f"[{name}] {sampler.describe()}")

    tx, train_step, eval_step = _compiled(acfg, cfg.lr, cfg.weight_decay, cfg.warmup, cfg.clip, total_steps)
    params = adapters.init(jax.random.PRNGKey(cfg.seed), acfg)
    params = adapters.set_output_prior(params, *sampler.sampled_log_prior())
    n_params = adapters.param_count(params)
    bb = _backbone_info(cache)
    adapters.check_budget(n_params, bb["num_params"], log=lambda m: log(f"[{name}] {m}"))
    opt_state = tx.init(params)
    step, start_epoch = 0, 0
    epochs: list[dict] = []
    train_points: list[tuple[float, float]] = []
    prior_base = _prior_baseline(data)

    if resume and ckpt_path.is_file():
        ck = load_checkpoint(ckpt_path)
        if ck["train_config"] != cfg.to_dict():
            old = ck["train_config"]
            diffs = [f"{k}={old.get(k)!r} (now {v!r})" for k, v in cfg.to_dict().items() if old.get(k) != v]
            raise TrainError(f"{ckpt_path}: cannot resume: the run was made with " + ", ".join(diffs) +
                             "; resume with the same options or use another run folder")
        if ck["adapter_config"] != acfg:
            raise TrainError(f"{ckpt_path}: cannot resume: the checkpoint's adapter ({ck['adapter_config']}) differs "
                             f"from this cache's ({acfg}); was the cache re-extracted with another backbone?")
        params = jax.tree_util.tree_map(jnp.asarray, ck["params"])
        opt_state = _restore_opt_state(ckpt_path, ck["opt_leaves"], opt_state)
        step, start_epoch = ck["step"], ck["epoch"]
        kept = [r for r in _read_metrics(metrics_path) if int(r.get("epoch", 0)) <= start_epoch]
        _write_metrics(metrics_path, kept)
        epochs = [_public_epoch(r) for r in kept if r.get("kind") == "epoch"]
        train_points = [(r["epoch_frac"], r["loss"]) for r in kept if r.get("kind") == "train" and r.get("loss") is not None]
        log(f"[{name}] resuming after epoch {start_epoch} (step {step}) from {ckpt_path}")
    else:
        if resume:
            log(f"[{name}] nothing to resume in {run_dir}; starting a new run")
        for p in (ckpt_path, metrics_path):
            p.unlink(missing_ok=True)
        _write_metrics(metrics_path, [])

    atomic_write_json(run_dir / RUN_JSON, {
        "format": RUN_FORMAT,
        "name": name,
        "train_config": cfg.to_dict(),
        "adapter_config": adapters.config_to_dict(acfg),
        "backbone": bb,
        "feature_dim": int(cache.feature_dim),
        "reader_options": (getattr(cache, "manifest", None) or {}).get("reader_options"),
        "params": n_params,
        "split": {"seed": cfg.seed, "val_fraction": cfg.val_fraction, "train": data.train_names, "val": data.val_names},
        "windows": {"train": len(data.train), "val": len(data.val), "skipped_train": list(data.train.skipped),
                    "skipped_val": list(data.val.skipped)},
        "sampler": sampler.histograms(),
        "prior_baseline": prior_base,
        "batch": batch,
        "steps_per_epoch": steps_per_epoch,
    })

    last_good = start_epoch if start_epoch > 0 else None

    for epoch in range(start_epoch + 1, cfg.epochs + 1):
        t0 = time.perf_counter()
        order = sampler.epoch(np.random.default_rng([cfg.seed, epoch]))
        order = order[: steps_per_epoch * batch].reshape(steps_per_epoch, batch)
        pending: list = []  # (step, device loss) not yet checked
        epoch_losses: list[float] = []
        n_done = 0
        wait = 0.0  # time the step loop spent waiting for the loader

        def flush(final: bool):
            nonlocal pending
            if not pending:
                return
            vals = np.asarray(jax.device_get([loss for _, loss in pending]), np.float64)
            bad = np.flatnonzero(~np.isfinite(vals))
            if bad.size:
                s_bad, v_bad = pending[int(bad[0])][0], vals[int(bad[0])]
                _append_metrics(metrics_path, [{"kind": "error", "epoch": epoch, "step": s_bad, "loss": None,
                                                "message": f"non-finite loss {v_bad}"}])
                where = (f"the last good checkpoint, {ckpt_path} (epoch {last_good}), is kept" if last_good
                         else "no epoch had finished, so there is no checkpoint")
                raise TrainError(f"{run_dir}: training loss became {v_bad} at step {s_bad} (epoch {epoch}); "
                                 f"stopped; {where}. Lower the learning rate (now {cfg.lr:g}) or check the features")
            epoch_losses.extend(vals.tolist())
            rec = {"kind": "train", "epoch": epoch, "step": pending[-1][0], "epoch_frac": pending[-1][0] / steps_per_epoch,
                   "loss": float(vals.mean()), "samples_per_s": n_done * batch / max(time.perf_counter() - t0, 1e-9)}
            _append_metrics(metrics_path, [rec])
            train_points.append((rec["epoch_frac"], rec["loss"]))
            bar.set_postfix_str(f"loss {rec['loss']:.4f}")
            pending = []

        with progress_bar(steps_per_epoch * batch, f"[{name}] epoch {epoch}/{cfg.epochs}", unit="samples") as bar, \
                Prefetcher(data.train, order, cfg.prefetch) as pf:
            it = iter(pf)
            while True:
                tw = time.perf_counter()
                item = next(it, None)
                wait += time.perf_counter() - tw
                if item is None:
                    break
                params, opt_state, loss = train_step(params, opt_state, item[0])
                step += 1
                n_done += 1
                pending.append((step, loss))
                bar.update(batch)
                if len(pending) >= cfg.log_every:
                    flush(False)
            flush(True)
        train_time = time.perf_counter() - t0
        te = time.perf_counter()
        m = evaluate(params, acfg, data.val, ratio, cfg.eval_batch, cfg.prefetch, eval_step)
        eval_time = time.perf_counter() - te
        rec = {"kind": "epoch", "epoch": epoch, "step": step, "train_loss": float(np.mean(epoch_losses)),
               **{k: _json_float(v) for k, v in _val_record(m).items()},
               "seconds": time.perf_counter() - t0, "train_seconds": train_time, "eval_seconds": eval_time,
               "loader_wait_seconds": wait, "train_samples_per_s": steps_per_epoch * batch / train_time}
        save_checkpoint(ckpt_path, params, opt_state, step, epoch, cfg, acfg, ratio_np)
        last_good = epoch
        _append_metrics(metrics_path, [rec])
        epochs.append(_public_epoch(rec))
        training_curves(run_dir / CURVES, epochs, train_points, prior_base, title=f"{name}: {cfg.adapter} adapter on {bb['kind']}")
        log(f"[{name}] epoch {epoch}/{cfg.epochs}: train loss {rec['train_loss']:.4f}, val CE {_f(rec['val_ce'])} "
            f"(buttons {_f(rec['val_ce_buttons'])}, camera {_f(rec['val_ce_camera'])}), val MAE {_f(rec['val_mae'], 5)}, "
            f"acc buttons {_f(rec['val_acc_buttons'])} camera {_f(rec['val_acc_camera'])}; "
            f"{rec['train_samples_per_s']:.0f} samples/s, {rec['seconds']:.1f}s")

    return {"backbone": bb["kind"], "adapter": cfg.adapter, "params": n_params, "epochs": epochs, "run_dir": str(run_dir)}


def _f(v, digits: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _public_epoch(r: dict) -> dict:
    keys = ("epoch", "train_loss", "val_ce", "val_ce_buttons", "val_ce_camera", "val_ce_camera_on", "val_mae",
            "val_acc_buttons", "val_acc_camera", "step", "seconds", "train_seconds", "eval_seconds",
            "loader_wait_seconds")
    return {k: r.get(k) for k in keys}


# ------------------------------------------------------------------------------------------ baselines


def _prior_baseline(data: Data) -> dict:
    """The smoothed training-set prior as a constant prediction, scored on the validation targets (numpy)."""
    lb, lc = sampling.prior_log_probs(data.train.target_button, data.train.target_camera)
    tb, tc = data.val.target_button.astype(np.int64), data.val.target_camera.astype(np.int64)
    on = CAMERA_ON_TABLE[tb].astype(np.float64)
    ce_b = -lb.astype(np.float64)[tb]
    ce_c = -lc.astype(np.float64)[tc] * on
    pred = binary_marginals_numpy(lb[None], lc[None])  # [1, 42], the same for every sample
    truth = binary_vector(*classes_to_factored(tb, tc)).astype(np.float64)
    hit_c = (int(np.argmax(lc)) == tc) * on
    return {"val_ce": float(np.mean(ce_b + ce_c)), "val_ce_buttons": float(ce_b.mean()), "val_ce_camera": float(ce_c.mean()),
            "val_mae": float(np.abs(pred - truth).mean()), "val_acc_buttons": float(np.mean(int(np.argmax(lb)) == tb)),
            "val_acc_camera": float(hit_c.sum() / on.sum()) if on.sum() > 0 else None}


def baselines(cache, cfg: TrainConfig) -> dict:
    """Baselines on the validation targets of ``cfg``'s split and windows.

    ``"prior"``: the training-set class frequencies (smoothed, :func:`jaxadapter.sampling.prior_log_probs`)
    as a constant prediction; ``"vpt_zero_shot"`` where the cache has VPT's zero-shot arrays: the
    pretrained head's log-probabilities of the true classes and its binary marginals at the same target
    steps. Each has ``val_ce`` and ``val_mae`` (+ per-head CE).
    """
    data = prepare_data(cache, cfg)
    out = {"prior": _prior_baseline(data)}
    val_eps = data.val.episodes
    by_name = {e.name: e for e in cache.episodes}
    zs = [by_name[e.name] for e in val_eps]
    if all(getattr(e, "zs_button_logp", None) is not None for e in zs):
        ce_b, ce_c, err, n, n_on = 0.0, 0.0, 0.0, 0, 0
        for e, ea, pos in zip(zs, val_eps, data.val.target_positions()):
            if pos.size == 0:
                continue
            bc, cc = ea.button_class[pos], ea.camera_class[pos]
            on = CAMERA_ON_TABLE[bc].astype(np.float64)
            ce_b += float(-np.sum(np.asarray(e.zs_button_logp[pos], np.float64)))
            ce_c += float(-np.sum(on * np.asarray(e.zs_camera_logp[pos], np.float64)))
            truth = binary_vector(*classes_to_factored(bc, cc)).astype(np.float64)
            err += float(np.abs(np.asarray(e.zs_marginals[pos], np.float64) - truth).mean(axis=1).sum())
            n += pos.size
            n_on += int(on.sum())
        out["vpt_zero_shot"] = {"val_ce": (ce_b + ce_c) / n, "val_ce_buttons": ce_b / n, "val_ce_camera": ce_c / n,
                                "val_mae": err / n}
    return out


__all__ = [
    "TrainConfig",
    "TrainError",
    "adapter_config",
    "baselines",
    "evaluate",
    "load_checkpoint",
    "load_run",
    "make_optimizer",
    "make_train_step",
    "prepare_data",
    "save_checkpoint",
    "train",
]
