"""jaxadapter.data.env: the synthetic world as a MineRL-like environment, against the recorder's own run."""

import numpy as np
import pytest

from jaxadapter import actions as A
from jaxadapter.data import contractor as C
from jaxadapter.data import synthetic as S
from jaxadapter.data.env import EnvError, SyntheticEnv
from jaxadapter.errors import JaxAdapterError

# Episode (1, 0) has, in its first 340 frames, a digit key, a scroll-wheel turn, broken blocks and the GUI.
SEED, INDEX, T = 1, 0, 340
STATE_KEYS = ("isGuiOpen", "isGuiInventory", "hotbar", "yaw", "pitch", "xpos", "ypos", "zpos", "tick", "milli",
              "inventory", "serverTick", "serverTickDurationMs", "stats")


def env_actions_of(truth):
    """The scripted player's actions in env-dict form, from the recorder's truth, written out independently of
    jaxadapter.data.env: the reader's key and mouse tables, the camera in degrees, and hotbar.N on the frame
    the hotbar field changes (MineRL has no scroll wheel; digit keys that select nothing new do nothing)."""
    out = []
    for tr, nxt in zip(truth[:-1], truth[1:]):
        a = {k: 0 for k in A.ENV_KEYS}
        for k in tr["keys"]:
            name = C.KEYBOARD_BUTTON_MAPPING.get(k)
            if name is not None and not name.startswith("hotbar."):
                a[name] = 1
        for b in tr["mouse_buttons"]:
            a[C.MOUSE_BUTTON_MAPPING[b]] = 1
        if nxt["hotbar"] != tr["hotbar"]:
            a[f"hotbar.{nxt['hotbar'] + 1}"] = 1
        a["camera"] = np.array([tr["dy"] * C.CAMERA_SCALER, tr["dx"] * C.CAMERA_SCALER])
        out.append(a)
    return out


def expected_pov(frame_bgr, rec):
    f = frame_bgr.copy()
    if rec["isGuiOpen"]:
        C.draw_cursor(f, rec["mouse"]["x"], rec["mouse"]["y"])
    return f[..., ::-1]


@pytest.fixture(scope="module")
def recorded():
    return list(S.simulate_episode(SEED, INDEX, T + 1))


def test_replaying_the_scripted_actions_gives_the_recorded_frames_and_state(recorded):
    frames = [f for f, _, _ in recorded]
    recs = [r for _, r, _ in recorded]
    truth = [t for _, _, t in recorded]
    acts = env_actions_of(truth)
    # the episode exercises every rule that depends on a press or on state
    assert any(t["wheel"] for t in truth[:T]) and any(t["gui_open"] for t in truth[:T])
    assert any(k in S.KEY_DIGITS for t in truth[:T] for k in t["keys"])
    broken = sum(v for k, v in recs[T]["stats"].items() if k.startswith("minecraft.mine_block"))
    assert broken >= 1

    env = SyntheticEnv(seed=SEED, episode_frames=T, index=INDEX)
    blind = SyntheticEnv(seed=SEED, episode_frames=T, index=INDEX, render=False)  # the same world, no pixels
    obs, blind_obs = env.reset(), blind.reset()
    rewards = 0.0
    for i in range(T + 1):
        rec = recs[i]
        assert blind_obs["pov"] is None and blind.frame is None
        assert {k: v for k, v in blind_obs.items() if k != "pov"} == {k: v for k, v in obs.items() if k != "pov"}
        assert blind.state == env.state, f"state {i}, render=False"
        assert np.array_equal(env.frame, frames[i]), f"frame {i}"
        assert obs["pov"].dtype == np.uint8 and obs["pov"].shape == (360, 640, 3)
        assert np.array_equal(obs["pov"], expected_pov(frames[i], rec)), f"pov {i}"
        assert env.state == {k: rec[k] for k in STATE_KEYS}, f"state {i}"
        assert obs["hotbar"] == rec["hotbar"] and obs["isGuiOpen"] == rec["isGuiOpen"]
        held = {}
        for s in rec["inventory"]:
            held[s["type"]] = held.get(s["type"], 0) + s["quantity"]
        assert {k: v for k, v in obs["inventory"].items() if v} == held
        if i == T:
            break
        # the env's own scripted player sees the same state and makes the same choice
        sa = env.scripted_action
        assert {k: v for k, v in sa.items() if k != "camera"} == {k: v for k, v in acts[i].items() if k != "camera"}
        assert np.array_equal(sa["camera"], acts[i]["camera"])
        assert str(blind.scripted_action) == str(sa)
        obs, reward, done, info = env.step(acts[i])
        blind_obs, blind_reward, blind_done, blind_info = blind.step(acts[i])
        assert (blind_reward, blind_done, str(blind_info)) == (reward, done, str(info)), f"step {i}, render=False"
        rewards += reward
        assert done == (i == T - 1) and info["frame"] == i + 1
    assert rewards == broken


def test_deterministic_by_seed_and_reset_restarts():
    rng = np.random.default_rng(0)
    acts = []
    for _ in range(40):
        buttons = (rng.random((1, 20)) < 0.15).astype(np.uint8)
        acts.append(A.factored_to_env(buttons, rng.normal(0, 4, (1, 2)))[0])
    runs = []
    for _ in range(2):
        env = SyntheticEnv(seed=5, episode_frames=40)
        seq = [env.reset()["pov"]] + [env.step(a)[0]["pov"] for a in acts]
        runs.append((seq, env.state))
    assert all(np.array_equal(a, b) for a, b in zip(runs[0][0], runs[1][0])) and runs[0][1] == runs[1][1]
    assert np.array_equal(env.reset()["pov"], runs[0][0][0])
    assert not np.array_equal(SyntheticEnv(seed=6, episode_frames=1).reset()["pov"], runs[0][0][0])
    # the actions did something: the last frame differs from the first
    assert np.abs(runs[0][0][-1].astype(int) - runs[0][0][0]).mean() > 5


def test_camera_degrees_walking_and_walls():
    env = SyntheticEnv(seed=2, episode_frames=300)
    env.reset()
    noop = {k: 0 for k in A.ENV_KEYS} | {"camera": np.zeros(2)}
    yaw0, pitch0 = env.sim.world.yaw, env.sim.world.pitch
    env.step(noop | {"camera": np.array([-3.0, 15.0])})  # pitch, yaw in degrees
    w = env.sim.world
    assert w.yaw == pytest.approx((yaw0 + 15.0) % 360, abs=1e-9) and w.pitch == pytest.approx(pitch0 - 3.0, abs=1e-9)
    # walking forward until a wall: distance accumulates, then the walls hold the player (stuck)
    moved, stuck = [], []
    for _ in range(200):
        _, _, _, info = env.step(noop | {"forward": 1})
        moved.append(info["moved"])
        stuck.append(info["stuck"])
    assert max(moved) == pytest.approx(0.216, rel=1e-9) and sum(moved) > 1.0
    assert any(stuck) and all(m < 0.02 for m, s in zip(moved, stuck) if s)
    # a null step neither moves nor counts as stuck; a frame with nothing going on does not change
    f0 = env.frame
    _, _, _, info = env.step(noop)
    assert info["moved"] == 0.0 and not info["stuck"] and np.array_equal(env.frame, f0)


def test_vpt_style_batched_values_are_the_same_action():
    a = {k: 0 for k in A.ENV_KEYS} | {"forward": 1, "attack": 1, "camera": np.array([1.5, -2.25])}
    b = {k: np.array([v]) for k, v in a.items() if k != "camera"} | {"camera": a["camera"][None], "jump": np.bool_(False)}
    e1, e2 = SyntheticEnv(seed=3, episode_frames=5), SyntheticEnv(seed=3, episode_frames=5)
    e1.reset(), e2.reset()
    for _ in range(5):
        e1.step(a)
        e2.step(b)
    assert np.array_equal(e1.frame, e2.frame) and e1.state == e2.state
    # missing keys are 0 (as in VPT's env2policy): a bare camera only turns
    e3 = SyntheticEnv(seed=3, episode_frames=2)
    e3.reset()
    before = e3.state
    e3.step({"camera": [0.0, 30.0]})
    assert (e3.state["yaw"] - before["yaw"]) % 360 == pytest.approx(30.0, abs=2e-3)
    assert (e3.state["xpos"], e3.state["zpos"], e3.state["hotbar"]) == (before["xpos"], before["zpos"], before["hotbar"])


@pytest.mark.parametrize("action, match", [
    ({"fly": 1}, r"step 0: unknown action key 'fly' \(the keys are ESC, attack"),
    ({"forward": 2}, r"'forward' must be 0 or 1, got 2"),
    ({"forward": 0.5}, r"'forward' must be 0 or 1, got 0.5"),
    ({"attack": np.array([1, 0])}, r"'attack' must be one 0/1 value, got shape \(2,\)"),
    ({"jump": "yes"}, r"'jump' must be 0 or 1"),
    ({"camera": np.zeros(3)}, r"'camera' must have shape \(2,\) \(pitch, yaw degrees\), got \(3,\)"),
    ({"camera": [float("nan"), 0.0]}, r"'camera' must be finite degrees, got \[nan, 0.0\]"),
    ({"camera": [0.0, float("inf")]}, r"'camera' must be finite degrees"),
    ({"camera": "left"}, r"'camera' must be 2 numbers"),
    ([("forward", 1)], r"an action is a dict of MineRL env keys, got a list"),
])
def test_bad_actions_are_refused(action, match):
    env = SyntheticEnv(seed=0, episode_frames=3)
    env.reset()
    with pytest.raises(EnvError, match=match) as e:
        env.step(action)
    assert isinstance(e.value, JaxAdapterError)


def test_calls_out_of_order_and_bad_arguments():
    env = SyntheticEnv(seed=0, episode_frames=1)
    with pytest.raises(EnvError, match=r"step\(\) before reset\(\)"):
        env.step({})
    env.reset()
    assert env.step({})[2] is True
    with pytest.raises(EnvError, match=r"the episode ended after 1 steps; call reset\(\)"):
        env.step({})
    env.reset()
    env.step({})
    for kwargs, what in (({"seed": -1}, "seed"), ({"episode_frames": 0}, "episode_frames"), ({"seed": 1.5}, "seed")):
        with pytest.raises(EnvError, match=f"{what} must be an integer"):
            SyntheticEnv(**kwargs)
