"""XLA:CPU options per compiled function: which matmul library the planner and the train step use.

XLA:CPU hands matmuls, and by default some other fusions, to YNNPACK. What is fastest depends on the shapes, so the
options are set per compiled function (``jax.jit(..., compiler_options=...)``), never process-wide through
``XLA_FLAGS``. On other backends, and with a jaxlib whose XLA does not know an option, both functions return None
(XLA's defaults). Paper config, this project's 2-core CPU, one process, the variants timed in turn (BUILD_NOTES,
"Measured results", session 12):

* **Planning** (batch 1): the denoiser's matmuls have 11 to 44 rows, where XLA's own Eigen dots are faster than
  YNNPACK: ``plan`` 38.4 against 42.5 ms, ``plan_all_strategies`` 60.6 against 82.0 ms. At 16 scenes per call the
  two are within noise.
* **Training** (batch 32): YNNPACK for the dots only, not for the other fusions XLA's default gives it: a train
  step of 8,044 ms against 10,028 with the default and 8,252 with Eigen dots (``tiny``: 665 / 738 / 711 ms).
"""

from __future__ import annotations

import functools
import logging
from typing import Optional

import jax
import jax.numpy as jnp

CPU_PLANNING = {"xla_cpu_experimental_ynn_fusion_type": ""}  # no YNNPACK fusion at all: Eigen dots
CPU_TRAINING = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}


@functools.cache
def _xla_accepts(option: str, value: str) -> bool:
    """Whether this jaxlib's XLA knows the option and the value (older ones have no YNNPACK and reject both)."""
    try:
        jax.jit(lambda x: x + 1, compiler_options={option: value}).lower(jnp.zeros(())).compile()
    except Exception as error:  # pylint: disable=broad-except  (XLA raises its own runtime error types)
        logging.warning("XLA does not accept the compiler option %s=%r (%s); using its defaults", option, value,
                        str(error).splitlines()[0])
        return False
    return True


def _on_cpu(options: dict) -> Optional[dict]:
    if jax.default_backend() != "cpu" or not all(_xla_accepts(k, v) for k, v in options.items()):
        return None
    return dict(options)


def planning_compiler_options() -> Optional[dict]:
    """The options ``planner.Planner`` compiles ``plan`` and ``plan_all_strategies`` with."""
    return _on_cpu(CPU_PLANNING)


def training_compiler_options() -> Optional[dict]:
    """The options the pre-training step (``training.pretrain.make_train_step``) compiles with."""
    return _on_cpu(CPU_TRAINING)
