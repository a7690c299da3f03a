"""The wire protocol between LucidZero processes: versioned multipart messages (docs/DESIGN.md Sec. 3).

A message is a list of frames. Frame 0 is a msgpack map, the header:

    {"v": PROTOCOL_VERSION, "k": Kind, "run": run id, "seq": int, "cfg": config hash,
     "wv": weights version, "meta": {small map of scalars, strings, lists of those},
     "arrays": [[name, dtype_str, shape], ...]}

and frames 1..n are the raw C-contiguous little-endian bytes of one numpy array each, in the
order of "arrays" (pyzmq's send_array pattern: zero copy both ways).

Everything a peer sends is refused unless it passes, before any buffer is used: frame count and
size limits, a msgpack header with exactly the known keys and types (no ext types, bounded
lengths), the protocol version, a kind from the closed set (and, where the caller says, one it
expects), the per-kind meta keys, a dtype from a whitelist (never object), a shape whose byte size
equals the frame's length, and finite floats (NaN only in arrays the caller exempts). A refusal is
a `WireError` with a machine-readable `code` from `CODES`; servers count them with `RejectCounter`.

Never pickle, never msgpack-numpy (it unpickles object arrays). This package does not import
zmq: it works on lists of bytes-like frames (bytes, memoryview, zmq.Frame, anything with the
buffer protocol), so it is testable without sockets.

Three modules, every public name re-exported here (`from shared import wire; wire.encode`):
`codec` (the header, array specs, `Limits`, `WireError` and `CODES`, `encode` / `decode`,
`RejectCounter`), `messages` (each kind's builder and parser, `validate_segment`) and `fast`
(`SegmentDecoder`, the compiled SEGMENT decoder).
"""

from __future__ import annotations

from shared.wire.codec import (
    ALLOWED_DTYPES,
    CODES,
    DEFAULT_LIMITS,
    META_SCHEMA,
    PROTOCOL_VERSION,
    SEGMENT_ALLOW_NAN,
    Kind,
    Limits,
    Message,
    RejectCounter,
    WireError,
    check_config_hash,
    decode,
    encode,
)
from shared.wire.fast import (
    FastSegment,
    ParsedSegment,
    SegmentDecoder,
)
from shared.wire.messages import (
    ack_frames,
    ack_from_message,
    batch_from_message,
    batch_to_frames,
    decode_segment,
    error_frames,
    error_frames_for,
    hello_frames,
    priorities_from_message,
    priorities_to_frames,
    sample_frames,
    segment_from_message,
    segment_to_frames,
    stats_frames,
    targets_from_message,
    targets_to_frames,
    upgrade_v1_segment,
    validate_segment,
    weights_announce_frames,
    weights_from_message,
    weights_request_frames,
    weights_to_frames,
)

__all__ = [
    "ALLOWED_DTYPES",
    "CODES",
    "DEFAULT_LIMITS",
    "FastSegment",
    "Kind",
    "Limits",
    "META_SCHEMA",
    "Message",
    "PROTOCOL_VERSION",
    "ParsedSegment",
    "RejectCounter",
    "SEGMENT_ALLOW_NAN",
    "SegmentDecoder",
    "WireError",
    "ack_frames",
    "ack_from_message",
    "batch_from_message",
    "batch_to_frames",
    "check_config_hash",
    "decode",
    "decode_segment",
    "encode",
    "error_frames",
    "error_frames_for",
    "hello_frames",
    "priorities_from_message",
    "priorities_to_frames",
    "sample_frames",
    "segment_from_message",
    "segment_to_frames",
    "stats_frames",
    "targets_from_message",
    "targets_to_frames",
    "upgrade_v1_segment",
    "validate_segment",
    "weights_announce_frames",
    "weights_from_message",
    "weights_request_frames",
    "weights_to_frames",
]
