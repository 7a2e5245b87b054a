#!/usr/bin/env python
"""Encode and train-step speed on whatever device JAX runs on (a GPU: ``benchmarks/device.sh``), both precisions.

Only JAX and jaxadapter (no PyTorch peers): VPT-1x encoding (random weights at the released 1x shapes),
SigLIP2-B/16-224 encoding, and the adapter train step (transformer and FiLM at the training defaults over
1024-d features), each in fp32 and bf16, interleaved round by round. Prints the device, frames/s
(samples/s for the step) and the bf16 / fp32 ratio.

    python benchmarks/bench_device.py [--vpt-frames 1024] [--siglip-frames 512] [--steps 50] [--rounds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxadapter.backbones import siglip, vpt  # noqa: E402
from jaxadapter.training import adapters  # noqa: E402
from jaxadapter.training import loop as training  # noqa: E402

# OpenAI's foundation-model-1x.model net kwargs (the same as tests/reference/vpt_torch.py's KWARGS_1X)
VPT_1X = dict(
    attention_heads=16, attention_mask_style="clipped_causal", attention_memory_size=256, diff_mlp_embedding=False,
    hidsize=1024, img_shape=[128, 128, 3], impala_chans=[16, 32, 32], impala_kwargs={"post_pool_groups": 1},
    impala_width=4, init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1}, n_recurrence_layers=4,
    only_img_input=True, pointwise_ratio=4, pointwise_use_activation=False, recurrence_is_residual=True,
    recurrence_type="transformer", timesteps=128, use_pointwise_layer=True, use_pre_lstm_ln=False,
)


def best_rate(fns: dict, items: int, rounds: int) -> dict:
    """``{name: fn}`` run in turn for ``rounds`` rounds; ``{name: items / best seconds}``."""
    best = {k: float("inf") for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t)
    return {k: items / v for k, v in best.items()}


def show(title: str, rates: dict, unit: str) -> None:
    r32, r16 = rates["fp32"], rates["bf16"]
    print(f"{title:28s} fp32 {r32:9.1f} {unit}/s   bf16 {r16:9.1f} {unit}/s   bf16/fp32 {r16 / r32:5.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vpt-frames", type=int, default=1024)
    ap.add_argument("--siglip-frames", type=int, default=512)
    ap.add_argument("--siglip-batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    dev = jax.devices()[0]
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, device {dev.device_kind} x{jax.device_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    rng = np.random.default_rng(0)

    cfg = vpt.VPTConfig.from_model_dict({"model": {"args": {"net": {"args": VPT_1X}, "pi_head_opts": {"temperature": 2.0}}}})
    params = vpt.init(jax.random.key(0), cfg)
    frames = rng.integers(0, 256, (args.vpt_frames, 128, 128, 3), dtype=np.uint8)
    bbs = {p: vpt.VPTBackbone(cfg, params, precision=p) for p in ("fp32", "bf16")}
    for bb in bbs.values():
        bb.encode(frames[:128])
    show("VPT-1x encode", best_rate({p: (lambda b=bb: b.encode(frames)) for p, bb in bbs.items()},
                                    args.vpt_frames, args.rounds), "frames")
    del bbs, params

    scfg = siglip.SiglipVisionConfig()
    sparams = siglip.init(jax.random.PRNGKey(0), scfg)
    sframes = rng.integers(0, 256, (args.siglip_frames, 224, 224, 3), dtype=np.uint8)
    sbbs = {p: siglip.SiglipBackbone("siglip", scfg, sparams, batch_size=args.siglip_batch, precision=p)
            for p in ("fp32", "bf16")}
    for bb in sbbs.values():
        bb.encode(sframes[: args.siglip_batch])
    show("SigLIP2-B/16-224 encode", best_rate({p: (lambda b=bb: b.encode(sframes)) for p, bb in sbbs.items()},
                                              args.siglip_frames, args.rounds), "frames")
    del sbbs, sparams

    for kind in ("transformer", "film"):
        base = training.TrainConfig(adapter=kind)
        batch = {
            "feats": jax.device_put(rng.normal(size=(base.batch, base.window, 1024)).astype(np.float32)),
            "prev": jax.device_put((rng.random((base.batch, base.window - 1, 42)) < 0.2).astype(np.float32)),
            "button": jax.device_put(rng.integers(0, 8641, base.batch).astype(np.int32)),
            "camera": jax.device_put(rng.integers(0, 121, base.batch).astype(np.int32)),
            "prev_button": jax.device_put(rng.integers(0, 8641, base.batch).astype(np.int32)),
            "prev_camera": jax.device_put(rng.integers(0, 121, base.batch).astype(np.int32)),
            "weight": jax.device_put(np.ones(base.batch, np.float32)),
        }
        steps = {}
        for p in ("fp32", "bf16"):
            cfg_p = dataclasses.replace(base, precision=p)
            acfg = training.adapter_config(cfg_p, 1024)
            tx = training.make_optimizer(cfg_p, 1000)
            step = training.make_train_step(acfg, tx)
            prm = adapters.init(jax.random.PRNGKey(0), acfg)
            state = {"p": prm, "o": tx.init(prm)}

            def run(step=step, state=state):
                for _ in range(args.steps):
                    state["p"], state["o"], loss = step(state["p"], state["o"], batch)
                jax.block_until_ready(loss)

            run()
            steps[p] = run
        show(f"{kind} adapter train step", best_rate(steps, args.steps * base.batch, args.rounds), "samples")
    print(f"load average after {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
