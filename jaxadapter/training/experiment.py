"""The paper's experiment: a grid of backbones × adapters over one dataset, and its comparison table.

``train.py`` is a thin command line over :func:`run_grid`. For each backbone the features are extracted
into the cache (resuming whatever is already there), then each adapter is trained on them; the
baselines (class prior; VPT's own pretrained head where a VPT backbone is in the grid) are evaluated on
the same validation windows, and everything goes to ``runs/NAME/summary.json``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from ..backbones import load_backbone
from ..data import features
from ..data.extract import extract
from ..utils import atomic_write_json
from . import loop as training
from . import plots


@dataclasses.dataclass(frozen=True)
class GridSpec:
    data_dir: Path
    backbones: tuple[Path, ...]
    adapters: tuple[str, ...]
    run_dir: Path
    cache_dir: Path | None = None  # one backbone's cache; None: features.default_cache_dir per backbone
    dtype: str = "float16"
    resume: bool = False
    options: object = None  # contractor.ReaderOptions; None: VPT's defaults
    precision: str = "fp32"  # the backbones' compute precision for extraction ("fp32" or "bf16")


def backbone_label(cache) -> str:
    """'vpt' / 'siglip2' style names for the table; SigLIP FixRes SigLIP2 checkpoints are 'siglip' kind."""
    return {"siglip": "siglip2", "siglip2": "siglip2"}.get(cache.kind, cache.kind)


def run_grid(spec: GridSpec, train_cfg_for, log=print) -> dict:
    """Extract, train every (backbone, adapter), evaluate baselines; write and return the summary.

    ``train_cfg_for(adapter) -> training.TrainConfig``. Runs land in ``run_dir/<backbone>-<adapter>/``.
    """
    summary = {"runs": [], "baselines": {}}
    spec.run_dir.mkdir(parents=True, exist_ok=True)
    names_seen: dict[str, int] = {}
    for bb_path in spec.backbones:
        backbone = load_backbone(bb_path, precision=spec.precision)
        cache_dir = spec.cache_dir or features.default_cache_dir(
            spec.data_dir, backbone, options=spec.options, dtype=spec.dtype
        )
        log(f"[{Path(bb_path).name}] {backbone.kind} backbone, {backbone.num_params:,} parameters, "
            f"features {backbone.feature_dim}-d; cache {cache_dir}")
        extract(backbone, spec.data_dir, cache_dir, options=spec.options, dtype=spec.dtype, log=log)
        cache = features.open_cache(cache_dir)
        label = backbone_label(cache)
        for adapter in spec.adapters:
            cfg = train_cfg_for(adapter)
            name = f"{label}-{adapter}"
            names_seen[name] = names_seen.get(name, 0) + 1
            if names_seen[name] > 1:
                name = f"{name}-{names_seen[name]}"
            log(f"[{name}] training the {adapter} adapter on {Path(bb_path).name} features")
            record = training.train(cache, spec.run_dir / name, cfg, resume=spec.resume, log=log)
            record.update({"backbone": label, "backbone_path": str(bb_path), "adapter": adapter, "name": name})
            summary["runs"].append(record)
        for key, value in training.baselines(cache, train_cfg_for(spec.adapters[0])).items():
            summary["baselines"].setdefault(key, value)
        atomic_write_json(spec.run_dir / "summary.json", summary)
        plots.comparison(spec.run_dir / "compare.png", summary, title=f"{spec.run_dir.name}: backbones x adapters")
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
