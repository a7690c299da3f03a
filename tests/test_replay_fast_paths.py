"""The replay's fast paths against the plain ones they stand for.

`wire.SegmentDecoder` (one message, or several checked together) must accept exactly a subset of
what `wire.decode_segment` accepts, and give the same Segment; `ReplayBuffer.add_many` must leave
the ring as `add` one segment at a time does; `SegmentLog.append_many` must write the records
`append` writes. Inputs are the wire fuzz strategies' mutations of valid segments.
"""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from replay.buffer import ReplayBuffer
from replay.log import SegmentLog
from shared import wire
from shared.types import Segment
from shared.wire import Kind, Limits, WireError, encode

CFG = "0123456789abcdef"
A = 4
OBS = (8, 8, 3)
LIMITS = Limits(max_frames=16, max_header_bytes=64 * 1024, max_frame_bytes=1 << 20,
                max_total_bytes=1 << 22)


def make_segment(rows: int = 5, *, pixels: bool = True, ends: bool = False, seed: int = 0,
                 run: str = "r1", seq: int = 0, episode: int = 0, start: int = 0,
                 nan_root: bool = False) -> Segment:
    rng = np.random.default_rng(seed)
    obs = rng.integers(0, 256, size=(rows, *OBS), dtype=np.uint8) if pixels else \
        rng.standard_normal((rows, 6)).astype(np.float32)
    actions = rng.integers(0, A, size=rows).astype(np.int64)
    policies = rng.random((rows, A)).astype(np.float32) + 0.05
    policies /= policies.sum(axis=1, keepdims=True)
    root = rng.standard_normal(rows).astype(np.float32)
    if nan_root:
        root[0] = np.nan
    if ends:
        actions[-1] = -1
    return Segment(actor_run_id=run, seq=seq, episode_id=episode, start_step=start,
                   weights_version=seq, obs=obs, actions=actions,
                   rewards=rng.standard_normal(rows).astype(np.float32), policies=policies,
                   root_values=root, ends_episode=ends, terminated=ends and seed % 2 == 0)


def raw_frames(seg: Segment, **changes) -> list[bytes]:
    """SEGMENT frames built without validation (so broken ones can be sent)."""
    seg = dataclasses.replace(seg, **changes)
    frames = encode(Kind.SEGMENT, run_id=seg.actor_run_id, seq=seg.seq, config_hash=CFG,
                    weights_version=seg.weights_version,
                    meta={"episode_id": seg.episode_id, "start_step": seg.start_step,
                          "ends_episode": seg.ends_episode, "terminated": seg.terminated},
                    arrays={"obs": seg.obs, "actions": seg.actions, "rewards": seg.rewards,
                            "policies": seg.policies, "root_values": seg.root_values})
    return [bytes(f) for f in frames]


NARROW = dict(expected_num_actions=A)
# a sampled grid of Humanoid at env.bins=5: 5^17 joint actions, policy rows of width A
BIG = 5**17
WIDE = dict(expected_num_actions=BIG, expected_policy_width=A)


def decoder(obs_shape=OBS, expect=NARROW) -> wire.SegmentDecoder:
    return wire.SegmentDecoder(LIMITS, config_hash=CFG, expected_obs_shape=obs_shape, **expect)


def full(frames, obs_shape=OBS, expect=NARROW) -> Segment | None:
    try:
        return wire.decode_segment(frames, LIMITS, config_hash=CFG, expected_obs_shape=obs_shape,
                                   **expect)
    except WireError:
        return None


def same_segment(a: Segment, b: Segment) -> None:
    for f in dataclasses.fields(Segment):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
            assert x.tobytes() == y.tobytes(), f.name
            assert not y.flags.writeable, f.name
        else:
            assert type(x) is type(y) and x == y, f.name


def check_agrees(messages: list[list[bytes]], obs_shape=OBS, expect=NARROW) -> list:
    """Each message alone and all of them together: never accepted where the full decode
    refuses, and the same Segment where both accept."""
    want = [full(m, obs_shape, expect) for m in messages]
    dec = decoder(obs_shape, expect)
    alone = [dec.try_decode(m) for m in messages]
    parsed = [dec.parse(m) for m in messages]
    ok = [p for p in parsed if p is not None]
    together = iter(dec.build(ok))
    grouped = [next(together) if p is not None else None for p in parsed]
    for w, got_alone, got_group in zip(want, alone, grouped, strict=True):
        for got in (got_alone, got_group):
            if w is None:
                assert got is None
            elif got is not None:
                same_segment(w, got.segment)
                assert got.transitions == w.num_transitions
    return alone


VALID = [make_segment(5, seed=1), make_segment(5, ends=True, seed=2),
         make_segment(1, ends=True, seed=3), make_segment(7, nan_root=True, seed=4),
         make_segment(3, ends=True, seed=5, nan_root=True)]


def test_valid_segments_take_the_fast_path():
    messages = [raw_frames(s) for s in VALID]
    alone = check_agrees(messages)
    assert all(got is not None for got in alone)
    dec = decoder()
    built = dec.build([dec.parse(m) for m in messages])
    assert all(b is not None for b in built)
    assert [b.nbytes for b in built] == [sum(len(f) for f in m) for m in messages]
    state = [raw_frames(make_segment(4, pixels=False, seed=s)) for s in range(3)]
    assert all(decoder((6,)).try_decode(m) is not None for m in state)


BREAKS = {
    "action too large": dict(actions=np.array([0, 4, 1, 2, 1], np.int64)),
    "action below -1": dict(actions=np.array([0, -2, 1, 2, 1], np.int64)),
    "-1 before the last row": dict(actions=np.array([0, -1, 1, 2, 1], np.int64)),
    "-1 without ends": dict(actions=np.array([0, 1, 1, 2, -1], np.int64)),
    "ends without -1": dict(ends_episode=True),
    "terminated without ends": dict(terminated=True),
    "negative policy": dict(policies=np.array([[1.1, -0.1, 0, 0]] + [[1, 0, 0, 0]] * 4,
                                              np.float32)),
    "policy sums to 1.01": dict(policies=np.full((5, A), 1.01 / A, np.float32)),
    "NaN reward": dict(rewards=np.array([0, np.nan, 0, 0, 0], np.float32)),
    "inf reward": dict(rewards=np.array([0, np.inf, 0, 0, 0], np.float32)),
    "inf root value": dict(root_values=np.array([0, 0, -np.inf, 0, 0], np.float32)),
    "NaN policy": dict(policies=np.array([[np.nan, 1, 0, 0]] + [[1, 0, 0, 0]] * 4, np.float32)),
    "obs of another env": dict(obs=np.zeros((5, 4, 4, 3), np.uint8)),
    "rows differ": dict(rewards=np.zeros(4, np.float32)),
    "actions int32": dict(actions=np.zeros(5, np.int32)),
    "empty run id": dict(actor_run_id=""),
}


@pytest.mark.parametrize("case", sorted(BREAKS))
def test_broken_segments_are_left_to_the_full_decode(case):
    broken = raw_frames(VALID[0], **BREAKS[case])
    assert full(broken) is None
    good = [raw_frames(s) for s in VALID]
    # alone, and in the middle of a group of good ones (the good ones still come through)
    alone = check_agrees([*good[:2], broken, *good[2:]])
    assert alone[2] is None and sum(a is not None for a in alone) == len(good)


def test_policy_sum_tolerance_edge_agrees():
    for dev in (0.999e-3, 1.0e-3, 1.001e-3, 1e-3 - 1e-10):
        p = np.zeros((5, A), np.float64)
        p[:, 0] = 1 + dev
        policies = p.astype(np.float32)
        check_agrees([raw_frames(VALID[0], policies=policies), raw_frames(VALID[1])])


def test_header_oddities_are_left_to_the_full_decode():
    frames = raw_frames(VALID[0])
    h = msgpack.unpackb(frames[0])
    odd = [
        {**h, "seq": True},  # a bool where an int goes
        {**h, "meta": {**h["meta"], "episode_id": 1.0}},
        {**h, "meta": {**h["meta"], "extra": 1}},  # allowed by the full decode: slow path
        {**h, "arrays": [[n, d, [float(x) for x in s]] for n, d, s in h["arrays"]]},
        {**h, "cfg": "feedfeed"},
        {**h, "v": wire.PROTOCOL_VERSION + 1},
        {**h, "v": 1},  # the int32 actions' version: refused by both (replay logs upgrade it)
        {**h, "k": int(Kind.SAMPLE)},
    ]
    dec = decoder()
    messages = [[msgpack.packb(header, use_bin_type=True), *frames[1:]] for header in odd]
    one_row = raw_frames(VALID[2])  # a shape of [1, ...] sent as [True, ...]
    h1 = msgpack.unpackb(one_row[0])
    h1["arrays"] = [[n, d, [True if x == 1 else x for x in s]] for n, d, s in h1["arrays"]]
    messages.append([msgpack.packb(h1, use_bin_type=True), *one_row[1:]])
    for message in messages:
        assert dec.try_decode(message) is None
        check_agrees([message])
    assert dec.try_decode(frames) is not None  # and the cache of layouts was not spoiled


def wide_segment(actions, seed: int = 0) -> list[bytes]:
    """Frames of a segment whose joint indices are `actions` (int64; -1 last: it ends)."""
    actions = np.asarray(actions, np.int64)
    seg = make_segment(actions.size, ends=bool(actions[-1] == -1), seed=seed)
    return raw_frames(seg, actions=actions)


WIDE_VALID = [[BIG - 1, 2**31, 2**32 + 7, 2**31 - 1, 0], [BIG - 1, 3, -1], [2**32], [-1],
              [2**33, BIG - 2, 1, 2**31 + 1, 5, -1]]


def test_joint_indices_past_32_bits_take_the_fast_path():
    messages = [wide_segment(a, seed=i) for i, a in enumerate(WIDE_VALID)]
    alone = check_agrees(messages, expect=WIDE)
    assert all(got is not None for got in alone)
    dec = decoder(expect=WIDE)
    together = dec.build([dec.parse(m) for m in messages])  # the joined-batch path
    for got, want in zip(together, WIDE_VALID, strict=True):
        assert got is not None and got.segment.actions.tolist() == want
        assert got.segment.actions.dtype == np.int64


WIDE_BREAKS = {
    "action = A": [0, BIG, 1, 2, 1],
    "last action = A": [0, 1, BIG],
    "action 2^62": [0, 2**62, 1],
    "action int64 max": [2**63 - 1, 1],
    "action below -1": [0, -2, 1],
    "action -2^40": [-(2**40), 1, 2],  # its uint64 view is huge, as is its uint32 view's
    "action -2^32 + 1": [-(2**32) + 1, 1],  # its low 32 bits read 1: no uint32 view may pass it
    "int64 min": [-(2**63), -1],
    "-1 before the last row": [BIG - 1, -1, 1],
}


@pytest.mark.parametrize("case", sorted(WIDE_BREAKS))
def test_broken_joint_indices_are_refused_on_both_paths(case):
    broken = wide_segment(WIDE_BREAKS[case], seed=9)
    assert full(broken, expect=WIDE) is None
    with pytest.raises(WireError, match="action"):  # the full decode says why
        wire.decode_segment(broken, LIMITS, config_hash=CFG, expected_obs_shape=OBS, **WIDE)
    good = [wide_segment(a, seed=i) for i, a in enumerate(WIDE_VALID)]
    alone = check_agrees([*good[:2], broken, *good[2:]], expect=WIDE)
    assert alone[2] is None and sum(a is not None for a in alone) == len(good)


EDGES = [-(2**63), -(2**32), -(2**31) - 1, -2, -1, 0, 1, 2**31 - 1, 2**31, 2**32 - 1, 2**32,
         BIG - 1, BIG, BIG + 1, 2**63 - 1]


@settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.lists(st.sampled_from(EDGES), min_size=1, max_size=6), min_size=1,
                max_size=4))
def test_fuzz_joint_indices_at_the_edges_agree(action_lists):
    check_agrees([wide_segment(a, seed=i) for i, a in enumerate(action_lists)], expect=WIDE)


# ----------------------------------------------------------------------------------------------
# Fuzz: mutated bytes, forged headers, special values in the arrays
# ----------------------------------------------------------------------------------------------

TEMPLATES = [raw_frames(s) for s in VALID]
SPECIALS = [np.nan, np.inf, -np.inf, -0.0, -1e-9, 1e30, -1.0, 2.0]


@st.composite
def mutated(draw):
    seg = draw(st.sampled_from(VALID))
    op = draw(st.sampled_from(["bytes", "header", "values", "actions"]))
    if op == "values":
        name = draw(st.sampled_from(["rewards", "policies", "root_values"]))
        arr = getattr(seg, name).copy()
        flat = arr.reshape(-1)
        for _ in range(draw(st.integers(1, 3))):
            flat[draw(st.integers(0, flat.size - 1))] = draw(st.sampled_from(SPECIALS))
        return raw_frames(seg, **{name: arr})
    if op == "actions":
        arr = seg.actions.copy()
        arr[draw(st.integers(0, arr.size - 1))] = draw(st.integers(-3, A + 1))
        return raw_frames(seg, actions=arr)
    frames = [bytearray(f) for f in raw_frames(seg)]
    if op == "header":
        h = msgpack.unpackb(bytes(frames[0]))
        key = draw(st.sampled_from(sorted(h)))
        h[key] = draw(st.one_of(st.none(), st.booleans(), st.integers(-2, 2**64 - 1),
                                st.floats(), st.text(max_size=4)))
        frames[0] = bytearray(msgpack.packb(h, use_bin_type=True))
    else:
        i = draw(st.integers(0, len(frames) - 1))
        if frames[i]:
            pos = draw(st.integers(0, len(frames[i]) - 1))
            frames[i][pos] = draw(st.integers(0, 255))
    return [bytes(f) for f in frames]


@settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(mutated(), min_size=1, max_size=4), st.lists(st.sampled_from(TEMPLATES),
                                                             max_size=3))
def test_fuzz_fast_decoder_agrees_with_full_decode(bad, good):
    check_agrees([*good, *bad])


# ----------------------------------------------------------------------------------------------
# Ring and log
# ----------------------------------------------------------------------------------------------

RING_ARRAYS = ("frames", "action", "reward", "root_value", "policy_idx", "policy_p", "has_policy",
               "terminated", "key", "step", "next", "prev", "version")


def ring(capacity: int, policy_entries: int = A) -> ReplayBuffer:
    return ReplayBuffer(capacity, OBS, np.uint8, A, policy_entries=policy_entries, frame_stack=2)


@pytest.mark.parametrize("policy_entries", [A, 2])
@pytest.mark.parametrize("seed", range(12))
def test_add_many_leaves_the_ring_as_add_does(seed, policy_entries):
    rng = np.random.default_rng(seed)
    one, many = ring(60, policy_entries), ring(60, policy_entries)
    episodes: dict[tuple[str, int], int] = {}  # open episodes -> next step
    seq = 0
    for _ in range(25):
        group = []
        for _ in range(int(rng.integers(1, 6))):
            run = f"r{int(rng.integers(0, 2))}"
            open_eps = [k for k in episodes if k[0] == run]
            if open_eps and rng.random() < 0.8:
                key = open_eps[int(rng.integers(0, len(open_eps)))]
            else:
                key = (run, seq)
                episodes[key] = 0
            rows = int(rng.integers(1, 9))
            ends = bool(rng.random() < 0.3)
            if rng.random() < 0.1:  # a gap: the segment before it was lost
                episodes[key] += 3
            group.append(make_segment(rows, ends=ends, seed=seq, run=run, seq=seq,
                                      episode=key[1], start=episodes[key],
                                      nan_root=bool(rng.random() < 0.3)))
            episodes[key] += rows
            if ends:
                del episodes[key]
            seq += 1
        got = many.add_many(group, [s.num_transitions for s in group])
        want = np.concatenate([one.add(s) for s in group])
        assert got.tolist() == want.tolist()
        for name in RING_ARRAYS:
            assert np.array_equal(getattr(one, name), getattr(many, name), equal_nan=True), name
        assert (one.cursor, one.rows_written, one.num_transitions) == \
            (many.cursor, many.rows_written, many.num_transitions)
        assert {k: v for k, v in one._last_row.items() if one.key[v] == k} == \
            {k: v for k, v in many._last_row.items() if many.key[v] == k}


def test_append_many_writes_what_append_writes(tmp_path):
    records = [raw_frames(make_segment(int(r), seed=int(r))) for r in (3, 1, 7, 2, 5, 4)]
    a = SegmentLog(tmp_path / "a", max_file_bytes=2500, fsync="none")
    b = SegmentLog(tmp_path / "b", max_file_bytes=2500, fsync="none")
    placed_a = [a.append(r) for r in records]
    placed_b = b.append_many(records[:1]) + b.append_many(records[1:])
    assert placed_a == placed_b and a.file_numbers() == b.file_numbers()
    assert len(a.file_numbers()) > 1  # rotation inside a group
    for n in a.file_numbers():
        assert a.path(n).read_bytes() == b.path(n).read_bytes()
    a.close()
    b.close()
    back = [[bytes(f) for f in rec.frames] for rec in SegmentLog(tmp_path / "b").replay()]
    assert back == records
