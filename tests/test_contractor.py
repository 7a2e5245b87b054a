"""jaxadapter.contractor: VPT's conversion line by line (cases written out from OpenAI's code, and that code itself
where ``VPT_REPO`` names it), frames with the cursor, episodes, bad input."""

import copy
import json
import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
from episodes import frame_level, line, simple_lines, vpt_reference, write_bad_variants, write_episode, write_unpaired

from jaxadapter import actions as A
from jaxadapter import contractor as contractor_cli
from jaxadapter.data import contractor as C

W = "key.keyboard.w"
NAME = "brave-teal-otter-0123456789ab-20220715-094908"
REPO = Path(__file__).resolve().parents[1]


def row(*names):
    b = np.zeros(20, np.uint8)
    for n in names:
        b[A.BUTTONS.index(n)] = 1
    return b.tolist()


def read(tmp_path, lines, **opts):
    p = tmp_path / "x.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in lines))
    return C.read_episode_actions(p, C.ReaderOptions(**opts))


def test_keys_mouse_and_camera_hand_cases(tmp_path):
    lines = [
        line(keys=[W, "key.keyboard.left.control"]),  # 0 forward + sprint
        line(keys=["key.keyboard.t"]),  # 1 unmapped key only: null
        line(keys=["key.keyboard.escape"]),  # 2 ESC is not a policy button: null after env2policy
        line(dx=6.0),  # 3 0.9 degrees truncates to 0: null
        line(dx=7.0, dy=-13.0),  # 4 yaw 1.05 -> 1, pitch -1.95 -> -1
        line(dy=20.0),  # 5 pitch 3
        line(buttons=[0], new_buttons=[0, 1]),  # 6 attack; [0, 1] at a later line is no stuck mark
        line(buttons=[1, 2]),  # 7 use + pickItem
        line(buttons=[2]),  # 8 pickItem only: null
        line(keys=["key.keyboard.f", "key.keyboard.e", "key.keyboard.9", "key.keyboard.space"]),  # 9
        line(),  # 10
    ]
    r = read(tmp_path, lines)
    assert r["buttons"][0].tolist() == row("forward", "sprint")
    assert r["buttons"][4].tolist() == row() and r["camera"][4].tolist() == [-1.0, 1.0]
    assert r["camera"][3].tolist() == [0.0, 0.0] and r["camera"][5].tolist() == [3.0, 0.0]
    assert r["camera_bins"][4].tolist() == [4, 6] and r["camera_bins"][5].tolist() == [8, 5]
    assert r["buttons"][6].tolist() == row("attack")
    assert r["buttons"][7].tolist() == row("use") and r["pick_item"][7] == 1 and r["pick_item"][8] == 1
    assert r["buttons"][9].tolist() == row("inventory", "hotbar.9", "jump") and r["swap_hands"][9] == 1
    assert r["esc"][2] == 1
    assert r["is_null"].tolist() == [False, True, True, True, False, False, False, False, True, False, True]
    assert r["button_class"][0] == 288 + 32 and r["camera_class"][0] == 60
    assert r["button_class"][4] == 1 and r["camera_class"][4] == 4 * 11 + 6
    assert r["button_class"][9] == 8640
    # fractional camera: 0.9 degrees is outside the null bin
    f = read(tmp_path, lines, truncate_camera=False)
    np.testing.assert_allclose(f["camera"][3], [0.0, 0.9])
    np.testing.assert_allclose(f["camera"][4], [-1.95, 1.05])
    assert f["camera_bins"][3].tolist() == [5, 6] and not f["is_null"][3]


def test_stuck_attack_fix(tmp_path):
    lines = [
        line(buttons=[0], new_buttons=[0]),  # recorder starts with attack down: stuck
        line(buttons=[0], keys=[W]),
        line(buttons=[0, 1]),
        line(buttons=[0], new_buttons=[0]),  # the player really presses attack
        line(buttons=[0]),
        line(buttons=[]),
    ]
    r = read(tmp_path, lines)
    assert r["buttons"][:, 0].tolist() == [0, 0, 0, 1, 1, 0]
    assert r["buttons"][2].tolist() == row("use")
    assert r["is_null"].tolist() == [True, False, False, False, False, True]
    # no stuck mark when line 0 has more than the attack in newButtons
    lines[0] = line(buttons=[0], new_buttons=[0, 1])
    assert read(tmp_path, lines)["buttons"][:, 0].tolist() == [1, 1, 1, 1, 1, 0]


def test_hotbar_changes_press_hotbar_keys(tmp_path):
    lines = [line(hotbar=2, keys=[W]), line(hotbar=2, keys=[W]), line(hotbar=5), line(hotbar=5), line(hotbar=0, keys=["key.keyboard.1"])]
    r = read(tmp_path, lines)
    assert r["buttons"][0].tolist() == row("forward", "hotbar.3")
    assert r["buttons"][1].tolist() == row("forward")
    assert r["buttons"][2].tolist() == row("hotbar.6")  # a scroll: no key, the hotbar field changed
    assert r["buttons"][4].tolist() == row("hotbar.1")
    # VPT's loader decides null before the hotbar fix: a scroll-only line stays null
    assert r["is_null"].tolist() == [False, False, True, True, False]


def _vpt_rows(vpt, lines):
    """VPT's data_loader loop (stuck attack, hotbar) + env2policy null check, on VPT's own json conversion."""
    out, stuck, last = [], False, 0
    for i, step in enumerate(copy.deepcopy(lines)):
        if i == 0:
            stuck = step["mouse"]["newButtons"] == [0]
        elif stuck and 0 in step["mouse"]["newButtons"]:
            stuck = False
        if stuck:
            step["mouse"]["buttons"] = [b for b in step["mouse"]["buttons"] if b != 0]
        action, is_null = vpt.json_action_to_env_action(step)
        if step["hotbar"] != last:
            action[f"hotbar.{step['hotbar'] + 1}"] = 1
        last = step["hotbar"]
        buttons = np.array([action[k] for k in vpt.Buttons.ALL])
        bins = vpt.quantizer.discretize(action["camera"])
        policy_null = not buttons.any() and (bins == 5).all()
        out.append((buttons, action["camera"].astype(float), bins, is_null or policy_null))
    return out


def _random_lines(rng, n):
    keys = list(C.KEYBOARD_BUTTON_MAPPING) + ["key.keyboard.t", "key.keyboard.f3"]
    lines, hot = [], 0
    for i in range(n):
        if rng.random() < 0.1:
            hot = int(rng.integers(0, 9))
        k = [keys[j] for j in np.flatnonzero(rng.random(len(keys)) < 0.06)]
        b = [j for j in (0, 1, 2) if rng.random() < 0.15]
        d = rng.choice([0.0, 0.0, 3.0, -6.0, 7.0, 40.0, -133.0, 1500.0]), rng.choice([0.0, 0.0, -7.0, 12.0, 5.5])
        lines.append(line(keys=k, buttons=b, new_buttons=b[:1], dx=float(d[0]), dy=float(d[1]), hotbar=hot, tick=i))
    lines[0]["mouse"].update(buttons=[0], newButtons=[0])
    return lines


# Lines covering each rule, and what OpenAI's pipeline makes of them: written out from Video-Pre-Training at
# 095519fb, run_inverse_dynamics_model.py json_action_to_env_action + data_loader.py's stuck-attack and hotbar
# fixes (the loop in _vpt_rows above) + lib/actions.py CameraQuantizer.discretize + agent.py's null check.
VPT_LINES = [
    line(buttons=[0], new_buttons=[0], keys=[W]),  # 0 attack stuck down by the recorder
    line(buttons=[0], keys=[W, "key.keyboard.left.control"], dx=7.0, dy=-13.0),  # 1 still stuck; truncated camera
    line(buttons=[0, 1], dx=6.0),  # 2 0.9 degrees truncates to no turn
    line(keys=["key.keyboard.t"]),  # 3 an unmapped key only
    line(keys=["key.keyboard.escape"]),  # 4 ESC: an env action, no policy button
    line(buttons=[0], new_buttons=[0], dx=-133.0),  # 5 the player presses attack: unstuck
    line(buttons=[2]),  # 6 pickItem only
    line(hotbar=4),  # 7 a scroll: the hotbar field changed
    line(keys=["key.keyboard.f", "key.keyboard.e", "key.keyboard.9", "key.keyboard.space"], hotbar=4),  # 8
    line(dx=1500.0, dy=5.5),  # 9 a large turn; hotbar back to 0
    line(hotbar=4),  # 10
    line(keys=["key.keyboard.s", "key.keyboard.a", "key.keyboard.d", "key.keyboard.left.shift", "key.keyboard.q"],
         dy=-7.0, hotbar=8),  # 11
    line(keys=["key.keyboard.1"], buttons=[1]),  # 12
    line(dx=-6.9, dy=6.9),  # 13 +-1.035 degrees truncate to +-1
]
# (line, policy buttons pressed, other env buttons, camera [pitch, yaw], bins, null)
VPT_ROWS = [
    (0, ("forward",), (), [0.0, 0.0], [5, 5], False),
    (1, ("forward", "sprint"), (), [-1.0, 1.0], [4, 6], False),
    (2, ("use",), (), [0.0, 0.0], [5, 5], False),
    (3, (), (), [0.0, 0.0], [5, 5], True),
    (4, (), ("ESC",), [0.0, 0.0], [5, 5], True),
    (5, ("attack",), (), [0.0, -19.0], [5, 0], False),
    (6, (), ("pickItem",), [0.0, 0.0], [5, 5], True),
    (7, ("hotbar.5",), (), [0.0, 0.0], [5, 5], True),
    (8, ("jump", "inventory", "hotbar.9"), ("swapHands",), [0.0, 0.0], [5, 5], False),
    (9, ("hotbar.1",), (), [0.0, 225.0], [5, 10], False),
    (10, ("hotbar.5",), (), [0.0, 0.0], [5, 5], True),
    (11, ("back", "left", "right", "sneak", "drop", "hotbar.9"), (), [-1.0, 0.0], [4, 5], False),
    (12, ("use", "hotbar.1"), (), [0.0, 0.0], [5, 5], False),
    (13, (), (), [1.0, -1.0], [6, 4], False),
]


def test_conversion_as_vpt_computed_it(tmp_path):
    r = read(tmp_path, VPT_LINES)
    extra = {"ESC": r["esc"], "pickItem": r["pick_item"], "swapHands": r["swap_hands"]}
    for i, pressed, others, camera, bins, null in VPT_ROWS:
        assert r["buttons"][i].tolist() == row(*pressed), i
        assert tuple(k for k, v in extra.items() if v[i]) == others, i
        assert r["camera"][i].tolist() == camera and r["camera_bins"][i].tolist() == bins, i
        assert bool(r["is_null"][i]) == null, i


def test_conversion_matches_vpt_itself(tmp_path):
    vpt = vpt_reference()
    if vpt is None:
        pytest.skip("extra check: set VPT_REPO to a checkout of openai/Video-Pre-Training (the written-out cases run anyway)")
    ref = _vpt_rows(vpt, VPT_LINES)
    assert [(x[1].tolist(), x[2].tolist(), x[3]) for x in ref] == [(c, b, n) for _, _, _, c, b, n in VPT_ROWS]
    assert vpt.KEYBOARD_BUTTON_MAPPING == C.KEYBOARD_BUTTON_MAPPING
    lines = _random_lines(np.random.default_rng(0), 400)
    r = read(tmp_path, lines)
    ref = _vpt_rows(vpt, lines)
    assert (r["buttons"] == np.stack([x[0] for x in ref])).all()
    assert (r["camera"] == np.stack([x[1] for x in ref])).all()
    assert (r["camera_bins"] == np.stack([x[2] for x in ref])).all()
    assert r["is_null"].tolist() == [x[3] for x in ref]
    assert 0.05 < r["is_null"].mean() < 0.95


def test_frames_cursor_alignment_and_chunks(tmp_path):
    lines = [line(keys=[W], tick=i) for i in range(10)]
    lines[3] = line(tick=3)  # null: dropped with its frame
    lines[5] = line(keys=[W], gui=True, x=400.0, y=300.0)  # cursor at (200, 150) in the 640x360 frame
    lines[6] = line(keys=[W], gui=True, x=-10.0, y=700.0)  # partly outside: the visible part is drawn
    ep = write_episode(tmp_path, NAME, lines)
    rows = C.load_episode_actions(ep)
    assert rows["frame"].tolist() == [0, 1, 2, 4, 5, 6, 7, 8, 9]
    chunks = list(C.iter_episode_frames(ep, (360, 640), chunk=4))
    assert [c.shape for c in chunks] == [(4, 360, 640, 3), (4, 360, 640, 3), (1, 360, 640, 3)]
    frames = np.concatenate(chunks)
    assert frames.dtype == np.uint8
    # each kept frame is the one its row names (flat grey levels, through mp4 compression)
    levels = np.median(frames.reshape(len(frames), -1), axis=1)
    assert np.abs(levels - [frame_level(i) for i in rows["frame"]]).max() <= 8  # neighbours differ by 37

    # reference: decode, blend the cursor by hand, resize, BGR -> RGB
    cap = cv2.VideoCapture(str(ep.segments[0][0]))
    raw = [cap.read()[1] for _ in range(10)]
    cap.release()
    bgr, alpha = C.cursor_image()
    assert bgr.shape == (16, 16, 3) and alpha.shape == (16, 16, 1) and 60 < alpha.sum() < 120
    expect5 = raw[5].copy()
    region = expect5[150:166, 200:216]
    expect5[150:166, 200:216] = (region * (1 - alpha) + bgr * alpha).astype(np.uint8)
    got5 = frames[list(rows["frame"]).index(5)]
    assert np.array_equal(got5, expect5[..., ::-1])
    assert not np.array_equal(got5, raw[5][..., ::-1])
    changed = np.argwhere(np.any(got5 != raw[5][..., ::-1], axis=2))
    assert changed.min(0).tolist() >= [150, 200] and changed.max(0).tolist() <= [165, 215]
    assert (got5[150, 200] == 0).all() and (got5[156, 202] == 255).all()  # outline tip, white inside
    got6 = frames[list(rows["frame"]).index(6)]
    expect6 = raw[6].copy()  # cursor at (-5, 350): its columns 5.. and rows ..9 are inside the frame
    region = expect6[350:360, 0:11]
    expect6[350:360, 0:11] = (region * (1 - alpha[:10, 5:]) + bgr[:10, 5:] * alpha[:10, 5:]).astype(np.uint8)
    assert np.array_equal(got6, expect6[..., ::-1]) and not np.array_equal(got6, raw[6][..., ::-1])
    assert np.array_equal(frames[0], raw[0][..., ::-1])  # no GUI, no cursor

    # resized output: exactly cv2.INTER_LINEAR of the cursor-drawn frame, in RGB
    small = np.concatenate(list(C.iter_episode_frames(ep, (128, 96), chunk=64)))
    assert small.shape == (9, 128, 96, 3)
    ref = cv2.cvtColor(cv2.resize(expect5, (96, 128), interpolation=cv2.INTER_LINEAR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(small[list(rows["frame"]).index(5)], ref)
    # keeping null rows keeps their frames
    every = np.concatenate(list(C.iter_episode_frames(ep, (64, 64), C.ReaderOptions(drop_null=False), chunk=3)))
    assert len(every) == 10 == len(C.load_episode_actions(ep, C.ReaderOptions(drop_null=False))["frame"])


def test_find_episodes_pairs_and_joins(tmp_path):
    sess = "brave-teal-otter-0123456789ab"
    times = ["20220715-094908", "20220715-095408", "20220715-095908", "20220715-120000"]
    for j, t in enumerate(times):
        write_episode(tmp_path / "a", f"{sess}-{t}", simple_lines(3 + j))
    write_episode(tmp_path / "a", "other-name", simple_lines(2))
    write_episode(tmp_path / "b" / "deep", f"{sess}-{times[0]}", simple_lines(2))  # same stem elsewhere
    write_episode(tmp_path / ".partial", "hidden-one", simple_lines(2))
    lonely_mp4, lonely_jsonl = write_unpaired(tmp_path / "c")

    eps, problems = C.find_episodes(tmp_path)
    names = [e.name for e in eps]
    assert len(eps) == 6 and "other-name" in names and not any("hidden" in n for n in names)
    assert f"a/{sess}-{times[0]}" in names and f"b/deep/{sess}-{times[0]}" in names
    assert len(problems) == 2
    assert any(str(lonely_mp4) in p and "lonely-video.jsonl" in p for p in problems)
    assert any(str(lonely_jsonl) in p and "lonely-actions.mp4" in p for p in problems)

    joined, _ = C.find_episodes(tmp_path / "a", C.ReaderOptions(join_segments=True))
    by_name = {e.name: e for e in joined}
    # the 12:00 segment starts over 6 minutes after the last one ended at the latest: a new recording
    assert sorted(by_name) == [f"{sess}-20220715-094908", f"{sess}-20220715-120000", "other-name"]
    first = by_name[f"{sess}-20220715-094908"]
    assert [s[0].name for s in first.segments] == [f"{sess}-{t}.mp4" for t in times[:3]]
    assert [e.name for e in C.find_episodes(tmp_path / "b", C.ReaderOptions(join_segments=True))[0]] == [sess]
    rows = C.load_episode_actions(first, C.ReaderOptions(drop_null=False))
    assert rows["segment"].tolist() == [0] * 3 + [1] * 4 + [2] * 5
    parts = [C.read_episode_actions(j) for _, j in first.segments]
    assert (rows["buttons"] == np.concatenate([p["buttons"] for p in parts])).all()
    frames = np.concatenate(list(C.iter_episode_frames(first, (32, 32), C.ReaderOptions(drop_null=False), chunk=5)))
    assert len(frames) == 12

    with pytest.raises(C.EpisodeError, match="no such directory"):
        C.find_episodes(tmp_path / "nope")


def test_bad_input_messages(tmp_path):
    bad = write_bad_variants(tmp_path)

    def err(case, frames=False, **opts):
        ep = bad[case]
        with pytest.raises(C.EpisodeError) as e:
            if frames:
                list(C.iter_episode_frames(ep, (64, 64), C.ReaderOptions(**opts)))
            else:
                C.load_episode_actions(ep, C.ReaderOptions(**opts))
        return str(e.value), ep.segments[0]

    msg, (mp4, jsonl) = err("malformed_json")
    assert f"{jsonl}:3: not valid JSON" in msg
    msg, (mp4, jsonl) = err("non_utf8")
    assert f"{jsonl}:2: not valid UTF-8" in msg and "0xff" in msg
    msg, (mp4, jsonl) = err("missing_field")
    assert f"{jsonl}:2: missing field 'mouse.dx'" in msg
    for case, why in (("truncated_mp4", "(truncated: its 'mdat' box at byte "), ("corrupt_mp4", "(not an mp4: it does not")):
        msg, (mp4, jsonl) = err(case, frames=True)
        assert f"{mp4}: cannot open the video {why}" in msg
    # an mp4 whose boxes are whole but which has no index: the recorder stopped before writing it
    mp4 = tmp_path / "no-moov.mp4"
    mp4.write_bytes(struct.pack(">I4s", 16, b"ftyp") + b"isom\0\0\0\0" + struct.pack(">I4s", 12, b"mdat") + b"abcd")
    assert C.video_problem(mp4).startswith("no 'moov' box")
    # a recording stopped before it wrote anything: said so, not "does not start with an 'ftyp' box"
    (tmp_path / "empty.mp4").write_bytes(b"")
    (tmp_path / "stub.mp4").write_bytes(b"\0\0\0")
    assert C.video_problem(tmp_path / "empty.mp4") == "empty: the file has 0 bytes"
    assert C.video_problem(tmp_path / "stub.mp4") == "truncated: the file has only 3 bytes"
    msg, (mp4, jsonl) = err("more_lines")
    assert str(mp4) in msg and "6 frames" in msg and "8 lines" in msg and "--frame-slack 2" in msg
    msg, (mp4, jsonl) = err("fewer_lines", frames=True)
    assert str(mp4) in msg and "6 frames" in msg and "5 lines" in msg
    msg, _ = err("off_by_one")
    assert "6 frames" in msg and "7 lines" in msg

    # a slack of one frame keeps the matched part, the same rows for actions and frames
    for case, n in (("off_by_one", 6), ("fewer_lines", 5)):
        opts = C.ReaderOptions(frame_slack=1, drop_null=False)
        rows = C.load_episode_actions(bad[case], opts)
        frames = np.concatenate(list(C.iter_episode_frames(bad[case], (64, 64), opts)))
        assert len(rows["frame"]) == len(frames) == n

    p = tmp_path / "bad_types.jsonl"
    p.write_text(json.dumps(line(hotbar=11)) + "\n")
    with pytest.raises(C.EpisodeError, match=r"bad_types.jsonl:1: field 'hotbar' must be 0..8, got 11"):
        C.read_episode_actions(p)
    p.write_text(json.dumps(line()) + "\n\n" + json.dumps(line()) + "\n")
    with pytest.raises(C.EpisodeError, match=r"bad_types.jsonl:2: empty line"):
        C.read_episode_actions(p)
    rec = line()
    rec["mouse"]["dx"] = "12"
    p.write_text(json.dumps(rec) + "\n")
    with pytest.raises(C.EpisodeError, match=r"bad_types.jsonl:1: field 'mouse.dx' must be a number, got str"):
        C.read_episode_actions(p)


def _index_path():
    """OpenAI's find-cave index: ``$CONTRACTOR_INDEX``, else where the README's example finds it (../shared/data)."""
    p = Path(os.environ.get("CONTRACTOR_INDEX") or REPO / ".." / "shared" / "data" / "find-cave-Jul-28.json")
    return p if p.is_file() else None


def test_read_real_index_and_cli(capsys):
    path = _index_path()
    if path is None:
        pytest.skip("find-cave-Jul-28.json not present")
    urls = C.read_index(path)
    assert len(urls) == 5466
    assert urls[0] == "https://openaipublic.blob.core.windows.net/minecraft-rl/data/find-cave/cheeky-cornflower-setter-00467564a5cd-20220715-094908.mp4"
    assert all(u.endswith(".mp4") for u in urls)
    assert contractor_cli.main(["urls", str(path), "--limit", "2"]) == 0
    out = capsys.readouterr()
    assert out.out.splitlines() == [urls[0], urls[0][:-4] + ".jsonl", urls[1], urls[1][:-4] + ".jsonl"]
    assert "network access" in out.err


def test_bad_index_and_offline_download(tmp_path, capsys):
    p = tmp_path / "idx.json"
    p.write_text(json.dumps({"basedir": "http://127.0.0.1:9/", "relpaths": ["a/x.mp4", 3]}))
    with pytest.raises(C.EpisodeError, match=r"idx.json: relpaths\[1\] must be a non-empty string"):
        C.read_index(p)
    p.write_text('{"basedir": "x", ')
    with pytest.raises(C.EpisodeError, match=r"idx.json:1: not valid JSON"):
        C.read_index(p)
    p.write_text(json.dumps({"basedir": "http://127.0.0.1:9", "relpaths": ["a/x.mp4"]}))
    assert C.read_index(p) == ["http://127.0.0.1:9/a/x.mp4"]
    assert contractor_cli.main(["download", str(p), "--out", str(tmp_path / "dl")]) == 2
    err = capsys.readouterr().err
    assert "http://127.0.0.1:9/a/x.mp4: download failed" in err and "needs network access" in err
    assert not list((tmp_path / "dl").iterdir())


def _expected_from_truth(truth):
    """What VPT's conversion makes of what the scripted player physically did (not of the recorded jsonl)."""
    n = len(truth)
    buttons = np.zeros((n, 20), np.uint8)
    camera = np.zeros((n, 2))
    json_null = np.ones(n, bool)
    last = 0
    for i, t in enumerate(truth):
        for k in t["keys"]:
            if k in C.KEYBOARD_BUTTON_MAPPING:
                json_null[i] = False
                if C.KEYBOARD_BUTTON_MAPPING[k] in A.BUTTONS:
                    buttons[i, A.BUTTONS.index(C.KEYBOARD_BUTTON_MAPPING[k])] = 1
        for code, name in ((0, "attack"), (1, "use"), (2, None)):
            if code in t["mouse_buttons"]:
                json_null[i] = False
                if name:
                    buttons[i, A.BUTTONS.index(name)] = 1
        camera[i] = np.trunc(t["dy"] * 0.15), np.trunc(t["dx"] * 0.15)
        json_null[i] &= t["dx"] == 0 and t["dy"] == 0
        if t["hotbar"] != last:
            buttons[i, A.BUTTONS.index(f"hotbar.{t['hotbar'] + 1}")] = 1
        last = t["hotbar"]
    return buttons, camera, json_null


def test_synthetic_episode_reads_back_as_the_player_pressed(tmp_path):
    from jaxadapter.data import synthetic as S

    frames = 240
    ep = S.write_episode(tmp_path, seed=0, index=3, frames=frames)  # index 3: starts with a stuck attack
    truth = [t for _, _, t in S.simulate_episode(0, 3, frames, render=False)]
    recorded = [json.loads(s) for s in ep.segments[0][1].read_text().splitlines()]
    assert recorded[0]["mouse"]["newButtons"] == [0] and 0 not in truth[0]["mouse_buttons"]
    stuck = [i for i, (r, t) in enumerate(zip(recorded, truth)) if 0 in r["mouse"]["buttons"] and 0 not in t["mouse_buttons"]]
    assert len(stuck) > 10  # the recorder reported attack the player never pressed

    rows = C.load_episode_actions(ep, C.ReaderOptions(drop_null=False))
    buttons, camera, json_null = _expected_from_truth(truth)
    assert (rows["buttons"] == buttons).all()
    assert (rows["camera"] == camera).all()
    policy_null = ~buttons.any(1) & (A.camera_to_bins(camera) == 5).all(1)
    assert (rows["is_null"] == (json_null | policy_null)).all()
    assert rows["buttons"][:, 0].sum() > 0 and rows["camera"].any() and rows["is_null"].any() and not rows["is_null"].all()
    kept = C.load_episode_actions(ep)
    assert len(kept["frame"]) == int((~rows["is_null"]).sum())
    n = sum(len(c) for c in C.iter_episode_frames(ep, (128, 128), chunk=50))
    assert n == len(kept["frame"])
