"""Rollouts: a trained agent plays the synthetic world, scored beside the scripted player, a random and the null agent.

    python -m jaxadapter.rollout --run RUN_DIR --episodes N --frames T --seed S [--temperature X] [--video]

The agent (:class:`jaxadapter.agent.Agent`: the run's backbone and adapter, its own frame and action
histories; argmax, or sampling at ``--temperature``) plays N episodes of T steps in
:class:`jaxadapter.data.env.SyntheticEnv` worlds ``seed = S, S+1, ..., S+N-1`` (episode index 0). These
must be held out: a world that is one of the run's training or validation episodes is refused. On the
same worlds play

* ``scripted``: the scripted player that made the recordings (its actions, in env-dict form, are the
  recorded episode exactly): the upper bound;
* ``random``: button and camera classes drawn independently from the run's training prior (the smoothed
  class frequencies of its training targets, :func:`jaxadapter.data.sampling.prior_log_probs`, from the
  run's feature cache; the camera class only where the button class turns the camera on);
* ``null``: no button, no camera move.

Scores of one episode (``SCORES``), counted by the world:

* ``blocks_broken``: blocks broken; ``items_collected``: logs and ores among them (each drops its item);
* ``distance``: blocks walked (horizontal path length);
* ``stuck_fraction``: steps where a move was asked and the walls let less than 0.02 blocks through;
* ``gui_fraction``: steps taken with the inventory GUI open;
* ``agreement_buttons`` / ``agreement_camera``: steps where the policy's button class / camera class
  equals the scripted player's in the same state (the env's player decides on every frame whoever acts).
  The player's action is labelled as the reader labels a recording (with the run's reader options, so
  the camera is truncated to whole degrees by default), a policy's action as the class it chose. The
  scripted player agrees with itself: 1.

``RUN_DIR/rollouts/summary.json`` (written atomically)::

    {"episodes": N, "frames": T, "seed": S, "agent": SCORES,
     "baselines": {"scripted": SCORES, "random": SCORES, "null": SCORES},
     "per_episode": [{"seed": s, "agent": SCORES, "scripted": SCORES, "random": SCORES, "null": SCORES}, ...]}

with the top-level SCORES the means over the episodes. ``RUN_DIR/rollouts/progress.json`` holds every
finished episode's scores with what they depend on (the checkpoint's hash, the backbone, ``--frames``,
``--temperature``): run again, interrupted or not, the same rollouts play only the episodes not yet
finished (with ``--video``, also those whose video is missing). ``--video`` also writes
``RUN_DIR/rollouts/seed-<s>.mp4`` per agent episode: the frames it saw with its action drawn on them
(the buttons it holds, an arrow for the camera move, the scripted player's choice below) and the score so far.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

from .args import HelpFormatter, nonneg_int, positive_float, positive_int
from .cli import run, start

DEFAULT_SEED = 1000  # far from the demo data's seed 0
ROLLOUTS = "rollouts"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m jaxadapter.rollout", description=__doc__.split("\n")[0],
                                 formatter_class=HelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a training run folder (runs/NAME/<backbone>-<adapter>)")
    ap.add_argument("--episodes", type=positive_int, default=4, help="worlds to play (seeds S .. S+N-1)")
    ap.add_argument("--frames", type=positive_int, default=600, help="steps per episode (20 per second)")
    ap.add_argument("--seed", type=nonneg_int, default=DEFAULT_SEED, help="first world seed S")
    ap.add_argument("--temperature", type=positive_float,
                    help="sample the agent's actions at this temperature (default: argmax; train.py's grid plays 0.5)")
    ap.add_argument("--out", type=Path, help=f"folder for summary.json and the videos (default: RUN/{ROLLOUTS}, "
                    "where train.py --rollouts writes its own)")
    ap.add_argument("--video", action="store_true", help="write seed-<s>.mp4 of each agent episode")
    ap.add_argument("--backbone", type=Path, help="converted backbone folder (default: the one the run records)")
    return ap


start(__name__, lambda: parser().parse_args())  # --help and bad flags answer here, before jax is imported

import numpy as np  # noqa: E402

import jaxadapter.actions as A  # noqa: E402

from .agent import Agent, to_env  # noqa: E402
from .data import sampling  # noqa: E402
from .data.contractor import ReaderOptions  # noqa: E402
from .data.env import SyntheticEnv, is_target  # noqa: E402
from .data.features import open_cache  # noqa: E402
from .data.synthetic import FPS, HEIGHT, WIDTH, session_prefix  # noqa: E402
from .errors import CacheError, EnvError  # noqa: E402
from .training import loop as training  # noqa: E402
from .utils import atomic_write_json  # noqa: E402

SCORES = ("blocks_broken", "items_collected", "distance", "stuck_fraction", "gui_fraction", "agreement_buttons",
          "agreement_camera")
POLICIES = ("agent", "scripted", "random", "null")
BASELINES = ("scripted", "random", "null")


# ------------------------------------------------------------------------------------------ labels


def policy_classes(action: dict) -> tuple[int, int]:
    """(button class, camera class) of an action a policy chose (camera degrees at bin centres)."""
    buttons, cam = A.env_to_factored([action])
    bc, cc = A.factored_to_classes(buttons, A.camera_to_bins(cam))
    return int(bc[0]), int(cc[0])


def label_classes(action: dict, truncate_camera: bool = True) -> tuple[int, int]:
    """(button class, camera class) the reader gives an action made with the mouse (the scripted player's):
    degrees truncated towards zero as VPT's pipeline does unless ``truncate_camera`` is False."""
    buttons, cam = A.env_to_factored([action])
    if truncate_camera:
        cam = np.trunc(cam)
    bc, cc = A.factored_to_classes(buttons, A.camera_to_bins(cam))
    return int(bc[0]), int(cc[0])


# ---------------------------------------------------------------------------------------- policies


class AgentPolicy:
    """The trained agent; its sampler is reseeded with each episode's seed."""

    raw_camera = False
    looks = True  # it reads obs["pov"]: the env renders its frames (the baselines' envs do not)

    def __init__(self, agent: Agent):
        self.agent = agent

    def reset(self, seed: int) -> None:
        self.agent.seed = int(seed)
        self.agent.reset()

    def act(self, obs: dict, scripted: dict) -> dict:
        return self.agent.act(obs["pov"])


class ScriptedPolicy:
    """The scripted player of the recordings (what the env says it would do)."""

    raw_camera = True
    looks = False

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: dict, scripted: dict) -> dict:
        return scripted


class RandomPolicy:
    """Button and camera classes drawn from a prior (``log p`` over 8641 and 121 classes)."""

    raw_camera = False
    looks = False

    def __init__(self, log_prior_button, log_prior_camera):
        self.p_b = _probs(log_prior_button, A.N_BUTTON_CLASSES, "button")
        self.p_c = _probs(log_prior_camera, A.N_CAMERA_CLASSES, "camera")

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng([int(seed), 1])

    def act(self, obs: dict, scripted: dict) -> dict:
        b = int(self.rng.choice(self.p_b.size, p=self.p_b))
        c = int(self.rng.choice(self.p_c.size, p=self.p_c))
        if not A.CAMERA_ON_TABLE[b]:
            c = A.CAMERA_NULL_CLASS
        return to_env(b, c)


class NullPolicy:
    """No button, no camera move."""

    raw_camera = False
    looks = False

    def reset(self, seed: int) -> None:
        pass

    def act(self, obs: dict, scripted: dict) -> dict:
        return {k: 0 for k in A.ENV_KEYS} | {"camera": np.zeros(2)}


def _probs(logp, n: int, what: str) -> np.ndarray:
    lp = np.asarray(logp, np.float64)
    if lp.shape != (n,) or not np.isfinite(lp).all():
        raise EnvError(f"random agent: the {what} prior must be {n} finite log-probabilities, got shape {lp.shape}")
    p = np.exp(lp - lp.max())
    return p / p.sum()


def training_prior(run_dir, run: dict) -> tuple[np.ndarray, np.ndarray]:
    """The run's training prior ``(log p_button [8641], log p_camera [121])``: the smoothed class frequencies of
    its training targets (its split and windows), as the ``prior`` baseline of training uses them."""
    cache_dir, tried = training.recorded_folder(run_dir, run.get("backbone") or {}, "cache_dir")
    if cache_dir is None:
        where = f"none of {', '.join(tried)} is there" if tried else "it records none"
        raise EnvError(f"{Path(run_dir) / training.RUN_JSON}: the run's feature cache is not found ({where}), so the "
                       "random agent has no training prior")
    try:
        cache = open_cache(cache_dir)
    except CacheError as e:
        raise EnvError(f"{run_dir}: the random agent draws from the run's training prior, which needs its feature "
                       f"cache: {e}") from None
    data = training.prepare_data(cache, training.TrainConfig.from_dict(run["train_config"]))
    return sampling.prior_log_probs(data.train.target_button, data.train.target_camera)


# ------------------------------------------------------------------------------------------ playing


def play(env: SyntheticEnv, policy, seed: int, truncate_camera: bool = True, on_step=None, stop=None) -> dict:
    """One episode of ``policy`` in ``env`` (reset here); returns its SCORES.

    ``on_step(obs, action, scripted, tally)`` is called before each step (for the video). ``stop``: a
    ``threading.Event``; once it is set the episode ends at the next step with :class:`Stopped`.
    """
    obs = env.reset()
    policy.reset(seed)
    tally = {"blocks_broken": 0, "items_collected": 0, "distance": 0.0, "stuck": 0, "gui": 0, "agree_b": 0,
             "agree_c": 0, "steps": 0}
    done = False
    while not done:
        if stop is not None and stop.is_set():
            raise Stopped(f"rollout of seed {seed} stopped at step {tally['steps']}")
        scripted = env.scripted_action
        action = policy.act(obs, scripted)
        mine = label_classes(action, truncate_camera) if policy.raw_camera else policy_classes(action)
        theirs = label_classes(scripted, truncate_camera)
        tally["agree_b"] += mine[0] == theirs[0]
        tally["agree_c"] += mine[1] == theirs[1]
        tally["gui"] += bool(obs["isGuiOpen"])
        if on_step is not None:
            on_step(obs, action, scripted, tally)
        obs, _, done, info = env.step(action)
        broke = info["events"].get("broke")
        if broke is not None:
            tally["blocks_broken"] += 1
            tally["items_collected"] += is_target(broke)
        tally["distance"] += info["moved"]
        tally["stuck"] += info["stuck"]
        tally["steps"] += 1
    return _scores(tally)


def _scores(t: dict) -> dict:
    n = max(t["steps"], 1)
    return {"blocks_broken": int(t["blocks_broken"]), "items_collected": int(t["items_collected"]),
            "distance": float(t["distance"]), "stuck_fraction": t["stuck"] / n, "gui_fraction": t["gui"] / n,
            "agreement_buttons": t["agree_b"] / n, "agreement_camera": t["agree_c"] / n}


def mean_scores(rows: list[dict]) -> dict:
    return {k: float(np.mean([r[k] for r in rows])) for k in SCORES}


def held_out_check(run: dict, run_dir, seeds) -> None:
    """Refuse a rollout world that is one of the run's recorded episodes (its training or validation data)."""
    split = run.get("split") or {}
    names = list(split.get("train", [])) + list(split.get("val", []))
    for s in seeds:
        prefix = session_prefix(s, 0)
        hit = next((n for n in names if Path(n).name.startswith(prefix)), None)
        if hit is not None:
            raise EnvError(f"{run_dir}: rollout world seed {s} is the run's recorded episode {hit!r}; rollouts play "
                           f"held-out worlds, choose a --seed whose worlds the data does not hold (e.g. {DEFAULT_SEED})")


def run_rollouts(run_dir, episodes: int, frames: int, seed: int = DEFAULT_SEED, temperature: float | None = None,
                 video: bool = False, backbone=None, log=print, shared: dict | None = None, out_dir=None,
                 stop=None) -> dict:
    """Play the run's agent and the baselines; write and return ``RUN_DIR/rollouts/summary.json`` (module docs),
    or ``out_dir/summary.json``.

    ``shared``: a dict kept across calls (the runs of a grid) in which the scripted and null agents' scores,
    which do not depend on the run, are reused by world and reader options instead of played again.
    ``stop``: a ``threading.Event`` that ends the rollouts at the next step (:class:`Stopped`; the episodes finished
    before are kept in ``progress.json``).
    """
    run_dir = Path(run_dir)
    for name, v in (("episodes", episodes), ("frames", frames)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise EnvError(f"rollouts: {name} must be a positive integer, got {v!r}")
    if temperature is not None and not temperature > 0:
        raise EnvError(f"rollouts: temperature must be > 0, got {temperature}")
    loaded = training.load_run(run_dir)
    run_info = loaded["run"]
    seeds = [int(seed) + k for k in range(episodes)]
    held_out_check(run_info, run_dir, seeds)
    truncate = bool((run_info.get("reader_options") or {}).get("truncate_camera", ReaderOptions().truncate_camera))
    agent = Agent(backbone, run_dir, sample=temperature is not None, temperature=temperature or 1.0)
    policies = {"agent": AgentPolicy(agent), "scripted": ScriptedPolicy(),
                "random": RandomPolicy(*training_prior(run_dir, run_info)), "null": NullPolicy()}
    out_dir = Path(out_dir) if out_dir is not None else run_dir / ROLLOUTS
    out_dir.mkdir(parents=True, exist_ok=True)
    per_episode = []
    seconds = dict.fromkeys(POLICIES, 0.0)
    progress = out_dir / PROGRESS
    same = _progress_key(run_dir, agent, frames, temperature, truncate, policies["random"])
    finished = _finished_episodes(progress, same)
    for s in seeds:
        if s in finished and (not video or (out_dir / f"seed-{s}.mp4").is_file()):
            per_episode.append(finished[s])
            log(f"[{run_dir.name}] rollout seed {s}: played before, by the same agent ({progress}); not played again")
            continue
        row: dict = {"seed": s}
        for name, policy in policies.items():
            key = (name, s, frames, truncate)
            if shared is not None and key in shared:
                row[name] = dict(shared[key])
                continue
            env = SyntheticEnv(seed=s, episode_frames=frames, render=policy.looks)
            t0 = time.perf_counter()
            if name == "agent" and video:
                row[name] = _play_with_video(env, policy, s, truncate, out_dir / f"seed-{s}.mp4")
            else:
                row[name] = play(env, policy, s, truncate, stop=stop)
            seconds[name] += time.perf_counter() - t0
            if shared is not None and name in ("scripted", "null"):
                shared[key] = dict(row[name])
        per_episode.append(row)
        finished[s] = row  # an interrupted rollout, run again, takes up after its finished episodes
        atomic_write_json(progress, {"key": same, "episodes": [finished[k] for k in sorted(finished)]})
        a = row["agent"]
        log(f"[{run_dir.name}] rollout seed {s}: agent broke {a['blocks_broken']} blocks "
            f"(scripted {row['scripted']['blocks_broken']}), agreement buttons {a['agreement_buttons']:.3f} "
            f"camera {a['agreement_camera']:.3f}")
    summary = {"episodes": int(episodes), "frames": int(frames), "seed": int(seed),
               "agent": mean_scores([r["agent"] for r in per_episode]),
               "baselines": {b: mean_scores([r[b] for r in per_episode]) for b in BASELINES},
               "per_episode": per_episode}
    atomic_write_json(out_dir / "summary.json", summary)
    steps = episodes * frames
    log(f"[{run_dir.name}] rollouts: {episodes} x {frames} steps; agent {steps / max(seconds['agent'], 1e-9):.0f} steps/s "
        f"({seconds['agent']:.0f} s), baselines {sum(seconds[b] for b in BASELINES):.0f} s")
    return summary


PROGRESS = "progress.json"  # OUT/progress.json: every finished episode's scores, and what played them


def _progress_key(run_dir: Path, agent: Agent, frames: int, temperature, truncate: bool, random: RandomPolicy) -> dict:
    """What an episode's scores depend on besides its seed: the adapter (its checkpoint's bytes), the backbone,
    the episode length, the sampling, the labels and the random agent's prior."""
    prior = hashlib.sha256(np.ascontiguousarray(random.p_b).tobytes() + np.ascontiguousarray(random.p_c).tobytes())
    return {"checkpoint": hashlib.sha256((run_dir / training.CHECKPOINT).read_bytes()).hexdigest(),
            "backbone": str(agent.backbone.identity), "precision": str(getattr(agent.backbone, "precision", "fp32")),
            "frames": int(frames), "temperature": temperature, "truncate_camera": bool(truncate),
            "random_prior": prior.hexdigest()}


def _finished_episodes(path: Path, key: dict) -> dict[int, dict]:
    """``{seed: row}`` of the episodes ``path`` holds that were played as ``key`` says (else none)."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(saved, dict) or saved.get("key") != json.loads(json.dumps(key)):
        return {}
    return {int(r["seed"]): r for r in saved.get("episodes", []) if isinstance(r, dict) and set(POLICIES) <= set(r)}


# -------------------------------------------------------------------------------------------- video


def _play_with_video(env, policy, seed: int, truncate: bool, path: Path) -> dict:
    import cv2

    tmp = path.with_name(f".{path.stem}.partial{path.suffix}")
    vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    if not vw.isOpened():
        raise OSError(f"{tmp}: cv2.VideoWriter cannot write mp4v video here")
    try:
        def draw(obs, action, scripted, tally):
            vw.write(annotate(obs["pov"], action, scripted, tally))

        scores = play(env, policy, seed, truncate, on_step=draw)
        vw.release()
        os.replace(tmp, path)
    finally:
        vw.release()
        tmp.unlink(missing_ok=True)
    return scores


def _pressed(action: dict) -> list[str]:
    return [k for k in A.ENV_KEYS if k != "camera" and int(np.asarray(action.get(k, 0)).reshape(-1)[0])]


def outlined_text(img: np.ndarray, s: str, origin: tuple[int, int], colour, scale: float = 0.5) -> None:
    """``s`` in ``colour`` with a 1-px black outline, drawn into ``img`` (BGR uint8) in place.

    The outline is the text's own mask grown by a pixel, not the text drawn again thicker: a Hershey font's
    advance grows with the thickness (at 0.5 a 23-character line is 171 px wide at thickness 1 and 180 px
    at 3), so a thick outline runs ahead of the letters and reads as doubled characters at the line's end.
    """
    import cv2

    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x, y = origin
    top, bottom = max(y - h - 2, 0), min(y + base + 2, img.shape[0])
    left, right = max(x - 2, 0), min(x + w + 2, img.shape[1])
    if top >= bottom or left >= right:
        return
    mask = np.zeros((bottom - top, right - left), np.uint8)
    cv2.putText(mask, s, (x - left, y - top), cv2.FONT_HERSHEY_SIMPLEX, scale, 255, 1, cv2.LINE_AA)
    outline = cv2.dilate(mask, np.ones((3, 3), np.uint8))
    band = img[top:bottom, left:right].astype(np.float32)
    band *= 1.0 - outline[..., None] / 255.0
    a = mask[..., None] / 255.0
    band = band * (1.0 - a) + np.asarray(colour, np.float32) * a
    img[top:bottom, left:right] = np.clip(np.rint(band), 0, 255).astype(np.uint8)


def annotate(pov_rgb: np.ndarray, action: dict, scripted: dict, tally: dict) -> np.ndarray:
    """A video frame (BGR): the observation with the chosen action (buttons, a camera arrow of 12 px a degree
    from the crosshair), the scripted player's choice, and the score so far."""
    import cv2

    img = cv2.cvtColor(pov_rgb, cv2.COLOR_RGB2BGR)

    def text(s, y, colour):
        outlined_text(img, s, (8, y), colour)

    pitch, yaw = np.asarray(action.get("camera", (0.0, 0.0)), np.float64).reshape(2)
    cx, cy = WIDTH // 2, HEIGHT // 2
    tip = (int(round(cx + 12 * np.clip(yaw, -15, 15))), int(round(cy + 12 * np.clip(pitch, -15, 15))))
    if tip != (cx, cy):
        cv2.arrowedLine(img, (cx, cy), tip, (0, 0, 0), 4, cv2.LINE_AA, tipLength=0.25)
        cv2.arrowedLine(img, (cx, cy), tip, (0, 255, 255), 2, cv2.LINE_AA, tipLength=0.25)
    t = tally["steps"]
    text(f"agent: {' '.join(_pressed(action)) or '-'}  camera {pitch:+.1f} {yaw:+.1f}", 20, (255, 255, 255))
    sp, sy = np.asarray(scripted["camera"], np.float64).reshape(2)
    text(f"scripted: {' '.join(_pressed(scripted)) or '-'}  camera {sp:+.1f} {sy:+.1f}", 40, (200, 200, 200))
    n = max(t, 1)
    text(f"t {t / FPS:5.1f}s  blocks {tally['blocks_broken']}  items {tally['items_collected']}  "
         f"dist {tally['distance']:.1f}  agree btn {tally['agree_b'] / n:.2f} cam {tally['agree_c'] / n:.2f}",
         HEIGHT - 40, (120, 255, 120))
    return img


# ------------------------------------------------------------------------------------------- table


def format_table(summary: dict, title: str = "") -> str:
    """The summary as a table: the agent, then each baseline, one line each (means over the episodes)."""
    head = f"{'policy':<10} {'blocks':>7} {'items':>6} {'distance':>9} {'stuck':>6} {'gui':>6} {'agree btn':>9} {'agree cam':>9}"
    lines = [title] if title else []
    lines.append(head)
    rows = [("agent", summary["agent"])] + [(b, summary["baselines"][b]) for b in BASELINES]
    for name, s in rows:
        lines.append(score_line(name, s, 10))
    return "\n".join(lines)


def score_line(name: str, s: dict, width: int) -> str:
    return (f"{name:<{width}} {s['blocks_broken']:>7.2f} {s['items_collected']:>6.2f} {s['distance']:>9.1f} "
            f"{s['stuck_fraction']:>6.3f} {s['gui_fraction']:>6.3f} {s['agreement_buttons']:>9.3f} "
            f"{s['agreement_camera']:>9.3f}")


def _is_agent(run: dict) -> bool:
    """A grid's run whose agent is played: not an ablation (its input is withheld: not an agent to ship), and not
    one on the truth backbone (it reads the recording's simulation, not frames: nothing to play online with)."""
    return run.get("ablation", "none") == "none" and run.get("backbone") != "truth"


class Stopped(Exception):
    """Rollouts ended by their ``stop`` event (Ctrl-C, or an error elsewhere in the grid)."""


class OnlinePlayer:
    """The online column of a grid (``train.py --rollouts N``), played beside the training.

    :meth:`add` a finished run's record (ablations are skipped): its agent
    plays in a background thread while the grid trains its next run. A rollout is mostly one core's
    Python (the world, the resize, one small program a step), which the train step, compute-bound on
    two cores, leaves room for: on the 2-core AMD EPYC one transformer run and three runs' rollouts took
    9.8 s side by side against 11.8-12.7 s one after the other. The scores are the same numbers either way
    (each world and sampler is seeded by the episode; ``tests/test_train_cli.py``). :meth:`table` waits for
    them, puts each run's ``rollouts`` into the grid's ``summary.json`` (its rollout summary without
    ``per_episode``, and where that summary is) and returns the table of val CE and MAE beside the online
    scores. :meth:`close` (also on leaving a ``with`` block) stops a rollout at its next step and waits
    for the thread, so that Ctrl-C ends the process at once and no rollout runs on beside an error.
    """

    def __init__(self, grid_dir, episodes: int, frames: int, seed: int = DEFAULT_SEED,
                 temperature: float | None = 1.0, log=print):
        import queue
        import threading

        self.grid_dir, self.episodes, self.frames = Path(grid_dir), episodes, frames
        self.seed, self.temperature, self.log = seed, temperature, log
        self.results: dict[str, dict] = {}
        self.error: BaseException | None = None
        self._todo: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="jaxadapter-rollouts", daemon=True)
        self._thread.start()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def add(self, run: dict) -> None:
        if self.error is not None:  # the rollouts of an earlier run failed: say so now, not after the grid
            raise self.error
        if _is_agent(run):
            self._todo.put(run)

    def _work(self) -> None:
        shared: dict = {}
        while (run := self._todo.get()) is not None:
            if self.error is not None or self._stop.is_set():
                continue
            try:
                self.results[run["name"]] = run_rollouts(self._run_dir(run), self.episodes, self.frames, self.seed,
                                                         self.temperature, log=self.log, shared=shared, stop=self._stop)
            except Stopped:
                pass
            except BaseException as e:  # raised again in the main thread, by add() or table()
                self.error = e

    def _run_dir(self, run: dict) -> Path:
        return Path(run.get("run_dir") or self.grid_dir / run["name"])

    def close(self) -> None:
        self._stop.set()
        self._finish()

    def _finish(self) -> None:
        if self._thread.is_alive():
            self._todo.put(None)
            self._thread.join()

    def table(self, summary: dict) -> str:
        self._finish()
        if self.error is not None:
            raise self.error
        played = [r for r in summary["runs"] if _is_agent(r)]
        for r in played:
            r["rollouts"] = {k: v for k, v in self.results[r["name"]].items() if k != "per_episode"}
            r["rollouts"]["temperature"] = self.temperature
            r["rollouts"]["summary"] = str(self._run_dir(r) / ROLLOUTS / "summary.json")
        atomic_write_json(self.grid_dir / "summary.json", summary)
        how = "argmax" if self.temperature is None else f"sampled at temperature {self.temperature:g}"
        head = (f"{'run':<24} {'val CE':>8} {'val MAE':>8} {'blocks':>7} {'items':>6} {'distance':>9} {'stuck':>6} "
                f"{'gui':>6} {'agree btn':>9} {'agree cam':>9}")
        lines = [f"online: {self.episodes} x {self.frames} steps in held-out synthetic worlds (seeds {self.seed}.."
                 f"{self.seed + self.episodes - 1}), agents {how}", head]
        for r in played:
            last = r["epochs"][-1] if r.get("epochs") else {}
            ce, mae = last.get("val_ce"), last.get("val_mae")
            cells = f"{_num(ce, 4):>8} {_num(mae, 4):>8}"
            lines.append(f"{r['name']:<24} {cells}" + score_line("", r["rollouts"]["agent"], 0))
        if played:
            base = played[0]["rollouts"]["baselines"]  # the same worlds for every run
            for b in BASELINES:
                lines.append(f"{'baseline: ' + b:<24} {'':>8} {'':>8}" + score_line("", base[b], 0))
        return "\n".join(lines)


def _num(v, digits: int) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


# ------------------------------------------------------------------------------------- command line


def main(argv=None) -> int:
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    return run(lambda: _main(args))


def _main(args) -> int:
    t0 = time.perf_counter()
    summary = run_rollouts(args.run, args.episodes, args.frames, args.seed, args.temperature, args.video, args.backbone,
                           out_dir=args.out)
    seeds = f"seeds {args.seed}..{args.seed + args.episodes - 1}"
    print()
    print(format_table(summary, f"rollouts of {args.run} ({args.episodes} x {args.frames} steps, {seeds}):"))
    print(f"summary: {(args.out or args.run / ROLLOUTS) / 'summary.json'}  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["SCORES", "AgentPolicy", "NullPolicy", "OnlinePlayer", "RandomPolicy", "ScriptedPolicy", "Stopped",
           "format_table", "label_classes", "main", "play", "policy_classes", "run_rollouts", "training_prior"]
