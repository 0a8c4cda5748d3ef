"""Atomic file writes: a crash, a full disk or an exception mid-write keeps the previous file.

Used for everything a training run rewrites in place (checkpoints, ``summary.json``,
``config.yaml``, ``evaluation.json``, trimmed csv logs on resume).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

__all__ = ["atomic_open", "write_text_atomic"]


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "w"):
    """Open a temporary file beside ``path``; on a clean exit flush it to disk and rename it.

    A crash, a full disk or an exception mid-write leaves the previous ``path`` whole, never a
    truncated one, and no temporary file behind.
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, encoding=None if "b" in mode else "utf-8") as file:
            yield file
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through :func:`atomic_open`."""
    with atomic_open(path) as file:
        file.write(text)
