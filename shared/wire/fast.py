"""The compiled SEGMENT decoder: `decode_segment` specialised to the stream of one run's segments.

It accepts exactly what `shared.wire.messages.decode_segment` accepts (anything else goes back to
the full decode, which raises the precise error), in fewer numpy passes and batched over many
messages; the replay's receive loop and its log restore use it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import msgpack
import numpy as np

from shared.types import Segment
from shared.wire.codec import (
    _HEADER_KEYS,
    _INT64_MAX,
    _MAX_ID_LEN,
    DEFAULT_LIMITS,
    META_SCHEMA,
    PROTOCOL_VERSION,
    Kind,
    Limits,
    WireError,
    _check_specs,
    header_unpack_options,
)
from shared.wire.messages import _POLICY_SUM_TOL, _SEGMENT_ARRAYS

_SEGMENT_META_KEYS = frozenset(META_SCHEMA[Kind.SEGMENT])
_SEGMENT_ORDER = ("obs", "actions", "rewards", "policies", "root_values")
_F32, _I64, _U8 = np.dtype("<f4"), np.dtype("<i8"), np.dtype("|u1")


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
        self._unpack_kw = header_unpack_options(limits)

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
        # all rows before the last in [0, A): negatives read as huge unsigned values (A < 2^63)
        if R > 1 and int(np.maximum.reduce(actions[:R - 1].view(np.uint64))) >= A:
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
        actions = np.frombuffer(b"".join([p.views[ai] for p in items]), dtype=_I64)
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
        if np.flatnonzero(actions.view(np.uint64) >= A).tolist() != finals:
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
        want = {"actions": (_I64, 1), "rewards": (_F32, 1), "policies": (_F32, 2),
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
