"""Where the gap to the floor is: history-only, truth and truth+plan adapters at 6 and 38 training episodes.

    python benchmarks/record.py gap -- python benchmarks/gap.py --work DIR

What it measures. For each world seed (0, the demo's, and 11) it writes 40 synthetic episodes of 400 frames
into ``DIR/data/world<seed>`` (:func:`jaxadapter.data.synthetic.write_dataset`; reused when there). Episodes
0-7 are the demo's 8 (seed 0: ``data/synthetic-demo``'s files); their default split
(:func:`jaxadapter.data.sampling.split_episodes`, seed 0) holds out 2, which are the validation episodes at
both sizes: the **6** other episodes of the 8 (the demo's training set) and the **38** other episodes of the
40. On each training set it trains three transformer adapters with the library's defaults
(:class:`jaxadapter.training.config.TrainConfig`: 4 epochs, fp32, seed 0): **history-only** (the truth
features withheld: the past actions alone), **truth** (the world's own state, :mod:`jaxadapter.backbones.truth`)
and **truth+plan** (that and the player's hidden state, ``save_folder(plan=True)``: the control). The floor is
the player's own odds (:mod:`jaxadapter.training.oracle`, with that training set's prior as its smoothing).

It prints one table, a row per world, training set and run: the CE on the validation change steps (the
targets that differ from the previous action), the val CE, the share of the change-step gap between
history-only and the floor that the run closes (``gap closed``: (CE_hist - CE_run) / (CE_hist - CE_floor)),
and the accuracies of the button and camera heads on the change steps (each run's last epoch). Then, per
world, the change steps by cause (:mod:`jaxadapter.training.causes`: the player replayed, only read): how many,
and the mean change-step CE of the floor and of each run at both sizes; ``gap`` is the share of the
38-episode history-only run's gap to the floor that falls on the cause.

How long. On 2 shared vCPUs (a Xeon with AMX, load average 5-9 from other work) the recorded run took 12
minutes with the data already written (writing the 80 episodes took another 1.5 minutes): 10-60 s a 6-episode
run, 40-115 s a 38-episode run, seconds for the caches, the floor's draws and the causes. A second run reuses
the data, the caches, the floor's draws and the finished runs (``--fresh`` trains them again). The runs are
not bitwise repeatable across processes on a busy CPU: the history-only runs at 38 episodes have read up to
0.06 nats apart on the change steps between runs of the same script; truth and truth+plan repeated exactly.
Everything lands under ``DIR``: the data (``data/``), the feature caches and the floor's draws (``cache/``), the runs (``runs/``) and ``gap.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("TQDM_DISABLE", "1")  # the runs' progress bars would fill the recorded output

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from jaxadapter.backbones import load_backbone, truth  # noqa: E402
from jaxadapter.data import features as F  # noqa: E402
from jaxadapter.data import sampling, synthetic  # noqa: E402
from jaxadapter.data.extract import extract  # noqa: E402
from jaxadapter.training import adapters, causes, keyframes, loop, oracle  # noqa: E402
from jaxadapter.training.config import AntiCopyConfig, TrainConfig  # noqa: E402

SEEDS = (0, 11)
EPISODES, FRAMES, DEMO_EPISODES = 40, 400, 8
RUNS = (("history-only", "truth", "history-only"), ("truth", "truth", "none"), ("truth+plan", "truth-plan", "none"))


@contextlib.contextmanager
def held_out(train_names: list, val_names: list):
    """Train on ``train_names`` and validate on ``val_names`` whatever the folder holds: the training's split
    (a hash of the names, :func:`jaxadapter.data.sampling.split_episodes`) would hold out other episodes of
    the 40, and the sizes must share their validation episodes. Checked against each run's ``run.json``."""
    own = sampling.split_episodes

    def split(names, val_fraction, seed):
        missing = sorted((set(train_names) | set(val_names)) - set(names))
        if missing:
            raise SystemExit(f"error: the cache lacks episodes {missing[:3]}")
        return sorted(train_names), sorted(val_names)

    sampling.split_episodes = split
    try:
        yield
    finally:
        sampling.split_episodes = own


def datasets(work: Path, seed: int) -> tuple[Path, list, dict]:
    """The world's 40 episodes (written once), its 2 validation names and the training names per size."""
    data = work / "data" / f"world{seed}"
    t = time.perf_counter()
    synthetic.write_dataset(data, EPISODES, FRAMES, seed, progress=False, workers=os.cpu_count() or 1)
    origins = synthetic.origins(data)
    names = sorted(origins, key=lambda n: origins[n].index)
    if len(names) != EPISODES:
        raise SystemExit(f"error: {data} names {len(names)} recordings, expected {EPISODES}")
    demo_train, val = sampling.split_episodes(names[:DEMO_EPISODES], 0.2, 0)  # the demo's split
    train = {len(demo_train): demo_train, EPISODES - len(val): [n for n in names if n not in val]}
    print(f"world {seed}: {EPISODES} episodes x {FRAMES} frames in {data.name} ({time.perf_counter() - t:.0f} s); "
          f"validation: {', '.join(sorted(val))}")
    return data, sorted(val), train


def train_run(cache, run_dir: Path, ablation: str, train_names, val_names, fresh: bool) -> dict:
    cfg = TrainConfig(adapters.TransformerAdapterConfig(feature_dim=int(cache.feature_dim)),
                      anti_copy=AntiCopyConfig(ablation=ablation))
    t = time.perf_counter()
    with held_out(train_names, val_names):
        rec = loop.train(cache, run_dir, cfg, resume=not fresh, log=lambda *a: None)
        data = loop.prepare_data(cache, cfg)
    split = json.loads((run_dir / "run.json").read_text())["split"]
    assert split["train"] == sorted(train_names) and split["val"] == sorted(val_names), run_dir
    last = rec["epochs"][-1]
    if int(last["epoch"]) != cfg.epochs:
        raise SystemExit(f"error: {run_dir} stopped at epoch {last['epoch']}")
    ce = keyframes.window_errors(run_dir, data.val)
    assert abs(ce.mean() - last["val_ce"]) < 1e-3, (ce.mean(), last["val_ce"])
    return {"val_ce": last["val_ce"], "ce_chg": last["val_ce_change"], "acc_btn_chg": last["val_acc_buttons_change"],
            "acc_cam_chg": last["val_acc_camera_change"], "ce": ce, "data": data, "seconds": time.perf_counter() - t}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", default=os.environ.get("JAXADAPTER_GAP_WORK"),
                    help="folder for the data, caches and runs (default: $JAXADAPTER_GAP_WORK)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="world seeds (default: 0 11)")
    ap.add_argument("--fresh", action="store_true", help="train every run again (default: a finished run is reused)")
    args = ap.parse_args(argv)
    if not args.work:
        ap.error("--work DIR is required (or set JAXADAPTER_GAP_WORK)")
    work = Path(args.work)
    t0 = time.perf_counter()
    bbs = {"truth": truth.save_folder(work / "backbones" / "truth"),
           "truth-plan": truth.save_folder(work / "backbones" / "truth-plan", plan=True)}
    rows, per_cause, out = [], [], {}
    for seed in args.seeds:
        data_dir, val_names, train = datasets(work, seed)
        caches = {}
        for name, folder in bbs.items():
            bb = load_backbone(folder)
            cache_dir = F.default_cache_dir(data_dir, bb, root=work / "cache")
            extract(bb, data_dir, cache_dir, log=lambda *a: None, progress=False)
            caches[name] = F.open_cache(cache_dir)
        ce, tags, val = {}, None, None
        for n_train, names in sorted(train.items()):
            res = {}
            for run, bb_name, ablation in RUNS:
                run_dir = work / "runs" / f"world{seed}-{n_train}ep-{run.replace('+', '-')}"
                res[run] = train_run(caches[bb_name], run_dir, ablation, names, val_names, args.fresh)
                print(f"  world {seed}, {n_train} episodes, {run}: CE chg {res[run]['ce_chg']:.3f} "
                      f"({res[run]['seconds']:.0f} s)", flush=True)
            d = res["truth"]["data"]
            if val is None:
                val = d.val
            assert np.array_equal(d.val.target_button, val.target_button) and len(d.val) == len(val)
            floor, why = oracle.evaluate(caches["truth"], d.train, d.val, data_dir, log=lambda *a: None)
            if floor is None:
                raise SystemExit(f"error: no floor: {why}")
            ce[f"floor{n_train}"] = causes.floor_ce(caches["truth"], d.train, d.val, data_dir)
            assert abs(ce[f"floor{n_train}"].mean() - floor["val_ce"]) < 1e-9
            hist = res["history-only"]["ce_chg"]
            gap = hist - floor["val_ce_change"]
            rows.append((seed, n_train, "floor", floor["val_ce_change"], floor["val_ce"], 1.0,
                         floor["val_acc_buttons_change"], floor["val_acc_camera_change"]))
            for run, *_ in RUNS:
                r = res[run]
                rows.append((seed, n_train, run, r["ce_chg"], r["val_ce"], (hist - r["ce_chg"]) / gap,
                             r["acc_btn_chg"], r["acc_cam_chg"]))
                ce[f"{run}{n_train}"] = r["ce"]
            out[f"world{seed}-{n_train}"] = {"floor": {k: floor[k] for k in ("val_ce", "val_ce_change", "val_ce_change_se")},
                                             **{run: {k: v for k, v in r.items() if k not in ("ce", "data")}
                                                for run, r in res.items()}}
        tags, why = causes.tag(caches["truth"], val, data_dir)
        if tags is None:
            raise SystemExit(f"error: no causes: {why}")
        sizes = sorted(train)
        order = [f"floor{sizes[0]}"] + [f"{run}{n}" for n in sizes for run, *_ in RUNS]
        big = f"history-only{sizes[-1]}"
        table = causes.table(tags, {big: ce[big], f"floor{sizes[-1]}": ce[f"floor{sizes[-1]}"],
                                    **{k: ce[k] for k in order}}, reference=f"floor{sizes[-1]}")
        per_cause.append((seed, sizes, table))
        out[f"world{seed}-causes"] = table

    print("\nThe gap to the floor on the validation change steps (2 validation episodes a world; transformer adapter, "
          "defaults: 4 epochs, fp32)\n")
    head = (f"{'data':8s} {'episodes':>8s}  {'run':14s} {'CE chg':>7s} {'val CE':>7s} {'gap closed':>10s} "
            f"{'btn chg':>7s} {'cam chg':>7s}")
    print(head)
    print("-" * len(head))
    last = None
    for seed, n, run, cec, vce, closed, ab, ac in rows:
        if last is not None and (seed, n) != last:
            print()
        last = (seed, n)
        print(f"{'world ' + str(seed):8s} {n:8d}  {run:14s} {cec:7.3f} {vce:7.3f} {closed:10.1%} {ab:7.3f} {ac:7.3f}")
    short = {"history-only": "hist", "truth": "truth", "truth+plan": "plan"}
    for seed, sizes, table in per_cause:
        print(f"\nworld {seed}: the validation change steps by cause; mean CE of the floor ({sizes[0]}-episode prior) "
              f"and of each run ({'/'.join(map(str, sizes))} training episodes); gap: the share of the "
              f"{sizes[-1]}-episode history-only run's gap to the floor\n")
        cols = ["floor"] + [f"{short[run]}{n}" for n in sizes for run, *_ in RUNS]
        keys = [f"floor{sizes[0]}"] + [f"{run}{n}" for n in sizes for run, *_ in RUNS]
        head = f"{'family':22s} {'cause':44s} {'n':>4s} {'share':>6s} " + " ".join(f"{c:>7s}" for c in cols) + f" {'gap':>6s}"
        print(head)
        print("-" * len(head))
        for r in table:
            fam = "" if r["cause"] == "all" else r["family"]
            cause = f"  all {r['family']}" if r["cause"] == "all" else r["cause"]
            print(f"{fam:22s} {cause[:44]:44s} {r['n']:4d} {r['share']:6.1%} "
                  + " ".join(f"{r[k]:7.3f}" for k in keys) + f" {r['gap_share']:6.1%}")
    (work / "gap.json").write_text(json.dumps(out, indent=1, default=float))
    print(f"\n{len(rows)} rows; {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
