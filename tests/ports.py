"""Free TCP ports on 127.0.0.1 for the tests that start real servers (bench/procs.py has them,
with the role-process harness the benches share)."""

from __future__ import annotations

from bench.procs import free_port, free_port_pair

__all__ = ["free_port", "free_port_pair"]
