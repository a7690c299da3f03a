"""The replay server (`lucidzero replay`); its client is replay/client.py.

    lucidzero replay --run-dir runs/R [--bind tcp://127.0.0.1:5555] [--fsync always|none]
                     [--log-file-mb 64] [--preset P --config F --set k=v]
                     [--keys DIR | --insecure]

A non-loopback --bind needs CURVE keys (`--keys`, shared/security.py) or an explicit --insecure.

One ROUTER socket (docs/DESIGN.md Sec. 2). Every client first says HELLO with its role and config
hash; the conversation, each message built and checked by `shared.wire`:

    actor:   HELLO(role=actor)   -> HELLO_OK | ERROR config_mismatch (naming both hashes)
             SEGMENT(run, seq)   -> ACK(acked=[seq], duplicates) once the segment is in the
                                    durable log and the ring; a repeat of a stored (run, seq)
                                    is acked with duplicates=True and not stored again
    learner: HELLO(role=learner) -> HELLO_OK
             SAMPLE(batch_size)  -> BATCH (the fields of `shared.types.Batch`) when the rate
                                    limiter allows; until then the request is held, one per peer
                                    (a newer SAMPLE replaces it), and answered when inserts
                                    allow; BATCH meta `rows_written` is what PRIORITIES echo
             PRIORITIES          -> stored (no reply); its header seq, if not 0, is the batch's
                                    `rows_written`, so rows overwritten since are skipped
    reanalyser: HELLO(role=reanalyser) -> HELLO_OK
             SAMPLE(batch_size)  -> BATCH at once, outside the rate limiter (it trains nothing)
                                    once the replay holds its minimum size
             TARGETS             -> the rows' root values and policies replaced (no reply),
                                    overwritten rows skipped as for PRIORITIES; the log keeps
                                    the actors' originals (a restarted replay has those)
    any:     STATS_REQUEST -> STATS; HEARTBEAT -> HEARTBEAT
             anything refused -> ERROR(code, text), counted per code and logged (rate-limited);
             a message from a peer that has not said HELLO -> ERROR unknown_peer

Segments wait (unacked) while the limiter refuses inserts; the actor's unacked window is the
backpressure. Waiting segments are bounded in count and bytes; beyond that a segment is dropped
unacked (the actor resends it). Should both sides wait on each other (an error buffer smaller
than a segment plus a batch), the insert goes ahead and `replay/limiter_overrides` counts it.

On start the ring is rebuilt from the log (FIFO eviction applies), dedupe state with it.

This module is the socket side (the ROUTER, peers and their roles, dispatch, refusals); the ring,
limiter, log, priorities, targets and stats are `replay.core.ReplayCore`, testable without zmq.
"""

from __future__ import annotations

import collections
import errno
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from replay.buffer import ReplayBuffer
from replay.core import MAX_BATCH_SIZE, ReplayCore, RestoreReport, importance_weights
from replay.dedupe import SeqDedupe
from replay.limiter import RateLimiter
from replay.log import SegmentLog
from shared import sockets, wire
from shared.config import RunConfig
from shared.envs import EnvSpec, policy_width_for
from shared.security import (
    NO_SECURITY,
    SecurityConfig,
    auth_denials,
)
from shared.types import Batch
from shared.wire import Kind, WireError

__all__ = ["DEFAULT_BIND", "MAX_BATCH_SIZE", "ROLES", "SERVER_KINDS", "ReplayServer",
           "RestoreReport", "importance_weights", "segment_limits"]

_log = logging.getLogger("replay.server")

DEFAULT_BIND = "tcp://127.0.0.1:5555"
ROLES = frozenset({"actor", "learner", "evaluator", "monitor", "reanalyser"})
_ROLE_KINDS: dict[str, frozenset[Kind]] = {
    "actor": frozenset({Kind.SEGMENT}),
    "learner": frozenset({Kind.SAMPLE, Kind.PRIORITIES}),
    "reanalyser": frozenset({Kind.SAMPLE, Kind.TARGETS}),
    "evaluator": frozenset(),
    "monitor": frozenset(),
}
_ANY_ROLE_KINDS = frozenset({Kind.HELLO, Kind.STATS_REQUEST, Kind.HEARTBEAT})
SERVER_KINDS = frozenset({Kind.HELLO, Kind.SEGMENT, Kind.SAMPLE, Kind.PRIORITIES,
                          Kind.TARGETS, Kind.STATS_REQUEST, Kind.HEARTBEAT})


def segment_limits(cfg: RunConfig, spec: EnvSpec) -> tuple[wire.Limits, int]:
    """Wire limits for SEGMENTs of this run, and the socket's MAXMSGSIZE.

    The largest legitimate segment is a whole episode (max_episode_steps + 1 rows) or one actor
    segment, whichever is longer. The wire refuses (and counts) frames a quarter above that;
    libzmq drops the connection of a peer sending a frame over twice that (MAXMSGSIZE is per
    frame), so a flood never reaches memory and a moderate overshoot is still reported.
    """
    rows = max(cfg.actor.segment_length, cfg.env.max_episode_steps) + 1
    frame_bytes = math.prod(spec.frame_shape) * np.dtype(spec.frame_dtype).itemsize
    policy_bytes = policy_width_for(spec, cfg.model.policy_head) * 4
    largest = rows * max(frame_bytes, policy_bytes)
    total = rows * (frame_bytes + policy_bytes + 12)
    limits = wire.Limits(max_frames=16, max_header_bytes=64 * 1024,
                         max_frame_bytes=int(largest * 1.25) + 64 * 1024,
                         max_total_bytes=int(total * 1.25) + 256 * 1024)
    return limits, 2 * limits.max_frame_bytes + (1 << 20)


# ----------------------------------------------------------------------------------------------
# The server
# ----------------------------------------------------------------------------------------------


@dataclass
class _Peer:
    role: str
    run_id: str
    last_seen: float


class ReplayServer:
    """A `ReplayCore` behind one ROUTER socket: handshakes, roles, dispatch, refusals.

    In-process use: `serve_forever()` in a thread and `stop()` from another, or `poll_once()`
    in a loop; `close()` when done. `address` is the bound endpoint (bind to port `*` for a
    free one). Not thread-safe apart from `stop()`.
    """

    def __init__(self, cfg: RunConfig, spec: EnvSpec, bind: str = DEFAULT_BIND,
                 run_dir: str | Path = "runs/replay", *, fsync: str = "always",
                 log_file_bytes: int = 64 << 20, prioritized: bool | None = None,
                 samples_per_insert: float | None = None, min_size_to_sample: int | None = None,
                 error_buffer: float | None = None, sample_credit: float | None = None,
                 max_held_segments: int = 256,
                 max_held_bytes: int = 512 << 20, stats_every_s: float = 10.0, seed: int = 0,
                 context: zmq.Context | None = None,
                 log: Callable[[str], None] | None = None,
                 security: SecurityConfig | None = None) -> None:
        self.security = security or NO_SECURITY
        self.security.check_bind(bind)  # SecurityError before anything is touched
        self.config_hash = cfg.config_hash()
        self.limits, self.max_msg_size = segment_limits(cfg, spec)
        # Checks a SEGMENT exactly as the full decode does, in far less Python per message;
        # whatever it is not sure of goes through the full decode (and its precise errors).
        self._segment_decoder = wire.SegmentDecoder(
            self.limits, config_hash=self.config_hash, expected_obs_shape=spec.frame_shape,
            expected_num_actions=spec.num_actions,
            expected_policy_width=policy_width_for(spec, cfg.model.policy_head))
        self.rejects = wire.RejectCounter("replay", logger=_log)
        self._peers: dict[bytes, _Peer] = {}
        self._stop = threading.Event()
        self.stats_every_s = stats_every_s
        self._closed = False

        self.core = ReplayCore(cfg, spec, run_dir, fsync=fsync, log_file_bytes=log_file_bytes,
                               prioritized=prioritized, samples_per_insert=samples_per_insert,
                               min_size_to_sample=min_size_to_sample, error_buffer=error_buffer,
                               sample_credit=sample_credit, max_held_segments=max_held_segments,
                               max_held_bytes=max_held_bytes, seed=seed, reply=self._send,
                               log=log)
        self._next_stats = time.monotonic() + stats_every_s

        self._ctx = context or zmq.Context.instance()
        self.sock = self._ctx.socket(zmq.ROUTER)
        s = self.sock
        sockets.configure(s, "replay", max_msg=self.max_msg_size)
        s.setsockopt(zmq.ROUTER_MANDATORY, 1)  # an unroutable reply raises instead of vanishing
        s.setsockopt(zmq.ROUTER_HANDOVER, 1)  # a reconnecting client keeps its identity
        self.security_mode = self.security.configure_server(s, bind)
        s.bind(bind)
        self.address: str = s.getsockopt_string(zmq.LAST_ENDPOINT)
        self._poller = zmq.Poller()
        self._poller.register(s, zmq.POLLIN)

    # The core's parts, for callers and tests that read them
    @property
    def cfg(self) -> RunConfig:
        return self.core.cfg

    @property
    def spec(self) -> EnvSpec:
        return self.core.spec

    @property
    def run_dir(self) -> Path:
        return self.core.run_dir

    @property
    def buffer(self) -> ReplayBuffer:
        return self.core.buffer

    @property
    def limiter(self) -> RateLimiter:
        return self.core.limiter

    @property
    def log(self) -> SegmentLog:
        return self.core.log

    @property
    def dedupe(self) -> SeqDedupe:
        return self.core.dedupe

    @property
    def priority(self) -> np.ndarray:
        return self.core.priority

    @property
    def prioritized(self) -> bool:
        return self.core.prioritized

    @property
    def counters(self) -> collections.Counter[str]:
        return self.core.counters

    @property
    def restore_report(self) -> RestoreReport:
        return self.core.restore_report

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn now (`ReplayCore.sample`)."""
        return self.core.sample(batch_size)

    # ------------------------------------------------------------------------------------------
    def stop(self) -> None:
        """Ask `serve_forever` to return (thread- and signal-safe)."""
        self._stop.set()

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def serve_forever(self, poll_ms: int = 100) -> None:
        """Serve until `stop()`; flushes the log when it returns (the socket stays open)."""
        while not self._stop.is_set():
            self.poll_once(poll_ms)
        self.log.sync()

    def poll_once(self, timeout_ms: int = 100, max_messages: int = 256) -> int:
        """Wait up to timeout_ms for messages, handle what came (up to max_messages), commit
        waiting segments the limiter admits, answer waiting SAMPLEs; return messages handled."""
        handled = 0
        if self._poller.poll(timeout_ms):
            # Consecutive SEGMENTs from actors have their arrays checked together (one numpy
            # pass per array kind), just before the next other message, so order is kept.
            run: list[tuple[bytes, list[Any], wire.ParsedSegment]] = []
            recv = self.sock.recv
            while handled < max_messages:
                # recv_multipart without its getsockopt(RCVMORE) per part, which cost tens of
                # us a message: parts arrive together, and each Frame knows if more follow.
                try:
                    part = recv(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                ident, frames = part.bytes, []
                while part.more:
                    part = recv(zmq.NOBLOCK, copy=False)
                    frames.append(part)
                handled += 1
                peer = self._peers.get(ident)
                parsed = self._segment_decoder.parse(frames) \
                    if peer is not None and peer.role == "actor" else None
                if parsed is not None:
                    run.append((ident, frames, parsed))
                    continue
                if run:
                    self._take_segments(run)
                    run = []
                self._handle(ident, frames)
            if run:
                self._take_segments(run)
        self.core.progress()
        now = time.monotonic()
        self.core.note_rates(now)
        if now >= self._next_stats:
            self._next_stats = now + self.stats_every_s
            self.core.write_stats_row(self.stats())
            self._prune_peers(now)
        return handled


    # ------------------------------------------------------------------------------------------
    # Messages
    # ------------------------------------------------------------------------------------------
    def _take_segments(self, run: list[tuple[bytes, list[Any], wire.ParsedSegment]]) -> None:
        """SEGMENTs whose headers `SegmentDecoder.parse` passed, in arrival order. Those the
        fast checks pass are taken as `_on_segment` would; the rest (and any whose peer is
        gone meanwhile) go through `_handle`, for the same answer, errors included."""
        built = self._segment_decoder.build([p for _, _, p in run])
        now = time.monotonic()
        for (ident, frames, _), fast in zip(run, built, strict=True):
            peer = self._peers.get(ident)
            if fast is None or peer is None or peer.role != "actor":
                self._handle(ident, frames)
                continue
            peer.last_seen = now
            self.core.counters["segments_received"] += 1
            seg = fast.segment
            try:
                self.core.take_segment(ident, seg, frames, fast.nbytes, fast.transitions)
            except WireError as e:
                self.rejects.reject(e, peer=self._peer_name(ident, peer))
                self._send(ident, wire.error_frames_for(e, seq=seg.seq,
                                                        config_hash=self.config_hash))
            except Exception as e:  # a bug must not take the server down with it
                self.core.counters["internal_errors"] += 1
                _log.exception("replay: internal error on a message from %s",
                               self._peer_name(ident, peer))
                self._send(ident, wire.error_frames("internal", f"{type(e).__name__}: {e}",
                                                    seq=seg.seq, config_hash=self.config_hash))

    def _handle(self, ident: bytes, frames: Sequence[Any]) -> None:
        peer = self._peers.get(ident)
        seq = 0
        try:
            msg = wire.decode(frames, self.limits, SERVER_KINDS, allow_nan=wire.SEGMENT_ALLOW_NAN)
            seq = msg.seq
            if msg.kind is Kind.HELLO:
                self._on_hello(ident, msg)
                return
            if peer is None:
                raise WireError("unknown_peer", f"{msg.kind.name} from a peer that has not "
                                                f"said HELLO (or was forgotten); say HELLO first")
            peer.last_seen = time.monotonic()
            if msg.kind not in _ANY_ROLE_KINDS and msg.kind not in _ROLE_KINDS[peer.role]:
                raise WireError("unexpected_kind", f"{msg.kind.name} is not taken from a "
                                                   f"{peer.role}")
            if msg.kind is Kind.SEGMENT:
                self._on_segment(ident, msg, frames)
            elif msg.kind is Kind.SAMPLE and peer.role == "reanalyser":
                self.core.on_reanalyse_sample(ident, msg)
            elif msg.kind is Kind.SAMPLE:
                self.core.on_sample(ident, msg)
            elif msg.kind is Kind.PRIORITIES:
                self.core.on_priorities(msg)
            elif msg.kind is Kind.TARGETS:
                self.core.on_targets(msg)
            elif msg.kind is Kind.STATS_REQUEST:
                self._send(ident, wire.stats_frames(self.stats(), config_hash=self.config_hash))
            elif msg.kind is Kind.HEARTBEAT:
                self._send(ident, wire.encode(Kind.HEARTBEAT, config_hash=self.config_hash))
        except WireError as e:
            self.rejects.reject(e, peer=self._peer_name(ident, peer))
            self._send(ident, wire.error_frames_for(e, seq=seq, config_hash=self.config_hash))
        except Exception as e:  # a bug must not take the server down with it
            self.core.counters["internal_errors"] += 1
            _log.exception("replay: internal error on a message from %s",
                           self._peer_name(ident, peer))
            self._send(ident, wire.error_frames("internal", f"{type(e).__name__}: {e}", seq=seq,
                                                config_hash=self.config_hash))

    @staticmethod
    def _peer_name(ident: bytes, peer: _Peer | None) -> str:
        text = ident.decode("ascii", "replace")
        name = text if ident.isascii() and text.isprintable() else ident.hex()
        return f"{peer.role}:{name}" if peer else name

    def _on_hello(self, ident: bytes, msg: wire.Message) -> None:
        wire.check_config_hash(self.config_hash, msg.config_hash)
        role = msg.meta["role"]
        if role not in ROLES:
            raise WireError("bad_meta", f"unknown role {role!r:.40}; known: {sorted(ROLES)}")
        self._peers[ident] = _Peer(role, msg.run_id, time.monotonic())
        self.core.counters[f"hello/{role}"] += 1
        self._send(ident, wire.encode(Kind.HELLO_OK, config_hash=self.config_hash, meta={
            "transitions": self.buffer.num_transitions, "capacity": self.buffer.capacity}))

    def _on_segment(self, ident: bytes, msg: wire.Message, frames: Sequence[Any]) -> None:
        wire.check_config_hash(self.config_hash, msg.config_hash)
        self.core.counters["segments_received"] += 1
        seg = wire.segment_from_message(msg, self.spec.frame_shape, self.spec.num_actions,
                                        self.core.policy_width)
        self.core.take_segment(ident, seg, frames, sum(memoryview(f).nbytes for f in frames),
                           seg.num_transitions)


    def _send(self, ident: bytes, frames: Sequence[Any]) -> bool:
        try:
            self.sock.send_multipart([ident, *frames], zmq.NOBLOCK, copy=False)
            return True
        except zmq.Again:  # the peer's queue is full
            self.core.counters["send_failed"] += 1
        except zmq.ZMQError as e:
            if e.errno != errno.EHOSTUNREACH:  # the peer is gone (ROUTER_MANDATORY)
                raise
            self.core.counters["send_failed"] += 1
            self._peers.pop(ident, None)
            self.core.forget(ident)
        return False

    def _prune_peers(self, now: float, idle_s: float = 600.0) -> None:
        for ident in [i for i, p in self._peers.items() if now - p.last_seen > idle_s]:
            del self._peers[ident]
            self.core.forget(ident)

    def stats(self) -> dict[str, float]:
        """`ReplayCore.stats` with the socket side's peers and CURVE denials."""
        return self.core.stats(len(self._peers), auth_denials(self._ctx), self.rejects)

    # ------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Flush and close the log, write a last stats row, close the socket."""
        if self._closed:
            return
        self._closed = True
        self.core.close(self.stats)
        self.sock.close(sockets.OPTIONS["replay"].linger_ms)
