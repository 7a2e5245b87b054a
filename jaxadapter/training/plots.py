"""Training curves as a PNG, drawn with OpenCV (no plotting library needed).

:func:`training_curves` draws two panels, cross-entropy and MAE against epoch, for one run: the train
loss as it was logged (fractional epochs), validation CE / MAE per epoch, and the class-prior baseline
as a dashed line. :func:`line_panels` is the general form. Written atomically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..utils import atomic_write_bytes

FONT = cv2.FONT_HERSHEY_SIMPLEX
# BGR
COLORS = {
    "blue": (180, 119, 31),
    "orange": (14, 127, 255),
    "green": (44, 160, 44),
    "red": (40, 39, 214),
    "gray": (127, 127, 127),
    "purple": (189, 103, 148),
}


@dataclass
class Series:
    label: str
    x: list
    y: list
    color: str = "blue"
    dashed: bool = False
    markers: bool = True


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: list = field(default_factory=list)


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not math.isfinite(lo) or not math.isfinite(hi):
        return []
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10 * mag)
    start = math.floor(lo / step) * step
    ticks = []
    v = start
    while v <= hi + step * 1e-6:
        if v >= lo - step * 1e-6:
            ticks.append(round(v, 12))
        v += step
    return ticks


def _fmt(v: float) -> str:
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.2e}"


def _draw_panel(img, box, panel: Panel) -> None:
    x0, y0, x1, y1 = box  # the whole panel area
    left, right, top, bottom = x0 + 70, x1 - 15, y0 + 35, y1 - 50
    cv2.putText(img, panel.title, (left, y0 + 22), FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    xs = [float(v) for s in panel.series for v, w in zip(s.x, s.y) if _finite(w) and _finite(v)]
    ys = [float(w) for s in panel.series for v, w in zip(s.x, s.y) if _finite(w) and _finite(v)]
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    if not xs:
        cv2.putText(img, "no data yet", (left + 20, (top + bottom) // 2), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        return
    xlo, xhi = min(xs + [0.0]), max(xs + [1.0])
    ylo, yhi = min(ys), max(ys)
    pad = 0.08 * (yhi - ylo) if yhi > ylo else 0.1 * max(abs(yhi), 1e-3)
    ylo, yhi = ylo - pad, yhi + pad

    def px(x, y):
        u = left + (x - xlo) / (xhi - xlo) * (right - left)
        v = bottom - (y - ylo) / (yhi - ylo) * (bottom - top)
        return int(round(u)), int(round(v))

    # axes ticks and grid
    span = xhi - xlo
    xticks = [float(t) for t in range(int(math.floor(xlo)), int(math.ceil(xhi)) + 1)] if span <= 12 else _nice_ticks(xlo, xhi, 6)
    for t in xticks:
        u, _ = px(t, ylo)
        cv2.line(img, (u, top), (u, bottom), (230, 230, 230), 1)
        cv2.line(img, (u, bottom), (u, bottom + 5), (0, 0, 0), 1)
        label = f"{int(t)}" if float(t).is_integer() else _fmt(t)
        (tw, _), _ = cv2.getTextSize(label, FONT, 0.45, 1)
        cv2.putText(img, label, (u - tw // 2, bottom + 20), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for t in _nice_ticks(ylo, yhi, 5):
        _, v = px(xlo, t)
        if v < top - 1 or v > bottom + 1:
            continue
        cv2.line(img, (left, v), (right, v), (230, 230, 230), 1)
        cv2.line(img, (left - 5, v), (left, v), (0, 0, 0), 1)
        label = _fmt(t)
        (tw, th), _ = cv2.getTextSize(label, FONT, 0.45, 1)
        cv2.putText(img, label, (left - 8 - tw, v + th // 2), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (right, bottom), (0, 0, 0), 1)
    (tw, _), _ = cv2.getTextSize(panel.xlabel, FONT, 0.5, 1)
    cv2.putText(img, panel.xlabel, ((left + right - tw) // 2, bottom + 42), FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    ylab = np.full((22, bottom - top), 255, np.uint8)
    (tw, _), _ = cv2.getTextSize(panel.ylabel, FONT, 0.5, 1)
    cv2.putText(ylab, panel.ylabel, (max((bottom - top - tw) // 2, 0), 16), FONT, 0.5, 0, 1, cv2.LINE_AA)
    ylab = cv2.rotate(ylab, cv2.ROTATE_90_COUNTERCLOCKWISE)
    region = img[top:bottom, x0 + 2 : x0 + 24]
    np.minimum(region, ylab[:, :, None], out=region)

    # data
    for s in panel.series:
        color = COLORS.get(s.color, (0, 0, 0))
        pts = [px(float(a), float(b)) for a, b in zip(s.x, s.y) if _finite(a) and _finite(b)]
        for p, q in zip(pts[:-1], pts[1:]):
            if s.dashed:
                _dashed(img, p, q, color)
            else:
                cv2.line(img, p, q, color, 2, cv2.LINE_AA)
        if s.markers or len(pts) == 1:
            for p in pts:
                cv2.circle(img, p, 4, color, -1, cv2.LINE_AA)

    # legend
    rows = [s for s in panel.series if any(_finite(v) for v in s.y)]
    if rows:
        width = max(cv2.getTextSize(s.label, FONT, 0.45, 1)[0][0] for s in rows) + 45
        lx, ly = right - width - 8, top + 8
        cv2.rectangle(img, (lx, ly), (lx + width, ly + 20 * len(rows) + 6), (255, 255, 255), -1)
        cv2.rectangle(img, (lx, ly), (lx + width, ly + 20 * len(rows) + 6), (160, 160, 160), 1)
        for i, s in enumerate(rows):
            color = COLORS.get(s.color, (0, 0, 0))
            yy = ly + 15 + 20 * i
            if s.dashed:
                _dashed(img, (lx + 6, yy - 4), (lx + 32, yy - 4), color)
            else:
                cv2.line(img, (lx + 6, yy - 4), (lx + 32, yy - 4), color, 2, cv2.LINE_AA)
            cv2.putText(img, s.label, (lx + 38, yy), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)


def _finite(v) -> bool:
    try:
        return v is not None and math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _dashed(img, p, q, color, dash: int = 8) -> None:
    p, q = np.asarray(p, float), np.asarray(q, float)
    length = float(np.hypot(*(q - p)))
    n = max(int(length // dash), 1)
    for i in range(0, n, 2):
        a = p + (q - p) * (i / n)
        b = p + (q - p) * (min(i + 1, n) / n)
        cv2.line(img, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), color, 2, cv2.LINE_AA)


def line_panels(path, panels: list[Panel], title: str = "", panel_size=(560, 400)) -> Path:
    """Draw ``panels`` side by side into a PNG at ``path`` (atomically); returns the path."""
    w, h = panel_size
    top = 34 if title else 0
    img = np.full((h + top, w * len(panels), 3), 255, np.uint8)
    if title:
        cv2.putText(img, title, (12, 24), FONT, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    for i, panel in enumerate(panels):
        _draw_panel(img, (i * w, top, (i + 1) * w, top + h), panel)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"{path}: could not encode the PNG")
    path = Path(path)
    atomic_write_bytes(path, buf.tobytes())
    return path


def training_curves(path, epochs: list[dict], train_points: list[tuple[float, float]] = (), prior: dict | None = None,
                    title: str = "") -> Path:
    """Train / val CE and val MAE against epoch for one run.

    ``epochs``: the per-epoch records (``epoch``, ``train_loss``, ``val_ce``, ``val_mae``);
    ``train_points``: ``(fractional epoch, train loss)`` as logged; ``prior``: the class-prior baseline
    (``val_ce``, ``val_mae``) drawn dashed across the epochs.
    """
    ep = [e["epoch"] for e in epochs]
    last = max(ep + [1])
    ce = Panel("cross-entropy", "epoch", "CE (nats)")
    if train_points:
        ce.series.append(Series("train loss", [p[0] for p in train_points], [p[1] for p in train_points], "blue", markers=False))
    else:
        ce.series.append(Series("train loss", ep, [e.get("train_loss") for e in epochs], "blue"))
    ce.series.append(Series("val CE", ep, [e.get("val_ce") for e in epochs], "orange"))
    mae = Panel("MAE (binary action vectors)", "epoch", "MAE")
    mae.series.append(Series("val MAE", ep, [e.get("val_mae") for e in epochs], "green"))
    if prior:
        ce.series.append(Series("class prior (val)", [0, last], [prior.get("val_ce")] * 2, "gray", dashed=True, markers=False))
        mae.series.append(Series("class prior (val)", [0, last], [prior.get("val_mae")] * 2, "gray", dashed=True, markers=False))
    return line_panels(path, [ce, mae], title=title)


def comparison(path, summary: dict, title: str = "") -> Path:
    """Val CE and val MAE against epoch for every run of a grid (``summary.json``), baselines dashed.

    Backbones get a colour each; the transformer adapter is drawn solid, FiLM dashed.
    """
    palette = ["blue", "orange", "green", "red", "purple"]
    colors: dict[str, str] = {}
    ce = Panel("validation cross-entropy", "epoch", "CE (nats)")
    mae = Panel("validation MAE (binary action vectors)", "epoch", "MAE")
    last = 1
    for run in summary["runs"]:
        color = colors.setdefault(run["backbone"], palette[len(colors) % len(palette)])
        ep = [e["epoch"] for e in run["epochs"]]
        last = max([last] + ep)
        dashed = run["adapter"] != "transformer"
        label = run.get("name", f"{run['backbone']}-{run['adapter']}")
        ce.series.append(Series(label, ep, [e["val_ce"] for e in run["epochs"]], color, dashed=dashed))
        mae.series.append(Series(label, ep, [e["val_mae"] for e in run["epochs"]], color, dashed=dashed))
    prior = summary.get("baselines", {}).get("prior")
    if prior:
        ce.series.append(Series("class prior", [1, last], [prior["val_ce"]] * 2, "gray", dashed=True, markers=False))
        mae.series.append(Series("class prior", [1, last], [prior["val_mae"]] * 2, "gray", dashed=True, markers=False))
    return line_panels(path, [ce, mae], title=title)
