"""The training loop: one for `lucidzero train --inline` and for the distributed learner role.

The loop owns the learner (model, optimiser, step, weights version) and the run's phases;
what differs between the two topologies is given to it as collaborators (Acme's builder idea,
Sample Factory's serial and parallel runners over one loop):

- a `BatchSource` that fills the replay for the bootstrap and hands out batches. Inline it is an
  in-process replay (the same ring and samples-per-insert limiter as the replay server) that
  plays moves whenever the limiter wants more data before the next sample; distributed it is a
  prefetching client of the replay server, which waits instead.
- a `WeightsPublisher`: inline it loads the weights into the actor's model copy; distributed it
  writes the shared-memory slot and the TCP weights server.
- an optional in-process evaluation (inline). Distributed, the evaluator role evaluates the
  published versions and writes the same `EvalRecord` rows (shared.metrics) to eval.csv.

Phases (paper Sec. IV): bootstrap (`train.bootstrap_samples` random-action transitions), then
`train.pretrain_steps` updates of VAE and dynamics on them (l_h + l_g), publish weights version 1,
then full-loss updates at the replay ratio `train.updates_per_env_step`, a new weights version
every `train.publish_every` updates, checkpoints every `checkpoint_every_updates`. It stops at
`train.training_steps` updates (or the learner role's `--steps`), `max_env_steps`, or
`max_wall_seconds`, or when the stop flag is raised (SIGINT / SIGTERM), and then writes a last
checkpoint (and, inline, a last evaluation).

A run started again in its directory resumes from the newest checkpoint: step, optimiser,
weights version (numbered on above any version published after that checkpoint), env steps and
wall time. A checkpoint written with another config is refused with a ConfigError naming the
fields that differ; the stop budgets may differ (extending a run is resuming it).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from learner.checkpoint import learner_payload, load_latest, restore_learner, save_checkpoint
from learner.trainer import Learner, PolicySearch
from shared.config import ConfigError, RunConfig, config_from_dict
from shared.files import atomic_write_text
from shared.hostinfo import append_host_record
from shared.metrics import (
    CSV_COLUMNS,
    EvalRecord,
    EvalWriter,
    MetricsWriter,
    TeeWriter,
    TensorBoardWriter,
    eval_seed,
    read_metrics,
)
from shared.types import Batch

LOOP_COLUMNS = CSV_COLUMNS + [
    "learner/weights_version", "learner/starvation_frac", "learner/batch_wait_ms",
    "learner/prefetch_queue", "replay/size", "perf/update_ms", "replay/insert_wait_frac",
    "learner/policy_entropy", "learner/loss/cmpo", "learner/loss/q", "replay/off_policy_frac",
    "learner/value_pred", "learner/value_target", "learner/loss/actor",
]

# Fields that only say when a run stops: a resumed run may change them.
BUDGET_FIELDS = ("max_env_steps", "max_wall_seconds", "train.training_steps")

PUBLISHED_VERSION_FILE = "published_version"


class Stop(Protocol):
    """A flag raised by a signal handler; loops look at it between units of work."""

    set: bool


class BatchSource(Protocol):
    """Where the loop's batches come from (see the module docstring)."""

    def resume(self, env_steps: float, resumed: bool) -> None:
        """Count env steps on from `env_steps` (from a checkpoint when `resumed`)."""

    def bootstrap(self, n: int, stop: Stop, log: Callable[[str], None]) -> bool:
        """Return once the replay holds `n` transitions (inline: plays random moves to get
        them); False if stopped first."""

    def next_batch(self, stop: Stop) -> Batch | None:
        """The next batch the replay ratio allows (inline: playing moves until it does);
        None if stopped first."""

    def update_priorities(self, batch: Batch, priorities: np.ndarray) -> None:
        """New priorities for the rows of `batch` (NaN: none); called for batches that came
        with importance weights (replay.prioritized) only, so the inline source has none."""

    def env_steps(self) -> float:
        """Env steps of the whole run so far (bootstrap included)."""

    def row(self) -> dict[str, float]:
        """Topology-specific numbers for a metrics row (episodes, waits, replay size)."""

    def close(self) -> None: ...


class WeightsPublisher(Protocol):
    """Hands a weights version to the actors (and the evaluator)."""

    def publish(self, version: int, model: Any, learner_step: int, env_steps: float) -> None: ...

    def close(self) -> None: ...


def write_published_version(run_dir: Path, version: int) -> None:
    """Record the newest weights version handed out (atomic rename), so a learner resumed from
    an older checkpoint numbers on above it: actors would take a reused number for weights they
    already have."""
    # durable: a host crash must not bring back a lower number than the actors have seen
    atomic_write_text(run_dir / PUBLISHED_VERSION_FILE, f"{version}\n", durable=True)


def read_published_version(run_dir: Path) -> int:
    """The version `write_published_version` recorded last; -1 if none (or unreadable)."""
    try:
        return int((run_dir / PUBLISHED_VERSION_FILE).read_text())
    except (OSError, ValueError):
        return -1


def config_differences(a: RunConfig, b: RunConfig, ignore: tuple[str, ...] = BUDGET_FIELDS
                       ) -> list[str]:
    """'field: a -> b' for every dotted field where a and b differ, except `ignore`."""
    out = []
    da, db = a.to_dict(), b.to_dict()
    for key in sorted(set(da) | set(db)):
        va, vb = da.get(key), db.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            for sub in sorted(set(va) | set(vb)):
                name = f"{key}.{sub}"
                if name not in ignore and va.get(sub) != vb.get(sub):
                    out.append(f"{name}: {va.get(sub)!r} -> {vb.get(sub)!r}")
        elif key not in ignore and va != vb:
            out.append(f"{key}: {va!r} -> {vb!r}")
    return out


Evaluate = Callable[[Any, int], list[float]]  # (model, evaluation number) -> episode returns
Pictures = Callable[[Any, Batch], dict[str, np.ndarray]]  # (model, batch) -> named HWC images


class TrainingLoop:
    """The phases, the update loop, its cadences, resume and the last checkpoint."""

    def __init__(self, cfg: RunConfig, spec: Any, run_dir: str | Path, source: BatchSource,
                 publisher: WeightsPublisher, *, log: Callable[[str], None], stop: Stop,
                 evaluate: Evaluate | None = None, pictures: Pictures | None = None,
                 pictures_every: int = 0, steps: int = 0, metrics_every_s: float = 10.0,
                 eval_video: Callable[..., None] | None = None, role: str = "learner",
                 policy_search: PolicySearch | None = None,
                 evaluate_prior: Evaluate | None = None) -> None:
        """`evaluate_prior`: the evaluation's episodes with no search (eval.prior_episodes),
        played after the search's when the config asks for them."""
        self.cfg, self.spec = cfg, spec
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.source, self.publisher = source, publisher
        self.log, self.stop = log, stop
        self.evaluate, self.pictures = evaluate, pictures
        self.evaluate_prior = evaluate_prior if cfg.eval.prior_episodes > 0 else None
        self.eval_video = eval_video  # explain.play.write_eval_video, given by launch/inline.py
        self.pictures_every = max(0, pictures_every)
        self.steps = steps or cfg.train.training_steps
        self.metrics_every_s = metrics_every_s
        self.learner = Learner(cfg, spec, policy_search=policy_search)
        self.wall_offset = 0.0
        self.phase = "bootstrap"
        self._resume()
        append_host_record(self.run_dir, role, step=self.learner.step,
                           config_hash=cfg.config_hash())
        self.tb = TensorBoardWriter(self.run_dir / "tb")
        self.metrics = TeeWriter(MetricsWriter(self.run_dir, columns=LOOP_COLUMNS), self.tb)
        self._eval_rows_seen = 0
        self.eval_writer = EvalWriter(self.run_dir) if evaluate is not None else None
        self.evals: list[EvalRecord] = []
        self.t0 = time.monotonic()
        self.last_ckpt_step = self.learner.step
        self.last_ckpt_path: Path | None = None
        self.wait_s = 0.0  # time spent waiting for a batch in the train phase
        self.train_s = 0.0
        self._perf: dict[str, float] = {}

    # ------------------------------------------------------------------------------------------
    def _resume(self) -> None:
        resumed = load_latest(self.run_dir)
        if resumed is None:
            self.source.resume(0.0, resumed=False)
            return
        path, payload = resumed
        if payload.get("config_hash") != self.cfg.config_hash():
            try:
                theirs = config_from_dict(json.loads(payload["config_json"]))
                diff = config_differences(theirs, self.cfg)
            except (ConfigError, KeyError, ValueError, TypeError):
                diff = ["(its config is not readable by this version)"]
            if diff:
                raise ConfigError(
                    f"checkpoint {path} was written with config {payload.get('config_hash')}, "
                    f"this run is {self.cfg.config_hash()}; they differ in "
                    f"{'; '.join(diff[:8])}{' ...' if len(diff) > 8 else ''}: use another "
                    f"--run-dir, or the same config")
        try:
            extra = restore_learner(self.learner, payload)
        except (RuntimeError, KeyError, ValueError) as e:
            raise ConfigError(f"checkpoint {path} does not fit this code's model: "
                              f"{str(e).splitlines()[0]}; use another --run-dir") from None
        self.wall_offset = float(extra.get("wall_s", 0.0))
        self.source.resume(float(extra.get("env_steps", 0.0)), resumed=True)
        self.log(f"resumed from {path}: step {self.learner.step}, weights version "
                 f"{self.learner.weights_version}")
        published = read_published_version(self.run_dir)
        if published > self.learner.weights_version:
            self.log(f"versions up to {published} were published after that "
                     f"checkpoint; the next one is {published + 1}")
            self.learner.weights_version = published

    def wall(self) -> float:
        return self.wall_offset + time.monotonic() - self.t0

    def publish(self) -> int:
        version = self.learner.publish()
        write_published_version(self.run_dir, version)  # before any actor can see it
        self.publisher.publish(version, self.learner.model, self.learner.step,
                               self.source.env_steps())
        return version

    def checkpoint(self) -> Path:
        path = save_checkpoint(self.run_dir, self.learner.step, learner_payload(
            self.learner, {"env_steps": self.source.env_steps(), "wall_s": self.wall()}),
            keep=self.cfg.keep_checkpoints)
        self.last_ckpt_step, self.last_ckpt_path = self.learner.step, path
        return path

    def _row(self, m: dict[str, float], extra: dict[str, float] | None = None) -> dict[str, Any]:
        row: dict[str, Any] = {"wall_s": self.wall(), "phase": self.phase,
                               "learner/step": self.learner.step,
                               "learner/weights_version": self.learner.weights_version,
                               "actor/env_steps": self.source.env_steps()}
        row.update(self.source.row())
        row.update(m)
        row.update(extra or {})
        return row

    def _budget_left(self) -> bool:
        cfg = self.cfg
        if self.stop.set or self.learner.step >= self.steps:
            return False
        if cfg.max_env_steps and self.source.env_steps() >= cfg.max_env_steps:
            return False
        return not (cfg.max_wall_seconds and self.wall() >= cfg.max_wall_seconds)

    # ------------------------------------------------------------------------------------------
    def run_eval(self) -> EvalRecord | None:
        """Greedy test episodes with the learner's weights (inline), one EvalRecord; None (and
        no row) when the stop flag ended the episodes early: a stopped run stops at once."""
        assert self.evaluate is not None and self.eval_writer is not None
        self.learner.model.eval()
        te = time.monotonic()
        rets = self.evaluate(self.learner.model, len(self.evals))
        prior = None
        if rets and self.evaluate_prior is not None:
            prior = self.evaluate_prior(self.learner.model, len(self.evals))
        if not rets or prior == []:
            self.log(f"eval: step {self.learner.step} cut short by the stop; no row written")
            return None
        rec = EvalRecord.of(rets, weights_version=self.learner.weights_version,
                            learner_step=self.learner.step, env_steps=self.source.env_steps(),
                            wall_s=self.wall(), eval_s=time.monotonic() - te,
                            prior_returns=prior)
        self.evals.append(rec)
        self.eval_writer.write(rec)
        self.tb.write(rec.tensorboard_row())
        self.log(f"eval: step {rec.learner_step} env_steps {rec.env_steps:.0f} wall "
                 f"{rec.wall_s / 60:.1f} min: mean {rec.return_mean:.1f} max {rec.return_max:.1f}"
                 + (f"; no search (policy's mode) {rec.prior_return_mean:.1f}" if prior else ""))
        if self.cfg.eval.video_steps and self.eval_video is not None:
            self.eval_video(self.tb, self.cfg, self.spec, self.learner.model, rec.learner_step,
                             seed=eval_seed(len(self.evals) - 1), log=self.log)
        return rec

    def bootstrap(self) -> bool:
        """Random transitions, pretraining of h and g on them, weights version 1."""
        t = self.cfg.train
        if not self.source.bootstrap(t.bootstrap_samples, self.stop, self.log):
            return False
        self.phase = "pretrain"
        self.log(f"bootstrap: {self.source.env_steps():.0f} random transitions; "
                 f"pretraining VAE + dynamics for {t.pretrain_steps} updates")
        m: dict[str, float] = {}
        for i in range(t.pretrain_steps):
            if self.stop.set:  # a stop between updates (a pixel preset's 2000 take minutes)
                return False
            batch = self.source.next_batch(self.stop)
            if batch is None:
                return False
            m = self.learner.update(batch, pretrain=True)
            if (i + 1) % 100 == 0 or i + 1 == t.pretrain_steps:
                self.metrics.write(self._row(m))
        version = self.publish()
        self.log(f"pretraining done at step {self.learner.step}; published "
                 f"weights version {version}")
        return True

    def train(self) -> None:
        """Full-loss updates until a budget is spent or the stop flag is raised."""
        cfg = self.cfg
        self.phase = "train"
        start = time.monotonic()
        win = {"t": start, "step": self.learner.step, "wait": self.wait_s,
               "env": self.source.env_steps(), "upd": self.learner.update_seconds}
        last_eval_step, last_eval_wall = self.learner.step, self.wall()
        last_status = start
        m: dict[str, float] = {}
        while self._budget_left():
            tw = time.monotonic()
            batch = self.source.next_batch(self.stop)
            self.wait_s += time.monotonic() - tw
            if batch is None:
                break
            m = self.learner.update(batch)
            if self.learner.priorities is not None:  # prioritized replay (distributed)
                self.source.update_priorities(batch, self.learner.priorities)
            step = self.learner.step
            if self.pictures is not None and self.pictures_every and step % self.pictures_every == 0:
                self._add_pictures(batch)
            if step % cfg.train.publish_every == 0:
                self.publish()
            if self.evaluate is not None and (
                    step - last_eval_step >= cfg.eval.every_updates or
                    (cfg.eval.every_seconds and self.wall() - last_eval_wall >= cfg.eval.every_seconds)):
                self.run_eval()
                last_eval_step, last_eval_wall = step, self.wall()
            if step - self.last_ckpt_step >= cfg.checkpoint_every_updates:
                self.checkpoint()
            now = time.monotonic()
            if now - win["t"] >= self.metrics_every_s:
                win = self._report(m, win, now)
                last_status = now
            elif now - last_status >= 2.0:  # status.json (the launchers' status line) stays fresh
                self.write_status()
                last_status = now
        self.train_s += time.monotonic() - start
        now = time.monotonic()
        if now - win["t"] > 0.5:
            self._report(m, win, now)
        elif self.learner.step > win["step"]:
            # the last updates came < 0.5 s after a report: their row still goes to
            # metrics.csv (its last learner step is the run's), with the last window's rates
            # (rates over a few milliseconds would read as spikes)
            self.metrics.write(self._row(m, dict(self._perf)))
            self.write_status()

    def _add_pictures(self, batch: Batch) -> None:
        """TensorBoard pictures of this batch; one that fails is logged, never fatal."""
        try:
            self.tb.add_images(self.pictures(self.learner.model, batch), self.learner.step)
        except Exception as e:  # noqa: BLE001 - drawing must not stop training
            self.log(f"TensorBoard pictures at step {self.learner.step} failed: "
                     f"{type(e).__name__}: {e}")

    def _tb_evaluator_rows(self) -> None:
        """Rows the evaluator role appended to eval.csv since the last look, into TensorBoard."""
        path = self.run_dir / "eval.csv"
        if self.evaluate is not None or not path.exists():
            return
        try:
            rows = read_metrics(path)
        except (OSError, ValueError):
            return
        for r in rows[self._eval_rows_seen:]:
            try:
                rec = EvalRecord.from_row(r)
            except (KeyError, ValueError, TypeError):
                break  # a row being written
            self.tb.write(rec.tensorboard_row())
            self._eval_rows_seen += 1

    def _report(self, m: dict[str, float], win: dict[str, float], now: float) -> dict[str, float]:
        dt = max(now - win["t"], 1e-9)
        env = self.source.env_steps()
        updates = self.learner.step - win["step"]
        waited = self.wait_s - win["wait"]
        perf = {"perf/updates_per_s": updates / dt, "perf/env_steps_per_s": (env - win["env"]) / dt,
                "learner/starvation_frac": waited / dt,
                "learner/batch_wait_ms": 1000 * waited / max(updates, 1),
                "perf/update_ms": 1000 * (self.learner.update_seconds - win["upd"]) / max(updates, 1)}
        self.metrics.write(self._row(m, perf))
        self._tb_evaluator_rows()
        self._perf.update(perf)
        self.write_status()
        self.log(f"step {self.learner.step} v{self.learner.weights_version} "
                 f"{perf['perf/updates_per_s']:.1f} upd/s, waiting for batches "
                 f"{100 * perf['learner/starvation_frac']:.0f}%, env steps {env:.0f} "
                 f"({perf['perf/env_steps_per_s']:.0f}/s), lag "
                 f"{m.get('learner/policy_lag', float('nan')):.1f}, loss "
                 f"{m.get('learner/loss/total', float('nan')):.3f}")
        return {"t": now, "step": self.learner.step, "wait": self.wait_s, "env": env,
                "upd": self.learner.update_seconds}

    def write_status(self) -> None:
        """<run_dir>/status.json: what the launchers' status line shows (atomic rename)."""
        status = {"phase": self.phase, "learner_step": self.learner.step,
                  "weights_version": self.learner.weights_version,
                  "env_steps": self.source.env_steps(), "wall_s": self.wall(),
                  "starvation_frac_total": self.wait_s / max(self.train_s or
                                                             (time.monotonic() - self.t0), 1e-9),
                  **{k: float(v) for k, v in self.source.row().items()}, **self._perf}
        # not durable: rewritten every few seconds, read by status lines only
        atomic_write_text(self.run_dir / "status.json", json.dumps(status) + "\n", durable=False)

    # ------------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        """All phases; returns the run's summary (also written to summary.json)."""
        try:
            self.write_status()
            if self.learner.weights_version == 0:
                ready = self.bootstrap()
            else:
                version = self.publish()  # resumed: serve the restored weights right away
                self.log(f"serving restored weights as version {version}")
                ready = True
            if ready:
                self.train()
        finally:
            self.close()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        last = self.evals[-1].as_dict() if self.evals else None
        best = max((e.return_mean for e in self.evals), default=float("nan"))
        return {"learner_step": self.learner.step, "env_steps": self.source.env_steps(),
                "weights_version": self.learner.weights_version, "final_eval": last,
                "best_eval_mean": best, "wall_s": self.wall(), "run_dir": str(self.run_dir),
                "checkpoint": str(self.last_ckpt_path) if self.last_ckpt_path else None}

    def close(self) -> None:
        """Last evaluation (inline) and checkpoint, then the collaborators."""
        self.source.close()
        if self.learner.step > 0:
            if self.evaluate is not None and self.phase == "train" and (
                    not self.evals or self.evals[-1].learner_step != self.learner.step):
                self.run_eval()
            has_ckpt = any((self.run_dir / "checkpoints").glob("ckpt-*.pt"))
            if self.learner.step != self.last_ckpt_step or not has_ckpt:
                path = self.checkpoint()
                self.log(f"final checkpoint {path}")
        starve = self.wait_s / self.train_s if self.train_s > 0 else float("nan")
        self.log(f"stopped at learner step {self.learner.step}, "
                 f"{self.source.env_steps():.0f} env steps, {self.wall() / 60:.1f} min, weights "
                 f"version {self.learner.weights_version}, waiting for batches "
                 f"{starve if np.isfinite(starve) else 0.0:.3f} of the time")
        self._perf["learner/starvation_frac"] = starve if np.isfinite(starve) else 0.0
        self.write_status()
        self.metrics.close()
        if self.eval_writer is not None:
            self.eval_writer.close()
        self.publisher.close()
        atomic_write_text(self.run_dir / "summary.json",
                          json.dumps(self.summary(), indent=2) + "\n", durable=False)
