"""XLA:CPU options per compiled function: which matmul library the planner and the train step use.

XLA:CPU hands matmuls, and by default some other fusions, to YNNPACK. What is fastest depends on the shapes, so the
options are set per compiled function (``jax.jit(..., compiler_options=...)``), never process-wide through
``XLA_FLAGS``. They are XLA:CPU options: on any other backend, and with a jaxlib whose XLA does not know an option,
both functions return None (XLA's defaults). The backend is looked up once per process (:func:`_on_cpu_backend`).
Paper config on a 2-core CPU, the variants timed in turn in one process (BUILD_NOTES, CPU speed):

* **Planning** (batch 1): the denoiser's matmuls have 11 to 44 rows, where XLA's own Eigen dots are faster than
  YNNPACK: ``plan`` 38.4 against 42.5 ms, ``plan_all_strategies`` 60.6 against 82.0 ms. At 16 scenes per call the
  two are within noise.
* **Training**: per config (``config.train.ynn_fusion``), because the best set depends on the model's size. With
  the host memory retained (``mdiff_jax.host_memory``), the paper-size step at batch 32 is fastest with XLA's default
  set (YNNPACK for dots, reductions and some elementwise fusions): 5,837 ms against 6,776 for the dots only and
  5,770 for dots and reductions. ``tiny`` at its batch of 16 is fastest with the dots only: 294 ms against 334 with
  the default.
"""

from __future__ import annotations

import functools
import logging
from typing import Optional

import jax
import jax.numpy as jnp

CPU_PLANNING = {"xla_cpu_experimental_ynn_fusion_type": ""}  # no YNNPACK fusion at all: Eigen dots
XLA_DEFAULT = "xla_default"  # the value of ``config.train.ynn_fusion`` that sets no option


@functools.cache
def _on_cpu_backend() -> bool:
    """Whether JAX computes on XLA:CPU here; the options below mean nothing to another backend's compiler."""
    return jax.default_backend() == "cpu"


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
    if not _on_cpu_backend() or not all(_xla_accepts(k, v) for k, v in options.items()):
        return None
    return dict(options)


def planning_compiler_options() -> Optional[dict]:
    """The options ``planner.Planner`` compiles ``plan`` and ``plan_all_strategies`` with."""
    return _on_cpu(CPU_PLANNING)


def training_compiler_options(ynn_fusion: str = XLA_DEFAULT) -> Optional[dict]:
    """The options the pre-training step (``training.pretrain.make_train_step``) compiles with.

    Args:
        ynn_fusion: ``config.train.ynn_fusion``: ``"xla_default"`` for XLA's own choice, or the comma-separated
            ``LIBRARY_FUSION_TYPE_*`` names to hand to YNNPACK (``""``: none, i.e. Eigen dots).
    """
    if ynn_fusion == XLA_DEFAULT:
        return None
    return _on_cpu({"xla_cpu_experimental_ynn_fusion_type": ynn_fusion})
