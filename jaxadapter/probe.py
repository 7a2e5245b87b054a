"""Linear probes of what a backbone's frame features carry: fitted on the training episodes, scored on validation.

    python -m jaxadapter.probe --cache DIR [--cache DIR ...] [--data DIR] [--truth CACHE] [--controls]
        [--json PATH] [--figure PATH]

For every field below, a multinomial logistic regression (features standardised by the training rows' mean
and deviation, L2 penalty :data:`L2`, full-batch Adam for :data:`STEPS` steps: every field of a cache in one
jitted call) is fitted on the frames of the training episodes and scored on the frames of the validation
episodes, with the split the training uses (:func:`jaxadapter.data.sampling.split_episodes` with
``TrainConfig``'s ``val_fraction`` and seed). A probe's score is accuracy and balanced accuracy (the mean
recall over the classes present in validation) beside those of the majority class of the training rows.

Fields a recording carries (real contractor lines carry them too):

* ``gui``: ``isGuiOpen``; ``hotbar``: the selected slot 0-8; ``pitch``: the line's pitch in :data:`PITCH_EDGES`
  bins (read from the ``.jsonl`` files of the cache's data folder).

Fields of the synthetic world's truth (:data:`jaxadapter.backbones.truth.LABELS`): the block face under the
crosshair (9 kinds), whether it is within reach, the nearest log or ore within 12 blocks (none, or which third
of the screen), a wall within 1.5 blocks ahead. They come from a truth cache of the same recordings (its
stored labels; ``--truth``, or one of the ``--cache`` folders), else from replaying each recording's
simulation; real recordings have none.

``--controls``: beside each cache, the same probes on two controls, extracted once into caches of their
own: the same backbone shape with other random weights (``<backbone>-random1``: the kind's own ``init``
with seed 1), and raw pixels downsampled to the feature's width (:mod:`jaxadapter.backbones.pixels`). A field
a backbone carries no better than its controls is not the backbone's doing.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

from .args import HelpFormatter, describe
from .cli import run, start

PITCH_EDGES = (-10.0, 0.0, 10.0, 20.0, 30.0)  # degrees (down is positive): 6 bins
STEPS, LR, L2 = 300, 0.05, 1e-3
RECORDED = {"gui": 2, "hotbar": 9, "pitch": len(PITCH_EDGES) + 1}
TRUTH_FIELDS = {"truth_crosshair": "crosshair", "truth_reach": "reach", "truth_target": "target", "truth_wall": "wall"}


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.probe", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--cache", type=Path, action="append", required=True, help="feature cache folder (repeat)")
    ap.add_argument("--data", type=Path, help="the recordings folder (default: the one the cache's manifest names)")
    ap.add_argument("--truth", type=Path, help="a truth backbone's cache of the same recordings (its stored labels)")
    ap.add_argument("--controls", action="store_true",
                    help="also probe each backbone's controls: other random weights of its shape, and raw pixels")
    ap.add_argument("--json", type=Path, help="write the scores here")
    ap.add_argument("--figure", type=Path, help="draw the balanced accuracies here (a .png)")
    return ap


start(__name__, lambda: parser().parse_args())

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from .backbones import load_backbone, pixels, siglip, vpt  # noqa: E402
from .backbones import truth as truth_bb  # noqa: E402
from .backbones.checkpoints import load_converted, save_converted  # noqa: E402
from .data import contractor, features, sampling, synthetic  # noqa: E402
from .data.extract import extract  # noqa: E402
from .errors import JaxAdapterError  # noqa: E402
from .training.config import DataConfig, TrainConfig  # noqa: E402
from .utils import atomic_write_json  # noqa: E402

# ------------------------------------------------------------------------------------------ labels


def _jsonl_files(ep, data_dir: Path) -> list[Path]:
    """The ``.jsonl`` of each segment of a cached episode, in segment order (its record's sources)."""
    out = []
    for s in ep.record.get("sources", []):
        if s.endswith(".jsonl"):
            p = Path(s)
            out.append(p if p.is_absolute() else data_dir / p)
    return out


def _pitch_lines(files: list[Path]) -> list[np.ndarray] | None:
    out = []
    for f in files:
        try:
            lines = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
        except (OSError, ValueError):
            return None
        if not all(isinstance(x.get("pitch"), (int, float)) for x in lines):
            return None
        out.append(np.array([float(x["pitch"]) for x in lines]))
    return out


def _replayed(ep, data_dir: Path, files: list[Path]) -> dict[str, np.ndarray] | None:
    """The truth labels of a cached episode by replaying its simulation (None: not a synthetic recording)."""
    o = synthetic.origin(data_dir, ep.name)
    if o is None:
        return None
    counts = [sum(1 for _ in open(f, "rb")) for f in files]
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    seg = np.asarray(ep.array("segment")) if ep.array("segment") is not None else np.zeros(ep.length, np.int64)
    frames = o.first_frame + offsets[seg] + np.asarray(ep.array("frame"))
    replay = truth_bb.ReplayStream(o)
    rows = [replay.at(int(f), lambda sim: truth_bb.frame_labels(sim.world, sim.rays)) for f in frames]
    return {k: np.array([r[k] for r in rows]) for k in truth_bb.LABELS}


def _same_rows(a, b) -> bool:
    return all(np.array_equal(np.asarray(a.array(k)), np.asarray(b.array(k))) for k in ("frame", "segment")
               if a.array(k) is not None or b.array(k) is not None)


def episode_labels(ep, data_dir: Path, truth_cache=None) -> dict[str, np.ndarray]:
    """``{field: int [rows]}`` of one cached episode: what it carries of :data:`RECORDED` and of the truth."""
    out = {}
    if ep.array("gui_open") is not None:
        out["gui"] = np.asarray(ep.array("gui_open")).astype(np.int64)
    if ep.array("hotbar") is not None:
        out["hotbar"] = np.asarray(ep.array("hotbar")).astype(np.int64)
    files = _jsonl_files(ep, data_dir)
    pitch = _pitch_lines(files) if files else None
    if pitch is not None and ep.array("frame") is not None:
        seg = np.asarray(ep.array("segment")) if ep.array("segment") is not None else np.zeros(ep.length, np.int64)
        p = np.array([pitch[s][f] for s, f in zip(seg, np.asarray(ep.array("frame")))])
        out["pitch"] = np.digitize(p, PITCH_EDGES).astype(np.int64)
    stored = {k: ep.array(k) for k in truth_bb.LABELS}
    if any(v is None for v in stored.values()) and truth_cache is not None:
        twin = next((e for e in truth_cache.episodes if e.name == ep.name), None)
        if twin is not None and _same_rows(ep, twin):
            stored = {k: twin.array(k) for k in truth_bb.LABELS}
    if any(v is None for v in stored.values()):
        stored = _replayed(ep, data_dir, files) if files else None
    if stored is not None:
        out.update({TRUTH_FIELDS[k]: np.asarray(v).astype(np.int64) for k, v in stored.items()})
    return out


def n_classes(field: str) -> int:
    return RECORDED.get(field) or len(truth_bb.LABELS[next(k for k, v in TRUTH_FIELDS.items() if v == field)])


# --------------------------------------------------------------------------------------------- fit


@functools.partial(jax.jit, static_argnames=("classes", "steps"))
def _fit(x_nd, y_fn, classes: tuple[int, ...], steps: int = STEPS, lr: float = LR, l2: float = L2):
    """One multinomial logistic regression per field, side by side: ``x [N, D]`` (standardised), ``y [F, N]``
    -> ``(w [F, D, K], b [F, K])``, ``K`` the most classes of any field (a field's extra logits masked off)."""
    f, k, d = len(classes), max(classes), x_nd.shape[1]
    valid_fk = jnp.arange(k)[None, :] < jnp.asarray(classes)[:, None]
    params = {"w": jnp.zeros((f, d, k), jnp.float32), "b": jnp.zeros((f, k), jnp.float32)}
    tx = optax.adam(lr)

    def loss(p):
        logits_fnk = jnp.einsum("nd,fdk->fnk", x_nd, p["w"]) + p["b"][:, None, :]
        logits_fnk = jnp.where(valid_fk[:, None, :], logits_fnk, -1e9)
        logp = jax.nn.log_softmax(logits_fnk, axis=-1)
        ce = -jnp.take_along_axis(logp, y_fn[..., None], axis=-1)[..., 0].mean(axis=1)
        return ce.sum() + l2 * jnp.sum(p["w"] ** 2)

    def step(carry, _):
        p, s = carry
        g = jax.grad(loss)(p)
        u, s = tx.update(g, s, p)
        return (optax.apply_updates(p, u), s), None

    (params, _), _ = jax.lax.scan(step, (params, tx.init(params)), None, length=steps)
    return params["w"], params["b"]


@jax.jit
def _predict(x_nd, w_fdk, b_fk, valid_fk):
    logits_fnk = jnp.einsum("nd,fdk->fnk", x_nd, w_fdk) + b_fk[:, None, :]
    return jnp.argmax(jnp.where(valid_fk[:, None, :], logits_fnk, -jnp.inf), axis=-1)


def _scores(pred, y, majority: int) -> dict:
    present = np.unique(y)
    recall = [float((pred[y == c] == c).mean()) for c in present]
    return {"accuracy": float((pred == y).mean()), "balanced": float(np.mean(recall)),
            "majority_accuracy": float((y == majority).mean()), "majority_balanced": 1.0 / len(present),
            "classes_val": int(len(present)), "rows_val": int(len(y))}


def fit_probes(x_train, y_train: dict, x_val, y_val: dict, classes: dict) -> dict:
    """Probe every field of ``y_train`` (``{field: int [N]}``, the rows of ``x_train [N, D]``) and score it on
    ``x_val`` / ``y_val``; returns ``{field: scores}`` (see :func:`_scores`). A field with one class in training
    is scored as its majority."""
    x_train, x_val = np.asarray(x_train, np.float32), np.asarray(x_val, np.float32)
    mean, std = x_train.mean(0), x_train.std(0)
    std = np.where(std > 1e-6, std, 1.0)  # a constant feature stays 0
    xt, xv = (x_train - mean) / std, (x_val - mean) / std
    fields = sorted(y_train)
    ks = tuple(int(classes[f]) for f in fields)
    w, b = _fit(jnp.asarray(xt), jnp.asarray(np.stack([y_train[f] for f in fields]), jnp.int32), ks)
    valid = jnp.arange(max(ks))[None, :] < jnp.asarray(ks)[:, None]
    pred = np.asarray(_predict(jnp.asarray(xv), w, b, valid))
    out = {}
    for i, f in enumerate(fields):
        majority = int(np.bincount(y_train[f], minlength=ks[i]).argmax())
        single = len(np.unique(y_train[f])) < 2
        out[f] = _scores(np.full_like(y_val[f], majority) if single else pred[i], y_val[f], majority)
    return out


def probe_cache(cache, data_dir=None, truth_cache=None, cfg: DataConfig | None = None, seed: int | None = None) -> dict:
    """The probes of one opened cache: ``{"kind", "cache", "fields": {field: scores}, "train_rows"}``."""
    cfg = cfg or DataConfig()
    seed = _DEFAULT_SEED if seed is None else seed
    data_dir = Path(data_dir or cache.manifest.get("data_dir") or ".")
    train_names, val_names = sampling.split_episodes([e.name for e in cache.episodes], cfg.val_fraction, seed)
    parts = {}
    for split, names in (("train", train_names), ("val", val_names)):
        eps = [cache.episode(n) for n in names]
        labels = [episode_labels(e, data_dir, truth_cache) for e in eps]
        parts[split] = (np.concatenate([np.asarray(e.features, np.float32) for e in eps]), labels)
    fields = set.intersection(*(set(lab) for lab in parts["train"][1] + parts["val"][1]))
    y = {s: {f: np.concatenate([lab[f] for lab in parts[s][1]]) for f in fields} for s in parts}
    classes = {f: n_classes(f) for f in fields}
    scores = fit_probes(parts["train"][0], y["train"], parts["val"][0], y["val"], classes) if fields else {}
    return {"kind": cache.kind, "cache": str(cache.dir), "train_rows": int(len(parts["train"][0])),
            "fields": {f: scores[f] for f in _order(scores)}}


_DEFAULT_SEED = next(f.default for f in dataclasses.fields(TrainConfig) if f.name == "seed")  # the training's split


def _order(fields) -> list[str]:
    known = [*RECORDED, *TRUTH_FIELDS.values()]
    return [f for f in known if f in fields] + sorted(f for f in fields if f not in known)


# ---------------------------------------------------------------------------------------- controls


def random_twin(backbone_path, seed: int = 1) -> Path:
    """``<backbone>-random<seed>``: the backbone's configuration with weights from its kind's ``init`` (made once;
    a SigLIP folder's vision tower only: its text tower and tokenizer play no part in the frames' features)."""
    backbone_path = Path(backbone_path)
    out = backbone_path.parent / f"{backbone_path.name}-random{seed}"
    if (out / "config.json").is_file():
        return out
    kind, config, _, _ = load_converted(backbone_path)
    bb = load_backbone(backbone_path)
    inits = {"vpt": vpt.init, "siglip": siglip.init, "siglip2": siglip.init}
    if kind not in inits:
        raise JaxAdapterError(f"{backbone_path}: a {kind} backbone has no random weights to compare with")
    params = inits[kind](jax.random.PRNGKey(seed), bb.config)
    if kind != "vpt":
        config = {k: v for k, v in config.items() if k not in ("text_config", "tokenizer")}
    save_converted(out, kind, config, params, source={"random_init": True, "seed": seed, "control_of": str(backbone_path)})
    return out


def pixels_folder(root: Path, width: int) -> Path:
    """A pixels backbone of ``width`` features (a grid of ``width / 3`` cells, as square as it divides)."""
    cells = width // 3
    if 3 * cells != width:
        raise JaxAdapterError(f"no pixels control of width {width}: not a multiple of 3")
    h = max(d for d in range(1, int(cells ** 0.5) + 1) if cells % d == 0)
    out = Path(root) / f"pixels-{h}x{cells // h}"
    if not (out / "config.json").is_file():
        pixels.save_folder(out, (h, cells // h))
    return out


def _extract_control(folder: Path, like, data_dir: Path) -> Path:
    """The cache of control backbone ``folder`` over ``data_dir``, made as ``like``'s was (extracted where missing)."""
    fields = {f.name for f in dataclasses.fields(contractor.ReaderOptions)}
    options = contractor.ReaderOptions(**{k: v for k, v in like.manifest.get("reader_options", {}).items() if k in fields})
    bb = load_backbone(folder, precision=like.manifest.get("precision", "fp32"))
    where = features.default_cache_dir(data_dir, bb, options=options, dtype=like.dtype, root=Path(like.dir).parent)
    extract(bb, data_dir, where, options=options, dtype=like.dtype, progress=False, log=lambda *a: None)
    return where


def probe_all(cache_dirs, data_dir=None, truth=None, controls: bool = False, log=print) -> list[dict]:
    """:func:`probe_cache` of each cache, each result named (``"name"``: the backbone); with ``controls``, after
    each backbone that has weights its random twin (``"control_of"`` naming it) and at the end raw pixels at each
    feature width (``"control_of": "frames"``)."""
    caches = [features.open_cache(d) for d in cache_dirs]
    truth_cache = features.open_cache(truth) if truth else next((c for c in caches if c.kind == "truth"), None)
    out, widths = [], {}

    def add(cache, **names):
        out.append(dict(probe_cache(cache, data_dir or cache.manifest.get("data_dir"), truth_cache), **names))
        log(line(out[-1]))

    for c in caches:
        add(c, name=_label(c))
        data = Path(data_dir or c.manifest.get("data_dir") or ".")
        widths.setdefault(c.feature_dim, (c, data))
        if controls and c.kind not in ("truth", "pixels"):
            twin = _extract_control(random_twin(c.manifest.get("backbone_path") or ""), c, data)
            add(features.open_cache(twin), name="random weights", control_of=_label(c))
    if controls:
        for width, (c, data) in widths.items():
            folder = pixels_folder(Path(c.manifest.get("backbone_path") or "weights").parent, width)
            add(features.open_cache(_extract_control(folder, c, data)), name="pixels", control_of="frames")
    return out


def _label(cache) -> str:
    return {"siglip": "siglip2"}.get(cache.kind, cache.kind)


def line(result: dict) -> str:
    """``probe vpt: gui 0.95/0.80 (0.91) hotbar ...``: per field accuracy / balanced accuracy (the majority's
    accuracy)."""
    name = result["name"] + (f" ({result['control_of']})" if result.get("control_of") else "")
    cells = [f"{f} {s['accuracy']:.2f}/{s['balanced']:.2f} ({s['majority_accuracy']:.2f})"
             for f, s in result["fields"].items()]
    return f"probe {name}: " + "  ".join(cells)


def figure(results: list[dict], path) -> Path:
    """Balanced accuracy per field (bars per backbone and control), the majority class's as a tick."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fields = _order({f for r in results for f in r["fields"]})
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(fields), 4.2))
    width = 0.8 / max(len(results), 1)
    for i, r in enumerate(results):
        xs = [j + i * width for j, f in enumerate(fields) if f in r["fields"]]
        vals = [r["fields"][f]["balanced"] for f in fields if f in r["fields"]]
        label = r["name"] + (f" ({r['control_of']})" if r.get("control_of") else "")
        ax.bar(xs, vals, width, label=label, hatch="//" if r.get("control_of") else None, alpha=0.9)
    for j, f in enumerate(fields):
        maj = next(r["fields"][f]["majority_balanced"] for r in results if f in r["fields"])
        ax.hlines(maj, j - 0.05, j + 0.85, colors="k", linestyles=":", linewidth=1)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(fields))], fields)
    ax.set_ylabel("balanced accuracy (validation)")
    ax.set_ylim(0, 1.02)
    ax.set_title("linear probes of the frame features (dotted: the majority class)")
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.1), frameon=False)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return run(lambda: _main(args))


def _main(args) -> int:
    results = probe_all(args.cache, args.data, args.truth, args.controls)
    if args.json:
        atomic_write_json(args.json, {"probes": results})
    if args.figure:
        print(f"figure: {figure(results, args.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
