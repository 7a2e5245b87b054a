"""A PyTorch VPT policy written from a reading of OpenAI's ``Video-Pre-Training/lib`` (not a copy of it).

Its ``state_dict()`` has exactly the released key names and shapes for given ``MinecraftPolicy`` kwargs, and
its forward pass keeps the original's chunked recurrent semantics: a per-block state ``(state_mask, (K, V))``
with a ``maxlen = memory_size - timesteps`` key/value cache, the clipped-causal band mask, ``first`` honoured
only on each chunk's first frame (``masked_attention.get_mask`` looks at ``first_bt[:, 0]`` alone), the
relative bias built the way ``util.bandify`` builds it (reverse, left-pad, banded repeat), muP logits.

``write_released_files`` writes a ``.model`` pickle and a ``.weights`` state dict as OpenAI ships them, with
random, non-trivial weights (norm scales and the value normaliser randomised too).
"""

from __future__ import annotations

import copy
import math
import os
import pickle
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

KWARGS_1X = dict(
    attention_heads=16,
    attention_mask_style="clipped_causal",
    attention_memory_size=256,
    diff_mlp_embedding=False,
    hidsize=1024,
    img_shape=[128, 128, 3],
    impala_chans=[16, 32, 32],
    impala_kwargs={"post_pool_groups": 1},
    impala_width=4,
    init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1},
    n_recurrence_layers=4,
    only_img_input=True,
    pointwise_ratio=4,
    pointwise_use_activation=False,
    recurrence_is_residual=True,
    recurrence_type="transformer",
    timesteps=128,
    use_pointwise_layer=True,
    use_pre_lstm_ln=False,
)
PI_HEAD_1X = {"temperature": 2.0}

N_BUTTONS, N_CAMERA, N_BASIS = 8641, 121, 10


def _fan_in_(weight: torch.Tensor, scale: float) -> None:
    with torch.no_grad():
        weight *= scale / weight.norm(dim=tuple(range(1, weight.ndim)), p=2, keepdim=True)


class FanInLayer(nn.Module):
    """util.FanInInitReLULayer: [norm] -> conv3x3/linear (bias only without norm) -> [ReLU]."""

    def __init__(self, c_in, c_out, kind="conv", norm=None, groups=None, init_scale=1.0, activation=True):
        super().__init__()
        self.norm = {"group": lambda: nn.GroupNorm(groups, c_in), "layer": lambda: nn.LayerNorm(c_in), None: lambda: None}[norm]()
        if kind == "conv":
            self.layer = nn.Conv2d(c_in, c_out, 3, padding=1, bias=self.norm is None)
        else:
            self.layer = nn.Linear(c_in, c_out, bias=self.norm is None)
        _fan_in_(self.layer.weight, init_scale)
        if self.layer.bias is not None:
            with torch.no_grad():
                self.layer.bias.zero_()
        self.activation = activation

    def forward(self, x):
        if self.norm is not None:
            x = self.norm(x)
        x = self.layer(x)
        return F.relu(x) if self.activation else x


class BasicBlock(nn.Module):
    def __init__(self, c, norm, groups, scale):
        super().__init__()
        s = math.sqrt(scale)
        self.conv0 = FanInLayer(c, c, "conv", norm, groups, s)
        self.conv1 = FanInLayer(c, c, "conv", norm, groups, s)

    def forward(self, x):
        return x + self.conv1(self.conv0(x))


class DownStack(nn.Module):
    def __init__(self, c_in, c_out, first_norm, norm, groups, post_pool_groups, scale, nblock=2):
        super().__init__()
        self.firstconv = FanInLayer(c_in, c_out, "conv", norm if first_norm else None, groups)
        self.n = nn.GroupNorm(post_pool_groups, c_out) if post_pool_groups is not None else None
        self.blocks = nn.ModuleList([BasicBlock(c_out, norm, groups, scale / math.sqrt(nblock)) for _ in range(nblock)])

    def forward(self, x_nchw):
        x = F.max_pool2d(self.firstconv(x_nchw), kernel_size=3, stride=2, padding=1)
        if self.n is not None:
            x = self.n(x)
        for b in self.blocks:
            x = b(x)
        return x


class ImpalaCNN(nn.Module):
    def __init__(self, img_shape, chans, norm, groups, dense_norm, post_pool_groups, first_conv_norm, outsize=256):
        super().__init__()
        h, w, c = img_shape
        self.stacks = nn.ModuleList()
        for i, co in enumerate(chans):
            self.stacks.append(DownStack(c, co, first_conv_norm if i == 0 else True, norm, groups, post_pool_groups, math.sqrt(len(chans))))
            c, h, w = co, (h + 1) // 2, (w + 1) // 2
        self.dense = FanInLayer(c * h * w, outsize, "linear", dense_norm, init_scale=1.4)

    def forward(self, x_bthwc):
        b, t = x_bthwc.shape[:2]
        x = x_bthwc.reshape(b * t, *x_bthwc.shape[2:]).permute(0, 3, 1, 2)
        for s in self.stacks:
            x = s(x)
        return self.dense(x.reshape(b, t, -1))  # flattens C, H, W


class ImgProcess(nn.Module):
    def __init__(self, cnn, outsize, hidsize, dense_norm):
        super().__init__()
        self.cnn = cnn
        self.linear = FanInLayer(outsize, hidsize, "linear", dense_norm)

    def forward(self, x):
        return self.linear(self.cnn(x))


class ImgPreprocess(nn.Module):
    def __init__(self, img_shape, statistics, scale):
        super().__init__()
        self.stats = statistics
        if statistics:
            self.img_mean = nn.Parameter(torch.zeros(tuple(img_shape)), requires_grad=False)
            self.img_std = nn.Parameter(torch.ones(tuple(img_shape)), requires_grad=False)
        self.scale = 255.0 if scale else 1.0

    def forward(self, img):
        x = img.to(torch.float32)
        return (x - self.img_mean) / self.img_std if self.stats else x / self.scale


def band_mask(t, T, maxlen):
    """Clipped causal: query i (at column T - t + i) sees columns i+1 .. T-t+i when maxlen < T."""
    m = torch.ones(t, T, dtype=torch.bool).tril(T - t)
    if maxlen < T:
        m = m.triu(T - t - maxlen + 1)
    return m


def bandify(b_nd, t, T):
    """Relative bias basis D[n, i, j] = b_nd[n, (T - t + i) - j] inside the band, 0 outside."""
    n, size = b_nd.shape
    rev = b_nd.flip(1)
    b_nT = rev[:, -T:] if size >= T else torch.cat([rev.new_zeros(n, T - size), rev], dim=1)
    padded = torch.cat([b_nT, b_nT.new_zeros(n, t - 1)], dim=1)
    return padded.unfold(1, T, 1).flip(1)  # [n, t, T]


class OrcBlock(nn.Module):
    """xf.SelfAttentionLayer with relative attention, norm none, muP logits; output x + proj(attn(x))."""

    def __init__(self, d, heads, maxlen, scale):
        super().__init__()
        s = math.sqrt(scale)
        self.heads, self.maxlen = heads, maxlen
        self.q_layer = nn.Linear(d, d)
        self.k_layer = nn.Linear(d, d, bias=False)
        self.v_layer = nn.Linear(d, d, bias=False)
        self.proj_layer = nn.Linear(d, d)
        self.r_layer = nn.Linear(d, N_BASIS * heads)
        for lin, sc in ((self.q_layer, 0.1), (self.k_layer, 0.2), (self.v_layer, s), (self.proj_layer, s), (self.r_layer, 0.1)):
            _fan_in_(lin.weight, sc)
            if lin.bias is not None:
                with torch.no_grad():
                    lin.bias.zero_()
        self.b_nd = nn.Parameter(torch.randn(N_BASIS, maxlen) * 0.2)

    def _heads(self, x_bte):
        b, t, e = x_bte.shape
        return x_bte.reshape(b, t, self.heads, e // self.heads).permute(0, 2, 1, 3).reshape(b * self.heads, t, e // self.heads)

    def forward(self, x_bte, mask_BtT, kv):
        q, k, v = self.q_layer(x_bte), self.k_layer(x_bte), self.v_layer(x_bte)
        prev_k, prev_v = kv
        full_k = torch.cat([prev_k[:, max(prev_k.shape[1] - self.maxlen, 0):], k], dim=1)
        full_v = torch.cat([prev_v[:, max(prev_v.shape[1] - self.maxlen, 0):], v], dim=1)
        keep = max(full_k.shape[1] - self.maxlen, 0)
        new_kv = (full_k[:, keep:], full_v[:, keep:])
        Q, K, V = self._heads(q), self._heads(full_k), self._heads(full_v)
        b, t, _ = x_bte.shape
        T = K.shape[1]
        R = self._heads(self.r_layer(x_bte))  # [b*h, t, n]
        extra = torch.einsum("Btn,ntT->BtT", R, bandify(self.b_nd, t, T))
        bias = (~mask_BtT).float() * -1e9 + extra
        logits = torch.baddbmm(bias, Q, K.transpose(-1, -2), alpha=1.0 / Q.shape[-1])
        A = torch.softmax(logits, dim=2) @ V
        e = A.shape[-1] * self.heads
        A = A.reshape(b, self.heads, t, -1).permute(0, 2, 1, 3).reshape(b, t, e)
        return x_bte + self.proj_layer(A), new_kv


class MaskedAttention(nn.Module):
    def __init__(self, d, heads, memory_size, timesteps, scale):
        super().__init__()
        self.maxlen, self.heads = memory_size - timesteps, heads
        self.orc_block = OrcBlock(d, heads, self.maxlen, scale)

    def initial_state(self, batch, d):
        z = torch.zeros(batch, self.maxlen, d)
        return (None, (z, z.clone()))

    def forward(self, x_bte, first_bt, state):
        state_mask, kv = state
        b, t = first_bt.shape
        T, m = t + self.maxlen, self.maxlen
        if state_mask is None:
            state_mask = torch.zeros(b, 1, m, dtype=torch.bool)
        not_first = ~first_bt[:, 0].reshape(b, 1, 1)  # only the chunk's first flag counts
        mask = band_mask(t, T, m)[None].repeat(b, 1, 1)
        mask[:, :, :-t] &= not_first
        mask[:, :, :-t] &= state_mask
        new_state_mask = torch.cat([state_mask[:, :, t:] & not_first, torch.ones(b, 1, min(t, m), dtype=torch.bool)], dim=-1)
        mask_BtT = mask[:, None].repeat_interleave(self.heads, dim=1).reshape(b * self.heads, t, T)
        out, kv = self.orc_block(x_bte, mask_BtT, kv)
        return out, (new_state_mask, kv)


class RecurrentBlock(nn.Module):
    def __init__(self, d, heads, memory_size, timesteps, init_scale, pointwise, ratio, pointwise_act, residual):
        super().__init__()
        s = init_scale * (2**-0.5 if (pointwise and residual) else 1.0)
        self.pointwise, self.residual = pointwise, residual
        if pointwise:
            self.mlp0 = FanInLayer(d, d * ratio, "linear", "layer")
            self.mlp1 = FanInLayer(d * ratio, d, "linear", None, init_scale=s, activation=pointwise_act)
        self.pre_r_ln = nn.LayerNorm(d)
        self.r = MaskedAttention(d, heads, memory_size, timesteps, s)

    def forward(self, x, first, state):
        x, state = self.r(self.pre_r_ln(x), first, state)  # residual around the normalised input
        if self.pointwise:
            y = self.mlp1(self.mlp0(x))
            x = x + y if self.residual else y
        return x, state


class RecurrentBlocks(nn.Module):
    def __init__(self, n_block, residual, **kw):
        super().__init__()
        scale = n_block**-0.5 if residual else 1.0
        self.blocks = nn.ModuleList([RecurrentBlock(init_scale=scale, residual=residual, **kw) for _ in range(n_block)])


class Net(nn.Module):
    """MinecraftPolicy (transformer recurrence only)."""

    def __init__(self, kw: dict):
        super().__init__()
        assert kw["recurrence_type"] == "transformer" and kw.get("attention_mask_style", "clipped_causal") == "clipped_causal"
        norm_kw = dict(kw.get("init_norm_kwargs") or {})
        assert not norm_kw.get("batch_norm", False)
        groups = norm_kw.get("group_norm_groups")
        dense_norm = "layer" if (groups is not None or norm_kw.get("layer_norm", False)) else None
        chans = [int(kw.get("impala_width", 1) * c) for c in kw.get("impala_chans", (16, 32, 32))]
        hid = kw.get("hidsize", 512)
        self.hidsize = hid
        img_shape = kw["img_shape"]
        self.img_preprocess = ImgPreprocess(img_shape, kw.get("img_statistics") is not None, kw.get("scale_input_img", True))
        cnn = ImpalaCNN(
            img_shape, chans, "group" if groups is not None else None, groups, dense_norm,
            (kw.get("impala_kwargs") or {}).get("post_pool_groups"), kw.get("first_conv_norm", False),
        )
        self.img_process = ImgProcess(cnn, 256, hid, dense_norm)
        self.pre_lstm_ln = nn.LayerNorm(hid) if kw.get("use_pre_lstm_ln", True) else None
        self.recurrent_layer = RecurrentBlocks(
            kw.get("n_recurrence_layers", 1), kw.get("recurrence_is_residual", True),
            d=hid, heads=kw.get("attention_heads", 8), memory_size=kw.get("attention_memory_size", 2048),
            timesteps=kw["timesteps"], pointwise=kw.get("use_pointwise_layer", True), ratio=kw.get("pointwise_ratio", 4),
            pointwise_act=kw.get("pointwise_use_activation", False),
        )
        self.lastlayer = FanInLayer(hid, hid, "linear", dense_norm)
        self.final_ln = nn.LayerNorm(hid)

    def initial_state(self, batch):
        return [b.r.initial_state(batch, self.hidsize) for b in self.recurrent_layer.blocks]

    def cnn_features(self, frames_bthwc):
        """img_preprocess + img_process: [B, T, H, W, C] -> [B, T, hidsize]."""
        return self.img_process(self.img_preprocess(frames_bthwc))

    def forward(self, frames_bthwc, first_bt, state):
        x = self.cnn_features(frames_bthwc)
        if self.pre_lstm_ln is not None:
            x = self.pre_lstm_ln(x)
        new_state = []
        for block, s in zip(self.recurrent_layer.blocks, state):
            x, s = block(x, first_bt, s)
            new_state.append(s)
        x = self.final_ln(self.lastlayer(F.relu(x)))
        return x, new_state


class CategoricalHead(nn.Module):
    def __init__(self, d, n, temperature):
        super().__init__()
        self.linear_layer = nn.Linear(d, n)
        self.n, self.temperature = n, temperature

    def forward(self, x):
        logits = self.linear_layer(x).reshape(*x.shape[:-1], 1, self.n) / self.temperature
        return F.log_softmax(logits, dim=-1)  # [B, T, 1, n] as the original


class Normalizer(nn.Module):
    def __init__(self):
        super().__init__()
        self.running_mean = nn.Parameter(torch.zeros(1), requires_grad=False)
        self.running_mean_sq = nn.Parameter(torch.zeros(1), requires_grad=False)
        self.debiasing_term = nn.Parameter(torch.tensor(0.0), requires_grad=False)

    def denormalize(self, x):
        mean = self.running_mean / self.debiasing_term.clamp(min=1e-5)
        mean_sq = self.running_mean_sq / self.debiasing_term.clamp(min=1e-5)
        var = (mean_sq - mean**2).clamp(min=1e-2)
        return x * torch.sqrt(var) + mean


class ValueHead(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.linear = nn.Linear(d, 1)
        self.normalizer = Normalizer()


class Policy(nn.Module):
    """MinecraftAgentPolicy: net, value_head, pi_head {camera, buttons}."""

    def __init__(self, net_kwargs: dict, pi_head_opts: dict | None = None):
        super().__init__()
        self.net = Net(net_kwargs)
        self.value_head = ValueHead(self.net.hidsize)
        t = float((pi_head_opts or {}).get("temperature", 1.0))
        self.pi_head = nn.ModuleDict(
            {"camera": CategoricalHead(self.net.hidsize, N_CAMERA, t), "buttons": CategoricalHead(self.net.hidsize, N_BUTTONS, t)}
        )

    def initial_state(self, batch):
        return self.net.initial_state(batch)

    @torch.no_grad()
    def forward(self, frames_bthwc, first_bt, state):
        """uint8 [B, T, H, W, C], bool [B, T], state -> (latent [B, T, D], log-probs {name: [B, T, 1, n]}, value [B, T], state)."""
        latent, state = self.net(torch.as_tensor(frames_bthwc), torch.as_tensor(first_bt), state)
        pi = {k: h(latent) for k, h in self.pi_head.items()}
        v = self.value_head.normalizer.denormalize(self.value_head.linear(latent))[..., 0]
        return latent, pi, v, state


# --------------------------------------------------------------------------------------- test files


@torch.no_grad()
def randomize_(policy: Policy, seed: int) -> Policy:
    """Make every tensor non-trivial: norm scales/shifts, all biases, the value normaliser's statistics."""
    g = torch.Generator().manual_seed(seed + 1)

    def rnd(*shape):
        return torch.randn(*shape, generator=g)

    for mod in policy.modules():
        if isinstance(mod, (nn.LayerNorm, nn.GroupNorm)):
            mod.weight.copy_(1.0 + 0.3 * rnd(*mod.weight.shape))
            mod.bias.copy_(0.2 * rnd(*mod.bias.shape))
        elif isinstance(mod, (nn.Linear, nn.Conv2d)) and mod.bias is not None:
            mod.bias.copy_(0.1 * rnd(*mod.bias.shape))
    pre = policy.net.img_preprocess
    if pre.stats:
        pre.img_mean.copy_(120 + 20 * rnd(*pre.img_mean.shape))
        pre.img_std.copy_(50 + 10 * torch.rand(*pre.img_std.shape, generator=g))
    nz = policy.value_head.normalizer
    nz.running_mean.copy_(rnd(1))
    nz.running_mean_sq.copy_(nz.running_mean**2 + 0.5 + torch.rand(1, generator=g))
    nz.debiasing_term.fill_(0.3 + 0.6 * float(torch.rand(1, generator=g)))
    return policy


def build_policy(net_kwargs: dict, pi_head_opts: dict | None, seed: int) -> Policy:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = Policy(copy.deepcopy(net_kwargs), pi_head_opts)
    return randomize_(policy, seed).eval()


def write_released_files(dirpath, name: str, net_kwargs: dict, pi_head_opts: dict | None, seed: int,
                         build=None) -> tuple[Path, Path]:
    """Write ``NAME.model`` (plain pickle of the kwargs) and ``NAME.weights`` (``torch.save(state_dict())``) of
    the policy ``build(net_kwargs, pi_head_opts, seed)`` makes (default :func:`build_policy`)."""
    build = build or build_policy
    dirpath = Path(dirpath)
    dirpath.mkdir(parents=True, exist_ok=True)
    model_path, weights_path = dirpath / f"{name}.model", dirpath / f"{name}.weights"
    model = {"model": {"args": {"net": {"args": copy.deepcopy(net_kwargs)}, "pi_head_opts": dict(pi_head_opts or {})}}}
    with open(model_path, "wb") as f:
        pickle.dump(model, f)
    torch.save(build(net_kwargs, pi_head_opts, seed).state_dict(), weights_path)
    return model_path, weights_path


def load_policy(model_path, weights_path, policy_class=None):
    """The reference policy (``policy_class``, default :class:`Policy`) from a written pair (strict: every key
    must match)."""
    with open(model_path, "rb") as f:
        args = pickle.load(f)["model"]["args"]
    policy = (policy_class or Policy)(args["net"]["args"], args.get("pi_head_opts"))
    policy.load_state_dict(torch.load(weights_path, weights_only=True), strict=True)
    return policy.eval()


def resize_image(img: np.ndarray, target_resolution: tuple[int, int]) -> np.ndarray:
    """OpenAI's ``agent.py`` ``resize_image``: the one resize its agent applies to a MineRL frame before the
    policy (``cv2.resize`` with ``INTER_LINEAR``; ``target_resolution`` is OpenCV's ``(width, height)``)."""
    import cv2

    return cv2.resize(img, target_resolution, interpolation=cv2.INTER_LINEAR)


def run_frames(policy: Policy, frames_bthwc: np.ndarray, first_bt: np.ndarray, chunk: int | None = None, state=None):
    """Run in chunks of ``chunk`` frames (None: all at once); returns numpy latent, buttons, camera, value, state."""
    b, t = first_bt.shape
    state = policy.initial_state(b) if state is None else state
    chunk = chunk or t
    outs = []
    for s in range(0, t, chunk):
        lat, pi, v, state = policy(torch.from_numpy(np.ascontiguousarray(frames_bthwc[:, s : s + chunk])),
                                   torch.from_numpy(np.ascontiguousarray(first_bt[:, s : s + chunk])), state)
        outs.append((lat.numpy(), pi["buttons"][:, :, 0].numpy(), pi["camera"][:, :, 0].numpy(), v.numpy()))
    cat = [np.concatenate([o[i] for o in outs], axis=1) for i in range(4)]
    return (*cat, state)


# ------------------------------------------------------------------------------------ OpenAI's own code


def openai_lib_policy(repo: str, tmp: str):
    """OpenAI's ``lib.policy`` module, from a checkout or a bare git dir of Video-Pre-Training (its ``lib/``
    extracted into ``tmp``). ``lib/policy.py`` imports gym3 / attrs / minerl for the agent's action space only;
    stand-ins are registered for the names that are not importable."""
    repo = os.path.abspath(repo)
    root = repo if os.path.isfile(os.path.join(repo, "lib", "policy.py")) else tmp
    if root == tmp:
        archive = subprocess.run(["git", "--git-dir", repo, "archive", "HEAD", "lib"], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
    sys.path.insert(0, root)
    for m in [m for m in sys.modules if m == "lib" or m.startswith("lib.")]:
        del sys.modules[m]  # another checkout's lib/ (or an earlier stand-in)
    import lib  # noqa: F401  the real package, so that only missing submodules get stand-ins

    for module, attrs in {"gym3.types": ("DictType", "Discrete", "Real", "TensorType", "ValType"),
                          "lib.action_head": ("make_action_head",),
                          "lib.action_mapping": ("CameraHierarchicalMapping",)}.items():
        try:
            __import__(module)
        except ImportError:
            stub = types.ModuleType(module)
            for a in attrs:
                setattr(stub, a, type(a, (), {}))
            sys.modules[module] = stub
            if module.startswith("gym3"):
                sys.modules.setdefault("gym3", types.ModuleType("gym3"))
    import lib.policy

    return lib.policy
