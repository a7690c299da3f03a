"""Atomic file writes: the one way LucidZero replaces a file that a reader (or a restart) may
open at any moment.

`atomic_write(path, write, durable=...)` writes to a hidden temporary file beside `path`, then
renames it over `path` (POSIX rename is atomic: a reader sees the old file or the new one,
never half of one). `durable` says what a power cut may cost, and every caller says it at the
call:

- `durable=True`: fsync the file before the rename and the directory after it, so once the call
  returns the new content survives a power cut (checkpoints; the replay's dedupe snapshot under
  `--fsync always`, which must be on disk before the log files it covers are deleted).
- `durable=False`: no fsync (status and config files that the next run or the next second
  rewrites anyway; a crash of the process, not of the host, still leaves a whole file).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def fsync_dir(path: str | Path) -> None:
    """fsync a directory, so the renames and unlinks in it are on disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], *, durable: bool
                 ) -> Path:
    """Replace `path` with what `write(f)` writes into a binary file (see the module docstring).
    The temporary file is `.<name>.tmp` in the same directory; it is removed if `write` fails."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    if durable:
        fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str, *, durable: bool) -> Path:
    """`atomic_write` of UTF-8 text."""
    data = text.encode()
    return atomic_write(path, lambda f: f.write(data), durable=durable)
