"""jaxadapter.distributed: the process group's flags, the data mesh, and data-parallel training equal to one device.

Several devices are faked on the CPU (``XLA_FLAGS=--xla_force_host_platform_device_count=4``), which only
takes effect before JAX starts, so those runs happen in subprocesses; the reference runs the same script
on one device.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxadapter import distributed
from jaxadapter.distributed import DistributedError

REPO = Path(__file__).resolve().parents[1]


def env_with(devices: int | None = None, **extra) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    if devices:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    env["XLA_FLAGS"] = " ".join(flags)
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
    import json, sys
    import jax
    from jaxadapter import distributed
    from jaxadapter.training import adapters, loop
    from tests.test_training import make_standin

    if len(sys.argv) > 2:  # --coordinator HOST:PORT N I: one of several processes
        distributed.initialize(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    out, devices = sys.argv[1], jax.device_count()
    cache = make_standin(n_episodes=6, length=60, dim=16, seed=3)
    acfg = adapters.TransformerAdapterConfig(feature_dim=16, window=8, width=32, depth=1, heads=2)
    cfg = loop.TrainConfig(acfg, data=loop.DataConfig(batch=16, eval_batch=36), epochs=1, seed=5, log_every=1)
    result = {"devices": devices}
    try:
        if devices == 4:
            loop.train(cache, out + "-bad", loop.TrainConfig(acfg, data=loop.DataConfig(batch=10), epochs=1),
                       log=lambda *a: None)
    except distributed.DistributedError as e:
        result["bad_batch"] = str(e)
    record = loop.train(cache, out, cfg, log=lambda *a: None)
    result["process"] = jax.process_index()
    result["val_ce"] = record["epochs"][-1]["val_ce"]
    result["val_mae"] = record["epochs"][-1]["val_mae"]
    print("RESULT " + json.dumps(result))
    """
)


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
    assert abs(four["val_ce"] - one["val_ce"]) / abs(one["val_ce"]) <= 1e-4
    assert abs(four["val_mae"] - one["val_mae"]) / abs(one["val_mae"]) <= 1e-4


def test_two_processes_train_as_one(tmp_path, one_device):
    """Two processes on localhost (jax.distributed, CPU collectives over gloo), one device each: each gathers
    half of every batch, and the run is the one-device run; only process 0 writes the run folder."""
    import socket

    one, losses_1 = one_device
    script = tmp_path / "train_dp.py"
    script.write_text(TRAIN_SCRIPT)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = tmp_path / "run-2proc"
    procs = [subprocess.Popen([sys.executable, str(script), str(run), f"127.0.0.1:{port}", "2", str(i)], env=env_with(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO) for i in range(2)]
    try:
        outs = [p.communicate(timeout=300) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    results = [_result(o[0]) for o in outs]
    assert [r["devices"] for r in results] == [2, 2] and [r["process"] for r in results] == [0, 1]
    losses_2 = _losses(run)  # written by process 0 alone: one record per step, not two
    assert len(losses_2) == len(losses_1)
    rel = np.abs(np.subtract(losses_2, losses_1)) / np.abs(losses_1)
    assert rel[:5].max() <= 1e-5, rel
    for r in results:
        assert abs(r["val_ce"] - one["val_ce"]) / abs(one["val_ce"]) <= 1e-4
