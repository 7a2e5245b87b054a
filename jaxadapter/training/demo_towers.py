"""The demo's towers that have seen the world, pretrained once as the real ones were, on a world of another seed.

* **VPT**: behaviour cloning of the VPT-shaped policy (:mod:`jaxadapter.training.pretrain_vpt`) on the
  pretraining world's recorded actions (the real VPT: BC on 70k hours of IDM-labelled gameplay).
* **SigLIP2**: SigLIP's sigmoid loss over (frame, caption) pairs, the captions written from the world's truth
  (:mod:`jaxadapter.training.pretrain_siglip`; the real SigLIP2: web images and their captions).

Both start from the demo's random towers' shapes (:func:`jaxadapter.backbones.vpt.demo_config`,
:func:`jaxadapter.backbones.siglip.demo_config`), so the random towers are their controls. The pretraining
world (:attr:`DemoPretraining.seed`) is not the adapters' (``train.py``'s ``DEMO_SEED``): no frame an adapter
is validated on was seen in pretraining. Each tower is a pretraining run of its own in ``weights/`` (resumed
when cut short, skipped when complete), and :func:`pretrain_towers` says in one line per tower what it was
pretrained on and its pretraining numbers. A tower pretrained under other settings (an older version's) is pretrained again.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..backbones import siglip, vpt
from ..data import synthetic
from ..utils import atomic_write_json
from . import pretrain_siglip, pretrain_vpt


@dataclass(frozen=True)
class DemoPretraining:
    """What the demo pretrains on and for how long (sized for the cold demo on 2 CPU cores)."""

    seed: int = 1  # the pretraining world's; the adapters' world is seed 0
    episodes: int = 16
    frames: int = 400
    vpt_epochs: int = 2
    vpt_lanes: int = 4
    siglip_epochs: int = 3
    siglip_stride: int = 4
    siglip_batch: int = 16  # small batches, more steps: at 64 a pair the loss barely leaves its floor in this budget
    siglip_lr: float = 5e-4  # measured on the probes: 2e-3 loses the GUI and the crosshair against the random tower
    vpt_config: vpt.VPTConfig = field(default_factory=vpt.demo_config)  # the random demo tower's shape
    siglip_config: siglip.SiglipVisionConfig = field(default_factory=siglip.demo_config)  # the same, SigLIP's

    def vpt_train(self) -> pretrain_vpt.PretrainConfig:
        return pretrain_vpt.PretrainConfig(batch=self.vpt_lanes, epochs=self.vpt_epochs)

    def siglip_train(self) -> pretrain_siglip.PretrainConfig:
        return pretrain_siglip.PretrainConfig(epochs=self.siglip_epochs, stride=self.siglip_stride,
                                              batch_size=self.siglip_batch, learning_rate=self.siglip_lr)


VPT_NAME, SIGLIP_NAME = "demo-vpt-bc", "demo-siglip2-captions"


def _records(out: Path) -> list[dict]:
    path = out / "train" / "metrics.jsonl"
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _part(plan: DemoPretraining, tower: str) -> dict:
    """What of ``plan`` a tower's pretraining depends on: the world and its own ``tower_*`` settings."""
    d = json.loads(json.dumps(dataclasses.asdict(plan)))
    if plan.siglip_config == siglip.demo_config():  # the demo's own tower: recorded as before the field was added
        del d["siglip_config"]
    return {k: v for k, v in d.items() if not k.startswith(("vpt_", "siglip_")) or k.startswith(tower + "_")}


def _plan_path(out: Path) -> Path:
    return out / "train" / "demo-plan.json"


def _done(out: Path, part: dict) -> bool:
    """``out`` holds the tower of this plan's ``part``, its last epoch finished (the folder is written after it)."""
    records = _records(out)
    epochs = next(v for k, v in part.items() if k.endswith("_epochs"))
    return (out / "config.json").is_file() and _recorded_plan(out) == part and bool(records) \
        and records[-1]["epoch"] >= epochs


def _recorded_plan(out: Path) -> dict | None:
    path = _plan_path(out)
    return json.loads(path.read_text()) if path.is_file() else None


def _claim(out: Path, part: dict, log) -> bool:
    """Record the plan a tower is pretrained with (before it starts: a cut run resumes under the same plan);
    True when ``out`` held the demo's tower of another plan, which is then pretrained again from the start."""
    before = _recorded_plan(out)
    stale = before != part and (before is not None or _records(out) != [])  # a run of unknown settings: again
    if stale:
        log(f"demo: {out} was pretrained with other settings than this version's; pretraining it again")
    (out / "train").mkdir(parents=True, exist_ok=True)
    atomic_write_json(_plan_path(out), part)
    return stale


def _vpt_line(out: Path, plan: DemoPretraining, seconds: float | None) -> str:
    records = _records(out)
    first, last = records[0]["val"], records[-1]["val"]
    took = "" if seconds is None else f", {seconds:.0f} s"
    return (f"demo: {out.name}: VPT-shaped, behaviour cloning on {plan.episodes} x {plan.frames} frames of world "
            f"{plan.seed} (recorded actions), {plan.vpt_epochs} epochs{took}: held-out NLL buttons "
            f"{first['nll_buttons']:.2f} -> {last['nll_buttons']:.2f}, camera {first['nll_camera']:.2f} -> "
            f"{last['nll_camera']:.2f}; accuracy buttons {last['acc_buttons']:.2f}, camera {last['acc_camera']:.2f}")


def _siglip_line(out: Path, plan: DemoPretraining, seconds: float | None) -> str:
    records = _records(out)
    first, last = records[0], records[-1]
    took = "" if seconds is None else f", {seconds:.0f} s"
    n = plan.siglip_stride
    every = "every" if n == 1 else f"every {n}{ {2: 'nd', 3: 'rd'}.get(n % 10 if n % 100 not in (12, 13) else 0, 'th')}"
    return (f"demo: {out.name}: SigLIP2-shaped, sigmoid loss on (frame, caption) pairs of world {plan.seed} "
            f"({every} frame, captions from the world's truth), {plan.siglip_epochs} epochs{took}: "
            f"held-out loss {first['val_loss']:.2f} -> {last['val_loss']:.2f} (floor {last['val_floor']:.2f}); "
            f"text -> frame recall@5 {last['recall@5']:.3f} (chance {last['chance@5']:.3f}) over unseen captions too")


def pretrain_towers(data_dir: Path, weights_dir: Path, plan: DemoPretraining = DemoPretraining(), progress: bool = True,
                    log=print) -> tuple[Path, Path]:
    """Write the pretraining world into ``data_dir`` and pretrain both towers into ``weights_dir`` (each once:
    a finished run is reused, a cut one resumed); ``(vpt folder, siglip folder)``."""
    synthetic.write_dataset(data_dir, plan.episodes, plan.frames, plan.seed, progress=progress,
                            workers=os.cpu_count() or 1)
    quiet = lambda *a, **k: None  # noqa: E731  (the pretraining's own epoch lines: the one line below says it)
    vpt_out, siglip_out = weights_dir / VPT_NAME, weights_dir / SIGLIP_NAME
    towers = (
        ("vpt", vpt_out, _vpt_line,
         lambda **kw: pretrain_vpt.fit(data_dir, vpt_out, plan.vpt_config, plan.vpt_train(), **kw)),
        ("siglip", siglip_out, _siglip_line,
         lambda **kw: pretrain_siglip.pretrain(data_dir, siglip_out, plan.siglip_train(),
                                               vision_config=plan.siglip_config, **kw)),
    )
    for tower, out, line, fit in towers:
        took = None
        if not _done(out, _part(plan, tower)):
            t = time.perf_counter()
            stale = _claim(out, _part(plan, tower), log)
            fit(resume=not stale, overwrite=stale, progress=progress, log=quiet)
            took = time.perf_counter() - t
        log(line(out, plan, took))
    return vpt_out, siglip_out


__all__ = ["DemoPretraining", "VPT_NAME", "SIGLIP_NAME", "pretrain_towers"]
