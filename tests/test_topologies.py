"""One training loop, two topologies: the smoke run through `lucidzero train --inline` and
through `launch/local.sh` (replay, learner, 2 actors, evaluator as real processes on real
sockets) leaves the same things behind, checked by the same assertions."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ports import free_port_pair

from learner.checkpoint import list_checkpoints, load_checkpoint
from shared.config import load_config
from shared.metrics import EvalRecord, read_metrics

REPO = Path(__file__).resolve().parents[1]
STEPS = 300
SETS = [f"train.training_steps={STEPS}", "eval.every_updates=50"]




def _run(topology: str, run_dir: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", LP_NUM_THREADS="1", OMP_NUM_THREADS="1",
               LUCIDZERO_SKIP_APT="1")
    sets = [a for kv in SETS for a in ("--set", kv)]
    if topology == "inline":
        cmd = [sys.executable, "-m", "launch.cli", "train", "--inline", "--preset", "smoke",
               "--run-dir", str(run_dir), *sets]
    else:
        env["LUCIDZERO_REPLAY_PORT"] = str(free_port_pair())
        env["LUCIDZERO_LEARNER_PORT"] = str(free_port_pair())
        cmd = ["bash", str(REPO / "launch" / "local.sh"), "--preset", "smoke", "--run-dir",
               str(run_dir), "--steps", str(STEPS), *sets]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=400)


@pytest.mark.parametrize("topology", ["inline", "distributed"])
def test_smoke_run_leaves_the_same_results_in_both_topologies(tmp_path, topology):
    run_dir = tmp_path / "run"
    res = _run(topology, run_dir)
    assert res.returncode == 0, (res.stdout[-3000:], res.stderr[-3000:])
    cfg = load_config("smoke", sets=SETS)

    body = json.loads((run_dir / "config.json").read_text())
    assert body["config_hash"] == cfg.config_hash()

    rows = read_metrics(run_dir / "metrics.csv")
    assert any(r["phase"] == "pretrain" for r in rows)
    assert any(r["phase"] == "train" for r in rows)
    assert max(int(float(r["learner/step"])) for r in rows) == STEPS

    ckpt = list_checkpoints(run_dir)[-1]
    assert ckpt.name == f"ckpt-{STEPS:09d}.pt"
    payload = load_checkpoint(ckpt)
    assert payload["step"] == STEPS and payload["config_hash"] == cfg.config_hash()
    assert json.loads(payload["extra_json"])["env_steps"] > cfg.train.bootstrap_samples

    evals = [EvalRecord.from_row(r) for r in read_metrics(run_dir / "eval.csv")]
    assert evals, "no evaluation was written"
    for e in evals:
        assert e.weights_version >= 1 and 0 < e.learner_step <= STEPS
        assert e.env_steps > cfg.train.bootstrap_samples  # counted from the first transition
        assert e.episodes == cfg.eval.episodes and np.isfinite(e.return_mean)
        assert e.return_min <= e.return_mean <= e.return_max
    steps = [e.learner_step for e in evals]
    assert steps == sorted(steps)

    status = json.loads((run_dir / "status.json").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert status["learner_step"] == summary["learner_step"] == STEPS
    # weights versions: version 1 after pretraining, then one every train.publish_every updates
    want_version = 1 + (STEPS - cfg.train.pretrain_steps) // cfg.train.publish_every
    assert summary["weights_version"] >= want_version
