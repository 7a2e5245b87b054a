"""Command line of the labeller: VPT's inverse dynamics model writes the actions of unlabelled gameplay videos.

    python -m jaxadapter.label --idm weights/idm-4x --videos DIR [--out DIR] [--precision auto|fp32|bf16]
        [--tail overlap|short] [--hop FRAMES] [--labels argmax|sample] [--hold FRAMES] [--seed N] [--no-progress]

For every ``NAME.mp4`` under ``--videos`` (recursively, hidden entries skipped) that has no ``NAME.jsonl`` beside
it, the IDM (:mod:`jaxadapter.backbones.idm`) labels every frame, 128-frame window after window (``--hop H``:
a window every H frames, each frame labelled from the one it sits nearest the middle of), and
``NAME.jsonl`` is written in the contractor schema, one line per frame, so that the rest of the project reads
it as a recording (:mod:`jaxadapter.data.contractor` gives back exactly the predicted buttons and camera bins).
Beside it ``NAME.labels.json`` says the labels are inferred (which model, which windows, which fields the IDM
cannot know); every line also carries ``"labels": "inferred"``. With ``--out`` elsewhere the output folder
gets a symbolic link ``NAME.mp4`` to the video, so it is a dataset folder of its own.

What a line holds: keys (``keyboard.keys`` / ``newKeys`` by VPT's key table), mouse buttons 0 (attack) and 1
(use), the camera as whole mouse counts ``dx`` (yaw) / ``dy`` (pitch) chosen so that both the reader's integer
truncation of ``counts x 360/2400`` degrees and the fraction fall in the predicted mu-law bin, and ``hotbar``
tracked from the predicted hotbar keys (0 until the first). What it cannot know: whether a GUI is open
(``isGuiOpen`` false, so the reader draws no cursor), the cursor position, ESC / pickItem / swapHands, the
player's pose, inventory and ticks; on line 0 ``newButtons`` is empty (a button already down when the video
starts is not taken for the recorder's stuck attack).

Which action a frame gets: ``--labels argmax`` (the default, OpenAI's ``deterministic=True``) the most likely one
of every head; ``--labels sample`` one drawn from the IDM's distribution (:func:`jaxadapter.backbones.idm.sample`,
seeded by ``--seed`` and the video's name, each head keeping its random number ``--hold`` frames on average), so
that the labels carry the actions in the proportions the IDM believes in. An adapter trained on argmax labels
puts almost no mass on the actions the argmax never picks (an IDM that is unsure of a turn labels no turn), and
its CE on true actions explodes where they happen; the sidecar records which.

Resumable and atomic per video: the sidecar and then the ``.jsonl`` are renamed into place once the whole video
is labelled, so a rerun skips what is done and redoes what was interrupted. A video that cannot be read is
named and skipped. Exit status as ``python -m jaxadapter.extract``'s: 0 every video labelled (now or before),
1 some video failed (the summary names it), 2 nothing could be done (an ``error:`` line), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .args import PRECISION_CHOICES, HelpFormatter, at_least, describe, nonneg_int, positive_int
from .cli import run, start

LABEL_CHOICES = ("argmax", "sample")  # how a frame's action is taken from the IDM's distribution (draw_labels)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.label", description=describe(__doc__),
                                 formatter_class=HelpFormatter)
    ap.add_argument("--idm", required=True, help="converted IDM folder (convert_weights.py idm ... --out weights/idm-4x)")
    ap.add_argument("--videos", required=True, help="folder of .mp4 videos (searched recursively)")
    ap.add_argument("--out", default=None, help="where NAME.jsonl go (default: beside each video)")
    ap.add_argument("--precision", default="auto", choices=PRECISION_CHOICES,
                    help="IDM compute precision; auto: bf16 where the machine has bfloat16 units, else fp32")
    ap.add_argument("--tail", default="overlap", choices=("overlap", "short"),
                    help="the last frames: the video's last full window (overlap) or a short window (OpenAI's demo)")
    ap.add_argument("--hop", type=positive_int, default=None,
                    help="frames between windows (default: the IDM's window, end to end as OpenAI's demo); half the window "
                         "labels every frame from the window where it sits in the middle half (twice the IDM calls)")
    ap.add_argument("--labels", default="argmax", choices=LABEL_CHOICES,
                    help="argmax: the most likely action of every head (OpenAI's); sample: drawn from the IDM's distribution")
    ap.add_argument("--hold", type=at_least(1.0), default=1.0,
                    help="with --labels sample: frames a head keeps its random number on average (1: independent draws)")
    ap.add_argument("--seed", type=nonneg_int, default=0, help="with --labels sample: the draws' seed")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

import zlib  # noqa: E402

import numpy as np  # noqa: E402

from .actions import BUTTONS, CAMERA_NULL_BIN, N_CAMERA_BINS, bins_to_camera, camera_to_bins  # noqa: E402
from .backbones import load_idm, resolve_precision  # noqa: E402
from .backbones.idm import predict, sample, windows  # noqa: E402
from .data.contractor import CAMERA_SCALER, KEYBOARD_BUTTON_MAPPING, LABELS_SUFFIX, video_frame_count  # noqa: E402
from .errors import EpisodeError, JaxAdapterError  # noqa: E402
from .utils import atomic_write_bytes, atomic_write_json, progress_bar  # noqa: E402

EXIT_INCOMPLETE = 1
LABELS_FORMAT = 1
UNKNOWN_FIELDS = ("isGuiOpen", "mouse.x", "mouse.y", "ESC", "pickItem", "swapHands", "yaw", "pitch", "position",
                  "inventory", "tick", "hotbar before the first predicted hotbar key")
_KEY_OF = {button: key for key, button in KEYBOARD_BUTTON_MAPPING.items()}  # forward -> key.keyboard.w, ...
_MOUSE_OF = {"attack": 0, "use": 1}


def _camera_counts() -> np.ndarray:
    """Mouse counts per camera bin ``[11]``: the whole count nearest the bin's degrees whose reading falls in the
    bin both with the reader's integer truncation of ``counts * 360/2400`` and without it."""
    out = np.zeros(N_CAMERA_BINS, np.int64)
    cand = np.arange(-400, 401)
    deg = cand * CAMERA_SCALER  # the reader's own product
    ok_trunc = camera_to_bins(np.stack([np.trunc(deg), np.zeros_like(deg)], -1))[:, 0]
    ok_float = camera_to_bins(np.stack([deg, np.zeros_like(deg)], -1))[:, 0]
    want = bins_to_camera(np.stack([np.arange(N_CAMERA_BINS), np.full(N_CAMERA_BINS, CAMERA_NULL_BIN)], -1))[:, 0]
    for b in range(N_CAMERA_BINS):
        fits = np.flatnonzero((ok_trunc == b) & (ok_float == b))
        assert len(fits), f"no mouse count reads back as camera bin {b}"
        out[b] = cand[fits[np.argmin(np.abs(deg[fits] - want[b]))]]
    return out


CAMERA_COUNTS = _camera_counts()


def action_lines(buttons: np.ndarray, camera_bins: np.ndarray) -> list[dict]:
    """Contractor-schema lines for factored actions (``buttons uint8 [T, 20]``, ``camera_bins [T, 2]`` pitch, yaw)."""
    lines, hotbar, prev_keys, prev_mouse = [], 0, [], []
    for i in range(len(buttons)):
        pressed = [BUTTONS[j] for j in np.flatnonzero(buttons[i])]
        keys = [_KEY_OF[b] for b in pressed if b in _KEY_OF]
        mouse = sorted(_MOUSE_OF[b] for b in pressed if b in _MOUSE_OF)
        hot = [int(b.split(".")[1]) for b in pressed if b.startswith("hotbar.")]
        if hot:  # the reader presses hotbar.(h+1) when the field changes: the same key as the one written
            hotbar = max(hot) - 1
        pitch, yaw = (int(c) for c in CAMERA_COUNTS[np.asarray(camera_bins[i], np.int64)])
        lines.append({
            "mouse": {"x": 640.0, "y": 360.0, "dx": float(yaw), "dy": float(pitch), "scaledX": 0.0, "scaledY": 0.0,
                      "dwheel": 0.0, "buttons": mouse,
                      "newButtons": [b for b in mouse if b not in prev_mouse] if i else []},
            "keyboard": {"keys": keys, "newKeys": [k for k in keys if k not in prev_keys], "chars": ""},
            "isGuiOpen": False,
            "hotbar": hotbar,
            "labels": "inferred",
        })
        prev_keys, prev_mouse = keys, mouse
    return lines


def find_unlabelled(videos: Path, out: Path) -> tuple[list[tuple[Path, Path]], int, int]:
    """``[(mp4, jsonl to write)]`` for the videos to label, the count recorded (a ``.jsonl`` beside the video,
    not ours) and the count labelled before (our ``.jsonl`` in ``out``)."""
    todo, recorded, done = [], 0, 0
    out_abs, same = Path(os.path.abspath(out)), os.path.abspath(out) == os.path.abspath(videos)
    for mp4 in sorted(videos.rglob("*.mp4")):
        rel = mp4.relative_to(videos)
        if any(part.startswith(".") for part in rel.parts) or (not same and out_abs in Path(os.path.abspath(mp4)).parents):
            continue  # hidden, or our own link in an output folder inside the videos folder
        target = (out / rel).with_suffix(".jsonl")
        beside = mp4.with_suffix(".jsonl")
        if beside.is_file() and not beside.with_suffix(LABELS_SUFFIX).is_file():
            recorded += 1  # a recording's own actions: never replaced
        elif target.is_file():
            done += 1
        else:
            todo.append((mp4, target))
    return todo, recorded, done


def read_video(mp4: Path, size_hw: tuple[int, int]):
    """Yield RGB frames resized to ``size_hw`` with ``cv2.INTER_LINEAR`` (VPT's ``resize_image``), in order."""
    import cv2

    cap = cv2.VideoCapture(str(mp4))
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            frame = cv2.resize(frame, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_LINEAR)
            yield np.ascontiguousarray(frame[..., ::-1])
    finally:
        cap.release()


def draw_labels(log_probs: dict, labels: str = "argmax", seed: int = 0, hold: float = 1.0, name: str = "") -> dict:
    """The actions of a video's log-probs: the argmax (:func:`jaxadapter.backbones.idm.predict`) or a draw
    (:func:`jaxadapter.backbones.idm.sample`) seeded by ``(seed, crc32(name))``, so that a video's draws do not
    depend on which other videos are labelled or in what order."""
    if labels == "argmax":
        return predict(log_probs)
    if labels != "sample":
        raise ValueError(f"labels must be one of {', '.join(LABEL_CHOICES)}, got {labels!r}")
    return sample(log_probs, np.random.default_rng([seed, zlib.crc32(name.encode())]), hold)


def label_video(model, mp4: Path, target: Path, tail: str = "overlap", progress: bool = True, labels: str = "argmax",
                seed: int = 0, hold: float = 1.0, hop: int | None = None) -> int:
    """Label one video into ``target`` (``.jsonl``) and its sidecar, atomically; returns the frame count.
    The video is decoded window by window (:func:`jaxadapter.backbones.idm.stream_windows`: memory stays at two
    windows, whatever its length); ``labels``, ``seed``, ``hold``: :func:`draw_labels`."""
    total = video_frame_count(mp4)  # an EpisodeError naming the file when it cannot be opened
    with progress_bar(total, desc=mp4.name, unit="frame", leave=False, disable=not progress) as bar:
        log_probs = model.log_probs(read_video(mp4, model.input_size), tail, bar.update, hop)
    if not len(log_probs["buttons"]):
        raise EpisodeError(f"{mp4}: no frame could be decoded (corrupt or truncated video)")
    out = draw_labels(log_probs, labels, seed, hold, mp4.stem)
    n = len(out["buttons"])
    lines = action_lines(out["buttons"], out["camera_bins"])
    target.parent.mkdir(parents=True, exist_ok=True)
    sidecar = {
        "format": LABELS_FORMAT, "labels": "inferred", "by": "idm", "video": mp4.name, "frames": n,
        "idm": {"path": str(model.path), "identity": model.identity, "precision": model.precision,
                "source": model.source},
        "windows": {"size": model.window, "tail": tail, "hop": hop or model.window,
                    "count": len(windows(n, model.window, tail, hop))},
        "actions": {"argmax": True} if labels == "argmax" else {"sample": True, "seed": seed, "hold": hold},
        "unknown": list(UNKNOWN_FIELDS),
    }
    atomic_write_json(target.with_suffix(LABELS_SUFFIX), sidecar)
    atomic_write_bytes(target, "".join(json.dumps(ln, separators=(",", ":")) + "\n" for ln in lines).encode())
    link = target.with_suffix(".mp4")
    if link.resolve() != mp4.resolve() and not link.exists():
        os.symlink(os.path.abspath(mp4), link)  # the output folder pairs video and labels like a recording
    return n


def label_folder(idm_path, videos, out=None, precision: str = "auto", tail: str = "overlap", progress: bool = True,
                 log=print, labels: str = "argmax", seed: int = 0, hold: float = 1.0, hop: int | None = None) -> dict:
    """Label every unlabelled video of a folder; returns ``{"labelled", "before", "recorded", "failed": [...], "ok"}``.
    ``labels``, ``seed``, ``hold``: :func:`draw_labels`; ``hop``: frames between windows (default the IDM's window,
    :func:`jaxadapter.backbones.idm.stream_windows`)."""
    if labels not in LABEL_CHOICES:
        raise EpisodeError(f"labels must be one of {', '.join(LABEL_CHOICES)}, got {labels!r}")
    videos = Path(videos)
    if not videos.is_dir():
        raise EpisodeError(f"{videos}: no such folder of videos")
    out = Path(out) if out is not None else videos
    todo, recorded, done = find_unlabelled(videos, out)
    if not todo and not done:
        raise EpisodeError(f"{videos}: no unlabelled .mp4 video in it" + (f" ({recorded} are recordings)" if recorded else ""))
    model = load_idm(idm_path, resolve_precision(precision)[0]) if todo else None
    if model is not None and hop is not None and not 0 < hop <= model.window:
        raise EpisodeError(f"--hop {hop}: the hop between windows must be 1..{model.window} frames ({idm_path}'s window)")
    labelled, failed = 0, []
    for mp4, target in todo:
        try:
            n = label_video(model, mp4, target, tail, progress, labels, seed, hold, hop)
            labelled += 1
            log(f"{mp4}: {n} frames labelled -> {target}")
        except JaxAdapterError as e:
            failed.append(str(e))
            print(f"skipped: {e}", file=sys.stderr)
    summary = {"labelled": labelled, "before": done, "recorded": recorded, "failed": failed, "ok": not failed}
    log(f"label: {labelled} videos labelled, {done} labelled before, {recorded} recordings left alone, "
        f"{len(failed)} failed -> {out}")
    return summary


def main(argv=None) -> int:
    args = parser().parse_args(argv)

    def go() -> int:
        precision, why = resolve_precision(args.precision)
        if args.precision == "auto":
            print(f"label: precision {precision} ({why})", file=sys.stderr)
        summary = label_folder(args.idm, args.videos, args.out, precision, args.tail, not args.no_progress,
                               labels=args.labels, seed=args.seed, hold=args.hold, hop=args.hop)
        return 0 if summary["ok"] else EXIT_INCOMPLETE

    return run(go)


if __name__ == "__main__":
    raise SystemExit(main())
