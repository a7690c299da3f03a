"""Role processes, free ports and waiting: the harness of the benches and the integration tests.

`Procs` starts roles through the real CLI (`python -m launch.cli ...`, one log file a role under
<run_dir>/logs/), restarts, stops and kills them; `wait_for` polls a condition (failing early if a
role died); `free_port` / `free_port_pair` find ports to bind; `last_row` / `num` read the newest
row of a metrics CSV. tests/ import this module (bench/ cannot import tests/).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from shared.metrics import read_metrics

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A port nothing listens on right now (another process may take it before we bind)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_pair() -> int:
    """A port p with p and p + 1 free (the weights server binds its ROUTER on p, its PUB on p+1)."""
    for _ in range(100):
        p = free_port()
        try:
            with socket.socket() as s:
                s.bind(("127.0.0.1", p + 1))
            return p
        except OSError:
            continue
    raise RuntimeError("no free port pair on 127.0.0.1")


class Procs:
    """Role processes through the real CLI, logs in <run_dir>/logs/<name>.log; a restarted role
    (`start(name)` with no arguments: the same command) appends to the same log. `may_exit`:
    names `check_alive` lets end (a role run to completion)."""

    def __init__(self, run_dir: Path, may_exit: Iterable[str] = ()) -> None:
        self.run_dir = run_dir
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.args: dict[str, tuple[str, ...]] = {}
        self.may_exit = frozenset(may_exit)
        self.env = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1",
                    "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        args = args or self.args[name]  # a restart: the same command
        self.args[name] = args
        with open(self.run_dir / "logs" / f"{name}.log", "ab") as log:
            p = subprocess.Popen([sys.executable, "-m", "launch.cli", *args], cwd=ROOT,
                                 env=self.env, stdout=log, stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.run_dir / "logs" / f"{name}.log").read_text(errors="replace")

    def check_alive(self) -> None:
        """AssertionError with the log's tail if a role has exited (other than `may_exit`)."""
        for name, p in self.procs.items():
            if p.poll() is not None and name not in self.may_exit:
                raise AssertionError(f"{name} exited with {p.returncode}:\n"
                                     f"{self.log(name)[-3000:]}")

    def kill9(self, name: str) -> None:
        p = self.procs[name]
        assert p.poll() is None, f"{name} exited early:\n{self.log(name)[-3000:]}"
        p.send_signal(signal.SIGKILL)
        # SIGKILL cannot be caught, but the kernel still has to tear the process down: with
        # four training runs beside a test suite on 2 cores an actor took over 10 s to be
        # reaped once. What the fault tests check is what survives the kill, not its latency.
        p.wait(60)

    def stop(self, names: list[str], timeout_s: float = 30) -> dict[str, int | None]:
        """SIGTERM each of `names`, then wait; exit codes (None: still running at the timeout)."""
        for n in names:
            if self.procs[n].poll() is None:
                self.procs[n].send_signal(signal.SIGTERM)
        codes: dict[str, int | None] = {}
        for n in names:
            try:
                codes[n] = self.procs[n].wait(timeout_s)
            except subprocess.TimeoutExpired:
                codes[n] = None
        return codes

    def stop_all(self, timeout_s: float = 30) -> None:
        """SIGTERM every role, newest first (actors before the replay), killing what does not
        exit in `timeout_s`; forget them all."""
        codes = self.stop(list(reversed(self.procs)), timeout_s)
        for name, code in codes.items():
            if code is None:
                self.procs[name].kill()
                self.procs[name].wait(10)
        self.procs.clear()

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(10)


def wait_for(cond: Callable[[], object], timeout_s: float, what: str,
             procs: Procs | None = None, poll_s: float = 0.02) -> None:
    """Poll `cond` until true; AssertionError after `timeout_s`, or at once if one of `procs`
    has died."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if procs is not None:
            procs.check_alive()
        if cond():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def last_row(path: Path) -> dict[str, str]:
    """The newest row of a metrics CSV ({} if there is none yet)."""
    if not path.exists():
        return {}
    rows = read_metrics(path)
    return rows[-1] if rows else {}


def num(row: dict[str, str], key: str) -> float:
    """A metrics row's value as a number (0 where it is empty or absent)."""
    v = row.get(key, "")
    return float(v) if v not in ("", None) else 0.0
