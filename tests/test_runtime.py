"""The distributed runtime: weight slot and fetch, actor window, and the design card's
integration test (replay + learner + 2 actors + evaluator as real processes on real sockets).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zmq

from actor.service import ActorOptions, ActorService, SegmentWindow
from bench.procs import Procs, free_port, free_port_pair, last_row, num, wait_for
from shared.config import preset
from shared.metrics import EvalRecord
from shared.process import StopFlag
from shared.weights import (
    ShmWeightsReader,
    ShmWeightsWriter,
    WeightsClient,
    WeightsManifest,
    WeightsServer,
)


def _state(version: float, sizes=((3, 4), (7,), (2, 2, 5))) -> dict[str, np.ndarray]:
    return {f"w{i}": np.full(s, version, dtype=np.float32) for i, s in enumerate(sizes)}


def _uniform_version(snap) -> float:
    """The one value every tensor of a snapshot holds (fails on a mixture: a torn read)."""
    vals = {float(v) for t in snap.tensors.values() for v in np.unique(t)}
    assert len(vals) == 1, f"torn read: values {sorted(vals)[:6]} in version {snap.version}"
    return vals.pop()


def _slot_name() -> str:
    return f"lz-test-{os.getpid()}-{time.monotonic_ns() % 10**9}"


# ----------------------------------------------------------------------------------------------
# Weights: manifest, shared-memory slot, TCP fetch
# ----------------------------------------------------------------------------------------------


def test_manifest_round_trip_of_a_real_model():
    import torch

    from shared.envs import make_spec
    from shared.models import build_model

    cfg = preset("smoke")
    model = build_model(make_spec(cfg.env), cfg.model, cfg.train.value_scale)
    sd = model.state_dict()
    man = WeightsManifest.from_state_dict(sd)
    assert man.num_floats == sum(v.numel() for v in sd.values())
    flat = np.empty(man.num_floats, np.float32)
    man.flatten_into(sd, flat)
    back = man.unflatten(flat)
    assert list(back) == list(sd)
    for k, v in sd.items():
        assert torch.equal(torch.from_numpy(back[k]), v)
    assert WeightsManifest.from_state_dict(sd).digest() == man.digest()
    with pytest.raises(ValueError, match="missing"):
        man.flatten_into({k: v for k, v in list(sd.items())[1:]}, flat)


def test_shm_slot_round_trip_and_versions():
    man = WeightsManifest.from_state_dict(_state(0))
    name = _slot_name()
    w = ShmWeightsWriter(name, man)
    r = ShmWeightsReader(name, man)
    try:
        assert r.read() is None and r.latest_version() == -1
        for v in (1, 2, 3):
            w.publish(v, _state(10 * v), learner_step=100 * v)
            snap = r.read(newer_than=v - 1)
            assert snap.version == v and snap.learner_step == 100 * v and snap.source == "shm"
            assert _uniform_version(snap) == 10 * v
            assert r.read(newer_than=v) is None  # nothing newer than what we have
        other = WeightsManifest.from_state_dict(_state(0, sizes=((3, 4), (8,))))
        with pytest.raises(ValueError, match="another model"):
            ShmWeightsReader(name, other)
    finally:
        r.close()
        w.close()
    with pytest.raises(FileNotFoundError):
        ShmWeightsReader(name, man)  # the writer unlinked it


def test_shm_reader_never_returns_a_version_rewritten_mid_copy():
    """Deterministic torn read: while the reader copies buffer b, the writer publishes twice,
    so the second publish rewrites b under the copy. The seqlock check must throw that copy away
    and return a consistent version."""
    man = WeightsManifest.from_state_dict(_state(0))
    name = _slot_name()
    w = ShmWeightsWriter(name, man)
    r = ShmWeightsReader(name, man)
    try:
        w.publish(1, _state(1))
        w.publish(2, _state(2))  # active buffer 1
        real_copy, calls = r._copy_out, []

        def copy_with_writer_racing(b):
            calls.append(b)
            if len(calls) == 1:
                half = real_copy(b)  # what a reader had copied so far: version 2 ...
                w.publish(3, _state(3))  # buffer 0
                w.publish(4, _state(4))  # buffer 1 again: rewritten under the reader
                return half  # ... stitched to nothing newer: the check must refuse it
            return real_copy(b)

        r._copy_out = copy_with_writer_racing
        snap = r.read(newer_than=0)
        assert len(calls) == 2 and r.retries == 1
        assert snap.version == 4 and _uniform_version(snap) == 4

        # A buffer caught mid-write (odd sequence number) is never read: the writer wrapping
        # onto the active buffer (as after a third publish) makes readers wait, not copy.
        r._copy_out = real_copy
        retries = r.retries
        w.begin_write(1)  # buffer 1 holds the active version 4
        w._bufs[1][:3] = 5.0  # part of version 5
        assert r.read(newer_than=0, max_tries=3) is None
        assert r.retries == retries + 3
        w._bufs[1][:] = 5.0
        w._hdr[7] = 5  # version of buffer 1
        w.end_write(1)
        snap = r.read(newer_than=4)
        assert snap.version == 5 and _uniform_version(snap) == 5
    finally:
        r.close()
        w.close()


def _writer_proc(name: str, sizes, seconds: float, ready) -> None:
    man = WeightsManifest.from_state_dict(_state(0, sizes))
    w = ShmWeightsWriter(name, man)
    ready.set()
    end, v = time.monotonic() + seconds, 0
    while time.monotonic() < end:
        v += 1
        w.publish(v, _state(v, sizes), learner_step=v)
    time.sleep(0.3)
    w.close()


def test_shm_no_torn_reads_under_a_racing_writer_process():
    sizes = ((256, 256), (1000,), (64, 64))  # ~1 MB a version: copies take real time
    name = _slot_name()
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=_writer_proc, args=(name, sizes, 1.5, ready))
    proc.start()
    try:
        assert ready.wait(30)
        r = ShmWeightsReader(name, WeightsManifest.from_state_dict(_state(0, sizes)))
        reads, have, end = 0, 0, time.monotonic() + 1.2
        while time.monotonic() < end:
            snap = r.read(newer_than=have)
            if snap is None:
                continue
            assert _uniform_version(snap) == snap.version == snap.learner_step
            assert snap.version > have
            have, reads = snap.version, reads + 1
        r.close()
        assert reads > 5
    finally:
        proc.join(10)
    assert proc.exitcode == 0




def test_tcp_weights_fetch_announce_and_config_refusal():
    man = WeightsManifest.from_state_dict(_state(0))
    port = free_port_pair()
    addr = f"tcp://127.0.0.1:{port}"
    srv = WeightsServer(addr, "cfg-a")
    client = WeightsClient(addr, "cfg-a", "run1", man, poll_s=0.5, log=lambda s: None)
    stranger = WeightsClient(addr, "cfg-b", "run2", man, poll_s=0.5, log=lambda s: None)

    def wait_snap(deadline_s=5.0):
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            snap = client.poll()
            stranger.poll()
            if snap is not None:
                return snap
            time.sleep(0.005)
        return None

    try:
        assert wait_snap(1.0) is None  # nothing published yet: "none newer" replies only
        srv.publish(1, _state(1), learner_step=7)
        snap = wait_snap()
        assert snap.version == 1 and snap.learner_step == 7 and snap.source == "tcp"
        assert _uniform_version(snap) == 1
        srv.publish(2, _state(2), learner_step=9)
        snap = wait_snap()
        assert snap.version == 2 and _uniform_version(snap) == 2
        assert wait_snap(1.0) is None  # no repeat of what it has
        assert stranger.fatal and "config hash mismatch" in stranger.fatal
        assert srv.rejects.counts["config_mismatch"] >= 1
    finally:
        client.close()
        stranger.close()
        srv.close()


def test_weights_server_survives_an_exception_in_its_handler():
    # whatever goes wrong while requests are handled (here: the handler raising something no
    # one expected, three times), the serving thread goes on and the client gets its weights
    man = WeightsManifest.from_state_dict(_state(0))
    addr = f"tcp://127.0.0.1:{free_port_pair()}"
    srv = WeightsServer(addr, "cfg-a")
    real_handle = srv._handle
    calls = {"n": 0}

    def flaky_handle(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= 3:
            raise RuntimeError("an unforeseen failure in the handler")
        return real_handle(*args, **kwargs)

    srv._handle = flaky_handle  # the serving thread looks it up on each request
    client = WeightsClient(addr, "cfg-a", "run1", man, poll_s=0.3, log=lambda s: None)
    try:
        srv.publish(3, _state(3), learner_step=11)
        end, snap = time.monotonic() + 20, None
        while snap is None and time.monotonic() < end:
            snap = client.poll()
            time.sleep(0.01)
        assert snap is not None and snap.version == 3 and _uniform_version(snap) == 3
        assert srv.handler_errors >= 1 and srv._thread.is_alive()
    finally:
        client.close()
        srv.close()


# ----------------------------------------------------------------------------------------------
# Actor: the unacked window and backpressure
# ----------------------------------------------------------------------------------------------


def test_segment_window_bounds():
    from shared.types import Segment

    def seg(seq):
        z = np.zeros(1, np.float32)
        return Segment("r", seq, 0, 0, -1, np.zeros((1, 2), np.float32), np.zeros(1, np.int64),
                       z, np.ones((1, 1), np.float32), z, False, False)

    w = SegmentWindow(max_segments=3, max_bytes=100)
    assert w.has_room(1000)  # an empty window lets one oversized segment through
    w.add(seg(0), 40, now=0.0)
    w.add(seg(1), 40, now=1.0)
    assert not w.has_room(40) and w.has_room(20)
    w.add(seg(2), 20, now=2.0)
    assert not w.has_room(1)  # count bound
    assert [p.seg.seq for p in w.due(now=2.5, timeout_s=1.0)] == [0, 1]
    assert w.ack(1).nbytes == 40 and w.ack(1) is None
    assert len(w) == 2 and w.bytes == 60 and w.has_room(40)


class FakeReplay:
    """A ROUTER that speaks just enough of the replay conversation (HELLO -> HELLO_OK,
    SEGMENT -> ACK) and acks only while `acking` is set: a replay whose limiter holds inserts."""

    def __init__(self, port: int, config_hash: str) -> None:
        from shared import wire

        self.wire, self.config_hash, self.port = wire, config_hash, port
        self.acking = threading.Event()
        self.received: list[int] = []  # every SEGMENT seq that arrived, repeats included
        self.hellos = 0
        self._unacked: list[tuple[bytes, str, int]] = []
        self._stop = threading.Event()
        self._bound = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        assert self._bound.wait(5)

    def _run(self) -> None:
        from shared.wire import Kind

        w = self.wire
        sock = zmq.Context.instance().socket(zmq.ROUTER)
        sock.setsockopt(zmq.LINGER, 0)
        for _ in range(100):  # a just-closed listener on this port is released asynchronously
            try:
                sock.bind(f"tcp://127.0.0.1:{self.port}")
                break
            except zmq.ZMQError:
                time.sleep(0.05)
        self._bound.set()
        try:
            while not self._stop.is_set():
                if sock.poll(20):
                    ident, *frames = sock.recv_multipart()
                    msg = w.decode(frames, allow_nan=w.SEGMENT_ALLOW_NAN)
                    if msg.kind is Kind.HELLO:
                        self.hellos += 1
                        sock.send_multipart([ident, *w.encode(Kind.HELLO_OK,
                                                              config_hash=self.config_hash)])
                    elif msg.kind is Kind.SEGMENT:
                        self.received.append(msg.seq)
                        self._unacked.append((ident, msg.run_id, msg.seq))
                if self.acking.is_set():
                    for ident, run, seq in self._unacked:
                        sock.send_multipart([ident, *w.ack_frames([seq], False, run_id=run)])
                    self._unacked.clear()
        finally:
            sock.close(0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)


def _actor_against(port: int, cfg, **window) -> tuple[ActorService, StopFlag, threading.Thread]:
    """An ActorService running in a thread (built there: an EGL context belongs to the thread
    that made it), with a real ReplayClient; `window`: actor.* fields (the unacked window)."""
    from replay.client import ReplayClient

    cfg = replace(cfg, actor=replace(cfg.actor, **window))
    stop, made = StopFlag(), []

    def main() -> None:
        client = ReplayClient(f"tcp://127.0.0.1:{port}", "actor", cfg.config_hash(), "feedc0de")
        actor = ActorService(cfg, client, None, ActorOptions(actor_id=0, drain_s=0.5),
                             run_id="feedc0de", log=lambda s: None, stop=stop)
        made.append(actor)
        try:
            actor.run()
        finally:
            client.close()

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    wait_for(lambda: made or not thread.is_alive(), 30, "the actor to start")
    assert made, "the actor failed to start"
    return made[0], stop, thread


def _small_segments_config():
    from shared.config import apply_overrides

    return apply_overrides(preset("smoke"), {"actor.segment_length": 4, "actor.num_envs": 2})


def test_actor_backpressure_stops_stepping_and_sends_everything_once_acked():
    cfg = _small_segments_config()
    port = free_port()
    fake = FakeReplay(port, cfg.config_hash())
    actor, stop, thread = _actor_against(port, cfg, window_segments=4, ack_timeout_s=0.3)
    try:
        wait_for(lambda: len(set(fake.received)) >= 4 and actor.outbox, 30, "a full window")
        steps = actor.env_steps
        time.sleep(1.0)
        assert actor.env_steps == steps, "the actor kept stepping with a full window"
        assert len(actor.window) == 4 and set(fake.received) == {0, 1, 2, 3}
        assert actor.resends > 0 and len(fake.received) > 4  # resent until acked
        fake.acking.set()
        wait_for(lambda: actor.segments_acked >= 20, 60, "acks to drain the window")
        assert actor.env_steps > steps
    finally:
        stop.set = True
        thread.join(30)
        fake.close()
    assert not thread.is_alive()
    sent = set(range(actor.sp.seq))  # every segment made, numbered from 0
    assert set(fake.received) == sent, "a segment was dropped"
    assert actor.segments_acked == len(sent) - len(actor.window) - len(actor.outbox)


def test_actor_resends_unacked_segments_after_the_replay_restarts():
    cfg = _small_segments_config()
    port = free_port()
    fake = FakeReplay(port, cfg.config_hash())
    actor, stop, thread = _actor_against(port, cfg, window_segments=4, ack_timeout_s=600)
    try:
        wait_for(lambda: len(set(fake.received)) >= 4 and actor.outbox, 30, "a full window")
        first = set(fake.received)
        fake.close()  # the replay dies with 4 segments unacked ...
        fake = FakeReplay(port, cfg.config_hash())  # ... and comes back empty
        fake.acking.set()
        # No timeout resend can happen (600 s): only the reconnect makes them come again.
        wait_for(lambda: first <= set(fake.received), 30, "resends after the reconnect")
        assert actor.reconnects >= 1 and fake.hellos >= 1
        wait_for(lambda: actor.segments_acked >= 8, 30, "acks from the new replay")
    finally:
        stop.set = True
        thread.join(30)
        fake.close()
    assert not thread.is_alive()


# ----------------------------------------------------------------------------------------------
# Integration: the design card's 2-actor run, then a resumed learner
# ----------------------------------------------------------------------------------------------


def test_two_actors_replay_learner_evaluator_end_to_end(tmp_path):
    run_dir = tmp_path / "run"
    cfg = preset("smoke")
    # A budget the learner cannot finish before the test stops it: what is tested is the stop
    # on SIGTERM. With smoke's 200 steps a fast learner was done (and exiting, its handlers
    # reset by the interpreter's shutdown) when the signal came, and died of it.
    cfg = replace(cfg, train=replace(cfg.train, publish_every=10, training_steps=1_000_000),
                  eval=replace(cfg.eval, prior_episodes=1))  # the evaluator's no-search episode
    cfg.write(run_dir)
    cj = str(run_dir / "config.json")
    replay_port, learner_port = free_port(), free_port_pair()
    replay, learner = f"tcp://127.0.0.1:{replay_port}", f"tcp://127.0.0.1:{learner_port}"
    shm = f"lz-it-{os.getpid()}"
    procs = Procs(run_dir, may_exit={"learner-resumed"})
    t0 = time.monotonic()
    try:
        procs.start("replay", "replay", "--run-dir", str(run_dir), "--bind", replay,
                    "--fsync", "none", "--stats-every", "5")
        procs.start("learner", "learner", "--config-json", cj, "--replay", replay, "--bind",
                    learner, "--weights-shm", shm, "--run-dir", str(run_dir),
                    "--metrics-every-s", "3")
        actor_args = ["--config-json", cj, "--replay", replay, "--run-dir", str(run_dir),
                      "--metrics-every-s", "2"]
        procs.start("actor-0", "actor", *actor_args, "--id", "0", "--weights-shm", shm)
        procs.start("actor-1", "actor", *actor_args, "--id", "1", "--learner", learner)
        procs.start("evaluator", "evaluator", "--config-json", cj, "--learner", learner,
                    "--run-dir", str(run_dir), "--every-updates", "40")

        def ready() -> bool:
            procs.check_alive()
            rows = [last_row(run_dir / "actors" / f"actor-{k}" / "metrics.csv") for k in (0, 1)]
            ckpts = list((run_dir / "checkpoints").glob("ckpt-*.pt"))
            return bool(ckpts) and all(num(r, "actor/acked_versions") >= 2 for r in rows)

        wait_for(ready, 110, "both actors' segments played with 2+ weights versions to be "
                              "acked, and a checkpoint")
        codes = procs.stop(["actor-0", "actor-1", "evaluator"])
        codes.update(procs.stop(["learner"]))
        codes.update(procs.stop(["replay"]))
        assert codes == dict.fromkeys(codes, 0), codes
        first_run_s = time.monotonic() - t0

        status = json.loads((run_dir / "status.json").read_text())
        assert status["learner_step"] > cfg.train.pretrain_steps  # it trained past pretraining
        # the stopped learner's last step is checkpointed: by a "final checkpoint" at stop, or
        # already by the periodic one when it stopped on a checkpoint step (no second write)
        final_step = status["learner_step"]
        assert (run_dir / "checkpoints" / f"ckpt-{final_step:09d}.pt").exists()
        for k, via in ((0, "shm"), (1, "tcp")):
            summary = json.loads((run_dir / "actors" / f"actor-{k}" / "summary.json").read_text())
            assert summary["segments_acked"] > 0
            assert len(summary["versions_received"]) >= 2
            assert len([v for v in summary["acked_versions"] if int(v) >= 1]) >= 2, summary
            assert f"via {via}" in procs.log(f"actor-{k}")
        stats_rows = last_row(run_dir / "replay_stats.csv")
        assert num(stats_rows, "replay/segments_stored") > 0
        assert num(stats_rows, "replay/batches_served") > 0
        assert "[evaluator] weights v" in procs.log("evaluator")
        assert (run_dir / "eval.csv").read_text().count("\n") >= 2  # header + a row
        evals = [EvalRecord.from_row(r) for r in csv.DictReader(open(run_dir / "eval.csv"))]
        assert all(math.isfinite(e.prior_return_mean) for e in evals)
        assert "no search (policy's mode)" in procs.log("evaluator")
        assert not Path(f"/dev/shm/{shm}").exists()  # the learner removed its slot

        # A learner resumed from the checkpoint continues its step count (replay restored from
        # its log; no actors: the limiter's restored credit pays for a few batches).
        procs.start("replay-resumed", "replay", "--run-dir", str(run_dir), "--bind", replay,
                    "--fsync", "none")
        p = procs.start("learner-resumed", "learner", "--config-json", cj, "--replay", replay,
                        "--bind", learner, "--run-dir", str(run_dir),
                        "--steps", str(final_step + 10), "--metrics-every-s", "3")
        assert p.wait(60) == 0, procs.log("learner-resumed")
        assert procs.stop(["replay-resumed"]) == {"replay-resumed": 0}
        log = procs.log("learner-resumed")
        assert "resumed from" in log and f"step {final_step}," in log
        assert f"stopped at learner step {final_step + 10}," in log
        assert (run_dir / "checkpoints" / f"ckpt-{final_step + 10:09d}.pt").exists()
        print(f"first run {first_run_s:.0f} s, total {time.monotonic() - t0:.0f} s")
    finally:
        procs.kill_all()
    out = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
    assert str(run_dir) not in out, f"processes left behind:\n{out}"


def test_reanalyse_role_renews_stored_targets_with_the_learners_weights(tmp_path):
    """replay + learner + actor + `lucidzero reanalyse`, real processes: the reanalyser takes
    the learner's weights over shm, searches stored rows again and the replay replaces their
    targets; every role stops cleanly on SIGTERM."""
    run_dir = tmp_path / "run"
    cfg = preset("smoke")
    cfg = replace(cfg, train=replace(cfg.train, publish_every=10, training_steps=1_000_000),
                  eval=replace(cfg.eval, prior_episodes=1))  # the evaluator's no-search episode
    cfg.write(run_dir)
    cj = str(run_dir / "config.json")
    replay, learner = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port_pair()}"
    shm = f"lz-re-{os.getpid()}"
    procs = Procs(run_dir)
    try:
        procs.start("replay", "replay", "--run-dir", str(run_dir), "--bind", replay,
                    "--fsync", "none", "--stats-every", "1")
        procs.start("learner", "learner", "--config-json", cj, "--replay", replay, "--bind",
                    learner, "--weights-shm", shm, "--run-dir", str(run_dir))
        procs.start("actor-0", "actor", "--config-json", cj, "--replay", replay, "--run-dir",
                    str(run_dir), "--id", "0", "--weights-shm", shm)
        procs.start("reanalyse", "reanalyse", "--config-json", cj, "--replay", replay,
                    "--weights-shm", shm, "--run-dir", str(run_dir), "--batch-size", "16",
                    "--metrics-every-s", "1")

        def renewed() -> bool:
            procs.check_alive()
            return num(last_row(run_dir / "replay_stats.csv"), "replay/targets_updated") >= 50

        wait_for(renewed, 120, "50 stored rows with reanalysed targets")
        codes = procs.stop(["actor-0", "reanalyse"])
        codes.update(procs.stop(["learner"]))
        codes.update(procs.stop(["replay"]))
        assert codes == dict.fromkeys(codes, 0), codes
        rows = last_row(run_dir / "reanalyse" / "reanalyse-0" / "metrics.csv")
        assert num(rows, "reanalyse/rows") >= 50 and num(rows, "reanalyse/weights_version") >= 1
        assert "[reanalyse 0] stopped:" in procs.log("reanalyse")
    finally:
        procs.kill_all()


@pytest.mark.parametrize("role", ["actor", "learner", "evaluator", "reanalyse"])
def test_a_role_refuses_a_config_json_edited_by_hand(tmp_path, role):
    """The hash in config.json is checked before anything connects: the role says which file
    and both hashes, and exits 2 (a config error), not with a traceback."""
    cfg = preset("smoke")
    path = cfg.write(tmp_path)
    body = json.loads(path.read_text())
    body["config"]["train"]["lr"] = 0.5  # edited by hand: the stored hash no longer fits
    path.write_text(json.dumps(body))
    addr = "tcp://127.0.0.1:9"
    links = {"actor": ["--replay", addr, "--learner", addr], "learner": ["--replay", addr],
             "evaluator": ["--learner", addr], "reanalyse": ["--replay", addr, "--learner", addr]}
    res = subprocess.run([sys.executable, "-m", "launch.cli", role, "--config-json", str(path),
                          *links[role], "--run-dir", str(tmp_path / "r")],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2, (res.stdout, res.stderr)
    assert "stored hash" in res.stderr and str(path) in res.stderr
    assert "Traceback" not in res.stderr
