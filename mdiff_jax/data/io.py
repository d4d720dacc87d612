"""Reading and writing scene files, with validation at the boundary.

Every file that is read is checked against :func:`mdiff_jax.data.scene.scene_spec`; a problem raises
:class:`SceneFileError` naming the file, the key, what was found and what was expected.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from mdiff_jax.data.scene import SCENE_KEYS, FieldSpec, scene_spec


class SceneFileError(ValueError):
    """A scene file is unreadable or does not match the configured format."""

    def __init__(self, path, message: str, key: str | None = None):
        self.path = str(path)
        self.key = key
        where = f"{self.path}: key '{key}'" if key is not None else self.path
        super().__init__(f"{where}: {message}")


def check_field(path, key: str, value: np.ndarray, spec: FieldSpec) -> None:
    """Raises SceneFileError if ``value`` does not have the spec's shape and dtype or holds NaN/Inf."""
    if value.shape != spec.shape:
        raise SceneFileError(path, f"shape {value.shape}, expected {spec.shape}", key)
    if value.dtype != spec.dtype:
        raise SceneFileError(path, f"dtype {value.dtype}, expected {spec.dtype}", key)
    if value.dtype.kind == "f" and not np.isfinite(value).all():
        bad = np.argwhere(~np.isfinite(value))[0]
        raise SceneFileError(
            path, f"non-finite value {value[tuple(bad)]} at index {tuple(int(i) for i in bad)}, expected finite", key
        )


def validate_scene(scene: Mapping[str, np.ndarray], data_config, path="<memory>", keys: Iterable[str] = SCENE_KEYS):
    """Checks that ``scene`` holds every key in ``keys`` with the configured shape and dtype."""
    spec = scene_spec(data_config)
    for key in keys:
        if key not in scene:
            present = ", ".join(sorted(scene.keys())) or "none"
            raise SceneFileError(path, f"missing (keys present: {present}), expected shape {spec[key].shape}", key)
        check_field(path, key, np.asarray(scene[key]), spec[key])


def load_scene(path, data_config, keys: Iterable[str] = SCENE_KEYS, extra_prefixes: tuple[str, ...] = ()) -> dict:
    """Reads and validates one scene npz.

    Args:
      path: the ``.npz`` file.
      data_config: ``config.data`` (the sizes to check against).
      keys: the scene keys to read (all by default).
      extra_prefixes: also return the keys starting with these prefixes (e.g. ``("sim_",)``), unvalidated
        except for being readable.

    Returns:
      A dict of numpy arrays.

    Raises:
      SceneFileError: the file is unreadable, or a key is missing, misshaped, of the wrong dtype or non-finite.
    """
    path = Path(path)
    keys = tuple(keys)
    try:
        with np.load(path, allow_pickle=False) as npz:
            names = set(npz.files)
            wanted = [k for k in keys if k in names]
            wanted += [k for k in sorted(names) if extra_prefixes and k.startswith(extra_prefixes) and k not in keys]
            scene = {k: npz[k] for k in wanted}
    except FileNotFoundError:
        raise SceneFileError(path, "no such file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise SceneFileError(path, f"unreadable npz ({type(e).__name__}: {e})") from e
    validate_scene(scene, data_config, path, keys)
    return scene


def save_scene(path, scene: Mapping[str, np.ndarray], data_config, compress: bool = True) -> None:
    """Validates and writes one scene npz atomically (a crash never leaves a half-written file at ``path``).

    Args:
      path: destination ``.npz``.
      scene: the scene keys plus any extra (``sim_*``, ``meta_*``) arrays.
      data_config: ``config.data``.
      compress: zlib-compress the members. Scenes are mostly zero padding, so this shrinks them several-fold for
        a small read cost.
    """
    path = Path(path)
    validate_scene(scene, data_config, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            (np.savez_compressed if compress else np.savez)(f, **{k: np.asarray(v) for k, v in scene.items()})
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; scene files are ordinary data
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
