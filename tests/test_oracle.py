"""The floor (jaxadapter.training.oracle): the scripted player's own distribution at each validation target."""

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from jaxadapter.actions import CAMERA_ON_TABLE
from jaxadapter.data import contractor, sampling, synthetic
from jaxadapter.training import oracle

FRAMES = 60
WINDOW = 4


class StatePlayer(synthetic.Player):
    """Decides from the world's state alone: the next action is a function of the state."""

    def decide(self, w, rays):
        t = w.tick % 6
        if t == 0:
            return synthetic.Intent(keys=frozenset({synthetic.KEY_W}))
        if t == 1:
            return synthetic.Intent(keys=frozenset({synthetic.KEY_W}), dx=100)
        if t == 2:
            return synthetic.Intent(buttons=frozenset({0}), dy=-60)
        if t == 3:
            return synthetic.Intent()  # null: the reader drops it
        if t == 4:  # a digit key: the reader also infers a hotbar press on the next line, from the state
            return synthetic.Intent(keys=frozenset({synthetic.KEY_DIGITS[(w.hotbar + 1) % 9]}))
        return synthetic.Intent(keys=frozenset({synthetic.KEY_SPACE, synthetic.KEY_W}))


P_ATTACK, P_TURN = 0.3, 0.4


class CoinPlayer(synthetic.Player):
    """Two independent coins a frame: attack (else forward) and turn (else not); its distribution is known."""

    def decide(self, w, rays):
        attack = self.rng.random() < P_ATTACK
        turn = self.rng.random() < P_TURN
        return synthetic.Intent(keys=frozenset() if attack else frozenset({synthetic.KEY_W}),
                                buttons=frozenset({0}) if attack else frozenset(), dx=100 if turn else 0)


def _sim_of(player_cls):
    class Sim(synthetic.Simulation):
        def __init__(self, seed, index):
            super().__init__(seed, index)
            self.player = player_cls(self.rng, stuck_attack=self.player.stuck_attack)

    return Sim


def _record(sim, frames):
    """The recorder's lines of ``sim`` (synthetic.simulate_episode's loop, for any simulation)."""
    stuck, prev, lines = sim.player.stuck_attack, synthetic.Intent(), []
    for i in range(frames):
        _, state = sim.observe(render=False)
        it = sim.decide()
        line, stuck = synthetic.record_line(it, prev, stuck, i, sim.world, state)
        lines.append(line)
        sim.step(it)
        prev = it
    return lines


class FakeCache:
    """What oracle.evaluate reads of a feature cache: the episodes' frame and segment arrays."""

    def __init__(self, rows):
        self.rows = rows

    def episode(self, name):
        r = self.rows[name]
        return SimpleNamespace(array=lambda key: r.get(key))


def _world(tmp_path, sim_cls, indices, seed=5, frames=FRAMES):
    """Recordings of ``sim_cls`` episodes ``indices`` as the reader makes them, their ``synthetic.json``, and
    ``(cache, train, val)`` with every episode on both sides (the floor does not care)."""
    synthetic._write_origins(tmp_path, seed, frames, None, max(indices) + 1)
    rows, eps = {}, []
    for i in indices:
        name = synthetic.segment_names(seed, i, frames)[0]
        r = contractor._convert(Path(name), _record(sim_cls(seed, i), frames), contractor.ReaderOptions())
        r = {k: v[~r["is_null"]] for k, v in r.items()}
        r["segment"] = np.zeros(len(r["frame"]), np.int64)
        rows[name] = r
        eps.append(SimpleNamespace(name=name, length=len(r["frame"]), features=np.zeros((len(r["frame"]), 1), np.float32),
                                   button_class=r["button_class"], camera_class=r["camera_class"]))
    windows = sampling.make_windows(eps, WINDOW)
    return FakeCache(rows), windows, windows


def test_floor_of_a_state_determined_player_is_exact(tmp_path):
    cache, train, val = _world(tmp_path, _sim_of(StatePlayer), [0, 3])  # 3: the recorder's stuck attack
    out, why = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=8, store=tmp_path / "o", simulation=_sim_of(StatePlayer),
                               log=lambda m: None)
    assert why is None
    chg = sampling.changed(val.target_button, val.target_camera, val.prev_button, val.prev_camera)
    assert chg.mean() > 0.5  # the player changes its action on most steps: the accuracy below is not copying
    for key in ("val_acc_buttons", "val_acc_camera", "val_acc_buttons_change", "val_acc_camera_change"):
        assert out[key] == 1.0, key
    # every draw is the target: p = (8 + prior) / 9 per head, CE <= 2 log(9/8)
    assert out["val_ce"] < 2 * np.log(9 / 8) and out["val_ce_se"] < 1e-12
    assert len(list((tmp_path / "o").glob("*.npz"))) == 1  # kept for the next run


def test_monte_carlo_floor_against_the_exact_one(tmp_path):
    sim_cls = _sim_of(CoinPlayer)
    cache, train, val = _world(tmp_path, sim_cls, [0, 1], frames=40)
    # the exact distribution: the four decisions, converted as the reader converts them
    sim = sim_cls(5, 0)
    _, state = sim.observe(render=False)
    p_b, p_c = {}, {}
    for attack in (True, False):
        for turn in (True, False):
            it = synthetic.Intent(keys=frozenset() if attack else frozenset({synthetic.KEY_W}),
                                  buttons=frozenset({0}) if attack else frozenset(), dx=100 if turn else 0)
            line, _ = synthetic.record_line(it, synthetic.Intent(), False, 1, sim.world, state)
            a = contractor.convert_line(line, contractor.LineContext(index=1))
            _, b, c, _ = contractor.action_classes(a.buttons[None], np.array([a.camera]))
            p = (P_ATTACK if attack else 1 - P_ATTACK) * (P_TURN if turn else 1 - P_TURN)
            p_b[int(b[0])] = p_b.get(int(b[0]), 0.0) + p
            if CAMERA_ON_TABLE[b[0]]:
                p_c.setdefault(int(b[0]), {})[int(c[0])] = p_c.get(int(b[0]), {}).get(int(c[0]), 0.0) + p
    assert len(p_b) == 4 and sum(p_b.values()) == pytest.approx(1.0)
    on_mass = sum(p_b[b] for b in p_c)
    cam = {}
    for per in p_c.values():
        for c, p in per.items():
            cam[c] = cam.get(c, 0.0) + p / on_mass
    tb, tc = val.target_button, val.target_camera
    exact = np.mean([-np.log(p_b[b]) - (np.log(cam[c]) if CAMERA_ON_TABLE[b] else 0.0) for b, c in zip(tb, tc)])

    out, _ = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=400, store=None, simulation=sim_cls, log=lambda m: None)
    se = out["val_ce_se"]
    assert 0.0 < se < 0.05
    # the Monte Carlo CE is the exact one within its stated error (and the pseudo-draw's bias, ~1/K)
    assert abs(out["val_ce"] - exact) < 4 * se + 2 / 400, (out["val_ce"], exact, se)
    few, _ = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=8, store=None, simulation=sim_cls, log=lambda m: None)
    assert few["val_ce_se"] > 2 * se  # fewer draws, a larger stated error


def test_the_real_player_replays_its_recordings_and_a_wrong_origin_is_refused(tmp_path):
    cache, train, val = _world(tmp_path, synthetic.Simulation, [0, 3], frames=50)
    out, why = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=4, store=None, log=lambda m: None)
    assert why is None and out["val_acc_buttons"] > 0.5
    doc = json.loads((tmp_path / synthetic.ORIGINS).read_text())
    for entry in doc["episodes"].values():
        entry[1] += 1  # every recording now claims the next episode's simulation
    (tmp_path / synthetic.ORIGINS).write_text(json.dumps(doc))
    out, why = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=4, store=None, log=lambda m: None)
    assert out is None and "does not give the recorded actions" in why


def test_absent_without_a_simulation(tmp_path):
    cache, train, val = _world(tmp_path, _sim_of(StatePlayer), [0, 1], frames=20)
    (tmp_path / synthetic.ORIGINS).unlink()
    out, why = oracle.evaluate(cache, train, val, data_dir=tmp_path, k=2, store=None, log=lambda m: None)
    assert out is None and "real data" in why


@pytest.mark.parametrize("n", [1, 7, 256])
def test_the_ce_estimate_is_unbiased_up_to_a_tail_that_only_lowers_it(n):
    """E over Binomial(n, p) hits of oracle.neg_log_p equals sum_{j<=n} (1-p)^j / j exactly, which is -log p
    less a tail within (1-p)^(n+1) / ((n+1) p): the floor's CE is low, never high, in expectation; the
    smoothed plug-in CE it replaces is high at every p here."""
    ks = np.arange(n + 1)
    est = oracle.neg_log_p(np.full(n + 1, n), ks)
    for p in (0.9, 0.5, 0.1, 0.02):
        pmf = np.exp([math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1)
                      + k * math.log(p) + (n - k) * math.log1p(-p) for k in ks])
        truncated = sum((1 - p) ** j / j for j in range(1, n + 1))
        assert abs(pmf @ est - truncated) <= 1e-9 * max(1.0, truncated)
        assert 0 <= -math.log(p) - pmf @ est <= (1 - p) ** (n + 1) / ((n + 1) * p) + 1e-12
        plugin = -np.log((ks + p) / (n + 1))  # one pseudo-draw spread as a prior that gives the target p
        if n > 1:
            assert pmf @ plugin > -math.log(p)
