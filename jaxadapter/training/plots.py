"""Training curves and the grid's comparison as PNGs, drawn with matplotlib (Agg, no display needed).

:func:`training_curves` (``runs/NAME/<run>/curves.png``): cross-entropy, MAE and accuracy against epoch
for one run: the train loss as it was logged (fractional epochs), validation CE / MAE / accuracy per
epoch over all windows and over the change steps (the target differs from the previous action; thinner
lines), and the class-prior baseline as a dashed line. :func:`comparison` (``runs/NAME/compare.png``): val
CE, val MAE, button accuracy and button accuracy on change steps of every run of a grid, one colour per
backbone, the transformer adapter solid, FiLM dashed, the ablations dotted (the legend's title says so;
the history-only run, the same for every backbone, once in gray); the prior dashed gray, "repeat the
previous action" dotted black and the floor (``oracle``, the player's own odds) dotted green. The train
loss is labelled as what it is: weighted as training weighs it, over sampled draws, not val CE's mean.

Legends sit below the axes so that they never hide a line (the prior line included); the y axes get
4-7 round ticks whatever the range, the epoch axes integer ticks. The figures are built on
``matplotlib.figure.Figure`` with the Agg canvas (no pyplot, so no global state shared between threads or
runs) and written atomically.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import TYPE_CHECKING

from ..utils import atomic_write_bytes

if TYPE_CHECKING:
    from matplotlib.figure import Figure

PRIOR_STYLE = {"color": "0.35", "linestyle": (0, (5, 3)), "linewidth": 1.6, "zorder": 3}
COPY_STYLE = {"color": "black", "linestyle": ":", "linewidth": 1.8, "zorder": 3}
ORACLE_STYLE = {"color": "tab:green", "linestyle": (0, (1, 1.5)), "linewidth": 2.2, "zorder": 3}
SHARED_COLOR = "tab:gray"  # a run that is the same for every backbone
PALETTE = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")


def _finite(v) -> bool:
    try:
        return v is not None and math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _points(xs, ys) -> tuple[list, list]:
    """The (x, y) pairs where both are finite numbers (a NaN epoch is left out, not drawn as a gap)."""
    pairs = [(float(x), float(y)) for x, y in zip(xs, ys) if _finite(x) and _finite(y)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def _style(ax, title: str, ylabel: str, last_epoch: float, legend: bool = True) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.set_title(title, fontsize=11)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, max(last_epoch, 1) * 1.03 + 0.05)  # room for the last marker
    ax.xaxis.set_major_locator(MaxNLocator(nbins=10, integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10], min_n_ticks=4))
    ax.margins(y=0.08)
    ax.grid(True, color="0.9", linewidth=0.8)
    ax.set_axisbelow(True)
    handles, labels = ax.get_legend_handles_labels()
    if not legend:
        return
    if handles:
        ax.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=min(len(handles), 3),
                  frameon=False, fontsize=9)
    else:
        ax.text(0.5, 0.5, "no data yet", transform=ax.transAxes, ha="center", va="center", color="0.4")


def _prior_line(ax, value, label: str = "class prior (val)", style=PRIOR_STYLE) -> None:
    if _finite(value):
        ax.axhline(float(value), label=label, **style)


def _write(fig: Figure, path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    buf = io.BytesIO()
    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=100)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _figure(title: str, n_legend_rows: int, rows: int = 1, cols: int = 2, constrained: bool = True) -> tuple[Figure, list]:
    """A figure of ``rows x cols`` panels with room for legends below them; ``constrained``: matplotlib's
    constrained layout, else fixed margins (for one row of panels whose legends sit below each axis: the
    layout solver costs ~0.4 s a figure, a third of drawing one, and a run's curves are drawn every run)."""
    from matplotlib.figure import Figure  # imported with the first figure (0.3 s): a run need not wait for it

    height = (4.6 + 0.22 * n_legend_rows) * rows
    fig = Figure(figsize=(6 * cols, height), layout="constrained" if constrained else None)
    if not constrained:  # inches: y ticks and label left, title and suptitle above, x label and legend below
        fig.subplots_adjust(left=0.75 / (6 * cols), right=1 - 0.2 / (6 * cols), top=1 - 0.62 / height,
                            bottom=(0.9 + 0.22 * n_legend_rows) / height, wspace=0.2)
    axes = fig.subplots(rows, cols).ravel()
    if title:
        fig.suptitle(title, fontsize=12)
    return fig, list(axes)


def train_loss_label(change_weight: float = 1.0, keyframe_weight: float = 1.0, log_every: int | None = None) -> str:
    """What the train-loss line is, so that nobody reads it against val CE as like for like: the weighted mean
    over the sampled training draws (change steps and keyframes weigh more), one point per ``log_every`` steps
    (None: one per epoch)."""
    weights = [f"{what} x{w:g}" for what, w in (("change steps", change_weight), ("keyframes", keyframe_weight))
               if w != 1]
    each = f"<={log_every}-step means" if log_every else "epoch means"  # <=: the last point of an epoch, its rest
    return f"train loss: sampled draws,\n{', '.join(weights + [each])}"


def training_curves(path, epochs: list[dict], train_points: list[tuple[float, float]] = (), prior: dict | None = None,
                    title: str = "", train_label: str | None = None) -> Path:
    """Train / val CE and val MAE against epoch for one run; returns ``path``.

    ``epochs``: the per-epoch records (``epoch``, ``train_loss``, ``val_ce``, ``val_mae``);
    ``train_points``: ``(fractional epoch, train loss)`` as logged; ``prior``: the class-prior baseline
    (``val_ce``, ``val_mae``) drawn dashed across the axes; ``train_label``: the train loss's legend entry
    (:func:`train_loss_label`, from the run's weights and ``log_every``).
    """
    ep = [e["epoch"] for e in epochs]
    last = max(ep + [1])
    fig, (ce, mae, acc) = _figure(title, 2, cols=3, constrained=False)
    if train_points:
        x, y = _points([p[0] for p in train_points], [p[1] for p in train_points])
        ce.plot(x, y, color="tab:blue", linewidth=1.2, label=train_label or "train loss (as logged)")
    else:
        x, y = _points(ep, [e.get("train_loss") for e in epochs])
        ce.plot(x, y, "o-", color="tab:blue", label=train_label or train_loss_label())
    lines = ((ce, "val_ce", "val CE", "tab:orange"), (mae, "val_mae", "val MAE", "tab:green"),
             (acc, "val_acc_buttons", "buttons", "tab:purple"), (acc, "val_acc_camera", "camera", "tab:brown"))
    for ax, key, label, color in lines:
        x, y = _points(ep, [e.get(key) for e in epochs])
        ax.plot(x, y, "o-", color=color, linewidth=2, label=label, zorder=4)
        x, y = _points(ep, [e.get(key + "_change") for e in epochs])
        ax.plot(x, y, "^:", color=color, linewidth=1.2, label=f"{label}, change steps", zorder=4)
    if prior:
        _prior_line(ce, prior.get("val_ce"))
        _prior_line(mae, prior.get("val_mae"))
    _style(ce, "cross-entropy", "CE (nats)", last)
    _style(mae, "MAE (binary action vectors)", "MAE", last)
    _style(acc, "validation accuracy", "accuracy", last)
    return _write(fig, path)


def comparison(path, summary: dict, title: str = "") -> Path:
    """Val CE and val MAE against epoch for every run of a grid (``summary.json``), baselines dashed.

    Backbones get a colour each (``run["backbone"]``, the table's label); the transformer adapter is drawn
    solid, FiLM dashed, the ablations thinner; the class prior is a gray dashed line. The legend's title says
    so. A run that is another's (``same_as``: the history-only ablation sees no frame, so every backbone's is
    the same run) is drawn once, in gray, labelled with both names.
    """
    colors: dict[str, str] = {}
    twins: dict[str, list[str]] = {}
    for run in summary.get("runs", []):
        if run.get("same_as"):
            twins.setdefault(run["same_as"], []).append(run.get("name", "?"))
    runs = [run for run in summary.get("runs", []) if not run.get("same_as")]
    fig, axes = _figure(title, math.ceil((len(runs) + 2) / 3), rows=2)
    panels = (("val_ce", "validation cross-entropy", "CE (nats)"), ("val_mae", "validation MAE (binary action vectors)", "MAE"),
              ("val_acc_buttons", "button accuracy", "accuracy"),
              ("val_acc_buttons_change", "button accuracy on change steps (copy: 0)", "accuracy"))
    last = 1
    for run in runs:
        label = run.get("name", f"{run['backbone']}-{run['adapter']}")
        if label in twins:  # not one backbone's: no colour of one
            color, label = SHARED_COLOR, f"{label} = {', '.join(twins[label])} (sees no frame)"
        else:
            color = colors.setdefault(run["backbone"], PALETTE[len(colors) % len(PALETTE)])
        ep = [e["epoch"] for e in run["epochs"]]
        last = max([last] + ep)
        ablation = run.get("ablation", "none")
        ablated = ablation != "none"
        style = {"none": "o-", "history-only": "^:", "vision-only": "v-."}.get(ablation, "^:") \
            if run["adapter"] == "transformer" else "s--"
        for ax, (key, _, _) in zip(axes, panels):
            x, y = _points(ep, [e.get(key) for e in run["epochs"]])
            ax.plot(x, y, style, color=color, linewidth=1.2 if ablated else 1.8, markersize=5, label=label, zorder=4)
    for name, style, label in (("prior", PRIOR_STYLE, "class prior"), ("copy", COPY_STYLE, "repeat previous action"),
                               ("oracle", ORACLE_STYLE, "floor: the player's own odds")):
        b = summary.get("baselines", {}).get(name) or {}
        for ax, (key, _, _) in zip(axes, panels):
            _prior_line(ax, b.get(key), label, style)
    for ax, (_, head, ylabel) in zip(axes, panels):
        _style(ax, head, ylabel, last, legend=False)
    handles, labels = axes[0].get_legend_handles_labels()  # every panel draws the same lines: one legend
    key = ("colour: backbone; line style: adapter (transformer solid, FiLM dashed; ablations thinner: "
           "history-only dotted, vision-only dash-dot)" + ("; gray: the same run for every backbone" if twins else ""))
    fig.legend(handles, labels, loc="outside lower center", ncol=4, frameon=False, fontsize=9, title=key,
               title_fontsize=9)
    return _write(fig, path)


__all__ = ["comparison", "train_loss_label", "training_curves"]
