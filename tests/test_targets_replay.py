"""replay.buffer and replay.targets: the ring, its links, frame stacks, K-step unrolls and n-step
value targets, checked against the plain per-episode loop (nstep_value_targets_loop).

Episodes are written as shared.types.Segment pieces of random lengths, interleaved in the ring
with other episodes of other actors, as the replay server receives them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from replay.buffer import ReplayBuffer
from replay.targets import nstep_value_targets, nstep_value_targets_loop
from shared.envs import FrameStacker
from shared.types import Segment

A = 5  # joint actions
D = 3  # state size
GAMMA = 0.9


@dataclass
class Episode:
    """One episode as the actor saw it; rows 0..R-1 (the last is the final row if `complete`)."""

    actor: str
    eid: int
    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    policies: np.ndarray
    root_values: np.ndarray
    complete: bool
    terminated: bool
    rows: np.ndarray | None = None  # ring index of each step once written

    @property
    def R(self) -> int:
        return int(self.actions.shape[0])

    def loop_targets(self, n: int) -> np.ndarray:
        """The plain loop's z_t for every row. An unfinished episode of R rows is, for the
        targets, a truncated one of R-1 transitions: the sum stops at the last row held and
        bootstraps from its root value."""
        r = self.rewards.astype(np.float64)
        v = self.root_values.astype(np.float64)
        T = self.R - 1
        return np.array(nstep_value_targets_loop(list(r[:T]), list(v[:T + 1]),
                                                 self.terminated, n, GAMMA))


def make_episode(rng: np.random.Generator, actor: str, eid: int, T: int, *, complete: bool = True,
                 terminated: bool = False, nan_frac: float = 0.2, pixels: tuple | None = None,
                 final_value_nan: bool = True) -> Episode:
    """T transitions; complete episodes get a final row (action -1, reward 0, zero policy)."""
    R = T + 1 if complete else T
    if pixels is None:
        obs = rng.standard_normal((R, D)).astype(np.float32)
    else:
        # frame s is filled with a value that names its episode and step
        obs = np.empty((R, *pixels), dtype=np.uint8)
        for s in range(R):
            obs[s] = (eid * 37 + s * 5 + 1) % 256
    actions = rng.integers(0, A, size=R).astype(np.int64)
    rewards = rng.normal(size=R).astype(np.float32)
    policies = rng.dirichlet(np.ones(A), size=R).astype(np.float32)
    root_values = rng.normal(size=R).astype(np.float32)
    root_values[rng.random(R) < nan_frac] = np.nan
    if complete:
        actions[-1], rewards[-1] = -1, 0.0
        policies[-1] = 0.0
        if final_value_nan:
            root_values[-1] = np.nan
    return Episode(actor, eid, obs, actions, rewards, policies, root_values, complete,
                   terminated and complete)


def split_segments(ep: Episode, rng: np.random.Generator, max_pieces: int = 4) -> list[Segment]:
    """Cut an episode into consecutive segments at random points."""
    k = int(rng.integers(1, min(max_pieces, ep.R) + 1))
    cuts = np.sort(rng.choice(np.arange(1, ep.R), size=k - 1, replace=False)) if k > 1 else []
    bounds = [0, *[int(c) for c in cuts], ep.R]
    segs = []
    for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        last = i == len(bounds) - 2
        segs.append(Segment(
            actor_run_id=ep.actor, seq=i, episode_id=ep.eid, start_step=a, weights_version=3,
            obs=ep.obs[a:b], actions=ep.actions[a:b], rewards=ep.rewards[a:b],
            policies=ep.policies[a:b], root_values=ep.root_values[a:b],
            ends_episode=last and ep.complete, terminated=last and ep.terminated))
    return segs


def write_interleaved(buf: ReplayBuffer, episodes: list[Episode], rng: np.random.Generator) -> None:
    """Add every episode's segments, interleaving episodes at random (each in its own order),
    and record each episode's ring rows."""
    queues = [(ep, split_segments(ep, rng)) for ep in episodes]
    rows: dict[int, list[np.ndarray]] = {id(ep): [] for ep in episodes}
    while any(q for _, q in queues):
        live = [i for i, (_, q) in enumerate(queues) if q]
        ep, q = queues[int(rng.choice(live))]
        rows[id(ep)].append(buf.add(q.pop(0)))
    for ep in episodes:
        ep.rows = np.concatenate(rows[id(ep)])


def _buffer(capacity: int = 10_000, frame_shape=(D,), dtype=np.float32, P: int = A,
            frame_stack: int = 1) -> ReplayBuffer:
    return ReplayBuffer(capacity, frame_shape, dtype, A, policy_entries=P, frame_stack=frame_stack)


def _random_episodes(rng, count: int, max_T: int = 12) -> list[Episode]:
    eps = []
    for i in range(count):
        kind = i % 3  # terminated, truncated, unfinished
        T = int(rng.integers(1, max_T + 1))
        eps.append(make_episode(rng, actor=f"actor{i % 2}", eid=i, T=T, complete=kind < 2,
                                terminated=kind == 0, final_value_nan=bool(rng.random() < 0.7)))
    return eps


def _assert_targets_match(z, m, want):
    """Where the loop's target is a number the mask is 1 and z equals it; NaN -> mask 0."""
    finite = np.isfinite(want)
    np.testing.assert_array_equal(m, finite.astype(np.float64))
    np.testing.assert_allclose(z[finite], want[finite], rtol=1e-9, atol=1e-9)


# ----------------------------------------------------------------------------------------------
# n-step value targets
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 7, 50])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nstep_targets_equal_plain_loop(n, seed):
    rng = np.random.default_rng(seed)
    episodes = _random_episodes(rng, 12)
    buf = _buffer()
    write_interleaved(buf, episodes, rng)
    for ep in episodes:
        z, m = nstep_value_targets(buf, ep.rows, n, GAMMA)
        _assert_targets_match(z, m, ep.loop_targets(n))


def test_nstep_targets_bootstrap_and_termination_by_hand():
    # rewards 1, 2, 3 then a terminal final row; values 10, 20, 30, (final NaN)
    ep = Episode("a", 0, np.zeros((4, D), np.float32), np.array([0, 1, 2, -1], np.int64),
                 np.array([1, 2, 3, 0], np.float32), np.full((4, A), 0.2, np.float32),
                 np.array([10, 20, 30, np.nan], np.float32), complete=True, terminated=True)
    buf = _buffer()
    write_interleaved(buf, [ep], np.random.default_rng(0))
    z, m = nstep_value_targets(buf, ep.rows, 2, GAMMA)
    g = GAMMA
    np.testing.assert_allclose(z, [1 + g * 2 + g * g * 30, 2 + g * 3, 3, 0])
    np.testing.assert_array_equal(m, [1, 1, 1, 1])
    # the same episode truncated: the window that reaches the final row bootstraps from its
    # (missing) value and is masked
    buf = _buffer()
    ep.terminated = False
    write_interleaved(buf, [ep], np.random.default_rng(0))
    z, m = nstep_value_targets(buf, ep.rows, 2, GAMMA)
    np.testing.assert_array_equal(m, [1, 0, 0, 0])
    np.testing.assert_allclose(z[0], 1 + g * 2 + g * g * 30)


def test_terminal_reward_reaches_the_targets_of_the_fall_only():
    # rewards 1, 2, 3 then a terminal final row, with train.terminal_reward = -100: the
    # transition into the fall carries 3 - 100 in the reward target and in every n-step sum
    # that reaches it; the stored rewards stay the environment's, and a truncated episode's
    # end is no fall
    ep = Episode("a", 0, np.zeros((4, D), np.float32), np.array([0, 1, 2, -1], np.int64),
                 np.array([1, 2, 3, 0], np.float32), np.full((4, A), 0.2, np.float32),
                 np.array([10, 20, 30, np.nan], np.float32), complete=True, terminated=True)
    g = GAMMA
    buf = ReplayBuffer(10_000, (D,), np.float32, A, policy_entries=A, frame_stack=1,
                       terminal_reward=-100.0)
    write_interleaved(buf, [ep], np.random.default_rng(0))
    z, m = nstep_value_targets(buf, ep.rows, 2, GAMMA)
    np.testing.assert_allclose(z, [1 + g * 2 + g * g * 30, 2 + g * (3 - 100), 3 - 100, 0])
    np.testing.assert_array_equal(m, [1, 1, 1, 1])
    np.testing.assert_array_equal(buf.reward[ep.rows[:3]], [1, 2, 3])
    b = buf.sample(3, 2, 2, GAMMA, np.random.default_rng(1), rows=ep.rows[:3])
    np.testing.assert_allclose(b.reward_target, [[1, 2], [2, 3 - 100], [3 - 100, 0]])
    np.testing.assert_allclose(b.value_target[:, 0], z[:3], rtol=1e-6)
    ep.terminated = False
    buf = ReplayBuffer(10_000, (D,), np.float32, A, policy_entries=A, frame_stack=1,
                       terminal_reward=-100.0)
    write_interleaved(buf, [ep], np.random.default_rng(0))
    b = buf.sample(3, 2, 2, GAMMA, np.random.default_rng(1), rows=ep.rows[:3])
    np.testing.assert_allclose(b.reward_target[:, 0], [1, 2, 3])
    z, m = nstep_value_targets(buf, ep.rows, 1, GAMMA)
    np.testing.assert_allclose(z[:2], [1 + g * 20, 2 + g * 30])


def test_nstep_targets_missing_rows_and_shapes():
    rng = np.random.default_rng(4)
    episodes = _random_episodes(rng, 4)
    buf = _buffer()
    write_interleaved(buf, episodes, rng)
    rows = np.stack([episodes[0].rows[:1], np.array([-1])])  # [2, 1] with a missing row
    z, m = nstep_value_targets(buf, rows, 3, GAMMA)
    assert z.shape == m.shape == (2, 1)
    assert m[1, 0] == 0


@pytest.mark.parametrize("seed", [0, 1])
def test_sampled_value_targets_follow_the_loop_along_the_unroll(seed):
    rng = np.random.default_rng(seed)
    episodes = _random_episodes(rng, 9, max_T=8)
    buf = _buffer()
    write_interleaved(buf, episodes, rng)
    K, n = 4, 3
    for ep in episodes:
        want = ep.loop_targets(n)
        dec = np.flatnonzero(ep.actions >= 0)
        b = buf.sample(len(dec), K, n, GAMMA, rng, rows=ep.rows[dec])
        for i, t in enumerate(dec):
            for k in range(K + 1):
                s = t + k
                if s < ep.R:
                    if np.isfinite(want[s]):
                        assert b.value_mask[i, k] == 1
                        np.testing.assert_allclose(b.value_target[i, k], want[s], rtol=1e-5,
                                                   atol=1e-5)
                    else:
                        assert b.value_mask[i, k] == 0
                elif ep.terminated:  # absorbing after termination: value 0, trained
                    assert (b.value_mask[i, k], b.value_target[i, k]) == (1, 0)
                else:  # beyond what the replay holds
                    assert b.value_mask[i, k] == 0


# ----------------------------------------------------------------------------------------------
# Ring: capacity, FIFO eviction, stale links
# ----------------------------------------------------------------------------------------------


def test_capacity_fifo_eviction_overwrites_oldest_rows():
    rng = np.random.default_rng(0)
    cap = 40
    buf = _buffer(capacity=cap)
    written = []  # (key of the row, obs) in write order
    episodes = []
    for i in range(12):
        ep = make_episode(rng, "act", i, T=int(rng.integers(3, 9)))
        for seg in split_segments(ep, rng):
            rows = buf.add(seg)
            np.testing.assert_array_equal(rows, (len(written) + np.arange(seg.num_rows)) % cap)
            written += [(i, seg.start_step + j) for j in range(seg.num_rows)]
        ep.rows = None
        episodes.append(ep)
    assert len(written) > cap
    assert buf.size == cap and buf.rows_written == len(written)
    # the ring holds exactly the newest `cap` rows, each at index (write number % cap)
    for w in range(len(written) - cap, len(written)):
        eid, step = written[w]
        np.testing.assert_array_equal(buf.frames[w % cap], episodes[eid].obs[step])
        assert buf.step[w % cap] == step
    assert buf.num_transitions == sum(1 for w in range(len(written) - cap, len(written))
                                      if episodes[written[w][0]].actions[written[w][1]] >= 0)


def test_segment_bigger_than_ring_and_wrong_shapes_are_refused():
    rng = np.random.default_rng(0)
    buf = _buffer(capacity=5)
    big = split_segments(make_episode(rng, "a", 0, T=8), np.random.default_rng(1), max_pieces=1)[0]
    with pytest.raises(ValueError, match="capacity"):
        buf.add(big)
    ep = make_episode(rng, "a", 1, T=2)
    seg = split_segments(ep, rng, max_pieces=1)[0]
    with pytest.raises(ValueError, match="shape"):
        _buffer(frame_shape=(D + 1,)).add(seg)
    with pytest.raises(ValueError, match="actions"):
        ReplayBuffer(100, (D,), np.float32, A + 1, A, 1).add(seg)


def test_links_to_evicted_rows_are_not_followed():
    rng = np.random.default_rng(0)
    cap = 30
    buf = _buffer(capacity=cap)
    # episode 0: first half now, second half after the ring has wrapped over the first half
    ep = make_episode(rng, "a", 0, T=9, terminated=True, nan_frac=0.0)
    first = Segment("a", 0, 0, 0, 1, ep.obs[:5], ep.actions[:5], ep.rewards[:5],
                    ep.policies[:5], ep.root_values[:5], False, False)
    second = Segment("a", 1, 0, 5, 1, ep.obs[5:], ep.actions[5:], ep.rewards[5:],
                     ep.policies[5:], ep.root_values[5:], True, True)
    rows_first = buf.add(first)
    # other episodes fill the ring and overwrite episode 0's first segment
    others = [make_episode(rng, "b", j, T=6) for j in range(4)]
    write_interleaved(buf, others, rng)
    assert buf.rows_written >= cap + len(rows_first) - 2
    overwritten = buf.step[rows_first] != np.arange(5)
    assert overwritten.any()
    rows_second = buf.add(second)
    # the second segment does not link back into whatever now sits in the old rows
    assert buf.prev_rows(rows_second[:1])[0] == -1
    # and no row of another episode leads into it
    foreign = np.flatnonzero((buf.key != buf.key[rows_second[0]]) & (buf.key >= 0))
    assert not np.isin(buf.next_rows(foreign), rows_second).any()
    assert not np.isin(buf.prev_rows(foreign), rows_second).any()
    # targets of the surviving rows use only what is held: the loop on the surviving part
    want = ep.loop_targets(3)[5:]
    z, m = nstep_value_targets(buf, rows_second, 3, GAMMA)
    _assert_targets_match(z, m, want)
    # a partly overwritten episode: the oldest surviving row has no previous row
    fresh = ReplayBuffer(8, (D,), np.float32, A, A, 1)
    long_ep = make_episode(rng, "c", 0, T=10, nan_frac=0.0)
    write_interleaved(fresh, [long_ep], rng)  # 11 rows into 8: steps 0..2 evicted
    survivors = long_ep.rows[3:]
    prev = fresh.prev_rows(survivors)
    assert prev[0] == -1
    np.testing.assert_array_equal(prev[1:], survivors[:-1])
    np.testing.assert_array_equal(fresh.next_rows(survivors[:-1]), survivors[1:])
    # the evicted steps are no longer sampled
    assert set(fresh.decision_rows()) == set(survivors[long_ep.actions[3:] >= 0])


# ----------------------------------------------------------------------------------------------
# Frame stacks
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_pixel_frame_stacks_oldest_first_with_first_frame_repeated(k):
    rng = np.random.default_rng(k)
    H = W = 4
    buf = _buffer(frame_shape=(H, W, 3), dtype=np.uint8, frame_stack=k)
    episodes = [make_episode(rng, f"a{i % 2}", i, T=int(rng.integers(1, 8)), pixels=(H, W, 3),
                             complete=i % 2 == 0) for i in range(5)]
    write_interleaved(buf, episodes, rng)
    for ep in episodes:
        stacks = buf.stacked_obs(ep.rows)
        assert stacks.shape == (ep.R, k * 3, H, W) and stacks.dtype == np.uint8
        # what the actor's FrameStacker fed the network at each step
        fs = FrameStacker(k)
        for s in range(ep.R):
            want = fs.reset(ep.obs[0]) if s == 0 else fs.push(ep.obs[s])
            np.testing.assert_array_equal(stacks[s], want)
            # oldest first: slot j holds frame max(0, s - (k - 1) + j)
            for j in range(k):
                frame = max(0, s - (k - 1) + j)
                np.testing.assert_array_equal(stacks[s, 3 * j:3 * j + 3],
                                              ep.obs[frame].transpose(2, 0, 1))
    # a missing row (-1) gives zeros, any leading shape is kept
    out = buf.stacked_obs(np.array([[episodes[0].rows[0], -1]]))
    assert out.shape == (1, 2, k * 3, H, W)
    assert not out[0, 1].any()


def test_state_frames_are_returned_as_stored():
    rng = np.random.default_rng(0)
    buf = _buffer()
    episodes = _random_episodes(rng, 4)
    write_interleaved(buf, episodes, rng)
    for ep in episodes:
        out = buf.stacked_obs(ep.rows)
        assert out.dtype == np.float32
        np.testing.assert_array_equal(out, ep.obs)


# ----------------------------------------------------------------------------------------------
# K-step unrolls
# ----------------------------------------------------------------------------------------------


def _single(ep: Episode, K: int = 4, n: int = 2, t: int = 0):
    buf = _buffer()
    write_interleaved(buf, [ep], np.random.default_rng(0))
    return buf.sample(1, K, n, GAMMA, np.random.default_rng(1), rows=ep.rows[t:t + 1])


def test_unroll_after_termination_is_absorbing():
    rng = np.random.default_rng(0)
    ep = make_episode(rng, "a", 0, T=3, terminated=True, nan_frac=0.0)  # rows 0..2, final 3
    K = 5
    b = _single(ep, K=K, t=1)  # steps 1, 2, 3(final), then absorbing 4, 5, 6
    np.testing.assert_array_equal(b.obs_mask[0], [1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(b.terminal[0], [0, 0, 1, 1, 1, 1])  # final row, absorbing
    np.testing.assert_array_equal(b.reward_mask[0], [1, 1, 1, 1, 1])
    np.testing.assert_allclose(b.reward_target[0], [ep.rewards[1], ep.rewards[2], 0, 0, 0])
    np.testing.assert_array_equal(b.value_mask[0], [1, 1, 1, 1, 1, 1])
    np.testing.assert_array_equal(b.value_target[0, 2:], [0, 0, 0, 0])
    np.testing.assert_array_equal(b.policy_mask[0], [1, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(b.policy_target[0, :2], ep.policies[1:3], rtol=1e-6)
    assert not b.policy_target[0, 2:].any()
    np.testing.assert_array_equal(b.actions[0, :2], ep.actions[1:3])
    assert ((b.actions >= 0) & (b.actions < A)).all()  # absorbing steps get valid actions
    assert b.obs.shape == (1, K + 1, D)
    np.testing.assert_array_equal(b.obs[0, :3], ep.obs[1:4])
    assert b.weights_version[0] == 3 and b.indices[0] == ep.rows[1]


def test_unroll_at_end_of_unfinished_episode_is_masked():
    rng = np.random.default_rng(1)
    ep = make_episode(rng, "a", 0, T=4, complete=False, nan_frac=0.0)  # rows 0..3, all decisions
    b = _single(ep, K=4, n=2, t=2)  # steps 2, 3, then nothing held
    np.testing.assert_array_equal(b.obs_mask[0], [1, 1, 0, 0, 0])
    assert not b.terminal.any()
    np.testing.assert_array_equal(b.reward_mask[0], [1, 0, 0, 0])
    np.testing.assert_allclose(b.reward_target[0, 0], ep.rewards[2])
    np.testing.assert_array_equal(b.value_mask[0], [1, 1, 0, 0, 0])
    # step 2: r_2 + gamma v_3 (the data stops at row 3); step 3 bootstraps from itself
    np.testing.assert_allclose(b.value_target[0, :2],
                               [ep.rewards[2] + GAMMA * ep.root_values[3], ep.root_values[3]],
                               rtol=1e-6)
    np.testing.assert_array_equal(b.policy_mask[0], [1, 1, 0, 0, 0])


def test_unroll_past_truncation_is_masked():
    rng = np.random.default_rng(2)
    ep = make_episode(rng, "a", 0, T=2, terminated=False, nan_frac=0.0)  # final row 2, value NaN
    b = _single(ep, K=3, n=5, t=0)  # steps 0, 1, 2(final), then nothing
    np.testing.assert_array_equal(b.obs_mask[0], [1, 1, 1, 0])
    np.testing.assert_array_equal(b.terminal[0], [0, 0, 0, 0])  # a time limit is no end
    np.testing.assert_array_equal(b.reward_mask[0], [1, 1, 0])
    np.testing.assert_array_equal(b.value_mask[0], [0, 0, 0, 0])  # every window bootstraps NaN
    np.testing.assert_array_equal(b.policy_mask[0], [1, 1, 0, 0])


def test_random_play_rows_have_no_policy_or_value_target():
    rng = np.random.default_rng(3)
    ep = make_episode(rng, "a", 0, T=6, nan_frac=1.0, terminated=False)  # all root values NaN
    b = _single(ep, K=2, n=2, t=0)
    np.testing.assert_array_equal(b.policy_mask[0], [0, 0, 0])
    np.testing.assert_array_equal(b.value_mask[0], [0, 0, 0])
    np.testing.assert_array_equal(b.reward_mask[0], [1, 1])


def test_uniform_sampling_draws_only_decision_rows():
    rng = np.random.default_rng(5)
    buf = _buffer()
    episodes = _random_episodes(rng, 6)
    write_interleaved(buf, episodes, rng)
    b = buf.sample(256, 2, 2, GAMMA, rng)
    assert b.size == 256
    assert (buf.action[b.indices] >= 0).all()
    assert len(np.unique(b.indices)) > len(buf.decision_rows()) // 2
    with pytest.raises(ValueError, match="no transitions"):
        _buffer().sample(4, 2, 2, GAMMA, rng)


# ----------------------------------------------------------------------------------------------
# Sparse policy storage
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("P", [1, 2, 3, A, 50])
def test_sparse_policy_round_trip(P):
    rng = np.random.default_rng(P)
    T = 30
    ep = make_episode(rng, "a", 0, T=T, nan_frac=0.0, terminated=True)
    nnz = min(P, A)
    for s in range(T):  # at most P non-zero entries in random places, like S simulations
        pol = np.zeros(A, np.float32)
        where = rng.choice(A, size=int(rng.integers(1, nnz + 1)), replace=False)
        pol[where] = rng.integers(1, 20, size=where.size)
        ep.policies[s] = pol / pol.sum()
    buf = _buffer(P=P)
    write_interleaved(buf, [ep], rng)
    b = buf.sample(T, 0, 1, GAMMA, rng, rows=ep.rows[:T])
    np.testing.assert_array_equal(b.policy_target[:, 0], ep.policies[:T])
    np.testing.assert_array_equal(b.policy_mask[:, 0], 1)


def test_sparse_policy_keeps_the_largest_entries_when_too_many():
    rng = np.random.default_rng(0)
    ep = make_episode(rng, "a", 0, T=5, nan_frac=0.0)
    buf = _buffer(P=2)
    write_interleaved(buf, [ep], rng)
    b = buf.sample(5, 0, 1, GAMMA, rng, rows=ep.rows[:5])
    for s in range(5):
        top = np.argsort(-ep.policies[s], kind="stable")[:2]
        want = np.zeros(A, np.float32)
        want[top] = ep.policies[s, top]
        np.testing.assert_array_equal(b.policy_target[s, 0], want)



@pytest.mark.parametrize("P,max_nnz", [(2, 2), (3, 5), (A, A)])
def test_sparse_policy_fast_paths_match_the_stable_sort_and_the_count_follows_the_ring(P, max_nnz):
    """Every path of the sparse policy storage (all columns, partition, stable sort) rebuilds
    the rows a stable argsort of -pol keeps, ties included; the transition count kept by `add`
    equals a count over the ring after it wrapped many times."""
    from replay.buffer import episode_key

    rng = np.random.default_rng(P * 10 + max_nnz)
    eps = _random_episodes(rng, 30)
    for ep in eps:
        for s in range(ep.R):
            if ep.actions[s] >= 0:
                pol = np.zeros(A, np.float32)
                where = rng.choice(A, size=int(rng.integers(1, max_nnz + 1)), replace=False)
                pol[where] = rng.integers(1, 4, size=where.size)  # small counts: many ties
                ep.policies[s] = pol / pol.sum()
    buf = _buffer(capacity=37, P=P)
    write_interleaved(buf, eps, rng)
    assert buf.num_transitions == int(np.count_nonzero(buf.action >= 0))
    rows = buf.decision_rows()
    rows = rows[buf.has_policy[rows]]
    assert rows.size > 10
    b = buf.sample(rows.size, 0, 1, GAMMA, rng, rows=rows)
    episode_of = {episode_key(ep.actor, ep.eid): ep for ep in eps}
    for i, r in enumerate(rows):
        pol = episode_of[int(buf.key[r])].policies[buf.step[r]]
        top = np.argsort(-pol, kind="stable")[:P]
        want = np.zeros(A, np.float32)
        want[top] = pol[top]
        np.testing.assert_array_equal(b.policy_target[i, 0], want)


# ----------------------------------------------------------------------------------------------
# Reanalysed value targets (learner.trainer.reanalyse_values)
# ----------------------------------------------------------------------------------------------


class _ValueOfObs:
    """A target network whose value of an observation is a known function of it."""

    @staticmethod
    def value(obs: np.ndarray) -> np.ndarray:
        return 0.5 * obs.sum(-1) + 1.0

    def initial_inference(self, obs):
        import torch

        return None, None, torch.as_tensor(self.value(obs.numpy()))


@pytest.mark.parametrize("n,K", [(1, 0), (3, 2), (5, 5)])
@pytest.mark.parametrize("seed", [0, 1])
def test_reanalysed_value_targets_equal_plain_loop_with_fresh_values(n, K, seed):
    # z = r_t + ... + gamma^(n-1) r_{t+n-1} + gamma^n v(o_{t+n}), v from the target network for
    # every row (random bootstrap rows included), against the plain loop given those values
    from learner.losses import TorchBatch
    from learner.trainer import reanalyse_values

    rng = np.random.default_rng(seed)
    eps = _random_episodes(rng, 9)
    buf = _buffer()
    write_interleaved(buf, eps, rng)
    for ep in eps:
        fresh = _ValueOfObs.value(ep.obs).astype(np.float64)
        T = ep.R - 1
        want = np.array(nstep_value_targets_loop(list(ep.rewards[:T].astype(np.float64)),
                                                 list(fresh[:T + 1]), ep.terminated, n, GAMMA))
        starts = np.nonzero(ep.actions >= 0)[0]
        if starts.size == 0:
            continue
        batch = buf.sample(starts.size, K, n, GAMMA, rng, rows=ep.rows[starts], bootstrap_obs=True)
        tb = TorchBatch.from_batch(batch)
        assert reanalyse_values(_ValueOfObs(), tb, batch, 1.0) == starts.size
        z, m = tb.value_target.numpy(), tb.value_mask.numpy()
        for b, t in enumerate(starts):
            for k in range(K + 1):
                s = t + k
                if s > T:  # past the episode's end: absorbing (terminated) or no row
                    assert m[b, k] == (1.0 if ep.terminated else 0.0)
                    if ep.terminated:
                        assert z[b, k] == 0.0
                    continue
                assert m[b, k] == 1.0, (ep.eid, t, k)
                np.testing.assert_allclose(z[b, k], want[s], rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------------------------
# the cut at off-policy moves (train.value_cut)
# ----------------------------------------------------------------------------------------------


def test_off_policy_moves_by_hand():
    from replay.buffer import off_policy_moves

    # joint policies over 5 actions: a move is off where its own entry is 0
    actions = np.array([0, 3, 3, 2, -1], np.int64)
    pol = np.full((5, A), 0.2, np.float32)
    pol[1, 3] = 0.0
    pol[2, 3] = 0.0
    roots = np.array([1.0, 1.0, np.nan, 1.0, np.nan], np.float32)  # row 2: random play
    np.testing.assert_array_equal(off_policy_moves(actions, pol, roots, None),
                                  [False, True, False, False, False])
    # per-actuator marginals, 2 actuators x 3 bins: action 5 = bins (1, 2)
    marg = np.array([[0, .5, 0, 0, 0, .5],    # both played bins visited
                     [0, .5, 0, .5, 0, 0],    # actuator 1's bin 2 never visited
                     [.5, 0, 0, 0, 0, .5]],   # actuator 0's bin 1 never visited
                    np.float32)
    np.testing.assert_array_equal(
        off_policy_moves(np.array([5, 5, 5], np.int64), marg, np.ones(3, np.float32), (2, 3)),
        [False, True, True])


@pytest.mark.parametrize("n", [1, 3, 7])
@pytest.mark.parametrize("seed", [0, 1])
def test_cut_targets_equal_plain_loop(n, seed):
    rng = np.random.default_rng(seed)
    episodes = _random_episodes(rng, 12)
    for ep in episodes:  # a third of the searched moves get no probability: off-policy
        hit = (rng.random(ep.R) < 0.33) & (ep.actions >= 0) & np.isfinite(ep.root_values)
        ep.policies[hit, ep.actions[hit]] = 0.0
        ep.off = hit
    buf = _buffer()
    write_interleaved(buf, episodes, rng)
    cut_somewhere = False
    for ep in episodes:
        np.testing.assert_array_equal(buf.off_policy[ep.rows], ep.off)
        z, m = nstep_value_targets(buf, ep.rows, n, GAMMA, cut_off_policy=True)
        r = ep.rewards.astype(np.float64)
        v = ep.root_values.astype(np.float64)
        T = ep.R - 1
        want = np.array(nstep_value_targets_loop(list(r[:T]), list(v[:T + 1]), ep.terminated,
                                                 n, GAMMA, off_policy=list(ep.off[:T])))
        _assert_targets_match(z, m, want)
        plain, _ = nstep_value_targets(buf, ep.rows, n, GAMMA)
        cut_somewhere |= bool(np.any(np.isfinite(want) & (np.abs(plain - z) > 1e-9)))
        # an off-policy row's own target is its value: nothing is summed
        own = ep.off & np.isfinite(want)
        np.testing.assert_allclose(z[own], v[own])
    assert cut_somewhere


def test_joint_indices_past_32_bits_are_stored_and_sampled_unchanged():
    """A sampled grid of Humanoid at env.bins=5 (5^17 joint actions, marginal policy rows of
    17 x 5): the ring keeps each index as sent (add and add_many), unrolls carry them, and the
    off-policy test decodes them into the bins their policies visited."""
    from actor.mcts import grid_marginals
    from shared.envs import grid_bins

    act_dim, bins = 17, 5
    big, W = bins**act_dim, act_dim * bins
    rng = np.random.default_rng(0)

    def segment(seq: int, actions: np.ndarray) -> Segment:
        R = actions.shape[0]
        pol = grid_marginals(np.maximum(actions, 0)[:, None], np.ones((R, 1)), act_dim, bins)
        pol[actions < 0] = 0.0
        return Segment(actor_run_id="a", seq=seq, episode_id=seq, start_step=0,
                       weights_version=1, obs=rng.standard_normal((R, D)).astype(np.float32),
                       actions=actions, rewards=np.ones(R, np.float32),
                       policies=pol.astype(np.float32), root_values=np.zeros(R, np.float32),
                       ends_episode=bool(actions[-1] == -1), terminated=False)

    played = [np.array([big - 1, 2**31, 2**32 + 7, 2**31 - 1, -1], np.int64),
              np.r_[rng.integers(2**31, big, size=6, dtype=np.int64), -1],
              np.r_[rng.integers(0, big, size=4, dtype=np.int64), -1]]
    one = ReplayBuffer(100, (D,), np.float32, W, policy_entries=W, frame_stack=1,
                       grid=(act_dim, bins))
    many = ReplayBuffer(100, (D,), np.float32, W, policy_entries=W, frame_stack=1,
                        grid=(act_dim, bins))
    segs = [segment(i, a) for i, a in enumerate(played)]
    rows = [one.add(s) for s in segs]
    many_rows = many.add_many(segs)
    assert np.array_equal(one.action, many.action)
    for buf in (one, many):
        assert buf.action.dtype == np.int64
        for r, a in zip(rows, played, strict=True):
            assert buf.action[r].tolist() == a.tolist()
        assert not buf.off_policy.any()  # every played index decodes to its visited bins
    assert np.concatenate(rows).tolist() == many_rows.tolist()
    # unrolls of K = 3 from every decision row: step k's action is the row k steps on
    start = np.concatenate([r[:-1] for r in rows])
    b = one.sample(start.size, 3, 2, GAMMA, rng, rows=start)
    assert b.actions.dtype == np.int64
    for i, row in enumerate(start.tolist()):
        ep = next(j for j, r in enumerate(rows) if row in r.tolist())
        t = rows[ep].tolist().index(row)
        real = [a for a in played[ep][t:t + 3].tolist() if a >= 0]
        assert b.actions[i, :len(real)].tolist() == real
    np.testing.assert_array_equal(grid_bins(b.actions[:, 0], act_dim, bins),
                                  grid_bins(one.action[start], act_dim, bins))


# ----------------------------------------------------------------------------------------------
# the max backup (train.value_backup=max: learner.trainer.backup_values)
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("actions", [64, 10])
def test_max_backup_is_the_best_one_step_lookahead_by_a_plain_loop(actions):
    # a real hopper-state network (64 joint actions, two-hot heads): backup_values against a
    # loop over the candidate actions through the training path, transition() at the mixture
    # mean and predict(); all 64 where actions >= 64, else the prior's `actions` likeliest
    import torch

    from learner.trainer import backup_values
    from shared.config import preset
    from shared.envs import make_spec
    from shared.models import build_model

    cfg = preset("hopper-state")
    spec = make_spec(cfg.env)
    torch.manual_seed(3)
    model = build_model(spec, cfg.model).eval()
    obs = torch.as_tensor(np.random.default_rng(3).normal(size=(4, *spec.frame_shape)),
                          dtype=torch.float32)
    state, logits, _ = model.initial_inference(obs)
    got = backup_values(model, state, logits, 0.97, actions).numpy()
    for i in range(obs.shape[0]):
        order = np.argsort(-logits[i].numpy(), kind="stable")
        cand = np.arange(64) if actions >= 64 else order[:actions]
        best = -np.inf
        with torch.no_grad():
            for a in cand:
                nxt, r, _ = model.transition(state[i:i + 1], torch.tensor([int(a)]), None)
                _, v = model.predict(nxt)
                best = max(best, float(model.real_units(r)) + 0.97 * float(model.real_units(v)))
        np.testing.assert_allclose(got[i], best, rtol=1e-4, atol=1e-4)
    if actions < 64:  # fewer candidates can only lower the max
        assert np.all(got <= backup_values(model, state, logits, 0.97, 64).numpy() + 1e-5)


def test_max_backup_needs_reanalysis_and_names_bad_values():
    from shared.config import ConfigError, apply_overrides, preset, validate

    with pytest.raises(ConfigError, match="value_backup=max.*needs train.reanalyse_fraction"):
        validate(apply_overrides(preset("hopper"), {"train.value_backup": "max"}))
    with pytest.raises(ConfigError, match="train.value_backup"):
        validate(apply_overrides(preset("hopper-state"), {"train.value_backup": "min"}))
    with pytest.raises(ConfigError, match="train.backup_actions"):
        validate(apply_overrides(preset("hopper-state"), {"train.backup_actions": 0}))
    validate(apply_overrides(preset("hopper-state"), {"train.value_backup": "max"}))
