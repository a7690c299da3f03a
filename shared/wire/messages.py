"""The per-kind messages of the wire protocol: a builder `*_frames` and a parser `*_from_message`
for each kind, with the invariants of its payload (a SEGMENT's are `validate_segment`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np

from shared.types import Segment
from shared.wire.codec import (
    _ERROR_TEXT_LEN,
    _MAX_NAME_LEN,
    DEFAULT_LIMITS,
    PROTOCOL_VERSION,
    SEGMENT_ALLOW_NAN,
    Kind,
    Limits,
    Message,
    WireError,
    _is_int,
    decode,
    encode,
    header_unpack_options,
)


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
    want = {"obs": None, "actions": np.int64, "rewards": np.float32, "policies": np.float32,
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


def upgrade_v1_segment(frames: Sequence[Any], limits: Limits = DEFAULT_LIMITS
                       ) -> list[bytes | memoryview] | None:
    """A protocol-version-1 SEGMENT (int32 actions; what replay logs written before version 2
    hold) as this version's frames: the header says PROTOCOL_VERSION and "<i8" for the actions,
    whose frame is widened to int64 (exact: every int32 is an int64); the other frames are
    passed through. None when the frames are not a version-1 SEGMENT with int32 actions: decode
    them as they are (the full decode says what is wrong). Nothing is validated here beyond
    what the rewrite needs; the result goes through `decode_segment` like any message."""
    if not isinstance(frames, (list, tuple)) or not 1 < len(frames) <= limits.max_frames:
        return None
    try:
        head = memoryview(frames[0]).cast("B")
        if head.nbytes > limits.max_header_bytes:
            return None
        header = msgpack.unpackb(head, **header_unpack_options(limits))
    except Exception:  # not a msgpack header at all: the full decode refuses it
        return None
    if (not isinstance(header, dict) or type(header.get("v")) is not int or header["v"] != 1
            or header.get("k") != Kind.SEGMENT or not isinstance(header.get("arrays"), list)
            or len(header["arrays"]) != len(frames) - 1):
        return None
    specs = [list(spec) if isinstance(spec, (list, tuple)) else spec for spec in header["arrays"]]
    at = [i for i, spec in enumerate(specs) if isinstance(spec, list) and len(spec) == 3
          and spec[0] == "actions"]
    if len(at) != 1 or specs[at[0]][1] != "<i4":
        return None
    i = at[0]
    try:
        old = np.frombuffer(memoryview(frames[i + 1]).cast("B"), dtype="<i4")
    except (TypeError, ValueError):
        return None
    specs[i][1] = "<i8"
    header = {**header, "v": PROTOCOL_VERSION, "arrays": specs}
    out: list[bytes | memoryview] = [msgpack.packb(header, use_bin_type=True), *frames[1:]]
    out[i + 1] = memoryview(old.astype("<i8").view(np.uint8))
    return out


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
