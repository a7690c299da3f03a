"""Protocol round trips and refusals of `shared.wire` (no sockets), plus a fuzz test."""

from __future__ import annotations

import ast
import dataclasses
import logging
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import wire
from shared.types import Segment
from shared.wire import (
    DEFAULT_LIMITS,
    PROTOCOL_VERSION,
    SEGMENT_ALLOW_NAN,
    Kind,
    Limits,
    Message,
    RejectCounter,
    WireError,
    decode,
    encode,
)

CFG = "0123456789abcdef"


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def make_segment(rows: int = 5, num_actions: int = 4, pixels: bool = True, ends: bool = True,
                 terminated: bool = False, seed: int = 0) -> Segment:
    rng = np.random.default_rng(seed)
    if pixels:
        obs = rng.integers(0, 256, size=(rows, 8, 8, 3), dtype=np.uint8)
    else:
        obs = rng.standard_normal((rows, 6)).astype(np.float32)
    actions = rng.integers(0, num_actions, size=rows).astype(np.int64)
    rewards = rng.standard_normal(rows).astype(np.float32)
    policies = rng.random((rows, num_actions)).astype(np.float32)
    policies /= policies.sum(axis=1, keepdims=True)
    root_values = rng.standard_normal(rows).astype(np.float32)
    root_values[0] = np.nan  # a row played without search
    if ends:
        actions[-1] = -1
        rewards[-1] = 0.0
    return Segment(actor_run_id="a1b2c3", seq=7, episode_id=2, start_step=40, weights_version=3,
                   obs=obs, actions=actions, rewards=rewards, policies=policies,
                   root_values=root_values, ends_episode=ends, terminated=terminated)


def raw_segment_frames(seg: Segment, **changes) -> list:
    """SEGMENT frames built without `segment_to_frames`'s validation, to test the receiver."""
    seg = dataclasses.replace(seg, **changes)
    return encode(Kind.SEGMENT, run_id=seg.actor_run_id, seq=seg.seq, config_hash=CFG,
                  weights_version=seg.weights_version,
                  meta={"episode_id": seg.episode_id, "start_step": seg.start_step,
                        "ends_episode": seg.ends_episode, "terminated": seg.terminated},
                  arrays={"obs": seg.obs, "actions": seg.actions, "rewards": seg.rewards,
                          "policies": seg.policies, "root_values": seg.root_values})


def header_of(frames) -> dict:
    return msgpack.unpackb(bytes(frames[0]), raw=False)


def with_header(frames, **changes) -> list:
    h = header_of(frames)
    h.update(changes)
    return [msgpack.packb(h, use_bin_type=True), *frames[1:]]


def refused(frames, code: str, **kwargs) -> WireError:
    with pytest.raises(WireError) as info:
        decode(frames, **kwargs)
    assert info.value.code == code, str(info.value)
    return info.value


def simple(**arrays) -> list:
    return encode(Kind.BATCH, arrays=arrays or {"x": np.arange(6, dtype=np.float32)})


# One valid example of every kind.
def all_kind_examples() -> dict[Kind, list]:
    seg = make_segment()
    return {
        Kind.HELLO: wire.hello_frames("actor", "a1b2c3", CFG),
        Kind.HELLO_OK: encode(Kind.HELLO_OK, config_hash=CFG),
        Kind.SEGMENT: wire.segment_to_frames(seg, CFG),
        Kind.ACK: wire.ack_frames([5, 6, 7], duplicates=True, run_id="a1b2c3"),
        Kind.SAMPLE: wire.sample_frames(32, seq=4, config_hash=CFG),
        Kind.BATCH: wire.batch_to_frames({"obs": np.zeros((2, 3, 8, 8, 3), np.uint8),
                                          "mask": np.array([True, False])},
                                         {"sampled_at": 12.5}, seq=4),
        Kind.PRIORITIES: wire.priorities_to_frames(np.array([1, 5, 9]), np.array([0.5, 1, 2])),
        Kind.TARGETS: wire.targets_to_frames(np.array([1, 5]), np.array([0.5, 2.0]),
                                             np.array([[0.25, 0.75], [1.0, 0.0]]), seq=9),
        Kind.WEIGHTS_ANNOUNCE: wire.weights_announce_frames(11, CFG),
        Kind.WEIGHTS_REQUEST: wire.weights_request_frames(-1, "a1b2c3", CFG),
        Kind.WEIGHTS: wire.weights_to_frames(11, {"enc.w": np.ones((3, 2), np.float32),
                                                  "bn.num_batches_tracked": np.array(5)}, CFG),
        Kind.STATS_REQUEST: encode(Kind.STATS_REQUEST),
        Kind.STATS: wire.stats_frames({"replay/size": 100, "replay/insert_wait_frac": 0.25}),
        Kind.HEARTBEAT: encode(Kind.HEARTBEAT, run_id="a1b2c3"),
        Kind.ERROR: wire.error_frames("bad_kind", "unknown message kind 99"),
    }


# ----------------------------------------------------------------------------------------------
# Round trips
# ----------------------------------------------------------------------------------------------


def test_every_kind_has_an_example_and_round_trips():
    examples = all_kind_examples()
    assert set(examples) == set(Kind)
    for kind, frames in examples.items():
        allow = SEGMENT_ALLOW_NAN if kind is Kind.SEGMENT else frozenset()
        msg = decode(frames, expect={kind}, allow_nan=allow)
        assert isinstance(msg, Message) and msg.kind is kind
        # What arrives as bytes (a socket copies) decodes the same.
        again = decode([bytes(f) for f in frames], allow_nan=allow)
        assert again.meta == msg.meta and again.arrays.keys() == msg.arrays.keys()
        for name in msg.arrays:
            np.testing.assert_array_equal(again.arrays[name], msg.arrays[name])


def test_header_fields_round_trip():
    frames = encode(Kind.HEARTBEAT, run_id="r" * 32, seq=2**40, config_hash=CFG,
                    weights_version=9, meta={"a": [1, 2.5, "x", None, True], "b": "y"})
    msg = decode(frames)
    assert (msg.run_id, msg.seq, msg.config_hash, msg.weights_version) == ("r" * 32, 2**40, CFG, 9)
    assert msg.meta == {"a": [1, 2.5, "x", None, True], "b": "y"}


def test_typed_payload_round_trips():
    ex = all_kind_examples()
    assert wire.ack_from_message(decode(ex[Kind.ACK])) == ([5, 6, 7], True)
    idx, pri = wire.priorities_from_message(decode(ex[Kind.PRIORITIES]))
    assert idx.dtype == np.int64 and pri.dtype == np.float32
    np.testing.assert_array_equal(idx, [1, 5, 9])
    np.testing.assert_array_equal(pri, [0.5, 1, 2])
    version, state = wire.weights_from_message(decode(ex[Kind.WEIGHTS]))
    assert version == 11 and state["enc.w"].dtype == np.float32
    assert state["bn.num_batches_tracked"].dtype == np.int64 and state["bn.num_batches_tracked"] == 5
    arrays, meta = wire.batch_from_message(decode(ex[Kind.BATCH]))
    assert arrays["mask"].dtype == np.bool_ and meta == {"sampled_at": 12.5}
    err = decode(ex[Kind.ERROR])
    assert err.meta == {"code": "bad_kind", "text": "unknown message kind 99"}
    assert decode(ex[Kind.HELLO]).meta["role"] == "actor"
    assert decode(ex[Kind.WEIGHTS_REQUEST]).meta["have_version"] == -1
    assert decode(ex[Kind.WEIGHTS_ANNOUNCE]).weights_version == 11


def test_all_whitelisted_dtypes_round_trip_including_empty_and_scalar():
    arrays = {}
    for i, dt in enumerate(["uint8", "int8", "int16", "int32", "int64", "uint16", "uint32",
                            "float16", "float32", "float64", "bool"]):
        arrays[f"a{i}"] = (np.arange(12) % 2).astype(dt).reshape(3, 4)
    arrays["empty"] = np.zeros((0, 5), np.float32)
    arrays["scalar"] = np.array(3.5, np.float64)
    arrays["big_endian"] = np.arange(4, dtype=">i4")  # sent little-endian
    arrays["strided"] = np.arange(20, dtype=np.int32)[::2]  # made contiguous
    msg = decode(encode(Kind.BATCH, arrays=arrays))
    for name, arr in arrays.items():
        np.testing.assert_array_equal(msg.arrays[name], arr)
        assert msg.arrays[name].shape == arr.shape
    assert msg.arrays["big_endian"].dtype.str == "<i4"


def test_decode_is_zero_copy_and_read_only():
    x = np.arange(1000, dtype=np.float32).reshape(10, 100)
    frames = encode(Kind.BATCH, arrays={"x": x})
    msg = decode(frames)
    assert np.shares_memory(msg.arrays["x"], x)
    assert not msg.arrays["x"].flags.writeable
    with pytest.raises(ValueError):
        msg.arrays["x"][0, 0] = 1.0
    # Writable buffers (bytearray) still give read-only views.
    msg2 = decode([frames[0], bytearray(frames[1])])
    assert not msg2.arrays["x"].flags.writeable


def test_zmq_frames_decode():
    zmq = pytest.importorskip("zmq")  # only to build Frame objects; no sockets
    frames = wire.segment_to_frames(make_segment(), CFG)
    seg = wire.decode_segment([zmq.Frame(bytes(f)) for f in frames])
    np.testing.assert_array_equal(seg.obs, make_segment().obs)


# ----------------------------------------------------------------------------------------------
# Refusals
# ----------------------------------------------------------------------------------------------


def test_wrong_version_names_both_versions():
    err = refused(with_header(simple(), v=PROTOCOL_VERSION + 1), "bad_version")
    assert f"version {PROTOCOL_VERSION}" in str(err) and f"version {PROTOCOL_VERSION + 1}" in str(err)


@pytest.mark.parametrize("kind", [0, 16, 99, -1, "SEGMENT", 3.0, True, None])
def test_unknown_kind(kind):
    refused(with_header(simple(), k=kind), "bad_kind")


def test_unexpected_kind():
    frames = wire.hello_frames("actor", "r", CFG)
    refused(frames, "unexpected_kind", expect={Kind.SEGMENT, Kind.HEARTBEAT})
    assert decode(frames, expect={Kind.HELLO}).kind is Kind.HELLO


@pytest.mark.parametrize("dtype", ["O", "|O", "<O", "object", ">f4", "float32", "<f4 ", "<U4",
                                   "|V8", "<c8", "<u8", "<M8[s]", "", 5, None])
def test_bad_dtype_strings(dtype):
    frames = simple()
    h = header_of(frames)
    h["arrays"][0][1] = dtype
    refused([msgpack.packb(h), frames[1]], "bad_dtype")


@pytest.mark.parametrize("array", [np.array([{"a": 1}], dtype=object), np.array(["s"]),
                                   np.zeros(2, np.complex64), np.zeros(2, np.uint64),
                                   np.zeros(2, dtype=[("a", "<i4")])])
def test_encode_refuses_dtypes_outside_the_whitelist(array):
    with pytest.raises(WireError) as info:
        encode(Kind.BATCH, arrays={"x": array})
    assert info.value.code == "bad_dtype"


@pytest.mark.parametrize("shape", [[5], [7], [2, 4], [-6], [6.0], [True, 6], "6", None, [2**63]])
def test_bad_shapes(shape):
    frames = simple()
    h = header_of(frames)
    h["arrays"][0][2] = shape
    refused([msgpack.packb(h), frames[1]], "bad_shape")


def test_shape_and_frame_length_must_agree():
    frames = simple()
    refused([frames[0], bytes(frames[1])[:-1]], "bad_shape")  # truncated frame
    refused([frames[0], bytes(frames[1]) + b"\0"], "bad_shape")  # one byte too many


def test_too_many_dims():
    frames = encode(Kind.BATCH, arrays={"x": np.zeros((1,) * 9, np.uint8)})
    refused(frames, "bad_shape")
    assert decode(frames, Limits(max_ndim=9)).arrays["x"].ndim == 9


def test_frame_count_mismatch():
    frames = simple()
    refused(frames[:1], "frame_count")
    refused([*frames, b"extra"], "frame_count")
    refused([], "frame_count")


def test_nan_and_inf_refused():
    for bad in (np.nan, np.inf, -np.inf):
        for dt in (np.float16, np.float32, np.float64):
            x = np.ones(4, dt)
            x[2] = bad
            refused(encode(Kind.BATCH, arrays={"x": x}), "not_finite")
    x = np.array([1.0, np.nan], np.float32)
    assert np.isnan(decode(encode(Kind.BATCH, arrays={"x": x}), allow_nan={"x"}).arrays["x"][1])
    y = np.array([1.0, np.inf], np.float32)
    refused(encode(Kind.BATCH, arrays={"y": y}), "not_finite", allow_nan={"y"})  # NaN only


def test_bool_arrays_hold_only_zero_and_one():
    frames = encode(Kind.BATCH, arrays={"m": np.array([True, False])})
    refused([frames[0], b"\x01\x02"], "bad_value")


def test_size_limits():
    frames = encode(Kind.BATCH, arrays={"a": np.zeros(1000, np.uint8), "b": np.zeros(1000, np.uint8)})
    assert decode(frames, Limits(max_frame_bytes=1000, max_total_bytes=4000)).arrays
    refused(frames, "too_large", limits=Limits(max_frame_bytes=999))
    refused(frames, "too_large", limits=Limits(max_total_bytes=2000))
    refused(frames, "too_large", limits=Limits(max_frames=2))
    refused(frames, "too_large", limits=Limits(max_header_bytes=10))
    many = encode(Kind.BATCH, arrays={f"x{i}": np.zeros(1, np.uint8) for i in range(40)})
    refused(many, "too_large", limits=Limits(max_frames=40))
    # The header's own array list is held to the same limit, even with frames missing.
    refused(many[:3], "too_large", limits=Limits(max_frames=40))
    # A huge header never gets to msgpack.
    refused([b"\x00" * (DEFAULT_LIMITS.max_header_bytes + 1)], "too_large")


def test_msgpack_ext_types_refused():
    h = header_of(simple())
    h["meta"] = {"x": msgpack.ExtType(42, b"payload")}
    refused([msgpack.packb(h), simple()[1]], "bad_header")
    h["meta"] = {"t": msgpack.Timestamp(1)}  # the built-in ext type -1
    refused([msgpack.packb(h), simple()[1]], "bad_header")
    h["meta"] = {"b": b"bytes"}  # bin types are not used in headers either
    refused([msgpack.packb(h, use_bin_type=True), simple()[1]], "bad_header")


@pytest.mark.parametrize("header", [[1, 2, 3], 5, "header", None, True, 1.5, {1: 2}])
def test_non_map_header(header):
    refused([msgpack.packb(header, strict_types=False)], "bad_header")


def test_random_bytes_and_broken_msgpack():
    rng = np.random.default_rng(1)
    for _ in range(200):
        blob = rng.integers(0, 256, size=int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        with pytest.raises(WireError):
            decode([blob])
    packed = bytes(simple()[0])
    refused([packed[:-3], simple()[1]], "bad_header")  # truncated header
    refused([packed + b"\x00", simple()[1]], "bad_header")  # trailing bytes
    refused([b"\xc1"], "bad_header")  # a reserved msgpack byte
    refused([b"\x91" * 5000], "bad_header")  # deeply nested arrays


def test_frames_that_are_not_bytes():
    refused([simple()[0], "a string"], "bad_frame")
    refused([simple()[0], 12], "bad_frame")
    refused(b"not a list", "bad_frame")


@pytest.mark.parametrize("changes", [
    {"run": 5}, {"run": "x" * 200}, {"cfg": None}, {"seq": -1}, {"seq": "3"}, {"seq": True},
    {"wv": -2}, {"wv": 1.0}, {"meta": []}, {"arrays": {}}, {"arrays": [["x", "<f4"]]},
    {"arrays": [["", "<f4", [6]]]}, {"arrays": [[7, "<f4", [6]]]}, {"extra": 1},
])
def test_header_key_types(changes):
    with pytest.raises(WireError) as info:
        decode(with_header(simple(), **changes))
    assert info.value.code in {"bad_header", "bad_meta"}


def test_missing_header_key():
    h = header_of(simple())
    del h["seq"]
    refused([msgpack.packb(h), simple()[1]], "bad_header")


def test_duplicate_array_names():
    frames = simple()
    h = header_of(frames)
    h["arrays"] = h["arrays"] * 2
    refused([msgpack.packb(h), frames[1], frames[1]], "bad_header")


@pytest.mark.parametrize("meta", [{"x": {"nested": 1}}, {"x": [[1]]}, {"x": float("nan")},
                                  {"x": float("inf")}, {"x": 2**63}, {"": 1}])
def test_bad_meta_values(meta):
    refused(with_header(encode(Kind.HEARTBEAT), meta=meta), "bad_meta")
    with pytest.raises(WireError):
        encode(Kind.HEARTBEAT, meta=meta)


@pytest.mark.parametrize("kind,meta", [
    (Kind.HELLO, {}), (Kind.HELLO, {"role": 1}), (Kind.ACK, {"acked": [1]}),
    (Kind.ACK, {"acked": [1.5], "duplicates": False}), (Kind.SAMPLE, {"batch_size": "32"}),
    (Kind.WEIGHTS_REQUEST, {"have_version": True}), (Kind.ERROR, {"code": "x"}),
    (Kind.STATS, {"x": "text"}), (Kind.SEGMENT, {"episode_id": 1}),
])
def test_kind_meta_schema(kind, meta):
    frames = with_header(encode(Kind.HEARTBEAT), k=int(kind), meta=meta)
    refused(frames, "bad_meta")
    with pytest.raises(WireError):
        encode(kind, meta=meta)


# ----------------------------------------------------------------------------------------------
# Config-hash handshake
# ----------------------------------------------------------------------------------------------


def test_config_hash_mismatch_names_both_hashes():
    with pytest.raises(WireError) as info:
        wire.check_config_hash("aaaa1111", "bbbb2222")
    assert info.value.code == "config_mismatch"
    assert "aaaa1111" in str(info.value) and "bbbb2222" in str(info.value)
    wire.check_config_hash(CFG, CFG)
    err = refused(wire.hello_frames("actor", "r", "bbbb2222"), "config_mismatch", config_hash=CFG)
    assert CFG in str(err) and "bbbb2222" in str(err)
    assert decode(wire.hello_frames("actor", "r", CFG), config_hash=CFG).config_hash == CFG


def test_error_frames_carry_a_refusal():
    err = WireError("bad_dtype", "array 'x': dtype '|O'")
    msg = decode(wire.error_frames_for(err, seq=3))
    assert msg.kind is Kind.ERROR and msg.seq == 3
    assert msg.meta == {"code": "bad_dtype", "text": "array 'x': dtype '|O'"}
    long = decode(wire.error_frames("x", "y" * 10_000))
    assert len(long.meta["text"]) < 10_000
    with pytest.raises(ValueError):
        WireError("no_such_code", "codes are a closed set")


def test_reject_counter_counts_keeps_and_logs(caplog):
    counter = RejectCounter("replay", keep=3, log_first=2, log_every=10)
    with caplog.at_level(logging.WARNING, logger="shared.wire"):
        for i in range(25):
            try:
                decode([b"\xc1"])
            except WireError as e:
                counter.reject(e, peer=f"peer{i}")
        counter.reject(WireError("config_mismatch", "hashes differ"))
    assert counter.counts == {"bad_header": 25, "config_mismatch": 1}
    assert counter.total == 26
    assert len(counter.recent) == 3 and counter.recent[-1][0] == "config_mismatch"
    assert counter.snapshot("replay/") == {"replay/rejected/bad_header": 25,
                                          "replay/rejected/config_mismatch": 1,
                                          "replay/rejected/total": 26}
    # 2 first + the 10th and 20th bad_header, and the first config_mismatch.
    assert len(caplog.records) == 5


def test_stats_frames_take_numpy_numbers_and_drop_nan():
    msg = decode(wire.stats_frames({"a": np.float32(1.5), "b": np.int64(3), "c": float("nan")}))
    assert msg.meta == {"a": 1.5, "b": 3}
    with pytest.raises(WireError):
        wire.stats_frames({"a": "text"})


def test_payload_refusals():
    with pytest.raises(WireError):
        wire.weights_to_frames(-1, {"w": np.ones(2, np.float32)}, CFG)
    with pytest.raises(WireError):
        wire.weights_to_frames(1, {"w": np.ones(2, np.float64)}, CFG)
    with pytest.raises(WireError):
        wire.weights_to_frames(1, {}, CFG)
    bad_w = encode(Kind.WEIGHTS, weights_version=1, arrays={"w": np.ones(2, np.float16)})
    with pytest.raises(WireError) as info:
        wire.weights_from_message(decode(bad_w))
    assert info.value.code == "bad_payload"
    bad_p = encode(Kind.PRIORITIES, arrays={"indices": np.array([1, 2]),
                                            "priorities": np.array([1.0], np.float32)})
    with pytest.raises(WireError):
        wire.priorities_from_message(decode(bad_p))
    with pytest.raises(WireError):
        wire.priorities_to_frames(np.array([-1]), np.array([1.0]))
    with pytest.raises(WireError):
        wire.sample_frames(0)
    with pytest.raises(WireError) as info:
        wire.weights_from_message(decode(wire.sample_frames(4)))
    assert info.value.code == "unexpected_kind"


# ----------------------------------------------------------------------------------------------
# Segments
# ----------------------------------------------------------------------------------------------


def assert_segments_equal(a: Segment, b: Segment) -> None:
    for f in dataclasses.fields(Segment):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)  # NaN == NaN here
        else:
            assert x == y, f.name


@pytest.mark.parametrize("pixels", [True, False])
@pytest.mark.parametrize("ends,terminated", [(True, True), (True, False), (False, False)])
def test_segment_round_trip(pixels, ends, terminated):
    seg = make_segment(pixels=pixels, ends=ends, terminated=terminated)
    frames = wire.segment_to_frames(seg, CFG)
    got = wire.decode_segment([bytes(f) for f in frames], config_hash=CFG,
                              expected_obs_shape=seg.obs.shape[1:], expected_num_actions=4)
    assert_segments_equal(seg, got)
    assert np.isnan(got.root_values[0])
    assert got.num_transitions == seg.num_transitions


def test_single_row_final_segment():
    seg = make_segment(rows=1, ends=True, terminated=True)
    assert wire.decode_segment(wire.segment_to_frames(seg, CFG)).num_transitions == 0


def test_segment_nan_only_in_root_values():
    seg = make_segment()
    frames = wire.segment_to_frames(seg, CFG)
    refused(frames, "not_finite")  # without the exemption, NaN root values are refused too
    rewards = seg.rewards.copy()
    rewards[1] = np.nan
    with pytest.raises(WireError) as info:
        wire.decode_segment(raw_segment_frames(seg, rewards=rewards))
    assert info.value.code == "not_finite"
    policies = seg.policies.copy()
    policies[0, 0] = np.nan
    with pytest.raises(WireError):
        wire.decode_segment(raw_segment_frames(seg, policies=policies))
    root = seg.root_values.copy()
    root[1] = np.inf
    with pytest.raises(WireError) as info:
        wire.decode_segment(raw_segment_frames(seg, root_values=root))
    assert info.value.code == "not_finite"


def _policies(seg: Segment, **kw) -> np.ndarray:
    p = seg.policies.copy()
    for (r, c), v in kw.get("set", {}).items():
        p[r, c] = v
    return p


SEG = make_segment()
SEGMENT_BREAKS = {
    "rows differ": (dict(rewards=SEG.rewards[:-1]), "bad_shape"),
    "no rows": (dict(obs=SEG.obs[:0], actions=SEG.actions[:0], rewards=SEG.rewards[:0],
                     policies=SEG.policies[:0], root_values=SEG.root_values[:0]), "bad_shape"),
    "pixel obs with 4 channels": (dict(obs=np.zeros((5, 8, 8, 4), np.uint8)), "bad_shape"),
    "pixel obs 3 dims": (dict(obs=np.zeros((5, 8, 24), np.uint8)), "bad_shape"),
    "state obs float64": (dict(obs=np.zeros((5, 6), np.float64)), "bad_dtype"),
    "state obs 3 dims": (dict(obs=np.zeros((5, 6, 1), np.float32)), "bad_shape"),
    "obs int16": (dict(obs=np.zeros((5, 6), np.int16)), "bad_dtype"),
    "actions int32": (dict(actions=SEG.actions.astype(np.int32)), "bad_dtype"),
    "rewards float64": (dict(rewards=SEG.rewards.astype(np.float64)), "bad_dtype"),
    "policies 1 dim": (dict(policies=SEG.policies[:, 0].copy()), "bad_shape"),
    "action too large": (dict(actions=np.array([0, 4, 1, 2, -1], np.int64)), "bad_segment"),
    "action below -1": (dict(actions=np.array([0, -2, 1, 2, -1], np.int64)), "bad_segment"),
    "-1 before the last row": (dict(actions=np.array([0, -1, 1, 2, -1], np.int64)), "bad_segment"),
    "ends without -1": (dict(actions=np.array([0, 1, 1, 2, 3], np.int64)), "bad_segment"),
    "-1 without ends": (dict(ends_episode=False), "bad_segment"),
    "terminated without ends": (dict(ends_episode=False, terminated=True,
                                     actions=np.array([0, 1, 1, 2, 3], np.int64)), "bad_segment"),
    "negative policy": (dict(policies=_policies(SEG, set={(0, 0): -0.1})), "bad_segment"),
    "policy sums to 2": (dict(policies=SEG.policies * 2), "bad_segment"),
    "empty run id": (dict(actor_run_id=""), "bad_segment"),
    "weights version -2": (dict(weights_version=-2), "bad_header"),
}


@pytest.mark.parametrize("case", sorted(SEGMENT_BREAKS))
def test_segment_invariants_refused(case):
    changes, code = SEGMENT_BREAKS[case]
    try:
        frames = raw_segment_frames(SEG, **changes)
    except WireError as e:  # the header itself cannot be built
        assert e.code == code
        return
    with pytest.raises(WireError) as info:
        wire.decode_segment(frames)
    assert info.value.code == code, str(info.value)
    with pytest.raises(WireError):  # and the sender refuses to send it in the first place
        wire.segment_to_frames(dataclasses.replace(SEG, **changes), CFG)


def test_segment_policy_of_final_row_need_not_sum_to_one():
    policies = SEG.policies.copy()
    policies[-1] = 0.0
    assert wire.decode_segment(raw_segment_frames(SEG, policies=policies)).ends_episode


def test_segment_from_another_env_refused():
    frames = wire.segment_to_frames(SEG, CFG)
    with pytest.raises(WireError) as info:
        wire.decode_segment(frames, expected_obs_shape=(64, 64, 3))
    assert info.value.code == "bad_shape" and "[64, 64, 3]" in str(info.value)
    with pytest.raises(WireError) as info:
        wire.decode_segment(frames, expected_num_actions=5)
    assert info.value.code == "bad_shape"


def test_segment_arrays_missing_or_extra():
    h = header_of(wire.segment_to_frames(SEG, CFG))
    frames = wire.segment_to_frames(SEG, CFG)
    h["arrays"] = h["arrays"][:-1]
    with pytest.raises(WireError) as info:
        wire.decode_segment([msgpack.packb(h), *frames[1:-1]])
    assert info.value.code == "bad_segment"
    extra = encode(Kind.SEGMENT, run_id="r", meta=header_of(frames)["meta"],
                   arrays={"obs": SEG.obs, "actions": SEG.actions, "rewards": SEG.rewards,
                           "policies": SEG.policies, "root_values": SEG.root_values,
                           "extra": np.zeros(5, np.float32)})
    with pytest.raises(WireError):
        wire.decode_segment(extra)
    with pytest.raises(WireError) as info:
        wire.segment_from_message(decode(wire.sample_frames(3)))
    assert info.value.code == "unexpected_kind"


# Humanoid's sampled grid at env.bins=5: 5^17 joint actions, indices past int32 and uint32,
# policy rows of 17 x 5 per-actuator marginals
BIG_A, BIG_W = 5**17, 17 * 5
BIG_ACTIONS = np.array([BIG_A - 1, 2**31, 2**32 + 7, 2**31 - 1, -1], np.int64)


def big_segment(actions: np.ndarray = BIG_ACTIONS) -> Segment:
    seg = make_segment(rows=actions.shape[0], num_actions=BIG_W, pixels=False,
                       ends=bool(actions[-1] == -1))
    return dataclasses.replace(seg, actions=actions)


def test_joint_indices_past_32_bits_round_trip_on_both_decoders():
    seg = big_segment()
    expect = dict(expected_num_actions=BIG_A, expected_policy_width=BIG_W)
    frames = wire.segment_to_frames(seg, CFG, num_actions=BIG_A)
    slow = wire.decode_segment([bytes(f) for f in frames], config_hash=CFG, **expect)
    fast = wire.SegmentDecoder(config_hash=CFG, **expect).try_decode(frames)
    assert fast is not None
    for got in (slow, fast.segment):
        assert_segments_equal(seg, got)
        assert got.actions.dtype == np.int64 and got.actions.tolist() == BIG_ACTIONS.tolist()
    # an index of A or more is still refused, by the sender and by both decoders
    for past in (BIG_A, 2**62, 2**63 - 1):
        bad = big_segment(np.array([0, past, 1, 2, -1], np.int64))
        with pytest.raises(WireError, match="actions must be in"):
            wire.segment_to_frames(bad, CFG, num_actions=BIG_A)
        raw = raw_segment_frames(bad)
        with pytest.raises(WireError, match="actions must be in") as info:
            wire.decode_segment(raw, config_hash=CFG, **expect)
        assert info.value.code == "bad_segment"
        assert wire.SegmentDecoder(config_hash=CFG, **expect).try_decode(raw) is None


def version_1_frames(seg: Segment) -> list:
    """A SEGMENT as a protocol-version-1 sender wrote it (what old replay logs hold)."""
    return with_header(raw_segment_frames(seg, actions=seg.actions.astype(np.int32)), v=1)


def test_version_1_segments_are_refused_and_upgrade_to_int64_actions():
    old = version_1_frames(SEG)
    assert header_of(old)["arrays"][1][:2] == ["actions", "<i4"]
    err = refused(old, "bad_version")
    assert f"version {PROTOCOL_VERSION}" in str(err) and "version 1" in str(err)
    assert wire.SegmentDecoder(config_hash=CFG).try_decode(old) is None
    up = wire.upgrade_v1_segment(old)
    assert up is not None and header_of(up)["v"] == PROTOCOL_VERSION
    got = wire.decode_segment(up, config_hash=CFG)
    assert_segments_equal(SEG, got)  # int64 actions, every other array as it was
    assert wire.SegmentDecoder(config_hash=CFG).try_decode(up) is not None
    # nothing else is rewritten: this version's segments, other kinds, odd frames
    assert wire.upgrade_v1_segment(wire.segment_to_frames(SEG, CFG)) is None
    assert wire.upgrade_v1_segment(with_header(simple(), v=1)) is None
    assert wire.upgrade_v1_segment(with_header(raw_segment_frames(SEG), v=1)) is None  # <i8
    assert wire.upgrade_v1_segment([b"\xc1", *old[1:]]) is None
    assert wire.upgrade_v1_segment(old[:-1]) is None
    assert wire.upgrade_v1_segment(with_header(old, v=True)) is None  # True == 1, not an int
    # an upgraded segment is still checked like any other
    bad = version_1_frames(dataclasses.replace(SEG, actions=np.array([0, 9, 1, 2, -1])))
    with pytest.raises(WireError, match="actions must be in"):
        wire.decode_segment(wire.upgrade_v1_segment(bad), expected_num_actions=4)


# ----------------------------------------------------------------------------------------------
# No pickle, no zmq
# ----------------------------------------------------------------------------------------------


def test_module_imports_neither_pickle_nor_zmq():
    imported = set()
    nodes = [n for path in sorted(Path(wire.__file__).parent.glob("*.py"))
             for n in ast.walk(ast.parse(path.read_text()))]
    for node in nodes:
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert not imported & {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "marshal",
                           "msgpack_numpy", "zmq"}, imported


# ----------------------------------------------------------------------------------------------
# Fuzz
# ----------------------------------------------------------------------------------------------

TEMPLATES = [[bytes(f) for f in frames] for frames in all_kind_examples().values()]


def decode_fully(frames) -> None:
    """decode plus the typed parser of the kind: returns, or raises WireError only."""
    msg = decode(frames, allow_nan=SEGMENT_ALLOW_NAN)
    assert isinstance(msg, Message) and isinstance(msg.kind, Kind)
    for arr in msg.arrays.values():
        assert isinstance(arr, np.ndarray) and not arr.flags.writeable
    parsers = {Kind.SEGMENT: wire.segment_from_message, Kind.WEIGHTS: wire.weights_from_message,
               Kind.PRIORITIES: wire.priorities_from_message, Kind.ACK: wire.ack_from_message,
               Kind.BATCH: wire.batch_from_message}
    if msg.kind in parsers:
        parsers[msg.kind](msg)


def check_only_wire_errors(frames) -> None:
    try:
        decode_fully(frames)
    except WireError as e:
        assert e.code in wire.CODES
    # The decoder keeps no state: a valid message still decodes after any input.
    assert decode(TEMPLATES[2], allow_nan=SEGMENT_ALLOW_NAN).kind is Kind.SEGMENT


@st.composite
def mutated_messages(draw):
    frames = [bytearray(f) for f in draw(st.sampled_from(TEMPLATES))]
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "truncate", "extend", "add", "drop", "swap", "byte"]))
        i = draw(st.integers(0, len(frames) - 1)) if frames else 0
        if op == "flip" and frames and frames[i]:
            pos = draw(st.integers(0, len(frames[i]) - 1))
            frames[i][pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and frames and frames[i]:
            pos = draw(st.integers(0, len(frames[i]) - 1))
            frames[i][pos] = draw(st.integers(0, 255))
        elif op == "truncate" and frames:
            frames[i] = frames[i][: draw(st.integers(0, len(frames[i])))]
        elif op == "extend" and frames:
            frames[i] += draw(st.binary(max_size=16))
        elif op == "add":
            frames.insert(draw(st.integers(0, len(frames))), bytearray(draw(st.binary(max_size=64))))
        elif op == "drop" and frames:
            del frames[i]
        elif op == "swap" and len(frames) > 1:
            j = draw(st.integers(0, len(frames) - 1))
            frames[i], frames[j] = frames[j], frames[i]
    return [bytes(f) for f in frames]


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=8) | st.binary(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)


@st.composite
def forged_headers(draw):
    """A valid header with some fields replaced by arbitrary msgpack values."""
    frames = draw(st.sampled_from(TEMPLATES))
    h = header_of(frames)
    for key in draw(st.lists(st.sampled_from(sorted(h) + ["zz"]), min_size=1, max_size=3)):
        h[key] = draw(msgpack_values)
    if h.get("arrays") and isinstance(h["arrays"], list) and draw(st.booleans()):
        spec = draw(st.lists(st.one_of(msgpack_values, st.sampled_from(["<f4", "|u1", "<i4"])),
                             min_size=0, max_size=4))
        h["arrays"][draw(st.integers(0, len(h["arrays"]) - 1))] = spec
    packed = msgpack.packb(h, use_bin_type=True)
    return [packed, *frames[1:]]


FUZZ = settings(max_examples=3000, deadline=None, suppress_health_check=list(HealthCheck))


@FUZZ
@given(st.one_of(
    mutated_messages(),
    st.lists(st.binary(max_size=64), max_size=6),
    st.lists(msgpack_values.map(lambda v: msgpack.packb(v, use_bin_type=True)), min_size=1,
             max_size=3),
))
def test_fuzz_decode_raises_only_wire_errors(frames):
    check_only_wire_errors(frames)


@settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck))
@given(forged_headers())
def test_fuzz_forged_headers_raise_only_wire_errors(frames):
    check_only_wire_errors(frames)


@pytest.mark.parametrize("arrays,text", [
    ({"indices": np.array([1, 2]), "root_values": np.zeros(2, np.float32)}, "needs arrays"),
    ({"indices": np.array([1, 2]), "root_values": np.zeros(3, np.float32),
      "policies": np.full((2, 2), 0.5, np.float32)}, "do not match"),
    ({"indices": np.array([-1, 2]), "root_values": np.zeros(2, np.float32),
      "policies": np.full((2, 2), 0.5, np.float32)}, "negative index"),
    ({"indices": np.array([1, 2]), "root_values": np.array([0, np.nan], np.float32),
      "policies": np.full((2, 2), 0.5, np.float32)}, "finite"),
    ({"indices": np.array([1, 2]), "root_values": np.zeros(2, np.float32),
      "policies": np.full((2, 2), 0.3, np.float32)}, "sum to 1"),
])
def test_targets_refuses_malformed_payloads(arrays, text):
    frames = encode(Kind.TARGETS, config_hash=CFG, arrays=arrays)
    msg = wire.decode(frames, expect={Kind.TARGETS}, allow_nan=wire.SEGMENT_ALLOW_NAN)
    with pytest.raises(WireError, match=text) as e:
        wire.targets_from_message(msg)
    assert e.value.code == "bad_payload"
