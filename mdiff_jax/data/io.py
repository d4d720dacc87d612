"""Reading and writing scene files, with validation at the boundary.

Every file that is read is checked against :func:`mdiff_jax.data.scene.scene_spec`; a problem raises
:class:`SceneFileError` naming the file, the key, what was found and what was expected.
"""

from __future__ import annotations

import io
import os
import struct
import tempfile
import threading
import zipfile
import zlib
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


# np.load parses each .npy header with ast.literal_eval, i.e. compile(), which CPython 3.11 does not make safe to run
# from several threads at once: the loader's reader threads crashed a pre-training run with "SystemError: AST
# constructor recursion depth mismatch". Members are inflated outside the lock (zlib releases the GIL) and only the
# header parse and the copy into an array are serialised.
_NPY_PARSE_LOCK = threading.Lock()


def _read_member(npz, key: str) -> np.ndarray:
    raw = npz.zip.read(f"{key}.npy")
    with _NPY_PARSE_LOCK:
        return np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)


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
            scene = {k: _read_member(npz, k) for k in wanted}
    except FileNotFoundError:
        raise SceneFileError(path, "no such file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, KeyError) as e:
        raise SceneFileError(path, f"unreadable npz ({type(e).__name__}: {e})") from e
    validate_scene(scene, data_config, path, keys)
    return scene


# Deflate level of compressed scene files: level 1 is ~2x faster to write than np.savez_compressed's 6 and the files
# are ~4 % larger (scenes are mostly zero padding, which every level squeezes alike).
COMPRESS_LEVEL = 1
_STORED_BELOW = 512  # bytes: members smaller than this are stored (deflate would gain a few bytes at some cost)
_ZIP_DOS_DATE = (1 << 5) | 1  # 1980-01-01 00:00, so files are byte-identical for identical arrays
_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")  # zipfile.structFileHeader
_CENTRAL_HEADER = struct.Struct("<4s4B4HL2L5H2L")  # zipfile.structCentralDir
_END_RECORD = struct.Struct("<4s4H2LH")  # zipfile.structEndArchive


_NPY_HEADERS: dict = {}  # (dtype, shape, Fortran order) -> .npy header bytes


def _npy_bytes(array: np.ndarray) -> bytes:
    """The bytes ``np.lib.format.write_array(f, array, allow_pickle=False)`` writes (its headers cached)."""
    fortran = array.flags.f_contiguous and not array.flags.c_contiguous
    key = (array.dtype, array.shape, fortran)
    header = _NPY_HEADERS.get(key)
    if header is None:
        buffer = io.BytesIO()
        np.lib.format.write_array(buffer, array, allow_pickle=False)
        data = buffer.getvalue()
        _NPY_HEADERS[key] = data[: len(data) - array.nbytes]
        return data
    return header + array.tobytes("F" if fortran else "C")


def write_npz(file, arrays: Mapping[str, np.ndarray], compress: bool = True) -> None:
    """Writes ``arrays`` to an open binary file as an npz archive that ``np.load`` reads like ``np.savez``'s.

    One ``name.npy`` member per array (``np.lib.format`` serialisation, no pickles), each deflated at
    :data:`COMPRESS_LEVEL` if ``compress`` (tiny members are stored), assembled in memory and written at once: per
    scene this is ~2x faster than ``np.savez_compressed`` (zlib level 6, one zipfile stream per member). Plain zip
    (no zip64): an archive must stay under 4 GiB.
    """
    chunks, central, offset = [], [], 0
    for key, value in arrays.items():
        data = _npy_bytes(np.asarray(value))
        name = f"{key}.npy".encode()
        flags = 0 if name.isascii() else 0x800  # bit 11: the name is UTF-8
        crc, size = zlib.crc32(data), len(data)
        method = zipfile.ZIP_STORED
        if compress and size >= _STORED_BELOW:
            data = zlib.compress(data, COMPRESS_LEVEL, wbits=-15)  # raw deflate, as zip members hold
            method = zipfile.ZIP_DEFLATED
        version = 20 if method == zipfile.ZIP_DEFLATED else 10
        header = _LOCAL_HEADER.pack(b"PK\003\004", version, 0, flags, method, 0, _ZIP_DOS_DATE, crc, len(data), size,
                                    len(name), 0)
        chunks += [header, name, data]
        central.append(_CENTRAL_HEADER.pack(b"PK\001\002", 20, 3, version, 0, flags, method, 0, _ZIP_DOS_DATE, crc,
                                            len(data), size, len(name), 0, 0, 0, 0, 0o644 << 16, offset) + name)
        offset += len(header) + len(name) + len(data)
    if offset + sum(map(len, central)) >= 1 << 32 or len(central) >= 1 << 16:
        raise ValueError("write_npz: archive too large for plain zip")
    directory = b"".join(central)
    end = _END_RECORD.pack(b"PK\005\006", 0, 0, len(central), len(central), len(directory), offset, 0)
    file.write(b"".join(chunks + [directory, end]))


def save_scene(path, scene: Mapping[str, np.ndarray], data_config, compress: bool = True) -> None:
    """Validates and writes one scene npz atomically (a crash never leaves a half-written file at ``path``).

    Args:
      path: destination ``.npz``.
      scene: the scene keys plus any extra (``sim_*``, ``meta_*``) arrays.
      data_config: ``config.data``.
      compress: deflate the members (:func:`write_npz`). Scenes are mostly zero padding, so this shrinks them about
        4x for a small read cost.
    """
    path = Path(path)
    validate_scene(scene, data_config, path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            write_npz(f, scene, compress)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; scene files are ordinary data
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
