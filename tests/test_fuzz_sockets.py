"""Each bound socket under thousands of malformed multipart messages: the replay's ROUTER and the
learner's weights ROUTER, through real sockets on 127.0.0.1.

Messages are valid ones broken at random, one way each (random bytes, a truncated or grown frame,
a torn header, another protocol version or kind, a dtype outside the whitelist, a shape that does
not match its frame, NaN / inf, another config hash, missing or extra header keys, a meta value
of the wrong type, a frame too many or too few, a peer that never said HELLO). Every one must be
answered with an ERROR and counted by its code; the server stays up (its uptime goes on, its
thread alive) and a valid message afterwards is still accepted. The per-code counts are printed
(pytest -s). Seeded, so a failure repeats; the decoder alone is fuzzed with hypothesis in
tests/test_wire.py.
"""

from __future__ import annotations

import collections
import threading

import msgpack
import numpy as np
import zmq
from ports import free_port_pair

from shared import wire
from shared.config import apply_overrides, load_config
from shared.envs import make_spec
from shared.wire import Kind

N_MESSAGES = 2000


def _mutations(rng: np.random.Generator, header: dict, arrays: list[bytes], config_hash: str):
    """One malformed message (a list of byte frames) made from a valid header and its arrays,
    and what was done to it."""
    h = dict(header)
    frames = list(arrays)
    specs = [list(s) for s in h["arrays"]]
    i = int(rng.integers(len(frames))) if frames else 0
    what = ["random_bytes", "torn_header", "truncated_frame", "grown_frame", "version",
            "kind", "dtype", "shape", "not_finite", "config_hash", "header_keys", "meta_type",
            "frame_count"][int(rng.integers(13))]
    if what == "random_bytes":
        return what, [rng.bytes(int(rng.integers(0, 300))) for _ in range(rng.integers(1, 5))]
    if what == "torn_header":
        packed = msgpack.packb(h)
        return what, [packed[:int(rng.integers(0, len(packed)))], *frames]
    if what == "truncated_frame" and frames and len(frames[i]) > 1:
        frames[i] = frames[i][:int(rng.integers(0, len(frames[i])))]
    elif what in ("grown_frame", "truncated_frame") and frames:
        what = "grown_frame"
        frames[i] = frames[i] + rng.bytes(int(rng.integers(1, 64)))
    elif what == "version":
        h["v"] = int(rng.choice([0, wire.PROTOCOL_VERSION - 1, wire.PROTOCOL_VERSION + 1, 99, -1,
                                2**40]))
    elif what == "kind":
        h["k"] = int(rng.choice([0, 16, 99, -3, int(Kind.BATCH), int(Kind.ACK)]))
    elif what == "dtype" and specs:
        specs[i][1] = str(rng.choice(["|O", "<U8", "<c8", ">f4", "float32", "", "<f3"]))
        h["arrays"] = specs
    elif what == "shape" and specs:
        shape = list(specs[i][2]) or [1]
        shape[int(rng.integers(len(shape)))] += int(rng.integers(1, 5))
        specs[i][2] = shape
        h["arrays"] = specs
    elif what == "not_finite":
        bad = np.array([rng.choice([np.nan, np.inf, -np.inf])], np.float32).tobytes()
        h["arrays"] = [*specs, ["bad_float", "<f4", [4]]]
        frames = [*frames, bad * 4]
    elif what == "config_hash":
        h["cfg"] = config_hash[::-1] + "x"
    elif what == "header_keys":
        if rng.random() < 0.5:
            h.pop(str(rng.choice(sorted(h))))
        else:
            h["extra"] = 1
    elif what == "meta_type":
        h["meta"] = [[1, 2], "meta", {"k": {"nested": 1}}, {1: 2}, {}][int(rng.integers(5))]
    else:  # frame_count
        what = "frame_count"
        frames = frames[:-1] if frames and rng.random() < 0.5 else [*frames, b"\0" * 8]
    return what, [msgpack.packb(h, use_bin_type=True), *frames]


def _fuzz(sock: zmq.Socket, rng, header, arrays, config_hash, n: int) -> collections.Counter:
    """Send n malformed messages one at a time; every reply must be an ERROR. Returns the
    replies' codes."""
    codes: collections.Counter[str] = collections.Counter()
    for _ in range(n):
        what, frames = _mutations(rng, header, arrays, config_hash)
        sock.send_multipart(frames)
        assert sock.poll(10_000), f"no reply to a {what} message"
        reply = wire.decode(sock.recv_multipart())
        assert reply.kind is Kind.ERROR, (what, reply.kind, reply.meta)
        codes[reply.meta["code"]] += 1
    return codes


def make_segment(spec, run_id: str, seq: int, rows: int = 10):
    from shared.types import Segment

    rng = np.random.default_rng(seq)
    A = spec.num_actions
    pol = rng.random((rows, A)).astype(np.float32) + 0.1
    return Segment(actor_run_id=run_id, seq=seq, episode_id=0, start_step=seq * rows,
                   weights_version=-1,
                   obs=rng.integers(0, 256, size=(rows, *spec.frame_shape), dtype=np.uint8),
                   actions=rng.integers(0, A, size=rows).astype(np.int64),
                   rewards=rng.standard_normal(rows).astype(np.float32),
                   policies=pol / pol.sum(axis=1, keepdims=True),
                   root_values=rng.standard_normal(rows).astype(np.float32),
                   ends_episode=False, terminated=False)


def _dealer(address: str) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.DEALER)
    s.setsockopt(zmq.LINGER, 0)
    s.connect(address)
    return s


def _split(frames) -> tuple[dict, list[bytes]]:
    frames = [bytes(f) for f in frames]
    return msgpack.unpackb(frames[0]), frames[1:]


def test_replay_router_survives_malformed_messages(tmp_path):
    from replay.client import ReplayClient
    from replay.server import ReplayServer

    cfg = apply_overrides(load_config("smoke"), {"train.replay_capacity": 200})
    spec = make_spec(cfg.env)
    h = cfg.config_hash()
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path, fsync="none",
                       samples_per_insert=0, min_size_to_sample=1, stats_every_s=3600,
                       log=lambda s: None)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    thread.start()
    try:
        monitor = ReplayClient(srv.address, "monitor", h)
        up0 = monitor.stats()["replay/uptime_s"]
        raw = _dealer(srv.address)
        raw.send_multipart(wire.hello_frames("actor", "fuzz", h))
        assert raw.poll(10_000) and wire.decode(raw.recv_multipart()).kind is Kind.HELLO_OK
        header, arrays = _split(wire.segment_to_frames(make_segment(spec, "fuzz", 0), h))
        rng = np.random.default_rng(0)
        codes = _fuzz(raw, rng, header, arrays, h, N_MESSAGES)
        stranger = _dealer(srv.address)  # never said HELLO: a valid segment is still refused
        for seq in range(20):
            stranger.send_multipart(wire.segment_to_frames(make_segment(spec, "x", seq), h))
            assert stranger.poll(10_000)
            codes[wire.decode(stranger.recv_multipart()).meta["code"]] += 1

        raw.send_multipart(wire.segment_to_frames(make_segment(spec, "fuzz", 0), h))
        assert raw.poll(10_000)
        reply = wire.decode(raw.recv_multipart())
        assert reply.kind is Kind.ACK and reply.meta["acked"] == [0], reply.meta
        st = monitor.stats()
        assert thread.is_alive() and st["replay/uptime_s"] > up0
        assert st["replay/rejected/total"] == N_MESSAGES + 20 == sum(codes.values())
        for code, n in codes.items():
            assert st[f"replay/rejected/{code}"] == n, code
        assert st["replay/segments_stored"] == 1 and st["replay/internal_errors"] == 0
        print(f"\nreplay ROUTER: {sum(codes.values())} refused, by code {dict(sorted(codes.items()))}"
              f"; then a valid SEGMENT acked; uptime {up0:.1f} -> {st['replay/uptime_s']:.1f} s")
        for s in (raw, stranger):
            s.close()
        monitor.close()
    finally:
        srv.stop()
        thread.join(10)
        srv.close()


def test_weights_router_survives_malformed_messages():
    from shared.weights import WeightsServer

    h = "fuzz-config"
    port = free_port_pair()
    addr = f"tcp://127.0.0.1:{port}"
    srv = WeightsServer(addr, h)
    state = {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}
    try:
        srv.publish(3, state, learner_step=30)
        raw = _dealer(addr)
        # a request with an array, so that array mutations have something to break
        header, arrays = _split(wire.encode(Kind.WEIGHTS_REQUEST, run_id="fuzz", config_hash=h,
                                            meta={"have_version": -1},
                                            arrays={"x": np.ones(4, np.float32)}))
        rng = np.random.default_rng(1)
        codes = _fuzz(raw, rng, header, arrays, h, N_MESSAGES)
        raw.send_multipart(wire.weights_request_frames(-1, "fuzz", h))
        assert raw.poll(10_000)
        version, tensors = wire.weights_from_message(wire.decode(raw.recv_multipart()))
        assert version == 3 and np.array_equal(tensors["w"], state["w"])
        assert srv._thread.is_alive()
        assert srv.rejects.total == N_MESSAGES == sum(codes.values())
        assert dict(srv.rejects.counts) == dict(codes)
        print(f"\nweights ROUTER: {sum(codes.values())} refused, by code "
              f"{dict(sorted(codes.items()))}; then a valid WEIGHTS_REQUEST got version 3")
        raw.close()
    finally:
        srv.close()


