"""Several processes, one result: the engine's share of the work and the host-side gathers.

A multi-process JAX program (``jax.distributed``) runs the same Python code in every
process; each sees its own *local* devices. The engine splits its work by process: the
boxes of a collection (:func:`share`) for coverings, transition matrices and box graphs,
the designs of a sweep and the lanes of an ensemble. Each process maps its share on its
local devices; the host-side results (hit flags, matrix triplets, per-box rows, sweep
tables) are then gathered with JAX's multi-host utilities, so that every process ends
with the same result. Every lane's result depends only on its own inputs (a box's test
points on its key and depth), so the result equals the one-process result exactly.

With one process every function here is the identity and no collective is called.

Starting the processes: :func:`initialize` (called by the CLI; call it first in your own
scripts) joins the processes named by ``VIBROJAX_COORDINATOR``,
``VIBROJAX_NUM_PROCESSES`` and ``VIBROJAX_PROCESS_ID`` (set by ``python -m
vibrojax.launch -n N -- COMMAND``); without them, on a cluster, ``jax.distributed``'s own
detection (SLURM, Open MPI, …) with ``cluster=True`` or ``VIBROJAX_CLUSTER=1``; else it
does nothing. On CPU the
processes exchange data through gloo.

Writing results: every process holds the result; :func:`is_writer` is true in process 0
only, which alone writes files (checkpoints, saved results).
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "CLUSTER_ENV",
    "COORDINATOR_ENV",
    "CPU_DEVICES_ENV",
    "NUM_PROCESSES_ENV",
    "PROCESS_ID_ENV",
    "block",
    "gather_any",
    "gather_concat",
    "gather_sum",
    "initialize",
    "is_writer",
    "process_count",
    "process_index",
    "share",
    "split_map",
    "sync",
    "use_cores",
]

#: Environment variables that name the processes of a run (set by ``vibrojax.launch``).
COORDINATOR_ENV = "VIBROJAX_COORDINATOR"
CLUSTER_ENV = "VIBROJAX_CLUSTER"
NUM_PROCESSES_ENV = "VIBROJAX_NUM_PROCESSES"
PROCESS_ID_ENV = "VIBROJAX_PROCESS_ID"
#: Seconds a process waits for the others (and the coordinator) before it gives up.
DEFAULT_TIMEOUT = 120


def _env_int(name: str) -> int:
    text = os.environ[name]
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{name}={text!r} is not an integer") from None


def initialize(*, cluster: bool = False, timeout: int = DEFAULT_TIMEOUT) -> bool:
    """Join the processes of a multi-process run; True if this is one (more than one
    process), False for a single process.

    With ``VIBROJAX_COORDINATOR`` (``host:port``), ``VIBROJAX_NUM_PROCESSES`` and
    ``VIBROJAX_PROCESS_ID`` set, joins them (``jax.distributed.initialize``); with
    ``cluster=True`` (or ``VIBROJAX_CLUSTER=1``) and no such variables, lets JAX detect the
    cluster (SLURM, Open MPI, …). Otherwise does nothing. Call it before any other JAX work. A coordinator that does
    not answer within ``timeout`` seconds raises RuntimeError naming its address.
    """
    if jax.distributed.is_initialized():
        return jax.process_count() > 1
    if COORDINATOR_ENV in os.environ:
        address = os.environ[COORDINATOR_ENV]
        n, rank = _env_int(NUM_PROCESSES_ENV), _env_int(PROCESS_ID_ENV)
        if n < 1 or not 0 <= rank < n:
            raise ValueError(f"process id {rank} is not in [0, {n}) "
                             f"({NUM_PROCESSES_ENV}, {PROCESS_ID_ENV})")
        if ":" not in address:
            raise ValueError(f"{COORDINATOR_ENV}={address!r} must be host:port")
        kwargs = {"coordinator_address": address, "num_processes": n, "process_id": rank}
        if rank > 0:  # JAX's runtime aborts the process on a missing coordinator: ask first
            _wait_for_coordinator(address, timeout)
    elif cluster or os.environ.get(CLUSTER_ENV) == "1":
        address, kwargs = "the cluster's coordinator", {}
    else:
        return False
    # CPU devices exchange data through gloo (the setting does not touch other backends;
    # reading the backend here would initialise it too early)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(initialization_timeout=int(timeout), **kwargs)
    except Exception as e:  # the runtime raises XlaRuntimeError / RuntimeError subclasses
        raise RuntimeError(
            f"vibrojax.distributed: could not join the run through {address} within "
            f"{timeout} s: {e}"
        ) from e
    return jax.process_count() > 1


#: Environment variable that overrides `use_cores`'s default number of CPU devices.
CPU_DEVICES_ENV = "VIBROJAX_CPU_DEVICES"


def use_cores(n: int | None = None) -> int | None:
    """Give this process ``n`` JAX CPU devices (default: ``VIBROJAX_CPU_DEVICES``, else
    the cores it may run on, divided among the processes of a multi-process run), so
    that the engine, which shards every chunk of test points over the local devices,
    keeps one chunk of the impact map per core. Returns ``n``, or None when it came too
    late (below).

    XLA spreads one large computation over the cores itself, but a computation on a cache-
    sized chunk (the impact map runs in chunks, `vibrojax.models.free_mass.CHUNK`) runs
    on about one; one device per core is what keeps them all busy (benchmarks/bench.py:
    the drill's map ~2.3x on two cores). Computations not sharded run on the first
    device as before.

    Must come before JAX runs anything (it sets ``jax_num_cpu_devices``; it does not start
    the backend itself, so `initialize` may follow); once the backend is up it changes
    nothing. Other backends (GPU) are not touched.
    """
    if n is None:
        if CPU_DEVICES_ENV in os.environ:
            n = _env_int(CPU_DEVICES_ENV)
        else:
            cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
            procs = _env_int(NUM_PROCESSES_ENV) if NUM_PROCESSES_ENV in os.environ else 1
            n = max(1, (cores or 1) // max(1, procs))
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"use_cores: n must be a positive integer, got {n!r}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already initialised
        return None
    return n


def _wait_for_coordinator(address: str, timeout: float) -> None:
    """Return once a TCP connection to ``host:port`` succeeds; RuntimeError naming the
    address after ``timeout`` seconds of refused or failing attempts."""
    host, _, port = address.rpartition(":")
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection((host, int(port)), timeout=1.0):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise RuntimeError(
                    f"vibrojax.distributed: no coordinator answers at {address} within "
                    f"{timeout} s ({e}); is process 0 running, and is the address right?"
                ) from None
            time.sleep(0.2)


def process_count() -> int:
    """Number of processes of the run (1 without ``jax.distributed``)."""
    return jax.process_count()


def process_index() -> int:
    """This process's index in ``[0, process_count())``."""
    return jax.process_index()


def is_writer() -> bool:
    """Whether this process writes files (process 0)."""
    return jax.process_index() == 0


def block(n: int, p: int, r: int) -> slice:
    """Block ``r`` of ``n`` items split into ``p`` contiguous blocks, ``[r n / p, (r + 1) n /
    p)``: the blocks tile ``range(n)`` in order and differ in size by at most one (any
    ``n``, also ``n < p``: then some are empty)."""
    return slice(r * n // p, (r + 1) * n // p)


def share(n: int) -> slice:
    """This process's block of ``n`` items (:func:`block` of the process index)."""
    return block(n, jax.process_count(), jax.process_index())


def _allgather(x: np.ndarray) -> np.ndarray:
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=False))


def gather_concat(x: np.ndarray) -> np.ndarray:
    """The processes' arrays concatenated along axis 0 in process order (their lengths may
    differ; the other dimensions and the dtype must agree)."""
    x = np.asarray(x)
    if jax.process_count() == 1:
        return x
    sizes = _allgather(np.asarray([x.shape[0]], np.int64))[:, 0]
    top = int(sizes.max())
    padded = np.zeros((max(top, 1),) + x.shape[1:], x.dtype)
    padded[: x.shape[0]] = x
    parts = _allgather(padded)
    return np.concatenate([parts[i, : sizes[i]] for i in range(len(sizes))], axis=0)


def gather_sum(x: np.ndarray) -> np.ndarray:
    """The sum over processes of equal-shaped arrays."""
    x = np.asarray(x)
    return x if jax.process_count() == 1 else _allgather(x).sum(axis=0, dtype=x.dtype)


def gather_any(x: np.ndarray) -> np.ndarray:
    """Elementwise OR over processes of equal-shaped boolean arrays."""
    x = np.asarray(x, dtype=bool)
    return x if jax.process_count() == 1 else _allgather(x).any(axis=0)


def split_map(fn: Callable[..., Any], n: int, *, devices: bool = False) -> Any:
    """``fn(items)`` over ``n`` items split among the processes, gathered: ``fn`` takes a
    slice of ``range(n)`` and returns a pytree of arrays whose leading axis runs over those
    items; every process gets the pytree for all ``n`` items (as NumPy arrays when there
    are several processes). A process whose share is empty runs ``fn`` on the first item
    and drops it, so that every process compiles and calls the same collectives.

    With ``devices``, a process's share is split again over its local devices
    (`use_cores`: one per core), and ``fn(items, device)`` is called for each part (it puts
    its inputs on ``device``): JAX dispatches each call without waiting for the previous
    one, so the parts run side by side, each a plain single-device program, the same
    program as on one device (a ``shard_map`` over the devices compiles to code that
    rounds differently, and a chaotic orbit then separates from its one-device run)."""
    call = (lambda part: _over_devices(fn, part)) if devices else fn
    if jax.process_count() == 1:
        return call(slice(0, n))
    mine = share(n)
    empty = mine.start == mine.stop
    leaves, tree = jax.tree_util.tree_flatten(call(slice(0, 1) if empty else mine))
    parts = [np.asarray(x)[:0] if empty else np.asarray(x) for x in leaves]
    return jax.tree_util.tree_unflatten(tree, [gather_concat(x) for x in parts])


def _over_devices(fn: Callable[[slice, Any], Any], part: slice) -> Any:
    """``fn(items, device)`` on contiguous blocks of ``part``, one per local device (fewer
    when there are fewer items), concatenated on the first device; one block gets device
    None (``jax.device_put`` then leaves the inputs where JAX's default puts them)."""
    devices = jax.local_devices()
    n = part.stop - part.start
    k = max(1, min(len(devices), n))
    if k == 1:
        return fn(part, None)
    # the last part first: the inputs usually live on the first device, and a part's
    # slicing there would wait behind the first part's whole computation
    outs = []
    for i in reversed(range(k)):
        b = block(n, k, i)
        outs.insert(0, fn(slice(part.start + b.start, part.start + b.stop), devices[i]))
    return jax.tree_util.tree_map(
        lambda *xs: jnp.concatenate([jax.device_put(x, devices[0]) for x in xs]), *outs)


def side_by_side(calls: Sequence[Callable[[], Any]]) -> list[Any]:
    """Run the callables at once, one thread each (a single one in this thread), and
    return their results in order; an exception in one is raised here once all have
    ended. For host loops that each drive one device: their device work, dispatches and
    transfers overlap (their compilations hardly do: jit compiles a program once per
    device, two impact maps took 9.3 s in two threads against 11.0 s one after the other)."""
    if len(calls) == 1:
        return [calls[0]()]
    with ThreadPoolExecutor(len(calls)) as pool:
        futures = [pool.submit(call) for call in calls]
        return [f.result() for f in futures]


def sync(name: str) -> None:
    """Wait until every process reaches this point (no-op for one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
