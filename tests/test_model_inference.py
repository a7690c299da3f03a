"""The search's fast inference paths compute exactly what the training-time modules compute."""

import itertools

import numpy as np
import pytest
import torch

from shared.config import EnvConfig, ModelConfig
from shared.envs import make_spec
from shared.models import build_model, grid_bins

SUPPORT_BINS = 21


def _model(policy_head="joint", bins=3, env_id="Hopper-v5", kind="lucid", value_head="scalar",
           value_scale=1.0, dynamics_hidden=0):
    spec = make_spec(EnvConfig(env_id=env_id, obs_mode="state", bins=bins))
    cfg = ModelConfig(kind=kind, latent_dim=6, rnn_hidden=16, head_hidden=16, mixtures=3,
                      state_hidden=16, action_embed=4, policy_head=policy_head,
                      value_head=value_head, support_bins=SUPPORT_BINS, support_limit=6.0,
                      dynamics_hidden=dynamics_hidden)
    torch.manual_seed(0)
    model = build_model(spec, cfg, value_scale)
    if value_head == "twohot":  # two-hot heads start uniform (value 0): give them some shape
        out = model.dynamics.mdn if kind == "lucid" else model.dynamics.reward.out
        with torch.no_grad():
            for layer in (model.prediction.out, out):
                layer.weight[-SUPPORT_BINS:].normal_(0.0, 2.0)
                layer.bias[-SUPPORT_BINS:].normal_(0.0, 2.0)
    return model, spec


def _noise(model, B: int) -> torch.Tensor:
    return torch.cat([torch.rand(B, 1), torch.randn(B, model.noise_dim - 1)], 1)


@pytest.mark.parametrize("value_head,value_scale", [("scalar", 1.0), ("scalar", 3.0),
                                                    ("twohot", 1.0)])
@pytest.mark.parametrize("kind,dynamics_hidden", [("lucid", 0), ("lucid", 12), ("muzero", 0)])
def test_dynamics_inference_equals_transition_and_mixture_sample(kind, dynamics_hidden,
                                                                 value_head, value_scale):
    model, spec = _model(kind=kind, value_head=value_head, value_scale=value_scale,
                         dynamics_hidden=dynamics_hidden)
    assert (model.dynamics.pre is not None) == (dynamics_hidden > 0) if kind == "lucid" else True
    B = 7
    state = torch.randn(B, model.state_dim)
    action = torch.randint(0, spec.num_actions, (B,))
    noise = _noise(model, B)
    fast_state, fast_reward = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        ref_state, raw_reward, _ = model.transition(state, action, noise)
        ref_reward = model.real_units(raw_reward)
    assert raw_reward.shape == ((B, SUPPORT_BINS) if value_head == "twohot" else (B,))
    assert fast_reward.shape == (B,) and float(fast_reward.std()) > 0
    torch.testing.assert_close(fast_state, ref_state, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_reward, ref_reward, rtol=1e-5, atol=1e-6)
    if value_head == "scalar":
        torch.testing.assert_close(fast_reward, raw_reward * value_scale, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dynamics_hidden", [0, 12])
@pytest.mark.parametrize("value_head", ["scalar", "twohot"])
def test_dynamics_inference_without_noise_is_the_mixture_mean(value_head, dynamics_hidden):
    model, spec = _model(kind="lucid", value_head=value_head, value_scale=1.0,
                         dynamics_hidden=dynamics_hidden)
    B = 6
    state = torch.randn(B, model.state_dim)
    action = torch.randint(0, spec.num_actions, (B,))
    fast_state, fast_reward = model.dynamics_inference(state, action, None)
    with torch.no_grad():
        ref_state, raw_reward, mix = model.transition(state, action, None)
        # by hand: the components' means weighted by their softmax weights
        pi = torch.softmax(mix.logit_pi, -1)
        by_hand = sum(pi[:, k:k + 1] * mix.mu[:, k] for k in range(mix.mu.shape[1]))
    torch.testing.assert_close(fast_state, ref_state, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_state[:, :model.latent_dim], by_hand, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fast_reward, model.real_units(raw_reward), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("value_head,value_scale", [("scalar", 1.0), ("scalar", 3.0),
                                                    ("twohot", 1.0)])
@pytest.mark.parametrize("kind,policy_head", [("lucid", "joint"), ("lucid", "factorized"),
                                              ("muzero", "joint"), ("muzero", "factorized")])
def test_prediction_and_initial_inference_equal_predict(kind, policy_head, value_head,
                                                        value_scale):
    model, spec = _model(policy_head, kind=kind, value_head=value_head, value_scale=value_scale)
    B = 5
    obs = torch.randn(B, *spec.stacked_shape)
    state, logits, value = model.initial_inference(obs)
    fast_logits, fast_value = model.prediction_inference(state)
    with torch.no_grad():
        ref_state = model.root_from_latent(model.representation.encode(obs)[0])
        ref_logits, raw_value = model.predict(ref_state)
    assert raw_value.shape == ((B, SUPPORT_BINS) if value_head == "twohot" else (B,))
    assert value.shape == (B,) and float(value.std()) > 0
    torch.testing.assert_close(state, ref_state)
    for lg, v in ((logits, value), (fast_logits, fast_value)):
        torch.testing.assert_close(lg, ref_logits, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(v, model.real_units(raw_value), rtol=1e-5, atol=1e-6)
    if value_head == "scalar":
        torch.testing.assert_close(value, raw_value * value_scale, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kind", ["lucid", "muzero"])
def test_twohot_heads_start_at_value_and_reward_zero(kind):
    spec = make_spec(EnvConfig(env_id="Hopper-v5", obs_mode="state", bins=3))
    cfg = ModelConfig(kind=kind, latent_dim=6, rnn_hidden=16, head_hidden=16, mixtures=3,
                      state_hidden=16, action_embed=4, value_head="twohot")
    model = build_model(spec, cfg)
    B = 4
    state, _, value = model.initial_inference(torch.randn(B, *spec.stacked_shape))
    _, reward = model.dynamics_inference(state, torch.arange(B), _noise(model, B))
    assert value.abs().max() < 1e-6 and reward.abs().max() < 1e-6
    # the policy columns and the mixture are initialised as before, not zeroed
    assert model.prediction.out.weight[:-cfg.support_bins].abs().sum() > 0


def test_action_embedding_cache_follows_weight_updates():
    model, spec = _model()
    state = torch.randn(2, model.state_dim)
    action = torch.tensor([0, 1])
    noise = torch.zeros(2, model.noise_dim)
    before, _ = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        model.dynamics.action_in.weight.add_(1.0)  # an optimiser step changes weights in place
    after, _ = model.dynamics_inference(state, action, noise)
    with torch.no_grad():
        ref, _, _ = model.transition(state, action, noise)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, ref, rtol=1e-5, atol=1e-6)


def test_factorized_policy_is_the_product_of_per_actuator_softmaxes():
    model, spec = _model("factorized", bins=3)
    state = torch.randn(4, model.state_dim)
    with torch.no_grad():
        logits, _ = model.predict(state)
        raw = model.prediction(model.features(state))[:, :-1].view(4, spec.act_dim, 3)
    per = torch.log_softmax(raw, -1)
    bins, nb = grid_bins(spec.action_table)
    assert nb == 3
    expect = torch.stack([per[:, torch.arange(spec.act_dim), bins[a]].sum(-1)
                          for a in range(spec.num_actions)], 1)
    torch.testing.assert_close(logits, expect, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(logits.exp().sum(-1), torch.ones(4), rtol=1e-5, atol=1e-5)


def test_grid_bins_recognises_product_grids_only():
    table = np.array(list(itertools.product([-1.0, 0.0, 1.0], [-2.0, 2.0])), dtype=np.float32)
    bins, nb = grid_bins(table)
    assert bins is None and nb == 0  # 3 x 2 is no square grid
    table = np.array(list(itertools.product([-1.0, 1.0], [-2.0, 2.0])), dtype=np.float32)
    bins, nb = grid_bins(table)
    assert nb == 2 and bins.tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
    assert grid_bins(table[:3])[0] is None
