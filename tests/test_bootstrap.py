"""jaxadapter.training.bootstrap: the runs' per-window validation values, and the paired bootstrap of two runs."""

import json

import numpy as np
import pytest
from test_training import CFG, make_standin

from jaxadapter.training import bootstrap, experiment
from jaxadapter.training import loop as training


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A run of ``CFG`` on the stand-in cache: ``(cache, run folder, record)``."""
    cache, run_dir = make_standin(seed=4), tmp_path_factory.mktemp("bootstrap") / "run"
    # no curves.png (a figure and matplotlib's import): what is read here is the per-window file and the records
    return cache, run_dir, training.train(cache, run_dir, CFG, log=lambda m: None, last_curves=False)


def test_a_runs_per_window_values_give_back_its_printed_aggregates(run):
    cache, run_dir, rec = run
    w = bootstrap.read_windows(run_dir / training.VAL_WINDOWS)
    val = training.prepare_data(cache, CFG).val
    info = json.loads((run_dir / training.RUN_JSON).read_text())
    assert w["epoch"] == CFG.epochs and w["window"] == CFG.window and w["episodes"] == info["split"]["val"]
    np.testing.assert_array_equal(w["episode"], val.episode)
    np.testing.assert_array_equal(w["start"], val.start)
    assert w["change"].dtype == bool and 0 < w["change"].sum() < len(val)
    last, got = rec["epochs"][-1], bootstrap.means(w)
    for key in ("ce", "mae", "ce_change", "mae_change"):
        assert got[key] == pytest.approx(last[f"val_{key}"], rel=1e-6), key  # float32 sums against float64
    table = experiment.format_table({"runs": [{**rec, "name": "run", "ablation": "none"}], "baselines": {}})
    row = table.splitlines()[2].split()  # the last epoch's line: run, epoch, train loss, val CE, val MAE, ...
    assert row[3:5] == [f"{got['ce']:.4f}", f"{got['mae']:.4f}"]


def test_a_finished_run_resumed_scores_its_windows_again(run, tmp_path):
    cache, run_dir, _ = run
    before = bootstrap.read_windows(run_dir / training.VAL_WINDOWS)
    again = tmp_path / "again"
    again.mkdir()
    for name in (training.RUN_JSON, training.CHECKPOINT, training.METRICS):
        (again / name).write_bytes((run_dir / name).read_bytes())
    rec = training.train(cache, again, CFG, resume=True, log=lambda m: None, last_curves=False)
    assert [e["epoch"] for e in rec["epochs"]] == [1, 2]  # nothing trained
    after = bootstrap.read_windows(again / training.VAL_WINDOWS)
    for key in ("episode", "start", "ce", "mae", "change"):
        np.testing.assert_array_equal(after[key], before[key])


def test_the_per_window_file_is_replaced_by_an_overwrite():
    assert training.VAL_WINDOWS in experiment.RUN_OWNED


def _windows(n_episodes=2, length=600, seed=0, window=8) -> dict:
    """Synthetic per-window values: CEs around 2 with a slow drift per episode, a change step in five."""
    rng = np.random.default_rng(seed)
    starts = length - window + 1
    episode = np.repeat(np.arange(n_episodes), starts)
    start = np.tile(np.arange(starts), n_episodes)
    drift = np.sin(start / 40.0 + episode)  # correlated within an episode
    ce = (2.0 + 0.3 * drift + 0.3 * rng.normal(size=episode.size)).astype(np.float32)
    mae = (0.05 + 0.01 * drift + 0.01 * rng.random(episode.size)).astype(np.float32)
    return {"episode": episode, "start": start, "ce": ce, "mae": mae, "change": rng.random(episode.size) < 0.2,
            "epoch": 3, "window": window, "episodes": [f"ep{i}" for i in range(n_episodes)]}


def test_few_episodes_are_cut_into_blocks_and_many_are_the_units():
    few = _windows(n_episodes=2, length=600)
    unit, strata, desc = bootstrap.units(few)
    assert desc == {"unit": "block", "units": 12, "episodes": 2, "block_steps": 99}  # 593 starts: 6 of 99 steps
    assert [s.tolist() for s in strata] == [list(range(6)), list(range(6, 12))]
    assert unit[few["episode"] == 1].min() == 6 and np.all(np.diff(unit[few["episode"] == 0]) >= 0)
    short = _windows(n_episodes=2, length=120)  # 113 starts: still 5 blocks each, of 23 steps
    assert bootstrap.units(short)[2]["units"] == 10 and bootstrap.units(short)[2]["block_steps"] == 23
    many = _windows(n_episodes=bootstrap.MIN_EPISODES, length=100)
    unit, strata, desc = bootstrap.units(many)
    assert desc["unit"] == "episode" and desc["units"] == bootstrap.MIN_EPISODES and len(strata) == 1
    np.testing.assert_array_equal(unit, many["episode"])


@pytest.mark.parametrize("n_episodes", [2, 8])
def test_the_interval_contains_the_point_and_is_the_same_for_a_seed(n_episodes):
    ref = _windows(n_episodes, seed=1)
    other = {**ref, "ce": ref["ce"] - 0.1 + 0.3 * np.random.default_rng(2).normal(size=ref["ce"].size),
             "mae": ref["mae"] * 1.02}
    out = bootstrap.compare(ref, other, seed=5)
    for key in ("ce", "mae", "ce_change", "mae_change"):
        lo, hi = out[key]["interval"]
        assert lo < out[key]["point"] < hi, key
    assert out["draws"] == bootstrap.DRAWS and out["unit"] == ("block" if n_episodes < 5 else "episode")
    assert bootstrap.compare(ref, other, seed=5) == out
    assert bootstrap.compare(ref, other, seed=6)["ce"]["interval"] != out["ce"]["interval"]


def test_a_known_difference_gives_a_tight_interval_around_it():
    ref = _windows(n_episodes=2, seed=3)
    scaled = bootstrap.compare(ref, {**ref, "ce": ref["ce"] * np.float32(0.9)})  # 10% lower in every window
    lo, hi = scaled["ce"]["interval"]
    assert 9.9999 < lo <= scaled["ce"]["point"] <= hi < 10.0001
    assert scaled["mae"] == {"point": 0.0, "interval": [0.0, 0.0]}
    # 0.2 lower in every window: 10% of a mean near 2, the interval only as wide as that mean's own spread (~4%)
    shifted = bootstrap.compare(ref, {**ref, "ce": ref["ce"] - np.float32(0.2)})
    lo, hi = shifted["ce"]["interval"]
    assert hi - lo < 1.0 and lo < 100 * 0.2 / bootstrap.means(ref)["ce"] < hi


@pytest.mark.parametrize("n_episodes", [2, 6])
def test_the_same_model_up_to_noise_spans_zero(n_episodes):
    ref = _windows(n_episodes, seed=4)
    noise = np.random.default_rng(7).normal(size=ref["ce"].size) * 0.3
    noise -= noise.mean()  # no difference over all windows (on the change steps, what the noise gives)
    out = bootstrap.compare(ref, {**ref, "ce": ref["ce"] + noise, "mae": ref["mae"] + 0.005 * noise})
    for key in ("ce", "mae", "ce_change", "mae_change"):
        lo, hi = out[key]["interval"]
        assert lo < 0 < hi, (key, lo, hi)


def test_other_windows_are_refused_and_no_change_step_has_no_interval():
    ref = _windows(seed=5)
    with pytest.raises(ValueError, match="same validation windows"):
        bootstrap.compare(ref, {**ref, "start": ref["start"] + 1})
    none = {**ref, "change": np.zeros_like(ref["change"])}
    out = bootstrap.compare(none, {**none, "ce": none["ce"] * 0.5})
    assert out["ce_change"] == {"point": None, "interval": None} and out["ce"]["point"] == pytest.approx(50.0)


def test_write_read_round_trip_and_unreadable_files(tmp_path):
    w = _windows(seed=6)

    class Ep:
        def __init__(self, name):
            self.name = name

    class Win:
        episodes, window, episode, start = tuple(Ep(n) for n in w["episodes"]), w["window"], w["episode"], w["start"]

    path = tmp_path / training.VAL_WINDOWS
    bootstrap.write_windows(path, w, Win, w["epoch"])
    got = bootstrap.read_windows(path)
    assert bootstrap.same_windows(got, w) and got["epoch"] == 3
    for key in ("ce", "mae", "change"):
        np.testing.assert_array_equal(got[key], w[key])
    assert [p.name for p in tmp_path.iterdir()] == [training.VAL_WINDOWS]  # no temporary file left
    path.write_bytes(b"not a zip")
    assert bootstrap.read_windows(path) is None and bootstrap.read_windows(tmp_path / "missing.npz") is None


def _summary(tmp_path, ref: dict, other: dict, epoch_of=None) -> dict:
    """A grid's summary of two transformer runs (VPT: ``ref``, SigLIP2: ``other``) whose folders hold the values."""
    runs = []
    for backbone, w in (("vpt", ref), ("siglip2", other)):
        d = tmp_path / backbone

        class Win:
            episodes = tuple(type("E", (), {"name": n}) for n in w["episodes"])
            window, episode, start = w["window"], w["episode"], w["start"]

        bootstrap.write_windows(d / training.VAL_WINDOWS, w, Win, w["epoch"])
        m = bootstrap.means(w)
        epoch = {"epoch": epoch_of or w["epoch"], **{f"val_{k}": v for k, v in m.items()}}
        runs.append({"backbone": backbone, "adapter": "transformer", "ablation": "none", "name": f"{backbone}-t",
                     "run_dir": str(d), "epochs": [epoch]})
    return {"runs": runs, "baselines": {}}


def test_the_comparison_line_carries_its_interval_and_its_unit(tmp_path):
    ref = _windows(seed=8)
    summary = _summary(tmp_path, ref, {**ref, "ce": ref["ce"] * np.float32(0.95), "mae": ref["mae"] * np.float32(1.1)})
    (entry,) = experiment.compare_backbones(summary)
    assert entry["ce"]["point"] == pytest.approx(5.0, abs=1e-3) and entry["unit"] == "block"
    assert entry["mae"]["interval"] == pytest.approx([-10.0, -10.0], abs=1e-3)
    summary["backbone_deltas"] = [entry]
    lines = experiment.backbone_deltas(summary)
    assert lines[0].startswith("transformer: SigLIP2 is 5.0% lower in CE [90% interval: 5.0% to 5.0% lower] and "
                               "10.0% higher in MAE [90% interval: 10.0% to 10.0% higher] than VPT (paired bootstrap, "
                               "2000 draws, over 12 blocks of up to 99 steps, resampled within each of the 2 validation episodes; "
                               "with under 5 episodes, blocks rather than whole episodes)")
    assert lines[1].startswith("transformer on change steps: SigLIP2 is 5.0% lower in CE [90% interval:")
    json.dumps(summary)  # summary.json takes it as it is


def test_an_interval_reads_as_it_is_printed():
    assert experiment._span(1.23, 7.04) == "1.2% to 7.0% lower"
    assert experiment._span(-7.04, -1.23) == "1.2% to 7.0% higher"
    assert experiment._span(-2.0, 1.1) == "2.0% higher to 1.1% lower"
    assert experiment._span(-0.04, 1.0) == "0.0% to 1.0% lower"
    assert experiment._span(-1.0, 0.04) == "0.0% to 1.0% higher"


def test_without_the_values_the_line_says_why(tmp_path):
    ref = _windows(seed=9)
    summary = _summary(tmp_path, ref, ref, epoch_of=7)  # the files are of epoch 3, the records of epoch 7
    (entry,) = experiment.compare_backbones(summary)
    assert entry["ce"] == {"point": 0.0, "interval": None} and "epoch 7" in entry["why"]
    assert "(no interval: no per-window validation values of epoch 7" in experiment.backbone_deltas(summary)[0]
