"""VPT's recipe in the synthetic world, first half: an IDM trained on N labelled episodes labels M unlabelled ones.

Writes N + M synthetic episodes (``jaxadapter.data.synthetic``), trains a small IDM on the first N
(``jaxadapter.training.idm.fit``), hides the actions of the other M (their videos are linked into a folder of
their own), labels them with ``jaxadapter.label.label_folder`` and scores the labels against the true actions:
per-head accuracy overall and on change steps, beside the all-null labelling (the class prior's argmax).

    python benchmarks/idm_recipe.py --out /tmp/recipe [--train 8] [--held-out 4] [--frames 400] [--epochs 4]

The second half of the recipe (the transformer adapter trained on the IDM's labels against one trained on the
true labels, val CE on true labels) is not here yet: run ``train.py --data OUT/labelled`` and ``train.py --data
OUT/truth`` with the same backbone and compare their ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from jaxadapter.actions import BUTTONS  # noqa: E402
from jaxadapter.data import contractor as C  # noqa: E402
from jaxadapter.data.synthetic import write_dataset  # noqa: E402
from jaxadapter.label import label_folder  # noqa: E402
from jaxadapter.training import idm as T  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--train", type=int, default=8)
    ap.add_argument("--held-out", type=int, default=4)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--window", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.time()
    eps = write_dataset(out / "all", args.train + args.held_out, args.frames, args.seed, progress=False)
    train_dir, video_dir = out / "train", out / "videos"
    for i, ep in enumerate(eps):
        (mp4, jsonl), = ep.segments
        d = train_dir if i < args.train else video_dir
        d.mkdir(parents=True, exist_ok=True)
        for src in ((mp4, jsonl) if i < args.train else (mp4,)):
            if not (d / src.name).exists():
                os.symlink(src.resolve(), d / src.name)
    tc = T.IDMTrainConfig(window=args.window, epochs=args.epochs, seed=args.seed, val_fraction=0.0)
    T.fit(train_dir, out / "idm", T.cpu_config(img=args.size, window=args.window), tc, resume=True)
    label_folder(out / "idm", video_dir, out / "labelled", progress=False)
    truth, pred = {"b": [], "c": []}, {"b": [], "c": []}
    for ep in eps[args.train :]:
        (mp4, jsonl), = ep.segments
        t, p = (C.read_episode_actions(j, T.ALL_FRAMES) for j in (jsonl, out / "labelled" / jsonl.name))
        truth["b"].append(t["buttons"]), truth["c"].append(t["camera_bins"])
        pred["b"].append(p["buttons"]), pred["c"].append(p["camera_bins"])
    tb, tcam = np.concatenate(truth["b"]), np.concatenate(truth["c"])
    acc = T.head_accuracy({"buttons": np.concatenate(pred["b"]), "camera_bins": np.concatenate(pred["c"])}, tb, tcam)
    null = T.head_accuracy({"buttons": np.zeros_like(tb), "camera_bins": np.full_like(tcam, 5)}, tb, tcam)
    per_button = (np.concatenate(pred["b"]) == tb).mean(0)
    result = {"idm": acc, "all_null": null, "seconds": round(time.time() - t0, 1), "args": vars(args),
              "per_button_accuracy": dict(zip(BUTTONS, np.round(per_button, 4).tolist()))}
    (out / "recipe.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: result[k] for k in ("idm", "all_null", "seconds")}, indent=1))


if __name__ == "__main__":
    main()
