"""Console hygiene for the experiment programs."""

from __future__ import annotations

import logging


class _DropLibraryInfo(logging.Filter):
    """Drops INFO (and lower) records emitted from inside the given packages; warnings and errors pass."""

    def __init__(self, packages: tuple[str, ...]):
        super().__init__()
        self._markers = tuple(f"/{p}/" for p in packages)

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno > logging.INFO or not any(m in record.pathname for m in self._markers)


def quiet_libraries(packages: tuple[str, ...] = ("orbax", "etils", "jax")) -> None:
    """Keeps the console to our own progress lines: orbax logs every save step at INFO through absl."""
    drop = _DropLibraryInfo(packages)
    for name in ("absl", ""):
        logger = logging.getLogger(name)
        logger.addFilter(drop)
        for handler in logger.handlers:
            handler.addFilter(drop)
