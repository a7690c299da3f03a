"""Which (actor run id, seq) the replay holds: its dedupe state, and the snapshot of it that
outlives deleted log files (replay/server.py)."""

from __future__ import annotations

import msgpack


class SeqDedupe:
    """Which (run id, seq) are stored: per run id a low-water mark (every seq below it is
    stored) plus the set of stored seqs above it. Bounded: a gap that stays open while more than
    `max_above` later seqs arrive (a refused segment is never stored) is closed by moving the
    mark past it; and only the `max_runs` most recently active run ids are kept."""

    def __init__(self, max_above: int = 4096, max_runs: int = 100_000) -> None:
        self.max_above, self.max_runs = max_above, max_runs
        self.low: dict[str, int] = {}
        self.above: dict[str, set[int]] = {}

    def __contains__(self, key: tuple[str, int]) -> bool:
        run, seq = key
        if run not in self.low:
            return False
        return seq < self.low[run] or seq in self.above[run]

    def add(self, run: str, seq: int) -> None:
        if run not in self.low:
            self.low[run], self.above[run] = 0, set()
            if len(self.low) > self.max_runs:  # forget the least recently added run id
                oldest = next(iter(self.low))
                del self.low[oldest], self.above[oldest]
        else:  # keep recently active run ids last, for the pruning above
            self.low[run] = self.low.pop(run)
            self.above[run] = self.above.pop(run)
        if (run, seq) in self:
            return
        above = self.above[run]
        above.add(seq)
        self._advance(run)
        if len(above) > self.max_above:
            self.low[run] = min(above)
            self._advance(run)

    def _advance(self, run: str) -> None:
        above, low = self.above[run], self.low[run]
        while low in above:
            above.discard(low)
            low += 1
        self.low[run] = low

    def merge(self, other: SeqDedupe) -> None:
        """Union with another dedupe state (a snapshot of log files since deleted)."""
        for run, low in other.low.items():
            if run not in self.low:
                self.low[run], self.above[run] = low, set(other.above[run])
            else:
                merged = self.above[run] | other.above[run]
                self.low[run] = max(self.low[run], low)
                self.above[run] = {s for s in merged if s >= self.low[run]}
            self._advance(run)

    def to_bytes(self) -> bytes:
        return msgpack.packb({"v": 1, "runs": {r: [self.low[r], sorted(self.above[r])]
                                               for r in self.low}}, use_bin_type=True)

    @classmethod
    def from_bytes(cls, data: bytes) -> SeqDedupe:
        """Parse `to_bytes` output; ValueError if it is not that."""
        try:
            obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=0,
                                  ext_hook=lambda code, _: (_ for _ in ()).throw(ValueError()))
            runs = obj["runs"]
            out = cls()
            for run, (low, above) in runs.items():
                if not isinstance(run, str) or not isinstance(low, int) or low < 0:
                    raise ValueError("bad entry")
                out.low[run] = low
                out.above[run] = {int(s) for s in above if int(s) >= low}
        except Exception as e:  # msgpack and shape errors alike
            raise ValueError(f"not a dedupe snapshot: {type(e).__name__}: {e}") from None
        return out
