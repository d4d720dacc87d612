"""A lazy, deterministic, prefetching loader over a directory (or list file) of scene npz files.

Only the file index is held in memory; each file is read, validated and batched when it is needed, so a million
scenes cost a million paths. The order of an epoch is a permutation drawn from ``(seed, epoch)``, so a run that
resumes at a saved :class:`DataPosition` sees exactly the batches an uninterrupted run would have seen.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import jax
import numpy as np

from mdiff_jax.data.io import SceneFileError, load_scene
from mdiff_jax.data.scene import SCENE_KEYS, stack_scenes


def list_scene_files(source) -> list[Path]:
    """The sorted scene files of a directory (``*.npz``), or the paths listed in a text file (one per line).

    Relative paths in a list file are taken relative to the list file's folder; blank lines and lines starting with
    ``#`` are ignored.
    """
    source = Path(source)
    if source.is_dir():
        files = sorted(source.glob("*.npz"))
    elif source.is_file():
        lines = [ln.strip() for ln in source.read_text().splitlines()]
        files = [Path(ln) if Path(ln).is_absolute() else source.parent / ln for ln in lines if ln and ln[0] != "#"]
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
      source: a directory of ``*.npz`` files, a list file, or a sequence of paths.
      data_config: ``config.data``; every file is validated against it.
      skip_bad: False (default) raises on the first bad file; True skips bad files, logs a warning naming each, and
        records them in :attr:`skipped` (path -> reason) so they are reported, never silently dropped.
      keys: the scene keys to read.
      extra_prefixes: extra key prefixes to return as well (e.g. ``("sim_",)``).
    """

    def __init__(self, source, data_config, skip_bad: bool = False, keys=SCENE_KEYS, extra_prefixes=()):
        if isinstance(source, (str, Path)):
            self.files = list_scene_files(source)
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
    """

    def __init__(self, dataset: SceneDataset, batch_size: int, seed: int = 0, start: DataPosition = DataPosition(),
                 shuffle: bool = True, prefetch: int = 4, num_workers: int = 2, num_epochs: int | None = None,
                 to_device: Callable | None = jax.device_put):
        if batch_size > len(dataset):
            raise ValueError(f"batch_size {batch_size} exceeds the {len(dataset)} scenes of the dataset")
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
