"""jaxadapter.sampling: the split by episode, the window index, gathering, the balanced sampler, priors."""

from types import SimpleNamespace

import numpy as np
import pytest

from jaxadapter import actions
from jaxadapter.data import sampling
from jaxadapter.data.sampling import TrainError
from tests.test_training import StandInCache, StandInEpisode, make_standin


def test_split_is_by_episode_deterministic_and_order_free():
    names = [f"player-{i:03d}" for i in range(20)]
    tr, va = sampling.split_episodes(names, 0.2, seed=0)
    assert len(va) == 4 and len(tr) == 16
    assert set(tr).isdisjoint(va) and set(tr) | set(va) == set(names)
    assert sampling.split_episodes(list(reversed(names)), 0.2, seed=0) == (tr, va)
    assert sampling.split_episodes(names, 0.2, seed=0) == (tr, va)
    assert sampling.split_episodes(names, 0.2, seed=1)[1] != va
    # at least one on each side
    assert [len(x) for x in sampling.split_episodes(["a", "b"], 0.01, 0)] == [1, 1]
    assert [len(x) for x in sampling.split_episodes(["a", "b", "c"], 0.99, 0)] == [1, 2]
    with pytest.raises(TrainError, match="at least 2 episodes"):
        sampling.split_episodes(["only"], 0.2, 0)
    with pytest.raises(TrainError, match="val_fraction must be between 0 and 1"):
        sampling.split_episodes(names, 0.0, 0)


def test_windows_cover_every_position_and_gather_the_right_rows():
    cache = make_standin(n_episodes=3, length=30, dim=5)
    short = StandInEpisode("short", np.zeros((4, 5), np.float32), np.zeros(4), np.full(4, 60))
    eps = cache.episodes + [short]
    w = sampling.make_windows(eps, window=6, stride=2)
    assert w.skipped == ("short",)
    assert len(w) == 3 * (len(range(0, 30 - 6 + 1, 2)))
    assert w.start.max() == 24
    b = sampling.gather(w, np.array([0, 7, len(w) - 1]))
    assert b["feats"].shape == (3, 6, 5) and b["prev"].shape == (3, 5, 42)
    for j, i in enumerate([0, 7, len(w) - 1]):
        ep = eps[w.episode[i]]
        s = w.start[i]
        np.testing.assert_array_equal(b["feats"][j], ep.features[s : s + 6])
        want_prev = actions.binary_vector(*actions.classes_to_factored(ep.button_class[s : s + 5], ep.camera_class[s : s + 5]))
        np.testing.assert_array_equal(b["prev"][j], want_prev)
        assert b["button"][j] == ep.button_class[s + 5] and b["camera"][j] == ep.camera_class[s + 5]
    pos = w.target_positions()
    assert [p.tolist()[:2] for p in pos[:3]] == [[5, 7]] * 3 and pos[3].size == 0


def test_window_longer_than_every_episode_is_a_clear_error():
    cache = make_standin(n_episodes=2, length=10, dim=4)
    with pytest.raises(TrainError, match=r"window T=11 is longer than every one of the 2 episodes: the longest has 10 steps"):
        sampling.make_windows(cache.episodes, 11)
    def ep(name, feats, bc, cc):
        return SimpleNamespace(name=name, length=len(bc), features=feats, button_class=np.array(bc), camera_class=np.array(cc))

    bad = ep("bad", np.zeros((5, 4), np.float32), [0, 0, 99999, 0, 0], [60] * 5)
    with pytest.raises(TrainError, match=r"episode 'bad': frame 2: action classes \(99999, 60\) outside"):
        sampling.make_windows([bad], 2)
    wrong = ep("wrong", np.zeros((4, 4), np.float32), [0] * 5, [60] * 5)
    with pytest.raises(TrainError, match=r"episode 'wrong': features have shape \(4, 4\), expected \[5, D\]"):
        sampling.make_windows([wrong], 2)


def _skewed_windows():
    # targets: class 1 x 60, class 2 x 30, class 3 x 10 (one step per window, window 2). Classes 1 and 3
    # have the camera meta-action on (the camera group varies fastest); their camera classes are 61 / 62.
    classes = np.array([1] * 60 + [2] * 30 + [3] * 10)
    rng = np.random.default_rng(0)
    classes = classes[rng.permutation(100)]
    bc = np.concatenate([[0], classes])
    cc = np.select([bc == 1, bc == 3], [61, 62], 60)
    ep = StandInEpisode("e", np.zeros((101, 3), np.float32), bc, cc)
    return sampling.make_windows([ep], 2), classes


@pytest.mark.parametrize("power", [0.0, 0.5, 1.0])
def test_balanced_sampler_weights_and_histograms(power):
    w, classes = _skewed_windows()
    s = sampling.BalancedSampler(w, power)
    counts = {1: 60, 2: 30, 3: 10}
    want = np.array([counts[c] ** -power for c in classes])
    np.testing.assert_allclose(s.weights, want / want.sum(), rtol=1e-12)
    h = s.histograms(top=3)
    assert h["before"]["classes"] == 3
    np.testing.assert_allclose([m for _, m in h["before"]["top"]], [0.6, 0.3, 0.1])
    after = {c: m for c, m in h["after"]["top"]}
    z = sum(counts[c] ** (1 - power) for c in counts)
    for c in counts:
        assert after[c] == pytest.approx(counts[c] ** (1 - power) / z)
    if power == 1.0:
        assert h["after"]["effective_classes"] == pytest.approx(3.0)
    order = s.epoch(np.random.default_rng(0))
    assert len(order) == 100
    if power == 0.0:
        assert sorted(order.tolist()) == list(range(100))  # every window once
    # draws follow the weights
    draws = np.concatenate([s.epoch(np.random.default_rng(k)) for k in range(200)])
    freq = np.bincount(classes[draws], minlength=4)[1:] / draws.size
    np.testing.assert_allclose(freq, [after[1], after[2], after[3]], atol=0.01)
    assert "balance power" in s.describe()


def test_log_prior_ratio_is_the_bayes_correction():
    w, classes = _skewed_windows()
    s = sampling.BalancedSampler(w, 1.0)
    rb, rc = s.log_prior_ratio()
    assert actions.CAMERA_ON_TABLE[[1, 3]].all() and not actions.CAMERA_ON_TABLE[2]
    # buttons: natural f = (.6, .3, .1), sampled q = (1/3, 1/3, 1/3)
    np.testing.assert_allclose(rb[[1, 2, 3]], np.log([0.6, 0.3, 0.1]) - np.log(1 / 3), rtol=1e-6)
    assert np.count_nonzero(rb) == 3
    # camera, over the camera-on targets: natural (6/7, 1/7) for classes 61 / 62, sampled (1/2, 1/2)
    np.testing.assert_allclose(rc[[61, 62]], np.log([6 / 7, 1 / 7]) - np.log(0.5), rtol=1e-6)
    assert np.count_nonzero(rc) == 2
    # the sampled log prior plus the correction is the natural log prior
    lb, lc = sampling.prior_log_probs(w.target_button, w.target_camera)
    sb, sc = s.sampled_log_prior()
    np.testing.assert_allclose(np.exp(sb + rb)[[1, 2, 3]] / np.exp(sb + rb).sum(), np.exp(lb)[[1, 2, 3]], rtol=1e-5)
    np.testing.assert_allclose(np.exp(sb)[[1, 2, 3]] / np.exp(sb)[[1, 2, 3]].sum(), [1 / 3] * 3, rtol=1e-5)
    assert not np.any(sampling.BalancedSampler(w, 0.0).log_prior_ratio()[0])
    with pytest.raises(TrainError, match="balance_power must be between 0 and 1"):
        sampling.BalancedSampler(w, 1.5)


def test_smoothed_prior():
    counts = np.zeros(10)
    counts[[0, 1, 2]] = [5, 3, 1]  # one singleton: Good-Turing unseen mass 1/9
    p = sampling.smoothed_prior(counts)
    assert p.sum() == pytest.approx(1.0)
    assert p[3:].sum() == pytest.approx(1 / 9)
    np.testing.assert_allclose(p[:3], (1 - 1 / 9) * np.array([5, 3, 1]) / 9)
    full = sampling.smoothed_prior(np.array([2.0, 2.0]))
    np.testing.assert_allclose(full, [0.5, 0.5])
    lb, lc = sampling.prior_log_probs(np.array([0, 1, 1, 1]), np.array([60, 61, 61, 62]))
    assert lb.shape == (8641,) and lc.shape == (121,)
    assert np.exp(lb).sum() == pytest.approx(1.0, rel=1e-5)
    # the camera prior counts camera-on targets only: class 0 has the camera meta-action off
    assert not actions.CAMERA_ON_TABLE[0] and actions.CAMERA_ON_TABLE[1]
    assert lc[61] > lc[62] > lc[60]


def test_standin_cache_shape_is_what_training_reads():
    cache = make_standin(n_episodes=2, length=12, dim=3)
    assert isinstance(cache, StandInCache) and cache.feature_dim == 3
    assert cache.episodes[0].buttons.shape == (12, 20) and cache.episodes[0].camera_bins.shape == (12, 2)
