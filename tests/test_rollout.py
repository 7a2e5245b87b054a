"""jaxadapter.rollout: a small trained agent plays the synthetic world against the scripted, random and null agents."""

import json
import shutil
import time

import cv2
import numpy as np
import pytest

from jaxadapter import actions as A
from jaxadapter import rollout as R
from jaxadapter.backbones import pixels
from jaxadapter.data import synthetic as S
from jaxadapter.data.env import SyntheticEnv
from jaxadapter.data.extract import extract
from jaxadapter.data.features import open_cache
from jaxadapter.errors import EnvError
from jaxadapter.training import adapters
from jaxadapter.training import loop as training

# a small run: 8 synthetic episodes of seed 0 (7 to train on, 1 to validate), the pixels backbone (8 x 8 cells of RGB,
# 192-d as the demo tower, but no network to compile, nor a Pillow resize and a tower to run on each frame; an agent
# on a SigLIP tower is test_agent.py's), a small transformer adapter. 300 frames an episode: with 400, 2 of 8 adapter
# seeds broke no block in the rollouts below; with 200 the button margin fell to +0.019 .. +0.065 (4 seeds)
EPISODES, FRAMES = 8, 300
CFG = training.TrainConfig(
    adapters.TransformerAdapterConfig(feature_dim=3 * 8 * 8, window=8, width=64, depth=1, heads=2),
    data=training.DataConfig(batch=64, val_fraction=1 / EPISODES), epochs=4, seed=2,
)
WORLDS = 5  # the agent's rollouts: worlds 1000..1004, 300 steps each
SHORT = 40  # steps per world of the replays (past the agent's 8-frame window)


# the agent's sampling temperature, as README "Playing"'s sweep chose it: colder it holds still (no block broken),
# hotter its button agreement falls to the random agent's
TEMPERATURE = 0.5


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("rollout")
    S.write_dataset(root / "data", EPISODES, FRAMES, seed=0, progress=False, workers=2)  # the same bytes as one writer
    pixels.save_folder(root / "bb", (8, 8))
    extract(root / "bb", root / "data", root / "cache", progress=False, log=quiet)
    training.train(open_cache(root / "cache"), root / "run", CFG, log=quiet, last_curves=False)  # no curves.png: rollouts need none
    return root


@pytest.fixture(scope="module")
def played(trained):
    return R.run_rollouts(trained / "run", episodes=WORLDS, frames=300, seed=1000, temperature=TEMPERATURE, log=quiet)


def test_summary_shape_and_the_trained_agent_beats_random_and_null(trained, played):
    on_disk = json.loads((trained / "run" / "rollouts" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(played))
    assert list(on_disk) == ["episodes", "frames", "seed", "agent", "baselines", "per_episode"]
    assert (on_disk["episodes"], on_disk["frames"], on_disk["seed"]) == (WORLDS, 300, 1000)
    assert set(on_disk["baselines"]) == {"scripted", "random", "null"}
    assert [e["seed"] for e in on_disk["per_episode"]] == list(range(1000, 1000 + WORLDS))
    for e in on_disk["per_episode"]:
        assert set(e) == {"seed", "agent", "scripted", "random", "null"}
        assert all(list(e[p]) == list(R.SCORES) for p in R.POLICIES)
    mean = np.mean([e["agent"]["distance"] for e in on_disk["per_episode"]])
    assert on_disk["agent"]["distance"] == pytest.approx(mean, rel=1e-12)

    agent, base = played["agent"], played["baselines"]
    scripted, rand, null = base["scripted"], base["random"], base["null"]
    assert scripted["agreement_buttons"] == scripted["agreement_camera"] == 1.0
    assert null["blocks_broken"] == null["distance"] == null["gui_fraction"] == 0.0
    assert scripted["blocks_broken"] >= 1 and scripted["distance"] > 10
    # measured (5 worlds x 300 steps, temperature 0.5), with this adapter's seed 2: blocks broken agent 2.6 (13, in 3
    # of the 5 worlds), random and null 0; button-class agreement agent 0.248, random 0.132, null 0.037; camera-class
    # agreement agent 0.109, random 0.049, null 0.056 (the scripted player mostly turns towards a target it has
    # chosen). Seeds 0, 1, 3, 4, 5: blocks 2.2, 1.0, 0.8, 0.8, 0.4; buttons +0.085 .. +0.218 over the better of random
    # and null, camera +0.023 .. +0.092. Five worlds since the first three are hard on camera agreement: on those
    # alone the agent fell below the null agent on 2 of the 6 seeds.
    assert agent["blocks_broken"] > max(rand["blocks_broken"], null["blocks_broken"])
    assert agent["agreement_buttons"] >= max(rand["agreement_buttons"], null["agreement_buttons"]) + 0.03
    assert agent["agreement_camera"] > max(rand["agreement_camera"], null["agreement_camera"])


def test_scripted_scores_count_what_the_recorder_records():
    """The scripted player in the env is the recorded episode: its scores from the recorder's own lines."""
    t = 200
    recs = [r for _, r, _ in S.simulate_episode(1003, 0, t + 1, render=False)]
    got = R.play(SyntheticEnv(seed=1003, episode_frames=t), R.ScriptedPolicy(), 1003)
    mined = {k: v for k, v in recs[t]["stats"].items() if k.startswith("minecraft.mine_block")}
    assert got["blocks_broken"] == sum(mined.values())
    targets = ("oak_log", "coal_ore", "iron_ore", "diamond_ore")
    assert got["items_collected"] == sum(v for k, v in mined.items() if k.rsplit(".", 1)[1] in targets)
    path = sum(np.hypot(b["xpos"] - a["xpos"], b["zpos"] - a["zpos"]) for a, b in zip(recs[:-1], recs[1:t + 1]))
    assert got["distance"] == pytest.approx(path, abs=2e-4 * t)  # the lines round positions to 1e-4
    assert got["gui_fraction"] == np.mean([r["isGuiOpen"] for r in recs[:t]])
    assert got["agreement_buttons"] == got["agreement_camera"] == 1.0


@pytest.fixture(scope="module")
def short(trained, tmp_path_factory):
    """Worlds 1000 and 1001 for 40 steps each, played through by one agent: what the replays below must score."""
    out = tmp_path_factory.mktemp("short")
    return R.run_rollouts(trained / "run", 2, SHORT, 1000, TEMPERATURE, log=quiet, out_dir=out)


def test_rollouts_are_reproducible_by_seed(trained, short):
    """An episode's scores depend on its seed only (not on the episodes played before it in the process)."""
    sampled = R.AgentPolicy(_agent(trained, sample=True, temperature=TEMPERATURE))  # world 1001 first, not second
    assert R.play(SyntheticEnv(seed=1001, episode_frames=SHORT), sampled, 1001) == short["per_episode"][1]["agent"]
    run = json.loads((trained / "run" / "run.json").read_text())
    rand = R.RandomPolicy(*R.training_prior(trained / "run", run))
    assert R.play(SyntheticEnv(seed=1001, episode_frames=SHORT), rand, 1001) == short["per_episode"][1]["random"]
    argmax = [R.play(SyntheticEnv(seed=1002, episode_frames=SHORT), R.AgentPolicy(_agent(trained)), 1002) for _ in range(2)]
    assert argmax[0] == argmax[1]


def _agent(trained, **kw):
    from jaxadapter.agent import Agent

    return Agent(None, trained / "run", **kw)


def test_random_agent_draws_from_the_training_prior(trained):
    lb, lc = R.training_prior(trained / "run", json.loads((trained / "run" / "run.json").read_text()))
    cache = open_cache(trained / "cache")
    train_names = set(json.loads((trained / "run" / "run.json").read_text())["split"]["train"])
    counts = np.zeros(A.N_BUTTON_CLASSES)
    for e in cache.episodes:
        if e.name in train_names:
            np.add.at(counts, np.asarray(e.button_class[CFG.window - 1 :], np.int64), 1)
    assert int(np.argmax(lb)) == int(np.argmax(counts))
    seen = counts > 0
    assert np.allclose(np.exp(lb)[seen] / np.exp(lb)[seen].sum(), counts[seen] / counts.sum(), rtol=1e-5)
    pol = R.RandomPolicy(lb, lc)
    pol.reset(7)
    drawn = np.array([R.policy_classes(pol.act({}, {}))[0] for _ in range(3000)])
    for c in np.argsort(-counts)[:3]:
        p = float(np.exp(lb[c]))
        assert abs((drawn == c).mean() - p) < 4 * np.sqrt(p * (1 - p) / 3000), c


def test_video_and_command_line(trained, capsys):
    run = trained / "run"
    assert R.main(["--run", str(run), "--episodes", "1", "--frames", "30", "--seed", "1005", "--video"]) == 0
    out = capsys.readouterr().out
    assert "policy" in out and "scripted" in out and "summary:" in out
    mp4 = run / "rollouts" / "seed-1005.mp4"
    cap = cv2.VideoCapture(str(mp4))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    assert len(frames) == 30 and frames[0].shape == (360, 640, 3)
    assert not list((run / "rollouts").glob(".*partial*"))
    raw = cv2.cvtColor(SyntheticEnv(seed=1005, episode_frames=1).reset()["pov"], cv2.COLOR_RGB2BGR)
    diff = np.abs(frames[0].astype(int) - raw).mean(axis=2)
    assert diff[:50].mean() > 3 * max(diff[100:250, :250].mean(), 0.5)  # the text lines at the top are drawn
    # errors: one line, exit 2
    assert R.main(["--run", str(trained / "nope"), "--frames", "5"]) == 2
    assert "not a training run folder" in capsys.readouterr().err
    assert R.main(["--run", str(run), "--episodes", "1", "--frames", "5", "--seed", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rollout world seed 0 is the run's recorded episode" in err[0]
    with pytest.raises(SystemExit):
        R.main(["--run", str(run), "--episodes", "0"])
    with pytest.raises(EnvError, match="temperature must be > 0"):
        R.run_rollouts(run, 1, 5, temperature=0.0)


def test_online_player_plays_in_order_says_a_failure_and_stops_when_closed(trained, tmp_path):
    """OnlinePlayer: a run's rollouts as run_rollouts plays them, ablations skipped; a failed run's error comes
    back at the next add() (not after the grid); close() ends a rollout at its next step."""
    shutil.copytree(trained / "run", tmp_path / "run", ignore=shutil.ignore_patterns("rollouts"))
    runs = [{"name": "run", "ablation": "none", "epochs": [{"val_ce": 1.0, "val_mae": 0.1}]},
            {"name": "run-vision-only", "ablation": "vision-only"}]
    summary = {"runs": runs}
    with R.OnlinePlayer(tmp_path, 1, 30, seed=1001, temperature=TEMPERATURE, log=quiet) as player:
        for r in runs:
            player.add(r)
        table = player.table(summary)
    alone = R.run_rollouts(tmp_path / "run", 1, 30, 1001, TEMPERATURE, log=quiet, out_dir=tmp_path / "alone")
    assert runs[0]["rollouts"]["agent"] == alone["agent"]  # the same world and sampler seed
    assert "rollouts" not in runs[1] and table.splitlines()[2].startswith("run ")
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads(json.dumps(summary))

    with R.OnlinePlayer(tmp_path, 1, 5, log=quiet) as player:
        player.add({"name": "nosuch", "ablation": "none"})
        deadline = time.monotonic() + 60
        while player.error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        with pytest.raises(training.TrainError, match="not a training run folder"):
            player.add(runs[0])

    shutil.rmtree(tmp_path / "run" / "rollouts")
    player = R.OnlinePlayer(tmp_path, 1, 100_000, log=quiet)  # would play for many minutes
    player.add(runs[0])
    time.sleep(0.5)  # the agent is loading or playing
    t0 = time.perf_counter()
    player.close()
    assert time.perf_counter() - t0 < 30 and not player._thread.is_alive() and player.error is None
    assert not (tmp_path / "run" / "rollouts" / "summary.json").exists()  # stopped, so nothing written


def test_an_interrupted_rollout_keeps_its_finished_episodes(trained, short, tmp_path, monkeypatch):
    """Stopped in its second episode, the same rollouts run again play only that one, and score as if never
    stopped; another checkpoint (another adapter) plays everything again (stopped once it has started: its first
    play is the agent's first world)."""
    import threading

    stop = threading.Event()
    out = tmp_path / "out"

    def stop_after_the_first(msg):
        if "rollout seed 1000:" in msg:
            stop.set()

    with pytest.raises(R.Stopped):
        R.run_rollouts(trained / "run", 2, SHORT, 1000, TEMPERATURE, log=stop_after_the_first, out_dir=out, stop=stop)
    assert not (out / "summary.json").exists()
    real, played_now = R.play, []

    def counted(env, policy, seed, *a, **kw):
        played_now.append((type(policy).__name__, seed))
        return real(env, policy, seed, *a, **kw)

    monkeypatch.setattr(R, "play", counted)
    again = R.run_rollouts(trained / "run", 2, SHORT, 1000, TEMPERATURE, log=quiet, out_dir=out)
    assert {seed for _, seed in played_now} == {1001} and len(played_now) == 4
    assert again["per_episode"] == json.loads(json.dumps(short["per_episode"]))

    played_now.clear()
    R.run_rollouts(trained / "run", 2, SHORT, 1000, TEMPERATURE, log=quiet, out_dir=out)  # finished: nothing to play
    assert played_now == []
    shutil.copytree(trained / "run", tmp_path / "retrained", ignore=shutil.ignore_patterns("rollouts"))
    ck = tmp_path / "retrained" / training.CHECKPOINT
    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(ck), framework="numpy") as f:  # another adapter: one weight changed
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    first = sorted(k for k in tensors if tensors[k].dtype.kind == "f")[0]
    tensors[first] = tensors[first] + np.asarray(1e-3, tensors[first].dtype)
    save_file(tensors, str(ck), metadata=meta)
    shutil.copytree(out, tmp_path / "retrained" / "rollouts")
    stop.clear()

    def stopped_once_it_plays(env, policy, seed, *a, **kw):  # it plays again (counted): no need to play it out
        stop.set()
        return counted(env, policy, seed, *a, **kw)

    monkeypatch.setattr(R, "play", stopped_once_it_plays)
    with pytest.raises(R.Stopped):
        R.run_rollouts(tmp_path / "retrained", 1, SHORT, 1000, TEMPERATURE, log=quiet, stop=stop)
    assert played_now == [("AgentPolicy", 1000)]
