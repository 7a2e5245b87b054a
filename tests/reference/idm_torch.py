"""A PyTorch VPT inverse dynamics model written from a reading of OpenAI's ``Video-Pre-Training`` (not a copy).

``InverseActionPolicy`` as ``inverse_dynamics_model.IDMAgent`` builds it: ``InverseActionNet`` (``lib/policy.py``:
``ImgPreprocessing``, ``_conv3d_forward`` -- a fan-in ``nn.Conv3d`` over each batch element's (C, T, H, W) --, the
ImpalaCNN with ``first_conv_norm`` on, the residual blocks whose ``MaskedAttention`` has ``mask="none"`` and a
key/value state of ``memory_size - timesteps`` frames kept by ``xf.SelfAttentionLayer.update_state``, ReLU, the
discarded ``lastlayer`` and ``final_ln``) and the ``DictActionHead`` of the IDM's action space. Its pieces (fan-in
layers, ImpalaCNN, the relative-attention block with ``bandify``) are those of :mod:`tests.reference.vpt_torch`.

``predict`` returns what ``IDMAgent.predict_actions`` returns (argmax, ``IDMActionMapping`` identity,
``ActionTransformer.policy2env`` with the IDM's mu-law settings). ``write_released_files`` writes a ``.model``
pickle and a ``torch.save``d ``.weights`` state dict with the released key names and shapes.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tests.reference import vpt_torch as V

KWARGS_4X = dict(
    attention_heads=32, attention_mask_style="none", attention_memory_size=128,
    conv3d_params={"inchan": 3, "outchan": 128, "kernel_size": [5, 1, 1], "padding": [2, 0, 0]},
    hidsize=4096, img_shape=[128, 128, 128], impala_chans=[16, 32, 32], impala_kwargs={"post_pool_groups": 1},
    impala_width=16, init_norm_kwargs={"batch_norm": False, "group_norm_groups": 1}, n_recurrence_layers=2,
    only_img_input=True, pointwise_ratio=4, pointwise_use_activation=False, recurrence_is_residual=True,
    recurrence_type="transformer", timesteps=128, use_pointwise_layer=True, use_pre_lstm_ln=False,
)
PI_HEAD_4X = {"temperature": 4}
N_BUTTONS, N_CAMERA_BINS = 20, 11
BUTTONS = ["attack", "back", "forward", "jump", "left", "right", "sneak", "sprint", "use", "drop", "inventory"] + [
    f"hotbar.{i}" for i in range(1, 10)]


class Conv3dLayer(nn.Module):
    """FanInInitReLULayer(layer_type="conv3d") without a norm: conv (bias) then ReLU."""

    def __init__(self, inchan, outchan, kernel_size, padding, init_scale=1.0):
        super().__init__()
        self.layer = nn.Conv3d(inchan, outchan, kernel_size=tuple(kernel_size), padding=tuple(padding), bias=True)
        V._fan_in_(self.layer.weight, init_scale)
        with torch.no_grad():
            self.layer.bias.zero_()

    def forward(self, x):
        return F.relu(self.layer(x))


class NoMaskAttention(nn.Module):
    """MaskedAttention(mask="none"): no mask at all; the state is (None, (K, V)) of maxlen frames."""

    def __init__(self, d, heads, memory_size, timesteps, scale):
        super().__init__()
        self.maxlen = memory_size - timesteps
        self.orc_block = V.OrcBlock(d, heads, self.maxlen, scale)

    def initial_state(self, batch, d):
        z = torch.zeros(batch, self.maxlen, d)
        return (None, (z, z.clone()))

    def forward(self, x_bte, first_bt, state):
        _, kv = state
        b, t = first_bt.shape
        T = t + min(kv[0].shape[1], self.maxlen)
        everything = torch.ones(b * self.orc_block.heads, t, T, dtype=torch.bool)
        out, kv = self.orc_block(x_bte, everything, kv)
        return out, (None, kv)


class Net(V.Net):
    """InverseActionNet: VPT's MinecraftPolicy with the 3-D conv in front and its own forward."""

    def __init__(self, kw: dict):
        kw = copy.deepcopy(kw)
        conv = kw.pop("conv3d_params")
        style = kw.pop("attention_mask_style", "clipped_causal")
        assert style == "none"
        super().__init__(dict(kw, first_conv_norm=True))
        for blk in self.recurrent_layer.blocks:
            old = blk.r
            blk.r = NoMaskAttention(self.hidsize, kw.get("attention_heads", 8), kw.get("attention_memory_size", 2048),
                                    kw["timesteps"], 1.0)
            blk.r.orc_block.load_state_dict(old.orc_block.state_dict())  # keep the block's own init scales
        self.conv3d_layer = Conv3dLayer(conv["inchan"], conv["outchan"], conv["kernel_size"], conv["padding"],
                                        conv.get("init_scale", 1.0))

    def forward(self, frames_bthwc, first_bt, state):
        x = self.img_preprocess(frames_bthwc)
        x = torch.cat([self.conv3d_layer(xb.permute(3, 0, 1, 2)[None]) for xb in x])  # per batch element, b c t h w
        x = x.permute(0, 2, 3, 4, 1)  # -> b t h w c
        x = self.img_process(x)
        new_state = []
        for block, s in zip(self.recurrent_layer.blocks, state):
            x, s = block(x, first_bt, s)
            new_state.append(s)
        x = F.relu(x)
        _discarded = self.lastlayer(x)  # computed and dropped, as InverseActionNet.forward does
        return self.final_ln(x), new_state


class Head(nn.Module):
    def __init__(self, d, shape, n, temperature):
        super().__init__()
        self.shape, self.n, self.temperature = tuple(shape), n, temperature
        self.linear_layer = nn.Linear(d, int(np.prod(self.shape)) * n)

    def forward(self, x):
        logits = self.linear_layer(x).reshape(*x.shape[:-1], *self.shape, self.n) / self.temperature
        return F.log_softmax(logits.float(), dim=-1)


class Policy(nn.Module):
    """InverseActionPolicy: net and pi_head {buttons [20 x 2], camera [2 x 11]}."""

    def __init__(self, net_kwargs: dict, pi_head_opts: dict | None = None):
        super().__init__()
        self.net = Net(net_kwargs)
        t = float((pi_head_opts or {}).get("temperature", 1.0))
        d = self.net.hidsize
        self.pi_head = nn.ModuleDict({"buttons": Head(d, (N_BUTTONS,), 2, t), "camera": Head(d, (2,), N_CAMERA_BINS, t)})

    def initial_state(self, batch):
        return self.net.initial_state(batch)

    @torch.no_grad()
    def forward(self, frames_bthwc, state):
        first = torch.zeros(frames_bthwc.shape[:2], dtype=torch.bool)
        latent, state = self.net(torch.as_tensor(frames_bthwc), first, state)
        return latent, {k: h(latent) for k, h in self.pi_head.items()}, state


def undiscretize(bins: np.ndarray) -> np.ndarray:
    """CameraQuantizer.undiscretize, mu_law, binsize 2, maxval 10, mu 10."""
    xy = bins * 2 - 10.0
    xy = xy / 10.0
    return np.sign(xy) * (1.0 / 10.0) * ((1.0 + 10.0) ** np.abs(xy) - 1.0) * 10.0


def predict(pd: dict) -> dict:
    """IDMAgent._agent_action_to_env of the argmax action: {button name: [B, T]} plus camera degrees [B, T, 2]."""
    buttons = pd["buttons"].argmax(-1).numpy()
    camera = pd["camera"].argmax(-1).numpy()
    out = {name: buttons[..., i] for i, name in enumerate(BUTTONS)}
    out["camera"] = undiscretize(camera)
    return out


def run_windows(policy: Policy, frames_thwc: np.ndarray, size: int):
    """OpenAI's demo loop: ``size`` frames per predict call, the state carried; returns log-probs [T, ...] and state."""
    state = policy.initial_state(1)
    outs = {"buttons": [], "camera": []}
    for s in range(0, len(frames_thwc), size):
        _, pd, state = policy(torch.from_numpy(np.ascontiguousarray(frames_thwc[None, s : s + size])), state)
        for k in outs:
            outs[k].append(pd[k][0].numpy())
    return {k: np.concatenate(v) for k, v in outs.items()}, state


# --------------------------------------------------------------------------------------- test files


@torch.no_grad()
def build_policy(net_kwargs: dict, pi_head_opts: dict | None, seed: int) -> Policy:
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = Policy(copy.deepcopy(net_kwargs), pi_head_opts)
    g = torch.Generator().manual_seed(seed + 1)
    for mod in policy.modules():  # non-trivial norms and biases everywhere
        if isinstance(mod, (nn.LayerNorm, nn.GroupNorm)):
            mod.weight.copy_(1.0 + 0.3 * torch.randn(mod.weight.shape, generator=g))
            mod.bias.copy_(0.2 * torch.randn(mod.bias.shape, generator=g))
        elif isinstance(mod, (nn.Linear, nn.Conv2d, nn.Conv3d)) and mod.bias is not None:
            mod.bias.copy_(0.1 * torch.randn(mod.bias.shape, generator=g))
    for name in ("buttons", "camera"):  # heads large enough that the argmax is not a near tie
        policy.pi_head[name].linear_layer.weight.mul_(30.0)
    return policy.eval()


def write_released_files(dirpath, name: str, net_kwargs: dict, pi_head_opts: dict | None, seed: int) -> tuple[Path, Path]:
    """``NAME.model`` (a plain pickle of the kwargs, as ``4x_idm.model``) and ``NAME.weights`` (a state dict)."""
    return V.write_released_files(dirpath, name, net_kwargs, pi_head_opts, seed, build=build_policy)


def load_policy(model_path, weights_path) -> Policy:
    return V.load_policy(model_path, weights_path, policy_class=Policy)


# ------------------------------------------------------------------------------------ OpenAI's own code


def openai_inverse_action_net(repo: str, net_kwargs: dict, weights_path, tmp: str):
    """OpenAI's ``InverseActionNet`` (from a checkout or bare git dir of Video-Pre-Training) with the ``net.``
    tensors of ``weights_path``, strict (``lib/policy.py`` as :func:`tests.reference.vpt_torch.openai_lib_policy`
    imports it)."""
    net = V.openai_lib_policy(repo, tmp).InverseActionNet(**copy.deepcopy(net_kwargs)).eval()
    sd = torch.load(weights_path, map_location="cpu", weights_only=True)
    net.load_state_dict({k[len("net."):]: v for k, v in sd.items() if k.startswith("net.")}, strict=True)
    return net


def count_params(kwargs: dict, head: dict) -> int:
    with torch.device("meta"):
        p = Policy(kwargs, head)
    return sum(math.prod(v.shape) for v in p.state_dict().values())
