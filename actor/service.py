"""`lucidzero actor`: one self-play process streaming segments to the replay server.

    lucidzero actor --replay tcp://HOST:PORT --learner tcp://HOST:PORT --id K
                    [--weights-shm NAME] [--run-dir D] [--config-json D/config.json]
                    [--keys DIR]

With `--keys DIR` (this host's directory from `lucidzero keys`) both connections speak CURVE; a
key missing from the server's allowlist ends the actor with exit 2 and a message saying so.

Several environments per process (`actor.num_envs`) searched together (`SelfPlay`). Until weights
version >= 1 arrive (the learner publishes them after bootstrap and pretraining) the actor plays
uniformly random actions: the paper's bootstrap samples (Sec. IV). Newer weights are picked up
between moves, from the learner's shared-memory slot when on its host, else over TCP.

Delivery (docs/DESIGN.md Sec. 2): every segment carries this process's random run id and a sequence
number; the actor keeps it in a bounded window (count and bytes) until the replay acks it, resends
it when no ack came within `actor.ack_timeout_s` (which also covers a reconnect: messages queued to a
vanished peer are gone), and stops stepping while the window is full. It waits; it never drops.

Metrics go to <run_dir>/actors/actor-K/metrics.csv, a summary to summary.json beside it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import secrets
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from actor.self_play import SelfPlay
from replay.client import ReplayError, connect_replay
from shared import wire
from shared.config import RunConfig
from shared.envs import EnvSpec, make_spec
from shared.files import atomic_write_text
from shared.logs import say, setup
from shared.metrics import MetricsWriter
from shared.models import build_model
from shared.process import StopFlag, add_config_arguments, cap_threads, resolve_config
from shared.security import SecurityConfig, add_security_arguments
from shared.types import Segment
from shared.weights import WeightsClient, WeightsManifest, load_snapshot

# ----------------------------------------------------------------------------------------------
# The unacked-segment window
# ----------------------------------------------------------------------------------------------


def seq_ranges(seqs: set[int]) -> list[list[int]]:
    """Sorted seqs as inclusive [first, last] runs: {0, 1, 2, 5} -> [[0, 2], [5, 5]]."""
    out: list[list[int]] = []
    for s in sorted(seqs):
        if out and s == out[-1][1] + 1:
            out[-1][1] = s
        else:
            out.append([s, s])
    return out


def segment_nbytes(seg: Segment) -> int:
    return int(seg.obs.nbytes + seg.actions.nbytes + seg.rewards.nbytes + seg.policies.nbytes
               + seg.root_values.nbytes)


@dataclass
class _Pending:
    seg: Segment
    nbytes: int
    sent_at: float
    sends: int = 1


class SegmentWindow:
    """Segments sent but not yet acked, bounded by count and bytes (a single segment larger than
    the byte bound is still let through alone, or nothing could ever be sent)."""

    def __init__(self, max_segments: int, max_bytes: int) -> None:
        self.max_segments, self.max_bytes = max_segments, max_bytes
        self.pending: OrderedDict[int, _Pending] = OrderedDict()
        self.bytes = 0

    def __len__(self) -> int:
        return len(self.pending)

    def has_room(self, nbytes: int) -> bool:
        if not self.pending:
            return True
        return len(self.pending) < self.max_segments and self.bytes + nbytes <= self.max_bytes

    def add(self, seg: Segment, nbytes: int, now: float) -> None:
        self.pending[seg.seq] = _Pending(seg, nbytes, now)
        self.bytes += nbytes

    def ack(self, seq: int) -> _Pending | None:
        p = self.pending.pop(seq, None)
        if p is not None:
            self.bytes -= p.nbytes
        return p

    def due(self, now: float, timeout_s: float, max_backoff: int = 8) -> list[_Pending]:
        """Pending segments not acked within their timeout, oldest first. The timeout doubles
        with each resend (up to `max_backoff` x): a segment the replay's rate limiter holds is
        only waiting, and resending it is cheap but useless."""
        return [p for p in self.pending.values()
                if now - p.sent_at >= timeout_s * min(2 ** (p.sends - 1), max_backoff)]


class ReconnectWatch:
    """Watches a zmq socket's connections with a monitor socket; `reconnected()` is True when
    a new connection came up since the last call (messages queued to the old one are gone).
    `already_connected`: the socket is connected now (a client that finished its handshake),
    so every connection the monitor sees is a reconnection."""

    def __init__(self, sock: Any, already_connected: bool = True) -> None:
        self._mon = sock.get_monitor_socket(zmq.EVENT_CONNECTED)
        self.connects = int(already_connected)

    def reconnected(self) -> bool:
        again = False
        while self._mon.poll(0):
            if recv_monitor_message(self._mon)["event"] == zmq.EVENT_CONNECTED:
                self.connects += 1
                again = again or self.connects > 1
        return again

    def close(self) -> None:
        self._mon.close(0)


class SegmentSink(Protocol):
    """What the actor needs of `replay.server.ReplayClient`."""

    def send_segment(self, seg: Segment) -> None: ...

    def recv_acks(self, timeout_ms: int) -> list[tuple[int, bool]]: ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------------------------
# The actor process
# ----------------------------------------------------------------------------------------------

ACTOR_COLUMNS = [
    "wall_s", "actor/env_steps", "actor/episodes", "actor/episode_return",
    "actor/weights_version", "actor/versions_received", "actor/acked_versions",
    "actor/acked_with_weights", "actor/segments_sent",
    "actor/segments_acked", "actor/resends", "actor/unacked", "actor/unacked_bytes",
    "actor/window_wait_frac", "perf/env_steps_per_s", "perf/search_frac",
]


@dataclass
class ActorOptions:
    """What differs between the actors of one run (the unacked window is the run's config:
    `actor.window_segments`, `actor.window_mb`, `actor.ack_timeout_s`)."""

    actor_id: int = 0
    drain_s: float = 5.0
    """On stop, wait this long for the last acks."""
    metrics_every_s: float = 10.0
    weights_poll_s: float = 3.0
    """Ask the learner for newer weights at least this often (an announce can be lost)."""
    max_env_steps: int = 0
    """Stop after this many env steps (0 = run until signalled); for benches and tests."""
    seed: int | None = None


class ActorService:
    """Self-play + weights follower + segment window around one `SegmentSink`."""

    def __init__(self, cfg: RunConfig, sink: SegmentSink, weights: Any, opts: ActorOptions,
                 run_dir: str | Path | None = None, run_id: str | None = None,
                 log: Callable[[str], None] = say, stop: StopFlag | None = None) -> None:
        self.cfg, self.sink, self.weights, self.opts, self.log = cfg, sink, weights, opts, log
        self.stop = stop or StopFlag()
        self.run_id = run_id or secrets.token_hex(8)
        self.spec = make_spec(cfg.env)
        self.model = build_model(self.spec, cfg.model, cfg.train.value_scale)
        self.model.eval()
        seed = opts.seed if opts.seed is not None else (
            cfg.train.seed + 7919 * (opts.actor_id + 1) + int(self.run_id[:6], 16) % 100_000)
        self.sp = SelfPlay(cfg, self.spec, None, num_envs=cfg.actor.num_envs, seed=seed,
                           mode="random", actor_run_id=self.run_id)
        a = cfg.actor
        self.window = SegmentWindow(a.window_segments or max(4, 2 * a.num_envs),
                                    int(a.window_mb * 2**20))
        sock = getattr(sink, "sock", None)
        self.reconnect = ReconnectWatch(sock) if sock is not None else None
        self.reconnects = 0
        self.outbox: deque[Segment] = deque()
        self.segments_sent = self.segments_acked = self.resends = self.duplicates = 0
        self.refused = 0
        self.versions_received: list[int] = []
        self.acked_versions: dict[int, int] = {}  # weights version -> segments acked with it
        self._version_logged_at: float | None = None  # monotonic time of the last version line
        self._versions_at_log = 0
        self.acked_seqs: set[int] = set()  # every seq of this run the replay acked (summary)
        self.returns: deque[float] = deque(maxlen=20)
        self.episodes = 0
        self.window_wait_s = 0.0
        self.t0 = time.monotonic()
        self.metrics = None
        self.run_dir = Path(run_dir) if run_dir else None
        if self.run_dir is not None:
            self.out_dir = self.run_dir / "actors" / f"actor-{opts.actor_id}"
            self.metrics = MetricsWriter(self.out_dir, columns=ACTOR_COLUMNS)

    # ------------------------------------------------------------------------------------------
    @property
    def env_steps(self) -> int:
        return self.sp.env_steps

    def _poll_weights(self) -> None:
        if self.weights is None:
            return
        snap = self.weights.poll()
        if snap is None or snap.version < 1:
            return
        load_snapshot(self.model, snap)
        self.model.eval()
        self.sp.set_model(self.model, snap.version)
        self.sp.mode = "train"
        self.versions_received.append(snap.version)
        # a new version comes every train.publish_every updates (seconds apart): one line for
        # the first, then at most one a minute, saying how many arrived since
        now = time.monotonic()
        if self._version_logged_at is None or now - self._version_logged_at >= 60.0:
            since = len(self.versions_received) - self._versions_at_log
            self.log(f"playing with weights version {snap.version} "
                     f"(learner step {snap.learner_step}, via {snap.source}) at env step "
                     f"{self.env_steps}" + (f"; {since} versions since the last line"
                                            if self._version_logged_at is not None else ""))
            self._version_logged_at, self._versions_at_log = now, len(self.versions_received)

    def _send(self, seg: Segment, nbytes: int) -> None:
        self.sink.send_segment(seg)
        self.window.add(seg, nbytes, time.monotonic())
        self.segments_sent += 1

    def _drain_outbox(self) -> None:
        while self.outbox:
            nbytes = segment_nbytes(self.outbox[0])
            if not self.window.has_room(nbytes):
                return
            self._send(self.outbox.popleft(), nbytes)

    def pump(self, timeout_ms: int) -> None:
        """Take acks (waiting up to timeout_ms for the first), resend what timed out, send what
        the window now has room for."""
        refused = getattr(self.sink, "refused", None)
        while refused:  # the replay refused a segment outright: resending cannot help
            seq, code, text = refused.popleft()
            if self.window.ack(seq) is not None:
                self.refused += 1
                self.log(f"replay refused segment {seq} "
                         f"({code}): {text}")
        for seq, dup in self.sink.recv_acks(timeout_ms):
            p = self.window.ack(seq)
            if p is not None:
                self.segments_acked += 1
                self.acked_seqs.add(seq)
                v = p.seg.weights_version
                self.acked_versions[v] = self.acked_versions.get(v, 0) + 1
            self.duplicates += int(dup)
        now = time.monotonic()
        if self.reconnect is not None and self.reconnect.reconnected():
            # The replay came back (a restart, a network cut): what was queued to the old
            # connection is gone. Introduce ourselves again, then resend everything unacked.
            self.reconnects += 1
            self.sink.sock.send_multipart(wire.hello_frames("actor", self.run_id,
                                                            self.cfg.config_hash()))
            due = list(self.window.pending.values())
            self.log(f"replay reconnected: resending "
                     f"{len(due)} unacked segments")
        else:
            due = self.window.due(now, self.cfg.actor.ack_timeout_s)
        for p in due:
            self.sink.send_segment(p.seg)
            p.sent_at, p.sends = now, p.sends + 1
            self.resends += 1
        self._drain_outbox()

    @property
    def fatal(self) -> str | None:
        return getattr(self.weights, "fatal", None) or getattr(self.sink, "fatal", None)

    def run(self) -> int:
        last_metrics = time.monotonic()
        window_start = (last_metrics, self.env_steps, 0.0)
        opts = self.opts
        try:
            while not self.stop.set:
                if self.fatal:
                    self.log(f"stopping: {self.fatal}")
                    return 2
                self._poll_weights()
                if self.outbox:  # backpressure: the window is full; wait, never drop
                    t = time.monotonic()
                    self.pump(100)
                    self.window_wait_s += time.monotonic() - t
                    continue
                self.pump(0)
                stats, segs = self.sp.play_move()
                self.outbox.extend(segs)
                self._drain_outbox()
                for _i, ret, _length in stats.finished:
                    self.returns.append(ret)
                    self.episodes += 1
                now = time.monotonic()
                if now - last_metrics >= opts.metrics_every_s:
                    self._write_metrics(now, window_start)
                    window_start = (now, self.env_steps, self.sp.timing["search"])
                    last_metrics = now
                if opts.max_env_steps and self.env_steps >= opts.max_env_steps:
                    break
            return 0
        finally:
            self._finish()

    def _write_metrics(self, now: float, window_start: tuple[float, int, float]) -> None:
        t, steps, search = window_start
        dt = max(now - t, 1e-9)
        row = {"wall_s": now - self.t0, "actor/env_steps": self.env_steps,
               "actor/episodes": self.episodes,
               "actor/episode_return": float(np.mean(self.returns)) if self.returns else "",
               "actor/weights_version": self.sp.weights_version,
               "actor/versions_received": len(self.versions_received),
               "actor/acked_versions": sum(1 for v in self.acked_versions if v >= 1),
               "actor/acked_with_weights": sum(n for v, n in self.acked_versions.items() if v >= 1),
               "actor/segments_sent": self.segments_sent,
               "actor/segments_acked": self.segments_acked, "actor/resends": self.resends,
               "actor/unacked": len(self.window), "actor/unacked_bytes": self.window.bytes,
               "actor/window_wait_frac": self.window_wait_s / max(now - self.t0, 1e-9),
               "perf/env_steps_per_s": (self.env_steps - steps) / dt,
               "perf/search_frac": (self.sp.timing["search"] - search) / dt}
        if self.metrics is not None:
            self.metrics.write(row)
            self._write_summary()  # also while running: a killed actor leaves what it had
        self.log(f"env steps {self.env_steps} "
                 f"({row['perf/env_steps_per_s']:.0f}/s), weights v{self.sp.weights_version}, "
                 f"sent {self.segments_sent} acked {self.segments_acked} unacked "
                 f"{len(self.window)} resends {self.resends}")

    def summary(self) -> dict[str, Any]:
        return {"actor_id": self.opts.actor_id, "run_id": self.run_id,
                "env_steps": self.env_steps, "episodes": self.episodes,
                "segments_sent": self.segments_sent, "segments_acked": self.segments_acked,
                "resends": self.resends, "duplicates": self.duplicates, "refused": self.refused,
                "reconnects": self.reconnects,
                "unacked_at_exit": len(self.window) + len(self.outbox),
                "versions_received": self.versions_received,
                "acked_versions": {str(k): v for k, v in sorted(self.acked_versions.items())},
                # which (run id, seq) the replay acked, for checks against its log
                "acked_count": len(self.acked_seqs),
                "acked_ranges": seq_ranges(self.acked_seqs),
                "acked_sha256": hashlib.sha256(
                    ",".join(map(str, sorted(self.acked_seqs))).encode()).hexdigest(),
                "wall_s": time.monotonic() - self.t0}

    def _write_summary(self) -> None:
        # not durable: rewritten at every window change; the kill test reads it after SIGKILL
        atomic_write_text(self.out_dir / "summary.json", json.dumps(self.summary(), indent=1)
                          + "\n", durable=False)

    def _finish(self) -> None:
        deadline = time.monotonic() + self.opts.drain_s
        while (self.window or self.outbox) and time.monotonic() < deadline and not self.fatal:
            self.pump(100)
        if self.window or self.outbox:
            self.log(f"exiting with {len(self.window)} unacked and "
                     f"{len(self.outbox)} unsent segments")
        if self.metrics is not None:
            self._write_metrics(time.monotonic(), (self.t0, 0, 0.0))
            self.metrics.close()
            self._write_summary()
        self.log(f"summary {json.dumps(self.summary())}")
        if self.reconnect is not None:
            self.reconnect.close()
        self.sp.close()


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    p.add_argument("--replay", required=True, help="replay server, tcp://HOST:PORT")
    p.add_argument("--learner", default=None, help="learner weights server, tcp://HOST:PORT")
    p.add_argument("--id", dest="actor_id", type=int, default=0, help="actor number (seeds, files)")
    p.add_argument("--weights-shm", default=None,
                   help="name of the learner's shared-memory weights slot (same host only)")
    p.add_argument("--run-dir", default=None, help="where actors/actor-K/ metrics go")
    p.add_argument("--metrics-every-s", type=float, default=ActorOptions.metrics_every_s)
    p.add_argument("--max-env-steps", type=int, default=0,
                   help="stop after this many env steps (0: until SIGINT/SIGTERM)")
    add_security_arguments(p)


@dataclass
class Links:
    """A role's connections: the learner's weights (shared memory and/or TCP) and the replay."""

    weights: Any  # shared.weights.WeightsClient
    replay: Any  # replay.client.ReplayClient, None for a role that does not talk to the replay

    def close(self) -> None:
        if self.replay is not None:
            self.replay.close()
        self.weights.close()


@dataclass
class RoleStart:
    """What the actor, reanalyser and evaluator each set up before they connect."""

    cfg: RunConfig
    stop: StopFlag
    security: SecurityConfig
    spec: EnvSpec
    model: Any  # shared.models.LucidModel, eval mode, initial weights


def start_role(args: argparse.Namespace, role: str, stop_what: str) -> RoleStart | int:
    """The common start of the roles that follow the learner's weights: the log channel named
    `role`, thread caps, the stop flag, the run's config, the security settings checked, the
    env spec and a model. Exit code 2 (said in the log) when neither `--learner` nor
    `--weights-shm` says where the weights come from; config and security errors are raised
    (the command's entry point turns them into exit 2)."""
    setup(role)
    cap_threads()
    stop = StopFlag().install(log=say, what=stop_what)
    cfg = resolve_config(args)
    if not args.learner and not args.weights_shm:
        say("give --learner ADDR and/or --weights-shm NAME: the weights come from one of them")
        return 2
    security = SecurityConfig.from_args(args)
    security.check_client()  # SecurityError (exit 2) before anything connects
    spec = make_spec(cfg.env)
    model = build_model(spec, cfg.model, cfg.train.value_scale)
    model.eval()
    return RoleStart(cfg, stop, security, spec, model)


def open_links(args: argparse.Namespace, base: RoleStart, run_id: str,
               replay_role: str | None) -> Links | int:
    """The weights client for `--learner` / `--weights-shm` and, with `replay_role`, the replay
    at `--replay` once it answers HELLO (told the env's action count). An exit code instead
    when the replay refuses us (2, said in the log) or the role was stopped while
    waiting for it (0); the weights client is closed then. The actor, reanalyser and
    evaluator start through this one function."""
    cfg = base.cfg
    weights = WeightsClient(args.learner, cfg.config_hash(), run_id,
                            WeightsManifest.from_state_dict(base.model.state_dict()),
                            shm_name=args.weights_shm, log=say, security=base.security)
    if replay_role is None:
        return Links(weights, None)
    try:
        replay = connect_replay(args.replay, replay_role, cfg.config_hash(), run_id, base.stop,
                                say, security=base.security)
    except ReplayError as e:
        say(f"the replay refused us: {e}")
        weights.close()
        return 2
    if replay is None:
        weights.close()
        return 0
    replay.num_actions = base.spec.num_actions
    return Links(weights, replay)


def run(args: argparse.Namespace) -> int:
    base = start_role(args, f"actor {args.actor_id}", "after this move")
    if isinstance(base, int):
        return base
    cfg = base.cfg
    run_id = secrets.token_hex(8)
    links = open_links(args, base, run_id, "actor")
    if isinstance(links, int):
        return links
    sink, weights = links.replay, links.weights
    opts = ActorOptions(actor_id=args.actor_id, metrics_every_s=args.metrics_every_s,
                        max_env_steps=args.max_env_steps)
    say(f"run id {run_id}, config {cfg.config_hash()} ({cfg.preset}), "
        f"{cfg.actor.num_envs} envs, replay {args.replay}, weights "
        f"{'shm ' + args.weights_shm if args.weights_shm else 'tcp ' + str(args.learner)}, "
        f"{base.security.describe()}")
    service = ActorService(cfg, sink, weights, opts, run_dir=args.run_dir, run_id=run_id,
                           log=say, stop=base.stop)
    try:
        rc = service.run()
    except ReplayError as e:
        say(f"the replay refused us: {e}")
        rc = 2
    finally:
        weights.close()
        sink.close()
    return rc
