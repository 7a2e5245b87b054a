"""jaxadapter.training on a small learnable in-memory stand-in for a feature cache.

The stand-in has the attributes of :class:`jaxadapter.features.FeatureCache` / ``CachedEpisode`` that
training reads. Its episodes follow a hidden "behaviour" that persists for a while; each frame's
features show the current behaviour through noise, and the action is the behaviour's action most of the
time. The class prior cannot know the behaviour, the action history knows the last one, the frames know
the current one.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json

import cv2
import jax
import numpy as np
import optax
import pytest
from safetensors import safe_open

from jaxadapter import actions
from jaxadapter.data.sampling import TrainError
from jaxadapter.training import adapters, checkpoint
from jaxadapter.training import loop as training
from jaxadapter.training.config import DataConfig, OptimConfig, TrainConfig
from jaxadapter.utils import Background


class StandInEpisode:
    def __init__(self, name, features, button_class, camera_class, zero_shot=None):
        self.name, self.features = name, features
        self.button_class = np.asarray(button_class, np.int64)
        self.camera_class = np.asarray(camera_class, np.int64)
        self.length = len(self.button_class)
        self.buttons, self.camera_bins = actions.classes_to_factored(self.button_class, self.camera_class)
        zs = zero_shot or {}
        self.zs_button_logp = zs.get("button")
        self.zs_camera_logp = zs.get("camera")
        self.zs_marginals = zs.get("marginals")


class StandInCache:
    def __init__(self, episodes, feature_dim, kind="standin"):
        self.episodes = sorted(episodes, key=lambda e: e.name)
        self.feature_dim, self.kind = feature_dim, kind
        self.identity = "standin-" + hashlib.sha256(str(feature_dim).encode()).hexdigest()[:8]
        self.manifest = {"backbone_path": None, "kind": kind, "identity": self.identity, "num_params": 1000}


def behaviour_classes():
    def cls(pressed, cam=(5, 5)):
        b = np.zeros((1, 20), np.uint8)
        for k in pressed:
            b[0, actions.BUTTON_INDEX[k]] = 1
        bc, cc = actions.factored_to_classes(b, np.array([cam]))
        return int(bc[0]), int(cc[0])

    return [cls([]), cls(["forward"]), cls(["forward", "jump"]), cls(["attack"]), cls(["forward"], (5, 3)),
            cls(["use"], (7, 5))]


def make_standin(n_episodes=10, length=100, dim=16, seed=0, stay=0.85, noise=0.5, zero_shot=False, popularity=None):
    """``popularity``: how often each behaviour is picked when it changes (default: uniform)."""
    rng = np.random.default_rng(seed)
    beh = behaviour_classes()
    k = len(beh)
    pop = None if popularity is None else np.asarray(popularity, np.float64) / np.sum(popularity)
    emb = rng.normal(size=(k, dim)).astype(np.float32)
    eps = []
    for i in range(n_episodes):
        z = np.empty(length, np.int64)
        z[0] = rng.choice(k, p=pop)
        for t in range(1, length):
            z[t] = z[t - 1] if rng.random() < stay else rng.choice(k, p=pop)
        a = np.where(rng.random(length) < 0.9, z, rng.integers(k, size=length))
        feats = (emb[z] + noise * rng.normal(size=(length, dim))).astype(np.float32)
        bc = np.array([beh[j][0] for j in a])
        cc = np.array([beh[j][1] for j in a])
        zs = None
        if zero_shot:
            zs = {"button": -rng.random(length).astype(np.float32) * 3, "camera": -rng.random(length).astype(np.float32),
                  "marginals": rng.random((length, 42)).astype(np.float32)}
        eps.append(StandInEpisode(f"ep{i:02d}", feats, bc, cc, zs))
    return StandInCache(eps, dim)


# One configuration for most tests, so the jitted step compiles once for the whole file.
CFG = TrainConfig(adapters.TransformerAdapterConfig(feature_dim=16, window=6, width=32, depth=1, heads=2, mlp_ratio=2),
                  data=DataConfig(batch=32, eval_batch=128, val_fraction=0.2), optim=OptimConfig(lr=3e-3), epochs=2,
                  log_every=10)


def _tensors(path):
    with safe_open(str(path), framework="numpy") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def test_training_beats_the_class_prior_and_writes_the_run(tmp_path):
    cache = make_standin()
    logs = []
    rec = training.train(cache, tmp_path / "run", CFG, log=logs.append)
    base = training.baselines(cache, CFG)["prior"]
    assert rec["backbone"] == "standin" and rec["adapter"] == "transformer"
    assert rec["params"] > 0 and [e["epoch"] for e in rec["epochs"]] == [1, 2]
    last = rec["epochs"][-1]
    assert last["val_ce"] < 0.6 * base["val_ce"], (last, base)
    assert last["val_mae"] < base["val_mae"]
    assert last["val_acc_buttons"] > base["val_acc_buttons"] + 0.3
    assert last["val_ce"] == pytest.approx(last["val_ce_buttons"] + last["val_ce_camera"], rel=1e-9)
    # files
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["backbone"]["identity"] == cache.identity and run["feature_dim"] == 16
    assert run["train_config"] == CFG.to_dict() and TrainConfig.from_dict(run["train_config"]) == CFG
    assert set(run["split"]["train"]).isdisjoint(run["split"]["val"])
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in lines if r["kind"] == "epoch"] == [1, 2]
    assert any(r["kind"] == "train" and np.isfinite(r["loss"]) for r in lines)
    img = cv2.imread(str(tmp_path / "run" / "curves.png"))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 800
    tensors, meta = _tensors(tmp_path / "run" / "checkpoint.safetensors")
    assert meta["epoch"] == "2" and int(meta["step"]) == last["step"]
    assert TrainConfig.from_dict(json.loads(meta["train_config"])) == CFG
    # leaves named by their tree path: params as adapters.init names them, adamw's moments under chain part 1
    w = tensors["params/blocks/0/self_attn/q/weight"]
    assert w.shape == (32, 32) and tensors["opt/1/0/mu/blocks/0/self_attn/q/weight"].shape == w.shape
    assert tensors["opt/1/0/nu/head/buttons/bias"].shape == (actions.N_BUTTON_CLASSES,)
    assert int(tensors["opt/1/0/count"]) == last["step"]
    assert any(f"{m}" in " ".join(logs) for m in ("val CE",))


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """An uninterrupted run on ``make_standin(seed=1)``: ``(cache, run folder, record)``."""
    cache, run_dir = make_standin(seed=1), tmp_path_factory.mktemp("full") / "full"
    return cache, run_dir, training.train(cache, run_dir, CFG, log=lambda m: None)


def test_resume_equals_an_uninterrupted_run(tmp_path, full_run):
    cache, full_dir, full = full_run

    class Stop(Exception):
        pass

    def stop_after_epoch_1(msg):
        if "epoch 1/2:" in msg:
            raise Stop

    with pytest.raises(Stop):
        training.train(cache, tmp_path / "cut", CFG, log=stop_after_epoch_1)
    _, meta = _tensors(tmp_path / "cut" / "checkpoint.safetensors")
    assert meta["epoch"] == "1"
    with open(tmp_path / "cut" / "metrics.jsonl", "a") as f:
        f.write('{"kind": "train", "epoch": 2, "st')  # a line torn by the interruption
    resumed = training.train(cache, tmp_path / "cut", CFG, resume=True, log=lambda m: None)
    a, _ = _tensors(full_dir / "checkpoint.safetensors")
    b, _ = _tensors(tmp_path / "cut" / "checkpoint.safetensors")
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    strip = lambda eps: [{k: v for k, v in e.items() if "seconds" not in k} for e in eps]  # noqa: E731
    assert strip(resumed["epochs"]) == strip(full["epochs"])
    kinds = [json.loads(line)["kind"] for line in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert kinds.count("epoch") == 2
    # a changed configuration is not resumed silently
    with pytest.raises(TrainError, match=r"cut/checkpoint.safetensors: cannot resume: the run was made with "
                                         r"optim.lr=0.003 \(now 0.001\)"):
        training.train(cache, tmp_path / "cut", dataclasses.replace(CFG, optim=OptimConfig(lr=1e-3)), resume=True,
                       log=lambda m: None)


def test_a_background_writer_writes_the_same_run_and_a_lost_checkpoint_costs_only_its_epoch(tmp_path, full_run):
    """run_grid's writer thread: the same checkpoint and metrics as written in line; the last figure left to the
    caller (draw_curves, from the run's files); a checkpoint the process died before writing leaves the metrics
    ahead of it, and resuming cuts them back and trains that epoch again, to the same end."""
    cache, full_dir, full = full_run
    quiet = lambda m: None  # noqa: E731
    with Background("writer") as writer:
        training.train(cache, tmp_path / "bg", CFG, log=quiet, writer=writer, last_curves=False)
    assert not (tmp_path / "bg" / "curves.png").exists()
    img = cv2.imread(str(training.draw_curves(tmp_path / "bg")))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 800

    class DiesBeforeTheLastCheckpoint:
        def submit(self, fn, *args):
            if not (fn is checkpoint._write and args[2]["epoch"] == "2"):
                fn(*args)

    training.train(cache, tmp_path / "lost", CFG, log=quiet, writer=DiesBeforeTheLastCheckpoint())
    _, meta = _tensors(tmp_path / "lost" / "checkpoint.safetensors")
    kinds = [json.loads(line)["kind"] for line in (tmp_path / "lost" / "metrics.jsonl").read_text().splitlines()]
    assert meta["epoch"] == "1" and kinds.count("epoch") == 2
    resumed = training.train(cache, tmp_path / "lost", CFG, resume=True, log=quiet)
    strip = lambda eps: [{k: v for k, v in e.items() if "seconds" not in k} for e in eps]  # noqa: E731
    assert strip(resumed["epochs"]) == strip(full["epochs"])
    a = _tensors(full_dir / "checkpoint.safetensors")[0]
    for other in ("bg", "lost"):
        b = _tensors(tmp_path / other / "checkpoint.safetensors")[0]
        assert sorted(a) == sorted(b)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"{other}: {k}")
    assert _epoch_lines(tmp_path / "bg") == _epoch_lines(full_dir) == _epoch_lines(tmp_path / "lost")


def _epoch_lines(run_dir) -> list[dict]:
    lines = map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())
    return [{k: v for k, v in r.items() if "seconds" not in k and "per_s" not in k} for r in lines if r["kind"] == "epoch"]


def test_checkpoint_round_trip_and_what_does_not_fit(tmp_path):
    """A checkpoint restores bit for bit into the current trees, and refuses, naming the file and the leaf, an
    optimiser or adapter it was not made for."""
    from safetensors.numpy import save_file as save_tensors

    tx = training.make_optimizer(CFG.optim, 100)
    params = adapters.init(jax.random.PRNGKey(3), CFG.adapter)
    grads = jax.tree_util.tree_map(lambda x: 0.01 * x + 0.1, params)
    opt = tx.init(params)
    _, opt = jax.jit(tx.update)(grads, opt, params)  # non-zero moments, count 1 (one compile, not op by op)
    ratio = (np.linspace(-1, 1, 8641, dtype=np.float32), np.linspace(0, 1, 121, dtype=np.float32))
    path = tmp_path / "ck.safetensors"
    checkpoint.save(path, params, opt, config=CFG, step=7, epoch=1, ratio=ratio)
    like = jax.eval_shape(tx.init, adapters.abstract(CFG.adapter))
    ck = checkpoint.load(path, expect=CFG, opt_like=like)
    assert (ck.config, ck.step, ck.epoch) == (CFG, 7, 1)
    for want, got in ((params, ck.params), (opt, ck.opt_state)):
        assert jax.tree_util.tree_structure(want) == jax.tree_util.tree_structure(got)
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(ck.ratio[0], ratio[0])

    # another optimiser: plain Adam names its moments opt/0/mu/..., this file has adamw's opt/1/0/mu/...
    other = jax.eval_shape(optax.adam(1e-3).init, adapters.abstract(CFG.adapter))
    with pytest.raises(TrainError, match=r"ck.safetensors: checkpoint has opt/1/0/count .*which the current optimiser "
                                         r"does not have"):
        checkpoint.load(path, opt_like=other)
    tensors, meta = _tensors(path)
    # a leaf missing
    damaged = {k: v for k, v in tensors.items() if k != "opt/1/0/nu/blocks/0/gate"}
    save_tensors(damaged, str(tmp_path / "lack.safetensors"), metadata=meta)
    with pytest.raises(TrainError, match=r"lack.safetensors: checkpoint lacks opt/1/0/nu/blocks/0/gate \(1,\), which "
                                         r"the current optimiser needs"):
        checkpoint.load(tmp_path / "lack.safetensors", opt_like=like)
    # a leaf of another shape
    damaged = {**tensors, "opt/1/0/mu/query": np.zeros(33, np.float32)}
    save_tensors(damaged, str(tmp_path / "shape.safetensors"), metadata=meta)
    with pytest.raises(TrainError, match=r"shape.safetensors: opt/1/0/mu/query is float32 \(33,\) in the checkpoint "
                                         r"but the current optimiser needs float32 \(32,\)"):
        checkpoint.load(tmp_path / "shape.safetensors", opt_like=like)
    # parameters that do not fit the adapter the metadata describes
    wide = dataclasses.replace(CFG, adapter=dataclasses.replace(CFG.adapter, width=64))
    save_tensors(tensors, str(tmp_path / "adapter.safetensors"),
                 metadata={**meta, "train_config": json.dumps(wide.to_dict())})
    with pytest.raises(TrainError, match=r"adapter.safetensors: params/action_embed/bias is float32 \(32,\) in the "
                                         r"checkpoint but the adapter configuration needs float32 \(64,\)"):
        checkpoint.load(tmp_path / "adapter.safetensors")
    # a checkpoint of the old format (optimiser arrays by position)
    save_tensors(tensors, str(tmp_path / "v1.safetensors"), metadata={**meta, "format": "jaxadapter.train/1"})
    with pytest.raises(TrainError, match=r"v1.safetensors: .*format 'jaxadapter.train/1'.*older version"):
        checkpoint.load(tmp_path / "v1.safetensors")
    # a file cut short (a copy that did not finish): refused with the way out
    (tmp_path / "cut.safetensors").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    for read in (checkpoint.load, checkpoint.read_config):
        with pytest.raises(TrainError, match=r"cut.safetensors: unreadable checkpoint, damaged or cut short \(.*\); "
                                             r"it cannot be resumed: train the run again with train.py --overwrite"):
            read(tmp_path / "cut.safetensors")


def test_nan_loss_stops_and_keeps_the_last_checkpoint(tmp_path):
    cache = make_standin(seed=2)
    saved = {}

    def poison_after_epoch_1(msg):
        if "epoch 1/2:" in msg:
            ck = tmp_path / "run" / "checkpoint.safetensors"
            saved["bytes"] = hashlib.sha256(ck.read_bytes()).hexdigest()
            for e in cache.episodes:
                e.features[5:] = np.nan  # the data goes bad during epoch 2

    with pytest.raises(TrainError, match=r"training loss became nan at step \d+ \(epoch 2\).*checkpoint.safetensors \(epoch 1\)"):
        training.train(cache, tmp_path / "run", CFG, log=poison_after_epoch_1)
    ck = tmp_path / "run" / "checkpoint.safetensors"
    assert hashlib.sha256(ck.read_bytes()).hexdigest() == saved["bytes"]
    lines = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["kind"] == "error" and lines[-1]["epoch"] == 2
    assert training.load_run(tmp_path / "run")["epoch"] == 1


def test_baselines_match_direct_computation():
    cache = make_standin(seed=3, zero_shot=True)
    out = training.baselines(cache, CFG)
    data = training.prepare_data(cache, CFG)
    # prior: frequencies of the training targets, the seen classes scaled by 1 - 1/(N+1): with no class
    # seen only once, the unseen ones share 1/(N+1) (sampling.smoothed_prior)
    tb, tc = data.train.target_button, data.train.target_camera
    on_tr = actions.CAMERA_ON_TABLE[tb]
    assert min(np.unique(tb, return_counts=True)[1]) > 1
    pb = {c: np.mean(tb == c) * (1 - 1 / (len(tb) + 1)) for c in np.unique(tb)}
    pc = {c: np.mean(tc[on_tr] == c) * (1 - 1 / (on_tr.sum() + 1)) for c in np.unique(tc[on_tr])}
    vb, vc = data.val.target_button, data.val.target_camera
    on = actions.CAMERA_ON_TABLE[vb]
    ce = np.mean([-np.log(pb[b]) - (np.log(pc[c]) if o else 0.0) for b, c, o in zip(vb, vc, on)])
    assert out["prior"]["val_ce"] == pytest.approx(ce, rel=1e-6)
    # zero-shot: the stored log-probs and marginals at the validation targets
    by = {e.name: e for e in cache.episodes}
    ce_zs, mae_zs, n = 0.0, 0.0, 0
    for name in data.val_names:
        e = by[name]
        for t in range(CFG.window - 1, e.length):
            o = actions.CAMERA_ON_TABLE[e.button_class[t]]
            ce_zs += -e.zs_button_logp[t] - (e.zs_camera_logp[t] if o else 0.0)
            truth = actions.binary_vector(*actions.classes_to_factored(e.button_class[t:t + 1], e.camera_class[t:t + 1]))[0]
            mae_zs += np.abs(e.zs_marginals[t] - truth).mean()
            n += 1
    assert out["vpt_zero_shot"]["val_ce"] == pytest.approx(ce_zs / n, rel=1e-5)
    assert out["vpt_zero_shot"]["val_mae"] == pytest.approx(mae_zs / n, rel=1e-5)
    assert "vpt_zero_shot" not in training.baselines(make_standin(seed=3), CFG)


def test_prior_correction_restores_the_natural_prior():
    """A fresh model with zero head weights predicts the sampled prior; corrected, exactly the natural one."""
    cache = make_standin(seed=4, popularity=[0.6, 0.2, 0.1, 0.05, 0.03, 0.02])
    cfg = dataclasses.replace(CFG, data=dataclasses.replace(CFG.data, balance_power=0.7))
    data = training.prepare_data(cache, cfg)
    from jaxadapter.data import sampling

    s = sampling.BalancedSampler(data.train, cfg.data.balance_power)
    acfg = cfg.adapter
    p = adapters.set_output_prior(adapters.init(jax.random.PRNGKey(0), acfg), *s.sampled_log_prior())
    p["head"]["buttons"]["weight"] = p["head"]["buttons"]["weight"] * 0
    p["head"]["camera"]["weight"] = p["head"]["camera"]["weight"] * 0
    m = training.evaluate(p, acfg, data.val, s.log_prior_ratio())
    base = training.baselines(cache, cfg)["prior"]
    assert m["ce"] == pytest.approx(base["val_ce"], rel=1e-5)
    assert m["mae"] == pytest.approx(base["val_mae"], rel=1e-4)
    uncorrected = training.evaluate(p, acfg, data.val, (np.zeros(8641, np.float32), np.zeros(121, np.float32)))
    assert uncorrected["ce"] > m["ce"] + 0.03


def test_bad_inputs_get_one_clear_error(tmp_path):
    cache = make_standin(length=20)
    with pytest.raises(TrainError, match=r"window T=30 is longer than every episode \(the longest, ep\d\d, has 20 steps\)"):
        training.train(cache, tmp_path / "r", dataclasses.replace(CFG, adapter=dataclasses.replace(CFG.adapter, window=30)),
                       log=lambda m: None)
    with pytest.raises(TrainError, match="no episodes to train on"):
        training.train(StandInCache([], 16), tmp_path / "r", CFG, log=lambda m: None)
    with pytest.raises(TrainError, match="adapter must be an adapter configuration, got str"):
        TrainConfig(adapter="lstm")
    with pytest.raises(TrainError, match="warmup is a fraction"):
        OptimConfig(warmup=5)
    with pytest.raises(TrainError, match="has 16-d features but the adapter configuration says feature_dim 32"):
        training.train(cache, tmp_path / "r", dataclasses.replace(CFG, adapter=dataclasses.replace(CFG.adapter, feature_dim=32)),
                       log=lambda m: None)
    with pytest.raises(TrainError, match=r"run.json: optim: unknown option 'lrr' \(known: clip, lr, warmup, weight_decay\)"):
        TrainConfig.from_dict({**CFG.to_dict(), "optim": {"lrr": 1.0}}, where="run.json")
    assert not (tmp_path / "r").exists()  # nothing is written before the inputs are checked
    with pytest.raises(TrainError, match="not a training run folder"):
        training.load_run(tmp_path / "nothing")
