"""VPT-1x encoding speed: jaxadapter (JAX, XLA:CPU) in fp32 and bf16 against OpenAI's original ``lib/``.

The peer is OpenAI's own ``MinecraftPolicy`` from the Video-Pre-Training repository: its ``lib/`` is taken
at run time from ``--vpt-repo`` or the ``VPT_REPO`` environment variable (a checkout, or a bare git mirror
whose ``HEAD:lib`` is extracted to a temporary folder; nothing is copied into this repository). Without
one the peer is ``tests/reference/vpt_torch.py`` (our PyTorch rewrite, slower than OpenAI's), and the
script says so. ``lib/policy.py`` imports gym3 and the action-space modules (attrs, minerl) at module level
for ``MinecraftAgentPolicy`` only; where they are not installed, empty stand-ins for those names are
registered so that the network class, ``MinecraftPolicy``, imports (it uses none of them).

Two comparisons, each with its contenders interleaved round by round on the same frames:

* the whole network (CNN + transformer, chunks of 128 frames carrying the state): jax fp32, jax bf16,
  OpenAI fp32 (OpenAI's code fails under ``torch.autocast``: ``xf.attention`` asserts that Q, K and its
  float32 state share a dtype);
* the image encoder alone (``img_preprocess`` + ImpalaCNN + ``img_process.linear``, 97% of the FLOPs):
  jax fp32, jax bf16, OpenAI fp32, OpenAI under ``torch.autocast("cpu", torch.bfloat16)``.

Prints frames/s, GFLOP/s and the fraction of the measured dot peak at each contender's precision, the
ratios, and the load average before and after. Random weights at the released 1x shapes; the latents of
jax fp32 and the peer are compared as a check.

    python benchmarks/bench_vpt.py [--vpt-repo PATH] [--frames 256] [--cnn-frames 128] [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from common import DotPeak, interleave, load, report  # noqa: E402

from jaxadapter.backbones import vpt  # noqa: E402
from tests.reference import vpt_torch as R  # noqa: E402


def flops_per_frame(cfg: vpt.VPTConfig, chunk: int) -> dict[str, float]:
    """Multiply-adds x 2 of one frame (convs, dense layers, attention at a chunk of ``chunk`` frames)."""
    h, w, c = cfg.img_shape
    conv = 0.0
    for co in cfg.chans:
        conv += 2 * 9 * c * co * h * w  # firstconv at the stack's input resolution
        h, w = (h + 1) // 2, (w + 1) // 2
        conv += 2 * 2 * 2 * 9 * co * co * h * w  # 2 blocks x 2 convs after pooling
        c = co
    d = cfg.hidsize
    dense = 2 * (c * h * w * 256 + 256 * d + d * d)  # cnn.dense, img_process.linear, lastlayer
    keys = cfg.maxlen + chunk
    per_block = 2 * (4 * d * d + d * vpt.N_BASIS * cfg.attention_heads)  # q, k, v, proj, r_layer
    per_block += 2 * 2 * d * keys  # q k^T and a v over maxlen + chunk keys
    per_block += 2 * 2 * d * d * cfg.pointwise_ratio if cfg.use_pointwise_layer else 0
    return {"cnn": conv, "dense": dense, "transformer": per_block * cfg.n_recurrence_layers}


def openai_lib(repo: str | None, tmp: str) -> str | None:
    """A folder holding OpenAI's ``lib/`` (a checkout as is; a bare git mirror: ``HEAD:lib`` extracted to ``tmp``)."""
    if not repo:
        return None
    repo = os.path.abspath(repo)
    if os.path.isfile(os.path.join(repo, "lib", "policy.py")):
        return repo
    archive = subprocess.run(["git", "--git-dir", repo, "archive", "HEAD", "lib"], capture_output=True, check=False)
    if archive.returncode != 0:
        raise SystemExit(f"{repo}: neither a checkout with lib/policy.py nor a git repository with lib/ "
                         f"({archive.stderr.decode(errors='replace').strip()})")
    subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
    return tmp


def _agent_only_standins() -> None:
    """``lib/policy.py`` imports, at module level, what only ``MinecraftAgentPolicy`` (the action space and
    heads) uses: ``gym3.types``, ``lib.action_head`` and ``lib.action_mapping`` (-> ``lib.actions`` -> attrs,
    minerl). The network (``MinecraftPolicy``) needs none of them; empty stand-ins are registered for those
    names that are not importable, so the module imports without gym3 / attrs / minerl."""
    names = {"gym3.types": ("DictType", "Discrete", "Real", "TensorType", "ValType"),
             "lib.action_head": ("make_action_head",), "lib.action_mapping": ("CameraHierarchicalMapping",)}
    for module, attrs in names.items():
        try:
            __import__(module)
            continue
        except ImportError:
            pass
        stub = types.ModuleType(module)
        for name in attrs:
            setattr(stub, name, type(name, (), {}))
        sys.modules[module] = stub
        parent = module.split(".")[0]
        if parent == "gym3" and parent not in sys.modules:
            sys.modules[parent] = types.ModuleType(parent)


class OpenAINet:
    """OpenAI's ``MinecraftPolicy`` with the weights of a written ``.weights`` file (``net.`` keys, strict)."""

    def __init__(self, lib_root: str, kwargs: dict, weights_path):
        sys.path.insert(0, lib_root)
        _agent_only_standins()
        from lib.policy import MinecraftPolicy

        self.net = MinecraftPolicy(**kwargs).eval()
        sd = torch.load(weights_path, map_location="cpu", weights_only=True)
        self.net.load_state_dict({k[len("net."):]: v for k, v in sd.items() if k.startswith("net.")}, strict=True)

    def encode(self, frames_thwc: np.ndarray, chunk: int) -> np.ndarray:
        state = self.net.initial_state(1)
        outs = []
        with torch.inference_mode():
            for s in range(0, len(frames_thwc), chunk):
                x = torch.from_numpy(frames_thwc[None, s : s + chunk])
                (latent, _), state = self.net({"img": x}, state, {"first": torch.zeros(x.shape[:2], dtype=torch.bool)})
                outs.append(latent[0].float().numpy())
        return np.concatenate(outs)

    def images(self, frames_thwc: np.ndarray, batch: int, autocast: bool) -> np.ndarray:
        outs = []
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            for s in range(0, len(frames_thwc), batch):
                x = torch.from_numpy(frames_thwc[None, s : s + batch])
                outs.append(self.net.img_process(self.net.img_preprocess(x))[0].float().numpy())
        return np.concatenate(outs)


class ReferenceNet:
    """``tests/reference/vpt_torch.py`` (used when OpenAI's code is not at hand)."""

    def __init__(self, model_path, weights_path):
        self.policy = R.load_policy(model_path, weights_path)
        self.net = self.policy.net

    def encode(self, frames_thwc: np.ndarray, chunk: int) -> np.ndarray:
        state = self.policy.initial_state(1)
        outs = []
        with torch.inference_mode():
            for s in range(0, len(frames_thwc), chunk):
                x = torch.from_numpy(frames_thwc[None, s : s + chunk])
                latent, state = self.net(x, torch.zeros(x.shape[:2], dtype=torch.bool), state)
                outs.append(latent[0].float().numpy())
        return np.concatenate(outs)

    def images(self, frames_thwc, batch, autocast):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vpt-repo", default=os.environ.get("VPT_REPO"),
                    help="OpenAI Video-Pre-Training checkout or bare git mirror (default: $VPT_REPO)")
    ap.add_argument("--frames", type=int, default=256, help="frames per round, whole network")
    ap.add_argument("--cnn-frames", type=int, default=128, help="frames per round, image encoder alone")
    ap.add_argument("--chunk", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"cores {os.cpu_count()}, torch threads {args.threads}, jax {jax.__version__} ({jax.default_backend()}), "
          f"torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()})")
    print(f"load average before: {load()}")

    with tempfile.TemporaryDirectory() as d:
        mp, wp = R.write_released_files(d, "vpt-1x-random", R.KWARGS_1X, R.PI_HEAD_1X, seed=0)
        cfg_json, params, _ = vpt.convert_checkpoint(mp, wp)
        lib_root = openai_lib(args.vpt_repo, d)
        if lib_root:
            peer, peer_name = OpenAINet(lib_root, R.KWARGS_1X, wp), "openai"
            print(f"peer: OpenAI's lib/ from {args.vpt_repo}")
        else:
            peer, peer_name = ReferenceNet(mp, wp), "reference"
            print("peer: tests/reference/vpt_torch.py -- OpenAI's lib/ not given (--vpt-repo or VPT_REPO); this "
                  "peer is slower than OpenAI's code, so the ratios flatter jax")
    cfg = vpt.VPTConfig.from_json(cfg_json)
    bbs = {p: vpt.VPTBackbone(cfg, params, chunk=args.chunk, precision=p) for p in ("fp32", "bf16")}
    print(f"VPT-1x: {bbs['fp32'].num_params:,} parameters, {args.frames} frames in chunks of {args.chunk}, "
          f"{args.rounds} interleaved rounds (best round reported)")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (args.frames, *cfg.img_shape), dtype=np.uint8)
    cnn_frames = frames[: args.cnn_frames]

    enc_jit = jax.jit(vpt.encode_images, static_argnums=(1,), compiler_options=vpt._cpu_compiler_options())
    for p, bb in bbs.items():
        t = time.perf_counter()
        bb.encode(frames[: args.chunk])
        enc_jit(bb.params, cfg, jnp.asarray(cnn_frames)).block_until_ready()
        print(f"jax {p}: compile + first chunk {time.perf_counter() - t:.1f} s")
    peer.encode(frames[:8], args.chunk)
    peak = DotPeak()

    fl = flops_per_frame(cfg, args.chunk)
    total, cnn = sum(fl.values()), fl["cnn"] + 2 * (cfg.chans[-1] * (cfg.img_shape[0] // 8) ** 2 * 256 + 256 * cfg.hidsize)
    out = {}
    whole = {
        "jax fp32": lambda: out.__setitem__("jax fp32", bbs["fp32"].encode(frames)),
        "jax bf16": lambda: out.__setitem__("jax bf16", bbs["bf16"].encode(frames)),
        f"{peer_name} fp32": lambda: out.__setitem__("peer", peer.encode(frames, args.chunk)),
    }
    t_whole = interleave(whole, args.rounds, peak)
    x_cnn = jnp.asarray(cnn_frames)
    images = {
        "jax fp32 CNN": lambda: enc_jit(bbs["fp32"].params, cfg, x_cnn).block_until_ready(),
        "jax bf16 CNN": lambda: enc_jit(bbs["bf16"].params, cfg, x_cnn).block_until_ready(),
    }
    if peer_name == "openai":
        images["openai fp32 CNN"] = lambda: peer.images(cnn_frames, args.chunk, False)
        images["openai autocast CNN"] = lambda: peer.images(cnn_frames, args.chunk, True)
    t_img = interleave(images, args.rounds, peak)

    err = float(np.abs(out["jax fp32"] - out["peer"]).max() / np.abs(out["peer"]).max())
    cos = np.sum(out["jax fp32"] * out["jax bf16"], -1) / (
        np.linalg.norm(out["jax fp32"], axis=-1) * np.linalg.norm(out["jax bf16"], axis=-1))
    fps = {k: args.frames / min(v) for k, v in t_whole.items()}
    print(f"\nwhole network ({total / 1e9:.2f} GFLOP/frame: cnn {fl['cnn'] / 1e9:.2f}, dense {fl['dense'] / 1e9:.3f}, "
          f"transformer {fl['transformer'] / 1e9:.3f}); latent rel. error jax fp32 vs peer {err:.1e}, "
          f"cosine jax bf16 vs fp32 min {cos.min():.5f}")
    report([(k, "bf16" if "bf16" in k else "fp32", v) for k, v in fps.items()], total, peak)
    ref = fps[f"{peer_name} fp32"]
    for k in ("jax fp32", "jax bf16"):
        print(f"  {k} / {peer_name} fp32: {fps[k] / ref:.2f}x   (rounds: {', '.join(f'{args.frames / t:.1f}' for t in t_whole[k])})")
    fps_img = {k: args.cnn_frames / min(v) for k, v in t_img.items()}
    print(f"\nimage encoder alone ({cnn / 1e9:.2f} GFLOP/frame), {args.cnn_frames} frames")
    report([(k, "bf16" if ("bf16" in k or "autocast" in k) else "fp32", v) for k, v in fps_img.items()], cnn, peak)
    if "openai fp32 CNN" in fps_img:
        print(f"  jax fp32 CNN / openai fp32 CNN: {fps_img['jax fp32 CNN'] / fps_img['openai fp32 CNN']:.2f}x;  "
              f"jax bf16 CNN / openai autocast CNN: {fps_img['jax bf16 CNN'] / fps_img['openai autocast CNN']:.2f}x")
    print(f"\nload average after: {load()}")


if __name__ == "__main__":
    main()
