"""Batched open-loop MCTS (paper Sec. III-C; Lecarpentier et al. 2018).

A node stores no latent. It is identified by the action sequence from the root and keeps only
statistics: visits, the sum of backed-up values and the sum of sampled rewards. Every simulation
re-samples the latents by running the stochastic dynamics from the root along the node's action
sequence, so a node's Q is an average over the model's uncertainty, not one sample of it.

Selection is pUCT with MuZero's constants and min-max normalised Q (MuZero Appendix B); the root
prior gets Dirichlet noise. Many trees (one per environment of an actor) are searched together:
each simulation descends every tree, then runs the dynamics level by level with one network call
per depth level across all trees, then backs up every tree.

`actor.mcts_reference` is the same algorithm written plainly for one tree; the tests check that
both give the same visits on the same seeds. Randomness per tree comes from that tree's own
`numpy.random.Generator`, drawn in the same order in both implementations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from shared.config import SearchConfig


class SearchModel(Protocol):
    """What the search needs of a model (shared.models.LucidModel implements it)."""

    noise_dim: int

    def dynamics_inference(self, state: torch.Tensor, action: torch.Tensor, noise: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """(state [B, S], action [B], noise [B, noise_dim]) -> (next state, reward [B])."""
        ...

    def prediction_inference(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """state [B, S] -> (policy logits [B, A], value [B])."""
        ...


def draw_noise(rng: np.random.Generator, depth: int, noise_dim: int) -> np.ndarray:
    """Noise for one simulation's `depth` dynamics steps: [depth, noise_dim] float32; column 0
    uniform (mixture component), the rest standard normal. Shared by both implementations."""
    u = rng.random(depth)
    eps = rng.standard_normal((depth, noise_dim - 1)) if noise_dim > 1 else np.zeros((depth, 0))
    return np.concatenate([u[:, None], eps], axis=1).astype(np.float32)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Priors from policy logits, float64. Both search implementations use this one function, so
    they see bit-identical priors (computed in float32 by torch: 4096-way softmaxes are hot)."""
    t = torch.from_numpy(np.ascontiguousarray(logits, dtype=np.float32))
    return torch.softmax(t, -1).numpy().astype(np.float64)


def root_prior(logits: np.ndarray, rng: np.random.Generator, cfg: SearchConfig, add_noise: bool
               ) -> np.ndarray:
    """Softmax prior at the root, mixed with Dirichlet noise when exploring (MuZero)."""
    p = softmax(logits)
    if add_noise and cfg.exploration_fraction > 0:
        noise = rng.dirichlet([cfg.dirichlet_alpha] * p.shape[-1])
        p = (1 - cfg.exploration_fraction) * p + cfg.exploration_fraction * noise
    return p


def select_action(visits: np.ndarray, temperature: float, rng: np.random.Generator) -> int:
    """Visit-count action selection: argmax at temperature 0 (first on ties), else sampled from
    visits^(1/T). The root's action choice and the policy target sit behind this seam."""
    if temperature == 0:
        return int(np.argmax(visits))
    logw = np.log(np.maximum(visits, 1e-12)) / temperature
    w = np.exp(logw - logw.max())
    w[visits == 0] = 0.0
    if w.sum() <= 0:
        w = np.ones_like(w)
    return int(rng.choice(len(w), p=w / w.sum()))


@dataclass
class SearchResult:
    """The outcome of searching T trees. Node arrays keep the whole trees for the pictures."""

    visits: np.ndarray  # float64 [T, A] visit counts of the root's children
    root_value: np.ndarray  # float64 [T] mean backed-up value at the root
    q: np.ndarray  # float64 [T, A] mean Q of the root's children (NaN where unvisited)
    root_prior: np.ndarray  # float64 [T, A] the (noised) prior the search used
    # full trees: node 0 is the root; parent -1 for the root
    node_parent: np.ndarray  # int32 [T, N]
    node_action: np.ndarray  # int32 [T, N] action from parent (-1 root)
    node_visits: np.ndarray  # int64 [T, N]
    node_value_sum: np.ndarray  # float64 [T, N] sum of values backed up from this node on
    node_reward_sum: np.ndarray  # float64 [T, N] sum of sampled incoming rewards
    node_prior: np.ndarray  # float64 [T, N] prior of the node's incoming edge
    num_nodes: np.ndarray  # int32 [T]

    def policy(self) -> np.ndarray:
        """Visit distribution [T, A]: the policy target pi_t (paper l_p)."""
        return self.visits / np.maximum(self.visits.sum(-1, keepdims=True), 1)


def top_candidates(p: np.ndarray, c: int) -> np.ndarray:
    """Per row of p [T, A]: the c actions of highest prior, ties broken towards the lower action
    index, returned sorted by action index [T, c].

    pUCT scores every unvisited child of a node alike except for its prior, so the best unvisited
    child is always the highest-prior one; a search of S simulations visits at most S children
    of a node, so the S + 1 highest priors always contain the child a full argmax over all A
    would pick (with the same lowest-index tie rule). Selection then costs O(S), not O(A).
    """
    T, A = p.shape
    if c >= A:
        return np.broadcast_to(np.arange(A, dtype=np.int64), (T, A)).copy()
    vals, idx = torch.topk(torch.from_numpy(p), c, dim=1, sorted=True)
    thr_t = vals[:, -1:]
    # fast path: no value equal to the c-th largest outside the chosen set, so no tie to break
    if bool(((torch.from_numpy(p) == thr_t).sum(1) == (vals == thr_t).sum(1)).all()):
        return np.sort(idx.numpy(), axis=1)
    thr = thr_t.numpy()
    above = p > thr
    need = c - above.sum(1, keepdims=True)
    tie = p == thr
    take = above | (tie & (np.cumsum(tie, axis=1) <= need))
    return np.nonzero(take)[1].reshape(T, c)


class BatchedMCTS:
    """Open-loop MCTS over T trees at once.

    Tree storage is per node and per candidate slot (see `top_candidates`): the slot's action, its
    prior and its child node. Node statistics: visits, the sum of values backed up from the node
    on, the sum of sampled incoming rewards, and the network value at expansion.
    """

    def __init__(self, cfg: SearchConfig, num_actions: int, discount: float) -> None:
        self.cfg = cfg
        self.A = num_actions
        self.discount = discount
        self.C = min(num_actions, cfg.simulations + 1)

    def run(self, model: SearchModel, root_state: torch.Tensor, root_logits: np.ndarray,
            root_value: np.ndarray, rngs: list[np.random.Generator], add_noise: bool
            ) -> SearchResult:
        """Search T trees from their root states; `rngs[t]` drives tree t's randomness."""
        cfg, C, gamma = self.cfg, self.C, self.discount
        T = root_state.shape[0]
        N = cfg.simulations + 1  # each simulation adds at most one node
        cand = np.zeros((T, N, C), dtype=np.int64)  # action of each candidate slot
        cand_prior = np.zeros((T, N, C), dtype=np.float64)
        cand_child = np.full((T, N, C), -1, dtype=np.int64)
        visits = np.zeros((T, N), dtype=np.int64)
        value_sum = np.zeros((T, N), dtype=np.float64)
        reward_sum = np.zeros((T, N), dtype=np.float64)
        net_value = np.zeros((T, N), dtype=np.float64)  # the network's value when expanded
        parent = np.full((T, N), -1, dtype=np.int32)
        action_in = np.full((T, N), -1, dtype=np.int32)
        edge_prior = np.zeros((T, N), dtype=np.float64)
        depth_of = np.zeros((T, N), dtype=np.int32)
        num_nodes = np.ones(T, dtype=np.int32)
        qmin = np.full(T, np.inf)
        qmax = np.full(T, -np.inf)
        net_value[:, 0] = root_value
        full_root_prior = np.stack([root_prior(root_logits[t], rngs[t], cfg, add_noise)
                                    for t in range(T)])
        cand[:, 0] = top_candidates(full_root_prior, C)
        cand_prior[:, 0] = np.take_along_axis(full_root_prior, cand[:, 0], 1)
        c1, c2 = cfg.pb_c_init, cfg.pb_c_base

        for _ in range(cfg.simulations):
            # 1. selection: descend all trees together, one vectorised pUCT step per level,
            #    until each reaches an edge without a child (or the depth cap)
            paths_nodes: list[list[int]] = [[0] for _ in range(T)]
            paths_actions: list[list[int]] = [[] for _ in range(T)]
            leaf_slot = [(-1, -1)] * T  # (parent node, slot) of a new leaf
            ids = np.arange(T)
            nd = np.zeros(T, dtype=np.int64)
            while ids.size:
                j = self._select(ids, nd, cand_prior, cand_child, visits, value_sum, reward_sum,
                                 net_value, qmin, qmax, c1, c2)
                acts = cand[ids, nd, j]
                ch = cand_child[ids, nd, j]
                keep = np.zeros(ids.size, dtype=bool)
                for k, t in enumerate(ids.tolist()):
                    paths_actions[t].append(int(acts[k]))
                    c = int(ch[k])
                    if c < 0:
                        leaf_slot[t] = (int(nd[k]), int(j[k]))
                    else:
                        paths_nodes[t].append(c)
                        keep[k] = depth_of[t, c] < cfg.max_depth  # rollout length cap
                ids, nd = ids[keep], ch[keep]

            # 2. open-loop evaluation: run the dynamics from the root along each path, one
            #    network call per depth level across the trees still descending, then one
            #    prediction call over all leaves.
            depth = np.array([len(p) for p in paths_actions])
            D = int(depth.max())
            noise = np.zeros((T, D, model.noise_dim), dtype=np.float32)
            acts = np.zeros((T, D), dtype=np.int64)
            for t in range(T):
                noise[t, : depth[t]] = draw_noise(rngs[t], int(depth[t]), model.noise_dim)
                acts[t, : depth[t]] = paths_actions[t]
            noise_t, acts_t = torch.from_numpy(noise), torch.from_numpy(acts)
            rewards = np.zeros((T, D))
            leaf_state = [None] * T
            state, live_prev = root_state, np.arange(T)
            for level in range(D):
                live = np.nonzero(depth > level)[0]
                if len(live) < len(live_prev):
                    state = state[torch.from_numpy(np.searchsorted(live_prev, live))]
                if len(live) == T:
                    act, nz = acts_t[:, level], noise_t[:, level]
                else:
                    sel = torch.from_numpy(live)
                    act, nz = acts_t[sel, level], noise_t[sel, level]
                state, r = model.dynamics_inference(state, act, nz)
                rewards[live, level] = r.numpy()
                for j in np.nonzero(depth[live] == level + 1)[0]:
                    leaf_state[live[j]] = state[j]
                live_prev = live
            leaf_logits, leaf_value = model.prediction_inference(torch.stack(leaf_state))
            leaf_value = leaf_value.numpy().astype(np.float64)
            new = [t for t in range(T) if leaf_slot[t][0] >= 0]
            if new:
                lp = softmax(leaf_logits.numpy()[new])
                lc = top_candidates(lp, C)
                lcp = np.take_along_axis(lp, lc, 1)

            # 3. expansion and backup
            for t in range(T):
                path = paths_nodes[t]
                p, j = leaf_slot[t]
                if p >= 0:
                    leaf = int(num_nodes[t])
                    num_nodes[t] += 1
                    cand_child[t, p, j] = leaf
                    parent[t, leaf] = p
                    action_in[t, leaf] = cand[t, p, j]
                    edge_prior[t, leaf] = cand_prior[t, p, j]
                    depth_of[t, leaf] = depth_of[t, p] + 1
                    k = new.index(t)
                    cand[t, leaf] = lc[k]
                    cand_prior[t, leaf] = lcp[k]
                    net_value[t, leaf] = leaf_value[t]
                    path = path + [leaf]
                g = float(leaf_value[t])
                for i in range(len(path) - 1, 0, -1):  # path: root ... leaf
                    nd = path[i]
                    r = float(rewards[t, i - 1])
                    value_sum[t, nd] += g
                    reward_sum[t, nd] += r
                    visits[t, nd] += 1
                    g = r + gamma * g
                    qv = (reward_sum[t, nd] + gamma * value_sum[t, nd]) / visits[t, nd]
                    qmin[t] = min(qmin[t], qv)
                    qmax[t] = max(qmax[t], qv)
                value_sum[t, 0] += g
                visits[t, 0] += 1

        return self._result(cand, cand_child, visits, value_sum, reward_sum, full_root_prior,
                            parent, action_in, edge_prior, num_nodes)

    def _select(self, ids, nd, cand_prior, cand_child, visits, value_sum, reward_sum, net_value,
                qmin, qmax, c1, c2) -> np.ndarray:
        """pUCT over the candidate slots of node nd[i] of tree ids[i] (MuZero Appendix B), with
        min-max normalised Q; returns the chosen slot per tree.

        An unvisited child is scored with its parent's value estimate rather than 0: with
        rewards that barely differ between actions (a balancing task), min-max normalisation
        stretches tiny Q differences to [0, 1], and scoring unvisited children as the worst
        would make the search commit to whichever child it tried first.
        """
        ch = cand_child[ids, nd]  # [n, C]
        has = ch >= 0
        chs = np.where(has, ch, 0)
        rows = ids[:, None]
        cv = np.where(has, visits[rows, chs], 0)
        pv = visits[ids, nd]
        parent_v = np.where(pv > 0, value_sum[ids, nd] / np.maximum(pv, 1), net_value[ids, nd])
        q = np.where(cv > 0, (reward_sum[rows, chs] + self.discount * value_sum[rows, chs])
                     / np.maximum(cv, 1), parent_v[:, None])
        lo = np.minimum(qmin[ids], parent_v)
        hi = np.maximum(qmax[ids], parent_v)
        span = hi - lo
        ok = span > 0
        qn = np.where(ok[:, None], (q - lo[:, None]) / np.where(ok, span, 1.0)[:, None], 0.0)
        # A node's count includes the evaluation that expanded it, so the root's first choice
        # follows the prior instead of a tie at zero.
        pvf = np.maximum(pv, 1).astype(np.float64)
        pb = (np.log((pvf + c2 + 1) / c2) + c1) * np.sqrt(pvf)
        score = qn + cand_prior[ids, nd] * (pb[:, None] / (cv + 1))
        return score.argmax(axis=1)

    def _result(self, cand, cand_child, visits, value_sum, reward_sum, full_root_prior, parent,
                action_in, edge_prior, num_nodes) -> SearchResult:
        T, A, gamma = cand.shape[0], self.A, self.discount
        rc = cand_child[:, 0]
        has = rc >= 0
        idx = np.where(has, rc, 0)
        tt = np.arange(T)[:, None]
        cv = np.where(has, visits[tt, idx], 0).astype(np.float64)
        cq = np.where(cv > 0, (reward_sum[tt, idx] + gamma * value_sum[tt, idx]) / np.maximum(cv, 1),
                      np.nan)
        full_v = np.zeros((T, A))
        full_q = np.full((T, A), np.nan)
        np.put_along_axis(full_v, cand[:, 0], cv, 1)
        np.put_along_axis(full_q, cand[:, 0], cq, 1)
        root_value = value_sum[:, 0] / np.maximum(visits[:, 0], 1)
        return SearchResult(visits=full_v, root_value=root_value, q=full_q,
                            root_prior=full_root_prior, node_parent=parent, node_action=action_in,
                            node_visits=visits, node_value_sum=value_sum,
                            node_reward_sum=reward_sum, node_prior=edge_prior, num_nodes=num_nodes)


def mean_q(reward_sum: float, value_sum: float, visits: int, gamma: float) -> float:
    return (reward_sum + gamma * value_sum) / visits if visits else math.nan
