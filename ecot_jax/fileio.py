"""Atomic file writes: a reader sees the old file or the complete new one, never a partial one.

Everything the project caches or exports (dataset statistics, the reasoning cache, checkpoint
extras, safetensors shards) is written through `atomic_path`, so a run killed mid-write leaves
no half file behind that a later run would trust:

>>> import pathlib, tempfile
>>> target = pathlib.Path(tempfile.mkdtemp()) / "stats.json"
>>> with atomic_path(target) as tmp:
...     _ = open(tmp, "w").write("{}")
>>> target.read_text(), sorted(p.name for p in target.parent.iterdir())
('{}', ['stats.json'])
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yields a fresh temp path beside `path`; renames it over `path` when the block succeeds.

    The temp file lives in the same directory (so the rename is atomic on one filesystem) and
    is removed if the block raises, including on KeyboardInterrupt.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=directory)
    os.close(handle)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
