"""PyTorch peers of :mod:`jaxadapter.adapters` and of the training loss, written independently.

Used twice: the parity test loads the same weights into both and compares forwards, and
``benchmarks/bench_train.py`` times a training step of these modules against the jitted JAX step.
Layouts are PyTorch's (``nn.Linear.weight`` is ``[out, in]``); :func:`load_jax_params` transposes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x, kv, mask, bias):  # x [B, T, d], kv [B, S, d], mask bool [T, S], bias [H, T, S]
        b, t, d = x.shape
        s = kv.shape[1]
        hd = d // self.heads
        q = self.q(x).view(b, t, self.heads, hd).transpose(1, 2)
        k = self.k(kv).view(b, s, self.heads, hd).transpose(1, 2)
        v = self.v(kv).view(b, s, self.heads, hd).transpose(1, 2)
        logits = (q @ k.transpose(-1, -2)) / math.sqrt(hd) + bias
        logits = logits.masked_fill(~mask, float("-inf"))
        out = torch.softmax(logits, dim=-1) @ v
        return self.o(out.transpose(1, 2).reshape(b, t, d))


class Block(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: int, eps: float, gate_scale: float):
        super().__init__()
        self.gate_scale = gate_scale
        self.self_norm = nn.LayerNorm(d, eps=eps)
        self.self_attn = Attention(d, heads)
        self.cross_norm = nn.LayerNorm(d, eps=eps)
        self.cross_kv_norm = nn.LayerNorm(d, eps=eps)
        self.cross_attn = Attention(d, heads)
        self.gate = nn.Parameter(torch.zeros(1))
        self.self_recency = nn.Parameter(torch.zeros(heads))
        self.cross_recency = nn.Parameter(torch.zeros(heads))
        self.mlp_norm = nn.LayerNorm(d, eps=eps)
        self.fc1 = nn.Linear(d, mlp_ratio * d)
        self.fc2 = nn.Linear(mlp_ratio * d, d)

    def forward(self, a, v, mask, dist, query_only: bool = False):
        h = self.self_norm(a)
        if query_only:  # only the last token is updated (the others still serve as keys and values)
            a, mask, dist = a[:, -1:], mask[-1:], dist[-1:]
        a = a + self.self_attn(h[:, -a.shape[1]:], h, mask, -self.self_recency[:, None, None] * dist)
        cross = self.cross_attn(self.cross_norm(a), self.cross_kv_norm(v), mask, -self.cross_recency[:, None, None] * dist)
        a = a + torch.tanh(self.gate_scale * self.gate) * cross
        return a + self.fc2(F.gelu(self.fc1(self.mlp_norm(a))))


class TransformerAdapterTorch(nn.Module):
    def __init__(self, cfg, query_only_last: bool = False):
        super().__init__()
        d, t = cfg.width, cfg.window
        self.cfg = cfg
        # False: every token through every block (the plain port); True: the last block updates only the
        # query, as jaxadapter.adapters.transformer_apply does (same outputs, less work).
        self.query_only_last = query_only_last
        self.in_norm = nn.LayerNorm(cfg.feature_dim, eps=cfg.ln_eps)
        self.in_proj = nn.Linear(cfg.feature_dim, d)
        self.pos_visual = nn.Parameter(torch.zeros(t, d))
        self.action_embed = nn.Linear(cfg.action_dim, d)
        self.query = nn.Parameter(torch.zeros(d))
        self.pos_action = nn.Parameter(torch.zeros(t, d))
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.mlp_ratio, cfg.ln_eps, cfg.gate_scale) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(d, eps=cfg.ln_eps)
        self.head_buttons = nn.Linear(d, cfg.n_button_classes)
        self.head_camera = nn.Linear(d, cfg.n_camera_classes)
        self.register_buffer("mask", torch.tril(torch.ones(t, t, dtype=torch.bool)), persistent=False)
        idx = torch.arange(t, dtype=torch.float32)
        self.register_buffer("dist", idx[:, None] - idx[None, :], persistent=False)

    def tokens(self, feats, prev):
        b = feats.shape[0]
        v = self.in_proj(self.in_norm(feats)) + self.pos_visual
        a = torch.cat([self.action_embed(prev), self.query.expand(b, 1, -1)], dim=1) + self.pos_action
        for i, blk in enumerate(self.blocks):
            last = self.query_only_last and i == len(self.blocks) - 1
            a = blk(a, v, self.mask, self.dist, query_only=last)
        return self.final_norm(a)

    def forward(self, feats, prev):
        h = self.tokens(feats, prev)[:, -1]
        return self.head_buttons(h), self.head_camera(h)


class FilmAdapterTorch(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, t = cfg.width, cfg.window
        self.in_norm = nn.LayerNorm(cfg.feature_dim, eps=cfg.ln_eps)
        self.in_proj = nn.Linear(cfg.feature_dim, d)
        self.history = nn.Linear((t - 1) * cfg.action_dim, cfg.context)
        self.film = nn.Linear(cfg.context, 2 * d)
        dims = [t * d] + [cfg.hidden] * cfg.depth
        self.mlp = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.final_norm = nn.LayerNorm(cfg.hidden, eps=cfg.ln_eps)
        self.head_buttons = nn.Linear(cfg.hidden, cfg.n_button_classes)
        self.head_camera = nn.Linear(cfg.hidden, cfg.n_camera_classes)

    def forward(self, feats, prev):
        b = feats.shape[0]
        v = self.in_proj(self.in_norm(feats))
        ctx = F.gelu(self.history(prev.reshape(b, -1)))
        gamma, beta = self.film(ctx).chunk(2, dim=-1)
        h = (v * (1 + gamma[:, None]) + beta[:, None]).reshape(b, -1)
        for layer in self.mlp:
            h = F.gelu(layer(h))
        h = self.final_norm(h)
        return self.head_buttons(h), self.head_camera(h)


def build(cfg, query_only_last: bool = False) -> nn.Module:
    return TransformerAdapterTorch(cfg, query_only_last) if cfg.kind == "transformer" else FilmAdapterTorch(cfg)


def _lin(mod: nn.Linear, p):
    mod.weight.copy_(torch.from_numpy(np.asarray(p["weight"], np.float32).T.copy()))
    mod.bias.copy_(torch.from_numpy(np.array(p["bias"], np.float32)))


def _ln(mod: nn.LayerNorm, p):
    mod.weight.copy_(torch.from_numpy(np.array(p["weight"], np.float32)))
    mod.bias.copy_(torch.from_numpy(np.array(p["bias"], np.float32)))


def _t(x):
    return torch.from_numpy(np.asarray(x, np.float32).copy())


@torch.no_grad()
def load_jax_params(module: nn.Module, params: dict) -> nn.Module:
    """Copy a JAX adapter's parameter tree into the matching PyTorch module (transposing dense weights)."""
    _ln(module.in_norm, params["visual"]["norm"])
    _lin(module.in_proj, params["visual"]["proj"])
    _lin(module.head_buttons, params["head"]["buttons"])
    _lin(module.head_camera, params["head"]["camera"])
    if isinstance(module, TransformerAdapterTorch):
        module.pos_visual.copy_(_t(params["pos_visual"]))
        module.pos_action.copy_(_t(params["pos_action"]))
        module.query.copy_(_t(params["query"]))
        _lin(module.action_embed, params["action_embed"])
        _ln(module.final_norm, params["final_norm"])
        for blk, p in zip(module.blocks, params["blocks"], strict=True):
            for name in ("self_norm", "cross_norm", "cross_kv_norm", "mlp_norm"):
                _ln(getattr(blk, name), p[name])
            for name in ("self_attn", "cross_attn"):
                for proj in "qkvo":
                    _lin(getattr(getattr(blk, name), proj), p[name][proj])
            blk.gate.copy_(_t(p["gate"]))
            blk.self_recency.copy_(_t(p["self_recency"]))
            blk.cross_recency.copy_(_t(p["cross_recency"]))
            _lin(blk.fc1, p["mlp"]["fc1"])
            _lin(blk.fc2, p["mlp"]["fc2"])
    else:
        _lin(module.history, params["history"])
        _lin(module.film, params["film"])
        for layer, p in zip(module.mlp, params["mlp"], strict=True):
            _lin(layer, p)
        _ln(module.final_norm, params["final_norm"])
    return module


def loss_torch(button_logits, camera_logits, button_target, camera_target, camera_on_table):
    """Hierarchical CE: button CE + camera CE where the target's camera meta-action is on; mean over the batch."""
    ce_b = F.cross_entropy(button_logits, button_target, reduction="none")
    ce_c = F.cross_entropy(camera_logits, camera_target, reduction="none")
    on = camera_on_table[button_target].to(ce_c.dtype)
    return (ce_b + on * ce_c).mean()
