"""Contrastive pretraining of a SigLIP / SigLIP2 model (vision and text towers) on synthetic recordings.

The pairs are (frame, caption): every ``stride``-th frame of each recording of a synthetic folder, read
through :mod:`jaxadapter.data.contractor` (as recorded, the GUI cursor drawn, all frames kept) and
preprocessed by the tower's own image processor (:class:`jaxadapter.backbones.siglip.Preprocessing`: the
resize on the host, the uint8 pixel table inside the jitted step, as the extraction feeds the backbone), with
the caption written from the replayed truth of that frame (:mod:`jaxadapter.data.captions`). The last
``val_fraction`` of the recordings (by name; at least one) are held out for validation.

The loss is the sigmoid loss of Zhai et al. 2023 ("Sigmoid Loss for Language Image Pre-Training", Algorithm 1):
with ``x_i`` and ``y_j`` the L2-normalised image and text embeddings of a batch of ``n`` pairs,
``t = exp(logit_scale)`` and ``b = logit_bias``,

    loss = -1/n * sum_ij log sigmoid(z_ij * (t * x_i . y_j + b))

where ``z_ij`` is +1 on the diagonal (a frame and its own caption) and -1 elsewhere (``positives="caption"``
makes every pair whose captions are the same text positive, since a template grammar repeats captions). The
paper's normalisation is by ``n``, not ``n^2``: the loss is ``n`` times the mean over the pairs. ``logit_scale``
starts at ``log 10`` and ``logit_bias`` at -10, as the paper does (the bias balances the many negatives at the
start). The logits are HF ``SiglipModel``'s ``logits_per_text``
(:func:`jaxadapter.backbones.siglip.logits_per_text`).

The step (both towers' forward, loss, gradient, ``optax.chain(clip_by_global_norm, adamw)`` update; weight
decay on matrices only) is one jitted function with the parameters and optimiser state donated. The
parameters are one tree in the converted folder's layout: the vision tower at the top (HF ``vision_model.``
keys), ``text_model/...``, ``logit_scale``, ``logit_bias``. Batches are a permutation of the training pairs
drawn from ``(seed, epoch)`` alone, so an epoch is the same whether or not the run was interrupted before it.

After every epoch: the validation loss (fixed batches of the held-out pairs), zero-shot text -> frame retrieval
on the held-out frames (:func:`retrieval`), a training checkpoint (``OUT/train/checkpoint.safetensors``:
parameters, optimiser state, epoch, history, the run's description; atomic; ``OUT/train/metrics.jsonl`` a
line per epoch, epoch 0 the initial model) and the converted folder itself
(``OUT/config.json`` + ``OUT/params.safetensors``: kind ``siglip`` / ``siglip2`` with ``text_config`` and the
caption vocabulary, loadable by :func:`jaxadapter.backbones.load_backbone`, whose vision tower the extraction
and the adapters then use unchanged). A run started again with the same options resumes after the last
finished epoch and ends bit for bit where the uninterrupted run would (``resume=True``; ``--resume`` on the command line).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxadapter.nn as nn

from ..backbones import siglip, truth
from ..backbones.checkpoints import load_converted, save_converted
from ..data import captions as C
from ..data import contractor
from ..errors import CheckpointError, TrainError
from ..utils import atomic_write_bytes, progress_bar
from .checkpoint import claim_pretrain_dir, named_leaves, restore_tree

FORMAT = "jaxadapter.pretrain-siglip/1"
POSITIVES = ("diagonal", "caption")
READER = contractor.ReaderOptions(drop_null=False)  # every frame is a picture worth a caption, null action or not


@dataclass(frozen=True)
class PretrainConfig:
    """The options of a pretraining run (all of them part of its identity: a resume must repeat them)."""

    epochs: int = 10
    batch_size: int = 64
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    warmup_fraction: float = 0.1  # of all steps, linear from 0; then cosine to 1% of learning_rate
    stride: int = 4  # every stride-th frame of a recording is a pair
    val_fraction: float = 0.2  # of the recordings (by name, the last), at least one
    seed: int = 0
    positives: str = "diagonal"  # POSITIVES
    text_layers: int = 3
    text_positions: int | None = None  # the text tower's max_position_embeddings; None: captions' longest, to 8
    facets: tuple[str, ...] = C.FACETS

    def __post_init__(self):
        if self.positives not in POSITIVES:
            raise TrainError(f"positives {self.positives!r}: expected one of {', '.join(POSITIVES)}")
        if not 0.0 < self.val_fraction < 1.0:
            raise TrainError(f"val_fraction must be between 0 and 1, got {self.val_fraction}")
        for name in ("epochs", "batch_size", "stride", "text_layers"):
            if getattr(self, name) < 1:
                raise TrainError(f"{name} must be >= 1, got {getattr(self, name)}")
        object.__setattr__(self, "facets", tuple(self.facets))

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}


@dataclass
class Pairs:
    """(frame, caption) pairs: ``x`` uint8, what the tower's jitted encoder takes (FixRes ``[N, S, S, 3]``,
    NaFlex patches ``[N, n, p*p*3]``), ``ids`` int32 ``[N, T]``, and the caption texts."""

    x: np.ndarray
    ids: np.ndarray
    captions: list[str]

    def __len__(self) -> int:
        return len(self.captions)


# ------------------------------------------------------------------------------------------ the model


def text_config_for(vcfg: siglip.AnyConfig, cfg: PretrainConfig) -> siglip.SiglipTextConfig:
    """The text tower paired with vision tower ``vcfg``: its width, heads and MLP ratio, ``text_layers`` layers,
    the caption vocabulary, and ``text_positions`` (or the longest caption of ``facets`` rounded up to 8)."""
    positions = cfg.text_positions or 8 * math.ceil(C.max_tokens(cfg.facets) / 8)
    if positions < C.max_tokens(cfg.facets):
        raise TrainError(f"text_positions {positions}: captions of {', '.join(cfg.facets)} take up to "
                         f"{C.max_tokens(cfg.facets)} tokens")
    return siglip.SiglipTextConfig(
        vocab_size=len(C.VOCAB), hidden_size=vcfg.hidden_size, intermediate_size=vcfg.intermediate_size,
        num_hidden_layers=cfg.text_layers, num_attention_heads=vcfg.num_attention_heads,
        max_position_embeddings=positions, hidden_act=vcfg.hidden_act, layer_norm_eps=vcfg.layer_norm_eps,
        projection_size=vcfg.hidden_size)


def init_text(key: jax.Array, tcfg: siglip.SiglipTextConfig) -> dict:
    """A fresh text tower and the two contrastive scalars: ``{"text_model", "logit_scale" [1] = log 10,
    "logit_bias" [1] = -10}`` (the SigLIP paper's initialisation)."""
    return {"text_model": nn.init(key, siglip.text_param_spec(tcfg)),
            "logit_scale": jnp.full((1,), math.log(10.0), jnp.float32), "logit_bias": jnp.full((1,), -10.0, jnp.float32)}


def _embed_images(params, vcfg, x_u8, table, pos_weights):
    """uint8 pairs' ``x`` -> pooled image embeddings ``[B, D]`` (the backbone's own encoders)."""
    if isinstance(vcfg, siglip.SiglipVisionConfig):
        return siglip._encode_fixres_u8(params, vcfg, x_u8, table, False)
    pos_bnk = jnp.broadcast_to(pos_weights, (x_u8.shape[0], *pos_weights.shape[1:]))
    return siglip._encode_naflex_u8(params, vcfg, x_u8, table, pos_bnk, False)


def sigmoid_loss(logits_tb: jax.Array, z_tb: jax.Array) -> jax.Array:
    """The SigLIP loss of ``[n, n]`` logits and labels ``z`` (+1 / -1): ``-sum log sigmoid(z * logits) / n``."""
    return -jnp.sum(jax.nn.log_sigmoid(z_tb * logits_tb)) / logits_tb.shape[0]


def floor_loss(ids_bt: np.ndarray, positives: str) -> float:
    """The lowest loss logits that know nothing of the pairs can reach on this batch: one constant logit, at the
    share ``p`` of positive pairs (``-(k log p + (n^2 - k) log(1 - p)) / n`` for ``k`` positives). A loss below it
    is information about which caption goes with which frame."""
    z = np.asarray(_labels(jnp.asarray(ids_bt), positives))
    n, k = len(z), int((z > 0).sum())
    p = k / z.size
    return float(-(k * math.log(p) + (z.size - k) * math.log1p(-p)) / n) if k < z.size else 0.0


def _labels(ids_bt: jax.Array, positives: str) -> jax.Array:
    n = ids_bt.shape[0]
    if positives == "caption":
        same = jnp.all(ids_bt[:, None, :] == ids_bt[None, :, :], axis=-1)
    else:
        same = jnp.eye(n, dtype=bool)
    return jnp.where(same, 1.0, -1.0)


def loss_fn(params, vcfg, tcfg, positives, x_u8, ids_bt, table, pos_weights):
    """The batch's sigmoid loss (texts as rows, as ``logits_per_text``)."""
    img_bd = _embed_images(params, vcfg, x_u8, table, pos_weights)
    txt_bd = siglip._text_tower(params["text_model"], tcfg, ids_bt, None)[1]
    logits = siglip.logits_per_text(txt_bd, img_bd, params["logit_scale"], params["logit_bias"])
    return sigmoid_loss(logits, _labels(ids_bt, positives))


def optimizer(cfg: PretrainConfig, total_steps: int) -> optax.GradientTransformation:
    """``clip_by_global_norm(1)`` then AdamW (b2 0.95, as SigLIP) on a warmup + cosine schedule; weight decay on
    matrices only (not on biases, norms, the two scalars)."""
    warmup = max(1, round(cfg.warmup_fraction * total_steps))
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, warmup, max(total_steps, warmup + 1),
                                                  end_value=cfg.learning_rate * 0.01)
    decay = functools.partial(jax.tree_util.tree_map, lambda a: a.ndim >= 2)
    return optax.chain(optax.clip_by_global_norm(1.0),
                       optax.adamw(schedule, b1=0.9, b2=0.95, weight_decay=cfg.weight_decay, mask=decay))


@functools.cache
def _steps(vcfg, tcfg, cfg: PretrainConfig, total_steps: int):
    """The jitted train step and loss for one run's shapes and options (kept per process)."""
    opt = optimizer(cfg, total_steps)
    loss = functools.partial(loss_fn, vcfg=vcfg, tcfg=tcfg, positives=cfg.positives)

    def train_step(params, opt_state, x_u8, ids_bt, table, pos_weights):
        value, grads = jax.value_and_grad(lambda p: loss(p, x_u8=x_u8, ids_bt=ids_bt, table=table,
                                                         pos_weights=pos_weights))(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    def eval_loss(params, x_u8, ids_bt, table, pos_weights):
        return loss(params, x_u8=x_u8, ids_bt=ids_bt, table=table, pos_weights=pos_weights)

    return opt, jax.jit(train_step, donate_argnums=(0, 1)), jax.jit(eval_loss)


@functools.cache
def _embedders(vcfg, tcfg):
    images = jax.jit(lambda p, x, table, pos: _embed_images(p, vcfg, x, table, pos))
    texts = jax.jit(lambda p, ids: siglip._text_tower(p, tcfg, ids, None)[1])
    return images, texts


# ------------------------------------------------------------------------------------------- the data


def _pos_weights(vcfg, x_shape) -> np.ndarray:
    """NaFlex: ``[1, n, grid^2]`` position resize weights of the pairs' patch grid; FixRes: an unused ``[1]``."""
    if isinstance(vcfg, siglip.SiglipVisionConfig):
        return np.zeros((1,), np.float32)
    gh, gw = x_shape
    return siglip._resize_matrix(gh, gw, vcfg.grid, gh * gw)[None]


def load_pairs(episodes, vcfg, pre: siglip.Preprocessing, tcfg, cfg: PretrainConfig, bar=None):
    """The pairs of ``episodes`` (reader ``EpisodeFiles`` of synthetic recordings) and the patch grid of NaFlex
    frames (None for FixRes). Raises :class:`TrainError` for a recording that is not a synthetic one."""
    xs, captions, grid = [], [], None
    for ep in episodes:
        origin = truth.find_origin(ep)
        if origin is None:
            raise TrainError(f"{ep.segments[0][1]}: recording {ep.name!r} is not a synthetic one (no synthetic.json "
                             "entry beside it names its simulation); captions are written from the replayed truth, "
                             "so pretraining takes only folders written by python -m jaxadapter.synthetic")
        rows = contractor.load_episode_actions(ep, READER)
        offsets = np.asarray(truth.segment_offsets(ep))
        sim_frames = offsets[rows["segment"]] + rows["frame"]
        keep = np.arange(len(sim_frames)) % cfg.stride == 0
        captions += C.replay_captions(origin, sim_frames[keep], cfg.facets)
        start = 0
        for frames in contractor.iter_episode_frames(ep, None, READER):
            k = keep[start : start + len(frames)]
            start += len(frames)
            if k.any():
                x = siglip._resize_for(frames[k], vcfg, pre)
                if not isinstance(vcfg, siglip.SiglipVisionConfig):
                    p = vcfg.patch_size
                    grid = (x.shape[1] // p, x.shape[2] // p)
                    x = siglip._patches(x, p)
                xs.append(x)
            if bar is not None:
                bar.update(len(frames))
    x = np.concatenate(xs) if xs else np.zeros((0,), np.uint8)
    if len(x) != len(captions):
        raise TrainError(f"{episodes[0].segments[0][0]}: {len(x)} frames decoded for {len(captions)} captions")
    return Pairs(x, C.tokenize(captions, tcfg.max_position_embeddings), captions), grid


# -------------------------------------------------------------------------------------- evaluation


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


def embed(params, vcfg, tcfg, pairs: Pairs, table, pos_weights, texts: list[str], batch: int = 64):
    """Normalised image embeddings of ``pairs`` and text embeddings of ``texts``, float32 numpy."""
    images_fn, texts_fn = _embedders(vcfg, tcfg)
    img = np.concatenate([np.asarray(images_fn(params, pairs.x[s], table, pos_weights)) for s in _chunks(len(pairs), batch)])
    ids = C.tokenize(texts, tcfg.max_position_embeddings)
    txt = np.concatenate([np.asarray(texts_fn(params["text_model"], ids[s])) for s in _chunks(len(ids), batch)])
    return img, txt


def retrieval(logits_qn: np.ndarray, queries: list[str], frame_captions: list[str], ks=(1, 5)) -> dict:
    """Text -> frame retrieval: for each query (a caption), the frames ranked by ``logits_qn [Q, N]``; recall@k is
    the share of queries whose top ``k`` frames hold one whose caption is the query, chance@k the same for a
    random ranking (:func:`jaxadapter.data.captions.recall_chance`, from each query's number of matching frames)."""
    fc = np.asarray(frame_captions, dtype=object)
    n = len(fc)
    order = np.argsort(-logits_qn, axis=1, kind="stable")
    right = np.stack([fc[order[q]] == queries[q] for q in range(len(queries))])  # [Q, N] in ranked order
    matches = right.sum(1)
    out = {"queries": len(queries), "frames": n}
    for k in ks:
        out[f"recall@{k}"] = float(right[:, :k].any(1).mean())
        out[f"chance@{k}"] = float(C.recall_chance(matches, n, k).mean())
    return out


def evaluate(params, vcfg, tcfg, val: Pairs, table, pos_weights, eval_fn, cfg: PretrainConfig, seen: set) -> dict:
    """Validation loss (the held-out pairs in fixed batches of ``batch_size``, or one batch of all when fewer;
    a fixed order drawn from ``seed``) beside its :func:`floor_loss` (``val_floor``) and text -> frame retrieval with the distinct held-out captions as
    queries over all held-out frames; ``unseen_queries``: those never written for a training frame."""
    n = len(val)
    b = min(cfg.batch_size, n)
    order = np.random.default_rng([cfg.seed, 1 << 20]).permutation(n)
    batches = list(_chunks(n - n % b, b))
    losses = [float(eval_fn(params, val.x[order[s]], val.ids[order[s]], table, pos_weights)) for s in batches]
    floors = [floor_loss(val.ids[order[s]], cfg.positives) for s in batches]
    queries = sorted(set(val.captions))
    img, txt = embed(params, vcfg, tcfg, val, table, pos_weights, queries)
    logits = np.asarray(siglip.logits_per_text(txt, img, params["logit_scale"], params["logit_bias"]))
    return {"val_loss": float(np.mean(losses)), "val_floor": float(np.mean(floors)), **retrieval(logits, queries, val.captions),
            "unseen_queries": sum(q not in seen for q in queries)}


# ------------------------------------------------------------------------------------- checkpoints


def _checkpoint_path(out: Path) -> Path:
    return out / "train" / "checkpoint.safetensors"


def save_checkpoint(path: Path, params, opt_state, *, epoch: int, step: int, run: dict, history: list) -> None:
    """Parameters, optimiser state and the run's record, in one safetensors file written atomically."""
    from safetensors.numpy import save

    tensors = {**named_leaves(params, "params"), **named_leaves(opt_state, "opt")}
    meta = {"format": FORMAT, "epoch": str(epoch), "step": str(step), "run": json.dumps(run, sort_keys=True),
            "history": json.dumps(history)}
    atomic_write_bytes(path, save(tensors, metadata=meta))


def read_checkpoint(path: Path) -> tuple[dict, dict]:
    """``(metadata, tensors)`` of a pretraining checkpoint; :class:`TrainError` when it is not one or is damaged."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        meta = {**meta, "run": json.loads(meta["run"]), "history": json.loads(meta["history"]),
                "epoch": int(meta["epoch"]), "step": int(meta["step"])}
    except (SafetensorError, OSError, ValueError, KeyError) as e:
        raise TrainError(f"{path}: unreadable pretraining checkpoint, damaged or cut short ({type(e).__name__}: {e}); "
                         "start the run again with --overwrite") from None
    if meta.get("format") != FORMAT:
        raise TrainError(f"{path}: not a pretraining checkpoint of format {FORMAT} (format {meta.get('format')!r})")
    return meta, tensors


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            show = (lambda v: f"{len(v)} names" if isinstance(v, list) and len(v) > 4 else json.dumps(v))
            out.append(f"{prefix}{k} {show(a)} (now {show(b)})")
    return out


def folder_config(vcfg, pre: siglip.Preprocessing, tcfg, cfg: PretrainConfig) -> dict:
    """``config.json``'s ``config`` of the pretrained folder: the vision config and preprocessing as a converted
    folder holds them, ``text_config`` (with the special token ids, as HF's), and the caption ``tokenizer``."""
    text = dict(siglip.text_config_to_dict(tcfg), pad_token_id=C.PAD, eos_token_id=C.EOS, bos_token_id=C.BOS)
    tokenizer = {"kind": "jaxadapter.data.captions word-level", "vocab": list(C.VOCAB), "padding": "max_length",
                 "max_length": tcfg.max_position_embeddings, "facets": list(cfg.facets)}
    return dict(siglip.config_to_dict(vcfg), preprocessing=pre.to_dict(),
                preprocessing_from="the tower pretrained on it", text_config=text, tokenizer=tokenizer)


def tokenizer_of(folder) -> tuple[tuple[str, ...], int]:
    """``(vocab, max_length)`` of a pretrained folder's captions (its ``config.json``'s ``tokenizer``)."""
    _, config, _, _ = load_converted(folder)
    tok = config.get("tokenizer")
    if not isinstance(tok, dict) or "vocab" not in tok:
        raise CheckpointError(f"{folder}/config.json: no caption tokenizer (not a folder written by "
                              "python -m jaxadapter.pretrain siglip2)")
    return tuple(tok["vocab"]), int(tok["max_length"])


# -------------------------------------------------------------------------------------------- the run


def _start(init: str | None, seed: int, vision_config: siglip.SiglipVisionConfig | None = None):
    """The vision tower to start from: ``(kind, vcfg, preprocessing, vision params, text tree or None, where)``;
    without ``init`` a random ``vision_config`` tower (default :func:`~jaxadapter.backbones.siglip.demo_config`)."""
    if init is None:
        vcfg = vision_config or siglip.demo_config()
        pre = siglip.Preprocessing.from_dict(siglip.demo_folder_config(vcfg)["preprocessing"], "demo")
        return "siglip", vcfg, pre, siglip.init(jax.random.PRNGKey(seed), vcfg), None, "random demo tower"
    kind, config, params, _ = load_converted(init)
    if kind not in siglip.CONFIG_OF:
        raise TrainError(f"{init}: a {kind} folder; --init takes a SigLIP / SigLIP2 tower (kind siglip or siglip2)")
    where = f"{init}/config.json"
    vcfg = siglip.config_from_dict(kind, config, where)
    pre = config.get("preprocessing")
    pre = siglip.default_preprocessing(vcfg) if pre is None else siglip.Preprocessing.from_dict(pre, where)
    if not vcfg.vision_use_head:
        raise TrainError(f"{where}: the tower has no MAP head (vision_use_head false); SigLIP's image embedding is its "
                         "pooled head output")
    text = {k: params.pop(k) for k in siglip.TEXT_KEYS if k in params}
    return kind, vcfg, pre, params, (text or None), str(init)


def pretrain(data_dir, out_dir, cfg: PretrainConfig = PretrainConfig(), init: str | None = None, resume: bool = False,
             overwrite: bool = False, progress: bool = True, log=print, on_step=None,
             vision_config: siglip.SiglipVisionConfig | None = None) -> dict:
    """Pretrain both towers on the synthetic recordings of ``data_dir`` into the converted folder ``out_dir``
    (see the module docstring); ``init``: a converted SigLIP folder whose vision tower (and text tower, when it
    has one of the same vocabulary) to start from, else a random tower of ``vision_config`` (default
    :func:`~jaxadapter.backbones.siglip.demo_config`). ``resume`` continues a run of the same options after its last finished epoch, ``overwrite`` starts
    it again (:func:`~jaxadapter.training.checkpoint.claim_pretrain_dir`). ``on_step(epoch, step)``
    is called after each step (tests interrupt runs with it). Returns the history's last record."""
    out = Path(out_dir)
    ckpt = _checkpoint_path(out)
    episodes, _ = contractor.find_episodes(data_dir, READER)
    n_val = max(1, round(cfg.val_fraction * len(episodes)))
    if len(episodes) <= n_val:
        raise TrainError(f"{data_dir}: {len(episodes)} recording(s); {n_val} held out for validation leave none to "
                         "train on (write more episodes or pass a smaller --val-fraction)")
    train_eps, val_eps = episodes[:-n_val], episodes[-n_val:]
    if init is not None and vision_config is not None:
        raise TrainError(f"{init}: a tower to start from and a vision configuration for a new one; give one of them")
    kind, vcfg, pre, vision, text, started = _start(init, cfg.seed, vision_config)
    tcfg = text_config_for(vcfg, cfg)
    if text is not None:
        try:
            siglip.SiglipText(tcfg, text, f"{init}/params.safetensors")
        except CheckpointError as e:
            raise TrainError(f"{init}: its text tower does not fit the captions' ({e}); start from a vision-only "
                             "folder or one this command wrote with the same options") from None
    run = {"config": cfg.to_dict(), "kind": kind, "vision_config": siglip.config_to_dict(vcfg),
           "preprocessing": pre.to_dict(), "text_config": siglip.text_config_to_dict(tcfg), "vocab": list(C.VOCAB),
           "init": started, "train": [e.name for e in train_eps], "val": [e.name for e in val_eps]}
    meta = None
    if claim_pretrain_dir(out, resume, overwrite):
        meta, tensors = read_checkpoint(ckpt)
        diffs = _differences(meta["run"], run)
        if diffs:
            raise TrainError(f"{out}: cannot resume: the run there was made with " + "; ".join(diffs) +
                             "; resume with the same options, or start again with --overwrite")

    bar = progress_bar(None, "reading pairs", unit="frame", disable=not progress)
    try:
        train, grid = load_pairs(train_eps, vcfg, pre, tcfg, cfg, bar)
        val, _ = load_pairs(val_eps, vcfg, pre, tcfg, cfg, bar)
    finally:
        bar.close()
    if len(train) < cfg.batch_size:
        raise TrainError(f"{data_dir}: {len(train)} training pairs (every {cfg.stride}-th frame of "
                         f"{len(train_eps)} recording(s)), fewer than one batch of {cfg.batch_size}; lower --batch-size "
                         "or --stride, or write more frames")
    if len(val) < 2:
        raise TrainError(f"{data_dir}: {len(val)} validation pair(s); the held-out recordings need at least 2 frames")
    steps_per_epoch = len(train) // cfg.batch_size
    total = steps_per_epoch * cfg.epochs
    opt, train_step, eval_fn = _steps(vcfg, tcfg, cfg, total)
    table = jax.device_put(pre.pixel_table())
    pos_weights = jax.device_put(_pos_weights(vcfg, grid))
    seen = set(train.captions)

    params = {**vision, **(text or init_text(jax.random.PRNGKey(cfg.seed + 1), tcfg))}
    params = jax.device_put(jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), params))
    opt_state = opt.init(params)
    if meta is not None:
        params = restore_tree(ckpt, tensors, "params", params, "this run's model")
        opt_state = restore_tree(ckpt, tensors, "opt", opt_state, "this run's optimiser")
        epoch, step, history = meta["epoch"], meta["step"], meta["history"]
        log(f"resuming {out} after epoch {epoch} of {cfg.epochs} (step {step})")
    else:
        epoch, step = 0, 0
        history = [{"epoch": 0, "train_loss": None, **evaluate(params, vcfg, tcfg, val, table, pos_weights, eval_fn, cfg, seen)}]
    log(f"{len(train)} training pairs ({len(train_eps)} recordings), {len(val)} validation pairs ({len(val_eps)}), "
        f"{len(set(val.captions))} distinct validation captions, {history[-1]['unseen_queries']} never written for a "
        f"training frame; {steps_per_epoch} steps of {cfg.batch_size} per epoch")
    if epoch == 0:
        log(_line(history[0], cfg.epochs))
    while epoch < cfg.epochs:
        epoch += 1
        params, opt_state, step, loss = _epoch(train_step, params, opt_state, train, table, pos_weights, cfg, epoch,
                                               step, steps_per_epoch, progress, on_step)
        record = {"epoch": epoch, "train_loss": loss,
                  **evaluate(params, vcfg, tcfg, val, table, pos_weights, eval_fn, cfg, seen)}
        history.append(record)
        # the checkpoint first: a run cut between the two writes resumes from it and writes the folder again
        save_checkpoint(ckpt, params, opt_state, epoch=epoch, step=step, run=run, history=history)
        _save_folder(out, kind, vcfg, pre, tcfg, cfg, params, history, started, data_dir)
        log(_line(record, cfg.epochs))
    if meta is not None and meta["epoch"] >= cfg.epochs:
        log(f"{out}: already pretrained ({cfg.epochs} epochs); nothing to do")
        _save_folder(out, kind, vcfg, pre, tcfg, cfg, params, history, started, data_dir)
    return history[-1]


def _epoch(train_step, params, opt_state, train, table, pos_weights, cfg: PretrainConfig, epoch: int, step: int,
           steps_per_epoch: int, progress: bool, on_step):
    """One epoch of ``train_step`` over the training pairs in the epoch's order (seeded by ``(seed, epoch)``);
    ``(params, opt_state, step, mean train loss)``."""
    order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train))
    losses = []
    ebar = progress_bar(steps_per_epoch, f"epoch {epoch}/{cfg.epochs}", unit="step", disable=not progress)
    try:
        for i in range(steps_per_epoch):
            idx = np.sort(order[i * cfg.batch_size : (i + 1) * cfg.batch_size])
            params, opt_state, loss = train_step(params, opt_state, train.x[idx], train.ids[idx], table, pos_weights)
            losses.append(loss)
            step += 1
            ebar.update(1)
            if on_step is not None:
                on_step(epoch, step)
    finally:
        ebar.close()
    return params, opt_state, step, float(np.mean(jax.device_get(losses)))


def _line(r: dict, epochs: int) -> str:
    train = "" if r["train_loss"] is None else f"train loss {r['train_loss']:.4f}, "
    return (f"epoch {r['epoch']}/{epochs}: {train}val loss {r['val_loss']:.4f} (floor {r['val_floor']:.4f}); text->frame recall@1 "
            f"{r['recall@1']:.3f} (chance {r['chance@1']:.3f}), @5 {r['recall@5']:.3f} (chance {r['chance@5']:.3f}) "
            f"over {r['queries']} captions x {r['frames']} frames")


def _save_folder(out: Path, kind, vcfg, pre, tcfg, cfg, params, history, started, data_dir) -> None:
    host = jax.device_get(params)
    source = {"pretrained": {"command": "python -m jaxadapter.pretrain siglip2", "data": str(data_dir),
                             "init": started, "epochs_done": history[-1]["epoch"], "epochs": cfg.epochs,
                             "last": history[-1]}}
    save_converted(out, kind, folder_config(vcfg, pre, tcfg, cfg), host, source=source)
    atomic_write_bytes(out / "train" / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in history).encode())


__all__ = ["FORMAT", "POSITIVES", "PretrainConfig", "Pairs", "text_config_for", "init_text", "sigmoid_loss", "loss_fn",
           "floor_loss", "optimizer", "load_pairs", "embed", "retrieval", "evaluate", "save_checkpoint", "read_checkpoint",
           "folder_config", "tokenizer_of", "pretrain"]
