"""The truth backbone (jaxadapter/backbones/truth.py): its features against the world's own ray hits and state,
and its cache against an independent replay of each recording's simulation."""

import shutil

import numpy as np
import pytest

from jaxadapter.backbones import load_backbone, truth
from jaxadapter.data import features as F
from jaxadapter.data import synthetic as S
from jaxadapter.data.extract import extract
from jaxadapter.errors import BackboneError, ExtractError


def _facing_log(cell_x: int) -> tuple[S.World, S.Rays]:
    """A world of air inside bedrock, the player at (10.5, 10.5) looking along +x, level (pitch 0), at a log in
    cell ``(cell_x, 10)``: its face is ``cell_x - 10.5`` away."""
    w = S.World(np.random.default_rng(0))
    w.grid[1:-1, 1:-1] = S.AIR
    w.x, w.y, w.yaw, w.pitch, w.z = 10.5, 10.5, 0.0, 0.0, 0.0
    w.sneaking = w.sprinting = w.gui_open = False
    w.hotbar = 4
    w.grid[10, cell_x] = S.LOG
    return w, w.raycast()


def test_a_log_under_the_crosshair_within_and_beyond_reach():
    near, rays = _facing_log(13)
    f = truth.encode_frame(near, rays)
    assert rays.crosshair is not None  # the world says attack reaches it
    assert f[truth.CROSSHAIR + truth.KINDS.index("oak_log")] == 1 and f[truth.CROSSHAIR : truth.REACH].sum() == 1
    assert f[truth.REACH] == 1 and f[truth.GUI] == 0 and f[truth.HOTBAR + 4] == 1 and f[truth.HOTBAR : truth.PITCH].sum() == 1
    assert f[truth.PITCH] == pytest.approx(0.5)
    # the centre groups (columns 70-89) see the log's face, 2.5 blocks away; the outer ones bedrock far off or fog
    log = truth.KINDS.index("oak_log")
    groups = f[: truth.CROSSHAIR].reshape(truth.GROUPS, truth.GROUP_DIMS)
    assert groups[7, log] == 1 and groups[8, log] == 1
    assert groups[8, -1] * S.VIEW_DIST == pytest.approx(float(rays.dist[80:90].min()))
    assert groups[8, -1] * S.VIEW_DIST == pytest.approx(2.5, abs=1e-6)
    assert groups[0, log] == 0 and np.allclose(groups[:, : len(truth.KINDS)].sum(1), 1)
    assert f[truth.AHEAD] * S.VIEW_DIST == pytest.approx(2.5, abs=1e-6)
    far, rays = _facing_log(17)
    f = truth.encode_frame(far, rays)
    assert rays.crosshair is None and f[truth.REACH] == 0
    assert f[truth.CROSSHAIR + log] == 1  # still the block the crosshair is on, out of reach
    # looking at the floor: no block face under the crosshair
    near.pitch = 60.0
    f = truth.encode_frame(near, near.raycast())
    assert f[truth.CROSSHAIR + 0] == 1 and f[truth.REACH] == 0


def test_features_follow_the_rays_and_state_of_a_recorded_episode():
    """Over an episode, every field is the simulation's own: the column kinds are the ray hits', the
    crosshair reach is ``rays.crosshair``, GUI, hotbar and pitch are the recorder line's state fields."""
    sim = S.Simulation(0, 1)
    seen_gui = seen_reach = seen_target = 0
    for i in range(400):
        _, state = sim.observe(render=False)
        w, r = sim.world, sim.rays
        f = truth.encode_frame(w, r)
        kinds = np.where(r.dist >= S.VIEW_DIST, 0, r.block)
        for g in range(truth.GROUPS):
            cols = kinds[g * 10 : (g + 1) * 10]
            assert np.array_equal(f[g * 10 : g * 10 + 9] * 10, np.bincount(cols, minlength=9)), (i, g)
            assert f[g * 10 + 9] == np.float32(r.dist[g * 10 : (g + 1) * 10].min() / S.VIEW_DIST)
        assert f[truth.REACH] == (r.crosshair is not None)
        if r.crosshair is not None:  # the cell attack would crack is the block the crosshair one-hot names
            cx, cy = r.crosshair
            assert f[truth.CROSSHAIR + int(w.grid[cy, cx])] == 1
        assert f[truth.GUI] == state["isGuiOpen"] and f[truth.HOTBAR + state["hotbar"]] == 1
        assert f[truth.PITCH] * 180 - 90 == pytest.approx(state["pitch"], abs=1e-3)
        seen_gui += state["isGuiOpen"]
        seen_reach += r.crosshair is not None
        lab = truth.frame_labels(w, r)
        assert lab["truth_reach"] == f[truth.REACH] and f[truth.CROSSHAIR + lab["truth_crosshair"]] == 1
        assert lab["truth_wall"] == (f[truth.AHEAD] * S.VIEW_DIST < 1.5)
        seen_target += lab["truth_target"] > 0
        assert (lab["truth_target"] > 0) == bool((np.isin(r.block, S.TARGETS) & (r.dist < 12)).any())
        sim.step(sim.decide())
    assert seen_gui and seen_reach and seen_target  # the episode shows each of them


def test_the_cache_is_the_replay_of_each_recording(tmp_path):
    """Extracted through the feature cache, row i of an episode is the frame ``frame[i]`` of its simulation
    (null rows dropped: the rows skip frames), replayed here independently."""
    data = tmp_path / "data"
    S.write_dataset(data, 2, 60, 7, progress=False)
    bb = load_backbone(truth.save_folder(tmp_path / "truth"))
    summary = extract(bb, data, tmp_path / "cache", progress=False, log=lambda *a: None)
    assert summary["ok"] and summary["null_dropped"] > 0
    cache = F.open_cache(tmp_path / "cache")
    assert cache.kind == "truth" and cache.feature_dim == 192
    for ep in cache.episodes:
        o = S.origin(data, ep.name)
        frames = np.asarray(ep.array("frame"))
        assert len(frames) < 60 and frames[-1] > len(frames) - 1  # rows are not every frame
        sim, want, labels = S.Simulation(o.seed, o.index), {}, {}
        for i in range(60):
            sim.observe(render=False)
            want[i] = truth.encode_frame(sim.world, sim.rays)
            labels[i] = truth.frame_labels(sim.world, sim.rays)
            sim.step(sim.decide())
        expect = np.stack([want[int(k)] for k in frames]).astype(np.float16)
        assert np.array_equal(np.asarray(ep.features), expect)
        for key in truth.LABELS:  # the probes' labels, stored beside them
            assert np.array_equal(ep.array(key), [labels[int(k)][key] for k in frames])


def test_real_recordings_are_refused_with_their_name(tmp_path):
    data = tmp_path / "data"
    S.write_dataset(data, 1, 30, 7, progress=False)
    real = tmp_path / "real"
    real.mkdir()
    for p in data.glob("*.*"):
        if p.suffix in (".mp4", ".jsonl"):
            shutil.copy(p, real / p.name)
    bb = load_backbone(truth.save_folder(tmp_path / "truth"))
    name = S.segment_names(7, 0, 30)[0]
    with pytest.raises(ExtractError, match=f"recording '{name}' is not a synthetic one"):
        extract(bb, real, tmp_path / "cache", progress=False, log=lambda *a: None)
    with pytest.raises(BackboneError, match="not frames"):
        bb.stream().encode(np.zeros((1, 90, 160, 3), np.uint8))


def test_the_plan_variant_is_the_players_own_hidden_state(tmp_path):
    """``plan: true``: dims 0:192 are the plain features, dims 192:256 the scripted player's state before it
    decides at that frame (mode, timer, overlay counters, sprint/look/cooldown counters, jitter, target)."""
    sim = S.Simulation(0, 1)
    seen = {"overlay": 0, "target": 0, "modes": set()}
    for _ in range(400):
        sim.observe(render=False)
        p, w = sim.player, sim.world
        f = truth.encode_plan(p, w)
        assert f.shape == (truth.PLAN_WIDTH - truth.WIDTH,) and f.dtype == np.float32 and 0 <= f.min() and f.max() <= 1

        def dims(name):
            lo, n = truth.PLAN_LAYOUT[name]
            return f[lo - truth.WIDTH : lo - truth.WIDTH + n]

        assert truth.MODES[int(np.argmax(dims("mode")))] == p.mode and dims("mode").sum() == 1
        assert dims("timer")[2] == (p.timer <= 1) and dims("timer")[1] == pytest.approx(min(max(p.timer, 0), 40) / 40)
        for k, v in zip(truth.OVERLAY_KEYS, dims("overlay")):
            assert v == pytest.approx(1 / max(p.overlay[k], 1) if k in p.overlay else 0.0)
        assert set(p.overlay) <= set(truth.OVERLAY_KEYS)  # every counter the player keeps has its dim
        assert dims("sprint")[0] == (p.sprint_left > 0) and dims("look")[0] == (p.look_left > 0)
        assert dims("cooldown")[0] == (p.cooldown > 0)
        assert dims("jitter")[0] == pytest.approx(min(max(p.jx / 24 + 0.5, 0), 1), abs=1e-6)
        assert dims("target")[0] == (p.target is not None)
        seen["overlay"] += bool(p.overlay)
        seen["target"] += p.mode == "target"
        seen["modes"].add(p.mode)
        sim.step(sim.decide())
    assert seen["overlay"] and seen["target"] and len(seen["modes"]) >= 4  # the episode exercises them

    data = tmp_path / "data"
    S.write_dataset(data, 1, 60, 7, progress=False)
    bb = load_backbone(truth.save_folder(tmp_path / "truth-plan", plan=True))
    assert bb.feature_dim == truth.PLAN_WIDTH
    assert bb.identity != load_backbone(truth.save_folder(tmp_path / "truth")).identity
    extract(bb, data, tmp_path / "cache", progress=False, log=lambda *a: None)
    cache = F.open_cache(tmp_path / "cache")
    assert cache.feature_dim == truth.PLAN_WIDTH
    ep = cache.episodes[0]
    o = S.origin(data, ep.name)
    sim, want = S.Simulation(o.seed, o.index), {}
    for i in range(60):
        sim.observe(render=False)
        want[i] = np.concatenate([truth.encode_frame(sim.world, sim.rays), truth.encode_plan(sim.player, sim.world)])
        sim.step(sim.decide())
    expect = np.stack([want[int(k)] for k in np.asarray(ep.array("frame"))]).astype(np.float16)
    assert np.array_equal(np.asarray(ep.features), expect)
