"""learner.checkpoint (round trip, torn files, retention) and the inline trainer end to end through
the real CLI on the smoke preset, plus the CLI's refusals of bad configs before any run starts.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from launch.cli import main as cli_main
from launch.inline import inline_loop
from learner.checkpoint import (
    learner_payload,
    list_checkpoints,
    load_checkpoint,
    load_latest,
    restore_learner,
    save_checkpoint,
)
from learner.trainer import Learner
from shared.config import ConfigError, config_from_dict, load_config, preset
from shared.envs import make_spec
from shared.metrics import EvalRecord, read_metrics
from shared.types import Batch

REPO = Path(__file__).resolve().parents[1]


class NoStop:
    set = False


@pytest.fixture(scope="module")
def state_setup():
    cfg = preset("smoke")
    cfg = replace(cfg, env=replace(cfg.env, obs_mode="state"))
    return cfg, make_spec(cfg.env)


def _batch(spec, cfg, seed: int = 0) -> Batch:
    """A synthetic batch with every target present (state observations)."""
    rng = np.random.default_rng(seed)
    B, K, A = 8, cfg.train.unroll_steps, spec.num_actions
    pol = rng.dirichlet(np.ones(A), size=(B, K + 1)).astype(np.float32)
    ones = lambda *s: np.ones(s, np.float32)  # noqa: E731
    return Batch(obs=rng.standard_normal((B, K + 1, *spec.stacked_shape)).astype(np.float32),
                 obs_mask=ones(B, K + 1), actions=rng.integers(0, A, (B, K)),
                 reward_target=rng.normal(size=(B, K)).astype(np.float32), reward_mask=ones(B, K),
                 value_target=rng.normal(size=(B, K + 1)).astype(np.float32),
                 value_mask=ones(B, K + 1), policy_target=pol, policy_mask=ones(B, K + 1),
                 weights_version=np.zeros(B, np.int64), indices=np.arange(B))


def _trained_learner(cfg, spec, updates: int = 3, seed: int = 0) -> Learner:
    learner = Learner(replace(cfg, train=replace(cfg.train, seed=seed)), spec)
    for i in range(updates):
        learner.update(_batch(spec, cfg, seed=i))
    learner.publish()
    return learner


def _assert_same_state(a: Learner, b: Learner) -> None:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=0, atol=0, msg=k)
    oa, ob = a.opt.state_dict(), b.opt.state_dict()
    assert oa["param_groups"] == ob["param_groups"]
    assert oa["state"].keys() == ob["state"].keys()
    for p in oa["state"]:
        for k, v in oa["state"][p].items():
            torch.testing.assert_close(v, ob["state"][p][k], rtol=0, atol=0)
    assert (a.step, a.weights_version) == (b.step, b.weights_version)


# ----------------------------------------------------------------------------------------------
# Checkpoints
# ----------------------------------------------------------------------------------------------


def test_checkpoint_round_trip_restores_weights_optimizer_and_counters(tmp_path, state_setup):
    cfg, spec = state_setup
    src = _trained_learner(cfg, spec, updates=3, seed=0)
    path = save_checkpoint(tmp_path, src.step, learner_payload(src, {"env_steps": 123}))
    assert path.name == "ckpt-000000003.pt" and path.parent == tmp_path / "checkpoints"
    assert not list(path.parent.glob(".*.tmp"))  # the temporary file was renamed away

    dst = Learner(replace(cfg, train=replace(cfg.train, seed=99)), spec)  # other weights
    key = "prediction.out.weight"
    assert not torch.equal(dst.model.state_dict()[key], src.model.state_dict()[key])
    found = load_latest(tmp_path)
    assert found is not None and found[0] == path
    payload = found[1]
    assert payload["config_hash"] == cfg.config_hash()
    assert restore_learner(dst, payload) == {"env_steps": 123}
    _assert_same_state(src, dst)
    assert dst.step == 3 and dst.weights_version == 1
    # resuming is exact: the next update gives the same weights in both
    torch.manual_seed(5)
    src.update(_batch(spec, cfg, seed=7))
    torch.manual_seed(5)
    dst.update(_batch(spec, cfg, seed=7))
    _assert_same_state(src, dst)


def test_torn_newest_checkpoint_is_skipped_for_the_previous(tmp_path, state_setup, caplog):
    cfg, spec = state_setup
    learner = _trained_learner(cfg, spec, updates=1)
    save_checkpoint(tmp_path, 10, learner_payload(learner))
    learner.update(_batch(spec, cfg, seed=3))
    newest = save_checkpoint(tmp_path, 20, learner_payload(learner))
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 2])  # torn write
    (newest.parent / ".ckpt-000000030.pt.tmp").write_bytes(data)  # a crash before the rename
    found = load_latest(tmp_path)
    assert found is not None
    path, payload = found
    assert path.name == "ckpt-000000010.pt" and payload["step"] == 1
    assert any("skipping unreadable" in r.getMessage() and r.levelname == "WARNING"
               for r in caplog.records)
    # garbage only: nothing readable
    for p in list_checkpoints(tmp_path):
        p.write_bytes(b"not a checkpoint")
    assert load_latest(tmp_path) is None
    assert load_latest(tmp_path / "elsewhere") is None


def test_keep_deletes_oldest_checkpoints(tmp_path, state_setup):
    cfg, spec = state_setup
    learner = _trained_learner(cfg, spec, updates=1)
    payload = learner_payload(learner)
    for step in (5, 10, 15, 20, 25):
        save_checkpoint(tmp_path, step, payload, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt-000000020.pt",
                                                           "ckpt-000000025.pt"]
    save_checkpoint(tmp_path, 30, payload, keep=1)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["ckpt-000000030.pt"]
    # foreign files in the directory are neither listed nor deleted
    (tmp_path / "checkpoints" / "notes.txt").write_text("keep me")
    save_checkpoint(tmp_path, 35, payload, keep=1)
    assert (tmp_path / "checkpoints" / "notes.txt").exists()


# ----------------------------------------------------------------------------------------------
# The CLI
# ----------------------------------------------------------------------------------------------


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", LP_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "launch.cli", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_inline_smoke_run_end_to_end(tmp_path):
    run = tmp_path / "run"
    res = _cli("train", "--inline", "--preset", "smoke", "--run-dir", str(run))
    assert res.returncode == 0, res.stderr[-3000:]

    body = json.loads((run / "config.json").read_text())
    cfg = load_config("smoke")
    assert body["config_hash"] == cfg.config_hash()
    assert config_from_dict(body["config"]) == cfg

    rows = read_metrics(run / "metrics.csv")
    steps = [int(r["learner/step"]) for r in rows if r["learner/step"]]
    assert max(steps) == cfg.train.training_steps == 200
    evals = [EvalRecord.from_row(r) for r in read_metrics(run / "eval.csv")]
    assert len(evals) >= 2 and all(np.isfinite(e.return_mean) for e in evals)
    assert evals[-1].learner_step == 200 and evals[-1].env_steps > cfg.train.bootstrap_samples
    assert any(r["phase"] == "pretrain" for r in rows)
    train = [r for r in rows if r["phase"] == "train"]
    assert train and all(np.isfinite(float(r["learner/value_pred"])) and
                         np.isfinite(float(r["learner/value_target"])) for r in train)

    ckpts = list_checkpoints(run)
    assert ckpts and ckpts[-1].name == "ckpt-000000200.pt"
    assert len(ckpts) <= cfg.keep_checkpoints
    payload = load_checkpoint(ckpts[-1])
    assert payload["step"] == 200 and payload["config_hash"] == cfg.config_hash()
    learner = Learner(cfg, make_spec(cfg.env))
    restore_learner(learner, payload)
    assert learner.step == 200

    summary = json.loads((run / "summary.json").read_text())
    assert summary["learner_step"] == 200
    assert summary["env_steps"] == evals[-1].env_steps
    assert Path(summary["checkpoint"]) == ckpts[-1]
    assert np.isfinite(summary["final_eval"]["return_mean"])


@pytest.mark.parametrize("args,needles", [
    (["--set", "env.obs_mode=foo"], ["env.obs_mode", "foo"]),
    (["--set", "env.env_id=Nope-v0"], ["env.env_id", "Nope-v0"]),
    (["--preset", "humanoid", "--set", "env.action_mode=grid"], ["3^17", "max_joint_actions"]),
])
def test_bad_config_exits_2_naming_the_problem_before_any_run_dir(tmp_path, capsys, args,
                                                                  needles):
    # launch.cli.main is what `python -m launch.cli` exits with; called in-process to save the
    # interpreter start-up per case (the end-to-end test above runs the real subprocess).
    run = tmp_path / "run"
    if "--preset" not in args:
        args = ["--preset", "smoke", *args]
    rc = cli_main(["train", "--inline", *args, "--run-dir", str(run)])
    err = capsys.readouterr().err
    assert rc == 2, err
    for needle in needles:
        assert needle in err, (needle, err)
    assert not run.exists()


# ----------------------------------------------------------------------------------------------
# Inline trainer in-process (state observations, a few dozen updates)
# ----------------------------------------------------------------------------------------------


def _tiny_inline_cfg(training_steps: int):
    cfg = preset("smoke")
    return replace(cfg, env=replace(cfg.env, obs_mode="state"),
                   train=replace(cfg.train, training_steps=training_steps, bootstrap_samples=16,
                                 pretrain_steps=2),
                   eval=replace(cfg.eval, every_updates=1000), max_env_steps=10 * training_steps,
                   checkpoint_every_updates=1000)


def test_inline_resume_from_checkpoint_continues_training(tmp_path):
    first = inline_loop(_tiny_inline_cfg(20), tmp_path, log=lambda s: None, stop=NoStop()).run()
    assert first["learner_step"] == 20
    # a second run in the same directory resumes from the checkpoint at step 20; the replay is
    # not part of a checkpoint, so it starts empty and must refill before updates resume
    logs: list[str] = []
    resumed = inline_loop(_tiny_inline_cfg(35), tmp_path, log=logs.append, stop=NoStop())
    assert resumed.learner.step == 20
    assert any("resumed" in line for line in logs)
    summary = resumed.run()
    assert summary["learner_step"] == 35
    assert list_checkpoints(tmp_path)[-1].name == "ckpt-000000035.pt"
    # each start appended what it ran on: the step it began from, the packages imported here
    hosts = [json.loads(line) for line in (tmp_path / "hosts.jsonl").read_text().splitlines()]
    assert [(h["role"], h["step"]) for h in hosts] == [("inline", 0), ("inline", 20)]
    for h, steps in zip(hosts, (20, 35), strict=True):
        assert h["packages"]["torch"] == torch.__version__
        assert h["packages"]["mujoco"] == mujoco.__version__
        assert h["packages"]["numpy"] == np.__version__
        assert h["config_hash"] == _tiny_inline_cfg(steps).config_hash()
        assert h["torch_threads"] == torch.get_num_threads() and h["cpu"]["cores"] >= 1
    # a run with another learning config in that directory is refused, naming what differs
    other = _tiny_inline_cfg(40)
    other = replace(other, train=replace(other.train, lr=0.5))
    with pytest.raises(ConfigError, match=r"train.lr: 0.001 -> 0.5"):
        inline_loop(other, tmp_path, log=lambda s: None, stop=NoStop())


def test_a_stop_during_the_test_episodes_ends_them_at_once_and_writes_no_row(tmp_path):
    """SIGTERM while inline training plays its (final) evaluation: the episodes end at the next
    move, no half-evaluated row goes to eval.csv, the last checkpoint is still written."""

    class Flag:
        set = False

    flag, lines = Flag(), []
    loop = inline_loop(_tiny_inline_cfg(20), tmp_path, log=lines.append, stop=flag)
    real = loop.evaluate

    def evaluate_then_stop(model, i):
        flag.set = True  # the signal arrives as the test episodes start
        return real(model, i)

    loop.evaluate = evaluate_then_stop
    summary = loop.run()
    assert summary["learner_step"] == 20
    assert any("cut short by the stop" in line for line in lines), lines
    rows = (tmp_path / "eval.csv").read_text().splitlines()
    assert len(rows) == 1, rows  # the header only
    assert list_checkpoints(tmp_path)[-1].name == "ckpt-000000020.pt"


def test_inline_policy_lag_is_never_negative(tmp_path):
    # learner/policy_lag: how many weight versions behind the learner the sampled rows were
    # played; rows cannot be played with weights newer than the learner's.
    trainer = inline_loop(_tiny_inline_cfg(30), tmp_path, log=lambda s: None, stop=NoStop())
    update = trainer.learner.update
    seen: list[tuple[float, int]] = []

    def recording_update(batch, pretrain=False):
        m = update(batch, pretrain)
        seen.append((m["learner/policy_lag"], int(batch.weights_version.max())))
        return m

    trainer.learner.update = recording_update
    trainer.run()
    assert len(seen) == 30
    assert max(v for _, v in seen) > 0  # searched rows were sampled, not only random ones
    negative = [(lag, v) for lag, v in seen if lag < 0]
    assert not negative, f"(policy_lag, newest row version) pairs: {negative[:5]}"


def _sigterm_smoke_run(run_dir: Path, phase: str, sets: list[str], timeout: float
                       ) -> tuple[int, str]:
    """A real `lucidzero train --inline --preset smoke` sent one SIGTERM once metrics.csv has a
    row of `phase`; its exit status and output."""
    import signal
    import time

    env = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "launch.cli", "train", "--inline", "--preset", "smoke",
           "--run-dir", str(run_dir)]
    for kv in sets:
        cmd += ["--set", kv]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            rows = (run_dir / "metrics.csv").read_text() if (run_dir / "metrics.csv").exists() else ""
            if f",{phase}," in rows:
                break
            assert proc.poll() is None, proc.stdout.read()
            time.sleep(0.2)
        else:
            raise AssertionError(f"the smoke run never got to {phase}")
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
    return proc.returncode, out


def test_inline_sigterm_stops_after_the_move_with_a_last_checkpoint(tmp_path):
    # kill / a job scheduler's SIGTERM stops an inline run as Ctrl-C does: the move finishes,
    # the last evaluation and checkpoint are written, the exit status is 0
    run_dir = tmp_path / "run"
    rc, out = _sigterm_smoke_run(run_dir, "train", ["max_env_steps=1000000",
                                                    "train.training_steps=1000000"], 120)
    assert rc == 0, out[-2000:]
    assert "SIGTERM: stopping after this move" in out
    assert "[inline] stopped at learner step" in out
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt"))


def test_inline_sigterm_during_pretraining_stops_at_the_next_update(tmp_path):
    # one SIGTERM among the pretraining updates (a pixel preset's 2000 take minutes) stops the
    # run at the next update, not after all of them; exit status 0 with a checkpoint
    run_dir = tmp_path / "run"
    rc, out = _sigterm_smoke_run(run_dir, "pretrain", ["train.pretrain_steps=1000000"], 60)
    assert rc == 0, out[-2000:]
    assert out.count("SIGTERM") == 1 and "pretraining done" not in out, out[-2000:]
    stopped = [ln for ln in out.splitlines() if "[inline] stopped at learner step" in ln]
    assert stopped and int(stopped[0].split("learner step ")[1].split(",")[0]) < 1_000_000
    assert list((run_dir / "checkpoints").glob("ckpt-*.pt"))


def test_init_seed_takes_another_seeds_initial_weights_and_keeps_this_seeds_rng():
    # train.init_seed: the weights of seed 0's learner, the random stream after them of seed 1's
    cfg = load_config("halfcheetah-state")
    spec = make_spec(cfg.env)

    def built(seed, init_seed=-1):
        learner = Learner(replace(cfg, train=replace(cfg.train, seed=seed, init_seed=init_seed)),
                          spec)
        return learner.model.state_dict(), torch.rand(4)

    w0, r0 = built(0)
    w1, r1 = built(1)
    w10, r10 = built(1, init_seed=0)
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)
    assert all(torch.equal(w10[k], w0[k]) for k in w0)
    torch.testing.assert_close(r10, r1, rtol=0, atol=0)
    assert not torch.equal(r10, r0)
    with pytest.raises(ConfigError, match="init_seed"):
        load_config("halfcheetah-state", sets=["train.init_seed=-2"])
