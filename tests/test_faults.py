"""Fault tolerance with real processes: the 2-actor smoke run (replay, learner, 2 actors and the
evaluator through the real CLI, as tests/test_runtime.py starts them), then SIGKILL of an actor,
of the replay, of the learner and of the evaluator at different moments, each started again with
the same command.

Afterwards, against the replay's durable log (read with `SegmentLog` + `wire.decode_segment`):
every (run id, seq) any actor run recorded as acked is in the log exactly once (no loss, no
duplicate); the learner resumed from its latest checkpoint (step and weights version), its step
count never went below that and moved on; actors reconnected by themselves; each evaluator
incarnation appended whole rows to the one eval.csv. The figures go to
a table printed here (pytest -s) and to faults.json in the test's tmp dir.

Actors write summary.json (acked seqs as ranges) every --metrics-every-s while running, so a
killed actor leaves what it had recorded as acked up to a couple of seconds before the kill.
No timing is asserted; the timeouts only bound a broken run.
"""

from __future__ import annotations

import collections
import json
import os
import re
import time
from dataclasses import replace
from pathlib import Path

from bench.procs import Procs, free_port, free_port_pair, wait_for
from learner.loop import read_published_version
from learner.service import EnvStepCounter
from shared.config import preset
from shared.metrics import EvalRecord


def _eval_rows(run_dir: Path) -> int:
    """Complete rows of <run_dir>/eval.csv (the header and a row being written not counted)."""
    path = run_dir / "eval.csv"
    if not path.exists():
        return 0
    text = path.read_text()
    return max(0, text.count("\n") - 1)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


class AckBook:
    """Every (run id, seq) any actor run recorded as acked, merged from summary.json files."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.acked: dict[str, set[int]] = collections.defaultdict(set)
        self.reconnects: dict[str, int] = {}

    def read(self, k: int) -> dict:
        s = _read_json(self.run_dir / "actors" / f"actor-{k}" / "summary.json")
        if s:
            for a, b in s["acked_ranges"]:
                self.acked[s["run_id"]].update(range(a, b + 1))
            self.reconnects[s["run_id"]] = s["reconnects"]
        return s

    def snapshot(self) -> set[tuple[str, int]]:
        for k in (0, 1):
            self.read(k)
        return {(r, s) for r, seqs in self.acked.items() for s in seqs}


def _log_contents(run_dir: Path, spec) -> collections.Counter:
    from replay.log import SegmentLog
    from shared import wire

    log = SegmentLog(run_dir / "replay")
    counts = collections.Counter(
        (seg.actor_run_id, seg.seq) for seg in
        (wire.decode_segment(r.frames, wire.Limits(max_frame_bytes=1 << 30,
                                                   max_total_bytes=1 << 31),
                             expected_obs_shape=spec.frame_shape) for r in log.replay()))
    log.close()
    return counts


def _checkpoints(run_dir: Path) -> list[tuple[int, int]]:
    """(step, weights version) of each readable checkpoint, oldest first."""
    from learner.checkpoint import list_checkpoints, load_checkpoint

    out = []
    for p in list_checkpoints(run_dir):
        try:
            c = load_checkpoint(p)
        except Exception:  # noqa: BLE001 - one being replaced right now
            continue
        out.append((int(c["step"]), int(c["weights_version"])))
    return out


def test_sigkill_each_role_and_restart_keeps_every_acked_segment_once(tmp_path):
    from shared.envs import make_spec
    from shared.metrics import read_metrics

    t_start = time.monotonic()
    run_dir = tmp_path / "run"
    cfg = preset("smoke")
    # a budget it cannot finish first: the learner must still be training when it is stopped
    cfg = replace(cfg, train=replace(cfg.train, publish_every=10, training_steps=1_000_000),
                  actor=replace(cfg.actor, ack_timeout_s=3.0))
    spec = make_spec(cfg.env)
    cfg.write(run_dir)
    cj = str(run_dir / "config.json")
    replay, learner = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port_pair()}"
    shm = f"lz-faults-{os.getpid()}"
    procs = Procs(run_dir)
    book = AckBook(run_dir)
    events: list[dict] = []
    learner_kills: list[dict] = []

    def status() -> dict:
        return _read_json(run_dir / "status.json")

    def now() -> float:
        return round(time.monotonic() - t_start, 1)

    def versions(k: int) -> list[int]:
        return book.read(k).get("versions_received") or []

    def kill_and_restart(name: str, when: str) -> None:
        acked_before = book.snapshot()
        info: dict = {}
        if name == "learner":
            ck = _checkpoints(run_dir)[-1]
            info = {"status": status(), "rows": len(read_metrics(run_dir / "metrics.csv")),
                    "played": max(max(versions(k) or [0]) for k in (0, 1)),
                    "taken": {k: len(versions(k)) for k in (0, 1)}}
        procs.kill9(name)
        if name == "learner":
            info["checkpoint"] = _checkpoints(run_dir)[-1] if _checkpoints(run_dir) else ck
            # what the killed learner handed out, read once it is dead: the actors' own records
            # (`played` above) are written on a timer and can trail it by a version
            info["published"] = read_published_version(run_dir)
            learner_kills.append(info)
        events.append({"role": name, "when": f"{now()} s, {when}", "acked_before": acked_before})
        time.sleep(0.5)
        procs.start(name)

    def learner_step() -> int:
        return int(status().get("learner_step", 0))

    def past_a_new_checkpoint(after_step: int):
        def cond() -> bool:
            ck = _checkpoints(run_dir)
            return bool(ck) and ck[-1][0] > after_step and learner_step() > ck[-1][0]
        return cond

    try:
        # fsync always (the default): an ack means the record is on disk. A big log file so no
        # file is deleted by ring eviction during the run (every acked segment stays readable).
        procs.start("replay", "replay", "--run-dir", str(run_dir), "--bind", replay,
                    "--log-file-mb", "4096", "--stats-every", "5")
        procs.start("learner", "learner", "--config-json", cj, "--replay", replay, "--bind",
                    learner, "--weights-shm", shm, "--run-dir", str(run_dir),
                    "--steps", "1000000", "--metrics-every-s", "3")
        actor_args = ("--config-json", cj, "--replay", replay, "--run-dir", str(run_dir),
                      "--metrics-every-s", "1")
        procs.start("actor-0", "actor", *actor_args, "--id", "0", "--weights-shm", shm)
        procs.start("actor-1", "actor", *actor_args, "--id", "1", "--learner", learner)
        procs.start("evaluator", "evaluator", "--config-json", cj, "--weights-shm", shm,
                    "--run-dir", str(run_dir), "--every-updates", "20")
        eval_rows_at_kill: list[int] = []

        for rnd, k in ((1, 1), (2, 0)):
            # an actor (tcp weights in round 1, shm in round 2) once it has acked segments
            run_id = book.read(k).get("run_id")
            wait_for(lambda k=k, r=run_id: book.read(k).get("run_id") not in (None,)
                      and book.read(k).get("acked_count", 0) >= 3, 60,
                      f"actor-{k} to have 3 acked segments", procs)
            old = book.read(k)["run_id"]
            kill_and_restart(f"actor-{k}", f"round {rnd}, learner {status().get('phase', 'starting')} "
                                           f"step {learner_step()}")
            wait_for(lambda k=k, o=old: book.read(k).get("run_id", o) != o
                      and book.read(k).get("acked_count", 0) >= 2, 60,
                      f"the restarted actor-{k} to have acked segments", procs)

            # the replay, with the learner training (round 1) or just resumed (round 2)
            wait_for(lambda: status().get("phase") == "train", 90, "the learner to train",
                      procs)
            reconnects = {k2: book.read(k2).get("reconnects", 0) for k2 in (0, 1)}
            step_at_kill = learner_step()
            kill_and_restart("replay", f"round {rnd}, learner step {step_at_kill}")
            t_restart = time.monotonic()
            wait_for(lambda r=reconnects: all(book.read(k2).get("reconnects", 0) > r[k2]
                                               for k2 in (0, 1)), 60,
                      "both actors to reconnect to the restarted replay", procs)
            wait_for(lambda rnd=rnd: procs.log("replay").count("restored") >= rnd + 1, 30,
                      "the restarted replay's restore", procs)
            # the learner (its batch prefetcher and stats client) trains on by itself
            wait_for(lambda s0=step_at_kill: learner_step() >= s0 + 5, 90,
                      "the learner to train on after the replay restart", procs)
            events[-1]["when"] += (f"; learner trained on {time.monotonic() - t_restart:.1f} s "
                                   f"after the restart")

            # the learner, past a (new) checkpoint and training on
            wait_for(past_a_new_checkpoint(learner_kills[-1]["checkpoint"][0]
                                            if learner_kills else -1), 120,
                      "a new checkpoint and steps past it", procs)
            kill_and_restart("learner", f"round {rnd}, step {learner_step()} (checkpoint "
                                        f"{_checkpoints(run_dir)[-1][0]})")
            wait_for(lambda rnd=rnd: procs.log("learner").count("resumed from") >= rnd, 60,
                      "the learner to resume", procs)
            info = learner_kills[-1]
            # status.json still holds the killed learner's step: read the new metrics rows
            wait_for(lambda c=info["checkpoint"][0], r=info["rows"]: any(
                int(float(row["learner/step"])) >= c + 10
                for row in read_metrics(run_dir / "metrics.csv")[r:]), 90,
                "the resumed learner to train 10 steps", procs)
            info["resumed_step"] = int(float(read_metrics(run_dir / "metrics.csv")[-1][
                "learner/step"]))
            # The restarted learner numbers its weights above all the killed one handed out,
            # and actors take them (shm slot re-created, tcp fetch socket bound again).
            served = re.findall(r"serving restored weights as version (\d+)",
                                procs.log("learner"))
            assert len(served) == rnd, procs.log("learner")[-3000:]
            info["first_served_after"] = int(served[rnd - 1])
            wait_for(lambda v=info["first_served_after"]: all(
                max(versions(k2) or [0]) >= v for k2 in (0, 1)),
                90, "actors to take weights from the restarted learner", procs)
            info["first_taken_after"] = [next(v for v in versions(k2)
                                              if v >= info["first_served_after"])
                                         for k2 in (0, 1)]

            # the evaluator, once it has evaluated: restarted, it evaluates on (from the shm
            # slot of the restarted learner) and appends to the same eval.csv
            wait_for(lambda: _eval_rows(run_dir) >= 1, 90, "an evaluation", procs)
            eval_rows_at_kill.append(_eval_rows(run_dir))
            kill_and_restart("evaluator", f"round {rnd}, {eval_rows_at_kill[-1]} evaluations")
            wait_for(lambda n=eval_rows_at_kill[-1]: _eval_rows(run_dir) > n, 120,
                      "the restarted evaluator to evaluate", procs)

        codes = procs.stop(["actor-0", "actor-1", "evaluator"])
        codes.update(procs.stop(["learner"]))
        codes.update(procs.stop(["replay"]))
        assert codes == dict.fromkeys(codes, 0), codes
    finally:
        procs.kill_all()

    # ------------------------------------------------------------------------------------------
    acked = book.snapshot()
    in_log = _log_contents(run_dir, spec)
    dup_total = sum(n - 1 for n in in_log.values() if n > 1)
    lost = sorted(acked - set(in_log))
    rows = []
    for e in events:
        a = e.pop("acked_before")
        rows.append({**e, "kills": 1, "segments_acked": len(a),
                     "present_after": sum(1 for x in a if x in in_log),
                     "duplicates": sum(in_log[x] - 1 for x in a if in_log[x] > 1),
                     "losses": sum(1 for x in a if x not in in_log)})
    rows.append({"role": "all (end of run)", "when": f"{now()} s", "kills": len(events),
                 "segments_acked": len(acked), "present_after": len(acked & set(in_log)),
                 "duplicates": dup_total, "losses": len(lost)})

    # the learner: each restart resumed from the newest checkpoint, never went below it, and
    # numbered its weights above every version handed out before
    resumed_lines = [ln for ln in procs.log("learner").splitlines() if "resumed from" in ln]
    all_steps = [int(float(r["learner/step"])) for r in read_metrics(run_dir / "metrics.csv")]
    bounds = [0] + [i["rows"] for i in learner_kills] + [len(all_steps)]
    incarnations = [all_steps[a:b] for a, b in zip(bounds, bounds[1:], strict=False)]
    final = _read_json(run_dir / "status.json")
    learner_info = [{"step_before_kill": i["status"]["learner_step"],
                     "checkpoint_step": i["checkpoint"][0],
                     "checkpoint_version": i["checkpoint"][1],
                     "steps_redone": i["status"]["learner_step"] - i["checkpoint"][0],
                     "max_version_played_before_kill": i["played"],
                     "max_version_published_before_kill": i["published"],
                     "first_version_served_after": i["first_served_after"],
                     "first_versions_taken_after": i["first_taken_after"],
                     "step_10+_after_resume": i["resumed_step"]} for i in learner_kills]
    summaries = [_read_json(run_dir / "actors" / f"actor-{k}" / "summary.json") for k in (0, 1)]
    out = {"rows": rows, "learner_kills": learner_kills and learner_info,
           "learner_final": {"step": final["learner_step"], "version": final["weights_version"]},
           "actor_runs": len(book.acked), "log_records": sum(in_log.values()),
           "actors_at_end": [{k: s[k] for k in ("run_id", "reconnects", "resends", "duplicates",
                                                 "acked_count", "acked_sha256")}
                             for s in summaries], "test_s": now()}
    (tmp_path / "faults.json").write_text(json.dumps(out, indent=1) + "\n")
    cols = ["role", "when", "kills", "segments_acked", "present_after", "duplicates", "losses"]
    print("\n" + " | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols))
    for i in learner_info:
        print("learner kill: " + json.dumps(i))
    print(f"faults.json: {tmp_path / 'faults.json'}")

    assert len(book.acked) == 4, "two actors, each killed once and started again"
    assert not lost, f"{len(lost)} acked segments missing from the log, e.g. {lost[:5]}"
    assert dup_total == 0, [x for x, n in in_log.items() if n > 1][:5]
    assert all(r["losses"] == 0 and r["duplicates"] == 0 for r in rows)
    assert all(s["reconnects"] >= 1 for s in summaries), "actors reconnect by themselves"
    assert len(resumed_lines) == len(learner_kills) == 2
    for line, i, inc in zip(resumed_lines, learner_kills, incarnations[1:], strict=True):
        step, version = i["checkpoint"]
        assert f"step {step}, weights version {version}" in line, (line, i["checkpoint"])
        assert inc and min(inc) >= step, "a resumed learner went below its checkpoint"
        assert i["published"] >= i["played"], "actors played a version nobody published"
        assert i["first_served_after"] > i["published"], "a weights version number was reused"
    for k in (0, 1):
        got = versions(k)
        assert got == sorted(set(got)), f"actor-{k} took a version number twice or went back: {got}"
    assert all(inc == sorted(inc) for inc in incarnations), "a step count went backwards"
    # the evaluator: killed twice, each incarnation wrote whole EvalRecord rows to one eval.csv
    evals = [EvalRecord.from_row(r) for r in read_metrics(run_dir / "eval.csv")]
    assert len(eval_rows_at_kill) == 2 and len(evals) > eval_rows_at_kill[-1]
    assert all(e.weights_version >= 1 and e.env_steps > 0 for e in evals)
    assert final["learner_step"] > learner_kills[-1]["checkpoint"][0]


def test_shm_reader_reattaches_to_a_restarted_learners_slot():
    """A SIGKILLed learner's slot is unlinked by its resource tracker (or replaced by the next
    learner's writer); a follower still mapping it must notice and attach to the new one."""
    import numpy as np

    from shared.weights import ShmWeightsWriter, WeightsClient, WeightsManifest

    state = {"w": np.zeros(3, np.float32)}
    man = WeightsManifest.from_state_dict(state)
    name = f"lz-test-reattach-{os.getpid()}"
    first = ShmWeightsWriter(name, man)
    first.publish(5, state)
    client = WeightsClient(None, "h", "r", man, shm_name=name, log=lambda s: None)
    writers = [first]
    try:
        assert client.poll().version == 5
        for how in ("unlinked", "replaced"):
            if how == "unlinked":  # what the killed learner's resource tracker does
                os.unlink(f"/dev/shm/{name}")
            new = ShmWeightsWriter(name, man)  # "replaced": takes over the stale name
            writers.append(new)
            v = client.have + 1
            new.publish(v, {"w": np.full(3, v, np.float32)})
            end, snap = time.monotonic() + 5, None
            while snap is None and time.monotonic() < end:
                snap = client.poll()
                time.sleep(0.05)
            assert snap is not None and snap.version == v, how
            assert float(snap.tensors["w"][0]) == v
    finally:
        client.close()
        for w in writers[::-1]:
            w.close()


def test_learner_restart_over_a_torn_newest_checkpoint_resumes_from_the_previous(tmp_path,
                                                                                caplog):
    """A kill inside save_checkpoint leaves a .tmp (never a ckpt name, thanks to the rename);
    a torn newest file (a disk that lost its tail) is skipped for the one before. The restarted
    learner takes that one's step, optimizer state and weights, and numbers its next weights
    version above every version it had published before the crash."""
    import threading

    import torch

    from learner.checkpoint import learner_payload, list_checkpoints, save_checkpoint
    from learner.loop import write_published_version
    from learner.service import learner_loop
    from learner.trainer import Learner
    from replay.server import ReplayServer
    from shared.envs import make_spec

    cfg = preset("smoke")
    spec = make_spec(cfg.env)
    run_dir = tmp_path / "run"
    trained = Learner(cfg, spec)
    for step, version in ((100, 11), (200, 21)):
        trained.step, trained.weights_version = step, version
        trained.opt.param_groups[0]["lr"] = step * 1e-6  # optimizer state that differs too
        with torch.no_grad():
            next(trained.model.parameters()).add_(1.0)  # the two checkpoints differ
        save_checkpoint(run_dir, step, learner_payload(trained, {"env_steps": step * 2}))
        if step == 100:
            want = {k: v.clone() for k, v in trained.model.state_dict().items()}
    write_published_version(run_dir, 24)  # versions 22..24 went out after the last checkpoint
    newest = list_checkpoints(run_dir)[-1]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 3])  # torn
    (newest.parent / ".ckpt-000000300.pt.tmp").write_bytes(b"half a checkpoint")  # killed mid-save

    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path / "replay", fsync="none",
                       stats_every_s=3600, log=lambda s: None)
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    thread.start()
    lines: list[str] = []
    try:
        loop = learner_loop(cfg, run_dir, srv.address, bind=None, log=lines.append)
        try:
            assert loop.learner.step == 100 and loop.source.counter.total == 200
            for k, v in loop.learner.model.state_dict().items():
                assert torch.equal(v, want[k]), k
            assert loop.learner.opt.param_groups[0]["lr"] == 100 * 1e-6, "optimizer state"
            assert loop.publish() == 25, "a version number published before was reused"
        finally:
            loop.close()
    finally:
        srv.stop()
        thread.join(10)
        srv.close()
    assert any("skipping unreadable" in r.getMessage() for r in caplog.records)
    assert any("resumed from" in ln and "ckpt-000000100.pt: step 100, weights version 11" in ln
               for ln in lines), lines
    assert any("versions up to 24" in ln for ln in lines), lines


def test_env_step_counter_survives_restarts_and_counts_simulator_steps():
    """The learner's env steps come from the replay's insert counter: monotone across a replay
    restart (its counter starts again from 0) and a learner resume (the first look is already
    counted), each transition worth env.action_repeat simulator steps."""
    c = EnvStepCounter(per_transition=2)
    assert c.update({"replay/transitions_inserted": 100}) == 200
    assert c.update({}) == 200  # a STATS reply without the counter changes nothing
    assert c.update({"replay/transitions_inserted": 150}) == 300
    assert c.update({"replay/transitions_inserted": 10}) == 320  # the replay started again
    resumed = EnvStepCounter(320.0, resumed=True, per_transition=2)
    assert resumed.update({"replay/transitions_inserted": 500}) == 320  # counted before
    assert resumed.update({"replay/transitions_inserted": 510}) == 340
