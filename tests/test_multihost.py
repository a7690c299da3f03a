"""Two hosts, as the README's separate-host commands run them, over CURVE, through a link cut.

Host A (network namespace ns1, 10.77.0.1): `launch/local.sh` with LUCIDZERO_HOST=10.77.0.1 and
--keys (replay + learner, no local actors). Host B (ns2, 10.77.0.2): `launch/actor_host.sh` with
two actors and its own keys. Both directories come from one `lucidzero keys` run, copied as the
README says. Once both actors stream segments and play with weights fetched over CURVE, the
link is cut (veth down in ns2) for longer than the ZMTP heartbeat timeout, so both ends drop
the connection, then restored. Then: every segment each actor made was acked, and the replay's
log holds each (run id, seq) exactly once: nothing lost, nothing doubled.

The namespaces and their addresses exist only for the test (tests/netns_util.py); it skips,
saying why, where they cannot be made (not root).
"""

from __future__ import annotations

import collections
import csv
import json
import os
import re
import shutil
import time
from pathlib import Path

import pytest
from netns_util import NetnsPair, skip_reason

ROOT = Path(__file__).resolve().parents[1]
CUT_S = 15  # > the replay connection's 10 s heartbeat timeout: both ends drop it
ENV = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
       "PYTHONUNBUFFERED": "1", "LUCIDZERO_SKIP_APT": "1"}
_METRICS = re.compile(r"\[actor (\d+)\] env steps (\d+) .*?weights v(-?\d+), sent (\d+) acked "
                      r"(\d+) unacked (\d+) resends (\d+)")


def _read(path: Path, start: int = 0) -> str:
    if not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(start)
        return f.read().decode(errors="replace")


def _acked(log: str) -> int:
    """The actor's acked count in the last metrics line of `log` (-1 if none)."""
    lines = _METRICS.findall(log)
    return int(lines[-1][4]) if lines else -1


def _wait(cond, timeout_s: float, what: str, alive) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        alive()
        if cond():
            return
        time.sleep(0.5)
    raise AssertionError(f"timed out ({timeout_s} s) waiting for {what}")


def test_actor_host_over_curve_loses_and_doubles_nothing_across_a_link_cut(tmp_path):
    reason = skip_reason()
    if reason:
        pytest.skip(f"network namespaces unavailable: {reason}")
    from launch.cli import main as cli_main
    from replay.log import SegmentLog
    from shared import wire

    # Keys, made once and copied to each host (here: two folders).
    keys = tmp_path / "keys"
    assert cli_main(["keys", "--out", str(keys), "--name", "actor-host"]) == 0
    host_a, host_b = tmp_path / "host-a", tmp_path / "host-b"
    shutil.copytree(keys / "server", host_a / "keys")
    shutil.copytree(keys / "actor-host", host_b / "keys")
    run_a, run_b = host_a / "run", host_b / "run"

    with NetnsPair() as net:
        a = net.addr1
        learner = net.popen(
            net.ns1, "env", f"LUCIDZERO_HOST={a}", "bash", "launch/local.sh", "--preset", "smoke",
            "--run-dir", str(run_a), "--actors", "0", "--no-eval", "--steps", "1000000",
            "--keys", str(host_a / "keys"), log=tmp_path / "local.log", env=ENV)
        actors = None

        def alive() -> None:
            for name, p in (("local.sh", learner), ("actor_host.sh", actors)):
                if p is not None and p.poll() is not None:
                    logs = "".join(f"\n--- {f}\n{_read(f)[-2000:]}" for f in sorted(
                        tmp_path.glob("host-*/run/logs/*.log")))
                    raise AssertionError(f"{name} exited {p.returncode}:\n"
                                         f"{_read(tmp_path / 'local.log')[-2000:]}"
                                         f"{_read(tmp_path / 'actor_host.log')[-2000:]}{logs}")

        _wait(lambda: "listening on" in _read(run_a / "logs" / "replay.log")
              and (run_a / "config.json").exists(), 90, "the replay on host A", alive)
        assert f"tcp://{a}:5555" in _read(run_a / "logs" / "replay.log")
        shutil.copy(run_a / "config.json", host_b / "config.json")  # as the README says
        actors = net.popen(
            net.ns2, "bash", "launch/actor_host.sh", "--replay", f"tcp://{a}:5555",
            "--learner", f"tcp://{a}:5557", "--config-json", str(host_b / "config.json"),
            "--actors", "2", "--run-dir", str(run_b), "--keys", str(host_b / "keys"),
            log=tmp_path / "actor_host.log", env=ENV)
        actor_logs = [run_b / "logs" / f"actor-{k}.log" for k in (100, 101)]

        def streaming() -> bool:
            return all("via tcp" in _read(f) and _acked(_read(f)) > 0 for f in actor_logs)

        _wait(streaming, 120, "both actors to play with weights fetched over CURVE and have "
                              "segments acked", alive)

        # Cut the link for longer than the heartbeat timeout, then restore it.
        acked_at_cut = [_acked(_read(f)) for f in actor_logs]
        offsets = [f.stat().st_size for f in actor_logs]
        net.set_link(False)
        t_cut = time.monotonic()
        time.sleep(CUT_S)
        net.set_link(True)
        cut_s = time.monotonic() - t_cut
        alive()

        def delivered_after_cut() -> bool:
            return all(_acked(_read(f, off)) > n + 4 for f, off, n in
                       zip(actor_logs, offsets, acked_at_cut, strict=True))

        _wait(delivered_after_cut, 60, "both actors to be acked again after the cut", alive)
        after = [_read(f, off) for f, off in zip(actor_logs, offsets, strict=True)]

        actors_rc = net.stop(actors, 60)  # each actor drains its window first
        learner_rc = net.stop(learner, 150)  # learner checkpoint, then the replay
        assert actors_rc is not None and learner_rc is not None, "a launcher had to be killed"

    # Each actor: everything it made was acked, nothing left over.
    summaries = [json.loads((run_b / "actors" / f"actor-{k}" / "summary.json").read_text())
                 for k in (100, 101)]
    for s in summaries:
        assert s["unacked_at_exit"] == 0, s
        assert s["segments_sent"] == s["segments_acked"] > 0, s
        assert s["versions_received"], s  # weights over CURVE
    # The cut was felt: the actors resent what the dropped connection held.
    resent = [re.findall(r"replay reconnected: resending (\d+) unacked", t) for t in after]
    assert any(s["reconnects"] >= 1 for s in summaries), (summaries, after)
    assert sum(s["resends"] for s in summaries) > 0, summaries

    # The replay's durable log: each (run id, seq) once, and exactly the actors' seqs 0..n-1.
    counts = collections.Counter()
    for rec in SegmentLog(run_a / "replay").replay():
        seg = wire.decode_segment(rec.frames)
        counts[(seg.actor_run_id, seg.seq)] += 1
    doubled = {k: n for k, n in counts.items() if n > 1}
    assert not doubled, f"stored twice: {doubled}"
    for s in summaries:
        seqs = sorted(seq for run, seq in counts if run == s["run_id"])
        assert seqs == list(range(s["segments_acked"])), (s, seqs[-5:])
    assert set(run for run, _ in counts) == {s["run_id"] for s in summaries}
    with open(run_a / "replay_stats.csv") as f:
        stats = list(csv.DictReader(f))[-1]
    assert int(stats["replay/log_files_deleted"]) == 0  # the log read above is complete
    assert int(stats["replay/segments_stored"]) == len(counts)
    assert int(stats["replay/auth_denied"]) == 0
    print(f"cut {cut_s:.1f} s; acked {[s['segments_acked'] for s in summaries]}, resends "
          f"{[s['resends'] for s in summaries]}, reconnects "
          f"{[s['reconnects'] for s in summaries]}, resent on reconnect {resent}, replay "
          f"duplicates {stats['replay/segments_duplicate']}, stored {len(counts)}")
