"""The replay core: the ring, the rate limiter, the durable log and its restore, priorities,
fresh targets and stats, without sockets (replay/server.py puts a ROUTER socket in front of it).

It takes validated segments (`take_segment`), holds them while the samples-per-insert limiter
refuses inserts, writes admitted ones to the log and the ring (`progress`), and answers sample
requests the limiter admits. Whatever it says to a peer goes through `reply(peer, frames)`, a
callable the caller passes: the server's ROUTER send, or in tests a list (`outbox`). Peers are
opaque hashable identities here (the ROUTER's ident bytes).
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import logging
import math
import time
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from replay.buffer import make_replay
from replay.client import BATCH_FIELDS
from replay.dedupe import SeqDedupe
from replay.limiter import limiter_for
from replay.log import SegmentLog
from shared import wire
from shared.config import RunConfig
from shared.envs import EnvSpec, policy_width_for
from shared.files import atomic_write
from shared.logs import say
from shared.types import Batch, Segment
from shared.wire import WireError

_log = logging.getLogger("replay.server")

MAX_BATCH_SIZE = 65536

Reply = Callable[[Hashable, Sequence[Any]], bool]
"""Send frames to a peer; False if they could not go (the peer's queue full, or it is gone)."""


def importance_weights(probs: np.ndarray, n: int, beta: float) -> np.ndarray:
    """Prioritized replay's importance-sampling weights (Schaul et al. 2016, Sec. 3.4):
    w_i = (n P(i))^-beta for samples drawn with probabilities `probs` from `n` rows, divided by
    the batch's largest, so they only ever scale a loss down. float32 [B]."""
    w = (n * probs.astype(np.float64)) ** -beta
    return (w / w.max()).astype(np.float32)


@dataclass
@dataclass
class _Held:
    """A validated segment waiting for the limiter (not yet logged, not yet acked)."""

    ident: Hashable
    seg: Segment
    frames: list[Any]
    nbytes: int
    transitions: int  # seg.num_transitions, counted once


@dataclass(frozen=True)
class RestoreReport:
    segments: int
    transitions: int
    skipped: int  # records that failed decoding or were repeats
    torn: int  # torn/corrupt records cut from the log
    seconds: float


class ReplayCore:
    """Ingests segments into a durable log and a `ReplayBuffer`, serves batches, reports stats;
    no sockets. The ring is rebuilt from the log on construction (`restore_report`).

    `reply(peer, frames)` sends a message (ACK, BATCH, ERROR) to a peer; without one, replies
    are appended to `outbox` as (peer, frames). Not thread-safe.
    """

    def __init__(self, cfg: RunConfig, spec: EnvSpec, run_dir: str | Path = "runs/replay", *,
                 fsync: str = "always", log_file_bytes: int = 64 << 20,
                 prioritized: bool | None = None, samples_per_insert: float | None = None,
                 min_size_to_sample: int | None = None, error_buffer: float | None = None,
                 sample_credit: float | None = None, max_held_segments: int = 256,
                 max_held_bytes: int = 512 << 20, seed: int = 0, reply: Reply | None = None,
                 log: Callable[[str], None] | None = None) -> None:
        self.cfg, self.spec = cfg, spec
        self.config_hash = cfg.config_hash()
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._print = log or say
        self.outbox: list[tuple[Hashable, list[Any]]] = []
        self._reply: Reply = reply or (lambda peer, frames: self.outbox.append(
            (peer, list(frames))) is None)
        # the limiter and sampling come from cfg.replay; the keyword arguments override it for
        # in-process servers (tests), the command line passes none
        self.prioritized = cfg.replay.prioritized if prioritized is None else bool(prioritized)
        self.rng = np.random.default_rng(seed)
        t = cfg.train
        # policy columns: per-actuator marginals for a factorized head (shared.envs)
        self.policy_width = policy_width_for(spec, cfg.model.policy_head)
        self.buffer = make_replay(cfg, spec)
        self.priority = np.zeros(self.buffer.capacity, dtype=np.float64)
        self._max_priority = 1.0

        self.limiter = limiter_for(cfg, self.buffer.capacity, samples_per_insert,
                                   min_size_to_sample, error_buffer, sample_credit)
        spi, error_buffer = self.limiter.samples_per_insert, self.limiter.error_buffer
        if not self.limiter.window_fits(cfg.actor.segment_length, t.batch_size):
            _log.warning("rate limiter window (error_buffer %.0f) is smaller than one segment "
                         "of %d transitions x %.2f plus a batch of %d; inserts will override it",
                         error_buffer, cfg.actor.segment_length, spi, t.batch_size)

        self.log = SegmentLog(self.run_dir / "replay", log_file_bytes, fsync=fsync)  # type: ignore[arg-type]
        self._dedupe_path = self.run_dir / "replay" / "dedupe.msgpack"
        self.dedupe = SeqDedupe()
        self._file_end: dict[int, int] = {}  # log file -> ring rows_written after its newest record
        self._evict_idle: tuple[int, float] = (-1, 0.0)  # (current file, rows_written - capacity
        # below which the last `_evict_files` scan stays true: nothing to delete)
        self._pending: dict[Hashable, tuple[int, int]] = {}  # peer -> (batch_size, seq), FIFO
        self._held: collections.deque[_Held] = collections.deque()
        self._held_keys: set[tuple[str, int]] = set()
        self._held_bytes = 0
        self.max_held_segments, self.max_held_bytes = max_held_segments, max_held_bytes
        self.counters: collections.Counter[str] = collections.Counter()
        self._t0 = time.monotonic()
        self._rates: collections.deque[tuple[float, ...]] = collections.deque()
        self._csv_columns: list[str] | None = None
        self._closed = False

        self.restore_report = self._restore()

    # ------------------------------------------------------------------------------------------
    # Restore
    # ------------------------------------------------------------------------------------------
    def _restore(self) -> RestoreReport:
        t0 = time.monotonic()
        segments = transitions = skipped = 0
        restore_limits = wire.Limits(max_frames=16, max_frame_bytes=1 << 31,
                                     max_total_bytes=1 << 32)
        for rec in self.log.replay():
            # a log written before protocol version 2 holds int32 actions: widened on the way in
            frames = wire.upgrade_v1_segment(rec.frames, restore_limits) or rec.frames
            try:
                seg = wire.decode_segment(frames, restore_limits,
                                          expected_obs_shape=self.spec.frame_shape,
                                          expected_num_actions=self.spec.num_actions,
                                          expected_policy_width=self.policy_width)
                if seg.num_rows > self.buffer.capacity:
                    raise WireError("bad_segment", "segment longer than the replay capacity")
            except WireError as e:
                _log.warning("replay log record %d@%d refused on restore: %s",
                             rec.file_no, rec.offset, e)
                skipped += 1
                continue
            if (seg.actor_run_id, seg.seq) in self.dedupe:
                skipped += 1
                continue
            self._store(seg, rec.file_no)
            segments += 1
            transitions += seg.num_transitions
        if self._dedupe_path.exists():
            try:
                self.dedupe.merge(SeqDedupe.from_bytes(self._dedupe_path.read_bytes()))
            except (ValueError, OSError) as e:
                _log.warning("ignoring %s: %s", self._dedupe_path, e)
        self.limiter.restore(self.limiter.inserts, self.buffer.num_transitions)
        self.counters.clear()
        self._evict_files()
        report = RestoreReport(segments, transitions, skipped, len(self.log.torn),
                               time.monotonic() - t0)
        cuts = ", ".join(f"file {r.file_no} at {r.offset}: {r.reason}" for r in self.log.torn)
        torn = f"; dropped a torn/corrupt tail ({cuts})" if cuts else "; no torn tail"
        self._print(f"restored {segments} segments, {transitions} transitions from "
                    f"{self.log.dir} ({self.buffer.num_transitions} held after FIFO eviction, "
                    f"{skipped} skipped){torn}")
        return report

    # ------------------------------------------------------------------------------------------
    # Loop

    # ------------------------------------------------------------------------------------------
    # Progress
    # ------------------------------------------------------------------------------------------
    def progress(self) -> None:
        """Commit waiting segments the limiter admits and answer waiting sample requests."""
        # Inserts free sample budget and samples free insert budget: go until neither moves.
        for _ in range(1000):
            stored = self._commit_held()
            served = self._serve_pending()
            if not stored and not served:
                break

    def note_rates(self, now: float) -> None:
        """Note the limiter's waits and a rate point (at most one a second, ~10 s kept)."""
        self.limiter.note_waiting(bool(self._held), bool(self._pending))
        if not self._rates or now - self._rates[-1][0] >= 1.0:
            self._rates.append(self._rate_point(now))
            while len(self._rates) > 2 and now - self._rates[1][0] > 10.0:
                self._rates.popleft()

    def forget(self, peer: Hashable) -> None:
        """Drop a gone peer's waiting sample request."""
        self._pending.pop(peer, None)

    @property
    def waiting(self) -> tuple[int, int]:
        """(segments waiting for the limiter, sample requests waiting)."""
        return len(self._held), len(self._pending)

    # ------------------------------------------------------------------------------------------
    # Segments and requests
    # ------------------------------------------------------------------------------------------
    def take_segment(self, ident: Hashable, seg: Segment, frames: Sequence[Any], nbytes: int,
                      transitions: int) -> None:
        """A validated SEGMENT: ack a repeat, or hold it for the limiter and the log."""
        if seg.num_rows > self.buffer.capacity:
            raise WireError("bad_segment", f"segment of {seg.num_rows} rows exceeds the replay "
                                           f"capacity of {self.buffer.capacity}")
        key = (seg.actor_run_id, seg.seq)
        if key in self.dedupe:
            self.counters["segments_duplicate"] += 1
            self._reply(ident, wire.ack_frames([seg.seq], True, run_id=seg.actor_run_id,
                                              config_hash=self.config_hash))
            return
        if key in self._held_keys:  # a resend of one still waiting: its ack will come
            self.counters["segments_duplicate_waiting"] += 1
            return
        if (len(self._held) >= self.max_held_segments
                or self._held_bytes + nbytes > self.max_held_bytes):
            self.counters["segments_dropped_busy"] += 1  # unacked: the actor resends it
            return
        self._held.append(_Held(ident, seg, list(frames), nbytes, transitions))
        self._held_keys.add(key)
        self._held_bytes += nbytes

    def on_sample(self, ident: Hashable, msg: wire.Message) -> None:
        b = msg.meta["batch_size"]
        if not 1 <= b <= MAX_BATCH_SIZE:
            raise WireError("bad_payload", f"batch_size must be in [1, {MAX_BATCH_SIZE}], got {b}")
        self.counters["sample_requests"] += 1
        self._pending.pop(ident, None)  # a newer request replaces a waiting one, at the back
        self._pending[ident] = (b, msg.seq)

    def _fresh(self, idx: np.ndarray, sampled_at: int, what: str) -> np.ndarray:
        """The mask of rows not overwritten since a batch drawn when `sampled_at` rows had been
        written (0: unknown, all kept); counts the stale ones as `<what>_stale`."""
        if not sampled_at:
            return np.ones(idx.size, dtype=bool)
        # the row's current content was written at absolute row `a`; keep it if a < sampled_at
        w, cap = self.buffer.rows_written, self.buffer.capacity
        a = w - 1 - ((w - 1 - idx) % cap)
        fresh = a < sampled_at
        self.counters[f"{what}_stale"] += int(idx.size - fresh.sum())
        return fresh

    def on_reanalyse_sample(self, ident: Hashable, msg: wire.Message) -> None:
        b = msg.meta["batch_size"]
        if not 1 <= b <= MAX_BATCH_SIZE:
            raise WireError("bad_payload", f"batch_size must be in [1, {MAX_BATCH_SIZE}], got {b}")
        if self.buffer.num_transitions < self.limiter.min_size_to_sample:
            raise WireError("not_ready", f"the replay holds {self.buffer.num_transitions} "
                                         f"transitions, fewer than its minimum size "
                                         f"{self.limiter.min_size_to_sample}; ask again later")
        batch = self.sample(b)
        arrays = {name: getattr(batch, name) for name in BATCH_FIELDS}
        self._reply(ident, wire.batch_to_frames(arrays, {"rows_written": self.buffer.rows_written},
                                               seq=msg.seq, config_hash=self.config_hash))
        self.counters["reanalyse_batches_served"] += 1

    def on_targets(self, msg: wire.Message) -> None:
        idx, rv, pol = wire.targets_from_message(msg)
        cap = self.buffer.capacity
        if idx.size and idx.max() >= cap:
            raise WireError("bad_payload", f"TARGETS index {idx.max()} >= capacity {cap}")
        if pol.shape[1] != self.policy_width:
            raise WireError("bad_shape", f"TARGETS policies have {pol.shape[1]} columns, this "
                                         f"run's targets have {self.policy_width}")
        fresh = self._fresh(idx, msg.seq, "targets")
        self.counters["targets_updated"] += self.buffer.set_targets(idx[fresh], rv[fresh],
                                                                    pol[fresh])

    def on_priorities(self, msg: wire.Message) -> None:
        idx, pri = wire.priorities_from_message(msg)
        cap = self.buffer.capacity
        if idx.size and idx.max() >= cap:
            raise WireError("bad_payload", f"PRIORITIES index {idx.max()} >= capacity {cap}")
        sampled_at = msg.seq
        if sampled_at:
            fresh = self._fresh(idx, sampled_at, "priorities")
            idx, pri = idx[fresh], pri[fresh]
        if idx.size:
            self.priority[idx] = pri
            self._max_priority = max(self._max_priority, float(pri.max()))
        self.counters["priorities_updated"] += int(idx.size)

    # ------------------------------------------------------------------------------------------
    # Inserts and samples
    # ------------------------------------------------------------------------------------------
    def _commit_held(self) -> int:
        done: list[_Held] = []
        lim = self.limiter
        while self._held:
            # The longest run of waiting segments that `can_insert` admits one after another
            # whatever the ring evicts meanwhile (its size-free test: inserts never wait with
            # the ratio off) goes to the log in one write, then into the ring, in order.
            group: list[_Held] = []
            n = 0
            for h in self._held:
                if lim.ratio_on and ((lim.inserts + n + h.transitions) * lim.samples_per_insert
                                     - lim.samples > lim.max_diff):
                    break
                group.append(h)
                n += h.transitions
            if not group:  # the head needs the limiter's full judgement
                h = self._held[0]
                if not lim.can_insert(h.transitions):
                    head = next(iter(self._pending.values()), None)
                    if head is None or lim.can_sample(head[0]):
                        break  # the learner is behind: the actors wait
                    self.counters["limiter_overrides"] += 1  # each side waits on the other
                group.append(h)
            for h in group:
                self._held.popleft()
                self._held_keys.discard((h.seg.actor_run_id, h.seg.seq))
                self._held_bytes -= h.nbytes
            placed = self.log.append_many([h.frames for h in group], sync=False)
            self._store_many([h.seg for h in group], [f for f, _ in placed],
                             [h.transitions for h in group])
            done += group
        if not done:
            return 0
        self.log.sync()  # one fsync for the group, before any of its acks
        # One ACK per peer and actor run for the group (ACK carries a list of seqs).
        acks: dict[tuple[Hashable, str], list[int]] = {}
        for h in done:
            acks.setdefault((h.ident, h.seg.actor_run_id), []).append(h.seg.seq)
        for (ident, run_id), seqs in acks.items():
            self._reply(ident, wire.ack_frames(seqs, False, run_id=run_id,
                                              config_hash=self.config_hash))
        self._evict_files()
        return len(done)

    def _store(self, seg: Segment, file_no: int, n: int | None = None) -> None:
        """Put a logged segment into the ring; `n`: its num_transitions, if counted already."""
        before = self.buffer.num_transitions
        if n is None:
            n = seg.num_transitions
        rows = self.buffer.add(seg, n)
        self.limiter.insert(n, evicted=before + n - self.buffer.num_transitions)
        self.priority[rows] = self._max_priority
        self.dedupe.add(seg.actor_run_id, seg.seq)
        self._file_end[file_no] = self.buffer.rows_written
        self.counters["segments_stored"] += 1
        self.counters["transitions_inserted"] += n

    def _store_many(self, segs: list[Segment], file_nos: list[int], ns: list[int]) -> None:
        """`_store` for each of segs in order, with one ring write per field for all."""
        if len(segs) == 1:
            self._store(segs[0], file_nos[0], ns[0])
            return
        before, written = self.buffer.num_transitions, self.buffer.rows_written
        rows = self.buffer.add_many(segs, ns)
        n = sum(ns)
        self.limiter.insert(n, evicted=before + n - self.buffer.num_transitions)
        self.priority[rows] = self._max_priority
        for seg, file_no in zip(segs, file_nos, strict=True):
            self.dedupe.add(seg.actor_run_id, seg.seq)
            written += seg.num_rows
            self._file_end[file_no] = written
        self.counters["segments_stored"] += len(segs)
        self.counters["transitions_inserted"] += n

    def _serve_pending(self) -> int:
        served = 0
        while self._pending:
            ident, (b, seq) = next(iter(self._pending.items()))
            if not self.limiter.can_sample(b):
                break
            del self._pending[ident]
            try:
                batch = self.sample(b)
            except Exception as e:  # a bug must not take the server down with it
                self.counters["internal_errors"] += 1
                _log.exception("replay: sampling a batch of %d failed", b)
                self._reply(ident, wire.error_frames("internal", f"{type(e).__name__}: {e}",
                                                    seq=seq, config_hash=self.config_hash))
                continue
            arrays = {name: getattr(batch, name) for name in BATCH_FIELDS}
            frames = wire.batch_to_frames(arrays, {"rows_written": self.buffer.rows_written},
                                          seq=seq, config_hash=self.config_hash)
            if self._reply(ident, frames):
                self.limiter.sample(b)
                self.counters["batches_served"] += 1
                self.counters["samples_served"] += b
                served += 1
        return served

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn now: uniformly, or with `prioritized` row i with probability
        P(i) = p_i^alpha / sum_k p_k^alpha and the importance weights of `importance_weights`."""
        t = self.cfg.train
        rows, weights = None, None
        if self.prioritized:
            cand = self.buffer.decision_rows()
            r = self.cfg.replay
            p = self.priority[cand] ** r.priority_alpha
            total = p.sum()
            if cand.size and total > 0:
                chosen = self.rng.choice(cand.size, size=batch_size, p=p / total)
                rows = cand[chosen]
                weights = importance_weights(p[chosen] / total, cand.size, r.priority_beta)
        batch = self.buffer.sample(batch_size, t.unroll_steps, t.td_steps, t.discount, self.rng,
                                   rows=rows, bootstrap_obs=t.reanalyse_fraction > 0,
                                   cut_off_policy=t.value_cut)
        if weights is not None:
            batch = dataclasses.replace(batch, importance_weights=weights)
        return batch

    def _evict_files(self) -> None:
        """Delete log files whose rows the ring has all overwritten (never the current one)."""
        gone_before = self.buffer.rows_written - self.buffer.capacity
        if gone_before <= 0:
            return
        current = self.log.current_file
        idle_file, idle_below = self._evict_idle
        if current == idle_file and gone_before < idle_below:
            return  # no file listing per insert: the oldest file is still needed
        first_kept = None
        numbers = self.log.file_numbers()
        for n in numbers:
            if n >= current or self._file_end.get(n, -1) > gone_before:
                first_kept = n
                break
        if first_kept is None or first_kept == numbers[0]:
            # Files below `current` take no more records, so this holds until the ring passes
            # the oldest file's end, or a rotation makes a new current file.
            end = self._file_end.get(first_kept, -1) if first_kept is not None else -1
            self._evict_idle = (current, end if first_kept is not None and first_kept < current
                                else math.inf)
            return
        # The deleted files' seqs must stay known: snapshot the dedupe state first.
        # durable under --fsync always: on disk before the log files it covers are deleted
        data = self.dedupe.to_bytes()
        atomic_write(self._dedupe_path, lambda f: f.write(data),
                     durable=self.log.fsync == "always")
        for n in self.log.delete_files_before(first_kept):
            self._file_end.pop(n, None)
            self.counters["log_files_deleted"] += 1

    # ------------------------------------------------------------------------------------------
    # Stats
    # ------------------------------------------------------------------------------------------
    def _rate_point(self, now: float) -> tuple[float, ...]:
        lim = self.limiter
        return (now, self.counters["transitions_inserted"], self.counters["samples_served"],
                lim.insert_wait_s, lim.sample_wait_s)

    def stats(self, peers: int = 0, auth_denied: int = 0,
              rejects: wire.RejectCounter | None = None) -> dict[str, float]:
        """Metrics under `replay/`: sizes, counters, rejections per code, rates and limiter wait
        fractions over the last ~10 s, uptime. The key set is fixed (CSV columns); `peers`,
        `auth_denied` and the refusals in `rejects` are the socket side's, which the core does
        not see."""
        now = time.monotonic()
        self.limiter.note_waiting(bool(self._held), bool(self._pending))
        cur = self._rate_point(now)
        old = self._rates[0] if self._rates else cur
        dt = cur[0] - old[0]
        if dt < 0.5:  # too short a window: fall back to the whole uptime
            old, dt = (self._t0, 0, 0, 0.0, 0.0), max(now - self._t0, 1e-9)
        c = self.counters
        out: dict[str, float] = {
            "replay/transitions": self.buffer.num_transitions,
            "replay/rows": self.buffer.size,
            "replay/capacity": self.buffer.capacity,
            "replay/off_policy_frac": self.buffer.off_policy_frac(),
            "replay/segments_received": c["segments_received"],
            "replay/segments_stored": c["segments_stored"],
            "replay/segments_duplicate": c["segments_duplicate"],
            "replay/segments_duplicate_waiting": c["segments_duplicate_waiting"],
            "replay/segments_waiting": len(self._held),
            "replay/segments_dropped_busy": c["segments_dropped_busy"],
            "replay/transitions_inserted": c["transitions_inserted"],
            "replay/sample_requests": c["sample_requests"],
            "replay/sample_requests_waiting": len(self._pending),
            "replay/batches_served": c["batches_served"],
            "replay/samples_served": c["samples_served"],
            "replay/priorities_updated": c["priorities_updated"],
            "replay/priorities_stale": c["priorities_stale"],
            "replay/reanalyse_batches_served": c["reanalyse_batches_served"],
            "replay/targets_updated": c["targets_updated"],
            "replay/targets_stale": c["targets_stale"],
            "replay/limiter_overrides": c["limiter_overrides"],
            "replay/send_failed": c["send_failed"],
            "replay/internal_errors": c["internal_errors"],
            "replay/inserts_per_s": (cur[1] - old[1]) / dt,
            "replay/samples_per_s": (cur[2] - old[2]) / dt,
            "replay/insert_wait_frac": min(1.0, (cur[3] - old[3]) / dt),
            "replay/sample_wait_frac": min(1.0, (cur[4] - old[4]) / dt),
            "replay/limiter_inserts": self.limiter.inserts,
            "replay/limiter_samples": self.limiter.samples,
            "replay/peers": peers,
            "replay/log_files": len(self.log.file_numbers()),
            "replay/log_bytes": self.log.disk_bytes(),
            "replay/log_files_deleted": c["log_files_deleted"],
            "replay/auth_denied": auth_denied,
            "replay/restored_segments": self.restore_report.segments,
            "replay/restored_transitions": self.restore_report.transitions,
            "replay/restored_torn": self.restore_report.torn,
            "replay/uptime_s": now - self._t0,
        }
        counts = rejects.snapshot("replay/") if rejects else {"replay/rejected/total": 0}
        for code in sorted(wire.CODES):
            out[f"replay/rejected/{code}"] = counts.get(f"replay/rejected/{code}", 0)
        out["replay/rejected/total"] = counts["replay/rejected/total"]
        return out

    def write_stats_row(self, row: dict[str, float]) -> None:
        """Append `row` (a `stats()`) to replay_stats.csv in the run dir."""
        path = self.run_dir / "replay_stats.csv"
        if self._csv_columns is None:
            self._csv_columns = ["wall_time", *row]
        new = not path.exists() or path.stat().st_size == 0
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self._csv_columns, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({"wall_time": f"{time.time():.3f}",
                        **{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()}})

    # ------------------------------------------------------------------------------------------
    def close(self, stats: Callable[[], dict[str, float]] | None = None) -> None:
        """Flush and close the log, write a last stats row (of `stats()`, default our own)."""
        if self._closed:
            return
        self._closed = True
        self.log.close()
        try:
            self.write_stats_row((stats or self.stats)())
        except OSError as e:
            _log.warning("could not write replay stats: %s", e)
