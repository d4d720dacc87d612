r"""Our benchmark beside the reference's, in alternating processes, on this machine:

    python -m experiments.beside_reference --what=train --pairs=3 --reference_python=VENV_WITH_TORCH/bin/python
    python -m experiments.beside_reference --what=plan --pairs=5 --reference_python=...

Each pair runs ``experiments.torch_reference`` (the reference model in PyTorch, with jemalloc preloaded where
``--jemalloc`` exists, as the design doc's baseline ran) and ``experiments.benchmark`` (paper config), one process
each, the order swapped every pair (ABBA) so that a drift of the machine's speed is shared. The speed of this shared
VM changes by up to 1.5x between runs minutes apart, so an absolute figure says little about the code; the ratio to
the reference measured beside it does. Prints one JSON line: each pair's medians and ratio, and the median ratio.
The issue targets (plan 35 ms against the reference's ~100 ms, train step 2,000 ms against ~6,300 ms with jemalloc)
are ratios of 0.35 and 0.32 in these terms.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
from absl import app, flags

_WHAT = flags.DEFINE_enum("what", "train", ["plan", "train"], "what to time")
_PAIRS = flags.DEFINE_integer("pairs", 3, "alternating (reference, ours) process pairs")
_REFERENCE_PYTHON = flags.DEFINE_string(
    "reference_python", sys.executable, "a Python with torch installed (pip install -e '.[reference]')")
_JEMALLOC = flags.DEFINE_string("jemalloc", "/usr/lib/x86_64-linux-gnu/libjemalloc.so.2",
                                "preloaded for the reference where the file exists; empty: glibc malloc")
_CONFIG = flags.DEFINE_string("config", "experiments/configs/paper.py", "our benchmark's config file")

# (reference repeats, our repeats, the figures compared); the first figure is the headline.
_SETTINGS = {
    "train": (5, 4, ("train_step_ms",)),
    "plan": (30, 30, ("plan_ms", "encoder_ms", "denoiser_ms")),
}


def _last_json_line(command: list[str], env: dict) -> dict:
    result = subprocess.run(command, env=env, capture_output=True, text=True)
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    if result.returncode or not lines:
        raise RuntimeError(f"{' '.join(command)} failed (exit {result.returncode}):\n{result.stderr[-2000:]}")
    return json.loads(lines[-1])


def run_reference(what: str, repeats: int) -> dict:
    env = dict(os.environ)
    if _JEMALLOC.value and os.path.exists(_JEMALLOC.value):
        env["LD_PRELOAD"] = _JEMALLOC.value
    return _last_json_line([_REFERENCE_PYTHON.value, "-m", "experiments.torch_reference", f"--what={what}",
                            f"--repeats={repeats}"], env)


def run_ours(what: str, repeats: int) -> dict:
    return _last_json_line([sys.executable, "-m", "experiments.benchmark", f"--what={what}",
                            f"--config={_CONFIG.value}", f"--repeats={repeats}"], dict(os.environ))


def main(argv):
    del argv
    what = _WHAT.value
    reference_repeats, our_repeats, keys = _SETTINGS[what]
    pairs = []
    for index in range(_PAIRS.value):
        runs = [("reference", lambda: run_reference(what, reference_repeats)),
                ("ours", lambda: run_ours(what, our_repeats))]
        pair = {name: run() for name, run in (runs if index % 2 == 0 else runs[::-1])}
        pair["ratio"] = {k: pair["ours"][k] / pair["reference"][k] for k in keys}
        print(f"pair {index + 1}: " + ", ".join(
            f"{k} ours {pair['ours'][k]:.1f} / reference {pair['reference'][k]:.1f} = {pair['ratio'][k]:.3f}"
            for k in keys), file=sys.stderr, flush=True)
        pairs.append(pair)
    summary = {k: {"median_ratio": float(np.median([p["ratio"][k] for p in pairs])),
                   "ours_median": float(np.median([p["ours"][k] for p in pairs])),
                   "reference_median": float(np.median([p["reference"][k] for p in pairs]))} for k in keys}
    print(json.dumps({"what": what, "pairs": pairs, "summary": summary,
                      "jemalloc": pairs[0]["reference"].get("jemalloc")}))


if __name__ == "__main__":
    app.run(main)
