"""`lucidzero learner`: the training loop (learner.loop) on replay batches, serving weights.

    lucidzero learner --replay tcp://HOST:PORT --run-dir D [--bind tcp://127.0.0.1:PORT]
                      [--weights-shm NAME] [--steps S] [--config-json F]
                      [--keys DIR | --insecure]

The phases, cadences, budgets and resume are the training loop's, the same as `train --inline`
(see learner/loop.py). Here the loop's collaborators are distributed:

- `ReplayBatchSource`: the bootstrap is a wait until the actors' random transitions are in the
  replay; batches are prefetched by a background thread with its own replay client, so the
  train step does not wait on a round trip while the replay has data (the time it does wait is
  the starvation fraction); the replay server's samples-per-insert limiter holds the ratio.
- `ServedWeightsPublisher`: a version announce on PUB plus DEALER/ROUTER fetch (remote actors)
  and a shared-memory slot (actors on this host), see shared/weights.py.

Binding a non-loopback address needs CURVE keys (`--keys`, shared/security.py) or --insecure;
with keys the learner's own replay connection speaks CURVE too. On SIGINT/SIGTERM, or at a
budget, it writes a last checkpoint and exits 0.
"""

from __future__ import annotations

import argparse
import queue
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from learner.loop import TrainingLoop
from replay.client import ReplayClient, ReplayError, connect_replay
from shared.config import RunConfig
from shared.envs import make_spec
from shared.logs import say, setup
from shared.models import build_model
from shared.process import StopFlag, add_config_arguments, cap_threads, resolve_config
from shared.security import NO_SECURITY, SecurityConfig, add_security_arguments
from shared.types import Batch
from shared.weights import ShmWeightsWriter, WeightsManifest, WeightsServer, announce_address

# (model, env spec, config, batch) -> named HWC images: explain.pictures.tensorboard_images
RunPictures = Callable[[Any, Any, RunConfig, Batch], dict[str, Any]]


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


class EnvStepCounter:
    """Env steps of the whole run from the replay's insert counter, kept monotone across
    restarts: of the learner (`base` from its checkpoint; the replay's count at the first look
    is then taken as already counted) and of the replay (its counter dropping means it started
    again from 0). Inserts between the last checkpoint and a learner crash are not recounted.
    A transition is one decision, `per_transition` (env.action_repeat) simulator steps: env
    steps count simulator steps, as the actors' own counters do."""

    def __init__(self, base: float = 0.0, resumed: bool = False, per_transition: int = 1) -> None:
        self.total = base
        self.per_transition = per_transition
        self._last: float | None = None if resumed else 0.0

    def update(self, stats: dict[str, Any]) -> float:
        if "replay/transitions_inserted" not in stats:
            return self.total
        ins = float(stats["replay/transitions_inserted"]) * self.per_transition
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
        # (batch, the replay's rows_written when it was drawn: what PRIORITIES echo)
        self.q: queue.Queue[tuple[Batch, int]] = queue.Queue(maxsize=depth)
        self._make_client = make_client
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.requests = 0
        self.empty_replies = 0
        self.stats_every_s = 2.0
        self.stats: dict[str, Any] | None = None  # the newest replay STATS this thread got
        self._thread = threading.Thread(target=self._run, name="batch-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        client = self._make_client()
        last_stats = -1e9
        try:
            while not self._stop.is_set():
                if time.monotonic() - last_stats >= self.stats_every_s:
                    # the replay's counters (env steps, size) for the loop's rows, fetched here
                    # so that a slow or restarting replay never blocks the train step
                    last_stats = time.monotonic()
                    try:
                        self.stats = dict(client.stats(self.request_timeout_ms))
                    except TimeoutError:
                        pass
                batch = client.sample(self.batch_size, self.request_timeout_ms)
                self.requests += 1
                if batch is None:
                    self.empty_replies += 1
                    continue
                drawn_at = int(client.last_batch_meta.get("rows_written", 0))
                while not self._stop.is_set():
                    try:
                        self.q.put((batch, drawn_at), timeout=0.2)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # noqa: BLE001 - surfaced by get()
            self.error = e
        finally:
            client.close()

    def get(self, timeout_s: float) -> tuple[Batch, int] | None:
        """(batch, rows_written when drawn), or None if none came within timeout_s."""
        if self.error is not None:
            raise RuntimeError(f"batch prefetcher failed: {self.error!r}") from self.error
        try:
            return self.q.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


class ReplayBatchSource:
    """A `learner.loop.BatchSource` over the replay server: prefetched batches, the bootstrap
    as a wait for the actors' random transitions, env steps from the replay's insert counter."""

    def __init__(self, cfg: RunConfig, replay, make_client, prefetch: int,
                 stats_every_s: float = 2.0) -> None:
        self.cfg, self.replay = cfg, replay
        self._make_client = make_client
        self.prefetch_depth = prefetch
        self.prefetcher: BatchPrefetcher | None = None
        self.counter = EnvStepCounter(per_transition=cfg.env.action_repeat)
        self._drawn_at = 0  # rows_written of the replay when the last batch was drawn
        self.priorities_sent = 0
        self.stats: dict[str, Any] = {}
        self.stats_every_s = stats_every_s
        self._stats_t = -1e9

    def refresh_stats(self, force: bool = False) -> dict[str, Any]:
        """The replay's newest counters: from the prefetch thread once it runs (never a wait
        in the train loop), before that (the bootstrap) asked for here."""
        if self.prefetcher is not None:
            got = self.prefetcher.stats
            if got is not None and got is not self.stats:
                self.stats = got
                self.counter.update(got)
            return self.stats
        now = time.monotonic()
        if force or now - self._stats_t >= self.stats_every_s:
            self._stats_t = now
            try:
                self.stats = dict(self.replay.stats(2000))
                self.counter.update(self.stats)
            except TimeoutError:
                pass  # keep the last ones; the replay is busy or restarting
        return self.stats

    def resume(self, env_steps: float, resumed: bool) -> None:
        self.counter = EnvStepCounter(env_steps, resumed=resumed,
                                      per_transition=self.cfg.env.action_repeat)

    def bootstrap(self, n: int, stop, log) -> bool:
        last_log = 0.0
        while not stop.set:
            have = replay_transitions(self.refresh_stats(force=True))
            if have >= max(n, 1):
                return True
            if time.monotonic() - last_log >= 10.0:
                log(f"bootstrap: replay holds {have:.0f} of {n} random transitions")
                last_log = time.monotonic()
            end = time.monotonic() + 0.5
            while not stop.set and time.monotonic() < end:
                time.sleep(0.05)
        return False

    def next_batch(self, stop) -> Batch | None:
        if self.prefetcher is None:
            self.prefetcher = BatchPrefetcher(self._make_client, self.cfg.train.batch_size,
                                              self.prefetch_depth)
        got = None
        while got is None and not stop.set:
            got = self.prefetcher.get(0.2)
        if got is None:
            return None
        batch, self._drawn_at = got
        return batch

    def update_priorities(self, batch: Batch, priorities) -> None:
        """PRIORITIES for the batch just handed out (rows without a value target keep theirs),
        on the main client; the replay skips rows overwritten since the batch was drawn."""
        keep = np.isfinite(priorities)
        if not keep.any():
            return
        try:
            self.replay.update_priorities(batch.indices[keep],
                                          np.maximum(priorities[keep], 1e-6).astype(np.float32),
                                          sampled_at=self._drawn_at)
            self.priorities_sent += int(keep.sum())
        except TimeoutError:
            pass  # the replay is gone or busy: the next batch's priorities will try again

    def env_steps(self) -> float:
        self.refresh_stats()
        return self.counter.total

    def row(self) -> dict[str, float]:
        return {"replay/transitions": replay_transitions(self.stats),
                "replay/size": _stat(self.stats, "replay/rows"),
                "replay/insert_wait_frac": _stat(self.stats, "replay/insert_wait_frac"),
                "replay/off_policy_frac": _stat(self.stats, "replay/off_policy_frac"),
                "learner/prefetch_queue": float(self.prefetcher.q.qsize()
                                                if self.prefetcher else 0)}

    def close(self) -> None:
        if self.prefetcher is not None:
            self.prefetcher.close()
        self.replay.close()


class ServedWeightsPublisher:
    """A `learner.loop.WeightsPublisher`: the shared-memory slot (actors on this host) and the
    TCP weights server with its version announce (actors elsewhere)."""

    def __init__(self, server, shm) -> None:
        self.server, self.shm = server, shm

    def publish(self, version: int, model, learner_step: int, env_steps: float) -> None:
        state = model.state_dict()
        if self.shm is not None:
            self.shm.publish(version, state, learner_step, env_steps)
        if self.server is not None:
            self.server.publish(version, state, learner_step, env_steps)

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
        if self.shm is not None:
            self.shm.close()


def learner_loop(cfg: RunConfig, run_dir: str | Path, replay_addr: str, *,
                 bind: str | None = "tcp://127.0.0.1:5557", announce_bind: str | None = None,
                 shm_name: str | None = None, steps: int = 0,
                 metrics_every_s: float = 10.0, log=say, stop: StopFlag | None = None,
                 security: SecurityConfig | None = None, tb_images_every: int = 1000,
                 pictures: RunPictures | None = None) -> TrainingLoop | None:
    """The training loop wired to the replay server and the weights sockets; None if stopped
    before the replay answered. SecurityError (before anything starts) for a bind that needs
    keys; ReplayError if the replay refuses us. `pictures` draws the TensorBoard pictures
    every `tb_images_every` updates (launch/ passes explain's; none without it)."""
    security = security or NO_SECURITY
    if bind:
        for addr in (bind, announce_bind or announce_address(bind)):
            security.check_bind(addr)
    security.check_client()
    stop = stop or StopFlag()
    run_id = "learner-" + secrets.token_hex(4)
    config_hash = cfg.config_hash()
    spec = make_spec(cfg.env)
    replay = connect_replay(replay_addr, "learner", config_hash, run_id, stop, log,
                            security=security)
    if replay is None:
        return None

    def make_client() -> ReplayClient:
        rid = run_id + "-prefetch-" + secrets.token_hex(2)
        return ReplayClient(replay_addr, "learner", config_hash, rid, security=security)

    source = ReplayBatchSource(cfg, replay, make_client, cfg.replay.prefetch)
    manifest = WeightsManifest.from_state_dict(build_model(spec, cfg.model,
                                                           cfg.train.value_scale).state_dict())
    server = WeightsServer(bind, config_hash, announce_bind, security=security) if bind else None
    shm = ShmWeightsWriter(shm_name, manifest) if shm_name else None
    try:
        return TrainingLoop(cfg, spec, run_dir, source, ServedWeightsPublisher(server, shm),
                            log=log, stop=stop, pictures=None if pictures is None else (
                                lambda m, b: pictures(m, spec, cfg, b)),
                            pictures_every=tb_images_every, steps=steps,
                            metrics_every_s=metrics_every_s)
    except BaseException:
        source.close()
        ServedWeightsPublisher(server, shm).close()
        raise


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
    p.add_argument("--metrics-every-s", type=float, default=10.0)
    p.add_argument("--tb-images-every", type=int, default=1000,
                   help="learner steps between TensorBoard latent/imagination pictures (0: none)")
    add_security_arguments(p)


def run(args: argparse.Namespace, pictures: RunPictures | None = None) -> int:
    """The role's entry point; `pictures`: see `learner_loop` (launch/cli.py passes them)."""
    setup("learner")
    cap_threads()
    cfg = resolve_config(args)
    log = say
    if cfg.train.reanalyse_policy_fraction > 0:  # before it connects to anything
        log(f"train.reanalyse_policy_fraction={cfg.train.reanalyse_policy_fraction}: policy "
            f"targets are reanalysed in the learner only inline (lucidzero train --inline); "
            f"a distributed run has `lucidzero reanalyse` processes for it "
            f"(launch/local.sh --reanalysers N)")
        return 2
    stop = StopFlag().install(log=log, what="after this update")
    security = SecurityConfig.from_args(args)
    try:
        loop = learner_loop(cfg, args.run_dir, args.replay, bind=args.bind,
                            announce_bind=args.announce_bind, shm_name=args.weights_shm,
                            steps=args.steps,
                            metrics_every_s=args.metrics_every_s, log=log, stop=stop,
                            security=security, tb_images_every=args.tb_images_every,
                            pictures=pictures)
    except ReplayError as e:
        log(f"the replay refused us: {e}")
        return 2
    if loop is None:
        return 0
    log(f"config {cfg.config_hash()} ({cfg.preset}), replay {args.replay}, weights "
        f"tcp {args.bind} ({security.describe()})"
        + (f" + shm {args.weights_shm}" if args.weights_shm else "")
        + f", training to step {loop.steps}, run dir {args.run_dir}")
    loop.run()
    return 0
