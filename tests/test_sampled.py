"""Sampled search over a grid that is never enumerated (env.action_mode=sampled, Sampled MuZero):
the candidate draws, the batched search against its one-tree twin, hand-made models whose best
action is known (one of them continuous), the marginal policy target and its loss, the env and
the wire with 3^17 and 5^17 Humanoid actions.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from actor.mcts import BatchedMCTS, grid_marginals, sample_candidates, sample_distinct, top_joint
from actor.mcts_reference import search_one
from shared.config import ConfigError, EnvConfig, SearchConfig, load_config
from shared.envs import EnvError, make_spec

GAMMA = 0.97


def _digits(action: torch.Tensor, act_dim: int, bins: int) -> torch.Tensor:
    radix = bins ** torch.arange(act_dim - 1, -1, -1)
    return torch.div(action.unsqueeze(-1), radix, rounding_mode="floor") % bins


class GridToy:
    """A random float64 network over a grid of act_dim x bins: stochastic, action-dependent
    dynamics read the action's bins, the policy is one log-softmax per actuator (what a sampled
    grid's model returns), values vary. Trees of uneven depth."""

    def __init__(self, act_dim: int, bins: int, S: int = 4, noise_dim: int = 3, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
        self.act_dim, self.bins, self.noise_dim = act_dim, bins, noise_dim
        self.W, self.U, self.N = r(S, S) * 0.8, r(act_dim, S), r(noise_dim, S) * 0.5
        self.wr, self.P, self.wv = r(S), r(S, act_dim * bins) * 2, r(S)

    def dynamics_inference(self, state, action, noise):
        a = _digits(action, self.act_dim, self.bins).to(torch.float64) / (self.bins - 1)
        nxt = torch.tanh(state @ self.W + a @ self.U + noise.to(torch.float64) @ self.N)
        return nxt, torch.sin(nxt @ self.wr)

    def prediction_inference(self, state):
        B = state.shape[0]
        logits = (state @ self.P).view(B, self.act_dim, self.bins)
        return torch.log_softmax(logits, -1).view(B, -1), torch.tanh(state @ self.wv)


class ContinuousTarget:
    """One-step task on a grid over [-1, 1]: action values v (bins per actuator) pay
    -|v - target|^2 at the root, nothing after; the best grid action is the bin nearest the
    continuous target on each actuator. The policy is what `logp` holds (set by the test)."""

    noise_dim = 1

    def __init__(self, target, bins: int) -> None:
        self.target = torch.as_tensor(target, dtype=torch.float64)
        self.act_dim, self.bins = len(target), bins
        self.logp = torch.full((self.act_dim * bins,), -float(np.log(bins)), dtype=torch.float64)

    def values(self, action: torch.Tensor) -> torch.Tensor:
        return _digits(action, self.act_dim, self.bins).to(torch.float64) * (
            2.0 / (self.bins - 1)) - 1.0

    def dynamics_inference(self, state, action, noise):
        at_root = state[:, 0] == 0
        pay = -((self.values(action) - self.target) ** 2).sum(-1)
        return state + 1, torch.where(at_root, pay, torch.zeros_like(pay))

    def prediction_inference(self, state):
        B = state.shape[0]
        return self.logp.expand(B, -1).clone(), torch.zeros(B, dtype=torch.float64)


def _scfg(simulations: int, k: int, **kw) -> SearchConfig:
    return SearchConfig(simulations=simulations, sampled_actions=k, **kw)


# ----------------------------------------------------------------------------------------------
# The candidate draws
# ----------------------------------------------------------------------------------------------


def test_sample_candidates_merges_duplicates_and_priors_are_draw_shares():
    bins, D, K = 3, 2, 12
    logp = np.log(np.array([[0.7, 0.2, 0.1, 0.1, 0.1, 0.8]]))
    u = np.random.default_rng(0).random((1, K, D))
    cand, prior = sample_candidates(logp, u, bins)
    # the draws by hand: inverse cdf per actuator, joint = b0 * 3 + b1
    cdf = np.cumsum(np.exp(logp).reshape(D, bins), -1)
    draws = [int(sum(int((cdf[j, :-1] < u[0, k, j]).sum()) * bins ** (D - 1 - j)
                     for j in range(D))) for k in range(K)]
    values, counts = np.unique(draws, return_counts=True)
    n = len(values)
    np.testing.assert_array_equal(cand[0, :n], values)
    assert (cand[0, n:] == -1).all() and np.isneginf(prior[0, n:]).all()
    np.testing.assert_allclose(prior[0, :n], counts / K)
    assert prior[0, :n].sum() == pytest.approx(1.0)


def test_mode_first_puts_the_greedy_action_among_the_candidates():
    bins, D, K = 4, 3, 5
    p = np.array([[0.1, 0.2, 0.3, 0.4], [0.7, 0.1, 0.1, 0.1], [0.25, 0.25, 0.4, 0.1]])
    u = np.random.default_rng(3).random((1, K, D))
    mode = 3 * 16 + 0 * 4 + 2
    cand, prior = sample_candidates(np.log(p).reshape(1, -1), u, bins, mode_first=True)
    assert mode in cand[0]
    assert prior[0, list(cand[0]).index(mode)] >= 1 / K
    # the other draws are the ones made without it: only draw 0 changed
    rest, _ = sample_candidates(np.log(p).reshape(1, -1), u[:, 1:], bins)
    assert set(rest[0][rest[0] >= 0]) | {mode} == set(cand[0][cand[0] >= 0])


def test_sample_candidates_follow_the_factorized_policy():
    bins, D, K = 4, 3, 40_000
    p = np.random.default_rng(1).dirichlet(np.ones(bins), size=D)  # [D, bins]
    u = np.random.default_rng(2).random((1, K, D))
    cand, prior = sample_candidates(np.log(p).reshape(1, -1), u, bins)
    ok = cand[0] >= 0
    # the joint frequency of every action is the product of its actuators' probabilities
    b = (cand[0, ok, None] // bins ** np.arange(D - 1, -1, -1)) % bins
    want = np.prod(p[np.arange(D), b], axis=1)
    np.testing.assert_allclose(prior[0, ok], want, atol=0.006)


@pytest.mark.parametrize("D,bins,c", [(3, 4, 10), (6, 4, 21), (2, 7, 49), (5, 3, 1)])
def test_top_joint_is_the_top_of_the_enumerated_joint(D, bins, c):
    rng = np.random.default_rng(D * bins + c)
    logp = np.log(rng.dirichlet(np.ones(bins), size=(2, D))).reshape(2, -1)
    cand, prior = top_joint(logp, c, bins)
    radix = bins ** np.arange(D - 1, -1, -1)
    every = np.arange(bins**D)
    b = (every[:, None] // radix) % bins
    for i in range(2):
        joint = np.exp(logp[i].reshape(D, bins)[np.arange(D), b].sum(1))
        want = np.sort(np.argsort(-joint, kind="stable")[:c])
        np.testing.assert_array_equal(cand[i], want)
        np.testing.assert_allclose(prior[i], joint[want], rtol=1e-12)


def test_top_rule_searches_as_the_enumerated_grid_does():
    """The top rule's candidates and priors are the enumerated search's (its top
    simulations + 1 by prior): on a factorized model the visits agree action for action."""
    D, bins, T, S = 3, 4, 3, 30
    model = GridToy(D, bins, seed=5)

    class Joint:  # the same model with the joint log-probability table the grid search reads
        noise_dim = model.noise_dim

        def dynamics_inference(self, state, action, noise):
            return model.dynamics_inference(state, action, noise)

        def prediction_inference(self, state):
            lp, v = model.prediction_inference(state)
            per = lp.view(state.shape[0], D, bins)
            b = _digits(torch.arange(bins**D), D, bins)
            return per[:, torch.arange(D), b].sum(-1), v

    g = torch.Generator().manual_seed(2)
    root = torch.randn(T, 4, generator=g, dtype=torch.float64)
    lp, value = (t.numpy() for t in model.prediction_inference(root))
    grid_res = BatchedMCTS(_scfg(S, S + 1, sampled_rule="top"), bins**D, GAMMA,
                           grid=(D, bins)).run(model, root, lp, value,
                                               [np.random.default_rng(s) for s in range(T)],
                                               add_noise=False)
    jl = Joint().prediction_inference(root)[0].numpy()
    enum_res = BatchedMCTS(_scfg(S, 16), bins**D, GAMMA).run(
        Joint(), root, jl, value, [np.random.default_rng(s) for s in range(T)], add_noise=False)
    for t in range(T):
        np.testing.assert_array_equal(grid_res.root_actions[t], enum_res.root_actions[t])
        np.testing.assert_array_equal(grid_res.root_visits[t], enum_res.root_visits[t])


def test_grid_marginals_are_the_visit_distributions_per_actuator():
    bins, D = 3, 2
    actions = np.array([[0, 4, 8, -1]])  # (0,0), (1,1), (2,2), unused
    visits = np.array([[1.0, 2.0, 5.0, 0.0]])
    m = grid_marginals(actions, visits, D, bins).reshape(D, bins)
    np.testing.assert_allclose(m * D, [[1 / 8, 2 / 8, 5 / 8]] * 2)


# ----------------------------------------------------------------------------------------------
# Batched == reference
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("max_depth,k,simulations,mode_first,rule",
                         [(50, 8, 40, False, "sample"), (3, 4, 25, False, "sample"),
                          (50, 16, 10, False, "sample"), (50, 8, 30, True, "sample"),
                          (50, 8, 30, False, "top"), (4, 21, 20, False, "top")])
def test_sampled_batched_equals_reference(add_noise, max_depth, k, simulations, mode_first,
                                          rule):
    D, bins, T = 3, 5, 3
    model = GridToy(D, bins, seed=k)
    cfg = _scfg(simulations, k, max_depth=max_depth, sampled_mode_first=mode_first,
                sampled_rule=rule)
    g = torch.Generator().manual_seed(7)
    root_state = torch.randn(T, 4, generator=g, dtype=torch.float64)
    root_logits, root_value = (t.numpy() for t in model.prediction_inference(root_state))
    seeds = [3, 4, 5]
    res = BatchedMCTS(cfg, bins**D, GAMMA, grid=(D, bins)).run(
        model, root_state, root_logits, root_value,
        [np.random.default_rng(s) for s in seeds], add_noise)
    assert res.visits is None and res.q is None  # nothing dense over the joint actions
    for t, s in enumerate(seeds):
        visits, value, root = search_one(model, root_state[t:t + 1], root_logits[t],
                                         float(root_value[t]), cfg, GAMMA,
                                         np.random.default_rng(s), add_noise, grid=(D, bins))
        n = len(root.cands)
        np.testing.assert_array_equal(res.root_actions[t, :n], root.cands)
        assert (res.root_actions[t, n:] == -1).all()
        np.testing.assert_array_equal(res.root_visits[t, :n], visits)
        np.testing.assert_allclose(res.root_value[t], value, rtol=0, atol=1e-12)
        for i, a in enumerate(root.cands):
            if a in root.children and root.children[a].visits:
                np.testing.assert_allclose(res.root_q[t, i], root.children[a].q(GAMMA),
                                           rtol=0, atol=1e-12)
        assert int(res.num_nodes[t]) == _count(root)
        assert res.root_visits[t].sum() == simulations


def _count(node) -> int:
    return 1 + sum(_count(c) for c in node.children.values())


@pytest.mark.parametrize("root", ["puct", "gumbel"])
def test_sampled_trees_keep_joint_indices_past_32_bits(root):
    """Humanoid's grid at env.bins=5 (5^17 joint actions): every node of the batched trees
    holds the int64 index of its incoming action (the pictures read them), the one the
    one-tree twin expanded, and the root's candidates are the twin's."""
    D, bins, T, sims = 17, 5, 2, 24
    model = GridToy(D, bins, seed=2)
    cfg = _scfg(sims, 8, max_depth=6, root=root, gumbel_considered=8)
    g = torch.Generator().manual_seed(3)
    root_state = torch.randn(T, 4, generator=g, dtype=torch.float64)
    root_logits, root_value = (t.numpy() for t in model.prediction_inference(root_state))
    res = BatchedMCTS(cfg, bins**D, GAMMA, grid=(D, bins)).run(
        model, root_state, root_logits, root_value, [np.random.default_rng(s) for s in (1, 2)],
        True)
    assert res.node_action.dtype == np.int64
    for t, s in enumerate((1, 2)):
        _, _, ref = search_one(model, root_state[t:t + 1], root_logits[t], float(root_value[t]),
                               cfg, GAMMA, np.random.default_rng(s), True, grid=(D, bins))
        nodes = [ref]
        for i in range(1, int(res.num_nodes[t])):
            a = int(res.node_action[t, i])
            parent = nodes[int(res.node_parent[t, i])]
            assert 0 <= a < bins**D and a in parent.children, (i, a)
            nodes.append(parent.children[a])
        assert len(nodes) == _count(ref)
        assert max(int(a) for a in res.node_action[t]) > 2**32


@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("max_depth,k,m,simulations", [(50, 8, 8, 20), (3, 16, 6, 32),
                                                       (50, 4, 16, 10)])
@pytest.mark.parametrize("ez", [False, True])
def test_sampled_gumbel_batched_equals_reference(add_noise, max_depth, k, m, simulations, ez):
    """ez: EfficientZero V2's continuous-control root (no Gumbel noise, half the candidates
    widened, the best action as the target, the mode among the candidates)."""
    D, bins, T = 3, 5, 3
    model = GridToy(D, bins, seed=k + m)
    extra = dict(gumbel_noise=False, gumbel_target="best", widened_actions=min(k, m) // 2,
                 widen_temperature=3.0, sampled_mode_first=True) if ez else {}
    cfg = _scfg(simulations, k, max_depth=max_depth, root="gumbel", gumbel_considered=m,
                **extra)
    g = torch.Generator().manual_seed(11)
    root_state = torch.randn(T, 4, generator=g, dtype=torch.float64)
    root_logits, root_value = (t.numpy() for t in model.prediction_inference(root_state))
    seeds = [7, 8, 9]
    res = BatchedMCTS(cfg, bins**D, GAMMA, grid=(D, bins)).run(
        model, root_state, root_logits, root_value,
        [np.random.default_rng(s) for s in seeds], add_noise)
    n = min(k, m)
    assert res.root_actions.shape == (T, n) and res.improved_policy.shape == (T, n)
    for t, s in enumerate(seeds):
        visits, value, root = search_one(model, root_state[t:t + 1], root_logits[t],
                                         float(root_value[t]), cfg, GAMMA,
                                         np.random.default_rng(s), add_noise, grid=(D, bins))
        np.testing.assert_array_equal(res.root_actions[t], root.cands)
        assert len(set(root.cands)) == n  # distinct, filled up where the draws repeat
        np.testing.assert_array_equal(res.root_visits[t], visits)
        np.testing.assert_allclose(res.root_value[t], value, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.improved_policy[t], root.improved_policy, atol=1e-12)
        assert int(res.action[t]) == root.action
        assert int(res.num_nodes[t]) == _count(root)
    pol = res.marginal_policy(D, bins)
    np.testing.assert_allclose(pol.sum(1), 1.0)
    if ez:  # the target is the played action, bin by bin
        radix = bins ** np.arange(D - 1, -1, -1)
        for t in range(T):
            a = int(res.action[t])
            want = np.zeros((D, bins))
            want[np.arange(D), (a // radix) % bins] = 1.0 / D
            np.testing.assert_array_equal(pol[t], want.ravel())


def test_widened_candidates_follow_the_tempered_policy():
    """A policy with 0.997 on one bin per actuator: a widened draw at tau = 3 takes each bin
    with softmax(log p / 3) (0.73 on the mode, 0.067 on each other bin), and a root of 16 with
    12 widened holds 16 distinct actions, the mode among them."""
    D, bins = 3, 5
    p = np.full((D, bins), 0.00075)
    p[:, 2] = 0.997
    logp = np.log(p).ravel()
    pt = p ** (1 / 3)
    pt /= pt.sum(1, keepdims=True)
    radix = bins ** np.arange(D - 1, -1, -1)
    share = np.zeros((D, bins))
    n = 20000
    for s in range(n):  # m = 1, all of it widened: one tempered draw, no mode, no filler
        a = int(sample_distinct(logp, np.random.default_rng(s), 1, D, bins, True, 1, 3.0)[0])
        share[np.arange(D), (a // radix) % bins] += 1.0 / n
    np.testing.assert_allclose(share, pt, atol=0.01)
    mode = int(2 * radix.sum())
    for s in range(50):
        c = sample_distinct(logp, np.random.default_rng(s), 16, D, bins, True, 12, 3.0)
        assert len(set(c.tolist())) == 16 and (np.diff(c) > 0).all() and mode in c


def test_gumbel_noise_off_plays_the_searched_best_action():
    """A Gumbel root over all 16 actions of a 4 x 4 grid (uniform policy, deterministic
    one-step payoffs, 32 simulations): with g = 0 in training it plays the best-paying action
    on every seed; with g on, Sequential Halving's first round is ordered by g, and the action
    played varies between seeds."""
    D, bins = 2, 4
    model = ContinuousTarget([0.3, -0.3], bins)  # best bins: 1/3 and -1/3
    root = torch.zeros(1, 1, dtype=torch.float64)
    logits = model.prediction_inference(root)[0].numpy()
    best = 2 * bins + 1
    plays = {True: [], False: []}
    for noise in plays:
        cfg = _scfg(32, 16, root="gumbel", gumbel_considered=16, gumbel_noise=noise)
        for s in range(12):
            res = BatchedMCTS(cfg, bins**D, GAMMA, grid=(D, bins)).run(
                model, root, logits, np.zeros(1), [np.random.default_rng(s)], True)
            assert sorted(res.root_actions[0].tolist()) == list(range(16))  # all 16 actions
            plays[noise].append(int(res.action[0]))
    assert plays[False] == [best] * 12
    assert len(set(plays[True])) > 1


def test_sampled_gumbel_and_marginal_targets_find_a_continuous_optimum():
    """As the pUCT version below, with a Gumbel root over 8 sampled actions and 16 simulations:
    its improved policy moves the factorized policy to the grid bins nearest the optimum."""
    bins = 11
    model = ContinuousTarget([0.33, -0.71, 0.05], bins)
    T, D = 4, 3
    mcts = BatchedMCTS(_scfg(16, 8, root="gumbel", gumbel_considered=8), bins**D, GAMMA,
                       grid=(D, bins))
    rngs = [np.random.default_rng(s) for s in range(T)]
    root = torch.zeros(T, 1, dtype=torch.float64)
    for _ in range(30):
        logits = model.prediction_inference(root)[0].numpy()
        res = mcts.run(model, root, logits, np.zeros(T), rngs, add_noise=True)
        target = res.marginal_policy(D, bins).mean(0).reshape(D, bins) * D
        p = 0.5 * np.exp(model.logp.numpy().reshape(D, bins)) + 0.5 * target
        model.logp = torch.as_tensor(np.log(np.maximum(p, 1e-9)).ravel())
    best = np.exp(model.logp.numpy().reshape(D, bins)).argmax(1)
    np.testing.assert_allclose(np.linspace(-1, 1, bins)[best], [0.4, -0.8, 0.0], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Known best actions
# ----------------------------------------------------------------------------------------------


def test_sampled_search_picks_the_best_of_its_candidates():
    """With a uniform policy over 11^2 actions and K = 24 draws the root sees a subset; the
    most visited is the best action of that subset (one step, deterministic payoffs)."""
    bins = 11
    model = ContinuousTarget([0.33, -0.71], bins)
    T = 4
    root = torch.zeros(T, 1, dtype=torch.float64)
    logits = model.prediction_inference(root)[0].numpy()
    res = BatchedMCTS(_scfg(200, 24), bins**2, GAMMA, grid=(2, bins)).run(
        model, root, logits, np.zeros(T), [np.random.default_rng(s) for s in range(T)], False)
    for t in range(T):
        ok = res.root_actions[t] >= 0
        acts = torch.as_tensor(res.root_actions[t, ok])
        pay = model.dynamics_inference(torch.zeros(len(acts), 1), acts, None)[1].numpy()
        best = int(res.root_actions[t, ok][np.argmax(pay)])
        assert int(res.root_actions[t, np.argmax(res.root_visits[t])]) == best


def test_sampled_search_and_marginal_targets_find_a_continuous_optimum():
    """Policy iteration as training does it: search with the current factorized policy, move
    the policy towards the search's marginal target, repeat. The policy's per-actuator argmax
    ends on the grid bins nearest the continuous optimum (0.33, -0.71, 0.05) -> (0.4, -0.8, 0)."""
    bins = 11
    model = ContinuousTarget([0.33, -0.71, 0.05], bins)
    T, D = 4, 3
    mcts = BatchedMCTS(_scfg(32, 16), bins**D, GAMMA, grid=(D, bins))
    rngs = [np.random.default_rng(s) for s in range(T)]
    root = torch.zeros(T, 1, dtype=torch.float64)
    for _ in range(25):
        logits = model.prediction_inference(root)[0].numpy()
        res = mcts.run(model, root, logits, np.zeros(T), rngs, add_noise=True)
        target = res.marginal_policy(D, bins).mean(0).reshape(D, bins) * D
        p = 0.5 * np.exp(model.logp.numpy().reshape(D, bins)) + 0.5 * target
        model.logp = torch.as_tensor(np.log(np.maximum(p, 1e-9)).ravel())
    best = np.exp(model.logp.numpy().reshape(D, bins)).argmax(1)
    grid = np.linspace(-1, 1, bins)
    np.testing.assert_allclose(grid[best], [0.4, -0.8, 0.0], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Model, loss, env, wire
# ----------------------------------------------------------------------------------------------


def test_marginal_policy_loss_equals_the_joint_cross_entropy():
    """sum_a pi(a) log p(a) = sum_i sum_b pi_i(b) log p_i(b) for a factorized p: the sampled
    grid's marginal target gives the enumerated factorized head's policy loss."""
    from learner.losses import TorchBatch, compute_losses
    from shared.models import build_model

    grid_cfg = load_config("hopper-state", None, [])
    samp_cfg = load_config("hopper-state", None, ["env.action_mode=sampled"])
    gspec, sspec = make_spec(grid_cfg.env), make_spec(samp_cfg.env)
    torch.manual_seed(0)
    gm = build_model(gspec, grid_cfg.model, 1.0)
    sm = build_model(sspec, samp_cfg.model, 1.0)
    missing, unexpected = sm.load_state_dict(gm.state_dict(), strict=False)
    assert not missing and set(unexpected) == {"action_table", "action_norm", "joint_order"}
    B, K, A = 6, grid_cfg.train.unroll_steps, gspec.num_actions
    rng = np.random.default_rng(0)
    joint = rng.dirichlet(np.full(A, 0.3), size=(B, K + 1)).astype(np.float32)
    marg = grid_marginals(np.broadcast_to(np.arange(A), (B * (K + 1), A)),
                          joint.reshape(-1, A), gspec.act_dim, gspec.bins)
    common = dict(obs=torch.as_tensor(rng.standard_normal((B, K + 1, *gspec.stacked_shape)),
                                      dtype=torch.float32),
                  obs_mask=torch.ones(B, K + 1), actions=torch.as_tensor(
                      rng.integers(0, A, (B, K))), reward_target=torch.zeros(B, K),
                  reward_mask=torch.ones(B, K), value_target=torch.zeros(B, K + 1),
                  value_mask=torch.ones(B, K + 1), policy_mask=torch.ones(B, K + 1))
    torch.manual_seed(1)
    lg = compute_losses(gm, TorchBatch(policy_target=torch.as_tensor(joint), **common),
                        grid_cfg.train)
    torch.manual_seed(1)
    ls = compute_losses(sm, TorchBatch(policy_target=torch.as_tensor(
        marg.reshape(B, K + 1, -1), dtype=torch.float32), **common), samp_cfg.train)
    torch.testing.assert_close(ls.policy, lg.policy, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ls.total, lg.total, rtol=1e-4, atol=1e-4)


def test_sampled_grid_spec_matches_the_enumerated_grid():
    g = make_spec(EnvConfig(env_id="HalfCheetah-v5", obs_mode="state", bins=4))
    s = make_spec(EnvConfig(env_id="HalfCheetah-v5", obs_mode="state", bins=4,
                            action_mode="sampled"))
    assert s.sampled and s.action_table is None and s.num_actions == 4096
    assert s.policy_width == 24
    np.testing.assert_array_equal(s.action_values(np.arange(4096)), g.action_table)


def test_humanoid_runs_sampled_with_no_joint_cap():
    from actor.self_play import SelfPlay
    from shared.models import build_model

    cfg = load_config("humanoid-state", None, ["search.simulations=4", "actor.num_envs=2"])
    assert cfg.env.action_mode == "sampled" and cfg.env.bins == 5  # the preset's own grid
    assert cfg.env.action_repeat == 3
    spec = make_spec(cfg.env)
    assert spec.num_actions == 5**17 and spec.policy_width == 85
    sp = SelfPlay(cfg, spec, build_model(spec, cfg.model, 1.0), num_envs=2, seed=0,
                  mode="train")
    try:
        stats, _ = sp.play_move()
        rows = sp.rows[0]
        assert 0 <= rows.actions[0] < 5**17
        pol = rows.policies[0]
        assert pol.shape == (85,) and pol.sum() == pytest.approx(1.0, abs=1e-5)
        np.testing.assert_allclose(pol.reshape(17, 5).sum(1), 1 / 17, atol=1e-6)
    finally:
        sp.close()


def test_humanoid_state_is_its_base_with_the_repeat_and_5_bins_and_the_pixel_preset_is_not():
    """humanoid-state is its base (3 bins, no repeat) with an action repeat of 3 over 5 bins, the
    updates and bootstrap per decision that keep them per env step, no Gumbel noise in training
    play, a c_scale of 0.3 and l_h at 0.1 of the base's weights; the documented commands for the
    base, the December 22 form (a repeat of 2, the noise, c_scale 0.1) and the December 23 form
    (l_h at the base's weights; docs/results/humanoid.md) give each to the last field; the pixel
    preset `humanoid` keeps the base's grid and no repeat."""
    from shared.config import _humanoid_state_base, _preset_humanoid_state_ar2, flatten_toml

    def flat(cfg):
        return flatten_toml(cfg.to_dict())  # every field as a dotted key, `train.lr`

    new, base = flat(load_config("humanoid-state", None, [])), flat(_humanoid_state_base())
    changed = {k: (base[k], new[k]) for k in new if new[k] != base[k]}
    assert changed == {"env.action_repeat": (1, 3), "env.bins": (3, 5),
                       "train.updates_per_env_step": (0.25, 0.75),
                       "train.bootstrap_samples": (3000, 1000),
                       "search.gumbel_noise": (True, False), "search.gumbel_c_scale": (0.1, 0.3),
                       "train.recon_loss_weight": (1.0, 0.1), "train.kl_weight": (0.1, 0.01)}
    lh = ["train.recon_loss_weight=1", "train.kl_weight=0.1"]
    documented = ["env.bins=3", "env.action_repeat=1", "train.updates_per_env_step=0.25",
                  "train.bootstrap_samples=3000", "search.gumbel_noise=true",
                  "search.gumbel_c_scale=0.1", *lh]
    assert flat(load_config("humanoid-state", None, documented)) == base
    ar2 = ["env.action_repeat=2", "train.updates_per_env_step=0.5",
           "train.bootstrap_samples=1500", "search.gumbel_noise=true", "search.gumbel_c_scale=0.1",
           *lh]
    assert flat(load_config("humanoid-state", None, ar2)) == flat(_preset_humanoid_state_ar2())
    dec23 = flat(load_config("humanoid-state", None, lh))
    assert {k: v for k, v in dec23.items() if v != new[k]} == {"train.recon_loss_weight": 1.0,
                                                               "train.kl_weight": 0.1}
    pixels = load_config("humanoid", None, [])
    assert pixels.env.bins == 3 and pixels.env.action_repeat == 1
    assert pixels.env.obs_mode == "pixels" and pixels.env.action_mode == "sampled"


def test_humanoid_sampled_grid_takes_5_bins_and_refuses_one_too_big_for_int64():
    """The joint index is int64: 5^17 (7.6e11) and 13^17 (8.7e18) fit, 14^17 passes 2^63."""
    from shared.envs import MAX_SAMPLED_ACTIONS, max_sampled_bins

    cfg = load_config("humanoid-state", None, ["env.bins=5"])
    spec = make_spec(cfg.env)
    assert spec.num_actions == 5**17 > 2**32 and spec.policy_width == 17 * 5
    assert spec.action_table is None
    last = spec.num_actions - 1  # every actuator at its top bin: the control range's high end
    np.testing.assert_array_equal(spec.action_values(last), spec.action_high)
    assert make_spec(replace(cfg.env, bins=13)).num_actions == 13**17
    assert max_sampled_bins(17) == 13 and MAX_SAMPLED_ACTIONS == 2**63
    for bins in (14, 1000):
        with pytest.raises(EnvError) as info:
            make_spec(replace(cfg.env, bins=bins))
        text = str(info.value)
        assert f"{bins}^17 = {bins**17}" in text and "2^63" in text, text
        assert "env.bins at most 13 for Humanoid-v5" in text, text
    assert max_sampled_bins(1) == 2**63 - 1 and max_sampled_bins(62) == 2
    assert max_sampled_bins(63) == 0  # 2^63 itself does not fit


def test_sampled_needs_a_factorized_head():
    with pytest.raises(ConfigError, match="policy_head=factorized"):
        load_config("humanoid-state", None, ["model.policy_head=joint"])


def test_wire_takes_marginal_policies_and_joint_actions_beyond_the_width():
    from shared import wire
    from shared.types import Segment

    R, W, A = 5, 24, 4096
    pol = np.full((R, W), 1 / W, dtype=np.float32)
    seg = Segment(actor_run_id="a", seq=0, episode_id=0, start_step=0, weights_version=1,
                  obs=np.zeros((R, 17), np.float32),
                  actions=np.array([4095, 17, 300, 2, -1], np.int64),
                  rewards=np.zeros(R, np.float32), policies=pol,
                  root_values=np.zeros(R, np.float32), ends_episode=True, terminated=False)
    frames = wire.segment_to_frames(seg, "h", num_actions=A)
    kw = dict(expected_obs_shape=(17,), expected_num_actions=A, expected_policy_width=W)
    slow = wire.decode_segment(frames, config_hash="h", **kw)
    fast = wire.SegmentDecoder(config_hash="h", **kw).try_decode(frames)
    assert fast is not None
    for got in (slow, fast.segment):
        np.testing.assert_array_equal(got.actions, seg.actions)
    with pytest.raises(wire.WireError, match="actions must be in"):  # the width is no bound
        wire.segment_to_frames(seg, "h")
    bad = replace(seg, actions=np.array([4096, 17, 300, 2, -1], np.int64))
    with pytest.raises(wire.WireError, match="actions must be in"):
        wire.decode_segment(wire.encode(wire.Kind.SEGMENT, run_id="a", seq=0, config_hash="h",
                                        weights_version=1,
                                        meta={"episode_id": 0, "start_step": 0,
                                              "ends_episode": True, "terminated": False},
                                        arrays={"obs": bad.obs, "actions": bad.actions,
                                                "rewards": bad.rewards, "policies": pol,
                                                "root_values": bad.root_values}),
                            config_hash="h", **kw)
    assert wire.SegmentDecoder(config_hash="h", **kw).try_decode(
        wire.encode(wire.Kind.SEGMENT, run_id="a", seq=0, config_hash="h", weights_version=1,
                    meta={"episode_id": 0, "start_step": 0, "ends_episode": True,
                          "terminated": False},
                    arrays={"obs": bad.obs, "actions": bad.actions, "rewards": bad.rewards,
                            "policies": pol, "root_values": bad.root_values})) is None


def test_replay_server_and_client_carry_a_sampled_grid(tmp_path):
    """Through real sockets: an actor's segment of a sampled grid (joint actions beyond the
    policy width, marginal policy rows) is validated against the env's action count and policy
    width, stored, and sampled back with its marginals."""
    from replay.client import ReplayClient
    from replay.server import ReplayServer
    from shared.types import Segment

    cfg = load_config("halfcheetah-state", None, ["env.action_mode=sampled",
                                                  "train.replay_capacity=1000"])
    spec = make_spec(cfg.env)
    srv = ReplayServer(cfg, spec, "tcp://127.0.0.1:*", tmp_path, samples_per_insert=0,
                       min_size_to_sample=1, log=lambda s: None)
    import threading

    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_ms": 20}, daemon=True)
    t.start()
    try:
        R, W = 6, spec.policy_width
        rng = np.random.default_rng(0)
        actions = rng.integers(W, spec.num_actions, size=R).astype(np.int64)
        res_visits = rng.random((R, 4))
        res_actions = rng.integers(0, spec.num_actions, size=(R, 4))
        pol = grid_marginals(res_actions, res_visits, spec.act_dim, spec.bins).astype(np.float32)
        seg = Segment(actor_run_id="a", seq=0, episode_id=0, start_step=0, weights_version=1,
                      obs=rng.standard_normal((R, *spec.frame_shape)).astype(np.float32),
                      actions=actions, rewards=np.ones(R, np.float32), policies=pol,
                      root_values=np.zeros(R, np.float32), ends_episode=False, terminated=False)
        actor = ReplayClient(srv.address, "actor", cfg.config_hash(), "a")
        actor.num_actions = spec.num_actions
        actor.send_segment(seg)
        acks = []
        for _ in range(100):
            acks += actor.recv_acks(100)
            if acks:
                break
        assert acks == [(0, False)], actor.refused
        learner = ReplayClient(srv.address, "learner", cfg.config_hash())
        b = learner.sample(4)
        assert b is not None and b.policy_target.shape[-1] == W
        rows = b.indices
        np.testing.assert_allclose(b.policy_target[:, 0], pol[rows], atol=1e-6)
        actor.close()
        learner.close()
    finally:
        srv.stop()
        t.join(10)
        srv.close()


def test_inline_training_runs_on_a_sampled_grid(tmp_path):
    """`lucidzero train --inline` end to end on the humanoid-state preset (a 5^17 sampled grid,
    action repeat 3): bootstrap, pretraining, search, marginal targets, evaluation."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    run = tmp_path / "run"
    sets = ["train.bootstrap_samples=100", "train.pretrain_steps=3", "max_env_steps=400",
            "search.simulations=4", "actor.num_envs=2", "eval.every_updates=40",
            "eval.episodes=1", "env.max_episode_steps=40", "train.batch_size=8"]
    res = subprocess.run([sys.executable, "-m", "launch.cli", "train", "--inline", "--preset",
                          "humanoid-state", *sum((["--set", s] for s in sets), []),
                          "--run-dir", str(run)], cwd=Path(__file__).resolve().parents[1],
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] >= 400 and summary["learner_step"] > 3
    assert (run / "eval.csv").read_text().count("\n") >= 2
    spec = json.loads((run / "env_spec.json").read_text())
    assert spec["action_table"] is None and spec["num_actions"] == 5**17


def test_inline_training_runs_on_humanoid_with_5_bins(tmp_path):
    """Inline training (the loop `lucidzero train --inline` runs, in-process) on Humanoid's
    5^17 sampled grid, whose joint indices pass 2^32: bootstrap, pretraining, a few hundred
    updates on unrolls of those indices, search, evaluations; the replay holds them as played."""
    from launch.inline import inline_loop
    from shared.metrics import EvalRecord, read_metrics

    class NoStop:
        set = False

    cfg = load_config("humanoid-state", None, [
        "env.bins=5", "train.bootstrap_samples=100", "train.pretrain_steps=20",
        "train.updates_per_env_step=1", "max_env_steps=990", "search.simulations=4",
        "actor.num_envs=2", "eval.every_updates=120", "eval.episodes=1", "eval.prior_episodes=1",
        "env.max_episode_steps=60", "train.batch_size=8"])
    assert cfg.env.action_repeat == 3  # the preset's: 990 simulator steps are 330 decisions
    loop = inline_loop(cfg, tmp_path, log=lambda s: None, stop=NoStop())
    summary = loop.run()
    assert summary["env_steps"] >= 990 and summary["learner_step"] >= 200
    evals = [EvalRecord.from_row(r) for r in read_metrics(tmp_path / "eval.csv")]
    assert len(evals) >= 2 and all(np.isfinite(e.return_mean) for e in evals)
    rows = read_metrics(tmp_path / "metrics.csv")
    assert any(r["phase"] == "pretrain" for r in rows) and any(r["phase"] == "train" for r in rows)
    replay = loop.source.replay
    played = replay.action[replay.action >= 0]
    assert replay.action.dtype == np.int64 and played.size >= 300
    assert played.max() < 5**17 and (played > 2**32).mean() > 0.5  # most pass 2^32 (0.99 of uniform draws)
    spec = json.loads((tmp_path / "env_spec.json").read_text())
    assert spec["action_table"] is None and spec["num_actions"] == 5**17


@pytest.mark.parametrize("search, text", [
    (dict(root="puct", widened_actions=4), "needs a Gumbel root over a sampled grid"),
    (dict(root="gumbel", widened_actions=17), "widened_actions: 17 must be in"),
    (dict(root="gumbel", widened_actions=4, widen_temperature=0.0), "widen_temperature"),
    (dict(root="gumbel", gumbel_target="argmax"), "gumbel_target"),
])
def test_bad_widened_root_settings_are_refused_naming_the_field(search, text):
    from shared.config import ModelConfig, RunConfig, validate
    cfg = RunConfig(env=EnvConfig(env_id="Humanoid-v5", action_mode="sampled", bins=3),
                    model=ModelConfig(policy_head="factorized"),
                    search=SearchConfig(sampled_actions=16, gumbel_considered=16, **search))
    with pytest.raises(ConfigError, match=text):
        validate(cfg)
    validate(replace(cfg, search=SearchConfig(sampled_actions=16, gumbel_considered=16,
                                              root="gumbel", widened_actions=12)))
