"""Fitting VPT's inverse dynamics model (:mod:`jaxadapter.backbones.idm`) to labelled recordings.

The data path is the project's own: :func:`jaxadapter.data.contractor.find_episodes` /
``load_episode_actions`` / ``iter_episode_frames`` (null frames kept: the IDM labels every frame), episodes
split by name into training and validation, windows of ``window`` consecutive frames (every ``stride``-th
start) drawn in a seeded order per epoch, one jitted AdamW step (optax, global-norm clipping) on the summed
cross-entropy of the 20 button heads and the 2 camera heads, averaged over frames. The IDM's forward is the
labelling one (:func:`jaxadapter.backbones.idm.forward_window`), so what is trained is what labels.

After every epoch: validation (per-head accuracy, overall and on *change steps*, the frames whose action
differs from the previous frame's), a line in ``OUT/train/metrics.jsonl``, the checkpoint
``OUT/train/checkpoint.safetensors`` (parameters, optimiser state, epoch, configuration; atomic) and the
model itself as a converted folder (``OUT/config.json`` + ``params.safetensors``, kind ``idm``): ``OUT`` is
at once what ``python -m jaxadapter.label --idm OUT`` reads. ``resume=True`` continues after the last
finished epoch with the same batches as an uninterrupted run. ``init`` starts from a converted IDM
(fine-tuning the released one), else from the configuration's own initialisation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..backbones import idm as I
from ..backbones import load_idm, save_converted, vpt
from ..data import contractor as C
from ..errors import TrainError
from ..utils import atomic_write_bytes, progress_bar
from .checkpoint import named_leaves, restore_tree

FORMAT = "jaxadapter.idm-train/1"
ALL_FRAMES = C.ReaderOptions(drop_null=False)  # the IDM labels every frame, null ones included


@dataclass(frozen=True)
class IDMTrainConfig:
    window: int = 32  # frames per training window (must equal the model's timesteps: its attention span)
    stride: int = 16
    batch: int = 4
    epochs: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.05
    clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2
    precision: str = "fp32"  # "bf16": bf16 products of the IDM's net, fp32 master weights, optimiser and loss


def cpu_config(img: int = 64, window: int = 32) -> I.IDMConfig:
    """A small IDM for CPUs: 64x64 frames centred on zero, CNN width 1 (16, 32, 32 channels), a 16-channel 3-D conv
    (64 channels, as :func:`tiny_config` has, would make it 0.142 GFLOP a frame instead of 0.079), hidsize 128, 2 blocks
    of 4 heads over ``window`` frames, the heads at temperature 1 (1.09M parameters)."""
    return I.small_config(hidsize=128, width=1, img=img, heads=4, window=window, temperature=1.0, center_input=True)


def tiny_config(img: int = 32, window: int = 16) -> I.IDMConfig:
    """The recipe's IDM (:mod:`jaxadapter.recipe`): 32x32 frames centred on zero (:attr:`~jaxadapter.backbones.idm.
    IDMConfig.center_input`), a 64-channel 3-D conv, an ImpalaCNN of two stacks (16, 32 channels), hidsize 64, 2 blocks
    of 4 heads over ``window`` frames, the heads at temperature 1 (719,630 parameters, most of them the CNN's dense
    layer from 32x8x8; 0.034 GFLOP a frame). Against the released model's choices (/ 255, 16 channels at this size,
    temperature 4), each of the three made it learn the camera world's turns faster, measured in
    ``benchmarks/results/xeon-avx512-amx-2vcpu/idm_configs.txt`` (at temperature 4 a step moves the heads' logits a quarter as far)."""
    return I.small_config(hidsize=64, width=1, img=img, heads=4, window=window, chans=(16, 32), conv3d_out=64,
                          temperature=1.0, center_input=True)


def load_labelled(data_dir, size: tuple[int, int], options: C.ReaderOptions = ALL_FRAMES):
    """``[(name, frames uint8 [T, H, W, 3], buttons uint8 [T, 20], camera_bins [T, 2])]`` of a folder."""
    eps, problems = C.find_episodes(data_dir, options)
    if not eps:
        raise TrainError(f"{data_dir}: no labelled episodes (NAME.mp4 + NAME.jsonl)" + (f": {problems[0]}" if problems else ""))
    out = []
    for ep in eps:
        acts = C.load_episode_actions(ep, options)
        frames = np.concatenate(list(C.iter_episode_frames(ep, size, options)))
        out.append((ep.name, frames, acts["buttons"], acts["camera_bins"]))
    return out


def split(names: list[str], fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Episode indices for training and validation, by a seeded shuffle of the sorted names."""
    order = np.random.default_rng(seed).permutation(len(names))
    n_val = int(round(fraction * len(names))) if len(names) > 1 else 0
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


def loss_fn(params, cfg: I.IDMConfig, frames, buttons, bins, precision: str = "fp32"):
    """Mean over frames of the summed CE of the 20 button heads and the 2 camera heads; also accuracies.
    ``precision``: the net's weights are cast (:func:`jaxadapter.backbones.idm.with_precision`) inside the
    differentiated function, so the gradient reaches the float32 master weights."""
    _, lp = I.forward_window(I.with_precision(params, precision), cfg, frames, microbatch=None)
    ce_b = -jnp.take_along_axis(lp["buttons"], buttons[..., None].astype(jnp.int32), -1)[..., 0].sum(-1)
    ce_c = -jnp.take_along_axis(lp["camera"], bins[..., None].astype(jnp.int32), -1)[..., 0].sum(-1)
    loss = jnp.mean(ce_b + ce_c)
    acc_b = jnp.mean(jnp.argmax(lp["buttons"], -1) == buttons)
    acc_c = jnp.mean(jnp.argmax(lp["camera"], -1) == bins)
    return loss, {"loss": loss, "ce_buttons": ce_b.mean(), "ce_camera": ce_c.mean(), "acc_buttons": acc_b, "acc_camera": acc_c}


def make_optimizer(tc: IDMTrainConfig, total_steps: int):
    sched = optax.warmup_cosine_decay_schedule(0.0, tc.lr, max(1, total_steps // 20), max(2, total_steps), tc.lr * 0.1)
    return optax.chain(optax.clip_by_global_norm(tc.clip), optax.adamw(sched, weight_decay=tc.weight_decay))


def step_fn(cfg: I.IDMConfig, tc: IDMTrainConfig, total_steps: int):
    """The train step, unjitted: ``(params, opt_state, frames, buttons, bins) -> (params, opt_state, metrics)``."""
    opt = make_optimizer(tc, total_steps)

    def step(params, opt_state, frames, buttons, bins):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, cfg, frames, buttons, bins, tc.precision)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return step


@functools.cache
def make_step(cfg: I.IDMConfig, tc: IDMTrainConfig, total_steps: int):
    """The jitted train step (one per configuration: an interrupted and a resumed run share its compilation),
    with :func:`jaxadapter.backbones.vpt._cpu_compiler_options` (Eigen's multi-threaded convolutions on CPU)."""
    return jax.jit(step_fn(cfg, tc, total_steps), donate_argnums=(0, 1), compiler_options=vpt._cpu_compiler_options())


def epoch_windows(lengths: list[int], train: list[int], tc: IDMTrainConfig, epoch: int) -> np.ndarray:
    """``[n, 2]`` (episode, start) of the epoch's windows, in the order of ``(seed, epoch)``."""
    wins = [(e, s) for e in train for s in range(0, lengths[e] - tc.window + 1, tc.stride)]
    if not wins:
        raise TrainError(f"no training window: every training episode is shorter than the window ({tc.window} frames)")
    order = np.random.default_rng([tc.seed, epoch]).permutation(len(wins))
    return np.asarray(wins, np.int64)[order]


def head_accuracy(pred: dict, buttons: np.ndarray, bins: np.ndarray) -> dict:
    """Per-head accuracy of predicted actions (:func:`jaxadapter.backbones.idm.predict`) against labels: every
    button and camera axis, overall and on change steps (frames whose action differs from the previous one's)."""
    act = np.concatenate([buttons, bins], 1)
    change = np.concatenate([[False], np.any(act[1:] != act[:-1], axis=1)])
    ok_b, ok_c = pred["buttons"] == buttons, pred["camera_bins"] == bins
    out = {"frames": int(len(buttons)), "change_frames": int(change.sum()),
           "buttons": float(ok_b.mean()), "camera": float(ok_c.mean()),
           "exact": float((ok_b.all(1) & ok_c.all(1)).mean())}
    if change.any():
        out.update(buttons_change=float(ok_b[change].mean()), camera_change=float(ok_c[change].mean()),
                   exact_change=float((ok_b.all(1) & ok_c.all(1))[change].mean()))
    return out


def evaluate(model, episodes, hop: int | None = None) -> dict:
    """:func:`head_accuracy` of the model's labels (as ``jaxadapter.label --hop HOP`` makes them) over ``episodes``."""
    preds = [I.predict(model.log_probs(f, hop=hop)) for _, f, _, _ in episodes]
    if not preds:
        return {}
    pred = {k: np.concatenate([p[k] for p in preds]) for k in ("buttons", "camera_bins")}
    return head_accuracy(pred, np.concatenate([e[2] for e in episodes]), np.concatenate([e[3] for e in episodes]))


def _save_checkpoint(path: Path, params, opt_state, epoch: int, step: int, meta: dict) -> None:
    from safetensors.numpy import save as save_tensors

    tensors = {**named_leaves(params, "params"), **named_leaves(opt_state, "opt")}
    atomic_write_bytes(path, save_tensors(tensors, metadata={"format": FORMAT, "epoch": str(epoch), "step": str(step),
                                                            "meta": json.dumps(meta, sort_keys=True)}))


def _load_checkpoint(path: Path, params_like, opt_like, meta: dict):
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        md = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if md.get("format") != FORMAT:
        raise TrainError(f"{path}: not an IDM training checkpoint")
    if json.loads(md["meta"]) != meta:
        raise TrainError(f"{path}: cannot resume: the run was made with other options ({md['meta']}); use another --out")
    return (restore_tree(path, tensors, "params", params_like, "the IDM"),
            restore_tree(path, tensors, "opt", opt_like, "the optimiser"), int(md["epoch"]), int(md["step"]))


def fit(data_dir, out_dir, cfg: I.IDMConfig | None = None, tc: IDMTrainConfig = IDMTrainConfig(), init=None,
        resume: bool = False, progress: bool = True, log=print) -> dict:
    """Train an IDM on a folder of labelled recordings; returns the last epoch's metrics."""
    out = Path(out_dir)
    if init is not None:
        start = load_idm(init)
        cfg, params = start.config, start.params
    else:
        cfg = cfg or cpu_config(window=tc.window)
        params = I.init(jax.random.key(tc.seed), cfg)
    if cfg.net.timesteps != tc.window:
        raise TrainError(f"the window ({tc.window}) must be the IDM's timesteps ({cfg.net.timesteps}): its attention span")
    episodes = load_labelled(data_dir, cfg.frame_shape[:2])
    train, val = split([e[0] for e in episodes], tc.val_fraction, tc.seed)
    lengths = [len(e[1]) for e in episodes]
    per_epoch = len(epoch_windows(lengths, train, tc, 0)) // tc.batch
    if per_epoch == 0:
        raise TrainError(f"fewer training windows than one batch ({tc.batch})")
    opt_state = make_optimizer(tc, per_epoch * tc.epochs).init(params)
    meta = {"train": dataclasses.asdict(tc), "idm": cfg.to_json(), "data": sorted(e[0] for e in episodes), "init": str(init)}
    ckpt, first_epoch, step = out / "train" / "checkpoint.safetensors", 0, 0
    if resume and ckpt.is_file():
        params, opt_state, first_epoch, step = _load_checkpoint(ckpt, params, opt_state, meta)
        log(f"resuming after epoch {first_epoch} (step {step})")
    elif ckpt.is_file():
        raise TrainError(f"{ckpt}: a run is already there; resume it (--resume) or choose another --out")
    train_step = make_step(cfg, tc, per_epoch * tc.epochs)
    (out / "train").mkdir(parents=True, exist_ok=True)
    metrics = {}
    for epoch in range(first_epoch, tc.epochs):
        wins = epoch_windows(lengths, train, tc, epoch)[: per_epoch * tc.batch].reshape(per_epoch, tc.batch, 2)
        sums: dict[str, float] = {}
        with progress_bar(per_epoch, f"idm epoch {epoch + 1}/{tc.epochs}", "step", disable=not progress, leave=False) as bar:
            for b in wins:
                f = np.stack([episodes[e][1][s : s + tc.window] for e, s in b])
                bt = np.stack([episodes[e][2][s : s + tc.window] for e, s in b])
                cb = np.stack([episodes[e][3][s : s + tc.window] for e, s in b])
                params, opt_state, m = train_step(params, opt_state, jnp.asarray(f), jnp.asarray(bt), jnp.asarray(cb))
                for k, v in m.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                step += 1
                bar.update(1)
        if not np.isfinite(sums["loss"]):
            raise TrainError(f"epoch {epoch + 1}: the loss is not finite; the last good model is kept in {out}")
        model = I.InverseDynamicsModel(cfg, params, source={"trained_on": str(data_dir), "epoch": epoch + 1})
        metrics = {"epoch": epoch + 1, "step": step, **{f"train_{k}": v / per_epoch for k, v in sums.items()},
                   "val": evaluate(model, [episodes[i] for i in val])}
        save_converted(out, "idm", cfg.to_json(), params, source=model.source)
        _save_checkpoint(ckpt, params, opt_state, epoch + 1, step, meta)
        with open(out / "train" / "metrics.jsonl", "a") as fh:
            fh.write(json.dumps(metrics, sort_keys=True) + "\n")
        log(f"epoch {epoch + 1}: train loss {metrics['train_loss']:.4f}, val " + json.dumps(metrics["val"]))
    return metrics


__all__ = ["IDMTrainConfig", "cpu_config", "tiny_config", "load_labelled", "split", "loss_fn", "step_fn", "make_step", "epoch_windows",
           "head_accuracy", "evaluate", "fit"]
