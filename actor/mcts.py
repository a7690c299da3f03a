"""Batched open-loop MCTS (paper Sec. III-C; Lecarpentier et al. 2018).

A node stores no latent. It is identified by the action sequence from the root and keeps only
statistics: visits, the sum of backed-up values and the sum of sampled rewards. Every simulation
re-samples the latents by running the stochastic dynamics from the root along the node's action
sequence, so a node's Q is an average over the model's uncertainty, not one sample of it. With
`search.latent = "mean"` the dynamics are deterministic, the path would give the same latents
at every visit, and a node keeps its state and incoming reward instead: a simulation then makes
one dynamics call (its new leaf's), not one per depth level of its path (the same numbers; 2.7x
less search time at 20 simulations and 3.8x at 50 on a HalfCheetah state checkpoint).

Selection is pUCT with MuZero's constants and min-max normalised Q (MuZero Appendix B); the root
prior gets Dirichlet noise. With `SearchConfig.root = "gumbel"` the root instead follows Gumbel
MuZero (Danihelka et al., ICLR 2022; mctx `gumbel_muzero_policy`): see `BatchedMCTS` and
`considered_visits`. With a sampled grid (`env.action_mode = "sampled"`, Sampled MuZero, Hubert et
al. 2021) no node enumerates the joint actions: each expanded node draws K =
`search.sampled_actions` joint actions from the factorized policy (`sample_candidates`),
duplicates merged, and pUCT runs over those with the prior beta-hat / beta * pi = beta-hat, each
candidate's share of the K draws; or (`search.sampled_rule = "top"`) takes the K most probable
joint actions (`top_joint`, a beam over the actuators) with their probabilities as priors. A
Gumbel root over a sampled grid considers m distinct sampled actions with a uniform prior
(`sample_distinct`; EfficientZero V2). Many trees (one per environment of an actor) are searched
together:
each simulation descends every tree, then runs the dynamics level by level with one network call
per depth level across all trees (sampled latents; the mean latent: one call for the new leaves),
then backs up every tree.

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

    def dynamics_inference(self, state: torch.Tensor, action: torch.Tensor,
                           noise: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(state [B, S], action [B], noise [B, noise_dim]) -> (next state, reward [B]); noise
        None (`search.latent=mean`): the deterministic next state, no draw."""
        ...

    def prediction_inference(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """state [B, S] -> (policy logits [B, A], value [B])."""
        ...


def draw_noise(rng: np.random.Generator, depth: int, noise_dim: int,
               out: np.ndarray | None = None) -> np.ndarray:
    """Noise for one simulation's `depth` dynamics steps: [depth, noise_dim] float32; column 0
    uniform (mixture component), the rest standard normal. Shared by both implementations.
    `out` ([depth, noise_dim] float32) receives the draws in place of a new array: the batched
    search writes each tree's rows straight into its level-major [D, T, noise_dim] buffer."""
    if out is None:
        out = np.empty((depth, noise_dim), dtype=np.float32)
    out[:, 0] = rng.random(depth)  # float64 draws rounded to float32, as astype would
    if noise_dim > 1:
        out[:, 1:] = rng.standard_normal((depth, noise_dim - 1))
    return out


def lookahead_logits(model: SearchModel, root_state: torch.Tensor, root_logits: np.ndarray,
                     rngs: list[np.random.Generator], cfg: SearchConfig, discount: float
                     ) -> np.ndarray:
    """`search.root_lookahead`: root logits [T, A] whose softmax is (1 - w) prior + w
    softmax(scale q1_hat) over K candidate actions per root (all A where K >= A, else K distinct
    uniform draws from rngs[t]), Q1 = r + gamma v(s') from one batched mean-latent dynamics and
    prediction call per root (or Q(s, a) from one Q head call: `search.lookahead_source=q`),
    q1_hat its min-max normalisation over the K (all 1 where they are equal).
    Shared by both search implementations, so they start from the same prior."""
    T, A = root_logits.shape
    K = min(cfg.root_lookahead, A)
    if K >= A:
        cand = np.tile(np.arange(A), (T, 1))
    else:
        cand = np.stack([np.sort(r.choice(A, size=K, replace=False)) for r in rngs])
    q1 = np.empty((T, K))
    for t in range(T):  # one call per root: the same products as the one-tree twin's, bit for bit
        if cfg.lookahead_source == "q":
            q1[t] = model.q_inference(root_state[t:t + 1].expand(K, -1),
                                      torch.from_numpy(np.ascontiguousarray(cand[t]))
                                      ).double().numpy()
            continue
        nxt, reward = model.dynamics_inference(root_state[t:t + 1].expand(K, -1),
                                               torch.from_numpy(np.ascontiguousarray(cand[t])),
                                               None)
        _, value = model.prediction_inference(nxt)
        q1[t] = (reward.double() + discount * value.double()).numpy()
    lo, hi = q1.min(1, keepdims=True), q1.max(1, keepdims=True)
    qhat = np.where(hi > lo, (q1 - lo) / np.maximum(hi - lo, 1e-300), 1.0)
    z = cfg.lookahead_scale * qhat
    z = np.exp(z - z.max(1, keepdims=True))
    look = np.zeros((T, A))
    np.put_along_axis(look, cand, z / z.sum(1, keepdims=True), axis=1)
    w = cfg.lookahead_weight
    mixed = (1 - w) * softmax(root_logits) + w * look
    return np.log(np.maximum(mixed, 1e-30)).astype(np.float32)


def softmax(logits: np.ndarray) -> np.ndarray:
    """Priors from policy logits, float64. Both search implementations use this one function, so
    they see bit-identical priors (computed in float32 by torch: 4096-way softmaxes are hot)."""
    t = torch.from_numpy(np.ascontiguousarray(logits, dtype=np.float32))
    return torch.softmax(t, -1).numpy().astype(np.float64)


def root_prior(logits: np.ndarray, rng: np.random.Generator, cfg: SearchConfig, add_noise: bool
               ) -> np.ndarray:
    """Softmax prior at the root, mixed with Dirichlet noise when exploring (MuZero)."""
    return _mix_noise(softmax(logits), [rng], cfg, add_noise)


def _mix_noise(p: np.ndarray, rngs: list[np.random.Generator], cfg: SearchConfig,
               add_noise: bool) -> np.ndarray:
    """Priors p ([A], or [T, A] with one generator per row) mixed with Dirichlet noise."""
    if add_noise and cfg.exploration_fraction > 0:
        alpha = np.full(p.shape[-1], cfg.dirichlet_alpha)
        noise = np.stack([rng.dirichlet(alpha) for rng in rngs]).reshape(p.shape)
        p = (1 - cfg.exploration_fraction) * p + cfg.exploration_fraction * noise
    return p


def sample_candidates(logp: np.ndarray, u: np.ndarray, bins: int, mode_first: bool = False
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Sampled MuZero's candidate actions of n nodes from their factorized policies.

    logp [n, act_dim * bins]: per-actuator log-probabilities (the model's output for a sampled
    grid); u [n, K, act_dim]: uniforms, one per draw and actuator. Draw k of node i takes bin
    b = #{c : cdf_i,j(c) < u} of actuator j (inverse cdf, float64), and the joint index
    sum_j b_j bins^(act_dim - 1 - j) (first actuator slowest, as the grid's enumeration).
    Returns (cand [n, K] int64: the distinct draws ascending, then -1; prior [n, K] float64:
    each distinct draw's share of the K draws, beta-hat, -inf in the unused slots, so pUCT
    never picks them). `mode_first`: draw 0 is the policy's mode (each actuator's most likely
    bin, the lowest on ties) instead of a sample (its uniforms unused), so the action a greedy
    policy would take is always searched. Both search implementations call this function."""
    n, K, D = u.shape
    p = np.exp(np.asarray(logp, dtype=np.float64).reshape(n, D, bins))
    cdf = np.cumsum(p, -1)[:, :, :-1]  # [n, D, bins - 1]
    b = (cdf[:, None, :, :] < u[..., None]).sum(-1)  # [n, K, D]
    if mode_first:
        b[:, 0] = p.argmax(-1)
    radix = bins ** np.arange(D - 1, -1, -1, dtype=np.int64)
    srt = np.sort(b.astype(np.int64) @ radix, axis=1)  # [n, K]
    first = np.ones((n, K), dtype=bool)
    first[:, 1:] = srt[:, 1:] != srt[:, :-1]
    rank = np.cumsum(first, 1) - 1  # slot of each draw's distinct value
    rows = np.repeat(np.arange(n), K)
    cand = np.full((n, K), -1, dtype=np.int64)
    cand[rows, rank.ravel()] = srt.ravel()
    counts = np.zeros((n, K))
    np.add.at(counts, (rows, rank.ravel()), 1.0)
    return cand, np.where(counts > 0, counts / K, -np.inf)


def top_joint(logp: np.ndarray, c: int, bins: int) -> tuple[np.ndarray, np.ndarray]:
    """The c joint actions of highest probability under factorized policies, found without
    enumerating them: a beam over the actuators keeping the c best prefixes (exact: a prefix
    outside the c best cannot be completed into one of the c best joints, since the c better
    prefixes completed the same way beat it). logp [n, act_dim * bins] per-actuator
    log-probabilities. Returns (cand [n, c] int64 ascending, prior [n, c] float64: the joint
    probabilities, as the enumerated search's top-prior candidates carry them). Ties go to the
    lower joint index at every step. Needs c <= bins**act_dim."""
    n = logp.shape[0]
    lp = np.asarray(logp, dtype=np.float64).reshape(n, -1, bins)
    D = lp.shape[1]
    score, idx = lp[:, 0], np.broadcast_to(np.arange(bins, dtype=np.int64), (n, bins))
    for j in range(1, D + 1):
        if score.shape[1] > c:  # keep the c best prefixes (score down, index up)
            order = np.lexsort((idx, -score), axis=-1)[:, :c]
            score, idx = np.take_along_axis(score, order, 1), np.take_along_axis(idx, order, 1)
        if j == D:
            break
        score = (score[:, :, None] + lp[:, j, None, :]).reshape(n, -1)
        idx = (idx[:, :, None] * bins + np.arange(bins)).reshape(n, -1)
    order = np.argsort(idx, axis=1)
    return np.take_along_axis(idx, order, 1), np.exp(np.take_along_axis(score, order, 1))


def node_candidates(logp: np.ndarray, rngs: list[np.random.Generator], cfg: SearchConfig,
                    grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The candidate slots of n nodes of a sampled grid ([n, K] actions, -1 unused, and their
    priors): `search.sampled_rule` "sample" draws K from each node's policy with its tree's
    generator rngs[i] (`sample_candidates`), "top" takes the K most probable (`top_joint`,
    no draws)."""
    act_dim, bins = grid
    K = min(cfg.sampled_actions, bins**act_dim)
    if cfg.sampled_rule == "top":
        return top_joint(logp, K, bins)
    u = np.stack([r.random((K, act_dim)) for r in rngs])
    return sample_candidates(logp, u, bins, cfg.sampled_mode_first)


def sample_distinct(logp: np.ndarray, rng: np.random.Generator, m: int, act_dim: int, bins: int,
                    mode_first: bool = False, widen: int = 0, widen_temperature: float = 1.0
                    ) -> np.ndarray:
    """The m distinct root actions of a Gumbel root over a sampled grid, int64 [m] ascending:
    m draws from the factorized policy logp [act_dim * bins] (`sample_candidates`), the last
    `widen` of them from the policy tempered by widen_temperature (each actuator's
    softmax(logp / tau): `search.widened_actions`), and where they repeat, uniformly random
    joint actions not drawn yet until there are m (EfficientZero V2 widens part of its root
    samples for exploration the same way). Needs m <= bins**act_dim."""
    u = rng.random((1, m, act_dim))
    got: list[int] = []
    if m > widen:
        cand, _ = sample_candidates(logp[None], u[:, : m - widen], bins, mode_first)
        got = [int(a) for a in cand[0] if a >= 0]
    if widen > 0:
        lt = np.asarray(logp, dtype=np.float64).reshape(act_dim, bins) / widen_temperature
        lt = lt - lt.max(-1, keepdims=True)
        lt = lt - np.log(np.exp(lt).sum(-1, keepdims=True))
        wc, _ = sample_candidates(lt.reshape(1, -1), u[:, m - widen:], bins)
        got = sorted(set(got) | {int(a) for a in wc[0] if a >= 0})
    seen, A = set(got), bins**act_dim
    while len(got) < m:
        a = int(rng.integers(A))
        if a not in seen:
            seen.add(a)
            got.append(a)
    return np.array(sorted(got), dtype=np.int64)


def noise_sampled_root(prior: np.ndarray, cand: np.ndarray, rng: np.random.Generator,
                       cfg: SearchConfig) -> np.ndarray:
    """One sampled root's slot priors [K] mixed with Dirichlet noise over its distinct
    candidates (cand >= 0), in place and returned; the noise carries the candidates' total
    prior (1 for sampled ones, their joint probability for the top ones)."""
    ok = cand >= 0
    noise = rng.dirichlet(np.full(int(ok.sum()), cfg.dirichlet_alpha)) * prior[ok].sum()
    prior[ok] = (1 - cfg.exploration_fraction) * prior[ok] + cfg.exploration_fraction * noise
    return prior


def considered_visits(m: int, n: int) -> tuple[int, ...]:
    """Sequential Halving's schedule at a Gumbel root (mctx `get_sequence_of_considered_visits`):
    entry k is the visit count that simulation k's root child must have among the m considered
    actions. Phases of max(1, floor(n / (ceil(log2 m) * m'))) rounds give each of the m' actions
    still considered one visit per round, then m' halves (never below 2)."""
    if m <= 1:
        return tuple(range(n))
    log2max = math.ceil(math.log2(m))
    seq: list[int] = []
    visits = [0] * m
    num = m
    while len(seq) < n:
        for _ in range(max(1, int(n / (log2max * num)))):
            seq.extend(visits[:num])
            for i in range(num):
                visits[i] += 1
        num = max(2, num // 2)
    return tuple(seq[:n])


def draw_gumbel(rng: np.random.Generator, num_actions: int, add_noise: bool,
                cfg: SearchConfig | None = None) -> np.ndarray:
    """The Gumbel(0) draw g [A] float64 of one Gumbel root; zeros when not exploring (evaluation)
    or with `search.gumbel_noise` off. Drawn before any simulation, where a pUCT root draws its
    Dirichlet noise."""
    if add_noise and (cfg is None or cfg.gumbel_noise):
        return rng.gumbel(size=num_actions)
    return np.zeros(num_actions)


def best_target(improved: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """`search.gumbel_target = best`: the policy target [T, A] that puts all of its mass on the
    slot each root plays (slot [T]), in place of the improved policy [T, A]."""
    out = np.zeros_like(improved)
    out[np.arange(out.shape[0]), slot] = 1.0
    return out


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

    # dense over the A actions; None for a sampled grid (A too large: see root_actions)
    visits: np.ndarray | None  # float64 [T, A] visit counts of the root's children
    root_value: np.ndarray  # float64 [T] mean backed-up value at the root
    q: np.ndarray | None  # float64 [T, A] mean Q of the root's children (NaN where unvisited)
    root_prior: np.ndarray | None  # float64 [T, A] the (noised) prior the search used
    # full trees: node 0 is the root; parent -1 for the root
    node_parent: np.ndarray  # int32 [T, N]
    node_action: np.ndarray  # int64 [T, N] action from parent (-1 root): a joint index
    node_visits: np.ndarray  # int64 [T, N]
    node_value_sum: np.ndarray  # float64 [T, N] sum of values backed up from this node on
    node_reward_sum: np.ndarray  # float64 [T, N] sum of sampled incoming rewards
    node_prior: np.ndarray  # float64 [T, N] prior of the node's incoming edge
    num_nodes: np.ndarray  # int32 [T]
    # the root's candidate slots, sparse: what a pUCT root could pick, a Gumbel root's considered
    # actions; the same numbers as `visits` / `q` at those actions (-1 / 0 / NaN in unused slots)
    root_actions: np.ndarray | None = None  # int64 [T, C] action index of each slot
    root_visits: np.ndarray | None = None  # float64 [T, C]
    root_q: np.ndarray | None = None  # float64 [T, C] (NaN where unvisited)
    # gumbel root only (None with pUCT):
    improved_policy: np.ndarray | None = None  # float64 [T, A] softmax(logits + sigma(compl. Q))
    action: np.ndarray | None = None  # int64 [T] the action to play
    considered: np.ndarray | None = None  # int64 [T, m] considered root actions, ascending

    def policy(self) -> np.ndarray:
        """The policy target pi_t (paper l_p) [T, A]: the visit distribution with a pUCT root, the
        improved policy pi' with a Gumbel root."""
        if self.improved_policy is not None:
            return self.improved_policy
        return self.visits / np.maximum(self.visits.sum(-1, keepdims=True), 1)

    def marginal_policy(self, act_dim: int, bins: int) -> np.ndarray:
        """The policy target of a factorized head [T, act_dim * bins] (shared.envs.
        marginal_targets): the per-actuator marginals of `policy()`, the root's visit
        distribution or a Gumbel root's improved policy (on a sampled grid: over its sampled
        actions), each actuator's `bins` columns summing to 1 / act_dim (so a row sums to 1 like
        any policy row; the loss renormalises per actuator)."""
        if self.visits is not None:  # an enumerated grid: dense over its A = bins^act_dim
            return dense_grid_marginals(self.policy(), act_dim, bins)
        w = self.root_visits if self.improved_policy is None else self.improved_policy
        return grid_marginals(self.root_actions, w, act_dim, bins)


def dense_grid_marginals(p: np.ndarray, act_dim: int, bins: int) -> np.ndarray:
    """Per-actuator marginals [T, act_dim * bins] of distributions p [T, bins**act_dim] over an
    enumerated grid (index order: the first actuator slowest, shared.envs), scaled to sum to 1
    per row as `grid_marginals` does."""
    T = p.shape[0]
    g = np.asarray(p, dtype=np.float64).reshape(T, *([bins] * act_dim))
    g = g / np.maximum(g.reshape(T, -1).sum(-1), 1e-12).reshape(T, *([1] * act_dim)) / act_dim
    axes = tuple(range(1, act_dim + 1))
    return np.concatenate([g.sum(tuple(a for a in axes if a != 1 + i)) for i in range(act_dim)],
                          -1)


def grid_marginals(actions: np.ndarray, visits: np.ndarray, act_dim: int, bins: int
                   ) -> np.ndarray:
    """Per-actuator marginals [T, act_dim * bins] of the visit distributions visits [T, C] over
    the grid actions [T, C] (-1: unused slot, no visits), scaled to sum to 1 per row."""
    T = actions.shape[0]
    radix = bins ** np.arange(act_dim - 1, -1, -1, dtype=np.int64)
    b = (np.maximum(actions, 0)[..., None] // radix) % bins  # [T, C, act_dim]
    w = np.where(actions >= 0, visits, 0.0)
    w = w / np.maximum(w.sum(1, keepdims=True), 1e-12) / act_dim
    out = np.zeros((T, act_dim, bins))
    ti = np.broadcast_to(np.arange(T)[:, None, None], b.shape)
    ji = np.broadcast_to(np.arange(act_dim)[None, None, :], b.shape)
    np.add.at(out, (ti, ji, b), np.broadcast_to(w[..., None], b.shape))
    return out.reshape(T, act_dim * bins)


def top_candidates(p: np.ndarray | torch.Tensor, c: int) -> np.ndarray:
    """Per row of p [T, A]: the c actions of highest prior, ties broken towards the lower action
    index, returned sorted by action index [T, c].

    pUCT scores every unvisited child of a node alike except for its prior, so the best unvisited
    child is always the highest-prior one; a search of S simulations visits at most S children
    of a node, so the S + 1 highest priors always contain the child a full argmax over all A
    would pick (with the same lowest-index tie rule). Selection then costs O(S), not O(A).
    p may be the float32 softmax itself: float64 priors are its exact widening, so the order
    and the ties are the same and the widening can wait until the c winners are known.
    """
    T, A = p.shape
    if c >= A:
        return np.broadcast_to(np.arange(A, dtype=np.int64), (T, A)).copy()
    pt = torch.from_numpy(p) if isinstance(p, np.ndarray) else p
    vals, idx = torch.topk(pt, c, dim=1, sorted=True)
    pn, thr = pt.numpy(), vals[:, -1:].numpy()
    # fast path: exactly c values per row reach the c-th largest (each row has at least c), so
    # no value equal to it lies outside the chosen set and there is no tie to break
    if np.count_nonzero(pn >= thr) == T * c:
        return np.sort(idx.numpy(), axis=1)
    above = pn > thr
    need = c - above.sum(1, keepdims=True)
    tie = pn == thr
    take = above | (tie & (np.cumsum(tie, axis=1) <= need))
    return np.nonzero(take)[1].reshape(T, c)


def _row_take(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """p[i, idx[i]] per row as float64 (np.take_along_axis, at a third of its cost here)."""
    return p.ravel().take(idx + (np.arange(p.shape[0]) * p.shape[1])[:, None]).astype(np.float64)


@dataclass
class _Trees:
    """The node and slot arrays of T trees of at most N nodes (see BatchedMCTS).

    Node n of tree t has the flat id t (N + 1) + n in the per-node arrays, so the search reads
    and writes them with one `take` / `put` per step instead of two-axis fancy indexing (the
    arrays hold a few hundred numbers, where numpy's per-call cost is all there is). Node N of
    each tree is a dummy that stands for "no child": an empty slot points at it, and its visits
    stay 0, so selection reads the children of a slot without masking empty ones.
    """

    cand: np.ndarray  # int64 [T (N + 1), C] action of each candidate slot
    cand_prior: np.ndarray  # float64 [T (N + 1), C]
    cand_child: np.ndarray  # int64 [T (N + 1), C] flat id of the slot's child, the dummy if none
    visits: np.ndarray  # int64 [T (N + 1)]
    value_sum: np.ndarray  # float64 [T (N + 1)]
    reward_sum: np.ndarray  # float64 [T (N + 1)]
    q: np.ndarray  # float64 [T (N + 1)] mean Q of a visited node (selection reads it per slot)
    v: np.ndarray  # float64 [T (N + 1)] mean backed-up value, the network's until first visited
    parent: np.ndarray  # int32 [T, N] (node numbers within the tree from here on)
    action_in: np.ndarray  # int64 [T, N] incoming action (a sampled grid's passes 2^31)
    edge_prior: np.ndarray  # float64 [T, N]
    num_nodes: np.ndarray  # int32 [T]
    qmin: np.ndarray  # float64 [T]
    qmax: np.ndarray  # float64 [T]


class BatchedMCTS:
    """Open-loop MCTS over T trees at once.

    Tree storage is per node and per candidate slot (see `top_candidates`): the slot's action, its
    prior and its child node. Node statistics: visits, the sum of values backed up from the node
    on, the sum of sampled incoming rewards, and the network value at expansion. Every step
    (selection, evaluation, expansion, backup) works on all trees with numpy array operations,
    one depth level at a time; only the per-tree random draws loop over the trees.

    Gumbel root (`cfg.root == "gumbel"`). The root's m = min(gumbel_considered, A) considered
    actions (top-m of g + logits, g ~ Gumbel(0) from the tree's generator in training, g = 0 in
    evaluation) get m slots of their own, in a region appended to the flat slot arrays after the
    T (N + 1) C node slots (the root's row there is unused), so non-root nodes keep their top-C
    candidates and every other step (descent, expansion, backup) reads slots as before. The
    root child of simulation k is, among the considered actions whose visit count equals
    `considered_visits(m, n)[k]` (Sequential Halving, mctx), the argmax of
    g + logits + sigma(q_hat), sigma(q) = (c_visit + max_b N(b)) c_scale q, with q_hat normalised
    by the tree's min-max as pUCT does (unvisited actions are only ever compared with each other
    there, so their shared q, the root value, does not matter). Below the root it is pUCT, on the
    existing code path: mctx's deterministic interior rule would need the improved policy of
    every node (a softmax over its candidates per level per simulation) for no gain that the
    tests or the paper ask for. The root prior has no Dirichlet noise (g is the exploration). At
    the end: completed Q (q(a) where visited, mctx's v_mix elsewhere), the improved policy
    pi' = softmax(logits + sigma(q_hat(completed Q))) over all A actions (q_hat's min-max also
    takes in v_mix, so all of them lie in [0, 1]), which `policy()` returns, and the action to
    play, the argmax of g + logits + sigma(q_hat) among the most visited considered actions.
    """

    def __init__(self, cfg: SearchConfig, num_actions: int, discount: float,
                 grid: tuple[int, int] | None = None) -> None:
        """grid = (act_dim, bins): a sampled grid (see the module docstring); the model's
        policy output is then per-actuator log-probabilities [act_dim * bins]."""
        self.cfg = cfg
        self.A = num_actions
        self.discount = discount
        self.grid = grid
        self.C = min(cfg.sampled_actions, num_actions) if grid else \
            min(num_actions, cfg.simulations + 1)
        self.gumbel = cfg.root == "gumbel"
        # a Gumbel root over a sampled grid considers all of its m distinct sampled actions
        m_cap = min(num_actions, cfg.sampled_actions) if grid else num_actions
        self.m = min(cfg.gumbel_considered, m_cap) if self.gumbel else 0
        self.schedule = considered_visits(self.m, cfg.simulations) if self.gumbel else ()
        # pUCT's exploration factor depends only on the parent's visit count (<= simulations),
        # so it is a table lookup. A node's count includes the evaluation that expanded it, so
        # the root's first choice follows the prior instead of a tie at zero: count 0 -> 1.
        # The prior's factor pb / (child visits + 1) is a table over both counts.
        pvf = np.maximum(np.arange(cfg.simulations + 2), 1).astype(np.float64)
        c1, c2 = cfg.pb_c_init, cfg.pb_c_base
        pb = (np.log((pvf + c2 + 1) / c2) + c1) * np.sqrt(pvf)
        self.pb_div = pb[:, None] / (np.arange(cfg.simulations + 2) + 1)[None, :]

    @torch.inference_mode()
    def run(self, model: SearchModel, root_state: torch.Tensor, root_logits: np.ndarray,
            root_value: np.ndarray, rngs: list[np.random.Generator], add_noise: bool
            ) -> SearchResult:
        """Search T trees from their root states; `rngs[t]` drives tree t's randomness."""
        cfg, C, gamma = self.cfg, self.C, self.discount
        T = root_state.shape[0]
        if cfg.root_lookahead > 0:  # the one-step lookahead's prior, before any other draw
            root_logits = lookahead_logits(model, root_state, np.asarray(root_logits), rngs,
                                           cfg, gamma)
        N = cfg.simulations + 1  # each simulation adds at most one node
        M = T * (N + 1)
        trees = np.arange(T)
        base = trees * (N + 1)  # flat id of each root
        dummy = base + N
        m = self.m  # a Gumbel root's slots follow the M C node slots in the flat arrays
        cand_f = np.zeros(M * C + T * m, dtype=np.int64)
        prior_f = np.zeros(M * C + T * m, dtype=np.float64)
        child_f = np.concatenate([np.repeat(dummy, (N + 1) * C), np.repeat(dummy, m)])
        tr = _Trees(
            cand=cand_f[: M * C].reshape(M, C),
            cand_prior=prior_f[: M * C].reshape(M, C),
            cand_child=child_f[: M * C].reshape(M, C),
            visits=np.zeros(M, dtype=np.int64),
            value_sum=np.zeros(M, dtype=np.float64),
            reward_sum=np.zeros(M, dtype=np.float64),
            q=np.zeros(M, dtype=np.float64),
            v=np.zeros(M, dtype=np.float64),
            parent=np.full((T, N), -1, dtype=np.int32),
            action_in=np.full((T, N), -1, dtype=np.int64),
            edge_prior=np.zeros((T, N), dtype=np.float64),
            num_nodes=np.ones(T, dtype=np.int32),
            qmin=np.full(T, np.inf), qmax=np.full(T, -np.inf))
        tr.v[base] = root_value
        if self.gumbel and self.grid:
            # the root's action set is m distinct sampled actions with a uniform prior (they
            # are the sample of the policy: beta-hat); Gumbel MuZero over them, in slot space
            act_dim, bins = self.grid
            rcand = cand_f[M * C:].reshape(T, m)
            rchild = child_f[M * C:].reshape(T, m)
            rcand[:] = np.stack([sample_distinct(root_logits[t], rngs[t], m, act_dim, bins,
                                                 cfg.sampled_mode_first, cfg.widened_actions,
                                                 cfg.widen_temperature) for t in range(T)])
            logits64 = np.zeros((T, m))
            full_root_prior = np.full((T, m), 1.0 / m)
            gl = np.stack([draw_gumbel(r, m, add_noise, cfg) for r in rngs]) + logits64
            prior_f[M * C:] = 1.0 / m
            root_slot0 = M * C + trees * m
        elif self.gumbel:
            full_root_prior = softmax(root_logits)  # no Dirichlet noise: g is the exploration
            logits64 = np.asarray(root_logits, dtype=np.float64)
            gl_full = np.stack([draw_gumbel(r, self.A, add_noise, cfg) for r in rngs]) + logits64
            rcand = cand_f[M * C:].reshape(T, m)
            rchild = child_f[M * C:].reshape(T, m)
            rcand[:] = top_candidates(gl_full, m)
            prior_f[M * C:] = _row_take(full_root_prior, rcand).ravel()
            gl = _row_take(gl_full, rcand)  # g + logits of the considered actions [T, m]
            root_slot0 = M * C + trees * m
        elif self.grid:
            full_root_prior = None
            tr.cand[base], tr.cand_prior[base] = node_candidates(root_logits, rngs, cfg, self.grid)
            if add_noise and cfg.exploration_fraction > 0:
                for t in range(T):
                    noise_sampled_root(tr.cand_prior[base[t]], tr.cand[base[t]], rngs[t], cfg)
        else:
            full_root_prior = _mix_noise(softmax(root_logits), rngs, cfg, add_noise)
            tr.cand[base] = top_candidates(full_root_prior, C)
            tr.cand_prior[base] = _row_take(full_root_prior, tr.cand[base])

        # Per simulation, level-major ([depth, tree]) so that a level's rows are one slice.
        cap = max(cfg.max_depth, 1)  # a path takes at least one action
        P = min(cap, cfg.simulations)  # the longest path: actions from the root
        path_nodes = np.zeros((P + 1, T), dtype=np.int64)  # flat node id at each depth
        path_nodes[0] = base
        path_acts = np.zeros((P, T), dtype=np.int64)
        depth = np.zeros(T, dtype=np.int64)  # actions on this simulation's path
        leaf_parent = np.zeros(T, dtype=np.int64)  # flat id of a new leaf's parent, -1 none
        leaf_slot = np.zeros(T, dtype=np.int64)  # and its flat slot index
        noise = np.zeros((P, T, model.noise_dim), dtype=np.float32)
        sample_latents = cfg.latent == "sample"  # `mean`: no noise, the mixture's mean
        rewards = np.zeros((P, T))
        levels = np.arange(P)[:, None]
        if not sample_latents:
            # The mean latent is deterministic: running the dynamics from the root along a
            # node's action sequence gives the same state and rewards at every visit, so each
            # node keeps its state and incoming reward and a simulation makes one dynamics
            # call (its new leaf's) instead of one per depth level of its path.
            node_state = root_state.new_zeros((M, root_state.shape[1]))
            node_state[torch.from_numpy(base)] = root_state
            node_r = np.zeros(M)

        for sim in range(cfg.simulations):
            # 1. selection: descend all trees together, one vectorised pUCT step per level,
            #    until each reaches an edge without a child (or the depth cap)
            leaf_parent.fill(-1)
            ids, nd, dm, level = trees, base, dummy, 0
            while ids.size:
                if level == 0 and self.gumbel:  # every tree is at its root
                    slot = root_slot0 + self._root_select(tr, rchild, gl, base, dummy,
                                                          self.schedule[sim])
                else:
                    slot = nd * C + self._select(tr, ids, nd, dm)
                ch = child_f.take(slot)
                path_acts[level, ids] = cand_f.take(slot)
                depth[ids] = level + 1
                level += 1
                path_nodes[level, ids] = ch  # a new leaf's id is filled in at expansion
                new = ch == dm
                if new.any():
                    leaf_parent[ids[new]] = nd[new]
                    leaf_slot[ids[new]] = slot[new]
                if level >= cap:  # rollout length cap
                    break
                keep = ~new
                ids, nd, dm = ids[keep], ch[keep], dm[keep]

            # 2. open-loop evaluation: with sampled latents, the dynamics from the root along
            #    each path with fresh draws (_open_loop); with the mean latent, the states the
            #    nodes keep and one dynamics step for the new leaves. Then one prediction call
            #    over all leaves.
            D = level
            new_t = np.nonzero(leaf_parent >= 0)[0]
            if sample_latents:
                leaf_state = self._open_loop(model, root_state, depth, D, path_acts, noise,
                                             rewards, rngs)
            else:
                # cached: the path's rewards, and the end node's state, or one dynamics step
                # from its parent's state where the path ends at a new leaf
                rewards[:D] = node_r.take(path_nodes[1: D + 1])  # levels past a path: unused
                leaf_state = node_state[torch.from_numpy(path_nodes[depth, trees])]
                if new_t.size:
                    last = depth[new_t] - 1
                    new_state, new_r = model.dynamics_inference(
                        node_state[torch.from_numpy(path_nodes[last, new_t])],
                        torch.from_numpy(path_acts[last, new_t]), None)
                    new_r = new_r.numpy()
                    rewards[last, new_t] = new_r
                    leaf_state[torch.from_numpy(new_t)] = new_state
            leaf_logits, leaf_value = model.prediction_inference(leaf_state)
            leaf_value = leaf_value.numpy().astype(np.float64)

            # 3. expansion: every tree that stopped at an empty slot gets a node there
            if new_t.size:
                logits = leaf_logits if new_t.size == T else leaf_logits[torch.from_numpy(new_t)]
                if self.grid:
                    lc, lprior = node_candidates(logits.numpy(), [rngs[t] for t in new_t],
                                                 cfg, self.grid)
                else:
                    lp = torch.softmax(logits.float().contiguous(), -1)  # = softmax(), float32
                    lc = top_candidates(lp, C)
                    lprior = _row_take(lp.numpy(), lc)
                slot = leaf_slot[new_t]
                local = tr.num_nodes[new_t]
                tr.num_nodes[new_t] += 1
                leaf = base[new_t] + local
                child_f[slot] = leaf
                tr.parent[new_t, local] = leaf_parent[new_t] - base[new_t]
                tr.action_in[new_t, local] = cand_f.take(slot)
                tr.edge_prior[new_t, local] = prior_f.take(slot)
                tr.cand[leaf] = lc
                tr.cand_prior[leaf] = lprior
                tr.v[leaf] = leaf_value[new_t]
                path_nodes[depth[new_t], new_t] = leaf
                if not sample_latents:
                    node_state[torch.from_numpy(leaf)] = new_state
                    node_r[leaf] = new_r

            # 4. backup, leaf to root, one depth level at a time across the trees. Sorted
            #    deepest path first, the trees with a path at least i long are a prefix.
            order = np.argsort(-depth, kind="stable")
            longer = (depth > levels[:D]).sum(1).tolist()  # paths longer than each level
            nodes, rew, g = path_nodes[: D + 1, order], rewards[:D, order], leaf_value[order]
            for i in range(D, 0, -1):
                n = longer[i - 1]
                nd, r, gi, sel = nodes[i, :n], rew[i - 1, :n], g[:n], order[:n]
                vs = tr.value_sum.take(nd) + gi
                rs = tr.reward_sum.take(nd) + r
                vn = tr.visits.take(nd) + 1
                tr.value_sum.put(nd, vs)
                tr.reward_sum.put(nd, rs)
                tr.visits.put(nd, vn)
                tr.v.put(nd, vs / vn)
                g[:n] = r + gamma * gi
                qv = (rs + gamma * vs) / vn
                tr.q.put(nd, qv)
                tr.qmin.put(sel, np.minimum(tr.qmin.take(sel), qv))
                tr.qmax.put(sel, np.maximum(tr.qmax.take(sel), qv))
            roots = nodes[0]
            vs, vn = tr.value_sum.take(roots) + g, tr.visits.take(roots) + 1
            tr.value_sum.put(roots, vs)
            tr.visits.put(roots, vn)
            tr.v.put(roots, vs / vn)

        if self.gumbel and self.grid:  # the Gumbel arithmetic in slot space, then the actions
            local = np.broadcast_to(np.arange(m), (T, m))
            improved, slot = self._gumbel_final(tr, local, rchild, gl, logits64,
                                                full_root_prior, root_value, base, A=m)
            return self._result(tr, None, rcand, rchild,
                                (improved, rcand[np.arange(T), slot]))
        if self.gumbel:
            return self._result(tr, full_root_prior, rcand, rchild,
                                self._gumbel_final(tr, rcand, rchild, gl, logits64,
                                                   full_root_prior, root_value, base))
        return self._result(tr, full_root_prior, tr.cand[:: N + 1], tr.cand_child[:: N + 1])

    @staticmethod
    def _open_loop(model: SearchModel, root_state: torch.Tensor, depth: np.ndarray, D: int,
                   path_acts: np.ndarray, noise: np.ndarray, rewards: np.ndarray,
                   rngs: list[np.random.Generator]) -> torch.Tensor:
        """The paper's open-loop evaluation with sampled latents: fresh draws for every tree's
        path, then the dynamics from the root along it, one network call per depth level
        across the trees still descending (in tree order, so every batch is the one the plain
        per-level loop would make). Fills rewards[level, tree]; returns the leaf states [T, S]
        in tree order."""
        T = root_state.shape[0]
        for t in range(T):
            draw_noise(rngs[t], int(depth[t]), model.noise_dim, out=noise[: depth[t], t])
        state, live = root_state, np.arange(T)
        ends: list[np.ndarray] = []  # trees whose path ends at a level, and their states
        leaves: list[torch.Tensor] = []
        for lv in range(D):
            state, r = model.dynamics_inference(
                state, torch.from_numpy(path_acts[lv, live]), torch.from_numpy(noise[lv, live]))
            rewards[lv, live] = r.numpy()
            going = depth[live] > lv + 1
            if not going.all():
                ends.append(live[~going])
                if going.any():
                    leaves.append(state[torch.from_numpy(np.nonzero(~going)[0])])
                    state = state[torch.from_numpy(np.nonzero(going)[0])]
                    live = live[going]
                else:
                    leaves.append(state)
        if len(leaves) == 1:  # every path ended at the same depth: already in tree order
            return leaves[0]
        return torch.cat(leaves)[torch.from_numpy(np.argsort(np.concatenate(ends)))]

    def _root_select(self, tr: _Trees, rchild: np.ndarray, gl: np.ndarray, base: np.ndarray,
                     dummy: np.ndarray, target: int) -> np.ndarray:
        """Gumbel root step of every tree: the considered slot [T] with `target` visits (the
        Sequential Halving schedule) of highest g + logits + sigma(q_hat); the first such slot,
        i.e. the lowest action, on ties."""
        cv = tr.visits.take(rchild)  # [T, m]
        parent_v = tr.v.take(base)
        tr.q.put(dummy, parent_v)  # unvisited children: the root's value, as pUCT scores them
        q = tr.q.take(rchild)
        if self.cfg.gumbel_q_range == "root":  # the considered actions' own range
            lo, hi = q.min(1), q.max(1)
        else:
            lo = np.minimum(tr.qmin, parent_v)
            hi = np.maximum(tr.qmax, parent_v)
        span = hi - lo
        qn = (q - lo[:, None]) / (span + (span == 0))[:, None]
        sig = (self.cfg.gumbel_c_visit + cv.max(1)) * self.cfg.gumbel_c_scale
        score = gl + sig[:, None] * qn
        return np.where(cv == target, score, -np.inf).argmax(axis=1)

    def _gumbel_final(self, tr: _Trees, rcand: np.ndarray, rchild: np.ndarray, gl: np.ndarray,
                      logits64: np.ndarray, prior: np.ndarray, net_value: np.ndarray,
                      base: np.ndarray, A: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(improved policy [T, A], action [T]) of the Gumbel roots after the search. A: the
        size of the action space rcand indexes (a sampled root: its m slots)."""
        A = self.A if A is None else A
        T, m, cfg = rcand.shape[0], rcand.shape[1], self.cfg
        cv = tr.visits.take(rchild).astype(np.float64)  # [T, m]
        vis = cv > 0
        q = np.where(vis, tr.q.take(rchild), 0.0)
        # mctx _compute_mixed_value; sums accumulate in slot (= action) order, as the reference
        pc = np.maximum(_row_take(prior, rcand), np.finfo(np.float64).tiny)
        sum_p = np.zeros(T)
        for k in range(m):
            sum_p += np.where(vis[:, k], pc[:, k], 0.0)
        wq = np.zeros(T)
        for k in range(m):
            wq += np.where(vis[:, k], pc[:, k] * q[:, k] / np.where(sum_p > 0, sum_p, 1.0), 0.0)
        sum_n = cv.sum(1)
        v_mix = (np.asarray(net_value, dtype=np.float64) + sum_n * wq) / (sum_n + 1)
        completed = np.repeat(v_mix[:, None], A, axis=1)
        r, k = np.nonzero(vis)
        completed[r, rcand[r, k]] = q[r, k]
        if cfg.gumbel_q_range == "root":  # mctx: the range of the completed Q
            lo, hi = completed.min(1), completed.max(1)
        else:
            root_v = tr.v.take(base)
            lo = np.minimum(np.minimum(tr.qmin, root_v), v_mix)
            hi = np.maximum(np.maximum(tr.qmax, root_v), v_mix)
        span = hi - lo
        den = (span + (span == 0))[:, None]
        sig = ((cfg.gumbel_c_visit + cv.max(1)) * cfg.gumbel_c_scale)[:, None]
        improved = softmax(logits64 + sig * ((completed - lo[:, None]) / den))
        qc = (np.where(vis, q, v_mix[:, None]) - lo[:, None]) / den
        score = np.where(cv == cv.max(1, keepdims=True), gl + sig * qc, -np.inf)
        action = rcand[np.arange(T), score.argmax(axis=1)]
        if cfg.gumbel_target == "best":
            improved = best_target(improved, action)
        return improved, action

    def _select(self, tr: _Trees, ids: np.ndarray, nd: np.ndarray, dm: np.ndarray
                ) -> np.ndarray:
        """pUCT over the candidate slots of flat node nd[i] of tree ids[i] (MuZero Appendix B),
        with min-max normalised Q; dm[i] is the tree's dummy node. Returns the chosen slot per
        tree.

        An unvisited child is scored with its parent's value estimate rather than 0: with
        rewards that barely differ between actions (a balancing task), min-max normalisation
        stretches tiny Q differences to [0, 1], and scoring unvisited children as the worst
        would make the search commit to whichever child it tried first.
        """
        # take(axis=0): the rows of nd, at a third of fancy indexing's cost on these sizes
        ch = tr.cand_child.take(nd, 0)  # [n, C]; the tree's dummy node where a slot has no child
        parent_v = tr.v.take(nd)
        # Every child node was backed up through when it was made, so a slot is unvisited
        # exactly when it points at the dummy; giving the dummy the parent's value scores
        # unvisited children with it without a mask (one node per tree is selected from).
        tr.q.put(dm, parent_v)
        cv = tr.visits.take(ch)
        q = tr.q.take(ch)
        lo = np.minimum(tr.qmin.take(ids), parent_v)
        hi = np.maximum(tr.qmax.take(ids), parent_v)
        span = hi - lo
        # every q lies in [lo, hi] (qmin / qmax saw each node's q when it was last updated), so
        # with span 0, q - lo is 0 and dividing by 1 instead gives the normalised 0 unmasked
        qn = (q - lo[:, None]) / (span + (span == 0))[:, None]
        return (qn + tr.cand_prior.take(nd, 0) * self.pb_div[tr.visits.take(nd)[:, None], cv]
                ).argmax(axis=1)

    def _result(self, tr: _Trees, full_root_prior: np.ndarray, root_cand: np.ndarray,
                rc: np.ndarray, gumbel: tuple[np.ndarray, np.ndarray] | None = None
                ) -> SearchResult:
        """rc [T, c]: the flat child ids of the root's slots root_cand (the dummy if none)."""
        T, N, A, gamma = tr.parent.shape[0], tr.parent.shape[1], self.A, self.discount
        visits, value_sum, reward_sum = (a.reshape(T, N + 1) for a in
                                         (tr.visits, tr.value_sum, tr.reward_sum))
        cv = tr.visits[rc].astype(np.float64)
        cq = np.where(cv > 0, (tr.reward_sum[rc] + gamma * tr.value_sum[rc]) / np.maximum(cv, 1),
                      np.nan)
        if self.grid:  # no dense arrays over 4^17 actions: the root's slots say it all
            full_v = full_q = None
        else:
            full_v = np.zeros((T, A))
            full_q = np.full((T, A), np.nan)
            np.put_along_axis(full_v, root_cand, cv, 1)
            np.put_along_axis(full_q, root_cand, cq, 1)
        root_value = value_sum[:, 0] / np.maximum(visits[:, 0], 1)
        return SearchResult(visits=full_v, root_value=root_value, q=full_q,
                            root_actions=np.asarray(root_cand, dtype=np.int64).copy(),
                            root_visits=cv, root_q=cq,
                            root_prior=full_root_prior, node_parent=tr.parent,
                            node_action=tr.action_in,
                            node_visits=np.ascontiguousarray(visits[:, :N]),
                            node_value_sum=np.ascontiguousarray(value_sum[:, :N]),
                            node_reward_sum=np.ascontiguousarray(reward_sum[:, :N]),
                            node_prior=tr.edge_prior, num_nodes=tr.num_nodes,
                            improved_policy=None if gumbel is None else gumbel[0],
                            action=None if gumbel is None else gumbel[1],
                            considered=None if gumbel is None else root_cand.copy())


def mean_q(reward_sum: float, value_sum: float, visits: int, gamma: float) -> float:
    return (reward_sum + gamma * value_sum) / visits if visits else math.nan
