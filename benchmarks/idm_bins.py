"""What an IDM sees of the camera: per camera bin, how far a turn of that bin moves the image at the IDM's frame
size, how often the bin occurs on change steps of the held-out episodes, and how often the IDM labels it right.

    python benchmarks/idm_bins.py --idm IDM_FOLDER --data LABELLED_FOLDER [--val-fraction 0.2] [--seed 0] [--hop H]

The validation episodes are those ``python -m jaxadapter.train_idm --data LABELLED_FOLDER`` held out (the same
by-name split, :func:`jaxadapter.training.idm.split`). Pixels per degree follow the synthetic world's camera
(:mod:`jaxadapter.data.synthetic`: a pinhole of 90 degrees horizontal field of view over 640 x 360 pixels, square
pixels), resized to the IDM's square frames as the IDM reads them: yaw moves a centre pixel by
``f_x tan(deg)`` with ``f_x = (S / 2) / tan(45 deg)``, pitch by ``f_y tan(deg)`` with ``f_y = f_x * 640 / 360``
(sprinting widens the field of view by 10%, a little less motion). A bin's turn is its centre's (VPT's mu-law,
:func:`jaxadapter.actions.bins_to_camera`).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxadapter.args import nonneg_int, positive_int, probability  # noqa: E402
from jaxadapter.cli import run  # noqa: E402


def focal_lengths(size: int) -> dict[str, float]:
    """The synthetic camera's focal length in pixels of ``size`` x ``size`` frames, per axis: a turn of ``deg``
    moves the image's centre ``focal * tan(deg)`` pixels."""
    from jaxadapter.data import synthetic as S

    f_x = (size / 2) / math.tan(math.radians(S.HFOV_DEG / 2))
    return {"pitch": f_x * S.WIDTH / S.HEIGHT, "yaw": f_x}


def bin_table(pred_bins, true_bins, change, size: int) -> list[dict]:
    """One row per (axis, bin) that occurs on change steps: the bin's turn in degrees and pixels, its share of the
    change steps, the IDM's accuracy on those frames and its mean absolute bin error there."""
    import numpy as np

    from jaxadapter.actions import N_CAMERA_BINS, bins_to_camera

    focal, rows = focal_lengths(size), []
    for axis, name in enumerate(("pitch", "yaw")):
        t, p = true_bins[change, axis], pred_bins[change, axis]
        for b in range(N_CAMERA_BINS):
            on = t == b
            if not on.any():
                continue
            deg = float(bins_to_camera(np.array([[b, b]]))[0, axis])
            rows.append({"axis": name, "bin": b, "degrees": deg,
                         "pixels": focal[name] * math.tan(math.radians(abs(deg))),
                         "share": float(on.mean()), "accuracy": float((p[on] == b).mean()),
                         "mean_abs_bin_error": float(np.abs(p[on] - b).mean())})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--idm", required=True, help="a trained IDM folder (python -m jaxadapter.train_idm --out)")
    ap.add_argument("--data", required=True, help="the labelled folder it was trained on")
    ap.add_argument("--val-fraction", type=probability, default=0.2)
    ap.add_argument("--seed", type=nonneg_int, default=0)
    ap.add_argument("--hop", type=positive_int, default=None,
                    help="frames between the IDM's windows, as python -m jaxadapter.label --hop (default: its window)")
    args = ap.parse_args()

    def go() -> int:
        import numpy as np

        from jaxadapter.actions import CAMERA_NULL_BIN
        from jaxadapter.backbones import idm as I
        from jaxadapter.backbones import load_idm
        from jaxadapter.training import idm as T

        model = load_idm(args.idm)
        size = model.config.frame_shape[0]
        episodes = T.load_labelled(args.data, model.config.frame_shape[:2])
        _, val = T.split([e[0] for e in episodes], args.val_fraction, args.seed)
        pred, bins, change = [], [], []
        for i in val:
            _, frames, buttons, cam = episodes[i]
            pred.append(I.predict(model.log_probs(frames, hop=args.hop))["camera_bins"])
            act = np.concatenate([buttons, cam], 1)
            change.append(np.concatenate([[False], np.any(act[1:] != act[:-1], axis=1)]))
            bins.append(cam)
        pred, bins, change = map(np.concatenate, (pred, bins, change))
        one = {k: f * math.tan(math.radians(1.0)) for k, f in focal_lengths(size).items()}
        print(f"{args.idm}: {size}x{size} frames, {len(val)} validation episodes, {int(change.sum())} change steps; "
              f"a 1-degree turn moves the centre {one['pitch']:.3f} px (pitch), {one['yaw']:.3f} px (yaw); windows of "
              f"{model.window} frames every {args.hop or model.window}")
        print(f"camera on change steps (both axes): {(pred == bins)[change].mean():.4f}, "
              f"all-null {(bins == CAMERA_NULL_BIN)[change].mean():.4f}")
        print(f"{'axis':<6}{'bin':>4}{'degrees':>9}{'pixels':>8}{'share':>8}{'accuracy':>10}{'|bin err|':>11}")
        for r in bin_table(pred, bins, change, size):
            print(f"{r['axis']:<6}{r['bin']:>4}{r['degrees']:>9.2f}{r['pixels']:>8.2f}{r['share']:>8.3f}"
                  f"{r['accuracy']:>10.3f}{r['mean_abs_bin_error']:>11.2f}")
        return 0

    return run(go)


if __name__ == "__main__":
    raise SystemExit(main())
