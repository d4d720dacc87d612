"""Writes a synthetic dataset: scenes in the Diffusion Planner npz format plus ``sim_*`` / ``meta_*`` records.

    python -m experiments.make_synthetic --out=/tmp/synthetic --num=10000 --seed=0 [--config=experiments/configs/tiny.py]

Files: ``OUT/scene_000000.npz`` ... and ``OUT/summary.json`` (counts by style, road type, manoeuvre, density).
Scene i depends only on (seed, i): ``--num`` can grow later without changing the scenes already written.
The keys are documented in :mod:`mdiff_jax.data.synthetic`.
"""

from __future__ import annotations

import json
import time

from absl import app, flags, logging

from mdiff_jax.data.synthetic import drivers, generator, roads
from mdiff_jax.training.run_dir import data_layout

FLAGS = flags.FLAGS
flags.DEFINE_string("out", None, "Output folder.", required=True)
flags.DEFINE_integer("num", 1000, "Number of scenes.", lower_bound=1)
flags.DEFINE_integer("seed", 0, "Dataset seed.")
flags.DEFINE_integer("workers", 2, "Worker processes (1: generate in this process).", lower_bound=1)
flags.DEFINE_integer("batch_size", generator.BATCH_SIZE, "Scenes simulated together (also the scenes per worker task).",
                     lower_bound=1)
flags.DEFINE_bool("compress", True, "Deflate the npz members (level 1: about 4x smaller files for ~3 ms per scene).")
flags.DEFINE_enum("road_type", None, [t.name.lower() for t in roads.RoadType], "Only this road type (default: mixture).")
flags.DEFINE_enum("style", None, list(drivers.STYLE_NAMES), "Only this ego driving style (default: mixture).")
flags.DEFINE_integer("windows", 1, "Scenes per simulated world: more add training windows further into the same "
                     "drives (scene_<i>_w<k>.npz, without the sim_ records).", lower_bound=1)
flags.DEFINE_string("config", None, "Experiment config file whose data sizes (slot counts) to write (default: the "
                    "reference sizes of mdiff_jax.config.data_config).")


class _Progress:
    """Logs scenes done, rate and ETA at most every few seconds (and at the end)."""

    def __init__(self, every_s: float = 5.0):
        self.every_s = every_s
        self.last = -float("inf")

    def __call__(self, done: int, total: int, elapsed: float) -> None:
        now = time.perf_counter()
        if done < total and now - self.last < self.every_s:
            return
        self.last = now
        rate = done / max(elapsed, 1e-9)
        eta = (total - done) / max(rate, 1e-9)
        logging.info("%d/%d scenes (%.0f%%), %.1f scenes/s, ETA %.0f s", done, total, 100 * done / total, rate, eta)


def main(argv):
    del argv
    road_type = None if FLAGS.road_type is None else int(roads.RoadType[FLAGS.road_type.upper()])
    style = None if FLAGS.style is None else drivers.STYLE_NAMES.index(FLAGS.style)
    summary = generator.write_dataset(
        FLAGS.out,
        FLAGS.num,
        FLAGS.seed,
        data_layout(FLAGS.config),
        num_workers=FLAGS.workers,
        compress=FLAGS.compress,
        batch_size=FLAGS.batch_size,
        road_type=road_type,
        style=style,
        progress=_Progress(),
        windows=FLAGS.windows,
    )
    logging.info("wrote %d scenes to %s in %.1f s (%.1f scenes/s)", summary["num_scenes"], FLAGS.out,
                 summary["elapsed_s"], summary["scenes_per_s"])
    logging.info("styles: %s", json.dumps(summary["style_counts"]))
    logging.info("road types: %s", json.dumps(summary["road_type_counts"]))


if __name__ == "__main__":
    app.run(main)
