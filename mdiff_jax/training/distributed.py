"""Process setup for training over several processes (hosts) on JAX's own distributed runtime.

One process per host (or per GPU, as a cluster launcher chooses) calls :func:`initialize` before any JAX
computation. With explicit arguments (``--coordinator_address``, ``--num_processes``, ``--process_id``) they go to
``jax.distributed.initialize``; without them the runtime is started only where JAX's cluster detection finds a
multi-process launch (a SLURM step with several tasks, Open MPI's ``mpirun``, a multi-host Cloud TPU slice).
Everything else stays one plain process: ``jax.distributed.initialize()`` with nothing detected raises
("coordinator_address should be defined"), and a one-process cluster job gains nothing from a coordinator.

After :func:`initialize`, ``jax.devices()`` lists the devices of every process and one jitted step runs over all
of them; :func:`is_primary` picks the process that writes logs and summaries.

Data parallelism, as pre-training and GRPO use it: a 1-D mesh over every device (:func:`data_mesh`, axis
``data``), each batch split over it on its leading axis (:func:`batch_sharding`, :func:`batch_putter`; with several
processes each feeds its :func:`local_rows`) and the train state replicated (:func:`put_replicated`); XLA inserts
the reductions over the batch.
"""

from __future__ import annotations

import logging

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"

# JAX's cluster environments that announce a multi-process launch by themselves. Kubernetes (any pod sets
# KUBERNETES_SERVICE_HOST, single-process ones too) and mpi4py (opt-in in JAX) are left to explicit arguments.
AUTO_DETECTED = ("slurm", "ompi", "gcetpu", "gketpu")


def detected_cluster() -> str | None:
    """The name (JAX's ``cluster_detection_method``) of a detected multi-process launch, or None."""
    try:
        from jax._src import clusters  # JAX's own detection; private, hence the guard

        envs = [env for env in clusters.ClusterEnv._cluster_types if env.name in AUTO_DETECTED]
    except (ImportError, AttributeError):
        return None
    for env in envs:
        try:
            if env.is_env_present() and env.get_process_count() > 1:
                return env.name
        except Exception as e:  # a half-set environment (e.g. a TPU VM without its metadata server)
            logging.warning("cluster detection %s failed (%s: %s); not using it", env.name, type(e).__name__, e)
    return None


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None, auto_detect: bool = True) -> bool:
    """Starts JAX's distributed runtime when asked to or when a multi-process launch is detected.

    Args:
      coordinator_address: ``host:port`` of process 0's coordinator (the same on every process).
      num_processes: the number of processes.
      process_id: this process's index, 0 .. num_processes - 1.
      auto_detect: without explicit arguments, use a detected launch (:func:`detected_cluster`); False keeps one
        process.

    Returns:
      True if the runtime was started (then ``jax.process_count()`` processes train together).
    """
    explicit = {"coordinator_address": coordinator_address, "num_processes": num_processes,
                "process_id": process_id}
    explicit = {k: v for k, v in explicit.items() if v is not None}
    method = None
    if not explicit:
        method = detected_cluster() if auto_detect else None
        if method is None:
            return False
    _use_cpu_collectives()
    jax.distributed.initialize(**explicit, cluster_detection_method=method)
    logging.info("process %d of %d (%s); %d local, %d global devices", jax.process_index(), jax.process_count(),
                 method or "explicit arguments", jax.local_device_count(), jax.device_count())
    return True


def _use_cpu_collectives() -> None:
    """CPU devices of different processes exchange gradients only through a CPU collectives implementation.

    jax >= 0.5 defaults ``jax_cpu_collectives_implementation`` to 'gloo' (TCP, set up through the distributed
    client); older versions default to none, under which a cross-process all-reduce on CPU fails. An explicit
    choice (e.g. 'mpi') is kept. GPUs and TPUs do not read this option.
    """
    if getattr(jax.config, "jax_cpu_collectives_implementation", "gloo") is None:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")


def compiled_together(jitted, *args, name: str, **static):
    """``jitted`` compiled for ``args`` (and its ``static`` keyword arguments), once every process has compiled it.

    Processes compile at different speeds (one may find the program in a compilation cache), and the first
    all-reduce gives a late peer only 30 s on CPU (gloo); the barrier waits as long as compiling takes.
    """
    compiled = jitted.lower(*args, **static).compile()
    barrier(name)
    return compiled


def primary_first(name: str, fn):
    """``fn()`` on process 0 and, once it has returned there, on every other process: for work whose files process
    0 writes and the others then read (the generated scene sets). One process: just ``fn()``."""
    result = fn() if is_primary() else None
    barrier(name)
    return result if is_primary() else fn()


def is_primary() -> bool:
    """True on the process that writes metrics, logs and summaries (process 0)."""
    return jax.process_index() == 0


BARRIER_TIMEOUT_S = 3600  # process 0 may evaluate or generate scenes for a long while as the others wait
_barriers = 0


def barrier(name: str, timeout_s: int = BARRIER_TIMEOUT_S) -> None:
    """Waits until every process arrives here (no-op with one process).

    Through the distributed runtime's coordination service (as orbax's barriers), not a device collective: the
    CPU collectives (gloo) give a peer only 30 s to join a new communicator, less than a process may wait here.
    """
    if jax.process_count() == 1:
        return
    global _barriers
    _barriers += 1  # a barrier id serves once
    try:
        from jax._src import distributed as jax_distributed  # the client orbax uses too; private, hence the guard

        client = jax_distributed.global_state.client
    except (ImportError, AttributeError):
        client = None
    if client is None or not hasattr(client, "wait_at_barrier"):
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
        return
    client.wait_at_barrier(f"mdiff_jax:{name}:{_barriers}", timeout_in_ms=int(timeout_s * 1000))


def data_mesh() -> Mesh:
    """A 1-D mesh over every device, axis ``data``.

    With several processes the devices are ordered by process, so each process's devices hold one contiguous
    block of rows of a batch (:func:`local_rows`).
    """
    if jax.process_count() == 1:
        return Mesh(np.array(jax.local_devices()), (DATA_AXIS,))
    return Mesh(np.array(sorted(jax.devices(), key=lambda d: (d.process_index, d.id))), (DATA_AXIS,))


def batch_sharding(mesh: Mesh, global_batch: int, field: str) -> NamedSharding:
    """A batch of ``global_batch`` rows split over ``mesh`` on its leading axis.

    Raises:
        ValueError: naming the config ``field`` that sets the batch, when its rows do not divide over the devices
            (padding would change the step's means).
    """
    if global_batch % mesh.size:
        raise ValueError(f"{field}={global_batch} is not divisible by the {mesh.size} devices it is sharded over: "
                         f"use a multiple of {mesh.size}")
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """Every device of ``mesh`` holds the whole array (the train state)."""
    return NamedSharding(mesh, PartitionSpec())


def local_rows(sharding: NamedSharding, global_batch: int) -> tuple[int, int]:
    """``(lo, hi)``: the rows of a global batch that this process's devices hold under ``sharding``."""
    spans = sorted({index[0].indices(global_batch)[:2]
                    for index in sharding.addressable_devices_indices_map((global_batch,)).values()})
    if any(a[1] != b[0] for a, b in zip(spans, spans[1:])):
        raise ValueError(f"this process's devices hold rows {spans} of a batch: not one contiguous block")
    return spans[0][0], spans[-1][1]


def batch_putter(sharding: NamedSharding, global_batch: int):
    """``put(local_batch) -> global batch``: one process places the whole batch; with several processes each
    contributes its rows (:func:`local_rows`) to one global array."""
    if jax.process_count() == 1:
        return lambda batch: jax.device_put(batch, sharding)

    def put(batch):
        return jax.tree.map(lambda x: jax.make_array_from_process_local_data(
            sharding, x, (global_batch, *x.shape[1:])), batch)

    return put


def put_replicated(tree, sharding: NamedSharding):
    """``tree`` on every device of ``sharding``. With several processes from host copies: a single-device array of
    this process cannot be placed on other processes' devices, and the values are the same everywhere."""
    return jax.device_put(tree if jax.process_count() == 1 else to_host(tree), sharding)


def to_host(tree):
    """A host copy of a pytree (a real copy: on CPU a donated device buffer may be reused under a view)."""
    return jax.tree.map(lambda x: np.array(x, copy=True), tree)
