"""VPT's recipe end to end in the synthetic world: label video with an IDM, then train an adapter on the labels.

Baker et al. (2022) train an inverse dynamics model on a little labelled video, label a lot of unlabelled
video with it, and train the policy on those labels. Here, in miniature (:func:`run`):

1. ``N + M`` synthetic episodes are written (:func:`jaxadapter.data.synthetic.write_dataset`); the first ``N``
   keep their actions (``OUT/idm-train``), the other ``M`` are only videos (``OUT/videos``);
2. a tiny IDM (:func:`jaxadapter.training.idm.tiny_config`) is fitted to the ``N`` (``OUT/idm``) and labels
   the ``M`` (:func:`jaxadapter.label.label_folder`, ``OUT/labelled{TAG}``: by default actions drawn from its
   distribution, not its argmax, :attr:`RecipeConfig.labels`); its labels are scored against the true actions,
   per head, overall and on change steps, beside the all-null labelling (:func:`idm_scores`);
3. the transformer adapter is trained twice on the ``M`` episodes' features (the grid of
   :func:`jaxadapter.training.experiment.run_grid`, one backbone, one adapter): once on a folder whose
   training episodes carry the IDM's labels (``OUT/data-idm``) and once on the same episodes with their true
   labels (``OUT/data-truth``). Both folders hold the same episode names, so the by-name split of
   :func:`jaxadapter.data.sampling.split_episodes` puts the same episodes into validation, and those carry
   their *true* labels in both folders (:func:`adapter_folders`): the two runs are scored on the same
   validation windows with the same truth, and differ only in the labels of their training episodes.

4. VPT's own use of the labels (:attr:`RecipeConfig.towers`): the demo's VPT-shaped tower
   (:func:`jaxadapter.backbones.vpt.demo_config`) is pretrained by behaviour cloning
   (:func:`jaxadapter.training.pretrain_vpt.fit`) on the held-out *training* episodes twice, on the IDM's labels
   (``OUT/tower-idm{TAG}``) and on their true actions (``OUT/tower-truth``) (:func:`tower_folders`); the
   transformer adapter is then trained on each tower's frozen features, and on a random tower of the same shape
   (``OUT/tower-random``, the control), all three on ``OUT/data-truth``: the same true labels and validation
   episodes, which no tower saw (:func:`tower_stage`).

``OUT/recipe.json`` holds the IDM's scores, both runs' last-epoch validation metrics, the baselines (class
prior, copy) on the same validation windows, and the IDM-labelled run's val CE relative to the true-labelled
one's (:func:`summarise`), and the towers' (:func:`summarise_towers`); :func:`format_table` prints it.
``benchmarks/idm_recipe.py`` is its command line.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from .actions import CAMERA_NULL_BIN
from .backbones import save_converted, siglip, vpt
from .data import contractor as C
from .data import sampling
from .data.synthetic import write_dataset
from .errors import TrainError
from .label import LABEL_CHOICES, label_folder
from .training import experiment, pretrain_vpt
from .training import idm as T
from .training.adapters import TransformerAdapterConfig
from .training.config import DataConfig, TrainConfig
from .utils import atomic_write_json


@dataclass(frozen=True)
class RecipeConfig:
    """Sizes of one run: ``train`` labelled episodes for the IDM, ``held_out`` unlabelled ones for the adapter
    (``val_fraction`` of them, by name, validate both adapter runs), ``frames`` per episode."""

    train: int = 12
    held_out: int = 12
    frames: int = 400
    idm: T.IDMTrainConfig = T.IDMTrainConfig(window=16, stride=8, batch=4, epochs=8, lr=3e-3, val_fraction=0.0)
    idm_img: int = 32
    adapter_epochs: int = 4
    adapter_window: int = 16
    val_fraction: float = 0.25
    seed: int = 0
    # how the IDM labels (jaxadapter.label.draw_labels): draws from its distribution, each head keeping its random
    # number 4 frames on average (measured at the default size with today's tiny_config: val CE 1.8340 against 1.7659
    # true-labelled, benchmarks/results/xeon-avx512-amx-2vcpu/idm_recipe.txt; with the earlier IDM, /255 input, a
    # 16-channel 3-D conv, temperature 4: hold 1, 4, 8, 32: 2.941, 1.898, 1.989, 2.271, and the argmax, OpenAI's
    # labelling, 12.747: its labels held 3 button classes and no turn)
    labels: str = "sample"
    hold: float = 4.0
    # stage 4: the VPT-shaped tower pretrained on the IDM's labels and on the true ones (the demo's BC settings)
    towers: bool = True
    tower: vpt.VPTConfig = field(default_factory=vpt.demo_config)
    tower_epochs: int = 2
    tower_lanes: int = 4

    def __post_init__(self):
        if self.train < 1 or self.held_out < 2 or self.frames < max(self.idm.window, self.adapter_window) + 1:
            raise TrainError(f"the recipe needs >= 1 IDM episode, >= 2 held-out episodes and more frames per episode "
                             f"than a window; got train={self.train}, held_out={self.held_out}, frames={self.frames}")
        if self.labels not in LABEL_CHOICES or self.hold < 1.0:
            raise TrainError(f"labels must be one of {', '.join(LABEL_CHOICES)} and hold >= 1 frame; got "
                             f"labels={self.labels!r}, hold={self.hold}")

    @property
    def tag(self) -> str:
        """The labelling's part of the folder names: ``""`` for the argmax, ``-sample-holdH-seedS`` for draws, so
        that runs with other labels share one ``OUT`` (its world, IDM and true-labelled run)."""
        return "" if self.labels == "argmax" else f"-sample-hold{self.hold:g}-seed{self.seed}"


def _link(src: Path, dst: Path) -> None:
    """``dst`` -> ``src`` (a rerun keeps a link already there)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not dst.is_symlink():
        os.symlink(src.resolve(), dst)


def split_world(out: Path, cfg: RecipeConfig, progress: bool = True) -> tuple[list, list]:
    """Write the episodes (once; deterministic in the seed) and link the first ``train`` (video + actions) into
    ``OUT/idm-train`` and the videos of the rest into ``OUT/videos``; returns (IDM episodes, held-out episodes)."""
    eps = write_dataset(out / "world", cfg.train + cfg.held_out, cfg.frames, cfg.seed, progress=progress,
                        workers=os.cpu_count() or 1)
    for i, ep in enumerate(eps):
        (mp4, jsonl), = ep.segments
        if i < cfg.train:
            _link(mp4, out / "idm-train" / mp4.name), _link(jsonl, out / "idm-train" / jsonl.name)
        else:
            _link(mp4, out / "videos" / mp4.name)
    return eps[: cfg.train], eps[cfg.train :]


def idm_scores(held: list, labelled: Path) -> dict:
    """Per-head accuracy (:func:`jaxadapter.training.idm.head_accuracy`) of the IDM's labels in ``labelled`` and of
    the all-null labelling against the held-out episodes' true actions (every frame, null ones included)."""
    truth, pred = [], []
    for ep in held:
        (_, jsonl), = ep.segments
        truth.append(C.read_episode_actions(jsonl, T.ALL_FRAMES))
        pred.append(C.read_episode_actions(labelled / jsonl.name, T.ALL_FRAMES))
    b, c = (np.concatenate([t[k] for t in truth]) for k in ("buttons", "camera_bins"))
    guess = {k: np.concatenate([p[k] for p in pred]) for k in ("buttons", "camera_bins")}
    null = {"buttons": np.zeros_like(b), "camera_bins": np.full_like(c, CAMERA_NULL_BIN)}
    return {"idm": T.head_accuracy(guess, b, c), "all_null": T.head_accuracy(null, b, c)}


def adapter_folders(out: Path, held: list, labelled: Path, val_fraction: float, seed: int,
                    tag: str = "") -> tuple[Path, Path, list]:
    """``OUT/data-truth`` (every held-out video with its true actions) and ``OUT/data-idm`` (the same videos; the
    training episodes with the IDM's labels, the validation episodes with their true actions); the validation
    names are those :func:`jaxadapter.data.sampling.split_episodes` gives both folders."""
    names = [ep.name for ep in held]
    _, val = sampling.split_episodes(names, val_fraction, seed)
    idm = f"data-idm{tag}"
    for ep in held:
        (mp4, jsonl), = ep.segments
        for folder in ("data-truth", idm):
            _link(mp4, out / folder / mp4.name)
        _link(jsonl, out / "data-truth" / jsonl.name)
        if ep.name in val:
            _link(jsonl, out / idm / jsonl.name)
        else:
            ours = labelled / jsonl.name
            _link(ours, out / idm / jsonl.name)
            _link(ours.with_suffix(C.LABELS_SUFFIX), out / idm / ours.with_suffix(C.LABELS_SUFFIX).name)
    return out / "data-truth", out / idm, val


def tower_folders(out: Path, held: list, labelled: Path, val: list, tag: str = "") -> tuple[Path, Path]:
    """``OUT/tower-data-truth`` and ``OUT/tower-data-idm{TAG}``: the held-out episodes that are not validation
    ones (no tower sees a frame the adapters are validated on), with their true actions / the IDM's labels."""
    truth, idm = out / "tower-data-truth", out / f"tower-data-idm{tag}"
    for ep in held:
        if ep.name in val:
            continue
        (mp4, jsonl), = ep.segments
        ours = labelled / jsonl.name
        for folder, actions in ((truth, (jsonl,)), (idm, (ours, ours.with_suffix(C.LABELS_SUFFIX)))):
            _link(mp4, folder / mp4.name)
            for a in actions:
                _link(a, folder / a.name)
    return truth, idm


def random_tower(path: Path, cfg: RecipeConfig) -> Path:
    """The towers' control: ``cfg.tower`` at its initialisation (seed ``cfg.seed``), written once to ``path``."""
    if not (path / "config.json").is_file():
        save_converted(path, "vpt", cfg.tower.to_json(), vpt.init(jax.random.PRNGKey(cfg.seed), cfg.tower),
                       source={"random_init": True, "seed": cfg.seed})
    return path


def tower_stage(out: Path, held: list, labelled: Path, val: list, truth_dir: Path, cfg: RecipeConfig, log=print,
                progress: bool = True) -> dict:
    """Stage 4: pretrain the tower on the IDM's labels and on the true ones (each resumed when cut, nothing done
    when finished), then the transformer adapter on each tower's features and on the random control's, all on
    ``truth_dir``; ``{"true_labels" | "idm_labels" | "random": (pretraining record or None, grid summary)}``."""
    data_truth, data_idm = tower_folders(out, held, labelled, val, cfg.tag)
    tc = pretrain_vpt.PretrainConfig(batch=cfg.tower_lanes, epochs=cfg.tower_epochs, seed=cfg.seed)
    result = {}
    for label, data, name in (("true_labels", data_truth, "tower-truth"), ("idm_labels", data_idm,
                                                                           f"tower-idm{cfg.tag}")):
        log(f"recipe: the VPT-shaped tower by behaviour cloning on the {label.replace('_', ' ')} ({out / name})")
        record = pretrain_vpt.fit(data, out / name, cfg.tower, tc, resume=True, progress=progress,
                                  log=lambda *a: None)
        result[label] = (record, train_adapter(truth_dir, out / name, out, name, cfg, log))
    control = random_tower(out / "tower-random", cfg)
    result["random"] = (None, train_adapter(truth_dir, control, out, "tower-random", cfg, log))
    return result


def demo_backbone(path: Path) -> Path:
    """The demo's random SigLIP2-shaped tower (``train.py``'s ``weights/demo-siglip2``: seed 0, Pillow's bilinear
    resize), written once to ``path``."""
    if not (path / "config.json").is_file():
        cfg = siglip.demo_config()
        save_converted(path, "siglip", siglip.demo_folder_config(cfg), siglip.init(jax.random.PRNGKey(0), cfg),
                       source={"random_init": True, "seed": 0})
    return path


def train_adapter(data_dir: Path, backbone: Path, out: Path, name: str, cfg: RecipeConfig, log=print) -> dict:
    """The transformer adapter on ``data_dir``'s features (extracted into ``OUT/cache-NAME``), ``OUT/runs/NAME``;
    returns the grid's summary (the run and the baselines on its validation windows)."""

    def config(adapter: str, feature_dim: int, recorded) -> TrainConfig:
        return TrainConfig(TransformerAdapterConfig(feature_dim=feature_dim, window=cfg.adapter_window),
                           data=DataConfig(val_fraction=cfg.val_fraction),
                           epochs=cfg.adapter_epochs, seed=cfg.seed)

    spec = experiment.GridSpec(data_dir, (backbone,), ("transformer",), out / "runs" / name, out / f"cache-{name}",
                               resume=True)
    return experiment.run_grid(spec, config, log=log)


VAL_KEYS = ("val_ce", "val_mae", "val_acc_buttons", "val_acc_camera", "val_ce_change", "val_acc_buttons_change",
            "val_acc_camera_change")


def summarise(scores: dict, truth: dict, idm: dict, val: list) -> dict:
    """The recipe's result: the IDM's scores, both adapter runs' last epochs and the baselines (on the shared
    validation windows), and how far the IDM-labelled run's val CE is above the true-labelled one's."""
    runs = {label: _last_epoch(summary) for label, summary in (("true_labels", truth), ("idm_labels", idm))}
    base = {k: {m: v.get(m) for m in VAL_KEYS} for k, v in truth["baselines"].items()}
    return {**scores, "adapter": runs, "baselines": base, "val_episodes": sorted(val),
            **_goal(runs["idm_labels"], runs["true_labels"])}


def _goal(ours: dict, truth: dict) -> dict:
    """How far the IDM-labelled run's val CE is above the true-labelled one's, and whether within the 10% goal."""
    gap = ours["val_ce"] / truth["val_ce"] - 1.0
    return {"val_ce_gap": gap, "goal_within_10pct": bool(gap <= 0.10)}


def _last_epoch(summary: dict) -> dict:
    (run,) = summary["runs"]
    return {k: run["epochs"][-1].get(k) for k in ("epoch", "train_loss", *VAL_KEYS)}


def summarise_towers(towers: dict) -> dict:
    """Stage 4's result: each tower's held-out pretraining numbers and its adapter's last epoch, and how far the
    IDM-labelled tower's adapter is above the true-labelled one's in val CE."""
    rows = {}
    for label, (record, summary) in towers.items():
        pre = None if record is None else {k: record["val"].get(k) for k in ("nll_buttons", "nll_camera",
                                                                                 "acc_buttons", "acc_camera")}
        rows[label] = {"pretraining": pre, "adapter": _last_epoch(summary)}
    return {"runs": rows, **_goal(rows["idm_labels"]["adapter"], rows["true_labels"]["adapter"])}


def run(out, cfg: RecipeConfig = RecipeConfig(), backbone=None, log=print, progress: bool = True) -> dict:
    """The whole recipe into ``out`` (each stage resumes what a previous call left); writes
    ``OUT/recipe{TAG}.json`` (:attr:`RecipeConfig.tag`).
    ``progress``: bars on stderr for the world, the IDM's epochs and the labelling (the adapter runs have theirs)."""
    out, t0 = Path(out), time.perf_counter()
    _, held = split_world(out, cfg, progress)
    log(f"recipe: IDM on {cfg.train} labelled episodes, labelling {cfg.held_out} ({cfg.frames} frames each)")
    T.fit(out / "idm-train", out / "idm", T.tiny_config(img=cfg.idm_img, window=cfg.idm.window), cfg.idm,
          resume=True, progress=progress, log=log)
    t_idm = time.perf_counter() - t0
    labelled = out / f"labelled{cfg.tag}"
    label_folder(out / "idm", out / "videos", labelled, precision="fp32", progress=progress, log=log,
                 labels=cfg.labels, seed=cfg.seed, hold=cfg.hold)
    scores = idm_scores(held, labelled)
    truth_dir, idm_dir, val = adapter_folders(out, held, labelled, cfg.val_fraction, cfg.seed, cfg.tag)
    backbone = Path(backbone) if backbone is not None else demo_backbone(out / "backbone")
    truth = train_adapter(truth_dir, backbone, out, "truth", cfg, log)
    idm = train_adapter(idm_dir, backbone, out, f"idm{cfg.tag}", cfg, log)
    t_adapters = time.perf_counter() - t0
    towers = tower_stage(out, held, labelled, val, truth_dir, cfg, log, progress) if cfg.towers else {}
    for summary in (truth, idm, *(s for _, s in towers.values())):
        got = sorted(json.loads((Path(summary["runs"][0]["run_dir"]) / "run.json").read_text())["split"]["val"])
        if got != sorted(val):
            raise TrainError(f"the adapter runs were validated on {got}, not on the shared episodes {sorted(val)}")
    result = summarise(scores, truth, idm, val)
    if towers:
        result["towers"] = summarise_towers(towers)
    total = time.perf_counter() - t0
    result["seconds"] = {"idm_training": round(t_idm, 1), "towers": round(total - t_adapters, 1),
                         "total": round(total, 1)}
    result["config"] = dataclasses.asdict(cfg)
    atomic_write_json(out / f"recipe{cfg.tag}.json", result)
    return result


def _f(x) -> str:
    return "—" if x is None else f"{x:.4f}"


def format_table(result: dict) -> str:
    """The IDM's per-head accuracy beside the all-null labelling, then both adapter runs and the baselines."""
    lines = ["labels of the held-out episodes   buttons   camera  btn chg  cam chg  (per head; chg: change steps)"]
    for name in ("idm", "all_null"):
        a = result[name]
        lines.append(f"{name:<32} {_f(a['buttons']):>8} {_f(a['camera']):>8} {_f(a.get('buttons_change')):>8} "
                     f"{_f(a.get('camera_change')):>8}")
    cols = (("val CE", "val_ce"), ("acc btn", "val_acc_buttons"), ("acc cam", "val_acc_camera"),
            ("CE chg", "val_ce_change"), ("btn chg", "val_acc_buttons_change"), ("cam chg", "val_acc_camera_change"))
    lines += ["", f"{'adapter (same val episodes, true labels)':<42}" + "".join(f"{c:>9}" for c, _ in cols)]
    rows = [(f"transformer on {k.replace('_', ' ')}", v) for k, v in result["adapter"].items()]
    rows += [(f"baseline: {k}", v) for k, v in result["baselines"].items()]
    for label, rec in rows:
        lines.append(f"{label:<42}" + "".join(f"{_f(rec.get(k)):>9}" for _, k in cols))
    lines.append(_gap_line("IDM-labelled", result))
    if "towers" in result:
        t = result["towers"]
        pre = (("NLL btn", "nll_buttons"), ("NLL cam", "nll_camera"))
        lines += ["", f"{'VPT-shaped tower pretrained on, its adapter':<42}"
                  + "".join(f"{c:>9}" for c, _ in pre + cols)]
        for label, rec in t["runs"].items():
            name = "nothing (random tower)" if label == "random" else label.replace("_", " ")
            p = rec["pretraining"] or {}
            lines.append(f"{name:<42}" + "".join(f"{_f(p.get(k)):>9}" for _, k in pre)
                         + "".join(f"{_f(rec['adapter'].get(k)):>9}" for _, k in cols))
        lines.append(_gap_line("The IDM-labelled tower's adapter", t))
    return "\n".join(lines)


def _gap_line(what: str, result: dict) -> str:
    gap = 100 * result["val_ce_gap"]
    return (f"{what} val CE is {abs(gap):.1f}% {'above' if gap >= 0 else 'below'} the true-labelled one's "
            f"(goal: within 10%: {'met' if result['goal_within_10pct'] else 'not met'})")


__all__ = ["RecipeConfig", "split_world", "idm_scores", "adapter_folders", "tower_folders", "random_tower",
           "tower_stage", "demo_backbone", "train_adapter", "summarise", "summarise_towers", "run", "format_table"]
