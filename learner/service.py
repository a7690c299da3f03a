"""`lucidzero learner`: trains on replay batches, checkpoints, serves weights by version.

    lucidzero learner --replay tcp://HOST:PORT --run-dir D [--bind tcp://127.0.0.1:PORT]
                      [--weights-shm NAME] [--steps S] [--publish-every 50] [--config-json F]
                      [--keys DIR | --insecure]

Phases, as in launch/inline.py: bootstrap (wait until the replay holds `train.bootstrap_samples`
transitions, which actors make with random actions until weights version >= 1 exist), then
`train.pretrain_steps` updates of VAE and dynamics (l_h + l_g), then publish version 1 and train
on the full loss, publishing a new version every `--publish-every` updates.

Batches are prefetched: a background thread with its own replay client keeps a small queue full,
so the train step does not wait on a round trip while the replay has data. The time the train
loop does wait is the starvation fraction. Weights go out on a PUB announce + DEALER/ROUTER fetch
(remote actors) and into a shared-memory slot (actors on this host), see learner/weights.py.
Binding a non-loopback address needs CURVE keys (`--keys`, shared/security.py) or --insecure;
with keys the learner's own replay connection speaks CURVE too.

On SIGINT/SIGTERM, or after `--steps` learner steps, it writes a last checkpoint and exits 0; on
start it resumes from the run's latest checkpoint (step count, optimiser state, weights version).
"""

from __future__ import annotations

import argparse
import json
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from actor.service import (
    StopFlag,
    add_config_arguments,
    cap_threads,
    connect_replay,
    resolve_config,
)
from learner.checkpoint import learner_payload, load_latest, restore_learner, save_checkpoint
from shared.config import RunConfig
from shared.metrics import CSV_COLUMNS, MetricsWriter, TeeWriter, TensorBoardWriter
from shared.security import NO_SECURITY, SecurityConfig, add_security_arguments
from shared.types import Batch

LEARNER_COLUMNS = CSV_COLUMNS + [
    "learner/weights_version", "learner/starvation_frac", "learner/batch_wait_ms",
    "learner/prefetch_queue", "replay/env_steps", "replay/size", "perf/actor_env_steps_per_s",
    "perf/update_ms",
]


def _stat(stats: dict[str, Any], *names: str, default: float = 0.0) -> float:
    """The first of `names` present in a replay STATS map."""
    for n in names:
        if n in stats:
            return float(stats[n])
    return default


def replay_transitions(stats: dict[str, Any]) -> float:
    """Transitions the replay holds now (FIFO eviction caps it at capacity)."""
    return _stat(stats, "replay/transitions")


def replay_env_steps(stats: dict[str, Any]) -> float:
    """Transitions the replay inserted since it started (actors' env steps that reached it)."""
    return _stat(stats, "replay/transitions_inserted", "replay/transitions")


PUBLISHED_VERSION_FILE = "published_version"


def write_published_version(run_dir: Path, version: int) -> None:
    """Record the newest weights version handed to actors (atomic rename; a process kill
    cannot lose it), so a learner resumed from an older checkpoint numbers on above it."""
    tmp = run_dir / f".{PUBLISHED_VERSION_FILE}.tmp"
    tmp.write_text(f"{version}\n")
    tmp.replace(run_dir / PUBLISHED_VERSION_FILE)


def read_published_version(run_dir: Path) -> int:
    """The version `write_published_version` recorded last; -1 if none (or unreadable)."""
    try:
        return int((run_dir / PUBLISHED_VERSION_FILE).read_text())
    except (OSError, ValueError):
        return -1


class EnvStepCounter:
    """Env steps of the whole run from the replay's insert counter, kept monotone across
    restarts: of the learner (`base` from its checkpoint; the replay's count at the first look
    is then taken as already counted) and of the replay (its counter dropping means it started
    again from 0). Inserts between the last checkpoint and a learner crash are not recounted."""

    def __init__(self, base: float = 0.0, resumed: bool = False) -> None:
        self.total = base
        self._last: float | None = None if resumed else 0.0

    def update(self, stats: dict[str, Any]) -> float:
        if "replay/transitions_inserted" not in stats:
            return self.total
        ins = float(stats["replay/transitions_inserted"])
        if self._last is None or ins < self._last:
            self._last = ins if self._last is None else 0.0
        self.total += ins - self._last
        self._last = ins
        return self.total


class BatchPrefetcher:
    """A thread that keeps up to `depth` batches requested from the replay in a queue."""

    def __init__(self, make_client, batch_size: int, depth: int = 4,
                 request_timeout_ms: int = 1000) -> None:
        self.batch_size, self.request_timeout_ms = batch_size, request_timeout_ms
        self.q: queue.Queue[Batch] = queue.Queue(maxsize=depth)
        self._make_client = make_client
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.requests = 0
        self.empty_replies = 0
        self._thread = threading.Thread(target=self._run, name="batch-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        client = self._make_client()
        try:
            while not self._stop.is_set():
                batch = client.sample(self.batch_size, self.request_timeout_ms)
                self.requests += 1
                if batch is None:
                    self.empty_replies += 1
                    continue
                while not self._stop.is_set():
                    try:
                        self.q.put(batch, timeout=0.2)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # noqa: BLE001 - surfaced by get()
            self.error = e
        finally:
            client.close()

    def get(self, timeout_s: float) -> Batch | None:
        if self.error is not None:
            raise RuntimeError(f"batch prefetcher failed: {self.error!r}") from self.error
        try:
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


class LearnerService:
    def __init__(self, cfg: RunConfig, run_dir: str | Path, replay_addr: str, *,
                 bind: str | None = "tcp://127.0.0.1:5557", announce_bind: str | None = None,
                 shm_name: str | None = None, steps: int = 0, publish_every: int = 50,
                 prefetch: int = 4, metrics_every_s: float = 10.0, log=print,
                 stop: StopFlag | None = None, security: SecurityConfig | None = None,
                 tb_images_every: int = 1000) -> None:
        import secrets

        from learner.trainer import Learner
        from learner.weights import (
            ShmWeightsWriter,
            WeightsManifest,
            WeightsServer,
            announce_address,
        )
        from shared.envs import make_spec

        self.security = security or NO_SECURITY
        if bind:  # SecurityError before anything starts
            for addr in (bind, announce_bind or announce_address(bind)):
                self.security.check_bind(addr)
        self.security.check_client()
        self.cfg, self.log = cfg, log
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.stop = stop or StopFlag()
        self.steps = steps or cfg.train.training_steps
        self.publish_every = max(1, publish_every)
        self.metrics_every_s = metrics_every_s
        self.run_id = "learner-" + secrets.token_hex(4)
        self.config_hash = cfg.config_hash()
        self.spec = make_spec(cfg.env)
        self.learner = Learner(cfg, self.spec)
        self.env_steps = EnvStepCounter()
        self.wall_offset = 0.0
        resumed = load_latest(self.run_dir)
        if resumed is not None:
            path, payload = resumed
            if payload.get("config_hash") != self.config_hash:
                raise SystemExit(f"checkpoint {path} was written with config "
                                 f"{payload.get('config_hash')}, this learner runs "
                                 f"{self.config_hash}; use another --run-dir")
            extra = restore_learner(self.learner, payload)
            self.wall_offset = float(extra.get("wall_s", 0.0))
            self.env_steps = EnvStepCounter(float(extra.get("env_steps", 0.0)), resumed=True)
            log(f"[learner] resumed from {path}: step {self.learner.step}, weights version "
                f"{self.learner.weights_version}")
            published = read_published_version(self.run_dir)
            if published > self.learner.weights_version:
                # Versions after the checkpoint went out before a crash: never reuse their
                # numbers for other weights (actors would take them for ones they have).
                log(f"[learner] versions up to {published} were published after that "
                    f"checkpoint; the next one is {published + 1}")
                self.learner.weights_version = published
        self._client_args = (replay_addr, "learner", self.config_hash)
        self.replay = connect_replay(replay_addr, "learner", self.config_hash, self.run_id,
                                     self.stop, log, security=self.security)
        if self.replay is None:
            raise SystemExit(0)
        self.manifest = WeightsManifest.from_state_dict(self.learner.model.state_dict())
        self.server = WeightsServer(bind, self.config_hash, announce_bind,
                                    security=self.security) if bind else None
        self.shm = ShmWeightsWriter(shm_name, self.manifest) if shm_name else None
        self.prefetch_depth = prefetch
        self.prefetcher: BatchPrefetcher | None = None
        # every metrics row also to TensorBoard (<run_dir>/tb): all its numeric keys, so each
        # loss term, throughput and policy lag; eval.csv rows as they appear; pictures below
        self.tb = TensorBoardWriter(self.run_dir / "tb")
        self.metrics = TeeWriter(MetricsWriter(self.run_dir, columns=LEARNER_COLUMNS), self.tb)
        self.tb_images_every = max(0, tb_images_every)
        self._eval_rows_seen = 0
        self.t0 = time.monotonic()
        self.stats: dict[str, Any] = {}
        self.wait_s = 0.0  # time the train loop spent waiting for a batch (after bootstrap)
        self.train_s = 0.0  # wall time of the train loop
        self.phase = "bootstrap"
        self.last_ckpt_step = self.learner.step

    # ------------------------------------------------------------------------------------------
    def wall(self) -> float:
        return self.wall_offset + time.monotonic() - self.t0

    def refresh_stats(self) -> dict[str, Any]:
        try:
            self.stats = dict(self.replay.stats(2000))
            self.env_steps.update(self.stats)
        except TimeoutError:
            pass  # keep the last ones; the replay is busy or restarting
        return self.stats

    def publish(self) -> int:
        version = self.learner.publish()
        write_published_version(self.run_dir, version)  # before any actor can see it
        state = self.learner.model.state_dict()
        if self.shm is not None:
            self.shm.publish(version, state, self.learner.step)
        if self.server is not None:
            self.server.publish(version, state, self.learner.step)
        return version

    def checkpoint(self) -> Path:
        path = save_checkpoint(self.run_dir, self.learner.step, learner_payload(
            self.learner, {"env_steps": self.env_steps.total, "wall_s": self.wall()}),
            keep=self.cfg.keep_checkpoints)
        self.last_ckpt_step = self.learner.step
        return path

    def _start_prefetch(self) -> BatchPrefetcher:
        import secrets

        from replay.server import ReplayClient

        addr, role, h = self._client_args
        rid = self.run_id + "-prefetch-" + secrets.token_hex(2)
        sec = self.security
        self.prefetcher = BatchPrefetcher(lambda: ReplayClient(addr, role, h, rid, security=sec),
                                          self.cfg.train.batch_size, self.prefetch_depth)
        return self.prefetcher

    def _next_batch(self) -> Batch | None:
        t = time.monotonic()
        batch = None
        while batch is None and not self.stop.set:
            batch = self.prefetcher.get(0.2)
        self.wait_s += time.monotonic() - t
        return batch

    # ------------------------------------------------------------------------------------------
    def bootstrap(self) -> bool:
        """Wait for the random transitions, pretrain h and g, publish version 1. False if stopped."""
        t = self.cfg.train
        need = t.bootstrap_samples
        last_log = 0.0
        while not self.stop.set:
            have = replay_transitions(self.refresh_stats())
            if have >= max(need, 1):
                break
            if time.monotonic() - last_log >= min(10.0, self.metrics_every_s):
                self.log(f"[learner] bootstrap: replay holds {have:.0f} of {need} random "
                         f"transitions")
                self._write_status({})
                last_log = time.monotonic()
            self.stop_wait(0.5)
        if self.stop.set:
            return False
        self.phase = "pretrain"
        self.log(f"[learner] bootstrap: {replay_transitions(self.stats):.0f} transitions; "
                 f"pretraining VAE + dynamics for {t.pretrain_steps} updates")
        self._start_prefetch()
        m: dict[str, float] = {}
        for i in range(t.pretrain_steps):
            batch = self._next_batch()
            if batch is None:
                return False
            m = self.learner.update(batch, pretrain=True)
            if (i + 1) % 100 == 0 or i + 1 == t.pretrain_steps:
                self.metrics.write(self._row(m))
        version = self.publish()
        self.log(f"[learner] pretraining done at step {self.learner.step}; published weights "
                 f"version {version}")
        return True

    def stop_wait(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while not self.stop.set and time.monotonic() < end:
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))

    def _row(self, m: dict[str, float], extra: dict[str, Any] | None = None) -> dict[str, Any]:
        row: dict[str, Any] = {"wall_s": self.wall(), "phase": self.phase,
                               "learner/step": self.learner.step,
                               "learner/weights_version": self.learner.weights_version,
                               "actor/env_steps": self.env_steps.total,
                               "replay/env_steps": self.env_steps.total,
                               "replay/transitions": replay_transitions(self.stats),
                                              "replay/size": _stat(self.stats, "replay/rows")}
        row.update(m)
        row.update(extra or {})
        return row

    def train(self) -> None:
        """Full-loss updates on prefetched batches until --steps or a signal."""
        self.phase = "train"
        self._write_status({})
        if self.prefetcher is None:
            self._start_prefetch()
        start = time.monotonic()
        win = {"t": start, "step": self.learner.step, "wait": self.wait_s,
               "env": (self.refresh_stats(), self.env_steps.total)[1],
               "upd": self.learner.update_seconds}
        m: dict[str, float] = {}
        last_status = start
        while not self.stop.set and self.learner.step < self.steps:
            batch = self._next_batch()
            if batch is None:
                break
            m = self.learner.update(batch)
            if self.tb_images_every and self.learner.step % self.tb_images_every == 0:
                self._tb_images(batch)
            if self.learner.step % self.publish_every == 0:
                self.publish()
            if self.learner.step - self.last_ckpt_step >= self.cfg.checkpoint_every_updates:
                self.checkpoint()
            now = time.monotonic()
            if now - win["t"] >= self.metrics_every_s:
                win = self._report(m, win, now)
                last_status = now
            elif now - last_status >= 2.0:  # status.json (launchers' status line) stays fresh
                self._write_status({})
                last_status = now
        self.train_s += time.monotonic() - start
        now = time.monotonic()
        if now - win["t"] > 0.5:
            self._report(m, win, now)

    def _report(self, m: dict[str, float], win: dict[str, float], now: float) -> dict[str, float]:
        self.refresh_stats()
        dt = max(now - win["t"], 1e-9)
        env = self.env_steps.total
        updates = self.learner.step - win["step"]
        perf = {"perf/updates_per_s": updates / dt,
                "learner/starvation_frac": (self.wait_s - win["wait"]) / dt,
                "learner/batch_wait_ms": 1000 * (self.wait_s - win["wait"]) / max(updates, 1),
                "perf/update_ms": 1000 * (self.learner.update_seconds - win["upd"]) / max(updates, 1),
                "perf/actor_env_steps_per_s": (env - win["env"]) / dt,
                "perf/env_steps_per_s": (env - win["env"]) / dt,
                "learner/prefetch_queue": self.prefetcher.q.qsize() if self.prefetcher else 0}
        self.metrics.write(self._row(m, perf))
        self._tb_eval_rows()
        self._write_status(perf)
        self.log(f"[learner] step {self.learner.step} v{self.learner.weights_version} "
                 f"{perf['perf/updates_per_s']:.1f} upd/s starved "
                 f"{100 * perf['learner/starvation_frac']:.0f}% env steps {env:.0f} "
                 f"({perf['perf/actor_env_steps_per_s']:.0f}/s) lag "
                 f"{m.get('learner/policy_lag', float('nan')):.1f} loss "
                 f"{m.get('learner/loss/total', float('nan')):.3f}")
        return {"t": now, "step": self.learner.step, "wait": self.wait_s, "env": env,
                "upd": self.learner.update_seconds}

    def _tb_images(self, batch: Batch) -> None:
        """Latent-view and imagined-trajectory pictures of this batch into TensorBoard (none
        for the muzero kind). A picture that fails is logged, never fatal to training."""
        from explain.common import tensorboard_images

        try:
            images = tensorboard_images(self.learner.model, self.spec, self.cfg, batch)
            self.tb.add_images(images, self.learner.step)
        except Exception as e:  # noqa: BLE001 - drawing must not stop the learner
            self.log(f"[learner] TensorBoard pictures at step {self.learner.step} failed: "
                     f"{type(e).__name__}: {e}")

    def _tb_eval_rows(self) -> None:
        """New rows of the evaluator's eval.csv as eval/* scalars at their learner step."""
        from shared.metrics import read_metrics

        path = self.run_dir / "eval.csv"
        if not path.exists():
            return
        try:
            rows = read_metrics(path)
        except (OSError, ValueError):
            return
        for r in rows[self._eval_rows_seen:]:
            if r.get("learner_step") and r.get("return_mean"):  # a row written completely
                self.tb.write({"learner/step": int(float(r["learner_step"])),
                               **{f"eval/{k}": float(r[k]) for k in ("return_mean", "return_max",
                                                                     "return_min",
                                                                     "weights_version")
                                  if r.get(k)}})
                self._eval_rows_seen += 1
            else:
                break

    def _write_status(self, perf: dict[str, float]) -> None:
        self._last_perf = perf = {**getattr(self, "_last_perf", {}), **perf}
        status = {"phase": self.phase, "learner_step": self.learner.step,
                  "weights_version": self.learner.weights_version,
                  "env_steps": self.env_steps.total,
                  "replay_transitions": replay_transitions(self.stats),
                  "wall_s": self.wall(),
                  "starvation_frac_total": self.wait_s / max(self.train_s or
                                                             (time.monotonic() - self.t0), 1e-9),
                  **{k: float(v) for k, v in perf.items()}}
        tmp = self.run_dir / ".status.json.tmp"
        tmp.write_text(json.dumps(status) + "\n")
        tmp.replace(self.run_dir / "status.json")

    def run(self) -> int:
        try:
            if self.learner.weights_version == 0:
                if not self.bootstrap():
                    return 0
            else:
                version = self.publish()  # resumed: serve the restored weights right away
                self.log(f"[learner] serving restored weights as version {version}")
            if self.learner.step < self.steps:
                self.train()
            return 0
        finally:
            self.close()

    def close(self) -> None:
        if self.prefetcher is not None:
            self.prefetcher.close()
        has_ckpt = any((self.run_dir / "checkpoints").glob("ckpt-*.pt"))
        if self.learner.step > 0 and (self.learner.step != self.last_ckpt_step or not has_ckpt):
            path = self.checkpoint()
            self.log(f"[learner] final checkpoint {path}")
        starve = self.wait_s / self.train_s if self.train_s > 0 else float("nan")
        self.log(f"[learner] stopped at step {self.learner.step}, weights version "
                 f"{self.learner.weights_version}, starvation {starve:.3f}")
        self._write_status({"learner/starvation_frac": starve if np.isfinite(starve) else 0.0})
        self.metrics.close()
        if self.server is not None:
            self.server.close()
        if self.shm is not None:
            self.shm.close()
        self.replay.close()


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--replay", required=True, help="replay server, tcp://HOST:PORT")
    p.add_argument("--run-dir", required=True, help="checkpoints/, metrics.csv, status.json")
    p.add_argument("--bind", default="tcp://127.0.0.1:5557",
                   help="weights fetch socket (ROUTER); the announce PUB binds the next port. "
                        "A non-loopback address needs --keys (or --insecure)")
    p.add_argument("--announce-bind", default=None, help="announce PUB (default: --bind port+1)")
    p.add_argument("--weights-shm", default=None,
                   help="also publish into this shared-memory slot (actors on this host)")
    p.add_argument("--steps", type=int, default=0,
                   help="stop after this many learner steps in all (0: train.training_steps)")
    p.add_argument("--publish-every", type=int, default=50, help="updates between weight versions")
    p.add_argument("--prefetch", type=int, default=4, help="batches kept ready")
    p.add_argument("--metrics-every-s", type=float, default=10.0)
    p.add_argument("--tb-images-every", type=int, default=1000,
                   help="learner steps between TensorBoard latent/imagination pictures (0: none)")
    add_security_arguments(p)


def run(args: argparse.Namespace) -> int:
    cap_threads()
    stop = StopFlag().install()
    cfg = resolve_config(args)

    def log(line: str) -> None:
        print(line, flush=True)

    from replay.server import ReplayError

    try:
        service = LearnerService(cfg, args.run_dir, args.replay, bind=args.bind,
                                 announce_bind=args.announce_bind, shm_name=args.weights_shm,
                                 steps=args.steps, publish_every=args.publish_every,
                                 prefetch=args.prefetch, metrics_every_s=args.metrics_every_s,
                                 log=log, stop=stop, security=SecurityConfig.from_args(args),
                                 tb_images_every=args.tb_images_every)
    except ReplayError as e:
        log(f"[learner] the replay refused us: {e}")
        return 2
    log(f"[learner] config {service.config_hash} ({cfg.preset}), replay {args.replay}, weights "
        f"tcp {args.bind} ({service.security.describe()})"
        + (f" + shm {args.weights_shm}" if args.weights_shm else "")
        + f", training to step {service.steps}, run dir {args.run_dir}")
    return service.run()
