"""jaxadapter.synthetic: format, determinism, idempotence, class balance, visible consequences, ray caster."""

import collections
import hashlib
import json
import math
import os

import cv2
import numpy as np
import pytest

from jaxadapter import actions as A
from jaxadapter import synthetic as synthetic_cli
from jaxadapter.data import contractor as C
from jaxadapter.data import synthetic as S

SCHEMA = {
    "mouse": {"x", "y", "dx", "dy", "scaledX", "scaledY", "dwheel", "buttons", "newButtons"},
    "keyboard": {"keys", "newKeys", "chars"},
}
TOP = {"mouse", "keyboard", "isGuiOpen", "isGuiInventory", "hotbar", "yaw", "pitch", "xpos", "ypos", "zpos", "tick",
       "milli", "inventory", "serverTick", "serverTickDurationMs", "stats"}


def digest(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def files_digest(eps):
    return [(m.name, digest(m), j.name, digest(j)) for e in eps for m, j in e.segments]


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn")
    eps = S.write_dataset(out, episodes=2, frames=60, seed=3, progress=False)
    return out, eps


def test_format(small):
    out, eps = small
    assert len(eps) == 2 and all(len(e.segments) == 1 for e in eps)
    for e in eps:
        mp4, jsonl = e.segments[0]
        assert C.SEGMENT_NAME_RE.match(e.name) and mp4.name == e.name + ".mp4" and jsonl.parent == out
        alias = e.name.rsplit("-", 3)[0]
        assert len(alias.split("-")) == 3 and len(e.name.rsplit("-", 3)[1]) == 12
        cap = cv2.VideoCapture(str(mp4))
        assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT), cap.get(cv2.CAP_PROP_FPS)) == (640, 360, 20)
        n = 0
        while cap.read()[0]:
            n += 1
        cap.release()
        lines = [json.loads(s) for s in jsonl.read_text().splitlines()]
        assert n == len(lines) == 60
        for i, rec in enumerate(lines):
            assert set(rec) == TOP
            for k, fields in SCHEMA.items():
                assert set(rec[k]) == fields
            assert isinstance(rec["hotbar"], int) and 0 <= rec["hotbar"] <= 8
            assert isinstance(rec["mouse"]["buttons"], list) and isinstance(rec["keyboard"]["keys"], list)
            assert rec["milli"] == lines[0]["milli"] + 50 * i and rec["tick"] == lines[0]["tick"] + i
    found, problems = C.find_episodes(out)
    assert [f.name for f in found] == sorted(e.name for e in eps) and problems == []


def test_deterministic_by_seed(small, tmp_path):
    out, eps = small
    again = S.write_dataset(tmp_path / "a", episodes=2, frames=60, seed=3, progress=False)
    assert files_digest(again) == files_digest(eps)
    # episode i does not depend on how many episodes are written, and T frames are a prefix of more
    one = S.write_dataset(tmp_path / "b", episodes=1, frames=40, seed=3, progress=False)
    assert one[0].name == eps[0].name
    assert one[0].segments[0][1].read_text().splitlines() == eps[0].segments[0][1].read_text().splitlines()[:40]
    other = S.write_dataset(tmp_path / "c", episodes=1, frames=60, seed=4, progress=False)
    assert other[0].name != eps[0].name and digest(other[0].segments[0][1]) != digest(eps[0].segments[0][1])


def test_writers_side_by_side_write_the_same_bytes(small, tmp_path, capsys):
    out, eps = small
    two = S.write_dataset(tmp_path / "a", episodes=2, frames=60, seed=3, progress=True, workers=2)
    assert files_digest(two) == files_digest(eps)
    assert "120/120" in capsys.readouterr().err  # the bar counts every episode's frames, written elsewhere
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == sorted(
        [S.ORIGINS] + [p.name for e in eps for p in e.segments[0]])
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / ".partial").write_text("a file where the writers want a folder")
    with pytest.raises(OSError, match=r"writing the synthetic episodes failed: .*\.partial"):
        S.write_dataset(tmp_path / "b", episodes=2, frames=10, seed=3, progress=False, workers=2)


def test_idempotent_and_rewrites_half_written(tmp_path):
    eps = S.write_dataset(tmp_path, episodes=2, frames=30, seed=1, progress=False)
    before = files_digest(eps)
    mp4, jsonl = eps[1].segments[0]
    stamp = os.stat(mp4).st_mtime_ns, os.stat(eps[0].segments[0][0]).st_mtime_ns
    S.write_dataset(tmp_path, episodes=2, frames=30, seed=1, progress=False)
    assert (os.stat(mp4).st_mtime_ns, os.stat(eps[0].segments[0][0]).st_mtime_ns) == stamp  # skipped
    jsonl.write_text("\n".join(jsonl.read_text().splitlines()[:10]) + "\n")  # half-written
    mp4.unlink()
    S.write_dataset(tmp_path, episodes=2, frames=30, seed=1, progress=False)
    assert files_digest(eps) == before
    assert not (tmp_path / ".partial").exists() and sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [S.ORIGINS] + [p.name for e in eps for p in e.segments[0]]
    )


def test_a_warm_run_says_already_there_instead_of_a_bar(tmp_path, capsys):
    S.write_dataset(tmp_path, episodes=2, frames=20, seed=5, progress=True, segment_frames=8)
    first = capsys.readouterr().err
    assert "already there" not in first and "40/40" in first  # a bar over the 2 x 20 frames written
    S.write_dataset(tmp_path, episodes=2, frames=20, seed=5, progress=True, segment_frames=8)
    warm = capsys.readouterr().err
    assert warm == f"synthetic: all 2 episode(s) of 20 frames already there in {tmp_path}\n"
    S.write_dataset(tmp_path, episodes=3, frames=20, seed=5, progress=True, segment_frames=8)
    err = capsys.readouterr().err
    assert f"synthetic: 2 of 3 episode(s) of 20 frames already there in {tmp_path}; writing 1\n" in err
    assert "20/20" in err and "/60" not in err and "/40" not in err  # the bar counts the frames it writes
    with pytest.raises(ValueError, match="segment_frames must be > 0, got 0"):
        S.write_dataset(tmp_path, episodes=1, frames=20, seed=5, progress=False, segment_frames=0)


def test_segments_join_back_to_the_episode(tmp_path):
    whole = S.write_dataset(tmp_path / "whole", episodes=1, frames=50, seed=2, progress=False)[0]
    segs = S.write_dataset(tmp_path / "segs", episodes=1, frames=50, seed=2, progress=False, segment_frames=20)[0]
    assert len(segs.segments) == 3 and segs.name == whole.name.rsplit("-", 2)[0]
    joined, problems = C.find_episodes(tmp_path / "segs", C.ReaderOptions(join_segments=True))
    assert problems == [] and [e.name for e in joined] == [segs.name]
    assert [s[1].name for s in joined[0].segments] == [s[1].name for s in segs.segments]
    lines = [s for _, j in segs.segments for s in j.read_text().splitlines()]
    assert lines == whole.segments[0][1].read_text().splitlines()
    opts = C.ReaderOptions(drop_null=False)
    assert len(C.load_episode_actions(joined[0], opts)["frame"]) == 50


def _read_lines(tmp_path, seed, index, frames):
    recs, truth = [], []
    for _, rec, tr in S.simulate_episode(seed, index, frames, render=False):
        recs.append(rec)
        truth.append(tr)
    p = tmp_path / f"ep{index}.jsonl"
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    return recs, truth, C.read_episode_actions(p)


def test_class_imbalance_like_human_play(tmp_path):
    rows = [_read_lines(tmp_path, 0, i, 900)[2] for i in range(3)]
    null = np.concatenate([r["is_null"] for r in rows])
    keep = ~null
    bc = np.concatenate([r["button_class"] for r in rows])[keep]
    buttons = np.concatenate([r["buttons"] for r in rows])[keep]
    cc = np.concatenate([r["camera_class"] for r in rows])[keep]
    freq = dict(zip(A.BUTTONS, buttons.mean(0)))
    assert 0.03 < null.mean() < 0.4
    assert freq["forward"] > 0.3 and freq["forward"] == max(freq.values())
    assert 0.05 < freq["attack"] < 0.5
    for rare in ("jump", "sprint", "use", "left", "right", "back", "sneak"):
        assert 0 < freq[rare] < 0.06, rare
    assert 0 < sum(freq[f"hotbar.{i}"] for i in range(1, 10)) < 0.05 and 0 < freq["inventory"] < 0.02
    top = collections.Counter(bc.tolist()).most_common()
    shares = np.array([c for _, c in top]) / len(bc)
    assert shares[:4].sum() > 0.6 and len(top) >= 15 and shares[0] < 0.5
    assert {k for k, _ in top[:4]} <= {288, 289, 1, 4, 5, 0}  # forward, forward+camera, camera, attack(+camera), no-op
    assert 0.2 < (cc == 60).mean() < 0.8 and len(set(cc.tolist())) >= 20


# ------------------------------------------------------------------------------- consequences


def room(target=S.STONE):
    """A 9x9 room, the player in the middle facing +x with a block two cells ahead."""
    w = S.World(np.random.default_rng(0))
    g = np.full((9, 9), S.AIR, np.uint8)
    g[0, :] = g[-1, :] = g[:, 0] = g[:, -1] = S.BEDROCK
    g[4, 6] = target
    g[2, 2] = S.LOG
    w.grid = g
    w.x, w.y, w.yaw, w.pitch, w.z = 4.5, 4.5, 0.0, 10.0, 0.0
    w.inventory = [None] * 36
    w.inventory[0] = ["torch", 3]
    w.hotbar, w.gui_open, w.sprinting, w.sneaking = 0, False, False, False
    return w


def advance(w, intents):
    prev = S.Intent()
    for it in intents:
        w.step(it, prev, w.raycast())
        prev = it
    return w.render(w.raycast())


def test_noop_keeps_the_frame_and_camera_or_walking_change_it():
    w = room()
    f0 = w.render(w.raycast())
    assert np.array_equal(advance(w, [S.Intent()] * 3), f0)
    turned = advance(room(), [S.Intent(dx=100)])  # 15 degrees
    assert np.abs(turned.astype(int) - f0).mean() > 5
    looked = advance(room(), [S.Intent(dy=-100)])
    assert np.abs(looked.astype(int) - f0).mean() > 5
    w = room()
    walked = advance(w, [S.Intent(keys=frozenset({S.KEY_W}))] * 4)
    assert w.x > 4.5 + 0.8 and np.abs(walked.astype(int) - f0).mean() > 2
    w = room()
    jumped = advance(w, [S.Intent(keys=frozenset({S.KEY_SPACE}))] * 3)
    assert w.z > 0.5 and np.abs(jumped.astype(int) - f0).mean() > 2


def test_attack_cracks_then_breaks_the_block():
    w = room(S.DIRT)
    rays = w.raycast()
    assert rays.crosshair == (6, 4)
    f0 = w.render(rays)
    hold = S.Intent(buttons=frozenset({0}))
    hardness = S.BLOCKS[S.DIRT][2]
    cracked = advance(w, [hold] * (hardness // 2))
    centre = (slice(120, 240), slice(260, 380))
    diff = np.abs(cracked.astype(int) - f0)
    assert w.grid[4, 6] == S.DIRT and diff[centre].mean() > 3 * max(diff[:100].mean(), 0.1)
    advance(w, [hold] * (hardness - hardness // 2))
    assert w.grid[4, 6] == S.AIR and ["dirt", 1] in w.inventory
    assert w.stats["minecraft.mine_block:minecraft.dirt"] == 1
    # releasing attack resets the progress, as in Minecraft
    w = room(S.DIRT)
    advance(w, [hold] * (hardness - 1) + [S.Intent()] + [hold] * 2)
    assert w.grid[4, 6] == S.DIRT


def test_inventory_gui_and_hotbar_highlight():
    w = room()
    f0 = w.render(w.raycast())
    f1 = advance(w, [S.Intent(keys=frozenset({S.KEY_E}))])
    assert w.gui_open
    panel = (slice(S.GUI_Y0 + 4, S.GUI_Y0 + 8), slice(S.GUI_X0 + 100, S.GUI_X0 + 140))
    assert (f1[panel] == 198).all() and not (f0[panel] == 198).all()
    # the mouse moves the (unrecorded) cursor; a click picks the stack in slot 0 up, a second puts it in slot 5
    cx, cy = S.slot_center(0)
    e = S.Intent(keys=frozenset({S.KEY_E}))
    moves = [S.Intent(dx=int(cx * 2 - 640), dy=int(cy * 2 - 360)), S.Intent(buttons=frozenset({0})), S.Intent()]
    tx, ty = S.slot_center(5)
    moves += [S.Intent(dx=int(tx * 2 - cx * 2), dy=0), S.Intent(buttons=frozenset({0})), S.Intent()]
    prev = e
    for it in moves:
        w.step(it, prev, w.raycast())
        prev = it
    assert w.inventory[0] is None and w.inventory[5] == ["torch", 3]
    w.step(e, S.Intent(), w.raycast())
    assert not w.gui_open
    w = room()
    f0 = w.render(w.raycast())
    f5 = advance(w, [S.Intent(keys=frozenset({S.KEY_DIGITS[4]}))])
    assert w.hotbar == 4
    bar = f5[S.HOTBAR_Y0 - 2 :, :] != f0[S.HOTBAR_Y0 - 2 :, :]
    assert bar.any() and np.array_equal(f5[:250], f0[:250])  # the view above the hand is unchanged
    advance(w, [S.Intent(wheel=-1)])
    assert w.hotbar == 5


def _dda(w, yaw):
    """A plain per-column DDA ray caster (Lode Vandevenne's formulation), the reference for World.raycast."""
    th = math.radians(yaw)
    t = math.tan(math.radians(S.HFOV_DEG) / 2)
    out = []
    for c in range(S.RW):
        cam = 2 * (c + 0.5) / S.RW - 1
        rx, ry = math.cos(th) - math.sin(th) * t * cam, math.sin(th) + math.cos(th) * t * cam
        mx, my = int(w.x), int(w.y)
        ddx, ddy = abs(1 / rx) if rx else 1e30, abs(1 / ry) if ry else 1e30
        sx, sy = (-1 if rx < 0 else 1), (-1 if ry < 0 else 1)
        sdx = (w.x - mx) * ddx if rx < 0 else (mx + 1 - w.x) * ddx
        sdy = (w.y - my) * ddy if ry < 0 else (my + 1 - w.y) * ddy
        while True:
            if sdx < sdy:
                mx, sdx, side = mx + sx, sdx + ddx, 0
            else:
                my, sdy, side = my + sy, sdy + ddy, 1
            if w.grid[my, mx] != S.AIR:
                break
        out.append((sdx - ddx if side == 0 else sdy - ddy, mx, my, side))
    return out


def test_raycast_matches_a_plain_dda():
    rng = np.random.default_rng(7)
    checked = 0
    for seed in range(3):
        w = S.World(np.random.default_rng(seed))
        for yaw in rng.uniform(0, 360, 3):
            w.yaw = float(yaw)
            r = w.raycast()
            for c, (d, mx, my, side) in enumerate(_dda(w, w.yaw)):
                if d <= S.VIEW_DIST:
                    assert abs(r.dist[c] - max(d, 1e-3)) < 1e-6 and (r.cell_x[c], r.cell_y[c], r.side[c]) == (mx, my, side)
                    checked += 1
    assert checked > 1000


def test_cli(tmp_path, capsys):
    assert synthetic_cli.main(["--out", str(tmp_path), "--episodes", "1", "--frames", "8", "--seed", "5", "--no-progress"]) == 0
    assert len(list(tmp_path.glob("*.mp4"))) == 1 and len(list(tmp_path.glob("*.jsonl"))) == 1
    assert "1 episode(s)" in capsys.readouterr().out


def test_origins_name_each_recordings_simulation(tmp_path):
    """synthetic.json maps every name the reader gives a recording (a whole episode, each segment, a joined
    session) to its (seed, index, first frame); a second seed's write keeps the first's entries."""
    whole = S.write_dataset(tmp_path, episodes=2, frames=12, seed=3, progress=False)
    split = S.write_dataset(tmp_path / "split", episodes=1, frames=12, seed=4, progress=False, segment_frames=5)
    assert [S.origin(tmp_path, ep.name) for ep in whole] == [S.Origin(3, 0, 0), S.Origin(3, 1, 0)]
    stems = [m.stem for m, _ in split[0].segments]
    assert [S.origin(tmp_path / "split", n) for n in stems] == [S.Origin(4, 0, k) for k in (0, 5, 10)]
    joined, _ = C.find_episodes(tmp_path / "split", C.ReaderOptions(join_segments=True))
    assert S.origin(tmp_path / "split", joined[0].name) == S.Origin(4, 0, 0)
    S.write_dataset(tmp_path, episodes=1, frames=12, seed=9, progress=False)
    assert S.origin(tmp_path, whole[1].name) == S.Origin(3, 1, 0)
    assert S.origin(tmp_path, "not-a-recording") is None and S.origin(tmp_path / "none", whole[0].name) is None
    # the frames a segment's origin names are the simulation's own: segment 2's first line is frame 5's
    lines = [json.loads(x) for x in split[0].segments[1][1].read_text().splitlines()]
    recs = [rec for _, rec, _ in S.simulate_episode(4, 0, 12, render=False)]
    assert lines[0] == recs[5]
