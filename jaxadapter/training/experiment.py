"""The paper's experiment: a grid of backbones × adapters over one dataset, and its comparison table.

``train.py`` is a thin command line over :func:`run_grid`. For each backbone the features are extracted
into the cache (resuming whatever is already there), then each adapter is trained on them — the
transformer adapter also twice more as ablations, once with the frames withheld (``history-only``) and once
with the action history withheld (``vision-only``), unless ``GridSpec.ablations`` is off; the baselines
(class prior, "repeat the previous action", VPT's own pretrained head where a VPT backbone is in the grid)
are evaluated on the same validation windows, and everything goes to ``runs/NAME/summary.json``. The runs'
checkpoints and figures are written by one background thread (:class:`jaxadapter.utils.Background`) while
the next epochs train.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import shutil
import time
from pathlib import Path

import jaxadapter.distributed as distributed

from ..backbones import load_backbone, resolve_precision
from ..data import features
from ..data.extract import cache_for, extract
from ..errors import TrainError
from ..utils import Background, atomic_write_json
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
    ablations: bool = False  # also train the transformer adapter history-only and vision-only


ABLATED = ("history-only", "vision-only")
COMPARE_EVERY_S = 60.0  # compare.png after a backbone that is not the last, once the grid has run this long


def _ablated(cfg, ablation: str):
    """``cfg`` with one input withheld; without history dropout, which would only blind the history-only
    ablation further (the vision-only one has no history to drop)."""
    return dataclasses.replace(cfg, anti_copy=dataclasses.replace(cfg.anti_copy, ablation=ablation, history_dropout=0.0))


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


def run_grid(spec: GridSpec, train_cfg_for, log=print, on_run=None) -> dict:
    """Extract, train every (backbone, adapter), evaluate baselines; write and return the summary.

    ``train_cfg_for(adapter, feature_dim, recorded) -> TrainConfig``: the run's configuration for the adapter
    kind, with the backbone's feature width (read from its cache here, the one place it is decided);
    ``recorded`` is the configuration of the run being resumed (from its checkpoint), else None.
    ``on_run(record)`` is called with each run's record once its folder is in place (``train.py`` starts
    the run's rollouts there, played while the next run trains).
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
    # checkpoints and figures are written in a thread of their own while the training goes on (a figure is
    # 0.3-0.8 s of Python, a checkpoint 50 ms: 8 figures and 28 checkpoints in the demo); it is drained
    # before a run's folder is renamed and before run_grid returns
    with Background("writer") as writer:
        started = time.perf_counter()
        names_seen: dict[str, int] = {}
        blind_runs: dict[str, dict] = {}  # history-only runs by configuration: the backbone cannot change them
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
            for adapter, ablation in _runs(spec):
                name = f"{label}-{adapter}" + ("" if ablation == "none" else f"-{ablation}")
                names_seen[name] = names_seen.get(name, 0) + 1
                if names_seen[name] > 1:
                    name = f"{name}-{names_seen[name]}"
                ck = spec.run_dir / name / training.CHECKPOINT
                recorded = checkpoint.read_config(ck) if spec.resume and ck.is_file() else None
                cfg = train_cfg_for(adapter, int(cache.feature_dim), recorded)
                cfg = cfg if ablation == "none" else _ablated(cfg, ablation)
                base_cfg = base_cfg or cfg  # the baselines are scored on the first run's split and windows
                blind = json.dumps(cfg.to_dict(), sort_keys=True) if ablation == "history-only" else None
                if blind in blind_runs:  # no frame reaches it: the same windows and configuration give the same run
                    twin = blind_runs[blind]
                    log(f"[{name}] the history-only ablation sees no frame: it is {twin['name']} (same windows and "
                        f"configuration), not trained again")
                    summary["runs"].append({**twin, "backbone": label, "backbone_path": str(bb_path), "name": name,
                                            "same_as": twin["name"]})
                    continue
                what = "" if ablation == "none" else f" ({ablation} ablation)"
                log(f"[{name}] training the {adapter} adapter{what} on {bb_path.name} features")
                stage = staging_dir(spec.run_dir, name, spec.overwrite and write)
                record = training.train(cache, stage, cfg, resume=spec.resume, log=log, writer=writer,
                                        last_curves=False)
                if write:
                    writer.wait()  # nothing is writing into the folder while it moves
                    replace_run(spec.run_dir, name, stage)
                    writer.submit(training.draw_curves, spec.run_dir / name)
                record.update({"backbone": label, "backbone_path": str(bb_path), "adapter": adapter, "name": name,
                               "ablation": ablation, "run_dir": str(spec.run_dir / name)})
                summary["runs"].append(record)
                if blind is not None:
                    blind_runs[blind] = record
                if on_run is not None:
                    on_run(record)
            for key, value in training.baselines(cache, base_cfg).items():
                summary["baselines"].setdefault(key, value)
            if write:
                atomic_write_json(spec.run_dir / "summary.json", summary)
                # the figure costs ~0.8 s: after the last backbone, and after an earlier one only in a long grid
                if not loaded or time.perf_counter() - started >= COMPARE_EVERY_S:
                    writer.submit(plots.comparison, spec.run_dir / "compare.png", copy.deepcopy(summary),
                                   title=f"{spec.run_dir.name}: backbones x adapters")
    if write and spec.overwrite:
        finish_overwrite(spec.run_dir, {r["name"] for r in summary["runs"]} | {"summary.json", "compare.png"})
    return summary


def _runs(spec: GridSpec) -> list[tuple[str, str]]:
    """``(adapter, ablation)`` of every run per backbone: each adapter, then the transformer's ablations (the
    agents first: each one's rollouts play while the runs after it train, an ablation's are not played)."""
    out = [(adapter, "none") for adapter in spec.adapters]
    if spec.ablations and "transformer" in spec.adapters:
        out += [("transformer", a) for a in ABLATED]
    return out


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


COLUMNS = (("val CE", "val_ce"), ("val MAE", "val_mae"), ("acc btn", "val_acc_buttons"), ("acc cam", "val_acc_camera"),
           ("CE chg", "val_ce_change"), ("MAE chg", "val_mae_change"), ("btn chg", "val_acc_buttons_change"),
           ("cam chg", "val_acc_camera_change"))


def format_table(summary: dict) -> str:
    """The seed-style table: per run and epoch, val CE, MAE and accuracies, over all windows and over the
    change steps (``chg``: the target differs from the previous action); then the baselines, the backbone
    deltas and what the transformer adapter gains over its ablations and over copying."""
    head = f"{'run':<34} {'epoch':>5} {'train loss':>10} " + " ".join(f"{c:>8}" for c, _ in COLUMNS)
    lines = [head]
    for run in summary["runs"]:
        for e in run["epochs"]:
            cells = " ".join(f"{_fmt(e.get(k)):>8}" for _, k in COLUMNS)
            lines.append(f"{run['name']:<34} {e['epoch']:>5} {_fmt(e.get('train_loss')):>10} {cells}")
    for name, b in summary["baselines"].items():
        cells = " ".join(f"{_fmt(b.get(k)):>8}" for _, k in COLUMNS)
        lines.append(f"{'baseline: ' + name:<34} {'':>5} {'':>10} {cells}")
    lines.extend(backbone_deltas(summary))
    lines.extend(copy_margins(summary))
    return "\n".join(lines)


def _last_epochs(summary: dict, ablation: str = "none") -> dict:
    """``{adapter: {backbone: last epoch record}}`` of the runs with that ablation."""
    by = {}
    for run in summary["runs"]:
        if run.get("ablation", "none") == ablation and run["epochs"]:
            by.setdefault(run["adapter"], {})[run["backbone"]] = run["epochs"][-1]
    return by


def backbone_deltas(summary: dict) -> list[str]:
    """'SigLIP2 is X% lower in CE and Y% lower in MAE than VPT' per adapter, from the last epochs, over all
    windows and over the change steps."""
    out = []
    for adapter, runs in _last_epochs(summary).items():
        if "siglip2" in runs and "vpt" in runs:
            s, v = runs["siglip2"], runs["vpt"]
            for what, suffix in (("", ""), (" on change steps", "_change")):
                d_ce = _pct_lower(v.get("val_ce" + suffix), s.get("val_ce" + suffix))
                d_mae = _pct_lower(v.get("val_mae" + suffix), s.get("val_mae" + suffix))
                if d_ce is not None and d_mae is not None:
                    out.append(f"{adapter}{what}: SigLIP2 is {_rel(d_ce)} in CE and {_rel(d_mae)} in MAE than VPT")
    return out


def copy_margins(summary: dict) -> list[str]:
    """Per backbone, what the transformer adapter gains over copying the last action (accuracy) and over its
    history-only ablation (CE, change-step accuracy): does it use what it sees?"""
    copy = summary["baselines"].get("copy")
    full, hist = _last_epochs(summary).get("transformer", {}), _last_epochs(summary, "history-only").get("transformer", {})
    out = []
    for backbone, e in full.items():
        parts = []
        if copy:
            parts.append(f"accuracy {_signed(e.get('val_acc_buttons'), copy.get('val_acc_buttons'))} (buttons), "
                         f"{_signed(e.get('val_acc_camera'), copy.get('val_acc_camera'))} (camera) over copy")
        h = hist.get(backbone)
        if h:
            d_ce = _pct_lower(h.get("val_ce"), e.get("val_ce"))
            parts.append(f"CE {_rel(d_ce) if d_ce is not None else '—'} than history-only; change-step accuracy "
                         f"{_fmt(e.get('val_acc_buttons_change'))} / {_fmt(e.get('val_acc_camera_change'))} against "
                         f"history-only's {_fmt(h.get('val_acc_buttons_change'))} / {_fmt(h.get('val_acc_camera_change'))}")
        if parts:
            out.append(f"{backbone}-transformer: " + "; ".join(parts))
    return out


def _pct_lower(ref, x) -> float | None:
    if ref is None or x is None or not ref:
        return None
    return 100.0 * (ref - x) / ref


def _signed(x, ref) -> str:
    return "—" if x is None or ref is None else f"{x - ref:+.4f}"


def _rel(pct: float) -> str:
    return f"{abs(pct):.1f}% {'lower' if pct >= 0 else 'higher'}"
