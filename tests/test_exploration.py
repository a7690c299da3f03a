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
            actions = np.asarray(rows.actions, np.int64)
            off = off_policy_moves(actions, np.stack(rows.policies),
                                   np.asarray(rows.root_values, np.float32), grid)
        finally:
            sp.close()
        assert low <= off.mean() <= high, (eps, off.mean())


# ---- search.colored_noise_scale: temporally correlated noise (actor/noise.py) ----------------

@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_powerlaw_noise_has_unit_variance_and_its_spectral_slope(beta):
    from actor.noise import powerlaw_noise

    n = 512
    x = powerlaw_noise(beta, (3000, n), np.random.default_rng(7))
    assert x.shape == (3000, n)
    assert x.var() == pytest.approx(1.0, abs=0.03)
    assert abs(x.mean()) < 0.05
    # the averaged periodogram falls as f^-beta: a log-log fit over the inner frequencies
    power = (np.abs(np.fft.rfft(x, axis=-1)) ** 2).mean(0)
    f = np.fft.rfftfreq(n)
    k = slice(2, n // 2 - 1)
    slope = np.polyfit(np.log(f[k]), np.log(power[k]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.1)
    lag1 = float((x[:, 1:] * x[:, :-1]).mean())
    assert (abs(lag1) < 0.02) if beta == 0 else (lag1 > 0.6)


def test_powerlaw_noise_odd_and_unit_lengths():
    from actor.noise import powerlaw_noise

    rng = np.random.default_rng(1)
    assert powerlaw_noise(1.0, (2000, 501), rng).var() == pytest.approx(1.0, abs=0.04)
    assert powerlaw_noise(1.0, (5, 1), rng).shape == (5, 1)
    with pytest.raises(ValueError, match="length"):
        powerlaw_noise(1.0, (2, 0), rng)


def test_a_perturbed_grid_action_takes_the_nearest_bins():
    from actor.noise import perturb_grid_action
    from shared.envs import grid_index

    spec = make_spec(load_config("halfcheetah-state", None, []).env)  # 6 actuators, 4 bins
    bins = np.array([0, 1, 2, 3, 1, 2])
    a = grid_index(bins, 4)
    step = 2.0 / 3.0  # the bins' spacing in [-1, 1] units
    assert perturb_grid_action(spec, a, np.zeros(6)) == a
    # less than half a spacing stays, more moves one bin, and the range's ends clip
    assert perturb_grid_action(spec, a, np.full(6, 0.49 * step)) == a
    up = spec.action_bins(perturb_grid_action(spec, a, np.full(6, 0.51 * step)))
    np.testing.assert_array_equal(up, np.minimum(bins + 1, 3))
    down = spec.action_bins(perturb_grid_action(spec, a, np.full(6, -1.6 * step)))
    np.testing.assert_array_equal(down, np.maximum(bins - 2, 0))
    mixed = spec.action_bins(perturb_grid_action(spec, a, np.array([5, -5, 0, 0, 0.7, -0.7])))
    np.testing.assert_array_equal(mixed, [3, 0, 2, 3, 2, 1])


def test_training_play_follows_the_episode_noise_across_segments():
    """With a sigma far beyond the range each actuator's bin is the noise's sign: the played
    bins are the episode's noise sequence, decision by decision, across segment flushes;
    evaluation plays as without the noise."""
    sets = ["search.simulations=2", "actor.segment_length=7", "env.max_episode_steps=40"]
    noisy = sets + ["search.colored_noise_scale=100", "search.actuator_epsilon=0"]
    cfg = load_config("halfcheetah-state", None, noisy)
    spec = make_spec(cfg.env)
    model = build_model(spec, cfg.model, 1.0)
    training = SelfPlay(cfg, spec, model, num_envs=2, seed=5, mode="train")
    greedy = SelfPlay(load_config("halfcheetah-state", None, sets), spec, model, num_envs=1,
                      seed=5, mode="eval")
    evaluating = SelfPlay(cfg, spec, model, num_envs=1, seed=5, mode="eval")
    try:
        seq = training.noise[1].copy()  # env 1's first episode: 40 steps at repeat 2
        assert seq.shape == (6, 20)
        first = training.episode_ids[1]
        segs = []
        for _ in range(20):
            segs += [g for g in training.play_move()[1] if g.episode_id == first]
        assert [len(g.actions) for g in segs] == [7, 7, 7]  # the last: 6 moves + the end row
        assert segs[-1].ends_episode and segs[-1].actions[-1] == -1
        bins = spec.action_bins(np.concatenate([g.actions for g in segs])[:-1]).T  # [6, 20]
        clear = np.abs(seq) > 2.0  # a whole range or more: the range's end, whatever the move
        assert clear.mean() > 0.9
        np.testing.assert_array_equal(bins[clear], np.where(seq[clear] > 0, 3, 0))
        assert training.noise[1] is not None and not np.array_equal(training.noise[1], seq)
        for _ in range(3):
            greedy.play_move(), evaluating.play_move()
        assert evaluating.noise == [None]
        assert evaluating.rows[0].actions == greedy.rows[0].actions
    finally:
        for sp in (training, greedy, evaluating):
            sp.close()


def test_colored_noise_settings_are_checked():
    with pytest.raises(ConfigError, match="search.colored_noise_scale"):
        load_config("halfcheetah-state", None, ["search.colored_noise_scale=-0.1"])
    with pytest.raises(ConfigError, match="search.colored_noise_beta"):
        load_config("halfcheetah-state", None, ["search.colored_noise_beta=4"])
    with pytest.raises(ConfigError, match="codebook"):
        load_config("halfcheetah-state", None, ["search.colored_noise_scale=0.2",
                                                "env.action_mode=codebook",
                                                "model.policy_head=joint"])
