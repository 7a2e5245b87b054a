"""An online policy: a frozen backbone plus a trained adapter, frames in, MineRL env actions out.

``Agent(backbone_path, run_path)`` loads the backbone (the same converted folder the run's features came
from; its identity is checked against the run) and the run's last checkpoint. ``act(frame_rgb)`` encodes
the frame with the backbone's stream (VPT keeps its transformer state across calls, as during
extraction), appends the feature to the agent's own window of the last T frames, runs the adapter on that
window and the agent's own last T-1 actions, picks an action (argmax, or a sample with ``sample=True``),
remembers it for the next step and returns it as a MineRL env action dict.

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
    """``Agent(backbone_path, run_path, sample=False, seed=0)``; ``reset()``; ``act(frame_rgb) -> dict``.

    ``backbone_path`` None takes the backbone folder recorded in the run's ``run.json``, found as
    :func:`jaxadapter.training.loop.recorded_folder` says (absolute, then relative to the run folder).
    ``temperature`` divides the logits when sampling.
    """

    def __init__(self, backbone_path, run_path, sample: bool = False, seed: int = 0, temperature: float = 1.0):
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
        if temperature <= 0:
            raise AgentError(f"temperature must be > 0, got {temperature}")
        self.sample, self.seed, self.temperature = bool(sample), int(seed), float(temperature)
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
        """One step: frame ``uint8 [H, W, 3]`` RGB -> MineRL env action dict (see ``actions.ENV_KEYS``)."""
        p = self.predict(frame_rgb)
        self.record(p["button_class"], p["camera_class"])
        return to_env(p["button_class"], p["camera_class"])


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


def _softmax(logp: np.ndarray) -> np.ndarray:
    p = np.exp(logp - logp.max())
    return p / p.sum()


__all__ = ["Agent", "AgentError", "TrainError", "to_env"]
