"""``python -m jaxadapter.label``: IDM labels written in the contractor schema read back as the same actions,
marked as inferred; resumable, bad videos named and skipped, exit codes as ``extract``'s."""

from __future__ import annotations

import json

import numpy as np
import pytest
from episodes import line, write_episode, write_video

from jaxadapter.actions import N_BUTTONS, factored_to_classes
from jaxadapter.backbones import idm, load_idm, save_converted
from jaxadapter.data import contractor as C
from jaxadapter.data.features import CacheWriter
from jaxadapter.label import action_lines, main
from tests.reference import idm_torch as R

# A small IDM with the released key structure and 32-frame windows (labels need no 128-frame parity here).
# one CNN stack and one transformer block (the released three and two compile ~1 s longer): labelling is checked
# end to end against the model's own log-probs, whatever its depth
TINY = dict(R.KWARGS_4X, img_shape=[32, 32, 16], impala_width=1, impala_chans=[16], n_recurrence_layers=1, hidsize=64,
            attention_heads=4, attention_memory_size=32, timesteps=32,
            conv3d_params=dict(R.KWARGS_4X["conv3d_params"], outchan=16))


@pytest.fixture(scope="module")
def idm_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("idm")
    mp, wp = R.write_released_files(d, "tiny", TINY, R.PI_HEAD_4X, seed=3)
    cfg, params, _ = idm.convert_checkpoint(mp, wp)
    return save_converted(d / "idm-tiny", "idm", cfg, params)


FP32 = ["--precision", "fp32"]  # the reference below is fp32; auto would take bf16 on a CPU with bf16 units


def _decoded(mp4):
    """The video's frames as OpenCV decodes them, resized to the tiny IDM's 32x32 and turned RGB."""
    import cv2

    decoded = []
    cap = cv2.VideoCapture(str(mp4))
    while (ok_f := cap.read())[0]:
        decoded.append(cv2.resize(ok_f[1], (32, 32), interpolation=cv2.INTER_LINEAR)[..., ::-1])
    return np.stack(decoded)


def _read(jsonl, **options):
    return C.read_episode_actions(jsonl, C.ReaderOptions(**options))


@pytest.mark.parametrize("truncate", [True, False], ids=["truncated", "float-camera"])
def test_action_lines_read_back_as_the_same_actions(tmp_path, truncate):
    rng = np.random.default_rng(0)
    t = 400
    buttons = (rng.random((t, N_BUTTONS)) < 0.15).astype(np.uint8)
    buttons[0, 0] = 1  # attack on the first line is not the recorder's stuck attack
    bins = rng.integers(0, 11, (t, 2))
    bins[::3] = 5
    path = tmp_path / "x.jsonl"
    path.write_text("".join(json.dumps(ln) + "\n" for ln in action_lines(buttons, bins)))
    got = _read(path, truncate_camera=truncate)
    np.testing.assert_array_equal(got["buttons"], buttons)
    np.testing.assert_array_equal(got["camera_bins"], bins)
    bc, cc = factored_to_classes(buttons, bins)
    np.testing.assert_array_equal(got["button_class"], bc)
    np.testing.assert_array_equal(got["camera_class"], cc)
    assert not got["gui_open"].any() and not got["esc"].any()
    assert json.loads(path.read_text().splitlines()[0])["labels"] == "inferred"


def test_label_command(idm_dir, tmp_path, capsys):
    videos = tmp_path / "videos"
    videos.mkdir()
    frames = np.random.default_rng(1).integers(0, 256, (70, 360, 640, 3), dtype=np.uint8)
    write_video(videos / "play-a.mp4", 70, frames)
    (videos / "sub").mkdir()
    write_video(videos / "sub" / "play-b.mp4", 20)
    rec = write_episode(videos, "recorded-0123456789ab-20220715-094908", [line(keys=["key.keyboard.w"])] * 5)
    (videos / "broken.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + b"\x00" * 40)
    out = tmp_path / "labelled"

    assert main(["--idm", str(idm_dir), "--videos", str(videos), "--out", str(out), "--no-progress", *FP32]) == 1
    cap = capsys.readouterr()
    assert "broken.mp4" in cap.err and "cannot open the video" in cap.err
    assert "2 videos labelled, 0 labelled before, 1 recordings left alone, 1 failed" in cap.out
    assert rec.segments[0][1].read_text().count("\n") == 5  # the recording is untouched
    assert not (out / "broken.jsonl").exists()

    # what the reader reads back is the IDM's argmax action of every frame
    model = load_idm(idm_dir)
    want = idm.predict(model.log_probs(_decoded(videos / "play-a.mp4")))
    got = _read(out / "play-a.jsonl", drop_null=False)
    np.testing.assert_array_equal(got["buttons"], want["buttons"])
    np.testing.assert_array_equal(got["camera_bins"], want["camera_bins"])
    side = json.loads((out / "play-a.labels.json").read_text())
    assert side["labels"] == "inferred" and side["frames"] == 70 and side["idm"]["identity"] == model.identity
    assert side["windows"] == {"size": 32, "tail": "overlap", "hop": 32, "count": 3} and "isGuiOpen" in side["unknown"]

    # the output folder is a dataset: videos linked beside their labels, read as inferred
    eps, problems = C.find_episodes(out)
    assert [e.name for e in eps] == ["play-a", "play-b"] and not problems
    assert {C.labels_kind(e) for e in eps} == {"inferred"} and C.labels_kind(rec) == "recorded"
    assert len(C.load_episode_actions(eps[1], C.ReaderOptions(drop_null=False))["buttons"]) == 20

    # resumable: a rerun labels nothing again; without the bad video it exits 0
    (videos / "broken.mp4").unlink()
    assert main(["--idm", str(idm_dir), "--videos", str(videos), "--out", str(out), "--no-progress", *FP32]) == 0
    assert "0 videos labelled, 2 labelled before" in capsys.readouterr().out


def test_label_errors(idm_dir, tmp_path, capsys):
    assert main(["--idm", str(idm_dir), "--videos", str(tmp_path / "nope")]) == 2
    assert "no such folder of videos" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["--idm", str(idm_dir), "--videos", str(tmp_path / "empty")]) == 2
    assert "no unlabelled .mp4" in capsys.readouterr().err
    (tmp_path / "v").mkdir()
    write_video(tmp_path / "v" / "a.mp4", 3)
    assert main(["--idm", str(tmp_path / "nope"), "--videos", str(tmp_path / "v")]) == 2
    assert "no such backbone folder" in capsys.readouterr().err


def test_cache_manifest_says_which_labels(tmp_path):
    w = CacheWriter(tmp_path / "cache", {"format": 1})
    assert w._manifest([{"length": 3, "labels": "inferred"}], [], [])["labels"] == "inferred"
    assert w._manifest([{"length": 3}], [], [])["labels"] == "recorded"
    assert w._manifest([{"length": 3}, {"length": 1, "labels": "inferred"}], [], [])["labels"] == "mixed"


@pytest.mark.parametrize("tail", ["overlap", "short"])
@pytest.mark.parametrize("hop", [None, 16, 8, 31])
def test_streamed_windows_label_every_frame_once_from_a_window_that_holds_it(tail, hop):
    size = 32
    margin = (size - (hop or size)) // 2
    for n in (0, 5, 31, 32, 40, 64, 70, 100):
        labelled = []
        for w, start, keep_from, keep_to in idm.stream_windows([np.full((1,), i) for i in range(n)], size, tail, hop):
            assert w[:, 0].tolist() == list(range(start, start + len(w))) and len(w) <= size
            assert start <= keep_from < keep_to <= start + len(w)
            labelled += range(keep_from, keep_to)
            if len(w) == size:  # a full window: its kept frames have `margin` frames on either side, but at the ends
                assert keep_from - start >= margin or start == 0, (n, start, keep_from)
                assert start + size - keep_to >= margin or start + size == n, (n, start, keep_to)
            else:
                assert tail == "short" or n < size
        assert labelled == list(range(n)), (n, labelled)


def test_hops_label_as_the_model_does(idm_dir, tmp_path, capsys):
    videos = tmp_path / "videos"
    videos.mkdir()
    write_video(videos / "a.mp4", 50, np.random.default_rng(2).integers(0, 256, (50, 360, 640, 3), dtype=np.uint8))
    assert main(["--idm", str(idm_dir), "--videos", str(videos), "--hop", "33", "--no-progress", *FP32]) == 2
    assert "--hop 33: the hop between windows must be 1..32 frames" in capsys.readouterr().err
    assert main(["--idm", str(idm_dir), "--videos", str(videos), "--hop", "16", "--no-progress", *FP32]) == 0
    want = idm.predict(load_idm(idm_dir).log_probs(_decoded(videos / "a.mp4"), hop=16))
    got = _read(videos / "a.jsonl", drop_null=False)
    np.testing.assert_array_equal(got["camera_bins"], want["camera_bins"])
    np.testing.assert_array_equal(got["buttons"], want["buttons"])
    side = json.loads((videos / "a.labels.json").read_text())
    assert side["windows"] == {"size": 32, "tail": "overlap", "hop": 16, "count": 3}  # at 0, 16 and the last 32
