"""Numerical parity with the reference on a recorded fixture.

``python -m experiments.parity --fixture=../shared/reference_parity/A`` prints one JSON line
``{"encoder": e, "denoiser": e, "sample": e, "loss": e}`` of maximum absolute errors and exits non-zero where one
exceeds its tolerance (1e-4; 5e-3 metres for the sample, whose solver amplifies float32 rounding).
"""

from __future__ import annotations

import json
import sys

from absl import app, flags

from mdiff_jax.eval.parity import TOLERANCES, failures, run_parity

_FIXTURE = flags.DEFINE_string("fixture", None, "fixture directory in the layout of shared/reference_parity/A")
flags.mark_flag_as_required("fixture")


def main(argv):
    del argv
    errors = run_parity(_FIXTURE.value)
    print(json.dumps(errors))
    bad = failures(errors)
    if bad:
        print(f"parity FAILED: {', '.join(f'{k} {v:.3g} > {TOLERANCES[k]:g}' for k, v in bad.items())}",
              file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    app.run(main)
