"""The scene picture: the program writes a PNG; the drawing works on plain Diffusion Planner scenes too."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from mdiff_jax.config import data_config
from mdiff_jax.data.io import save_scene
from mdiff_jax.data.scene import SCENE_KEYS
from mdiff_jax.data.synthetic import generate_scenes
from mdiff_jax.data.synthetic.roads import RoadType
from mdiff_jax.eval.plot_scene import save_scene_plot

REPO = Path(__file__).resolve().parents[1]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_program_writes_a_png(tmp_path):
    config = data_config()
    scene = generate_scenes(0, [0], config, road_type=RoadType.INTERSECTION)[0]
    scene_file, image = tmp_path / "scene.npz", tmp_path / "scene.png"
    save_scene(scene_file, scene, config)
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    subprocess.run(
        [sys.executable, "-m", "experiments.plot_scene", f"--file={scene_file}", f"--out={image}"],
        cwd=REPO, env=env, check=True, capture_output=True, timeout=120,
    )
    data = image.read_bytes()
    assert data.startswith(PNG_SIGNATURE) and len(data) > 20_000


def test_drawing_needs_only_the_reference_keys(tmp_path):
    config = data_config()
    scene = generate_scenes(1, [0], config, road_type=RoadType.STRAIGHT)[0]
    plain = {key: scene[key] for key in SCENE_KEYS}  # no sim_/meta_ keys, as in a converted real scene
    save_scene_plot(plain, tmp_path / "plain.png", radius=40.0)
    assert (tmp_path / "plain.png").read_bytes().startswith(PNG_SIGNATURE)
    empty = {key: np.zeros_like(value) for key, value in plain.items()}  # an all-padding scene still draws
    save_scene_plot(empty, tmp_path / "empty.png")
    assert (tmp_path / "empty.png").stat().st_size > 0
