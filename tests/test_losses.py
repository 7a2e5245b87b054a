"""jaxadapter.losses against direct numpy computations and PyTorch."""

import jax
import numpy as np
import pytest
import torch

from jaxadapter import actions
from jaxadapter.training import losses
from tests.conftest import rel_err
from tests.reference.adapters_torch import loss_torch


def _random_targets(rng, n):
    bc = rng.integers(0, actions.N_BUTTON_CLASSES, n)
    bc[:3] = [actions.INVENTORY_CLASS, 0, 1]  # inventory, camera meta off (class 0), camera on (class 1)
    cc = rng.integers(0, actions.N_CAMERA_CLASSES, n)
    cc[0] = actions.CAMERA_NULL_CLASS
    return bc, cc


def _logsoftmax(x):
    x = np.asarray(x, np.float64)
    m = x.max(-1, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(-1, keepdims=True))


def test_camera_on_table_matches_the_classes():
    # class 0 = all "none" (camera meta off), class 1 = camera on, inventory keeps the camera on (VPT)
    on = np.asarray(losses.camera_on(np.array([0, 1, actions.INVENTORY_CLASS])))
    assert on.tolist() == [0.0, 1.0, 1.0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_target_binary_is_the_round_trip_binary_vector(seed):
    rng = np.random.default_rng(seed)
    bc, cc = _random_targets(rng, 200)
    want = actions.binary_vector(*actions.classes_to_factored(bc, cc))
    got = np.asarray(losses.target_binary(bc, cc))
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_binary_marginals_is_the_expected_round_trip_vector(seed):
    """Enumerate the joint (button class, camera class) on a small support with the actions module."""
    rng = np.random.default_rng(seed)
    n = 4
    b_support = np.unique(np.concatenate([[0, 1, actions.INVENTORY_CLASS], rng.integers(0, 8640, 37)]))
    c_support = np.unique(np.concatenate([[actions.CAMERA_NULL_CLASS], rng.integers(0, 121, 14)]))
    b_logits = np.full((n, actions.N_BUTTON_CLASSES), -1e4, np.float32)
    c_logits = np.full((n, actions.N_CAMERA_CLASSES), -1e4, np.float32)
    b_logits[:, b_support] = rng.normal(size=(n, len(b_support))) * 2
    c_logits[:, c_support] = rng.normal(size=(n, len(c_support))) * 2
    p_b, p_c = np.exp(_logsoftmax(b_logits)), np.exp(_logsoftmax(c_logits))
    bb, cc = np.meshgrid(b_support, c_support, indexing="ij")
    vec = actions.binary_vector(*actions.classes_to_factored(bb.ravel(), cc.ravel())).astype(np.float64)
    want = np.zeros((n, actions.BINARY_DIM))
    for i in range(n):
        joint = (p_b[i, b_support][:, None] * p_c[i, c_support][None, :]).ravel()
        want[i] = joint @ vec
    got = np.asarray(losses.binary_marginals(_logsoftmax(b_logits).astype(np.float32), c_logits))
    assert rel_err(got, want) <= 1e-5
    # each camera axis is a distribution over its 11 bins
    np.testing.assert_allclose(got[:, 20:31].sum(-1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(got[:, 31:42].sum(-1), 1.0, rtol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cross_entropy_matches_torch_and_numpy(seed):
    rng = np.random.default_rng(seed)
    n = 64
    bl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)).astype(np.float32) * 3
    cl = rng.normal(size=(n, actions.N_CAMERA_CLASSES)).astype(np.float32) * 3
    bc, cc = _random_targets(rng, n)
    got = losses.cross_entropy(bl, cl, bc, cc)
    on_table = torch.from_numpy(np.array(actions.CAMERA_ON_TABLE))
    want_torch = loss_torch(torch.from_numpy(bl), torch.from_numpy(cl), torch.from_numpy(bc), torch.from_numpy(cc), on_table)
    assert rel_err(got["ce"], want_torch.item()) <= 1e-5
    assert rel_err(losses.training_loss(bl, cl, bc, cc), want_torch.item()) <= 1e-5
    lb, lc = _logsoftmax(bl), _logsoftmax(cl)
    on = actions.CAMERA_ON_TABLE[bc]
    ce_b = -lb[np.arange(n), bc]
    ce_c = -lc[np.arange(n), cc]
    assert rel_err(got["ce_buttons"], ce_b.mean()) <= 1e-5
    assert rel_err(got["ce_camera"], (ce_c * on).mean()) <= 1e-5
    m = losses.metrics_from_sums(losses.metric_sums(bl, cl, bc, cc))
    assert rel_err(m["ce_camera_on"], ce_c[on].mean()) <= 1e-5
    assert m["ce"] == pytest.approx(m["ce_buttons"] + m["ce_camera"], rel=1e-12)


def test_camera_term_only_where_the_meta_action_is_on():
    rng = np.random.default_rng(3)
    n = 8
    bl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)).astype(np.float32)
    cl = rng.normal(size=(n, actions.N_CAMERA_CLASSES)).astype(np.float32)
    bc = np.zeros(n, np.int64)  # class 0: camera meta-action off
    cc = np.full(n, actions.CAMERA_NULL_CLASS)
    base = float(losses.cross_entropy(bl, cl, bc, cc)["ce"])
    assert float(losses.cross_entropy(bl, cl * 10 + 5, bc, cc)["ce"]) == pytest.approx(base, rel=1e-7)
    bc[:] = 1  # camera on: now the camera logits matter
    assert float(losses.cross_entropy(bl, cl * 10 + 5, bc, cc)["ce"]) != pytest.approx(
        float(losses.cross_entropy(bl, cl, bc, cc)["ce"]), rel=1e-3
    )


@pytest.mark.parametrize("seed", [0, 1])
def test_mae_and_accuracy_match_numpy(seed):
    rng = np.random.default_rng(seed)
    n = 50
    bl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)).astype(np.float32) * 4
    cl = rng.normal(size=(n, actions.N_CAMERA_CLASSES)).astype(np.float32) * 4
    bc, cc = _random_targets(rng, n)
    bc[10:20] = np.argmax(bl[10:20], -1)  # some hits
    cc[10:20] = np.argmax(cl[10:20], -1)
    p_b, p_c = np.exp(_logsoftmax(bl)), np.exp(_logsoftmax(cl))
    # numpy marginals, written out per axis with explicit loops over camera classes
    buttons = p_b @ actions.BUTTON_CLASS_TABLE.astype(np.float64)
    p_on = p_b[:, actions.CAMERA_ON_TABLE].sum(-1)
    pitch, yaw = np.zeros((n, 11)), np.zeros((n, 11))
    for k in range(actions.N_CAMERA_CLASSES):
        pitch[:, k // 11] += p_c[:, k]
        yaw[:, k % 11] += p_c[:, k]
    pitch, yaw = p_on[:, None] * pitch, p_on[:, None] * yaw
    pitch[:, 5] += 1 - p_on
    yaw[:, 5] += 1 - p_on
    pred = np.concatenate([buttons, pitch, yaw], -1)
    truth = actions.binary_vector(*actions.classes_to_factored(bc, cc))
    want_mae = np.abs(pred - truth).mean()
    assert rel_err(losses.mae(bl, cl, bc, cc), want_mae) <= 1e-5
    acc = losses.accuracy(bl, cl, bc, cc)
    on = actions.CAMERA_ON_TABLE[bc]
    assert float(acc["acc_buttons"]) == pytest.approx((bl.argmax(-1) == bc).mean(), abs=1e-7)
    assert float(acc["acc_camera"]) == pytest.approx((cl.argmax(-1) == cc)[on].mean(), abs=1e-7)
    assert float(acc["acc_buttons"]) >= 0.2


def test_weights_and_accumulation():
    rng = np.random.default_rng(4)
    n = 40
    bl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)).astype(np.float32)
    cl = rng.normal(size=(n, actions.N_CAMERA_CLASSES)).astype(np.float32)
    bc, cc = _random_targets(rng, n)
    sums = jax.jit(losses.metric_sums)
    whole = losses.metrics_from_sums(sums(bl, cl, bc, cc, np.ones(n)))
    # two batches, the second padded with garbage rows of weight 0
    s1 = sums(bl[:25], cl[:25], bc[:25], cc[:25], np.ones(25))
    pad = 10
    w = np.concatenate([np.ones(15), np.zeros(pad)])
    s2 = sums(
        np.concatenate([bl[25:], bl[:pad] * 7]), np.concatenate([cl[25:], cl[:pad] * 7]),
        np.concatenate([bc[25:], bc[:pad]]), np.concatenate([cc[25:], cc[:pad]]), w,
    )
    acc = losses.metrics_from_sums({k: np.asarray(s1[k]) + np.asarray(s2[k]) for k in losses.SUM_KEYS})
    for k in ("ce", "ce_buttons", "ce_camera", "mae", "acc_buttons", "acc_camera"):
        assert acc[k] == pytest.approx(whole[k], rel=1e-5), k
    assert acc["n"] == n


def test_the_per_sample_rows_are_the_terms_of_the_sums():
    rng = np.random.default_rng(5)
    n = 50
    bl = rng.normal(size=(n, actions.N_BUTTON_CLASSES)).astype(np.float32)
    cl = rng.normal(size=(n, actions.N_CAMERA_CLASSES)).astype(np.float32)
    bc, cc = _random_targets(rng, n)
    pb, pc = bc.copy(), cc.copy()
    pb[::3] = (bc[::3] + 1) % actions.N_BUTTON_CLASSES  # a change step in three, a few more by the camera
    pc[1::7] = (cc[1::7] + 1) % actions.N_CAMERA_CLASSES
    w = (rng.random(n) < 0.8).astype(np.float32)
    sums, rows = jax.jit(losses.metric_sums, static_argnames="with_rows")(bl, cl, bc, cc, w, pb, pc, with_rows=True)
    m = losses.metrics_from_sums(sums)
    ce, mae, chg = (np.asarray(rows[k], np.float64) for k in ("ce", "mae", "change"))
    assert set(np.unique(chg)) == {0.0, 1.0} and chg.sum() > n / 3
    assert np.sum(w * ce) / w.sum() == pytest.approx(m["ce"], rel=1e-6)
    assert np.sum(w * mae) / w.sum() == pytest.approx(m["mae"], rel=1e-6)
    assert np.sum(w * chg * ce) / np.sum(w * chg) == pytest.approx(m["ce_change"], rel=1e-6)
    assert np.sum(w * chg * mae) / np.sum(w * chg) == pytest.approx(m["mae_change"], rel=1e-6)
    plain = losses.metric_sums(bl, cl, bc, cc, w, pb, pc)
    assert all(np.asarray(plain[k]) == pytest.approx(np.asarray(sums[k]), rel=1e-6) for k in plain)
