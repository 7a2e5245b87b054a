"""jaxadapter.actions against hand-computed cases, cases computed once with OpenAI's own code, and (when
``VPT_REPO`` names a checkout of openai/Video-Pre-Training) that code itself on random inputs."""

import hashlib

import numpy as np
import pytest
from episodes import vpt_reference

from jaxadapter import actions as A

# place value of each group's choice in a button class (hand-derived: 10*3*3*3*2*2*2*2*2 = 8640)
HOT, FB, LR, SS, USE, DROP, ATT, JUMP, CAM = 864, 288, 96, 32, 16, 8, 4, 2, 1


def press(*names, n_rows=1):
    b = np.zeros((n_rows, 20), np.uint8)
    for name in names:
        b[:, A.BUTTONS.index(name)] = 1
    return b


def null_bins(n=1):
    return np.full((n, 2), 5, np.int64)


def test_constants_and_button_order():
    assert A.BUTTONS[:11] == ("attack", "back", "forward", "jump", "left", "right", "sneak", "sprint", "use", "drop", "inventory")
    assert A.BUTTONS[11:] == tuple(f"hotbar.{i}" for i in range(1, 10))
    assert (A.N_BUTTONS, A.N_CAMERA_BINS, A.N_BUTTON_CLASSES, A.N_CAMERA_CLASSES) == (20, 11, 8641, 121)
    assert (A.CAMERA_NULL_BIN, A.CAMERA_NULL_CLASS, A.BINARY_DIM) == (5, 60, 42)
    assert A.BUTTON_CLASS_TABLE.shape == (8641, 20) and A.BUTTON_CLASS_TABLE.dtype == np.uint8
    assert A.CAMERA_ON_TABLE.shape == (8641,) and A.CAMERA_ON_TABLE.dtype == bool
    # half of the 8640 product classes have the camera meta-action on, plus the inventory class (VPT: not off)
    assert A.CAMERA_ON_TABLE.sum() == 4320 + 1 and A.CAMERA_ON_TABLE[8640]


@pytest.mark.parametrize(
    "deg, bin_",
    [
        # v = 10 sign(x) log(1 + |x|) / log(11) (mu = 10, maxval 10), bin = round((v + 10) / 2)
        (0.0, 5), (0.2, 5), (-0.2, 5),  # |x| < 11**0.1 - 1 = 0.271 is the null bin
        (0.3, 6), (1.0, 6), (-1.0, 4),  # v(1) = 2.891 -> 6.45
        (2.0, 7), (-2.0, 3),  # v(2) = 4.582 -> 7.29
        (3.0, 8), (5.0, 9), (-5.0, 1),  # v(3) = 5.781 -> 7.89, v(5) = 7.472 -> 8.74
        (8.0, 10), (10.0, 10), (-10.0, 0), (90.0, 10), (-45.0, 0),  # clipped to +-10
    ],
)
def test_camera_to_bins_hand_values(deg, bin_):
    assert A.camera_to_bins(np.array([[deg, -deg]])).tolist() == [[bin_, 10 - bin_]]


def test_bins_to_camera_hand_values():
    # undiscretize: u = (2 b - 10) / 10, x = 10 sign(u) ((1 + mu)**|u| - 1) / mu = sign(u) (11**|u| - 1)
    expect = {5: 0.0, 6: 11**0.2 - 1, 7: 11**0.4 - 1, 8: 11**0.6 - 1, 9: 11**0.8 - 1, 10: 10.0}
    for b, deg in expect.items():
        np.testing.assert_allclose(A.bins_to_camera(np.array([[b, 10 - b]])), [[deg, -deg]], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(A.bins_to_camera(np.array([[6]]))[0, 0], 0.6153942662, rtol=1e-9)
    allb = np.stack([np.arange(11), np.arange(11)[::-1]], 1)
    assert (A.camera_to_bins(A.bins_to_camera(allb)) == allb).all()  # each bin centre maps to itself


@pytest.mark.parametrize(
    "names, bins, expect",
    [
        ((), (5, 5), (0, 60)),
        (("forward",), (5, 5), (FB, 60)),
        (("back",), (5, 5), (2 * FB, 60)),
        (("forward", "back"), (5, 5), (0, 60)),  # both -> neither
        (("left",), (5, 5), (LR, 60)),
        (("right", "left"), (5, 5), (0, 60)),
        (("right",), (5, 5), (2 * LR, 60)),
        (("sprint",), (5, 5), (SS, 60)),
        (("sprint", "sneak"), (5, 5), (2 * SS, 60)),  # the later one in the group wins
        (("hotbar.1",), (5, 5), (HOT, 60)),
        (("hotbar.1", "hotbar.5"), (5, 5), (5 * HOT, 60)),  # the later hotbar key wins
        (("hotbar.9", "hotbar.2"), (5, 5), (9 * HOT, 60)),
        (("use", "drop", "attack", "jump"), (5, 5), (USE + DROP + ATT + JUMP, 60)),
        (("attack",), (5, 6), (ATT + CAM, 61)),  # camera meta-action on
        ((), (0, 10), (CAM, 10)),
        ((), (10, 0), (CAM, 110)),
        (("forward", "sprint", "jump"), (7, 3), (FB + SS + JUMP + CAM, 7 * 11 + 3)),
        (("hotbar.3", "back", "right", "sneak", "use", "drop", "attack", "jump"), (1, 2),
         (3 * HOT + 2 * FB + 2 * LR + 2 * SS + USE + DROP + ATT + JUMP + CAM, 13)),
        (("inventory",), (5, 5), (8640, 60)),
        (("inventory", "forward", "attack"), (2, 9), (8640, 60)),  # inventory is exclusive, camera too
    ],
)
def test_factored_to_classes_hand_cases(names, bins, expect):
    bc, cc = A.factored_to_classes(press(*names), np.array([bins]))
    assert (int(bc[0]), int(cc[0])) == expect


def test_every_class_round_trips():
    rng = np.random.default_rng(1)
    bc = np.arange(A.N_BUTTON_CLASSES)
    non_null = np.delete(np.arange(121), 60)
    cc = np.where(A.CAMERA_ON_TABLE, rng.choice(non_null, size=bc.size), 60)
    cc[8640] = 60
    buttons, bins = A.classes_to_factored(bc, cc)
    # the class's buttons are consistent: never forward+back or left+right, at most one hotbar key
    assert not (buttons[:, A.BUTTONS.index("forward")] & buttons[:, A.BUTTONS.index("back")]).any()
    assert not (buttons[:, A.BUTTONS.index("left")] & buttons[:, A.BUTTONS.index("right")]).any()
    assert buttons[:, 11:].sum(1).max() == 1
    assert (buttons.sum(1)[8640], buttons[8640, A.BUTTONS.index("inventory")]) == (1, 1)
    assert (bins[~A.CAMERA_ON_TABLE] == 5).all()
    bc2, cc2 = A.factored_to_classes(buttons, bins)
    assert (bc2 == bc).all() and (cc2 == cc).all()
    # the table is exactly what classes_to_factored returns
    assert (A.BUTTON_CLASS_TABLE == buttons).all()
    # camera classes: class -> bins -> class for a camera-on button class
    cam_on = np.full(121, CAM)
    _, bins = A.classes_to_factored(cam_on, np.arange(121))
    assert (bins == np.stack(np.divmod(np.arange(121), 11), 1)).all()


def test_lossy_cases():
    # a camera-on class with the null camera class comes back camera-off
    buttons, bins = A.classes_to_factored(np.array([FB + CAM]), np.array([60]))
    assert A.factored_to_classes(buttons, bins)[0][0] == FB
    # camera-off class ignores the camera class
    buttons, bins = A.classes_to_factored(np.array([FB]), np.array([0]))
    assert bins.tolist() == [[5, 5]]
    # inventory keeps the camera head's choice (VPT's to_factored), but goes back with the null camera class
    buttons, bins = A.classes_to_factored(np.array([8640]), np.array([23]))
    assert bins.tolist() == [[2, 1]]
    assert [int(v[0]) for v in A.factored_to_classes(buttons, bins)] == [8640, 60]
    # a raw label and the label rebuilt from its classes differ in the lossy cases
    raw = press("forward", "back", "hotbar.2", "hotbar.7")
    rebuilt = A.classes_to_factored(*A.factored_to_classes(raw, null_bins()))[0]
    assert rebuilt.tolist() == press("hotbar.7").tolist()


def test_binary_vector_layout():
    b = press("attack", "hotbar.9", n_rows=2)
    b[1] = 0
    v = A.binary_vector(b, np.array([[3, 7], [5, 5]]))
    assert v.shape == (2, 42) and v.dtype == np.float32
    assert np.flatnonzero(v[0]).tolist() == [0, 19, 20 + 3, 31 + 7]
    assert np.flatnonzero(v[1]).tolist() == [25, 36]


def test_env_dict_round_trip():
    rng = np.random.default_rng(2)
    buttons = (rng.random((50, 20)) < 0.3).astype(np.uint8)
    camera = rng.normal(0, 5, (50, 2))
    envs = A.factored_to_env(buttons, camera)
    assert set(envs[0]) == set(A.ENV_KEYS) and len(A.ENV_KEYS) == 24
    assert envs[0]["ESC"] == envs[0]["pickItem"] == envs[0]["swapHands"] == 0
    b2, c2 = A.env_to_factored(envs)
    assert (b2 == buttons).all() and np.array_equal(c2, camera)
    # dict of arrays
    d = {k: np.array([e[k] for e in envs]) for k in A.ENV_KEYS}
    b3, c3 = A.env_to_factored(d)
    assert (b3 == buttons).all() and np.array_equal(c3, camera)
    # one action; missing buttons are 0; non-policy keys are ignored
    b4, c4 = A.env_to_factored({"forward": 1, "ESC": 1, "pickItem": 1, "camera": np.array([1.5, -2.0])})
    assert b4.tolist() == press("forward").tolist() and c4.tolist() == [[1.5, -2.0]]


def test_bad_shapes_say_what_they_got():
    with pytest.raises(ValueError, match=r"\[N, 20\].*\(3, 19\)"):
        A.factored_to_classes(np.zeros((3, 19)), null_bins(3))
    with pytest.raises(ValueError, match="0/1.*row 1"):
        b = np.zeros((2, 20), np.int64)
        b[1, 4] = 2
        A.binary_vector(b, null_bins(2))
    with pytest.raises(ValueError, match="0..10"):
        A.factored_to_classes(np.zeros((1, 20)), np.array([[11, 5]]))
    with pytest.raises(ValueError, match="has 2 rows but buttons has 1"):
        A.factored_to_classes(np.zeros((1, 20)), null_bins(2))
    with pytest.raises(ValueError, match="0..8640"):
        A.classes_to_factored(np.array([8641]), np.array([0]))


# ---- written out from OpenAI's Video-Pre-Training at 095519fb (lib/actions.py, lib/action_mapping.py),
# computed once with the definitions tests/episodes.py:vpt_reference executes, so that they run everywhere.

# CameraQuantizer(camera_maxval=10, camera_binsize=2, quantization_scheme="mu_law", mu=10).discretize(deg);
# the +-1e-9 pairs straddle the bin edges 11**(k/10) - 1, k = 1, 3, 5, 7, 9.
VPT_DISCRETIZE = [
    (0.0, 5), (0.15, 5), (0.2709816142101407, 5), (0.2709816162101408, 6), (0.5, 6), (0.75, 6), (1.0, 6),
    (1.0531364126588438, 6), (1.053136414658844, 7), (1.5, 7), (2.0, 7), (2.3166247893553997, 7),
    (2.3166247913554, 8), (2.5, 8), (3.0, 8), (4.0, 8), (4.357656668484113, 8), (4.357656670484113, 9), (5.0, 9),
    (6.0, 9), (7.0, 9), (7.654727863164496, 9), (7.654727865164496, 10), (8.0, 10), (9.0, 10), (10.0, 10),
    (10.5, 10), (45.0, 10), (180.0, 10),
]
# CameraQuantizer(...).undiscretize(bin) for bins 0..10 (the same float64 bits)
VPT_UNDISCRETIZE = [-10.0, -5.809483127522302, -3.2153691330919005, -1.6094986352788734, -0.6153942662021781, 0.0,
                    0.6153942662021781, 1.6094986352788734, 3.2153691330919005, 5.809483127522302, 10.0]
# CameraHierarchicalMapping(n_camera_bins=11).from_factored({"buttons", "camera"}): (pressed, bins) -> classes
VPT_FROM_FACTORED = [
    ((), (5, 5), (0, 60)),
    (("forward",), (5, 5), (288, 60)),
    (("forward", "back"), (5, 5), (0, 60)),
    (("left", "right"), (5, 5), (0, 60)),
    (("sneak", "sprint"), (5, 5), (64, 60)),
    (("hotbar.1", "hotbar.5"), (5, 5), (4320, 60)),
    (("hotbar.9", "hotbar.2"), (5, 5), (7776, 60)),
    (("attack",), (5, 6), (5, 61)),
    ((), (0, 10), (1, 10)),
    (("inventory",), (5, 5), (8640, 60)),
    (("inventory", "forward", "attack"), (2, 9), (8640, 60)),
    (("back", "right", "sneak", "use", "drop", "attack", "jump", "hotbar.3"), (1, 2), (3455, 13)),
    (("forward", "sprint", "jump"), (7, 3), (323, 80)),
    (("use",), (10, 10), (17, 120)),
    (("drop", "left"), (4, 5), (105, 49)),
    (("forward", "back", "left", "sprint", "sneak", "hotbar.4", "hotbar.8", "attack"), (6, 0), (7077, 66)),
]
# CameraHierarchicalMapping(n_camera_bins=11).to_factored: classes -> (pressed, bins)
VPT_TO_FACTORED = [
    ((0, 60), (), (5, 5)),
    ((0, 37), (), (5, 5)),
    ((1, 0), (), (0, 0)),
    ((288, 60), ("forward",), (5, 5)),
    ((289, 120), ("forward",), (10, 10)),
    ((577, 13), ("back",), (1, 2)),
    ((864, 60), ("hotbar.1",), (5, 5)),
    ((7777, 61), ("hotbar.9",), (5, 6)),
    ((8639, 110), ("attack", "back", "jump", "right", "sneak", "use", "drop", "hotbar.9"), (10, 0)),
    ((8640, 60), ("inventory",), (5, 5)),
    ((8640, 23), ("inventory",), (2, 1)),
    ((4321, 5), ("hotbar.5",), (0, 5)),
]
# sha256 of to_factored's buttons over all 8641 classes (uint8 [8641, 20], C order), and of
# np.packbits(BUTTON_IDX_TO_CAMERA_META_OFF) (4320 classes off)
VPT_TABLE_SHA256 = "8095b2b649cd92f846d7a65d642debf947775da06b7dcb0bc6f94272c9d3f863"
VPT_META_OFF_SHA256 = "ae088f3ac73d441b30e9e6e2fe64a8367150b58617d51442d59064776b508a30"
# lib/actions.py Buttons.ALL
VPT_BUTTONS = ("attack", "back", "forward", "jump", "left", "right", "sneak", "sprint", "use", "drop", "inventory",
               "hotbar.1", "hotbar.2", "hotbar.3", "hotbar.4", "hotbar.5", "hotbar.6", "hotbar.7", "hotbar.8", "hotbar.9")


def test_quantizer_as_vpt_computed_it():
    deg = np.array([d for d, _ in VPT_DISCRETIZE])
    expect = np.array([b for _, b in VPT_DISCRETIZE])
    assert A.camera_to_bins(np.stack([deg, -deg], 1)).tolist() == np.stack([expect, 10 - expect], 1).tolist()
    got = A.bins_to_camera(np.stack([np.arange(11), np.arange(11)], 1))
    assert got[:, 0].tolist() == VPT_UNDISCRETIZE and got[:, 1].tolist() == VPT_UNDISCRETIZE
    assert A.BUTTONS == VPT_BUTTONS


def test_hierarchical_mapping_as_vpt_computed_it():
    buttons = np.concatenate([press(*names) for names, _, _ in VPT_FROM_FACTORED])
    bc, cc = A.factored_to_classes(buttons, np.array([bins for _, bins, _ in VPT_FROM_FACTORED]))
    assert list(zip(bc.tolist(), cc.tolist())) == [classes for _, _, classes in VPT_FROM_FACTORED]
    b, bins = A.classes_to_factored(*np.array([classes for classes, _, _ in VPT_TO_FACTORED]).T)
    assert [tuple(A.BUTTONS[j] for j in np.flatnonzero(r)) for r in b] == [tuple(sorted(n, key=A.BUTTONS.index))
                                                                        for _, n, _ in VPT_TO_FACTORED]
    assert [tuple(r) for r in bins.tolist()] == [bins for _, _, bins in VPT_TO_FACTORED]
    table = np.ascontiguousarray(A.classes_to_factored(np.arange(8641), np.full(8641, 60))[0].astype(np.uint8))
    assert hashlib.sha256(table.tobytes()).hexdigest() == VPT_TABLE_SHA256
    assert hashlib.sha256(np.packbits(~A.CAMERA_ON_TABLE).tobytes()).hexdigest() == VPT_META_OFF_SHA256


# ---- the same code itself, on random inputs, where VPT_REPO names a checkout (or bare git dir) of it


@pytest.fixture(scope="module")
def vpt():
    ref = vpt_reference()
    if ref is None:
        pytest.skip("extra check: set VPT_REPO to a checkout of openai/Video-Pre-Training (the written-out cases run anyway)")
    return ref


def test_matches_vpt_quantizer(vpt):
    x = np.random.default_rng(3).uniform(-15, 15, (4000, 2))
    x[:200] = np.round(x[:200])  # integer degrees, as the truncated conversion produces
    assert (A.camera_to_bins(x) == vpt.quantizer.discretize(x)).all()
    bins = np.random.default_rng(4).integers(0, 11, (500, 2))
    np.testing.assert_array_equal(A.bins_to_camera(bins), vpt.quantizer.undiscretize(bins))
    assert tuple(vpt.Buttons.ALL) == A.BUTTONS


def test_matches_vpt_hierarchical_mapping(vpt):
    rng = np.random.default_rng(5)
    n = 3000
    buttons = (rng.random((n, 20)) < rng.uniform(0.02, 0.4, (n, 1))).astype(np.int64)
    bins = np.where(rng.random((n, 1)) < 0.4, 5, rng.integers(0, 11, (n, 2)))
    ref = vpt.mapping.from_factored({"buttons": buttons.copy(), "camera": bins.copy()})
    bc, cc = A.factored_to_classes(buttons, bins)
    assert (bc == ref["buttons"][:, 0]).all() and (cc == ref["camera"][:, 0]).all()
    # to_factored over every button class with random camera classes
    bc = np.arange(8641)
    cc = rng.integers(0, 121, bc.size)
    ref = vpt.mapping.to_factored({"buttons": bc[:, None], "camera": cc[:, None]})
    b2, c2 = A.classes_to_factored(bc, cc)
    assert (b2 == ref["buttons"]).all() and (c2 == ref["camera"]).all()
    assert (A.CAMERA_ON_TABLE == ~vpt.mapping.BUTTON_IDX_TO_CAMERA_META_OFF).all()
