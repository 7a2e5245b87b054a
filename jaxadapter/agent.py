"""An online policy: a frozen backbone plus a trained adapter, frames in, MineRL env actions out.

``Agent(backbone_path, run_path)`` loads the backbone (the same converted folder the run's features came
from; its identity is checked against the run) and the run's last checkpoint. ``act(frame_rgb)`` encodes
the frame with the backbone's stream (VPT keeps its transformer state across calls, as during
extraction), appends the feature to the agent's own window of the last T frames, runs the adapter on that
window and the agent's own last T-1 actions, picks an action (argmax, or a sample with ``sample=True`` or
a ``temperature``), remembers it for the next step and returns it as a MineRL env action dict. ``act`` takes
the frame or MineRL's observation dict (its ``"pov"``).

``get_action(minerl_obs)`` is OpenAI's ``MineRLAgent.get_action`` (Video-Pre-Training ``agent.py``): the 20
policy buttons and ``camera``, 21 keys (no ``ESC``, ``pickItem``, ``swapHands``), each value with a batch
dimension of 1 (``forward: int64 [1]``, ``camera: float64 [1, 2]``); the same values as ``act``'s. OpenAI's
agent always samples; ours takes the argmax unless told to sample: :class:`MineRLAgent` is the agent with
OpenAI's default (``sample=True``).

Until T frames have been seen the window is padded on the left with copies of the first frame's features
and null actions (no button, camera still). Training never sees such windows (they start at every
position that leaves T steps), so the first T-1 actions of an episode are the least reliable.

The logits get the run's prior correction (:meth:`jaxadapter.sampling.BalancedSampler.log_prior_ratio`)
added, as in validation. Frames are resized as the feature cache's were: to the backbone's input size
with ``cv2.INTER_LINEAR`` for VPT (its agent's ``resize_image``), not at all for SigLIP, whose ``encode``
applies the checkpoint's own image processor. ``predict``/``record`` split ``act`` in two, for callers that
want to feed the recorded actions back instead of the agent's own (``jaxadapter.predict``).
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Mapping
from pathlib import Path

import jax
import numpy as np

import jaxadapter.actions as actions

from .backbones import load_backbone, reader_size
from .data.sampling import withhold
from .errors import AgentError, TrainError
from .training import adapters
from .training import loop as training

_NULL_BINARY = actions.binary_vector(*actions.classes_to_factored([0], [actions.CAMERA_NULL_CLASS]))[0]


class Agent:
    """``Agent(backbone_path, run_path, sample=None, seed=0, temperature=None)``; ``reset()``;
    ``act(frame_rgb or obs) -> dict``; ``get_action(obs) -> dict`` (OpenAI's format).

    ``backbone_path`` None takes the backbone folder recorded in the run's ``run.json``, found as
    :func:`jaxadapter.training.loop.recorded_folder` says (absolute, then relative to the run folder).
    ``temperature`` divides the logits when sampling; given, it implies ``sample=True``; with
    ``sample=False`` only 1 (which changes nothing) is accepted, any other would be ignored.
    """

    def __init__(self, backbone_path, run_path, sample: bool | None = None, seed: int = 0,
                 temperature: float | None = None):
        if temperature is not None and not float(temperature) > 0:
            raise AgentError(f"temperature must be > 0, got {temperature}")
        if sample is False and temperature not in (None, 1):  # argmax: a temperature cannot change it
            raise AgentError(f"temperature={temperature} acts only when sampling, and sample=False takes the argmax: "
                             f"pass sample=True (or leave sample out), or no temperature")
        sample = temperature is not None if sample is None else sample
        loaded = training.load_run(run_path)
        self.run = loaded["run"]
        self.run_path = Path(run_path)
        self.params = loaded["params"]
        self.config: adapters.AdapterConfig = loaded["config"].adapter
        self.ratio = loaded["ratio"]
        recorded = self.run.get("backbone", {}) or {}
        if backbone_path is None:  # given (--backbone) it comes first; else where run.json says
            backbone_path, tried = training.recorded_folder(self.run_path, recorded, "path")
            if backbone_path is None:
                where = f"it is at none of {', '.join(tried)}" if tried else "it records none"
                raise AgentError(f"{self.run_path / 'run.json'}: the run's backbone folder is not found ({where}); "
                                 f"give the folder with --backbone DIR")
        self.backbone_path = str(backbone_path)
        self.backbone = load_backbone(backbone_path)
        if int(self.backbone.feature_dim) != int(self.config.feature_dim):
            raise AgentError(
                f"{backbone_path}: gives {self.backbone.feature_dim}-d features but the adapter in {run_path} "
                f"was trained on {self.config.feature_dim}-d ones"
            )
        want = recorded.get("identity")
        if want and str(self.backbone.identity) != str(want):
            raise AgentError(
                f"{backbone_path}: is backbone {str(self.backbone.identity)[:8]}… ({self.backbone.kind}), but the "
                f"adapter in {run_path} was trained on features of {str(want)[:8]}… ({recorded.get('kind')})"
            )
        self.sample, self.seed, self.temperature = bool(sample), int(seed), float(temperature or 1.0)
        self._logits = _logits_fn(self.config, loaded["config"].anti_copy.ablation)
        self.reset()

    @property
    def window(self) -> int:
        return int(self.config.window)

    def reset(self) -> None:
        """Start a new episode: fresh backbone state, empty histories, the sampler reseeded."""
        self.stream = self.backbone.stream()
        self.frames: deque = deque(maxlen=self.window)
        self.prev: deque = deque(maxlen=self.window - 1)
        self.rng = np.random.default_rng(self.seed)
        self.steps = 0
        self.last: dict | None = None

    # ------------------------------------------------------------------------------------------ steps

    def _prepare(self, frame_rgb) -> np.ndarray:
        import cv2

        if isinstance(frame_rgb, Mapping):  # a MineRL observation: the frame is its point of view
            if "pov" not in frame_rgb:
                raise AgentError(f"frame {self.steps}: the observation has no 'pov' (it has "
                                 f"{', '.join(map(repr, frame_rgb)) or 'no key'}); pass obs['pov'] or the frame")
            frame_rgb = frame_rgb["pov"]
        f = np.asarray(frame_rgb)
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
            raise AgentError(f"frame {self.steps}: expected uint8 RGB [H, W, 3], got {f.dtype} {tuple(f.shape)}")
        size = reader_size(self.backbone)  # None: the backbone resizes as its reference does (SigLIP)
        if size is not None and f.shape[:2] != size:
            f = cv2.resize(f, size[::-1], interpolation=cv2.INTER_LINEAR)
        return f

    def features(self, frame_rgb) -> np.ndarray:
        """Encode one frame, continuing the episode, and append it to the frame window. ``[D]``."""
        feat = np.asarray(self.stream.encode(self._prepare(frame_rgb)[None]), np.float32)[0]
        self.push_features(feat)
        return feat

    def push_features(self, feat_d) -> None:
        """Append an already encoded frame ``[D]`` (by this agent's ``stream``) to the frame window."""
        feat = np.asarray(feat_d, np.float32)
        if feat.shape != (self.config.feature_dim,):
            raise AgentError(f"frame {self.steps}: feature vector has shape {feat.shape}, expected ({self.config.feature_dim},)")
        if not self.frames:  # left padding: the first frame stands in for the frames before it
            self.frames.extend([feat] * (self.window - 1))
            self.prev.extend([_NULL_BINARY] * (self.window - 1))
        self.frames.append(feat)

    def predict(self, frame_rgb) -> dict:
        """Encode the frame and predict this step's action without committing it to the history.

        Returns ``{"button_class", "camera_class", "button_logp" [8641], "camera_logp" [121]}``.
        """
        self.features(frame_rgb)
        return self.predict_window()

    def predict_window(self) -> dict:
        """:meth:`predict` for the frame last pushed (with :meth:`push_features`)."""
        if not self.frames:
            raise AgentError("no frame yet: call predict(frame) or push_features(feature) first")
        feats = np.stack(self.frames)
        prev = np.stack(self.prev).astype(np.float32)
        lb, lc = self._logits(self.params, jax.device_put(feats), jax.device_put(prev), self.ratio[0], self.ratio[1])
        lb, lc = np.asarray(lb, np.float64), np.asarray(lc, np.float64)
        if self.sample:
            b = int(self.rng.choice(lb.size, p=_softmax(lb / self.temperature)))
            c = int(self.rng.choice(lc.size, p=_softmax(lc / self.temperature)))
        else:
            b, c = int(np.argmax(lb)), int(np.argmax(lc))
        if not actions.CAMERA_ON_TABLE[b]:
            c = actions.CAMERA_NULL_CLASS
        self.last = {"button_class": b, "camera_class": c, "button_logp": lb, "camera_logp": lc}
        return self.last

    def record(self, button_class: int, camera_class: int) -> None:
        """Append the action taken at the current step to the action history."""
        vec = actions.binary_vector(*actions.classes_to_factored([int(button_class)], [int(camera_class)]))[0]
        self.prev.append(vec)
        self.steps += 1

    def act(self, frame_rgb) -> dict:
        """One step: frame ``uint8 [H, W, 3]`` RGB, or a MineRL observation dict (its ``"pov"``) -> MineRL env
        action dict (all ``actions.ENV_KEYS``, no batch dimension)."""
        p = self.predict(frame_rgb)
        self.record(p["button_class"], p["camera_class"])
        return to_env(p["button_class"], p["camera_class"])

    def get_action(self, minerl_obs) -> dict:
        """OpenAI's ``MineRLAgent.get_action``: one step on a MineRL observation (or frame) -> the action as
        their agent returns it (:func:`to_minerl_agent`: 21 keys, a batch dimension of 1 on each value)."""
        return to_minerl_agent(self.act(minerl_obs))


class MineRLAgent(Agent):
    """:class:`Agent` with the default of OpenAI's ``MineRLAgent``: it samples (``sample=True``, temperature 1)
    unless told ``sample=False``; ``get_action(obs)`` as theirs."""

    def __init__(self, backbone_path, run_path, sample: bool = True, seed: int = 0, temperature: float | None = None):
        super().__init__(backbone_path, run_path, sample=sample, seed=seed, temperature=temperature)


@functools.lru_cache(maxsize=8)
def _logits_fn(cfg: adapters.AdapterConfig, ablation: str):
    """``(params, feats [T, D], prev [T-1, 42], ratio_b, ratio_c) -> (button logp [8641], camera logp [121])``,
    jitted once per adapter configuration and ablation: the agents of a grid (the same adapter on two 192-d
    backbones) share one trace and one compiled program."""

    @jax.jit
    def logits(params, feats_td, prev_sa, ratio_b, ratio_c):
        feats_td, prev_sa = withhold(feats_td, prev_sa, ablation)  # an ablation run sees what it was trained on
        bl, cl = adapters.apply(params, cfg, feats_td[None], prev_sa[None])
        return jax.nn.log_softmax(bl[0] + ratio_b), jax.nn.log_softmax(cl[0] + ratio_c)

    return logits


def to_env(button_class: int, camera_class: int) -> dict:
    """A hierarchical action -> one MineRL env action dict (camera in degrees, pitch then yaw)."""
    buttons, bins = actions.classes_to_factored([int(button_class)], [int(camera_class)])
    return actions.factored_to_env(buttons, actions.bins_to_camera(bins))[0]


def to_minerl_agent(env_action: Mapping) -> dict:
    """An env action dict (``act``'s) -> OpenAI's ``MineRLAgent.get_action`` form: the 20 policy buttons
    (``actions.BUTTONS``, their ``Buttons.ALL`` order) as ``int64 [1]`` and ``camera`` as ``float64 [1, 2]``;
    ``ESC``, ``pickItem`` and ``swapHands``, which the policy has not, are left out as theirs leaves them."""
    out = {k: np.array([int(env_action[k])], np.int64) for k in actions.BUTTONS}
    out["camera"] = np.asarray(env_action["camera"], np.float64).reshape(1, 2)
    return out


def _softmax(logp: np.ndarray) -> np.ndarray:
    p = np.exp(logp - logp.max())
    return p / p.sum()


__all__ = ["Agent", "AgentError", "MineRLAgent", "TrainError", "to_env", "to_minerl_agent"]
