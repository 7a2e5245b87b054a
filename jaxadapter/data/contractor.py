"""Read OpenAI's contractor recordings (``NAME.mp4`` + ``NAME.jsonl``) into VPT actions and frames.

The conversion is VPT's public pipeline, re-implemented (``run_inverse_dynamics_model.py``:
``json_action_to_env_action``; ``data_loader.py``: the stuck-attack fix, the hotbar fix, null dropping and the
cursor; ``agent.py``: ``_env_action_to_agent(check_if_null=True)`` and ``resize_image``):

* keyboard key names -> env buttons through :data:`KEYBOARD_BUTTON_MAPPING`; other keys are ignored;
* mouse ``dx``/``dy`` x 360/2400 -> camera degrees (yaw, pitch). VPT writes the product into
  ``np.array([0, 0])``, an *integer* array, so the degrees are truncated towards zero (``|dx| < 7`` counts
  is no turn at all); ``ReaderOptions(truncate_camera=False)`` keeps the fraction instead;
* mouse buttons 0/1/2 -> attack/use/pickItem;
* stuck attack: if line 0 has ``newButtons == [0]`` the attack button is taken as stuck down by the recorder
  and removed from ``buttons`` until a later line has 0 in ``newButtons``;
* hotbar: the scroll wheel is not recorded, so whenever the ``hotbar`` field differs from the previous
  line's (0 before line 0), ``hotbar.<new+1>`` is pressed on that line. Both fixes restart at each file;
* null lines, dropped when ``ReaderOptions.drop_null``: VPT's loader drops a line when
  ``json_action_to_env_action`` calls it null (no mapped key, no mouse motion, no mouse button), and its BC
  step drops it when all 20 policy buttons are off and both camera bins are the null bin 5. ``is_null`` is
  the OR of the two. ESC, pickItem and swapHands are env actions but not policy buttons.

Frames (:func:`iter_episode_frames`): each line has one video frame. While ``isGuiOpen`` a 16x16 arrow cursor
is alpha-blended at ``int(mouse.x * H / 720), int(mouse.y * H / 720)`` of the full-size frame (the recorder
did not capture the cursor), then the frame is resized with ``cv2.INTER_LINEAR`` and turned from BGR to
RGB. (VPT converts to RGB before resizing; the two orders give identical bytes because resizing works per
channel. The cursor is drawn procedurally here, the same size and shape as VPT's PNG.)

Frame/line counts: VPT's data pairs one frame with one line. By default any difference is an
:class:`EpisodeError` that states both counts. ``ReaderOptions(frame_slack=k)`` accepts a difference of up
to ``k`` and drops the unmatched tail (the extra frames, or the extra lines), with both
:func:`load_episode_actions` and :func:`iter_episode_frames` keeping the same rows.

Segments: files are up to 5-minute segments named ``<alias>-<session>-<YYYYMMDD>-<HHMMSS>``. With
``ReaderOptions(join_segments=True)`` segments of one session in one folder are joined in time order into
one episode; a gap of more than :data:`MAX_SEGMENT_GAP_S` between two segments' start times starts a new
episode.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

import jaxadapter.actions as A
from ..errors import EpisodeError

# FFmpeg, inside OpenCV, prints its own lines for a bad video ("[mov,mp4,...] moov atom not found", "[mpeg4 @ ...]
# header damaged") to stderr before our one message says the same with the file's name. OpenCV reads this
# setting once, when the process first touches a video, so it is set here, before any reader or writer runs;
# set OPENCV_FFMPEG_LOGLEVEL yourself (e.g. 16 for FFmpeg's errors) to see them again.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET


KEYBOARD_BUTTON_MAPPING: dict[str, str] = {
    "key.keyboard.escape": "ESC",
    "key.keyboard.s": "back",
    "key.keyboard.q": "drop",
    "key.keyboard.w": "forward",
    **{f"key.keyboard.{i}": f"hotbar.{i}" for i in range(1, 10)},
    "key.keyboard.e": "inventory",
    "key.keyboard.space": "jump",
    "key.keyboard.a": "left",
    "key.keyboard.d": "right",
    "key.keyboard.left.shift": "sneak",
    "key.keyboard.left.control": "sprint",
    "key.keyboard.f": "swapHands",
}
"""VPT's key-name -> env-action table (``run_inverse_dynamics_model.KEYBOARD_BUTTON_MAPPING``)."""

MOUSE_BUTTON_MAPPING: dict[int, str] = {0: "attack", 1: "use", 2: "pickItem"}
CAMERA_SCALER = 360.0 / 2400.0  # mouse counts -> degrees, from MineRL's sensitivity
MINEREC_ORIGINAL_HEIGHT_PX = 720  # mouse x/y are in the 1280x720 recording window's pixels
MAX_SEGMENT_GAP_S = 360.0  # segments are at most 5 minutes; a larger gap between starts is a new recording
SEGMENT_NAME_RE = re.compile(r"^(?P<session>.+)-(?P<date>\d{8})-(?P<time>\d{6})$")

_EXTRA_ENV = ("ESC", "pickItem", "swapHands")
LABELS_SUFFIX = ".labels.json"  # NAME.labels.json beside NAME.jsonl: the actions were inferred (jaxadapter.label)


@dataclass(frozen=True)
class ReaderOptions:
    drop_null: bool = True  # drop the lines VPT's BC pipeline drops
    truncate_camera: bool = True  # VPT's integer truncation of mouse dx/dy*360/2400 (np.array([0,0]) is int)
    join_segments: bool = False  # join consecutive 5-minute segments of one session into one episode
    frame_slack: int = 0  # tolerated |frames - lines| per segment; the unmatched tail is dropped


@dataclass(frozen=True)
class EpisodeFiles:
    name: str  # e.g. the segment stem, or the session prefix when joined
    segments: tuple[tuple[Path, Path], ...]  # (mp4, jsonl) pairs in time order


# ------------------------------------------------------------------------------------ discovery


def _segment_start(stem: str) -> tuple[str, _dt.datetime] | None:
    m = SEGMENT_NAME_RE.match(stem)
    if not m:
        return None
    try:
        t = _dt.datetime.strptime(m["date"] + m["time"], "%Y%m%d%H%M%S")
    except ValueError:
        return None
    return m["session"], t


def find_episodes(root, options: ReaderOptions = ReaderOptions()) -> tuple[list[EpisodeFiles], list[str]]:
    """Find ``NAME.mp4`` + ``NAME.jsonl`` pairs under ``root`` (recursively; hidden entries are skipped).

    Returns the episodes sorted by name and a list of problems (a file without its pair), each a sentence
    naming the file. An episode is named by its stem, or by its path relative to ``root`` when the same
    stem occurs in two folders; joined segments are named by their session prefix (with the first
    segment's date and time added when a session splits into several recordings).
    """
    root = Path(root)
    if not root.exists():
        raise EpisodeError(f"{root}: no such directory")
    if root.is_file():
        raise EpisodeError(f"{root}: is a file; pass the directory that holds the .mp4/.jsonl pairs")
    stems: dict[tuple[Path, str], dict[str, Path]] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for fn in filenames:
            if fn.startswith("."):
                continue
            p = Path(dirpath) / fn
            if p.suffix in (".mp4", ".jsonl"):
                stems.setdefault((p.parent, p.stem), {})[p.suffix] = p
    problems: list[str] = []
    pairs: list[tuple[Path, str, Path, Path]] = []
    for (parent, stem), files in sorted(stems.items()):
        if ".mp4" not in files:
            problems.append(f"{files['.jsonl']}: no {stem}.mp4 beside it; skipped")
        elif ".jsonl" not in files:
            problems.append(f"{files['.mp4']}: no {stem}.jsonl beside it; skipped")
        else:
            pairs.append((parent, stem, files[".mp4"], files[".jsonl"]))

    def label(parent: Path, name: str, dup: bool) -> str:
        if not dup:
            return name
        rel = parent.relative_to(root).as_posix()
        return name if rel == "." else f"{rel}/{name}"

    groups: list[tuple[Path, str, list[tuple[Path, Path]]]] = []
    if options.join_segments:
        sessions: dict[tuple[Path, str], list[tuple[_dt.datetime, str, Path, Path]]] = {}
        for parent, stem, mp4, jsonl in pairs:
            start = _segment_start(stem)
            if start is None:
                groups.append((parent, stem, [(mp4, jsonl)]))
            else:
                sessions.setdefault((parent, start[0]), []).append((start[1], stem, mp4, jsonl))
        for (parent, session), segs in sessions.items():
            segs.sort()
            runs: list[list[tuple[_dt.datetime, str, Path, Path]]] = [[segs[0]]]
            for seg in segs[1:]:
                if (seg[0] - runs[-1][-1][0]).total_seconds() > MAX_SEGMENT_GAP_S:
                    runs.append([seg])
                else:
                    runs[-1].append(seg)
            for run in runs:
                name = session if len(runs) == 1 else f"{session}-{run[0][0]:%Y%m%d-%H%M%S}"
                groups.append((parent, name, [(s[2], s[3]) for s in run]))
    else:
        groups = [(parent, stem, [(mp4, jsonl)]) for parent, stem, mp4, jsonl in pairs]

    counts: dict[str, int] = {}
    for _, name, _ in groups:
        counts[name] = counts.get(name, 0) + 1
    episodes = [EpisodeFiles(label(parent, name, counts[name] > 1), tuple(segs)) for parent, name, segs in groups]
    episodes.sort(key=lambda e: e.name)
    return episodes, problems


# -------------------------------------------------------------------------------------- actions


def _get(obj, path: str, where: str, kinds: tuple, kind_name: str):
    cur = obj
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise EpisodeError(f"{where}: missing field '{path}'")
        cur = cur[part]
    if not isinstance(cur, kinds) or (isinstance(cur, bool) and bool not in kinds):
        raise EpisodeError(f"{where}: field '{path}' must be {kind_name}, got {type(cur).__name__} {cur!r:.40}")
    return cur


def _read_lines(jsonl_path: Path) -> list[dict]:
    try:
        data = jsonl_path.read_bytes()
    except OSError as e:
        raise EpisodeError(f"{jsonl_path}: cannot read: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
        raise EpisodeError(
            f"{jsonl_path}:{line}: not valid UTF-8 (byte 0x{data[e.start]:02x} at column {col}); "
            "a contractor .jsonl is UTF-8 text, one JSON object per line"
        ) from None
    raw = text.split("\n")
    while raw and not raw[-1].strip():  # trailing newline(s)
        raw.pop()
    lines = []
    for i, s in enumerate(raw):
        where = f"{jsonl_path}:{i + 1}"
        if not s.strip():
            raise EpisodeError(f"{where}: empty line (every line must be one JSON object, one per video frame)")
        try:
            obj = json.loads(s)
        except json.JSONDecodeError as e:
            raise EpisodeError(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from None
        if not isinstance(obj, dict):
            raise EpisodeError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        lines.append(obj)
    return lines


@dataclass
class LineContext:
    """What converting a line carries over from the lines before it in its file (both fixes restart at each
    file): the line's 0-based ``index``, whether the attack button is taken as stuck, the previous line's
    ``hotbar`` field. :func:`convert_line` advances it; copy it (``dataclasses.replace``) to convert
    alternatives of one line from the same context (the oracle baseline's draws)."""

    index: int = 0
    attack_is_stuck: bool = False
    last_hotbar: int = 0


@dataclass(frozen=True)
class LineAction:
    """One line converted (before null dropping): ``buttons uint8 [20]``, ``extra uint8 [3]`` (ESC, pickItem,
    swapHands), ``camera`` (pitch, yaw degrees), ``json_null`` (null for ``json_action_to_env_action``), the
    line's ``hotbar`` and ``gui_open`` fields, ``mouse_xy`` (recorder pixels, 0 while no GUI is open)."""

    buttons: np.ndarray
    extra: np.ndarray
    camera: tuple[float, float]
    json_null: bool
    hotbar: int
    gui_open: bool
    mouse_xy: tuple[float, float]


def convert_line(line: dict, context: LineContext, options: ReaderOptions = ReaderOptions(),
                 where: str = "line") -> LineAction:
    """VPT's conversion of one jsonl line (``json_action_to_env_action`` with the stuck-attack and hotbar fixes),
    given what the lines before it in the file left in ``context``, which it advances. ``where`` names the line
    in errors."""
    num = (int, float)
    bidx = A.BUTTON_INDEX
    buttons = np.zeros(A.N_BUTTONS, np.uint8)
    extra = np.zeros(len(_EXTRA_ENV), np.uint8)
    json_null = True
    keys = _get(line, "keyboard.keys", where, (list,), "a list of key names")
    mbuttons = _get(line, "mouse.buttons", where, (list,), "a list of mouse button numbers")
    new_buttons = _get(line, "mouse.newButtons", where, (list,), "a list of mouse button numbers")
    dx = _get(line, "mouse.dx", where, num, "a number")
    dy = _get(line, "mouse.dy", where, num, "a number")
    h = _get(line, "hotbar", where, (int,), "an integer 0..8")
    if not 0 <= h <= 8:
        raise EpisodeError(f"{where}: field 'hotbar' must be 0..8, got {h}")
    if not (np.isfinite(dx) and np.isfinite(dy)):
        raise EpisodeError(f"{where}: mouse dx/dy must be finite, got {dx}, {dy}")
    gui = bool(line.get("isGuiOpen", False))
    mouse_xy = (0.0, 0.0)
    if gui:
        mouse_xy = (float(_get(line, "mouse.x", where, num, "a number")), float(_get(line, "mouse.y", where, num, "a number")))

    if context.index == 0:
        context.attack_is_stuck = new_buttons == [0]
    elif context.attack_is_stuck and 0 in new_buttons:
        context.attack_is_stuck = False
    if context.attack_is_stuck:
        mbuttons = [b for b in mbuttons if b != 0]

    pressed = []
    for j, key in enumerate(keys):
        if not isinstance(key, str):
            raise EpisodeError(f"{where}: keyboard.keys[{j}] must be a key name string, got {key!r:.40}")
        name = KEYBOARD_BUTTON_MAPPING.get(key)
        if name is not None:  # other keys VPT does not use
            pressed.append(name)
    pitch, yaw = dy * CAMERA_SCALER, dx * CAMERA_SCALER
    if options.truncate_camera:
        pitch, yaw = float(int(pitch)), float(int(yaw))
    if dx != 0 or dy != 0:
        json_null = False
    pressed += [name for code, name in MOUSE_BUTTON_MAPPING.items() if code in mbuttons]
    for name in pressed:  # a mapped key or mouse button makes the line non-null for json_action_to_env_action
        json_null = False
        if name in bidx:
            buttons[bidx[name]] = 1
        else:
            extra[_EXTRA_ENV.index(name)] = 1
    if h != context.last_hotbar:
        buttons[bidx[f"hotbar.{h + 1}"]] = 1
    context.last_hotbar = h
    context.index += 1
    return LineAction(buttons, extra, (float(pitch), float(yaw)), json_null, int(h), gui, mouse_xy)


def action_classes(buttons, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(camera_bins [T, 2], button_class [T], camera_class [T], policy_null [T])`` of converted lines'
    ``buttons [T, 20]`` and ``camera [T, 2]`` degrees: VPT's bins and classes, and its BC step's null test (no
    policy button and both camera bins at the null bin)."""
    buttons = np.asarray(buttons, np.uint8)
    bins = A.camera_to_bins(np.asarray(camera, np.float64).reshape(-1, 2))
    policy_null = ~buttons.any(axis=1) & np.all(bins == A.CAMERA_NULL_BIN, axis=1)
    button_class, camera_class = A.factored_to_classes(buttons, bins)
    return bins, button_class, camera_class, policy_null


def _convert(jsonl_path: Path, lines: list[dict], options: ReaderOptions) -> dict[str, np.ndarray]:
    """VPT's per-line conversion (:func:`convert_line`); one row per line."""
    t = len(lines)
    context = LineContext()
    rows = [convert_line(line, context, options, f"{jsonl_path}:{i + 1}") for i, line in enumerate(lines)]
    buttons = np.array([r.buttons for r in rows], np.uint8).reshape(t, A.N_BUTTONS)
    extra = np.array([r.extra for r in rows], np.uint8).reshape(t, len(_EXTRA_ENV))
    camera = np.array([r.camera for r in rows], np.float64).reshape(t, 2)
    json_null = np.array([r.json_null for r in rows], bool).reshape(t)
    bins, button_class, camera_class, policy_null = action_classes(buttons, camera)
    return {
        "buttons": buttons,
        "camera": camera,
        "camera_bins": bins,
        "button_class": button_class,
        "camera_class": camera_class,
        "is_null": json_null | policy_null,
        "esc": extra[:, 0],
        "pick_item": extra[:, 1],
        "swap_hands": extra[:, 2],
        "hotbar": np.array([r.hotbar for r in rows], np.int64).reshape(t),
        "gui_open": np.array([r.gui_open for r in rows], bool).reshape(t),
        "mouse_xy": np.array([r.mouse_xy for r in rows], np.float64).reshape(t, 2),
        "frame": np.arange(t, dtype=np.int64),
    }


def labels_kind(ep: EpisodeFiles) -> str:
    """``"recorded"`` (contractor actions), ``"inferred"`` (every segment labelled by ``python -m jaxadapter.label``,
    which leaves ``NAME.labels.json`` beside ``NAME.jsonl``) or ``"mixed"``."""
    inferred = [jsonl.with_suffix(LABELS_SUFFIX).is_file() for _, jsonl in ep.segments]
    return "inferred" if all(inferred) else ("mixed" if any(inferred) else "recorded")


def read_episode_actions(jsonl_path, options: ReaderOptions = ReaderOptions()) -> dict[str, np.ndarray]:
    """One row per line of one ``.jsonl`` (after the stuck-attack and hotbar fixes, before null dropping).

    Returns ``buttons uint8 [T, 20]``, ``camera float64 [T, 2]`` (pitch, yaw degrees), ``camera_bins int64
    [T, 2]``, ``button_class int64 [T]``, ``camera_class int64 [T]``, ``is_null bool [T]``, and for reference
    ``esc``/``pick_item``/``swap_hands uint8 [T]``, ``hotbar int64 [T]``, ``gui_open bool [T]``,
    ``mouse_xy float64 [T, 2]`` (recorder pixels, 0 while no GUI is open) and ``frame int64 [T]`` (the line's
    0-based index, which is its video frame).
    """
    jsonl_path = Path(jsonl_path)
    return _convert(jsonl_path, _read_lines(jsonl_path), options)


def video_problem(mp4) -> str:
    """Why a video that FFmpeg cannot open is unusable, from its top-level boxes, in a few words.

    An mp4 is a sequence of boxes, each a big-endian 32-bit size (1: a 64-bit size follows; 0: to the end of
    the file) and a 4-letter type (ISO/IEC 14496-12); a playable one starts with ``ftyp`` and holds a
    ``moov`` index. This says what FFmpeg's own log would ("moov atom not found"), which is kept quiet.
    """
    path = Path(mp4)
    try:
        size = path.stat().st_size
        if size < 8:  # not even one box header: the recorder was stopped before it wrote anything
            return "empty: the file has 0 bytes" if size == 0 else f"truncated: the file has only {size} bytes"
        with open(path, "rb") as f:
            if f.read(8)[4:] != b"ftyp":
                return "not an mp4: it does not start with an 'ftyp' box"
            pos, kinds = 0, []
            while pos + 8 <= size:
                f.seek(pos)
                n, kind = struct.unpack(">I4s", f.read(8))
                n = struct.unpack(">Q", f.read(8))[0] if n == 1 else (size - pos if n == 0 else n)
                name = kind.decode("latin-1")
                if n < 8:
                    return f"corrupt: the box at byte {pos} ('{name}') has size {n}"
                if pos + n > size:
                    return f"truncated: its '{name}' box at byte {pos} needs {n} bytes but the file ends {size - pos} bytes later"
                kinds.append(kind)
                pos += n
    except OSError as e:
        return f"cannot read it: {e.strerror or e}"
    if b"moov" not in kinds:
        return "no 'moov' box (the index a player needs; the recording was not finished)"
    return "corrupt (its boxes look whole, but FFmpeg cannot decode them)"


def _cannot_open(mp4: Path) -> EpisodeError:
    return EpisodeError(f"{mp4}: cannot open the video ({video_problem(mp4)})")


def video_frame_count(mp4) -> int:
    """The frame count an mp4's header states; :class:`EpisodeError` if it cannot be opened or states none."""
    import cv2

    mp4 = Path(mp4)
    if not mp4.is_file():
        raise EpisodeError(f"{mp4}: no such file")
    cap = cv2.VideoCapture(str(mp4))
    try:
        if not cap.isOpened():
            raise _cannot_open(mp4)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        cap.release()
    if n <= 0:
        raise EpisodeError(f"{mp4}: the video header reports no frames (corrupt or truncated)")
    return n


def _rows_for_segment(mp4: Path, jsonl: Path, n_lines: int, n_frames: int, options: ReaderOptions) -> int:
    if n_frames == n_lines:
        return n_lines
    diff = abs(n_frames - n_lines)
    if diff <= options.frame_slack:
        return min(n_frames, n_lines)
    more = "more" if n_frames > n_lines else "fewer"
    raise EpisodeError(
        f"{mp4}: the video has {n_frames} frames but {jsonl.name} has {n_lines} lines ({diff} {more} frames "
        f"than lines; recordings pair one frame with one line). --frame-slack {diff} (train.py, python -m "
        "jaxadapter.extract) would drop the unmatched tail instead"
    )


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


def _segment_rows(ep: EpisodeFiles, options: ReaderOptions) -> list[dict[str, np.ndarray]]:
    if not ep.segments:
        raise EpisodeError(f"episode {ep.name}: has no segments")
    parts = []
    for si, (mp4, jsonl) in enumerate(ep.segments):
        rows = read_episode_actions(jsonl, options)
        n = _rows_for_segment(Path(mp4), Path(jsonl), len(rows["frame"]), video_frame_count(Path(mp4)), options)
        rows = {k: v[:n] for k, v in rows.items()}
        rows["segment"] = np.full(n, si, np.int64)
        parts.append(rows)
    return parts


def load_episode_actions(ep: EpisodeFiles, options: ReaderOptions = ReaderOptions()) -> dict[str, np.ndarray]:
    """The rows that go to training: segments concatenated, null rows dropped when ``options.drop_null``.

    Same keys as :func:`read_episode_actions` plus ``segment int64 [T]``; ``frame`` is then the row's frame
    index within its segment. Each video's frame count (from its header) is checked against its lines.
    """
    rows = _concat(_segment_rows(ep, options))
    if options.drop_null:
        keep = ~rows["is_null"]
        rows = {k: v[keep] for k, v in rows.items()}
    return rows


def _make_cursor() -> tuple[np.ndarray, np.ndarray]:
    """A 16x16 arrow pointer (the shape of VPT's ``mouse_cursor_white_16x16.png``), built from row spans.

    Returns ``(bgr uint8 [16, 16, 3], alpha float64 [16, 16, 1])``: white inside, a black one-pixel outline,
    alpha 1 on the arrow and 0 elsewhere.
    """
    # (first, last) filled columns of each row: a right triangle, then the tail going down-right
    spans = [[(0, r)] for r in range(10)] + [[(0, 9)], [(0, 6)], [(0, 6)], [(0, 1), (3, 7)], [(0, 0), (4, 7)], [(5, 7)]]
    shape = np.zeros((16, 16), bool)
    for r, row in enumerate(spans):
        for c0, c1 in row:
            shape[r, c0 : c1 + 1] = True
    pad = np.pad(shape, 1)
    inside = shape & pad[:-2, 1:-1] & pad[2:, 1:-1] & pad[1:-1, :-2] & pad[1:-1, 2:]
    bgr = np.where(inside[..., None], 255, 0).astype(np.uint8).repeat(3, axis=2)
    return bgr, shape[..., None].astype(np.float64)


_CURSOR: tuple[np.ndarray, np.ndarray] | None = None


def cursor_image() -> tuple[np.ndarray, np.ndarray]:
    """The GUI cursor drawn onto frames: ``(bgr uint8 [16, 16, 3], alpha float64 [16, 16, 1])``."""
    global _CURSOR
    if _CURSOR is None:
        _CURSOR = _make_cursor()
    return _CURSOR


def draw_cursor(frame_hw3: np.ndarray, mouse_x: float, mouse_y: float) -> None:
    """Alpha-blend the cursor into ``frame`` in place at the recorder's mouse position, as VPT does.

    The position is ``int(mouse * frame_height / 720)``; the part inside the frame is drawn (VPT would fail on
    a negative position; here the visible part is drawn).
    """
    bgr, alpha = cursor_image()
    h, w = frame_hw3.shape[:2]
    scale = h / MINEREC_ORIGINAL_HEIGHT_PX
    x, y = int(mouse_x * scale), int(mouse_y * scale)
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + bgr.shape[1], w), min(y + bgr.shape[0], h)
    if x1 <= x0 or y1 <= y0:
        return
    a = alpha[y0 - y : y1 - y, x0 - x : x1 - x]
    c = bgr[y0 - y : y1 - y, x0 - x : x1 - x]
    region = frame_hw3[y0:y1, x0:x1]
    region[...] = (region * (1 - a) + c * a).astype(np.uint8)


def iter_episode_frames(
    ep: EpisodeFiles, size: tuple[int, int] | None, options: ReaderOptions = ReaderOptions(), chunk: int = 64
) -> Iterator[np.ndarray]:
    """Decode an episode into ``uint8 RGB [t, H, W, 3]`` chunks aligned 1:1 with :func:`load_episode_actions`.

    ``size`` is ``(H, W)``, or None for the frames as recorded (cursor drawn, RGB, not resized). Chunks hold ``chunk`` frames (the last one fewer) and run across segment
    boundaries. Raises :class:`EpisodeError` naming the file and frame when a video cannot be opened or
    decoded, or when its frame count differs from its line count (beyond ``options.frame_slack``).
    """
    import cv2

    out_h, out_w = (0, 0) if size is None else (int(size[0]), int(size[1]))
    if (size is not None and (out_h <= 0 or out_w <= 0)) or chunk <= 0:
        raise ValueError(f"size must be positive (H, W) and chunk > 0, got size={size}, chunk={chunk}")
    buf: list[np.ndarray] = []
    for si, (mp4, jsonl) in enumerate(ep.segments):
        mp4, jsonl = Path(mp4), Path(jsonl)
        rows = read_episode_actions(jsonl, options)
        n_lines = len(rows["frame"])
        n_frames = video_frame_count(mp4)
        n = _rows_for_segment(mp4, jsonl, n_lines, n_frames, options)
        keep = ~rows["is_null"][:n] if options.drop_null else np.ones(n, bool)
        cap = cv2.VideoCapture(str(mp4))
        try:
            if not cap.isOpened():
                raise _cannot_open(mp4)
            for i in range(n):
                if not keep[i]:
                    ok = cap.grab()  # a dropped row still advances the video
                    frame = None
                else:
                    ok, frame = cap.read()
                if not ok or (keep[i] and (frame is None or frame.ndim != 3 or frame.shape[2] != 3)):
                    raise EpisodeError(
                        f"{mp4}: frame {i}: cannot decode (the video stops or is corrupt after {i} of the "
                        f"{n_frames} frames its header promises; {jsonl.name} has {n_lines} lines)"
                    )
                if frame is None:
                    continue
                if rows["gui_open"][i]:
                    draw_cursor(frame, rows["mouse_xy"][i, 0], rows["mouse_xy"][i, 1])
                small = frame if size is None else cv2.resize(frame, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
                buf.append(cv2.cvtColor(small, cv2.COLOR_BGR2RGB))
                if len(buf) == chunk:
                    yield np.stack(buf)
                    buf = []
            if n_frames == n_lines and cap.grab():
                raise EpisodeError(
                    f"{mp4}: the video decodes to more than {n} frames although its header says {n_frames}; "
                    f"{jsonl.name} has {n_lines} lines"
                )
        finally:
            cap.release()
    if buf:
        yield np.stack(buf)


# ---------------------------------------------------------------------------------------- index


def read_index(path) -> list[str]:
    """An index file ``{"basedir": URL, "relpaths": [...]}`` -> the full URLs of its relpaths, in order.

    The relpaths of OpenAI's indexes name the ``.mp4`` files; each ``.jsonl`` has the same URL with the
    suffix changed. Reading an index needs no network; downloading what it lists does.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise EpisodeError(f"{path}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise EpisodeError(f"{path}: not UTF-8 text; an index is a JSON file") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise EpisodeError(f"{path}:{e.lineno}: not valid JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(obj, dict) or "basedir" not in obj or "relpaths" not in obj:
        raise EpisodeError(f"{path}: an index must be an object with 'basedir' and 'relpaths'")
    base, rel = obj["basedir"], obj["relpaths"]
    if not isinstance(base, str) or not base:
        raise EpisodeError(f"{path}: 'basedir' must be a non-empty string, got {base!r:.60}")
    if not isinstance(rel, list):
        raise EpisodeError(f"{path}: 'relpaths' must be a list, got {type(rel).__name__}")
    for i, r in enumerate(rel):
        if not isinstance(r, str) or not r:
            raise EpisodeError(f"{path}: relpaths[{i}] must be a non-empty string, got {r!r:.60}")
    sep = "" if base.endswith("/") else "/"
    return [base + sep + r.lstrip("/") for r in rel]


def download(urls: list[str], out_dir, timeout: float = 30.0, log=print) -> list[Path]:
    """Fetch each URL and its ``.jsonl`` sibling into ``out_dir`` (atomically; existing files are kept).

    Needs network access; without it an :class:`EpisodeError` says so plainly.
    """
    import urllib.error
    import urllib.parse
    import urllib.request

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for url in urls:
        pair = [url] + ([url[: -len(".mp4")] + ".jsonl"] if url.endswith(".mp4") else [])
        for u in pair:
            dest = out_dir / Path(urllib.parse.urlparse(u).path).name
            if dest.exists():
                continue
            tmp = dest.with_name(f".{dest.name}.part")
            try:
                with urllib.request.urlopen(u, timeout=timeout) as r, open(tmp, "wb") as f:
                    while block := r.read(1 << 20):
                        f.write(block)
            except (urllib.error.URLError, OSError) as e:
                tmp.unlink(missing_ok=True)
                host = urllib.parse.urlparse(u).netloc or u
                reason = getattr(e, "reason", e)
                raise EpisodeError(
                    f"{u}: download failed ({reason}). Downloading recordings needs network access to {host}; "
                    "on a machine without it, fetch the files elsewhere and copy them into the data folder"
                ) from None
            os.replace(tmp, dest)
            written.append(dest)
            log(f"downloaded {dest}")
    return written


def check_folder(root: Path, options: ReaderOptions) -> int:
    """Read every episode under ``root`` (lines and video headers) and print counts and problems.

    Returns the exit code of ``python -m jaxadapter.contractor check``: 1 if an episode was unreadable or a
    file had no pair, else 0; the summary line is printed either way.
    """
    episodes, problems = find_episodes(root, options)
    for p in problems:
        print(f"problem: {p}")
    total = kept = 0
    bad = 0
    for ep in episodes:
        try:
            rows = _concat(_segment_rows(ep, dataclasses.replace(options, drop_null=False)))
        except EpisodeError as e:
            print(f"error: {e}")
            bad += 1
            continue
        n, k = len(rows["is_null"]), int((~rows["is_null"]).sum())
        total, kept = total + n, kept + k
        print(f"{ep.name}: {len(ep.segments)} segment(s), {n} lines, {k} kept ({n - k} null)")
    print(f"{len(episodes)} episode(s): {len(episodes) - bad} readable, {bad} unreadable; {len(problems)} file(s) "
          f"without a pair; {total} lines, {kept} kept")
    return 1 if bad or problems else 0
