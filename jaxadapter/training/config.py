"""The configuration of one training run: frozen dataclasses, nested, saved with every run and checkpoint.

A :class:`TrainConfig` is three parts and the run's length and seed::

    TrainConfig(
        adapter=TransformerAdapterConfig(feature_dim=1024, window=16, width=128, ...),   # the model
        data=DataConfig(stride=1, batch=64, balance_power=0.25, ...),                    # windows, draws
        optim=OptimConfig(lr=2e-3, weight_decay=0.05, warmup=0.05, clip=1.0),            # the update rule
        anti_copy=AntiCopyConfig(history_dropout=..., change_weight=..., keyframe_weight=..., ...), # against copying
        epochs=4, seed=0,
    )

The adapter part is the adapter's own configuration (:mod:`jaxadapter.training.adapters`), so it holds
the two numbers the features and the windows share with the model: ``feature_dim`` (D, the backbone's;
it is read from the feature cache where the configuration is built, ``experiment.run_grid``) and
``window`` (T, which is also the length of the windows the data are cut into: :attr:`TrainConfig.window`).

``to_dict`` / ``from_dict`` give the JSON form that ``run.json`` and the checkpoint metadata keep, from
which the agent and ``--resume`` rebuild the same configuration.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ..data.sampling import ABLATIONS
from ..errors import AdapterError, TrainError
from . import adapters


@dataclass(frozen=True)
class DataConfig:
    """How the cache becomes batches. ``stride``: a window every ``stride`` steps; ``val_fraction`` of the
    episodes (whole) are held out; ``balance_power`` / ``balance_key``: class-balanced draws, see
    :class:`jaxadapter.data.sampling.BalancedSampler`; ``prefetch``: batches gathered ahead."""

    stride: int = 1
    batch: int = 64
    val_fraction: float = 0.2
    balance_power: float = 0.25
    balance_key: str = "button"
    eval_batch: int = 256
    prefetch: int = 4

    def __post_init__(self):
        _positive_ints(self, ("stride", "batch", "eval_batch", "prefetch"))
        if not 0 < self.val_fraction < 1:
            raise TrainError(f"val_fraction must be in (0, 1), got {self.val_fraction}")


@dataclass(frozen=True)
class OptimConfig:
    """``optax.chain(clip_by_global_norm(clip), adamw(schedule, weight_decay))``; the schedule warms up
    linearly over ``warmup`` (a fraction of all steps) to ``lr``, then decays by a cosine to ``lr / 100``."""

    lr: float = 2e-3
    weight_decay: float = 0.05
    warmup: float = 0.05
    clip: float = 1.0

    def __post_init__(self):
        if not (isinstance(self.lr, (int, float)) and self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"lr must be a positive number, got {self.lr}")
        if not 0 <= self.warmup < 1:
            raise TrainError(f"warmup is a fraction of the steps, in [0, 1), got {self.warmup}")
        if self.weight_decay < 0 or self.clip <= 0:
            raise TrainError(f"weight_decay must be >= 0 and clip > 0, got {self.weight_decay} and {self.clip}")


@dataclass(frozen=True)
class AntiCopyConfig:
    """What a run does about the copycat problem: at 20 Hz a_T mostly repeats a_{T-1}, and a model that is
    given a_1..a_{T-1} lowers its loss most cheaply by repeating the last one, which fails exactly where the
    player decides something (Wen et al., "Fighting Copycat Agents in Behavioral Cloning from Observation
    Histories", 2020; de Haan et al., "Causal Confusion in Imitation Learning", 2019).

    ``history_dropout``: the probability that a training window's whole action history is withheld (all
    zeros, which no real action is), so the model must also predict from the frames alone;
    ``change_weight``: the loss weight of a training window whose target differs from the previous action
    (the others weigh 1; the loss is the weighted mean), the "keyframe" weighting of Wen et al. 2021;
    ``keyframe_weight``, ``keyframe_share``: the loss weight of the keyframes, the ``keyframe_share`` of the training
    windows on which the transformer's history-only ablation errs most (its per-window CE, in the same grid), the
    weighting of Wen et al., "Keyframe-Focused Visual Imitation Learning" (ICML 2021), whose numbers (the top 10%
    weigh 5x) they are; 1: off (:mod:`jaxadapter.training.keyframes`); it multiplies ``change_weight``'s;
    ``ablation``: ``"none"``, ``"history-only"`` (every frame feature replaced by a constant, in training
    and evaluation) or ``"vision-only"`` (the action history replaced by zeros) — the baselines that say
    what an adapter takes from each input (:func:`jaxadapter.data.sampling.withhold`)."""

    history_dropout: float = 0.0
    change_weight: float = 2.0  # measured: README "Does the adapter see?"
    keyframe_weight: float = 1.0
    keyframe_share: float = 0.1
    ablation: str = "none"

    def __post_init__(self):
        if not (isinstance(self.history_dropout, (int, float)) and 0 <= self.history_dropout < 1):
            raise TrainError(f"history_dropout is a probability in [0, 1), got {self.history_dropout!r}")
        if not (isinstance(self.change_weight, (int, float)) and math.isfinite(self.change_weight)
                and self.change_weight > 0):
            raise TrainError(f"change_weight must be a positive number, got {self.change_weight!r}")
        if not (isinstance(self.keyframe_weight, (int, float)) and math.isfinite(self.keyframe_weight)
                and self.keyframe_weight > 0):
            raise TrainError(f"keyframe_weight must be a positive number, got {self.keyframe_weight!r}")
        if not (isinstance(self.keyframe_share, (int, float)) and 0 < self.keyframe_share < 1):
            raise TrainError(f"keyframe_share is a fraction in (0, 1), got {self.keyframe_share!r}")
        if self.ablation not in ABLATIONS:
            raise TrainError(f"ablation must be one of {', '.join(ABLATIONS)}, got {self.ablation!r}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run depends on; see the module docstring. ``log_every``: steps per train-loss record."""

    adapter: adapters.AdapterConfig
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    anti_copy: AntiCopyConfig = field(default_factory=AntiCopyConfig)
    epochs: int = 4
    seed: int = 0
    log_every: int = 25

    def __post_init__(self):
        if not isinstance(self.adapter, (adapters.TransformerAdapterConfig, adapters.FilmAdapterConfig)):
            raise TrainError(f"adapter must be an adapter configuration, got {type(self.adapter).__name__}")
        if not isinstance(self.data, DataConfig) or not isinstance(self.optim, OptimConfig):
            raise TrainError(f"data and optim must be DataConfig and OptimConfig, got {type(self.data).__name__} "
                             f"and {type(self.optim).__name__}")
        if not isinstance(self.anti_copy, AntiCopyConfig):
            raise TrainError(f"anti_copy must be an AntiCopyConfig, got {type(self.anti_copy).__name__}")
        _positive_ints(self, ("epochs", "log_every"))
        if not isinstance(self.seed, int):
            raise TrainError(f"seed must be an integer, got {self.seed!r}")

    @property
    def window(self) -> int:
        """T: the adapter reads windows of T frames and T-1 previous actions; the data are cut to match."""
        return self.adapter.window

    def to_dict(self) -> dict:
        return {
            "adapter": adapters.config_to_dict(self.adapter),
            "data": dataclasses.asdict(self.data),
            "optim": dataclasses.asdict(self.optim),
            "anti_copy": dataclasses.asdict(self.anti_copy),
            "epochs": self.epochs,
            "seed": self.seed,
            "log_every": self.log_every,
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "training configuration") -> TrainConfig:
        """The inverse of :meth:`to_dict`; an unknown or missing option is a :class:`TrainError` naming ``where``."""
        if not isinstance(d, dict):
            raise TrainError(f"{where}: not a training configuration (a {type(d).__name__})")
        top = {f.name for f in dataclasses.fields(cls)}
        _refuse_unknown(d, top, where)
        if "adapter" not in d:
            raise TrainError(f"{where}: no adapter configuration")
        try:
            acfg = adapters.config_from_dict(d["adapter"])
        except (AdapterError, KeyError, TypeError) as e:
            raise TrainError(f"{where}: adapter: {e}") from None
        parts = {}
        for name, part in (("data", DataConfig), ("optim", OptimConfig), ("anti_copy", AntiCopyConfig)):
            sub = d.get(name, {})
            _refuse_unknown(sub, {f.name for f in dataclasses.fields(part)}, f"{where}: {name}")
            parts[name] = part(**sub)
        return cls(adapter=acfg, **parts, **{k: d[k] for k in ("epochs", "seed", "log_every") if k in d})


def differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    """``["optim.lr=0.003 (now 0.001)", ...]`` between two :meth:`TrainConfig.to_dict` forms."""
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}={a!r} (now {b!r})")
    return out


def _positive_ints(cfg, names) -> None:
    for name in names:
        v = getattr(cfg, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise TrainError(f"{name} must be a positive integer, got {v!r}")


def _refuse_unknown(d: dict, names: set, where: str) -> None:
    unknown = sorted(set(d) - names)
    if unknown:
        raise TrainError(f"{where}: unknown option {unknown[0]!r} (known: {', '.join(sorted(names))})")


__all__ = ["AntiCopyConfig", "DataConfig", "OptimConfig", "TrainConfig", "differences"]
