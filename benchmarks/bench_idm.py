"""IDM labelling speed: jaxadapter's inverse dynamics model (JAX, fp32 and bf16) against OpenAI's on the same frames.

The peer is OpenAI's own ``InverseActionNet`` (``lib/policy.py`` from ``--vpt-repo`` or ``$VPT_REPO``: a checkout
or a bare git mirror of Video-Pre-Training, extracted to a temporary folder; stand-ins for gym3 / attrs / minerl
where missing) with the IDM heads of ``tests/reference/idm_torch.py`` on top (a linear and a log-softmax: OpenAI's
``DictActionHead`` needs gym3); without a repository the peer is that reference alone, which gives the same
numbers as OpenAI's code (tests/test_idm.py) and about its speed. Both run OpenAI's demo loop: 128 frames per
call, the state carried. Frames come from ``--video`` (decoded and resized as the labeller does) or are random.

Layouts: ``small`` (the tests' 32x32, width 1, hidsize 64) and ``4x`` (the released 4x_idm shapes, 482M
parameters, random weights built in memory: no 1.9 GB file is written; about 70 GFLOP per frame, so a CPU
needs minutes per window).

    python benchmarks/bench_idm.py [--layout small|4x] [--frames 256] [--rounds 2] [--vpt-repo PATH] [--video F]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from benchmarks.common import KEEPS_FREED_MEMORY, DotPeak, interleave, load, page_faults, report  # noqa: E402
from jaxadapter.backbones import idm  # noqa: E402
from jaxadapter.backbones.checkpoints import assign_strict  # noqa: E402
from jaxadapter.label import read_video  # noqa: E402
from jaxadapter.utils import unflatten  # noqa: E402
from tests.reference import idm_torch as R  # noqa: E402

LAYOUTS = {
    "small": dict(R.KWARGS_4X, img_shape=[32, 32, 16], impala_width=1, hidsize=64, attention_heads=4,
                  conv3d_params=dict(R.KWARGS_4X["conv3d_params"], outchan=16)),
    "4x": R.KWARGS_4X,
}


def build(kwargs: dict, seed: int = 0):
    """(reference policy, JAX model) with the same random weights, in memory."""
    policy = R.build_policy(kwargs, R.PI_HEAD_4X, seed)
    sd = {k: v.numpy() for k, v in policy.state_dict().items()}
    cfg = idm.IDMConfig.from_model_dict({"model": {"args": {"net": {"args": kwargs}, "pi_head_opts": R.PI_HEAD_4X}}})
    flat, _ = assign_strict(sd, idm.param_shapes(cfg), idm._rule, lambda k: False, "<in memory>")
    return policy, cfg, unflatten(flat), sd


class OpenAIPeer:
    """OpenAI's InverseActionNet with the reference's heads, OpenAI's demo loop."""

    def __init__(self, repo: str, kwargs: dict, policy, sd, tmp: str):
        path = Path(tmp) / "w.weights"
        torch.save({k: torch.from_numpy(v) for k, v in sd.items() if k.startswith("net.")}, path)
        self.net = R.openai_inverse_action_net(repo, kwargs, path, tmp)
        self.heads = policy.pi_head

    def log_probs(self, frames):
        state, outs = self.net.initial_state(1), []
        with torch.inference_mode():
            for s in range(0, len(frames), 128):
                x = torch.from_numpy(np.ascontiguousarray(frames[None, s : s + 128]))
                (latent, _), state = self.net({"img": x}, state, {"first": torch.zeros(x.shape[:2])})
                outs.append({k: h(latent)[0].numpy() for k, h in self.heads.items()})
        return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--layout", default="small", choices=sorted(LAYOUTS))
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--video", default=None, help="an .mp4 to take the frames from (default: random frames)")
    ap.add_argument("--vpt-repo", default=os.environ.get("VPT_REPO"))
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    kwargs = LAYOUTS[args.layout]
    print(f"cores {os.cpu_count()}, torch threads {args.threads}, jax {jax.__version__} ({jax.default_backend()}), "
          f"torch {torch.__version__}; load average before: {load()}; freed memory kept (jaxadapter.allocator): "
          f"{KEEPS_FREED_MEMORY}")
    policy, cfg, params, sd = build(kwargs)
    models = {p: idm.InverseDynamicsModel(cfg, params, precision=p) for p in ("fp32", "bf16")}
    h, w = cfg.frame_shape[:2]
    if args.video:
        frames = np.stack(list(read_video(Path(args.video), (h, w)))[: args.frames])
    else:
        frames = np.random.default_rng(0).integers(0, 256, (args.frames, h, w, 3), dtype=np.uint8)
    n = len(frames)
    with tempfile.TemporaryDirectory() as tmp:
        if args.vpt_repo:
            peer, peer_name = OpenAIPeer(args.vpt_repo, kwargs, policy, sd, tmp), "openai"
        else:
            peer_name = "reference"
            peer = type("Ref", (), {"log_probs": staticmethod(lambda f: R.run_windows(policy, f, 128)[0])})
        print(f"IDM {args.layout}: {models['fp32'].num_params:,} parameters, {n} frames {h}x{w} "
              f"({'from ' + args.video if args.video else 'random'}), peer {peer_name}, {args.rounds} rounds")
        for p, m in models.items():
            t = time.perf_counter()
            m.window_log_probs(frames[:128])
            print(f"jax {p}: compile + first window {time.perf_counter() - t:.1f} s")
        peak = DotPeak()
        out = {}
        contenders = {
            "jax fp32": lambda: out.__setitem__("jax fp32", models["fp32"].log_probs(frames, tail="short")),
            "jax bf16": lambda: out.__setitem__("jax bf16", models["bf16"].log_probs(frames, tail="short")),
            f"{peer_name} fp32": lambda: out.__setitem__("peer", peer.log_probs(frames)),
        }
        times = interleave(contenders, args.rounds, peak)
        faults = {k: page_faults(f) for k, f in contenders.items()}
    fps = {k: n / min(v) for k, v in times.items()}
    err = max(float(np.abs(np.exp(out["jax fp32"][k]) - np.exp(out["peer"][k])).max()) for k in ("buttons", "camera"))
    agree = np.mean([(out["jax bf16"][k].argmax(-1) == out["jax fp32"][k].argmax(-1)).mean() for k in ("buttons", "camera")])
    print(f"\n{idm.flops_per_frame(cfg) / 1e9:.2f} GFLOP/frame; max |p jax fp32 - p peer| {err:.1e}; "
          f"argmax agreement jax bf16 vs fp32 {agree:.4f}")
    print("  page faults a pass over the frames: " + ", ".join(f"{k} {v:,}" for k, v in faults.items()))
    report([(k, "bf16" if "bf16" in k else "fp32", v) for k, v in fps.items()], idm.flops_per_frame(cfg), peak)
    for k in ("jax fp32", "jax bf16"):
        print(f"  {k} / {peer_name} fp32: {fps[k] / fps[f'{peer_name} fp32']:.2f}x")
    print(f"load average after: {load()}")


if __name__ == "__main__":
    main()
