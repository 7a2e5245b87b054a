"""The README's "Python API" snippets run as written, in a folder laid out as ``python train.py`` leaves the
repository: ``weights/demo-vpt-bc`` (the demo's pretrained VPT's name; here a random VPT, smaller than the demo's), ``data/synthetic-demo/`` (the demo's first
second recording, shorter: a validation episode) and ``runs/default/vpt-transformer`` (a run on that backbone, trained here on stand-in
features so that the test takes seconds, not the demo's minutes)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter import actions
from jaxadapter.backbones import load_backbone, vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import contractor, sampling, synthetic
from jaxadapter.training import demo_towers
from jaxadapter.training import loop as training
from jaxadapter.training.config import TrainConfig
from tests.test_train_cli import _train_module
from tests.test_training import CFG, make_standin

ROOT = Path(__file__).resolve().parents[1]


def readme_api() -> tuple[str, list[list[str]]]:
    """The python block of the README's "Python API" section and its shell commands (each an argv)."""
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```(\w+)\n(.*?)```", section, re.S)
    python = [b for lang, b in blocks if lang == "python"]
    shell = [b for lang, b in blocks if lang == "bash"]
    assert len(python) == 1 and shell, "the Python API section holds one python block and a bash block"
    commands = [shlex.split(c) for b in shell for c in b.replace("\\\n", " ").splitlines() if c.strip()]
    return python[0], commands


@pytest.fixture(scope="module")
def demo_layout(tmp_path_factory):
    train = _train_module()
    root = tmp_path_factory.mktemp("readme")
    weights = root / train.DEMO_WEIGHTS / demo_towers.VPT_NAME
    # the demo's VPT shrunk (16x16 frames, one 8-channel CNN stack, one 16-wide layer: test_agent's VPT, so that the
    # two compile the same chunk shapes) so that it compiles in seconds; the snippets take the frame size and
    # feature width from the backbone
    cfg = dataclasses.replace(vpt.demo_config(), img_shape=(16, 16, 3), impala_chans=(8,), hidsize=16,
                              attention_heads=2, attention_memory_size=8, timesteps=4, n_recurrence_layers=1)
    save_converted(weights, "vpt", cfg.to_json(), vpt.init(jax.random.PRNGKey(0), cfg), source={"random_init": True})
    bb = load_backbone(weights)
    ep = synthetic.write_episode(root / train.DEMO_DATA, seed=train.DEMO_SEED, index=1, frames=40)
    cache = make_standin(dim=bb.feature_dim)
    cache.kind, cache.identity = bb.kind, bb.identity
    rel = (train.DEMO_WEIGHTS / demo_towers.VPT_NAME).as_posix()  # as the demo records it: relative to the repository
    cache.manifest = {**cache.manifest, "kind": bb.kind, "identity": bb.identity, "backbone_path": rel}
    here = os.getcwd()
    os.chdir(root)  # the demo trains where its relative weights/ path holds (run.json records it absolute too)
    try:
        # test_training's configuration on its stand-in's shapes, as test_agent and test_bootstrap train it: the same
        # compiled step (a schedule's length is compiled in; one epoch less would compile another)
        training.train(cache, root / "runs" / "default" / "vpt-transformer", CFG, log=lambda m: None,
                       last_curves=False)  # no figure: the snippets and predict read none
    finally:
        os.chdir(here)
    return root, ep


def test_python_api_block_runs_as_written(demo_layout, monkeypatch):
    root, _ = demo_layout
    code, _ = readme_api()
    monkeypatch.chdir(root)
    ns: dict = {}
    exec(compile(code, "README.md (Python API)", "exec"), ns)
    t = len(ns["frames"])
    assert ns["feats"].shape == (t, ns["bb"].feature_dim) and np.isfinite(ns["feats"]).all()
    assert ns["logp"]["buttons"].shape == (t, actions.N_BUTTON_CLASSES)
    assert ns["logp"]["camera"].shape == (t, actions.N_CAMERA_CLASSES)
    np.testing.assert_allclose(np.exp(ns["logp"]["buttons"]).sum(1), 1.0, rtol=1e-4)
    assert sorted(ns["action"]) == sorted(actions.ENV_KEYS)


def _demo_validation_episodes() -> list[str]:
    """The episodes ``python train.py``'s runs validate on (the split of its data, default seed and fraction)."""
    train = _train_module()
    names = [synthetic.segment_names(train.DEMO_SEED, i, train.DEMO_FRAMES, None)[0] for i in range(train.DEMO_EPISODES)]
    defaults = TrainConfig(CFG.adapter)
    return sampling.split_episodes(names, defaults.data.val_fraction, defaults.seed)[1]


def test_predict_command_runs_as_written(demo_layout, monkeypatch, capsys):
    from jaxadapter import predict

    root, ep = demo_layout
    _, commands = readme_api()
    monkeypatch.chdir(root)
    ran = 0
    for argv in commands:
        assert argv[:3] == ["python", "-m", "jaxadapter.predict"], argv
        assert predict.main(argv[3:]) == 0
        ran += 1
        video = Path(argv[argv.index("--video") + 1])
        assert video.resolve() == ep.segments[0][0].resolve()  # the README names the demo's own recording
        assert video.stem in _demo_validation_episodes()  # ... one the demo's runs hold out
        out = root / "runs" / "default" / "vpt-transformer" / "predictions" / f"{video.stem}.jsonl"
        lines = [json.loads(x) for x in out.read_text().splitlines()]
        kept = contractor.load_episode_actions(ep)["frame"].tolist()
        assert [r["frame"] for r in lines] == kept and "true_button_class" in lines[0]
    assert ran and "CE" in capsys.readouterr().out
