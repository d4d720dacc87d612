"""Wall-clock timing of several variants in turn, the loop both benchmark programs share.

On a shared machine the load changes from second to second; timing the variants round by round, each ``repeats``
times per round, lets a busy phase slow all of them alike, so their ratios stay comparable.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np


def time_in_turn(functions: dict[str, Callable[[int], object]], rounds: int, repeats: int = 1) -> dict[str, list]:
    """name -> the wall times (s) of ``fn(i)`` for i = 0 .. rounds x repeats - 1, after one warm-up call ``fn(0)``.

    Each ``fn`` must block until its result is ready (``jax.block_until_ready``).
    """
    for fn in functions.values():
        fn(0)
    times = {name: [] for name in functions}
    for round_index in range(rounds):
        for name, fn in functions.items():
            for r in range(repeats):
                start = time.perf_counter()
                fn(round_index * repeats + r)
                times[name].append(time.perf_counter() - start)
    return times


def interleaved_median_ms(functions: dict[str, Callable[[int], object]], repeats: int) -> dict[str, float]:
    """name -> median wall time (ms) of ``fn(i)`` over calls i = 0 .. repeats - 1, after one warm-up call each.

    The functions take turns call by call (:func:`time_in_turn`), so a phase of a busy machine slows all of them
    alike and their ratios (``plan_all_heads_ms / plan_ms``) stay comparable. Each ``fn`` must block until its
    result is ready. Shared by ``experiments.benchmark`` and ``experiments.torch_reference``.
    """
    return {name: 1000.0 * float(np.median(t)) for name, t in time_in_turn(functions, repeats).items()}
