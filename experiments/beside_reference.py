r"""Our benchmark beside the reference's, in alternating processes, on this machine:

    python -m experiments.beside_reference --what=train --pairs=3 --reference_python=VENV_WITH_TORCH/bin/python
    python -m experiments.beside_reference --what=plan --pairs=6 --reference_python=...

Each pair runs ``experiments.torch_reference`` (the reference model in PyTorch, with jemalloc preloaded where
``--jemalloc`` exists, as the design doc's baseline ran) and ``experiments.benchmark`` (paper config), one process
each, the order swapped every pair (ABBA) so that a drift of the machine's speed is shared. The speed of this
shared VM changes by up to 1.5x between runs minutes apart, so an absolute figure says little about the code; the
ratio to the reference measured beside it says more. Prints one JSON line: each pair's medians and ratio, and the
median ratio. The targets (plan 35 ms against the reference's ~100 ms, train step 2,000 ms against ~6,300 ms with
jemalloc) are ratios of 0.35 and 0.32 in these terms.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Callable

import numpy as np
from absl import app, flags

# (reference repeats, our repeats, the figures compared); the first figure is the headline.
SETTINGS = {
    "train": (5, 4, ("train_step_ms",)),
    "plan": (30, 30, ("plan_ms", "encoder_ms", "denoiser_ms")),
}


def define_flags() -> None:
    """The program's flags, defined only when it runs (``experiments.benchmark`` has flags of the same names)."""
    flags.DEFINE_enum("what", "train", ["plan", "train"], "what to time")
    flags.DEFINE_integer("pairs", 3, "alternating (reference, ours) process pairs")
    flags.DEFINE_string("reference_python", sys.executable,
                        "a Python with torch installed (pip install -e '.[reference]')")
    flags.DEFINE_string("jemalloc", "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
                        "preloaded for the reference where the file exists; empty: glibc malloc")
    flags.DEFINE_string("config", "experiments/configs/paper.py", "our benchmark's config file")


def last_json_line(command: list[str], env: dict) -> dict:
    """The last line of ``command``'s standard output that is a JSON object; an error naming the command (and its
    standard error's end) when it fails or prints none."""
    result = subprocess.run(command, env=env, capture_output=True, text=True)
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    if result.returncode or not lines:
        raise RuntimeError(f"{' '.join(command)} failed (exit {result.returncode}, no JSON line: {not lines}):\n"
                           f"{result.stderr[-2000:]}")
    return json.loads(lines[-1])


def compare(what: str, pairs: int, run_reference: Callable[[], dict], run_ours: Callable[[], dict]) -> dict:
    """``pairs`` pairs of runs, the reference first in even pairs and ours first in odd ones; each pair's ratios
    (ours / reference) of the compared figures, and per figure the median ratio and the two medians."""
    keys = SETTINGS[what][2]
    results = []
    for index in range(pairs):
        runs = [("reference", run_reference), ("ours", run_ours)]
        pair = {name: run() for name, run in (runs if index % 2 == 0 else runs[::-1])}
        pair["ratio"] = {k: pair["ours"][k] / pair["reference"][k] for k in keys}
        print(f"pair {index + 1}: " + ", ".join(
            f"{k} ours {pair['ours'][k]:.1f} / reference {pair['reference'][k]:.1f} = {pair['ratio'][k]:.3f}"
            for k in keys), file=sys.stderr, flush=True)
        results.append(pair)
    summary = {k: {"median_ratio": float(np.median([p["ratio"][k] for p in results])),
                   "ours_median": float(np.median([p["ours"][k] for p in results])),
                   "reference_median": float(np.median([p["reference"][k] for p in results]))} for k in keys}
    return {"what": what, "pairs": results, "summary": summary, "jemalloc": results[0]["reference"].get("jemalloc")}


def main(argv):
    del argv
    options = flags.FLAGS
    what = options.what
    reference_repeats, our_repeats, _ = SETTINGS[what]
    reference_env = dict(os.environ)
    if options.jemalloc and os.path.exists(options.jemalloc):
        reference_env["LD_PRELOAD"] = options.jemalloc

    def run_reference():
        return last_json_line([options.reference_python, "-m", "experiments.torch_reference", f"--what={what}",
                               f"--repeats={reference_repeats}"], reference_env)

    def run_ours():
        return last_json_line([sys.executable, "-m", "experiments.benchmark", f"--what={what}",
                               f"--config={options.config}", f"--repeats={our_repeats}"], dict(os.environ))

    print(json.dumps(compare(what, options.pairs, run_reference, run_ours)))


if __name__ == "__main__":
    define_flags()
    app.run(main)
