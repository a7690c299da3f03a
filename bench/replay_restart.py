"""`lucidzero bench replay-restart`: the time from `lucidzero replay` start to serving again over
a full log.

Fills a run directory's replay log with the replay capacity of transitions (the `hopper` pixel
preset: 100k transitions of 64x64x3 frames, ~1.2 GB) through the real `SegmentLog`, as the
server writes it (one SEGMENT message per record, 200-transition segments, an episode every
1000), then starts the real `lucidzero replay` process on it and times it from spawn to its
"listening" line and to its first answered STATS request. The log stays in the page cache
(written just before), as after a kill -9 and restart on the same host.

    lucidzero bench replay-restart [--preset hopper] [--json]
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from replay.client import ReplayClient
from replay.log import SegmentLog
from shared import wire
from shared.config import load_config
from shared.envs import make_spec, policy_width_for
from shared.types import Segment

ROOT = Path(__file__).resolve().parents[1]
EPISODE_SEGMENTS = 5


def write_log(run_dir: Path, preset: str = "hopper", sets: list[str] | None = None,
              transitions: int | None = None, seed: int = 0) -> dict:
    """Write `transitions` (default: the replay capacity) into `run_dir`'s replay log and its
    config.json; return what was written."""
    cfg = load_config(preset, None, list(sets or []))
    spec = make_spec(cfg.env)
    cfg.write(run_dir)
    total = cfg.train.replay_capacity if transitions is None else transitions
    seg_len = cfg.actor.segment_length
    rng = np.random.default_rng(seed)
    log = SegmentLog(run_dir / "replay", 64 << 20, fsync="none")
    list(log.replay())  # open for appends, as the server does
    written = segments = 0
    width = policy_width_for(spec, cfg.model.policy_head)
    policies = np.full((seg_len + 1, width), 1.0 / width, dtype=np.float32)
    while written < total:
        n = min(seg_len, total - written)
        ends = segments % EPISODE_SEGMENTS == EPISODE_SEGMENTS - 1 or written + n >= total
        rows = n + 1 if ends else n
        actions = rng.integers(0, spec.num_actions, size=rows).astype(np.int64)
        rewards = rng.standard_normal(rows).astype(np.float32)
        if ends:
            actions[-1], rewards[-1] = -1, 0.0
        obs = rng.integers(0, 256, size=(rows, *spec.frame_shape), dtype=np.uint8)
        seg = Segment(actor_run_id="bench", seq=segments,
                      episode_id=segments // EPISODE_SEGMENTS,
                      start_step=(segments % EPISODE_SEGMENTS) * seg_len, weights_version=0,
                      obs=obs, actions=actions, rewards=rewards, policies=policies[:rows],
                      root_values=rng.standard_normal(rows).astype(np.float32),
                      ends_episode=ends, terminated=False)
        log.append(wire.segment_to_frames(seg, cfg.config_hash(), spec.num_actions), sync=False)
        written += seg.num_transitions
        segments += 1
    log.close()
    return {"preset": preset, "transitions": written, "segments": segments,
            "log_bytes": log.disk_bytes(), "log_files": len(log.file_numbers()),
            "config_hash": cfg.config_hash()}


def time_restart(run_dir: Path, config_hash: str, timeout_s: float = 300.0) -> dict:
    """Start `lucidzero replay` on `run_dir` and time it to listening and to a STATS answer."""
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "launch.cli", "replay", "--run-dir", str(run_dir),
                          "--bind", "tcp://127.0.0.1:*", "--fsync", "none"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        address = restored = None
        assert p.stdout is not None
        for line in p.stdout:
            if m := re.search(r"restored (\d+) segments, (\d+) transitions", line):
                restored = (int(m.group(1)), int(m.group(2)))
            if m := re.search(r"listening on (\S+)", line):
                address = m.group(1)
                break
            if time.monotonic() - t0 > timeout_s:
                break
        listening_s = time.monotonic() - t0
        if address is None:
            raise RuntimeError(f"lucidzero replay did not start (rc {p.poll()})")
        client = ReplayClient(address, "monitor", config_hash, run_id="bench")
        try:
            stats = client.stats()
        finally:
            client.close()
        serving_s = time.monotonic() - t0
    finally:
        p.terminate()
        p.wait(30)
    return {"listening_s": round(listening_s, 3), "serving_s": round(serving_s, 3),
            "restored_segments": restored[0] if restored else None,
            "restored_transitions": restored[1] if restored else None,
            "held_transitions": int(stats["replay/transitions"])}


def bench_replay_restart(preset: str = "hopper", sets: list[str] | None = None,
                         transitions: int | None = None, run_dir: str | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="lz-restart-", dir=run_dir) as tmp:
        d = Path(tmp)
        t0 = time.monotonic()
        out = write_log(d, preset, sets, transitions)
        out["write_s"] = round(time.monotonic() - t0, 3)
        out.update(time_restart(d, out["config_hash"]))
    return out


if __name__ == "__main__":
    print(json.dumps(bench_replay_restart(*sys.argv[1:2])))
