"""Shared test fixtures: small configs, random valid scenes, and the path to ../shared."""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
from pathlib import Path

# A persistent XLA compilation cache shared by the test process and the experiment programs it starts: the same
# tiny programs compile once per machine instead of once per test. Set before jax is first imported.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(tempfile.gettempdir()) / "mdiff_jax_test_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The tests compile hundreds of small programs that each run for milliseconds: LLVM's optimisation passes cost more
# than they save (the cold suite took 17 min with them, 12 without, on 2 cores). Every tolerance holds either way
# (fast-math stays off), and each bitwise comparison is between runs under the same setting.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mdiff_jax.config import data_config  # noqa: E402
from mdiff_jax.data.scene import scene_spec  # noqa: E402

SHARED = Path(os.environ.get("MDIFF_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))


def requires_shared(*parts: str) -> Path:
    """The path under ../shared, or skips the test with a message saying what is missing."""
    path = SHARED.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent: this test needs the shared fixtures beside the checkout (../shared)")
    return path


def small_data_config():
    """A data layout far smaller than nuPlan's, so tests run fast and show that every size comes from the config."""
    c = data_config()
    c.agent_num, c.time_len, c.static_objects_num = 4, 6, 2
    c.lane_num, c.lane_len, c.route_num, c.route_len = 5, 4, 3, 4
    c.future_len, c.predicted_neighbor_num = 8, 2
    return c


def ensure_default_intent_head() -> None:
    """Trains the default intent head where the cache lacks it, as its first use would
    (``embedding.build_default_head``), but in a process of its own: this one compiles without XLA's optimisations
    (above), under which the head trains 2.5x slower. A lock makes the second test worker wait for the first's build."""
    from mdiff_jax.intent import embedding  # pylint: disable=import-outside-toplevel

    path = embedding.default_head_path()
    if path.is_file():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_suffix(".lock"), "w", encoding="utf-8") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.is_file():
            return
        env = {key: value for key, value in os.environ.items() if key != "JAX_DISABLE_MOST_OPTIMIZATIONS"}
        repo = Path(__file__).resolve().parents[1]
        build = "from mdiff_jax.intent.embedding import build_default_head; build_default_head()"  # writes atomically
        subprocess.run([sys.executable, "-c", build], cwd=repo, env={**env, "PYTHONPATH": str(repo)}, check=True,
                       timeout=900, capture_output=True)


def random_scene(rng: np.random.Generator, cfg) -> dict[str, np.ndarray]:
    """A scene with random values of the right shapes and dtypes (not physically meaningful)."""
    scene = {}
    for key, spec in scene_spec(cfg).items():
        if spec.dtype == np.bool_:
            scene[key] = rng.random(spec.shape) < 0.5
        else:
            scene[key] = rng.normal(size=spec.shape).astype(np.float32)
    scene["ego_current_state"][:4] = (0.0, 0.0, 1.0, 0.0)
    return scene


def write_learnable_scenes(out: Path, cfg, num: int = 24) -> Path:
    """``num`` random scenes in ``out`` whose ego futures drive a straight 1 -> 8 m ramp: a target a micro model can
    learn, so a few training steps move the loss."""
    from mdiff_jax.data import io

    rng = np.random.default_rng(0)
    for i in range(num):
        scene = random_scene(rng, cfg)
        scene["ego_agent_future"][:, 0] = np.linspace(1, 8, cfg.future_len)
        io.save_scene(out / f"scene_{i:03d}.npz", scene, cfg)
    return out


@pytest.fixture
def small_cfg():
    return small_data_config()


# The longest files first: the two xdist workers (one file at a time, `--dist loadfile`) then start on them and
# share the many short files at the end, instead of one worker starting the micro reproduction last, alone.
_LONGEST_FIRST = ("test_distributed.py", "test_reproduce.py", "test_pretrain.py", "test_grpo_run.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return _LONGEST_FIRST.index(name) if name in _LONGEST_FIRST else len(_LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order within each file is kept


# The second CI stage installs every optional extra: there a skip means a part went untested, so it fails, except
# where ../shared (the real-data fixtures, not in a clone) is absent, which `requires_shared` says.
_REQUIRE_OPTIONAL = bool(os.environ.get("MDIFF_REQUIRE_OPTIONAL"))


def _fail_if_optional_skipped(report) -> None:
    if _REQUIRE_OPTIONAL and report.skipped and "(../shared)" not in str(report.longrepr):
        report.outcome = "failed"
        report.longrepr = f"skipped under MDIFF_REQUIRE_OPTIONAL=1: {report.longrepr}"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    _fail_if_optional_skipped(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_if_optional_skipped(outcome.get_result())
