"""The replay's client: `ReplayClient`, the DEALER side of the conversation that
replay/server.py describes, and `connect_replay`, which waits for a replay that is not up yet.

The one module of replay/ that actors, learners and reanalysers import; it imports only shared/.
"""

from __future__ import annotations

import collections
import math
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import fields
from typing import Any

import numpy as np
import zmq

from shared import sockets, wire
from shared.logs import say
from shared.process import StopFlag
from shared.security import NO_SECURITY, HandshakeWatch, SecurityConfig
from shared.types import Batch, Segment
from shared.wire import Kind, WireError

CLIENT_KINDS = frozenset({Kind.HELLO_OK, Kind.ACK, Kind.BATCH, Kind.STATS, Kind.HEARTBEAT,
                          Kind.ERROR})
BATCH_FIELDS = tuple(f.name for f in fields(Batch))





class ReplayError(RuntimeError):
    """The replay server refused the handshake (config mismatch, bad role) or did not answer.
    `code` is the server's ERROR code ("timeout" when it did not answer)."""

    def __init__(self, code: str, text: str) -> None:
        super().__init__(text)
        self.code = code


_CLIENT_LIMITS = wire.Limits(max_frames=64, max_frame_bytes=1 << 31, max_total_bytes=1 << 33)


class ReplayClient:
    """A DEALER speaking the replay conversation; socket-level, no retry windows (the actor keeps
    its unacked window on top of `send_segment` / `recv_acks`).

    The constructor says HELLO and waits for HELLO_OK (ReplayError otherwise). The client keeps
    one routing id across reconnects, and answers an ERROR unknown_peer (the server restarted)
    by saying HELLO again, so the next resend goes through (the segment itself is not resent
    here: the actor's window resends on timeout). Segments refused for good (bad shape, NaN,
    ...) are listed in `refused` as (seq, code, text); other ERRORs (unknown_peer included) go
    to `errors` as (code, text). Not thread-safe.
    """

    def __init__(self, addr: str, role: str, config_hash: str, run_id: str = "", *,
                 hello_timeout_ms: int = 10_000, send_timeout_ms: int = 10_000,
                 context: zmq.Context | None = None,
                 security: SecurityConfig | None = None) -> None:
        self.addr, self.role, self.config_hash = addr, role, config_hash
        # the env's action count where it differs from the policy width (a sampled grid): the
        # segments sent are checked against it (the actor sets it)
        self.num_actions: int | None = None
        self.run_id = run_id or secrets.token_hex(8)
        self._ctx = context or zmq.Context.instance()
        s = self.sock = self._ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.ROUTING_ID, f"{role}-{self.run_id}-{secrets.token_hex(4)}".encode()[:200])
        sockets.configure(s, "replay")  # HWMs, linger, heartbeats, reconnect backoff
        s.setsockopt(zmq.SNDTIMEO, send_timeout_ms)
        security = security or NO_SECURITY
        try:
            security.configure_client(s)
        except BaseException:
            s.close(0)
            raise
        # Watched only during HELLO: a ZAP denial of our key is told apart from a slow server.
        handshake = HandshakeWatch(s, f"the replay at {addr}", security)
        s.connect(addr)
        self.refused: collections.deque[tuple[int, str, str]] = collections.deque(maxlen=1000)
        self.errors: collections.deque[tuple[str, str]] = collections.deque(maxlen=100)
        self.server_info: dict[str, Any] = {}
        self.last_batch_meta: dict[str, Any] = {}
        self._acks: list[tuple[int, bool]] = []
        self._batches: collections.deque[Batch] = collections.deque()
        self._stats: dict[str, float] | None = None
        self._hello_ok = False
        self._sample_seq = 0
        denied: list[str] = []

        def hello_or_denied() -> bool:
            fatal = handshake.poll()
            if fatal:
                denied.append(fatal)
            return self._hello_ok or bool(denied)

        try:
            self._send(wire.hello_frames(role, self.run_id, config_hash))
            ok = self._wait(hello_or_denied, hello_timeout_ms, step_ms=100)
            hint = "" if ok else handshake.timeout_hint()
        except BaseException:
            handshake.close()
            self.close()
            raise
        handshake.close()
        if denied:
            self.close()
            raise ReplayError("auth_denied", denied[0])
        if not ok:
            self.close()
            raise ReplayError("timeout", f"no HELLO_OK from the replay at {addr} within "
                                         f"{hello_timeout_ms} ms{hint}")

    # ------------------------------------------------------------------------------------------
    def _send(self, frames: Sequence[Any]) -> None:
        try:
            self.sock.send_multipart(frames, copy=False)
        except zmq.Again:
            raise TimeoutError(f"the replay at {self.addr} takes no more messages "
                               f"(send queue full)") from None

    def _dispatch(self, frames: list[Any]) -> None:
        try:
            msg = wire.decode(frames, _CLIENT_LIMITS, CLIENT_KINDS)
        except WireError as e:
            self.errors.append((e.code, f"refused a reply from the replay: {e}"))
            return
        if msg.kind is Kind.HELLO_OK:
            self._hello_ok = True
            self.server_info = dict(msg.meta)
        elif msg.kind is Kind.ACK:
            acked, dup = wire.ack_from_message(msg)
            self._acks.extend((s, dup) for s in acked)
        elif msg.kind is Kind.BATCH:
            arrays, meta = wire.batch_from_message(msg)
            if set(arrays) != set(BATCH_FIELDS):
                self.errors.append(("bad_payload", f"BATCH arrays {sorted(arrays)}"))
                return
            self._batches.append(Batch(**{k: np.array(v) for k, v in arrays.items()}))
            self.last_batch_meta = meta
        elif msg.kind is Kind.STATS:
            self._stats = dict(msg.meta)
        elif msg.kind is Kind.ERROR:
            code, text = msg.meta["code"], msg.meta["text"]
            if code == "config_mismatch" or (code == "bad_meta" and not self._hello_ok):
                raise ReplayError(code, text)
            if code == "unknown_peer":  # the server restarted: introduce ourselves again
                self._hello_ok = False
                self._send(wire.hello_frames(self.role, self.run_id, self.config_hash))
                self.errors.append((code, text))
            elif self.role == "actor" and code != "unexpected_kind":
                self.refused.append((msg.seq, code, text))  # a SEGMENT of this seq refused
            else:
                self.errors.append((code, text))

    def _pump(self, timeout_ms: int) -> int:
        """Receive and dispatch what arrives within timeout_ms (then whatever is queued)."""
        n = 0
        if self.sock.poll(max(0, timeout_ms), zmq.POLLIN):
            while True:
                try:
                    frames = self.sock.recv_multipart(zmq.NOBLOCK, copy=False)
                except zmq.Again:
                    break
                self._dispatch(frames)
                n += 1
        return n

    def _wait(self, done: Callable[[], bool], timeout_ms: int,
              step_ms: int | None = None) -> bool:
        """Pump until done() or timeout_ms; `step_ms` bounds each wait (done() then also
        watches something other than this socket)."""
        deadline = time.monotonic() + timeout_ms / 1000
        while not done():
            left = deadline - time.monotonic()
            wait_ms = max(0, math.ceil(left * 1000))  # at least one look, even at timeout 0
            self._pump(wait_ms if step_ms is None else min(wait_ms, step_ms))
            if left <= 0:
                return done()
        return True

    # ------------------------------------------------------------------------------------------
    def send_segment(self, seg: Segment) -> None:
        """Queue one segment for the replay (TimeoutError if the send queue stays full)."""
        self._send(wire.segment_to_frames(seg, self.config_hash, self.num_actions))

    def recv_acks(self, timeout_ms: int = 0) -> list[tuple[int, bool]]:
        """(seq, duplicate) for every ACK that arrived, waiting up to timeout_ms for the first."""
        if not self._acks:
            self._wait(lambda: bool(self._acks), timeout_ms)
        else:
            self._pump(0)
        out, self._acks = self._acks, []
        return out

    def sample(self, batch_size: int, timeout_ms: int = 10_000) -> Batch | None:
        """One batch, or None if none came within timeout_ms (the request stays with the
        server, which answers it once the limiter allows; a later call takes that answer)."""
        self._pump(0)
        if not self._batches:
            self._sample_seq += 1
            self._send(wire.sample_frames(batch_size, seq=self._sample_seq,
                                          config_hash=self.config_hash))
            self._wait(lambda: bool(self._batches), timeout_ms)
        return self._batches.popleft() if self._batches else None

    def update_priorities(self, indices: np.ndarray, priorities: np.ndarray,
                          sampled_at: int | None = None) -> None:
        """Send new priorities for a batch's `indices`. `sampled_at`: the batch's
        `rows_written` meta (default: the last batch's), so overwritten rows are skipped."""
        if sampled_at is None:
            sampled_at = int(self.last_batch_meta.get("rows_written", 0))
        self._send(wire.priorities_to_frames(indices, priorities, seq=max(0, sampled_at),
                                             config_hash=self.config_hash))

    def send_targets(self, indices: np.ndarray, root_values: np.ndarray, policies: np.ndarray,
                     sampled_at: int) -> None:
        """Reanalysed targets for rows of a batch drawn at `rows_written` = sampled_at."""
        self._send(wire.targets_to_frames(indices, root_values, policies, seq=max(0, sampled_at),
                                          config_hash=self.config_hash))

    def stats(self, timeout_ms: int = 5000) -> dict[str, float]:
        """The server's STATS; TimeoutError if none came within timeout_ms."""
        self._stats = None
        self._send(wire.encode(Kind.STATS_REQUEST, run_id=self.run_id,
                               config_hash=self.config_hash))
        if not self._wait(lambda: self._stats is not None, timeout_ms):
            raise TimeoutError(f"no STATS from the replay at {self.addr} in {timeout_ms} ms")
        return dict(self._stats or {})

    def close(self) -> None:
        self.sock.close()


def connect_replay(addr: str, role: str, config_hash: str, run_id: str, stop: StopFlag,
                   log: Callable[[str], None] = say, hello_timeout_ms: int = 5000,
                   security: SecurityConfig | None = None):
    """A `ReplayClient` once the replay answers HELLO; retries while it is not up yet. None if
    stopped first; ReplayError if it refuses us (config mismatch, our CURVE key denied)."""
    tries = 0
    while not stop.set:
        try:
            return ReplayClient(addr, role, config_hash, run_id,
                                hello_timeout_ms=hello_timeout_ms, security=security)
        except ReplayError as e:
            if e.code != "timeout":
                raise
            tries += 1
            if tries == 1 or tries % 12 == 0:
                log(f"waiting for the replay at {addr} ({e})")
    return None
