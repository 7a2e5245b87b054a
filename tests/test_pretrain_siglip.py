"""SigLIP pretraining on synthetic recordings (jaxadapter.training.pretrain_siglip) and its captions
(jaxadapter.data.captions): the grammar follows the replayed truth, tokens are padded as SigLIP's, the loss is
the paper's, pretraining lowers the validation loss, an interrupted run resumes bit for bit, and zero-shot
text -> frame retrieval on held-out frames beats chance on a known-answer case."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from jaxadapter import pretrain as cli
from jaxadapter.backbones import checkpoints, load_backbone, siglip, truth
from jaxadapter.data import captions as C
from jaxadapter.data import contractor
from jaxadapter.data import synthetic as S
from jaxadapter.errors import TrainError
from jaxadapter.training import pretrain_siglip as P
from jaxadapter.utils import unflatten

TINY = siglip.SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                                 image_size=32, patch_size=8)
# the known-answer case: two facets the frames show plainly (a wall filling the view, the horizon's height: 4
# captions), positives by caption
KNOWN = P.PretrainConfig(epochs=15, batch_size=32, learning_rate=3e-3, stride=2, text_layers=1, val_fraction=0.25,
                         facets=("wall", "pitch"), positives="caption")


# This module's programs compiled without most of XLA's optimisation (jax_disable_most_optimizations): each is
# compiled once and then runs for milliseconds, and compiling was most of the file's CPU time (21 of 37 s
# measured optimised, 10-11 s of it the train step; about half of that not). What is computed is the same: the
# known-answer run ends as an optimised build's does (val loss 199.0569 -> 17.5254 there, 199.0567 -> 17.5255
# here; recall the same). The caches are cleared on the way in and out: every program here is compiled so
# (whatever ran before in this process; the resumed run and its reference share every one), and none compiled
# so is reused after it.
pytestmark = pytest.mark.usefixtures("unoptimised_xla")  # conftest.py


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain_siglip")
    S.write_dataset(root / "data", 4, 160, seed=0, progress=False, workers=1)
    checkpoints.save_converted(root / "tiny", "siglip", siglip.demo_folder_config(TINY),
                               siglip.init(jax.random.PRNGKey(0), TINY))
    return root


@pytest.fixture(scope="module")
def trained(world):
    out = world / "known"
    lines = []
    last = P.pretrain(world / "data", out, KNOWN, init=str(world / "tiny"), progress=False, log=lines.append)
    return out, last, lines


# ------------------------------------------------------------------------------------------ captions


def test_vocabulary_and_padding_are_siglips():
    assert C.VOCAB[:4] == ("<pad>", "<eos>", "<bos>", "<unk>") and len(set(C.VOCAB)) == len(C.VOCAB)
    ids = C.tokenize(["inventory open", "Looking DOWN , zebra"], 6)
    w = C.WORD_ID
    np.testing.assert_array_equal(ids[0], [w["inventory"], w["open"], C.EOS, C.PAD, C.PAD, C.PAD])
    np.testing.assert_array_equal(ids[1], [w["looking"], w["down"], w[","], C.UNK, C.EOS, C.PAD])
    assert ids.dtype == np.int32 and C.unknown_words("looking at a zebra") == ["at", "a", "zebra"]
    with pytest.raises(C.CaptionError, match="do not fit in 5 tokens"):
        C.tokenize("a b c d e", 5)
    assert C.tokenize("a b c d", 5)[0, -1] == C.EOS  # a full text ends in eos: the pooled last token


def test_captions_follow_the_replayed_truth():
    sim = S.Simulation(0, 1)
    seen = set()
    for _ in range(300):
        sim.observe(render=False)
        w, r = sim.world, sim.rays
        lab = truth.frame_labels(w, r)
        d = C.describe(w, r)
        cap = C.caption(w, r)
        assert cap.split(" , ") == [d[f] for f in C.FACETS]
        assert not C.unknown_words(cap) and len(cap.split()) + 1 <= C.max_tokens()
        assert (d["wall"] == "wall ahead") == bool(lab["truth_wall"])
        assert d["gui"] == ("inventory open" if w.gui_open else "inventory closed")
        assert d["hotbar"].endswith(f"slot {w.hotbar + 1}")
        kind = truth.KINDS[lab["truth_crosshair"]].replace("_", " ")
        assert d["crosshair"] == "crosshair on nothing" if lab["truth_crosshair"] == 0 else d["crosshair"].startswith(
            f"crosshair on {kind} {'within' if lab['truth_reach'] else 'out of'}")
        where = {0: None, 1: "to the left", 2: "ahead", 3: "to the right"}[lab["truth_target"]]
        assert (d["target"] == "no log or ore in view") == (where is None)
        assert where is None or d["target"].endswith(where)
        seen.add(d["crosshair"].split(" within")[0].split(" out of")[0])
        sim.step(sim.decide())
    assert len(seen) >= 3
    assert C.caption(w, r, ("pitch", "gui")) == f"{d['gui']} , {d['pitch']}"  # always in FACETS order
    with pytest.raises(C.CaptionError, match="unknown caption facet"):
        C.caption(w, r, ("colour",))
    assert C.replay_captions(S.Origin(0, 1, 0), [299], ("gui",)) == [d["gui"]]


# ----------------------------------------------------------------------------------- loss, retrieval


def test_sigmoid_loss_is_the_papers():
    rng = np.random.default_rng(0)
    img, txt = rng.normal(size=(5, 8)), rng.normal(size=(5, 8))
    params = P.init_text(jax.random.PRNGKey(0), P.text_config_for(TINY, P.PretrainConfig(text_layers=1)))
    t, b = float(np.exp(params["logit_scale"][0])), float(params["logit_bias"][0])
    assert t == pytest.approx(10.0) and b == -10.0  # SigLIP's initialisation: t' = log 10, b = -10
    x = img / np.linalg.norm(img, axis=1, keepdims=True)
    y = txt / np.linalg.norm(txt, axis=1, keepdims=True)
    z = 2 * np.eye(5) - 1
    want = -np.sum(np.log(1 / (1 + np.exp(-z * (t * y @ x.T + b))))) / 5  # Zhai et al. 2023, Algorithm 1
    logits = siglip.logits_per_text(txt, img, params["logit_scale"], params["logit_bias"])
    assert float(P.sigmoid_loss(logits, z)) == pytest.approx(want, rel=1e-5)
    ids = np.array([[5, 1, 0], [6, 1, 0], [5, 1, 0]])
    np.testing.assert_array_equal(np.asarray(P._labels(ids, "caption")), [[1, -1, 1], [-1, 1, -1], [1, -1, 1]])
    # the floor: a constant logit at the share of positives
    p = 1 / 5
    assert P.floor_loss(np.arange(5)[:, None], "diagonal") == pytest.approx(-(5 * math.log(p) + 20 * math.log(1 - p)) / 5)


def test_retrieval_and_its_chance_on_a_known_answer():
    caps = ["a", "a", "b", "c", "c", "c"]
    queries = ["a", "b", "c"]
    perfect = np.array([[c == q for c in caps] for q in queries], float)
    r = P.retrieval(perfect, queries, caps)
    assert r["recall@1"] == 1.0 and r["recall@5"] == 1.0
    assert r["chance@1"] == pytest.approx(np.mean([2 / 6, 1 / 6, 3 / 6]))
    assert r["chance@5"] == pytest.approx(np.mean([1.0, 5 / 6, 1.0]))
    r = P.retrieval(-perfect, queries, caps)  # every right frame ranked last
    assert r["recall@1"] == 0.0
    draws = np.random.default_rng(0).random((20000, 10)).argsort(1)[:, :3]  # the chance formula, by simulation
    assert np.mean((draws < 2).any(1)) == pytest.approx(C.recall_chance([2], 10, 3)[0], abs=0.01)


# ---------------------------------------------------------------------------------------- pretraining


def test_pretraining_lowers_the_validation_loss_and_retrieves_above_chance(trained):
    out, last, lines = trained
    history = [json.loads(ln) for ln in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    first = history[0]
    assert [h["epoch"] for h in history] == list(range(KNOWN.epochs + 1)) and history[-1] == last
    print(f"\nval loss {first['val_loss']:.4f} -> {last['val_loss']:.4f} (floor {last['val_floor']:.4f}); "
          f"recall@1 {last['recall@1']:.3f} (chance {last['chance@1']:.3f}), recall@5 {last['recall@5']:.3f} "
          f"(chance {last['chance@5']:.3f}) over {last['queries']} captions x {last['frames']} frames")
    assert last["val_loss"] < first["val_loss"] - 1.0
    assert last["val_loss"] < last["val_floor"]  # below what a model that ignores the pairs can reach
    assert last["recall@1"] >= last["chance@1"] + 0.2 and last["recall@5"] >= last["chance@5"] + 0.2
    assert any("epoch 15/15" in ln for ln in lines)


def test_the_folder_loads_as_a_backbone_with_both_towers(trained, world):
    out, last, _ = trained
    bb = load_backbone(out)
    assert bb.kind == "siglip" and bb.text is not None and bb.config == TINY
    vocab, length = P.tokenizer_of(out)
    assert vocab == C.VOCAB and length == bb.text.config.max_position_embeddings
    assert bb.text.config.vocab_size == len(C.VOCAB) and bb.text.feature_dim == bb.feature_dim
    # the extraction's path (frames as recorded, the backbone's own preprocessing) gives the training embeddings
    eps, _ = contractor.find_episodes(world / "data", P.READER)
    frames = next(contractor.iter_episode_frames(eps[-1], None, P.READER, chunk=32))[:: KNOWN.stride]
    tcfg = bb.text.config
    # the held-out recording at the run's stride: its validation pairs; the first 16 of them and its distinct
    # captions (the retrieval queries) are batches the run's evaluation embedded (80 pairs = 64 + 16)
    pairs, _ = P.load_pairs(eps[-1:], TINY, bb.preprocessing, tcfg, KNOWN)
    queries = sorted(set(pairs.captions))
    assert len(frames) == 16 and len(pairs) == 80 and len(queries) >= 2
    _, tensors = P.read_checkpoint(out / "train" / "checkpoint.safetensors")
    params = {k[len("params/"):]: v for k, v in tensors.items() if k.startswith("params/")}
    params = unflatten(params)
    img, txt = P.embed(params, TINY, tcfg, P.Pairs(pairs.x[:16], pairs.ids[:16], pairs.captions[:16]),
                       bb.preprocessing.pixel_table(), np.zeros((1,), np.float32), queries)
    np.testing.assert_allclose(bb.encode(frames), img, rtol=1e-5, atol=1e-5)
    ids = C.tokenize(queries, length)
    np.testing.assert_allclose(bb.encode_text(ids), txt, rtol=1e-5, atol=1e-5)
    assert bb.logit_bias == pytest.approx(float(params["logit_bias"][0]))


def test_an_interrupted_run_resumes_bit_identically(trained, world):
    out, _, _ = trained
    again = world / "interrupted"

    def stop(epoch, step):
        if epoch == 3 and step == 17:  # inside epoch 3 (7 steps an epoch): epochs 1-2 are in the checkpoint
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        P.pretrain(world / "data", again, KNOWN, init=str(world / "tiny"), progress=False, log=lambda m: None,
                   on_step=stop)
    meta, _ = P.read_checkpoint(again / "train" / "checkpoint.safetensors")
    assert meta["epoch"] == 2
    with pytest.raises(TrainError, match="already there; continue it"):
        P.pretrain(world / "data", again, KNOWN, init=str(world / "tiny"), progress=False, log=lambda m: None)
    lines = []
    P.pretrain(world / "data", again, KNOWN, init=str(world / "tiny"), resume=True, progress=False, log=lines.append)
    assert any("resuming" in ln and "after epoch 2" in ln for ln in lines)
    for name in ("params.safetensors", "train/metrics.jsonl"):
        assert (again / name).read_bytes() == (out / name).read_bytes(), name
    _, ta = P.read_checkpoint(again / "train" / "checkpoint.safetensors")
    _, tb = P.read_checkpoint(out / "train" / "checkpoint.safetensors")
    assert sorted(ta) == sorted(tb) and all(np.array_equal(ta[k], tb[k]) for k in ta)  # optimiser state too
    other = dataclasses.replace(KNOWN, learning_rate=1e-3)
    with pytest.raises(TrainError, match="cannot resume: the run there was made with config.learning_rate 0.003"):
        P.pretrain(world / "data", again, other, init=str(world / "tiny"), resume=True, progress=False)


# ------------------------------------------------------------------------------------- command line


def test_command_line_errors(world, tmp_path, capsys):
    real = tmp_path / "real"
    real.mkdir()
    for name in ("x.mp4", "x.jsonl"):  # a recording without a synthetic.json: not captionable
        (real / name).write_bytes((world / "data" / next(p.name for p in (world / "data").glob("*.jsonl"))).read_bytes()
                                  if name.endswith("jsonl") else next((world / "data").glob("*.mp4")).read_bytes())
    (real / "y.mp4").write_bytes((real / "x.mp4").read_bytes())
    (real / "y.jsonl").write_bytes((real / "x.jsonl").read_bytes())
    code = cli.main(["siglip2", "--data", str(real), "--out", str(tmp_path / "o"), "--init", str(world / "tiny"),
                     "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: ") and "is not a synthetic one" in err and err.count("\n") == 1
    code = cli.main(["siglip2", "--data", str(world / "data"), "--out", str(world / "tiny"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "holds a backbone that is not a pretraining run" in err
    with pytest.raises(SystemExit):
        cli.parser().parse_args(["siglip2", "--data", "d", "--out", "o", "--resume", "--overwrite"])
