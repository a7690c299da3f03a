"""The replay server, its durable log and its rate limiter, through real sockets on 127.0.0.1.

Servers run in a thread of this process (bound to a free port) unless the test is about a process
dying: then `lucidzero replay` runs as a subprocess and is killed with SIGKILL. No timing is
asserted; timeouts only bound how long a broken server could hang a test.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from replay.client import ReplayClient, ReplayError
from replay.dedupe import SeqDedupe
from replay.limiter import RateLimiter, limiter_for
from replay.log import SegmentLog
from replay.server import ReplayServer
from shared import wire
from shared.config import apply_overrides, load_config, preset
from shared.envs import make_spec
from shared.types import Segment

ROOT = Path(__file__).resolve().parents[1]
ROWS = 20  # rows per test segment


@pytest.fixture(scope="module")
def cfg():
    # smoke: 32x32 pixels, 3 actions; a small ring so eviction is quick to reach
    return apply_overrides(load_config("smoke"), {"train.replay_capacity": 100})


@pytest.fixture(scope="module")
def spec(cfg):
    return make_spec(cfg.env)


def make_segment(spec, run_id: str, seq: int, *, episode: int = 0, start: int | None = None,
                 rows: int = ROWS, ends: bool = False, obs_shape=None, rewards=None) -> Segment:
    rng = np.random.default_rng(seq * 7919 + episode)
    A = spec.num_actions
    shape = obs_shape or spec.frame_shape
    if spec.obs_mode == "pixels":
        obs = rng.integers(0, 256, size=(rows, *shape), dtype=np.uint8)
    else:
        obs = rng.standard_normal((rows, *shape)).astype(np.float32)
    actions = rng.integers(0, A, size=rows).astype(np.int64)
    if ends:
        actions[-1] = -1
    policies = rng.random((rows, A)).astype(np.float32) + 0.1
    policies /= policies.sum(axis=1, keepdims=True)
    root_values = rng.standard_normal(rows).astype(np.float32)
    return Segment(actor_run_id=run_id, seq=seq, episode_id=episode,
                   start_step=seq * rows if start is None else start, weights_version=seq,
                   obs=obs, actions=actions,
                   rewards=rng.standard_normal(rows).astype(np.float32) if rewards is None
                   else rewards, policies=policies, root_values=root_values,
                   ends_episode=ends, terminated=False)


def make_server(cfg, spec, run_dir, **kw) -> ReplayServer:
    kw.setdefault("samples_per_insert", 0)  # ratio off unless a test is about it
    kw.setdefault("min_size_to_sample", 1)
    kw.setdefault("sample_credit", 0)  # no pretraining credit unless a test is about it
    kw.setdefault("stats_every_s", 3600)
    kw.setdefault("log", lambda s: None)
    return ReplayServer(cfg, spec, "tcp://127.0.0.1:*", run_dir, **kw)


@contextlib.contextmanager
def serving(server: ReplayServer):
    t = threading.Thread(target=server.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    t.start()
    try:
        yield server
    finally:
        server.stop()
        t.join(10)
        server.close()


def acks_for(client: ReplayClient, n: int, timeout_s: float = 10.0) -> list[tuple[int, bool]]:
    out: list[tuple[int, bool]] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += client.recv_acks(100)
    return out


def log_seqs(run_dir: Path, spec) -> list[tuple[str, int]]:
    log = SegmentLog(run_dir / "replay")
    out = [(s.actor_run_id, s.seq) for s in
           (wire.decode_segment(wire.upgrade_v1_segment(r.frames) or r.frames,
                                expected_obs_shape=spec.frame_shape) for r in log.replay())]
    log.close()
    return out


# ----------------------------------------------------------------------------------------------
# Units: log, limiter, dedupe
# ----------------------------------------------------------------------------------------------


def test_log_round_trip_rotation_and_torn_tail(tmp_path, spec):
    log = SegmentLog(tmp_path, max_file_bytes=100_000)
    segs = [make_segment(spec, "r", i) for i in range(6)]
    where = [log.append(wire.segment_to_frames(s, "h")) for s in segs]
    log.close()
    assert len({f for f, _ in where}) > 1, "rotation made several files"
    back = [wire.decode_segment(r.frames) for r in SegmentLog(tmp_path).replay()]
    assert [s.seq for s in back] == list(range(6))
    assert np.array_equal(back[3].obs, segs[3].obs)
    assert np.array_equal(back[5].policies, segs[5].policies)

    last = tmp_path / f"seg-{where[-1][0]:08d}.log"
    os.truncate(last, last.stat().st_size - 5)  # a torn last write
    log = SegmentLog(tmp_path, max_file_bytes=100_000)
    back = [wire.decode_segment(r.frames).seq for r in log.replay()]
    assert back == list(range(5)) and len(log.torn) == 1
    assert last.stat().st_size == where[-1][1], "the file was cut back to the good records"
    log.append(wire.segment_to_frames(segs[5], "h"))  # appends after the cut are clean
    log.close()
    log = SegmentLog(tmp_path)
    assert [wire.decode_segment(r.frames).seq for r in log.replay()] == list(range(6))
    assert log.torn == []

    # a flipped byte inside a record: crc catches it, the records before it are kept
    data = bytearray(last.read_bytes())
    data[-100] ^= 0xFF
    last.write_bytes(bytes(data))
    log = SegmentLog(tmp_path)
    assert [wire.decode_segment(r.frames).seq for r in log.replay()] == list(range(5))
    assert "crc" in log.torn[0].reason
    removed = log.delete_files_before(where[-1][0])
    assert removed and all(not (tmp_path / f"seg-{n:08d}.log").exists() for n in removed)


def test_limiter_ratio_min_size_and_waits():
    clock = [0.0]
    lim = RateLimiter(samples_per_insert=2.0, min_size_to_sample=10, error_buffer=8,
                      clock=lambda: clock[0])
    assert not lim.can_sample(1)
    assert lim.can_insert(10)  # below min size inserts always go
    lim.insert(10)
    # offset 20 +- 8: diff = 2*10 - samples must stay >= 12 after a sample
    served = 0
    while lim.can_sample(1):
        lim.sample(1)
        served += 1
    assert served == 8
    assert not lim.can_insert(10) and lim.can_insert(4)  # 2*14 - 8 = 20 <= 28; 2*20-8 > 28
    lim.note_waiting(insert_waiting=True, sample_waiting=False)
    clock[0] = 3.0
    lim.note_waiting(insert_waiting=False, sample_waiting=True)
    clock[0] = 4.0
    snap = lim.snapshot()
    assert snap["insert_wait_s"] == 3.0 and snap["sample_wait_s"] == 1.0
    assert lim.window_fits(2, 12) and not lim.window_fits(10, 1)
    off = RateLimiter(0, 5, 0)
    assert off.can_insert(10**6) and not off.can_sample(1)
    off.insert(5)
    assert off.can_sample(10**6)


@pytest.mark.parametrize("preset_name", ["inverted-pendulum", "hopper-state", "smoke"])
def test_limiter_of_a_preset_fills_the_bootstrap_then_pays_the_pretraining(preset_name):
    # Actors insert whole segments with the learner drawing nothing until the replay holds the
    # bootstrap; the learner then draws every pretraining batch without new inserts; from then
    # on the ratio holds, and neither side waits on the other forever.
    cfg = preset(preset_name)
    t, seg = cfg.train, cfg.actor.segment_length
    lim = limiter_for(cfg, t.replay_capacity)
    rng = np.random.default_rng(0)
    while lim.size < t.bootstrap_samples:  # segments end early where episodes end
        n = int(rng.integers(1, seg + 1))
        assert not lim.can_sample(t.batch_size)
        assert lim.can_insert(n), f"bootstrap inserts refused at {lim.size} transitions"
        lim.insert(n)
    for i in range(t.pretrain_steps):
        assert lim.can_sample(t.batch_size), f"pretraining batch {i} refused"
        lim.sample(t.batch_size)
    spi = t.updates_per_env_step * t.batch_size
    for _ in range(200):  # acting and learning alternate as each side is let through
        if lim.can_sample(t.batch_size):
            lim.sample(t.batch_size)
        else:
            assert lim.can_insert(seg), "both sides refused: deadlock"
            lim.insert(seg)
        assert lim.samples <= (lim.inserts - t.bootstrap_samples) * spi \
            + t.pretrain_steps * t.batch_size + lim.error_buffer


def test_dedupe_bounded_and_snapshot():
    d = SeqDedupe(max_above=8)
    for s in [0, 1, 2, 5, 6]:
        d.add("a", s)
    assert ("a", 2) in d and ("a", 5) in d and ("a", 3) not in d and ("b", 0) not in d
    assert d.low["a"] == 3 and d.above["a"] == {5, 6}
    for s in range(7, 20):  # seq 3 and 4 never come (refused): the gap is closed, bounded
        d.add("a", s)
    assert len(d.above["a"]) <= 8
    back = SeqDedupe.from_bytes(d.to_bytes())
    assert back.low == d.low and back.above == d.above
    with pytest.raises(ValueError):
        SeqDedupe.from_bytes(b"\xc1garbage")


# ----------------------------------------------------------------------------------------------
# Through the server
# ----------------------------------------------------------------------------------------------


def test_handshake_and_config_mismatch(tmp_path, cfg, spec):
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        c = ReplayClient(srv.address, "actor", cfg.config_hash(), "run-a")
        assert c.server_info["capacity"] == 100
        c.close()
        with pytest.raises(ReplayError) as e:
            ReplayClient(srv.address, "actor", "0123456789abcdef", "run-b", hello_timeout_ms=5000)
        assert e.value.code == "config_mismatch"
        assert cfg.config_hash() in str(e.value) and "0123456789abcdef" in str(e.value)
        with pytest.raises(ReplayError):
            ReplayClient(srv.address, "pirate", cfg.config_hash(), hello_timeout_ms=5000)
        m = ReplayClient(srv.address, "monitor", cfg.config_hash())
        st = m.stats()
        assert st["replay/rejected/config_mismatch"] == 1 and st["replay/rejected/bad_meta"] == 1
        assert st["replay/peers"] == 2  # the refused ones were not registered
        m.close()


def test_two_actors_stored_acked_and_duplicates(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path, min_size_to_sample=1000)) as srv:
        a = ReplayClient(srv.address, "actor", h, "actor-a")
        b = ReplayClient(srv.address, "actor", h, "actor-b")
        for i in range(2):
            a.send_segment(make_segment(spec, "actor-a", i))
            b.send_segment(make_segment(spec, "actor-b", i, episode=3))
        assert sorted(acks_for(a, 2)) == [(0, False), (1, False)]
        assert sorted(acks_for(b, 2)) == [(0, False), (1, False)]
        a.send_segment(make_segment(spec, "actor-a", 1))  # a resend after a lost ack
        assert acks_for(a, 1) == [(1, True)]
        st = a.stats()
        assert st["replay/segments_stored"] == 4 and st["replay/segments_duplicate"] == 1
        assert st["replay/transitions"] == 4 * ROWS
        a.close()
        b.close()
    assert sorted(log_seqs(tmp_path, spec)) == [("actor-a", 0), ("actor-a", 1),
                                                 ("actor-b", 0), ("actor-b", 1)]


def test_capacity_fifo_and_log_files_follow_eviction(tmp_path, cfg, spec):
    h = cfg.config_hash()
    seg_bytes = sum(memoryview(f).nbytes for f in
                    wire.segment_to_frames(make_segment(spec, "r", 0), h))
    with serving(make_server(cfg, spec, tmp_path, log_file_bytes=seg_bytes + 100)) as srv:
        c = ReplayClient(srv.address, "learner", h)
        a = ReplayClient(srv.address, "actor", h, "r")
        for i in range(8):  # 160 transitions into a ring of 100
            a.send_segment(make_segment(spec, "r", i))
            assert acks_for(a, 1) == [(i, False)]
        st = c.stats()
        assert st["replay/transitions"] == 100 and st["replay/rows"] == 100
        batch = c.sample(16, timeout_ms=10_000)
        assert batch is not None
        assert set(batch.weights_version.tolist()) <= {3, 4, 5, 6, 7}, "oldest rows evicted first"
        files = sorted(p.name for p in (tmp_path / "replay").glob("seg-*.log"))
        # one record per file: the 5 files holding the ring's rows, at most one more
        assert len(files) <= 6 and "seg-00000000.log" not in files
        assert st["replay/log_bytes"] <= 6 * (seg_bytes + 12 + 4 * 7)
        c.close()
        a.close()


def test_sample_held_until_min_size_then_valid_batch(tmp_path, cfg, spec):
    h = cfg.config_hash()
    K, B = cfg.train.unroll_steps, 8
    with serving(make_server(cfg, spec, tmp_path, min_size_to_sample=30)) as srv:
        learner = ReplayClient(srv.address, "learner", h)
        actor = ReplayClient(srv.address, "actor", h, "r")
        actor.send_segment(make_segment(spec, "r", 0))
        acks_for(actor, 1)
        assert learner.sample(B, timeout_ms=300) is None  # 20 < 30: held
        assert learner.stats()["replay/sample_requests_waiting"] == 1
        actor.send_segment(make_segment(spec, "r", 1, ends=True))  # 19 more + final row
        acks_for(actor, 1)
        batch = learner.sample(B, timeout_ms=10_000)
        assert batch is not None and batch.size == B
        C = spec.frame_stack * 3
        assert batch.obs.shape == (B, K + 1, C, *spec.frame_shape[:2])
        assert batch.obs.dtype == np.uint8 and batch.actions.shape == (B, K)
        assert batch.policy_target.shape == (B, K + 1, spec.num_actions)
        for m in (batch.obs_mask, batch.reward_mask, batch.value_mask, batch.policy_mask):
            assert set(np.unique(m).tolist()) <= {0.0, 1.0}
        assert np.all(batch.obs_mask[:, 0] == 1)
        sums = batch.policy_target.sum(-1)
        assert np.allclose(sums[batch.policy_mask == 1], 1.0, atol=1e-3)
        assert np.all((batch.indices >= 0) & (batch.indices < 100))
        assert np.all(np.isfinite(batch.value_target))
        assert learner.last_batch_meta["rows_written"] == 2 * ROWS
        learner.close()
        actor.close()


def test_limiter_ratio_through_server(tmp_path, cfg, spec):
    h = cfg.config_hash()
    spi, min_size, eb, B = 1.0, 10, 64, 8
    srv = make_server(cfg, spec, tmp_path, samples_per_insert=spi, min_size_to_sample=min_size,
                      error_buffer=eb)
    with serving(srv):
        learner = ReplayClient(srv.address, "learner", h)
        actor = ReplayClient(srv.address, "actor", h, "r")
        for i in range(3):
            actor.send_segment(make_segment(spec, "r", i))
        assert len(acks_for(actor, 3)) == 3
        n = 3 * ROWS
        served = 0
        while (batch := learner.sample(B, timeout_ms=300)) is not None:
            served += batch.size
            assert served <= n + eb, "more samples than the ratio allows"
        assert served > 0
        st = learner.stats()
        assert st["replay/sample_requests_waiting"] == 1
        assert st["replay/samples_served"] == served <= n * spi + eb
        actor.send_segment(make_segment(spec, "r", 3))  # more inserts free the waiting request
        acks_for(actor, 1)
        assert learner.sample(B, timeout_ms=10_000) is not None
        st = learner.stats()
        assert st["replay/limiter_samples"] <= 4 * ROWS * spi + eb
        assert 0.0 <= st["replay/sample_wait_frac"] <= 1.0
        learner.close()
        actor.close()


def test_restore_after_restart_keeps_transitions_and_dedupe(tmp_path, cfg, spec):
    h = cfg.config_hash()
    srv = make_server(cfg, spec, tmp_path)
    with serving(srv):
        a = ReplayClient(srv.address, "actor", h, "r")
        for i in range(4):
            a.send_segment(make_segment(spec, "r", i, ends=i == 3))
        assert len(acks_for(a, 4)) == 4
        a.close()
    before = {k: getattr(srv.buffer, k)[:80].copy() for k in ("frames", "action", "reward", "key",
                                                              "step", "next", "version")}
    msgs: list[str] = []
    srv2 = make_server(cfg, spec, tmp_path, log=msgs.append)
    assert srv2.restore_report.segments == 4 and srv2.restore_report.transitions == 79
    assert "restored 4 segments" in msgs[0] and "no torn tail" in msgs[0]
    for k, v in before.items():
        assert np.array_equal(getattr(srv2.buffer, k)[:80], v), k
    with serving(srv2):
        a = ReplayClient(srv2.address, "actor", h, "r")
        a.send_segment(make_segment(spec, "r", 2))  # stored before the restart
        a.send_segment(make_segment(spec, "r", 4, episode=1, start=0))
        assert sorted(acks_for(a, 2)) == [(2, True), (4, False)]
        assert a.stats()["replay/transitions"] == 99
        a.close()


def version_1_record(seg: Segment, config_hash: str) -> list[bytes]:
    """A SEGMENT as a replay log written before protocol version 2 holds it: int32 actions."""
    frames = wire.encode(wire.Kind.SEGMENT, run_id=seg.actor_run_id, seq=seg.seq,
                         config_hash=config_hash, weights_version=seg.weights_version,
                         meta={"episode_id": seg.episode_id, "start_step": seg.start_step,
                               "ends_episode": seg.ends_episode, "terminated": seg.terminated},
                         arrays={"obs": seg.obs, "actions": seg.actions.astype(np.int32),
                                 "rewards": seg.rewards, "policies": seg.policies,
                                 "root_values": seg.root_values})
    header = msgpack.unpackb(bytes(frames[0]), raw=False)
    header["v"] = 1
    return [msgpack.packb(header, use_bin_type=True), *(bytes(f) for f in frames[1:])]


def test_restore_reads_a_version_1_log_with_int32_actions(tmp_path, cfg, spec):
    """A run directory from before int64 actions: its logged segments are widened on restore
    (the same rows as a version-2 log gives), and new ones are appended after them."""
    h = cfg.config_hash()
    segs = [make_segment(spec, "r", i, ends=i == 2) for i in range(3)]
    log = SegmentLog(tmp_path / "old" / "replay", fsync="none")
    list(log.replay())  # open for appends, as the server does
    for seg in segs[:2]:
        log.append(version_1_record(seg, h))
    log.append([bytes(f) for f in wire.segment_to_frames(segs[2], h)])  # a mixed log
    log.close()
    new = SegmentLog(tmp_path / "new" / "replay", fsync="none")
    list(new.replay())
    for seg in segs:
        new.append([bytes(f) for f in wire.segment_to_frames(seg, h)])
    new.close()
    old_srv = make_server(cfg, spec, tmp_path / "old")
    new_srv = make_server(cfg, spec, tmp_path / "new")
    try:
        assert old_srv.restore_report.segments == 3 and old_srv.restore_report.skipped == 0
        assert old_srv.buffer.action.dtype == np.int64
        for k in ("frames", "action", "reward", "key", "step", "next", "version"):
            assert np.array_equal(getattr(old_srv.buffer, k), getattr(new_srv.buffer, k)), k
        assert old_srv.buffer.action[:3 * ROWS].tolist() == \
            np.concatenate([s.actions for s in segs]).tolist()
    finally:
        old_srv.close()
        new_srv.close()
    with serving(make_server(cfg, spec, tmp_path / "old")) as srv:
        assert srv.restore_report.segments == 3
        a = ReplayClient(srv.address, "actor", h, "r")
        a.send_segment(make_segment(spec, "r", 3, episode=1, start=0))
        assert acks_for(a, 1) == [(3, False)]
        a.close()
    assert log_seqs(tmp_path / "old", spec) == [("r", 0), ("r", 1), ("r", 2), ("r", 3)]


def test_torn_last_record_is_skipped_and_good_records_kept(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        for i in range(3):
            a.send_segment(make_segment(spec, "r", i))
        assert len(acks_for(a, 3)) == 3
        a.close()
    (last,) = list((tmp_path / "replay").glob("seg-*.log"))
    os.truncate(last, last.stat().st_size - 3)
    msgs: list[str] = []
    srv2 = make_server(cfg, spec, tmp_path, log=msgs.append)
    assert srv2.restore_report.segments == 2 and srv2.restore_report.torn == 1
    assert "torn" in msgs[0] and "no torn tail" not in msgs[0]
    with serving(srv2):
        a = ReplayClient(srv2.address, "actor", h, "r")
        a.send_segment(make_segment(spec, "r", 2))  # the torn one was never acked durable
        assert acks_for(a, 1) == [(2, False)]
        assert a.stats()["replay/restored_torn"] == 1
        a.close()
    assert log_seqs(tmp_path, spec) == [("r", 0), ("r", 1), ("r", 2)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_replay(run_dir: Path, port: int, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "replay", "--bind",
                          f"tcp://127.0.0.1:{port}", "--run-dir", str(run_dir), *extra],
                         cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "listening on" in line:
            threading.Thread(target=p.stdout.read, daemon=True).start()  # keep the pipe drained
            return p
    p.kill()
    raise AssertionError("replay did not start:\n" + "".join(lines))


def test_kill9_then_restart_keeps_every_acked_segment_once(tmp_path):
    # ratio off: no learner samples here, and the limiter would (rightly) hold the inserts
    off = ["replay.samples_per_insert=0"]
    cfg = load_config("smoke", sets=off)  # what `--preset smoke --set ...` gives the subprocess
    spec = make_spec(cfg.env)
    h, port, n = cfg.config_hash(), _free_port(), 30
    segs = [make_segment(spec, "r", i, start=i * ROWS) for i in range(n)]
    p = _start_replay(tmp_path, port, "--preset", "smoke", "--set", off[0])
    acked: set[int] = set()
    try:
        a = ReplayClient(f"tcp://127.0.0.1:{port}", "actor", h, "r")
        for i, seg in enumerate(segs):
            a.send_segment(seg)
            acked |= {s for s, _ in a.recv_acks(0)}
            if i == n // 2:  # some acked, then the rest sent and killed at once
                acked |= {s for s, _ in acks_for(a, 8 - len(acked))}
        acked |= {s for s, _ in a.recv_acks(0)}
        p.send_signal(signal.SIGKILL)  # with segments still in flight
        p.wait(10)
        a.close()
    finally:
        p.kill()
    assert acked, "some segments were acked before the kill"

    p = _start_replay(tmp_path, port)  # config.json from the first
    try:
        a = ReplayClient(f"tcp://127.0.0.1:{port}", "actor", h, "r")
        for seg in segs:  # the actor's window resends everything
            a.send_segment(seg)
        acks = dict(acks_for(a, n, timeout_s=30))
        assert sorted(acks) == list(range(n))
        assert all(acks[s] for s in acked), "an acked segment was lost in the kill"
        a.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0
    finally:
        p.kill()
    seqs = [s for _, s in log_seqs(tmp_path, spec)]
    assert sorted(seqs) == list(range(n)), "every segment stored exactly once"


def test_malformed_inputs_refused_counted_and_server_goes_on(tmp_path, cfg, spec):
    h = cfg.config_hash()
    ctx = zmq.Context.instance()
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        raw = ctx.socket(zmq.DEALER)
        raw.setsockopt(zmq.LINGER, 0)
        raw.connect(srv.address)

        def ask(frames) -> wire.Message:
            raw.send_multipart(frames)
            assert raw.poll(10_000), "no reply"
            return wire.decode(raw.recv_multipart())

        good = wire.segment_to_frames(make_segment(spec, "raw", 0), h)
        good = [bytes(f) for f in good]
        header = msgpack.unpackb(good[0])
        # without HELLO: refused as unknown_peer
        reply = ask(good)
        assert reply.kind is wire.Kind.ERROR and reply.meta["code"] == "unknown_peer"
        assert ask(wire.hello_frames("actor", "raw", h)).kind is wire.Kind.HELLO_OK

        nan_rewards = np.full(ROWS, np.nan, np.float32).tobytes()
        small = wire.segment_to_frames(make_segment(spec, "raw", 0, obs_shape=(16, 16, 3)), h)
        rows_big = srv.limits.max_frame_bytes // (32 * 32 * 3) + 8
        big = wire.segment_to_frames(make_segment(spec, "raw", 0, rows=rows_big), h)
        cases = {
            "bad_header": [os.urandom(64)],
            "bad_shape": [*good[:-1], good[-1][:-3]],  # a truncated frame
            "frame_count": good[:-1],
            "bad_version": [msgpack.packb({**header, "v": 99}), *good[1:]],
            "bad_kind": [msgpack.packb({**header, "k": 99}), *good[1:]],
            "unexpected_kind": wire.sample_frames(4, config_hash=h),  # an actor asks for a batch
            "not_finite": [*good[:3], nan_rewards, *good[4:]],
            "config_mismatch": wire.segment_to_frames(make_segment(spec, "raw", 0), "feedfeed"),
            "too_large": big,
        }
        for code, frames in cases.items():
            reply = ask(frames)
            assert reply.kind is wire.Kind.ERROR and reply.meta["code"] == code, (code, reply.meta)
        reply = ask(small)  # obs of another env shape
        assert reply.meta["code"] == "bad_shape" and "16" in reply.meta["text"]

        # a frame over MAXMSGSIZE: libzmq drops that connection; the server carries on
        huge = ctx.socket(zmq.DEALER)
        huge.setsockopt(zmq.LINGER, 0)
        huge.connect(srv.address)
        huge.send_multipart([b"x", bytes(srv.max_msg_size + 1024)])

        reply = ask(good)  # a valid segment afterwards is still accepted
        assert reply.kind is wire.Kind.ACK and reply.meta["acked"] == [0]
        st = ReplayClient(srv.address, "monitor", h).stats()
        for code in cases:
            assert st[f"replay/rejected/{code}"] >= 1, code
        assert st["replay/rejected/bad_shape"] == 2 and st["replay/rejected/unknown_peer"] == 1
        assert st["replay/rejected/total"] == len(cases) + 2
        assert st["replay/segments_stored"] == 1 and st["replay/transitions"] == ROWS
        huge.close()
        raw.close()


def test_nan_in_state_obs_refused(tmp_path):
    cfg = apply_overrides(load_config("smoke"), {"env.obs_mode": "state"})
    spec = make_spec(cfg.env)
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        a = ReplayClient(srv.address, "actor", h, "s")
        seg = make_segment(spec, "s", 0)
        frames = [bytes(f) for f in wire.segment_to_frames(seg, h)]
        obs = seg.obs.copy()
        obs[3, 1] = np.nan
        a.sock.send_multipart([frames[0], obs.tobytes(), *frames[2:]])
        a.send_segment(seg)
        assert acks_for(a, 1) == [(0, False)]
        assert a.refused and a.refused[0][1] == "not_finite"
        assert a.stats()["replay/rejected/not_finite"] == 1
        a.close()


def test_priorities_steer_sampling_and_stale_rows_are_skipped(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path, prioritized=True)) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        learner = ReplayClient(srv.address, "learner", h)
        for i in range(2):
            a.send_segment(make_segment(spec, "r", i))
        acks_for(a, 2)
        batch = learner.sample(32)
        rows = np.arange(40, dtype=np.int64)
        pri = np.zeros(40, np.float32)
        pri[7] = 5.0
        learner.update_priorities(rows, pri)
        batch = learner.sample(32)
        assert set(batch.indices.tolist()) == {7}
        # as if sampled when only row 0 was written: rows 1.. were (over)written since, skipped
        learner.update_priorities(rows, np.ones(40, np.float32), sampled_at=1)
        batch = learner.sample(32)
        assert set(batch.indices.tolist()) <= {0, 7}
        st = learner.stats()
        assert st["replay/priorities_updated"] == 41 and st["replay/priorities_stale"] == 39
        a.close()
        learner.close()


def test_stats_heartbeat_and_csv(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path, stats_every_s=0.05)) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        a.send_segment(make_segment(spec, "r", 0))
        acks_for(a, 1)
        a.sock.send_multipart(wire.encode(wire.Kind.HEARTBEAT, config_hash=h))
        assert a.sock.poll(10_000)
        assert wire.decode(a.sock.recv_multipart()).kind is wire.Kind.HEARTBEAT
        st = a.stats()
        for key in ("replay/transitions", "replay/rows", "replay/segments_received",
                    "replay/segments_stored", "replay/segments_duplicate", "replay/inserts_per_s",
                    "replay/samples_per_s", "replay/insert_wait_frac", "replay/sample_wait_frac",
                    "replay/uptime_s", "replay/rejected/total", "replay/rejected/bad_header"):
            assert key in st, key
        assert st["replay/segments_received"] == 1 and st["replay/transitions"] == ROWS
        time.sleep(0.2)
        a.close()
    rows = (tmp_path / "replay_stats.csv").read_text().splitlines()
    assert len(rows) >= 2 and "replay/insert_wait_frac" in rows[0]


def test_limiter_window_too_small_for_a_segment_does_not_deadlock(tmp_path, cfg, spec):
    h = cfg.config_hash()
    # 4 samples per insert with a slack of 10: a segment of 20 (80 samples) never fits the window
    srv = make_server(cfg, spec, tmp_path, samples_per_insert=4, min_size_to_sample=10,
                      error_buffer=10)
    with serving(srv):
        learner = ReplayClient(srv.address, "learner", h)
        actor = ReplayClient(srv.address, "actor", h, "r")
        for i in range(3):
            actor.send_segment(make_segment(spec, "r", i))
        acked: list[tuple[int, bool]] = []
        for _ in range(200):
            acked += actor.recv_acks(0)
            if len(acked) == 3:
                break
            learner.sample(8, timeout_ms=200)
        assert sorted(acked) == [(0, False), (1, False), (2, False)]
        assert learner.stats()["replay/limiter_overrides"] >= 1
        learner.close()
        actor.close()


def test_client_says_hello_again_after_a_server_restart(tmp_path, cfg, spec, caplog):
    import logging

    h = cfg.config_hash()
    srv = make_server(cfg, spec, tmp_path)
    with serving(srv):
        a = ReplayClient(srv.address, "actor", h, "r")
        a.send_segment(make_segment(spec, "r", 0))
        assert acks_for(a, 1) == [(0, False)]
    for _ in range(50):  # the port may take a moment to be free again
        try:
            srv2 = ReplayServer(cfg, spec, srv.address, tmp_path, samples_per_insert=0,
                                min_size_to_sample=1, log=lambda s: None)
            break
        except zmq.ZMQError:
            time.sleep(0.1)
    caplog.clear()
    caplog.set_level(logging.INFO)
    with serving(srv2):
        a.send_segment(make_segment(spec, "r", 1))  # reaches a server that does not know us
        got: list[tuple[int, bool]] = []
        for _ in range(100):
            got += a.recv_acks(100)
            if got:
                break
            if any(code == "unknown_peer" for code, _ in a.errors):
                a.errors.clear()
                a.send_segment(make_segment(spec, "r", 1))  # what the actor's window does
        assert got == [(1, False)]
        a.send_segment(make_segment(spec, "r", 0))
        assert acks_for(a, 1) == [(0, True)]
        # the refusal that told it to say HELLO again is counted and logged, but as the
        # protocol's own flow (INFO), not as a fault: no warning for a client that reconnects
        assert srv2.stats()["replay/rejected/unknown_peer"] >= 1
        refusals = [r for r in caplog.records if "unknown_peer" in r.getMessage()]
        assert refusals and all(r.levelno == logging.INFO for r in refusals)
        assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
        a.close()


def test_reanalyser_targets_replace_stored_ones_and_skip_overwritten_rows(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path, min_size_to_sample=10)) as srv:
        re = ReplayClient(srv.address, "reanalyser", h)
        assert re.sample(8, timeout_ms=500) is None  # empty replay: refused as not ready
        assert any(code == "not_ready" for code, _ in re.errors)
        a = ReplayClient(srv.address, "actor", h, "r")
        for i in range(2):
            a.send_segment(make_segment(spec, "r", i))
        acks_for(a, 2)
        batch = re.sample(8)  # served at once: a reanalyser is outside the rate limiter
        assert batch is not None and batch.indices.shape == (8,)
        sampled_at = int(re.last_batch_meta["rows_written"])
        A = spec.num_actions
        rows = np.arange(10, dtype=np.int64)
        pol = np.zeros((10, A), np.float32)
        pol[:, 1] = 1.0
        rv = np.full(10, 7.5, np.float32)
        re.send_targets(rows, rv, pol, sampled_at=sampled_at)
        re.send_targets(rows + 10, rv, pol, sampled_at=1)  # rows 10.. written since: skipped
        learner = ReplayClient(srv.address, "learner", h)
        st = learner.stats()
        assert st["replay/targets_updated"] == 10 and st["replay/targets_stale"] == 10
        buf = srv.buffer
        np.testing.assert_array_equal(buf.root_value[:10], 7.5)
        assert buf.root_value[10] != 7.5
        got = buf.sample(4, 1, 1, 0.9, np.random.default_rng(0), rows=np.array([3, 4, 5, 6]))
        np.testing.assert_array_equal(got.policy_target[:, 0].argmax(-1), 1)
        # a learner may not send targets, nor a reanalyser segments
        learner.send_targets(rows, rv, pol, sampled_at=0)
        re.send_segment(make_segment(spec, "r", 5))
        deadline = time.monotonic() + 10  # two sockets: the reanalyser's may come after STATS
        while learner.stats()["replay/rejected/unexpected_kind"] < 2:
            assert time.monotonic() < deadline, "both refusals counted"
            time.sleep(0.05)
        for c in (a, re, learner):
            c.close()


# ----------------------------------------------------------------------------------------------
# Run-shaping knobs live in the config (hash, config.json), and the server reads them there
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key,value", [
    ("train.updates_per_env_step", "0.3"), ("replay.samples_per_insert", "4"),
    ("train.publish_every", "7"), ("replay.min_size", "10"), ("replay.error_buffer", "99"),
    ("replay.prioritized", "true"), ("replay.prefetch", "2"), ("actor.window_segments", "3"),
    ("actor.ack_timeout_s", "3"), ("actor.window_mb", "8")])
def test_every_run_shaping_knob_changes_the_config_hash(key, value, tmp_path):
    base = load_config("smoke")
    changed = load_config("smoke", sets=[f"{key}={value}"])
    assert changed.config_hash() != base.config_hash()
    section, name = key.split(".")
    changed.write(tmp_path)
    body = __import__("json").loads((tmp_path / "config.json").read_text())
    assert body["config"][section][name] == getattr(getattr(changed, section), name)
    assert body["config_hash"] == changed.config_hash()


def test_replay_defaults_are_the_old_flag_defaults():
    cfg = preset("hopper-state")
    t, lim = cfg.train, limiter_for(cfg, cfg.train.replay_capacity)
    assert lim.samples_per_insert == t.updates_per_env_step * t.batch_size
    assert lim.min_size_to_sample == t.bootstrap_samples
    assert lim.error_buffer == lim.samples_per_insert * cfg.actor.segment_length + 2 * t.batch_size


def test_server_built_from_a_config_uses_its_replay_section(spec, tmp_path):
    cfg = load_config("smoke", sets=["replay.samples_per_insert=3", "replay.min_size=17",
                                     "replay.error_buffer=123", "replay.prioritized=true"])
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path, stats_every_s=3600,
                       log=lambda s: None)
    try:
        lim = srv.limiter
        assert (lim.samples_per_insert, lim.min_size_to_sample, lim.error_buffer) == (3, 17, 123)
        assert srv.prioritized
    finally:
        srv.close()


def test_replay_cli_refuses_set_without_preset(tmp_path):
    load_config("smoke").write(tmp_path)
    r = subprocess.run([sys.executable, "-m", "launch.cli", "replay", "--run-dir", str(tmp_path),
                        "--set", "replay.min_size=5", "--bind", "tcp://127.0.0.1:0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "--preset" in (r.stdout + r.stderr)


def test_prioritized_batches_carry_importance_weights_of_a_plain_computation(tmp_path, spec):
    alpha, beta = 0.6, 0.4
    cfg = load_config("smoke", sets=["train.replay_capacity=100", "replay.prioritized=true",
                                     f"replay.priority_alpha={alpha}",
                                     f"replay.priority_beta={beta}"])
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        learner = ReplayClient(srv.address, "learner", h)
        for i in range(2):
            a.send_segment(make_segment(spec, "r", i))
        acks_for(a, 2)
        uniform = learner.sample(8)  # every row at the first (largest) priority: weights all 1
        np.testing.assert_allclose(uniform.importance_weights, 1.0)
        rows = np.arange(40, dtype=np.int64)
        pri = (np.arange(40, dtype=np.float32) % 7) + 0.5
        learner.update_priorities(rows, pri)
        batch = learner.sample(64)
        decision = [r for r in range(40) if srv.buffer.action[r] >= 0]
        p = {r: float(pri[r]) ** alpha for r in decision}
        total, n = sum(p.values()), len(decision)
        plain = [(n * p[int(i)] / total) ** -beta for i in batch.indices]
        plain = [x / max(plain) for x in plain]
        np.testing.assert_allclose(batch.importance_weights, plain, rtol=1e-5)
        assert batch.importance_weights.dtype == np.float32 and batch.importance_weights.max() == 1
        a.close()
        learner.close()


def test_uniform_batches_carry_no_importance_weights(tmp_path, cfg, spec):
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path)) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        learner = ReplayClient(srv.address, "learner", h)
        a.send_segment(make_segment(spec, "r", 0))
        acks_for(a, 1)
        assert learner.sample(4).importance_weights.size == 0
        a.close()
        learner.close()


def test_learner_sends_value_error_priorities_for_prioritized_batches(tmp_path, spec):
    from learner.service import learner_loop

    class NoStop:
        set = False

    cfg = load_config("smoke", sets=["train.replay_capacity=200", "replay.prioritized=true"])
    h = cfg.config_hash()
    with serving(make_server(cfg, spec, tmp_path / "replay")) as srv:
        a = ReplayClient(srv.address, "actor", h, "r")
        for i in range(5):
            a.send_segment(make_segment(spec, "r", i))
        acks_for(a, 5)
        a.close()
        steps = cfg.train.pretrain_steps + 6
        loop = learner_loop(cfg, tmp_path / "run", srv.address, bind=None, steps=steps,
                            tb_images_every=0, log=lambda s: None, stop=NoStop())
        assert loop.run()["learner_step"] == steps
        st = srv.stats()
        # the train phase's batches (not pretraining's) sent their |value error| back
        assert 0 < st["replay/priorities_updated"] <= 6 * cfg.train.batch_size
        assert not np.all(srv.priority[srv.buffer.decision_rows()] == 1.0)
