"""Figures of a planner: every strategy head on a scene, speed / acceleration profiles (paper Fig. 4), rollouts.

    python -m experiments.plot --kind=strategies --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=heads.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --data=DIR --num=64 --out=profiles.png
    python -m experiments.plot --kind=profiles --workdir=runs/tiny_heads --file=DIR/scene_000000.npz --out=p.png
    python -m experiments.plot --kind=rollout --workdir=runs/tiny_heads --file=DIR/scene_000000.npz \
        --strategy=aggressive --out=rollout.png   # filmstrip of --frames frames; --out=rollout.gif: animation

``--random_init_config=CONFIG`` instead of ``--workdir`` plans with freshly initialised parameters (a smoke test, as
``experiments.evaluate``). The drawing lives in :mod:`mdiff_jax.eval.figures`.
"""

from __future__ import annotations

import sys

from absl import app, flags, logging

from mdiff_jax.eval import figures

_KIND = flags.DEFINE_enum("kind", None, list(figures.KINDS), "which figure", required=True)
_OUT = flags.DEFINE_string("out", None, "output image (.png; a rollout also .gif)", required=True)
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


def main(argv):
    del argv
    try:
        out = figures.make_figure(
            _KIND.value, _OUT.value, workdir=_WORKDIR.value, random_init_config=_RANDOM_INIT.value, file=_FILE.value,
            data=_DATA.value, num=_NUM.value, strategy=_STRATEGY.value, num_steps=_STEPS.value, frames=_FRAMES.value,
            gif_stride=_STRIDE.value, reactive=_REACTIVE.value, plan_interval=_INTERVAL.value, seed=_SEED.value,
            radius=_RADIUS.value)
    except (ValueError, FileNotFoundError, RuntimeError) as e:  # SceneFileError / ScenarioError are ValueErrors
        print(f"plot: error: {e}", file=sys.stderr)
        sys.exit(1)
    logging.info("wrote %s", out)
    print(out)


if __name__ == "__main__":
    app.run(main)
