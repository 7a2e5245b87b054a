"""Test helper: write small contractor-format episodes (and broken ones) into a temporary folder.

Import it from any test (pytest puts ``tests/`` on ``sys.path``)::

    from episodes import line, write_episode, write_bad_variants

    ep = write_episode(tmp_path, "alias-0123456789ab-20220715-094908",
                       [line(keys=["key.keyboard.w"]), line(dx=40.0), line()])
    # ep is a jaxadapter.contractor.EpisodeFiles with one (mp4, jsonl) segment; 3 lines, 3 frames

* :func:`line` builds one jsonl record with the full schema (mouse, keyboard, GUI, hotbar, pose, tick, ...).
* :func:`write_episode` writes ``NAME.jsonl`` and a 640x360 20 fps ``NAME.mp4`` (mp4v) with one frame per line
  (or ``n_frames`` frames); frame ``i`` is a flat grey of level :func:`frame_level` ``(i)`` so tests can tell
  frames apart after decoding.
* :func:`write_bad_variants` writes one broken episode per failure the reader must report and returns them.
* :func:`vpt_reference` loads VPT's own conversion functions from a checkout (or bare git dir) of OpenAI's
  Video-Pre-Training repository named by the environment variable ``VPT_REPO``, as an executable reference
  (``None`` when it is unset or holds no such files).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import types
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxadapter.data.contractor import EpisodeFiles

WIDTH, HEIGHT, FPS = 640, 360, 20


def line(
    keys: Sequence[str] = (),
    new_keys: Sequence[str] | None = None,
    buttons: Sequence[int] = (),
    new_buttons: Sequence[int] | None = None,
    dx: float = 0.0,
    dy: float = 0.0,
    hotbar: int = 0,
    gui: bool = False,
    x: float = 640.0,
    y: float = 360.0,
    tick: int = 0,
    **extra,
) -> dict:
    """One jsonl record in the contractor schema. ``new_keys``/``new_buttons`` default to empty lists."""
    rec = {
        "mouse": {
            "x": float(x),
            "y": float(y),
            "dx": dx,
            "dy": dy,
            "scaledX": float(x) - 640.0,
            "scaledY": float(y) - 360.0,
            "dwheel": 0.0,
            "buttons": list(buttons),
            "newButtons": list(new_buttons or []),
        },
        "keyboard": {"keys": list(keys), "newKeys": list(new_keys or []), "chars": ""},
        "isGuiOpen": bool(gui),
        "isGuiInventory": bool(gui),
        "hotbar": int(hotbar),
        "yaw": 0.0,
        "pitch": 0.0,
        "xpos": 0.5,
        "ypos": 64.0,
        "zpos": 0.5,
        "tick": int(tick),
        "milli": 1657878548000 + 50 * int(tick),
        "inventory": [],
        "serverTick": int(tick),
        "serverTickDurationMs": 12.5,
        "stats": {},
    }
    rec.update(extra)
    return rec


def frame_level(i: int) -> int:
    """The grey level of test frame ``i`` (distinct for neighbouring frames, survives mp4 compression)."""
    return 40 + (i * 37) % 180


def write_jsonl(path, lines: Sequence[dict]) -> Path:
    path = Path(path)
    path.write_text("".join(json.dumps(rec) + "\n" for rec in lines), encoding="utf-8")
    return path


def write_video(path, n_frames: int, frames: np.ndarray | None = None) -> Path:
    """A 640x360 20 fps mp4v video of flat grey frames (or the given BGR ``frames [n, 360, 640, 3]``)."""
    import cv2

    path = Path(path)
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    if not vw.isOpened():
        raise RuntimeError(f"cv2.VideoWriter cannot write {path}")
    for i in range(n_frames):
        vw.write(frames[i] if frames is not None else np.full((HEIGHT, WIDTH, 3), frame_level(i), np.uint8))
    vw.release()
    return path


def write_episode(folder, name: str, lines: Sequence[dict], n_frames: int | None = None, frames=None) -> EpisodeFiles:
    """Write ``folder/NAME.jsonl`` and ``folder/NAME.mp4`` (``n_frames`` defaults to one per line)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jsonl = write_jsonl(folder / f"{name}.jsonl", lines)
    mp4 = write_video(folder / f"{name}.mp4", len(lines) if n_frames is None else n_frames, frames)
    return EpisodeFiles(name, ((mp4, jsonl),))


def simple_lines(n: int) -> list[dict]:
    """``n`` non-null lines: forward held, a turn every third line."""
    return [line(keys=["key.keyboard.w"], dx=(60.0 if i % 3 == 0 else 0.0), tick=i) for i in range(n)]


def write_bad_variants(folder, n: int = 6) -> dict[str, EpisodeFiles]:
    """One broken episode per case, each in its own subfolder of ``folder``; keys name the case.

    ``malformed_json`` (line 3 cut short), ``non_utf8`` (a 0xff byte on line 2), ``missing_field`` (line 2 has
    no ``mouse.dx``), ``truncated_mp4`` (the mp4 cut to half its bytes), ``corrupt_mp4`` (not a video at all),
    ``more_lines`` (n + 2 lines, n frames), ``fewer_lines`` (n - 1 lines, n frames), ``off_by_one`` (n + 1
    lines, n frames). Missing pairs are written by :func:`write_unpaired`.
    """
    folder = Path(folder)
    out: dict[str, EpisodeFiles] = {}

    def ep(case: str, lines, n_frames=None) -> EpisodeFiles:
        e = write_episode(folder / case, f"{case.replace('_', '-')}-0123456789ab-20220715-094908", lines, n_frames)
        out[case] = e
        return e

    e = ep("malformed_json", simple_lines(n))
    text = e.segments[0][1].read_text().split("\n")
    text[2] = text[2][: len(text[2]) // 2]
    e.segments[0][1].write_text("\n".join(text))

    e = ep("non_utf8", simple_lines(n))
    raw = e.segments[0][1].read_bytes().split(b"\n")
    raw[1] = raw[1].replace(b'"chars": ""', b'"chars": "\xff"')
    e.segments[0][1].write_bytes(b"\n".join(raw))

    lines = simple_lines(n)
    del lines[1]["mouse"]["dx"]
    ep("missing_field", lines)

    e = ep("truncated_mp4", simple_lines(n))
    data = e.segments[0][0].read_bytes()
    e.segments[0][0].write_bytes(data[: len(data) // 2])

    e = ep("corrupt_mp4", simple_lines(n))
    e.segments[0][0].write_bytes(b"this is not an mp4 file\n" * 50)

    ep("more_lines", simple_lines(n + 2), n_frames=n)
    ep("fewer_lines", simple_lines(n - 1), n_frames=n)
    ep("off_by_one", simple_lines(n + 1), n_frames=n)
    return out


def write_unpaired(folder) -> tuple[Path, Path]:
    """``folder/lonely-video.mp4`` without its jsonl and ``folder/lonely-actions.jsonl`` without its mp4."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mp4 = write_video(folder / "lonely-video.mp4", 2)
    jsonl = write_jsonl(folder / "lonely-actions.jsonl", simple_lines(2))
    return mp4, jsonl


# ------------------------------------------------------------------------------ VPT's own code

def _vpt_source(relpath: str) -> str | None:
    """``relpath`` of OpenAI's repository from ``$VPT_REPO`` (a checkout or a bare git dir); None when unset."""
    if not os.environ.get("VPT_REPO"):
        return None
    repo = Path(os.environ["VPT_REPO"])
    if (repo / relpath).is_file():  # a checkout
        return (repo / relpath).read_text()
    try:  # a bare git directory
        r = subprocess.run(["git", "-C", str(repo), "show", f"HEAD:{relpath}"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def _pick(source: str, names: set[str]) -> ast.Module:
    """The top-level classes, functions and assignments of ``source`` named in ``names``."""
    keep = []
    for node in ast.parse(source).body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)) and node.name in names:
            keep.append(node)
        elif isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id in names for t in node.targets):
            keep.append(node)
    return ast.Module(body=keep, type_ignores=[])


def _gym3_stubs():
    class TensorType:
        def __init__(self, shape, eltype):
            self.shape, self.eltype = tuple(shape), eltype
            self.size = int(np.prod(self.shape))

    class Discrete:
        def __init__(self, n):
            self.n = n

    class DictType(dict):
        def __init__(self, **kw):
            super().__init__(kw)

    return TensorType, Discrete, DictType


def _attr_stub():
    import dataclasses

    def s(auto_attribs=True):
        return dataclasses.dataclass

    def ib(default=None, validator=None):
        return dataclasses.field(default=default)

    return types.SimpleNamespace(s=s, ib=ib, validators=types.SimpleNamespace(in_=lambda options: None))


_VPT_CACHE: dict = {}


def vpt_reference():
    """VPT's ``Buttons``, ``CameraQuantizer``, ``CameraHierarchicalMapping`` and ``json_action_to_env_action``.

    Executed from the mirror's source text (only those definitions, with tiny stand-ins for ``attr`` and
    ``gym3.types``), so tests can compare against the original code. ``None`` without ``$VPT_REPO``.
    """
    if "ns" in _VPT_CACHE:
        return _VPT_CACHE["ns"]
    import abc
    import itertools
    from collections import OrderedDict

    ns = None
    src_actions = _vpt_source("lib/actions.py")
    src_mapping = _vpt_source("lib/action_mapping.py")
    src_idm = _vpt_source("run_inverse_dynamics_model.py")
    if src_actions and src_mapping and src_idm:
        g: dict = {"np": np, "attr": _attr_stub(), "__name__": __name__}
        exec(compile(_pick(src_actions, {"Buttons", "QuantizationScheme", "CameraQuantizer"}), "lib/actions.py", "exec"), g)
        TensorType, Discrete, DictType = _gym3_stubs()
        g.update(abc=abc, itertools=itertools, OrderedDict=OrderedDict, Dict=dict, List=list,
                 TensorType=TensorType, Discrete=Discrete, DictType=DictType)
        exec(compile(_pick(src_mapping, {"ActionMapping", "CameraHierarchicalMapping"}), "lib/action_mapping.py", "exec"), g)
        names = {"KEYBOARD_BUTTON_MAPPING", "NOOP_ACTION", "CAMERA_SCALER", "json_action_to_env_action"}
        exec(compile(_pick(src_idm, names), "run_inverse_dynamics_model.py", "exec"), g)
        ns = types.SimpleNamespace(
            Buttons=g["Buttons"],
            quantizer=g["CameraQuantizer"](camera_maxval=10, camera_binsize=2, quantization_scheme="mu_law", mu=10),
            mapping=g["CameraHierarchicalMapping"](n_camera_bins=11),
            json_action_to_env_action=g["json_action_to_env_action"],
            KEYBOARD_BUTTON_MAPPING=g["KEYBOARD_BUTTON_MAPPING"],
        )
    _VPT_CACHE["ns"] = ns
    return ns
