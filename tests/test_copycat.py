"""Does an adapter use what it sees? The copy baseline, the change-step metrics, the ablations and the
training options against copying, on caches whose answer is known.

* The copy baseline's closed form (``jaxadapter.training.baselines.copy``) against the explicit mixture
  distributions scored by the project's own metric code (``losses.metric_sums``), and the change-step sums
  against plain numpy.
* Known answers: (a) every episode repeats one action, so the history says everything and the frames
  nothing: the history-only ablation matches the full adapter; (b) the action switches exactly at the
  frames that show a cue, at random times: the full adapter gets the change steps right, the history-only
  one cannot (chance), the copy baseline scores 0 there.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_training import StandInCache, StandInEpisode, behaviour_classes, make_standin

from jaxadapter import actions, binary
from jaxadapter.data import sampling
from jaxadapter.training import adapters, baselines, losses
from jaxadapter.training import loop as training
from jaxadapter.training.config import AntiCopyConfig, DataConfig, OptimConfig, TrainConfig

CFG = TrainConfig(adapters.TransformerAdapterConfig(feature_dim=16, window=6, width=32, depth=1, heads=2, mlp_ratio=2),
                  data=DataConfig(batch=32, eval_batch=128, val_fraction=0.2), optim=OptimConfig(lr=3e-3), epochs=2,
                  log_every=10)
# The metric and loss code called jitted, as the train and eval steps run it: called eagerly, each of its primitives
# is an XLA compile of its own at every new shape (the five small tests here: 7.4 s of CPU eagerly, 3.5 s jitted)
metric_sums, training_loss = jax.jit(losses.metric_sums), jax.jit(losses.training_loss)


def _windows(cache, cfg=CFG):
    data = training.prepare_data(cache, cfg)
    return data.train, data.val


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_copy_baseline_closed_form_matches_the_explicit_mixture(seed):
    train, val = _windows(make_standin(seed=seed, stay=0.7))
    got = baselines.copy(train, val)
    lb, lc = sampling.prior_log_probs(train.target_button, train.target_camera)
    s_b, s_c = got["stay_buttons"], got["stay_camera"]
    assert 0.3 < s_b < 1 and 0 < s_c < 1
    n = len(val)
    p_b = (1 - s_b) * np.exp(lb.astype(np.float64))[None].repeat(n, 0)
    p_b[np.arange(n), val.prev_button] += s_b
    p_c = (1 - s_c) * np.exp(lc.astype(np.float64))[None].repeat(n, 0)
    p_c[np.arange(n), val.prev_camera] += s_c
    # unit weights given, as test_change_step_sums_against_numpy gives its weights: one compile for both
    m = losses.metrics_from_sums(metric_sums(np.log(p_b), np.log(p_c), val.target_button, val.target_camera,
                                             np.ones(n, np.float32), val.prev_button, val.prev_camera))
    for key in ("ce", "ce_buttons", "ce_camera", "mae", "ce_change", "mae_change"):
        np.testing.assert_allclose(got[f"val_{key}"], m[key], rtol=1e-5, err_msg=key)
    # accuracy is that of repeating a_{T-1}: the share of repeats, and 0 on the change steps by construction
    on = actions.CAMERA_ON_TABLE[val.target_button]
    assert got["val_acc_buttons"] == pytest.approx(np.mean(val.target_button == val.prev_button))
    assert got["val_acc_camera"] == pytest.approx(np.mean((val.target_camera == val.prev_camera)[on]))
    assert got["val_acc_buttons_change"] == 0.0 and got["val_acc_camera_change"] == 0.0


def test_fit_stay_is_the_maximum_likelihood():
    rng = np.random.default_rng(0)
    prior = rng.dirichlet(np.ones(50))
    prev = rng.integers(0, 50, 4000)
    target = np.where(rng.random(4000) < 0.8, prev, rng.choice(50, 4000, p=prior))
    s = baselines.fit_stay(target, prev, prior)
    fine = np.linspace(0.5, 0.99, 49001)
    pi = prior[target]
    ll = [np.sum(np.log(np.where(target == prev, x + (1 - x) * pi, (1 - x) * pi))) for x in fine[::100]]
    best = fine[::100][int(np.argmax(ll))]
    assert abs(s - best) < 2e-3 and abs(s - 0.8) < 0.03


@pytest.mark.parametrize("seed", [0, 1])
def test_change_step_sums_against_numpy(seed):
    rng = np.random.default_rng(seed)
    n = 190  # as many as the validation windows of test_copy_baseline_closed_form_matches_the_explicit_mixture
    bl, cl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)), rng.normal(size=(n, actions.N_CAMERA_CLASSES))
    classes = np.array(behaviour_classes())
    tgt, prev = classes[rng.integers(0, len(classes), n)], classes[rng.integers(0, len(classes), n)]
    w = rng.random(n)
    m = losses.metrics_from_sums(metric_sums(bl, cl, tgt[:, 0], tgt[:, 1], w, prev[:, 0], prev[:, 1]))
    lpb = bl - np.log(np.exp(bl).sum(1, keepdims=True))
    lpc = cl - np.log(np.exp(cl).sum(1, keepdims=True))
    on = actions.CAMERA_ON_TABLE[tgt[:, 0]]
    ce = -lpb[np.arange(n), tgt[:, 0]] - on * lpc[np.arange(n), tgt[:, 1]]
    chg = (tgt != prev).any(1)
    chg_b, chg_c = tgt[:, 0] != prev[:, 0], (tgt[:, 1] != prev[:, 1]) & on
    np.testing.assert_allclose(m["ce_change"], np.sum(w * chg * ce) / np.sum(w * chg), rtol=1e-5)
    hit_b, hit_c = bl.argmax(1) == tgt[:, 0], cl.argmax(1) == tgt[:, 1]
    np.testing.assert_allclose(m["acc_buttons_change"], np.sum(w * chg_b * hit_b) / np.sum(w * chg_b), rtol=1e-5)
    np.testing.assert_allclose(m["acc_camera_change"], np.sum(w * chg_c * hit_c) / np.sum(w * chg_c), rtol=1e-5)


def test_binary_to_classes_inverts_every_round_trip_vector():
    b = np.arange(actions.N_BUTTON_CLASSES)
    c = np.random.default_rng(0).integers(0, actions.N_CAMERA_CLASSES, b.size)
    c = np.where(actions.CAMERA_ON_TABLE[b] & (b != actions.INVENTORY_CLASS), c, actions.CAMERA_NULL_CLASS)
    valid = ~(actions.CAMERA_ON_TABLE[b] & (b != actions.INVENTORY_CLASS) & (c == actions.CAMERA_NULL_CLASS))
    rb, rc = jax.jit(binary.binary_to_classes)(actions.binary_vector(*actions.classes_to_factored(b, c)))
    np.testing.assert_array_equal(np.asarray(rb)[valid], b[valid])
    np.testing.assert_array_equal(np.asarray(rc)[valid], c[valid])


def _constant_action_cache(n_episodes=24, length=40, dim=16, seed=0):
    """(a): each episode holds one action all along; the frames are noise."""
    rng = np.random.default_rng(seed)
    beh = behaviour_classes()
    eps = []
    for i in range(n_episodes):
        bc, cc = beh[i % len(beh)]
        eps.append(StandInEpisode(f"ep{i:02d}", rng.normal(size=(length, dim)).astype(np.float32),
                                  np.full(length, bc), np.full(length, cc)))
    return StandInCache(eps, dim)


def _cue_cache(n_episodes=12, length=150, dim=16, seed=0, hazard=0.12):
    """(b): the action switches between two behaviours at random times, and only the frame of a switch
    shows it (a fixed direction added to the noise)."""
    rng = np.random.default_rng(seed)
    (b0, c0), (b1, c1) = behaviour_classes()[1], behaviour_classes()[3]
    cue = rng.normal(size=dim).astype(np.float32)
    cue *= 3.0 / np.linalg.norm(cue)
    eps = []
    for i in range(n_episodes):
        switch = rng.random(length) < hazard
        switch[0] = False
        z = np.cumsum(switch) % 2
        feats = (0.5 * rng.normal(size=(length, dim)) + switch[:, None] * cue).astype(np.float32)
        eps.append(StandInEpisode(f"ep{i:02d}", feats, np.where(z, b1, b0), np.where(z, c1, c0)))
    return StandInCache(eps, dim)


def _train(cache, tmp_path, name, cfg):
    # no curves.png (a figure, ~0.3 s, and matplotlib's import): the runs are compared by their last epoch
    return training.train(cache, tmp_path / name, cfg, log=lambda *a: None, last_curves=False)["epochs"][-1]


def test_history_only_matches_the_full_adapter_when_the_history_says_everything(tmp_path):
    # 40 x 50 steps over 4 epochs: the 180 steps of the next test, whose compiled train step this one shares
    # (a schedule's length is compiled in)
    cache = _constant_action_cache(n_episodes=40, length=50)
    cfg = dataclasses.replace(CFG, epochs=4)
    full = _train(cache, tmp_path, "full", cfg)
    hist = _train(cache, tmp_path, "hist", dataclasses.replace(cfg, anti_copy=AntiCopyConfig(ablation="history-only")))
    assert full["val_acc_buttons"] == hist["val_acc_buttons"] == 1.0
    assert full["val_ce"] < 0.5 and hist["val_ce"] < 0.5
    assert abs(full["val_ce"] - hist["val_ce"]) < 0.1, (full["val_ce"], hist["val_ce"])


def test_the_full_adapter_predicts_the_changes_it_sees_and_history_only_cannot(tmp_path):
    cache = _cue_cache()
    cfg = dataclasses.replace(CFG, epochs=4)
    train, val = _windows(cache, cfg)
    full = _train(cache, tmp_path, "full", cfg)
    hist = _train(cache, tmp_path, "hist", dataclasses.replace(cfg, anti_copy=AntiCopyConfig(ablation="history-only")))
    copy = baselines.copy(train, val)
    assert full["val_acc_buttons_change"] >= 0.95, full
    assert hist["val_acc_buttons_change"] <= 0.25, hist  # a switch is unforeseeable from the past actions alone
    assert copy["val_acc_buttons_change"] == 0.0
    assert full["val_acc_buttons"] > copy["val_acc_buttons"] + 0.05
    assert full["val_ce"] < 0.5 * hist["val_ce"]


def test_history_dropout_and_change_weight_reach_the_batches():
    cache = make_standin(seed=4)
    train, _ = _windows(cache)
    idx = np.arange(64)
    keep = np.arange(64) % 2 == 0
    cfg = AntiCopyConfig(history_dropout=0.5, change_weight=3.0)
    b, n = training.make_batch(train, idx, anti_copy=cfg, keep_history=keep, put=lambda x: x)
    plain = sampling.gather(train, idx)
    assert n == 64
    np.testing.assert_array_equal(b["prev"][keep], plain["prev"][keep])
    assert not b["prev"][~keep].any() and plain["prev"][~keep].any()
    chg = sampling.changed(plain["button"], plain["camera"], plain["prev_button"], plain["prev_camera"])
    assert 0 < chg.sum() < 64
    np.testing.assert_array_equal(b["weight"], np.where(chg, 3.0, 1.0))
    # the weighted loss is the weighted mean of the per-window losses
    logits_b = np.random.default_rng(0).normal(size=(64, actions.N_BUTTON_CLASSES)).astype(np.float32)
    logits_c = np.random.default_rng(1).normal(size=(64, actions.N_CAMERA_CLASSES)).astype(np.float32)
    per = [float(training_loss(jnp.asarray(logits_b[i:i + 1]), jnp.asarray(logits_c[i:i + 1]), b["button"][i:i + 1],
                               b["camera"][i:i + 1])) for i in range(64)]
    got = float(training_loss(jnp.asarray(logits_b), jnp.asarray(logits_c), b["button"], b["camera"], b["weight"]))
    np.testing.assert_allclose(got, np.sum(b["weight"] * per) / np.sum(b["weight"]), rtol=1e-5)
    for ablation, withheld in (("history-only", "feats"), ("vision-only", "prev")):
        a, _ = training.make_batch(train, idx, anti_copy=AntiCopyConfig(ablation=ablation), put=lambda x: x)
        assert not a[withheld].any()
        kept = "prev" if withheld == "feats" else "feats"
        np.testing.assert_array_equal(a[kept], plain[kept])


def test_the_copy_residual_starts_at_the_calibrated_copy(tmp_path):
    """A fresh adapter with a copy residual already predicts about what the calibrated copy baseline does."""
    cache = make_standin(seed=5, stay=0.8)
    cfg = dataclasses.replace(CFG, adapter=dataclasses.replace(CFG.adapter, copy_residual=True),
                              data=dataclasses.replace(CFG.data, balance_power=0.0))
    train, val = _windows(cache, cfg)
    plan = training.plan_run(cache, cfg, log=lambda *a: None)
    tx = training.make_optimizer(cfg.optim, 10)
    state = training._init_or_resume(training.RunFiles(tmp_path / "r"), plan, cfg, tx, False, lambda *a: None)
    m = training.evaluate(state.params, cfg.adapter, val, plan.ratio)
    copy = baselines.copy(train, val)
    assert m["acc_buttons"] == pytest.approx(copy["val_acc_buttons"])
    assert m["ce"] < 1.15 * copy["val_ce"], (m["ce"], copy["val_ce"])
