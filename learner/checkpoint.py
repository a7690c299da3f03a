"""Checkpoints: atomic (write, fsync, rename), the latest few kept, loaded with weights_only=True.

A checkpoint holds only tensors, numbers and strings (model and optimiser state, counters, the
config as JSON), so `torch.load(..., weights_only=True)` reads it without unpickling objects.
A torn or corrupt file is skipped with a warning and the next newest is used.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import torch

from shared.files import atomic_write

_log = logging.getLogger(__name__)

_NAME = re.compile(r"^ckpt-(\d{9})\.pt$")


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def save_checkpoint(run_dir: str | Path, step: int, payload: dict[str, Any], keep: int = 3) -> Path:
    """Write checkpoints/ckpt-<step>.pt atomically; delete all but the newest `keep`."""
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"ckpt-{step:09d}.pt"
    # durable: a resumed run starts from it, and older ones are deleted next
    atomic_write(path, lambda f: torch.save(payload, f), durable=True)
    for old in list_checkpoints(run_dir)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint files of a run, oldest first."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _NAME.match(p.name))


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load one checkpoint without unpickling arbitrary objects."""
    return torch.load(path, map_location="cpu", weights_only=True)


def load_latest(run_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest readable checkpoint of a run, or None. Unreadable ones are reported and skipped."""
    for path in reversed(list_checkpoints(run_dir)):
        try:
            return path, load_checkpoint(path)
        except Exception as e:  # torn write, truncated file, foreign content
            _log.warning("skipping unreadable %s: %s: %s", path, type(e).__name__, e)
    return None


def learner_payload(learner, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What a learner checkpoint holds."""
    return {
        "format": "lucidzero-checkpoint-1",
        "model": learner.model.state_dict(),
        "optimizer": learner.opt.state_dict(),
        "step": int(learner.step),
        "weights_version": int(learner.weights_version),
        "config_json": learner.cfg.to_json(),
        "config_hash": learner.cfg.config_hash(),
        "extra_json": json.dumps(extra or {}),
    }


def restore_learner(learner, payload: dict[str, Any]) -> dict[str, Any]:
    """Load a payload into a Learner; returns its `extra` dict."""
    learner.model.load_state_dict(payload["model"])
    learner.opt.load_state_dict(payload["optimizer"])
    learner.step = int(payload["step"])
    learner.weights_version = int(payload["weights_version"])
    return json.loads(payload.get("extra_json", "{}"))
