"""search.actuator_epsilon: per-actuator action noise in training play, none in evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from actor.self_play import SelfPlay, explore_action
from shared.config import ConfigError, load_config
from shared.envs import make_spec
from shared.models import build_model


@pytest.mark.parametrize("mode", ["grid", "sampled"])
def test_each_actuator_is_redrawn_with_probability_epsilon(mode):
    cfg = load_config("halfcheetah-state", None, [f"env.action_mode={mode}"])
    spec = make_spec(cfg.env)  # 6 actuators, 4 bins
    rng = np.random.default_rng(0)
    base = 1234  # some grid action
    base_bins = spec.action_bins(base)
    assert explore_action(spec, base, 0.0, rng) == base
    n, eps = 20000, 0.3
    out = spec.action_bins(np.array([explore_action(spec, base, eps, rng) for _ in range(n)]))
    changed = (out != base_bins).mean(0)
    # a redrawn bin lands on the old one 1/bins of the time
    np.testing.assert_allclose(changed, eps * (1 - 1 / spec.bins), atol=0.015)
    # at epsilon 1 every actuator's bin is uniform, independently of the others
    full = spec.action_bins(np.array([explore_action(spec, base, 1.0, rng) for _ in range(n)]))
    for d in range(spec.act_dim):
        np.testing.assert_allclose(np.bincount(full[:, d], minlength=4) / n, 0.25, atol=0.015)
    assert abs(np.corrcoef(full[:, 0], full[:, 1])[0, 1]) < 0.03


def test_a_codebook_action_is_redrawn_whole():
    cfg = load_config("halfcheetah-state", None, ["env.action_mode=codebook",
                                                  "model.policy_head=joint"])
    spec = make_spec(cfg.env)
    rng = np.random.default_rng(1)
    K = spec.num_actions
    draws = np.array([explore_action(spec, 5, 0.2, rng) for _ in range(20000)])
    assert (draws != 5).mean() == pytest.approx(0.2 * (1 - 1 / K), abs=0.015)
    assert draws.min() >= 0 and draws.max() < K


def test_training_play_explores_and_evaluation_does_not():
    sets = ["search.simulations=4", "search.actuator_epsilon=1.0"]
    cfg = load_config("halfcheetah-state", None, sets)
    spec = make_spec(cfg.env)
    model = build_model(spec, cfg.model, 1.0)
    greedy = SelfPlay(load_config("halfcheetah-state", None, sets[:1]), spec, model,
                      num_envs=2, seed=0, mode="eval")
    evaluating = SelfPlay(cfg, spec, model, num_envs=2, seed=0, mode="eval")
    training = SelfPlay(cfg, spec, model, num_envs=2, seed=0, mode="train")
    try:
        for _ in range(5):
            greedy.play_move(), evaluating.play_move(), training.play_move()
        # epsilon is ignored in evaluation: the same moves as without it
        assert evaluating.rows[0].actions == greedy.rows[0].actions
        # in training every actuator is redrawn: the moves spread over the grid
        acts = training.rows[0].actions + training.rows[1].actions
        assert len(set(acts)) >= 8
        # the rows keep the search's policy target, a distribution over the joint actions
        np.testing.assert_allclose(training.rows[0].policies[0].sum(), 1.0, atol=1e-5)
    finally:
        for sp in (greedy, evaluating, training):
            sp.close()


def test_epsilon_outside_0_1_is_refused():
    with pytest.raises(ConfigError, match="search.actuator_epsilon"):
        load_config("halfcheetah-state", None, ["search.actuator_epsilon=1.5"])


def test_the_replay_finds_the_moves_the_noise_made():
    """replay.buffer.off_policy_moves on real training play: with 4 simulations each root
    visits at most 4 joint actions, so an actuator the noise redraws lands on a bin with no
    visits most of the time; without noise no move is flagged."""
    from replay.buffer import off_policy_moves, policy_grid

    base = ["search.simulations=4", "search.temperature=0.25"]
    for eps, low, high in ((0.0, 0.0, 0.0), (1.0, 0.5, 1.0)):
        cfg = load_config("halfcheetah-state", None, base + [f"search.actuator_epsilon={eps}"])
        spec = make_spec(cfg.env)
        grid = policy_grid(cfg, spec)
        assert grid == (6, 4)
        sp = SelfPlay(cfg, spec, build_model(spec, cfg.model, 1.0), num_envs=2, seed=3,
                      mode="train")
        try:
            for _ in range(12):
                sp.play_move()
            rows = sp.rows[0]
            actions = np.asarray(rows.actions, np.int32)
            off = off_policy_moves(actions, np.stack(rows.policies),
                                   np.asarray(rows.root_values, np.float32), grid)
        finally:
            sp.close()
        assert low <= off.mean() <= high, (eps, off.mean())
