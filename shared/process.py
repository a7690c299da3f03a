"""Process plumbing every role uses: the config flags and their resolution, thread caps, the
stop flag that SIGINT/SIGTERM raise.

Roles (replay/, learner/, actor/) and launchers import it; it imports nothing of theirs.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from shared.config import PRESETS, ConfigError, RunConfig, config_from_dict, load_config


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """--config-json (what launchers pass: every role then runs the same config and hash), or
    --preset / --config / --set as for `lucidzero train`."""
    p.add_argument("--config-json", help="resolved config.json of the run (written by the "
                                         "launcher or `RunConfig.write`); overrides --preset")
    p.add_argument("--preset", default="inverted-pendulum",
                   help=", ".join(PRESETS))
    p.add_argument("--config", help="TOML file of overrides")
    p.add_argument("--set", dest="sets", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override one field (repeatable)")


def resolve_config(args: argparse.Namespace) -> RunConfig:
    if getattr(args, "config_json", None):
        body = json.loads(Path(args.config_json).read_text())
        cfg = config_from_dict(body["config"])
        stored = body.get("config_hash")
        if stored and stored != cfg.config_hash():
            raise ConfigError(f"{args.config_json}: stored hash {stored} != recomputed "
                              f"{cfg.config_hash()} (edited by hand, or another version)")
        return cfg
    return load_config(args.preset, args.config, args.sets)


def cap_threads() -> None:
    """Several processes share the cores: one torch and one llvmpipe thread each."""
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)


class StopFlag:
    """SIGINT / SIGTERM set it; loops check it between units of work.

    Installed with a `log`, it says so when the first signal comes, and a second signal aborts
    at once (exit 130) instead of waiting for the unit of work to finish."""

    def __init__(self) -> None:
        self.set = False
        self.signum = 0
        self._log: Callable[[str], None] | None = None
        self._what = ""

    def install(self, log: Callable[[str], None] | None = None,
                what: str = "after this step") -> StopFlag:
        self._log, self._what = log, f"{{}}: stopping {what} (again to abort)"
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.set and self._log is not None:
            sys.exit(130)
        self.set, self.signum = True, signum
        if self._log is not None:
            self._log(self._what.format(signal.Signals(signum).name))
