"""ZeroMQ socket options, one table for every LucidZero socket (docs/DESIGN.md Sec. 2).

Each link gets explicit high-water marks (a slow peer makes senders wait or drop, never grow
memory without bound), a finite linger (a closing process does not hang on unsent messages),
ZMTP heartbeats (a dead peer is noticed even when nothing is sent) and bounded reconnect
backoff. The two links differ where their traffic does:

- `replay`: actors' segments and learners' batches, up to tens of MB per message; a 10 s
  heartbeat timeout, so a replay busy restoring or writing a large batch is not dropped.
- `weights`: the learner's weights versions (fetch ROUTER and announce PUB); small messages
  and a 6 s timeout, so an actor on a dead learner falls back to its shared-memory slot soon.
"""

from __future__ import annotations

from dataclasses import dataclass

import zmq


@dataclass(frozen=True)
class SocketOptions:
    hwm: int
    linger_ms: int
    heartbeat_ivl_ms: int
    heartbeat_timeout_ms: int
    reconnect_ivl_ms: int
    reconnect_ivl_max_ms: int


OPTIONS: dict[str, SocketOptions] = {
    "replay": SocketOptions(hwm=256, linger_ms=1000, heartbeat_ivl_ms=2000,
                            heartbeat_timeout_ms=10_000, reconnect_ivl_ms=100,
                            reconnect_ivl_max_ms=5000),
    "weights": SocketOptions(hwm=100, linger_ms=500, heartbeat_ivl_ms=2000,
                             heartbeat_timeout_ms=6000, reconnect_ivl_ms=100,
                             reconnect_ivl_max_ms=2000),
}


def configure(sock: zmq.Socket, link: str, *, max_msg: int | None = None,
              hwm: int | None = None) -> SocketOptions:
    """Apply the `link`'s row of OPTIONS to sock (and MAXMSGSIZE when given; `hwm` for a
    socket whose queue must stay shorter than the link's, e.g. a PUB of announcements where
    only the newest matters); returns the row."""
    o = OPTIONS[link]
    if max_msg is not None:
        sock.setsockopt(zmq.MAXMSGSIZE, max_msg)
    sock.setsockopt(zmq.SNDHWM, o.hwm if hwm is None else hwm)
    sock.setsockopt(zmq.RCVHWM, o.hwm if hwm is None else hwm)
    sock.setsockopt(zmq.LINGER, o.linger_ms)
    sock.setsockopt(zmq.HEARTBEAT_IVL, o.heartbeat_ivl_ms)
    sock.setsockopt(zmq.HEARTBEAT_TIMEOUT, o.heartbeat_timeout_ms)
    sock.setsockopt(zmq.HEARTBEAT_TTL, o.heartbeat_timeout_ms)
    sock.setsockopt(zmq.RECONNECT_IVL, o.reconnect_ivl_ms)
    sock.setsockopt(zmq.RECONNECT_IVL_MAX, o.reconnect_ivl_max_ms)
    return o
