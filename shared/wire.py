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

Never pickle, never msgpack-numpy (it unpickles object arrays). This module does not import zmq:
it works on lists of bytes-like frames (bytes, memoryview, zmq.Frame, anything with the buffer
protocol), so it is testable without sockets.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import msgpack
import numpy as np

from shared.types import Segment

PROTOCOL_VERSION = 1

_log = logging.getLogger(__name__)


class Kind(enum.IntEnum):
    """The closed set of message kinds. The meta keys each kind must carry are in `META_SCHEMA`."""

    HELLO = 1  # client -> server, first message: meta role; header run id and config hash
    HELLO_OK = 2  # server -> client: handshake accepted
    SEGMENT = 3  # actor -> replay: one `Segment`
    ACK = 4  # replay -> actor: meta acked (list of seqs), duplicates (some were repeats)
    SAMPLE = 5  # learner -> replay: meta batch_size
    BATCH = 6  # replay -> learner: named arrays
    PRIORITIES = 7  # learner -> replay: arrays indices (int64 [B]), priorities (float32 [B])
    WEIGHTS_ANNOUNCE = 8  # learner PUB: header weights version only
    WEIGHTS_REQUEST = 9  # actor -> learner: meta have_version
    WEIGHTS = 10  # learner -> actor: header weights version, named tensors
    STATS_REQUEST = 11  # any -> server
    STATS = 12  # server -> any: meta is a map of metric name -> number
    HEARTBEAT = 13  # either way
    ERROR = 14  # server -> client: meta code, text
    TARGETS = 15  # reanalyser -> replay: arrays indices, root_values, policies (fresh targets)


CODES = frozenset({
    "bad_frame",  # a frame is not a contiguous bytes-like buffer
    "bad_header",  # frame 0 is not a msgpack map with exactly the known keys and types
    "bad_version",  # another protocol version
    "bad_kind",  # a kind outside the closed set
    "unexpected_kind",  # a known kind the receiver does not take here
    "bad_meta",  # meta values of a forbidden type, or a kind's meta keys missing or mistyped
    "bad_dtype",  # array dtype outside the whitelist
    "bad_shape",  # malformed shape, too many dims, or shape x itemsize != frame length
    "bad_value",  # bool array bytes other than 0 and 1
    "frame_count",  # number of array frames != number of array specs
    "too_large",  # more frames, or a bigger frame or message, than `Limits` allows
    "not_finite",  # NaN or inf in a float array not exempted
    "config_mismatch",  # the peer runs another config
    "bad_segment",  # a SEGMENT whose arrays break the `Segment` invariants
    "bad_payload",  # a WEIGHTS / PRIORITIES / ACK payload that breaks its invariants
    "unknown_peer",  # a message from a peer that has not said HELLO (or was forgotten)
    "not_ready",  # a request the server cannot answer yet (a reanalyser's SAMPLE before the
    # replay holds its minimum size); ask again later
})


class WireError(ValueError):
    """A message refused by the protocol. `code` is one of `CODES`; the message says why."""

    def __init__(self, code: str, message: str):
        if code not in CODES:
            raise ValueError(f"unknown wire error code {code!r}")
        super().__init__(message)
        self.code = code

    def __reduce__(self):  # so copy.copy / deepcopy rebuild it with its code
        return (type(self), (self.code, str(self)))


@dataclass(frozen=True)
class Limits:
    """Size limits checked before a message is used. Byte and frame-count limits refuse with
    code "too_large"; `max_ndim` refuses with "bad_shape"."""

    max_frames: int = 1024
    """Frames per message, header included (a state_dict sends one frame per tensor)."""
    max_header_bytes: int = 256 * 1024
    """Size of frame 0, the msgpack header."""
    max_frame_bytes: int = 64 * 1024 * 1024
    """Size of any single array frame."""
    max_total_bytes: int = 256 * 1024 * 1024
    """Size of all frames together."""
    max_ndim: int = 8
    """Dimensions of any array."""


DEFAULT_LIMITS = Limits()

# dtype string on the wire -> numpy dtype. Only these; encode writes exactly these strings
# (explicit little-endian, "|" for single bytes), so any other spelling is refused.
_DTYPES: dict[str, np.dtype] = {
    np.dtype(t).newbyteorder("<").str: np.dtype(t).newbyteorder("<")
    for t in ("uint8", "int8", "int16", "int32", "int64", "uint16", "uint32",
              "float16", "float32", "float64", "bool")
}
ALLOWED_DTYPES = frozenset(_DTYPES)

_HEADER_KEYS = frozenset({"v", "k", "run", "seq", "cfg", "wv", "meta", "arrays"})
_INT64_MAX = 2**63 - 1
_MAX_NAME_LEN = 256  # array names and meta keys (torch state_dict keys are long-ish)
_MAX_ID_LEN = 128  # run ids and config hashes
_ERROR_TEXT_LEN = 2000

# Meta keys each kind must carry, with their types (extra keys are allowed).
_LIST_OF_INT = "list[int]"
META_SCHEMA: dict[Kind, dict[str, Any]] = {
    Kind.HELLO: {"role": str},
    Kind.HELLO_OK: {},
    Kind.SEGMENT: {"episode_id": int, "start_step": int, "ends_episode": bool, "terminated": bool},
    Kind.ACK: {"acked": _LIST_OF_INT, "duplicates": bool},
    Kind.SAMPLE: {"batch_size": int},
    Kind.BATCH: {},
    Kind.PRIORITIES: {},
    Kind.WEIGHTS_ANNOUNCE: {},
    Kind.WEIGHTS_REQUEST: {"have_version": int},
    Kind.WEIGHTS: {},
    Kind.STATS_REQUEST: {},
    Kind.STATS: {},
    Kind.HEARTBEAT: {},
    Kind.ERROR: {"code": str, "text": str},
    Kind.TARGETS: {},
}

SEGMENT_ALLOW_NAN = frozenset({"root_values"})
"""Pass as `decode(..., allow_nan=SEGMENT_ALLOW_NAN)` for segments: NaN marks rows without search."""


@dataclass(frozen=True)
class Message:
    """One decoded, validated message. `arrays` are read-only views of the frames (zero copy):
    copy them (`np.array(a)`) before keeping them past the frames' lifetime or writing to them."""

    kind: Kind
    run_id: str = ""
    seq: int = 0
    config_hash: str = ""
    weights_version: int = -1
    meta: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------
# Header checks (shared by encode and decode, so a sender cannot build what a receiver refuses)
# ----------------------------------------------------------------------------------------------


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_scalar(key: str, value: Any) -> None:
    if value is None or isinstance(value, (bool, str)):
        return
    if _is_int(value):
        if not -(2**63) <= value <= _INT64_MAX:
            raise WireError("bad_meta", f"meta {key!r}: integer {value} outside int64")
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise WireError("bad_meta", f"meta {key!r}: {value} is not finite")
        return
    raise WireError("bad_meta", f"meta {key!r}: values must be None, bool, int, float, str "
                                f"or a list of those, not {type(value).__name__}")


def _check_meta(kind: Kind, meta: Any) -> None:
    if not isinstance(meta, dict):
        raise WireError("bad_meta", f"meta must be a map, got {type(meta).__name__}")
    for key, value in meta.items():
        if not isinstance(key, str) or not 0 < len(key) <= _MAX_NAME_LEN:
            raise WireError("bad_meta", f"meta keys must be non-empty strings, got {key!r:.80}")
        if isinstance(value, (list, tuple)):
            for item in value:
                _check_scalar(key, item)
        else:
            _check_scalar(key, value)
    for key, typ in META_SCHEMA[kind].items():
        if key not in meta:
            raise WireError("bad_meta", f"{kind.name} needs meta {key!r}")
        value = meta[key]
        if typ == _LIST_OF_INT:
            ok = isinstance(value, (list, tuple)) and all(_is_int(v) for v in value)
        elif typ is int:
            ok = _is_int(value)
        else:
            ok = isinstance(value, typ)
        name = typ if isinstance(typ, str) else typ.__name__
        if not ok:
            raise WireError("bad_meta", f"{kind.name} meta {key!r} must be {name}, got {value!r:.80}")
    if kind is Kind.STATS:
        for key, value in meta.items():
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise WireError("bad_meta", f"STATS meta {key!r} must be a number, got {value!r:.80}")


def _check_id(name: str, value: Any) -> None:
    if not isinstance(value, str) or len(value) > _MAX_ID_LEN:
        raise WireError("bad_header", f"header {name!r} must be a string of at most "
                                      f"{_MAX_ID_LEN} characters, got {value!r:.80}")


def _check_header(header: Any, limits: Limits, expect: Iterable[Kind] | None
                  ) -> tuple[Kind, list[tuple[str, np.dtype, tuple[int, ...]]]]:
    """Validate a decoded header map; return its kind and its array specs."""
    if not isinstance(header, dict):
        raise WireError("bad_header", f"header must be a msgpack map, got {type(header).__name__}")
    version = header.get("v")
    if not _is_int(version):
        raise WireError("bad_header", f"header has no integer protocol version 'v' (got {version!r:.40})")
    if version != PROTOCOL_VERSION:
        raise WireError("bad_version", f"protocol version mismatch: this process speaks version "
                                       f"{PROTOCOL_VERSION}, the peer sent version {version}")
    keys = set(header)
    if keys != _HEADER_KEYS:
        missing, extra = sorted(_HEADER_KEYS - keys), sorted(map(repr, keys - _HEADER_KEYS))
        raise WireError("bad_header", f"header keys wrong: missing {missing}, unknown {extra[:8]}")
    raw_kind = header["k"]
    if not _is_int(raw_kind) or raw_kind not in Kind._value2member_map_:
        raise WireError("bad_kind", f"unknown message kind {raw_kind!r:.40}; known kinds: "
                                    f"{', '.join(f'{k.name}={k.value}' for k in Kind)}")
    kind = Kind(raw_kind)
    if expect is not None and kind not in expect:
        names = ", ".join(sorted(k.name for k in expect))
        raise WireError("unexpected_kind", f"{kind.name} is not accepted here (expected {names})")
    _check_id("run", header["run"])
    _check_id("cfg", header["cfg"])
    seq, wv = header["seq"], header["wv"]
    if not _is_int(seq) or not 0 <= seq <= _INT64_MAX:
        raise WireError("bad_header", f"header 'seq' must be a non-negative int64, got {seq!r:.40}")
    if not _is_int(wv) or not -1 <= wv <= _INT64_MAX:
        raise WireError("bad_header", f"header 'wv' must be an int64 >= -1, got {wv!r:.40}")
    _check_meta(kind, header["meta"])
    return kind, _check_specs(header["arrays"], limits)


def _check_specs(specs_raw: Any, limits: Limits) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
    """Validate a header's "arrays" list; return (name, dtype, shape) per array."""
    if not isinstance(specs_raw, (list, tuple)):
        raise WireError("bad_header", "header 'arrays' must be a list of [name, dtype, shape]")
    if len(specs_raw) + 1 > limits.max_frames:
        raise WireError("too_large", f"{len(specs_raw)} arrays exceed the limit of "
                                     f"{limits.max_frames - 1}")
    specs: list[tuple[str, np.dtype, tuple[int, ...]]] = []
    seen: set[str] = set()
    for spec in specs_raw:
        if not isinstance(spec, (list, tuple)) or len(spec) != 3:
            raise WireError("bad_header", f"array spec must be [name, dtype, shape], got {spec!r:.80}")
        name, dtype_str, shape = spec
        if not isinstance(name, str) or not 0 < len(name) <= _MAX_NAME_LEN:
            raise WireError("bad_header", f"array name must be a non-empty string, got {name!r:.80}")
        if name in seen:
            raise WireError("bad_header", f"duplicate array name {name!r}")
        seen.add(name)
        if not isinstance(dtype_str, str) or dtype_str not in _DTYPES:
            raise WireError("bad_dtype", f"array {name!r}: dtype {dtype_str!r:.40} is not one of "
                                         f"{', '.join(sorted(_DTYPES))}")
        if not isinstance(shape, (list, tuple)):
            raise WireError("bad_shape", f"array {name!r}: shape must be a list, got {shape!r:.80}")
        if len(shape) > limits.max_ndim:
            raise WireError("bad_shape", f"array {name!r}: {len(shape)} dims exceed the limit of "
                                         f"{limits.max_ndim}")
        if not all(_is_int(d) and 0 <= d <= _INT64_MAX for d in shape):
            raise WireError("bad_shape", f"array {name!r}: shape entries must be non-negative "
                                         f"ints, got {shape!r:.80}")
        specs.append((name, _DTYPES[dtype_str], tuple(shape)))
    return specs


# ----------------------------------------------------------------------------------------------
# Encode / decode
# ----------------------------------------------------------------------------------------------


def _to_wire_array(name: str, array: Any) -> np.ndarray:
    arr = np.asarray(array)
    if arr.dtype.str.startswith(">"):  # the wire is little-endian
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    if arr.dtype.str not in _DTYPES:
        raise WireError("bad_dtype", f"array {name!r}: dtype {arr.dtype} cannot go on the wire; "
                                     f"allowed: {', '.join(sorted(_DTYPES))}")
    # Not np.ascontiguousarray: it turns a 0-d array (a torch scalar buffer) into shape [1].
    return arr if arr.flags.c_contiguous else np.array(arr, order="C")


def encode(kind: Kind, *, run_id: str = "", seq: int = 0, config_hash: str = "",
           weights_version: int = -1, meta: Mapping[str, Any] | None = None,
           arrays: Mapping[str, np.ndarray] | None = None) -> list[bytes | memoryview]:
    """Build the frames of one message: a msgpack header, then one raw frame per array.

    Array frames are memoryviews of (contiguous copies only where needed of) the given arrays, so
    they must not be written to until the frames are sent. Raises WireError for anything `decode`
    would refuse in the header (dtype, meta types, a kind's meta keys); array values (NaN) are
    not scanned here.
    """
    kind = Kind(kind)
    meta_d = dict(meta or {})
    specs: list[list[Any]] = []
    frames: list[bytes | memoryview] = [b""]
    for name, value in (arrays or {}).items():
        arr = _to_wire_array(name, value)
        specs.append([name, arr.dtype.str, list(arr.shape)])
        frames.append(memoryview(arr.reshape(-1).view(np.uint8)))
    header = {"v": PROTOCOL_VERSION, "k": int(kind), "run": run_id, "seq": seq,
              "cfg": config_hash, "wv": weights_version, "meta": meta_d, "arrays": specs}
    _check_header(header, Limits(max_frames=2**31, max_ndim=64), None)
    frames[0] = msgpack.packb(header, use_bin_type=True)
    return frames


def _as_bytes_view(frame: Any, index: int) -> memoryview:
    try:
        view = memoryview(frame)
    except TypeError:
        buf = getattr(frame, "buffer", None)  # zmq.Frame-like objects without the protocol
        if buf is None:
            raise WireError("bad_frame", f"frame {index} is not bytes-like "
                                         f"({type(frame).__name__})") from None
        view = memoryview(buf)
    if view.format == "B" and view.ndim == 1:
        return view
    try:
        return view.cast("B")
    except (TypeError, ValueError):
        raise WireError("bad_frame", f"frame {index} is not a contiguous buffer") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError("bad_header", f"msgpack ext type {code} is not allowed in a header")


def decode(frames: Sequence[Any], limits: Limits = DEFAULT_LIMITS,
           expect: Iterable[Kind] | None = None, *,
           allow_nan: Iterable[str] = frozenset(),
           config_hash: str | None = None) -> Message:
    """Validate and decode one multipart message; raise WireError (never anything else) if refused.

    `expect`: the kinds this receiver takes (others: "unexpected_kind"). `allow_nan`: names of
    float arrays that may hold NaN (inf is still refused). `config_hash`: if given, a header with
    another config hash is refused with "config_mismatch" naming both. All checks run before any
    array is built; arrays are read-only zero-copy views of the frames.
    """
    if not isinstance(frames, (list, tuple)):
        raise WireError("bad_frame", f"a message is a list of frames, got {type(frames).__name__}")
    if not frames:
        raise WireError("frame_count", "empty message: no header frame")
    if len(frames) > limits.max_frames:
        raise WireError("too_large", f"{len(frames)} frames exceed the limit of {limits.max_frames}")
    views = [_as_bytes_view(f, i) for i, f in enumerate(frames)]
    if views[0].nbytes > limits.max_header_bytes:
        raise WireError("too_large", f"header of {views[0].nbytes} bytes exceeds the limit of "
                                     f"{limits.max_header_bytes}")
    total = 0
    for i, v in enumerate(views):
        if i and v.nbytes > limits.max_frame_bytes:
            raise WireError("too_large", f"frame {i} of {v.nbytes} bytes exceeds the limit of "
                                         f"{limits.max_frame_bytes}")
        total += v.nbytes
    if total > limits.max_total_bytes:
        raise WireError("too_large", f"message of {total} bytes exceeds the limit of "
                                     f"{limits.max_total_bytes}")

    n = limits.max_header_bytes
    try:
        header = msgpack.unpackb(
            views[0], raw=False, strict_map_key=True, use_list=True, ext_hook=_refuse_ext,
            max_str_len=n, max_bin_len=0, max_array_len=n, max_map_len=n // 2, max_ext_len=0)
    except WireError:
        raise
    except Exception as e:  # msgpack raises ValueError, FormatError, StackError, UnicodeError...
        raise WireError("bad_header", f"header is not a valid msgpack map: "
                                      f"{type(e).__name__}: {str(e):.200}") from None
    kind, specs = _check_header(header, limits, None if expect is None else set(expect))
    if config_hash is not None:
        check_config_hash(config_hash, header["cfg"])

    if len(specs) != len(views) - 1:
        raise WireError("frame_count", f"header lists {len(specs)} arrays but {len(views) - 1} "
                                       f"array frames came")
    nan_ok = frozenset(allow_nan)
    arrays: dict[str, np.ndarray] = {}
    for (name, dtype, shape), view in zip(specs, views[1:], strict=True):
        count = math.prod(shape)
        if count * dtype.itemsize != view.nbytes:
            raise WireError("bad_shape", f"array {name!r}: shape {list(shape)} x {dtype.itemsize} "
                                         f"bytes != frame length {view.nbytes}")
        try:
            if count:
                arr = np.frombuffer(view, dtype=dtype, count=count).reshape(shape)
            else:
                arr = np.empty(shape, dtype=dtype)
        except (ValueError, OverflowError, MemoryError) as e:
            raise WireError("bad_shape", f"array {name!r}: shape {list(shape)}: {e}") from None
        arr.flags.writeable = False
        if dtype.kind == "f":
            if name in nan_ok:
                if np.isinf(arr).any():
                    raise WireError("not_finite", f"array {name!r} holds inf")
            elif not np.isfinite(arr).all():
                raise WireError("not_finite", f"array {name!r} holds NaN or inf")
        elif dtype.kind == "b" and count and arr.view(np.uint8).max() > 1:
            raise WireError("bad_value", f"bool array {name!r} holds bytes other than 0 and 1")
        arrays[name] = arr
    return Message(kind=kind, run_id=header["run"], seq=header["seq"], config_hash=header["cfg"],
                   weights_version=header["wv"], meta=header["meta"], arrays=arrays)


# ----------------------------------------------------------------------------------------------
# Handshake and errors
# ----------------------------------------------------------------------------------------------


def check_config_hash(expected: str, got: str) -> None:
    """Refuse a peer started with another config; the message names both hashes."""
    if expected != got:
        raise WireError("config_mismatch", f"config hash mismatch: this process runs {expected}, "
                                           f"the peer runs {got}; start both from the same config")


def hello_frames(role: str, run_id: str, config_hash: str, meta: Mapping[str, Any] | None = None
                 ) -> list[bytes | memoryview]:
    """A client's first message: its role ("actor", "learner", ...), run id and config hash."""
    return encode(Kind.HELLO, run_id=run_id, config_hash=config_hash,
                  meta={**(meta or {}), "role": role})


def error_frames(code: str, text: str, *, run_id: str = "", seq: int = 0,
                 config_hash: str = "") -> list[bytes | memoryview]:
    """An ERROR reply: a reason code (a WireError code or a server's own) and a readable text."""
    return encode(Kind.ERROR, run_id=run_id, seq=seq, config_hash=config_hash,
                  meta={"code": str(code)[:_MAX_NAME_LEN], "text": str(text)[:_ERROR_TEXT_LEN]})


def error_frames_for(err: WireError, **kwargs: Any) -> list[bytes | memoryview]:
    """The ERROR reply that tells a peer why its message was refused."""
    return error_frames(err.code, str(err), **kwargs)


class RejectCounter:
    """Counts refused messages per code and keeps the last few reasons, for "refuse, count, log".

    Logs the first `log_first` refusals of each code at WARNING, then one in every `log_every`,
    so a hostile or broken peer cannot flood the log. Thread-safe.
    """

    def __init__(self, name: str, keep: int = 20, log_first: int = 5, log_every: int = 1000,
                 logger: logging.Logger | None = None):
        self.name = name
        self.counts: collections.Counter[str] = collections.Counter()
        self.recent: collections.deque[tuple[str, str, str]] = collections.deque(maxlen=keep)
        self._log_first, self._log_every = log_first, log_every
        self._logger = logger or _log
        self._lock = threading.Lock()

    def reject(self, err: WireError, peer: str = "") -> None:
        """Record one refusal (and maybe log it). `peer`: a printable peer identity, if known."""
        with self._lock:
            self.counts[err.code] += 1
            n = self.counts[err.code]
            self.recent.append((err.code, peer, str(err)[:500]))
        if n <= self._log_first or n % self._log_every == 0:
            self._logger.warning("%s refused a message from %s (%s, #%d): %s",
                                 self.name, peer or "?", err.code, n, err)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self, prefix: str = "") -> dict[str, int]:
        """Counts as metrics: {f"{prefix}rejected/{code}": n, f"{prefix}rejected/total": N}."""
        with self._lock:
            out = {f"{prefix}rejected/{code}": n for code, n in sorted(self.counts.items())}
            out[f"{prefix}rejected/total"] = sum(self.counts.values())
        return out


# ----------------------------------------------------------------------------------------------
# Typed payloads
# ----------------------------------------------------------------------------------------------

_SEGMENT_ARRAYS = frozenset({"obs", "actions", "rewards", "policies", "root_values"})
_POLICY_SUM_TOL = 1e-3


def _seg_fail(msg: str) -> WireError:
    return WireError("bad_segment", msg)


def validate_segment(seg: Segment, expected_obs_shape: Sequence[int] | None = None,
                     expected_num_actions: int | None = None,
                     expected_policy_width: int | None = None) -> None:
    """Check the cross-field invariants of a Segment (see `shared.types.Segment`); WireError if
    broken: codes "bad_dtype" / "bad_shape" for array types, "bad_segment" for values.

    Actions must lie in [0, expected_num_actions) (default: the policy width). Policy rows have
    `expected_policy_width` columns (default: expected_num_actions): one per action, or for a
    sampled grid the per-actuator marginals (shared.envs.EnvSpec.policy_width)."""
    if not isinstance(seg.actor_run_id, str) or not seg.actor_run_id:
        raise _seg_fail("segment has no actor run id")
    for name in ("seq", "episode_id", "start_step"):
        v = getattr(seg, name)
        if not _is_int(v) or v < 0:
            raise _seg_fail(f"segment {name} must be a non-negative int, got {v!r}")
    if not _is_int(seg.weights_version) or seg.weights_version < -1:
        raise _seg_fail(f"segment weights_version must be >= -1, got {seg.weights_version!r}")
    if not isinstance(seg.ends_episode, bool) or not isinstance(seg.terminated, bool):
        raise _seg_fail("segment ends_episode and terminated must be bools")
    if seg.terminated and not seg.ends_episode:
        raise _seg_fail("segment is terminated but does not end its episode")

    obs, actions = seg.obs, seg.actions
    policies, root_values = seg.policies, seg.root_values
    want = {"obs": None, "actions": np.int32, "rewards": np.float32, "policies": np.float32,
            "root_values": np.float32}
    for name, dt in want.items():
        arr = getattr(seg, name)
        if not isinstance(arr, np.ndarray):
            raise _seg_fail(f"segment {name} is not an array")
        if dt is not None and arr.dtype != dt:
            raise WireError("bad_dtype", f"segment {name} must be {np.dtype(dt)}, got {arr.dtype}")
    if obs.dtype == np.uint8:
        if obs.ndim != 4 or obs.shape[3] != 3:
            raise WireError("bad_shape", f"pixel obs must be uint8 [R, H, W, 3], got {list(obs.shape)}")
    elif obs.dtype == np.float32:
        if obs.ndim != 2:
            raise WireError("bad_shape", f"state obs must be float32 [R, D], got {list(obs.shape)}")
    else:
        raise WireError("bad_dtype", f"segment obs must be uint8 or float32, got {obs.dtype}")
    rows = obs.shape[0]
    if rows < 1:
        raise WireError("bad_shape", "segment has no rows")
    for name, ndim in (("actions", 1), ("rewards", 1), ("policies", 2), ("root_values", 1)):
        arr = getattr(seg, name)
        if arr.ndim != ndim or arr.shape[0] != rows:
            raise WireError("bad_shape", f"segment {name} has shape {list(arr.shape)}; "
                                         f"expected {ndim} dims with {rows} rows like obs")
    width = policies.shape[1]
    if width < 1:
        raise WireError("bad_shape", "segment policies have no actions")
    if expected_obs_shape is not None and tuple(obs.shape[1:]) != tuple(expected_obs_shape):
        raise WireError("bad_shape", f"segment obs rows are {list(obs.shape[1:])}, this run's "
                                     f"env gives {list(expected_obs_shape)}")
    want_width = expected_num_actions if expected_policy_width is None else expected_policy_width
    if want_width is not None and width != want_width:
        raise WireError("bad_shape", f"segment has {width} policy columns, this run's env has "
                                     f"{want_width}")
    num_actions = width if expected_num_actions is None else expected_num_actions
    # Row sums in float64 are finite exactly when every float32 entry is (R x FLT_MAX cannot
    # overflow a double), so one pass over the policies serves the finiteness and sum checks.
    sums = policies.sum(axis=1, dtype=np.float64)
    for name in ("rewards", "policies") + (("obs",) if obs.dtype == np.float32 else ()):
        finite = np.isfinite(sums).all() if name == "policies" else \
            np.isfinite(getattr(seg, name)).all()
        if not finite:
            raise WireError("not_finite", f"segment {name} holds NaN or inf")
    if np.isinf(root_values).any():
        raise WireError("not_finite", "segment root_values holds inf")

    if actions.min() < -1 or actions.max() >= num_actions:
        raise _seg_fail(f"segment actions must be in [-1, {num_actions}), got "
                        f"[{actions.min()}, {actions.max()}]")
    if np.any(actions[:-1] < 0):
        raise _seg_fail("segment has action -1 before its last row")
    if seg.ends_episode != bool(actions[-1] == -1):
        raise _seg_fail("segment's last action must be -1 exactly when it ends the episode "
                        f"(ends_episode={seg.ends_episode}, last action {actions[-1]})")
    if policies.min() < 0:
        raise _seg_fail("segment policies hold negative probabilities")
    sums = sums[actions >= 0]  # decision rows
    if sums.size and np.max(np.abs(sums - 1.0)) > _POLICY_SUM_TOL:
        raise _seg_fail(f"segment policy rows must sum to 1 on decision rows, got sums in "
                        f"[{sums.min():.4f}, {sums.max():.4f}]")


def segment_to_frames(seg: Segment, config_hash: str, num_actions: int | None = None
                      ) -> list[bytes | memoryview]:
    """Validate a Segment and encode it as a SEGMENT message (zero copy of its arrays);
    num_actions: the action count when it is not the policy width (a sampled grid)."""
    validate_segment(seg, expected_num_actions=num_actions,
                     expected_policy_width=None if num_actions is None else seg.policies.shape[1])
    return encode(Kind.SEGMENT, run_id=seg.actor_run_id, seq=seg.seq, config_hash=config_hash,
                  weights_version=seg.weights_version,
                  meta={"episode_id": seg.episode_id, "start_step": seg.start_step,
                        "ends_episode": seg.ends_episode, "terminated": seg.terminated},
                  arrays={"obs": seg.obs, "actions": seg.actions, "rewards": seg.rewards,
                          "policies": seg.policies, "root_values": seg.root_values})


def segment_from_message(msg: Message, expected_obs_shape: Sequence[int] | None = None,
                         expected_num_actions: int | None = None,
                         expected_policy_width: int | None = None) -> Segment:
    """The Segment in a SEGMENT message, its invariants checked; WireError if broken.

    Decode the frames with `allow_nan=SEGMENT_ALLOW_NAN` (or use `decode_segment`). The arrays are
    the message's read-only views. `expected_*` refuse a segment from a differently shaped env.
    """
    if msg.kind is not Kind.SEGMENT:
        raise WireError("unexpected_kind", f"expected a SEGMENT, got {msg.kind.name}")
    names = set(msg.arrays)
    if names != _SEGMENT_ARRAYS:
        raise _seg_fail(f"segment arrays must be {sorted(_SEGMENT_ARRAYS)}, got {sorted(names)}")
    m, a = msg.meta, msg.arrays
    seg = Segment(actor_run_id=msg.run_id, seq=msg.seq, episode_id=m["episode_id"],
                  start_step=m["start_step"], weights_version=msg.weights_version,
                  obs=a["obs"], actions=a["actions"], rewards=a["rewards"],
                  policies=a["policies"], root_values=a["root_values"],
                  ends_episode=m["ends_episode"], terminated=m["terminated"])
    validate_segment(seg, expected_obs_shape, expected_num_actions, expected_policy_width)
    return seg


def decode_segment(frames: Sequence[Any], limits: Limits = DEFAULT_LIMITS, *,
                   config_hash: str | None = None,
                   expected_obs_shape: Sequence[int] | None = None,
                   expected_num_actions: int | None = None,
                   expected_policy_width: int | None = None) -> Segment:
    """decode(expect={SEGMENT}, allow_nan=SEGMENT_ALLOW_NAN) then segment_from_message."""
    msg = decode(frames, limits, {Kind.SEGMENT}, allow_nan=SEGMENT_ALLOW_NAN,
                 config_hash=config_hash)
    return segment_from_message(msg, expected_obs_shape, expected_num_actions,
                                expected_policy_width)


_SEGMENT_META_KEYS = frozenset(META_SCHEMA[Kind.SEGMENT])
_SEGMENT_ORDER = ("obs", "actions", "rewards", "policies", "root_values")
_F32, _I32, _U8 = np.dtype("<f4"), np.dtype("<i4"), np.dtype("|u1")


@dataclass(frozen=True)
class _SegmentLayout:
    """A SEGMENT "arrays" list that passed every check depending on it alone (the generic spec
    checks, `Limits`, and the dtype / shape invariants of `validate_segment`)."""

    dtypes: tuple[np.dtype, ...]  # per array frame, in frame order
    shapes: tuple[tuple[int, ...], ...]
    counts: tuple[int, ...]
    nbytes: list[int]  # a list, so a message's frame sizes compare to it in one step
    array_bytes: int
    order: tuple[int, ...]  # frame position (0-based, header excluded) of each _SEGMENT_ORDER
    rows: int
    num_actions: int  # the policy width (columns of the policies array)
    float_obs: bool


class FastSegment(NamedTuple):
    segment: Segment
    nbytes: int  # the message's size, all frames
    transitions: int  # = segment.num_transitions, known from the checks


class ParsedSegment(NamedTuple):
    """A SEGMENT whose header and frame sizes passed (`SegmentDecoder.parse`); its array values
    are checked by `SegmentDecoder.build`."""

    run: str
    seq: int
    episode_id: int
    start_step: int
    weights_version: int
    ends_episode: bool
    terminated: bool
    layout: _SegmentLayout
    views: list[memoryview]  # the array frames
    nbytes: int


class SegmentDecoder:
    """`decode_segment` compiled for the stream of one run's SEGMENTs.

    `try_decode(frames)` returns the Segment that `decode_segment(frames, limits,
    config_hash=..., expected_obs_shape=..., expected_num_actions=...)` returns, or None
    whenever that call might refuse the message (or it is simply not the common case): the
    caller then runs the full decode, which raises the precise WireError. So this never accepts
    what the full decode refuses and changes no error: it checks the same conditions, with exact
    types and exact key sets (anything else is left to the full decode), in fewer numpy passes.
    `parse` + `build` do the same for several messages at once: `build` checks the array values
    of all of them in one pass per array kind (per message only if that pass finds a fault).

    An "arrays" list is checked once per distinct layout and remembered, keyed by its msgpack
    re-encoding (so a shape of 20.0 or True never matches one of 20 or 1). Not thread-safe.
    """

    def __init__(self, limits: Limits = DEFAULT_LIMITS, *, config_hash: str | None = None,
                 expected_obs_shape: Sequence[int] | None = None,
                 expected_num_actions: int | None = None,
                 expected_policy_width: int | None = None, max_layouts: int = 256) -> None:
        self.limits = limits
        self.config_hash = config_hash
        self.expected_obs_shape = None if expected_obs_shape is None else tuple(expected_obs_shape)
        self.expected_num_actions = expected_num_actions
        self.expected_policy_width = expected_num_actions if expected_policy_width is None \
            else expected_policy_width
        self.max_layouts = max_layouts
        self._layouts: dict[bytes, _SegmentLayout] = {}
        n = limits.max_header_bytes
        self._unpack_kw = dict(raw=False, strict_map_key=True, use_list=True,
                               ext_hook=_refuse_ext, max_str_len=n, max_bin_len=0,
                               max_array_len=n, max_map_len=n // 2, max_ext_len=0)

    def try_decode(self, frames: Sequence[Any]) -> FastSegment | None:
        p = self.parse(frames)
        return None if p is None else self._build_one(p)

    def parse(self, frames: Sequence[Any]) -> ParsedSegment | None:
        """The header and frame-size half of `try_decode` (None: leave it to the full decode)."""
        try:
            return self._parse(frames)
        except Exception:  # anything odd about the input: the full decode says what
            return None

    def build(self, items: Sequence[ParsedSegment]) -> list[FastSegment | None]:
        """The value half of `try_decode`, for each of `items` (None: leave that one to the
        full decode)."""
        if len(items) > 1:
            try:
                with np.errstate(invalid="ignore"):  # as in _build_one
                    out = self._build_many(items)
            except Exception:
                out = None
            if out is not None:
                return out
        return [self._build_one(p) for p in items]

    def _parse(self, frames: Sequence[Any]) -> ParsedSegment | None:
        if type(frames) is not list and type(frames) is not tuple or len(frames) != 6:
            return None
        views = []
        for f in frames:
            v = memoryview(f)
            if v.ndim != 1 or v.format != "B":
                v = v.cast("B")
            views.append(v)
        hv = views[0]
        lim = self.limits
        if hv.nbytes > lim.max_header_bytes or lim.max_frames < 6:
            return None
        h = msgpack.unpackb(hv, **self._unpack_kw)
        if type(h) is not dict or h.keys() != _HEADER_KEYS:
            return None
        v, k, run, cfg, seq, wv, meta = h["v"], h["k"], h["run"], h["cfg"], h["seq"], h["wv"], \
            h["meta"]
        if (type(v) is not int or v != PROTOCOL_VERSION or type(k) is not int
                or k != Kind.SEGMENT.value or type(run) is not str
                or not 0 < len(run) <= _MAX_ID_LEN or type(cfg) is not str
                or len(cfg) > _MAX_ID_LEN or type(seq) is not int or not 0 <= seq <= _INT64_MAX
                or type(wv) is not int or not -1 <= wv <= _INT64_MAX
                or type(meta) is not dict or meta.keys() != _SEGMENT_META_KEYS):
            return None
        if self.config_hash is not None and cfg != self.config_hash:
            return None
        ep, start, ends, term = (meta["episode_id"], meta["start_step"], meta["ends_episode"],
                                 meta["terminated"])
        if (type(ep) is not int or not 0 <= ep <= _INT64_MAX or type(start) is not int
                or not 0 <= start <= _INT64_MAX or type(ends) is not bool
                or type(term) is not bool or (term and not ends)):
            return None
        specs = h["arrays"]
        key = msgpack.packb(specs, use_bin_type=True)
        lay = self._layouts.get(key)
        if lay is None:
            lay = self._learn(specs)
            if lay is None:
                return None
            if len(self._layouts) >= self.max_layouts:
                self._layouts.clear()
            self._layouts[key] = lay
        del views[0]
        if ([w.nbytes for w in views] != lay.nbytes
                or hv.nbytes + lay.array_bytes > lim.max_total_bytes):
            return None
        return ParsedSegment(run, seq, ep, start, wv, ends, term, lay, views,
                             hv.nbytes + lay.array_bytes)

    @staticmethod
    def _array(p: ParsedSegment, j: int) -> np.ndarray:
        lay, w = p.layout, p.views[j]
        a = np.frombuffer(w, dtype=lay.dtypes[j], count=lay.counts[j]).reshape(lay.shapes[j])
        if not w.readonly:
            a.flags.writeable = False
        return a

    def _build_one(self, p: ParsedSegment) -> FastSegment | None:
        try:
            with np.errstate(invalid="ignore"):  # inf - inf in a sum: refused, not warned of
                return self._check_one(p)
        except Exception:
            return None

    def _check_one(self, p: ParsedSegment) -> FastSegment | None:
        lay = p.layout
        obs, actions, rewards, policies, root = (self._array(p, j) for j in lay.order)
        # The checks of `decode` and `validate_segment`, each equivalent to the original.
        R = lay.rows
        A = lay.num_actions if self.expected_num_actions is None else self.expected_num_actions
        last = int(actions[R - 1])
        if last < -1 or last >= A or (last == -1) != p.ends_episode:
            return None
        # all rows before the last in [0, A): negatives read as huge unsigned values
        if R > 1 and int(np.maximum.reduce(actions[:R - 1].view(np.uint32))) >= A:
            return None
        if lay.float_obs and not np.isfinite(obs).all():
            return None
        # A float64 sum of float32 values is finite exactly when every value is.
        if not math.isfinite(np.add.reduce(rewards, dtype=np.float64)):
            return None
        if not math.isfinite(np.add.reduce(root, dtype=np.float64)) and np.isinf(root).any():
            return None  # NaN is allowed in root_values, inf is not
        sums = np.add.reduce(policies, axis=1, dtype=np.float64).tolist()
        if not math.isfinite(sum(sums)):
            return None
        dec = sums if last >= 0 else sums[:-1]  # decision rows
        # max |s - 1| <= tol, as max(s) - 1 and 1 - min(s) (the same roundings)
        if dec and (max(dec) - 1.0 > _POLICY_SUM_TOL or 1.0 - min(dec) > _POLICY_SUM_TOL):
            return None
        if not np.minimum.reduce(policies, axis=None) >= 0:
            return None
        return self._segment(p, obs, actions, rewards, policies, root)

    @staticmethod
    def _segment(p: ParsedSegment, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
                 policies: np.ndarray, root: np.ndarray) -> FastSegment:
        seg = Segment(actor_run_id=p.run, seq=p.seq, episode_id=p.episode_id,
                      start_step=p.start_step, weights_version=p.weights_version, obs=obs,
                      actions=actions, rewards=rewards, policies=policies, root_values=root,
                      ends_episode=p.ends_episode, terminated=p.terminated)
        return FastSegment(seg, p.nbytes, p.layout.rows - p.ends_episode)

    def _build_many(self, items: Sequence[ParsedSegment]) -> list[FastSegment | None] | None:
        """`_check_one` for all items at once, on their small arrays joined: the same checks
        (row-wise, so joining changes none), or None if any might fail (then per item)."""
        lay0 = items[0].layout
        oi, ai, ri, pi, vi = lay0.order
        W = lay0.num_actions
        if any(p.layout.order != lay0.order or p.layout.num_actions != W for p in items):
            return None
        A = W if self.expected_num_actions is None else self.expected_num_actions
        # Joined copies (bytes, so read-only); each item's arrays are slices of them.
        actions = np.frombuffer(b"".join([p.views[ai] for p in items]), dtype=_I32)
        rewards = np.frombuffer(b"".join([p.views[ri] for p in items]), dtype=_F32)
        root = np.frombuffer(b"".join([p.views[vi] for p in items]), dtype=_F32)
        policies = np.frombuffer(b"".join([p.views[pi] for p in items]),
                                 dtype=_F32).reshape(-1, W)
        starts, finals, off = [], [], 0
        for p in items:
            starts.append(off)
            off += p.layout.rows
            if p.ends_episode:
                finals.append(off - 1)
        # Actions: outside [0, A) exactly on the final rows of ending segments, and -1 there.
        if np.flatnonzero(actions.view(np.uint32) >= A).tolist() != finals:
            return None
        if finals and set(actions[finals].tolist()) != {-1}:
            return None
        if not math.isfinite(np.add.reduce(rewards, dtype=np.float64)):
            return None
        if not math.isfinite(np.add.reduce(root, dtype=np.float64)) and np.isinf(root).any():
            return None
        sums = np.add.reduce(policies, axis=1, dtype=np.float64)
        if not math.isfinite(np.add.reduce(sums)):
            return None
        dev = np.abs(sums - 1.0)
        if finals:
            dev[finals] = 0.0  # final rows carry no decision
        # A margin, since a sum over more rows may take another summation order (last bits).
        if not float(np.maximum.reduce(dev)) <= _POLICY_SUM_TOL - 1e-9:
            return None
        if not np.minimum.reduce(policies, axis=None) >= 0:
            return None
        out: list[FastSegment | None] = []
        for p, a in zip(items, starts, strict=True):
            obs = self._array(p, oi)
            if p.layout.float_obs and not np.isfinite(obs).all():
                return None
            b = a + p.layout.rows
            out.append(self._segment(p, obs, actions[a:b], rewards[a:b], policies[a:b],
                                     root[a:b]))
        return out

    def _learn(self, specs_raw: Any) -> _SegmentLayout | None:
        """The layout of a valid SEGMENT "arrays" list, or None if the full decode might refuse
        it (or a segment with it could not pass `validate_segment`)."""
        try:
            specs = _check_specs(specs_raw, self.limits)
        except WireError:
            return None
        pos = {name: i for i, (name, _, _) in enumerate(specs)}
        if len(specs) != 5 or set(pos) != _SEGMENT_ARRAYS:
            return None
        by = {name: (dt, shape) for name, dt, shape in specs}
        obs_dt, obs_shape = by["obs"]
        if obs_dt == _U8:
            if len(obs_shape) != 4 or obs_shape[3] != 3:
                return None
        elif obs_dt != _F32 or len(obs_shape) != 2:
            return None
        rows = obs_shape[0]
        want = {"actions": (_I32, 1), "rewards": (_F32, 1), "policies": (_F32, 2),
                "root_values": (_F32, 1)}
        for name, (dt, ndim) in want.items():
            if by[name][0] != dt or len(by[name][1]) != ndim or by[name][1][0] != rows:
                return None
        num_actions = by["policies"][1][1]
        if rows < 1 or num_actions < 1:
            return None
        if self.expected_obs_shape is not None and obs_shape[1:] != self.expected_obs_shape:
            return None
        if self.expected_policy_width is not None and num_actions != self.expected_policy_width:
            return None
        counts = tuple(math.prod(shape) for _, _, shape in specs)
        nbytes = [c * dt.itemsize for c, (_, dt, _) in zip(counts, specs, strict=True)]
        if min(counts) < 1 or max(nbytes) > self.limits.max_frame_bytes:
            return None
        return _SegmentLayout(dtypes=tuple(dt for _, dt, _ in specs),
                              shapes=tuple(shape for _, _, shape in specs), counts=counts,
                              nbytes=nbytes, array_bytes=sum(nbytes),
                              order=tuple(pos[name] for name in _SEGMENT_ORDER), rows=rows,
                              num_actions=num_actions, float_obs=obs_dt == _F32)


_WEIGHT_DTYPES = (np.dtype(np.float32), np.dtype(np.int64))


def weights_to_frames(version: int, state: Mapping[str, np.ndarray], config_hash: str
                      ) -> list[bytes | memoryview]:
    """A WEIGHTS message: a version >= 0 and named float32 / int64 tensors (a state_dict the
    caller converted to numpy, e.g. `{k: v.detach().cpu().numpy() for k, v in sd.items()}`)."""
    _check_weights(version, state)
    return encode(Kind.WEIGHTS, config_hash=config_hash, weights_version=version, arrays=state)


def _check_weights(version: Any, state: Mapping[str, np.ndarray]) -> None:
    if not _is_int(version) or version < 0:
        raise WireError("bad_payload", f"weights version must be an int >= 0, got {version!r}")
    if not state:
        raise WireError("bad_payload", "weights message holds no tensors")
    for name, arr in state.items():
        if np.asarray(arr).dtype not in _WEIGHT_DTYPES:
            raise WireError("bad_payload", f"weight {name!r} is {np.asarray(arr).dtype}; "
                                           f"only float32 and int64 are sent")


def weights_from_message(msg: Message) -> tuple[int, dict[str, np.ndarray]]:
    """(version, tensors) of a WEIGHTS message. The tensors are read-only views: copy them
    (`torch.from_numpy(a.copy())`) before loading into a model."""
    if msg.kind is not Kind.WEIGHTS:
        raise WireError("unexpected_kind", f"expected WEIGHTS, got {msg.kind.name}")
    _check_weights(msg.weights_version, msg.arrays)
    return msg.weights_version, dict(msg.arrays)


def weights_announce_frames(version: int, config_hash: str) -> list[bytes | memoryview]:
    """The learner's PUB announcement: only the newest weights version."""
    return encode(Kind.WEIGHTS_ANNOUNCE, config_hash=config_hash, weights_version=version)


def weights_request_frames(have_version: int, run_id: str, config_hash: str
                           ) -> list[bytes | memoryview]:
    """An actor asks for weights newer than `have_version` (-1: it has none)."""
    return encode(Kind.WEIGHTS_REQUEST, run_id=run_id, config_hash=config_hash,
                  meta={"have_version": have_version})


def ack_frames(acked: Sequence[int], duplicates: bool, *, run_id: str = "",
               config_hash: str = "") -> list[bytes | memoryview]:
    """The replay's ACK: the seqs now durable (for `run_id`), and whether some were repeats."""
    return encode(Kind.ACK, run_id=run_id, config_hash=config_hash,
                  meta={"acked": [int(s) for s in acked], "duplicates": bool(duplicates)})


def ack_from_message(msg: Message) -> tuple[list[int], bool]:
    """(acked seqs, duplicates flag) of an ACK message."""
    if msg.kind is not Kind.ACK:
        raise WireError("unexpected_kind", f"expected ACK, got {msg.kind.name}")
    acked = list(msg.meta["acked"])
    if any(s < 0 for s in acked):
        raise WireError("bad_payload", "ACK holds a negative seq")
    return acked, msg.meta["duplicates"]


def sample_frames(batch_size: int, *, seq: int = 0, config_hash: str = "",
                  meta: Mapping[str, Any] | None = None) -> list[bytes | memoryview]:
    """The learner's request for one batch of `batch_size` unrolls."""
    if not _is_int(batch_size) or batch_size < 1:
        raise WireError("bad_payload", f"batch_size must be a positive int, got {batch_size!r}")
    return encode(Kind.SAMPLE, seq=seq, config_hash=config_hash,
                  meta={**(meta or {}), "batch_size": batch_size})


def batch_to_frames(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any] | None = None, *,
                    seq: int = 0, config_hash: str = "", weights_version: int = -1
                    ) -> list[bytes | memoryview]:
    """A BATCH reply: named arrays (the replay's sample) plus small meta."""
    return encode(Kind.BATCH, seq=seq, config_hash=config_hash, weights_version=weights_version,
                  meta=meta, arrays=arrays)


def batch_from_message(msg: Message) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays, meta) of a BATCH message; the arrays are read-only views."""
    if msg.kind is not Kind.BATCH:
        raise WireError("unexpected_kind", f"expected BATCH, got {msg.kind.name}")
    return dict(msg.arrays), dict(msg.meta)


def priorities_to_frames(indices: np.ndarray, priorities: np.ndarray, *, seq: int = 0,
                         config_hash: str = "") -> list[bytes | memoryview]:
    """New priorities from the learner: int64 indices [B] and float32 priorities [B] >= 0."""
    arrays = {"indices": np.asarray(indices, np.int64),
              "priorities": np.asarray(priorities, np.float32)}
    _check_priorities(arrays)
    return encode(Kind.PRIORITIES, seq=seq, config_hash=config_hash, arrays=arrays)


def _check_priorities(arrays: Mapping[str, np.ndarray]) -> None:
    if set(arrays) != {"indices", "priorities"}:
        raise WireError("bad_payload", f"PRIORITIES needs arrays indices and priorities, got "
                                       f"{sorted(arrays)}")
    idx, pri = arrays["indices"], arrays["priorities"]
    if idx.dtype != np.int64 or pri.dtype != np.float32:
        raise WireError("bad_payload", f"PRIORITIES are int64 indices and float32 priorities, "
                                       f"got {idx.dtype} and {pri.dtype}")
    if idx.ndim != 1 or idx.shape != pri.shape:
        raise WireError("bad_payload", f"PRIORITIES indices {list(idx.shape)} and priorities "
                                       f"{list(pri.shape)} must be 1-D of one length")
    if idx.size and idx.min() < 0:
        raise WireError("bad_payload", "PRIORITIES hold a negative index")
    if not np.isfinite(pri).all() or (pri.size and pri.min() < 0):
        raise WireError("bad_payload", "PRIORITIES must be finite and non-negative")


def targets_to_frames(indices: np.ndarray, root_values: np.ndarray, policies: np.ndarray, *,
                      seq: int = 0, config_hash: str = "") -> list[bytes | memoryview]:
    """Reanalysed targets of replay rows: int64 indices [B], float32 root values [B] and
    policy rows [B, W] (each summing to 1); seq is the sampled batch's `rows_written`."""
    arrays = {"indices": np.asarray(indices, np.int64),
              "root_values": np.asarray(root_values, np.float32),
              "policies": np.asarray(policies, np.float32)}
    _check_targets(arrays)
    return encode(Kind.TARGETS, seq=seq, config_hash=config_hash, arrays=arrays)


def _check_targets(arrays: Mapping[str, np.ndarray]) -> None:
    if set(arrays) != {"indices", "root_values", "policies"}:
        raise WireError("bad_payload", f"TARGETS needs arrays indices, root_values and "
                                       f"policies, got {sorted(arrays)}")
    idx, rv, pol = arrays["indices"], arrays["root_values"], arrays["policies"]
    if idx.dtype != np.int64 or rv.dtype != np.float32 or pol.dtype != np.float32:
        raise WireError("bad_payload", f"TARGETS are int64 indices, float32 root values and "
                                       f"policies, got {idx.dtype}, {rv.dtype}, {pol.dtype}")
    if idx.ndim != 1 or rv.shape != idx.shape or pol.ndim != 2 or pol.shape[0] != idx.size:
        raise WireError("bad_payload", f"TARGETS shapes indices {list(idx.shape)}, root_values "
                                       f"{list(rv.shape)}, policies {list(pol.shape)} do not "
                                       f"match [B], [B], [B, W]")
    if idx.size and idx.min() < 0:
        raise WireError("bad_payload", "TARGETS hold a negative index")
    if not (np.isfinite(rv).all() and np.isfinite(pol).all()):
        raise WireError("bad_payload", "TARGETS must be finite")
    if pol.size and (pol.min() < 0 or np.abs(pol.sum(1, dtype=np.float64) - 1).max()
                     > _POLICY_SUM_TOL):
        raise WireError("bad_payload", "TARGETS policy rows must be non-negative and sum to 1")


def targets_from_message(msg: Message) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indices int64 [B], root values float32 [B], policies float32 [B, W]) of a TARGETS."""
    if msg.kind is not Kind.TARGETS:
        raise WireError("unexpected_kind", f"expected TARGETS, got {msg.kind.name}")
    _check_targets(msg.arrays)
    return msg.arrays["indices"], msg.arrays["root_values"], msg.arrays["policies"]


def priorities_from_message(msg: Message) -> tuple[np.ndarray, np.ndarray]:
    """(indices int64 [B], priorities float32 [B]) of a PRIORITIES message."""
    if msg.kind is not Kind.PRIORITIES:
        raise WireError("unexpected_kind", f"expected PRIORITIES, got {msg.kind.name}")
    _check_priorities(msg.arrays)
    return msg.arrays["indices"], msg.arrays["priorities"]


def stats_frames(stats: Mapping[str, float], *, run_id: str = "", config_hash: str = ""
                 ) -> list[bytes | memoryview]:
    """A STATS reply: metric name -> number (numpy scalars welcome). Non-finite values are
    dropped, since the wire refuses NaN and inf: a metric with no value yet is simply absent."""
    clean: dict[str, int | float] = {}
    for key, value in stats.items():
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
            raise WireError("bad_meta", f"STATS value {key!r} must be a number, got {value!r:.80}")
        value = int(value) if isinstance(value, (int, np.integer)) else float(value)
        if isinstance(value, int) or math.isfinite(value):
            clean[key] = value
    return encode(Kind.STATS, run_id=run_id, config_hash=config_hash, meta=clean)
