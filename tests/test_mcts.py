"""actor.mcts: open-loop batched search on toy models whose answers are known, checked against the
plain one-tree twin (actor.mcts_reference.search_one) and on the real LucidModel.

Toy models speak the SearchModel protocol with torch ops in float64, so the batched and the
reference search must agree to rounding; the real model is float32 (1e-5).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from actor.mcts import (
    BatchedMCTS,
    SearchResult,
    considered_visits,
    lookahead_logits,
    select_action,
    softmax,
)
from actor.mcts_reference import search_one
from shared.config import EnvConfig, ModelConfig, SearchConfig
from shared.envs import make_spec
from shared.models import build_model

GAMMA = 0.97


def _cfg(simulations: int, max_depth: int = 50, **kw) -> SearchConfig:
    return SearchConfig(simulations=simulations, max_depth=max_depth, **kw)


def _roots(T: int, A: int, S: int = 1) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """T root states at depth 0, uniform priors, value 0."""
    return (torch.zeros(T, S, dtype=torch.float64), np.zeros((T, A)), np.zeros(T))


def _rngs(seeds) -> list[np.random.Generator]:
    return [np.random.default_rng(s) for s in seeds]


def _depths(res: SearchResult, t: int) -> np.ndarray:
    """Depth of every node of tree t, from node_parent."""
    n = int(res.num_nodes[t])
    depth = np.zeros(n, dtype=np.int64)
    for i in range(1, n):
        p = int(res.node_parent[t, i])
        assert 0 <= p < i, "a node's parent is created before it"
        depth[i] = depth[p] + 1
    return depth


# ----------------------------------------------------------------------------------------------
# Toy models
# ----------------------------------------------------------------------------------------------


class OneStepBest:
    """State = [depth]. Reward 1 for `best` at the root, 0 everywhere else; values 0."""

    noise_dim = 1

    def __init__(self, num_actions: int, best: int) -> None:
        self.A, self.best = num_actions, best

    def dynamics_inference(self, state, action, noise):
        at_root = state[:, 0] == 0
        reward = (at_root & (action == self.best)).to(torch.float64)
        return state + 1, reward

    def prediction_inference(self, state):
        B = state.shape[0]
        return torch.zeros(B, self.A, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)


class TwoStepBest:
    """State = [depth, first action]. At the root `trap` pays 0.3 at once; `best` pays nothing
    at once but 1 on the next step (whatever follows), so its return is gamma * 1 > 0.3.
    A one-step-greedy search picks `trap`; only looking ahead finds `best`."""

    noise_dim = 1

    def __init__(self, num_actions: int, trap: int, best: int) -> None:
        self.A, self.trap, self.best = num_actions, trap, best

    def dynamics_inference(self, state, action, noise):
        depth, first = state[:, 0], state[:, 1]
        a = action.to(torch.float64)
        zero = torch.zeros_like(depth)
        reward = torch.where((depth == 0) & (action == self.trap), zero + 0.3, zero)
        reward = reward + torch.where((depth == 1) & (first == self.best), zero + 1.0, zero)
        first = torch.where(depth == 0, a, first)
        return torch.stack([depth + 1, first], -1), reward

    def prediction_inference(self, state):
        B = state.shape[0]
        return torch.zeros(B, self.A, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)


class NoisyBandit:
    """State = [depth]. At the root, action a pays mean[a] + sd * noise[:, 1] (column 1 of the
    search's noise is a standard normal); deeper rewards and all values are 0. The expected Q of
    root action a is mean[a]. Logs every sampled root reward per action."""

    noise_dim = 2

    def __init__(self, means, sd: float) -> None:
        self.means = torch.as_tensor(means, dtype=torch.float64)
        self.sd = sd
        self.A = len(means)
        self.root_rewards: dict[int, list[float]] = {a: [] for a in range(self.A)}

    def dynamics_inference(self, state, action, noise):
        at_root = state[:, 0] == 0
        eps = noise[:, 1].to(torch.float64)
        reward = torch.where(at_root, self.means[action] + self.sd * eps, torch.zeros_like(eps))
        for i in torch.nonzero(at_root).flatten().tolist():
            self.root_rewards[int(action[i])].append(float(reward[i]))
        return state + 1, reward

    def prediction_inference(self, state):
        B = state.shape[0]
        return torch.zeros(B, self.A, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)


class RandomNetToy:
    """A small random float64 network with stochastic, action-dependent dynamics, non-uniform
    priors and values: trees of uneven depth, so the batched search's per-level subsetting and
    its use of every noise column are exercised."""

    def __init__(self, num_actions: int, S: int = 4, noise_dim: int = 3, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        r = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
        self.A, self.noise_dim = num_actions, noise_dim
        self.W = r(num_actions, S, S) * 0.8
        self.b = r(num_actions, S)
        self.N = r(noise_dim, S) * 0.5
        self.wr = r(S)
        self.P = r(S, num_actions)
        self.wv = r(S)

    def dynamics_inference(self, state, action, noise):
        nz = noise.to(torch.float64)
        nxt = torch.tanh(torch.einsum("bij,bj->bi", self.W[action], state) + self.b[action]
                         + nz @ self.N)
        reward = torch.sin(nxt @ self.wr) + (nz[:, 0] > 0.5).to(torch.float64) * 0.1
        return nxt, reward

    def prediction_inference(self, state):
        return state @ self.P, torch.tanh(state @ self.wv)


# ----------------------------------------------------------------------------------------------
# Known best actions
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("A", [2, 3, 5, 9])
def test_one_step_best_action_gets_most_visits(A):
    best = A - 1 if A < 3 else 2
    T = 3
    model = OneStepBest(A, best)
    res = BatchedMCTS(_cfg(50), A, GAMMA).run(model, *_roots(T, A), _rngs(range(T)), add_noise=False)
    assert (res.visits.argmax(-1) == best).all(), res.visits
    np.testing.assert_allclose(res.q[:, best], 1.0)
    # every other root child that was tried is worth nothing
    others = np.delete(res.q, best, axis=1)
    assert np.all(np.isnan(others) | (others == 0.0))


@pytest.mark.parametrize("add_noise", [False, True])
def test_one_step_best_action_survives_root_noise(add_noise):
    A, best = 4, 2
    res = BatchedMCTS(_cfg(100), A, GAMMA).run(OneStepBest(A, best), *_roots(4, A),
                                               _rngs([10, 11, 12, 13]), add_noise=add_noise)
    assert (res.visits.argmax(-1) == best).all(), res.visits


# pUCT with min-max normalised Q rates the trap's 0.3 as the best seen (1 after normalisation)
# until the prior term has grown enough to revisit `best`: more actions need more simulations.
@pytest.mark.parametrize("A,simulations", [(3, 100), (4, 150), (6, 200)])
def test_two_step_best_action_needs_lookahead(A, simulations):
    trap, best = 0, A - 1
    model = TwoStepBest(A, trap, best)
    res = BatchedMCTS(_cfg(simulations), A, GAMMA).run(model, *_roots(2, A, S=2), _rngs([0, 1]),
                                              add_noise=False)
    assert (res.visits.argmax(-1) == best).all(), res.visits
    # Q of the best first move converges on its discounted delayed payoff; the trap on 0.3
    assert np.all(res.q[:, best] > 0.3)
    np.testing.assert_allclose(res.q[:, trap], 0.3)
    # the one-simulation-deep view (first expansion of each root child) would prefer the trap:
    # the search only gets it right because it went to depth 2 under `best`
    depths = _depths(res, 0)
    best_child = int(np.flatnonzero((res.node_parent[0] == 0) & (res.node_action[0] == best))[0])
    assert np.any(res.node_parent[0, : res.num_nodes[0]] == best_child)
    assert depths.max() >= 2


# ----------------------------------------------------------------------------------------------
# Open loop on a stochastic model
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_open_loop_q_converges_to_expected_reward(seed):
    means, sd = [0.2, 0.5, 0.8], 0.5
    model = NoisyBandit(means, sd)
    A = len(means)
    res = BatchedMCTS(_cfg(400), A, GAMMA).run(model, *_roots(1, A), _rngs([seed]),
                                               add_noise=False)
    visits, q = res.visits[0], res.q[0]
    assert visits.sum() == 400
    for a in range(A):
        n = visits[a]
        assert n >= 5, f"action {a} barely explored: {visits}"
        assert abs(q[a] - means[a]) < 3 * sd / np.sqrt(n), (a, q[a], means[a], n)
    # the best expected action wins the visits
    assert visits.argmax() == int(np.argmax(means))


def test_open_loop_resamples_noise_every_simulation():
    means, sd = [0.2, 0.5, 0.8], 0.5
    model = NoisyBandit(means, sd)
    A = len(means)
    res = BatchedMCTS(_cfg(200), A, GAMMA).run(model, *_roots(1, A), _rngs([3]), add_noise=False)
    for a in range(A):
        samples = np.array(model.root_rewards[a])
        # one dynamics call on the root edge per simulation through it: nothing cached
        assert len(samples) == res.visits[0, a]
        assert len(np.unique(samples)) == len(samples), "noise was reused across simulations"
        # Q is the average of all the samples, not the first one (closed loop would keep it)
        np.testing.assert_allclose(res.q[0, a], samples.mean(), atol=1e-9)
        if len(samples) >= 2:
            assert abs(res.q[0, a] - samples[0]) > 1e-6


# ----------------------------------------------------------------------------------------------
# Batched == reference
# ----------------------------------------------------------------------------------------------


def _compare_with_reference(model, root_state, root_logits, root_value, cfg, seeds, add_noise,
                            atol):
    A = root_logits.shape[-1]
    res = BatchedMCTS(cfg, A, GAMMA).run(model, root_state, root_logits, root_value,
                                         _rngs(seeds), add_noise)
    for t, s in enumerate(seeds):
        visits, value, root = search_one(model, root_state[t:t + 1], root_logits[t],
                                         float(root_value[t]), cfg, GAMMA,
                                         np.random.default_rng(s), add_noise)
        np.testing.assert_array_equal(res.visits[t], visits, err_msg=f"tree {t}")
        # rtol: float32 matrix products over T rows and over one row may round differently
        # (measured on an AMD EPYC: 1e-6 relative on a two-hot model's values of ~-15)
        rtol = 2e-6 if atol else 0
        np.testing.assert_allclose(res.root_value[t], value, rtol=rtol, atol=atol)
        np.testing.assert_allclose(res.root_prior[t], root.child_priors, rtol=0, atol=1e-12)
        for a, child in root.children.items():
            np.testing.assert_allclose(res.q[t, a], child.q(GAMMA), rtol=rtol, atol=atol)
        assert int(res.num_nodes[t]) == _count_nodes(root)
    return res


def _count_nodes(node) -> int:
    return 1 + sum(_count_nodes(c) for c in node.children.values())


@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("max_depth", [50, 3])
def test_batched_equals_reference_on_toy_model(add_noise, max_depth):
    A, S, T = 5, 4, 6
    model = RandomNetToy(A, S)
    g = torch.Generator().manual_seed(1)
    root_state = torch.randn(T, S, generator=g, dtype=torch.float64)
    root_logits, root_value = model.prediction_inference(root_state)
    cfg = _cfg(40, max_depth=max_depth)
    res = _compare_with_reference(model, root_state, root_logits.numpy(), root_value.numpy(),
                                  cfg, seeds=[100 + t for t in range(T)], add_noise=add_noise,
                                  atol=1e-9)
    # the trees differ from each other (the check is not comparing T copies of one tree)
    assert len({tuple(v) for v in res.visits}) > 1


@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("A,simulations,uniform", [(30, 8, False), (30, 8, True), (12, 3, True)])
def test_batched_equals_reference_with_more_actions_than_simulations(A, simulations, uniform,
                                                                     add_noise):
    # The batched search keeps only the simulations + 1 highest-prior children of each node as
    # candidates; the reference scores all A. Uniform priors make every candidate a tie.
    model = RandomNetToy(A, S=3, seed=2)
    T = 4
    root_state = torch.randn(T, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    logits, value = model.prediction_inference(root_state)
    logits = np.zeros((T, A)) if uniform else logits.numpy()
    _compare_with_reference(model, root_state, logits, value.numpy(), _cfg(simulations),
                            seeds=[20 + t for t in range(T)], add_noise=add_noise, atol=1e-9)


def _real_model(kind: str, value_head: str, q_head: bool = False):
    spec = make_spec(EnvConfig(env_id="InvertedPendulum-v5", obs_mode="state", bins=5))
    torch.manual_seed(0)
    mcfg = ModelConfig(kind=kind, latent_dim=6, state_hidden=16, rnn_hidden=12, mixtures=3,
                       head_hidden=16, action_embed=4, value_head=value_head, support_bins=21,
                       support_limit=3.0, q_head=q_head)
    model = build_model(spec, mcfg, value_scale=2.0).eval()
    if value_head == "twohot":  # the heads start uniform, every value 0: give them some shape
        out = model.dynamics.mdn if kind == "lucid" else model.dynamics.reward.out
        layers = (model.prediction.out, out) + ((model.q_net.out,) if q_head else ())
        with torch.no_grad():
            for layer in layers:
                layer.weight[-mcfg.support_bins:].normal_()
                layer.bias[-mcfg.support_bins:].normal_()
    return spec, model


@pytest.mark.parametrize("value_head", ["scalar", "twohot"])
@pytest.mark.parametrize("kind", ["lucid", "muzero"])
@pytest.mark.parametrize("add_noise", [False, True])
def test_batched_equals_reference_on_real_model(kind, add_noise, value_head):
    spec, model = _real_model(kind, value_head)
    T = 4
    obs = torch.as_tensor(np.random.default_rng(5).standard_normal((T, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, value = model.initial_inference(obs)
    cfg = _cfg(25, max_depth=6)
    _compare_with_reference(model, state, logits.numpy(), value.numpy(), cfg,
                            seeds=[7 * t + 1 for t in range(T)], add_noise=add_noise, atol=1e-5)


@pytest.mark.parametrize("root", ["puct", "gumbel"])
@pytest.mark.parametrize("add_noise", [False, True])
def test_mean_latent_search_batched_equals_reference_and_ignores_the_draws(root, add_noise):
    # search.latent=mean: the dynamics give the mixture's mean, so two searches that differ in
    # their generators' draws only through the latents (no root noise) visit alike
    spec, model = _real_model("lucid", "twohot")
    T = 4
    obs = torch.as_tensor(np.random.default_rng(9).standard_normal((T, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, value = model.initial_inference(obs)
    cfg = _cfg(25, max_depth=6, latent="mean", root=root, gumbel_considered=4)
    compare = _compare_gumbel_with_reference if root == "gumbel" else _compare_with_reference
    compare(model, state, logits.numpy(), value.numpy(), cfg,
            seeds=[11 * t + 3 for t in range(T)], add_noise=add_noise, atol=1e-5)
    if not add_noise and root == "puct":
        A = logits.shape[-1]
        runs = [BatchedMCTS(cfg, A, GAMMA).run(model, state, logits.numpy(), value.numpy(),
                                               _rngs([s + t for t in range(T)]), False)
                for s in (100, 200)]
        np.testing.assert_array_equal(runs[0].visits, runs[1].visits)
        np.testing.assert_allclose(runs[0].root_value, runs[1].root_value, atol=1e-12)
        sampled = BatchedMCTS(replace(cfg, latent="sample"), A, GAMMA).run(
            model, state, logits.numpy(), value.numpy(), _rngs([100 + t for t in range(T)]),
            False)
        assert not np.allclose(sampled.root_value, runs[0].root_value)


class _CountsDynamics:
    """A real model whose dynamics calls and rows are counted."""

    def __init__(self, model) -> None:
        self.model, self.calls, self.rows = model, 0, 0
        self.noise_dim = model.noise_dim

    def dynamics_inference(self, state, action, noise):
        self.calls += 1
        self.rows += int(action.shape[0])
        return self.model.dynamics_inference(state, action, noise)

    def prediction_inference(self, state):
        return self.model.prediction_inference(state)


@pytest.mark.parametrize("root", ["puct", "gumbel"])
def test_mean_latent_search_keeps_node_states_one_dynamics_step_per_new_leaf(root):
    # The mean latent is deterministic, so each node keeps its state: a simulation steps the
    # dynamics once, for its new leaf, where the sampled latents re-run the whole path
    spec, model = _real_model("lucid", "twohot")
    T, sims = 4, 25
    obs = torch.as_tensor(np.random.default_rng(5).standard_normal((T, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, value = model.initial_inference(obs)
    A = logits.shape[-1]
    counted = {}
    for latent in ("mean", "sample"):
        m = _CountsDynamics(model)
        cfg = _cfg(sims, max_depth=6, latent=latent, root=root, gumbel_considered=4)
        res = BatchedMCTS(cfg, A, GAMMA).run(m, state, logits.numpy(), value.numpy(),
                                             _rngs(range(T)), False)
        counted[latent] = (m.calls, m.rows, int(res.num_nodes.sum()) - T)
    calls, rows, new_nodes = counted["mean"]
    assert calls <= sims  # at most one call per simulation
    assert rows == new_nodes  # one row per node made, none for a path re-run
    s_calls, s_rows, s_nodes = counted["sample"]
    assert s_rows > rows and s_calls > calls  # the open loop re-runs every path from the root


# ----------------------------------------------------------------------------------------------
# Tree invariants and action selection
# ----------------------------------------------------------------------------------------------


class AlwaysPays:
    """Every step pays 1 and values are 0: the search keeps going deeper down the tree."""

    noise_dim = 1

    def __init__(self, num_actions: int) -> None:
        self.A = num_actions

    def dynamics_inference(self, state, action, noise):
        return state + 1, torch.ones(state.shape[0], dtype=torch.float64)

    def prediction_inference(self, state):
        B = state.shape[0]
        return torch.zeros(B, self.A, dtype=torch.float64), torch.zeros(B, dtype=torch.float64)


@pytest.mark.parametrize("max_depth", [1, 2, 4])
def test_max_depth_and_tree_size(max_depth):
    A, T, sims = 2, 3, 60
    res = BatchedMCTS(_cfg(sims, max_depth=max_depth), A, GAMMA).run(
        AlwaysPays(A), *_roots(T, A), _rngs(range(T)), add_noise=True)
    for t in range(T):
        depths = _depths(res, t)
        assert depths.max() == max_depth  # reached, never passed
        assert int(res.num_nodes[t]) <= sims + 1
        assert res.visits[t].sum() == sims
        assert int(res.node_visits[t, 0]) == sims
    # with max_depth 1 the tree is the root and its A children, however many simulations run
    if max_depth == 1:
        assert (res.num_nodes == A + 1).all()


def test_policy_is_visit_distribution():
    A = 4
    res = BatchedMCTS(_cfg(30), A, GAMMA).run(RandomNetToy(A, 1), torch.zeros(2, 1, dtype=torch.float64),
                                              np.zeros((2, A)), np.zeros(2), _rngs([0, 1]), True)
    pi = res.policy()
    np.testing.assert_allclose(pi.sum(-1), 1.0)
    np.testing.assert_allclose(pi * 30, res.visits)


def test_select_action_temperature_zero_is_argmax_first_on_ties():
    rng = np.random.default_rng(0)
    assert select_action(np.array([1.0, 5.0, 3.0, 5.0]), 0.0, rng) == 1
    assert select_action(np.array([0.0, 0.0, 7.0]), 0.0, rng) == 2


@pytest.mark.parametrize("temperature", [0.05, 0.9, 1.0, 3.0, 100.0])
def test_select_action_never_picks_unvisited(temperature):
    rng = np.random.default_rng(1)
    visits = np.array([0.0, 3.0, 0.0, 1.0, 0.0])
    picks = np.array([select_action(visits, temperature, rng) for _ in range(2000)])
    assert set(np.unique(picks)) <= {1, 3}
    if temperature >= 1.0:
        assert set(np.unique(picks)) == {1, 3}  # both visited actions do get picked
    if temperature == 1.0:  # proportional to visits: 3/4 and 1/4
        assert abs(np.mean(picks == 1) - 0.75) < 0.04


# ----------------------------------------------------------------------------------------------
# Gumbel root (search.root = "gumbel"; Danihelka et al. 2022, mctx gumbel_muzero_policy)
# ----------------------------------------------------------------------------------------------


def _gcfg(simulations: int, m: int = 16, max_depth: int = 50, **kw) -> SearchConfig:
    return _cfg(simulations, max_depth=max_depth, root="gumbel", gumbel_considered=m, **kw)


# mctx get_sequence_of_considered_visits, worked by hand: phases of
# max(1, floor(n / (ceil(log2 m) * m'))) rounds over the m' actions left, m' halving (>= 2).
CONSIDERED_VISITS = {
    # n=16, m=4: log2 = 2; 2 rounds of 4, then 4 rounds of 2
    (16, 4): (0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5),
    # n=20, m=16: log2 = 4; 1 round of 16, then 1 of 8, cut at 20
    (20, 16): (0,) * 16 + (1,) * 4,
    # n=32, m=16: 1 round of 16, 1 of 8, 2 of 4
    (32, 16): (0,) * 16 + (1,) * 8 + (2,) * 4 + (3,) * 4,
    # n=4, m=16: the first 4 considered actions, once each
    (4, 16): (0, 0, 0, 0),
    # n=10, m=3: log2 = 2; 1 round of 3, then rounds of 2 (2 per phase), cut at 10
    (10, 3): (0, 0, 0, 1, 1, 2, 2, 3, 3, 4),
    # n=5, m=2: log2 = 1; 2 rounds of 2 per phase
    (5, 2): (0, 0, 1, 1, 2),
    # n=20, m=4: 2 rounds of 4, then 5 rounds of 2, then 1 more cut at 20
    (20, 4): (0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5, 6, 6, 7, 7),
    # m=1: the one action, every simulation
    (3, 1): (0, 1, 2),
}


@pytest.mark.parametrize("n,m", sorted(CONSIDERED_VISITS))
def test_sequential_halving_schedule_is_mctx_table(n, m):
    assert considered_visits(m, n) == CONSIDERED_VISITS[(n, m)]


@pytest.mark.parametrize("A,n,m", [(30, 16, 4), (30, 20, 16), (30, 32, 16), (12, 32, 16),
                                   (8, 4, 16), (30, 20, 4)])
def test_gumbel_root_visits_follow_the_schedule(A, n, m):
    # how many actions reach each count c is fixed by the schedule, whichever actions they are
    model = RandomNetToy(A, S=3, seed=4)
    T = 3
    rs = torch.randn(T, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    logits, value = model.prediction_inference(rs)
    res = BatchedMCTS(_gcfg(n, m), A, GAMMA).run(model, rs, logits.numpy(), value.numpy(),
                                                 _rngs(range(T)), add_noise=True)
    me = min(m, A)
    seq = considered_visits(me, n)
    # entry k takes one action from count seq[k] to seq[k] + 1: as many actions reach count c
    # as there are entries c - 1
    want = [seq.count(c - 1) for c in range(1, n + 1)]
    for t in range(T):
        v = res.visits[t]
        assert v.sum() == n
        assert np.count_nonzero(v) <= me
        assert set(np.flatnonzero(v)) <= set(res.considered[t].tolist())
        assert [int(np.sum(v >= c)) for c in range(1, n + 1)] == want


def _compare_gumbel_with_reference(model, root_state, root_logits, root_value, cfg, seeds,
                                   add_noise, atol):
    A = root_logits.shape[-1]
    res = BatchedMCTS(cfg, A, GAMMA).run(model, root_state, root_logits, root_value,
                                         _rngs(seeds), add_noise)
    m = min(cfg.gumbel_considered, A)
    assert res.considered.shape == (len(seeds), m)
    for t, s in enumerate(seeds):
        visits, value, root = search_one(model, root_state[t:t + 1], root_logits[t],
                                         float(root_value[t]), cfg, GAMMA,
                                         np.random.default_rng(s), add_noise)
        np.testing.assert_array_equal(res.visits[t], visits, err_msg=f"tree {t}")
        np.testing.assert_array_equal(res.considered[t], root.considered)
        assert int(res.action[t]) == root.action, f"tree {t}"
        if atol == 0:
            assert res.root_value[t] == value
            np.testing.assert_array_equal(res.improved_policy[t], root.improved_policy)
        else:
            np.testing.assert_allclose(res.root_value[t], value, rtol=0, atol=atol)
            np.testing.assert_allclose(res.improved_policy[t], root.improved_policy, rtol=0,
                                       atol=atol)
        np.testing.assert_allclose(res.root_prior[t], root.child_priors, rtol=0, atol=1e-12)
        for a, child in root.children.items():
            np.testing.assert_allclose(res.q[t, a], child.q(GAMMA), rtol=0, atol=atol or 1e-12)
        assert int(res.num_nodes[t]) == _count_nodes(root)
    return res


@pytest.mark.parametrize("q_range", ["root", "tree"])
@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("T,simulations", [(1, 4), (3, 16), (6, 20), (4, 32)])
@pytest.mark.parametrize("A,m,uniform", [(30, 16, False), (12, 16, False), (30, 4, True),
                                         (5, 5, False)])
def test_gumbel_batched_equals_reference(T, simulations, A, m, uniform, add_noise, q_range):
    # m < A and m >= A; uniform logits without noise make the considered set a tie of all A
    model = RandomNetToy(A, S=3, seed=2)
    rs = torch.randn(T, 3, generator=torch.Generator().manual_seed(T), dtype=torch.float64)
    logits, value = model.prediction_inference(rs)
    logits = np.zeros((T, A)) if uniform else logits.numpy()
    res = _compare_gumbel_with_reference(model, rs, logits, value.numpy(),
                                         _gcfg(simulations, m, gumbel_q_range=q_range),
                                         seeds=[30 + t for t in range(T)], add_noise=add_noise,
                                         atol=0)
    np.testing.assert_allclose(res.policy().sum(-1), 1.0, atol=1e-6)
    assert res.policy() is res.improved_policy


@pytest.mark.parametrize("add_noise", [False, True])
def test_gumbel_best_target_without_noise_equals_reference_and_is_the_played_action(add_noise):
    # search.gumbel_noise=false, search.gumbel_target=best on an enumerated grid: g = 0 even in
    # training, and the policy target is one-hot on the action played
    A, T = 30, 3
    model = RandomNetToy(A, S=3, seed=4)
    rs = torch.randn(T, 3, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    logits, value = model.prediction_inference(rs)
    cfg = _gcfg(16, 8, gumbel_noise=False, gumbel_target="best")
    res = _compare_gumbel_with_reference(model, rs, logits.numpy(), value.numpy(), cfg,
                                         seeds=[70 + t for t in range(T)], add_noise=add_noise,
                                         atol=0)
    want = np.zeros((T, A))
    want[np.arange(T), res.action] = 1.0
    np.testing.assert_array_equal(res.policy(), want)
    # with g = 0 the considered set is the top-8 logits, with or without exploring
    top = np.sort(np.argsort(-logits.numpy(), axis=1, kind="stable")[:, :8], axis=1)
    np.testing.assert_array_equal(res.considered, top)


@pytest.mark.parametrize("max_depth", [1, 3])
def test_gumbel_batched_equals_reference_depth_capped(max_depth):
    A, T = 7, 4
    model = RandomNetToy(A, S=4, seed=1)
    rs = torch.randn(T, 4, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    logits, value = model.prediction_inference(rs)
    _compare_gumbel_with_reference(model, rs, logits.numpy(), value.numpy(),
                                   _gcfg(20, 4, max_depth=max_depth),
                                   seeds=[50 + t for t in range(T)], add_noise=True, atol=0)


@pytest.mark.parametrize("kind", ["lucid", "muzero"])
@pytest.mark.parametrize("add_noise", [False, True])
def test_gumbel_batched_equals_reference_on_real_model(kind, add_noise):
    spec, model = _real_model(kind, "scalar")
    T = 4
    obs = torch.as_tensor(np.random.default_rng(6).standard_normal((T, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, value = model.initial_inference(obs)
    _compare_gumbel_with_reference(model, state, logits.numpy(), value.numpy(),
                                   _gcfg(16, 4, max_depth=6),
                                   seeds=[3 * t + 2 for t in range(T)], add_noise=add_noise,
                                   atol=1e-5)


@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("A,best", [(4, 2), (4, 0), (3, 1)])
def test_gumbel_finds_one_step_best_with_four_simulations(A, best, add_noise):
    T = 4
    res = BatchedMCTS(_gcfg(4), A, GAMMA).run(OneStepBest(A, best), *_roots(T, A),
                                              _rngs([60 + t for t in range(T)]), add_noise)
    assert (res.action == best).all(), res.action
    pi = res.policy()
    assert (pi.argmax(-1) == best).all(), pi
    assert (pi[:, best] > 0.9).all(), pi
    # no Dirichlet noise on the root prior, even when exploring
    np.testing.assert_allclose(res.root_prior, 1.0 / A)


def test_gumbel_eval_considers_the_top_logits_and_plays_the_best():
    # 9 actions, m = 4, 4 simulations, no noise: the considered set is the 4 highest logits; the
    # best action must be among them to be found, and then it is
    A, best, T = 9, 6, 2
    logits = np.tile(np.array([0.0, 1.0, 0.0, 0.5, 0.0, 0.9, 0.8, 0.0, 0.0]), (T, 1))
    res = BatchedMCTS(_gcfg(4, 4), A, GAMMA).run(OneStepBest(A, best), _roots(T, A)[0], logits,
                                                 np.zeros(T), _rngs([0, 1]), add_noise=False)
    np.testing.assert_array_equal(res.considered, [[1, 3, 5, 6]] * T)
    assert (res.action == best).all()
    assert (res.policy().argmax(-1) == best).all()
    np.testing.assert_array_equal(res.visits[:, [1, 3, 5, 6]], 1.0)
    # unvisited actions keep some mass: their completed Q is v_mix, not the worst
    assert (res.policy()[:, [0, 2, 4, 7, 8]] > 0).all()


def test_gumbel_finds_the_two_step_best_with_few_simulations():
    # pUCT needs 150 simulations for this (test_two_step_best_action_needs_lookahead); Sequential
    # Halving's second round already goes one step deeper under every considered action
    A, trap, best = 4, 0, 3
    model = TwoStepBest(A, trap, best)
    for add_noise in (False, True):
        res = BatchedMCTS(_gcfg(16, 4), A, GAMMA).run(model, *_roots(3, A, S=2), _rngs([0, 1, 2]),
                                                      add_noise=add_noise)
        # pi' ranks by Q, whatever the Gumbel draw made of the visits
        assert (res.policy().argmax(-1) == best).all(), res.policy()
        assert np.all(res.q[:, best] > 0.3)
        if not add_noise:  # a large enough g can drop `best` at the first halving, as it should
            assert (res.action == best).all(), (res.action, res.visits)


def test_puct_result_has_no_gumbel_outputs():
    A = 4
    res = BatchedMCTS(_cfg(10), A, GAMMA).run(RandomNetToy(A, 1),
                                              torch.zeros(2, 1, dtype=torch.float64),
                                              np.zeros((2, A)), np.zeros(2), _rngs([0, 1]), True)
    assert res.improved_policy is None and res.action is None and res.considered is None


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_self_play_plays_the_gumbel_action_and_stores_pi_prime(mode):
    from actor.self_play import SelfPlay
    from shared.config import load_config

    cfg = load_config("smoke", None, ["env.obs_mode=state", "search.root=gumbel",
                                      "search.gumbel_considered=2"])
    spec = make_spec(cfg.env)
    torch.manual_seed(0)
    model = build_model(spec, cfg.model).eval()
    sp = SelfPlay(cfg, spec, model, num_envs=2, seed=0, mode=mode)
    try:
        for _ in range(2):
            stats, segments = sp.play_move()
            assert not segments  # the rows of both moves are still pending
            res = stats.search
            for i in range(sp.num_envs):
                assert sp.rows[i].actions[-1] == int(res.action[i])
                np.testing.assert_array_equal(sp.rows[i].policies[-1],
                                              res.improved_policy[i].astype(np.float32))
    finally:
        sp.close()


def test_gumbel_config_validation():
    from shared.config import ConfigError, load_config

    assert load_config("smoke", None, ["search.root=gumbel"]).search.root == "gumbel"
    for bad in ("search.root=ucb", "search.gumbel_considered=0", "search.gumbel_c_visit=-1",
                "search.gumbel_c_scale=-0.1"):
        with pytest.raises(ConfigError):
            load_config("smoke", None, [bad])


def test_gumbel_root_range_is_the_completed_q_of_the_root():
    """gumbel_q_range=root: q_hat spans the root's own completed Q (mctx rescale_values), so
    the improved policy is softmax(logits + sigma (q - min q) / (max q - min q)) whatever the
    deeper nodes' values are; with every action visited, completed Q is the children's Q."""
    A, T, n = 5, 3, 40
    model = RandomNetToy(A, S=3, seed=6)
    rs = torch.randn(T, 3, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    logits, value = model.prediction_inference(rs)
    res = BatchedMCTS(_gcfg(n, A, gumbel_q_range="root"), A, GAMMA).run(
        model, rs, logits.numpy(), value.numpy(), _rngs(range(T)), add_noise=False)
    for t in range(T):
        q = res.q[t]
        assert np.all(res.visits[t] > 0) and np.all(np.isfinite(q))
        sig = (50.0 + res.visits[t].max()) * 0.1
        want = softmax(logits.numpy()[t] + sig * (q - q.min()) / (q.max() - q.min()))
        np.testing.assert_allclose(res.improved_policy[t], want, rtol=1e-9, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# search.root_lookahead: the one-step lookahead's root prior
# ----------------------------------------------------------------------------------------------


def test_lookahead_prior_by_hand_on_a_real_model():
    spec, model = _real_model("lucid", "twohot")
    obs = torch.as_tensor(np.random.default_rng(3).standard_normal((2, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, _ = model.initial_inference(obs)
    A, w, scale = logits.shape[-1], 0.3, 4.0
    cfg = _cfg(8, root_lookahead=A, lookahead_weight=w, lookahead_scale=scale)
    out = lookahead_logits(model, state, logits.numpy(), _rngs([0, 1]), cfg, GAMMA)
    for t in range(2):
        q1 = []
        for a in range(A):  # one action at a time, through the training-side calls
            with torch.no_grad():
                nxt, r, _ = model.transition(state[t:t + 1], torch.tensor([a]), None)
                _, v = model.predict(nxt)
            q1.append(float(model.real_units(r)[0]) + GAMMA * float(model.real_units(v)[0]))
        q1 = np.array(q1)
        qhat = (q1 - q1.min()) / (q1.max() - q1.min())
        want = (1 - w) * softmax(logits.numpy()[t]) + w * np.exp(scale * qhat) / np.exp(
            scale * qhat).sum()
        np.testing.assert_allclose(np.exp(out[t].astype(np.float64)), want, rtol=1e-4,
                                   atol=1e-6)


def test_lookahead_over_a_subset_puts_mass_on_its_candidates_only():
    spec, model = _real_model("lucid", "scalar")
    obs = torch.as_tensor(np.random.default_rng(4).standard_normal((3, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, _ = model.initial_inference(obs)
    A = logits.shape[-1]
    cfg = _cfg(8, root_lookahead=2, lookahead_weight=1.0, lookahead_scale=1.0)  # no prior
    out = np.exp(lookahead_logits(model, state, logits.numpy(), _rngs([5, 6, 7]), cfg, GAMMA)
                 .astype(np.float64))
    assert ((out > 1e-6).sum(1) == 2).all(), out  # 2 of the 5 actions, distinct
    np.testing.assert_allclose(out.sum(1), 1.0, atol=1e-5)
    assert A == 5


@pytest.mark.parametrize("add_noise", [False, True])
def test_lookahead_finds_the_one_step_best_action_the_prior_hides(add_noise):
    # 64 actions, the prior all on action 0, 8 simulations: pUCT alone visits the prior's
    # choices and plays 0; with the lookahead every action is rated first, and the search
    # plays the one that pays
    A, best, T = 64, 37, 3
    logits = np.full((T, A), -10.0)
    logits[:, 0] = 10.0
    roots = (torch.zeros(T, 1, dtype=torch.float64), logits, np.zeros(T))
    plain = BatchedMCTS(_cfg(8), A, GAMMA).run(OneStepBest(A, best), *roots,
                                               _rngs(range(T)), False)
    assert (plain.visits.argmax(-1) == 0).all() and (plain.visits[:, best] == 0).all()
    cfg = _cfg(8, root_lookahead=A)
    res = BatchedMCTS(cfg, A, GAMMA).run(OneStepBest(A, best), *roots, _rngs(range(T)),
                                         add_noise)
    assert (res.visits.argmax(-1) == best).all(), res.visits
    # w = 0.5 of the prior went to the best (e^10 / (e^10 + 63) of it), Dirichlet noise then
    # takes its exploration_fraction 0.25 of the whole
    assert (res.root_prior[:, best] > (0.37 if add_noise else 0.49)).all(), res.root_prior


def test_q_head_lookahead_prior_by_hand_on_a_real_model():
    """search.lookahead_source=q: the candidates are scored by the Q head, one action at a
    time through the training-side call, and mixed into the prior as with the model's Q1."""
    spec, model = _real_model("lucid", "twohot", q_head=True)
    obs = torch.as_tensor(np.random.default_rng(5).standard_normal((2, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, _ = model.initial_inference(obs)
    A, w, scale = logits.shape[-1], 0.4, 3.0
    cfg = _cfg(8, root_lookahead=A, lookahead_weight=w, lookahead_scale=scale,
               lookahead_source="q")
    out = lookahead_logits(model, state, logits.numpy(), _rngs([0, 1]), cfg, GAMMA)
    for t in range(2):
        with torch.no_grad():
            q = np.array([float(model.real_units(model.q_raw(state[t:t + 1],
                                                             torch.tensor([a])))[0])
                          for a in range(A)])
        assert np.ptp(q) > 1e-3  # the candidates are told apart
        qhat = (q - q.min()) / (q.max() - q.min())
        want = (1 - w) * softmax(logits.numpy()[t]) + w * np.exp(scale * qhat) / np.exp(
            scale * qhat).sum()
        np.testing.assert_allclose(np.exp(out[t].astype(np.float64)), want, rtol=1e-4,
                                   atol=1e-6)


def test_q_head_lookahead_needs_a_q_head():
    from shared.config import ConfigError, RunConfig, validate
    cfg = RunConfig(search=SearchConfig(root_lookahead=4, lookahead_source="q"))
    with pytest.raises(ConfigError, match="lookahead_source=q needs model.q_head"):
        validate(cfg)


@pytest.mark.parametrize("K", [3, 5])
@pytest.mark.parametrize("root", ["puct", "gumbel"])
@pytest.mark.parametrize("add_noise", [False, True])
@pytest.mark.parametrize("source", ["model", "q"])
def test_lookahead_batched_equals_reference(K, root, add_noise, source):
    spec, model = _real_model("lucid", "twohot", q_head=source == "q")
    T = 4
    obs = torch.as_tensor(np.random.default_rng(8).standard_normal((T, *spec.stacked_shape)),
                          dtype=torch.float32)
    state, logits, value = model.initial_inference(obs)
    cfg = _cfg(20, max_depth=6, latent="mean", root=root, gumbel_considered=4,
               root_lookahead=K, lookahead_source=source)
    compare = _compare_gumbel_with_reference if root == "gumbel" else _compare_with_reference
    compare(model, state, logits.numpy(), value.numpy(), cfg,
            seeds=[13 * t + 1 for t in range(T)], add_noise=add_noise, atol=1e-5)


def test_lookahead_is_refused_on_a_sampled_grid():
    from shared.config import ConfigError, RunConfig, validate
    cfg = RunConfig(env=EnvConfig(env_id="Humanoid-v5", action_mode="sampled", bins=3),
                    model=ModelConfig(policy_head="factorized"),
                    search=SearchConfig(root_lookahead=16))
    with pytest.raises(ConfigError, match="root_lookahead"):
        validate(cfg)
