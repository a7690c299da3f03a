"""Samples-per-insert rate limiter with a minimum size (Reverb's SampleToInsertRatio + MinSize).

Units: an insert is one transition, a sample is one unroll (a batch of B is B samples), so
`samples_per_insert` is the replay ratio the learner sees: with B = 32 and 0.25 updates per
transition (inline training's default), 8 samples per insert.

As in Reverb, `diff = inserts * samples_per_insert - samples` must stay within
`offset +- error_buffer`, where `offset = samples_per_insert * min_size_to_sample`: sampling waits
while diff would fall below the window (the learner is ahead), inserting waits while it would
rise above it (the actors are ahead). Sampling also waits until the replay holds
`min_size_to_sample` transitions; below that size inserts are always allowed. With
`samples_per_insert <= 0` only the minimum size applies.

Requests are all-or-nothing (a batch of B, a segment of R transitions), so the window must hold
one of each: `2 * error_buffer >= samples_per_insert * R + B`, or both sides could wait on each
other forever. `window_fits` checks that.

Pretraining (paper Sec. IV: VAE and dynamics fitted on the bootstrap samples before any search)
draws `train.pretrain_steps` batches from the bootstrap data: `sample_credit` lowers the sampling
bound by that many samples, so the learner may draw them at once. The insert bound stays where it
was, so actors still playing random moves while the learner pretrains may add up to
(credit + error_buffer) / samples_per_insert more transitions (in one process none are played:
the credit lets every pretraining batch be drawn at once).

The limiter never blocks: the server asks `can_*`, holds what must wait, and tells the limiter
which sides are waiting (`note_waiting`) so the time spent blocked is measured on both sides.
"""

from __future__ import annotations

import time


class RateLimiter:
    """Bookkeeping and admission of inserts and samples; see the module docstring."""

    def __init__(self, samples_per_insert: float, min_size_to_sample: int,
                 error_buffer: float, clock=time.monotonic, sample_credit: float = 0.0) -> None:
        if min_size_to_sample < 0:
            raise ValueError("min_size_to_sample must be >= 0")
        if samples_per_insert > 0 and error_buffer <= 0:
            raise ValueError("error_buffer must be positive when samples_per_insert is")
        self.samples_per_insert = float(samples_per_insert)
        self.min_size_to_sample = int(min_size_to_sample)
        self.error_buffer = float(error_buffer)
        offset = max(self.samples_per_insert, 0.0) * self.min_size_to_sample
        # the credit widens the sampling side only: lowering the insert bound too would refuse
        # the inserts that bring the replay to its minimum size, while the learner waits for
        # that size before it draws anything (a deadlock)
        self.min_diff = offset - self.error_buffer - max(sample_credit, 0.0)
        self.max_diff = offset + self.error_buffer
        self.inserts = 0  # transitions inserted (restored ones included)
        self.samples = 0  # unrolls served
        self.deletes = 0  # transitions evicted
        self._clock = clock
        self._t0 = clock()
        self._last = self._t0
        self._insert_waiting = False
        self._sample_waiting = False
        self.insert_wait_s = 0.0
        self.sample_wait_s = 0.0

    @property
    def ratio_on(self) -> bool:
        return self.samples_per_insert > 0

    @property
    def size(self) -> int:
        """Transitions held, as the limiter counts them."""
        return self.inserts - self.deletes

    def window_fits(self, max_insert: int, max_sample: int) -> bool:
        """Whether an insert of `max_insert` and a sample of `max_sample` both fit the window."""
        if not self.ratio_on:
            return True
        return 2 * self.error_buffer >= self.samples_per_insert * max_insert + max_sample

    # ------------------------------------------------------------------------------------------
    def can_sample(self, n: int) -> bool:
        """Whether `n` samples may be served now."""
        if self.size < self.min_size_to_sample or self.size <= 0:
            return False
        if not self.ratio_on:
            return True
        return self.inserts * self.samples_per_insert - (self.samples + n) >= self.min_diff

    def can_insert(self, n: int) -> bool:
        """Whether `n` transitions may be inserted now."""
        if not self.ratio_on or self.size + n <= self.min_size_to_sample:
            return True
        return (self.inserts + n) * self.samples_per_insert - self.samples <= self.max_diff

    def insert(self, n: int, evicted: int = 0) -> None:
        self.inserts += int(n)
        self.deletes += int(evicted)

    def sample(self, n: int) -> None:
        self.samples += int(n)

    def restore(self, inserts: int, held: int) -> None:
        """Start from a restored replay: `inserts` transitions ever inserted, `held` still held.
        Samples are set so the window starts balanced (the learner is taken to have drawn what
        the ratio allowed), not with a burst of `samples_per_insert * inserts`."""
        self.inserts = int(inserts)
        self.deletes = int(inserts) - int(held)
        offset = (self.min_diff + self.max_diff) / 2
        self.samples = max(0, int(self.inserts * max(self.samples_per_insert, 0.0) - offset))

    # ------------------------------------------------------------------------------------------
    def note_waiting(self, insert_waiting: bool, sample_waiting: bool) -> None:
        """Tell the limiter which sides are waiting from now on; the time since the last call is
        charged to the sides that were waiting."""
        now = self._clock()
        dt = now - self._last
        if self._insert_waiting:
            self.insert_wait_s += dt
        if self._sample_waiting:
            self.sample_wait_s += dt
        self._last = now
        self._insert_waiting = bool(insert_waiting)
        self._sample_waiting = bool(sample_waiting)

    def snapshot(self) -> dict[str, float]:
        """Counters, with the waits charged up to now."""
        self.note_waiting(self._insert_waiting, self._sample_waiting)
        return {"inserts": self.inserts, "samples": self.samples, "deletes": self.deletes,
                "insert_wait_s": self.insert_wait_s, "sample_wait_s": self.sample_wait_s,
                "elapsed_s": self._last - self._t0}


def limiter_for(cfg, capacity: int, samples_per_insert: float | None = None,
                min_size_to_sample: int | None = None, error_buffer: float | None = None,
                sample_credit: float | None = None) -> RateLimiter:
    """The run's limiter (cfg: shared.config.RunConfig), from its `replay` section: by default
    (-1) `train.updates_per_env_step` x `train.batch_size` samples per insert, sampling from
    `train.bootstrap_samples` transitions on (at most the capacity), a window of one actor
    segment plus two batches; and a credit of the pretraining batches. The arguments override
    the config (tests, in-process servers)."""
    t, r = cfg.train, cfg.replay
    if samples_per_insert is None:
        samples_per_insert = r.samples_per_insert
    if samples_per_insert < 0:
        samples_per_insert = t.updates_per_env_step * t.batch_size
    spi = samples_per_insert
    if min_size_to_sample is None:
        min_size_to_sample = r.min_size
    min_size = t.bootstrap_samples if min_size_to_sample < 0 else min_size_to_sample
    if error_buffer is None:
        error_buffer = r.error_buffer
    if error_buffer < 0:
        error_buffer = max(spi, 0.0) * cfg.actor.segment_length + 2 * t.batch_size
    credit = (t.pretrain_steps * t.batch_size if spi > 0 else 0.0) if sample_credit is None \
        else sample_credit
    return RateLimiter(spi, min(min_size, capacity), error_buffer, sample_credit=credit)
