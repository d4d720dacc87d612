"""Figures of a planner: every strategy head on a scene, speed / acceleration profiles (paper Fig. 4), rollouts.

    python -m experiments.plot --kind=strategies --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=heads.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --data=DIR --num=64 --out=profiles.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=p.png
    python -m experiments.plot --kind=rollout --workdir=runs/tiny_heads --file=DIR/scene_000000.npz \
        --strategy=aggressive --out=rollout.png   # filmstrip of --frames frames; --out=rollout.gif: animation
    python -m experiments.plot --curves runs/tiny [--out curves.png]   # training curves of a run's metrics.jsonl

``--random_init_config=CONFIG`` instead of ``--workdir`` plans with freshly initialised parameters (a smoke test, as
``experiments.evaluate``). The drawing lives in :mod:`mdiff_jax.eval.figures`.

``--curves=WORKDIR`` (instead of ``--kind``) draws a pre-training or GRPO run's ``metrics.jsonl`` against the step,
one panel per key family it holds (:mod:`mdiff_jax.eval.training_curves`): the losses, the total reward, each reward term (its mean,
with a band of one standard deviation) and the clip fraction; a GRPO run's heads are separate lines. ``--out``
defaults to ``WORKDIR/curves.png``.
"""

from __future__ import annotations

import sys
from pathlib import Path

from absl import app, flags, logging

from mdiff_jax.eval.training_curves import plot_curves

# A string, not an enum of figures.KINDS: --curves plots a live run's log without importing the model (and JAX).
_KIND = flags.DEFINE_string("kind", None, "which figure: strategies, profiles or rollout")
_CURVES = flags.DEFINE_string("curves", None, "a training run directory: draw its metrics.jsonl instead of a --kind")
_OUT = flags.DEFINE_string("out", None, "output image (.png; a rollout also .gif; --curves: WORKDIR/curves.png)")
_WORKDIR = flags.DEFINE_string("workdir", None, "model run directory (config.json + checkpoints/)")
_RANDOM_INIT = flags.DEFINE_string("random_init_config", None, "config file: random parameters instead of --workdir")
_FILE = flags.DEFINE_string("file", None, "scene npz file")
_DATA = flags.DEFINE_string("data", None, "profiles: a folder of scene files to average over (instead of --file)")
_NUM = flags.DEFINE_integer("num", None, "profiles with --data: number of scenes (default: all)", lower_bound=1)
_STRATEGY = flags.DEFINE_string("strategy", None, "rollout: the head (default: the first)")
_STEPS = flags.DEFINE_integer("num_steps", 149, "rollout: simulated 0.1 s steps", lower_bound=1)
_FRAMES = flags.DEFINE_integer("frames", 6, "rollout PNG: filmstrip frames", lower_bound=1)
_STRIDE = flags.DEFINE_integer("gif_stride", 2, "rollout GIF: one frame every this many steps", lower_bound=1)
_REACTIVE = flags.DEFINE_bool("reactive", False, "rollout: IDM agents instead of log replay")
_INTERVAL = flags.DEFINE_integer("plan_interval", 1, "rollout: planner call interval (0.1 s steps)", lower_bound=1)
_SEED = flags.DEFINE_integer("seed", 0, "planning noise seed")
_RADIUS = flags.DEFINE_float("radius", None, "strategies: view half-width in metres (default: fitted)")


flags.mark_flags_as_mutual_exclusive(["kind", "curves"], required=True)


def _figure() -> Path:
    from mdiff_jax.eval import figures
    from mdiff_jax.training.run_dir import load_model

    if _KIND.value not in figures.KINDS:
        raise app.UsageError(f"--kind must be one of {', '.join(figures.KINDS)}, got {_KIND.value!r}")
    if not _OUT.value:
        raise app.UsageError("--out is required with --kind")
    out = figures.check_figure_request(_KIND.value, _OUT.value, _FILE.value, _DATA.value)  # before the model loads
    config, params = load_model(_WORKDIR.value, _RANDOM_INIT.value)
    name = Path(_WORKDIR.value).name if _WORKDIR.value else f"random init {Path(_RANDOM_INIT.value).stem}"
    return figures.make_figure(
        _KIND.value, out, config, params, model_name=name, file=_FILE.value, data=_DATA.value, num=_NUM.value,
        strategy=_STRATEGY.value, num_steps=_STEPS.value, frames=_FRAMES.value, gif_stride=_STRIDE.value,
        reactive=_REACTIVE.value, plan_interval=_INTERVAL.value, seed=_SEED.value, radius=_RADIUS.value)


def main(argv):
    del argv
    try:
        out = plot_curves(_CURVES.value, _OUT.value) if _CURVES.value is not None else _figure()
    except (ValueError, FileNotFoundError, RuntimeError) as e:  # SceneFileError / ScenarioError are ValueErrors
        print(f"plot: error: {e}", file=sys.stderr)
        sys.exit(1)
    logging.info("wrote %s", out)
    print(out)


if __name__ == "__main__":
    app.run(main)
