"""train.py end to end on a small synthetic dataset: the grid, the table, summary.json, and its errors."""

import contextlib
import dataclasses
import functools
import importlib.util
import io
import json
import shlex
import shutil
import threading
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter import actions, rollout
from jaxadapter.backbones import siglip, vpt
from jaxadapter.training import adapters
from jaxadapter.utils import atomic_write_bytes

ROOT = Path(__file__).resolve().parents[1]
# The grid's training options, given to every train.py here so that its compiled steps serve all the runs (the
# window, the batch, the learning rate and the schedule's length are compiled in; --seed is not): 2 epochs of
# windows of 8 steps, 32 a batch, over adapters of one layer (half the default's depth and width, set in
# train.ADAPTER_CONFIGS by the demo fixture), less to compile and to run; twice the default learning rate, for the
# 6 steps an epoch of the 4 x 96-frame demo data (222 training windows). Measured there, --seed 0 and 1: the
# transformer adapters' val CE is 0.673, 0.721 (VPT) and 0.676, 0.722 (SigLIP2) of the prior's, val MAE
# 0.054-0.060 against the prior's 0.070 (with the default learning rate, VPT's 0.81 of the prior's CE).
GRID_OPTIONS = ["--epochs", "2", "--window", "8", "--batch", "32", "--lr", "0.004"]
SMALL_ADAPTERS = {
    "transformer": functools.partial(adapters.TransformerAdapterConfig, width=64, depth=1, heads=2),
    "film": functools.partial(adapters.FilmAdapterConfig, width=64, hidden=128, depth=1, context=64),
}
# The demo backbones made smaller, still 192-d (the width the adapters' compiled steps are made for): VPT with
# one IMPALA stack and one transformer layer (vpt.demo_config has three and two), its chunk function compiled in
# 2.2-2.3 CPU-s instead of 4.1-4.2; SigLIP2 at 64x64 with one layer (siglip.demo_config: 96x96, three), its
# encoder in 1.1-1.3 instead of 1.8-2.0, and 40% less to run. Each is compiled twice: for extraction's chunks and
# for the rollouts' single frames.
SMALL_VPT = {"impala_chans": (16,), "n_recurrence_layers": 1}
SMALL_SIGLIP = {"image_size": 64, "num_hidden_layers": 1}
DEMO_EPISODES, DEMO_FRAMES = 4, 96
ROLLOUT_FRAMES = 8  # the online column's steps per run: the last one with a whole window of the agent's own frames


def _train_module():
    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module", autouse=True)
def xla_cache_settings_kept():
    """train.py points this process's XLA compilation cache at its --compile-cache (./cache/xla: here a folder of
    each test's own) and keeps every program; the test files after this one get the session's settings back
    (conftest: one cache for the session, shared with the other worker and the subprocesses). The cache's keys
    hold the folder's path (jax puts it in the compile options), so what is compiled under another one is not
    found there."""
    names = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    before = {n: getattr(jax.config, n) for n in names}
    yield
    for n, v in before.items():
        jax.config.update(n, v)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A small version of the default demo: DEMO_EPISODES synthetic episodes of DEMO_FRAMES frames, the two random
    demo backbones made smaller (SMALL_VPT, SMALL_SIGLIP) and small adapters (this module's own train.py, so no
    other test sees them)."""
    train = _train_module()
    train.ADAPTER_CONFIGS = SMALL_ADAPTERS
    root = tmp_path_factory.mktemp("demo")
    demo_vpt, demo_siglip = vpt.demo_config, siglip.demo_config
    with pytest.MonkeyPatch.context() as mp:  # each folder's config.json keeps its own: every later load reads it
        mp.setattr(vpt, "demo_config", lambda: dataclasses.replace(demo_vpt(), **SMALL_VPT))
        mp.setattr(siglip, "demo_config", lambda: dataclasses.replace(demo_siglip(), **SMALL_SIGLIP))
        data, backbones = train.prepare_demo(root / "data", root / "weights", episodes=DEMO_EPISODES,
                                             frames=DEMO_FRAMES, log=lambda *a: None)
    return train, root, data, backbones


@pytest.fixture(scope="module")
def grid(demo):
    """The 2 x 2 grid, 2 epochs (GRID_OPTIONS), with its online column (1 world x ROLLOUT_FRAMES steps per run),
    trained once: (its printout, summary.json, the SigLIP2 feature cache it made)."""
    train, root, data, (vpt_bb, siglip_bb) = demo
    argv = ["--data", str(data), "--backbone", str(vpt_bb), "--backbone", str(siglip_bb), "--compare", *GRID_OPTIONS,
            "--runs", str(root / "runs"), "--name", "grid", "--rollouts", "1"]
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)
        mp.setattr(train, "ROLLOUT_FRAMES", ROLLOUT_FRAMES)
        # compare.png once, at the end (a grid that has run a minute also draws it between the backbones)
        mp.setattr(train.experiment, "COMPARE_EVERY_S", float("inf"))
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert train.main(argv) == 0
    (siglip_cache,) = (root / "cache").glob("*-demo-siglip2-*")
    return out.getvalue(), json.loads((root / "runs" / "grid" / "summary.json").read_text()), siglip_cache


# A 1x1 PNG: the figure file the tests after the grid's write (placeholder_figures)
PLACEHOLDER_PNG = bytes.fromhex("89504e470d0a1a0a0000000d49484452000000010000000108000000003a7e9b55"
                                "0000000a49444154789c636000000002000148afa4710000000049454e44ae426082")


@pytest.fixture
def placeholder_figures(monkeypatch):
    """curves.png and compare.png written as PLACEHOLDER_PNG instead of drawn: the grid's test checks the drawn
    ones. The four tests of resuming, overwriting and unreadable episodes that use this run train.py a dozen
    times: 17 figures, 0.3-0.7 CPU-s each with matplotlib, some 7 CPU-s in all, more than the rest of these tests
    (4.6 CPU-s). The run files a training curve is made from are still read (loop.draw_curves), and the figure
    files are still there for --overwrite to replace and for a resumed run to write again."""
    from jaxadapter.training import loop, plots

    def placeholder(path, *args, **kwargs):
        atomic_write_bytes(Path(path), PLACEHOLDER_PNG)
        return Path(path)

    monkeypatch.setattr(loop, "training_curves", placeholder)
    monkeypatch.setattr(plots, "comparison", placeholder)


def test_compare_grid_beats_the_prior_and_writes_summary(demo, grid):
    train, root, data, (vpt_bb, siglip_bb) = demo
    out, summary, _ = grid

    runs = {(r["backbone"], r["adapter"]): r for r in summary["runs"] if r["ablation"] == "none"}
    assert set(runs) == {("vpt", "transformer"), ("vpt", "film"), ("siglip2", "transformer"), ("siglip2", "film")}
    ablations = {(r["backbone"], r["ablation"]) for r in summary["runs"] if r["ablation"] != "none"}
    assert ablations == {(b, a) for b in ("vpt", "siglip2") for a in ("history-only", "vision-only")}
    for e in [r["epochs"][-1] for r in summary["runs"]]:
        assert {"val_acc_buttons_change", "val_acc_camera_change", "val_ce_change", "val_mae_change"} <= set(e)
    for r in runs.values():
        assert r["params"] > 0 and [e["epoch"] for e in r["epochs"]] == [1, 2]
        for e in r["epochs"]:
            assert set(e) >= {"epoch", "train_loss", "val_ce", "val_mae", "val_acc_buttons", "val_acc_camera"}
        assert (root / "runs" / "grid" / r["name"] / "curves.png").stat().st_size > 1000
    assert (root / "runs" / "grid" / "compare.png").stat().st_size > 1000
    printed = [line.split()[1] for line in out.splitlines() if line.startswith("curves: ")]
    assert len(printed) == len(summary["runs"]) and all(Path(p).is_file() for p in printed), printed
    prior = summary["baselines"]["prior"]
    assert set(summary["baselines"]) >= {"prior", "vpt_zero_shot"}
    for backbone in ("vpt", "siglip2"):
        final = runs[(backbone, "transformer")]["epochs"][-1]
        assert final["val_ce"] < 0.8 * prior["val_ce"], (backbone, final["val_ce"], prior["val_ce"])
        assert final["val_mae"] < prior["val_mae"]
    assert "SigLIP2 is" in out and "than VPT" in out and "baseline: prior" in out and "baseline: copy" in out
    assert "on change steps: SigLIP2 is" in out and "than history-only" in out
    # each comparison line with its bootstrap interval, and the same in summary.json
    deltas = [line for line in out.splitlines() if "SigLIP2 is" in line]
    assert len(deltas) == 4 and all("[90% interval: " in line and "paired bootstrap" in line for line in deltas)
    assert {e["adapter"] for e in summary["backbone_deltas"]} == {"transformer", "film"}
    for e in summary["backbone_deltas"]:
        assert e["unit"] == "block" and e["draws"] == 2000 and len(e["ce"]["interval"]) == 2
    for r in summary["runs"]:
        assert (Path(r["run_dir"]) / "val_windows.npz").is_file(), r["name"]
    # the online column: every run's agent and the baselines on the same world, in the table and in summary.json
    assert f"online: 1 x {ROLLOUT_FRAMES} steps" in out and "baseline: scripted" in out
    for r in runs.values():
        assert set(r["rollouts"]) >= {"episodes", "frames", "seed", "agent", "baselines", "summary"}
        assert r["rollouts"]["frames"] == ROLLOUT_FRAMES and Path(r["rollouts"]["summary"]).is_file()
        assert r["rollouts"]["baselines"]["scripted"]["agreement_buttons"] == 1.0
    # played beside the training of the next runs, the scores are those of the agent played alone afterwards
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)  # the runs name their feature caches as the command was given them
        for key in (("vpt", "transformer"), ("siglip2", "film")):
            r = runs[key]
            alone = rollout.run_rollouts(r["run_dir"], 1, ROLLOUT_FRAMES, r["rollouts"]["seed"],
                                         train.ROLLOUT_TEMPERATURE, log=lambda *a: None,
                                         out_dir=root / "alone" / r["name"])
            assert alone["agent"] == r["rollouts"]["agent"], key


def test_the_copy_baseline_is_what_repeating_the_last_action_scores_in_the_cache(demo, grid):
    """summary.json's copy baseline against the cache's own action classes, windowed here by hand."""
    train, root, data, _ = demo
    _, summary, siglip_cache = grid
    run = json.loads((root / "runs" / "grid" / "siglip2-transformer" / "run.json").read_text())
    t = run["train_config"]["adapter"]["window"]
    repeat_b, repeat_c, change_b = [], [], []
    for name in run["split"]["val"]:
        b = np.load(siglip_cache / "episodes" / name / "button_class.npy").astype(np.int64)
        c = np.load(siglip_cache / "episodes" / name / "camera_class.npy").astype(np.int64)
        target = np.arange(t - 1, b.size)  # the last step of every window of T steps
        on = actions.CAMERA_ON_TABLE[b[target]]
        repeat_b += list(b[target] == b[target - 1])
        repeat_c += list((c[target] == c[target - 1])[on])
        change_b += list(b[target] != b[target - 1])
    copy = summary["baselines"]["copy"]
    assert copy["val_acc_buttons"] == pytest.approx(np.mean(repeat_b), abs=1e-12)
    assert copy["val_acc_camera"] == pytest.approx(np.mean(repeat_c), abs=1e-12)
    assert copy["val_acc_buttons_change"] == 0.0 and 0 < np.mean(change_b) < 0.5
    assert copy["val_ce"] < summary["baselines"]["prior"]["val_ce"]


def test_errors_are_one_clear_line(demo, grid, monkeypatch, capsys, tmp_path):
    train, root, data, (vpt_bb, siglip_bb) = demo
    siglip_cache = grid[2]
    monkeypatch.chdir(tmp_path)

    assert train.main(["--data", str(data), "--backbone", str(tmp_path)]) == 2
    assert "not a converted backbone folder" in capsys.readouterr().err
    assert train.main(["--data", str(data), "--backbone", str(tmp_path / "weights" / "nosuch")]) == 2
    assert "weights/nosuch: no such backbone folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no runs/<name>/ (nor anything else) left behind

    (tmp_path / "empty").mkdir()
    assert train.main(["--data", str(tmp_path / "empty"), "--backbone", str(vpt_bb)]) == 2
    assert "no episodes found" in capsys.readouterr().err

    # the grid's SigLIP2 cache named for the VPT backbone; then a window no episode holds
    assert train.main(["--data", str(data), "--backbone", str(vpt_bb), "--cache", str(siglip_cache)]) == 2
    err = capsys.readouterr().err
    assert str(siglip_cache) in err and err.count("\n") == 1

    assert train.main(["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(siglip_cache),
                       "--window", "100000", "--runs", str(tmp_path / "runs"), "--name", "long"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "100000" in err
    assert not (tmp_path / "runs" / "long").exists()
    shutil.rmtree(tmp_path / "runs", ignore_errors=True)


def test_an_existing_run_is_refused_unless_resumed_or_overwritten(demo, grid, placeholder_figures, monkeypatch,
                                                                  capsys, tmp_path):
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    common = ["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(grid[2])]
    # the grid's options on the grid's cache: its compiled steps serve every run here (the schedule's length is
    # compiled in, so another --epochs or --lr would compile them again); --seed is not
    argv = common + GRID_OPTIONS + ["--runs", str(runs), "--name", "r"]
    assert train.main(argv) == 0
    capsys.readouterr()
    first = json.loads((runs / "r" / "summary.json").read_text())
    (runs / "r" / "stale.txt").write_text("from before")

    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{runs / 'r'}: a run of this name exists already" in err
    assert "--resume" in err and "--overwrite" in err and "--name" in err
    assert (runs / "r" / "stale.txt").is_file()

    # the recorded configuration (2 epochs) is resumed without repeating the options; finished: the same numbers
    assert train.main(common + ["--runs", str(runs), "--name", "r", "--resume"]) == 0
    capsys.readouterr()
    resumed = json.loads((runs / "r" / "summary.json").read_text())
    assert resumed["runs"][0]["epochs"] == first["runs"][0]["epochs"]

    # one train.py at a time on a run folder, whatever the flags: the second is refused with one line
    with train.experiment.locked_run_dir(runs / "r"):
        for flag in ("--resume", "--overwrite"):
            assert train.main(argv + [flag]) == 2
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and f"{runs / 'r'}: in use by another train.py (process" in err, err

    # what the user (predict, rollout) wrote in a run folder and in the grid's is kept by --overwrite, and named
    mine = runs / "r" / first["runs"][0]["name"]
    (mine / "predictions").mkdir()
    (mine / "predictions" / "x.jsonl").write_text("{}\n")
    (mine / "rollouts-4x600").mkdir()
    (mine / "rollouts-4x600" / "seed-1000.mp4").write_bytes(b"a video")
    assert train.main(argv + ["--overwrite", "--seed", "1"]) == 0  # trained again, with the option given
    out = capsys.readouterr().out
    assert (runs / "r" / "stale.txt").read_text() == "from before" and f"kept {runs / 'r' / 'stale.txt'}" in out
    assert (mine / "predictions" / "x.jsonl").read_text() == "{}\n"
    assert (mine / "rollouts-4x600" / "seed-1000.mp4").read_bytes() == b"a video"
    assert "kept there: predictions/, rollouts-4x600/" in out and not (runs / "r" / ".overwrite").exists()
    again = json.loads((runs / "r" / "summary.json").read_text())
    assert [e["epoch"] for e in again["runs"][0]["epochs"]] == [1, 2]
    assert json.loads((runs / "r" / again["runs"][0]["name"] / "run.json").read_text())["train_config"]["seed"] == 1
    assert again["runs"][0]["epochs"][-1]["val_ce"] != first["runs"][0]["epochs"][-1]["val_ce"]

    (runs / "mine").mkdir()
    (runs / "mine" / "notes.txt").write_text("not a run")
    assert train.main(argv[:-1] + ["mine", "--overwrite"]) == 2
    assert "is not a training run folder" in capsys.readouterr().err
    assert (runs / "mine" / "notes.txt").is_file()
    with pytest.raises(SystemExit) as e:  # refused by argparse, before anything is done
        train.main(argv + ["--overwrite", "--resume"])
    assert e.value.code == 2 and "not allowed with argument --" in capsys.readouterr().err


def test_an_interrupted_overwrite_keeps_every_run_it_had_not_replaced(demo, grid, placeholder_figures, monkeypatch,
                                                                      capsys, tmp_path):
    """--overwrite replaces a run only once its new training is complete; Ctrl-C during the second run leaves the
    first one replaced, the other three as they were, and a hint that works."""
    train, root, data, (vpt_bb, siglip_bb) = demo
    shutil.copytree(root / "runs" / "grid", tmp_path / "grid")
    before = {p.name: (p / "metrics.jsonl").read_bytes() for p in (tmp_path / "grid").iterdir() if p.is_dir()}
    argv = ["--data", str(data), "--backbone", str(vpt_bb), "--backbone", str(siglip_bb), "--compare", *GRID_OPTIONS,
            "--seed", "1", "--runs", str(tmp_path), "--name", "grid", "--rollouts", "1", "--overwrite"]  # the grid's steps
    real, trained = train.experiment.training.train, []

    def interrupted_second(cache, run_dir, cfg, **kw):
        if trained:
            (Path(run_dir) / "metrics.jsonl").parent.mkdir(parents=True, exist_ok=True)  # a run half-written
            raise KeyboardInterrupt
        trained.append(Path(run_dir).name)
        return real(cache, run_dir, cfg, **kw)

    monkeypatch.chdir(root)  # the grid's feature caches
    monkeypatch.setattr(train.experiment.training, "train", interrupted_second)
    monkeypatch.setattr(train, "ROLLOUT_FRAMES", 10_000)  # the first run's agent is still playing at Ctrl-C
    assert train.main(argv) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("interrupted; ") and "run the same command again" in err and "--resume" not in err
    # its rollouts and figures stopped with the rest: no thread left playing or drawing, nothing half-written
    assert not [t for t in threading.enumerate() if t.name.startswith(("jaxadapter-rollouts", "jaxadapter-figures"))]
    # (the old run's rollouts are kept beside the new training, as everything --overwrite does not write is)
    played_before = (root / "runs" / "grid" / "vpt-transformer" / "rollouts" / "summary.json").read_bytes()
    assert (tmp_path / "grid" / "vpt-transformer" / "rollouts" / "summary.json").read_bytes() == played_before
    after = {p.name: (p / "metrics.jsonl").read_bytes() for p in (tmp_path / "grid").iterdir()
             if p.is_dir() and not p.name.startswith(".")}
    assert trained == ["vpt-transformer"] and set(after) == set(before)
    epochs = [r["epoch"] for r in map(json.loads, after["vpt-transformer"].splitlines()) if r["kind"] == "epoch"]
    assert epochs == [1, 2] and after["vpt-transformer"] != before["vpt-transformer"]  # the new one (seed 1)
    assert {k: v for k, v in after.items() if k != "vpt-transformer"} == {k: v for k, v in before.items()
                                                                          if k != "vpt-transformer"}

    # without --overwrite the hint is the command with --resume added, which parses (it did not, beside --overwrite)
    assert train.main(argv[:-1] + ["--name", "fresh"]) == 130
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("interrupted; run python ") and err.endswith(" --resume to continue")
    hinted = shlex.split(err[len("interrupted; run python "):-len(" to continue")])
    assert hinted[0].endswith("train.py") and train.parse_args(hinted[1:]).resume


def test_an_interrupted_overwrite_run_again_takes_up_where_it_stopped(demo, grid, placeholder_figures, monkeypatch,
                                                                      capsys, tmp_path):
    """The same --overwrite again after Ctrl-C: the run it had replaced is not trained again, the run it was
    training resumes from its last finished epoch (README: "run the same command again")."""
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(tmp_path)
    shutil.copytree(root / "runs" / "grid", tmp_path / "g")  # an existing grid, trained by the grid fixture
    argv = ["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(grid[2]), "--compare", "--no-ablations",
            *GRID_OPTIONS, "--runs", str(tmp_path), "--name", "g"]  # the grid's options: its compiled steps
    real, epochs = train.experiment.training._train_epoch, []

    def interrupted(run, state, plan, cfg, epoch, step):
        if run.name == "siglip2-film" and epoch == 2 and stop:
            raise KeyboardInterrupt
        epochs.append((run.name, epoch))
        return real(run, state, plan, cfg, epoch, step)

    monkeypatch.setattr(train.experiment.training, "_train_epoch", interrupted)
    stop = True
    assert train.main(argv + ["--overwrite", "--seed", "1"]) == 130
    capsys.readouterr()
    assert epochs == [("siglip2-transformer", 1), ("siglip2-transformer", 2), ("siglip2-film", 1)]
    replaced = (tmp_path / "g" / "siglip2-transformer" / "metrics.jsonl").read_bytes()
    assert train.experiment.checkpoint.read_config(tmp_path / "g" / ".overwrite" / "siglip2-film" /
                                                   "checkpoint.safetensors").seed == 1

    epochs.clear()
    stop = False
    assert train.main(argv + ["--overwrite", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert epochs == [("siglip2-film", 2)], epochs  # nothing trained twice
    assert "replaced already by this --overwrite" in out and "taking up the training" in out
    assert (tmp_path / "g" / "siglip2-transformer" / "metrics.jsonl").read_bytes() == replaced
    summary = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert [[e["epoch"] for e in r["epochs"]] for r in summary["runs"]] == [[1, 2], [1, 2]]
    for r in summary["runs"]:
        assert json.loads((tmp_path / "g" / r["name"] / "run.json").read_text())["train_config"]["seed"] == 1
    assert not (tmp_path / "g" / ".overwrite").exists()


def test_unreadable_episodes_are_listed_at_the_end_and_exit_1_unless_skip_bad(demo, grid, placeholder_figures,
                                                                             monkeypatch, capsys, tmp_path):
    """A malformed .jsonl line: the others train, the end of the output names the file and why, exit 1 (0 with
    --skip-bad). The default run name has the data folder in it, so a second dataset is not refused."""
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    common = ["--backbone", str(siglip_bb), *GRID_OPTIONS, "--runs", str(runs)]
    assert train.main(["--data", str(data), "--cache", str(grid[2])] + common) == 0
    assert (runs / f"{data.name}-{siglip_bb.name}-transformer" / "summary.json").is_file()
    capsys.readouterr()

    # the demo's four episodes and a fifth, torn one (a copy of the last, one line cut short): the four that are
    # read are the grid's, so the split, the windows and the schedule's length are too and the grid's compiled
    # steps serve this run (three episodes would compile the transformer's train and eval steps again, some 15
    # CPU-s, ten times this test), and so do the floor's draws (their key is the episodes' simulations and
    # targets, not the folder)
    second = tmp_path / "second"
    shutil.copytree(data, second)
    last = sorted(second.rglob("*.jsonl"))[-1]
    jsonl = last.with_name("zz-torn-" + last.name)
    shutil.copyfile(last.with_suffix(".mp4"), jsonl.with_suffix(".mp4"))
    lines = last.read_text().splitlines()
    lines[5] = lines[5][:-7]  # a torn line
    jsonl.write_text("\n".join(lines) + "\n")
    shutil.copytree(root / "cache" / "oracle", tmp_path / "oracle")
    # and the grid's SigLIP2 features of those four (a cache is not bound to its data folder): only the torn
    # episode is extracted, and fails
    shutil.copytree(grid[2], tmp_path / "cache")
    argv = ["--data", str(second), "--cache", str(tmp_path / "cache")] + common
    assert train.main(argv) == 1
    err = capsys.readouterr().err
    end = err[err.index("warning: 1 episode file(s)"):]
    assert str(jsonl) in end and "--skip-bad" in end, end
    run = runs / f"second-{siglip_bb.name}-transformer"
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["left_out"]) == 1 and str(jsonl) in summary["left_out"][0]
    split = json.loads((run / "siglip2-transformer" / "run.json").read_text())["split"]
    assert sorted(split["train"] + split["val"]) == sorted(p.stem for p in data.glob("*.jsonl"))  # the other four

    assert train.main(argv + ["--resume", "--skip-bad"]) == 0  # accepted: still said, exit 0
    err = capsys.readouterr().err
    assert "warning: 1 episode file(s)" in err and str(jsonl) in err and "--skip-bad to accept" not in err


def test_demo_backbones_choose_the_demos_towers_only(capsys):
    """``--demo-backbones`` picks the demo's towers (pretrained or their random controls, each its own run name);
    with ``--data`` the ``--backbone`` flags name them, and the pair is refused before anything is done."""
    train = _train_module()
    assert train.parse_args([]).demo_backbones == "pretrained"
    assert train.DEMO_NAMES == {"pretrained": "default", "random": "random-towers"}
    with pytest.raises(SystemExit) as e:
        train.parse_args(["--data", "d", "--backbone", "b", "--demo-backbones", "random"])
    assert e.value.code == 2 and "--demo-backbones chooses the demo's towers" in capsys.readouterr().err
