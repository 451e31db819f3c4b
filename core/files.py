"""Atomic file writes: a reader sees the old file or the whole new one, never a part.

Every file the project writes for a user (checkpoints, policies, shield indexes, reports,
plots, summaries) goes through here: the content is written to a temporary file in the
same folder, flushed to disk, and renamed over the target (``os.replace``, atomic on
POSIX and Windows within one file system). A failed write leaves the old file in place
and no temporary behind.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path beside ``path`` for a writer that wants a file name
    (``savefig``, ``onnx.save``); when the block ends without an exception the written
    file is synced and renamed onto ``path``, otherwise it is removed."""
    path = Path(path)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str, encoding: str = "utf-8") -> Path:
    """Writes ``data`` (text is encoded with ``encoding``) to ``path`` atomically; returns the path."""
    raw = data.encode(encoding) if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        tmp.write_bytes(raw)
    return Path(path)


def relative(path: str | Path) -> str:
    """``path`` relative to the working directory, as provenance records paths (the commands it
    records run from there): no machine's absolute paths."""
    try:
        return os.path.relpath(Path(path).resolve(), Path.cwd().resolve())
    except ValueError:  # another drive (Windows): nothing relative exists
        return str(path)
