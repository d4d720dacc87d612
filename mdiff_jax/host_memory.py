"""Keep the host memory that XLA:CPU frees, so that the next call reuses it instead of faulting in fresh pages.

XLA:CPU allocates an executable's temporary buffer anew on every call: 439 MB for the ``tiny`` train step at
batch 32, about 4 GB for the paper-size one. glibc's malloc serves a block that large with ``mmap`` (it is above
the mmap threshold, and a worker thread's own arena cannot hold it at all), and ``free`` hands it back with
``munmap``. Every call then touches fresh pages, and the kernel zero-fills each one on its first write: about
1.0 million page faults and 4-5 s of system time per paper-size train step on the 2-core CI machine, ~25 % of
the step's CPU time (``resource.getrusage``'s ``ru_minflt``; BUILD_NOTES, Training). The reference's own figures
show the same effect for PyTorch: 6,300 ms per step with jemalloc against 9,000-13,000 ms with glibc's malloc.

:func:`retain_freed_memory` sets three glibc malloc options for the process (``mallopt``):

* ``M_ARENA_MAX = 1``: every thread allocates from the main arena, which can grow to any size;
* ``M_MMAP_MAX = 0``: no block is served by ``mmap``, so none is unmapped on ``free``;
* ``M_TRIM_THRESHOLD = -1``: ``free`` never returns the top of the heap to the kernel.

The price is that the process keeps its peak heap until it exits, which is what a training run wants: its next
step needs the same buffers again. It is a process-wide setting, so the library never applies it by itself. The
pre-training programs do, first thing in ``main`` (``experiments.pretrain``, ``experiments.benchmark --what=train``),
before JAX starts its threads. Programs that plan do not: batch-1 planning is slower with it (paper config,
``experiments.benchmark --what=plan`` alternated: ``plan_ms`` 53 / 47 ms without, 69 / 57 with; either half of the
setting alone, the arena limit or no mmap and no trim, was as slow). Set ``MDIFF_RETAIN_FREED_MEMORY=0`` to leave
malloc as it is. Other C libraries (musl, macOS, Windows) have no ``mallopt``; there the call does nothing and says so.

The buffers in question are XLA:CPU's: where JAX computes on an accelerator, the call leaves malloc alone too. The
backend is decided without starting one where possible (``JAX_PLATFORMS``, or no accelerator plugin installed), since
the options should be in force before JAX's threads exist.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import importlib.metadata
import importlib.util
import logging
import os
import platform
import pkgutil

import jax

# mallopt parameter numbers from glibc's <malloc.h>.
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8

OPT_OUT_ENV = "MDIFF_RETAIN_FREED_MEMORY"
_GLIBC_OPTIONS = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, -1))

_applied: bool | None = None


def retain_freed_memory() -> bool:
    """Sets the malloc options above once per process; returns whether they are in force.

    Returns False, and logs why, where the C library is not glibc, where ``mallopt`` refuses an option, or where
    the environment opts out with ``MDIFF_RETAIN_FREED_MEMORY=0``. Later calls return the first call's answer.
    """
    global _applied
    if _applied is None:
        _applied = _apply()
    return _applied


def retained() -> bool:
    """Whether :func:`retain_freed_memory` has put the options in force in this process (it applies nothing)."""
    return _applied is True


def _configured_platforms() -> str:
    """``JAX_PLATFORMS`` (or ``jax.config.jax_platforms``): the backends JAX may use, in order; '' for any."""
    return str(jax.config.jax_platforms or "").strip()


def _accelerator_plugins() -> list[str]:
    """The PJRT plugins installed beside jaxlib (CUDA, ROCm, TPU, ...), which JAX would try before the CPU."""
    names = [entry.name for entry in importlib.metadata.entry_points(group="jax_plugins")]
    try:
        import jax_plugins  # pylint: disable=g-import-not-at-top  (the namespace package of older plugins)
        names += [module.name for module in pkgutil.iter_modules(jax_plugins.__path__)]
    except ImportError:
        pass
    if importlib.util.find_spec("libtpu") is not None:
        names.append("libtpu")
    return names


def _default_backend_is_cpu() -> bool:
    """Whether JAX computes on the CPU; starts a backend only where an accelerator plugin leaves it open."""
    platforms = _configured_platforms()
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    if not _accelerator_plugins():
        return True
    return jax.default_backend() == "cpu"


def _apply() -> bool:
    if os.environ.get(OPT_OUT_ENV, "1").strip() == "0":
        logging.info("%s=0: malloc keeps its defaults", OPT_OUT_ENV)
        return False
    libc_name, _ = platform.libc_ver()
    if platform.system() != "Linux" or libc_name != "glibc":
        logging.info("host_memory: the C library is %r, not glibc; malloc keeps its defaults", libc_name or "unknown")
        return False
    if not _default_backend_is_cpu():
        logging.info("host_memory: JAX computes on an accelerator, not XLA:CPU; malloc keeps its defaults")
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    libc.mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    for option, value in _GLIBC_OPTIONS:
        if libc.mallopt(option, value) != 1:
            logging.warning("host_memory: glibc refused mallopt(%d, %d); freed memory may go back to the kernel",
                            option, value)
            return False
    return True
