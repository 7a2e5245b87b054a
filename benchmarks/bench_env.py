"""Speed of the synthetic environment without an agent: steps per second of :class:`SyntheticEnv`.

    python benchmarks/bench_env.py [--frames 600] [--episodes 3] [--one-core]

Prints steps (= frames) per second for ``SyntheticEnv.step`` driven by the scripted player's own actions
(``env.scripted_action``: the recorded episodes, so the world is busy: walking, turning, breaking, the
GUI) and by the null action, and for the recorder's loop without mp4 encoding
(:func:`simulate_episode`, which renders the same frames) for comparison. Every step raycasts, renders
the 640x360 frame, lets the scripted player decide and builds the observation (RGB, cursor, inventory).
The target is >= 200 steps/s, so that a rollout's time is the agent's. The load average is printed with
the numbers (the machine may be shared).

``--one-core`` pins the process to one CPU (``os.sched_setaffinity``) and sets OpenCV to one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from jaxadapter import actions as A  # noqa: E402
from jaxadapter.data import synthetic as S  # noqa: E402
from jaxadapter.data.env import SyntheticEnv  # noqa: E402


def _steps_per_s(episodes: int, frames: int, scripted: bool) -> float:
    null = {k: 0 for k in A.ENV_KEYS} | {"camera": np.zeros(2)}
    t = time.perf_counter()
    for s in range(episodes):
        env = SyntheticEnv(seed=1000 + s, episode_frames=frames)
        env.reset()
        done = False
        while not done:
            _, _, done, _ = env.step(env.scripted_action if scripted else null)
    return episodes * frames / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--one-core", action="store_true")
    args = ap.parse_args(argv)
    import cv2

    if args.one_core:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
        cv2.setNumThreads(1)
    print(f"cpus {len(os.sched_getaffinity(0))}, cv2 threads {cv2.getNumThreads()}, {args.episodes} x {args.frames} steps, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    for kind in range(3):  # the shared assets are built once per process, outside the timings
        S._atlas(kind)
    _steps_per_s(1, 5, True)

    n = args.episodes * args.frames
    t = time.perf_counter()
    for s in range(args.episodes):
        for _ in S.simulate_episode(1000 + s, 0, args.frames):
            pass
    print(f"recorder loop (render, no encode) {n / (time.perf_counter() - t):8.1f} frames/s")
    print(f"env.step, scripted actions        {_steps_per_s(args.episodes, args.frames, True):8.1f} steps/s")
    print(f"env.step, null actions            {_steps_per_s(args.episodes, args.frames, False):8.1f} steps/s")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
