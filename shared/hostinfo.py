"""What a run ran on: one JSON line per start of a training loop, in `<run_dir>/hosts.jsonl`.

A seeded run is repeatable only on the same code, packages and CPU kind: the same preset and
seed took other courses on a Xeon and on two AMD EPYCs sold under one model name, one with
AVX512 and one without (README, "How much a rerun varies"). So each start (a first start and every resume) appends what decides
that: the code's git commit, the CPU model and its vector extensions, the Python and package
versions, and the torch thread count. Reading it back needs nothing but `json.loads` per line.
"""
from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

HOSTS_FILE = "hosts.jsonl"
PACKAGES = ("torch", "mujoco", "gymnasium", "numpy", "pyzmq", "msgpack",
            "opencv-python-headless")
_VECTOR_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "neon", "asimd")


def _cpu() -> dict[str, Any]:
    model, flags = None, set()
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(value.split())
    return {"model": model or platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "vector": [f for f in _VECTOR_FLAGS if f in flags]}


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _commit() -> str | None:
    """The checkout's commit (with '+dirty' when files differ from it), or None outside git."""
    here = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def host_record(role: str, **extra: Any) -> dict[str, Any]:
    """What this process runs on: commit, CPU, Python, package versions, torch threads."""
    return {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "role": role,
            "host": platform.node(), "commit": _commit(), "cpu": _cpu(),
            "python": platform.python_version(),
            "packages": {name: _version(name) for name in PACKAGES},
            "torch_threads": torch.get_num_threads(), **extra}


def append_host_record(run_dir: str | Path, role: str, **extra: Any) -> dict[str, Any]:
    """Append this process's host record to `<run_dir>/hosts.jsonl`; return it."""
    record = host_record(role, **extra)
    with open(Path(run_dir) / HOSTS_FILE, "a", encoding="utf-8") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
    return record
