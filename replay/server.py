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
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import errno
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from replay.buffer import ReplayBuffer, policy_entries_for
from replay.client import (
    BATCH_FIELDS,
    HEARTBEAT_IVL_MS,
    HEARTBEAT_TIMEOUT_MS,
    HEARTBEAT_TTL_MS,
    HWM,
    LINGER_MS,
)
from replay.dedupe import SeqDedupe
from replay.limiter import limiter_for
from replay.log import SegmentLog
from shared import wire
from shared.config import RunConfig
from shared.envs import EnvSpec
from shared.security import (
    NO_SECURITY,
    SecurityConfig,
    auth_denials,
)
from shared.types import Batch, Segment
from shared.wire import Kind, WireError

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
MAX_BATCH_SIZE = 65536


def importance_weights(probs: np.ndarray, n: int, beta: float) -> np.ndarray:
    """Prioritized replay's importance-sampling weights (Schaul et al. 2016, Sec. 3.4):
    w_i = (n P(i))^-beta for samples drawn with probabilities `probs` from `n` rows, divided by
    the batch's largest, so they only ever scale a loss down. float32 [B]."""
    w = (n * probs.astype(np.float64)) ** -beta
    return (w / w.max()).astype(np.float32)


def segment_limits(cfg: RunConfig, spec: EnvSpec) -> tuple[wire.Limits, int]:
    """Wire limits for SEGMENTs of this run, and the socket's MAXMSGSIZE.

    The largest legitimate segment is a whole episode (max_episode_steps + 1 rows) or one actor
    segment, whichever is longer. The wire refuses (and counts) frames a quarter above that;
    libzmq drops the connection of a peer sending a frame over twice that (MAXMSGSIZE is per
    frame), so a flood never reaches memory and a moderate overshoot is still reported.
    """
    rows = max(cfg.actor.segment_length, cfg.env.max_episode_steps) + 1
    frame_bytes = math.prod(spec.frame_shape) * np.dtype(spec.frame_dtype).itemsize
    policy_bytes = spec.policy_width * 4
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


@dataclass
class _Held:
    """A validated segment waiting for the limiter (not yet logged, not yet acked)."""

    ident: bytes
    seg: Segment
    frames: list[Any]
    nbytes: int
    transitions: int  # seg.num_transitions, counted once


@dataclass(frozen=True)
class RestoreReport:
    segments: int
    transitions: int
    skipped: int  # records that failed decoding or were repeats
    torn: int  # torn/corrupt records cut from the log
    seconds: float


class ReplayServer:
    """Ingests segments into a durable log and a `ReplayBuffer`, serves batches, reports stats.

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
        self.cfg, self.spec = cfg, spec
        self.config_hash = cfg.config_hash()
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._print = log or (lambda s: print(s, flush=True))
        # the limiter and sampling come from cfg.replay; the keyword arguments override it for
        # in-process servers (tests), the command line passes none
        self.prioritized = cfg.replay.prioritized if prioritized is None else bool(prioritized)
        self.rng = np.random.default_rng(seed)
        t = cfg.train
        self.buffer = ReplayBuffer(t.replay_capacity, spec.frame_shape, spec.frame_dtype,
                                   spec.policy_width,
                                   policy_entries=policy_entries_for(cfg, spec.policy_width),
                                   frame_stack=spec.frame_stack)
        self.priority = np.zeros(self.buffer.capacity, dtype=np.float64)
        self._max_priority = 1.0
        self.limits, self.max_msg_size = segment_limits(cfg, spec)
        # Checks a SEGMENT exactly as the full decode does, in far less Python per message;
        # whatever it is not sure of goes through the full decode (and its precise errors).
        self._segment_decoder = wire.SegmentDecoder(
            self.limits, config_hash=self.config_hash, expected_obs_shape=spec.frame_shape,
            expected_num_actions=spec.num_actions, expected_policy_width=spec.policy_width)

        self.limiter = limiter_for(cfg, self.buffer.capacity, samples_per_insert,
                                   min_size_to_sample, error_buffer, sample_credit)
        spi, error_buffer = self.limiter.samples_per_insert, self.limiter.error_buffer
        if not self.limiter.window_fits(cfg.actor.segment_length, t.batch_size):
            _log.warning("rate limiter window (error_buffer %.0f) is smaller than one segment "
                         "of %d transitions x %.2f plus a batch of %d; inserts will override it",
                         error_buffer, cfg.actor.segment_length, spi, t.batch_size)

        self.log = SegmentLog(self.run_dir / "replay", log_file_bytes, fsync=fsync)  # type: ignore[arg-type]
        self._dedupe_path = self.run_dir / "replay" / "dedupe.msgpack"
        self.dedupe = SeqDedupe()
        self._file_end: dict[int, int] = {}  # log file -> ring rows_written after its newest record
        self._evict_idle: tuple[int, float] = (-1, 0.0)  # (current file, rows_written - capacity
        # below which the last `_evict_files` scan stays true: nothing to delete)
        self.rejects = wire.RejectCounter("replay", logger=_log)
        self._peers: dict[bytes, _Peer] = {}
        self._pending: dict[bytes, tuple[int, int]] = {}  # peer -> (batch_size, seq), FIFO
        self._held: collections.deque[_Held] = collections.deque()
        self._held_keys: set[tuple[str, int]] = set()
        self._held_bytes = 0
        self.max_held_segments, self.max_held_bytes = max_held_segments, max_held_bytes
        self.counters: collections.Counter[str] = collections.Counter()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._rates: collections.deque[tuple[float, ...]] = collections.deque()
        self.stats_every_s = stats_every_s
        self._next_stats = time.monotonic() + stats_every_s
        self._csv_columns: list[str] | None = None

        self.restore_report = self._restore()

        self._ctx = context or zmq.Context.instance()
        self.sock = self._ctx.socket(zmq.ROUTER)
        s = self.sock
        s.setsockopt(zmq.MAXMSGSIZE, self.max_msg_size)
        s.setsockopt(zmq.SNDHWM, HWM)
        s.setsockopt(zmq.RCVHWM, HWM)
        s.setsockopt(zmq.LINGER, LINGER_MS)
        s.setsockopt(zmq.ROUTER_MANDATORY, 1)  # an unroutable reply raises instead of vanishing
        s.setsockopt(zmq.ROUTER_HANDOVER, 1)  # a reconnecting client keeps its identity
        s.setsockopt(zmq.HEARTBEAT_IVL, HEARTBEAT_IVL_MS)
        s.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_TIMEOUT_MS)
        s.setsockopt(zmq.HEARTBEAT_TTL, HEARTBEAT_TTL_MS)
        self.security_mode = self.security.configure_server(s, bind)
        s.bind(bind)
        self.address: str = s.getsockopt_string(zmq.LAST_ENDPOINT)
        self._poller = zmq.Poller()
        self._poller.register(s, zmq.POLLIN)
        self._closed = False

    # ------------------------------------------------------------------------------------------
    # Restore
    # ------------------------------------------------------------------------------------------
    def _restore(self) -> RestoreReport:
        t0 = time.monotonic()
        segments = transitions = skipped = 0
        restore_limits = wire.Limits(max_frames=16, max_frame_bytes=1 << 31,
                                     max_total_bytes=1 << 32)
        for rec in self.log.replay():
            try:
                seg = wire.decode_segment(rec.frames, restore_limits,
                                          expected_obs_shape=self.spec.frame_shape,
                                          expected_num_actions=self.spec.num_actions,
                                          expected_policy_width=self.spec.policy_width)
                if seg.num_rows > self.buffer.capacity:
                    raise WireError("bad_segment", "segment longer than the replay capacity")
            except WireError as e:
                _log.warning("replay log record %d@%d refused on restore: %s",
                             rec.file_no, rec.offset, e)
                skipped += 1
                continue
            if (seg.actor_run_id, seg.seq) in self.dedupe:
                skipped += 1
                continue
            self._store(seg, rec.file_no)
            segments += 1
            transitions += seg.num_transitions
        if self._dedupe_path.exists():
            try:
                self.dedupe.merge(SeqDedupe.from_bytes(self._dedupe_path.read_bytes()))
            except (ValueError, OSError) as e:
                _log.warning("ignoring %s: %s", self._dedupe_path, e)
        self.limiter.restore(self.limiter.inserts, self.buffer.num_transitions)
        self.counters.clear()
        self._evict_files()
        report = RestoreReport(segments, transitions, skipped, len(self.log.torn),
                               time.monotonic() - t0)
        cuts = ", ".join(f"file {r.file_no} at {r.offset}: {r.reason}" for r in self.log.torn)
        torn = f"; dropped a torn/corrupt tail ({cuts})" if cuts else "; no torn tail"
        self._print(f"[replay] restored {segments} segments, {transitions} transitions from "
                    f"{self.log.dir} ({self.buffer.num_transitions} held after FIFO eviction, "
                    f"{skipped} skipped){torn}")
        return report

    # ------------------------------------------------------------------------------------------
    # Loop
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
        self._progress()
        now = time.monotonic()
        self.limiter.note_waiting(bool(self._held), bool(self._pending))
        if not self._rates or now - self._rates[-1][0] >= 1.0:
            self._rates.append(self._rate_point(now))
            while len(self._rates) > 2 and now - self._rates[1][0] > 10.0:
                self._rates.popleft()
        if now >= self._next_stats:
            self._next_stats = now + self.stats_every_s
            self._write_stats_row()
            self._prune_peers(now)
        return handled

    def _progress(self) -> None:
        # Inserts free sample budget and samples free insert budget: go until neither moves.
        for _ in range(1000):
            stored = self._commit_held()
            served = self._serve_pending()
            if not stored and not served:
                break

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
            self.counters["segments_received"] += 1
            seg = fast.segment
            try:
                self._take_segment(ident, seg, frames, fast.nbytes, fast.transitions)
            except WireError as e:
                self.rejects.reject(e, peer=self._peer_name(ident, peer))
                self._send(ident, wire.error_frames_for(e, seq=seg.seq,
                                                        config_hash=self.config_hash))
            except Exception as e:  # a bug must not take the server down with it
                self.counters["internal_errors"] += 1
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
                self._on_reanalyse_sample(ident, msg)
            elif msg.kind is Kind.SAMPLE:
                self._on_sample(ident, msg)
            elif msg.kind is Kind.PRIORITIES:
                self._on_priorities(msg)
            elif msg.kind is Kind.TARGETS:
                self._on_targets(msg)
            elif msg.kind is Kind.STATS_REQUEST:
                self._send(ident, wire.stats_frames(self.stats(), config_hash=self.config_hash))
            elif msg.kind is Kind.HEARTBEAT:
                self._send(ident, wire.encode(Kind.HEARTBEAT, config_hash=self.config_hash))
        except WireError as e:
            self.rejects.reject(e, peer=self._peer_name(ident, peer))
            self._send(ident, wire.error_frames_for(e, seq=seq, config_hash=self.config_hash))
        except Exception as e:  # a bug must not take the server down with it
            self.counters["internal_errors"] += 1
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
        self.counters[f"hello/{role}"] += 1
        self._send(ident, wire.encode(Kind.HELLO_OK, config_hash=self.config_hash, meta={
            "transitions": self.buffer.num_transitions, "capacity": self.buffer.capacity}))

    def _on_segment(self, ident: bytes, msg: wire.Message, frames: Sequence[Any]) -> None:
        wire.check_config_hash(self.config_hash, msg.config_hash)
        self.counters["segments_received"] += 1
        seg = wire.segment_from_message(msg, self.spec.frame_shape, self.spec.num_actions,
                                        self.spec.policy_width)
        self._take_segment(ident, seg, frames, sum(memoryview(f).nbytes for f in frames),
                           seg.num_transitions)

    def _take_segment(self, ident: bytes, seg: Segment, frames: Sequence[Any], nbytes: int,
                      transitions: int) -> None:
        """A validated SEGMENT: ack a repeat, or hold it for the limiter and the log."""
        if seg.num_rows > self.buffer.capacity:
            raise WireError("bad_segment", f"segment of {seg.num_rows} rows exceeds the replay "
                                           f"capacity of {self.buffer.capacity}")
        key = (seg.actor_run_id, seg.seq)
        if key in self.dedupe:
            self.counters["segments_duplicate"] += 1
            self._send(ident, wire.ack_frames([seg.seq], True, run_id=seg.actor_run_id,
                                              config_hash=self.config_hash))
            return
        if key in self._held_keys:  # a resend of one still waiting: its ack will come
            self.counters["segments_duplicate_waiting"] += 1
            return
        if (len(self._held) >= self.max_held_segments
                or self._held_bytes + nbytes > self.max_held_bytes):
            self.counters["segments_dropped_busy"] += 1  # unacked: the actor resends it
            return
        self._held.append(_Held(ident, seg, list(frames), nbytes, transitions))
        self._held_keys.add(key)
        self._held_bytes += nbytes

    def _on_sample(self, ident: bytes, msg: wire.Message) -> None:
        b = msg.meta["batch_size"]
        if not 1 <= b <= MAX_BATCH_SIZE:
            raise WireError("bad_payload", f"batch_size must be in [1, {MAX_BATCH_SIZE}], got {b}")
        self.counters["sample_requests"] += 1
        self._pending.pop(ident, None)  # a newer request replaces a waiting one, at the back
        self._pending[ident] = (b, msg.seq)

    def _fresh(self, idx: np.ndarray, sampled_at: int, what: str) -> np.ndarray:
        """The mask of rows not overwritten since a batch drawn when `sampled_at` rows had been
        written (0: unknown, all kept); counts the stale ones as `<what>_stale`."""
        if not sampled_at:
            return np.ones(idx.size, dtype=bool)
        # the row's current content was written at absolute row `a`; keep it if a < sampled_at
        w, cap = self.buffer.rows_written, self.buffer.capacity
        a = w - 1 - ((w - 1 - idx) % cap)
        fresh = a < sampled_at
        self.counters[f"{what}_stale"] += int(idx.size - fresh.sum())
        return fresh

    def _on_reanalyse_sample(self, ident: bytes, msg: wire.Message) -> None:
        b = msg.meta["batch_size"]
        if not 1 <= b <= MAX_BATCH_SIZE:
            raise WireError("bad_payload", f"batch_size must be in [1, {MAX_BATCH_SIZE}], got {b}")
        if self.buffer.num_transitions < self.limiter.min_size_to_sample:
            raise WireError("not_ready", f"the replay holds {self.buffer.num_transitions} "
                                         f"transitions, fewer than its minimum size "
                                         f"{self.limiter.min_size_to_sample}; ask again later")
        batch = self.sample(b)
        arrays = {name: getattr(batch, name) for name in BATCH_FIELDS}
        self._send(ident, wire.batch_to_frames(arrays, {"rows_written": self.buffer.rows_written},
                                               seq=msg.seq, config_hash=self.config_hash))
        self.counters["reanalyse_batches_served"] += 1

    def _on_targets(self, msg: wire.Message) -> None:
        idx, rv, pol = wire.targets_from_message(msg)
        cap = self.buffer.capacity
        if idx.size and idx.max() >= cap:
            raise WireError("bad_payload", f"TARGETS index {idx.max()} >= capacity {cap}")
        if pol.shape[1] != self.spec.policy_width:
            raise WireError("bad_shape", f"TARGETS policies have {pol.shape[1]} columns, this "
                                         f"run's env has {self.spec.policy_width}")
        fresh = self._fresh(idx, msg.seq, "targets")
        self.counters["targets_updated"] += self.buffer.set_targets(idx[fresh], rv[fresh],
                                                                    pol[fresh])

    def _on_priorities(self, msg: wire.Message) -> None:
        idx, pri = wire.priorities_from_message(msg)
        cap = self.buffer.capacity
        if idx.size and idx.max() >= cap:
            raise WireError("bad_payload", f"PRIORITIES index {idx.max()} >= capacity {cap}")
        sampled_at = msg.seq
        if sampled_at:
            fresh = self._fresh(idx, sampled_at, "priorities")
            idx, pri = idx[fresh], pri[fresh]
        if idx.size:
            self.priority[idx] = pri
            self._max_priority = max(self._max_priority, float(pri.max()))
        self.counters["priorities_updated"] += int(idx.size)

    # ------------------------------------------------------------------------------------------
    # Inserts and samples
    # ------------------------------------------------------------------------------------------
    def _commit_held(self) -> int:
        done: list[_Held] = []
        lim = self.limiter
        while self._held:
            # The longest run of waiting segments that `can_insert` admits one after another
            # whatever the ring evicts meanwhile (its size-free test: inserts never wait with
            # the ratio off) goes to the log in one write, then into the ring, in order.
            group: list[_Held] = []
            n = 0
            for h in self._held:
                if lim.ratio_on and ((lim.inserts + n + h.transitions) * lim.samples_per_insert
                                     - lim.samples > lim.max_diff):
                    break
                group.append(h)
                n += h.transitions
            if not group:  # the head needs the limiter's full judgement
                h = self._held[0]
                if not lim.can_insert(h.transitions):
                    head = next(iter(self._pending.values()), None)
                    if head is None or lim.can_sample(head[0]):
                        break  # the learner is behind: the actors wait
                    self.counters["limiter_overrides"] += 1  # each side waits on the other
                group.append(h)
            for h in group:
                self._held.popleft()
                self._held_keys.discard((h.seg.actor_run_id, h.seg.seq))
                self._held_bytes -= h.nbytes
            placed = self.log.append_many([h.frames for h in group], sync=False)
            self._store_many([h.seg for h in group], [f for f, _ in placed],
                             [h.transitions for h in group])
            done += group
        if not done:
            return 0
        self.log.sync()  # one fsync for the group, before any of its acks
        # One ACK per peer and actor run for the group (ACK carries a list of seqs).
        acks: dict[tuple[bytes, str], list[int]] = {}
        for h in done:
            acks.setdefault((h.ident, h.seg.actor_run_id), []).append(h.seg.seq)
        for (ident, run_id), seqs in acks.items():
            self._send(ident, wire.ack_frames(seqs, False, run_id=run_id,
                                              config_hash=self.config_hash))
        self._evict_files()
        return len(done)

    def _store(self, seg: Segment, file_no: int, n: int | None = None) -> None:
        """Put a logged segment into the ring; `n`: its num_transitions, if counted already."""
        before = self.buffer.num_transitions
        if n is None:
            n = seg.num_transitions
        rows = self.buffer.add(seg, n)
        self.limiter.insert(n, evicted=before + n - self.buffer.num_transitions)
        self.priority[rows] = self._max_priority
        self.dedupe.add(seg.actor_run_id, seg.seq)
        self._file_end[file_no] = self.buffer.rows_written
        self.counters["segments_stored"] += 1
        self.counters["transitions_inserted"] += n

    def _store_many(self, segs: list[Segment], file_nos: list[int], ns: list[int]) -> None:
        """`_store` for each of segs in order, with one ring write per field for all."""
        if len(segs) == 1:
            self._store(segs[0], file_nos[0], ns[0])
            return
        before, written = self.buffer.num_transitions, self.buffer.rows_written
        rows = self.buffer.add_many(segs, ns)
        n = sum(ns)
        self.limiter.insert(n, evicted=before + n - self.buffer.num_transitions)
        self.priority[rows] = self._max_priority
        for seg, file_no in zip(segs, file_nos, strict=True):
            self.dedupe.add(seg.actor_run_id, seg.seq)
            written += seg.num_rows
            self._file_end[file_no] = written
        self.counters["segments_stored"] += len(segs)
        self.counters["transitions_inserted"] += n

    def _serve_pending(self) -> int:
        served = 0
        while self._pending:
            ident, (b, seq) = next(iter(self._pending.items()))
            if not self.limiter.can_sample(b):
                break
            del self._pending[ident]
            try:
                batch = self.sample(b)
            except Exception as e:  # a bug must not take the server down with it
                self.counters["internal_errors"] += 1
                _log.exception("replay: sampling a batch of %d failed", b)
                self._send(ident, wire.error_frames("internal", f"{type(e).__name__}: {e}",
                                                    seq=seq, config_hash=self.config_hash))
                continue
            arrays = {name: getattr(batch, name) for name in BATCH_FIELDS}
            frames = wire.batch_to_frames(arrays, {"rows_written": self.buffer.rows_written},
                                          seq=seq, config_hash=self.config_hash)
            if self._send(ident, frames):
                self.limiter.sample(b)
                self.counters["batches_served"] += 1
                self.counters["samples_served"] += b
                served += 1
        return served

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn now: uniformly, or with `prioritized` row i with probability
        P(i) = p_i^alpha / sum_k p_k^alpha and the importance weights of `importance_weights`."""
        t = self.cfg.train
        rows, weights = None, None
        if self.prioritized:
            cand = self.buffer.decision_rows()
            r = self.cfg.replay
            p = self.priority[cand] ** r.priority_alpha
            total = p.sum()
            if cand.size and total > 0:
                chosen = self.rng.choice(cand.size, size=batch_size, p=p / total)
                rows = cand[chosen]
                weights = importance_weights(p[chosen] / total, cand.size, r.priority_beta)
        batch = self.buffer.sample(batch_size, t.unroll_steps, t.td_steps, t.discount, self.rng,
                                   rows=rows, bootstrap_obs=t.reanalyse_fraction > 0)
        if weights is not None:
            batch = dataclasses.replace(batch, importance_weights=weights)
        return batch

    def _evict_files(self) -> None:
        """Delete log files whose rows the ring has all overwritten (never the current one)."""
        gone_before = self.buffer.rows_written - self.buffer.capacity
        if gone_before <= 0:
            return
        current = self.log.current_file
        idle_file, idle_below = self._evict_idle
        if current == idle_file and gone_before < idle_below:
            return  # no file listing per insert: the oldest file is still needed
        first_kept = None
        numbers = self.log.file_numbers()
        for n in numbers:
            if n >= current or self._file_end.get(n, -1) > gone_before:
                first_kept = n
                break
        if first_kept is None or first_kept == numbers[0]:
            # Files below `current` take no more records, so this holds until the ring passes
            # the oldest file's end, or a rotation makes a new current file.
            end = self._file_end.get(first_kept, -1) if first_kept is not None else -1
            self._evict_idle = (current, end if first_kept is not None and first_kept < current
                                else math.inf)
            return
        # The deleted files' seqs must stay known: snapshot the dedupe state first.
        tmp = self._dedupe_path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            f.write(self.dedupe.to_bytes())
            f.flush()
            if self.log.fsync == "always":
                os.fsync(f.fileno())
        tmp.replace(self._dedupe_path)
        for n in self.log.delete_files_before(first_kept):
            self._file_end.pop(n, None)
            self.counters["log_files_deleted"] += 1

    def _send(self, ident: bytes, frames: Sequence[Any]) -> bool:
        try:
            self.sock.send_multipart([ident, *frames], zmq.NOBLOCK, copy=False)
            return True
        except zmq.Again:  # the peer's queue is full
            self.counters["send_failed"] += 1
        except zmq.ZMQError as e:
            if e.errno != errno.EHOSTUNREACH:  # the peer is gone (ROUTER_MANDATORY)
                raise
            self.counters["send_failed"] += 1
            self._peers.pop(ident, None)
            self._pending.pop(ident, None)
        return False

    def _prune_peers(self, now: float, idle_s: float = 600.0) -> None:
        for ident in [i for i, p in self._peers.items() if now - p.last_seen > idle_s]:
            del self._peers[ident]
            self._pending.pop(ident, None)

    # ------------------------------------------------------------------------------------------
    # Stats
    # ------------------------------------------------------------------------------------------
    def _rate_point(self, now: float) -> tuple[float, ...]:
        lim = self.limiter
        return (now, self.counters["transitions_inserted"], self.counters["samples_served"],
                lim.insert_wait_s, lim.sample_wait_s)

    def stats(self) -> dict[str, float]:
        """Metrics under `replay/`: sizes, counters, rejections per code, rates and limiter wait
        fractions over the last ~10 s, uptime. The key set is fixed (CSV columns)."""
        now = time.monotonic()
        self.limiter.note_waiting(bool(self._held), bool(self._pending))
        cur = self._rate_point(now)
        old = self._rates[0] if self._rates else cur
        dt = cur[0] - old[0]
        if dt < 0.5:  # too short a window: fall back to the whole uptime
            old, dt = (self._t0, 0, 0, 0.0, 0.0), max(now - self._t0, 1e-9)
        c = self.counters
        out: dict[str, float] = {
            "replay/transitions": self.buffer.num_transitions,
            "replay/rows": self.buffer.size,
            "replay/capacity": self.buffer.capacity,
            "replay/segments_received": c["segments_received"],
            "replay/segments_stored": c["segments_stored"],
            "replay/segments_duplicate": c["segments_duplicate"],
            "replay/segments_duplicate_waiting": c["segments_duplicate_waiting"],
            "replay/segments_waiting": len(self._held),
            "replay/segments_dropped_busy": c["segments_dropped_busy"],
            "replay/transitions_inserted": c["transitions_inserted"],
            "replay/sample_requests": c["sample_requests"],
            "replay/sample_requests_waiting": len(self._pending),
            "replay/batches_served": c["batches_served"],
            "replay/samples_served": c["samples_served"],
            "replay/priorities_updated": c["priorities_updated"],
            "replay/priorities_stale": c["priorities_stale"],
            "replay/reanalyse_batches_served": c["reanalyse_batches_served"],
            "replay/targets_updated": c["targets_updated"],
            "replay/targets_stale": c["targets_stale"],
            "replay/limiter_overrides": c["limiter_overrides"],
            "replay/send_failed": c["send_failed"],
            "replay/internal_errors": c["internal_errors"],
            "replay/inserts_per_s": (cur[1] - old[1]) / dt,
            "replay/samples_per_s": (cur[2] - old[2]) / dt,
            "replay/insert_wait_frac": min(1.0, (cur[3] - old[3]) / dt),
            "replay/sample_wait_frac": min(1.0, (cur[4] - old[4]) / dt),
            "replay/limiter_inserts": self.limiter.inserts,
            "replay/limiter_samples": self.limiter.samples,
            "replay/peers": len(self._peers),
            "replay/log_files": len(self.log.file_numbers()),
            "replay/log_bytes": self.log.disk_bytes(),
            "replay/log_files_deleted": c["log_files_deleted"],
            "replay/auth_denied": auth_denials(self._ctx),
            "replay/restored_segments": self.restore_report.segments,
            "replay/restored_transitions": self.restore_report.transitions,
            "replay/restored_torn": self.restore_report.torn,
            "replay/uptime_s": now - self._t0,
        }
        counts = self.rejects.snapshot("replay/")
        for code in sorted(wire.CODES):
            out[f"replay/rejected/{code}"] = counts.get(f"replay/rejected/{code}", 0)
        out["replay/rejected/total"] = counts["replay/rejected/total"]
        return out

    def _write_stats_row(self) -> None:
        row = self.stats()
        path = self.run_dir / "replay_stats.csv"
        if self._csv_columns is None:
            self._csv_columns = ["wall_time", *row]
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._csv_columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({"wall_time": f"{time.time():.3f}",
                        **{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}})

    # ------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Flush and close the log, write a last stats row, close the socket."""
        if self._closed:
            return
        self._closed = True
        self.log.close()
        try:
            self._write_stats_row()
        except OSError as e:
            _log.warning("could not write replay stats: %s", e)
        self.sock.close(LINGER_MS)
