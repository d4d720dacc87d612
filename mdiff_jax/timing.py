"""Wall-clock timing of several variants in turn, the loop both benchmark programs share.

On a shared machine the load changes from second to second; timing the variants round by round, each ``repeats``
times per round, lets a busy phase slow all of them alike, so their ratios stay comparable.
"""

from __future__ import annotations

import time
from typing import Callable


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
