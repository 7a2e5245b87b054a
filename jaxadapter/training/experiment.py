"""The paper's experiment: a grid of backbones × adapters over one dataset, and its comparison table.

``train.py`` is a thin command line over :func:`run_grid`. For each backbone the features are extracted
into the cache (resuming whatever is already there), then each adapter is trained on them — the
transformer adapter also twice more as ablations, once with the frames withheld (``history-only``) and once
with the action history withheld (``vision-only``), unless ``GridSpec.ablations`` is off; the baselines
(class prior, "repeat the previous action", VPT's own pretrained head where a VPT backbone is in the grid)
are evaluated on the same validation windows, and everything goes to ``runs/NAME/summary.json``, with the
backbones' comparison and its bootstrap interval over the validation windows (:func:`compare_backbones`). The runs'
checkpoints and figures are written by one background thread (:class:`jaxadapter.utils.Background`) while
the next epochs train.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import fcntl
import json
import math
import os
import shutil
import socket
import time
from pathlib import Path

import jaxadapter.distributed as distributed

from ..backbones import load_backbone, resolve_precision
from ..data import features
from ..data.extract import cache_for, extract
from ..errors import TrainError
from ..utils import Background, atomic_write_json
from . import bootstrap, checkpoint, keyframes, oracle, plots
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
    transformer_only: tuple[str, ...] = ()  # backbone labels given the transformer adapter alone, no FiLM and no
    # ablation (the demo's truth backbone: its point is one number, and history-only is the same on every backbone)


ABLATED = ("history-only", "vision-only")
COMPARE_EVERY_S = 60.0  # compare.png after a backbone that is not the last, once the grid has run this long


def _ablated(cfg, ablation: str):
    """``cfg`` with one input withheld; without history dropout, which would only blind the history-only
    ablation further (the vision-only one has no history to drop); the history-only one without keyframe
    weighting, whose keyframes it marks (:mod:`jaxadapter.training.keyframes`)."""
    extra = {"keyframe_weight": 1.0} if ablation == "history-only" else {}
    return dataclasses.replace(cfg, anti_copy=dataclasses.replace(cfg.anti_copy, ablation=ablation, history_dropout=0.0,
                                                                  **extra))


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` holds what :func:`run_grid` or :func:`training.train` writes (and nothing says otherwise)."""
    path = Path(path)
    if (path / "summary.json").is_file() or (path / training.RUN_JSON).is_file():
        return True
    return any((c / training.RUN_JSON).is_file() or (c / training.METRICS).is_file() for c in path.iterdir() if c.is_dir())


OVERWRITE = ".overwrite"  # run_dir/.overwrite/<run>: a run trained again for --overwrite, until it is complete
REPLACED = "replaced.json"  # run_dir/.overwrite/replaced.json: the runs this unfinished --overwrite has replaced
LOCK = ".lock"  # run_dir/.lock: held by the one train.py that writes the run folder
# What a training writes in a run folder, and a grid in its folder: all that --overwrite replaces or removes.
# Anything else there (predictions/, rollouts-4x600/, a user's notes) is kept.
RUN_OWNED = (training.RUN_JSON, training.CHECKPOINT, training.METRICS, training.CURVES, training.VAL_WINDOWS)
GRID_OWNED = ("summary.json", "compare.png", "probes.png")  # probes.png: the demo's (train.py)


def _owned(name: str, owned) -> bool:
    """One of ``owned``, or the temporary file of an atomic write of one (``.NAME.XXXX.tmp``)."""
    return name in owned or any(name.startswith(f".{o}.") and name.endswith(".tmp") for o in owned)


def remove_owned(folder: Path, owned=RUN_OWNED) -> list[str]:
    """Remove what a training wrote in ``folder`` (``owned``), and the folder once empty; returns the sorted names
    of what is left there (a folder's with a ``/``): nothing a user or another command put there is removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    for p in folder.iterdir():
        if _owned(p.name, owned):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    left = sorted(p.name + ("/" if p.is_dir() else "") for p in folder.iterdir())
    if not left:
        folder.rmdir()
    return left


class RunDirBusy(TrainError):
    """Another process holds the run folder's lock."""


@contextlib.contextmanager
def locked_run_dir(run_dir: Path):
    """Hold ``run_dir/.lock`` (``fcntl.flock``, as the feature cache does) while a grid writes the folder; a second
    ``train.py`` on the same folder, whatever its flags, is refused with :class:`RunDirBusy` instead of writing
    beside the first. A folder this made and nothing else filled is removed again on the way out."""
    run_dir = Path(run_dir)
    made = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = run_dir / LOCK
    with open(lock, "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise RunDirBusy(f"{run_dir}: in use by another train.py ({who}); wait for it to end, or give another "
                             f"--name or --runs") from None
        try:
            f.seek(0)
            f.truncate()
            f.write(f"process {os.getpid()} on {socket.gethostname()}\n")
            f.flush()
            yield
        finally:
            if made and [p.name for p in run_dir.iterdir()] == [LOCK]:
                lock.unlink()
                run_dir.rmdir()
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def claim_run_dir(run_dir: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to mix a new grid into an existing run folder unless asked to resume it or to replace it.

    With ``overwrite`` the old folder must be a run folder (a mistyped ``--runs`` or ``--name`` must not
    touch someone's data); its runs are replaced one by one as their new trainings complete
    (:func:`replace_run`), and what the old grid wrote that the new one did not is removed at its end
    (:func:`finish_overwrite`); what the grids did not write is kept. Nothing is created or removed here.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists() or resume:
        return
    if not run_dir.is_dir():
        raise TrainError(f"{run_dir}: exists and is not a folder; give another --name or --runs")
    if not [p for p in run_dir.iterdir() if p.name != LOCK]:
        return
    if not overwrite:
        raise TrainError(f"{run_dir}: a run of this name exists already; continue it with --resume, or start it "
                         f"again with --overwrite (or give another --name)")
    if not is_run_folder(run_dir):
        raise TrainError(f"{run_dir}: is not a training run folder (no summary.json or run.json in it); "
                         f"not touching it for --overwrite: give another --name or --runs")


def staging_dir(run_dir: Path, name: str, overwrite: bool) -> Path:
    """Where run ``name`` trains: in place, or for ``overwrite`` under ``run_dir/.overwrite/`` (started afresh:
    an earlier overwrite's training files there are removed; anything else is kept, and moves in with the run)."""
    if not overwrite:
        return run_dir / name
    stage = run_dir / OVERWRITE / name
    remove_owned(stage)
    return stage


def _same_run(folder: Path, cfg, cache) -> bool:
    """Whether ``folder`` holds a run of configuration ``cfg`` on ``cache``'s backbone and episodes, with a
    checkpoint to resume from (what an interrupted --overwrite left, to be taken up, not trained again)."""
    ck, info = folder / training.CHECKPOINT, folder / training.RUN_JSON
    if not (ck.is_file() and info.is_file()):
        return False
    try:
        run = json.loads(info.read_text())
        same_cfg = checkpoint.read_config(ck).to_dict() == cfg.to_dict()
    except (TrainError, OSError, ValueError):  # unreadable: trained again
        return False
    split = run.get("split") or {}
    names = sorted([*split.get("train", []), *split.get("val", [])])
    return (same_cfg and str((run.get("backbone") or {}).get("identity")) == str(getattr(cache, "identity", None))
            and names == sorted(e.name for e in cache.episodes))


def overwrite_place(run_dir: Path, name: str, cfg, cache, replaced: set[str], write: bool = True) -> tuple[Path, bool]:
    """Where an ``--overwrite`` trains run ``name``, and whether it resumes there. An earlier try of the same
    overwrite, interrupted, is taken up: a run it already replaced stays in place, not trained again; one it
    had staged (complete or half trained) resumes from its checkpoint; both only for the same configuration on
    the same backbone and episodes. Anything else trains afresh in ``run_dir/.overwrite/name``."""
    target, stage = run_dir / name, run_dir / OVERWRITE / name
    if name in replaced and _same_run(target, cfg, cache):
        return target, True
    if _same_run(stage, cfg, cache):
        return stage, True
    return staging_dir(run_dir, name, write), False


def read_replaced(run_dir: Path) -> set[str]:
    """The runs an earlier, unfinished ``--overwrite`` of ``run_dir`` replaced (``.overwrite/replaced.json``)."""
    try:
        return set(json.loads((run_dir / OVERWRITE / REPLACED).read_text()).get("runs", []))
    except (OSError, ValueError, AttributeError):
        return set()


def replace_run(run_dir: Path, name: str, stage: Path, log=print) -> list[str]:
    """Put the complete run at ``stage`` in place of ``run_dir/name``; returns what was kept of the old folder.

    The old folder's training files (:data:`RUN_OWNED`) are replaced; everything else in it (predictions,
    rollouts, a user's files) is moved into the new one first, and the log line names it. Each move is a
    rename: interrupted, nothing is lost (what had moved waits in the stage, and moves in with it next time).
    """
    target = run_dir / name
    if stage == target:
        return []
    old = run_dir / OVERWRITE / f"{name}.old"
    stage.mkdir(parents=True, exist_ok=True)
    for src in (old, target):  # ``old``: left by a replacement interrupted between its renames
        if src.is_dir():
            for p in sorted(src.iterdir()):
                if not _owned(p.name, RUN_OWNED) and not (stage / p.name).exists():
                    os.replace(p, stage / p.name)
    if remove_owned(old):  # a name in both (made since): kept where it is, the old folder under another name
        old = old.with_name(f"{name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
    existed = target.exists()
    if existed:
        os.replace(target, old)
    os.replace(stage, target)
    left = remove_owned(old)
    kept = sorted(p.name + ("/" if p.is_dir() else "") for p in target.iterdir() if not _owned(p.name, RUN_OWNED))
    if existed:
        log(f"[{name}] replaced {target}'s {', '.join(RUN_OWNED)} with the new training's"
            + (f"; kept there: {', '.join(kept)} (made before, with the replaced adapter)" if kept else ""))
    if left:
        log(f"[{name}] kept in {old}: {', '.join(left)} (the new run folder has its own of that name)")
    return kept


def finish_overwrite(run_dir: Path, kept: set[str], log=print) -> None:
    """The whole grid was trained again: remove what is left of the old one (the runs the new grid has not, the
    staging folder). Only what a grid wrote is removed (:func:`remove_owned`); the rest is kept and named."""
    for p in sorted(run_dir.iterdir()):
        if p.name in kept or p.name == LOCK:
            continue
        if p.name == OVERWRITE:
            (p / REPLACED).unlink(missing_ok=True)
            left = [f"{q.name}/{n}" for q in sorted(p.iterdir()) if q.is_dir() for n in remove_owned(q)]
            if not any(p.iterdir()):
                p.rmdir()
            elif left:
                log(f"kept in {p}: {', '.join(left)}")
        elif p.is_dir() and any((p / n).exists() for n in RUN_OWNED):  # a run of the old grid only
            left = remove_owned(p)
            log(f"removed {p}, a run of the old grid that the new one does not have"
                + (f" (its training files; kept there: {', '.join(left)})" if left else ""))
        elif not _owned(p.name, GRID_OWNED):
            log(f"kept {p} (not written by train.py)")


def run_grid(spec: GridSpec, train_cfg_for, log=print, on_run=None) -> dict:
    """Extract, train every (backbone, adapter), evaluate baselines; write and return the summary.

    ``train_cfg_for(adapter, feature_dim, recorded) -> TrainConfig``: the run's configuration for the adapter
    kind, with the backbone's feature width (read from its cache here, the one place it is decided);
    ``recorded`` is the configuration of the run being resumed (from its checkpoint), else None.
    ``on_run(record)`` is called with each run's record once its folder is in place (``train.py`` starts
    the run's rollouts there, played while the next run trains).
    Runs land in ``run_dir/<backbone>-<adapter>/``. Every backbone is loaded and every configuration made
    before anything is written, so a wrong path leaves no run folder behind; an existing run folder is
    refused unless ``spec.resume`` or ``spec.overwrite`` (:func:`claim_run_dir`), and one another process is
    writing is refused whatever the flags (:func:`locked_run_dir`). An ``--overwrite`` run again after an
    interruption takes up where it stopped (:func:`overwrite_place`). The summary's ``left_out`` lists the
    episodes extraction could not read (each message names the file and why), left out of every run.
    """
    precision, why = resolve_precision(spec.precision)
    log(f"precision: {precision} ({why})")
    loaded = [(Path(p), load_backbone(p, precision=precision)) for p in spec.backbones]
    for _, backbone in loaded:  # a configuration that cannot be made fails before an old run is replaced
        for adapter in spec.adapters:
            train_cfg_for(adapter, int(backbone.feature_dim), None)
    write = distributed.is_main()  # with several processes, process 0 alone writes the run folder
    with locked_run_dir(spec.run_dir) if write else contextlib.nullcontext():
        if write:  # under the lock: another train.py may have written the folder since this one was started
            claim_run_dir(spec.run_dir, spec.resume, spec.overwrite)
        return _train_grid(spec, loaded, train_cfg_for, write, log, on_run)


def _train_grid(spec: GridSpec, loaded: list, train_cfg_for, write: bool, log, on_run) -> dict:
    """:func:`run_grid`'s work once the run folder is claimed: ``loaded``, the ``(path, backbone)`` pairs."""
    summary = {"runs": [], "baselines": {}, "left_out": []}
    replaced = read_replaced(spec.run_dir) if spec.overwrite else set()  # by an earlier try, interrupted
    # checkpoints and figures are written in a thread of their own while the training goes on (a figure is
    # 0.3-0.8 s of Python, a checkpoint 50 ms: 8 figures and 28 checkpoints in the demo); it is drained
    # before a run's folder is renamed and before run_grid returns
    with Background("writer") as writer:
        started = time.perf_counter()
        names_seen: dict[str, int] = {}
        blind_runs: dict[str, dict] = {}  # history-only runs by configuration: the backbone cannot change them
        while loaded:
            bb_path, backbone = loaded.pop(0)  # dropped after its extraction: one backbone in memory at a time
            cache_dir = _extract(spec, bb_path, backbone, summary, log)
            del backbone
            cache = features.open_cache(cache_dir)
            label = backbone_label(cache.kind)
            summary.setdefault("caches", {})[label] = str(cache_dir)  # for what reads the features after (probes)
            base_cfg = None
            weigh_keyframes = any(train_cfg_for(a, int(cache.feature_dim), None).anti_copy.keyframe_weight != 1
                                  for a in spec.adapters)
            history_dir = None  # the history-only run of this backbone, once trained: it marks the keyframes
            for adapter, ablation in _runs(spec, weigh_keyframes, label):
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
                    history_dir = twin["run_dir"]
                    continue
                marks = None
                if cfg.anti_copy.keyframe_weight != 1:
                    if history_dir is None:
                        raise TrainError(f"[{name}] keyframe weighting needs the history-only run, trained first")
                    marks = keyframes.keyframes_for(history_dir, cache, cfg)
                what = "" if ablation == "none" else f" ({ablation} ablation)"
                stage, resume = _stage(spec, name, cfg, cache, replaced, write, log)
                log(f"[{name}] training the {adapter} adapter{what} on {bb_path.name} features")
                record = training.train(cache, stage, cfg, resume=resume, log=log, writer=writer,
                                        last_curves=False, backbone_path=bb_path, placed_at=spec.run_dir / name,
                                        keyframes=marks)
                if write:
                    writer.wait()  # nothing is writing into the folder while it moves
                    replace_run(spec.run_dir, name, stage, log=log)
                    if spec.overwrite and name not in replaced:
                        replaced.add(name)
                        atomic_write_json(spec.run_dir / OVERWRITE / REPLACED, {"runs": sorted(replaced)})
                    writer.submit(training.draw_curves, spec.run_dir / name)
                record.update({"backbone": label, "backbone_path": str(bb_path), "adapter": adapter, "name": name,
                               "ablation": ablation, "run_dir": str(spec.run_dir / name)})
                summary["runs"].append(record)
                if blind is not None:
                    blind_runs[blind] = record
                if ablation == "history-only":
                    history_dir = record["run_dir"]
                if on_run is not None:
                    on_run(record)
            _score_baselines(spec, summary, cache, base_cfg, log)
            summary["backbone_deltas"] = compare_backbones(summary)
            if write:
                atomic_write_json(spec.run_dir / "summary.json", summary)
                # the figure costs ~0.8 s: after the last backbone, and after an earlier one only in a long grid
                if not loaded or time.perf_counter() - started >= COMPARE_EVERY_S:
                    writer.submit(plots.comparison, spec.run_dir / "compare.png", copy.deepcopy(summary),
                                   title=f"{spec.run_dir.name}: backbones x adapters")
    if write and spec.overwrite:
        finish_overwrite(spec.run_dir, {r["name"] for r in summary["runs"]} | set(GRID_OWNED), log=log)
    return summary


def _extract(spec: GridSpec, bb_path: Path, backbone, summary: dict, log) -> Path:
    """Extract ``backbone``'s features of the grid's data (what is cached already is kept); its cache folder.
    An unreadable file goes into ``summary["left_out"]`` once (it fails for every backbone)."""
    backbone, cache_dir, why = cache_for(backbone, spec.data_dir, spec.cache_dir, spec.options, spec.dtype,
                                         auto=spec.precision == "auto")
    log(f"[{bb_path.name}] {backbone.kind} backbone, {backbone.num_params:,} parameters, "
        f"features {backbone.feature_dim}-d, {backbone.precision}{f' ({why})' if why else ''}; cache {cache_dir}")
    done = extract(backbone, spec.data_dir, cache_dir, options=spec.options, dtype=spec.dtype, log=log)
    for msg in done.get("failures", []):
        if msg not in summary["left_out"]:
            summary["left_out"].append(msg)
    return cache_dir


def _stage(spec: GridSpec, name: str, cfg, cache, replaced: set, write: bool, log) -> tuple[Path, bool]:
    """``(the folder run name trains in, whether it resumes there)``: with ``--overwrite`` its staging folder
    (or its final one, where an interrupted ``--overwrite`` replaced it already), else the run folder."""
    if not spec.overwrite:
        return staging_dir(spec.run_dir, name, False), spec.resume
    stage, resume = overwrite_place(spec.run_dir, name, cfg, cache, replaced, write)
    if resume and stage == spec.run_dir / name:
        log(f"[{name}] replaced already by this --overwrite, before it was interrupted: not trained again")
    elif resume:
        log(f"[{name}] taking up the training this --overwrite had begun in {stage}")
    return stage, resume


def _score_baselines(spec: GridSpec, summary: dict, cache, base_cfg, log) -> None:
    """The baselines of ``cache``'s validation windows (the first backbone's are kept), the floor where a
    simulation is behind the data (or why not, once), and every run's gap closed, into ``summary``."""
    for key, value in training.baselines(cache, base_cfg).items():
        summary["baselines"].setdefault(key, value)
    if "oracle" not in summary["baselines"] and "oracle_absent" not in summary:
        floor, why = floor_baseline(cache, base_cfg, spec.data_dir, spec.options, log)
        if floor is None:
            summary["oracle_absent"] = why
            log(f"oracle: no floor: {why}")
        else:
            summary["baselines"]["oracle"] = floor
    add_gap_closed(summary)


def _runs(spec: GridSpec, weigh_keyframes: bool = False, label: str | None = None) -> list[tuple[str, str]]:
    """``(adapter, ablation)`` of every run per backbone: each adapter, then the transformer's ablations (the
    agents first: each one's rollouts play while the runs after it train, an ablation's are not played). With
    ``weigh_keyframes`` the history-only ablation comes first, in the grid or not: it marks the keyframes."""
    out = [(adapter, "none") for adapter in spec.adapters]
    if spec.ablations and "transformer" in spec.adapters:
        out += [("transformer", a) for a in ABLATED]
    if weigh_keyframes:
        out = [("transformer", "history-only")] + [r for r in out if r != ("transformer", "history-only")]
    if label in spec.transformer_only:  # backbone ``label`` gets the transformer alone (and the keyframes' run)
        out = [r for r in out if r == ("transformer", "none") or (weigh_keyframes and r == ("transformer", "history-only"))]
    return out


def floor_baseline(cache, cfg, data_dir, options, log=print) -> tuple[dict | None, str | None]:
    """The floor on ``cfg``'s validation windows (:func:`jaxadapter.training.oracle.evaluate`: the scripted player's
    own distribution at each target), or ``(None, why)`` where the recordings have no simulation behind them."""
    data = training.prepare_data(cache, cfg)
    return oracle.evaluate(cache, data.train, data.val, data_dir, options, log=log)


GAP = "val_gap_closed_change"


def gap_closed(ce_history, ce, ce_floor) -> float | None:
    """``(CE_history-only - CE) / (CE_history-only - CE_floor)``: the share of the way from what the past actions
    alone give to the floor that a model goes (1: the floor; 0: no better than history-only; < 0: worse)."""
    if ce_history is None or ce is None or ce_floor is None or not ce_history - ce_floor:
        return None
    return (ce_history - ce) / (ce_history - ce_floor)


def add_gap_closed(summary: dict) -> None:
    """Every epoch record of every run and every baseline gains :data:`GAP`: :func:`gap_closed` on the change steps,
    against the last epoch of the history-only ablation (of the run's backbone; it sees no frame, so any backbone's
    for a baseline) and the floor (the ``oracle`` baseline). Nothing without both."""
    floor = summary["baselines"].get("oracle")
    hist = {b: e.get("val_ce_change") for b, e in _last_epochs(summary, "history-only").get("transformer", {}).items()}
    if floor is None or not hist:
        return
    any_hist = next(iter(hist.values()))
    for run in summary["runs"]:
        ref = hist.get(run["backbone"], any_hist)
        for e in run["epochs"]:
            e[GAP] = gap_closed(ref, e.get("val_ce_change"), floor.get("val_ce_change"))
    for b in summary["baselines"].values():
        b[GAP] = gap_closed(any_hist, b.get("val_ce_change"), floor.get("val_ce_change"))


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


COLUMNS = (("val CE", "val_ce"), ("val MAE", "val_mae"), ("acc btn", "val_acc_buttons"), ("acc cam", "val_acc_camera"),
           ("CE chg", "val_ce_change"), ("MAE chg", "val_mae_change"), ("btn chg", "val_acc_buttons_change"),
           ("cam chg", "val_acc_camera_change"), ("gap chg", GAP))


def format_table(summary: dict) -> str:
    """The seed-style table: per run and epoch, val CE, MAE and accuracies, over all windows and over the
    change steps (``chg``: the target differs from the previous action) and the gap closed there (``gap chg``,
    :func:`add_gap_closed`); then the baselines (the floor, ``oracle``, or a line saying why there is none), the
    backbone deltas and what the transformer adapter gains over its ablations and over copying."""
    head = f"{'run':<34} {'epoch':>5} {'train loss':>10} " + " ".join(f"{c:>8}" for c, _ in COLUMNS)
    lines = [head]
    for run in summary["runs"]:
        for e in run["epochs"]:
            cells = " ".join(f"{_fmt(e.get(k)):>8}" for _, k in COLUMNS)
            lines.append(f"{run['name']:<34} {e['epoch']:>5} {_fmt(e.get('train_loss')):>10} {cells}")
    for name, b in summary["baselines"].items():
        cells = " ".join(f"{_fmt(b.get(k)):>8}" for _, k in COLUMNS)
        lines.append(f"{'baseline: ' + name:<34} {'':>5} {'':>10} {cells}")
    floor = summary["baselines"].get("oracle")
    if floor:
        lines.append(f"floor (oracle): the scripted player's own odds, {floor.get('draws')} draws a target; Monte Carlo "
                     f"error of its CE {_fmt(floor.get('val_ce_se'))}, on change steps {_fmt(floor.get('val_ce_change_se'))}")
    elif summary.get("oracle_absent"):
        lines.append(f"floor (oracle): none, {summary['oracle_absent']}")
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


DELTA_PAIR = ("vpt", "siglip2")  # (reference, other): "SigLIP2 is X% lower than VPT"
DELTA_METRICS = (("ce", "val_ce"), ("mae", "val_mae"), ("ce_change", "val_ce_change"), ("mae_change", "val_mae_change"))


def compare_backbones(summary: dict, draws: int = bootstrap.DRAWS, seed: int = 0) -> list[dict]:
    """Per adapter with both backbones of :data:`DELTA_PAIR`, how much lower SigLIP2's last-epoch CE and MAE are
    than VPT's (over all windows and on the change steps), with a 90% paired bootstrap interval over the
    validation windows both runs kept (``val_windows.npz``, :func:`jaxadapter.training.bootstrap.compare`: whole
    episodes when there are at least ``bootstrap.MIN_EPISODES``, else blocks of ``bootstrap.BLOCK_STEPS`` steps
    within them). ``summary["backbone_deltas"]``: ``[{"adapter", "reference", "other", "ce": {"point", "interval"},
    "mae", "ce_change", "mae_change", "unit", "units", "episodes", "block_steps", "draws", "seed", "level"}]``;
    the points are the epoch records' (what the table prints). Where the per-window values are missing or are
    not of those records, ``interval`` is None and ``why`` says why."""
    ref_name, other_name = DELTA_PAIR
    dirs = {(r["adapter"], r["backbone"]): r.get("run_dir") for r in summary["runs"] if r.get("ablation", "none") == "none"}
    out = []
    for adapter, runs in _last_epochs(summary).items():
        if ref_name not in runs or other_name not in runs:
            continue
        ref, other = runs[ref_name], runs[other_name]
        entry = {"adapter": adapter, "reference": ref_name, "other": other_name}
        for key, col in DELTA_METRICS:
            entry[key] = {"point": _pct_lower(ref.get(col), other.get(col)), "interval": None}
        drawn, why = _bootstrap_pair([dirs.get((adapter, ref_name)), dirs.get((adapter, other_name))], [ref, other],
                                     draws, seed)
        if drawn is None:
            entry["why"] = why
        else:
            for key, _ in DELTA_METRICS:
                entry[key]["interval"] = drawn.pop(key)["interval"]
            entry.update(drawn)
        out.append(entry)
    return out


def _bootstrap_pair(run_dirs: list, epochs: list[dict], draws: int, seed: int) -> tuple[dict | None, str | None]:
    """:func:`jaxadapter.training.bootstrap.compare` of two runs' ``val_windows.npz``, or ``(None, why not)``: a file
    missing, of another epoch, of other windows, or whose means are not the epoch records' (to float32 rounding)."""
    kept = []
    for d, e in zip(run_dirs, epochs):
        w = bootstrap.read_windows(Path(d) / training.VAL_WINDOWS) if d else None
        if w is None or w["epoch"] != e.get("epoch"):
            return None, f"no per-window validation values of epoch {e.get('epoch')} in {d}"
        m = bootstrap.means(w)
        for key, col in DELTA_METRICS:
            a, b = m[key], e.get(col)
            if (b is None) != (not math.isfinite(a)) or (b is not None and not math.isclose(a, b, rel_tol=1e-4)):
                return None, f"{d}/{training.VAL_WINDOWS}: its mean {key} {a:.6g} is not the epoch record's {b}"
        kept.append(w)
    if not bootstrap.same_windows(*kept):
        return None, "the two runs scored different validation windows"
    return bootstrap.compare(*kept, draws=draws, seed=seed), None


def backbone_deltas(summary: dict) -> list[str]:
    """'SigLIP2 is X% lower in CE [90% interval: ...] and Y% lower in MAE [...] than VPT (bootstrap over ...)'
    per adapter, from the last epochs, over all windows and over the change steps: ``summary["backbone_deltas"]``
    (:func:`compare_backbones`, computed here where a summary has none)."""
    entries = summary.get("backbone_deltas")
    if entries is None:
        entries = compare_backbones(summary)
    out = []
    for e in entries:
        for what, suffix in (("", ""), (" on change steps", "_change")):
            ce, mae = e["ce" + suffix], e["mae" + suffix]
            if ce["point"] is None or mae["point"] is None:
                continue
            out.append(f"{e['adapter']}{what}: SigLIP2 is {_rel(ce['point'])} in CE{_bracket(ce['interval'])} and "
                       f"{_rel(mae['point'])} in MAE{_bracket(mae['interval'])} than VPT ({_unit_words(e)})")
    return out


def _bracket(interval) -> str:
    return "" if interval is None else f" [90% interval: {_span(*interval)}]"


def _span(lo: float, hi: float) -> str:
    """A % lower interval in words: '1.2% to 7.0% lower', '0.5% to 3.1% higher', '2.0% higher to 1.1% lower'."""
    lo, hi = round(lo, 1), round(hi, 1)  # as printed: -0.04 is 0.0, no "0.0% higher"
    if lo >= 0:
        return f"{abs(lo):.1f}% to {hi:.1f}% lower"
    if hi <= 0:
        return f"{abs(hi):.1f}% to {-lo:.1f}% higher"
    return f"{-lo:.1f}% higher to {hi:.1f}% lower"


def _unit_words(e: dict) -> str:
    if e.get("why"):
        return f"no interval: {e['why']}"
    head = f"paired bootstrap, {e['draws']} draws, over"
    if e["unit"] == "episode":
        return f"{head} the {e['episodes']} validation episodes"
    where = "the 1 validation episode" if e["episodes"] == 1 else f"each of the {e['episodes']} validation episodes"
    return (f"{head} {e['units']} blocks of up to {e['block_steps']} steps, resampled within {where}; with under "
            f"{bootstrap.MIN_EPISODES} episodes, blocks rather than whole episodes")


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
        if e.get(GAP) is not None:
            parts.append(f"gap to the floor closed on change steps {_fmt(e.get(GAP))}")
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
