"""A lazy, deterministic, prefetching loader over a directory (or list file) of scene npz files.

Only the file index is held in memory; each file is read, validated and batched when it is needed, so a million
scenes cost a million paths. The order of an epoch is a permutation drawn from ``(seed, epoch)``, so a run that
resumes at a saved :class:`DataPosition` sees exactly the batches an uninterrupted run would have seen.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import logging
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import jax
import numpy as np

from mdiff_jax.data.io import SceneFileError, load_scene
from mdiff_jax.data.scene import SCENE_KEYS, stack_scenes


class SceneListError(ValueError):
    """A scene list file is unreadable or holds something other than scene file names (the message names both)."""


def _list_entries(listing: Path) -> list:
    """The raw entries of a list file: a JSON list (``*.json``) or one path a line (``#`` comments, blanks skipped)."""
    try:
        text = listing.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{listing}: no such list file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneListError(f"{listing}: unreadable list file ({type(e).__name__}: {e})") from e
    if listing.suffix.lower() != ".json":
        return [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    try:
        entries = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneListError(f"{listing}: not valid JSON ({e})") from None
    if not isinstance(entries, list):
        raise SceneListError(f"{listing}: expected a JSON list of npz file names, got a {type(entries).__name__}")
    for i, entry in enumerate(entries):
        if not isinstance(entry, str) or not entry.strip():
            raise SceneListError(f"{listing}: entry {i} is {entry!r}, expected an npz file name")
    return entries


def _split_list_source(source: str) -> tuple[Path, Path | None]:
    """``FOLDER:LIST.json`` -> (list, folder); anything else -> (path, None)."""
    folder, sep, listing = source.rpartition(":")
    if sep and folder and listing.lower().endswith(".json") and not Path(source).exists():
        return Path(listing), Path(folder)
    return Path(source), None


def list_scene_files(source, root=None) -> list[Path]:
    """The scene files of a data source, in a fixed order.

    Args:
      source: one of
        * a directory: its ``*.npz`` files, sorted;
        * a JSON list of npz file names (Diffusion Planner's ``--train_set_list``), order kept; relative names are
          taken in ``root`` (the reference's ``--train_set`` folder), by default the list's own folder;
        * ``FOLDER:LIST.json``: the same list with ``root = FOLDER`` (one string, for ``config.data.dir``);
        * a text list file: one path a line, relative paths from the list's folder (or ``root``); blank lines and
          lines starting with ``#`` are ignored.
      root: the folder that relative list entries are taken in (lists only).

    Raises:
      FileNotFoundError: the source, or a listed file, does not exist (naming the list, the entry and its path).
      SceneListError: a list file is unreadable or not a list of file names.
    """
    if isinstance(source, str):
        source, folder = _split_list_source(source)
        root = folder if root is None else root
    source = Path(source)
    if source.is_dir():
        files = sorted(source.glob("*.npz"))
    elif source.is_file() or source.suffix.lower() == ".json":
        base = Path(root) if root is not None else source.parent
        entries = _list_entries(source)
        files = [Path(e) if Path(e).is_absolute() else base / e for e in entries]
        missing = [i for i, f in enumerate(files) if not f.is_file()]
        if missing:
            i = missing[0]
            more = f" ({len(missing) - 1} more of the {len(files)} entries missing)" if len(missing) > 1 else ""
            raise FileNotFoundError(f"{source}: entry {i} '{entries[i]}' -> {files[i]}: no such file{more}")
    else:
        raise FileNotFoundError(f"{source}: no such directory or list file")
    if not files:
        raise FileNotFoundError(f"{source}: no scene files (*.npz) found")
    return files


@dataclasses.dataclass(frozen=True)
class DataPosition:
    """Where a loader stands: ``index`` files of epoch ``epoch`` already consumed."""

    epoch: int = 0
    index: int = 0


class SceneDataset:
    """An index of scene files, read on demand.

    Args:
      source: a directory of ``*.npz`` files, a list file (JSON or text, see :func:`list_scene_files`), or a
        sequence of paths.
      data_config: ``config.data``; every file is validated against it.
      skip_bad: False (default) raises on the first bad file; True skips bad files, logs a warning naming each, and
        records them in :attr:`skipped` (path -> reason) so they are reported, never silently dropped.
      keys: the scene keys to read.
      extra_prefixes: extra key prefixes to return as well (e.g. ``("sim_",)``).
      root: the folder relative entries of a list file are taken in (default: the list's folder).
    """

    def __init__(self, source, data_config, skip_bad: bool = False, keys=SCENE_KEYS, extra_prefixes=(), root=None):
        if isinstance(source, (str, Path)):
            self.files = list_scene_files(source, root)
        else:
            self.files = [Path(p) for p in source]
        self.data_config = data_config
        self.skip_bad = skip_bad
        self.keys = tuple(keys)
        self.extra_prefixes = tuple(extra_prefixes)
        self.skipped: dict[str, str] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.files)

    def read(self, i: int) -> dict | None:
        """Scene ``i``, or None if it is bad and ``skip_bad`` is set."""
        try:
            return load_scene(self.files[i], self.data_config, self.keys, self.extra_prefixes)
        except SceneFileError as e:
            if not self.skip_bad:
                raise
            with self._lock:
                if e.path not in self.skipped:
                    self.skipped[e.path] = str(e)
                    logging.warning("skipping bad scene file (%d skipped so far): %s", len(self.skipped), e)
            return None

    def validate_all(self) -> dict[str, str]:
        """Reads every file once; returns the bad ones (path -> reason). Raises on the first unless ``skip_bad``."""
        for i in range(len(self)):
            self.read(i)
        return dict(self.skipped)

    def epoch_order(self, seed: int, epoch: int, shuffle: bool = True) -> np.ndarray:
        """The file order of one epoch: a permutation drawn from ``(seed, epoch)`` alone."""
        if not shuffle:
            return np.arange(len(self))
        return np.random.default_rng([seed, epoch]).permutation(len(self))


class BatchIterator:
    """Yields ``(batch, position_after)`` forever (epoch after epoch), reading ahead in background threads.

    A batch is a dict of stacked numpy arrays (leading axis ``batch_size``); the last incomplete batch of an epoch is
    dropped, as the reference's ``drop_last``. ``position_after`` is the :class:`DataPosition` to save with a
    checkpoint taken after this batch. Bad files (with ``skip_bad``) are passed over and the batch is filled from the
    following files, so batch sizes never change.

    Args:
      dataset: the :class:`SceneDataset`.
      batch_size: scenes per batch.
      seed: shuffling seed.
      start: where to begin (from a checkpoint).
      shuffle: draw a new order each epoch; False keeps file order (evaluation).
      prefetch: batches read ahead.
      num_workers: threads reading files (npz decompression releases the GIL).
      num_epochs: stop after this many epochs (None: never).
      to_device: applied to each batch in the background thread (default ``jax.device_put``, so batches arrive as
        jax arrays; pass a sharded put for data parallelism, or None to keep numpy).
      rows: ``(lo, hi)``: read only rows ``lo:hi`` of each global batch of ``batch_size`` (one process's share
        when several processes train together); the position still advances by the whole
        global batch, so every process stands at the same :class:`DataPosition`. None: the whole batch.

    With ``rows`` a strict part of the batch, a bad file (``skip_bad``) cannot be replaced by a following file
    (the other processes' rows would shift without their knowing); its row repeats the first good scene of this
    process's rows instead (logged), and rows that are all bad raise.
    """

    def __init__(self, dataset: SceneDataset, batch_size: int, seed: int = 0, start: DataPosition = DataPosition(),
                 shuffle: bool = True, prefetch: int = 4, num_workers: int = 2, num_epochs: int | None = None,
                 to_device: Callable | None = jax.device_put, rows: tuple[int, int] | None = None):
        if batch_size > len(dataset):
            raise ValueError(f"batch_size {batch_size} exceeds the {len(dataset)} scenes of the dataset")
        if rows is not None and not 0 <= rows[0] < rows[1] <= batch_size:
            raise ValueError(f"rows {rows} are not a part of a batch of {batch_size}")
        self.rows = None if rows is None or tuple(rows) == (0, batch_size) else (int(rows[0]), int(rows[1]))
        self.dataset, self.batch_size, self.seed, self.shuffle = dataset, batch_size, seed, shuffle
        self.num_epochs = num_epochs
        self._to_device = to_device or (lambda batch: batch)
        self._position = start
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
        self._stop = threading.Event()
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, num_workers))
        self._thread = threading.Thread(target=self._produce, daemon=True)
        self._thread.start()

    def _batches(self) -> Iterator[tuple[dict, DataPosition]]:
        if self.rows is not None:
            yield from self._row_batches()
            return
        epoch, index = self._position.epoch, self._position.index
        while self.num_epochs is None or epoch < self.num_epochs:
            order = self.dataset.epoch_order(self.seed, epoch, self.shuffle)
            yielded, started_at = 0, index
            while True:
                scenes = []
                while len(scenes) < self.batch_size and index < len(order):
                    take = order[index:index + self.batch_size - len(scenes)]
                    index += len(take)
                    scenes += [s for s in self._pool.map(self.dataset.read, take) if s is not None]
                if len(scenes) < self.batch_size:
                    break
                yielded += 1
                yield stack_scenes(scenes, tuple(scenes[0].keys())), DataPosition(epoch, index)
            if self.dataset.skipped:
                logging.warning("epoch %d: %d bad scene files skipped: %s", epoch, len(self.dataset.skipped),
                                ", ".join(sorted(self.dataset.skipped)))
            if yielded == 0 and started_at == 0:
                raise SceneFileError(self.dataset.files[0].parent,
                                     f"fewer readable scene files than one batch of {self.batch_size}")
            epoch, index = epoch + 1, 0

    def _row_batches(self) -> Iterator[tuple[dict, DataPosition]]:
        """Rows ``lo:hi`` of each global batch; the epoch's batches are whole ``batch_size`` slices of its order."""
        lo, hi = self.rows
        epoch, index = self._position.epoch, self._position.index
        while self.num_epochs is None or epoch < self.num_epochs:
            order = self.dataset.epoch_order(self.seed, epoch, self.shuffle)
            while index + self.batch_size <= len(order):
                take = order[index + lo:index + hi]
                scenes = list(self._pool.map(self.dataset.read, take))
                good = [s for s in scenes if s is not None]
                if not good:
                    raise SceneFileError(self.dataset.files[take[0]].parent,
                                         f"all {len(take)} scene files of rows {lo}:{hi} of a batch are bad")
                if len(good) < len(scenes):
                    logging.warning("epoch %d, position %d: %d bad scene files of rows %d:%d repeat another scene",
                                    epoch, index, len(scenes) - len(good), lo, hi)
                    scenes = [s if s is not None else good[0] for s in scenes]
                index += self.batch_size
                yield stack_scenes(scenes, tuple(scenes[0].keys())), DataPosition(epoch, index)
            epoch, index = epoch + 1, 0

    def _produce(self) -> None:
        try:
            for batch, position in self._batches():
                item = (self._to_device(batch), position)
                while not self._stop.is_set():
                    try:
                        self._queue.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
            self._queue.put(StopIteration())
        except BaseException as e:  # surfaced in the consumer's thread
            self._queue.put(e)

    def __iter__(self) -> BatchIterator:
        return self

    def __next__(self) -> tuple[dict, DataPosition]:
        item = self._queue.get()
        if isinstance(item, StopIteration):
            raise item
        if isinstance(item, BaseException):
            self.close()
            raise item
        return item

    def close(self) -> None:
        """Stops the background reader."""
        self._stop.set()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> BatchIterator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def steps_per_epoch(num_scenes: int, batch_size: int) -> int:
    """Batches per epoch with ``drop_last``."""
    return num_scenes // batch_size


def read_batch(dataset: SceneDataset, indices: Sequence[int]) -> dict:
    """Reads the given scenes (no shuffling) into one stacked batch; bad files raise regardless of ``skip_bad``."""
    scenes = [load_scene(dataset.files[i], dataset.data_config, dataset.keys, dataset.extra_prefixes)
              for i in indices]
    return stack_scenes(scenes, tuple(scenes[0].keys()))
