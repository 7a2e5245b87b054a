"""Devices and hosts, on JAX's own runtime: the process group, the data mesh, and how batches are placed.

Training is data-parallel over every device JAX sees (all hosts together): a 1-D mesh with one axis,
``"data"``; each batch is split along it, parameters and optimiser state are replicated, and the one
jitted step is compiled for those shardings, so XLA inserts the collective that averages the gradients
(no hand-written all-reduce, no ``pmap``). On one device this is the single-device step.

Several processes (one per host, or one per GPU) join one group with :func:`initialize`: from
``--coordinator HOST:PORT --num-processes N --process-id I`` (handed to ``jax.distributed.initialize``),
or, with none of them, by ``jax.distributed.initialize()``'s own detection where a cluster manager it
knows has started the processes (SLURM with more than one task, Open MPI with more than one rank). Each
process then holds only its part of every batch (:func:`local_rows`): the rows its devices keep, and
:func:`put_batch` assembles the global array from those parts without moving data between hosts.

A process that dies ends the others with one ``error:`` line instead of a hang or XLA's abort: at once
when they next meet it in a collective (:func:`stop_if_lost` around a command's work), else within
``heartbeat_timeout_s`` by a watch over the coordination service's key-value store (:func:`_start_watch`).
A process that never arrives makes :func:`initialize` fail after ``init_timeout_s`` seconds.

Imports nothing of the package but the leaves :mod:`jaxadapter.errors` and :mod:`jaxadapter.args`.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import dataclasses
import os
import sys
import threading
import time

import jax
import jax.extend.backend
import numpy as np
from jax._src import distributed as _jax_distributed  # the runtime client jax.distributed made (no public handle)
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .args import add_distributed_arguments
from .errors import DistributedError

AXIS = "data"
INIT_TIMEOUT_S = 120  # a process that never joins: the others give up after this
HEARTBEAT_TIMEOUT_S = 30  # a process that stops answering: the others stop after about this
EXIT_LOST = 2  # as every command's error exit (jaxadapter.cli)


# ------------------------------------------------------------------------------------ process group


@dataclasses.dataclass(frozen=True)
class Processes:
    """Where this process stands: ``index`` of ``count`` processes, with ``local_devices`` of ``devices``."""

    index: int
    count: int
    local_devices: int
    devices: int

    @property
    def main(self) -> bool:
        """Process 0: the one that writes checkpoints, metrics, plots and summaries."""
        return self.index == 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every distributed command takes (see :func:`initialize`), checked as argparse reads them."""
    add_distributed_arguments(parser)


def cluster_detected(environ=None) -> str | None:
    """The cluster manager that started this process as one of several, if ``jax.distributed`` knows it.

    SLURM (``SLURM_JOB_ID`` with ``SLURM_NTASKS`` > 1) and Open MPI (``OMPI_COMM_WORLD_SIZE`` > 1); a job
    of one task is one process and needs no group.
    """
    env = os.environ if environ is None else environ
    if "SLURM_JOB_ID" in env and _int(env.get("SLURM_NTASKS") or env.get("SLURM_NPROCS")) > 1:
        return "slurm"
    if _int(env.get("OMPI_COMM_WORLD_SIZE")) > 1:
        return "openmpi"
    return None


def _int(v) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return 0


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, environ=None, init_timeout_s: int = INIT_TIMEOUT_S,
               heartbeat_timeout_s: int = HEARTBEAT_TIMEOUT_S) -> Processes:
    """Join the process group if one is asked for (the flags) or set up by a cluster manager; else nothing.

    Must run before anything touches a device. ``coordinator`` ``HOST:PORT`` needs ``num_processes`` and
    ``process_id`` with it (raising :class:`DistributedError` naming what is missing or wrong).
    """
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise DistributedError(f"{', '.join(missing)} missing: give --coordinator, --num-processes and "
                                   "--process-id together (or none, under SLURM / Open MPI)")
        host, _, port = coordinator.rpartition(":")
        if not host or not port.isdigit():
            raise DistributedError(f"--coordinator {coordinator!r}: expected HOST:PORT, e.g. 10.0.0.1:1234")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise DistributedError(f"--process-id {process_id} --num-processes {num_processes}: need 0 <= I < N")
        if num_processes > 1:
            _join(dict(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id),
                  init_timeout_s, heartbeat_timeout_s, f"coordinator {coordinator}")
    elif (manager := cluster_detected(environ)) is not None:
        _join({}, init_timeout_s, heartbeat_timeout_s, f"the {manager} job's coordinator")
    return processes()


def _join(kwargs: dict, init_timeout_s: int, heartbeat_timeout_s: int, where: str) -> None:
    if jax.distributed.is_initialized():
        return
    # CPU collectives across processes need an implementation (gloo comes with jaxlib); GPUs and TPUs
    # ignore this setting. Asking the backend first would start it, and it must not start before this.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if not jax.live_arrays():
        # Something may have started the backend already (asked jax.default_backend(), say); with no array
        # made yet the client can be dropped, and must be, for jax.distributed.initialize to start it again
        # as part of the group.
        jax.extend.backend.clear_backends()
    try:
        # JAX's own heartbeat is set longer than the watch below, which therefore sees a lost process first:
        # XLA's reaction to one is an abort with a C++ stack trace (exit 134) that Python cannot intercept.
        jax.distributed.initialize(initialization_timeout=init_timeout_s,
                                   heartbeat_timeout_seconds=2 * heartbeat_timeout_s + 10, **kwargs)
    except (RuntimeError, ValueError) as e:  # jaxlib's XlaRuntimeError is a RuntimeError
        raise DistributedError(f"cannot join the process group at {where} within {init_timeout_s} s: "
                               f"{_first_line(e)}") from None
    _start_watch(heartbeat_timeout_s)


# ------------------------------------------------------------------------------------- lost processes

_ALIVE = "jaxadapter/alive/"  # key-value directory of the coordination service: one counter per process
_DONE = "done"
RESUME_HINT = "start every process again with the same command (train.py: add --resume) to continue"


def _start_watch(timeout_s: float, interval_s: float = 1.0) -> None:
    """Watch the other processes of the group from a daemon thread; stop this one when one is lost.

    Every ``interval_s`` each process bumps its counter under ``jaxadapter/alive/`` in the coordination
    service's key-value store (the service process 0 runs) and reads the others'. A counter that has not
    moved for ``timeout_s`` (that process died, or hangs) or a store that does not answer (process 0
    died) ends this process with one line (:func:`stop_lost`). A process that ends normally marks itself
    done at exit, so the ones still finishing do not take it for lost.
    """
    client = getattr(_jax_distributed.global_state, "client", None)
    if client is None:
        return
    me, count = jax.process_index(), jax.process_count()
    stop = threading.Event()
    watch = threading.Thread(target=_watch, args=(client, me, count, timeout_s, interval_s, stop),
                             name="jaxadapter-peers", daemon=True)
    watch.start()
    atexit.register(_end_watch, client, me, stop, watch)  # runs before JAX's own shutdown (registered earlier)


def _end_watch(client, me: int, stop: threading.Event, watch: threading.Thread) -> None:
    """At a normal exit: stop watching before JAX shuts the client down (a call on a client being shut down
    aborts the process), then mark this process done for the others."""
    stop.set()
    watch.join(timeout=10)
    try:
        client.key_value_set(f"{_ALIVE}{me}", _DONE, allow_overwrite=True)
    except Exception:  # the coordinator is gone already: nobody is left to tell
        pass


def _watch(client, me: int, count: int, timeout_s: float, interval_s: float, stop: threading.Event) -> None:
    seen: dict[int, tuple[str | None, float]] = {}  # process -> (its counter, when it last moved)
    beat = 0
    while not stop.is_set():
        beat += 1
        try:
            client.key_value_set(f"{_ALIVE}{me}", str(beat), allow_overwrite=True)
            values = {k.rsplit("/", 1)[-1]: v for k, v in client.key_value_dir_get(_ALIVE)}
        except Exception as e:  # the service is process 0's: it is gone, or its host unreachable
            if stop.is_set():  # this process is ending anyway
                return
            stop_lost(f"lost process 0, the coordinator ({_first_line(e)})")
        now = time.monotonic()
        for p in range(count):
            value = values.get(str(p))
            if p == me or value == _DONE:
                continue
            if p not in seen or seen[p][0] != value:
                seen[p] = (value, now)
            elif now - seen[p][1] > timeout_s and not stop.is_set():
                stop_lost(f"lost process {p}: no sign of life for {timeout_s:g} s (it died, hangs, or its host is "
                          "unreachable)")
        stop.wait(interval_s)


def stop_lost(what: str) -> None:
    """End this process at once with one ``error:`` line saying what the group lost (exit 2).

    Called from the watching thread while the main thread may wait in a collective that never completes,
    or from :func:`stop_if_lost` with a collective's error; ``os._exit`` skips JAX's exit-time shutdown,
    which would wait for the lost process. Nothing finished is lost: the run folder holds the checkpoint
    of the last finished epoch (written atomically), a cache every finished episode.
    """
    line = f"error: process {jax.process_index()} of {jax.process_count()} stops: the process group {what}; {RESUME_HINT}\n"
    for stream, text in ((sys.stdout, ""), (sys.stderr, line)):
        try:
            stream.write(text)
            stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nothing more can be said there
            pass
    os._exit(EXIT_LOST)


@contextlib.contextmanager
def stop_if_lost():
    """Around a command's work: with several processes, a failed computation (a collective whose peer died:
    ``Gloo all-reduce failed ... Connection closed by peer``) ends this process with :func:`stop_lost`'s
    line instead of a traceback and a hung exit."""
    try:
        yield
    except jax.errors.JaxRuntimeError as e:
        if jax.process_count() > 1:
            stop_lost(f"failed in a computation across processes ({_first_line(e)}): another process has most "
                      "likely died")
        raise


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:300] if text else type(e).__name__


def processes() -> Processes:
    return Processes(jax.process_index(), jax.process_count(), jax.local_device_count(), jax.device_count())


def is_main() -> bool:
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process has got here (nothing to wait for with one process). A process that died
    makes the others fail here within the heartbeat timeout instead of waiting for ever."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils  # only needed, and only imported, with several processes

        multihost_utils.sync_global_devices(name)


def process_shard(shard: tuple[int, int], procs: Processes | None = None) -> tuple[int, int]:
    """``--shard i/n`` dealt further to the processes: process ``p`` of ``P`` takes every P-th episode of
    shard i/n, which is shard ``(i + n*p) / (n*P)`` of the sorted list, by the same rule."""
    procs = procs or processes()
    i, n = shard
    return i + n * procs.index, n * procs.count


# ------------------------------------------------------------------------------------------ mesh


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over ``devices`` (default: every device of every process, in
    ``jax.devices()`` order, so each process's devices are neighbours and hold neighbouring rows)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices, dtype=object), (AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over ``"data"``, the rest whole."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def check_batch(batch: int, mesh: Mesh, what: str = "--batch") -> None:
    """The global batch must split evenly over the devices (raises :class:`DistributedError` naming both)."""
    n = mesh.size
    if batch % n:
        lo, hi = (batch // n) * n, -(-batch // n) * n
        raise DistributedError(f"{what} {batch} does not split over the {n} devices of the data mesh; use a "
                               f"multiple of {n} (e.g. {hi}{f' or {lo}' if lo else ''})")


def local_rows(mesh: Mesh, global_batch: int) -> slice:
    """The rows of a global batch that this process's devices hold (all of them with one process)."""
    idx = batch_sharding(mesh).addressable_devices_indices_map((global_batch,))
    starts = sorted((s[0].start or 0, global_batch if s[0].stop is None else s[0].stop) for s in idx.values())
    lo, hi = starts[0][0], starts[-1][1]
    if hi - lo != sum(b - a for a, b in set(starts)):
        raise DistributedError("this process's devices do not hold neighbouring rows of the batch; build the mesh "
                               "from jax.devices() order")
    return slice(lo, hi)


def put_batch(local: dict, mesh: Mesh, global_batch: int) -> dict:
    """This process's rows of a batch (numpy, leading axis) -> global arrays split over ``"data"``."""
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(local, sharding)
    return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v), (global_batch, *np.shape(v)[1:]))
            for k, v in local.items()}


def replicate(tree, mesh: Mesh):
    """A pytree of host or device arrays (the same in every process) -> copies on every device of ``mesh``."""
    sharding = replicated(mesh)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree_util.tree_map(put, tree)


__all__ = [
    "AXIS",
    "DistributedError",
    "Processes",
    "add_arguments",
    "barrier",
    "batch_sharding",
    "check_batch",
    "cluster_detected",
    "data_mesh",
    "initialize",
    "is_main",
    "local_rows",
    "process_shard",
    "processes",
    "put_batch",
    "replicate",
    "replicated",
    "stop_if_lost",
    "stop_lost",
]
