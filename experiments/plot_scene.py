"""Draws one scene file as a picture: lanes, route, lights, agents with history and future, the expert ego.

    python -m experiments.plot_scene --file=/tmp/synthetic/scene_000000.npz --out=/tmp/scene.png
"""

from __future__ import annotations

from absl import app, flags, logging

from mdiff_jax.config import data_config
from mdiff_jax.data.io import load_scene
from mdiff_jax.eval.plot_scene import save_scene_plot

FLAGS = flags.FLAGS
flags.DEFINE_string("file", None, "Scene npz file.", required=True)
flags.DEFINE_string("out", None, "Output image (PNG, PDF, SVG by suffix).", required=True)
flags.DEFINE_float("radius", 60.0, "View half-width around the ego (m).", lower_bound=5.0)


def main(argv):
    del argv
    scene = load_scene(FLAGS.file, data_config(), extra_prefixes=("sim_", "meta_"))
    save_scene_plot(scene, FLAGS.out, radius=FLAGS.radius)
    logging.info("wrote %s", FLAGS.out)


if __name__ == "__main__":
    app.run(main)
