"""`explain ranking`: does the model rank actions as the simulator does?

A search can only improve on the policy where the model tells better actions from worse ones.
This check puts that to the simulator. Along a greedy episode played with the checkpoint, at
`samples` states, it takes candidate actions: the one the search played, every single-actuator
deviation from it (one actuator's bin changed; grid action sets), and `candidates` uniformly
random actions. For each candidate a at state s it computes three numbers:

- model:  Q1 = r^(s, a) + gamma v(g(s, a)), the model's one-step value, with the dynamics'
  mean latent (the search's `search.latent=mean`);
- oracle: r(s, a) + gamma v(h(o')), the true reward and the value head at the true next
  observation: the value head alone, with perfect dynamics;
- Q head: Q(s, a) read off the state and the action (models with model.q_head only);
- true:   the simulator's return of playing a, then `horizon` steps of the policy head's mode,
  discounted, plus gamma^(horizon+1) v at the observation reached (the simulator is put back
  into s with set_state before each candidate).

It reports Spearman's rank correlation of model and oracle against true, over all candidates
and over the deviations with the played action, the share of candidates that beat the played
action in the simulator, and what the model's own pick among them gains there. Files:
<run_dir>/explain/ranking.png and ranking.json.
"""

from __future__ import annotations

import numpy as np
import torch
from matplotlib.figure import Figure

from explain.common import (
    ExplainError,
    Loaded,
    explain_dir,
    new_figure,
    play_episodes,
    save_figure,
    wrap,
    write_json,
)
from shared.envs import FrameStacker, LucidEnv


def spearman(a, b) -> float:
    """Spearman's rank correlation of two equal-length sequences (average ranks on ties);
    NaN where either is constant or shorter than 2."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size < 2 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    ra, rb = _ranks(a), _ranks(b)
    return float(np.corrcoef(ra, rb)[0, 1])


def _ranks(x: np.ndarray) -> np.ndarray:
    order = np.argsort(x, kind="stable")
    r = np.empty(x.size)
    r[order] = np.arange(x.size, dtype=np.float64)
    for v in np.unique(x):  # ties: their mean rank
        tie = x == v
        if tie.sum() > 1:
            r[tie] = r[tie].mean()
    return r


def deviations(spec, action: int) -> list[int]:
    """Every grid action that differs from `action` in exactly one actuator's bin ([] for a
    codebook, whose actions have no bins)."""
    if not spec.bins:
        return []
    b = spec.action_bins(action)
    radix = spec.bins ** np.arange(spec.act_dim - 1, -1, -1, dtype=np.int64)
    out = []
    for j in range(spec.act_dim):
        for v in range(spec.bins):
            if v != b[j]:
                nb = b.copy()
                nb[j] = v
                out.append(int(nb @ radix))
    return out


class Prober:
    """The model's and the simulator's values of candidate actions at recorded states."""

    def __init__(self, loaded: Loaded, horizon: int, seed: int) -> None:
        self.loaded, self.horizon = loaded, int(horizon)
        self.model, self.spec = loaded.model, loaded.spec
        self.gamma = float(loaded.cfg.train.discount)
        self.env = LucidEnv(loaded.cfg.env, loaded.spec, seed=seed)
        self.env.reset()

    def close(self) -> None:
        self.env.close()

    @torch.no_grad()
    def mode(self, stack: np.ndarray) -> tuple[int, float]:
        """(the policy head's most probable action, the value head's value) at one input."""
        _, logits, value = self.model.initial_inference(torch.as_tensor(stack[None]))
        lg = logits[0]
        if self.spec.sampled:  # per-actuator log-probabilities: each actuator's best bin
            bins = lg.view(self.spec.act_dim, self.spec.bins).argmax(-1).numpy()
            radix = self.spec.bins ** np.arange(self.spec.act_dim - 1, -1, -1)
            return int(bins @ radix), float(value[0])
        return int(lg.argmax()), float(value[0])

    @torch.no_grad()
    def model_q1(self, stack: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Q1 = r^ + gamma v(g(s, a)) per action, the dynamics at their mean latent."""
        s, _, _ = self.model.initial_inference(torch.as_tensor(stack[None]))
        acts = torch.as_tensor(np.asarray(actions, np.int64))
        nxt, r = self.model.dynamics_inference(s.expand(len(acts), -1), acts, None)
        _, v = self.model.prediction_inference(nxt)
        return (r.double() + self.gamma * v.double()).numpy()

    @torch.no_grad()
    def q_head(self, stack: np.ndarray, actions: np.ndarray) -> np.ndarray | None:
        """Q(s, a) of the Q head per action (None: the model has none)."""
        if self.model.q_net is None:
            return None
        s, _, _ = self.model.initial_inference(torch.as_tensor(stack[None]))
        acts = torch.as_tensor(np.asarray(actions, np.int64))
        raw = self.model.q_raw(s.expand(len(acts), -1), acts)
        return self.model.real_units(raw).double().numpy()

    def simulate(self, qpos, qvel, t: int, frames: list[np.ndarray], action: int
                 ) -> tuple[float, float]:
        """(true, oracle) of one candidate from the simulator state (qpos, qvel) at episode step
        t; frames: the observations up to o_t that the frame stack holds."""
        env, k = self.env, self.spec.frame_stack
        env.restore(qpos, qvel, t)
        stacker = FrameStacker(k)
        stacker.reset(frames[0])
        for f in frames[1:]:
            stacker.push(f)
        obs, r, term, trunc = env.step(action)
        stack = stacker.push(obs)
        nxt_a, v_next = self.mode(stack)
        oracle = r + (0.0 if term else self.gamma * v_next)
        ret, disc = float(r), 1.0
        for _ in range(self.horizon):
            if term or trunc:
                return ret, oracle
            disc *= self.gamma
            obs, r, term, trunc = env.step(nxt_a)
            stack = stacker.push(obs)
            ret += disc * r
            nxt_a, v_next = self.mode(stack)
        return (ret if term else ret + disc * self.gamma * v_next), oracle


def run_ranking(loaded: Loaded, samples: int, candidates: int, horizon: int, steps: int,
                policy: str, seed: int) -> list:
    if samples < 1 or candidates < 0 or horizon < 0:
        raise ExplainError("ranking: --samples must be >= 1, --candidates and --horizon >= 0")
    spec = loaded.spec
    episodes = play_episodes(loaded, steps, policy, seed, label="explain ranking: playing")
    ep = max(episodes, key=lambda e: e.length)
    if ep.length < 1:
        raise ExplainError("ranking: the episode has no decision to probe")
    ts = np.unique(np.linspace(0, ep.length - 1, min(samples, ep.length)).round().astype(int))
    rng = np.random.default_rng(seed)
    prober = Prober(loaded, horizon, seed)
    k = spec.frame_stack
    rows, scatter = [], []
    try:
        for t in ts:
            t = int(t)
            played = int(ep.actions[t])
            devs = deviations(spec, played)
            pool = np.setdiff1d(np.arange(spec.num_actions), [played, *devs]) \
                if spec.num_actions <= 1 << 20 else None
            if pool is not None:
                rnd = rng.choice(pool, size=min(candidates, pool.size), replace=False).tolist()
            else:  # a sampled grid too large to list: draws, repeats skipped
                rnd = list({int(a) for a in rng.integers(spec.num_actions, size=candidates)}
                           - {played, *devs})
            cands = np.array([played, *devs, *rnd], dtype=np.int64)
            frames = [ep.frames[max(0, i)] for i in range(t - k + 1, t + 1)]
            mq = prober.model_q1(ep.stacks[t], cands)
            qq = prober.q_head(ep.stacks[t], cands)
            sim = [prober.simulate(ep.qpos[t], ep.qvel[t], t, frames, int(a)) for a in cands]
            tq = np.array([s[0] for s in sim])
            oq = np.array([s[1] for s in sim])
            nd = 1 + len(devs)
            pick = int(np.argmax(mq))
            row = {
                "t": t, "played": played, "candidates": int(cands.size),
                "deviations": len(devs),
                "rho_model": spearman(mq, tq), "rho_oracle": spearman(oq, tq),
                "rho_model_deviations": spearman(mq[:nd], tq[:nd]) if devs else None,
                "rho_oracle_deviations": spearman(oq[:nd], tq[:nd]) if devs else None,
                "rho_q": spearman(qq, tq) if qq is not None else None,
                "rho_q_deviations": spearman(qq[:nd], tq[:nd]) if qq is not None and devs
                else None,
                "q_pick_true_gain": float(tq[int(np.argmax(qq))] - tq[0]) if qq is not None
                else None,
                "beat_played": float((tq[1:] > tq[0]).mean()) if cands.size > 1 else 0.0,
                "true_played": float(tq[0]), "model_played": float(mq[0]),
                "best_true_gain": float(tq.max() - tq[0]),
                "model_pick_true_gain": float(tq[pick] - tq[0]),
            }
            rows.append(row)
            scatter.append((mq - mq[0], tq - tq[0], nd))
    finally:
        prober.close()

    def mean(key: str) -> float | None:
        vals = [r[key] for r in rows if r[key] is not None and np.isfinite(r[key])]
        return float(np.mean(vals)) if vals else None

    summary = {key: mean(key) for key in ("rho_model", "rho_oracle", "rho_model_deviations",
                                          "rho_oracle_deviations", "rho_q", "rho_q_deviations",
                                          "beat_played", "best_true_gain",
                                          "model_pick_true_gain", "q_pick_true_gain")}
    fig = ranking_figure(scatter, rows, summary, loaded.describe(), horizon)
    out = explain_dir(loaded.run_dir)
    paths = save_figure(fig, out / "ranking", svg=False)
    paths.append(write_json(out / "ranking.json", {
        "figure": "ranking", "checkpoint": str(loaded.checkpoint), "learner_step": loaded.step,
        "env_id": spec.env_id, "obs_mode": spec.obs_mode, "policy": policy, "seed": seed,
        "horizon": horizon, "discount": prober.gamma, "episode_length": ep.length,
        "summary": summary, "states": rows}))
    return paths


def ranking_figure(scatter, rows, summary, describe: str, horizon: int) -> Figure:
    fig = new_figure(10.0, 4.4)
    ax = fig.add_subplot(1, 2, 1)
    for i, (dm, dt, nd) in enumerate(scatter):
        c = f"C{i % 10}"
        ax.scatter(dm[nd:], dt[nd:], s=9, color=c, alpha=0.45, marker="o")
        ax.scatter(dm[1:nd], dt[1:nd], s=14, color=c, alpha=0.9, marker="^")
    ax.axhline(0, color="k", lw=0.6)
    ax.axvline(0, color="k", lw=0.6)
    ax.set_xlabel("model Q1(a) - Q1(played)")
    ax.set_ylabel(f"true Q(a) - Q(played), {horizon}-step rollout")
    ax.set_title("each point a candidate (triangles: one actuator changed)", fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    x = np.arange(len(rows))
    has_q = summary.get("rho_q") is not None
    w = 0.27 if has_q else 0.38
    left = -w if has_q else -w / 2
    ax2.bar(x + left, [np.nan_to_num(r["rho_model"]) for r in rows], w, label="model Q1")
    ax2.bar(x + left + w, [np.nan_to_num(r["rho_oracle"]) for r in rows], w,
            label="oracle: true r + gamma v(true s')")
    if has_q:
        ax2.bar(x + left + 2 * w, [np.nan_to_num(r["rho_q"]) for r in rows], w,
                label="Q head Q(s, a)")
    ax2.axhline(0, color="k", lw=0.6)
    ax2.set_xticks(x, [str(r["t"]) for r in rows], fontsize=7)
    ax2.set_xlabel("episode step")
    ax2.set_ylabel("Spearman rho against the simulator")
    ax2.set_ylim(-1, 1)
    ax2.legend(fontsize=7, loc="lower right")

    def f(v):
        return "n/a" if v is None else f"{v:+.2f}"

    ax2.set_title(wrap(f"mean rho: model {f(summary['rho_model'])}, oracle "
                       f"{f(summary['rho_oracle'])}; among one-actuator changes: model "
                       f"{f(summary['rho_model_deviations'])}, oracle "
                       f"{f(summary['rho_oracle_deviations'])}"
                       + (f"; Q head {f(summary['rho_q'])} (one-actuator changes "
                          f"{f(summary['rho_q_deviations'])})" if has_q else "")
                       + "; candidates beating the "
                       f"played action: {summary['beat_played']:.0%}", 4.6), fontsize=7)
    fig.suptitle(f"Does the model rank actions as the simulator does? -- {describe}",
                 fontsize=9)
    fig.tight_layout()
    return fig
