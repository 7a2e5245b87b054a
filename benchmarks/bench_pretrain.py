"""Pretraining speed: a train step of the demo's VPT tower (behaviour cloning) and of its SigLIP2 pair (sigmoid loss),
JAX against its PyTorch peer on the same inputs, and against the machine's measured fp32 matmul rate.

* ``vpt``: :func:`jaxadapter.training.pretrain_vpt.make_step` on one chunk of 4 lanes x 32 frames at 64x64
  (:func:`jaxadapter.backbones.vpt.demo_config`); ``vpt lax.map`` is the same step with the CNN run 4 frames at
  a time through ``lax.map`` (what inference does, 10x slower to differentiate on XLA:CPU); the peer is the
  reference policy of ``tests/reference/vpt_torch.py`` (OpenAI's modules) with the same NLL and AdamW.
* ``siglip``: :mod:`jaxadapter.training.pretrain_siglip`'s step on 64 (frame, caption) pairs, the demo's
  vision tower (96x96, patch 16, width 192, 3 layers) and a 3-layer text tower; the peer is transformers'
  ``SiglipModel`` of the same configuration with the same loss and AdamW.

FLOPs are XLA's cost analysis of the forward pass (the CNN unrolled, so every conv is counted), times 3 for
the step. Rounds are interleaved (``benchmarks/common.py``); the best round of each contender is reported.

    python benchmarks/bench_pretrain.py [--rounds 3] [--no-lax-map]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import DotPeak, interleave, load, report  # noqa: E402
from jaxadapter.backbones import siglip, vpt_release  # noqa: E402
from jaxadapter.backbones import vpt as V  # noqa: E402
from jaxadapter.binary import camera_on  # noqa: E402
from jaxadapter.data import captions  # noqa: E402
from jaxadapter.training import pretrain_siglip as PS  # noqa: E402
from jaxadapter.training import pretrain_vpt as PV  # noqa: E402
from tests.reference import vpt_torch as T  # noqa: E402

LANES = 4
PAIRS = 64


def _flops(fn, *args) -> float:
    c = jax.jit(fn).lower(*args).compile().cost_analysis()
    return float((c[0] if isinstance(c, list) else c)["flops"])


def vpt_contenders(lax_map: bool):
    """{name: step fn}, FLOPs per frame of the step, frames per step."""
    cfg, tc = V.demo_config(), PV.PretrainConfig(batch=LANES)
    t = cfg.timesteps
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (LANES, t, *cfg.img_shape), dtype=np.uint8)
    first = np.zeros((LANES, t), bool)
    first[:, 0] = True
    bcls = rng.integers(0, 8641, (LANES, t))
    ccls = np.where(camera_on(bcls), rng.integers(0, 121, (LANES, t)), 60)
    weight = np.ones((LANES, t), np.float32)
    batch = tuple(map(jnp.asarray, (frames, first, bcls, ccls, weight)))
    params = V.init(jax.random.key(0), cfg)
    opt = PV.make_optimizer(tc, 1000)
    held = {"ours": [params, opt.init(params), PV.fresh_state(cfg, LANES)]}
    step = PV.make_step(cfg, tc, 1000)

    def ours():
        p, o, s = held["ours"]
        p, o, s, sums = step(p, o, s, *batch)
        held["ours"] = [p, o, s]
        jax.block_until_ready(sums)

    contenders = {"vpt (jax)": ours}
    if lax_map:
        def mapped_loss(p, *a):
            latent, new = V.forward_chunk(p, cfg, a[0], a[1], jax.lax.stop_gradient(a[5]))
            sums = PV.nll_sums(V.heads(p, cfg, latent), a[2], a[3], a[4])
            return (sums["nll_buttons"] + sums["nll_camera"]) / sums["n"], new

        def mstep(p, o, s, *b):
            g, s = jax.grad(mapped_loss, has_aux=True)(p, *b, s)
            u, o = opt.update(g, o, p)
            return optax.apply_updates(p, u), o, s

        mapped = jax.jit(mstep, compiler_options=V._cpu_compiler_options())
        held["mapped"] = [V.init(jax.random.key(0), cfg), None, PV.fresh_state(cfg, LANES)]
        held["mapped"][1] = opt.init(held["mapped"][0])

        def via_map():
            held["mapped"] = list(mapped(*held["mapped"], *batch))
            jax.block_until_ready(held["mapped"][2])

        contenders["vpt lax.map (jax)"] = via_map

    policy = T.Policy(vpt_release.model_dict(cfg)["model"]["args"]["net"]["args"]).train()
    topt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    tf, tfirst = torch.from_numpy(frames), torch.from_numpy(first)
    tb, tc_, tw = torch.from_numpy(bcls), torch.from_numpy(ccls), torch.from_numpy(weight)
    tstate = [policy.initial_state(LANES)]
    on = torch.from_numpy(np.array(camera_on(bcls), np.float32))

    def peer():
        latent, state = policy.net(tf, tfirst, tstate[0])
        nll_b = -policy.pi_head["buttons"](latent)[:, :, 0].gather(-1, tb[..., None])[..., 0]
        nll_c = -policy.pi_head["camera"](latent)[:, :, 0].gather(-1, tc_[..., None])[..., 0] * on
        loss = (tw * (nll_b + nll_c)).sum() / tw.sum()
        topt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), tc.clip)
        topt.step()
        tstate[0] = _detached(state)

    contenders["vpt (torch)"] = peer
    fwd = _flops(lambda p, f, fi, s: V.forward_chunk(p, cfg, f, fi, s, microbatch=None)[0], params, batch[0],
                 batch[1], PV.fresh_state(cfg, LANES))
    return contenders, 3 * fwd / (LANES * t), LANES * t


def _detached(state):
    if isinstance(state, torch.Tensor):
        return state.detach()
    if isinstance(state, (list, tuple)):
        return type(state)(_detached(s) for s in state)
    return state


def siglip_contenders():
    from transformers import SiglipConfig, SiglipModel  # test-only dependency: the peer

    cfg = PS.PretrainConfig()
    vcfg = siglip.demo_config()
    tcfg = PS.text_config_for(vcfg, cfg)
    kind, _, pre, vision, _, _ = PS._start(None, 0)
    params = {**vision, **PS.init_text(jax.random.PRNGKey(1), tcfg)}
    opt, step, _ = PS._steps(vcfg, tcfg, cfg, 1000)
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (PAIRS, vcfg.image_size, vcfg.image_size, 3), dtype=np.uint8)
    ids = rng.integers(len(captions.SPECIALS), len(captions.VOCAB), (PAIRS, tcfg.max_position_embeddings)).astype(np.int32)
    table, pos = jax.device_put(pre.pixel_table()), np.zeros((1,), np.float32)
    held = [params, opt.init(params)]

    def ours():
        p, o, loss = step(*held, x, ids, table, pos)
        held[:] = [p, o]
        jax.block_until_ready(loss)

    hf = SiglipModel(SiglipConfig(
        vision_config=dict(hidden_size=vcfg.hidden_size, intermediate_size=vcfg.intermediate_size,
                           num_hidden_layers=vcfg.num_hidden_layers, num_attention_heads=vcfg.num_attention_heads,
                           image_size=vcfg.image_size, patch_size=vcfg.patch_size),
        text_config=dict(vocab_size=tcfg.vocab_size, hidden_size=tcfg.hidden_size,
                         intermediate_size=tcfg.intermediate_size, num_hidden_layers=tcfg.num_hidden_layers,
                         num_attention_heads=tcfg.num_attention_heads,
                         max_position_embeddings=tcfg.max_position_embeddings,
                         **{f"{w}_token_id": captions.WORD_ID[f"<{w}>"] for w in ("pad", "bos", "eos")}))).train()
    topt = torch.optim.AdamW(hf.parameters(), lr=cfg.learning_rate, betas=(0.9, 0.95), weight_decay=cfg.weight_decay)
    pix = torch.from_numpy(x).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    tids = torch.from_numpy(ids).long()
    z = 2 * torch.eye(PAIRS) - 1

    def peer():
        out = hf(input_ids=tids, pixel_values=pix)
        loss = -torch.nn.functional.logsigmoid(z * out.logits_per_text).sum() / PAIRS
        topt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(hf.parameters(), 1.0)
        topt.step()

    fwd = _flops(lambda p: PS.loss_fn(p, vcfg, tcfg, "diagonal", x, ids, table, pos), params)
    return {"siglip (jax)": ours, "siglip (torch)": peer}, 3 * fwd / PAIRS, PAIRS


def bench(name: str, contenders: dict, flops_per_item: float, items: int, rounds: int, peak: DotPeak, unit: str):
    for fn in contenders.values():  # compile / warm up
        fn()
    times = interleave(contenders, rounds, peak)
    best = {k: min(v) for k, v in times.items()}
    print(f"\n{name}: {items} {unit} a step, {flops_per_item / 1e9:.3f} GFLOP a {unit[:-1]} (3x the forward)")
    for k, v in best.items():
        print(f"  {k:24s} {1000 * v:9.1f} ms a step (rounds: {', '.join(f'{1000 * t:.0f}' for t in times[k])})")
    report([(k, "fp32", items / v) for k, v in best.items()], flops_per_item, peak, unit)
    jax_s = best[next(k for k in best if k.endswith("(jax)"))]
    torch_s = best[next(k for k in best if k.endswith("(torch)"))]
    print(f"  jax against torch: {torch_s / jax_s:.2f}x the peer's speed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-lax-map", action="store_true", help="leave out the lax.map step (about 7 s a round)")
    args = ap.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    print(f"cores {os.cpu_count()}, jax {jax.__version__} ({jax.default_backend()}), torch {torch.__version__}; "
          f"load average before: {load()}")
    start = time.perf_counter()
    peak = DotPeak()
    bench("vpt behaviour cloning, demo tower", *vpt_contenders(not args.no_lax_map), args.rounds, peak, "frames")
    bench("siglip sigmoid loss, demo towers", *siglip_contenders(), args.rounds, peak, "pairs")
    print(f"\nload average after: {load()}; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
