"""Self-play: one actor steps several environments and searches all their trees together.

`SelfPlay.play_move()` is the acting loop's unit: stack frames, encode all environments in one
call, run the batched open-loop search, pick actions (by visit count with a pUCT root; a Gumbel
root, `search.root = "gumbel"`, picks its own and its policy target is the improved policy), step
the simulators and record rows. Finished pieces of episodes come out as `Segment`s
(shared.types), the unit the replay ingests. Modes: `train` (root noise, temperature), `eval` (no
noise, temperature 0: the paper's test episodes), `prior` (no search: each move the policy
head's most probable action, what the evaluation's `eval.prior_episodes` and `lucidzero play
--mode prior` set beside the search's episodes to show what the search adds) and `random`
(uniform actions: the bootstrap phase, no model needed). With a Gumbel root, `train` draws the
Gumbel noise and `eval` does not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from actor.mcts import BatchedMCTS, SearchResult, select_action
from actor.noise import perturb_grid_action, powerlaw_noise
from shared.config import RunConfig
from shared.envs import (
    EnvSpec,
    FrameStacker,
    LucidEnv,
    grid_index,
    marginal_targets,
    policy_width_for,
)
from shared.types import Segment

Mode = Literal["train", "eval", "prior", "random"]


@dataclass
class _EpisodeRows:
    """Rows of the current episode not yet sent in a segment."""

    start_step: int = 0
    frames: list[np.ndarray] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    policies: list[np.ndarray] = field(default_factory=list)
    root_values: list[float] = field(default_factory=list)
    min_version: int = 1 << 62

    def clear(self, start_step: int) -> None:
        self.__init__(start_step=start_step)


@dataclass
class MoveStats:
    finished: list[tuple[int, float, int]]  # (env index, return, length) of episodes ended now
    env_steps: int  # simulator steps: decisions x env.action_repeat
    search: SearchResult | None


class SelfPlay:
    """N environments, their frame stacks, the batched search, and segment assembly."""

    def __init__(self, cfg: RunConfig, spec: EnvSpec, model: torch.nn.Module | None, *,
                 num_envs: int, seed: int, mode: Mode, actor_run_id: str = "inline") -> None:
        self.cfg, self.spec, self.model, self.mode = cfg, spec, model, mode
        self.actor_run_id = actor_run_id
        self.num_envs = num_envs
        # per-actuator marginal targets for a factorized head (shared.envs.marginal_targets)
        self.marginals = marginal_targets(spec, cfg.model.policy_head)
        self.policy_width = policy_width_for(spec, cfg.model.policy_head)
        self.envs = [LucidEnv(cfg.env, spec, seed=seed + i) for i in range(num_envs)]
        self.stackers = [FrameStacker(spec.frame_stack) for _ in range(num_envs)]
        self.rngs = [np.random.default_rng([seed, i]) for i in range(num_envs)]
        self.mcts = BatchedMCTS(cfg.search, spec.num_actions, cfg.train.discount,
                                grid=search_grid(spec))
        self.weights_version = -1
        self.seq = 0
        self.next_episode_id = 0
        self.episode_ids = [0] * num_envs
        self.episode_returns = [0.0] * num_envs
        self.rows = [_EpisodeRows() for _ in range(num_envs)]
        self.env_steps = 0
        self.timing = {"env": 0.0, "search": 0.0}
        # search.colored_noise_scale: one sequence per actuator and episode (training play)
        self.colored = mode == "train" and cfg.search.colored_noise_scale > 0
        self.noise: list[np.ndarray | None] = [None] * num_envs
        for i in range(num_envs):
            self._start_episode(i)

    def _start_episode(self, i: int) -> None:
        frame = self.envs[i].reset()
        self.stackers[i].reset(frame)
        self.episode_ids[i] = self.next_episode_id
        self.next_episode_id += 1
        self.episode_returns[i] = 0.0
        self.rows[i].clear(0)
        self.rows[i].frames.append(frame)  # the observation the next action is chosen at
        if self.colored:
            c = self.cfg
            moves = -(-c.env.max_episode_steps // c.env.action_repeat)  # decisions, rounded up
            self.noise[i] = c.search.colored_noise_scale * powerlaw_noise(
                c.search.colored_noise_beta, (self.spec.act_dim, moves), self.rngs[i])

    def set_model(self, model: torch.nn.Module, version: int) -> None:
        """Play with new weights from the next move on."""
        self.model = model
        self.weights_version = version

    # ------------------------------------------------------------------------------------------
    def search(self, add_noise: bool) -> tuple[SearchResult, np.ndarray]:
        """Encode every env's frame stack in one call and search all trees together."""
        obs = torch.as_tensor(np.stack([s.stacked() for s in self.stackers]))
        state, logits, value = self.model.initial_inference(obs)
        res = self.mcts.run(self.model, state, logits.numpy(), value.numpy(), self.rngs, add_noise)
        return res, value.numpy()

    @torch.inference_mode()
    def _prior_moves(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        """Mode `prior`: no search. Each env's move is the policy head's most probable action
        (a factorized head's: each actuator's most probable bin), its policy row the head's
        own distribution (per-actuator marginals where the run's targets are those), its root
        value the value head's."""
        obs = torch.as_tensor(np.stack([s.stacked() for s in self.stackers]))
        state, logits, value = self.model.initial_inference(obs)
        actions = [int(a) for a in self.model.mode_action(logits)]
        if self.marginals:  # [N, act_dim * bins] log-probabilities per actuator
            per, _ = self.model.predict(state, per_actuator=True)
            policies = per.float().exp() / self.spec.act_dim
        else:
            policies = torch.softmax(logits.float(), -1)
        return actions, policies.numpy().astype(np.float32), value.float().numpy()

    def play_move(self) -> tuple[MoveStats, list[Segment]]:
        """One decision in every environment; returns stats and the segments completed."""
        A, W = self.spec.num_actions, self.policy_width
        t0 = time.perf_counter()
        res = None
        if self.mode == "random":
            actions = [int(r.integers(0, A)) for r in self.rngs]
            policies = np.full((self.num_envs, W), 1.0 / W, dtype=np.float32)
            root_values = np.full(self.num_envs, np.nan, dtype=np.float32)
        elif self.mode == "prior":
            actions, policies, root_values = self._prior_moves()
        else:
            train = self.mode == "train"
            res, _ = self.search(add_noise=train)
            temp = self.cfg.search.temperature if train else 0.0
            if self.cfg.search.root == "gumbel":  # the root's own choice, no temperature
                actions = [int(a) for a in res.action]
            elif self.spec.sampled:  # the root's candidate slots: no dense visits to read
                actions = [int(res.root_actions[i, select_action(res.root_visits[i], temp,
                                                                 self.rngs[i])])
                           for i in range(self.num_envs)]
            else:
                actions = [select_action(res.visits[i], temp, self.rngs[i])
                           for i in range(self.num_envs)]
            if self.colored:  # before the redraws: their bins stay uniform draws
                actions = [self._colored(i, a) for i, a in enumerate(actions)]
            eps = self.cfg.search.actuator_epsilon
            if train and eps > 0:
                actions = [explore_action(self.spec, a, eps, r)
                           for a, r in zip(actions, self.rngs, strict=True)]
            if self.marginals:
                policies = res.marginal_policy(self.spec.act_dim, self.spec.bins)
            else:
                policies = res.policy()
            policies = policies.astype(np.float32)
            root_values = res.root_value.astype(np.float32)
        t1 = time.perf_counter()
        segments: list[Segment] = []
        finished: list[tuple[int, float, int]] = []
        for i, env in enumerate(self.envs):
            rows = self.rows[i]
            rows.actions.append(actions[i])
            rows.policies.append(policies[i])
            rows.root_values.append(float(root_values[i]))
            rows.min_version = min(rows.min_version, self.weights_version)
            frame, reward, terminated, truncated = env.step(actions[i])
            rows.rewards.append(float(reward))
            rows.frames.append(frame)
            self.episode_returns[i] += float(reward)
            self.env_steps += self.cfg.env.action_repeat  # simulator steps
            if terminated or truncated:
                segments.append(self._flush(i, ends=True, terminated=terminated))
                finished.append((i, self.episode_returns[i], env.episode_steps))
                self._start_episode(i)
            else:
                self.stackers[i].push(frame)
                if len(rows.actions) >= self.cfg.actor.segment_length:
                    segments.append(self._flush(i, ends=False, terminated=False))
        self.timing["search"] += t1 - t0
        self.timing["env"] += time.perf_counter() - t1
        return MoveStats(finished, self.num_envs * self.cfg.env.action_repeat, res), segments

    def _colored(self, i: int, action: int) -> int:
        """Env i's move with its colored noise of this decision added (actor/noise.py)."""
        seq, rows = self.noise[i], self.rows[i]
        # the decision's index in the episode: the rows sent in earlier segments plus this one's
        t = min(rows.start_step + len(rows.actions), seq.shape[1] - 1)
        return perturb_grid_action(self.spec, action, seq[:, t])

    def _flush(self, i: int, ends: bool, terminated: bool) -> Segment:
        """Turn env i's pending rows into a Segment and start the next one."""
        rows = self.rows[i]
        n = len(rows.actions)  # frames holds n + 1: the last is the final / current observation
        frames = rows.frames if ends else rows.frames[:n]
        current = rows.frames[n]
        actions = rows.actions + ([-1] if ends else [])
        rewards = rows.rewards + ([0.0] if ends else [])
        pol = rows.policies + ([np.zeros(self.policy_width, dtype=np.float32)] if ends
                               else [])
        rv = rows.root_values + ([float("nan")] if ends else [])
        seg = Segment(
            actor_run_id=self.actor_run_id, seq=self.seq, episode_id=self.episode_ids[i],
            start_step=rows.start_step, weights_version=int(min(rows.min_version, self.weights_version)),
            obs=np.stack(frames).astype(self.spec.frame_dtype),
            actions=np.asarray(actions, dtype=np.int64),
            rewards=np.asarray(rewards, dtype=np.float32),
            policies=np.stack(pol).astype(np.float32),
            root_values=np.asarray(rv, dtype=np.float32),
            ends_episode=ends, terminated=bool(terminated and ends))
        self.seq += 1
        rows.clear(rows.start_step + n)
        if not ends:
            rows.frames.append(current)
        return seg

    def close(self) -> None:
        for env in self.envs:
            env.close()


def explore_action(spec: EnvSpec, action: int, epsilon: float, rng: np.random.Generator) -> int:
    """search.actuator_epsilon: each actuator's bin of a grid action (enumerated or sampled)
    replaced by a uniformly random bin with probability epsilon; a codebook action replaced
    by a uniformly random one with probability epsilon."""
    if not spec.bins:
        return int(rng.integers(0, spec.num_actions)) if rng.random() < epsilon else action
    bins = spec.action_bins(action)
    swap = rng.random(spec.act_dim) < epsilon
    if not swap.any():
        return action
    bins = np.where(swap, rng.integers(0, spec.bins, spec.act_dim), bins)
    return grid_index(bins, spec.bins)


def search_grid(spec: EnvSpec) -> tuple[int, int] | None:
    """BatchedMCTS's `grid` argument: (act_dim, bins) for a sampled grid, else None."""
    return (spec.act_dim, spec.bins) if spec.sampled else None


def evaluate(cfg: RunConfig, spec: EnvSpec, model: torch.nn.Module, episodes: int, seed: int,
             stop=None, mode: Mode = "eval") -> list[float]:
    """Play `episodes` greedy test episodes (no noise, temperature 0) together, one per env;
    their returns. The one evaluation of inline training and of the evaluator role. `stop` (a
    flag with `.set`) ends it between moves, returning [] then. `mode="prior"`: the policy
    head's most probable actions, no search (eval.prior_episodes)."""
    if mode not in ("eval", "prior"):
        raise ValueError(f"evaluate: mode {mode!r} must be 'eval' or 'prior'")
    sp = SelfPlay(cfg, spec, model, num_envs=episodes, seed=seed, mode=mode)
    returns: dict[int, float] = {}
    try:
        while len(returns) < episodes:
            if stop is not None and stop.set:
                return []
            stats, _ = sp.play_move()
            for i, ret, _length in stats.finished:
                returns.setdefault(i, ret)  # the first episode of each env counts
    finally:
        sp.close()
    return [returns[i] for i in range(episodes)]
