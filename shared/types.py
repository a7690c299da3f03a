"""The data that crosses a process boundary (actor -> replay -> learner), one frozen dataclass each.

The wire protocol (`shared.wire`) encodes exactly these. Shapes are in the comments:
R = rows in a segment, A = joint actions, H, W = frame size, D = state size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Segment:
    """A contiguous piece of one episode played by one environment of one actor.

    Row i holds observation o_{start_step+i} and, unless it is the episode's final row, the action
    taken there, the reward that followed, the search's visit distribution and root value. The
    final row of an episode (only in the segment with `ends_episode`) carries its observation
    with action -1: it is the target of the last transition's latent and has no decision.
    Frames are stored once, unstacked; frame stacks are built when sampling.
    """

    actor_run_id: str  # random hex id drawn once per actor process
    seq: int  # segment number within that actor run, from 0; (actor_run_id, seq) is unique
    episode_id: int  # episode number within that actor run
    start_step: int  # step index (within the episode) of row 0
    weights_version: int  # version of the weights the actions were chosen with (-1: random)
    obs: np.ndarray  # uint8 [R, H, W, 3] (pixels) or float32 [R, D] (state)
    actions: np.ndarray  # int64 [R] joint action index (every action mode); -1 on the final row
    rewards: np.ndarray  # float32 [R]; reward after the row's action (0 on the final row)
    policies: np.ndarray  # float32 [R, A]; search visit distribution (uniform for random play)
    root_values: np.ndarray  # float32 [R]; search root value, NaN where there was no search
    ends_episode: bool  # the last row is the episode's final observation
    terminated: bool  # the episode ended by termination (not a time limit); needs ends_episode

    @property
    def num_rows(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_transitions(self) -> int:
        return int(np.count_nonzero(self.actions >= 0))


def _empty() -> np.ndarray:
    return np.zeros(0, dtype=np.float32)


@dataclass(frozen=True)
class Batch:
    """Training samples built by the replay: K-step unrolls with their targets.

    B = batch size, K = unroll steps. Step k of sample b is row t_b + k of its episode. Masks are
    1 where a target exists: beyond the end of what the replay holds a target is masked; after a
    termination the episode continues as an absorbing state (reward 0, value 0, no policy).
    """

    obs: np.ndarray  # uint8 [B, K+1, C, H, W] (stacked frames) or float32 [B, K+1, D]
    obs_mask: np.ndarray  # float32 [B, K+1]; observation k exists (latent and recon targets)
    actions: np.ndarray  # int64 [B, K]; action taken at step k (random in absorbing steps)
    reward_target: np.ndarray  # float32 [B, K]; reward after the action of step k
    reward_mask: np.ndarray  # float32 [B, K]
    value_target: np.ndarray  # float32 [B, K+1]; n-step bootstrapped return z (paper Sec. III-C)
    value_mask: np.ndarray  # float32 [B, K+1]
    policy_target: np.ndarray  # float32 [B, K+1, A]; search visit distribution pi
    policy_mask: np.ndarray  # float32 [B, K+1]
    weights_version: np.ndarray  # int64 [B]; weights the row was played with (policy lag)
    indices: np.ndarray  # int64 [B]; replay rows of step 0 (for priority updates)
    # The parts of z, for value targets reanalysed with a recent network (MuZero Reanalyse):
    # z = value_reward_sum + bootstrap_discount * v(bootstrap_obs), defined where bootstrap_mask.
    # (empty [0] in a batch made without them, e.g. by hand in tests)
    value_reward_sum: np.ndarray = field(default_factory=_empty)  # float32 [B, K+1]; reward sum
    bootstrap_discount: np.ndarray = field(default_factory=_empty)  # float32 [B, K+1]; gamma^m
    bootstrap_mask: np.ndarray = field(default_factory=_empty)  # float32 [B, K+1]; z defined
    bootstrap_obs: np.ndarray = field(default_factory=_empty)  # like obs, at the bootstrap rows
    # Prioritized replay (replay.prioritized): each sample's importance-sampling weight
    # (N P(i))^-beta / max over the batch, which multiplies its loss; empty [0]: all 1.
    importance_weights: np.ndarray = field(default_factory=_empty)  # float32 [B]
    # 1 where step k is a terminated episode's final row or absorbing after it: no value follows
    # (the Q head's TD targets, train.q_target); empty [0]: none known, every step live.
    terminal: np.ndarray = field(default_factory=_empty)  # float32 [B, K+1]

    @property
    def size(self) -> int:
        return int(self.actions.shape[0])
