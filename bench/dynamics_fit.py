"""Benchmark: how well the `lucid` dynamics can fit a task's one-step action effect. Prints JSON.

The search can only rank actions as well as its dynamics tells their next states apart. This
fits the project's own MDN-RNN step (shared.models.MDNRNN, from h = c = 0 as at a search root)
to simulator transitions, with the state itself as the latent (standardised; no VAE, so what is
measured is the dynamics' capacity alone), once per `--hidden` width (model.dynamics_hidden; 0
is the paper's MDN-RNN), and scores each on held-out states: at each, 64 random grid actions
are played from the same simulator state (set_state), and R^2 = 1 - sum |mean prediction -
true next state|^2 / sum |true next state - its mean over the 64|^2, averaged over the states.
1 is a perfect action effect, 0 no better than ignoring the action. `--mean-weight` adds an MSE
of the mixture mean to the target beside the NLL (train.consistency_on=mean with
train.latent_consistency_weight), one fit per width and weight.

    python -m bench.dynamics_fit --env HalfCheetah-v5 --repeat 2 --hidden 0,256 --json
    python -m bench.dynamics_fit --hidden 0 --mean-weight 0,10,100 --json
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import gymnasium
import numpy as np
import torch

from shared.config import ModelConfig
from shared.models import MDNRNN

ACTIONS_PER_STATE = 64


class _Sim:
    """A gymnasium MuJoCo env driven below its wrappers: grid actions held `repeat` steps,
    its state read and set directly."""

    def __init__(self, env_id: str, bins: int, repeat: int, seed: int) -> None:
        self.env = gymnasium.make(env_id).unwrapped
        if not hasattr(self.env, "set_state"):
            raise ValueError(f"{env_id} is not a MuJoCo env (no set_state)")
        self.repeat, self.seed = repeat, seed
        self.low, self.high = self.env.action_space.low, self.env.action_space.high
        self.bins, self.act_dim = bins, self.low.shape[0]
        self.episodes = 0
        self.reset()

    def reset(self) -> None:
        self.env.reset(seed=self.seed + self.episodes)
        self.episodes += 1

    def draw(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """A uniformly random grid action [act_dim], or n of them [n, act_dim]."""
        idx = rng.integers(0, self.bins, (self.act_dim,) if n is None else (n, self.act_dim))
        return (self.low + (self.high - self.low) * idx / (self.bins - 1)).astype(np.float32)

    def normalised(self, a: np.ndarray) -> torch.Tensor:
        """Actuator values in [-1, 1], the dynamics' action input (LucidModel.action_inputs)."""
        return torch.tensor(2 * (a - self.low) / (self.high - self.low) - 1, dtype=torch.float32)

    def obs(self) -> np.ndarray:
        return np.asarray(self.env._get_obs(), np.float32)

    def step(self, a: np.ndarray) -> tuple[np.ndarray, bool]:
        ended = False
        for _ in range(self.repeat):
            _, _, terminated, _, _ = self.env.step(a)
            ended = ended or bool(terminated)
        return self.obs(), ended


def _collect(sim: _Sim, n: int, rng: np.random.Generator, episode_len: int = 500):
    """n transitions of sticky random play (each step keeps the last action with p 0.5)."""
    S, A, N = [], [], []
    a, t = sim.draw(rng), 0
    for _ in range(n):
        if rng.random() < 0.5:
            a = sim.draw(rng)
        s = sim.obs()
        nxt, ended = sim.step(a)
        S.append(s)
        A.append(a)
        N.append(nxt)
        t += 1
        if ended or t >= episode_len:
            sim.reset()
            t = 0
    return np.array(S, np.float32), np.array(A, np.float32), np.array(N, np.float32)


def _probe_set(sim: _Sim, states: int, rng: np.random.Generator, gap: int = 10):
    """[states, 64, D] start observations, actions and true next observations: the states are
    every `gap`-th of fresh episodes of random play, each then stepped with 64 random actions.
    On a task random play ends within `gap` steps (InvertedPendulum) gathering them takes
    minutes; on locomotion seconds."""
    starts, acts, nexts = [], [], []
    sim.reset()
    t = 0
    while len(starts) < states:
        _, ended = sim.step(sim.draw(rng))
        t += 1
        if ended or t >= 500:
            sim.reset()
            t = 0
            continue
        if t % gap:
            continue
        qpos, qvel = sim.env.data.qpos.copy(), sim.env.data.qvel.copy()
        start, a = sim.obs(), sim.draw(rng, ACTIONS_PER_STATE)
        nx = []
        for row in a:
            sim.env.set_state(qpos, qvel)
            nx.append(sim.step(row)[0])
        sim.env.set_state(qpos, qvel)  # play on from the state itself
        starts.append(np.repeat(start[None], ACTIONS_PER_STATE, 0))
        acts.append(a)
        nexts.append(np.array(nx))
    return np.array(starts), np.array(acts, np.float32), np.array(nexts)


def _r2(model: MDNRNN, S: torch.Tensor, A: torch.Tensor, N: torch.Tensor) -> float:
    with torch.no_grad():
        B = S.shape[0] * S.shape[1]
        zeros = torch.zeros(B, model.H)
        mix, _, _, _ = model.step(S.reshape(B, -1), A.reshape(B, -1), zeros, zeros)
        pred = mix.mean().reshape(N.shape)
    err = ((pred - N) ** 2).sum((1, 2))
    var = ((N - N.mean(1, keepdim=True)) ** 2).sum((1, 2))
    return float((1 - err / var.clamp_min(1e-12)).mean())


def bench_dynamics_fit(env_id: str = "HalfCheetah-v5", bins: int = 4, repeat: int = 2,
                       transitions: int = 40_000, updates: int = 20_000,
                       hidden: tuple[int, ...] = (0, 256), layers: int = 2, rnn_hidden: int = 128,
                       mixtures: int = 3, batch: int = 256, lr: float = 1e-3, states: int = 200,
                       seed: int = 0, mean_weights: tuple[float, ...] = (0.0,)) -> dict[str, Any]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    sim = _Sim(env_id, bins, repeat, seed)
    t0 = time.perf_counter()
    S, A, N = _collect(sim, transitions, rng)
    probe = _probe_set(sim, states, rng)
    mu, sd = S.mean(0), S.std(0) + 1e-2  # model.normalize_state's floor

    def std(x):
        return torch.tensor((x - mu) / sd)

    Xs, Xa, Y = std(S), sim.normalised(A), std(N)
    PS, PA, PN = std(probe[0]), sim.normalised(probe[1]), std(probe[2])
    shapes = argparse.Namespace(act_dim=sim.act_dim)
    out: dict[str, Any] = {"bench": "dynamics_fit", "env": env_id, "bins": bins, "repeat": repeat,
                           "transitions": transitions, "updates": updates, "states": states,
                           "data_s": round(time.perf_counter() - t0, 1), "fits": []}
    for width, mean_w in [(wd, mw) for wd in hidden for mw in mean_weights]:
        cfg = ModelConfig(latent_dim=S.shape[1], rnn_hidden=rnn_hidden, mixtures=mixtures,
                          dynamics_hidden=width, dynamics_layers=layers)
        model = MDNRNN(shapes, cfg)
        opt = torch.optim.Adam(model.parameters(), lr)
        zeros = torch.zeros(batch, rnn_hidden)
        curve, t1 = [], time.perf_counter()
        for it in range(1, updates + 1):
            idx = torch.randint(0, len(Xs), (batch,))
            mix, _, _, _ = model.step(Xs[idx], Xa[idx], zeros, zeros)
            loss = -mix.log_prob(Y[idx]).mean()
            if mean_w:  # train.consistency_on=mean: the mixture mean pulled onto the target
                loss = loss + mean_w * (mix.mean() - Y[idx]).pow(2).mean(-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            if it % max(1, updates // 4) == 0:
                curve.append([it, round(_r2(model, PS, PA, PN), 4)])
        out["fits"].append({"dynamics_hidden": width, "dynamics_layers": layers if width else 0,
                            "mean_weight": mean_w,
                            "parameters": sum(p.numel() for p in model.parameters()),
                            "action_effect_r2": curve[-1][1], "r2_by_update": curve,
                            "seconds": round(time.perf_counter() - t1, 1)})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="HalfCheetah-v5")
    p.add_argument("--bins", type=int, default=4)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--transitions", type=int, default=40_000)
    p.add_argument("--updates", type=int, default=20_000)
    p.add_argument("--hidden", default="0,256", help="model.dynamics_hidden widths, comma-separated")
    p.add_argument("--mean-weight", default="0",
                   help="weights of an MSE on the mixture mean beside the NLL, comma-separated")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    torch.set_num_threads(1)
    out = bench_dynamics_fit(a.env, a.bins, a.repeat, a.transitions, a.updates,
                             tuple(int(x) for x in a.hidden.split(",")), seed=a.seed,
                             mean_weights=tuple(float(x) for x in a.mean_weight.split(",")))
    print(json.dumps(out) if a.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
