"""train.py end to end on a small synthetic dataset: the grid, the table, summary.json, and its errors."""

import importlib.util
import json
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _train_module():
    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A small version of the default demo: 6 synthetic episodes and the two random demo backbones."""
    train = _train_module()
    root = tmp_path_factory.mktemp("demo")
    data, backbones = train.prepare_demo(root / "data", root / "weights", episodes=5, frames=300, log=lambda *a: None)
    return train, root, data, backbones


def test_compare_grid_beats_the_prior_and_writes_summary(demo, monkeypatch, capsys):
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(root)
    argv = ["--data", str(data), "--backbone", str(vpt_bb), "--backbone", str(siglip_bb), "--compare",
            "--epochs", "2", "--runs", str(root / "runs"), "--name", "grid"]
    assert train.main(argv) == 0
    out = capsys.readouterr().out
    summary = json.loads((root / "runs" / "grid" / "summary.json").read_text())

    runs = {(r["backbone"], r["adapter"]): r for r in summary["runs"]}
    assert set(runs) == {("vpt", "transformer"), ("vpt", "film"), ("siglip2", "transformer"), ("siglip2", "film")}
    for r in runs.values():
        assert r["params"] > 0 and [e["epoch"] for e in r["epochs"]] == [1, 2]
        for e in r["epochs"]:
            assert set(e) >= {"epoch", "train_loss", "val_ce", "val_mae", "val_acc_buttons", "val_acc_camera"}
        assert (root / "runs" / "grid" / r["name"] / "curves.png").stat().st_size > 1000
    assert (root / "runs" / "grid" / "compare.png").stat().st_size > 1000
    prior = summary["baselines"]["prior"]
    assert set(summary["baselines"]) >= {"prior", "vpt_zero_shot"}
    for backbone in ("vpt", "siglip2"):
        final = runs[(backbone, "transformer")]["epochs"][-1]
        assert final["val_ce"] < 0.8 * prior["val_ce"], (backbone, final["val_ce"], prior["val_ce"])
        assert final["val_mae"] < prior["val_mae"]
    assert "SigLIP2 is" in out and "than VPT" in out and "baseline: prior" in out


def test_errors_are_one_clear_line(demo, monkeypatch, capsys, tmp_path):
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(tmp_path)

    assert train.main(["--data", str(data), "--backbone", str(tmp_path)]) == 2
    assert "not a converted backbone folder" in capsys.readouterr().err
    assert train.main(["--data", str(data), "--backbone", str(tmp_path / "weights" / "nosuch")]) == 2
    assert "weights/nosuch: no such backbone folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no runs/<name>/ (nor anything else) left behind

    (tmp_path / "empty").mkdir()
    assert train.main(["--data", str(tmp_path / "empty"), "--backbone", str(vpt_bb)]) == 2
    assert "no episodes found" in capsys.readouterr().err

    cache = tmp_path / "cache-x"
    assert train.main(["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(cache), "--epochs", "1",
                       "--runs", str(tmp_path / "runs")]) == 0
    capsys.readouterr()
    assert train.main(["--data", str(data), "--backbone", str(vpt_bb), "--cache", str(cache)]) == 2
    assert "cache-x" in capsys.readouterr().err

    assert train.main(["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(cache),
                       "--window", "100000", "--runs", str(tmp_path / "runs"), "--name", "long"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "100000" in err
    assert not (tmp_path / "runs" / "long").exists()
    shutil.rmtree(tmp_path / "runs", ignore_errors=True)


def test_an_existing_run_is_refused_unless_resumed_or_overwritten(demo, monkeypatch, capsys, tmp_path):
    train, root, data, (vpt_bb, siglip_bb) = demo
    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    common = ["--data", str(data), "--backbone", str(siglip_bb), "--cache", str(tmp_path / "cache")]
    argv = common + ["--epochs", "1", "--runs", str(runs), "--name", "r"]
    assert train.main(argv) == 0
    capsys.readouterr()
    first = json.loads((runs / "r" / "summary.json").read_text())
    (runs / "r" / "stale.txt").write_text("from before")

    assert train.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{runs / 'r'}: a run of this name exists already" in err
    assert "--resume" in err and "--overwrite" in err and "--name" in err
    assert (runs / "r" / "stale.txt").is_file()

    # the recorded configuration (1 epoch) is resumed without repeating the options; finished: the same numbers
    assert train.main(common + ["--runs", str(runs), "--name", "r", "--resume"]) == 0
    capsys.readouterr()
    resumed = json.loads((runs / "r" / "summary.json").read_text())
    assert resumed["runs"][0]["epochs"] == first["runs"][0]["epochs"]

    assert train.main(argv + ["--overwrite", "--epochs", "2"]) == 0
    capsys.readouterr()
    assert not (runs / "r" / "stale.txt").exists()
    again = json.loads((runs / "r" / "summary.json").read_text())
    assert [e["epoch"] for e in again["runs"][0]["epochs"]] == [1, 2]

    (runs / "mine").mkdir()
    (runs / "mine" / "notes.txt").write_text("not a run")
    assert train.main(argv[:-1] + ["mine", "--overwrite"]) == 2
    assert "is not a training run folder" in capsys.readouterr().err
    assert (runs / "mine" / "notes.txt").is_file()
    assert train.main(argv + ["--overwrite", "--resume"]) == 2
    assert "give one of them" in capsys.readouterr().err
