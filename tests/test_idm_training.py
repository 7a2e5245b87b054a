"""jaxadapter.training.idm: an IDM fitted to synthetic recordings through the project's data path; the trained
folder labels videos; an interrupted run resumed gives the uninterrupted run's parameters exactly; in a world where
the camera is the only thing that moves the image, the recipe's IDM learns the camera (a known answer)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from jaxadapter.actions import CAMERA_NULL_BIN, N_BUTTONS, N_CAMERA_BINS
from jaxadapter.backbones import idm as I
from jaxadapter.backbones import load_idm
from jaxadapter.data.synthetic import write_dataset
from jaxadapter.errors import TrainError
from jaxadapter.label import action_lines
from jaxadapter.training import idm as T
from jaxadapter.utils import flatten

TC = T.IDMTrainConfig(window=8, stride=8, batch=2, epochs=2, lr=3e-3)
# As small as the IDM's structure allows (one CNN stack of 8 channels, one transformer block, 16x16 frames), without
# the norms and the pointwise MLP (options of the VPT net; what is checked here is the fit, its run folder and its
# resume, not the released layout, which is test_idm's): XLA:CPU's compilation of the gradient is most of the test's
# time, and it grows with the layers, not their widths.
_SMALL = I.small_config(hidsize=16, width=1, img=16, heads=2, window=8, chans=(8,), conv3d_out=8)
CFG = dataclasses.replace(_SMALL, net=dataclasses.replace(_SMALL.net, n_recurrence_layers=1, conv_norm_groups=None,
                                                          dense_layer_norm=False, use_pointwise_layer=False))


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    write_dataset(d, episodes=3, frames=48, seed=0, progress=False)
    return d


def test_head_accuracy_counts_change_steps():
    buttons = np.zeros((4, 20), np.uint8)
    buttons[2:, 2] = 1
    bins = np.full((4, 2), 5)
    pred = {"buttons": buttons.copy(), "camera_bins": bins.copy()}
    pred["buttons"][2, 2] = 0  # wrong exactly on the change step
    acc = T.head_accuracy(pred, buttons, bins)
    assert acc["change_frames"] == 1 and acc["buttons_change"] == pytest.approx(19 / 20)
    assert acc["exact"] == 0.75 and acc["exact_change"] == 0.0 and acc["camera"] == 1.0


@pytest.mark.slow  # XLA:CPU compiles the IDM's train step (about 9 s of CPU at this size; 14 s with the norms and MLP)
def test_fit_resume_and_label(data, tmp_path):
    full = T.fit(data, tmp_path / "full", CFG, TC, progress=False, log=lambda s: None)
    assert full["epoch"] == 2 and np.isfinite(full["train_loss"])
    lines = (tmp_path / "full" / "train" / "metrics.jsonl").read_text().splitlines()
    first, last = (json.loads(x) for x in lines)
    assert last["train_loss"] < first["train_loss"]  # it learns: measured 18.13 -> 16.68
    assert set(last["val"]) >= {"buttons", "camera", "buttons_change", "camera_change", "exact"}

    def stop_after_first(msg):
        if msg.startswith("epoch 1:"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        T.fit(data, tmp_path / "cut", CFG, TC, progress=False, log=stop_after_first)
    with pytest.raises(TrainError, match="resume it"):
        T.fit(data, tmp_path / "cut", CFG, TC, progress=False, log=lambda s: None)
    T.fit(data, tmp_path / "cut", CFG, TC, resume=True, progress=False, log=lambda s: None)
    a, b = load_idm(tmp_path / "full"), load_idm(tmp_path / "cut")
    fa, fb = flatten(a.params), flatten(b.params)
    assert fa.keys() == fb.keys() and all(np.array_equal(fa[k], fb[k]) for k in fa)
    assert a.window == 8 and a.input_size == (16, 16)


def write_camera_world(folder, episodes: int, frames: int, seed: int = 0, size: int = 64, px_per_bin: int = 2,
                       panorama: int = 256, grain: int = 16, shared_texture: bool = False) -> list[np.ndarray]:
    """A world where only the camera moves the image: each frame is a ``size``-pixel view of a smooth random
    texture on a torus (``panorama`` pixels a side; random colours every ``grain`` pixels, cubic-interpolated, so
    that a move of a few pixels is seen as one; a texture of its own per episode unless ``shared_texture``: on one
    shared torus an IDM can learn *where* each training action happened instead of the motion, and validation
    views are then places it has seen), and frame ``t + 1`` is frame ``t``'s view moved by
    ``(bin - 5) * px_per_bin`` pixels per axis of action ``t``'s camera bins (pitch down the rows, yaw along the
    columns), as a recording's line ``t`` acts between frames ``t`` and ``t + 1``. No button is ever pressed. The
    bins are held 1-5 frames, null 30% of the time, else uniform over the 11. ``panNNN.mp4`` (mp4v, 20 fps) +
    ``panNNN.jsonl`` (:func:`jaxadapter.label.action_lines`, so the reader's camera bins are the written ones);
    returns the bins ``[T, 2]`` of every episode."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        if e == 0 or not shared_texture:
            noise = rng.integers(0, 256, (panorama // grain, panorama // grain, 3), dtype=np.uint8)
            texture = cv2.resize(noise, (panorama, panorama), interpolation=cv2.INTER_CUBIC)
        bins, t = np.full((frames, 2), CAMERA_NULL_BIN, np.int64), 0
        while t < frames:
            hold = int(rng.integers(1, 6))
            bins[t : t + hold] = rng.integers(0, N_CAMERA_BINS, 2) if rng.random() < 0.7 else CAMERA_NULL_BIN
            t += hold
        moves = np.cumsum((bins[:-1] - CAMERA_NULL_BIN) * px_per_bin, axis=0)
        offsets = np.concatenate([np.zeros((1, 2), np.int64), moves]) + rng.integers(0, panorama, 2)
        vw = cv2.VideoWriter(str(folder / f"pan{e:03d}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 20, (size, size))
        for y, x in offsets:
            view = texture[np.arange(y, y + size) % panorama][:, np.arange(x, x + size) % panorama]
            vw.write(np.ascontiguousarray(view[..., ::-1]))
        vw.release()
        lines = action_lines(np.zeros((frames, N_BUTTONS), np.uint8), bins)
        (folder / f"pan{e:03d}.jsonl").write_text("".join(json.dumps(ln) + "\n" for ln in lines))
        out.append(bins)
    return out


def best_shift_bins(frames: np.ndarray, reach: int = 5) -> np.ndarray:
    """The brute-force answer of the camera world at 1 pixel a bin: for each pair (frame ``t``, frame ``t + 1``) the
    shift (pitch rows, yaw columns) within ``reach`` pixels whose overlap differs least, as bins ``[T - 1, 2]``."""
    f = frames.astype(np.float32)
    n, h, w = f.shape[:3]
    r = reach
    a, b = f[:-1], f[1:, r : h - r, r : w - r]
    cost = np.stack([((a[:, r + dy : h - r + dy, r + dx : w - r + dx] - b) ** 2).mean((1, 2, 3))
                     for dy in range(-r, r + 1) for dx in range(-r, r + 1)], 1)  # [T - 1, (2r + 1)^2]
    best = np.argmin(cost, 1)
    return np.stack([best // (2 * r + 1), best % (2 * r + 1)], 1) - r + CAMERA_NULL_BIN


@pytest.mark.parametrize("size, panorama, grain, read", [(64, 256, 16, 32), (32, 128, 8, 16)], ids=["64to32", "32to16"])
def test_the_camera_worlds_frames_hold_the_answer_where_the_reader_puts_it(tmp_path, size, panorama, grain, read):
    """Line ``t``'s camera bins are the move from frame ``t`` to frame ``t + 1`` (the IDM's convention: the action
    between a frame and the next; the synthetic recorder's too), through the reader at half the written size (2 pixels
    a bin written, 1 read): a shift match of each decoded pair finds every bin; pairing line ``t`` with the move into
    frame ``t`` (off by one) misses every change."""
    written = write_camera_world(tmp_path, episodes=2, frames=40, seed=1, size=size, panorama=panorama, grain=grain)
    for (_, frames, buttons, bins), truth in zip(T.load_labelled(tmp_path, (read, read)), written):
        assert np.array_equal(bins, truth) and not buttons.any()
        found = best_shift_bins(frames)
        assert np.array_equal(found, bins[:-1])
        change = np.any(bins[1:-1] != bins[:-2], 1)
        assert change.sum() >= 5 and not np.all(found[1:] == bins[:-2], 1)[change].any()  # off by one: every change missed


# The known answer: 400 episodes x 48 frames, each a 64-pixel view of its own texture (grain 16 on a 256-pixel torus)
# moved 2 pixels a bin, read at 32x32: one camera bin moves the image 1 pixel (the least the issue allows), so a turn of
# bin 0 or 10 moves it 5 of its 32 pixels. The IDM is the recipe's (T.tiny_config at 32x32: centred input, 64-channel
# 3-D conv, temperature 1), 16 epochs of 16-frame windows, 4 a step (4,320 steps), lr 1e-3, 40 episodes (1,920 frames)
# held out. Measured on the 2-core Xeon beside other work (load 3-4), 729 s: camera 0.9266 against 0.3406 all-null, on
# change steps 0.9059 against 0.2918. Camera on change steps by epoch: 0.33, 0.37, 0.38 (the plateau where it tells a
# turn from none but not its size), 0.56, 0.64, 0.68, 0.71, 0.82, 0.84, 0.87, 0.88, 0.8995 (epoch 12), 0.90, 0.91, 0.91,
# 0.9059. The same run on an 8-epoch schedule stopped at 0.7002 (455 s); at 16x16 (1 pixel a bin, 5 of 16) 4 epochs
# stayed on the plateau (benchmarks/results/xeon-avx512-amx-2vcpu/idm_configs.txt). Its margin over 0.9 is thin (0.006
# on change steps): a CPU whose float rounding differs may land either side.
CAMERA_WORLD = dict(episodes=400, frames=48, seed=0, size=64, px_per_bin=2, panorama=256, grain=16)
CAMERA_READ = (32, 32)
CAM_MARGIN, CHANGE_MARGIN = 0.30, 0.30  # above all-null, overall and on change steps: half the measured +0.59, +0.61
CAMERA_TC = T.IDMTrainConfig(window=16, stride=16, batch=4, epochs=16, lr=1e-3, val_fraction=0.1)


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    """The recipe's IDM fitted to the camera world: (validation accuracy, all-null labelling's on the same frames)."""
    d = tmp_path_factory.mktemp("camera-world")
    written = write_camera_world(d, **CAMERA_WORLD)
    episodes = T.load_labelled(d, CAMERA_READ)
    assert all(np.array_equal(e[3], b) for e, b in zip(episodes, written))  # the reader's bins are the world's
    last = T.fit(d, d / "idm", T.tiny_config(img=CAMERA_READ[0], window=CAMERA_TC.window), CAMERA_TC, progress=False,
                 log=lambda s: None)
    _, held = T.split([e[0] for e in episodes], CAMERA_TC.val_fraction, CAMERA_TC.seed)
    bins = np.concatenate([written[i] for i in held])
    null = T.head_accuracy({"buttons": np.zeros((len(bins), N_BUTTONS), np.uint8),
                            "camera_bins": np.full_like(bins, CAMERA_NULL_BIN)}, np.zeros((len(bins), N_BUTTONS)), bins)
    return last["val"], null


RECIPE_SWITCH = pytest.mark.skipif(not os.environ.get("JAXADAPTER_RECIPE_TEST"), reason="about 12 min of training; "
                                   "set JAXADAPTER_RECIPE_TEST=1 to run it with the recipe's test")


@pytest.mark.slow
@RECIPE_SWITCH
def test_the_recipes_idm_learns_the_camera_where_only_the_camera_moves_the_image(camera_run):
    val, null = camera_run
    assert val["frames"] == 40 * 48 and val["buttons"] == 1.0
    assert val["camera"] >= null["camera"] + CAM_MARGIN, (val, null)
    assert val["camera_change"] >= null["camera_change"] + CHANGE_MARGIN, (val, null)


@pytest.mark.slow
@RECIPE_SWITCH
def test_the_recipes_idm_learns_the_camera_to_0_9(camera_run):
    val, _ = camera_run
    assert val["camera"] >= 0.9 and val["camera_change"] >= 0.9, val
