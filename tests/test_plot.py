"""experiments.plot / mdiff_jax.eval.figures: every figure kind writes a valid image with a micro random-init model on
synthetic scenes; a rollout GIF; the errors name what is wrong."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mdiff_jax.data.io import SceneFileError  # noqa: E402
from mdiff_jax.data.synthetic import write_dataset  # noqa: E402
from mdiff_jax.eval import figures  # noqa: E402
from mdiff_jax.training.run_dir import load_model  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The micro model with two heads and plans long enough for the closed-loop LQR (future_len > 10).
CONFIG = '''
from tests.configs.micro import get_config as micro_config


def get_config():
    c = micro_config()
    c.model.strategies = ("base", "aggressive")
    c.data.future_len = 12
    return c
'''
STEPS = 12  # short rollouts: the figure, not the drive, is under test


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(config file, data folder with two synthetic scenes in the micro layout)."""
    root = tmp_path_factory.mktemp("plot")
    config_file = root / "micro_plot.py"
    config_file.write_text(CONFIG)
    sys.path.insert(0, str(root))
    import micro_plot  # noqa: PLC0415

    write_dataset(root / "data", 2, 0, micro_plot.get_config().data, num_workers=1)
    return str(config_file), root / "data"


@pytest.fixture(scope="module")
def model(setup):
    """(config, params) of the micro random-init model, loaded once for every figure."""
    return load_model(random_init_config=setup[0])


def _make(model, kind, out, **kwargs) -> Path:
    config, params = model
    return figures.make_figure(kind, out, config, params, model_name="micro", **kwargs)


def assert_png(path: Path, min_bytes: int = 10_000) -> tuple[int, int]:
    """The file is a PNG (signature, IHDR) of a real picture; returns (width, height)."""
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE), path
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 200 and height > 200 and len(data) > min_bytes, (width, height, len(data))
    return width, height


@pytest.mark.parametrize("kind,extra", [
    ("strategies", {}),
    ("profiles", {}),
    ("profiles", {"data": "DATA", "num": 2, "batch_size": 1}),  # the mean of two scenes, one compiled shape
    ("rollout", {"strategy": "aggressive", "num_steps": STEPS, "frames": 3}),
])
def test_each_kind_writes_a_png(setup, model, tmp_path, kind, extra):
    config_file, data = setup
    kwargs = {k: (str(data) if v == "DATA" else v) for k, v in extra.items()}
    if "data" not in kwargs:
        kwargs["file"] = str(data / "scene_000000.npz")
    out = _make(model, kind, tmp_path / f"{kind}.png", **kwargs)
    assert out == tmp_path / f"{kind}.png"
    assert_png(out)


def test_rollout_gif(setup, model, tmp_path):
    if not figures.gif_writer_available():
        pytest.skip("Pillow is not installed: no GIF writer")
    config_file, data = setup
    out = _make(model, "rollout", tmp_path / "drive.gif", file=str(data / "scene_000001.npz"), num_steps=STEPS,
                gif_stride=3)
    head = out.read_bytes()[:6]
    assert head in (b"GIF89a", b"GIF87a") and out.stat().st_size > 10_000
    from PIL import Image  # noqa: PLC0415  (present: the writer is)

    with Image.open(out) as image:
        assert image.n_frames == len(range(0, STEPS, 3))


def test_gif_without_pillow_suggests_png(setup, tmp_path, monkeypatch):
    config_file, data = setup
    monkeypatch.setattr(figures, "gif_writer_available", lambda: False)
    with pytest.raises(RuntimeError, match=r"Pillow.*--out=FILE\.png"):
        figures.check_figure_request("rollout", tmp_path / "drive.gif", str(data / "scene_000000.npz"))
    assert not (tmp_path / "drive.gif").exists()


def test_bad_arguments_are_named(setup, tmp_path):
    config_file, data = setup
    scene = str(data / "scene_000000.npz")
    with pytest.raises(SceneFileError, match="nowhere.npz"):
        figures.check_figure_request("strategies", tmp_path / "x.png", str(tmp_path / "nowhere.npz"))
    with pytest.raises(ValueError, match="exactly one of --workdir and --random_init_config"):
        load_model()
    with pytest.raises(ValueError, match="exactly one of --file"):
        figures.check_figure_request("profiles", tmp_path / "x.png", scene, str(data))
    with pytest.raises(ValueError, match=r"\.png \(filmstrip\) or \.gif"):
        figures.check_figure_request("rollout", tmp_path / "x.jpg", scene)
    with pytest.raises(ValueError, match="unknown figure kind"):
        figures.check_figure_request("heatmap", tmp_path / "x.png", scene)


def _plot(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    return subprocess.run([sys.executable, "-m", "experiments.plot", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)


def test_program(setup, tmp_path):
    config_file, data = setup
    out = tmp_path / "heads.png"
    done = _plot("--kind=strategies", f"--random_init_config={config_file}", f"--file={data / 'scene_000001.npz'}",
                 f"--out={out}")
    assert done.returncode == 0, done.stderr[-3000:]
    assert_png(out)
    missing = tmp_path / "no_such_scene.npz"
    done = _plot("--kind=rollout", f"--random_init_config={config_file}", f"--file={missing}",
                 f"--out={tmp_path / 'r.png'}")
    assert done.returncode == 1 and str(missing) in done.stderr and "Traceback" not in done.stderr, done.stderr
