"""The one log channel (shared/logs.py): every line names the role, warnings their logger."""

from __future__ import annotations

import io
import logging
import re
import subprocess
import sys
from pathlib import Path

from shared import logs

ROOT = Path(__file__).resolve().parents[1]
LINE = re.compile(r"^\d\d:\d\d:\d\d \[(?P<role>[^\]]+)\] (?P<rest>.*)$")


def _remove_role_handler() -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, logs._RoleHandler):
            root.removeHandler(h)
    root.setLevel(logging.WARNING)


def _lines(buf: io.StringIO) -> list[re.Match]:
    out = [LINE.match(s) for s in buf.getvalue().splitlines()]
    assert all(out), buf.getvalue()
    return out


def test_every_line_names_the_role_and_other_loggers_their_level_and_name():
    buf = io.StringIO()
    try:
        logs.setup("actor 3", stream=buf)
        logs.say("env steps 8000 (86/s)")
        logging.getLogger("shared.wire").warning("rejected %s: %s", "peer", "bad_frame")
        logging.getLogger("replay.server").info("unknown_peer after a reconnect")
        logging.getLogger("lucidzero").debug("below INFO: not shown")
        got = _lines(buf)
        assert [m["role"] for m in got] == ["actor 3"] * 3
        assert got[0]["rest"] == "env steps 8000 (86/s)"
        assert got[1]["rest"] == "WARNING shared.wire: rejected peer: bad_frame"
        assert got[2]["rest"] == "INFO replay.server: unknown_peer after a reconnect"
    finally:
        _remove_role_handler()


def test_setup_again_replaces_its_handler_and_an_exception_keeps_its_traceback():
    first, second = io.StringIO(), io.StringIO()
    try:
        logs.setup("learner", stream=first)
        logs.setup("inline", stream=second)
        try:
            raise ValueError("boom")
        except ValueError:
            logging.getLogger("learner.loop").exception("pictures failed")
        assert first.getvalue() == ""
        text = second.getvalue()
        assert text.splitlines()[0].endswith("[inline] ERROR learner.loop: pictures failed")
        assert "Traceback" in text and "ValueError: boom" in text
    finally:
        _remove_role_handler()


def test_a_role_process_logs_on_stderr_with_its_role_and_keeps_stdout_for_results(tmp_path):
    """A real `lucidzero evaluator` refused for want of a weights source: exit 2, the reason on
    stderr in the role's line format, nothing on stdout."""
    res = subprocess.run([sys.executable, "-m", "launch.cli", "evaluator", "--preset", "smoke",
                          "--run-dir", str(tmp_path / "r")], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert res.stdout == ""
    got = _lines(io.StringIO(res.stderr))
    assert {m["role"] for m in got} == {"evaluator"}
    assert any("give --learner ADDR and/or --weights-shm NAME" in m["rest"] for m in got)
