"""Behaviour cloning of a VPT-shaped policy (:mod:`jaxadapter.backbones.vpt`) over whole episodes, as VPT is trained.

The recipe is VPT's (Baker et al. 2022, section 4 and appendix; ``lib/policy.py``, ``lib/action_head.py``):
the policy reads frames causally, ImpalaCNN then the recurrent masked transformer, and its hierarchical heads
are scored by the negative log-likelihood of the recorded (or IDM-inferred) action,

    nll = -log p(button_class) - on(button_class) * log p(camera_class)

where ``on`` is the class's camera meta-action (:data:`jaxadapter.actions.CAMERA_ON_TABLE`): with it off the
camera head is not used, and its term is 0. Both heads keep the model's temperature, so what is trained is
what :meth:`VPTBackbone.action_log_probs` gives.

Data: the project's reader (:func:`jaxadapter.data.contractor.find_episodes`, ``load_episode_actions``,
``iter_episode_frames``), VPT's BC pipeline by default (null actions dropped, the camera truncated), frames
decoded once at the tower's input size and kept in memory. Labels are the recordings' own or, for a folder
``python -m jaxadapter.label`` wrote, the IDM's (``NAME.labels.json`` beside: VPT's recipe of pretraining on
IDM-labelled video); the run records which. Episodes are split by name into training and validation
(:func:`jaxadapter.data.sampling.split_episodes`).

Whole episodes, causal, truncated BPTT: each epoch the training episodes, in the order of ``(seed, epoch)``,
are laid end to end in ``batch`` lanes (each episode into the lane with the fewest frames so far), every lane
padded at its end to the same multiple of ``chunk`` frames (``timesteps`` by default; padding has weight 0 and
only ever follows real frames). A step is one chunk ``[batch, chunk]`` of every lane: the transformer state
(its key/value cache) comes in from the previous chunk under ``stop_gradient`` and goes out to the next, so
every frame attends to the ``maxlen - 1`` frames before it as it will when the tower runs, while gradients
stay within the chunk. An episode's first frame has ``first`` set, which cuts attention to the lane's
previous episode. The step (forward, loss, gradient, AdamW update) is one jitted function, its parameter,
optimiser and state buffers donated. Validation runs the validation episodes the same way (no update), from a
fresh state, and reports the NLL per head: ``nll_buttons`` and ``nll_camera`` (means over frames, adding up to
``nll``), ``nll_camera_on`` (over the camera-on frames), and the heads' argmax accuracies.

Files (``OUT``): after every epoch ``OUT/config.json`` + ``params.safetensors`` (a converted VPT,
``load_backbone(OUT)``), ``OUT/NAME.model`` + ``NAME.weights`` (the released form, NAME the folder's name:
``python -m jaxadapter.convert vpt`` turns them back into the same folder), and ``OUT/train/``: the checkpoint
``checkpoint.safetensors`` (parameters, optimiser state, epoch, the run's options; atomic) and
``metrics.jsonl`` (epoch 0: the initial model's validation). ``resume=True`` continues after the last
finished epoch and ends with the parameters of an uninterrupted run, bit for bit.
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

from ..backbones import load_backbone, save_converted
from ..backbones import vpt as V
from ..backbones.vpt_release import write_released
from ..binary import camera_on
from ..data import contractor as C
from ..data.sampling import split_episodes
from ..errors import TrainError
from ..utils import atomic_write_bytes, compiled_yet, progress_bar, restart_clock
from .checkpoint import claim_pretrain_dir, named_leaves, restore_tree

FORMAT = "jaxadapter.vpt-pretrain/1"
VPT_READER = C.ReaderOptions()  # VPT's BC pipeline: null actions dropped, the camera truncated
SUM_KEYS = ("n", "n_on", "nll_buttons", "nll_camera", "correct_buttons", "correct_camera")


@dataclass(frozen=True)
class PretrainConfig:
    batch: int = 4  # lanes: episodes run side by side, one chunk of each per step
    chunk: int | None = None  # frames per step and lane (the truncated-BPTT length); None: the tower's timesteps
    epochs: int = 4
    lr: float = 1e-3
    weight_decay: float = 0.05
    clip: float = 1.0
    seed: int = 0
    val_fraction: float = 0.2


def tiny_config(img: int = 16) -> V.VPTConfig:
    """A very small VPT-shaped tower for tests and quick runs: ``img`` x ``img`` frames, two CNN stacks (16, 32),
    hidsize 32, one transformer block of 2 heads over 8-frame chunks with 8 frames of memory."""
    return dataclasses.replace(V.demo_config(), img_shape=(img, img, 3), impala_chans=(16, 32), hidsize=32,
                               n_recurrence_layers=1, attention_heads=2, attention_memory_size=16, timesteps=8)


def with_size(cfg: V.VPTConfig, size: int) -> V.VPTConfig:
    """``cfg`` for square frames of ``size`` pixels (the CNN's dense layer follows the map it flattens)."""
    return dataclasses.replace(cfg, img_shape=(size, size, cfg.img_shape[2]))


# ----------------------------------------------------------------------------------------------- data


@dataclass
class Episodes:
    """Every usable episode, frames end to end: ``frames uint8 [N + 1, H, W, 3]`` (row N a blank frame the padding
    points at), ``button_class``/``camera_class int64 [N + 1]``, and episode i's rows ``start[i] : start[i] +
    length[i]``."""

    names: list[str]
    frames: np.ndarray
    button_class: np.ndarray
    camera_class: np.ndarray
    start: np.ndarray
    length: np.ndarray
    labels: dict[str, str]  # name -> "recorded" | "inferred" | "mixed"

    @property
    def pad_row(self) -> int:
        return len(self.frames) - 1


def load_episodes(data_dir, size: tuple[int, int], options: C.ReaderOptions = VPT_READER, log=print) -> Episodes:
    """Read a folder of recordings (recorded or inferred labels) at ``size`` (H, W); episodes with no rows left
    (every action null) are left out, with a line."""
    eps, problems = C.find_episodes(data_dir, options)
    for p in problems:
        log(p)
    names, frames, bcls, ccls, labels = [], [], [], [], {}
    for ep in eps:
        acts = C.load_episode_actions(ep, options)
        if len(acts["button_class"]) == 0:
            log(f"{ep.name}: no action left to learn from (all null); left out")
            continue
        f = np.concatenate(list(C.iter_episode_frames(ep, size, options)))
        names.append(ep.name)
        frames.append(f)
        bcls.append(acts["button_class"])
        ccls.append(acts["camera_class"])
        labels[ep.name] = C.labels_kind(ep)
    if not names:
        raise TrainError(f"{data_dir}: no usable episodes (NAME.mp4 + NAME.jsonl)" + (f": {problems[0]}" if problems else ""))
    length = np.array([len(b) for b in bcls], np.int64)
    h, w = size
    return Episodes(names, np.concatenate([*frames, np.zeros((1, h, w, 3), np.uint8)]),
                    np.concatenate([*bcls, [0]]).astype(np.int64), np.concatenate([*ccls, [0]]).astype(np.int64),
                    np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64), length, labels)


@dataclass(frozen=True)
class Lanes:
    """One pass: ``rows int64 [B, L]`` (rows of :class:`Episodes`, the pad row after a lane's end), ``first bool
    [B, L]`` (an episode starts), ``weight float32 [B, L]`` (1 real, 0 padding); L a multiple of the chunk."""

    rows: np.ndarray
    first: np.ndarray
    weight: np.ndarray

    def steps(self, chunk: int) -> int:
        return self.rows.shape[1] // chunk


def lay_out(data: Episodes, episodes: list[int], batch: int, chunk: int) -> Lanes:
    """``episodes`` (indices, in this order) end to end in ``min(batch, len(episodes))`` lanes, each to the lane
    with the fewest frames so far (the lower index on a tie), padded to a common multiple of ``chunk``."""
    n_lanes = max(1, min(batch, len(episodes)))
    lanes: list[list[int]] = [[] for _ in range(n_lanes)]
    filled = [0] * n_lanes
    for e in episodes:
        i = int(np.argmin(filled))
        lanes[i].append(e)
        filled[i] += int(data.length[e])
    total = -(-max(filled) // chunk) * chunk
    rows = np.full((batch, total), data.pad_row, np.int64)  # lanes beyond the episodes stay padding
    first = np.zeros((batch, total), bool)
    weight = np.zeros((batch, total), np.float32)
    for i, lane in enumerate(lanes):
        t = 0
        for e in lane:
            n = int(data.length[e])
            rows[i, t : t + n] = data.start[e] + np.arange(n)
            first[i, t] = True
            weight[i, t : t + n] = 1.0
            t += n
    return Lanes(rows, first, weight)


def epoch_lanes(data: Episodes, train: list[int], tc: PretrainConfig, chunk: int, epoch: int) -> Lanes:
    """The training lanes of ``epoch``: the episodes in the order of ``(seed, epoch)``."""
    order = np.random.default_rng([tc.seed, epoch]).permutation(len(train))
    return lay_out(data, [train[i] for i in order], tc.batch, chunk)


def _chunk_inputs(data: Episodes, lanes: Lanes, s: int, chunk: int):
    sl = slice(s * chunk, (s + 1) * chunk)
    rows = lanes.rows[:, sl]
    return (data.frames[rows], lanes.first[:, sl], data.button_class[rows], data.camera_class[rows], lanes.weight[:, sl])


# ----------------------------------------------------------------------------------------------- loss


def nll_sums(logp: dict, button_class, camera_class, weight) -> dict:
    """Weighted sums over ``[B, T]`` frames (:data:`SUM_KEYS`) of the heads' log-probabilities ``logp``
    (``{"buttons": [B, T, 8641], "camera": [B, T, 121]}``) at the targets."""
    on = camera_on(button_class)
    nll_b = -jnp.take_along_axis(logp["buttons"], button_class[..., None].astype(jnp.int32), -1)[..., 0]
    nll_c = -jnp.take_along_axis(logp["camera"], camera_class[..., None].astype(jnp.int32), -1)[..., 0] * on
    hit_b = jnp.argmax(logp["buttons"], -1) == button_class
    hit_c = (jnp.argmax(logp["camera"], -1) == camera_class) * on
    return {"n": weight.sum(), "n_on": (weight * on).sum(), "nll_buttons": (weight * nll_b).sum(),
            "nll_camera": (weight * nll_c).sum(), "correct_buttons": (weight * hit_b).sum(),
            "correct_camera": (weight * hit_c).sum()}


def chunk_sums(params, cfg: V.VPTConfig, frames, first, button_class, camera_class, weight, state):
    """One chunk: ``(sums, new_state)``; the incoming state is a constant (truncated BPTT)."""
    state = jax.lax.stop_gradient(state)
    latent, new_state = V.forward_chunk(params, cfg, frames, first, state, microbatch=None)
    return nll_sums(V.heads(params, cfg, latent), button_class, camera_class, weight), new_state


def loss_fn(params, cfg: V.VPTConfig, frames, first, button_class, camera_class, weight, state):
    """Mean NLL of the hierarchical action over the chunk's real frames; aux ``(sums, new_state)``."""
    sums, new_state = chunk_sums(params, cfg, frames, first, button_class, camera_class, weight, state)
    return (sums["nll_buttons"] + sums["nll_camera"]) / jnp.maximum(sums["n"], 1.0), (sums, new_state)


def _decayed(params) -> dict:
    """Weight decay on the policy's weight matrices and kernels only: not on norms, biases, the relative basis
    ``b_nd``, nor the value head (BC does not train it; decay alone would shrink it)."""
    def keep(path, leaf):
        name = jax.tree_util.keystr(path, simple=True, separator="/")
        return leaf.ndim >= 2 and name.endswith("weight") and not name.startswith("value_head")
    return jax.tree_util.tree_map_with_path(keep, params)


def make_optimizer(tc: PretrainConfig, total_steps: int):
    sched = optax.warmup_cosine_decay_schedule(0.0, tc.lr, max(1, total_steps // 20), max(2, total_steps), tc.lr * 0.1)
    return optax.chain(optax.clip_by_global_norm(tc.clip), optax.adamw(sched, weight_decay=tc.weight_decay, mask=_decayed))


@functools.cache
def make_step(cfg: V.VPTConfig, tc: PretrainConfig, total_steps: int):
    """The jitted train step ``(params, opt_state, state, frames, first, button_class, camera_class, weight) ->
    (params, opt_state, state, sums)`` (one per configuration: an interrupted and a resumed run share it)."""
    opt = make_optimizer(tc, total_steps)

    def step(params, opt_state, state, frames, first, bcls, ccls, weight):
        grads, (sums, state) = jax.grad(loss_fn, has_aux=True)(params, cfg, frames, first, bcls, ccls, weight, state)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, state, sums

    return jax.jit(step, donate_argnums=(0, 1, 2), compiler_options=V._cpu_compiler_options())


@functools.cache
def make_eval(cfg: V.VPTConfig):
    """The jitted validation chunk ``(params, state, frames, first, button_class, camera_class, weight) -> (sums, state)``."""
    return jax.jit(lambda p, state, *batch: chunk_sums(p, cfg, *batch, state), donate_argnums=(1,),
                   compiler_options=V._cpu_compiler_options())


def summarise(sums: dict) -> dict:
    """Sums -> the per-head means (module docstring); NaN where the count is 0."""
    s = {k: float(v) for k, v in sums.items()}

    def mean(k, n):
        return s[k] / s[n] if s[n] > 0 else float("nan")

    return {"nll": mean("nll_buttons", "n") + mean("nll_camera", "n"), "nll_buttons": mean("nll_buttons", "n"),
            "nll_camera": mean("nll_camera", "n"), "nll_camera_on": mean("nll_camera", "n_on"),
            "acc_buttons": mean("correct_buttons", "n"), "acc_camera": mean("correct_camera", "n_on"),
            "frames": int(s["n"]), "camera_on_frames": int(s["n_on"])}


def fresh_state(cfg: V.VPTConfig, batch: int) -> dict:
    """:func:`jaxadapter.backbones.vpt.initial_state` with a buffer of its own per leaf (that one shares its zeros
    between the caches, and a donated state must not hand one buffer over twice)."""
    return jax.tree_util.tree_map(jnp.copy, V.initial_state(cfg, batch))


def _add(total: dict, sums) -> dict:
    return {k: total.get(k, 0.0) + float(v) for k, v in jax.device_get(sums).items()}


def evaluate(params, cfg: V.VPTConfig, data: Episodes, val: list[int], batch: int, chunk: int) -> dict:
    """:func:`summarise` of the validation episodes run causally from a fresh state (empty without any)."""
    if not val:
        return {}
    lanes = lay_out(data, val, batch, chunk)
    run, state, total = make_eval(cfg), fresh_state(cfg, batch), {}
    for s in range(lanes.steps(chunk)):
        sums, state = run(params, state, *map(jnp.asarray, _chunk_inputs(data, lanes, s, chunk)))
        total = _add(total, sums)
    return summarise(total)


# ---------------------------------------------------------------------------------------------- files


def _save_checkpoint(path: Path, params, opt_state, epoch: int, step: int, meta: dict) -> None:
    from safetensors.numpy import save as save_tensors

    tensors = {**named_leaves(params, "params"), **named_leaves(opt_state, "opt")}
    atomic_write_bytes(path, save_tensors(tensors, metadata={"format": FORMAT, "epoch": str(epoch), "step": str(step),
                                                            "meta": json.dumps(meta, sort_keys=True)}))


def _load_checkpoint(path: Path, params_like, opt_like, meta: dict):
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            md = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise TrainError(f"{path}: unreadable checkpoint, damaged or cut short ({type(e).__name__}: {e}); start the "
                         "run again with --overwrite") from None
    if md.get("format") != FORMAT:
        raise TrainError(f"{path}: not a VPT pretraining checkpoint (format {md.get('format')!r})")
    if json.loads(md.get("meta", "null")) != meta:
        raise TrainError(f"{path}: cannot resume: the run was made with other options or data ({md.get('meta')}); "
                         "resume with the same ones, or start again with --overwrite")
    return (restore_tree(path, tensors, "params", params_like, "the VPT configuration"),
            restore_tree(path, tensors, "opt", opt_like, "the optimiser"), int(md["epoch"]), int(md["step"]))


def _keep_metrics(path: Path, last_epoch: int) -> None:
    """``metrics.jsonl`` without the lines of epochs after ``last_epoch`` (an interrupted epoch's, redone now)."""
    if path.is_file():
        lines = [ln for ln in path.read_text().splitlines() if ln.strip() and json.loads(ln)["epoch"] <= last_epoch]
        atomic_write_bytes(path, "".join(ln + "\n" for ln in lines).encode())


def _last_record(path: Path) -> dict:
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()] if path.is_file() else []
    return json.loads(lines[-1]) if lines else {}


def _append_metrics(path: Path, record: dict) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(record, sort_keys=True) + "\n")


# ---------------------------------------------------------------------------------------------- fit


def _starting_point(cfg: V.VPTConfig | None, init, seed: int):
    if init is None:
        cfg = cfg or V.demo_config()
        return cfg, V.init(jax.random.key(seed), cfg)
    bb = load_backbone(init)
    if bb.kind != "vpt":
        raise TrainError(f"{init}: a {bb.kind} backbone; --init takes a VPT (a converted or pretrained one)")
    return bb.config, bb.params


def fit(data_dir, out_dir, cfg: V.VPTConfig | None = None, tc: PretrainConfig = PretrainConfig(), init=None,
        resume: bool = False, overwrite: bool = False, options: C.ReaderOptions = VPT_READER,
        progress: bool = True, log=print) -> dict:
    """Pretrain a VPT tower on a folder of recordings; returns the last epoch's record (``metrics.jsonl``).

    ``cfg``: a new tower's configuration (default :func:`jaxadapter.backbones.vpt.demo_config`), or ``init``: a
    VPT folder to start from. ``resume`` / ``overwrite``: see
    :func:`~jaxadapter.training.checkpoint.claim_pretrain_dir`."""
    out = Path(out_dir).resolve()
    if init is not None and Path(init).resolve() == out:
        raise TrainError(f"{out}: --init and --out are the same folder; write the pretrained tower elsewhere")
    cfg, params = _starting_point(cfg, init, tc.seed)
    chunk = tc.chunk or cfg.timesteps
    data = load_episodes(data_dir, cfg.img_shape[:2], options, log)
    train_names, val_names = split_episodes(data.names, tc.val_fraction, tc.seed)
    index = {n: i for i, n in enumerate(data.names)}
    train, val = [index[n] for n in train_names], [index[n] for n in val_names]
    steps = [epoch_lanes(data, train, tc, chunk, e).steps(chunk) for e in range(tc.epochs)]
    opt_state = make_optimizer(tc, sum(steps)).init(params)
    meta = {"train": dataclasses.asdict(tc), "vpt": cfg.to_json(), "init": None if init is None else str(init),
            "reader": dataclasses.asdict(options), "episodes": {n: int(data.length[index[n]]) for n in data.names},
            "val": val_names}
    ckpt, metrics_path = out / "train" / "checkpoint.safetensors", out / "train" / "metrics.jsonl"
    first_epoch, step = 0, 0
    if claim_pretrain_dir(out, resume, overwrite):
        params, opt_state, first_epoch, step = _load_checkpoint(ckpt, params, opt_state, meta)
        _keep_metrics(metrics_path, first_epoch)
        log(f"resuming after epoch {first_epoch} (step {step})")
    (out / "train").mkdir(parents=True, exist_ok=True)
    kinds = sorted(set(data.labels.values()))
    log(f"{len(train)} training and {len(val)} validation episodes ({int(data.length.sum())} frames, labels "
        f"{'/'.join(kinds)}), {tc.batch} lanes of {chunk}-frame chunks")
    if first_epoch == 0:
        metrics_path.unlink(missing_ok=True)
        base = {"epoch": 0, "step": 0, "val": evaluate(params, cfg, data, val, tc.batch, chunk)}
        _append_metrics(metrics_path, base)
        log("epoch 0: val " + json.dumps(base["val"]))
    train_step = make_step(cfg, tc, sum(steps))
    name = out.name or "policy"
    source = {"pretrained_on": str(data_dir), "labels": kinds, "init": meta["init"]}
    record = _last_record(metrics_path)  # what a resumed run that has nothing left to do returns
    for epoch in range(first_epoch, tc.epochs):
        lanes = epoch_lanes(data, train, tc, chunk, epoch)
        state, total = fresh_state(cfg, tc.batch), {}
        with progress_bar(steps[epoch], f"vpt epoch {epoch + 1}/{tc.epochs}", "chunk", disable=not progress,
                          leave=False) as bar:
            compiling = not compiled_yet(train_step)
            if compiling:
                bar.set_postfix_str("compiling the train step")
            for s in range(steps[epoch]):
                params, opt_state, state, sums = train_step(params, opt_state, state,
                                                            *map(jnp.asarray, _chunk_inputs(data, lanes, s, chunk)))
                total = _add(total, sums)
                step += 1
                bar.update(1)
                if compiling:
                    compiling = False
                    restart_clock(bar)
        train_metrics = summarise(total)
        if not np.isfinite(train_metrics["nll"]):
            raise TrainError(f"epoch {epoch + 1}: the loss is not finite; the last good tower is kept in {out}")
        record = {"epoch": epoch + 1, "step": step, "train": train_metrics,
                  "val": evaluate(params, cfg, data, val, tc.batch, chunk)}
        save_converted(out, "vpt", cfg.to_json(), params, source={**source, "epoch": epoch + 1})
        write_released(out, name, cfg, params)
        _append_metrics(metrics_path, record)
        _save_checkpoint(ckpt, params, opt_state, epoch + 1, step, meta)  # last: the epoch is done once it is written
        log(f"epoch {epoch + 1}: train nll {train_metrics['nll']:.4f}, val " + json.dumps(record["val"]))
    return record


__all__ = ["PretrainConfig", "tiny_config", "with_size", "Episodes", "load_episodes", "Lanes", "lay_out", "epoch_lanes", "nll_sums",
           "loss_fn", "make_step", "evaluate", "summarise", "fit"]
