"""Training targets (paper Sec. III-C).

z_t = r_t + gamma r_{t+1} + ... + gamma^{n-1} r_{t+n-1} + gamma^n v_{t+n}: the n-step bootstrapped
value target, where v is the search's root value stored with the row (MuZero's choice without
reanalysis). A termination inside the window ends the sum with no bootstrap; where the replay does
not hold the rest of the episode yet (an episode still being played, or an evicted row), the sum
stops early and bootstraps from the last row it holds; where that row has no root value (random
bootstrap play, the final row of a truncated episode), the target is masked.

With the cut (train.value_cut) the sum also stops at the first move the training play's noise
made (`replay.buffer.off_policy_moves`) and bootstraps from the value of the state that move
was made in: the rewards summed are then those of the moves the search chose, and z estimates
the value of the search's policy rather than of its noisy behaviour (Watkins's Q(lambda) cut).
A row whose own move was off-policy gets z = its own value (nothing summed).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from replay.buffer import ReplayBuffer


def nstep_value_parts(buf: ReplayBuffer, rows: np.ndarray, n: int, discount: float,
                      cut_off_policy: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pieces of z for replay rows of any shape (-1 = no row), vectorised:
    (reward sum float64, bootstrap row int64 (-1: none), its discount gamma^m float64 (0 where the
    sum ended by a termination), defined float64: 1 where z exists given a value for the
    bootstrap row, i.e. the row exists and the sum ended by a termination or at a held row).
    z = sum + discount * v(bootstrap row); with the stored root value as v this is
    `nstep_value_targets`, with a fresh network value it is a reanalysed target.
    `cut_off_policy`: the sum stops at an off-policy move too (buf.off_policy), bootstrapping
    from the row it was made at."""
    shape = rows.shape
    cur = rows.reshape(-1).copy()
    acc = np.zeros(cur.shape, dtype=np.float64)
    disc = np.ones(cur.shape, dtype=np.float64)
    live = cur >= 0  # still summing rewards
    done = np.zeros(cur.shape, dtype=bool)  # ended by a termination: no bootstrap
    boot = np.full(cur.shape, -1, dtype=np.int64)  # row whose value bootstraps
    for _ in range(n):
        safe = np.where(cur >= 0, cur, 0)
        act = buf.action[safe]
        final = live & (act == -1)
        term = final & buf.terminated[safe]
        done |= term
        boot = np.where(final & ~term, cur, boot)  # truncated final row
        live &= ~final
        if cut_off_policy:
            cut = live & buf.off_policy[safe]  # this row's move was the noise's: bootstrap here
            boot = np.where(cut, cur, boot)
            live &= ~cut
        nxt = buf.next_rows(np.where(live, cur, -1))
        stop = live & (nxt < 0)  # the replay holds no further row: bootstrap here
        boot = np.where(stop, cur, boot)
        live &= ~stop
        acc = np.where(live, acc + disc * (buf.reward[safe] + buf.terminal_bonus(nxt)), acc)
        disc = np.where(live, disc * discount, disc)
        cur = np.where(live, nxt, cur)
    # n full steps summed: bootstrap from the row reached, unless it is a terminal final row
    safe = np.where(cur >= 0, cur, 0)
    term_end = live & (buf.action[safe] == -1) & buf.terminated[safe]
    done |= term_end
    live &= ~term_end
    boot = np.where(live, cur, boot)
    boot = np.where(done, -1, boot)
    defined = (rows.reshape(-1) >= 0) & (done | (boot >= 0))
    return (acc.reshape(shape), boot.reshape(shape),
            np.where(done, 0.0, disc).reshape(shape), defined.reshape(shape).astype(np.float64))


def nstep_value_targets(buf: ReplayBuffer, rows: np.ndarray, n: int, discount: float,
                        cut_off_policy: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised z for replay rows of any shape (-1 = no row), bootstrapping from the root
    value stored with the row. Returns (z, mask) as float64."""
    acc, boot, disc, defined = nstep_value_parts(buf, rows, n, discount, cut_off_policy)
    bv = buf.root_value[np.where(boot >= 0, boot, 0)].astype(np.float64)
    has_boot = (boot >= 0) & np.isfinite(bv)
    z = acc + disc * np.where(has_boot, bv, 0.0)
    mask = (defined > 0) & ((boot < 0) | has_boot)
    return z, mask.astype(np.float64)


def nstep_value_targets_loop(rewards: list[float], root_values: list[float], terminated: bool,
                             n: int, discount: float, off_policy: list[bool] | None = None
                             ) -> list[float]:
    """Plain reference for one complete episode: rewards r_0..r_{T-1}, root values v_0..v_T
    (v_T of the final observation, NaN allowed). Returns z_0..z_T (z_T = 0 if terminated).
    `off_policy` (one per move): the sum stops before an off-policy move and bootstraps there."""
    T = len(rewards)
    off = off_policy or [False] * T
    out = []
    for t in range(T + 1):
        z, g = 0.0, 1.0
        i = t
        while i < T and i < t + n and not off[i]:
            z += g * rewards[i]
            g *= discount
            i += 1
        if i == T and terminated:
            out.append(z)
        else:
            out.append(z + g * root_values[i])
    return out
