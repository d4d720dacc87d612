"""Process setup for training over several processes (hosts) on JAX's own distributed runtime.

One process per host (or per GPU, as a cluster launcher chooses) calls :func:`initialize` before any JAX
computation. With explicit arguments (``--coordinator_address``, ``--num_processes``, ``--process_id``) they go to
``jax.distributed.initialize``; without them the runtime is started only where JAX's cluster detection finds a
multi-process launch (a SLURM step with several tasks, Open MPI's ``mpirun``, a multi-host Cloud TPU slice).
Everything else stays one plain process: ``jax.distributed.initialize()`` with nothing detected raises
("coordinator_address should be defined"), and a one-process cluster job gains nothing from a coordinator.

After :func:`initialize`, ``jax.devices()`` lists the devices of every process and one jitted step runs over all
of them; :func:`is_primary` picks the process that writes logs and summaries.
"""

from __future__ import annotations

import logging

import jax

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
