"""The figures say what their lines are: compare.png's legend keys colour to backbone and line style to
adapter and draws a run shared by the backbones once; curves.png's train loss says it is weighted."""

from __future__ import annotations

import json

import pytest

from jaxadapter.training import loop, plots
from jaxadapter.training.adapters import TransformerAdapterConfig
from jaxadapter.training.config import AntiCopyConfig, TrainConfig


@pytest.fixture
def drawn(monkeypatch):
    """The figures the plotting functions make, kept instead of written."""
    figures = []
    monkeypatch.setattr(plots, "_write", lambda fig, path: figures.append(fig) or path)
    return figures


def _run(name, backbone, adapter="transformer", ablation="none", **extra):
    epochs = [{"epoch": e, "val_ce": 2.0 - 0.1 * e, "val_mae": 0.1, "val_acc_buttons": 0.5,
               "val_acc_buttons_change": 0.2} for e in (1, 2)]
    return {"name": name, "backbone": backbone, "adapter": adapter, "ablation": ablation, "epochs": epochs, **extra}


def test_compare_keys_colour_and_line_style_and_draws_a_shared_run_once(drawn, tmp_path):
    shared = _run("vpt-transformer-history-only", "vpt", ablation="history-only")
    summary = {"runs": [_run("vpt-transformer", "vpt"), _run("vpt-film", "vpt", "film"), shared,
                        _run("siglip-transformer", "siglip"),
                        {**shared, "backbone": "siglip", "name": "siglip-transformer-history-only",
                         "same_as": "vpt-transformer-history-only"}],
               "baselines": {"prior": {"val_ce": 2.5}}}
    plots.comparison(tmp_path / "compare.png", summary)
    (fig,) = drawn
    (legend,) = fig.legends
    assert legend.get_title().get_text().startswith("colour: backbone; line style: adapter (transformer solid, FiLM dashed")
    for ax in fig.axes:  # each panel: 4 runs, not 5 (and the prior where it has a value)
        runs = [line for line in ax.get_lines() if line.get_label() != "class prior"]
        assert len(runs) == 4, [line.get_label() for line in runs]
        (blind,) = [line for line in runs if "history-only" in line.get_label()]
        assert blind.get_label() == ("vpt-transformer-history-only = siglip-transformer-history-only "
                                     "(sees no frame)")
        assert blind.get_color() == plots.SHARED_COLOR  # not the colour of the vpt runs
        colors = {line.get_label(): line.get_color() for line in runs}
        assert colors["vpt-transformer"] == colors["vpt-film"] != colors["siglip-transformer"]


def test_curves_say_the_train_loss_is_weighted(drawn, tmp_path):
    cfg = TrainConfig(TransformerAdapterConfig(feature_dim=8), anti_copy=AntiCopyConfig(change_weight=2.0),
                      log_every=25)
    run = tmp_path / "run"
    run.mkdir()
    (run / loop.RUN_JSON).write_text(json.dumps({"train_config": cfg.to_dict(), "backbone": {"label": "vpt"}}))
    lines = [{"kind": "train", "epoch": 1, "step": s, "epoch_frac": s / 50, "loss": 1.0} for s in (25, 50)]
    lines.append({"kind": "epoch", "epoch": 1, "train_loss": 1.0, "val_ce": 2.0, "val_mae": 0.1})
    (run / loop.METRICS).write_text("".join(json.dumps(x) + "\n" for x in lines))
    loop.draw_curves(run)
    train = [line for line in drawn[0].axes[0].get_lines() if line.get_label().startswith("train loss")]
    assert [line.get_label() for line in train] == [
        "train loss: sampled draws,\nchange steps x2, <=25-step means"]
    assert plots.train_loss_label() == "train loss: sampled draws,\nepoch means"
    assert plots.train_loss_label(2, 5, 10) == "train loss: sampled draws,\nchange steps x2, keyframes x5, <=10-step means"
