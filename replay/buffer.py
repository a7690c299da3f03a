"""Replay storage and batch building, shared by the replay server and inline training.

Rows live in one ring of `capacity` transitions (paper Sec. IV: 100k), so eviction is FIFO by
construction and memory is allocated once. Frames are stored once, unstacked (uint8 for pixels).
Segments of many episodes from many actors interleave in the ring, so each row records its
episode key and step; the next/previous rows of an episode are found by links that are checked
against (key, step) when followed, which makes an overwritten row look like the end of the data.

Frame stacks, K-step unrolls and n-step value targets are built at sampling time.
Policies are stored sparsely: a visit distribution of S simulations has at most S non-zero entries.
"""

from __future__ import annotations

import hashlib

import numpy as np

from replay.targets import nstep_value_parts
from shared.envs import grid_bins, marginal_targets, policy_width_for
from shared.types import Batch, Segment


def policy_entries_for(cfg, spec) -> int:
    """Entries kept of each row's policy target (cfg: shared.config.RunConfig, spec:
    shared.envs.EnvSpec). A pUCT search's visit distribution has at most `search.simulations`
    non-zero entries, so those are all of it; a Gumbel root's improved policy is dense over
    every action, so its largest max(64, simulations) entries are kept (all of them for up to
    64 actions) and the loss renormalises what is kept. Per-actuator marginal targets (a
    factorized head, shared.envs.marginal_targets) are kept whole."""
    width = policy_width_for(spec, cfg.model.policy_head)
    if marginal_targets(spec, cfg.model.policy_head):  # every column counts
        return max(1, width)
    s = cfg.search
    keep = s.simulations if s.root == "puct" else max(64, s.simulations)
    return max(1, min(int(keep), width))


def episode_key(actor_run_id: str, episode_id: int) -> int:
    """A 63-bit key naming one episode of one actor run."""
    h = hashlib.blake2b(f"{actor_run_id}/{episode_id}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & ((1 << 63) - 1)


class ReplayBuffer:
    """Ring of transition rows with per-episode links; samples `Batch`es."""

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], frame_dtype: np.dtype,
                 num_actions: int, policy_entries: int, frame_stack: int,
                 grid: tuple[int, int] | None = None, terminal_reward: float = 0.0) -> None:
        self.capacity = int(capacity)
        self.terminal_reward = float(terminal_reward)  # train.terminal_reward
        self.frame_shape = tuple(frame_shape)
        self.frame_dtype = np.dtype(frame_dtype)
        self.num_actions = int(num_actions)
        self.P = max(1, min(int(policy_entries), self.num_actions))
        self.frame_stack = int(frame_stack)
        cap = self.capacity
        # np.zeros maps untouched pages lazily: a 1.2 GiB ring costs only what is filled.
        self.frames = np.zeros((cap, *self.frame_shape), dtype=self.frame_dtype)
        # int64: a sampled grid's joint index passes 2^31 (5^17 for Humanoid); -2 empty, -1
        # the final row of an episode
        self.action = np.full(cap, -2, dtype=np.int64)
        self.reward = np.zeros(cap, dtype=np.float32)
        self.root_value = np.full(cap, np.nan, dtype=np.float32)
        self.policy_idx = np.zeros((cap, self.P), dtype=np.int32)
        self.policy_p = np.zeros((cap, self.P), dtype=np.float32)
        self.has_policy = np.zeros(cap, dtype=bool)
        self.terminated = np.zeros(cap, dtype=bool)  # on final rows: ended by termination
        # a move the search would not have played (training play's noise changed it): the
        # stored policy gives it no probability (`off_policy_moves`)
        self.grid = grid  # (act_dim, bins) when policies are per-actuator marginals
        self.off_policy = np.zeros(cap, dtype=bool)
        self.key = np.full(cap, -1, dtype=np.int64)
        self.step = np.full(cap, -1, dtype=np.int64)
        self.next = np.full(cap, -1, dtype=np.int64)
        self.prev = np.full(cap, -1, dtype=np.int64)
        self.version = np.full(cap, -1, dtype=np.int64)
        self.cursor = 0  # next row to write
        self.rows_written = 0  # total rows ever written
        self._transitions = 0  # rows with action >= 0, kept by `add` (a count over the ring
        # on every insert costs O(capacity))
        self._last_row: dict[int, int] = {}  # episode key -> its newest row
        self._arange_P = np.arange(self.P, dtype=np.int32)

    # ------------------------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Rows held (transitions plus final rows)."""
        return min(self.rows_written, self.capacity)

    @property
    def num_transitions(self) -> int:
        return self._transitions

    def off_policy_frac(self) -> float:
        """Share of the held transitions whose move the training play's noise made."""
        n = self.size
        return float(self.off_policy[:n].sum()) / max(self._transitions, 1)

    def add(self, seg: Segment, num_transitions: int | None = None) -> np.ndarray:
        """Append a segment's rows; returns the ring indices written. `num_transitions`: the
        segment's, if the caller counted them already."""
        R = seg.num_rows
        if R > self.capacity:
            raise ValueError(f"segment of {R} rows exceeds the replay capacity {self.capacity}")
        if tuple(seg.obs.shape[1:]) != self.frame_shape:
            raise ValueError(f"segment obs shape {seg.obs.shape[1:]} != replay {self.frame_shape}")
        if seg.policies.shape[1] != self.num_actions:
            raise ValueError(f"segment has {seg.policies.shape[1]} actions, replay {self.num_actions}")
        actions = seg.actions
        n_new = int(np.count_nonzero(actions >= 0)) if num_transitions is None \
            else num_transitions
        c, cap = self.cursor, self.capacity
        end = c + R
        # One slice when the segment does not wrap (the common case): no fancy-index copies.
        w: slice | np.ndarray
        if end <= cap:
            w = slice(c, end)
            rows = np.arange(c, end)
        else:
            rows = (c + np.arange(R)) % cap
            w = rows
        key = episode_key(seg.actor_run_id, seg.episode_id)
        self._transitions += n_new - int(np.count_nonzero(self.action[w] >= 0))
        self.frames[w] = seg.obs
        self.action[w] = actions
        self.reward[w] = seg.rewards
        self.root_value[w] = seg.root_values
        self.off_policy[w] = off_policy_moves(actions, seg.policies, seg.root_values, self.grid)
        self.key[w] = key
        self.step[w] = np.arange(seg.start_step, seg.start_step + R)
        self.version[w] = seg.weights_version
        self.terminated[w] = False
        if seg.ends_episode:
            self.terminated[rows[-1]] = seg.terminated
        # sparse policy: the P largest entries of each row (all non-zero ones for a search)
        if self.P >= self.num_actions:  # every column, in order: the rows as they are
            self.policy_idx[w] = self._arange_P
            self.policy_p[w] = seg.policies
        else:
            top = self._top_policy_entries(seg.policies)
            self.policy_idx[w] = top
            self.policy_p[w] = np.take_along_axis(seg.policies, top, axis=1)
        # has_policy = finite root value on a decision row; the count of decision rows says
        # where they are when they are all rows, or all but a final last row
        if n_new == R:
            self.has_policy[w] = np.isfinite(seg.root_values)
        elif n_new == R - 1 and actions[-1] < 0:
            self.has_policy[w] = np.isfinite(seg.root_values)
            self.has_policy[rows[-1]] = False
        else:
            self.has_policy[w] = np.isfinite(seg.root_values) & (actions >= 0)
        # links within the episode
        if end <= cap:
            self.prev[c] = -1
            self.prev[c + 1:end] = rows[:-1]
            self.next[c:end - 1] = rows[1:]
            self.next[end - 1] = -1
        else:
            self.prev[w] = np.concatenate([[-1], rows[:-1]])
            self.next[w] = np.concatenate([rows[1:], [-1]])
        last = self._last_row.get(key, -1)
        if last >= 0 and self.key[last] == key and self.step[last] == seg.start_step - 1:
            self.next[last] = rows[0]
            self.prev[rows[0]] = last
        if seg.ends_episode:
            self._last_row.pop(key, None)
        else:
            self._last_row[key] = int(rows[-1])
        if len(self._last_row) > 4096:  # forget episodes whose newest row was overwritten
            self._last_row = {k: v for k, v in self._last_row.items() if self.key[v] == k}
        self.cursor = int(end % cap)
        self.rows_written += R
        return rows

    def add_many(self, segs: list[Segment], num_transitions: list[int] | None = None
                 ) -> np.ndarray:
        """`add` each of segs in order, to the same final state (links included; only entries
        of `_last_row` already stale may be dropped at another moment), with one array write
        per field for all of them; returns the ring indices written, in order.
        `num_transitions`: each segment's, if the caller counted them already."""
        if num_transitions is None:
            num_transitions = [int(np.count_nonzero(s.actions >= 0)) for s in segs]
        sizes = [s.num_rows for s in segs]
        total = sum(sizes)
        c, cap = self.cursor, self.capacity
        end = c + total
        if len(segs) < 2 or end > cap:  # a group that wraps is rare: one segment at a time
            rows_each = [self.add(s, n) for s, n in zip(segs, num_transitions, strict=True)]
            return np.concatenate(rows_each) if rows_each else np.zeros(0, np.int64)
        for seg in segs:
            if tuple(seg.obs.shape[1:]) != self.frame_shape:
                raise ValueError(f"segment obs shape {seg.obs.shape[1:]} != replay "
                                 f"{self.frame_shape}")
            if seg.policies.shape[1] != self.num_actions:
                raise ValueError(f"segment has {seg.policies.shape[1]} actions, replay "
                                 f"{self.num_actions}")
        w = slice(c, end)
        rows = np.arange(c, end)
        starts = [c]
        for r in sizes[:-1]:
            starts.append(starts[-1] + r)
        keys = [episode_key(s.actor_run_id, s.episode_id) for s in segs]
        # The links below are decided on the ring as `add` one by one would see it: rows a
        # later segment of this group overwrites still hold their old key and step then.
        old_key, old_step = self.key[w].copy(), self.step[w].copy()
        actions = np.concatenate([s.actions for s in segs])
        self._transitions += sum(num_transitions) - int(np.count_nonzero(self.action[w] >= 0))
        for seg, a in zip(segs, starts, strict=True):
            self.frames[a:a + seg.num_rows] = seg.obs
        self.action[w] = actions
        self.reward[w] = np.concatenate([s.rewards for s in segs])
        root = np.concatenate([s.root_values for s in segs])
        self.root_value[w] = root
        self.off_policy[w] = np.concatenate([
            off_policy_moves(s.actions, s.policies, s.root_values, self.grid) for s in segs])
        self.key[w] = np.repeat(keys, sizes)
        self.step[w] = rows - np.repeat([a - s.start_step for s, a in zip(segs, starts,
                                                                        strict=True)], sizes)
        self.version[w] = np.repeat([s.weights_version for s in segs], sizes)
        self.terminated[w] = False
        if self.P >= self.num_actions:
            self.policy_idx[w] = self._arange_P
            self.policy_p[w] = np.concatenate([s.policies for s in segs])
        else:
            for seg, a in zip(segs, starts, strict=True):
                top = self._top_policy_entries(seg.policies)
                self.policy_idx[a:a + seg.num_rows] = top
                self.policy_p[a:a + seg.num_rows] = np.take_along_axis(seg.policies, top, axis=1)
        self.has_policy[w] = np.isfinite(root) & (actions >= 0)
        self.prev[w] = rows - 1
        self.next[w] = rows + 1
        for seg, a, key in zip(segs, starts, keys, strict=True):
            b = a + seg.num_rows
            self.prev[a] = -1
            self.next[b - 1] = -1
            if seg.ends_episode:
                self.terminated[b - 1] = seg.terminated
            last = self._last_row.get(key, -1)
            if last >= 0:
                later = b <= last < end  # written by a later segment of this group
                k_last, s_last = (old_key[last - c], old_step[last - c]) if later else \
                    (self.key[last], self.step[last])
                if k_last == key and s_last == seg.start_step - 1:
                    if not later:  # (a later segment's own link there is the final one)
                        self.next[last] = a
                    self.prev[a] = last
            if seg.ends_episode:
                self._last_row.pop(key, None)
            else:
                self._last_row[key] = b - 1
        if len(self._last_row) > 4096:  # forget episodes whose newest row was overwritten
            self._last_row = {k: v for k, v in self._last_row.items() if self.key[v] == k}
        self.cursor = int(end % cap)
        self.rows_written += total
        return rows

    def _top_policy_entries(self, pol: np.ndarray) -> np.ndarray:
        """Column indices int32 [R, P] of each row's P largest entries. The dense rows `sample`
        rebuilds from them are those of a stable argsort of -pol (ties to the lower index).

        Cheaper paths give the same dense rows: every column when P covers them all; an O(A)
        partition when no row has more than P non-zero entries (a search's visit distribution
        has at most S), since the P largest then hold every non-zero entry and the rest are
        zeros, whichever they are. A row with more non-zeros than P needs the stable sort."""
        R, A = pol.shape
        if self.P >= A:
            return np.broadcast_to(self._arange_P, (R, self.P))
        nnz = np.count_nonzero(pol, axis=1)
        if int(nnz.max(initial=0)) <= self.P:
            return np.argpartition(-pol, self.P - 1, axis=1)[:, : self.P].astype(np.int32)
        return np.argsort(-pol, axis=1, kind="stable")[:, : self.P].astype(np.int32)

    # ------------------------------------------------------------------------------------------
    def _follow(self, rows: np.ndarray, links: np.ndarray, delta: int) -> np.ndarray:
        """Row reached through `links` from each of rows, or -1 where the link is stale/absent."""
        ok = rows >= 0
        r = np.where(ok, rows, 0)
        nxt = links[r]
        n = np.where(nxt >= 0, nxt, 0)
        valid = ok & (nxt >= 0) & (self.key[n] == self.key[r]) & (self.step[n] == self.step[r] + delta)
        return np.where(valid, nxt, -1)

    def terminal_bonus(self, next_rows: np.ndarray) -> np.ndarray:
        """train.terminal_reward where a transition's next row (-1 = none) is the final row of
        an episode ended by termination, else 0: what the targets add to its reward."""
        if self.terminal_reward == 0.0:
            return np.zeros(next_rows.shape, dtype=np.float64)
        safe = np.where(next_rows >= 0, next_rows, 0)
        term = (next_rows >= 0) & (self.action[safe] == -1) & self.terminated[safe]
        return np.where(term, self.terminal_reward, 0.0)

    def next_rows(self, rows: np.ndarray) -> np.ndarray:
        return self._follow(rows, self.next, +1)

    def prev_rows(self, rows: np.ndarray) -> np.ndarray:
        return self._follow(rows, self.prev, -1)

    def stacked_obs(self, rows: np.ndarray) -> np.ndarray:
        """Frame stacks for rows [...]: pixels uint8 [..., k*3, H, W] (oldest first), state
        float32 [..., D]. Before an episode's first frame, the first frame repeats."""
        flat = rows.reshape(-1)
        safe = np.where(flat >= 0, flat, 0)
        if len(self.frame_shape) == 1:
            out = self.frames[safe].copy()
            out[flat < 0] = 0
            return out.reshape(*rows.shape, *self.frame_shape)
        H, W, C = self.frame_shape
        k = self.frame_stack
        stack = np.zeros((flat.shape[0], k, H, W, C), dtype=self.frame_dtype)
        cur = safe.copy()
        for j in range(k - 1, -1, -1):
            stack[:, j] = self.frames[cur]
            p = self.prev_rows(cur)
            cur = np.where(p >= 0, p, cur)
        stack[flat < 0] = 0
        stack = stack.transpose(0, 1, 4, 2, 3).reshape(flat.shape[0], k * C, H, W)
        return stack.reshape(*rows.shape, k * C, H, W)

    def decision_rows(self) -> np.ndarray:
        return np.flatnonzero(self.action >= 0)

    def set_targets(self, rows: np.ndarray, root_values: np.ndarray, policies: np.ndarray
                    ) -> int:
        """Replace the search targets of decision rows (reanalysis: a fresher network's root
        value and policy); rows that are not decision rows with a target are left alone.
        policies [B, num_actions] dense, kept sparse as `add` keeps them. Returns the count."""
        rows = np.asarray(rows, dtype=np.int64)
        ok = (self.action[rows] >= 0) & self.has_policy[rows]
        rows, root_values, policies = rows[ok], root_values[ok], policies[ok]
        if rows.size:
            self.root_value[rows] = root_values
            if self.P >= self.num_actions:
                self.policy_idx[rows] = self._arange_P
                self.policy_p[rows] = policies
            else:
                top = self._top_policy_entries(policies)
                self.policy_idx[rows] = top
                self.policy_p[rows] = np.take_along_axis(policies, top, axis=1)
        return int(rows.size)

    def sample(self, batch_size: int, unroll_steps: int, td_steps: int, discount: float,
               rng: np.random.Generator, rows: np.ndarray | None = None,
               bootstrap_obs: bool = False, cut_off_policy: bool = False) -> Batch:
        """A batch of K-step unrolls starting at uniformly drawn decision rows (or `rows`);
        `bootstrap_obs`: also the observations the value targets bootstrap from (reanalysis);
        `cut_off_policy`: value targets stop at the first off-policy move (train.value_cut)."""
        if rows is None:
            cand = self.decision_rows()
            if cand.size == 0:
                raise ValueError("replay holds no transitions yet")
            rows = cand[rng.integers(0, cand.size, size=batch_size)]
        rows = np.asarray(rows, dtype=np.int64)
        B, K, A = rows.shape[0], unroll_steps, self.num_actions

        # rows of the unroll: r[:, k]; absorbing after a terminal final row
        r = np.full((B, K + 1), -1, dtype=np.int64)
        absorbing = np.zeros((B, K + 1), dtype=bool)
        r[:, 0] = rows
        for k in range(1, K + 1):
            prev = r[:, k - 1]
            prev_ok = prev >= 0
            pa = np.where(prev_ok, self.action[np.where(prev_ok, prev, 0)], -2)
            is_final = prev_ok & (pa == -1)
            term = is_final & self.terminated[np.where(prev_ok, prev, 0)]
            absorbing[:, k] = absorbing[:, k - 1] | term
            nxt = self.next_rows(np.where(prev_ok & (pa >= 0), prev, -1))
            r[:, k] = nxt
        exists = r >= 0
        safe = np.where(exists, r, 0)
        act = np.where(exists, self.action[safe], -1)

        obs = self.stacked_obs(r)
        obs_mask = exists.astype(np.float32)

        # transitions k = 0..K-1
        actions = np.where(act[:, :K] >= 0, act[:, :K], rng.integers(0, A, size=(B, K)))
        trans = exists[:, :K] & (act[:, :K] >= 0) & exists[:, 1:]
        reward_target = np.where(trans, self.reward[safe[:, :K]]
                                 + self.terminal_bonus(np.where(trans, r[:, 1:], -1)),
                                 0.0).astype(np.float32)
        reward_mask = (trans | absorbing[:, 1:]).astype(np.float32)
        # the last real transition into a terminal row: its reward is known even without obs
        # (exists[:, k+1] is true there because the final row is stored)

        # values
        acc, boot, bdisc, defined = nstep_value_parts(self, r, td_steps, discount,
                                                      cut_off_policy)
        bv = self.root_value[np.where(boot >= 0, boot, 0)].astype(np.float64)
        stored = (boot >= 0) & np.isfinite(bv)
        vt = acc + bdisc * np.where(stored, bv, 0.0)
        vm = (defined > 0) & ((boot < 0) | stored)
        value_target = np.where(absorbing, 0.0, vt).astype(np.float32)
        value_mask = np.where(absorbing, 1.0, vm).astype(np.float32)
        reward_sum = np.where(absorbing, 0.0, acc).astype(np.float32)
        boot_disc = np.where(absorbing | (boot < 0), 0.0, bdisc).astype(np.float32)
        boot_mask = np.where(absorbing, 1.0, defined).astype(np.float32)
        boot_obs = self.stacked_obs(np.where(absorbing, -1, boot)) if bootstrap_obs else \
            np.zeros(0, dtype=obs.dtype)

        # policies
        pol_ok = exists & (act >= 0) & self.has_policy[safe]
        policy = np.zeros((B, K + 1, A), dtype=np.float32)
        bi, ki = np.nonzero(pol_ok)
        rr = safe[bi, ki]
        dense = np.zeros((bi.size, A), dtype=np.float32)
        np.put_along_axis(dense, self.policy_idx[rr].astype(np.int64), self.policy_p[rr], axis=1)
        policy[bi, ki] = dense
        policy_mask = pol_ok.astype(np.float32)
        terminal = absorbing | (exists & (act == -1) & self.terminated[safe])

        return Batch(obs=obs, obs_mask=obs_mask, actions=actions.astype(np.int64),
                     reward_target=reward_target, reward_mask=reward_mask,
                     value_target=value_target, value_mask=value_mask,
                     policy_target=policy, policy_mask=policy_mask,
                     weights_version=self.version[rows].astype(np.int64), indices=rows,
                     value_reward_sum=reward_sum, bootstrap_discount=boot_disc,
                     bootstrap_mask=boot_mask, bootstrap_obs=boot_obs,
                     terminal=terminal.astype(np.float32))


def off_policy_moves(actions: np.ndarray, policies: np.ndarray, root_values: np.ndarray,
                     grid: tuple[int, int] | None) -> np.ndarray:
    """bool [R]: the rows whose move the search would not have played. Training play draws
    the move from the root's visits (temperature) and then may change actuators at random
    (search.actuator_epsilon); a move drawn from the visits has visits, so where the stored
    policy gives the played move probability 0 the noise made it. With per-actuator marginal
    policies (`grid` = (act_dim, bins)) the test is per actuator: some actuator's played bin
    has no visits (a bin changed to one another visited action uses is not caught). Rows
    without a search (random bootstrap play: NaN root value) and final rows are never off."""
    actions = np.asarray(actions, np.int64)
    out = np.zeros(actions.shape[0], dtype=bool)
    ok = (actions >= 0) & np.isfinite(root_values)
    if not ok.any():
        return out
    a, pol = actions[ok], policies[ok]
    if grid is not None:
        act_dim, bins = grid
        cols = grid_bins(a, act_dim, bins) + bins * np.arange(act_dim, dtype=np.int64)
        out[ok] = (np.take_along_axis(pol, cols, axis=1) <= 0).any(axis=1)
    else:
        out[ok] = np.take_along_axis(pol, a[:, None], axis=1)[:, 0] <= 0
    return out


def make_replay(cfg, spec) -> ReplayBuffer:
    """The ring of a run (cfg: shared.config.RunConfig, spec: shared.envs.EnvSpec)."""
    width = policy_width_for(spec, cfg.model.policy_head)
    return ReplayBuffer(cfg.train.replay_capacity, spec.frame_shape, spec.frame_dtype, width,
                        policy_entries=policy_entries_for(cfg, spec),
                        frame_stack=spec.frame_stack, grid=policy_grid(cfg, spec),
                        terminal_reward=cfg.train.terminal_reward)


def policy_grid(cfg, spec) -> tuple[int, int] | None:
    """(act_dim, bins) where a run's policy targets are per-actuator marginals, else None."""
    return (spec.act_dim, spec.bins) if marginal_targets(spec, cfg.model.policy_head) else None
