"""jaxadapter.agent and jaxadapter.predict on a tiny random SigLIP-shaped backbone (and VPT for its state)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter import actions
from jaxadapter.agent import Agent, AgentError
from jaxadapter.backbones import load_backbone, siglip, vpt
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.training import adapters
from jaxadapter.training import loop as training
from tests.conftest import rel_err
from tests.test_training import CFG, make_standin

# A 16-d backbone so that the adapter has the shape test_training compiles for.
TINY = siglip.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                 image_size=32, patch_size=16)


def _backbone(folder, cfg=TINY, seed=0):
    save_converted(folder, "siglip", siglip.config_to_dict(cfg), siglip.init(jax.random.PRNGKey(seed), cfg),
                   source={"random_init": True})
    return load_backbone(folder)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("agent")
    bb = _backbone(root / "bb")
    cache = make_standin()  # same shapes as test_training, so the train step is compiled once
    cache.kind, cache.identity = bb.kind, bb.identity
    cache.manifest = {**cache.manifest, "kind": bb.kind, "identity": bb.identity, "backbone_path": str(root / "bb")}
    training.train(cache, root / "run", CFG, log=lambda m: None, last_curves=False)  # no figure: the agent reads none
    return root, bb


def _frames(n, seed=0, size=(48, 40)):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, *size, 3), dtype=np.uint8)


def test_act_returns_env_actions_and_matches_a_direct_computation(trained):
    root, bb = trained
    agent = Agent(root / "bb", root / "run")
    frames = _frames(9)
    got = [agent.act(f) for f in frames]
    assert all(sorted(a) == sorted(actions.ENV_KEYS) for a in got)
    assert all(np.shape(a["camera"]) == (2,) for a in got)
    # replay by hand: the backbone on the raw frames (SigLIP applies its own image processor), padded windows,
    # the agent's own actions as history
    feats = bb.encode(frames)
    run = training.load_run(root / "run")
    acfg, params, (rb, rc) = run["config"].adapter, run["params"], run["ratio"]
    t = acfg.window
    null = actions.binary_vector(*actions.classes_to_factored([0], [60]))[0]
    history = []
    agent.reset()
    forward = jax.jit(lambda p, f, a: adapters.apply(p, acfg, f, a))
    for k, f in enumerate(frames):
        p = agent.predict(f)
        win = [feats[0]] * max(t - 1 - k, 0) + list(feats[max(k - t + 1, 0) : k + 1])
        prev = [null] * max(t - 1 - k, 0) + history[max(k - t + 1, 0) :]
        bl, cl = forward(params, np.stack(win)[None], np.stack(prev)[None].astype(np.float32))
        lb = np.asarray(jax.nn.log_softmax(bl[0] + rb))
        lc = np.asarray(jax.nn.log_softmax(cl[0] + rc))
        assert rel_err(p["button_logp"], lb) <= 1e-5 and rel_err(p["camera_logp"], lc) <= 1e-5
        assert p["button_class"] == int(np.argmax(lb))
        agent.record(p["button_class"], p["camera_class"])
        history.append(actions.binary_vector(*actions.classes_to_factored([p["button_class"]], [p["camera_class"]]))[0])
        env = got[k]
        buttons, _ = actions.classes_to_factored([p["button_class"]], [p["camera_class"]])
        assert [env[b] for b in actions.BUTTONS] == buttons[0].tolist()


def test_reset_and_sampling_are_reproducible(trained):
    root, _ = trained
    frames = _frames(6, seed=1)
    a = Agent(None, root / "run", sample=True, seed=3)  # the backbone folder recorded in run.json
    first = [a.act(f) for f in frames]
    a.reset()
    again = [a.act(f) for f in frames]
    assert json.dumps(first, default=lambda x: x.tolist()) == json.dumps(again, default=lambda x: x.tolist())
    # another agent of the same adapter configuration shares the traced and compiled logits, and nothing else
    b = Agent(None, root / "run", sample=True, seed=3)
    assert b._logits is a._logits and b.stream is not a.stream
    other = [b.act(f) for f in frames]
    assert json.dumps(other, default=lambda x: x.tolist()) == json.dumps(first, default=lambda x: x.tolist())
    # sampling draws from the distribution: over many steps it does not always take the argmax
    a.reset()
    argmax_hits = 0
    for f in _frames(40, seed=4):
        p = a.predict(f)
        argmax_hits += p["button_class"] == int(np.argmax(p["button_logp"]))
        a.record(p["button_class"], p["camera_class"])
    assert argmax_hits < 40


def test_wrong_backbone_is_refused(trained, tmp_path):
    root, _ = trained
    _backbone(tmp_path / "other", seed=1)
    with pytest.raises(AgentError, match=r"but the adapter in .* was trained on features of"):
        Agent(tmp_path / "other", root / "run")
    _backbone(tmp_path / "wide", dataclasses.replace(TINY, hidden_size=32))
    with pytest.raises(AgentError, match="gives 32-d features but the adapter .* was trained on 16-d ones"):
        Agent(tmp_path / "wide", root / "run")
    agent = Agent(root / "bb", root / "run")
    with pytest.raises(AgentError, match=r"frame 0: expected uint8 RGB \[H, W, 3\]"):
        agent.act(np.zeros((8, 8), np.uint8))


def test_the_recorded_backbone_is_found_from_any_folder_and_in_a_moved_copy(trained, tmp_path, monkeypatch):
    """run.json records the backbone folder absolute and relative to the run: found from another current folder,
    found in a copy moved with its weights, and when found nowhere the error names --backbone."""
    root, bb = trained
    monkeypatch.chdir(tmp_path)  # neither the run's nor the backbone's folder
    recorded = json.loads((root / "run" / "run.json").read_text())["backbone"]
    assert recorded["path"] == str((root / "bb").absolute()) and recorded["path_from_run"] == "../bb"
    assert Path(recorded["cache_dir"] or "/").is_absolute()
    assert Agent(None, root / "run").backbone.identity == bb.identity

    moved = tmp_path / "clone"  # the runs and weights cloned elsewhere: the absolute path is someone else's
    shutil.copytree(root / "bb", moved / "bb")
    shutil.copytree(root / "run", moved / "run")
    info = json.loads((moved / "run" / "run.json").read_text())
    info["backbone"]["path"] = "/nonexistent/elsewhere/bb"
    (moved / "run" / "run.json").write_text(json.dumps(info))
    agent = Agent(None, moved / "run")
    assert Path(agent.backbone_path).resolve() == (moved / "bb").resolve()

    shutil.rmtree(moved / "bb")
    with pytest.raises(AgentError) as e:
        Agent(None, moved / "run")
    msg = str(e.value)
    assert "--backbone" in msg and "convert_weights" not in msg and "/nonexistent/elsewhere/bb" in msg
    assert str(moved / "run" / "../bb") in msg and str(moved / "run" / "run.json") in msg


def test_vpt_agent_carries_the_transformer_state(trained, tmp_path):
    """Frame-by-frame features of the agent equal the backbone's whole-episode encoding."""
    root, _ = trained
    # one CNN stack of 8 channels (two, 4 and 8, compile ~1.3 s longer); the same tower as test_readme's
    cfg = dataclasses.replace(vpt.demo_config(), img_shape=(16, 16, 3), impala_chans=(8,), hidsize=16,
                              attention_heads=2, attention_memory_size=8, timesteps=4, n_recurrence_layers=1)
    save_converted(tmp_path / "vpt", "vpt", cfg.to_json(), vpt.init(jax.random.PRNGKey(0), cfg))
    bb = load_backbone(tmp_path / "vpt")
    # the trained 16-d adapter, declared to come from this VPT (the adapter's weights do not matter here)
    shutil.copytree(root / "run", tmp_path / "run")
    rj = json.loads((tmp_path / "run" / "run.json").read_text())
    rj["backbone"].update(kind="vpt", identity=bb.identity, path=str(tmp_path / "vpt"))
    (tmp_path / "run" / "run.json").write_text(json.dumps(rj))
    agent = Agent(tmp_path / "vpt", tmp_path / "run")
    frames = _frames(7, seed=2, size=(16, 16))
    feats = [agent.features(f) for f in frames]
    whole = bb.encode(frames)
    assert rel_err(np.stack(feats), whole) <= 1e-5
    agent.reset()
    assert rel_err(agent.features(frames[0]), whole[0]) <= 1e-5


def test_predict_cli_writes_per_frame_comparison_and_metrics(trained, tmp_path, capsys):
    from jaxadapter import predict
    from jaxadapter.data import contractor, synthetic

    root, _ = trained
    ep = synthetic.write_episode(tmp_path / "data", seed=0, index=0, frames=30)
    mp4, jsonl = ep.segments[0]
    out = tmp_path / "pred.jsonl"
    assert predict.main(["--run", str(root / "run"), "--video", str(mp4), "--jsonl", str(jsonl), "--out", str(out)]) == 0
    rows = contractor.load_episode_actions(ep)
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == len(rows["button_class"]) > 0
    assert [r["true_button_class"] for r in lines] == rows["button_class"].tolist()
    # each prediction names its frame in the video; the frames without one are listed, with the reason
    null = np.flatnonzero(contractor.read_episode_actions(jsonl)["is_null"]).tolist()
    assert 0 < len(null) < 30 and [r["frame"] for r in lines] == [f for f in range(30) if f not in null]
    m = json.loads(out.with_suffix(".metrics.json").read_text())
    assert m["video_frames"] == 30 and m["predicted_frames"] == len(lines) == 30 - len(null)
    assert m["dropped_frames"] == {"null_action": null, "no_action_line": []}
    log = capsys.readouterr().out
    assert f"{len(lines)} of the video's 30 frames; skipped: {len(null)} with a null recorded action" in log
    assert m["all_frames"]["frames"] == len(lines)
    assert m["all_frames"]["ce"] == pytest.approx(np.mean([r["ce"] for r in lines]), rel=1e-9)
    full = [r for r in lines if r["full_window"]]
    assert m["full_windows"]["mae"] == pytest.approx(np.mean([r["abs_err"] for r in full]), rel=1e-9)
    assert "CE" in log
    # without the actions: every frame of the video, the agent's own actions
    out2 = tmp_path / "free.jsonl"
    assert predict.main(["--run", str(root / "run"), "--video", str(mp4), "--out", str(out2)]) == 0
    assert [json.loads(x)["frame"] for x in out2.read_text().splitlines()] == list(range(30))
    assert "(every one of the video's 30 frames)" in capsys.readouterr().out
    # bad input: one line
    assert predict.main(["--run", str(root / "run"), "--video", str(tmp_path / "none.mp4")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.mp4: no such video" in err[0]
    assert predict.main(["--run", str(tmp_path / "norun"), "--video", str(mp4)]) == 2
    assert "not a training run folder" in capsys.readouterr().err


def test_siglip_has_no_zero_shot_action_heads(trained):
    from jaxadapter.errors import BackboneError, JaxAdapterError

    root, bb = trained
    with pytest.raises(BackboneError, match=r"bb: a siglip backbone has no action heads; .* only for VPT backbones"):
        bb.action_log_probs(_frames(2, size=(32, 32)))
    assert issubclass(BackboneError, JaxAdapterError)


def test_a_temperature_samples_and_one_that_would_be_ignored_is_refused(trained):
    root, _ = trained
    assert Agent(None, root / "run", temperature=0.5).sample  # it used to take the argmax without a word
    assert not Agent(None, root / "run").sample and not Agent(None, root / "run", sample=False, temperature=1).sample
    with pytest.raises(AgentError, match=r"temperature=0.5 acts only when sampling, and sample=False takes the argmax"):
        Agent(None, root / "run", sample=False, temperature=0.5)
    with pytest.raises(AgentError, match=r"temperature must be > 0, got 0"):
        Agent(None, root / "run", temperature=0)


def test_the_minerl_loop_an_observation_dict_and_openais_get_action(trained):
    """``obs = env.reset(); while ...: obs, ... = env.step(agent.get_action(obs))`` as with OpenAI's MineRLAgent."""
    from jaxadapter.agent import MineRLAgent, to_env, to_minerl_agent

    root, _ = trained
    frames = _frames(5, seed=2, size=(360, 640))
    obs = [{"pov": f, "inventory": {"dirt": 0}} for f in frames]  # what MineRL's env.step returns
    agent = Agent(None, root / "run")
    by_frame = [agent.act(f) for f in frames]
    agent.reset()
    by_obs = [agent.act(o) for o in obs]
    assert json.dumps(by_obs, default=lambda x: x.tolist()) == json.dumps(by_frame, default=lambda x: x.tolist())
    agent.reset()
    theirs = [agent.get_action(o) for o in obs]
    for ours, got in zip(by_frame, theirs):
        assert list(got) == [*actions.BUTTONS, "camera"]  # 21 keys: no ESC, pickItem, swapHands
        assert all(got[k].shape == (1,) and got[k].dtype == np.int64 for k in actions.BUTTONS)
        assert got["camera"].shape == (1, 2) and got["camera"].dtype == np.float64
        assert {k: v[0].tolist() for k, v in got.items()} == {k: np.asarray(ours[k]).tolist() for k in got}
    with pytest.raises(AgentError, match=r"frame 5: the observation has no 'pov' \(it has 'inventory'\)"):
        agent.get_action({"inventory": {}})
    # OpenAI's agent samples: MineRLAgent does unless told otherwise, as Agent(sample=True) does with its seed
    m, a = MineRLAgent(None, root / "run", seed=5), Agent(None, root / "run", sample=True, seed=5)
    assert m.sample and not MineRLAgent(None, root / "run", sample=False).sample
    drawn = [m.get_action(o) for o in obs]
    assert json.dumps(drawn, default=lambda x: x.tolist()) == json.dumps(
        [to_minerl_agent(a.act(o)) for o in obs], default=lambda x: x.tolist())
    # the same values as act's for every button class and every camera class
    on = next(b for b in range(actions.N_BUTTON_CLASSES) if actions.CAMERA_ON_TABLE[b])
    pairs = [(b, actions.CAMERA_NULL_CLASS) for b in range(actions.N_BUTTON_CLASSES)]
    pairs += [(on, c) for c in range(actions.N_CAMERA_CLASSES)]
    for b, c in pairs:
        env = to_env(b, c)
        got = to_minerl_agent(env)
        assert all(got[k][0] == env[k] for k in actions.BUTTONS) and np.array_equal(got["camera"][0], env["camera"])
