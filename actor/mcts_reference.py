"""Open-loop MCTS for one tree, written plainly: the reference the batched search is tested against.

Same algorithm and the same order of random draws as `actor.mcts.BatchedMCTS`, but with node
objects, one network call per dynamics step and batch size one. Slow on purpose: it is the
readable statement of what the fast version must compute. With `cfg.root == "gumbel"` the root
follows Gumbel MuZero (see `actor.mcts.BatchedMCTS`), scoring its considered actions one by one.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from actor.mcts import (
    SearchModel,
    considered_visits,
    draw_gumbel,
    draw_noise,
    lookahead_logits,
    node_candidates,
    noise_sampled_root,
    root_prior,
    sample_distinct,
    softmax,
)
from shared.config import SearchConfig


class Node:
    """Statistics of one action sequence from the root. No latent is stored (open loop)."""

    def __init__(self, prior: float, depth: int, net_value: float = 0.0) -> None:
        self.prior = prior
        self.net_value = net_value  # the network's value when the node was expanded
        self.depth = depth
        self.visits = 0
        self.value_sum = 0.0  # values backed up from this node on
        self.reward_sum = 0.0  # sampled rewards of the edge into this node
        self.children: dict[int, Node] = {}
        self.child_priors: np.ndarray | None = None
        # a sampled grid: the node's distinct sampled actions and their priors (beta-hat);
        # otherwise every action 0..A-1 with child_priors
        self.cands: list[int] | None = None
        self.cand_priors: list[float] | None = None
        # a Gumbel root's outputs (None otherwise): pi' [A], the action to play, the considered
        self.improved_policy: np.ndarray | None = None
        self.action: int | None = None
        self.considered: list[int] | None = None

    def q(self, gamma: float) -> float:
        return (self.reward_sum + gamma * self.value_sum) / max(self.visits, 1)


def _sample(node: Node, logits: np.ndarray, rng: np.random.Generator, cfg: SearchConfig,
            grid: tuple[int, int]) -> None:
    """A sampled grid's node: its candidates (K draws from its factorized policy, the distinct
    ones kept; or the K most probable), and their priors."""
    cand, prior = node_candidates(logits[None], [rng], cfg, grid)
    node.cands = [int(a) for a in cand[0] if a >= 0]
    node.cand_priors = [float(p) for a, p in zip(cand[0], prior[0], strict=True) if a >= 0]


def search_one(model: SearchModel, root_state: torch.Tensor, root_logits: np.ndarray,
               root_value: float, cfg: SearchConfig, discount: float, rng: np.random.Generator, add_noise: bool,
               grid: tuple[int, int] | None = None) -> tuple[np.ndarray, float, Node]:
    """Search one tree. root_state [1, S]. Returns (child visits [A], root value, root node);
    a Gumbel root also leaves its improved policy, action and considered set on the root node.
    grid = (act_dim, bins): a sampled grid; the visits returned are then those of the root's
    candidates, in `root.cands` order."""
    A = root_logits.shape[-1]
    if cfg.root_lookahead > 0:  # the one-step lookahead's prior, before any other draw
        root_logits = lookahead_logits(model, root_state, np.asarray(root_logits)[None], [rng],
                                       cfg, discount)[0]
    root = Node(1.0, 0, float(root_value))
    gumbel = cfg.root == "gumbel"
    sample = cfg.latent == "sample"  # `mean`: the dynamics' mixture mean, no draw
    acts: list[int] | range = range(A)  # a Gumbel root's action of each of its slots
    if grid and gumbel:
        # m distinct sampled actions with a uniform prior; Gumbel MuZero over their slots
        m = min(cfg.gumbel_considered, cfg.sampled_actions, grid[1] ** grid[0])
        acts = [int(a) for a in sample_distinct(root_logits, rng, m, grid[0], grid[1],
                                                cfg.sampled_mode_first, cfg.widened_actions,
                                                cfg.widen_temperature)]
        root.cands, root.cand_priors = list(acts), [1.0 / m] * m
        root.child_priors = np.full(m, 1.0 / m)
        logits64 = np.zeros(m)
        gl = draw_gumbel(rng, m, add_noise, cfg) + logits64
        considered = list(range(m))
        schedule = considered_visits(m, cfg.simulations)
    elif grid:
        _sample(root, root_logits, rng, cfg, grid)
        if add_noise and cfg.exploration_fraction > 0:
            K = min(cfg.sampled_actions, grid[1] ** grid[0])
            pr, cd = np.full(K, -np.inf), np.full(K, -1)
            pr[:len(root.cands)], cd[:len(root.cands)] = root.cand_priors, root.cands
            root.cand_priors = noise_sampled_root(pr, cd, rng, cfg)[:len(root.cands)].tolist()
    elif gumbel:
        root.child_priors = softmax(root_logits)  # no Dirichlet noise
        logits64 = np.asarray(root_logits, dtype=np.float64)
        gl = draw_gumbel(rng, A, add_noise, cfg) + logits64  # g + logits
        m = min(cfg.gumbel_considered, A)
        # top-m of g + logits, ties to the lower action; kept in ascending action order
        considered = sorted(sorted(range(A), key=lambda a: (-gl[a], a))[:m])
        schedule = considered_visits(m, cfg.simulations)
    else:
        root.child_priors = root_prior(root_logits, rng, cfg, add_noise)
    qmin, qmax = math.inf, -math.inf

    for sim in range(cfg.simulations):
        node, path, actions = root, [root], []
        leaf_parent: Node | None = None
        while True:
            if gumbel and node is root:
                best_a = acts[_gumbel_root_step(root, considered, gl, schedule[sim], qmin, qmax,
                                                cfg, discount, acts)]
            else:
                pv = float(max(node.visits, 1))
                pb = (math.log((pv + cfg.pb_c_base + 1) / cfg.pb_c_base) + cfg.pb_c_init) \
                    * math.sqrt(pv)
                parent_v = node.value_sum / node.visits if node.visits > 0 else node.net_value
                lo, hi = min(qmin, parent_v), max(qmax, parent_v)
                best, best_a = -math.inf, 0
                if grid:
                    options = list(zip(node.cands, node.cand_priors, strict=True))
                else:
                    options = [(a, node.child_priors[a]) for a in range(A)]
                for a, prior in options:
                    child = node.children.get(a)
                    cv = child.visits if child else 0
                    q = child.q(discount) if child is not None and cv > 0 else parent_v
                    qn = (q - lo) / (hi - lo) if hi > lo else 0.0
                    score = qn + prior * (pb / (cv + 1))
                    if score > best:
                        best, best_a = score, a
            actions.append(best_a)
            child = node.children.get(best_a)
            if child is None:
                leaf_parent = node
                break
            path.append(child)
            node = child
            if child.depth >= cfg.max_depth:
                break

        # open loop: re-sample the latents from the root along the action sequence
        noise = draw_noise(rng, len(actions), model.noise_dim) if sample else None
        state, rewards = root_state, []
        for level, a in enumerate(actions):
            state, r = model.dynamics_inference(
                state, torch.tensor([a], dtype=torch.long),
                torch.as_tensor(noise[level:level + 1]) if sample else None)
            rewards.append(float(r.numpy()[0]))
        logits, v = model.prediction_inference(state)
        leaf_logits, leaf_value = logits.numpy()[0], float(v.numpy()[0])

        if leaf_parent is not None:
            if grid:
                edge = leaf_parent.cand_priors[leaf_parent.cands.index(actions[-1])]
            else:
                edge = float(leaf_parent.child_priors[actions[-1]])
            leaf = Node(edge, leaf_parent.depth + 1, leaf_value)
            if grid:
                _sample(leaf, leaf_logits, rng, cfg, grid)
            else:
                leaf.child_priors = softmax(leaf_logits)
            leaf_parent.children[actions[-1]] = leaf
            path.append(leaf)

        g = leaf_value
        for i in range(len(path) - 1, 0, -1):
            nd = path[i]
            r = rewards[i - 1]
            nd.value_sum += g
            nd.reward_sum += r
            nd.visits += 1
            g = r + discount * g
            qv = nd.q(discount)
            qmin, qmax = min(qmin, qv), max(qmax, qv)
        root.value_sum += g
        root.visits += 1

    visits = np.array([root.children[a].visits if a in root.children else 0
                       for a in (root.cands if grid else range(A))], dtype=np.float64)
    if gumbel:
        _gumbel_final(root, considered, gl, logits64, float(root_value), qmin, qmax, cfg, discount,
                      acts)
    return visits, root.value_sum / max(root.visits, 1), root


def _sigma_scale(root: Node, cfg: SearchConfig) -> float:
    """(c_visit + max_b N(b)) c_scale: sigma(q) = this times the normalised q."""
    max_n = max((c.visits for c in root.children.values()), default=0)
    return (cfg.gumbel_c_visit + max_n) * cfg.gumbel_c_scale


def _gumbel_root_step(root: Node, considered: list[int], gl: np.ndarray, target: int,
                      qmin: float, qmax: float, cfg: SearchConfig, discount: float,
                      acts) -> int:
    """Sequential Halving at the root: among the considered slots with `target` visits, the
    highest g + logits + sigma(q_hat) (the lowest slot on ties). Slot a plays acts[a]."""
    parent_v = root.value_sum / root.visits if root.visits > 0 else root.net_value

    def q_of(a: int) -> float:  # an unvisited action scores with the root's value
        child = root.children.get(acts[a])
        return child.q(discount) if child is not None and child.visits > 0 else parent_v

    if cfg.gumbel_q_range == "root":
        lo, hi = min(q_of(a) for a in considered), max(q_of(a) for a in considered)
    else:
        lo, hi = min(qmin, parent_v), max(qmax, parent_v)
    sig = _sigma_scale(root, cfg)
    best, best_a = -math.inf, considered[0]
    for a in considered:
        child = root.children.get(acts[a])
        cv = child.visits if child else 0
        if cv != target:
            continue
        q = q_of(a)
        qn = (q - lo) / (hi - lo) if hi > lo else 0.0
        score = gl[a] + sig * qn
        if score > best:
            best, best_a = score, a
    return best_a


def _gumbel_final(root: Node, considered: list[int], gl: np.ndarray, logits: np.ndarray,
                  net_value: float, qmin: float, qmax: float, cfg: SearchConfig,
                  discount: float, acts) -> None:
    """Completed Q, the improved policy (over the slots) and the action of a Gumbel root, left
    on the root; slot a plays acts[a]."""
    A = len(logits)
    prior = root.child_priors
    kids = {a: root.children[acts[a]] for a in considered if acts[a] in root.children}
    visited = [a for a in considered if a in kids and kids[a].visits > 0]
    # mctx _compute_mixed_value, with priors floored at the smallest normal float
    tiny = np.finfo(np.float64).tiny
    sum_p = 0.0
    for a in visited:
        sum_p += max(float(prior[a]), tiny)
    wq = 0.0
    for a in visited:
        wq += max(float(prior[a]), tiny) * kids[a].q(discount) / sum_p
    sum_n = float(sum(kids[a].visits for a in visited))
    v_mix = (net_value + sum_n * wq) / (sum_n + 1)
    def completed(a: int) -> float:
        return kids[a].q(discount) if a in visited else v_mix

    if cfg.gumbel_q_range == "root":  # mctx: the range of the completed Q of all A actions
        lo, hi = min(completed(a) for a in range(A)), max(completed(a) for a in range(A))
    else:
        root_v = root.value_sum / root.visits if root.visits > 0 else root.net_value
        lo, hi = min(qmin, root_v, v_mix), max(qmax, root_v, v_mix)
    sig = _sigma_scale(root, cfg)

    def q_hat(a: int) -> float:
        return (completed(a) - lo) / (hi - lo) if hi > lo else 0.0

    root.improved_policy = softmax(np.array([logits[a] + sig * q_hat(a) for a in range(A)]))
    most = max(kids[a].visits if a in kids else 0 for a in considered)
    best, best_a = -math.inf, considered[0]
    for a in considered:
        if (kids[a].visits if a in kids else 0) != most:
            continue
        score = gl[a] + sig * q_hat(a)
        if score > best:
            best, best_a = score, a
    root.action = acts[best_a]
    root.considered = [acts[a] for a in considered]
    if cfg.gumbel_target == "best":  # all of the target on the slot played
        root.improved_policy = np.zeros(A)
        root.improved_policy[best_a] = 1.0
