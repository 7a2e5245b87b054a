"""The paper's experiment: a grid of backbones × adapters over one dataset, and its comparison table.

``train.py`` is a thin command line over :func:`run_grid`. For each backbone the features are extracted
into the cache (resuming whatever is already there), then each adapter is trained on them; the
baselines (class prior; VPT's own pretrained head where a VPT backbone is in the grid) are evaluated on
the same validation windows, and everything goes to ``runs/NAME/summary.json``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from pathlib import Path

import jaxadapter.distributed as distributed

from ..backbones import load_backbone, resolve_precision
from ..data import features
from ..data.extract import cache_for, extract
from ..errors import TrainError
from ..utils import atomic_write_json
from . import checkpoint, plots
from . import loop as training
from .loop import backbone_label


@dataclasses.dataclass(frozen=True)
class GridSpec:
    data_dir: Path
    backbones: tuple[Path, ...]
    adapters: tuple[str, ...]
    run_dir: Path
    cache_dir: Path | None = None  # one backbone's cache; None: features.default_cache_dir per backbone
    dtype: str = "float16"
    resume: bool = False  # continue the runs of an existing run_dir from their checkpoints
    overwrite: bool = False  # train the runs of an existing run_dir again, each replaced once complete
    options: object = None  # contractor.ReaderOptions; None: VPT's defaults
    precision: str = "fp32"  # the backbones' compute precision for extraction: "fp32", "bf16" or "auto" (the
    # machine's, or that of a cache already made: data.extract.cache_for)


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` holds what :func:`run_grid` or :func:`training.train` writes (and nothing says otherwise)."""
    path = Path(path)
    if (path / "summary.json").is_file() or (path / training.RUN_JSON).is_file():
        return True
    return any((c / training.RUN_JSON).is_file() or (c / training.METRICS).is_file() for c in path.iterdir() if c.is_dir())


OVERWRITE = ".overwrite"  # run_dir/.overwrite/<run>: a run trained again for --overwrite, until it is complete


def claim_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to mix a new grid into an existing run folder unless asked to resume it or to replace it.

    With ``overwrite`` the old folder must be a run folder (a mistyped ``--runs`` or ``--name`` must not
    delete someone's data); its runs are replaced one by one as their new trainings complete
    (:func:`replace_run`), and what the new grid did not write is removed at its end (:func:`finish_overwrite`).
    Nothing is created or removed here.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists() or resume:
        return
    if not run_dir.is_dir():
        raise TrainError(f"{run_dir}: exists and is not a folder; give another --name or --runs")
    if not any(run_dir.iterdir()):
        return
    if not overwrite:
        raise TrainError(f"{run_dir}: a run of this name exists already; continue it with --resume, or start it "
                         f"again with --overwrite (or give another --name)")
    if not is_run_folder(run_dir):
        raise TrainError(f"{run_dir}: is not a training run folder (no summary.json or run.json in it); "
                         f"not removing it for --overwrite: give another --name or --runs")


def staging_dir(run_dir: Path, name: str, overwrite: bool) -> Path:
    """Where run ``name`` trains: in place, or for ``overwrite`` under ``run_dir/.overwrite/`` (made afresh)."""
    if not overwrite:
        return run_dir / name
    stage = run_dir / OVERWRITE / name
    if stage.exists():
        shutil.rmtree(stage)  # an earlier overwrite, interrupted: started again
    return stage


def replace_run(run_dir: Path, name: str, stage: Path) -> None:
    """Put the complete run at ``stage`` in place of ``run_dir/name`` (a rename; the old one is removed after)."""
    target = run_dir / name
    if stage == target:
        return
    old = run_dir / OVERWRITE / f"{name}.old"
    if old.exists():
        shutil.rmtree(old)
    if target.exists():
        os.replace(target, old)
    os.replace(stage, target)
    shutil.rmtree(old, ignore_errors=True)


def finish_overwrite(run_dir: Path, kept: set[str]) -> None:
    """The whole grid was trained again: remove what is left of the old one (runs not in the new grid, files)."""
    for p in run_dir.iterdir():
        if p.name not in kept:
            shutil.rmtree(p) if p.is_dir() else p.unlink()


def run_grid(spec: GridSpec, train_cfg_for, log=print) -> dict:
    """Extract, train every (backbone, adapter), evaluate baselines; write and return the summary.

    ``train_cfg_for(adapter, feature_dim, recorded) -> TrainConfig``: the run's configuration for the adapter
    kind, with the backbone's feature width (read from its cache here, the one place it is decided);
    ``recorded`` is the configuration of the run being resumed (from its checkpoint), else None.
    Runs land in ``run_dir/<backbone>-<adapter>/``. Every backbone is loaded and every configuration made
    before anything is written, so a wrong path leaves no run folder behind; an existing run folder is
    refused unless ``spec.resume`` or ``spec.overwrite`` (:func:`claim_run_dir`).
    """
    precision, why = resolve_precision(spec.precision)
    log(f"precision: {precision} ({why})")
    loaded = [(Path(p), load_backbone(p, precision=precision)) for p in spec.backbones]
    for _, backbone in loaded:  # a configuration that cannot be made fails before an old run is replaced
        for adapter in spec.adapters:
            train_cfg_for(adapter, int(backbone.feature_dim), None)
    write = distributed.is_main()  # with several processes, process 0 alone writes the run folder
    if write:
        claim_run_dir(spec.run_dir, spec.resume, spec.overwrite)
    summary = {"runs": [], "baselines": {}}
    names_seen: dict[str, int] = {}
    while loaded:
        bb_path, backbone = loaded.pop(0)  # dropped after its extraction: one backbone in memory at a time
        backbone, cache_dir, why = cache_for(backbone, spec.data_dir, spec.cache_dir, spec.options, spec.dtype,
                                             auto=spec.precision == "auto")
        log(f"[{bb_path.name}] {backbone.kind} backbone, {backbone.num_params:,} parameters, "
            f"features {backbone.feature_dim}-d, {backbone.precision}{f' ({why})' if why else ''}; cache {cache_dir}")
        extract(backbone, spec.data_dir, cache_dir, options=spec.options, dtype=spec.dtype, log=log)
        del backbone
        cache = features.open_cache(cache_dir)
        label = backbone_label(cache.kind)
        base_cfg = None
        for adapter in spec.adapters:
            name = f"{label}-{adapter}"
            names_seen[name] = names_seen.get(name, 0) + 1
            if names_seen[name] > 1:
                name = f"{name}-{names_seen[name]}"
            ck = spec.run_dir / name / training.CHECKPOINT
            recorded = checkpoint.read_config(ck) if spec.resume and ck.is_file() else None
            cfg = train_cfg_for(adapter, int(cache.feature_dim), recorded)
            base_cfg = base_cfg or cfg  # the baselines are scored on the first run's split and windows
            log(f"[{name}] training the {adapter} adapter on {bb_path.name} features")
            stage = staging_dir(spec.run_dir, name, spec.overwrite and write)
            record = training.train(cache, stage, cfg, resume=spec.resume, log=log)
            if write:
                replace_run(spec.run_dir, name, stage)
            record.update(run_dir=str(spec.run_dir / name))
            record.update({"backbone": label, "backbone_path": str(bb_path), "adapter": adapter, "name": name})
            summary["runs"].append(record)
        for key, value in training.baselines(cache, base_cfg).items():
            summary["baselines"].setdefault(key, value)
        if write:
            atomic_write_json(spec.run_dir / "summary.json", summary)
            plots.comparison(spec.run_dir / "compare.png", summary, title=f"{spec.run_dir.name}: backbones x adapters")
    if write and spec.overwrite:
        finish_overwrite(spec.run_dir, {r["name"] for r in summary["runs"]} | {"summary.json", "compare.png"})
    return summary


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def format_table(summary: dict) -> str:
    """The seed-style table: per run and epoch, val CE and val MAE; then baselines and backbone deltas."""
    lines = [f"{'run':<24} {'epoch':>5} {'train loss':>10} {'val CE':>8} {'val MAE':>8} {'acc btn':>8} {'acc cam':>8}"]
    for run in summary["runs"]:
        for e in run["epochs"]:
            lines.append(
                f"{run['name']:<24} {e['epoch']:>5} {_fmt(e.get('train_loss')):>10} {_fmt(e['val_ce']):>8} "
                f"{_fmt(e['val_mae']):>8} {_fmt(e.get('val_acc_buttons')):>8} {_fmt(e.get('val_acc_camera')):>8}"
            )
    for name, b in summary["baselines"].items():
        lines.append(f"{'baseline: ' + name:<24} {'':>5} {'':>10} {_fmt(b['val_ce']):>8} {_fmt(b['val_mae']):>8}")
    lines.extend(backbone_deltas(summary))
    return "\n".join(lines)


def backbone_deltas(summary: dict) -> list[str]:
    """'SigLIP2 is X% lower in CE and Y% lower in MAE than VPT' per adapter, from the last epochs."""
    by = {}
    for run in summary["runs"]:
        by.setdefault(run["adapter"], {})[run["backbone"]] = run["epochs"][-1]
    out = []
    for adapter, runs in by.items():
        if "siglip2" in runs and "vpt" in runs:
            s, v = runs["siglip2"], runs["vpt"]
            d_ce = 100.0 * (v["val_ce"] - s["val_ce"]) / v["val_ce"]
            d_mae = 100.0 * (v["val_mae"] - s["val_mae"]) / v["val_mae"]
            out.append(f"{adapter}: SigLIP2 is {_rel(d_ce)} in CE and {_rel(d_mae)} in MAE than VPT")
    return out


def _rel(pct: float) -> str:
    return f"{abs(pct):.1f}% {'lower' if pct >= 0 else 'higher'}"
