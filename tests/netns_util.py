"""Two network namespaces joined by a veth pair, made (and removed) by the tests that need a
network other hosts would use: ns1 holds 10.77.0.1/24 on veth1, ns2 10.77.0.2/24 on veth2.

These addresses exist only inside the namespaces; the host's own network is not touched (the
veth ends are created directly in them), so all traffic stays on this machine. Needs root (CI
runs as root); `skip_reason()` says why not where namespaces cannot be made.
"""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NS1_ADDR, NS2_ADDR = "10.77.0.1", "10.77.0.2"
_count = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def skip_reason() -> str | None:
    """None if this process may make network namespaces, else why not."""
    if shutil.which("ip") is None:
        return "iproute2 `ip` is not installed"
    name = f"lzprobe{os.getpid()}"
    try:
        r = _ip("netns", "add", name, check=False)
    except (OSError, subprocess.SubprocessError) as e:
        return f"`ip netns add` failed: {e}"
    if r.returncode != 0:
        return (f"cannot make network namespaces here (`ip netns add` said: "
                f"{r.stderr.strip() or r.returncode}); needs root / CAP_SYS_ADMIN")
    _ip("netns", "del", name, check=False)
    return None


class NetnsPair:
    """ns1 <-veth-> ns2. Use as a context manager; processes started with `popen` are killed
    and both namespaces deleted on exit, whatever happened."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}x{next(_count)}"
        self.ns1, self.ns2 = f"lz{tag}a", f"lz{tag}b"
        self.veth1, self.veth2 = "veth1", "veth2"
        self.addr1, self.addr2 = NS1_ADDR, NS2_ADDR
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> NetnsPair:
        try:
            _ip("netns", "add", self.ns1)
            _ip("netns", "add", self.ns2)
            _ip("link", "add", self.veth1, "netns", self.ns1, "type", "veth",
                "peer", "name", self.veth2, "netns", self.ns2)
            for ns, dev, addr in ((self.ns1, self.veth1, self.addr1),
                                  (self.ns2, self.veth2, self.addr2)):
                _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                _ip("-n", ns, "link", "set", dev, "up")
                _ip("-n", ns, "link", "set", "lo", "up")
            self.wait_reachable()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def run(self, ns: str, *cmd: str, timeout: float = 60, **kw) -> subprocess.CompletedProcess:
        kw.setdefault("capture_output", True)
        kw.setdefault("text", True)
        return subprocess.run([*self.prefix(ns), *cmd], timeout=timeout, cwd=ROOT, **kw)

    def popen(self, ns: str, *cmd: str, log: Path, env: dict | None = None) -> subprocess.Popen:
        """Start `cmd` in namespace `ns` (its own process group), output to `log`."""
        with open(log, "ab") as f:
            p = subprocess.Popen([*self.prefix(ns), *cmd], cwd=ROOT, env=env, stdout=f,
                                 stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def link_states(self) -> tuple[str, str]:
        """Operational state of veth1 and veth2 (UP, DOWN, LOWERLAYERDOWN, ...)."""
        out = []
        for ns, dev in ((self.ns1, self.veth1), (self.ns2, self.veth2)):
            r = _ip("-n", ns, "-br", "link", "show", "dev", dev, check=False)
            out.append(r.stdout.split()[1] if len(r.stdout.split()) > 1 else "?")
        return out[0], out[1]

    def wait_reachable(self, timeout_s: float = 10) -> None:
        """Until both veth ends are up (carrier on both sides)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.link_states() == ("UP", "UP"):
                return
            time.sleep(0.1)
        raise RuntimeError(f"veth pair not up: {self.link_states()}")

    def set_link(self, up: bool) -> None:
        """Cut (or restore) the link: veth2 down in ns2."""
        _ip("-n", self.ns2, "link", "set", self.veth2, "up" if up else "down")
        if up:
            self.wait_reachable()

    @staticmethod
    def stop(p: subprocess.Popen, timeout_s: float) -> int | None:
        """SIGTERM, wait; SIGKILL the whole process group if it does not exit in time."""
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(10)
            return None

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                p.wait(10)
        for ns in (self.ns1, self.ns2):
            # Anything still running in a namespace (a grandchild that left its group) dies too.
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)
