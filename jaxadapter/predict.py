"""Run a trained adapter over a video: the predicted action per frame, and with the recording's actions,
a per-frame comparison and metrics.

    python -m jaxadapter.predict --run runs/NAME --video X.mp4 [--jsonl X.jsonl] [--out P.jsonl]
                                 [--backbone DIR] [--sample] [--seed N]

Without ``--jsonl`` every frame of the video is used (BGR -> RGB, resized with ``cv2.INTER_LINEAR`` for VPT,
as recorded for SigLIP, which applies its own image processor) and the
agent feeds its own predictions back as the action history, exactly as :class:`jaxadapter.agent.Agent`
does online. With ``--jsonl`` the frames and actions are read as the feature cache read them (the run's
reader options: null lines dropped, the GUI cursor drawn) and the action history is the *recorded* one,
as in training and validation, so the metrics are comparable with ``val_ce`` / ``val_mae``; they are
reported over all frames and over the frames that have a full window of T-1 previous steps.

Each output line: ``{"frame", "button_class", "camera_class", "action"}`` (``frame``: the 0-based index of
the frame in the video; the env action dict, camera as [pitch, yaw] degrees), plus with ``--jsonl``: ``"true_button_class", "true_camera_class", "ce",
"ce_buttons", "ce_camera", "abs_err"`` (MAE of the binary vector), ``"correct_buttons"``,
``"correct_camera"`` (null where the true camera meta-action is off) and ``"full_window"``. The metrics
go to ``OUT.metrics.json`` and are printed. Default ``OUT``: ``RUN/predictions/<video name>.jsonl``.

With ``--jsonl`` some frames get no prediction, as in training: a frame whose recorded action is null (when
the run dropped null actions) and, under the run's ``frame_slack``, a frame past the last line. The log line
says how many and why, and ``OUT.metrics.json`` lists them (``"dropped_frames": {"null_action": [...],
"no_action_line": [...]}``) with the video's frame count.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from .args import HelpFormatter, describe, nonneg_int
from .cli import run as run_cli
from .cli import start


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.predict", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--run", required=True, type=Path, help="training run folder (runs/NAME/<backbone>-<adapter>)")
    ap.add_argument("--video", required=True, type=Path, help="the video (.mp4)")
    ap.add_argument("--jsonl", type=Path, help="its recorded actions, for the per-frame comparison and metrics")
    ap.add_argument("--out", type=Path, help="output .jsonl (default RUN/predictions/<video name>.jsonl)")
    ap.add_argument("--backbone", type=Path, help="backbone folder (default: the one the run recorded)")
    ap.add_argument("--sample", action="store_true", help="sample actions instead of taking the argmax")
    ap.add_argument("--seed", type=nonneg_int, default=0, help="seed of the draws of --sample")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

import numpy as np  # noqa: E402

import jaxadapter.actions as actions  # noqa: E402
import jaxadapter.binary as binary  # noqa: E402

from .agent import Agent, to_env  # noqa: E402
from .backbones import reader_size  # noqa: E402
from .data import contractor  # noqa: E402
from .errors import PredictError  # noqa: E402
from .utils import atomic_write_bytes, atomic_write_json  # noqa: E402


def _video_frames(path: Path, size_hw, chunk: int = 64):
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        why = contractor.video_problem(path) if path.suffix.lower() in (".mp4", ".m4v", ".mov") else "not a video OpenCV reads"
        raise PredictError(f"{path}: cannot open the video ({why})")
    buf = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            small = frame if size_hw is None else cv2.resize(frame, size_hw[::-1], interpolation=cv2.INTER_LINEAR)
            buf.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
            if len(buf) == chunk:
                yield np.stack(buf)
                buf = []
    finally:
        cap.release()
    if buf:
        yield np.stack(buf)


def _jsonable_action(a: dict) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in a.items()}


def run(run_dir, video, jsonl=None, out=None, backbone=None, sample=False, seed=0, log=print) -> dict:
    """Predict every frame of ``video``; returns the metrics dict (empty without ``jsonl``)."""

    video = Path(video)
    if not video.is_file():
        raise PredictError(f"{video}: no such video")
    agent = Agent(backbone, run_dir, sample=sample, seed=seed)
    size = reader_size(agent.backbone)
    t = agent.window
    out = Path(out) if out else Path(run_dir) / "predictions" / f"{video.stem}.jsonl"
    lines: list[str] = []
    sums = {"n": 0, "n_on": 0, "ce_b": 0.0, "ce_c": 0.0, "abs": 0.0, "hit_b": 0, "hit_c": 0}
    full = dict(sums)

    dropped: dict[str, list[int]] = {}
    if jsonl is not None:
        jsonl = Path(jsonl)
        if not jsonl.is_file():
            raise PredictError(f"{jsonl}: no such actions file")
        opts = agent.run.get("reader_options") or {}
        options = contractor.ReaderOptions(**{k: v for k, v in opts.items() if k in contractor.ReaderOptions.__dataclass_fields__})
        ep = contractor.EpisodeFiles(video.stem, ((video, jsonl),))
        rows = contractor.load_episode_actions(ep, options)
        true_b, true_c, frame_of = rows["button_class"], rows["camera_class"], rows["frame"]
        n_video, dropped = _dropped_frames(ep, options)
        chunks = contractor.iter_episode_frames(ep, size, options)
    else:
        true_b = true_c = None
        n_video, frame_of = _header_frames(video), None
        chunks = _video_frames(video, size)

    i = 0
    for chunk in chunks:
        feats = np.asarray(agent.stream.encode(chunk), np.float32)
        for feat in feats:
            agent.push_features(feat)
            p = agent.predict_window()
            rec = {"frame": i if frame_of is None else int(frame_of[i]), "button_class": p["button_class"],
                   "camera_class": p["camera_class"],
                   "action": _jsonable_action(to_env(p["button_class"], p["camera_class"]))}
            if true_b is not None:
                tb, tc = int(true_b[i]), int(true_c[i])
                on = bool(actions.CAMERA_ON_TABLE[tb])
                ce_b = float(-p["button_logp"][tb])
                ce_c = float(-p["camera_logp"][tc]) if on else 0.0
                pred = binary.binary_marginals_numpy(p["button_logp"][None], p["camera_logp"][None])[0]
                truth = actions.binary_vector(*actions.classes_to_factored([tb], [tc]))[0]
                err = float(np.abs(pred - truth).mean())
                hit_b = p["button_class"] == tb
                hit_c = (int(np.argmax(p["camera_logp"])) == tc) if on else None
                is_full = i >= t - 1
                rec.update({"true_button_class": tb, "true_camera_class": tc, "ce": ce_b + ce_c, "ce_buttons": ce_b,
                            "ce_camera": ce_c, "abs_err": err, "correct_buttons": bool(hit_b),
                            "correct_camera": hit_c, "full_window": is_full})
                for acc in ([sums, full] if is_full else [sums]):
                    acc["n"] += 1
                    acc["n_on"] += int(on)
                    acc["ce_b"] += ce_b
                    acc["ce_c"] += ce_c
                    acc["abs"] += err
                    acc["hit_b"] += int(hit_b)
                    acc["hit_c"] += int(bool(hit_c))
                agent.record(tb, tc)  # teacher forcing: the recorded action is the history
            else:
                agent.record(p["button_class"], p["camera_class"])
            lines.append(json.dumps(rec))
            i += 1
    if i == 0:
        raise PredictError(f"{video}: no frames could be read")
    if true_b is not None and i != len(true_b):
        raise PredictError(f"{video}: {i} frames were decoded but {jsonl} gives {len(true_b)} action rows")
    atomic_write_bytes(out, ("\n".join(lines) + "\n").encode())
    metrics = {}
    if true_b is not None:
        metrics = {"video": str(video), "jsonl": str(jsonl), "run": str(run_dir), "window": t,
                   "video_frames": n_video, "predicted_frames": i, "dropped_frames": dropped,
                   "all_frames": _finish(sums), "full_windows": _finish(full)}
        atomic_write_json(out.with_suffix(".metrics.json"), metrics)
    log(f"wrote {i} predicted actions to {out}{_coverage(i, n_video, dropped)}")
    return metrics


def _header_frames(video: Path) -> int | None:
    """The frame count the video's header states (None when it states none)."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()
    return n if n > 0 else None


def _dropped_frames(ep, options) -> tuple[int, dict[str, list[int]]]:
    """The video's frame count, and the video frames the reader gives no row (``{reason: [frame, ...]}``)."""
    mp4, jsonl = ep.segments[0]
    n_video = contractor.video_frame_count(mp4)
    every = contractor.load_episode_actions(ep, dataclasses.replace(options, drop_null=False))
    n_rows = len(every["frame"])
    null = every["frame"][every["is_null"]].tolist() if options.drop_null else []
    return n_video, {"null_action": null, "no_action_line": list(range(n_rows, n_video))}


def _coverage(n_predicted: int, n_video: int | None, dropped: dict[str, list[int]]) -> str:
    """`` (N of the video's M frames; K skipped: ...)`` for the log line."""
    if n_video is None:
        return ""
    if n_predicted == n_video:
        return f" (every one of the video's {n_video} frames)"
    why = {"null_action": "with a null recorded action, dropped as in training",
           "no_action_line": "past the jsonl's last line (frame_slack)"}
    parts = [f"{len(v)} {why[k]}" for k, v in dropped.items() if v]
    if not parts:  # without --jsonl: the decoder stopped before the header's count
        parts = [f"{n_video - n_predicted} the decoder could not read (the video ends early or is damaged)"]
    return f" ({n_predicted} of the video's {n_video} frames; skipped: {', '.join(parts)}; each line names its frame)"


def _finish(s: dict) -> dict:
    n, n_on = s["n"], s["n_on"]
    if n == 0:
        return {"frames": 0}
    return {"frames": n, "ce": (s["ce_b"] + s["ce_c"]) / n, "ce_buttons": s["ce_b"] / n, "ce_camera": s["ce_c"] / n,
            "mae": s["abs"] / n, "acc_buttons": s["hit_b"] / n, "acc_camera": (s["hit_c"] / n_on) if n_on else None}


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return run_cli(lambda: _predict(args))


def _predict(args) -> int:
    metrics = run(args.run, args.video, args.jsonl, args.out, args.backbone, args.sample, args.seed)
    for part in ("all_frames", "full_windows"):
        m = metrics.get(part)
        if m and m.get("frames"):
            cam = "n/a" if m["acc_camera"] is None else f"{m['acc_camera']:.4f}"
            print(f"{part}: {m['frames']} frames, CE {m['ce']:.4f} (buttons {m['ce_buttons']:.4f}, camera "
                  f"{m['ce_camera']:.4f}), MAE {m['mae']:.5f}, acc buttons {m['acc_buttons']:.4f}, camera {cam}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
