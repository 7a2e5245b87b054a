"""jaxadapter.distributed: the process group's flags, the data mesh, and data-parallel training equal to one device.

Several devices are faked on the CPU (``XLA_FLAGS=--xla_force_host_platform_device_count=4``), which only
takes effect before JAX starts, so those runs happen in subprocesses; the reference runs the same script
on one device.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter import distributed
from jaxadapter.distributed import DistributedError

REPO = Path(__file__).resolve().parents[1]
# LLVM's optimisation of the compiled code is most of these runs' CPU time: at the default level a training process
# here spends about 10 of its 13 CPU-seconds compiling, 6 of them on the train step, which compiles in 2-3 at level 0.
# Every run that is compared, the one-device reference included, compiles at the same level, and the programs (the
# sharded step, its collectives, the evaluation) are the same HLO, so the runs must still agree to the same tolerances.
QUICK_COMPILE = "--xla_backend_optimization_level=0"


def env_with(devices: int | None = None, **extra) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if "force_host_platform_device_count" not in f and "backend_optimization_level" not in f]
    flags.append(QUICK_COMPILE)
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    # every program into the session's compilation cache (conftest.py), not only those that took a second to compile:
    # the later runs load the init and random-draw programs, and the resumed group its steps, instead of compiling them
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    env.update(extra)
    return env


# ------------------------------------------------------------------------------------ flags, mesh


def test_flags_must_come_together_and_make_sense():
    with pytest.raises(DistributedError, match="--num-processes, --process-id missing"):
        distributed.initialize("localhost:1234")
    with pytest.raises(DistributedError, match="--coordinator missing"):
        distributed.initialize(None, 2, 0)
    with pytest.raises(DistributedError, match="expected HOST:PORT"):
        distributed.initialize("localhost", 2, 0)
    with pytest.raises(DistributedError, match="need 0 <= I < N"):
        distributed.initialize("localhost:1234", 2, 2)
    # One process asked for, or none and no cluster manager: nothing to join.
    assert distributed.initialize("localhost:1234", 1, 0) == distributed.processes()
    assert distributed.initialize(environ={}).count == 1 and not jax.distributed.is_initialized()


def test_cluster_managers_are_detected_from_their_environment():
    assert distributed.cluster_detected({}) is None
    assert distributed.cluster_detected({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"}) == "slurm"
    assert distributed.cluster_detected({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None  # one task: one process
    assert distributed.cluster_detected({"OMPI_COMM_WORLD_SIZE": "2"}) == "openmpi"
    assert distributed.cluster_detected({"OMPI_COMM_WORLD_SIZE": "1"}) is None


def test_one_device_mesh_holds_every_row():
    mesh = distributed.data_mesh()
    assert mesh.axis_names == ("data",) and mesh.size == jax.device_count()
    assert distributed.local_rows(mesh, 12) == slice(0, 12)
    batch = distributed.put_batch({"x": np.arange(12.0).reshape(12, 1)}, mesh, 12)
    np.testing.assert_array_equal(np.asarray(batch["x"])[:, 0], np.arange(12.0))


# ------------------------------------------------------------------------- data parallel = one device


TRAIN_SCRIPT = textwrap.dedent(
    """
    import json, os, signal, sys
    import jax
    from jaxadapter import distributed
    from jaxadapter.training import adapters, loop
    from tests.test_training import make_standin


    def every_process_writes_the_compilation_cache():
        # JAX writes its persistent compilation cache (the test session's, JAX_COMPILATION_CACHE_DIR) from process 0
        # only, and on the CPU process 1's programs have keys of their own (their device assignment): without this
        # the resumed process 1 compiles its steps a second time. A JAX without these internals just compiles.
        try:
            from jax._src import compiler, distributed as jax_distributed
            write = compiler._cache_write
        except (ImportError, AttributeError):
            return
        if not hasattr(jax_distributed.global_state, "process_id"):
            return

        def write_as_process_0(*args, **kwargs):
            state = jax_distributed.global_state
            index, state.process_id = state.process_id, 0
            try:
                return write(*args, **kwargs)
            finally:
                state.process_id = index

        compiler._cache_write = write_as_process_0


    if len(sys.argv) > 2:  # --coordinator HOST:PORT N I: one of several processes
        distributed.initialize(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
        every_process_writes_the_compilation_cache()
    out, devices = sys.argv[1], jax.device_count()
    # 165 training windows (10 steps of 16 an epoch), 33 validation windows (3 evaluation batches, the last padded)
    cache = make_standin(n_episodes=6, length=40, dim=16, seed=3)
    # the FiLM adapter, small: its step compiles in about two thirds of the transformer's time, in every process
    acfg = adapters.FilmAdapterConfig(feature_dim=16, window=8, width=16, hidden=16, depth=1, context=16)
    cfg = loop.TrainConfig(acfg, data=loop.DataConfig(batch=16, eval_batch=16), epochs=2, seed=5, log_every=1)
    result = {"devices": devices}
    try:
        if devices == 4:
            loop.train(cache, out + "-bad", loop.TrainConfig(acfg, data=loop.DataConfig(batch=10), epochs=1),
                       log=lambda *a: None)
    except distributed.DistributedError as e:
        result["bad_batch"] = str(e)
    die = os.environ.get("DIE_AFTER_EPOCH")  # this process dies (SIGKILL) right after that epoch's line

    def log(message):
        if die and f"] epoch {die}/" in message:
            os.kill(os.getpid(), signal.SIGKILL)

    with distributed.stop_if_lost():
        # no curves.png (matplotlib's import and a figure per run): the runs are compared by their metrics
        record = loop.train(cache, out, cfg, resume=bool(os.environ.get("RESUME")), log=log, last_curves=False)
    result["process"] = jax.process_index()
    result["epochs"] = record["epochs"]
    print("RESULT " + json.dumps(result))
    """
)


def _same_epochs(got: dict, want: dict, rtol: float) -> None:
    """val CE and MAE of every epoch within ``rtol`` (relative)."""
    assert [e["epoch"] for e in got["epochs"]] == [e["epoch"] for e in want["epochs"]] == [1, 2]
    for g, w in zip(got["epochs"], want["epochs"]):
        for k in ("val_ce", "val_mae"):
            assert abs(g[k] - w[k]) <= rtol * abs(w[k]), (k, g[k], w[k])


def _result(stdout: str) -> dict:
    return json.loads(next(line for line in stdout.splitlines() if line.startswith("RESULT "))[7:])


def _losses(run: Path) -> list[float]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r["kind"] == "train"]


def _train(tmp_path: Path, devices: int | None) -> tuple[dict, list[float]]:
    script = tmp_path / "train_dp.py"
    script.write_text(TRAIN_SCRIPT)
    run = tmp_path / f"run-{devices or 1}"
    p = subprocess.run([sys.executable, str(script), str(run)], env=env_with(devices), capture_output=True, text=True,
                       timeout=300, cwd=REPO)
    assert p.returncode == 0, p.stderr[-3000:]
    return _result(p.stdout), _losses(run)


@pytest.fixture(scope="module")
def one_device(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("one-device"), None)


def test_four_devices_train_as_one(tmp_path, one_device):
    one, losses_1 = one_device
    four, losses_4 = _train(tmp_path, 4)
    assert one["devices"] == 1 and four["devices"] == 4
    assert "bad_batch" not in one
    assert "--batch 10 does not split over the 4 devices" in four["bad_batch"]
    assert len(losses_1) == len(losses_4) >= 10
    rel = np.abs(np.subtract(losses_4, losses_1)) / np.abs(losses_1)
    assert rel[:5].max() <= 1e-5, rel
    _same_epochs(four, one, 1e-4)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _group(script: Path, args: list[str], envs: list[dict]) -> list[subprocess.Popen]:
    """One process per ``envs`` entry, ``script ARGS HOST:PORT N I``: a group on localhost."""
    port = _free_port()
    return [subprocess.Popen([sys.executable, str(script), *args, f"127.0.0.1:{port}", str(len(envs)), str(i)],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
            for i, env in enumerate(envs)]


def _finish(procs: list[subprocess.Popen], timeout: float = 300) -> list[tuple[str, str]]:
    try:
        return [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def test_two_processes_train_as_one_and_resume_after_one_is_killed(tmp_path, one_device):
    """Two processes on localhost (jax.distributed, CPU collectives over gloo), one device each, each gathering
    half of every batch. Process 1 dies (SIGKILL) right after epoch 1; process 0 meets the loss in the next
    step's collective and ends with one line. Both started again with ``resume`` finish the run, and the run
    is the uninterrupted one-device run: the same losses step by step, the same val CE and MAE."""
    one, losses_1 = one_device
    script = tmp_path / "train_dp.py"
    script.write_text(TRAIN_SCRIPT)
    run = tmp_path / "run"
    procs = _group(script, [str(run)], [env_with(), env_with(DIE_AFTER_EPOCH="1")])
    deadline, died = time.monotonic() + 300, None
    while procs[0].poll() is None and time.monotonic() < deadline:
        if died is None and procs[1].poll() is not None:
            died = time.monotonic()
        time.sleep(0.1)
    ended = time.monotonic()
    if died is None and procs[1].poll() is not None:  # both ended within one poll: process 0 noticed at once
        died = ended
    (_, err), _ = _finish(procs, timeout=10)
    assert procs[1].returncode == -signal.SIGKILL and died is not None
    assert procs[0].returncode == 2 and ended - died < 60, (procs[0].returncode, ended - died, err[-2000:])
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: process 0 of 2 stops: the process group failed in a computation across processes")
    assert "another process has most likely died" in last and "--resume" in last and "Traceback" not in err
    assert [json.loads(x)["epoch"] for x in (run / "metrics.jsonl").read_text().splitlines()
            if json.loads(x)["kind"] == "epoch"] == [1]

    procs = _group(script, [str(run)], [env_with(RESUME="1"), env_with(RESUME="1")])
    outs = _finish(procs)
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    results = [_result(o[0]) for o in outs]
    assert [r["devices"] for r in results] == [2, 2] and [r["process"] for r in results] == [0, 1]
    losses_2 = _losses(run)  # written by process 0 alone: one record per step, not two
    assert len(losses_2) == len(losses_1)
    rel = np.abs(np.subtract(losses_2, losses_1)) / np.abs(losses_1)
    assert rel[:5].max() <= 1e-5 and rel.max() <= 1e-4, rel
    for r in results:
        _same_epochs(r, one, 1e-4)


WAIT_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from jaxadapter import distributed

    distributed.initialize(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), heartbeat_timeout_s=3)
    print("READY", flush=True)
    time.sleep(float(sys.argv[1].split(",")[int(sys.argv[4])]))  # seconds, per process
    """
)


def test_a_lost_process_outside_a_collective_is_noticed_within_the_timeout(tmp_path):
    """Nobody waits in a collective: the watch over the coordination service notices the killed process within
    its timeout (3 s here) and ends the other with one line. A process that just ends first is not lost."""
    script = tmp_path / "wait.py"
    script.write_text(WAIT_SCRIPT)
    killed = _group(script, ["120,120"], [env_with(), env_with()])
    finished = _group(script, ["5,0"], [env_with(), env_with()])  # process 1 ends normally long before process 0
    for p in killed:
        assert p.stdout.readline().strip() == "READY"
    t0 = time.monotonic()
    killed[1].kill()
    (_, err), _ = _finish(killed, timeout=60)
    assert killed[0].returncode == 2 and time.monotonic() - t0 < 20, (killed[0].returncode, err[-2000:])
    assert err.strip().splitlines()[-1] == (
        "error: process 0 of 2 stops: the process group lost process 1: no sign of life for 3 s (it died, hangs, or "
        "its host is unreachable); start every process again with the same command (train.py: add --resume) to "
        "continue")
    outs = _finish(finished, timeout=120)
    assert [p.returncode for p in finished] == [0, 0], [o[1][-2000:] for o in outs]
