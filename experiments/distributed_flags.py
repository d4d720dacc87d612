"""The command-line flags of a program that trains over several processes (:mod:`mdiff_jax.training.distributed`).

Import this module to define them, then call :func:`initialize` before any JAX computation.
"""

from __future__ import annotations

from absl import flags

from mdiff_jax.training import distributed

_COORDINATOR = flags.DEFINE_string("coordinator_address", None,
                                   "HOST:PORT of process 0's coordinator, the same on every process")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "number of processes training together")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "this process's index, 0 .. num_processes - 1")
_AUTO = flags.DEFINE_bool("auto_distributed", True,
                          "without the three flags above, start JAX's distributed runtime where a multi-process "
                          "launch is detected (SLURM, Open MPI, multi-host Cloud TPU); otherwise one process")


def initialize() -> bool:
    """:func:`mdiff_jax.training.distributed.initialize` with the flags' values; True if the runtime was started."""
    return distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value,
                                  auto_detect=_AUTO.value)
