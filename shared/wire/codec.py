"""The codec of the wire protocol: the header, array specs, size limits, refusals, encode / decode.

A message is a list of frames: frame 0 a msgpack header, frames 1..n the raw bytes of one numpy
array each (the layout and every check are in the package docstring, `shared.wire`). Everything
here is kind-agnostic apart from `META_SCHEMA`, the meta keys each kind must carry; the typed
messages are in `shared.wire.messages`, the compiled SEGMENT decoder in `shared.wire.fast`.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

# 2: SEGMENT actions are int64 (joint indices of a sampled grid pass 2^31); version 1 sent
# int32. A version-1 SEGMENT kept in a replay log is read through `upgrade_v1_segment`.
PROTOCOL_VERSION = 2

_log = logging.getLogger("shared.wire")  # one logger name for the whole protocol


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


def header_unpack_options(limits: Limits) -> dict[str, Any]:
    """msgpack.unpackb options for a header: no ext types (never unpickled), no bin, every
    string, array and map bounded by the header size limit."""
    n = limits.max_header_bytes
    return dict(raw=False, strict_map_key=True, use_list=True, ext_hook=_refuse_ext,
                max_str_len=n, max_bin_len=0, max_array_len=n, max_map_len=n // 2, max_ext_len=0)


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

    try:
        header = msgpack.unpackb(views[0], **header_unpack_options(limits))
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



class RejectCounter:
    """Counts refused messages per code and keeps the last few reasons, for "refuse, count, log".

    Logs the first `log_first` refusals of each code at WARNING, then one in every `log_every`,
    so a hostile or broken peer cannot flood the log. Codes in EXPECTED are the protocol's own
    flow, not faults (`unknown_peer`: a client from before a server restart, told to say HELLO
    again, which it does; `not_ready`: a request that comes too early): counted alike, logged at
    INFO. Thread-safe.
    """

    EXPECTED = frozenset({"unknown_peer", "not_ready"})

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
            level = logging.INFO if err.code in self.EXPECTED else logging.WARNING
            self._logger.log(level, "%s refused a message from %s (%s, #%d): %s",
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
