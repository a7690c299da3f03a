"""One logging channel for every process: Python `logging`, one handler on stderr, the role in
every line.

A role's entry point calls `setup("actor 3")` once; from then on every line any module logs,
through the role's own `say` callable or through a module logger (`logging.getLogger(__name__)`),
reads

    11:02:03 [actor 3] env steps 8000 (86/s), weights v12, ...
    11:02:04 [actor 3] WARNING shared.wire: rejected a message: bad_frame ...

INFO lines of the project's own narrative (the `lucidzero` logger, what `say` writes) carry no
level or logger name; everything else says both. Stdout is left to a command's results (the JSON
summary of `train`, `bench --json`), so `2>` separates the log from them.

Library classes take a `log: Callable[[str], None]` (tests pass `list.append`); their default is
`say`, so what they say reaches this channel whoever made them.
"""

from __future__ import annotations

import logging
import sys
from typing import TextIO

NARRATIVE = "lucidzero"
"""The logger `say` writes to."""

_narrative = logging.getLogger(NARRATIVE)


def say(line: str) -> None:
    """Log one line of the role's narrative (INFO on the `lucidzero` logger)."""
    _narrative.info(line)


class RoleFormatter(logging.Formatter):
    """`HH:MM:SS [role] message`; other loggers' lines and levels other than INFO also name
    their level and logger."""

    def __init__(self, role: str) -> None:
        super().__init__(datefmt="%H:%M:%S")
        self.role = role

    def format(self, record: logging.LogRecord) -> str:
        head = f"{self.formatTime(record, self.datefmt)} [{self.role}]"
        if record.levelno != logging.INFO or record.name != NARRATIVE:
            head += f" {record.levelname} {record.name}:"
        text = f"{head} {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class _RoleHandler(logging.StreamHandler):
    """The handler `setup` installs (found again and replaced by a later `setup`). Without a
    stream of its own it writes to whatever `sys.stderr` is at the time of each line."""

    def __init__(self, stream: TextIO | None) -> None:
        self._own = stream
        super().__init__(stream)

    @property
    def stream(self) -> TextIO:  # type: ignore[override]
        return self._own if self._own is not None else sys.stderr

    @stream.setter
    def stream(self, value: TextIO | None) -> None:
        self._own = value


def setup(role: str, level: int = logging.INFO, stream: TextIO | None = None) -> None:
    """Send every logger's records at `level` and above to `stream` (stderr), each line naming
    `role`. Called again (a test, or a process that changes role), it replaces its handler."""
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, _RoleHandler):
            root.removeHandler(h)
    handler = _RoleHandler(stream)
    handler.setFormatter(RoleFormatter(role))
    root.addHandler(handler)
    root.setLevel(level)
