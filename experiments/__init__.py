"""The experiment programs (``python -m experiments.<name>``).

Each program is a process of its own, so importing this package sets the one process-wide option they all want:
XLA:CPU's per-call buffers stay in the process instead of being unmapped and faulted back in on every step
(``mdiff_jax.host_memory``; ``MDIFF_RETAIN_FREED_MEMORY=0`` opts out). It runs here, before any program imports
JAX, so that JAX's worker threads are created under it.
"""

from mdiff_jax.host_memory import retain_freed_memory

retain_freed_memory()
