"""Shared test setup: headless MuJoCo, one thread per process, and opt-in slow tests.

The environment defaults are set at import, before any test module imports mujoco or torch, so
the renderer picks EGL and llvmpipe/OpenMP stay on one core (the machine has two, shared).
Tests marked `slow` (long learning checks, declared in pyproject.toml) are skipped with a reason
unless the `-m` expression mentions `slow`: plain `pytest` runs what CI runs and says what it left.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if "slow" in (config.getoption("-m") or ""):
        return
    skip_slow = pytest.mark.skip(reason="slow: opt-in with -m slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)
