"""`lucidzero bench pipeline --json`: throughput and latency of the distributed runtime.

Every figure comes from real processes on loopback, measured in one run (so they share the
machine's conditions; on a shared 2-core machine, compare figures of one run with each other):

- ingest_mb_per_s: SEGMENT messages of the preset's size through a real `ReplayServer`
  (its own process, durable log with fsync off, limiter ratio off) until all are acked, beside
  zmq_loopback_mb_per_s: the same frames through a bare DEALER -> ROUTER that acks each one.
- weights_latency_ms_p50 (tcp, shm): from the learner's publish() call to a follower process
  holding the new version (announce + fetch over TCP; shared-memory slot polled every 1 ms).
  An actor picks weights up between moves, so add up to one move's time for an actor.
- learner_updates_per_s: the learner in the running system (replay + learner + 2 actors, the
  replay's default rate limiter) beside learner_synthetic_updates_per_s (the same Learner on
  in-memory batches, alone) and learner_starvation_frac (time waiting for batches / wall).
- actor_env_steps_per_s_1 / _2: env steps/s of 1 and of 2 actor processes together, searching
  with weights version 1, the learner paused (weights published once, no training; limiter off).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import zmq  # noqa: E402

from bench.procs import Procs, free_port, free_port_pair  # noqa: E402
from replay.buffer import make_replay  # noqa: E402
from replay.client import ReplayClient  # noqa: E402
from shared import wire  # noqa: E402
from shared.config import load_config  # noqa: E402
from shared.envs import make_spec  # noqa: E402
from shared.metrics import read_metrics  # noqa: E402
from shared.types import Segment  # noqa: E402
from shared.weights import (  # noqa: E402
    ShmWeightsWriter,
    WeightsClient,
    WeightsManifest,
    WeightsServer,
)

# torch (shared.models, actor/, learner/) is imported inside the benches that build a model: the
# spawned children (_raw_router, _weights_follower) import this module, and the follower has 3 s
# to import and connect before the first version is published.


def _config(preset: str, sets: list[str] | None):
    return load_config(preset, None, sets or [])


def _sample_segments(cfg, spec, n: int) -> list:
    """n segments of the preset's full segment length, random content, valid."""
    rng = np.random.default_rng(0)
    R, A = cfg.actor.segment_length, spec.num_actions
    if spec.frame_dtype == np.uint8:
        obs = rng.integers(0, 255, size=(R, *spec.frame_shape), dtype=np.uint8)
    else:
        obs = rng.standard_normal((R, *spec.frame_shape)).astype(np.float32)
    return [Segment(actor_run_id="bench", seq=i, episode_id=i, start_step=0, weights_version=-1,
                    obs=obs, actions=rng.integers(0, A, size=R).astype(np.int64),
                    rewards=np.ones(R, np.float32), policies=np.full((R, A), 1 / A, np.float32),
                    root_values=np.zeros(R, np.float32), ends_episode=False, terminated=False)
            for i in range(n)]


# ----------------------------------------------------------------------------------------------
# Ingest vs raw ZeroMQ
# ----------------------------------------------------------------------------------------------


def _raw_router(port: int, ready) -> None:
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    sock.setsockopt(zmq.RCVHWM, 256)
    sock.bind(f"tcp://127.0.0.1:{port}")
    ready.set()
    while True:
        ident, *frames = sock.recv_multipart(copy=False)
        if len(frames) == 1 and frames[0].bytes == b"stop":
            break
        sock.send_multipart([ident, *wire.ack_frames([0], False)])
    sock.close(0)


def _pump_window(send, recv_acks, frames_list: list, window: int) -> float:
    """Send all messages keeping `window` unacked; seconds until the last ack."""
    t0 = time.perf_counter()
    sent = acked = 0
    n = len(frames_list)
    while acked < n:
        while sent < n and sent - acked < window:
            send(frames_list[sent])
            sent += 1
        acked += recv_acks()
    return time.perf_counter() - t0


def _ratio_off(cfg):
    """cfg with the replay's samples-per-insert ratio off (no learner draws in these benches)."""
    return replace(cfg, replay=replace(cfg.replay, samples_per_insert=0.0))


def bench_ingest(cfg, spec, n_segments: int = 2000, window: int = 16) -> dict[str, float]:
    # 2000 smoke segments are 121 MB, ~0.2 s through raw ZeroMQ; 300 (18 MB) took 35 ms
    # there, too short to time: the ratio swung from 0.37 to 0.62 between runs.
    cfg = _ratio_off(cfg)  # before any frame carries its hash
    segs = _sample_segments(cfg, spec, n_segments)
    frames = [wire.segment_to_frames(s, cfg.config_hash()) for s in segs]
    mb = sum(sum(memoryview(f).nbytes for f in fr) for fr in frames) / 2**20

    # Raw DEALER -> ROUTER, an ack per message, in another process.
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    port = free_port()
    proc = ctx.Process(target=_raw_router, args=(port, ready), daemon=True)
    proc.start()
    ready.wait(30)
    dealer = zmq.Context.instance().socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(f"tcp://127.0.0.1:{port}")

    def raw_acks() -> int:
        dealer.recv_multipart()
        n = 1
        while dealer.poll(0):
            dealer.recv_multipart()
            n += 1
        return n

    raw_s = _pump_window(lambda f: dealer.send_multipart(f, copy=False), raw_acks, frames, window)
    dealer.send_multipart([b"stop"])
    proc.join(10)
    dealer.close(0)

    # A real replay server process (durable log, fsync off, limiter ratio off).
    tmp = Path(tempfile.mkdtemp(prefix="lz-bench-ingest-"))
    try:
        cfg.write(tmp)  # capacity must hold the segments: the preset's own is used as it is
        procs = Procs(tmp)
        rport = free_port()
        procs.start("replay", "replay", "--run-dir", str(tmp), "--bind",
                    f"tcp://127.0.0.1:{rport}", "--fsync", "none")
        client = ReplayClient(f"tcp://127.0.0.1:{rport}", "actor", cfg.config_hash(), "bench",
                              hello_timeout_ms=60_000)

        def replay_acks() -> int:
            return len(client.recv_acks(5000))

        replay_s = _pump_window(lambda f: client.sock.send_multipart(f, copy=False), replay_acks,
                               frames, window)
        client.close()
        procs.stop_all()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"ingest_mb_per_s": mb / replay_s, "zmq_loopback_mb_per_s": mb / raw_s,
            "ingest_vs_zmq": raw_s / replay_s, "ingest_segments_per_s": n_segments / replay_s,
            "segment_kb": 1024 * mb / n_segments, "ingest_window": window}


# ----------------------------------------------------------------------------------------------
# Weights latency
# ----------------------------------------------------------------------------------------------


def _weights_follower(addr: str, shm: str, config_hash: str, state_shapes, versions: int,
                      out_q) -> None:
    man = WeightsManifest.from_state_dict({k: np.zeros(s, np.float32) for k, s in state_shapes})
    tcp = WeightsClient(addr, config_hash, "bench-tcp", man, poll_s=3.0, log=lambda s: None)
    shm_c = WeightsClient(None, config_hash, "bench-shm", man, shm_name=shm, log=lambda s: None)
    got: dict[str, dict[int, float]] = {"tcp": {}, "shm": {}}
    end = time.time() + 60
    while time.time() < end and min(len(got["tcp"]), len(got["shm"])) < versions:
        for name, c in (("tcp", tcp), ("shm", shm_c)):
            snap = c.poll()
            if snap is not None:
                got[name][snap.version] = time.time()
        time.sleep(0.001)
    tcp.close()
    shm_c.close()
    out_q.put(got)


def bench_weights_latency(cfg, spec, versions: int = 15, interval_s: float = 0.3
                          ) -> dict[str, float]:
    from shared.models import build_model  # torch: see the imports at the top

    model = build_model(spec, cfg.model, cfg.train.value_scale)
    sd = model.state_dict()
    man = WeightsManifest.from_state_dict(sd)
    port = free_port_pair()
    addr = f"tcp://127.0.0.1:{port}"
    shm_name = f"lz-bench-{os.getpid()}"
    server = WeightsServer(addr, cfg.config_hash())
    writer = ShmWeightsWriter(shm_name, man)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    shapes = [(k, tuple(v.shape)) for k, v in sd.items()]
    proc = ctx.Process(target=_weights_follower,
                       args=(addr, shm_name, cfg.config_hash(), shapes, versions, q), daemon=True)
    proc.start()
    time.sleep(3.0)  # the follower imports and connects
    published: dict[int, float] = {}
    try:
        for v in range(1, versions + 1):
            with_noise = {k: t + 0.001 * v for k, t in sd.items()}
            published[v] = time.time()
            writer.publish(v, with_noise, v)
            server.publish(v, with_noise, v)
            time.sleep(interval_s)
        got = q.get(timeout=60)
    finally:
        proc.join(10)
        server.close()
        writer.close()
    out: dict[str, float] = {"weights_mb": man.nbytes / 2**20}
    for name in ("tcp", "shm"):
        lat = [1000 * (t - published[v]) for v, t in got[name].items() if v in published]
        out[f"weights_latency_ms_p50_{name}"] = float(np.median(lat)) if lat else float("nan")
        out[f"weights_latency_ms_max_{name}"] = float(np.max(lat)) if lat else float("nan")
        out[f"weights_versions_seen_{name}"] = len(lat)
    return out


# ----------------------------------------------------------------------------------------------
# Learner: synthetic and in the running system
# ----------------------------------------------------------------------------------------------


def bench_learner_synthetic(cfg, spec, updates: int = 40) -> dict[str, float]:
    # torch: see the imports at the top
    import torch

    from actor.self_play import SelfPlay
    from learner.trainer import Learner

    torch.set_num_threads(1)
    rb = make_replay(cfg, spec)
    sp = SelfPlay(cfg, spec, None, num_envs=cfg.actor.num_envs, seed=0, mode="random")
    while rb.num_transitions < max(cfg.train.batch_size * 4, 200):
        for seg in sp.play_move()[1]:
            rb.add(seg)
    sp.close()
    rng = np.random.default_rng(0)
    t = cfg.train
    batches = [rb.sample(t.batch_size, t.unroll_steps, t.td_steps, t.discount, rng)
               for _ in range(8)]
    learner = Learner(cfg, spec)
    for b in batches[:3]:
        learner.update(b)  # warm-up
    t0 = time.perf_counter()
    for i in range(updates):
        learner.update(batches[i % len(batches)])
    return {"learner_synthetic_updates_per_s": updates / (time.perf_counter() - t0)}


def _rows(path: Path) -> list[dict[str, str]]:
    return read_metrics(path) if path.exists() else []


def bench_running_system(cfg, seconds: float = 45.0, actors: int = 2) -> dict[str, float]:
    tmp = Path(tempfile.mkdtemp(prefix="lz-bench-system-"))
    procs = Procs(tmp)
    try:
        cfg.write(tmp)
        cj = str(tmp / "config.json")
        rport, lport = free_port(), free_port_pair()
        replay, learner = f"tcp://127.0.0.1:{rport}", f"tcp://127.0.0.1:{lport}"
        shm = f"lz-bench-sys-{os.getpid()}"
        procs.start("replay", "replay", "--run-dir", str(tmp), "--bind", replay, "--fsync", "none")
        procs.start("learner", "learner", "--config-json", cj, "--replay", replay, "--bind",
                    learner, "--weights-shm", shm, "--run-dir", str(tmp), "--steps", "100000000",
                    "--metrics-every-s", "5")
        for k in range(actors):
            procs.start(f"actor-{k}", "actor", "--config-json", cj, "--replay", replay,
                        "--learner", learner, "--weights-shm", shm, "--id", str(k),
                        "--run-dir", str(tmp), "--metrics-every-s", "5")
        end = time.monotonic() + 180
        while time.monotonic() < end:  # wait for training to start
            if any(r.get("phase") == "train" for r in _rows(tmp / "metrics.csv")):
                break
            time.sleep(1)
        time.sleep(seconds)
        rows = [r for r in _rows(tmp / "metrics.csv") if r.get("phase") == "train"][1:]
    finally:
        procs.stop_all()
        shutil.rmtree(tmp, ignore_errors=True)
    if not rows:
        return {"learner_updates_per_s": float("nan"), "learner_starvation_frac": float("nan")}

    def mean(key: str) -> float:
        vals = [float(r[key]) for r in rows if r.get(key)]
        return float(np.mean(vals)) if vals else float("nan")

    return {"learner_updates_per_s": mean("perf/updates_per_s"),
            "learner_starvation_frac": mean("learner/starvation_frac"),
            "learner_policy_lag": mean("learner/policy_lag"),
            "system_env_steps_per_s": mean("perf/env_steps_per_s"),
            "system_actors": actors, "system_window_s": 5.0 * len(rows)}


def bench_actors(cfg, spec, actors: int, seconds: float = 30.0) -> float:
    """Env steps/s of `actors` processes together with weights v1 and no training."""
    from shared.models import build_model  # torch: see the imports at the top

    tmp = Path(tempfile.mkdtemp(prefix="lz-bench-actors-"))
    procs = Procs(tmp)
    model = build_model(spec, cfg.model, cfg.train.value_scale)
    shm = f"lz-bench-act-{os.getpid()}-{actors}"
    writer = ShmWeightsWriter(shm, WeightsManifest.from_state_dict(model.state_dict()))
    writer.publish(1, model.state_dict(), 0)
    try:
        cfg = _ratio_off(cfg)
        cfg.write(tmp)
        cj = str(tmp / "config.json")
        rport = free_port()
        replay = f"tcp://127.0.0.1:{rport}"
        procs.start("replay", "replay", "--run-dir", str(tmp), "--bind", replay, "--fsync", "none")
        for k in range(actors):
            procs.start(f"actor-{k}", "actor", "--config-json", cj, "--replay", replay,
                        "--weights-shm", shm, "--id", str(k), "--run-dir", str(tmp),
                        "--metrics-every-s", "3")
        time.sleep(12.0 + seconds)  # start-up, then the measured window
        total = 0.0
        for k in range(actors):
            rows = [r for r in _rows(tmp / "actors" / f"actor-{k}" / "metrics.csv")
                    if float(r.get("actor/weights_version") or -1) >= 1][1:]
            rates = [float(r["perf/env_steps_per_s"]) for r in rows if r.get("perf/env_steps_per_s")]
            total += float(np.mean(rates[-max(1, int(seconds / 3) - 1):])) if rates else 0.0
    finally:
        procs.stop_all()
        writer.close()
        shutil.rmtree(tmp, ignore_errors=True)
    return total


def bench_pipeline(preset: str = "smoke", sets: list[str] | None = None) -> dict[str, Any]:
    """All the pipeline figures for one preset (see the module docstring)."""
    cfg = _config(preset, sets)
    spec = make_spec(cfg.env)
    t0 = time.monotonic()
    out: dict[str, Any] = {"preset": preset, "config_hash": cfg.config_hash(),
                           "cpu_count": os.cpu_count(), "load_avg_1m": os.getloadavg()[0]}
    out.update(bench_ingest(cfg, spec))
    out.update(bench_weights_latency(cfg, spec))
    out.update(bench_learner_synthetic(cfg, spec))
    out.update(bench_running_system(cfg))
    one = bench_actors(cfg, spec, 1)
    two = bench_actors(cfg, spec, 2)
    out.update({"actor_env_steps_per_s_1": one, "actor_env_steps_per_s_2": two,
                "actor_scaling_2_vs_1": two / one if one else float("nan")})
    out["targets_met"] = {
        "starvation<=0.10": bool(out["learner_starvation_frac"] <= 0.10),
        "shm_p50<=50ms": bool(out["weights_latency_ms_p50_shm"] <= 50),
        "tcp_p50<=250ms": bool(out["weights_latency_ms_p50_tcp"] <= 250),
        "2_actors>=1.7x": bool(out["actor_scaling_2_vs_1"] >= 1.7),
        "ingest>=50%_zmq": bool(out["ingest_vs_zmq"] >= 0.5),
    }
    out["bench_s"] = time.monotonic() - t0
    out["load_avg_1m_end"] = os.getloadavg()[0]
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}


if __name__ == "__main__":
    print(json.dumps(bench_pipeline(*sys.argv[1:2])))
